//! Immediate costs c(x) of a state, as Gaussian-input blocks (MATH.md §5,
//! PILCO `loss/lossSat.m`, `loss/lossQuad.m`, `scenarios/cartPole/loss_cp.m`).
//!
//! A [`Cost`] is a [`GaussianBlock`] from the state x ~ N(μ, Σ) (D) to the
//! scalar c (E = 1): mean E[c], covariance Var[c] (1 × 1) and
//! C = Σ⁻¹ cov(x, c) (D × 1), with all input Jacobians. It is built from a
//! [`CostSpec`], the plain description that the API layer parses from user
//! JSON and the simulated systems supply.
//!
//! # Angles
//!
//! Angles are compared through (sin θ, cos θ), as PILCO's scenario losses do:
//! the saturating cost acts on y = L g(x) with g(x) = [x; sin θ_1, cos θ_1, …]
//! (D + 2K) and target y* = L g(x*). So θ and θ + 2π cost the same, and a
//! different angle convention is just a different target state. L can
//! compute geometric quantities such as a pole tip's position (cart-pole:
//! (x_c + l sin θ, −l cos θ)), or defaults to the non-angle states and the
//! sin/cos features. The moments follow `loss_cp.m`: the joint Gaussian over
//! g is moment matched (MATH.md §3a, exact first and second moments), then
//! the saturating cost's moments on that Gaussian are exact.
//!
//! # The unicycle
//!
//! [`CostSpec::Unicycle`] is PILCO's own unicycle loss
//! (`scenarios/unicycle/loss_unicycle.m`, SYSTEMS.md): the same saturating
//! construction on the sines and cosines of θ, θ + ψ, ψ − θ and ψ (a linear
//! map of the state first, x ↦ [x; θ + ψ; ψ − θ]), so that the top's
//! vertical drop r_w cos θ + (r/2)(cos(θ + ψ) + cos(ψ − θ)) − (r_w + r) is a
//! linear function of the features.

use nalgebra::{DMatrix, DVector};

use super::CoreError;
use super::moments::compose::{Augment, Chain};
use super::moments::linear::LinearMap;
use super::moments::trig::{Harmonic, TrigFeatures, TrigPoly, TrigSeries};
use super::moments::{GaussianBlock, InputJacobians, Moments, Pullback, check_input};

/// What a cost is, as a user or a system describes it.
#[derive(Debug, Clone, PartialEq)]
pub enum CostSpec {
    /// c = 1 − exp(−½ (y − y*)ᵀ Q (y − y*) / width²), y = L g(x),
    /// y* = L g(target), g(x) = [x; sin θ_j, cos θ_j for j in `angles`]
    /// (PILCO `lossSat.m` on the trig-augmented state, as in `loss_cp.m`).
    Saturating {
        /// Target state x* (D); its angles set the target of sin/cos.
        target: DVector<f64>,
        /// Width of the cost (> 0): distance at which c ≈ 0.39.
        width: f64,
        /// Indices of the states that are angles (distinct, < D).
        angles: Vec<usize>,
        /// L (Y × (D + 2K)) over g(x); its columns at raw angle states must be
        /// zero (otherwise θ + 2π would cost differently). `None`: the
        /// non-angle states followed by every sin/cos feature (Y = D + K).
        map: Option<DMatrix<f64>>,
        /// Q (Y × Y), symmetric positive semi-definite. `None`: identity.
        weights: Option<DMatrix<f64>>,
    },
    /// c = (x − x*)ᵀ W (x − x*) on the raw state (PILCO `lossQuad.m`),
    /// W (D × D) symmetric positive semi-definite.
    Quadratic {
        target: DVector<f64>,
        weights: DMatrix<f64>,
    },
    /// The pendulum cost c = (1 − cos(θ − θ*))/2, θ* the upright angle:
    /// the squared tip distance from upright normalised to [0, 1]. The
    /// paper's convention (θ = 0 hanging down) has θ* = π, where this is
    /// (1 + cos θ)/2 ([`Self::pendulum`]); a plant with θ = 0 upright has
    /// θ* = 0.
    Pendulum {
        /// Index of θ in the state.
        angle: usize,
        /// θ*, the upright angle (finite).
        upright: f64,
    },
    /// PILCO's unicycle loss ([`UnicycleLoss`]).
    Unicycle(UnicycleLoss),
}

/// PILCO's unicycle loss (`scenarios/unicycle/loss_unicycle.m`,
/// SYSTEMS.md): c = 1 − exp(−½ eᵀ W e / width²) with
///
///     ½ eᵀ W e = 4 dz² + ¼ dx² + ¼ dy² + ½ (φ / (4π))²,
///     dz = r_w cos θ + (r/2)(cos(θ + ψ) + cos(ψ − θ)) − (r_w + r),
///     dx = x_c − r sin ψ,     dy = y_c + (r + r_w) sin θ,
///
/// where θ is the roll, ψ the pitch, φ the yaw, (x_c, y_c) the target in
/// the unicycle's frame, r_w the wheel radius and r the frame (rod) length:
/// dz is the drop of the top below its upright height (r/2 (cos(θ + ψ) +
/// cos(ψ − θ)) = r cos θ cos ψ) and weighs 16 times the horizontal offsets
/// (dx, dy) of the top from the target. Roll sign: θ > 0 tilts the top
/// towards −y_c, the convention of the built-in unicycle (`src/sim/unicycle.rs`); PILCO's file,
/// whose roll has the opposite sign, writes dy = y_c − (r + r_w) sin θ.
/// The yaw enters raw (it is not compared modulo 2π).
#[derive(Debug, Clone, PartialEq)]
pub struct UnicycleLoss {
    /// Index of x_c in the state.
    pub x_c: usize,
    /// Index of y_c.
    pub y_c: usize,
    /// Index of the roll θ.
    pub roll: usize,
    /// Index of the yaw φ.
    pub yaw: usize,
    /// Index of the pitch ψ.
    pub pitch: usize,
    /// r_w (m); PILCO's loss uses 0.22.
    pub wheel_radius: f64,
    /// r (m); PILCO: 0.81.
    pub rod_length: f64,
    /// The width of the saturating cost (PILCO: 1).
    pub width: f64,
}

impl CostSpec {
    /// The paper's pendulum cost (1 + cos θ)/2 on state `angle` (upright
    /// θ* = π).
    pub fn pendulum(angle: usize) -> Self {
        CostSpec::Pendulum {
            angle,
            upright: std::f64::consts::PI,
        }
    }

