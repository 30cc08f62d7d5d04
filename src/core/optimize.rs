//! Gradient-based minimisation: one L-BFGS wrapper for every optimisation
//! in pilcod — GP hyperparameters (`core::gp::train`), inducing inputs
//! (`core::gp::sparse`), the joint likelihood of learned relations
//! (`core::dynamics::training`) and policies ([`crate::core::pilco`]'s
//! `optimize_policy`, MATH.md §6, §9; PILCO `util/minimize.m`).
//!
//! [`minimize`] runs argmin's L-BFGS with a More–Thuente line search on an
//! objective returning (value, gradient) together (they share almost all
//! work; argmin asks for them separately at the same point, so the last
//! evaluation is cached). Common to every use:
//!
//! - **Budgets** ([`Budget`]): at most `max_line_searches` L-BFGS
//!   iterations (one line search each, PILCO's `opt.length`) over all
//!   restarts, and at most `max_evaluations` objective evaluations.
//! - **Cancellation**: `cancel()` is checked before every evaluation (an
//!   objective may also return [`CoreError::Cancelled`]); [`minimize`] then
//!   returns [`CoreError::Cancelled`].
//! - **Progress**: after every evaluation, the evaluations and line
//!   searches so far and the best value.
//! - **Result**: the best evaluated point (lowest value), whatever the
//!   solver's final iterate, and one [`StopReason`].
//!
//! Where the uses differ, [`Strategy`] names the difference:
//!
//! - [`Strategy::SafeFirstStep`] (policies, learned relations): each L-BFGS
//!   run optimises over z with x = x_start + κ z, κ² = 1/(1 + |g|²), so
//!   that its first trial step is −g/(1 + |g|²), `minimize.m`'s initial step
//!   (a large gradient cannot throw the first trial point far away; later
//!   steps are invariant to the uniform scaling); line-search steps are
//!   capped at 20× the natural one. A failed evaluation ends the run; L-BFGS
//!   restarts from the best point seen with an empty memory, or, if nothing
//!   improved, from the same point with a first step 4× shorter
//!   (`minimize.m` shrinks its step when an evaluation fails), at most
//!   `max_restarts` times.
//! - [`Strategy::FailureWall`] (GP training, whose callers scale their own
//!   first step): the caller's coordinates and argmin's default line-search
//!   bounds. A failed (or non-finite) evaluation at a trial point — a
//!   Cholesky that does not exist even with jitter at an extreme
//!   hyperparameter — is reported to the line search as a high wall,
//!   f_best + 10⁶ (1 + |f_best|), so More–Thuente brackets and backtracks
//!   towards the last good point. When a line search itself fails ("search
//!   direction must be a descent direction": curvature pairs gone stale,
//!   numerical noise), L-BFGS restarts from the best point with fresh
//!   memory, up to `max_restarts` times, and gives up after two restarts in
//!   a row that found nothing better.

use std::cell::{Cell, RefCell};
use std::rc::Rc;

use argmin::core::observers::{Observe, ObserverMode};
use argmin::core::{
    CostFunction, Error as ArgminError, Executor, Gradient, KV, State, TerminationReason,
    TerminationStatus,
};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use nalgebra::DVector;

use super::CoreError;

/// Limits of one optimisation.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Budget {
    /// L-BFGS iterations, one line search each (PILCO: 150 for policies).
    pub max_line_searches: u64,
    /// Objective evaluations in all (each computes value and gradient).
    pub max_evaluations: u64,
    /// Restarts from the best point after a failed line search.
    pub max_restarts: usize,
    /// L-BFGS memory (pairs kept).
    pub memory: usize,
}

