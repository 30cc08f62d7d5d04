//! The pendulum swing-up (the paper, section VI-A; SYSTEMS.md; MATH.md §8).
//!
//! A uniform rod of mass m and length l on a pivot with viscous friction b,
//! driven by a torque u. State x = [θ̇, θ] (D = 2), θ = 0 hanging down,
//! θ = π upright; action [u] (U = 1).
//!
//!     θ̈ = (u − b θ̇ − ½ m g l sin θ) / (m l²/3)
//!
//! (m l²/3 = ¼ m l² + m l²/12: the rod's inertia about the pivot.)
//! Cost (MATH.md §5): the squared distance of the tip from upright, scaled to
//! [0, 1], c = (1 + cos θ)/2.

use std::f64::consts::PI;

use nalgebra::{DMatrix, DVector};

use super::{Rollout, SimError, System, holds_over_last, wrap_angle};
use crate::core::CoreError;
use crate::core::cost::CostSpec;

/// Physical and task parameters of the pendulum.
#[derive(Debug, Clone, PartialEq)]
pub struct PendulumParams {
    /// The name the system reports.
    pub name: &'static str,
    /// Rod mass m (kg).
    pub mass: f64,
    /// Rod length l (m).
    pub length: f64,
    /// Gravity g (m/s²).
    pub gravity: f64,
    /// Viscous friction b (N m s).
    pub friction: f64,
    /// Torque bound u_max (N m).
    pub u_max: f64,
    /// Zero-order-hold interval Δt (s).
    pub dt: f64,
    /// Default horizon H (steps).
    pub horizon: usize,
    /// Standard deviation of each component of x_0 (mean 0: hanging at rest).
    pub initial_std: f64,
    /// Measurement noise variance on each state.
    pub noise_variance: f64,
}

impl PendulumParams {
    /// The paper's numbers: m = l = 1, g = 9.81, b = 0.1, |u| ≤ 3, Δt = 0.1,
    /// H = 100, x_0 ~ N(0, 0.1² I), noise variance 0.01².
    pub fn paper() -> Self {
        Self {
            name: "pendulum",
            mass: 1.0,
            length: 1.0,
            gravity: 9.81,
            friction: 0.1,
            u_max: 3.0,
            dt: 0.1,
            horizon: 100,
            initial_std: 0.1,
            noise_variance: 0.01 * 0.01,
        }
    }

    /// The PILCO package's numbers (`scenarios/pendulum`): b = 0.01,
    /// g = 9.82, |u| ≤ 2.5, H = 40 (T = 4 s); the rest as in the paper.
    pub fn pilco() -> Self {
        Self {
            name: "pendulum-pilco",
            gravity: 9.82,
            friction: 0.01,
            u_max: 2.5,
            horizon: 40,
            ..Self::paper()
        }
    }
}

impl Default for PendulumParams {
    fn default() -> Self {
        Self::paper()
    }
}

/// The pendulum (see the module docs).
#[derive(Debug, Clone)]
pub struct Pendulum {
    p: PendulumParams,
}

/// Index of θ̇ in the state.
pub const THETA_DOT: usize = 0;
/// Index of θ in the state.
pub const THETA: usize = 1;

impl Pendulum {
    /// Checks that the parameters are physical (positive mass, length, Δt,
    /// horizon; non-negative friction, gravity, bound, noise).
    pub fn new(p: PendulumParams) -> Result<Self, SimError> {
        let positive = [
            ("mass", p.mass),
            ("length", p.length),
            ("dt", p.dt),
            ("initial_std", p.initial_std),
        ];
        let non_negative = [
            ("gravity", p.gravity),
            ("friction", p.friction),
            ("u_max", p.u_max),
            ("noise_variance", p.noise_variance),
        ];
        for (what, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Invalid(format!(
                    "pendulum {what} must be positive, got {v}"
                )));
            }
        }
        for (what, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::Invalid(format!(
                    "pendulum {what} must be non-negative, got {v}"
                )));
            }
        }
        if p.horizon == 0 {
            return Err(SimError::Invalid(
                "pendulum horizon must be at least 1".into(),
            ));
        }
        Ok(Self { p })
    }

    pub fn params(&self) -> &PendulumParams {
        &self.p
    }

    /// Moment of inertia about the pivot, m l²/3.
    pub fn inertia(&self) -> f64 {
        self.p.mass * self.p.length * self.p.length / 3.0
    }

    /// Mechanical energy ½ I θ̇² + ½ m g l (1 − cos θ) (zero hanging at rest).
    /// Conserved when b = 0 and u = 0.
    pub fn energy(&self, x: &DVector<f64>) -> f64 {
        let (w, th) = (x[THETA_DOT], x[THETA]);
        0.5 * self.inertia() * w * w
            + 0.5 * self.p.mass * self.p.gravity * self.p.length * (1.0 - th.cos())
    }
}

