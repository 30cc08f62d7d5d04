//! Studies over HTTP: a 2-seed pendulum study with tiny budgets runs as a
//! job; its summary and both figures are served from the database (also
//! after its folder is deleted); bad input is a 422 naming the field with
//! nothing stored; a running study can be cancelled.

use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app, spawn_app_with};

/// Tiny budgets (as `study::tests`' smoke test): 12 steps, the second
/// model sparse.
fn tiny(extra: Value) -> Value {
    let mut b = json!({"system": "pendulum", "methods": ["standard", "integral"],
        "seeds": 2, "iterations": 1, "horizon": 12,
        "sigma_kappa": [{"factor": 10}], "fresh_starts": 1,
        "policy_budget": {"line_searches": 2, "evaluations": 4},
        "train_budget": {"line_searches": 8, "evaluations": 16},
        "sparse": {"threshold": 20, "inducing": 10, "subset": 15}});
    if let (Some(b), Some(e)) = (b.as_object_mut(), extra.as_object()) {
        for (k, v) in e {
            b.insert(k.clone(), v.clone());
        }
    }
    b
}

async fn get_svg(app: &TestApp, path: &str) -> (u16, String, String) {
    let r = app.client.get(app.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    let ct = r
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    (status, ct, r.text().await.unwrap_or_default())
}

#[tokio::test]
async fn pendulum_study_end_to_end() {
    let app = spawn_app().await;
    let (s, acc) = app.post("/v1/studies", &tiny(json!({}))).await;
    assert_eq!(s, 202, "{acc}");
    let study = &acc["study"];
    let id = study["id"].as_str().unwrap().to_string();
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    assert_eq!(acc["job"]["kind"], "study");
    // 2 seeds × (standard once + integral with one Σ_κ option).
    assert_eq!(study["runs"], 4, "{study}");
    assert_eq!(study["sigma_kappa"], json!(["x10"]));
    assert_eq!(study["methods"], json!(["standard", "integral"]));
    assert_eq!(study["first_seed"], 1, "the CLI's default");
    assert_eq!(study["initial_rollouts"], 1, "the CLI's default");
    assert_eq!(
        study["sparse"],
        json!({"threshold": 20, "inducing": 10, "subset": 15, "seed": 0})
    );
    assert_eq!(study["figures"], json!([]));
    let (s, e) = app.get(&format!("/v1/studies/{id}/summary")).await;
    assert_eq!(s, 409, "not finished yet: {e}");

    let done = app.wait_job(&job, Duration::from_secs(300)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["progress"]["step"], 4, "{done}");
    assert_eq!(done["progress"]["of"], 4, "{done}");
    assert_eq!(done["result"]["study_id"], id.as_str());
    assert_eq!(done["result"]["runs_computed"], 4, "{done}");

    let (s, st) = app.get(&format!("/v1/studies/{id}")).await;
    assert_eq!(s, 200, "{st}");
    assert_eq!(st["status"], "succeeded");
    assert_eq!(st["figures"], json!(["cost_to_go.svg", "solved.svg"]));
    let (s, list) = app.get("/v1/studies").await;
    assert_eq!(s, 200);
    assert_eq!(list["items"].as_array().unwrap().len(), 1);
    assert_eq!(list["items"][0]["id"], id.as_str());

    // The summary: the study's settings and one group per (method, Σ_κ).
    let (s, sum) = app.get(&format!("/v1/studies/{id}/summary")).await;
    assert_eq!(s, 200, "{sum}");
    assert_eq!(sum["settings"]["system"], "pendulum");
    assert_eq!(sum["settings"]["horizon"], 12);
    assert_eq!(sum["settings"]["policy_budget"]["max_line_searches"], 2);
    assert_eq!(
        sum["settings"]["sparse"],
        json!({"threshold": 20, "inducing": 10, "subset": 15})
    );
    assert_eq!(sum["runs_computed_now"], 4);
    assert_eq!(sum["settings"]["fresh_starts"], 1);
    let groups = sum["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 2, "{sum}");
    for (g, (method, sigma)) in groups
        .iter()
        .zip([("standard", "none"), ("integral", "x10")])
    {
        assert_eq!(g["method"], method, "{g}");
        assert_eq!(g["sigma_kappa"], sigma, "{g}");
        assert_eq!(g["runs"], 2, "{g}");
        assert_eq!(g["seeds"], json!([1, 2]), "{g}");
        assert_eq!(g["iterations"].as_array().unwrap().len(), 1, "{g}");
        assert_eq!(g["iterations"][0]["runs"], 2, "{g}");
    }

    // The run files were in the study's folder beside the database; once
    // the summary and figures are stored the folder is removed …
    let folder = app.dir.path().join("pilcod.db.studies").join(&id);
    wait_gone(&folder).await;
    // … and the figures are served from the database.
    for name in ["cost_to_go", "cost_to_go.svg", "solved", "solved.svg"] {
        let (s, ct, body) = get_svg(&app, &format!("/v1/studies/{id}/figures/{name}")).await;
        assert_eq!(s, 200, "{name}: {body}");
        assert_eq!(ct, "image/svg+xml", "{name}");
        assert!(
            body.starts_with("<svg") && body.trim_end().ends_with("</svg>"),
            "{name}"
        );
    }
    let (_, _, fig) = get_svg(&app, &format!("/v1/studies/{id}/figures/cost_to_go.svg")).await;
    assert!(fig.contains("integral (Σκ x10)"), "group label missing");
    for name in ["summary.json", "other.svg", "runs", "..%2Fsummary.json"] {
        let (s, b) = app.get(&format!("/v1/studies/{id}/figures/{name}")).await;
        assert_eq!(s, 404, "{name}: {b}");
    }
    let unknown = uuid::Uuid::now_v7();
    for path in [
        format!("/v1/studies/{unknown}"),
        format!("/v1/studies/{unknown}/summary"),
        format!("/v1/studies/{unknown}/figures/solved.svg"),
        "/v1/studies/not-a-uuid".to_string(),
    ] {
        let (s, b) = app.get(&path).await;
        assert_eq!(s, 404, "{path}: {b}");
    }
    // Deleting the study removes it with its figures and its job.
    let r = app
        .client
        .delete(app.url(&format!("/v1/studies/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    assert_eq!(app.get(&format!("/v1/studies/{id}")).await.0, 404);
    assert_eq!(app.get(&format!("/v1/jobs/{job}")).await.0, 404);
    app.shutdown().await;
}

/// `evaluation` reaches a study's runs: the same tiny study (the standard
/// method, 2 seeds, the warm start only) with 4 particles and with moment
/// matching; the particle study shows and stores the option (its summary's
/// settings hold it with seed 0, each run seeding its own:
/// `study::tests::the_particle_evaluation_reaches_every_run_with_its_seed`),
/// both succeed, and their learned policies' actual cost-to-go differs.
#[tokio::test]
async fn a_particle_study_scores_its_runs_by_particles() {
    let app = spawn_app().await;
    let mut actual = Vec::new();
    for (evaluation, shown) in [
        (
            json!({"kind": "particles", "particles": 4}),
            json!({"kind": "particles", "particles": 4}),
        ),
        (
            json!(null),
            json!({"kind": "moment_matching", "policy_input_noise": false}),
        ),
    ] {
        let mut body = tiny(json!({"methods": ["standard"], "fresh_starts": 0}));
        if !evaluation.is_null() {
            body["evaluation"] = evaluation;
        }
        let (s, acc) = app.post("/v1/studies", &body).await;
        assert_eq!(s, 202, "{acc}");
        assert_eq!(acc["study"]["evaluation"], shown, "{acc}");
        let id = acc["study"]["id"].as_str().unwrap().to_string();
        let job = acc["job"]["id"].as_str().unwrap().to_string();
        let done = app.wait_job(&job, Duration::from_secs(300)).await;
        assert_eq!(done["status"], "succeeded", "{done}");
        let (_, st) = app.get(&format!("/v1/studies/{id}")).await;
        assert_eq!(st["evaluation"], shown, "{st}");
        let (s, sum) = app.get(&format!("/v1/studies/{id}/summary")).await;
        assert_eq!(s, 200, "{sum}");
        if shown["kind"] == "particles" {
            assert_eq!(
                sum["settings"]["evaluation"],
                json!({"kind": "particles", "particles": 4, "seed": 0,
                       "observation_noise": true}),
                "{sum}"
            );
        } else {
            assert!(sum["settings"].get("evaluation").is_none(), "{sum}");
        }
        let it = &sum["groups"][0]["iterations"][0];
        assert_eq!(it["runs"], 2, "{sum}");
        actual.push(it["actual_median"].as_f64().expect("actual_median"));
    }
    assert!(actual.iter().all(|a| a.is_finite()), "{actual:?}");
    assert_ne!(
        actual[0], actual[1],
        "particles and moment matching learned policies of the same cost"
    );
    app.shutdown().await;
}

/// A bare study request (`{system}`) stores what `pilcod study SYSTEM`
/// runs (`StudySpec::defaults`, the reference the command line is tested
/// against in `study::tests`): the system's scenario, its sparse settings
/// included, for every system; only the deprecated `threads` (1 over HTTP)
/// and the run count (counted by the server) differ.
#[tokio::test]
async fn a_bare_request_is_the_command_lines_study() {
    use pilcod::sim;
    use pilcod::study::StudySpec;

    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    for &system in sim::SYSTEM_NAMES {
        let (s, acc) = app.post("/v1/studies", &json!({"system": system})).await;
        assert_eq!(s, 202, "{system}: {acc}");
        let id = acc["study"]["id"].as_str().unwrap();
        let stored: StudySpec =
            serde_json::from_value(app.store.get_study(id.parse().unwrap()).await.unwrap().spec)
                .unwrap();
        let cli = StudySpec::defaults(system).unwrap();
        assert_eq!(
            stored,
            StudySpec {
                threads: 1,
                runs: stored.runs,
                ..cli.clone()
            },
            "{system}"
        );
        let sparse = cli.sparse.unwrap();
        assert_eq!(
            acc["study"]["sparse"]["threshold"], sparse.threshold,
            "{system}: {acc}"
        );
        assert_eq!(acc["study"]["sparse"]["inducing"], sparse.inducing);
    }
    // The scenarios are in it: PILCO's cart-pole goes sparse above 300.
    assert_eq!(
        StudySpec::defaults("cartpole")
            .unwrap()
            .sparse
            .unwrap()
            .threshold,
        300
    );
    app.shutdown().await;
}

/// Waits (a few seconds at most) for a folder to be removed: the job
/// removes it just after its commit, which the client may see first.
async fn wait_gone(folder: &std::path::Path) {
    let start = Instant::now();
    while folder.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{} still exists",
            folder.display()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test]
async fn study_bad_input() {
    let app = spawn_app().await;
    for (body, status, code, mentions) in [
        (
            tiny(json!({"methods": []})),
            422,
            "invalid_value",
            "methods",
        ),
        (
            tiny(json!({"methods": ["standard", "magic"]})),
            422,
            "invalid_field",
            "methods",
        ),
        (
            tiny(json!({"methods": ["integral", "integral"]})),
            422,
            "invalid_value",
            "methods",
        ),
        (tiny(json!({"seeds": 0})), 422, "invalid_value", "seeds"),
        (
            tiny(json!({"seeds": 1_000_000_000_000u64})),
            422,
            "limit_exceeded",
            "seeds",
        ),
        (
            tiny(json!({"sigma_kappa": ["x10", {"factor": 10}]})),
            422,
            "invalid_value",
            "sigma_kappa",
        ),
        (tiny(json!({"seeds": -1})), 422, "invalid_field", "seeds"),
        (
            tiny(json!({"iterations": 0})),
            422,
            "invalid_value",
            "iterations",
        ),
        (
            tiny(json!({"iterations": 1000})),
            422,
            "limit_exceeded",
            "iterations",
        ),
        (
            tiny(json!({"seeds": 100, "iterations": 40})),
            422,
            "limit_exceeded",
            "seeds × methods",
        ),
        (
            tiny(json!({"system": "rocket"})),
            422,
            "invalid_value",
            "system",
        ),
        (
            tiny(json!({"sigma_kappa": []})),
            422,
            "invalid_value",
            "sigma_kappa",
        ),
        (
            tiny(json!({"sigma_kappa": ["learned", -1]})),
            422,
            "invalid_value",
            "sigma_kappa[1]",
        ),
        (
            tiny(json!({"sigma_kappa": [{"factor": 0}]})),
            422,
            "invalid_value",
            "sigma_kappa[0].factor",
        ),
        (
            tiny(json!({"sigma_kappa": ["NaN"]})),
            422,
            "invalid_value",
            "sigma_kappa[0]",
        ),
        (
            tiny(json!({"sparse": {"inducing": 0}})),
            422,
            "invalid_value",
            "sparse.inducing",
        ),
        (
            tiny(json!({"sparse": {"inducing": 30, "subset": 20}})),
            422,
            "invalid_value",
            "sparse.inducing",
        ),
        (tiny(json!({"horizon": 0})), 422, "invalid_value", "horizon"),
        (tiny(json!({"threads": 0})), 422, "invalid_value", "threads"),
        (
            tiny(json!({"fresh_starts": 11})),
            422,
            "limit_exceeded",
            "fresh_starts",
        ),
        (
            tiny(json!({"threads": 100000})),
            422,
            "limit_exceeded",
            "threads",
        ),
        (
            // Above 2^63 − 1, the document's int64 (tests/api/agreement.rs).
            tiny(json!({"first_seed": u64::MAX})),
            422,
            "invalid_field",
            "first_seed",
        ),
        (tiny(json!({"out": "/etc"})), 422, "invalid_field", "out"),
        (
            tiny(json!({"policy_budget": {"line_searches": 0}})),
            422,
            "invalid_value",
            "policy_budget",
        ),
    ] {
        let (s, b) = app.post("/v1/studies", &body).await;
        assert_eq!(s, status, "{body} → {b}");
        assert_eq!(b["error"]["code"], code, "{body} → {b}");
        assert!(
            b["error"]["message"].as_str().unwrap().contains(mentions),
            "{body} → {b}"
        );
    }
    let (s, b) = app.post_raw("/v1/studies", "{\"system\": ").await;
    assert_eq!(s, 400, "{b}");
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0, "{jobs}");
    let (_, studies) = app.get("/v1/studies").await;
    assert_eq!(studies["items"].as_array().unwrap().len(), 0, "{studies}");
    app.shutdown().await;
}

/// A study stops at a cancel request within its current run (the loop's
/// stop hook), not after all of its runs.
#[tokio::test]
async fn study_cancel_stops_within_a_run() {
    let app = spawn_app().await;
    // CLI-default budgets, 10 seeds × 3 methods × 10 iterations: many
    // minutes of work if the cancel were not honoured.
    let (s, acc) = app
        .post("/v1/studies", &json!({"system": "pendulum"}))
        .await;
    assert_eq!(s, 202, "{acc}");
    assert_eq!(acc["study"]["runs"], 30, "{acc}");
    assert_eq!(acc["study"]["seeds"], 10);
    assert_eq!(acc["study"]["iterations"], 10);
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    let start = Instant::now();
    loop {
        let (_, j) = app.get(&format!("/v1/jobs/{job}")).await;
        if j["status"] == "running" {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "{j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (s, j) = app
        .post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    assert_eq!(s, 200, "{j}");
    let cancelled_at = Instant::now();
    let j = app.wait_job(&job, Duration::from_secs(120)).await;
    assert_eq!(j["status"], "cancelled", "{j}");
    eprintln!(
        "study stopped {:?} after the cancel",
        cancelled_at.elapsed()
    );
    let id = acc["study"]["id"].as_str().unwrap();
    let (s, e) = app.get(&format!("/v1/studies/{id}/summary")).await;
    assert_eq!(s, 409, "{e}");
    let (s, st) = app.get(&format!("/v1/studies/{id}")).await;
    assert_eq!(s, 200);
    assert_eq!(st["status"], "cancelled", "{st}");
    // A cancelled study is not resumed: its partial run files go.
    wait_gone(&app.dir.path().join("pilcod.db.studies").join(id)).await;
    app.shutdown().await;
}
