//! Relations over HTTP, as an external client with its own plant uses them
//! (issue 11): the client simulates the common RL benchmark's pendulum —
//! semi-implicit Euler, θ = 0 upright, Δt = 0.05, |u| ≤ 2, θ̇ clipped to
//! ±8, angles wrapped to (−π, π], measurement noise 0.01
//! (../shared/SYSTEMS.md, last section) — uploads rollouts, trains
//! integral models with each relation, reads their diagnostics, predicts
//! and optimises a policy.
//!
//! Reference for the warnings: the plant satisfies Δθ = Δt θ̇_{t+1}
//! exactly, so eq. 8's trapezoid leaves the systematic residual
//! (Δt/2) Δθ̇ (a warning), `semi_implicit_euler` only the noise, and
//! `learned` recovers (a, b) = (1, 1) within its standard errors.

use std::f64::consts::PI;
use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app};

const DT: f64 = 0.05;

/// A small deterministic generator (LCG + Box–Muller), the client's own.
struct Lcg(u64);

impl Lcg {
    fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (a, b) = (self.uniform(), self.uniform());
        (-2.0 * a.ln()).sqrt() * (2.0 * PI * b).cos()
    }
}

fn wrap(theta: f64) -> f64 {
    let t = (theta + PI).rem_euclid(2.0 * PI) - PI;
    if t <= -PI { t + 2.0 * PI } else { t }
}

/// One rollout of `steps` steps from hanging down (θ ≈ π), as the client
/// records it: state [θ̇, θ] observed with noise 0.01; actions random in
/// [−2, 2] (`pump` false) or pumping energy, u = 2 sign(θ̇) ± 1.
fn client_rollout(rng: &mut Lcg, steps: usize, pump: bool) -> Value {
    let (g, m, l) = (10.0, 1.0, 1.0);
    let mut th = PI + 0.1 * rng.normal();
    let mut thd = 0.1 * rng.normal();
    let obs = |rng: &mut Lcg, thd: f64, th: f64| {
        vec![thd + 0.01 * rng.normal(), wrap(th + 0.01 * rng.normal())]
    };
    let mut states = vec![obs(rng, thd, th)];
    let mut actions = Vec::new();
    for _ in 0..steps {
        let u: f64 = if pump {
            let s = if thd >= 0.0 { 1.0 } else { -1.0 };
            (2.0 * s + (2.0 * rng.uniform() - 1.0)).clamp(-2.0, 2.0)
        } else {
            4.0 * rng.uniform() - 2.0
        };
        thd =
            (thd + (3.0 * g / (2.0 * l) * th.sin() + 3.0 * u / (m * l * l)) * DT).clamp(-8.0, 8.0);
        th = wrap(th + thd * DT);
        states.push(obs(rng, thd, th));
        actions.push(vec![u]);
    }
    json!({"states": states, "actions": actions})
}

async fn upload_plant_data(app: &TestApp, extra: Value) -> String {
    let mut ds = json!({
        "name": "semi-implicit pendulum", "state_dim": 2, "action_dim": 1, "dt": DT,
        "state_names": ["theta_dot", "theta"], "angle_states": [1],
        "action_bounds": [2.0], "position_velocity_pairs": [[1, 0]]
    });
    if let (Some(o), Some(e)) = (ds.as_object_mut(), extra.as_object()) {
        o.extend(e.clone());
    }
    let (s, b) = app.post("/v1/datasets", &ds).await;
    assert_eq!(s, 201, "{b}");
    let id = b["id"].as_str().unwrap().to_string();
    let mut rng = Lcg(11);
    for pump in [false, true, true] {
        let (s, b) = app
            .post(
                &format!("/v1/datasets/{id}/rollouts"),
                &client_rollout(&mut rng, 100, pump),
            )
            .await;
        assert_eq!(s, 201, "{b}");
    }
    id
}

async fn train(app: &TestApp, body: Value) -> Value {
    let job = app.run_job("/v1/models", &body).await;
    let id = job["result"]["model_id"].as_str().unwrap();
    let (s, m) = app.get(&format!("/v1/models/{id}")).await;
    assert_eq!(s, 200, "{m}");
    m
}

fn training() -> Value {
    json!({"max_iters": 40, "restarts": 1})
}

