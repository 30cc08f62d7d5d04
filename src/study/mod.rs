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

pub mod plot;
pub mod problem;
pub mod stats;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, bail};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::core::CoreError;
use crate::core::data::Transitions;
pub use crate::core::gp::sparse::SparseOptions;
use crate::core::optimize::Budget;
use crate::core::pilco::{
    LoopConfig, LoopReport, ModelTrainer, Stage, TrainedModel, resume_learning_loop,
};
use crate::core::relations::{Kappa, Method, Relation};
use stats::{BoxStats, median};

/// Version of the run and summary files.
pub const FORMAT: u32 = 1;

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
    /// Run nothing: summarise and plot the runs already finished in --out
    /// (e.g. while a study is still running, or one that was stopped).
    #[arg(long)]
    pub summary_only: bool,
}

/// A study's settings with every option resolved (defaults included): the
/// one form of a study's options, which `pilcod study`'s command line
/// ([`StudySpec::from_args`]) and `POST /v1/studies` each convert into once,
/// and [`StudyPlan::new`] turns into the runs. Stored as `studies.spec`, so a
/// requeued study runs with exactly the settings its finished runs were
/// made with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudySpec {
    pub system: String,
    /// Method names (standard, integral, derivative), in the figures' order.
    pub methods: Vec<String>,
    pub seeds: u64,
    pub first_seed: u64,
    pub iterations: usize,
    /// Σ_κ options (rows from before the one Σ_κ shape hold the CLI's
    /// strings, `learned`, `1e-8`, `x100`: [`crate::stored::kappa_list`]).
    #[serde(deserialize_with = "crate::stored::kappa_list")]
    pub sigma_kappa: Vec<Kappa>,
    /// `None`: the system's horizon.
    pub horizon: Option<usize>,
    pub initial_rollouts: usize,
    pub policy_line_searches: u64,
    pub policy_evaluations: u64,
    pub train_line_searches: u64,
    pub train_evaluations: u64,
    /// `None`: full GPs throughout.
    pub sparse: Option<SparseOptions>,
    /// Threads `pilcod study` spreads the runs over (the server spreads
    /// them over its workers instead).
    pub threads: usize,
    /// Fresh policy starts per iteration (specs from before this option: 0).
    #[serde(default)]
    pub fresh_starts: usize,
    /// Runs in the plan (seeds × (method, Σ_κ option) pairs; 0 until
    /// counted by [`StudyPlan::new`]).
    pub runs: usize,
    /// Relations of the reconstructed methods' pairs (specs from before
    /// this option: eq. 8's trapezoid).
    #[serde(default = "default_relations")]
    pub relations: Vec<Relation>,
}

fn default_relations() -> Vec<Relation> {
    vec![Relation::Trapezoid]
}

impl StudySpec {
    /// A study of `system` with no option given: the system's reference
    /// scenario ([`crate::sim::System::scenario`], e.g. PILCO's unicycle),
    /// then the generic defaults — all three methods, 10 seeds from seed 1,
    /// 10 iterations, learned Σ_κ, eq. 8's trapezoid, the system's horizon,
    /// 1 random rollout, 50 line searches / 100 evaluations per policy
    /// optimisation and 100 / 200 per GP training, sparse models with
    /// [`SparseOptions::default`], 1 fresh start, the machine's cores.
    /// Fails on an unknown system.
    pub fn defaults(system: &str) -> anyhow::Result<Self> {
        let sc = crate::sim::by_name(system, crate::sim::Variant::Paper)
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .scenario();
        Ok(Self {
            system: system.to_string(),
            methods: ["standard", "integral", "derivative"]
                .map(String::from)
                .to_vec(),
            seeds: 10,
            first_seed: 1,
            iterations: sc.iterations.unwrap_or(10),
            sigma_kappa: vec![Kappa::Learned],
            horizon: None,
            initial_rollouts: sc.initial_rollouts.unwrap_or(1),
            policy_line_searches: sc.policy_line_searches.unwrap_or(50),
            policy_evaluations: sc.policy_evaluations.unwrap_or(100),
            train_line_searches: sc.train_line_searches.unwrap_or(100),
            train_evaluations: sc.train_evaluations.unwrap_or(200),
            sparse: Some(sc.sparse.unwrap_or_default()),
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            fresh_starts: sc.fresh_starts.unwrap_or(1),
            runs: 0,
            relations: default_relations(),
        })
    }

