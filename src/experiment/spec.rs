//! An experiment's settings: [`ExperimentSpec`], the one form of them from
//! a request to the learning problem.
//!
//! `pilcod experiment`'s command line ([`super::ExperimentArgs::parse_cli`])
//! and `POST /v1/experiments` each convert into it once; the job stores it
//! as `experiments.spec` and runs it as it is ([`super::learning_problem`],
//! [`ExperimentSpec::loop_config`], [`ExperimentSpec::identity`]). Rows
//! stored before it (flat budget fields, older Σ_κ shapes, options that did
//! not exist yet) keep decoding to the settings they ran with.

use crate::core::particles::PolicyEvaluation;
use serde::{Deserialize, Serialize};

use crate::core::dynamics::TrainOptions;
use crate::core::gp::sparse::SparseOptions;
use crate::core::optimize::Budget;
use crate::core::pilco::LoopConfig;
use crate::core::relations::{Kappa, Method, Relation};
use crate::sim::{self, Variant};

/// Everything that decides an experiment's numbers, every option resolved:
/// a learning loop of `method` models on the built-in `system`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "StoredSpec")]
pub struct ExperimentSpec {
    /// A name known to [`crate::sim::by_name`] (`sim::SYSTEM_NAMES`).
    pub system: String,
    /// Standard, integral or derivative.
    pub method: Method,
    /// Learning iterations after the random rollouts.
    pub iterations: usize,
    /// Seeds the simulator noise, the random rollouts and the policy's
    /// initial parameters.
    pub seed: u64,
    /// Prediction and rollout horizon (steps); `None`: the system's.
    pub horizon: Option<usize>,
    /// Random rollouts before the first iteration.
    pub initial_rollouts: usize,
    /// RBF centres; `None`: the system's ([`crate::sim::System::policy_class`]).
    pub centres: Option<usize>,
    /// Policy optimisation budget per iteration.
    pub policy_budget: Budget,
    /// Budget of each GP (or pair) training optimisation.
    pub train_budget: Budget,
    /// Σ_κ of the reconstructed states (ignored by the standard method).
    pub sigma_kappa: Kappa,
    /// The relation of every position–velocity pair (ignored by the
    /// standard method).
    pub relation: Relation,
    /// Go sparse (FITC) above a training-set size; `None`: never. Its seed
    /// is added to the run's ([`SparseOptions::seeded_by`]).
    pub sparse: Option<SparseOptions>,
    /// Policy optimisations per iteration from fresh random policies besides
    /// the warm start ([`LoopConfig::fresh_starts`]).
    pub fresh_starts: usize,
    /// How J is evaluated while the policy is optimised
    /// ([`LoopConfig::evaluation`]); moment matching (PILCO) is not written
    /// out, so the specs and checkpoints stored before this option read and
    /// write as they did.
    #[serde(default, skip_serializing_if = "PolicyEvaluation::is_default")]
    pub evaluation: PolicyEvaluation,
}

/// Particles of a particle evaluation when none are asked for
/// (`--particles`, `evaluation.particles` of `POST /v1/experiments`).
pub const DEFAULT_PARTICLES: usize = 50;

impl ExperimentSpec {
    /// The particle evaluation an experiment asks for with `particles`
    /// (absent: [`DEFAULT_PARTICLES`]): its random numbers seeded by the
    /// run's `seed` (new ones each iteration,
    /// [`PolicyEvaluation::for_iteration`]), the policy seeing each state
    /// through the learned measurement noise. The command line and the API
    /// both build it here.
    pub fn particle_evaluation(particles: Option<usize>, seed: u64) -> PolicyEvaluation {
        PolicyEvaluation::Particles(crate::core::particles::ParticleOptions {
            particles: particles.unwrap_or(DEFAULT_PARTICLES),
            seed,
            observation_noise: true,
        })
    }

