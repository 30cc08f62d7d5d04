//! Exact moment matching of a multi-output SE-ARD GP at a Gaussian input,
//! with all input Jacobians (MATH.md §2; PILCO `gp/gp0.m`, `gp/gp0d.m`, and
//! for the deterministic variant `gp/gp2.m`, `gp/gp2d.m`).
//!
//! Input z ~ N(m, s) (m: A, s: A × A); output f (E): mean M (E),
//! covariance S (E × E), C = s⁻¹ cov(z, f) (A × E), Jacobians in the layout of
//! [`super`] (column-major flattening, entries of s independent; every
//! s-Jacobian returned here is symmetric in the two s indices).
//!
//! With ν_i = z_i − m for the n support points, Ψ_a = (s + Λ_a)⁻¹, t_ai = Ψ_a ν_i:
//!
//! - q_ai = α_a² |sΛ_a⁻¹ + I|^(−½) exp(−½ ν_iᵀ t_ai), M_a = Σ_i β_ai q_ai,
//!   C_a = Σ_i β_ai q_ai t_ai.
//! - For each pair (a, b): R = s D + I with D = Λ_a⁻¹ + Λ_b⁻¹, T = R⁻¹ s,
//!   a_i = Λ_a⁻¹ ν_i, b_j = Λ_b⁻¹ ν_j and
//!   log Q_ij = log k_a(z_i, m) + log k_b(z_j, m) − ½ log|R| +
//!   ½ a_iᵀ T a_i + ½ b_jᵀ T b_j + a_iᵀ T b_j:
//!   two rank-one terms u_i, v_j and one product (A_a T) B_bᵀ, then n²
//!   exponentials.
//! - With the weights W = w_a w_bᵀ − δ_ab α_a⁴ K_a⁻¹, w_a = α_a² β_a (the
//!   second term only when the model variance is included) and
//!   P = W ∘ exp(g + u1ᵀ + 1vᵀ): S_ab = ΣP + δ_ab α_a² − M_a M_b.
//!
//! Derivatives (derived for this implementation, equal to PILCO `gp0d.m`):
//! ∂log Q_ij/∂m = R⁻ᵀ (a_i + b_j) and
//! ∂log Q_ij/∂s = ½ (z_ij z_ijᵀ − D R⁻¹) with z_ij = R⁻ᵀ (a_i + b_j), so with
//! r = P 1, c = Pᵀ 1, X = A_aᵀ P B_b:
//!
//! - ∂ΣP/∂m = R⁻ᵀ (A_aᵀ r + B_bᵀ c),
//! - ∂ΣP/∂s = ½ R⁻ᵀ (A_aᵀ diag(r) A_a + B_bᵀ diag(c) B_b + X + Xᵀ) R⁻¹
//!   − ½ ΣP · D R⁻¹.
//!
//! # How it is computed
//!
//! P is never stored whole: the fused pair kernel ([`kernel`]) forms each
//! chunk of a column — exponent, vectorised exponential, weight — and
//! accumulates ΣP and, for the Jacobians, r and c while the chunk is in
//! registers, and Y = Pᵀ A_a (so X = Yᵀ B_b) from a few columns of P at a
//! time. Pairs are visited once (b ≤ a); for a = b, P is
//! symmetric and only its lower triangle is visited (MATH.md §2: "symmetric
//! pairs computed once"), the full sums following from the triangle's
//! (see [`pair_jacobian`]). Every other contraction is a matrix product
//! (A × n by n × A, [`fast`]: FMA chains over n, symmetric products
//! computed once per entry pair); A × A inverses go through
//! [`small::spd_inverse`]. Cost per call: n²·(E(E−1)/2 + E/2)
//! exponentials and as many A-term dot products, plus O(E² n A²); all
//! buffers are a per-thread workspace reused across calls (no allocation
//! per step beyond the returned moments).
//!
//! The adjoint gradient of J needs only vector–Jacobian products:
//! [`GpMoments::moments_with_gp_pullback`] keeps each pair's ∂ΣP/∂(m, s)
//! and each output's mean-part derivatives and [`GpPullback::apply`]
//! contracts the outputs' adjoints with them, never forming the E² × A²
//! and A·E × A² Jacobian matrices nor the n × A × A(A+1)/2 cubic sums of
//! ∂C/∂s (contracted with C̄ first: n·A(A+1)/2 per output).
//!
//! With `threads` > 1 ([`GpMoments::with_threads`]) and enough work
//! (E(E+1)/2 · n² ≥ [`PARALLEL_MIN_WORK`]), the pairs are split over
//! scoped threads in contiguous, cost-balanced ranges; each pair is
//! computed the same way whichever thread runs it, so results do not
//! depend on the thread count.
//!
//! The output excludes observation noise (latent prediction).
//!
//! Round-off: q_ai and Q_ij are formed as α² exp(…) and α_a²α_b² exp(…)
//! (the signal variances outside the exponentials, folded into the
//! weights), so each exponent is O(1) and so is its rounding error; with
//! log α² inside, a GP of signal std ~50 carried ~10 ulp of error in every
//! Q_ij, which the large entries of a FITC `inv_k` amplified into 1e-4
//! relative noise of S_aa (see `gp::sparse::FITC_RIDGE` for the rest of
//! that story). Same arithmetic cost.
//!
//! Tests (`gp/tests.rs`): every Jacobian against central finite
//! differences, the moments against a naive double loop and against the
//! previous implementation (`gp/reference.rs`, the materialised-P code, kept
//! test-only), Monte Carlo (10⁵ samples, 5 standard errors), the s → 0
//! limit against deterministic prediction, S symmetric PSD, each kernel
//! build against a plain scalar reference, and thread-count independence.

use std::borrow::Borrow;

use nalgebra::{DMatrix, DVector};

use super::{GaussianBlock, InputJacobians, Moments, check_input};
use crate::core::CoreError;
use crate::core::gp::{PredictiveGp, PredictiveOutput};

mod exact;
mod fast;
pub(crate) mod kernel;
#[cfg(test)]
mod reference;
mod simd;
mod small;
#[cfg(test)]
pub(crate) mod tests;

pub use kernel::exp_in_place;
use kernel::{Isa, PairInputs, PairSums, padded_len};

/// Least E(E+1)/2 · n² (entries of the pair matrices) for which the pairs
/// are split over threads: below it (≈ 0.1 ms of work) spawning costs more
/// than it saves.
pub const PARALLEL_MIN_WORK: usize = 200_000;

/// Whether S includes the expected model variance E_z[var f_a].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputVariance {
    /// S_aa gets −tr(K_a⁻¹ Q) + α_a² (PILCO `gp0`): a GP dynamics model.
    WithModelVariance,
    /// Only the posterior mean is propagated (PILCO `gp2`, the "deterministic
    /// GP"): S_ab = β_aᵀ Q β_b − M_a M_b. Used by the RBF policy.
    MeanOnly,
}

/// Moment matching of a [`PredictiveGp`] as a [`GaussianBlock`].
///
/// `G` is anything that borrows a GP (`&PredictiveGp`, `PredictiveGp`,
/// `Arc<PredictiveGp>`). Full GPs and FITC models (inducing points as
/// support, FITC matrix as `inv_k`) are served unchanged.
#[derive(Debug, Clone)]
pub struct GpMoments<G: Borrow<PredictiveGp> = PredictiveGp> {
    gp: G,
    variance: OutputVariance,
    threads: usize,
}

impl<G: Borrow<PredictiveGp>> GpMoments<G> {
    /// Wraps a GP after checking that its parts agree in size and are finite.
    /// Runs on the calling thread only (see [`Self::with_threads`]).
    pub fn new(gp: G, variance: OutputVariance) -> Result<Self, CoreError> {
        validate_gp(gp.borrow())?;
        Ok(Self {
            gp,
            variance,
            threads: 1,
        })
    }

