//! Studies: `pilcod study` over HTTP. Many learning loops (seeds × methods
//! × Σ_κ options) run as one job; when it succeeds, its `summary.json` and
//! SVG figures are served from the database.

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
use super::experiments::{
    EvaluationDto, EvaluationShownDto, LoopBudgetDto, budget, loop_evaluation, loop_relation,
    loop_sizes,
};
use super::extract::{ApiJson, ApiQuery, parse_id};
use super::jobs::{JobDto, JobStatusDto, job_product, job_svg};
use super::models::MethodDto;
use super::options::{
    MAX_FRESH_STARTS, SigmaKappaDto, SparseOptionDto, SparseShownDto, loop_sparse, present,
};
use super::relations::RelationDto;
use super::{bounds, validate};
use crate::config::Config;
use crate::jobs::JobKind;
use crate::jobs::studies::FIGURES;
use crate::sim::{self, Variant};
use crate::store::WriteTx;
use crate::store::jobs::JobStatus;
use crate::store::studies::Study;
use crate::study::{StudyPlan, StudySpec};

/// A new study: the options of `pilcod study` (each absent one takes the
/// command line's default).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct CreateStudy {
    /// A built-in system (`sim::SYSTEM_NAMES`): `pendulum`, `pendulum-pilco`,
    /// `pendulum-euler` (semi-implicit Euler, θ = 0 upright), `cartpole`,
    /// `unicycle` (PILCO's own scenario) or `unicycle-offset` (pilcod's
    /// earlier set-up).
    #[schema(schema_with = super::experiments::system_schema)]
    pub system: String,
    /// Model methods to compare, in the figures' order (default all three).
    #[schema(example = json!(["standard", "integral"]))]
    pub methods: Option<Vec<MethodDto>>,
    /// Seeds per (method, Σ_κ option) (default 10): seeds `first_seed` …
    /// `first_seed + seeds − 1`; runs of different methods with the same
    /// seed start from the same random data.
    #[schema(example = 2)]
    pub seeds: Option<u64>,
    /// The first seed (default 1).
    #[serde(default, deserialize_with = "crate::http::wire::seed")]
    pub first_seed: Option<u64>,
    /// Learning iterations per run (default 10).
    #[schema(example = 2)]
    pub iterations: Option<usize>,
    /// Σ_κ options of the reconstructed methods to compare (default
    /// `["learned"]`), each as for experiments: `"learned"`,
    /// `{"variance": v}` or `{"factor": f}`. The standard method runs once
    /// per seed.
    #[schema(example = json!(["learned", {"factor": 100}]))]
    pub sigma_kappa: Option<Vec<SigmaKappaDto>>,
    /// Relations of the reconstructed methods' position–velocity pairs
    /// (`pilcod study --relation`; default `["trapezoid"]`), each as for
    /// experiments (`"semi_implicit_euler"`, `"learned"`, …; a name at most
    /// once): every reconstructing method runs with each. The standard
    /// method runs once per seed.
    #[schema(example = json!(["semi_implicit_euler", "learned"]))]
    pub relations: Option<Vec<RelationDto>>,
    /// Horizon H in steps (default: the system's).
    pub horizon: Option<usize>,
    /// Random rollouts before the first iteration (default 1).
    pub initial_rollouts: Option<usize>,
    /// Policy optimisation budget per iteration (default: the CLI's, 50
    /// line searches and 100 evaluations).
    pub policy_budget: Option<LoopBudgetDto>,
    /// Budget of each GP (or pair) training (default: the CLI's, 100 line
    /// searches and 200 evaluations).
    pub train_budget: Option<LoopBudgetDto>,
    /// When the runs' models go sparse (FITC): absent or `true`: the CLI's
    /// defaults, as for experiments (the system's scenario, e.g. above 300
    /// transitions with 300 inducing inputs for `cartpole` and `unicycle`;
    /// else above 400 transitions, 250 inducing inputs, hyperparameters
    /// from 400 transitions; each capped by the server's
    /// `max_training_points`); `false` or `null`: full GPs; an object:
    /// those settings, the missing ones as when absent.
    #[serde(default, deserialize_with = "present")]
    #[schema(value_type = Option<SparseOptionDto>)]
    pub sparse: Option<Option<SparseOptionDto>>,
    /// Deprecated, no effect (default 1; at most the machine's cores): a
    /// study's runs are separate `study_run` jobs spread over the workers
    /// (`pilcod serve --workers`, `pilcod worker`), each single-threaded.
    pub threads: Option<usize>,
    /// Policy optimisations per iteration from fresh random policies besides
    /// the warm start (`--fresh-starts`; default: the CLI's, the system's
    /// scenario (0, PILCO's warm start only, for `unicycle`; 3 for
    /// `cartpole`), else 1; at most 10).
    pub fresh_starts: Option<usize>,
    /// How every run's loop scores its policies, as for experiments
    /// (`pilcod study --evaluation`): `{"kind": "moment_matching"}` (the
    /// default; `"policy_input_noise": true` as for experiments) or `{"kind": "particles", "particles": P}` (P from 1 to
    /// 1000, default 50), each run's particles seeded by the run's seed.
    #[schema(example = json!({"kind": "particles", "particles": 20}))]
    pub evaluation: Option<EvaluationDto>,
}

