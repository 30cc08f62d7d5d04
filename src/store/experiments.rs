//! Experiments: a learning loop on a built-in simulator, its spec, the
//! dataset its rollouts went into, and (when done) the per-iteration report
//! and the plot.

use chrono::{DateTime, Utc};
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::jobs::JobStatus;
use super::{
    JobLink, Page, PageRequest, Store, StoreError, StoreResult, WriteTx, delete_finished_jobs,
    json_col, now_text, opt_uuid_col, parse_uuid, refuse_if_in_use, time_col, uuid_col,
};

#[derive(Debug, Clone, PartialEq)]
pub struct Experiment {
    pub id: Uuid,
    pub spec: serde_json::Value,
    pub dataset_id: Option<Uuid>,
    pub report: Option<serde_json::Value>,
    pub job: JobLink,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
}

fn from_row(row: &AnyRow) -> StoreResult<Experiment> {
    Ok(Experiment {
        id: uuid_col(row, "id")?,
        spec: json_col(row, "spec")?.unwrap_or(serde_json::Value::Null),
        dataset_id: opt_uuid_col(row, "dataset_id")?,
        report: json_col(row, "report")?,
        job: JobLink::from_row(row)?,
        created_at: time_col(row, "created_at")?,
        updated_at: time_col(row, "updated_at")?,
    })
}

/// Inserts an experiment inside an open write transaction.
pub async fn insert_tx(
    tx: &mut WriteTx,
    spec: &serde_json::Value,
    dataset_id: Option<Uuid>,
    job_id: Option<Uuid>,
) -> StoreResult<Uuid> {
    let id = Uuid::now_v7();
    let now = now_text();
    sqlx::query(
        "INSERT INTO experiments (id, spec, dataset_id, job_id, created_at, updated_at)
         VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(id.to_string())
    .bind(serde_json::to_string(spec)?)
    .bind(dataset_id.map(|d| d.to_string()))
    .bind(job_id.map(|j| j.to_string()))
    .bind(&now)
    .bind(&now)
    .execute(&mut **tx)
    .await?;
    Ok(id)
}

/// Stores the finished report and plot (inside the job's commit).
pub async fn set_report_tx(
    tx: &mut WriteTx,
    id: Uuid,
    report: &serde_json::Value,
    plot_svg: Option<&str>,
) -> StoreResult<()> {
    let n = sqlx::query(
        "UPDATE experiments SET report = $1, plot_svg = $2, checkpoint = NULL, updated_at = $3
             WHERE id = $4",
    )
    .bind(serde_json::to_string(report)?)
    .bind(plot_svg)
    .bind(now_text())
    .bind(id.to_string())
    .execute(&mut **tx)
    .await?
    .rows_affected();
    if n == 1 {
        Ok(())
    } else {
        Err(StoreError::not_found("experiment", id))
    }
}

const SELECT: &str =
    "SELECT e.id, e.spec, e.dataset_id, e.report, e.job_id, e.created_at, e.updated_at,
        j.status AS job_status, j.error AS job_error
    FROM experiments e LEFT JOIN jobs j ON j.id = e.job_id";

impl Store {
    /// Experiments, newest first, optionally with one job status.
    pub async fn list_experiments(
        &self,
        status: Option<JobStatus>,
        page: &PageRequest,
    ) -> StoreResult<Page<Experiment>> {
        self.list_by_job_status(SELECT, "e", status, page, from_row, |e| e.id)
            .await
    }

    /// Deletes a finished experiment with its dataset (rollouts, models,
    /// policies) and its job; a conflict while its job is unfinished.
    pub async fn delete_experiment(&self, id: Uuid) -> StoreResult<()> {
        let mut tx = self.begin_write().await?;
        let key = id.to_string();
        let row: Option<(Option<String>, Option<String>)> =
            sqlx::query_as("SELECT dataset_id, job_id FROM experiments WHERE id = $1")
                .bind(&key)
                .fetch_optional(&mut *tx)
                .await?;
        let Some((dataset, job)) = row else {
            return Err(StoreError::not_found("experiment", &key));
        };
        refuse_if_in_use(
            &mut tx,
            &format!("experiment {id}"),
            "j.id IN (SELECT job_id FROM experiments WHERE id = $1)",
            &key,
        )
        .await?;
        sqlx::query("DELETE FROM experiments WHERE id = $1")
            .bind(&key)
            .execute(&mut *tx)
            .await?;
        if let Some(ds) = dataset {
            super::datasets::delete_tx(&mut tx, parse_uuid(&ds)?).await?;
        }
        delete_finished_jobs(&mut tx, &job.into_iter().collect::<Vec<_>>()).await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn get_experiment(&self, id: Uuid) -> StoreResult<Experiment> {
        from_row(
            &super::fetch_by_id(
                self.pool(),
                &format!("{SELECT} WHERE e.id = $1"),
                "experiment",
                id,
            )
            .await?,
        )
    }

    /// Stores the checkpoint of a running experiment (JSON text) if the
    /// job `job_id` is still running and held by `worker`; false if it is
    /// not (a worker whose lease expired must not overwrite its successor's).
    pub async fn save_experiment_checkpoint(
        &self,
        id: Uuid,
        job_id: Uuid,
        worker: &str,
        checkpoint: &str,
    ) -> StoreResult<bool> {
        let mut tx = self.begin_write().await?;
        let n = sqlx::query(
            "UPDATE experiments SET checkpoint = $1, updated_at = $2
             WHERE id = $3 AND job_id = $4 AND EXISTS (
                 SELECT 1 FROM jobs WHERE id = $5 AND status = 'running' AND lease_owner = $6)",
        )
        .bind(checkpoint)
        .bind(now_text())
        .bind(id.to_string())
        .bind(job_id.to_string())
        .bind(job_id.to_string())
        .bind(worker)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(n == 1)
    }

    /// The checkpoint of an experiment in progress, if one was stored.
    pub async fn get_experiment_checkpoint(&self, id: Uuid) -> StoreResult<Option<String>> {
        self.experiment_text(id, "checkpoint").await
    }

    /// The experiment's SVG plot, once it has one.
    pub async fn get_experiment_plot(&self, id: Uuid) -> StoreResult<Option<String>> {
        self.experiment_text(id, "plot_svg").await
    }

    /// One TEXT column of experiment `id` (`None`: not stored yet).
    async fn experiment_text(&self, id: Uuid, column: &'static str) -> StoreResult<Option<String>> {
        let row: Option<Option<String>> =
            sqlx::query_scalar(&format!("SELECT {column} FROM experiments WHERE id = $1"))
                .bind(id.to_string())
                .fetch_optional(self.pool())
                .await?;
        row.ok_or_else(|| StoreError::not_found("experiment", id))
    }
}

/// Links an experiment to the job that runs it.
pub async fn set_job_tx(tx: &mut WriteTx, id: Uuid, job_id: Uuid) -> StoreResult<()> {
    super::set_job_tx(tx, "experiments", id, job_id).await
}

/// The experiment `id` as a write transaction sees it (before its commit, no worker
/// can have claimed its job).
pub async fn get_tx(tx: &mut WriteTx, id: Uuid) -> StoreResult<Experiment> {
    from_row(
        &super::fetch_by_id(
            &mut **tx,
            &format!("{SELECT} WHERE e.id = $1"),
            "experiment",
            id,
        )
        .await?,
    )
}
