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

use pilcod::store::Store;
use pilcod::store::jobs::{self, JobStatus, Parent};
use pilcod::store::{PageRequest, StoreError};
use serde_json::json;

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
    for i in 0..jobs_n {
        stores[0]
            .enqueue_job("bench", &json!({ "i": i }), 3)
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
                let Some(job) = store.claim_next_job(&worker, 60_000).await.expect("claim") else {
                    break;
                };
                claim_ms.push(t.elapsed().as_secs_f64() * 1e3);
                let mut tx = store.begin_write().await.expect("begin");
                match jobs::complete_tx(&mut tx, job.id, &worker, &json!({"ok": true}), None).await
                {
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
            Some("bench"),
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
        "{name}: {jobs_n} trivial jobs claimed + completed by {workers} workers in {secs:.2} s: {:.0} jobs/s (claim under load p50 {:.2} ms, p99 {:.2} ms)",
        n as f64 / secs,
        pct(&claim_ms, 50.0),
        pct(&claim_ms, 99.0)
    );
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
    println!(
        "load average before: {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );

    let dir = tempfile::tempdir().expect("temp dir");
    let sqlite = format!("sqlite://{}", dir.path().join("queue.db").display());
    bench("sqlite", &sqlite, workers, jobs_n, idle, poll).await;

    match std::env::var("PILCOD_TEST_DATABASE_URL") {
        Ok(base) if !base.is_empty() => {
            let url = pg_database(&base).await;
            bench("postgres", &url, workers, jobs_n, idle, poll).await;
        }
        _ => println!("postgres: skipped (PILCOD_TEST_DATABASE_URL is not set)"),
    }
}
