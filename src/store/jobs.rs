//! The job queue table (DESIGN.md "Jobs").
//!
//! A job is `queued → running → succeeded | failed | cancelled`. A worker
//! claims the oldest queued job with one `UPDATE … WHERE id = (SELECT …)
//! RETURNING …`, and from then on every write it makes is guarded by
//! `status = 'running' AND lease_owner = ?`: a worker whose lease expired and
//! whose job was requeued (and perhaps claimed by another) can no longer
//! touch it. The result and the status are committed in the same transaction
//! as the rows the job produced (see [`complete_tx`]).
//!
//! A job can have children (a study's runs, `parent_id`): it enqueues them
//! and parks ([`wait_for_children_tx`]: still `running`, but with no lease,
//! so no worker holds it and the reaper leaves it alone); the commit that
//! finishes the last child puts it back in the queue ([`wake_parent_tx`])
//! for its final step. Cancelling a job cancels its children; a child that
//! fails fails its parent and cancels its siblings.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::Row;
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::{
    Backend, Page, PageRequest, Store, StoreError, StoreResult, WriteTx, json_col, now_ms,
    now_text, opt_uuid_col, parse_opt_time, parse_uuid, time_col, uuid_col,
};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == s)
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

/// Which jobs a list holds by their parent ([`Store::list_jobs`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Parent {
    /// Every job.
    #[default]
    Any,
    /// Only jobs that are no other job's part (a study's job, not its runs).
    None,
    /// Only the parts of this job.
    Of(Uuid),
}

/// How far a running job has come.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Progress {
    /// What it is doing, e.g. "training", "optimising", "rollout".
    pub stage: String,
    /// Steps done in this stage.
    pub step: u64,
    /// Steps this stage has, if known.
    pub of: Option<u64>,
    /// The latest objective value, if any.
    pub value: Option<f64>,
}

/// A job as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    pub id: Uuid,
    pub kind: String,
    pub status: JobStatus,
    pub payload: serde_json::Value,
    pub result: Option<serde_json::Value>,
    pub error: Option<String>,
    pub progress: Option<Progress>,
    pub attempts: u32,
    pub max_attempts: u32,
    pub cancel_requested: bool,
    /// The worker holding the lease while the job runs (`host/pid.pool/wN`).
    pub lease_owner: Option<String>,
    /// The worker that claimed the latest attempt, kept after the job ends.
    pub worker: Option<String>,
    /// The job this one is a part of (a study's job, for its runs).
    pub parent_id: Option<Uuid>,
    pub created_at: DateTime<Utc>,
    pub started_at: Option<DateTime<Utc>>,
    pub finished_at: Option<DateTime<Utc>>,
    pub updated_at: DateTime<Utc>,
}

/// What a worker gets when it claims a job.
#[derive(Debug, Clone, PartialEq)]
pub struct ClaimedJob {
    pub id: Uuid,
    pub kind: String,
    pub payload: serde_json::Value,
    /// 1 on the first run, higher after requeues.
    pub attempt: u32,
}

/// What a heartbeat learnt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heartbeat {
    /// The lease was extended.
    Held { cancel_requested: bool },
    /// The job is no longer ours (requeued after lease expiry, or finished).
    Lost,
}

/// Jobs whose leases had expired, as handled by [`Store::requeue_expired`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Requeued {
    pub requeued: Vec<Uuid>,
    pub failed: Vec<Uuid>,
}

fn from_row(row: &AnyRow) -> StoreResult<Job> {
    let status: String = row.try_get("status")?;
    Ok(Job {
        id: uuid_col(row, "id")?,
        kind: row.try_get("kind")?,
        status: JobStatus::parse(&status)
            .ok_or_else(|| StoreError::Corrupt(format!("job status {status:?}")))?,
        payload: json_col(row, "payload")?.unwrap_or(serde_json::Value::Null),
        result: json_col(row, "result")?,
        error: row.try_get("error")?,
        progress: json_col(row, "progress")?
            .map(serde_json::from_value)
            .transpose()?,
        attempts: row.try_get::<i64, _>("attempts")? as u32,
        max_attempts: row.try_get::<i64, _>("max_attempts")? as u32,
        cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
        lease_owner: row.try_get("lease_owner")?,
        worker: row.try_get("worker")?,
        parent_id: opt_uuid_col(row, "parent_id")?,
        created_at: time_col(row, "created_at")?,
        started_at: parse_opt_time(row.try_get("started_at")?)?,
        finished_at: parse_opt_time(row.try_get("finished_at")?)?,
        updated_at: time_col(row, "updated_at")?,
    })
}