    /// The saturating cost with per-state weights (PILCO `lossSat.m`'s W,
    /// over the state as it is): c = 1 − exp(−½ Σ_ij W_ij δ_i δ_j / width²)
    /// with δ_i = x_i − x*_i for a non-angle state and, for an angle, its
    /// chord (sin θ − sin θ*, cos θ − cos θ*), whose squared length
    /// 2 − 2 cos(θ − θ*) ≈ (θ − θ*)² near the target and is 2π-periodic.
    /// `weights` is D × D, symmetric positive semi-definite; an angle's
    /// weight must sit on the diagonal (its off-diagonal entries 0), and a
    /// zero weight leaves a state out, so W = diag(0, 1) is a cost on the
    /// second state alone. Becomes [`CostSpec::Saturating`] with its default
    /// map and Q in that map's layout.
    pub fn saturating_with_state_weights(
        target: DVector<f64>,
        width: f64,
        angles: Vec<usize>,
        weights: &DMatrix<f64>,
    ) -> Result<Self, CoreError> {
        let d = target.len();
        if weights.shape() != (d, d) {
            return Err(CoreError::InvalidSpec(format!(
                "cost weights must be {d} x {d} (one row and column per state), got {} x {}",
                weights.nrows(),
                weights.ncols()
            )));
        }
        if let Some(&bad) = angles.iter().find(|&&i| i >= d) {
            return Err(CoreError::InvalidSpec(format!(
                "angle index {bad} out of range for {d} states"
            )));
        }
        for &a in &angles {
            for k in (0..d).filter(|&k| k != a) {
                if weights[(a, k)] != 0.0 || weights[(k, a)] != 0.0 {
                    return Err(CoreError::InvalidSpec(format!(
                        "cost weights [{a}][{k}]: state {a} is an angle, whose weight applies to its (sin, cos) chord and must be on the diagonal"
                    )));
                }
            }
        }
        psd_weights("cost weights", weights, d)?;
        // The default map's layout: non-angle states, then (sin, cos) per
        // angle in the given order.
        let keep: Vec<usize> = (0..d).filter(|i| !angles.contains(i)).collect();
        let y = keep.len() + 2 * angles.len();
        let mut q = DMatrix::zeros(y, y);
        for (r, &i) in keep.iter().enumerate() {
            for (c, &k) in keep.iter().enumerate() {
                q[(r, c)] = weights[(i, k)];
            }
        }
        for (j, &a) in angles.iter().enumerate() {
            let at = keep.len() + 2 * j;
            q[(at, at)] = weights[(a, a)];
            q[(at + 1, at + 1)] = weights[(a, a)];
        }
        Ok(CostSpec::Saturating {
            target,
            width,
            angles,
            map: None,
            weights: Some(q),
        })
    }

    /// The saturating cost on the tip of a pole of length `length` whose
    /// angle θ (index `angle`, 0 hanging down) is measured from the downward
    /// vertical, with an optional horizontal base position (index
    /// `base`, e.g. a cart): tip = (x_base + l sin θ, −l cos θ), compared with
    /// the tip at `target` (PILCO `loss_cp.m`'s tip distance; the sign of the
    /// horizontal term only mirrors the picture and leaves the cost unchanged
    /// for a target with sin θ* = 0, such as upright).
    pub fn pole_tip(
        target: DVector<f64>,
        width: f64,
        angle: usize,
        base: Option<usize>,
        length: f64,
    ) -> Result<Self, CoreError> {
        let d = target.len();
        if let Some(b) = base.filter(|&b| b >= d || b == angle) {
            return Err(CoreError::InvalidSpec(format!(
                "pole base index {b} must be a non-angle state below {d}"
            )));
        }
        if !(length.is_finite() && length > 0.0) {
            return Err(CoreError::InvalidSpec(format!(
                "pole length {length} must be finite and positive"
            )));
        }
        let mut map = DMatrix::zeros(2, d + 2);
        if let Some(b) = base {
            map[(0, b)] = 1.0;
        }
        map[(0, d)] = length;
        map[(1, d + 1)] = -length;
        Ok(CostSpec::Saturating {
            target,
            width,
            angles: vec![angle],
            map: Some(map),
            weights: None,
        })
    }

    /// Validates the specification against the state dimension and builds
    /// the cost block.
    pub fn build(&self, state_dim: usize) -> Result<Cost, CoreError> {
        let kind = match self {
            CostSpec::Saturating {
                target,
                width,
                angles,
                map,
                weights,
            } => Kind::Saturating(Box::new(SaturatingCost::new(
                state_dim,
                target,
                *width,
                angles,
                map.as_ref(),
                weights.as_ref(),
            )?)),
            CostSpec::Quadratic { target, weights } => {
                Kind::Quadratic(QuadraticCost::new(state_dim, target, weights)?)
            }
            CostSpec::Pendulum { angle, upright } => {
                if *angle >= state_dim {
                    return Err(CoreError::InvalidSpec(format!(
                        "pendulum cost angle index {angle} out of range for {state_dim} states"
                    )));
                }
                if !upright.is_finite() {
                    return Err(CoreError::InvalidSpec(format!(
                        "pendulum cost upright angle must be finite, got {upright}"
                    )));
                }
                // (1 − cos(θ − θ*))/2 = ½ − ½ cos θ* cos θ − ½ sin θ* sin θ;
                // at θ* = π exactly the paper's (1 + cos θ)/2 (no 1e-17
                // sine residue).
                let (s, c) = if *upright == std::f64::consts::PI {
                    (0.0, -1.0)
                } else {
                    upright.sin_cos()
                };
                Kind::Pendulum(TrigPoly::new(
                    state_dim,
                    vec![TrigSeries {
                        index: *angle,
                        harmonics: vec![
                            Harmonic {
                                n: 0.0,
                                a: 0.0,
                                b: 0.5,
                            },
                            Harmonic {
                                n: 1.0,
                                a: -0.5 * s,
                                b: -0.5 * c,
                            },
                        ],
                    }],
                )?)
            }
            CostSpec::Unicycle(loss) => {
                Kind::Unicycle(Box::new(UnicycleCost::new(state_dim, loss)?))
            }
        };
        Ok(Cost {
            state_dim,
            spec: self.clone(),
            kind,
        })
    }
}

/// A built cost: a [`GaussianBlock`] from x (D) to c (1), and the
/// deterministic c(x) for scoring true states.
#[derive(Debug, Clone, PartialEq)]
pub struct Cost {
    state_dim: usize,
    spec: CostSpec,
    kind: Kind,
}

#[derive(Debug, Clone, PartialEq)]
enum Kind {
    Saturating(Box<SaturatingCost>),
    Quadratic(QuadraticCost),
    Pendulum(TrigPoly),
    Unicycle(Box<UnicycleCost>),
}

impl Cost {
    /// The specification it was built from.
    pub fn spec(&self) -> &CostSpec {
        &self.spec
    }

    /// c(x) at a known state x (D).
    pub fn cost(&self, x: &DVector<f64>) -> Result<f64, CoreError> {
        if x.len() != self.state_dim {
            return Err(CoreError::DimensionMismatch {
                what: "state",
                expected: self.state_dim,
                got: x.len(),
            });
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite { what: "state" });
        }
        Ok(match &self.kind {
            Kind::Saturating(c) => c.eval(x),
            Kind::Quadratic(c) => c.eval(x),
            Kind::Pendulum(p) => p.eval(x)[0],
            Kind::Unicycle(c) => c.eval(x),
        })
    }

    fn block(&self) -> &dyn GaussianBlock {
        match &self.kind {
            Kind::Saturating(c) => &c.block,
            Kind::Quadratic(c) => c,
            Kind::Pendulum(p) => p,
            Kind::Unicycle(c) => &c.block,
        }
    }
}

