//! Datasets (rollouts and their plots), models (hyperparameters, σ_κ,
//! relation diagnostics, an H-step predictive band against a rollout) and
//! policies (predicted cost per step with its band).

use axum::extract::{Path, Query, State};
use maud::{Markup, html};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::{Value, json};

use super::chart::{Chart, Series};
use super::{
    PageError, PageResult, json_of, matrix, num, nums, object_table, page, short, sig,
    status_badge, vector,
};
use crate::http::error::ApiError;
use crate::http::extract::{ApiJson, ApiQuery};
use crate::http::{AppState, datasets, models, policies};

/// Rollouts plotted on a dataset's page.
const PLOTTED_ROLLOUTS: usize = 8;
/// Items on a list page.
const LIST: i64 = 100;

/// A query struct of the API from JSON (so the pages need not know its
/// Rust fields).
fn query<T: DeserializeOwned>(v: Value) -> PageResult<T> {
    serde_json::from_value(v).map_err(|e| PageError(ApiError::internal(e)))
}

fn items(list: &Value) -> &[Value] {
    list["items"].as_array().map(Vec::as_slice).unwrap_or(&[])
}

/// State names of a dataset (x0, x1, … where it has none).
fn state_names(ds: &Value) -> Vec<String> {
    let n = ds["state_dim"].as_u64().unwrap_or(0) as usize;
    (0..n)
        .map(|i| {
            ds["state_names"][i]
                .as_str()
                .map(str::to_string)
                .unwrap_or_else(|| format!("x{i}"))
        })
        .collect()
}

/// Charts of one trajectory's states and actions over time.
fn rollout_charts(
    title: &str,
    dt: f64,
    names: &[String],
    states: &[Vec<f64>],
    actions: &[Vec<f64>],
) -> Markup {
    let t = |k: usize| k as f64 * dt;
    let mut sc = Chart::new(format!("{title}: states"), "time (s)", "state").size(1180.0, 260.0);
    for (i, name) in names.iter().enumerate() {
        sc = sc.with(Series::line(
            name.clone(),
            i,
            states
                .iter()
                .enumerate()
                .map(|(k, x)| (t(k), x.get(i).copied().unwrap_or(f64::NAN)))
                .collect(),
        ));
    }
    let u = actions.first().map_or(0, Vec::len);
    let mut ac = Chart::new(format!("{title}: actions"), "time (s)", "action").size(1180.0, 200.0);
    for j in 0..u {
        ac = ac.with(Series::line(
            format!("u{j}"),
            j,
            actions
                .iter()
                .enumerate()
                .map(|(k, a)| (t(k), a[j]))
                .collect(),
        ));
    }
    html! { figure { (sc.render()) (ac.render()) } }
}

/// `GET /ui/datasets`.
pub async fn datasets(State(app): State<AppState>) -> PageResult {
    let list = json_of(
        datasets::list_datasets(State(app), ApiQuery(query(json!({"limit": LIST}))?)).await,
    )?;
    Ok(page(
        "datasets",
        html! {
            h1 { "Datasets" }
            table {
                tr { th { "name" } th { "D" } th { "U" } th { "Δt" } th { "rollouts" } th { "transitions" } th { "created" } }
                @for d in items(&list) {
                    @let id = d["id"].as_str().unwrap_or("");
                    tr {
                        td { a href={"/ui/datasets/" (id)} { (d["name"].as_str().unwrap_or("")) } }
                        td.num { (d["state_dim"]) } td.num { (d["action_dim"]) } td.num { (num(&d["dt"])) }
                        td.num { (d["n_rollouts"]) } td.num { (d["n_transitions"]) }
                        td { (d["created_at"].as_str().unwrap_or("")) }
                    }
                }
            }
        },
    ))
}

