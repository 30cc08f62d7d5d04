//! Sparse GPs in FITC form (Snelson & Ghahramani, NIPS 2006; PILCO
//! `gp/train.m` with `dynmodel.induce`, `gp/gp2.m`) and the one entry point
//! [`fit`] that chooses the full GP or FITC.
//!
//! With M inducing inputs U, K_mm = K(U, U) + δI (a ridge δ = [`FITC_RIDGE`]
//! α², see there), K_mn = K(U, X), Q_nn = K_nm K_mm⁻¹ K_mn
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
//! which spreads them over the data and never picks a duplicate. Optionally
//! ([`SparseOptions::optimise_inducing`]) they are then moved to minimise
//! the FITC nlml of all data at the fixed hyperparameters, with its analytic
//! gradient ([`FitcInducingNlml`], [`optimise_inducing`]), as PILCO's
//! `gp/train.m` does with `gp/fitc.m`.

use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::kernel::{
    column_means, scale_inputs_into, se_ard_cross, se_ard_from_scaled_into,
    se_ard_gram_from_scaled_into,
};
use super::predict::{PER_OUTPUT, validate_data, validate_hyper, validate_hypers};
pub use super::report::{InducingOptimisation, SparseSummary};
use super::train::{TrainedGp, TrainingOptions, parallel_map, train_gp};
use super::{PredictiveGp, PredictiveOutput, SeArdHyper};
use crate::core::CoreError;
use crate::core::linalg::{Cholesky, gemm, gemm_lower, view};
use crate::core::optimize::{Options, minimize};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// When and how [`fit`] goes sparse: the one sparse-settings type from
/// request to core (HTTP bodies, CLI flags, stored rows and checkpoints all
/// convert into it once; its defaults are the only sparse defaults).
///
/// Stored as JSON with every field optional (missing ones take
/// [`SparseOptions::default`]), so rows written before a field existed keep
/// decoding; fields at their default that only some callers set
/// (`optimise_inducing`, `inducing_iterations`, `seed`) are left out when
/// serialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SparseOptions {
    /// Use FITC when n exceeds this.
    pub threshold: usize,
    /// Number of inducing inputs M (fewer if the data has fewer distinct
    /// points).
    pub inducing: usize,
    /// Size of the random subset the hyperparameters are trained on.
    pub subset: usize,
    /// Optimise the inducing inputs on the FITC likelihood of all data
    /// after seeding them ([`optimise_inducing`], PILCO `gp/train.m`).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub optimise_inducing: bool,
    /// L-BFGS iteration budget of that optimisation.
    #[serde(skip_serializing_if = "is_default_inducing_iterations")]
    pub inducing_iterations: u64,
    /// Seed of the subset and inducing-input choice (the inducing inputs use
    /// `seed + 1`). A learning run adds its own seed to it
    /// ([`SparseOptions::seeded_by`]), so the default 0 gives each run its
    /// own choice.
    #[serde(skip_serializing_if = "is_zero")]
    pub seed: u64,
}

/// The default L-BFGS budget of the inducing-input optimisation.
const DEFAULT_INDUCING_ITERATIONS: u64 = 50;