impl Default for Budget {
    /// A policy optimisation as PILCO's (`settings_*.m`: `opt.length = 150`
    /// line searches) within 400 evaluations, with 100 L-BFGS pairs:
    /// `minimize.m` runs full BFGS below 1 000 parameters (and L-BFGS with
    /// min(100, n) pairs above), and a policy has tens of parameters (67 for
    /// the cart-pole's RBF network), so 100 pairs is BFGS for all 150 line
    /// searches. With 10 pairs the curvature model forgets most of the
    /// 67-dimensional problem and the same budget makes a fraction of the
    /// progress (docs/results.md, cart-pole).
    fn default() -> Self {
        Self {
            max_line_searches: 150,
            max_evaluations: 400,
            max_restarts: 5,
            memory: 100,
        }
    }
}

/// A [`Budget`]'s three limits without its L-BFGS memory: the stored form
/// where a row holds only the limits (an `optimize_policy` job's payload, a
/// study's run files), the memory being the optimiser's own default. The
/// one type of that form; its field names are the rows'.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct BudgetLimits {
    pub max_line_searches: u64,
    pub max_evaluations: u64,
    pub max_restarts: usize,
}

impl BudgetLimits {
    /// These limits over the policy optimiser's other defaults
    /// ([`Budget::default`]).
    pub fn budget(&self) -> Budget {
        self.budget_over(Budget::default())
    }

    /// These limits over `base`'s other settings (e.g. the model
    /// trainer's L-BFGS memory, `TrainOptions::default().budget`).
    pub fn budget_over(&self, base: Budget) -> Budget {
        Budget {
            max_line_searches: self.max_line_searches,
            max_evaluations: self.max_evaluations,
            max_restarts: self.max_restarts,
            ..base
        }
    }
}

/// How a use of [`minimize`] differs from the others (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    /// `minimize.m`'s first step; a failed evaluation ends the L-BFGS run.
    SafeFirstStep,
    /// The caller's coordinates; a failed evaluation is a high wall.
    FailureWall,
}

/// Everything [`minimize`] is told: the budget, L-BFGS's tolerances and
/// the [`Strategy`].
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    pub budget: Budget,
    /// Stop when ‖∇f‖ falls below this.
    pub tolerance_grad: f64,
    /// Stop when |Δf| between iterations falls below this.
    pub tolerance_cost: f64,
    pub strategy: Strategy,
}

impl Options {
    /// Policy search's settings (and the learned relations'): `budget`,
    /// tolerances 1e-10 (gradient) and 1e-12 (cost), the safe first step.
    pub fn safe_first_step(budget: &Budget) -> Self {
        Self {
            budget: budget.clone(),
            tolerance_grad: 1e-10,
            tolerance_cost: 1e-12,
            strategy: Strategy::SafeFirstStep,
        }
    }

    /// GP training's settings: `max_line_searches` iterations within
    /// 4 × that + 20 evaluations, 10 L-BFGS pairs, 5 restarts, tolerances
    /// 1e-8 (gradient) and 1e-12 (cost), failures as a wall.
    pub fn failure_wall(max_line_searches: u64) -> Self {
        Self {
            budget: Budget {
                max_line_searches,
                max_evaluations: 4 * max_line_searches + 20,
                max_restarts: 5,
                memory: 10,
            },
            tolerance_grad: 1e-8,
            tolerance_cost: 1e-12,
            strategy: Strategy::FailureWall,
        }
    }
}

/// Why an optimisation stopped, or why it did not run: the one stop type
/// of every optimisation in pilcod. [`minimize`] returns the first four;
/// the last two are for callers that decide not to call it (GP training,
/// `core::gp::train`), and their names are the sentences those callers
/// reported before the type existed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// L-BFGS's gradient or cost tolerance was met.
    Converged,
    /// `max_line_searches` reached.
    LineSearchBudget,
    /// `max_evaluations` reached.
    EvaluationBudget,
    /// A line search failed and restarting no longer helped.
    LineSearchFailed,
    /// Not run: the targets are constant, where a GP's nlml is unbounded
    /// below (σ_ε, α → 0), so the initial hyperparameters are kept.
    #[serde(rename = "constant targets: initial hyperparameters kept")]
    ConstantTargets,
    /// Not run: the budget asked for no iteration.
    #[serde(rename = "no iterations requested")]
    NoIterations,
}

