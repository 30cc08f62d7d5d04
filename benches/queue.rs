//! The job queue on SQLite and on PostgreSQL (issue 15, "Speed"): through
//! the real [`Store`] (each simulated worker process has a `Store` of its
//! own: its own pool and write turn, as separate processes would),
//!
//! 1. claim latency on an idle queue: `Q_WORKERS` (4) workers each call
//!    `claim_next_job` every `Q_POLL_MS` (25 ms; the service polls every
//!    250 ms) for `Q_IDLE_SECS` (10 s); p50 / p99 / max of one call;
//! 2. throughput: `Q_JOBS` (1000) trivial jobs queued, then the workers
//!    claim and complete them (`complete_tx` with a tiny result, in its
//!    own write transaction, as a job's commit is) until the queue is
//!    empty; jobs per second, and a check that each job succeeded once.
//!    On PostgreSQL twice, in turn: with the claim as it is (one `FOR
//!    UPDATE SKIP LOCKED` statement, no global lock) and as it was before
//!    (the same statement inside a write transaction holding the global
//!    advisory lock, after a read), so the two are measured under the same
//!    load of this shared machine;
//! 3. claim latency after an enqueue: `Q_WORKERS` idle workers, each with
//!    a `Store` of its own, wait in the service's own wait
//!    (`jobs::worker::next_job`: a wake-up or the 250 ms idle poll) while
//!    another `Store` enqueues `Q_WAKE_JOBS` (40) jobs, one every 100–400
//!    ms; from the start of the enqueue call to a worker's claim, p50 /
//!    p99 / max. SQLite polls (no other process can wake its workers); on
//!    PostgreSQL once polling only (as before LISTEN/NOTIFY) and once with
//!    each worker's process listening (`forward_queue_notifications`).
//!
//! SQLite runs on a fresh file in a temporary directory; PostgreSQL on a
//! fresh database created on the cluster `PILCOD_TEST_DATABASE_URL` names
//! (skipped without it). `scripts/bench-queue.sh` starts a throwaway
//! cluster and runs this:
//!
//!     scripts/bench-queue.sh                    # dev profile
//!     cargo bench --profile dev --bench queue   # with PILCOD_TEST_DATABASE_URL set by hand
//!
//! Under `cargo test --all-targets` (no `--bench` argument) it runs a
//! smoke version (20 jobs, 1 s idle) on the backends available.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use pilcod::jobs::worker;
use pilcod::store::jobs::{self, JobStatus, Parent};
use pilcod::store::{Backend, Store};
use pilcod::store::{PageRequest, StoreError};
use serde_json::json;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() as f64 - 1.0)).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// A fresh PostgreSQL database on the cluster of `base` (its URL).
async fn pg_database(base: &str) -> String {
    use sqlx::Connection;
    let mut conn = sqlx::PgConnection::connect(base).await.expect("connect");
    let db = format!("pilcod_bench_{}", uuid::Uuid::now_v7().simple());
    sqlx::query(&format!("CREATE DATABASE {db}"))
        .execute(&mut conn)
        .await
        .expect("CREATE DATABASE");
    let (url, _) = base.split_once('?').unwrap_or((base, ""));
    let authority = url.find("://").map_or(0, |i| i + 3);
    let root = url[authority..]
        .find('/')
        .map_or(url, |i| &url[..authority + i]);
    format!("{root}/{db}")
}

async fn bench(
    name: &str,
    url: &str,
    workers: usize,
    jobs_n: usize,
    idle: Duration,
    poll: Duration,
    wake_jobs: usize,
) {
    let mut stores = Vec::new();
    for _ in 0..workers {
        stores.push(Store::connect(url).await.expect("connect"));
    }

    // 1. Idle claims.
    let mut tasks = Vec::new();
    for (w, store) in stores.iter().enumerate() {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let end = Instant::now() + idle;
            while Instant::now() < end {
                let t = Instant::now();
                let got = store
                    .claim_next_job(&format!("bench/w{w}"), 60_000)
                    .await
                    .expect("claim");
                lat.push(t.elapsed().as_secs_f64() * 1e3);
                assert!(got.is_none(), "the queue is idle");
                tokio::time::sleep(poll).await;
            }
            lat
        }));
    }
    let mut lat: Vec<f64> = Vec::new();
    for t in tasks {
        lat.extend(t.await.unwrap());
    }
    lat.sort_by(f64::total_cmp);
    println!(
        "{name}: idle claim, {workers} workers polling every {} ms: n = {}, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        poll.as_millis(),
        lat.len(),
        pct(&lat, 50.0),
        pct(&lat, 99.0),
        lat.last().copied().unwrap_or(f64::NAN)
    );

    // 2. Claim + complete throughput.
    throughput(name, &stores, jobs_n, false).await;
    if stores[0].backend() == Backend::Postgres {
        throughput(name, &stores, jobs_n, true).await;
    }

    // 3. Claim latency after an enqueue.
    wake_latency(name, url, workers, wake_jobs, false).await;
    if stores[0].backend() == Backend::Postgres {
        wake_latency(name, url, workers, wake_jobs, true).await;
    }
    for s in &stores {
        s.close().await;
    }
}

