//! Multi-step state propagation, the value J(ψ) and its exact gradient
//! (MATH.md §3 and §6; PILCO `base/propagate.m`, `base/propagated.m`,
//! `base/value.m`).
//!
//! One step maps x_t ~ N(μ, Σ) (D) to x_{t+1} ~ N(μ', Σ') by building one
//! joint Gaussian over the augmented state w = [x; t; u]
//! ([`super::augmented`]) block by block, exactly as `propagate.m` does:
//!
//! 1. the angle features t = (sin θ, cos θ) of x, once (MATH.md §3a): the
//!    joint over v = [x; t] is N([μ; M_t], [[Σ, Σ C_t], [C_tᵀ Σ, S_t]]);
//! 2. the [`Controller`] takes its policy input p as a selection of v, then
//!    policy and sine saturation give u ~ N(M_u, S_u) with
//!    cov(v, u) = S_v[:, p] C_policy C_squash (§3b: cov(y, out) =
//!    cov(y, in) C for every earlier y, the features included);
//! 3. the [`Dynamics`] model takes the joint over w = [v; u] and maps it to
//!    x_{t+1} (its GP input is a selection of w; moment matching and the
//!    method's reconstruction live inside, [`Dynamics::next_state`]).
//!
//! So cov(u, sin θ) is the policy's own, not the cov(u, θ) E[cos θ] that
//! re-deriving the features from a Gaussian (x, u) would give.
//!
//! Covariances are symmetrised after every block (and their derivatives with
//! them). J(ψ) = Σ_{t=1..H} E[c(x_t)] (the cost of x_0 is reported but not
//! counted, as in `value.m`).
//!
//! # Derivatives
//!
//! dJ/dψ is accumulated **backward** (MATH.md §6, the adjoint form of the
//! paper's eq. 12; [`Propagator::value_and_gradient`]): each step is
//! recorded on a tape ([`adjoint`]) with its blocks' own Jacobians (at each
//! block's input size; the dynamics model keeps its GP block's), and the
//! backward pass carries only the adjoints (λ_μ, λ_Σ) of one state,
//! D + D² numbers, from step to step. So the gradient costs a small
//! constant times J whatever P is.
//!
//! The one-step Jacobians of [`Propagator::step_with_jacobians`] are
//! accumulated **forward**: every intermediate quantity carries its
//! derivative with respect to a set of directions (a [`Dv`]-style pair of
//! value and Jacobian), and each block's Jacobians (fixed column-major
//! layout of [`super::moments`]) are contracted with the derivatives of its
//! inputs; the directions are (μ, Σ, ψ), D + D² + P in all. The same
//! forward path with the P policy directions alone
//! (`value_and_gradient_forward`, test-only) is the reference the adjoint
//! gradient is tested against (`adjoint_tests.rs`, equal to round-off).

//! Entries of Σ are treated as independent directions (the block convention):
//! Jacobians with respect to Σ should be symmetrised by the caller before
//! comparing with symmetric finite differences.

use nalgebra::{DMatrix, DMatrixView, DMatrixViewMut, DVector};

use super::CoreError;
use super::augmented::{AugmentedLayout, Source, trig_inputs};
use super::dynamics::Dynamics;
use super::moments::trig::TrigFeatures;
use super::moments::{
    Gaussian, GaussianBlock, InputJacobians, Moments, ParamJacobians, ParametricBlock, Pullback,
    Tangents, check_directions, check_input, identity_directions,
};
use adjoint::{Tape, Var};

/// A boxed Gaussian-input block that can move between threads (job workers).
pub type BoxedBlock = Box<dyn GaussianBlock + Send + Sync>;
/// A boxed parametric block (policy) that can move between threads.
pub type BoxedPolicy = Box<dyn ParametricBlock + Send + Sync>;

// ---------------------------------------------------------------------------
// Forward-mode derivative tracking.

/// A matrix value `v` (r × c) with its derivatives in n directions:
/// `d` is (r·c) × n, row i + r·j holding d v_ij (column-major, as in
/// [`super::moments`]).
#[derive(Debug, Clone)]
pub(crate) struct Dv {
    pub v: DMatrix<f64>,
    pub d: DMatrix<f64>,
}

impl Dv {
    /// A value with zero derivatives in n directions.
    pub fn constant(v: DMatrix<f64>, n: usize) -> Self {
        let len = v.len();
        Self {
            v,
            d: DMatrix::zeros(len, n),
        }
    }

    /// A column vector with derivatives `d` (len × n).
    pub fn column(v: &DVector<f64>, d: DMatrix<f64>) -> Self {
        Self {
            v: DMatrix::from_column_slice(v.len(), 1, v.as_slice()),
            d,
        }
    }

    /// Number of directions.
    pub fn n(&self) -> usize {
        self.d.ncols()
    }

    /// The value as a vector (for r × 1 values).
    pub fn vector(&self) -> DVector<f64> {
        DVector::from_column_slice(self.v.as_slice())
    }

    /// Product rule: d(AB) = dA B + A dB.
    pub fn mul(&self, b: &Dv) -> Dv {
        let (r, c) = self.v.shape();
        let c2 = b.v.ncols();
        let n = self.n();
        let v = &self.v * &b.v;
        let mut d = DMatrix::zeros(r * c2, n);
        if n > 0 && r * c2 > 0 {
            {
                // A · dB_k for all k at once: b.d is, in memory, the
                // c × (c2·n) matrix [dB_1 … dB_n].
                let bd = DMatrixView::from_slice(b.d.as_slice(), c, c2 * n);
                let mut out = DMatrixViewMut::from_slice(d.as_mut_slice(), r, c2 * n);
                out.gemm(1.0, &self.v, &bd, 0.0);
            }
            if c > 0 {
                let ad = self.d.as_slice();
                let dd = d.as_mut_slice();
                for k in 0..n {
                    let dak = DMatrixView::from_slice(&ad[k * r * c..(k + 1) * r * c], r, c);
                    let mut outk =
                        DMatrixViewMut::from_slice(&mut dd[k * r * c2..(k + 1) * r * c2], r, c2);
                    outk.gemm(1.0, &dak, &b.v, 1.0);
                }
            }
        }
        Dv { v, d }
    }

    /// Sum, with derivatives.
    #[cfg_attr(not(test), allow(dead_code))]
    pub fn add(&self, b: &Dv) -> Dv {
        Dv {
            v: &self.v + &b.v,
            d: &self.d + &b.d,
        }
    }

    /// v + diag(c) for a constant c (v square, c its size): the
    /// derivatives are v's.
    pub fn plus_diagonal(&self, c: &DVector<f64>) -> Dv {
        let mut out = self.clone();
        for (i, ci) in c.iter().enumerate() {
            out.v[(i, i)] += ci;
        }
        out
    }

    /// Transpose, with its derivatives.
    pub fn transpose(&self) -> Dv {
        let (r, c) = self.v.shape();
        let mut d = DMatrix::zeros(r * c, self.n());
        for i in 0..r {
            for j in 0..c {
                d.row_mut(j + c * i).copy_from(&self.d.row(i + r * j));
            }
        }
        Dv {
            v: self.v.transpose(),
            d,
        }
    }