fn is_default_inducing_iterations(n: &u64) -> bool {
    *n == DEFAULT_INDUCING_ITERATIONS
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl SparseOptions {
    /// Refuses options FITC cannot run with, naming the field: no inducing
    /// input, a hyperparameter-training subset of fewer than 2 points, or
    /// more inducing inputs than that subset (M inducing inputs are worth
    /// no more than the points their hyperparameters were fitted on).
    pub fn check(&self) -> Result<(), CoreError> {
        if self.inducing == 0 {
            return Err(CoreError::InvalidSpec(
                "sparse.inducing: must be at least 1".into(),
            ));
        }
        if self.subset < 2 {
            return Err(CoreError::InvalidSpec(format!(
                "sparse.subset: must be at least 2, got {}",
                self.subset
            )));
        }
        if self.inducing > self.subset {
            return Err(CoreError::InvalidSpec(format!(
                "sparse.inducing: {} inducing inputs exceed the {} transitions of sparse.subset the hyperparameters are trained on",
                self.inducing, self.subset
            )));
        }
        Ok(())
    }

    /// These options in a learning run with `run_seed`: the seed becomes
    /// `run_seed + seed` (wrapping), the other fields stay.
    pub fn seeded_by(self, run_seed: u64) -> Self {
        Self {
            seed: run_seed.wrapping_add(self.seed),
            ..self
        }
    }
}

impl Default for SparseOptions {
    /// Above 400 transitions (the pendulum's fifth iteration), 250 inducing
    /// inputs, hyperparameters from a subset of 400, seeded inducing inputs
    /// not optimised.
    fn default() -> Self {
        Self {
            threshold: 400,
            inducing: 250,
            subset: 400,
            optimise_inducing: false,
            inducing_iterations: DEFAULT_INDUCING_ITERATIONS,
            seed: 0,
        }
    }
}

/// One output's FITC predictive form (module docs) and its FITC nlml,
/// ½ log|Q_nn + Λ| + ½ yᵀ(Q_nn + Λ)⁻¹y + (n/2) log 2π, evaluated with the
/// determinant lemma and Woodbury identity in O(n M²).
///
/// Shapes: `inputs` n × A, `y` n, `inducing` M × A. Returns
/// (output with β (M) and `inv_k` (M × M), nlml, jitter on K_mm).
///
/// K_mm carries the ridge δ = [`FITC_RIDGE`] α² (module docs).
pub fn fitc_output(
    inputs: &DMatrix<f64>,
    y: &DVector<f64>,
    inducing: &DMatrix<f64>,
    hyper: &SeArdHyper,
) -> Result<(PredictiveOutput, f64, f64), CoreError> {
    fitc_output_with_ridge(inputs, y, inducing, hyper, FITC_RIDGE * hyper.signal_var())
}

/// The ridge δ on K_mm's diagonal, relative to α² (δ = `FITC_RIDGE` · α²),
/// as PILCO's `gp/gp1.m` and `gp/fitc.m` (`ridge = 1e-6`, absolute) and
/// GPflow's jitter do. Equivalently the inducing values are observed with
/// noise variance δ, so FITC stays a proper GP approximation.
///
/// Why: without it, inducing inputs that are close on the scale of long
/// length-scales make K_mm nearly singular (Cholesky pivots down to 1e-6 of
/// α, trained pendulum models), and `inv_k` = K_mm⁻¹ − B⁻¹ gets entries of
/// 1e7/α². Moment matching (MATH.md §2, [`crate::core::moments::gp`]) forms
/// α² − tr(inv_k Q) with Q_ij up to α⁴, whose entries are exponentials with
/// independent rounding errors; no re-association of that sum (for example
/// whitening, tr(W L⁻¹QL⁻ᵀ) with W = I − A⁻¹, which is the same sum over
/// the same rounded Q_ij) removes it, so S_aa carried relative noise of
/// 8e-4 and finite differences of J could not check dJ/dψ. The noise is
/// proportional to the entries of `inv_k`, which the ridge bounds by ~1/δ.
///
/// Why this size: measured on the FITC pendulum models of the propagation
/// model tests (`experiment/core_tests/propagate_model.rs`; M = 30, n = 240,
/// α ≈ 7.5) with the moment code's exponent kept O(1): relative round-off
/// of S_aa 2e-4 / 3e-6 / 9e-7 / 2e-7 and FD error of dJ/dψ 9e-4 / 1.5e-5 /
/// 5e-6 / 2e-6 at ridge 0 / 1e-10 / 1e-9 / 1e-8 · α²; the M = n model (which equals the full GP
/// without the ridge) moves from the full GP by 2.6e-4 / 2.6e-4 / 2.6e-4 /
/// 1.0e-3 of its variance (the 2.6e-4 is round-off). 1e-9 is the largest
/// ridge that leaves M = n at that round-off floor; PILCO's 1e-6 would move
/// it by 9 %. The point variance of the ridged pendulum model differs from
/// the ridge-free one by ≤ 0.4 % (computed without `inv_k`, by whitened
/// triangular solves; `tests::ridge_makes_fitc_moments_smooth_at_little_model_change`
/// checks the same on a synthetic problem).
pub const FITC_RIDGE: f64 = 1e-9;

/// [`fitc_output`] with an explicit absolute ridge δ ≥ 0 added to K_mm's
/// diagonal (δ = 0: the textbook FITC form). Same shapes and result.
pub fn fitc_output_with_ridge(
    inputs: &DMatrix<f64>,
    y: &DVector<f64>,
    inducing: &DMatrix<f64>,
    hyper: &SeArdHyper,
    ridge: f64,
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
    let mut kmm = se_ard_cross(inducing, inducing, hyper);
    for i in 0..m {
        kmm[(i, i)] += ridge;
    }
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

/// Workspace for the FITC negative log marginal likelihood of one output and
/// its gradient with respect to the inducing inputs U (M × A), at fixed
/// hyperparameters, on data X (n × A), y (n). PILCO `gp/fitc.m` (after
/// Snelson's SPGP code) computes the same quantity; this is our own
/// derivation, O(n M² + M³ + n M A) per evaluation, never forming n × n.
/// K_mm carries the ridge of [`fitc_output`] (a constant, so dK_mm is
/// unchanged), so the value equals `fitc_output`'s nlml.
///
/// With Σ = Q + Λ, Q = K_nm K_mm⁻¹ K_mn, Λ = diag(K_nn − Q) + σ_ε² I (the
/// diagonal of K_nn is α², fixed), nlml = ½ yᵀΣ⁻¹y + ½ log|Σ| + (n/2) log 2π,
/// and W = Σ⁻¹ − ββᵀ (β = Σ⁻¹y):
///
///     dnlml = ½ tr(W dΣ) = ½ tr(W̃ dQ),   W̃ = W − Diag(c ∘ diag W)
///
/// (c_i = 1 where the clamp Λ_ii ≥ σ_ε² is inactive, else 0). With
/// R = K_mm⁻¹ K_mn (M × n), dQ = dK_nm R + Rᵀ dK_mn − Rᵀ dK_mm R, so
///
///     dnlml = Σ_pi F_pi dK_mn,pi − ½ Σ_pk H_pk dK_mm,pk,   F = R W̃ (M × n),  H = F Rᵀ (M × M)
///
/// and, with ∂K(u_p, x)/∂u_pd = K(u_p, x) (x_d − u_pd)/ℓ_d²,
///
///     ∂nlml/∂u_pd = [Σ_i (F∘K_mn)_pi (x_id − u_pd) + Σ_k (H∘K_mm)_pk (u_pd − u_kd)] / ℓ_d².
///
/// Numerically (module docs: K_mm = L_m L_mᵀ, V = L_m⁻¹K_mn, A = I + VΛ⁻¹Vᵀ):
/// VΣ⁻¹ = T := A⁻¹VΛ⁻¹, diag Σ⁻¹_i = (1 − v_iᵀt_i)/Λ_ii, β = Λ⁻¹y − Tᵀ(VΛ⁻¹y),
/// F = L_m⁻ᵀ G with G = V W̃ = T − (Vβ)βᵀ − V Diag(c ∘ diag W), and
/// H = L_m⁻ᵀ (G Vᵀ) L_m⁻¹. A jitter δ that K_mm needed is held fixed (the
/// derivative is that of the jittered K_mm + δI, whose dK_mm is the same).
#[derive(Debug, Clone)]
pub struct FitcInducingNlml {
    /// Hyperparameters (fixed).
    hyper: SeArdHyper,
    /// Column means of X: the offset both X and U are shifted by.
    offset: DVector<f64>,
    /// (X − offset) ∘ ℓ⁻¹ (n × A).
    xs: DMatrix<f64>,
    y: DVector<f64>,
    /// (U − offset) ∘ ℓ⁻¹ (M × A) of the current evaluation.
    us: DMatrix<f64>,
    /// K_mm (M × M, both triangles).
    kmm: DMatrix<f64>,
    lm: Cholesky,
    /// K_mn (M × n), then F ∘ K_mn.
    kmn: DMatrix<f64>,
    /// V = L_m⁻¹ K_mn (M × n).
    v: DMatrix<f64>,
    /// V Λ^(−½), then T = A⁻¹VΛ⁻¹, then G, then F (M × n).
    t: DMatrix<f64>,
    /// V Λ⁻¹ Vᵀ, then factored as A = I + VΛ⁻¹Vᵀ (M × M).
    a: DMatrix<f64>,
    la: Cholesky,
    /// G Vᵀ, then L_m⁻ᵀ G Vᵀ, then H ∘ K_mm (M × M).
    s: DMatrix<f64>,
    /// H (M × M).
    h: DMatrix<f64>,
    /// (F∘K_mn) X̃ and (H∘K_mm) Ũ (M × A).
    px: DMatrix<f64>,
    pu: DMatrix<f64>,
}

impl FitcInducingNlml {
    /// Workspace for data X (n × A), targets y (n), hyperparameters `hyper`
    /// and M inducing inputs. Errors: `DimensionMismatch` for inconsistent
    /// shapes, `NonFinite` for non-finite data.
    pub fn new(
        inputs: &DMatrix<f64>,
        y: &DVector<f64>,
        hyper: &SeArdHyper,
        m: usize,
    ) -> Result<Self, CoreError> {
        let (n, a) = inputs.shape();
        if y.len() != n {
            return Err(CoreError::DimensionMismatch {
                what: "FITC targets",
                expected: n,
                got: y.len(),
            });
        }
        validate_hyper(hyper, a)?;
        if inputs.iter().chain(y.iter()).any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "FITC training data",
            });
        }
        let offset = column_means(inputs);
        let mut xs = DMatrix::zeros(n, a);
        scale_inputs_into(inputs, &offset, &hyper.log_lengthscales, &mut xs);
        Ok(Self {
            hyper: hyper.clone(),
            offset,
            xs,
            y: y.clone(),
            us: DMatrix::zeros(m, a),
            kmm: DMatrix::zeros(m, m),
            lm: Cholesky::with_dim(m),
            kmn: DMatrix::zeros(m, n),
            v: DMatrix::zeros(m, n),
            t: DMatrix::zeros(m, n),
            a: DMatrix::zeros(m, m),
            la: Cholesky::with_dim(m),
            s: DMatrix::zeros(m, m),
            h: DMatrix::zeros(m, m),
            px: DMatrix::zeros(m, a),
            pu: DMatrix::zeros(m, a),
        })
    }

    /// The FITC nlml at inducing inputs `u` (M × A); its gradient
    /// ∂nlml/∂U (M × A) is added to `grad` (struct docs for the formulas).
    /// Errors: `DimensionMismatch`, `NonFinite`, or `NotPositiveDefinite`
    /// when K_mm cannot be factored even with jitter.
    pub fn evaluate(
        &mut self,
        u: &DMatrix<f64>,
        grad: &mut DMatrix<f64>,
    ) -> Result<f64, CoreError> {
        let (m, a) = self.us.shape();
        let n = self.xs.nrows();
        if u.shape() != (m, a) || grad.shape() != (m, a) {
            return Err(CoreError::DimensionMismatch {
                what: "FITC inducing inputs (M × A)",
                expected: m * a,
                got: u.len().min(grad.len()),
            });
        }
        if u.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "FITC inducing inputs",
            });
        }
        let signal_var = self.hyper.signal_var();
        let noise_var = self.hyper.noise_var();
        scale_inputs_into(u, &self.offset, &self.hyper.log_lengthscales, &mut self.us);
        se_ard_gram_from_scaled_into(&self.us, signal_var, &mut self.kmm);
        self.lm.refactor_shifted(
            &self.kmm,
            FITC_RIDGE * signal_var,
            "K_mm (inducing kernel matrix)",
        )?;
        se_ard_from_scaled_into(&self.us, &self.xs, signal_var, &mut self.kmn);
        self.v.copy_from(&self.kmn);
        self.lm.solve_lower_in_place(&mut self.v);
        // Λ and the clamp indicator c; T ← V Λ^(−½) for A.
        let mut lambda = DVector::zeros(n);
        let mut active = vec![false; n];
        for i in 0..n {
            let gap = signal_var - self.v.column(i).norm_squared();
            active[i] = gap > 0.0;
            lambda[i] = noise_var + gap.max(0.0);
        }
        for i in 0..n {
            let s = lambda[i].sqrt().recip();
            for r in 0..m {
                self.t[(r, i)] = self.v[(r, i)] * s;
            }
        }
        gemm_lower(&mut self.a, 1.0, view(&self.t), view(&self.t).transpose());
        self.la
            .refactor_shifted(&self.a, 1.0, "FITC I + V Λ⁻¹ Vᵀ")?;
        // r = V Λ⁻¹ y, c = L_a⁻¹ r: the nlml (as in `fitc_output`).
        let y_over_l = self.y.component_div(&lambda);
        let r = &self.v * &y_over_l;
        let mut c = DMatrix::from_column_slice(m, 1, r.as_slice());
        self.la.solve_lower_in_place(&mut c);
        let quad = self.y.dot(&y_over_l) - c.norm_squared();
        let log_det = lambda.iter().map(|l| l.ln()).sum::<f64>() + self.la.log_det();
        let nlml = 0.5 * quad + 0.5 * log_det + 0.5 * n as f64 * LN_2PI;
        // T = A⁻¹ V Λ⁻¹.
        for i in 0..n {
            let s = lambda[i].recip();
            for r in 0..m {
                self.t[(r, i)] = self.v[(r, i)] * s;
            }
        }
        self.la.solve_in_place(&mut self.t);
        // β = Λ⁻¹y − Tᵀr; diag W; G = T − (Vβ)βᵀ − V Diag(c ∘ diag W).
        let beta = DVector::from_fn(n, |i, _| y_over_l[i] - self.t.column(i).dot(&r));
        let vb = &self.v * &beta;
        for i in 0..n {
            let wd = if active[i] {
                let sigma_inv_ii = (1.0 - self.v.column(i).dot(&self.t.column(i))) / lambda[i];
                sigma_inv_ii - beta[i] * beta[i]
            } else {
                0.0
            };
            let bi = beta[i];
            for r in 0..m {
                self.t[(r, i)] -= vb[r] * bi + self.v[(r, i)] * wd;
            }
        }
        // S = G Vᵀ, then F = L_m⁻ᵀ G and H = L_m⁻ᵀ S L_m⁻¹ (symmetric).
        gemm(
            &mut self.s,
            0.0,
            1.0,
            view(&self.t),
            view(&self.v).transpose(),
        );
        self.lm.solve_upper_in_place(&mut self.t);
        self.lm.solve_upper_in_place(&mut self.s);
        self.h.tr_copy_from(&self.s);
        self.lm.solve_upper_in_place(&mut self.h);
        // P1 = F ∘ K_mn, P2 = H ∘ K_mm (H symmetrised).
        self.kmn.component_mul_assign(&self.t);
        for j in 0..m {
            for i in 0..m {
                let hij = 0.5 * (self.h[(i, j)] + self.h[(j, i)]);
                self.s[(i, j)] = hij * self.kmm[(i, j)];
            }
        }
        gemm(&mut self.px, 0.0, 1.0, view(&self.kmn), view(&self.xs));
        gemm(&mut self.pu, 0.0, 1.0, view(&self.s), view(&self.us));
        for p in 0..m {
            let row1: f64 = self.kmn.row(p).sum();
            let row2: f64 = self.s.row(p).sum();
            for d in 0..a {
                let inv_l = (-self.hyper.log_lengthscales[d]).exp();
                let up = self.us[(p, d)];
                grad[(p, d)] += inv_l * (self.px[(p, d)] - up * row1 + up * row2 - self.pu[(p, d)]);
            }
        }
        if !nlml.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "FITC nlml gradient (inducing inputs)",
            });
        }
        Ok(nlml)
    }
}

