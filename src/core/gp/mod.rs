//! Gaussian-process regression with the SE-ARD kernel (MATH.md §1).
//!
//! Training (full GP and FITC) produces a [`PredictiveGp`]: the support points
//! and, per output, the weights β and the matrix `inv_k` with which both
//! deterministic prediction and moment matching (MATH.md §2) are written.
//! For the full GP the support points are the training inputs and
//! `inv_k` = K_y⁻¹; for FITC they are the inducing inputs and `inv_k` is the
//! FITC predictive matrix, so moment matching serves both unchanged.

pub mod kernel;
pub mod predict;
pub mod report;
pub mod sparse;
pub mod train;

pub use predict::{FitDiagnostics, OutputFit};

use nalgebra::{DMatrix, DVector};

/// SE-ARD hyperparameters of one output, in log space (PILCO's `hyp`
/// convention: `[log ℓ_1 … log ℓ_A, log α, log σ_ε]`).
#[derive(Debug, Clone, PartialEq)]
pub struct SeArdHyper {
    /// log ℓ_d, one per input dimension (A).
    pub log_lengthscales: DVector<f64>,
    /// log α (signal standard deviation).
    pub log_signal_std: f64,
    /// log σ_ε (noise standard deviation).
    pub log_noise_std: f64,
}

impl SeArdHyper {
    /// Number of input dimensions A.
    pub fn input_dim(&self) -> usize {
        self.log_lengthscales.len()
    }

    /// α².
    pub fn signal_var(&self) -> f64 {
        (2.0 * self.log_signal_std).exp()
    }

    /// σ_ε².
    pub fn noise_var(&self) -> f64 {
        (2.0 * self.log_noise_std).exp()
    }

    /// Diagonal of Λ⁻¹ = diag(ℓ_d⁻²) (A).
    pub fn inv_lengthscales_sq(&self) -> DVector<f64> {
        self.log_lengthscales.map(|l| (-2.0 * l).exp())
    }

    /// As PILCO's flat vector `[log ℓ; log α; log σ_ε]` (A + 2).
    pub fn to_vec(&self) -> DVector<f64> {
        let a = self.input_dim();
        let mut v = DVector::zeros(a + 2);
        v.rows_mut(0, a).copy_from(&self.log_lengthscales);
        v[a] = self.log_signal_std;
        v[a + 1] = self.log_noise_std;
        v
    }

    /// From PILCO's flat vector `[log ℓ; log α; log σ_ε]` (A + 2).
    pub fn from_slice(v: &[f64]) -> Self {
        let a = v.len() - 2;
        Self {
            log_lengthscales: DVector::from_column_slice(&v[..a]),
            log_signal_std: v[a],
            log_noise_std: v[a + 1],
        }
    }
}

/// One output of a trained GP, ready for prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictiveOutput {
    pub hyper: SeArdHyper,
    /// β (N): mean at z* is k*ᵀ β.
    pub beta: DVector<f64>,
    /// N × N, symmetric: variance at z* is α² − k*ᵀ `inv_k` k*.
    /// Full GP: K_y⁻¹. FITC: K_mm⁻¹ − (K_mm + K_mn Λ⁻¹ K_nm)⁻¹, with the
    /// ridge of `sparse::FITC_RIDGE` on K_mm.
    /// All zeros for a deterministic GP (the RBF policy).
    pub inv_k: DMatrix<f64>,
}

/// A multi-output GP (independent outputs sharing inputs) in predictive form.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictiveGp {
    /// Support points, N × A (training inputs, or FITC inducing inputs).
    pub support: DMatrix<f64>,
    /// One entry per output (E).
    pub outputs: Vec<PredictiveOutput>,
}

impl PredictiveGp {
    pub fn input_dim(&self) -> usize {
        self.support.ncols()
    }

    pub fn output_dim(&self) -> usize {
        self.outputs.len()
    }

    pub fn n_support(&self) -> usize {
        self.support.nrows()
    }
}
