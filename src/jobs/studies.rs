//! The `study` and `study_run` jobs: `pilcod study` (many PILCO learning
//! loops) fanned out over the workers, on however many machines share the
//! database (issue 15).
//!
//! - `study` (the study's own job, the one clients watch): on its first
//!   claim it enqueues one `study_run` child per run of the plan and parks
//!   ([`crate::store::jobs::wait_for_children_tx`]: `running`, no lease,
//!   progress = runs finished / all runs). When the last run is stored it is
//!   queued again, and its second claim aggregates the stored runs into
//!   `summary.json` and the SVG figures, stored in the transaction that
//!   completes it.
//! - `study_run` (payload: study id and run index): one learning loop
//!   ([`crate::study::execute_run`]), checkpointed after every iteration in
//!   the study's folder under this machine's studies directory
//!   ([`crate::config::Config::studies_dir`]), so a run whose worker died
//!   continues from its last finished iteration when it is retried on the
//!   same machine (elsewhere it starts again, with the same result: runs are
//!   seeded). Its record is stored in `study_runs` in the transaction that
//!   completes the job, at most once per run (a re-executed run is never
//!   counted twice), and that transaction advances the study's progress.
//!
//! Cancelling the study cancels its runs; a run that fails (an internal
//! error, or a lease lost too often; a run's numerical failure is a record
//! with its error, not a failure) fails the study and cancels the others.
//! A study begun by a server from before the fan-out resumes from the run
//! files its folder holds (`runs/`), imported on the first claim.

use serde::{Deserialize, Serialize};
use serde_json::json;
use uuid::Uuid;

use super::env::WorkerEnv;
use super::{Done, Interruption, JobContext, JobError, JobKind, run_cpu};
use crate::store::StoreError;
use crate::store::jobs::{Progress, complete_tx};
use crate::store::studies::{Study, count_runs_tx, insert_run_tx, stored_runs_tx};
use crate::study::problem::BuiltinFactory;
use crate::study::{
    Outcome, RunRecord, StudyPlan, StudySpec, execute_run, summarise, write_outputs,
};

/// The figures `study::write_outputs` writes, by file name: what
/// `GET /v1/studies/{id}/figures/{name}` serves.
pub const FIGURES: [&str; 2] = ["cost_to_go.svg", "solved.svg"];

/// The run folder of study `id` under the server's studies directory.
pub fn folder(config: &crate::config::Config, id: Uuid) -> std::path::PathBuf {
    config.studies_dir().join(id.to_string())
}

/// Where study `id`'s final step writes its summary and figures before
/// storing them (unless the server keeps study folders).
fn summary_folder(config: &crate::config::Config, id: Uuid) -> std::path::PathBuf {
    config.studies_dir().join(format!("{id}.summary"))
}

/// Removes a study's folders on this machine (its runs, summary and
/// figures are in the database); a folder already gone is fine, other
/// failures are logged.
pub fn remove_folder(config: &crate::config::Config, id: Uuid) {
    for dir in [folder(config, id), summary_folder(config, id)] {
        match std::fs::remove_dir_all(&dir) {
            Ok(()) => tracing::info!(study = %id, dir = %dir.display(), "study folder removed"),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                tracing::warn!(study = %id, dir = %dir.display(), error = %e, "removing a study folder failed")
            }
        }
    }
}

/// The `study` job's payload.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyPayload {
    pub study_id: Uuid,
}

/// The `study_run` job's payload: run `run` (its index in the plan) of
/// study `study_id`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyRunPayload {
    pub study_id: Uuid,
    pub run: usize,
}

fn internal(what: &str) -> impl FnOnce(serde_json::Error) -> JobError + '_ {
    move |e| JobError::Internal(anyhow::anyhow!("{what}: {e}"))
}

/// The study's stored spec and the plan it runs, writing into its folder.
async fn load_plan(env: &WorkerEnv, id: Uuid) -> Result<(Study, StudyPlan), JobError> {
    let study = env.store.get_study(id).await?;
    let spec: StudySpec = super::decode("study spec", &study.spec)?;
    let mut plan = StudyPlan::new(&spec, folder(&env.config, id))
        .map_err(|e| JobError::Failed(format!("{e:#}")))?;
    plan.command = format!("pilcod serve: POST /v1/studies (study {id})");
    Ok((study, plan))
}

fn runs_progress(done: usize, total: usize) -> Progress {
    Progress {
        stage: "runs finished".into(),
        step: done as u64,
        of: Some(total as u64),
        value: None,
    }
}

