//! Configuration: one [`Config`] for `pilcod serve`, every flag also an
//! environment variable `PILCOD_*` (flags win over the environment).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// The command line.
#[derive(Debug, Parser)]
#[command(
    name = "pilcod",
    version,
    about = "GP dynamics models with known relations and PILCO policy search, as a service"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP API and the job workers (`--workers 0`: the API only).
    Serve(Config),
    /// Run job workers only, no API: they claim jobs from the same database
    /// as a `pilcod serve` (SQLite: processes on this machine sharing the
    /// file). Takes serve's options; those of the API (bind, tokens,
    /// request limits) have no effect. SIGTERM or ctrl-c releases their
    /// leases.
    Worker(Config),
    /// Run one learning experiment on a built-in simulated system and print its report.
    Experiment(ExperimentCli),
    /// Compare model methods over many seeds (the paper's Fig. 4 and 5): runs, summary.json, SVG figures.
    Study(crate::study::StudyArgs),
    /// Print the OpenAPI document (the committed `api/openapi.json`).
    Openapi,
}

/// Arguments of `pilcod experiment`, passed through to the experiment runner.
#[derive(Debug, Args)]
pub struct ExperimentCli {
    /// Everything after `experiment`, e.g. `pendulum --method integral --iterations 10 --seed 1`.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line, for log collectors.
    Json,
}

