//! Gradient-based minimisation with budgets, restarts and cancellation, and
//! policy optimisation over J(ψ) (MATH.md §6, §9; PILCO `base/learnPolicy.m`
//! with `util/minimize.m`).
//!
//! [`minimize`] runs argmin's L-BFGS with a More–Thuente line search on an
//! objective returning (value, gradient). Around it:
//!
//! - **Budgets**: at most `max_line_searches` L-BFGS iterations (one line
//!   search each, PILCO's `opt.length`) and at most `max_evaluations`
//!   objective evaluations overall.
//! - **A safe first step**: each run optimises over z with ψ = ψ_start + κ z,
//!   κ² = 1/(1 + |g|²), so that L-BFGS's first trial step is
//!   −g/(1 + |g|²), the initial step of `minimize.m`: a large gradient cannot
//!   throw the first trial point far away. Later L-BFGS steps are invariant
//!   to this uniform scaling. Line-search steps are capped at 20× the natural
//!   one.
//! - **Restarts**: when a line search fails ("search direction must be a
//!   descent direction", a trial point the objective cannot evaluate, …)
//!   L-BFGS restarts from the best point seen with an empty memory; if
//!   nothing improved, from the same point with a first step 16× shorter;
//!   at most `max_restarts` times.
//! - **Cancellation**: `cancel()` is checked before every evaluation; when it
//!   says stop, [`minimize`] returns [`CoreError::Cancelled`].
//! - **Result**: the best evaluated point (lowest value), whatever the
//!   solver's final iterate.

use std::cell::RefCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use argmin::core::observers::{Observe, ObserverMode};
use argmin::core::{
    CostFunction, Error as ArgminError, Executor, Gradient, KV, State, TerminationReason,
};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use nalgebra::DVector;

use super::CoreError;
use super::dynamics::Dynamics;
use super::moments::{Gaussian, GaussianBlock, ParametricBlock};
use super::propagate::{Controller, Propagator};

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

/// Why the optimiser stopped.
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
}

impl StopReason {
    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::Converged => "converged",
            StopReason::LineSearchBudget => "line_search_budget",
            StopReason::EvaluationBudget => "evaluation_budget",
            StopReason::LineSearchFailed => "line_search_failed",
        }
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
    pub line_searches: u64,
    pub restarts: usize,
    pub stop: StopReason,
}

/// An objective: value and gradient at a point.
pub type Objective<'a> = dyn FnMut(&DVector<f64>) -> Result<(f64, DVector<f64>), CoreError> + 'a;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Abort {
    Cancelled,
    Budget,
}

struct Tracker<'a, 'b> {
    objective: &'a mut Objective<'b>,
    progress: &'a mut dyn FnMut(u64, f64),
    cancel: &'a dyn Fn() -> bool,
    max_evaluations: u64,
    evaluations: u64,
    best: Option<(f64, DVector<f64>)>,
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
        match (self.objective)(p) {
            Ok((v, g)) if v.is_finite() && g.iter().all(|x| x.is_finite()) => {
                if self.best.as_ref().is_none_or(|(b, _)| v < *b) {
                    self.best = Some((v, p.clone()));
                }
                self.cache = Some((p.clone(), v, g.clone()));
                let best = self.best.as_ref().map_or(v, |(b, _)| *b);
                (self.progress)(self.evaluations, best);
                Ok((v, g))
            }
            Ok(_) => {
                self.last_error = Some(CoreError::NonFinite {
                    what: "objective or gradient",
                });
                Err(ArgminError::msg("non-finite objective"))
            }
            Err(e) => {
                let msg = e.to_string();
                self.last_error = Some(e);
                Err(ArgminError::msg(msg))
            }
        }
    }
}

/// The argmin problem, in scaled coordinates z with ψ = base + κ z: a view
/// of the shared tracker.
struct Problem<'t, 'a, 'b> {
    tracker: &'t RefCell<Tracker<'a, 'b>>,
    base: DVector<f64>,
    kappa: f64,
}

impl Problem<'_, '_, '_> {
    fn psi(&self, z: &DVector<f64>) -> DVector<f64> {
        &self.base + z * self.kappa
    }
}

impl CostFunction for Problem<'_, '_, '_> {
    type Param = DVector<f64>;
    type Output = f64;
    fn cost(&self, z: &DVector<f64>) -> Result<f64, ArgminError> {
        self.tracker.borrow_mut().eval(&self.psi(z)).map(|(v, _)| v)
    }
}

impl Gradient for Problem<'_, '_, '_> {
    type Param = DVector<f64>;
    type Gradient = DVector<f64>;
    fn gradient(&self, z: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
        self.tracker
            .borrow_mut()
            .eval(&self.psi(z))
            .map(|(_, g)| g * self.kappa)
    }
}

