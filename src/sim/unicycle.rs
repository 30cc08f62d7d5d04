//! The robotic unicycle (the paper, section VI-B; SYSTEMS.md): a wheel, a
//! frame (fork) and a turntable (flywheel) on top, balanced by a turntable
//! torque u_t and a wheel torque u_w.
//!
//! # Geometry and coordinates
//!
//! World axes e1, e2 horizontal, e3 up. Rotations, each right-handed:
//!
//! - yaw φ about e3 gives the heading frame a: a1 forward (rolling
//!   direction), a2 left, a3 = e3;
//! - roll θ about a1 gives the wheel-plane frame b: b1 = a1, b2 the axle,
//!   b3 in the wheel plane pointing from the contact point to the axle;
//! - pitch ψ about b2 gives the frame (fork) axes c: c2 = b2, c3 along the
//!   frame from the axle to the turntable (ψ > 0 tilts the top forward);
//! - the wheel turns by ψ_w about b2 relative to the b frame (so the contact
//!   point moves at r_w ψ̇_w along a1: ẋ = r_w cos φ ψ̇_w, ẏ = r_w sin φ ψ̇_w);
//! - the turntable turns by ψ_t about c3 relative to the frame.
//!
//! Bodies: wheel (centre W = P + r_w b3, inertia Cw about b2, Aw across),
//! frame (centre of mass W + h_f c3, principal inertias Af about c1, Cf about
//! c2, Bf about c3, as in Forster's model) and turntable (centre W + h_t c3,
//! Ct about c3, At across). The wheel rolls without slipping on the plane
//! (the material contact point is at rest); there is no friction. The motors
//! act between the bodies: u_w on the wheel about b2 (and −u_w on the frame),
//! u_t on the turntable about c3 (and −u_t on the frame).
//!
//! # Equations of motion (derived here, Kane's method)
//!
//! With independent speeds s = [θ̇, φ̇, ψ̇, ψ̇_w, ψ̇_t], each body's angular
//! velocity and centre velocity are linear in s:
//! ω_B = φ̇ a3 + θ̇ a1, ω_frame = ω_B + ψ̇ b2, ω_wheel = ω_B + ψ̇_w b2,
//! ω_turntable = ω_frame + ψ̇_t c3; v_W = ω_wheel × r_w b3 (rolling),
//! v_frame = v_W + ω_frame × h_f c3, v_turntable = v_W + ω_frame × h_t c3.
//! Kane's equations Σ_i m_i v_i,r · a_i + ω_i,r · (I_i α_i + ω_i × I_i ω_i)
//! = Σ_i m_i g · v_i,r + Q_r (v_i,r = ∂v_i/∂s_r, ω_i,r = ∂ω_i/∂s_r; the
//! contact force does no work) give the 5 × 5 mass-matrix system
//!
//!     A(θ, ψ) ṡ = b(θ, ψ, s, u),   Q = [0, 0, −u_w, u_w, u_t],
//!
//! where A_rs = Σ_i m_i v_i,r·v_i,s + ω_i,r·I_i ω_i,s and b collects gravity,
//! the inputs and the velocity-product parts of the accelerations (computed
//! exactly from the kinematics: e.g. d/dt b2 = ω_B × b2). A is symmetric in
//! this form; it is solved by LU (as SYSTEMS.md asks for the Forster form).
//! Everything is evaluated with the heading frame aligned with the world
//! (φ = 0): the dynamics are invariant under yaw.
//!
//! # The learner's state
//!
//! x = [x_c, y_c, θ, φ, ψ, θ̇, φ̇, ψ̇, ψ̇_w, ψ̇_t] (D = 10, the paper's),
//! where (x_c, y_c) = −R(φ)ᵀ (x, y) is the target (the world origin) in the
//! unicycle's heading frame, seen from the contact point (x, y). This state is
//! itself Markov (the wheel and turntable angles never enter the dynamics,
//! and x_c, y_c evolve as ẋ_c = φ̇ y_c − r_w ψ̇_w, ẏ_c = −φ̇ x_c), so it is
//! integrated directly: no hidden internal state is needed. Actions
//! u = [u_t, u_w] (U = 2), |u_t| ≤ 10, |u_w| ≤ 50 N m.
//!
//! Known pairs: (θ, θ̇), (φ, φ̇), (ψ, ψ̇). No state is declared an angle for
//! the GP inputs: the tilts stay small while balancing, and φ does not enter
//! the dynamics at all in this frame (PILCO's settings also use no angles).
//!
//! # PILCO's scenario (the default) and the earlier set-up
//!
//! [`UnicycleSetup::Pilco`] (system `unicycle`) is the PILCO package's own
//! scenario (`scenarios/unicycle/settings_unicycle.m`, `loss_unicycle.m`,
//! `augment_unicycle.m` and `base/rollout.m`; SYSTEMS.md "The unicycle as
//! PILCO's own scenario sets it up"):
//!
//! - learner state: PILCO's `dyno` (θ̇, φ̇, ψ̇_w, ψ̇_f, ψ̇_t, x_c, y_c, θ, φ,
//!   ψ_f) in this module's order ([`PILCO_STATE_ORDER`]), all predicted as
//!   differences; the GP input (PILCO's `dyni`) every state but the yaw,
//!   plus the two torques (11 inputs, no sin/cos features);
//! - x_0 ~ N(0, S0) with S0 = diag(0.02² on the rates and angles, 0.1² on
//!   the contact point x, y, hence on x_c, y_c);
//! - measurement noise as `rollout.m` adds it: std 0.01 on the five rates and
//!   0.003 on x, y and the angles, with x_c, y_c then computed from the noisy
//!   x, y and φ (`augment_unicycle.m`; [`System::observation`]);
//! - random rollouts: 10, with torques uniform in ±u_max/5 = ±(2, 10) N m;
//! - the rollout stops when |θ| or |ψ| > π/2 and, as `rollout.m` does, the
//!   step that crossed is discarded;
//! - the cost is PILCO's loss ([`crate::core::cost::UnicycleLoss`]: vertical
//!   drop, horizontal offsets, yaw), both the learning cost and the true cost
//!   (so predicted and actual cost-to-go measure the same thing);
//! - Δt = 0.15 s, H = 67; 40 learning iterations; policy optimisation 150
//!   evaluations; GP training 300 line searches; FITC with 300 inducing
//!   inputs above 300 transitions ([`System::scenario`]).
//!
//! [`UnicycleSetup::Offset`] (system `unicycle-offset`) is pilcod's earlier
//! set-up, the one of docs/results.md's first unicycle studies: random
//! torques over the full bounds, the terminal step kept, noise added to x_c
//! and y_c directly, and a cost on the horizontal offset of the top only
//! ([`Unicycle::top_distance_squared`] for the true cost, its first-order
//! horizontal part for learning).

use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, SVector, Vector3};
use rand_chacha::ChaCha8Rng;

use super::{Rollout, Scenario, SimError, System};
use crate::core::cost::{CostSpec, UnicycleLoss};
use crate::core::gp::sparse::SparseOptions;

/// Which unicycle set-up (module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum UnicycleSetup {
    /// The PILCO package's own scenario (system `unicycle`).
    #[default]
    Pilco,
    /// pilcod's earlier set-up (system `unicycle-offset`).
    Offset,
}

/// PILCO's learner state `dyno` (θ̇, φ̇, ψ̇_w, ψ̇_f, ψ̇_t, x_c, y_c, θ, φ, ψ_f)
/// as indices into this module's state.
pub const PILCO_STATE_ORDER: [usize; 10] = [
    ROLL_RATE,
    YAW_RATE,
    WHEEL_RATE,
    PITCH_RATE,
    TURNTABLE_RATE,
    XC,
    YC,
    ROLL,
    YAW,
    PITCH,
];

/// Physical and task parameters (SYSTEMS.md; PILCO `dynamics_unicycle.m`).
#[derive(Debug, Clone, PartialEq)]
pub struct UnicycleParams {
    /// Wheel mass (kg).
    pub wheel_mass: f64,
    /// Frame mass (kg).
    pub frame_mass: f64,
    /// Turntable mass (kg).
    pub turntable_mass: f64,
    /// Wheel radius r_w (m).
    pub wheel_radius: f64,
    /// Height of the frame's centre of mass above the axle, h_f (m).
    pub frame_height: f64,
    /// Height of the turntable above the axle, h_t (m) (0.54 + 0.27).
    pub turntable_height: f64,
    /// Wheel inertia about its axle, Cw (kg m²).
    pub wheel_axial_inertia: f64,
    /// Wheel inertia across its axle, Aw.
    pub wheel_transverse_inertia: f64,
    /// Frame inertia about c1 (roll axis when upright), Af.
    pub frame_inertia_roll: f64,
    /// Frame inertia about c2 (the axle, pitch), Cf.
    pub frame_inertia_pitch: f64,
    /// Frame inertia about c3 (along the frame, yaw when upright), Bf.
    pub frame_inertia_yaw: f64,
    /// Turntable inertia about its axle c3, Ct.
    pub turntable_axial_inertia: f64,
    /// Turntable inertia across its axle, At.
    pub turntable_transverse_inertia: f64,
    /// Gravity (m/s²).
    pub gravity: f64,
    /// Torque bounds [u_t, u_w] (N m).
    pub u_max: [f64; 2],
    /// Δt (s).
    pub dt: f64,
    /// Default horizon H (steps) = ceil(10 s / Δt).
    pub horizon: usize,
    /// Initial standard deviation of x_c and y_c (m).
    pub initial_position_std: f64,
    /// Initial standard deviation of the angles and rates.
    pub initial_angle_std: f64,
    /// Measurement noise variance on x_c, y_c and the angles.
    pub noise_variance_position: f64,
    /// Measurement noise variance on the rates.
    pub noise_variance_rate: f64,
    /// Height of the top used by the cost, above the wheel centre (m).
    pub cost_rod_length: f64,
    /// Wheel radius used by the cost (m) (PILCO's loss uses 0.22).
    pub cost_wheel_radius: f64,
    /// Width a of the saturating cost (m).
    pub cost_width: f64,
    /// Largest |θ| and |ψ| (rad) for which a state counts as upright in
    /// [`System::solved`].
    pub upright_tolerance: f64,
    /// Fraction of the torque bounds the random rollouts' torques span
    /// (PILCO: `policy.maxU/5`; the earlier set-up: 1).
    pub random_torque_fraction: f64,
    /// The true and learning cost: PILCO's loss or the earlier set-up's
    /// offset cost.
    pub cost: UnicycleCost,
    /// Whether the step that fell is recorded (the earlier set-up) or
    /// discarded (PILCO's `rollout.m`).
    pub keep_terminal_step: bool,
    /// Whether x_c and y_c are observed through the noisy world contact
    /// point and yaw (PILCO's `rollout.m` + `augment_unicycle.m`) or with
    /// noise of their own (the earlier set-up).
    pub world_frame_observation: bool,
    /// Whether the dynamics model leaves the yaw out of its GP input
    /// (PILCO's `dyni`: 9 states and the 2 torques, 11 inputs) or takes all
    /// ten states (the earlier set-up, 12 inputs).
    pub exclude_yaw_input: bool,
    /// The set-up's name and scenario (module docs): PILCO's
    /// (`unicycle`) or the earlier one (`unicycle-offset`). The fields above
    /// can be varied one at a time for a study of their effects.
    pub setup: UnicycleSetup,
}

