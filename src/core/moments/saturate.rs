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
//! everywhere. An asymmetric range [lo, hi] ([`SineSaturation::with_ranges`])
//! is the same map shifted and scaled, u = c + h (9 sin ũ + sin 3ũ)/8 with
//! c = (lo + hi)/2, h = (hi − lo)/2 (a constant harmonic added: the moments
//! stay closed form, the covariance is h² times the symmetric one). For ũ ~ N(μ, v) jointly over the U dimensions, the moments are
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
    lower: DVector<f64>,
    upper: DVector<f64>,
    poly: TrigPoly,
}

impl SineSaturation {
    /// Saturation to |u_k| ≤ `u_max[k]` (each finite and > 0).
    pub fn new(u_max: &[f64]) -> Result<Self, CoreError> {
        if let Some(b) = u_max.iter().find(|b| !(b.is_finite() && **b > 0.0)) {
            return Err(CoreError::InvalidSpec(format!(
                "action bound {b} must be finite and positive"
            )));
        }
        let ranges: Vec<(f64, f64)> = u_max.iter().map(|&b| (-b, b)).collect();
        Self::with_ranges(&ranges)
    }

    /// Saturation to lo_k ≤ u_k ≤ hi_k (finite, lo_k < hi_k), module docs.
    pub fn with_ranges(ranges: &[(f64, f64)]) -> Result<Self, CoreError> {
        if ranges.is_empty() {
            return Err(CoreError::InvalidSpec(
                "sine saturation needs at least one action bound".into(),
            ));
        }
        if let Some((lo, hi)) = ranges
            .iter()
            .find(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo < hi))
        {
            return Err(CoreError::InvalidSpec(format!(
                "action range [{lo}, {hi}] must be finite with lo < hi"
            )));
        }
        let outputs = ranges
            .iter()
            .enumerate()
            .map(|(k, &(lo, hi))| {
                let (c, h) = (0.5 * (lo + hi), 0.5 * (hi - lo));
                let mut harmonics = vec![
                    Harmonic {
                        n: 1.0,
                        a: 9.0 * h / 8.0,
                        b: 0.0,
                    },
                    Harmonic {
                        n: 3.0,
                        a: h / 8.0,
                        b: 0.0,
                    },
                ];
                if c != 0.0 {
                    harmonics.push(Harmonic {
                        n: 0.0,
                        a: 0.0,
                        b: c,
                    });
                }
                TrigSeries {
                    index: k,
                    harmonics,
                }
            })
            .collect();
        Ok(Self {
            lower: ranges.iter().map(|r| r.0).collect::<Vec<_>>().into(),
            upper: ranges.iter().map(|r| r.1).collect::<Vec<_>>().into(),
            poly: TrigPoly::new(ranges.len(), outputs)?,
        })
    }

    /// The upper bounds (U): u_max for symmetric bounds.
    pub fn bounds(&self) -> &DVector<f64> {
        &self.upper
    }

    /// The lower bounds (U).
    pub fn lower_bounds(&self) -> &DVector<f64> {
        &self.lower
    }

    /// The deterministic map ũ ↦ u for `act` (U → U).
    pub fn saturate(&self, u_tilde: &DVector<f64>) -> Result<DVector<f64>, CoreError> {
        if u_tilde.len() != self.upper.len() {
            return Err(CoreError::DimensionMismatch {
                what: "unsaturated action",
                expected: self.upper.len(),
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
    fn boxed_copy(&self) -> Option<Box<dyn GaussianBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }

    fn input_dim(&self) -> usize {
        self.upper.len()
    }
    fn output_dim(&self) -> usize {
        self.upper.len()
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

    /// Asymmetric ranges: the map is the symmetric one shifted and scaled
    /// (reference: u = c + h s(ũ) evaluated by hand), stays in [lo, hi]
    /// and reaches both ends; moments against 2·10⁵ Monte Carlo samples;
    /// Jacobians against central differences.
    #[test]
    fn asymmetric_ranges() {
        let b = SineSaturation::with_ranges(&[(-1.0, 3.0), (0.5, 0.7)]).unwrap();
        let unit = SineSaturation::new(&[1.0, 1.0]).unwrap();
        for k in 0..400 {
            let x = -5.0 + 0.025 * k as f64;
            let u = b.saturate(&DVector::from_vec(vec![x, -x])).unwrap();
            let s = unit.saturate(&DVector::from_vec(vec![x, -x])).unwrap();
            assert!((u[0] - (1.0 + 2.0 * s[0])).abs() < 1e-14);
            assert!((u[1] - (0.6 + 0.1 * s[1])).abs() < 1e-14);
            assert!(u[0] >= -1.0 - 1e-14 && u[0] <= 3.0 + 1e-14);
            assert!(u[1] >= 0.5 - 1e-14 && u[1] <= 0.7 + 1e-14);
        }
        let half_pi = std::f64::consts::FRAC_PI_2;
        let top = b.saturate(&DVector::from_element(2, half_pi)).unwrap();
        let bottom = b.saturate(&DVector::from_element(2, -half_pi)).unwrap();
        assert!((&top - b.bounds()).amax() < 1e-14);
        assert!((&bottom - b.lower_bounds()).amax() < 1e-14);
        let mut r = rng(24);
        let m = random_vector(&mut r, 2, 1.0);
        let s = random_spd(&mut r, 2, 0.8);
        let mc = monte_carlo(&|x| b.saturate(x).unwrap(), &m, &s, 200_000, 25);
        assert_close_to_mc(&b.moments(&m, &s).unwrap(), &mc, 5.0, 1e-12);
        check_input_jacobians(&b, &m, &s, 1e-6);
        assert!(SineSaturation::with_ranges(&[(1.0, 1.0)]).is_err());
        assert!(SineSaturation::with_ranges(&[(2.0, 1.0)]).is_err());
        assert!(SineSaturation::with_ranges(&[(f64::NEG_INFINITY, 1.0)]).is_err());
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