/// The PostgreSQL channel on which a commit that makes a job claimable
/// (an enqueue, a parent woken for its final step, a release, a requeue
/// of an expired lease) notifies idle workers ([`QueueListener`]).
pub const JOBS_CHANNEL: &str = "pilcod_jobs";

/// Queues a notification on [`JOBS_CHANNEL`] in `tx` (PostgreSQL sends it
/// when `tx` commits, and only then; several in one transaction are one).
/// Nothing on SQLite, whose workers poll the file (and are woken in
/// process by the API that enqueued).
pub(crate) async fn notify_queued_tx(tx: &mut WriteTx) -> StoreResult<()> {
    if tx.backend() == Backend::Postgres {
        sqlx::query("SELECT 1 FROM (SELECT pg_notify($1, '')) AS n")
            .bind(JOBS_CHANNEL)
            .execute(&mut **tx)
            .await?;
    }
    Ok(())
}

/// A PostgreSQL connection of its own (sqlx's `PgListener`: the `Any`
/// pool cannot `LISTEN`) listening on [`JOBS_CHANNEL`].
#[derive(Debug)]
pub struct QueueListener(sqlx::postgres::PgListener);

impl QueueListener {
    /// Waits for the next notification. A lost connection is reopened
    /// (notifications sent meanwhile are lost: the workers' poll finds
    /// their jobs); an error means it could not be.
    pub async fn recv(&mut self) -> StoreResult<()> {
        self.0.recv().await?;
        Ok(())
    }
}

/// Enqueues a job inside an open write transaction (so that a resource and
/// the job that fills it are created together).
pub async fn enqueue_tx(
    tx: &mut WriteTx,
    kind: &str,
    payload: &serde_json::Value,
    max_attempts: u32,
) -> StoreResult<Uuid> {
    enqueue_child_tx(tx, kind, payload, max_attempts, None).await
}

/// [`enqueue_tx`] for a part of job `parent` (`None`: a job of its own).
pub async fn enqueue_child_tx(
    tx: &mut WriteTx,
    kind: &str,
    payload: &serde_json::Value,
    max_attempts: u32,
    parent: Option<Uuid>,
) -> StoreResult<Uuid> {
    let id = Uuid::now_v7();
    let now = now_text();
    sqlx::query(
        "INSERT INTO jobs (id, kind, status, payload, max_attempts, parent_id, created_at, updated_at)
         VALUES ($1, $2, 'queued', $3, $4, $5, $6, $7)",
    )
    .bind(id.to_string())
    .bind(kind)
    .bind(serde_json::to_string(payload)?)
    .bind(max_attempts.max(1) as i64)
    .bind(parent.map(|p| p.to_string()))
    .bind(&now)
    .bind(&now)
    .execute(&mut **tx)
    .await?;
    notify_queued_tx(tx).await?;
    Ok(id)
}

/// A child job as its parent sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Child {
    pub id: Uuid,
    pub status: JobStatus,
    pub payload: serde_json::Value,
}

/// The children of job `id`, oldest first.
pub async fn children_tx(tx: &mut WriteTx, id: Uuid) -> StoreResult<Vec<Child>> {
    let rows: Vec<(String, String, String)> =
        sqlx::query_as("SELECT id, status, payload FROM jobs WHERE parent_id = $1 ORDER BY rowid")
            .bind(id.to_string())
            .fetch_all(&mut **tx)
            .await?;
    rows.into_iter()
        .map(|(id, status, payload)| {
            Ok(Child {
                id: parse_uuid(&id)?,
                status: JobStatus::parse(&status)
                    .ok_or_else(|| StoreError::Corrupt(format!("job status {status:?}")))?,
                payload: serde_json::from_str(&payload)?,
            })
        })
        .collect()
}

