//! Experiments: a learning loop on a built-in simulator, run as a job; its
//! per-iteration report and plot.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::Response;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use super::AppState;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, parse_id};
use super::jobs::{JobDto, JobStatusDto, job_product, job_svg};
use super::models::MethodDto;
use super::options::{
    MAX_FRESH_STARTS, SigmaKappaDto, SparseOptionDto, SparseShownDto, loop_sparse, present,
};
use super::relations::RelationDto;
use super::{bounds, validate};
use crate::config::Config;
use crate::core::optimize::Budget;
use crate::core::particles::PolicyEvaluation;
use crate::core::relations::Kappa;
use crate::core::relations::{Method, ModelSpec, PositionVelocityPair, Relation};
use crate::experiment::ExperimentSpec;
use crate::jobs::JobKind;
use crate::sim::{self, Variant};
use crate::store::WriteTx;
use crate::store::experiments::Experiment;
use crate::store::jobs::JobStatus;

/// Policy-search budget per iteration.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct LoopBudgetDto {
    /// L-BFGS iterations (line searches) per optimisation.
    pub line_searches: Option<u64>,
    /// Objective evaluations per optimisation.
    pub evaluations: Option<u64>,
}

/// How the learning loop scores a policy while it optimises it
/// (`pilcod experiment --evaluation`).
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(
    remote = "Self",
    tag = "kind",
    rename_all = "snake_case",
    deny_unknown_fields
)]
pub enum EvaluationDto {
    /// PILCO's: J by moment matching, with its adjoint gradient (the
    /// default).
    // A struct variant: serde lets a unit variant of a tagged enum take
    // unknown fields.
    MomentMatching {
        /// Whether the predicted policy sees the state through half the
        /// model's learned measurement-noise variance, as the plant's
        /// policy sees its sensor (the older PILCO `propagate.m`;
        /// `--policy-input-noise`). Default `false` (PILCO's current code:
        /// the predicted policy sees the state itself).
        #[serde(default)]
        policy_input_noise: bool,
    },
    /// J averaged over `particles` trajectories sampled through the model
    /// with fixed random numbers (seeded by the experiment's `seed`, new
    /// ones each iteration), the policy seeing each state through the
    /// learned measurement noise; its gradient exact for that average.
    Particles {
        /// Trajectories averaged (`--particles`; default 50).
        #[schema(example = 50)]
        particles: Option<usize>,
    },
}

/// A learning loop's `evaluation` (experiments and studies): absent, the
/// `default`; particles checked (1 to [`bounds::MAX_PARTICLES`]) and seeded
/// by `seed` ([`ExperimentSpec::particle_evaluation`]).
pub fn loop_evaluation(
    dto: &Option<EvaluationDto>,
    default: PolicyEvaluation,
    seed: u64,
) -> ApiResult<PolicyEvaluation> {
    Ok(match dto {
        None => default,
        Some(EvaluationDto::MomentMatching { policy_input_noise }) => {
            PolicyEvaluation::MomentMatching {
                policy_input_noise: *policy_input_noise,
            }
        }
        Some(EvaluationDto::Particles { particles }) => {
            if let Some(p) = *particles {
                validate::at_least_one("evaluation.particles", p)?;
                validate::limit("evaluation.particles", p, bounds::MAX_PARTICLES)?;
            }
            ExperimentSpec::particle_evaluation(*particles, seed)
        }
    })
}

/// How a loop scores its policies, as run.
#[derive(Debug, Serialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EvaluationShownDto {
    MomentMatching {
        /// Whether the predicted policy sees the learned measurement noise.
        policy_input_noise: bool,
    },
    Particles {
        particles: usize,
        /// An experiment's: the first iteration's random numbers' seed
        /// (each iteration derives its own from it). Absent for a study,
        /// whose runs each seed theirs from the run's seed.
        #[serde(skip_serializing_if = "Option::is_none")]
        #[schema(nullable = false)]
        seed: Option<u64>,
    },
}

