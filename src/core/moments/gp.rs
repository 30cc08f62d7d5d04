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
//!   two rank-one terms and one GEMM (A_a T) B_bᵀ, then n² exponentials.
//! - With the weights W = β_a β_bᵀ − δ_ab K_a⁻¹ (the second term only when
//!   the model variance is included) and P = W ∘ Q:
//!   S_ab = ΣP + δ_ab α_a² − M_a M_b.
//!
//! Derivatives (derived for this implementation, equal to PILCO `gp0d.m`):
//! ∂log Q_ij/∂m = R⁻ᵀ (a_i + b_j) and
//! ∂log Q_ij/∂s = ½ (z_ij z_ijᵀ − D R⁻¹) with z_ij = R⁻ᵀ (a_i + b_j), so with
//! r = P 1, c = Pᵀ 1:
//!
//! - ∂ΣP/∂m = R⁻ᵀ (A_aᵀ r + B_bᵀ c),
//! - ∂ΣP/∂s = ½ R⁻ᵀ (A_aᵀ diag(r) A_a + B_bᵀ diag(c) B_b + A_aᵀ P B_b +
//!   (A_aᵀ P B_b)ᵀ) R⁻¹ − ½ ΣP · D R⁻¹.
//!
//! That is one n × n by n × A product per pair instead of the O(n² A²) of a
//! naive route. Cost per call: O(E² n² A) for the moments and the Jacobians
//! alike; pairs are visited once (b ≤ a) and Q_aa is evaluated on one triangle.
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
//! Performance: the n × n buffer is a per-thread workspace reused across
//! calls (8n² bytes per thread that predicts), the two n²-sized products go
//! through faer, and the exponentials through [`exp_fast`] in a loop compiled
//! for AVX-512F or AVX2 when the CPU has them (runtime detection; portable
//! code otherwise). `benches/moments.rs` times it.
//!
//! Tests (below): every Jacobian against central finite differences, the
//! fast path against a naive double loop, Monte Carlo (10⁵ samples, 5
//! standard errors), the s → 0 limit against deterministic prediction, S
//! symmetric PSD, and each exp-pass build against std's exp.

use std::borrow::Borrow;

use nalgebra::{DMatrix, DVector};

use super::{GaussianBlock, InputJacobians, Moments, check_input};
use crate::core::CoreError;
use crate::core::gp::PredictiveGp;
use crate::core::linalg::{gemm, view};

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
}

impl<G: Borrow<PredictiveGp>> GpMoments<G> {
    /// Wraps a GP after checking that its parts agree in size and are finite.
    pub fn new(gp: G, variance: OutputVariance) -> Result<Self, CoreError> {
        validate_gp(gp.borrow())?;
        Ok(Self { gp, variance })
    }

    /// The wrapped GP.
    pub fn gp(&self) -> &PredictiveGp {
        self.gp.borrow()
    }

    /// Which variance terms S carries.
    pub fn variance(&self) -> OutputVariance {
        self.variance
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
        moment_match(self.gp(), self.variance, m, s, false).map(|r| r.moments)
    }

    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let r = moment_match(self.gp(), self.variance, m, s, true)?;
        match r.jacobians {
            Some(j) => Ok((r.moments, j)),
            None => Err(CoreError::InvalidSpec(
                "moment matching returned no Jacobians".into(),
            )),
        }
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
    /// Λ⁻¹ ν_i as rows (n × A).
    pub a: DMatrix<f64>,
    /// log k(z_i, m) = log α² − ½ ν_iᵀ Λ⁻¹ ν_i (n).
    pub log_k: DVector<f64>,
    /// log k(z_i, m) − log α² = −½ ν_iᵀ Λ⁻¹ ν_i (n), computed directly (not
    /// by subtracting log α²): see [`pair_moment`] on why.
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

/// The result of [`moment_match`].
pub(crate) struct MatchResult {
    pub moments: Moments,
    pub jacobians: Option<InputJacobians>,
    pub mean_parts: Vec<MeanPart>,
    /// ν_i = z_i − m as rows (n × A).
    pub nu: DMatrix<f64>,
}

/// Reusable buffers of one call (allocated once, used by every pair).
struct Workspace {
    /// n × n: first the GEMM, then P in place.
    g: DMatrix<f64>,
    /// A_a T (n × A).
    at: DMatrix<f64>,
    /// B_b T (n × A).
    bt: DMatrix<f64>,
    /// P B_b (n × A).
    pb: DMatrix<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    /// α_a² β_a and α_b² β_b (n each).
    beta_a: Vec<f64>,
    beta_b: Vec<f64>,
    r: DVector<f64>,
    c: DVector<f64>,
}

/// Exact moments of the GP outputs at z ~ N(m, s) and, if `jacobians`, all
/// input Jacobians.
pub(crate) fn moment_match(
    gp: &PredictiveGp,
    variance: OutputVariance,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    jacobians: bool,
) -> Result<MatchResult, CoreError> {
    let a_dim = gp.input_dim();
    let e = gp.output_dim();
    let n = gp.n_support();
    check_input(a_dim, m, s)?;

    // ν_i = z_i − m.
    let mut nu = gp.support.clone();
    for d in 0..a_dim {
        let md = m[d];
        nu.column_mut(d).iter_mut().for_each(|v| *v -= md);
    }

    let mut parts = Vec::with_capacity(e);
    for out in &gp.outputs {
        parts.push(mean_part(out, &nu, s, jacobians)?);
    }

    let mut mean = DVector::zeros(e);
    let mut io = DMatrix::zeros(a_dim, e);
    for (i, p) in parts.iter().enumerate() {
        mean[i] = p.mean;
        io.set_column(i, &p.io);
    }

    let mut jac = if jacobians {
        let mut j = InputJacobians::zeros(a_dim, e);
        fill_mean_jacobians(&parts, &mut j);
        Some(j)
    } else {
        None
    };

    // The n × n buffer is reused across calls on this thread (no allocation
    // or page faults per prediction step); a nested call gets its own.
    let mut fresh = None;
    let mut cached = WORKSPACE.with(|w| w.try_borrow_mut().ok().map(|mut w| w.take()));
    let ws_slot: &mut Option<Workspace> = match cached.as_mut() {
        Some(slot) => slot,
        None => &mut fresh,
    };
    let ws = ws_slot.get_or_insert_with(|| Workspace::new(n, a_dim));
    ws.resize(n, a_dim);
    let result = pair_loop(gp, variance, &parts, s, ws, jac.as_mut());
    if let Some(slot) = cached {
        WORKSPACE.with(|w| {
            if let Ok(mut w) = w.try_borrow_mut() {
                *w = slot;
            }
        });
    }
    let cov = result?;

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
    Ok(MatchResult {
        moments,
        jacobians: jac,
        mean_parts: parts,
        nu,
    })
}

thread_local! {
    /// The per-thread workspace of [`moment_match`], kept between calls.
    static WORKSPACE: std::cell::RefCell<Option<Workspace>> = const { std::cell::RefCell::new(None) };
}

impl Workspace {
    fn new(n: usize, a: usize) -> Self {
        Self {
            g: DMatrix::zeros(n, n),
            at: DMatrix::zeros(n, a),
            bt: DMatrix::zeros(n, a),
            pb: DMatrix::zeros(n, a),
            u: vec![0.0; n],
            v: vec![0.0; n],
            beta_a: vec![0.0; n],
            beta_b: vec![0.0; n],
            r: DVector::zeros(n),
            c: DVector::zeros(n),
        }
    }

