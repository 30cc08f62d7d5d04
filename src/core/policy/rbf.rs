//! The RBF-network policy, PILCO's "deterministic GP" (MATH.md §4; PILCO
//! `control/congp.m` on `gp/gp2d.m`):
//!
//!     π_u(z) = Σ_i w_ui exp(−½ (z − c_i)ᵀ Λ_u⁻¹ (z − c_i)),
//!     w_u = (K_u + σ_π² I)⁻¹ t_u,
//!
//! with N centres c_i (shared by the U outputs), pseudo-targets t (N × U),
//! per-output length-scales Λ_u = diag(ℓ_u²), signal α = 1 and σ_π = 0.01
//! fixed (as `congp.m` fixes them). At a Gaussian input its moments are those
//! of GP moment matching without the model-variance term
//! ([`OutputVariance::MeanOnly`]), plus 1e-6 on the output variance.
//!
//! Parameters ψ (P = N·A + N·U + A·U), flattened column-major block by block:
//!
//! | block | entry | index |
//! |---|---|---|
//! | centres (N × A) | c_id | i + N·d |
//! | pseudo-targets (N × U) | t_iu | N·A + i + N·u |
//! | log length-scales (A × U) | log ℓ_ud | N·A + N·U + d + A·u |
//!
//! Parameter Jacobians are analytic: the direct dependence of q and Q on the
//! centres and length-scales (β held fixed), plus the chain through
//! β = (K + σ_π² I)⁻¹ t, dβ = (K + σ_π² I)⁻¹ (dt − dK β).

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::core::CoreError;
use crate::core::gp::kernel::se_ard_gram;
use crate::core::gp::{PredictiveGp, SeArdHyper};
use crate::core::moments::gp::{MatchResult, OutputVariance, moment_match, pair_geometry};
use crate::core::moments::{
    GaussianBlock, InputJacobians, Moments, ParamJacobians, ParametricBlock, check_input,
};

/// σ_π, the fixed noise standard deviation of the policy GP (`congp.m`).
pub const POLICY_NOISE_STD: f64 = 0.01;
/// Added to each output variance (`gp2d.m`), so S stays positive definite.
pub const OUTPUT_VARIANCE_JITTER: f64 = 1e-6;

/// An RBF policy with N centres, input dimension A and U outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct RbfPolicy {
    /// c (N × A).
    centres: DMatrix<f64>,
    /// t (N × U).
    targets: DMatrix<f64>,
    /// log ℓ (A × U), one column per output.
    log_lengthscales: DMatrix<f64>,
    /// The derived predictive form: support c, per output β = (K + σ_π² I)⁻¹ t
    /// and `inv_k` = (K + σ_π² I)⁻¹ (used by the parameter Jacobians).
    gp: PredictiveGp,
}

impl RbfPolicy {
    /// A policy from centres (N × A), pseudo-targets (N × U) and log
    /// length-scales (A × U).
    ///
    /// Errors: `DimensionMismatch`, `NonFinite`, `NotEnoughData` (N = 0),
    /// `NotPositiveDefinite` (K + σ_π² I).
    pub fn new(
        centres: DMatrix<f64>,
        targets: DMatrix<f64>,
        log_lengthscales: DMatrix<f64>,
    ) -> Result<Self, CoreError> {
        let (n, a) = centres.shape();
        if targets.nrows() != n {
            return Err(CoreError::DimensionMismatch {
                what: "RBF pseudo-targets (rows = centres)",
                expected: n,
                got: targets.nrows(),
            });
        }
        if log_lengthscales.nrows() != a || log_lengthscales.ncols() != targets.ncols() {
            return Err(CoreError::DimensionMismatch {
                what: "RBF log length-scales (A × U)",
                expected: a * targets.ncols(),
                got: log_lengthscales.len(),
            });
        }
        if n == 0 || a == 0 || targets.ncols() == 0 {
            return Err(CoreError::NotEnoughData {
                reason: "an RBF policy needs at least one centre, input and output".into(),
            });
        }
        let hypers: Vec<SeArdHyper> = (0..targets.ncols())
            .map(|u| SeArdHyper {
                log_lengthscales: log_lengthscales.column(u).into_owned(),
                log_signal_std: 0.0,
                log_noise_std: POLICY_NOISE_STD.ln(),
            })
            .collect();
        let (gp, _) = PredictiveGp::from_hyperparameters(&centres, &targets, &hypers)?;
        Ok(Self {
            centres,
            targets,
            log_lengthscales,
            gp,
        })
    }

