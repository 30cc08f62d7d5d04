//! A study's summary ([`Summary`], `summary.json`) from its run records,
//! its figures and its table.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::FORMAT;
use super::plan::{GroupKey, RunSettings, StudyPlan};
use super::plot;
use super::run::{IterationRecord, Outcome, RunRecord};
use super::stats::{BoxStats, median};
use crate::checkpoint::write_atomic;

/// Per iteration of one group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationSummary {
    pub iteration: usize,
    /// Runs that reached this iteration (failed runs did not).
    pub runs: usize,
    /// Runs whose rollout at this iteration solved the task.
    pub solved: usize,
    /// solved / all runs of the group (failed runs count as unsolved).
    pub solved_fraction: f64,
    pub actual: Option<BoxStats>,
    pub predicted: Option<BoxStats>,
    pub actual_median: Option<f64>,
    pub predicted_median: Option<f64>,
    pub predicted_std_median: Option<f64>,
    /// Median over runs of each reconstructed state's learned σ_κ (std).
    pub sigma_kappa_median: Vec<f64>,
    pub training_set_size: Option<f64>,
    pub train_s_median: Option<f64>,
    pub optimise_s_median: Option<f64>,
    pub rollout_s_median: Option<f64>,
    pub predict_step_s_median: Option<f64>,
    pub predict_step_jacobians_s_median: Option<f64>,
    /// Median of train + optimise + rollout seconds: one learning iteration.
    #[serde(default)]
    pub iteration_s_median: Option<f64>,
}

/// One (method, Σ_κ option).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupSummary {
    pub method: String,
    pub sigma_kappa: String,
    pub runs: usize,
    pub seeds: Vec<u64>,
    /// (seed, error) of the runs that failed.
    pub failed: Vec<(u64, String)>,
    pub random_cost_to_go: Option<BoxStats>,
    /// Median wall time of a whole run (s).
    pub run_wall_s_median: Option<f64>,
    /// (seed, the first iteration whose rollout solved the task, if any).
    #[serde(default)]
    pub first_solved: Vec<(u64, Option<usize>)>,
    pub iterations: Vec<IterationSummary>,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub format: u32,
    pub command: String,
    pub settings: RunSettings,
    pub threads: usize,
    /// Wall time of the invocation that wrote this summary (reused runs cost nothing).
    pub invocation_wall_s: f64,
    /// Sum of all runs' own wall times (what the study cost in total, in thread-seconds).
    pub run_wall_s_total: f64,
    pub runs_computed_now: usize,
    pub runs_reused: usize,
    pub groups: Vec<GroupSummary>,
}

/// Summarises the records (module documentation).
pub fn summarise(plan: &StudyPlan, outcome: &Outcome) -> Summary {
    let mut by_group: BTreeMap<GroupKey, Vec<&RunRecord>> = BTreeMap::new();
    // Keep the plan's group order (methods as given).
    let mut order: Vec<GroupKey> = Vec::new();
    for r in &outcome.records {
        let g = r.group();
        if !order.contains(&g) {
            order.push(g.clone());
        }
        by_group.entry(g).or_default().push(r);
    }
    let groups = order
        .iter()
        .map(|g| {
            let runs = &by_group[g];
            let iterations = (1..=plan.settings.iterations)
                .map(|k| {
                    let its: Vec<&IterationRecord> = runs
                        .iter()
                        .filter_map(|r| r.iterations.iter().find(|i| i.iteration == k))
                        .collect();
                    let col = |f: &dyn Fn(&IterationRecord) -> f64| -> Vec<f64> {
                        its.iter().map(|i| f(i)).collect()
                    };
                    let opt_col = |f: &dyn Fn(&IterationRecord) -> Option<f64>| -> Vec<f64> {
                        its.iter().filter_map(|i| f(i)).collect()
                    };
                    let actual = col(&|i| i.actual_cost_to_go);
                    let predicted = col(&|i| i.predicted_cost_to_go);
                    let n_kappa = its.iter().map(|i| i.sigma_kappa.len()).max().unwrap_or(0);
                    let solved = its.iter().filter(|i| i.solved).count();
                    IterationSummary {
                        iteration: k,
                        runs: its.len(),
                        solved,
                        solved_fraction: solved as f64 / runs.len().max(1) as f64,
                        actual_median: median(&actual),
                        predicted_median: median(&predicted),
                        actual: BoxStats::of(&actual),
                        predicted: BoxStats::of(&predicted),
                        predicted_std_median: median(&col(&|i| i.predicted_cost_to_go_std)),
                        sigma_kappa_median: (0..n_kappa)
                            .filter_map(|j| median(&opt_col(&|i| i.sigma_kappa.get(j).copied())))
                            .collect(),
                        training_set_size: median(&col(&|i| i.training_set_size as f64)),
                        train_s_median: median(&col(&|i| i.train_s)),
                        optimise_s_median: median(&col(&|i| i.optimise_s)),
                        rollout_s_median: median(&col(&|i| i.rollout_s)),
                        predict_step_s_median: median(&opt_col(&|i| i.predict_step_s)),
                        predict_step_jacobians_s_median: median(&opt_col(&|i| {
                            i.predict_step_jacobians_s
                        })),
                        iteration_s_median: median(&col(&|i| {
                            i.train_s + i.optimise_s + i.rollout_s
                        })),
                    }
                })
                .collect();
            let random: Vec<f64> = runs
                .iter()
                .flat_map(|r| r.random_cost_to_go.iter().copied())
                .collect();
            GroupSummary {
                method: g.method.clone(),
                sigma_kappa: g.sigma_kappa.clone(),
                runs: runs.len(),
                seeds: runs.iter().map(|r| r.seed).collect(),
                failed: runs
                    .iter()
                    .filter_map(|r| r.error.clone().map(|e| (r.seed, e)))
                    .collect(),
                random_cost_to_go: BoxStats::of(&random),
                run_wall_s_median: median(&runs.iter().map(|r| r.wall_s).collect::<Vec<_>>()),
                first_solved: runs
                    .iter()
                    .map(|r| {
                        let first = r.iterations.iter().find(|i| i.solved).map(|i| i.iteration);
                        (r.seed, first)
                    })
                    .collect(),
                iterations,
            }
        })
        .collect();
    Summary {
        format: FORMAT,
        command: plan.command.clone(),
        settings: plan.settings.clone(),
        threads: plan.threads,
        invocation_wall_s: outcome.wall_s,
        run_wall_s_total: outcome.records.iter().map(|r| r.wall_s).sum(),
        runs_computed_now: outcome.ran,
        runs_reused: outcome.reused,
        groups,
    }
}