impl StopReason {
    /// The name, as serialised.
    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::Converged => "converged",
            StopReason::LineSearchBudget => "line_search_budget",
            StopReason::EvaluationBudget => "evaluation_budget",
            StopReason::LineSearchFailed => "line_search_failed",
            StopReason::ConstantTargets => "constant targets: initial hyperparameters kept",
            StopReason::NoIterations => "no iterations requested",
        }
    }
}

impl std::fmt::Display for StopReason {
    /// [`StopReason::as_str`].
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The outcome of [`minimize`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OptimReport {
    /// The best point evaluated.
    pub params: DVector<f64>,
    /// The objective there.
    pub value: f64,
    /// The objective at the start.
    pub initial_value: f64,
    pub evaluations: u64,
    /// L-BFGS iterations over all restarts.
    pub line_searches: u64,
    pub restarts: usize,
    /// Evaluations where the objective failed (or was not finite).
    #[serde(default)]
    pub failed_evaluations: u64,
    pub stop: StopReason,
}

/// What the progress callback sees after each evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Objective evaluations so far (this one included).
    pub evaluations: u64,
    /// Finished L-BFGS iterations so far, over all restarts.
    pub line_searches: u64,
    /// The best value so far.
    pub best_value: f64,
}

/// An objective: value and gradient at a point.
pub type Objective<'a> = dyn FnMut(&DVector<f64>) -> Result<(f64, DVector<f64>), CoreError> + 'a;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Abort {
    Cancelled,
    Budget,
}

/// How far above the best value a failed evaluation is reported to argmin
/// under [`Strategy::FailureWall`], relative to 1 + |f_best|.
const FAILURE_PENALTY: f64 = 1e6;

/// The largest step along an L-BFGS direction (whose natural step is 1)
/// under [`Strategy::SafeFirstStep`].
const MAX_STEP: f64 = 20.0;

/// Every evaluation goes through here: cache, budget, cancellation, best
/// point, progress, and what a failure becomes.
struct Tracker<'a, 'b> {
    objective: &'a mut Objective<'b>,
    progress: &'a mut dyn FnMut(&Progress),
    cancel: &'a dyn Fn() -> bool,
    wall: bool,
    max_evaluations: u64,
    evaluations: u64,
    failed_evaluations: u64,
    /// Finished L-BFGS iterations, counted by the observer as they happen.
    line_searches: Rc<Cell<u64>>,
    /// (value, point, gradient) of the best evaluation.
    best: Option<(f64, DVector<f64>, DVector<f64>)>,
    cache: Option<(DVector<f64>, f64, DVector<f64>)>,
    abort: Option<Abort>,
    last_error: Option<CoreError>,
}

impl Tracker<'_, '_> {
    fn eval(&mut self, p: &DVector<f64>) -> Result<(f64, DVector<f64>), ArgminError> {
        if let Some((cp, v, g)) = &self.cache
            && cp == p
        {
            return Ok((*v, g.clone()));
        }
        if self.abort.is_some() {
            return Err(ArgminError::msg("optimisation aborted"));
        }
        if (self.cancel)() {
            self.abort = Some(Abort::Cancelled);
            return Err(ArgminError::msg("cancelled"));
        }
        if self.evaluations >= self.max_evaluations {
            self.abort = Some(Abort::Budget);
            return Err(ArgminError::msg("evaluation budget exhausted"));
        }
        self.evaluations += 1;
        let result = match (self.objective)(p) {
            Ok((_, g)) if g.len() != p.len() => Err(CoreError::DimensionMismatch {
                what: "objective gradient",
                expected: p.len(),
                got: g.len(),
            }),
            Ok((v, g)) if v.is_finite() && g.iter().all(|x| x.is_finite()) => Ok((v, g)),
            Ok(_) => Err(CoreError::NonFinite {
                what: "objective or gradient",
            }),
            Err(e) => Err(e),
        };
        if let Ok((v, g)) = &result
            && self.best.as_ref().is_none_or(|(b, _, _)| v < b)
        {
            self.best = Some((*v, p.clone(), g.clone()));
        }
        if let Some((best, _, _)) = &self.best {
            (self.progress)(&Progress {
                evaluations: self.evaluations,
                line_searches: self.line_searches.get(),
                best_value: *best,
            });
        }
        match result {
            Ok((v, g)) => {
                self.cache = Some((p.clone(), v, g.clone()));
                Ok((v, g))
            }
            Err(e) => {
                self.failed_evaluations += 1;
                if e == CoreError::Cancelled {
                    self.abort = Some(Abort::Cancelled);
                }
                let msg = e.to_string();
                self.last_error = Some(e);
                match (&self.abort, &self.best) {
                    // A failed trial point acts as a high wall: the value is
                    // far above the best, so More–Thuente brackets the step
                    // and backtracks towards the last good point.
                    (None, Some((fb, _, gb))) if self.wall => {
                        let f = fb + FAILURE_PENALTY * (1.0 + fb.abs());
                        let g = gb.clone();
                        self.cache = Some((p.clone(), f, g.clone()));
                        Ok((f, g))
                    }
                    _ => Err(ArgminError::msg(msg)),
                }
            }
        }
    }
}

/// The argmin problem: a view of the shared tracker, in the caller's
/// coordinates (`scale: None`) or in z with x = base + κ z.
struct Problem<'t, 'a, 'b> {
    tracker: &'t RefCell<Tracker<'a, 'b>>,
    scale: Option<(DVector<f64>, f64)>,
}

