//! The dashboard (issue 16, item 2) over a real socket: every page answers
//! 200 HTML with its key elements (the jobs table with progress bars and a
//! cancel form, an SVG plot on each detail page), user-supplied names are
//! shown as text (a dataset and states named `<script>…`), unknown ids are
//! HTML 404s, the cancel form works without script, and with tokens the
//! pages want the login cookie. The data come from a real small experiment
//! and a tiny study run by the server's workers.

use std::time::Duration;

use serde_json::json;

use crate::helpers::{TestApp, spawn_app, spawn_app_with, trajectory};

const EVIL: &str = "<script>alert(1)</script>";

async fn html(app: &TestApp, path: &str) -> (u16, String) {
    let r = app.client.get(app.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    if status == 200 {
        let ct = r.headers()["content-type"].to_str().unwrap().to_string();
        assert!(ct.starts_with("text/html"), "{path}: {ct}");
    }
    (status, r.text().await.unwrap())
}

/// The page has no script but the dashboard's own (one inline element),
/// and the evil name only escaped.
fn assert_safe(path: &str, page: &str) {
    assert_eq!(page.matches("<script").count(), 1, "{path}: {page}");
    assert!(!page.contains(EVIL), "{path} shows the name unescaped");
}

#[tokio::test]
async fn every_page_renders_its_data_and_escapes_names() {
    let app = spawn_app().await;
    // A dataset whose name and state names are markup.
    let (s, ds) = app
        .post(
            "/v1/datasets",
            &json!({"name": EVIL, "state_dim": 2, "action_dim": 1, "dt": 0.1,
                    "state_names": ["<b>dtheta</b>", EVIL], "angle_states": [1],
                    "action_bounds": [3.0], "position_velocity_pairs": [[1, 0]]}),
        )
        .await;
    assert_eq!(s, 201, "{ds}");
    let ds = ds["id"].as_str().unwrap().to_string();
    for seed in 0..2 {
        let (s, r) = app
            .post(
                &format!("/v1/datasets/{ds}/rollouts"),
                &trajectory(30, seed),
            )
            .await;
        assert_eq!(s, 201, "{r}");
    }
    // A small experiment gives jobs, models, policies and its own dataset.
    let (s, acc) = app
        .post("/v1/experiments", &crate::helpers::small_experiment())
        .await;
    assert_eq!(s, 202, "{acc}");
    let exp = acc["experiment"]["id"].as_str().unwrap().to_string();
    let job = acc["job"]["id"].as_str().unwrap().to_string();

    // While it runs: the jobs list and the job page show it with a bar.
    let (s, page) = html(&app, "/").await;
    assert_eq!(s, 200);
    assert!(page.contains("<table id=\"jobs\""), "{page}");
    assert!(page.contains(&format!("data-job=\"{job}\"")), "{page}");
    assert!(page.contains("<progress"), "{page}");
    assert_safe("/", &page);
    let (s, page) = html(&app, &format!("/ui/jobs/{job}")).await;
    assert_eq!(s, 200);
    assert!(page.contains(&format!("data-job=\"{job}\"")));
    let (s, page) = html(&app, &format!("/ui/experiments/{exp}")).await;
    assert_eq!(s, 200, "{page}");
    assert!(page.contains("data-refresh=\"/ui/experiments/"), "{page}");

    let done = app.wait_job(&job, Duration::from_secs(300)).await;
    assert_eq!(done["status"], "succeeded", "{done}");

    // Datasets: the list and the page escape the name; each rollout plotted.
    let (s, page) = html(&app, "/ui/datasets").await;
    assert_eq!(s, 200);
    assert!(
        page.contains("&lt;script&gt;alert(1)&lt;/script&gt;"),
        "{page}"
    );
    assert_safe("/ui/datasets", &page);
    let (s, page) = html(&app, &format!("/ui/datasets/{ds}")).await;
    assert_eq!(s, 200);
    assert_safe("dataset", &page);
    assert!(page.contains("&lt;b&gt;dtheta&lt;/b&gt;"));
    assert_eq!(
        page.matches("<svg").count(),
        4,
        "two rollouts × (states, actions)"
    );

    // Models: the experiment's, with hyperparameters and a band.
    let (_, models) = app.get("/v1/models").await;
    let model = models["items"][0]["id"].as_str().unwrap().to_string();
    let (s, page) = html(&app, "/ui/models").await;
    assert_eq!(s, 200);
    assert!(page.contains(&model[28..]));
    let (s, page) = html(&app, &format!("/ui/models/{model}")).await;
    assert_eq!(s, 200, "{page}");
    for key in [
        "Hyperparameters",
        "σ_κ",
        "Relation diagnostics",
        "Predictive band",
        "class=\"band\"",
    ] {
        assert!(page.contains(key), "model page lacks {key}: {page}");
    }
    // A chosen rollout and horizon; a bad horizon is a 400 page.
    let (_, m) = app.get(&format!("/v1/models/{model}")).await;
    let rid = m["rollout_ids"][0].as_str().unwrap();
    let (s, page) = html(&app, &format!("/ui/models/{model}?rollout={rid}&horizon=5")).await;
    assert_eq!(s, 200);
    assert!(page.contains("5-step prediction"), "{page}");
    let (s, page) = html(&app, &format!("/ui/models/{model}?horizon=x")).await;
    assert_eq!(s, 400, "{page}");
    assert!(page.contains("horizon"));
    // A model of the evil dataset shows its state names escaped.
    let (s, acc) = app
        .post(
            "/v1/models",
            &json!({"dataset_id": ds, "method": "integral"}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let evil_model = acc["model"]["id"].as_str().unwrap().to_string();
    app.wait_job(acc["job"]["id"].as_str().unwrap(), Duration::from_secs(300))
        .await;
    let (s, page) = html(&app, &format!("/ui/models/{evil_model}")).await;
    assert_eq!(s, 200);
    assert_safe("evil model", &page);
    assert!(page.contains("class=\"band\""));

    // Policies: the cost per step with its band.
    let (_, pols) = app.get("/v1/policies").await;
    let policy = pols["items"][0]["id"].as_str().unwrap().to_string();
    let (s, page) = html(&app, "/ui/policies").await;
    assert_eq!(s, 200);
    assert!(page.contains(&policy[28..]));
    let (s, page) = html(&app, &format!("/ui/policies/{policy}")).await;
    assert_eq!(s, 200, "{page}");
    assert!(page.contains("predicted cost per step"), "{page}");
    assert!(page.matches("class=\"band\"").count() >= 2, "{page}");

    // Experiments: the learning curve and each iteration's rollout.
    let (s, page) = html(&app, "/ui/experiments").await;
    assert_eq!(s, 200);
    assert!(page.contains(&exp[28..]));
    let (s, page) = html(&app, &format!("/ui/experiments/{exp}")).await;
    assert_eq!(s, 200);
    assert!(page.contains("cost-to-go per iteration"), "{page}");
    assert!(page.contains("2 iterations finished"), "{page}");
    assert!(page.contains("rollout against prediction"), "{page}");
    let (s, page) = html(&app, &format!("/ui/experiments/{exp}?iteration=1")).await;
    assert_eq!(s, 200);
    assert!(
        page.contains("Iteration 1: rollout against prediction"),
        "{page}"
    );
    let (s, frag) = html(&app, &format!("/ui/experiments/{exp}/curve")).await;
    assert_eq!(s, 200);
    assert!(frag.starts_with("<figure id=\"curve\""), "{frag}");

    // The finished job: no cancel button, its product linked.
    let (s, page) = html(&app, &format!("/ui/jobs/{job}")).await;
    assert_eq!(s, 200);
    assert!(!page.contains("/cancel\""), "{page}");
    assert!(page.contains(&format!("/ui/experiments/{exp}")), "{page}");

    // Unknown and malformed ids: 404 pages.
    for path in [
        format!("/ui/jobs/{}", uuid::Uuid::now_v7()),
        "/ui/models/nope".to_string(),
        format!("/ui/experiments/{}", uuid::Uuid::now_v7()),
        format!("/ui/datasets/{}", uuid::Uuid::now_v7()),
    ] {
        let (s, page) = html(&app, &path).await;
        assert_eq!(s, 404, "{path}");
        assert!(page.contains("<h1>404"), "{path}: {page}");
    }
    app.shutdown().await;
}

#[tokio::test]
async fn the_study_page_shows_its_figures_and_tables() {
    let app = spawn_app().await;
    let (s, page) = html(&app, "/ui/studies").await;
    assert_eq!(s, 200);
    assert!(page.contains("<h1>Studies</h1>"));
    let (s, acc) = app
        .post(
            "/v1/studies",
            &json!({"system": "pendulum", "methods": ["standard"], "seeds": 1, "iterations": 1,
                    "horizon": 12, "sigma_kappa": [{"factor": 10}], "fresh_starts": 0,
                    "policy_budget": {"line_searches": 2, "evaluations": 4},
                    "train_budget": {"line_searches": 8, "evaluations": 16}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let id = acc["study"]["id"].as_str().unwrap().to_string();
    let done = app
        .wait_job(acc["job"]["id"].as_str().unwrap(), Duration::from_secs(300))
        .await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let (s, page) = html(&app, &format!("/ui/studies/{id}")).await;
    assert_eq!(s, 200, "{page}");
    for name in ["cost_to_go.svg", "solved.svg"] {
        assert!(
            page.contains(&format!("src=\"/v1/studies/{id}/figures/{name}\"")),
            "{page}"
        );
    }
    assert!(page.contains("<h2>standard, σ_κ"), "{page}");
    assert!(page.contains("actual (median)"));
    let (s, page) = html(&app, "/ui/studies").await;
    assert_eq!(s, 200);
    assert!(page.contains(&id[28..]));
    app.shutdown().await;
}

#[tokio::test]
async fn the_cancel_button_works_without_script() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let job = app.queued_job().await;
    let (s, page) = html(&app, "/").await;
    assert_eq!(s, 200);
    let form = format!("<form class=\"inline\" method=\"post\" action=\"/ui/jobs/{job}/cancel\"");
    assert!(page.contains(&form), "{page}");
    let no_redirect = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    // From another site: refused; from the page: cancelled, back to it.
    let url = app.url(&format!("/ui/jobs/{job}/cancel"));
    let r = no_redirect
        .post(&url)
        .header("origin", "http://evil.example")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    let r = no_redirect
        .post(&url)
        .header("origin", format!("http://{}", app.addr))
        .header("referer", format!("http://{}/", app.addr))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 303);
    assert_eq!(r.headers()["location"], "/");
    let (_, j) = app.get(&format!("/v1/jobs/{job}")).await;
    assert_eq!(j["status"], "cancelled");
    // Again: the job is finished, a 409 page.
    let r = no_redirect.post(&url).send().await.unwrap();
    assert_eq!(r.status(), 409);
    app.shutdown().await;
}

#[tokio::test]
async fn with_tokens_the_pages_want_the_login_cookie() {
    const TOKEN: &str = "dash-token-2";
    let app = spawn_app_with(|c| {
        c.workers = Some(0);
        c.api_token = vec![TOKEN.into()];
    })
    .await;
    for path in ["/", "/ui/datasets", "/ui/models/nope"] {
        let (s, page) = html(&app, path).await;
        assert_eq!(s, 401, "{path}");
        assert!(page.contains("action=\"/ui/login\""), "{path}: {page}");
        assert!(
            page.contains(&format!("name=\"next\" value=\"{path}\"")),
            "{page}"
        );
    }
    let (s, page) = html(&app, "/ui/login").await;
    assert_eq!(s, 200);
    assert!(page.contains("type=\"password\""));
    let cookie = format!("pilcod_token={TOKEN}");
    let r = app
        .client
        .get(app.url("/ui/datasets"))
        .header("cookie", &cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // The bearer header opens the pages too.
    let r = app
        .client
        .get(app.url("/"))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    app.shutdown().await;
}
