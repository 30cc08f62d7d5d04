//! What the workers share ([`WorkerEnv`]), apart from the pool that runs
//! them, so that the job kinds' modules need nothing of the pool.

use std::sync::Arc;

use tokio::sync::Notify;

use crate::config::Config;
use crate::store::Store;

/// What the workers share.
#[derive(Debug, Clone)]
pub struct WorkerEnv {
    pub store: Store,
    pub config: Arc<Config>,
    /// Notified when a job is enqueued, so idle workers claim it at once.
    pub wake: Arc<Notify>,
    /// Models built by jobs, shared with the API for predictions.
    pub models: super::models::ModelCache,
}