    /// Replaces a square value by (v + vᵀ)/2 and its derivatives likewise.
    pub fn symmetrise(&mut self) {
        let r = self.v.nrows();
        for j in 0..r {
            for i in (j + 1)..r {
                let avg = 0.5 * (self.v[(i, j)] + self.v[(j, i)]);
                self.v[(i, j)] = avg;
                self.v[(j, i)] = avg;
                let a = i + r * j;
                let b = j + r * i;
                for k in 0..self.d.ncols() {
                    let avg = 0.5 * (self.d[(a, k)] + self.d[(b, k)]);
                    self.d[(a, k)] = avg;
                    self.d[(b, k)] = avg;
                }
            }
        }
    }

    /// The sub-matrix at `rows` × `cols`.
    pub fn select(&self, rows: &[usize], cols: &[usize]) -> Dv {
        let r0 = self.v.nrows();
        let (r, c) = (rows.len(), cols.len());
        let mut v = DMatrix::zeros(r, c);
        let mut d = DMatrix::zeros(r * c, self.n());
        for (b, &cj) in cols.iter().enumerate() {
            for (a, &ri) in rows.iter().enumerate() {
                v[(a, b)] = self.v[(ri, cj)];
                d.row_mut(a + r * b).copy_from(&self.d.row(ri + r0 * cj));
            }
        }
        Dv { v, d }
    }

    /// Assembles a block matrix from rows of blocks (heights agree within a
    /// row of blocks, widths within a column).
    pub fn grid(blocks: &[&[&Dv]]) -> Dv {
        let n = blocks[0][0].n();
        let heights: Vec<usize> = blocks.iter().map(|row| row[0].v.nrows()).collect();
        let widths: Vec<usize> = blocks[0].iter().map(|b| b.v.ncols()).collect();
        let (rt, ct) = (heights.iter().sum::<usize>(), widths.iter().sum::<usize>());
        let mut v = DMatrix::zeros(rt, ct);
        let mut d = DMatrix::zeros(rt * ct, n);
        let mut r_off = 0;
        for (bi, row) in blocks.iter().enumerate() {
            let mut c_off = 0;
            for (bj, blk) in row.iter().enumerate() {
                let (r, c) = blk.v.shape();
                v.view_mut((r_off, c_off), (r, c)).copy_from(&blk.v);
                for j in 0..c {
                    for i in 0..r {
                        d.row_mut(r_off + i + rt * (c_off + j))
                            .copy_from(&blk.d.row(i + r * j));
                    }
                }
                c_off += widths[bj];
            }
            r_off += heights[bi];
        }
        Dv { v, d }
    }

    /// Seeds (m, s) with identity directions: m gets directions 0..A, the
    /// entries of s directions A..A + A² (column-major), out of `n ≥ A + A²`.
    pub fn seed_input(m: &DVector<f64>, s: &DMatrix<f64>, n: usize) -> (Dv, Dv) {
        let (dm, ds) = identity_directions(m.len(), n);
        (
            Dv::column(m, dm),
            Dv {
                v: s.clone(),
                d: ds,
            },
        )
    }
}

fn moments_to_dv(mo: Moments, n: usize) -> (Dv, Dv, Dv) {
    let e = mo.mean.len();
    (
        Dv::constant(DMatrix::from_column_slice(e, 1, mo.mean.as_slice()), n),
        Dv::constant(mo.cov, n),
        Dv::constant(mo.io, n),
    )
}

/// Pushes a tracked Gaussian (m: A × 1, s: A × A) through a block: returns
/// (M, S, C) with derivatives by the chain rule. With zero directions only
/// the block's cheap moments path runs. `want_io = false` skips C's
/// derivatives.
pub(crate) fn through(
    block: &dyn GaussianBlock,
    m: &Dv,
    s: &Dv,
    want_io: bool,
) -> Result<(Dv, Dv, Dv), CoreError> {
    let n = m.n();
    let mv = m.vector();
    if n == 0 {
        return Ok(moments_to_dv(block.moments(&mv, &s.v)?, 0));
    }
    let (mo, t) = block.moments_with_tangents(&mv, &s.v, &m.d, &s.d, want_io)?;
    Ok(tangents_to_dv(mo, t))
}

/// As [`through`] for a parametric block whose P parameters are directions
/// `param_offset .. param_offset + P`.
pub(crate) fn through_parametric(
    block: &dyn ParametricBlock,
    m: &Dv,
    s: &Dv,
    param_offset: usize,
) -> Result<(Dv, Dv, Dv), CoreError> {
    let mv = m.vector();
    let (mo, t) = block.moments_with_param_tangents(&mv, &s.v, &m.d, &s.d, param_offset)?;
    Ok(tangents_to_dv(mo, t))
}

/// A block at the tape's (m, s): its moments and Jacobians recorded for
/// the adjoint pass ([`adjoint`]).
pub(crate) fn block_on_tape(
    tape: &mut Tape,
    block: &dyn GaussianBlock,
    m: Var,
    s: Var,
) -> Result<(Var, Var, Var), CoreError> {
    let (mo, pb) = block.moments_with_pullback(&tape.vector(m), tape.value(s))?;
    Ok(tape.block(m, s, mo, pb, None))
}

fn tangents_to_dv(mo: Moments, t: Tangents) -> (Dv, Dv, Dv) {
    let e = mo.mean.len();
    (
        Dv {
            v: DMatrix::from_column_slice(e, 1, mo.mean.as_slice()),
            d: t.dmean,
        },
        Dv {
            v: mo.cov,
            d: t.dcov,
        },
        Dv { v: mo.io, d: t.dio },
    )
}

/// Reads block Jacobians off tracked outputs seeded by [`Dv::seed_input`].
fn input_jacobians(mean: &Dv, cov: &Dv, io: &Dv, a: usize) -> InputJacobians {
    InputJacobians::from_identity_directions(&mean.d, &cov.d, &io.d, a)
}

fn to_moments(mean: Dv, cov: Dv, io: Dv) -> Moments {
    Moments {
        mean: mean.vector(),
        cov: cov.v,
        io: io.v,
    }
}

fn ensure_finite(what: &'static str, m: &Dv, s: &Dv) -> Result<(), CoreError> {
    if m.v.iter().chain(s.v.iter()).any(|x| !x.is_finite()) {
        return Err(CoreError::NonFinite { what });
    }
    Ok(())
}

/// The joint over v = [x; t] with t = trig(x) the angle features of `trig`
/// (MATH.md §3a): N([μ; M_t], [[Σ, Σ C_t], [C_tᵀ Σ, S_t]]), and C_t
/// (D × 2·angles; `None` without angles, when v = x).
fn trig_joint(
    trig: Option<&TrigFeatures>,
    mu: &Dv,
    sigma: &Dv,
) -> Result<(Dv, Dv, Option<Dv>), CoreError> {
    let Some(t) = trig else {
        return Ok((mu.clone(), sigma.clone(), None));
    };
    let (mt, mut st, ct) = through(t, mu, sigma, true)?;
    st.symmetrise();
    let sxt = sigma.mul(&ct);
    let sxt_t = sxt.transpose();
    Ok((
        Dv::grid(&[&[mu], &[&mt]]),
        Dv::grid(&[&[sigma, &sxt], &[&sxt_t, &st]]),
        Some(ct),
    ))
}

