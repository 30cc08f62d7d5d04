//! The SE-ARD kernel (MATH.md §1) and its derivatives.
//!
//!     k(z, z') = α² exp(−½ (z − z')ᵀ Λ⁻¹ (z − z')),   Λ = diag(ℓ₁², …, ℓ_A²)
//!
//! Kernel matrices are built as rank-one norms plus one GEMM on
//! length-scale-scaled inputs z̃ = Λ^(−½) z, then one exp per entry:
//! ‖z̃_i − z̃'_j‖² = ‖z̃_i‖² + ‖z̃'_j‖² − 2 z̃_iᵀ z̃'_j. Inputs are shifted by a
//! common offset first (distances are shift invariant) so the expansion does
//! not cancel catastrophically for data far from the origin.

use nalgebra::{DMatrix, DVector};

use super::SeArdHyper;
use crate::core::linalg::{gemm, gemm_lower, view};

/// Column means of `x` (n × A), the offset subtracted before expanding
/// squared distances.
pub fn column_means(x: &DMatrix<f64>) -> DVector<f64> {
    let n = x.nrows().max(1) as f64;
    DVector::from_fn(x.ncols(), |d, _| x.column(d).sum() / n)
}

/// z̃ = (z − offset) ∘ ℓ⁻¹ row-wise into `out` (n × A).
pub fn scale_inputs_into(
    x: &DMatrix<f64>,
    offset: &DVector<f64>,
    log_lengthscales: &DVector<f64>,
    out: &mut DMatrix<f64>,
) {
    for d in 0..x.ncols() {
        let inv_l = (-log_lengthscales[d]).exp();
        let o = offset[d];
        for i in 0..x.nrows() {
            out[(i, d)] = (x[(i, d)] - o) * inv_l;
        }
    }
}

/// K(X, Y)_ij = α² exp(−½ ‖x̃_i − ỹ_j‖²) from already scaled inputs
/// `xs` (p × A) and `ys` (q × A), into `out` (p × q). One GEMM plus p·q exps;
/// allocates only the p row norms.
pub fn se_ard_from_scaled_into(
    xs: &DMatrix<f64>,
    ys: &DMatrix<f64>,
    signal_var: f64,
    out: &mut DMatrix<f64>,
) {
    let (p, q) = (xs.nrows(), ys.nrows());
    gemm(out, 0.0, 1.0, view(xs), view(ys).transpose());
    let xn: Vec<f64> = (0..p).map(|i| xs.row(i).norm_squared()).collect();
    for j in 0..q {
        let yn: f64 = ys.row(j).norm_squared();
        for (i, &xn_i) in xn.iter().enumerate() {
            let d2 = (xn_i + yn - 2.0 * out[(i, j)]).max(0.0);
            out[(i, j)] = signal_var * (-0.5 * d2).exp();
        }
    }
}

/// The cross-covariance K(X, Y) (p × q) for inputs X (p × A), Y (q × A).
pub fn se_ard_cross(x: &DMatrix<f64>, y: &DMatrix<f64>, hyper: &SeArdHyper) -> DMatrix<f64> {
    let offset = column_means(x);
    let mut xs = DMatrix::zeros(x.nrows(), x.ncols());
    let mut ys = DMatrix::zeros(y.nrows(), y.ncols());
    scale_inputs_into(x, &offset, &hyper.log_lengthscales, &mut xs);
    scale_inputs_into(y, &offset, &hyper.log_lengthscales, &mut ys);
    let mut out = DMatrix::zeros(x.nrows(), y.nrows());
    se_ard_from_scaled_into(&xs, &ys, hyper.signal_var(), &mut out);
    out
}

/// Symmetric K(X, X) (n × n) from scaled inputs into `out`: lower triangle
/// computed, mirrored, diagonal exactly α².
pub fn se_ard_gram_from_scaled_into(xs: &DMatrix<f64>, signal_var: f64, out: &mut DMatrix<f64>) {
    let n = xs.nrows();
    se_ard_from_scaled_into(xs, xs, signal_var, out);
    for j in 0..n {
        out[(j, j)] = signal_var;
        for i in (j + 1)..n {
            out[(j, i)] = out[(i, j)];
        }
    }
}

