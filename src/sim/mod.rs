//! Built-in simulated systems behind one [`System`] trait (SYSTEMS.md,
//! MATH.md §8).
//!
//! A system is an ODE ẋ = f(x, u) on the learner's state x (D) with an action
//! u (U), plus everything the learning loop needs to know about it: names,
//! which states are angles, which (position, velocity) pairs are known, the
//! action bounds, Δt, the default horizon, the initial-state distribution, the
//! measurement noise and the cost on the true state.
//!
//! [`rollout`] runs a policy on a system: x_0 ~ N(μ_0, Σ_0); at each step the
//! policy sees the noisy observation y_t ([`System::observation`]: by
//! default x_t + ε, ε ~ N(0, diag(σ²))); its action is clipped to
//! [−u_max, u_max] and held constant (zero-order hold) while Dormand–Prince
//! 5(4) (`ode_solvers::Dopri5`, rtol = atol = 1e-10) integrates the true
//! state over Δt. Costs are scored on the true state. A system can stop a
//! rollout ([`System::terminated`], e.g. a fallen unicycle), keeping or
//! discarding the step that ended it ([`System::keeps_terminal_step`]).
//! Everything random comes from one seeded [`ChaCha8Rng`], so the same seed
//! gives the same rollout.
//!
//! A discrete-time system ([`System::discrete_step`]) is stepped by its own
//! map instead.
//!
//! Systems: [`pendulum::Pendulum`] (paper VI-A, and PILCO's variant),
//! [`pendulum_euler::PendulumEuler`] (semi-implicit Euler, the common RL
//! benchmark form),
//! [`cartpole::CartPole`] (PILCO's benchmark), [`unicycle::Unicycle`]
//! (paper VI-B, as PILCO's own scenario sets it up; `unicycle-offset` is
//! pilcod's earlier set-up). Look them up with [`by_name`]. A system may also
//! carry the settings of its reference scenario ([`System::scenario`]) and
//! its own learning cost ([`System::learning_cost`]).

pub mod cartpole;
pub mod pendulum;
pub mod pendulum_euler;
pub mod unicycle;

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use thiserror::Error;

use crate::core::data::Transitions;
use crate::core::gp::sparse::SparseOptions;
use crate::core::policy::PolicyKind;

/// Relative and absolute tolerance of the Dormand–Prince integration
/// (SYSTEMS.md: "tight tolerances (1e-10 or better)").
pub const ODE_TOLERANCE: f64 = 1e-10;

/// Errors of the simulation layer.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SimError {
    /// No built-in system has this name.
    #[error("unknown system {name:?} (known: {known})")]
    UnknownSystem { name: String, known: String },
    /// Two things that must agree in size do not (e.g. the policy returned
    /// the wrong number of actions).
    #[error("{what}: expected {expected}, got {got}")]
    DimensionMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A value is NaN or infinite (a policy output, a state after a step).
    #[error("{what} contains a non-finite value")]
    NonFinite { what: &'static str },
    /// The ODE solver gave up.
    #[error("integration failed: {0}")]
    Integration(String),
    /// A parameter or request is invalid (non-positive Δt, zero horizon, …).
    #[error("invalid: {0}")]
    Invalid(String),
}

impl From<SimError> for crate::core::CoreError {
    fn from(e: SimError) -> Self {
        match e {
            SimError::DimensionMismatch {
                what,
                expected,
                got,
            } => crate::core::CoreError::DimensionMismatch {
                what,
                expected,
                got,
            },
            SimError::NonFinite { what } => crate::core::CoreError::NonFinite { what },
            other => crate::core::CoreError::InvalidSpec(other.to_string()),
        }
    }
}