#[tokio::test]
async fn an_external_semi_implicit_plant_with_each_relation() {
    let app = spawn_app().await;
    let ds = upload_plant_data(&app, json!({})).await;

    let mut models = Vec::new();
    for relation in ["trapezoid", "semi_implicit_euler", "learned"] {
        let m = train(
            &app,
            json!({"dataset_id": ds, "method": "integral", "relations": [relation],
                   "training": training()}),
        )
        .await;
        assert_eq!(m["relations"], json!([relation]), "{m}");
        let metrics = &m["metrics"];
        let rel = &metrics["relations"][0];
        assert_eq!(rel["state"], 1, "{metrics}");
        assert_eq!(rel["state_name"], "theta");
        assert_eq!(rel["relation"], relation);
        assert_eq!(rel["n"], 300);
        for f in [
            "residual_mean",
            "residual_std",
            "change_std",
            "explained",
            "sigma_kappa",
            "sigma_kappa_relative",
        ] {
            assert!(rel[f].as_f64().is_some_and(f64::is_finite), "{f}: {rel}");
        }
        let warnings = metrics["warnings"].as_array().unwrap();
        match relation {
            "trapezoid" => {
                assert_eq!(warnings.len(), 1, "{metrics}");
                let w = warnings[0].as_str().unwrap();
                assert!(
                    w.contains("Δtheta") && w.contains("learned"),
                    "the warning names the state and the remedy: {w}"
                );
                assert_eq!(rel["warnings"], metrics["warnings"]);
                assert!(rel["learned"].is_null());
            }
            "semi_implicit_euler" => {
                assert!(warnings.is_empty(), "{metrics}");
                // Only the measurement noise is left: its residual is
                // that of θ's two noisy observations, √2 · 0.01.
                let std = rel["residual_std"].as_f64().unwrap();
                assert!(std < 0.03, "{rel}");
            }
            _ => {
                assert!(warnings.is_empty(), "{metrics}");
                let l = &rel["learned"];
                assert_eq!(l["terms"], json!(["a", "b"]), "{rel}");
                for (j, truth) in [(0, 1.0), (1, 1.0)] {
                    let c = l["coefficients"][j].as_f64().unwrap();
                    let se = l["std_errors"][j].as_f64().unwrap();
                    assert!(se > 0.0 && se < 0.1, "{l}");
                    assert!((c - truth).abs() < 4.0 * se, "term {j}: {c} ± {se}");
                }
            }
        }
        models.push(m);
    }
    // The matching relation leaves far less to σ_κ than eq. 8 does.
    let sk = |m: &Value| {
        m["metrics"]["relations"][0]["sigma_kappa"]
            .as_f64()
            .unwrap()
    };
    assert!(
        sk(&models[1]) < 0.5 * sk(&models[0]),
        "{} vs {}",
        sk(&models[1]),
        sk(&models[0])
    );

    // Predict with the learned relation: one step from hanging down, and H
    // steps under an open-loop action sequence (the wrapped angle crosses
    // ±π without a jump of 2π in the predicted mean).
    let learned = models[2]["id"].as_str().unwrap();
    let (s, p) = app
        .post(
            &format!("/v1/models/{learned}/predict"),
            &json!({"input": {"mean": [0.0, PI - 0.05, 2.0],
                              "cov": [[1e-4, 0.0, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 0.0]]}}),
        )
        .await;
    assert_eq!(s, 200, "{p}");
    let dth = p["delta"]["mean"][1].as_f64().unwrap();
    let ddot = p["delta"]["mean"][0].as_f64().unwrap();
    // The learned law itself: Δθ = a Δt θ̇ + b Δt Δθ̇ with θ̇ = 0, a = b ≈ 1.
    assert!(
        (dth - DT * ddot).abs() < 0.01,
        "Δθ {dth} vs Δt Δθ̇ {}",
        DT * ddot
    );
    let (s, p) = app
        .post(
            &format!("/v1/models/{learned}/predict"),
            &json!({"initial": {"mean": [0.0, PI], "cov": [[1e-4, 0.0], [0.0, 1e-4]]},
                    "horizon": 5, "actions": [[2.0], [2.0], [2.0], [2.0], [2.0]]}),
        )
        .await;
    assert_eq!(s, 200, "{p}");
    assert_eq!(p["steps"].as_array().unwrap().len(), 5);

    // Optimise a policy on the learned model: a cost on the angle alone
    // with θ = 0 upright (the saturating cost over (sin θ, cos θ)).
    let job = app
        .run_job(
            "/v1/policies/optimize",
            &json!({"model_id": learned, "policy": {"type": "rbf", "centres": 5},
                    "cost": {"type": "saturating", "target": [0.0, 0.0], "width": 0.5},
                    "initial": {"mean": [0.0, PI], "cov": [[0.01, 0.0], [0.0, 0.01]]},
                    "horizon": 20, "budget": {"line_searches": 5, "evaluations": 15}}),
        )
        .await;
    let value = job["result"]["value"].as_f64().unwrap();
    assert!(value.is_finite() && value <= job["result"]["initial_value"].as_f64().unwrap());
    let policy = job["result"]["policy_id"].as_str().unwrap();
    let (s, a) = app
        .post(
            &format!("/v1/policies/{policy}/act"),
            &json!({"state": [0.0, PI]}),
        )
        .await;
    assert_eq!(s, 200, "{a}");
    assert!(a["action"][0].as_f64().unwrap().abs() <= 2.0);
    app.shutdown().await;
}