impl EvaluationShownDto {
    /// A loop's evaluation as shown: an experiment's with its particles'
    /// seed (`with_seed`), a study's without (each run seeds its own from
    /// the run's seed).
    pub fn new(e: PolicyEvaluation, with_seed: bool) -> Self {
        match e {
            PolicyEvaluation::MomentMatching { policy_input_noise } => {
                Self::MomentMatching { policy_input_noise }
            }
            PolicyEvaluation::Particles(o) => Self::Particles {
                particles: o.particles,
                seed: with_seed.then_some(o.seed),
            },
        }
    }
}

/// The schema of a `system` field: the names of [`sim::SYSTEM_NAMES`], the
/// one list [`sim::by_name`] knows.
pub fn system_schema() -> utoipa::openapi::schema::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::String)
        .enum_values(Some(sim::SYSTEM_NAMES.iter().copied()))
        .description(Some(
            "A built-in system: `pendulum` (the paper's), `pendulum-pilco` (the PILCO \
             package's numbers), `pendulum-euler` (semi-implicit Euler, θ = 0 upright), \
             `cartpole`, `unicycle` (PILCO's own scenario) or `unicycle-offset` (pilcod's \
             earlier set-up)",
        ))
        .examples(["pendulum"])
        .build()
}

/// A learning loop on a built-in system. Every option left out takes what
/// `pilcod experiment SYSTEM` takes (`ExperimentSpec::defaults`): the
/// system's reference scenario where it sets one (`cartpole`, `unicycle`:
/// PILCO's settings, listed in `pilcod experiment --help` and the README's
/// "The experiment command"), else the generic defaults named per field,
/// so the same request and the same command line run the same experiment.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct CreateExperiment {
    /// A built-in system (`sim::SYSTEM_NAMES`): `pendulum`, `pendulum-pilco`,
    /// `pendulum-euler` (semi-implicit Euler, θ = 0 upright), `cartpole`,
    /// `unicycle` (PILCO's own scenario) or `unicycle-offset` (pilcod's
    /// earlier set-up).
    #[schema(schema_with = super::experiments::system_schema)]
    pub system: String,
    pub method: MethodDto,
    /// Learning iterations after the random rollouts (default: the system's
    /// scenario, e.g. 15 for `cartpole`, 40 for `unicycle`; else 10).
    #[schema(example = 3)]
    pub iterations: Option<usize>,
    /// Seeds the simulator noise, the random rollouts and the initial policy (default 1).
    #[serde(default, deserialize_with = "crate::http::wire::seed")]
    pub seed: Option<u64>,
    /// Prediction and rollout horizon in steps (default: the system's).
    pub horizon: Option<usize>,
    /// Random rollouts before the first iteration (default: the system's
    /// scenario, e.g. 10 for `unicycle`; else 1).
    pub initial_rollouts: Option<usize>,
    /// RBF centres (default 20 for the pendulum, 10 for the cart-pole).
    pub centres: Option<usize>,
    /// Policy optimisation budget per iteration (default: the system's
    /// scenario, e.g. 150 line searches and 150 evaluations for `unicycle`;
    /// else 150 line searches, 400 evaluations).
    pub policy_budget: Option<LoopBudgetDto>,
    /// Budget of each GP training (default: the system's scenario, e.g. 300
    /// line searches and 300 evaluations for `cartpole`; else 150 line
    /// searches, 300 evaluations).
    pub train_budget: Option<LoopBudgetDto>,
    /// Σ_κ of the reconstructed states (`pilcod experiment --sigma-kappa`):
    /// `"learned"` (default), `{"variance": 1e-8}` (a fixed σ_κ², the
    /// paper's unicycle) or `{"factor": 100}` (learned, inflated), one for
    /// every reconstructed state (a list, `{"variance": [v]}`, holds one
    /// value); the deprecated shapes as for models. Only for `integral` and
    /// `derivative`.
    pub sigma_kappa: Option<SigmaKappaDto>,
    /// When the loop's models go sparse (FITC): absent or `true`: the CLI's
    /// defaults (the system's scenario, e.g. above 300 transitions with 300
    /// inducing inputs for `cartpole` and `unicycle`; else above 400
    /// transitions, 250 inducing inputs, hyperparameters from 400
    /// transitions; each capped by the server's `max_training_points`);
    /// `false` or `null`: full GPs throughout (`--no-sparse`); an object:
    /// those settings, the missing ones as when absent.
    #[serde(default, deserialize_with = "present")]
    #[schema(value_type = Option<SparseOptionDto>)]
    pub sparse: Option<Option<SparseOptionDto>>,
    /// Policy optimisations per iteration from fresh random policies besides
    /// the warm start, the lowest predicted cost kept (`--fresh-starts`;
    /// default: the CLI's, the system's scenario (0, PILCO's warm start
    /// only, for `unicycle`; 3 for `cartpole`), else 1; at most 10).
    pub fresh_starts: Option<usize>,
    /// The relation of every position–velocity pair (`--relation`; default
    /// `"trapezoid"`, eq. 8): any shape `POST /v1/models` takes in
    /// `relations`, e.g. `"semi_implicit_euler"` or `"learned"`. Only for
    /// `integral` and `derivative`.
    pub relation: Option<RelationDto>,
    /// How J is evaluated while the policy is optimised (`--evaluation`):
    /// `{"kind": "moment_matching"}` (PILCO, the default; with
    /// `"policy_input_noise": true` the predicted policy sees the learned
    /// measurement noise, `--policy-input-noise`) or
    /// `{"kind": "particles", "particles": 50}`. The report's predicted
    /// cost-to-go stays moment matching's.
    #[schema(example = json!({"kind": "particles", "particles": 50}))]
    pub evaluation: Option<EvaluationDto>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ExperimentDto {
    pub id: Uuid,
    /// The job's status.
    pub status: JobStatusDto,
    pub job_id: Option<Uuid>,
    pub error: Option<String>,
    pub system: String,
    pub method: String,
    pub iterations: usize,
    pub seed: u64,
    /// The horizon asked for (`null`: the system's).
    pub horizon: Option<usize>,
    /// The Σ_κ option in the CLI's form (`learned`, `1e-8` for a variance,
    /// `x100` for a factor), a valid (deprecated) `sigma_kappa` again.
    #[schema(example = "learned")]
    pub sigma_kappa: String,
    /// The sparse settings; `null`: full GPs throughout.
    pub sparse: Option<SparseShownDto>,
    pub fresh_starts: usize,
    /// The pairs' relation (unused by `standard`).
    pub relation: RelationDto,
    /// How J was evaluated while the policies were optimised.
    pub evaluation: EvaluationShownDto,
    /// The relation warnings of the last iteration's model (empty when its
    /// relation fits the plant, or before the experiment succeeded); each
    /// iteration of `report` carries its own.
    pub warnings: Vec<String>,
    /// Where the experiment's rollouts, models and policies are stored.
    pub dataset_id: Option<Uuid>,
    /// Per iteration: actual and predicted cost-to-go, the model's
    /// hyperparameters and Σ_κ, the policy, the rollout, timings; and the ids
    /// of the stored rollout, model and policy (`stored`). Present once the
    /// experiment succeeded.
    #[schema(value_type = Option<Object>)]
    pub report: Option<serde_json::Value>,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ExperimentAccepted {
    pub experiment: ExperimentDto,
    pub job: JobDto,
}

fn experiment_dto(e: Experiment) -> ApiResult<ExperimentDto> {
    let spec: ExperimentSpec = serde_json::from_value(e.spec.clone())
        .map_err(|err| ApiError::internal(anyhow::anyhow!("experiment {} spec: {err}", e.id)))?;
    Ok(ExperimentDto {
        id: e.id,
        status: e.job.status.unwrap_or(JobStatus::Queued).into(),
        job_id: e.job.id,
        error: e.job.error.clone(),
        system: spec.system,
        method: spec.method.name().to_string(),
        iterations: spec.iterations,
        seed: spec.seed,
        horizon: spec.horizon,
        sigma_kappa: spec.sigma_kappa.to_string(),
        sparse: spec.sparse.map(SparseShownDto::from),
        fresh_starts: spec.fresh_starts,
        relation: RelationDto::from_core(&spec.relation),
        evaluation: EvaluationShownDto::new(spec.evaluation, true),
        warnings: last_warnings(e.report.as_ref()),
        dataset_id: e.dataset_id,
        report: e.report,
        created_at: e.created_at,
        updated_at: e.updated_at,
    })
}

/// The `warnings` of a report's last iteration.
fn last_warnings(report: Option<&serde_json::Value>) -> Vec<String> {
    report
        .and_then(|r| r.get("iterations"))
        .and_then(|its| its.as_array())
        .and_then(|its| its.last())
        .and_then(|it| it.get("warnings"))
        .and_then(|w| serde_json::from_value(w.clone()).ok())
        .unwrap_or_default()
}

/// Checks a learning loop's relation against the system's pairs (absent:
/// eq. 8's trapezoid); `field` names it in messages.
pub(crate) fn loop_relation(
    field: &str,
    dto: Option<&RelationDto>,
    method: MethodDto,
    system: &dyn crate::sim::System,
) -> ApiResult<Relation> {
    let Some(dto) = dto else {
        return Ok(Relation::Trapezoid);
    };
    if method == MethodDto::Standard {
        return Err(ApiError::invalid(
            "invalid_spec",
            format!("{field}: the standard method reconstructs nothing; omit {field}"),
        ));
    }
    let relation = dto.validate(field, system.state_dim(), system.action_dim())?;
    let pairs = system
        .position_velocity_pairs()
        .into_iter()
        .map(|(position, velocity)| PositionVelocityPair { position, velocity })
        .collect();
    let mut spec = ModelSpec::with_pairs(
        method.core(),
        system.state_dim(),
        system.action_dim(),
        system.dt(),
        system.angle_states(),
        pairs,
    );
    spec.relations = vec![relation.clone()];
    spec.validate()
        .map_err(|e| super::error::core_invalid(field, e))?;
    Ok(relation)
}

pub(crate) fn budget(
    field: &str,
    b: &Option<LoopBudgetDto>,
    line_searches: u64,
    evaluations: u64,
) -> ApiResult<(u64, u64)> {
    let ls = b
        .as_ref()
        .and_then(|b| b.line_searches)
        .unwrap_or(line_searches);
    // An absent evaluation limit is at least the line searches asked for.
    let ev = b
        .as_ref()
        .and_then(|b| b.evaluations)
        .unwrap_or(evaluations.max(ls));
    validate::limit(
        &format!("{field}.line_searches"),
        ls as usize,
        bounds::MAX_POLICY_LINE_SEARCHES as usize,
    )?;
    validate::limit(
        &format!("{field}.evaluations"),
        ev as usize,
        bounds::MAX_POLICY_EVALUATIONS as usize,
    )?;
    if ls == 0 || ev == 0 {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("{field}: line_searches and evaluations must be at least 1"),
        ));
    }
    Ok((ls, ev))
}

