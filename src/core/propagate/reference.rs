//! An independent, deliberately plain implementation of PILCO's multi-step
//! propagation, written from MATH.md (§2 moment matching, §3 the step, §3a
//! angle features, §4 policies and the sine saturation, §5 costs, §7
//! reconstruction) and PILCO's `base/propagate.m`: the reference of the
//! step-by-step agreement tests (`reference_tests.rs`).
//!
//! It shares nothing with the fast path but the problem's data (training
//! inputs and targets, hyperparameters, policy parameters, M, Σ_κ, the cost
//! specification): one dense joint Gaussian over every variable of a step
//! (PILCO's M and S in `propagate.m`: x, the features t, the unsquashed
//! action ũ, u, Δs, Δŝ), filled block by block with
//! cov(earlier, out) = cov(earlier, in) C and read off at the end by a
//! linear map; GP moment matching as the double sums of §2 with dense
//! inverses and determinants (no GEMM tricks, no log-space, no workspace);
//! GP weights from the data by a dense inverse. It is slow (O(E² n² A²) per
//! step with small constant-factor care) and meant to be obviously right.
//!
//! [`Features::Rederived`] reproduces the approximation the propagation
//! used before issue 17: the features re-derived from a Gaussian (x, u)
//! for the GP input, so cov(u, sin θ) = cov(u, θ) E[cos θ]. The tests use it
//! to show the size of the change.

#![allow(clippy::needless_range_loop)] // index loops, as the formulas read

use nalgebra::{DMatrix, DVector};

use crate::core::augmented::Source;
use crate::core::cost::CostSpec;

/// Σ_d (a_d − b_d)² / ℓ_d², `inv_ell2` = ℓ⁻².
fn sq_dist(a: &[f64], b: &[f64], inv_ell2: &[f64]) -> f64 {
    let mut q = 0.0;
    for d in 0..a.len() {
        let r = a[d] - b[d];
        q += r * r * inv_ell2[d];
    }
    q
}

/// SE-ARD kernel α² exp(−½ Σ_d (a_d − b_d)² / ℓ_d²).
fn se(a: &[f64], b: &[f64], inv_ell2: &[f64], alpha2: f64) -> f64 {
    alpha2 * (-0.5 * sq_dist(a, b, inv_ell2)).exp()
}

/// One GP output in predictive form.
#[derive(Debug, Clone)]
struct Output {
    inv_ell2: Vec<f64>,
    alpha2: f64,
    beta: DVector<f64>,
    /// K_y⁻¹ (n × n), dense.
    kinv: DMatrix<f64>,
    /// L, K_y = L Lᵀ.
    chol_l: DMatrix<f64>,
}

/// A multi-output GP: shared inputs, independent outputs.
#[derive(Debug, Clone)]
pub struct RefGp {
    z: DMatrix<f64>,
    outputs: Vec<Output>,
    /// Include E_z[var f] (PILCO `gp0`) or not (`gp2`, the RBF policy).
    model_variance: bool,
    /// Added to every output variance (the RBF policy's 1e-6).
    jitter: f64,
    /// Compute the variances in the centred form of [`RefGp::stable_cov`].
    pub stable: bool,
}

impl RefGp {
    /// A GP regression model on inputs `z` (n × A) and targets `y`
    /// (n × E) with hyperparameters (log ℓ (A), log α, log σ_ε) per output:
    /// K_y = K + σ_ε² I, K_y⁻¹ by a dense Cholesky inverse, β = K_y⁻¹ y.
    pub fn regression(z: &DMatrix<f64>, y: &DMatrix<f64>, hypers: &[(Vec<f64>, f64, f64)]) -> Self {
        let outputs = hypers
            .iter()
            .enumerate()
            .map(|(e, (log_ell, log_sf, log_sn))| {
                output(z, &y.column(e).into_owned(), log_ell, *log_sf, *log_sn)
            })
            .collect();
        Self {
            z: z.clone(),
            outputs,
            model_variance: true,
            jitter: 0.0,
            stable: false,
        }
    }

    /// The RBF policy network (MATH.md §4): centres c (N × F), pseudo-targets
    /// t (N × U), log length-scales (F × U); α = 1, σ_π = 0.01; moments
    /// without the model variance, plus 1e-6 on the variance.
    pub fn rbf_policy(c: &DMatrix<f64>, t: &DMatrix<f64>, log_ell: &DMatrix<f64>) -> Self {
        let outputs = (0..t.ncols())
            .map(|u| {
                let le: Vec<f64> = log_ell.column(u).iter().copied().collect();
                output(c, &t.column(u).into_owned(), &le, 0.0, 0.01f64.ln())
            })
            .collect();
        Self {
            z: c.clone(),
            outputs,
            model_variance: false,
            jitter: 1e-6,
            stable: false,
        }
    }

