//! `pilcod study`'s command line ([`StudyArgs`]): every option left out
//! takes [`StudySpec::defaults`]' value (the clap struct has no defaults of
//! its own).

use std::path::PathBuf;

use anyhow::bail;

use crate::core::relations::{Kappa, Method, Relation};

/// The command line of `pilcod study`.
#[derive(Debug, Clone, clap::Args)]
pub struct StudyArgs {
    /// Built-in system: pendulum, pendulum-pilco, cartpole, unicycle.
    pub system: String,
    /// Model methods to compare (comma-separated).
    /// [default: standard,integral,derivative]
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<String>>,
    /// Number of seeds per (method, Σ_κ option); seeds are first-seed …
    /// first-seed + K − 1 [default: 10].
    #[arg(long)]
    pub seeds: Option<u64>,
    /// The first seed [default: 1].
    #[arg(long)]
    pub first_seed: Option<u64>,
    /// Learning iterations per run (after the random rollouts; default: the
    /// system's scenario, else 10).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Σ_κ options for the reconstructed methods (comma-separated):
    /// `learned`, a fixed variance (e.g. `1e-8`), or `x<factor>` (learned, inflated, e.g. `x10`).
    /// The standard method has no Σ_κ and runs once per seed [default: learned].
    #[arg(long, value_delimiter = ',')]
    pub sigma_kappa: Option<Vec<Kappa>>,
    /// Relations of the position–velocity pairs for the reconstructed
    /// methods (comma-separated): trapezoid (eq. 8), semi_implicit_euler,
    /// euler, learned. The standard method has none and runs once per seed
    /// [default: trapezoid].
    #[arg(long, value_delimiter = ',', value_parser = crate::experiment::parse_relation)]
    pub relation: Option<Vec<Relation>>,
    /// Output directory (created; reused to resume).
    #[arg(long)]
    pub out: PathBuf,
    /// Worker threads (default: the available cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Horizon H in steps (default: the system's).
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Random rollouts before the first iteration (default: the system's
    /// scenario, else 1).
    #[arg(long)]
    pub initial_rollouts: Option<usize>,
    /// Policy optimisation: line searches per iteration (default: the
    /// system's scenario, else 50).
    #[arg(long)]
    pub policy_line_searches: Option<u64>,
    /// Policy optimisation: objective evaluations per iteration (default:
    /// the system's scenario, else 100).
    #[arg(long)]
    pub policy_evaluations: Option<u64>,
    /// Model training: line searches per GP or position–velocity pair
    /// (default: the system's scenario, else 100).
    #[arg(long)]
    pub train_line_searches: Option<u64>,
    /// Model training: objective evaluations per GP or pair (default: the
    /// system's scenario, else 200).
    #[arg(long)]
    pub train_evaluations: Option<u64>,
    /// Go sparse (FITC) above this many transitions (default: the system's
    /// scenario, else 400).
    #[arg(long)]
    pub sparse_threshold: Option<usize>,
    /// Inducing inputs of the sparse models (default: the system's
    /// scenario, else 250).
    #[arg(long)]
    pub inducing: Option<usize>,
    /// Transitions the sparse models' hyperparameters are trained on
    /// (default: the system's scenario, else 400).
    #[arg(long)]
    pub sparse_subset: Option<usize>,
    /// Added to each run's seed to seed its sparse subset and inducing
    /// inputs (default 0).
    #[arg(long)]
    pub sparse_seed: Option<u64>,
    /// Always use full GPs.
    #[arg(long)]
    pub no_sparse: bool,
    /// Policy optimisations per iteration from fresh random policies besides
    /// the warm start; the lowest predicted cost is kept (0: PILCO's warm
    /// start only; default: the system's scenario, else 1).
    #[arg(long)]
    pub fresh_starts: Option<usize>,
    /// How each run's loop scores its policies (`--evaluation`,
    /// `--particles`, as for `pilcod experiment`; each run's particles
    /// seeded by the run's seed).
    #[command(flatten)]
    pub evaluation: crate::experiment::EvaluationArgs,
    /// Run nothing: summarise and plot the runs already finished in --out
    /// (e.g. while a study is still running, or one that was stopped).
    #[arg(long)]
    pub summary_only: bool,
}

/// Parses a method name.
pub fn parse_method(s: &str) -> anyhow::Result<Method> {
    let s = s.trim();
    match Method::from_name(s) {
        Some(m) => Ok(m),
        None => bail!("unknown method {s:?} (known: standard, integral, derivative)"),
    }
}
