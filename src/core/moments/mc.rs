//! Monte Carlo reference moments for Gaussian-input blocks (tests only).
//!
//! Samples z = m + L ξ (s = L Lᵀ, ξ ~ N(0, I)), pushes them through a
//! deterministic map f and estimates E[f], cov(f) and the input–output
//! covariance in whitened coordinates, X = E[ξ (f − E f)ᵀ] = Lᵀ C (because
//! cov(z, f) = s C = L Lᵀ C). Comparing Lᵀ C instead of C keeps the sampling
//! error of every compared entry well conditioned. Each estimate comes with
//! its per-entry standard error, so tests state their tolerance as a number
//! of standard errors.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::StandardNormal;

use super::Moments;
use super::testing::rng;

/// Monte Carlo estimates with per-entry standard errors.
pub struct McMoments {
    pub mean: DVector<f64>,
    pub mean_se: DVector<f64>,
    pub cov: DMatrix<f64>,
    pub cov_se: DMatrix<f64>,
    /// E[ξ (f − E f)ᵀ] (A × E), to compare with Lᵀ C.
    pub white_io: DMatrix<f64>,
    pub white_io_se: DMatrix<f64>,
    /// The Cholesky factor L of s used for sampling.
    pub chol: DMatrix<f64>,
}

/// Draws `n` samples of f(z), z ~ N(m, s) (s SPD), with a seeded RNG.
pub fn monte_carlo(
    f: &dyn Fn(&DVector<f64>) -> DVector<f64>,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    n: usize,
    seed: u64,
) -> McMoments {
    let a = m.len();
    let l = s.clone().cholesky().expect("SPD covariance").l();
    let mut r = rng(seed);
    let mut xi = DMatrix::<f64>::zeros(a, n);
    let mut fs: Option<DMatrix<f64>> = None;
    for k in 0..n {
        let x = DVector::from_fn(a, |_, _| r.sample::<f64, _>(StandardNormal));
        let z = m + &l * &x;
        let y = f(&z);
        let fm = fs.get_or_insert_with(|| DMatrix::zeros(y.len(), n));
        fm.set_column(k, &y);
        xi.set_column(k, &x);
    }
    let fs = fs.expect("at least one sample");
    let e = fs.nrows();
    let nf = n as f64;
    let mean = DVector::from_fn(e, |i, _| fs.row(i).sum() / nf);
    let centred = DMatrix::from_fn(e, n, |i, k| fs[(i, k)] - mean[i]);
    let mean_se = DVector::from_fn(e, |i, _| (centred.row(i).norm_squared() / nf / nf).sqrt());
    let stat = |u: &dyn Fn(usize) -> f64| {
        let mut sum = 0.0;
        let mut sq = 0.0;
        for k in 0..n {
            let w = u(k);
            sum += w;
            sq += w * w;
        }
        let mu = sum / nf;
        (mu, ((sq / nf - mu * mu).max(0.0) / nf).sqrt())
    };
    let mut cov = DMatrix::zeros(e, e);
    let mut cov_se = DMatrix::zeros(e, e);
    for i in 0..e {
        for j in 0..e {
            let (v, se) = stat(&|k| centred[(i, k)] * centred[(j, k)]);
            cov[(i, j)] = v;
            cov_se[(i, j)] = se;
        }
    }
    let mut white_io = DMatrix::zeros(a, e);
    let mut white_io_se = DMatrix::zeros(a, e);
    for p in 0..a {
        for j in 0..e {
            let (v, se) = stat(&|k| xi[(p, k)] * centred[(j, k)]);
            white_io[(p, j)] = v;
            white_io_se[(p, j)] = se;
        }
    }
    McMoments {
        mean,
        mean_se,
        cov,
        cov_se,
        white_io,
        white_io_se,
        chol: l,
    }
}

/// Asserts every entry of the analytic moments lies within `k` standard
/// errors (plus `abs` for entries whose sampling error vanishes) of the
/// Monte Carlo estimate: mean, covariance and Lᵀ C.
pub fn assert_close_to_mc(an: &Moments, mc: &McMoments, k: f64, abs: f64) {
    let check = |name: &str, a: &DMatrix<f64>, b: &DMatrix<f64>, se: &DMatrix<f64>| {
        for i in 0..a.nrows() {
            for j in 0..a.ncols() {
                let d = (a[(i, j)] - b[(i, j)]).abs();
                assert!(
                    d <= k * se[(i, j)] + abs,
                    "{name}[{i},{j}]: analytic {} vs Monte Carlo {} (se {})",
                    a[(i, j)],
                    b[(i, j)],
                    se[(i, j)]
                );
            }
        }
    };
    check(
        "mean",
        &DMatrix::from_column_slice(an.mean.len(), 1, an.mean.as_slice()),
        &DMatrix::from_column_slice(mc.mean.len(), 1, mc.mean.as_slice()),
        &DMatrix::from_column_slice(mc.mean.len(), 1, mc.mean_se.as_slice()),
    );
    check("cov", &an.cov, &mc.cov, &mc.cov_se);
    let white = mc.chol.transpose() * &an.io;
    check("Lᵀ C", &white, &mc.white_io, &mc.white_io_se);
}
