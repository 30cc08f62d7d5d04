//! A trained (or imported) dynamics model of any method — standard, integral,
//! derivative or a general linear relation — as one [`Dynamics`] block.
//!
//! One step works on the joint Gaussian over the augmented state
//! w = [x; t; u] ([`crate::core::augmented`], W = D + 2K + U), output x_{t+1}
//! (D):
//!
//! 1. angle features t = (sin θ, cos θ) of the angle states (MATH.md §3a,
//!    [`TrigFeatures`]);
//! 2. the joint over w. In multi-step propagation the propagator builds it
//!    (u from the policy, cov(t, u) the policy's: [`Dynamics::next_state`]);
//!    the one-step entry ([`GaussianBlock`] on [x; u] ~ N(m, s), A_in = D + U)
//!    builds it from a Gaussian (x, u): m_w = [m_x; M_t; m_u],
//!    B = s⁻¹ cov([x; u], w) = [E_x | C_t | E_u], S_w = Bᵀ s B except the
//!    trig block, which is S_t;
//! 3. the GP input z = the selection [`Structure::gp_inputs`] of w, so
//!    m_z = m_w[z], S_z = S_w[z, z]; GP moment matching of the E = D − F
//!    modelled changes Δs (MATH.md §2, [`GpMoments`]): M_g, S_g, C_g, and
//!    X = cov([x; u], Δs) = S_w[xu, z] C_g;
//! 4. reconstruction Δŝ = M ξ + κ and x_{t+1} = x_t + Δ
//!    ([`Reconstruction::next_state_cross`], the paper's eq. 7).
//!
//! The one-step entry's C = s⁻¹ cov([x; u], x_{t+1}) = N_1ᵀ + B_z C_g N_2ᵀ.
//! Jacobians follow by the chain rule through the blocks, carried as
//! forward-mode tangents along the caller's directions (the A_in + A_in²
//! directions of (m, s) for the Jacobians; see [`super::tangent`]). Tests:
//! every Jacobian against central finite differences for all methods,
//! moments against Monte Carlo through the same model, the s → 0 limit
//! against deterministic prediction, and the joint entry against the
//! one-step entry on a Gaussian (x, u).

use nalgebra::{DMatrix, DMatrixView, DMatrixViewMut, DVector};

use super::tangent::Tan;
use super::{Dynamics, NextState, StateAdjoint, select_input};
use crate::core::CoreError;
use crate::core::augmented::AugmentedLayout;
use crate::core::data::Transitions;
use crate::core::gp::sparse::{self, SparseOptions};
use crate::core::gp::{PredictiveGp, SeArdHyper};
use crate::core::moments::gp::{GpMoments, GpPullback, OutputVariance};
use crate::core::moments::trig::TrigFeatures;
use crate::core::moments::{
    Gaussian, GaussianBlock, InputJacobians, Moments, Tangents, check_directions, check_input,
    identity_directions,
};
use crate::core::relations::diagnostics::{self, RelationDiagnostics};
use crate::core::relations::relation::{LearnedFit, PairColumns, PairLaw, fit_learned};
use crate::core::relations::{ModelSpec, Reconstruction, Relation, Structure};

/// What training learned about one position–velocity pair; also its stored
/// form (`models.metrics.pairs`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairFit {
    /// Index into `ModelSpec::pairs`.
    pub pair: usize,
    /// Learned σ_κ (before any inflation or fixing).
    pub sigma_kappa: f64,
    /// Learned position noise σ_p.
    pub sigma_p: f64,
    /// Learned velocity noise σ_v.
    pub sigma_v: f64,
    /// The joint nlml (eq. 9) at the optimum.
    pub nlml_joint: f64,
    /// The auxiliary GP's nlml at the optimum.
    pub nlml_aux: f64,
    /// The σ_κ² the model uses (learned, inflated or fixed).
    pub kappa_var: f64,
}

/// Training diagnostics of a model; also the stored form of them (the
/// `models.metrics` row, with the edge's wall-clock and inducing count
/// beside it): rows written before `relations` and `learned` existed decode
/// with them empty.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct TrainingMetrics {
    /// Number of transitions trained on.
    pub n: usize,
    /// nlml per GP output at its optimum (modelled order). For pair outputs
    /// this is the joint objective (joint + auxiliary nlml).
    pub output_nlml: Vec<f64>,
    /// One entry per position–velocity pair with a learned relation.
    pub pairs: Vec<PairFit>,
    /// Largest jitter added to a Cholesky factor when building the
    /// predictive GP (0 when none was needed).
    pub max_jitter: f64,
    /// Whether the modelled GPs are sparse (FITC).
    pub sparse: bool,
    /// Whether the hyperparameters were imported rather than trained.
    pub imported: bool,
    /// Per reconstructed state (the order of [`Structure::reconstructed`]):
    /// how its relation fits the training data, with warnings
    /// ([`crate::core::relations::diagnostics`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub relations: Vec<RelationDiagnostics>,
    /// Per pair with a learned relation: the fitted law and its standard
    /// errors.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub learned: Vec<(usize, LearnedFit)>,
}

/// A dynamics model ready for prediction.
#[derive(Debug, Clone)]
pub struct DynamicsModel {
    spec: ModelSpec,
    structure: Structure,
    gp: GpMoments<PredictiveGp>,
    trig: Option<TrigFeatures>,
    reconstruction: Reconstruction,
    /// σ_κ² per reconstructed state (F).
    kappa_var: DVector<f64>,
    /// Observation noise variance of each reconstructed state (F): σ_p² or
    /// σ_v² from the joint training, for predictive densities of observed
    /// data; 0 when unknown.
    reconstructed_noise_var: DVector<f64>,
    metrics: TrainingMetrics,
}

/// Where a rebuilt model's GP gets its support
/// ([`DynamicsModel::from_fitted`]).
#[derive(Debug, Clone, PartialEq)]
pub enum FittedSupport {
    /// A full GP on every training input.
    Full,
    /// FITC on these inducing inputs (M × A over the GP input z), as trained.
    Inducing(DMatrix<f64>),
    /// FITC on the inducing inputs training seeds with these settings
    /// ([`sparse::seeded_inducing`]; deterministic): a model trained
    /// without inducing-input optimisation and stored without them.
    Seeded(SparseOptions),
}

/// GP inputs z (n × A) of a transition set (MATH.md §1; layout in
/// [`Structure`]).
pub fn gp_inputs(structure: &Structure, data: &Transitions) -> DMatrix<f64> {
    let n = data.len();
    let a = structure.gp_input_dim();
    let mut z = DMatrix::zeros(n, a);
    let (mut xs, mut us) = (Vec::new(), Vec::new());
    for i in 0..n {
        xs.clear();
        us.clear();
        xs.extend(data.states.row(i).iter().copied());
        us.extend(data.actions.row(i).iter().copied());
        for (j, v) in structure.gp_input(&xs, &us).into_iter().enumerate() {
            z[(i, j)] = v;
        }
    }
    z
}

/// The modelled targets Δs (n × E), modelled order; angle changes wrapped
/// ([`Transitions::deltas_wrapped`]).
pub fn modelled_targets(structure: &Structure, data: &Transitions) -> DMatrix<f64> {
    let dx = data.deltas_wrapped(&structure.angles);
    DMatrix::from_fn(data.len(), structure.n_modelled(), |i, j| {
        dx[(i, structure.modelled[j])]
    })
}

fn check_data(structure: &Structure, data: &Transitions) -> Result<(), CoreError> {
    if data.state_dim() != structure.state_dim {
        return Err(CoreError::DimensionMismatch {
            what: "transition state dimension",
            expected: structure.state_dim,
            got: data.state_dim(),
        });
    }
    if data.action_dim() != structure.action_dim {
        return Err(CoreError::DimensionMismatch {
            what: "transition action dimension",
            expected: structure.action_dim,
            got: data.action_dim(),
        });
    }
    Ok(())
}

/// Fits every pair's [`Relation::Learned`] law on `data` (all of it: least
/// squares costs O(n k²)) and returns the specification with the fitted
/// laws in their place, and the fits by pair. A specification without
/// learned relations comes back unchanged. For derivative reconstruction a
/// learned b within 3 standard errors of 0 cannot be inverted: an error.
pub fn fit_relations(
    spec: &ModelSpec,
    data: &Transitions,
) -> Result<(ModelSpec, Vec<(usize, LearnedFit)>), CoreError> {
    use crate::core::relations::Method;
    if !matches!(spec.method, Method::Integral | Method::Derivative) {
        return Ok((spec.clone(), Vec::new()));
    }
    let rels = spec.pair_relations()?;
    if !rels.iter().any(|r| matches!(r, Relation::Learned(_))) {
        return Ok((spec.clone(), Vec::new()));
    }
    let deltas = data.deltas_wrapped(&spec.angles);
    let mut laws: Vec<Option<PairLaw>> = vec![None; rels.len()];
    let mut fits = Vec::new();
    for (k, r) in rels.iter().enumerate() {
        let Relation::Learned(terms) = r else {
            continue;
        };
        let p = spec.pairs[k];
        let fit = fit_learned(
            PairColumns {
                states: &data.states,
                actions: &data.actions,
                deltas: &deltas,
                dt: spec.dt,
                position: p.position,
                velocity: p.velocity,
            },
            terms,
        )?;
        if spec.method == Method::Derivative && fit.law.b.abs() <= 3.0 * fit.std_errors[1] {
            return Err(CoreError::InvalidSpec(format!(
                "pair {k}: the learned b = {:.3} ± {:.3} is indistinguishable from 0, so derivative reconstruction cannot invert the relation",
                fit.law.b, fit.std_errors[1]
            )));
        }
        laws[k] = Some(fit.law.clone());
        fits.push((k, fit));
    }
    Ok((spec.with_fitted_laws(&laws)?, fits))
}