/// Part 2: `jobs_n` trivial jobs claimed and completed by one worker per
/// store; `locked`: claimed as before this item 2 ([`claim_locked`]).
async fn throughput(name: &str, stores: &[Store], jobs_n: usize, locked: bool) {
    let workers = stores.len();
    let kind = if locked { "bench-locked" } else { "bench" };
    let how = if locked {
        "under the global lock, as before"
    } else {
        "one statement"
    };
    for i in 0..jobs_n {
        stores[0]
            .enqueue_job(kind, &json!({ "i": i }), 3)
            .await
            .expect("enqueue");
    }
    let done = Arc::new(AtomicUsize::new(0));
    let start = Instant::now();
    let mut tasks = Vec::new();
    for (w, store) in stores.iter().enumerate() {
        let store = store.clone();
        let done = done.clone();
        tasks.push(tokio::spawn(async move {
            let worker = format!("bench/w{w}");
            let mut claim_ms = Vec::new();
            loop {
                let t = Instant::now();
                let claimed = if locked {
                    claim_locked(&store, &worker).await
                } else {
                    store
                        .claim_next_job(&worker, 60_000)
                        .await
                        .expect("claim")
                        .map(|j| j.id)
                };
                let Some(job) = claimed else {
                    break;
                };
                claim_ms.push(t.elapsed().as_secs_f64() * 1e3);
                let mut tx = store.begin_write().await.expect("begin");
                match jobs::complete_tx(&mut tx, job, &worker, &json!({"ok": true}), None).await {
                    Ok(()) => tx.commit().await.expect("commit"),
                    Err(StoreError::Conflict(m)) => panic!("lost a held job: {m}"),
                    Err(e) => panic!("{e}"),
                }
                done.fetch_add(1, Ordering::Relaxed);
            }
            claim_ms
        }));
    }
    let mut claim_ms = Vec::new();
    for t in tasks {
        claim_ms.extend(t.await.unwrap());
    }
    let secs = start.elapsed().as_secs_f64();
    claim_ms.sort_by(f64::total_cmp);
    let n = done.load(Ordering::Relaxed);
    assert_eq!(n, jobs_n, "every job done once");
    let page = stores[0]
        .list_jobs(
            Some(JobStatus::Succeeded),
            Some(kind),
            Parent::Any,
            None,
            &PageRequest {
                limit: jobs_n as i64 + 1,
                before: None,
            },
        )
        .await
        .expect("list");
    assert_eq!(page.items.len(), jobs_n, "every job succeeded");
    assert!(
        page.items.iter().all(|j| j.attempts == 1),
        "each claimed once"
    );
    println!(
        "{name}: {jobs_n} trivial jobs claimed ({how}) + completed by {workers} workers in {secs:.2} s: {:.0} jobs/s (claim under load p50 {:.2} ms, p99 {:.2} ms)",
        n as f64 / secs,
        pct(&claim_ms, 50.0),
        pct(&claim_ms, 99.0)
    );
}

/// The claim as it was before the global lock left it: a read, then the
/// same `UPDATE … FOR UPDATE SKIP LOCKED` in a write transaction, which
/// on PostgreSQL takes the global advisory lock first.
async fn claim_locked(store: &Store, worker: &str) -> Option<uuid::Uuid> {
    let queued: Option<i64> =
        sqlx::query_scalar("SELECT 1 FROM jobs WHERE status = 'queued' LIMIT 1")
            .fetch_optional(store.pool())
            .await
            .expect("read");
    queued?;
    let now = pilcod::store::now_text();
    let mut tx = store.begin_write().await.expect("begin");
    let id: Option<String> = sqlx::query_scalar(
        "UPDATE jobs SET status = 'running', attempts = attempts + 1, lease_owner = $1,
                worker = $1, lease_expires_at_ms = $2, started_at = COALESCE(started_at, $3),
                updated_at = $3
         WHERE id = (SELECT id FROM jobs WHERE status = 'queued' ORDER BY rowid LIMIT 1
                     FOR UPDATE SKIP LOCKED)
         RETURNING id",
    )
    .bind(worker)
    .bind(pilcod::store::now_ms() + 60_000)
    .bind(&now)
    .fetch_optional(&mut *tx)
    .await
    .expect("claim");
    tx.commit().await.expect("commit");
    id.map(|id| uuid::Uuid::parse_str(&id).expect("id"))
}