    /// `pilcod study`'s command line: each option given, else
    /// [`StudySpec::defaults`].
    pub fn from_args(args: &StudyArgs) -> anyhow::Result<Self> {
        let d = Self::defaults(&args.system)?;
        let ds = d.sparse.unwrap_or_default();
        Ok(Self {
            methods: args.methods.clone().unwrap_or(d.methods),
            seeds: args.seeds.unwrap_or(d.seeds),
            first_seed: args.first_seed.unwrap_or(d.first_seed),
            iterations: args.iterations.unwrap_or(d.iterations),
            sigma_kappa: args.sigma_kappa.clone().unwrap_or(d.sigma_kappa),
            relations: args.relation.clone().unwrap_or(d.relations),
            horizon: args.horizon,
            initial_rollouts: args.initial_rollouts.unwrap_or(d.initial_rollouts),
            policy_line_searches: args.policy_line_searches.unwrap_or(d.policy_line_searches),
            policy_evaluations: args.policy_evaluations.unwrap_or(d.policy_evaluations),
            train_line_searches: args.train_line_searches.unwrap_or(d.train_line_searches),
            train_evaluations: args.train_evaluations.unwrap_or(d.train_evaluations),
            sparse: (!args.no_sparse).then_some(SparseOptions {
                threshold: args.sparse_threshold.unwrap_or(ds.threshold),
                inducing: args.inducing.unwrap_or(ds.inducing),
                subset: args.sparse_subset.unwrap_or(ds.subset),
                seed: args.sparse_seed.unwrap_or(ds.seed),
                ..ds
            }),
            threads: args.threads.unwrap_or(d.threads),
            fresh_starts: args.fresh_starts.unwrap_or(d.fresh_starts),
            ..d
        })
    }
}

/// Parses a method name.
pub fn parse_method(s: &str) -> anyhow::Result<Method> {
    let s = s.trim();
    match Method::from_name(s) {
        Some(m) => Ok(m),
        None => bail!("unknown method {s:?} (known: standard, integral, derivative)"),
    }
}

/// Optimiser limits as recorded in the run files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BudgetSettings {
    pub max_line_searches: u64,
    pub max_evaluations: u64,
    pub max_restarts: usize,
}

impl BudgetSettings {
    /// These limits over the policy optimiser's other defaults.
    pub fn budget(&self) -> Budget {
        self.budget_over(Budget::default())
    }

    /// These limits over `base`'s other settings (e.g. the model
    /// trainer's L-BFGS memory, `TrainOptions::default().budget`).
    pub fn budget_over(&self, base: Budget) -> Budget {
        Budget {
            max_line_searches: self.max_line_searches,
            max_evaluations: self.max_evaluations,
            max_restarts: self.max_restarts,
            ..base
        }
    }
}

/// What every run of a study shares; a run file is reused only if its
/// settings equal the study's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    pub system: String,
    pub iterations: usize,
    /// `None`: the system's default.
    pub horizon: Option<usize>,
    pub initial_rollouts: usize,
    pub policy_budget: BudgetSettings,
    pub train_budget: BudgetSettings,
    /// `None`: full GPs throughout.
    pub sparse: Option<SparseOptions>,
    /// Fresh policy starts per iteration (absent in older run files: 0).
    #[serde(default)]
    pub fresh_starts: usize,
}

/// One run of a study.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    pub settings: RunSettings,
    pub method: Method,
    /// Ignored for the standard method.
    pub sigma_kappa: Kappa,
    /// The pairs' relation; ignored for the standard method.
    pub relation: Relation,
    pub seed: u64,
}

/// (method, Σ_κ label): one column of the figures.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct GroupKey {
    pub method: String,
    /// `none` for the standard method.
    pub sigma_kappa: String,
}

impl GroupKey {
    pub fn label(&self) -> String {
        if self.sigma_kappa == "none" {
            self.method.clone()
        } else {
            format!("{} (Σκ {})", self.method, self.sigma_kappa)
        }
    }
}

impl RunSpec {
    /// The method's label `<method>` (trapezoid relation, as before
    /// relations existed, and standard), else `<method>+<relation>`.
    pub fn group(&self) -> GroupKey {
        GroupKey {
            method: if self.method == Method::Standard || self.relation == Relation::Trapezoid {
                self.method.name().to_string()
            } else {
                format!("{}+{}", self.method.name(), self.relation.name())
            },
            sigma_kappa: if self.method == Method::Standard {
                "none".into()
            } else {
                self.sigma_kappa.label()
            },
        }
    }

    /// `<method>-<sigma>-seed<k>.json`.
    pub fn file_name(&self) -> String {
        let g = self.group();
        format!("{}-{}-seed{}.json", g.method, g.sigma_kappa, self.seed)
    }