/// [`trig_joint`] recorded on a tape: (m_v, S_v).
fn trig_joint_on_tape(
    tape: &mut Tape,
    trig: Option<&TrigFeatures>,
    mu: Var,
    sigma: Var,
) -> Result<(Var, Var), CoreError> {
    let Some(t) = trig else {
        return Ok((mu, sigma));
    };
    let (mt, st, ct) = block_on_tape(tape, t, mu, sigma)?;
    let st = tape.symmetrise(st);
    let sxt = tape.mul(sigma, ct);
    let sxt_t = tape.transpose(sxt);
    Ok((
        tape.grid(&[&[mu], &[mt]]),
        tape.grid(&[&[sigma, sxt], &[sxt_t, st]]),
    ))
}

// ---------------------------------------------------------------------------
// Composite blocks.

/// Policy-input features: [x_keep; f(x)] for a block f over the full input
/// (PILCO's `poli` over the state augmented by `gTrig`: the policy sees the
/// non-angle states and sin/cos of the angles).
///
/// Input A; output K + E_f with K = `keep.len()`. Moments (MATH.md §3):
/// mean [m_keep; M_f], covariance [[s_kk, (s C_f)_k·], [·ᵀ, S_f]],
/// C = [E_keep | C_f] (A × (K + E_f)) where E_keep selects the kept inputs.
/// Jacobians by the chain rule over the inner block's; tested against finite
/// differences below.
pub struct WithPassthrough {
    keep: Vec<usize>,
    block: BoxedBlock,
}

impl WithPassthrough {
    /// `keep`: indices of inputs copied to the front of the output, in order.
    pub fn new(keep: Vec<usize>, block: BoxedBlock) -> Result<Self, CoreError> {
        let a = block.input_dim();
        if let Some(&bad) = keep.iter().find(|&&k| k >= a) {
            return Err(CoreError::InvalidSpec(format!(
                "passthrough index {bad} out of range for input dimension {a}"
            )));
        }
        Ok(Self { keep, block })
    }

    fn chain(&self, m: &Dv, s: &Dv) -> Result<(Dv, Dv, Dv), CoreError> {
        let a = self.block.input_dim();
        let n = m.n();
        let (mf, mut sf, cf) = through(self.block.as_ref(), m, s, true)?;
        sf.symmetrise();
        let ef = mf.v.nrows();
        let all_f: Vec<usize> = (0..ef).collect();
        let mk = m.select(&self.keep, &[0]);
        let skk = s.select(&self.keep, &self.keep);
        let cross = s.mul(&cf).select(&self.keep, &all_f);
        let cross_t = cross.transpose();
        let mut sel = DMatrix::zeros(a, self.keep.len());
        for (col, &k) in self.keep.iter().enumerate() {
            sel[(k, col)] = 1.0;
        }
        let sel = Dv::constant(sel, n);
        Ok((
            Dv::grid(&[&[&mk], &[&mf]]),
            Dv::grid(&[&[&skk, &cross], &[&cross_t, &sf]]),
            Dv::grid(&[&[&sel, &cf]]),
        ))
    }
}

impl GaussianBlock for WithPassthrough {
    fn input_dim(&self) -> usize {
        self.block.input_dim()
    }

    fn output_dim(&self) -> usize {
        self.keep.len() + self.block.output_dim()
    }

    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        tracked_moments(self.input_dim(), m, s, |tm, ts| self.chain(tm, ts))
    }

    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        tracked_jacobians(self.input_dim(), m, s, |tm, ts| self.chain(tm, ts))
    }

    fn moments_with_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        _want_io: bool,
    ) -> Result<(Moments, Tangents), CoreError> {
        tracked_tangents(self.input_dim(), m, s, dm, ds, |tm, ts| self.chain(tm, ts))
    }
}

/// A block computed by tracked arithmetic (`chain` maps the tracked input
/// (m, s) to the tracked (M, S, C)): its moments alone, with no direction
/// tracked, after checking (m, s) against the input dimension `a`.
fn tracked_moments(
    a: usize,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    chain: impl FnOnce(&Dv, &Dv) -> Result<(Dv, Dv, Dv), CoreError>,
) -> Result<Moments, CoreError> {
    check_input(a, m, s)?;
    let (mean, cov, io) = chain(
        &Dv::column(m, DMatrix::zeros(m.len(), 0)),
        &Dv::constant(s.clone(), 0),
    )?;
    Ok(to_moments(mean, cov, io))
}

/// [`tracked_moments`] with the input Jacobians: `chain` along the identity
/// directions of (m, s).
fn tracked_jacobians(
    a: usize,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    chain: impl FnOnce(&Dv, &Dv) -> Result<(Dv, Dv, Dv), CoreError>,
) -> Result<(Moments, InputJacobians), CoreError> {
    check_input(a, m, s)?;
    let (dm, ds) = Dv::seed_input(m, s, a + a * a);
    let (mean, cov, io) = chain(&dm, &ds)?;
    let j = input_jacobians(&mean, &cov, &io, a);
    Ok((to_moments(mean, cov, io), j))
}

/// [`tracked_moments`] with tangents: `chain` along the caller's
/// directions (dm, ds).
fn tracked_tangents(
    a: usize,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    dm: &DMatrix<f64>,
    ds: &DMatrix<f64>,
    chain: impl FnOnce(&Dv, &Dv) -> Result<(Dv, Dv, Dv), CoreError>,
) -> Result<(Moments, Tangents), CoreError> {
    let (tm, ts) = tracked_input(a, m, s, dm, ds)?;
    let (mean, cov, io) = chain(&tm, &ts)?;
    Ok(split_tracked(mean, cov, io))
}

/// The input (m, s) tracked along the caller's directions.
fn tracked_input(
    a: usize,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    dm: &DMatrix<f64>,
    ds: &DMatrix<f64>,
) -> Result<(Dv, Dv), CoreError> {
    check_input(a, m, s)?;
    check_directions(a, dm, ds)?;
    Ok((
        Dv::column(m, dm.clone()),
        Dv {
            v: s.clone(),
            d: ds.clone(),
        },
    ))
}

/// Tracked outputs as moments and tangents.
fn split_tracked(mean: Dv, cov: Dv, io: Dv) -> (Moments, Tangents) {
    let t = Tangents {
        dmean: mean.d,
        dcov: cov.d,
        dio: io.d,
    };
    (
        Moments {
            mean: DVector::from_column_slice(mean.v.as_slice()),
            cov: cov.v,
            io: io.v,
        },
        t,
    )
}

