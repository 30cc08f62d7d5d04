//! `pilcod study`: the paper's comparison (Hall, Rasmussen & Maciejowski
//! 2012, section VI, Fig. 4 and 5) of standard, integral and derivative
//! reconstruction, run end to end on a built-in system.
//!
//! A study is the set of runs (method, Σ_κ option, seed): each run is one
//! PILCO learning loop ([`crate::core::pilco::run_learning_loop`], MATH.md
//! §9) from its own seeded random rollout. Runs of different methods with the
//! same seed start from the same random data. The runs are spread over up to
//! `--threads` worker threads (each run is single-threaded inside: faer runs
//! sequentially, see `core::linalg`).
//!
//! Output directory layout:
//!
//! - `runs/<method>-<sigma>-seed<k>.json`: one finished run
//!   ([`RunRecord`]), written atomically (temporary file + rename) as soon as
//!   it finishes. A rerun with the same settings skips every run whose file
//!   exists, so an interrupted study resumes where it stopped. A run that
//!   failed numerically is recorded with its error and counts as unsolved.
//! - `checkpoints/<method>-<sigma>-seed<k>.json`: the checkpoint of a run in
//!   progress ([`crate::checkpoint`]), rewritten after every iteration and
//!   removed once the run's file is written. A study stopped or killed in
//!   the middle of a run continues that run from its last finished
//!   iteration, and the run ends exactly as it would have uninterrupted.
//! - `summary.json` ([`Summary`]): per (method, Σ_κ option) and iteration
//!   the fraction of seeds solved (the system's `solved`), box statistics and
//!   medians of the actual and predicted cost-to-go, the learned σ_κ, the
//!   stage times and the one-step prediction time.
//! - `cost_to_go.svg`: the paper's Fig. 4 / 5, box plots per iteration of
//!   the actual cost-to-go (top row) and of the predicted mean cost-to-go
//!   (bottom row), one column per (method, Σ_κ option);
//!   `solved.svg`: the fraction solved per iteration.
//!
//! The one-step prediction time is measured after every training, on the
//! trained model itself ([`TimedTrainer`]): the moments (and, separately,
//! moments with all Jacobians) of x_{t+1} at a Gaussian (state, action), at
//! the same training-set size n for every method of a seed and iteration.

mod args;
mod plan;
pub mod plot;
pub mod problem;
mod report;
mod run;
mod spec;
pub mod stats;

pub use crate::checkpoint::write_atomic;
pub use crate::core::gp::sparse::SparseOptions;
pub use args::{StudyArgs, parse_method};
pub use plan::{GroupKey, RunIdentity, RunSettings, RunSpec, StudyPlan};
pub use problem::ProblemFactory;
pub use report::{GroupSummary, IterationSummary, Summary, format_table, summarise, write_outputs};
pub use run::{
    Hooks, IterationRecord, Outcome, RunRecord, SingleRun, StudyStopped, TimedTrainer, execute,
    execute_run, execute_with,
};
pub use spec::StudySpec;

/// Version of the run and summary files.
pub const FORMAT: u32 = 1;

/// `pilcod study …`: plan, run (resuming), summarise, plot.
pub fn run(args: StudyArgs) -> anyhow::Result<()> {
    let plan = StudyPlan::from_args(&args)?;
    std::fs::create_dir_all(&plan.out)?;
    let log = |line: &str| eprintln!("[{}] {line}", chrono::Utc::now().format("%H:%M:%S"));
    let outcome = execute(&plan, &problem::BuiltinFactory, &log)?;
    let summary = summarise(&plan, &outcome);
    write_outputs(&plan, &outcome, &summary)?;
    print!("{}", format_table(&summary));
    eprintln!(
        "wrote {} ({} runs computed, {} reused, {:.1} s)",
        plan.out.display(),
        outcome.ran,
        outcome.reused,
        outcome.wall_s
    );
    Ok(())
}

#[cfg(test)]
mod tests;
#[cfg(test)]
mod unicycle_diagnosis;
