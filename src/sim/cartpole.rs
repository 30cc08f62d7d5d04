//! The cart-pole swing-up (PILCO's standard benchmark; SYSTEMS.md).
//!
//! A cart of mass M on a rail with viscous friction b, pushed by a force u,
//! carries a uniform pole of mass m and length l on a free pivot. State
//! x = [x, ẋ, θ̇, θ] (D = 4), θ = 0 hanging down, target θ = π with the cart
//! at 0; action [u] (U = 1).
//!
//!     ẍ = (2 m l θ̇² sin θ + 3 m g sin θ cos θ + 4u − 4bẋ) / (4(M + m) − 3 m cos² θ)
//!     θ̈ = (−3 m l θ̇² sin θ cos θ − 6(M + m) g sin θ − 6(u − bẋ) cos θ)
//!          / (4 l (M + m) − 3 m l cos² θ)
//!
//! These follow from the Lagrangian with the pole's centre of mass at
//! (x + (l/2) sin θ, −(l/2) cos θ) and inertia m l²/12 about it; the tests
//! check that Lagrangian's energy and horizontal momentum, not the formulas.
//!
//! Cost: saturating on the pole tip's distance d from its upright position
//! over the origin, c = 1 − exp(−d²/(2 · 0.25²)), with the tip at
//! (x + l sin θ, −l cos θ) and the target at (0, l).

use std::f64::consts::PI;

use nalgebra::{DMatrix, DVector};

use super::{Rollout, Scenario, SimError, System, holds_over_last, wrap_angle};
use crate::core::CoreError;
use crate::core::cost::CostSpec;
use crate::core::gp::sparse::SparseOptions;

/// Physical and task parameters of the cart-pole (PILCO's `cartPole`).
#[derive(Debug, Clone, PartialEq)]
pub struct CartPoleParams {
    /// Cart mass M (kg).
    pub cart_mass: f64,
    /// Pole mass m (kg).
    pub pole_mass: f64,
    /// Pole length l (m).
    pub length: f64,
    /// Cart friction b (N s/m).
    pub friction: f64,
    /// Gravity g (m/s²).
    pub gravity: f64,
    /// Force bound u_max (N).
    pub u_max: f64,
    /// Δt (s).
    pub dt: f64,
    /// Default horizon H (steps).
    pub horizon: usize,
    /// Standard deviation of each component of x_0 (mean 0).
    pub initial_std: f64,
    /// Measurement noise variance on each state.
    pub noise_variance: f64,
    /// Width a of the saturating cost (m).
    pub cost_width: f64,
}

impl Default for CartPoleParams {
    /// M = m = 0.5, l = 0.5, b = 0.1, g = 9.82, |u| ≤ 10, Δt = 0.1, H = 40,
    /// x_0 ~ N(0, 0.1² I), noise 0.01², cost width 0.25 (SYSTEMS.md).
    fn default() -> Self {
        Self {
            cart_mass: 0.5,
            pole_mass: 0.5,
            length: 0.5,
            friction: 0.1,
            gravity: 9.82,
            u_max: 10.0,
            dt: 0.1,
            horizon: 40,
            initial_std: 0.1,
            noise_variance: 0.01 * 0.01,
            cost_width: 0.25,
        }
    }
}

/// Index of the cart position x.
pub const X: usize = 0;
/// Index of the cart velocity ẋ.
pub const X_DOT: usize = 1;
/// Index of the pole angular velocity θ̇.
pub const THETA_DOT: usize = 2;
/// Index of the pole angle θ.
pub const THETA: usize = 3;

/// The cart-pole (see the module docs).
#[derive(Debug, Clone)]
pub struct CartPole {
    p: CartPoleParams,
}

