//! The `study` job: [`crate::study::execute_with`] (many PILCO learning
//! loops, `pilcod study`) in a folder of its own under the server's studies
//! directory ([`crate::config::Config::studies_dir`]). Each finished run's
//! file is written as soon as it finishes, so a study whose worker died and
//! was requeued resumes from its finished runs, and a run it was in the
//! middle of continues from its checkpoint (the last finished iteration,
//! `checkpoints/` in the folder). Progress is runs finished /
//! all runs; cancellation is checked between runs and inside each run's
//! loop. On success `summary.json` and the SVG figures are stored in SQLite
//! in the transaction that completes the job, so they outlive the folder.

use std::path::PathBuf;

use clap::Parser;
use serde::{Deserialize, Serialize};
use serde_json::json;
use uuid::Uuid;

use super::worker::WorkerEnv;
use super::{JobContext, JobError, StopReason, run_cpu};
use crate::core::gp::sparse::SparseOptions;
use crate::store::StoreError;
use crate::store::jobs::complete_tx;
use crate::study::problem::BuiltinFactory;
use crate::study::{
    Hooks, StudyArgs, StudyPlan, StudyStopped, execute_with, summarise, write_outputs,
};

/// The figures `study::write_outputs` writes, by file name: what
/// `GET /v1/studies/{id}/figures/{name}` serves.
pub const FIGURES: [&str; 2] = ["cost_to_go.svg", "solved.svg"];

/// A study's settings, as stored in `studies.spec`: every option resolved
/// (defaults included), so a resumed job runs with exactly the settings its
/// finished runs were made with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudySpec {
    pub system: String,
    /// Method names (standard, integral, derivative), in the figures' order.
    pub methods: Vec<String>,
    pub seeds: u64,
    pub first_seed: u64,
    pub iterations: usize,
    /// Σ_κ options (rows from before the one Σ_κ shape hold the CLI's
    /// strings, `learned`, `1e-8`, `x100`: [`super::stored::kappa_list`]).
    #[serde(deserialize_with = "super::stored::kappa_list")]
    pub sigma_kappa: Vec<crate::core::relations::Kappa>,
    pub horizon: Option<usize>,
    pub initial_rollouts: usize,
    pub policy_line_searches: u64,
    pub policy_evaluations: u64,
    pub train_line_searches: u64,
    pub train_evaluations: u64,
    /// `None`: full GPs throughout.
    pub sparse: Option<SparseOptions>,
    /// Threads the runs are spread over.
    pub threads: usize,
    /// Fresh policy starts per iteration (specs from before this option: 0).
    #[serde(default)]
    pub fresh_starts: usize,
    /// Runs in the plan (seeds × (method, Σ_κ option) pairs).
    pub runs: usize,
    /// Relations of the reconstructed methods' pairs (specs from before
    /// this option: eq. 8's trapezoid).
    #[serde(default = "default_relations")]
    pub relations: Vec<crate::core::relations::Relation>,
}

fn default_relations() -> Vec<crate::core::relations::Relation> {
    vec![crate::core::relations::Relation::Trapezoid]
}

/// `pilcod study`'s own defaults (its clap attributes), so the API's
/// defaults cannot drift from the command line's.
#[derive(Debug, Parser)]
struct StudyCommand {
    #[command(flatten)]
    args: StudyArgs,
}

/// The arguments `pilcod study <system> --out <out>` would run with.
pub fn cli_defaults(system: &str, out: PathBuf) -> anyhow::Result<StudyArgs> {
    let mut args = StudyCommand::try_parse_from(["study", "pendulum", "--out", "."])?.args;
    args.system = system.to_string();
    args.out = out;
    Ok(args)
}

impl StudySpec {
    /// The command-line arguments of this study, writing into `out`.
    pub fn to_args(&self, out: PathBuf) -> anyhow::Result<StudyArgs> {
        let mut a = cli_defaults(&self.system, out)?;
        a.methods = self.methods.clone();
        a.seeds = self.seeds;
        a.first_seed = self.first_seed;
        a.iterations = Some(self.iterations);
        a.sigma_kappa = self.sigma_kappa.clone();
        a.relation = self.relations.clone();
        a.threads = Some(self.threads);
        a.horizon = self.horizon;
        a.initial_rollouts = Some(self.initial_rollouts);
        a.policy_line_searches = Some(self.policy_line_searches);
        a.policy_evaluations = Some(self.policy_evaluations);
        a.train_line_searches = Some(self.train_line_searches);
        a.train_evaluations = Some(self.train_evaluations);
        match self.sparse {
            Some(s) => {
                a.no_sparse = false;
                a.sparse_threshold = Some(s.threshold);
                a.inducing = Some(s.inducing);
                a.sparse_subset = Some(s.subset);
                a.sparse_seed = Some(s.seed);
            }
            None => a.no_sparse = true,
        }
        a.fresh_starts = Some(self.fresh_starts);
        a.summary_only = false;
        Ok(a)
    }
}

