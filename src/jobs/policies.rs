//! Policies between the store and the core: the stored form of a policy
//! ([`PolicyDoc`], `policies.params`) and of a cost ([`CostDoc`]), building
//! the core's [`Controller`] (angle features → policy → sine saturation, as
//! PILCO's `propagate.m` composes them) and the `optimize_policy` job.

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use serde_json::json;
use uuid::Uuid;

use super::env::WorkerEnv;
use super::models::ModelCache;
use super::{JobContext, JobError, run_cpu};
use crate::core::CoreError;
use crate::core::augmented::{Source, selection_moments, trig_inputs};
use crate::core::cost::{CostSpec, UnicycleLoss};
use crate::core::dynamics::DynamicsModel;
use crate::core::moments::saturate::SineSaturation;
use crate::core::moments::{Gaussian, ParametricBlock};
use crate::core::optimize::{BudgetLimits, OptimReport};
use crate::core::pilco::optimize_policy;
use crate::core::policy::PolicyKind;
use crate::core::policy::linear::LinearPolicy;
use crate::core::policy::rbf::RbfPolicy;
use crate::core::propagate::{BoxedBlock, BoxedPolicy, Controller, Propagator};
use crate::sim::PolicyClass;
use crate::store::datasets::ActionBound;
use crate::store::jobs::{ClaimedJob, complete_tx};
use crate::store::{Store, StoreError};

/// A policy's structure and parameters, as stored: its kind and sizes
/// (state, action and, for an RBF network, centre counts) are recorded, never
/// inferred from a system or a parameter count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyDoc {
    /// `rbf` or `linear` (the strings rows have always held).
    pub kind: PolicyKind,
    /// D, the state's dimension.
    pub state_dim: usize,
    /// U, the action's dimension.
    pub action_dim: usize,
    /// Angle states: the policy sees (sin θ, cos θ) of them.
    pub angles: Vec<usize>,
    /// Each action's bounds (sine saturation to them), if bounded: u_max
    /// or [lo, hi].
    pub action_bounds: Option<Vec<ActionBound>>,
    /// N (rbf only; 0 for linear).
    pub n_centres: usize,
    /// ψ in the policy's documented order (rbf: centres, pseudo-targets,
    /// log length-scales, each column-major; linear: as `LinearPolicy`).
    pub params: Vec<f64>,
}

/// The policy input's dimension: non-angle states plus sin, cos per angle.
pub fn policy_input_dim(state_dim: usize, angles: &[usize]) -> usize {
    state_dim + angles.len()
}

/// The policy input: the non-angle states and sin/cos of each angle
/// (increasing index).
fn inputs(state_dim: usize, angles: &[usize]) -> Vec<Source> {
    let mut sorted = angles.to_vec();
    sorted.sort_unstable();
    trig_inputs(state_dim, &sorted)
}

fn squash(bounds: &Option<Vec<ActionBound>>) -> Result<Option<BoxedBlock>, CoreError> {
    match bounds {
        Some(b) => {
            let ranges: Vec<(f64, f64)> = b.iter().map(|b| b.range()).collect();
            Ok(Some(Box::new(SineSaturation::with_ranges(&ranges)?)))
        }
        None => Ok(None),
    }
}

impl PolicyDoc {
    /// A policy of `class` over `state_dim` states (the policy sees sin and
    /// cos of the `angles`) and `action_dim` actions, sine-saturated to
    /// `action_bounds` if any, with parameters ψ = `params`. The one way the
    /// API's new policies and an experiment's stored ones are made.
    pub fn new(
        class: PolicyClass,
        state_dim: usize,
        action_dim: usize,
        angles: &[usize],
        action_bounds: Option<Vec<ActionBound>>,
        params: Vec<f64>,
    ) -> Self {
        Self {
            kind: class.kind(),
            state_dim,
            action_dim,
            angles: angles.to_vec(),
            action_bounds,
            n_centres: match class {
                PolicyClass::Rbf { centres } => centres,
                PolicyClass::Linear => 0,
            },
            params,
        }
    }