/// The `study` job: fans out on its first claim, aggregates on the claim
/// after its last run is stored (see the module docs).
pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &crate::store::jobs::ClaimedJob,
    ctx: &JobContext,
) -> Result<Done, JobError> {
    let payload: StudyPayload = super::decode("study payload", &job.payload)?;
    let (study, plan) = load_plan(env, payload.study_id).await?;
    let id = study.id;
    let total = plan.runs.len();

    // Runs finished by a server from before the fan-out, in the folder: only
    // a study with no run stored yet can have any (once one is stored, every
    // later claim skips the folder).
    let on_disk = if env.store.study_run_count(id).await? > 0 {
        Vec::new()
    } else {
        let plan = plan.clone();
        run_cpu("study-import", move || {
            (0..plan.runs.len())
                .map(|i| Ok(plan.finished_on_disk(i)?.map(|r| (i, r))))
                .filter_map(|r: anyhow::Result<_>| r.transpose())
                .collect::<anyhow::Result<Vec<(usize, RunRecord)>>>()
                .map_err(|e| JobError::Failed(format!("{e:#}")))
        })
        .await?
    };

    let mut tx = env.store.begin_write().await?;
    for (i, rec) in &on_disk {
        let rec = serde_json::to_value(rec).map_err(internal("run record"))?;
        insert_run_tx(&mut tx, id, *i, &rec, false, None).await?;
    }
    let stored = stored_runs_tx(&mut tx, id).await?;
    if stored.len() < total {
        // Enqueue every run that is neither stored nor already queued or
        // running as a child (on a first claim: all of them).
        let active: Vec<usize> = crate::store::jobs::children_tx(&mut tx, job.id)
            .await?
            .into_iter()
            .filter(|c| !c.status.is_terminal())
            .filter_map(|c| serde_json::from_value::<StudyRunPayload>(c.payload).ok())
            .map(|p| p.run)
            .collect();
        let mut children = 0;
        for run in 0..total {
            if stored.iter().any(|&(r, _)| r == run) || active.contains(&run) {
                continue;
            }
            crate::store::jobs::enqueue_child_tx(
                &mut tx,
                JobKind::StudyRun.as_str(),
                &serde_json::to_value(StudyRunPayload { study_id: id, run })
                    .map_err(internal("run payload"))?,
                env.config.max_attempts,
                Some(job.id),
            )
            .await?;
            children += 1;
        }
        let progress = runs_progress(stored.len(), total);
        ctx.report(&progress.stage, progress.step, progress.of, None);
        crate::store::jobs::wait_for_children_tx(&mut tx, job.id, worker, &progress).await?;
        tx.commit().await.map_err(StoreError::from)?;
        tracing::info!(study = %id, runs = total, stored = stored.len(), children, "study fanned out into run jobs");
        return Ok(Done::Waiting { children });
    }
    drop(tx);

    // Every run is stored: the summary and the figures.
    let runs = env.store.study_runs(id).await?;
    let mut records = Vec::with_capacity(total);
    for r in &runs {
        records.push(
            serde_json::from_value::<RunRecord>(r.record.clone())
                .map_err(internal("run record"))?,
        );
    }
    let reused = runs.iter().filter(|r| r.imported).count();
    let resumed = runs.iter().filter(|r| r.resumed).count();
    let started = env.store.get_job(job.id).await?.started_at;
    let wall_s = started.map_or(0.0, |t| (chrono::Utc::now() - t).as_seconds_f64());
    let keep = env.config.keep_study_runs;
    // Kept: the run files, summary and figures in the study's folder, as
    // `pilcod study --out` writes them. Else a folder of the aggregation's
    // own, so the runs' cleanup of the study's folder cannot race it.
    let mut plan = plan;
    if !keep {
        plan.out = summary_folder(&env.config, id);
    }
    let out = run_cpu("study", move || {
        std::fs::create_dir_all(&plan.out).map_err(|e| {
            JobError::Internal(anyhow::anyhow!("creating {}: {e}", plan.out.display()))
        })?;
        if keep {
            for (i, rec) in records.iter().enumerate() {
                plan.write_run_file(i, rec).map_err(JobError::Internal)?;
            }
        }
        let outcome = Outcome {
            ran: total - reused,
            reused,
            resumed,
            records,
            wall_s,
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
        let summary = serde_json::to_value(&summary).map_err(|e| JobError::Internal(e.into()))?;
        Ok((summary, figures))
    })
    .await;
    let (summary, figures) = match out {
        Ok(out) if !ctx.should_stop() => out,
        Ok(_) | Err(JobError::Stopped) => return Err(JobError::Stopped),
        Err(e) => return Err(e),
    };
    let committed = async {
        let mut tx = env.store.begin_write().await?;
        crate::store::studies::set_result_tx(&mut tx, id, &summary, &figures).await?;
        complete_tx(
            &mut tx,
            job.id,
            worker,
            &json!({ "study_id": id, "runs": total, "runs_computed": total - reused,
                     "runs_reused": reused, "runs_resumed": resumed }),
            Some(&runs_progress(total, total)),
        )
        .await?;
        tx.commit().await.map_err(StoreError::from)?;
        Ok::<(), JobError>(())
    }
    .await;
    match committed {
        // Stored (the folder is not needed any more), or cancelled before
        // the commit (not resumed either).
        Ok(()) | Err(JobError::Stopped) if !env.config.keep_study_runs => {
            remove_folder(&env.config, id)
        }
        _ => {}
    }
    committed.map(|()| Done::Completed)
}

/// The `study_run` job: one run of a study, its record stored once.
pub async fn run_one(
    env: &WorkerEnv,
    worker: &str,
    job: &crate::store::jobs::ClaimedJob,
    ctx: &JobContext,
) -> Result<(), JobError> {
    let payload: StudyRunPayload = super::decode("study run payload", &job.payload)?;
    let (study, plan) = load_plan(env, payload.study_id).await?;
    let (id, run) = (study.id, payload.run);
    let parent = study
        .job
        .id
        .ok_or_else(|| JobError::Internal(anyhow::anyhow!("study {id} has no job")))?;
    let total = plan.runs.len();
    let iterations = plan.settings.iterations as u64;
    let checkpoint = plan
        .checkpoint_path(run)
        .map_err(|e| JobError::Failed(format!("{e:#}")))?;
    let cpu_ctx = ctx.clone();
    let single = run_cpu("study-run", move || {
        let log = |line: &str| tracing::info!("{line}");
        let progress_ctx = cpu_ctx.clone();
        let on_iteration = move |k: usize, cost: f64| {
            progress_ctx.report("iterations", k as u64, Some(iterations), Some(cost));
        };
        let stop_ctx = cpu_ctx.clone();
        let stop = move || stop_ctx.should_stop();
        cpu_ctx.report("iterations", 0, Some(iterations), None);
        execute_run(&plan, run, &BuiltinFactory, &log, &on_iteration, &stop)
            .map_err(|e| JobError::Failed(format!("{e:#}")))
    })
    .await;
    let single = match single {
        Ok(Some(s)) if !ctx.should_stop() => s,
        Ok(_) | Err(JobError::Stopped) => {
            // A cancelled run is not continued: its checkpoint goes.
            if ctx
                .interruption()
                .is_none_or(|r| r == Interruption::Cancelled)
            {
                remove_checkpoint(env, &checkpoint);
            }
            return Err(JobError::Stopped);
        }
        Err(e) => return Err(e),
    };
    let record = serde_json::to_value(&single.record).map_err(internal("run record"))?;
    let mut tx = env.store.begin_write().await?;
    let inserted = insert_run_tx(
        &mut tx,
        id,
        run,
        &record,
        single.resumed,
        Some((job.id, worker)),
    )
    .await?;
    complete_tx(
        &mut tx,
        job.id,
        worker,
        &json!({ "study_id": id, "run": run, "resumed": single.resumed, "stored": inserted,
                 "error": single.record.error }),
        ctx.latest().1.as_ref(),
    )
    .await?;
    let done = count_runs_tx(&mut tx, id).await?;
    let woke = crate::store::jobs::wake_parent_tx(
        &mut tx,
        parent,
        &runs_progress(done, total),
        done >= total,
    )
    .await?;
    tx.commit().await.map_err(StoreError::from)?;
    remove_checkpoint(env, &checkpoint);
    if woke && done >= total {
        env.wake.notify_waiters();
    }
    Ok(())
}

/// Removes a run's checkpoint, and its folders once empty (unless the
/// server keeps study folders).
fn remove_checkpoint(env: &WorkerEnv, path: &std::path::Path) {
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "removing a run checkpoint failed")
        }
    }
    if env.config.keep_study_runs {
        return;
    }
    // Only empty folders go; one still in use by another run stays.
    let mut dir = path.parent();
    for _ in 0..2 {
        match dir {
            Some(d) if std::fs::remove_dir(d).is_ok() => dir = d.parent(),
            _ => break,
        }
    }
}
