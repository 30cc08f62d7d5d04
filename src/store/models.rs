//! Dynamics models. The store keeps a model's request (`spec`) and, once
//! trained or imported, its fitted parameters (`params`) and training
//! `metrics` as JSON documents whose shape the job layer owns; the training
//! data are the dataset's rollouts named in the spec, so a model can always
//! be rebuilt exactly.

use chrono::{DateTime, Utc};
use sqlx::Row;
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::jobs::JobStatus;
use super::{
    JobLink, Page, PageRequest, Store, StoreError, StoreResult, WriteTx, delete_finished_jobs,
    json_col, now_text, refuse_if_in_use, time_col, uuid_col,
};

#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub id: Uuid,
    pub dataset_id: Uuid,
    pub method: String,
    pub spec: serde_json::Value,
    pub params: Option<serde_json::Value>,
    pub metrics: Option<serde_json::Value>,
    /// The training job, with its status and error, if there is a job.
    pub job: JobLink,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
}

impl Model {
    /// `ready` once parameters are stored; otherwise what the job says.
    pub fn status(&self) -> &'static str {
        if self.params.is_some() {
            return "ready";
        }
        match self.job.status {
            Some(JobStatus::Queued) | Some(JobStatus::Running) | None => "training",
            Some(JobStatus::Succeeded) => "ready",
            Some(JobStatus::Failed) => "failed",
            Some(JobStatus::Cancelled) => "cancelled",
        }
    }
}

fn from_row(row: &AnyRow) -> StoreResult<Model> {
    Ok(Model {
        id: uuid_col(row, "id")?,
        dataset_id: uuid_col(row, "dataset_id")?,
        method: row.try_get("method")?,
        spec: json_col(row, "spec")?.unwrap_or(serde_json::Value::Null),
        params: json_col(row, "params")?,
        metrics: json_col(row, "metrics")?,
        job: JobLink::from_row(row)?,
        created_at: time_col(row, "created_at")?,
        updated_at: time_col(row, "updated_at")?,
    })
}

/// Inserts a model inside an open write transaction.
pub async fn insert_tx(
    tx: &mut WriteTx,
    dataset_id: Uuid,
    method: &str,
    spec: &serde_json::Value,
    params: Option<&serde_json::Value>,
    metrics: Option<&serde_json::Value>,
    job_id: Option<Uuid>,
) -> StoreResult<Uuid> {
    let id = Uuid::now_v7();
    let now = now_text();
    sqlx::query(
        "INSERT INTO models (id, dataset_id, method, spec, params, metrics, job_id, created_at, updated_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(id.to_string())
    .bind(dataset_id.to_string())
    .bind(method)
    .bind(serde_json::to_string(spec)?)
    .bind(params.map(serde_json::to_string).transpose()?)
    .bind(metrics.map(serde_json::to_string).transpose()?)
    .bind(job_id.map(|j| j.to_string()))
    .bind(&now)
    .bind(&now)
    .execute(&mut **tx)
    .await?;
    Ok(id)
}

/// Stores a trained model's parameters and metrics (inside the job's commit).
pub async fn set_trained_tx(
    tx: &mut WriteTx,
    id: Uuid,
    params: &serde_json::Value,
    metrics: &serde_json::Value,
) -> StoreResult<()> {
    let n =
        sqlx::query("UPDATE models SET params = $1, metrics = $2, updated_at = $3 WHERE id = $4")
            .bind(serde_json::to_string(params)?)
            .bind(serde_json::to_string(metrics)?)
            .bind(now_text())
            .bind(id.to_string())
            .execute(&mut **tx)
            .await?
            .rows_affected();
    if n == 1 {
        Ok(())
    } else {
        Err(StoreError::not_found("model", id))
    }
}

/// Links a model to the job that trains it.
pub async fn set_job_tx(tx: &mut WriteTx, id: Uuid, job_id: Uuid) -> StoreResult<()> {
    super::set_job_tx(tx, "models", id, job_id).await
}

const SELECT: &str = "SELECT m.*, j.status AS job_status, j.error AS job_error
    FROM models m LEFT JOIN jobs j ON j.id = m.job_id";

impl Store {
    pub async fn get_model(&self, id: Uuid) -> StoreResult<Model> {
        from_row(
            &super::fetch_by_id(
                self.pool(),
                &format!("{SELECT} WHERE m.id = $1"),
                "model",
                id,
            )
            .await?,
        )
    }

    /// Models, newest first, optionally of one dataset and one method.
    pub async fn list_models(
        &self,
        dataset_id: Option<Uuid>,
        method: Option<&str>,
        page: &PageRequest,
    ) -> StoreResult<Page<Model>> {
        let rows = sqlx::query(&format!(
            "{SELECT} WHERE ($1 IS NULL OR m.dataset_id = $1) AND ($2 IS NULL OR m.method = $2)
                AND ($3 IS NULL OR m.id < $3) ORDER BY m.id DESC LIMIT $4"
        ))
        .bind(dataset_id.map(|d| d.to_string()))
        .bind(method)
        .bind(page.before())
        .bind(page.fetch())
        .fetch_all(self.pool())
        .await?;
        let items = rows.iter().map(from_row).collect::<StoreResult<_>>()?;
        Ok(Page::of(items, page, |m: &Model| m.id))
    }

    /// Deletes a model with its policies and the finished jobs that trained
    /// and optimised them; a conflict while an unfinished job uses it.
    pub async fn delete_model(&self, id: Uuid) -> StoreResult<()> {
        let mut tx = self.begin_write().await?;
        let key = id.to_string();
        let exists: Option<String> = sqlx::query_scalar("SELECT id FROM models WHERE id = $1")
            .bind(&key)
            .fetch_optional(&mut *tx)
            .await?;
        if exists.is_none() {
            return Err(StoreError::not_found("model", &key));
        }
        refuse_if_in_use(
            &mut tx,
            &format!("model {id}"),
            "j.id IN (SELECT job_id FROM models WHERE id = $1)
             OR j.payload LIKE '%' || $1 || '%'",
            &key,
        )
        .await?;
        let jobs: Vec<String> = sqlx::query_scalar(
            "SELECT job_id FROM models WHERE id = $1 AND job_id IS NOT NULL
             UNION SELECT job_id FROM policies WHERE model_id = $1 AND job_id IS NOT NULL",
        )
        .bind(&key)
        .fetch_all(&mut *tx)
        .await?;
        for sql in [
            "DELETE FROM policies WHERE model_id = $1",
            "DELETE FROM models WHERE id = $1",
        ] {
            sqlx::query(sql).bind(&key).execute(&mut *tx).await?;
        }
        delete_finished_jobs(&mut tx, &jobs).await?;
        tx.commit().await?;
        Ok(())
    }
}

/// The model `id` as a write transaction sees it (before its commit, no worker
/// can have claimed its job).
pub async fn get_tx(tx: &mut WriteTx, id: Uuid) -> StoreResult<Model> {
    from_row(
        &super::fetch_by_id(&mut **tx, &format!("{SELECT} WHERE m.id = $1"), "model", id).await?,
    )
}