    /// Mean M (E), covariance S (E × E) and C = s⁻¹ cov(z, f) (A × E) at
    /// z ~ N(m, s) (MATH.md §2).
    pub fn moments(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> (DVector<f64>, DMatrix<f64>, DMatrix<f64>) {
        let (n, a) = self.z.shape();
        let e = self.outputs.len();
        let nu: Vec<DVector<f64>> = (0..n)
            .map(|i| DVector::from_fn(a, |d, _| self.z[(i, d)] - m[d]))
            .collect();
        let id = DMatrix::<f64>::identity(a, a);
        let mut mean = DVector::zeros(e);
        let mut c = DMatrix::zeros(a, e);
        for (o, out) in self.outputs.iter().enumerate() {
            let inv_lam = DMatrix::from_diagonal(&DVector::from_column_slice(&out.inv_ell2));
            let lam = DMatrix::from_diagonal(&DVector::from_iterator(
                a,
                out.inv_ell2.iter().map(|v| 1.0 / v),
            ));
            let psi = (s + &lam).try_inverse().expect("s + Λ invertible");
            let log_det = log_abs_det(s * &inv_lam + &id);
            let mut w = DVector::zeros(a);
            for i in 0..n {
                let q = out.alpha2 * (-0.5 * log_det - 0.5 * nu[i].dot(&(&psi * &nu[i]))).exp();
                mean[o] += out.beta[i] * q;
                w += &nu[i] * (out.beta[i] * q);
            }
            c.set_column(o, &(&psi * w));
        }
        if self.stable {
            return (mean, self.stable_cov(m, s), c);
        }
        let mut cov = DMatrix::zeros(e, e);
        for (ia, oa) in self.outputs.iter().enumerate() {
            for (ib, ob) in self.outputs.iter().enumerate().take(ia + 1) {
                let q = self.q_matrix(ia, ib, m, s);
                let mut v = oa.beta.dot(&(&q * &ob.beta)) - mean[ia] * mean[ib];
                if ia == ib {
                    if self.model_variance {
                        v += oa.alpha2 - oa.kinv.component_mul(&q).sum();
                    }
                    v += self.jitter;
                }
                cov[(ia, ib)] = v;
                cov[(ib, ia)] = v;
            }
        }
        (mean, cov, c)
    }
}

impl RefGp {
    /// Q_ij = k_a(z_i, m) k_b(z_j, m) |R|^(−½) exp(½ ζ_ijᵀ R⁻¹ s ζ_ij) with
    /// R = s (Λ_a⁻¹ + Λ_b⁻¹) + I, ζ_ij = Λ_a⁻¹ ν_i + Λ_b⁻¹ ν_j (MATH.md §2),
    /// one entry at a time.
    fn q_matrix(&self, ia: usize, ib: usize, m: &DVector<f64>, s: &DMatrix<f64>) -> DMatrix<f64> {
        let (n, a) = self.z.shape();
        let (oa, ob) = (&self.outputs[ia], &self.outputs[ib]);
        let nu: Vec<DVector<f64>> = (0..n)
            .map(|i| DVector::from_fn(a, |d, _| self.z[(i, d)] - m[d]))
            .collect();
        let la = DMatrix::from_diagonal(&DVector::from_column_slice(&oa.inv_ell2));
        let lb = DMatrix::from_diagonal(&DVector::from_column_slice(&ob.inv_ell2));
        let r = s * (&la + &lb) + DMatrix::<f64>::identity(a, a);
        let t = r.clone().try_inverse().expect("R invertible") * s;
        let log_det_r = log_abs_det(r);
        // log k(z_i, m) without α² (α² is applied outside the exp).
        let log_k = |inv_ell2: &[f64]| -> Vec<f64> {
            (0..n)
                .map(|i| {
                    let z = self.z.row(i).transpose();
                    -0.5 * sq_dist(z.as_slice(), m.as_slice(), inv_ell2)
                })
                .collect()
        };
        let (ka, kb) = (log_k(&oa.inv_ell2), log_k(&ob.inv_ell2));
        let a_vec: Vec<DVector<f64>> = nu.iter().map(|v| &la * v).collect();
        let b_vec: Vec<DVector<f64>> = nu.iter().map(|v| &lb * v).collect();
        let mut q = DMatrix::zeros(n, n);
        let mut zeta = DVector::zeros(a);
        for i in 0..n {
            for j in 0..n {
                zeta.copy_from(&a_vec[i]);
                zeta += &b_vec[j];
                let mut quad = 0.0;
                for p in 0..a {
                    for r in 0..a {
                        quad += zeta[p] * t[(p, r)] * zeta[r];
                    }
                }
                q[(i, j)] =
                    oa.alpha2 * ob.alpha2 * (ka[i] + kb[j] - 0.5 * log_det_r + 0.5 * quad).exp();
            }
        }
        q
    }

