//! SQLite storage: one [`Store`] holding the pool, and one repository module
//! per resource. All SQL of the service lives here (runtime `sqlx::query`,
//! no compile-time macros, so building needs no database).
//!
//! Durability: WAL journal with `synchronous = FULL`, so a write that has been
//! acknowledged (its transaction committed) survives `kill -9` and power loss.
//! Every write transaction starts with `BEGIN IMMEDIATE`: it takes the write
//! lock up front, so two writers never deadlock upgrading read locks (the
//! SQLITE_BUSY that `BEGIN DEFERRED` can raise).
//!
//! Write latency: the writers of this process take turns on an async FIFO
//! lock ([`Store::begin_write`]) before they take a connection, so a write
//! waits exactly as long as the writes before it take, and never meets
//! SQLite's busy handler (which sleeps 1, 2, 5, … 100 ms between retries
//! however soon the lock is free: the p99 of hundreds of milliseconds
//! issue 14 measured); reads never wait for the turn (WAL readers do not
//! block on the writer) and keep the pool's other connections. A job's
//! heartbeats and progress ([`Store::begin_relaxed_write`]) commit on a
//! connection of their own with `synchronous = NORMAL`: no fsync of their
//! own; the next acknowledged (`FULL`) commit's fsync of the same WAL
//! makes them durable too. Power loss can only lose such progress and
//! lease extensions written after the last acknowledged write (the WAL is
//! a log: what survives is a prefix), never an acknowledged write.

pub mod datasets;
pub mod experiments;
pub mod jobs;
pub mod models;
pub mod policies;
pub mod rollouts;
pub mod studies;

use std::ops::{Deref, DerefMut};
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use chrono::{DateTime, SecondsFormat, Utc};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Sqlite, SqliteConnection, SqlitePool, Transaction};
use thiserror::Error;
use tokio::sync::{Mutex, OwnedMutexGuard};

/// Errors of the storage layer.
#[derive(Debug, Error)]
pub enum StoreError {
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: String },
    #[error("conflict: {0}")]
    Conflict(String),
    /// A job's result was not committed because a client asked to cancel
    /// it first: cancellation wins over a late success.
    #[error("job {0} was cancelled before its result was committed")]
    CancelRequested(uuid::Uuid),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    #[error(transparent)]
    Sqlx(#[from] sqlx::Error),
    #[error(transparent)]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

impl From<serde_json::Error> for StoreError {
    fn from(e: serde_json::Error) -> Self {
        StoreError::Corrupt(format!("json: {e}"))
    }
}

pub type StoreResult<T> = Result<T, StoreError>;

/// A write transaction (started with `BEGIN IMMEDIATE`) holding this
/// process's write turn until it is committed, rolled back or dropped
/// (a dropped one rolls back). Derefs to the connection, like sqlx's
/// `Transaction`.
#[derive(Debug)]
pub struct WriteTx {
    tx: Transaction<'static, Sqlite>,
    // Dropped after `tx` (fields drop in order): the rollback of a
    // dropped transaction is queued on its connection before the next
    // writer gets the turn.
    _turn: OwnedMutexGuard<()>,
}

impl WriteTx {
    pub async fn commit(self) -> Result<(), sqlx::Error> {
        self.tx.commit().await
    }

    pub async fn rollback(self) -> Result<(), sqlx::Error> {
        self.tx.rollback().await
    }
}

impl Deref for WriteTx {
    type Target = SqliteConnection;
    fn deref(&self) -> &SqliteConnection {
        &self.tx
    }
}

impl DerefMut for WriteTx {
    fn deref_mut(&mut self) -> &mut SqliteConnection {
        &mut self.tx
    }
}

/// The one row `sql` selects (with the id as its only `?`), from the pool
/// or inside a write transaction (which sees its own uncommitted rows);
/// `NotFound` naming `what` if there is none.
pub(crate) async fn fetch_by_id<'e, E: sqlx::SqliteExecutor<'e>>(
    ex: E,
    sql: &str,
    what: &'static str,
    id: uuid::Uuid,
) -> StoreResult<sqlx::sqlite::SqliteRow> {
    sqlx::query(sql)
        .bind(id.to_string())
        .fetch_optional(ex)
        .await?
        .ok_or_else(|| StoreError::NotFound {
            what,
            id: id.to_string(),
        })
}

/// The database: a connection pool over one SQLite file, the writers'
/// turn, and the connection of relaxed (progress) writes.
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    relaxed: SqlitePool,
    turn: Arc<Mutex<()>>,
}