/// Lower triangle (diagonal included) of K(X, X) (n × n) from scaled inputs
/// `xs` (n × A) into `out`; the strict upper triangle is left unspecified.
/// Same formula as [`se_ard_from_scaled_into`] (rank-one norms plus one
/// GEMM, here faer's lower-triangular GEMM), half the GEMM work and half the
/// exps; diagonal exactly α². `norms` (n) is scratch for ‖x̃_i‖², so the call
/// allocates nothing. For GP training, which only reads i ≥ j.
pub fn se_ard_gram_lower_from_scaled_into(
    xs: &DMatrix<f64>,
    signal_var: f64,
    norms: &mut [f64],
    out: &mut DMatrix<f64>,
) {
    let n = xs.nrows();
    debug_assert_eq!(norms.len(), n);
    gemm_lower(out, 1.0, view(xs), view(xs).transpose());
    for (i, v) in norms.iter_mut().enumerate() {
        *v = xs.row(i).norm_squared();
    }
    let o = out.as_mut_slice();
    for j in 0..n {
        let col = &mut o[j * n..(j + 1) * n];
        let nj = norms[j];
        col[j] = signal_var;
        for (g, &ni) in col[j + 1..].iter_mut().zip(&norms[j + 1..]) {
            let d2 = (ni + nj - 2.0 * *g).max(0.0);
            *g = signal_var * (-0.5 * d2).exp();
        }
    }
}

/// The kernel (Gram) matrix K(X, X) (n × n, no noise) for inputs X (n × A).
pub fn se_ard_gram(x: &DMatrix<f64>, hyper: &SeArdHyper) -> DMatrix<f64> {
    let offset = column_means(x);
    let mut xs = DMatrix::zeros(x.nrows(), x.ncols());
    scale_inputs_into(x, &offset, &hyper.log_lengthscales, &mut xs);
    let mut out = DMatrix::zeros(x.nrows(), x.nrows());
    se_ard_gram_from_scaled_into(&xs, hyper.signal_var(), &mut out);
    out
}

/// diag K(X, X) = α² (n).
pub fn se_ard_diag(x: &DMatrix<f64>, hyper: &SeArdHyper) -> DVector<f64> {
    DVector::from_element(x.nrows(), hyper.signal_var())
}

/// ∂K/∂log ℓ_d = K ∘ [(x_id − x_jd)² / ℓ_d²]_ij (n × n), MATH.md §1, given
/// K = K(X, X) for X (n × A). For tests and small problems: training uses
/// [`se_ard_weighted_traces`], which never forms this matrix.
pub fn se_ard_lengthscale_derivative(
    x: &DMatrix<f64>,
    k: &DMatrix<f64>,
    hyper: &SeArdHyper,
    d: usize,
) -> DMatrix<f64> {
    let inv_l2 = (-2.0 * hyper.log_lengthscales[d]).exp();
    DMatrix::from_fn(x.nrows(), x.nrows(), |i, j| {
        let diff = x[(i, d)] - x[(j, d)];
        k[(i, j)] * diff * diff * inv_l2
    })
}

/// Scratch space for [`weighted_traces_from_p`], sized for n points and A
/// input dimensions, so repeated gradient evaluations allocate nothing.
#[derive(Debug, Clone)]
pub struct TraceWorkspace {
    /// P X (n × A).
    px: DMatrix<f64>,
    /// P 1 (n) and Pᵀ 1 (n).
    row_sums: DVector<f64>,
    col_sums: DVector<f64>,
}

impl TraceWorkspace {
    pub fn new(n: usize, a: usize) -> Self {
        Self {
            px: DMatrix::zeros(n, a),
            row_sums: DVector::zeros(n),
            col_sums: DVector::zeros(n),
        }
    }
}