/// Checks what every learning loop (an experiment, a study's runs) sizes
/// alike: its horizon (absent: the system's) and its random rollouts.
pub(crate) fn loop_sizes(
    horizon: Option<usize>,
    initial_rollouts: usize,
    system: &dyn sim::System,
    config: &Config,
) -> ApiResult<()> {
    if let Some(h) = horizon {
        validate::at_least_one("horizon", h)?;
        validate::limit("horizon", h, config.max_horizon)?;
    } else {
        validate::limit(
            "horizon (the system's default)",
            system.default_horizon(),
            config.max_horizon,
        )?;
    }
    validate::at_least_one("initial_rollouts", initial_rollouts)?;
    validate::limit(
        "initial_rollouts",
        initial_rollouts,
        bounds::MAX_INITIAL_ROLLOUTS,
    )
}

/// A budget's limits as asked over `d`'s (`field` names it in messages).
fn loop_budget(field: &str, dto: &Option<LoopBudgetDto>, d: &Budget) -> ApiResult<Budget> {
    let (max_line_searches, max_evaluations) =
        budget(field, dto, d.max_line_searches, d.max_evaluations)?;
    Ok(Budget {
        max_line_searches,
        max_evaluations,
        ..d.clone()
    })
}

/// Checks an experiment request into the spec it runs with, absent
/// options from [`ExperimentSpec::defaults`] as `pilcod experiment` takes
/// them (the system's scenario over the generic defaults; the sparse
/// settings capped by `max_training_points`).
fn experiment_spec(body: &CreateExperiment, config: &Config) -> ApiResult<ExperimentSpec> {
    let unknown = |e: sim::SimError| ApiError::invalid("invalid_value", format!("system: {e}"));
    let system = sim::by_name(&body.system, Variant::Paper).map_err(unknown)?;
    let d = ExperimentSpec::defaults(&body.system).map_err(unknown)?;
    let iterations = body.iterations.unwrap_or(d.iterations);
    validate::at_least_one("iterations", iterations)?;
    let field = match body.iterations {
        Some(_) => "iterations",
        None => "iterations (the system's default)",
    };
    validate::limit(field, iterations, config.max_iterations)?;
    let initial_rollouts = body.initial_rollouts.unwrap_or(d.initial_rollouts);
    loop_sizes(body.horizon, initial_rollouts, system.as_ref(), config)?;
    if let Some(c) = body.centres {
        validate::at_least_one("centres", c)?;
        validate::limit("centres", c, bounds::MAX_CENTRES)?;
    }
    let policy_budget = loop_budget("policy_budget", &body.policy_budget, &d.policy_budget)?;
    let train_budget = loop_budget("train_budget", &body.train_budget, &d.train_budget)?;
    let method = body.method.core();
    let sigma_kappa = match &body.sigma_kappa {
        None => d.sigma_kappa,
        Some(dto) => dto.check_one("sigma_kappa")?,
    };
    if method == Method::Standard && sigma_kappa != Kappa::Learned {
        return Err(ApiError::invalid(
            "invalid_spec",
            "sigma_kappa: the standard method reconstructs nothing; omit sigma_kappa",
        ));
    }
    let sparse = loop_sparse(
        &body.sparse,
        d.sparse.unwrap_or_default(),
        initial_rollouts + iterations - 1,
        body.horizon.unwrap_or(system.default_horizon()),
        config.max_training_points,
    )?;
    let relation = match &body.relation {
        None => d.relation.clone(),
        Some(dto) => loop_relation("relation", Some(dto), body.method, system.as_ref())?,
    };
    if method != Method::Standard && system.position_velocity_pairs().is_empty() {
        return Err(ApiError::invalid(
            "invalid_spec",
            format!(
                "method: system {} has no position-velocity pairs to reconstruct",
                body.system
            ),
        ));
    }
    let fresh_starts = body.fresh_starts.unwrap_or(d.fresh_starts);
    validate::limit("fresh_starts", fresh_starts, MAX_FRESH_STARTS)?;
    let seed = body.seed.unwrap_or(d.seed);
    let evaluation = loop_evaluation(&body.evaluation, d.evaluation, seed)?;
    Ok(ExperimentSpec {
        method,
        iterations,
        seed,
        horizon: body.horizon,
        initial_rollouts,
        centres: body.centres,
        policy_budget,
        train_budget,
        sigma_kappa,
        relation,
        sparse,
        fresh_starts,
        evaluation,
        ..d
    })
}