/// A simulated dynamical system ẋ = f(x, u).
///
/// Shapes: states are D-vectors, actions U-vectors, in the order of
/// [`System::state_names`].
///
/// The systems' impls share one shape on purpose (`duplicates` pairs them):
/// each states its own names, pairs, bounds, Δt and noise in full, so that
/// a system reads in one place and no system's constants come from another's.
pub trait System: Send + Sync {
    /// The name [`by_name`] knows it by.
    fn name(&self) -> &str;
    /// Names of the D states, in order.
    fn state_names(&self) -> Vec<&'static str>;
    /// Names of the U actions, in order.
    fn action_names(&self) -> Vec<&'static str>;
    /// D.
    fn state_dim(&self) -> usize {
        self.state_names().len()
    }
    /// U.
    fn action_dim(&self) -> usize {
        self.action_names().len()
    }
    /// Indices of the states that are angles (GP and policy inputs use their
    /// sine and cosine).
    fn angle_states(&self) -> Vec<usize>;
    /// Known (position index, velocity index) pairs: velocity = d position/dt
    /// (MATH.md §7).
    fn position_velocity_pairs(&self) -> Vec<(usize, usize)>;
    /// u_max (U): actions are clipped to [−u_max, u_max] componentwise.
    fn action_bounds(&self) -> DVector<f64>;
    /// Δt, the zero-order-hold interval (s).
    fn dt(&self) -> f64;
    /// Default number of steps H of a rollout.
    fn default_horizon(&self) -> usize;
    /// μ_0 (D) of x_0 ~ N(μ_0, Σ_0).
    fn initial_mean(&self) -> DVector<f64>;
    /// Σ_0 (D × D), symmetric positive definite.
    fn initial_covariance(&self) -> DMatrix<f64>;
    /// Measurement noise variance σ² (D) added to each observed state.
    fn measurement_noise_variance(&self) -> DVector<f64>;
    /// The ODE right-hand side ẋ = f(x, u) (D) at state x (D), action u (U).
    fn rhs(&self, x: &DVector<f64>, u: &DVector<f64>) -> DVector<f64>;
    /// A discrete-time system's own step x_{t+1} = F(x_t, u_t) over Δt
    /// (D), which rollouts then use instead of integrating [`Self::rhs`]
    /// (e.g. [`pendulum_euler::PendulumEuler`]). Default: `None`, integrate.
    fn discrete_step(&self, _x: &DVector<f64>, _u: &DVector<f64>) -> Option<DVector<f64>> {
        None
    }
    /// The cost of a true state, in [0, 1] (each system documents its own).
    fn true_cost(&self, x: &DVector<f64>) -> f64;
    /// Whether the rollout must stop after reaching x (e.g. the unicycle has
    /// fallen over). Default: never.
    fn terminated(&self, _x: &DVector<f64>) -> bool {
        false
    }
    /// Whether a rollout counts as a success on the task (each system
    /// documents its criterion).
    fn solved(&self, rollout: &Rollout) -> bool;
    /// Whether the step into a [`System::terminated`] state is recorded
    /// (default) or discarded, as PILCO's `base/rollout.m` does (`H = i − 1`:
    /// neither that transition nor the state it reached is kept).
    fn keeps_terminal_step(&self) -> bool {
        true
    }
    /// What the learner observes of the true state x (D): by default
    /// y = x + ε, ε ~ N(0, diag(σ²)) with σ² = [`System::measurement_noise_variance`]
    /// (one standard normal per state, in order, from `rng`).
    fn observation(&self, x: &DVector<f64>, rng: &mut ChaCha8Rng) -> DVector<f64> {
        additive_noise(&self.measurement_noise_variance(), x, rng)
    }
    /// States the dynamics model leaves out of its GP input (PILCO's
    /// `dyni`); by default none.
    fn gp_input_exclusions(&self) -> Vec<usize> {
        Vec::new()
    }
    /// Bounds of the uniformly random actions of the initial rollouts
    /// (MATH.md §9 step 1): by default the action bounds.
    fn random_action_bounds(&self) -> DVector<f64> {
        self.action_bounds()
    }
    /// The policy class PILCO's scenario for this system uses (an RBF
    /// network of 20 centres unless the system says otherwise).
    fn policy_class(&self) -> PolicyClass {
        PolicyClass::Rbf { centres: 20 }
    }
    /// The learning-loop settings of the system's reference scenario (the
    /// PILCO package's settings file), where it has one; unset fields take
    /// the command line's generic defaults.
    fn scenario(&self) -> Scenario {
        Scenario::default()
    }
    /// The cost the learner minimises, as a specification over the state
    /// (matching [`System::true_cost`] in spirit; each system documents
    /// its own).
    fn learning_cost(&self) -> Result<crate::core::cost::CostSpec, crate::core::CoreError>;
}

