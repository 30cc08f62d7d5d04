//! Dynamics models as the propagation sees them.
//!
//! A dynamics model is a Gaussian-input block (see [`super::moments`]) whose
//! input is the joint Gaussian over [x_t; u_t] (A = D + U) and whose output is
//! x_{t+1} (E = D): mean, covariance, and
//! C = cov([x; u])⁻¹ cov([x; u], x_{t+1}) ((D + U) × D), with all Jacobians.
//! That one-step entry is exact when (x, u) are jointly Gaussian by the
//! caller's statement (a known or independent action).
//!
//! Multi-step propagation instead hands the model the joint over the
//! augmented state w = [x; t; u] ([`super::augmented`]), in which u is the
//! policy's output and its covariance with the angle features t is the
//! policy's own (MATH.md §3): [`Dynamics::next_state`]. Standard, integral,
//! derivative and linear-relation models (MATH.md §1–3, §7) implement both.

use nalgebra::{DMatrix, DVector};

use super::CoreError;
use super::augmented::AugmentedLayout;
use super::moments::{Gaussian, GaussianBlock, check_directions, check_input};

pub mod model;
mod tangent;
pub mod training;

pub use model::{DeltaPrediction, DynamicsModel, FittedSupport, PairFit, TrainingMetrics};
pub use training::TrainOptions;

/// x_{t+1} ~ N(mean, cov) with derivatives along k directions of the input
/// (`dmean`: D × k, `dcov`: D² × k, column-major rows).
#[derive(Debug, Clone, PartialEq)]
pub struct NextState {
    pub next: Gaussian,
    pub dmean: DMatrix<f64>,
    pub dcov: DMatrix<f64>,
}

/// One-step dynamics over a Gaussian (state, action).
pub trait Dynamics: GaussianBlock + Send + Sync {
    /// D.
    fn state_dim(&self) -> usize;
    /// U.
    fn action_dim(&self) -> usize;

    /// The angle states whose (sin θ, cos θ) the model reads (its feature
    /// block, MATH.md §3a), in feature order. Default: none.
    fn feature_angles(&self) -> Vec<usize> {
        Vec::new()
    }

    /// The GP model behind these dynamics, for evaluations that need its
    /// point predictions (particles, [`crate::core::particles`]); `None`
    /// (the default) for dynamics that are not a [`DynamicsModel`].
    fn point_model(&self) -> Option<&DynamicsModel> {
        None
    }

    /// Bounds the threads each prediction may use (0 counts as 1); results
    /// must not depend on it. Default: ignored (single-threaded models).
    fn set_threads(&mut self, _threads: usize) {}

    /// x_{t+1} from the joint Gaussian over w = [x; t; u] (layout `w`,
    /// whose angles include [`Self::feature_angles`]): `m` (W), `s` (W × W)
    /// and derivatives along k directions, `dm` (W × k), `ds` (W² × k);
    /// k = 0 asks for the moments only.
    ///
    /// The default selects [x; u] from w and runs the one-step block on it:
    /// right for a model that reads no features of x (its input is [x; u]
    /// and the rest of w does not enter). Models with features override it
    /// and read them from w.
    fn next_state(
        &self,
        w: &AugmentedLayout,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
    ) -> Result<NextState, CoreError> {
        let idx = w.state_action_indices();
        let (m, s, dm, ds) = select_input(w.dim(), &idx, m, s, dm, ds)?;
        if dm.ncols() == 0 {
            let mo = self.moments(&m, &s)?;
            let d = mo.mean.len();
            return Ok(NextState {
                next: Gaussian {
                    mean: mo.mean,
                    cov: mo.cov,
                },
                dmean: DMatrix::zeros(d, 0),
                dcov: DMatrix::zeros(d * d, 0),
            });
        }
        let (mo, t) = self.moments_with_tangents(&m, &s, &dm, &ds, false)?;
        Ok(NextState {
            next: Gaussian {
                mean: mo.mean,
                cov: mo.cov,
            },
            dmean: t.dmean,
            dcov: t.dcov,
        })
    }

