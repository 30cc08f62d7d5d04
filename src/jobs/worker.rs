//! The worker pool: N workers and one lease reaper, all stopped by one
//! cancellation token.
//!
//! A worker claims a job, then runs two things side by side: the job's
//! handler (whose numerics run on a dedicated thread, see
//! [`run_cpu`](super::run_cpu)) and a heartbeat that extends the lease,
//! copies the latest progress to the database at most once per
//! `progress_interval`, and turns a cancellation request, a lost lease or
//! server shutdown into the stop flag the numerics check.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::Notify;

use tokio_util::sync::CancellationToken;
use tracing::{Instrument, error, info, info_span, warn};
use uuid::Uuid;

pub use super::env::WorkerEnv;
use super::queue::JobQueue;
use super::{Done, Interruption, JobContext, JobError, handlers};
use crate::store::Store;
use crate::store::jobs::{ClaimedJob, Heartbeat, JobStatus};

/// How often idle workers look for jobs even without a wake-up. On
/// SQLite this is what finds the jobs another process enqueued (a study's
/// runs, for the worker processes beside the one that fanned it out); on
/// PostgreSQL the queue's notifications wake them at once
/// ([`forward_queue_notifications`]) and this is the fallback (a
/// notification lost while the listener reconnects). An idle poll is one
/// read (SQLite) or one claim statement that matches nothing (PostgreSQL).
pub const IDLE_POLL: Duration = Duration::from_millis(250);

/// Runs the reaper and `n` workers until `shutdown` is cancelled and every
/// worker has stopped (running jobs are asked to stop and are released back
/// to the queue).
pub async fn run_pool(env: WorkerEnv, n: usize, shutdown: CancellationToken) {
    // Workers are named `host/pid.pool/wN`: 8 hex digits drawn per pool, so
    // a restarted process (in a container every pid may be 1), or a second
    // pool in one process, never takes over another's leases.
    let pool = Uuid::now_v7().simple().to_string();
    let pool = format!("{}.{}", process_name(), &pool[pool.len() - 8..]);
    let mut tasks = tokio::task::JoinSet::new();
    tasks.spawn(reaper(env.clone(), shutdown.clone()));
    tasks.spawn(forward_queue_notifications(
        env.store.clone(),
        env.wake.clone(),
        shutdown.clone(),
    ));
    for i in 0..n {
        let name = format!("{pool}/w{i}");
        tasks.spawn(worker_loop(env.clone(), name, shutdown.clone()));
    }
    info!(workers = n, "job workers started");
    while let Some(r) = tasks.join_next().await {
        if let Err(e) = r {
            error!(error = %e, "a worker task ended abnormally");
        }
    }
    info!("job workers stopped");
}

/// This process as lease owners name it: `host/pid`, the host name and
/// the process id.
pub fn process_name() -> &'static str {
    static NAME: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    NAME.get_or_init(|| format!("{}/{}", host_name(), std::process::id()))
}

/// The machine's host name (`gethostname(2)`), or `localhost`.
fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname writes at most
    // that many bytes and the result is cut at the first NUL below.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    match std::str::from_utf8(&buf[..end]) {
        Ok(h) if rc == 0 && !h.is_empty() => h.replace('/', "_"),
        _ => "localhost".into(),
    }
}

/// Requeues expired leases at start and then every `requeue_interval`.
async fn reaper(env: WorkerEnv, shutdown: CancellationToken) {
    loop {
        match env.store.requeue_expired().await {
            Ok(r) => {
                for id in &r.requeued {
                    warn!(job = %id, "lease expired; job requeued");
                }
                for id in &r.failed {
                    warn!(job = %id, "lease expired too often; job failed");
                }
                if !r.requeued.is_empty() {
                    env.wake.notify_waiters();
                }
            }
            Err(e) => warn!(error = %e, "requeueing expired jobs failed"),
        }
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = tokio::time::sleep(env.config.requeue_interval()) => {}
        }
    }
}

/// Wakes this process's idle workers (`wake`) whenever a commit of any
/// process notifies the queue's channel (PostgreSQL LISTEN/NOTIFY, on a
/// connection of its own); returns at once on SQLite, and on `shutdown`.
/// A listener that cannot be opened is retried every few seconds; the
/// workers' poll covers the gap.
pub async fn forward_queue_notifications(
    store: Store,
    wake: Arc<Notify>,
    shutdown: CancellationToken,
) {
    const RETRY: Duration = Duration::from_secs(5);
    loop {
        match store.listen_queue().await {
            Ok(None) => return,
            Ok(Some(mut listener)) => {
                // Jobs queued before it listened: one look.
                wake.notify_waiters();
                loop {
                    tokio::select! {
                        _ = shutdown.cancelled() => return,
                        got = listener.recv() => match got {
                            Ok(()) => wake.notify_waiters(),
                            Err(e) => {
                                warn!(error = %e, "the queue's listener failed; workers poll until it is back");
                                break;
                            }
                        }
                    }
                }
            }
            Err(e) => {
                warn!(error = %e, "listening to the queue failed; workers poll until it works")
            }
        }
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = tokio::time::sleep(RETRY) => {}
        }
    }
}