/// Parks held job `id` until its children have finished: it stays
/// `running` (its progress set to `progress`) but gives up its lease, so no
/// worker holds it and the reaper does not requeue it; [`wake_parent_tx`]
/// queues it again. Fails like [`complete_tx`] if the worker no longer
/// holds it or a cancellation came first.
pub async fn wait_for_children_tx(
    tx: &mut WriteTx,
    id: Uuid,
    worker: &str,
    progress: &Progress,
) -> StoreResult<()> {
    let query = sqlx::query(
        "UPDATE jobs SET lease_owner = NULL, lease_expires_at_ms = NULL, progress = $1, updated_at = $2
         WHERE id = $3 AND status = 'running' AND lease_owner = $4 AND cancel_requested = 0",
    )
    .bind(serde_json::to_string(progress)?)
    .bind(now_text())
    .bind(id.to_string())
    .bind(worker);
    held_write(tx, query, id, worker).await
}

/// Records the progress of parked job `id` (e.g. its children finished so
/// far) and, if `wake`, queues it again for its final step; returns whether
/// it was parked (false: it ended meanwhile, e.g. cancelled). The attempt
/// it parked in is not counted twice.
pub async fn wake_parent_tx(
    tx: &mut WriteTx,
    id: Uuid,
    progress: &Progress,
    wake: bool,
) -> StoreResult<bool> {
    let n = sqlx::query(
        "UPDATE jobs SET progress = $1, updated_at = $2,
                status = CASE WHEN $3 THEN 'queued' ELSE status END,
                attempts = CASE WHEN $3 THEN CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END ELSE attempts END
         WHERE id = $4 AND status = 'running' AND lease_owner IS NULL AND cancel_requested = 0",
    )
    .bind(serde_json::to_string(progress)?)
    .bind(now_text())
    .bind(wake)
    .bind(id.to_string())
    .execute(&mut **tx)
    .await?
    .rows_affected();
    if n == 1 && wake {
        notify_queued_tx(tx).await?;
    }
    Ok(n == 1)
}

/// Cancels the unfinished children of job `id`: queued ones at once,
/// running ones by raising the flag their workers check.
async fn cancel_children_tx(tx: &mut WriteTx, id: Uuid, reason: &str) -> StoreResult<()> {
    let now = now_text();
    sqlx::query(
        "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, error = $1,
                finished_at = $2, updated_at = $2
         WHERE parent_id = $3 AND status = 'queued'",
    )
    .bind(reason)
    .bind(&now)
    .bind(id.to_string())
    .execute(&mut **tx)
    .await?;
    sqlx::query(
        "UPDATE jobs SET cancel_requested = 1, updated_at = $1
         WHERE parent_id = $2 AND status = 'running'",
    )
    .bind(&now)
    .bind(id.to_string())
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// A child that failed fails its parent (if unfinished) with `error`, and
/// the parent's other children are cancelled.
async fn fail_parent_tx(tx: &mut WriteTx, child: Uuid, error: &str) -> StoreResult<()> {
    let now = now_text();
    let parent: Option<String> = sqlx::query_scalar(
        "UPDATE jobs SET status = 'failed', error = $1, finished_at = $2, updated_at = $2,
                lease_owner = NULL, lease_expires_at_ms = NULL
         WHERE id = (SELECT parent_id FROM jobs WHERE id = $3) AND status IN ('queued', 'running')
         RETURNING id",
    )
    .bind(format!("part {child} failed: {error}"))
    .bind(&now)
    .bind(child.to_string())
    .fetch_optional(&mut **tx)
    .await?;
    if let Some(parent) = parent {
        cancel_children_tx(
            tx,
            parse_uuid(&parent)?,
            "cancelled: another part of its job failed",
        )
        .await?;
    }
    Ok(())
}

/// Marks a job succeeded with its result, inside the transaction that also
/// writes what the job produced. Fails with `Conflict` (and the caller rolls
/// back) if the worker no longer holds the job, and with `CancelRequested`
/// if a cancellation was accepted before this commit: a job whose cancel was
/// answered 200 never ends `succeeded` (the cancel and this commit both take
/// the write lock, so one of them comes first).
pub async fn complete_tx(
    tx: &mut WriteTx,
    id: Uuid,
    worker: &str,
    result: &serde_json::Value,
    progress: Option<&Progress>,
) -> StoreResult<()> {
    let now = now_text();
    let query = sqlx::query(
        "UPDATE jobs SET status = 'succeeded', result = $1, progress = COALESCE($2, progress), error = NULL,
                finished_at = $3, updated_at = $4,
                lease_owner = NULL, lease_expires_at_ms = NULL
         WHERE id = $5 AND status = 'running' AND lease_owner = $6 AND cancel_requested = 0",
    )
    .bind(serde_json::to_string(result)?)
    .bind(progress.map(serde_json::to_string).transpose()?)
    .bind(&now)
    .bind(&now)
    .bind(id.to_string())
    .bind(worker);
    held_write(tx, query, id, worker).await
}

/// Runs a write guarded by `worker`'s lease on job `id` (a `WHERE` that
/// matches the job only while the worker holds it, no cancellation asked);
/// if it matched no row, the error says why.
async fn held_write<'q>(
    tx: &mut WriteTx,
    query: sqlx::query::Query<'q, sqlx::Any, sqlx::any::AnyArguments<'q>>,
    id: Uuid,
    worker: &str,
) -> StoreResult<()> {
    if query.execute(&mut **tx).await?.rows_affected() == 1 {
        return Ok(());
    }
    Err(why_not_held(tx, id, worker).await)
}

