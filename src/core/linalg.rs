//! Dense symmetric-positive-definite linear algebra for n × n kernel matrices.
//!
//! Factorisations run in faer (sequential, `Par::Seq`: parallelism comes from
//! training outputs and jobs side by side, never from inside one
//! factorisation); matrices stay nalgebra `DMatrix` (column-major) and are
//! viewed in faer without copying (`MatRef::from_column_major_slice`).
//! State-sized matrices elsewhere in the core use nalgebra directly.
//!
//! Jitter (MATH.md §1, "add jitter only when Cholesky fails, and say so"):
//! [`Cholesky::factor`] first tries the matrix as given, then adds
//! δ·I with δ = 1e-10 · mean(diag), ×10 per attempt up to
//! [`MAX_RELATIVE_JITTER`] · mean(diag), and records the δ actually used.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt;
use faer::{Conj, MatMut, MatRef, Par};
use nalgebra::{DMatrix, DVector};

use super::CoreError;

/// First jitter tried, relative to the mean diagonal.
pub const MIN_RELATIVE_JITTER: f64 = 1e-10;
/// Largest jitter tried, relative to the mean diagonal.
pub const MAX_RELATIVE_JITTER: f64 = 1e-4;

/// Leave no dirty upper SIMD state behind a faer kernel.
///
/// faer dispatches at run time to AVX2/AVX-512 kernels and may return with
/// the upper halves of the vector registers dirty. Our own code is compiled
/// for baseline x86-64 (SSE2), and on this machine (Xeon, AVX-512, under a
/// hypervisor) every SSE instruction, and libm's `exp`, then runs ~50–100×
/// slower until a `vzeroupper`: measured 5 ms vs 400 ms for 10⁶ `exp` calls
/// after one faer GEMM. That penalty dominated GP training (70% of its time
/// in `exp`). Every faer call in this module is followed by this function;
/// it costs one cached CPU-feature check and one instruction.
#[inline]
pub fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX (checked just above), which is all
            // `zero_upper` requires.
            unsafe { zero_upper() }
        }
    }
}

/// `vzeroupper`: zeroes bits 128 and up of ymm/zmm0–15. Code compiled
/// without AVX never keeps values there, and the low 128 bits are preserved.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline(never)]
fn zero_upper() {
    std::arch::x86_64::_mm256_zeroupper();
}

/// A zero-copy faer view of a nalgebra matrix (column-major, contiguous).
pub fn view(m: &DMatrix<f64>) -> MatRef<'_, f64> {
    MatRef::from_column_major_slice(m.as_slice(), m.nrows(), m.ncols())
}

/// A zero-copy mutable faer view of a nalgebra matrix.
pub fn view_mut(m: &mut DMatrix<f64>) -> MatMut<'_, f64> {
    let (r, c) = m.shape();
    MatMut::from_column_major_slice_mut(m.as_mut_slice(), r, c)
}

/// The lower Cholesky factor L (L Lᵀ = A + δI) of an n × n SPD matrix, with
/// the jitter δ that was needed (0 when none).
#[derive(Debug, Clone)]
pub struct Cholesky {
    /// n × n; the lower triangle holds L, the strict upper triangle is zero.
    l: DMatrix<f64>,
    /// δ added to the diagonal before factorising.
    jitter: f64,
}

impl Cholesky {
    /// Factor the symmetric matrix `a` (only its lower triangle is read),
    /// escalating jitter if needed. `what` names the matrix in errors.
    ///
    /// Errors: `NonFinite` if `a` has NaN/∞ entries, `NotPositiveDefinite`
    /// when even the largest jitter fails.
    pub fn factor(a: &DMatrix<f64>, what: &'static str) -> Result<Self, CoreError> {
        let mut l = DMatrix::zeros(a.nrows(), a.ncols());
        let jitter = factor_shifted_into(a, 0.0, &mut l, what)?;
        Ok(Self { l, jitter })
    }

    /// An n × n workspace to be filled by [`Cholesky::refactor_shifted`].
    pub fn with_dim(n: usize) -> Self {
        Self {
            l: DMatrix::zeros(n, n),
            jitter: 0.0,
        }
    }

    /// Re-factor A + shift·I into this factor's storage (no allocation of
    /// the n × n factor), escalating jitter as [`factor_shifted_into`].
    /// Returns the jitter used. On error the factor is unspecified.
    pub fn refactor_shifted(
        &mut self,
        a: &DMatrix<f64>,
        shift: f64,
        what: &'static str,
    ) -> Result<f64, CoreError> {
        if self.l.shape() != a.shape() {
            self.l = DMatrix::zeros(a.nrows(), a.ncols());
        }
        self.jitter = factor_shifted_into(a, shift, &mut self.l, what)?;
        Ok(self.jitter)
    }

