//! The one error type of the numerical core.

use thiserror::Error;

/// Errors of the numerical core. Payloads are typed so that the edge can turn
/// them into precise messages.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CoreError {
    /// Two things that must agree in size do not.
    #[error("{what}: expected {expected}, got {got}")]
    DimensionMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A matrix that must be positive definite is not, even after jitter.
    #[error("{what} is not positive definite (jitter up to {max_jitter:e} did not help)")]
    NotPositiveDefinite { what: &'static str, max_jitter: f64 },
    /// A value is NaN or infinite.
    #[error("{what} contains a non-finite value")]
    NonFinite { what: &'static str },
    /// Too little data for the requested operation.
    #[error("not enough data: {reason}")]
    NotEnoughData { reason: String },
    /// A specification (model, policy, cost, …) is invalid.
    #[error("invalid specification: {0}")]
    InvalidSpec(String),
    /// The optimiser failed in a way it could not recover from.
    #[error("optimisation failed: {0}")]
    Optimisation(String),
    /// Storing a learning loop's checkpoint failed (the loop stops).
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// The caller asked the computation to stop (job cancellation).
    #[error("cancelled")]
    Cancelled,
}