impl CartPole {
    /// Checks that the parameters are physical.
    pub fn new(p: CartPoleParams) -> Result<Self, SimError> {
        for (what, v) in [
            ("cart_mass", p.cart_mass),
            ("pole_mass", p.pole_mass),
            ("length", p.length),
            ("dt", p.dt),
            ("initial_std", p.initial_std),
            ("cost_width", p.cost_width),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Invalid(format!(
                    "cart-pole {what} must be positive, got {v}"
                )));
            }
        }
        for (what, v) in [
            ("friction", p.friction),
            ("gravity", p.gravity),
            ("u_max", p.u_max),
            ("noise_variance", p.noise_variance),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::Invalid(format!(
                    "cart-pole {what} must be non-negative, got {v}"
                )));
            }
        }
        if p.horizon == 0 {
            return Err(SimError::Invalid(
                "cart-pole horizon must be at least 1".into(),
            ));
        }
        Ok(Self { p })
    }

    pub fn params(&self) -> &CartPoleParams {
        &self.p
    }

    /// Squared distance d² of the pole tip (x + l sin θ, −l cos θ) from the
    /// upright target (0, l).
    pub fn tip_distance_squared(&self, x: &DVector<f64>) -> f64 {
        let l = self.p.length;
        let (pos, th) = (x[X], x[THETA]);
        (pos + l * th.sin()).powi(2) + (l + l * th.cos()).powi(2)
    }

    /// Mechanical energy from the Lagrangian (zero at rest hanging down):
    /// ½(M + m)ẋ² + ½ m l cos θ ẋ θ̇ + ½ (m l²/3) θ̇² + ½ m g l (1 − cos θ).
    pub fn energy(&self, x: &DVector<f64>) -> f64 {
        let p = &self.p;
        let (v, w, th) = (x[X_DOT], x[THETA_DOT], x[THETA]);
        let (m, l) = (p.pole_mass, p.length);
        0.5 * (p.cart_mass + m) * v * v
            + 0.5 * m * l * th.cos() * v * w
            + 0.5 * (m * l * l / 3.0) * w * w
            + 0.5 * m * p.gravity * l * (1.0 - th.cos())
    }

    /// Horizontal momentum ∂L/∂ẋ = (M + m)ẋ + ½ m l cos θ θ̇, conserved when
    /// b = 0 and u = 0 (x is cyclic).
    pub fn horizontal_momentum(&self, x: &DVector<f64>) -> f64 {
        let p = &self.p;
        (p.cart_mass + p.pole_mass) * x[X_DOT]
            + 0.5 * p.pole_mass * p.length * x[THETA].cos() * x[THETA_DOT]
    }
}