    /// S in a centred form that never sums the large terms of βᵀQβ and
    /// tr(K⁻¹Q) (an experiment for the round-off floor, issue 17): with
    /// q_ai = α_a² |sΛ_a⁻¹ + I|^(−½) exp(−½ ν_iᵀ(s + Λ_a)⁻¹ν_i) (so
    /// M_a = β_aᵀ q_a), Q_ij = q_ai q_bj exp(δ_ij) with
    ///
    /// δ_ij = ½ ζ_ijᵀ T ζ_ij − c_ai − c_bj − ½ log|R| + ½ log|I + sΛ_a⁻¹|
    ///        + ½ log|I + sΛ_b⁻¹|,   c_ai = ½ ν_iᵀ Λ_a⁻¹ s (s + Λ_a)⁻¹ ν_i,
    ///
    /// every part O(s) and formed without cancellation (log-determinants as
    /// Σ log1p of the eigenvalues of the symmetrised s-part). Then
    /// β_aᵀQβ_b − M_a M_b = Σ_ij β_ai β_bj q_ai q_bj expm1(δ_ij) and
    /// α² − tr(K⁻¹Q) = (α² − ‖L⁻¹ q_a‖²) − Σ_ij K⁻¹_ij q_ai q_aj expm1(δ_ij).
    fn stable_cov(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> DMatrix<f64> {
        let (n, a) = self.z.shape();
        let e = self.outputs.len();
        let nu: Vec<DVector<f64>> = (0..n)
            .map(|i| DVector::from_fn(a, |d, _| self.z[(i, d)] - m[d]))
            .collect();
        let log1p_det = |d_half: &DVector<f64>| {
            let x = DMatrix::from_fn(a, a, |i, j| d_half[i] * s[(i, j)] * d_half[j]);
            let x = (&x + x.transpose()) * 0.5;
            x.symmetric_eigen()
                .eigenvalues
                .iter()
                .map(|l| l.ln_1p())
                .sum::<f64>()
        };
        // Per output: q_a, c_a, ½ log|I + sΛ_a⁻¹|.
        let per: Vec<(DVector<f64>, Vec<f64>, f64)> = self
            .outputs
            .iter()
            .map(|o| {
                let inv_lam = DMatrix::from_diagonal(&DVector::from_column_slice(&o.inv_ell2));
                let lam = DMatrix::from_diagonal(&DVector::from_iterator(
                    a,
                    o.inv_ell2.iter().map(|v| 1.0 / v),
                ));
                let psi = (s + &lam).try_inverse().expect("s + Λ invertible");
                let half_ld = 0.5
                    * log1p_det(&DVector::from_iterator(
                        a,
                        o.inv_ell2.iter().map(|v| v.sqrt()),
                    ));
                let cm = &inv_lam * s * &psi;
                let q = DVector::from_fn(n, |i, _| {
                    o.alpha2 * (-half_ld - 0.5 * nu[i].dot(&(&psi * &nu[i]))).exp()
                });
                let c: Vec<f64> = nu.iter().map(|v| 0.5 * v.dot(&(&cm * v))).collect();
                (q, c, half_ld)
            })
            .collect();
        let mut cov = DMatrix::zeros(e, e);
        for ia in 0..e {
            for ib in 0..=ia {
                let (oa, ob) = (&self.outputs[ia], &self.outputs[ib]);
                let la = DMatrix::from_diagonal(&DVector::from_column_slice(&oa.inv_ell2));
                let lb = DMatrix::from_diagonal(&DVector::from_column_slice(&ob.inv_ell2));
                let dsum = DVector::from_fn(a, |d, _| oa.inv_ell2[d] + ob.inv_ell2[d]);
                let r = s * DMatrix::from_diagonal(&dsum) + DMatrix::<f64>::identity(a, a);
                let t = r.try_inverse().expect("R invertible") * s;
                let half_ld_r = 0.5 * log1p_det(&dsum.map(f64::sqrt));
                let konst = -half_ld_r + per[ia].2 + per[ib].2;
                let (qa, ca) = (&per[ia].0, &per[ia].1);
                let (qb, cb) = (&per[ib].0, &per[ib].1);
                let mut bq = 0.0;
                let mut kq = 0.0;
                for i in 0..n {
                    let ai = &la * &nu[i];
                    for j in 0..n {
                        let zeta = &ai + &lb * &nu[j];
                        let delta = 0.5 * zeta.dot(&(&t * &zeta)) - ca[i] - cb[j] + konst;
                        let qq = qa[i] * qb[j] * delta.exp_m1();
                        bq += oa.beta[i] * ob.beta[j] * qq;
                        if ia == ib {
                            kq += oa.kinv[(i, j)] * qq;
                        }
                    }
                }
                let mut v = bq;
                if ia == ib {
                    if self.model_variance {
                        let w = oa.chol_l.solve_lower_triangular(qa).expect("L invertible");
                        v += oa.alpha2 - w.norm_squared() - kq;
                    }
                    v += self.jitter;
                }
                cov[(ia, ib)] = v;
                cov[(ib, ia)] = v;
            }
        }
        cov
    }

    /// The terms of each output variance S_aa = βᵀQβ − M² + α² − tr(K⁻¹Q)
    /// at z ~ N(m, s), with the sums of the absolute values of what each
    /// is summed from (their ratio to S_aa is the round-off amplification).
    pub fn variance_terms(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Vec<VarianceTerms> {
        let (mean, cov, _) = self.moments(m, s);
        (0..self.outputs.len())
            .map(|o| {
                let out = &self.outputs[o];
                let q = self.q_matrix(o, o, m, s);
                let bb = &out.beta * out.beta.transpose();
                VarianceTerms {
                    variance: cov[(o, o)],
                    beta_q_beta: bb.component_mul(&q).sum(),
                    beta_q_beta_abs: bb.component_mul(&q).abs().sum(),
                    mean_sq: mean[o] * mean[o],
                    alpha2: out.alpha2,
                    trace_kinv_q: out.kinv.component_mul(&q).sum(),
                    trace_kinv_q_abs: out.kinv.component_mul(&q).abs().sum(),
                }
            })
            .collect()
    }
}

/// See [`RefGp::variance_terms`].
#[derive(Debug, Clone)]
pub struct VarianceTerms {
    pub variance: f64,
    pub beta_q_beta: f64,
    /// Σ_ij |β_i β_j Q_ij|.
    pub beta_q_beta_abs: f64,
    pub mean_sq: f64,
    pub alpha2: f64,
    pub trace_kinv_q: f64,
    /// Σ_ij |(K⁻¹)_ij Q_ij|.
    pub trace_kinv_q_abs: f64,
}

/// ln |det a| from the LU factors (no overflow for large determinants).
fn log_abs_det(a: DMatrix<f64>) -> f64 {
    let u = a.lu().u();
    (0..u.nrows()).map(|i| u[(i, i)].abs().ln()).sum()
}

fn output(z: &DMatrix<f64>, y: &DVector<f64>, log_ell: &[f64], log_sf: f64, log_sn: f64) -> Output {
    let n = z.nrows();
    let inv_ell2: Vec<f64> = log_ell.iter().map(|l| (-2.0 * l).exp()).collect();
    let alpha2 = (2.0 * log_sf).exp();
    let mut k = DMatrix::zeros(n, n);
    for i in 0..n {
        for j in 0..n {
            k[(i, j)] = se(
                z.row(i).transpose().as_slice(),
                z.row(j).transpose().as_slice(),
                &inv_ell2,
                alpha2,
            );
        }
        k[(i, i)] += (2.0 * log_sn).exp();
    }
    let chol = k.cholesky().expect("K_y positive definite");
    Output {
        inv_ell2,
        alpha2,
        beta: chol.solve(y),
        kinv: chol.inverse(),
        chol_l: chol.l(),
    }
}

/// The policy of the reference controller.
#[derive(Debug, Clone)]
pub enum RefPolicy {
    Rbf(RefGp),
    /// u = W p + b.
    Linear {
        w: DMatrix<f64>,
        b: DVector<f64>,
    },
}

/// The reference controller: the policy input as a list of states and
/// sin/cos of states, the policy, and the optional sine saturation bounds.
#[derive(Debug, Clone)]
pub struct RefController {
    pub inputs: Vec<Source>,
    pub policy: RefPolicy,
    pub u_max: Option<Vec<f64>>,
}

/// The reference dynamics model.
#[derive(Debug, Clone)]
pub struct RefDynamics {
    /// The GP input z as a list of states, sin/cos of states and actions.
    pub gp_inputs: Vec<Source>,
    pub gp: RefGp,
    /// States with a GP (E), in output order.
    pub modelled: Vec<usize>,
    /// Reconstructed states (F), in M's row order.
    pub reconstructed: Vec<usize>,
    /// M (F × (D + U + E)) over ξ = [x; u; Δs].
    pub m: DMatrix<f64>,
    /// Σ_κ's diagonal (F).
    pub kappa_var: Vec<f64>,
}

/// How the GP input's features relate to the action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Features {
    /// MATH.md §3: the features are computed once and everything after
    /// them is chained through the blocks' C (PILCO `propagate.m`).
    Chained,
    /// The features of the GP input re-derived from the joint over (x, u)
    /// as if it were Gaussian (the propagation before issue 17).
    Rederived,
}

/// The whole problem: D, U, the angle states, controller, model, cost.
#[derive(Debug, Clone)]
pub struct RefProblem {
    pub d: usize,
    pub u: usize,
    pub controller: RefController,
    pub dynamics: RefDynamics,
    pub cost: CostSpec,
    pub features: Features,
}

/// One reference step's result.
#[derive(Debug, Clone)]
pub struct RefStep {
    pub mean: DVector<f64>,
    pub cov: DMatrix<f64>,
    pub action_mean: DVector<f64>,
    pub action_cov: DMatrix<f64>,
    /// The GP input z ~ N(mean, cov) of the step.
    pub gp_input: (DVector<f64>, DMatrix<f64>),
}

/// A growing joint Gaussian over all variables of a step (PILCO's M, S).
struct Joint {
    m: Vec<f64>,
    s: DMatrix<f64>,
}

impl Joint {
    fn len(&self) -> usize {
        self.m.len()
    }

