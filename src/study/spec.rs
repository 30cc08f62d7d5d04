//! The one form of a study's options ([`StudySpec`]), with its defaults
//! in one place ([`StudySpec::defaults`]: the system's scenario over the
//! generic defaults) and the command line's conversion into it.

use serde::{Deserialize, Serialize};

use super::args::StudyArgs;
use crate::core::gp::sparse::SparseOptions;
use crate::core::particles::PolicyEvaluation;
use crate::core::relations::{Kappa, Relation};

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
    /// How each run scores its policies; a particle evaluation's seed is
    /// 0 here, each run seeding its own from the run's seed (specs from
    /// before this option: moment matching).
    #[serde(default)]
    pub evaluation: PolicyEvaluation,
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
    /// [`SparseOptions::default`], 1 fresh start, moment matching, the
    /// machine's cores.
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
            evaluation: PolicyEvaluation::MOMENT_MATCHING,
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
            evaluation: args.evaluation.evaluation(0)?,
            ..d
        })
    }
}
