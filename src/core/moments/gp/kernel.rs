//! The fused pair kernel of exact moment matching and the vectorised
//! exponential it is built on (MATH.md §2).
//!
//! For one output pair (a, b) the kernel visits the n × n matrix
//! P_ij = W_ij exp(g_ij + u_i + v_j), g_ij = (A_a T)_i · b_j, W = w_a w_bᵀ − c K⁻¹,
//! column by column and chunk by chunk of [`LANES`] rows, and keeps nothing
//! of it: the exponent (one FMA per input dimension), the exponential, the
//! weight and every sum the caller needs are computed while the chunk is in
//! registers. Moments need only ΣP; the Jacobians also need the row sums
//! r = P1, the column sums c = Pᵀ1 and Y = Pᵀ A_a (n × A, row j = Σ_i P_ij a_i;
//! the columns of P are kept [`Y_BLOCK`] at a time, and their rows of Y
//! formed together, each chunk of A_a loaded once for the block).
//! For a = b (W and the exponent symmetric) only the lower triangle i ≥ j is
//! visited, and the caller recovers the full sums from the triangle's.
//!
//! Layout: the row-indexed inputs that are read in chunks (A_a T, A_a, u,
//! w_a, r) are columns of length `stride` ≥ n + [`LANES`], padded with
//! neutral values (u = −∞, everything else 0) so that a chunk may run past
//! row n without a scalar tail; K⁻¹ (the caller's n × n matrix) is copied
//! into a zero-padded chunk where a chunk crosses row n.
//!
//! Builds: the body is written once over the eight-lane vectors of
//! [`super::simd`] and compiled three times — for AVX-512F (+FMA), for
//! AVX2 + FMA, and portably — and chosen at run time ([`Isa::detect`]).
//! Results differ between builds only by rounding; a build is
//! deterministic.

#[cfg(target_arch = "x86_64")]
use super::simd::{Avx2, Avx512};
use super::simd::{Portable, Simd8};

/// Rows per chunk: one AVX-512 register, two AVX2 registers.
pub(crate) const LANES: usize = 8;

/// The column length of row-indexed kernel buffers for n rows.
pub(crate) fn padded_len(n: usize) -> usize {
    (n + LANES).next_multiple_of(LANES)
}

/// Which build of the kernels runs (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Isa {
    /// The best build this CPU supports.
    pub(crate) fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2Fma;
            }
        }
        Isa::Portable
    }

    /// Every build this CPU can run (for tests).
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Isa> {
        let mut v = vec![Isa::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                v.push(Isa::Avx2Fma);
            }
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("fma")
            {
                v.push(Isa::Avx512);
            }
        }
        v
    }
}

/// exp(x) for one value, portable build (the scalar form of the kernels'
/// exponential).
#[cfg(test)]
pub(crate) fn exp_fast(x: f64) -> f64 {
    super::simd::exp_scalar(x)
}

/// Replaces every x by exp(x) (the kernels' exponential over a slice, in
/// the best build this CPU supports; see [`super::simd`] for its accuracy).
pub fn exp_in_place(xs: &mut [f64]) {
    exp_in_place_with(Isa::detect(), xs)
}