/// Writes `summary.json`, `cost_to_go.svg` and `solved.svg` into the
/// output directory.
pub fn write_outputs(plan: &StudyPlan, outcome: &Outcome, summary: &Summary) -> anyhow::Result<()> {
    write_atomic(
        &plan.out.join("summary.json"),
        &serde_json::to_vec_pretty(summary)?,
    )?;
    let horizon = outcome.records.iter().map(|r| r.horizon).max().unwrap_or(0);
    let panels: Vec<plot::Panel> = summary
        .groups
        .iter()
        .map(|g| {
            let key = GroupKey {
                method: g.method.clone(),
                sigma_kappa: g.sigma_kappa.clone(),
            };
            let runs: Vec<&RunRecord> = outcome
                .records
                .iter()
                .filter(|r| r.group() == key)
                .collect();
            let per_iteration = |f: fn(&IterationRecord) -> f64| -> Vec<Vec<f64>> {
                (1..=plan.settings.iterations)
                    .map(|k| {
                        runs.iter()
                            .filter_map(|r| r.iterations.iter().find(|i| i.iteration == k))
                            .map(f)
                            .collect()
                    })
                    .collect()
            };
            plot::Panel {
                label: key.label(),
                actual: per_iteration(|i| i.actual_cost_to_go),
                predicted: per_iteration(|i| i.predicted_cost_to_go),
                solved_fraction: g.iterations.iter().map(|i| i.solved_fraction).collect(),
            }
        })
        .collect();
    let title = format!(
        "{}: {} seeds × {} iterations, H = {}",
        plan.settings.system,
        summary.groups.iter().map(|g| g.runs).max().unwrap_or(0),
        plan.settings.iterations,
        horizon
    );
    plot::cost_to_go_figure(
        &plan.out.join("cost_to_go.svg"),
        &title,
        &panels,
        horizon as f64,
    )?;
    plot::solved_figure(&plan.out.join("solved.svg"), &title, &panels)?;
    Ok(())
}

/// Prints a compact table of the summary.
pub fn format_table(summary: &Summary) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    for g in &summary.groups {
        let _ = writeln!(
            s,
            "{} / Σκ {}: {} runs, {} failed",
            g.method,
            g.sigma_kappa,
            g.runs,
            g.failed.len()
        );
        let _ = writeln!(
            s,
            "  it  solved  actual(med)  predicted(med)  σκ(med)  train s  optim s  step µs  step+jac µs"
        );
        for i in &g.iterations {
            let _ = writeln!(
                s,
                "  {:>2}  {:>4.0} %  {:>11}  {:>14}  {:>7}  {:>7}  {:>7}  {:>7}  {:>11}",
                i.iteration,
                100.0 * i.solved_fraction,
                f(i.actual_median),
                f(i.predicted_median),
                i.sigma_kappa_median
                    .iter()
                    .map(|v| format!("{v:.1e}"))
                    .collect::<Vec<_>>()
                    .join(","),
                f(i.train_s_median),
                f(i.optimise_s_median),
                f(i.predict_step_s_median.map(|v| v * 1e6)),
                f(i.predict_step_jacobians_s_median.map(|v| v * 1e6)),
            );
        }
    }
    s
}