/// The controller of PILCO's `propagate.m`: the policy input p, a selection
/// of the state augmented by its angle features [x; t] (PILCO's `poli` over
/// the `gTrig`-augmented state) → policy → (optional) squashing to the
/// action bounds.
///
/// As a [`ParametricBlock`] from x (D) to u (U) it computes its own
/// features t of x and returns C = Σ⁻¹ cov(x, u) = C_xp C_policy C_squash
/// (D × U) with C_xp = [I_D | C_t] at p's columns (MATH.md §3: each later
/// variable's cross-covariance with x is cov(x, in) C). In multi-step
/// propagation the [`Propagator`] computes t once and hands the controller
/// the joint over [x; t] instead, so that cov(t, u) is carried through the
/// policy's C exactly as the dynamics model then reads it. Its parameters
/// are the policy's (P).
pub struct Controller {
    inputs: Vec<Source>,
    policy: BoxedPolicy,
    squash: Option<BoxedBlock>,
    state_dim: usize,
    /// [x; t] for the controller's own angles (no actions).
    layout: AugmentedLayout,
    trig: Option<TrigFeatures>,
    /// `inputs` as indices of [x; t] in `layout`.
    input_idx: Vec<usize>,
}

impl Controller {
    /// Checks that the pieces fit: `inputs` (states and sin/cos of states
    /// below `state_dim`; no actions) of length F, policy F → U,
    /// squash U → U.
    pub fn new(
        state_dim: usize,
        inputs: Vec<Source>,
        policy: BoxedPolicy,
        squash: Option<BoxedBlock>,
    ) -> Result<Self, CoreError> {
        let mut angles = Vec::new();
        for s in &inputs {
            if let Some(a) = s.angle()
                && !angles.contains(&a)
            {
                angles.push(a);
            }
        }
        let layout = AugmentedLayout::new(state_dim, 0, &angles)?;
        let input_idx = layout.indices(&inputs)?;
        if policy.input_dim() != inputs.len() {
            return Err(CoreError::DimensionMismatch {
                what: "policy input",
                expected: inputs.len(),
                got: policy.input_dim(),
            });
        }
        if let Some(q) = &squash {
            let u = policy.output_dim();
            if q.input_dim() != u || q.output_dim() != u {
                return Err(CoreError::DimensionMismatch {
                    what: "squashing block",
                    expected: u,
                    got: q.input_dim(),
                });
            }
        }
        let trig = layout.trig()?;
        Ok(Self {
            inputs,
            policy,
            squash,
            state_dim,
            layout,
            trig,
            input_idx,
        })
    }

    /// PILCO's convention: the policy sees the non-angle states and
    /// (sin θ, cos θ) of each of `angles` ([`trig_inputs`]).
    pub fn with_angle_features(
        state_dim: usize,
        angles: &[usize],
        policy: BoxedPolicy,
        squash: Option<BoxedBlock>,
    ) -> Result<Self, CoreError> {
        Self::new(state_dim, trig_inputs(state_dim, angles), policy, squash)
    }

    /// The policy input, as a selection of [x; t].
    pub fn inputs(&self) -> &[Source] {
        &self.inputs
    }

    /// An independent copy (same structure and parameters), for a policy
    /// optimisation on another thread; `None` if the policy or the
    /// squashing block cannot be copied ([`GaussianBlock::boxed_copy`]).
    pub fn replicate(&self) -> Option<Controller> {
        let policy = self.policy.boxed_param_copy()?;
        let squash = match &self.squash {
            Some(q) => Some(q.boxed_copy()?),
            None => None,
        };
        Some(Controller {
            inputs: self.inputs.clone(),
            policy,
            squash,
            state_dim: self.state_dim,
            layout: self.layout.clone(),
            trig: self.trig.clone(),
            input_idx: self.input_idx.clone(),
        })
    }

    /// The angle states the policy reads through sin/cos, in order of first
    /// appearance in [`Self::inputs`].
    pub fn angles(&self) -> &[usize] {
        self.layout.angles()
    }

    /// The policy block (for reporting its parameters).
    pub fn policy(&self) -> &dyn ParametricBlock {
        self.policy.as_ref()
    }

    /// The deterministic action at a known state (zero input covariance).
    pub fn act(&self, x: &DVector<f64>) -> Result<DVector<f64>, CoreError> {
        let d = self.state_dim;
        Ok(self.moments(x, &DMatrix::zeros(d, d))?.mean)
    }

    /// Policy and squashing at p ~ N(m_p, s_p): (M_u, S_u, C_policy C_squash).
    fn policy_and_squash(
        &self,
        mp: &Dv,
        sp: &Dv,
        param_offset: Option<usize>,
    ) -> Result<(Dv, Dv, Dv), CoreError> {
        let (mt, mut st, ct) = match param_offset {
            Some(off) => through_parametric(self.policy.as_ref(), mp, sp, off)?,
            None => through(self.policy.as_ref(), mp, sp, true)?,
        };
        st.symmetrise();
        match &self.squash {
            Some(q) => {
                let (mu, mut su, cs) = through(q.as_ref(), &mt, &st, true)?;
                su.symmetrise();
                Ok((mu, su, ct.mul(&cs)))
            }
            None => Ok((mt, st, ct)),
        }
    }

    /// The action from the joint over v = [x; t] (layout `v`, whose angles
    /// include [`Self::angles`]): p = v at the inputs' indices, then
    /// (M_u, S_u, C_pu) by [`Self::policy_and_squash`] and
    /// cov(v, u) = S_v[:, p] C_pu (MATH.md §3). Returns (M_u, S_u, cov(v, u)).
    ///
    /// With `noise` (σ² per state, D) the policy sees y = x + ε,
    /// ε ~ N(0, diag σ²), as the older PILCO `propagate.m` has it: p is read
    /// off the controller's own [y; trig(y)] with y ~ N(μ, Σ + diag σ²)
    /// (the features recomputed on the wider Gaussian), and the
    /// cross-covariance stays the noise-free S_v[:, p] C_pu (PILCO
    /// `q = S(j,i)*C`; exact for inputs that are states, since ε is
    /// independent of v; PILCO's approximation for feature inputs).
    pub(crate) fn act_on_joint(
        &self,
        v: &AugmentedLayout,
        m: &Dv,
        s: &Dv,
        param_offset: Option<usize>,
        noise: Option<&DVector<f64>>,
    ) -> Result<(Dv, Dv, Dv), CoreError> {
        let idx = v.indices(&self.inputs)?;
        let (mp, sp) = match noise {
            None => (m.select(&idx, &[0]), s.select(&idx, &idx)),
            Some(n) => {
                let x: Vec<usize> = (0..self.state_dim).collect();
                let sy = s.select(&x, &x).plus_diagonal(n);
                let (my, sy, _) = trig_joint(self.trig.as_ref(), &m.select(&x, &[0]), &sy)?;
                let p = &self.input_idx;
                (my.select(p, &[0]), sy.select(p, p))
            }
        };
        let (mu, su, cpu) = self.policy_and_squash(&mp, &sp, param_offset)?;
        let all: Vec<usize> = (0..s.v.nrows()).collect();
        let cross = s.select(&all, &idx).mul(&cpu);
        Ok((mu, su, cross))
    }