/// FITC nlml of one output and its gradient with respect to the inducing
/// inputs (M × A) at fixed hyperparameters: a one-off over
/// [`FitcInducingNlml`]. Shapes: `inputs` n × A, `y` n, `inducing` M × A.
pub fn fitc_nlml_inducing_gradient(
    inputs: &DMatrix<f64>,
    y: &DVector<f64>,
    inducing: &DMatrix<f64>,
    hyper: &SeArdHyper,
) -> Result<(f64, DMatrix<f64>), CoreError> {
    let mut ws = FitcInducingNlml::new(inputs, y, hyper, inducing.nrows())?;
    let mut grad = DMatrix::zeros(inducing.nrows(), inducing.ncols());
    let v = ws.evaluate(inducing, &mut grad)?;
    Ok((v, grad))
}

/// RMS move of an inducing input, in length-scales, of L-BFGS's first trial
/// step (the same device as GP training's first step, `train.rs`).
const INDUCING_FIRST_STEP: f64 = 0.1;

/// Σ_e nlml_e(U) and its gradient (M × A) over the per-output workspaces,
/// on up to `threads` scoped threads.
fn fitc_inducing_objective(
    workspaces: &mut [FitcInducingNlml],
    u: &DMatrix<f64>,
    threads: usize,
) -> Result<(f64, DMatrix<f64>), CoreError> {
    let (m, a) = u.shape();
    let run = |chunk: &mut [FitcInducingNlml]| -> Result<(f64, DMatrix<f64>), CoreError> {
        let mut grad = DMatrix::zeros(m, a);
        let mut total = 0.0;
        for ws in chunk {
            total += ws.evaluate(u, &mut grad)?;
        }
        Ok((total, grad))
    };
    let threads = threads.clamp(1, workspaces.len().max(1));
    if threads == 1 {
        return run(workspaces);
    }
    let per = workspaces.len().div_ceil(threads);
    let parts: Vec<Result<(f64, DMatrix<f64>), CoreError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = workspaces
            .chunks_mut(per)
            .map(|chunk| scope.spawn(move || run(chunk)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(CoreError::Optimisation("a FITC thread panicked".into()))
                })
            })
            .collect()
    });
    let mut total = 0.0;
    let mut grad = DMatrix::zeros(m, a);
    for part in parts {
        let (v, g) = part?;
        total += v;
        grad += g;
    }
    Ok((total, grad))
}