/// Which cost a unicycle set-up scores and learns with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnicycleCost {
    /// PILCO's loss ([`Unicycle::pilco_loss`], [`UnicycleLoss`]) for both.
    Pilco,
    /// The earlier set-up: true cost on the top's distance
    /// ([`Unicycle::top_distance_squared`]), learning cost on its horizontal
    /// offset only.
    Offset,
}

impl Default for UnicycleParams {
    /// SYSTEMS.md's parameters, PILCO's scenario: Δt = 0.15 s, H = 67
    /// (10 s); x_0: x_c, y_c std 0.1 m, angles and rates std 0.02 (PILCO
    /// `settings_unicycle.m`, whose 0.1 entries are the contact position);
    /// noise 0.003² on positions and angles, 0.01² on rates (PILCO's
    /// plant.noise); random torques within a fifth of the bounds.
    fn default() -> Self {
        let dt = 0.15;
        Self {
            wheel_mass: 1.0,
            frame_mass: 23.5,
            turntable_mass: 10.0,
            wheel_radius: 0.225,
            frame_height: 0.54,
            turntable_height: 0.54 + 0.27,
            wheel_axial_inertia: 0.0484,
            wheel_transverse_inertia: 0.0242,
            frame_inertia_roll: 0.4248,
            frame_inertia_pitch: 0.8292,
            frame_inertia_yaw: 0.4608,
            turntable_axial_inertia: 0.2,
            turntable_transverse_inertia: 1.3,
            gravity: 9.82,
            u_max: [10.0, 50.0],
            dt,
            horizon: (10.0f64 / dt).ceil() as usize,
            initial_position_std: 0.1,
            initial_angle_std: 0.02,
            noise_variance_position: 0.003 * 0.003,
            noise_variance_rate: 0.01 * 0.01,
            cost_rod_length: 0.81,
            cost_wheel_radius: 0.22,
            cost_width: 1.0,
            upright_tolerance: 0.3,
            random_torque_fraction: 0.2,
            cost: UnicycleCost::Pilco,
            keep_terminal_step: false,
            world_frame_observation: true,
            exclude_yaw_input: true,
            setup: UnicycleSetup::Pilco,
        }
    }
}

impl UnicycleParams {
    /// pilcod's earlier set-up (`unicycle-offset`): random torques over the
    /// full bounds, otherwise the same physics and distributions.
    pub fn offset() -> Self {
        Self {
            random_torque_fraction: 1.0,
            cost: UnicycleCost::Offset,
            keep_terminal_step: true,
            world_frame_observation: false,
            exclude_yaw_input: false,
            setup: UnicycleSetup::Offset,
            ..Self::default()
        }
    }
}

/// Index of x_c.
pub const XC: usize = 0;
/// Index of y_c.
pub const YC: usize = 1;
/// Index of the roll θ.
pub const ROLL: usize = 2;
/// Index of the yaw φ.
pub const YAW: usize = 3;
/// Index of the pitch ψ.
pub const PITCH: usize = 4;
/// Index of θ̇.
pub const ROLL_RATE: usize = 5;
/// Index of φ̇.
pub const YAW_RATE: usize = 6;
/// Index of ψ̇.
pub const PITCH_RATE: usize = 7;
/// Index of ψ̇_w.
pub const WHEEL_RATE: usize = 8;
/// Index of ψ̇_t.
pub const TURNTABLE_RATE: usize = 9;

/// Number of independent speeds s = [θ̇, φ̇, ψ̇, ψ̇_w, ψ̇_t].
const NS: usize = 5;

/// One rigid body's kinematics at an instant, in world coordinates with
/// φ = 0: velocities are linear in s (v = Σ_r v_r s_r), and a0, α0 are the
/// accelerations at ṡ = 0.
struct Body {
    mass: f64,
    /// Inertia tensor about the centre of mass (world coordinates).
    inertia: Matrix3<f64>,
    /// Partial angular velocities ∂ω/∂s_r.
    omega_r: [Vector3<f64>; NS],
    /// Partial velocities of the centre of mass ∂v/∂s_r.
    v_r: [Vector3<f64>; NS],
    omega: Vector3<f64>,
    v: Vector3<f64>,
    alpha0: Vector3<f64>,
    a0: Vector3<f64>,
    /// Height of the centre of mass above the ground.
    height: f64,
}

/// The unicycle (see the module docs).
#[derive(Debug, Clone)]
pub struct Unicycle {
    p: UnicycleParams,
}