#[utoipa::path(post, path = "/v1/experiments", tag = "experiments",
    request_body = CreateExperiment,
    responses(
        (status = 202, description = "Queued; the job runs the learning loop", body = ExperimentAccepted),
        (status = 422, body = ErrorBody),
    ))]
pub async fn create_experiment(
    State(app): State<AppState>,
    ApiJson(body): ApiJson<CreateExperiment>,
) -> ApiResult<(StatusCode, Json<ExperimentAccepted>)> {
    let spec = experiment_spec(&body, &app.config)?;
    let new_ds = crate::jobs::experiments::dataset(&spec)
        .map_err(|e| ApiError::invalid("invalid_value", format!("system: {e}")))?;
    let spec_json = serde_json::to_value(&spec).map_err(ApiError::internal)?;
    let (e, job) = super::jobs::create_with_job(
        &app,
        JobKind::Experiment,
        "experiment_id",
        async |tx: &mut WriteTx| {
            let dataset_id = crate::store::datasets::insert_tx(tx, &new_ds).await?;
            crate::store::experiments::insert_tx(tx, &spec_json, Some(dataset_id), None).await
        },
        crate::store::experiments::set_job_tx,
        crate::store::experiments::get_tx,
    )
    .await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(ExperimentAccepted {
            experiment: experiment_dto(e)?,
            job: job.into(),
        }),
    ))
}

