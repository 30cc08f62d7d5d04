//! Studies: the spec, the job that runs them, and (when done) the summary
//! (`summary.json`) and the SVG figures, stored in the job's commit.

use chrono::{DateTime, Utc};
use sqlx::Row;
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::jobs::JobStatus;
use super::{
    Backend, JobLink, Page, PageRequest, Store, StoreError, StoreResult, WriteTx,
    delete_finished_jobs, json_col, now_text, refuse_if_in_use, time_col, uuid_col,
};

#[derive(Debug, Clone, PartialEq)]
pub struct Study {
    pub id: Uuid,
    pub spec: serde_json::Value,
    pub summary: Option<serde_json::Value>,
    /// Names of the stored figures (e.g. `cost_to_go.svg`), sorted.
    pub figures: Vec<String>,
    pub job: JobLink,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
}

fn from_row(row: &AnyRow) -> StoreResult<Study> {
    let figures: Option<String> = row.try_get("figures")?;
    let mut figures: Vec<String> = figures
        .map(|f| f.split('\n').map(str::to_string).collect())
        .unwrap_or_default();
    figures.sort();
    Ok(Study {
        id: uuid_col(row, "id")?,
        spec: json_col(row, "spec")?.unwrap_or(serde_json::Value::Null),
        summary: json_col(row, "summary")?,
        figures,
        job: JobLink::from_row(row)?,
        created_at: time_col(row, "created_at")?,
        updated_at: time_col(row, "updated_at")?,
    })
}

/// Inserts a study inside an open write transaction.
pub async fn insert_tx(tx: &mut WriteTx, spec: &serde_json::Value) -> StoreResult<Uuid> {
    let id = Uuid::now_v7();
    let now = now_text();
    sqlx::query("INSERT INTO studies (id, spec, created_at, updated_at) VALUES ($1, $2, $3, $4)")
        .bind(id.to_string())
        .bind(serde_json::to_string(spec)?)
        .bind(&now)
        .bind(&now)
        .execute(&mut **tx)
        .await?;
    Ok(id)
}

/// Links a study to the job that runs it.
pub async fn set_job_tx(tx: &mut WriteTx, id: Uuid, job_id: Uuid) -> StoreResult<()> {
    super::set_job_tx(tx, "studies", id, job_id).await
}

/// Stores the finished summary and figures (inside the job's commit),
/// replacing figures of an earlier attempt.
pub async fn set_result_tx(
    tx: &mut WriteTx,
    id: Uuid,
    summary: &serde_json::Value,
    figures: &[(String, String)],
) -> StoreResult<()> {
    let n = sqlx::query("UPDATE studies SET summary = $1, updated_at = $2 WHERE id = $3")
        .bind(serde_json::to_string(summary)?)
        .bind(now_text())
        .bind(id.to_string())
        .execute(&mut **tx)
        .await?
        .rows_affected();
    if n != 1 {
        return Err(StoreError::not_found("study", id));
    }
    sqlx::query("DELETE FROM study_figures WHERE study_id = $1")
        .bind(id.to_string())
        .execute(&mut **tx)
        .await?;
    for (name, svg) in figures {
        sqlx::query("INSERT INTO study_figures (study_id, name, svg) VALUES ($1, $2, $3)")
            .bind(id.to_string())
            .bind(name)
            .bind(svg)
            .execute(&mut **tx)
            .await?;
    }
    Ok(())
}

/// Stores run `run`'s record (the transaction that completes its job);
/// false, storing nothing, if the run is already stored (a re-executed
/// run is never counted twice).
pub async fn insert_run_tx(
    tx: &mut WriteTx,
    study: Uuid,
    run: usize,
    record: &serde_json::Value,
    resumed: bool,
    job: Option<(Uuid, &str)>,
) -> StoreResult<bool> {
    let n = sqlx::query(
        "INSERT INTO study_runs (study_id, run, record, resumed, job_id, worker, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (study_id, run) DO NOTHING",
    )
    .bind(study.to_string())
    .bind(run as i64)
    .bind(serde_json::to_string(record)?)
    .bind(i64::from(resumed))
    .bind(job.map(|(id, _)| id.to_string()))
    .bind(job.map(|(_, w)| w))
    .bind(now_text())
    .execute(&mut **tx)
    .await?
    .rows_affected();
    Ok(n == 1)
}

/// The stored runs of a study: (run index, resumed) in plan order.
pub async fn stored_runs_tx(tx: &mut WriteTx, study: Uuid) -> StoreResult<Vec<(usize, bool)>> {
    let rows: Vec<(i64, i64)> =
        sqlx::query_as("SELECT run, resumed FROM study_runs WHERE study_id = $1 ORDER BY run")
            .bind(study.to_string())
            .fetch_all(&mut **tx)
            .await?;
    Ok(rows
        .into_iter()
        .map(|(r, x)| (r as usize, x != 0))
        .collect())
}

