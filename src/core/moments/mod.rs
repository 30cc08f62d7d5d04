//! Gaussian-input blocks: the one interface every numerical block shares
//! (PILCO's `gp0d.m`, `gSin.m`, `conlin.m` convention).
//!
//! A block maps an input z ~ N(m, s) (m: A, s: A × A) to the moments of its
//! output f (E): mean M (E), covariance S (E × E) and the input–output
//! matrix C = s⁻¹ cov(z, f) (A × E). Jacobians treat the entries of s as
//! independent (the caller symmetrises) and flatten matrices column-major:
//! entry (i, j) of an r × c matrix has index i + r·j. So
//!
//! | Jacobian   | shape        |
//! |------------|--------------|
//! | dM/dm      | E × A        |
//! | dM/ds      | E × A²       |
//! | dS/dm      | E² × A       |
//! | dS/ds      | E² × A²      |
//! | dC/dm      | (A·E) × A    |
//! | dC/ds      | (A·E) × A²   |
//!
//! and parameter Jacobians (policies) have P columns.

use nalgebra::{DMatrix, DVector, DVectorView};

use super::CoreError;

/// A Gaussian N(mean, cov).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Gaussian {
    pub mean: DVector<f64>,
    pub cov: DMatrix<f64>,
}

/// The moments of a block's output at a Gaussian input.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    /// M (E).
    pub mean: DVector<f64>,
    /// S (E × E).
    pub cov: DMatrix<f64>,
    /// C = s⁻¹ cov(z, f) (A × E).
    pub io: DMatrix<f64>,
}

/// Jacobians of [`Moments`] with respect to the input mean m and covariance s.
#[derive(Debug, Clone, PartialEq)]
pub struct InputJacobians {
    pub dmean_dm: DMatrix<f64>,
    pub dmean_ds: DMatrix<f64>,
    pub dcov_dm: DMatrix<f64>,
    pub dcov_ds: DMatrix<f64>,
    pub dio_dm: DMatrix<f64>,
    pub dio_ds: DMatrix<f64>,
}

impl InputJacobians {
    /// All-zero Jacobians for input dimension A and output dimension E.
    pub fn zeros(a: usize, e: usize) -> Self {
        Self {
            dmean_dm: DMatrix::zeros(e, a),
            dmean_ds: DMatrix::zeros(e, a * a),
            dcov_dm: DMatrix::zeros(e * e, a),
            dcov_ds: DMatrix::zeros(e * e, a * a),
            dio_dm: DMatrix::zeros(a * e, a),
            dio_ds: DMatrix::zeros(a * e, a * a),
        }
    }
}

/// One non-zero entry (row, column, value) of a Jacobian matrix.
pub type Entry = (usize, usize, f64);

/// [`InputJacobians`] of input dimension A and output dimension E as
/// lists of non-zero entries, rows and columns indexed as there;
/// entries at the same place add up. For blocks whose dense Jacobians
/// are nearly all zero (their (A·E) × A² dC/ds alone would be zeroed and
/// multiplied at every step).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SparseJacobians {
    pub a: usize,
    pub e: usize,
    /// dM/dm, dS/dm, dC/dm.
    pub dm: [Vec<Entry>; 3],
    /// dM/ds, dS/ds, dC/ds.
    pub ds: [Vec<Entry>; 3],
}

impl SparseJacobians {
    /// No entries yet.
    pub fn new(a: usize, e: usize) -> Self {
        Self {
            a,
            e,
            ..Self::default()
        }
    }

    /// The dense Jacobians (entries added in their order).
    pub fn to_dense(&self) -> InputJacobians {
        let mut j = InputJacobians::zeros(self.a, self.e);
        let [mm, cm, im] = &self.dm;
        let [ms, cs, is] = &self.ds;
        for (list, out) in [
            (mm, &mut j.dmean_dm),
            (cm, &mut j.dcov_dm),
            (im, &mut j.dio_dm),
            (ms, &mut j.dmean_ds),
            (cs, &mut j.dcov_ds),
            (is, &mut j.dio_ds),
        ] {
            for &(r, c, v) in list {
                out[(r, c)] += v;
            }
        }
        j
    }

