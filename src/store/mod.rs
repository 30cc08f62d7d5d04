//! Storage: one [`Store`] holding the pool, and one repository module per
//! resource. All SQL of the service lives here (runtime `sqlx::query`, no
//! compile-time macros, so building needs no database).
//!
//! # Two backends, one set of statements
//!
//! The URL picks the backend ([`Backend`]): `sqlite:…` (the embedded
//! default, one machine) or `postgres://…` (a database many machines
//! share, issue 15). Both run behind sqlx's `Any` driver, so each
//! repository has ONE statement per query, not a copy per backend: the
//! schema already stores only what `Any` carries (ids and timestamps as
//! TEXT, numbers as 64-bit integers and doubles, matrices as byte
//! blobs, JSON as TEXT), and the statements use `$N` placeholders, which
//! PostgreSQL numbers natively and sqlx-sqlite binds by number too
//! (`$1` twice is one argument). An enum of two typed pools would have
//! needed every query written (or macro-expanded) twice and every row
//! decoded twice; `Any` costs one copy of each row into its own value
//! type, small next to the queries. What must differ is named in
//! [`Backend`] and in [`Store::begin_write`]: the write transaction's
//! start, the claim's `FOR UPDATE SKIP LOCKED` (and the claim without a
//! write transaction), a row lock, one string aggregate.
//! The schemas live in `migrations/sqlite` (unchanged files, so the
//! checksums sqlx recorded in existing databases still match) and
//! `migrations/postgres` (the same versions, PostgreSQL types: BIGINT,
//! DOUBLE PRECISION, BYTEA, ids in the "C" collation so they sort as in
//! SQLite, and an identity column `rowid` where SQLite's implicit one
//! orders rows).
//!
//! # SQLite
//!
//! Durability: WAL journal with `synchronous = FULL`, so a write that has
//! been acknowledged (its transaction committed) survives `kill -9` and
//! power loss. Every write transaction starts with `BEGIN IMMEDIATE`: it
//! takes the write lock up front, so two writers never deadlock upgrading
//! read locks (the SQLITE_BUSY that `BEGIN DEFERRED` can raise).
//!
//! Write latency: the writers of this process take turns on an async FIFO
//! lock ([`Store::begin_write`]) before they take a connection, so a write
//! waits exactly as long as the writes before it take, and never meets
//! SQLite's busy handler (which sleeps 1, 2, 5, … 100 ms between retries
//! however soon the lock is free: the p99 of hundreds of milliseconds
//! issue 14 measured); reads never wait for the turn (WAL readers do not
//! block on the writer) and keep the pool's other connections. A job's
//! heartbeats and progress ([`Store::begin_row_write`]) commit on a
//! connection of their own with `synchronous = NORMAL`: no fsync of their
//! own; the next acknowledged (`FULL`) commit's fsync of the same WAL
//! makes them durable too. Power loss can only lose such progress and
//! lease extensions written after the last acknowledged write (the WAL is
//! a log: what survives is a prefix), never an acknowledged write.
//!
//! # PostgreSQL
//!
//! A write transaction ([`Store::begin_write`]) is `BEGIN` (READ
//! COMMITTED) followed by `pg_advisory_xact_lock` on one key
//! ([`PG_WRITE_LOCK`]), held until its commit or rollback: those writers
//! of every process on every machine take turns, as SQLite's `BEGIN
//! IMMEDIATE` makes them, so each repository's read-check-write (in-use
//! checks of deletions, a study run's commit that stores its record,
//! counts the stored runs and wakes the study when it was the last, so a
//! study is completed once and a run counted once) stays atomic; every
//! statement after the lock sees every write committed before it.
//!
//! The queue's hot path takes no global lock, so it scales with the
//! workers: the claim is one autocommit statement whose subquery is
//! `FOR UPDATE SKIP LOCKED` ([`Store::claim_next_job`]), and heartbeats
//! and releases are one guarded `UPDATE … WHERE id = $1 AND lease_owner
//! = $2` ([`Store::begin_row_write`]); PostgreSQL's row locks order them
//! against the locked writers, which re-check their own guards on the
//! row as committed. The one locked writer that reads a job's status and
//! then writes by it, `cancel_job`, reads it `FOR UPDATE`
//! ([`Backend::row_lock`]); every other locked write to a job row is
//! itself a single guarded statement (`… AND status = 'running' AND
//! lease_owner = $N`, `… WHERE status = 'queued'`). Reads outside write
//! transactions never wait (MVCC). The FIFO turn of this process is kept
//! for the locked writers (it queues them before they hold a pooled
//! connection). Commits are durable with PostgreSQL's defaults (`fsync`,
//! `synchronous_commit = on`); relaxed writes set `synchronous_commit =
//! off` for their transaction (the analogue of SQLite's `NORMAL`: the
//! commit does not wait for its WAL flush; the next acknowledged commit
//! flushes the WAL up to itself, this one included).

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
use sqlx::any::{AnyConnectOptions, AnyPoolOptions, AnyRow};
use sqlx::error::ErrorKind;
use sqlx::{Any, AnyConnection, AnyPool, Row, Transaction};
use thiserror::Error;
use tokio::sync::{Mutex, OwnedMutexGuard};

