//! Training a full GP: the negative log marginal likelihood with its
//! analytic gradient, PILCO's soft wall, and L-BFGS per output
//! (MATH.md §1; PILCO `gp/train.m`, `gp/hypCurb.m`, GPML `gp.m`/`infExact.m`).
//!
//! With K_y = K + σ_ε² I = L Lᵀ and β = K_y⁻¹ y (n points, A inputs):
//!
//!     nlml(θ) = ½ yᵀβ + Σ_i log L_ii + (n/2) log 2π
//!     ∂nlml/∂θ_j = ½ tr(W ∂K_y/∂θ_j),   W = K_y⁻¹ − ββᵀ
//!
//! One evaluation ([`FullNlml::evaluate`]) costs one Cholesky and one
//! Cholesky inverse (lower triangles only, faer) plus O(n²A) for the kernel
//! matrix (n(n+1)/2 exps) and one fused pass over the pairs i > j for all
//! length-scale traces: O(n³ + n²A), with every n × n buffer held in the
//! reusable [`FullNlml`] workspace (no allocation per evaluation beyond the
//! (A + 2) gradient).
//!
//! Training minimises nlml + soft wall with L-BFGS ([`crate::core::optimize::minimize`], its failure wall)
//! from ℓ_d = std_d, α = std(y), σ_ε = α/10 (or given hyperparameters).
//! Outputs are independent and train in parallel threads.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

use nalgebra::{DMatrix, DVector};

use super::kernel::{column_means, scale_inputs_into, se_ard_gram_lower_from_scaled_into};
use super::predict::{fit_output, validate_data, validate_hypers};
use super::{PredictiveGp, SeArdHyper};
use crate::core::CoreError;
use crate::core::linalg::Cholesky;
use crate::core::optimize::{Options, Progress, StopReason, minimize};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// Log hyperparameters beyond ±this are refused by the objective (the line
/// search then backtracks): e^±30 is far outside any sensible scale.
const MAX_ABS_LOG_HYPER: f64 = 30.0;

/// Length (in log-hyperparameter space) of L-BFGS's first trial step. An
/// unscaled first step −∇nlml is as long as the gradient (~10³ at n = 1000)
/// and cost ~9 evaluations of backtracking from refused points; training runs
/// L-BFGS in z with θ = θ0 + κ z, κ² = FIRST_STEP/‖∇f(θ0)‖, so its first step
/// moves θ by exactly FIRST_STEP. Later steps are unaffected (L-BFGS's
/// curvature scaling is invariant to a uniform rescaling of the variables).
/// The same device as PILCO's `minimize.m` bounded first step.
const FIRST_STEP: f64 = 1.0;

/// Training stops when an iteration changes nlml + wall by less than this
/// times max(|f(θ0)|, n, 1): nlml is a sum of n terms and changes below
/// ~1e-10 relative are rounding noise, on which More–Thuente used to spend
/// ~20 evaluations per line search before giving up.
const RELATIVE_COST_TOLERANCE: f64 = 1e-10;

/// Settings of GP training.
#[derive(Debug, Clone)]
pub struct TrainingOptions {
    /// L-BFGS iteration budget per output (over all restarts).
    pub max_iterations: u64,
    /// Restarts from the best point after a failed line search.
    pub max_restarts: usize,
    /// Outputs trained at once (each on its own thread); ≥ 1.
    pub threads: usize,
    /// Soft wall: length-scales within this factor of the input spread.
    pub lengthscale_ratio: f64,
    /// Soft wall: signal-to-noise ratio α/σ_ε bound.
    pub max_snr: f64,
    /// Soft wall: the (even) power of the penalty.
    pub wall_power: i32,
    /// Set to true to cancel training (checked after every evaluation).
    pub cancel: Option<Arc<AtomicBool>>,
    /// Counts completed L-BFGS iterations over all outputs, so another
    /// thread can report progress while training runs.
    pub iterations: Option<Arc<AtomicU64>>,
}

impl Default for TrainingOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            max_restarts: 5,
            threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            lengthscale_ratio: 100.0,
            max_snr: 1000.0,
            wall_power: 30,
            cancel: None,
            iterations: None,
        }
    }
}