    /// As [`InputJacobians::pullback`]: m̄ = J_mᵀ ō, s̄ = J_sᵀ ō summed
    /// over the given adjoints, one multiply–add per entry.
    pub fn pullback(
        &self,
        mbar: Option<&DMatrix<f64>>,
        sbar: Option<&DMatrix<f64>>,
        cbar: Option<&DMatrix<f64>>,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let a = self.a;
        let mut gm = DVector::zeros(a);
        let mut gs = DMatrix::zeros(a, a);
        for (k, o) in [mbar, sbar, cbar].into_iter().enumerate() {
            let Some(o) = o else { continue };
            let o = o.as_slice();
            for &(r, c, v) in &self.dm[k] {
                gm[c] += v * o[r];
            }
            let gs = gs.as_mut_slice();
            for &(r, c, v) in &self.ds[k] {
                gs[c] += v * o[r];
            }
        }
        (gm, gs)
    }
}

/// Identity directions of an input (m, s) of dimension A among `k ≥ A + A²`
/// directions: m's entries are directions 0..A (`dm`, A × k), vec s's
/// entries (column-major) directions A..A + A² (`ds`, A² × k).
pub fn identity_directions(a: usize, k: usize) -> (DMatrix<f64>, DMatrix<f64>) {
    let mut dm = DMatrix::zeros(a, k);
    for i in 0..a {
        dm[(i, i)] = 1.0;
    }
    let mut ds = DMatrix::zeros(a * a, k);
    for i in 0..a * a {
        ds[(i, a + i)] = 1.0;
    }
    (dm, ds)
}

impl InputJacobians {
    /// The Jacobians read off derivatives of the moments along
    /// [`identity_directions`] (columns 0..A: d/dm, A..A + A²: d/ds).
    pub fn from_identity_directions(
        dmean: &DMatrix<f64>,
        dcov: &DMatrix<f64>,
        dio: &DMatrix<f64>,
        a: usize,
    ) -> Self {
        let a2 = a * a;
        Self {
            dmean_dm: dmean.columns(0, a).into_owned(),
            dmean_ds: dmean.columns(a, a2).into_owned(),
            dcov_dm: dcov.columns(0, a).into_owned(),
            dcov_ds: dcov.columns(a, a2).into_owned(),
            dio_dm: dio.columns(0, a).into_owned(),
            dio_ds: dio.columns(a, a2).into_owned(),
        }
    }

    /// Derivatives of the moments along k input directions: `dm` (A × k)
    /// and `ds` (A² × k, column j = vec of ds in direction j, column-major)
    /// give dM = J_m dm + J_s ds and likewise for S and C (the chain rule of
    /// MATH.md §6). With `want_io = false` the C part is left zero.
    pub fn contract(
        &self,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        want_io: bool,
    ) -> Result<Tangents, CoreError> {
        let a = self.dmean_dm.ncols();
        check_directions(a, dm, ds)?;
        let k = dm.ncols();
        let prod = |jm: &DMatrix<f64>, js: &DMatrix<f64>| {
            let mut out = DMatrix::zeros(jm.nrows(), k);
            out.gemm(1.0, jm, dm, 0.0);
            out.gemm(1.0, js, ds, 1.0);
            out
        };
        Ok(Tangents {
            dmean: prod(&self.dmean_dm, &self.dmean_ds),
            dcov: prod(&self.dcov_dm, &self.dcov_ds),
            dio: if want_io {
                prod(&self.dio_dm, &self.dio_ds)
            } else {
                DMatrix::zeros(self.dio_dm.nrows(), k)
            },
        })
    }
}

impl InputJacobians {
    /// The vector–Jacobian product, the transpose of [`Self::contract`]
    /// (reverse mode, MATH.md §6): for adjoints M̄ (E × 1), S̄ (E × E) and
    /// C̄ (A × E) of the outputs, m̄ = J_{M,m}ᵀ M̄ + J_{S,m}ᵀ vec S̄ +
    /// J_{C,m}ᵀ vec C̄ (A) and vec s̄ likewise with the s-Jacobians
    /// (A × A, entries independent). A missing adjoint counts as zero.
    pub fn pullback(
        &self,
        mbar: Option<&DMatrix<f64>>,
        sbar: Option<&DMatrix<f64>>,
        cbar: Option<&DMatrix<f64>>,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let a = self.dmean_dm.ncols();
        let mut gm = DVector::zeros(a);
        let mut gs = DVector::zeros(a * a);
        let parts = [
            (mbar, &self.dmean_dm, &self.dmean_ds),
            (sbar, &self.dcov_dm, &self.dcov_ds),
            (cbar, &self.dio_dm, &self.dio_ds),
        ];
        for (o, jm, js) in parts {
            let Some(o) = o else { continue };
            let v = DVectorView::from_slice(o.as_slice(), o.len());
            gm.gemv_tr(1.0, jm, &v, 1.0);
            gs.gemv_tr(1.0, js, &v, 1.0);
        }
        (gm, DMatrix::from_column_slice(a, a, gs.as_slice()))
    }
}

