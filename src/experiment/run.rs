//! `pilcod experiment`'s runner: the loop with progress lines, the
//! summary table, the report and the plot, resumable from a checkpoint.

use std::time::Instant;

use anyhow::Context;

use super::plot::{plotted_state, write_plot};
use super::problem::learning_problem_with_threads;
use super::report::ExperimentReport;
use super::{ExperimentArgs, RunIdentity};
use crate::checkpoint::Folder;
use crate::core::CoreError;
use crate::core::pilco::{Progress, Stage, resume_learning_loop};
use crate::sim::{self, Variant};

/// A progress line for a stage event, or `None` to stay quiet (optimiser
/// evaluations are reported every 25).
pub fn progress_line(p: &Progress) -> Option<String> {
    let head = if p.iteration == 0 {
        "random".to_string()
    } else {
        format!("iteration {}/{}", p.iteration, p.iterations)
    };
    match (p.stage, p.step) {
        (Stage::RandomRollout, _) => Some(format!(
            "{head}: rollout {}/{}: actual cost-to-go {:.3}",
            p.step,
            p.of,
            p.value.unwrap_or(f64::NAN)
        )),
        (Stage::Training, 0) => Some(format!("{head}: training the dynamics model")),
        (Stage::Training, _) => None,
        (Stage::Optimising, 0) => Some(format!("{head}: optimising the policy")),
        (Stage::Optimising, k) if k == 1 || k % 25 == 0 => Some(format!(
            "{head}: optimising: evaluation {k}/{}, J = {:.4}",
            p.of,
            p.value.unwrap_or(f64::NAN)
        )),
        (Stage::Optimising, _) => None,
        (Stage::Rollout, 0) => None,
        (Stage::Rollout, _) => Some(format!(
            "{head}: rollout: actual cost-to-go {:.3}",
            p.value.unwrap_or(f64::NAN)
        )),
    }
}

/// Runs `pilcod experiment`: the loop with progress lines on stderr, a
/// summary table on stdout, the JSON report and the SVG plot if asked. With
/// `--checkpoint FILE` the loop's state is written there after the random
/// rollouts and after every iteration ([`crate::checkpoint`]), and a run
/// whose file exists resumes from it: killed at any point, the same command
/// continues from the last finished iteration and ends with the report an
/// uninterrupted run writes (wall-clock timings aside).
pub fn run(args: ExperimentArgs) -> anyhow::Result<()> {
    let system = sim::by_name(&args.spec.system, Variant::Paper)?;
    let mut problem = learning_problem_with_threads(&args.spec, args.threads)?;
    let config = args.loop_config();
    let identity = args.spec.identity();
    let resume = match &args.checkpoint {
        Some(path) => crate::checkpoint::load::<RunIdentity, ()>(path, &identity)?,
        None => None,
    };
    let earlier_s = resume.as_ref().map_or(0.0, |r| r.elapsed_s);
    if let (Some(r), Some(path)) = (&resume, &args.checkpoint) {
        eprintln!(
            "resuming from {}: {} of {} iterations done ({:.1} s spent before)",
            path.display(),
            r.state.iterations_done(),
            args.spec.iterations,
            r.elapsed_s
        );
    }
    let start = Instant::now();
    let mut stage_start = Instant::now();
    let mut save = |c: &crate::core::pilco::LoopCheckpoint| -> Result<(), CoreError> {
        let Some(path) = &args.checkpoint else {
            return Ok(());
        };
        let elapsed = earlier_s + start.elapsed().as_secs_f64();
        crate::checkpoint::save(path, Folder::Own, &identity, elapsed, &(), c)
            .map_err(|e| CoreError::Checkpoint(format!("{e:#}")))
    };
    let report = resume_learning_loop(
        &mut problem,
        &config,
        resume.map(|r| r.state),
        &mut |p| {
            if let Some(line) = progress_line(p) {
                eprintln!("[{:7.1} s] {line}", start.elapsed().as_secs_f64());
            }
            if p.step == 0 {
                stage_start = Instant::now();
            } else if p.stage == Stage::Training {
                eprintln!(
                    "[{:7.1} s] iteration {}/{}: trained in {:.1} s",
                    start.elapsed().as_secs_f64(),
                    p.iteration,
                    p.iterations,
                    stage_start.elapsed().as_secs_f64()
                );
            }
        },
        &mut save,
        &|| false,
    )
    .context("the learning loop failed")?;
    let dto = ExperimentReport::new(&args.spec, system.as_ref(), &report);
    println!(
        "{} / {} / seed {}: random rollout cost-to-go {:.3}",
        dto.system, dto.method, dto.seed, dto.random_cost_to_go
    );
    println!("iter      n   actual  predicted ± 2 std   solved  train s  optim s");
    for i in &dto.iterations {
        println!(
            "{:4} {:6} {:8.3} {:10.3} ± {:6.3} {:>8} {:8.1} {:8.1}",
            i.iteration,
            i.training_set_size,
            i.actual_cost_to_go,
            i.predicted_cost_to_go,
            2.0 * i.predicted_cost_to_go_std,
            i.solved,
            i.train_seconds,
            i.optimise_seconds
        );
    }
    for i in &dto.iterations {
        for w in &i.warnings {
            println!("iteration {}: warning: {w}", i.iteration);
        }
    }
    if let Some(path) = &args.report {
        let json = serde_json::to_string_pretty(&dto)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("report written to {}", path.display());
    }
    if let Some(path) = &args.plot {
        write_plot(path, &dto, plotted_state(system.as_ref()))
            .with_context(|| format!("writing {}", path.display()))?;
        eprintln!("plot written to {}", path.display());
    }
    Ok(())
}
