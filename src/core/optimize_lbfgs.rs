//! Minimise a smooth function with its gradient: argmin's L-BFGS with the
//! More–Thuente line search, under an iteration budget, with restarts.
//!
//! Shared by GP training (`core::gp::train`), the joint likelihood of known
//! relations and policy search. The objective is a closure
//! `FnMut(&DVector<f64>) -> Result<(f64, DVector<f64>), CoreError>` returning
//! the value and the gradient together (they share almost all work); argmin
//! asks for cost and gradient separately at the same point, so the last
//! evaluation is cached.
//!
//! Robustness (DEPENDENCIES.md, PILCO `util/minimize.m` practice): More–Thuente
//! can fail with "search direction must be a descent direction" (curvature
//! pairs gone stale, non-smooth numerical noise), and the objective itself
//! can fail at an extreme trial point (a Cholesky that does not exist even
//! with jitter). A failed (or non-finite) evaluation at a trial point is
//! reported to the line search as a high wall, f_best + 10⁶ (1 + |f_best|),
//! so More–Thuente brackets and backtracks towards the last good point. When
//! the line search itself fails, L-BFGS is restarted with fresh memory from
//! the best point seen so far, up to `max_restarts` times (and given up after
//! two restarts in a row that found nothing better). The result is always
//! the best point seen over all evaluations, so a failed run never loses
//! progress.
//!
//! (`core::optimize` holds the policy-search helper's own variant with a
//! `minimize.m`-style first step; this one is the plain closure interface.)
//!
//! The `progress` callback runs after every evaluation and may stop the run
//! ([`Control::Stop`]: return the best point so far) or cancel it
//! ([`Control::Cancel`]: return `CoreError::Cancelled`).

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

/// Settings of [`minimise`].
#[derive(Debug, Clone, PartialEq)]
pub struct MinimiseOptions {
    /// Total L-BFGS iterations over all restarts.
    pub max_iterations: u64,
    /// Hard cap on objective evaluations (line searches may take several
    /// per iteration).
    pub max_evaluations: u64,
    /// Number of curvature pairs L-BFGS keeps.
    pub memory: usize,
    /// Restarts from the best point after a line-search or objective failure.
    pub max_restarts: usize,
    /// Stop when ‖∇f‖ falls below this.
    pub tolerance_grad: f64,
    /// Stop when |Δf| between iterations falls below this.
    pub tolerance_cost: f64,
}

impl Default for MinimiseOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            max_evaluations: 400,
            memory: 10,
            max_restarts: 5,
            tolerance_grad: 1e-8,
            tolerance_cost: 1e-12,
        }
    }
}

impl MinimiseOptions {
    /// Default options with an iteration budget (evaluations capped at
    /// 4 × iterations + 20).
    pub fn with_iterations(max_iterations: u64) -> Self {
        Self {
            max_iterations,
            max_evaluations: 4 * max_iterations + 20,
            ..Self::default()
        }
    }
}

/// What the progress callback sees after each evaluation.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    /// Objective evaluations so far (this one included).
    pub evaluations: u64,
    /// Completed L-BFGS iterations so far, over all restarts.
    pub iterations: u64,
    /// Value at the point just evaluated (NaN if the evaluation failed).
    pub value: f64,
    /// Best value so far.
    pub best_value: f64,
    /// Best point so far.
    pub best_x: &'a DVector<f64>,
}

/// The progress callback's answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    Continue,
    /// Stop and return the best point so far.
    Stop,
    /// Abandon: `minimise` returns `CoreError::Cancelled`.
    Cancel,
}

/// Result of [`minimise`].
#[derive(Debug, Clone, PartialEq)]
pub struct MinimiseReport {
    /// Best point seen over all evaluations.
    pub x: DVector<f64>,
    /// f(x).
    pub value: f64,
    /// ∇f(x).
    pub gradient: DVector<f64>,
    /// f(x0).
    pub initial_value: f64,
    /// L-BFGS iterations over all runs.
    pub iterations: u64,
    /// Objective evaluations.
    pub evaluations: u64,
    /// Restarts after a line-search or objective failure.
    pub restarts: usize,
    /// Evaluations where the objective failed (reported to the line search
    /// as a high wall).
    pub failed_evaluations: u64,
    /// Why the last run ended (argmin's termination reason, or the failure).
    pub termination: String,
}