    /// The raw policy block (over the policy input).
    fn policy_block(&self) -> Result<BoxedPolicy, CoreError> {
        let a = policy_input_dim(self.state_dim, &self.angles);
        let u = self.action_dim;
        match self.kind {
            PolicyKind::Rbf => {
                let n = self.n_centres;
                let want = n * a + n * u + a * u;
                if self.params.len() != want {
                    return Err(CoreError::DimensionMismatch {
                        what: "rbf policy parameters",
                        expected: want,
                        got: self.params.len(),
                    });
                }
                let c = DMatrix::from_column_slice(n, a, &self.params[..n * a]);
                let t = DMatrix::from_column_slice(n, u, &self.params[n * a..n * a + n * u]);
                let l = DMatrix::from_column_slice(a, u, &self.params[n * a + n * u..]);
                Ok(Box::new(RbfPolicy::new(c, t, l)?))
            }
            PolicyKind::Linear => {
                let mut p = LinearPolicy::new(DMatrix::zeros(u, a), DVector::zeros(u))?;
                p.set_params(&DVector::from_column_slice(&self.params))?;
                Ok(Box::new(p))
            }
        }
    }

    /// The controller x → u (features, policy, saturation).
    pub fn controller(&self) -> Result<Controller, CoreError> {
        Controller::new(
            self.state_dim,
            inputs(self.state_dim, &self.angles),
            self.policy_block()?,
            squash(&self.action_bounds)?,
        )
    }

    /// The policy's class: its kind with its centre count.
    pub fn class(&self) -> PolicyClass {
        match self.kind {
            PolicyKind::Rbf => PolicyClass::Rbf {
                centres: self.n_centres,
            },
            PolicyKind::Linear => PolicyClass::Linear,
        }
    }

    /// The same structure with new parameters.
    pub fn with_params(&self, p: &DVector<f64>) -> Self {
        Self {
            params: p.iter().copied().collect(),
            ..self.clone()
        }
    }
}

/// How a new policy starts (PILCO practice: RBF centres drawn from the
/// initial state distribution in policy-input space, pseudo-targets
/// N(0, 0.1²), unit length-scales; linear weights N(0, 0.1²)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyInit {
    /// The policy's kind and size.
    pub class: PolicyClass,
    /// Seeds the random initial parameters.
    pub seed: u64,
}

/// A fresh policy of `init`'s structure for a system with these dimensions.
pub fn initial_policy(
    init: &PolicyInit,
    state_dim: usize,
    action_dim: usize,
    angles: &[usize],
    action_bounds: &Option<Vec<ActionBound>>,
    x0: &Gaussian,
) -> Result<PolicyDoc, CoreError> {
    let a = policy_input_dim(state_dim, angles);
    let block: BoxedPolicy = match init.class {
        PolicyClass::Rbf { centres } => {
            let Gaussian { mean, cov } =
                selection_moments(&inputs(state_dim, angles), &x0.mean, &x0.cov)?;
            // Centres need a covariance with a Cholesky factor.
            let cov = &cov + DMatrix::identity(a, a) * 1e-8;
            Box::new(RbfPolicy::random(
                centres,
                action_dim,
                &mean,
                &cov,
                &DVector::zeros(a),
                0.1,
                init.seed,
            )?)
        }
        PolicyClass::Linear => Box::new(LinearPolicy::random(a, action_dim, 0.1, init.seed)?),
    };
    Ok(PolicyDoc::new(
        init.class,
        state_dim,
        action_dim,
        angles,
        action_bounds.clone(),
        block.params().iter().copied().collect(),
    ))
}