impl System for Pendulum {
    fn name(&self) -> &str {
        self.p.name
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
        DVector::from_element(1, self.p.u_max)
    }
    fn dt(&self) -> f64 {
        self.p.dt
    }
    fn default_horizon(&self) -> usize {
        self.p.horizon
    }
    fn initial_mean(&self) -> DVector<f64> {
        DVector::zeros(2)
    }
    fn initial_covariance(&self) -> DMatrix<f64> {
        DMatrix::identity(2, 2) * self.p.initial_std.powi(2)
    }
    fn measurement_noise_variance(&self) -> DVector<f64> {
        DVector::from_element(2, self.p.noise_variance)
    }
    /// [θ̈, θ̇] with θ̈ = (u − b θ̇ − ½ m g l sin θ) / (m l²/3).
    fn rhs(&self, x: &DVector<f64>, u: &DVector<f64>) -> DVector<f64> {
        let p = &self.p;
        let (w, th) = (x[THETA_DOT], x[THETA]);
        let acc = (u[0] - p.friction * w - 0.5 * p.mass * p.gravity * p.length * th.sin())
            / self.inertia();
        DVector::from_vec(vec![acc, w])
    }
    /// (1 + cos θ)/2: 1 hanging down, 0 upright (MATH.md §5).
    fn true_cost(&self, x: &DVector<f64>) -> f64 {
        0.5 * (1.0 + x[THETA].cos())
    }
    /// Solved: every true state of the last 2 s (including the final one)
    /// has |wrap(θ − π)| < 0.3 rad (≈ 17°), and the rollout lasts ≥ 2 s.
    fn solved(&self, rollout: &Rollout) -> bool {
        holds_over_last(rollout, 2.0, |x| wrap_angle(x[THETA] - PI).abs() < 0.3)
    }
    /// The true cost (1 + cos θ)/2 (paper VI-A, MATH.md §5).
    fn learning_cost(&self) -> Result<CostSpec, CoreError> {
        Ok(CostSpec::pendulum(THETA))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{integrate, rollout_from};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn frictionless() -> Pendulum {
        Pendulum::new(PendulumParams {
            friction: 0.0,
            ..PendulumParams::paper()
        })
        .unwrap()
    }

    // Reference: conservation of mechanical energy (an independent quantity,
    // not the equation of motion) with b = 0, u = 0: a large swing from
    // θ = 2.5 rad, 100 steps of 0.1 s, relative drift < 1e-8.
    #[test]
    fn energy_is_conserved_without_friction() {
        let sys = frictionless();
        let mut x = DVector::from_vec(vec![0.5, 2.5]);
        let e0 = sys.energy(&x);
        let u = DVector::zeros(1);
        for _ in 0..100 {
            x = integrate(&sys, &x, &u, 0.1).unwrap();
        }
        let drift = (sys.energy(&x) - e0).abs() / e0;
        assert!(drift < 1e-8, "relative energy drift {drift:e}");
    }

    // Reference: with friction b > 0 and no input, energy decays at the rate
    // dE/dt = −b θ̇² ≤ 0: energy never increases step to step.
    #[test]
    fn friction_dissipates() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let mut x = DVector::from_vec(vec![0.0, 2.0]);
        let u = DVector::zeros(1);
        let mut e = sys.energy(&x);
        for _ in 0..50 {
            x = integrate(&sys, &x, &u, 0.1).unwrap();
            let e1 = sys.energy(&x);
            assert!(e1 <= e + 1e-12);
            e = e1;
        }
        assert!(e < sys.energy(&DVector::from_vec(vec![0.0, 2.0])) * 0.99);
    }

    // Reference: small-angle period of a physical pendulum,
    // T = 2π sqrt(I / (m g l/2)) with I = m l²/3, ≈ 1.6379 s for the paper's
    // rod; measured from upward zero crossings of θ sampled every 0.01 s
    // (linear interpolation), amplitude 0.01 rad (finite-amplitude correction
    // ~θ₀²/16 ≈ 6e-6), relative tolerance 1e-4.
    #[test]
    fn small_angle_period() {
        let sys = Pendulum::new(PendulumParams {
            friction: 0.0,
            dt: 0.01,
            ..PendulumParams::paper()
        })
        .unwrap();
        let p = sys.params();
        let expected = 2.0 * PI * (sys.inertia() / (p.mass * p.gravity * p.length / 2.0)).sqrt();
        assert!((expected - 1.6379).abs() < 1e-3);
        let mut x = DVector::from_vec(vec![0.0, 0.01]);
        let u = DVector::zeros(1);
        let mut crossings = Vec::new();
        let mut t = 0.0;
        for _ in 0..1000 {
            let next = integrate(&sys, &x, &u, 0.01).unwrap();
            if x[THETA] < 0.0 && next[THETA] >= 0.0 {
                let frac = -x[THETA] / (next[THETA] - x[THETA]);
                crossings.push(t + frac * 0.01);
            }
            x = next;
            t += 0.01;
        }
        assert!(crossings.len() >= 5);
        let n = crossings.len() - 1;
        let period = (crossings[n] - crossings[0]) / n as f64;
        assert!(
            ((period - expected) / expected).abs() < 1e-4,
            "period {period} vs {expected}"
        );
    }