    /// Lets each call split its output pairs over up to `threads` threads
    /// (the caller included) when the work is large enough; 0 counts as 1.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.set_threads(threads);
        self
    }

    /// As [`Self::with_threads`], in place.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// The thread bound of each call.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The wrapped GP.
    pub fn gp(&self) -> &PredictiveGp {
        self.gp.borrow()
    }

    /// Which variance terms S carries.
    pub fn variance(&self) -> OutputVariance {
        self.variance
    }
    /// The moments and their pullback (reverse mode, MATH.md §6) without
    /// the Jacobian matrices: [`GpPullback::apply`] contracts the outputs'
    /// adjoints with each pair's and output's derivatives directly, so the
    /// E² × A² and A·E × A² matrices of [`InputJacobians`] (and the
    /// n × A × A(A+1)/2 sums behind ∂C/∂s) are never formed.
    pub fn moments_with_gp_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, GpPullback), CoreError> {
        let opts = Options::pullback(self.variance, self.threads);
        with_workspace(self.gp(), |ws| {
            let (mo, _) = run(self.gp(), &opts, m, s, ws)?;
            let pb = GpPullback::from_workspace(ws, &mo, opts.isa)?;
            Ok((mo, pb))
        })
    }
}

/// The vector–Jacobian product of one moment-matching call (reverse mode,
/// MATH.md §6), from what the call computed: per output M_a, C_a, Ψ_a,
/// ∂M_a/∂s, the rows t_i = Ψ_a ν_i and β_a ∘ q_a; per pair (b ≤ a) ∂ΣP/∂m
/// and ∂ΣP/∂s.
///
/// With the adjoints M̄ (E), S̄ (E × E), C̄ (A × E) and
/// μ̂ = M̄ − (S̄ + S̄ᵀ) M (the −M_a M_b of S_ab folded into the mean's
/// adjoint), λ_ab = S̄_ab + S̄_ba (a ≠ b), λ_aa = S̄_aa:
///
/// - m̄ = Σ_a μ̂_a C_a + 2 Σ_a (∂M_a/∂s) c̄_a + Σ_{b≤a} λ_ab ∂ΣP_ab/∂m,
/// - s̄ = Σ_a μ̂_a ∂M_a/∂s + Σ_{b≤a} λ_ab ∂ΣP_ab/∂s + Σ_a [½ Σ_i β_ai q_ai
///   (t_i·c̄_a) t_i t_iᵀ − ½ (C_a·c̄_a) Ψ_a − ½ (Ψ_a c̄_a C_aᵀ + C_a c̄_aᵀ Ψ_a)],
///
/// the last term ∂C_a/∂s (the mean part's formula in `mean_part`)
/// contracted with c̄_a before its cubic sum is formed: n·A(A+1)/2 per
/// output instead of n·A·A(A+1)/2. Equal to [`InputJacobians::pullback`]
/// of the same call to rounding (tested).
#[derive(Debug, Clone)]
pub struct GpPullback {
    a: usize,
    e: usize,
    n: usize,
    isa: Isa,
    /// M (E).
    mean: Vec<f64>,
    /// C (A × E).
    io: Vec<f64>,
    /// Ψ_a, ∂M_a/∂s (A × A each, E of them).
    psi: Vec<f64>,
    dmean_ds: Vec<f64>,
    /// t (n × A each), β ∘ q (n each).
    t: Vec<f64>,
    bq: Vec<f64>,
    /// ∂ΣP/∂m (A each) and ∂ΣP/∂s (A × A each) of the pairs, in the order
    /// of [`pair_list`].
    pair_dm: Vec<f64>,
    pair_ds: Vec<f64>,
}

impl GpPullback {
    fn from_workspace(ws: &Workspace, mo: &Moments, isa: Isa) -> Result<Self, CoreError> {
        let (n, a, e) = (ws.n, ws.a, ws.e);
        let mut pb = GpPullback {
            a,
            e,
            n,
            isa,
            mean: mo.mean.as_slice().to_vec(),
            io: mo.io.as_slice().to_vec(),
            psi: Vec::with_capacity(e * a * a),
            dmean_ds: Vec::with_capacity(e * a * a),
            t: Vec::with_capacity(e * n * a),
            bq: Vec::with_capacity(e * n),
            pair_dm: Vec::with_capacity(ws.results.len() * a),
            pair_ds: Vec::with_capacity(ws.results.len() * a * a),
        };
        for p in &ws.parts {
            pb.psi.extend_from_slice(p.psi.as_slice());
            pb.dmean_ds.extend_from_slice(p.dmean_ds.as_slice());
            pb.t.extend_from_slice(p.t.as_slice());
            pb.bq.extend_from_slice(p.bq.as_slice());
        }
        for r in &ws.results {
            pb.pair_dm.extend_from_slice(r.dm.as_slice());
            pb.pair_ds.extend_from_slice(r.ds.as_slice());
        }
        let all = [&pb.dmean_ds, &pb.t, &pb.bq, &pb.pair_dm, &pb.pair_ds];
        if all.iter().any(|v| v.iter().any(|x| !x.is_finite())) {
            return Err(CoreError::NonFinite {
                what: "moment-matching Jacobians",
            });
        }
        Ok(pb)
    }

    /// A.
    pub fn input_dim(&self) -> usize {
        self.a
    }

    /// E.
    pub fn output_dim(&self) -> usize {
        self.e
    }

    /// (m̄ (A), s̄ (A × A, symmetric)) from M̄ (E), S̄ (E × E) and C̄
    /// (A × E); a missing adjoint counts as zero.
    pub fn apply(
        &self,
        mbar: Option<&DVector<f64>>,
        sbar: Option<&DMatrix<f64>>,
        cbar: Option<&DMatrix<f64>>,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let (a, e, n, isa) = (self.a, self.e, self.n, self.isa);
        let a2 = a * a;
        let mut gm = DVector::zeros(a);
        let mut gs = DMatrix::zeros(a, a);
        // μ̂ = M̄ − (S̄ + S̄ᵀ) M.
        let mut mu = vec![0.0; e];
        if let Some(mb) = mbar {
            mu.copy_from_slice(mb.as_slice());
        }
        if let Some(sb) = sbar {
            for (k, v) in mu.iter_mut().enumerate() {
                for l in 0..e {
                    *v -= (sb[(k, l)] + sb[(l, k)]) * self.mean[l];
                }
            }
        }
        {
            let (gms, gss) = (gm.as_mut_slice(), gs.as_mut_slice());
            for (k, &w) in mu.iter().enumerate() {
                if w == 0.0 {
                    continue;
                }
                axpy(gms, w, &self.io[a * k..a * (k + 1)]);
                axpy(gss, w, &self.dmean_ds[a2 * k..a2 * (k + 1)]);
            }
        }
        if let Some(sb) = sbar {
            let (gms, gss) = (gm.as_mut_slice(), gs.as_mut_slice());
            for (k, (ia, ib)) in pair_list(e).enumerate() {
                let lam = if ia == ib {
                    sb[(ia, ia)]
                } else {
                    sb[(ia, ib)] + sb[(ib, ia)]
                };
                if lam == 0.0 {
                    continue;
                }
                axpy(gms, lam, &self.pair_dm[a * k..a * (k + 1)]);
                axpy(gss, lam, &self.pair_ds[a2 * k..a2 * (k + 1)]);
            }
        }
        if let Some(cb) = cbar {
            let mut tc = vec![0.0; n];
            let mut psic = vec![0.0; a];
            let mut cubic = vec![0.0; a2];
            for k in 0..e {
                let c = &cb.as_slice()[a * k..a * (k + 1)];
                if c.iter().all(|&v| v == 0.0) {
                    continue;
                }
                let (psi, dmds) = (
                    &self.psi[a2 * k..a2 * (k + 1)],
                    &self.dmean_ds[a2 * k..a2 * (k + 1)],
                );
                let io = &self.io[a * k..a * (k + 1)];
                let t = &self.t[n * a * k..n * a * (k + 1)];
                let bq = &self.bq[n * k..n * (k + 1)];
                // m̄ += 2 (∂M_a/∂s) c̄_a (symmetric); Ψ_a c̄_a.
                for l in 0..a {
                    let (mut g, mut pc) = (0.0, 0.0);
                    for d in 0..a {
                        g += dmds[d + a * l] * c[d];
                        pc += psi[d + a * l] * c[d];
                    }
                    gm[l] += 2.0 * g;
                    psic[l] = pc;
                }
                // tc_i = β_i q_i (t_i · c̄_a).
                tc.fill(0.0);
                for (td, &cd) in t.chunks_exact(n).zip(c) {
                    for (x, &v) in tc.iter_mut().zip(td) {
                        *x += v * cd;
                    }
                }
                for (x, &w) in tc.iter_mut().zip(bq) {
                    *x *= w;
                }
                fast::atwa(isa, n, &tc, fast::Cols::new(t, n, a), 0.5, &mut cubic);
                let cc: f64 = io.iter().zip(c).map(|(x, y)| x * y).sum();
                for l in 0..a {
                    for kk in 0..a {
                        gs[(kk, l)] += cubic[kk + a * l]
                            - 0.5 * cc * psi[kk + a * l]
                            - 0.5 * (psic[kk] * io[l] + io[kk] * psic[l]);
                    }
                }
            }
        }
        (gm, gs)
    }
}