    /// A seeded random policy (PILCO practice): centres drawn from the
    /// Gaussian N(`input_mean`, `input_cov`) of the policy input, targets
    /// N(0, `target_std`²), every output with `log_lengthscales` (A).
    #[allow(clippy::too_many_arguments)]
    pub fn random(
        n_centres: usize,
        n_outputs: usize,
        input_mean: &DVector<f64>,
        input_cov: &DMatrix<f64>,
        log_lengthscales: &DVector<f64>,
        target_std: f64,
        seed: u64,
    ) -> Result<Self, CoreError> {
        let a = input_mean.len();
        check_input(a, input_mean, input_cov)?;
        if log_lengthscales.len() != a {
            return Err(CoreError::DimensionMismatch {
                what: "RBF log length-scales",
                expected: a,
                got: log_lengthscales.len(),
            });
        }
        if !target_std.is_finite() || target_std < 0.0 {
            return Err(CoreError::InvalidSpec(
                "RBF target spread must be finite and non-negative".into(),
            ));
        }
        let l = input_cov
            .clone()
            .cholesky()
            .ok_or(CoreError::NotPositiveDefinite {
                what: "RBF centre distribution covariance",
                max_jitter: 0.0,
            })?
            .l();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut centres = DMatrix::zeros(n_centres, a);
        for i in 0..n_centres {
            let xi = DVector::from_fn(a, |_, _| rng.sample::<f64, _>(StandardNormal));
            let c = input_mean + &l * xi;
            centres.set_row(i, &c.transpose());
        }
        let targets = DMatrix::from_fn(n_centres, n_outputs, |_, _| {
            target_std * rng.sample::<f64, _>(StandardNormal)
        });
        let ll = DMatrix::from_fn(a, n_outputs, |d, _| log_lengthscales[d]);
        Self::new(centres, targets, ll)
    }

    /// N.
    pub fn n_centres(&self) -> usize {
        self.centres.nrows()
    }

    /// c (N × A).
    pub fn centres(&self) -> &DMatrix<f64> {
        &self.centres
    }

    /// t (N × U).
    pub fn targets(&self) -> &DMatrix<f64> {
        &self.targets
    }

    /// log ℓ (A × U).
    pub fn log_lengthscales(&self) -> &DMatrix<f64> {
        &self.log_lengthscales
    }

    /// The predictive form (support = centres, β per output).
    pub fn predictive_gp(&self) -> &PredictiveGp {
        &self.gp
    }

