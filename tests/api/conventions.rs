//! The conventions a real client trips on (issue 11): action bounds
//! (asymmetric ranges, uploads outside them refused), the saturating
//! cost's per-state weights and the pendulum cost's upright angle, what a
//! policy shows it was made with, and the note when the start distribution
//! is already the optimum.

use std::f64::consts::PI;

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app, trajectory};

/// A pseudo-pendulum trajectory (as `helpers::trajectory`) with actions
/// drawn from [lo, hi].
fn trajectory_in(t: usize, seed: u64, lo: f64, hi: f64) -> Value {
    let mut state = [0.0f64, PI - 0.1];
    let mut states = vec![state.to_vec()];
    let mut actions = Vec::new();
    let mut r = seed
        .wrapping_mul(2862933555777941757)
        .wrapping_add(3037000493);
    for _ in 0..t {
        r = r
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let u = lo + ((r >> 11) as f64 / (1u64 << 53) as f64) * (hi - lo);
        let acc = u - 4.9 * state[1].sin() - 0.1 * state[0];
        state[0] += 0.1 * acc;
        state[1] += 0.1 * state[0];
        states.push(state.to_vec());
        actions.push(vec![u]);
    }
    json!({"states": states, "actions": actions})
}

async fn dataset(app: &TestApp, bounds: Value) -> String {
    let mut ds = crate::helpers::pendulum_dataset();
    ds["action_bounds"] = bounds;
    let (s, b) = app.post("/v1/datasets", &ds).await;
    assert_eq!(s, 201, "{b}");
    b["id"].as_str().unwrap().to_string()
}

async fn standard_model(app: &TestApp, ds: &str) -> String {
    let job = app.run_job("/v1/models", &json!({"dataset_id": ds, "method": "standard", "training": {"max_iters": 30, "restarts": 1}})).await;
    job["result"]["model_id"].as_str().unwrap().to_string()
}

async fn optimise(
    app: &TestApp,
    model: &str,
    cost: Value,
    initial: Value,
    horizon: usize,
) -> Value {
    app.run_job(
        "/v1/policies/optimize",
        &json!({"model_id": model, "policy": {"type": "rbf", "centres": 4},
                "cost": cost, "initial": initial, "horizon": horizon,
                "budget": {"line_searches": 3, "evaluations": 8}}),
    )
    .await
}

