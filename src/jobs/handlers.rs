//! Dispatch from a claimed job to the code of its kind.

use super::worker::WorkerEnv;
use super::{JobContext, JobError, JobKind};
use crate::store::jobs::ClaimedJob;

/// Runs one claimed job to its commit. `Ok` means the result and the
/// succeeded status are committed.
pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &ClaimedJob,
    ctx: &JobContext,
) -> Result<(), JobError> {
    match JobKind::parse(&job.kind) {
        Some(JobKind::TrainModel) => super::train::run(env, worker, job, ctx).await,
        Some(JobKind::OptimizePolicy) => super::policies::run(env, worker, job, ctx).await,
        Some(JobKind::Experiment) => super::experiments::run(env, worker, job, ctx).await,
        Some(JobKind::Study) => super::studies::run(env, worker, job, ctx).await,
        None => Err(JobError::Failed(format!("unknown job kind {:?}", job.kind))),
    }
}