/// The run folder of study `id` under the server's studies directory.
pub fn folder(config: &crate::config::Config, id: Uuid) -> std::path::PathBuf {
    config.studies_dir().join(id.to_string())
}

/// Removes a study's run folder (its summary and figures are in the
/// database); a folder already gone is fine, other failures are logged.
pub fn remove_folder(config: &crate::config::Config, id: Uuid) {
    let dir = folder(config, id);
    match std::fs::remove_dir_all(&dir) {
        Ok(()) => tracing::info!(study = %id, dir = %dir.display(), "study run folder removed"),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => {
            tracing::warn!(study = %id, dir = %dir.display(), error = %e, "removing the study run folder failed")
        }
    }
}

/// The job's payload.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyPayload {
    pub study_id: Uuid,
}

struct Finished {
    summary: serde_json::Value,
    figures: Vec<(String, String)>,
    runs: usize,
    ran: usize,
    reused: usize,
    resumed: usize,
}

pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &crate::store::jobs::ClaimedJob,
    ctx: &JobContext,
) -> Result<(), JobError> {
    let payload: StudyPayload = serde_json::from_value(job.payload.clone())
        .map_err(|e| JobError::Internal(anyhow::anyhow!("study payload: {e}")))?;
    let study = env.store.get_study(payload.study_id).await?;
    let spec: StudySpec = serde_json::from_value(study.spec.clone())
        .map_err(|e| JobError::Internal(anyhow::anyhow!("study spec: {e}")))?;
    let id = study.id;
    let dir = folder(&env.config, id);
    let cpu_ctx = ctx.clone();
    let out = run_cpu("study", move || {
        let args = spec.to_args(dir).map_err(JobError::Internal)?;
        let mut plan =
            StudyPlan::from_args(&args).map_err(|e| JobError::Failed(format!("{e:#}")))?;
        plan.command = format!("pilcod serve: POST /v1/studies (study {id})");
        std::fs::create_dir_all(&plan.out).map_err(|e| {
            JobError::Internal(anyhow::anyhow!("creating {}: {e}", plan.out.display()))
        })?;
        let progress_ctx = cpu_ctx.clone();
        let progress = move |done: usize, total: usize| {
            progress_ctx.report("runs finished", done as u64, Some(total as u64), None);
        };
        let stop_ctx = cpu_ctx.clone();
        let stop = move || stop_ctx.should_stop();
        let log = |line: &str| tracing::info!("{line}");
        let hooks = Hooks {
            progress: &progress,
            stop: &stop,
        };
        let outcome = match execute_with(&plan, &BuiltinFactory, &log, &hooks) {
            Ok(o) => o,
            Err(e) if e.is::<StudyStopped>() => return Err(JobError::Stopped),
            // E.g. run files of other settings in the folder, or a disk error.
            Err(e) => return Err(JobError::Failed(format!("{e:#}"))),
        };
        let summary = summarise(&plan, &outcome);
        write_outputs(&plan, &outcome, &summary).map_err(JobError::Internal)?;
        let mut figures = Vec::new();
        for name in FIGURES {
            let path = plan.out.join(name);
            let svg = std::fs::read_to_string(&path).map_err(|e| {
                JobError::Internal(anyhow::anyhow!("reading {}: {e}", path.display()))
            })?;
            figures.push((name.to_string(), svg));
        }
        Ok(Finished {
            summary: serde_json::to_value(&summary).map_err(|e| JobError::Internal(e.into()))?,
            figures,
            runs: plan.runs.len(),
            ran: outcome.ran,
            reused: outcome.reused,
            resumed: outcome.resumed,
        })
    })
    .await;
    let out = match out {
        Ok(out) if !ctx.should_stop() => out,
        Ok(_) | Err(JobError::Stopped) => {
            // A cancelled study is not resumed: its partial runs go.
            if !env.config.keep_study_runs
                && ctx.stop_reason().is_none_or(|r| r == StopReason::Cancelled)
            {
                remove_folder(&env.config, id);
            }
            return Err(JobError::Stopped);
        }
        Err(e) => return Err(e),
    };
    let committed = async {
        let mut tx = env.store.begin_write().await?;
        crate::store::studies::set_result_tx(&mut tx, id, &out.summary, &out.figures).await?;
        complete_tx(
            &mut tx,
            job.id,
            worker,
            &json!({ "study_id": id, "runs": out.runs, "runs_computed": out.ran,
                     "runs_reused": out.reused, "runs_resumed": out.resumed }),
            ctx.latest().1.as_ref(),
        )
        .await?;
        tx.commit().await.map_err(StoreError::from)?;
        Ok::<(), JobError>(())
    }
    .await;
    match committed {
        // Stored (the run files are not needed any more), or cancelled
        // before the commit (not resumed either).
        Ok(()) | Err(JobError::Stopped) if !env.config.keep_study_runs => {
            remove_folder(&env.config, id)
        }
        _ => {}
    }
    committed
}
