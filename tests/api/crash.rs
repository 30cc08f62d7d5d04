//! Crash safety: the real binary is killed with SIGKILL in the middle of a
//! job, restarted on the same file, and every acknowledged rollout is there
//! and the job completes (its expired lease is requeued).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::helpers::trajectory;

struct Server {
    child: Child,
    base: String,
}

/// Starts `pilcod serve` on port 0 and reads the bound address from its
/// JSON log.
fn start(db: &str) -> Server {
    let args = ["serve", "--bind", "127.0.0.1:0", "--workers", "1"];
    let (child, ready) = start_process(&args, db, "pilcod serving");
    Server {
        child,
        base: format!("http://{}", ready["addr"].as_str().expect("addr")),
    }
}

/// Starts the real binary with `args` (and JSON logs, 2 s leases, requeues
/// every second) on `db`, and waits for the log line whose message is
/// `ready`; returns the process and that line.
pub(crate) fn start_process(args: &[&str], db: &str, ready: &str) -> (Child, Value) {
    start_process_with(args, db, ready, &[])
}

/// [`start_process`] with more environment variables.
pub(crate) fn start_process_with(
    args: &[&str],
    db: &str,
    ready: &str,
    env: &[(&str, &str)],
) -> (Child, Value) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_pilcod"))
        .args(args)
        .envs(env.iter().copied())
        .args(["--log-format", "json"])
        .env("PILCOD_DATABASE_URL", db)
        .env("PILCOD_LEASE_SECS", "2")
        .env("PILCOD_REQUEUE_INTERVAL_SECS", "1")
        .env("PILCOD_PROGRESS_INTERVAL_MS", "50")
        // The study test compares run files after the jobs succeeded.
        .env("PILCOD_KEEP_STUDY_RUNS", "true")
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start pilcod");
    let stderr = child.stderr.take().expect("stderr");
    let mut lines = BufReader::new(stderr).lines();
    let deadline = Instant::now() + Duration::from_secs(300);
    let line = loop {
        assert!(Instant::now() < deadline, "pilcod did not log {ready:?}");
        let Some(Ok(line)) = lines.next() else {
            panic!("pilcod exited before logging {ready:?}");
        };
        if let Ok(v) = serde_json::from_str::<Value>(&line)
            && v["message"] == ready
        {
            break v;
        }
    };
    // Keep draining the log so the child never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    (child, line)
}