impl Problem<'_, '_, '_> {
    fn eval(&self, z: &DVector<f64>) -> Result<(f64, DVector<f64>), ArgminError> {
        match &self.scale {
            None => self.tracker.borrow_mut().eval(z),
            Some((base, kappa)) => {
                let (v, g) = self.tracker.borrow_mut().eval(&(base + z * *kappa))?;
                Ok((v, g * *kappa))
            }
        }
    }
}

impl CostFunction for Problem<'_, '_, '_> {
    type Param = DVector<f64>;
    type Output = f64;
    fn cost(&self, z: &DVector<f64>) -> Result<f64, ArgminError> {
        self.eval(z).map(|(v, _)| v)
    }
}

impl Gradient for Problem<'_, '_, '_> {
    type Param = DVector<f64>;
    type Gradient = DVector<f64>;
    fn gradient(&self, z: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
        self.eval(z).map(|(_, g)| g)
    }
}

/// Counts finished L-BFGS iterations (one line search each) as they happen,
/// so that a run cut short by the evaluation budget or by cancellation, whose
/// executor returns an error and no state, still reports its line searches.
struct IterationCounter(Rc<Cell<u64>>);

impl<I> Observe<I> for IterationCounter {
    fn observe_iter(&mut self, _state: &I, _kv: &KV) -> Result<(), ArgminError> {
        self.0.set(self.0.get() + 1);
        Ok(())
    }
}

