//! The queue as the workers see it. The [`Store`] implements it on either
//! backend: on one SQLite file, the processes of one machine share the
//! queue; on PostgreSQL (claims `FOR UPDATE SKIP LOCKED`), worker
//! processes on many machines do. Idle workers are woken in process, on
//! PostgreSQL also by the queue's notifications, and poll it as the
//! fallback (bounded: see `worker`), one statement per poll while it is
//! empty.

use std::future::Future;
use std::time::Duration;

use uuid::Uuid;

use crate::store::jobs::{ClaimedJob, Heartbeat, JobStatus, Progress, Requeued};
use crate::store::{Store, StoreResult};

pub trait JobQueue: Send + Sync {
    /// Claims the oldest queued job atomically, with a lease.
    fn claim_next(
        &self,
        worker: &str,
        lease: Duration,
    ) -> impl Future<Output = StoreResult<Option<ClaimedJob>>> + Send;
    /// Extends the lease, records progress, reports cancellation or loss.
    fn heartbeat(
        &self,
        id: Uuid,
        worker: &str,
        lease: Duration,
        progress: Option<&Progress>,
    ) -> impl Future<Output = StoreResult<Heartbeat>> + Send;
    /// Ends a held job as failed or cancelled.
    fn finish(
        &self,
        id: Uuid,
        worker: &str,
        status: JobStatus,
        error: Option<&str>,
    ) -> impl Future<Output = StoreResult<bool>> + Send;
    /// Gives a held job back without counting the attempt.
    fn release(&self, id: Uuid, worker: &str) -> impl Future<Output = StoreResult<bool>> + Send;
    /// Requeues (or, out of attempts, fails) jobs whose lease expired.
    fn requeue_expired(&self) -> impl Future<Output = StoreResult<Requeued>> + Send;
}

fn ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX / 2)
}

impl JobQueue for Store {
    async fn claim_next(&self, worker: &str, lease: Duration) -> StoreResult<Option<ClaimedJob>> {
        self.claim_next_job(worker, ms(lease)).await
    }

    async fn heartbeat(
        &self,
        id: Uuid,
        worker: &str,
        lease: Duration,
        progress: Option<&Progress>,
    ) -> StoreResult<Heartbeat> {
        self.heartbeat_job(id, worker, ms(lease), progress).await
    }

    async fn finish(
        &self,
        id: Uuid,
        worker: &str,
        status: JobStatus,
        error: Option<&str>,
    ) -> StoreResult<bool> {
        self.finish_job(id, worker, status, error).await
    }

    async fn release(&self, id: Uuid, worker: &str) -> StoreResult<bool> {
        self.release_job(id, worker).await
    }

    async fn requeue_expired(&self) -> StoreResult<Requeued> {
        Store::requeue_expired(self).await
    }
}
