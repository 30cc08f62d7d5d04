//! Composition of Gaussian-input blocks, with all Jacobians by the chain rule
//! (MATH.md §3: "each block maps the Gaussian of its inputs to its outputs'
//! mean, covariance and C; any earlier variable y then gets
//! cov(y, out) = cov(y, in) C"; PILCO `loss_cp.m`'s augmentation and
//! `conCat.m`).
//!
//! - [`Augment`]: x ~ N(m, s) (A) and a block f applied to the sub-vector
//!   x_I give the joint Gaussian over [x; f] (A + E), e.g. the state with its
//!   angle features.
//! - [`Chain`]: g ∘ f, with C = C_f C_g, e.g. a policy followed by the sine
//!   saturation (then also a [`ParametricBlock`]), or a cost on a
//!   linear map of augmented features.
//!
//! Both are themselves [`GaussianBlock`]s with the layout of [`super`]
//! (entries of s independent, column-major flattening), so they nest.
//! Covariances passed between blocks are symmetrised with their Jacobians.
//! Tests: finite differences of every Jacobian, Monte Carlo of an exact
//! composite, and the agreement of `Augment` with [`super::trig::TrigFeatures::augment`].

use nalgebra::{DMatrix, DMatrixView, DMatrixViewMut, DVector};

use super::{
    GaussianBlock, InputJacobians, Moments, ParamJacobians, ParametricBlock, Pullback, Tangents,
    check_directions, check_input,
};
use crate::core::CoreError;

/// The joint Gaussian over [x; f(x_I)]: input x (A), output A + E.
///
/// For x ~ N(m, s) and the inner block's moments (M_f, S_f, C_f) at
/// N(m_I, s_II):
///
/// ```text
/// mean = [m; M_f],   cov = [[s, s_{:,I} C_f], [(s_{:,I} C_f)ᵀ, S_f]],
/// C    = [I_A | P_I C_f]   (A × (A + E)),
/// ```
///
/// where P_I (A × |I|) places row k at input index I_k. The Jacobians of
/// the augmented mean, covariance and C with respect to (m, s) follow
/// [`super`]'s layout; the cross block's derivative in s is
/// ∂(s_{:,I} C_f)_{re}/∂s_pq = δ_rp [q = I_k] C_f[k, e] + Σ_k s_{r,I_k} ∂C_f[k, e]/∂s_pq.
#[derive(Debug, Clone, PartialEq)]
pub struct Augment<B> {
    input_dim: usize,
    indices: Vec<usize>,
    block: B,
}

impl<B: GaussianBlock> Augment<B> {
    /// `block` applied to x at `indices` (distinct, < `input_dim`, as many as
    /// the block's input dimension).
    pub fn new(input_dim: usize, indices: Vec<usize>, block: B) -> Result<Self, CoreError> {
        if indices.len() != block.input_dim() {
            return Err(CoreError::DimensionMismatch {
                what: "augmented block's input indices",
                expected: block.input_dim(),
                got: indices.len(),
            });
        }
        for (k, &i) in indices.iter().enumerate() {
            if i >= input_dim || indices[..k].contains(&i) {
                return Err(CoreError::InvalidSpec(format!(
                    "augmentation index {i} repeated or out of range for dimension {input_dim}"
                )));
            }
        }
        Ok(Self {
            input_dim,
            indices,
            block,
        })
    }

    /// The block applied to the whole input (I = 0..A).
    pub fn whole(block: B) -> Self {
        let a = block.input_dim();
        Self {
            input_dim: a,
            indices: (0..a).collect(),
            block,
        }
    }

    /// The inner block.
    pub fn inner(&self) -> &B {
        &self.block
    }