/// A cost over the state, as stored (mirrors [`CostSpec`]). A type of its
/// own on purpose: [`CostSpec`] holds nalgebra vectors and matrices, whose
/// serde form (column-major data with dimensions) is not the rows that
/// `policies.summary.cost` and jobs' payloads have always held, and the
/// unicycle's loss is [`UnicycleLoss`] there; [`CostDoc::from_spec`] and
/// [`build_cost`] are the two conversions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum CostDoc {
    /// 1 − exp(−½ |g(x) − g(x*)|² / width²), angles through (sin, cos).
    Saturating {
        target: Vec<f64>,
        width: f64,
        angles: Vec<usize>,
        /// L over g(x) (rows), if not the default.
        #[serde(default)]
        map: Option<Vec<Vec<f64>>>,
        /// Q (rows), if not the identity.
        #[serde(default)]
        weights: Option<Vec<Vec<f64>>>,
    },
    /// Saturating on the tip of a pole (PILCO `loss_cp.m`).
    PoleTip {
        target: Vec<f64>,
        width: f64,
        angle: usize,
        base: Option<usize>,
        length: f64,
    },
    /// (x − x*)ᵀ W (x − x*), W (D × D) rows.
    Quadratic {
        target: Vec<f64>,
        weights: Vec<Vec<f64>>,
    },
    /// (1 − cos(θ − upright))/2 of the angle state `angle`; upright π
    /// (rows stored before it existed) is the paper's (1 + cos θ)/2.
    Pendulum {
        angle: usize,
        #[serde(default = "upright_default")]
        upright: f64,
    },
    /// PILCO's unicycle loss (`core::cost::UnicycleLoss`).
    Unicycle {
        x_c: usize,
        y_c: usize,
        roll: usize,
        yaw: usize,
        pitch: usize,
        wheel_radius: f64,
        rod_length: f64,
        width: f64,
    },
}

fn upright_default() -> f64 {
    std::f64::consts::PI
}

impl CostDoc {
    pub fn to_spec(&self) -> Result<CostSpec, CoreError> {
        Ok(match self {
            CostDoc::Saturating {
                target,
                width,
                angles,
                map,
                weights,
            } => CostSpec::Saturating {
                target: DVector::from_column_slice(target),
                width: *width,
                angles: angles.clone(),
                map: map.as_deref().map(matrix_of_rows).transpose()?,
                weights: weights.as_deref().map(matrix_of_rows).transpose()?,
            },
            CostDoc::PoleTip {
                target,
                width,
                angle,
                base,
                length,
            } => CostSpec::pole_tip(
                DVector::from_column_slice(target),
                *width,
                *angle,
                *base,
                *length,
            )?,
            CostDoc::Quadratic { target, weights } => CostSpec::Quadratic {
                target: DVector::from_column_slice(target),
                weights: matrix_of_rows(weights)?,
            },
            CostDoc::Pendulum { angle, upright } => CostSpec::Pendulum {
                angle: *angle,
                upright: *upright,
            },
            CostDoc::Unicycle {
                x_c,
                y_c,
                roll,
                yaw,
                pitch,
                wheel_radius,
                rod_length,
                width,
            } => CostSpec::Unicycle(UnicycleLoss {
                x_c: *x_c,
                y_c: *y_c,
                roll: *roll,
                yaw: *yaw,
                pitch: *pitch,
                wheel_radius: *wheel_radius,
                rod_length: *rod_length,
                width: *width,
            }),
        })
    }

    /// The stored form of a core cost specification.
    pub fn from_spec(spec: &CostSpec) -> Self {
        let rows = |m: &DMatrix<f64>| -> Vec<Vec<f64>> {
            (0..m.nrows())
                .map(|i| m.row(i).iter().copied().collect())
                .collect()
        };
        match spec {
            CostSpec::Saturating {
                target,
                width,
                angles,
                map,
                weights,
            } => CostDoc::Saturating {
                target: target.iter().copied().collect(),
                width: *width,
                angles: angles.clone(),
                map: map.as_ref().map(rows),
                weights: weights.as_ref().map(rows),
            },
            CostSpec::Quadratic { target, weights } => CostDoc::Quadratic {
                target: target.iter().copied().collect(),
                weights: rows(weights),
            },
            CostSpec::Pendulum { angle, upright } => CostDoc::Pendulum {
                angle: *angle,
                upright: *upright,
            },
            CostSpec::Unicycle(l) => CostDoc::Unicycle {
                x_c: l.x_c,
                y_c: l.y_c,
                roll: l.roll,
                yaw: l.yaw,
                pitch: l.pitch,
                wheel_radius: l.wheel_radius,
                rod_length: l.rod_length,
                width: l.width,
            },
        }
    }
}