/// An optimiser budget as used.
#[derive(Debug, Serialize, ToSchema)]
pub struct BudgetShownDto {
    pub line_searches: u64,
    pub evaluations: u64,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct StudyDto {
    pub id: Uuid,
    /// The job's status.
    pub status: JobStatusDto,
    pub job_id: Option<Uuid>,
    pub error: Option<String>,
    pub system: String,
    pub methods: Vec<String>,
    pub seeds: u64,
    pub first_seed: u64,
    pub iterations: usize,
    /// Σ_κ options in the CLI's form (`learned`, `1e-8` for a variance,
    /// `x100` for a factor).
    pub sigma_kappa: Vec<String>,
    /// Relations of the reconstructed methods' pairs.
    pub relations: Vec<RelationDto>,
    /// `null`: the system's horizon.
    pub horizon: Option<usize>,
    pub initial_rollouts: usize,
    pub policy_budget: BudgetShownDto,
    pub train_budget: BudgetShownDto,
    /// `null`: full GPs throughout.
    pub sparse: Option<SparseShownDto>,
    pub threads: usize,
    pub fresh_starts: usize,
    /// How the runs score their policies (each run's particles seeded by
    /// its seed).
    pub evaluation: EvaluationShownDto,
    /// Runs in the study (the job's progress counts them).
    pub runs: usize,
    /// Figures available at `/v1/studies/{id}/figures/{name}` (once succeeded).
    #[schema(example = json!(["cost_to_go.svg", "solved.svg"]))]
    pub figures: Vec<String>,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct StudyAccepted {
    pub study: StudyDto,
    pub job: JobDto,
}

fn study_dto(s: Study) -> ApiResult<StudyDto> {
    let spec: StudySpec = serde_json::from_value(s.spec.clone())
        .map_err(|err| ApiError::internal(anyhow::anyhow!("study {} spec: {err}", s.id)))?;
    Ok(StudyDto {
        id: s.id,
        status: s.job.status.unwrap_or(JobStatus::Queued).into(),
        job_id: s.job.id,
        error: s.job.error,
        system: spec.system,
        methods: spec.methods,
        seeds: spec.seeds,
        first_seed: spec.first_seed,
        iterations: spec.iterations,
        sigma_kappa: spec.sigma_kappa.iter().map(ToString::to_string).collect(),
        relations: spec.relations.iter().map(RelationDto::from_core).collect(),
        horizon: spec.horizon,
        initial_rollouts: spec.initial_rollouts,
        policy_budget: BudgetShownDto {
            line_searches: spec.policy_line_searches,
            evaluations: spec.policy_evaluations,
        },
        train_budget: BudgetShownDto {
            line_searches: spec.train_line_searches,
            evaluations: spec.train_evaluations,
        },
        sparse: spec.sparse.map(SparseShownDto::from),
        threads: spec.threads,
        fresh_starts: spec.fresh_starts,
        evaluation: EvaluationShownDto::new(spec.evaluation, false),
        runs: spec.runs,
        figures: s.figures,
        created_at: s.created_at,
        updated_at: s.updated_at,
    })
}

/// Most Σ_κ options one study compares.
const MAX_SIGMA_KAPPA_OPTIONS: usize = bounds::MAX_STUDY_OPTIONS;

fn first_duplicate(names: &[String]) -> Option<&str> {
    let mut seen = std::collections::HashSet::new();
    names
        .iter()
        .find(|n| !seen.insert(n.as_str()))
        .map(String::as_str)
}

/// Checks a study request into its stored spec, every default resolved.
fn study_spec(body: &CreateStudy, config: &Config) -> ApiResult<StudySpec> {
    let system = sim::by_name(&body.system, Variant::Paper)
        .map_err(|e| ApiError::invalid("invalid_value", format!("system: {e}")))?;
    // The command line's defaults for this system (its scenario's, if any).
    let d = StudySpec::defaults(&body.system).map_err(ApiError::internal)?;
    let methods: Vec<String> = match &body.methods {
        None => d.methods.clone(),
        Some(m) if m.is_empty() => {
            return Err(ApiError::invalid(
                "invalid_value",
                "methods: must name at least one method",
            ));
        }
        Some(m) => {
            let names: Vec<String> = m.iter().map(|m| m.as_str().to_string()).collect();
            if let Some(dup) = first_duplicate(&names) {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!("methods: {dup} is given twice"),
                ));
            }
            names
        }
    };
    if methods.iter().any(|m| m != "standard") && system.position_velocity_pairs().is_empty() {
        return Err(ApiError::invalid(
            "invalid_spec",
            format!(
                "methods: system {} has no position-velocity pairs to reconstruct",
                body.system
            ),
        ));
    }
    let seeds = body.seeds.unwrap_or(d.seeds);
    validate::at_least_one("seeds", seeds as usize)?;
    // Every seed is at least one run of at least one iteration.
    validate::limit(
        "seeds (max_study_iterations)",
        usize::try_from(seeds).unwrap_or(usize::MAX),
        config.max_study_iterations,
    )?;
    let first_seed = body.first_seed.unwrap_or(d.first_seed);
    if first_seed.checked_add(seeds).is_none() {
        return Err(ApiError::invalid(
            "invalid_value",
            "first_seed: first_seed + seeds overflows",
        ));
    }
    let iterations = body.iterations.unwrap_or(d.iterations);
    validate::at_least_one("iterations", iterations)?;
    validate::limit("iterations", iterations, config.max_iterations)?;
    let sigma_kappa = match &body.sigma_kappa {
        None => d.sigma_kappa.clone(),
        Some(list) if list.is_empty() => {
            return Err(ApiError::invalid(
                "invalid_value",
                "sigma_kappa: give at least one option",
            ));
        }
        Some(list) => list
            .iter()
            .enumerate()
            .map(|(i, o)| o.check_one(&format!("sigma_kappa[{i}]")))
            .collect::<ApiResult<Vec<_>>>()?,
    };
    validate::limit(
        "sigma_kappa (options)",
        sigma_kappa.len(),
        MAX_SIGMA_KAPPA_OPTIONS,
    )?;
    let shown: Vec<String> = sigma_kappa.iter().map(ToString::to_string).collect();
    if let Some(dup) = first_duplicate(&shown) {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("sigma_kappa: {dup} is given twice"),
        ));
    }
    let relations = match &body.relations {
        None => d.relations.clone(),
        Some(list) if list.is_empty() => {
            return Err(ApiError::invalid(
                "invalid_value",
                "relations: give at least one relation",
            ));
        }
        Some(list) => {
            let reconstructing: Vec<MethodDto> = body
                .methods
                .clone()
                .unwrap_or_else(|| vec![MethodDto::Integral, MethodDto::Derivative])
                .into_iter()
                .filter(|m| *m != MethodDto::Standard)
                .collect();
            if reconstructing.is_empty() {
                return Err(ApiError::invalid(
                    "invalid_spec",
                    "relations: the study's only method is standard, which reconstructs nothing; omit relations",
                ));
            }
            let mut out = Vec::new();
            for (i, r) in list.iter().enumerate() {
                let field = format!("relations[{i}]");
                let mut rel = None;
                for &m in &reconstructing {
                    rel = Some(loop_relation(&field, Some(r), m, system.as_ref())?);
                }
                out.extend(rel);
            }
            let names: Vec<String> = out.iter().map(|r| r.name().to_string()).collect();
            if let Some(dup) = first_duplicate(&names) {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!("relations: {dup} is given twice"),
                ));
            }
            out
        }
    };
    validate::limit("relations", relations.len(), MAX_SIGMA_KAPPA_OPTIONS)?;
    let horizon = body.horizon.or(d.horizon);
    let initial_rollouts = body.initial_rollouts.unwrap_or(d.initial_rollouts);
    loop_sizes(horizon, initial_rollouts, system.as_ref(), config)?;
    let (pls, pev) = budget(
        "policy_budget",
        &body.policy_budget,
        d.policy_line_searches,
        d.policy_evaluations,
    )?;
    let (tls, tev) = budget(
        "train_budget",
        &body.train_budget,
        d.train_line_searches,
        d.train_evaluations,
    )?;
    let sparse = loop_sparse(
        &body.sparse,
        d.sparse.unwrap_or_default(),
        initial_rollouts + iterations - 1,
        horizon.unwrap_or(system.default_horizon()),
        config.max_training_points,
    )?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = body.threads.unwrap_or(1);
    validate::at_least_one("threads", threads)?;
    validate::limit("threads (the machine's cores)", threads, cores)?;
    let fresh_starts = body.fresh_starts.unwrap_or(d.fresh_starts);
    validate::limit("fresh_starts", fresh_starts, MAX_FRESH_STARTS)?;
    let evaluation = loop_evaluation(&body.evaluation, d.evaluation, 0)?;
    let mut spec = StudySpec {
        system: body.system.clone(),
        methods,
        seeds,
        first_seed,
        iterations,
        sigma_kappa,
        horizon,
        initial_rollouts,
        policy_line_searches: pls,
        policy_evaluations: pev,
        train_line_searches: tls,
        train_evaluations: tev,
        sparse,
        threads,
        fresh_starts,
        runs: 0,
        relations,
        evaluation,
    };
    // The plan the job will run: the CLI's own checks, and the run count.
    let plan = StudyPlan::new(&spec, ".".into())
        .map_err(|e| ApiError::invalid("invalid_spec", format!("{e:#}")))?;
    spec.runs = plan.runs.len();
    let total = spec.runs.saturating_mul(iterations);
    if total > config.max_study_iterations {
        return Err(ApiError::invalid(
            "limit_exceeded",
            format!(
                "seeds × methods × sigma_kappa × relations × iterations: {} runs of {iterations} iterations are {total} learning iterations, above the limit of {}",
                spec.runs, config.max_study_iterations
            ),
        ));
    }
    Ok(spec)
}

