//! Starting a test server and talking to it.

use std::net::SocketAddr;
use std::time::Duration;

use pilcod::config::Config;
use pilcod::startup::Application;
use pilcod::store::Store;
use serde_json::{Value, json};
use tempfile::TempDir;
use tokio_util::sync::CancellationToken;

pub struct TestApp {
    pub addr: SocketAddr,
    pub client: reqwest::Client,
    pub store: Store,
    pub stop: CancellationToken,
    pub handle: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
    /// Keeps the database file alive for the test's duration.
    #[allow(dead_code)]
    pub dir: TempDir,
}

/// The environment variable naming a PostgreSQL cluster to test on
/// (`postgres://USER@HOST:PORT/DB`, a database the user may create
/// databases from; `.ci/run` starts a throwaway one and sets it).
pub const PG_ENV: &str = "PILCOD_TEST_DATABASE_URL";

/// Whether the suite runs on PostgreSQL ([`PG_ENV`] is set).
pub fn on_postgres() -> bool {
    std::env::var(PG_ENV).is_ok_and(|v| !v.is_empty())
}

/// A fresh database for one test, as a URL: the SQLite file `name`.db in
/// `dir`, or, when [`PG_ENV`] is set, a database of its own created on
/// that PostgreSQL cluster (so tests stay isolated, as with files; the
/// cluster is throwaway, so they are not dropped).
pub async fn fresh_database(dir: &std::path::Path, name: &str) -> String {
    if !on_postgres() {
        return format!("sqlite://{}", dir.join(format!("{name}.db")).display());
    }
    use sqlx::Connection;
    let base = std::env::var(PG_ENV).unwrap();
    let mut conn = sqlx::PgConnection::connect(&base)
        .await
        .unwrap_or_else(|e| panic!("{PG_ENV}={base}: {e}"));
    let db = format!("pilcod_{name}_{}", uuid::Uuid::now_v7().simple());
    sqlx::query(&format!("CREATE DATABASE {db}"))
        .execute(&mut conn)
        .await
        .expect("CREATE DATABASE");
    let _ = conn.close().await;
    // The same server and user, the new database (any ?options kept).
    let (url, query) = base.split_once('?').unwrap_or((&base, ""));
    let authority = url.find("://").map_or(0, |i| i + 3);
    let root = match url[authority..].find('/') {
        Some(i) => &url[..authority + i],
        None => url,
    };
    if query.is_empty() {
        format!("{root}/{db}")
    } else {
        format!("{root}/{db}?{query}")
    }
}

/// A server on a fresh database (SQLite, or PostgreSQL when [`PG_ENV`] is
/// set), with `tweak` applied to the default config.
pub async fn spawn_app_with(tweak: impl FnOnce(&mut Config)) -> TestApp {
    let dir = tempfile::tempdir().expect("temp dir");
    let url = fresh_database(dir.path(), "pilcod").await;
    let mut config = Config::for_database(url);
    if on_postgres() {
        // Where the SQLite default puts them, so tests find the run files.
        config.studies_dir = Some(dir.path().join("pilcod.db.studies"));
    }
    config.workers = Some(2);
    config.lease_secs = 5;
    config.progress_interval_ms = 50;
    config.shutdown_grace_secs = 5;
    tweak(&mut config);
    let app = Application::build(config).await.expect("build app");
    let addr = app.local_addr();
    let store = app.store().clone();
    let stop = CancellationToken::new();
    let handle = tokio::spawn(app.run_until_stopped(stop.clone()));
    TestApp {
        addr,
        client: reqwest::Client::new(),
        store,
        stop,
        handle: Some(handle),
        dir,
    }
}

pub async fn spawn_app() -> TestApp {
    spawn_app_with(|_| {}).await
}

/// Sends `request`: its status and JSON body (`null` if it has none).
async fn answer(request: reqwest::RequestBuilder, what: &str) -> (u16, Value) {
    let r = request.send().await.expect(what);
    let status = r.status().as_u16();
    let body = r.json::<Value>().await.unwrap_or(Value::Null);
    (status, body)
}