/// Why a guarded write to job `id` by `worker` matched no row:
/// `CancelRequested` if the worker still holds it but a cancellation was
/// accepted, else `Conflict` (its lease expired and it was requeued, or it
/// ended).
async fn why_not_held(tx: &mut WriteTx, id: Uuid, worker: &str) -> StoreError {
    let cancelled: Result<Option<i64>, sqlx::Error> = sqlx::query_scalar(
        "SELECT cancel_requested FROM jobs WHERE id = $1 AND status = 'running' AND lease_owner = $2",
    )
    .bind(id.to_string())
    .bind(worker)
    .fetch_optional(&mut **tx)
    .await;
    match cancelled {
        Ok(Some(1)) => StoreError::CancelRequested(id),
        Ok(_) => StoreError::Conflict(format!("job {id} is no longer held by {worker}")),
        Err(e) => e.into(),
    }
}

impl Store {
    /// Enqueues one job on its own.
    pub async fn enqueue_job(
        &self,
        kind: &str,
        payload: &serde_json::Value,
        max_attempts: u32,
    ) -> StoreResult<Uuid> {
        let mut tx = self.begin_write().await?;
        let id = enqueue_tx(&mut tx, kind, payload, max_attempts).await?;
        tx.commit().await?;
        Ok(id)
    }

    /// Claims the oldest queued job for `worker` with a lease of `lease_ms`:
    /// one statement, so two workers can never claim the same job.
    ///
    /// SQLite: a read first, so an empty queue costs no write transaction,
    /// then the `UPDATE … RETURNING` in a write transaction (the file's
    /// one writer at a time). PostgreSQL: the one statement alone, on its
    /// own (autocommit, one round trip), without [`super::PG_WRITE_LOCK`]:
    /// its subquery locks the oldest queued row it can (`FOR UPDATE SKIP
    /// LOCKED`: a row another claim or a cancellation holds is skipped,
    /// not waited for, and a row changed since the statement's snapshot is
    /// re-checked against `status = 'queued'` once locked), so concurrent
    /// claims from any number of connections each get a different job; on
    /// an empty queue it locks and writes nothing.
    pub async fn claim_next_job(
        &self,
        worker: &str,
        lease_ms: i64,
    ) -> StoreResult<Option<ClaimedJob>> {
        let claim = format!(
            "UPDATE jobs SET status = 'running', attempts = attempts + 1, lease_owner = $1,
                    worker = $1, lease_expires_at_ms = $2, started_at = COALESCE(started_at, $3),
                    updated_at = $3
             WHERE id = (SELECT id FROM jobs WHERE status = 'queued' ORDER BY rowid LIMIT 1{})
                AND status = 'queued'
             RETURNING id, kind, payload, attempts",
            self.backend().claim_lock()
        );
        let now = now_text();
        let query = sqlx::query(&claim)
            .bind(worker)
            .bind(now_ms() + lease_ms)
            .bind(&now);
        let row = match self.backend() {
            Backend::Postgres => query.fetch_optional(self.pool()).await?,
            Backend::Sqlite => {
                // An idle queue is seen with a read, so that polling
                // workers never take the write lock (and never delay a
                // client's write) for nothing.
                let queued: Option<i64> =
                    sqlx::query_scalar("SELECT 1 FROM jobs WHERE status = 'queued' LIMIT 1")
                        .fetch_optional(self.pool())
                        .await?;
                if queued.is_none() {
                    return Ok(None);
                }
                let mut tx = self.begin_write().await?;
                let row = query.fetch_optional(&mut *tx).await?;
                tx.commit().await?;
                row
            }
        };
        let Some(row) = row else { return Ok(None) };
        Ok(Some(ClaimedJob {
            id: parse_uuid(row.try_get::<&str, _>("id")?)?,
            kind: row.try_get("kind")?,
            payload: serde_json::from_str(row.try_get::<&str, _>("payload")?)?,
            attempt: row.try_get::<i64, _>("attempts")? as u32,
        }))
    }