/// The dataset's default relation per pair is used by a model that gives
/// none (and shown on both); a model's own relations override it.
#[tokio::test]
async fn the_dataset_carries_a_default_relation_per_pair() {
    let app = spawn_app().await;
    let ds = upload_plant_data(&app, json!({"relations": ["semi_implicit_euler"]})).await;
    let (s, d) = app.get(&format!("/v1/datasets/{ds}")).await;
    assert_eq!(s, 200);
    assert_eq!(d["relations"], json!(["semi_implicit_euler"]), "{d}");
    let m = train(
        &app,
        json!({"dataset_id": ds, "method": "integral", "training": training()}),
    )
    .await;
    assert_eq!(m["relations"], json!(["semi_implicit_euler"]), "{m}");
    assert!(
        m["metrics"]["warnings"].as_array().unwrap().is_empty(),
        "{m}"
    );
    // An explicit linear row of eq. 7 equal to semi-implicit Euler:
    // Δθ = Δt θ̇_t + Δt Δθ̇ over ξ = [x_t; u_t; Δx].
    let m = train(
        &app,
        json!({"dataset_id": ds, "method": "integral", "training": training(),
               "relations": [{"linear": {"state": [DT, 0.0], "action": [0.0], "change": [DT, 0.0]}}]}),
    )
    .await;
    let rel = &m["metrics"]["relations"][0];
    assert_eq!(rel["relation"], "linear", "{m}");
    assert!(rel["residual_std"].as_f64().unwrap() < 0.03, "{rel}");
    // Standard models ignore the dataset's relations.
    let m = train(
        &app,
        json!({"dataset_id": ds, "method": "standard", "training": training()}),
    )
    .await;
    assert_eq!(m["relations"], json!([]), "{m}");
    app.shutdown().await;
}

