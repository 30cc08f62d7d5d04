//! A bit-exact, allocation-free replica of nalgebra's `gemm` on the small
//! operands of moment matching (n × A by A × A, A × A by A × A).
//!
//! For operands with every dimension > 5 nalgebra calls
//! `matrixmultiply::dgemm`, whose AVX2/FMA micro-kernel (the one chosen on
//! every CPU with AVX2 and FMA, i.e. whenever [`Isa`] is not portable)
//! forms each entry as one FMA chain over k in order and then α·ab + β·c
//! (for β = 0, every call here, fma(α, ab, 0) in full 8 × 4 tiles and
//! edge tiles alike); [`gemm`] keeps the accumulators of a block of 8 rows
//! × up to 4 columns in registers as the kernel does, without packing
//! buffers (allocated per call). Otherwise (β ≠ 0, small dimensions,
//! k > 256, the portable build) it calls nalgebra itself. The products
//! with n-long summations (Aᵀ B, Aᵀ diag(w) A) are in [`super::fast`].
//!
//! Tests compare it with the nalgebra call bit for bit on shapes around
//! each case boundary.

use nalgebra::{DMatrix, DMatrixView, DMatrixViewMut};

use super::kernel::Isa;

/// matrixmultiply's largest k handled in one pass (`D_KC`); beyond it the
/// kernel accumulates C in several passes and [`gemm`] defers to nalgebra.
const KC: usize = 256;

/// C = α A B + β C for column-major operands given as slices with leading
/// dimensions (A: m × k, B: k × n, C: m × n), as nalgebra's `gemm` computes
/// it (module doc).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    isa: Isa,
    (m, k, n): (usize, usize, usize),
    alpha: f64,
    (a, lda): (&[f64], usize),
    (b, ldb): (&[f64], usize),
    beta: f64,
    (c, ldc): (&mut [f64], usize),
) {
    let nalgebra_kernel = m > 5 && n > 5 && k > 5 && k <= KC;
    #[cfg(target_arch = "x86_64")]
    if nalgebra_kernel && beta == 0.0 && isa != Isa::Portable {
        assert!(lda >= m && ldb >= k && ldc >= m);
        assert!(a.len() >= lda * (k - 1) + m && b.len() >= ldb * (n - 1) + k);
        assert!(c.len() >= ldc * (n - 1) + m);
        // SAFETY: `Isa::Avx2Fma` and `Isa::Avx512` are only constructed
        // after detecting AVX2 (implied by AVX-512F) and FMA; the lengths
        // are checked above.
        unsafe { gemm_fma(m, k, n, alpha, a, lda, b, ldb, c, ldc) };
        return;
    }
    let _ = (isa, nalgebra_kernel);
    let av = DMatrixView::from_slice_with_strides(a, m, k, 1, lda);
    let bv = DMatrixView::from_slice_with_strides(b, k, n, 1, ldb);
    let mut cv = DMatrixViewMut::from_slice_with_strides_mut(c, m, n, 1, ldc);
    cv.gemm(alpha, &av, &bv, beta);
}

/// [`gemm`] on whole matrices.
pub(crate) fn gemm_mat(
    isa: Isa,
    c: &mut DMatrix<f64>,
    alpha: f64,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    beta: f64,
) {
    let (m, k) = a.shape();
    let n = b.ncols();
    assert!(b.nrows() == k && c.shape() == (m, n));
    gemm(
        isa,
        (m, k, n),
        alpha,
        (a.as_slice(), m),
        (b.as_slice(), k),
        beta,
        (c.as_mut_slice(), m),
    );
}

/// Rows of the micro-kernel's tile (MR) and its columns (NR).
const MR: usize = 8;
const NR: usize = 4;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_fma(
    m: usize,
    k: usize,
    n: usize,
    alpha: f64,
    a: &[f64],
    lda: usize,
    b: &[f64],
    ldb: usize,
    c: &mut [f64],
    ldc: usize,
) {
    let mut j0 = 0;
    while j0 < n {
        // SAFETY (all blocks): the caller checked the slice lengths for
        // m × k, k × n and m × n at these leading dimensions.
        match n - j0 {
            1 => unsafe { gemm_fma_cols::<1>(m, k, j0, alpha, a, lda, b, ldb, c, ldc) },
            2 => unsafe { gemm_fma_cols::<2>(m, k, j0, alpha, a, lda, b, ldb, c, ldc) },
            3 => unsafe { gemm_fma_cols::<3>(m, k, j0, alpha, a, lda, b, ldb, c, ldc) },
            _ => unsafe { gemm_fma_cols::<NR>(m, k, j0, alpha, a, lda, b, ldb, c, ldc) },
        }
        j0 += NR;
    }
}

