//! The numeric limits of the API's inputs, in one place. The validators
//! check against these constants (and the configured `--max-*` limits), and
//! the OpenAPI document states them: [`documented`] lists every limit the
//! document carries, and [`super::openapi`] writes each into the schema it
//! names, so the document and the validators cannot disagree unless a
//! validator stops using its constant, which `tests/api/shape.rs`
//! (`documented_limits_match_the_validators`) catches by probing every
//! entry of [`documented`] at its boundary and one step beyond.
//!
//! Besides these, `openapi` writes a few bounds that are one value over a
//! list of places, each stated once there: ±`validate::MAX_ABS` on every
//! other request number, `--max-dim` − 1 on state indices, `MAX_SEED` on
//! seeds, two items in a pair.

use crate::config::Config;

/// Longest name accepted (datasets, states), in characters.
pub const MAX_NAME_CHARS: usize = 256;
/// Most items per page of a list.
pub const MAX_LIST_LIMIT: i64 = 1000;
/// Most line searches (L-BFGS iterations) of one policy optimisation.
pub const MAX_POLICY_LINE_SEARCHES: u64 = 1000;
/// Most objective evaluations of one policy optimisation.
pub const MAX_POLICY_EVALUATIONS: u64 = 3000;
/// Most restarts of a policy optimisation after a failed line search.
pub const MAX_POLICY_RESTARTS: usize = 20;
/// Most L-BFGS iterations per GP output when training a model.
pub const MAX_TRAIN_ITERS: u64 = 2000;
/// Most objective evaluations per GP output when training a model.
pub const MAX_TRAIN_EVALUATIONS: u64 = 5000;
/// Most restarts of a model's training after a failed line search.
pub const MAX_TRAIN_RESTARTS: usize = 10;
/// Most RBF centres of a policy.
pub const MAX_CENTRES: usize = 500;
/// Most random rollouts before a learning loop's first iteration.
pub const MAX_INITIAL_ROLLOUTS: usize = 50;
/// Most fresh-start policy optimisations per learning iteration.
pub const MAX_FRESH_STARTS: usize = 10;
/// Most particles of a learning loop's particle evaluation
/// (`evaluation.particles` of an experiment).
pub const MAX_PARTICLES: usize = 1000;
/// Most inducing inputs of a sparse model (and at most
/// `--max-training-points`).
pub const MAX_INDUCING: usize = 1000;
/// Fewest transitions a sparse model's hyperparameters train on.
pub const MIN_SPARSE_SUBSET: usize = 2;
/// Most Σ_κ options, and most relations, of one study.
pub const MAX_STUDY_OPTIONS: usize = 20;
/// Largest fixed σ_κ² (or, in the deprecated `fixed_std`, σ_κ) or
/// inflation factor accepted (σ_κ up to 1e3: far beyond any physical
/// state's scale; larger values only overflow kernels).
pub const MAX_SIGMA_KAPPA: f64 = 1e6;

/// A JSON Schema keyword that bounds a value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Keyword {
    Minimum,
    Maximum,
    ExclusiveMinimum,
    MinLength,
    MaxLength,
    MinItems,
    MaxItems,
}

impl Keyword {
    /// The keyword as JSON Schema spells it.
    pub fn name(self) -> &'static str {
        match self {
            Keyword::Minimum => "minimum",
            Keyword::Maximum => "maximum",
            Keyword::ExclusiveMinimum => "exclusiveMinimum",
            Keyword::MinLength => "minLength",
            Keyword::MaxLength => "maxLength",
            Keyword::MinItems => "minItems",
            Keyword::MaxItems => "maxItems",
        }
    }
}

/// Where a documented limit sits in the OpenAPI document.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// `property` of the component schema `schema`; `items` puts the
    /// keyword on the property's array items instead.
    Property {
        schema: &'static str,
        property: &'static str,
        items: bool,
    },
    /// The query parameter `name` of every operation that takes it.
    Query { name: &'static str },
    /// The schema at `pointer` below `/components/schemas`, where the
    /// limit sits on no property of a component: a `oneOf` variant, a
    /// variant's property, an array's items.
    Schema { pointer: &'static str },
}

/// One limit as the document states it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Documented {
    pub target: Target,
    pub keyword: Keyword,
    pub value: f64,
}