/// Asymmetric bounds [lo, hi] sit beside the symmetric number; an upload
/// with an action outside them is refused naming the entry, and stores
/// nothing; policies act within [lo, hi].
#[tokio::test]
async fn asymmetric_action_bounds_and_uploads_outside_them() {
    let app = spawn_app().await;
    let ds = dataset(&app, json!([[-1.0, 3.0]])).await;
    let (_, d) = app.get(&format!("/v1/datasets/{ds}")).await;
    assert_eq!(d["action_bounds"], json!([[-1.0, 3.0]]), "{d}");
    let rollouts = format!("/v1/datasets/{ds}/rollouts");
    // trajectory() draws actions from [−3, 3]: some are below −1.
    let (s, b) = app.post(&rollouts, &trajectory(20, 1)).await;
    assert_eq!(s, 422, "{b}");
    assert_eq!(b["error"]["code"], "out_of_range");
    let msg = b["error"]["message"].as_str().unwrap();
    assert!(
        msg.starts_with("actions[")
            && msg.contains("outside the dataset's action_bounds[0] = [-1, 3]"),
        "{msg}"
    );
    let (s, b) = app
        .post(
            &rollouts,
            &json!({"transitions": [
                {"state": [0.0, 0.0], "action": [0.5], "next_state": [0.1, 0.0]},
                {"state": [0.0, 0.0], "action": [3.5], "next_state": [0.1, 0.0]}]}),
        )
        .await;
    assert_eq!(s, 422, "{b}");
    assert!(
        b["error"]["message"]
            .as_str()
            .unwrap()
            .starts_with("transitions[1].action[0]: 3.5"),
        "{b}"
    );
    let (_, list) = app.get(&rollouts).await;
    assert_eq!(
        list["items"].as_array().unwrap().len(),
        0,
        "nothing stored: {list}"
    );
    for seed in 1..=2 {
        let (s, b) = app
            .post(&rollouts, &trajectory_in(25, seed, -1.0, 3.0))
            .await;
        assert_eq!(s, 201, "{b}");
    }
    // A symmetric dataset still takes its number, and the same check.
    let sym = dataset(&app, json!([3.0])).await;
    let (s, b) = app
        .post(&format!("/v1/datasets/{sym}/rollouts"), &trajectory(20, 1))
        .await;
    assert_eq!(s, 201, "{b}");
    let (_, d) = app.get(&format!("/v1/datasets/{sym}")).await;
    assert_eq!(d["action_bounds"], json!([3.0]));
    for (bounds, mention) in [
        (
            json!([[3.0, 1.0]]),
            "action_bounds[0]: [lo, hi] needs lo < hi",
        ),
        (json!([[0.0, 1.0, 2.0]]), "action_bounds[0]"),
        (json!([-2.0]), "action_bounds[0]: must be > 0"),
        (json!([[1.0, 2.0], 1.0]), "action_bounds: has 2 values"),
    ] {
        let mut ds = crate::helpers::pendulum_dataset();
        ds["action_bounds"] = bounds.clone();
        let (s, b) = app.post("/v1/datasets", &ds).await;
        assert_eq!(s, 422, "{bounds}: {b}");
        let msg = b["error"]["message"].as_str().unwrap_or("");
        assert!(msg.contains(mention), "{bounds}: {msg}");
    }
    let (_, all) = app.get("/v1/datasets").await;
    assert_eq!(all["items"].as_array().unwrap().len(), 2);

    // The policy saturates to [lo, hi] (sine saturation to the range).
    let model = standard_model(&app, &ds).await;
    let job = optimise(
        &app,
        &model,
        json!({"type": "pendulum", "upright": 0.0}),
        json!({"mean": [0.0, PI], "cov": [[0.01, 0.0], [0.0, 0.01]]}),
        10,
    )
    .await;
    let policy = job["result"]["policy_id"].as_str().unwrap();
    let (_, p) = app.get(&format!("/v1/policies/{policy}")).await;
    assert_eq!(p["action_bounds"], json!([[-1.0, 3.0]]), "{p}");
    for k in 0..12 {
        let x = [3.0 * (k as f64 * 0.7).sin(), k as f64 * 0.55 - 3.0];
        let (s, a) = app
            .post(&format!("/v1/policies/{policy}/act"), &json!({"state": x}))
            .await;
        assert_eq!(s, 200, "{a}");
        let u = a["action"][0].as_f64().unwrap();
        assert!((-1.0..=3.0).contains(&u), "{x:?} → {u}");
    }
    app.shutdown().await;
}