/// Optimise the inducing inputs U (M × A, shared by all outputs) to minimise
/// Σ_e FITC nlml_e(U) on all data, hyperparameters held fixed: PILCO
/// `gp/train.m` with `induce` (its `minimize(…, 'fitc', …)` step after the
/// hyperparameters are trained on a subset), with the analytic gradient of
/// [`FitcInducingNlml`] and the crate's L-BFGS ([`minimize`]), at most
/// `max_iterations` iterations.
///
/// Shapes: `inputs` n × A, `targets` n × E, `hypers` E sets, `inducing` the
/// start (M × A, e.g. from [`select_inducing`]), `scale` the per-dimension
/// length scale of the optimisation variables (A, e.g. [`inducing_scale`]):
/// L-BFGS works on (U − U₀)/scale, its first step moving each inducing input
/// by about [`INDUCING_FIRST_STEP`] length-scales. Returns the best U seen
/// (never worse than the start) and a report.
///
/// Errors: `DimensionMismatch` / `NonFinite` for bad arguments, the FITC
/// errors at the start, `Cancelled` when `cancel` is raised.
#[allow(clippy::too_many_arguments)]
pub fn optimise_inducing(
    inputs: &DMatrix<f64>,
    targets: &DMatrix<f64>,
    hypers: &[SeArdHyper],
    inducing: &DMatrix<f64>,
    scale: &DVector<f64>,
    max_iterations: u64,
    threads: usize,
    cancel: Option<&AtomicBool>,
) -> Result<(DMatrix<f64>, InducingOptimisation), CoreError> {
    validate_data(inputs, targets)?;
    let (m, a) = inducing.shape();
    if hypers.len() != targets.ncols() {
        return Err(CoreError::DimensionMismatch {
            what: "GP hyperparameter sets (one per output)",
            expected: targets.ncols(),
            got: hypers.len(),
        });
    }
    if a != inputs.ncols() || scale.len() != a {
        return Err(CoreError::DimensionMismatch {
            what: "FITC inducing input dimension",
            expected: inputs.ncols(),
            got: if a != inputs.ncols() { a } else { scale.len() },
        });
    }
    if m == 0 {
        return Err(CoreError::NotEnoughData {
            reason: "FITC needs at least one inducing input".into(),
        });
    }
    if scale.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        return Err(CoreError::NonFinite {
            what: "inducing-input scale",
        });
    }
    let mut workspaces = hypers
        .iter()
        .enumerate()
        .map(|(e, h)| FitcInducingNlml::new(inputs, &targets.column(e).into_owned(), h, m))
        .collect::<Result<Vec<_>, _>>()?;
    let (f0, g0) = fitc_inducing_objective(&mut workspaces, inducing, threads)?;
    // Variables z (M·A, column-major): U = U₀ + κ reshape(z) ∘ scale, so
    // ∂f/∂z_pd = κ scale_d ∂f/∂U_pd; κ² makes the first step's RMS move per
    // inducing input INDUCING_FIRST_STEP (in units of `scale`).
    let to_z = |g: &DMatrix<f64>, kappa: f64| {
        DVector::from_fn(m * a, |k, _| kappa * scale[k / m] * g[(k % m, k / m)])
    };
    let gs_norm = to_z(&g0, 1.0).norm();
    let kappa = if gs_norm.is_finite() && gs_norm > 1e-12 {
        (INDUCING_FIRST_STEP * (m as f64).sqrt() / gs_norm).sqrt()
    } else {
        1.0
    };
    let u_of = |z: &DVector<f64>| {
        DMatrix::from_fn(m, a, |p, d| {
            inducing[(p, d)] + kappa * scale[d] * z[d * m + p]
        })
    };
    let mut options = Options::failure_wall(max_iterations);
    options.tolerance_cost = 1e-10 * f0.abs().max(inputs.nrows() as f64).max(1.0);
    let mut start = Some((f0, to_z(&g0, kappa)));
    let mut objective = |z: &DVector<f64>| {
        if z.iter().all(|v| *v == 0.0)
            && let Some(first) = start.take()
        {
            return Ok(first);
        }
        let (f, g) = fitc_inducing_objective(&mut workspaces, &u_of(z), threads)?;
        Ok((f, to_z(&g, kappa)))
    };
    let report = minimize(
        &mut objective,
        &DVector::zeros(m * a),
        &options,
        &mut |_| {},
        &|| cancel.is_some_and(|flag| flag.load(Ordering::Relaxed)),
    )?;
    Ok((
        u_of(&report.params),
        InducingOptimisation {
            initial_nlml: f0,
            final_nlml: report.value,
            iterations: report.line_searches,
            evaluations: report.evaluations,
            termination: report.stop,
        },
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
    validate_hypers(hypers, targets.ncols(), inputs.ncols(), PER_OUTPUT)?;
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

/// The seeded start of [`choose_inducing`] (M × A): k-means++ over
/// `inputs` (n × A) in the metric of [`inducing_scale`] with trained
/// `hypers`, seed `sp.seed + 1`; deterministic, so a model trained without
/// inducing-input optimisation can be rebuilt on the same inputs.
pub fn seeded_inducing(
    inputs: &DMatrix<f64>,
    hypers: &[SeArdHyper],
    sp: &SparseOptions,
) -> DMatrix<f64> {
    let scale = inducing_scale(hypers, inputs.ncols());
    select_inducing(inputs, sp.inducing, &scale, sp.seed.wrapping_add(1))
}

/// The inducing inputs (M × A) of a FITC model of `inputs` (n × A),
/// `targets` (n × E) with trained `hypers` (E sets): k-means++ seeding
/// ([`select_inducing`] in the metric of [`inducing_scale`], seed
/// `sp.seed + 1`) and, if `sp.optimise_inducing`, [`optimise_inducing`] with
/// at most `sp.inducing_iterations` iterations on up to `threads` threads.
/// The one place [`fit`] (and any other FITC builder) chooses them; returns
/// the optimisation report when there was one.
pub fn choose_inducing(
    inputs: &DMatrix<f64>,
    targets: &DMatrix<f64>,
    hypers: &[SeArdHyper],
    sp: &SparseOptions,
    threads: usize,
    cancel: Option<&AtomicBool>,
) -> Result<(DMatrix<f64>, Option<InducingOptimisation>), CoreError> {
    let scale = inducing_scale(hypers, inputs.ncols());
    let seeded = seeded_inducing(inputs, hypers, sp);
    if !sp.optimise_inducing {
        return Ok((seeded, None));
    }
    let (u, report) = optimise_inducing(
        inputs,
        targets,
        hypers,
        &seeded,
        &scale,
        sp.inducing_iterations,
        threads,
        cancel,
    )?;
    Ok((u, Some(report)))
}

/// Fit a GP to `inputs` (n × A) and `targets` (n × E): the full GP
/// ([`train_gp`]) when `sparse` is `None` or n ≤ `sparse.threshold`, else
/// FITC (module docs): hyperparameters trained on a seeded subset, M
/// inducing inputs chosen by k-means++ seeding and, if
/// `sparse.optimise_inducing`, optimised on the FITC nlml of all data
/// ([`optimise_inducing`], at most `sparse.inducing_iterations` L-BFGS
/// iterations), predictive form on all data. The reports are those of the
/// subset training; [`TrainedGp::sparse`] says what the FITC stage did.
pub fn fit(
    inputs: &DMatrix<f64>,
    targets: &DMatrix<f64>,
    options: &TrainingOptions,
    sparse: Option<&SparseOptions>,
) -> Result<TrainedGp, CoreError> {
    let Some(sp) = sparse.filter(|s| inputs.nrows() > s.threshold) else {
        return train_gp(inputs, targets, options, None);
    };
    sp.check()?;
    validate_data(inputs, targets)?;
    let n = inputs.nrows();
    let idx = random_subset(n, sp.subset, sp.seed);
    let sub_x = DMatrix::from_fn(idx.len(), inputs.ncols(), |r, d| inputs[(idx[r], d)]);
    let sub_y = DMatrix::from_fn(idx.len(), targets.ncols(), |r, e| targets[(idx[r], e)]);
    let trained = train_gp(&sub_x, &sub_y, options, None)?;
    let hypers: Vec<SeArdHyper> = trained.gp.outputs.iter().map(|o| o.hyper.clone()).collect();
    let (inducing, inducing_optimisation) = choose_inducing(
        inputs,
        targets,
        &hypers,
        sp,
        options.threads,
        options.cancel.as_deref(),
    )?;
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
            inducing_optimisation,
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{rel_err, rng};
    use rand_distr::StandardNormal;

    /// Reference: the rules [`SparseOptions::check`] documents, each
    /// refused with the field it names; `seeded_by` adds the run's seed.
    #[test]
    fn sparse_options_check_names_the_field() {
        assert!(SparseOptions::default().check().is_ok());
        let err = |o: SparseOptions| o.check().unwrap_err().to_string();
        let d = SparseOptions::default();
        assert!(err(SparseOptions { inducing: 0, ..d }).contains("sparse.inducing"));
        assert!(
            err(SparseOptions {
                subset: 1,
                inducing: 1,
                ..d
            })
            .contains("sparse.subset")
        );
        assert!(err(SparseOptions { inducing: 401, ..d }).contains("sparse.inducing"));
        assert!(SparseOptions { inducing: 400, ..d }.check().is_ok());
        let s = SparseOptions { seed: 5, ..d }.seeded_by(3);
        assert_eq!((s.seed, s.threshold), (8, d.threshold));
        assert_eq!(d.seeded_by(u64::MAX).seed, u64::MAX);
    }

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
    /// inverses of K_mm + δI and B, n × n determinant and solve for the
    /// nlml) at M < n, with the same ridge δ = FITC_RIDGE α².
    #[test]
    fn fitc_matches_dense_formulas() {
        let (x, y) = data(35, 2, 53);
        let h = &hypers()[0];
        let u = select_inducing(&x, 8, &DVector::from_element(2, 1.0), 3);
        assert_eq!(u.nrows(), 8);
        let yv = y.column(0).into_owned();
        let (out, nlml, _) = fitc_output(&x, &yv, &u, h).unwrap();
        let kmm = se_ard_cross(&u, &u, h) + DMatrix::identity(8, 8) * (FITC_RIDGE * h.signal_var());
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
        assert!(summary.inducing_optimisation.is_none());
    }

    /// Reference: central differences of the FITC nlml computed by
    /// [`fitc_output`] (an independent code path), perturbing each inducing
    /// coordinate, on a small random problem (n = 30, A = 2, M = 6, inducing
    /// inputs off the data, two hyperparameter sets). Relative error < 1e-6;
    /// the value itself must equal `fitc_output`'s.
    #[test]
    fn fitc_inducing_gradient_matches_central_differences() {
        let (x, y) = data(30, 2, 61);
        let mut r = rng(62);
        let u = DMatrix::from_fn(6, 2, |_, _| 1.2 * r.sample::<f64, _>(StandardNormal));
        for (e, h) in hypers().iter().enumerate() {
            let yv = y.column(e).into_owned();
            let (value, grad) = fitc_nlml_inducing_gradient(&x, &yv, &u, h).unwrap();
            let nlml = |u: &DMatrix<f64>| fitc_output(&x, &yv, u, h).unwrap().1;
            assert!((value - nlml(&u)).abs() < 1e-10 * value.abs().max(1.0));
            let eps = 1e-5;
            let fd = DMatrix::from_fn(6, 2, |p, d| {
                let (mut up, mut um) = (u.clone(), u.clone());
                up[(p, d)] += eps;
                um[(p, d)] -= eps;
                (nlml(&up) - nlml(&um)) / (2.0 * eps)
            });
            let err = rel_err(&grad, &fd);
            assert!(err < 1e-6, "output {e}: rel err {err}\n{grad}\n{fd}");
            assert!(grad.amax() > 1e-3, "gradient should not be trivially small");
        }
    }

    /// Reference: the FITC nlml of the seeded inducing inputs (the
    /// `optimise_inducing = false` fit). Optimising must lower Σ_e nlml_e, the
    /// report must agree with the nlml `fitc_from_hyperparameters` computes
    /// at the returned inputs, and the budget must be respected; the
    /// non-optimised fit is unchanged by the new option's existence (same
    /// support as `select_inducing` gives).
    #[test]
    fn inducing_optimisation_lowers_fitc_nlml() {
        let (x, y) = data(200, 2, 63);
        let options = TrainingOptions {
            max_iterations: 30,
            threads: 2,
            ..TrainingOptions::default()
        };
        let sp = SparseOptions {
            threshold: 100,
            inducing: 12,
            subset: 80,
            seed: 5,
            ..SparseOptions::default()
        };
        let plain = fit(&x, &y, &options, Some(&sp)).unwrap();
        let hypers: Vec<SeArdHyper> = plain.gp.outputs.iter().map(|o| o.hyper.clone()).collect();
        let scale = inducing_scale(&hypers, 2);
        let seeded = select_inducing(&x, 12, &scale, sp.seed.wrapping_add(1));
        assert_eq!(plain.gp.support, seeded);
        let optimised = fit(
            &x,
            &y,
            &options,
            Some(&SparseOptions {
                optimise_inducing: true,
                inducing_iterations: 20,
                ..sp
            }),
        )
        .unwrap();
        let before: f64 = plain.sparse.as_ref().unwrap().fitc_nlml.iter().sum();
        let summary = optimised.sparse.as_ref().unwrap();
        let after: f64 = summary.fitc_nlml.iter().sum();
        let report = summary.inducing_optimisation.as_ref().unwrap();
        assert!((report.initial_nlml - before).abs() < 1e-8 * before.abs().max(1.0));
        assert!((report.final_nlml - after).abs() < 1e-8 * after.abs().max(1.0));
        assert!(after < before - 1.0, "{before} -> {after}: {report:?}");
        assert!(
            report.iterations <= 20 && report.iterations > 0,
            "{report:?}"
        );
        assert_eq!(optimised.gp.n_support(), 12);
        assert_ne!(optimised.gp.support, seeded);
        // Same hyperparameters (trained on the same subset) either way.
        assert_eq!(optimised.reports, plain.reports);
    }

    /// An ill-conditioned FITC problem like the trained pendulum models:
    /// a nearly linear target (signal std e² ≈ 7.4, noise e⁻⁴) with a long
    /// length-scale, n = 240, M = 30 seeded inducing inputs.
    fn ill_conditioned() -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>, SeArdHyper) {
        let mut r = rng(71);
        let x = DMatrix::from_fn(240, 2, |_, _| r.sample::<f64, _>(StandardNormal));
        let y = DVector::from_fn(240, |i, _| {
            3.0 * x[(i, 0)] + (1.3 * x[(i, 1)]).sin() + 0.02 * r.sample::<f64, _>(StandardNormal)
        });
        let h = SeArdHyper::from_slice(&[3.0, 0.2, 2.0, -4.0]);
        let u = select_inducing(&x, 30, &DVector::from_element(2, 1.0), 72);
        (x, y, u, h)
    }

    /// FITC variance at points z (k × A) computed without `inv_k`:
    /// α² − ‖L_m⁻¹k‖² + ‖L_a⁻¹L_m⁻¹k‖² (module docs: kᵀ inv_k k =
    /// vᵀ(I − A⁻¹)v with v = L_m⁻¹k), by nalgebra triangular solves, whose
    /// round-off grows with cond(L_m) = cond(K_mm)^½ rather than cond(K_mm).
    fn whitened_variance(
        x: &DMatrix<f64>,
        u: &DMatrix<f64>,
        h: &SeArdHyper,
        ridge: f64,
        z: &DMatrix<f64>,
    ) -> DVector<f64> {
        let m = u.nrows();
        let kmm = se_ard_cross(u, u, h) + DMatrix::identity(m, m) * ridge;
        let lm = kmm.cholesky().unwrap().l();
        let v = lm.solve_lower_triangular(&se_ard_cross(u, x, h)).unwrap();
        let mut vs = v.clone();
        for i in 0..x.nrows() {
            let lam = h.noise_var() + (h.signal_var() - v.column(i).norm_squared()).max(0.0);
            vs.column_mut(i).scale_mut(lam.sqrt().recip());
        }
        let la = (DMatrix::identity(m, m) + &vs * vs.transpose())
            .cholesky()
            .unwrap()
            .l();
        let vt = lm.solve_lower_triangular(&se_ard_cross(u, z, h)).unwrap();
        let wt = la.solve_lower_triangular(&vt).unwrap();
        DVector::from_fn(z.nrows(), |t, _| {
            h.signal_var() - vt.column(t).norm_squared() + wt.column(t).norm_squared()
        })
    }

    /// Relative round-off of the moment-matched variance S (largest over
    /// outputs): rms of second differences of S_aa along input 0 at step
    /// 1e-6 over 30 points, / √6, / S_aa. The exact S is analytic in m, so
    /// its second differences are O(h²) ≈ 1e-12 of its curvature: what
    /// this measures is rounding noise.
    fn moment_noise(gp: &PredictiveGp, m: &DVector<f64>, s: &DMatrix<f64>) -> f64 {
        use crate::core::moments::GaussianBlock;
        use crate::core::moments::gp::{GpMoments, OutputVariance};
        let block = GpMoments::new(gp, OutputVariance::WithModelVariance).unwrap();
        let vals: Vec<DMatrix<f64>> = (0..32)
            .map(|j| {
                let mut mj = m.clone();
                mj[0] += 1e-6 * j as f64;
                block.moments(&mj, s).unwrap().cov
            })
            .collect();
        let mut worst: f64 = 0.0;
        for e in 0..vals[0].nrows() {
            let ss: f64 = (1..31)
                .map(|j| {
                    (vals[j + 1][(e, e)] - 2.0 * vals[j][(e, e)] + vals[j - 1][(e, e)]).powi(2)
                })
                .sum();
            worst = worst.max((ss / 30.0).sqrt() / 6f64.sqrt() / vals[0][(e, e)].abs());
        }
        worst
    }

    /// The ridge (FITC_RIDGE) is what makes FITC moments smooth: on an
    /// ill-conditioned problem the relative round-off of S_aa (reference:
    /// smoothness, see `moment_noise`) is below 1e-5 with it and over ten
    /// times that without. And it changes the model little: its latent
    /// point variance stays within 5 % of σ_ε² of the ridge-free FITC
    /// variance (reference: `whitened_variance`, an independent route
    /// without `inv_k`; measured 2.3 % of σ_ε², i.e. up to 10 % of latent
    /// variances that are 1/40 of σ_ε² here, 0.4 % on the trained pendulum
    /// models); `predict` agrees with the same reference for the ridged
    /// model within 1 % of σ_ε² (measured 0.3 %; it forms α² − kᵀ inv_k k
    /// directly, which cancels ~7 digits here: α² = 55 against latent
    /// variances down to 1e-5, so it is not accurate relative to those).
    #[test]
    fn ridge_makes_fitc_moments_smooth_at_little_model_change() {
        let (x, y, u, h) = ill_conditioned();
        let m = DVector::from_column_slice(&[0.3, -0.2]);
        let s = DMatrix::from_row_slice(2, 2, &[0.05, 0.01, 0.01, 0.08]);
        let build = |ridge: f64| PredictiveGp {
            support: u.clone(),
            outputs: vec![fitc_output_with_ridge(&x, &y, &u, &h, ridge).unwrap().0],
        };
        let ridged = build(FITC_RIDGE * h.signal_var());
        let bare = build(0.0);
        let (n_ridged, n_bare) = (moment_noise(&ridged, &m, &s), moment_noise(&bare, &m, &s));
        let mut r = rng(73);
        let z = DMatrix::from_fn(40, 2, |_, _| r.sample::<f64, _>(StandardNormal));
        let ref_bare = whitened_variance(&x, &u, &h, 0.0, &z);
        let ref_ridged = whitened_variance(&x, &u, &h, FITC_RIDGE * h.signal_var(), &z);
        let (_, pv) = ridged.predict(&z).unwrap();
        let mut change = (0.0f64, 0.0f64);
        let mut pred = (0.0f64, 0.0f64);
        for t in 0..40 {
            let (dc, dp) = (
                (ref_ridged[t] - ref_bare[t]).abs(),
                (pv[(t, 0)] - ref_ridged[t]).abs(),
            );
            change = (change.0.max(dc), change.1.max(dc / ref_bare[t]));
            pred = (pred.0.max(dp), pred.1.max(dp / ref_ridged[t]));
        }
        let noise = h.noise_var();
        println!(
            "S_aa round-off {n_ridged:.2e} (ridge) vs {n_bare:.2e} (none); variance change \
             {:.2e} σ² ({:.2e} relative); predict vs whitened {:.2e} σ² ({:.2e} relative); \
             inv_k max {:.2e} vs {:.2e}; latent variances {:.2e}..{:.2e}, σ² {noise:.2e}",
            change.0 / noise,
            change.1,
            pred.0 / noise,
            pred.1,
            ridged.outputs[0].inv_k.amax(),
            bare.outputs[0].inv_k.amax(),
            ref_bare.min(),
            ref_bare.max()
        );
        assert!(n_ridged < 1e-5, "{n_ridged:e}");
        assert!(n_bare > 10.0 * n_ridged, "{n_bare:e} vs {n_ridged:e}");
        assert!(change.0 < 5e-2 * noise, "{change:?}");
        assert!(pred.0 < 1e-2 * noise, "{pred:?}");
    }
}
