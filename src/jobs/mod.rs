//! The durable job queue and the worker pool (DESIGN.md "Jobs").
//!
//! - [`queue`]: the small trait the workers need of a queue, implemented by
//!   the [`Store`](crate::store::Store) on SQLite or PostgreSQL (where
//!   many machines' workers share the queue; the claim is `FOR UPDATE
//!   SKIP LOCKED`).
//! - [`worker`]: N workers claiming jobs, heartbeating their leases and
//!   writing progress at a bounded rate, running the CPU work on dedicated
//!   threads (never on the async runtime), and a reaper that requeues jobs
//!   whose lease expired.
//! - [`context`]: the cancellation flag and progress slot the numerics see.
//! - one module per job kind: load inputs, compute, commit the result and
//!   the job's status in one transaction.

pub mod context;
pub mod env;
pub mod experiments;
pub mod handlers;
pub mod models;
pub mod policies;
pub mod queue;
pub mod studies;
pub mod train;
pub mod worker;

use std::fmt;

pub use context::{Interruption, JobContext};

/// The kinds of job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobKind {
    /// Train a dynamics model (payload: model id).
    TrainModel,
    /// Optimise a policy on a model.
    OptimizePolicy,
    /// Run a learning loop on a built-in simulator.
    Experiment,
    /// Run a study (many learning loops) on a built-in simulator: fans out
    /// into one `study_run` child per run, then aggregates them.
    Study,
    /// One run of a study (payload: study id and run index).
    StudyRun,
}

impl JobKind {
    pub const ALL: [JobKind; 5] = [
        JobKind::TrainModel,
        JobKind::OptimizePolicy,
        JobKind::Experiment,
        JobKind::Study,
        JobKind::StudyRun,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::TrainModel => "train_model",
            JobKind::OptimizePolicy => "optimize_policy",
            JobKind::Experiment => "experiment",
            JobKind::Study => "study",
            JobKind::StudyRun => "study_run",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

impl fmt::Display for JobKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How a job run that did not fail ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Done {
    /// Its result and the succeeded status are committed.
    Completed,
    /// It enqueued children and parked until they finish
    /// ([`crate::store::jobs::wait_for_children_tx`]); the last one to
    /// finish queues it again.
    Waiting { children: usize },
}

/// How a job run can end other than in success.
#[derive(Debug)]
pub enum JobError {
    /// The numerics stopped because the context asked them to.
    Stopped,
    /// The worker no longer holds the job (its lease expired and it was
    /// requeued); nothing was committed.
    Lost,
    /// The job cannot succeed (bad data, numerical failure); the message is
    /// shown to the client as the job's error.
    Failed(String),
    /// A fault of ours (storage, a panic): logged in full, the client sees a
    /// generic message.
    Internal(anyhow::Error),
}

impl From<crate::store::StoreError> for JobError {
    fn from(e: crate::store::StoreError) -> Self {
        match e {
            crate::store::StoreError::Conflict(_) => JobError::Lost,
            crate::store::StoreError::CancelRequested(_) => JobError::Stopped,
            other => JobError::Internal(other.into()),
        }
    }
}

impl From<crate::core::CoreError> for JobError {
    fn from(e: crate::core::CoreError) -> Self {
        match e {
            crate::core::CoreError::Cancelled => JobError::Stopped,
            other => JobError::Failed(other.to_string()),
        }
    }
}

/// Decodes a stored JSON value (a job's payload, a row's spec) as `T`; one
/// that does not decode is an internal error naming `what`. Every job
/// handler reads its payload through it.
pub(crate) fn decode<T: serde::de::DeserializeOwned>(
    what: &str,
    v: &serde_json::Value,
) -> Result<T, JobError> {
    serde_json::from_value(v.clone())
        .map_err(|e| JobError::Internal(anyhow::anyhow!("{what}: {e}")))
}

/// Runs CPU-heavy work on a dedicated OS thread, carrying the current
/// tracing span, and awaits its result without blocking the runtime. A
/// panic becomes an internal error. The thread is not joined at process
/// exit, so shutdown never waits on a long computation.
pub async fn run_cpu<T, F>(name: &str, f: F) -> Result<T, JobError>
where
    T: Send + 'static,
    F: FnOnce() -> Result<T, JobError> + Send + 'static,
{
    let span = tracing::Span::current();
    let (tx, rx) = tokio::sync::oneshot::channel();
    std::thread::Builder::new()
        .name(format!("pilcod-{name}"))
        .spawn(move || {
            let _enter = span.enter();
            let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
            let _ = tx.send(out);
        })
        .map_err(|e| JobError::Internal(anyhow::anyhow!("spawning a job thread: {e}")))?;
    match rx.await {
        Ok(Ok(r)) => r,
        Ok(Err(panic)) => {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(JobError::Internal(anyhow::anyhow!(
                "job thread panicked: {msg}"
            )))
        }
        Err(_) => Err(JobError::Internal(anyhow::anyhow!("job thread vanished"))),
    }
}
