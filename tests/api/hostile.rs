//! Hostile clients cannot starve the others (issue 14, item 3), on the real
//! server over real sockets: a client whose headers never finish and an
//! idle keep-alive connection are closed after their timeouts; connections
//! over the cap (or past the descriptor limit) are refused with a 503 and
//! one log line; a full heavy-endpoint limiter answers 503 + `Retry-After`;
//! a computation whose request timed out or whose client left stops and
//! frees its slot; concurrent large uploads are bounded, and one upload's
//! peak memory is at most twice its body.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::helpers::{TestApp, spawn_app_with};

/// Reads until the peer closes (Ok(0)) or resets; the time it took.
async fn time_to_close(stream: &mut TcpStream, limit: Duration) -> Duration {
    let start = Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(limit, stream.read(&mut buf)).await {
            Err(_) => panic!("connection still open after {limit:?}"),
            Ok(Ok(0)) | Ok(Err(_)) => return start.elapsed(),
            Ok(Ok(_)) => continue,
        }
    }
}

/// Reads one HTTP/1.1 response with a Content-Length body.
async fn read_response(stream: &mut TcpStream) -> String {
    let mut data = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        if let Some(end) = data.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&data[..end]).to_lowercase();
            let len: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .map(|v| v.trim().parse().unwrap())
                .unwrap_or(0);
            if data.len() >= end + 4 + len {
                return String::from_utf8_lossy(&data[..end + 4 + len]).to_string();
            }
        }
        let n = tokio::time::timeout(Duration::from_secs(10), stream.read(&mut buf))
            .await
            .expect("response in time")
            .expect("read");
        assert!(
            n > 0,
            "closed mid-response: {}",
            String::from_utf8_lossy(&data)
        );
        data.extend_from_slice(&buf[..n]);
    }
}

#[tokio::test]
async fn slow_headers_and_silent_sockets_are_closed_after_the_header_timeout() {
    let app = spawn_app_with(|c| {
        c.header_read_timeout_secs = 1;
        c.keep_alive_timeout_secs = 30;
    })
    .await;
    // Headers that never finish (slowloris): one byte a while, never the blank line.
    let mut slow = TcpStream::connect(app.addr).await.unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let trickle = async {
        for _ in 0..3 {
            tokio::time::sleep(Duration::from_millis(300)).await;
            if slow.write_all(b"X").await.is_err() {
                break;
            }
        }
    };
    trickle.await;
    let t = time_to_close(&mut slow, Duration::from_secs(10)).await;
    // A socket that sends nothing at all.
    let mut silent = TcpStream::connect(app.addr).await.unwrap();
    let start = Instant::now();
    time_to_close(&mut silent, Duration::from_secs(10)).await;
    let silent_t = start.elapsed();
    assert!(
        silent_t >= Duration::from_millis(900) && silent_t < Duration::from_secs(5),
        "silent socket closed after {silent_t:?}"
    );
    assert!(
        t < Duration::from_secs(5),
        "slow headers closed after {t:?}"
    );
    // Meanwhile an ordinary client is served.
    let (s, _) = app.get("/healthz").await;
    assert_eq!(s, 200);
    app.shutdown().await;
}