    /// [`Self::act_on_joint`] recorded on a tape (the adjoint path): the
    /// same blocks in the same order, each call's Jacobians kept for its
    /// pullback, the policy's parameter Jacobians adding to the gradient.
    pub(crate) fn act_on_tape(
        &self,
        v: &AugmentedLayout,
        tape: &mut Tape,
        m: Var,
        s: Var,
        noise: Option<&DVector<f64>>,
    ) -> Result<(Var, Var, Var), CoreError> {
        let idx = v.indices(&self.inputs)?;
        let (mp, sp) = match noise {
            None => (tape.select(m, &idx, &[0]), tape.select(s, &idx, &idx)),
            Some(n) => {
                let x: Vec<usize> = (0..self.state_dim).collect();
                let my = tape.select(m, &x, &[0]);
                let sy = tape.select(s, &x, &x);
                let sy = tape.add_diagonal(sy, n);
                let (my, sy) = trig_joint_on_tape(tape, self.trig.as_ref(), my, sy)?;
                let p = &self.input_idx;
                (tape.select(my, p, &[0]), tape.select(sy, p, p))
            }
        };
        let (mo, j, pj) = self
            .policy
            .moments_with_param_jacobians(&tape.vector(mp), tape.value(sp))?;
        let (mt, st, ct) = tape.block(mp, sp, mo, Pullback::Jacobians(Box::new(j)), Some(pj));
        let st = tape.symmetrise(st);
        let (mu, su, cpu) = match &self.squash {
            Some(q) => {
                let (mu, su, cs) = block_on_tape(tape, q.as_ref(), mt, st)?;
                let su = tape.symmetrise(su);
                (mu, su, tape.mul(ct, cs))
            }
            None => (mt, st, ct),
        };
        let all: Vec<usize> = (0..tape.value(s).nrows()).collect();
        let cross = tape.select(s, &all, &idx);
        Ok((mu, su, tape.mul(cross, cpu)))
    }

    /// x → u: features of x, the selection p, policy and squashing;
    /// C = C_xp C_pu with C_xp = [I_D | C_t] at p's columns.
    fn chain(
        &self,
        m: &Dv,
        s: &Dv,
        param_offset: Option<usize>,
    ) -> Result<(Dv, Dv, Dv), CoreError> {
        let n = m.n();
        let d = self.state_dim;
        let eye = Dv::constant(DMatrix::identity(d, d), n);
        let (mv, sv, ct) = trig_joint(self.trig.as_ref(), m, s)?;
        let cv = match ct {
            None => eye,
            Some(ct) => Dv::grid(&[&[&eye, &ct]]),
        };
        let idx = &self.input_idx;
        let mp = mv.select(idx, &[0]);
        let sp = sv.select(idx, idx);
        let (mu, su, cpu) = self.policy_and_squash(&mp, &sp, param_offset)?;
        let rows: Vec<usize> = (0..d).collect();
        Ok((mu, su, cv.select(&rows, idx).mul(&cpu)))
    }
}

impl GaussianBlock for Controller {
    fn input_dim(&self) -> usize {
        self.state_dim
    }

    fn output_dim(&self) -> usize {
        self.policy.output_dim()
    }

    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        tracked_moments(self.state_dim, m, s, |tm, ts| self.chain(tm, ts, None))
    }

    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        tracked_jacobians(self.state_dim, m, s, |tm, ts| self.chain(tm, ts, None))
    }

    fn moments_with_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        _want_io: bool,
    ) -> Result<(Moments, Tangents), CoreError> {
        tracked_tangents(self.state_dim, m, s, dm, ds, |tm, ts| {
            self.chain(tm, ts, None)
        })
    }
}

impl ParametricBlock for Controller {
    fn n_params(&self) -> usize {
        self.policy.n_params()
    }

    fn params(&self) -> DVector<f64> {
        self.policy.params()
    }

    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError> {
        self.policy.set_params(p)
    }

    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError> {
        let a = self.state_dim;
        check_input(a, m, s)?;
        let off = a + a * a;
        let p = self.n_params();
        let (dm, ds) = Dv::seed_input(m, s, off + p);
        let (mean, cov, io) = self.chain(&dm, &ds, Some(off))?;
        let j = input_jacobians(&mean, &cov, &io, a);
        let pj = ParamJacobians {
            dmean_dp: mean.d.columns(off, p).into_owned(),
            dcov_dp: cov.d.columns(off, p).into_owned(),
            dio_dp: io.d.columns(off, p).into_owned(),
        };
        Ok((to_moments(mean, cov, io), j, pj))
    }

    /// The k directions pushed through features, policy and squashing
    /// directly (no (D + D²)-column Jacobians in between).
    fn moments_with_param_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        param_offset: usize,
    ) -> Result<(Moments, Tangents), CoreError> {
        tracked_tangents(self.state_dim, m, s, dm, ds, |tm, ts| {
            self.chain(tm, ts, Some(param_offset))
        })
    }
}

// ---------------------------------------------------------------------------
// The propagator.

/// One predicted step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepPrediction {
    /// x_{t+1} ~ N(μ', Σ') (D, D × D).
    pub next: Gaussian,
    /// u_t ~ N(M_u, S_u) (U, U × U).
    pub action: Gaussian,
    /// cov(x_t, u_t) (D × U).
    pub state_action_cov: DMatrix<f64>,
}

/// Jacobians of one step (block layout of [`super::moments`]; Σ entries
/// independent, column i + D·j for Σ_ij).
#[derive(Debug, Clone, PartialEq)]
pub struct StepJacobians {
    /// dμ'/dμ, D × D.
    pub dmean_dmean: DMatrix<f64>,
    /// dμ'/dΣ, D × D².
    pub dmean_dcov: DMatrix<f64>,
    /// dΣ'/dμ, D² × D.
    pub dcov_dmean: DMatrix<f64>,
    /// dΣ'/dΣ, D² × D².
    pub dcov_dcov: DMatrix<f64>,
    /// dμ'/dψ, D × P.
    pub dmean_dparams: DMatrix<f64>,
    /// dΣ'/dψ, D² × P.
    pub dcov_dparams: DMatrix<f64>,
}

/// A predicted trajectory of H steps from x_0.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Trajectory {
    /// x_0 … x_H (H + 1 Gaussians).
    pub states: Vec<Gaussian>,
    /// u_0 … u_{H−1} (H Gaussians).
    pub actions: Vec<Gaussian>,
    /// E[c(x_t)] for t = 0 … H (empty without a cost).
    pub cost_mean: Vec<f64>,
    /// Var[c(x_t)] for t = 0 … H (empty without a cost).
    pub cost_var: Vec<f64>,
}

impl Trajectory {
    /// Predicted cost-to-go Σ_{t=1..H} E[c(x_t)] = J (MATH.md §6).
    pub fn cost_to_go(&self) -> f64 {
        self.cost_mean.iter().skip(1).sum()
    }

