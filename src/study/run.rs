//! Running a study: every unfinished run of the plan (resuming from its
//! checkpoint), each recorded as a [`RunRecord`] file as soon as it
//! finishes; the one-step prediction timing of every trained model
//! ([`TimedTrainer`]).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, bail};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::FORMAT;
use super::plan::{GroupKey, RunIdentity, RunSettings, RunSpec, StudyPlan};
use super::problem::ProblemFactory;
use super::stats::median;
use crate::checkpoint::{Folder, write_atomic};
use crate::core::CoreError;
use crate::core::data::Transitions;
use crate::core::pilco::{LoopReport, ModelTrainer, Stage, TrainedModel, resume_learning_loop};

/// One learning iteration of a run, as recorded in its run file. It has
/// the shape of the experiment's report iteration
/// (`experiment::report::IterationDto`) on purpose but is a type of its
/// own: run files are versioned by [`FORMAT`] (a record of another format
/// is run again), while the experiment's report is the stored and
/// documented JSON of experiments; neither may change with the other.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    pub iteration: usize,
    /// n, the transitions the model was trained on.
    pub training_set_size: usize,
    /// Σ_{t=1..H} c(x_t) on the true states (+1 per step not taken after a fall).
    pub actual_cost_to_go: f64,
    /// J(ψ) = Σ_{t=1..H} E[c(x_t)] under the model.
    pub predicted_cost_to_go: f64,
    /// Σ_t std[c(x_t)] (an upper bound on the spread of the cost-to-go).
    pub predicted_cost_to_go_std: f64,
    pub solved: bool,
    /// Steps the rollout took (< H if it stopped early).
    pub rollout_steps: usize,
    /// σ_κ (standard deviations) of the reconstructed states; empty for standard.
    pub sigma_kappa: Vec<f64>,
    /// Per GP output [log ℓ (A); log α; log σ_ε].
    pub hyperparameters: Vec<Vec<f64>>,
    pub train_s: f64,
    pub optimise_s: f64,
    pub rollout_s: f64,
    /// Seconds per one-step moment matching (means and covariances) at n.
    pub predict_step_s: Option<f64>,
    /// Seconds per one-step moment matching with all Jacobians at n.
    pub predict_step_jacobians_s: Option<f64>,
    pub optimiser_evaluations: u64,
    pub optimiser_line_searches: u64,
    pub optimiser_stop: String,
    /// 0: the warm-started policy was kept; k: the k-th fresh start.
    #[serde(default)]
    pub chosen_start: usize,
    /// J reached by every start, warm start first (older files: empty).
    #[serde(default)]
    pub start_values: Vec<f64>,
    /// ψ of the optimised policy, so it can be evaluated afterwards (e.g.
    /// over many rollouts, `examples/eval_policy.rs`; older files: empty).
    #[serde(default)]
    pub policy_params: Vec<f64>,
}

/// A finished run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub format: u32,
    pub settings: RunSettings,
    pub method: String,
    pub sigma_kappa: String,
    pub seed: u64,
    /// H used.
    pub horizon: usize,
    /// Actual cost-to-go of each random rollout.
    pub random_cost_to_go: Vec<f64>,
    pub iterations: Vec<IterationRecord>,
    /// Set when the run stopped with an error (e.g. a matrix that stayed
    /// indefinite); its iterations are then absent.
    pub error: Option<String>,
    pub wall_s: f64,
}

impl RunRecord {
    pub fn group(&self) -> GroupKey {
        GroupKey {
            method: self.method.clone(),
            sigma_kappa: self.sigma_kappa.clone(),
        }
    }
}

/// A run's checkpoint: the loop's state, with the one-step prediction
/// timings of its finished iterations beside it.
type RunCheckpoint = crate::checkpoint::Loaded<RunIdentity, Vec<(Option<f64>, Option<f64>)>>;

/// What [`execute`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Runs computed in this invocation.
    pub ran: usize,
    /// Runs found finished on disk and reused.
    pub reused: usize,
    /// Runs computed in this invocation that continued from a checkpoint.
    pub resumed: usize,
    /// Every run's record, in plan order (with `--summary-only`, the
    /// finished ones only).
    pub records: Vec<RunRecord>,
    pub wall_s: f64,
}