#[tokio::test]
async fn an_idle_keep_alive_connection_is_closed_after_the_keep_alive_timeout() {
    let app = spawn_app_with(|c| {
        c.header_read_timeout_secs = 30;
        c.keep_alive_timeout_secs = 1;
    })
    .await;
    let mut conn = TcpStream::connect(app.addr).await.unwrap();
    for _ in 0..2 {
        // Two requests on the same connection: it is kept alive between them.
        conn.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            .await
            .unwrap();
        let r = read_response(&mut conn).await;
        assert!(r.starts_with("HTTP/1.1 200"), "{r}");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let t = time_to_close(&mut conn, Duration::from_secs(10)).await;
    assert!(
        t >= Duration::from_millis(500) && t < Duration::from_secs(5),
        "idle keep-alive connection closed after {t:?}"
    );
    app.shutdown().await;
}

/// The real binary with its stderr lines collected.
struct Server {
    child: Child,
    addr: String,
    lines: Arc<Mutex<Vec<String>>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_server(db: &str, args: &[&str], nofile: Option<u64>) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pilcod"));
    cmd.args(["serve", "--bind", "127.0.0.1:0", "--log-format", "json"])
        .args(["--workers", "1"])
        .args(args)
        .env("PILCOD_DATABASE_URL", db)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if let Some(n) = nofile {
        use std::os::unix::process::CommandExt;
        // SAFETY: setrlimit is async-signal-safe; nothing else runs in the child here.
        unsafe {
            cmd.pre_exec(move || {
                let r = libc::rlimit {
                    rlim_cur: n,
                    rlim_max: n,
                };
                if libc::setrlimit(libc::RLIMIT_NOFILE, &r) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    let mut child = cmd.spawn().expect("start pilcod");
    let stderr = child.stderr.take().unwrap();
    let lines = Arc::new(Mutex::new(Vec::new()));
    let (tx, rx) = std::sync::mpsc::channel();
    let sink = lines.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if let Ok(v) = serde_json::from_str::<Value>(&line)
                && v["message"] == "pilcod serving"
            {
                let _ = tx.send(v["addr"].as_str().unwrap_or_default().to_string());
            }
            sink.lock().unwrap().push(line);
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(300))
        .expect("pilcod reported its address");
    Server { child, addr, lines }
}

impl Server {
    fn count(&self, needle: &str) -> usize {
        self.lines
            .lock()
            .unwrap()
            .iter()
            .filter(|l| l.contains(needle))
            .count()
    }

    fn memory_kib(&self, field: &str) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        status
            .lines()
            .find_map(|l| l.strip_prefix(field))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or_else(|| panic!("{field} in /proc status"))
    }
}

/// Holds `n` connections open with unfinished headers.
async fn hold_connections(addr: &str, n: usize) -> Vec<TcpStream> {
    let mut held = Vec::new();
    for _ in 0..n {
        let mut s = TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\n").await.unwrap();
        held.push(s);
    }
    held
}

/// Over-cap connections get a 503 (or, at worst, are closed) at once.
async fn assert_refused(addr: &str) {
    let mut s = TcpStream::connect(addr).await.unwrap();
    let _ = s
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await;
    let mut buf = Vec::new();
    let r = tokio::time::timeout(Duration::from_secs(3), s.read_to_end(&mut buf)).await;
    assert!(r.is_ok(), "an over-cap connection was left hanging");
    let text = String::from_utf8_lossy(&buf);
    assert!(
        text.is_empty() || text.starts_with("HTTP/1.1 503"),
        "over-cap answer: {text}"
    );
    if !text.is_empty() {
        assert!(text.to_lowercase().contains("retry-after: 1"), "{text}");
        let body: Value = serde_json::from_str(text.split("\r\n\r\n").nth(1).unwrap()).unwrap();
        assert_eq!(body["error"]["code"], "busy");
    }
}

async fn healthz_ok(addr: &str, within: Duration) {
    let client = reqwest::Client::new();
    let start = Instant::now();
    loop {
        if let Ok(r) = client
            .get(format!("http://{addr}/healthz"))
            .timeout(Duration::from_secs(2))
            .send()
            .await
            && r.status() == 200
        {
            return;
        }
        assert!(
            start.elapsed() < within,
            "healthz not answering after {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn connections_over_the_cap_are_refused_with_one_log_line() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("cap.db").display());
    let server = start_server(
        &db,
        &["--max-connections", "4", "--header-read-timeout-secs", "2"],
        None,
    );
    let held = hold_connections(&server.addr, 4).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    for _ in 0..20 {
        assert_refused(&server.addr).await;
    }
    // The slow connections are cut at the header timeout; then healthz answers.
    healthz_ok(&server.addr, Duration::from_secs(10)).await;
    drop(held);
    assert_eq!(
        server.count("connection limit reached"),
        1,
        "{:?}",
        server.lines.lock().unwrap()
    );
    assert_eq!(server.count("accepting a connection failed"), 0);
}

#[tokio::test]
async fn descriptor_exhaustion_is_refused_cleanly_not_an_accept_error_flood() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("fds.db").display());
    // 128 descriptors: the default cap (1024) is lowered to 128 − 64.
    let server = start_server(&db, &["--header-read-timeout-secs", "3"], Some(128));
    assert_eq!(server.count("--max-connections lowered"), 1);
    // More half-sent requests than the server has descriptors for.
    let held = hold_connections(&server.addr, 150).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_refused(&server.addr).await;
    healthz_ok(&server.addr, Duration::from_secs(15)).await;
    drop(held);
    let lines = server.lines.lock().unwrap().clone();
    assert_eq!(
        lines
            .iter()
            .filter(|l| l.contains("connection limit reached"))
            .count(),
        1,
        "{lines:?}"
    );
    assert_eq!(
        lines
            .iter()
            .filter(|l| l.contains("accepting a connection failed"))
            .count(),
        0,
        "{lines:?}"
    );
    assert!(
        !lines.iter().any(|l| l.contains("Too many open files")),
        "{lines:?}"
    );
}

/// A dataset of `n` pseudo-random transitions and a standard model
/// imported on it (no training); returns the model id.
async fn big_model(app: &TestApp, n: usize) -> String {
    let ds = app.create_dataset().await;
    let mut r = 12345u64;
    let mut next = || {
        r = r
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (r >> 11) as f64 / (1u64 << 53) as f64
    };
    let ts: Vec<Value> = (0..n)
        .map(|_| {
            let (v, th, u) = (next() * 4.0 - 2.0, next() * 6.0 - 3.0, next() * 6.0 - 3.0);
            json!({"state": [v, th], "action": [u],
                   "next_state": [v + 0.1 * (u - 4.9 * th.sin()), th + 0.1 * v]})
        })
        .collect();
    let (s, b) = app
        .post(
            &format!("/v1/datasets/{ds}/rollouts"),
            &json!({ "transitions": ts }),
        )
        .await;
    assert_eq!(s, 201, "{b}");
    let m = app.import_standard_model(&ds).await;
    m["id"].as_str().unwrap().to_string()
}

fn one_step() -> Value {
    json!({"input": {"mean": [0.1, 0.2, 1.0], "cov": [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.0]]}})
}

fn horizon(h: usize) -> Value {
    json!({"initial": {"mean": [0.1, 0.2], "cov": [[0.01, 0.0], [0.0, 0.01]]},
           "horizon": h, "actions": vec![vec![0.5]; h]})
}

/// Polls a one-step prediction until it is answered 200; how long it took.
async fn time_until_served(app: &TestApp, model: &str) -> Duration {
    let start = Instant::now();
    loop {
        let (s, b) = app
            .post(&format!("/v1/models/{model}/predict"), &one_step())
            .await;
        if s == 200 {
            return start.elapsed();
        }
        assert_eq!(s, 503, "{b}");
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "slot never freed"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test]
async fn a_full_heavy_limiter_answers_503_and_abandoned_computations_stop() {
    let app = spawn_app_with(|c| {
        c.max_heavy_requests = Some(1);
        c.request_timeout_secs = 5;
        c.max_horizon = 5000;
    })
    .await;
    let model = big_model(&app, 1500).await;
    // Loads (rebuilds) the model once, and says what one step costs here.
    let (s, b) = app
        .post(&format!("/v1/models/{model}/predict"), &one_step())
        .await;
    assert_eq!(s, 200, "{b}");
    let t = Instant::now();
    let (s, b) = app
        .post(&format!("/v1/models/{model}/predict"), &horizon(4))
        .await;
    assert_eq!(s, 200, "{b}");
    let step = t.elapsed() / 4;
    let full = step * 5000;
    // Freed within a few steps of the abandonment (the flag is read before each).
    let prompt = (step * 5).max(Duration::from_secs(3));
    assert!(
        full > Duration::from_secs(15),
        "a horizon-5000 prediction takes only {full:?} here: the test needs a bigger model"
    );

    // 1. The request timeout: 408, and the slot is back well before the
    //    computation would have ended.
    let client = app.client.clone();
    let url = app.url(&format!("/v1/models/{model}/predict"));
    let long = tokio::spawn(async move {
        let r = client.post(url).json(&horizon(5000)).send().await.unwrap();
        let status = r.status().as_u16();
        (
            status,
            r.json::<Value>().await.unwrap_or(Value::Null),
            Instant::now(),
        )
    });
    tokio::time::sleep(Duration::from_millis(500)).await;
    // Meanwhile the one slot is taken: 503 + Retry-After in the error shape.
    let r = app
        .client
        .post(app.url(&format!("/v1/models/{model}/predict")))
        .json(&one_step())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 503);
    assert_eq!(r.headers()["retry-after"], "1");
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["error"]["code"], "busy", "{b}");
    let (s, b, at) = long.await.unwrap();
    assert_eq!(s, 408, "{b}");
    assert_eq!(b["error"]["code"], "timeout");
    let freed = time_until_served(&app, &model).await + at.elapsed();
    assert!(
        freed < prompt,
        "slot freed {freed:?} after the 408 (full run {full:?})"
    );

    // 2. The client goes away: the computation stops too.
    let quitter = reqwest::Client::builder()
        .timeout(Duration::from_millis(700))
        .build()
        .unwrap();
    let r = quitter
        .post(app.url(&format!("/v1/models/{model}/predict")))
        .json(&horizon(5000))
        .send()
        .await;
    assert!(r.is_err(), "the client gave up first");
    drop(quitter);
    let gone = Instant::now();
    let freed = time_until_served(&app, &model).await.max(gone.elapsed());
    assert!(
        freed < prompt,
        "slot freed {freed:?} after the client left (full run {full:?})"
    );
    let metrics = app
        .client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("pilcod_heavy_requests_abandoned_total 2"),
        "{metrics}"
    );
    app.shutdown().await;
}