impl TestApp {
    /// A `train_model` job put straight into the queue (3 attempts): with
    /// no workers it stays queued until cancelled.
    pub async fn queued_job(&self) -> uuid::Uuid {
        self.store
            .enqueue_job("train_model", &json!({}), 3)
            .await
            .unwrap()
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    pub async fn get(&self, path: &str) -> (u16, Value) {
        answer(self.client.get(self.url(path)), "GET").await
    }

    pub async fn post(&self, path: &str, body: &Value) -> (u16, Value) {
        answer(self.client.post(self.url(path)).json(body), "POST").await
    }

    /// POSTs raw bytes as JSON.
    pub async fn post_raw(&self, path: &str, body: impl Into<reqwest::Body>) -> (u16, Value) {
        let request = self
            .client
            .post(self.url(path))
            .header("content-type", "application/json")
            .body(body);
        answer(request, "POST").await
    }

    /// Creates the pendulum-like test dataset (D = 2, U = 1, angle state 1,
    /// pair (1, 0)) and returns its id.
    pub async fn create_dataset(&self) -> String {
        let (status, body) = self.post("/v1/datasets", &pendulum_dataset()).await;
        assert_eq!(status, 201, "{body}");
        body["id"].as_str().expect("id").to_string()
    }

    /// Imports a standard model on dataset `ds` of the pendulum-like shape
    /// (SE-ARD length-scales 1, signal std 1, noise std 0.01 for both GPs;
    /// ready at once, no worker needed) and returns its JSON.
    pub async fn import_standard_model(&self, ds: &str) -> Value {
        let hyp = json!({"lengthscales": [1.0, 1.0, 1.0, 1.0],
                                     "signal_std": 1.0, "noise_std": 0.01});
        let (s, m) = self
            .post(
                "/v1/models",
                &json!({"dataset_id": ds, "method": "standard",
                                    "hyperparameters": [hyp, hyp]}),
            )
            .await;
        assert_eq!(s, 201, "{m}");
        m
    }

    /// Imports an integral model on dataset `ds` of the pendulum-like shape
    /// with the modelled GP's hyperparameters `hyp` and σ_κ fixed (std
    /// 0.001); ready at once, no worker needed. Its JSON.
    pub async fn import_integral_model(&self, ds: &str, hyp: &Value) -> Value {
        let (s, m) = self
            .post(
                "/v1/models",
                &json!({"dataset_id": ds, "method": "integral", "hyperparameters": [hyp],
                        "sigma_kappa": {"fixed_std": [0.001]}}),
            )
            .await;
        assert_eq!(s, 201, "{m}");
        m
    }

    /// POSTs `body` to `path`, which accepts it as a job (202), and waits
    /// (five minutes at most) for the job to succeed; the finished job.
    pub async fn run_job(&self, path: &str, body: &Value) -> Value {
        let (s, acc) = self.post(path, body).await;
        assert_eq!(s, 202, "{acc}");
        let job = self
            .wait_job(acc["job"]["id"].as_str().unwrap(), Duration::from_secs(300))
            .await;
        assert_eq!(job["status"], "succeeded", "{job}");
        job
    }

    /// Polls a job until it is terminal (or the timeout passes).
    pub async fn wait_job(&self, job_id: &str, timeout: Duration) -> Value {
        let start = std::time::Instant::now();
        loop {
            let (status, job) = self.get(&format!("/v1/jobs/{job_id}")).await;
            assert_eq!(status, 200, "{job}");
            let s = job["status"].as_str().unwrap_or("");
            if matches!(s, "succeeded" | "failed" | "cancelled") {
                return job;
            }
            assert!(
                start.elapsed() < timeout,
                "job {job_id} still {s} after {timeout:?}: {job}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    pub async fn shutdown(mut self) {
        self.stop.cancel();
        if let Some(h) = self.handle.take() {
            let _ = h.await;
        }
    }
}

/// A small learning loop on the simulated pendulum (2 iterations of the
/// integral method, horizon 15, 5 centres, small budgets): the experiment
/// the end-to-end and dashboard tests run.
pub fn small_experiment() -> Value {
    json!({"system": "pendulum", "method": "integral", "iterations": 2, "seed": 3,
           "horizon": 15, "centres": 5,
           "policy_budget": {"line_searches": 5, "evaluations": 12},
           "train_budget": {"line_searches": 30}})
}

pub fn pendulum_dataset() -> Value {
    json!({
        "name": "pendulum",
        "state_dim": 2,
        "action_dim": 1,
        "dt": 0.1,
        "state_names": ["dtheta", "theta"],
        "angle_states": [1],
        "action_bounds": [3.0],
        "position_velocity_pairs": [[1, 0]]
    })
}

/// A deterministic pseudo-pendulum trajectory of `t` steps (semi-implicit
/// Euler of θ̈ = u − 4.9 sin θ − 0.1 θ̇), so that models have structure to learn.
pub fn trajectory(t: usize, seed: u64) -> Value {
    let mut state = [0.0f64, 0.0];
    let mut states = vec![state.to_vec()];
    let mut actions = Vec::new();
    let mut r = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    for _ in 0..t {
        r = r
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let u = ((r >> 11) as f64 / (1u64 << 53) as f64) * 6.0 - 3.0;
        let dt = 0.1;
        let acc = u - 4.9 * state[1].sin() - 0.1 * state[0];
        state[0] += dt * acc;
        state[1] += dt * state[0];
        states.push(state.to_vec());
        actions.push(vec![u]);
    }
    json!({ "states": states, "actions": actions })
}