type Objective<'f> = dyn FnMut(&DVector<f64>) -> Result<(f64, DVector<f64>), CoreError> + 'f;
type ProgressFn<'f> = dyn FnMut(&Progress<'_>) -> Control + 'f;

/// Why evaluations were refused.
#[derive(Debug, Clone, PartialEq)]
enum Halt {
    Stop(String),
    Cancel,
}

struct Shared<'f> {
    objective: &'f mut Objective<'f>,
    progress: &'f mut ProgressFn<'f>,
    max_evaluations: u64,
    /// Last evaluation (x, f, g), served to argmin's separate calls.
    last: Option<(DVector<f64>, f64, DVector<f64>)>,
    best: Option<(DVector<f64>, f64, DVector<f64>)>,
    evaluations: u64,
    iterations: Rc<Cell<u64>>,
    halt: Option<Halt>,
    last_error: Option<CoreError>,
    failed_evaluations: u64,
}

/// How far above the best value a failed evaluation is reported to argmin,
/// relative to 1 + |f_best|.
const FAILURE_PENALTY: f64 = 1e6;

impl Shared<'_> {
    fn evaluate(&mut self, x: &DVector<f64>) -> Result<(f64, DVector<f64>), ArgminError> {
        if let Some((lx, f, g)) = &self.last
            && lx == x
        {
            return Ok((*f, g.clone()));
        }
        if self.halt.is_some() {
            return Err(ArgminError::msg("halted"));
        }
        if self.evaluations >= self.max_evaluations {
            self.halt = Some(Halt::Stop("evaluation budget exhausted".into()));
            return Err(ArgminError::msg("evaluation budget exhausted"));
        }
        self.evaluations += 1;
        let result = match (self.objective)(x) {
            Ok((f, g)) if f.is_finite() && g.iter().all(|v| v.is_finite()) => {
                if g.len() != x.len() {
                    Err(CoreError::DimensionMismatch {
                        what: "objective gradient",
                        expected: x.len(),
                        got: g.len(),
                    })
                } else {
                    Ok((f, g))
                }
            }
            Ok(_) => Err(CoreError::NonFinite {
                what: "objective value or gradient",
            }),
            Err(e) => Err(e),
        };
        let value = result.as_ref().map(|r| r.0).unwrap_or(f64::NAN);
        if let Ok((f, g)) = &result
            && self.best.as_ref().is_none_or(|b| *f < b.1)
        {
            self.best = Some((x.clone(), *f, g.clone()));
        }
        if let Some(best) = &self.best {
            let control = (self.progress)(&Progress {
                evaluations: self.evaluations,
                iterations: self.iterations.get(),
                value,
                best_value: best.1,
                best_x: &best.0,
            });
            match control {
                Control::Continue => {}
                Control::Stop => self.halt = Some(Halt::Stop("stopped by caller".into())),
                Control::Cancel => self.halt = Some(Halt::Cancel),
            }
        }
        match result {
            Ok((f, g)) => {
                self.last = Some((x.clone(), f, g.clone()));
                if self.halt.is_some() {
                    return Err(ArgminError::msg("halted"));
                }
                Ok((f, g))
            }
            Err(e) => {
                self.failed_evaluations += 1;
                if matches!(e, CoreError::Cancelled) {
                    self.halt = Some(Halt::Cancel);
                }
                let msg = e.to_string();
                self.last_error = Some(e);
                match (&self.halt, &self.best) {
                    // A failed trial point acts as a high wall: the value is
                    // far above the best, so More–Thuente brackets the step
                    // and backtracks towards the last good point.
                    (None, Some((_, fb, gb))) => {
                        let f = fb + FAILURE_PENALTY * (1.0 + fb.abs());
                        let g = gb.clone();
                        self.last = Some((x.clone(), f, g.clone()));
                        Ok((f, g))
                    }
                    _ => Err(ArgminError::msg(msg)),
                }
            }
        }
    }
}

