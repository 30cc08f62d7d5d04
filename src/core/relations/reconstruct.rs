//! Reconstruction as a linear map of Gaussians (the paper, eq. 7; MATH.md §7
//! and §3d–e).
//!
//! With ξ = [x_t; u_t; Δs] ~ N(μ_ξ, Σ_ξ) and Δŝ = M ξ + κ, the joint is
//!
//!     [ξ; Δŝ] ~ N([μ_ξ; Mμ_ξ], [[Σ_ξ, Σ_ξMᵀ], [MΣ_ξ, MΣ_ξMᵀ + Σ_κ]]).
//!
//! The next state x_{t+1} = x_t + Δ, where Δ places Δs and Δŝ at their state
//! indices (P_m, P_r: D × E and D × F selections), is then one more linear
//! map: x_{t+1} = N ξ + P_r κ with
//!
//!     N = [ [I_D 0] + P_r M_xu ,  P_m + P_r M_Δs ]   (D × (D + U + E)),
//!
//! M = [M_xu, M_Δs]. In propagation, [x; u] ~ N(m, s) and the GP gives Δs's
//! mean M_g, covariance S_g and G = s⁻¹ cov([x; u], Δs) ((D + U) × E), so
//! Σ_ξ = [[s, sG], [Gᵀs, S_g]] and (writing N = [N_1, N_2])
//!
//!     mean = N_1 m + N_2 M_g
//!     cov  = N_1 s N_1ᵀ + T + Tᵀ + N_2 S_g N_2ᵀ + P_r Σ_κ P_rᵀ,   T = N_1 s G N_2ᵀ
//!     C    = s⁻¹ cov([x; u], x_{t+1}) = N_1ᵀ + G N_2ᵀ              ((D + U) × D)
//!
//! no inverse of s needed. For the standard model (F = 0) N = [[I_D 0], I_D].

use nalgebra::{DMatrix, DVector};

use super::spec::Structure;
use crate::core::CoreError;
use crate::core::moments::{Gaussian, Moments};

/// The joint Gaussian of [ξ; Δŝ] (eq. 7). `m`: F × dim ξ, `xi`: N(μ_ξ, Σ_ξ),
/// `kappa_var`: the F diagonal entries of Σ_κ. Returns dim ξ + F moments.
pub fn reconstruct_joint(
    m: &DMatrix<f64>,
    xi: &Gaussian,
    kappa_var: &[f64],
) -> Result<Gaussian, CoreError> {
    let k = xi.mean.len();
    let f = m.nrows();
    if m.ncols() != k || xi.cov.shape() != (k, k) {
        return Err(CoreError::DimensionMismatch {
            what: "reconstruction: columns of M vs dim xi",
            expected: k,
            got: m.ncols(),
        });
    }
    if kappa_var.len() != f {
        return Err(CoreError::DimensionMismatch {
            what: "reconstruction: Sigma_kappa entries",
            expected: f,
            got: kappa_var.len(),
        });
    }
    let mut mean = DVector::zeros(k + f);
    mean.rows_mut(0, k).copy_from(&xi.mean);
    mean.rows_mut(k, f).copy_from(&(m * &xi.mean));
    let sm = &xi.cov * m.transpose();
    let mut cov = DMatrix::zeros(k + f, k + f);
    cov.view_mut((0, 0), (k, k)).copy_from(&xi.cov);
    cov.view_mut((0, k), (k, f)).copy_from(&sm);
    cov.view_mut((k, 0), (f, k)).copy_from(&sm.transpose());
    let mut rr = m * &sm;
    for (j, v) in kappa_var.iter().enumerate() {
        rr[(j, j)] += v;
    }
    cov.view_mut((k, k), (f, f)).copy_from(&rr);
    Ok(Gaussian { mean, cov })
}

/// The map ξ ↦ x_{t+1} of a model structure with a given Σ_κ.
#[derive(Debug, Clone, PartialEq)]
pub struct Reconstruction {
    /// N_1 = [I_D 0] + P_r M_xu (D × (D + U)).
    pub n_xu: DMatrix<f64>,
    /// N_2 = P_m + P_r M_Δs (D × E).
    pub n_ds: DMatrix<f64>,
    /// P_r Σ_κ P_rᵀ (D × D).
    pub kappa_cov: DMatrix<f64>,
}