    fn sub(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> (DVector<f64>, DMatrix<f64>) {
        let i = &self.indices;
        (
            DVector::from_fn(i.len(), |k, _| m[i[k]]),
            DMatrix::from_fn(i.len(), i.len(), |p, q| s[(i[p], i[q])]),
        )
    }

    fn assemble(&self, m: &DVector<f64>, s: &DMatrix<f64>, f: &Moments) -> Moments {
        let (a, e) = (self.input_dim, f.mean.len());
        let n = a + e;
        let mut mean = DVector::zeros(n);
        mean.rows_mut(0, a).copy_from(m);
        mean.rows_mut(a, e).copy_from(&f.mean);
        // s_{:,I} C_f.
        let mut cross = DMatrix::zeros(a, e);
        for (k, &ik) in self.indices.iter().enumerate() {
            for c in 0..e {
                let w = f.io[(k, c)];
                if w != 0.0 {
                    for r in 0..a {
                        cross[(r, c)] += s[(r, ik)] * w;
                    }
                }
            }
        }
        let mut cov = DMatrix::zeros(n, n);
        cov.view_mut((0, 0), (a, a)).copy_from(s);
        cov.view_mut((0, a), (a, e)).copy_from(&cross);
        cov.view_mut((a, 0), (e, a)).copy_from(&cross.transpose());
        cov.view_mut((a, a), (e, e)).copy_from(&f.cov);
        let mut io = DMatrix::zeros(a, n);
        for r in 0..a {
            io[(r, r)] = 1.0;
        }
        for (k, &ik) in self.indices.iter().enumerate() {
            for c in 0..e {
                io[(ik, a + c)] = f.io[(k, c)];
            }
        }
        Moments { mean, cov, io }
    }
}

impl<B: GaussianBlock> GaussianBlock for Augment<B> {
    fn input_dim(&self) -> usize {
        self.input_dim
    }
    fn output_dim(&self) -> usize {
        self.input_dim + self.block.output_dim()
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        check_input(self.input_dim, m, s)?;
        let (mi, si) = self.sub(m, s);
        let f = self.block.moments(&mi, &si)?;
        Ok(self.assemble(m, s, &f))
    }
    /// The inner block's pullback wrapped by [`Pullback::Augment`].
    fn moments_with_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, Pullback), CoreError> {
        check_input(self.input_dim, m, s)?;
        let (mi, si) = self.sub(m, s);
        let (f, inner) = self.block.moments_with_pullback(&mi, &si)?;
        let mo = self.assemble(m, s, &f);
        let idx = &self.indices;
        let s_i = DMatrix::from_fn(self.input_dim, idx.len(), |r, q| s[(r, idx[q])]);
        Ok((
            mo,
            Pullback::Augment {
                indices: idx.clone(),
                s_i,
                cf: f.io,
                inner: Box::new(inner),
            },
        ))
    }
    // Index arithmetic between inner and outer layouts reads clearest as loops.
    #[allow(clippy::needless_range_loop)]
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        check_input(self.input_dim, m, s)?;
        let (mi, si) = self.sub(m, s);
        let (f, jf) = self.block.moments_with_jacobians(&mi, &si)?;
        let mo = self.assemble(m, s, &f);
        let (a, e, b) = (self.input_dim, f.mean.len(), self.indices.len());
        let n = a + e;
        let idx = &self.indices;
        let mut j = InputJacobians::zeros(a, n);
        // Inner s-column (p, q) ↦ outer column I_p + A I_q.
        let scol = |p: usize, q: usize| idx[p] + a * idx[q];
        for r in 0..a {
            j.dmean_dm[(r, r)] = 1.0;
            for c in 0..a {
                j.dcov_ds[(r + n * c, r + a * c)] = 1.0;
            }
        }
        for c in 0..e {
            for p in 0..b {
                j.dmean_dm[(a + c, idx[p])] = jf.dmean_dm[(c, p)];
                for q in 0..b {
                    j.dmean_ds[(a + c, scol(p, q))] = jf.dmean_ds[(c, p + b * q)];
                }
            }
        }
        // Bottom-right block S_f and the C block P_I C_f.
        for c2 in 0..e {
            for c1 in 0..e {
                let (row, inner) = ((a + c1) + n * (a + c2), c1 + e * c2);
                for p in 0..b {
                    j.dcov_dm[(row, idx[p])] = jf.dcov_dm[(inner, p)];
                    for q in 0..b {
                        j.dcov_ds[(row, scol(p, q))] = jf.dcov_ds[(inner, p + b * q)];
                    }
                }
            }
            for k in 0..b {
                let (row, inner) = (idx[k] + a * (a + c2), k + b * c2);
                for p in 0..b {
                    j.dio_dm[(row, idx[p])] = jf.dio_dm[(inner, p)];
                    for q in 0..b {
                        j.dio_ds[(row, scol(p, q))] = jf.dio_ds[(inner, p + b * q)];
                    }
                }
            }
        }
        // Cross block X = s_{:,I} C_f (rows r < A, columns A + c) and its mirror.
        for c in 0..e {
            for r in 0..a {
                let top = r + n * (a + c);
                let bottom = (a + c) + n * r;
                for (k, &ik) in idx.iter().enumerate() {
                    // Direct term: ∂X_rc/∂s_{r, I_k} = C_f[k, c].
                    j.dcov_ds[(top, r + a * ik)] += f.io[(k, c)];
                    let srk = s[(r, ik)];
                    if srk == 0.0 {
                        continue;
                    }
                    let inner = k + b * c;
                    for p in 0..b {
                        j.dcov_dm[(top, idx[p])] += srk * jf.dio_dm[(inner, p)];
                        for q in 0..b {
                            j.dcov_ds[(top, scol(p, q))] += srk * jf.dio_ds[(inner, p + b * q)];
                        }
                    }
                }
                let (dm_row, ds_row) = (
                    j.dcov_dm.row(top).into_owned(),
                    j.dcov_ds.row(top).into_owned(),
                );
                j.dcov_dm.row_mut(bottom).copy_from(&dm_row);
                j.dcov_ds.row_mut(bottom).copy_from(&ds_row);
            }
        }
        Ok((mo, j))
    }
    /// The k directions restricted to x_I pushed through the inner block,
    /// then assembled as in [`Self::moments_with_jacobians`]:
    /// d(s_{:,I} C_f) = ds_{:,I} C_f + s_{:,I} dC_f.
    fn moments_with_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        want_io: bool,
    ) -> Result<(Moments, Tangents), CoreError> {
        let a = self.input_dim;
        check_input(a, m, s)?;
        check_directions(a, dm, ds)?;
        let idx = &self.indices;
        let (b, k) = (idx.len(), dm.ncols());
        let (mi, si) = self.sub(m, s);
        let mut dmi = DMatrix::zeros(b, k);
        let mut dsi = DMatrix::zeros(b * b, k);
        for (p, &ip) in idx.iter().enumerate() {
            dmi.row_mut(p).copy_from(&dm.row(ip));
            for (q, &iq) in idx.iter().enumerate() {
                dsi.row_mut(p + b * q).copy_from(&ds.row(ip + a * iq));
            }
        }
        let (f, tf) = self
            .block
            .moments_with_tangents(&mi, &si, &dmi, &dsi, true)?;
        let mo = self.assemble(m, s, &f);
        let e = f.mean.len();
        let n = a + e;
        let mut dmean = DMatrix::zeros(n, k);
        dmean.rows_mut(0, a).copy_from(dm);
        dmean.rows_mut(a, e).copy_from(&tf.dmean);
        // Cross block dX = ds_{:,I} C_f + s_{:,I} dC_f ((A·E) × k).
        let s_i = DMatrix::from_fn(a, b, |r, q| s[(r, idx[q])]);
        let mut dx = DMatrix::zeros(a * e, k);
        if k > 0 && a * e > 0 && b > 0 {
            let view = DMatrixView::from_slice(tf.dio.as_slice(), b, e * k);
            let mut out = DMatrixViewMut::from_slice(dx.as_mut_slice(), a, e * k);
            out.gemm(1.0, &s_i, &view, 0.0);
        }
        for j in 0..k {
            for c in 0..e {
                for (q, &iq) in idx.iter().enumerate() {
                    let w = f.io[(q, c)];
                    if w == 0.0 {
                        continue;
                    }
                    for r in 0..a {
                        dx[(r + a * c, j)] += ds[(r + a * iq, j)] * w;
                    }
                }
            }
        }
        let mut dcov = DMatrix::zeros(n * n, k);
        for c in 0..a {
            dcov.rows_mut(n * c, a).copy_from(&ds.rows(a * c, a));
            for r in 0..e {
                // Bottom-left mirror of the cross block: entry (A + r, c).
                dcov.row_mut((a + r) + n * c).copy_from(&dx.row(c + a * r));
            }
        }
        for c in 0..e {
            dcov.rows_mut(n * (a + c), a).copy_from(&dx.rows(a * c, a));
            dcov.rows_mut(a + n * (a + c), e)
                .copy_from(&tf.dcov.rows(e * c, e));
        }
        let mut dio = DMatrix::zeros(a * n, k);
        if want_io {
            for c in 0..e {
                for (q, &iq) in idx.iter().enumerate() {
                    dio.row_mut(iq + a * (a + c))
                        .copy_from(&tf.dio.row(q + b * c));
                }
            }
        }
        Ok((mo, Tangents { dmean, dcov, dio }))
    }
}