    /// The generic defaults, for any system: the standard method, 10
    /// iterations, seed 1, the system's horizon and policy, 1 random
    /// rollout, [`Budget::default`] per policy optimisation (150 line
    /// searches, 400 evaluations) and [`TrainOptions::default`]'s budget per
    /// GP training (150, 300), learned Σ_κ, eq. 8's trapezoid, sparse
    /// models with [`SparseOptions::default`], 1 fresh start.
    ///
    /// The command line and `POST /v1/experiments` fill absent options from
    /// [`Self::defaults`], which takes the system's scenario over these.
    pub fn generic(system: &str) -> Self {
        Self {
            system: system.to_string(),
            method: Method::Standard,
            iterations: 10,
            seed: 1,
            horizon: None,
            initial_rollouts: 1,
            centres: None,
            policy_budget: Budget::default(),
            train_budget: TrainOptions::default().budget,
            sigma_kappa: Kappa::Learned,
            relation: Relation::Trapezoid,
            sparse: Some(SparseOptions::default()),
            fresh_starts: 1,
            evaluation: PolicyEvaluation::MOMENT_MATCHING,
        }
    }

    /// An experiment on `system` with no option given, as `pilcod
    /// experiment <system>` and `POST /v1/experiments` (its sparse settings
    /// capped by the server's `max_training_points`) run it: the system's
    /// reference scenario
    /// ([`crate::sim::System::scenario`], e.g. PILCO's unicycle), then
    /// [`Self::generic`]. Fails on an unknown system.
    pub fn defaults(system: &str) -> Result<Self, sim::SimError> {
        let sc = sim::by_name(system, Variant::Paper)?.scenario();
        let d = Self::generic(system);
        Ok(Self {
            iterations: sc.iterations.unwrap_or(d.iterations),
            initial_rollouts: sc.initial_rollouts.unwrap_or(d.initial_rollouts),
            policy_budget: Budget {
                max_line_searches: sc
                    .policy_line_searches
                    .unwrap_or(d.policy_budget.max_line_searches),
                max_evaluations: sc
                    .policy_evaluations
                    .unwrap_or(d.policy_budget.max_evaluations),
                ..d.policy_budget
            },
            train_budget: Budget {
                max_line_searches: sc
                    .train_line_searches
                    .unwrap_or(d.train_budget.max_line_searches),
                max_evaluations: sc
                    .train_evaluations
                    .unwrap_or(d.train_budget.max_evaluations),
                ..d.train_budget
            },
            sparse: Some(sc.sparse.unwrap_or_default()),
            fresh_starts: sc.fresh_starts.unwrap_or(d.fresh_starts),
            ..d
        })
    }

    /// What a checkpoint of this run must agree with: every setting that
    /// changes its numbers, except the number of iterations (a run may be
    /// continued further than first asked).
    pub fn identity(&self) -> RunIdentity {
        RunIdentity {
            system: self.system.clone(),
            method: self.method.name().to_string(),
            seed: self.seed,
            horizon: self.horizon,
            initial_rollouts: self.initial_rollouts,
            centres: self.centres,
            policy_budget: self.policy_budget.clone(),
            train_budget: self.train_budget.clone(),
            sigma_kappa: self.sigma_kappa.label(),
            relation: self.relation.clone(),
            sparse: self.sparse,
            fresh_starts: self.fresh_starts,
            evaluation: self.evaluation,
        }
    }

    /// The loop's settings, its policy starts on up to `threads` threads
    /// (results do not depend on it).
    pub fn loop_config(&self, threads: usize) -> LoopConfig {
        LoopConfig {
            iterations: self.iterations,
            initial_rollouts: self.initial_rollouts,
            horizon: self.horizon,
            budget: self.policy_budget.clone(),
            fresh_starts: self.fresh_starts,
            threads,
            evaluation: self.evaluation,
        }
    }
}

