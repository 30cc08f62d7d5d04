//! The `train_model` job: train the model a `POST /v1/models` created, then
//! store its parameters and the job's result in one transaction.

use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use serde_json::json;
use uuid::Uuid;

use super::models::{self, MetricsDoc, ModelRequest};
use super::worker::WorkerEnv;
use super::{JobContext, JobError, run_cpu};
use crate::store::jobs::{ClaimedJob, complete_tx};

/// The job's payload.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainPayload {
    pub model_id: Uuid,
}

pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &ClaimedJob,
    ctx: &JobContext,
) -> Result<(), JobError> {
    let payload: TrainPayload = serde_json::from_value(job.payload.clone())
        .map_err(|e| JobError::Internal(anyhow::anyhow!("train_model payload: {e}")))?;
    let model = env.store.get_model(payload.model_id).await?;
    let req: ModelRequest = serde_json::from_value(model.spec.clone())
        .map_err(|e| JobError::Internal(anyhow::anyhow!("model {} spec: {e}", model.id)))?;
    let data = env
        .store
        .load_transitions(model.dataset_id, Some(&req.rollout_ids))
        .await?;
    ctx.report("training", 0, Some(1), None);
    let started = Instant::now();
    let cpu_ctx = ctx.clone();
    let threads = env.config.job_threads();
    let (trained, params) = run_cpu("train", move || {
        if cpu_ctx.should_stop() {
            return Err(JobError::Stopped);
        }
        let stop = cpu_ctx.clone();
        Ok(models::train(&req, &data, threads, &move || {
            stop.should_stop()
        })?)
    })
    .await?;
    if ctx.should_stop() {
        return Err(JobError::Stopped);
    }
    let metrics = MetricsDoc::from_model(&trained, started.elapsed().as_secs_f64());
    ctx.report(
        "training",
        1,
        Some(1),
        metrics.output_nlml.iter().copied().reduce(|a, b| a + b),
    );
    let params_json = serde_json::to_value(&params).map_err(|e| JobError::Internal(e.into()))?;
    let metrics_json = serde_json::to_value(&metrics).map_err(|e| JobError::Internal(e.into()))?;

    let mut tx = env.store.begin_write().await?;
    crate::store::models::set_trained_tx(&mut tx, model.id, &params_json, &metrics_json).await?;
    complete_tx(
        &mut tx,
        job.id,
        worker,
        &json!({ "model_id": model.id, "n": metrics.n, "output_nlml": metrics.output_nlml }),
        ctx.latest().1.as_ref(),
    )
    .await?;
    tx.commit().await.map_err(crate::store::StoreError::from)?;
    env.models.put(model.id, Arc::new(trained));
    Ok(())
}
