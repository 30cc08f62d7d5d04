//! Write latency under training load (issue 14, item 5): starts the real
//! server (the `pilcod` binary, `pilcod serve`) on a loopback port with a
//! fresh SQLite file and `--workers N`, queues N model trainings big
//! enough to keep every worker busy, waits until all N run, then times,
//! one request at a time, a one-rollout `POST /v1/datasets/{id}/rollouts`
//! (10 steps) and a `GET /v1/jobs/{id}` of a running training job. Prints
//! p50 / p99 / max of each with the load average, and whether all N
//! workers were still training at the end; then cancels the jobs and
//! stops the server (SIGTERM).
//!
//! Run (the dev profile: no release build of the dependencies needed):
//!
//!     cargo bench --profile dev --bench write_latency
//!     cargo bench --bench write_latency                 # release
//!
//! Knobs (environment): `WL_WORKERS` (2), `WL_REQUESTS` (300 of each),
//! `WL_PAUSE_MS` between requests (10), `WL_TRANSITIONS` each training
//! sees (1200), `WL_SERVER` another `pilcod` binary to start (e.g. an
//! older build, for a before/after comparison). The targets: p99 < 50 ms for the POST and < 20 ms
//! for the GET while all workers train. Under `cargo test --all-targets`
//! (no `--bench` argument) it runs a 20-request smoke version with one
//! worker.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

/// CPU seconds (user + system) the process `pid` has used so far.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

struct Server {
    child: Child,
    base: String,
    _dir: tempfile::TempDir,
}