impl Unicycle {
    /// Checks that the parameters are physical.
    pub fn new(p: UnicycleParams) -> Result<Self, SimError> {
        let positive = [
            ("wheel_mass", p.wheel_mass),
            ("frame_mass", p.frame_mass),
            ("turntable_mass", p.turntable_mass),
            ("wheel_radius", p.wheel_radius),
            ("wheel_axial_inertia", p.wheel_axial_inertia),
            ("wheel_transverse_inertia", p.wheel_transverse_inertia),
            ("frame_inertia_roll", p.frame_inertia_roll),
            ("frame_inertia_pitch", p.frame_inertia_pitch),
            ("frame_inertia_yaw", p.frame_inertia_yaw),
            ("turntable_axial_inertia", p.turntable_axial_inertia),
            (
                "turntable_transverse_inertia",
                p.turntable_transverse_inertia,
            ),
            ("dt", p.dt),
            ("initial_position_std", p.initial_position_std),
            ("initial_angle_std", p.initial_angle_std),
            ("cost_width", p.cost_width),
            ("upright_tolerance", p.upright_tolerance),
            ("random_torque_fraction", p.random_torque_fraction),
        ];
        for (what, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Invalid(format!(
                    "unicycle {what} must be positive, got {v}"
                )));
            }
        }
        let non_negative = [
            ("frame_height", p.frame_height),
            ("turntable_height", p.turntable_height),
            ("gravity", p.gravity),
            ("u_max[0]", p.u_max[0]),
            ("u_max[1]", p.u_max[1]),
            ("noise_variance_position", p.noise_variance_position),
            ("noise_variance_rate", p.noise_variance_rate),
            ("cost_rod_length", p.cost_rod_length),
            ("cost_wheel_radius", p.cost_wheel_radius),
        ];
        for (what, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::Invalid(format!(
                    "unicycle {what} must be non-negative, got {v}"
                )));
            }
        }
        if p.horizon == 0 {
            return Err(SimError::Invalid(
                "unicycle horizon must be at least 1".into(),
            ));
        }
        Ok(Self { p })
    }

    pub fn params(&self) -> &UnicycleParams {
        &self.p
    }

    /// The three bodies' kinematics at roll θ, pitch ψ and speeds s (see the
    /// module docs for the formulas).
    fn bodies(&self, theta: f64, psi: f64, s: &[f64; NS]) -> [Body; 3] {
        let p = &self.p;
        let (st, ct) = theta.sin_cos();
        let (sp, cp) = psi.sin_cos();
        // Heading frame = world at this instant (φ = 0).
        let a1 = Vector3::new(1.0, 0.0, 0.0);
        let a3 = Vector3::new(0.0, 0.0, 1.0);
        let b2 = Vector3::new(0.0, ct, st);
        let b3 = Vector3::new(0.0, -st, ct);
        let b1 = a1;
        let c1 = b1 * cp - b3 * sp;
        let c3 = b1 * sp + b3 * cp;
        let [th_d, _, psi_d, w_d, t_d] = *s;
        let zero = Vector3::zeros();

        // Partial angular velocities, speeds in the order [θ̇, φ̇, ψ̇, ψ̇_w, ψ̇_t].
        let om_b = [a1, a3, zero, zero, zero];
        let om_frame = [a1, a3, b2, zero, zero];
        let om_wheel = [a1, a3, zero, b2, zero];
        let om_turn = [a1, a3, b2, zero, c3];
        let combine = |parts: &[Vector3<f64>; NS]| {
            parts
                .iter()
                .zip(s.iter())
                .fold(Vector3::zeros(), |acc, (v, &si)| acc + v * si)
        };
        let w_b = combine(&om_b);
        let w_frame = combine(&om_frame);
        let w_wheel = combine(&om_wheel);
        let w_turn = combine(&om_turn);

        // Angular accelerations at ṡ = 0: d/dt a1 = ω_B × a1 (= φ̇ a2),
        // d/dt b2 = ω_B × b2, d/dt c3 = ω_frame × c3.
        let b2_dot = w_b.cross(&b2);
        let alpha_b0 = w_b.cross(&a1) * th_d;
        let alpha_frame0 = alpha_b0 + b2_dot * psi_d;
        let alpha_wheel0 = alpha_b0 + b2_dot * w_d;
        let alpha_turn0 = alpha_frame0 + w_frame.cross(&c3) * t_d;

        // Wheel centre: v_W = ω_wheel × r_w b3 (the contact point is at rest).
        let rw_b3 = b3 * p.wheel_radius;
        let v_wheel_r = om_wheel.map(|o| o.cross(&rw_b3));
        let v_wheel = w_wheel.cross(&rw_b3);
        let a_wheel0 = alpha_wheel0.cross(&rw_b3) + w_wheel.cross(&w_b.cross(&rw_b3));

        // A point at height h along c3 above the axle, fixed in the frame.
        let on_frame = |h: f64| {
            let hc3 = c3 * h;
            let mut v_r = v_wheel_r;
            for (vr, o) in v_r.iter_mut().zip(om_frame.iter()) {
                *vr += o.cross(&hc3);
            }
            let v = v_wheel + w_frame.cross(&hc3);
            let a0 = a_wheel0 + alpha_frame0.cross(&hc3) + w_frame.cross(&w_frame.cross(&hc3));
            (v_r, v, a0)
        };
        let (v_frame_r, v_frame, a_frame0) = on_frame(p.frame_height);
        let (v_turn_r, v_turn, a_turn0) = on_frame(p.turntable_height);

        let axisymmetric = |axis: &Vector3<f64>, axial: f64, transverse: f64| {
            Matrix3::identity() * transverse + axis * axis.transpose() * (axial - transverse)
        };
        let frame_inertia = c1 * c1.transpose() * p.frame_inertia_roll
            + b2 * b2.transpose() * p.frame_inertia_pitch
            + c3 * c3.transpose() * p.frame_inertia_yaw;
        let base_height = p.wheel_radius * ct;
        [
            Body {
                mass: p.wheel_mass,
                inertia: axisymmetric(&b2, p.wheel_axial_inertia, p.wheel_transverse_inertia),
                omega_r: om_wheel,
                v_r: v_wheel_r,
                omega: w_wheel,
                v: v_wheel,
                alpha0: alpha_wheel0,
                a0: a_wheel0,
                height: base_height,
            },
            Body {
                mass: p.frame_mass,
                inertia: frame_inertia,
                omega_r: om_frame,
                v_r: v_frame_r,
                omega: w_frame,
                v: v_frame,
                alpha0: alpha_frame0,
                a0: a_frame0,
                height: base_height + p.frame_height * c3[2],
            },
            Body {
                mass: p.turntable_mass,
                inertia: axisymmetric(
                    &c3,
                    p.turntable_axial_inertia,
                    p.turntable_transverse_inertia,
                ),
                omega_r: om_turn,
                v_r: v_turn_r,
                omega: w_turn,
                v: v_turn,
                alpha0: alpha_turn0,
                a0: a_turn0,
                height: base_height + p.turntable_height * c3[2],
            },
        ]
    }

    /// The mass matrix A (5 × 5) and right-hand side b (5) of A ṡ = b at
    /// roll θ, pitch ψ, speeds s and torques u = [u_t, u_w].
    pub fn mass_matrix_system(
        &self,
        theta: f64,
        psi: f64,
        s: &[f64; NS],
        u: [f64; 2],
    ) -> (SMatrix<f64, NS, NS>, SVector<f64, NS>) {
        let g = Vector3::new(0.0, 0.0, -self.p.gravity);
        let [u_t, u_w] = u;
        let mut a = SMatrix::<f64, NS, NS>::zeros();
        let mut b = SVector::<f64, NS>::from([0.0, 0.0, -u_w, u_w, u_t]);
        for body in self.bodies(theta, psi, s).iter() {
            let inertial_torque0 =
                body.inertia * body.alpha0 + body.omega.cross(&(body.inertia * body.omega));
            for r in 0..NS {
                for c in 0..NS {
                    a[(r, c)] += body.mass * body.v_r[r].dot(&body.v_r[c])
                        + body.omega_r[r].dot(&(body.inertia * body.omega_r[c]));
                }
                b[r] += body.mass * body.v_r[r].dot(&(g - body.a0))
                    - body.omega_r[r].dot(&inertial_torque0);
            }
        }
        (a, b)
    }

    /// Mechanical energy (kinetic + potential, zero potential at ground
    /// level) of a learner's state; conserved with no input.
    pub fn energy(&self, x: &DVector<f64>) -> f64 {
        let s = speeds(x);
        self.bodies(x[ROLL], x[PITCH], &s)
            .iter()
            .map(|b| {
                0.5 * b.mass * b.v.norm_squared()
                    + 0.5 * b.omega.dot(&(b.inertia * b.omega))
                    + b.mass * self.p.gravity * b.height
            })
            .sum()
    }

    /// Squared distance d² of the top of the unicycle (cost_wheel_radius b3 +
    /// cost_rod_length c3 above the contact point) from its upright position
    /// over the target (x_c, y_c), in the heading frame.
    pub fn top_distance_squared(&self, x: &DVector<f64>) -> f64 {
        let (rw, r) = (self.p.cost_wheel_radius, self.p.cost_rod_length);
        let (st, ct) = x[ROLL].sin_cos();
        let (sp, cp) = x[PITCH].sin_cos();
        let top = Vector3::new(r * sp, -(rw + r * cp) * st, (rw + r * cp) * ct);
        let target = Vector3::new(x[XC], x[YC], rw + r);
        (top - target).norm_squared()
    }

    /// PILCO's unicycle loss at a state (`loss_unicycle.m` at zero
    /// variance, SYSTEMS.md) in this module's conventions:
    /// 1 − exp(−(4 dz² + ¼ dx² + ¼ dy² + ½ (φ/(4π))²) / a²), with dz the drop
    /// of the top below upright (r_w cos θ + r cos θ cos ψ − r_w − r),
    /// dx = x_c − r sin ψ and dy = y_c + (r + r_w) sin θ (θ > 0 tilts the top
    /// towards −y_c here), r_w = 0.22, r = 0.81, a = 1.
    pub fn pilco_loss(&self, x: &DVector<f64>) -> f64 {
        let (rw, r, a) = (
            self.p.cost_wheel_radius,
            self.p.cost_rod_length,
            self.p.cost_width,
        );
        let (st, ct) = x[ROLL].sin_cos();
        let (sp, cp) = x[PITCH].sin_cos();
        let dz = rw * ct + r * ct * cp - (rw + r);
        let dx = x[XC] - r * sp;
        let dy = x[YC] + (r + rw) * st;
        let yaw = x[YAW] / (4.0 * std::f64::consts::PI);
        let q = 4.0 * dz * dz + 0.25 * dx * dx + 0.25 * dy * dy + 0.5 * yaw * yaw;
        1.0 - (-q / (a * a)).exp()
    }

    /// The learning cost of the set-up as a cost specification over the
    /// learner's state: PILCO's loss ([`UnicycleLoss`]), or for the earlier
    /// set-up the saturating cost (width 1) on the horizontal offset of the
    /// top from the target, (r sin ψ − x_c, −(r_w + r) sin θ − y_c), the true
    /// cost's distance without its second-order vertical term.
    pub fn learning_cost_spec(&self) -> CostSpec {
        let (rw, r, width) = (
            self.p.cost_wheel_radius,
            self.p.cost_rod_length,
            self.p.cost_width,
        );
        match self.p.cost {
            UnicycleCost::Pilco => CostSpec::Unicycle(UnicycleLoss {
                x_c: XC,
                y_c: YC,
                roll: ROLL,
                yaw: YAW,
                pitch: PITCH,
                wheel_radius: rw,
                rod_length: r,
                width,
            }),
            UnicycleCost::Offset => {
                let d = 10;
                // Applied to g = [x; sin θ, cos θ, sin ψ, cos ψ] (angles ROLL, PITCH).
                let mut map = DMatrix::zeros(2, d + 4);
                map[(0, XC)] = -1.0;
                map[(0, d + 2)] = r;
                map[(1, YC)] = -1.0;
                map[(1, d)] = -(rw + r);
                CostSpec::Saturating {
                    target: DVector::zeros(d),
                    width,
                    angles: vec![ROLL, PITCH],
                    map: Some(map),
                    weights: None,
                }
            }
        }
    }

    /// PILCO's observation (`rollout.m` with `augment_unicycle.m`): noise on
    /// the world contact point (x, y) = −R(φ)(x_c, y_c) and on every other
    /// state, then (x_c, y_c) recomputed from the noisy x, y and φ. One
    /// standard normal per state, in the state's order (x_c's for x, y_c's
    /// for y).
    fn pilco_observation(&self, x: &DVector<f64>, rng: &mut ChaCha8Rng) -> DVector<f64> {
        let (s, c) = x[YAW].sin_cos();
        let mut world = x.clone();
        world[XC] = -(c * x[XC] - s * x[YC]);
        world[YC] = -(s * x[XC] + c * x[YC]);
        let mut y = super::additive_noise(&self.measurement_noise_variance(), &world, rng);
        let (s, c) = y[YAW].sin_cos();
        let (px, py) = (y[XC], y[YC]);
        y[XC] = -(c * px + s * py);
        y[YC] = -(-s * px + c * py);
        y
    }
}

fn speeds(x: &DVector<f64>) -> [f64; NS] {
    [
        x[ROLL_RATE],
        x[YAW_RATE],
        x[PITCH_RATE],
        x[WHEEL_RATE],
        x[TURNTABLE_RATE],
    ]
}