/// Sequential composition g ∘ f: input f's (A), output g's (E₂).
///
/// With (M₁, S₁, C₁) = f(m, s) and (M₂, S₂, C₂) = g(M₁, S₁):
/// mean M₂, covariance S₂, C = C₁ C₂ (A × E₂), because
/// cov(z, g) = cov(z, f) C₂ = s C₁ C₂ (MATH.md §3). Jacobians:
/// ∂X/∂θ = ∂X/∂M₁ ∂M₁/∂θ + ∂X/∂S₁ ∂S₁/∂θ for X = M₂, S₂, C₂ and
/// d vec(C₁C₂) = (C₂ᵀ ⊗ I_A) d vec(C₁) + (I ⊗ C₁) d vec(C₂), for θ = m, s and,
/// when f is a [`ParametricBlock`], its parameters ψ (then so is the chain).
/// S₁ is symmetrised (with its Jacobians) before g sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain<F, G> {
    first: F,
    second: G,
}

impl<F: GaussianBlock, G: GaussianBlock> Chain<F, G> {
    /// g ∘ f; f's output dimension must be g's input dimension.
    pub fn new(first: F, second: G) -> Result<Self, CoreError> {
        if first.output_dim() != second.input_dim() {
            return Err(CoreError::DimensionMismatch {
                what: "chained block input",
                expected: first.output_dim(),
                got: second.input_dim(),
            });
        }
        Ok(Self { first, second })
    }