struct ProblemRef<'s, 'f>(&'s RefCell<Shared<'f>>);

impl CostFunction for ProblemRef<'_, '_> {
    type Param = DVector<f64>;
    type Output = f64;
    fn cost(&self, p: &DVector<f64>) -> Result<f64, ArgminError> {
        self.0.borrow_mut().evaluate(p).map(|r| r.0)
    }
}

impl Gradient for ProblemRef<'_, '_> {
    type Param = DVector<f64>;
    type Gradient = DVector<f64>;
    fn gradient(&self, p: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
        self.0.borrow_mut().evaluate(p).map(|r| r.1)
    }
}

/// Counts completed iterations even when a run ends in an error.
struct IterationCounter(Rc<Cell<u64>>);

impl<I> Observe<I> for IterationCounter {
    fn observe_iter(&mut self, _state: &I, _kv: &KV) -> Result<(), ArgminError> {
        self.0.set(self.0.get() + 1);
        Ok(())
    }
}

/// Minimise `objective` from `x0` with L-BFGS (More–Thuente), restarting from
/// the best point after failures (module docs), within `options`' budget.
///
/// `objective(x)` returns (f(x), ∇f(x)) with ∇f of the same length as x.
/// Errors: `Cancelled` when `progress` (or the objective) cancels;
/// the objective's own error if it fails already at x0; `Optimisation` for
/// invalid options.
pub fn minimise<F, P>(
    mut objective: F,
    x0: DVector<f64>,
    options: &MinimiseOptions,
    mut progress: P,
) -> Result<MinimiseReport, CoreError>
where
    F: FnMut(&DVector<f64>) -> Result<(f64, DVector<f64>), CoreError>,
    P: FnMut(&Progress<'_>) -> Control,
{
    if options.memory == 0 {
        return Err(CoreError::Optimisation("L-BFGS memory must be ≥ 1".into()));
    }
    let iterations = Rc::new(Cell::new(0u64));
    let shared = RefCell::new(Shared {
        objective: &mut objective,
        progress: &mut progress,
        max_evaluations: options.max_evaluations.max(1),
        last: None,
        best: None,
        evaluations: 0,
        iterations: iterations.clone(),
        halt: None,
        last_error: None,
        failed_evaluations: 0,
    });
    // The starting point: its failure is the caller's error.
    let first = shared.borrow_mut().evaluate(&x0);
    let initial_value = match first {
        Ok((f, _)) => f,
        Err(_) => {
            let mut s = shared.borrow_mut();
            if s.halt == Some(Halt::Cancel) {
                return Err(CoreError::Cancelled);
            }
            return Err(s.last_error.take().unwrap_or_else(|| {
                CoreError::Optimisation("objective failed at the starting point".into())
            }));
        }
    };
    let mut x = x0;
    let mut restarts = 0usize;
    let mut termination = String::from("iteration budget exhausted");
    let mut stale_failures = 0usize;
    while iterations.get() < options.max_iterations && shared.borrow().halt.is_none() {
        let remaining = options.max_iterations - iterations.get();
        let best_before = shared.borrow().best.as_ref().map(|b| b.1);
        let solver = LBFGS::new(MoreThuenteLineSearch::new(), options.memory)
            .with_tolerance_grad(options.tolerance_grad)
            .and_then(|s| s.with_tolerance_cost(options.tolerance_cost))
            .map_err(|e| CoreError::Optimisation(e.to_string()))?;
        let start = x.clone();
        let run = Executor::new(ProblemRef(&shared), solver)
            .configure(|state| state.param(start).max_iters(remaining))
            .add_observer(IterationCounter(iterations.clone()), ObserverMode::Always)
            .run();
        // argmin reports a failed line search as a normal exit with a
        // solver-specific reason; treat it like an error.
        let failure = match run {
            Ok(result) => match result.state().get_termination_status() {
                TerminationStatus::Terminated(TerminationReason::SolverExit(why)) => {
                    Some(why.clone())
                }
                status => {
                    termination = status.to_string();
                    None
                }
            },
            Err(e) => Some(e.to_string()),
        };
        let Some(why) = failure else { break };
        let s = shared.borrow();
        match &s.halt {
            Some(Halt::Cancel) => return Err(CoreError::Cancelled),
            Some(Halt::Stop(reason)) => {
                termination = reason.clone();
                break;
            }
            None => {}
        }
        let best_after = s.best.as_ref().map(|b| b.1);
        if best_after >= best_before {
            stale_failures += 1;
        } else {
            stale_failures = 0;
        }
        if restarts >= options.max_restarts || stale_failures >= 2 {
            termination = format!("gave up after {restarts} restarts: {why}");
            break;
        }
        termination = format!("restarted after: {why}");
        restarts += 1;
        if let Some(b) = &s.best {
            x = b.0.clone();
        }
    }
    let s = shared.into_inner();
    let (x, value, gradient) = s
        .best
        .ok_or_else(|| CoreError::Optimisation("no successful evaluation".into()))?;
    Ok(MinimiseReport {
        x,
        value,
        gradient,
        initial_value,
        iterations: iterations.get(),
        evaluations: s.evaluations,
        restarts,
        failed_evaluations: s.failed_evaluations,
        termination,
    })
}

/// A progress callback that never stops the run.
pub fn no_progress(_: &Progress<'_>) -> Control {
    Control::Continue
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rosenbrock(x: &DVector<f64>) -> Result<(f64, DVector<f64>), CoreError> {
        let (a, b) = (x[0], x[1]);
        let f = (1.0 - a).powi(2) + 100.0 * (b - a * a).powi(2);
        let g = DVector::from_vec(vec![
            -2.0 * (1.0 - a) - 400.0 * a * (b - a * a),
            200.0 * (b - a * a),
        ]);
        Ok((f, g))
    }

    /// Reference: the Rosenbrock minimum (1, 1).
    #[test]
    fn finds_rosenbrock_minimum() {
        let r = minimise(
            rosenbrock,
            DVector::from_vec(vec![-1.2, 1.0]),
            &MinimiseOptions::with_iterations(200),
            no_progress,
        )
        .unwrap();
        assert!(
            (r.x[0] - 1.0).abs() < 1e-5 && (r.x[1] - 1.0).abs() < 1e-5,
            "{:?}",
            r
        );
        assert!(r.value < r.initial_value);
        assert!(r.iterations <= 200);
    }

    /// The budget is respected and the best point is returned.
    #[test]
    fn budget_and_best_point() {
        let r = minimise(
            rosenbrock,
            DVector::from_vec(vec![-1.2, 1.0]),
            &MinimiseOptions::with_iterations(3),
            no_progress,
        )
        .unwrap();
        assert!(r.iterations <= 3);
        assert!(r.value <= r.initial_value);
        assert_eq!(rosenbrock(&r.x).unwrap().0, r.value);
    }

    /// An objective that fails in a region: the run restarts and still
    /// returns the best finite point; cancellation is an error.
    #[test]
    fn failures_restart_and_cancel_errors() {
        // f = (x − 3)² but "fails" for x > 2.5: the minimum over the feasible
        // set is approached from below.
        let f = |x: &DVector<f64>| {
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
        let r = minimise(
            f,
            DVector::from_element(1, 0.0),
            &MinimiseOptions::with_iterations(50),
            no_progress,
        )
        .unwrap();
        assert!(r.x[0] <= 2.5 && r.value < 9.0, "{r:?}");
        let mut calls = 0;
        let c = minimise(
            rosenbrock,
            DVector::from_vec(vec![-1.2, 1.0]),
            &MinimiseOptions::with_iterations(50),
            |_: &Progress<'_>| {
                calls += 1;
                if calls > 3 {
                    Control::Cancel
                } else {
                    Control::Continue
                }
            },
        );
        assert_eq!(c, Err(CoreError::Cancelled));
    }
}