/// The relation diagnostics of a fitted `structure` on `data` (all of it),
/// naming each row's relation as `asked` (the specification before any
/// learned law was fitted) has it.
pub(crate) fn diagnose_relations(
    asked: &Structure,
    structure: &Structure,
    data: &Transitions,
    z: &DMatrix<f64>,
    kappa_var: &[f64],
) -> Vec<RelationDiagnostics> {
    let names: Vec<String> = asked
        .relations
        .iter()
        .map(|r| r.as_ref().map_or("linear", |r| r.name()).to_string())
        .collect();
    let deltas = data.deltas_wrapped(&structure.angles);
    diagnostics::diagnose(
        structure,
        &data.states,
        &data.actions,
        &deltas,
        z,
        kappa_var,
        &names,
    )
}

impl DynamicsModel {
    /// Assembles a model from its parts. `gp`: E outputs over the GP input
    /// z (A = [`Structure::gp_input_dim`]), in modelled order; `kappa_var`:
    /// σ_κ² per reconstructed state (F); `reconstructed_noise_var`: F
    /// observation-noise variances (zeros if unknown).
    pub fn from_parts(
        spec: ModelSpec,
        gp: PredictiveGp,
        kappa_var: DVector<f64>,
        reconstructed_noise_var: DVector<f64>,
        metrics: TrainingMetrics,
    ) -> Result<Self, CoreError> {
        let structure = spec.validate()?;
        if structure.has_unfitted_relations() {
            return Err(CoreError::InvalidSpec(
                "a learned relation must be fitted before the model can predict (train the model, or give its fitted law)".into(),
            ));
        }
        if gp.input_dim() != structure.gp_input_dim() {
            return Err(CoreError::DimensionMismatch {
                what: "GP input dimension (non-angle states + 2 per angle + actions)",
                expected: structure.gp_input_dim(),
                got: gp.input_dim(),
            });
        }
        if gp.output_dim() != structure.n_modelled() {
            return Err(CoreError::DimensionMismatch {
                what: "GP outputs (modelled states)",
                expected: structure.n_modelled(),
                got: gp.output_dim(),
            });
        }
        if reconstructed_noise_var.len() != structure.n_reconstructed()
            || reconstructed_noise_var
                .iter()
                .any(|v| !(v.is_finite() && *v >= 0.0))
        {
            return Err(CoreError::InvalidSpec(format!(
                "reconstructed noise variances: need {} finite non-negative values",
                structure.n_reconstructed()
            )));
        }
        let reconstruction = Reconstruction::new(&structure, kappa_var.as_slice())?;
        let n_in = structure.state_dim + structure.action_dim;
        let trig = if structure.angles.is_empty() {
            None
        } else {
            Some(TrigFeatures::new(n_in, &structure.angles)?)
        };
        let gp = GpMoments::new(gp, OutputVariance::WithModelVariance)?;
        Ok(Self {
            spec,
            structure,
            gp,
            trig,
            reconstruction,
            kappa_var,
            reconstructed_noise_var,
            metrics,
        })
    }

    /// Rebuilds a trained model from its fitted parameters on the data it
    /// was fitted to: `spec` as trained (a learned relation's fitted law in
    /// place, [`ModelSpec::with_fitted_laws`]), `hypers` per modelled
    /// output, the GP's `support`, and the other parts as for
    /// [`DynamicsModel::from_parts`]. With the same parameters and data the
    /// rebuilt model predicts as the trained one did (training's own
    /// predictive form: [`PredictiveGp::from_hyperparameters`], or FITC
    /// with [`sparse::fitc_from_hyperparameters`]).
    #[allow(clippy::too_many_arguments)]
    pub fn from_fitted(
        spec: ModelSpec,
        data: &Transitions,
        hypers: &[SeArdHyper],
        support: FittedSupport,
        kappa_var: DVector<f64>,
        reconstructed_noise_var: DVector<f64>,
        metrics: TrainingMetrics,
    ) -> Result<Self, CoreError> {
        let structure = spec.validate()?;
        check_data(&structure, data)?;
        let z = gp_inputs(&structure, data);
        let y = modelled_targets(&structure, data);
        let gp = match support {
            FittedSupport::Full => PredictiveGp::from_hyperparameters(&z, &y, hypers)?.0,
            FittedSupport::Inducing(u) => {
                if u.nrows() == 0 || u.ncols() != z.ncols() {
                    return Err(CoreError::InvalidSpec(format!(
                        "stored inducing inputs: need rows of {} values",
                        z.ncols()
                    )));
                }
                sparse::fitc_from_hyperparameters(&z, &y, &u, hypers, 1)?.0
            }
            FittedSupport::Seeded(sp) => {
                let u = sparse::seeded_inducing(&z, hypers, &sp);
                sparse::fitc_from_hyperparameters(&z, &y, &u, hypers, 1)?.0
            }
        };
        Self::from_parts(spec, gp, kappa_var, reconstructed_noise_var, metrics)
    }

    /// Lets each moment-matching call split the GP's output pairs over up
    /// to `threads` threads when the work is large enough
    /// ([`GpMoments::set_threads`]; results do not depend on it). New
    /// models use one thread; training sets its own bound.
    pub fn set_threads(&mut self, threads: usize) {
        self.gp.set_threads(threads);
    }

    /// The moment-matching thread bound.
    pub fn threads(&self) -> usize {
        self.gp.threads()
    }

    /// Import path: a model from given hyperparameters (one per modelled
    /// state, modelled order, over the GP input z) and Σ_κ (F variances),
    /// conditioned on `data` (no training).
    pub fn from_hyperparameters(
        spec: ModelSpec,
        data: &Transitions,
        hypers: &[SeArdHyper],
        kappa_var: &[f64],
    ) -> Result<Self, CoreError> {
        let asked = spec.validate()?;
        check_data(&asked, data)?;
        let (spec, learned) = fit_relations(&spec, data)?;
        let structure = spec.validate()?;
        let z = gp_inputs(&structure, data);
        let y = modelled_targets(&structure, data);
        let (gp, diag) = PredictiveGp::from_hyperparameters(&z, &y, hypers)?;
        let relations = diagnose_relations(&asked, &structure, data, &z, kappa_var);
        let metrics = TrainingMetrics {
            n: data.len(),
            output_nlml: diag.outputs.iter().map(|o| o.nlml).collect(),
            max_jitter: diag.max_jitter(),
            imported: true,
            relations,
            learned,
            ..Default::default()
        };
        let f = structure.n_reconstructed();
        Self::from_parts(
            spec,
            gp,
            DVector::from_column_slice(kappa_var),
            DVector::zeros(f),
            metrics,
        )
    }

    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    pub fn structure(&self) -> &Structure {
        &self.structure
    }

    /// The GP of the modelled changes (E outputs, modelled order).
    pub fn gp(&self) -> &PredictiveGp {
        self.gp.gp()
    }

    /// The map ξ = [x; u; Δs] ↦ x_{t+1} (paper eq. 7) of this model.
    pub fn reconstruction(&self) -> &Reconstruction {
        &self.reconstruction
    }

    /// σ_κ² per reconstructed state (F).
    pub fn kappa_var(&self) -> &DVector<f64> {
        &self.kappa_var
    }

    /// Observation-noise variance per reconstructed state (F).
    pub fn reconstructed_noise_var(&self) -> &DVector<f64> {
        &self.reconstructed_noise_var
    }

    /// The learned measurement-noise variance σ_ε² of every state (D): a
    /// modelled state's is its GP output's noise variance, a reconstructed
    /// state's its [`Self::reconstructed_noise_var`] (floored at 0). What
    /// the plant's sensor adds to the state the policy sees (PILCO's
    /// `dynmodel.hyp(end, :)`, used as `exp(2 hyp)/2` in the older
    /// `propagate.m`).
    pub fn measurement_noise_var(&self) -> DVector<f64> {
        let st = &self.structure;
        let mut var = DVector::zeros(st.state_dim);
        for (j, &i) in st.modelled.iter().enumerate() {
            var[i] = self.gp().outputs[j].hyper.noise_var();
        }
        for (j, &i) in st.reconstructed.iter().enumerate() {
            var[i] = self.reconstructed_noise_var[j].max(0.0);
        }
        var
    }

    pub fn metrics(&self) -> &TrainingMetrics {
        &self.metrics
    }

    fn n_in(&self) -> usize {
        self.structure.state_dim + self.structure.action_dim
    }

    /// Open-loop moments-only prediction (no gradients): x_0 ~ N(μ, Σ) and
    /// known actions u_0 … u_{H−1}; returns the H Gaussians of x_1 … x_H.
    pub fn predict_open_loop(
        &self,
        x0: &Gaussian,
        actions: &[DVector<f64>],
    ) -> Result<Vec<Gaussian>, CoreError> {
        self.predict_open_loop_until(x0, actions, &|| false)
    }