/// Every numeric limit the OpenAPI document states, with the values a
/// server of `config` enforces.
pub fn documented(config: &Config) -> Vec<Documented> {
    use Keyword::*;
    let p = |schema, property, keyword, value: f64| Documented {
        target: Target::Property {
            schema,
            property,
            items: false,
        },
        keyword,
        value,
    };
    let items = |schema, property, keyword, value: f64| Documented {
        target: Target::Property {
            schema,
            property,
            items: true,
        },
        keyword,
        value,
    };
    let s = |pointer, keyword, value: f64| Documented {
        target: Target::Schema { pointer },
        keyword,
        value,
    };
    let max_dim = config.max_dim as f64;
    let max_horizon = config.max_horizon as f64;
    let max_points = config.max_training_points as f64;
    let max_iterations = config.max_iterations as f64;
    let max_upload = config.max_upload_transitions as f64;
    let mut out = vec![
        Documented {
            target: Target::Query { name: "limit" },
            keyword: Minimum,
            value: 1.0,
        },
        Documented {
            target: Target::Query { name: "limit" },
            keyword: Maximum,
            value: MAX_LIST_LIMIT as f64,
        },
        p("CreateDataset", "name", MinLength, 1.0),
        p("CreateDataset", "name", MaxLength, MAX_NAME_CHARS as f64),
        items("CreateDataset", "state_names", MinLength, 1.0),
        items(
            "CreateDataset",
            "state_names",
            MaxLength,
            MAX_NAME_CHARS as f64,
        ),
        p("CreateDataset", "state_dim", Minimum, 1.0),
        p("CreateDataset", "state_dim", Maximum, max_dim),
        p("CreateDataset", "action_dim", Minimum, 0.0),
        p("CreateDataset", "action_dim", Maximum, max_dim),
        p("CreateDataset", "dt", ExclusiveMinimum, 0.0),
        // A rollout: a trajectory of T + 1 states and T actions, 1 ≤ T ≤
        // --max-upload-transitions (T = states − 1 is a cross-field rule),
        // or 1 … --max-upload-transitions transitions.
        p("CreateRollout", "states", MinItems, 2.0),
        p("CreateRollout", "states", MaxItems, max_upload + 1.0),
        p("CreateRollout", "actions", MinItems, 1.0),
        p("CreateRollout", "actions", MaxItems, max_upload),
        p("CreateRollout", "transitions", MinItems, 1.0),
        p("CreateRollout", "transitions", MaxItems, max_upload),
        p("PredictRequest", "horizon", Minimum, 1.0),
        p("PredictRequest", "horizon", Maximum, max_horizon),
        p("OptimizePolicyRequest", "horizon", Minimum, 1.0),
        p("OptimizePolicyRequest", "horizon", Maximum, max_horizon),
        p("BudgetDto", "restarts", Maximum, MAX_POLICY_RESTARTS as f64),
        p("PolicySpecDto", "centres", Minimum, 1.0),
        p("PolicySpecDto", "centres", Maximum, MAX_CENTRES as f64),
        p("TrainingDto", "max_iters", Minimum, 1.0),
        p("TrainingDto", "max_iters", Maximum, MAX_TRAIN_ITERS as f64),
        p("TrainingDto", "max_evaluations", Minimum, 1.0),
        p(
            "TrainingDto",
            "max_evaluations",
            Maximum,
            MAX_TRAIN_EVALUATIONS as f64,
        ),
        p(
            "TrainingDto",
            "restarts",
            Maximum,
            MAX_TRAIN_RESTARTS as f64,
        ),
        p("SparseDto", "inducing", Minimum, 1.0),
        p("SparseDto", "inducing", Maximum, MAX_INDUCING as f64),
        p("SparseDto", "threshold", Maximum, max_points),
        p("SparseDto", "subset", Minimum, MIN_SPARSE_SUBSET as f64),
        p("SparseDto", "subset", Maximum, max_points),
        // `validate::positive` (> 0) where the derive cannot say so.
        items("HyperparametersDto", "lengthscales", ExclusiveMinimum, 0.0),
        p("HyperparametersDto", "signal_std", ExclusiveMinimum, 0.0),
        p("HyperparametersDto", "noise_std", ExclusiveMinimum, 0.0),
        s("ActionBoundDto/oneOf/0", ExclusiveMinimum, 0.0),
        s("CostDto/oneOf/0/properties/width", ExclusiveMinimum, 0.0),
        s("CostDto/oneOf/1/properties/width", ExclusiveMinimum, 0.0),
        s("CostDto/oneOf/1/properties/length", ExclusiveMinimum, 0.0),
        // The saturating cost's diagonal weights (≥ 0).
        s("CostWeightsDto/oneOf/0/items", Minimum, 0.0),
    ];
    // Σ_κ (`options::SigmaKappaDto`): fixed variances (and the deprecated
    // standard deviations) in [0, MAX_SIGMA_KAPPA], factors in
    // (0, MAX_SIGMA_KAPPA]; lists of one value per reconstructed state not
    // empty.
    for pointer in [
        "OneOrMany/oneOf/0",
        "OneOrMany/oneOf/1/items",
        "SigmaKappaDto/oneOf/3",
        "SigmaKappaDto/oneOf/4/anyOf/0/properties/fixed_std/items",
    ] {
        out.extend([
            s(pointer, Minimum, 0.0),
            s(pointer, Maximum, MAX_SIGMA_KAPPA),
        ]);
    }
    for pointer in [
        "SigmaKappaDto/oneOf/2/properties/factor",
        "SigmaKappaDto/oneOf/4/anyOf/1/properties/inflate",
    ] {
        out.extend([
            s(pointer, ExclusiveMinimum, 0.0),
            s(pointer, Maximum, MAX_SIGMA_KAPPA),
        ]);
    }
    out.extend([
        s("OneOrMany/oneOf/1", MinItems, 1.0),
        s(
            "SigmaKappaDto/oneOf/4/anyOf/0/properties/fixed_std",
            MinItems,
            1.0,
        ),
    ]);
    // A policy optimisation's budget, on its own (`POST /v1/policies/optimize`)
    // and per learning-loop iteration (experiments, studies): the same limits.
    for schema in ["BudgetDto", "LoopBudgetDto"] {
        out.extend([
            p(schema, "line_searches", Minimum, 1.0),
            p(
                schema,
                "line_searches",
                Maximum,
                MAX_POLICY_LINE_SEARCHES as f64,
            ),
            p(schema, "evaluations", Minimum, 1.0),
            p(
                schema,
                "evaluations",
                Maximum,
                MAX_POLICY_EVALUATIONS as f64,
            ),
        ]);
    }
    for schema in ["CreateExperiment", "CreateStudy"] {
        out.extend([
            p(schema, "iterations", Minimum, 1.0),
            p(schema, "iterations", Maximum, max_iterations),
            p(schema, "horizon", Minimum, 1.0),
            p(schema, "horizon", Maximum, max_horizon),
            p(schema, "initial_rollouts", Minimum, 1.0),
            p(
                schema,
                "initial_rollouts",
                Maximum,
                MAX_INITIAL_ROLLOUTS as f64,
            ),
            p(schema, "fresh_starts", Maximum, MAX_FRESH_STARTS as f64),
        ]);
    }
    out.extend([
        p("CreateExperiment", "centres", Minimum, 1.0),
        p("CreateExperiment", "centres", Maximum, MAX_CENTRES as f64),
        s("EvaluationDto/oneOf/1/properties/particles", Minimum, 1.0),
        s(
            "EvaluationDto/oneOf/1/properties/particles",
            Maximum,
            MAX_PARTICLES as f64,
        ),
        p("CreateStudy", "seeds", Minimum, 1.0),
        p(
            "CreateStudy",
            "seeds",
            Maximum,
            config.max_study_iterations as f64,
        ),
        p("CreateStudy", "threads", Minimum, 1.0),
        p("CreateStudy", "sigma_kappa", MinItems, 1.0),
        p(
            "CreateStudy",
            "sigma_kappa",
            MaxItems,
            MAX_STUDY_OPTIONS as f64,
        ),
        p("CreateStudy", "relations", MinItems, 1.0),
        p("CreateStudy", "methods", MinItems, 1.0),
    ]);
    out
}
