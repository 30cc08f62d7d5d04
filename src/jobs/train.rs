//! The `train_model` job: train the model a `POST /v1/models` created, then
//! store its parameters and the job's result in one transaction.

use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use serde_json::json;
use uuid::Uuid;

use super::env::WorkerEnv;
use super::models::{self, MetricsDoc, ModelRequest};
use super::{JobContext, JobError, run_cpu};
use crate::core::dynamics::training::TrainWatch;
use crate::store::jobs::{ClaimedJob, complete_tx};

/// The job's payload.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainPayload {
    pub model_id: Uuid,
}

/// Copies the training's step count into the job's progress every
/// `every` until aborted.
async fn report_training(watch: TrainWatch, ctx: JobContext, every: std::time::Duration) {
    let every = every.max(std::time::Duration::from_millis(10));
    let mut last = None;
    loop {
        tokio::time::sleep(every).await;
        let (done, planned) = watch.progress();
        if planned > 0 && last != Some(done) {
            ctx.report("training", done, Some(planned), None);
            last = Some(done);
        }
    }
}

pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &ClaimedJob,
    ctx: &JobContext,
) -> Result<(), JobError> {
    let payload: TrainPayload = super::decode("train_model payload", &job.payload)?;
    let model = env.store.get_model(payload.model_id).await?;
    let req: ModelRequest = super::decode(&format!("model {} spec", model.id), &model.spec)?;
    let data = env
        .store
        .load_transitions(model.dataset_id, Some(&req.rollout_ids))
        .await?;
    ctx.report("training", 0, None, None);
    let started = Instant::now();
    // The numerics watch the job's stop flag after every objective
    // evaluation and count their optimiser steps; a reporter copies the
    // count into the job's progress while they run.
    let watch = TrainWatch::with_cancel(ctx.stop_flag());
    let reporter = tokio::spawn(report_training(
        watch.clone(),
        ctx.clone(),
        env.config.progress_interval(),
    ));
    let cpu_ctx = ctx.clone();
    let threads = env.config.job_threads();
    let cpu_watch = watch.clone();
    let trained = run_cpu("train", move || {
        if cpu_ctx.should_stop() {
            return Err(JobError::Stopped);
        }
        Ok(models::train(&req, &data, threads, &cpu_watch)?)
    })
    .await;
    reporter.abort();
    let (trained, params) = trained?;
    if ctx.should_stop() {
        return Err(JobError::Stopped);
    }
    let metrics = MetricsDoc::from_model(&trained, started.elapsed().as_secs_f64());
    let (_, planned) = watch.progress();
    ctx.report(
        "training",
        planned,
        Some(planned),
        metrics
            .training
            .output_nlml
            .iter()
            .copied()
            .reduce(|a, b| a + b),
    );
    let params_json = serde_json::to_value(&params).map_err(|e| JobError::Internal(e.into()))?;
    let metrics_json = serde_json::to_value(&metrics).map_err(|e| JobError::Internal(e.into()))?;

    let mut tx = env.store.begin_write().await?;
    crate::store::models::set_trained_tx(&mut tx, model.id, &params_json, &metrics_json).await?;
    complete_tx(
        &mut tx,
        job.id,
        worker,
        &json!({ "model_id": model.id, "n": metrics.training.n, "output_nlml": metrics.training.output_nlml }),
        ctx.latest().1.as_ref(),
    )
    .await?;
    tx.commit().await.map_err(crate::store::StoreError::from)?;
    env.models.put(model.id, Arc::new(trained));
    Ok(())
}