    /// [`Self::predict_open_loop`] that checks `cancel` before every step
    /// and gives up with [`CoreError::Cancelled`] once it is true.
    pub fn predict_open_loop_until(
        &self,
        x0: &Gaussian,
        actions: &[DVector<f64>],
        cancel: &dyn Fn() -> bool,
    ) -> Result<Vec<Gaussian>, CoreError> {
        let d = self.structure.state_dim;
        let u = self.structure.action_dim;
        check_input(d, &x0.mean, &x0.cov)?;
        let mut x = x0.clone();
        let mut out = Vec::with_capacity(actions.len());
        let mut m = DVector::zeros(d + u);
        let mut s = DMatrix::zeros(d + u, d + u);
        for a in actions {
            if cancel() {
                return Err(CoreError::Cancelled);
            }
            if a.len() != u {
                return Err(CoreError::DimensionMismatch {
                    what: "action",
                    expected: u,
                    got: a.len(),
                });
            }
            m.rows_mut(0, d).copy_from(&x.mean);
            m.rows_mut(d, u).copy_from(a);
            s.view_mut((0, 0), (d, d)).copy_from(&x.cov);
            let mo = self.moments(&m, &s)?;
            x = Gaussian {
                mean: mo.mean,
                cov: mo.cov,
            };
            out.push(x.clone());
        }
        Ok(out)
    }

    /// Deterministic one-step prediction at a known (x, u): the latent
    /// x_{t+1} ~ N(mean, cov) (D), with the GP's posterior variance on the
    /// modelled changes and Σ_κ on the reconstructed ones.
    pub fn predict_point(&self, x: &[f64], u: &[f64]) -> Result<Gaussian, CoreError> {
        let st = &self.structure;
        if x.len() != st.state_dim || u.len() != st.action_dim {
            return Err(CoreError::DimensionMismatch {
                what: "state and action of a point prediction",
                expected: st.state_dim + st.action_dim,
                got: x.len() + u.len(),
            });
        }
        if x.iter().chain(u).any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "state or action",
            });
        }
        let z = DMatrix::from_row_slice(1, st.gp_input_dim(), &st.gp_input(x, u));
        let (mean, var) = self.gp().predict(&z)?;
        let e = st.n_modelled();
        let mg = DVector::from_iterator(e, mean.row(0).iter().copied());
        let sg = DMatrix::from_diagonal(&DVector::from_iterator(e, var.row(0).iter().copied()));
        let n = self.n_in();
        let mut m = DVector::zeros(n);
        m.rows_mut(0, st.state_dim).copy_from_slice(x);
        m.rows_mut(st.state_dim, st.action_dim).copy_from_slice(u);
        let mo = self.reconstruction.next_state(
            &m,
            &DMatrix::zeros(n, n),
            &mg,
            &sg,
            &DMatrix::zeros(n, e),
        );
        Ok(Gaussian {
            mean: mo.mean,
            cov: mo.cov,
        })
    }

    /// As [`Self::predict_point`], for an observed next state: adds each
    /// modelled GP's noise σ_ε² and each reconstructed state's learned
    /// observation noise (σ_p² or σ_v²) to the diagonal.
    pub fn predict_point_observed(&self, x: &[f64], u: &[f64]) -> Result<Gaussian, CoreError> {
        let mut g = self.predict_point(x, u)?;
        for (j, &i) in self.structure.modelled.iter().enumerate() {
            g.cov[(i, i)] += self.gp().outputs[j].hyper.noise_var();
        }
        for (j, &i) in self.structure.reconstructed.iter().enumerate() {
            g.cov[(i, i)] += self.reconstructed_noise_var[j];
        }
        Ok(g)
    }

    /// One step from a Gaussian (state, action) with the moments of the
    /// change Δ = x_{t+1} − x_t, the form PILCO's GPs predict in (`gp0.m`
    /// returns Δ's moments and `propagate.m` adds them to the state's).
    ///
    /// With the input [x; u] ~ N(m, s) (m: D + U, s: (D + U) × (D + U)) and
    /// this block's moments of x' = x_{t+1} (μ': D, S': D × D, C = s⁻¹
    /// cov([x; u], x'): (D + U) × D), since x' = x + Δ:
    ///
    /// - E[Δ] = μ' − m_x (m_x = m[:D]);
    /// - cov(Δ) = S' + s_xx − cov(x, x') − cov(x, x')ᵀ, where cov(x, x') =
    ///   (s C)[:D, :] and s_xx = s[:D, :D] (the variance of a difference,
    ///   `propagate.m`'s S' = s_xx + S_Δ + cov(x, Δ) + cov(x, Δ)ᵀ solved
    ///   for S_Δ), symmetrised against rounding;
    /// - C_Δ = s⁻¹ cov([x; u], Δ) = C − [I_D; 0] ((D + U) × D, PILCO's
    ///   convention for the input–output covariance).
    pub fn predict_delta(&self, input: &Gaussian) -> Result<DeltaPrediction, CoreError> {
        let d = self.structure.state_dim;
        let mo = self.moments(&input.mean, &input.cov)?;
        let mut input_output_cov = mo.io.clone();
        for i in 0..d {
            input_output_cov[(i, i)] -= 1.0;
        }
        let sc = &input.cov * &mo.io;
        let cross = sc.rows(0, d).into_owned();
        let sxx = input.cov.view((0, 0), (d, d)).into_owned();
        let mut cov_delta = &mo.cov + &sxx - &cross - cross.transpose();
        cov_delta = (&cov_delta + cov_delta.transpose()) * 0.5;
        let mean_delta: DVector<f64> = &mo.mean - input.mean.rows(0, d);
        Ok(DeltaPrediction {
            delta: Gaussian {
                mean: mean_delta,
                cov: cov_delta,
            },
            next_state: Gaussian {
                mean: mo.mean,
                cov: mo.cov,
            },
            input_output_cov,
        })
    }
}

/// One step as [`DynamicsModel::predict_delta`] gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct DeltaPrediction {
    /// Δ = x_{t+1} − x_t ~ N(mean: D, cov: D × D).
    pub delta: Gaussian,
    /// x_{t+1} ~ N(mean: D, cov: D × D).
    pub next_state: Gaussian,
    /// C_Δ = cov([x; u])⁻¹ cov([x; u], Δ), (D + U) × D.
    pub input_output_cov: DMatrix<f64>,
}

/// Per direction j: out_j (r × c2) = β out_j + x_j y, where x_j (r × c) is
/// column j of `x` ((r·c) × k) reshaped and out ((r·c2) × k) likewise.
fn right_mul_each(x: &DMatrix<f64>, r: usize, y: &DMatrix<f64>, beta: f64, out: &mut DMatrix<f64>) {
    let (c, c2) = y.shape();
    let k = x.ncols();
    debug_assert_eq!(x.nrows(), r * c);
    debug_assert_eq!(out.shape(), (r * c2, k));
    if r * c2 == 0 {
        return;
    }
    if r * c == 0 {
        if beta != 1.0 {
            *out *= beta;
        }
        return;
    }
    let xs = x.as_slice();
    let os = out.as_mut_slice();
    for j in 0..k {
        let xj = DMatrixView::from_slice(&xs[j * r * c..(j + 1) * r * c], r, c);
        let mut oj = DMatrixViewMut::from_slice(&mut os[j * r * c2..(j + 1) * r * c2], r, c2);
        oj.gemm(1.0, &xj, y, beta);
    }
}

/// out ((r·c2) × k) = β out + a x_j for every direction j at once: `x`
/// ((c·c2) × k) is in memory the c × (c2·k) matrix [x_1 … x_k], so this is
/// one GEMM with `a` (r × c).
fn left_mul_all(a: &DMatrix<f64>, x: &DMatrix<f64>, beta: f64, out: &mut DMatrix<f64>) {
    let (r, c) = a.shape();
    let k = x.ncols();
    if k == 0 || r == 0 {
        return;
    }
    let c2k = x.len().checked_div(c).unwrap_or(out.len() / r);
    debug_assert_eq!(out.len(), r * c2k);
    let mut ov = DMatrixViewMut::from_slice(out.as_mut_slice(), r, c2k);
    if c == 0 {
        ov *= beta;
        return;
    }
    let xv = DMatrixView::from_slice(x.as_slice(), c, c2k);
    ov.gemm(1.0, a, &xv, beta);
}

/// The joint Gaussian over w = [x; t; u] built from [x; u] ~ N(m, s) by the
/// model's own features (the one-step entry), with B = s⁻¹ cov([x; u], w)
/// ((D + U) × W) and tangents along k directions.
struct OneStepJoint {
    m: DVector<f64>,
    s: DMatrix<f64>,
    /// W × k.
    dm: DMatrix<f64>,
    /// W² × k.
    ds: DMatrix<f64>,
    b: DMatrix<f64>,
    /// ((D + U)·W) × k; None when B is constant (no angles).
    db: Option<DMatrix<f64>>,
}

/// What [`DynamicsModel::step_on_joint`] computes: x_{t+1}'s moments with
/// tangents, and the GP block's C_g = S_z⁻¹ cov(z, Δs) (A × E) with its
/// tangents ((A·E) × k).
struct JointStep {
    next: NextState,
    gp_io: DMatrix<f64>,
    gp_dio: DMatrix<f64>,
}

impl DynamicsModel {
    /// The layout of w for the model's own features (the one-step entry).
    fn own_layout(&self) -> Result<AugmentedLayout, CoreError> {
        let st = &self.structure;
        AugmentedLayout::new(st.state_dim, st.action_dim, &st.angles)
    }