/// Reads a finished run, if its file exists; errors if it was produced with
/// other settings (mixing them would make the summary meaningless).
fn load_finished(path: &Path, spec: &RunSpec) -> anyhow::Result<Option<RunRecord>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let rec: RunRecord =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if rec.format != FORMAT || rec.settings != spec.settings {
        bail!(
            "{} was produced with other settings ({:?}); use a fresh --out directory",
            path.display(),
            rec.settings
        );
    }
    Ok(Some(rec))
}

/// Runs every unfinished run of the plan on `plan.threads` threads, writing
/// each one's file as soon as it finishes. `log` receives one line per event.
pub fn execute(
    plan: &StudyPlan,
    factory: &dyn ProblemFactory,
    log: &(dyn Fn(&str) + Sync),
) -> anyhow::Result<Outcome> {
    execute_with(plan, factory, log, &Hooks::none())
}

/// How a caller (the server's `study` job) watches and stops a study.
pub struct Hooks<'a> {
    /// Called with (finished runs, all runs of the plan): once at the start
    /// (counting the runs found finished on disk) and after each run.
    pub progress: &'a (dyn Fn(usize, usize) + Sync),
    /// Checked before each run and inside each run's learning loop (between
    /// iterations and optimiser steps); once true, no run starts, the runs
    /// in progress stop unrecorded (a resumed study redoes them), and
    /// [`execute_with`] returns [`StudyStopped`].
    pub stop: &'a (dyn Fn() -> bool + Sync),
}

impl Hooks<'_> {
    /// No progress reports, never stops (the command line).
    pub fn none() -> Hooks<'static> {
        Hooks {
            progress: &|_: usize, _: usize| {},
            stop: &|| false,
        }
    }
}

/// The error [`execute_with`] returns when its stop hook stopped the study
/// before every run finished (the finished runs' files are kept).
#[derive(Debug, thiserror::Error)]
#[error("the study was stopped before all runs finished")]
pub struct StudyStopped;