impl GaussianBlock for Cost {
    fn input_dim(&self) -> usize {
        self.state_dim
    }
    fn output_dim(&self) -> usize {
        1
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        self.block().moments(m, s)
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        self.block().moments_with_jacobians(m, s)
    }
    fn moments_with_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, Pullback), CoreError> {
        self.block().moments_with_pullback(m, s)
    }
}

fn check_finite(what: &'static str, v: &[f64]) -> Result<(), CoreError> {
    if v.iter().any(|x| !x.is_finite()) {
        return Err(CoreError::NonFinite { what });
    }
    Ok(())
}

/// Symmetrises a square weight matrix and checks it is positive
/// semi-definite (eigenvalues ≥ −1e-10 · max(1, ‖W‖)).
fn psd_weights(what: &str, w: &DMatrix<f64>, n: usize) -> Result<DMatrix<f64>, CoreError> {
    if w.nrows() != n || w.ncols() != n {
        return Err(CoreError::InvalidSpec(format!(
            "{what} must be {n} × {n}, got {} × {}",
            w.nrows(),
            w.ncols()
        )));
    }
    check_finite("cost weights", w.as_slice())?;
    let sym = (w + w.transpose()) * 0.5;
    let ev = sym.clone().symmetric_eigenvalues();
    let scale = ev.amax().max(1.0);
    if ev.min() < -1e-10 * scale {
        return Err(CoreError::InvalidSpec(format!(
            "{what} must be positive semi-definite (smallest eigenvalue {:e})",
            ev.min()
        )));
    }
    Ok(sym)
}

/// The saturating cost 1 − exp(−½ yᵀ W y) at a Gaussian y ~ N(μ, Σ) (Y),
/// W symmetric PSD (PILCO `lossSat.m`, MATH.md §5). With
/// G(W) = E[exp(−½ yᵀWy)] = |I + ΣW|^(−½) exp(−½ μᵀ Ψ μ), Ψ = W(I + ΣW)⁻¹
/// (symmetric), v = Ψ μ:
///
/// - E[c] = 1 − G(W), Var[c] = G(2W) − G(W)² (E[exp(−yᵀWy)] = G(2W));
/// - C = ∂E[c]/∂μ = G v (Stein's lemma);
/// - ∂G/∂μ = −G v, ∂G/∂Σ = ½ G (v vᵀ − Ψ), ∂²G/∂μ² = G (v vᵀ − Ψ),
///   ∂(∂G/∂μ)_r/∂Σ_pq = −½ G (v_p v_q − Ψ_pq) v_r + G Ψ_rp v_q
///   (from dΨ = −Ψ dΣ Ψ and d log|I + ΣW| = tr(Ψ dΣ)).
#[derive(Debug, Clone, PartialEq)]
struct SaturatingGaussian {
    w: DMatrix<f64>,
}

/// G(W) with Ψ and v at N(μ, Σ).
struct Overlap {
    g: f64,
    psi: DMatrix<f64>,
    v: DVector<f64>,
}

fn overlap(
    w: &DMatrix<f64>,
    mu: &DVector<f64>,
    sigma: &DMatrix<f64>,
) -> Result<Overlap, CoreError> {
    let y = mu.len();
    // Ψ = W (I + ΣW)⁻¹ = (I + WΣ)⁻¹ W.
    let a = DMatrix::identity(y, y) + w * sigma;
    let lu = a.lu();
    let det = lu.determinant();
    let not_pd = || CoreError::NotPositiveDefinite {
        what: "I + ΣW of the saturating cost",
        max_jitter: 0.0,
    };
    if !(det.is_finite() && det > 0.0) {
        return Err(not_pd());
    }
    let psi = lu.solve(w).ok_or_else(not_pd)?;
    let psi = (&psi + psi.transpose()) * 0.5;
    let v = &psi * mu;
    let g = det.powf(-0.5) * (-0.5 * mu.dot(&v)).exp();
    Ok(Overlap { g, psi, v })
}

impl SaturatingGaussian {
    fn compute(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        jac: Option<&mut InputJacobians>,
    ) -> Result<Moments, CoreError> {
        let y = self.w.nrows();
        check_input(y, m, s)?;
        let o1 = overlap(&self.w, m, s)?;
        let o2 = overlap(&(&self.w * 2.0), m, s)?;
        let (g1, g2) = (o1.g, o2.g);
        let mean = DVector::from_element(1, 1.0 - g1);
        let cov = DMatrix::from_element(1, 1, g2 - g1 * g1);
        let io = DMatrix::from_column_slice(y, 1, (&o1.v * g1).as_slice());
        if let Some(j) = jac {
            let (v1, v2, p1, p2) = (&o1.v, &o2.v, &o1.psi, &o2.psi);
            for p in 0..y {
                j.dmean_dm[(0, p)] = g1 * v1[p];
                j.dcov_dm[(0, p)] = -g2 * v2[p] + 2.0 * g1 * g1 * v1[p];
                for r in 0..y {
                    j.dio_dm[(r, p)] = g1 * (p1[(r, p)] - v1[r] * v1[p]);
                }
                for q in 0..y {
                    let col = p + y * q;
                    let h1 = 0.5 * (v1[p] * v1[q] - p1[(p, q)]); // ∂ log G₁/∂Σ_pq
                    let h2 = 0.5 * (v2[p] * v2[q] - p2[(p, q)]);
                    j.dmean_ds[(0, col)] = -g1 * h1;
                    j.dcov_ds[(0, col)] = g2 * h2 - 2.0 * g1 * g1 * h1;
                    for r in 0..y {
                        j.dio_ds[(r, col)] = g1 * (h1 * v1[r] - p1[(r, p)] * v1[q]);
                    }
                }
            }
        }
        Ok(Moments { mean, cov, io })
    }
}

/// [`GaussianBlock`] for a scalar cost on `w.nrows()` inputs whose
/// `compute(m, s, jacobians)` gives the moments and, when asked, fills the
/// Jacobians (the saturating and the quadratic cost).
macro_rules! scalar_cost_block {
    ($($t:ty),*) => {$(
        impl GaussianBlock for $t {
            fn input_dim(&self) -> usize {
                self.w.nrows()
            }
            fn output_dim(&self) -> usize {
                1
            }
            fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
                self.compute(m, s, None)
            }
            fn moments_with_jacobians(
                &self,
                m: &DVector<f64>,
                s: &DMatrix<f64>,
            ) -> Result<(Moments, InputJacobians), CoreError> {
                let mut j = InputJacobians::zeros(self.w.nrows(), 1);
                let mo = self.compute(m, s, Some(&mut j))?;
                Ok((mo, j))
            }
        }
    )*};
}

scalar_cost_block!(SaturatingGaussian, QuadraticCost);