    /// Steps 1–2 of the module doc for the one-step entry: w from
    /// [x; u] ~ N(m, s), m_w = [m_x; M_t; m_u], S_w = Bᵀ s B except the
    /// trig block, which is S_t; B = [E_x | C_t | E_u]. With angles the
    /// trig block's Jacobians are contracted with the directions and
    /// Bᵀ s B is differentiated by the product rule ([`Tan`]).
    fn one_step_joint(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
    ) -> Result<OneStepJoint, CoreError> {
        let n = self.n_in();
        check_input(n, m, s)?;
        check_directions(n, dm, ds)?;
        let k = dm.ncols();
        let Some(trig) = &self.trig else {
            // No angles: w = [x; u] itself.
            return Ok(OneStepJoint {
                m: m.clone(),
                s: s.clone(),
                dm: dm.clone(),
                ds: ds.clone(),
                b: DMatrix::identity(n, n),
                db: None,
            });
        };
        let d = self.structure.state_dim;
        let kk = 2 * self.structure.angles.len();
        let w = n + kk;
        let mut mw = DVector::zeros(w);
        let mut mw_d = DMatrix::zeros(w, k);
        let mut b = DMatrix::zeros(n, w);
        for src in 0..n {
            let wi = if src < d { src } else { src + kk };
            mw[wi] = m[src];
            mw_d.row_mut(wi).copy_from(&dm.row(src));
            b[(src, wi)] = 1.0;
        }
        let (tm, tt) = if k == 0 {
            (trig.moments(m, s)?, None)
        } else {
            let (tm, tj) = trig.moments_with_jacobians(m, s)?;
            let tt = tj.contract(dm, ds, true)?;
            (tm, Some(tt))
        };
        mw.rows_mut(d, kk).copy_from(&tm.mean);
        b.columns_mut(d, kk).copy_from(&tm.io);
        let Some(tt) = tt else {
            let mut sw = b.transpose() * s * &b;
            sw.view_mut((d, d), (kk, kk)).copy_from(&tm.cov);
            return Ok(OneStepJoint {
                m: mw,
                s: sw,
                dm: mw_d,
                ds: DMatrix::zeros(w * w, 0),
                b,
                db: None,
            });
        };
        mw_d.rows_mut(d, kk).copy_from(&tt.dmean);
        // Columns d..d+kk of B are rows n·d.. of vec B.
        let mut b_d = DMatrix::zeros(n * w, k);
        b_d.rows_mut(n * d, n * kk).copy_from(&tt.dio);
        let t_b = Tan::new(b, b_d);
        let t_s = Tan::new(s.clone(), ds.clone());
        let t_sw = t_b.t().mul(&t_s).mul(&t_b);
        let (mut sw, mut sw_d) = (t_sw.v, t_sw.d.unwrap_or_else(|| DMatrix::zeros(w * w, k)));
        for q in 0..kk {
            for p in 0..kk {
                sw[(d + p, d + q)] = tm.cov[(p, q)];
                sw_d.row_mut((d + p) + w * (d + q))
                    .copy_from(&tt.dcov.row(p + kk * q));
            }
        }
        Ok(OneStepJoint {
            m: mw,
            s: sw,
            dm: mw_d,
            ds: sw_d,
            b: t_b.v,
            db: t_b.d,
        })
    }

    /// Steps 3–4 of the module doc from the joint over w (layout W = `wdim`):
    /// the GP input z = w at `z_idx` (a selection, so m_z, S_z and their
    /// tangents are rows of w's), GP moment matching with its Jacobians
    /// contracted with z's tangents, X = cov([x; u], Δs) = S_w[xu, z] C_g,
    /// and x_{t+1} = N ξ + P_r κ ([`Reconstruction::next_state_cross`]).
    ///
    /// Tangents (forward mode, k directions; none computed for k = 0):
    /// dX = dS_w[xu, z] C_g + S_w[xu, z] dC_g, dmean = N_1 dm_xu + N_2 dM_g,
    /// d cov = (F + Fᵀ)/2 with F = (N_1 ds_xu) N_1ᵀ + (2 N_1 dX + N_2 dS_g) N_2ᵀ
    /// (the symmetrised derivative of N_1 s N_1ᵀ + T + Tᵀ + N_2 S_g N_2ᵀ,
    /// T = N_1 X N_2ᵀ). All products with the k directions are single GEMMs
    /// on the stacked tangents or one small GEMM per direction.
    #[allow(clippy::too_many_arguments)]
    fn step_on_joint(
        &self,
        wdim: usize,
        z_idx: &[usize],
        xu_idx: &[usize],
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
    ) -> Result<JointStep, CoreError> {
        let (mz, sz, mz_d, sz_d) = select_input(wdim, z_idx, m, s, dm, ds)?;
        let k = dm.ncols();
        let n = xu_idx.len();
        let a = z_idx.len();
        let m_xu = DVector::from_fn(n, |i, _| m[xu_idx[i]]);
        let s_xu = DMatrix::from_fn(n, n, |i, j| s[(xu_idx[i], xu_idx[j])]);
        let s_xz = DMatrix::from_fn(n, a, |i, j| s[(xu_idx[i], z_idx[j])]);
        let (g, gt) = if k == 0 {
            (self.gp.moments(&mz, &sz)?, None)
        } else {
            let (g, gj) = self.gp.moments_with_jacobians(&mz, &sz)?;
            let gt = gj.contract(&mz_d, &sz_d, true)?;
            (g, Some(gt))
        };
        let e = g.mean.len();
        let x = &s_xz * &g.io;
        let rec = &self.reconstruction;
        let (mean, cov) = rec.next_state_cross(&m_xu, &s_xu, &g.mean, &g.cov, &x);
        if mean.iter().chain(cov.iter()).any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "predicted next-state moments",
            });
        }
        let d = self.structure.state_dim;
        let next = Gaussian { mean, cov };
        let Some(gt) = gt else {
            return Ok(JointStep {
                next: NextState {
                    next,
                    dmean: DMatrix::zeros(d, 0),
                    dcov: DMatrix::zeros(d * d, 0),
                },
                gp_io: g.io,
                gp_dio: DMatrix::zeros(a * e, 0),
            });
        };
        // Rows of [x; u] and of its cross block with z in w's tangents.
        let mut dm_xu = DMatrix::zeros(n, k);
        let mut ds_xu = DMatrix::zeros(n * n, k);
        let mut ds_xz = DMatrix::zeros(n * a, k);
        for (i, &wi) in xu_idx.iter().enumerate() {
            dm_xu.row_mut(i).copy_from(&dm.row(wi));
            for (j, &wj) in xu_idx.iter().enumerate() {
                ds_xu.row_mut(i + n * j).copy_from(&ds.row(wi + wdim * wj));
            }
            for (j, &wj) in z_idx.iter().enumerate() {
                ds_xz.row_mut(i + n * j).copy_from(&ds.row(wi + wdim * wj));
            }
        }
        let mut dx = DMatrix::zeros(n * e, k);
        right_mul_each(&ds_xz, n, &g.io, 0.0, &mut dx);
        left_mul_all(&s_xz, &gt.dio, 1.0, &mut dx);

        let (n1, n2) = (&rec.n_xu, &rec.n_ds);
        let mut dmean = DMatrix::zeros(d, k);
        dmean.gemm(1.0, n1, &dm_xu, 0.0);
        dmean.gemm(1.0, n2, &gt.dmean, 1.0);
        let n1t = n1.transpose();
        let n2t = n2.transpose();
        let mut y = DMatrix::zeros(d * n, k);
        left_mul_all(n1, &ds_xu, 0.0, &mut y);
        let mut v = DMatrix::zeros(d * e, k);
        left_mul_all(n1, &dx, 0.0, &mut v);
        v *= 2.0;
        left_mul_all(n2, &gt.dcov, 1.0, &mut v);
        let mut f = DMatrix::zeros(d * d, k);
        right_mul_each(&y, d, &n1t, 0.0, &mut f);
        right_mul_each(&v, d, &n2t, 1.0, &mut f);
        // d cov_j = (F_j + F_jᵀ)/2.
        let mut dcov = f;
        {
            let ds_ = dcov.as_mut_slice();
            for j in 0..k {
                let col = &mut ds_[j * d * d..(j + 1) * d * d];
                for c in 0..d {
                    for r in 0..c {
                        let (p, q) = (r + d * c, c + d * r);
                        let avg = 0.5 * (col[p] + col[q]);
                        col[p] = avg;
                        col[q] = avg;
                    }
                }
            }
        }
        if [&dmean, &dcov, &gt.dio]
            .iter()
            .any(|j| j.iter().any(|v| !v.is_finite()))
        {
            return Err(CoreError::NonFinite {
                what: "dynamics Jacobians",
            });
        }
        Ok(JointStep {
            next: NextState { next, dmean, dcov },
            gp_io: g.io,
            gp_dio: gt.dio,
        })
    }

    /// The one-step entry with tangents: [x; u] ~ N(m, s) → w by the model's
    /// own features ([`Self::one_step_joint`]) → [`Self::step_on_joint`], and
    /// C = s⁻¹ cov([x; u], x_{t+1}) = N_1ᵀ + G N_2ᵀ with G = B_z C_g
    /// (B_z = B's columns at z: cov([x; u], z) = s B_z, so
    /// cov([x; u], Δs) = s B_z C_g), dC = (dB_z C_g + B_z dC_g) N_2ᵀ.
    /// Nothing scales with (D + U)² directions unless the caller asks for
    /// them (the Jacobians).
    fn moments_and_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        want_io: bool,
    ) -> Result<(Moments, Tangents), CoreError> {
        let n = self.n_in();
        let joint = self.one_step_joint(m, s, dm, ds)?;
        let layout = self.own_layout()?;
        let w = layout.dim();
        let z_idx = layout.indices(&self.structure.gp_inputs)?;
        let xu_idx = layout.state_action_indices();
        let step =
            self.step_on_joint(w, &z_idx, &xu_idx, &joint.m, &joint.s, &joint.dm, &joint.ds)?;
        let k = dm.ncols();
        let a = z_idx.len();
        let e = step.gp_io.ncols();
        let rec = &self.reconstruction;
        let b_z = DMatrix::from_fn(n, a, |i, j| joint.b[(i, z_idx[j])]);
        let gmat = &b_z * &step.gp_io;
        let io = rec.n_xu.transpose() + &gmat * rec.n_ds.transpose();
        let d = self.structure.state_dim;
        let mut dio = DMatrix::zeros(n * d, k);
        if want_io && k > 0 {
            let mut dg = DMatrix::zeros(n * e, k);
            left_mul_all(&b_z, &step.gp_dio, 0.0, &mut dg);
            if let Some(db) = &joint.db {
                let mut db_z = DMatrix::zeros(n * a, k);
                for (j, &wj) in z_idx.iter().enumerate() {
                    db_z.rows_mut(n * j, n).copy_from(&db.rows(n * wj, n));
                }
                right_mul_each(&db_z, n, &step.gp_io, 1.0, &mut dg);
            }
            right_mul_each(&dg, n, &rec.n_ds.transpose(), 0.0, &mut dio);
            if dio.iter().any(|v| !v.is_finite()) {
                return Err(CoreError::NonFinite {
                    what: "dynamics Jacobians",
                });
            }
        }
        let NextState { next, dmean, dcov } = step.next;
        let out = finite(Moments {
            mean: next.mean,
            cov: next.cov,
            io,
        })?;
        Ok((out, Tangents { dmean, dcov, dio }))
    }
}