    /// Wrap a factor computed by [`factor_shifted_into`].
    pub fn from_factor(l: DMatrix<f64>, jitter: f64) -> Self {
        Self { l, jitter }
    }

    /// Matrix size n.
    pub fn dim(&self) -> usize {
        self.l.nrows()
    }

    /// The jitter δ added to the diagonal (0 if none was needed).
    pub fn jitter(&self) -> f64 {
        self.jitter
    }

    /// The lower factor L (n × n, upper triangle zero).
    pub fn l(&self) -> &DMatrix<f64> {
        &self.l
    }

    /// log |A + δI| = 2 Σ_i log L_ii.
    pub fn log_det(&self) -> f64 {
        2.0 * (0..self.dim()).map(|i| self.l[(i, i)].ln()).sum::<f64>()
    }

    /// B ← (L Lᵀ)⁻¹ B in place (B is n × k).
    pub fn solve_in_place(&self, b: &mut DMatrix<f64>) {
        debug_assert_eq!(b.nrows(), self.dim());
        let mut mem = MemBuffer::new(llt::solve::solve_in_place_scratch::<f64>(
            self.dim(),
            b.ncols(),
            Par::Seq,
        ));
        llt::solve::solve_in_place_with_conj(
            view(&self.l),
            Conj::No,
            view_mut(b),
            Par::Seq,
            MemStack::new(&mut mem),
        );
        clear_upper_simd_state();
    }

    /// (L Lᵀ)⁻¹ b for a vector b (n).
    pub fn solve_vec(&self, b: &DVector<f64>) -> DVector<f64> {
        let mut m = DMatrix::from_column_slice(b.len(), 1, b.as_slice());
        self.solve_in_place(&mut m);
        DVector::from_column_slice(m.as_slice())
    }

    /// B ← L⁻¹ B in place (forward substitution; B is n × k).
    pub fn solve_lower_in_place(&self, b: &mut DMatrix<f64>) {
        debug_assert_eq!(b.nrows(), self.dim());
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            view(&self.l),
            view_mut(b),
            Par::Seq,
        );
        clear_upper_simd_state();
    }

    /// B ← L⁻ᵀ B in place (back substitution; B is n × k).
    pub fn solve_upper_in_place(&self, b: &mut DMatrix<f64>) {
        debug_assert_eq!(b.nrows(), self.dim());
        faer::linalg::triangular_solve::solve_upper_triangular_in_place(
            view(&self.l).transpose(),
            view_mut(b),
            Par::Seq,
        );
        clear_upper_simd_state();
    }

    /// The symmetric inverse (L Lᵀ)⁻¹ written into `out` (n × n, both
    /// triangles filled). Costs ⅔ n³ flops beyond the factorisation.
    pub fn inverse_into(&self, out: &mut DMatrix<f64>) {
        let n = self.dim();
        // faer fills the lower triangle only.
        self.inverse_lower_into(out);
        for j in 1..n {
            for i in 0..j {
                out[(i, j)] = out[(j, i)];
            }
        }
    }

    /// The lower triangle (diagonal included) of (L Lᵀ)⁻¹ written into `out`
    /// (n × n); the strict upper triangle is left unspecified. For callers
    /// that only traverse i ≥ j of a symmetric result (GP training).
    pub fn inverse_lower_into(&self, out: &mut DMatrix<f64>) {
        let n = self.dim();
        debug_assert_eq!(out.shape(), (n, n));
        let mut mem = MemBuffer::new(llt::inverse::inverse_scratch::<f64>(n, Par::Seq));
        llt::inverse::inverse(
            view_mut(out),
            view(&self.l),
            Par::Seq,
            MemStack::new(&mut mem),
        );
        clear_upper_simd_state();
    }

    /// The symmetric inverse (L Lᵀ)⁻¹ (n × n).
    pub fn inverse(&self) -> DMatrix<f64> {
        let n = self.dim();
        let mut out = DMatrix::zeros(n, n);
        self.inverse_into(&mut out);
        out
    }
}