/// Errors of the storage layer (both backends' errors map into it).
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
    #[error("unsupported database URL {0:?}: use sqlite:… or postgres://…")]
    UnsupportedUrl(String),
    #[error(transparent)]
    Sqlx(sqlx::Error),
    #[error(transparent)]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

impl StoreError {
    /// `what` `id` is not stored.
    pub fn not_found(what: &'static str, id: impl ToString) -> Self {
        Self::NotFound {
            what,
            id: id.to_string(),
        }
    }
}

impl From<sqlx::Error> for StoreError {
    /// A unique or foreign-key violation (SQLite's or PostgreSQL's) is a
    /// conflict with what is stored, not a failure of the store.
    fn from(e: sqlx::Error) -> Self {
        if let Some(db) = e.as_database_error() {
            match db.kind() {
                ErrorKind::UniqueViolation => {
                    return StoreError::Conflict(format!("already stored: {}", db.message()));
                }
                ErrorKind::ForeignKeyViolation => {
                    return StoreError::Conflict(format!(
                        "refers to a missing or still referenced row: {}",
                        db.message()
                    ));
                }
                _ => {}
            }
        }
        StoreError::Sqlx(e)
    }
}

impl From<serde_json::Error> for StoreError {
    fn from(e: serde_json::Error) -> Self {
        StoreError::Corrupt(format!("json: {e}"))
    }
}

pub type StoreResult<T> = Result<T, StoreError>;

/// Which database a [`Store`] runs on, and the few places where their SQL
/// differs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

impl Backend {
    /// The backend a database URL names: `postgres://` or `postgresql://`
    /// is PostgreSQL; `sqlite:…` and (as before) a bare file path SQLite;
    /// any other `scheme://` is refused.
    pub fn of_url(url: &str) -> StoreResult<Self> {
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Backend::Postgres)
        } else if url.starts_with("sqlite:") || !url.contains("://") {
            Ok(Backend::Sqlite)
        } else {
            Err(StoreError::UnsupportedUrl(url.to_string()))
        }
    }

    /// What follows the claim's `SELECT … LIMIT 1` of the oldest queued job.
    pub(crate) fn claim_lock(self) -> &'static str {
        match self {
            Backend::Sqlite => "",
            Backend::Postgres => " FOR UPDATE SKIP LOCKED",
        }
    }

    /// What follows a `SELECT` whose row a write transaction then changes
    /// according to what it read (SQLite's write lock already covers it).
    pub(crate) fn row_lock(self) -> &'static str {
        match self {
            Backend::Sqlite => "",
            Backend::Postgres => " FOR UPDATE",
        }
    }

    /// The aggregate joining the texts of `expr` with newlines.
    pub(crate) fn lines_agg(self, expr: &str) -> String {
        match self {
            Backend::Sqlite => format!("group_concat({expr}, char(10))"),
            Backend::Postgres => format!("string_agg({expr}, chr(10))"),
        }
    }
}

/// The PostgreSQL advisory lock every write transaction holds (the ASCII of
/// "pilcod"): one writer at a time across all processes sharing the database.
pub const PG_WRITE_LOCK: i64 = 0x7069_6c63_6f64;

