//! Models over HTTP: train (standard, integral), import, predict.

use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app, trajectory};

async fn dataset_with_data(app: &TestApp, rollouts: usize, steps: usize) -> String {
    let ds = app.create_dataset().await;
    for r in 0..rollouts {
        let (s, b) = app
            .post(
                &format!("/v1/datasets/{ds}/rollouts"),
                &trajectory(steps, r as u64 + 1),
            )
            .await;
        assert_eq!(s, 201, "{b}");
    }
    ds
}

fn diag_input() -> Value {
    json!({"input": {"mean": [0.1, 0.2, 1.0],
                     "cov": [[0.01, 0.0, 0.0], [0.0, 0.02, 0.00005], [0.0, 0.00005, 0.0001]]}})
}

#[allow(clippy::needless_range_loop)]
fn assert_gaussian(g: &Value, dim: usize) {
    let mean = g["mean"].as_array().expect("mean");
    assert_eq!(mean.len(), dim, "{g}");
    let cov = g["cov"].as_array().expect("cov");
    assert_eq!(cov.len(), dim);
    for i in 0..dim {
        assert!(cov[i][i].as_f64().unwrap() >= 0.0, "{g}");
        for j in 0..dim {
            let (a, b) = (cov[i][j].as_f64().unwrap(), cov[j][i].as_f64().unwrap());
            assert!((a - b).abs() <= 1e-12 * (1.0 + a.abs()), "asymmetric {g}");
        }
    }
}

