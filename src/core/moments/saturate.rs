//! Sine saturation of actions (MATH.md §4 "Bounded actions", PILCO
//! `util/gSat.m` via `gSin.m`).
//!
//! Each action dimension k is squashed by
//!
//! ```text
//! u_k = u_max,k (9 sin ũ_k + sin 3ũ_k) / 8
//! ```
//!
//! the third-order Fourier truncation of a hard clip: it is monotone on
//! [−π/2, π/2], reaches exactly ±u_max there, and is bounded by u_max
//! everywhere. For ũ ~ N(μ, v) jointly over the U dimensions, the moments are
//! closed form (section 3a's identities with frequencies 1 and 3), e.g.
//! E[u_k] = (u_max,k/8)(9 e^(−v_kk/2) sin μ_k + e^(−9 v_kk/2) sin 3μ_k),
//! with the full U × U covariance (all cross terms between actions) and
//! C = v⁻¹ cov(ũ, u) diagonal: C_kk = E[∂u_k/∂ũ_k] =
//! (u_max,k/8)(9 e^(−v_kk/2) cos μ_k + 3 e^(−9v_kk/2) cos 3μ_k) (Stein's lemma). The numerics are the shared engine
//! of [`super::trig`].

use nalgebra::{DMatrix, DVector};

use super::trig::{Harmonic, TrigPoly, TrigSeries};
use super::{GaussianBlock, InputJacobians, Moments};
use crate::core::CoreError;

/// The sine saturation block: input ũ (U), output u (U), one bound per
/// dimension. Jacobian shapes as in [`super`]. Tests: finite differences,
/// 2·10⁵-sample Monte Carlo, v → 0 limit, boundedness.
#[derive(Debug, Clone, PartialEq)]
pub struct SineSaturation {
    u_max: DVector<f64>,
    poly: TrigPoly,
}

impl SineSaturation {
    /// Saturation to |u_k| ≤ `u_max[k]` (each finite and > 0).
    pub fn new(u_max: &[f64]) -> Result<Self, CoreError> {
        if u_max.is_empty() {
            return Err(CoreError::InvalidSpec(
                "sine saturation needs at least one action bound".into(),
            ));
        }
        if let Some(b) = u_max.iter().find(|b| !(b.is_finite() && **b > 0.0)) {
            return Err(CoreError::InvalidSpec(format!(
                "action bound {b} must be finite and positive"
            )));
        }
        let outputs = u_max
            .iter()
            .enumerate()
            .map(|(k, &b)| TrigSeries {
                index: k,
                harmonics: vec![
                    Harmonic {
                        n: 1.0,
                        a: 9.0 * b / 8.0,
                        b: 0.0,
                    },
                    Harmonic {
                        n: 3.0,
                        a: b / 8.0,
                        b: 0.0,
                    },
                ],
            })
            .collect();
        Ok(Self {
            u_max: DVector::from_column_slice(u_max),
            poly: TrigPoly::new(u_max.len(), outputs)?,
        })
    }

    /// The bounds u_max (U).
    pub fn bounds(&self) -> &DVector<f64> {
        &self.u_max
    }

    /// The deterministic map ũ ↦ u for `act` (U → U).
    pub fn saturate(&self, u_tilde: &DVector<f64>) -> Result<DVector<f64>, CoreError> {
        if u_tilde.len() != self.u_max.len() {
            return Err(CoreError::DimensionMismatch {
                what: "unsaturated action",
                expected: self.u_max.len(),
                got: u_tilde.len(),
            });
        }
        if u_tilde.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "unsaturated action",
            });
        }
        Ok(self.poly.eval(u_tilde))
    }
}