/// One L-BFGS run of at most `max_iters` iterations from `start` (in the
/// caller's coordinates, or scaled by κ): its termination status, or the
/// executor's error (an evaluation failed or was refused) as text.
fn run_leg(
    tracker: &RefCell<Tracker<'_, '_>>,
    start: &DVector<f64>,
    kappa: Option<f64>,
    max_iters: u64,
    options: &Options,
) -> Result<TerminationStatus, String> {
    let memory = options.budget.memory.max(1);
    let ls = match kappa {
        Some(_) => MoreThuenteLineSearch::new()
            .with_bounds(f64::EPSILON.sqrt(), MAX_STEP)
            .map_err(|e| e.to_string())?,
        None => MoreThuenteLineSearch::new(),
    };
    let solver = LBFGS::new(ls, memory)
        .with_tolerance_grad(options.tolerance_grad)
        .and_then(|s| s.with_tolerance_cost(options.tolerance_cost))
        .map_err(|e| e.to_string())?;
    let counter = IterationCounter(tracker.borrow().line_searches.clone());
    let (problem, param) = match kappa {
        Some(k) => (
            Problem {
                tracker,
                scale: Some((start.clone(), k)),
            },
            DVector::zeros(start.len()),
        ),
        None => (
            Problem {
                tracker,
                scale: None,
            },
            start.clone(),
        ),
    };
    let res = Executor::new(problem, solver)
        .configure(|st| st.param(param).max_iters(max_iters))
        .add_observer(counter, ObserverMode::Always)
        .ctrlc(false)
        .timer(false)
        .run()
        .map_err(|e| e.to_string())?;
    Ok(res.state().get_termination_status().clone())
}

/// Minimises `objective` from `x0` by L-BFGS within `options` (see the
/// module documentation). `progress` is called after every evaluation,
/// `cancel()` before every evaluation.
///
/// Errors: [`CoreError::Cancelled`]; the objective's own error if it fails
/// at `x0`.
pub fn minimize(
    objective: &mut Objective<'_>,
    x0: &DVector<f64>,
    options: &Options,
    progress: &mut dyn FnMut(&Progress),
    cancel: &dyn Fn() -> bool,
) -> Result<OptimReport, CoreError> {
    let budget = &options.budget;
    let tracker = RefCell::new(Tracker {
        objective,
        progress,
        cancel,
        wall: options.strategy == Strategy::FailureWall,
        max_evaluations: budget.max_evaluations.max(1),
        evaluations: 0,
        failed_evaluations: 0,
        line_searches: Rc::new(Cell::new(0)),
        best: None,
        cache: None,
        abort: None,
        last_error: None,
    });
    // The value and gradient at the start (cached for the first run); a
    // failure there is the caller's error.
    let first = tracker.borrow_mut().eval(x0);
    let (initial_value, g0) = match first {
        Ok(vg) => vg,
        Err(_) => {
            let mut t = tracker.borrow_mut();
            if t.abort == Some(Abort::Cancelled) {
                return Err(CoreError::Cancelled);
            }
            return Err(t.last_error.take().unwrap_or_else(|| {
                CoreError::Optimisation("could not evaluate the objective at the start".into())
            }));
        }
    };
    let (stop, restarts) = match options.strategy {
        Strategy::SafeFirstStep => safe_first_step(&tracker, x0, initial_value, g0, options)?,
        Strategy::FailureWall => failure_wall(&tracker, x0, options)?,
    };
    let t = tracker.into_inner();
    let line_searches = t.line_searches.get();
    let (value, params) = t
        .best
        .map_or((initial_value, x0.clone()), |(v, p, _)| (v, p));
    Ok(OptimReport {
        params,
        value,
        initial_value,
        evaluations: t.evaluations,
        line_searches,
        restarts,
        failed_evaluations: t.failed_evaluations,
        stop,
    })
}

