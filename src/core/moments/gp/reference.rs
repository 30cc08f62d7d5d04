//! The previous implementation of [`super`]'s moment matching (before the
//! fused pair kernel), kept verbatim as a test-only reference: every
//! rewritten kernel is checked against it (`super::tests`). It materialises
//! the n × n matrix P = W ∘ Q per pair (one GEMM, an exp pass, a mirrored
//! triangle, row and column sums), forms the Jacobian contractions with
//! per-pair scalar loops and inverts A × A matrices through nalgebra's
//! Cholesky. Same formulas (MATH.md §2), same results up to round-off.

#![allow(clippy::needless_range_loop, dead_code)]

use nalgebra::{DMatrix, DVector};

use super::OutputVariance;
use crate::core::CoreError;
use crate::core::gp::PredictiveGp;
use crate::core::linalg::{gemm, view};
use crate::core::moments::{InputJacobians, Moments, check_input};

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

    let mut ws = Workspace::new(n, a_dim);
    let result = pair_loop(gp, variance, &parts, s, &mut ws, jac.as_mut());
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