/// [`execute`] with progress reports and a stop hook.
pub fn execute_with(
    plan: &StudyPlan,
    factory: &dyn ProblemFactory,
    log: &(dyn Fn(&str) + Sync),
    hooks: &Hooks<'_>,
) -> anyhow::Result<Outcome> {
    let start = Instant::now();
    let dir = plan.runs_dir();
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut records: Vec<Option<RunRecord>> = Vec::with_capacity(plan.runs.len());
    for spec in &plan.runs {
        records.push(load_finished(&dir.join(spec.file_name()), spec)?);
    }
    let reused = records.iter().filter(|r| r.is_some()).count();
    let pending: Vec<usize> = if plan.summary_only {
        Vec::new()
    } else {
        (0..plan.runs.len())
            .filter(|&i| records[i].is_none())
            .collect()
    };
    let checkpoints = plan.checkpoints_dir();
    if !pending.is_empty() {
        std::fs::create_dir_all(&checkpoints)
            .with_context(|| format!("creating {}", checkpoints.display()))?;
    }
    // Read every pending run's checkpoint up front: one of other settings
    // stops the study before anything runs, as a finished file does.
    let mut resumes: Vec<Option<RunCheckpoint>> = (0..plan.runs.len()).map(|_| None).collect();
    for &i in &pending {
        let spec = &plan.runs[i];
        resumes[i] =
            crate::checkpoint::load(&checkpoints.join(spec.file_name()), &spec.identity())?;
    }
    let resumed = resumes.iter().filter(|r| r.is_some()).count();
    let resumes: Vec<Mutex<Option<RunCheckpoint>>> = resumes.into_iter().map(Mutex::new).collect();
    log(&format!(
        "study {}: {} runs, {} already finished, {} to run ({} from a checkpoint) on {} threads",
        plan.settings.system,
        plan.runs.len(),
        reused,
        pending.len(),
        resumed,
        plan.threads.min(pending.len().max(1))
    ));
    let next = AtomicUsize::new(0);
    let finished = AtomicUsize::new(reused);
    (hooks.progress)(reused, plan.runs.len());
    let results: Mutex<Vec<(usize, RunRecord)>> = Mutex::new(Vec::new());
    let failure: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..plan.threads.min(pending.len()) {
            scope.spawn(|| {
                loop {
                    if failure.lock().map(|f| f.is_some()).unwrap_or(true) || (hooks.stop)() {
                        return;
                    }
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    let Some(&i) = pending.get(k) else { return };
                    let spec = &plan.runs[i];
                    let resume = resumes[i].lock().ok().and_then(|mut r| r.take());
                    let checkpoint = checkpoints.join(spec.file_name());
                    let Some(rec) = run_one(
                        spec,
                        factory,
                        log,
                        &|_, _| {},
                        hooks.stop,
                        &checkpoint,
                        resume,
                    ) else {
                        return;
                    };
                    let path = dir.join(spec.file_name());
                    let written = serde_json::to_vec_pretty(&rec)
                        .map_err(anyhow::Error::from)
                        .and_then(|bytes| write_atomic(&path, &bytes))
                        .and_then(|()| match std::fs::remove_file(&checkpoint) {
                            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                                Err(anyhow::Error::from(e)
                                    .context(format!("removing {}", checkpoint.display())))
                            }
                            _ => Ok(()),
                        });
                    match written {
                        Ok(()) => {
                            log(&format!(
                                "finished {} in {:.1} s{}",
                                spec.file_name(),
                                rec.wall_s,
                                rec.error
                                    .as_ref()
                                    .map(|e| format!(" (error: {e})"))
                                    .unwrap_or_default()
                            ));
                            if let Ok(mut r) = results.lock() {
                                r.push((i, rec));
                            }
                            let done = finished.fetch_add(1, Ordering::SeqCst) + 1;
                            (hooks.progress)(done, plan.runs.len());
                        }
                        Err(e) => {
                            if let Ok(mut f) = failure.lock() {
                                f.get_or_insert(e);
                            }
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e);
    }
    let computed = results.into_inner().unwrap_or_default();
    let ran = computed.len();
    if !plan.summary_only && reused + ran < plan.runs.len() && (hooks.stop)() {
        return Err(StudyStopped.into());
    }
    for (i, rec) in computed {
        records[i] = Some(rec);
    }
    let records = if plan.summary_only {
        records.into_iter().flatten().collect()
    } else {
        records
            .into_iter()
            .zip(&plan.runs)
            .map(|(r, s)| r.ok_or_else(|| anyhow::anyhow!("run {} did not finish", s.file_name())))
            .collect::<anyhow::Result<Vec<_>>>()?
    };
    Ok(Outcome {
        ran,
        reused,
        resumed: if plan.summary_only { 0 } else { resumed },
        records,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// What [`execute_run`] produced: the run's record, and whether it
/// continued from a checkpoint of an earlier attempt.
#[derive(Debug, Clone, PartialEq)]
pub struct SingleRun {
    pub record: RunRecord,
    pub resumed: bool,
}

/// Runs run `index` of the plan on its own (a server study's child job,
/// on whichever worker takes it): continues from its checkpoint in the
/// plan's folder if an earlier attempt on this machine left one, and
/// checkpoints after every iteration; `on_iteration` gets each finished
/// iteration's number and actual cost-to-go. `None` if `stop` stopped it (the
/// checkpoint stays for the attempt that continues it). The caller removes
/// the checkpoint ([`StudyPlan::checkpoint_path`]) once the record is safe.
pub fn execute_run(
    plan: &StudyPlan,
    index: usize,
    factory: &dyn ProblemFactory,
    log: &(dyn Fn(&str) + Sync),
    on_iteration: &(dyn Fn(usize, f64) + Sync),
    stop: &(dyn Fn() -> bool + Sync),
) -> anyhow::Result<Option<SingleRun>> {
    let spec = plan.runs.get(index).ok_or_else(|| {
        anyhow::anyhow!("run {index} is not in the plan ({} runs)", plan.runs.len())
    })?;
    let checkpoint = plan.checkpoint_path(index)?;
    if let Some(dir) = checkpoint.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let resume = crate::checkpoint::load(&checkpoint, &spec.identity())?;
    let resumed = resume.is_some();
    Ok(
        run_one(spec, factory, log, on_iteration, stop, &checkpoint, resume)
            .map(|record| SingleRun { record, resumed }),
    )
}

impl StudyPlan {
    /// Where run `index` checkpoints: `checkpoints/<run file name>`.
    pub fn checkpoint_path(&self, index: usize) -> anyhow::Result<PathBuf> {
        let spec = self
            .runs
            .get(index)
            .ok_or_else(|| anyhow::anyhow!("run {index} is not in the plan"))?;
        Ok(self.checkpoints_dir().join(spec.file_name()))
    }

    /// Run `index`'s file in `runs/`, if a study of these settings left one
    /// there (e.g. one begun by `execute_with`); errors if it holds a run
    /// of other settings.
    pub fn finished_on_disk(&self, index: usize) -> anyhow::Result<Option<RunRecord>> {
        let spec = self
            .runs
            .get(index)
            .ok_or_else(|| anyhow::anyhow!("run {index} is not in the plan"))?;
        load_finished(&self.runs_dir().join(spec.file_name()), spec)
    }

    /// Writes run `index`'s file into `runs/` (atomically), as
    /// [`execute_with`] does when a run finishes.
    pub fn write_run_file(&self, index: usize, record: &RunRecord) -> anyhow::Result<()> {
        let spec = self
            .runs
            .get(index)
            .ok_or_else(|| anyhow::anyhow!("run {index} is not in the plan"))?;
        let dir = self.runs_dir();
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        write_atomic(
            &dir.join(spec.file_name()),
            &serde_json::to_vec_pretty(record)?,
        )
    }
}

/// One-step prediction timings recorded by [`TimedTrainer`], per training.
type Timings = Arc<Mutex<Vec<(Option<f64>, Option<f64>)>>>;

/// Runs one learning loop (from `resume` if given, checkpointing into
/// `checkpoint` after every iteration) and turns its report into a record
/// (errors become a record with `error` set); `None` if `stop` stopped it.
fn run_one(
    spec: &RunSpec,
    factory: &dyn ProblemFactory,
    log: &(dyn Fn(&str) + Sync),
    on_iteration: &(dyn Fn(usize, f64) + Sync),
    stop: &(dyn Fn() -> bool + Sync),
    checkpoint: &Path,
    resume: Option<RunCheckpoint>,
) -> Option<RunRecord> {
    let start = Instant::now();
    let g = spec.group();
    let name = format!("{}-{}-seed{}", g.method, g.sigma_kappa, spec.seed);
    let earlier_s = resume.as_ref().map_or(0.0, |r| r.elapsed_s);
    let timings: Timings = Arc::new(Mutex::new(
        resume.as_ref().map(|r| r.extra.clone()).unwrap_or_default(),
    ));
    if let Some(r) = &resume {
        log(&format!(
            "{name}: resuming after iteration {}/{} ({:.0} s spent before)",
            r.state.iterations_done(),
            spec.settings.iterations,
            r.elapsed_s
        ));
    }
    let identity = spec.identity();
    let result = factory.build(spec).and_then(|mut problem| {
        let inner = std::mem::replace(&mut problem.trainer, Box::new(NoTrainer));
        problem.trainer = Box::new(TimedTrainer {
            inner,
            timings: timings.clone(),
        });
        let iterations = spec.settings.iterations;
        let mut save = |c: &crate::core::pilco::LoopCheckpoint| -> Result<(), CoreError> {
            let t = timings.lock().map(|t| t.clone()).unwrap_or_default();
            let elapsed = earlier_s + start.elapsed().as_secs_f64();
            crate::checkpoint::save(checkpoint, Folder::Shared, &identity, elapsed, &t, c)
                .map_err(|e| CoreError::Checkpoint(format!("{e:#}")))
        };
        resume_learning_loop(
            &mut problem,
            &spec.loop_config(),
            resume.map(|r| r.state),
            &mut |p| {
                if p.stage == Stage::Rollout && p.step == 1 {
                    on_iteration(p.iteration, p.value.unwrap_or(f64::NAN));
                    log(&format!(
                        "{name}: iteration {}/{iterations}: actual cost-to-go {:.2} ({:.0} s so far)",
                        p.iteration,
                        p.value.unwrap_or(f64::NAN),
                        earlier_s + start.elapsed().as_secs_f64()
                    ));
                }
            },
            &mut save,
            &|| stop(),
        )
    });
    if matches!(result, Err(CoreError::Cancelled)) {
        return None;
    }
    let timings = timings.lock().map(|t| t.clone()).unwrap_or_default();
    let mut rec = RunRecord {
        format: FORMAT,
        settings: spec.settings.clone(),
        method: g.method,
        sigma_kappa: g.sigma_kappa,
        seed: spec.seed,
        horizon: 0,
        random_cost_to_go: vec![],
        iterations: vec![],
        error: None,
        wall_s: 0.0,
    };
    match result {
        Ok(report) => fill_record(&mut rec, &report, &timings),
        Err(e) => rec.error = Some(e.to_string()),
    }
    rec.wall_s = earlier_s + start.elapsed().as_secs_f64();
    Some(rec)
}

fn fill_record(rec: &mut RunRecord, report: &LoopReport, timings: &[(Option<f64>, Option<f64>)]) {
    rec.horizon = report.horizon;
    rec.random_cost_to_go = report
        .initial_rollouts
        .iter()
        .map(|e| e.cost_to_go(report.horizon))
        .collect();
    rec.iterations = report
        .iterations
        .iter()
        .enumerate()
        .map(|(k, it)| {
            let (p, pj) = timings.get(k).copied().unwrap_or((None, None));
            IterationRecord {
                iteration: it.iteration,
                training_set_size: it.training_set_size,
                actual_cost_to_go: it.actual_cost_to_go,
                predicted_cost_to_go: it.predicted_cost_to_go,
                predicted_cost_to_go_std: it.predicted_cost_to_go_std,
                solved: it.solved,
                rollout_steps: it.actual.steps(),
                sigma_kappa: it.sigma_kappa.iter().map(|v| v.max(0.0).sqrt()).collect(),
                hyperparameters: it.hyperparameters.clone(),
                train_s: it.timings.train_s,
                optimise_s: it.timings.optimise_s,
                rollout_s: it.timings.rollout_s,
                predict_step_s: p,
                predict_step_jacobians_s: pj,
                optimiser_evaluations: it.optimisation.evaluations,
                optimiser_line_searches: it.optimisation.line_searches,
                optimiser_stop: it.optimisation.stop.as_str().to_string(),
                chosen_start: it.chosen_start,
                start_values: it.start_values.clone(),
                policy_params: it.policy_params.iter().copied().collect(),
            }
        })
        .collect();
}

/// Placeholder while the real trainer is moved into [`TimedTrainer`].
struct NoTrainer;

impl ModelTrainer for NoTrainer {
    fn train(&mut self, _: &Transitions, _: &dyn Fn() -> bool) -> Result<TrainedModel, CoreError> {
        Err(CoreError::InvalidSpec("no trainer".into()))
    }
}

/// Wraps a trainer and, after each training, times one-step moment matching
/// through the trained model at the Gaussian (state, action) with the data's
/// mean and a small covariance (0.01² I): the work of one propagation step
/// of the value (moments) and of its gradient (moments and Jacobians).
pub struct TimedTrainer {
    pub inner: Box<dyn ModelTrainer + Send>,
    timings: Timings,
}

/// Median seconds per call of `f`, over at least 3 calls and about 20 ms.
fn time_per_call(mut f: impl FnMut() -> bool) -> Option<f64> {
    let mut samples = Vec::new();
    let budget = Instant::now();
    while samples.len() < 3 || (budget.elapsed().as_secs_f64() < 0.02 && samples.len() < 200) {
        let t = Instant::now();
        if !f() {
            return None;
        }
        samples.push(t.elapsed().as_secs_f64());
    }
    median(&samples)
}

impl ModelTrainer for TimedTrainer {
    fn train(
        &mut self,
        data: &Transitions,
        cancel: &dyn Fn() -> bool,
    ) -> Result<TrainedModel, CoreError> {
        let model = self.inner.train(data, cancel)?;
        let (d, u) = (data.state_dim(), data.action_dim());
        let n = data.len().max(1) as f64;
        let mut m = DVector::zeros(d + u);
        for i in 0..data.len() {
            for j in 0..d {
                m[j] += data.states[(i, j)] / n;
            }
            for j in 0..u {
                m[d + j] += data.actions[(i, j)] / n;
            }
        }
        let s = DMatrix::identity(d + u, d + u) * 1e-4;
        let dynamics = model.dynamics.as_ref();
        let plain = time_per_call(|| dynamics.moments(&m, &s).is_ok());
        let jac = time_per_call(|| dynamics.moments_with_jacobians(&m, &s).is_ok());
        if let Ok(mut t) = self.timings.lock() {
            t.push((plain, jac));
        }
        Ok(model)
    }
}