    /// f.
    pub fn first(&self) -> &F {
        &self.first
    }

    /// g.
    pub fn second(&self) -> &G {
        &self.second
    }
}

/// Symmetrises a covariance and the rows of its Jacobians.
fn symmetrise(cov: &mut DMatrix<f64>, jacs: &mut [&mut DMatrix<f64>]) {
    let e = cov.nrows();
    for c in 0..e {
        for r in 0..c {
            let v = 0.5 * (cov[(r, c)] + cov[(c, r)]);
            cov[(r, c)] = v;
            cov[(c, r)] = v;
            for jac in jacs.iter_mut() {
                let (a, b) = (r + e * c, c + e * r);
                for k in 0..jac.ncols() {
                    let v = 0.5 * (jac[(a, k)] + jac[(b, k)]);
                    jac[(a, k)] = v;
                    jac[(b, k)] = v;
                }
            }
        }
    }
}

/// Derivatives of g ∘ f's (M, S, C) in some directions θ, from f's
/// derivatives in those directions and g's input Jacobians.
fn push_through(
    d1: (&DMatrix<f64>, &DMatrix<f64>, &DMatrix<f64>),
    c1: &DMatrix<f64>,
    c2: &DMatrix<f64>,
    j2: &InputJacobians,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let (dm1, ds1, dc1) = d1;
    let dmean = &j2.dmean_dm * dm1 + &j2.dmean_ds * ds1;
    let dcov = &j2.dcov_dm * dm1 + &j2.dcov_ds * ds1;
    let dc2 = &j2.dio_dm * dm1 + &j2.dio_ds * ds1;
    let dio = compose_io(c1, c2, dc1, &dc2);
    (dmean, dcov, dio)
}

/// g ∘ f's input Jacobians from f's (`j1`) and g's (`j2`): [`push_through`]
/// along m's directions, then along s's.
fn push_input_jacobians(
    j1: &InputJacobians,
    c1: &DMatrix<f64>,
    c2: &DMatrix<f64>,
    j2: &InputJacobians,
) -> InputJacobians {
    let (dmean_dm, dcov_dm, dio_dm) =
        push_through((&j1.dmean_dm, &j1.dcov_dm, &j1.dio_dm), c1, c2, j2);
    let (dmean_ds, dcov_ds, dio_ds) =
        push_through((&j1.dmean_ds, &j1.dcov_ds, &j1.dio_ds), c1, c2, j2);
    InputJacobians {
        dmean_dm,
        dmean_ds,
        dcov_dm,
        dcov_ds,
        dio_dm,
        dio_ds,
    }
}

