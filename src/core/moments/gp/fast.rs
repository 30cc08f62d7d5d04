//! The small products of the Jacobian paths (Aᵀ B, Aᵀ diag(w) A, Aᵀ x
//! with n-long columns, A × A at the end of a pair), vectorised over the
//! summation index with FMA.
//!
//! Unlike [`super::exact`] these do not replay nalgebra's summation order:
//! each entry is an eight-lane FMA chain over rows in chunks of eight,
//! its lanes summed in a fixed order (four entries' lanes together,
//! [`super::simd::Simd8::sum4`]), then the last n mod 8 rows one by one
//! (FMA). A symmetric product (Aᵀ diag(w) A) computes each entry k ≤ l
//! once and mirrors it, so the result is exactly symmetric. Results
//! differ from the plain products by rounding only (tested against
//! nalgebra to 1e-14 relative).
//!
//! Every operand is column-major with a leading dimension ≥ its rows.

#[cfg(target_arch = "x86_64")]
use super::simd::{Avx2, Avx512};
use super::simd::{Portable, Simd8};

use super::kernel::{Isa, LANES};

/// A column-major operand: its data, leading dimension and column count.
#[derive(Clone, Copy)]
pub(crate) struct Cols<'a> {
    pub data: &'a [f64],
    pub ld: usize,
    pub cols: usize,
}

impl<'a> Cols<'a> {
    pub(crate) fn new(data: &'a [f64], ld: usize, cols: usize) -> Self {
        assert!(cols == 0 || data.len() >= ld * (cols - 1));
        Self { data, ld, cols }
    }

    /// A whole nalgebra matrix.
    pub(crate) fn of(m: &'a nalgebra::DMatrix<f64>) -> Self {
        Self::new(m.as_slice(), m.nrows(), m.ncols())
    }

    fn col(&self, k: usize, n: usize) -> &'a [f64] {
        &self.data[self.ld * k..self.ld * k + n]
    }
}