/// Given P = W ∘ K (n × n, any W) and centred inputs X (n × A), returns
/// t (A + 1) with t_d = Σ_ij W_ij (∂K/∂log ℓ_d)_ij = tr(Wᵀ ∂K/∂log ℓ_d) for
/// d < A and t_A = tr(Wᵀ ∂K/∂log α) = 2 Σ_ij P_ij.
///
/// Uses Σ_ij P_ij (x_id − x_jd)² = Σ_i x_id² (P1)_i + Σ_j x_jd² (Pᵀ1)_j
/// − 2 Σ_i x_id (PX)_id: one n × n × A GEMM, O(n²A), no n × n temporaries.
/// X should be centred (column means removed) to avoid cancellation.
pub fn weighted_traces_from_p(
    p: &DMatrix<f64>,
    x_centred: &DMatrix<f64>,
    log_lengthscales: &DVector<f64>,
    ws: &mut TraceWorkspace,
) -> DVector<f64> {
    let (n, a) = x_centred.shape();
    gemm(&mut ws.px, 0.0, 1.0, view(p), view(x_centred));
    ws.col_sums.fill(0.0);
    let mut total = 0.0;
    for j in 0..n {
        let col = p.column(j);
        let s: f64 = col.sum();
        ws.col_sums[j] = s;
        total += s;
    }
    // Row sums: P 1.
    ws.row_sums.fill(0.0);
    for j in 0..n {
        for i in 0..n {
            ws.row_sums[i] += p[(i, j)];
        }
    }
    let mut t = DVector::zeros(a + 1);
    for d in 0..a {
        let inv_l2 = (-2.0 * log_lengthscales[d]).exp();
        let mut s = 0.0;
        for i in 0..n {
            let xi = x_centred[(i, d)];
            s += xi * xi * (ws.row_sums[i] + ws.col_sums[i]) - 2.0 * xi * ws.px[(i, d)];
        }
        t[d] = s * inv_l2;
    }
    t[a] = 2.0 * total;
    t
}