/// Everything `pilcod serve` needs.
#[derive(Debug, Clone, Args)]
pub struct Config {
    /// Database URL: `sqlite://FILE` (the file is created if missing) or
    /// `postgres://USER@HOST:PORT/DB` (a database many machines share; it
    /// must exist). Either is migrated on start.
    #[arg(
        long,
        env = "PILCOD_DATABASE_URL",
        default_value = "sqlite://pilcod.db"
    )]
    pub database_url: String,

    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "PILCOD_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,

    /// Number of job workers (default: the number of cores; 0 with `serve`:
    /// the API only, jobs left to `pilcod worker` processes).
    #[arg(long, env = "PILCOD_WORKERS")]
    pub workers: Option<usize>,

    /// Threads each job's numerics may use: GP outputs trained at once,
    /// policy starts optimised at once, moment-matching pairs split
    /// (results do not depend on it). Default: the cores shared among the
    /// workers, at least 1, so that workers × threads ≤ cores.
    #[arg(long, env = "PILCOD_THREADS")]
    pub threads: Option<usize>,

    /// Log format.
    #[arg(long, env = "PILCOD_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,

    /// How long a claimed job's lease lasts without a heartbeat, in seconds.
    #[arg(long, env = "PILCOD_LEASE_SECS", default_value_t = 30)]
    pub lease_secs: u64,

    /// How often expired leases are looked for, in seconds.
    #[arg(long, env = "PILCOD_REQUEUE_INTERVAL_SECS", default_value_t = 10)]
    pub requeue_interval_secs: u64,

    /// Attempts a job gets before an expired lease fails it.
    #[arg(long, env = "PILCOD_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: u32,

    /// Least time between two progress writes of one job, in milliseconds.
    #[arg(long, env = "PILCOD_PROGRESS_INTERVAL_MS", default_value_t = 500)]
    pub progress_interval_ms: u64,

    /// Largest accepted request body, in bytes (rollout uploads can be tens of MB).
    #[arg(long, env = "PILCOD_MAX_BODY_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_body_bytes: usize,

    /// Requests taking longer than this are answered 408, in seconds.
    #[arg(long, env = "PILCOD_REQUEST_TIMEOUT_SECS", default_value_t = 120)]
    pub request_timeout_secs: u64,

    /// A connection must send a request's complete headers within this
    /// many seconds of its first byte; slower ones are closed.
    #[arg(long, env = "PILCOD_HEADER_READ_TIMEOUT_SECS", default_value_t = 10)]
    pub header_read_timeout_secs: u64,

    /// A connection with no request in flight and nothing received for this
    /// many seconds (a fresh one that sends nothing, or an idle keep-alive
    /// one) is closed.
    #[arg(long, env = "PILCOD_KEEP_ALIVE_TIMEOUT_SECS", default_value_t = 60)]
    pub keep_alive_timeout_secs: u64,

    /// Most connections open at once (further ones get 503 and are closed;
    /// one log line per minute says so). Lowered at start to what the
    /// process's descriptor limit leaves after a reserve of 64.
    #[arg(long, env = "PILCOD_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,

    /// Most heavy synchronous computations (predictions, policy actions) at
    /// once; more get 503 with `Retry-After` (default: the number of cores).
    #[arg(long, env = "PILCOD_MAX_HEAVY_REQUESTS")]
    pub max_heavy_requests: Option<usize>,

    /// Most job event streams (`GET /v1/jobs/{id}/events`, the dashboard's
    /// live updates) open at once; more get 503 with `Retry-After`. Each
    /// open stream reads its job from the database at the progress rate.
    #[arg(long, env = "PILCOD_MAX_EVENT_STREAMS", default_value_t = 256)]
    pub max_event_streams: usize,

    /// Most request-body bytes buffered at once over all requests whose body
    /// is larger than 1 MiB (or of unknown length); a large upload beyond
    /// it gets 503 with `Retry-After`.
    #[arg(long, env = "PILCOD_MAX_UPLOAD_BUFFER_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_upload_buffer_bytes: usize,

    /// Longest prediction or optimisation horizon accepted.
    #[arg(long, env = "PILCOD_MAX_HORIZON", default_value_t = 500)]
    pub max_horizon: usize,

    /// Most transitions one upload (trajectory or batch) may hold.
    #[arg(
        long,
        env = "PILCOD_MAX_UPLOAD_TRANSITIONS",
        default_value_t = 1_000_000
    )]
    pub max_upload_transitions: usize,

    /// Most transitions a full (non-sparse) GP may be trained on.
    #[arg(long, env = "PILCOD_MAX_TRAINING_POINTS", default_value_t = 3000)]
    pub max_training_points: usize,

    /// Largest state or action dimension of a dataset.
    #[arg(long, env = "PILCOD_MAX_DIM", default_value_t = 64)]
    pub max_dim: usize,

    /// Most learning-loop iterations an experiment may ask for.
    #[arg(long, env = "PILCOD_MAX_ITERATIONS", default_value_t = 50)]
    pub max_iterations: usize,

    /// Where study jobs keep their run files while they run (one folder per
    /// study, so a requeued study resumes from its finished runs); default:
    /// `<database file>.studies` beside the SQLite file (with PostgreSQL:
    /// `pilcod.studies` in the system's temporary directory, on each
    /// machine: run files are a worker's local scratch, the records that
    /// count are in the database).
    #[arg(long, env = "PILCOD_STUDIES_DIR")]
    pub studies_dir: Option<PathBuf>,

    /// Bearer token clients must send (`Authorization: Bearer <token>`) on
    /// /v1; several: repeat the flag or separate them with commas. Without
    /// any token the API is open, and only a loopback address is served
    /// unless --insecure-no-auth is given.
    #[arg(
        long,
        env = "PILCOD_API_TOKEN",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub api_token: Vec<Secret>,

    /// Bearer tokens that may only read (GET and HEAD; anything else 403).
    #[arg(
        long,
        env = "PILCOD_READ_ONLY_TOKEN",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub read_only_token: Vec<Secret>,

    /// Serve without any token even on a non-loopback address.
    #[arg(long, env = "PILCOD_INSECURE_NO_AUTH")]
    pub insecure_no_auth: bool,

    /// /metrics needs a token too (by default it is open, like /healthz).
    #[arg(long, env = "PILCOD_METRICS_AUTH")]
    pub metrics_auth: bool,

    /// /docs and /api/openapi.json need a token too.
    #[arg(long, env = "PILCOD_DOCS_AUTH")]
    pub docs_auth: bool,

    /// Keep a study's run folder after its summary is stored (or it is
    /// cancelled), for inspection; by default it is removed then.
    #[arg(long, env = "PILCOD_KEEP_STUDY_RUNS")]
    pub keep_study_runs: bool,

    /// Most learning iterations one study may ask for in all
    /// (seeds × runs per seed × iterations).
    #[arg(long, env = "PILCOD_MAX_STUDY_ITERATIONS", default_value_t = 3000)]
    pub max_study_iterations: usize,

    /// Seconds to wait for running jobs to stop on shutdown before leaving
    /// them to lease expiry.
    #[arg(long, env = "PILCOD_SHUTDOWN_GRACE_SECS", default_value_t = 10)]
    pub shutdown_grace_secs: u64,
}

impl Config {
    /// Defaults for tests and embedding: a database URL and port 0.
    pub fn for_database(database_url: impl Into<String>) -> Self {
        let cli = Cli::parse_from(["pilcod", "serve", "--bind", "127.0.0.1:0"]);
        let Command::Serve(mut c) = cli.command else {
            unreachable!("parsed as serve")
        };
        c.database_url = database_url.into();
        c
    }