/// A system's reference learning-loop settings ([`System::scenario`]);
/// `None` leaves a setting to the caller's generic default.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scenario {
    /// Random rollouts before the first iteration (PILCO's `J`).
    pub initial_rollouts: Option<usize>,
    /// Learning iterations (PILCO's `N`).
    pub iterations: Option<usize>,
    /// Policy optimisation: line searches per optimisation.
    pub policy_line_searches: Option<u64>,
    /// Policy optimisation: value-and-gradient evaluations (PILCO's
    /// `opt.length`, negative there: a count of evaluations).
    pub policy_evaluations: Option<u64>,
    /// GP training: line searches per GP (PILCO's `trainOpt`).
    pub train_line_searches: Option<u64>,
    /// GP training: evaluations per GP (or pair).
    pub train_evaluations: Option<u64>,
    /// Sparse (FITC) models above `threshold` transitions with `inducing`
    /// inducing inputs (PILCO's `dynmodel.induce`); the fields a scenario
    /// does not name take [`SparseOptions::default`].
    pub sparse: Option<SparseOptions>,
    /// Policy optimisations from fresh random policies per iteration besides
    /// the warm start (PILCO: 0).
    pub fresh_starts: Option<usize>,
}

/// The controller family of a system's learner ([`System::policy_class`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyClass {
    /// u = W x + b on the raw state (PILCO's unicycle, paper VI-B).
    Linear,
    /// An RBF network over the policy inputs with this many centres by
    /// default (PILCO's pendulum: 20 here, cart-pole: 10).
    Rbf { centres: usize },
}

impl PolicyClass {
    /// The kind stored policies carry (`linear`, `rbf`).
    pub fn kind(&self) -> PolicyKind {
        match self {
            PolicyClass::Linear => PolicyKind::Linear,
            PolicyClass::Rbf { .. } => PolicyKind::Rbf,
        }
    }
}

/// The known system names (for [`by_name`]).
pub const SYSTEM_NAMES: &[&str] = &[
    "pendulum",
    "pendulum-pilco",
    "pendulum-euler",
    "cartpole",
    "unicycle",
    "unicycle-offset",
];

/// Which published parameter set to use where the paper and the PILCO
/// package differ (only the pendulum differs; SYSTEMS.md).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Variant {
    /// The paper's numbers (Hall et al. 2012).
    #[default]
    Paper,
    /// The PILCO package's numbers.
    Pilco,
}

/// Looks up a built-in system. `"pendulum-pilco"` is the pendulum with
/// [`Variant::Pilco`] whatever `variant` says. Cart-pole and unicycle ignore
/// `variant`: `"unicycle"` is PILCO's own unicycle scenario,
/// `"unicycle-offset"` pilcod's earlier set-up
/// ([`unicycle::UnicycleSetup`]).
pub fn by_name(name: &str, variant: Variant) -> Result<Box<dyn System>, SimError> {
    use pendulum::{Pendulum, PendulumParams};
    match name {
        "pendulum" => Ok(Box::new(Pendulum::new(match variant {
            Variant::Paper => PendulumParams::paper(),
            Variant::Pilco => PendulumParams::pilco(),
        })?)),
        "pendulum-pilco" => Ok(Box::new(Pendulum::new(PendulumParams::pilco())?)),
        "pendulum-euler" => Ok(Box::new(pendulum_euler::PendulumEuler::default())),
        "cartpole" => Ok(Box::new(cartpole::CartPole::new(
            cartpole::CartPoleParams::default(),
        )?)),
        "unicycle" => Ok(Box::new(unicycle::Unicycle::new(
            unicycle::UnicycleParams::default(),
        )?)),
        "unicycle-offset" => Ok(Box::new(unicycle::Unicycle::new(
            unicycle::UnicycleParams::offset(),
        )?)),
        _ => Err(SimError::UnknownSystem {
            name: name.to_string(),
            known: SYSTEM_NAMES.join(", "),
        }),
    }
}