/// The next job for worker `name`: claimed at once if one is queued, else
/// after waiting for a wake-up (`wake`: an enqueue by this process's API,
/// or a notification of the queue) or the idle poll; `None` on shutdown.
/// The wake-up is armed before the claim looks, so one that comes while
/// it looks is not missed.
pub async fn next_job(
    queue: &impl JobQueue,
    name: &str,
    lease: Duration,
    wake: &Notify,
    shutdown: &CancellationToken,
) -> Option<ClaimedJob> {
    loop {
        if shutdown.is_cancelled() {
            return None;
        }
        let woken = wake.notified();
        tokio::pin!(woken);
        woken.as_mut().enable();
        match queue.claim_next(name, lease).await {
            Ok(Some(job)) => return Some(job),
            Ok(None) => {}
            Err(e) => warn!(worker = %name, error = %e, "claiming a job failed"),
        }
        tokio::select! {
            _ = shutdown.cancelled() => return None,
            _ = &mut woken => {}
            _ = tokio::time::sleep(IDLE_POLL) => {}
        }
    }
}

async fn worker_loop(env: WorkerEnv, name: String, shutdown: CancellationToken) {
    while let Some(job) =
        next_job(&env.store, &name, env.config.lease(), &env.wake, &shutdown).await
    {
        run_one(&env, &name, job, &shutdown).await;
    }
}

async fn run_one(env: &WorkerEnv, worker: &str, job: ClaimedJob, shutdown: &CancellationToken) {
    let span =
        info_span!("job", id = %job.id, kind = %job.kind, attempt = job.attempt, worker = %worker);
    let ctx = JobContext::new();
    let started = Instant::now();
    let heartbeat = tokio::spawn(
        heartbeat_loop(
            env.clone(),
            worker.to_string(),
            job.id,
            ctx.clone(),
            shutdown.clone(),
        )
        .instrument(span.clone()),
    );
    let outcome = handlers::run(env, worker, &job, &ctx)
        .instrument(span.clone())
        .await;
    heartbeat.abort();
    let _enter = span.enter();

    let label = match &outcome {
        Ok(Done::Completed) => {
            info!(seconds = started.elapsed().as_secs_f64(), "job succeeded");
            "succeeded"
        }
        Ok(Done::Waiting { children }) => {
            info!(children, "job waits for its parts");
            // Wake idle workers for the children just enqueued.
            env.wake.notify_waiters();
            "waiting"
        }
        Err(JobError::Stopped) => match ctx.interruption() {
            Some(Interruption::Shutdown) => {
                info!("job released back to the queue for shutdown");
                let _ = env.store.release(job.id, worker).await;
                "released"
            }
            Some(Interruption::LeaseLost) => {
                warn!("job lease lost; leaving it to its new holder");
                "lost"
            }
            Some(Interruption::Cancelled) | None => {
                info!("job cancelled");
                finish(
                    env,
                    worker,
                    job.id,
                    JobStatus::Cancelled,
                    "cancelled by request",
                )
                .await;
                "cancelled"
            }
        },
        Err(JobError::Lost) => {
            warn!("job lease lost before commit; result discarded");
            "lost"
        }
        Err(JobError::Failed(msg)) => {
            info!(error = %msg, "job failed");
            finish(env, worker, job.id, JobStatus::Failed, msg).await;
            "failed"
        }
        Err(JobError::Internal(e)) => {
            error!(error = ?e, "job failed with an internal error");
            finish(
                env,
                worker,
                job.id,
                JobStatus::Failed,
                "internal error (details in the server log)",
            )
            .await;
            "failed"
        }
    };
    metrics::counter!("pilcod_jobs_finished_total", "kind" => job.kind.clone(), "outcome" => label)
        .increment(1);
    metrics::histogram!("pilcod_job_duration_seconds", "kind" => job.kind.clone(), "outcome" => label)
        .record(started.elapsed().as_secs_f64());
}

async fn finish(env: &WorkerEnv, worker: &str, id: Uuid, status: JobStatus, error: &str) {
    match env.store.finish(id, worker, status, Some(error)).await {
        Ok(true) => {}
        Ok(false) => warn!("job was no longer held when finishing it"),
        Err(e) => error!(error = %e, "recording the job's end failed; its lease will expire"),
    }
}

/// Extends the lease every `heartbeat`, writes new progress at most every
/// `progress_interval`, and raises the stop flag on cancellation, lease
/// loss or shutdown. Runs until aborted by the worker.
async fn heartbeat_loop(
    env: WorkerEnv,
    worker: String,
    id: Uuid,
    ctx: JobContext,
    shutdown: CancellationToken,
) {
    let heartbeat_every = env.config.heartbeat();
    let tick = env
        .config
        .progress_interval()
        .min(heartbeat_every)
        .max(Duration::from_millis(10));
    let mut written = 0u64;
    let mut last_beat = Instant::now();
    let mut shutting_down = false;
    loop {
        tokio::select! {
            _ = shutdown.cancelled(), if !shutting_down => {
                shutting_down = true;
                ctx.stop(Interruption::Shutdown);
                continue;
            }
            _ = tokio::time::sleep(tick) => {}
        }
        let (version, progress) = ctx.latest();
        let news = version != written;
        if !news && last_beat.elapsed() < heartbeat_every {
            continue;
        }
        let progress = if news { progress } else { None };
        match env
            .store
            .heartbeat(id, &worker, env.config.lease(), progress.as_ref())
            .await
        {
            Ok(Heartbeat::Held { cancel_requested }) => {
                written = version;
                last_beat = Instant::now();
                if cancel_requested {
                    ctx.stop(Interruption::Cancelled);
                }
            }
            Ok(Heartbeat::Lost) => {
                ctx.stop(Interruption::LeaseLost);
                return;
            }
            Err(e) => warn!(error = %e, "heartbeat failed"),
        }
    }
}