impl GaussianBlock for DynamicsModel {
    fn input_dim(&self) -> usize {
        self.n_in()
    }

    fn output_dim(&self) -> usize {
        self.structure.state_dim
    }

    /// The moments-only fast path: x_{t+1}'s mean (D), covariance (D × D)
    /// and C = s⁻¹ cov([x; u], x_{t+1}) ((D + U) × D).
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        let n = self.n_in();
        let (mo, _) = self.moments_and_tangents(
            m,
            s,
            &DMatrix::zeros(n, 0),
            &DMatrix::zeros(n * n, 0),
            false,
        )?;
        Ok(mo)
    }

    /// All Jacobians: [`Self::moments_and_tangents`] along the identity
    /// directions of (m, s) (A_in + A_in² of them).
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let n = self.n_in();
        check_input(n, m, s)?;
        let (dm, ds) = identity_directions(n, n + n * n);
        let (mo, t) = self.moments_and_tangents(m, s, &dm, &ds, true)?;
        Ok((
            mo,
            InputJacobians::from_identity_directions(&t.dmean, &t.dcov, &t.dio, n),
        ))
    }

    /// Derivatives along the caller's k directions without forming the
    /// (D + U)²-column Jacobians ([`Self::moments_and_tangents`]).
    fn moments_with_tangents(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
        want_io: bool,
    ) -> Result<(Moments, Tangents), CoreError> {
        self.moments_and_tangents(m, s, dm, ds, want_io)
    }
}

fn finite(m: Moments) -> Result<Moments, CoreError> {
    if m.mean
        .iter()
        .chain(m.cov.iter())
        .chain(m.io.iter())
        .any(|v| !v.is_finite())
    {
        return Err(CoreError::NonFinite {
            what: "predicted next-state moments",
        });
    }
    Ok(m)
}

impl Dynamics for DynamicsModel {
    fn state_dim(&self) -> usize {
        self.structure.state_dim
    }

    fn point_model(&self) -> Option<&DynamicsModel> {
        Some(self)
    }

    fn action_dim(&self) -> usize {
        self.structure.action_dim
    }

    fn feature_angles(&self) -> Vec<usize> {
        self.structure.angles.clone()
    }

    fn set_threads(&mut self, threads: usize) {
        DynamicsModel::set_threads(self, threads);
    }

    /// Steps 3–4 of the module doc on the propagation's joint over w: the GP
    /// input is the selection [`Structure::gp_inputs`] of w, so its
    /// covariances with the action are the policy's ([`Self::step_on_joint`]).
    fn next_state(
        &self,
        w: &AugmentedLayout,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
        dm: &DMatrix<f64>,
        ds: &DMatrix<f64>,
    ) -> Result<NextState, CoreError> {
        let st = &self.structure;
        if w.state_dim() != st.state_dim || w.action_dim() != st.action_dim {
            return Err(CoreError::DimensionMismatch {
                what: "augmented state layout (states + actions)",
                expected: st.state_dim + st.action_dim,
                got: w.state_dim() + w.action_dim(),
            });
        }
        let z_idx = w.indices(&st.gp_inputs)?;
        let xu_idx = w.state_action_indices();
        Ok(self
            .step_on_joint(w.dim(), &z_idx, &xu_idx, m, s, dm, ds)?
            .next)
    }

    /// [`Self::next_state`]'s moments with the pullback of
    /// [`ModelAdjoint`]: the GP block's own pullback ([`GpPullback`], at
    /// its input size A, no Jacobian matrices), nothing at W² directions.
    fn next_state_adjoint(
        &self,
        w: &AugmentedLayout,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Gaussian, Box<dyn StateAdjoint>), CoreError> {
        let st = &self.structure;
        if w.state_dim() != st.state_dim || w.action_dim() != st.action_dim {
            return Err(CoreError::DimensionMismatch {
                what: "augmented state layout (states + actions)",
                expected: st.state_dim + st.action_dim,
                got: w.state_dim() + w.action_dim(),
            });
        }
        let wdim = w.dim();
        check_input(wdim, m, s)?;
        let z_idx = w.indices(&st.gp_inputs)?;
        let xu_idx = w.state_action_indices();
        let (n, a) = (xu_idx.len(), z_idx.len());
        let mz = DVector::from_fn(a, |i, _| m[z_idx[i]]);
        let sz = DMatrix::from_fn(a, a, |i, j| s[(z_idx[i], z_idx[j])]);
        let m_xu = DVector::from_fn(n, |i, _| m[xu_idx[i]]);
        let s_xu = DMatrix::from_fn(n, n, |i, j| s[(xu_idx[i], xu_idx[j])]);
        let s_xz = DMatrix::from_fn(n, a, |i, j| s[(xu_idx[i], z_idx[j])]);
        let (g, gj) = self.gp.moments_with_gp_pullback(&mz, &sz)?;
        let x = &s_xz * &g.io;
        let rec = &self.reconstruction;
        let (mean, cov) = rec.next_state_cross(&m_xu, &s_xu, &g.mean, &g.cov, &x);
        if mean.iter().chain(cov.iter()).any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "predicted next-state moments",
            });
        }
        let adjoint = ModelAdjoint {
            wdim,
            z_idx,
            xu_idx,
            n1: rec.n_xu.clone(),
            n2: rec.n_ds.clone(),
            s_xz,
            gp_io: g.io,
            gj,
        };
        Ok((Gaussian { mean, cov }, Box::new(adjoint)))
    }
}

/// The pullback of [`DynamicsModel::step_on_joint`] (reverse mode of its
/// tangent rules): with G = (Σ̄' + Σ̄'ᵀ)/2 (the covariance is symmetrised),
/// m̄_xu = N_1ᵀ μ̄', M̄_g = N_2ᵀ μ̄', s̄_xu = N_1ᵀ G N_1,
/// X̄ = 2 N_1ᵀ G N_2 (T + Tᵀ with T = N_1 X N_2ᵀ), S̄_g = N_2ᵀ G N_2; then
/// X = S_w[xu, z] C_g gives s̄_xz = X̄ C_gᵀ and C̄_g = S_w[xu, z]ᵀ X̄, and the
/// GP block's pullback takes (M̄_g, S̄_g, C̄_g) to (m̄_z, s̄_z); all scatter
/// back to w's entries.
struct ModelAdjoint {
    wdim: usize,
    z_idx: Vec<usize>,
    xu_idx: Vec<usize>,
    n1: DMatrix<f64>,
    n2: DMatrix<f64>,
    s_xz: DMatrix<f64>,
    gp_io: DMatrix<f64>,
    gj: GpPullback,
}

impl StateAdjoint for ModelAdjoint {
    fn pullback(
        &self,
        mean_bar: &DVector<f64>,
        cov_bar: &DMatrix<f64>,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let g = (cov_bar + cov_bar.transpose()) * 0.5;
        let m_xu = self.n1.tr_mul(mean_bar);
        let mg = self.n2.tr_mul(mean_bar);
        let gn1 = &g * &self.n1;
        let gn2 = &g * &self.n2;
        let s_xu = self.n1.tr_mul(&gn1);
        let x_bar = self.n1.tr_mul(&gn2) * 2.0;
        let sg = self.n2.tr_mul(&gn2);
        let s_xz = &x_bar * self.gp_io.transpose();
        let cg = self.s_xz.tr_mul(&x_bar);
        let (mz, sz) = self.gj.apply(Some(&mg), Some(&sg), Some(&cg));
        let w = self.wdim;
        let mut mbar = DVector::zeros(w);
        let mut sbar = DMatrix::zeros(w, w);
        for (i, &wi) in self.xu_idx.iter().enumerate() {
            mbar[wi] += m_xu[i];
            for (j, &wj) in self.xu_idx.iter().enumerate() {
                sbar[(wi, wj)] += s_xu[(i, j)];
            }
            for (j, &wj) in self.z_idx.iter().enumerate() {
                sbar[(wi, wj)] += s_xz[(i, j)];
            }
        }
        for (i, &wi) in self.z_idx.iter().enumerate() {
            mbar[wi] += mz[i];
            for (j, &wj) in self.z_idx.iter().enumerate() {
                sbar[(wi, wj)] += sz[(i, j)];
            }
        }
        (mbar, sbar)
    }
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;

    use super::*;
    use crate::core::moments::mc::{assert_close_to_mc, monte_carlo};
    use crate::core::moments::testing::{check_input_jacobians, random_spd, random_vector, rng};
    use crate::core::relations::{Kappa, LinearRelation, Method, PositionVelocityPair};
    use rand::Rng;
    use rand_distr::StandardNormal;