/// Every new field's bad input: 422 naming the field, and nothing stored
/// (no dataset, no model job, no experiment or study job).
#[tokio::test]
async fn bad_relations_are_refused_naming_the_field() {
    let app = spawn_app().await;
    let ds = app.create_dataset().await;
    let (s, b) = app
        .post(
            &format!("/v1/datasets/{ds}/rollouts"),
            &crate::helpers::trajectory(30, 1),
        )
        .await;
    assert_eq!(s, 201, "{b}");
    let mut dataset = crate::helpers::pendulum_dataset();
    let with = |v: &mut Value, k: &str, x: Value| {
        v.as_object_mut().unwrap().insert(k.into(), x);
    };
    let model = |rel: Value| json!({"dataset_id": ds, "method": "integral", "relations": rel});
    let lin =
        |s: Value, a: Value, c: Value| json!([{"linear": {"state": s, "action": a, "change": c}}]);
    let cases: Vec<(&str, &str, Value, &str)> = vec![
        (
            "unknown name",
            "/v1/models",
            model(json!(["sideways"])),
            "relations[0]: unknown relation",
        ),
        (
            "wrong count",
            "/v1/models",
            model(json!(["euler", "euler"])),
            "relations: has 2 entries",
        ),
        (
            "empty list",
            "/v1/models",
            model(json!([])),
            "relations: has 0 entries",
        ),
        (
            "not a relation",
            "/v1/models",
            model(json!([3])),
            "relations[0]",
        ),
        (
            "unknown object",
            "/v1/models",
            model(json!([{"law": {"a": 1}}])),
            "relations[0]",
        ),
        (
            "linear state length",
            "/v1/models",
            model(lin(json!([0.1]), json!([0.0]), json!([0.1, 0.0]))),
            "relations[0].linear.state",
        ),
        (
            "linear action length",
            "/v1/models",
            model(lin(json!([0.1, 0.0]), json!([]), json!([0.1, 0.0]))),
            "relations[0].linear.action",
        ),
        (
            "linear change length",
            "/v1/models",
            model(lin(json!([0.1, 0.0]), json!([0.0]), json!([0.1]))),
            "relations[0].linear.change",
        ),
        (
            "linear change on a reconstructed state",
            "/v1/models",
            model(lin(json!([0.1, 0.0]), json!([0.0]), json!([0.1, 1.0]))),
            "relations: invalid specification: pair 0: linear relation: change[1] must be 0",
        ),
        (
            "learned term out of range",
            "/v1/models",
            model(json!([{"learned": {"actions": [1]}}])),
            "relations[0].learned.actions[0]",
        ),
        (
            "learned term on the velocity",
            "/v1/models",
            model(json!([{"learned": {"states": [0]}}])),
            "relations: invalid specification: pair 0: relation term on state 0, the pair's velocity",
        ),
        (
            "relations for standard",
            "/v1/models",
            json!({"dataset_id": ds, "method": "standard", "relations": ["euler"]}),
            "relations: the standard method",
        ),
        (
            "euler cannot be inverted",
            "/v1/models",
            json!({"dataset_id": ds, "method": "derivative", "relations": ["euler"]}),
            "relations: invalid specification: pair 0: the euler relation does not involve the velocity's change",
        ),
        (
            "experiment relation",
            "/v1/experiments",
            json!({"system": "pendulum-euler", "method": "integral", "iterations": 1, "relation": "sideways"}),
            "relation: unknown relation",
        ),
        (
            "experiment relation for standard",
            "/v1/experiments",
            json!({"system": "pendulum-euler", "method": "standard", "iterations": 1, "relation": "learned"}),
            "relation: the standard method",
        ),
        (
            "experiment linear length",
            "/v1/experiments",
            json!({"system": "pendulum-euler", "method": "integral", "iterations": 1,
                   "relation": {"linear": {"state": [0.05], "action": [0.0], "change": [0.05, 0.0]}}}),
            "relation.linear.state",
        ),
        (
            "study relation",
            "/v1/studies",
            json!({"system": "pendulum-euler", "methods": ["integral"], "relations": ["learned", "sideways"]}),
            "relations[1]: unknown relation",
        ),
        (
            "study relation twice",
            "/v1/studies",
            json!({"system": "pendulum-euler", "methods": ["integral"], "relations": ["learned", "learned"]}),
            "relations: learned is given twice",
        ),
        (
            "study relations without a reconstructing method",
            "/v1/studies",
            json!({"system": "pendulum-euler", "methods": ["standard"], "relations": ["learned"]}),
            "relations: the study's only method is standard",
        ),
    ];
    let mut ds_cases = Vec::new();
    for (name, rel, mention) in [
        (
            "dataset relations count",
            json!(["euler", "euler"]),
            "relations: has 2 entries",
        ),
        (
            "dataset relation name",
            json!(["sideways"]),
            "relations[0]: unknown relation",
        ),
        (
            "dataset linear length",
            lin(json!([0.1, 0.0, 0.0]), json!([0.0]), json!([0.1, 0.0])),
            "relations[0].linear.state",
        ),
    ] {
        with(&mut dataset, "relations", rel);
        ds_cases.push((name, "/v1/datasets", dataset.clone(), mention));
    }
    let mut no_pairs = crate::helpers::pendulum_dataset();
    with(&mut no_pairs, "position_velocity_pairs", json!([]));
    with(&mut no_pairs, "relations", json!(["euler"]));
    ds_cases.push((
        "dataset relations without pairs",
        "/v1/datasets",
        no_pairs,
        "relations: the dataset has no",
    ));
    for (name, path, body, mention) in cases.into_iter().chain(ds_cases) {
        let (s, b) = app.post(path, &body).await;
        assert_eq!(s, 422, "{name}: {b}");
        let msg = b["error"]["message"].as_str().unwrap_or("");
        assert!(
            msg.contains(mention),
            "{name}: {msg:?} should mention {mention:?}"
        );
    }
    let (_, list) = app.get("/v1/datasets").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 1, "{list}");
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(
        jobs["items"].as_array().map_or(usize::MAX, Vec::len),
        0,
        "{jobs}"
    );
    app.shutdown().await;
}