    /// π(z) (U) at a known input z (A): the network's output, unsquashed.
    pub fn act(&self, z: &DVector<f64>) -> Result<DVector<f64>, CoreError> {
        let a = self.centres.ncols();
        if z.len() != a {
            return Err(CoreError::DimensionMismatch {
                what: "policy input",
                expected: a,
                got: z.len(),
            });
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "policy input",
            });
        }
        let out = DVector::from_fn(self.gp.output_dim(), |u, _| {
            let o = &self.gp.outputs[u];
            let il = o.hyper.inv_lengthscales_sq();
            (0..self.n_centres())
                .map(|i| {
                    let d2: f64 = (0..a)
                        .map(|d| (z[d] - self.centres[(i, d)]).powi(2) * il[d])
                        .sum();
                    o.beta[i] * (-0.5 * d2).exp()
                })
                .sum()
        });
        Ok(out)
    }

    fn finish_moments(mut m: Moments) -> Moments {
        for u in 0..m.cov.nrows() {
            m.cov[(u, u)] += OUTPUT_VARIANCE_JITTER;
        }
        m
    }

    /// dψ-Jacobians from one moment-matching result (see the module doc).
    fn param_jacobians(
        &self,
        s: &DMatrix<f64>,
        r: &MatchResult,
    ) -> Result<ParamJacobians, CoreError> {
        let (n, a) = self.centres.shape();
        let e = self.gp.output_dim();
        let np = self.n_params();
        let chain = Chain::new(self);
        let parts = &r.mean_parts;

        let mut dmean = DMatrix::zeros(e, np);
        let mut dio = DMatrix::zeros(a * e, np);
        let mut dcov = DMatrix::zeros(e * e, np);

        for (u, p) in parts.iter().enumerate() {
            let beta = &self.gp.outputs[u].beta;
            let bq = beta.component_mul(&p.q);
            // d log q_i / d log ℓ_d = Λ_dd (t_id² − Ψ_dd) + 1.
            let dlogq = DMatrix::from_fn(n, a, |i, d| {
                (p.t[(i, d)].powi(2) - p.psi[(d, d)]) / p.inv_lam[d] + 1.0
            });
            // M_u.
            let mut g = Grad::zeros(n, a, e);
            for i in 0..n {
                g.beta[(i, u)] = p.q[i];
                for d in 0..a {
                    g.x[(i, d)] = -bq[i] * p.t[(i, d)];
                    g.ll[(d, u)] += bq[i] * dlogq[(i, d)];
                }
            }
            dmean.set_row(u, &chain.apply(&g).transpose());
            // C_u, entry d'.
            for dp in 0..a {
                let mut g = Grad::zeros(n, a, e);
                for d in 0..a {
                    g.ll[(d, u)] = -2.0 / p.inv_lam[d] * p.psi[(dp, d)] * p.io[d];
                }
                for i in 0..n {
                    g.beta[(i, u)] = p.q[i] * p.t[(i, dp)];
                    for d in 0..a {
                        g.x[(i, d)] = bq[i] * (p.psi[(dp, d)] - p.t[(i, dp)] * p.t[(i, d)]);
                        g.ll[(d, u)] += bq[i] * p.t[(i, dp)] * dlogq[(i, d)];
                    }
                }
                dio.set_row(dp + a * u, &chain.apply(&g).transpose());
            }
        }

        for u in 0..e {
            for v in 0..=u {
                let g = self.pair_grad(u, v, s, r)?;
                let mut row = chain.apply(&g);
                row -= dmean.row(v).transpose() * parts[u].mean;
                row -= dmean.row(u).transpose() * parts[v].mean;
                dcov.set_row(u + e * v, &row.transpose());
                dcov.set_row(v + e * u, &row.transpose());
            }
        }
        if dmean
            .iter()
            .chain(dio.iter())
            .chain(dcov.iter())
            .any(|v| !v.is_finite())
        {
            return Err(CoreError::NonFinite {
                what: "RBF policy parameter Jacobians",
            });
        }
        Ok(ParamJacobians {
            dmean_dp: dmean,
            dcov_dp: dcov,
            dio_dp: dio,
        })
    }

    /// Direct and β-gradients of the non-central Σ_jk β_uj β_vk Q_jk.
    fn pair_grad(
        &self,
        u: usize,
        v: usize,
        s: &DMatrix<f64>,
        r: &MatchResult,
    ) -> Result<Grad, CoreError> {
        let (n, a) = self.centres.shape();
        let e = self.gp.output_dim();
        let (pu, pv) = (&r.mean_parts[u], &r.mean_parts[v]);
        let (bu, bv) = (&self.gp.outputs[u].beta, &self.gp.outputs[v].beta);
        let geo = pair_geometry(&pu.inv_lam, &pv.inv_lam, s)?;
        let t = &geo.t;
        let w = &pu.a * t; // rows T a_j
        let y = &pv.a * t; // rows T b_k
        let q = DMatrix::from_fn(n, n, |j, k| {
            let mut quad = 0.0;
            for d in 0..a {
                quad += (pu.a[(j, d)] + pv.a[(k, d)]) * (w[(j, d)] + y[(k, d)]);
            }
            (pu.log_k[j] + pv.log_k[k] - 0.5 * geo.log_det_r + 0.5 * quad).exp()
        });
        let p = DMatrix::from_fn(n, n, |j, k| bu[j] * bv[k] * q[(j, k)]);
        let rs = DVector::from_fn(n, |j, _| p.row(j).sum());
        let cs = DVector::from_fn(n, |k, _| p.column(k).sum());
        let py = &p * &y;
        let ptw = p.tr_mul(&w);

        let mut g = Grad::zeros(n, a, e);
        let qbv = &q * bv;
        let qtbu = q.tr_mul(bu);
        for i in 0..n {
            g.beta[(i, u)] += qbv[i];
            g.beta[(i, v)] += qtbu[i];
            for d in 0..a {
                g.x[(i, d)] = -rs[i] * pu.a[(i, d)]
                    + pu.inv_lam[d] * (rs[i] * w[(i, d)] + py[(i, d)])
                    - cs[i] * pv.a[(i, d)]
                    + pv.inv_lam[d] * (cs[i] * y[(i, d)] + ptw[(i, d)]);
            }
        }
        let nu = &r.nu;
        for d in 0..a {
            let tdd = t[(d, d)];
            let (mut su, mut sv) = (0.0, 0.0);
            for k in 0..n {
                for j in 0..n {
                    let pjk = p[(j, k)];
                    let tz = w[(j, d)] + y[(k, d)];
                    let common = -0.5 * tdd - 0.5 * tz * tz;
                    su += pjk * (common - 0.5 * nu[(j, d)].powi(2) + nu[(j, d)] * tz);
                    sv += pjk * (common - 0.5 * nu[(k, d)].powi(2) + nu[(k, d)] * tz);
                }
            }
            g.ll[(d, u)] += -2.0 * pu.inv_lam[d] * su;
            g.ll[(d, v)] += -2.0 * pv.inv_lam[d] * sv;
        }
        Ok(g)
    }
}

