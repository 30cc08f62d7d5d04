//! Angle features: [sin θ_j, cos θ_j] of Gaussian angles (MATH.md §3a,
//! PILCO `util/gTrig.m`), and the engine shared with the sine saturation
//! ([`super::saturate`]) and the pendulum cost ([`crate::core::cost`]).
//!
//! # The engine: trigonometric series of single coordinates
//!
//! Each output e is a finite trigonometric series of one input coordinate
//! z_{i_e}:
//!
//! ```text
//! f_e(z) = Σ_h a_h sin(n_h z_{i_e}) + b_h cos(n_h z_{i_e})
//! ```
//!
//! For z ~ N(m, s) every moment is closed form through the Gaussian
//! characteristic function, E[cos(ωᵀz)] = e^(−ωᵀsω/2) cos(ωᵀm) and
//! E[sin(ωᵀz)] = e^(−ωᵀsω/2) sin(ωᵀm):
//!
//! - M_e = Σ_h e^(−n_h² s_ii/2) (a_h sin(n_h m_i) + b_h cos(n_h m_i));
//! - E[f_e f_g] by the product-to-sum identities, with frequencies
//!   ω = n e_i ± n' e_j (all cross terms between coordinates; i = j allowed);
//!   S = E[f fᵀ] − M Mᵀ. This is MATH.md §3a's table, generalised to any
//!   harmonics (the saturation needs n = 1, 3).
//! - C = s⁻¹ cov(z, f): Stein's lemma gives cov(z, f_e) = s E[∇f_e], so C has
//!   one non-zero per column, C_{i_e, e} = E[f_e′(z_{i_e})]. This holds even
//!   when s is singular.
//!
//! Jacobians follow from ∂/∂m E[h(z_i)] = E[h′] and ∂/∂s_ii E[h(z_i)] = ½E[h″]
//! (heat equation), and for each product term from ∂/∂m_p = ω_p (·)′ and
//! ∂/∂s_pq = −½ ω_p ω_q (·), entries of s treated as independent.
//!
//! Cost: O(E² H²) exponentials for E outputs of H harmonics each; no
//! allocation besides the returned moments and Jacobians.

use nalgebra::{DMatrix, DVector};

use super::{GaussianBlock, InputJacobians, Moments, Pullback, SparseJacobians, check_input};
use crate::core::CoreError;

/// One harmonic a sin(n z) + b cos(n z) of a [`TrigSeries`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Harmonic {
    /// Frequency n (n = 0 with b = c gives the constant c).
    pub n: f64,
    /// Coefficient of sin(n z).
    pub a: f64,
    /// Coefficient of cos(n z).
    pub b: f64,
}

impl Harmonic {
    /// The k-th derivative in z: (a, b) ↦ (−n b, n a) per derivative.
    fn derivative(self, k: u32) -> Self {
        let mut h = self;
        for _ in 0..k {
            h = Self {
                n: h.n,
                a: -h.n * h.b,
                b: h.n * h.a,
            };
        }
        h
    }
}

/// One output: a trigonometric series of the input coordinate `index`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TrigSeries {
    pub index: usize,
    pub harmonics: Vec<Harmonic>,
}

impl TrigSeries {
    /// f(x) at a deterministic x.
    pub fn eval(&self, x: f64) -> f64 {
        self.harmonics
            .iter()
            .map(|h| h.a * (h.n * x).sin() + h.b * (h.n * x).cos())
            .sum()
    }

    /// E[f^(k)(z)] for z ~ N(m, v).
    fn expect_derivative(&self, k: u32, m: f64, v: f64) -> f64 {
        self.harmonics
            .iter()
            .map(|h| {
                let d = h.derivative(k);
                let (sn, cs) = (h.n * m).sin_cos();
                (-0.5 * h.n * h.n * v).exp() * (d.a * sn + d.b * cs)
            })
            .sum()
    }
}

/// A block whose outputs are [`TrigSeries`] of single input coordinates.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TrigPoly {
    pub input_dim: usize,
    pub outputs: Vec<TrigSeries>,
}

/// E[f_e f_g] for two series, with its derivatives when asked: the value,
/// d/dm at coordinates (i, j) and d/ds at (i,i), (j,j) and (i,j) = (j,i).
struct Product {
    value: f64,
    dm_i: f64,
    dm_j: f64,
    ds_ii: f64,
    ds_jj: f64,
    ds_ij: f64,
}

