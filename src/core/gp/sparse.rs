//! Sparse GPs in FITC form (Snelson & Ghahramani, NIPS 2006; PILCO
//! `gp/train.m` with `dynmodel.induce`, `gp/gp2.m`) and the one entry point
//! [`fit`] that chooses the full GP or FITC.
//!
//! With M inducing inputs U, K_mm = K(U, U), K_mn = K(U, X), Q_nn = K_nm K_mm⁻¹ K_mn
//! and Λ = diag(K_nn − Q_nn) + σ_ε² I (n × n diagonal), the FITC predictive
//! form used by prediction and moment matching (MATH.md §2) is
//!
//!     B     = K_mm + K_mn Λ⁻¹ K_nm                       (M × M)
//!     β     = B⁻¹ K_mn Λ⁻¹ y                             (M)
//!     inv_k = K_mm⁻¹ − B⁻¹                               (M × M)
//!
//! so the support points are U. Numerically, with K_mm = L_m L_mᵀ,
//! V = L_m⁻¹ K_mn and A = I + V Λ⁻¹ Vᵀ: B = L_m A L_mᵀ,
//! β = L_m⁻ᵀ A⁻¹ V Λ⁻¹ y, inv_k = L_m⁻ᵀ (I − A⁻¹) L_m⁻¹, never forming B.
//! Cost O(n M² + M³) per output.
//!
//! Hyperparameters: trained with the full GP on a seeded random subset of the
//! data (PILCO trains on a subset too). Inducing inputs: chosen from the data
//! by seeded k-means++ seeding (D² sampling) in length-scale-scaled space,
//! which spreads them over the data and never picks a duplicate. They are not
//! optimised further (see [`SparseOptions::optimise_inducing`]).

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::kernel::se_ard_cross;
use super::predict::{validate_data, validate_hyper};
use super::train::{TrainedGp, TrainingOptions, parallel_map, train_gp};
use super::{PredictiveGp, PredictiveOutput, SeArdHyper};
use crate::core::CoreError;
use crate::core::linalg::{Cholesky, gemm, view};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// When and how [`fit`] goes sparse.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseOptions {
    /// Use FITC when n exceeds this.
    pub threshold: usize,
    /// Number of inducing inputs M (fewer if the data has fewer distinct
    /// points).
    pub inducing: usize,
    /// Size of the random subset the hyperparameters are trained on.
    pub subset: usize,
    /// Optimise the inducing inputs on the FITC likelihood. Not implemented
    /// yet: `true` is refused with `InvalidSpec` rather than silently ignored.
    pub optimise_inducing: bool,
    /// Seed of the subset and inducing-input choice.
    pub seed: u64,
}

impl Default for SparseOptions {
    fn default() -> Self {
        Self {
            threshold: 800,
            inducing: 250,
            subset: 500,
            optimise_inducing: false,
            seed: 0,
        }
    }
}

/// What the FITC stage of [`fit`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseSummary {
    /// Points the hyperparameters were trained on.
    pub subset: usize,
    /// Inducing inputs actually used (M).
    pub inducing: usize,
    /// FITC negative log marginal likelihood on all n points, per output.
    pub fitc_nlml: Vec<f64>,
    /// Jitter added to K_mm per output (0 if none).
    pub jitter: Vec<f64>,
}