/// One run of a policy on a system.
///
/// T is the number of steps actually taken (the horizon, or fewer if the
/// system terminated early).
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// True states x_0 … x_T, (T + 1) × D.
    pub states: DMatrix<f64>,
    /// What the learner saw, y_t = x_t + ε_t, (T + 1) × D.
    pub observed: DMatrix<f64>,
    /// Clipped actions u_0 … u_{T−1} actually applied, T × U.
    pub actions: DMatrix<f64>,
    /// True costs c(x_0) … c(x_T), T + 1 entries (index matches `states`).
    pub costs: Vec<f64>,
    /// Whether [`System::terminated`] stopped the rollout before the horizon.
    pub terminated_early: bool,
    /// Δt of the system (s).
    pub dt: f64,
}

impl Rollout {
    /// T, the number of steps taken.
    pub fn steps(&self) -> usize {
        self.actions.nrows()
    }

    /// The duration T·Δt (s).
    pub fn duration(&self) -> f64 {
        self.steps() as f64 * self.dt
    }

    /// The actual cost-to-go Σ_{t=1..T} c(x_t) on the true states, the
    /// quantity whose expectation is J(ψ) (MATH.md §6: the sum starts at
    /// t = 1).
    pub fn cost_to_go(&self) -> f64 {
        self.costs.iter().skip(1).sum()
    }

    /// True state x_t (D).
    pub fn state(&self, t: usize) -> DVector<f64> {
        self.states.row(t).transpose()
    }

    /// The observed transitions (y_t, u_t, y_{t+1}), t = 0 … T−1, which is
    /// what a learner trains on.
    pub fn transitions(&self) -> Result<Transitions, crate::core::CoreError> {
        let t = self.steps();
        Transitions::new(
            self.observed.rows(0, t).into_owned(),
            self.actions.clone(),
            self.observed.rows(1, t).into_owned(),
        )
    }
}

/// Adapter: the system with a fixed (zero-order-held) action, as
/// `ode_solvers` wants it.
struct HeldAction<'a> {
    system: &'a dyn System,
    u: &'a DVector<f64>,
}

impl ode_solvers::System<f64, DVector<f64>> for HeldAction<'_> {
    fn system(&self, _t: f64, x: &DVector<f64>, dx: &mut DVector<f64>) {
        let f = self.system.rhs(x, self.u);
        dx.copy_from(&f);
    }
}