fn second_moment(fe: &TrigSeries, fg: &TrigSeries, m: &DVector<f64>, s: &DMatrix<f64>) -> Product {
    let (i, j) = (fe.index, fg.index);
    let (mi, mj) = (m[i], m[j]);
    let (sii, sjj, sij) = (s[(i, i)], s[(j, j)], s[(i, j)]);
    let mut p = Product {
        value: 0.0,
        dm_i: 0.0,
        dm_j: 0.0,
        ds_ii: 0.0,
        ds_jj: 0.0,
        ds_ij: 0.0,
    };
    for h in &fe.harmonics {
        for k in &fg.harmonics {
            // (a sin A + b cos A)(a' sin B + b' cos B) = ½ Σ_± [c_cos cos(A ± B) + c_sin sin(A ± B)].
            let terms = [
                (
                    -1.0,
                    0.5 * (h.a * k.a + h.b * k.b),
                    0.5 * (h.a * k.b - h.b * k.a),
                ),
                (
                    1.0,
                    0.5 * (h.b * k.b - h.a * k.a),
                    0.5 * (h.a * k.b + h.b * k.a),
                ),
            ];
            for (sg, c_cos, c_sin) in terms {
                if c_cos == 0.0 && c_sin == 0.0 {
                    continue;
                }
                let (wi, wj) = (h.n, sg * k.n);
                let q = wi * wi * sii + wj * wj * sjj + 2.0 * wi * wj * sij;
                let phi = wi * mi + wj * mj;
                let ex = (-0.5 * q).exp();
                let (sn, cs) = phi.sin_cos();
                let t = ex * (c_cos * cs + c_sin * sn);
                let dt = ex * (c_sin * cs - c_cos * sn);
                p.value += t;
                p.dm_i += wi * dt;
                p.dm_j += wj * dt;
                p.ds_ii -= 0.5 * wi * wi * t;
                p.ds_jj -= 0.5 * wj * wj * t;
                p.ds_ij -= 0.5 * wi * wj * t;
            }
        }
    }
    p
}

impl TrigPoly {
    /// Validates indices against the input dimension.
    pub fn new(input_dim: usize, outputs: Vec<TrigSeries>) -> Result<Self, CoreError> {
        if let Some(o) = outputs.iter().find(|o| o.index >= input_dim) {
            return Err(CoreError::InvalidSpec(format!(
                "index {} out of range for an input of dimension {input_dim}",
                o.index
            )));
        }
        let finite = outputs
            .iter()
            .flat_map(|o| &o.harmonics)
            .all(|h| h.n.is_finite() && h.a.is_finite() && h.b.is_finite());
        if !finite {
            return Err(CoreError::NonFinite {
                what: "trigonometric series coefficients",
            });
        }
        Ok(Self { input_dim, outputs })
    }

    /// The deterministic map f(x).
    pub fn eval(&self, x: &DVector<f64>) -> DVector<f64> {
        DVector::from_iterator(
            self.outputs.len(),
            self.outputs.iter().map(|o| o.eval(x[o.index])),
        )
    }