/// How training of one output went.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputReport {
    /// nlml (without the wall) at the initial hyperparameters.
    pub initial_nlml: f64,
    /// nlml (without the wall) at the trained hyperparameters.
    pub final_nlml: f64,
    /// Soft-wall penalty at the trained hyperparameters.
    pub final_penalty: f64,
    /// L-BFGS iterations (0 if not optimised).
    pub iterations: u64,
    /// Objective evaluations.
    pub evaluations: u64,
    /// Restarts after line-search failures.
    pub restarts: usize,
    /// Jitter added to K_y in the final predictive form (0 if none).
    pub jitter: f64,
    /// Why optimisation ended, or why it did not run
    /// ([`StopReason::ConstantTargets`], [`StopReason::NoIterations`]).
    pub termination: StopReason,
}

/// A trained GP: predictive form plus one report per output.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainedGp {
    pub gp: PredictiveGp,
    /// One per output (for FITC: of the training on the subset).
    pub reports: Vec<OutputReport>,
    /// `Some` when the model is FITC ([`super::sparse::fit`]).
    pub sparse: Option<super::report::SparseSummary>,
}

/// One nlml evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct NlmlEvaluation {
    /// nlml(θ).
    pub value: f64,
    /// ∂nlml/∂θ (A + 2) in PILCO order (log ℓ…, log α, log σ_ε).
    pub gradient: DVector<f64>,
    /// Jitter that K_y needed (0 if none).
    pub jitter: f64,
}

/// Workspace for repeated nlml-and-gradient evaluations on fixed data
/// X (n × A), y (n): every buffer is allocated once, in [`FullNlml::new`],
/// and [`FullNlml::evaluate`] allocates only its small (A + 2) result.
///
/// All n × n work uses only the lower triangle (i ≥ j) of the symmetric
/// matrices K and K_y⁻¹: the kernel matrix from a lower-triangular GEMM and
/// n(n+1)/2 exps, the inverse from faer's Cholesky inverse (lower half), and
/// the gradient contraction tr(W ∂K/∂θ) for all A length-scales and α in one
/// fused pass over the pairs i > j.
#[derive(Debug, Clone)]
pub struct FullNlml {
    /// X with column means removed (distances are shift invariant).
    x: DMatrix<f64>,
    y: DVector<f64>,
    /// Length-scale-scaled inputs (n × A).
    xs: DMatrix<f64>,
    /// ‖x̃_i‖² (n), scratch of the kernel matrix.
    norms: Vec<f64>,
    /// log ℓ (A) and the zero offset (A) for [`scale_inputs_into`].
    log_ls: DVector<f64>,
    zero: DVector<f64>,
    /// Lower triangle of K (n × n, noise free); upper unspecified.
    k: DMatrix<f64>,
    /// Cholesky factor of K_y.
    chol: Cholesky,
    /// Lower triangle of K_y⁻¹; upper unspecified.
    w: DMatrix<f64>,
    /// β = K_y⁻¹ y.
    beta: DMatrix<f64>,
    /// One column of P = W ∘ K below the diagonal (scratch, n).
    p: Vec<f64>,
    /// Per-length-scale sums of the fused pass (A).
    sums: Vec<f64>,
}

impl FullNlml {
    /// Workspace for inputs X (n × A) and targets y (n); data must be finite.
    pub fn new(inputs: &DMatrix<f64>, y: &DVector<f64>) -> Self {
        let (n, a) = inputs.shape();
        let offset = column_means(inputs);
        let x = DMatrix::from_fn(n, a, |i, d| inputs[(i, d)] - offset[d]);
        Self {
            x,
            y: y.clone(),
            xs: DMatrix::zeros(n, a),
            norms: vec![0.0; n],
            log_ls: DVector::zeros(a),
            zero: DVector::zeros(a),
            k: DMatrix::zeros(n, n),
            chol: Cholesky::with_dim(n),
            w: DMatrix::zeros(n, n),
            beta: DMatrix::zeros(n, 1),
            p: vec![0.0; n],
            sums: vec![0.0; a],
        }
    }

    /// Number of training points n.
    pub fn len(&self) -> usize {
        self.x.nrows()
    }

    /// True if there are no training points.
    pub fn is_empty(&self) -> bool {
        self.x.nrows() == 0
    }

    /// β = K_y⁻¹ y (n) of the last evaluation, which is also ∂nlml/∂y.
    pub fn beta(&self) -> DVector<f64> {
        DVector::from_column_slice(self.beta.as_slice())
    }