/// Gradient of one scalar output with β held fixed: direct parts in the
/// centres and log length-scales, and the part through β.
struct Grad {
    /// ∂y/∂c (N × A).
    x: DMatrix<f64>,
    /// ∂y/∂β (N × U).
    beta: DMatrix<f64>,
    /// ∂y/∂log ℓ (A × U).
    ll: DMatrix<f64>,
}

impl Grad {
    fn zeros(n: usize, a: usize, e: usize) -> Self {
        Self {
            x: DMatrix::zeros(n, a),
            beta: DMatrix::zeros(n, e),
            ll: DMatrix::zeros(a, e),
        }
    }
}

/// The chain through β = (K + σ²I)⁻¹ t: per output u the kernel K_u and,
/// per input dimension d, E_ud = K_u ∘ [x_id − x_jd] and
/// G_ud = K_u ∘ [(x_id − x_jd)²].
struct Chain<'p> {
    policy: &'p RbfPolicy,
    k_diff: Vec<Vec<DMatrix<f64>>>,
    k_diff2: Vec<Vec<DMatrix<f64>>>,
}

impl<'p> Chain<'p> {
    fn new(policy: &'p RbfPolicy) -> Self {
        let c = &policy.centres;
        let (n, a) = c.shape();
        let mut k_diff = Vec::new();
        let mut k_diff2 = Vec::new();
        for o in &policy.gp.outputs {
            let k = se_ard_gram(c, &o.hyper);
            let mut e1 = Vec::with_capacity(a);
            let mut e2 = Vec::with_capacity(a);
            for d in 0..a {
                e1.push(DMatrix::from_fn(n, n, |i, j| {
                    k[(i, j)] * (c[(i, d)] - c[(j, d)])
                }));
                e2.push(DMatrix::from_fn(n, n, |i, j| {
                    k[(i, j)] * (c[(i, d)] - c[(j, d)]).powi(2)
                }));
            }
            k_diff.push(e1);
            k_diff2.push(e2);
        }
        Self {
            policy,
            k_diff,
            k_diff2,
        }
    }

