//! Building and running the service: [`Application::build`] opens and
//! migrates the database and binds the listener; [`Application::run_until_stopped`]
//! runs the API and the worker pool side by side until the stop token is
//! cancelled (SIGTERM or ctrl-c in `pilcod serve`), then stops accepting
//! connections, lets in-flight requests finish, and asks running jobs to
//! stop and go back to the queue, waiting at most the shutdown grace.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::config::{Config, LogFormat};
use crate::http::{self, AppState};
use crate::jobs::worker::{WorkerEnv, run_pool};
use crate::store::Store;

/// A built, not yet running, service.
pub struct Application {
    listener: TcpListener,
    state: AppState,
}

impl Application {
    /// Opens (creating and migrating) the database and binds the address.
    pub async fn build(config: Config) -> anyhow::Result<Self> {
        let tokens = http::auth::Tokens::from_config(&config);
        if !tokens.enabled() && !config.bind.ip().is_loopback() && !config.insecure_no_auth {
            anyhow::bail!(
                "refusing to listen on {} without an API token: set --api-token \
                 (PILCOD_API_TOKEN), or pass --insecure-no-auth to serve it open",
                config.bind
            );
        }
        let store = Store::connect(&config.database_url)
            .await
            .with_context(|| format!("opening database {}", config.database_url))?;
        let listener = TcpListener::bind(config.bind)
            .await
            .with_context(|| format!("binding {}", config.bind))?;
        let config_heavy = config.heavy_requests();
        let config_streams = config.max_event_streams;
        let state = AppState {
            store,
            config: Arc::new(config),
            wake: Arc::new(Notify::new()),
            metrics: http::health::metrics_handle(),
            shutting_down: Arc::new(AtomicBool::new(false)),
            tokens: Arc::new(tokens),
            models: Default::default(),
            heavy: http::limits::Heavy::new(config_heavy),
            event_streams: http::limits::Heavy::event_streams(config_streams),
        };
        Ok(Self { listener, state })
    }

    /// The address actually bound (useful with port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .unwrap_or_else(|_| self.state.config.bind)
    }

    pub fn store(&self) -> &Store {
        &self.state.store
    }

    /// Serves the API and runs the workers until `stop` is cancelled.
    pub async fn run_until_stopped(self, stop: CancellationToken) -> anyhow::Result<()> {
        let Self { listener, state } = self;
        let config = state.config.clone();
        let addr = listener.local_addr()?;
        let workers = config.worker_count();
        let threads = config.job_threads();
        let limits = http::server::ServerLimits {
            header_read_timeout: config.header_read_timeout(),
            keep_alive_timeout: config.keep_alive_timeout(),
            max_connections: http::server::effective_max_connections(config.max_connections),
        };
        if limits.max_connections < config.max_connections {
            warn!(
                wanted = config.max_connections,
                max_connections = limits.max_connections,
                "--max-connections lowered to fit the descriptor limit (ulimit -n) less a reserve"
            );
        }
        info!(%addr, workers, threads, max_connections = limits.max_connections,
            database = %config.database_url, "pilcod serving");

        let app = http::router(state.clone());
        let server_stop = stop.clone();
        let mut server = tokio::spawn(http::server::serve(listener, app, limits, server_stop));
        let env = WorkerEnv {
            store: state.store.clone(),
            config: config.clone(),
            wake: state.wake.clone(),
            models: state.models.clone(),
        };
        let mut pool = tokio::spawn(run_pool(env, workers, stop.clone()));

        let mut server_done = false;
        let mut pool_done = false;
        tokio::select! {
            r = &mut server => {
                server_done = true;
                if let Err(e) = r {
                    warn!(error = %e, "the HTTP server task failed");
                }
            }
            r = &mut pool => {
                pool_done = true;
                if let Err(e) = r {
                    warn!(error = %e, "the worker pool failed");
                }
            }
            _ = stop.cancelled() => {}
        }
        info!("shutting down");
        state.shutting_down.store(true, Ordering::Relaxed);
        stop.cancel();
        let wait = async {
            if !server_done {
                let _ = server.await;
            }
            if !pool_done {
                let _ = pool.await;
            }
        };
        within_grace(config.shutdown_grace(), wait).await;
        state.store.close().await;
        info!("stopped");
        Ok(())
    }
}

/// `pilcod worker`: opens (creating and migrating) the database and runs
/// the worker pool, without the API, until `stop` is cancelled; then asks
/// running jobs to stop and go back to the queue, waiting at most the
/// shutdown grace (later ones are requeued when their lease expires).
pub async fn run_workers(config: Config, stop: CancellationToken) -> anyhow::Result<()> {
    let store = Store::connect(&config.database_url)
        .await
        .with_context(|| format!("opening database {}", config.database_url))?;
    let workers = config.worker_count();
    if workers == 0 {
        anyhow::bail!("pilcod worker needs at least one worker (--workers)");
    }
    let config = Arc::new(config);
    info!(workers, threads = config.job_threads(), process = %crate::jobs::worker::process_name(),
        database = %config.database_url, "pilcod worker running");
    let env = WorkerEnv {
        store: store.clone(),
        config: config.clone(),
        // No API in this process: idle workers are woken by the queue's
        // notifications (PostgreSQL), by their own enqueues (a study's
        // runs) and otherwise find new jobs by polling (SQLite).
        wake: Arc::new(Notify::new()),
        models: Default::default(),
    };
    let mut pool = tokio::spawn(run_pool(env, workers, stop.clone()));
    let pool_done = tokio::select! {
        r = &mut pool => {
            if let Err(e) = r {
                warn!(error = %e, "the worker pool failed");
            }
            true
        }
        _ = stop.cancelled() => false,
    };
    info!("shutting down");
    stop.cancel();
    if !pool_done {
        within_grace(config.shutdown_grace(), async {
            let _ = pool.await;
        })
        .await;
    }
    store.close().await;
    info!("stopped");
    Ok(())
}

/// Waits for `stopping` (servers and workers winding down) at most `grace`;
/// jobs still running then are left to lease expiry.
async fn within_grace(grace: std::time::Duration, stopping: impl std::future::Future<Output = ()>) {
    if tokio::time::timeout(grace, stopping).await.is_err() {
        warn!("shutdown grace elapsed; unfinished jobs will be requeued when their lease expires");
    }
}

/// Cancels `stop` on SIGTERM or ctrl-c.
pub fn stop_on_signals(stop: CancellationToken) {
    tokio::spawn(async move {
        let ctrl_c = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        #[cfg(unix)]
        let term = async {
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(mut s) => {
                    s.recv().await;
                }
                Err(_) => std::future::pending::<()>().await,
            }
        };
        #[cfg(not(unix))]
        let term = std::future::pending::<()>();
        tokio::select! {
            _ = ctrl_c => info!("ctrl-c received"),
            _ = term => info!("SIGTERM received"),
        }
        stop.cancel();
    });
}

/// Starts tracing to stderr: `RUST_LOG` filters (default `info`), the format
/// is text or JSON lines.
pub fn init_tracing(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .try_init(),
    };
}