/// y += α x.
fn axpy(y: &mut [f64], alpha: f64, x: &[f64]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

impl<G: Borrow<PredictiveGp>> GaussianBlock for GpMoments<G> {
    fn input_dim(&self) -> usize {
        self.gp().input_dim()
    }

    fn output_dim(&self) -> usize {
        self.gp().output_dim()
    }

    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        let opts = Options::new(self.variance, false, self.threads);
        with_workspace(self.gp(), |ws| {
            let (mo, _) = run(self.gp(), &opts, m, s, ws)?;
            Ok(mo)
        })
    }

    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let opts = Options::new(self.variance, true, self.threads);
        with_workspace(self.gp(), |ws| match run(self.gp(), &opts, m, s, ws)? {
            (mo, Some(j)) => Ok((mo, j)),
            (_, None) => Err(CoreError::InvalidSpec(
                "moment matching returned no Jacobians".into(),
            )),
        })
    }
}

/// Checks the sizes and finiteness of a predictive GP.
pub(crate) fn validate_gp(gp: &PredictiveGp) -> Result<(), CoreError> {
    let n = gp.n_support();
    let a = gp.input_dim();
    if gp.outputs.is_empty() {
        return Err(CoreError::InvalidSpec("GP has no outputs".into()));
    }
    if n == 0 || a == 0 {
        return Err(CoreError::NotEnoughData {
            reason: "GP has no support points or no input dimensions".into(),
        });
    }
    if gp.support.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite {
            what: "GP support points",
        });
    }
    for o in &gp.outputs {
        if o.hyper.input_dim() != a {
            return Err(CoreError::DimensionMismatch {
                what: "GP length-scales",
                expected: a,
                got: o.hyper.input_dim(),
            });
        }
        if o.beta.len() != n {
            return Err(CoreError::DimensionMismatch {
                what: "GP weights β",
                expected: n,
                got: o.beta.len(),
            });
        }
        if o.inv_k.nrows() != n || o.inv_k.ncols() != n {
            return Err(CoreError::DimensionMismatch {
                what: "GP inverse kernel matrix",
                expected: n,
                got: o.inv_k.nrows(),
            });
        }
        let h = &o.hyper;
        if h.log_lengthscales.iter().any(|v| !v.is_finite())
            || !h.log_signal_std.is_finite()
            || o.beta.iter().any(|v| !v.is_finite())
            || o.inv_k.iter().any(|v| !v.is_finite())
        {
            return Err(CoreError::NonFinite {
                what: "GP hyperparameters or weights",
            });
        }
    }
    Ok(())
}

/// Per-output quantities of the mean part, kept for derivative code.
#[derive(Debug, Clone)]
pub(crate) struct MeanPart {
    /// diag Λ⁻¹ = ℓ⁻² (A).
    pub inv_lam: DVector<f64>,
    /// Ψ = (s + Λ)⁻¹ (A × A).
    pub psi: DMatrix<f64>,
    /// Rows t_i = Ψ ν_i (n × A).
    pub t: DMatrix<f64>,
    /// q_i (n).
    pub q: DVector<f64>,
    /// β_i q_i (n).
    pub bq: DVector<f64>,
    /// Λ⁻¹ ν_i as rows (n × A).
    pub a: DMatrix<f64>,
    /// log k(z_i, m) = log α² − ½ ν_iᵀ Λ⁻¹ ν_i (n).
    pub log_k: DVector<f64>,
    /// log k(z_i, m) − log α² = −½ ν_iᵀ Λ⁻¹ ν_i (n), computed directly (not
    /// by subtracting log α²): see the module doc on round-off.
    pub log_k_rel: DVector<f64>,
    /// M_a.
    pub mean: f64,
    /// C_a (A).
    pub io: DVector<f64>,
    /// ∂M_a/∂s (A × A, symmetric).
    pub dmean_ds: DMatrix<f64>,
    /// ∂C_a/∂s (A × A², row d, column k + A·l, symmetric in (k, l)).
    pub dio_ds: DMatrix<f64>,
}

impl MeanPart {
    fn zeros(n: usize, a: usize) -> Self {
        Self {
            inv_lam: DVector::zeros(a),
            psi: DMatrix::zeros(a, a),
            t: DMatrix::zeros(n, a),
            q: DVector::zeros(n),
            bq: DVector::zeros(n),
            a: DMatrix::zeros(n, a),
            log_k: DVector::zeros(n),
            log_k_rel: DVector::zeros(n),
            mean: 0.0,
            io: DVector::zeros(a),
            dmean_ds: DMatrix::zeros(a, a),
            dio_ds: DMatrix::zeros(a, a * a),
        }
    }
}

/// The result of [`moment_match`].
pub(crate) struct MatchResult {
    pub moments: Moments,
    pub jacobians: Option<InputJacobians>,
    pub mean_parts: Vec<MeanPart>,
    /// ν_i = z_i − m as rows (n × A).
    pub nu: DMatrix<f64>,
}

/// Exact moments of the GP outputs at z ~ N(m, s) and, if `jacobians`, all
/// input Jacobians, with the per-output mean parts (for the RBF policy's
/// parameter Jacobians). One thread.
pub(crate) fn moment_match(
    gp: &PredictiveGp,
    variance: OutputVariance,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    jacobians: bool,
) -> Result<MatchResult, CoreError> {
    let opts = Options::new(variance, jacobians, 1);
    with_workspace(gp, |ws| {
        let (moments, jac) = run(gp, &opts, m, s, ws)?;
        Ok(MatchResult {
            moments,
            jacobians: jac,
            mean_parts: ws.parts.clone(),
            nu: ws.nu.clone(),
        })
    })
}

/// What one call computes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Options {
    variance: OutputVariance,
    /// The pairs' and mean parts' (m, s) derivatives.
    jacobians: bool,
    /// Also ∂C/∂s and the assembled [`InputJacobians`] (not needed by
    /// [`GpPullback`]).
    full: bool,
    threads: usize,
    isa: Isa,
}

impl Options {
    fn new(variance: OutputVariance, jacobians: bool, threads: usize) -> Self {
        Self {
            variance,
            jacobians,
            full: jacobians,
            threads: threads.max(1),
            isa: Isa::detect(),
        }
    }

    /// What [`GpMoments::moments_with_pullback_gp`] needs.
    fn pullback(variance: OutputVariance, threads: usize) -> Self {
        Self {
            full: false,
            ..Self::new(variance, true, threads)
        }
    }
}