pub(crate) fn exp_in_place_with(isa: Isa, xs: &mut [f64]) {
    match isa {
        // SAFETY: the portable build runs anywhere.
        Isa::Portable => unsafe { exp_body(Portable, xs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Isa::Avx2Fma` is only constructed after detecting AVX2 and FMA.
        Isa::Avx2Fma => unsafe { exp_avx2(xs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Isa::Avx512` is only constructed after detecting AVX-512F and FMA.
        Isa::Avx512 => unsafe { exp_avx512(xs) },
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn exp_avx512(xs: &mut [f64]) {
    // SAFETY: this function is compiled for and only called with AVX-512F.
    unsafe { exp_body(Avx512, xs) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_avx2(xs: &mut [f64]) {
    // SAFETY: this function is compiled for and only called with AVX2 + FMA.
    unsafe { exp_body(Avx2, xs) }
}

/// # Safety
/// The CPU must have `S`'s instructions.
#[inline(always)]
unsafe fn exp_body<S: Simd8>(simd: S, xs: &mut [f64]) {
    let mut chunks = xs.chunks_exact_mut(LANES);
    for ch in &mut chunks {
        let ch: &mut [f64; LANES] = ch.try_into().expect("chunk of LANES");
        // SAFETY: the caller guarantees S's instructions.
        unsafe {
            let v = simd.exp(simd.load(ch));
            simd.store(ch, v);
        }
    }
    let rest = chunks.into_remainder();
    if !rest.is_empty() {
        let mut t = [0.0; LANES];
        t[..rest.len()].copy_from_slice(rest);
        // SAFETY: as above.
        unsafe {
            let v = simd.exp(simd.load(&t));
            simd.store(&mut t, v);
        }
        let len = rest.len();
        rest.copy_from_slice(&t[..len]);
    }
}

/// The inputs of one pair (see the module doc for the padding).
pub(crate) struct PairInputs<'a> {
    /// n.
    pub n: usize,
    /// Column length of the padded buffers (≥ n + [`LANES`]).
    pub stride: usize,
    /// A.
    pub a_dim: usize,
    /// A_a T (stride × A, column-major; rows ≥ n zero).
    pub at: &'a [f64],
    /// B_b (n × A, column-major, leading dimension `ldb` ≥ n): b_j = row j.
    pub b: &'a [f64],
    pub ldb: usize,
    /// u (stride; rows ≥ n −∞).
    pub u: &'a [f64],
    /// v (n).
    pub v: &'a [f64],
    /// w_a (stride; rows ≥ n zero).
    pub wa: &'a [f64],
    /// w_b (n).
    pub wb: &'a [f64],
    /// (K⁻¹ (n × n, column-major), c): W −= c K⁻¹.
    pub inv_k: Option<(&'a [f64], f64)>,
    /// a = b: visit i ≥ j only.
    pub lower: bool,
}

/// What the Jacobians need from a pair (sums over the visited entries:
/// the lower triangle including the diagonal when `lower`).
pub(crate) struct PairSums<'a> {
    /// A_a (stride × A, column-major; rows ≥ n zero).
    pub aa: &'a [f64],
    /// w_a ∘ A_a, rows scaled by w_a (same layout).
    pub waa: &'a [f64],
    /// Row sums (stride; must be zero on entry).
    pub r: &'a mut [f64],
    /// Column sums (n).
    pub c: &'a mut [f64],
    /// Y (n × A, column-major, leading dimension `ldy` ≥ n):
    /// Y_jd = Σ_i P_ij (A_a)_id (rows ≥ n not written).
    pub y: &'a mut [f64],
    pub ldy: usize,
    /// P_jj (n; written when `lower`).
    pub diag: &'a mut [f64],
    /// [`Y_BLOCK`] columns of P (stride each, scratch).
    pub pcol: &'a mut [f64],
}

/// Columns of P per pass of the Y = Pᵀ A_a product: each chunk of A_a is
/// loaded once for this many columns (one FMA each), and their sums are
/// reduced together ([`super::simd::Simd8::sum4`]).
pub(crate) const Y_BLOCK: usize = 4;

/// Runs the pair kernel in build `isa`; returns ΣP over all n² entries
/// (for `lower`, Σ_j (2 c_j − P_jj), i.e. the full symmetric sum) and fills
/// `sums` if given. `bj` is scratch of length ≥ A.
pub(crate) fn pair_kernel(
    isa: Isa,
    inp: &PairInputs<'_>,
    bj: &mut [f64],
    sums: Option<&mut PairSums<'_>>,
) -> f64 {
    check_shapes(inp, bj, sums.as_deref());
    let bj = &mut bj[..inp.a_dim];
    match isa {
        // SAFETY: the portable build runs anywhere.
        Isa::Portable => unsafe { pair_body(Portable, inp, bj, sums) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Isa::Avx2Fma` is only constructed after detecting AVX2 and FMA.
        Isa::Avx2Fma => unsafe { pair_avx2(inp, bj, sums) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Isa::Avx512` is only constructed after detecting AVX-512F and FMA.
        Isa::Avx512 => unsafe { pair_avx512(inp, bj, sums) },
    }
}

/// The slice lengths every chunk access relies on (checked once per pair).
fn check_shapes(inp: &PairInputs<'_>, bj: &[f64], sums: Option<&PairSums<'_>>) {
    let (n, st, a) = (inp.n, inp.stride, inp.a_dim);
    assert!(st >= n + LANES, "kernel stride too short");
    assert!(inp.at.len() >= st * a && inp.ldb >= n);
    assert!(a == 0 || inp.b.len() >= inp.ldb * (a - 1) + n);
    assert!(inp.u.len() >= st && inp.wa.len() >= st);
    assert!(inp.v.len() >= n && inp.wb.len() >= n && bj.len() >= a);
    if let Some((k, _)) = inp.inv_k {
        assert!(k.len() >= n * n);
    }
    if let Some(s) = sums {
        assert!(s.aa.len() >= st * a && s.waa.len() >= st * a);
        assert!(s.r.len() >= st && s.pcol.len() >= st * Y_BLOCK);
        assert!(s.c.len() >= n && s.diag.len() >= n && s.ldy >= n);
        assert!(a == 0 || s.y.len() >= s.ldy * (a - 1) + n);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn pair_avx512(
    inp: &PairInputs<'_>,
    bj: &mut [f64],
    sums: Option<&mut PairSums<'_>>,
) -> f64 {
    // SAFETY: this function is compiled for and only called with AVX-512F.
    unsafe { pair_body(Avx512, inp, bj, sums) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pair_avx2(inp: &PairInputs<'_>, bj: &mut [f64], sums: Option<&mut PairSums<'_>>) -> f64 {
    // SAFETY: this function is compiled for and only called with AVX2 + FMA.
    unsafe { pair_body(Avx2, inp, bj, sums) }
}

/// # Safety
/// The CPU must have `S`'s instructions.
#[inline(always)]
unsafe fn pair_body<S: Simd8>(
    simd: S,
    inp: &PairInputs<'_>,
    bj: &mut [f64],
    sums: Option<&mut PairSums<'_>>,
) -> f64 {
    // SAFETY (all four): the caller guarantees S's instructions.
    unsafe {
        match (sums, inp.inv_k.is_some()) {
            (None, false) => columns::<S, false, false>(simd, inp, bj, None),
            (None, true) => columns::<S, false, true>(simd, inp, bj, None),
            (Some(s), false) => columns::<S, true, false>(simd, inp, bj, Some(s)),
            (Some(s), true) => columns::<S, true, true>(simd, inp, bj, Some(s)),
        }
    }
}

/// The slices [`columns`] writes: A_a or w_a ∘ A_a, r, c, Y, P_jj, one column.
type KernelSlices<'a> = (
    &'a [f64],
    &'a mut [f64],
    &'a mut [f64],
    &'a mut [f64],
    &'a mut [f64],
    &'a mut [f64],
);

/// The column loop: JAC collects the Jacobian sums, WK subtracts c K⁻¹.
///
/// Without K⁻¹ the weight factorises, P_ij = w_ai w_bj e_ij, and w_bj
/// leaves the inner loop: the chunk accumulates Σ_i w_ai e_ij (one FMA),
/// r_i as Σ_j w_bj e_ij (scaled by w_ai after the last column), and the
/// column copy holds e_ij, so Y_j = w_bj Σ_i e_ij (w_a ∘ A_a)_i. With K⁻¹
/// the weight is formed per entry.
///
/// Memory is read through raw pointers at offsets that [`check_shapes`]
/// has bounded (every chunk of rows i..i + 8 has i < n ≤ stride − 8, every
/// column offset d·stride + i + 8 ≤ A·stride): bounds checks in the inner
/// loop cost more than the FMAs they guard (measured: the A-term dot
/// product ran at 8 instructions per FMA with them).
///
/// # Safety
/// The CPU must have `S`'s instructions, and the slices must satisfy
/// [`check_shapes`].
#[inline(always)]
unsafe fn columns<S: Simd8, const JAC: bool, const WK: bool>(
    simd: S,
    inp: &PairInputs<'_>,
    bj: &mut [f64],
    sums: Option<&mut PairSums<'_>>,
) -> f64 {
    let (n, st) = (inp.n, inp.stride);
    let (ik, kscale) = inp.inv_k.unwrap_or((&[], 0.0));
    let ldy = sums.as_ref().map_or(0, |s| s.ldy);
    let (aa, r, c, y, diag, pcol): KernelSlices<'_> = match sums {
        Some(s) => (
            if WK { s.aa } else { s.waa },
            &mut *s.r,
            &mut *s.c,
            &mut *s.y,
            &mut *s.diag,
            &mut *s.pcol,
        ),
        None => (&[], &mut [], &mut [], &mut [], &mut [], &mut []),
    };
    let (at, u, wa) = (inp.at.as_ptr(), inp.u.as_ptr(), inp.wa.as_ptr());
    let (rp, pp) = (r.as_mut_ptr(), pcol.as_mut_ptr());
    let a_dim = bj.len();
    let mut total = 0.0;
    // SAFETY (every vector operation and pointer offset below): the caller
    // guarantees S's instructions and the shapes of `check_shapes`, which
    // bound every offset as stated in the doc comment.
    unsafe {
        let neg_k = simd.splat(-kscale);
        for j in 0..n {
            let start = if inp.lower { j } else { 0 };
            // Column j's place in the block of Y_BLOCK columns whose Y rows
            // are formed together: rows from the block's first visited row
            // `start0` (the rows between it and `start` zero in lower mode).
            let blk = j % Y_BLOCK;
            let j0 = j - blk;
            let start0 = if inp.lower { j0 } else { 0 };
            if JAC {
                for o in 0..start - start0 {
                    *pp.add(blk * st + o) = 0.0;
                }
            }
            // b_j (offsets j + ldb·d < ldb·(A − 1) + n, checked).
            let bcol = inp.b.as_ptr().add(j);
            for (d, b) in bj.iter_mut().enumerate() {
                *b = *bcol.add(inp.ldb * d);
            }
            let wb_j = inp.wb[j];
            let col = Column {
                at,
                u,
                bj: bj.as_ptr(),
                a_dim,
                stride: st,
                vj: simd.splat(inp.v[j]),
            };
            let wbj = simd.splat(wb_j);
            let ikp = if WK {
                ik.as_ptr().add(j * n)
            } else {
                ik.as_ptr()
            };
            let mut acc = simd.splat(0.0);
            let mut first = 0.0;
            let mut i = start;
            while i < n {
                // Two chunks at once where two remain: they share the
                // broadcasts of b_j (the same FMA chains per chunk as one
                // at a time, so the same values).
                let two = i + LANES < n;
                let (e0, e1) = if two {
                    let (g0, g1) = exponent2(simd, &col, i);
                    (simd.exp_finite(g0), simd.exp_finite(g1))
                } else {
                    let e = simd.exp_finite(exponent(simd, &col, i));
                    (e, e)
                };
                for (k, e) in [(0, e0), (1, e1)] {
                    if k == 1 && !two {
                        break;
                    }
                    let i = i + k * LANES;
                    let (p, acc_new) = if WK {
                        let w = weight_chunk(simd, ikp, wa, wbj, neg_k, n, i);
                        (simd.mul(w, e), simd.fma(w, e, acc))
                    } else {
                        let wav = simd.load_ptr(wa.add(i));
                        (e, simd.fma(wav, e, acc))
                    };
                    acc = acc_new;
                    if i == start {
                        // Lane 0 of the first chunk is P_jj in lower mode.
                        let mut t = [0.0; LANES];
                        if WK {
                            simd.store(&mut t, p);
                            first = t[0];
                        } else {
                            simd.store(&mut t, simd.mul(simd.load_ptr(wa.add(i)), e));
                            first = wb_j * t[0];
                        }
                    }
                    if JAC {
                        let ri = if WK {
                            simd.add(simd.load_ptr(rp.add(i)), p)
                        } else {
                            simd.fma(p, wbj, simd.load_ptr(rp.add(i)))
                        };
                        simd.store_ptr(rp.add(i), ri);
                        simd.store_ptr(pp.add(blk * st + (i - start0)), p);
                    }
                }
                i += if two { 2 * LANES } else { LANES };
            }
            let cj = if WK {
                simd.sum(acc)
            } else {
                wb_j * simd.sum(acc)
            };
            total += if inp.lower { 2.0 * cj - first } else { cj };
            if JAC {
                c[j] = cj;
                diag[j] = first;
                if blk + 1 == Y_BLOCK || j + 1 == n {
                    let yb = YBlock {
                        j0,
                        nb: blk + 1,
                        start0,
                        ldy,
                    };
                    y_block::<S, WK>(simd, pp, aa, y, inp.wb, n, st, a_dim, yb);
                }
            }
        }
        if JAC && !WK {
            // r_i = w_ai Σ_j w_bj e_ij; the padding rows back to zero (their
            // e_ij is exp_finite(−∞), which may be a tiny positive number).
            for (ri, &w) in r[..n].iter_mut().zip(&inp.wa[..n]) {
                *ri *= w;
            }
            r[n..].fill(0.0);
        }
    }
    total
}

/// Where [`y_block`]'s columns are: the first j0, how many (nb), the
/// first visited row of the block (start0) and Y's leading dimension.
#[derive(Clone, Copy)]
struct YBlock {
    j0: usize,
    nb: usize,
    start0: usize,
    ldy: usize,
}

/// Y_jd = Σ_i P_ij a_id for the `nb` ≤ [`Y_BLOCK`] columns j0 .. j0 + nb
/// stored in `pp` (column j0 + k at `pp + k·stride`, its row i at offset
/// i − start0): one load of each chunk of A_a's column d for the whole
/// block, one FMA per column, the block's sums reduced together. Rows
/// past a column's visited ones are either zero (lower mode, above the
/// diagonal) or padding rows ≥ n, where A_a (and w_a ∘ A_a) is zero.
/// Without K⁻¹ the column holds e_ij and A_a is w_a ∘ A_a:
/// Y_j = w_bj Σ_i e_ij (w_a a)_i.
///
/// # Safety
/// As [`columns`]; j0 + nb ≤ n, `pp` holds [`Y_BLOCK`] columns of stride.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn y_block<S: Simd8, const WK: bool>(
    simd: S,
    pp: *const f64,
    aa: &[f64],
    y: &mut [f64],
    wb: &[f64],
    n: usize,
    st: usize,
    a_dim: usize,
    yb: YBlock,
) {
    let YBlock {
        j0,
        nb,
        start0,
        ldy,
    } = yb;
    // Chunks up to row start0 + len ≤ n + LANES − 1 < stride: within A_a's
    // padded columns and the pcol columns.
    let len = (n - start0).next_multiple_of(LANES);
    // SAFETY: offsets as stated above and in `columns`.
    unsafe {
        let ap = aa.as_ptr();
        for d in 0..a_dim {
            let base = ap.add(d * st + start0);
            let mut acc = [simd.splat(0.0); Y_BLOCK];
            let mut o = 0;
            while o < len {
                let av = simd.load_ptr(base.add(o));
                for (k, acc) in acc.iter_mut().enumerate() {
                    *acc = simd.fma(simd.load_ptr(pp.add(k * st + o)), av, *acc);
                }
                o += LANES;
            }
            let sums = simd.sum4(acc);
            let yd = &mut y[d * ldy + j0..d * ldy + j0 + nb];
            for (k, yv) in yd.iter_mut().enumerate() {
                *yv = if WK { sums[k] } else { wb[j0 + k] * sums[k] };
            }
        }
    }
}

/// What the chunks of one column share (pointers as in [`columns`]).
struct Column<S: Simd8> {
    at: *const f64,
    u: *const f64,
    bj: *const f64,
    a_dim: usize,
    stride: usize,
    vj: S::V,
}

/// The exponent g_ij + u_i + v_j on rows i..i + 8 of the column (a helper,
/// not a closure: closures do not inherit the target features of the
/// function they are written in, so their vector operations would not be
/// inlined), in two FMA chains.
///
/// # Safety
/// As [`columns`]; i < n.
#[inline(always)]
unsafe fn exponent<S: Simd8>(simd: S, c: &Column<S>, i: usize) -> S::V {
    // SAFETY: offsets bounded as in `columns`.
    unsafe {
        let (at, st, bj) = (c.at.add(i), c.stride, c.bj);
        let mut g0 = simd.load_ptr(c.u.add(i));
        let mut g1 = c.vj;
        let mut d = 0;
        while d + 1 < c.a_dim {
            g0 = simd.fma(simd.load_ptr(at.add(d * st)), simd.splat(*bj.add(d)), g0);
            g1 = simd.fma(
                simd.load_ptr(at.add((d + 1) * st)),
                simd.splat(*bj.add(d + 1)),
                g1,
            );
            d += 2;
        }
        if d < c.a_dim {
            g0 = simd.fma(simd.load_ptr(at.add(d * st)), simd.splat(*bj.add(d)), g0);
        }
        simd.add(g0, g1)
    }
}

/// [`exponent`] on rows i..i + 8 and i + 8..i + 16 (i + 8 < n), each
/// chunk by the same two FMA chains, one broadcast of b_jd for both.
///
/// # Safety
/// As [`columns`]; i + 8 < n.
#[inline(always)]
unsafe fn exponent2<S: Simd8>(simd: S, c: &Column<S>, i: usize) -> (S::V, S::V) {
    // SAFETY: offsets bounded as in `columns` (both chunks start below n).
    unsafe {
        let (at, st, bj) = (c.at.add(i), c.stride, c.bj);
        let (mut g0, mut h0) = (simd.load_ptr(c.u.add(i)), simd.load_ptr(c.u.add(i + LANES)));
        let (mut g1, mut h1) = (c.vj, c.vj);
        let mut d = 0;
        while d + 1 < c.a_dim {
            let (b0, b1) = (simd.splat(*bj.add(d)), simd.splat(*bj.add(d + 1)));
            let (p0, p1) = (at.add(d * st), at.add((d + 1) * st));
            g0 = simd.fma(simd.load_ptr(p0), b0, g0);
            h0 = simd.fma(simd.load_ptr(p0.add(LANES)), b0, h0);
            g1 = simd.fma(simd.load_ptr(p1), b1, g1);
            h1 = simd.fma(simd.load_ptr(p1.add(LANES)), b1, h1);
            d += 2;
        }
        if d < c.a_dim {
            let (b0, p0) = (simd.splat(*bj.add(d)), at.add(d * st));
            g0 = simd.fma(simd.load_ptr(p0), b0, g0);
            h0 = simd.fma(simd.load_ptr(p0.add(LANES)), b0, h0);
        }
        (simd.add(g0, g1), simd.add(h0, h1))
    }
}

/// w_ai w_bj − c K⁻¹_ij on rows i..i + 8 (K⁻¹'s column from `ik`, copied
/// into a zero-padded chunk where it ends).
///
/// # Safety
/// As [`columns`]; i < n.
#[inline(always)]
unsafe fn weight_chunk<S: Simd8>(
    simd: S,
    ik: *const f64,
    wa: *const f64,
    wbj: S::V,
    neg_k: S::V,
    n: usize,
    i: usize,
) -> S::V {
    // SAFETY: offsets bounded as in `columns`.
    unsafe {
        let kk = if i + LANES <= n {
            simd.load_ptr(ik.add(i))
        } else {
            let mut t = [0.0; LANES];
            std::ptr::copy_nonoverlapping(ik.add(i), t.as_mut_ptr(), n - i);
            simd.load(&t)
        };
        simd.fma(simd.load_ptr(wa.add(i)), wbj, simd.mul(neg_k, kk))
    }
}