    /// Pendulum-like: x = [θ̇, θ], θ an angle, (θ, θ̇) a pair, U = 1.
    fn spec(method: Method) -> ModelSpec {
        let pair = PositionVelocityPair {
            position: 1,
            velocity: 0,
        };
        match method {
            Method::Standard => ModelSpec::standard(2, 1, 0.1, vec![1]),
            Method::Linear => {
                let mut s = ModelSpec::standard(2, 1, 0.1, vec![1]);
                s.method = Method::Linear;
                s.relation = Some(LinearRelation {
                    reconstructed: vec![1],
                    m: DMatrix::from_row_slice(1, 4, &[0.1, 0.02, -0.03, 0.05]),
                });
                s.kappa = vec![Kappa::Variance(1e-3)];
                s
            }
            m => ModelSpec::with_pairs(m, 2, 1, 0.1, vec![1], vec![pair]),
        }
    }

    /// Random smooth transitions (n of them), not a physical system: the
    /// blocks' algebra does not care.
    fn data(n: usize, seed: u64) -> Transitions {
        let mut r = rng(seed);
        let x = DMatrix::from_fn(n, 2, |_, j| r.random_range(-2.0f64..2.0) * (1.0 + j as f64));
        let u = DMatrix::from_fn(n, 1, |_, _| r.random_range(-1.0f64..1.0));
        let next = DMatrix::from_fn(n, 2, |i, j| {
            x[(i, j)]
                + if j == 0 {
                    0.3 * (x[(i, 1)]).sin() + 0.2 * u[(i, 0)]
                } else {
                    0.1 * x[(i, 0)] + 0.05 * x[(i, 1)].cos()
                }
        });
        Transitions::new(x, u, next).unwrap()
    }

    fn model(method: Method, kappa_var: f64) -> DynamicsModel {
        let sp = spec(method);
        let st = sp.validate().unwrap();
        let a = st.gp_input_dim();
        let hypers: Vec<SeArdHyper> = (0..st.n_modelled())
            .map(|e| {
                let mut v = vec![0.2 + 0.1 * e as f64; a];
                v.extend([-0.5 + 0.3 * e as f64, -2.5]);
                SeArdHyper::from_slice(&v)
            })
            .collect();
        let kv = vec![kappa_var; st.n_reconstructed()];
        DynamicsModel::from_hyperparameters(sp, &data(25, 3), &hypers, &kv).unwrap()
    }

    /// Every relation kind of a pair (core::relations::relation) on the
    /// pendulum-like model, as (label, model): semi-implicit and explicit
    /// Euler, a law with an action term, an explicit linear row and a
    /// learned law (fitted on the model's data) for integral
    /// reconstruction; semi-implicit Euler and the law inverted for
    /// derivative reconstruction.
    fn relation_models(kappa_var: f64) -> Vec<(String, DynamicsModel)> {
        use crate::core::relations::{LinearRow, PairLaw, Relation};
        let law = Relation::Law(PairLaw {
            a: 0.9,
            b: 0.7,
            states: vec![],
            actions: vec![(0, 0.02)],
        });
        let linear = Relation::Linear(LinearRow {
            state: vec![0.1, 0.0],
            action: vec![-0.01],
            change: vec![0.06, 0.0],
        });
        let learned = Relation::from_name("learned").unwrap();
        let cases = [
            (Method::Integral, Relation::SemiImplicitEuler),
            (Method::Integral, Relation::Euler),
            (Method::Integral, law.clone()),
            (Method::Integral, linear),
            (Method::Integral, learned),
            (Method::Derivative, Relation::SemiImplicitEuler),
            (Method::Derivative, law),
        ];
        cases
            .into_iter()
            .map(|(method, rel)| {
                let mut sp = spec(method);
                sp.relations = vec![rel.clone()];
                let st = sp.validate().unwrap();
                let a = st.gp_input_dim();
                let mut v = vec![0.2; a];
                v.extend([-0.5, -2.5]);
                let hypers = vec![SeArdHyper::from_slice(&v)];
                let mdl =
                    DynamicsModel::from_hyperparameters(sp, &data(25, 3), &hypers, &[kappa_var])
                        .unwrap();
                (format!("{} {}", method.name(), rel.name()), mdl)
            })
            .collect()
    }

    // Reference: central finite differences (rel. error < 1e-6) for every
    // relation kind, and the same moments on both paths.
    #[test]
    fn every_relation_kind_has_jacobians_matching_finite_differences() {
        let mut r = rng(24);
        for (label, mdl) in relation_models(0.01) {
            assert!(!mdl.structure().has_unfitted_relations(), "{label}");
            let m = random_vector(&mut r, 3, 1.0);
            let s = random_spd(&mut r, 3, 0.3);
            let worst = check_input_jacobians(&mdl, &m, &s, 1e-6);
            assert!(worst.is_finite(), "{label}");
            let a = mdl.moments(&m, &s).unwrap();
            let (b, _) = mdl.moments_with_jacobians(&m, &s).unwrap();
            assert!((&a.cov - &b.cov).amax() < 1e-12, "{label}");
        }
    }

    // Reference: 10⁵ Monte Carlo samples of the model's own assumption
    // (as `moments_match_monte_carlo_of_the_gaussian_feature_model`, which
    // pushes Δs through each structure's M row by row in `sample_next`,
    // i.e. eq. 7 applied sample by sample), for every relation kind: mean,
    // covariance and s C within 5 standard errors + 1e-4.
    #[test]
    fn every_relation_kind_matches_monte_carlo_of_eq7() {
        for (k, (label, mdl)) in relation_models(0.02).into_iter().enumerate() {
            let seed = 60 + k as u64;
            let mut r = rng(seed);
            let m = random_vector(&mut r, 3, 0.7);
            let s = random_spd(&mut r, 3, 0.2);
            let aug = mdl.trig.as_ref().unwrap().augment(&m, &s).unwrap();
            let noise = RefCell::new(rng(seed + 100));
            let f = |w: &DVector<f64>| {
                let z = [w[0], w[3], w[4], w[2]];
                sample_next(&mdl, &w.as_slice()[..3], &z, &mut noise.borrow_mut())
            };
            let mc = monte_carlo(&f, &aug.mean, &aug.cov, 100_000, seed);
            let an = mdl.moments(&m, &s).unwrap();
            let tol = |se: f64| 5.0 * se + 1e-4;
            for i in 0..2 {
                assert!(
                    (an.mean[i] - mc.mean[i]).abs() <= tol(mc.mean_se[i]),
                    "{label}: mean {i}"
                );
                for j in 0..2 {
                    assert!(
                        (an.cov[(i, j)] - mc.cov[(i, j)]).abs() <= tol(mc.cov_se[(i, j)]),
                        "{label}: cov[{i},{j}] {} vs {}",
                        an.cov[(i, j)],
                        mc.cov[(i, j)]
                    );
                }
            }
            let cross = &mc.chol * &mc.white_io;
            let cross_se = mc.chol.map(|v| v * v) * mc.white_io_se.map(|v| v * v);
            let sc = &s * &an.io;
            for a in 0..3 {
                for i in 0..2 {
                    assert!(
                        (sc[(a, i)] - cross[(a, i)]).abs() <= tol(cross_se[(a, i)].sqrt()),
                        "{label}: s C [{a},{i}]"
                    );
                }
            }
        }
    }

    // A learned relation cannot predict before it is fitted: from_parts
    // refuses it (training and the import path fit it first).
    #[test]
    fn unfitted_learned_relations_cannot_predict() {
        let mdl = model(Method::Integral, 0.01);
        let mut sp = spec(Method::Integral);
        sp.relations = vec![crate::core::relations::Relation::from_name("learned").unwrap()];
        let r = DynamicsModel::from_parts(
            sp,
            mdl.gp().clone(),
            DVector::from_element(1, 0.01),
            DVector::zeros(1),
            TrainingMetrics::default(),
        );
        assert!(matches!(r, Err(CoreError::InvalidSpec(m)) if m.contains("must be fitted")));
    }

    const METHODS: [Method; 4] = [
        Method::Standard,
        Method::Integral,
        Method::Derivative,
        Method::Linear,
    ];

    // Reference: central finite differences of the moments (testing.rs,
    // covariance perturbed symmetrically), relative error < 1e-6, for every
    // method on the pendulum-like model, at several seeded inputs.
    #[test]
    fn jacobians_match_finite_differences() {
        let mut r = rng(21);
        for method in METHODS {
            let mdl = model(method, 0.01);
            for _ in 0..2 {
                let m = random_vector(&mut r, 3, 1.0);
                let s = random_spd(&mut r, 3, 0.3);
                let worst = check_input_jacobians(&mdl, &m, &s, 1e-6);
                assert!(worst.is_finite(), "{method:?}");
            }
        }
    }