    // Reference: the cost's geometric definition — squared tip distance from
    // upright divided by (2l)²: down → 1, upright → 0, horizontal → ½.
    #[test]
    fn cost_limits() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let c = |th: f64| sys.true_cost(&DVector::from_vec(vec![0.0, th]));
        assert!((c(0.0) - 1.0).abs() < 1e-15);
        assert!(c(PI).abs() < 1e-15);
        assert!((c(PI / 2.0) - 0.5).abs() < 1e-15);
        let tip_dist2 = |th: f64| th.sin().powi(2) + (1.0 + th.cos()).powi(2);
        for th in [0.3, 1.0, 2.0, -2.7] {
            assert!((c(th) - tip_dist2(th) / 4.0).abs() < 1e-14);
        }
    }

    // Reference: the `solved` definition on constructed trajectories —
    // balanced near θ = π (and 3π: wrapping) for the last 2 s is solved;
    // one state 0.35 rad off in the window is not; a rollout shorter than
    // 2 s is not.
    #[test]
    fn solved_on_constructed_trajectories() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let make = |thetas: &[f64]| {
            let t = thetas.len() - 1;
            Rollout {
                states: DMatrix::from_fn(t + 1, 2, |i, j| if j == THETA { thetas[i] } else { 0.0 }),
                observed: DMatrix::zeros(t + 1, 2),
                actions: DMatrix::zeros(t, 1),
                costs: vec![0.0; t + 1],
                terminated_early: false,
                dt: 0.1,
            }
        };
        let mut th: Vec<f64> = (0..=40)
            .map(|i| if i < 15 { 0.0 } else { PI + 0.2 })
            .collect();
        assert!(sys.solved(&make(&th)));
        let wrapped: Vec<f64> = th.iter().map(|t| t + 2.0 * PI).collect();
        assert!(sys.solved(&make(&wrapped)));
        th[30] = PI - 0.35;
        assert!(!sys.solved(&make(&th)));
        th[30] = PI;
        th[19] = 0.0; // just before the 2 s window (t = 1.9 s, window starts at 2.0 s)
        assert!(sys.solved(&make(&th)));
        th[20] = 0.0; // first state of the window
        assert!(!sys.solved(&make(&th)));
        assert!(!sys.solved(&make(&[PI; 15])));
    }

    // Reference: work–energy with the bound |u| ≤ 3 < ½ m g l ≈ 4.9 N m: from
    // rest hanging down, a constant full torque lifts the rod at most to the
    // θ_max solving u θ = ½ m g l (1 − cos θ) (≈ 1.47 rad, below horizontal;
    // friction only lowers it), so the swing-up needs pumping; pumping
    // u = 3 sign(θ̇) in phase with the swing does reach upright within 10 s.
    #[test]
    fn full_torque_cannot_lift_but_pumping_swings_up() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut constant = |_: &DVector<f64>| DVector::from_element(1, 3.0);
        let r = rollout_from(&sys, DVector::zeros(2), &mut constant, 100, &mut rng).unwrap();
        let max_th = (0..=100)
            .map(|t| r.states[(t, THETA)])
            .fold(f64::MIN, f64::max);
        let half_mgl = 0.5 * 9.81;
        let (mut lo, mut hi) = (0.5, PI);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if 3.0 * mid > half_mgl * (1.0 - mid.cos()) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        assert!(lo < PI / 2.0);
        assert!(
            max_th <= lo + 1e-9 && max_th > 0.9 * lo,
            "max θ {max_th} vs {lo}"
        );
        let mut pump = |y: &DVector<f64>| DVector::from_element(1, 3.0 * y[THETA_DOT].signum());
        let x0 = DVector::from_vec(vec![0.1, 0.0]);
        let r = rollout_from(&sys, x0, &mut pump, 100, &mut rng).unwrap();
        let best = r.costs.iter().cloned().fold(f64::MAX, f64::min);
        assert!(best < 0.05, "closest to upright: cost {best}");
    }
}