    pub fn loop_config(&self) -> LoopConfig {
        LoopConfig {
            iterations: self.settings.iterations,
            initial_rollouts: self.settings.initial_rollouts,
            horizon: self.settings.horizon,
            budget: self.settings.policy_budget.budget(),
            fresh_starts: self.settings.fresh_starts,
            ..LoopConfig::default()
        }
    }
}

/// One learning iteration of a run, as recorded.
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

/// Builds the runs' learning problems (plant, trainer, policy, cost).
pub trait ProblemFactory: Sync {
    fn build(&self, spec: &RunSpec) -> Result<crate::core::pilco::LearningProblem, CoreError>;
}

/// A validated study.
#[derive(Debug, Clone)]
pub struct StudyPlan {
    pub settings: RunSettings,
    pub runs: Vec<RunSpec>,
    pub out: PathBuf,
    pub threads: usize,
    /// The command line, recorded in the summary.
    pub command: String,
    /// Only summarise what is finished (`--summary-only`).
    pub summary_only: bool,
}

impl StudyPlan {
    /// Validates a study's settings into its list of runs, writing into
    /// `out`; the plan's command is this process's command line.
    pub fn new(spec: &StudySpec, out: PathBuf) -> anyhow::Result<Self> {
        if spec.seeds == 0 || spec.iterations == 0 {
            bail!("--seeds and --iterations must be at least 1");
        }
        if spec.methods.is_empty() {
            bail!("--methods must name at least one method");
        }
        let methods = spec
            .methods
            .iter()
            .map(|m| parse_method(m))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let sigmas = &spec.sigma_kappa;
        if sigmas.is_empty() {
            bail!("--sigma-kappa must give at least one option");
        }
        if spec.relations.is_empty() {
            bail!("--relation must give at least one relation");
        }
        let mut names = std::collections::HashSet::new();
        if let Some(dup) = spec.relations.iter().find(|r| !names.insert(r.name())) {
            bail!("--relation: {} is given twice", dup.name());
        }
        let settings = RunSettings {
            system: spec.system.clone(),
            iterations: spec.iterations,
            horizon: spec.horizon,
            initial_rollouts: spec.initial_rollouts,
            policy_budget: BudgetSettings {
                max_line_searches: spec.policy_line_searches,
                max_evaluations: spec.policy_evaluations,
                max_restarts: Budget::default().max_restarts,
            },
            train_budget: BudgetSettings {
                max_line_searches: spec.train_line_searches,
                max_evaluations: spec.train_evaluations,
                max_restarts: 3,
            },
            sparse: spec.sparse,
            fresh_starts: spec.fresh_starts,
        };
        let mut runs = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for seed in spec.first_seed..spec.first_seed + spec.seeds {
            for &method in &methods {
                let (options, relations): (&[Kappa], &[Relation]) = if method == Method::Standard {
                    (&[Kappa::Learned], &[Relation::Trapezoid])
                } else {
                    (sigmas, &spec.relations)
                };
                for relation in relations {
                    for &sigma_kappa in options {
                        let spec = RunSpec {
                            settings: settings.clone(),
                            method,
                            sigma_kappa,
                            relation: relation.clone(),
                            seed,
                        };
                        if seen.insert(spec.file_name()) {
                            runs.push(spec);
                        }
                    }
                }
            }
        }
        Ok(Self {
            settings,
            runs,
            out,
            threads: spec.threads.max(1),
            command: std::env::args().collect::<Vec<_>>().join(" "),
            summary_only: false,
        })
    }

    /// `pilcod study`'s plan: [`StudySpec::from_args`], then [`StudyPlan::new`].
    pub fn from_args(args: &StudyArgs) -> anyhow::Result<Self> {
        let mut plan = Self::new(&StudySpec::from_args(args)?, args.out.clone())?;
        plan.summary_only = args.summary_only;
        Ok(plan)
    }

    fn runs_dir(&self) -> PathBuf {
        self.out.join("runs")
    }

    fn checkpoints_dir(&self) -> PathBuf {
        self.out.join("checkpoints")
    }
}

/// What a run's checkpoint is tied to: the study's settings and the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub settings: RunSettings,
    pub method: String,
    pub sigma_kappa: String,
    pub seed: u64,
}

impl RunSpec {
    pub fn identity(&self) -> RunIdentity {
        let g = self.group();
        RunIdentity {
            settings: self.settings.clone(),
            method: g.method,
            sigma_kappa: g.sigma_kappa,
            seed: self.seed,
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

pub use crate::checkpoint::write_atomic;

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
            crate::checkpoint::save(checkpoint, &identity, elapsed, &t, c)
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