impl Store {
    /// Opens (creating if missing) and migrates the database at `url`.
    pub async fn connect(url: &str) -> StoreResult<Self> {
        let options = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(30));
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .min_connections(1)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options.clone())
            .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        let relaxed = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options.synchronous(SqliteSynchronous::Normal))
            .await?;
        Ok(Self {
            pool,
            relaxed,
            turn: Arc::new(Mutex::new(())),
        })
    }

    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// Starts a write transaction holding the write lock from its first
    /// statement, once the writes queued before it are done (FIFO).
    pub async fn begin_write(&self) -> StoreResult<WriteTx> {
        let turn = self.turn.clone().lock_owned().await;
        Ok(WriteTx {
            tx: self.pool.begin_with("BEGIN IMMEDIATE").await?,
            _turn: turn,
        })
    }

    /// As [`Store::begin_write`], committed with `synchronous = NORMAL`
    /// (no fsync of its own; durable with the next acknowledged write):
    /// only for what a crash may lose, a job's heartbeat and progress.
    pub async fn begin_relaxed_write(&self) -> StoreResult<WriteTx> {
        let turn = self.turn.clone().lock_owned().await;
        Ok(WriteTx {
            tx: self.relaxed.begin_with("BEGIN IMMEDIATE").await?,
            _turn: turn,
        })
    }

    /// True when the database answers a query (readiness).
    pub async fn ping(&self) -> bool {
        sqlx::query_scalar::<_, i64>("SELECT 1")
            .fetch_one(&self.pool)
            .await
            .is_ok()
    }

    /// True when the database takes a write (readiness): one row of
    /// `readiness_probe` is written in a transaction that is rolled back,
    /// so a read-only file (which answers reads) is found out.
    pub async fn writable(&self) -> bool {
        let Ok(mut tx) = self.begin_write().await else {
            return false;
        };
        let wrote = sqlx::query(
            "INSERT INTO readiness_probe (id, checked_at) VALUES (1, ?)
             ON CONFLICT (id) DO UPDATE SET checked_at = excluded.checked_at",
        )
        .bind(now_text())
        .execute(&mut *tx)
        .await
        .is_ok();
        tx.rollback().await.is_ok() && wrote
    }

    pub async fn close(&self) {
        self.relaxed.close().await;
        self.pool.close().await;
    }
}

/// Which page of a newest-first list to read: at most `limit` items whose
/// ids come before `before` (keyset pagination on the ids, which are UUID
/// v7 and so ordered by creation; plain SQL, no row numbers or offsets).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PageRequest {
    pub limit: i64,
    pub before: Option<uuid::Uuid>,
}

impl PageRequest {
    /// The id bound as the query's `before` parameter (NULL: from the newest).
    fn before(&self) -> Option<String> {
        self.before.map(|id| id.to_string())
    }

    /// Rows to fetch: one more than the page, to learn whether more follow.
    fn fetch(&self) -> i64 {
        self.limit.max(1) + 1
    }
}

/// One page of a newest-first list; `next` continues after its last item
/// when more follow.
#[derive(Debug, Clone, PartialEq)]
pub struct Page<T> {
    pub items: Vec<T>,
    pub next: Option<uuid::Uuid>,
}

impl<T> Page<T> {
    /// Cuts rows fetched with [`PageRequest::fetch`] to the page.
    fn of(mut rows: Vec<T>, req: &PageRequest, id: impl Fn(&T) -> uuid::Uuid) -> Self {
        let limit = req.limit.max(1) as usize;
        let next = if rows.len() > limit {
            rows.truncate(limit);
            rows.last().map(id)
        } else {
            None
        };
        Self { items: rows, next }
    }

    pub fn map<U>(self, f: impl FnMut(T) -> U) -> Page<U> {
        Page {
            items: self.items.into_iter().map(f).collect(),
            next: self.next,
        }
    }
}

/// SQL for "no job that is still queued or running among these": the
/// statuses of unfinished jobs, for the in-use checks of deletions.
const ACTIVE: &str = "('queued', 'running')";

/// The first unfinished job (id, kind) that `condition` (SQL over the
/// job `j`, with `?1` bound to `bind`) selects.
async fn active_job(
    tx: &mut WriteTx,
    condition: &str,
    bind: &str,
) -> StoreResult<Option<(String, String)>> {
    let row: Option<(String, String)> = sqlx::query_as(&format!(
        "SELECT j.id, j.kind FROM jobs j WHERE j.status IN {ACTIVE} AND ({condition})
         ORDER BY j.id LIMIT 1"
    ))
    .bind(bind)
    .fetch_optional(&mut **tx)
    .await?;
    Ok(row)
}