/// The angle-aware saturating cost: [x; trig] (moment matched) → y − y* =
/// L g − L g(x*) (linear) → 1 − exp(−½ (y − y*)ᵀ W (y − y*)) (exact on the
/// Gaussian), chained with all Jacobians by [`Chain`].
#[derive(Debug, Clone, PartialEq)]
struct SaturatingCost {
    trig: TrigFeatures,
    map: LinearMap,
    block: SaturatingBlock,
}

impl SaturatingCost {
    fn new(
        d: usize,
        target: &DVector<f64>,
        width: f64,
        angles: &[usize],
        map: Option<&DMatrix<f64>>,
        weights: Option<&DMatrix<f64>>,
    ) -> Result<Self, CoreError> {
        if target.len() != d {
            return Err(CoreError::DimensionMismatch {
                what: "cost target",
                expected: d,
                got: target.len(),
            });
        }
        check_finite("cost target", target.as_slice())?;
        if !(width.is_finite() && width > 0.0) {
            return Err(CoreError::InvalidSpec(format!(
                "cost width {width} must be finite and positive"
            )));
        }
        if let Some(&bad) = angles.iter().find(|&&i| i >= d) {
            return Err(CoreError::InvalidSpec(format!(
                "angle index {bad} out of range for {d} states"
            )));
        }
        let trig = TrigFeatures::new(d, angles)?;
        let k = angles.len();
        let g_dim = d + 2 * k;
        let l = match map {
            Some(l) => {
                if l.ncols() != g_dim || l.nrows() == 0 {
                    return Err(CoreError::InvalidSpec(format!(
                        "cost map must have {g_dim} columns (states then sin/cos of each angle) and at least one row, got {} × {}",
                        l.nrows(),
                        l.ncols()
                    )));
                }
                check_finite("cost map", l.as_slice())?;
                if let Some(&a) = angles.iter().find(|&&a| l.column(a).amax() != 0.0) {
                    return Err(CoreError::InvalidSpec(format!(
                        "cost map reads raw angle state {a}; use its sin/cos columns so that angles are compared modulo 2π"
                    )));
                }
                l.clone()
            }
            None => {
                let keep: Vec<usize> = (0..d).filter(|i| !angles.contains(i)).collect();
                let mut l = DMatrix::zeros(keep.len() + 2 * k, g_dim);
                for (row, &i) in keep.iter().enumerate() {
                    l[(row, i)] = 1.0;
                }
                for f in 0..2 * k {
                    l[(keep.len() + f, d + f)] = 1.0;
                }
                l
            }
        };
        let y = l.nrows();
        let q = match weights {
            Some(q) => psd_weights("cost weights", q, y)?,
            None => DMatrix::identity(y, y),
        };
        let w = q / (width * width);
        let g_target = augmented(&trig, target);
        let map = LinearMap::new(l.clone(), -(&l * g_target))?;
        let block = Chain::new(
            Chain::new(Augment::whole(trig.clone()), map.clone())?,
            SaturatingGaussian { w },
        )?;
        Ok(Self { trig, map, block })
    }

    fn eval(&self, x: &DVector<f64>) -> f64 {
        let dy = self.map.matrix() * augmented(&self.trig, x) + self.map.offset();
        let w = &self.block.second().w;
        1.0 - (-0.5 * dy.dot(&(w * &dy))).exp()
    }
}

/// g(x) = [x; sin θ_j, cos θ_j] (D + 2K).
fn augmented(trig: &TrigFeatures, x: &DVector<f64>) -> DVector<f64> {
    let k = trig.angles().len();
    let d = x.len();
    let mut g = DVector::zeros(d + 2 * k);
    g.rows_mut(0, d).copy_from(x);
    for (j, &a) in trig.angles().iter().enumerate() {
        let (s, c) = x[a].sin_cos();
        g[d + 2 * j] = s;
        g[d + 2 * j + 1] = c;
    }
    g
}

/// PILCO's unicycle loss as a block ([`UnicycleLoss`]): x (D) ↦ x' = [x;
/// θ + ψ; ψ − θ] (D + 2, linear, exact) → the angle-aware saturating cost
/// on x' with angles (θ, θ + ψ, ψ − θ, ψ) and the map L of (dz, dx, dy, φ),
/// weights diag(8, ½, ½, 1/(4π)²) (as `loss_unicycle.m`: trig moments
/// matched, then the saturating cost exact on that Gaussian).
#[derive(Debug, Clone, PartialEq)]
struct UnicycleCost {
    pre: LinearMap,
    sat: SaturatingCost,
    block: Chain<LinearMap, SaturatingBlock>,
}

/// The block of [`SaturatingCost`].
type SaturatingBlock = Chain<Chain<Augment<TrigFeatures>, LinearMap>, SaturatingGaussian>;

impl UnicycleCost {
    fn new(d: usize, loss: &UnicycleLoss) -> Result<Self, CoreError> {
        let idx = [loss.x_c, loss.y_c, loss.roll, loss.yaw, loss.pitch];
        if let Some(&bad) = idx.iter().find(|&&i| i >= d) {
            return Err(CoreError::InvalidSpec(format!(
                "unicycle loss index {bad} out of range for {d} states"
            )));
        }
        for (k, i) in idx.iter().enumerate() {
            if idx[..k].contains(i) {
                return Err(CoreError::InvalidSpec(format!(
                    "unicycle loss indices must be distinct (x_c, y_c, roll, yaw, pitch), got {idx:?}"
                )));
            }
        }
        for (what, v) in [
            ("wheel radius", loss.wheel_radius),
            ("rod length", loss.rod_length),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(CoreError::InvalidSpec(format!(
                    "unicycle loss {what} must be finite and non-negative, got {v}"
                )));
            }
        }
        let (rw, r) = (loss.wheel_radius, loss.rod_length);
        // x' = P x: the state, then θ + ψ (index d) and ψ − θ (index d + 1).
        let mut p = DMatrix::zeros(d + 2, d);
        p.view_mut((0, 0), (d, d)).fill_with_identity();
        p[(d, loss.roll)] = 1.0;
        p[(d, loss.pitch)] = 1.0;
        p[(d + 1, loss.roll)] = -1.0;
        p[(d + 1, loss.pitch)] = 1.0;
        let angles = [loss.roll, d, d + 1, loss.pitch];
        // g(x') = [x'; sin, cos of each angle in that order] (D + 2 + 8).
        let t = d + 2;
        let (cos_th, cos_sum, cos_diff) = (t + 1, t + 3, t + 5);
        let (sin_th, sin_psi) = (t, t + 6);
        let mut l = DMatrix::zeros(4, t + 8);
        l[(0, cos_th)] = rw;
        l[(0, cos_sum)] = r / 2.0;
        l[(0, cos_diff)] = r / 2.0;
        l[(1, loss.x_c)] = 1.0;
        l[(1, sin_psi)] = -r;
        l[(2, loss.y_c)] = 1.0;
        l[(2, sin_th)] = rw + r;
        l[(3, loss.yaw)] = 1.0;
        let q = DMatrix::from_diagonal(&DVector::from_vec(vec![
            8.0,
            0.5,
            0.5,
            (0.25 / std::f64::consts::PI).powi(2),
        ]));
        // Target x' = 0 (upright, over the target, yaw 0): the offset of L
        // g(0) removes r_w + r from dz.
        let sat = SaturatingCost::new(
            t,
            &DVector::zeros(t),
            loss.width,
            &angles,
            Some(&l),
            Some(&q),
        )?;
        let pre = LinearMap::without_offset(p)?;
        let block = Chain::new(pre.clone(), sat.block.clone())?;
        Ok(Self { pre, sat, block })
    }

    fn eval(&self, x: &DVector<f64>) -> f64 {
        self.sat.eval(&(self.pre.matrix() * x))
    }
}