    /// A listener of [`JOBS_CHANNEL`] on a connection of its own
    /// (PostgreSQL); `None` on SQLite.
    pub async fn listen_queue(&self) -> StoreResult<Option<QueueListener>> {
        if self.backend() != Backend::Postgres {
            return Ok(None);
        }
        let mut listener = sqlx::postgres::PgListener::connect(self.url()).await?;
        listener.listen(JOBS_CHANNEL).await?;
        Ok(Some(QueueListener(listener)))
    }

    /// Extends the lease and, if given, records progress; tells whether a
    /// cancellation was requested or the job was lost. One guarded
    /// `UPDATE … WHERE id = $4 AND status = 'running' AND lease_owner = $5`
    /// in a relaxed row write ([`super::Store::begin_row_write`]: no fsync
    /// of its own; on PostgreSQL no global write lock).
    pub async fn heartbeat_job(
        &self,
        id: Uuid,
        worker: &str,
        lease_ms: i64,
        progress: Option<&Progress>,
    ) -> StoreResult<Heartbeat> {
        let progress = progress.map(serde_json::to_string).transpose()?;
        let mut tx = self.begin_row_write(true).await?;
        let row = sqlx::query(
            "UPDATE jobs SET lease_expires_at_ms = $1, progress = COALESCE($2, progress), updated_at = $3
             WHERE id = $4 AND status = 'running' AND lease_owner = $5
             RETURNING cancel_requested",
        )
        .bind(now_ms() + lease_ms)
        .bind(progress)
        .bind(now_text())
        .bind(id.to_string())
        .bind(worker)
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(match row {
            Some(r) => Heartbeat::Held {
                cancel_requested: r.try_get::<i64, _>("cancel_requested")? != 0,
            },
            None => Heartbeat::Lost,
        })
    }