    /// x_{t+1} from the joint over w, as [`Self::next_state`], with its
    /// pullback for the adjoint (reverse-mode) gradient of J (MATH.md §6).
    ///
    /// The default differentiates [`Self::next_state`] along the W + W²
    /// identity directions of (m, s) and pulls back through that Jacobian:
    /// right for any model, and what the forward path pays anyway; models
    /// with a cheaper pullback (the GP models) override it.
    fn next_state_adjoint(
        &self,
        w: &AugmentedLayout,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Gaussian, Box<dyn StateAdjoint>), CoreError> {
        let n = w.dim();
        let k = n + n * n;
        let mut dm = DMatrix::zeros(n, k);
        for i in 0..n {
            dm[(i, i)] = 1.0;
        }
        let mut ds = DMatrix::zeros(n * n, k);
        for i in 0..n * n {
            ds[(i, n + i)] = 1.0;
        }
        let next = self.next_state(w, m, s, &dm, &ds)?;
        let adjoint = JacobianAdjoint {
            w: n,
            dmean: next.dmean,
            dcov: next.dcov,
        };
        Ok((next.next, Box::new(adjoint)))
    }
}

/// The pullback of [`Dynamics::next_state`] at one input w ~ N(m, s): the
/// adjoints (μ̄', Σ̄') of x_{t+1}'s mean (D) and covariance (D × D, entries
/// independent) to those of m (W) and s (W × W) — the transpose of the
/// step's Jacobian applied to one vector, without forming it where the
/// model can avoid that.
pub trait StateAdjoint {
    /// (m̄, s̄) from (μ̄', Σ̄').
    fn pullback(
        &self,
        mean_bar: &DVector<f64>,
        cov_bar: &DMatrix<f64>,
    ) -> (DVector<f64>, DMatrix<f64>);
}

/// [`StateAdjoint`] through an explicit Jacobian (the trait's default).
struct JacobianAdjoint {
    w: usize,
    /// D × (W + W²).
    dmean: DMatrix<f64>,
    /// D² × (W + W²).
    dcov: DMatrix<f64>,
}

impl StateAdjoint for JacobianAdjoint {
    fn pullback(
        &self,
        mean_bar: &DVector<f64>,
        cov_bar: &DMatrix<f64>,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let n = self.w;
        let mut g = self.dmean.tr_mul(mean_bar);
        let sv = nalgebra::DVectorView::from_slice(cov_bar.as_slice(), cov_bar.len());
        g.gemv_tr(1.0, &self.dcov, &sv, 1.0);
        (
            g.rows(0, n).into_owned(),
            DMatrix::from_column_slice(n, n, &g.as_slice()[n..]),
        )
    }
}

/// (m_I, s_II, dm_I, ds_II) of [`select_input`].
pub(crate) type Selected = (DVector<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>);

/// The sub-Gaussian at `idx` of an input of dimension `n` and its
/// directions: (m_I, s_II, dm_I, ds_II).
pub(crate) fn select_input(
    n: usize,
    idx: &[usize],
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    dm: &DMatrix<f64>,
    ds: &DMatrix<f64>,
) -> Result<Selected, CoreError> {
    check_input(n, m, s)?;
    check_directions(n, dm, ds)?;
    let a = idx.len();
    let k = dm.ncols();
    let mi = DVector::from_fn(a, |i, _| m[idx[i]]);
    let si = DMatrix::from_fn(a, a, |i, j| s[(idx[i], idx[j])]);
    let mut dmi = DMatrix::zeros(a, k);
    let mut dsi = DMatrix::zeros(a * a, k);
    for (i, &src) in idx.iter().enumerate() {
        dmi.row_mut(i).copy_from(&dm.row(src));
    }
    for (j, &sj) in idx.iter().enumerate() {
        for (i, &si_) in idx.iter().enumerate() {
            dsi.row_mut(i + a * j).copy_from(&ds.row(si_ + n * sj));
        }
    }
    Ok((mi, si, dmi, dsi))
}