/// An experiment takes the relation (`--relation`), its report's
/// iterations carry the diagnostics and the learned law, and the stored
/// model of each iteration is rebuilt with exactly that law: it predicts,
/// and shows the relation and its metrics like a trained one.
#[tokio::test]
async fn an_experiment_runs_with_a_learned_relation() {
    let app = spawn_app().await;
    let (s, acc) = app
        .post(
            "/v1/experiments",
            &json!({"system": "pendulum-euler", "method": "integral", "relation": "learned",
                    "iterations": 1, "seed": 2, "horizon": 30, "centres": 4,
                    "policy_budget": {"line_searches": 3, "evaluations": 8},
                    "train_budget": {"line_searches": 10}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    assert_eq!(acc["experiment"]["relation"], "learned", "{acc}");
    let job = acc["job"]["id"].as_str().unwrap();
    let done = app.wait_job(job, Duration::from_secs(300)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let exp = acc["experiment"]["id"].as_str().unwrap();
    let (s, e) = app.get(&format!("/v1/experiments/{exp}")).await;
    assert_eq!(s, 200, "{e}");
    assert_eq!(e["report"]["relation"], "learned");
    let it = &e["report"]["iterations"][0];
    assert_eq!(e["warnings"], it["warnings"], "{e}");
    let rel = &it["relations"][0];
    assert_eq!(rel["relation"], "learned", "{it}");
    let coef = rel["learned"]["coefficients"].as_array().expect("the fit");
    assert_eq!(coef.len(), 2);
    let model = e["report"]["stored"][0]["model_id"].as_str().unwrap();
    let (s, m) = app.get(&format!("/v1/models/{model}")).await;
    assert_eq!(s, 200, "{m}");
    assert_eq!(m["relations"], json!(["learned"]), "{m}");
    assert_eq!(m["metrics"]["relations"][0], *rel, "{m}");
    let (s, p) = app
        .post(
            &format!("/v1/models/{model}/predict"),
            &json!({"input": {"mean": [0.0, PI, 1.0],
                              "cov": [[1e-4, 0.0, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 0.0]]}}),
        )
        .await;
    assert_eq!(s, 200, "{p}");
    // The stored law: Δθ = a Δt θ̇ + b Δt Δθ̇ at θ̇ = 0 (up to the input
    // noise's cross-covariance, which is 0 here).
    let (a, b) = (coef[0].as_f64().unwrap(), coef[1].as_f64().unwrap());
    let ddot = p["delta"]["mean"][0].as_f64().unwrap();
    let dth = p["delta"]["mean"][1].as_f64().unwrap();
    assert!(
        (dth - (a * DT * 0.0 + b * DT * ddot)).abs() < 1e-9,
        "Δθ {dth} vs the stored law {}",
        b * DT * ddot
    );
    app.shutdown().await;
}

/// A study multiplies its reconstructing runs by its relations (the
/// standard method runs once per seed), runs them with those relations
/// and shows them; each group is `<method>+<relation>` unless trapezoid.
#[tokio::test]
async fn a_study_compares_relations() {
    let app = spawn_app().await;
    let (s, acc) = app
        .post(
            "/v1/studies",
            &json!({"system": "pendulum-euler", "methods": ["standard", "integral"],
                    "relations": ["semi_implicit_euler", "learned"], "seeds": 1,
                    "iterations": 1, "horizon": 15,
                    "policy_budget": {"line_searches": 2, "evaluations": 4},
                    "train_budget": {"line_searches": 8, "evaluations": 16}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    assert_eq!(acc["study"]["runs"], 3, "{acc}");
    assert_eq!(
        acc["study"]["relations"],
        json!(["semi_implicit_euler", "learned"])
    );
    let job = acc["job"]["id"].as_str().unwrap();
    let done = app.wait_job(job, Duration::from_secs(300)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let id = acc["study"]["id"].as_str().unwrap();
    let (s, sum) = app.get(&format!("/v1/studies/{id}/summary")).await;
    assert_eq!(s, 200, "{sum}");
    let methods: Vec<&str> = sum["groups"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g["method"].as_str().unwrap())
        .collect();
    assert_eq!(
        methods,
        vec![
            "standard",
            "integral+semi_implicit_euler",
            "integral+learned"
        ],
        "{sum}"
    );
    app.shutdown().await;
}