    /// Σ_{t=1..H} std[c(x_t)]: the standard deviation of the cost-to-go if
    /// the per-step costs were perfectly correlated — an upper bound on the
    /// true spread (cross-time covariances of the costs are not propagated).
    pub fn cost_to_go_std_bound(&self) -> f64 {
        self.cost_var
            .iter()
            .skip(1)
            .map(|v| v.max(0.0).sqrt())
            .sum()
    }
}

/// J(ψ), dJ/dψ (P) and the trajectory they were computed on.
#[derive(Debug, Clone, PartialEq)]
pub struct ValueGradient {
    pub value: f64,
    pub gradient: DVector<f64>,
    pub trajectory: Trajectory,
}

impl ValueGradient {
    /// J, dJ/dψ and their trajectory, or an error if J or any entry of
    /// dJ/dψ is not finite (where the adjoint pass and its forward
    /// reference both end).
    fn checked(
        value: f64,
        gradient: DVector<f64>,
        trajectory: Trajectory,
    ) -> Result<Self, CoreError> {
        if !value.is_finite() || gradient.iter().any(|g| !g.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "value gradient",
            });
        }
        Ok(Self {
            value,
            gradient,
            trajectory,
        })
    }
}

/// Composes a dynamics model, a controller and (optionally) a cost into
/// PILCO's multi-step prediction.
pub struct Propagator<'a> {
    dynamics: &'a dyn Dynamics,
    policy: &'a Controller,
    cost: Option<&'a dyn GaussianBlock>,
    /// w = [x; t; u], t covering the model's and the controller's angles.
    layout: AugmentedLayout,
    trig: Option<TrigFeatures>,
    /// σ² per state of the noise on the policy's view of x
    /// ([`Self::with_policy_input_noise`]); `None`: the policy sees x.
    policy_input_noise: Option<DVector<f64>>,
}

impl<'a> Propagator<'a> {
    /// Checks dimensions: policy D → U, dynamics (D + U) → D, cost D → 1,
    /// and builds the layout of the augmented state w = [x; t; u] whose
    /// features t cover the model's angles (first, in its order) and the
    /// controller's.
    pub fn new(
        dynamics: &'a dyn Dynamics,
        policy: &'a Controller,
        cost: Option<&'a dyn GaussianBlock>,
    ) -> Result<Self, CoreError> {
        let d = dynamics.state_dim();
        let u = dynamics.action_dim();
        let checks = [
            ("dynamics input", d + u, dynamics.input_dim()),
            ("dynamics output", d, dynamics.output_dim()),
            ("policy input", d, policy.input_dim()),
            ("policy output", u, policy.output_dim()),
        ];
        for (what, expected, got) in checks {
            if expected != got {
                return Err(CoreError::DimensionMismatch {
                    what,
                    expected,
                    got,
                });
            }
        }
        if let Some(c) = cost
            && (c.input_dim() != d || c.output_dim() != 1)
        {
            return Err(CoreError::DimensionMismatch {
                what: "cost block input",
                expected: d,
                got: c.input_dim(),
            });
        }
        let layout = AugmentedLayout::covering(d, u, &dynamics.feature_angles(), policy.angles())?;
        let trig = layout.trig()?;
        Ok(Self {
            dynamics,
            policy,
            cost,
            layout,
            trig,
            policy_input_noise: None,
        })
    }

    /// The policy sees y = x + ε, ε ~ N(0, diag `var`) (D), at every step
    /// of the prediction ([`Controller::act_on_joint`]): its action's
    /// moments are taken at N(μ, Σ + diag var), the cross-covariance with
    /// the state stays the noise-free one. The learning loop passes half the
    /// model's learned measurement noise
    /// ([`crate::core::dynamics::DynamicsModel::measurement_noise_var`] / 2,
    /// the older PILCO `propagate.m`'s `S + diag(exp(2 hyp)/2)`). An error
    /// unless `var` has D finite, non-negative entries.
    pub fn with_policy_input_noise(mut self, var: DVector<f64>) -> Result<Self, CoreError> {
        let d = self.state_dim();
        if var.len() != d {
            return Err(CoreError::DimensionMismatch {
                what: "policy input noise",
                expected: d,
                got: var.len(),
            });
        }
        if let Some(bad) = var.iter().find(|v| !v.is_finite() || **v < 0.0) {
            return Err(CoreError::InvalidSpec(format!(
                "policy input noise: every variance must be finite and non-negative, got {bad}"
            )));
        }
        self.policy_input_noise = Some(var);
        Ok(self)
    }

    /// D.
    pub fn state_dim(&self) -> usize {
        self.dynamics.state_dim()
    }

    fn check_state(&self, x: &Gaussian) -> Result<(), CoreError> {
        check_input(self.state_dim(), &x.mean, &x.cov)
    }

    /// One step in tracked form (MATH.md §3 a–e, PILCO `propagate.m`);
    /// `param_offset` places the policy's parameters among the directions:
    ///
    /// a. t = trig(x) once: v = [x; t] ~ N([μ; M_t], [[Σ, Σ C_t], [·ᵀ, S_t]]);
    /// b. the controller on v: u with cov(v, u) = S_v[:, p] C_policy C_squash;
    /// c–e. w = [v; u] ~ N([m_v; M_u], [[S_v, cov(v, u)], [·ᵀ, S_u]]) to the
    ///    dynamics model ([`Dynamics::next_state`]), which takes its GP
    ///    input as a selection of w and reconstructs x_{t+1}.
    fn step_dv(
        &self,
        mu: &Dv,
        sigma: &Dv,
        param_offset: Option<usize>,
    ) -> Result<StepDv, CoreError> {
        let d = self.state_dim();
        let (m_v, s_v, _) = trig_joint(self.trig.as_ref(), mu, sigma)?;
        let (mu_u, s_u, s_vu) = self.policy.act_on_joint(
            &self.layout,
            &m_v,
            &s_v,
            param_offset,
            self.policy_input_noise.as_ref(),
        )?;
        let s_uv = s_vu.transpose();
        let m_w = Dv::grid(&[&[&m_v], &[&mu_u]]);
        let s_w = Dv::grid(&[&[&s_v, &s_vu], &[&s_uv, &s_u]]);
        let next = self
            .dynamics
            .next_state(&self.layout, &m_w.vector(), &s_w.v, &m_w.d, &s_w.d)?;
        let mean = Dv::column(&next.next.mean, next.dmean);
        let mut cov = Dv {
            v: next.next.cov,
            d: next.dcov,
        };
        cov.symmetrise();
        ensure_finite("propagated state", &mean, &cov)?;
        let rows: Vec<usize> = (0..d).collect();
        let cols: Vec<usize> = (0..s_vu.v.ncols()).collect();
        Ok(StepDv {
            mean,
            cov,
            action_mean: mu_u,
            action_cov: s_u,
            sxu: s_vu.select(&rows, &cols),
        })
    }

    /// One step x_t → x_{t+1}, moments only (MATH.md §3).
    pub fn step(&self, x: &Gaussian) -> Result<StepPrediction, CoreError> {
        self.check_state(x)?;
        let d = self.state_dim();
        let s = self.step_dv(
            &Dv::column(&x.mean, DMatrix::zeros(d, 0)),
            &Dv::constant(x.cov.clone(), 0),
            None,
        )?;
        Ok(s.prediction())
    }