impl Server {
    fn start(workers: u64) -> Server {
        let dir = tempfile::tempdir().expect("temp dir");
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let db = format!("sqlite://{}", dir.path().join("pilcod.db").display());
        let exe =
            std::env::var("WL_SERVER").unwrap_or_else(|_| env!("CARGO_BIN_EXE_pilcod").to_string());
        let mut child = Command::new(exe)
            .args(["serve", "--bind", &format!("127.0.0.1:{port}")])
            .args(["--database-url", &db, "--workers", &workers.to_string()])
            .args(["--threads", "1", "--log-format", "json"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start pilcod serve");
        // Forward the server's warnings, so a failure shows.
        let err = child.stderr.take().expect("stderr");
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("server: {line}");
            }
        });
        Server {
            child,
            base: format!("http://127.0.0.1:{port}"),
            _dir: dir,
        }
    }

    fn stop(mut self) {
        // SAFETY: kill(2) on the pid of the child we started.
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        let _ = self.child.wait();
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn summary(name: &str, mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(f64::total_cmp);
    let (p50, p99) = (percentile(&ms, 0.5), percentile(&ms, 0.99));
    println!(
        "{name:<32} n = {:>4}  p50 {p50:>7.2} ms  p99 {p99:>7.2} ms  max {:>7.2} ms",
        ms.len(),
        ms[ms.len() - 1]
    );
    (p50, p99)
}

/// A pseudo-pendulum trajectory of `t` steps (as the API tests'), seeded.
fn trajectory(t: usize, seed: u64) -> Value {
    let mut s = [0.0f64, 0.0];
    let mut states = vec![s.to_vec()];
    let mut actions = Vec::new();
    let mut r = seed.wrapping_mul(6364136223846793005) | 1;
    for _ in 0..t {
        r = r
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let u = ((r >> 11) as f64 / (1u64 << 53) as f64) * 6.0 - 3.0;
        s[0] += 0.1 * (u - 4.9 * s[1].sin() - 0.1 * s[0]);
        s[1] += 0.1 * s[0];
        states.push(s.to_vec());
        actions.push(vec![u]);
    }
    json!({"states": states, "actions": actions})
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let bench = std::env::args().any(|a| a == "--bench");
    let workers = if bench { env_or("WL_WORKERS", 2) } else { 1 };
    let requests = if bench {
        env_or("WL_REQUESTS", 300)
    } else {
        20
    };
    let requests = requests as usize;
    let pause = Duration::from_millis(env_or("WL_PAUSE_MS", 10));
    let transitions = env_or("WL_TRANSITIONS", 1200) as usize;

    let server = Server::start(workers);
    let client = reqwest::Client::new();
    let base = server.base.clone();
    let url = |p: &str| format!("{base}{p}");
    let t0 = Instant::now();
    while client
        .get(url("/readyz"))
        .send()
        .await
        .ok()
        .map(|r| r.status().as_u16())
        != Some(200)
    {
        assert!(t0.elapsed() < Duration::from_secs(30), "server not ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let post = |p: String, body: Value| {
        let c = client.clone();
        async move {
            let r = c.post(p).json(&body).send().await.expect("POST");
            let s = r.status().as_u16();
            (s, r.json::<Value>().await.unwrap_or(Value::Null))
        }
    };
    let (s, ds) = post(
        url("/v1/datasets"),
        json!({"name": "load", "state_dim": 2, "action_dim": 1, "dt": 0.1,
               "angle_states": [1], "action_bounds": [3.0]}),
    )
    .await;
    assert_eq!(s, 201, "{ds}");
    let ds = ds["id"].as_str().unwrap().to_string();
    let rollouts = url(&format!("/v1/datasets/{ds}/rollouts"));
    let (s, b) = post(rollouts.clone(), trajectory(transitions, 1)).await;
    assert_eq!(s, 201, "{b}");
    // Trainings that outlast the measurement (cancelled at the end).
    let mut jobs = Vec::new();
    for _ in 0..workers {
        let (s, b) = post(
            url("/v1/models"),
            json!({"dataset_id": ds, "method": "standard",
                   "training": {"max_iters": 2000, "max_evaluations": 5000, "restarts": 10}}),
        )
        .await;
        assert_eq!(s, 202, "{b}");
        jobs.push(b["job"]["id"].as_str().unwrap().to_string());
    }
    let running = || {
        let c = client.clone();
        let u = url("/v1/jobs?status=running");
        async move {
            let v: Value = c.get(u).send().await.unwrap().json().await.unwrap();
            v["items"].as_array().map_or(0, Vec::len) as u64
        }
    };
    let t0 = Instant::now();
    while running().await < workers {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "workers did not start"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let pid = server.child.id();
    let cpu0 = cpu_seconds(pid);
    println!(
        "write_latency: {workers} workers training, {requests} requests of each, load average {}",
        load_average()
    );
    let body = trajectory(10, 2);
    let job_url = match jobs.first() {
        Some(j) => url(&format!("/v1/jobs/{j}")),
        None => url(&format!("/v1/datasets/{ds}")),
    };
    let (mut post_ms, mut get_ms) = (Vec::new(), Vec::new());
    let started = Instant::now();
    for i in 0..requests {
        let t = Instant::now();
        let r = client.post(&rollouts).json(&body).send().await.unwrap();
        let s = r.status().as_u16();
        let _ = r.bytes().await;
        post_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(s, 201, "POST {i}");
        tokio::time::sleep(pause).await;
        let t = Instant::now();
        let r = client.get(&job_url).send().await.unwrap();
        let s = r.status().as_u16();
        let _ = r.bytes().await;
        get_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(s, 200, "GET {i}");
        tokio::time::sleep(pause).await;
    }
    let wall = started.elapsed().as_secs_f64();
    let still = running().await;
    let cpu = cpu0.zip(cpu_seconds(pid)).map(|(a, b)| b - a);
    summary("POST one rollout (10 steps)", post_ms);
    summary("GET /v1/jobs/{id}", get_ms);
    println!(
        "{wall:.1} s, server CPU {} s, load average {}, workers still training at the end: {still}/{workers}",
        cpu.map_or("?".into(), |c| format!("{c:.1}")),
        load_average()
    );
    for j in &jobs {
        let _ = client
            .post(url(&format!("/v1/jobs/{j}/cancel")))
            .send()
            .await;
    }
    server.stop();
}