impl System for CartPole {
    fn name(&self) -> &str {
        "cartpole"
    }
    fn state_names(&self) -> Vec<&'static str> {
        vec!["x", "x_dot", "theta_dot", "theta"]
    }
    fn action_names(&self) -> Vec<&'static str> {
        vec!["force"]
    }
    fn angle_states(&self) -> Vec<usize> {
        vec![THETA]
    }
    fn position_velocity_pairs(&self) -> Vec<(usize, usize)> {
        vec![(X, X_DOT), (THETA, THETA_DOT)]
    }
    fn action_bounds(&self) -> DVector<f64> {
        DVector::from_element(1, self.p.u_max)
    }
    fn dt(&self) -> f64 {
        self.p.dt
    }
    fn default_horizon(&self) -> usize {
        self.p.horizon
    }
    fn initial_mean(&self) -> DVector<f64> {
        DVector::zeros(4)
    }
    fn initial_covariance(&self) -> DMatrix<f64> {
        DMatrix::identity(4, 4) * self.p.initial_std.powi(2)
    }
    fn measurement_noise_variance(&self) -> DVector<f64> {
        DVector::from_element(4, self.p.noise_variance)
    }
    /// [ẋ, ẍ, θ̈, θ̇] with ẍ, θ̈ as in the module docs.
    fn rhs(&self, x: &DVector<f64>, u: &DVector<f64>) -> DVector<f64> {
        let p = &self.p;
        let (m, mc, l, g, b) = (p.pole_mass, p.cart_mass, p.length, p.gravity, p.friction);
        let (v, w, th) = (x[X_DOT], x[THETA_DOT], x[THETA]);
        let (s, c) = th.sin_cos();
        let f = u[0];
        let den = 4.0 * (mc + m) - 3.0 * m * c * c;
        let xdd = (2.0 * m * l * w * w * s + 3.0 * m * g * s * c + 4.0 * f - 4.0 * b * v) / den;
        let thdd = (-3.0 * m * l * w * w * s * c - 6.0 * (mc + m) * g * s - 6.0 * (f - b * v) * c)
            / (l * den);
        DVector::from_vec(vec![v, xdd, thdd, w])
    }
    /// The saturating cost on the pole tip's distance from its upright
    /// target (width 0.25; PILCO's `loss_cp.m`, pole length 0.5 m from
    /// the cart's position).
    fn learning_cost(&self) -> Result<CostSpec, CoreError> {
        let mut target = DVector::zeros(4);
        target[THETA] = PI;
        CostSpec::pole_tip(target, 0.25, THETA, Some(X), 0.5)
    }
    /// An RBF network of 10 centres (the studies' cart-pole setting).
    fn policy_class(&self) -> super::PolicyClass {
        super::PolicyClass::Rbf { centres: 10 }
    }
    /// PILCO's `scenarios/cartPole/settings_cp.m`: one random rollout
    /// (`J = 1`), 15 iterations (`N`), policy optimisation with 150 line
    /// searches (`opt.length`; within 400 evaluations here, as
    /// [`crate::core::optimize::Budget::default`]), GP training with 300 line
    /// searches (`trainOpt(1)`; 300 evaluations), FITC with 300 inducing
    /// inputs above 300 transitions (`dynmodel.induce = zeros(300,0,1)`).
    /// One departure, measured: three fresh policy starts per iteration
    /// beside PILCO's warm start (`--fresh-starts 3`; `--fresh-starts 0` is
    /// `settings_cp.m` exactly). On seeds 1–5 they took standard from 4/5
    /// to 5/5 solved within 15 iterations and integral from 3/5 to 4/5,
    /// at 1.9–3.4× the optimisation time (docs/results.md, cart-pole).
    /// With the studies' generic 50-line-search budget no standard run
    /// solved the task in 15 iterations.
    fn scenario(&self) -> Scenario {
        Scenario {
            initial_rollouts: Some(1),
            iterations: Some(15),
            policy_line_searches: Some(150),
            policy_evaluations: Some(400),
            train_line_searches: Some(300),
            train_evaluations: Some(300),
            sparse: Some(SparseOptions {
                threshold: 300,
                inducing: 300,
                ..SparseOptions::default()
            }),
            fresh_starts: Some(3),
        }
    }
    /// 1 − exp(−d²/(2a²)), a = 0.25 m (module docs).
    fn true_cost(&self, x: &DVector<f64>) -> f64 {
        let a = self.p.cost_width;
        1.0 - (-self.tip_distance_squared(x) / (2.0 * a * a)).exp()
    }
    /// Solved: every true state of the last 2 s has the pole within 0.3 rad
    /// of upright (|wrap(θ − π)| < 0.3) and the cart within 0.2 m of the
    /// origin (|x| < 0.2), and the rollout lasts ≥ 2 s. (Then the tip is
    /// within ≈ 0.35 m of the target; the cost's width is 0.25 m.)
    fn solved(&self, rollout: &Rollout) -> bool {
        holds_over_last(rollout, 2.0, |x| {
            wrap_angle(x[THETA] - PI).abs() < 0.3 && x[X].abs() < 0.2
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::integrate;

    // Reference: PILCO's scenarios/cartPole/settings_cp.m (J = 1, N = 15,
    // opt.length = 150, trainOpt = [300 500], induce = zeros(300,0,1)),
    // and the one measured departure: 3 fresh starts besides the warm start.
    #[test]
    fn the_scenario_is_pilcos_settings_cp() {
        let sc = CartPole::new(CartPoleParams::default()).unwrap().scenario();
        let budgets = (sc.policy_line_searches, sc.train_line_searches);
        assert_eq!(budgets, (Some(150), Some(300)));
        let loop_settings = (sc.initial_rollouts, sc.iterations, sc.fresh_starts);
        assert_eq!(loop_settings, (Some(1), Some(15), Some(3)));
        let fitc = sc.sparse.map(|s| (s.threshold, s.inducing));
        assert_eq!(fitc, Some((300, 300)));
    }

    fn free() -> CartPole {
        CartPole::new(CartPoleParams {
            friction: 0.0,
            ..CartPoleParams::default()
        })
        .unwrap()
    }

    // Reference: the Lagrangian's energy (derived independently of the
    // closed-form accelerations) is conserved with b = 0, u = 0: a large
    // swing with a moving cart, 10 s, relative drift < 1e-8.
    #[test]
    fn energy_is_conserved_without_friction() {
        let sys = free();
        let mut x = DVector::from_vec(vec![0.0, 0.3, 2.0, 2.0]);
        let e0 = sys.energy(&x);
        let u = DVector::zeros(1);
        for _ in 0..100 {
            x = integrate(&sys, &x, &u, 0.1).unwrap();
        }
        let drift = (sys.energy(&x) - e0).abs() / e0;
        assert!(drift < 1e-8, "relative energy drift {drift:e}");
    }

    // Reference: Noether — x is a cyclic coordinate, so with no friction and
    // no force ∂L/∂ẋ is conserved (absolute drift < 1e-9 over 10 s).
    #[test]
    fn horizontal_momentum_is_conserved_without_friction() {
        let sys = free();
        let mut x = DVector::from_vec(vec![0.1, -0.4, 3.0, 1.0]);
        let p0 = sys.horizontal_momentum(&x);
        let u = DVector::zeros(1);
        for _ in 0..100 {
            x = integrate(&sys, &x, &u, 0.1).unwrap();
            assert!((sys.horizontal_momentum(&x) - p0).abs() < 1e-9);
        }
    }

    // Reference: Newton's second law for the whole system — the horizontal
    // momentum changes at the rate of the external force, dp/dt = u − bẋ.
    // Checked by a central difference of p along a short integration.
    #[test]
    fn momentum_changes_at_the_external_force() {
        let sys = CartPole::new(CartPoleParams::default()).unwrap();
        let x = DVector::from_vec(vec![0.2, 0.7, -1.5, 0.8]);
        let u = DVector::from_element(1, 3.0);
        let h = 1e-4;
        // Central difference of p over [0, 2h], compared at the midpoint h.
        let mid = integrate(&sys, &x, &u, h).unwrap();
        let fwd = integrate(&sys, &x, &u, 2.0 * h).unwrap();
        let dp = (sys.horizontal_momentum(&fwd) - sys.horizontal_momentum(&x)) / (2.0 * h);
        let expected = u[0] - sys.params().friction * mid[X_DOT];
        assert!((dp - expected).abs() < 1e-6, "dp/dt {dp} vs {expected}");
    }

    // Reference: geometry — the tip hanging down at the origin is 2l from
    // the target (cost 1 − exp(−(2·0.5)²/(2·0.0625)) = 1 − e⁻⁸); upright over
    // the origin is cost 0; upright over x = 0.25 m is 1 − e^(−1/2).
    #[test]
    fn cost_limits() {
        let sys = CartPole::new(CartPoleParams::default()).unwrap();
        let c = |x: f64, th: f64| sys.true_cost(&DVector::from_vec(vec![x, 0.0, 0.0, th]));
        assert!((c(0.0, 0.0) - (1.0 - (-8.0f64).exp())).abs() < 1e-14);
        assert!(c(0.0, PI).abs() < 1e-15);
        assert!((c(0.25, PI) - (1.0 - (-0.5f64).exp())).abs() < 1e-14);
        assert!((c(0.25, -PI) - c(0.25, PI)).abs() < 1e-14);
    }

    // Reference: mirror symmetry x → −x, θ → −θ (with rates and the force):
    // the derivative of the mirrored state is the mirrored derivative.
    #[test]
    fn mirror_symmetry() {
        let sys = CartPole::new(CartPoleParams::default()).unwrap();
        let x = DVector::from_vec(vec![0.3, -0.2, 1.1, 0.7]);
        let u = DVector::from_element(1, 2.5);
        let f = sys.rhs(&x, &u);
        let fm = sys.rhs(&(-&x), &(-&u));
        assert!((fm + f).norm() < 1e-13);
    }

    // Reference: the `solved` definition on constructed trajectories.
    #[test]
    fn solved_on_constructed_trajectories() {
        let sys = CartPole::new(CartPoleParams::default()).unwrap();
        let make = |rows: &[(f64, f64)]| {
            let t = rows.len() - 1;
            Rollout {
                states: DMatrix::from_fn(t + 1, 4, |i, j| match j {
                    X => rows[i].0,
                    THETA => rows[i].1,
                    _ => 0.0,
                }),
                observed: DMatrix::zeros(t + 1, 4),
                actions: DMatrix::zeros(t, 1),
                costs: vec![0.0; t + 1],
                terminated_early: false,
                dt: 0.1,
            }
        };
        let mut rows: Vec<(f64, f64)> = (0..=40)
            .map(|i| if i < 20 { (0.0, 0.0) } else { (0.1, -PI + 0.1) })
            .collect();
        assert!(sys.solved(&make(&rows)));
        rows[35].0 = 0.25; // cart too far out
        assert!(!sys.solved(&make(&rows)));
        rows[35] = (0.0, PI + 0.31); // pole too far off
        assert!(!sys.solved(&make(&rows)));
    }
}