/// A matrix from equally long rows.
fn matrix_of_rows(rows: &[Vec<f64>]) -> Result<DMatrix<f64>, CoreError> {
    let c = rows.first().map_or(0, Vec::len);
    if rows.iter().any(|r| r.len() != c) {
        return Err(CoreError::InvalidSpec(
            "matrix rows differ in length".into(),
        ));
    }
    Ok(DMatrix::from_fn(rows.len(), c, |i, j| rows[i][j]))
}

/// The core's cost block for `doc` over D states.
pub fn build_cost(doc: &CostDoc, state_dim: usize) -> Result<BoxedBlock, CoreError> {
    Ok(Box::new(doc.to_spec()?.build(state_dim)?))
}

/// The `optimize_policy` job's payload (validated at the edge).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimizePayload {
    pub model_id: Uuid,
    /// The starting policy: a warm start's document or a fresh one.
    pub start: PolicyDoc,
    pub warm_start_policy_id: Option<Uuid>,
    pub cost: CostDoc,
    pub initial_mean: Vec<f64>,
    pub initial_cov: Vec<Vec<f64>>,
    pub horizon: usize,
    pub budget: BudgetLimits,
}

impl OptimizePayload {
    pub fn x0(&self) -> Gaussian {
        let d = self.initial_mean.len();
        let mut cov = DMatrix::zeros(d, d);
        for (i, row) in self.initial_cov.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                cov[(i, j)] = *v;
            }
        }
        Gaussian {
            mean: DVector::from_column_slice(&self.initial_mean),
            cov,
        }
    }
}

/// What a policy row's `summary` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySummary {
    pub cost: CostDoc,
    pub horizon: usize,
    pub initial_mean: Vec<f64>,
    pub initial_cov: Vec<Vec<f64>>,
    /// E[c(x_t)], t = 0 … H, under the model.
    pub predicted_cost: Vec<f64>,
    /// J = Σ_{t=1..H} E[c(x_t)].
    pub value: f64,
    pub initial_value: f64,
    pub evaluations: u64,
    pub line_searches: u64,
    pub restarts: usize,
    pub stop: String,
    /// Wall-clock seconds of the optimisation (rows from before: absent).
    #[serde(default)]
    pub seconds: Option<f64>,
    /// Set when the start distribution is itself the optimum
    /// ([`start_note`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl PolicySummary {
    /// The summary of an optimisation (`report`, taking `seconds` if timed)
    /// of `cost` over `horizon` steps from x_0 ~ N(`initial_mean`,
    /// `initial_cov`), whose optimised policy predicts E[c(x_t)] =
    /// `predicted_cost`, t = 0 … H; with [`start_note`]'s note. The one way
    /// the optimisation job and an experiment's stored policies make one.
    pub fn new(
        cost: CostDoc,
        horizon: usize,
        initial_mean: Vec<f64>,
        initial_cov: Vec<Vec<f64>>,
        predicted_cost: Vec<f64>,
        report: &OptimReport,
        seconds: Option<f64>,
    ) -> Self {
        Self {
            note: start_note(&predicted_cost, report.value, horizon),
            cost,
            horizon,
            initial_mean,
            initial_cov,
            predicted_cost,
            value: report.value,
            initial_value: report.initial_value,
            evaluations: report.evaluations,
            line_searches: report.line_searches,
            restarts: report.restarts,
            stop: report.stop.as_str().to_string(),
            seconds,
        }
    }
}

/// Largest mean predicted cost per step, and cost at x_0, below which an
/// optimisation's start distribution counts as its optimum (every cost but
/// the quadratic lies in [0, 1]).
pub const START_IS_OPTIMUM: f64 = 0.01;