    /// Reshapes the buffers for n support points and A inputs (contents are
    /// overwritten before use, so only the sizes matter).
    fn resize(&mut self, n: usize, a: usize) {
        if self.u.len() != n || self.at.ncols() != a {
            *self = Self::new(n, a);
        }
    }
}

/// All pairs b ≤ a of the output covariance (centred, with the model
/// variance on the diagonal if asked), writing their Jacobian rows.
fn pair_loop(
    gp: &PredictiveGp,
    variance: OutputVariance,
    parts: &[MeanPart],
    s: &DMatrix<f64>,
    ws: &mut Workspace,
    mut jac: Option<&mut InputJacobians>,
) -> Result<DMatrix<f64>, CoreError> {
    let e = parts.len();
    let mut cov = DMatrix::zeros(e, e);
    for ia in 0..e {
        for ib in 0..=ia {
            let with_var = ia == ib && variance == OutputVariance::WithModelVariance;
            let pair = pair_moment(gp, parts, ia, ib, with_var, s, ws, jac.as_deref_mut())?;
            let mut sab = pair - parts[ia].mean * parts[ib].mean;
            if with_var {
                sab += gp.outputs[ia].hyper.signal_var();
            }
            cov[(ia, ib)] = sab;
            cov[(ib, ia)] = sab;
        }
    }
    Ok(cov)
}

/// Cholesky of an SPD matrix, as a typed error when it fails.
fn chol(m: DMatrix<f64>) -> Result<nalgebra::Cholesky<f64, nalgebra::Dyn>, CoreError> {
    m.cholesky().ok_or(CoreError::NotPositiveDefinite {
        what: "input covariance (I + scaled s)",
        max_jitter: 0.0,
    })
}

/// Mean part of one output (MATH.md §2: q, M, C and, if asked, ∂M/∂s).
fn mean_part(
    out: &crate::core::gp::PredictiveOutput,
    nu: &DMatrix<f64>,
    s: &DMatrix<f64>,
    jacobians: bool,
) -> Result<MeanPart, CoreError> {
    let a_dim = s.nrows();
    let n = nu.nrows();
    let inv_lam = out.hyper.inv_lengthscales_sq();
    let sq = inv_lam.map(f64::sqrt);
    // B = Λ^{-½} s Λ^{-½} + I, |sΛ⁻¹ + I| = |B|, Ψ = Λ^{-½} B⁻¹ Λ^{-½}.
    let b = DMatrix::from_fn(a_dim, a_dim, |i, j| {
        sq[i] * s[(i, j)] * sq[j] + if i == j { 1.0 } else { 0.0 }
    });
    let ch = chol(b)?;
    let log_det_b: f64 = 2.0 * ch.l_dirty().diagonal().iter().map(|v| v.ln()).sum::<f64>();
    let b_inv = ch.inverse();
    let mut psi = DMatrix::from_fn(a_dim, a_dim, |i, j| sq[i] * b_inv[(i, j)] * sq[j]);
    psi = (&psi + psi.transpose()) * 0.5;

    let t = nu * &psi;
    let log_alpha2 = 2.0 * out.hyper.log_signal_std;
    let alpha2 = out.hyper.signal_var();
    let mut q = DVector::zeros(n);
    let mut log_k = DVector::zeros(n);
    let mut log_k_rel = DVector::zeros(n);
    let mut a = DMatrix::zeros(n, a_dim);
    for i in 0..n {
        let mut quad_t = 0.0;
        let mut quad_k = 0.0;
        for d in 0..a_dim {
            let v = nu[(i, d)];
            quad_t += v * t[(i, d)];
            quad_k += v * v * inv_lam[d];
            a[(i, d)] = v * inv_lam[d];
        }
        // α² outside the exponential: the exponent stays O(1) and its
        // rounding error with it (see `pair_moment`).
        q[i] = alpha2 * (-0.5 * log_det_b - 0.5 * quad_t).exp();
        log_k_rel[i] = -0.5 * quad_k;
        log_k[i] = log_alpha2 + log_k_rel[i];
    }
    let bq = out.beta.component_mul(&q);
    let mean = bq.sum();
    let io = t.tr_mul(&bq);
    let (dmean_ds, dio_ds) = if jacobians {
        // ∂M/∂s = ½ (Tᵀ diag(βq) T − M Ψ).
        let mut tw = t.clone();
        for d in 0..a_dim {
            tw.column_mut(d).component_mul_assign(&bq);
        }
        let mut g = t.tr_mul(&tw) - &psi * mean;
        g *= 0.5;
        let g = (&g + g.transpose()) * 0.5;
        // ∂C_d/∂s_kl = ½ Σ_i β_i q_i t_id t_ik t_il − ½ Ψ_kl C_d
        //              − ½ (Ψ_dk C_l + Ψ_dl C_k).
        let mut dio = DMatrix::zeros(a_dim, a_dim * a_dim);
        let mut tw = t.clone();
        for d in 0..a_dim {
            let w = bq.component_mul(&t.column(d));
            for k in 0..a_dim {
                tw.set_column(k, &t.column(k).component_mul(&w));
            }
            let cubic = t.tr_mul(&tw);
            for l in 0..a_dim {
                for k in 0..a_dim {
                    dio[(d, k + a_dim * l)] = 0.5 * (cubic[(k, l)] + cubic[(l, k)]) * 0.5
                        - 0.5 * psi[(k, l)] * io[d]
                        - 0.5 * (psi[(d, k)] * io[l] + psi[(d, l)] * io[k]);
                }
            }
        }
        (g, dio)
    } else {
        (DMatrix::zeros(0, 0), DMatrix::zeros(0, 0))
    };
    Ok(MeanPart {
        inv_lam,
        psi,
        t,
        q,
        a,
        log_k,
        log_k_rel,
        mean,
        io,
        dmean_ds,
        dio_ds,
    })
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
        // dC_a/dm = 2 dM_a/ds; dC_a/ds from the mean part.
        for d in 0..a_dim {
            for k in 0..a_dim {
                j.dio_dm[(d + a_dim * ia, k)] = 2.0 * p.dmean_ds[(d, k)];
            }
            for col in 0..a_dim * a_dim {
                j.dio_ds[(d + a_dim * ia, col)] = p.dio_ds[(d, col)];
            }
        }
    }
}