#[utoipa::path(post, path = "/v1/studies", tag = "studies",
    request_body = CreateStudy,
    responses(
        (status = 202, description = "Queued; the job fans out into one `study_run` job per run and aggregates them", body = StudyAccepted),
        (status = 422, body = ErrorBody),
    ))]
pub async fn create_study(
    State(app): State<AppState>,
    ApiJson(body): ApiJson<CreateStudy>,
) -> ApiResult<(StatusCode, Json<StudyAccepted>)> {
    let spec = study_spec(&body, &app.config)?;
    let spec_json = serde_json::to_value(&spec).map_err(ApiError::internal)?;
    let (s, job) = super::jobs::create_with_job(
        &app,
        JobKind::Study,
        "study_id",
        async |tx: &mut WriteTx| crate::store::studies::insert_tx(tx, &spec_json).await,
        crate::store::studies::set_job_tx,
        crate::store::studies::get_tx,
    )
    .await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(StudyAccepted {
            study: study_dto(s)?,
            job: job.into(),
        }),
    ))
}

#[utoipa::path(get, path = "/v1/studies", tag = "studies",
    params(StudyQuery),
    responses((status = 200, description = "Studies, newest first", body = super::list::List<StudyDto>)))]
pub async fn list_studies(
    State(app): State<AppState>,
    ApiQuery(q): ApiQuery<StudyQuery>,
) -> ApiResult<Json<super::list::List<StudyDto>>> {
    let page = super::list::page_request(q.limit, q.cursor.as_deref())?;
    let studies = app
        .store
        .list_studies(q.status.map(Into::into), &page)
        .await?;
    Ok(Json(super::list::List::of(studies, study_dto)?))
}