async fn train(app: &TestApp, ds: &str, method: &str) -> Value {
    let (s, acc) = app
        .post(
            "/v1/models",
            &json!({"dataset_id": ds, "method": method, "training": {"max_iters": 60, "restarts": 1}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    assert_eq!(acc["model"]["status"], "training");
    let job_id = acc["job"]["id"].as_str().unwrap().to_string();
    let job = app.wait_job(&job_id, Duration::from_secs(300)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["progress"]["stage"], "training", "{job}");
    let model_id = job["result"]["model_id"].as_str().unwrap().to_string();
    assert_eq!(model_id, acc["model"]["id"].as_str().unwrap());
    let (s, m) = app.get(&format!("/v1/models/{model_id}")).await;
    assert_eq!(s, 200);
    assert_eq!(m["status"], "ready", "{m}");
    m
}

/// Standard and integral models train as jobs and predict one and H steps
/// with consistent moments.
#[tokio::test]
async fn train_and_predict_standard_and_integral() {
    let app = spawn_app().await;
    let ds = dataset_with_data(&app, 2, 25).await;

    let std_model = train(&app, &ds, "standard").await;
    assert_eq!(std_model["hyperparameters"].as_array().unwrap().len(), 2);
    assert_eq!(
        std_model["gp_inputs"],
        json!(["dtheta", "sin(theta)", "cos(theta)", "u0"])
    );
    assert_eq!(
        std_model["hyperparameters"][0]["lengthscales"]
            .as_array()
            .unwrap()
            .len(),
        4
    );
    assert_eq!(std_model["metrics"]["n"], 50);
    assert_eq!(std_model["sigma_kappa"], json!([]));

    let int_model = train(&app, &ds, "integral").await;
    // Integral reconstruction: a GP for the velocity only; θ is reconstructed.
    let hs = int_model["hyperparameters"].as_array().unwrap();
    assert_eq!(hs.len(), 1);
    assert_eq!(hs[0]["state"], 0);
    assert_eq!(int_model["sigma_kappa"][0]["state"], 1);
    assert!(int_model["sigma_kappa"][0]["std"].as_f64().unwrap() >= 0.0);

    for m in [&std_model, &int_model] {
        let id = m["id"].as_str().unwrap();
        let (s, p) = app
            .post(&format!("/v1/models/{id}/predict"), &diag_input())
            .await;
        assert_eq!(s, 200, "{p}");
        assert_gaussian(&p["next_state"], 2);
        assert_gaussian(&p["delta"], 2);
        // next_state mean = input state mean + Δ mean.
        for (i, x) in [0.1, 0.2].iter().enumerate() {
            let next = p["next_state"]["mean"][i].as_f64().unwrap();
            let delta = p["delta"]["mean"][i].as_f64().unwrap();
            assert!((next - (x + delta)).abs() < 1e-12, "{p}");
        }
        assert_eq!(p["input_output_cov"].as_array().unwrap().len(), 3);

        let (s, h) = app
            .post(
                &format!("/v1/models/{id}/predict"),
                &json!({"initial": {"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]},
                        "horizon": 4, "actions": [[1.0], [1.0], [-1.0], [0.0]]}),
            )
            .await;
        assert_eq!(s, 200, "{h}");
        let steps = h["steps"].as_array().unwrap();
        assert_eq!(steps.len(), 4);
        for g in steps {
            assert_gaussian(g, 2);
        }
    }
    app.shutdown().await;
}

/// Importing hyperparameters gives exactly the one-step prediction the core
/// computes directly from the same data and hyperparameters (reference:
/// `DynamicsModel::from_hyperparameters` called in-process).
#[tokio::test]
async fn imported_hyperparameters_match_core() {
    use pilcod::core::dynamics::DynamicsModel;
    use pilcod::core::gp::SeArdHyper;
    use pilcod::core::moments::GaussianBlock;
    use pilcod::core::relations::{Method, ModelSpec, PositionVelocityPair};

    let app = spawn_app().await;
    let ds = dataset_with_data(&app, 1, 30).await;
    let hyp = json!({"lengthscales": [2.0, 1.5, 0.8, 3.0], "signal_std": 0.7, "noise_std": 0.01});
    let m = app.import_integral_model(&ds, &hyp).await;
    assert_eq!(m["status"], "ready");
    assert_eq!(m["metrics"]["imported"], true);
    assert_eq!(
        m["hyperparameters"][0]["signal_std"].as_f64().unwrap(),
        0.7f64.ln().exp()
    );
    let id = m["id"].as_str().unwrap();
    let (s, p) = app
        .post(&format!("/v1/models/{id}/predict"), &diag_input())
        .await;
    assert_eq!(s, 200, "{p}");

    // The same computation in-process.
    let data = app
        .store
        .load_transitions(uuid::Uuid::parse_str(&ds).unwrap(), None)
        .await
        .unwrap();
    let spec = ModelSpec::with_pairs(
        Method::Integral,
        2,
        1,
        0.1,
        vec![1],
        vec![PositionVelocityPair {
            position: 1,
            velocity: 0,
        }],
    );
    let h = SeArdHyper {
        log_lengthscales: nalgebra::DVector::from_vec(vec![
            2.0f64.ln(),
            1.5f64.ln(),
            0.8f64.ln(),
            3.0f64.ln(),
        ]),
        log_signal_std: 0.7f64.ln(),
        log_noise_std: 0.01f64.ln(),
    };
    let core = DynamicsModel::from_hyperparameters(spec, &data, &[h], &[0.001f64 * 0.001]).unwrap();
    let m0 = nalgebra::DVector::from_vec(vec![0.1, 0.2, 1.0]);
    let s0 = nalgebra::DMatrix::from_row_slice(
        3,
        3,
        &[0.01, 0.0, 0.0, 0.0, 0.02, 0.00005, 0.0, 0.00005, 0.0001],
    );
    let mo = core.moments(&m0, &s0).unwrap();
    for i in 0..2 {
        assert_eq!(
            p["next_state"]["mean"][i].as_f64().unwrap(),
            mo.mean[i],
            "{p}"
        );
        for j in 0..2 {
            assert_eq!(
                p["next_state"]["cov"][i][j].as_f64().unwrap(),
                mo.cov[(i, j)],
                "{p}"
            );
        }
    }
    app.shutdown().await;
}

/// Σ_κ has one shape across models, experiments and studies (issue 12):
/// `{"variance": …}` (σ_κ²) imports exactly what the deprecated
/// `{"fixed_std": [σ]}` imported with σ² (reference: the same request in
/// the former shape), a scalar variance stands for every reconstructed
/// state, and experiments and studies take the same shapes, shown in the
/// command line's form.
#[tokio::test]
async fn sigma_kappa_has_one_shape_across_the_api() {
    let app = spawn_app().await;
    let ds = dataset_with_data(&app, 1, 30).await;
    let hyp = json!({"lengthscales": [2.0, 1.5, 0.8, 3.0], "signal_std": 0.7, "noise_std": 0.01});
    let s2 = 0.001f64 * 0.001;
    let mut predictions = Vec::new();
    for sigma in [
        json!({"fixed_std": [0.001]}),
        json!({"variance": [s2]}),
        json!({"variance": s2}),
        json!(s2),
    ] {
        let (s, m) = app
            .post(
                "/v1/models",
                &json!({"dataset_id": ds, "method": "integral", "hyperparameters": [hyp],
                        "sigma_kappa": sigma}),
            )
            .await;
        assert_eq!(s, 201, "{sigma}: {m}");
        assert_eq!(
            m["sigma_kappa"][0]["std"].as_f64().unwrap(),
            s2.sqrt(),
            "{m}"
        );
        let id = m["id"].as_str().unwrap();
        let (s, p) = app
            .post(&format!("/v1/models/{id}/predict"), &diag_input())
            .await;
        assert_eq!(s, 200, "{p}");
        predictions.push(p);
    }
    assert!(
        predictions.windows(2).all(|w| w[0] == w[1]),
        "{predictions:?}"
    );

    for (body, code, mentions) in [
        // One value per reconstructed state or one for all (the core's check).
        (
            json!({"variance": [1e-6, 1e-6]}),
            "invalid_spec",
            "kappa has 2 entries",
        ),
        (
            json!({"variance": -1.0}),
            "invalid_value",
            "sigma_kappa.variance",
        ),
        (
            json!({"variance": []}),
            "invalid_shape",
            "sigma_kappa.variance",
        ),
        (json!({"factor": 2.0}), "invalid_spec", "sigma_kappa"),
        (json!({"std": 0.1}), "invalid_field", "sigma_kappa"),
    ] {
        let (s, e) = app
            .post(
                "/v1/models",
                &json!({"dataset_id": ds, "method": "integral", "hyperparameters": [hyp],
                        "sigma_kappa": body}),
            )
            .await;
        assert_eq!(s, 422, "{body}: {e}");
        assert_eq!(e["error"]["code"], code, "{body}: {e}");
        let msg = e["error"]["message"].as_str().unwrap();
        assert!(msg.contains(mentions), "{body}: {msg}");
    }

    // Experiments and studies: the same shapes, one value for all states.
    for (sigma, shown) in [
        (json!({"variance": 1e-6}), "1e-6"),
        (json!({"variance": [1e-6]}), "1e-6"),
        (json!({"factor": 100}), "x100"),
        (json!({"inflate": 100}), "x100"),
        (json!({"fixed_std": [0.5]}), "2.5e-1"),
        (json!("learned"), "learned"),
    ] {
        let (s, acc) = app
            .post(
                "/v1/experiments",
                &json!({"system": "pendulum", "method": "integral", "iterations": 1,
                        "horizon": 10, "sigma_kappa": sigma}),
            )
            .await;
        assert_eq!(s, 202, "{sigma}: {acc}");
        assert_eq!(acc["experiment"]["sigma_kappa"], shown, "{acc}");
        let job = acc["job"]["id"].as_str().unwrap();
        app.post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
            .await;
    }
    let (s, e) = app
        .post(
            "/v1/experiments",
            &json!({"system": "pendulum", "method": "integral", "iterations": 1,
                    "sigma_kappa": {"variance": [1e-6, 1e-4]}}),
        )
        .await;
    assert_eq!(s, 422, "{e}");
    assert_eq!(e["error"]["code"], "invalid_shape", "{e}");
    let (s, acc) = app
        .post(
            "/v1/studies",
            &json!({"system": "pendulum", "methods": ["integral"], "seeds": 1, "iterations": 1,
                    "horizon": 10, "sigma_kappa": [{"variance": 1e-8}, {"factor": 10}, "learned"]}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    assert_eq!(
        acc["study"]["sigma_kappa"],
        json!(["1e-8", "x10", "learned"]),
        "{acc}"
    );
    let job = acc["job"]["id"].as_str().unwrap();
    app.post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    app.shutdown().await;
}

/// Model requests and predictions with bad input: 4xx, right code, nothing stored.
#[tokio::test]
async fn bad_model_and_prediction_input() {
    let app = spawn_app().await;
    let ds = dataset_with_data(&app, 1, 20).await;
    let hyp = json!({"lengthscales": [1.0, 1.0, 1.0, 1.0], "signal_std": 1.0, "noise_std": 0.1});
    let (s, m) = app
        .post("/v1/models", &json!({"dataset_id": ds, "method": "standard", "hyperparameters": [hyp.clone(), hyp.clone()]}))
        .await;
    assert_eq!(s, 201, "{m}");
    let model = m["id"].as_str().unwrap().to_string();
    let predict = format!("/v1/models/{model}/predict");
    let missing = uuid::Uuid::now_v7();
    let cases: Vec<(&str, String, Value, u16, &str, &str)> = vec![
        (
            "unknown dataset",
            "/v1/models".into(),
            json!({"dataset_id": missing, "method": "standard"}),
            404,
            "not_found",
            "dataset",
        ),
        (
            "unknown method",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "magic"}),
            422,
            "invalid_field",
            "method",
        ),
        (
            "wrong hyper count",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "hyperparameters": [hyp.clone()]}),
            422,
            "invalid_shape",
            "hyperparameters",
        ),
        (
            "bad lengthscale",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "integral", "sigma_kappa": {"fixed_std": [0.1]},
            "hyperparameters": [{"lengthscales": [1.0, -1.0, 1.0, 1.0], "signal_std": 1.0, "noise_std": 0.1}]}),
            422,
            "invalid_value",
            "hyperparameters[0].lengthscales[1]",
        ),
        (
            "import without kappa",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "integral",
            "hyperparameters": [{"lengthscales": [1.0, 1.0, 1.0, 1.0], "signal_std": 1.0, "noise_std": 0.1}]}),
            422,
            "invalid_spec",
            "sigma_kappa",
        ),
        (
            "unknown rollout",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "rollout_ids": [missing]}),
            404,
            "not_found",
            "rollout_ids[0]",
        ),
        (
            "kappa on standard",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sigma_kappa": {"inflate": 2.0}}),
            422,
            "invalid_spec",
            "sigma_kappa",
        ),
        (
            "bad pair",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "integral", "pairs": [[0, 0]]}),
            422,
            "invalid_spec",
            "same state",
        ),
        (
            "sparse without inducing inputs",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sparse": {"inducing": 0}}),
            422,
            "invalid_value",
            "sparse.inducing",
        ),
        (
            "sparse absurd inducing",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sparse": {"inducing": 1000000}}),
            422,
            "limit_exceeded",
            "sparse.inducing",
        ),
        (
            "sparse subset of one",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sparse": {"inducing": 10, "subset": 1}}),
            422,
            "invalid_value",
            "sparse.subset",
        ),
        (
            "sparse absurd subset",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "integral", "sparse": {"inducing": 10, "subset": 10000000}}),
            422,
            "limit_exceeded",
            "sparse.subset",
        ),
        (
            "sparse absurd threshold",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sparse": {"inducing": 10, "threshold": 10000000}}),
            422,
            "limit_exceeded",
            "sparse.threshold",
        ),
        (
            "sparse negative inducing",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sparse": {"inducing": -3}}),
            422,
            "invalid_field",
            "sparse.inducing",
        ),
        (
            "sparse unknown field",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sparse": {"inducing": 10, "optimise": true}}),
            422,
            "invalid_field",
            "optimise",
        ),
        (
            "sparse with imported hyperparameters",
            "/v1/models".into(),
            json!({"dataset_id": ds, "method": "standard", "sparse": {"inducing": 10},
                   "hyperparameters": [hyp.clone(), hyp.clone()]}),
            422,
            "invalid_spec",
            "sparse",
        ),
        (
            "input wrong dim",
            predict.clone(),
            json!({"input": {"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}}),
            422,
            "invalid_shape",
            "input.mean",
        ),
        (
            "not symmetric",
            predict.clone(),
            json!({"input": {"mean": [0.0, 0.0, 0.0], "cov": [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}}),
            422,
            "not_symmetric",
            "input.cov",
        ),
        (
            "not psd",
            predict.clone(),
            json!({"input": {"mean": [0.0, 0.0, 0.0], "cov": [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}}),
            422,
            "not_psd",
            "input.cov",
        ),
        (
            "huge mean",
            predict.clone(),
            json!({"input": {"mean": [0.0, 1e200, 0.0], "cov": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}}),
            422,
            "out_of_range",
            "input.mean[1]",
        ),
        (
            "horizon over limit",
            predict.clone(),
            json!({"initial": {"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}, "horizon": 100000, "actions": []}),
            422,
            "limit_exceeded",
            "horizon",
        ),
        (
            "actions wrong count",
            predict.clone(),
            json!({"initial": {"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}, "horizon": 3, "actions": [[0.0]]}),
            422,
            "invalid_shape",
            "actions",
        ),
        (
            "neither form",
            predict.clone(),
            json!({}),
            422,
            "invalid_shape",
            "input",
        ),
        (
            "unknown model",
            format!("/v1/models/{missing}/predict"),
            diag(),
            404,
            "not_found",
            "model",
        ),
    ];
    for (name, path, body, status, code, mentions) in cases {
        let (s, b) = app.post(&path, &body).await;
        assert_eq!(s, status, "{name}: {b}");
        assert_eq!(b["error"]["code"], code, "{name}: {b}");
        let msg = b["error"]["message"].as_str().unwrap_or("");
        assert!(
            msg.contains(mentions),
            "{name}: {msg:?} should mention {mentions:?}"
        );
    }
    // Only the one good model exists; no job was queued.
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0);
    let models: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM models")
        .fetch_one(app.store.pool())
        .await
        .unwrap();
    assert_eq!(models, 1);
    app.shutdown().await;
}

fn diag() -> Value {
    diag_input()
}

/// Trains a model with the given extra request fields and returns it once ready.
async fn train_with(app: &TestApp, ds: &str, method: &str, extra: Value) -> Value {
    let mut body = json!({"dataset_id": ds, "method": method,
                          "training": {"max_iters": 60, "restarts": 1}});
    if let (Some(b), Some(e)) = (body.as_object_mut(), extra.as_object()) {
        for (k, v) in e {
            b.insert(k.clone(), v.clone());
        }
    }
    let (s, acc) = app.post("/v1/models", &body).await;
    assert_eq!(s, 202, "{acc}");
    let job_id = acc["job"]["id"].as_str().unwrap().to_string();
    let job = app.wait_job(&job_id, Duration::from_secs(300)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let id = acc["model"]["id"].as_str().unwrap();
    let (s, m) = app.get(&format!("/v1/models/{id}")).await;
    assert_eq!(s, 200, "{m}");
    assert_eq!(m["status"], "ready", "{m}");
    m
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// Reference: `core::gp::sparse::SparseOptions::default`, the one set of
/// sparse defaults; `/v1/experiments` fills in the same (its echo test).
#[tokio::test]
async fn sparse_defaults_are_one_set() {
    let app = spawn_app().await;
    let ds = dataset_with_data(&app, 1, 10).await;
    for (asked, shown) in [
        (
            json!({}),
            json!({"threshold": 400, "inducing": 250, "subset": 400, "seed": 0}),
        ),
        (
            json!({"inducing": 20, "seed": 7}),
            json!({"threshold": 400, "inducing": 20, "subset": 400, "seed": 7}),
        ),
    ] {
        let (s, acc) = app
            .post(
                "/v1/models",
                &json!({"dataset_id": ds, "method": "standard", "sparse": asked}),
            )
            .await;
        assert_eq!(s, 202, "{acc}");
        assert_eq!(acc["model"]["sparse"], shown, "{acc}");
    }
}

/// Sparse (FITC) models over HTTP. Reference: the full GP trained on the
/// same 90 transitions. The sparse model trains its hyperparameters on a
/// 70-transition subset and predicts through 45 inducing inputs; its
/// one-step and 5-step predictive means must lie within 5 % of the full
/// model's predictive standard deviation (+ 1e-3) of the full model's, and
/// its variances within 10 % (+ 1e-5). (Observed here: mean differences
/// ~1e-4 at std ~0.1, variances within 0.5 %; with 3 inducing inputs the
/// check fails.) The stored
/// sparse model, rebuilt from the database as after a restart, predicts
/// exactly what the trained one did (reference: the HTTP answer).
#[tokio::test]
async fn sparse_model_predicts_like_full_model() {
    use pilcod::core::moments::GaussianBlock;
    use pilcod::jobs::models::{FittedParams, MetricsDoc, ModelRequest, rebuild};

    const M: usize = 45;
    let app = spawn_app().await;
    let ds = dataset_with_data(&app, 3, 30).await;
    for method in ["standard", "integral"] {
        let full = train_with(&app, &ds, method, json!({})).await;
        assert_eq!(full["metrics"]["sparse"], false, "{full}");
        assert!(full["metrics"]["inducing"].is_null(), "{full}");
        assert!(full["sparse"].is_null(), "{full}");
        let sparse = train_with(
            &app,
            &ds,
            method,
            json!({"sparse": {"inducing": M, "threshold": 60, "subset": 70}}),
        )
        .await;
        assert_eq!(sparse["metrics"]["n"], 90, "{sparse}");
        assert_eq!(sparse["metrics"]["sparse"], true, "{sparse}");
        assert_eq!(sparse["metrics"]["inducing"], M, "{sparse}");
        assert_eq!(
            sparse["sparse"],
            json!({"inducing": M, "threshold": 60, "subset": 70, "seed": 0})
        );
        let (fid, sid) = (full["id"].as_str().unwrap(), sparse["id"].as_str().unwrap());

        let close = |what: &str, f: &Value, s: &Value| {
            let (fm, sm) = (floats(&f["mean"]), floats(&s["mean"]));
            for i in 0..fm.len() {
                let fv = f["cov"][i][i].as_f64().unwrap();
                let sv = s["cov"][i][i].as_f64().unwrap();
                assert!(
                    (fm[i] - sm[i]).abs() <= 0.05 * fv.sqrt() + 1e-3,
                    "{method} {what} mean[{i}]: full {} vs sparse {} (full std {})",
                    fm[i],
                    sm[i],
                    fv.sqrt()
                );
                assert!(
                    (sv - fv).abs() <= 0.1 * fv + 1e-5,
                    "{method} {what} var[{i}]: full {fv} vs sparse {sv}"
                );
            }
        };
        let (s1, pf) = app
            .post(&format!("/v1/models/{fid}/predict"), &diag_input())
            .await;
        let (s2, ps) = app
            .post(&format!("/v1/models/{sid}/predict"), &diag_input())
            .await;
        assert_eq!((s1, s2), (200, 200), "{pf} {ps}");
        close("one step", &pf["next_state"], &ps["next_state"]);

        let h = json!({"initial": {"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]},
                       "horizon": 5, "actions": [[1.0], [1.0], [-1.0], [0.0], [2.0]]});
        let (s1, hf) = app.post(&format!("/v1/models/{fid}/predict"), &h).await;
        let (s2, hs) = app.post(&format!("/v1/models/{sid}/predict"), &h).await;
        assert_eq!((s1, s2), (200, 200), "{hf} {hs}");
        for t in 0..5 {
            assert_gaussian(&hs["steps"][t], 2);
            close(&format!("step {}", t + 1), &hf["steps"][t], &hs["steps"][t]);
        }

        // Rebuilt from the stored row (as after a restart): same prediction.
        let row = app
            .store
            .get_model(uuid::Uuid::parse_str(sid).unwrap())
            .await
            .unwrap();
        let req: ModelRequest = serde_json::from_value(row.spec.clone()).unwrap();
        let params: FittedParams = serde_json::from_value(row.params.clone().unwrap()).unwrap();
        let metrics: MetricsDoc = serde_json::from_value(row.metrics.clone().unwrap()).unwrap();
        assert_eq!(params.inducing.as_ref().map(Vec::len), Some(M));
        let data = app
            .store
            .load_transitions(row.dataset_id, Some(&req.rollout_ids))
            .await
            .unwrap();
        let rebuilt = rebuild(&req, &params, &metrics, &data).unwrap();
        assert_eq!(rebuilt.gp().support.nrows(), M);
        let m0 = nalgebra::DVector::from_vec(vec![0.1, 0.2, 1.0]);
        let s0 = nalgebra::DMatrix::from_row_slice(
            3,
            3,
            &[0.01, 0.0, 0.0, 0.0, 0.02, 0.00005, 0.0, 0.00005, 0.0001],
        );
        let mo = rebuilt.moments(&m0, &s0).unwrap();
        for i in 0..2 {
            let got = ps["next_state"]["mean"][i].as_f64().unwrap();
            assert!(
                (got - mo.mean[i]).abs() <= 1e-12 * (1.0 + got.abs()),
                "{method}: rebuilt {} vs served {got}",
                mo.mean[i]
            );
        }
    }
    app.shutdown().await;
}