/// The A × A quantities of a pair (a, b) (MATH.md §2).
pub(crate) struct PairGeometry {
    /// diag D = Λ_a⁻¹ + Λ_b⁻¹ (A).
    pub d: DVector<f64>,
    /// T = R⁻¹ s (A × A, symmetric).
    pub t: DMatrix<f64>,
    /// R⁻¹, R = s D + I (A × A).
    pub r_inv: DMatrix<f64>,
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
    let d = inv_lam_a + inv_lam_b;
    let sq = d.map(f64::sqrt);
    let rt = DMatrix::from_fn(a_dim, a_dim, |i, j| {
        sq[i] * s[(i, j)] * sq[j] + if i == j { 1.0 } else { 0.0 }
    });
    let ch = chol(rt)?;
    let log_det_r: f64 = 2.0 * ch.l_dirty().diagonal().iter().map(|v| v.ln()).sum::<f64>();
    let rt_inv = ch.inverse();
    let r_inv = DMatrix::from_fn(a_dim, a_dim, |i, j| rt_inv[(i, j)] * sq[j] / sq[i]);
    let mut t = &r_inv * s;
    t = (&t + t.transpose()) * 0.5;
    Ok(PairGeometry {
        d,
        t,
        r_inv,
        log_det_r,
    })
}