    /// nlml and its analytic gradient at θ = `[log ℓ (A), log α, log σ_ε]`
    /// (MATH.md §1; GPML `infExact.m`). With W = K_y⁻¹ − ββᵀ and P = W ∘ K
    /// (both symmetric), summing each pair i ≠ j once:
    ///
    ///     ∂nlml/∂log ℓ_d = ½ Σ_ij P_ij (x_id − x_jd)²/ℓ_d² = Σ_{i>j} P_ij (x_id − x_jd)²/ℓ_d²
    ///     ∂nlml/∂log α   = Σ_ij P_ij = 2 Σ_{i>j} P_ij + Σ_i P_ii
    ///     ∂nlml/∂log σ_ε = σ_ε² tr W
    ///
    /// Cost: one Cholesky (n³/3), one Cholesky inverse (⅔n³), O(n²A) for
    /// the kernel matrix and the fused pass. A jitter δ that K_y needed is
    /// treated as part of the noise (the noise entry uses σ_ε² + δ).
    pub fn evaluate(&mut self, theta: &[f64]) -> Result<NlmlEvaluation, CoreError> {
        let (n, a) = self.x.shape();
        if theta.len() != a + 2 {
            return Err(CoreError::DimensionMismatch {
                what: "GP hyperparameter vector",
                expected: a + 2,
                got: theta.len(),
            });
        }
        if theta
            .iter()
            .any(|v| !v.is_finite() || v.abs() > MAX_ABS_LOG_HYPER)
        {
            return Err(CoreError::NonFinite {
                what: "GP hyperparameters (out of range)",
            });
        }
        self.log_ls.copy_from_slice(&theta[..a]);
        let signal_var = (2.0 * theta[a]).exp();
        let noise_var = (2.0 * theta[a + 1]).exp();
        scale_inputs_into(&self.x, &self.zero, &self.log_ls, &mut self.xs);
        se_ard_gram_lower_from_scaled_into(&self.xs, signal_var, &mut self.norms, &mut self.k);
        let jitter = self.chol.refactor_shifted(&self.k, noise_var, "K_y")?;
        self.beta.set_column(0, &self.y);
        self.chol.solve_in_place(&mut self.beta);
        self.chol.inverse_lower_into(&mut self.w);
        let value = 0.5 * self.y.dot(&self.beta.column(0))
            + 0.5 * self.chol.log_det()
            + 0.5 * n as f64 * LN_2PI;
        let (tr_w, p_total) = self.fused_pass(signal_var);
        let mut gradient = DVector::zeros(a + 2);
        for d in 0..a {
            gradient[d] = self.sums[d] * (-2.0 * theta[d]).exp();
        }
        gradient[a] = p_total;
        gradient[a + 1] = (noise_var + jitter) * tr_w;
        if !value.is_finite() || gradient.iter().any(|g| !g.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "GP negative log marginal likelihood",
            });
        }
        Ok(NlmlEvaluation {
            value,
            gradient,
            jitter,
        })
    }

    /// One pass over the lower triangles of K_y⁻¹ (in `w`) and K (in `k`):
    /// P_ij = (K_y⁻¹_ij − β_i β_j) K_ij for i > j, accumulating
    /// `sums[d]` = Σ_{i>j} P_ij (x_id − x_jd)² (centred X, differences taken
    /// directly: no cancellation). Returns (tr W, Σ_ij P_ij over all i, j).
    fn fused_pass(&mut self, signal_var: f64) -> (f64, f64) {
        let (n, a) = self.x.shape();
        let w = self.w.as_slice();
        let k = self.k.as_slice();
        let x = self.x.as_slice();
        let beta = self.beta.as_slice();
        self.sums.fill(0.0);
        let mut tr_w = 0.0;
        let mut off = 0.0;
        for j in 0..n {
            let bj = beta[j];
            tr_w += w[j * n + j] - bj * bj;
            let below = j + 1..n;
            let p = &mut self.p[..n - j - 1];
            let mut s = 0.0;
            for ((pi, (&wi, &ki)), &bi) in p
                .iter_mut()
                .zip(
                    w[j * n..][below.clone()]
                        .iter()
                        .zip(&k[j * n..][below.clone()]),
                )
                .zip(&beta[below.clone()])
            {
                *pi = (wi - bi * bj) * ki;
                s += *pi;
            }
            off += s;
            for (d, sum) in self.sums.iter_mut().enumerate().take(a) {
                let col = &x[d * n..(d + 1) * n];
                *sum += weighted_squared_differences(p, &col[below.clone()], col[j]);
            }
        }
        (tr_w, 2.0 * off + signal_var * tr_w)
    }
}