    // Reference: central finite differences (rel. error < 1e-6) on a
    // 4-state, 2-action model with two pairs, one of whose positions is an
    // angle and one state order that interleaves modelled and reconstructed
    // states, and on the same model without angles (no trig block): the
    // index bookkeeping of z, C_z and N is exercised beyond the pendulum.
    #[test]
    fn jacobians_match_finite_differences_with_two_pairs() {
        let pairs = vec![
            PositionVelocityPair {
                position: 0,
                velocity: 2,
            },
            PositionVelocityPair {
                position: 3,
                velocity: 1,
            },
        ];
        let mut r = rng(23);
        let n = 20;
        let x = DMatrix::from_fn(n, 4, |_, _| r.random_range(-1.5f64..1.5));
        let u = DMatrix::from_fn(n, 2, |_, _| r.random_range(-1.0f64..1.0));
        let next = DMatrix::from_fn(n, 4, |i, j| {
            x[(i, j)] + 0.2 * x[(i, (j + 1) % 4)].sin() + 0.1 * u[(i, j % 2)]
        });
        let data = Transitions::new(x, u, next).unwrap();
        for angles in [vec![3], vec![]] {
            for method in [Method::Standard, Method::Integral, Method::Derivative] {
                let sp = match method {
                    Method::Standard => ModelSpec::standard(4, 2, 0.05, angles.clone()),
                    m => ModelSpec::with_pairs(m, 4, 2, 0.05, angles.clone(), pairs.clone()),
                };
                let st = sp.validate().unwrap();
                let a = st.gp_input_dim();
                let hypers: Vec<SeArdHyper> = (0..st.n_modelled())
                    .map(|e| {
                        let mut v: Vec<f64> = (0..a).map(|d| 0.1 * (d + e) as f64).collect();
                        v.extend([-0.3, -2.0]);
                        SeArdHyper::from_slice(&v)
                    })
                    .collect();
                let kv = vec![0.003; st.n_reconstructed()];
                let mdl = DynamicsModel::from_hyperparameters(sp, &data, &hypers, &kv).unwrap();
                let m = random_vector(&mut r, 6, 0.8);
                let s = random_spd(&mut r, 6, 0.2);
                check_input_jacobians(&mdl, &m, &s, 1e-6);
                let a1 = mdl.moments(&m, &s).unwrap();
                let (a2, _) = mdl.moments_with_jacobians(&m, &s).unwrap();
                assert!((&a1.cov - &a2.cov).amax() < 1e-12, "{method:?} {angles:?}");
            }
        }
    }

    // Reference: the one-step entry. For w built from a Gaussian (x, u) by
    // the model's own features (m_w = [m_x; M_t; m_u], S_w with
    // cov([x; u], t) = s C_t), the joint entry reads the same GP input and
    // must return the same x_{t+1} to round-off; directions along w give
    // the one-step tangents pushed through that augmentation.
    #[test]
    fn joint_entry_equals_the_one_step_entry_on_a_gaussian_pair() {
        let mut r = rng(24);
        for method in METHODS {
            let mdl = model(method, 0.01);
            let m = random_vector(&mut r, 3, 1.0);
            let s = random_spd(&mut r, 3, 0.3);
            let joint = mdl
                .one_step_joint(&m, &s, &DMatrix::zeros(3, 0), &DMatrix::zeros(9, 0))
                .unwrap();
            let layout = mdl.own_layout().unwrap();
            let w = layout.dim();
            let a = mdl
                .next_state(
                    &layout,
                    &joint.m,
                    &joint.s,
                    &DMatrix::zeros(w, 0),
                    &DMatrix::zeros(w * w, 0),
                )
                .unwrap();
            let b = mdl.moments(&m, &s).unwrap();
            assert!((&a.next.mean - &b.mean).amax() < 1e-13, "{method:?}");
            assert!((&a.next.cov - &b.cov).amax() < 1e-13, "{method:?}");
            // A layout of other dimensions is an error, not a panic.
            assert!(
                mdl.next_state(
                    &AugmentedLayout::new(2, 2, &[1]).unwrap(),
                    &joint.m,
                    &joint.s,
                    &DMatrix::zeros(w, 0),
                    &DMatrix::zeros(w * w, 0)
                )
                .is_err()
            );
        }
    }

    // Reference: central differences of the joint entry's moments along
    // random directions of (m_w, S_w) (symmetric S_w directions), relative
    // error < 1e-6, for every method.
    #[test]
    fn joint_entry_tangents_match_finite_differences() {
        let mut r = rng(25);
        let layout = AugmentedLayout::new(2, 1, &[1]).unwrap();
        let w = layout.dim();
        for method in METHODS {
            let mdl = model(method, 0.01);
            let m = random_vector(&mut r, w, 0.7);
            let s = random_spd(&mut r, w, 0.2);
            let k = 3;
            let dm = DMatrix::from_fn(w, k, |_, _| r.random_range(-1.0f64..1.0));
            let mut ds = DMatrix::zeros(w * w, k);
            for j in 0..k {
                let b = random_spd(&mut r, w, 0.05);
                ds.set_column(j, &DVector::from_column_slice(b.as_slice()));
            }
            let an = mdl.next_state(&layout, &m, &s, &dm, &ds).unwrap();
            let h = 1e-6;
            let none = (DMatrix::zeros(w, 0), DMatrix::zeros(w * w, 0));
            for j in 0..k {
                let dsj = DMatrix::from_column_slice(w, w, ds.column(j).as_slice());
                let at = |t: f64| {
                    mdl.next_state(
                        &layout,
                        &(&m + dm.column(j) * t),
                        &(&s + &dsj * t),
                        &none.0,
                        &none.1,
                    )
                    .unwrap()
                    .next
                };
                let (up, dn) = (at(h), at(-h));
                let fd_m = (&up.mean - &dn.mean) / (2.0 * h);
                let fd_c = (&up.cov - &dn.cov) / (2.0 * h);
                let an_m = an.dmean.column(j).into_owned();
                let an_c = DMatrix::from_column_slice(2, 2, an.dcov.column(j).as_slice());
                let scale = |a: f64, b: f64| a.max(b).max(1e-8);
                assert!(
                    (&fd_m - &an_m).amax() < 1e-6 * scale(fd_m.amax(), an_m.amax()),
                    "{method:?} dmean {fd_m} vs {an_m}"
                );
                assert!(
                    (&fd_c - &an_c).amax() < 1e-6 * scale(fd_c.amax(), an_c.amax()),
                    "{method:?} dcov {fd_c} vs {an_c}"
                );
            }
        }
    }

    // The Jacobian path returns the same moments as the moments-only path.
    #[test]
    fn both_paths_agree() {
        let mut r = rng(22);
        for method in METHODS {
            let mdl = model(method, 0.01);
            let m = random_vector(&mut r, 3, 1.0);
            let s = random_spd(&mut r, 3, 0.3);
            let a = mdl.moments(&m, &s).unwrap();
            let (b, _) = mdl.moments_with_jacobians(&m, &s).unwrap();
            assert!((&a.mean - &b.mean).amax() < 1e-12);
            assert!((&a.cov - &b.cov).amax() < 1e-12);
            assert!((&a.io - &b.io).amax() < 1e-12);
        }
    }

    /// One sample of x_{t+1} given [x; u] and the GP input z: Δs from the GP
    /// posterior at z (mean + posterior std × noise), κ ~ N(0, Σ_κ),
    /// Δŝ = Mξ + κ, x_{t+1} = x + Δ.
    fn sample_next(
        mdl: &DynamicsModel,
        xu: &[f64],
        z: &[f64],
        r: &mut rand_chacha::ChaCha8Rng,
    ) -> DVector<f64> {
        let st = mdl.structure();
        let d = st.state_dim;
        let zm = DMatrix::from_row_slice(1, z.len(), z);
        let (mu, var) = mdl.gp().predict(&zm).unwrap();
        let e = st.n_modelled();
        let ds: Vec<f64> = (0..e)
            .map(|j| mu[(0, j)] + var[(0, j)].sqrt() * r.sample::<f64, _>(StandardNormal))
            .collect();
        let mut xi: Vec<f64> = xu.to_vec();
        xi.extend_from_slice(&ds);
        let mut next = DVector::from_column_slice(&xu[..d]);
        for (j, &i) in st.modelled.iter().enumerate() {
            next[i] += ds[j];
        }
        for (row, &i) in st.reconstructed.iter().enumerate() {
            let v: f64 = (0..xi.len()).map(|c| st.m[(row, c)] * xi[c]).sum();
            next[i] += v + mdl.kappa_var()[row].sqrt() * r.sample::<f64, _>(StandardNormal);
        }
        next
    }

    // Reference: 2·10⁵ Monte Carlo samples of the model's own assumption —
    // [x; u; sin θ; cos θ] drawn jointly Gaussian with the moment-matched
    // angle features (TrigFeatures::augment), z assembled from them, then
    // sample_next. Moment matching is exact for this, so every entry of the
    // mean, covariance and cov([x; u], x_{t+1}) = s C must lie within 5
    // standard errors (+1e-4) of the estimate: this checks the GP moments,
    // the chain through C_z and the reconstruction (eq. 7) together.
    #[test]
    fn moments_match_monte_carlo_of_the_gaussian_feature_model() {
        for (method, seed) in [
            (Method::Standard, 31),
            (Method::Integral, 32),
            (Method::Derivative, 33),
            (Method::Linear, 34),
        ] {
            let mdl = model(method, 0.02);
            let st = mdl.structure().clone();
            let mut r = rng(seed);
            let m = random_vector(&mut r, 3, 0.7);
            let s = random_spd(&mut r, 3, 0.2);
            let aug = mdl.trig.as_ref().unwrap().augment(&m, &s).unwrap();
            let noise = RefCell::new(rng(seed + 100));
            let f = |w: &DVector<f64>| {
                // w = [θ̇, θ, u, sin θ, cos θ]; z = [θ̇, sin θ, cos θ, u].
                let z = [w[0], w[3], w[4], w[2]];
                sample_next(&mdl, &w.as_slice()[..3], &z, &mut noise.borrow_mut())
            };
            assert_eq!(st.gp_input_dim(), 4);
            let mc = monte_carlo(&f, &aug.mean, &aug.cov, 200_000, seed);
            let an = mdl.moments(&m, &s).unwrap();
            assert_within_5_se(
                &format!("{method:?}"),
                &an.mean,
                &an.cov,
                &(&s * &an.io),
                &mc,
            );
        }
    }