/// The runs and restarts of [`Strategy::SafeFirstStep`].
fn safe_first_step(
    tracker: &RefCell<Tracker<'_, '_>>,
    x0: &DVector<f64>,
    initial_value: f64,
    g0: DVector<f64>,
    options: &Options,
) -> Result<(StopReason, usize), CoreError> {
    let budget = &options.budget;
    let line_searches = || tracker.borrow().line_searches.get();
    let mut restarts = 0usize;
    let mut start = x0.clone();
    let mut start_value = initial_value;
    let mut g_start = g0;
    let mut shrink = 1.0;
    let stop = loop {
        if line_searches() >= budget.max_line_searches {
            break StopReason::LineSearchBudget;
        }
        if g_start.norm() < 1e-300 {
            break StopReason::Converged;
        }
        // Scale x = start + κ z with κ² = 1/(1 + |g|²): L-BFGS's first step
        // (−∇_z along z, step 1) is then minimize.m's first step
        // −g/(1 + |g|²); later steps are invariant to the scaling.
        let kappa = shrink / (1.0 + g_start.norm_squared()).sqrt();
        let rest = budget.max_line_searches - line_searches();
        let outcome = run_leg(tracker, &start, Some(kappa), rest, options);
        if let Some(abort) = tracker.borrow().abort {
            match abort {
                Abort::Cancelled => return Err(CoreError::Cancelled),
                Abort::Budget => break StopReason::EvaluationBudget,
            }
        }
        match outcome {
            Ok(TerminationStatus::Terminated(TerminationReason::SolverExit(_))) | Err(_) => {}
            Ok(
                TerminationStatus::Terminated(TerminationReason::MaxItersReached)
                | TerminationStatus::NotTerminated,
            ) => break StopReason::LineSearchBudget,
            Ok(TerminationStatus::Terminated(_)) => break StopReason::Converged,
        }
        // A failed line search: restart from the best point if it improved,
        // else from the same point with a first step 4× shorter.
        if restarts >= budget.max_restarts {
            break StopReason::LineSearchFailed;
        }
        let best = tracker.borrow().best.clone();
        let Some((best_value, best_param, _)) = best else {
            break StopReason::LineSearchFailed;
        };
        restarts += 1;
        if best_value < start_value {
            let vg = tracker.borrow_mut().eval(&best_param);
            match vg {
                Ok((v, g)) => {
                    start = best_param;
                    start_value = v;
                    g_start = g;
                    shrink = 1.0;
                }
                Err(_) => {
                    if tracker.borrow().abort == Some(Abort::Cancelled) {
                        return Err(CoreError::Cancelled);
                    }
                    break StopReason::LineSearchFailed;
                }
            }
        } else {
            shrink /= 4.0;
        }
    };
    Ok((stop, restarts))
}