/// c = (x − x*)ᵀ W (x − x*) at x ~ N(μ, Σ) (PILCO `lossQuad.m`, MATH.md §5),
/// W symmetric, Δ = μ − x*:
///
/// - E[c] = tr(WΣ) + ΔᵀWΔ, Var[c] = 2 tr(WΣWΣ) + 4 ΔᵀWΣWΔ (Gaussian
///   quadratic forms), C = ∂E[c]/∂μ = 2WΔ;
/// - ∂E/∂Σ = W, ∂Var/∂μ = 8 WΣWΔ, ∂Var/∂Σ = 4 WΣW + 4 (WΔ)(WΔ)ᵀ,
///   ∂C/∂μ = 2W, ∂C/∂Σ = 0.
#[derive(Debug, Clone, PartialEq)]
struct QuadraticCost {
    target: DVector<f64>,
    w: DMatrix<f64>,
}

impl QuadraticCost {
    fn new(d: usize, target: &DVector<f64>, w: &DMatrix<f64>) -> Result<Self, CoreError> {
        if target.len() != d {
            return Err(CoreError::DimensionMismatch {
                what: "cost target",
                expected: d,
                got: target.len(),
            });
        }
        check_finite("cost target", target.as_slice())?;
        Ok(Self {
            target: target.clone(),
            w: psd_weights("quadratic cost weights", w, d)?,
        })
    }

    fn eval(&self, x: &DVector<f64>) -> f64 {
        let dx = x - &self.target;
        dx.dot(&(&self.w * &dx))
    }