    fn mean_at(&self, idx: &[usize]) -> DVector<f64> {
        DVector::from_fn(idx.len(), |i, _| self.m[idx[i]])
    }

    fn cov_at(&self, r: &[usize], c: &[usize]) -> DMatrix<f64> {
        DMatrix::from_fn(r.len(), c.len(), |i, j| self.s[(r[i], c[j])])
    }

    /// Appends block outputs with mean `mo`, covariance `so` and
    /// cov(all earlier, out) = `cross` (len × E); returns their indices.
    fn push(&mut self, mo: &DVector<f64>, so: &DMatrix<f64>, cross: &DMatrix<f64>) -> Vec<usize> {
        let n0 = self.len();
        let e = mo.len();
        let mut s = DMatrix::zeros(n0 + e, n0 + e);
        s.view_mut((0, 0), (n0, n0)).copy_from(&self.s);
        s.view_mut((0, n0), (n0, e)).copy_from(cross);
        s.view_mut((n0, 0), (e, n0)).copy_from(&cross.transpose());
        s.view_mut((n0, n0), (e, e)).copy_from(so);
        self.s = s;
        self.m.extend(mo.iter());
        (n0..n0 + e).collect()
    }

    /// Appends the outputs of a block whose input is the variables at
    /// `input`: cov(all, out) = S[:, input] C.
    fn push_block(
        &mut self,
        input: &[usize],
        mo: &DVector<f64>,
        so: &DMatrix<f64>,
        c: &DMatrix<f64>,
    ) -> Vec<usize> {
        let all: Vec<usize> = (0..self.len()).collect();
        let cross = self.cov_at(&all, input) * c;
        self.push(mo, so, &cross)
    }
}

/// Mean (2K), covariance (2K × 2K) and cov(x, t) (D × 2K) of
/// t = [sin θ_1, cos θ_1, …] at x ~ N(μ, Σ) (MATH.md §3a).
pub fn trig_moments(
    mu: &DVector<f64>,
    sigma: &DMatrix<f64>,
    angles: &[usize],
) -> (DVector<f64>, DMatrix<f64>, DMatrix<f64>) {
    let k = angles.len();
    let d = mu.len();
    let mut mean = DVector::zeros(2 * k);
    let mut cross = DMatrix::zeros(d, 2 * k);
    for (a, &j) in angles.iter().enumerate() {
        let e = (-sigma[(j, j)] / 2.0).exp();
        mean[2 * a] = e * mu[j].sin();
        mean[2 * a + 1] = e * mu[j].cos();
        for r in 0..d {
            cross[(r, 2 * a)] = sigma[(r, j)] * mean[2 * a + 1];
            cross[(r, 2 * a + 1)] = -sigma[(r, j)] * mean[2 * a];
        }
    }
    let mut cov = DMatrix::zeros(2 * k, 2 * k);
    for (a, &j) in angles.iter().enumerate() {
        for (b, &l) in angles.iter().enumerate() {
            // e·e^(±σ_jl) with e = exp(−(σ_jj + σ_ll)/2), one exponential
            // each (no 0 · ∞ for large variances).
            let h = -(sigma[(j, j)] + sigma[(l, l)]) / 2.0;
            let sjl = sigma[(j, l)];
            let (ep, en) = ((h + sjl).exp(), (h - sjl).exp());
            let (dm, sm) = (mu[j] - mu[l], mu[j] + mu[l]);
            let ss = 0.5 * (ep * dm.cos() - en * sm.cos());
            let cc = 0.5 * (ep * dm.cos() + en * sm.cos());
            let sc = 0.5 * (ep * dm.sin() + en * sm.sin());
            cov[(2 * a, 2 * b)] = ss - mean[2 * a] * mean[2 * b];
            cov[(2 * a + 1, 2 * b + 1)] = cc - mean[2 * a + 1] * mean[2 * b + 1];
            cov[(2 * a, 2 * b + 1)] = sc - mean[2 * a] * mean[2 * b + 1];
        }
    }
    for a in 0..2 * k {
        for b in 0..2 * k {
            if a % 2 == 1 && b % 2 == 0 {
                cov[(a, b)] = cov[(b, a)];
            }
        }
    }
    (mean, cov, cross)
}

/// The sine saturation u = u_max (9 sin ũ + sin 3ũ)/8 at ũ ~ N(m, v):
/// mean, covariance (MATH.md §3a identities with frequencies 1 and 3) and
/// C = v⁻¹ cov(ũ, u) = E[∂u/∂ũ] (Stein's lemma; diagonal).
fn saturation(
    m: &DVector<f64>,
    v: &DMatrix<f64>,
    u_max: &[f64],
) -> (DVector<f64>, DMatrix<f64>, DMatrix<f64>) {
    let n = m.len();
    let terms = [(1.0, 9.0 / 8.0), (3.0, 1.0 / 8.0)];
    let e_cos = |mean: f64, var: f64| (-var / 2.0).exp() * mean.cos();
    let mut mean = DVector::zeros(n);
    let mut c = DMatrix::zeros(n, n);
    for k in 0..n {
        for (f, w) in terms {
            mean[k] += u_max[k] * w * (-(f * f) * v[(k, k)] / 2.0).exp() * (f * m[k]).sin();
            c[(k, k)] += u_max[k] * w * f * e_cos(f * m[k], f * f * v[(k, k)]);
        }
    }
    let mut cov = DMatrix::zeros(n, n);
    for k in 0..n {
        for l in 0..n {
            let mut e2 = 0.0;
            for (fa, wa) in terms {
                for (fb, wb) in terms {
                    // E[sin X sin Y] = ½ (E cos(X − Y) − E cos(X + Y)).
                    let base = fa * fa * v[(k, k)] + fb * fb * v[(l, l)];
                    let cross = 2.0 * fa * fb * v[(k, l)];
                    let minus = e_cos(fa * m[k] - fb * m[l], base - cross);
                    let plus = e_cos(fa * m[k] + fb * m[l], base + cross);
                    e2 += wa * wb * 0.5 * (minus - plus);
                }
            }
            cov[(k, l)] = u_max[k] * u_max[l] * e2 - mean[k] * mean[l];
        }
    }
    (mean, cov, c)
}

impl RefProblem {
    /// The angle states of the step's features: those the policy and the
    /// GP input read.
    fn angles(&self) -> Vec<usize> {
        let mut a = Vec::new();
        for s in self
            .dynamics
            .gp_inputs
            .iter()
            .chain(&self.controller.inputs)
        {
            if let Source::Sin(i) | Source::Cos(i) = *s
                && !a.contains(&i)
            {
                a.push(i);
            }
        }
        a
    }