#[tokio::test]
async fn concurrent_large_uploads_are_bounded() {
    let app = spawn_app_with(|c| c.max_upload_buffer_bytes = 3 << 20).await;
    let ds = app.create_dataset().await;
    let path = format!("/v1/datasets/{ds}/rollouts");
    // A 2 MiB upload whose body is still arriving holds 2 MiB of the 3.
    let mut slow = TcpStream::connect(app.addr).await.unwrap();
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        2 << 20
    );
    slow.write_all(head.as_bytes()).await.unwrap();
    slow.write_all(b"{\"states\": [").await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    // A second one does not fit: 503 + Retry-After, before its body is read.
    let big = vec![b' '; 2 << 20];
    let r = app
        .client
        .post(app.url(&path))
        .header("content-type", "application/json")
        .body(big)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 503);
    assert_eq!(r.headers()["retry-after"], "1");
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["error"]["code"], "busy");
    // Small uploads are not held up.
    let (s, b) = app.post(&path, &crate::helpers::trajectory(5, 1)).await;
    assert_eq!(s, 201, "{b}");
    // Once the slow upload is gone, large ones fit again.
    drop(slow);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut body = crate::helpers::trajectory(40, 2).to_string();
    body.push_str(&" ".repeat(2 << 20));
    let (s, b) = app.post_raw(&path, body).await;
    assert_eq!(s, 201, "{b}");
    app.shutdown().await;
}