    fn compute(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        jac: Option<&mut InputJacobians>,
    ) -> Result<Moments, CoreError> {
        let d = self.w.nrows();
        check_input(d, m, s)?;
        let w = &self.w;
        let dx = m - &self.target;
        let wd = w * &dx;
        let ws = w * s;
        let wsw = &ws * w;
        let mean = ws.trace() + dx.dot(&wd);
        let var = 2.0 * (&ws * &ws).trace() + 4.0 * wd.dot(&(s * &wd));
        if let Some(j) = jac {
            let wswd = &wsw * &dx;
            for p in 0..d {
                j.dmean_dm[(0, p)] = 2.0 * wd[p];
                j.dcov_dm[(0, p)] = 8.0 * wswd[p];
                for q in 0..d {
                    let col = p + d * q;
                    j.dmean_ds[(0, col)] = w[(p, q)];
                    j.dcov_ds[(0, col)] = 4.0 * wsw[(p, q)] + 4.0 * wd[p] * wd[q];
                    j.dio_dm[(q, p)] = 2.0 * w[(q, p)];
                }
            }
        }
        Ok(Moments {
            mean: DVector::from_element(1, mean),
            cov: DMatrix::from_element(1, 1, var),
            io: DMatrix::from_column_slice(d, 1, (wd * 2.0).as_slice()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::testing::{check_input_jacobians, random_spd, random_vector, rng};
    use std::f64::consts::PI;

    /// Cart-pole (PILCO `loss_cp.m`): state [x, ẋ, θ̇, θ], tip distance from
    /// upright (θ = π) over x = 0, width 0.25, pole length 0.5 (SYSTEMS.md).
    fn cart_pole() -> Cost {
        let target = DVector::from_vec(vec![0.0, 0.0, 0.0, PI]);
        CostSpec::pole_tip(target, 0.25, 3, Some(0), 0.5)
            .unwrap()
            .build(4)
            .unwrap()
    }

    /// A plain saturating cost on three states (no angles), with a map and
    /// non-diagonal weights.
    fn plain_saturating() -> Cost {
        CostSpec::Saturating {
            target: DVector::from_vec(vec![0.5, -0.2, 1.0]),
            width: 0.8,
            angles: vec![],
            map: Some(DMatrix::from_row_slice(
                2,
                3,
                &[1.0, 0.5, 0.0, 0.0, -0.3, 1.0],
            )),
            weights: Some(DMatrix::from_row_slice(2, 2, &[1.0, 0.3, 0.3, 0.5])),
        }
        .build(3)
        .unwrap()
    }

    fn quadratic() -> Cost {
        CostSpec::Quadratic {
            target: DVector::from_vec(vec![0.1, -0.5, 0.3]),
            weights: DMatrix::from_row_slice(3, 3, &[2.0, 0.4, 0.0, 0.4, 1.0, 0.2, 0.0, 0.2, 0.5]),
        }
        .build(3)
        .unwrap()
    }

    /// PILCO's unicycle loss on pilcod's unicycle state [x_c, y_c, θ, φ, ψ,
    /// rates…] (r_w = 0.22, r = 0.81, width 1; SYSTEMS.md).
    fn unicycle_loss(width: f64) -> Cost {
        CostSpec::Unicycle(UnicycleLoss {
            x_c: 0,
            y_c: 1,
            roll: 2,
            yaw: 3,
            pitch: 4,
            wheel_radius: 0.22,
            rod_length: 0.81,
            width,
        })
        .build(10)
        .unwrap()
    }

    /// SYSTEMS.md's formula for the unicycle loss, with the drop of the top
    /// written geometrically: the top is at height (r_w + r cos ψ) cos θ
    /// above the contact point (wheel centre r_w cos θ, then the frame r
    /// along c3, whose vertical component is cos ψ cos θ).
    fn unicycle_formula(x: &DVector<f64>, width: f64) -> f64 {
        let (rw, r) = (0.22, 0.81);
        let (th, phi, psi) = (x[2], x[3], x[4]);
        let dz = (rw + r * psi.cos()) * th.cos() - (rw + r);
        let dx = x[0] - r * psi.sin();
        let dy = x[1] + (r + rw) * th.sin();
        let q = 4.0 * dz * dz + 0.25 * dx * dx + 0.25 * dy * dy + 0.5 * (phi / (4.0 * PI)).powi(2);
        1.0 - (-q / (width * width)).exp()
    }

    fn all_costs() -> Vec<(Cost, usize)> {
        vec![
            (unicycle_loss(1.0), 10),
            (cart_pole(), 4),
            (plain_saturating(), 3),
            (quadratic(), 3),
            (CostSpec::pendulum(1).build(2).unwrap(), 2),
            (
                // Default map, two angles and a target in a different convention.
                CostSpec::Saturating {
                    target: DVector::from_vec(vec![0.0, 1.0, -PI / 2.0]),
                    width: 1.0,
                    angles: vec![2, 0],
                    map: None,
                    weights: None,
                }
                .build(3)
                .unwrap(),
                3,
            ),
        ]
    }

    /// Reference: central finite differences (testing.rs) of every cost's
    /// E[c], Var[c] and C in (μ, Σ), rel. error < 1e-6.
    #[test]
    fn jacobians_match_finite_differences() {
        let mut r = rng(61);
        for (c, d) in all_costs() {
            for _ in 0..2 {
                let m = random_vector(&mut r, d, 1.0);
                let s = random_spd(&mut r, d, 0.3);
                check_input_jacobians(&c, &m, &s, 1e-6);
            }
        }
    }

    /// Reference: 2·10⁵ Monte Carlo samples of c(x); E[c], Var[c] and Lᵀ C
    /// within 5 standard errors. These costs are exact at a Gaussian state.
    #[test]
    fn exact_costs_match_monte_carlo() {
        let mut r = rng(62);
        for (k, c) in [
            plain_saturating(),
            quadratic(),
            CostSpec::pendulum(2).build(3).unwrap(),
        ]
        .into_iter()
        .enumerate()
        {
            let m = random_vector(&mut r, 3, 0.7);
            let s = random_spd(&mut r, 3, 0.4);
            let f = |x: &DVector<f64>| DVector::from_element(1, c.cost(x).unwrap());
            let mc = monte_carlo(&f, &m, &s, 200_000, 63 + k as u64);
            assert_close_to_mc(&c.moments(&m, &s).unwrap(), &mc, 5.0, 1e-12);
        }
    }

    /// Reference: MATH.md §5's closed form for the pendulum cost,
    /// E[c] = (1 + e^(−σ²/2) cos μ)/2, and its variance
    /// ¼ Var[cos θ] = ¼ (½ (1 + e^(−2σ²) cos 2μ) − e^(−σ²) cos² μ).
    #[test]
    fn pendulum_matches_closed_form() {
        let c = CostSpec::pendulum(0).build(2).unwrap();
        let (mu, v) = (2.6, 0.2);
        let m = DVector::from_vec(vec![mu, 0.3]);
        let s = DMatrix::from_row_slice(2, 2, &[v, 0.05, 0.05, 1.0]);
        let mo = c.moments(&m, &s).unwrap();
        assert!((mo.mean[0] - 0.5 * (1.0 + (-v / 2.0f64).exp() * mu.cos())).abs() < 1e-15);
        let var = 0.25
            * (0.5 * (1.0 + (-2.0 * v).exp() * (2.0 * mu).cos()) - (-v).exp() * mu.cos().powi(2));
        assert!((mo.cov[(0, 0)] - var).abs() < 1e-15);
    }

    /// Reference: the closed form with the upright angle θ*,
    /// E[c] = ½ (1 − e^(−σ²/2) cos(μ − θ*)), and c's geometric meaning: 0
    /// at θ* (and θ* + 2π), 1 half a turn away. θ* = π is the paper's
    /// (1 + cos θ)/2 exactly; θ* = 0 the semi-implicit pendulum's
    /// (1 − cos θ)/2; the Jacobians of a general θ* against central
    /// differences.
    #[test]
    fn pendulum_cost_takes_its_upright_angle() {
        let (mu, v) = (0.4, 0.3);
        let m = DVector::from_vec(vec![0.1, mu]);
        let s = DMatrix::from_row_slice(2, 2, &[0.2, 0.01, 0.01, v]);
        for up in [0.0, 1.2, -2.0, PI] {
            let c = CostSpec::Pendulum {
                angle: 1,
                upright: up,
            }
            .build(2)
            .unwrap();
            let mo = c.moments(&m, &s).unwrap();
            let want = 0.5 * (1.0 - (-v / 2.0f64).exp() * (mu - up).cos());
            assert!((mo.mean[0] - want).abs() < 1e-14, "θ* = {up}");
            let at = |th: f64| c.cost(&DVector::from_vec(vec![0.0, th])).unwrap();
            assert!(at(up).abs() < 1e-14 && at(up + 2.0 * PI).abs() < 1e-12);
            assert!((at(up + PI) - 1.0).abs() < 1e-14);
            check_input_jacobians(&c, &m, &s, 1e-6);
        }
        let paper = CostSpec::pendulum(1).build(2).unwrap();
        for th in [0.0, 0.7, 3.0] {
            let x = DVector::from_vec(vec![0.0, th]);
            assert_eq!(paper.cost(&x).unwrap(), 0.5 * (1.0 + th.cos()));
        }
        assert!(
            CostSpec::Pendulum {
                angle: 1,
                upright: f64::NAN
            }
            .build(2)
            .is_err()
        );
    }

    /// Reference: the formula by hand at known states. W = diag(0, 4) on
    /// [θ̇, θ] with θ an angle is a cost on the angle alone:
    /// c = 1 − exp(−½ · 4 (2 − 2 cos(θ − θ*)) / w²), whatever θ̇; a full W
    /// over two non-angle states gives 1 − exp(−½ δᵀWδ / w²). Jacobians
    /// against central differences; bad weights are refused by name.
    #[test]
    fn saturating_cost_takes_per_state_weights() {
        let w = DMatrix::from_row_slice(2, 2, &[0.0, 0.0, 0.0, 4.0]);
        let target = DVector::from_vec(vec![0.0, PI]);
        let c = CostSpec::saturating_with_state_weights(target, 0.5, vec![1], &w)
            .unwrap()
            .build(2)
            .unwrap();
        for (wdot, th) in [(0.0, 3.0), (5.0, 3.0), (-2.0, 1.0), (0.3, PI + 2.0 * PI)] {
            let x = DVector::from_vec(vec![wdot, th]);
            let chord2 = 2.0 - 2.0 * (th - PI).cos();
            let want = 1.0 - (-0.5 * 4.0 * chord2 / 0.25f64).exp();
            assert!((c.cost(&x).unwrap() - want).abs() < 1e-12, "{wdot} {th}");
        }
        let m = DVector::from_vec(vec![0.5, 2.5]);
        let s = DMatrix::from_row_slice(2, 2, &[0.3, 0.05, 0.05, 0.2]);
        check_input_jacobians(&c, &m, &s, 1e-6);
        let full = DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.5, 1.0]);
        let c = CostSpec::saturating_with_state_weights(
            DVector::from_vec(vec![1.0, -1.0]),
            2.0,
            vec![],
            &full,
        )
        .unwrap()
        .build(2)
        .unwrap();
        let x = DVector::from_vec(vec![0.2, 0.4]);
        let dl = DVector::from_vec(vec![-0.8, 1.4]);
        let want = 1.0 - (-0.5 * dl.dot(&(&full * &dl)) / 4.0).exp();
        assert!((c.cost(&x).unwrap() - want).abs() < 1e-14);
        let err = |w: DMatrix<f64>, angles: Vec<usize>| {
            CostSpec::saturating_with_state_weights(DVector::zeros(2), 1.0, angles, &w)
                .unwrap_err()
                .to_string()
        };
        assert!(err(DMatrix::identity(3, 3), vec![]).contains("must be 2 x 2"));
        assert!(err(full.clone(), vec![1]).contains("cost weights [1][0]: state 1 is an angle"));
        assert!(
            err(DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]), vec![])
                .contains("cost weights")
        );
    }

