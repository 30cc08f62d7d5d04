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

use nalgebra::DMatrix;

/// Replaces the SPD matrix `m` (A × A; only its lower triangle is read) by
/// its inverse and returns log|m|, or `None` if `m` is not numerically
/// positive definite (a non-positive or non-finite pivot). `l` (A × A) is
/// scratch.
pub(crate) fn spd_inverse(m: &mut DMatrix<f64>, l: &mut DMatrix<f64>) -> Option<f64> {
    let a = m.nrows();
    debug_assert_eq!(m.shape(), (a, a));
    debug_assert_eq!(l.shape(), (a, a));
    let ms = m.as_mut_slice();
    // Cholesky, right-looking: column j of L, then the trailing update.
    let mut log_det = 0.0;
    for j in 0..a {
        let pivot = ms[j + a * j];
        // Written so that NaN fails too.
        if pivot.is_nan() || pivot <= 0.0 || !pivot.is_finite() {
            return None;
        }
        let ljj = pivot.sqrt();
        log_det += 2.0 * ljj.ln();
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
    fn rejects_matrices_that_are_not_positive_definite() {
        let mut l = DMatrix::zeros(2, 2);
        let mut m = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(spd_inverse(&mut m, &mut l).is_none());
        let mut m = DMatrix::from_row_slice(2, 2, &[f64::NAN, 0.0, 0.0, 1.0]);
        assert!(spd_inverse(&mut m, &mut l).is_none());
    }
}
