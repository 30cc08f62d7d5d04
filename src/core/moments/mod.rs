//! Gaussian-input blocks: the one interface every numerical block shares
//! (PILCO's `gp0d.m`, `gSin.m`, `conlin.m` convention).
//!
//! A block maps an input z ~ N(m, s) (m: A, s: A × A) to the moments of its
//! output f (E): mean M (E), covariance S (E × E) and the input–output
//! matrix C = s⁻¹ cov(z, f) (A × E). Jacobians treat the entries of s as
//! independent (the caller symmetrises) and flatten matrices column-major:
//! entry (i, j) of an r × c matrix has index i + r·j. So
//!
//! | Jacobian   | shape        |
//! |------------|--------------|
//! | dM/dm      | E × A        |
//! | dM/ds      | E × A²       |
//! | dS/dm      | E² × A       |
//! | dS/ds      | E² × A²      |
//! | dC/dm      | (A·E) × A    |
//! | dC/ds      | (A·E) × A²   |
//!
//! and parameter Jacobians (policies) have P columns.

use nalgebra::{DMatrix, DVector};

use super::CoreError;

/// A Gaussian N(mean, cov).
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    pub mean: DVector<f64>,
    pub cov: DMatrix<f64>,
}

/// The moments of a block's output at a Gaussian input.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    /// M (E).
    pub mean: DVector<f64>,
    /// S (E × E).
    pub cov: DMatrix<f64>,
    /// C = s⁻¹ cov(z, f) (A × E).
    pub io: DMatrix<f64>,
}

/// Jacobians of [`Moments`] with respect to the input mean m and covariance s.
#[derive(Debug, Clone, PartialEq)]
pub struct InputJacobians {
    pub dmean_dm: DMatrix<f64>,
    pub dmean_ds: DMatrix<f64>,
    pub dcov_dm: DMatrix<f64>,
    pub dcov_ds: DMatrix<f64>,
    pub dio_dm: DMatrix<f64>,
    pub dio_ds: DMatrix<f64>,
}

impl InputJacobians {
    /// All-zero Jacobians for input dimension A and output dimension E.
    pub fn zeros(a: usize, e: usize) -> Self {
        Self {
            dmean_dm: DMatrix::zeros(e, a),
            dmean_ds: DMatrix::zeros(e, a * a),
            dcov_dm: DMatrix::zeros(e * e, a),
            dcov_ds: DMatrix::zeros(e * e, a * a),
            dio_dm: DMatrix::zeros(a * e, a),
            dio_ds: DMatrix::zeros(a * e, a * a),
        }
    }
}

/// Jacobians of [`Moments`] with respect to a block's P parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamJacobians {
    /// E × P.
    pub dmean_dp: DMatrix<f64>,
    /// E² × P.
    pub dcov_dp: DMatrix<f64>,
    /// (A·E) × P.
    pub dio_dp: DMatrix<f64>,
}

/// A block mapping a Gaussian input to the moments of its output.
pub trait GaussianBlock {
    /// A.
    fn input_dim(&self) -> usize;
    /// E.
    fn output_dim(&self) -> usize;
    /// Moments only (the cheap path for predictions).
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError>;
    /// Moments and their Jacobians with respect to (m, s).
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError>;
}

/// A block with tunable parameters ψ (policies).
pub trait ParametricBlock: GaussianBlock {
    /// P.
    fn n_params(&self) -> usize;
    /// ψ (P), in the block's optimisation coordinates.
    fn params(&self) -> DVector<f64>;
    /// Replaces ψ.
    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError>;
    /// Moments with Jacobians with respect to (m, s) and ψ.
    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError>;
}

pub(crate) fn check_input(a: usize, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<(), CoreError> {
    if m.len() != a {
        return Err(CoreError::DimensionMismatch {
            what: "input mean",
            expected: a,
            got: m.len(),
        });
    }
    if s.nrows() != a || s.ncols() != a {
        return Err(CoreError::DimensionMismatch {
            what: "input covariance",
            expected: a,
            got: s.nrows(),
        });
    }
    if m.iter().chain(s.iter()).any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite {
            what: "input Gaussian",
        });
    }
    Ok(())
}

pub mod compose;
pub mod gp;
pub mod linear;
pub mod saturate;
pub mod trig;

#[cfg(test)]
pub mod mc;
#[cfg(test)]
pub mod testing;
