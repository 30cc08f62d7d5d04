//! What keeps one client from hurting the others at the HTTP layer: the
//! request timeout (408 in the one error shape), the bound on heavy
//! synchronous computations at once (503 + `Retry-After`) with their
//! cancellation when the request is abandoned, and the bound on request
//! bodies buffered at once. The connection-level limits (header-read and
//! keep-alive timeouts, the connection cap) are in [`super::server`].

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::error::{ApiError, ApiResult};

/// Answers 408 when the request (reading its body included) takes longer
/// than `timeout`; the handler's future is dropped (and with it any
/// [`CancelOnDrop`] it holds, which stops its computation).
pub async fn request_timeout(
    State(timeout): State<Duration>,
    req: Request,
    next: Next,
) -> Response {
    match tokio::time::timeout(timeout, next.run(req)).await {
        Ok(response) => response,
        Err(_) => ApiError::Timeout.into_response(),
    }
}

/// Seconds a client told "busy" should wait before retrying.
pub const RETRY_AFTER_SECS: u64 = 1;

/// Bounded slots of a costly kind of request, further requests get 503
/// `busy` with `Retry-After`: the heavy synchronous computations
/// (predictions, policy actions; `--max-heavy-requests`) and the open job
/// event streams (`--max-event-streams`, each reads the database at the
/// job's progress rate).
#[derive(Debug, Clone)]
pub struct Heavy {
    slots: Arc<Semaphore>,
    /// The counter of rejected requests.
    rejected: &'static str,
}

/// One heavy slot, held until the computation's thread ends (not merely
/// until its request is answered or abandoned).
#[derive(Debug)]
pub struct HeavySlot(#[allow(dead_code)] OwnedSemaphorePermit);

impl Heavy {
    /// `slots` heavy computations at once (at least 1).
    pub fn new(slots: usize) -> Self {
        Self::counted(slots, "pilcod_heavy_requests_rejected_total")
    }

    /// `slots` open event streams at once (at least 1).
    pub fn event_streams(slots: usize) -> Self {
        Self::counted(slots, "pilcod_event_streams_rejected_total")
    }

    fn counted(slots: usize, rejected: &'static str) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(slots.max(1))),
            rejected,
        }
    }

    /// A free slot, or 503 `busy` with `Retry-After`.
    pub fn try_slot(&self) -> ApiResult<HeavySlot> {
        match self.slots.clone().try_acquire_owned() {
            Ok(p) => Ok(HeavySlot(p)),
            Err(_) => {
                metrics::counter!(self.rejected).increment(1);
                Err(ApiError::Busy {
                    retry_after_secs: RETRY_AFTER_SECS,
                })
            }
        }
    }

    /// Slots free now.
    pub fn available(&self) -> usize {
        self.slots.available_permits()
    }
}

/// Sets its flag when dropped: a handler holds one while its computation
/// runs on a blocking thread, so that a request dropped by the timeout
/// layer or by hyper (the client went away) stops the computation at its
/// next check.
#[derive(Debug)]
pub struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Runs `f` on a blocking thread holding `slot`; `f` gets a cancellation
/// check that turns true once this future is dropped (request timed out or
/// client gone). The slot is released when `f` returns.
pub async fn compute<R, F>(slot: HeavySlot, f: F) -> ApiResult<R>
where
    R: Send + 'static,
    F: FnOnce(&dyn Fn() -> bool) -> R + Send + 'static,
{
    let flag = Arc::new(AtomicBool::new(false));
    let _guard = CancelOnDrop(flag.clone());
    tokio::task::spawn_blocking(move || {
        let _slot = slot;
        let out = f(&|| flag.load(Ordering::Relaxed));
        if flag.load(Ordering::Relaxed) {
            metrics::counter!("pilcod_heavy_requests_abandoned_total").increment(1);
        }
        out
    })
    .await
    .map_err(ApiError::internal)
}

/// Bodies up to this size are not counted against the upload buffer.
pub const SMALL_BODY_BYTES: usize = 1024 * 1024;

/// The budget of request-body bytes buffered at once (bodies above
/// [`SMALL_BODY_BYTES`] or of unknown length; `--max-upload-buffer-bytes`).
#[derive(Debug, Clone)]
pub struct UploadBudget {
    bytes: Arc<Semaphore>,
    /// What one body may take: `--max-body-bytes`, at most the budget.
    max_body: usize,
    /// The semaphore counts in units of this many bytes (permits are u32).
    unit: usize,
}

impl UploadBudget {
    pub fn new(budget_bytes: usize, max_body: usize) -> Self {
        let unit = 4096;
        let units = (budget_bytes / unit).clamp(1, Semaphore::MAX_PERMITS);
        Self {
            bytes: Arc::new(Semaphore::new(units)),
            max_body: max_body.min(units * unit),
            unit,
        }
    }
}

/// Middleware: a request whose body may exceed [`SMALL_BODY_BYTES`]
/// (by `Content-Length`, or of unknown length) reserves its size (or
/// `--max-body-bytes` when unknown) of the upload budget for as long as it
/// is being handled, or gets 503 `busy` with `Retry-After` when the budget
/// is spent.
pub async fn upload_budget(
    State(budget): State<UploadBudget>,
    req: Request,
    next: Next,
) -> Response {
    let length = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    let chunked = req.headers().contains_key(header::TRANSFER_ENCODING);
    let need = match length {
        Some(n) if n <= SMALL_BODY_BYTES => 0,
        Some(n) => n.min(budget.max_body),
        None if chunked => budget.max_body,
        None => 0,
    };
    if need == 0 {
        return next.run(req).await;
    }
    let units = need.div_ceil(budget.unit) as u32;
    match budget.bytes.clone().try_acquire_many_owned(units) {
        Ok(permit) => {
            let response = next.run(req).await;
            drop(permit);
            response
        }
        Err(_) => {
            metrics::counter!("pilcod_uploads_rejected_total").increment(1);
            ApiError::Busy {
                retry_after_secs: RETRY_AFTER_SECS,
            }
            .into_response()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn dropping_the_computation_cancels_it() {
        let heavy = Heavy::new(1);
        let slot = heavy.try_slot().unwrap();
        assert!(heavy.try_slot().is_err(), "one slot only");
        let (tx, rx) = std::sync::mpsc::channel();
        let fut = compute(slot, move |cancel| {
            let start = std::time::Instant::now();
            while !cancel() {
                assert!(start.elapsed() < Duration::from_secs(10), "never cancelled");
                std::thread::sleep(Duration::from_millis(5));
            }
            tx.send(()).unwrap();
        });
        // Poll it briefly, then drop it, as the timeout layer does.
        let _ = tokio::time::timeout(Duration::from_millis(50), fut).await;
        tokio::task::spawn_blocking(move || rx.recv_timeout(Duration::from_secs(5)))
            .await
            .unwrap()
            .expect("the computation saw the cancel flag");
        // The slot comes back once the thread has ended.
        for _ in 0..100 {
            if heavy.available() == 1 {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        panic!("slot not released");
    }
}