    fn compute(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        mut jac: Option<&mut SparseJacobians>,
    ) -> Result<Moments, CoreError> {
        let a = self.input_dim;
        check_input(a, m, s)?;
        let e = self.outputs.len();
        let mut mean = DVector::zeros(e);
        let mut io = DMatrix::zeros(a, e);
        // dM_k/dm_i and dM_k/ds_ii (i = output k's index).
        let mut dmean = Vec::with_capacity(if jac.is_some() { e } else { 0 });
        for (k, o) in self.outputs.iter().enumerate() {
            let (mi, vi) = (m[o.index], s[(o.index, o.index)]);
            mean[k] = o.expect_derivative(0, mi, vi);
            let f1 = o.expect_derivative(1, mi, vi);
            io[(o.index, k)] = f1;
            if let Some(j) = jac.as_deref_mut() {
                let f2 = o.expect_derivative(2, mi, vi);
                let f3 = o.expect_derivative(3, mi, vi);
                let ii = o.index + a * o.index;
                dmean.push((f1, 0.5 * f2));
                j.dm[0].push((k, o.index, f1));
                j.ds[0].push((k, ii, 0.5 * f2));
                let c_row = o.index + a * k;
                j.dm[2].push((c_row, o.index, f2));
                j.ds[2].push((c_row, ii, 0.5 * f3));
            }
        }
        let mut cov = DMatrix::zeros(e, e);
        for g in 0..e {
            for k in 0..=g {
                let (fe, fg) = (&self.outputs[k], &self.outputs[g]);
                let p = second_moment(fe, fg, m, s);
                let v = p.value - mean[k] * mean[g];
                cov[(k, g)] = v;
                cov[(g, k)] = v;
                if let Some(j) = jac.as_deref_mut() {
                    let (i, l) = (fe.index, fg.index);
                    // d(M_k M_g): dM_k lives at m_i, s_ii; dM_g at m_l, s_ll.
                    let ((dmk, dsk), (dmg, dsg)) = (dmean[k], dmean[g]);
                    for row in [k + e * g, g + e * k] {
                        j.dm[1].push((row, i, p.dm_i - dmk * mean[g]));
                        j.dm[1].push((row, l, p.dm_j - dmg * mean[k]));
                        j.ds[1].push((row, i + a * i, p.ds_ii - dsk * mean[g]));
                        j.ds[1].push((row, l + a * l, p.ds_jj - dsg * mean[k]));
                        j.ds[1].push((row, i + a * l, p.ds_ij));
                        j.ds[1].push((row, l + a * i, p.ds_ij));
                        if k == g {
                            break; // a diagonal entry has one row only
                        }
                    }
                }
            }
        }
        Ok(Moments { mean, cov, io })
    }
}

impl GaussianBlock for TrigPoly {
    fn input_dim(&self) -> usize {
        self.input_dim
    }
    fn output_dim(&self) -> usize {
        self.outputs.len()
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        self.compute(m, s, None)
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let mut j = SparseJacobians::new(self.input_dim, self.outputs.len());
        let mo = self.compute(m, s, Some(&mut j))?;
        Ok((mo, j.to_dense()))
    }
    /// [`Pullback::Sparse`]: each output depends on one or two inputs'
    /// entries, so the dense Jacobians would be nearly all zero.
    fn moments_with_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, Pullback), CoreError> {
        let mut j = SparseJacobians::new(self.input_dim, self.outputs.len());
        let mo = self.compute(m, s, Some(&mut j))?;
        Ok((mo, Pullback::Sparse(Box::new(j))))
    }
}

/// Angle features of a state x ~ N(μ, Σ) (D): the outputs are
/// [sin θ_1, cos θ_1, sin θ_2, cos θ_2, …] (2K) for the K angle indices in
/// the order given (MATH.md §3a, PILCO `gTrig.m`), with full covariance
/// including all cross terms between angles, C = Σ⁻¹ cov(x, trig) (D × 2K)
/// whose only non-zeros are C[θ_j, 2j] = E[cos θ_j] and
/// C[θ_j, 2j+1] = −E[sin θ_j], and all input Jacobians.
///
/// The augmented Gaussian [x; trig] that the propagation needs has
/// cov(x, trig) = Σ C; [`super::compose::Augment`] builds it (with its
/// Jacobians) from this block, and [`TrigFeatures::augment`] is the
/// moments-only shortcut.
///
/// Tests: finite differences of every Jacobian, 2·10⁵-sample Monte Carlo,
/// the Σ → 0 limit and MATH.md §3a's closed forms.
#[derive(Debug, Clone, PartialEq)]
pub struct TrigFeatures {
    angles: Vec<usize>,
    poly: TrigPoly,
}

impl TrigFeatures {
    /// Features of the angles `angles` (distinct indices < `state_dim`).
    pub fn new(state_dim: usize, angles: &[usize]) -> Result<Self, CoreError> {
        for (k, &i) in angles.iter().enumerate() {
            if angles[..k].contains(&i) {
                return Err(CoreError::InvalidSpec(format!(
                    "angle index {i} listed twice"
                )));
            }
        }
        let one = |a: f64, b: f64| Harmonic { n: 1.0, a, b };
        let outputs = angles
            .iter()
            .flat_map(|&i| {
                [
                    TrigSeries {
                        index: i,
                        harmonics: vec![one(1.0, 0.0)],
                    },
                    TrigSeries {
                        index: i,
                        harmonics: vec![one(0.0, 1.0)],
                    },
                ]
            })
            .collect();
        Ok(Self {
            angles: angles.to_vec(),
            poly: TrigPoly::new(state_dim, outputs)?,
        })
    }

