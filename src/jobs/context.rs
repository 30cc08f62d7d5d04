//! What a running job's numerics see of the queue: a cancellation flag to
//! check between iterations and a progress slot to write into. Both are
//! plain atomics/mutexes, so the numerics (on their own thread) never touch
//! the database; the worker's heartbeat copies progress out at a bounded rate.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crate::store::jobs::Progress;

/// Why the worker asked a job to stop before it ended (the optimiser's own
/// end of a run is [`crate::core::optimize::StopReason`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interruption {
    /// A client asked (`POST /v1/jobs/{id}/cancel`).
    Cancelled,
    /// The server is shutting down: the job goes back to the queue.
    Shutdown,
    /// The lease was lost (another worker may hold the job now).
    LeaseLost,
}

#[derive(Debug, Default)]
struct Inner {
    /// Shared with numerics that take a plain flag (GP training's).
    stop: Arc<AtomicBool>,
    reason: Mutex<Option<Interruption>>,
    progress: Mutex<Option<Progress>>,
    /// Bumped on every progress update, so the heartbeat writes only news.
    version: AtomicU64,
}

/// A cheap, cloneable handle shared by the worker and the job's numerics.
#[derive(Debug, Clone, Default)]
pub struct JobContext {
    inner: Arc<Inner>,
}

impl JobContext {
    pub fn new() -> Self {
        Self::default()
    }

    /// True once the job should stop; the numerics check this between iterations.
    pub fn should_stop(&self) -> bool {
        self.inner.stop.load(Ordering::Relaxed)
    }

    /// Asks the job to stop (the first reason given wins).
    pub fn stop(&self, reason: Interruption) {
        if let Ok(mut r) = self.inner.reason.lock() {
            r.get_or_insert(reason);
        }
        self.inner.stop.store(true, Ordering::Relaxed);
    }

    /// The stop flag itself, for numerics that watch an `AtomicBool`.
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.inner.stop.clone()
    }

    pub fn interruption(&self) -> Option<Interruption> {
        self.inner.reason.lock().ok().and_then(|r| *r)
    }

    /// Records the latest progress (cheap; written out by the heartbeat).
    /// A step beyond `of` is reported as `of`: a budget can be overrun by
    /// the last line search's evaluations, and progress never shows more
    /// than 100 %.
    pub fn report(&self, stage: &str, step: u64, of: Option<u64>, value: Option<f64>) {
        let value = value.filter(|v| v.is_finite());
        let step = of.map_or(step, |of| step.min(of));
        if let Ok(mut p) = self.inner.progress.lock() {
            *p = Some(Progress {
                stage: stage.to_string(),
                step,
                of,
                value,
            });
        }
        self.inner.version.fetch_add(1, Ordering::Relaxed);
    }

    /// The latest progress and its version number.
    pub fn latest(&self) -> (u64, Option<Progress>) {
        let v = self.inner.version.load(Ordering::Relaxed);
        let p = self.inner.progress.lock().ok().and_then(|p| p.clone());
        (v, p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Progress never reports step > of (and a step without `of` is kept).
    #[test]
    fn progress_never_passes_its_total() {
        let ctx = JobContext::new();
        ctx.report("optimising", 412, Some(400), Some(1.0));
        let (_, p) = ctx.latest();
        let p = p.unwrap();
        assert_eq!((p.step, p.of), (400, Some(400)));
        ctx.report("optimising", 12, Some(400), None);
        assert_eq!(ctx.latest().1.unwrap().step, 12);
        ctx.report("runs", 7, None, None);
        assert_eq!(ctx.latest().1.unwrap().step, 7);
    }
}