/// Σ_i p_i (x_i − c)², with four independent accumulators so the compiler
/// can keep the loop in vector registers.
fn weighted_squared_differences(p: &[f64], x: &[f64], c: f64) -> f64 {
    let mut acc = [0.0f64; 4];
    let pc = p.chunks_exact(4);
    let xc = x.chunks_exact(4);
    let (pr, xr) = (pc.remainder(), xc.remainder());
    for (pp, xx) in pc.zip(xc) {
        for l in 0..4 {
            let d = xx[l] - c;
            acc[l] += pp[l] * d * d;
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for (pp, xx) in pr.iter().zip(xr) {
        let d = xx - c;
        s += pp * d * d;
    }
    s
}

/// nlml and gradient at `hyper` for inputs X (n × A) and targets y (n)
/// (one-off convenience over [`FullNlml`]).
pub fn nlml_with_gradient(
    inputs: &DMatrix<f64>,
    y: &DVector<f64>,
    hyper: &SeArdHyper,
) -> Result<NlmlEvaluation, CoreError> {
    FullNlml::new(inputs, y).evaluate(hyper.to_vec().as_slice())
}

/// PILCO's soft wall on the hyperparameters (`gp/hypCurb.m`, MATH.md §1):
///
///     Σ_d ((log ℓ_d − log std_d)/log r_ℓ)^p + ((log α − log σ_ε)/log r_snr)^p
///
/// with r_ℓ = 100, r_snr = 1000, p = 30 by default: flat inside
/// ℓ_d ∈ [std_d/r_ℓ, r_ℓ std_d] and α/σ_ε < r_snr, steep outside.
#[derive(Debug, Clone, PartialEq)]
pub struct SoftWall {
    /// log std_d of each input dimension (A), floored (see [`input_log_std`]).
    pub log_input_std: DVector<f64>,
    /// log r_ℓ.
    pub log_lengthscale_ratio: f64,
    /// log r_snr.
    pub log_snr: f64,
    /// p (even).
    pub power: i32,
}

/// log of the sample standard deviation of each column of X (n × A); a
/// column with no spread (or n = 1) gets std 1 so that the wall and the
/// initial length-scale stay finite (its length-scale does not matter).
pub fn input_log_std(inputs: &DMatrix<f64>) -> DVector<f64> {
    DVector::from_fn(inputs.ncols(), |d, _| {
        let col = inputs.column(d);
        let s = sample_std(col.as_slice());
        let mean = col.mean();
        if s > 1e-10 * (1.0 + mean.abs()) {
            s.ln()
        } else {
            0.0
        }
    })
}

/// Sample standard deviation (n − 1 denominator; 0 for n ≤ 1).
fn sample_std(v: &[f64]) -> f64 {
    let n = v.len();
    if n < 2 {
        return 0.0;
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
}

impl SoftWall {
    /// The wall for inputs X (n × A) with the ratios of `options`.
    pub fn for_inputs(inputs: &DMatrix<f64>, options: &TrainingOptions) -> Self {
        Self {
            log_input_std: input_log_std(inputs),
            log_lengthscale_ratio: options.lengthscale_ratio.max(1.0 + 1e-9).ln(),
            log_snr: options.max_snr.max(1.0 + 1e-9).ln(),
            power: options.wall_power.max(2),
        }
    }

    /// Penalty and gradient at θ = `[log ℓ (A), log α, log σ_ε]` (A + 2).
    pub fn penalty(&self, theta: &[f64]) -> (f64, DVector<f64>) {
        let a = self.log_input_std.len();
        let p = self.power;
        let pf = p as f64;
        let mut g = DVector::zeros(theta.len());
        let mut f = 0.0;
        for d in 0..a.min(theta.len()) {
            let u = (theta[d] - self.log_input_std[d]) / self.log_lengthscale_ratio;
            f += u.powi(p);
            g[d] = pf * u.powi(p - 1) / self.log_lengthscale_ratio;
        }
        if theta.len() == a + 2 {
            let u = (theta[a] - theta[a + 1]) / self.log_snr;
            f += u.powi(p);
            let du = pf * u.powi(p - 1) / self.log_snr;
            g[a] = du;
            g[a + 1] = -du;
        }
        (f, g)
    }
}

/// PILCO's initial hyperparameters for one output: ℓ_d = std_d,
/// α = std(y), σ_ε = α/10 (MATH.md §1). If y has no spread, α falls back to
/// its root mean square (or 1e-3 if y ≡ 0) so that everything stays finite.
pub fn initial_hyper(inputs: &DMatrix<f64>, y: &DVector<f64>) -> SeArdHyper {
    let alpha = target_scale(y);
    SeArdHyper {
        log_lengthscales: input_log_std(inputs),
        log_signal_std: alpha.ln(),
        log_noise_std: (alpha / 10.0).ln(),
    }
}

/// std(y), or the fallback of [`initial_hyper`] for (numerically) constant y.
fn target_scale(y: &DVector<f64>) -> f64 {
    let s = sample_std(y.as_slice());
    if is_constant(y) {
        let rms = (y.norm_squared() / y.len().max(1) as f64).sqrt();
        rms.max(1e-3)
    } else {
        s
    }
}

/// True if y has (numerically) no spread.
fn is_constant(y: &DVector<f64>) -> bool {
    let scale = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    sample_std(y.as_slice()) <= 1e-10 * (1.0 + scale)
}

/// Train one output: minimise nlml + wall from `init`. Returns the trained
/// hyperparameters and the report (jitter filled in later).
fn train_output(
    inputs: &DMatrix<f64>,
    y: &DVector<f64>,
    init: &SeArdHyper,
    options: &TrainingOptions,
) -> Result<(SeArdHyper, OutputReport), CoreError> {
    let wall = SoftWall::for_inputs(inputs, options);
    let mut ws = FullNlml::new(inputs, y);
    let theta0 = init.to_vec();
    let initial = ws.evaluate(theta0.as_slice())?;
    if is_constant(y) || options.max_iterations == 0 {
        // nlml is unbounded below for y ≡ 0 (σ_ε, α → 0): keep the start.
        let (penalty, _) = wall.penalty(theta0.as_slice());
        return Ok((
            init.clone(),
            OutputReport {
                initial_nlml: initial.value,
                final_nlml: initial.value,
                final_penalty: penalty,
                iterations: 0,
                evaluations: 1,
                restarts: 0,
                jitter: initial.jitter,
                termination: if is_constant(y) {
                    StopReason::ConstantTargets
                } else {
                    StopReason::NoIterations
                },
            },
        ));
    }
    // L-BFGS runs in z with θ = θ0 + κ z (see FIRST_STEP) from z = 0, whose
    // evaluation is the one just made.
    let (p0, gp0) = wall.penalty(theta0.as_slice());
    let g0 = &initial.gradient + gp0;
    let f0 = initial.value + p0;
    let g0_norm = g0.norm();
    let kappa = if g0_norm.is_finite() && g0_norm > 1e-12 {
        (FIRST_STEP / g0_norm).sqrt()
    } else {
        1.0
    };
    let mut minimize_options = Options::failure_wall(options.max_iterations);
    minimize_options.budget.max_restarts = options.max_restarts;
    minimize_options.tolerance_cost =
        RELATIVE_COST_TOLERANCE * f0.abs().max(ws.len() as f64).max(1.0);
    let cancel = options.cancel.clone();
    let counter = options.iterations.clone();
    let mut counted = 0u64;
    let mut start = Some((f0, g0 * kappa));
    let z0 = DVector::zeros(theta0.len());
    let mut objective = |z: &DVector<f64>| {
        if z.iter().all(|v| *v == 0.0)
            && let Some(first) = start.take()
        {
            return Ok(first);
        }
        let theta = &theta0 + z * kappa;
        let e = ws.evaluate(theta.as_slice())?;
        let (p, gp) = wall.penalty(theta.as_slice());
        Ok((e.value + p, (e.gradient + gp) * kappa))
    };
    let report = minimize(
        &mut objective,
        &z0,
        &minimize_options,
        &mut |p: &Progress| {
            if let Some(c) = &counter
                && p.line_searches > counted
            {
                c.fetch_add(p.line_searches - counted, Ordering::Relaxed);
                counted = p.line_searches;
            }
        },
        &|| {
            cancel
                .as_ref()
                .is_some_and(|flag| flag.load(Ordering::Relaxed))
        },
    )?;
    let theta = &theta0 + &report.params * kappa;
    let hyper = SeArdHyper::from_slice(theta.as_slice());
    let (penalty, _) = wall.penalty(theta.as_slice());
    Ok((
        hyper,
        OutputReport {
            initial_nlml: initial.value,
            final_nlml: report.value - penalty,
            final_penalty: penalty,
            iterations: report.line_searches,
            evaluations: report.evaluations,
            restarts: report.restarts,
            jitter: 0.0,
            termination: report.stop,
        },
    ))
}

/// Run `job(e)` for e in 0..count on up to `threads` scoped threads
/// (work-stealing by an atomic counter), results in order of e.
pub(crate) fn parallel_map<T: Send>(
    count: usize,
    threads: usize,
    job: impl Fn(usize) -> Result<T, CoreError> + Sync,
) -> Result<Vec<T>, CoreError> {
    let threads = threads.clamp(1, count.max(1));
    if threads == 1 {
        return (0..count).map(&job).collect();
    }
    let next = AtomicUsize::new(0);
    let mut slots: Vec<Option<Result<T, CoreError>>> = (0..count).map(|_| None).collect();
    let per_thread: Vec<Vec<(usize, Result<T, CoreError>)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    let mut done = Vec::new();
                    loop {
                        let e = next.fetch_add(1, Ordering::Relaxed);
                        if e >= count {
                            break;
                        }
                        done.push((e, job(e)));
                    }
                    done
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_default())
            .collect()
    });
    for (e, r) in per_thread.into_iter().flatten() {
        slots[e] = Some(r);
    }
    slots
        .into_iter()
        .map(|s| {
            s.unwrap_or_else(|| Err(CoreError::Optimisation("a training thread panicked".into())))
        })
        .collect()
}

