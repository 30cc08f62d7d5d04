//! Runs that resume mid-way, from the command line: the real binary is
//! killed with SIGKILL once its checkpoint shows finished iterations, the
//! same command is run again, and the run ends with exactly the report of an
//! uninterrupted run (every number bit for bit; only wall-clock timings
//! differ). The server's jobs are checked the same way in `crash.rs`.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Removes every object key in `keys`, at any depth (the wall-clock
/// timings, which no two runs share).
pub fn strip(v: &mut Value, keys: &[&str]) {
    match v {
        Value::Object(m) => {
            m.retain(|k, _| !keys.contains(&k.as_str()));
            m.values_mut().for_each(|v| strip(v, keys));
        }
        Value::Array(a) => a.iter_mut().for_each(|v| strip(v, keys)),
        _ => {}
    }
}

/// Iterations finished in a checkpoint file (None while there is none).
pub fn checkpointed_iterations(path: &Path) -> Option<usize> {
    let text = std::fs::read_to_string(path).ok()?;
    let v: Value = serde_json::from_str(&text).expect("a checkpoint is written whole");
    v["state"]["report"]["iterations"].as_array().map(Vec::len)
}

fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn pilcod(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pilcod"));
    c.args(args).stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

fn run_to_end(args: &[&str]) -> Output {
    let out = pilcod(args).output().expect("run pilcod");
    assert!(
        out.status.success(),
        "pilcod {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Starts `args`, SIGKILLs it as soon as `checkpoint` shows at least
/// `k` finished iterations, and returns the iterations checkpointed then.
fn kill_after(args: &[&str], checkpoint: &Path, k: usize) -> usize {
    let mut child = pilcod(args)
        .stderr(Stdio::null())
        .spawn()
        .expect("start pilcod");
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        if checkpointed_iterations(checkpoint).is_some_and(|n| n >= k) {
            break;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("pilcod ended ({status}) before its checkpoint showed {k} iterations");
        }
        assert!(Instant::now() < deadline, "no checkpoint of {k} iterations");
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().expect("SIGKILL"); // Child::kill sends SIGKILL on Unix.
    let status = child.wait().unwrap();
    assert!(!status.success(), "killed, not finished: {status}");
    checkpointed_iterations(checkpoint).unwrap()
}

const EXPERIMENT: &[&str] = &[
    "experiment",
    "pendulum",
    "--method",
    "integral",
    "--iterations",
    "5",
    "--seed",
    "3",
    "--horizon",
    "15",
    "--centres",
    "5",
    "--policy-line-searches",
    "8",
    "--policy-evaluations",
    "16",
    "--train-line-searches",
    "30",
];

#[test]
fn a_killed_experiment_resumes_and_ends_as_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).display().to_string();
    let with = |extra: &[String]| -> Vec<String> {
        EXPERIMENT
            .iter()
            .map(|s| s.to_string())
            .chain(extra.iter().cloned())
            .collect()
    };
    let full = with(&["--report".into(), path("full.json")]);
    let full: Vec<&str> = full.iter().map(String::as_str).collect();
    run_to_end(&full);

    let resumable = with(&[
        "--report".into(),
        path("resumed.json"),
        "--checkpoint".into(),
        path("run.checkpoint"),
    ]);
    let resumable: Vec<&str> = resumable.iter().map(String::as_str).collect();
    let done = kill_after(&resumable, &dir.path().join("run.checkpoint"), 2);
    assert!(
        (2..5).contains(&done),
        "killed mid-way, after {done} iterations"
    );
    assert!(!dir.path().join("resumed.json").exists());
    let out = run_to_end(&resumable);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(
        log.contains(&format!("{done} of 5 iterations done")),
        "the second run resumed after iteration {done}: {log}"
    );

    let timings = ["train_seconds", "optimise_seconds", "rollout_seconds"];
    let (mut a, mut b) = (
        read_json(&dir.path().join("full.json")),
        read_json(&dir.path().join("resumed.json")),
    );
    assert_eq!(a["iterations"].as_array().unwrap().len(), 5);
    strip(&mut a, &timings);
    strip(&mut b, &timings);
    assert!(
        a == b,
        "the resumed report differs from the uninterrupted one"
    );

    // Another run's checkpoint is refused, naming the file.
    let other: Vec<&str> = resumable
        .iter()
        .map(|s| if *s == "3" { "4" } else { s })
        .collect();
    let out = pilcod(&other).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("run.checkpoint") && err.contains("another run"),
        "{err}"
    );
}

#[test]
fn a_killed_study_resumes_its_run_and_ends_as_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let study = |out: &Path| -> Vec<String> {
        [
            "study",
            "pendulum",
            "--methods",
            "standard",
            "--seeds",
            "1",
            "--iterations",
            "5",
            "--horizon",
            "15",
            "--policy-line-searches",
            "8",
            "--policy-evaluations",
            "16",
            "--train-line-searches",
            "30",
            "--train-evaluations",
            "60",
            "--threads",
            "1",
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([out.display().to_string()])
        .collect()
    };
    let (full, killed) = (dir.path().join("full"), dir.path().join("killed"));
    let args = study(&full);
    run_to_end(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let args = study(&killed);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let checkpoint = killed.join("checkpoints").join("standard-none-seed1.json");
    let done = kill_after(&args, &checkpoint, 2);
    assert!(
        (2..5).contains(&done),
        "killed mid-run, after {done} iterations"
    );
    let out = run_to_end(&args);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(
        log.contains(&format!("resuming after iteration {done}/5")),
        "{log}"
    );
    assert!(
        !checkpoint.exists(),
        "a finished run's checkpoint is removed"
    );

    let timings = [
        "wall_s",
        "train_s",
        "optimise_s",
        "rollout_s",
        "predict_step_s",
        "predict_step_jacobians_s",
    ];
    let run = |d: &Path| {
        let mut v = read_json(&d.join("runs").join("standard-none-seed1.json"));
        strip(&mut v, &timings);
        v
    };
    let (a, b) = (run(&full), run(&killed));
    assert_eq!(a["iterations"].as_array().unwrap().len(), 5);
    assert!(a["error"].is_null(), "{a}");
    assert!(a == b, "the resumed run differs from the uninterrupted one");
}