    /// Workers to run: the flag, or the number of cores.
    pub fn worker_count(&self) -> usize {
        self.workers.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
    }

    /// Threads per job: the flag (at least 1), or cores / workers (at
    /// least 1).
    pub fn job_threads(&self) -> usize {
        match self.threads {
            Some(t) => t.max(1),
            None => {
                let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
                (cores / self.worker_count().max(1)).max(1)
            }
        }
    }

    pub fn lease(&self) -> Duration {
        Duration::from_secs(self.lease_secs.max(1))
    }

    /// Heartbeats come three times per lease.
    pub fn heartbeat(&self) -> Duration {
        self.lease() / 3
    }

    pub fn progress_interval(&self) -> Duration {
        Duration::from_millis(self.progress_interval_ms)
    }

    pub fn requeue_interval(&self) -> Duration {
        Duration::from_secs(self.requeue_interval_secs.max(1))
    }

    pub fn request_timeout(&self) -> Duration {
        Duration::from_secs(self.request_timeout_secs.max(1))
    }

    pub fn header_read_timeout(&self) -> Duration {
        Duration::from_secs(self.header_read_timeout_secs.max(1))
    }

    pub fn keep_alive_timeout(&self) -> Duration {
        Duration::from_secs(self.keep_alive_timeout_secs.max(1))
    }

    /// Heavy computations at once: the flag (at least 1), or the cores.
    pub fn heavy_requests(&self) -> usize {
        self.max_heavy_requests
            .unwrap_or_else(|| {
                std::thread::available_parallelism()
                    .map(|n| n.get())
                    .unwrap_or(1)
            })
            .max(1)
    }

    /// The studies' folder: the flag, or `<database file>.studies` beside
    /// the SQLite file (the system's temporary directory for an in-memory
    /// database).
    pub fn studies_dir(&self) -> PathBuf {
        if let Some(d) = &self.studies_dir {
            return d.clone();
        }
        let url = self.database_url.as_str();
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            return std::env::temp_dir().join("pilcod.studies");
        }
        let path = url
            .strip_prefix("sqlite://")
            .or_else(|| url.strip_prefix("sqlite:"))
            .unwrap_or(url);
        let path = path.split('?').next().unwrap_or(path);
        if path.is_empty() || path.contains(":memory:") {
            return std::env::temp_dir().join("pilcod.studies");
        }
        PathBuf::from(format!("{path}.studies"))
    }

    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs(self.shutdown_grace_secs)
    }
}

/// A bearer token as configured: its `Debug` never shows it (a logged or
/// printed `Config` leaks nothing), and `--help` hides its environment value.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// The token itself, for hashing (`http::auth`).
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(<redacted>)")
    }
}

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self(s.to_string()))
    }
}

impl From<&str> for Secret {
    fn from(s: &str) -> Self {
        Self(s.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn serve(args: &[&str]) -> Config {
        let mut all = vec!["pilcod", "serve"];
        all.extend_from_slice(args);
        let Command::Serve(c) = Cli::parse_from(all).command else {
            unreachable!("parsed as serve")
        };
        c
    }

    // Tokens given on the command line never show in Debug (a logged
    // Config), and are still what authentication hashes.
    #[test]
    fn tokens_are_redacted_in_debug() {
        let c = serve(&[
            "--api-token",
            "s3cr3t-full,second",
            "--read-only-token",
            "r34d",
        ]);
        let shown = format!("{c:?}");
        for t in ["s3cr3t-full", "second", "r34d"] {
            assert!(!shown.contains(t), "{t} leaked: {shown}");
        }
        assert_eq!(c.api_token[0].expose(), "s3cr3t-full");
        assert_eq!(c.api_token[1].expose(), "second");
        assert_eq!(c.read_only_token[0].expose(), "r34d");
    }

    #[test]
    fn job_threads_share_the_cores_among_the_workers() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        // Default: workers × threads ≤ cores, at least one thread.
        for workers in [1, 2, cores, 2 * cores + 1] {
            let c = serve(&["--workers", &workers.to_string()]);
            let t = c.job_threads();
            assert!(
                t >= 1 && (t == 1 || workers * t <= cores),
                "{workers} workers: {t}"
            );
            assert_eq!(t, (cores / workers).max(1));
        }
        // The flag wins; 0 counts as 1.
        assert_eq!(serve(&["--threads", "3"]).job_threads(), 3);
        assert_eq!(serve(&["--threads", "0"]).job_threads(), 1);
    }
}