/// How many runs of a study are stored, in the transaction that stores one.
pub async fn count_runs_tx(tx: &mut WriteTx, study: Uuid) -> StoreResult<usize> {
    let (n,): (i64,) = sqlx::query_as("SELECT COUNT(*) FROM study_runs WHERE study_id = $1")
        .bind(study.to_string())
        .fetch_one(&mut **tx)
        .await?;
    Ok(n as usize)
}

/// A stored run of a study, for the study's final step.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredRun {
    pub run: usize,
    pub record: serde_json::Value,
    pub resumed: bool,
    /// Imported from a run folder (no job of its own produced it).
    pub imported: bool,
}

/// The studies with their job's status and their figures' names (one a
/// line: the aggregate is the backend's).
fn select(backend: Backend) -> String {
    format!(
        "SELECT s.id, s.spec, s.summary, s.job_id, s.created_at, s.updated_at,
            j.status AS job_status, j.error AS job_error,
            (SELECT {} FROM study_figures f WHERE f.study_id = s.id) AS figures
        FROM studies s LEFT JOIN jobs j ON j.id = s.job_id",
        backend.lines_agg("f.name")
    )
}

impl Store {
    pub async fn get_study(&self, id: Uuid) -> StoreResult<Study> {
        from_row(
            &super::fetch_by_id(
                self.pool(),
                &format!("{} WHERE s.id = $1", select(self.backend())),
                "study",
                id,
            )
            .await?,
        )
    }

    /// Studies, newest first, optionally with one job status.
    pub async fn list_studies(
        &self,
        status: Option<JobStatus>,
        page: &PageRequest,
    ) -> StoreResult<Page<Study>> {
        let select = select(self.backend());
        self.list_by_job_status(&select, "s", status, page, from_row, |s| s.id)
            .await
    }

    /// Deletes a finished study with its figures, runs and job (its runs'
    /// jobs go with it); a conflict while its job or a run's is unfinished. (Its run folder is the job layer's.)
    pub async fn delete_study(&self, id: Uuid) -> StoreResult<()> {
        let mut tx = self.begin_write().await?;
        let key = id.to_string();
        let job: Option<Option<String>> =
            sqlx::query_scalar("SELECT job_id FROM studies WHERE id = $1")
                .bind(&key)
                .fetch_optional(&mut *tx)
                .await?;
        let Some(job) = job else {
            return Err(StoreError::not_found("study", &key));
        };
        refuse_if_in_use(
            &mut tx,
            &format!("study {id}"),
            "j.id IN (SELECT job_id FROM studies WHERE id = $1)
             OR j.parent_id IN (SELECT job_id FROM studies WHERE id = $1)",
            &key,
        )
        .await?;
        for sql in [
            "DELETE FROM study_figures WHERE study_id = $1",
            "DELETE FROM study_runs WHERE study_id = $1",
            "DELETE FROM studies WHERE id = $1",
        ] {
            sqlx::query(sql).bind(&key).execute(&mut *tx).await?;
        }
        delete_finished_jobs(&mut tx, &job.into_iter().collect::<Vec<_>>()).await?;
        tx.commit().await?;
        Ok(())
    }

    /// How many runs of a study are stored (a read, no write lock).
    pub async fn study_run_count(&self, id: Uuid) -> StoreResult<usize> {
        let (n,): (i64,) = sqlx::query_as("SELECT COUNT(*) FROM study_runs WHERE study_id = $1")
            .bind(id.to_string())
            .fetch_one(self.pool())
            .await?;
        Ok(n as usize)
    }

    /// Every stored run of a study, in plan order.
    pub async fn study_runs(&self, id: Uuid) -> StoreResult<Vec<StoredRun>> {
        let rows = sqlx::query(
            "SELECT run, record, resumed, CASE WHEN job_id IS NULL THEN 1 ELSE 0 END AS imported FROM study_runs
             WHERE study_id = $1 ORDER BY run",
        )
        .bind(id.to_string())
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|r| {
                Ok(StoredRun {
                    run: r.try_get::<i64, _>("run")? as usize,
                    record: json_col(r, "record")?.unwrap_or(serde_json::Value::Null),
                    resumed: r.try_get::<i64, _>("resumed")? != 0,
                    imported: r.try_get::<i64, _>("imported")? != 0,
                })
            })
            .collect()
    }

    /// One stored figure of a study (`None` if the study has no such figure
    /// yet); errors if the study does not exist.
    pub async fn get_study_figure(&self, id: Uuid, name: &str) -> StoreResult<Option<String>> {
        let svg: Option<String> =
            sqlx::query_scalar("SELECT svg FROM study_figures WHERE study_id = $1 AND name = $2")
                .bind(id.to_string())
                .bind(name)
                .fetch_optional(self.pool())
                .await?;
        if svg.is_none() {
            // Tell an unknown study from an unfinished one.
            self.get_study(id).await?;
        }
        Ok(svg)
    }
}

/// The study `id` as a write transaction sees it (before its commit, no worker
/// can have claimed its job).
pub async fn get_tx(tx: &mut WriteTx, id: Uuid) -> StoreResult<Study> {
    let sql = format!("{} WHERE s.id = $1", select(tx.backend()));
    from_row(&super::fetch_by_id(&mut **tx, &sql, "study", id).await?)
}