    /// Ends a held job as failed (or cancelled) with a reason. Returns false if
    /// the job was no longer held.
    pub async fn finish_job(
        &self,
        id: Uuid,
        worker: &str,
        status: JobStatus,
        error: Option<&str>,
    ) -> StoreResult<bool> {
        debug_assert!(status.is_terminal());
        let now = now_text();
        let mut tx = self.begin_write().await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = $1, error = $2, finished_at = $3, updated_at = $4,
                    lease_owner = NULL, lease_expires_at_ms = NULL
             WHERE id = $5 AND status = 'running' AND lease_owner = $6",
        )
        .bind(status.as_str())
        .bind(error)
        .bind(&now)
        .bind(&now)
        .bind(id.to_string())
        .bind(worker)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if n == 1 && status == JobStatus::Failed {
            fail_parent_tx(&mut tx, id, error.unwrap_or("failed")).await?;
        }
        tx.commit().await?;
        Ok(n == 1)
    }

    /// Gives a held job back to the queue without counting the attempt
    /// (graceful shutdown); a job whose cancellation was requested ends
    /// `cancelled` instead. One guarded statement (a row write: on
    /// PostgreSQL without the global write lock).
    pub async fn release_job(&self, id: Uuid, worker: &str) -> StoreResult<bool> {
        let now = now_text();
        let mut tx = self.begin_row_write(false).await?;
        let n = sqlx::query(
            "UPDATE jobs SET
                    status = CASE WHEN cancel_requested = 1 THEN 'cancelled' ELSE 'queued' END,
                    error = CASE WHEN cancel_requested = 1 THEN 'cancelled by request' ELSE error END,
                    finished_at = CASE WHEN cancel_requested = 1 THEN $1 ELSE finished_at END,
                    attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END, updated_at = $1,
                    lease_owner = NULL, lease_expires_at_ms = NULL
             WHERE id = $2 AND status = 'running' AND lease_owner = $3",
        )
        .bind(&now)
        .bind(id.to_string())
        .bind(worker)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if n == 1 {
            notify_queued_tx(&mut tx).await?;
        }
        tx.commit().await?;
        Ok(n == 1)
    }

    /// Requeues running jobs whose lease has expired; those that have used
    /// all their attempts fail with the reason instead, and those whose
    /// cancellation was requested end `cancelled`.
    pub async fn requeue_expired(&self) -> StoreResult<Requeued> {
        let now = now_text();
        let now_ms = now_ms();
        let mut tx = self.begin_write().await?;
        sqlx::query(
            "UPDATE jobs SET status = 'cancelled', error = 'cancelled by request',
                    finished_at = $1, updated_at = $1, lease_owner = NULL, lease_expires_at_ms = NULL
             WHERE status = 'running' AND lease_expires_at_ms < $2 AND cancel_requested = 1",
        )
        .bind(&now)
        .bind(now_ms)
        .execute(&mut *tx)
        .await?;
        let failed = sqlx::query(
            "UPDATE jobs SET status = 'failed',
                    error = 'lease expired ' || attempts || ' times (worker lost); giving up after ' || max_attempts || ' attempts',
                    finished_at = $1, updated_at = $2, lease_owner = NULL, lease_expires_at_ms = NULL
             WHERE status = 'running' AND lease_expires_at_ms < $3 AND attempts >= max_attempts
             RETURNING id",
        )
        .bind(&now)
        .bind(&now)
        .bind(now_ms)
        .fetch_all(&mut *tx)
        .await?;
        let requeued = sqlx::query(
            "UPDATE jobs SET status = 'queued', updated_at = $1, lease_owner = NULL, lease_expires_at_ms = NULL
             WHERE status = 'running' AND lease_expires_at_ms < $2
             RETURNING id",
        )
        .bind(&now)
        .bind(now_ms)
        .fetch_all(&mut *tx)
        .await?;
        let ids = |rows: Vec<AnyRow>| -> StoreResult<Vec<Uuid>> {
            rows.iter()
                .map(|r| parse_uuid(r.try_get::<&str, _>("id")?))
                .collect()
        };
        let failed = ids(failed)?;
        for &id in &failed {
            fail_parent_tx(&mut tx, id, "its lease expired too often (worker lost)").await?;
        }
        let requeued = ids(requeued)?;
        if !requeued.is_empty() {
            notify_queued_tx(&mut tx).await?;
        }
        tx.commit().await?;
        Ok(Requeued { requeued, failed })
    }

    /// Cancels a job: a queued one (or one parked while its children run)
    /// at once, a running one by raising the flag its worker checks; its
    /// unfinished children likewise. A finished job is a conflict.
    ///
    /// A read-check-write: on PostgreSQL the status is read `FOR UPDATE`,
    /// so the job's row stays as read until the commit (claims, which take
    /// no global lock, skip it meanwhile; a claim already holding it makes
    /// the read wait and see it `running`); a cancellation can never turn
    /// a job a worker just claimed into `cancelled` under that worker.
    pub async fn cancel_job(&self, id: Uuid) -> StoreResult<Job> {
        let now = now_text();
        let mut tx = self.begin_write().await?;
        let status: Option<String> = sqlx::query_scalar(&format!(
            "SELECT status FROM jobs WHERE id = $1{}",
            tx.backend().row_lock()
        ))
        .bind(id.to_string())
        .fetch_optional(&mut *tx)
        .await?;
        let status = status.ok_or_else(|| StoreError::not_found("job", id))?;
        match JobStatus::parse(&status) {
            Some(JobStatus::Queued) => {
                sqlx::query(
                    "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, error = 'cancelled by request',
                            finished_at = $1, updated_at = $2 WHERE id = $3",
                )
                .bind(&now)
                .bind(&now)
                .bind(id.to_string())
                .execute(&mut *tx)
                .await?;
            }
            Some(JobStatus::Running) => {
                // Parked (no lease): no worker would see the flag.
                sqlx::query(
                    "UPDATE jobs SET cancel_requested = 1, updated_at = $1,
                            status = CASE WHEN lease_owner IS NULL THEN 'cancelled' ELSE status END,
                            error = CASE WHEN lease_owner IS NULL THEN 'cancelled by request' ELSE error END,
                            finished_at = CASE WHEN lease_owner IS NULL THEN $1 ELSE finished_at END
                     WHERE id = $2",
                )
                .bind(&now)
                .bind(id.to_string())
                .execute(&mut *tx)
                .await?;
            }
            _ => {
                return Err(StoreError::Conflict(format!(
                    "job {id} has already finished ({status})"
                )));
            }
        }
        cancel_children_tx(
            &mut tx,
            id,
            "cancelled by request (its parent job was cancelled)",
        )
        .await?;
        tx.commit().await?;
        self.get_job(id).await
    }

    pub async fn get_job(&self, id: Uuid) -> StoreResult<Job> {
        from_row(
            &super::fetch_by_id(self.pool(), "SELECT * FROM jobs WHERE id = $1", "job", id).await?,
        )
    }

    /// Jobs, newest first, optionally of one status and kind, or the parts
    /// of one parent job.
    pub async fn list_jobs(
        &self,
        status: Option<JobStatus>,
        kind: Option<&str>,
        parent: Parent,
        updated_since: Option<&str>,
        page: &PageRequest,
    ) -> StoreResult<Page<Job>> {
        // `updated_since` is in the stored form (RFC 3339, milliseconds, Z),
        // which sorts as text in time order.
        let (of, top_level) = match parent {
            Parent::Any => (None, false),
            Parent::None => (None, true),
            Parent::Of(p) => (Some(p.to_string()), false),
        };
        let rows = sqlx::query(
            "SELECT * FROM jobs WHERE ($1 IS NULL OR status = $1) AND ($2 IS NULL OR kind = $2)
                AND ($3 IS NULL OR id < $3) AND ($5 IS NULL OR updated_at >= $5)
                AND ($6 IS NULL OR parent_id = $6) AND (NOT $7 OR parent_id IS NULL)
                ORDER BY id DESC LIMIT $4",
        )
        .bind(status.map(JobStatus::as_str))
        .bind(kind)
        .bind(page.before())
        .bind(page.fetch())
        .bind(updated_since)
        .bind(of)
        .bind(top_level)
        .fetch_all(self.pool())
        .await?;
        let items = rows.iter().map(from_row).collect::<StoreResult<_>>()?;
        Ok(Page::of(items, page, |j: &Job| j.id))
    }

    /// Deletes a finished job. A conflict while it is queued or running,
    /// and while a model, experiment or study is its product (delete that
    /// instead: its job goes with it); a policy it optimised keeps its
    /// parameters and forgets the job.
    pub async fn delete_job(&self, id: Uuid) -> StoreResult<()> {
        let mut tx = self.begin_write().await?;
        let key = id.to_string();
        let status: Option<String> = sqlx::query_scalar("SELECT status FROM jobs WHERE id = $1")
            .bind(&key)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(status) = status else {
            return Err(StoreError::not_found("job", &key));
        };
        if !JobStatus::parse(&status).is_some_and(JobStatus::is_terminal) {
            return Err(StoreError::Conflict(format!(
                "job {id} is {status}; cancel it first"
            )));
        }
        for (table, what) in [
            ("models", "model"),
            ("experiments", "experiment"),
            ("studies", "study"),
        ] {
            let owner: Option<String> =
                sqlx::query_scalar(&format!("SELECT id FROM {table} WHERE job_id = $1 LIMIT 1"))
                    .bind(&key)
                    .fetch_optional(&mut *tx)
                    .await?;
            if let Some(owner) = owner {
                return Err(StoreError::Conflict(format!(
                    "job {id} is the job of {what} {owner}; delete the {what} instead"
                )));
            }
        }
        sqlx::query("UPDATE policies SET job_id = NULL WHERE job_id = $1")
            .bind(&key)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM jobs WHERE id = $1")
            .bind(&key)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Number of jobs per (kind, status), for the metrics gauges.
    pub async fn job_counts(&self) -> StoreResult<Vec<(String, JobStatus, i64)>> {
        let rows =
            sqlx::query("SELECT kind, status, COUNT(*) AS n FROM jobs GROUP BY kind, status")
                .fetch_all(self.pool())
                .await?;
        rows.iter()
            .map(|r| {
                let status: String = r.try_get("status")?;
                Ok((
                    r.try_get("kind")?,
                    JobStatus::parse(&status)
                        .ok_or_else(|| StoreError::Corrupt(format!("job status {status:?}")))?,
                    r.try_get("n")?,
                ))
            })
            .collect()
    }
}

/// The job `id` as a write transaction sees it (before its commit, no worker
/// can have claimed its job).
pub async fn get_tx(tx: &mut WriteTx, id: Uuid) -> StoreResult<Job> {
    from_row(&super::fetch_by_id(&mut **tx, "SELECT * FROM jobs WHERE id = $1", "job", id).await?)
}