/// The runs and restarts of [`Strategy::FailureWall`].
fn failure_wall(
    tracker: &RefCell<Tracker<'_, '_>>,
    x0: &DVector<f64>,
    options: &Options,
) -> Result<(StopReason, usize), CoreError> {
    let budget = &options.budget;
    let line_searches = || tracker.borrow().line_searches.get();
    let mut x = x0.clone();
    let mut restarts = 0usize;
    let mut stop = StopReason::LineSearchBudget;
    let mut stale_failures = 0usize;
    while line_searches() < budget.max_line_searches && tracker.borrow().abort.is_none() {
        let remaining = budget.max_line_searches - line_searches();
        let best_before = tracker.borrow().best.as_ref().map(|b| b.0);
        // argmin reports a failed line search as a normal exit with a
        // solver-specific reason; it is treated like an error.
        let failed = match run_leg(tracker, &x, None, remaining, options) {
            Ok(TerminationStatus::Terminated(TerminationReason::SolverExit(_))) => true,
            Ok(status) => {
                stop = match status {
                    TerminationStatus::Terminated(TerminationReason::MaxItersReached)
                    | TerminationStatus::NotTerminated => StopReason::LineSearchBudget,
                    TerminationStatus::Terminated(_) => StopReason::Converged,
                };
                false
            }
            Err(_) => true,
        };
        if !failed {
            break;
        }
        let t = tracker.borrow();
        match t.abort {
            Some(Abort::Cancelled) => return Err(CoreError::Cancelled),
            Some(Abort::Budget) => {
                stop = StopReason::EvaluationBudget;
                break;
            }
            None => {}
        }
        let best_after = t.best.as_ref().map(|b| b.0);
        if best_after >= best_before {
            stale_failures += 1;
        } else {
            stale_failures = 0;
        }
        if restarts >= budget.max_restarts || stale_failures >= 2 {
            stop = StopReason::LineSearchFailed;
            break;
        }
        stop = StopReason::LineSearchBudget;
        restarts += 1;
        if let Some(b) = &t.best {
            x = b.1.clone();
        }
    }
    Ok((stop, restarts))
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use super::*;

    fn rosenbrock(p: &DVector<f64>) -> Result<(f64, DVector<f64>), CoreError> {
        let (x, y) = (p[0], p[1]);
        let v = (1.0 - x).powi(2) + 100.0 * (y - x * x).powi(2);
        let g = DVector::from_column_slice(&[
            -2.0 * (1.0 - x) - 400.0 * x * (y - x * x),
            200.0 * (y - x * x),
        ]);
        Ok((v, g))
    }

    #[test]
    fn a_run_cut_by_the_evaluation_budget_still_counts_its_line_searches() {
        // Reference: L-BFGS on Rosenbrock needs well over 30 evaluations, so
        // the evaluation budget stops it mid-run; the line searches it
        // finished before (at least one per few evaluations) are reported.
        let mut f = rosenbrock;
        let r = minimize(
            &mut f,
            &DVector::from_column_slice(&[-1.2, 1.0]),
            &Options::safe_first_step(&Budget {
                max_line_searches: 1000,
                max_evaluations: 30,
                ..Budget::default()
            }),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        assert_eq!(r.stop, StopReason::EvaluationBudget);
        assert_eq!(r.evaluations, 30);
        assert!(
            r.line_searches >= 5 && r.line_searches < 30,
            "{}",
            r.line_searches
        );
    }

    #[test]
    fn finds_the_rosenbrock_minimum() {
        // Reference: the known minimum (1, 1) of Rosenbrock's function.
        let mut f = rosenbrock;
        let mut seen = Vec::new();
        let r = minimize(
            &mut f,
            &DVector::from_column_slice(&[-1.2, 1.0]),
            &Options::safe_first_step(&Budget::default()),
            &mut |p| seen.push((p.evaluations, p.best_value)),
            &|| false,
        )
        .unwrap();
        assert!(
            (r.params[0] - 1.0).abs() < 1e-5 && (r.params[1] - 1.0).abs() < 1e-5,
            "{r:?}"
        );
        assert!(r.value < 1e-9);
        assert!((r.initial_value - 24.2).abs() < 1e-12);
        assert_eq!(seen.len() as u64, r.evaluations);
        // Progress reports the best value so far: non-increasing.
        assert!(seen.windows(2).all(|w| w[1].1 <= w[0].1));
    }

    #[test]
    fn respects_the_evaluation_and_line_search_budgets() {
        let mut f = rosenbrock;
        let x0 = DVector::from_column_slice(&[-1.2, 1.0]);
        let b = Budget {
            max_evaluations: 7,
            ..Budget::default()
        };
        let r = minimize(
            &mut f,
            &x0,
            &Options::safe_first_step(&b),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        assert_eq!(r.stop, StopReason::EvaluationBudget);
        assert!(r.evaluations <= 7);
        assert!(r.value < r.initial_value);
        let b = Budget {
            max_line_searches: 3,
            ..Budget::default()
        };
        let r = minimize(
            &mut f,
            &x0,
            &Options::safe_first_step(&b),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        assert_eq!(r.stop, StopReason::LineSearchBudget);
        assert_eq!(r.line_searches, 3);
    }

    #[test]
    fn cancellation_returns_cancelled() {
        let calls = Cell::new(0);
        let mut f = |p: &DVector<f64>| {
            calls.set(calls.get() + 1);
            rosenbrock(p)
        };
        let r = minimize(
            &mut f,
            &DVector::from_column_slice(&[-1.2, 1.0]),
            &Options::safe_first_step(&Budget::default()),
            &mut |_| {},
            &|| calls.get() >= 5,
        );
        assert_eq!(r, Err(CoreError::Cancelled));
        assert_eq!(calls.get(), 5);
    }

    #[test]
    fn restarts_after_failed_evaluations() {
        // The 2nd and 3rd evaluations fail (the first trial points of the
        // first two line searches): two restarts with shorter first steps,
        // then convergence to the quadratic's minimum (1.5, −1).
        let calls = Cell::new(0);
        let mut f = |p: &DVector<f64>| {
            calls.set(calls.get() + 1);
            if calls.get() == 2 || calls.get() == 3 {
                return Err(CoreError::NonFinite { what: "test" });
            }
            let d = p - DVector::from_column_slice(&[1.5, -1.0]);
            Ok((d.norm_squared() * 50.0, d * 100.0))
        };
        let r = minimize(
            &mut f,
            &DVector::from_column_slice(&[0.0, 0.0]),
            &Options::safe_first_step(&Budget::default()),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        assert_eq!(r.restarts, 2, "{r:?}");
        assert!(r.value < 1e-8, "{r:?}");
        // An error at the start is the objective's error.
        let mut g = |_: &DVector<f64>| -> Result<(f64, DVector<f64>), CoreError> {
            Err(CoreError::NonFinite { what: "test" })
        };
        let r = minimize(
            &mut g,
            &DVector::from_column_slice(&[3.0, 0.0]),
            &Options::safe_first_step(&Budget::default()),
            &mut |_| {},
            &|| false,
        );
        assert_eq!(r, Err(CoreError::NonFinite { what: "test" }));
    }

    // The failure-wall strategy (GP training's).

    /// Reference: the Rosenbrock minimum (1, 1).
    #[test]
    fn failure_wall_finds_the_rosenbrock_minimum() {
        let mut f = rosenbrock;
        let r = minimize(
            &mut f,
            &DVector::from_vec(vec![-1.2, 1.0]),
            &Options::failure_wall(200),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        assert!(
            (r.params[0] - 1.0).abs() < 1e-5 && (r.params[1] - 1.0).abs() < 1e-5,
            "{r:?}"
        );
        assert!(r.value < r.initial_value);
        assert!(r.line_searches <= 200);
    }

    /// The budget is respected and the best point is returned (its value
    /// recomputed independently).
    #[test]
    fn failure_wall_keeps_its_budget_and_the_best_point() {
        let mut f = rosenbrock;
        let r = minimize(
            &mut f,
            &DVector::from_vec(vec![-1.2, 1.0]),
            &Options::failure_wall(3),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        assert!(r.line_searches <= 3);
        assert_eq!(r.stop, StopReason::LineSearchBudget);
        assert!(r.value <= r.initial_value);
        assert_eq!(rosenbrock(&r.params).unwrap().0, r.value);
    }

    /// An objective that fails in a region: the failures are walls, the run
    /// still returns the best finite point; cancellation is an error.
    #[test]
    fn failure_wall_backs_off_failures_and_cancels() {
        // f = (x − 3)² but "fails" for x > 2.5: the minimum over the feasible
        // set is approached from below.
        let mut f = |x: &DVector<f64>| {
            if x[0] > 2.5 {
                Err(CoreError::NotPositiveDefinite {
                    what: "test",
                    max_jitter: 0.0,
                })
            } else {
                Ok((
                    (x[0] - 3.0).powi(2),
                    DVector::from_element(1, 2.0 * (x[0] - 3.0)),
                ))
            }
        };
        let r = minimize(
            &mut f,
            &DVector::from_element(1, 0.0),
            &Options::failure_wall(50),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        assert!(r.params[0] <= 2.5 && r.value < 9.0, "{r:?}");
        assert!(r.failed_evaluations >= 1, "{r:?}");
        let calls = Cell::new(0);
        let mut g = |x: &DVector<f64>| {
            calls.set(calls.get() + 1);
            rosenbrock(x)
        };
        let c = minimize(
            &mut g,
            &DVector::from_vec(vec![-1.2, 1.0]),
            &Options::failure_wall(50),
            &mut |_| {},
            &|| calls.get() >= 3,
        );
        assert_eq!(c, Err(CoreError::Cancelled));
        assert_eq!(calls.get(), 3);
    }
}