/// A write transaction (started with `BEGIN IMMEDIATE` on SQLite, holding
/// [`PG_WRITE_LOCK`] on PostgreSQL) holding this process's write turn until
/// it is committed, rolled back or dropped (a dropped one rolls back).
/// Derefs to the connection, like sqlx's `Transaction`.
#[derive(Debug)]
pub struct WriteTx {
    tx: Transaction<'static, Any>,
    backend: Backend,
    // Dropped after `tx` (fields drop in order): the rollback of a
    // dropped transaction is queued on its connection before the next
    // writer gets the turn. None: a PostgreSQL row write, which takes no
    // turn ([`Store::begin_row_write`]).
    _turn: Option<OwnedMutexGuard<()>>,
}

impl WriteTx {
    pub async fn commit(self) -> Result<(), sqlx::Error> {
        self.tx.commit().await
    }

    pub async fn rollback(self) -> Result<(), sqlx::Error> {
        self.tx.rollback().await
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }
}

impl Deref for WriteTx {
    type Target = AnyConnection;
    fn deref(&self) -> &AnyConnection {
        &self.tx
    }
}

impl DerefMut for WriteTx {
    fn deref_mut(&mut self) -> &mut AnyConnection {
        &mut self.tx
    }
}

/// The one row `sql` selects (with the id as its only parameter), from the
/// pool or inside a write transaction (which sees its own uncommitted
/// rows); `NotFound` naming `what` if there is none.
pub(crate) async fn fetch_by_id<'e, E: sqlx::Executor<'e, Database = Any>>(
    ex: E,
    sql: &str,
    what: &'static str,
    id: uuid::Uuid,
) -> StoreResult<AnyRow> {
    sqlx::query(sql)
        .bind(id.to_string())
        .fetch_optional(ex)
        .await?
        .ok_or_else(|| StoreError::not_found(what, id))
}

/// Links row `id` of `table` (models, experiments, studies) to the job
/// that runs it, inside the transaction that creates both.
pub(crate) async fn set_job_tx(
    tx: &mut WriteTx,
    table: &'static str,
    id: uuid::Uuid,
    job_id: uuid::Uuid,
) -> StoreResult<()> {
    sqlx::query(&format!(
        "UPDATE {table} SET job_id = $1, updated_at = $2 WHERE id = $3"
    ))
    .bind(job_id.to_string())
    .bind(now_text())
    .bind(id.to_string())
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// The database: a connection pool, the writers' turn, and the pool of
/// relaxed (progress) writes (SQLite: a connection of its own; PostgreSQL:
/// the same pool).
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    relaxed: AnyPool,
    turn: Arc<Mutex<()>>,
    backend: Backend,
    /// The URL it was opened with (PostgreSQL: for the queue's listener,
    /// a connection of its own outside the `Any` pool).
    url: Arc<str>,
}

/// The SQLite URL as the `Any` driver opens it: creating a missing file
/// (today's `create_if_missing`) unless the URL names a mode itself.
fn sqlite_url(url: &str) -> String {
    let url = if url.starts_with("sqlite:") {
        url.to_string()
    } else {
        format!("sqlite://{url}")
    };
    if url.contains(":memory:") || url.contains("mode=") {
        return url;
    }
    let sep = if url.contains('?') { '&' } else { '?' };
    format!("{url}{sep}mode=rwc")
}

/// The pragmas every SQLite connection starts with (`synchronous` FULL,
/// or NORMAL for the relaxed connection).
async fn sqlite_pragmas(conn: &mut AnyConnection, synchronous: &str) -> Result<(), sqlx::Error> {
    for pragma in [
        "PRAGMA foreign_keys = ON".to_string(),
        "PRAGMA busy_timeout = 30000".to_string(),
        "PRAGMA journal_mode = WAL".to_string(),
        format!("PRAGMA synchronous = {synchronous}"),
    ] {
        sqlx::query(&pragma).execute(&mut *conn).await?;
    }
    Ok(())
}