/// Train a full GP, one independent SE-ARD GP per output.
///
/// Shapes: `inputs` n × A, `targets` n × E; `init` (optional) E starting
/// hyperparameter sets, else PILCO's initialisation ([`initial_hyper`]).
/// Outputs train in parallel on up to `options.threads` threads.
///
/// Errors: `NotEnoughData` for n < 2, `NonFinite` / `DimensionMismatch` for
/// bad data or `init`, `Cancelled` if the cancel flag is raised,
/// `NotPositiveDefinite` if even the final K_y cannot be factored.
pub fn train_gp(
    inputs: &DMatrix<f64>,
    targets: &DMatrix<f64>,
    options: &TrainingOptions,
    init: Option<&[SeArdHyper]>,
) -> Result<TrainedGp, CoreError> {
    validate_data(inputs, targets)?;
    if inputs.nrows() < 2 {
        return Err(CoreError::NotEnoughData {
            reason: format!(
                "training a GP needs at least 2 points, got {}",
                inputs.nrows()
            ),
        });
    }
    let e_count = targets.ncols();
    if let Some(init) = init {
        validate_hypers(
            init,
            e_count,
            inputs.ncols(),
            "initial GP hyperparameter sets (one per output)",
        )?;
    }
    let results = parallel_map(e_count, options.threads, |e| {
        let y = targets.column(e).into_owned();
        let start = match init {
            Some(h) => h[e].clone(),
            None => initial_hyper(inputs, &y),
        };
        let (hyper, mut report) = train_output(inputs, &y, &start, options)?;
        let (output, fit) = fit_output(inputs, &y, &hyper)?;
        report.jitter = fit.jitter;
        report.final_nlml = fit.nlml;
        Ok((output, report))
    })?;
    let (outputs, reports) = results.into_iter().unzip();
    Ok(TrainedGp {
        gp: PredictiveGp {
            support: inputs.clone(),
            outputs,
        },
        reports,
        sparse: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::gp::kernel::se_ard_gram;
    use crate::core::moments::testing::{random_vector, rel_err, rng};
    use rand::Rng;
    use rand_distr::StandardNormal;

    fn random_inputs(n: usize, a: usize, seed: u64) -> DMatrix<f64> {
        let mut r = rng(seed);
        DMatrix::from_fn(n, a, |_, _| r.sample::<f64, _>(StandardNormal))
    }

    /// A draw from the GP prior with `truth` plus noise (n × 1).
    fn sample_prior(x: &DMatrix<f64>, truth: &SeArdHyper, seed: u64) -> DVector<f64> {
        let mut k = se_ard_gram(x, truth);
        for i in 0..x.nrows() {
            k[(i, i)] += truth.noise_var();
        }
        let l = Cholesky::factor(&k, "prior").unwrap();
        let mut r = rng(seed);
        l.l() * random_vector(&mut r, x.nrows(), 1.0)
    }

    fn central_difference(f: &mut dyn FnMut(&[f64]) -> f64, theta: &[f64], h: f64) -> DVector<f64> {
        DVector::from_fn(theta.len(), |j, _| {
            let mut p = theta.to_vec();
            let mut m = theta.to_vec();
            p[j] += h;
            m[j] -= h;
            (f(&p) - f(&m)) / (2.0 * h)
        })
    }

    /// Reference: the value against a dense nalgebra evaluation of
    /// ½ yᵀK_y⁻¹y + ½ log|K_y| + (n/2) log 2π, the gradient against central
    /// differences of that value (relative error < 1e-6).
    #[test]
    fn nlml_value_and_gradient_match_references() {
        let x = random_inputs(30, 3, 21);
        let truth = SeArdHyper::from_slice(&[0.2, -0.3, 0.5, 0.1, -1.5]);
        let y = sample_prior(&x, &truth, 22);
        let dense = |theta: &[f64]| {
            let h = SeArdHyper::from_slice(theta);
            let mut k = se_ard_gram(&x, &h);
            for i in 0..30 {
                k[(i, i)] += h.noise_var();
            }
            let ch = k.clone().cholesky().unwrap();
            let beta = ch.solve(&y);
            0.5 * y.dot(&beta) + ch.l().diagonal().map(f64::ln).sum() + 15.0 * LN_2PI
        };
        let mut ws = FullNlml::new(&x, &y);
        for theta in [
            vec![0.2, -0.3, 0.5, 0.1, -1.5],
            vec![-0.5, 0.4, 0.0, 0.6, -0.7],
        ] {
            let e = ws.evaluate(&theta).unwrap();
            assert_eq!(e.jitter, 0.0);
            assert!((e.value - dense(&theta)).abs() < 1e-9 * (1.0 + e.value.abs()));
            let mut f = |t: &[f64]| ws_value(&x, &y, t);
            let fd = central_difference(&mut f, &theta, 1e-5);
            let err = rel_err(
                &DMatrix::from_column_slice(5, 1, e.gradient.as_slice()),
                &DMatrix::from_column_slice(5, 1, fd.as_slice()),
            );
            assert!(err < 1e-6, "gradient rel err {err}: {e:?} vs {fd}");
        }
    }

    fn ws_value(x: &DMatrix<f64>, y: &DVector<f64>, theta: &[f64]) -> f64 {
        FullNlml::new(x, y).evaluate(theta).unwrap().value
    }

    /// Reference: central differences of the wall, at points where the
    /// 30th powers are far from negligible (just outside the flat region).
    #[test]
    fn soft_wall_gradient_matches_finite_differences() {
        let x = random_inputs(20, 2, 23);
        let wall = SoftWall::for_inputs(&x, &TrainingOptions::default());
        let ls = wall.log_input_std.clone();
        let theta = vec![
            ls[0] + 1.05 * 100f64.ln(),
            ls[1] - 0.9 * 100f64.ln(),
            2.0,
            2.0 - 7.2,
        ];
        let (f0, g) = wall.penalty(&theta);
        assert!(f0 > 1.0, "point should be on the wall: {f0}");
        let mut f = |t: &[f64]| wall.penalty(t).0;
        let fd = central_difference(&mut f, &theta, 1e-6);
        let err = rel_err(
            &DMatrix::from_column_slice(4, 1, g.as_slice()),
            &DMatrix::from_column_slice(4, 1, fd.as_slice()),
        );
        assert!(err < 1e-6, "{err}: {g} vs {fd}");
        // Inside the flat region the wall is negligible.
        let inside = vec![ls[0], ls[1], 0.0, -2.0];
        assert!(wall.penalty(&inside).0 < 1e-10);
    }

    /// Reference: data drawn from a GP prior with known hyperparameters
    /// (n = 400, A = 2, seeded). The fit must beat the initial nlml and the
    /// truth's nlml (it is the optimum of this sample), and recover log ℓ and
    /// log α within 0.35 and log σ_ε within 0.15 (sampling spread at n = 400).
    #[test]
    fn training_recovers_prior_hyperparameters() {
        let x = random_inputs(400, 2, 31);
        let truth = SeArdHyper::from_slice(&[(0.6f64).ln(), (1.5f64).ln(), 0.0, (0.1f64).ln()]);
        let y = sample_prior(&x, &truth, 32);
        let targets = DMatrix::from_column_slice(400, 1, y.as_slice());
        let options = TrainingOptions {
            threads: 1,
            ..TrainingOptions::default()
        };
        let trained = train_gp(&x, &targets, &options, None).unwrap();
        let rep = &trained.reports[0];
        let h = &trained.gp.outputs[0].hyper;
        let truth_nlml = nlml_with_gradient(&x, &y, &truth).unwrap().value;
        assert!(rep.final_nlml < rep.initial_nlml, "{rep:?}");
        assert!(
            rep.final_nlml <= truth_nlml + 1e-6,
            "{rep:?} vs truth {truth_nlml}"
        );
        for d in 0..2 {
            let err = (h.log_lengthscales[d] - truth.log_lengthscales[d]).abs();
            assert!(err < 0.35, "ℓ_{d}: {h:?}");
        }
        assert!(
            (h.log_signal_std - truth.log_signal_std).abs() < 0.35,
            "{h:?}"
        );
        assert!(
            (h.log_noise_std - truth.log_noise_std).abs() < 0.15,
            "{h:?}"
        );
        assert!(rep.iterations > 0 && rep.iterations <= 100);
    }

    /// Limit and edge cases: duplicated points, constant (and zero) targets,
    /// n = 1 and n = 2, non-finite data, cancellation; parallel training equals
    /// sequential training exactly.
    #[test]
    fn edge_cases_give_models_or_clear_errors() {
        let options = TrainingOptions {
            max_iterations: 30,
            threads: 2,
            ..TrainingOptions::default()
        };
        // Duplicates: every point twice.
        let x0 = random_inputs(15, 2, 41);
        let x = DMatrix::from_fn(30, 2, |i, d| x0[(i % 15, d)]);
        let y = DMatrix::from_fn(30, 3, |i, e| match e {
            0 => x[(i, 0)].sin(),
            1 => 0.0,
            _ => 4.2,
        });
        let t = train_gp(&x, &y, &options, None).unwrap();
        let (m, v) = t.gp.predict(&x0).unwrap();
        assert!(m.iter().chain(v.iter()).all(|v| v.is_finite()));
        assert!(t.reports.iter().all(|r| r.final_nlml.is_finite()));
        // Zero targets predict zero; constant targets predict about the constant.
        assert!(m.column(1).iter().all(|v| v.abs() < 1e-12));
        assert!(
            m.column(2).iter().all(|v| (v - 4.2).abs() < 0.1),
            "{}",
            m.column(2)
        );
        assert_eq!(t.reports[1].iterations, 0);
        assert_eq!(t.reports[1].termination, StopReason::ConstantTargets);
        // Parallel equals sequential.
        let seq = train_gp(
            &x,
            &y,
            &TrainingOptions {
                threads: 1,
                ..options.clone()
            },
            None,
        )
        .unwrap();
        assert_eq!(seq, t);
        // n = 1 is not enough; n = 2 gives a valid model.
        let one = train_gp(
            &x.rows(0, 1).into_owned(),
            &y.rows(0, 1).into_owned(),
            &options,
            None,
        );
        assert!(matches!(one, Err(CoreError::NotEnoughData { .. })));
        let two = train_gp(
            &x0.rows(0, 2).into_owned(),
            &y.rows(0, 2).into_owned(),
            &options,
            None,
        )
        .unwrap();
        let (m2, v2) = two.gp.predict(&x0).unwrap();
        assert!(m2.iter().chain(v2.iter()).all(|v| v.is_finite()));
        // Non-finite data.
        let mut bad = x.clone();
        bad[(3, 1)] = f64::INFINITY;
        assert!(matches!(
            train_gp(&bad, &y, &options, None),
            Err(CoreError::NonFinite { .. })
        ));
        let mut bad_y = y.clone();
        bad_y[(3, 0)] = f64::NAN;
        assert!(matches!(
            train_gp(&x, &bad_y, &options, None),
            Err(CoreError::NonFinite { .. })
        ));
        // Cancellation.
        let flag = Arc::new(AtomicBool::new(true));
        let cancelled = TrainingOptions {
            cancel: Some(flag),
            ..options.clone()
        };
        let c = train_gp(&x, &y.columns(0, 1).into_owned(), &cancelled, None);
        assert_eq!(c, Err(CoreError::Cancelled));
    }
}