    /// Analytic moments of a D-vector against a Monte Carlo estimate over
    /// w = [x; u; features]: mean (D), covariance (D × D) and cov([x; u], ·)
    /// = s C (`sc`, (D + U) × D; the first rows of cov(w, ·) = L · white_io),
    /// each entry within 5 standard errors + 1e-4.
    fn assert_within_5_se(
        what: &str,
        mean: &DVector<f64>,
        cov: &DMatrix<f64>,
        sc: &DMatrix<f64>,
        mc: &crate::core::moments::mc::McMoments,
    ) {
        let tol = |se: f64| 5.0 * se + 1e-4;
        let d = mean.len();
        for i in 0..d {
            assert!(
                (mean[i] - mc.mean[i]).abs() <= tol(mc.mean_se[i]),
                "{what} mean {i}: {} vs {}",
                mean[i],
                mc.mean[i]
            );
            for j in 0..d {
                assert!(
                    (cov[(i, j)] - mc.cov[(i, j)]).abs() <= tol(mc.cov_se[(i, j)]),
                    "{what} cov[{i},{j}]: {} vs {} (se {})",
                    cov[(i, j)],
                    mc.cov[(i, j)],
                    mc.cov_se[(i, j)]
                );
            }
        }
        let cross = &mc.chol * &mc.white_io;
        let cross_se = mc.chol.map(|v| v * v) * mc.white_io_se.map(|v| v * v);
        for a in 0..sc.nrows() {
            for i in 0..d {
                assert!(
                    (sc[(a, i)] - cross[(a, i)]).abs() <= tol(cross_se[(a, i)].sqrt()),
                    "{what} s C [{a},{i}]: {} vs {}",
                    sc[(a, i)],
                    cross[(a, i)]
                );
            }
        }
    }

    // Reference: 2·10⁵ Monte Carlo samples through the true model ([x; u]
    // Gaussian, exact sin θ and cos θ, then sample_next). PILCO's moment
    // matching treats z as Gaussian although sin θ, cos θ are not, so the
    // agreement is approximate: stated tolerance 5 standard errors plus 3 %
    // of the largest covariance entry. Observed largest covariance gaps:
    // 1.2 % (standard), 0.5 % (integral), 4.6 % (derivative, where the
    // ×2/Δt amplification inflates the sampling error alike).
    #[test]
    fn moments_match_monte_carlo_through_the_true_features() {
        for (method, seed) in [
            (Method::Standard, 41),
            (Method::Integral, 42),
            (Method::Derivative, 43),
        ] {
            let mdl = model(method, 0.02);
            let st = mdl.structure().clone();
            let mut r = rng(seed);
            let m = random_vector(&mut r, 3, 0.7);
            let s = random_spd(&mut r, 3, 0.2);
            let noise = RefCell::new(rng(seed + 100));
            let f = |xu: &DVector<f64>| {
                let z = st.gp_input(&xu.as_slice()[..2], &xu.as_slice()[2..]);
                sample_next(&mdl, xu.as_slice(), &z, &mut noise.borrow_mut())
            };
            let mc = monte_carlo(&f, &m, &s, 200_000, seed);
            let an = mdl.moments(&m, &s).unwrap();
            let slack = 0.03 * mc.cov.amax();
            assert_close_to_mc(&an, &mc, 5.0, slack);
        }
    }

    // Reference: 2·10⁵ Monte Carlo samples of Δ = x' − x under the model's
    // own assumption, as `moments_match_monte_carlo_of_the_gaussian_feature_model`
    // samples x' ([x; u; sin θ; cos θ] jointly Gaussian with the
    // moment-matched features, then sample_next): moment matching is exact
    // for it, so E[Δ], cov(Δ) and cov([x; u], Δ) = s C_Δ must lie within 5
    // standard errors (+1e-4) of the estimate. And exactly: x' = x + Δ in
    // the mean, C_Δ = C − [I; 0], against the block's own moments.
    #[test]
    fn delta_moments_match_monte_carlo_and_the_next_state() {
        for (method, seed) in [
            (Method::Standard, 51),
            (Method::Integral, 52),
            (Method::Derivative, 53),
        ] {
            let mdl = model(method, 0.02);
            let mut r = rng(seed);
            let m = random_vector(&mut r, 3, 0.7);
            let s = random_spd(&mut r, 3, 0.2);
            let input = Gaussian {
                mean: m.clone(),
                cov: s.clone(),
            };
            let p = mdl.predict_delta(&input).unwrap();
            let one = mdl.moments(&m, &s).unwrap();
            assert_eq!(p.next_state.mean, one.mean);
            assert_eq!(p.next_state.cov, one.cov);
            assert!((&p.next_state.mean - m.rows(0, 2) - &p.delta.mean).amax() < 1e-14);
            let mut c = one.io.clone();
            c[(0, 0)] -= 1.0;
            c[(1, 1)] -= 1.0;
            assert_eq!(p.input_output_cov, c);
            assert_eq!(p.input_output_cov.shape(), (3, 2));
            assert_eq!(p.delta.cov, p.delta.cov.transpose());

            let aug = mdl.trig.as_ref().unwrap().augment(&m, &s).unwrap();
            let noise = RefCell::new(rng(seed + 100));
            let f = |w: &DVector<f64>| {
                // w = [θ̇, θ, u, sin θ, cos θ]; z = [θ̇, sin θ, cos θ, u].
                let z = [w[0], w[3], w[4], w[2]];
                sample_next(&mdl, &w.as_slice()[..3], &z, &mut noise.borrow_mut()) - w.rows(0, 2)
            };
            let mc = monte_carlo(&f, &aug.mean, &aug.cov, 200_000, seed);
            assert_within_5_se(
                &format!("{method:?} Δ"),
                &p.delta.mean,
                &p.delta.cov,
                &(&s * &p.input_output_cov),
                &mc,
            );
        }
    }

    // Limit case (MATH.md §2): s → 0 gives the deterministic prediction.
    #[test]
    fn zero_input_variance_is_the_point_prediction() {
        for method in METHODS {
            let mdl = model(method, 0.01);
            let x = [0.3, -0.8];
            let u = [0.4];
            let p = mdl.predict_point(&x, &u).unwrap();
            let m = DVector::from_column_slice(&[0.3, -0.8, 0.4]);
            let mo = mdl.moments(&m, &(DMatrix::identity(3, 3) * 1e-14)).unwrap();
            assert!((&mo.mean - &p.mean).amax() < 1e-6, "{method:?}");
            assert!((&mo.cov - &p.cov).amax() < 1e-6, "{method:?}");
            // Integral: the position change is Δt θ̇ + Δt/2 Δθ̇ exactly.
            if method == Method::Integral {
                let dv = p.mean[0] - x[0];
                assert!((p.mean[1] - x[1] - (0.1 * x[0] + 0.05 * dv)).abs() < 1e-12);
                assert!((p.cov[(1, 1)] - (0.0025 * p.cov[(0, 0)] + 0.01)).abs() < 1e-12);
                assert!((p.cov[(0, 1)] - 0.05 * p.cov[(0, 0)]).abs() < 1e-12);
            }
            let obs = mdl.predict_point_observed(&x, &u).unwrap();
            let i = mdl.structure().modelled[0];
            assert!(obs.cov[(i, i)] > p.cov[(i, i)]);
        }
    }

    // Multi-step moments-only prediction: step k is the one-step moments of
    // step k − 1's Gaussian with the action known (zero variance).
    #[test]
    fn open_loop_steps_chain_one_step_moments() {
        let mdl = model(Method::Integral, 0.01);
        let x0 = Gaussian {
            mean: DVector::from_column_slice(&[0.1, 0.2]),
            cov: DMatrix::identity(2, 2) * 0.01,
        };
        let acts = vec![
            DVector::from_element(1, 0.5),
            DVector::from_element(1, -0.5),
        ];
        let path = mdl.predict_open_loop(&x0, &acts).unwrap();
        assert_eq!(path.len(), 2);
        let mut m = DVector::zeros(3);
        m.rows_mut(0, 2).copy_from(&path[0].mean);
        m[2] = -0.5;
        let mut s = DMatrix::zeros(3, 3);
        s.view_mut((0, 0), (2, 2)).copy_from(&path[0].cov);
        let one = mdl.moments(&m, &s).unwrap();
        assert!((&one.mean - &path[1].mean).amax() < 1e-14);
        assert!(mdl.predict_open_loop(&x0, &[DVector::zeros(2)]).is_err());
    }

    #[test]
    fn mismatched_parts_are_errors() {
        let mdl = model(Method::Integral, 0.01);
        let gp = mdl.gp().clone();
        // Standard needs two outputs; this GP has one.
        let r = DynamicsModel::from_parts(
            spec(Method::Standard),
            gp.clone(),
            DVector::zeros(0),
            DVector::zeros(0),
            TrainingMetrics::default(),
        );
        assert!(matches!(r, Err(CoreError::DimensionMismatch { .. })));
        let r = DynamicsModel::from_parts(
            spec(Method::Integral),
            gp,
            DVector::zeros(2),
            DVector::zeros(1),
            TrainingMetrics::default(),
        );
        assert!(r.is_err());
        assert!(
            mdl.moments(&DVector::zeros(2), &DMatrix::zeros(2, 2))
                .is_err()
        );
        let mut s = DMatrix::identity(3, 3);
        s[(0, 1)] = f64::NAN;
        assert!(mdl.moments(&DVector::zeros(3), &s).is_err());
        assert!(mdl.predict_point(&[0.0, f64::INFINITY], &[0.0]).is_err());
    }
}