/// One pair (a, b) with b ≤ a: returns ΣP = β_aᵀ Q β_b (− tr(K⁻¹Q) when
/// `with_var`) and, if `jac` is given, writes the pair's rows of dS/dm and
/// dS/ds (centred: the −M_a M_b terms included).
#[allow(clippy::too_many_arguments)]
fn pair_moment(
    gp: &PredictiveGp,
    parts: &[MeanPart],
    ia: usize,
    ib: usize,
    with_var: bool,
    s: &DMatrix<f64>,
    ws: &mut Workspace,
    jac: Option<&mut InputJacobians>,
) -> Result<f64, CoreError> {
    let a_dim = s.nrows();
    let e = parts.len();
    let n = ws.u.len();
    let (pa, pb) = (&parts[ia], &parts[ib]);
    let PairGeometry {
        d: dvec,
        t,
        r_inv,
        log_det_r,
    } = pair_geometry(&pa.inv_lam, &pb.inv_lam, s)?;

    // Rank-one terms and the GEMM.
    ws.at.gemm(1.0, &pa.a, &t, 0.0);
    ws.bt.gemm(1.0, &pb.a, &t, 0.0);
    for i in 0..n {
        let mut qa = 0.0;
        let mut qb = 0.0;
        for d in 0..a_dim {
            qa += ws.at[(i, d)] * pa.a[(i, d)];
            qb += ws.bt[(i, d)] * pb.a[(i, d)];
        }
        ws.u[i] = pa.log_k_rel[i] + 0.5 * qa - 0.5 * log_det_r;
        ws.v[i] = pb.log_k_rel[i] + 0.5 * qb;
    }
    // (A_a T) B_bᵀ: faer's kernels handle the thin inner dimension A well.
    gemm(&mut ws.g, 0.0, 1.0, view(&ws.at), view(&pb.a).transpose());

    // Q_ij = α_a² α_b² exp(g_ij + u_i + v_j) with the signal variances
    // outside the exponential, folded into the weights: P_ij =
    // (α_a²β_ai α_b²β_bj − α_a²α_b² K⁻¹_ij) exp(…). Inside it (as
    // log α_a² + log α_b²) they would make the exponent O(10) for a GP of
    // signal std ~50 and its rounding error ~10 ulp of every Q_ij, which
    // the large entries of K⁻¹ (FITC) turn into visible noise of S_aa.
    let same = ia == ib;
    let (sa, sb) = (
        gp.outputs[ia].hyper.signal_var(),
        gp.outputs[ib].hyper.signal_var(),
    );
    for (w, b) in ws.beta_a.iter_mut().zip(gp.outputs[ia].beta.iter()) {
        *w = sa * b;
    }
    for (w, b) in ws.beta_b.iter_mut().zip(gp.outputs[ib].beta.iter()) {
        *w = sb * b;
    }
    let inv_k = if with_var {
        Some(gp.outputs[ia].inv_k.as_slice())
    } else {
        None
    };
    let sum = weighted_exp(
        ws.g.as_mut_slice(),
        n,
        &ws.u,
        &ws.v,
        &ws.beta_a,
        &ws.beta_b,
        inv_k.map(|k| (k, sa * sb)),
        same,
    );

    let Some(j) = jac else {
        return Ok(sum);
    };
    if same {
        // Mirror the lower triangle.
        for k in 0..n {
            for i in 0..k {
                ws.g[(i, k)] = ws.g[(k, i)];
            }
        }
    }
    let p = &ws.g;
    ws.r.fill(0.0);
    for k in 0..n {
        ws.r += p.column(k);
        ws.c[k] = p.column(k).sum();
    }
    gemm(&mut ws.pb, 0.0, 1.0, view(p), view(&pb.a));

    // g_m = A_aᵀ r + B_bᵀ c; H = A_aᵀ diag(r) A_a + B_bᵀ diag(c) B_b + X + Xᵀ, X = A_aᵀ P B_b.
    let gm = pa.a.tr_mul(&ws.r) + pb.a.tr_mul(&ws.c);
    let x = pa.a.tr_mul(&ws.pb);
    let mut h = &x + x.transpose();
    for i in 0..n {
        let (ri, ci) = (ws.r[i], ws.c[i]);
        for l in 0..a_dim {
            let (al, bl) = (pa.a[(i, l)], pb.a[(i, l)]);
            for k in 0..a_dim {
                h[(k, l)] += ri * pa.a[(i, k)] * al + ci * pb.a[(i, k)] * bl;
            }
        }
    }
    let dsum_dm = r_inv.tr_mul(&gm);
    let d_r_inv = DMatrix::from_fn(a_dim, a_dim, |i, k| dvec[i] * r_inv[(i, k)]);
    let mut dsum_ds = (r_inv.tr_mul(&h) * &r_inv - &d_r_inv * sum) * 0.5;
    dsum_ds = (&dsum_ds + dsum_ds.transpose()) * 0.5;

    let rows = [ia + e * ib, ib + e * ia];
    for k in 0..a_dim {
        let val = dsum_dm[k] - pa.mean * pb.io[k] - pb.mean * pa.io[k];
        for &row in &rows {
            j.dcov_dm[(row, k)] = val;
        }
        for l in 0..a_dim {
            let val =
                dsum_ds[(k, l)] - pa.mean * pb.dmean_ds[(k, l)] - pb.mean * pa.dmean_ds[(k, l)];
            for &row in &rows {
                j.dcov_ds[(row, k + a_dim * l)] = val;
            }
        }
    }
    Ok(sum)
}

/// Overwrites `g` (n × n, column-major, holding a_iᵀ T b_j) with
/// P_ij = W_ij exp(g_ij + u_i + v_j), W = β_a β_bᵀ − c K⁻¹ (the last only if
/// `inv_k` = (K⁻¹, c) is given), and returns ΣP. With `lower` (a = b, so P is
/// symmetric) only i ≥ j is computed and the sum counts the rest by symmetry.
#[allow(clippy::too_many_arguments)]
fn weighted_exp(
    g: &mut [f64],
    n: usize,
    u: &[f64],
    v: &[f64],
    beta_a: &[f64],
    beta_b: &[f64],
    inv_k: Option<(&[f64], f64)>,
    lower: bool,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above); the
            // callee is the portable code compiled with it enabled.
            return unsafe { weighted_exp_avx512(g, n, u, v, beta_a, beta_b, inv_k, lower) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above); the callee is
            // the portable code compiled with AVX2 enabled.
            return unsafe { weighted_exp_avx2(g, n, u, v, beta_a, beta_b, inv_k, lower) };
        }
    }
    weighted_exp_body(g, n, u, v, beta_a, beta_b, inv_k, lower)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
