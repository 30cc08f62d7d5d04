//! Roles (issue 15, item 2): one `pilcod serve --workers 0` (the API only)
//! and two `pilcod worker` processes on one database (a SQLite file, or a
//! PostgreSQL database when `PILCOD_TEST_DATABASE_URL` is set). Jobs posted to the
//! API are run by the worker processes; one worker is SIGKILLed while it
//! runs a job (checked after the kill: a job is still `running` under the
//! dead worker's lease; a kill that lands on an idle worker fails); every job still succeeds exactly once (the dead worker's
//! lease expires and the other worker reruns that job), and both workers
//! appear as lease owners, named by host, process and slot.

use std::process::Child;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::crash::{get, post, start_process_with};
use crate::helpers::trajectory;

fn pid_in(owner: &Value, pid: u32) -> bool {
    // `host/pid.pool/wN`
    owner
        .as_str()
        .and_then(|o| o.split('/').nth(1))
        .and_then(|p| p.split('.').next())
        .is_some_and(|p| p == pid.to_string())
}

/// The roles exactly as the README ("Scaling out") and docker-compose.yml
/// run them (`scripts/check-compose.sh` checks all three agree); the API
/// also gets `--bind 127.0.0.1:0` here.
const API_ROLE: [&str; 3] = ["serve", "--workers", "0"];
const WORKER_ROLE: [&str; 3] = ["worker", "--workers", "1"];

/// One `pilcod serve --workers 0` and two single-slot `pilcod worker`
/// processes on `db`, their study run files in `dir`: (API, its base URL,
/// worker 1, worker 2).
fn start_roles(db: &str, dir: &std::path::Path) -> (Child, String, Child, Child) {
    let studies = dir.join("studies").display().to_string();
    let env = [("PILCOD_STUDIES_DIR", studies.as_str())];
    let api_args = [&API_ROLE[..], &["--bind", "127.0.0.1:0"]].concat();
    let (api, ready) = start_process_with(&api_args, db, "pilcod serving", &env);
    let base = format!("http://{}", ready["addr"].as_str().expect("addr"));
    let worker = || start_process_with(&WORKER_ROLE, db, "pilcod worker running", &env).0;
    let (w1, w2) = (worker(), worker());
    (api, base, w1, w2)
}

