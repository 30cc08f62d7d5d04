//! The golden outputs: a small study and three experiments, run through the
//! command line exactly as a user runs them, must reproduce the committed
//! files in `tests/golden/` byte for byte (wall-clock fields blanked, see
//! [`canonical_json`]). A refactoring that claims to change no numerics is
//! held to that; an intentional numerical change re-blesses the files with
//!
//! ```text
//! PILCOD_BLESS=1 cargo test --lib golden
//! ```
//!
//! and says so in its commit message.
//!
//! Reference: the files themselves, written by the code before the change.
//! Floating-point results depend on the instruction set faer dispatches to
//! at run time, so the files are only comparable on machines of one kind
//! (the CI and development machines are).

use std::path::{Path, PathBuf};

use clap::Parser;

use crate::config::{Cli, Command};

/// Where the golden files live.
fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

/// Whether this run writes the golden files instead of comparing.
fn blessing() -> bool {
    std::env::var_os("PILCOD_BLESS").is_some_and(|v| !v.is_empty() && v != "0")
}

/// Runs one `pilcod …` command line (study or experiment).
fn run_command(words: &[String]) {
    let cli = Cli::try_parse_from(words).unwrap();
    match cli.command {
        Command::Study(args) => crate::study::run(args).unwrap(),
        Command::Experiment(e) => {
            crate::experiment::run(crate::experiment::ExperimentArgs::parse_cli(&e.args).unwrap())
                .unwrap()
        }
        other => panic!("not a study or experiment: {other:?}"),
    }
}

/// Whether a JSON key holds wall-clock time (seconds) or the invocation's
/// own command line: the only fields that differ between two runs.
fn is_clock_field(key: &str) -> bool {
    key.ends_with("_s")
        || key.contains("_s_")
        || key.ends_with("_seconds")
        || key == "command"
        || key == "threads"
        || key == "runs_computed_now"
        || key == "runs_reused"
}

fn blank_clock_fields(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(map) => {
            for (k, x) in map.iter_mut() {
                if is_clock_field(k) {
                    *x = serde_json::Value::Null;
                } else {
                    blank_clock_fields(x);
                }
            }
        }
        serde_json::Value::Array(xs) => xs.iter_mut().for_each(blank_clock_fields),
        _ => {}
    }
}

/// A JSON output with its clock fields set to `null`, pretty-printed.
fn canonical_json(bytes: &[u8]) -> Vec<u8> {
    let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
    blank_clock_fields(&mut v);
    let mut out = serde_json::to_vec_pretty(&v).unwrap();
    out.push(b'\n');
    out
}

/// Every file below `dir`, relative paths in sorted order.
fn files_below(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

/// Compares (or, blessing, writes) the outputs in `produced` against
/// `tests/golden/<name>`: JSON canonicalised, everything else as is.
fn check_against_golden(name: &str, produced: &Path) {
    let golden = golden_dir().join(name);
    let files = files_below(produced);
    assert!(!files.is_empty(), "{name}: nothing was written");
    if blessing() {
        let _ = std::fs::remove_dir_all(&golden);
    }
    let mut differ = Vec::new();
    for rel in &files {
        let bytes = std::fs::read(produced.join(rel)).unwrap();
        let bytes = if rel.extension().is_some_and(|e| e == "json") {
            canonical_json(&bytes)
        } else {
            bytes
        };
        let path = golden.join(rel);
        if blessing() {
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, &bytes).unwrap();
            continue;
        }
        match std::fs::read(&path) {
            Ok(want) if want == bytes => {}
            Ok(_) => differ.push(format!("{} differs", rel.display())),
            Err(_) => differ.push(format!("{} is not in the golden files", rel.display())),
        }
    }
    if !blessing() {
        let want = files_below(&golden);
        for rel in want.iter().filter(|r| !files.contains(r)) {
            differ.push(format!("{} was not produced", rel.display()));
        }
    }
    assert!(
        differ.is_empty(),
        "{name}: outputs differ from tests/golden/{name} ({}); if the change is meant to \
         change the numbers, re-bless with `PILCOD_BLESS=1 cargo test --lib golden`",
        differ.join("; ")
    );
}

fn words(line: &str, out: &Path) -> Vec<String> {
    line.split_whitespace()
        .map(|w| w.replace("OUT", &out.to_string_lossy()))
        .collect()
}

/// The pendulum study of the three methods: 2 seeds × 2 iterations, short
/// horizons and budgets; the second iteration's models are sparse.
#[test]
fn golden_study_is_reproduced() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("study");
    run_command(&words(
        "pilcod study pendulum --methods standard,integral,derivative --sigma-kappa learned,x10 \
         --seeds 2 --iterations 2 --horizon 15 --policy-line-searches 6 --policy-evaluations 12 \
         --train-line-searches 20 --train-evaluations 40 --sparse-threshold 20 --inducing 10 \
         --sparse-subset 15 --fresh-starts 1 --threads 2 --out OUT",
        &out,
    ));
    check_against_golden("pendulum-study", &out);
}

/// Experiments on the other systems (their own costs and policies): the
/// cart-pole (RBF policy, pole-tip cost) and the unicycle (PILCO's
/// scenario, linear policy), one iteration each, the pendulum with a fixed
/// Σ_κ and full GPs, and the semi-implicit Euler pendulum with a learned
/// relation and an inflated Σ_κ.
#[test]
fn golden_experiments_are_reproduced() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    for (name, line) in [
        (
            "cartpole",
            "pilcod experiment cartpole --method integral --iterations 1 --seed 2 --horizon 10 \
             --policy-line-searches 4 --policy-evaluations 8 --train-line-searches 15 \
             --fresh-starts 0",
        ),
        (
            "unicycle",
            "pilcod experiment unicycle --method derivative --iterations 1 --seed 3 --horizon 6 \
             --policy-line-searches 4 --policy-evaluations 8 --train-line-searches 10 \
             --sigma-kappa 1e-8",
        ),
        (
            "pendulum",
            "pilcod experiment pendulum --method integral --iterations 2 --seed 1 --horizon 15 \
             --centres 8 --policy-line-searches 6 --policy-evaluations 12 \
             --train-line-searches 20 --sigma-kappa 1e-6 --no-sparse --fresh-starts 0",
        ),
        (
            "pendulum-euler",
            "pilcod experiment pendulum-euler --method integral --iterations 1 --seed 4 \
             --horizon 12 --policy-line-searches 4 --policy-evaluations 8 \
             --train-line-searches 15 --relation learned --sigma-kappa x10",
        ),
    ] {
        let line = format!("{line} --report OUT/{name}/report.json --plot OUT/{name}/plot.svg");
        std::fs::create_dir_all(out.join(name)).unwrap();
        run_command(&words(&line, out));
    }
    check_against_golden("experiments", out);
}