    /// One step with dμ'/dμ, dμ'/dΣ, dΣ'/dμ, dΣ'/dΣ, dμ'/dψ, dΣ'/dψ.
    pub fn step_with_jacobians(
        &self,
        x: &Gaussian,
    ) -> Result<(StepPrediction, StepJacobians), CoreError> {
        self.check_state(x)?;
        let d = self.state_dim();
        let off = d + d * d;
        let p = self.policy.n_params();
        let (mu, sigma) = Dv::seed_input(&x.mean, &x.cov, off + p);
        let s = self.step_dv(&mu, &sigma, Some(off))?;
        let j = StepJacobians {
            dmean_dmean: s.mean.d.columns(0, d).into_owned(),
            dmean_dcov: s.mean.d.columns(d, d * d).into_owned(),
            dcov_dmean: s.cov.d.columns(0, d).into_owned(),
            dcov_dcov: s.cov.d.columns(d, d * d).into_owned(),
            dmean_dparams: s.mean.d.columns(off, p).into_owned(),
            dcov_dparams: s.cov.d.columns(off, p).into_owned(),
        };
        Ok((s.prediction(), j))
    }

    fn cost_moments(&self, x: &Gaussian) -> Result<Option<(f64, f64)>, CoreError> {
        match self.cost {
            Some(c) => {
                let mo = c.moments(&x.mean, &x.cov)?;
                Ok(Some((mo.mean[0], mo.cov[(0, 0)])))
            }
            None => Ok(None),
        }
    }

    /// H steps from x_0 with per-step state, action and cost moments.
    pub fn trajectory(&self, x0: &Gaussian, horizon: usize) -> Result<Trajectory, CoreError> {
        self.trajectory_until(x0, horizon, &|| false)
    }

    /// [`Self::trajectory`] that checks `cancel` before every step and
    /// gives up with [`CoreError::Cancelled`] once it is true.
    pub fn trajectory_until(
        &self,
        x0: &Gaussian,
        horizon: usize,
        cancel: &dyn Fn() -> bool,
    ) -> Result<Trajectory, CoreError> {
        self.check_state(x0)?;
        let mut traj = Trajectory {
            states: vec![x0.clone()],
            actions: Vec::with_capacity(horizon),
            cost_mean: Vec::new(),
            cost_var: Vec::new(),
        };
        if let Some((m, v)) = self.cost_moments(x0)? {
            traj.cost_mean.push(m);
            traj.cost_var.push(v);
        }
        let mut x = x0.clone();
        for _ in 0..horizon {
            if cancel() {
                return Err(CoreError::Cancelled);
            }
            let s = self.step(&x)?;
            x = s.next;
            if let Some((m, v)) = self.cost_moments(&x)? {
                traj.cost_mean.push(m);
                traj.cost_var.push(v);
            }
            traj.actions.push(s.action);
            traj.states.push(x.clone());
        }
        Ok(traj)
    }

    /// J(ψ) = Σ_{t=1..H} E[c(x_t)] (needs a cost).
    pub fn value(&self, x0: &Gaussian, horizon: usize) -> Result<f64, CoreError> {
        if self.cost.is_none() {
            return Err(CoreError::InvalidSpec("the value needs a cost".into()));
        }
        let j = self.trajectory(x0, horizon)?.cost_to_go();
        if !j.is_finite() {
            return Err(CoreError::NonFinite { what: "value J" });
        }
        Ok(j)
    }

    /// Where both gradient routes start: the cost (an error without one),
    /// x_0 checked, and the trajectory holding x_0 and its cost's moments
    /// (room for `horizon` steps).
    fn value_start(
        &self,
        x0: &Gaussian,
        horizon: usize,
    ) -> Result<(&'a dyn GaussianBlock, Trajectory), CoreError> {
        let cost = self
            .cost
            .ok_or_else(|| CoreError::InvalidSpec("the value needs a cost".into()))?;
        self.check_state(x0)?;
        let mut traj = Trajectory {
            states: vec![x0.clone()],
            actions: Vec::with_capacity(horizon),
            cost_mean: Vec::with_capacity(horizon + 1),
            cost_var: Vec::with_capacity(horizon + 1),
        };
        let c0 = cost.moments(&x0.mean, &x0.cov)?;
        traj.cost_mean.push(c0.mean[0]);
        traj.cost_var.push(c0.cov[(0, 0)]);
        Ok((cost, traj))
    }

    /// J(ψ) and its exact gradient dJ/dψ (MATH.md §6) by the adjoint
    /// (reverse-mode) pass: forward, each step is recorded on a [`Tape`]
    /// with its blocks' own Jacobians; backward, from λ_H = 0,
    /// (λ_μ,t, λ_Σ,t) = pullback of step t applied to
    /// (λ_μ,t+1 + ∂E[c_t+1]/∂μ, λ_Σ,t+1 + ∂E[c_t+1]/∂Σ), and each step's
    /// policy block adds its λᵀ ∂/∂ψ to dJ/dψ. Only adjoint vectors (the
    /// size of one step's values) travel; the cost per step does not grow
    /// with P. Equal to the forward accumulation
    /// ([`Self::value_and_gradient_forward`], test-only) to round-off, and
    /// tested against central differences of J (relative error < 1e-5).
    pub fn value_and_gradient(
        &self,
        x0: &Gaussian,
        horizon: usize,
    ) -> Result<ValueGradient, CoreError> {
        let (cost, mut traj) = self.value_start(x0, horizon)?;
        let d = self.state_dim();
        let p = self.policy.n_params();
        let mut value = 0.0;
        let mut steps = Vec::with_capacity(horizon);
        let mut x = x0.clone();
        for _ in 0..horizon {
            let mut tape = Tape::default();
            let mu = tape.leaf(DMatrix::from_column_slice(d, 1, x.mean.as_slice()));
            let sigma = tape.leaf(x.cov.clone());
            let st = self.step_on_tape(&mut tape, mu, sigma)?;
            let (cm, cv, _) = block_on_tape(&mut tape, cost, st.mean, st.cov)?;
            let c = tape.value(cm)[(0, 0)];
            value += c;
            traj.cost_mean.push(c);
            traj.cost_var.push(tape.value(cv)[(0, 0)]);
            traj.actions.push(Gaussian {
                mean: tape.vector(st.action_mean),
                cov: tape.value(st.action_cov).clone(),
            });
            x = Gaussian {
                mean: tape.vector(st.mean),
                cov: tape.value(st.cov).clone(),
            };
            traj.states.push(x.clone());
            steps.push((tape, mu, sigma, st.mean, st.cov, cm));
        }
        let mut gradient = DVector::zeros(p);
        let mut lambda_mu = DMatrix::zeros(d, 1);
        let mut lambda_sigma = DMatrix::zeros(d, d);
        for (tape, mu, sigma, mean, cov, cm) in steps.iter().rev() {
            let seeds = [
                (*mean, lambda_mu),
                (*cov, lambda_sigma),
                (*cm, DMatrix::from_element(1, 1, 1.0)),
            ];
            let adj = tape.backward(&seeds, &mut gradient);
            lambda_mu = adj.get(*mu, (d, 1));
            lambda_sigma = adj.get(*sigma, (d, d));
        }
        ValueGradient::checked(value, gradient, traj)
    }