impl GaussianBlock for SineSaturation {
    fn input_dim(&self) -> usize {
        self.u_max.len()
    }
    fn output_dim(&self) -> usize {
        self.u_max.len()
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        self.poly.moments(m, s)
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        self.poly.moments_with_jacobians(m, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::testing::{check_input_jacobians, random_spd, random_vector, rng};

    fn block() -> SineSaturation {
        SineSaturation::new(&[3.0, 0.5, 10.0]).unwrap()
    }

    /// Reference: central finite differences (testing.rs), rel. error < 1e-6.
    #[test]
    fn jacobians_match_finite_differences() {
        let b = block();
        let mut r = rng(21);
        for _ in 0..3 {
            let m = random_vector(&mut r, 3, 1.5);
            let s = random_spd(&mut r, 3, 0.7);
            check_input_jacobians(&b, &m, &s, 1e-6);
        }
    }

    /// Reference: 2·10⁵ Monte Carlo samples of the deterministic map; every
    /// entry of the mean, covariance and Lᵀ C within 5 standard errors.
    #[test]
    fn moments_match_monte_carlo() {
        let b = block();
        let mut r = rng(22);
        let m = random_vector(&mut r, 3, 1.0);
        let s = random_spd(&mut r, 3, 0.8);
        let mc = monte_carlo(&|x| b.saturate(x).unwrap(), &m, &s, 200_000, 23);
        assert_close_to_mc(&b.moments(&m, &s).unwrap(), &mc, 5.0, 1e-12);
    }

    /// Reference: MATH.md §4's E[u] formula written out.
    #[test]
    fn mean_matches_math_md() {
        let b = SineSaturation::new(&[2.5]).unwrap();
        let (mu, v) = (0.8, 0.3);
        let mo = b
            .moments(
                &DVector::from_element(1, mu),
                &DMatrix::from_element(1, 1, v),
            )
            .unwrap();
        let want = 2.5 / 8.0
            * (9.0 * (-v / 2.0f64).exp() * mu.sin() + (-4.5 * v).exp() * (3.0 * mu).sin());
        assert!((mo.mean[0] - want).abs() < 1e-14);
    }

    /// Limit case: v → 0 gives the deterministic map, zero covariance and
    /// C = the map's derivative (u_max/8)(9 cos ũ + 3 cos 3ũ).
    #[test]
    fn zero_covariance_is_deterministic() {
        let b = block();
        let m = DVector::from_vec(vec![0.4, -2.0, 1.3]);
        let mo = b.moments(&m, &DMatrix::zeros(3, 3)).unwrap();
        assert!((&mo.mean - b.saturate(&m).unwrap()).amax() < 1e-14);
        // Cancellation in E[u²] − E[u]² with u_max = 10: relative 1e-14.
        assert!(mo.cov.amax() < 1e-12);
        let d = 0.5 / 8.0 * (9.0 * (-2.0f64).cos() + 3.0 * (-6.0f64).cos());
        assert!((mo.io[(1, 1)] - d).abs() < 1e-14);
        assert_eq!(mo.io[(0, 1)], 0.0);
    }

    /// The map is bounded by u_max and reaches it at ũ = π/2.
    #[test]
    fn saturation_is_bounded() {
        let b = block();
        for k in 0..2000 {
            let x = -10.0 + 0.01 * k as f64;
            let u = b.saturate(&DVector::from_vec(vec![x, x, x])).unwrap();
            for (ui, bi) in u.iter().zip(b.bounds().iter()) {
                assert!(ui.abs() <= bi * (1.0 + 1e-15));
            }
        }
        let top = b
            .saturate(&DVector::from_element(3, std::f64::consts::FRAC_PI_2))
            .unwrap();
        assert!((&top - b.bounds()).amax() < 1e-14);
    }

    #[test]
    fn rejects_bad_bounds_and_inputs() {
        assert!(SineSaturation::new(&[]).is_err());
        assert!(SineSaturation::new(&[1.0, 0.0]).is_err());
        assert!(SineSaturation::new(&[f64::INFINITY]).is_err());
        let b = block();
        assert!(b.saturate(&DVector::zeros(2)).is_err());
        assert!(b.saturate(&DVector::from_element(3, f64::NAN)).is_err());
    }
}