    /// The angle-aware saturating cost is moment matched (as PILCO's
    /// `loss_cp.m`): its final stage is exact on the Gaussian over y, so
    /// sampling y from that Gaussian must agree within 5 standard errors
    /// (2·10⁵ samples); against the true cost of sampled states the moment
    /// matching error at an angle spread of 0.2 rad is about 1e-3.
    #[test]
    fn angle_cost_matches_monte_carlo() {
        let c = cart_pole();
        let Kind::Saturating(sc) = &c.kind else {
            unreachable!()
        };
        let m = DVector::from_vec(vec![0.1, 0.0, 0.2, 2.8]);
        let mut s = DMatrix::from_diagonal(&DVector::from_vec(vec![0.02, 0.1, 0.1, 0.04]));
        s[(0, 3)] = 0.01;
        s[(3, 0)] = 0.01;
        let mo = c.moments(&m, &s).unwrap();
        // Stage check: the Gaussian over y − y* and the exact saturating cost on it.
        let yg = sc.block.first().moments(&m, &s).unwrap();
        let sat = sc.block.second();
        let f =
            |y: &DVector<f64>| DVector::from_element(1, 1.0 - (-0.5 * y.dot(&(&sat.w * y))).exp());
        let mc = monte_carlo(&f, &yg.mean, &yg.cov, 200_000, 64);
        assert!((mo.mean[0] - mc.mean[0]).abs() < 5.0 * mc.mean_se[0]);
        assert!((mo.cov[(0, 0)] - mc.cov[(0, 0)]).abs() < 5.0 * mc.cov_se[(0, 0)]);
        // Against the true cost: the moment-matching error here is about 1e-3
        // (measured: mean 0.4401 vs 0.4389 ± 0.0006, variance 0.0675 vs
        // 0.0682); stated tolerances 5e-3 and 3e-3.
        let t = monte_carlo(
            &|x| DVector::from_element(1, c.cost(x).unwrap()),
            &m,
            &s,
            200_000,
            65,
        );
        assert!(
            (mo.mean[0] - t.mean[0]).abs() < 5e-3,
            "{} vs {}",
            mo.mean[0],
            t.mean[0]
        );
        assert!((mo.cov[(0, 0)] - t.cov[(0, 0)]).abs() < 3e-3);
    }

    /// θ and θ + 2π (and θ − 4π) have the same expected cost, variance and
    /// Jacobians, for the angle-aware saturating and the pendulum cost.
    #[test]
    fn angle_costs_are_periodic() {
        let mut r = rng(66);
        for (c, angle) in [
            (cart_pole(), 3),
            (CostSpec::pendulum(3).build(4).unwrap(), 3),
        ] {
            let m = random_vector(&mut r, 4, 1.0);
            let s = random_spd(&mut r, 4, 0.3);
            let (a, ja) = c.moments_with_jacobians(&m, &s).unwrap();
            for shift in [2.0 * PI, -4.0 * PI] {
                let mut m2 = m.clone();
                m2[angle] += shift;
                let (b, jb) = c.moments_with_jacobians(&m2, &s).unwrap();
                assert!((&a.mean - &b.mean).amax() < 1e-12);
                assert!((&a.cov - &b.cov).amax() < 1e-12);
                assert!((&a.io - &b.io).amax() < 1e-12);
                assert!((&ja.dmean_dm - &jb.dmean_dm).amax() < 1e-10);
                assert!((&ja.dmean_ds - &jb.dmean_ds).amax() < 1e-10);
            }
        }
    }

    /// Limit case: Σ → 0 gives the deterministic cost with zero variance.
    #[test]
    fn zero_covariance_is_deterministic() {
        let mut r = rng(67);
        for (c, d) in all_costs() {
            let m = random_vector(&mut r, d, 1.0);
            let mo = c.moments(&m, &DMatrix::zeros(d, d)).unwrap();
            assert!((mo.mean[0] - c.cost(&m).unwrap()).abs() < 1e-14);
            assert!(mo.cov[(0, 0)].abs() < 1e-14);
        }
    }

    /// Reference: SYSTEMS.md's cart-pole cost 1 − exp(−d²/(2·0.25²)), d the
    /// tip's distance from upright over the origin, computed by geometry.
    #[test]
    fn cart_pole_cost_is_tip_distance() {
        let c = cart_pole();
        let l = 0.5;
        for (x, th) in [
            (0.0, PI),
            (0.3, PI),
            (0.0, 0.0),
            (-0.7, 2.0),
            (0.2, PI + 2.0 * PI),
        ] {
            let tip = (x + l * f64::sin(th), -l * f64::cos(th));
            let d2 = tip.0.powi(2) + (tip.1 - l).powi(2);
            let want = 1.0 - (-d2 / (2.0 * 0.25 * 0.25)).exp();
            let got = c.cost(&DVector::from_vec(vec![x, 1.0, -2.0, th])).unwrap();
            assert!((got - want).abs() < 1e-14, "{got} vs {want}");
        }
        // Upright over the origin costs nothing.
        assert!(
            c.cost(&DVector::from_vec(vec![0.0, 0.0, 0.0, PI]))
                .unwrap()
                .abs()
                < 1e-15
        );
    }

    /// Reference: SYSTEMS.md's formula (`unicycle_formula`, the drop of the
    /// top written geometrically) at states from upright to fallen, and its
    /// limits: upright over the target costs 0; fallen sideways (θ = π/2)
    /// the top has dropped by r_w + r and moved r_w + r sideways, so
    /// ½ eᵀWe = 4 (r_w + r)² + ¼ (r_w + r)²; the vertical drop weighs 16
    /// times a horizontal offset of the same size.
    #[test]
    fn unicycle_loss_is_pilcos_formula() {
        let mut r = rng(68);
        for width in [1.0, 0.7] {
            let c = unicycle_loss(width);
            for scale in [0.05, 0.5, 2.0] {
                for _ in 0..20 {
                    let x = random_vector(&mut r, 10, scale);
                    let (got, want) = (c.cost(&x).unwrap(), unicycle_formula(&x, width));
                    assert!((got - want).abs() < 1e-14, "{got} vs {want} at {x}");
                }
            }
        }
        let c = unicycle_loss(1.0);
        assert!(c.cost(&DVector::zeros(10)).unwrap().abs() < 1e-15);
        let mut fallen = DVector::zeros(10);
        fallen[2] = PI / 2.0;
        let h: f64 = 0.22 + 0.81;
        let want = 1.0 - (-(4.0 + 0.25) * h * h).exp();
        assert!((c.cost(&fallen).unwrap() - want).abs() < 1e-14);
        // Upright 0.5 m from the target: ¼ dx² only.
        let mut off = DVector::zeros(10);
        off[0] = 0.5;
        assert!((c.cost(&off).unwrap() - (1.0 - (-0.0625f64).exp())).abs() < 1e-15);
        // A small tilt forward: dz = O(ψ²), dx = −r ψ.
        let mut tilt = DVector::zeros(10);
        tilt[4] = 0.01;
        let dx = 0.81 * 0.01f64.sin();
        let dz = (0.22 + 0.81 * 0.01f64.cos()) - h;
        let want = 1.0 - (-(4.0 * dz * dz + 0.25 * dx * dx)).exp();
        assert!((c.cost(&tilt).unwrap() - want).abs() < 1e-15);
    }