/// The padded per-output rows the pair kernel reads (see [`kernel`]).
#[derive(Debug, Clone)]
struct OutputPad {
    /// A_a (stride × A; rows ≥ n zero).
    a: Vec<f64>,
    /// w_a ∘ A_a (same layout).
    wa: Vec<f64>,
    /// w_a = α_a² β_a (stride; rows ≥ n zero).
    w: Vec<f64>,
    /// A_a G, rows Gᵀ a_i (stride × A; rows ≥ n zero): see
    /// [`pair_exponents`].
    at: Vec<f64>,
}

/// Scratch of the mean parts.
#[derive(Debug, Clone)]
struct MeanScratch {
    /// √diag Λ⁻¹ (A).
    sq: Vec<f64>,
    /// Cholesky scratch (A × A).
    l: DMatrix<f64>,
    /// Exponents, then exp (n).
    arg: Vec<f64>,
    /// rows (β_i q_i) t_i (n × A).
    wt: DMatrix<f64>,
    /// t_ik t_il for k ≤ l (n × A(A+1)/2).
    tt: DMatrix<f64>,
    /// Σ_i β_i q_i t_id t_ik t_il (A × A(A+1)/2).
    cubic: DMatrix<f64>,
}

/// Scratch of one thread's pairs.
#[derive(Debug, Clone)]
struct PairScratch {
    /// √diag D (A), diag D (A).
    sqd: Vec<f64>,
    dvec: Vec<f64>,
    /// K's Cholesky factor C (A × A, [`pair_exponents`]), T (A × A).
    rt: DMatrix<f64>,
    t: DMatrix<f64>,
    /// R⁻¹ (A_p × A, A_p = A rounded up to [`kernel::LANES`], rows ≥ A
    /// zero) and [`r_inv_into`]'s W = G C⁻ᵀ (A_p × A), |w_i|² (A_p), Wᵀ
    /// (A_p × A, rows ≥ A zero), ones (A_p).
    r_inv: DMatrix<f64>,
    w: Vec<f64>,
    wq: Vec<f64>,
    wt: Vec<f64>,
    ones: Vec<f64>,
    /// X, Y of [`pair_exponents`] (stride × A each, padded) and the
    /// squared norms of their rows (stride each).
    at: Vec<f64>,
    bt: Vec<f64>,
    qa: Vec<f64>,
    qb: Vec<f64>,
    /// u (stride, padded with −∞), v (n).
    u: Vec<f64>,
    v: Vec<f64>,
    /// b_j (A).
    bj: Vec<f64>,
    /// The kernel's Jacobian sums: r (stride), c (stride), Y (stride × A;
    /// rows ≥ n of c and Y stay zero), P_jj (n),
    /// [`kernel::Y_BLOCK`] columns (stride each).
    r: Vec<f64>,
    c: Vec<f64>,
    y: DMatrix<f64>,
    diag: Vec<f64>,
    pcol: Vec<f64>,
    /// A × A products; H again padded (A_p × A, rows ≥ A zero); g_m (A_p,
    /// entries ≥ A zero).
    h: DMatrix<f64>,
    x: DMatrix<f64>,
    hp: DMatrix<f64>,
    gm: DVector<f64>,
}

/// One pair's contribution: ΣP and, with Jacobians, ∂ΣP/∂m (A) and ∂ΣP/∂s
/// (A × A, symmetric).
#[derive(Debug, Clone)]
struct PairResult {
    sum: f64,
    dm: DVector<f64>,
    ds: DMatrix<f64>,
}

/// Every buffer of a call for one shape (n, A, E).
struct Workspace {
    n: usize,
    a: usize,
    e: usize,
    stride: usize,
    nu: DMatrix<f64>,
    /// s = G Gᵀ ([`small::psd_factor`]) and its scratch.
    g: DMatrix<f64>,
    g_work: DMatrix<f64>,
    g_done: Vec<bool>,
    /// G again, padded (A_p × A, rows ≥ A zero; [`r_inv_into`]).
    g_pad: Vec<f64>,
    parts: Vec<MeanPart>,
    pads: Vec<OutputPad>,
    mean: MeanScratch,
    /// One per thread that computes pairs.
    pairs: Vec<PairScratch>,
    /// One per pair (b ≤ a), in the order of [`pair_list`].
    results: Vec<PairResult>,
}

impl PairScratch {
    fn new(n: usize, a: usize, stride: usize) -> Self {
        let ap = a.next_multiple_of(kernel::LANES);
        let mut u = vec![0.0; stride];
        u[n..].fill(f64::NEG_INFINITY);
        Self {
            sqd: vec![0.0; a],
            dvec: vec![0.0; a],
            rt: DMatrix::zeros(a, a),
            t: DMatrix::zeros(a, a),
            r_inv: DMatrix::zeros(ap, a),
            w: vec![0.0; ap * a],
            wq: vec![0.0; ap],
            wt: vec![0.0; ap * a],
            ones: vec![1.0; ap],
            at: vec![0.0; stride * a],
            bt: vec![0.0; stride * a],
            qa: vec![0.0; stride],
            qb: vec![0.0; stride],
            u,
            v: vec![0.0; n],
            bj: vec![0.0; a],
            r: vec![0.0; stride],
            c: vec![0.0; stride],
            y: DMatrix::zeros(stride, a),
            diag: vec![0.0; n],
            pcol: vec![0.0; stride * kernel::Y_BLOCK],
            h: DMatrix::zeros(a, a),
            x: DMatrix::zeros(a, a),
            hp: DMatrix::zeros(ap, a),
            gm: DVector::zeros(ap),
        }
    }
}

impl Workspace {
    fn new(n: usize, a: usize, e: usize) -> Self {
        let stride = padded_len(n);
        let tri = a * (a + 1) / 2;
        Self {
            n,
            a,
            e,
            stride,
            nu: DMatrix::zeros(n, a),
            g: DMatrix::zeros(a, a),
            g_work: DMatrix::zeros(a, a),
            g_done: vec![false; a],
            g_pad: vec![0.0; a.next_multiple_of(kernel::LANES) * a],
            parts: (0..e).map(|_| MeanPart::zeros(n, a)).collect(),
            pads: (0..e)
                .map(|_| OutputPad {
                    a: vec![0.0; stride * a],
                    wa: vec![0.0; stride * a],
                    w: vec![0.0; stride],
                    at: vec![0.0; stride * a],
                })
                .collect(),
            mean: MeanScratch {
                sq: vec![0.0; a],
                l: DMatrix::zeros(a, a),
                arg: vec![0.0; n],
                wt: DMatrix::zeros(n, a),
                tt: DMatrix::zeros(n, tri),
                cubic: DMatrix::zeros(a, tri),
            },
            pairs: vec![PairScratch::new(n, a, stride)],
            results: (0..e * (e + 1) / 2)
                .map(|_| PairResult {
                    sum: 0.0,
                    dm: DVector::zeros(a),
                    ds: DMatrix::zeros(a, a),
                })
                .collect(),
        }
    }

    fn fits(&self, n: usize, a: usize, e: usize) -> bool {
        (self.n, self.a, self.e) == (n, a, e)
    }
}

/// Workspaces kept per thread, one per recently used shape (a policy and
/// a dynamics model alternate every step).
const CACHED_SHAPES: usize = 4;