#[utoipa::path(get, path = "/v1/studies/{id}", tag = "studies",
    params(("id" = Uuid, Path, description = "Study id")),
    responses((status = 200, body = StudyDto), (status = 404, body = ErrorBody)))]
pub async fn get_study(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<StudyDto>> {
    let id = parse_id("study", &id)?;
    Ok(Json(study_dto(app.store.get_study(id).await?)?))
}

#[utoipa::path(get, path = "/v1/studies/{id}/summary", tag = "studies",
    params(("id" = Uuid, Path, description = "Study id")),
    responses(
        (status = 200, description = "The study's summary.json: per (method, Σ_κ option) and iteration the fraction solved, box statistics of actual and predicted cost-to-go, learned σ_κ, timings", body = Object),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Not finished", body = ErrorBody),
    ))]
pub async fn get_summary(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<serde_json::Value>> {
    let id = parse_id("study", &id)?;
    let s = app.store.get_study(id).await?;
    let summary = job_product(&format!("study {id}"), "summary", s.summary, s.job.status)?;
    Ok(Json(summary))
}

#[utoipa::path(get, path = "/v1/studies/{id}/figures/{name}", tag = "studies",
    params(
        ("id" = Uuid, Path, description = "Study id"),
        ("name" = String, Path, description = "`cost_to_go.svg` (the paper's Fig. 4/5: box plots of actual and predicted cost-to-go per iteration) or `solved.svg` (fraction solved per iteration); the `.svg` may be left off"),
    ),
    responses(
        (status = 200, description = "The figure", content_type = "image/svg+xml", body = String),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Not finished", body = ErrorBody),
    ))]