impl Store {
    /// Opens (creating if missing, for SQLite) and migrates the database at
    /// `url`: `sqlite:…` or `postgres://…`.
    pub async fn connect(url: &str) -> StoreResult<Self> {
        sqlx::any::install_default_drivers();
        let backend = Backend::of_url(url)?;
        let (pool, relaxed) = match backend {
            Backend::Sqlite => {
                let options = AnyConnectOptions::from_str(&sqlite_url(url))?;
                let pool = AnyPoolOptions::new()
                    .max_connections(8)
                    .min_connections(1)
                    .acquire_timeout(Duration::from_secs(30))
                    .after_connect(|conn, _| Box::pin(sqlite_pragmas(conn, "FULL")))
                    .connect_with(options.clone())
                    .await?;
                sqlx::migrate!("./migrations/sqlite").run(&pool).await?;
                let relaxed = AnyPoolOptions::new()
                    .max_connections(1)
                    .acquire_timeout(Duration::from_secs(30))
                    .after_connect(|conn, _| Box::pin(sqlite_pragmas(conn, "NORMAL")))
                    .connect_with(options)
                    .await?;
                (pool, relaxed)
            }
            Backend::Postgres => {
                let pool = AnyPoolOptions::new()
                    .max_connections(8)
                    .min_connections(1)
                    .acquire_timeout(Duration::from_secs(30))
                    .connect_with(AnyConnectOptions::from_str(url)?)
                    .await?;
                sqlx::migrate!("./migrations/postgres").run(&pool).await?;
                (pool.clone(), pool)
            }
        };
        Ok(Self {
            pool,
            relaxed,
            turn: Arc::new(Mutex::new(())),
            backend,
            url: url.into(),
        })
    }