    /// Index in the joint of a source, with features at `t0` (2 per angle
    /// in `angles`' order) and actions at `u0`.
    fn index(s: Source, angles: &[usize], t0: usize, u0: usize) -> usize {
        let pos = |i: usize| angles.iter().position(|&a| a == i).unwrap();
        match s {
            Source::State(i) => i,
            Source::Sin(i) => t0 + 2 * pos(i),
            Source::Cos(i) => t0 + 2 * pos(i) + 1,
            Source::Action(j) => u0 + j,
        }
    }

    /// One step x_t ~ N(μ, Σ) → x_{t+1} (MATH.md §3 a–e).
    pub fn step(&self, mu: &DVector<f64>, sigma: &DMatrix<f64>) -> RefStep {
        let (d, nu) = (self.d, self.u);
        let angles = self.angles();
        let mut j = Joint {
            m: mu.iter().copied().collect(),
            s: sigma.clone(),
        };
        let xs: Vec<usize> = (0..d).collect();
        // a. Features of x.
        let (tm, ts, tc) = trig_moments(mu, sigma, &angles);
        let t0 = j.len();
        j.push(&tm, &ts, &tc);
        // b. Policy on its input, a selection of [x; t].
        let p: Vec<usize> = self
            .controller
            .inputs
            .iter()
            .map(|&s| Self::index(s, &angles, t0, usize::MAX))
            .collect();
        let (pm, ps) = (j.mean_at(&p), j.cov_at(&p, &p));
        let (um, us, uc) = match &self.controller.policy {
            RefPolicy::Rbf(gp) => gp.moments(&pm, &ps),
            RefPolicy::Linear { w, b } => (w * &pm + b, w * &ps * w.transpose(), w.transpose()),
        };
        let mut u_idx = j.push_block(&p, &um, &us, &uc);
        if let Some(umax) = &self.controller.u_max {
            let (sm, ss, sc) = saturation(&um, &us, umax);
            u_idx = j.push_block(&u_idx, &sm, &ss, &sc);
        }
        let (action_mean, action_cov) = (j.mean_at(&u_idx), j.cov_at(&u_idx, &u_idx));
        // c. The GP input z as a selection of [x; t; u] (Chained), or from
        //    features re-derived from a Gaussian (x, u) (Rederived).
        let u0 = u_idx[0];
        let z_src = &self.dynamics.gp_inputs;
        let gp_input;
        let g_idx = match self.features {
            Features::Chained => {
                let z: Vec<usize> = z_src
                    .iter()
                    .map(|&s| Self::index(s, &angles, t0, u0))
                    .collect();
                let (zm, zs) = (j.mean_at(&z), j.cov_at(&z, &z));
                let (gm, gs, gc) = self.dynamics.gp.moments(&zm, &zs);
                gp_input = (zm, zs);
                j.push_block(&z, &gm, &gs, &gc)
            }
            Features::Rederived => {
                // [x; u] as a Gaussian, its own features, then z.
                let xu: Vec<usize> = xs.iter().copied().chain(u_idx.iter().copied()).collect();
                let (xum, xus) = (j.mean_at(&xu), j.cov_at(&xu, &xu));
                let (rm, rs, rc) = trig_moments(&xum, &xus, &angles);
                // A separate little joint over [x; u; t'] to read z from.
                let mut r = Joint {
                    m: xum.iter().copied().collect(),
                    s: xus.clone(),
                };
                let rt0 = r.len();
                r.push(&rm, &rs, &rc);
                let z: Vec<usize> = z_src
                    .iter()
                    .map(|&s| Self::index(s, &angles, rt0, d))
                    .collect();
                let (zm, zs) = (r.mean_at(&z), r.cov_at(&z, &z));
                let (gm, gs, gc) = self.dynamics.gp.moments(&zm, &zs);
                gp_input = (zm.clone(), zs.clone());
                // cov([x; u], Δs) = cov([x; u], z) C_g; the rest of the
                // joint sees Δs through [x; u] as a Gaussian would.
                let rows: Vec<usize> = (0..xu.len()).collect();
                let cross_xu = r.cov_at(&rows, &z) * &gc;
                let b = xus.clone().try_inverse().expect("S_xu invertible") * cross_xu;
                j.push_block(&xu, &gm, &gs, &b)
            }
        };
        // d. Reconstruction Δŝ = M ξ + κ, ξ = [x; u; Δs].
        let dy = &self.dynamics;
        let xi: Vec<usize> = xs.iter().chain(&u_idx).chain(&g_idx).copied().collect();
        let f = dy.reconstructed.len();
        let r_idx = if f > 0 {
            let mxi = j.mean_at(&xi);
            let sxi = j.cov_at(&xi, &xi);
            let rm = &dy.m * &mxi;
            let mut rs = &dy.m * &sxi * dy.m.transpose();
            for (r, kv) in dy.kappa_var.iter().enumerate() {
                rs[(r, r)] += kv;
            }
            j.push_block(&xi, &rm, &rs, &dy.m.transpose())
        } else {
            Vec::new()
        };
        // e. x_{t+1} = x_t + Δ as a linear map of the joint.
        let mut a = DMatrix::zeros(d, j.len());
        for i in 0..d {
            a[(i, i)] = 1.0;
        }
        for (e, &i) in dy.modelled.iter().enumerate() {
            a[(i, g_idx[e])] += 1.0;
        }
        for (r, &i) in dy.reconstructed.iter().enumerate() {
            a[(i, r_idx[r])] += 1.0;
        }
        let jm = DVector::from_column_slice(&j.m);
        let mean = &a * jm;
        let cov = &a * &j.s * a.transpose();
        let cov = (&cov + cov.transpose()) * 0.5;
        debug_assert_eq!(action_mean.len(), nu);
        RefStep {
            mean,
            cov,
            action_mean,
            action_cov,
            gp_input,
        }
    }