/// The largest step along an L-BFGS direction (whose natural step is 1).
const MAX_STEP: f64 = 20.0;

/// Counts finished L-BFGS iterations (one line search each) as they happen,
/// so that a run cut short by the evaluation budget or by cancellation, whose
/// executor returns an error and no state, still reports its line searches.
struct IterationCounter(Arc<AtomicU64>);

impl<I> Observe<I> for IterationCounter {
    fn observe_iter(&mut self, _state: &I, _kv: &KV) -> Result<(), ArgminError> {
        self.0.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}

/// How one L-BFGS run ended: the line searches it finished, and its
/// termination, or `None` if the executor returned an error (an evaluation
/// failed or was refused by the budget).
fn run_leg(
    tracker: &RefCell<Tracker<'_, '_>>,
    start: &DVector<f64>,
    kappa: f64,
    max_iters: u64,
    memory: usize,
) -> (u64, Option<Option<TerminationReason>>) {
    let iterations = Arc::new(AtomicU64::new(0));
    let counter = IterationCounter(Arc::clone(&iterations));
    let termination = (|| {
        let ls = MoreThuenteLineSearch::new()
            .with_bounds(f64::EPSILON.sqrt(), MAX_STEP)
            .ok()?;
        let solver = LBFGS::new(ls, memory.max(1))
            .with_tolerance_grad(1e-10)
            .and_then(|s| s.with_tolerance_cost(1e-12))
            .ok()?;
        let problem = Problem {
            tracker,
            base: start.clone(),
            kappa,
        };
        let res = Executor::new(problem, solver)
            .configure(|st| st.param(DVector::zeros(start.len())).max_iters(max_iters))
            .add_observer(counter, ObserverMode::Always)
            .ctrlc(false)
            .timer(false)
            .run()
            .ok()?;
        Some(res.state().get_termination_reason().cloned())
    })();
    (iterations.load(Ordering::Relaxed), termination)
}

/// Minimises `objective` from `x0` by L-BFGS within `budget` (see the module
/// documentation). `progress(evaluation, best value so far)` is called after
/// every successful evaluation; `cancel()` before every evaluation.
///
/// Errors: [`CoreError::Cancelled`]; the objective's own error if it fails
/// at `x0`.
pub fn minimize(
    objective: &mut Objective<'_>,
    x0: &DVector<f64>,
    budget: &Budget,
    progress: &mut dyn FnMut(u64, f64),
    cancel: &dyn Fn() -> bool,
) -> Result<OptimReport, CoreError> {
    let tracker = RefCell::new(Tracker {
        objective,
        progress,
        cancel,
        max_evaluations: budget.max_evaluations.max(1),
        evaluations: 0,
        best: None,
        cache: None,
        abort: None,
        last_error: None,
    });
    // The value and gradient at the start (cached for the first run).
    let first = tracker.borrow_mut().eval(x0);
    let (initial_value, g0) = match first {
        Ok(vg) => vg,
        Err(_) => {
            let t = tracker.borrow();
            if t.abort == Some(Abort::Cancelled) {
                return Err(CoreError::Cancelled);
            }
            return Err(t.last_error.clone().unwrap_or_else(|| {
                CoreError::Optimisation("could not evaluate the objective at the start".into())
            }));
        }
    };
    let mut line_searches = 0u64;
    let mut restarts = 0usize;
    let mut start = x0.clone();
    let mut start_value = initial_value;
    let mut g_start = g0;
    let mut shrink = 1.0;
    let stop = loop {
        if line_searches >= budget.max_line_searches {
            break StopReason::LineSearchBudget;
        }
        if g_start.norm() < 1e-300 {
            break StopReason::Converged;
        }
        // Scale ψ = start + κ z with κ² = 1/(1 + |g|²): L-BFGS's first step
        // (−∇_z along z, step 1) is then minimize.m's first step
        // −g/(1 + |g|²); later steps are invariant to the scaling.
        let kappa = shrink / (1.0 + g_start.norm_squared()).sqrt();
        let rest = budget.max_line_searches - line_searches;
        let (done, outcome) = run_leg(&tracker, &start, kappa, rest, budget.memory);
        line_searches += done;
        if let Some(abort) = tracker.borrow().abort {
            match abort {
                Abort::Cancelled => return Err(CoreError::Cancelled),
                Abort::Budget => break StopReason::EvaluationBudget,
            }
        }
        if let Some(reason) = outcome {
            match reason {
                Some(TerminationReason::SolverExit(_)) => {}
                Some(TerminationReason::MaxItersReached) | None => {
                    break StopReason::LineSearchBudget;
                }
                Some(_) => break StopReason::Converged,
            }
        }
        // A failed line search: restart from the best point if it improved,
        // else from the same point with a first step 16× shorter
        // (minimize.m shrinks its step when an evaluation fails).
        if restarts >= budget.max_restarts {
            break StopReason::LineSearchFailed;
        }
        let best = tracker.borrow().best.clone();
        let Some((best_value, best_param)) = best else {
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
    let t = tracker.into_inner();
    let (value, params) = t.best.unwrap_or((initial_value, x0.clone()));
    Ok(OptimReport {
        params,
        value,
        initial_value,
        evaluations: t.evaluations,
        line_searches,
        restarts,
        stop,
    })
}

/// Optimises a policy's parameters ψ to minimise J(ψ) = Σ_{t=1..H} E[c(x_t)]
/// under `dynamics` from x_0 (PILCO `learnPolicy.m`), warm-starting from the
/// policy's current parameters. On success the policy holds the best ψ
/// found; on error (including cancellation) its parameters are restored.
#[allow(clippy::too_many_arguments)]
pub fn optimize_policy(
    dynamics: &dyn Dynamics,
    policy: &mut Controller,
    cost: &dyn GaussianBlock,
    x0: &Gaussian,
    horizon: usize,
    budget: &Budget,
    progress: &mut dyn FnMut(u64, f64),
    cancel: &dyn Fn() -> bool,
) -> Result<OptimReport, CoreError> {
    let start = policy.params();
    let result = {
        let policy = &mut *policy;
        let mut objective = |p: &DVector<f64>| -> Result<(f64, DVector<f64>), CoreError> {
            policy.set_params(p)?;
            let vg =
                Propagator::new(dynamics, &*policy, Some(cost))?.value_and_gradient(x0, horizon)?;
            Ok((vg.value, vg.gradient))
        };
        minimize(&mut objective, &start, budget, progress, cancel)
    };
    match result {
        Ok(r) => {
            policy.set_params(&r.params)?;
            Ok(r)
        }
        Err(e) => {
            policy.set_params(&start)?;
            Err(e)
        }
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use super::*;
    use crate::core::propagate::test_blocks::{test_controller, test_cost, test_dynamics, test_x0};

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
            &Budget {
                max_line_searches: 1000,
                max_evaluations: 30,
                ..Budget::default()
            },
            &mut |_, _| {},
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
            &Budget::default(),
            &mut |k, v| seen.push((k, v)),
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
        let r = minimize(&mut f, &x0, &b, &mut |_, _| {}, &|| false).unwrap();
        assert_eq!(r.stop, StopReason::EvaluationBudget);
        assert!(r.evaluations <= 7);
        assert!(r.value < r.initial_value);
        let b = Budget {
            max_line_searches: 3,
            ..Budget::default()
        };
        let r = minimize(&mut f, &x0, &b, &mut |_, _| {}, &|| false).unwrap();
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
            &Budget::default(),
            &mut |_, _| {},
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
            &Budget::default(),
            &mut |_, _| {},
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
            &Budget::default(),
            &mut |_, _| {},
            &|| false,
        );
        assert_eq!(r, Err(CoreError::NonFinite { what: "test" }));
    }

    #[test]
    fn policy_optimisation_lowers_the_value() {
        // Reference: J at the start, recomputed independently after the
        // optimisation at the parameters the policy ends with.
        let dynamics = test_dynamics();
        let cost = test_cost();
        let x0 = test_x0();
        let mut ctrl = test_controller(None);
        let h = 20;
        let j0 = Propagator::new(&dynamics, &ctrl, Some(&cost))
            .unwrap()
            .value(&x0, h)
            .unwrap();
        let budget = Budget {
            max_line_searches: 20,
            ..Budget::default()
        };
        let r = optimize_policy(
            &dynamics,
            &mut ctrl,
            &cost,
            &x0,
            h,
            &budget,
            &mut |_, _| {},
            &|| false,
        )
        .unwrap();
        assert_eq!(r.initial_value, j0);
        let j1 = Propagator::new(&dynamics, &ctrl, Some(&cost))
            .unwrap()
            .value(&x0, h)
            .unwrap();
        assert!((j1 - r.value).abs() < 1e-12);
        assert!(j1 < j0 - 0.1, "J went from {j0} to {j1}");
        // Cancelled: the parameters are restored.
        let before = ctrl.params();
        let r = optimize_policy(
            &dynamics,
            &mut ctrl,
            &cost,
            &x0,
            h,
            &budget,
            &mut |_, _| {},
            &|| true,
        );
        assert_eq!(r, Err(CoreError::Cancelled));
        assert_eq!(ctrl.params(), before);
    }
}