/// The costs' conventions, checked through the predicted cost at a
/// near-deterministic start (input covariance 1e-10·I), against the
/// formulas: the pendulum cost with `upright` = 0 is (1 − cos θ)/2; the
/// saturating cost with W = diag(0, 1) on the angle alone is
/// 1 − exp(−½ (2 − 2 cos(θ − θ*)) / width²) whatever θ̇ is. The policy
/// shows the cost (defaults filled in), the start distribution, the
/// horizon and the optimisation time; a start that is already the
/// optimum (the default `upright` π at the hanging pendulum) says so.
#[tokio::test]
async fn cost_conventions_and_what_a_policy_was_made_with() {
    let app = spawn_app().await;
    let ds = dataset(&app, json!([3.0])).await;
    for seed in 1..=2 {
        let (s, b) = app
            .post(
                &format!("/v1/datasets/{ds}/rollouts"),
                &trajectory(25, seed),
            )
            .await;
        assert_eq!(s, 201, "{b}");
    }
    let model = standard_model(&app, &ds).await;
    let (thd, th) = (0.7, 2.5);
    let start = json!({"mean": [thd, th], "cov": [[1e-10, 0.0], [0.0, 1e-10]]});

    let job = optimise(
        &app,
        &model,
        json!({"type": "pendulum", "upright": 0.0}),
        start.clone(),
        8,
    )
    .await;
    let c0 = job["result"]["predicted_cost"][0].as_f64().unwrap();
    let want = (1.0 - f64::cos(th)) / 2.0;
    assert!(
        (c0 - want).abs() < 1e-6,
        "pendulum upright 0: {c0} vs {want}"
    );
    assert!(job["result"]["note"].is_null(), "{job}");
    let policy = job["result"]["policy_id"].as_str().unwrap();
    let (s, p) = app.get(&format!("/v1/policies/{policy}")).await;
    assert_eq!(s, 200);
    let sm = &p["summary"];
    assert_eq!(
        sm["cost"],
        json!({"type": "pendulum", "angle": 1, "upright": 0.0}),
        "{p}"
    );
    assert_eq!(sm["initial"], start, "{p}");
    assert_eq!(sm["horizon"], 8);
    let secs = sm["optimise_seconds"].as_f64().unwrap();
    assert!(secs > 0.0 && secs < 300.0, "{sm}");
    assert!(sm["note"].is_null());

    let (target, width) = (0.4, 0.8);
    let job = optimise(
        &app,
        &model,
        json!({"type": "saturating", "target": [-5.0, target], "width": width, "weights": [0.0, 1.0]}),
        start.clone(),
        8,
    )
    .await;
    let c0 = job["result"]["predicted_cost"][0].as_f64().unwrap();
    let chord2 = 2.0 - 2.0 * (th - target).cos();
    let want = 1.0 - (-0.5 * chord2 / (width * width)).exp();
    assert!(
        (c0 - want).abs() < 1e-6,
        "saturating on θ alone: {c0} vs {want}"
    );
    // The same W as a matrix gives the same cost.
    let job = optimise(
        &app,
        &model,
        json!({"type": "saturating", "target": [-5.0, target], "width": width,
               "weights": [[0.0, 0.0], [0.0, 1.0]]}),
        start.clone(),
        8,
    )
    .await;
    let c0m = job["result"]["predicted_cost"][0].as_f64().unwrap();
    assert!((c0m - want).abs() < 1e-6, "{c0m} vs {want}");

    // The default upright is π (the paper's pendulum, θ = 0 hanging):
    // (1 + cos θ)/2, shown with the default filled in.
    let job = optimise(&app, &model, json!({"type": "pendulum"}), start.clone(), 8).await;
    let c0 = job["result"]["predicted_cost"][0].as_f64().unwrap();
    let want = (1.0 + f64::cos(th)) / 2.0;
    assert!(
        (c0 - want).abs() < 1e-6,
        "pendulum default upright: {c0} vs {want}"
    );
    let policy = job["result"]["policy_id"].as_str().unwrap();
    let (_, p) = app.get(&format!("/v1/policies/{policy}")).await;
    assert_eq!(p["summary"]["cost"]["upright"].as_f64(), Some(PI), "{p}");

    // At rest where the cost is 0 (upright 0 at θ = 0, where the data
    // is): already the optimum, and the result says so.
    let job = optimise(
        &app,
        &model,
        json!({"type": "pendulum", "upright": 0.0}),
        json!({"mean": [0.0, 0.0], "cov": [[1e-10, 0.0], [0.0, 1e-10]]}),
        8,
    )
    .await;
    let note = job["result"]["note"].as_str().unwrap_or("");
    assert!(
        note.contains("start distribution is already the optimum"),
        "{job}"
    );
    let policy = job["result"]["policy_id"].as_str().unwrap();
    let (_, p) = app.get(&format!("/v1/policies/{policy}")).await;
    assert_eq!(p["summary"]["note"], json!(note));

    // Bad weights and upright: 422 naming the field, no job queued.
    let (_, before) = app.get("/v1/jobs").await;
    let initial = json!({"mean": [0.0, PI], "cov": [[0.01, 0.0], [0.0, 0.01]]});
    for (cost, mention) in [
        (
            json!({"type": "saturating", "target": [0.0, 0.0], "width": 1.0, "weights": [1.0]}),
            "cost.weights: has 1 values",
        ),
        (
            json!({"type": "saturating", "target": [0.0, 0.0], "width": 1.0, "weights": [1.0, -1.0]}),
            "cost.weights[1]: a weight must be ≥ 0",
        ),
        (
            json!({"type": "saturating", "target": [0.0, 0.0], "width": 1.0,
                   "weights": [[1.0, 0.5], [0.5, 1.0]]}),
            "cost.weights: invalid specification: cost weights [1][0]: state 1 is an angle",
        ),
        (
            json!({"type": "saturating", "target": [0.0, 0.0], "width": 1.0, "weights": [[1.0, 0.0]]}),
            "cost.weights",
        ),
        (
            json!({"type": "pendulum", "upright": 1e300}),
            "cost.upright: ",
        ),
    ] {
        let (s, b) = app
            .post(
                "/v1/policies/optimize",
                &json!({"model_id": model, "policy": {"type": "rbf", "centres": 4},
                        "cost": cost, "initial": initial, "horizon": 5}),
            )
            .await;
        assert_eq!(s, 422, "{cost}: {b}");
        let msg = b["error"]["message"].as_str().unwrap_or("");
        assert!(
            msg.contains(mention),
            "{cost}: {msg:?} should mention {mention:?}"
        );
    }
    let (_, after) = app.get("/v1/jobs").await;
    assert_eq!(
        before["items"].as_array().unwrap().len(),
        after["items"].as_array().unwrap().len()
    );
    app.shutdown().await;
}