/// The settings a run's checkpoint is tied to ([`ExperimentSpec::identity`]).
/// Its serialised form is what checkpoints already stored hold: a requeued
/// experiment, or a `--checkpoint` file, written before a change must still
/// be accepted after it, so its fields and their forms stay.
///
/// It is [`ExperimentSpec`] without `iterations`, on purpose a type of its
/// own rather than the spec itself: a checkpoint of a run asked for N
/// iterations stays valid for the same run asked for more (the loop
/// continues from it), and Σ_κ is kept in its older text form
/// ([`Kappa::label`]) that stored checkpoints hold. Folding it into the spec
/// would reject every checkpoint already written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub system: String,
    pub method: String,
    pub seed: u64,
    pub horizon: Option<usize>,
    pub initial_rollouts: usize,
    pub centres: Option<usize>,
    pub policy_budget: Budget,
    pub train_budget: Budget,
    /// [`Kappa::label`].
    pub sigma_kappa: String,
    pub relation: Relation,
    pub sparse: Option<SparseOptions>,
    pub fresh_starts: usize,
    /// Absent (moment matching) in checkpoints written before this option.
    #[serde(default, skip_serializing_if = "PolicyEvaluation::is_default")]
    pub evaluation: PolicyEvaluation,
}

/// `experiments.spec` in any stored form: [`ExperimentSpec`] as serde
/// writes it, or a row from before it, whose budgets were four flat
/// numbers (`policy_line_searches`, `policy_evaluations`,
/// `train_line_searches`, `train_evaluations`) over [`Budget::default`]'s
/// and [`TrainOptions::default`]'s restarts and memory, and which may lack
/// the options added since.
#[derive(Deserialize)]
struct StoredSpec {
    system: String,
    method: Method,
    iterations: usize,
    seed: u64,
    horizon: Option<usize>,
    initial_rollouts: usize,
    centres: Option<usize>,
    policy_budget: Option<Budget>,
    train_budget: Option<Budget>,
    policy_line_searches: Option<u64>,
    policy_evaluations: Option<u64>,
    train_line_searches: Option<u64>,
    train_evaluations: Option<u64>,
    /// Rows from before this option: learned; rows from before the one
    /// Σ_κ shape: `{"fixed_variance": v}` and `{"inflate": f}`, read by
    /// [`crate::stored::kappa`].
    #[serde(default, deserialize_with = "crate::stored::kappa")]
    sigma_kappa: Kappa,
    /// Rows from before this option ran with [`SparseOptions::default`].
    #[serde(default = "default_sparse")]
    sparse: Option<SparseOptions>,
    /// Rows from before this option: 0, PILCO's warm start only.
    #[serde(default)]
    fresh_starts: usize,
    /// Rows from before this option: eq. 8's trapezoid.
    #[serde(default = "default_relation")]
    relation: Relation,
    /// Rows from before this option: moment matching.
    #[serde(default)]
    evaluation: PolicyEvaluation,
}

fn default_relation() -> Relation {
    Relation::Trapezoid
}

fn default_sparse() -> Option<SparseOptions> {
    Some(SparseOptions::default())
}

/// A budget as stored: whole, or (rows from before [`ExperimentSpec`]) its
/// two limits over `base`'s other settings.
fn stored_budget(
    field: &str,
    whole: Option<Budget>,
    line_searches: Option<u64>,
    evaluations: Option<u64>,
    base: Budget,
) -> Result<Budget, String> {
    match (whole, line_searches, evaluations) {
        (Some(b), None, None) => Ok(b),
        (None, Some(max_line_searches), Some(max_evaluations)) => Ok(Budget {
            max_line_searches,
            max_evaluations,
            ..base
        }),
        (None, _, _) => Err(format!(
            "missing field `{field}_budget` (or `{field}_line_searches` and `{field}_evaluations`)"
        )),
        (Some(_), _, _) => Err(format!(
            "`{field}_budget` and `{field}_line_searches`/`{field}_evaluations` both given"
        )),
    }
}

impl TryFrom<StoredSpec> for ExperimentSpec {
    type Error = String;