/// The vector–Jacobian product of a block at one input (reverse mode,
/// MATH.md §6): adjoints (M̄, S̄, C̄) of its outputs to (m̄, s̄) of its
/// input, the transpose of the block's Jacobians (entries of s
/// independent, as in [`InputJacobians`]).
///
/// Leaves keep their Jacobians (small at a leaf's own size); composites
/// pull back through their parts, so a chain of blocks never forms the
/// product of its parts' E² × A² Jacobians (`compose.rs`: [`compose::Chain`],
/// [`compose::Augment`]).
#[derive(Debug, Clone)]
pub enum Pullback {
    /// Through the block's Jacobians ([`InputJacobians::pullback`]).
    Jacobians(Box<InputJacobians>),
    /// Jacobians kept as their non-zero entries ([`SparseJacobians`]; the
    /// trigonometric blocks, `trig.rs`, whose outputs each depend on one
    /// or two inputs): the same transpose without the dense matrices.
    Sparse(Box<SparseJacobians>),
    /// A linear map y = W z + b (`linear.rs`; W: E × A): m̄ = Wᵀ M̄,
    /// s̄ = Wᵀ S̄ W, and C = Wᵀ does not depend on (m, s), so C̄ adds
    /// nothing. The transpose of its Jacobians (dM/dm = W, dS/ds = W ⊗ W)
    /// without forming their E² × A² and A·E × A² matrices.
    Linear(DMatrix<f64>),
    /// g ∘ f with C = C₁ C₂ (C₁: A × E₁, C₂: E₁ × E₂): C̄₁ = C̄ C₂ᵀ,
    /// C̄₂ = C₁ᵀ C̄; g's pullback gives (M̄₁, S̄₁), S̄₁ symmetrised (S₁ was),
    /// then f's.
    Chain {
        first: Box<Pullback>,
        second: Box<Pullback>,
        c1: DMatrix<f64>,
        c2: DMatrix<f64>,
    },
    /// [x; f(x_I)] with cross block X = s_{:,I} C_f and C = [I | P_I C_f]:
    /// m̄ = M̄_x, s̄ = S̄_xx + X̄ C_fᵀ at columns I, with
    /// X̄ = S̄_{x,f} + S̄_{f,x}ᵀ; f's adjoints M̄_f, S̄_ff and
    /// C̄_f = s_{:,I}ᵀ X̄ + C̄_{I,f} through f's pullback, scattered to I.
    Augment {
        indices: Vec<usize>,
        /// s_{:,I} (A × |I|).
        s_i: DMatrix<f64>,
        /// C_f (|I| × E).
        cf: DMatrix<f64>,
        inner: Box<Pullback>,
    },
}