#[utoipa::path(get, path = "/v1/experiments/{id}", tag = "experiments",
    params(("id" = Uuid, Path, description = "Experiment id")),
    responses((status = 200, body = ExperimentDto), (status = 404, body = ErrorBody)))]
pub async fn get_experiment(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<ExperimentDto>> {
    let id = parse_id("experiment", &id)?;
    Ok(Json(experiment_dto(app.store.get_experiment(id).await?)?))
}

#[utoipa::path(get, path = "/v1/experiments/{id}/report", tag = "experiments",
    params(("id" = Uuid, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "The per-iteration report", body = Object),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Not finished", body = ErrorBody),
    ))]
pub async fn get_report(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    let id = parse_id("experiment", &id)?;
    let e = app.store.get_experiment(id).await?;
    let report = job_product(
        &format!("experiment {id}"),
        "report",
        e.report,
        e.job.status,
    )?;
    Ok(Json(report))
}

#[utoipa::path(get, path = "/v1/experiments/{id}/plot.svg", tag = "experiments",
    params(("id" = Uuid, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "Actual vs predicted cost-to-go per iteration, and the last rollout", content_type = "image/svg+xml", body = String),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Not finished", body = ErrorBody),
    ))]
pub async fn get_plot(State(app): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let id = parse_id("experiment", &id)?;
    let svg = app.store.get_experiment_plot(id).await?;
    job_svg(&format!("experiment {id}"), "plot", svg)
}