pub async fn get_figure(
    State(app): State<AppState>,
    Path((id, name)): Path<(String, String)>,
) -> ApiResult<Response> {
    let id = parse_id("study", &id)?;
    let file = if name.ends_with(".svg") {
        name.clone()
    } else {
        format!("{name}.svg")
    };
    if !FIGURES.contains(&file.as_str()) {
        return Err(ApiError::not_found("figure", name));
    }
    let svg = app.store.get_study_figure(id, &file).await?;
    job_svg(&format!("study {id}"), &format!("figure {file}"), svg)
}

/// Filters and paging of `GET /v1/studies`.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct StudyQuery {
    /// Only studies whose job has this status.
    pub status: Option<JobStatusDto>,
    /// At most this many items (1 to 1000, default 100).
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    #[param(schema_with = super::list::cursor_schema)]
    pub cursor: Option<String>,
}

#[utoipa::path(delete, path = "/v1/studies/{id}", tag = "studies",
    params(("id" = Uuid, Path, description = "Study id")),
    responses(
        (status = 204, description = "Deleted with its figures, its job and its run folder"),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Its job is unfinished (cancel it first)", body = ErrorBody),
    ))]
pub async fn delete_study(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let id = parse_id("study", &id)?;
    app.store.delete_study(id).await?;
    crate::jobs::studies::remove_folder(&app.config, id);
    Ok(StatusCode::NO_CONTENT)
}

crate::objects_only!(CreateStudy);