/// Factor A + shift·I into `dst` (its lower Cholesky factor, strict upper
/// triangle zeroed), reading only the lower triangle of `a`, escalating
/// jitter δ (module docs) by refilling `dst` from `a` on each retry, so no
/// n × n backup is needed. Returns δ (0 when the first attempt succeeds):
/// L Lᵀ = A + (shift + δ) I. `dst` must be n × n; its contents are
/// overwritten. Errors: `NonFinite` if the lower triangle of `a` or `shift`
/// is not finite, `NotPositiveDefinite` when even the largest jitter fails.
pub fn factor_shifted_into(
    a: &DMatrix<f64>,
    shift: f64,
    dst: &mut DMatrix<f64>,
    what: &'static str,
) -> Result<f64, CoreError> {
    let n = a.nrows();
    if a.ncols() != n || dst.shape() != (n, n) {
        return Err(CoreError::DimensionMismatch {
            what,
            expected: n,
            got: a.ncols(),
        });
    }
    if n == 0 {
        return Ok(0.0);
    }
    if !shift.is_finite() {
        return Err(CoreError::NonFinite { what });
    }
    for j in 0..n {
        for i in j..n {
            if !a[(i, j)].is_finite() {
                return Err(CoreError::NonFinite { what });
            }
        }
    }
    let mean_diag = (0..n).map(|i| a[(i, i)]).sum::<f64>() / n as f64 + shift;
    let scale = if mean_diag > 0.0 && mean_diag.is_finite() {
        mean_diag
    } else {
        1.0
    };
    let mut mem = MemBuffer::new(llt::factor::cholesky_in_place_scratch::<f64>(
        n,
        Par::Seq,
        Default::default(),
    ));
    let mut jitter = 0.0;
    let mut next = MIN_RELATIVE_JITTER * scale;
    loop {
        for j in 0..n {
            for i in j..n {
                dst[(i, j)] = a[(i, j)];
            }
            dst[(j, j)] += shift + jitter;
        }
        let ok = llt::factor::cholesky_in_place(
            view_mut(dst),
            Default::default(),
            Par::Seq,
            MemStack::new(&mut mem),
            Default::default(),
        )
        .is_ok();
        clear_upper_simd_state();
        // Also guard against a non-finite or zero pivot slipping through.
        if ok && (0..n).all(|i| dst[(i, i)].is_finite() && dst[(i, i)] > 0.0) {
            // faer uses the strict upper triangle as scratch: clear it.
            for j in 1..n {
                for i in 0..j {
                    dst[(i, j)] = 0.0;
                }
            }
            return Ok(jitter);
        }
        if next > MAX_RELATIVE_JITTER * scale * (1.0 + 1e-9) {
            return Err(CoreError::NotPositiveDefinite {
                what,
                max_jitter: MAX_RELATIVE_JITTER * scale,
            });
        }
        jitter = next;
        next *= 10.0;
    }
}

/// C ← α A B + β C with faer (sequential). Shapes: A m × k, B k × n, C m × n.
pub fn gemm(c: &mut DMatrix<f64>, beta: f64, alpha: f64, a: MatRef<'_, f64>, b: MatRef<'_, f64>) {
    let accum = if beta == 0.0 {
        faer::Accum::Replace
    } else {
        if beta != 1.0 {
            *c *= beta;
        }
        faer::Accum::Add
    };
    faer::linalg::matmul::matmul(view_mut(c), accum, a, b, alpha, Par::Seq);
    clear_upper_simd_state();
}

