//! A fixed linear map y = W z + b as a Gaussian-input block (MATH.md §4
//! "Linear", §7's reconstruction [ξ; Δŝ] = [ξ; Mξ], PILCO `conlin.m`).
//!
//! For z ~ N(m, s) (A) and W (E × A): mean W m + b, covariance W s Wᵀ and
//! C = s⁻¹ cov(z, y) = Wᵀ (exact, also for singular s). Jacobians
//! (layout of [`super`]): dM/dm = W, d vec(S)/d vec(s) = W ⊗ W (because
//! vec(W s Wᵀ) = (W ⊗ W) vec(s)); all others are zero.

use nalgebra::{DMatrix, DVector};

use super::{GaussianBlock, InputJacobians, Moments, Pullback, check_input};
use crate::core::CoreError;

/// The checks of an affine (W, b), the linear map's and the linear
/// policy's: b has W's row count (else [`CoreError::DimensionMismatch`]
/// naming `offset`), every entry finite (else [`CoreError::NonFinite`]
/// naming `values`).
pub fn check_affine(
    w: &DMatrix<f64>,
    b: &DVector<f64>,
    offset: &'static str,
    values: &'static str,
) -> Result<(), CoreError> {
    if b.len() != w.nrows() {
        return Err(CoreError::DimensionMismatch {
            what: offset,
            expected: w.nrows(),
            got: b.len(),
        });
    }
    if w.iter().chain(b.iter()).any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite { what: values });
    }
    Ok(())
}

/// y = W z + b with fixed W (E × A) and b (E).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearMap {
    w: DMatrix<f64>,
    b: DVector<f64>,
}

impl LinearMap {
    /// The map z ↦ W z + b; b must have W's row count, entries finite.
    pub fn new(w: DMatrix<f64>, b: DVector<f64>) -> Result<Self, CoreError> {
        check_affine(&w, &b, "linear map offset", "linear map")?;
        Ok(Self { w, b })
    }

    /// The map z ↦ W z.
    pub fn without_offset(w: DMatrix<f64>) -> Result<Self, CoreError> {
        let e = w.nrows();
        Self::new(w, DVector::zeros(e))
    }

    /// W (E × A).
    pub fn matrix(&self) -> &DMatrix<f64> {
        &self.w
    }

    /// b (E).
    pub fn offset(&self) -> &DVector<f64> {
        &self.b
    }

    /// W z + b at a deterministic z.
    pub fn apply(&self, z: &DVector<f64>) -> Result<DVector<f64>, CoreError> {
        if z.len() != self.w.ncols() {
            return Err(CoreError::DimensionMismatch {
                what: "linear map input",
                expected: self.w.ncols(),
                got: z.len(),
            });
        }
        Ok(&self.w * z + &self.b)
    }
}

/// Moments of y = W z + b at z ~ N(m, s), after checking (m, s) against
/// W's columns: [`GaussianBlock::moments`] of the linear map and of the
/// linear policy.
pub(crate) fn linear_moments(
    w: &DMatrix<f64>,
    b: &DVector<f64>,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
) -> Result<Moments, CoreError> {
    check_input(w.ncols(), m, s)?;
    let ws = w * s;
    let mut cov = &ws * w.transpose();
    // W s Wᵀ is symmetric in exact arithmetic; make it so in floating point.
    let e = cov.nrows();
    for c in 0..e {
        for r in 0..c {
            let v = 0.5 * (cov[(r, c)] + cov[(c, r)]);
            cov[(r, c)] = v;
            cov[(c, r)] = v;
        }
    }
    Ok(Moments {
        mean: w * m + b,
        cov,
        io: w.transpose(),
    })
}

/// [`linear_moments`] and the input Jacobians of the linear map: dM/dm = W,
/// dS/ds = W ⊗ W ([`GaussianBlock::moments_with_jacobians`] of the linear
/// map and of the linear policy).
pub(crate) fn linear_moments_with_jacobians(
    w: &DMatrix<f64>,
    b: &DVector<f64>,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
) -> Result<(Moments, InputJacobians), CoreError> {
    let mo = linear_moments(w, b, m, s)?;
    let (e, a) = w.shape();
    let mut j = InputJacobians::zeros(a, e);
    j.dmean_dm.copy_from(w);
    j.dcov_ds = w.kronecker(w);
    Ok((mo, j))
}

