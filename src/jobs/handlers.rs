//! Dispatch from a claimed job to the code of its kind.

use super::worker::WorkerEnv;
use super::{Done, JobContext, JobError, JobKind};
use crate::store::jobs::ClaimedJob;

/// Runs one claimed job to its commit (see [`Done`]).
pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &ClaimedJob,
    ctx: &JobContext,
) -> Result<Done, JobError> {
    let completed = |r: Result<(), JobError>| r.map(|()| Done::Completed);
    match JobKind::parse(&job.kind) {
        Some(JobKind::TrainModel) => completed(super::train::run(env, worker, job, ctx).await),
        Some(JobKind::OptimizePolicy) => {
            completed(super::policies::run(env, worker, job, ctx).await)
        }
        Some(JobKind::Experiment) => {
            completed(super::experiments::run(env, worker, job, ctx).await)
        }
        Some(JobKind::Study) => super::studies::run(env, worker, job, ctx).await,
        Some(JobKind::StudyRun) => completed(super::studies::run_one(env, worker, job, ctx).await),
        None => Err(JobError::Failed(format!("unknown job kind {:?}", job.kind))),
    }
}