pub(crate) async fn post(c: &reqwest::Client, url: String, body: &Value) -> (u16, Value) {
    let r = c.post(url).json(body).send().await.expect("POST");
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

/// Creates the pendulum-like test dataset on the server at `base`; its id.
async fn post_dataset(c: &reqwest::Client, base: &str) -> String {
    let (st, ds) = post(
        c,
        format!("{base}/v1/datasets"),
        &crate::helpers::pendulum_dataset(),
    )
    .await;
    assert_eq!(st, 201, "{ds}");
    ds["id"].as_str().unwrap().to_string()
}

pub(crate) async fn get(c: &reqwest::Client, url: String) -> (u16, Value) {
    let r = c.get(url).send().await.expect("GET");
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

#[tokio::test]
async fn sigkill_mid_job_loses_nothing_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("crash.db").display());
    let c = reqwest::Client::new();

    let mut s = start(&db);
    let ds = post_dataset(&c, &s.base).await;
    let mut acked = Vec::new();
    for i in 0..12 {
        let (st, r) = post(
            &c,
            format!("{}/v1/datasets/{ds}/rollouts", s.base),
            &trajectory(30, i),
        )
        .await;
        assert_eq!(st, 201, "{r}");
        acked.push(r["id"].as_str().unwrap().to_string());
    }
    // A training job big enough to be caught running.
    let (st, acc) = post(
        &c,
        format!("{}/v1/models", s.base),
        &json!({"dataset_id": ds, "method": "integral", "training": {"max_iters": 400, "restarts": 3}}),
    )
    .await;
    assert_eq!(st, 202, "{acc}");
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    // Kill as soon as it runs (or, if it was very fast, after it finished:
    // the durability checks below hold either way).
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut was_running = false;
    loop {
        let (_, j) = get(&c, format!("{}/v1/jobs/{job}", s.base)).await;
        if j["status"] == "running" {
            was_running = true;
            break;
        }
        if j["status"] == "succeeded" || Instant::now() > deadline {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    s.child.kill().expect("SIGKILL"); // Child::kill sends SIGKILL on Unix.
    s.child.wait().unwrap();

    let mut s = start(&db);
    let (st, list) = get(&c, format!("{}/v1/datasets/{ds}/rollouts", s.base)).await;
    assert_eq!(st, 200);
    let ids: Vec<String> = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap().to_string())
        .collect();
    acked.reverse(); // lists are newest first
    assert_eq!(ids, acked, "every acknowledged rollout survives SIGKILL");

    let deadline = Instant::now() + Duration::from_secs(300);
    let j = loop {
        let (_, j) = get(&c, format!("{}/v1/jobs/{job}", s.base)).await;
        if j["status"] == "succeeded" || j["status"] == "failed" {
            break j;
        }
        assert!(
            Instant::now() < deadline,
            "job did not complete after restart: {j}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(j["status"], "succeeded", "{j}");
    eprintln!("crash test: job was running when killed: {was_running}");
    if was_running {
        assert_eq!(
            j["attempts"], 2,
            "the killed attempt counts, the requeued one finished: {j}"
        );
    }
    let model = j["result"]["model_id"].as_str().unwrap();
    let (st, m) = get(&c, format!("{}/v1/models/{model}", s.base)).await;
    assert_eq!(st, 200);
    assert_eq!(m["status"], "ready", "{m}");
    s.child.kill().unwrap();
    s.child.wait().unwrap();
}

/// SIGTERM: the server stops accepting, shuts down cleanly (exit 0) within
/// the grace period, and what it acknowledged is there after a restart.
#[tokio::test]
async fn sigterm_shuts_down_gracefully() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("term.db").display());
    let c = reqwest::Client::new();
    let mut s = start(&db);
    let ds = post_dataset(&c, &s.base).await;
    let status = Command::new("kill")
        .args(["-TERM", &s.child.id().to_string()])
        .status()
        .expect("kill -TERM");
    assert!(status.success());
    let deadline = Instant::now() + Duration::from_secs(20);
    let exit = loop {
        if let Some(e) = s.child.try_wait().unwrap() {
            break e;
        }
        assert!(Instant::now() < deadline, "pilcod did not stop on SIGTERM");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(exit.success(), "exit status {exit:?}");
    let mut s = start(&db);
    let (st, got) = get(&c, format!("{}/v1/datasets/{ds}", s.base)).await;
    assert_eq!(st, 200, "{got}");
    s.child.kill().unwrap();
    s.child.wait().unwrap();
}

/// The body of a page (a dashboard page: HTML, not JSON).
async fn get_text(c: &reqwest::Client, url: String) -> String {
    c.get(url).send().await.unwrap().text().await.unwrap()
}

/// The parts of study job `job` (its `study_run` jobs).
pub(crate) async fn study_runs(c: &reqwest::Client, base: &str, job: &str) -> Vec<Value> {
    let (st, list) = get(c, format!("{base}/v1/jobs?parent_id={job}&limit=1000")).await;
    assert_eq!(st, 200, "{list}");
    list["items"].as_array().unwrap().clone()
}

/// A study killed (SIGKILL) after some of its runs finished (issue 15:
/// a study fans out into one job per run): the finished runs stay stored
/// and are not recomputed (their jobs keep their first attempt and finish
/// time), the run in progress is retried, the study completes with each
/// run counted once.
#[tokio::test]
async fn sigkill_mid_study_keeps_its_finished_runs() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("study.db").display());
    let c = reqwest::Client::new();
    let mut s = start(&db);
    let (st, acc) = post(
        &c,
        format!("{}/v1/studies", s.base),
        &json!({"system": "pendulum", "methods": ["standard"], "seeds": 4, "iterations": 2,
                "horizon": 15,
                "policy_budget": {"line_searches": 4, "evaluations": 8},
                "train_budget": {"line_searches": 10, "evaluations": 20}}),
    )
    .await;
    assert_eq!(st, 202, "{acc}");
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    let study = acc["study"]["id"].as_str().unwrap().to_string();
    // Kill once a run has finished and before the last has.
    let deadline = Instant::now() + Duration::from_secs(300);
    let finished_before: Vec<Value> = loop {
        let runs = study_runs(&c, &s.base, &job).await;
        let done: Vec<Value> = runs
            .iter()
            .filter(|r| r["status"] == "succeeded")
            .cloned()
            .collect();
        if !done.is_empty() {
            assert!(
                done.len() < 4,
                "every run finished before the kill: {runs:?}"
            );
            break done;
        }
        assert!(Instant::now() < deadline, "{runs:?}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    s.child.kill().expect("SIGKILL");
    s.child.wait().unwrap();

    let mut s = start(&db);
    let j = wait_done(&c, &s, &job).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    assert_eq!(
        j["attempts"], 1,
        "the study's own job was parked, not held: {j}"
    );
    assert_eq!(j["result"]["runs"], 4, "{j}");
    assert_eq!(j["result"]["runs_computed"], 4, "{j}");
    assert_eq!(j["progress"]["step"], 4, "{j}");
    let runs = study_runs(&c, &s.base, &job).await;
    assert_eq!(runs.len(), 4, "one job per run, none added: {runs:?}");
    for r in &runs {
        assert_eq!(r["status"], "succeeded", "{r}");
        assert_eq!(r["kind"], "study_run", "{r}");
        assert_eq!(r["parent_id"], job.as_str(), "{r}");
        assert_eq!(r["result"]["stored"], true, "each run stored once: {r}");
    }
    for before in &finished_before {
        let after = runs.iter().find(|r| r["id"] == before["id"]).unwrap();
        assert_eq!(after["attempts"], 1, "{after}");
        assert_eq!(
            after["finished_at"], before["finished_at"],
            "not recomputed: {after}"
        );
    }
    eprintln!(
        "study crash test: {} of 4 runs finished at the kill; attempts {:?}",
        finished_before.len(),
        runs.iter()
            .map(|r| r["attempts"].as_u64())
            .collect::<Vec<_>>()
    );
    let (st, sum) = get(&c, format!("{}/v1/studies/{study}/summary", s.base)).await;
    assert_eq!(st, 200, "{sum}");
    assert_eq!(sum["groups"][0]["runs"], 4, "{sum}");
    // The top-level list (the dashboard's) holds the study's job, not its runs.
    let (st, all) = get(&c, format!("{}/v1/jobs?limit=1000", s.base)).await;
    assert_eq!(st, 200, "{all}");
    assert_eq!(all["items"].as_array().unwrap().len(), 5, "{all}");
    let (st, top) = get(&c, format!("{}/v1/jobs?top_level=true", s.base)).await;
    assert_eq!(st, 200, "{top}");
    let top = top["items"].as_array().unwrap();
    assert_eq!(top.len(), 1, "{top:?}");
    assert_eq!(top[0]["id"], job.as_str(), "{top:?}");
    // Filters combine: a job's parts are never top-level.
    let (st, none) = get(
        &c,
        format!("{}/v1/jobs?top_level=true&parent_id={job}", s.base),
    )
    .await;
    assert_eq!(st, 200, "{none}");
    assert_eq!(none["items"], json!([]), "{none}");
    // The study job's dashboard page lists its runs; each run's page links back.
    let page = get_text(&c, format!("{}/ui/jobs/{job}", s.base)).await;
    assert!(page.contains("Parts (4)"), "{page}");
    for r in &runs {
        let id = r["id"].as_str().unwrap();
        assert!(
            page.contains(&format!("data-part=\"{id}\"")),
            "{id}: {page}"
        );
    }
    let run = runs[0]["id"].as_str().unwrap();
    let page = get_text(&c, format!("{}/ui/jobs/{run}", s.base)).await;
    assert!(page.contains(&format!("href=\"/ui/jobs/{job}\"")), "{page}");
    s.child.kill().unwrap();
    s.child.wait().unwrap();
}

async fn wait_done(c: &reqwest::Client, s: &Server, job: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let (_, j) = get(c, format!("{}/v1/jobs/{job}", s.base)).await;
        if matches!(
            j["status"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        ) {
            break j;
        }
        assert!(Instant::now() < deadline, "job did not finish: {j}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// An experiment killed (SIGKILL) in the middle continues from its last
/// finished iteration when its job is requeued, and ends with the report of
/// an uninterrupted run of the same spec, bit for bit (timings aside).
#[tokio::test]
async fn sigkill_mid_experiment_resumes_from_its_last_iteration() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("exp.db").display());
    let c = reqwest::Client::new();
    let spec = json!({"system": "pendulum", "method": "integral", "iterations": 5, "seed": 3,
                      "horizon": 15, "centres": 5,
                      "policy_budget": {"line_searches": 8, "evaluations": 16},
                      "train_budget": {"line_searches": 30}});
    let mut s = start(&db);
    let (st, acc) = post(&c, format!("{}/v1/experiments", s.base), &spec).await;
    assert_eq!(st, 202, "{acc}");
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    let exp = acc["experiment"]["id"].as_str().unwrap().to_string();
    // Kill once iteration 3 has begun: iterations 1 and 2 are checkpointed
    // by then (the loop waits for each checkpoint to be stored).
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let (_, j) = get(&c, format!("{}/v1/jobs/{job}", s.base)).await;
        let stage = j["progress"]["stage"].as_str().unwrap_or("");
        if j["status"] == "running"
            && (stage.starts_with("iteration 3/") || stage.starts_with("iteration 4/"))
        {
            break;
        }
        assert!(
            j["status"] != "succeeded",
            "finished before it could be killed: {j}"
        );
        assert!(Instant::now() < deadline, "{j}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    s.child.kill().expect("SIGKILL");
    s.child.wait().unwrap();

    let mut s = start(&db);
    let j = wait_done(&c, &s, &job).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2, "{j}");
    let after = j["result"]["resumed_after_iteration"]
        .as_u64()
        .expect("resumed");
    assert!((2..5).contains(&after), "{j}");

    // The same spec, uninterrupted.
    let (st, acc) = post(&c, format!("{}/v1/experiments", s.base), &spec).await;
    assert_eq!(st, 202, "{acc}");
    let j2 = wait_done(&c, &s, acc["job"]["id"].as_str().unwrap()).await;
    assert_eq!(j2["status"], "succeeded", "{j2}");
    assert!(j2["result"]["resumed_after_iteration"].is_null(), "{j2}");
    let exp2 = acc["experiment"]["id"].as_str().unwrap();
    let report = |r: Value| {
        let mut r = r;
        crate::resume::strip(
            &mut r,
            &[
                "train_seconds",
                "optimise_seconds",
                "rollout_seconds",
                "experiment_id",
                "dataset_id",
                "stored",
            ],
        );
        r
    };
    let (_, a) = get(&c, format!("{}/v1/experiments/{exp}/report", s.base)).await;
    let (_, b) = get(&c, format!("{}/v1/experiments/{exp2}/report", s.base)).await;
    assert_eq!(a["iterations"].as_array().map(Vec::len), Some(5), "{a}");
    assert!(
        report(a) == report(b),
        "the resumed experiment's report differs"
    );
    // Every rollout is stored once: 1 random + 5 iterations.
    let (_, e) = get(&c, format!("{}/v1/experiments/{exp}", s.base)).await;
    let ds = e["dataset_id"].as_str().unwrap();
    let (_, rs) = get(&c, format!("{}/v1/datasets/{ds}/rollouts", s.base)).await;
    assert_eq!(rs["items"].as_array().unwrap().len(), 6);
    s.child.kill().unwrap();
    s.child.wait().unwrap();
}

/// A study killed (SIGKILL) in the middle of a run continues that run from
/// its checkpoint when the job is requeued, and the run ends exactly as in
/// an uninterrupted study (timings aside).
#[tokio::test]
async fn sigkill_mid_study_run_resumes_from_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("study.db").display());
    let c = reqwest::Client::new();
    let spec = json!({"system": "pendulum", "methods": ["standard"], "seeds": 1, "iterations": 5,
                      "horizon": 15,
                      "policy_budget": {"line_searches": 8, "evaluations": 16},
                      "train_budget": {"line_searches": 30, "evaluations": 60}});
    let mut s = start(&db);
    let (st, acc) = post(&c, format!("{}/v1/studies", s.base), &spec).await;
    assert_eq!(st, 202, "{acc}");
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    let study = acc["study"]["id"].as_str().unwrap().to_string();
    let folder = |id: &str| dir.path().join("study.db.studies").join(id);
    let checkpoint = folder(&study)
        .join("checkpoints")
        .join("standard-none-seed1.json");
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        if crate::resume::checkpointed_iterations(&checkpoint).is_some_and(|n| n >= 2) {
            break;
        }
        let (_, j) = get(&c, format!("{}/v1/jobs/{job}", s.base)).await;
        assert!(
            j["status"] != "succeeded",
            "finished before it could be killed: {j}"
        );
        assert!(Instant::now() < deadline, "{j}");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    s.child.kill().expect("SIGKILL");
    s.child.wait().unwrap();
    let done = crate::resume::checkpointed_iterations(&checkpoint).unwrap();
    assert!((2..5).contains(&done), "{done}");

    let mut s = start(&db);
    let j = wait_done(&c, &s, &job).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    assert_eq!(j["result"]["runs_resumed"], 1, "{j}");
    let runs = study_runs(&c, &s.base, &job).await;
    assert_eq!(runs.len(), 1, "{runs:?}");
    assert_eq!(runs[0]["attempts"], 2, "{runs:?}");
    assert_eq!(runs[0]["result"]["resumed"], true, "{runs:?}");
    assert!(!checkpoint.exists());

    let (st, acc) = post(&c, format!("{}/v1/studies", s.base), &spec).await;
    assert_eq!(st, 202, "{acc}");
    let j2 = wait_done(&c, &s, acc["job"]["id"].as_str().unwrap()).await;
    assert_eq!(j2["status"], "succeeded", "{j2}");
    assert_eq!(j2["result"]["runs_resumed"], 0, "{j2}");
    let run = |id: &str| {
        let path = folder(id).join("runs").join("standard-none-seed1.json");
        let mut v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        crate::resume::strip(
            &mut v,
            &[
                "wall_s",
                "train_s",
                "optimise_s",
                "rollout_s",
                "predict_step_s",
                "predict_step_jacobians_s",
            ],
        );
        v
    };
    let (a, b) = (run(&study), run(acc["study"]["id"].as_str().unwrap()));
    assert_eq!(a["iterations"].as_array().map(Vec::len), Some(5), "{a}");
    assert!(a == b, "the resumed run differs from the uninterrupted one");
    s.child.kill().unwrap();
    s.child.wait().unwrap();
}
