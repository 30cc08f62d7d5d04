//! What a sparse (FITC) training reports, shared by `train` (whose
//! report holds it) and `sparse` (which fills it) without either importing
//! the other's report.

/// What the FITC stage of [`super::sparse::fit`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseSummary {
    /// Points the hyperparameters were trained on.
    pub subset: usize,
    /// Inducing inputs actually used (M).
    pub inducing: usize,
    /// FITC negative log marginal likelihood on all n points, per output.
    pub fitc_nlml: Vec<f64>,
    /// Jitter added to K_mm per output (0 if none).
    pub jitter: Vec<f64>,
    /// What the inducing-input optimisation did (`None` if not asked for).
    pub inducing_optimisation: Option<InducingOptimisation>,
}

/// What [`super::sparse::optimise_inducing`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct InducingOptimisation {
    /// Σ over outputs of the FITC nlml at the seeded inducing inputs.
    pub initial_nlml: f64,
    /// Σ over outputs of the FITC nlml at the returned inducing inputs.
    pub final_nlml: f64,
    /// L-BFGS iterations and objective evaluations.
    pub iterations: u64,
    pub evaluations: u64,
    /// Why optimisation ended.
    pub termination: crate::core::optimize::StopReason,
}