/// Polls the running jobs that `running` lists until worker process `p2`
/// was seen holding one and `p1` holds one: both workers have then
/// appeared as lease owners.
async fn both_hold_leases(c: &reqwest::Client, running: &str, p1: u32, p2: u32) {
    let mut seen_p2 = false;
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        assert!(
            Instant::now() < deadline,
            "the workers never both ran a job"
        );
        let (st, list) = get(c, running.to_string()).await;
        assert_eq!(st, 200, "{list}");
        for j in list["items"].as_array().unwrap() {
            seen_p2 |= pid_in(&j["lease_owner"], p2);
            if seen_p2 && pid_in(&j["lease_owner"], p1) {
                return;
            }
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// The job that worker process `p1` (already SIGKILLed and reaped) was
/// running when it died, among those `running` lists: a dead process
/// cannot end or release a job, so a job still `running` under its lease
/// was running at the moment of the kill (its lease outlives the kill by
/// at least two thirds of `PILCOD_LEASE_SECS`, the time since the last
/// heartbeat). Fails if there is none: the kill landed on an idle worker,
/// and the test would prove nothing about a worker lost mid-job.
async fn job_running_at_kill(c: &reqwest::Client, running: &str, p1: u32) -> String {
    let (st, list) = get(c, running.to_string()).await;
    assert_eq!(st, 200, "{list}");
    let held: Vec<&Value> = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|j| j["status"] == "running" && pid_in(&j["lease_owner"], p1))
        .collect();
    assert_eq!(
        held.len(),
        1,
        "the killed single-slot worker {p1} must have been running exactly one job \
         when it was killed (none: the kill landed on an idle worker): {list}"
    );
    held[0]["id"].as_str().unwrap().to_string()
}

/// Waits until both workers hold leases, SIGKILLs the first while it runs
/// a job, and returns that job (see [`job_running_at_kill`]).
async fn kill_mid_job(c: &reqwest::Client, running: &str, w1: Child, p2: u32) -> String {
    let p1 = w1.id();
    both_hold_leases(c, running, p1, p2).await;
    stop(w1);
    job_running_at_kill(c, running, p1).await
}

fn stop(mut c: Child) {
    let _ = c.kill();
    let _ = c.wait();
}

#[tokio::test]
async fn worker_processes_share_the_queue_and_survive_a_sigkill() {
    let dir = tempfile::tempdir().unwrap();
    let db = crate::helpers::fresh_database(dir.path(), "roles").await;
    let c = reqwest::Client::new();
    let (api, base, w1, w2) = start_roles(&db, dir.path());
    let (p1, p2) = (w1.id(), w2.id());

    let (st, ds) = post(
        &c,
        format!("{base}/v1/datasets"),
        &crate::helpers::pendulum_dataset(),
    )
    .await;
    assert_eq!(st, 201, "{ds}");
    let ds = ds["id"].as_str().unwrap().to_string();
    for i in 0..12 {
        let (st, r) = post(
            &c,
            format!("{base}/v1/datasets/{ds}/rollouts"),
            &trajectory(30, i),
        )
        .await;
        assert_eq!(st, 201, "{r}");
    }
    // Training jobs big enough to be caught running (as the crash test's).
    let mut jobs = Vec::new();
    for _ in 0..6 {
        let (st, acc) = post(
            &c,
            format!("{base}/v1/models"),
            &json!({"dataset_id": ds, "method": "integral",
                    "training": {"max_iters": 400, "restarts": 3}}),
        )
        .await;
        assert_eq!(st, 202, "{acc}");
        jobs.push(acc["job"]["id"].as_str().unwrap().to_string());
    }

    // Wait until each worker process holds a lease, then kill the first
    // while it runs its job (asserted after the kill).
    let victim = kill_mid_job(&c, &format!("{base}/v1/jobs?status=running"), w1, p2).await;

    let deadline = Instant::now() + Duration::from_secs(300);
    let mut finished = Vec::new();
    for job in &jobs {
        let j = loop {
            let (_, j) = get(&c, format!("{base}/v1/jobs/{job}")).await;
            if j["status"] == "succeeded" || j["status"] == "failed" {
                break j;
            }
            assert!(Instant::now() < deadline, "job did not complete: {j}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        assert_eq!(j["status"], "succeeded", "{j}");
        assert!(j["lease_owner"].is_null(), "{j}");
        finished.push(j);
    }
    let killed = finished
        .iter()
        .find(|j| j["id"] == victim.as_str())
        .unwrap();
    assert_eq!(killed["attempts"], 2, "killed once, rerun once: {killed}");
    assert!(
        pid_in(&killed["worker"], p2),
        "the surviving worker reran it: {killed}"
    );
    for j in &finished {
        assert!(pid_in(&j["worker"], p1) || pid_in(&j["worker"], p2), "{j}");
        // One model per job, ready, with its result stored once.
        let model = j["result"]["model_id"].as_str().unwrap();
        let (st, m) = get(&c, format!("{base}/v1/models/{model}")).await;
        assert_eq!(st, 200, "{m}");
        assert_eq!(m["status"], "ready", "{m}");
    }
    let (_, models) = get(&c, format!("{base}/v1/models?dataset_id={ds}&limit=100")).await;
    assert_eq!(
        models["items"].as_array().unwrap().len(),
        jobs.len(),
        "{models}"
    );
    stop(w2);
    stop(api);
}

/// Studies fan out (issue 15, items 3 and 4): one API process and two
/// worker processes on one database (SQLite, or PostgreSQL) run a 6-run
/// study; one worker is SIGKILLed while it runs a run (asserted: after the
/// kill a run is still `running` under the dead worker's lease, else the
/// test fails). The study completes, every run is one job that succeeded
/// with its record stored exactly once (one `study_runs` row per run,
/// written by that job), the killed run was rerun by the other worker,
/// and both workers held runs' leases.
#[tokio::test]
async fn a_study_fans_out_over_worker_processes_and_survives_a_sigkill() {
    let dir = tempfile::tempdir().unwrap();
    let db = crate::helpers::fresh_database(dir.path(), "fan").await;
    let c = reqwest::Client::new();
    let (api, base, w1, w2) = start_roles(&db, dir.path());
    let p2 = w2.id();
    let (st, acc) = post(
        &c,
        format!("{base}/v1/studies"),
        &json!({"system": "pendulum", "methods": ["standard"], "seeds": 6, "iterations": 3,
                "horizon": 15,
                "policy_budget": {"line_searches": 6, "evaluations": 12},
                "train_budget": {"line_searches": 20, "evaluations": 40}}),
    )
    .await;
    assert_eq!(st, 202, "{acc}");
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    let study = acc["study"]["id"].as_str().unwrap().to_string();

    // Both workers hold a run's lease at some point; kill the first while
    // it holds one (after the second was seen), and check after the kill
    // that it was running a run then.
    let running = format!("{base}/v1/jobs?parent_id={job}&status=running&limit=100");
    let victim = kill_mid_job(&c, &running, w1, p2).await;

    let deadline = Instant::now() + Duration::from_secs(600);
    let j = loop {
        let (_, j) = get(&c, format!("{base}/v1/jobs/{job}")).await;
        if matches!(
            j["status"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        ) {
            break j;
        }
        assert!(Instant::now() < deadline, "study did not complete: {j}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(j["status"], "succeeded", "{j}");
    assert_eq!(j["result"]["runs"], 6, "{j}");
    assert_eq!(j["progress"]["step"], 6, "{j}");
    assert!(pid_in(&j["worker"], p2), "the survivor aggregated: {j}");
    let runs = crate::crash::study_runs(&c, &base, &job).await;
    assert_eq!(runs.len(), 6, "one job per run: {runs:?}");
    let mut indices: Vec<u64> = Vec::new();
    for r in &runs {
        assert_eq!(r["status"], "succeeded", "{r}");
        assert_eq!(r["result"]["stored"], true, "stored once: {r}");
        indices.push(r["result"]["run"].as_u64().unwrap());
    }
    indices.sort();
    assert_eq!(indices, (0..6).collect::<Vec<_>>(), "every run once");
    let killed = runs.iter().find(|r| r["id"] == victim.as_str()).unwrap();
    assert_eq!(killed["attempts"], 2, "killed once, rerun once: {killed}");
    assert!(pid_in(&killed["worker"], p2), "{killed}");
    // The records as stored: one row per run, written by the commit of the
    // job that succeeded for it (the killed attempt stored nothing).
    let store = pilcod::store::Store::connect(&db).await.unwrap();
    let stored: Vec<(i64, Option<String>, Option<String>)> = sqlx::query_as(
        "SELECT run, job_id, worker FROM study_runs WHERE study_id = $1 ORDER BY run",
    )
    .bind(&study)
    .fetch_all(store.pool())
    .await
    .unwrap();
    assert_eq!(stored.len(), 6, "each run stored exactly once: {stored:?}");
    for (i, (run, job_id, worker)) in stored.iter().enumerate() {
        assert_eq!(*run, i as i64, "{stored:?}");
        let r = runs
            .iter()
            .find(|r| r["result"]["run"] == *run)
            .unwrap_or_else(|| panic!("no job for run {run}"));
        assert_eq!(job_id.as_deref(), r["id"].as_str(), "run {run}: {r}");
        assert_eq!(worker.as_deref(), r["worker"].as_str(), "run {run}: {r}");
    }
    store.close().await;
    let (st, sum) = get(&c, format!("{base}/v1/studies/{study}/summary")).await;
    assert_eq!(st, 200, "{sum}");
    assert_eq!(sum["groups"][0]["runs"], 6, "{sum}");
    assert_eq!(
        sum["groups"][0]["seeds"],
        json!([1, 2, 3, 4, 5, 6]),
        "{sum}"
    );
    stop(w2);
    stop(api);
}