impl Pullback {
    /// (m̄ (A), s̄ (A × A)) from the outputs' adjoints M̄ (E × 1), S̄
    /// (E × E), C̄ (A × E); a missing adjoint counts as zero.
    pub fn apply(
        &self,
        mbar: Option<&DMatrix<f64>>,
        sbar: Option<&DMatrix<f64>>,
        cbar: Option<&DMatrix<f64>>,
    ) -> (DVector<f64>, DMatrix<f64>) {
        match self {
            Pullback::Jacobians(j) => j.pullback(mbar, sbar, cbar),
            Pullback::Sparse(j) => j.pullback(mbar, sbar, cbar),
            Pullback::Linear(w) => {
                let a = w.ncols();
                let mut gm = DVector::zeros(a);
                if let Some(mb) = mbar {
                    let v = DVectorView::from_slice(mb.as_slice(), mb.len());
                    gm.gemv_tr(1.0, w, &v, 0.0);
                }
                let gs = match sbar {
                    Some(sb) => w.tr_mul(&(sb * w)),
                    None => DMatrix::zeros(a, a),
                };
                (gm, gs)
            }
            Pullback::Chain {
                first,
                second,
                c1,
                c2,
            } => {
                let c2bar = cbar.map(|c| c1.tr_mul(c));
                let c1bar = cbar.map(|c| c * c2.transpose());
                let (m1, s1) = second.apply(mbar, sbar, c2bar.as_ref());
                let s1 = (&s1 + s1.transpose()) * 0.5;
                let m1 = DMatrix::from_column_slice(m1.len(), 1, m1.as_slice());
                first.apply(Some(&m1), Some(&s1), c1bar.as_ref())
            }
            Pullback::Augment {
                indices,
                s_i,
                cf,
                inner,
            } => {
                let (a, e, b) = (s_i.nrows(), cf.ncols(), indices.len());
                let mut gm = DVector::zeros(a);
                let mut gs = DMatrix::zeros(a, a);
                let mut mf = DMatrix::zeros(e, 1);
                let mut sf = DMatrix::zeros(e, e);
                let mut cfbar = DMatrix::zeros(b, e);
                if let Some(mb) = mbar {
                    for r in 0..a {
                        gm[r] = mb[r];
                    }
                    for c in 0..e {
                        mf[c] = mb[a + c];
                    }
                }
                if let Some(sb) = sbar {
                    gs.copy_from(&sb.view((0, 0), (a, a)));
                    sf.copy_from(&sb.view((a, a), (e, e)));
                    let xbar = sb.view((0, a), (a, e)) + sb.view((a, 0), (e, a)).transpose();
                    let g = &xbar * cf.transpose();
                    for (k, &ik) in indices.iter().enumerate() {
                        for r in 0..a {
                            gs[(r, ik)] += g[(r, k)];
                        }
                    }
                    cfbar.gemm_tr(1.0, s_i, &xbar, 0.0);
                }
                if let Some(cb) = cbar {
                    for (k, &ik) in indices.iter().enumerate() {
                        for c in 0..e {
                            cfbar[(k, c)] += cb[(ik, a + c)];
                        }
                    }
                }
                let (mi, si) = inner.apply(Some(&mf), Some(&sf), Some(&cfbar));
                for (p, &ip) in indices.iter().enumerate() {
                    gm[ip] += mi[p];
                    for (q, &iq) in indices.iter().enumerate() {
                        gs[(ip, iq)] += si[(p, q)];
                    }
                }
                (gm, gs)
            }
        }
    }
}

impl ParamJacobians {
    /// Adds ψ̄ = J_{M,ψ}ᵀ M̄ + J_{S,ψ}ᵀ vec S̄ + J_{C,ψ}ᵀ vec C̄ to `grad`
    /// (P), as [`InputJacobians::pullback`].
    pub fn pullback_into(
        &self,
        mbar: Option<&DMatrix<f64>>,
        sbar: Option<&DMatrix<f64>>,
        cbar: Option<&DMatrix<f64>>,
        grad: &mut DVector<f64>,
    ) {
        for (o, jp) in [
            (mbar, &self.dmean_dp),
            (sbar, &self.dcov_dp),
            (cbar, &self.dio_dp),
        ] {
            if let Some(o) = o {
                let v = DVectorView::from_slice(o.as_slice(), o.len());
                grad.gemv_tr(1.0, jp, &v, 1.0);
            }
        }
    }
}

/// Derivatives of [`Moments`] along k directions of the input (forward
/// mode): column j of each matrix is the derivative in direction j, the
/// rows flattened as in the Jacobians (E, E², A·E rows).
#[derive(Debug, Clone, PartialEq)]
pub struct Tangents {
    /// E × k.
    pub dmean: DMatrix<f64>,
    /// E² × k.
    pub dcov: DMatrix<f64>,
    /// (A·E) × k (zero when the caller did not ask for it).
    pub dio: DMatrix<f64>,
}

/// Checks input directions: `dm` A × k and `ds` A² × k.
pub(crate) fn check_directions(
    a: usize,
    dm: &DMatrix<f64>,
    ds: &DMatrix<f64>,
) -> Result<(), CoreError> {
    if dm.nrows() != a {
        return Err(CoreError::DimensionMismatch {
            what: "mean directions",
            expected: a,
            got: dm.nrows(),
        });
    }
    if ds.nrows() != a * a || ds.ncols() != dm.ncols() {
        return Err(CoreError::DimensionMismatch {
            what: "covariance directions",
            expected: a * a,
            got: ds.nrows(),
        });
    }
    Ok(())
}