thread_local! {
    static WORKSPACES: std::cell::RefCell<Vec<Workspace>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` with this thread's workspace for the GP's shape (taken out of
/// the cache for the call, so a nested call gets its own).
fn with_workspace<T>(
    gp: &PredictiveGp,
    f: impl FnOnce(&mut Workspace) -> Result<T, CoreError>,
) -> Result<T, CoreError> {
    let (n, a, e) = (gp.n_support(), gp.input_dim(), gp.output_dim());
    let cached = WORKSPACES.with(|c| {
        let mut c = c.try_borrow_mut().ok()?;
        let k = c.iter().position(|w| w.fits(n, a, e))?;
        Some(c.remove(k))
    });
    let mut ws = cached.unwrap_or_else(|| Workspace::new(n, a, e));
    let out = f(&mut ws);
    WORKSPACES.with(|c| {
        if let Ok(mut c) = c.try_borrow_mut() {
            if c.len() >= CACHED_SHAPES {
                c.remove(0);
            }
            c.push(ws);
        }
    });
    out
}

/// The output pairs (a, b), b ≤ a, in row order.
fn pair_list(e: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..e).flat_map(|a| (0..=a).map(move |b| (a, b)))
}

/// The whole call: mean parts, pairs (possibly on several threads), then
/// the assembly of S and the Jacobians.
fn run(
    gp: &PredictiveGp,
    opts: &Options,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    ws: &mut Workspace,
) -> Result<(Moments, Option<InputJacobians>), CoreError> {
    let (a_dim, e) = (ws.a, ws.e);
    check_input(a_dim, m, s)?;

    // ν_i = z_i − m.
    for d in 0..a_dim {
        let md = m[d];
        for (v, &z) in ws
            .nu
            .column_mut(d)
            .iter_mut()
            .zip(gp.support.column(d).iter())
        {
            *v = z - md;
        }
    }
    small::psd_factor(s, &mut ws.g_work, &mut ws.g_done, &mut ws.g);
    if opts.jacobians && a_dim > 0 {
        let ap = a_dim.next_multiple_of(kernel::LANES);
        for (pad, col) in ws
            .g_pad
            .chunks_exact_mut(ap)
            .zip(ws.g.as_slice().chunks_exact(a_dim))
        {
            pad[..a_dim].copy_from_slice(col);
        }
    }
    for (k, out) in gp.outputs.iter().enumerate() {
        mean_part(
            out,
            &ws.nu,
            s,
            &ws.g,
            opts,
            &mut ws.parts[k],
            &mut ws.pads[k],
            &mut ws.mean,
            ws.stride,
        )?;
    }

    all_pairs(gp, opts, s, ws)?;

    let mut mean = DVector::zeros(e);
    let mut io = DMatrix::zeros(a_dim, e);
    for (i, p) in ws.parts.iter().enumerate() {
        mean[i] = p.mean;
        io.set_column(i, &p.io);
    }
    let mut cov = DMatrix::zeros(e, e);
    let mut jac = opts.full.then(|| {
        let mut j = InputJacobians::zeros(a_dim, e);
        fill_mean_jacobians(&ws.parts, &mut j);
        j
    });
    for ((ia, ib), res) in pair_list(e).zip(&ws.results) {
        let (pa, pb) = (&ws.parts[ia], &ws.parts[ib]);
        let with_var = ia == ib && opts.variance == OutputVariance::WithModelVariance;
        let mut sab = res.sum - pa.mean * pb.mean;
        if with_var {
            sab += gp.outputs[ia].hyper.signal_var();
        }
        cov[(ia, ib)] = sab;
        cov[(ib, ia)] = sab;
        if let Some(j) = jac.as_mut() {
            // Rows (a, b) and (b, a) of the E² × A and E² × A² matrices.
            let (r1, r2, e2) = (ia + e * ib, ib + e * ia, e * e);
            let dm = j.dcov_dm.as_mut_slice();
            let (rdm, pbio, paio) = (res.dm.as_slice(), pb.io.as_slice(), pa.io.as_slice());
            for k in 0..a_dim {
                let val = rdm[k] - pa.mean * pbio[k] - pb.mean * paio[k];
                dm[r1 + e2 * k] = val;
                dm[r2 + e2 * k] = val;
            }
            let ds = j.dcov_ds.as_mut_slice();
            let (rds, pbd, pad) = (
                res.ds.as_slice(),
                pb.dmean_ds.as_slice(),
                pa.dmean_ds.as_slice(),
            );
            // Column k + A·l holds entry (k, l) of the A × A matrices.
            for col in 0..a_dim * a_dim {
                let val = rds[col] - pa.mean * pbd[col] - pb.mean * pad[col];
                ds[r1 + e2 * col] = val;
                ds[r2 + e2 * col] = val;
            }
        }
    }
    let moments = Moments { mean, cov, io };
    if moments
        .mean
        .iter()
        .chain(moments.cov.iter())
        .chain(moments.io.iter())
        .any(|v| !v.is_finite())
    {
        return Err(CoreError::NonFinite {
            what: "moment-matching output",
        });
    }
    if let Some(j) = &jac {
        let all = [
            &j.dmean_dm,
            &j.dmean_ds,
            &j.dcov_dm,
            &j.dcov_ds,
            &j.dio_dm,
            &j.dio_ds,
        ];
        if all.iter().any(|mat| mat.iter().any(|v| !v.is_finite())) {
            return Err(CoreError::NonFinite {
                what: "moment-matching Jacobians",
            });
        }
    }
    Ok((moments, jac))
}

/// Computes every pair's [`PairResult`] into `ws.results`, on up to
/// `opts.threads` threads when the work is large enough.
fn all_pairs(
    gp: &PredictiveGp,
    opts: &Options,
    s: &DMatrix<f64>,
    ws: &mut Workspace,
) -> Result<(), CoreError> {
    let (n, a, e, stride) = (ws.n, ws.a, ws.e, ws.stride);
    let pairs: Vec<(usize, usize)> = pair_list(e).collect();
    let work = pairs.len() * n * n;
    let threads = if work >= PARALLEL_MIN_WORK {
        opts.threads.min(pairs.len())
    } else {
        1
    };
    while ws.pairs.len() < threads {
        ws.pairs.push(PairScratch::new(n, a, stride));
    }
    let ctx = PairContext {
        gp,
        opts,
        s,
        g: &ws.g,
        g_pad: &ws.g_pad,
        parts: &ws.parts,
        pads: &ws.pads,
        stride,
    };
    if threads == 1 {
        return ctx.pairs(&pairs, &mut ws.results, &mut ws.pairs[0]);
    }
    // Contiguous ranges of about equal cost (a diagonal pair visits half
    // its matrix); the split depends only on E and the thread count.
    let cost = |&(ia, ib): &(usize, usize)| if ia == ib { 1 } else { 2 };
    let total: usize = pairs.iter().map(cost).sum();
    let mut bounds = vec![0];
    let mut acc = 0;
    for (k, p) in pairs.iter().enumerate() {
        acc += cost(p);
        if bounds.len() < threads && acc * threads >= total * bounds.len() {
            bounds.push(k + 1);
        }
    }
    bounds.push(pairs.len());
    let mut rest: &mut [PairResult] = &mut ws.results;
    let mut ranges = Vec::with_capacity(threads);
    for w in bounds.windows(2) {
        let (head, tail) = rest.split_at_mut(w[1] - w[0]);
        ranges.push((&pairs[w[0]..w[1]], head));
        rest = tail;
    }
    let outcomes: Vec<Result<(), CoreError>> = std::thread::scope(|scope| {
        let ctx = &ctx;
        let mut jobs = ranges.into_iter().zip(ws.pairs.iter_mut());
        let first = jobs.next();
        let handles: Vec<_> = jobs
            .map(|((ps, rs), sc)| scope.spawn(move || ctx.pairs(ps, rs, sc)))
            .collect();
        let mut out = Vec::with_capacity(handles.len() + 1);
        if let Some(((ps, rs), sc)) = first {
            out.push(ctx.pairs(ps, rs, sc));
        }
        for h in handles {
            out.push(h.join().unwrap_or_else(|_| {
                Err(CoreError::Optimisation(
                    "a moment-matching thread panicked".into(),
                ))
            }));
        }
        out
    });
    outcomes.into_iter().collect()
}

/// Cholesky failure of an A × A matrix as a typed error.
fn not_pd() -> CoreError {
    CoreError::NotPositiveDefinite {
        what: "input covariance (I + scaled s)",
        max_jitter: 0.0,
    }
}

/// Mean part of one output (MATH.md §2: q, M, C and, if asked, ∂M/∂s and
/// ∂C/∂s), into `p`, and the output's padded kernel rows into `pad`.
#[allow(clippy::too_many_arguments)]
fn mean_part(
    out: &PredictiveOutput,
    nu: &DMatrix<f64>,
    s: &DMatrix<f64>,
    g: &DMatrix<f64>,
    opts: &Options,
    p: &mut MeanPart,
    pad: &mut OutputPad,
    ms: &mut MeanScratch,
    stride: usize,
) -> Result<(), CoreError> {
    let (n, a_dim) = nu.shape();
    for d in 0..a_dim {
        p.inv_lam[d] = (-2.0 * out.hyper.log_lengthscales[d]).exp();
        ms.sq[d] = p.inv_lam[d].sqrt();
    }
    // B = Λ^{-½} s Λ^{-½} + I, |sΛ⁻¹ + I| = |B|, Ψ = Λ^{-½} B⁻¹ Λ^{-½}.
    for j in 0..a_dim {
        for i in 0..a_dim {
            let id = if i == j { 1.0 } else { 0.0 };
            p.psi[(i, j)] = ms.sq[i] * s[(i, j)] * ms.sq[j] + id;
        }
    }
    let log_det_b = small::spd_inverse(&mut p.psi, &mut ms.l).ok_or_else(not_pd)?;
    for j in 0..a_dim {
        for i in 0..a_dim {
            p.psi[(i, j)] *= ms.sq[i] * ms.sq[j];
        }
    }

    exact::gemm_mat(opts.isa, &mut p.t, 1.0, nu, &p.psi, 0.0);
    let log_alpha2 = 2.0 * out.hyper.log_signal_std;
    let alpha2 = out.hyper.signal_var();
    for i in 0..n {
        let mut quad_t = 0.0;
        let mut quad_k = 0.0;
        for d in 0..a_dim {
            let v = nu[(i, d)];
            quad_t += v * p.t[(i, d)];
            quad_k += v * v * p.inv_lam[d];
            let ad = v * p.inv_lam[d];
            p.a[(i, d)] = ad;
            pad.a[d * stride + i] = ad;
        }
        // α² outside the exponential: the exponent stays O(1) and its
        // rounding error with it (module doc).
        ms.arg[i] = -0.5 * log_det_b - 0.5 * quad_t;
        p.log_k_rel[i] = -0.5 * quad_k;
        p.log_k[i] = log_alpha2 + p.log_k_rel[i];
    }
    kernel::exp_in_place_with(opts.isa, &mut ms.arg);
    let mut mean = 0.0;
    for i in 0..n {
        p.q[i] = alpha2 * ms.arg[i];
        p.bq[i] = out.beta[i] * p.q[i];
        mean += p.bq[i];
        pad.w[i] = alpha2 * out.beta[i];
        for d in 0..a_dim {
            pad.wa[d * stride + i] = pad.w[i] * pad.a[d * stride + i];
        }
    }
    p.mean = mean;
    // Rows Gᵀ a_i for the pairs' exponents (padded rows stay zero).
    exact::gemm(
        opts.isa,
        (n, a_dim, a_dim),
        1.0,
        (p.a.as_slice(), n),
        (g.as_slice(), a_dim),
        0.0,
        (&mut pad.at[..stride * a_dim], stride),
    );
    let t = fast::Cols::of(&p.t);
    fast::atx(
        opts.isa,
        n,
        t,
        p.bq.as_slice(),
        1.0,
        0.0,
        p.io.as_mut_slice(),
    );
    if !opts.jacobians {
        return Ok(());
    }
    // ∂M/∂s = ½ (tᵀ diag(β ∘ q) t − M Ψ) (exactly symmetric).
    fast::atwa(
        opts.isa,
        n,
        p.bq.as_slice(),
        t,
        0.5,
        p.dmean_ds.as_mut_slice(),
    );
    p.dmean_ds
        .zip_apply(&p.psi, |g, psi| *g -= 0.5 * mean * psi);
    if !opts.full {
        // The pullback contracts ∂C/∂s with its adjoint itself
        // ([`GpPullback`]): no A × A² matrix here.
        return Ok(());
    }
    // ∂C_d/∂s_kl = ½ Σ_i β_i q_i t_id t_ik t_il − ½ Ψ_kl C_d
    //              − ½ (Ψ_dk C_l + Ψ_dl C_k); the cubic sums as one product
    // Wᵀ [t_ik t_il]_{k ≤ l}, W = rows (β_i q_i) t_i.
    for d in 0..a_dim {
        for i in 0..n {
            ms.wt[(i, d)] = p.bq[i] * p.t[(i, d)];
        }
    }
    let mut col = 0;
    for l in 0..a_dim {
        for k in 0..=l {
            for i in 0..n {
                ms.tt[(i, col)] = p.t[(i, k)] * p.t[(i, l)];
            }
            col += 1;
        }
    }
    fast::atb(
        opts.isa,
        n,
        fast::Cols::of(&ms.wt),
        fast::Cols::of(&ms.tt),
        1.0,
        ms.cubic.as_mut_slice(),
    );
    for l in 0..a_dim {
        for k in 0..a_dim {
            let c = tri_index(k.min(l), k.max(l));
            for d in 0..a_dim {
                p.dio_ds[(d, k + a_dim * l)] = 0.5 * ms.cubic[(d, c)]
                    - 0.5 * p.psi[(k, l)] * p.io[d]
                    - 0.5 * (p.psi[(d, k)] * p.io[l] + p.psi[(d, l)] * p.io[k]);
            }
        }
    }
    Ok(())
}

/// Column of (k, l), k ≤ l, in the packed upper triangle (column by column).
fn tri_index(k: usize, l: usize) -> usize {
    l * (l + 1) / 2 + k
}

/// dM/dm, dM/ds, dC/dm, dC/ds from the mean parts.
fn fill_mean_jacobians(parts: &[MeanPart], j: &mut InputJacobians) {
    let a_dim = parts.first().map_or(0, |p| p.psi.nrows());
    for (ia, p) in parts.iter().enumerate() {
        for k in 0..a_dim {
            // dM_a/dm = C_aᵀ.
            j.dmean_dm[(ia, k)] = p.io[k];
            for l in 0..a_dim {
                j.dmean_ds[(ia, k + a_dim * l)] = p.dmean_ds[(k, l)];
            }
        }
        // dC_a/dm = 2 dM_a/ds; dC_a/ds from the mean part: rows
        // A·a .. A·a + A, column by column.
        let rows = j.dio_dm.nrows();
        let dmds = p.dmean_ds.as_slice();
        for (k, out) in j.dio_dm.as_mut_slice().chunks_exact_mut(rows).enumerate() {
            for (o, &v) in out[a_dim * ia..a_dim * (ia + 1)]
                .iter_mut()
                .zip(&dmds[a_dim * k..a_dim * (k + 1)])
            {
                *o = 2.0 * v;
            }
        }
        let src = p.dio_ds.as_slice();
        for (col, out) in j.dio_ds.as_mut_slice().chunks_exact_mut(rows).enumerate() {
            out[a_dim * ia..a_dim * (ia + 1)].copy_from_slice(&src[a_dim * col..a_dim * (col + 1)]);
        }
    }
}

/// The A × A quantities of a pair (a, b) (MATH.md §2).
pub(crate) struct PairGeometry {
    /// T = R⁻¹ s (A × A, symmetric), R = s D + I, D = Λ_a⁻¹ + Λ_b⁻¹.
    pub t: DMatrix<f64>,
    /// log |R|.
    pub log_det_r: f64,
}

/// R, T and log|R| of a pair from the two inverse squared length-scale
/// vectors, through the SPD R̃ = D^½ s D^½ + I: R = D^{-½} R̃ D^½,
/// |R| = |R̃|, T = R⁻¹ s (symmetrised).
pub(crate) fn pair_geometry(
    inv_lam_a: &DVector<f64>,
    inv_lam_b: &DVector<f64>,
    s: &DMatrix<f64>,
) -> Result<PairGeometry, CoreError> {
    let a_dim = s.nrows();
    let sqd: Vec<f64> = (0..a_dim)
        .map(|d| (inv_lam_a[d] + inv_lam_b[d]).sqrt())
        .collect();
    let mut rt = DMatrix::from_fn(a_dim, a_dim, |i, j| {
        sqd[i] * s[(i, j)] * sqd[j] + if i == j { 1.0 } else { 0.0 }
    });
    let mut l = DMatrix::zeros(a_dim, a_dim);
    let log_det_r = small::spd_inverse(&mut rt, &mut l).ok_or_else(not_pd)?;
    let r_inv = DMatrix::from_fn(a_dim, a_dim, |i, k| rt[(i, k)] * sqd[k] / sqd[i]);
    let mut t = DMatrix::zeros(a_dim, a_dim);
    exact::gemm_mat(Isa::detect(), &mut t, 1.0, &r_inv, s, 0.0);
    for l in 0..a_dim {
        for k in 0..l {
            let v = 0.5 * (t[(k, l)] + t[(l, k)]);
            t[(k, l)] = v;
            t[(l, k)] = v;
        }
    }
    Ok(PairGeometry { t, log_det_r })
}

/// D (`sc.dvec`) and R⁻¹ (`sc.r_inv`, padded) of a pair for its
/// derivatives, from [`pair_exponents`]' Cholesky factor C of
/// K = I + Gᵀ D G (in `sc.rt`): by Woodbury,
/// R⁻¹ = (I + G Gᵀ D)⁻¹ = I − G K⁻¹ Gᵀ D = I − T D with T = W Wᵀ,
/// W = G C⁻ᵀ (one triangular solve of A rows, [`fast::solve_rows`], and
/// the symmetric A × A product, each entry k ≤ l once) instead of
/// factoring and inverting R̃ = D^½ s D^½ + I anew. `g_pad` is G with
/// rows padded to A_p.
fn r_inv_into(isa: Isa, pa: &MeanPart, pb: &MeanPart, g_pad: &[f64], sc: &mut PairScratch) {
    let a_dim = pa.inv_lam.len();
    let ap = a_dim.next_multiple_of(kernel::LANES);
    for d in 0..a_dim {
        sc.dvec[d] = pa.inv_lam[d] + pb.inv_lam[d];
    }
    let c = sc.rt.as_slice();
    fast::solve_rows(isa, ap, c, a_dim, g_pad, ap, &mut sc.w, &mut sc.wq);
    // Wᵀ (column i = row i of W; rows ≥ A stay zero), T = (Wᵀ)ᵀ Wᵀ.
    for i in 0..a_dim {
        for (k, t) in sc.wt[ap * i..ap * i + a_dim].iter_mut().enumerate() {
            *t = sc.w[i + ap * k];
        }
    }
    fast::atwa(
        isa,
        ap,
        &sc.ones,
        fast::Cols::new(&sc.wt, ap, a_dim),
        1.0,
        sc.t.as_mut_slice(),
    );
    let (t, ri) = (sc.t.as_slice(), sc.r_inv.as_mut_slice());
    for k in 0..a_dim {
        let dk = sc.dvec[k];
        let col = ri[ap * k..ap * k + a_dim].iter_mut();
        for (i, (r, &t)) in col.zip(&t[a_dim * k..a_dim * (k + 1)]).enumerate() {
            let id = if i == k { 1.0 } else { 0.0 };
            *r = id - t * dk;
        }
    }
}

/// The exponent's inputs of a pair (a, b) in the Woodbury form: with
/// s = G Gᵀ ([`small::psd_factor`], once per call) and
/// K = I + Gᵀ D G = C Cᵀ (A × A, K ≥ I so always positive definite),
/// T = R⁻¹ s = G K⁻¹ Gᵀ and |R| = |K|, so a_iᵀ T b_j = x_i · y_j with
/// x_i = C⁻¹ Gᵀ a_i and y_j = C⁻¹ Gᵀ b_j. The rows Gᵀ a_i of each
/// output (`OutputPad::at`) are formed once per call, so a pair costs
/// one A × A Cholesky and two triangular solves of n rows (one for
/// a = b) instead of R̃⁻¹, T and the two n × A by A × A products A_a T,
/// B_b T. Writes X (`sc.at`, padded rows zero), Y (`sc.bt`, not for
/// a = b: the kernel reads X on both sides), u_i = log k_a,rel(z_i) +
/// ½|x_i|² − ½ log|R| and v_j = log k_b,rel(z_j) + ½|y_j|².
#[allow(clippy::too_many_arguments)]
fn pair_exponents(
    isa: Isa,
    g: &DMatrix<f64>,
    pa: &MeanPart,
    pb: &MeanPart,
    ga: &[f64],
    gb: &[f64],
    lower: bool,
    stride: usize,
    sc: &mut PairScratch,
) -> Result<(), CoreError> {
    let (n, a_dim) = pa.a.shape();
    let gs = g.as_slice();
    // H = D^½ G (in sc.x), K = I + Hᵀ H (lower triangle, in sc.rt).
    {
        for d in 0..a_dim {
            sc.sqd[d] = (pa.inv_lam[d] + pb.inv_lam[d]).sqrt();
        }
        let hs = sc.x.as_mut_slice();
        for k in 0..a_dim {
            for d in 0..a_dim {
                hs[d + a_dim * k] = sc.sqd[d] * gs[d + a_dim * k];
            }
        }
        let ks = sc.rt.as_mut_slice();
        for l in 0..a_dim {
            let hl = &hs[a_dim * l..a_dim * (l + 1)];
            for k in l..a_dim {
                let hk = &hs[a_dim * k..a_dim * (k + 1)];
                let dot: f64 = hk.iter().zip(hl).map(|(x, y)| x * y).sum();
                ks[k + a_dim * l] = dot + if k == l { 1.0 } else { 0.0 };
            }
        }
    }
    let log_det = small::cholesky_in_place(&mut sc.rt).ok_or_else(not_pd)?;
    let c = sc.rt.as_slice();
    fast::solve_rows(isa, stride, c, a_dim, ga, stride, &mut sc.at, &mut sc.qa);
    if !lower {
        fast::solve_rows(isa, stride, c, a_dim, gb, stride, &mut sc.bt, &mut sc.qb);
    }
    let qb = if lower { &sc.qa } else { &sc.qb };
    let rows = sc.u[..n].iter_mut().zip(&mut sc.v[..n]);
    for (i, (u, v)) in rows.enumerate() {
        *u = pa.log_k_rel[i] + 0.5 * sc.qa[i] - 0.5 * log_det;
        *v = pb.log_k_rel[i] + 0.5 * qb[i];
    }
    Ok(())
}

/// What every pair of one call shares.
struct PairContext<'a> {
    gp: &'a PredictiveGp,
    opts: &'a Options,
    s: &'a DMatrix<f64>,
    /// s = G Gᵀ, and G padded to A_p rows.
    g: &'a DMatrix<f64>,
    g_pad: &'a [f64],
    parts: &'a [MeanPart],
    pads: &'a [OutputPad],
    stride: usize,
}

impl PairContext<'_> {
    /// The pairs `ps` into `rs` (same length), one after another.
    fn pairs(
        &self,
        ps: &[(usize, usize)],
        rs: &mut [PairResult],
        sc: &mut PairScratch,
    ) -> Result<(), CoreError> {
        for (&(ia, ib), res) in ps.iter().zip(rs.iter_mut()) {
            self.pair(ia, ib, sc, res)?;
        }
        Ok(())
    }

    /// One pair (a, b), b ≤ a: ΣP = w_aᵀ Q w_b (− α_a⁴ tr(K⁻¹Q) when a = b
    /// with the model variance) and, with Jacobians, its (m, s) gradient.
    fn pair(
        &self,
        ia: usize,
        ib: usize,
        sc: &mut PairScratch,
        res: &mut PairResult,
    ) -> Result<(), CoreError> {
        let s = self.s;
        let a_dim = s.nrows();
        let (n, stride) = (self.parts[ia].a.nrows(), self.stride);
        let (pa, pb) = (&self.parts[ia], &self.parts[ib]);
        let isa = self.opts.isa;
        let lower = ia == ib;
        pair_exponents(
            isa,
            self.g,
            pa,
            pb,
            &self.pads[ia].at,
            &self.pads[ib].at,
            lower,
            stride,
            sc,
        )?;
        if self.opts.jacobians {
            // R⁻¹ and D for the pair's derivatives, from K's factor.
            r_inv_into(isa, pa, pb, self.g_pad, sc);
        }
        let ldb = stride;
        // Q_ij = α_a² α_b² exp(g_ij + u_i + v_j), the signal variances in the
        // weights: P_ij = (w_ai w_bj − α_a²α_b² K⁻¹_ij) exp(…) (module doc).
        let with_var = lower && self.opts.variance == OutputVariance::WithModelVariance;
        let (sa, sb) = (
            self.gp.outputs[ia].hyper.signal_var(),
            self.gp.outputs[ib].hyper.signal_var(),
        );
        let inputs = PairInputs {
            n,
            stride,
            a_dim,
            at: &sc.at,
            b: if lower { &sc.at } else { &sc.bt },
            ldb,
            u: &sc.u,
            v: &sc.v,
            wa: &self.pads[ia].w,
            wb: &self.pads[ib].w,
            inv_k: with_var.then(|| (self.gp.outputs[ia].inv_k.as_slice(), sa * sb)),
            lower,
        };
        if !self.opts.jacobians {
            res.sum = kernel::pair_kernel(self.opts.isa, &inputs, &mut sc.bj, None);
            return Ok(());
        }
        sc.r.fill(0.0);
        let mut sums = PairSums {
            aa: &self.pads[ia].a,
            waa: &self.pads[ia].wa,
            r: &mut sc.r,
            c: &mut sc.c,
            y: sc.y.as_mut_slice(),
            ldy: stride,
            diag: &mut sc.diag,
            pcol: &mut sc.pcol,
        };
        res.sum = kernel::pair_kernel(self.opts.isa, &inputs, &mut sc.bj, Some(&mut sums));
        let rows = (&self.pads[ia].a[..], &self.pads[ib].a[..]);
        pair_jacobian(isa, (n, stride, a_dim), rows, lower, sc, res);
        Ok(())
    }
}

/// ∂ΣP/∂m and ∂ΣP/∂s of a pair from the kernel's sums (module doc).
///
/// H = A_aᵀ diag(r) A_a + B_bᵀ diag(c) B_b + X + Xᵀ with X = Yᵀ B_b is
/// formed as A_aᵀ diag(r) A_a + G + Gᵀ, G = Zᵀ B_b, Z = Y + ½ diag(c) B_b
/// (so G + Gᵀ = X + Xᵀ + B_bᵀ diag(c) B_b): two products of n-long
/// columns instead of three, the symmetric one computed once per entry
/// pair. For a = b the kernel visited the lower triangle L (diagonal
/// included) of the symmetric P = L + Lᵀ − diag: the full row (= column)
/// sums are r_L + c_L − diag, and with Y_L = Lᵀ A_a,
/// X = Y_Lᵀ A_a + (Y_Lᵀ A_a)ᵀ − A_aᵀ diag A_a, so
/// H = 2 (A_aᵀ diag(r_full − diag) A_a + X_L + X_Lᵀ) = 2 (G + Gᵀ) with
/// Z = Y_L + ½ diag(r_full − diag) A_a.
///
/// The n-long products run over the padded rows (`rows`: A_a and B_b,
/// stride × A with zero rows ≥ n; r, c and Y zero there too) up to the
/// next multiple of [`kernel::LANES`], so they have no scalar tail.
fn pair_jacobian(
    isa: Isa,
    (n, stride, a_dim): (usize, usize, usize),
    (rows_a, rows_b): (&[f64], &[f64]),
    lower: bool,
    sc: &mut PairScratch,
    res: &mut PairResult,
) {
    let np = n.next_multiple_of(kernel::LANES);
    let ca = fast::Cols::new(rows_a, stride, a_dim);
    let cb = fast::Cols::new(rows_b, stride, a_dim);
    let (zb, hscale) = if lower {
        // r ← full row sums; c ← r − diag (the weights of A_aᵀ diag(·) A_a).
        for i in 0..n {
            sc.r[i] += sc.c[i] - sc.diag[i];
            sc.c[i] = sc.r[i] - sc.diag[i];
        }
        fast::atx(isa, np, ca, &sc.r[..np], 2.0, 0.0, sc.gm.as_mut_slice());
        (rows_a, 2.0)
    } else {
        fast::atx(isa, np, ca, &sc.r[..np], 1.0, 0.0, sc.gm.as_mut_slice());
        fast::atx(isa, np, cb, &sc.c[..np], 1.0, 1.0, sc.gm.as_mut_slice());
        fast::atwa(isa, np, &sc.r[..np], ca, 1.0, sc.h.as_mut_slice());
        (rows_b, 1.0)
    };
    // Z = Y + ½ diag(c) B (in place, rows < n), G = Zᵀ B.
    for (yd, bd) in
        sc.y.as_mut_slice()
            .chunks_exact_mut(stride)
            .zip(zb.chunks_exact(stride))
    {
        for ((y, &b), &w) in yd[..n].iter_mut().zip(&bd[..n]).zip(&sc.c[..n]) {
            *y += 0.5 * w * b;
        }
    }
    fast::atb(
        isa,
        np,
        fast::Cols::of(&sc.y),
        fast::Cols::new(zb, stride, a_dim),
        1.0,
        sc.x.as_mut_slice(),
    );
    let ap = sc.r_inv.nrows();
    {
        let (x, h, hp) = (sc.x.as_slice(), sc.h.as_slice(), sc.hp.as_mut_slice());
        for l in 0..a_dim {
            for k in 0..=l {
                let g = x[k + a_dim * l] + x[l + a_dim * k];
                let v = if lower {
                    hscale * g
                } else {
                    h[k + a_dim * l] + g
                };
                hp[k + ap * l] = v;
                hp[l + ap * k] = v;
            }
        }
    }
    // dΣP/dm = R⁻ᵀ g_m; dΣP/ds = ½ (R⁻ᵀ H R⁻¹ − ΣP · D R⁻¹), symmetrised;
    // R⁻ᵀ H R⁻¹ = R⁻ᵀ (R⁻ᵀ H)ᵀ as H is symmetric. The A-long products
    // run over R⁻¹, H and g_m padded to A_p rows (zero), no scalar tail.
    let ri = fast::Cols::of(&sc.r_inv);
    fast::atx(
        isa,
        ap,
        ri,
        sc.gm.as_slice(),
        1.0,
        0.0,
        res.dm.as_mut_slice(),
    );
    fast::atb(
        isa,
        ap,
        ri,
        fast::Cols::of(&sc.hp),
        1.0,
        sc.x.as_mut_slice(),
    );
    {
        let (x, hp) = (sc.x.as_slice(), sc.hp.as_mut_slice());
        for l in 0..a_dim {
            for (k, h) in hp[l..].iter_mut().step_by(ap).take(a_dim).enumerate() {
                *h = x[k + a_dim * l];
            }
        }
    }
    fast::atb(
        isa,
        ap,
        ri,
        fast::Cols::of(&sc.hp),
        0.5,
        res.ds.as_mut_slice(),
    );
    let c = 0.5 * res.sum;
    let (ri, ds) = (sc.r_inv.as_slice(), res.ds.as_mut_slice());
    for k in 0..a_dim {
        let rk = &ri[ap * k..ap * k + a_dim];
        for ((d, &r), &dv) in ds[a_dim * k..a_dim * (k + 1)]
            .iter_mut()
            .zip(rk)
            .zip(&sc.dvec)
        {
            *d -= c * dv * r;
        }
    }
    for l in 0..a_dim {
        for k in 0..l {
            let v = 0.5 * (ds[k + a_dim * l] + ds[l + a_dim * k]);
            ds[k + a_dim * l] = v;
            ds[l + a_dim * k] = v;
        }
    }
}