/// Columns j0 .. j0 + NB of C = α A B (β = 0): rows in blocks of MR with
/// the 2·NB accumulators in registers, the last m mod MR rows one by one;
/// every entry is the FMA chain over k in order, then α·ab + 0.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_fma_cols<const NB: usize>(
    m: usize,
    k: usize,
    j0: usize,
    alpha: f64,
    a: &[f64],
    lda: usize,
    b: &[f64],
    ldb: usize,
    c: &mut [f64],
    ldc: usize,
) {
    use std::arch::x86_64::*;
    let m8 = m - m % MR;
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let alphav = _mm256_set1_pd(alpha);
    let zero = _mm256_setzero_pd();
    let mut i0 = 0;
    while i0 < m8 {
        let mut acc = [[zero; 2]; NB];
        for p in 0..k {
            // SAFETY: rows i0 .. i0 + 8 < m of column p of A, entry
            // (p, j0 + q) of B, within the checked lengths.
            unsafe {
                let col = ap.add(lda * p + i0);
                let a0 = _mm256_loadu_pd(col);
                let a1 = _mm256_loadu_pd(col.add(4));
                for (q, acc) in acc.iter_mut().enumerate() {
                    let bv = _mm256_set1_pd(*bp.add(ldb * (j0 + q) + p));
                    acc[0] = _mm256_fmadd_pd(a0, bv, acc[0]);
                    acc[1] = _mm256_fmadd_pd(a1, bv, acc[1]);
                }
            }
        }
        for (q, acc) in acc.iter().enumerate() {
            // SAFETY: rows i0 .. i0 + 8 of column j0 + q of C.
            unsafe {
                let out = cp.add(ldc * (j0 + q) + i0);
                _mm256_storeu_pd(out, _mm256_fmadd_pd(alphav, acc[0], zero));
                _mm256_storeu_pd(out.add(4), _mm256_fmadd_pd(alphav, acc[1], zero));
            }
        }
        i0 += MR;
    }
    for i in m8..m {
        for q in 0..NB {
            let mut s = 0.0f64;
            for p in 0..k {
                s = a[lda * p + i].mul_add(b[ldb * (j0 + q) + p], s);
            }
            c[ldc * (j0 + q) + i] = alpha.mul_add(s, 0.0);
        }
    }
}

#[cfg(test)]
mod tests {
    //! Reference: the nalgebra calls themselves; equality is bitwise.

    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rng: &mut ChaCha8Rng, r: usize, c: usize) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.random_range(-1.0..1.0))
    }

    fn same_bits(a: &[f64], b: &[f64]) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert_eq!(x.to_bits(), y.to_bits(), "entry {i}: {x} vs {y}");
        }
    }

    #[test]
    fn gemm_equals_nalgebra_bit_for_bit_in_every_build() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let dims = [1, 5, 6, 7, 8, 9, 11, 12, 13, 62, 65, 70, 130, 300];
        for isa in Isa::available() {
            for &m in &dims {
                for &k in &[1, 5, 6, 11, 12, 62, 256, 257] {
                    for &n in &[1, 5, 6, 7, 8, 11, 12, 13] {
                        let a = random(&mut rng, m, k);
                        let b = random(&mut rng, k, n);
                        for (alpha, beta) in [
                            (1.0, 0.0),
                            (0.5, 0.0),
                            (0.3, 0.0),
                            (2.0, 1.0),
                            (1.0, 1.0),
                            (1.0, -0.5),
                            (0.3, 0.7),
                        ] {
                            let c0 = random(&mut rng, m, n);
                            let mut want = c0.clone();
                            want.gemm(alpha, &a, &b, beta);
                            let mut got = c0.clone();
                            gemm_mat(isa, &mut got, alpha, &a, &b, beta);
                            same_bits(want.as_slice(), got.as_slice());
                        }
                    }
                }
            }
        }
        // A padded destination (leading dimension > m), as the pair's A_a T.
        let (m, k, n, ld) = (62, 11, 11, 72);
        let a = random(&mut rng, m, k);
        let b = random(&mut rng, k, n);
        for isa in Isa::available() {
            let mut want = vec![0.25; ld * n];
            let mut got = want.clone();
            DMatrixViewMut::from_slice_with_strides_mut(&mut want, m, n, 1, ld)
                .gemm(1.0, &a, &b, 0.0);
            gemm(
                isa,
                (m, k, n),
                1.0,
                (a.as_slice(), m),
                (b.as_slice(), k),
                0.0,
                (&mut got, ld),
            );
            same_bits(&want, &got);
        }
    }
}