macro_rules! dispatch {
    ($isa:expr, $body:ident ( $($arg:expr),* )) => {{
        match $isa {
            // SAFETY: the portable build runs anywhere.
            Isa::Portable => unsafe { $body(Portable, $($arg),*) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa::Avx2Fma` is only constructed after detecting AVX2 and FMA.
            Isa::Avx2Fma => unsafe { avx2::$body($($arg),*) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa::Avx512` is only constructed after detecting AVX-512F and FMA.
            Isa::Avx512 => unsafe { avx512::$body($($arg),*) },
        }
    }};
}

/// out (p × q, leading dimension p) = α Aᵀ B over the first n rows of
/// A (p columns) and B (q columns).
pub(crate) fn atb(isa: Isa, n: usize, a: Cols<'_>, b: Cols<'_>, alpha: f64, out: &mut [f64]) {
    let (p, q) = (a.cols, b.cols);
    assert!(out.len() >= p * q && a.ld >= n && b.ld >= n);
    assert!(
        (p == 0 || a.data.len() >= a.ld * (p - 1) + n)
            && (q == 0 || b.data.len() >= b.ld * (q - 1) + n)
    );
    dispatch!(isa, atb_body(n, a, b, alpha, out))
}

/// out (p × p, leading dimension p) = α Aᵀ diag(w) A over the first n
/// rows (`w`: n), entries k ≤ l computed once and mirrored.
pub(crate) fn atwa(isa: Isa, n: usize, w: &[f64], a: Cols<'_>, alpha: f64, out: &mut [f64]) {
    let p = a.cols;
    assert!(out.len() >= p * p && a.ld >= n && w.len() >= n);
    assert!(p == 0 || a.data.len() >= a.ld * (p - 1) + n);
    dispatch!(isa, atwa_body(n, w, a, alpha, out))
}

/// y (p) = α Aᵀ x + β y over the first n rows (`x`: n).
pub(crate) fn atx(
    isa: Isa,
    n: usize,
    a: Cols<'_>,
    x: &[f64],
    alpha: f64,
    beta: f64,
    y: &mut [f64],
) {
    let p = a.cols;
    assert!(y.len() >= p && a.ld >= n && x.len() >= n);
    assert!(p == 0 || a.data.len() >= a.ld * (p - 1) + n);
    dispatch!(isa, atx_body(n, a, x, alpha, beta, y))
}

/// X = S L⁻ᵀ over `len` rows (row i of X solves L x_i = s_i) for a
/// lower-triangular L (A × A, column-major, leading dimension A; its
/// strict upper triangle is not read), and q_i = |x_i|²: column k of X is
/// (S_k − Σ_{l<k} L_kl X_l) / L_kk, an FMA chain over l per chunk of
/// eight rows. `len` must be a multiple of [`LANES`]; S and X have
/// leading dimension `ld` ≥ len, `q` ≥ len entries.
#[allow(clippy::too_many_arguments)]
pub(crate) fn solve_rows(
    isa: Isa,
    len: usize,
    l: &[f64],
    a: usize,
    s: &[f64],
    ld: usize,
    x: &mut [f64],
    q: &mut [f64],
) {
    assert!(len.is_multiple_of(LANES) && ld >= len && l.len() >= a * a && q.len() >= len);
    assert!(a == 0 || (s.len() >= ld * (a - 1) + len && x.len() >= ld * (a - 1) + len));
    dispatch!(isa, solve_rows_body(len, l, a, s, ld, x, q))
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn solve_rows_body(
        len: usize,
        l: &[f64],
        a: usize,
        s: &[f64],
        ld: usize,
        x: &mut [f64],
        q: &mut [f64],
    ) {
        // SAFETY: compiled for and only called with AVX2 + FMA.
        unsafe { super::solve_rows_body(Avx2, len, l, a, s, ld, x, q) }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn atb_body(n: usize, a: Cols<'_>, b: Cols<'_>, alpha: f64, out: &mut [f64]) {
        // SAFETY: compiled for and only called with AVX2 + FMA.
        unsafe { super::atb_body(Avx2, n, a, b, alpha, out) }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn atwa_body(n: usize, w: &[f64], a: Cols<'_>, alpha: f64, out: &mut [f64]) {
        // SAFETY: as above.
        unsafe { super::atwa_body(Avx2, n, w, a, alpha, out) }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn atx_body(
        n: usize,
        a: Cols<'_>,
        x: &[f64],
        alpha: f64,
        beta: f64,
        y: &mut [f64],
    ) {
        // SAFETY: as above.
        unsafe { super::atx_body(Avx2, n, a, x, alpha, beta, y) }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;

    #[target_feature(enable = "avx512f,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn solve_rows_body(
        len: usize,
        l: &[f64],
        a: usize,
        s: &[f64],
        ld: usize,
        x: &mut [f64],
        q: &mut [f64],
    ) {
        // SAFETY: compiled for and only called with AVX-512F + FMA.
        unsafe { super::solve_rows_body(Avx512, len, l, a, s, ld, x, q) }
    }

    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn atb_body(n: usize, a: Cols<'_>, b: Cols<'_>, alpha: f64, out: &mut [f64]) {
        // SAFETY: compiled for and only called with AVX-512F + FMA.
        unsafe { super::atb_body(Avx512, n, a, b, alpha, out) }
    }

    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn atwa_body(n: usize, w: &[f64], a: Cols<'_>, alpha: f64, out: &mut [f64]) {
        // SAFETY: as above.
        unsafe { super::atwa_body(Avx512, n, w, a, alpha, out) }
    }

    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn atx_body(
        n: usize,
        a: Cols<'_>,
        x: &[f64],
        alpha: f64,
        beta: f64,
        y: &mut [f64],
    ) {
        // SAFETY: as above.
        unsafe { super::atx_body(Avx512, n, a, x, alpha, beta, y) }
    }
}

/// Up to four dot products of x (optionally weighted by w) with columns
/// `ys`, over n rows: eight-lane FMA chains, lanes summed, then the tail.
///
/// # Safety
/// The CPU must have `S`'s instructions; every slice has ≥ n entries.
#[inline(always)]
unsafe fn dots4<S: Simd8, const K: usize, const W: bool>(
    simd: S,
    n: usize,
    w: &[f64],
    x: &[f64],
    ys: [&[f64]; K],
) -> [f64; K] {
    let body = n - n % LANES;
    // SAFETY: every offset i + 8 ≤ body ≤ n, within the slices (≥ n).
    unsafe {
        let mut acc = [simd.splat(0.0); K];
        let mut i = 0;
        while i < body {
            let xv = if W {
                simd.mul(
                    simd.load_ptr(w.as_ptr().add(i)),
                    simd.load_ptr(x.as_ptr().add(i)),
                )
            } else {
                simd.load_ptr(x.as_ptr().add(i))
            };
            for (acc, y) in acc.iter_mut().zip(&ys) {
                *acc = simd.fma(xv, simd.load_ptr(y.as_ptr().add(i)), *acc);
            }
            i += LANES;
        }
        let mut out = [0.0; K];
        if let Ok(four) = <[S::V; 4]>::try_from(&acc[..]) {
            // The four lane sums reduced together.
            out.copy_from_slice(&simd.sum4(four));
        } else {
            for (o, acc) in out.iter_mut().zip(&acc) {
                *o = simd.sum(*acc);
            }
        }
        for (o, y) in out.iter_mut().zip(&ys) {
            let mut s = *o;
            for r in body..n {
                let xr = if W { w[r] * x[r] } else { x[r] };
                s = xr.mul_add(y[r], s);
            }
            *o = s;
        }
        out
    }
}

/// # Safety
/// The CPU must have `S`'s instructions; shapes as [`atb`] checks.
#[inline(always)]
unsafe fn atb_body<S: Simd8>(
    simd: S,
    n: usize,
    a: Cols<'_>,
    b: Cols<'_>,
    alpha: f64,
    out: &mut [f64],
) {
    let (p, q) = (a.cols, b.cols);
    for k in 0..p {
        let x = a.col(k, n);
        let mut l = 0;
        while l + 4 <= q {
            let ys = [
                b.col(l, n),
                b.col(l + 1, n),
                b.col(l + 2, n),
                b.col(l + 3, n),
            ];
            // SAFETY: the caller guarantees S; columns have n entries.
            let d = unsafe { dots4::<S, 4, false>(simd, n, &[], x, ys) };
            for (t, v) in d.iter().enumerate() {
                out[k + p * (l + t)] = alpha * v;
            }
            l += 4;
        }
        while l < q {
            // SAFETY: as above.
            let d = unsafe { dots4::<S, 1, false>(simd, n, &[], x, [b.col(l, n)]) };
            out[k + p * l] = alpha * d[0];
            l += 1;
        }
    }
}

/// # Safety
/// The CPU must have `S`'s instructions; shapes as [`atwa`] checks.
#[inline(always)]
unsafe fn atwa_body<S: Simd8>(
    simd: S,
    n: usize,
    w: &[f64],
    a: Cols<'_>,
    alpha: f64,
    out: &mut [f64],
) {
    let p = a.cols;
    for k in 0..p {
        let x = a.col(k, n);
        let mut l = k;
        while l + 4 <= p {
            let ys = [
                a.col(l, n),
                a.col(l + 1, n),
                a.col(l + 2, n),
                a.col(l + 3, n),
            ];
            // SAFETY: the caller guarantees S; columns have n entries.
            let d = unsafe { dots4::<S, 4, true>(simd, n, w, x, ys) };
            for (t, v) in d.iter().enumerate() {
                out[k + p * (l + t)] = alpha * v;
                out[l + t + p * k] = alpha * v;
            }
            l += 4;
        }
        while l < p {
            // SAFETY: as above.
            let d = unsafe { dots4::<S, 1, true>(simd, n, w, x, [a.col(l, n)]) };
            out[k + p * l] = alpha * d[0];
            out[l + p * k] = alpha * d[0];
            l += 1;
        }
    }
}

/// # Safety
/// The CPU must have `S`'s instructions; shapes as [`atx`] checks.
#[inline(always)]
unsafe fn atx_body<S: Simd8>(
    simd: S,
    n: usize,
    a: Cols<'_>,
    x: &[f64],
    alpha: f64,
    beta: f64,
    y: &mut [f64],
) {
    let p = a.cols;
    let x = &x[..n];
    let mut k = 0;
    let upd = |y: &mut f64, d: f64| {
        *y = if beta == 0.0 {
            alpha * d
        } else {
            alpha * d + beta * *y
        };
    };
    while k + 4 <= p {
        let ys = [
            a.col(k, n),
            a.col(k + 1, n),
            a.col(k + 2, n),
            a.col(k + 3, n),
        ];
        // SAFETY: the caller guarantees S; columns have n entries.
        let d = unsafe { dots4::<S, 4, false>(simd, n, &[], x, ys) };
        for (t, v) in d.iter().enumerate() {
            upd(&mut y[k + t], *v);
        }
        k += 4;
    }
    while k < p {
        // SAFETY: as above.
        let d = unsafe { dots4::<S, 1, false>(simd, n, &[], x, [a.col(k, n)]) };
        upd(&mut y[k], d[0]);
        k += 1;
    }
}

/// A solved chunk of column k of [`solve_rows`]' X at row offset `o`:
/// X_ok = v / L_kk (`inv` = 1 / L_kk) and q_o = X_ok² (`first`, k = 0)
/// or q_o + X_ok², shared by the two-chunk pass and its one-chunk tail.
///
/// # Safety
/// The CPU must have `S`'s instructions; `xk + o` and `q + o` must be
/// valid for eight reads and writes.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn finish_chunk<S: Simd8>(
    simd: S,
    inv: S::V,
    first: bool,
    xk: *mut f64,
    q: *mut f64,
    o: usize,
    v: S::V,
) {
    // SAFETY: the caller's guarantees.
    unsafe {
        let v = simd.mul(v, inv);
        simd.store_ptr(xk.add(o), v);
        let acc = if first {
            simd.mul(v, v)
        } else {
            simd.fma(v, v, simd.load_ptr(q.add(o)))
        };
        simd.store_ptr(q.add(o), acc);
    }
}

/// # Safety
/// The CPU must have `S`'s instructions; shapes as [`solve_rows`] checks.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn solve_rows_body<S: Simd8>(
    simd: S,
    len: usize,
    l: &[f64],
    a: usize,
    s: &[f64],
    ld: usize,
    x: &mut [f64],
    q: &mut [f64],
) {
    let (sp, xp, qp, lp) = (s.as_ptr(), x.as_mut_ptr(), q.as_mut_ptr(), l.as_ptr());
    // SAFETY: every offset is k·ld + i + 8 ≤ (A − 1)·ld + len (checked by
    // the caller) or i + 8 ≤ len ≤ q.len(), and k + A·j < A² ≤ l.len();
    // columns l < k of X are written before column k reads them.
    unsafe {
        for k in 0..a {
            let inv = simd.splat(1.0 / *lp.add(k + a * k));
            let xk = xp.add(k * ld);
            let mut i = 0;
            // Two chunks per pass where two remain (one broadcast of L_kj
            // for both; each chunk the same FMA chain as alone).
            while i + LANES < len {
                let mut v = simd.load_ptr(sp.add(k * ld + i));
                let mut w = simd.load_ptr(sp.add(k * ld + i + LANES));
                for j in 0..k {
                    let c = simd.splat(-*lp.add(k + a * j));
                    v = simd.fma(c, simd.load_ptr(xp.add(j * ld + i)), v);
                    w = simd.fma(c, simd.load_ptr(xp.add(j * ld + i + LANES)), w);
                }
                finish_chunk(simd, inv, k == 0, xk, qp, i, v);
                finish_chunk(simd, inv, k == 0, xk, qp, i + LANES, w);
                i += 2 * LANES;
            }
            if i < len {
                let mut v = simd.load_ptr(sp.add(k * ld + i));
                for j in 0..k {
                    let c = simd.splat(-*lp.add(k + a * j));
                    v = simd.fma(c, simd.load_ptr(xp.add(j * ld + i)), v);
                }
                finish_chunk(simd, inv, k == 0, xk, qp, i, v);
            }
        }
        if a == 0 {
            q[..len].fill(0.0);
        }
    }
}

#[cfg(test)]
mod tests {
    //! Reference: nalgebra's products (to rounding).

    use super::*;
    use nalgebra::{DMatrix, DVector};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rng: &mut ChaCha8Rng, r: usize, c: usize) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.random_range(-1.0..1.0))
    }

    fn close(want: &[f64], got: &[f64], scale: f64) {
        assert_eq!(want.len(), got.len());
        for (i, (w, g)) in want.iter().zip(got).enumerate() {
            assert!((w - g).abs() <= 1e-14 * scale, "entry {i}: {w} vs {g}");
        }
    }

    #[test]
    fn products_equal_nalgebra_to_rounding_in_every_build() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for isa in Isa::available() {
            for n in [0, 1, 7, 8, 9, 15, 16, 17, 62, 300] {
                for (p, q) in [(1, 1), (3, 4), (5, 9), (11, 11), (12, 7)] {
                    let a = random(&mut rng, n, p);
                    let b = random(&mut rng, n, q);
                    let w: Vec<f64> = (0..n).map(|_| rng.random_range(-2.0..2.0)).collect();
                    let scale = (n as f64).max(1.0) * 4.0;

                    let want = a.tr_mul(&b) * 0.5;
                    let mut got = vec![f64::NAN; p * q];
                    atb(isa, n, Cols::of(&a), Cols::of(&b), 0.5, &mut got);
                    close(want.as_slice(), &got, scale);

                    let wd = DMatrix::from_diagonal(&DVector::from_column_slice(&w));
                    let want = a.transpose() * &wd * &a * 2.0;
                    let mut got = vec![f64::NAN; p * p];
                    atwa(isa, n, &w, Cols::of(&a), 2.0, &mut got);
                    close(want.as_slice(), &got, scale);
                    for k in 0..p {
                        for l in 0..p {
                            assert_eq!(got[k + p * l].to_bits(), got[l + p * k].to_bits());
                        }
                    }

                    let x = &w;
                    let y0 = DVector::from_fn(p, |_, _| rng.random_range(-1.0..1.0));
                    for (alpha, beta) in [(1.0, 0.0), (0.3, -0.7)] {
                        let want = a.tr_mul(&DVector::from_column_slice(x)) * alpha + &y0 * beta;
                        let mut got = y0.clone();
                        atx(isa, n, Cols::of(&a), x, alpha, beta, got.as_mut_slice());
                        close(want.as_slice(), got.as_slice(), scale);
                    }
                }
            }
        }
        // A padded operand (leading dimension > n).
        let (n, p, ld) = (62, 11, 72);
        let a = random(&mut rng, ld, p);
        let top = a.rows(0, n).into_owned();
        for isa in Isa::available() {
            let mut got = vec![0.0; p * p];
            atb(
                isa,
                n,
                Cols::new(a.as_slice(), ld, p),
                Cols::of(&top),
                1.0,
                &mut got,
            );
            close(top.tr_mul(&top).as_slice(), &got, 300.0);
        }
    }
}