/// Fails with a conflict naming the unfinished job that uses `what`.
async fn refuse_if_in_use(
    tx: &mut WriteTx,
    what: &str,
    condition: &str,
    bind: &str,
) -> StoreResult<()> {
    if let Some((job, kind)) = active_job(tx, condition, bind).await? {
        return Err(StoreError::Conflict(format!(
            "{what} is in use by unfinished job {job} ({kind}); cancel it or wait for it to end"
        )));
    }
    Ok(())
}

/// Deletes the finished jobs among `ids` that nothing refers to any more
/// (an experiment's job, say, is also the job of the policies it stored,
/// and goes only with the experiment).
async fn delete_finished_jobs(tx: &mut WriteTx, ids: &[String]) -> StoreResult<()> {
    for id in ids {
        sqlx::query(
            "DELETE FROM jobs WHERE id = ?1 AND status NOT IN ('queued', 'running')
                AND NOT EXISTS (SELECT 1 FROM models WHERE job_id = ?1)
                AND NOT EXISTS (SELECT 1 FROM policies WHERE job_id = ?1)
                AND NOT EXISTS (SELECT 1 FROM experiments WHERE job_id = ?1)
                AND NOT EXISTS (SELECT 1 FROM studies WHERE job_id = ?1)",
        )
        .bind(id)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}

/// Now, as stored: RFC 3339 with milliseconds, UTC.
pub fn now_text() -> String {
    Utc::now().to_rfc3339_opts(SecondsFormat::Millis, true)
}

/// Now in milliseconds since the Unix epoch (lease deadlines).
pub fn now_ms() -> i64 {
    Utc::now().timestamp_millis()
}

pub fn parse_time(s: &str) -> StoreResult<DateTime<Utc>> {
    DateTime::parse_from_rfc3339(s)
        .map(|t| t.with_timezone(&Utc))
        .map_err(|e| StoreError::Corrupt(format!("timestamp {s:?}: {e}")))
}

pub fn parse_opt_time(s: Option<String>) -> StoreResult<Option<DateTime<Utc>>> {
    s.as_deref().map(parse_time).transpose()
}

pub fn parse_uuid(s: &str) -> StoreResult<uuid::Uuid> {
    uuid::Uuid::parse_str(s).map_err(|e| StoreError::Corrupt(format!("id {s:?}: {e}")))
}

/// A row-major matrix of f64, the storage form of states and actions.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    pub rows: usize,
    pub cols: usize,
    /// rows × cols values, row after row.
    pub data: Vec<f64>,
}

impl Matrix {
    pub fn from_rows(rows: &[Vec<f64>], cols: usize) -> Self {
        let mut data = Vec::with_capacity(rows.len() * cols);
        for r in rows {
            data.extend_from_slice(r);
        }
        Self {
            rows: rows.len(),
            cols,
            data,
        }
    }

    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    pub fn to_rows(&self) -> Vec<Vec<f64>> {
        (0..self.rows).map(|i| self.row(i).to_vec()).collect()
    }

    /// As a nalgebra matrix (for the core).
    pub fn to_dmatrix(&self) -> nalgebra::DMatrix<f64> {
        nalgebra::DMatrix::from_row_slice(self.rows, self.cols, &self.data)
    }

    pub fn from_dmatrix(m: &nalgebra::DMatrix<f64>) -> Self {
        let mut data = Vec::with_capacity(m.len());
        for i in 0..m.nrows() {
            for j in 0..m.ncols() {
                data.push(m[(i, j)]);
            }
        }
        Self {
            rows: m.nrows(),
            cols: m.ncols(),
            data,
        }
    }

    /// Little-endian f64 bytes, freeing the numbers.
    pub fn into_blob(self) -> Vec<u8> {
        let blob = self.to_blob();
        drop(self);
        blob
    }

    /// Little-endian f64 bytes.
    pub fn to_blob(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.data.len() * 8);
        for v in &self.data {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    pub fn from_blob(blob: &[u8], rows: usize, cols: usize) -> StoreResult<Self> {
        if blob.len() != rows * cols * 8 {
            return Err(StoreError::Corrupt(format!(
                "matrix blob has {} bytes, expected {} for {rows} × {cols}",
                blob.len(),
                rows * cols * 8
            )));
        }
        let data = blob
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("chunks of 8")))
            .collect();
        Ok(Self { rows, cols, data })
    }
}
