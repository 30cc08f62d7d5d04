//! A pendulum simulated the way common RL benchmarks do: semi-implicit
//! Euler (SYSTEMS.md, last section). Built in as `pendulum-euler`, to check
//! that reconstruction works on a plant whose discretisation is not eq. 8's
//! constant-acceleration rule.
//!
//! State x = [θ̇, θ] (D = 2; the paper pendulum's layout), θ = 0 **upright**,
//! θ = π hanging down; action [u], |u| ≤ 2 N m. Each step of Δt = 0.05 s,
//!
//!     θ̇' = clip(θ̇ + (3g/(2l) sin θ + 3u/(m l²)) Δt, ±8),   θ' = θ + θ̇' Δt,
//!
//! with g = 10, m = l = 1. So Δθ = Δt θ̇_{t+1} = Δt θ̇_t + Δt Δθ̇ exactly: a
//! linear relation of the paper's eq. 7 form (relation
//! `semi_implicit_euler`), but not eq. 8's (Δt/2)(θ̇_t + θ̇_{t+1}).
//! The continuous model behind it, [`System::rhs`], is
//! θ̈ = 3g/(2l) sin θ + 3u/(m l²) (a uniform rod, inertia m l²/3, gravity
//! torque ½ m g l sin θ, no friction); the discrete map is the system.
//!
//! Start hanging down, x_0 ~ N([0, π], 0.1² I); measurement noise variance
//! 0.01² per state (the paper pendulum's); horizon 100 steps (5 s). The
//! cost is on the angle only, c = (1 − cos θ)/2: the squared tip distance
//! from upright over (2l)², 0 upright, 1 hanging down.

use std::f64::consts::PI;

use nalgebra::{DMatrix, DVector};

use super::{Rollout, System, holds_over_last, wrap_angle};
use crate::core::CoreError;
use crate::core::cost::CostSpec;

/// Index of θ̇ in the state.
pub const THETA_DOT: usize = 0;
/// Index of θ in the state.
pub const THETA: usize = 1;

/// The semi-implicit Euler pendulum (module docs), SYSTEMS.md's numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct PendulumEuler {
    /// g (m/s²).
    pub gravity: f64,
    /// m (kg).
    pub mass: f64,
    /// l (m).
    pub length: f64,
    /// Δt (s).
    pub dt: f64,
    /// |u| ≤ u_max (N m).
    pub u_max: f64,
    /// |θ̇| is clipped to this after each velocity update (rad/s).
    pub max_speed: f64,
    /// H (steps).
    pub horizon: usize,
}

impl Default for PendulumEuler {
    fn default() -> Self {
        Self {
            gravity: 10.0,
            mass: 1.0,
            length: 1.0,
            dt: 0.05,
            u_max: 2.0,
            max_speed: 8.0,
            horizon: 100,
        }
    }
}

impl PendulumEuler {
    /// θ̈ = 3g/(2l) sin θ + 3u/(m l²).
    fn acceleration(&self, theta: f64, u: f64) -> f64 {
        3.0 * self.gravity / (2.0 * self.length) * theta.sin()
            + 3.0 * u / (self.mass * self.length * self.length)
    }

    /// Mechanical energy ½ I θ̇² + ½ m g l cos θ (I = m l²/3; θ = 0 upright),
    /// conserved by the continuous model without input.
    pub fn energy(&self, x: &DVector<f64>) -> f64 {
        let inertia = self.mass * self.length * self.length / 3.0;
        0.5 * inertia * x[THETA_DOT].powi(2)
            + 0.5 * self.mass * self.gravity * self.length * x[THETA].cos()
    }
}