/// One output's FITC predictive form (module docs) and its FITC nlml,
/// ½ log|Q_nn + Λ| + ½ yᵀ(Q_nn + Λ)⁻¹y + (n/2) log 2π, evaluated with the
/// determinant lemma and Woodbury identity in O(n M²).
///
/// Shapes: `inputs` n × A, `y` n, `inducing` M × A. Returns
/// (output with β (M) and `inv_k` (M × M), nlml, jitter on K_mm).
pub fn fitc_output(
    inputs: &DMatrix<f64>,
    y: &DVector<f64>,
    inducing: &DMatrix<f64>,
    hyper: &SeArdHyper,
) -> Result<(PredictiveOutput, f64, f64), CoreError> {
    let n = inputs.nrows();
    let m = inducing.nrows();
    if y.len() != n {
        return Err(CoreError::DimensionMismatch {
            what: "FITC targets",
            expected: n,
            got: y.len(),
        });
    }
    if inducing.ncols() != inputs.ncols() {
        return Err(CoreError::DimensionMismatch {
            what: "FITC inducing input dimension",
            expected: inputs.ncols(),
            got: inducing.ncols(),
        });
    }
    let signal_var = hyper.signal_var();
    let noise_var = hyper.noise_var();
    let kmm = se_ard_cross(inducing, inducing, hyper);
    let lm = Cholesky::factor(&kmm, "K_mm (inducing kernel matrix)")?;
    // V = L_m⁻¹ K_mn (M × n).
    let mut v = se_ard_cross(inducing, inputs, hyper);
    lm.solve_lower_in_place(&mut v);
    // Λ_ii = σ_ε² + max(α² − Q_ii, 0).
    let lambda = DVector::from_fn(n, |i, _| {
        let q = v.column(i).norm_squared();
        noise_var + (signal_var - q).max(0.0)
    });
    // V Λ^(−½) and A = I + V Λ⁻¹ Vᵀ.
    let mut vs = v.clone();
    for i in 0..n {
        let s = lambda[i].sqrt().recip();
        vs.column_mut(i).scale_mut(s);
    }
    let mut a = DMatrix::identity(m, m);
    gemm(&mut a, 1.0, 1.0, view(&vs), view(&vs).transpose());
    let la = Cholesky::factor(&a, "FITC I + V Λ⁻¹ Vᵀ")?;
    // r = V Λ⁻¹ y; β = L_m⁻ᵀ A⁻¹ r.
    let y_over_l = y.component_div(&lambda);
    let r = &v * &y_over_l;
    let mut beta_m = DMatrix::from_column_slice(m, 1, r.as_slice());
    // nlml pieces: c = L_a⁻¹ r.
    let mut c = beta_m.clone();
    la.solve_lower_in_place(&mut c);
    la.solve_in_place(&mut beta_m);
    lm.solve_upper_in_place(&mut beta_m);
    let beta = DVector::from_column_slice(beta_m.as_slice());
    // inv_k = L_m⁻ᵀ (I − A⁻¹) L_m⁻¹.
    let mut w = la.inverse();
    w.neg_mut();
    for i in 0..m {
        w[(i, i)] += 1.0;
    }
    lm.solve_upper_in_place(&mut w); // L_m⁻ᵀ W
    let mut inv_k = w.transpose(); // W L_m⁻¹
    lm.solve_upper_in_place(&mut inv_k); // L_m⁻ᵀ W L_m⁻¹
    let sym = (&inv_k + inv_k.transpose()) * 0.5;
    let quad = y.dot(&y_over_l) - c.norm_squared();
    let log_det = lambda.iter().map(|l| l.ln()).sum::<f64>() + la.log_det();
    let nlml = 0.5 * quad + 0.5 * log_det + 0.5 * n as f64 * LN_2PI;
    if !nlml.is_finite() || beta.iter().any(|b| !b.is_finite()) {
        return Err(CoreError::NonFinite {
            what: "FITC weights β",
        });
    }
    Ok((
        PredictiveOutput {
            hyper: hyper.clone(),
            beta,
            inv_k: sym,
        },
        nlml,
        lm.jitter(),
    ))
}