/// tr(Wᵀ ∂K/∂θ) for θ = (log ℓ_1 … log ℓ_A, log α) (A + 1), for any n × n W
/// and the noise-free K = K(X, X). This is what a likelihood gradient
/// ½ tr((K_y⁻¹ − ββᵀ) ∂K/∂θ) needs (MATH.md §1); the relations helper's joint
/// likelihood reuses it with its own W. Allocates one n × n product.
pub fn se_ard_weighted_traces(
    w: &DMatrix<f64>,
    k: &DMatrix<f64>,
    x: &DMatrix<f64>,
    hyper: &SeArdHyper,
) -> DVector<f64> {
    let p = w.component_mul(k);
    let offset = column_means(x);
    let xc = DMatrix::from_fn(x.nrows(), x.ncols(), |i, d| x[(i, d)] - offset[d]);
    let mut ws = TraceWorkspace::new(x.nrows(), x.ncols());
    weighted_traces_from_p(&p, &xc, &hyper.log_lengthscales, &mut ws)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{random_vector, rel_err, rng};

    fn hyper(a: usize, seed: u64) -> SeArdHyper {
        let mut r = rng(seed);
        SeArdHyper {
            log_lengthscales: random_vector(&mut r, a, 0.3),
            log_signal_std: 0.2,
            log_noise_std: -2.0,
        }
    }

    /// Reference: the kernel formula evaluated entry by entry.
    #[test]
    fn cross_kernel_matches_naive_double_loop() {
        let mut r = rng(3);
        let h = hyper(3, 4);
        let x = DMatrix::from_fn(7, 3, |_, _| 5.0 + random_vector(&mut r, 1, 1.0)[0]);
        let y = DMatrix::from_fn(4, 3, |_, _| 5.0 + random_vector(&mut r, 1, 1.0)[0]);
        let k = se_ard_cross(&x, &y, &h);
        let il = h.inv_lengthscales_sq();
        let naive = DMatrix::from_fn(7, 4, |i, j| {
            let mut q = 0.0;
            for d in 0..3 {
                q += (x[(i, d)] - y[(j, d)]).powi(2) * il[d];
            }
            h.signal_var() * (-0.5 * q).exp()
        });
        assert!(rel_err(&k, &naive) < 1e-12);
        let g = se_ard_gram(&x, &h);
        assert!(rel_err(&g, &se_ard_cross(&x, &x, &h)) < 1e-12);
        assert_eq!(g, g.transpose());
        assert!(se_ard_diag(&x, &h).iter().all(|&v| v == h.signal_var()));
    }

    /// Reference: the full Gram matrix (itself checked against the naive
    /// double loop above); the upper triangle is not written.
    #[test]
    fn lower_gram_matches_full_gram() {
        let mut r = rng(9);
        let h = hyper(3, 10);
        let x = DMatrix::from_fn(25, 3, |_, _| random_vector(&mut r, 1, 1.0)[0]);
        let offset = column_means(&x);
        let mut xs = DMatrix::zeros(25, 3);
        scale_inputs_into(&x, &offset, &h.log_lengthscales, &mut xs);
        let mut lower = DMatrix::from_element(25, 25, -1.0);
        let mut norms = vec![0.0; 25];
        se_ard_gram_lower_from_scaled_into(&xs, h.signal_var(), &mut norms, &mut lower);
        let full = se_ard_gram(&x, &h);
        for j in 0..25 {
            for i in 0..25 {
                if i >= j {
                    assert!((lower[(i, j)] - full[(i, j)]).abs() < 1e-13 * h.signal_var());
                } else {
                    assert_eq!(lower[(i, j)], -1.0);
                }
            }
        }
    }

    /// Invariant: a kernel matrix is positive semi-definite (eigenvalues
    /// ≥ −1e-10·α² n), also with duplicated points.
    #[test]
    fn gram_matrix_is_psd() {
        let mut r = rng(5);
        let mut x = DMatrix::from_fn(30, 2, |_, _| random_vector(&mut r, 1, 1.0)[0]);
        for d in 0..2 {
            x[(29, d)] = x[(0, d)];
        }
        let h = hyper(2, 6);
        let k = se_ard_gram(&x, &h);
        let eig = k.symmetric_eigenvalues();
        assert!(eig.min() > -1e-10 * h.signal_var() * 30.0, "{}", eig.min());
    }

    /// Reference: the explicit derivative matrices (themselves checked by
    /// central differences of the Gram matrix) contracted with a random W.
    #[test]
    fn weighted_traces_match_explicit_derivatives() {
        let mut r = rng(7);
        let (n, a) = (12, 3);
        let x = DMatrix::from_fn(n, a, |_, _| 3.0 + random_vector(&mut r, 1, 1.0)[0]);
        let w = DMatrix::from_fn(n, n, |_, _| random_vector(&mut r, 1, 1.0)[0]);
        let h = hyper(a, 8);
        let k = se_ard_gram(&x, &h);
        let t = se_ard_weighted_traces(&w, &k, &x, &h);
        let eps = 1e-6;
        for d in 0..a {
            let dk = se_ard_lengthscale_derivative(&x, &k, &h, d);
            let mut hp = h.clone();
            let mut hm = h.clone();
            hp.log_lengthscales[d] += eps;
            hm.log_lengthscales[d] -= eps;
            let fd = (se_ard_gram(&x, &hp) - se_ard_gram(&x, &hm)) / (2.0 * eps);
            assert!(rel_err(&dk, &fd) < 1e-7);
            let explicit = w.component_mul(&dk).sum();
            assert!((t[d] - explicit).abs() < 1e-10 * (1.0 + explicit.abs()));
        }
        let explicit_alpha = 2.0 * w.component_mul(&k).sum();
        assert!((t[a] - explicit_alpha).abs() < 1e-10 * (1.0 + explicit_alpha.abs()));
    }
}