/// Lower triangle (diagonal included) of C ← α A B with faer (sequential);
/// the strict upper triangle of C is not touched. Shapes: A n × k, B k × n,
/// C n × n. Half the work of [`gemm`] when only a symmetric result's lower
/// half is needed (e.g. X Xᵀ for a kernel matrix).
pub fn gemm_lower(c: &mut DMatrix<f64>, alpha: f64, a: MatRef<'_, f64>, b: MatRef<'_, f64>) {
    use faer::linalg::matmul::triangular::{BlockStructure, matmul};
    matmul(
        view_mut(c),
        BlockStructure::TriangularLower,
        faer::Accum::Replace,
        a,
        BlockStructure::Rectangular,
        b,
        BlockStructure::Rectangular,
        alpha,
        Par::Seq,
    );
    clear_upper_simd_state();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{random_spd, rel_err, rng};

    /// Reference: nalgebra's own Cholesky and inverse (independent code).
    #[test]
    fn factor_solve_inverse_match_nalgebra() {
        let mut r = rng(1);
        let a = random_spd(&mut r, 40, 2.0);
        let ch = Cholesky::factor(&a, "A").unwrap();
        assert_eq!(ch.jitter(), 0.0);
        let reference = a.clone().cholesky().unwrap();
        assert!(rel_err(ch.l(), &reference.l()) < 1e-12);
        let ld = 2.0 * reference.l().diagonal().map(f64::ln).sum();
        assert!((ch.log_det() - ld).abs() < 1e-10);
        let inv = ch.inverse();
        let inv_ref = a.clone().try_inverse().unwrap();
        assert!(rel_err(&inv, &inv_ref) < 1e-10);
        let mut lower = DMatrix::from_element(40, 40, f64::NAN);
        ch.inverse_lower_into(&mut lower);
        assert!(rel_err(&lower.lower_triangle(), &inv_ref.lower_triangle()) < 1e-10);
        let b = DMatrix::from_fn(40, 3, |i, j| (i as f64 * 0.3 + j as f64).sin());
        let mut x = b.clone();
        ch.solve_in_place(&mut x);
        assert!(rel_err(&(&a * &x), &b) < 1e-10);
        let mut y = b.clone();
        ch.solve_lower_in_place(&mut y);
        assert!(rel_err(&(ch.l() * &y), &b) < 1e-10);
        let mut z = b.clone();
        ch.solve_upper_in_place(&mut z);
        assert!(rel_err(&(ch.l().transpose() * &z), &b) < 1e-10);
    }

    /// Reference: nalgebra's product; only the lower triangle is written
    /// (the upper keeps its sentinel).
    #[test]
    fn lower_gemm_matches_nalgebra_and_leaves_upper() {
        let x = DMatrix::from_fn(30, 4, |i, j| ((i * 7 + j * 3) as f64).sin());
        let mut c = DMatrix::from_element(30, 30, 7.0);
        gemm_lower(&mut c, 2.0, view(&x), view(&x).transpose());
        let full = &x * x.transpose() * 2.0;
        for j in 0..30 {
            for i in 0..30 {
                if i >= j {
                    assert!((c[(i, j)] - full[(i, j)]).abs() < 1e-12);
                } else {
                    assert_eq!(c[(i, j)], 7.0);
                }
            }
        }
    }

    /// Regression for the dirty-upper-state slowdown ([`clear_upper_simd_state`]):
    /// after a faer GEMM through [`gemm`], scalar `exp` must not be orders of
    /// magnitude slower than before it (it was ~80× here). Best of 5 timings
    /// each and a 10× bound, so preemption on a loaded machine cannot fail it.
    #[test]
    fn exp_stays_fast_after_faer_kernels() {
        let v: Vec<f64> = (0..100_000)
            .map(|i| -30.0 * (i as f64 * 0.618).fract())
            .collect();
        let a = DMatrix::from_fn(100, 100, |i, j| ((i + 2 * j) as f64).cos());
        let mut c = DMatrix::zeros(100, 100);
        let mut best = |after_gemm: bool| {
            (0..5)
                .map(|_| {
                    if after_gemm {
                        gemm(&mut c, 0.0, 1.0, view(&a), view(&a));
                    }
                    let t = std::time::Instant::now();
                    let s: f64 = v.iter().map(|x| std::hint::black_box(*x).exp()).sum();
                    assert!(s.is_finite());
                    t.elapsed()
                })
                .min()
                .unwrap_or_default()
        };
        let before = best(false);
        let after = best(true);
        assert!(
            after < before * 10 + std::time::Duration::from_millis(2),
            "exp after faer: {after:?} vs before {before:?}"
        );
    }

    /// A rank-one PSD matrix fails without jitter; the factor reproduces
    /// A + δI with the reported δ.
    #[test]
    fn jitter_escalates_and_is_reported() {
        let v = DVector::from_fn(10, |i, _| 1.0 + i as f64);
        let a = &v * v.transpose();
        let ch = Cholesky::factor(&a, "rank one").unwrap();
        assert!(ch.jitter() > 0.0);
        let mut shifted = a.clone();
        for i in 0..10 {
            shifted[(i, i)] += ch.jitter();
        }
        assert!(rel_err(&(ch.l() * ch.l().transpose()), &shifted) < 1e-10);
    }

    #[test]
    fn indefinite_and_nonfinite_are_errors() {
        let mut a = DMatrix::identity(3, 3);
        a[(2, 2)] = -1.0;
        assert!(matches!(
            Cholesky::factor(&a, "A"),
            Err(CoreError::NotPositiveDefinite { .. })
        ));
        a[(2, 2)] = f64::NAN;
        assert!(matches!(
            Cholesky::factor(&a, "A"),
            Err(CoreError::NonFinite { .. })
        ));
    }
}
