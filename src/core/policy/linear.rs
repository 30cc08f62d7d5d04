//! The linear policy u = W x + b (MATH.md §4 "Linear", PILCO `control/conlin.m`).
//!
//! As a Gaussian-input block: input x ~ N(m, s) (D), output u (U) with mean
//! W m + b, covariance W s Wᵀ, C = s⁻¹ cov(x, u) = Wᵀ (D × U). The input
//! Jacobians are those of [`crate::core::moments::linear::LinearMap`].
//!
//! Parameters ψ (P = U·D + U), in this order: vec(W) column-major
//! (ψ[g + U·r] = W[g, r]), then b. Parameter Jacobians (layout of
//! [`crate::core::moments`]):
//!
//! - ∂M_e/∂W_gr = δ_eg m_r,  ∂M_e/∂b_g = δ_eg;
//! - ∂S_ef/∂W_gr = δ_eg (s Wᵀ)_rf + δ_fg (W s)_er,  ∂S/∂b = 0;
//! - ∂C_pe/∂W_gr = δ_pr δ_eg,  ∂C/∂b = 0.
//!
//! Bounded actions compose this block with
//! [`crate::core::moments::saturate::SineSaturation`] (PILCO's
//! `conCat(@conlin, @gSat)`); [`crate::core::moments::compose::Chain`] does
//! that with all Jacobians.

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::core::CoreError;
use crate::core::moments::linear::{check_affine, linear_moments, linear_moments_with_jacobians};
use crate::core::moments::{
    GaussianBlock, InputJacobians, Moments, ParamJacobians, ParametricBlock,
};

/// u = W x + b with W (U × D) and b (U) as the tunable parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearPolicy {
    w: DMatrix<f64>,
    b: DVector<f64>,
}

impl LinearPolicy {
    /// A policy with the given W (U × D) and b (U), entries finite.
    pub fn new(w: DMatrix<f64>, b: DVector<f64>) -> Result<Self, CoreError> {
        check_affine(&w, &b, "linear policy offset", "linear policy parameters")?;
        Ok(Self { w, b })
    }

    /// A seeded random policy: W entries i.i.d. N(0, scale²), b = 0
    /// (PILCO's `conlin` starts from random W and zero offset).
    pub fn random(
        state_dim: usize,
        action_dim: usize,
        scale: f64,
        seed: u64,
    ) -> Result<Self, CoreError> {
        if state_dim == 0 || action_dim == 0 {
            return Err(CoreError::InvalidSpec(
                "linear policy needs positive state and action dimensions".into(),
            ));
        }
        if !(scale.is_finite() && scale >= 0.0) {
            return Err(CoreError::InvalidSpec(format!(
                "initial weight scale {scale} must be finite and non-negative"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let w = DMatrix::from_fn(action_dim, state_dim, |_, _| {
            scale * rng.sample::<f64, _>(StandardNormal)
        });
        Self::new(w, DVector::zeros(action_dim))
    }

    /// W (U × D).
    pub fn weights(&self) -> &DMatrix<f64> {
        &self.w
    }

    /// b (U).
    pub fn offset(&self) -> &DVector<f64> {
        &self.b
    }

    /// The deterministic action W x + b (U) at a state x (D).
    pub fn act(&self, x: &DVector<f64>) -> Result<DVector<f64>, CoreError> {
        if x.len() != self.w.ncols() {
            return Err(CoreError::DimensionMismatch {
                what: "policy input",
                expected: self.w.ncols(),
                got: x.len(),
            });
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "policy input",
            });
        }
        Ok(&self.w * x + &self.b)
    }
}

impl GaussianBlock for LinearPolicy {
    fn boxed_copy(&self) -> Option<Box<dyn GaussianBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }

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
}

impl ParametricBlock for LinearPolicy {
    fn boxed_param_copy(&self) -> Option<Box<dyn ParametricBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }

    fn n_params(&self) -> usize {
        self.w.len() + self.b.len()
    }