/// Filters and paging of `GET /v1/experiments`.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ExperimentQuery {
    /// Only experiments whose job has this status.
    pub status: Option<JobStatusDto>,
    /// At most this many items (1 to 1000, default 100).
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    #[param(schema_with = super::list::cursor_schema)]
    pub cursor: Option<String>,
}

#[utoipa::path(get, path = "/v1/experiments", tag = "experiments", params(ExperimentQuery),
    responses((status = 200, description = "Experiments, newest first", body = super::list::List<ExperimentDto>)))]
pub async fn list_experiments(
    State(app): State<AppState>,
    super::extract::ApiQuery(q): super::extract::ApiQuery<ExperimentQuery>,
) -> ApiResult<Json<super::list::List<ExperimentDto>>> {
    let page = super::list::page_request(q.limit, q.cursor.as_deref())?;
    let es = app
        .store
        .list_experiments(q.status.map(Into::into), &page)
        .await?;
    Ok(Json(super::list::List::of(es, experiment_dto)?))
}

#[utoipa::path(delete, path = "/v1/experiments/{id}", tag = "experiments",
    params(("id" = Uuid, Path, description = "Experiment id")),
    responses(
        (status = 204, description = "Deleted with its dataset (rollouts, models, policies) and its job"),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Its job is unfinished (cancel it first)", body = ErrorBody),
    ))]
pub async fn delete_experiment(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let id = parse_id("experiment", &id)?;
    app.store.delete_experiment(id).await?;
    Ok(StatusCode::NO_CONTENT)
}

crate::objects_only!(LoopBudgetDto, EvaluationDto, CreateExperiment);