/// Jacobians of [`Moments`] with respect to a block's P parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamJacobians {
    /// E × P.
    pub dmean_dp: DMatrix<f64>,
    /// E² × P.
    pub dcov_dp: DMatrix<f64>,
    /// (A·E) × P.
    pub dio_dp: DMatrix<f64>,
}

/// A block mapping a Gaussian input to the moments of its output.
pub trait GaussianBlock {
    /// A.
    fn input_dim(&self) -> usize;
    /// E.
    fn output_dim(&self) -> usize;
    /// Moments only (the cheap path for predictions).
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError>;
    /// Moments and their Jacobians with respect to (m, s).
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError>;
    /// Moments and their derivatives along k given input directions
    /// (`dm`: A × k, `ds`: A² × k; see [`InputJacobians::contract`]). The
    /// default contracts the full Jacobians; blocks whose internal chain
    /// rule is cheaper in k directions than in A + A² (dynamics models)
    /// override it. `want_io = false` allows skipping C's derivatives.
    fn moments_with_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        want_io: bool,
    ) -> Result<(Moments, Tangents), CoreError> {
        let (mo, j) = self.moments_with_jacobians(m, s)?;
        let t = j.contract(dm, ds, want_io)?;
        Ok((mo, t))
    }

    /// Moments and their [`Pullback`] (the reverse-mode counterpart of
    /// [`Self::moments_with_jacobians`]). The default keeps the Jacobians;
    /// composites pull back through their parts.
    fn moments_with_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, Pullback), CoreError> {
        let (mo, j) = self.moments_with_jacobians(m, s)?;
        Ok((mo, Pullback::Jacobians(Box::new(j))))
    }

    /// An independent copy of the block, for a computation on another
    /// thread (the controller of a parallel policy start); `None` (the
    /// default) if the block cannot be copied, and the caller stays serial.
    fn boxed_copy(&self) -> Option<Box<dyn GaussianBlock + Send + Sync>> {
        None
    }
}

/// A block with tunable parameters ψ (policies).
pub trait ParametricBlock: GaussianBlock {
    /// P.
    fn n_params(&self) -> usize;
    /// ψ (P), in the block's optimisation coordinates.
    fn params(&self) -> DVector<f64>;
    /// Replaces ψ.
    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError>;
    /// Moments with Jacobians with respect to (m, s) and ψ.
    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError>;
    /// Moments and their derivatives along k directions: the input moves
    /// by `dm` (A × k), `ds` (A² × k) and, in directions
    /// `param_offset .. param_offset + P`, parameter i moves with unit speed
    /// in direction `param_offset + i` as well. The default contracts the
    /// full Jacobians; composite blocks may push the k directions through
    /// their parts instead.
    fn moments_with_param_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        param_offset: usize,
    ) -> Result<(Moments, Tangents), CoreError> {
        let (mo, j, pj) = self.moments_with_param_jacobians(m, s)?;
        let p = pj.dmean_dp.ncols();
        if param_offset + p > dm.ncols() {
            return Err(CoreError::DimensionMismatch {
                what: "parameter directions",
                expected: param_offset + p,
                got: dm.ncols(),
            });
        }
        let mut t = j.contract(dm, ds, true)?;
        let mut c = t.dmean.columns_mut(param_offset, p);
        c += &pj.dmean_dp;
        let mut c = t.dcov.columns_mut(param_offset, p);
        c += &pj.dcov_dp;
        let mut c = t.dio.columns_mut(param_offset, p);
        c += &pj.dio_dp;
        Ok((mo, t))
    }

    /// As [`GaussianBlock::boxed_copy`], keeping the parameters.
    fn boxed_param_copy(&self) -> Option<Box<dyn ParametricBlock + Send + Sync>> {
        None
    }
}

pub(crate) fn check_input(a: usize, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<(), CoreError> {
    if m.len() != a {
        return Err(CoreError::DimensionMismatch {
            what: "input mean",
            expected: a,
            got: m.len(),
        });
    }
    if s.nrows() != a || s.ncols() != a {
        return Err(CoreError::DimensionMismatch {
            what: "input covariance",
            expected: a,
            got: s.nrows(),
        });
    }
    if m.iter().chain(s.iter()).any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite {
            what: "input Gaussian",
        });
    }
    Ok(())
}

pub mod compose;
pub mod gp;
pub mod linear;
pub mod saturate;
pub mod trig;

#[cfg(test)]
pub mod mc;
#[cfg(test)]
pub mod testing;