impl GaussianBlock for LinearMap {
    fn input_dim(&self) -> usize {
        self.w.ncols()
    }
    fn output_dim(&self) -> usize {
        self.w.nrows()
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        linear_moments(&self.w, &self.b, m, s)
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        linear_moments_with_jacobians(&self.w, &self.b, m, s)
    }
    /// [`Pullback::Linear`]: no Jacobian matrices (the W ⊗ W of dS/ds and
    /// the zero C-Jacobians are never formed).
    fn moments_with_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, Pullback), CoreError> {
        let mo = linear_moments(&self.w, &self.b, m, s)?;
        Ok((mo, Pullback::Linear(self.w.clone())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::testing::{
        check_input_jacobians, check_pullback_against_jacobians, random_spd, random_vector, rng,
    };

    fn block(seed: u64) -> LinearMap {
        let mut r = rng(seed);
        let w = DMatrix::from_fn(2, 4, |i, j| (i as f64 - 0.5) * (j as f64 + 1.0) * 0.3);
        let b = random_vector(&mut r, 2, 1.0);
        LinearMap::new(w + random_spd(&mut r, 4, 1.0).rows(0, 2), b).unwrap()
    }

    /// Reference: central finite differences (testing.rs), rel. error < 1e-6.
    #[test]
    fn jacobians_match_finite_differences() {
        let b = block(31);
        let mut r = rng(32);
        let m = random_vector(&mut r, 4, 1.0);
        let s = random_spd(&mut r, 4, 1.0);
        check_input_jacobians(&b, &m, &s, 1e-6);
    }

    /// Reference: 10⁵ Monte Carlo samples, every entry within 5 standard errors.
    #[test]
    fn moments_match_monte_carlo() {
        let b = block(33);
        let mut r = rng(34);
        let m = random_vector(&mut r, 4, 1.0);
        let s = random_spd(&mut r, 4, 1.0);
        let mc = monte_carlo(&|z| b.apply(z).unwrap(), &m, &s, 100_000, 35);
        assert_close_to_mc(&b.moments(&m, &s).unwrap(), &mc, 5.0, 1e-12);
    }

    /// Reference: the transpose of the block's Jacobians
    /// ([`InputJacobians::pullback`]) on random output adjoints, each alone
    /// and all together, to round-off; the same moments.
    #[test]
    fn pullback_equals_the_jacobian_transpose() {
        let b = block(37);
        let mut r = rng(38);
        let m = random_vector(&mut r, 4, 1.0);
        let s = random_spd(&mut r, 4, 1.0);
        let (mo, pb) = b.moments_with_pullback(&m, &s).unwrap();
        let (mj, j) = b.moments_with_jacobians(&m, &s).unwrap();
        assert_eq!(mo, mj);
        let mbar = DMatrix::from_column_slice(2, 1, random_vector(&mut r, 2, 1.0).as_slice());
        let sbar = DMatrix::from_fn(2, 2, |i, k| (i as f64 + 0.3) * (k as f64 - 0.7));
        let cbar = DMatrix::from_fn(4, 2, |i, k| i as f64 - k as f64);
        check_pullback_against_jacobians(&pb, &j, &mbar, &sbar, &cbar);
    }

    /// Limit case: s = 0 gives the deterministic map and zero covariance.
    #[test]
    fn zero_covariance_is_deterministic() {
        let b = block(36);
        let m = DVector::from_vec(vec![1.0, -2.0, 0.5, 3.0]);
        let mo = b.moments(&m, &DMatrix::zeros(4, 4)).unwrap();
        assert!((&mo.mean - b.apply(&m).unwrap()).amax() < 1e-15);
        assert_eq!(mo.cov.amax(), 0.0);
        assert_eq!(mo.io, b.matrix().transpose());
    }

    #[test]
    fn rejects_bad_shapes() {
        assert!(LinearMap::new(DMatrix::zeros(2, 3), DVector::zeros(3)).is_err());
        let b = LinearMap::without_offset(DMatrix::identity(2, 3)).unwrap();
        assert!(b.apply(&DVector::zeros(2)).is_err());
        assert!(
            b.moments(&DVector::zeros(2), &DMatrix::zeros(2, 2))
                .is_err()
        );
    }
}