/// d vec(C₁C₂) = (C₂ᵀ ⊗ I_A) d vec(C₁) + (I ⊗ C₁) d vec(C₂) in n directions
/// (`dc1`: (A·E₁) × n, `dc2`: (E₁·E₂) × n).
fn compose_io(
    c1: &DMatrix<f64>,
    c2: &DMatrix<f64>,
    dc1: &DMatrix<f64>,
    dc2: &DMatrix<f64>,
) -> DMatrix<f64> {
    let (a, e1) = c1.shape();
    let e2 = c2.ncols();
    let n = dc2.ncols();
    let mut dio = DMatrix::zeros(a * e2, n);
    if n > 0 && a * e2 > 0 {
        // (I ⊗ C₁) vec(dC₂): dC₂ is, in memory, the E₁ × (E₂·n) matrix [dC₂_1 … dC₂_n].
        let view = DMatrixView::from_slice(dc2.as_slice(), e1, e2 * n);
        let mut out = DMatrixViewMut::from_slice(dio.as_mut_slice(), a, e2 * n);
        out.gemm(1.0, c1, &view, 0.0);
        // (C₂ᵀ ⊗ I) vec(dC₁): column k of dC₁ is an A × E₁ matrix times C₂.
        if e1 > 0 {
            let src = dc1.as_slice();
            let dst = dio.as_mut_slice();
            for k in 0..n {
                let dk = DMatrixView::from_slice(&src[k * a * e1..(k + 1) * a * e1], a, e1);
                let mut ok =
                    DMatrixViewMut::from_slice(&mut dst[k * a * e2..(k + 1) * a * e2], a, e2);
                ok.gemm(1.0, &dk, c2, 1.0);
            }
        }
    }
    dio
}

impl<F: GaussianBlock, G: GaussianBlock> Chain<F, G> {
    fn finish(first: &Moments, second: Moments) -> Moments {
        Moments {
            io: &first.io * &second.io,
            ..second
        }
    }
}

impl<F: GaussianBlock, G: GaussianBlock> GaussianBlock for Chain<F, G> {
    fn input_dim(&self) -> usize {
        self.first.input_dim()
    }
    fn output_dim(&self) -> usize {
        self.second.output_dim()
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        let mut f = self.first.moments(m, s)?;
        symmetrise(&mut f.cov, &mut []);
        let g = self.second.moments(&f.mean, &f.cov)?;
        Ok(Self::finish(&f, g))
    }
    /// The parts' pullbacks composed by [`Pullback::Chain`].
    fn moments_with_pullback(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, Pullback), CoreError> {
        let (mut f, pf) = self.first.moments_with_pullback(m, s)?;
        symmetrise(&mut f.cov, &mut []);
        let (g, pg) = self.second.moments_with_pullback(&f.mean, &f.cov)?;
        let pb = Pullback::Chain {
            first: Box::new(pf),
            second: Box::new(pg),
            c1: f.io.clone(),
            c2: g.io.clone(),
        };
        Ok((Self::finish(&f, g), pb))
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let (mut f, mut jf) = self.first.moments_with_jacobians(m, s)?;
        symmetrise(&mut f.cov, &mut [&mut jf.dcov_dm, &mut jf.dcov_ds]);
        let (g, jg) = self.second.moments_with_jacobians(&f.mean, &f.cov)?;
        let j = push_input_jacobians(&jf, &f.io, &g.io, &jg);
        Ok((Self::finish(&f, g), j))
    }
    /// The k directions pushed through f, then g (no full Jacobians of the
    /// composite in between): the same chain rule as above.
    fn moments_with_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        want_io: bool,
    ) -> Result<(Moments, Tangents), CoreError> {
        let (mut f, mut tf) = self.first.moments_with_tangents(m, s, dm, ds, want_io)?;
        symmetrise(&mut f.cov, &mut [&mut tf.dcov]);
        let (g, tg) = self
            .second
            .moments_with_tangents(&f.mean, &f.cov, &tf.dmean, &tf.dcov, want_io)?;
        let dio = if want_io {
            compose_io(&f.io, &g.io, &tf.dio, &tg.dio)
        } else {
            DMatrix::zeros(f.io.nrows() * g.io.ncols(), dm.ncols())
        };
        Ok((
            Self::finish(&f, g),
            Tangents {
                dmean: tg.dmean,
                dcov: tg.dcov,
                dio,
            },
        ))
    }
}