/// `GET /ui/datasets/{id}`: the spec, the rollouts, plots of the newest.
pub async fn dataset(State(app): State<AppState>, Path(id): Path<String>) -> PageResult {
    let ds = json_of(datasets::get_dataset(State(app.clone()), Path(id.clone())).await)?;
    let rollouts = json_of(
        datasets::list_rollouts(
            State(app.clone()),
            Path(id.clone()),
            ApiQuery(query(json!({"limit": 1000}))?),
        )
        .await,
    )?;
    let names = state_names(&ds);
    let dt = ds["dt"].as_f64().unwrap_or(1.0);
    let mut plots = Vec::new();
    for r in items(&rollouts)
        .iter()
        .filter(|r| r["kind"] == "trajectory")
        .take(PLOTTED_ROLLOUTS)
    {
        let rid = r["id"].as_str().unwrap_or("").to_string();
        let data = json_of(
            datasets::get_rollout(State(app.clone()), Path((id.clone(), rid.clone()))).await,
        )?;
        plots.push((rid, data));
    }
    let title = ds["name"].as_str().unwrap_or("").to_string();
    Ok(page(
        &format!("dataset {title}"),
        html! {
            h1 { "Dataset " (title) }
            table {
                tr { th { "id" } td { code { (ds["id"].as_str().unwrap_or("")) } } }
                tr { th { "states" } td { (names.join(", ")) } }
                tr { th { "angle states" } td { (nums(&ds["angle_states"])) } }
                tr { th { "actions" } td { (ds["action_dim"]) " (bounds " code { (ds["action_bounds"].to_string()) } ")" } }
                tr { th { "Δt" } td { (num(&ds["dt"])) " s" } }
                tr { th { "position–velocity pairs" } td { code { (ds["position_velocity_pairs"].to_string()) } } }
                tr { th { "relations" } td { code { (ds["relations"].to_string()) } } }
            }
            h2 { "Rollouts" }
            table {
                tr { th { "rollout" } th { "kind" } th { "transitions" } th { "source" } th { "created" } }
                @for r in items(&rollouts) {
                    tr {
                        td { code { (short(r["id"].as_str().unwrap_or(""))) } }
                        td { (r["kind"].as_str().unwrap_or("")) }
                        td.num { (r["n_transitions"]) }
                        td { (r["source"].as_str().unwrap_or("—")) }
                        td { (r["created_at"].as_str().unwrap_or("")) }
                    }
                }
            }
            @if plots.is_empty() { p.muted { "No trajectory rollouts to plot." } }
            @for (rid, data) in &plots {
                h3 { "Rollout " code { (short(rid)) } " (" (data["n_transitions"]) " steps)" }
                (rollout_charts(&format!("rollout {}", short(rid)), dt, &names, &matrix(&data["states"]), &matrix(&data["actions"])))
            }
        },
    ))
}

/// `GET /ui/models`.
pub async fn models(State(app): State<AppState>) -> PageResult {
    let list =
        json_of(models::list_models(State(app), ApiQuery(query(json!({"limit": LIST}))?)).await)?;
    Ok(page(
        "models",
        html! {
            h1 { "Models" }
            table {
                tr { th { "model" } th { "method" } th { "status" } th { "dataset" } th { "transitions" } th { "warnings" } th { "created" } }
                @for m in items(&list) {
                    @let id = m["id"].as_str().unwrap_or("");
                    @let ds = m["dataset_id"].as_str().unwrap_or("");
                    tr {
                        td { a href={"/ui/models/" (id)} { code { (short(id)) } } }
                        td { (m["method"].as_str().unwrap_or("")) }
                        td { (status_badge(m["status"].as_str().unwrap_or(""))) }
                        td { a href={"/ui/datasets/" (ds)} { code { (short(ds)) } } }
                        td.num { (num(&m["metrics"]["n"])) }
                        td.num { (m["metrics"]["warnings"].as_array().map_or(0, Vec::len)) }
                        td { (m["created_at"].as_str().unwrap_or("")) }
                    }
                }
            }
        },
    ))
}

#[derive(Debug, Deserialize)]
pub struct BandQuery {
    rollout: Option<String>,
    horizon: Option<String>,
}