/// Choose up to `m` inducing inputs among the rows of `inputs` (n × A) by
/// k-means++ seeding (Arthur & Vassilvitskii 2007): the first uniformly, each
/// next with probability ∝ its squared distance to the nearest chosen one,
/// distances measured after dividing dimension d by `scale[d]`. Duplicates of
/// chosen points have distance 0 and are never picked, so fewer than `m` rows
/// are returned when the data has fewer distinct points. Seeded, O(n m A).
pub fn select_inducing(
    inputs: &DMatrix<f64>,
    m: usize,
    scale: &DVector<f64>,
    seed: u64,
) -> DMatrix<f64> {
    let (n, a) = inputs.shape();
    let m = m.min(n);
    if m == 0 {
        return DMatrix::zeros(0, a);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let inv: Vec<f64> = (0..a).map(|d| 1.0 / scale[d]).collect();
    let dist2 = |i: usize, j: usize| -> f64 {
        (0..a)
            .map(|d| ((inputs[(i, d)] - inputs[(j, d)]) * inv[d]).powi(2))
            .sum()
    };
    let mut chosen = Vec::with_capacity(m);
    let first = rng.random_range(0..n);
    chosen.push(first);
    let mut d2: Vec<f64> = (0..n).map(|i| dist2(i, first)).collect();
    while chosen.len() < m {
        let total: f64 = d2.iter().sum();
        if total.is_nan() || total <= 0.0 || total.is_infinite() {
            break;
        }
        let mut u = rng.random::<f64>() * total;
        let mut pick = None;
        for (i, &w) in d2.iter().enumerate() {
            if w > 0.0 {
                pick = Some(i);
                if u < w {
                    break;
                }
                u -= w;
            }
        }
        let Some(p) = pick else { break };
        chosen.push(p);
        for (i, di) in d2.iter_mut().enumerate() {
            let dn = dist2(i, p);
            if dn < *di {
                *di = dn;
            }
        }
    }
    DMatrix::from_fn(chosen.len(), a, |r, d| inputs[(chosen[r], d)])
}

/// The distance scale per input dimension used to choose inducing inputs
/// shared by several outputs: (mean over outputs of ℓ_ed⁻²)^(−½) (A).
pub fn inducing_scale(hypers: &[SeArdHyper], a: usize) -> DVector<f64> {
    DVector::from_fn(a, |d, _| {
        let mean_inv = hypers
            .iter()
            .map(|h| (-2.0 * h.log_lengthscales[d]).exp())
            .sum::<f64>()
            / hypers.len().max(1) as f64;
        mean_inv.sqrt().recip()
    })
}

/// A seeded random subset of `k` of the indices 0..n (sorted).
pub fn random_subset(n: usize, k: usize, seed: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut idx: Vec<usize> = rand::seq::index::sample(&mut rng, n, k.min(n)).into_vec();
    idx.sort_unstable();
    idx
}

/// The FITC predictive GP for given hyperparameters (one set per output) and
/// inducing inputs (M × A); data `inputs` n × A, `targets` n × E. Outputs are
/// built in parallel on up to `threads` threads. Returns the GP and, per
/// output, (FITC nlml, jitter on K_mm).
pub fn fitc_from_hyperparameters(
    inputs: &DMatrix<f64>,
    targets: &DMatrix<f64>,
    inducing: &DMatrix<f64>,
    hypers: &[SeArdHyper],
    threads: usize,
) -> Result<(PredictiveGp, Vec<(f64, f64)>), CoreError> {
    validate_data(inputs, targets)?;
    if hypers.len() != targets.ncols() {
        return Err(CoreError::DimensionMismatch {
            what: "GP hyperparameter sets (one per output)",
            expected: targets.ncols(),
            got: hypers.len(),
        });
    }
    for h in hypers {
        validate_hyper(h, inputs.ncols())?;
    }
    if inducing.nrows() == 0 {
        return Err(CoreError::NotEnoughData {
            reason: "FITC needs at least one inducing input".into(),
        });
    }
    if inducing.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite {
            what: "FITC inducing inputs",
        });
    }
    let built = parallel_map(targets.ncols(), threads, |e| {
        let y = targets.column(e).into_owned();
        fitc_output(inputs, &y, inducing, &hypers[e])
    })?;
    let mut outputs = Vec::with_capacity(built.len());
    let mut diag = Vec::with_capacity(built.len());
    for (o, nlml, jitter) in built {
        outputs.push(o);
        diag.push((nlml, jitter));
    }
    Ok((
        PredictiveGp {
            support: inducing.clone(),
            outputs,
        },
        diag,
    ))
}