    /// The unicycle loss is moment matched like `loss_unicycle.m`: the
    /// saturating stage is exact on the Gaussian over e, so sampling e from
    /// that Gaussian must agree within 5 standard errors (2·10⁵ samples);
    /// against the loss of sampled states the moment-matching error is
    /// small at the spreads of a balancing unicycle (stated tolerances,
    /// measured values in the comments).
    #[test]
    fn unicycle_loss_matches_monte_carlo() {
        let c = unicycle_loss(1.0);
        let Kind::Unicycle(uc) = &c.kind else {
            unreachable!()
        };
        let mut r = rng(69);
        for (k, spread) in [0.05, 0.2].into_iter().enumerate() {
            let mut m = random_vector(&mut r, 10, spread);
            m[0] += 0.3;
            let s = random_spd(&mut r, 10, spread * spread);
            let mo = c.moments(&m, &s).unwrap();
            // Stage check: the Gaussian over e and the exact saturating cost.
            let pre = uc.pre.moments(&m, &s).unwrap();
            let eg = uc.sat.block.first().moments(&pre.mean, &pre.cov).unwrap();
            let sat = uc.sat.block.second();
            let f = |e: &DVector<f64>| {
                DVector::from_element(1, 1.0 - (-0.5 * e.dot(&(&sat.w * e))).exp())
            };
            let mc = monte_carlo(&f, &eg.mean, &eg.cov, 200_000, 70 + k as u64);
            assert!((mo.mean[0] - mc.mean[0]).abs() < 5.0 * mc.mean_se[0]);
            assert!((mo.cov[(0, 0)] - mc.cov[(0, 0)]).abs() < 5.0 * mc.cov_se[(0, 0)]);
            // Against the loss of sampled states.
            let t = monte_carlo(
                &|x| DVector::from_element(1, c.cost(x).unwrap()),
                &m,
                &s,
                200_000,
                72 + k as u64,
            );
            eprintln!(
                "spread {spread}: moment matched {} (var {}), Monte Carlo {} ± {} (var {})",
                mo.mean[0],
                mo.cov[(0, 0)],
                t.mean[0],
                t.mean_se[0],
                t.cov[(0, 0)]
            );
            // Measured: spread 0.05 (angles ~3°), mean 0.029797 vs 0.029815 ±
            // 0.000020, variance 8.130e-5 vs 8.143e-5; spread 0.2 (~11°), mean
            // 0.12037 vs 0.11803 ± 0.00022, variance 0.00687 vs 0.00927.
            let (tol_mean, tol_var) = [(1e-4, 1e-6), (5e-3, 4e-3)][k];
            assert!(
                (mo.mean[0] - t.mean[0]).abs() < tol_mean,
                "{} vs {}",
                mo.mean[0],
                t.mean[0]
            );
            assert!((mo.cov[(0, 0)] - t.cov[(0, 0)]).abs() < tol_var);
        }
    }

    /// Roll and pitch are compared modulo 2π (through sines and cosines):
    /// shifting either by 2π changes neither the moments nor the Jacobians.
    #[test]
    fn unicycle_loss_is_periodic_in_roll_and_pitch() {
        let c = unicycle_loss(1.0);
        let mut r = rng(71);
        let m = random_vector(&mut r, 10, 0.5);
        let s = random_spd(&mut r, 10, 0.1);
        let (a, ja) = c.moments_with_jacobians(&m, &s).unwrap();
        for (i, shift) in [(2, 2.0 * PI), (4, -2.0 * PI)] {
            let mut m2 = m.clone();
            m2[i] += shift;
            let (b, jb) = c.moments_with_jacobians(&m2, &s).unwrap();
            assert!((&a.mean - &b.mean).amax() < 1e-12);
            assert!((&a.cov - &b.cov).amax() < 1e-12);
            assert!((&a.io - &b.io).amax() < 1e-12);
            assert!((&ja.dmean_dm - &jb.dmean_dm).amax() < 1e-10);
            assert!((&ja.dmean_ds - &jb.dmean_ds).amax() < 1e-10);
        }
        // The yaw is not periodic: a turn of 2π costs.
        let mut turned = DVector::zeros(10);
        turned[3] = 2.0 * PI;
        assert!(c.cost(&turned).unwrap() > 0.1);
    }

    #[test]
    fn rejects_bad_specs_and_inputs() {
        let t = DVector::zeros(3);
        let sat = |width: f64, angles: Vec<usize>, map: Option<DMatrix<f64>>, weights| {
            CostSpec::Saturating {
                target: t.clone(),
                width,
                angles,
                map,
                weights,
            }
            .build(3)
        };
        assert!(sat(0.0, vec![], None, None).is_err());
        assert!(sat(f64::NAN, vec![], None, None).is_err());
        assert!(sat(1.0, vec![3], None, None).is_err());
        assert!(sat(1.0, vec![1, 1], None, None).is_err());
        // The map reads the raw angle state 1.
        assert!(sat(1.0, vec![1], Some(DMatrix::from_element(1, 5, 1.0)), None).is_err());
        assert!(sat(1.0, vec![], Some(DMatrix::zeros(1, 4)), None).is_err());
        // Indefinite weights.
        let bad_q = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        assert!(
            sat(
                1.0,
                vec![],
                Some(DMatrix::identity(2, 3)),
                Some(bad_q.clone())
            )
            .is_err()
        );
        assert!(
            CostSpec::Quadratic {
                target: DVector::zeros(2),
                weights: bad_q
            }
            .build(2)
            .is_err()
        );
        assert!(CostSpec::pendulum(2).build(2).is_err());
        let loss = |x_c, width, r: f64| {
            CostSpec::Unicycle(UnicycleLoss {
                x_c,
                y_c: 1,
                roll: 2,
                yaw: 3,
                pitch: 4,
                wheel_radius: 0.22,
                rod_length: r,
                width,
            })
            .build(10)
        };
        assert!(loss(0, 1.0, 0.81).is_ok());
        assert!(loss(10, 1.0, 0.81).is_err());
        assert!(loss(2, 1.0, 0.81).is_err()); // x_c is the roll
        assert!(loss(0, 0.0, 0.81).is_err());
        assert!(loss(0, 1.0, -0.1).is_err());
        assert!(loss(0, 1.0, f64::NAN).is_err());
        let c = quadratic();
        assert!(c.cost(&DVector::zeros(2)).is_err());
        assert!(c.cost(&DVector::from_element(3, f64::NAN)).is_err());
        assert!(
            c.moments(&DVector::zeros(3), &DMatrix::zeros(2, 2))
                .is_err()
        );
    }
}