    /// dy/dψ (P) from a [`Grad`]: with h_u = (K_u + σ²I)⁻¹ ∂y/∂β_u,
    /// dy/dt_u = h_u, dy/dc_id += Σ_u λ_ud (h_ui (E_ud β_u)_i + β_ui (E_ud h_u)_i),
    /// dy/dlog ℓ_ud += −λ_ud h_uᵀ G_ud β_u.
    fn apply(&self, g: &Grad) -> DVector<f64> {
        let pol = self.policy;
        let (n, a) = pol.centres.shape();
        let e = pol.gp.output_dim();
        let mut out = DVector::zeros(pol.n_params());
        let (off_t, off_l) = (n * a, n * a + n * e);
        let mut dx = g.x.clone();
        let mut dl = g.ll.clone();
        for (u, o) in pol.gp.outputs.iter().enumerate() {
            let h = &o.inv_k * g.beta.column(u);
            for i in 0..n {
                out[off_t + i + n * u] = h[i];
            }
            let il = o.hyper.inv_lengthscales_sq();
            for d in 0..a {
                let eb = &self.k_diff[u][d] * &o.beta;
                let eh = &self.k_diff[u][d] * &h;
                for i in 0..n {
                    dx[(i, d)] += il[d] * (h[i] * eb[i] + o.beta[i] * eh[i]);
                }
                dl[(d, u)] -= il[d] * h.dot(&(&self.k_diff2[u][d] * &o.beta));
            }
        }
        for d in 0..a {
            for i in 0..n {
                out[i + n * d] = dx[(i, d)];
            }
        }
        for u in 0..e {
            for d in 0..a {
                out[off_l + d + a * u] = dl[(d, u)];
            }
        }
        out
    }
}

impl GaussianBlock for RbfPolicy {
    fn boxed_copy(&self) -> Option<Box<dyn GaussianBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }

    fn input_dim(&self) -> usize {
        self.centres.ncols()
    }

    fn output_dim(&self) -> usize {
        self.targets.ncols()
    }

    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        let r = moment_match(&self.gp, OutputVariance::MeanOnly, m, s, false)?;
        Ok(Self::finish_moments(r.moments))
    }

    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let r = moment_match(&self.gp, OutputVariance::MeanOnly, m, s, true)?;
        let j = r.jacobians.ok_or_else(|| {
            CoreError::InvalidSpec("moment matching returned no Jacobians".into())
        })?;
        Ok((Self::finish_moments(r.moments), j))
    }
}