/// Fit a GP to `inputs` (n × A) and `targets` (n × E): the full GP
/// ([`train_gp`]) when `sparse` is `None` or n ≤ `sparse.threshold`, else
/// FITC (module docs): hyperparameters trained on a seeded subset, M
/// inducing inputs chosen by k-means++ seeding, predictive form on all data.
/// The reports are those of the subset training; [`TrainedGp::sparse`] says
/// what the FITC stage did.
pub fn fit(
    inputs: &DMatrix<f64>,
    targets: &DMatrix<f64>,
    options: &TrainingOptions,
    sparse: Option<&SparseOptions>,
) -> Result<TrainedGp, CoreError> {
    let Some(sp) = sparse.filter(|s| inputs.nrows() > s.threshold) else {
        return train_gp(inputs, targets, options, None);
    };
    if sp.optimise_inducing {
        return Err(CoreError::InvalidSpec(
            "optimising FITC inducing inputs is not supported yet".into(),
        ));
    }
    if sp.inducing == 0 || sp.subset < 2 {
        return Err(CoreError::InvalidSpec(
            "FITC needs ≥ 1 inducing input and a training subset of ≥ 2 points".into(),
        ));
    }
    validate_data(inputs, targets)?;
    let n = inputs.nrows();
    let idx = random_subset(n, sp.subset, sp.seed);
    let sub_x = DMatrix::from_fn(idx.len(), inputs.ncols(), |r, d| inputs[(idx[r], d)]);
    let sub_y = DMatrix::from_fn(idx.len(), targets.ncols(), |r, e| targets[(idx[r], e)]);
    let trained = train_gp(&sub_x, &sub_y, options, None)?;
    let hypers: Vec<SeArdHyper> = trained.gp.outputs.iter().map(|o| o.hyper.clone()).collect();
    let scale = inducing_scale(&hypers, inputs.ncols());
    let inducing = select_inducing(inputs, sp.inducing, &scale, sp.seed.wrapping_add(1));
    let (gp, diag) =
        fitc_from_hyperparameters(inputs, targets, &inducing, &hypers, options.threads)?;
    Ok(TrainedGp {
        gp,
        reports: trained.reports,
        sparse: Some(SparseSummary {
            subset: idx.len(),
            inducing: inducing.nrows(),
            fitc_nlml: diag.iter().map(|d| d.0).collect(),
            jitter: diag.iter().map(|d| d.1).collect(),
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{rel_err, rng};
    use rand_distr::StandardNormal;

    fn data(n: usize, a: usize, seed: u64) -> (DMatrix<f64>, DMatrix<f64>) {
        let mut r = rng(seed);
        let x = DMatrix::from_fn(n, a, |_, _| r.sample::<f64, _>(StandardNormal));
        let y = DMatrix::from_fn(n, 2, |i, e| {
            (1.5 * x[(i, 0)]).sin() * (1.0 + e as f64)
                + 0.3 * x[(i, a - 1)]
                + 0.05 * r.sample::<f64, _>(StandardNormal)
        });
        (x, y)
    }

    fn hypers() -> Vec<SeArdHyper> {
        vec![
            SeArdHyper::from_slice(&[-0.2, 0.3, 0.0, -2.5]),
            SeArdHyper::from_slice(&[0.1, -0.1, 0.4, -2.0]),
        ]
    }

    /// Reference: the full GP. With M = n inducing inputs at the training
    /// inputs, Q_nn = K_nn, Λ = σ_ε² I and FITC is exact: same mean and
    /// variance at test points, and the FITC nlml equals the full nlml.
    #[test]
    fn fitc_with_all_points_reproduces_full_gp() {
        let (x, y) = data(40, 2, 51);
        let hs = hypers();
        let (full, fd) = PredictiveGp::from_hyperparameters(&x, &y, &hs).unwrap();
        let (fitc, diag) = fitc_from_hyperparameters(&x, &y, &x, &hs, 1).unwrap();
        let (z, _) = data(9, 2, 52);
        let (m1, v1) = full.predict(&z).unwrap();
        let (m2, v2) = fitc.predict(&z).unwrap();
        assert!(rel_err(&m1, &m2) < 1e-6, "{m1} {m2}");
        assert!(rel_err(&v1, &v2) < 1e-5, "{v1} {v2}");
        for (d, f) in diag.iter().zip(&fd.outputs) {
            assert!((d.0 - f.nlml).abs() < 1e-6 * f.nlml.abs().max(1.0));
        }
    }

    /// Reference: the FITC formulas written densely with nalgebra (explicit
    /// inverses of K_mm and B, n × n determinant and solve for the nlml) at
    /// M < n.
    #[test]
    fn fitc_matches_dense_formulas() {
        let (x, y) = data(35, 2, 53);
        let h = &hypers()[0];
        let u = select_inducing(&x, 8, &DVector::from_element(2, 1.0), 3);
        assert_eq!(u.nrows(), 8);
        let yv = y.column(0).into_owned();
        let (out, nlml, _) = fitc_output(&x, &yv, &u, h).unwrap();
        let kmm = se_ard_cross(&u, &u, h);
        let kmn = se_ard_cross(&u, &x, h);
        let kmm_inv = kmm.clone().try_inverse().unwrap();
        let qnn = kmn.transpose() * &kmm_inv * &kmn;
        let lambda = DVector::from_fn(35, |i, _| h.signal_var() - qnn[(i, i)] + h.noise_var());
        let lam_inv = DMatrix::from_diagonal(&lambda.map(|l| 1.0 / l));
        let b = &kmm + &kmn * &lam_inv * kmn.transpose();
        let b_inv = b.try_inverse().unwrap();
        let beta = &b_inv * &kmn * &lam_inv * &yv;
        let inv_k = &kmm_inv - &b_inv;
        assert!(
            rel_err(
                &DMatrix::from_column_slice(8, 1, out.beta.as_slice()),
                &DMatrix::from_column_slice(8, 1, beta.as_slice())
            ) < 1e-8
        );
        assert!(rel_err(&out.inv_k, &inv_k) < 1e-7);
        let cov = &qnn + DMatrix::from_diagonal(&lambda);
        let ch = cov.clone().cholesky().unwrap();
        let dense_nlml =
            0.5 * yv.dot(&ch.solve(&yv)) + ch.l().diagonal().map(f64::ln).sum() + 17.5 * LN_2PI;
        assert!((nlml - dense_nlml).abs() < 1e-8 * dense_nlml.abs().max(1.0));
    }

    /// Inducing selection: seeded (same seed, same points), spread (no
    /// duplicates chosen even when the data is all duplicates but for a few).
    #[test]
    fn inducing_selection_is_seeded_and_skips_duplicates() {
        let (x, _) = data(50, 2, 54);
        let s = DVector::from_element(2, 1.0);
        assert_eq!(
            select_inducing(&x, 10, &s, 7),
            select_inducing(&x, 10, &s, 7)
        );
        let dup = DMatrix::from_fn(60, 2, |i, d| x[(i % 3, d)]);
        let u = select_inducing(&dup, 10, &s, 7);
        assert_eq!(u.nrows(), 3);
    }

    /// `fit` chooses the full GP at or below the threshold and FITC above it;
    /// the FITC model predicts the data-generating function about as well as
    /// the noise level allows (reference: the noiseless function on test
    /// points, RMS error < 0.1 against a signal of RMS ~1).
    #[test]
    fn fit_switches_to_fitc_above_threshold() {
        let (x, y) = data(300, 2, 55);
        let options = TrainingOptions {
            max_iterations: 40,
            threads: 2,
            ..TrainingOptions::default()
        };
        let sp = SparseOptions {
            threshold: 250,
            inducing: 40,
            subset: 120,
            ..SparseOptions::default()
        };
        let t = fit(&x, &y, &options, Some(&sp)).unwrap();
        let summary = t.sparse.as_ref().unwrap();
        assert_eq!((summary.subset, summary.inducing), (120, 40));
        assert_eq!(t.gp.n_support(), 40);
        let mut r = rng(56);
        let z = DMatrix::from_fn(50, 2, |_, _| 0.8 * r.sample::<f64, _>(StandardNormal));
        let (m, v) = t.gp.predict(&z).unwrap();
        let truth = DMatrix::from_fn(50, 2, |i, e| {
            (1.5 * z[(i, 0)]).sin() * (1.0 + e as f64) + 0.3 * z[(i, 1)]
        });
        let rms = ((&m - &truth).norm_squared() / 100.0).sqrt();
        assert!(rms < 0.1, "rms {rms}");
        assert!(v.iter().all(|v| v.is_finite() && *v >= 0.0));
        let (xs, ys) = (x.rows(0, 100).into_owned(), y.rows(0, 100).into_owned());
        let full = fit(&xs, &ys, &options, Some(&sp)).unwrap();
        assert!(full.sparse.is_none());
        assert_eq!(full.gp.n_support(), 100);
        let refused = fit(
            &x,
            &y,
            &options,
            Some(&SparseOptions {
                optimise_inducing: true,
                ..sp
            }),
        );
        assert!(matches!(refused, Err(CoreError::InvalidSpec(_))));
    }
}