    /// The angle indices, in output order.
    pub fn angles(&self) -> &[usize] {
        &self.angles
    }

    /// [sin θ_j, cos θ_j]_j at a deterministic state x (D).
    pub fn features(&self, x: &DVector<f64>) -> Result<DVector<f64>, CoreError> {
        if x.len() != self.poly.input_dim {
            return Err(CoreError::DimensionMismatch {
                what: "state",
                expected: self.poly.input_dim,
                got: x.len(),
            });
        }
        Ok(self.poly.eval(x))
    }

    /// The augmented Gaussian over [x; trig] (D + 2K): mean [μ; M],
    /// covariance [[Σ, ΣC], [CᵀΣ, S]] (MATH.md §3: cov(y, out) = cov(y, in) C).
    pub fn augment(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<super::Gaussian, CoreError> {
        let mo = self.moments(m, s)?;
        let (d, k) = (m.len(), mo.mean.len());
        let mut mean = DVector::zeros(d + k);
        mean.rows_mut(0, d).copy_from(m);
        mean.rows_mut(d, k).copy_from(&mo.mean);
        let mut cov = DMatrix::zeros(d + k, d + k);
        cov.view_mut((0, 0), (d, d)).copy_from(s);
        let cross = s * &mo.io;
        cov.view_mut((0, d), (d, k)).copy_from(&cross);
        cov.view_mut((d, 0), (k, d)).copy_from(&cross.transpose());
        cov.view_mut((d, d), (k, k)).copy_from(&mo.cov);
        Ok(super::Gaussian { mean, cov })
    }
}

impl GaussianBlock for TrigFeatures {
    fn input_dim(&self) -> usize {
        self.poly.input_dim
    }
    fn output_dim(&self) -> usize {
        self.poly.outputs.len()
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
    fn moments_with_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, Pullback), CoreError> {
        self.poly.moments_with_pullback(m, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::testing::{
        check_input_jacobians, check_pullback_against_jacobians, random_spd, random_vector, rng,
    };

    fn block() -> TrigFeatures {
        // D = 5 with three angles, one listed out of order.
        TrigFeatures::new(5, &[3, 0, 4]).unwrap()
    }

    /// Reference: central finite differences (testing.rs), rel. error < 1e-6.
    #[test]
    fn jacobians_match_finite_differences() {
        let b = block();
        let mut r = rng(11);
        for _ in 0..3 {
            let m = random_vector(&mut r, 5, 1.5);
            let s = random_spd(&mut r, 5, 0.5);
            check_input_jacobians(&b, &m, &s, 1e-6);
        }
    }

    /// Reference: the dense Jacobians' transpose
    /// ([`InputJacobians::pullback`]), each adjoint alone and all together.
    #[test]
    fn pullback_equals_the_jacobian_transpose() {
        let b = block();
        let mut r = rng(14);
        let m = random_vector(&mut r, 5, 1.0);
        let s = random_spd(&mut r, 5, 0.5);
        let (mo, pb) = b.moments_with_pullback(&m, &s).unwrap();
        let (mj, j) = b.moments_with_jacobians(&m, &s).unwrap();
        assert_eq!(mo, mj);
        assert!(matches!(pb, Pullback::Sparse(_)));
        let mbar = DMatrix::from_column_slice(6, 1, random_vector(&mut r, 6, 1.0).as_slice());
        let sbar = DMatrix::from_fn(6, 6, |i, k| (i as f64 + 0.3) * (k as f64 - 0.7));
        let cbar = DMatrix::from_fn(5, 6, |i, k| i as f64 - 0.5 * k as f64);
        check_pullback_against_jacobians(&pb, &j, &mbar, &sbar, &cbar);
    }

    /// Reference: 2·10⁵ Monte Carlo samples; every entry of the mean,
    /// covariance and Lᵀ C within 5 standard errors.
    #[test]
    fn moments_match_monte_carlo() {
        let b = block();
        let mut r = rng(12);
        let m = random_vector(&mut r, 5, 1.0);
        let s = random_spd(&mut r, 5, 0.6);
        let mc = monte_carlo(&|x| b.features(x).unwrap(), &m, &s, 200_000, 13);
        assert_close_to_mc(&b.moments(&m, &s).unwrap(), &mc, 5.0, 1e-12);
    }

    /// Reference: MATH.md §3a's closed forms, written out independently.
    #[test]
    fn matches_math_md_closed_forms() {
        let b = TrigFeatures::new(2, &[0, 1]).unwrap();
        let m = DVector::from_vec(vec![0.7, -1.9]);
        let s = DMatrix::from_row_slice(2, 2, &[0.3, 0.1, 0.1, 0.5]);
        let mo = b.moments(&m, &s).unwrap();
        let (mj, mk, sjj, skk, sjk) = (m[0], m[1], s[(0, 0)], s[(1, 1)], s[(0, 1)]);
        let e = (-(sjj + skk) / 2.0).exp();
        let es = |sg: f64| (sg * sjk).exp();
        let ss = 0.5 * e * (es(1.0) * (mj - mk).cos() - es(-1.0) * (mj + mk).cos());
        let cc = 0.5 * e * (es(1.0) * (mj - mk).cos() + es(-1.0) * (mj + mk).cos());
        let sc = 0.5 * e * (es(1.0) * (mj - mk).sin() + es(-1.0) * (mj + mk).sin());
        let (sj, cj) = ((-sjj / 2.0).exp() * mj.sin(), (-sjj / 2.0).exp() * mj.cos());
        let (sk, ck) = ((-skk / 2.0).exp() * mk.sin(), (-skk / 2.0).exp() * mk.cos());
        assert!((mo.mean[0] - sj).abs() < 1e-14 && (mo.mean[3] - ck).abs() < 1e-14);
        assert!((mo.cov[(0, 2)] - (ss - sj * sk)).abs() < 1e-14);
        assert!((mo.cov[(1, 3)] - (cc - cj * ck)).abs() < 1e-14);
        assert!((mo.cov[(0, 3)] - (sc - sj * ck)).abs() < 1e-14);
        // cov(x, sin θ_j) = Σ_{:,j} E[cos θ_j], cov(x, cos θ_j) = −Σ_{:,j} E[sin θ_j].
        let cross = &s * &mo.io;
        assert!((cross[(1, 0)] - s[(1, 0)] * cj).abs() < 1e-14);
        assert!((cross[(1, 1)] + s[(1, 0)] * sj).abs() < 1e-14);
    }

    /// Limit case (MATH.md §2 checks): Σ → 0 gives the deterministic
    /// features, zero covariance and C = the derivative of the map.
    #[test]
    fn zero_covariance_is_deterministic() {
        let b = block();
        let m = DVector::from_vec(vec![0.3, 1.0, -2.0, 2.5, -0.4]);
        let mo = b.moments(&m, &DMatrix::zeros(5, 5)).unwrap();
        let f = b.features(&m).unwrap();
        assert!((&mo.mean - &f).amax() < 1e-15);
        assert!(mo.cov.amax() < 1e-15);
        assert!((mo.io[(3, 0)] - 2.5f64.cos()).abs() < 1e-15);
        assert!((mo.io[(3, 1)] + 2.5f64.sin()).abs() < 1e-15);
    }

    #[test]
    fn augment_has_cross_covariance_sigma_c() {
        let b = block();
        let mut r = rng(14);
        let m = random_vector(&mut r, 5, 1.0);
        let s = random_spd(&mut r, 5, 0.4);
        let g = b.augment(&m, &s).unwrap();
        let mo = b.moments(&m, &s).unwrap();
        assert_eq!(g.cov.nrows(), 11);
        assert!((g.cov.view((0, 5), (5, 6)) - &s * &mo.io).amax() < 1e-15);
        assert!((&g.cov - g.cov.transpose()).amax() == 0.0);
        // The augmented covariance is a valid (PSD) covariance.
        let ev = g.cov.symmetric_eigenvalues();
        assert!(ev.min() > -1e-12, "{ev}");
    }

    #[test]
    fn rejects_bad_specs_and_inputs() {
        assert!(TrigFeatures::new(3, &[3]).is_err());
        assert!(TrigFeatures::new(3, &[1, 1]).is_err());
        let b = TrigFeatures::new(3, &[1]).unwrap();
        assert!(
            b.moments(&DVector::zeros(2), &DMatrix::zeros(2, 2))
                .is_err()
        );
        let mut s = DMatrix::identity(3, 3);
        s[(0, 0)] = f64::NAN;
        assert!(b.moments(&DVector::zeros(3), &s).is_err());
    }
}