/// Integrates ẋ = f(x, u) with u held constant for `duration` seconds from x
/// (D), by Dormand–Prince 5(4) at rtol = atol = [`ODE_TOLERANCE`]. Returns
/// the state at the end (D).
pub fn integrate(
    system: &dyn System,
    x: &DVector<f64>,
    u: &DVector<f64>,
    duration: f64,
) -> Result<DVector<f64>, SimError> {
    check_len("state", x, system.state_dim())?;
    check_len("action", u, system.action_dim())?;
    if x.iter().any(|v| !v.is_finite()) {
        return Err(SimError::NonFinite { what: "state" });
    }
    if u.iter().any(|v| !v.is_finite()) {
        return Err(SimError::NonFinite { what: "action" });
    }
    if !(duration.is_finite() && duration > 0.0) {
        return Err(SimError::Invalid(format!(
            "integration duration must be positive, got {duration}"
        )));
    }
    let mut solver = ode_solvers::Dopri5::new(
        HeldAction { system, u },
        0.0,
        duration,
        duration,
        x.clone(),
        ODE_TOLERANCE,
        ODE_TOLERANCE,
    );
    solver.set_output(ode_solvers::OutputType::Sparse);
    solver
        .integrate()
        .map_err(|e| SimError::Integration(e.to_string()))?;
    let end = solver
        .y_out()
        .last()
        .cloned()
        .ok_or_else(|| SimError::Integration("solver returned no output".into()))?;
    if end.iter().any(|v| !v.is_finite()) {
        return Err(SimError::NonFinite {
            what: "integrated state",
        });
    }
    Ok(end)
}

/// One Δt step of the true dynamics under the action u (clipped to the
/// bounds first). Returns x_{t+1} (D).
pub fn step(
    system: &dyn System,
    x: &DVector<f64>,
    u: &DVector<f64>,
) -> Result<DVector<f64>, SimError> {
    let u = clip_action(system, u)?;
    advance(system, x, &u)
}

/// One Δt step under an (already clipped) action: the system's own
/// [`System::discrete_step`] if it has one, else the integration of its ODE.
fn advance(
    system: &dyn System,
    x: &DVector<f64>,
    u: &DVector<f64>,
) -> Result<DVector<f64>, SimError> {
    match system.discrete_step(x, u) {
        Some(next) => {
            check_len("discrete step", &next, system.state_dim())?;
            if next.iter().any(|v| !v.is_finite()) {
                return Err(SimError::NonFinite {
                    what: "state after a step",
                });
            }
            Ok(next)
        }
        None => integrate(system, x, u, system.dt()),
    }
}

/// Clips u (U) componentwise to [−u_max, u_max]; rejects NaN.
pub fn clip_action(system: &dyn System, u: &DVector<f64>) -> Result<DVector<f64>, SimError> {
    check_len("action", u, system.action_dim())?;
    if u.iter().any(|v| !v.is_finite()) {
        return Err(SimError::NonFinite {
            what: "policy action",
        });
    }
    let b = system.action_bounds();
    Ok(DVector::from_iterator(
        u.len(),
        u.iter().zip(b.iter()).map(|(&v, &m)| v.clamp(-m, m)),
    ))
}

/// Draws x_0 ~ N(μ_0, Σ_0) (D).
pub fn sample_initial_state(
    system: &dyn System,
    rng: &mut ChaCha8Rng,
) -> Result<DVector<f64>, SimError> {
    let d = system.state_dim();
    let mean = system.initial_mean();
    let cov = system.initial_covariance();
    check_len("initial mean", &mean, d)?;
    if cov.nrows() != d || cov.ncols() != d {
        return Err(SimError::DimensionMismatch {
            what: "initial covariance rows",
            expected: d,
            got: cov.nrows(),
        });
    }
    let chol = cov
        .cholesky()
        .ok_or_else(|| SimError::Invalid("initial covariance is not positive definite".into()))?;
    let z = DVector::from_iterator(d, (0..d).map(|_| rng.sample::<f64, _>(StandardNormal)));
    Ok(mean + chol.l() * z)
}

/// The initial-state distribution N(μ_0, Σ_0) as the numerics' Gaussian
/// (the starting point of the propagation, MATH.md §6).
pub fn initial_gaussian(system: &dyn System) -> crate::core::moments::Gaussian {
    crate::core::moments::Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance(),
    }
}

/// What the learner observes of x (D): [`System::observation`].
pub fn observe(system: &dyn System, x: &DVector<f64>, rng: &mut ChaCha8Rng) -> DVector<f64> {
    system.observation(x, rng)
}

