//! In-place inverse and log-determinant of the small (A × A) symmetric
//! positive-definite matrices of moment matching: I + Λ^{-½} s Λ^{-½} per
//! output and I + D^½ s D^½ per output pair.
//!
//! Cholesky M = LLᵀ (right-looking, column-major), L⁻¹ by forward
//! substitution and M⁻¹ = L⁻ᵀ L⁻¹: about A³/3 + A³/6 + A³/6 flops on
//! contiguous columns and no allocation, where nalgebra's
//! `cholesky().inverse()` allocates twice and solves A right-hand sides
//! column by column (10 % of a unicycle step at A = 12, E = 10 in the
//! profile of issue 13). The result is exactly symmetric.
//!
//! Also the factors of the pair geometry's Woodbury form (see
//! `super::pair_exponents`): the Cholesky factor alone
//! ([`cholesky_in_place`]) and a pivoted factor of the positive
//! semi-definite input covariance ([`psd_factor`]).

use nalgebra::DMatrix;

/// Replaces the SPD matrix `m` (A × A; only its lower triangle is read) by
/// its inverse and returns log|m|, or `None` if `m` is not numerically
/// positive definite (a non-positive or non-finite pivot). `l` (A × A) is
/// scratch.
pub(crate) fn spd_inverse(m: &mut DMatrix<f64>, l: &mut DMatrix<f64>) -> Option<f64> {
    let a = m.nrows();
    debug_assert_eq!(m.shape(), (a, a));
    debug_assert_eq!(l.shape(), (a, a));
    let log_det = cholesky_in_place(m)?;
    let ms = m.as_mut_slice();
    // X = L⁻¹ (lower), column by column: L x = e_j.
    let ls = l.as_mut_slice();
    ls.fill(0.0);
    for j in 0..a {
        let x = &mut ls[a * j..a * (j + 1)];
        x[j] = 1.0;
        for k in j..a {
            let xk = x[k] / ms[k + a * k];
            x[k] = xk;
            for (xi, &lik) in x[k + 1..].iter_mut().zip(&ms[k + 1 + a * k..a * (k + 1)]) {
                *xi -= lik * xk;
            }
        }
    }
    // M⁻¹_ij = Σ_{k ≥ max(i, j)} X_ki X_kj.
    for j in 0..a {
        for i in j..a {
            let (ci, cj) = (&ls[a * i + i..a * (i + 1)], &ls[a * j + i..a * (j + 1)]);
            let v: f64 = ci.iter().zip(cj).map(|(x, y)| x * y).sum();
            ms[i + a * j] = v;
            ms[j + a * i] = v;
        }
    }
    if log_det.is_finite() {
        Some(log_det)
    } else {
        None
    }
}

/// Replaces the lower triangle of the SPD matrix `m` (A × A; only its
/// lower triangle is read) by its Cholesky factor L (M = LLᵀ; the strict
/// upper triangle is left as it was) and returns log|m|, or `None` if `m`
/// is not numerically positive definite (a non-positive or non-finite
/// pivot).
pub(crate) fn cholesky_in_place(m: &mut DMatrix<f64>) -> Option<f64> {
    let a = m.nrows();
    debug_assert_eq!(m.shape(), (a, a));
    let ms = m.as_mut_slice();
    // Right-looking: column j of L, then the trailing update. log|m| is
    // the log of the pivots' product, kept as a mantissa in [1, 2) and a
    // power of two (exact rescaling, no overflow): one ln per call
    // instead of one per pivot.
    let mut det = Pivots::default();
    for j in 0..a {
        let pivot = ms[j + a * j];
        // Written so that NaN fails too.
        if pivot.is_nan() || pivot <= 0.0 || !pivot.is_finite() {
            return None;
        }
        det.push(pivot);
        let ljj = pivot.sqrt();
        let inv = 1.0 / ljj;
        ms[j + a * j] = ljj;
        for v in &mut ms[j + 1 + a * j..a * (j + 1)] {
            *v *= inv;
        }
        for k in j + 1..a {
            let lkj = ms[k + a * j];
            let (head, tail) = ms.split_at_mut(a * k);
            let colj = &head[a * j + k..a * (j + 1)];
            let colk = &mut tail[k..a];
            for (x, &y) in colk.iter_mut().zip(colj) {
                *x -= y * lkj;
            }
        }
    }
    let log_det = det.ln();
    log_det.is_finite().then_some(log_det)
}

/// A product of positive finite numbers as m · 2ᵉ, m ∈ [1, 2).
#[derive(Debug, Clone, Copy)]
struct Pivots {
    mantissa: f64,
    exponent: i64,
}

impl Default for Pivots {
    fn default() -> Self {
        Self {
            mantissa: 1.0,
            exponent: 0,
        }
    }
}