    /// E[c(x)] at x ~ N(μ, Σ) (MATH.md §5).
    pub fn expected_cost(&self, mu: &DVector<f64>, sigma: &DMatrix<f64>) -> f64 {
        match &self.cost {
            CostSpec::Pendulum { angle, upright } => {
                0.5 * (1.0 - (-sigma[(*angle, *angle)] / 2.0).exp() * (mu[*angle] - upright).cos())
            }
            CostSpec::Quadratic { target, weights } => {
                let dl = mu - target;
                (weights * sigma).trace() + dl.dot(&(weights * &dl))
            }
            CostSpec::Saturating {
                target,
                width,
                angles,
                map,
                weights,
            } => {
                let d = self.d;
                let k = angles.len();
                let (tm, ts, tc) = trig_moments(mu, sigma, angles);
                let mut gm = DVector::zeros(d + 2 * k);
                gm.rows_mut(0, d).copy_from(mu);
                gm.rows_mut(d, 2 * k).copy_from(&tm);
                let mut gs = DMatrix::zeros(d + 2 * k, d + 2 * k);
                gs.view_mut((0, 0), (d, d)).copy_from(sigma);
                gs.view_mut((0, d), (d, 2 * k)).copy_from(&tc);
                gs.view_mut((d, 0), (2 * k, d)).copy_from(&tc.transpose());
                gs.view_mut((d, d), (2 * k, 2 * k)).copy_from(&ts);
                let l = match map {
                    Some(l) => l.clone(),
                    None => {
                        let keep: Vec<usize> = (0..d).filter(|i| !angles.contains(i)).collect();
                        let mut l = DMatrix::zeros(keep.len() + 2 * k, d + 2 * k);
                        for (r, &i) in keep.iter().enumerate() {
                            l[(r, i)] = 1.0;
                        }
                        for f in 0..2 * k {
                            l[(keep.len() + f, d + f)] = 1.0;
                        }
                        l
                    }
                };
                let mut g_star = DVector::zeros(d + 2 * k);
                g_star.rows_mut(0, d).copy_from(target);
                for (a, &j) in angles.iter().enumerate() {
                    g_star[d + 2 * a] = target[j].sin();
                    g_star[d + 2 * a + 1] = target[j].cos();
                }
                let y = l.nrows();
                let w =
                    weights.clone().unwrap_or_else(|| DMatrix::identity(y, y)) / (width * width);
                let dy = &l * (gm - g_star);
                let sy = &l * gs * l.transpose();
                let b = DMatrix::identity(y, y) + &sy * &w;
                let binv = b.clone().try_inverse().expect("I + S W invertible");
                1.0 - (-0.5 * dy.dot(&(&w * &binv * &dy))).exp() / b.determinant().sqrt()
            }
        }
    }

    /// x_0 … x_H and E[c(x_t)] for t = 0 … H.
    pub fn trajectory(
        &self,
        mu0: &DVector<f64>,
        sigma0: &DMatrix<f64>,
        horizon: usize,
    ) -> (Vec<RefStep>, Vec<f64>) {
        let mut steps = Vec::with_capacity(horizon);
        let mut costs = vec![self.expected_cost(mu0, sigma0)];
        let (mut mu, mut sigma) = (mu0.clone(), sigma0.clone());
        for _ in 0..horizon {
            let s = self.step(&mu, &sigma);
            mu = s.mean.clone();
            sigma = s.cov.clone();
            costs.push(self.expected_cost(&mu, &sigma));
            steps.push(s);
        }
        (steps, costs)
    }
}