/// y = x + ε, ε ~ N(0, diag(var)) (D), one standard normal per entry in
/// order.
pub fn additive_noise(var: &DVector<f64>, x: &DVector<f64>, rng: &mut ChaCha8Rng) -> DVector<f64> {
    DVector::from_iterator(
        x.len(),
        x.iter().zip(var.iter()).map(|(&v, &s2)| {
            let z: f64 = rng.sample(StandardNormal);
            v + s2.max(0.0).sqrt() * z
        }),
    )
}

/// Runs `policy` on `system` for up to `horizon` steps from x_0 ~ N(μ_0, Σ_0).
///
/// The policy sees the noisy observation y_t (D) and returns an action (U),
/// which is clipped to the bounds and held over Δt. The rollout stops early
/// when [`System::terminated`] holds for a new state; that last step is kept
/// or, if the system says so ([`System::keeps_terminal_step`], PILCO's
/// rule), discarded, so the rollout ends at the last state before it.
/// Random draws, in order: x_0, then y_t before each policy call, then y_T
/// (unless the discarded step's y_t is the last observation).
pub fn rollout(
    system: &dyn System,
    policy: &mut dyn FnMut(&DVector<f64>) -> DVector<f64>,
    horizon: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Rollout, SimError> {
    let x0 = sample_initial_state(system, rng)?;
    rollout_from(system, x0, policy, horizon, rng)
}

/// [`rollout`] from a given true initial state x_0 (D).
pub fn rollout_from(
    system: &dyn System,
    x0: DVector<f64>,
    policy: &mut dyn FnMut(&DVector<f64>) -> DVector<f64>,
    horizon: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Rollout, SimError> {
    let d = system.state_dim();
    let u_dim = system.action_dim();
    if horizon == 0 {
        return Err(SimError::Invalid("horizon must be at least 1".into()));
    }
    check_len("initial state", &x0, d)?;
    let mut states: Vec<DVector<f64>> = Vec::with_capacity(horizon + 1);
    let mut observed = Vec::with_capacity(horizon + 1);
    let mut actions = Vec::with_capacity(horizon);
    let mut terminated_early = false;
    let mut last_observation = None;
    let mut x = x0;
    for t in 0..horizon {
        let y = observe(system, &x, rng);
        let u = clip_action(system, &policy(&y))?;
        let next = advance(system, &x, &u)?;
        if system.terminated(&next) && !system.keeps_terminal_step() {
            // PILCO's rollout.m: the step that violates the constraint is
            // not recorded; the rollout ends at x_t, observed as y_t.
            terminated_early = true;
            last_observation = Some(y);
            break;
        }
        states.push(x);
        observed.push(y);
        actions.push(u);
        x = next;
        if system.terminated(&x) {
            terminated_early = t + 1 < horizon;
            break;
        }
    }
    let y = match last_observation {
        Some(y) => y,
        None => observe(system, &x, rng),
    };
    states.push(x);
    observed.push(y);
    let costs = states.iter().map(|s| system.true_cost(s)).collect();
    Ok(Rollout {
        states: stack_rows(&states, d),
        observed: stack_rows(&observed, d),
        actions: stack_rows(&actions, u_dim),
        costs,
        terminated_early,
        dt: system.dt(),
    })
}

/// A rollout with actions drawn uniformly in the system's random-action
/// bounds ([`System::random_action_bounds`], by default [−u_max, u_max]) at
/// each step (MATH.md §9 step 1), from the same `rng`.
pub fn random_rollout(
    system: &dyn System,
    horizon: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Rollout, SimError> {
    let bounds = system.random_action_bounds();
    let x0 = sample_initial_state(system, rng)?;
    // The policy closure cannot borrow `rng` while `rollout_from` does, so the
    // actions come from a second generator seeded from the first.
    let mut action_rng = {
        use rand::SeedableRng;
        ChaCha8Rng::seed_from_u64(rng.random())
    };
    let mut policy = |_: &DVector<f64>| {
        DVector::from_iterator(
            bounds.len(),
            bounds.iter().map(|&m| {
                if m > 0.0 {
                    action_rng.random_range(-m..=m)
                } else {
                    0.0
                }
            }),
        )
    };
    rollout_from(system, x0, &mut policy, horizon, rng)
}

pub use crate::core::data::wrap_angle;

fn check_len(what: &'static str, v: &DVector<f64>, expected: usize) -> Result<(), SimError> {
    if v.len() != expected {
        return Err(SimError::DimensionMismatch {
            what,
            expected,
            got: v.len(),
        });
    }
    Ok(())
}

fn stack_rows(rows: &[DVector<f64>], cols: usize) -> DMatrix<f64> {
    DMatrix::from_fn(rows.len(), cols, |i, j| rows[i][j])
}

/// Whether every state in the last `window` seconds of a rollout satisfies
/// `ok` (and the rollout lasts at least that long). Shared by the systems'
/// [`System::solved`].
pub(crate) fn holds_over_last(
    rollout: &Rollout,
    window: f64,
    ok: impl Fn(&DVector<f64>) -> bool,
) -> bool {
    let t = rollout.steps();
    // Number of steps in the window, rounded to absorb Δt's binary error.
    let k = (window / rollout.dt).round() as usize;
    if k == 0 || t < k || rollout.states.nrows() != t + 1 {
        return false;
    }
    (t - k..=t).all(|i| ok(&rollout.state(i)))
}

#[cfg(test)]
mod tests {
    use super::pendulum::{Pendulum, PendulumParams};
    use super::*;
    use rand::SeedableRng;

    // Reference: determinism of ChaCha8 — two runs from the same seed must
    // agree bit for bit, a different seed must differ.
    #[test]
    fn same_seed_same_rollout() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let run = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            random_rollout(&sys, 30, &mut rng).unwrap()
        };
        let a = run(7);
        let b = run(7);
        let c = run(8);
        assert_eq!(a, b);
        assert_ne!(a.states, c.states);
        assert_ne!(a.actions, c.actions);
    }

    // Reference: the rollout's definition — the first row is x_0, each next
    // true state is one `step` from the previous one under the recorded
    // action, observations differ from true states by roughly σ = 0.01, and
    // actions stay in bounds.
    #[test]
    fn rollout_is_consistent_with_step_and_bounds() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // A policy that asks for far more than the bound: must be clipped.
        let mut policy = |y: &DVector<f64>| DVector::from_element(1, 100.0 * y[0] + 50.0);
        let r = rollout(&sys, &mut policy, 20, &mut rng).unwrap();
        assert_eq!(r.states.shape(), (21, 2));
        assert_eq!(r.observed.shape(), (21, 2));
        assert_eq!(r.actions.shape(), (20, 1));
        assert_eq!(r.costs.len(), 21);
        assert!(!r.terminated_early);
        for t in 0..20 {
            assert!(r.actions[(t, 0)].abs() <= 3.0);
            let next = step(&sys, &r.state(t), &r.actions.row(t).transpose()).unwrap();
            assert!((next - r.state(t + 1)).norm() < 1e-12);
            assert!((r.costs[t] - sys.true_cost(&r.state(t))).abs() < 1e-15);
        }
        let noise = &r.observed - &r.states;
        let rms = (noise.norm_squared() / noise.len() as f64).sqrt();
        assert!(rms > 0.005 && rms < 0.02, "noise rms {rms}");
        let tr = r.transitions().unwrap();
        assert_eq!(tr.len(), 20);
        assert_eq!(tr.states.row(5), r.observed.row(5));
        assert_eq!(tr.next_states.row(5), r.observed.row(6));
        assert!((r.cost_to_go() - r.costs[1..].iter().sum::<f64>()).abs() < 1e-15);
    }

    // Reference: x_0 ~ N(0, 0.1² I) — Monte Carlo mean and variance of 4000
    // draws within 5 standard errors.
    #[test]
    fn initial_state_distribution() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 4000;
        let xs: Vec<_> = (0..n)
            .map(|_| sample_initial_state(&sys, &mut rng).unwrap())
            .collect();
        for i in 0..2 {
            let mean = xs.iter().map(|x| x[i]).sum::<f64>() / n as f64;
            let var = xs.iter().map(|x| (x[i] - mean).powi(2)).sum::<f64>() / n as f64;
            assert!(mean.abs() < 5.0 * 0.1 / (n as f64).sqrt(), "mean {mean}");
            // Var of the sample variance ≈ 2σ⁴/n.
            assert!((var - 0.01).abs() < 5.0 * 0.01 * (2.0 / n as f64).sqrt());
        }
    }

    #[test]
    fn bad_policy_output_is_an_error() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut wrong_len = |_: &DVector<f64>| DVector::zeros(2);
        assert!(matches!(
            rollout(&sys, &mut wrong_len, 5, &mut rng),
            Err(SimError::DimensionMismatch { .. })
        ));
        let mut nan = |_: &DVector<f64>| DVector::from_element(1, f64::NAN);
        assert!(matches!(
            rollout(&sys, &mut nan, 5, &mut rng),
            Err(SimError::NonFinite { .. })
        ));
        let mut zero = |_: &DVector<f64>| DVector::zeros(1);
        assert!(rollout(&sys, &mut zero, 0, &mut rng).is_err());
    }

    #[test]
    fn lookup_by_name() {
        for name in SYSTEM_NAMES {
            let sys = by_name(name, Variant::Paper).unwrap();
            assert_eq!(sys.name(), *name);
            assert_eq!(sys.initial_mean().len(), sys.state_dim());
            assert_eq!(sys.action_bounds().len(), sys.action_dim());
        }
        assert_eq!(
            by_name("pendulum", Variant::Pilco)
                .unwrap()
                .default_horizon(),
            40
        );
        assert!(matches!(
            by_name("acrobot", Variant::Paper),
            Err(SimError::UnknownSystem { .. })
        ));
    }

    #[test]
    fn wrap_angle_range() {
        use std::f64::consts::PI;
        for (a, w) in [
            (0.0, 0.0),
            (PI, PI),
            (-PI, PI),
            (3.0 * PI, PI),
            (2.5 * PI, 0.5 * PI),
        ] {
            assert!(
                (wrap_angle(a) - w).abs() < 1e-12,
                "{a} -> {}",
                wrap_angle(a)
            );
        }
    }

    // Reference: determinism again, for every built-in system, and the
    // early stop: random torques topple the unicycle, so its rollout ends
    // before the horizon at the first state that `terminated` flags.
    #[test]
    fn every_system_is_reproducible_and_stops_early_when_it_must() {
        for name in SYSTEM_NAMES {
            let sys = by_name(name, Variant::Paper).unwrap();
            let run = |seed| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                random_rollout(sys.as_ref(), sys.default_horizon(), &mut rng).unwrap()
            };
            let a = run(21);
            assert_eq!(a, run(21), "{name}");
            assert!(a.costs.iter().all(|c| (0.0..=1.0).contains(c)), "{name}");
            let t = a.steps();
            if a.terminated_early {
                assert!(t < sys.default_horizon());
                // The terminal state is recorded, or (PILCO's rule) the step
                // into it is not and no recorded state has fallen.
                assert_eq!(sys.terminated(&a.state(t)), sys.keeps_terminal_step());
                assert!((0..t).all(|i| !sys.terminated(&a.state(i))));
            } else {
                assert_eq!(t, sys.default_horizon(), "{name}");
            }
            if name.starts_with("unicycle") {
                assert!(
                    a.terminated_early,
                    "random torques should topple the unicycle"
                );
                assert!(!sys.solved(&a));
            }
        }
    }
}