    fn try_from(s: StoredSpec) -> Result<Self, String> {
        Ok(Self {
            policy_budget: stored_budget(
                "policy",
                s.policy_budget,
                s.policy_line_searches,
                s.policy_evaluations,
                Budget::default(),
            )?,
            train_budget: stored_budget(
                "train",
                s.train_budget,
                s.train_line_searches,
                s.train_evaluations,
                TrainOptions::default().budget,
            )?,
            system: s.system,
            method: s.method,
            iterations: s.iterations,
            seed: s.seed,
            horizon: s.horizon,
            initial_rollouts: s.initial_rollouts,
            centres: s.centres,
            sigma_kappa: s.sigma_kappa,
            relation: s.relation,
            sparse: s.sparse,
            fresh_starts: s.fresh_starts,
            evaluation: s.evaluation,
        })
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn decode(row: &str) -> ExperimentSpec {
        serde_json::from_str(row).unwrap()
    }

    /// Rows as the code before this type stored them (the job layer's
    /// flat `ExperimentSpec`), written out literally.
    const OLDEST_ROW: &str = r#"{"system":"pendulum","method":"integral","iterations":3,"seed":7,"horizon":40,"initial_rollouts":2,"centres":12,"policy_line_searches":30,"policy_evaluations":60,"train_line_searches":40,"train_evaluations":80,"sigma_kappa":{"fixed_variance":1e-8}}"#;
    const LAST_FLAT_ROW: &str = r#"{"system":"cartpole","method":"derivative","iterations":2,"seed":3,"horizon":null,"initial_rollouts":1,"centres":null,"policy_line_searches":150,"policy_evaluations":400,"train_line_searches":150,"train_evaluations":300,"sigma_kappa":{"factor":100.0},"sparse":{"threshold":300,"inducing":200,"subset":300,"seed":4},"fresh_starts":1,"relation":"semi_implicit_euler"}"#;
    const STANDARD_ROW: &str = r#"{"system":"unicycle","method":"standard","iterations":1,"seed":1,"horizon":5,"initial_rollouts":1,"centres":null,"policy_line_searches":150,"policy_evaluations":400,"train_line_searches":150,"train_evaluations":300,"sigma_kappa":"learned","sparse":null,"fresh_starts":0,"relation":"trapezoid"}"#;

    // Reference: what the code before this type ran such a row with
    // (`ExperimentSpec::to_args`: each budget's two limits over
    // `Budget::default()` for the policy and `TrainOptions::default()`'s
    // for training; absent options as the serde defaults said).
    #[test]
    fn rows_stored_before_decode_to_what_they_ran_with() {
        let s = decode(OLDEST_ROW);
        assert_eq!(
            s,
            ExperimentSpec {
                system: "pendulum".into(),
                method: Method::Integral,
                iterations: 3,
                seed: 7,
                horizon: Some(40),
                initial_rollouts: 2,
                centres: Some(12),
                policy_budget: Budget {
                    max_line_searches: 30,
                    max_evaluations: 60,
                    max_restarts: 5,
                    memory: 100,
                },
                train_budget: Budget {
                    max_line_searches: 40,
                    max_evaluations: 80,
                    max_restarts: 3,
                    memory: 10,
                },
                sigma_kappa: Kappa::Variance(1e-8),
                relation: Relation::Trapezoid,
                sparse: Some(SparseOptions::default()),
                fresh_starts: 0,
                evaluation: PolicyEvaluation::MOMENT_MATCHING,
            }
        );
        let s = decode(LAST_FLAT_ROW);
        assert_eq!(s.method, Method::Derivative);
        assert_eq!(s.sigma_kappa, Kappa::Factor(100.0));
        assert_eq!(s.relation, Relation::SemiImplicitEuler);
        assert_eq!(
            s.sparse,
            Some(SparseOptions {
                threshold: 300,
                inducing: 200,
                subset: 300,
                seed: 4,
                ..SparseOptions::default()
            })
        );
        assert_eq!(
            (s.policy_budget, s.train_budget),
            (Budget::default(), TrainOptions::default().budget)
        );
        let s = decode(STANDARD_ROW);
        assert_eq!(
            (s.method, s.sparse, s.fresh_starts),
            (Method::Standard, None, 0)
        );
        // A row must name its budgets one way or the other.
        let mut v: serde_json::Value = serde_json::from_str(OLDEST_ROW).unwrap();
        v.as_object_mut().unwrap().remove("train_evaluations");
        let e = serde_json::from_value::<ExperimentSpec>(v).unwrap_err();
        assert!(e.to_string().contains("train_budget"), "{e}");
    }

    /// What is stored now reads back as itself, budgets whole.
    #[test]
    fn the_stored_form_round_trips() {
        let mut s = decode(LAST_FLAT_ROW);
        s.policy_budget.max_restarts = 2;
        let v = serde_json::to_value(&s).unwrap();
        assert_eq!(
            v["policy_budget"],
            json!({"max_line_searches": 150, "max_evaluations": 400, "max_restarts": 2, "memory": 100})
        );
        assert_eq!(v["method"], json!("derivative"));
        assert!(v.get("policy_line_searches").is_none());
        assert_eq!(serde_json::from_value::<ExperimentSpec>(v).unwrap(), s);
    }

    // Reference: `ExperimentSpec::to_args().identity()` of the code before
    // this type (commit 4041afc), serialised, for each row above: a
    // checkpoint stored by a running experiment must still be accepted by
    // a server of this code.
    #[test]
    fn the_checkpoint_identity_of_a_stored_row_is_unchanged() {
        for (row, want) in [
            (OLDEST_ROW, PIN_OLDEST),
            (LAST_FLAT_ROW, PIN_LAST_FLAT),
            (STANDARD_ROW, PIN_STANDARD),
        ] {
            let got = serde_json::to_value(decode(row).identity()).unwrap();
            let want: serde_json::Value = serde_json::from_str(want).unwrap();
            assert_eq!(got, want, "{row}");
            // And the identity a checkpoint holds reads back equal.
            let back: RunIdentity = serde_json::from_value(want).unwrap();
            assert_eq!(back, decode(row).identity());
        }
    }

    const PIN_OLDEST: &str = r#"{"system":"pendulum","method":"integral","seed":7,"horizon":40,"initial_rollouts":2,"centres":12,"policy_budget":{"max_line_searches":30,"max_evaluations":60,"max_restarts":5,"memory":100},"train_budget":{"max_line_searches":40,"max_evaluations":80,"max_restarts":3,"memory":10},"sigma_kappa":"fixed1e-8","relation":"trapezoid","sparse":{"threshold":400,"inducing":250,"subset":400},"fresh_starts":0}"#;
    const PIN_LAST_FLAT: &str = r#"{"system":"cartpole","method":"derivative","seed":3,"horizon":null,"initial_rollouts":1,"centres":null,"policy_budget":{"max_line_searches":150,"max_evaluations":400,"max_restarts":5,"memory":100},"train_budget":{"max_line_searches":150,"max_evaluations":300,"max_restarts":3,"memory":10},"sigma_kappa":"x100","relation":"semi_implicit_euler","sparse":{"threshold":300,"inducing":200,"subset":300,"seed":4},"fresh_starts":1}"#;
    const PIN_STANDARD: &str = r#"{"system":"unicycle","method":"standard","seed":1,"horizon":5,"initial_rollouts":1,"centres":null,"policy_budget":{"max_line_searches":150,"max_evaluations":400,"max_restarts":5,"memory":100},"train_budget":{"max_line_searches":150,"max_evaluations":300,"max_restarts":3,"memory":10},"sigma_kappa":"learned","relation":"trapezoid","sparse":null,"fresh_starts":0}"#;

    // One set of defaults: every system has them, the generic ones under
    // its scenario.
    #[test]
    fn defaults_are_the_scenario_over_the_generic_ones() {
        for &name in sim::SYSTEM_NAMES {
            let d = ExperimentSpec::defaults(name).unwrap();
            assert_eq!(d.system, name);
            assert_eq!(d.method, Method::Standard);
            if sim::by_name(name, Variant::Paper).unwrap().scenario() == Default::default() {
                assert_eq!(d, ExperimentSpec::generic(name), "{name}");
            }
        }
        assert!(ExperimentSpec::defaults("acrobot").is_err());
    }
}