#[tokio::test]
async fn an_uploads_peak_memory_is_at_most_twice_its_body() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("mem.db").display());
    let server = start_server(&db, &[], None);
    let client = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let r = client
        .post(format!("{base}/v1/datasets"))
        .json(&crate::helpers::pendulum_dataset())
        .send()
        .await
        .unwrap();
    let ds: Value = r.json().await.unwrap();
    let ds = ds["id"].as_str().unwrap().to_string();
    // 400 000 transitions, numbers as a client's float formatting writes them.
    let mut body = String::from("{\"transitions\": [");
    for i in 0..400_000u64 {
        let x = (i as f64 * 0.618).sin();
        if i > 0 {
            body.push(',');
        }
        body.push_str(&format!(
            "{{\"state\": [{x}, {}], \"action\": [{}], \"next_state\": [{}, {}]}}",
            x * 0.5,
            (x * 2.0).clamp(-3.0, 3.0),
            x * 0.9,
            x * 0.4
        ));
    }
    body.push_str("]}");
    let before = server.memory_kib("VmHWM:");
    let size = body.len() as u64;
    let r = client
        .post(format!("{base}/v1/datasets/{ds}/rollouts"))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201, "{}", r.text().await.unwrap());
    let peak = server.memory_kib("VmHWM:");
    let grew = (peak.saturating_sub(before)) * 1024;
    assert!(
        grew <= 2 * size,
        "peak RSS grew by {} MB for a {} MB body",
        grew >> 20,
        size >> 20
    );
}