impl System for PendulumEuler {
    fn name(&self) -> &str {
        "pendulum-euler"
    }
    fn state_names(&self) -> Vec<&'static str> {
        vec!["theta_dot", "theta"]
    }
    fn action_names(&self) -> Vec<&'static str> {
        vec!["torque"]
    }
    fn angle_states(&self) -> Vec<usize> {
        vec![THETA]
    }
    fn position_velocity_pairs(&self) -> Vec<(usize, usize)> {
        vec![(THETA, THETA_DOT)]
    }
    fn action_bounds(&self) -> DVector<f64> {
        DVector::from_element(1, self.u_max)
    }
    fn dt(&self) -> f64 {
        self.dt
    }
    fn default_horizon(&self) -> usize {
        self.horizon
    }
    fn initial_mean(&self) -> DVector<f64> {
        DVector::from_vec(vec![0.0, PI])
    }
    fn initial_covariance(&self) -> DMatrix<f64> {
        DMatrix::identity(2, 2) * 0.01
    }
    fn measurement_noise_variance(&self) -> DVector<f64> {
        DVector::from_element(2, 1e-4)
    }
    /// The continuous model [θ̈, θ̇] (module docs); rollouts use
    /// [`System::discrete_step`].
    fn rhs(&self, x: &DVector<f64>, u: &DVector<f64>) -> DVector<f64> {
        DVector::from_vec(vec![self.acceleration(x[THETA], u[0]), x[THETA_DOT]])
    }
    /// θ̇' = clip(θ̇ + θ̈ Δt, ±max_speed), θ' = θ + θ̇' Δt.
    fn discrete_step(&self, x: &DVector<f64>, u: &DVector<f64>) -> Option<DVector<f64>> {
        let w = (x[THETA_DOT] + self.acceleration(x[THETA], u[0]) * self.dt)
            .clamp(-self.max_speed, self.max_speed);
        Some(DVector::from_vec(vec![w, x[THETA] + w * self.dt]))
    }
    /// (1 − cos θ)/2: 0 upright, 1 hanging down.
    fn true_cost(&self, x: &DVector<f64>) -> f64 {
        0.5 * (1.0 - x[THETA].cos())
    }
    /// Solved: every true state of the last 1.5 s has |wrap(θ)| < 0.3 rad.
    fn solved(&self, rollout: &Rollout) -> bool {
        holds_over_last(rollout, 1.5, |x| wrap_angle(x[THETA]).abs() < 0.3)
    }
    /// The true cost (1 − cos θ)/2, upright at θ = 0.
    fn learning_cost(&self) -> Result<CostSpec, CoreError> {
        Ok(CostSpec::Pendulum {
            angle: THETA,
            upright: 0.0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{integrate, rollout_from, step};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    // Reference: SYSTEMS.md's update written out by hand for two states
    // (one where the clip acts), and the defining property
    // Δθ = Δt θ̇_{t+1} = Δt θ̇_t + Δt Δθ̇ to rounding.
    #[test]
    fn one_step_is_semi_implicit_euler() {
        let sys = PendulumEuler::default();
        let x = DVector::from_vec(vec![1.0, 0.4]);
        let u = DVector::from_element(1, -1.5);
        let next = step(&sys, &x, &u).unwrap();
        let w = 1.0 + (15.0 * 0.4f64.sin() - 4.5) * 0.05;
        assert!((next[THETA_DOT] - w).abs() < 1e-15);
        assert!((next[THETA] - (0.4 + 0.05 * w)).abs() < 1e-15);
        // The clip: θ̇ = 7.9 near horizontal with full torque exceeds 8.
        let fast = step(
            &sys,
            &DVector::from_vec(vec![7.9, 1.5]),
            &DVector::from_element(1, 2.0),
        )
        .unwrap();
        assert_eq!(fast[THETA_DOT], 8.0);
        assert!((fast[THETA] - (1.5 + 0.4)).abs() < 1e-15);
        // Torques beyond the bound are clipped to ±2 first.
        let a = step(&sys, &x, &DVector::from_element(1, 50.0)).unwrap();
        let b = step(&sys, &x, &DVector::from_element(1, 2.0)).unwrap();
        assert_eq!(a, b);
        for (xs, us) in [([0.3, 2.0], 1.0), ([-6.0, -1.0], -2.0), ([7.9, 1.5], 2.0)] {
            let x = DVector::from_column_slice(&xs);
            let n = step(&sys, &x, &DVector::from_element(1, us)).unwrap();
            let dv = n[THETA_DOT] - x[THETA_DOT];
            let dp = n[THETA] - x[THETA];
            assert!((dp - (0.05 * x[THETA_DOT] + 0.05 * dv)).abs() < 1e-14);
        }
    }

    // Reference: the continuous model (Dormand–Prince on `rhs`), an
    // independent route: semi-implicit Euler is first order, so from the
    // same state its error after 0.05 s shrinks ~10× when the step is cut
    // 10× (the map is iterated 10 times with Δt = 0.005).
    #[test]
    fn the_map_converges_to_the_continuous_model() {
        let coarse = PendulumEuler::default();
        let fine = PendulumEuler {
            dt: 0.005,
            ..PendulumEuler::default()
        };
        let x0 = DVector::from_vec(vec![0.5, 2.0]);
        let u = DVector::from_element(1, 0.7);
        let exact = integrate(&coarse, &x0, &u, 0.05).unwrap();
        let e1 = (coarse.discrete_step(&x0, &u).unwrap() - &exact).norm();
        let mut x = x0.clone();
        for _ in 0..10 {
            x = fine.discrete_step(&x, &u).unwrap();
        }
        let e2 = (x - &exact).norm();
        assert!(e1 > 1e-4, "{e1}");
        let ratio = e1 / e2;
        assert!((7.0..14.0).contains(&ratio), "error ratio {ratio}");
    }

    // Reference: semi-implicit Euler is symplectic, so without input its
    // energy error stays bounded and does not drift: over 4000 steps
    // (200 s, ~ 80 periods) of a large swing the energy stays within 3 % of
    // m g l of its start, and its average over the first and the last 1000
    // steps agree within 0.2 % of m g l.
    #[test]
    fn energy_does_not_drift_without_input() {
        let sys = PendulumEuler::default();
        let mgl = sys.mass * sys.gravity * sys.length;
        let mut x = DVector::from_vec(vec![0.0, 2.0]);
        let u = DVector::zeros(1);
        let e0 = sys.energy(&x);
        let (mut first, mut last) = (0.0, 0.0);
        for t in 0..4000 {
            x = sys.discrete_step(&x, &u).unwrap();
            let e = sys.energy(&x);
            assert!((e - e0).abs() < 0.03 * mgl, "step {t}: energy {e} vs {e0}");
            if t < 1000 {
                first += e / 1000.0;
            } else if t >= 3000 {
                last += e / 1000.0;
            }
        }
        assert!((first - last).abs() < 0.002 * mgl, "{first} vs {last}");
    }

    // Reference: the task is feasible within the horizon and needs pumping:
    // full torque alone cannot lift the rod (2 N m < ½ m g l = 5 N m), an
    // energy-pumping controller with a PD catch near upright (written here,
    // independent of the learner) is `solved` within 5 s.
    #[test]
    fn pumping_and_catching_solves_it() {
        let sys = PendulumEuler::default();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut push = |_: &DVector<f64>| DVector::from_element(1, 2.0);
        let r = rollout_from(&sys, sys.initial_mean(), &mut push, 100, &mut rng).unwrap();
        assert!(r.costs.iter().all(|&c| c > 0.2), "full torque lifted it");
        let top = sys.energy(&DVector::from_vec(vec![0.0, 0.0]));
        let mut ctrl = |y: &DVector<f64>| {
            let (w, th) = (y[THETA_DOT], wrap_angle(y[THETA]));
            let u = if th.abs() < 0.5 {
                -(12.0 * th + 2.5 * w)
            } else {
                let e = sys.energy(&DVector::from_vec(vec![w, th]));
                let s = if w == 0.0 { 1.0 } else { w.signum() };
                2.0 * s * (top - e).signum()
            };
            DVector::from_element(1, u)
        };
        let r = rollout_from(&sys, sys.initial_mean(), &mut ctrl, 100, &mut rng).unwrap();
        assert!(sys.solved(&r), "final θ {}", r.states[(100, THETA)]);
        assert!(r.cost_to_go() < 60.0);
    }
}