    /// One step recorded on a tape: [`Self::step_dv`]'s blocks in the same
    /// order (MATH.md §3 a–e), the dynamics model's pullback from
    /// [`Dynamics::next_state_adjoint`].
    fn step_on_tape(&self, tape: &mut Tape, mu: Var, sigma: Var) -> Result<TapeStep, CoreError> {
        let (m_v, s_v) = trig_joint_on_tape(tape, self.trig.as_ref(), mu, sigma)?;
        let (mu_u, s_u, s_vu) = self.policy.act_on_tape(
            &self.layout,
            tape,
            m_v,
            s_v,
            self.policy_input_noise.as_ref(),
        )?;
        let s_uv = tape.transpose(s_vu);
        let m_w = tape.grid(&[&[m_v], &[mu_u]]);
        let s_w = tape.grid(&[&[s_v, s_vu], &[s_uv, s_u]]);
        let (next, adjoint) =
            self.dynamics
                .next_state_adjoint(&self.layout, &tape.vector(m_w), tape.value(s_w))?;
        let (mean, cov) = tape.dynamics(m_w, s_w, &next.mean, next.cov, adjoint);
        let cov = tape.symmetrise(cov);
        if tape
            .value(mean)
            .iter()
            .chain(tape.value(cov).iter())
            .any(|x| !x.is_finite())
        {
            return Err(CoreError::NonFinite {
                what: "propagated state",
            });
        }
        Ok(TapeStep {
            mean,
            cov,
            action_mean: mu_u,
            action_cov: s_u,
        })
    }

    /// J(ψ) and dJ/dψ by forward accumulation of dμ_t/dψ and dΣ_t/dψ
    /// through every step (the paper's eq. 12, P directions carried from
    /// step to step); dJ/dψ = Σ_t ∂E[c_t]/∂μ_t dμ_t/dψ + ∂E[c_t]/∂Σ_t dΣ_t/dψ.
    /// The reference of the adjoint [`Self::value_and_gradient`].
    #[cfg(test)]
    pub(crate) fn value_and_gradient_forward(
        &self,
        x0: &Gaussian,
        horizon: usize,
    ) -> Result<ValueGradient, CoreError> {
        let (cost, mut traj) = self.value_start(x0, horizon)?;
        let d = self.state_dim();
        let p = self.policy.n_params();
        let mut mu = Dv::column(&x0.mean, DMatrix::zeros(d, p));
        let mut sigma = Dv::constant(x0.cov.clone(), p);
        let mut value = 0.0;
        let mut gradient = DVector::zeros(p);
        for _ in 0..horizon {
            let s = self.step_dv(&mu, &sigma, Some(0))?;
            traj.actions.push(Gaussian {
                mean: s.action_mean.vector(),
                cov: s.action_cov.v.clone(),
            });
            mu = s.mean;
            sigma = s.cov;
            traj.states.push(Gaussian {
                mean: mu.vector(),
                cov: sigma.v.clone(),
            });
            let (cm, cv, _) = through(cost, &mu, &sigma, false)?;
            value += cm.v[(0, 0)];
            gradient += cm.d.row(0).transpose();
            traj.cost_mean.push(cm.v[(0, 0)]);
            traj.cost_var.push(cv.v[(0, 0)]);
        }
        ValueGradient::checked(value, gradient, traj)
    }
}

/// The values of one step on its tape.
struct TapeStep {
    mean: Var,
    cov: Var,
    action_mean: Var,
    action_cov: Var,
}

struct StepDv {
    mean: Dv,
    cov: Dv,
    action_mean: Dv,
    action_cov: Dv,
    sxu: Dv,
}

impl StepDv {
    fn prediction(&self) -> StepPrediction {
        StepPrediction {
            next: Gaussian {
                mean: self.mean.vector(),
                cov: self.cov.v.clone(),
            },
            action: Gaussian {
                mean: self.action_mean.vector(),
                cov: self.action_cov.v.clone(),
            },
            state_action_cov: self.sxu.v.clone(),
        }
    }
}

/// H-step prediction under an open-loop action sequence: u_t ~ actions[t],
/// independent of x_t (cov(x_t, u_t) = 0). Costs as in
/// [`Propagator::trajectory`] when a cost is given.
pub fn predict_open_loop(
    dynamics: &dyn Dynamics,
    x0: &Gaussian,
    actions: &[Gaussian],
    cost: Option<&dyn GaussianBlock>,
) -> Result<Trajectory, CoreError> {
    let d = dynamics.state_dim();
    let u = dynamics.action_dim();
    check_input(d, &x0.mean, &x0.cov)?;
    let cost_of = |x: &Gaussian| -> Result<Option<(f64, f64)>, CoreError> {
        match cost {
            Some(c) => {
                let mo = c.moments(&x.mean, &x.cov)?;
                Ok(Some((mo.mean[0], mo.cov[(0, 0)])))
            }
            None => Ok(None),
        }
    };
    let mut traj = Trajectory {
        states: vec![x0.clone()],
        actions: actions.to_vec(),
        cost_mean: Vec::new(),
        cost_var: Vec::new(),
    };
    if let Some((m, v)) = cost_of(x0)? {
        traj.cost_mean.push(m);
        traj.cost_var.push(v);
    }
    let mut x = x0.clone();
    for a in actions {
        check_input(u, &a.mean, &a.cov)?;
        let mut m = DVector::zeros(d + u);
        m.rows_mut(0, d).copy_from(&x.mean);
        m.rows_mut(d, u).copy_from(&a.mean);
        let mut s = DMatrix::zeros(d + u, d + u);
        s.view_mut((0, 0), (d, d)).copy_from(&x.cov);
        s.view_mut((d, d), (u, u)).copy_from(&a.cov);
        let mo = dynamics.moments(&m, &s)?;
        let cov = (&mo.cov + mo.cov.transpose()) * 0.5;
        x = Gaussian { mean: mo.mean, cov };
        if x.mean.iter().chain(x.cov.iter()).any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "propagated state",
            });
        }
        if let Some((cm, cv)) = cost_of(&x)? {
            traj.cost_mean.push(cm);
            traj.cost_var.push(cv);
        }
        traj.states.push(x.clone());
    }
    Ok(traj)
}

mod adjoint;

#[cfg(test)]
pub(crate) mod test_blocks;

#[cfg(test)]
pub(crate) mod adjoint_tests;

#[cfg(test)]
mod policy_input_noise_tests;

#[cfg(test)]
pub(crate) mod tests;

/// PILCO's propagation re-derived directly (test-only), the reference of the
/// propagation tests on trained models (the experiment layer's
/// `core_tests::propagate_reference`, outside the core).
#[cfg(test)]
pub(crate) mod reference;