fn weighted_exp_avx512(
    g: &mut [f64],
    n: usize,
    u: &[f64],
    v: &[f64],
    beta_a: &[f64],
    beta_b: &[f64],
    inv_k: Option<(&[f64], f64)>,
    lower: bool,
) -> f64 {
    weighted_exp_body(g, n, u, v, beta_a, beta_b, inv_k, lower)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
fn weighted_exp_avx2(
    g: &mut [f64],
    n: usize,
    u: &[f64],
    v: &[f64],
    beta_a: &[f64],
    beta_b: &[f64],
    inv_k: Option<(&[f64], f64)>,
    lower: bool,
) -> f64 {
    weighted_exp_body(g, n, u, v, beta_a, beta_b, inv_k, lower)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn weighted_exp_body(
    g: &mut [f64],
    n: usize,
    u: &[f64],
    v: &[f64],
    beta_a: &[f64],
    beta_b: &[f64],
    inv_k: Option<(&[f64], f64)>,
    lower: bool,
) -> f64 {
    let mut total = 0.0;
    for k in 0..n {
        let start = if lower { k } else { 0 };
        let col = &mut g[k * n + start..(k + 1) * n];
        let (us, ba) = (&u[start..n], &beta_a[start..n]);
        let (vk, bk) = (v[k], beta_b[k]);
        let sum = match inv_k {
            None => column_pass(col, us, ba, None, vk, bk),
            Some((ik, c)) => column_pass(
                col,
                us,
                ba,
                Some((&ik[k * n + start..(k + 1) * n], c)),
                vk,
                bk,
            ),
        };
        total += if lower { 2.0 * sum - col[0] } else { sum };
    }
    total
}

/// One column of [`weighted_exp`]: a plain element-wise loop (which the
/// compiler vectorises), then a sum with eight independent accumulators.
#[inline(always)]
fn column_pass(
    col: &mut [f64],
    u: &[f64],
    ba: &[f64],
    ik: Option<(&[f64], f64)>,
    vk: f64,
    bk: f64,
) -> f64 {
    let len = col.len();
    let (u, ba) = (&u[..len], &ba[..len]);
    match ik {
        None => {
            for ((c, &uu), &bb) in col.iter_mut().zip(u).zip(ba) {
                *c = bb * bk * exp_fast(*c + uu + vk);
            }
        }
        Some((ik, scale)) => {
            let ik = &ik[..len];
            for (((c, &uu), &bb), &kk) in col.iter_mut().zip(u).zip(ba).zip(ik) {
                *c = (bb * bk - scale * kk) * exp_fast(*c + uu + vk);
            }
        }
    }
    const L: usize = 8;
    let mut acc = [0.0; L];
    let mut chunks = col.chunks_exact(L);
    for ch in &mut chunks {
        for l in 0..L {
            acc[l] += ch[l];
        }
    }
    acc.iter().sum::<f64>() + chunks.remainder().iter().sum::<f64>()
}

/// exp(x) to within 1 ulp or so, written so that it vectorises: Cody–Waite
/// reduction x = n ln 2 + r, |r| ≤ ½ ln 2, a degree-12 Taylor polynomial
/// (truncation < 2e-16 relative), and 2ⁿ built from the exponent bits.
/// Returns 0 below −708 (where exp is subnormal) and +∞ above 709;
/// NaN propagates.
#[inline(always)]
pub(crate) fn exp_fast(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    // ln 2 split into a high part with trailing zero bits and the rest.
    const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76);
    // 1.5·2⁵²: adding it rounds to an integer held in the low mantissa bits.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    let xc = x.clamp(-708.0, 709.0);
    let y = xc * LOG2E + SHIFT;
    let nf = y - SHIFT;
    let r = (xc - nf * LN2_HI) - nf * LN2_LO;
    let mut p = 1.0 / 479_001_600.0;
    p = p * r + 1.0 / 39_916_800.0;
    p = p * r + 1.0 / 3_628_800.0;
    p = p * r + 1.0 / 362_880.0;
    p = p * r + 1.0 / 40_320.0;
    p = p * r + 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    let bits = (y.to_bits().wrapping_sub(SHIFT.to_bits()).wrapping_add(1023)) << 52;
    let v = p * f64::from_bits(bits);
    if x < -708.0 {
        0.0
    } else if x > 709.0 {
        f64::INFINITY
    } else {
        v
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
pub(crate) mod tests {
    use super::*;
    use crate::core::gp::{PredictiveOutput, SeArdHyper};
    use crate::core::moments::testing::{check_input_jacobians, random_spd, random_vector, rng};
    use rand::Rng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// A test GP built independently of the training code: random support
    /// points and hyperparameters, smooth random targets, β = K_y⁻¹ y and
    /// inv_k = K_y⁻¹ by nalgebra's Cholesky.
    pub(crate) fn random_gp(rng: &mut ChaCha8Rng, n: usize, a: usize, e: usize) -> PredictiveGp {
        let support = DMatrix::from_fn(n, a, |_, _| rng.sample::<f64, _>(StandardNormal));
        let mut outputs = Vec::new();
        for _ in 0..e {
            let hyper = SeArdHyper {
                log_lengthscales: DVector::from_fn(a, |_, _| {
                    0.3 * rng.sample::<f64, _>(StandardNormal) + 0.2
                }),
                log_signal_std: 0.3 * rng.sample::<f64, _>(StandardNormal),
                log_noise_std: -2.0,
            };
            let w = random_vector(rng, a, 1.0);
            let y = DVector::from_fn(n, |i, _| {
                (support.row(i) * &w)[0].sin() + 0.1 * i as f64 / n as f64
            });
            let ky =
                kernel(&support, &support, &hyper) + DMatrix::identity(n, n) * hyper.noise_var();
            let ch = ky.cholesky().expect("K_y is SPD");
            outputs.push(PredictiveOutput {
                beta: ch.solve(&y),
                inv_k: ch.inverse(),
                hyper,
            });
        }
        PredictiveGp { support, outputs }
    }

    /// k(x_i, y_j) for rows of x and y.
    pub(crate) fn kernel(x: &DMatrix<f64>, y: &DMatrix<f64>, h: &SeArdHyper) -> DMatrix<f64> {
        let il = h.inv_lengthscales_sq();
        DMatrix::from_fn(x.nrows(), y.nrows(), |i, j| {
            let mut d2 = 0.0;
            for d in 0..x.ncols() {
                let v = x[(i, d)] - y[(j, d)];
                d2 += v * v * il[d];
            }
            h.signal_var() * (-0.5 * d2).exp()
        })
    }

    /// Posterior mean and noise-free variance of every output at a point.
    fn predict(gp: &PredictiveGp, z: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = gp.n_support();
        let mut mean = Vec::new();
        let mut var = Vec::new();
        let mut k = DVector::zeros(n);
        for o in &gp.outputs {
            let il = o.hyper.inv_lengthscales_sq();
            for i in 0..n {
                let mut d2 = 0.0;
                for d in 0..z.len() {
                    let v = gp.support[(i, d)] - z[d];
                    d2 += v * v * il[d];
                }
                k[i] = o.hyper.signal_var() * (-0.5 * d2).exp();
            }
            mean.push(k.dot(&o.beta));
            var.push(o.hyper.signal_var() - (&o.inv_k * &k).dot(&k));
        }
        (mean, var)
    }

    /// Moments straight from MATH.md §2, with explicit inverses and
    /// determinants and a double loop for Q: the slow independent reference.
    fn naive_moments(
        gp: &PredictiveGp,
        var: OutputVariance,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Moments {
        let (n, a, e) = (gp.n_support(), gp.input_dim(), gp.output_dim());
        let id = DMatrix::<f64>::identity(a, a);
        let nu: Vec<DVector<f64>> = (0..n).map(|i| gp.support.row(i).transpose() - m).collect();
        let mut mean = DVector::zeros(e);
        let mut io = DMatrix::zeros(a, e);
        for (ia, o) in gp.outputs.iter().enumerate() {
            let lam = DMatrix::from_diagonal(&o.hyper.inv_lengthscales_sq().map(|v| 1.0 / v));
            let psi = (s + &lam).try_inverse().expect("invertible");
            let det = (s * lam.try_inverse().expect("diag") + &id).determinant();
            let mut w = DVector::zeros(a);
            for i in 0..n {
                let q = o.hyper.signal_var() / det.sqrt()
                    * (-0.5 * (nu[i].transpose() * &psi * &nu[i])[0]).exp();
                mean[ia] += o.beta[i] * q;
                w += &nu[i] * (o.beta[i] * q);
            }
            io.set_column(ia, &(&psi * w));
        }
        let mut cov = DMatrix::zeros(e, e);
        for ia in 0..e {
            for ib in 0..e {
                let (oa, ob) = (&gp.outputs[ia], &gp.outputs[ib]);
                let la = DMatrix::from_diagonal(&oa.hyper.inv_lengthscales_sq());
                let lb = DMatrix::from_diagonal(&ob.hyper.inv_lengthscales_sq());
                let r = s * (&la + &lb) + &id;
                let t = r.clone().try_inverse().expect("invertible") * s;
                let det = r.determinant();
                let mut qm = DMatrix::zeros(n, n);
                for i in 0..n {
                    for j in 0..n {
                        let ka = oa.hyper.signal_var()
                            * (-0.5 * (nu[i].transpose() * &la * &nu[i])[0]).exp();
                        let kb = ob.hyper.signal_var()
                            * (-0.5 * (nu[j].transpose() * &lb * &nu[j])[0]).exp();
                        let zeta = &la * &nu[i] + &lb * &nu[j];
                        qm[(i, j)] =
                            ka * kb / det.sqrt() * (0.5 * (zeta.transpose() * &t * &zeta)[0]).exp();
                    }
                }
                let mut v = (oa.beta.transpose() * &qm * &ob.beta)[0] - mean[ia] * mean[ib];
                if ia == ib && var == OutputVariance::WithModelVariance {
                    v += oa.hyper.signal_var() - (&oa.inv_k * &qm).trace();
                }
                cov[(ia, ib)] = v;
            }
        }
        Moments { mean, cov, io }
    }

    fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        crate::core::moments::testing::rel_err(a, b)
    }

    fn setup(
        seed: u64,
        n: usize,
        a: usize,
        e: usize,
        s_scale: f64,
    ) -> (PredictiveGp, DVector<f64>, DMatrix<f64>) {
        let mut r = rng(seed);
        let gp = random_gp(&mut r, n, a, e);
        let m = random_vector(&mut r, a, 0.5);
        let s = random_spd(&mut r, a, s_scale);
        (gp, m, s)
    }

    const CONFIGS: [(u64, usize, usize, usize); 2] = [(1, 20, 3, 2), (2, 30, 5, 4)];

    #[test]
    fn exp_fast_matches_std_exp() {
        // Reference: std's f64::exp; relative error below 4 ulp on [−700, 700].
        let mut worst: f64 = 0.0;
        for i in 0..200_001 {
            let x = -700.0 + 1400.0 * i as f64 / 200_000.0;
            let (f, r) = (exp_fast(x), x.exp());
            worst = worst.max(((f - r) / r).abs());
        }
        assert!(worst < 1e-15, "worst relative error {worst:e}");
        assert_eq!(exp_fast(-800.0), 0.0);
        assert_eq!(exp_fast(800.0), f64::INFINITY);
        assert!(exp_fast(f64::NAN).is_nan());
        assert_eq!(exp_fast(0.0), 1.0);
    }

    #[test]
    fn every_exp_pass_variant_matches_scalar_reference() {
        // Reference: P_ij = W_ij exp(g_ij + u_i + v_j) with std's exp, full
        // and lower-triangle modes, for the portable, AVX2 and AVX-512 builds
        // of the pass (whichever this CPU supports).
        let mut r = rng(9);
        let n = 37;
        let g0 = DMatrix::from_fn(n, n, |_, _| r.sample::<f64, _>(StandardNormal));
        let g0 = &g0 + g0.transpose();
        let u = random_vector(&mut r, n, 1.0);
        let ba = random_vector(&mut r, n, 1.0);
        let ik = random_spd(&mut r, n, 0.1);
        for (lower, bb) in [(false, random_vector(&mut r, n, 1.0)), (true, ba.clone())] {
            for inv_k in [None, Some((ik.as_slice(), 1.7))] {
                let v = if lower {
                    u.clone()
                } else {
                    random_vector(&mut r, n, 1.0)
                };
                let mut want = 0.0;
                for j in 0..n {
                    for i in 0..n {
                        let w = ba[i] * bb[j] - inv_k.map_or(0.0, |(k, c)| c * k[i + n * j]);
                        want += w * (g0[(i, j)] + u[i] + v[j]).exp();
                    }
                }
                let run = |f: &dyn Fn(&mut [f64]) -> f64| {
                    let mut g = g0.clone();
                    let sum = f(g.as_mut_slice());
                    assert!(
                        (sum - want).abs() < 1e-12 * want.abs().max(1.0),
                        "{sum} vs {want}"
                    );
                    for j in 0..n {
                        for i in if lower { j..n } else { 0..n } {
                            let w = ba[i] * bb[j] - inv_k.map_or(0.0, |(k, c)| c * k[i + n * j]);
                            let p = w * (g0[(i, j)] + u[i] + v[j]).exp();
                            assert!((g[(i, j)] - p).abs() < 1e-13 * p.abs().max(1.0));
                        }
                    }
                };
                let (us, vs, bas, bbs) = (u.as_slice(), v.as_slice(), ba.as_slice(), bb.as_slice());
                run(&|g| weighted_exp_body(g, n, us, vs, bas, bbs, inv_k, lower));
                run(&|g| weighted_exp(g, n, us, vs, bas, bbs, inv_k, lower));
                #[cfg(target_arch = "x86_64")]
                {
                    if std::arch::is_x86_feature_detected!("avx2") {
                        // SAFETY: AVX2 detected.
                        run(&|g| unsafe {
                            weighted_exp_avx2(g, n, us, vs, bas, bbs, inv_k, lower)
                        });
                    }
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: AVX-512F detected.
                        run(&|g| unsafe {
                            weighted_exp_avx512(g, n, us, vs, bas, bbs, inv_k, lower)
                        });
                    }
                }
            }
        }
    }

    #[test]
    fn fast_moments_equal_naive_double_loop() {
        // Reference: naive_moments (MATH.md §2 formulas, explicit inverses, double loop over Q).
        for (seed, n, a, e) in CONFIGS {
            let (gp, m, s) = setup(seed, n, a, e, 0.5);
            for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
                let fast = GpMoments::new(&gp, var).unwrap().moments(&m, &s).unwrap();
                let slow = naive_moments(&gp, var, &m, &s);
                assert!(
                    rel(
                        &DMatrix::from_column_slice(e, 1, fast.mean.as_slice()),
                        &DMatrix::from_column_slice(e, 1, slow.mean.as_slice())
                    ) < 1e-12
                );
                assert!(
                    rel(&fast.cov, &slow.cov) < 1e-11,
                    "S {} vs {}",
                    fast.cov,
                    slow.cov
                );
                assert!(rel(&fast.io, &slow.io) < 1e-11);
                let (jm, _) = GpMoments::new(&gp, var)
                    .unwrap()
                    .moments_with_jacobians(&m, &s)
                    .unwrap();
                assert_eq!(jm.cov, fast.cov, "Jacobian path gives the same moments");
            }
        }
    }

    #[test]
    fn input_jacobians_match_finite_differences() {
        // Reference: central finite differences (testing::check_input_jacobians).
        for (seed, n, a, e) in CONFIGS {
            let (gp, m, s) = setup(seed, n, a, e, 0.5);
            for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
                let block = GpMoments::new(&gp, var).unwrap();
                let worst = check_input_jacobians(&block, &m, &s, 1e-6);
                assert!(worst < 1e-6);
            }
        }
    }

    #[test]
    fn zero_input_variance_gives_deterministic_prediction() {
        // Reference: the GP posterior at z = m (MATH.md §1) and its gradient
        // (C = s⁻¹cov(z, f) → ∇μ(m) as s → 0).
        for (seed, n, a, e) in CONFIGS {
            let (gp, m, _) = setup(seed, n, a, e, 0.5);
            let s = DMatrix::identity(a, a) * 1e-12;
            let mm = GpMoments::new(&gp, OutputVariance::WithModelVariance)
                .unwrap()
                .moments(&m, &s)
                .unwrap();
            let (mean, var) = predict(&gp, m.as_slice());
            for ia in 0..e {
                assert!((mm.mean[ia] - mean[ia]).abs() < 1e-9);
                assert!(
                    (mm.cov[(ia, ia)] - var[ia]).abs() < 1e-9,
                    "{} vs {}",
                    mm.cov[(ia, ia)],
                    var[ia]
                );
                for ib in 0..e {
                    if ib != ia {
                        assert!(mm.cov[(ia, ib)].abs() < 1e-9);
                    }
                }
                // ∇μ_a(m) = Σ_i β_i k(x_i, m) Λ⁻¹(x_i − m).
                let o = &gp.outputs[ia];
                let il = o.hyper.inv_lengthscales_sq();
                let k = kernel(
                    &gp.support,
                    &DMatrix::from_row_slice(1, a, m.as_slice()),
                    &o.hyper,
                );
                for d in 0..a {
                    let g: f64 = (0..n)
                        .map(|i| o.beta[i] * k[(i, 0)] * il[d] * (gp.support[(i, d)] - m[d]))
                        .sum();
                    assert!((mm.io[(d, ia)] - g).abs() < 1e-8 * (1.0 + g.abs()));
                }
            }
            let det = GpMoments::new(&gp, OutputVariance::MeanOnly)
                .unwrap()
                .moments(&m, &s)
                .unwrap();
            assert!(
                det.cov.norm() < 1e-9,
                "the mean function alone has no spread at a point"
            );
        }
    }

    #[test]
    fn agrees_with_trained_gp_prediction_at_a_point() {
        // Reference: PredictiveGp::from_hyperparameters + predict (the gp
        // module's deterministic prediction, MATH.md §1) at s → 0.
        let mut r = rng(5);
        let own = random_gp(&mut r, 25, 4, 3);
        let hypers: Vec<_> = own.outputs.iter().map(|o| o.hyper.clone()).collect();
        let targets = DMatrix::from_fn(25, 3, |i, _| (i as f64 * 0.37).sin());
        let (gp, _) = PredictiveGp::from_hyperparameters(&own.support, &targets, &hypers).unwrap();
        let m = random_vector(&mut r, 4, 0.5);
        let s = DMatrix::identity(4, 4) * 1e-12;
        let mm = GpMoments::new(&gp, OutputVariance::WithModelVariance)
            .unwrap()
            .moments(&m, &s)
            .unwrap();
        let (mean, var) = gp
            .predict(&DMatrix::from_row_slice(1, 4, m.as_slice()))
            .unwrap();
        for a in 0..3 {
            assert!((mm.mean[a] - mean[(0, a)]).abs() < 1e-9);
            assert!((mm.cov[(a, a)] - var[(0, a)]).abs() < 1e-9);
        }
    }

    #[test]
    fn output_covariance_is_symmetric_psd() {
        // Invariant: S is a covariance matrix (symmetric, eigenvalues ≥ 0).
        for (seed, n, a, e) in CONFIGS {
            for scale in [0.01, 0.5, 3.0] {
                let (gp, m, s) = setup(seed + 10, n, a, e, scale);
                for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
                    let mm = GpMoments::new(&gp, var).unwrap().moments(&m, &s).unwrap();
                    assert_eq!(mm.cov, mm.cov.transpose());
                    let ev = mm.cov.clone().symmetric_eigen().eigenvalues;
                    assert!(ev.min() > -1e-12, "eigenvalues {ev}");
                }
            }
        }
    }

    #[test]
    fn moments_match_monte_carlo() {
        // Reference: 10⁵ samples z ~ N(m, s) pushed through the posterior
        // mean μ(z) with noise-free variance v(z) (independent outputs):
        // E f = E μ, cov f = cov μ + diag E v, cov(z, f) = cov(z, μ).
        // Each estimate is compared with 5 of its own standard errors
        // (estimated from the same samples), entry by entry.
        let samples = 100_000;
        for (seed, n, a, e) in CONFIGS {
            let (gp, m, s) = setup(seed + 20, n, a, e, 0.5);
            let mm = GpMoments::new(&gp, OutputVariance::WithModelVariance)
                .unwrap()
                .moments(&m, &s)
                .unwrap();
            let l = s.clone().cholesky().unwrap().l();
            let mut r = rng(seed + 100);
            let mut zs = Vec::with_capacity(samples);
            let mut fs = Vec::with_capacity(samples);
            let mut vs = Vec::with_capacity(samples);
            for _ in 0..samples {
                let z = &m + &l * random_vector(&mut r, a, 1.0);
                let (f, v) = predict(&gp, z.as_slice());
                zs.push(z);
                fs.push(f);
                vs.push(v);
            }
            let ns = samples as f64;
            let mean_se = |xs: &dyn Fn(usize) -> f64| {
                let mu = (0..samples).map(xs).sum::<f64>() / ns;
                let var = (0..samples).map(|k| (xs(k) - mu).powi(2)).sum::<f64>() / (ns - 1.0);
                (mu, (var / ns).sqrt())
            };
            let fbar: Vec<f64> = (0..e).map(|ia| mean_se(&|k| fs[k][ia]).0).collect();
            for ia in 0..e {
                let (mu, se) = mean_se(&|k| fs[k][ia]);
                assert!(
                    (mm.mean[ia] - mu).abs() < 5.0 * se,
                    "M_{ia}: {} vs {mu} ± {se}",
                    mm.mean[ia]
                );
                for ib in 0..e {
                    let ev = if ia == ib {
                        mean_se(&|k| vs[k][ia]).0
                    } else {
                        0.0
                    };
                    let (c, se) = mean_se(&|k| (fs[k][ia] - fbar[ia]) * (fs[k][ib] - fbar[ib]));
                    let (_, se_v) = if ia == ib {
                        mean_se(&|k| vs[k][ia])
                    } else {
                        (0.0, 0.0)
                    };
                    let tol = 5.0 * (se + se_v) + 1e-12;
                    assert!(
                        (mm.cov[(ia, ib)] - (c + ev)).abs() < tol,
                        "S_{ia}{ib}: {} vs {}",
                        mm.cov[(ia, ib)],
                        c + ev
                    );
                }
                // cov(z, f_a) = s C_a.
                let sc = &s * mm.io.column(ia);
                for d in 0..a {
                    let (c, se) = mean_se(&|k| (zs[k][d] - m[d]) * (fs[k][ia] - fbar[ia]));
                    assert!(
                        (sc[d] - c).abs() < 5.0 * se,
                        "cov(z_{d}, f_{ia}): {} vs {c} ± {se}",
                        sc[d]
                    );
                }
            }
        }
    }

    #[test]
    fn rejects_bad_inputs() {
        let (gp, m, s) = setup(3, 10, 3, 2, 0.5);
        let block = GpMoments::new(&gp, OutputVariance::WithModelVariance).unwrap();
        assert!(block.moments(&DVector::zeros(2), &s).is_err());
        let mut bad = s.clone();
        bad[(0, 0)] = f64::NAN;
        assert!(block.moments(&m, &bad).is_err());
        let mut broken = gp.clone();
        broken.outputs[0].beta = DVector::zeros(3);
        assert!(GpMoments::new(&broken, OutputVariance::MeanOnly).is_err());
    }
}