impl<F: ParametricBlock, G: GaussianBlock> ParametricBlock for Chain<F, G> {
    fn n_params(&self) -> usize {
        self.first.n_params()
    }
    fn params(&self) -> DVector<f64> {
        self.first.params()
    }
    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError> {
        self.first.set_params(p)
    }
    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError> {
        let (mut f, mut jf, mut pf) = self.first.moments_with_param_jacobians(m, s)?;
        symmetrise(
            &mut f.cov,
            &mut [&mut jf.dcov_dm, &mut jf.dcov_ds, &mut pf.dcov_dp],
        );
        let (g, jg) = self.second.moments_with_jacobians(&f.mean, &f.cov)?;
        let j = push_input_jacobians(&jf, &f.io, &g.io, &jg);
        let (dmean_dp, dcov_dp, dio_dp) =
            push_through((&pf.dmean_dp, &pf.dcov_dp, &pf.dio_dp), &f.io, &g.io, &jg);
        Ok((
            Self::finish(&f, g),
            j,
            ParamJacobians {
                dmean_dp,
                dcov_dp,
                dio_dp,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::linear::LinearMap;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::saturate::SineSaturation;
    use crate::core::moments::testing::{
        check_input_jacobians, check_param_jacobians, random_spd, random_vector, rng,
    };
    use crate::core::moments::trig::TrigFeatures;
    use crate::core::policy::linear::LinearPolicy;
    use rand::Rng;

    /// Reference: finite differences of the augmented Gaussian [x; sin, cos]
    /// over a sub-vector (angles 3 and 1 of 5 states), rel. error < 1e-6.
    #[test]
    fn augment_jacobians_match_finite_differences() {
        let aug = Augment::new(5, vec![3, 1], TrigFeatures::new(2, &[0, 1]).unwrap()).unwrap();
        let mut r = rng(51);
        let m = random_vector(&mut r, 5, 1.0);
        let s = random_spd(&mut r, 5, 0.5);
        check_input_jacobians(&aug, &m, &s, 1e-6);
    }

    /// Reference: TrigFeatures::augment (the moments-only route) and the
    /// block's own moments on the sub-vector.
    #[test]
    fn augment_agrees_with_trig_augment() {
        let trig = TrigFeatures::new(4, &[2, 0]).unwrap();
        let aug = Augment::whole(trig.clone());
        let mut r = rng(52);
        let m = random_vector(&mut r, 4, 1.0);
        let s = random_spd(&mut r, 4, 0.5);
        let mo = aug.moments(&m, &s).unwrap();
        let g = trig.augment(&m, &s).unwrap();
        assert!((&mo.mean - &g.mean).amax() < 1e-15);
        assert!((&mo.cov - &g.cov).amax() < 1e-15);
        // C = [I | C_f].
        let cf = trig.moments(&m, &s).unwrap().io;
        assert!((mo.io.columns(4, 4) - cf).amax() < 1e-15);
        assert_eq!(mo.io.columns(0, 4), DMatrix::identity(4, 4));
    }

    /// Reference: finite differences through linear → saturation → linear
    /// (a nested chain), rel. error < 1e-6.
    #[test]
    fn chain_jacobians_match_finite_differences() {
        let mut r = rng(53);
        let w1 = DMatrix::from_fn(2, 3, |_, _| r.random_range(-1.0..1.0));
        let w2 = DMatrix::from_fn(3, 2, |_, _| r.random_range(-1.0..1.0));
        let lin1 = LinearMap::new(w1, random_vector(&mut r, 2, 0.5)).unwrap();
        let sat = SineSaturation::new(&[2.0, 0.7]).unwrap();
        let lin2 = LinearMap::without_offset(w2).unwrap();
        let c = Chain::new(Chain::new(lin1, sat).unwrap(), lin2).unwrap();
        let m = random_vector(&mut r, 3, 1.0);
        let s = random_spd(&mut r, 3, 0.5);
        check_input_jacobians(&c, &m, &s, 1e-6);
    }

    /// Reference: finite differences in ψ and (m, s) of a squashed linear
    /// policy (PILCO's conCat(conlin, gSat)), rel. error < 1e-6.
    #[test]
    fn squashed_policy_param_jacobians_match_finite_differences() {
        let p = LinearPolicy::random(4, 2, 0.8, 54).unwrap();
        let c = Chain::new(p, SineSaturation::new(&[3.0, 1.0]).unwrap()).unwrap();
        let mut r = rng(55);
        let m = random_vector(&mut r, 4, 1.0);
        let s = random_spd(&mut r, 4, 0.5);
        check_input_jacobians(&c, &m, &s, 1e-6);
        check_param_jacobians(&c, &m, &s, 1e-6);
    }

    /// Reference: Monte Carlo (2·10⁵ samples, 5 standard errors). A linear map
    /// followed by the saturation is exact (a linear map of a Gaussian is
    /// Gaussian), so the chain's moments and C = C₁C₂ must match sampling.
    #[test]
    fn exact_chain_matches_monte_carlo() {
        let w = DMatrix::from_row_slice(2, 3, &[0.5, -1.0, 0.3, 0.2, 0.4, -0.8]);
        let lin = LinearMap::new(w, DVector::from_vec(vec![0.1, -0.3])).unwrap();
        let sat = SineSaturation::new(&[2.0, 0.7]).unwrap();
        let c = Chain::new(lin.clone(), sat.clone()).unwrap();
        let mut r = rng(56);
        let m = random_vector(&mut r, 3, 1.0);
        let s = random_spd(&mut r, 3, 0.5);
        let f = |z: &DVector<f64>| sat.saturate(&lin.apply(z).unwrap()).unwrap();
        let mc = monte_carlo(&f, &m, &s, 200_000, 57);
        assert_close_to_mc(&c.moments(&m, &s).unwrap(), &mc, 5.0, 1e-12);
    }

    /// Reference: the transpose of the composite's own Jacobians
    /// (`moments_with_jacobians`, which the finite-difference tests above
    /// cover) applied to random output adjoints: the composed pullbacks
    /// must give the same (m̄, s̄) to round-off, and the same moments.
    #[test]
    fn composite_pullbacks_equal_the_jacobian_transpose() {
        let mut r = rng(57);
        // The saturating cost's shape: Chain(Chain(Augment(trig), linear), sat).
        let aug = Augment::new(5, vec![3, 1], TrigFeatures::new(2, &[0, 1]).unwrap()).unwrap();
        let w = DMatrix::from_fn(2, 9, |_, _| r.random_range(-1.0..1.0));
        let lin = LinearMap::new(w, random_vector(&mut r, 2, 0.5)).unwrap();
        let sat = SineSaturation::new(&[2.0, 0.7]).unwrap();
        let block = Chain::new(Chain::new(aug, lin).unwrap(), sat).unwrap();
        let m = random_vector(&mut r, 5, 1.0);
        let s = random_spd(&mut r, 5, 0.5);
        let (mo, pb) = block.moments_with_pullback(&m, &s).unwrap();
        let (mj, j) = block.moments_with_jacobians(&m, &s).unwrap();
        assert!((&mo.mean - &mj.mean).amax() < 1e-14);
        assert!((&mo.cov - &mj.cov).amax() < 1e-14);
        assert!((&mo.io - &mj.io).amax() < 1e-14);
        let reference = Pullback::Jacobians(Box::new(j));
        for trial in 0..3 {
            let mbar = DMatrix::from_fn(2, 1, |_, _| r.random_range(-1.0..1.0));
            let sbar = DMatrix::from_fn(2, 2, |_, _| r.random_range(-1.0..1.0));
            let cbar = DMatrix::from_fn(5, 2, |_, _| r.random_range(-1.0..1.0));
            // Each adjoint alone, then all together.
            let cases = [
                (Some(&mbar), None, None),
                (None, Some(&sbar), None),
                (None, None, Some(&cbar)),
                (Some(&mbar), Some(&sbar), Some(&cbar)),
            ];
            for (k, (a, b, c)) in cases.into_iter().enumerate() {
                let (gm, gs) = pb.apply(a, b, c);
                let (rm, rs) = reference.apply(a, b, c);
                let scale = rm.amax().max(rs.amax()).max(1e-3);
                assert!(
                    (&gm - &rm).amax() < 1e-12 * scale && (&gs - &rs).amax() < 1e-12 * scale,
                    "trial {trial}, case {k}: {gm} vs {rm}, {gs} vs {rs}"
                );
            }
        }
    }

    #[test]
    fn rejects_mismatched_pieces() {
        let lin = LinearMap::without_offset(DMatrix::identity(2, 3)).unwrap();
        assert!(Chain::new(lin.clone(), SineSaturation::new(&[1.0]).unwrap()).is_err());
        assert!(Augment::new(3, vec![0], lin.clone()).is_err());
        assert!(Augment::new(3, vec![0, 0, 1], lin.clone()).is_err());
        assert!(Augment::new(3, vec![0, 1, 3], lin).is_err());
    }
}