impl ParametricBlock for RbfPolicy {
    fn boxed_param_copy(&self) -> Option<Box<dyn ParametricBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }

    fn n_params(&self) -> usize {
        let (n, a) = self.centres.shape();
        let u = self.targets.ncols();
        n * a + n * u + a * u
    }

    fn params(&self) -> DVector<f64> {
        let mut p = Vec::with_capacity(self.n_params());
        p.extend_from_slice(self.centres.as_slice());
        p.extend_from_slice(self.targets.as_slice());
        p.extend_from_slice(self.log_lengthscales.as_slice());
        DVector::from_vec(p)
    }

    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError> {
        if p.len() != self.n_params() {
            return Err(CoreError::DimensionMismatch {
                what: "RBF policy parameters",
                expected: self.n_params(),
                got: p.len(),
            });
        }
        if p.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "RBF policy parameters",
            });
        }
        let (n, a) = self.centres.shape();
        let u = self.targets.ncols();
        let s = p.as_slice();
        let centres = DMatrix::from_column_slice(n, a, &s[..n * a]);
        let targets = DMatrix::from_column_slice(n, u, &s[n * a..n * a + n * u]);
        let ll = DMatrix::from_column_slice(a, u, &s[n * a + n * u..]);
        *self = Self::new(centres, targets, ll)?;
        Ok(())
    }

    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError> {
        let r = moment_match(&self.gp, OutputVariance::MeanOnly, m, s, true)?;
        let pj = self.param_jacobians(s, &r)?;
        let j = r.jacobians.ok_or_else(|| {
            CoreError::InvalidSpec("moment matching returned no Jacobians".into())
        })?;
        Ok((Self::finish_moments(r.moments), j, pj))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::testing::{
        check_input_jacobians, check_param_jacobians, random_spd, random_vector, rng,
    };

    /// (seed, N, A, U).
    const CONFIGS: [(u64, usize, usize, usize); 2] = [(1, 10, 3, 1), (2, 20, 5, 3)];

    fn setup(seed: u64, n: usize, a: usize, u: usize) -> (RbfPolicy, DVector<f64>, DMatrix<f64>) {
        let mut r = rng(seed);
        let m0 = random_vector(&mut r, a, 0.5);
        let s0 = random_spd(&mut r, a, 1.0);
        let ll = DVector::from_fn(a, |d, _| -0.2 + 0.1 * d as f64);
        let mut pol = RbfPolicy::random(n, u, &m0, &s0, &ll, 1.0, seed).unwrap();
        // Different length-scales per output, so cross terms are exercised.
        let mut p = pol.params();
        let off = n * a + n * u;
        for k in off..p.len() {
            p[k] += 0.2 * random_vector(&mut r, 1, 1.0)[0];
        }
        pol.set_params(&p).unwrap();
        let m = random_vector(&mut r, a, 0.5);
        let s = random_spd(&mut r, a, 0.3);
        (pol, m, s)
    }

    #[test]
    fn input_jacobians_match_finite_differences() {
        // Reference: central finite differences (testing::check_input_jacobians).
        for (seed, n, a, u) in CONFIGS {
            let (pol, m, s) = setup(seed, n, a, u);
            assert!(check_input_jacobians(&pol, &m, &s, 1e-6) < 1e-6);
        }
    }

    #[test]
    fn param_jacobians_match_finite_differences() {
        // Reference: central finite differences in ψ (testing::check_param_jacobians).
        for (seed, n, a, u) in CONFIGS {
            let (pol, m, s) = setup(seed, n, a, u);
            assert!(check_param_jacobians(&pol, &m, &s, 1e-6) < 1e-6);
        }
    }

    #[test]
    fn moments_match_monte_carlo() {
        // Reference: 2·10⁵ samples z ~ N(m, s) through act(z); every entry of
        // M, S and Lᵀ C within 5 standard errors of its estimate (mc module),
        // plus 2e-6 for S's 1e-6 jitter.
        for (seed, n, a, u) in CONFIGS {
            let (pol, m, s) = setup(seed, n, a, u);
            let an = pol.moments(&m, &s).unwrap();
            let f = |z: &DVector<f64>| pol.act(z).unwrap();
            let mc = monte_carlo(&f, &m, &s, 200_000, seed + 7);
            assert_close_to_mc(&an, &mc, 5.0, 2e-6);
        }
    }

    #[test]
    fn zero_input_variance_gives_act() {
        // Reference: act(m), the network at a point; S → the 1e-6 jitter.
        for (seed, n, a, u) in CONFIGS {
            let (pol, m, _) = setup(seed, n, a, u);
            let s = DMatrix::identity(a, a) * 1e-12;
            let mm = pol.moments(&m, &s).unwrap();
            let act = pol.act(&m).unwrap();
            assert!((&mm.mean - &act).norm() < 1e-9);
            let jit = DMatrix::identity(u, u) * OUTPUT_VARIANCE_JITTER;
            assert!((&mm.cov - jit).norm() < 1e-9);
        }
    }

    #[test]
    fn weights_interpolate_pseudo_targets() {
        // Reference: with σ_π = 0.01 the network nearly interpolates its
        // pseudo-targets at well-separated centres: π(c_i) = K(K + σ²I)⁻¹ t.
        let c = DMatrix::from_row_slice(3, 1, &[-3.0, 0.0, 3.0]);
        let t = DMatrix::from_row_slice(3, 1, &[1.0, -2.0, 0.5]);
        let pol = RbfPolicy::new(c.clone(), t.clone(), DMatrix::from_element(1, 1, 0.0)).unwrap();
        for i in 0..3 {
            let y = pol.act(&DVector::from_element(1, c[(i, 0)])).unwrap();
            assert!((y[0] - t[(i, 0)]).abs() < 1e-3, "{} vs {}", y[0], t[(i, 0)]);
        }
    }

    #[test]
    fn params_round_trip_and_validate() {
        let (mut pol, _, _) = setup(3, 5, 2, 2);
        let p = pol.params();
        assert_eq!(p.len(), 5 * 2 + 5 * 2 + 2 * 2);
        assert_eq!(pol.centres()[(3, 1)], p[3 + 5]);
        assert_eq!(pol.targets()[(4, 1)], p[10 + 4 + 5]);
        assert_eq!(pol.log_lengthscales()[(1, 1)], p[20 + 1 + 2]);
        let before = pol.clone();
        pol.set_params(&p).unwrap();
        assert_eq!(pol, before);
        assert!(pol.set_params(&DVector::zeros(3)).is_err());
        let mut bad = p.clone();
        bad[0] = f64::NAN;
        assert!(pol.set_params(&bad).is_err());
        assert!(pol.act(&DVector::zeros(3)).is_err());
    }
}