impl System for Unicycle {
    fn name(&self) -> &str {
        match self.p.setup {
            UnicycleSetup::Pilco => "unicycle",
            UnicycleSetup::Offset => "unicycle-offset",
        }
    }
    fn state_names(&self) -> Vec<&'static str> {
        vec![
            "x_c",
            "y_c",
            "roll",
            "yaw",
            "pitch",
            "roll_rate",
            "yaw_rate",
            "pitch_rate",
            "wheel_rate",
            "turntable_rate",
        ]
    }
    fn action_names(&self) -> Vec<&'static str> {
        vec!["turntable_torque", "wheel_torque"]
    }
    fn angle_states(&self) -> Vec<usize> {
        Vec::new()
    }
    fn position_velocity_pairs(&self) -> Vec<(usize, usize)> {
        vec![(ROLL, ROLL_RATE), (YAW, YAW_RATE), (PITCH, PITCH_RATE)]
    }
    fn action_bounds(&self) -> DVector<f64> {
        DVector::from_column_slice(&self.p.u_max)
    }
    fn dt(&self) -> f64 {
        self.p.dt
    }
    fn default_horizon(&self) -> usize {
        self.p.horizon
    }
    fn initial_mean(&self) -> DVector<f64> {
        DVector::zeros(10)
    }
    /// Diagonal: x_c, y_c variance 0.1²; angles and rates 0.02². (A
    /// contact point (x, y) ~ N(0, 0.1² I) gives exactly this (x_c, y_c),
    /// whatever φ, since the distribution is isotropic.)
    fn initial_covariance(&self) -> DMatrix<f64> {
        let mut d = DVector::from_element(10, self.p.initial_angle_std.powi(2));
        d[XC] = self.p.initial_position_std.powi(2);
        d[YC] = self.p.initial_position_std.powi(2);
        DMatrix::from_diagonal(&d)
    }
    fn measurement_noise_variance(&self) -> DVector<f64> {
        DVector::from_fn(10, |i, _| {
            if i < ROLL_RATE {
                self.p.noise_variance_position
            } else {
                self.p.noise_variance_rate
            }
        })
    }
    /// [ẋ_c, ẏ_c, θ̇, φ̇, ψ̇, ṡ] with ṡ = A⁻¹ b (LU) and the x_c, y_c
    /// kinematics of the module docs. If A were singular (it is positive
    /// definite for physical parameters) the derivative is NaN, which the
    /// integrator reports as an error.
    fn rhs(&self, x: &DVector<f64>, u: &DVector<f64>) -> DVector<f64> {
        let s = speeds(x);
        let (a, b) = self.mass_matrix_system(x[ROLL], x[PITCH], &s, [u[0], u[1]]);
        let s_dot = a
            .lu()
            .solve(&b)
            .unwrap_or_else(|| SVector::from_element(f64::NAN));
        let mut dx = DVector::zeros(10);
        dx[XC] = x[YAW_RATE] * x[YC] - self.p.wheel_radius * x[WHEEL_RATE];
        dx[YC] = -x[YAW_RATE] * x[XC];
        dx[ROLL] = x[ROLL_RATE];
        dx[YAW] = x[YAW_RATE];
        dx[PITCH] = x[PITCH_RATE];
        for i in 0..NS {
            dx[ROLL_RATE + i] = s_dot[i];
        }
        dx
    }
    /// PILCO's loss ([`Unicycle::pilco_loss`]), or for the earlier set-up's
    /// cost ([`UnicycleCost::Offset`]) the saturating cost 1 − exp(−d²/(2a²)), a = 1 m, on
    /// the distance d of the top of the unicycle (0.22 + 0.81 m above the
    /// contact point when upright) from its upright position over the target.
    fn true_cost(&self, x: &DVector<f64>) -> f64 {
        match self.p.cost {
            UnicycleCost::Pilco => self.pilco_loss(x),
            UnicycleCost::Offset => {
                let a = self.p.cost_width;
                1.0 - (-self.top_distance_squared(x) / (2.0 * a * a)).exp()
            }
        }
    }
    /// Fallen: |θ| > π/2 or |ψ| > π/2.
    fn terminated(&self, x: &DVector<f64>) -> bool {
        let half_pi = std::f64::consts::FRAC_PI_2;
        x[ROLL].abs() > half_pi || x[PITCH].abs() > half_pi
    }
    /// Solved: not terminated, lasting at least 10 s, and every true state
    /// upright: |θ| < 0.3 and |ψ| < 0.3 rad (`upright_tolerance`).
    fn solved(&self, rollout: &Rollout) -> bool {
        let tol = self.p.upright_tolerance;
        !rollout.terminated_early
            && rollout.duration() >= 10.0 - 1e-9
            && (0..rollout.states.nrows()).all(|t| {
                let x = rollout.state(t);
                !self.terminated(&x) && x[ROLL].abs() < tol && x[PITCH].abs() < tol
            })
    }
    /// PILCO discards the step that crossed |θ| or |ψ| = π/2; the earlier
    /// set-up kept it (`keep_terminal_step`).
    fn keeps_terminal_step(&self) -> bool {
        self.p.keep_terminal_step
    }
    fn observation(&self, x: &DVector<f64>, rng: &mut ChaCha8Rng) -> DVector<f64> {
        if self.p.world_frame_observation {
            self.pilco_observation(x, rng)
        } else {
            super::additive_noise(&self.measurement_noise_variance(), x, rng)
        }
    }
    /// PILCO's `dyni`: every state but the yaw (the dynamics are invariant
    /// under yaw in this frame), if `exclude_yaw_input`.
    fn gp_input_exclusions(&self) -> Vec<usize> {
        if self.p.exclude_yaw_input {
            vec![YAW]
        } else {
            Vec::new()
        }
    }
    /// ± `random_torque_fraction` × u_max (PILCO: ±(2, 10) N m).
    fn random_action_bounds(&self) -> DVector<f64> {
        DVector::from_iterator(
            2,
            self.p
                .u_max
                .iter()
                .map(|m| m * self.p.random_torque_fraction),
        )
    }
    /// A linear policy u = W x + b on the raw state (paper VI-B; PILCO's
    /// `conLin`), for both set-ups.
    fn policy_class(&self) -> super::PolicyClass {
        super::PolicyClass::Linear
    }
    /// PILCO's `settings_unicycle.m`: J = 10 random rollouts, N = 40
    /// iterations, `opt.length = −150` (150 evaluations per policy
    /// optimisation), `trainOpt = [300 300]` (300 line searches per GP),
    /// `dynmodel.induce = zeros(300, 0, 1)` (FITC with 300 inducing inputs
    /// once there are more than 300 transitions), and PILCO's warm-started
    /// policy search only (no fresh starts). The earlier set-up has none
    /// (the command line's generic defaults).
    fn scenario(&self) -> Scenario {
        match self.p.setup {
            UnicycleSetup::Pilco => Scenario {
                initial_rollouts: Some(10),
                iterations: Some(40),
                policy_line_searches: Some(150),
                policy_evaluations: Some(150),
                train_line_searches: Some(300),
                train_evaluations: Some(600),
                sparse: Some(SparseOptions {
                    threshold: 300,
                    inducing: 300,
                    ..SparseOptions::default()
                }),
                fresh_starts: Some(0),
            },
            UnicycleSetup::Offset => Scenario::default(),
        }
    }
    /// [`Unicycle::learning_cost_spec`].
    fn learning_cost(&self) -> Result<CostSpec, crate::core::CoreError> {
        Ok(self.learning_cost_spec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::integrate;

    /// Σ m_i d_i and Σ (I_i,roll + m_i d_i²) over wheel, frame and
    /// turntable, d_i their centres' heights above the contact point when
    /// upright (by hand, for the roll tests' references).
    fn roll_moment_and_inertia(p: &UnicycleParams) -> (f64, f64) {
        let r = p.wheel_radius;
        let bodies = [
            (p.wheel_mass, r, p.wheel_transverse_inertia),
            (p.frame_mass, r + p.frame_height, p.frame_inertia_roll),
            (
                p.turntable_mass,
                r + p.turntable_height,
                p.turntable_transverse_inertia,
            ),
        ];
        let moment: f64 = bodies.iter().map(|(m, d, _)| m * d).sum();
        let inertia: f64 = bodies.iter().map(|(m, d, i)| i + m * d * d).sum();
        (moment, inertia)
    }

    fn sys() -> Unicycle {
        Unicycle::new(UnicycleParams::default()).unwrap()
    }

    fn state(v: [f64; 10]) -> DVector<f64> {
        DVector::from_column_slice(&v)
    }

    /// The Δt map x_{t+1} = F(x_t, u_t) linearised at x0 (10) with zero
    /// torque by central differences (h = 1e-6): (A (10 × 10), B (10 × 2)).
    fn linearised_step(u: &Unicycle, x0: &DVector<f64>) -> (DMatrix<f64>, DMatrix<f64>) {
        let dt = u.dt();
        let h = 1e-6;
        let f = |x: &DVector<f64>, a: &DVector<f64>| integrate(u, x, a, dt).unwrap();
        let (x0, a0) = (x0.clone(), DVector::zeros(2));
        let mut jac_x = DMatrix::zeros(10, 10);
        for j in 0..10 {
            let mut e = DVector::zeros(10);
            e[j] = h;
            jac_x.set_column(
                j,
                &((f(&(&x0 + &e), &a0) - f(&(&x0 - &e), &a0)) / (2.0 * h)),
            );
        }
        let mut jac_u = DMatrix::zeros(10, 2);
        for j in 0..2 {
            let mut e = DVector::zeros(2);
            e[j] = h;
            jac_u.set_column(
                j,
                &((f(&x0, &(&a0 + &e)) - f(&x0, &(&a0 - &e))) / (2.0 * h)),
            );
        }
        (jac_x, jac_u)
    }

    /// Discrete-time LQR gain (U × n) of x⁺ = A x + B u with weights Q, R,
    /// by Riccati iteration until the gain settles; `None` if the iteration
    /// diverges (an unstable mode the inputs cannot reach). A marginal mode
    /// the inputs cannot reach makes P grow linearly but leaves K converging.
    fn lqr(
        a: &DMatrix<f64>,
        b: &DMatrix<f64>,
        q: &DMatrix<f64>,
        r: &DMatrix<f64>,
    ) -> Option<DMatrix<f64>> {
        let mut p = q.clone();
        let mut k_old = DMatrix::zeros(b.ncols(), a.ncols());
        for _ in 0..20_000 {
            let s = r + b.transpose() * &p * b;
            let k = s.lu().solve(&(b.transpose() * &p * a))?;
            let next = q + a.transpose() * &p * (a - b * &k);
            p = (&next + next.transpose()) * 0.5;
            if !p.norm().is_finite() || p.norm() > 1e30 {
                return None;
            }
            if (&k - &k_old).norm() < 1e-10 * k.norm() {
                return Some(k);
            }
            k_old = k;
        }
        None
    }

    // Reference: linear control theory on the finite-difference
    // linearisation of the Δt = 0.15 s map, independent of the learner.
    // (1) At upright rest the roll mode (eigenvalue ≈ 1.63 per step) is
    // unreachable by either torque to first order (PBH rank test): the
    // turntable torque acts about the vertical, the wheel torque about the
    // axle, and by left–right symmetry neither moves the roll linearly. So
    // no linear policy balances the unicycle standing still. (2) Riding
    // straight at a wheel rate of 6 rad/s (1.35 m/s), the roll couples to
    // the yaw through the rolling wheel and a discrete LQR gain on the
    // mechanical state stabilises every mode but the conserved vertical
    // angular momentum (the turntable torque is internal); the policy
    // u = K (x* − x), linear with a bias, then keeps the nonlinear
    // simulator upright for 10 s with measurement noise and torque bounds.
    // This is what PILCO's linear policy has to discover.
    #[test]
    fn balance_needs_riding_a_linear_policy_cannot_balance_at_rest() {
        use rand::SeedableRng;
        let u = sys();
        // (1) At rest.
        let (a, b) = linearised_step(&u, &DVector::zeros(10));
        let roll = [ROLL, ROLL_RATE];
        let lambda = a
            .select_rows(&roll)
            .select_columns(&roll)
            .complex_eigenvalues()
            .iter()
            .map(|l| l.re)
            .fold(0.0, f64::max);
        assert!(lambda > 1.5, "roll eigenvalue {lambda}");
        let mut pbh = DMatrix::zeros(10, 12);
        pbh.view_mut((0, 0), (10, 10))
            .copy_from(&(&a - DMatrix::identity(10, 10) * lambda));
        pbh.view_mut((0, 10), (10, 2)).copy_from(&b);
        let sv = pbh.svd(false, false).singular_values;
        assert!(sv.min() < 1e-8 * sv.max(), "PBH singular values {sv}");
        for i in [ROLL, ROLL_RATE] {
            assert!(b.row(i).norm() < 1e-10, "torque reaches roll row {i}");
        }
        // (2) Riding.
        let keep = [
            ROLL,
            PITCH,
            ROLL_RATE,
            YAW_RATE,
            PITCH_RATE,
            WHEEL_RATE,
            TURNTABLE_RATE,
        ];
        let mut star = DVector::zeros(10);
        star[WHEEL_RATE] = 6.0;
        let (a, b) = linearised_step(&u, &star);
        let (a, b) = (
            a.select_rows(&keep).select_columns(&keep),
            b.select_rows(&keep),
        );
        let n = keep.len();
        let mut q = DMatrix::<f64>::identity(n, n) * 1e-2;
        q[(0, 0)] = 10.0;
        q[(1, 1)] = 10.0;
        let r = DMatrix::<f64>::identity(2, 2) * 1e-3;
        let k = lqr(&a, &b, &q, &r).expect("LQR while riding");
        let mut eig: Vec<f64> = (&a - &b * &k)
            .complex_eigenvalues()
            .iter()
            .map(|l| l.norm())
            .collect();
        eig.sort_by(f64::total_cmp);
        // One marginal mode (conserved momentum), every other one stable.
        assert!((eig[n - 1] - 1.0).abs() < 1e-6, "{eig:?}");
        assert!(eig[n - 2] < 0.999, "{eig:?}");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..3 {
            let mut policy = |y: &DVector<f64>| {
                let dx = DVector::from_iterator(n, keep.iter().map(|&i| star[i] - y[i]));
                &k * dx
            };
            let mut x0 = crate::sim::sample_initial_state(&u, &mut rng).unwrap();
            x0[WHEEL_RATE] += star[WHEEL_RATE];
            let r = crate::sim::rollout_from(&u, x0, &mut policy, u.default_horizon(), &mut rng)
                .unwrap();
            assert!(u.solved(&r), "fell after {} steps", r.steps());
        }
    }

    fn offset_sys() -> Unicycle {
        Unicycle::new(UnicycleParams::offset()).unwrap()
    }

    // Reference: PILCO's `settings_unicycle.m` (SYSTEMS.md "The unicycle as
    // PILCO's own scenario sets it up"), fact by fact: the learner's ten
    // states are PILCO's `dyno`; S0 over them (the ODE state's variances,
    // x_c and y_c inheriting the contact point's 0.1² because the rotation
    // to the unicycle's frame keeps an isotropic Gaussian); the measurement
    // noise (0.01 on the five rates, 0.003 on positions and angles); Δt,
    // H = ceil(10/Δt); torque bounds and the random rollouts' fifth of them;
    // J = 10, N = 40, the budgets and the sparse model; the stop rule's
    // angles.
    #[test]
    fn pilco_scenario_facts() {
        let u = sys();
        assert_eq!(u.name(), "unicycle");
        let mut seen = PILCO_STATE_ORDER.to_vec();
        seen.sort_unstable();
        assert_eq!(
            seen,
            (0..10).collect::<Vec<_>>(),
            "a permutation of the state"
        );
        let names = u.state_names();
        let pilco: Vec<&str> = PILCO_STATE_ORDER.iter().map(|&i| names[i]).collect();
        assert_eq!(
            pilco,
            [
                "roll_rate",
                "yaw_rate",
                "wheel_rate",
                "pitch_rate",
                "turntable_rate",
                "x_c",
                "y_c",
                "roll",
                "yaw",
                "pitch"
            ]
        );
        // PILCO's S0 and plant.noise on dyno (standard deviations).
        let s0 = [0.02, 0.02, 0.02, 0.02, 0.02, 0.1, 0.1, 0.02, 0.02, 0.02];
        let noise = [
            0.01, 0.01, 0.01, 0.01, 0.01, 0.003, 0.003, 0.003, 0.003, 0.003,
        ];
        let (cov, var) = (u.initial_covariance(), u.measurement_noise_variance());
        assert_eq!(u.initial_mean(), DVector::zeros(10));
        for (k, &i) in PILCO_STATE_ORDER.iter().enumerate() {
            assert!(
                (cov[(i, i)] - s0[k] * s0[k]).abs() < 1e-18,
                "S0 of {}",
                names[i]
            );
            assert!(
                (var[i] - noise[k] * noise[k]).abs() < 1e-18,
                "noise of {}",
                names[i]
            );
        }
        assert_eq!(
            (cov.clone() - DMatrix::from_diagonal(&cov.diagonal())).amax(),
            0.0
        );
        assert_eq!(u.dt(), 0.15);
        assert_eq!(u.default_horizon(), 67);
        assert_eq!(u.action_bounds().as_slice(), &[10.0, 50.0]);
        assert_eq!(u.random_action_bounds().as_slice(), &[2.0, 10.0]);
        assert_eq!(
            offset_sys().random_action_bounds().as_slice(),
            &[10.0, 50.0]
        );
        let sc = u.scenario();
        assert_eq!(sc.initial_rollouts, Some(10));
        assert_eq!(sc.iterations, Some(40));
        assert_eq!(sc.policy_evaluations, Some(150));
        assert_eq!(sc.train_line_searches, Some(300));
        assert_eq!(sc.fresh_starts, Some(0));
        assert_eq!(
            sc.sparse,
            Some(SparseOptions {
                threshold: 300,
                inducing: 300,
                ..SparseOptions::default()
            })
        );
        assert_eq!(offset_sys().scenario(), Scenario::default());
        assert!(!u.keeps_terminal_step() && offset_sys().keeps_terminal_step());
        let mut x = DVector::zeros(10);
        x[ROLL] = 1.57;
        x[PITCH] = -1.57;
        assert!(!u.terminated(&x));
        x[PITCH] = -1.571;
        assert!(u.terminated(&x));
    }

    // Reference: PILCO's construction of x_0 (settings_unicycle.m and
    // augment_unicycle.m): the ODE state with x, y ~ N(0, 0.1²) and
    // φ ~ N(0, 0.02²), then (x_c, y_c) = A(φ)(x, y). Its Monte Carlo
    // moments (10⁵ draws) must match the learner's N(0, S0) over (x_c, y_c,
    // φ) within 5 standard errors: variances 0.01, 0.01, 0.02², no
    // correlation.
    #[test]
    fn initial_target_position_is_pilcos() {
        use rand::{Rng, SeedableRng};
        use rand_distr::StandardNormal;
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let n = 100_000;
        let mut m = [[0.0; 3]; 3];
        for _ in 0..n {
            let mut z = || rng.sample::<f64, _>(StandardNormal);
            let (px, py, phi) = (0.1 * z(), 0.1 * z(), 0.02 * z());
            let (s, c) = phi.sin_cos();
            let v = [-(c * px + s * py), -(-s * px + c * py), phi];
            for a in 0..3 {
                for b in 0..3 {
                    m[a][b] += v[a] * v[b] / n as f64;
                }
            }
        }
        let cov = sys().initial_covariance();
        let idx = [XC, YC, YAW];
        for a in 0..3 {
            for b in 0..3 {
                let want = cov[(idx[a], idx[b])];
                // SE of a second moment ≈ sqrt((σ_a² σ_b² + σ_ab²)/n).
                let se = ((cov[(idx[a], idx[a])] * cov[(idx[b], idx[b])] + want * want) / n as f64)
                    .sqrt();
                assert!(
                    (m[a][b] - want).abs() < 5.0 * se,
                    "({a}, {b}): {} vs {want}",
                    m[a][b]
                );
            }
        }
    }

    // Reference: PILCO's observation (rollout.m adds noise to the ODE state,
    // augment_unicycle.m then computes x_c, y_c from the noisy x, y, φ), to
    // first order in the noise: (x_c', y_c') = R(−ε_φ)(x_c, y_c) + n with n
    // isotropic 0.003², so var x_c' = 0.003² + y_c² σ_φ², cov(x_c', φ') =
    // y_c σ_φ², cov(y_c', φ') = −x_c σ_φ²; the other states get their own
    // noise. 10⁵ draws at a state far from the target and turned, within 5
    // standard errors (the second-order terms are ~10⁻⁵ smaller).
    #[test]
    fn observation_noise_is_pilcos() {
        use rand::SeedableRng;
        let u = sys();
        let x = state([0.8, -0.5, 0.1, 0.7, -0.05, 0.2, 0.3, -0.1, 4.0, 2.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        let n = 100_000;
        let mut mean = DVector::<f64>::zeros(10);
        let mut second = DMatrix::<f64>::zeros(10, 10);
        for _ in 0..n {
            let e = u.observation(&x, &mut rng) - &x;
            mean += &e / n as f64;
            second += &e * e.transpose() / n as f64;
        }
        let cov = second - &mean * mean.transpose();
        let sp = 0.003f64 * 0.003;
        let mut want = DMatrix::from_diagonal(&u.measurement_noise_variance());
        want[(XC, XC)] += x[YC] * x[YC] * sp;
        want[(YC, YC)] += x[XC] * x[XC] * sp;
        want[(XC, YC)] = -x[XC] * x[YC] * sp;
        want[(YC, XC)] = want[(XC, YC)];
        want[(XC, YAW)] = x[YC] * sp;
        want[(YAW, XC)] = want[(XC, YAW)];
        want[(YC, YAW)] = -x[XC] * sp;
        want[(YAW, YC)] = want[(YC, YAW)];
        for i in 0..10 {
            let se_m = (want[(i, i)] / n as f64).sqrt();
            assert!(mean[i].abs() < 5.0 * se_m, "mean {i}: {}", mean[i]);
            for j in 0..10 {
                let se = ((want[(i, i)] * want[(j, j)] + want[(i, j)].powi(2)) / n as f64).sqrt();
                assert!(
                    (cov[(i, j)] - want[(i, j)]).abs() < 5.0 * se,
                    "cov ({i}, {j}): {} vs {}",
                    cov[(i, j)],
                    want[(i, j)]
                );
            }
        }
        // The earlier set-up adds independent noise to x_c, y_c.
        let o = offset_sys();
        let mut c = 0.0;
        for _ in 0..20_000 {
            let e = o.observation(&x, &mut rng) - &x;
            c += e[XC] * e[YAW] / 20_000.0;
        }
        assert!(c.abs() < 5.0 * sp / (20_000f64).sqrt());
    }

    // Reference: the random rollouts' definition (PILCO's unicycle_learn.m:
    // `struct('maxU', policy.maxU/5)`): torques uniform in ±(2, 10) N m —
    // never beyond, and reaching near the bounds over many steps. They still
    // topple the unicycle within the horizon.
    #[test]
    fn random_rollouts_use_a_fifth_of_the_torque() {
        use rand::SeedableRng;
        let u = sys();
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let mut max = [0.0f64; 2];
        let mut steps = 0;
        for _ in 0..10 {
            let r = crate::sim::random_rollout(&u, 67, &mut rng).unwrap();
            assert!(r.terminated_early);
            steps += r.steps();
            for (k, m) in max.iter_mut().enumerate() {
                *m = r.actions.column(k).amax().max(*m);
            }
        }
        assert!(max[0] <= 2.0 && max[0] > 1.8, "turntable {}", max[0]);
        assert!(max[1] <= 10.0 && max[1] > 9.0, "wheel {}", max[1]);
        assert!(steps > 20, "{steps} steps in 10 random rollouts");
    }

    // Reference: PILCO's base/rollout.m: when a step crosses |θ| or |ψ| =
    // π/2 the rollout ends with H = i − 1 — that step is not recorded. A
    // deterministic policy that drives the wheel at full torque topples the
    // unicycle; the recorded states never fall, and the policy's action at
    // the last observation (the same deterministic function) steps into a
    // fallen state. The earlier set-up records that step.
    #[test]
    fn stop_rule_discards_the_step_that_fell() {
        use rand::SeedableRng;
        let mut push = |y: &DVector<f64>| DVector::from_vec(vec![0.0, 50.0 + 0.0 * y[0]]);
        for (u, keeps) in [(sys(), false), (offset_sys(), true)] {
            let mut rng = ChaCha8Rng::seed_from_u64(34);
            let r = crate::sim::rollout(&u, &mut push, 67, &mut rng).unwrap();
            let t = r.steps();
            assert!(r.terminated_early && t < 67 && !u.solved(&r));
            assert_eq!(r.states.nrows(), t + 1);
            assert_eq!(r.observed.nrows(), t + 1);
            assert!((0..t).all(|i| !u.terminated(&r.state(i))));
            assert_eq!(u.terminated(&r.state(t)), keeps);
            if !keeps {
                let y = r.observed.row(t).transpose();
                let next = crate::sim::step(&u, &r.state(t), &push(&y)).unwrap();
                assert!(u.terminated(&next));
            }
            assert_eq!(r.transitions().unwrap().len(), t);
        }
    }

    // Reference: two implementations of PILCO's loss — `pilco_loss` here
    // (the drop of the top written as r_w cos θ + r cos θ cos ψ) and the
    // cost block of `core::cost` (features cos(θ ± ψ), moment matched) at
    // zero variance — agree at states from upright to fallen; the true cost
    // of PILCO's scenario is that loss, and its drop term is the top's
    // height from `top_distance_squared`'s geometry. The earlier set-up's
    // learning cost is the horizontal offset only.
    #[test]
    fn true_cost_is_pilcos_loss_and_the_learning_cost_block_agrees() {
        use crate::core::moments::testing::{random_vector, rng};
        let u = sys();
        let block = u.learning_cost().unwrap().build(10).unwrap();
        let mut r = rng(35);
        for scale in [0.02, 0.3, 1.5] {
            for _ in 0..20 {
                let x = random_vector(&mut r, 10, scale);
                let (a, b) = (block.cost(&x).unwrap(), u.pilco_loss(&x));
                assert!((a - b).abs() < 1e-14, "{a} vs {b}");
                assert_eq!(u.true_cost(&x), b);
            }
        }
        // The vertical drop: the top's height from the same geometry as
        // `top_distance_squared` (whose target is r_w + r above the ground).
        let x = state([0.0, 0.0, 0.4, 0.0, -0.3, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let (rw, rr) = (0.22, 0.81);
        let height = (rw + rr * x[PITCH].cos()) * x[ROLL].cos();
        let horizontal2 =
            (rr * x[PITCH].sin()).powi(2) + ((rw + rr * x[PITCH].cos()) * x[ROLL].sin()).powi(2);
        let dz = height - (rw + rr);
        assert!((u.top_distance_squared(&x) - horizontal2 - dz * dz).abs() < 1e-14);
        let dx = -rr * x[PITCH].sin();
        let dy = (rr + rw) * x[ROLL].sin();
        let q = 4.0 * dz * dz + 0.25 * dx * dx + 0.25 * dy * dy;
        assert!((u.pilco_loss(&x) - (1.0 - (-q).exp())).abs() < 1e-15);
        // Fallen over, PILCO's loss is nearly 1; the offset cost is not.
        let fallen = state([0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(u.pilco_loss(&fallen) > 0.98);
        let offset = offset_sys().learning_cost().unwrap().build(10).unwrap();
        assert!(offset.cost(&fallen).unwrap() < 0.45);
    }

    // Reference: statics — upright at rest with zero torque every force is
    // vertical through the contact point, so ẋ = 0 exactly.
    #[test]
    fn upright_rest_is_an_equilibrium() {
        let u = sys();
        let dx = u.rhs(&DVector::zeros(10), &DVector::zeros(2));
        assert!(dx.norm() < 1e-14, "{dx}");
        // Also at an offset target and a yaw: positions do not matter.
        let x = state([0.3, -0.2, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(u.rhs(&x, &DVector::zeros(2)).norm() < 1e-14);
    }

    // Reference: conservation of mechanical energy (no friction, no input)
    // over 10 s from a tumbling, spinning state that exercises every
    // coupling (gyroscopic wheel and turntable, roll–yaw–pitch); relative
    // drift < 1e-8.
    #[test]
    fn energy_is_conserved_without_input() {
        let u = sys();
        let mut x = state([0.1, 0.2, 0.15, 0.3, -0.1, 0.2, 0.5, -0.3, 6.0, 4.0]);
        let zero = DVector::zeros(2);
        let e0 = u.energy(&x);
        // 10 s, through the fall: the equations stay valid (A is positive
        // definite everywhere), only the floor is ignored.
        for _ in 0..67 {
            x = integrate(&u, &x, &zero, 0.15).unwrap();
        }
        let drift = ((u.energy(&x) - e0) / e0).abs();
        assert!(drift < 1e-8, "relative energy drift {drift:e}");
    }

    // Reference: power balance — with torques, dE/dt = u_w (ψ̇_w − ψ̇) +
    // u_t ψ̇_t (the motors' power; the contact does no work). Central
    // difference of E along the flow, relative error < 1e-6.
    #[test]
    fn energy_changes_at_the_motor_power() {
        let u = sys();
        let x = state([0.0, 0.0, 0.1, 0.0, -0.05, 0.2, -0.4, 0.3, 2.0, -1.5]);
        let torque = DVector::from_vec(vec![3.0, -7.0]);
        let h = 1e-4;
        let mid = integrate(&u, &x, &torque, h).unwrap();
        let end = integrate(&u, &x, &torque, 2.0 * h).unwrap();
        let de = (u.energy(&end) - u.energy(&x)) / (2.0 * h);
        let power =
            torque[1] * (mid[WHEEL_RATE] - mid[PITCH_RATE]) + torque[0] * mid[TURNTABLE_RATE];
        assert!(
            ((de - power) / power).abs() < 1e-6,
            "dE/dt {de} vs power {power}"
        );
    }

    // Reference: an independent planar Lagrangian. With θ = 0 and no roll,
    // yaw or turntable motion the unicycle is a wheeled inverted pendulum in
    // the (a1, a3) plane: coordinates ψ_w (wheel) and ψ (pitch),
    // T = ½(M r² + Cw) ψ̇_w² + K r cos ψ ψ̇_w ψ̇ + ½ (J + Cf + At) ψ̇²,
    // V = g K cos ψ, with M the total mass, K = m_f h_f + m_t h_t,
    // J = m_f h_f² + m_t h_t², generalised forces (u_w, −u_w).
    #[test]
    fn pitch_plane_matches_planar_lagrangian() {
        let u = sys();
        let p = u.params();
        let (r, g) = (p.wheel_radius, p.gravity);
        let m_tot = p.wheel_mass + p.frame_mass + p.turntable_mass;
        let k = p.frame_mass * p.frame_height + p.turntable_mass * p.turntable_height;
        let j =
            p.frame_mass * p.frame_height.powi(2) + p.turntable_mass * p.turntable_height.powi(2);
        for (psi, psi_d, w_d, u_w) in [(0.3, 0.5, 2.0, 4.0), (-0.8, -1.2, 0.3, -20.0)] {
            let x = state([0.0, 0.0, 0.0, 0.0, psi, 0.0, 0.0, psi_d, w_d, 0.0]);
            let dx = u.rhs(&x, &DVector::from_vec(vec![0.0, u_w]));
            // Lagrange: M(q) q̈ + c = Q.
            let m11 = m_tot * r * r + p.wheel_axial_inertia;
            let m12 = k * r * psi.cos();
            let m22 = j + p.frame_inertia_pitch + p.turntable_transverse_inertia;
            let rhs1 = u_w + k * r * psi.sin() * psi_d * psi_d;
            let rhs2 = -u_w + g * k * psi.sin();
            let det = m11 * m22 - m12 * m12;
            let w_dd = (rhs1 * m22 - m12 * rhs2) / det;
            let psi_dd = (m11 * rhs2 - m12 * rhs1) / det;
            assert!((dx[WHEEL_RATE] - w_dd).abs() < 1e-10 * (1.0 + w_dd.abs()));
            assert!((dx[PITCH_RATE] - psi_dd).abs() < 1e-10 * (1.0 + psi_dd.abs()));
            for i in [ROLL_RATE, YAW_RATE, TURNTABLE_RATE] {
                assert!(dx[i].abs() < 1e-12, "state {i}: {}", dx[i]);
            }
            // The contact point moves along the heading: ẋ_c = −r ψ̇_w.
            assert!((dx[XC] + r * w_d).abs() < 1e-15);
        }
    }

    // Reference: an independent hand computation of the sideways fall.
    // At rest with roll θ and ψ = 0 the unicycle starts to rotate about the
    // contact line (a1 through the contact point): θ̈ = g sin θ Σ m_i d_i /
    // Σ (I_i,roll + m_i d_i²), with d_i the heights of the centres above the
    // contact point when upright.
    #[test]
    fn sideways_fall_from_rest() {
        let u = sys();
        let p = u.params();
        let (moment, inertia) = roll_moment_and_inertia(p);
        for theta in [0.05, -0.4, 1.0] {
            let x = state([0.0, 0.0, theta, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
            let dx = u.rhs(&x, &DVector::zeros(2));
            let expected = p.gravity * theta.sin() * moment / inertia;
            assert!((dx[ROLL_RATE] - expected).abs() < 1e-12 * expected.abs().max(1.0));
            for i in [YAW_RATE, PITCH_RATE, WHEEL_RATE, TURNTABLE_RATE] {
                assert!(dx[i].abs() < 1e-12, "state {i}: {}", dx[i]);
            }
        }
    }

    // Reference: the textbook roll moment of a turning wheel (moments about
    // the contact point, by hand). Upright, rolling forward at v = r_w ψ̇_w
    // and yawing at φ̇, the centrifugal forces m_i v φ̇ at heights d_i and the
    // wheel's gyroscopic moment Cw ψ̇_w φ̇ both lean it out of the turn:
    // θ̈ = φ̇ ψ̇_w (r_w Σ m_i d_i + Cw) / Σ (I_i,roll + m_i d_i²) (θ > 0 leans
    // right, so a left turn, φ̇ > 0, gives θ̈ > 0).
    #[test]
    fn turning_wheel_leans_out_of_the_turn() {
        let u = sys();
        let p = u.params();
        let r = p.wheel_radius;
        let (moment, inertia) = roll_moment_and_inertia(p);
        for (phi_d, w_d) in [(0.5, 4.0), (-0.3, 10.0), (0.2, -6.0)] {
            let x = state([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, phi_d, 0.0, w_d, 0.0]);
            let dx = u.rhs(&x, &DVector::zeros(2));
            let expected = phi_d * w_d * (r * moment + p.wheel_axial_inertia) / inertia;
            assert!(
                (dx[ROLL_RATE] - expected).abs() < 1e-12 * expected.abs(),
                "θ̈ {} vs {expected}",
                dx[ROLL_RATE]
            );
        }
    }

    // Reference: left–right mirror symmetry. Reflecting through the wheel
    // plane maps (x_c, y_c, θ, φ, ψ) → (x_c, −y_c, −θ, −φ, ψ), the rates
    // likewise with ψ̇_w → ψ̇_w and ψ̇_t → −ψ̇_t, and the torques
    // (u_t, u_w) → (−u_t, u_w); the derivative must map the same way.
    #[test]
    fn mirror_symmetry() {
        let u = sys();
        let sign =
            DVector::from_column_slice(&[1.0, -1.0, -1.0, -1.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0]);
        let x = state([0.3, -0.2, 0.12, 0.4, -0.25, 0.3, -0.6, 0.45, 3.0, -2.0]);
        let torque = DVector::from_vec(vec![2.0, -9.0]);
        let xm = x.component_mul(&sign);
        let tm = DVector::from_vec(vec![-torque[0], torque[1]]);
        let f = u.rhs(&x, &torque);
        let fm = u.rhs(&xm, &tm);
        let diff = (fm - f.component_mul(&sign)).norm();
        assert!(diff < 1e-12 * f.norm(), "mirror mismatch {diff:e}");
        // The roll dynamics are not trivially symmetric: it does move.
        assert!(f[ROLL_RATE].abs() > 1e-3);
    }

    // Reference: the mass matrix of a mechanical system is symmetric
    // positive definite (kinetic energy ½ ṡᵀ A ṡ > 0), and ½ ṡᵀ A ṡ equals
    // the kinetic energy computed directly from the bodies' velocities.
    #[test]
    fn mass_matrix_is_spd_and_gives_kinetic_energy() {
        let u = sys();
        let x = state([0.0, 0.0, 0.3, 0.0, -0.6, 0.4, 0.7, -0.2, 1.5, 2.5]);
        let s = speeds(&x);
        let (a, _) = u.mass_matrix_system(x[ROLL], x[PITCH], &s, [0.0, 0.0]);
        assert!((a - a.transpose()).norm() < 1e-12);
        assert!(a.cholesky().is_some());
        let sv = SVector::<f64, NS>::from(s);
        let kinetic = 0.5 * sv.dot(&(a * sv));
        let rest = state([0.0, 0.0, 0.3, 0.0, -0.6, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let direct = u.energy(&x) - u.energy(&rest);
        assert!((kinetic - direct).abs() < 1e-12 * direct);
    }

    // Reference: the contact kinematics ẋ = r cos φ ψ̇_w, ẏ = r sin φ ψ̇_w
    // (SYSTEMS.md) integrated in world coordinates and mapped through
    // (x_c, y_c) = −R(φ)ᵀ (x, y) must agree with the integrated x_c, y_c.
    #[test]
    fn target_coordinates_follow_the_contact_point() {
        let u = sys();
        // Start upright, rolling forward while yawing slowly (turntable
        // torque turns the unicycle).
        let mut x = state([0.5, -0.3, 0.0, 0.2, 0.0, 0.0, 0.3, 0.0, 2.0, 0.0]);
        // World contact position from the inverse map (x, y) = −R(φ) (x_c, y_c).
        let world = |x: &DVector<f64>| {
            let (s, c) = x[YAW].sin_cos();
            (-(c * x[XC] - s * x[YC]), -(s * x[XC] + c * x[YC]))
        };
        let (mut px, mut py) = world(&x);
        let zero = DVector::zeros(2);
        // Integrate the world kinematics alongside with the trapezoidal rule
        // on a fine grid.
        let h = 0.001;
        for _ in 0..200 {
            let next = integrate(&u, &x, &zero, h).unwrap();
            let r = u.params().wheel_radius;
            let vx = |y: &DVector<f64>| r * y[YAW].cos() * y[WHEEL_RATE];
            let vy = |y: &DVector<f64>| r * y[YAW].sin() * y[WHEEL_RATE];
            px += 0.5 * h * (vx(&x) + vx(&next));
            py += 0.5 * h * (vy(&x) + vy(&next));
            x = next;
        }
        let (qx, qy) = world(&x);
        assert!(
            (px - qx).abs() < 1e-6 && (py - qy).abs() < 1e-6,
            "{px},{py} vs {qx},{qy}"
        );
    }

    // Reference: the earlier set-up's cost geometry — upright over the
    // target is 0; upright 1 m from the target is 1 − e^(−1/2); fallen flat
    // sideways the top is at distance sqrt((r_w + r)² + (r_w + r)²).
    #[test]
    fn cost_limits() {
        let u = offset_sys();
        assert!(u.true_cost(&DVector::zeros(10)).abs() < 1e-15);
        let x = state([1.0, 0.0, 0.0, 0.7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!((u.true_cost(&x) - (1.0 - (-0.5f64).exp())).abs() < 1e-14);
        let flat = state([
            0.0,
            0.0,
            std::f64::consts::FRAC_PI_2,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ]);
        let h: f64 = 0.22 + 0.81;
        assert!((u.top_distance_squared(&flat) - 2.0 * h * h).abs() < 1e-12);
    }

    // Reference: the `solved` and `terminated` definitions on constructed
    // trajectories.
    #[test]
    fn solved_and_terminated_on_constructed_trajectories() {
        let u = sys();
        let make = |n: usize, roll: f64, pitch: f64, early: bool| Rollout {
            states: DMatrix::from_fn(n + 1, 10, |_, j| match j {
                ROLL => roll,
                PITCH => pitch,
                _ => 0.0,
            }),
            observed: DMatrix::zeros(n + 1, 10),
            actions: DMatrix::zeros(n, 2),
            costs: vec![0.0; n + 1],
            terminated_early: early,
            dt: 0.15,
        };
        assert!(u.solved(&make(67, 0.1, -0.2, false)));
        assert!(!u.solved(&make(60, 0.1, -0.2, false))); // 9 s only
        assert!(!u.solved(&make(67, 0.31, 0.0, false)));
        assert!(!u.solved(&make(67, 0.0, -0.31, false)));
        assert!(!u.solved(&make(67, 0.0, 0.0, true)));
        assert!(u.terminated(&state([0.0, 0.0, 1.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])));
        assert!(u.terminated(&state([0.0, 0.0, 0.0, 0.0, -1.6, 0.0, 0.0, 0.0, 0.0, 0.0])));
        assert!(!u.terminated(&state([0.0, 0.0, 1.5, 9.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0])));
    }

    /// An independent model for [`matches_constrained_lagrangian`]: 7
    /// coordinates q = [x, y, φ, θ, ψ, ψ_w, ψ_t], orientations as products of
    /// elementary rotation matrices, kinetic energy ½ q̇ᵀ M(q) q̇ from the
    /// bodies' position and rotation Jacobians, and the rolling constraint
    /// imposed by Lagrange multipliers.
    mod reference {
        use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

        use super::UnicycleParams;

        /// (mass, height of the centre above the axle, rotation factors
        /// (coordinate, axis), principal inertias in body axes).
        type BodySpec<'a> = (f64, f64, &'a [(usize, usize)], Vector3<f64>);

        fn rot(axis: usize, a: f64) -> Matrix3<f64> {
            let (s, c) = a.sin_cos();
            match axis {
                0 => Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c),
                1 => Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c),
                _ => Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0),
            }
        }

        fn generator(axis: usize) -> Matrix3<f64> {
            let mut e = Vector3::zeros();
            e[axis] = 1.0;
            e.cross_matrix()
        }

        /// R = Π_j rot(axis_j, q[idx_j]) and its 7 partial derivatives.
        fn chain(q: &[f64; 7], factors: &[(usize, usize)]) -> (Matrix3<f64>, Vec<Matrix3<f64>>) {
            let r = factors
                .iter()
                .fold(Matrix3::identity(), |acc, &(i, ax)| acc * rot(ax, q[i]));
            let mut d = vec![Matrix3::zeros(); 7];
            for (j, &(i, ax)) in factors.iter().enumerate() {
                let pre = factors[..j]
                    .iter()
                    .fold(Matrix3::<f64>::identity(), |acc, &(k, a)| {
                        acc * rot(a, q[k])
                    });
                let post = factors[j + 1..]
                    .iter()
                    .fold(Matrix3::<f64>::identity(), |acc, &(k, a)| {
                        acc * rot(a, q[k])
                    });
                d[i] += pre * rot(ax, q[i]) * generator(ax) * post;
            }
            (r, d)
        }

        fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
            Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)])
        }

        /// M(q) (7 × 7) and the gradient of the potential (7).
        pub fn mass_and_gravity(p: &UnicycleParams, q: &[f64; 7]) -> (DMatrix<f64>, DVector<f64>) {
            const PHI: usize = 2;
            const THETA: usize = 3;
            const PSI: usize = 4;
            const WHEEL: usize = 5;
            const TURN: usize = 6;
            let base = [(PHI, 2), (THETA, 0)];
            let (_, drb) = chain(q, &base);
            let wheel = [(PHI, 2), (THETA, 0), (WHEEL, 1)];
            let frame = [(PHI, 2), (THETA, 0), (PSI, 1)];
            let turn = [(PHI, 2), (THETA, 0), (PSI, 1), (TURN, 2)];
            let (_, drf) = chain(q, &frame);
            let e3 = Vector3::new(0.0, 0.0, 1.0);
            // Position Jacobians: P = (x, y, 0), W = P + r R_B e3,
            // centre = W + h R_frame e3.
            let jac_pos = |h: f64| -> Vec<Vector3<f64>> {
                (0..7)
                    .map(|k| {
                        let mut v = drb[k] * e3 * p.wheel_radius + drf[k] * e3 * h;
                        if k < 2 {
                            v[k] += 1.0;
                        }
                        v
                    })
                    .collect()
            };
            let bodies: [BodySpec; 3] = [
                (
                    p.wheel_mass,
                    0.0,
                    &wheel,
                    Vector3::new(
                        p.wheel_transverse_inertia,
                        p.wheel_axial_inertia,
                        p.wheel_transverse_inertia,
                    ),
                ),
                (
                    p.frame_mass,
                    p.frame_height,
                    &frame,
                    Vector3::new(
                        p.frame_inertia_roll,
                        p.frame_inertia_pitch,
                        p.frame_inertia_yaw,
                    ),
                ),
                (
                    p.turntable_mass,
                    p.turntable_height,
                    &turn,
                    Vector3::new(
                        p.turntable_transverse_inertia,
                        p.turntable_transverse_inertia,
                        p.turntable_axial_inertia,
                    ),
                ),
            ];
            let mut m = DMatrix::zeros(7, 7);
            let mut dv = DVector::zeros(7);
            for (mass, h, factors, inertia) in bodies {
                let jp = jac_pos(h);
                let (r, dr) = chain(q, factors);
                // Body-frame angular velocity per unit q̇_k: vee(Rᵀ ∂R/∂q_k).
                let jw: Vec<Vector3<f64>> = dr.iter().map(|d| vee(&(r.transpose() * d))).collect();
                let i_body = Matrix3::from_diagonal(&inertia);
                for a in 0..7 {
                    for b in 0..7 {
                        m[(a, b)] += mass * jp[a].dot(&jp[b]) + jw[a].dot(&(i_body * jw[b]));
                    }
                    dv[a] += mass * p.gravity * jp[a][2];
                }
            }
            (m, dv)
        }

        /// q̈ (7) from Lagrange's equations with the rolling constraint
        /// ẋ = r cos φ ψ̇_w, ẏ = r sin φ ψ̇_w (multipliers), torques [u_t, u_w].
        pub fn accelerations(
            p: &UnicycleParams,
            q: &[f64; 7],
            qd: &[f64; 7],
            u: [f64; 2],
        ) -> DVector<f64> {
            let qdv = DVector::from_column_slice(qd);
            let (m, dv) = mass_and_gravity(p, q);
            // ∂M/∂q_k by central differences (M itself is exact).
            let h = 1e-5;
            let dm: Vec<DMatrix<f64>> = (0..7)
                .map(|k| {
                    let (mut qp, mut qm) = (*q, *q);
                    qp[k] += h;
                    qm[k] -= h;
                    (mass_and_gravity(p, &qp).0 - mass_and_gravity(p, &qm).0) / (2.0 * h)
                })
                .collect();
            let mut f = DVector::from_column_slice(&[0.0, 0.0, 0.0, 0.0, -u[1], u[1], u[0]]);
            f -= dv;
            for k in 0..7 {
                // −Ṁ q̇ + ∂T/∂q.
                f -= &dm[k] * &qdv * qd[k];
                f[k] += 0.5 * qdv.dot(&(&dm[k] * &qdv));
            }
            let (s, c) = q[2].sin_cos();
            let r = p.wheel_radius;
            let mut jc = DMatrix::zeros(2, 7);
            jc[(0, 0)] = 1.0;
            jc[(0, 5)] = -r * c;
            jc[(1, 1)] = 1.0;
            jc[(1, 5)] = -r * s;
            // d/dt (J_c) q̇.
            let jcd_qd = [r * s * qd[2] * qd[5], -r * c * qd[2] * qd[5]];
            let mut kkt = DMatrix::zeros(9, 9);
            kkt.view_mut((0, 0), (7, 7)).copy_from(&m);
            kkt.view_mut((0, 7), (7, 2)).copy_from(&(-jc.transpose()));
            kkt.view_mut((7, 0), (2, 7)).copy_from(&jc);
            let mut rhs = DVector::zeros(9);
            rhs.rows_mut(0, 7).copy_from(&f);
            rhs[7] = -jcd_qd[0];
            rhs[8] = -jcd_qd[1];
            kkt.lu()
                .solve(&rhs)
                .expect("KKT system is regular")
                .rows(0, 7)
                .into_owned()
        }
    }

    // Reference: an independent derivation (`reference` above: explicit
    // rotation matrices, Lagrange's equations in 7 coordinates with the
    // rolling constraint by multipliers, ∂M/∂q by central differences) at
    // generic states with torques; all five accelerations agree to 1e-7
    // relative.
    #[test]
    fn matches_constrained_lagrangian() {
        let u = sys();
        let cases = [
            (
                [0.3, -0.2, 0.12, 0.4, -0.25, 0.3, -0.6, 0.45, 3.0, -2.0],
                [2.0, -9.0],
            ),
            (
                [-1.0, 0.5, -0.7, 2.0, 0.9, -1.1, 0.8, 0.2, -5.0, 7.0],
                [-10.0, 30.0],
            ),
            (
                [0.0, 0.0, 0.05, 0.0, 0.02, 0.1, 0.0, -0.1, 0.5, 0.0],
                [0.0, 0.0],
            ),
        ];
        for (xs, torque) in cases {
            let x = state(xs);
            let dx = u.rhs(&x, &DVector::from_column_slice(&torque));
            // World contact point from (x_c, y_c) = −R(φ)ᵀ (x, y).
            let (s, c) = x[YAW].sin_cos();
            let px = -(c * x[XC] - s * x[YC]);
            let py = -(s * x[XC] + c * x[YC]);
            let q = [px, py, x[YAW], x[ROLL], x[PITCH], 0.4, -1.3];
            let r = u.params().wheel_radius;
            let qd = [
                r * c * x[WHEEL_RATE],
                r * s * x[WHEEL_RATE],
                x[YAW_RATE],
                x[ROLL_RATE],
                x[PITCH_RATE],
                x[WHEEL_RATE],
                x[TURNTABLE_RATE],
            ];
            let qdd = reference::accelerations(u.params(), &q, &qd, torque);
            let ours = [
                (dx[YAW_RATE], qdd[2]),
                (dx[ROLL_RATE], qdd[3]),
                (dx[PITCH_RATE], qdd[4]),
                (dx[WHEEL_RATE], qdd[5]),
                (dx[TURNTABLE_RATE], qdd[6]),
            ];
            for (i, (a, b)) in ours.iter().enumerate() {
                assert!(
                    (a - b).abs() < 1e-7 * (1.0 + b.abs()),
                    "case {xs:?}, speed {i}: Kane {a} vs Lagrange {b}"
                );
            }
        }
    }
}