/// A note when the optimum is the start distribution itself: it costs ≈ 0
/// without moving (E[c(x_0)] ≤ [`START_IS_OPTIMUM`]) and so does the
/// optimised trajectory (J ≤ [`START_IS_OPTIMUM`] · H). `predicted_cost`:
/// E[c(x_t)], t = 0 … H; `value`: J = Σ_{t=1..H} E[c(x_t)].
pub fn start_note(predicted_cost: &[f64], value: f64, horizon: usize) -> Option<String> {
    let c0 = *predicted_cost.first()?;
    (c0 <= START_IS_OPTIMUM && value <= START_IS_OPTIMUM * horizon as f64).then(|| {
        format!(
            "the start distribution is already the optimum: it costs E[c(x_0)] = {c0:.2e} and J = {value:.2e} over {horizon} steps, so the policy had nothing to achieve; check that the cost's target (e.g. the pendulum cost's `upright`, default π) is where the system should go, not where it starts"
        )
    })
}

/// Loads the ready model `id` (cached, or rebuilt from the store).
pub async fn load_model(
    store: &Store,
    cache: &ModelCache,
    id: Uuid,
) -> Result<Arc<DynamicsModel>, JobError> {
    if let Some(m) = cache.get(id) {
        return Ok(m);
    }
    let m = store.get_model(id).await?;
    let (Some(p), Some(me)) = (m.params.clone(), m.metrics.clone()) else {
        return Err(JobError::Failed(format!("model {id} is not ready")));
    };
    let req: super::models::ModelRequest =
        serde_json::from_value(m.spec.clone()).map_err(|e| JobError::Internal(e.into()))?;
    let params = serde_json::from_value(p).map_err(|e| JobError::Internal(e.into()))?;
    let metrics = serde_json::from_value(me).map_err(|e| JobError::Internal(e.into()))?;
    let data = store
        .load_transitions(m.dataset_id, Some(&req.rollout_ids))
        .await?;
    let built = run_cpu("rebuild", move || {
        Ok(super::models::rebuild(&req, &params, &metrics, &data)?)
    })
    .await?;
    let built = Arc::new(built);
    cache.put(id, built.clone());
    Ok(built)
}

pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &ClaimedJob,
    ctx: &JobContext,
) -> Result<(), JobError> {
    let p: OptimizePayload = super::decode("optimize_policy payload", &job.payload)?;
    let model = load_model(&env.store, &env.models, p.model_id).await?;
    let budget = p.budget.budget();
    ctx.report("optimising", 0, Some(budget.max_line_searches), None);
    let cpu_ctx = ctx.clone();
    let payload = p.clone();
    let (doc, summary) = run_cpu("optimize", move || {
        let p = payload;
        let mut controller = p.start.controller()?;
        let cost = build_cost(&p.cost, p.start.state_dim)?;
        let x0 = p.x0();
        let max = budget.max_line_searches;
        let progress_ctx = cpu_ctx.clone();
        let mut progress =
            move |k: u64, v: f64| progress_ctx.report("optimising", k, Some(max), Some(v));
        let stop_ctx = cpu_ctx.clone();
        let cancel = move || stop_ctx.should_stop();
        let started = std::time::Instant::now();
        let report = optimize_policy(
            model.as_ref(),
            &mut controller,
            cost.as_ref(),
            &x0,
            p.horizon,
            &budget,
            &mut progress,
            &cancel,
        )?;
        let traj = Propagator::new(model.as_ref(), &controller, Some(cost.as_ref()))?
            .trajectory(&x0, p.horizon)?;
        let doc = p.start.with_params(&report.params);
        let summary = PolicySummary::new(
            p.cost.clone(),
            p.horizon,
            p.initial_mean.clone(),
            p.initial_cov.clone(),
            traj.cost_mean.clone(),
            &report,
            Some(started.elapsed().as_secs_f64()),
        );
        Ok((doc, summary))
    })
    .await?;
    if ctx.should_stop() {
        return Err(JobError::Stopped);
    }
    let doc_json = serde_json::to_value(&doc).map_err(|e| JobError::Internal(e.into()))?;
    let summary_json = serde_json::to_value(&summary).map_err(|e| JobError::Internal(e.into()))?;
    let mut tx = env.store.begin_write().await?;
    let policy_id = crate::store::policies::insert_tx(
        &mut tx,
        Some(p.model_id),
        doc.kind.as_str(),
        &doc_json,
        Some(&summary_json),
        Some(job.id),
    )
    .await?;
    complete_tx(
        &mut tx,
        job.id,
        worker,
        &json!({
            "policy_id": policy_id,
            "value": summary.value,
            "initial_value": summary.initial_value,
            "predicted_cost": summary.predicted_cost,
            "stop": summary.stop,
            "seconds": summary.seconds,
            "note": summary.note,
        }),
        ctx.latest().1.as_ref(),
    )
    .await?;
    tx.commit().await.map_err(StoreError::from)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pendulum policy row as the code before the typed kind wrote it
    /// (`policies.params` of an `optimize_policy` job: 2 centres over
    /// (θ̇, sin θ, cos θ), one action bounded by 3, ψ of N·A + N·U + A·U = 11).
    const OLD_RBF_ROW: &str = r#"{"kind":"rbf","state_dim":2,"action_dim":1,"angles":[1],"action_bounds":[3.0],"n_centres":2,"params":[0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.0,0.0,0.0]}"#;
    /// A linear policy row as the old code wrote it (u = W z + b over
    /// (x, sin θ, cos θ), asymmetric bounds, ψ of U·A + U = 4).
    const OLD_LINEAR_ROW: &str = r#"{"kind":"linear","state_dim":2,"action_dim":1,"angles":[1],"action_bounds":[[-1.0,2.0]],"n_centres":0,"params":[0.1,-0.2,0.3,0.05]}"#;

    // Reference: rows written by the code before `PolicyDoc.kind` was typed
    // (a String holding `rbf` or `linear`) decode to the same kind and sizes,
    // build their controllers, and encode back to the very same JSON.
    #[test]
    fn rows_of_the_string_kind_decode_and_encode_unchanged() {
        for (row, kind, class) in [
            (
                OLD_RBF_ROW,
                PolicyKind::Rbf,
                PolicyClass::Rbf { centres: 2 },
            ),
            (OLD_LINEAR_ROW, PolicyKind::Linear, PolicyClass::Linear),
        ] {
            let json: serde_json::Value = serde_json::from_str(row).unwrap();
            let doc: PolicyDoc = serde_json::from_value(json.clone()).unwrap();
            assert_eq!(doc.kind, kind);
            assert_eq!(doc.class(), class);
            assert_eq!((doc.state_dim, doc.action_dim), (2, 1));
            doc.controller().unwrap();
            assert_eq!(serde_json::to_value(&doc).unwrap(), json);
            assert_eq!(json["kind"], kind.as_str());
        }
    }

    // Reference: the stored kinds are exactly `rbf` and `linear`; any other
    // string is refused when the row is read, not guessed.
    #[test]
    fn an_unknown_kind_is_refused() {
        let row = OLD_RBF_ROW.replace(r#""kind":"rbf""#, r#""kind":"mlp""#);
        assert!(serde_json::from_str::<PolicyDoc>(&row).is_err());
    }

    // Reference: a new policy records the class it was made of (kind and
    // centre count), which `class` gives back.
    #[test]
    fn a_new_policy_records_its_class() {
        let x0 = Gaussian {
            mean: DVector::zeros(2),
            cov: DMatrix::identity(2, 2) * 0.01,
        };
        for class in [PolicyClass::Rbf { centres: 3 }, PolicyClass::Linear] {
            let doc = initial_policy(
                &PolicyInit { class, seed: 1 },
                2,
                1,
                &[1],
                &Some(vec![ActionBound::Symmetric(3.0)]),
                &x0,
            )
            .unwrap();
            assert_eq!(doc.class(), class);
            assert_eq!(doc.kind, class.kind());
        }
    }
}