    /// [vec(W) column-major; b].
    fn params(&self) -> DVector<f64> {
        DVector::from_iterator(self.n_params(), self.w.iter().chain(self.b.iter()).copied())
    }

    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError> {
        if p.len() != self.n_params() {
            return Err(CoreError::DimensionMismatch {
                what: "linear policy parameters",
                expected: self.n_params(),
                got: p.len(),
            });
        }
        if p.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "linear policy parameters",
            });
        }
        let nw = self.w.len();
        self.w.as_mut_slice().copy_from_slice(&p.as_slice()[..nw]);
        self.b.as_mut_slice().copy_from_slice(&p.as_slice()[nw..]);
        Ok(())
    }

    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError> {
        let (mo, ji) = self.moments_with_jacobians(m, s)?;
        let (u, d) = self.w.shape();
        let np = self.n_params();
        let mut jp = ParamJacobians {
            dmean_dp: DMatrix::zeros(u, np),
            dcov_dp: DMatrix::zeros(u * u, np),
            dio_dp: DMatrix::zeros(d * u, np),
        };
        let swt = s * self.w.transpose(); // D × U
        let ws = &self.w * s; // U × D
        for r in 0..d {
            for g in 0..u {
                let col = g + u * r;
                jp.dmean_dp[(g, col)] = m[r];
                for f in 0..u {
                    // δ_eg (s Wᵀ)_rf with e = g.
                    jp.dcov_dp[(g + u * f, col)] += swt[(r, f)];
                    // δ_fg (W s)_er with f = g.
                    jp.dcov_dp[(f + u * g, col)] += ws[(f, r)];
                }
                jp.dio_dp[(r + d * g, col)] = 1.0;
            }
        }
        for g in 0..u {
            jp.dmean_dp[(g, u * d + g)] = 1.0;
        }
        Ok((mo, ji, jp))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::testing::{
        check_input_jacobians, check_param_jacobians, random_spd, random_vector, rng,
    };

    fn policy() -> LinearPolicy {
        let mut p = LinearPolicy::random(4, 2, 0.7, 41).unwrap();
        let mut psi = p.params();
        psi[8] = 0.3; // non-zero offset
        psi[9] = -1.2;
        p.set_params(&psi).unwrap();
        p
    }

    /// Reference: central finite differences (testing.rs), rel. error < 1e-6.
    #[test]
    fn jacobians_match_finite_differences() {
        let p = policy();
        let mut r = rng(42);
        let m = random_vector(&mut r, 4, 1.0);
        let s = random_spd(&mut r, 4, 1.0);
        check_input_jacobians(&p, &m, &s, 1e-6);
        check_param_jacobians(&p, &m, &s, 1e-6);
    }

    /// Reference: 10⁵ Monte Carlo samples of `act`, within 5 standard errors.
    #[test]
    fn moments_match_monte_carlo() {
        let p = policy();
        let mut r = rng(43);
        let m = random_vector(&mut r, 4, 1.0);
        let s = random_spd(&mut r, 4, 0.5);
        let mc = monte_carlo(&|x| p.act(x).unwrap(), &m, &s, 100_000, 44);
        assert_close_to_mc(&p.moments(&m, &s).unwrap(), &mc, 5.0, 1e-12);
    }

    /// Limit case: s = 0 gives `act` at the mean.
    #[test]
    fn zero_covariance_is_act() {
        let p = policy();
        let m = DVector::from_vec(vec![0.1, 2.0, -1.0, 0.0]);
        let mo = p.moments(&m, &DMatrix::zeros(4, 4)).unwrap();
        assert!((&mo.mean - p.act(&m).unwrap()).amax() < 1e-15);
        assert_eq!(mo.cov.amax(), 0.0);
    }

    #[test]
    fn params_round_trip_in_documented_order() {
        let p = policy();
        let psi = p.params();
        assert_eq!(psi.len(), 10);
        assert_eq!(psi[1], p.weights()[(1, 0)]); // column-major: ψ[g + U r] = W[g, r]
        assert_eq!(psi[2], p.weights()[(0, 1)]);
        assert_eq!(psi[9], p.offset()[1]);
        let mut q = LinearPolicy::random(4, 2, 1.0, 7).unwrap();
        q.set_params(&psi).unwrap();
        assert_eq!(q, p);
        // Seeded initialisation is reproducible and seed-dependent.
        assert_eq!(
            LinearPolicy::random(4, 2, 1.0, 7).unwrap(),
            LinearPolicy::random(4, 2, 1.0, 7).unwrap()
        );
        assert_ne!(
            LinearPolicy::random(4, 2, 1.0, 7).unwrap(),
            LinearPolicy::random(4, 2, 1.0, 8).unwrap()
        );
    }

    #[test]
    fn rejects_bad_inputs() {
        let mut p = policy();
        assert!(p.set_params(&DVector::zeros(9)).is_err());
        assert!(p.set_params(&DVector::from_element(10, f64::NAN)).is_err());
        assert!(p.act(&DVector::zeros(3)).is_err());
        assert!(LinearPolicy::random(0, 2, 1.0, 1).is_err());
        assert!(LinearPolicy::random(2, 2, f64::NAN, 1).is_err());
    }
}