/// Part 3: `workers` idle workers (each a `Store`, a wake-up and, with
/// `listen`, the queue's listener of its own, as a worker process has)
/// waiting in `next_job` while another `Store` enqueues `n` jobs; the
/// time from each enqueue call's start to its claim.
async fn wake_latency(name: &str, url: &str, workers: usize, n: usize, listen: bool) {
    let stop = CancellationToken::new();
    let claims = Arc::new(std::sync::Mutex::new(Vec::<(uuid::Uuid, Instant)>::new()));
    let mut stores = Vec::new();
    let mut tasks = Vec::new();
    for w in 0..workers {
        let store = Store::connect(url).await.expect("connect");
        let wake = Arc::new(Notify::new());
        if listen {
            tasks.push(tokio::spawn(worker::forward_queue_notifications(
                store.clone(),
                wake.clone(),
                stop.clone(),
            )));
        }
        let (s, stop, claims) = (store.clone(), stop.clone(), claims.clone());
        tasks.push(tokio::spawn(async move {
            let name = format!("wake/w{w}");
            while let Some(job) =
                worker::next_job(&s, &name, Duration::from_secs(60), &wake, &stop).await
            {
                claims.lock().unwrap().push((job.id, Instant::now()));
            }
        }));
        stores.push(store);
    }
    // Let the listeners start listening (and the workers go idle).
    tokio::time::sleep(Duration::from_millis(500)).await;
    let enqueuer = Store::connect(url).await.expect("connect");
    let mut sent = std::collections::HashMap::new();
    for i in 0..n {
        tokio::time::sleep(Duration::from_millis(100 + (i as u64 * 137) % 300)).await;
        let t0 = Instant::now();
        let id = enqueuer
            .enqueue_job("wake", &json!({ "i": i }), 3)
            .await
            .expect("enqueue");
        sent.insert(id, t0);
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while claims.lock().unwrap().len() < n && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    stop.cancel();
    for t in tasks {
        t.await.unwrap();
    }
    let claims = claims.lock().unwrap().clone();
    assert_eq!(claims.len(), n, "every job claimed once");
    let mut lat: Vec<f64> = claims
        .iter()
        .map(|(id, t1)| t1.duration_since(sent[id]).as_secs_f64() * 1e3)
        .collect();
    lat.sort_by(f64::total_cmp);
    println!(
        "{name}: claim after enqueue, {workers} idle workers, {}: n = {}, p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        if listen {
            "woken by LISTEN/NOTIFY (poll as fallback)"
        } else {
            "polling every 250 ms"
        },
        lat.len(),
        pct(&lat, 50.0),
        pct(&lat, 99.0),
        lat.last().copied().unwrap_or(f64::NAN)
    );
    enqueuer.close().await;
    for s in &stores {
        s.close().await;
    }
}

#[tokio::main]
async fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let workers = env_or("Q_WORKERS", 4) as usize;
    let (jobs_n, idle) = if full {
        (
            env_or("Q_JOBS", 1000) as usize,
            Duration::from_secs(env_or("Q_IDLE_SECS", 10)),
        )
    } else {
        (20, Duration::from_secs(1))
    };
    let poll = Duration::from_millis(env_or("Q_POLL_MS", 25));
    let wake_jobs = env_or("Q_WAKE_JOBS", if full { 40 } else { 5 }) as usize;
    println!(
        "load average before: {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );

    let dir = tempfile::tempdir().expect("temp dir");
    let sqlite = format!("sqlite://{}", dir.path().join("queue.db").display());
    bench("sqlite", &sqlite, workers, jobs_n, idle, poll, wake_jobs).await;

    match std::env::var("PILCOD_TEST_DATABASE_URL") {
        Ok(base) if !base.is_empty() => {
            let url = pg_database(&base).await;
            bench("postgres", &url, workers, jobs_n, idle, poll, wake_jobs).await;
        }
        _ => println!("postgres: skipped (PILCOD_TEST_DATABASE_URL is not set)"),
    }
}