impl Pivots {
    /// Multiplies by `x` (positive and finite).
    fn push(&mut self, x: f64) {
        let mut m = self.mantissa * x;
        if m < f64::MIN_POSITIVE {
            // Subnormal: scale into the normal range first (exact).
            m *= TWO_POW_64;
            self.exponent -= 64;
        }
        let e = ((m.to_bits() >> 52) & 0x7ff) as i64 - 1023;
        // m · 2^{-e}: the exponent field set to 1023 (exact).
        self.mantissa = f64::from_bits((m.to_bits() & !(0x7ff << 52)) | (1023 << 52));
        self.exponent += e;
    }

    /// ln of the product.
    fn ln(self) -> f64 {
        self.mantissa.ln() + self.exponent as f64 * std::f64::consts::LN_2
    }
}

/// 2⁶⁴.
const TWO_POW_64: f64 = 18_446_744_073_709_551_616.0;

/// A factor G (A × A) of the symmetric positive semi-definite `s` with
/// s = G Gᵀ to rounding: Cholesky with complete (diagonal) pivoting, so
/// that a singular s (a deterministic input, an action that is a function
/// of the state) needs no jitter: once the largest remaining pivot is not
/// positive, the remaining columns of G are zero (what is left of the
/// Schur complement is rounding noise of s). G's rows are in s's order
/// (a row-permuted lower-triangular matrix). `w` (A × A) is scratch;
/// `done` (A) too.
pub(crate) fn psd_factor(
    s: &DMatrix<f64>,
    w: &mut DMatrix<f64>,
    done: &mut [bool],
    g: &mut DMatrix<f64>,
) {
    let a = s.nrows();
    debug_assert_eq!(s.shape(), (a, a));
    debug_assert_eq!(w.shape(), (a, a));
    debug_assert_eq!(g.shape(), (a, a));
    w.copy_from(s);
    g.fill(0.0);
    let done = &mut done[..a];
    done.fill(false);
    let (ws, gs) = (w.as_mut_slice(), g.as_mut_slice());
    for k in 0..a {
        let mut p = usize::MAX;
        let mut best = 0.0;
        for (i, &d) in done.iter().enumerate() {
            let v = ws[i + a * i];
            if !d && v > best {
                best = v;
                p = i;
            }
        }
        if p == usize::MAX {
            return;
        }
        done[p] = true;
        let lpp = best.sqrt();
        let inv = 1.0 / lpp;
        let gk = &mut gs[a * k..a * (k + 1)];
        for (i, &d) in done.iter().enumerate() {
            if !d {
                gk[i] = ws[i + a * p] * inv;
            }
        }
        gk[p] = lpp;
        // Schur complement of the remaining rows and columns.
        for j in 0..a {
            if done[j] {
                continue;
            }
            let gj = gk[j];
            for i in 0..a {
                if !done[i] {
                    ws[i + a * j] -= gk[i] * gj;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{random_spd, rng};

    #[test]
    fn inverse_and_log_det_match_nalgebra() {
        // Reference: nalgebra's Cholesky inverse and determinant.
        let mut r = rng(4);
        for a in [1, 2, 5, 12, 17] {
            for scale in [1e-6, 1.0, 1e3] {
                let m = random_spd(&mut r, a, scale) + DMatrix::identity(a, a);
                let ch = m.clone().cholesky().expect("SPD");
                let want_inv = ch.inverse();
                let want_ld = m.determinant().ln();
                let (mut got, mut l) = (m.clone(), DMatrix::zeros(a, a));
                let ld = spd_inverse(&mut got, &mut l).expect("SPD");
                assert!((ld - want_ld).abs() < 1e-12 * want_ld.abs().max(1.0));
                let err = (&got - &want_inv).norm() / want_inv.norm();
                assert!(err < 1e-12, "A = {a}: relative error {err:e}");
                assert_eq!(got, got.transpose(), "exactly symmetric");
            }
        }
    }

    #[test]
    fn psd_factor_reproduces_definite_and_singular_covariances() {
        // Reference: G Gᵀ against s itself, for definite s, singular s of
        // rank 1 and 3 (s = V Vᵀ) and s = 0.
        let mut r = rng(5);
        for a in [1, 2, 6, 12] {
            let mut cases = vec![random_spd(&mut r, a, 1.0), DMatrix::zeros(a, a)];
            for rank in [1, 3] {
                let v = random_spd(&mut r, a, 1.0)
                    .columns(0, rank.min(a))
                    .into_owned();
                cases.push(&v * v.transpose());
            }
            for s in cases {
                let (mut w, mut g) = (DMatrix::zeros(a, a), DMatrix::zeros(a, a));
                let mut done = vec![false; a];
                psd_factor(&s, &mut w, &mut done, &mut g);
                let err = (&g * g.transpose() - &s).norm();
                assert!(
                    err <= 1e-14 * s.norm().max(1e-300),
                    "A = {a}: error {err:e}"
                );
            }
        }
    }

    #[test]
    fn rejects_matrices_that_are_not_positive_definite() {
        let mut l = DMatrix::zeros(2, 2);
        let mut m = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(spd_inverse(&mut m, &mut l).is_none());
        let mut m = DMatrix::from_row_slice(2, 2, &[f64::NAN, 0.0, 0.0, 1.0]);
        assert!(spd_inverse(&mut m, &mut l).is_none());
    }
}
