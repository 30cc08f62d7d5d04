//! Experiments over HTTP: a small learning loop on the simulated pendulum,
//! with progress observed while it runs, the report, the stored rollouts,
//! models and policies, and the plot.

use std::time::{Duration, Instant};

use serde_json::json;

use crate::helpers::{spawn_app, spawn_app_with};

#[tokio::test]
async fn pendulum_experiment_end_to_end() {
    let app = spawn_app().await;
    let (s, acc) = app
        .post("/v1/experiments", &crate::helpers::small_experiment())
        .await;
    assert_eq!(s, 202, "{acc}");
    let exp = acc["experiment"]["id"].as_str().unwrap().to_string();
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    assert_eq!(acc["experiment"]["status"], "queued");

    // Watch it run: progress appears while the job is running.
    let start = Instant::now();
    let mut seen_progress = Vec::new();
    let done = loop {
        let (_, j) = app.get(&format!("/v1/jobs/{job}")).await;
        if j["status"] == "running" && j["progress"].is_object() {
            seen_progress.push(j["progress"]["stage"].as_str().unwrap_or("").to_string());
        }
        if matches!(
            j["status"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        ) {
            break j;
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "experiment too slow: {j}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(done["status"], "succeeded", "{done}");
    // Progress is written while running (at most every progress interval)
    // and with the commit; a fast run may finish between two polls.
    assert!(
        done["progress"]["stage"].is_string(),
        "no progress recorded: {done}"
    );
    eprintln!(
        "experiment took {:?}; stages seen: {:?}",
        start.elapsed(),
        seen_progress
    );

    let (s, e) = app.get(&format!("/v1/experiments/{exp}")).await;
    assert_eq!(s, 200);
    assert_eq!(e["status"], "succeeded");
    let its = e["report"]["iterations"].as_array().expect("iterations");
    assert_eq!(its.len(), 2);
    for it in its {
        assert!(it["actual_cost_to_go"].as_f64().unwrap().is_finite());
        assert!(it["predicted_cost_to_go"].as_f64().unwrap().is_finite());
    }
    let (s, r) = app.get(&format!("/v1/experiments/{exp}/report")).await;
    assert_eq!(s, 200);
    assert_eq!(r["iterations"], e["report"]["iterations"]);

    // Every rollout, model and policy is stored and usable.
    let ds = e["dataset_id"].as_str().unwrap();
    let (_, rs) = app.get(&format!("/v1/datasets/{ds}/rollouts")).await;
    assert_eq!(
        rs["items"].as_array().unwrap().len(),
        3,
        "1 random + 2 iterations"
    );
    let stored = e["report"]["stored"].as_array().unwrap();
    assert_eq!(stored.len(), 2);
    let last = &stored[1];
    let (s, m) = app
        .get(&format!(
            "/v1/models/{}",
            last["model_id"].as_str().unwrap()
        ))
        .await;
    assert_eq!(s, 200, "{m}");
    assert_eq!(m["status"], "ready");
    assert_eq!(m["method"], "integral");
    assert_eq!(m["rollout_ids"].as_array().unwrap().len(), 2);
    let pid = last["policy_id"].as_str().unwrap();
    let (s, a) = app
        .post(
            &format!("/v1/policies/{pid}/act"),
            &json!({"state": [0.0, 0.0]}),
        )
        .await;
    assert_eq!(s, 200, "{a}");
    // The stored model and policy reproduce the report's prediction.
    let (s, h) = app
        .post(
            &format!("/v1/models/{}/predict", last["model_id"].as_str().unwrap()),
            &json!({"initial": {"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]},
                    "horizon": 15, "policy_id": pid}),
        )
        .await;
    assert_eq!(s, 200, "{h}");
    let want = its[1]["predicted_cost_mean"].as_array().unwrap();
    let got = h["cost"].as_array().unwrap();
    assert_eq!(want.len(), got.len());
    for (w, g) in want.iter().zip(got) {
        let (w, g) = (w.as_f64().unwrap(), g.as_f64().unwrap());
        assert!(
            (w - g).abs() < 1e-6 * (1.0 + w.abs()),
            "report {w} vs stored model {g}"
        );
    }

    let r = app
        .client
        .get(app.url(&format!("/v1/experiments/{exp}/plot.svg")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-type"], "image/svg+xml");
    assert!(r.text().await.unwrap().contains("<svg"));

    // The experiment's dataset goes only with the experiment, which takes
    // its rollouts, models, policies and job along.
    let (_, list) = app.get("/v1/experiments?status=succeeded").await;
    assert_eq!(list["items"][0]["id"], exp.as_str(), "{list}");
    let del = |path: String| {
        let app = &app;
        async move {
            let r = app.client.delete(app.url(&path)).send().await.unwrap();
            let s = r.status().as_u16();
            (s, r.json::<serde_json::Value>().await.unwrap_or_default())
        }
    };
    let (s, b) = del(format!("/v1/datasets/{ds}")).await;
    assert_eq!(s, 409, "{b}");
    assert!(
        b["error"]["message"].as_str().unwrap().contains(&exp),
        "{b}"
    );
    assert_eq!(del(format!("/v1/experiments/{exp}")).await.0, 204);
    for path in [
        format!("/v1/experiments/{exp}"),
        format!("/v1/datasets/{ds}"),
        format!("/v1/policies/{pid}"),
        format!("/v1/jobs/{job}"),
    ] {
        assert_eq!(app.get(&path).await.0, 404, "{path}");
    }
    app.shutdown().await;
}

#[tokio::test]
async fn experiment_bad_input_and_cancel() {
    let app = spawn_app().await;
    for (body, code, mentions) in [
        (
            json!({"system": "rocket", "method": "standard", "iterations": 1}),
            "invalid_value",
            "system",
        ),
        (
            json!({"system": "pendulum", "method": "standard", "iterations": 0}),
            "invalid_value",
            "iterations",
        ),
        (
            json!({"system": "pendulum", "method": "standard", "iterations": 1000}),
            "limit_exceeded",
            "iterations",
        ),
        (
            json!({"system": "pendulum", "method": "standard", "iterations": 1, "horizon": 100000}),
            "limit_exceeded",
            "horizon",
        ),
        (
            json!({"system": "pendulum", "method": "magic", "iterations": 1}),
            "invalid_field",
            "method",
        ),
    ] {
        let (s, b) = app.post("/v1/experiments", &body).await;
        assert_eq!(s, 422, "{b}");
        assert_eq!(b["error"]["code"], code, "{b}");
        assert!(
            b["error"]["message"].as_str().unwrap().contains(mentions),
            "{b}"
        );
    }
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0);

    // Cancel a running experiment: the numerics stop at the next check.
    let (s, acc) = app
        .post(
            "/v1/experiments",
            &json!({"system": "pendulum", "method": "standard", "iterations": 20}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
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
    let (s, j) = app
        .post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    assert_eq!(s, 200, "{j}");
    assert_eq!(j["cancel_requested"], true);
    let j = app.wait_job(&job, Duration::from_secs(300)).await;
    assert_eq!(j["status"], "cancelled", "{j}");
    let exp = acc["experiment"]["id"].as_str().unwrap();
    let (s, e) = app.get(&format!("/v1/experiments/{exp}/report")).await;
    assert_eq!(s, 409, "{e}");
    app.shutdown().await;
}

/// The Σ_κ and sparse options reach the learning loop: a fixed σ_κ² shows
/// up as the model's Σ_κ in the report (a learned one would not be exactly
/// 1e-6), and a threshold below the first model's 15 transitions makes that
/// model sparse with the asked number of inducing inputs. The spec is echoed
/// in the CLI's form.
#[tokio::test]
async fn experiment_options_reach_the_loop() {
    // The server's log in the test's output, should a request fail.
    let _ = tracing_subscriber::fmt().with_test_writer().try_init();
    let app = spawn_app().await;
    let (s, acc) = app
        .post(
            "/v1/experiments",
            &json!({"system": "pendulum", "method": "integral", "iterations": 1, "seed": 2,
                    "horizon": 15, "centres": 4,
                    "policy_budget": {"line_searches": 3, "evaluations": 8},
                    "train_budget": {"line_searches": 10},
                    "sigma_kappa": 1e-6, "fresh_starts": 1,
                    "sparse": {"threshold": 10, "inducing": 8, "subset": 12}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let echoed = &acc["experiment"];
    assert_eq!(echoed["sigma_kappa"], "1e-6", "{echoed}");
    assert_eq!(
        echoed["sparse"],
        json!({"threshold": 10, "inducing": 8, "subset": 12, "seed": 0})
    );
    assert_eq!(echoed["fresh_starts"], 1);
    let exp = echoed["id"].as_str().unwrap().to_string();
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    let done = app.wait_job(&job, Duration::from_secs(300)).await;
    assert_eq!(done["status"], "succeeded", "{done}");

    let (s, e) = app.get(&format!("/v1/experiments/{exp}")).await;
    assert_eq!(s, 200, "{e}");
    assert_eq!(e["sigma_kappa"], "1e-6");
    assert_eq!(e["sparse"], echoed["sparse"]);
    let it = &e["report"]["iterations"][0];
    assert_eq!(it["training_set_size"], 15, "{it}");
    let kappa = it["sigma_kappa"].as_array().expect("sigma_kappa");
    assert_eq!(kappa.len(), 1, "{it}");
    let k = kappa[0].as_f64().unwrap();
    assert!((k - 1e-6).abs() < 1e-15, "fixed σ_κ² 1e-6 not used: {k}");
    // One fresh start beside the warm start: two optimisations' values.
    let starts = it["optimiser"]["start_values"]
        .as_array()
        .expect("start_values");
    assert_eq!(starts.len(), 2, "{it}");
    let model = e["report"]["stored"][0]["model_id"].as_str().unwrap();
    let (s, m) = app.get(&format!("/v1/models/{model}")).await;
    assert_eq!(s, 200, "{m}");
    assert_eq!(m["metrics"]["sparse"], true, "{m}");
    assert_eq!(m["metrics"]["inducing"], 8, "{m}");

    // The other shapes are echoed in the same form (cancelled at once: only
    // the spec matters here).
    for (sigma, sparse, want_sigma, want_sparse) in [
        (json!({"factor": 100}), json!(false), "x100", json!(null)),
        (json!("x2.5"), json!(null), "x2.5", json!(null)),
        (
            json!("learned"),
            json!({"inducing": 50}),
            "learned",
            json!({"threshold": 400, "inducing": 50, "subset": 400, "seed": 0}),
        ),
        // The one set of sparse defaults (`SparseOptions::default`), the
        // same as POST /v1/models fills in (`sparse_defaults_are_one_set`).
        (
            json!("learned"),
            json!({}),
            "learned",
            json!({"threshold": 400, "inducing": 250, "subset": 400, "seed": 0}),
        ),
    ] {
        let (s, acc) = app
            .post(
                "/v1/experiments",
                &json!({"system": "pendulum", "method": "derivative", "iterations": 1,
                        "horizon": 10, "sigma_kappa": sigma, "sparse": sparse}),
            )
            .await;
        assert_eq!(s, 202, "{acc}");
        assert_eq!(acc["experiment"]["sigma_kappa"], want_sigma, "{acc}");
        assert_eq!(acc["experiment"]["sparse"], want_sparse, "{acc}");
        let job = acc["job"]["id"].as_str().unwrap();
        let (s, _) = app
            .post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
            .await;
        assert_eq!(s, 200);
    }
    // Absent options: learned Σ_κ and the CLI's sparse defaults, the
    // unicycle's scenario's (`settings_unicycle.m`'s induce: 300 inducing
    // inputs above 300 transitions, through `sim::unicycle`'s scenario).
    let (s, acc) = app
        .post(
            "/v1/experiments",
            &json!({"system": "unicycle", "method": "standard", "iterations": 1, "horizon": 5,
                    "initial_rollouts": 1}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    assert_eq!(acc["experiment"]["sigma_kappa"], "learned");
    assert_eq!(
        acc["experiment"]["sparse"],
        json!({"threshold": 300, "inducing": 300, "subset": 400, "seed": 0})
    );
    let job = acc["job"]["id"].as_str().unwrap();
    app.post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    app.shutdown().await;
}

/// The same experiment from both doors: for every system and method, `POST
/// /v1/experiments` with only `system` and `method` stores exactly the spec
/// `pilcod experiment SYSTEM --method METHOD` runs (reference:
/// `ExperimentArgs::parse_cli`, i.e. `ExperimentSpec::defaults`, the
/// system's scenario over the generic defaults), and GET shows it. No
/// workers: nothing runs.
#[tokio::test]
async fn a_bare_request_is_the_command_lines_experiment() {
    use pilcod::experiment::{ExperimentArgs, ExperimentSpec};
    use pilcod::sim::{self, Variant};

    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let mut checked = 0;
    for &system in sim::SYSTEM_NAMES {
        let pairs = !sim::by_name(system, Variant::Paper)
            .unwrap()
            .position_velocity_pairs()
            .is_empty();
        for method in ["standard", "integral", "derivative"] {
            if method != "standard" && !pairs {
                continue;
            }
            let (s, acc) = app
                .post(
                    "/v1/experiments",
                    &json!({"system": system, "method": method}),
                )
                .await;
            assert_eq!(s, 202, "{system} {method}: {acc}");
            let id = acc["experiment"]["id"].as_str().unwrap();
            let stored: ExperimentSpec = serde_json::from_value(
                app.store
                    .get_experiment(id.parse().unwrap())
                    .await
                    .unwrap()
                    .spec,
            )
            .unwrap();
            let cli = ExperimentArgs::parse_cli(&[system, "--method", method])
                .unwrap()
                .spec;
            assert_eq!(stored, cli, "{system} {method}");
            let (s, e) = app.get(&format!("/v1/experiments/{id}")).await;
            assert_eq!(s, 200, "{e}");
            assert_eq!(e["iterations"], cli.iterations, "{system} {method}: {e}");
            assert_eq!(e["fresh_starts"], cli.fresh_starts, "{system} {method}");
            assert_eq!(e["sparse"]["threshold"], cli.sparse.unwrap().threshold);
            assert_eq!(e["status"], "queued", "{e}");
            checked += 1;
        }
    }
    // The scenarios are in it: PILCO's unicycle runs 40 iterations.
    assert!(checked >= sim::SYSTEM_NAMES.len(), "{checked}");
    assert_eq!(
        ExperimentArgs::parse_cli(&["unicycle"])
            .unwrap()
            .spec
            .iterations,
        40
    );
    app.shutdown().await;
}

/// An experiment stored before the options existed (no `sigma_kappa`, no
/// `sparse` in its spec) still loads, as what it ran with: learned Σ_κ and
/// the default sparse settings.
#[tokio::test]
async fn experiment_stored_before_the_options_loads() {
    let app = spawn_app().await;
    let old_spec = json!({"system": "pendulum", "method": "integral", "iterations": 2, "seed": 1,
        "horizon": null, "initial_rollouts": 1, "centres": null,
        "policy_line_searches": 150, "policy_evaluations": 400,
        "train_line_searches": 150, "train_evaluations": 300});
    let mut tx = app.store.begin_write().await.unwrap();
    let id = pilcod::store::experiments::insert_tx(&mut tx, &old_spec, None, None)
        .await
        .unwrap();
    tx.commit().await.unwrap();
    let (s, e) = app.get(&format!("/v1/experiments/{id}")).await;
    assert_eq!(s, 200, "{e}");
    assert_eq!(e["sigma_kappa"], "learned");
    assert_eq!(
        e["sparse"],
        json!({"threshold": 400, "inducing": 250, "subset": 400, "seed": 0})
    );
    app.shutdown().await;
}

/// Bad Σ_κ and sparse options: 422 naming the field, nothing stored.
#[tokio::test]
async fn experiment_option_bad_input() {
    let app = spawn_app().await;
    let base = json!({"system": "pendulum", "method": "integral", "iterations": 1});
    let with = |k: &str, v: serde_json::Value| {
        let mut b = base.clone();
        b[k] = v;
        b
    };
    for (body, code, mentions) in [
        (
            with("sigma_kappa", json!(-1.0)),
            "invalid_value",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!(1e9)),
            "invalid_value",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!({"factor": 0})),
            "invalid_value",
            "sigma_kappa.factor",
        ),
        (
            with("sigma_kappa", json!({"factor": -3})),
            "invalid_value",
            "sigma_kappa.factor",
        ),
        (
            with("sigma_kappa", json!("NaN")),
            "invalid_value",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!("inf")),
            "invalid_value",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!("x0")),
            "invalid_value",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!("xNaN")),
            "invalid_value",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!("magic")),
            "invalid_value",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!([1e-8])),
            "invalid_field",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!({"fixed_std": [1e-4, 1e-4]})),
            "invalid_shape",
            "sigma_kappa",
        ),
        (
            with("sigma_kappa", json!({"variance": "small"})),
            "invalid_field",
            "sigma_kappa",
        ),
        (
            json!({"system": "pendulum", "method": "standard", "iterations": 1,
                   "sigma_kappa": {"factor": 10}}),
            "invalid_spec",
            "sigma_kappa",
        ),
        (
            with("sparse", json!({"inducing": 0})),
            "invalid_value",
            "sparse.inducing",
        ),
        (
            with("sparse", json!({"inducing": 300, "subset": 200})),
            "invalid_value",
            "sparse.inducing",
        ),
        (
            with("sparse", json!({"inducing": 5000})),
            "limit_exceeded",
            "sparse.inducing",
        ),
        (
            with("sparse", json!({"subset": 1, "inducing": 1})),
            "invalid_value",
            "sparse.subset",
        ),
        (
            with("sparse", json!({"subset": 100000})),
            "limit_exceeded",
            "sparse.subset",
        ),
        (
            with("sparse", json!({"threshold": 1000000})),
            "limit_exceeded",
            "sparse.threshold",
        ),
        (
            with("sparse", json!({"inducing": -1})),
            "invalid_field",
            "sparse",
        ),
        (
            with("sparse", json!({"bogus": 1})),
            "invalid_field",
            "sparse",
        ),
        (with("sparse", json!("yes")), "invalid_field", "sparse"),
        (
            with("sparse", json!([10, 8, 12])),
            "invalid_field",
            "sparse",
        ),
        (
            json!({"system": "pendulum", "method": "integral", "iterations": 40, "horizon": 100,
                   "sparse": false}),
            "limit_exceeded",
            "sparse",
        ),
        (
            with("system", json!("unicycle-2")),
            "invalid_value",
            "system",
        ),
        (
            with("fresh_starts", json!(11)),
            "limit_exceeded",
            "fresh_starts",
        ),
    ] {
        let (s, b) = app.post("/v1/experiments", &body).await;
        assert_eq!(s, 422, "{body} → {b}");
        assert_eq!(b["error"]["code"], code, "{body} → {b}");
        assert!(
            b["error"]["message"].as_str().unwrap().contains(mentions),
            "{body} → {b}"
        );
    }
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0, "{jobs}");
    let (_, datasets) = app.get("/v1/datasets").await;
    assert_eq!(datasets["items"].as_array().unwrap().len(), 0, "{datasets}");
    app.shutdown().await;
}

/// The string form of Σ_κ takes exactly what the document's `pattern`
/// matches (`options::SIGMA_KAPPA_TEXT_PATTERN`): spellings the core's
/// parser would read but the pattern does not (a sign) are a 422 naming
/// the field, and nothing is stored.
#[tokio::test]
async fn sigma_kappa_text_outside_the_documented_pattern_is_refused() {
    let app = spawn_app().await;
    for text in ["-0", "+1", "x+5"] {
        let (s, b) = app
            .post(
                "/v1/experiments",
                &json!({"system": "pendulum", "method": "integral", "iterations": 1,
                        "sigma_kappa": text}),
            )
            .await;
        assert_eq!(s, 422, "{text}: {b}");
        let message = b["error"]["message"].as_str().unwrap();
        assert!(message.starts_with("sigma_kappa: "), "{text}: {message}");
    }
    let (s, list) = app.get("/v1/experiments").await;
    assert_eq!(s, 200);
    assert_eq!(list["items"].as_array().unwrap().len(), 0, "{list}");
}

/// `evaluation` reaches the loop: the same experiment with particles, with
/// moment matching and with moment matching's policy-input noise (one seed, one random rollout, the warm start only,
/// so both first optimisations start from the same model and policy)
/// stores exactly the spec the command line builds for `--evaluation
/// particles --particles 8` / `--policy-input-noise` (reference:
/// `ExperimentArgs::parse_cli`), and the optimiser's J of that first policy
/// differs between them (J_P over 8 particles, moment matching's J, and J
/// with the policy seeing the learned noise), while every run succeeds.
#[tokio::test]
async fn the_particle_evaluation_reaches_the_loop() {
    use pilcod::experiment::{ExperimentArgs, ExperimentSpec};

    let app = spawn_app().await;
    let base = json!({"system": "pendulum", "method": "integral", "iterations": 1, "seed": 2,
                      "horizon": 10, "centres": 4, "fresh_starts": 0,
                      "policy_budget": {"line_searches": 3, "evaluations": 8},
                      "train_budget": {"line_searches": 10}});
    let cli_args = [
        "pendulum",
        "--method",
        "integral",
        "--iterations",
        "1",
        "--seed",
        "2",
        "--horizon",
        "10",
        "--centres",
        "4",
        "--fresh-starts",
        "0",
        "--policy-line-searches",
        "3",
        "--policy-evaluations",
        "8",
        "--train-line-searches",
        "10",
    ];
    let mut first_values = Vec::new();
    for (evaluation, shown, extra) in [
        (
            json!({"kind": "particles", "particles": 8}),
            json!({"kind": "particles", "particles": 8, "seed": 2}),
            vec!["--evaluation", "particles", "--particles", "8"],
        ),
        (
            json!({"kind": "moment_matching"}),
            json!({"kind": "moment_matching", "policy_input_noise": false}),
            vec![],
        ),
        (
            json!({"kind": "moment_matching", "policy_input_noise": true}),
            json!({"kind": "moment_matching", "policy_input_noise": true}),
            vec!["--policy-input-noise"],
        ),
    ] {
        let mut body = base.clone();
        body["evaluation"] = evaluation;
        let (s, acc) = app.post("/v1/experiments", &body).await;
        assert_eq!(s, 202, "{acc}");
        assert_eq!(acc["experiment"]["evaluation"], shown, "{acc}");
        let id = acc["experiment"]["id"].as_str().unwrap().to_string();
        let job = acc["job"]["id"].as_str().unwrap().to_string();
        let stored: ExperimentSpec = serde_json::from_value(
            app.store
                .get_experiment(id.parse().unwrap())
                .await
                .unwrap()
                .spec,
        )
        .unwrap();
        let args: Vec<&str> = cli_args.iter().copied().chain(extra).collect();
        let cli = ExperimentArgs::parse_cli(&args).unwrap().spec;
        assert_eq!(stored, cli, "{body}");
        let done = app.wait_job(&job, Duration::from_secs(300)).await;
        assert_eq!(done["status"], "succeeded", "{done}");
        let (s, e) = app.get(&format!("/v1/experiments/{id}")).await;
        assert_eq!(s, 200, "{e}");
        assert_eq!(e["evaluation"], shown, "{e}");
        let it = &e["report"]["iterations"][0];
        let start = it["optimiser"]["initial_value"]
            .as_f64()
            .expect("initial_value");
        assert!(start.is_finite(), "{it}");
        assert!(
            it["predicted_cost_to_go"].as_f64().unwrap().is_finite(),
            "{it}"
        );
        first_values.push(start);
    }
    assert_ne!(
        first_values[0], first_values[1],
        "particles and moment matching gave the same J of the first policy"
    );
    assert_ne!(
        first_values[1], first_values[2],
        "moment matching with and without the policy-input noise gave the same J"
    );
    app.shutdown().await;
}

/// Bad `evaluation` values, for experiments and studies (one check,
/// `http::experiments::loop_evaluation`): a 4xx naming the field, nothing
/// stored.
#[tokio::test]
async fn evaluation_bad_input() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let experiment = json!({"system": "pendulum", "method": "integral", "iterations": 1});
    let study = json!({"system": "pendulum", "methods": ["integral"], "seeds": 1, "iterations": 1});
    for (evaluation, mentions) in [
        (
            json!({"kind": "particles", "particles": 0}),
            "evaluation.particles",
        ),
        (
            json!({"kind": "particles", "particles": 1001}),
            "evaluation.particles",
        ),
        (json!({"kind": "particles", "particles": -3}), "evaluation"),
        (json!({"kind": "particles", "particles": 2.5}), "evaluation"),
        (json!({"kind": "sampling"}), "evaluation"),
        (json!({"particles": 8}), "evaluation"),
        (
            json!({"kind": "moment_matching", "particles": 8}),
            "evaluation",
        ),
        (
            json!({"kind": "moment_matching", "policy_input_noise": "yes"}),
            "evaluation",
        ),
        (
            json!({"kind": "particles", "policy_input_noise": true}),
            "evaluation",
        ),
        (json!("particles"), "evaluation"),
    ] {
        for (path, base) in [("/v1/experiments", &experiment), ("/v1/studies", &study)] {
            let mut body = base.clone();
            body["evaluation"] = evaluation.clone();
            let (s, b) = app.post(path, &body).await;
            assert!((400..500).contains(&s), "{path} {body} → {s} {b}");
            assert!(
                b["error"]["message"].as_str().unwrap().contains(mentions),
                "{path} {body} → {b}"
            );
        }
    }
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0, "{jobs}");
    for path in ["/v1/experiments", "/v1/studies"] {
        let (_, list) = app.get(path).await;
        assert_eq!(list["items"].as_array().unwrap().len(), 0, "{path}: {list}");
    }
    app.shutdown().await;
}