    pub fn pool(&self) -> &AnyPool {
        &self.pool
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub(crate) fn url(&self) -> &str {
        &self.url
    }

    /// Starts a write transaction holding the write lock from its first
    /// statement, once the writes queued before it are done (FIFO).
    pub async fn begin_write(&self) -> StoreResult<WriteTx> {
        self.begin_on(&self.pool).await
    }

    /// A write transaction of single guarded statements on job rows (a
    /// heartbeat, a release): on SQLite the same as [`Store::begin_write`];
    /// `relaxed` commits it without waiting for its own flush (SQLite
    /// `synchronous = NORMAL` on a connection of its own, PostgreSQL
    /// `synchronous_commit = off`; durable with the next acknowledged
    /// write): only for what a crash may lose, a job's heartbeat and
    /// progress. On PostgreSQL a plain `BEGIN` without
    /// [`PG_WRITE_LOCK`] and without this process's turn, so it never
    /// queues behind other writers: its statement is atomic on its own
    /// (`UPDATE … WHERE id = $1 AND lease_owner = $2`; a concurrent
    /// writer of the same row waits for its row lock and re-checks the
    /// guard on the row as committed).
    pub(crate) async fn begin_row_write(&self, relaxed: bool) -> StoreResult<WriteTx> {
        match self.backend {
            Backend::Sqlite => {
                self.begin_on(if relaxed { &self.relaxed } else { &self.pool })
                    .await
            }
            Backend::Postgres => {
                let mut tx = self.pool.begin().await?;
                if relaxed {
                    sqlx::query("SET LOCAL synchronous_commit = off")
                        .execute(&mut *tx)
                        .await?;
                }
                Ok(WriteTx {
                    tx,
                    backend: self.backend,
                    _turn: None,
                })
            }
        }
    }

    async fn begin_on(&self, pool: &AnyPool) -> StoreResult<WriteTx> {
        let turn = self.turn.clone().lock_owned().await;
        let tx = match self.backend {
            Backend::Sqlite => pool.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => {
                let mut tx = pool.begin().await?;
                sqlx::query("SELECT 1 FROM (SELECT pg_advisory_xact_lock($1)) AS turn")
                    .bind(PG_WRITE_LOCK)
                    .execute(&mut *tx)
                    .await?;
                tx
            }
        };
        Ok(WriteTx {
            tx,
            backend: self.backend,
            _turn: Some(turn),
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
            "INSERT INTO readiness_probe (id, checked_at) VALUES (1, $1)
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

impl Store {
    /// A page of the rows `select` joins to their job as `j` (the row's
    /// own table as `alias`), newest first, only those whose job has
    /// `status` if one is given: the listing of experiments and studies.
    async fn list_by_job_status<T>(
        &self,
        select: &str,
        alias: &str,
        status: Option<jobs::JobStatus>,
        page: &PageRequest,
        decode: fn(&AnyRow) -> StoreResult<T>,
        id: fn(&T) -> uuid::Uuid,
    ) -> StoreResult<Page<T>> {
        let rows = sqlx::query(&format!(
            "{select} WHERE ($1 IS NULL OR j.status = $1) AND ($2 IS NULL OR {alias}.id < $2)
             ORDER BY {alias}.id DESC LIMIT $3"
        ))
        .bind(status.map(jobs::JobStatus::as_str))
        .bind(page.before())
        .bind(page.fetch())
        .fetch_all(self.pool())
        .await?;
        let items = rows.iter().map(decode).collect::<StoreResult<_>>()?;
        Ok(Page::of(items, page, id))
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
            "DELETE FROM jobs WHERE id = $1 AND status NOT IN ('queued', 'running')
                AND NOT EXISTS (SELECT 1 FROM models WHERE job_id = $1)
                AND NOT EXISTS (SELECT 1 FROM policies WHERE job_id = $1)
                AND NOT EXISTS (SELECT 1 FROM experiments WHERE job_id = $1)
                AND NOT EXISTS (SELECT 1 FROM studies WHERE job_id = $1)",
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

/// Column `col` of a row, an id (TEXT).
pub(crate) fn uuid_col(row: &AnyRow, col: &str) -> StoreResult<uuid::Uuid> {
    parse_uuid(row.try_get::<&str, _>(col)?)
}

/// Column `col` of a row, an id or NULL.
pub(crate) fn opt_uuid_col(row: &AnyRow, col: &str) -> StoreResult<Option<uuid::Uuid>> {
    row.try_get::<Option<&str>, _>(col)?
        .map(parse_uuid)
        .transpose()
}

/// Column `col` of a row, a timestamp (RFC 3339 TEXT).
pub(crate) fn time_col(row: &AnyRow, col: &str) -> StoreResult<DateTime<Utc>> {
    parse_time(row.try_get::<&str, _>(col)?)
}

/// Column `col` of a row, a JSON document (TEXT) or NULL.
pub(crate) fn json_col(row: &AnyRow, col: &str) -> StoreResult<Option<serde_json::Value>> {
    row.try_get::<Option<String>, _>(col)?
        .map(|s| serde_json::from_str(&s).map_err(StoreError::from))
        .transpose()
}

/// The job a resource row links to (`job_id`) with the status and error
/// its SELECT joins in (`job_status`, `job_error`): models, experiments
/// and studies decode it alike.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JobLink {
    pub id: Option<uuid::Uuid>,
    pub status: Option<jobs::JobStatus>,
    pub error: Option<String>,
}

impl JobLink {
    pub(crate) fn from_row(row: &AnyRow) -> StoreResult<Self> {
        let status: Option<&str> = row.try_get("job_status")?;
        Ok(Self {
            id: opt_uuid_col(row, "job_id")?,
            status: status.and_then(jobs::JobStatus::parse),
            error: row.try_get("job_error")?,
        })
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_pick_their_backend() {
        for url in ["postgres://u@h:5432/db", "postgresql://h/db"] {
            assert_eq!(Backend::of_url(url).unwrap(), Backend::Postgres, "{url}");
        }
        for url in [
            "sqlite://pilcod.db",
            "sqlite:x.db",
            "sqlite::memory:",
            "pilcod.db",
        ] {
            assert_eq!(Backend::of_url(url).unwrap(), Backend::Sqlite, "{url}");
        }
        assert!(matches!(
            Backend::of_url("mysql://h/db"),
            Err(StoreError::UnsupportedUrl(_))
        ));
    }

    #[test]
    fn sqlite_urls_create_a_missing_file_unless_they_name_a_mode() {
        assert_eq!(sqlite_url("sqlite://a.db"), "sqlite://a.db?mode=rwc");
        assert_eq!(sqlite_url("a.db"), "sqlite://a.db?mode=rwc");
        assert_eq!(
            sqlite_url("sqlite://a.db?cache=shared"),
            "sqlite://a.db?cache=shared&mode=rwc"
        );
        assert_eq!(sqlite_url("sqlite://a.db?mode=ro"), "sqlite://a.db?mode=ro");
        assert_eq!(sqlite_url("sqlite::memory:"), "sqlite::memory:");
    }
}
