//! Bad input, table-driven: each case is a 4xx with the right code, a
//! message naming the field, and nothing stored.

use serde_json::{Value, json};

use crate::helpers::{spawn_app_with, trajectory};

struct Case {
    name: &'static str,
    path: String,
    body: Body,
    status: u16,
    code: &'static str,
    /// A fragment the message must contain (the field's name).
    mentions: &'static str,
}

enum Body {
    Json(Value),
    Raw(Vec<u8>),
}

#[tokio::test]
async fn bad_input_table() {
    let app = spawn_app_with(|c| {
        c.max_body_bytes = 1_000_000;
        c.max_upload_transitions = 5_000;
    })
    .await;
    let ds = app.create_dataset().await;
    let rollouts = format!("/v1/datasets/{ds}/rollouts");
    let missing = format!("/v1/datasets/{}/rollouts", uuid::Uuid::now_v7());
    let mut cases = vec![
        Case {
            name: "malformed json",
            path: "/v1/datasets".into(),
            body: Body::Raw(b"{\"name\": ".to_vec()),
            status: 400,
            code: "malformed_json",
            mentions: "",
        },
        Case {
            name: "missing field",
            path: "/v1/datasets".into(),
            body: Body::Json(json!({"name": "x", "action_dim": 1, "dt": 0.1})),
            status: 422,
            code: "invalid_field",
            mentions: "state_dim",
        },
        Case {
            name: "null number",
            path: "/v1/datasets".into(),
            body: Body::Json(json!({"name": "x", "state_dim": 2, "action_dim": 1, "dt": null})),
            status: 422,
            code: "invalid_field",
            mentions: "dt",
        },
        Case {
            name: "unknown field",
            path: "/v1/datasets".into(),
            body: Body::Json(
                json!({"name": "x", "state_dim": 2, "action_dim": 1, "dt": 0.1, "colour": 3}),
            ),
            status: 422,
            code: "invalid_field",
            mentions: "colour",
        },
        Case {
            name: "negative dt",
            path: "/v1/datasets".into(),
            body: Body::Json(json!({"name": "x", "state_dim": 2, "action_dim": 1, "dt": -0.1})),
            status: 422,
            code: "invalid_value",
            mentions: "dt",
        },
        Case {
            name: "angle out of range",
            path: "/v1/datasets".into(),
            body: Body::Json(
                json!({"name": "x", "state_dim": 2, "action_dim": 1, "dt": 0.1, "angle_states": [2]}),
            ),
            status: 422,
            code: "invalid_value",
            mentions: "angle_states[0]",
        },
        Case {
            name: "pair reuses a state",
            path: "/v1/datasets".into(),
            body: Body::Json(
                json!({"name": "x", "state_dim": 3, "action_dim": 1, "dt": 0.1, "position_velocity_pairs": [[0, 1], [1, 2]]}),
            ),
            status: 422,
            code: "invalid_value",
            mentions: "position_velocity_pairs[1]",
        },
        Case {
            // JSON, but a pair of three: the shape is wrong, not the syntax
            // (serde_json calls it "trailing characters").
            name: "pair of three",
            path: "/v1/datasets".into(),
            body: Body::Json(
                json!({"name": "x", "state_dim": 3, "action_dim": 1, "dt": 0.1, "position_velocity_pairs": [[1, 0, 2]]}),
            ),
            status: 422,
            code: "invalid_field",
            mentions: "position_velocity_pairs",
        },
        Case {
            name: "pair of one",
            path: "/v1/datasets".into(),
            body: Body::Json(
                json!({"name": "x", "state_dim": 3, "action_dim": 1, "dt": 0.1, "position_velocity_pairs": [[1]]}),
            ),
            status: 422,
            code: "invalid_field",
            mentions: "position_velocity_pairs",
        },
        Case {
            name: "action bound of three",
            path: "/v1/datasets".into(),
            body: Body::Json(
                json!({"name": "x", "state_dim": 2, "action_dim": 1, "dt": 0.1, "action_bounds": [[0.0, 1.0, 2.0]]}),
            ),
            status: 422,
            code: "invalid_field",
            mentions: "action_bounds",
        },
        Case {
            // The body is read before the model is looked up.
            name: "unknown field of a cost variant",
            path: "/v1/policies/optimize".into(),
            body: Body::Json(json!({
                "model_id": uuid::Uuid::now_v7(), "policy": {"type": "rbf", "centres": 2},
                "cost": {"type": "pendulum", "colour": 3}, "horizon": 3,
                "initial": {"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]},
            })),
            status: 422,
            code: "invalid_field",
            mentions: "colour",
        },
        Case {
            name: "unknown field of sparse settings",
            path: "/v1/experiments".into(),
            body: Body::Json(
                json!({"system": "pendulum", "sparse": {"inducing": 10, "colour": 3}}),
            ),
            status: 422,
            code: "invalid_field",
            mentions: "sparse",
        },
        Case {
            name: "dimension over limit",
            path: "/v1/datasets".into(),
            body: Body::Json(json!({"name": "x", "state_dim": 100000, "action_dim": 1, "dt": 0.1})),
            status: 422,
            code: "limit_exceeded",
            mentions: "state_dim",
        },
        Case {
            name: "wrong row width",
            path: rollouts.clone(),
            body: Body::Json(json!({"states": [[0.0, 0.0], [0.1, 0.2, 0.3]], "actions": [[1.0]]})),
            status: 422,
            code: "invalid_shape",
            mentions: "states[1]",
        },
        Case {
            name: "T+1 states, T actions",
            path: rollouts.clone(),
            body: Body::Json(
                json!({"states": [[0.0, 0.0], [0.1, 0.2]], "actions": [[1.0], [2.0]]}),
            ),
            status: 422,
            code: "invalid_shape",
            mentions: "actions",
        },
        Case {
            name: "huge number",
            path: rollouts.clone(),
            body: Body::Json(json!({"states": [[0.0, 0.0], [0.1, 1e300]], "actions": [[1.0]]})),
            status: 422,
            code: "out_of_range",
            mentions: "states[1][1]",
        },
        Case {
            // Valid JSON (the grammar has no range), a value f64 cannot hold.
            name: "number overflowing f64",
            path: rollouts.clone(),
            body: Body::Raw(
                b"{\"states\": [[0.0, 0.0], [0.1, 1e400]], \"actions\": [[1.0]]}".to_vec(),
            ),
            status: 422,
            code: "invalid_field",
            mentions: "states[1][1]",
        },
        Case {
            name: "null in states",
            path: rollouts.clone(),
            body: Body::Json(json!({"states": [[0.0, null], [0.1, 0.2]], "actions": [[1.0]]})),
            status: 422,
            code: "invalid_field",
            mentions: "states",
        },
        Case {
            name: "both forms",
            path: rollouts.clone(),
            body: Body::Json(
                json!({"states": [[0.0, 0.0], [0.1, 0.2]], "actions": [[1.0]], "transitions": []}),
            ),
            status: 422,
            code: "invalid_shape",
            mentions: "not both",
        },
        Case {
            name: "transition wrong action",
            path: rollouts.clone(),
            body: Body::Json(
                json!({"transitions": [{"state": [0.0, 0.0], "action": [1.0, 2.0], "next_state": [0.0, 0.0]}]}),
            ),
            status: 422,
            code: "invalid_shape",
            mentions: "transitions[0].action",
        },
        Case {
            name: "too many steps",
            path: rollouts.clone(),
            body: Body::Json(trajectory(6_000, 1)),
            status: 422,
            code: "limit_exceeded",
            mentions: "actions",
        },
        Case {
            name: "unknown dataset",
            path: missing,
            body: Body::Json(trajectory(3, 1)),
            status: 404,
            code: "not_found",
            mentions: "dataset",
        },
        Case {
            name: "not a uuid",
            path: "/v1/datasets/nope/rollouts".into(),
            body: Body::Json(trajectory(3, 1)),
            status: 404,
            code: "not_found",
            mentions: "nope",
        },
        Case {
            name: "oversized body",
            path: rollouts.clone(),
            body: Body::Raw(serde_json::to_vec(&trajectory(40_000, 1)).unwrap()),
            status: 413,
            code: "payload_too_large",
            mentions: "",
        },
    ];
    // Unknown routes also use the error shape.
    cases.push(Case {
        name: "unknown route",
        path: "/v1/nothing".into(),
        body: Body::Json(json!({})),
        status: 404,
        code: "not_found",
        mentions: "/v1/nothing",
    });

    for c in &cases {
        let (status, body) = match &c.body {
            Body::Json(v) => app.post(&c.path, v).await,
            Body::Raw(b) => app.post_raw(&c.path, b.clone()).await,
        };
        assert_eq!(status, c.status, "{}: {body}", c.name);
        assert_eq!(body["error"]["code"], c.code, "{}: {body}", c.name);
        let msg = body["error"]["message"].as_str().unwrap_or("");
        assert!(
            msg.contains(c.mentions),
            "{}: message {msg:?} should mention {:?}",
            c.name,
            c.mentions
        );
    }

    // Missing content type.
    let r = app
        .client
        .post(app.url("/v1/datasets"))
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 415);

    // Nothing was stored by any of them.
    let (_, list) = app.get("/v1/datasets").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 1);
    let (_, rs) = app.get(&rollouts).await;
    assert_eq!(rs["items"].as_array().unwrap().len(), 0);
    app.shutdown().await;
}