impl Reconstruction {
    /// Builds N from the structure; `kappa_var`: σ_κ² per reconstructed state
    /// (F, order of [`Structure::reconstructed`]), each finite and ≥ 0.
    pub fn new(structure: &Structure, kappa_var: &[f64]) -> Result<Self, CoreError> {
        let d = structure.state_dim;
        let u = structure.action_dim;
        let e = structure.n_modelled();
        let f = structure.n_reconstructed();
        if kappa_var.len() != f {
            return Err(CoreError::DimensionMismatch {
                what: "Sigma_kappa entries",
                expected: f,
                got: kappa_var.len(),
            });
        }
        if kappa_var.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(CoreError::InvalidSpec(
                "Sigma_kappa entries must be finite and non-negative".into(),
            ));
        }
        let mut n_xu = DMatrix::zeros(d, d + u);
        for i in 0..d {
            n_xu[(i, i)] = 1.0;
        }
        let mut n_ds = DMatrix::zeros(d, e);
        for (j, &i) in structure.modelled.iter().enumerate() {
            n_ds[(i, j)] = 1.0;
        }
        let mut kappa_cov = DMatrix::zeros(d, d);
        for (r, &i) in structure.reconstructed.iter().enumerate() {
            for c in 0..(d + u) {
                n_xu[(i, c)] += structure.m[(r, c)];
            }
            for c in 0..e {
                n_ds[(i, c)] += structure.m[(r, d + u + c)];
            }
            kappa_cov[(i, i)] = kappa_var[r];
        }
        Ok(Self {
            n_xu,
            n_ds,
            kappa_cov,
        })
    }

    /// D.
    pub fn state_dim(&self) -> usize {
        self.n_xu.nrows()
    }

    /// Moments of x_{t+1} (module doc): `m` (D + U), `s` ((D + U)²), `mg` (E),
    /// `sg` (E × E), `g` = s⁻¹ cov([x; u], Δs) ((D + U) × E).
    pub fn next_state(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        mg: &DVector<f64>,
        sg: &DMatrix<f64>,
        g: &DMatrix<f64>,
    ) -> Moments {
        let (mean, cov) = self.next_state_cross(m, s, mg, sg, &(s * g));
        let io = self.n_xu.transpose() + g * self.n_ds.transpose();
        Moments { mean, cov, io }
    }

    /// Mean and covariance of x_{t+1} from the cross-covariance
    /// X = cov([x; u], Δs) ((D + U) × E) itself, as the propagation's joint
    /// Gaussian carries it: mean = N_1 m + N_2 M_g,
    /// cov = N_1 s N_1ᵀ + T + Tᵀ + N_2 S_g N_2ᵀ + P_r Σ_κ P_rᵀ, T = N_1 X N_2ᵀ
    /// (symmetrised).
    pub fn next_state_cross(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        mg: &DVector<f64>,
        sg: &DMatrix<f64>,
        x: &DMatrix<f64>,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let mean = &self.n_xu * m + &self.n_ds * mg;
        let t = &self.n_xu * x * self.n_ds.transpose();
        let mut cov = &self.n_xu * s * self.n_xu.transpose()
            + &t
            + t.transpose()
            + &self.n_ds * sg * self.n_ds.transpose()
            + &self.kappa_cov;
        cov = (&cov + cov.transpose()) * 0.5;
        (mean, cov)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{random_spd, random_vector, rng};
    use crate::core::relations::spec::{Method, ModelSpec, PositionVelocityPair};
    use rand::Rng;
    use rand_distr::StandardNormal;

    fn sample(r: &mut impl Rng, l: &DMatrix<f64>, mu: &DVector<f64>) -> DVector<f64> {
        let e = DVector::from_fn(mu.len(), |_, _| r.sample::<f64, _>(StandardNormal));
        mu + l * e
    }

    // Reference: 4·10⁵ Monte Carlo samples of ξ and κ pushed through
    // Δŝ = Mξ + κ; means within 0.01 and covariances within 0.02 (entries
    // are O(1), sampling std ≈ 2/√n ≈ 0.003).
    #[test]
    fn eq7_joint_matches_monte_carlo() {
        let mut r = rng(11);
        let k = 5;
        let m = DMatrix::from_fn(2, k, |_, _| r.sample::<f64, _>(StandardNormal));
        let xi = Gaussian {
            mean: random_vector(&mut r, k, 1.0),
            cov: random_spd(&mut r, k, 1.0),
        };
        let kv = [0.3, 0.05];
        let j = reconstruct_joint(&m, &xi, &kv).unwrap();
        let l = xi.cov.clone().cholesky().unwrap().l();
        let n = 400_000;
        let mut mean = DVector::zeros(k + 2);
        let mut second = DMatrix::zeros(k + 2, k + 2);
        for _ in 0..n {
            let x = sample(&mut r, &l, &xi.mean);
            let mut y = &m * &x;
            for (a, v) in kv.iter().enumerate() {
                y[a] += v.sqrt() * r.sample::<f64, _>(StandardNormal);
            }
            let mut full = DVector::zeros(k + 2);
            full.rows_mut(0, k).copy_from(&x);
            full.rows_mut(k, 2).copy_from(&y);
            mean += &full;
            second.ger(1.0, &full, &full, 1.0);
        }
        mean /= n as f64;
        let cov = second / n as f64 - &mean * mean.transpose();
        assert!((&mean - &j.mean).amax() < 0.01, "{mean} vs {}", j.mean);
        assert!((&cov - &j.cov).amax() < 0.02, "{cov} vs {}", j.cov);
    }

    // Reference: eq. 7 applied to ξ by hand, then x_{t+1} = x_t + Δ assembled
    // entry by entry (an independent route to the same moments).
    #[test]
    fn next_state_agrees_with_eq7_assembly() {
        let mut r = rng(12);
        let spec = ModelSpec::with_pairs(
            Method::Integral,
            4,
            1,
            0.1,
            vec![],
            vec![
                PositionVelocityPair {
                    position: 0,
                    velocity: 2,
                },
                PositionVelocityPair {
                    position: 3,
                    velocity: 1,
                },
            ],
        );
        let st = spec.validate().unwrap();
        let kv = [0.01, 0.02];
        let rec = Reconstruction::new(&st, &kv).unwrap();
        let (d, u, e) = (4, 1, 2);
        // A joint Gaussian over ξ = [x; u; Δs].
        let full = random_spd(&mut r, d + u + e, 1.0);
        let mu = random_vector(&mut r, d + u + e, 1.0);
        let s = full.view((0, 0), (d + u, d + u)).into_owned();
        let m = mu.rows(0, d + u).into_owned();
        let mg = mu.rows(d + u, e).into_owned();
        let sg = full.view((d + u, d + u), (e, e)).into_owned();
        let cross = full.view((0, d + u), (d + u, e)).into_owned();
        let g = s.clone().cholesky().unwrap().solve(&cross);
        let out = rec.next_state(&m, &s, &mg, &sg, &g);

        let joint = reconstruct_joint(
            &st.m,
            &Gaussian {
                mean: mu,
                cov: full,
            },
            &kv,
        )
        .unwrap();
        // Index of each state's change in the joint [ξ; Δŝ].
        let change = |i: usize| {
            if let Some(j) = st.modelled_position(i) {
                d + u + j
            } else {
                d + u + e + st.reconstructed.iter().position(|&k| k == i).unwrap()
            }
        };
        for i in 0..d {
            let mi = joint.mean[i] + joint.mean[change(i)];
            assert!((out.mean[i] - mi).abs() < 1e-12);
            for j in 0..d {
                let (a, b) = (change(i), change(j));
                let cij =
                    joint.cov[(i, j)] + joint.cov[(i, b)] + joint.cov[(a, j)] + joint.cov[(a, b)];
                assert!((out.cov[(i, j)] - cij).abs() < 1e-12);
            }
        }
        // C: s⁻¹ cov([x;u], x_{t+1}).
        let mut cross_next = DMatrix::zeros(d + u, d);
        for c in 0..(d + u) {
            for i in 0..d {
                cross_next[(c, i)] = joint.cov[(c, i)] + joint.cov[(c, change(i))];
            }
        }
        let c_ref = s.cholesky().unwrap().solve(&cross_next);
        assert!((&out.io - &c_ref).amax() < 1e-10);
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let st = ModelSpec::standard(2, 1, 0.1, vec![]).validate().unwrap();
        assert!(Reconstruction::new(&st, &[0.1]).is_err());
        let st = ModelSpec::with_pairs(
            Method::Integral,
            2,
            1,
            0.1,
            vec![],
            vec![PositionVelocityPair {
                position: 1,
                velocity: 0,
            }],
        )
        .validate()
        .unwrap();
        assert!(Reconstruction::new(&st, &[-1.0]).is_err());
        assert!(Reconstruction::new(&st, &[f64::NAN]).is_err());
        let xi = Gaussian {
            mean: DVector::zeros(3),
            cov: DMatrix::identity(3, 3),
        };
        assert!(reconstruct_joint(&st.m, &xi, &[0.1]).is_err());
    }
}