/// `GET /ui/models/{id}`: what the model is, and its H-step predictive
/// band (mean ± 2 sd) against a chosen rollout: x_0 the rollout's first
/// state (covariance 10⁻⁸ I), the rollout's actions open loop.
pub async fn model(
    State(app): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<BandQuery>,
) -> PageResult {
    let m = json_of(models::get_model(State(app.clone()), Path(id.clone())).await)?;
    let ds_id = m["dataset_id"].as_str().unwrap_or("").to_string();
    let ds = json_of(datasets::get_dataset(State(app.clone()), Path(ds_id.clone())).await)?;
    let rollouts = json_of(
        datasets::list_rollouts(
            State(app.clone()),
            Path(ds_id.clone()),
            ApiQuery(query(json!({"limit": 1000}))?),
        )
        .await,
    )?;
    let trajectories: Vec<&Value> = items(&rollouts)
        .iter()
        .filter(|r| r["kind"] == "trajectory")
        .collect();
    let trained: Vec<&str> = m["rollout_ids"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    // The chosen rollout; else the newest one the model was not trained on; else the newest.
    let chosen = q
        .rollout
        .as_deref()
        .filter(|r| !r.is_empty())
        .map(str::to_string)
        .or_else(|| {
            trajectories
                .iter()
                .find(|r| !trained.contains(&r["id"].as_str().unwrap_or("")))
                .or(trajectories.first())
                .and_then(|r| r["id"].as_str().map(str::to_string))
        });
    let horizon: Option<usize> = match q.horizon.as_deref().filter(|h| !h.is_empty()) {
        Some(h) => Some(h.parse().map_err(|_| {
            PageError(ApiError::bad_request(
                "invalid_query",
                format!("horizon: {h:?} is not a whole number"),
            ))
        })?),
        None => None,
    };
    let names = state_names(&ds);
    let dt = ds["dt"].as_f64().unwrap_or(1.0);
    let ready = m["status"] == "ready";
    let band = match (&chosen, ready) {
        (Some(rid), true) => Some(band(&app, &id, &ds_id, rid, horizon, &names, dt).await),
        _ => None,
    };
    let title = format!("model {}", short(&id));
    Ok(page(
        &title,
        html! {
            h1 { "Model " code { (m["id"].as_str().unwrap_or("")) } }
            table {
                tr { th { "method" } td { (m["method"].as_str().unwrap_or("")) } }
                tr { th { "status" } td { (status_badge(m["status"].as_str().unwrap_or(""))) } }
                tr { th { "dataset" } td { a href={"/ui/datasets/" (ds_id)} { (ds["name"].as_str().unwrap_or("")) } } }
                tr { th { "relations" } td { code { (m["relations"].to_string()) } } }
                tr { th { "sparse" } td { code { (m["sparse"].to_string()) } @if !m["metrics"]["inducing"].is_null() { " " (num(&m["metrics"]["inducing"])) " inducing" } } }
                tr { th { "trained on" } td { (num(&m["metrics"]["n"])) " transitions, " (m["rollout_ids"].as_array().map_or(0, Vec::len)) " rollouts, " (num(&m["metrics"]["seconds"])) " s" } }
                @if let Some(job) = m["job_id"].as_str() { tr { th { "job" } td { a href={"/ui/jobs/" (job)} { code { (short(job)) } } } } }
            }
            @if let Some(e) = m["error"].as_str() { pre.error { (e) } }
            @for w in m["metrics"]["warnings"].as_array().into_iter().flatten() {
                p.warning { (w.as_str().unwrap_or("")) }
            }
            @if let Some(h) = m["hyperparameters"].as_array() {
                h2 { "Hyperparameters" }
                table {
                    tr { th { "state" } th { "signal sd" } th { "noise sd" }
                         @for input in m["gp_inputs"].as_array().into_iter().flatten() { th { "ℓ " (input.as_str().unwrap_or("")) } } }
                    @for o in h {
                        tr {
                            td { (o["state_name"].as_str().unwrap_or("")) }
                            td.num { (num(&o["signal_std"])) } td.num { (num(&o["noise_std"])) }
                            @for l in o["lengthscales"].as_array().into_iter().flatten() { td.num { (num(l)) } }
                        }
                    }
                }
            }
            @if let Some(k) = m["sigma_kappa"].as_array().filter(|k| !k.is_empty()) {
                h2 { "σ_κ (reconstructed states)" }
                table {
                    tr { th { "state" } th { "σ_κ" } }
                    @for s in k { tr { td { (s["state_name"].as_str().unwrap_or("")) } td.num { (num(&s["std"])) } } }
                }
            }
            @if let Some(r) = m["metrics"]["relations"].as_array().filter(|r| !r.is_empty()) {
                h2 { "Relation diagnostics" }
                (object_table(r))
            }
            h2 { "Predictive band" }
            @if !ready {
                p.muted { "The model is not ready." }
            } @else if trajectories.is_empty() {
                p.muted { "The dataset has no trajectory rollout to predict." }
            } @else {
                form method="get" {
                    label { "rollout " select name="rollout" {
                        @for r in &trajectories {
                            @let rid = r["id"].as_str().unwrap_or("");
                            option value=(rid) selected[chosen.as_deref() == Some(rid)] {
                                (short(rid)) " (" (r["n_transitions"]) " steps" @if trained.contains(&rid) { ", trained on" } @else { ", held out" } ")"
                            }
                        }
                    } }
                    " "
                    label { "horizon " input type="number" name="horizon" min="1" value=[horizon] placeholder="all"; }
                    " " button type="submit" { "predict" }
                }
                @match band {
                    Some(Ok(b)) => (b),
                    Some(Err(e)) => p.warning { (e) },
                    None => {},
                }
            }
            p.muted { "As JSON: " a href={"/v1/models/" (id)} { "/v1/models/" (id) } }
        },
    ))
}

/// The band of model `id` on rollout `rid`: one chart per state.
async fn band(
    app: &AppState,
    id: &str,
    ds_id: &str,
    rid: &str,
    horizon: Option<usize>,
    names: &[String],
    dt: f64,
) -> Result<Markup, String> {
    let message = |e: ApiError| e.code_and_message().1;
    let data = json_of(
        datasets::get_rollout(
            State(app.clone()),
            Path((ds_id.to_string(), rid.to_string())),
        )
        .await,
    )
    .map_err(|e| message(e.0))?;
    let states = matrix(&data["states"]);
    let actions = matrix(&data["actions"]);
    if data["kind"] != "trajectory" || states.is_empty() {
        return Err("Not a trajectory rollout.".into());
    }
    let h = horizon.unwrap_or(actions.len()).min(actions.len());
    if h == 0 {
        return Err("horizon: must be at least 1".into());
    }
    let d = states[0].len();
    let cov: Vec<Vec<f64>> = (0..d)
        .map(|i| (0..d).map(|j| if i == j { 1e-8 } else { 0.0 }).collect())
        .collect();
    let body = json!({
        "initial": {"mean": states[0], "cov": cov},
        "horizon": h,
        "actions": actions[..h],
    });
    let req = serde_json::from_value(body).map_err(|e| e.to_string())?;
    let pred =
        json_of(models::predict(State(app.clone()), Path(id.to_string()), ApiJson(req)).await)
            .map_err(|e| message(e.0))?;
    let steps = pred["steps"].as_array().cloned().unwrap_or_default();
    let t: Vec<f64> = (0..=h).map(|k| k as f64 * dt).collect();
    let mut charts = Vec::new();
    for (i, name) in names.iter().enumerate() {
        let mut mean = vec![states[0][i]];
        let mut sd = vec![0.0];
        for s in &steps {
            mean.push(s["mean"][i].as_f64().unwrap_or(f64::NAN));
            sd.push(s["cov"][i][i].as_f64().unwrap_or(f64::NAN).max(0.0).sqrt());
        }
        let actual: Vec<(f64, f64)> = states
            .iter()
            .take(h + 1)
            .enumerate()
            .map(|(k, x)| (t[k], x[i]))
            .collect();
        charts.push(
            Chart::new(
                format!("{name}: {h}-step prediction vs rollout {}", short(rid)),
                "time (s)",
                name.as_str(),
            )
            .size(1180.0, 240.0)
            .with(Series::line("rollout", 0, actual).dots())
            .with(Series::band("predicted", 1, &t, &mean, &sd, 2.0))
            .render(),
        );
    }
    Ok(html! {
        figure {
            @for c in charts { (c) }
            figcaption { "Open loop from the rollout's first state under its actions; the band is the mean ± 2 sd of the model's multi-step prediction." }
        }
    })
}

/// `GET /ui/policies`.
pub async fn policies(State(app): State<AppState>) -> PageResult {
    let list = json_of(
        policies::list_policies(State(app), ApiQuery(query(json!({"limit": LIST}))?)).await,
    )?;
    Ok(page(
        "policies",
        html! {
            h1 { "Policies" }
            table {
                tr { th { "policy" } th { "type" } th { "model" } th { "horizon" } th { "J" } th { "created" } }
                @for p in items(&list) {
                    @let id = p["id"].as_str().unwrap_or("");
                    tr {
                        td { a href={"/ui/policies/" (id)} { code { (short(id)) } } }
                        td { (p["type"].as_str().unwrap_or("")) }
                        td { @if let Some(m) = p["model_id"].as_str() { a href={"/ui/models/" (m)} { code { (short(m)) } } } }
                        td.num { (num(&p["summary"]["horizon"])) }
                        td.num { (num(&p["summary"]["value"])) }
                        td { (p["created_at"].as_str().unwrap_or("")) }
                    }
                }
            }
        },
    ))
}

/// `GET /ui/policies/{id}`: what it was optimised for, and the predicted
/// cost per step with its band (and the states'), from the model it was
/// optimised on.
pub async fn policy(State(app): State<AppState>, Path(id): Path<String>) -> PageResult {
    let p = json_of(policies::get_policy(State(app.clone()), Path(id.clone())).await)?;
    let s = &p["summary"];
    let h = s["horizon"].as_u64().unwrap_or(0) as usize;
    let model_id = p["model_id"].as_str().map(str::to_string);
    // The prediction under the policy (its band), when the model is there.
    let mut prediction = Err("The policy has no model or no stored optimisation.".to_string());
    let mut names: Vec<String> = Vec::new();
    let mut dt = 1.0;
    if let (Some(mid), true) = (&model_id, h > 0 && s.is_object()) {
        if let Ok(m) = json_of(models::get_model(State(app.clone()), Path(mid.clone())).await)
            && let Ok(ds) = json_of(
                datasets::get_dataset(
                    State(app.clone()),
                    Path(m["dataset_id"].as_str().unwrap_or("").to_string()),
                )
                .await,
            )
        {
            names = state_names(&ds);
            dt = ds["dt"].as_f64().unwrap_or(1.0);
        }
        let body = json!({"initial": s["initial"], "horizon": h, "policy_id": id});
        prediction = match serde_json::from_value(body) {
            Ok(req) => {
                json_of(models::predict(State(app.clone()), Path(mid.clone()), ApiJson(req)).await)
                    .map_err(|e| e.0.code_and_message().1)
            }
            Err(e) => Err(e.to_string()),
        };
    }
    let t: Vec<f64> = (0..=h).map(|k| k as f64 * dt).collect();
    let stored_cost = vector(&s["predicted_cost"]);
    let mut cost_chart =
        Chart::new("predicted cost per step", "time (s)", "E[c(x_t)]").size(1180.0, 280.0);
    let mut state_charts = Vec::new();
    match &prediction {
        Ok(pred) => {
            // E[c(x_t)], t = 1 … H from the prediction, c(x_0) from the summary.
            let mut mean = vec![stored_cost.first().copied().unwrap_or(f64::NAN)];
            mean.extend(vector(&pred["cost"]));
            let mut sd = vec![0.0];
            sd.extend(vector(&pred["cost_std"]));
            if sd.len() == mean.len() {
                cost_chart = cost_chart.with(Series::band("cost", 1, &t, &mean, &sd, 2.0));
            } else {
                cost_chart = cost_chart.with(Series::line(
                    "cost",
                    1,
                    t.iter().copied().zip(mean).collect(),
                ));
            }
            let steps = pred["steps"].as_array().cloned().unwrap_or_default();
            let m0 = vector(&s["initial"]["mean"]);
            let c0 = matrix(&s["initial"]["cov"]);
            for (i, name) in names.iter().enumerate() {
                let mut mean = vec![m0.get(i).copied().unwrap_or(f64::NAN)];
                let mut sd = vec![
                    c0.get(i)
                        .and_then(|r| r.get(i))
                        .copied()
                        .unwrap_or(0.0)
                        .max(0.0)
                        .sqrt(),
                ];
                for st in &steps {
                    mean.push(st["mean"][i].as_f64().unwrap_or(f64::NAN));
                    sd.push(st["cov"][i][i].as_f64().unwrap_or(f64::NAN).max(0.0).sqrt());
                }
                state_charts.push(
                    Chart::new(
                        format!("{name} under the policy"),
                        "time (s)",
                        name.as_str(),
                    )
                    .size(1180.0, 220.0)
                    .with(Series::band("predicted", i, &t, &mean, &sd, 2.0))
                    .render(),
                );
            }
        }
        Err(_) if !stored_cost.is_empty() => {
            cost_chart = cost_chart.with(Series::line(
                "cost (stored)",
                1,
                t.iter().copied().zip(stored_cost.iter().copied()).collect(),
            ));
        }
        Err(_) => {}
    }
    Ok(page(
        &format!("policy {}", short(&id)),
        html! {
            h1 { "Policy " code { (p["id"].as_str().unwrap_or("")) } }
            table {
                tr { th { "type" } td { (p["type"].as_str().unwrap_or("")) " (" (p["n_centres"]) " centres, " (p["params"].as_array().map_or(0, Vec::len)) " parameters)" } }
                tr { th { "model" } td { @if let Some(m) = &model_id { a href={"/ui/models/" (m)} { code { (m) } } } @else { "—" } } }
                @if s.is_object() {
                    tr { th { "cost" } td { code { (s["cost"].to_string()) } } }
                    tr { th { "start" } td { "mean " code { (s["initial"]["mean"].to_string()) } ", cov " code { (s["initial"]["cov"].to_string()) } } }
                    tr { th { "horizon" } td { (h) } }
                    tr { th { "J" } td { (num(&s["value"])) " (from " (num(&s["initial_value"])) ")" } }
                    tr { th { "optimiser" } td { (num(&s["evaluations"])) " evaluations, " (num(&s["line_searches"])) " line searches, " (num(&s["restarts"])) " restarts; stop: " (s["stop"].as_str().unwrap_or("")) } }
                    tr { th { "seconds" } td { (num(&s["optimise_seconds"])) } }
                }
            }
            @if let Some(n) = s["note"].as_str() { p.warning { (n) } }
            figure {
                (cost_chart.render())
                @for c in state_charts { (c) }
                figcaption {
                    @match &prediction {
                        Ok(_) => { "Predicted under the model it was optimised on, from its start distribution: mean ± 2 sd." }
                        Err(e) => { "No band: " (e) }
                    }
                }
            }
            p.muted { "J = " (sig(stored_cost.iter().skip(1).sum())) " summed over t = 1 … H. As JSON: " a href={"/v1/policies/" (id)} { "/v1/policies/" (id) } }
        },
    ))
}
