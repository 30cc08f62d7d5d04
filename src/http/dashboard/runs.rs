//! Experiments (actual vs predicted cost-to-go per iteration, live while
//! they run; each iteration's rollout against its prediction) and studies
//! (their stored figures and the per-iteration tables of docs/results.md).

use axum::extract::{Path, Query, State};
use maud::{Markup, html};
use serde::Deserialize;
use serde_json::{Value, json};

use super::chart::{Chart, Series};
use super::jobs::progress;
use super::{PageResult, json_of, matrix, num, page, short, sig, status_badge, vector};
use crate::http::extract::{ApiQuery, parse_id};
use crate::http::{AppState, experiments, studies};

const LIST: i64 = 100;

fn items(list: &Value) -> &[Value] {
    list["items"].as_array().map(Vec::as_slice).unwrap_or(&[])
}

/// `GET /ui/experiments`.
pub async fn experiments(State(app): State<AppState>) -> PageResult {
    let q = serde_json::from_value(json!({"limit": LIST}))
        .map_err(crate::http::error::ApiError::internal)?;
    let list = json_of(experiments::list_experiments(State(app), ApiQuery(q)).await)?;
    Ok(page(
        "experiments",
        html! {
            h1 { "Experiments" }
            table {
                tr { th { "experiment" } th { "system" } th { "method" } th { "iterations" } th { "seed" } th { "status" } th { "created" } }
                @for e in items(&list) {
                    @let id = e["id"].as_str().unwrap_or("");
                    tr {
                        td { a href={"/ui/experiments/" (id)} { code { (short(id)) } } }
                        td { (e["system"].as_str().unwrap_or("")) }
                        td { (e["method"].as_str().unwrap_or("")) }
                        td.num { (e["iterations"]) }
                        td.num { (e["seed"]) }
                        td { (status_badge(e["status"].as_str().unwrap_or(""))) }
                        td { (e["created_at"].as_str().unwrap_or("")) }
                    }
                }
            }
        },
    ))
}

/// (iteration, actual, predicted, predicted sd) of each finished
/// iteration: from the report once there is one, else from the running
/// job's checkpoint (its report so far).
async fn curve_points(
    app: &AppState,
    id: uuid::Uuid,
    report: &Value,
) -> PageResult<(Vec<[f64; 4]>, Option<f64>)> {
    let pick = |its: &[Value]| -> Vec<[f64; 4]> {
        its.iter()
            .map(|it| {
                let f = |k: &str| it[k].as_f64().unwrap_or(f64::NAN);
                [
                    f("iteration"),
                    f("actual_cost_to_go"),
                    f("predicted_cost_to_go"),
                    f("predicted_cost_to_go_std"),
                ]
            })
            .collect()
    };
    if let Some(its) = report["iterations"].as_array() {
        return Ok((pick(its), report["random_cost_to_go"].as_f64()));
    }
    let Some(text) = app.store.get_experiment_checkpoint(id).await? else {
        return Ok((Vec::new(), None));
    };
    let cp: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
    let its = cp["state"]["report"]["iterations"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    Ok((pick(&its), None))
}

fn curve_chart(points: &[[f64; 4]], random: Option<f64>) -> Markup {
    let x: Vec<f64> = points.iter().map(|p| p[0]).collect();
    let mut c = Chart::new("cost-to-go per iteration", "iteration", "cost-to-go")
        .size(1180.0, 320.0)
        .with(Series::line("actual", 0, points.iter().map(|p| (p[0], p[1])).collect()).dots())
        .with(
            Series::band(
                "predicted",
                1,
                &x,
                &points.iter().map(|p| p[2]).collect::<Vec<_>>(),
                &points.iter().map(|p| p[3]).collect::<Vec<_>>(),
                2.0,
            )
            .dots(),
        );
    if let (Some(r), Some(first), Some(last)) = (random, x.first(), x.last()) {
        c = c.with(Series::line("random rollouts", 6, vec![(*first, r), (*last, r)]).dashed());
    }
    html! {
        figure #curve {
            (c.render())
            figcaption { (points.len()) " iterations finished. Actual: the rollout's cost-to-go on the simulator; predicted: the model's, mean ± 2 sd." }
        }
    }
}

/// `GET /ui/experiments/{id}/curve`: the learning curve alone (an HTML
/// fragment the page's script fetches as the job progresses).
pub async fn experiment_curve(State(app): State<AppState>, Path(id): Path<String>) -> PageResult {
    let uuid = parse_id("experiment", &id)?;
    let e = json_of(experiments::get_experiment(State(app.clone()), Path(id)).await)?;
    let (points, random) = curve_points(&app, uuid, &e["report"]).await?;
    Ok(curve_chart(&points, random))
}

#[derive(Debug, Deserialize)]
pub struct IterationQuery {
    iteration: Option<String>,
}

/// `GET /ui/experiments/{id}`.
pub async fn experiment(
    State(app): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<IterationQuery>,
) -> PageResult {
    let uuid = parse_id("experiment", &id)?;
    let e = json_of(experiments::get_experiment(State(app.clone()), Path(id.clone())).await)?;
    let report = &e["report"];
    let (points, random) = curve_points(&app, uuid, report).await?;
    let job_id = e["job_id"].as_str().unwrap_or("").to_string();
    let job = match crate::http::extract::canonical_uuid(&job_id) {
        Some(j) => app.store.get_job(j).await.ok().map(|j| {
            serde_json::to_value(crate::http::jobs::JobDto::from(j)).unwrap_or(Value::Null)
        }),
        None => None,
    };
    let iterations = report["iterations"].as_array().cloned().unwrap_or_default();
    let chosen = q
        .iteration
        .as_deref()
        .and_then(|i| i.parse::<usize>().ok())
        .and_then(|i| {
            iterations
                .iter()
                .position(|it| it["iteration"].as_u64() == Some(i as u64))
        })
        .or(iterations.len().checked_sub(1));
    let status = e["status"].as_str().unwrap_or("").to_string();
    Ok(page(
        &format!("experiment {}", short(&id)),
        html! {
            h1 { "Experiment " code { (id) } }
            table {
                tr { th { "system" } td { (e["system"].as_str().unwrap_or("")) } }
                tr { th { "method" } td { (e["method"].as_str().unwrap_or("")) " (relation " code { (e["relation"].to_string()) } ", σ_κ " (e["sigma_kappa"].as_str().unwrap_or("")) ")" } }
                tr { th { "iterations" } td { (e["iterations"]) ", seed " (e["seed"]) ", horizon " (num(&e["horizon"])) ", fresh starts " (e["fresh_starts"]) } }
                tr { th { "sparse" } td { code { (e["sparse"].to_string()) } } }
                tr { th { "dataset" } td { @if let Some(d) = e["dataset_id"].as_str() { a href={"/ui/datasets/" (d)} { code { (short(d)) } } } @else { "—" } } }
                @if let Some(j) = &job {
                    tr data-job=(job_id) data-status=(j["status"].as_str().unwrap_or("")) data-reload-on-end {
                        th { "job" }
                        td { a href={"/ui/jobs/" (job_id)} { code { (short(&job_id)) } } " " (status_badge(j["status"].as_str().unwrap_or(""))) " " (progress(j)) }
                    }
                } @else {
                    tr { th { "status" } td { (status_badge(&status)) } }
                }
            }
            @if let Some(err) = e["error"].as_str() { pre.error { (err) } }
            @for w in e["warnings"].as_array().into_iter().flatten() { p.warning { (w.as_str().unwrap_or("")) } }
            h2 { "Learning curve" }
            div data-refresh={"/ui/experiments/" (id) "/curve"} data-refresh-job=(job_id) {
                (curve_chart(&points, random))
            }
            @if !iterations.is_empty() {
                h2 { "Iterations" }
                table {
                    tr { th { "iteration" } th { "training set" } th { "actual" } th { "predicted" } th { "± sd" } th { "solved" } th { "train s" } th { "optimise s" } }
                    @for (k, it) in iterations.iter().enumerate() {
                        tr {
                            td { a href={"?iteration=" (it["iteration"])} { (it["iteration"]) } @if Some(k) == chosen { " ◀" } }
                            td.num { (it["training_set_size"]) }
                            td.num { (num(&it["actual_cost_to_go"])) }
                            td.num { (num(&it["predicted_cost_to_go"])) }
                            td.num { (num(&it["predicted_cost_to_go_std"])) }
                            td { (if it["solved"].as_bool().unwrap_or(false) { "yes" } else { "no" }) }
                            td.num { (num(&it["train_seconds"])) }
                            td.num { (num(&it["optimise_seconds"])) }
                        }
                    }
                }
            }
            @if let Some(k) = chosen {
                (iteration_charts(report, &iterations[k]))
            } @else if points.is_empty() {
                p.muted { "No iteration has finished yet." }
            } @else {
                p.muted { "Each iteration's rollout against its prediction shows once the experiment has finished." }
            }
            p.muted { "As JSON: " a href={"/v1/experiments/" (id)} { "/v1/experiments/" (id) } }
        },
    ))
}

/// One iteration's rollout against its prediction: the cost per step and
/// every state, actual vs predicted mean ± 2 sd.
fn iteration_charts(report: &Value, it: &Value) -> Markup {
    let dt = report["dt"].as_f64().unwrap_or(1.0);
    let names: Vec<String> = report["state_names"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|n| n.as_str().unwrap_or("").to_string())
                .collect()
        })
        .unwrap_or_default();
    let n = it["iteration"].clone();
    let cost_mean = vector(&it["predicted_cost_mean"]);
    let cost_sd = vector(&it["predicted_cost_std"]);
    let actual_costs = vector(&it["actual_costs"]);
    let tc: Vec<f64> = (0..cost_mean.len()).map(|k| k as f64 * dt).collect();
    let cost = Chart::new(format!("iteration {n}: cost per step"), "time (s)", "cost")
        .size(1180.0, 240.0)
        .with(
            Series::line(
                "actual",
                0,
                actual_costs
                    .iter()
                    .enumerate()
                    .map(|(k, c)| (k as f64 * dt, *c))
                    .collect(),
            )
            .dots(),
        )
        .with(Series::band("predicted", 1, &tc, &cost_mean, &cost_sd, 2.0));
    let actual = matrix(&it["actual_states"]);
    let mean = matrix(&it["predicted_state_mean"]);
    let sd = matrix(&it["predicted_state_std"]);
    let ts: Vec<f64> = (0..mean.len()).map(|k| k as f64 * dt).collect();
    let charts: Vec<Markup> = names
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let col = |m: &[Vec<f64>]| {
                m.iter()
                    .map(|r| r.get(i).copied().unwrap_or(f64::NAN))
                    .collect::<Vec<_>>()
            };
            Chart::new(format!("iteration {n}: {name}"), "time (s)", name.as_str())
                .size(1180.0, 220.0)
                .with(
                    Series::line(
                        "actual",
                        0,
                        col(&actual)
                            .into_iter()
                            .enumerate()
                            .map(|(k, x)| (k as f64 * dt, x))
                            .collect(),
                    )
                    .dots(),
                )
                .with(Series::band(
                    "predicted",
                    1,
                    &ts,
                    &col(&mean),
                    &col(&sd),
                    2.0,
                ))
                .render()
        })
        .collect();
    html! {
        h2 { "Iteration " (n) ": rollout against prediction" }
        figure {
            (cost.render())
            @for c in charts { (c) }
            figcaption { "Actual cost-to-go " (num(&it["actual_cost_to_go"])) ", predicted " (num(&it["predicted_cost_to_go"])) " ± " (num(&it["predicted_cost_to_go_std"])) "." }
        }
    }
}

/// `GET /ui/studies`.
pub async fn studies(State(app): State<AppState>) -> PageResult {
    let q = serde_json::from_value(json!({"limit": LIST}))
        .map_err(crate::http::error::ApiError::internal)?;
    let list = json_of(studies::list_studies(State(app), ApiQuery(q)).await)?;
    Ok(page(
        "studies",
        html! {
            h1 { "Studies" }
            table {
                tr { th { "study" } th { "system" } th { "methods" } th { "σ_κ" } th { "seeds" } th { "iterations" } th { "runs" } th { "status" } th { "created" } }
                @for s in items(&list) {
                    @let id = s["id"].as_str().unwrap_or("");
                    tr {
                        td { a href={"/ui/studies/" (id)} { code { (short(id)) } } }
                        td { (s["system"].as_str().unwrap_or("")) }
                        td { (list_text(&s["methods"])) }
                        td { (list_text(&s["sigma_kappa"])) }
                        td.num { (s["seeds"]) } td.num { (s["iterations"]) } td.num { (s["runs"]) }
                        td { (status_badge(s["status"].as_str().unwrap_or(""))) }
                        td { (s["created_at"].as_str().unwrap_or("")) }
                    }
                }
            }
        },
    ))
}

fn list_text(v: &Value) -> String {
    v.as_array()
        .map(|a| {
            a.iter()
                .map(|x| {
                    x.as_str()
                        .map(str::to_string)
                        .unwrap_or_else(|| x.to_string())
                })
                .collect::<Vec<_>>()
                .join(", ")
        })
        .unwrap_or_default()
}

/// `GET /ui/studies/{id}`: the stored figures and, per (method, σ_κ)
/// group, the per-iteration table (solved, actual and predicted medians).
pub async fn study(State(app): State<AppState>, Path(id): Path<String>) -> PageResult {
    let s = json_of(studies::get_study(State(app.clone()), Path(id.clone())).await)?;
    let summary = json_of(studies::get_summary(State(app.clone()), Path(id.clone())).await).ok();
    let job_id = s["job_id"].as_str().unwrap_or("").to_string();
    let job = match crate::http::extract::canonical_uuid(&job_id) {
        Some(j) => app.store.get_job(j).await.ok().map(|j| {
            serde_json::to_value(crate::http::jobs::JobDto::from(j)).unwrap_or(Value::Null)
        }),
        None => None,
    };
    let groups = summary
        .as_ref()
        .and_then(|v| v["groups"].as_array().cloned())
        .unwrap_or_default();
    Ok(page(
        &format!("study {}", short(&id)),
        html! {
            h1 { "Study " code { (id) } }
            table {
                tr { th { "system" } td { (s["system"].as_str().unwrap_or("")) } }
                tr { th { "methods" } td { (list_text(&s["methods"])) } }
                tr { th { "σ_κ" } td { (list_text(&s["sigma_kappa"])) } }
                tr { th { "relations" } td { code { (s["relations"].to_string()) } } }
                tr { th { "runs" } td { (s["runs"]) " (" (s["seeds"]) " seeds from " (s["first_seed"]) ", " (s["iterations"]) " iterations each)" } }
                @if let Some(j) = &job {
                    tr data-job=(job_id) data-status=(j["status"].as_str().unwrap_or("")) data-reload-on-end {
                        th { "job" }
                        td { a href={"/ui/jobs/" (job_id)} { code { (short(&job_id)) } } " " (status_badge(j["status"].as_str().unwrap_or(""))) " " (progress(j)) }
                    }
                }
            }
            @if let Some(err) = s["error"].as_str() { pre.error { (err) } }
            @if let Some(figs) = s["figures"].as_array().filter(|f| !f.is_empty()) {
                h2 { "Figures" }
                @for f in figs {
                    @let name = f.as_str().unwrap_or("");
                    figure {
                        img src={"/v1/studies/" (id) "/figures/" (name)} alt=(name) width="1180";
                        figcaption { (name) }
                    }
                }
            } @else {
                p.muted { "The figures appear when the study has finished." }
            }
            @for g in &groups {
                h2 { (g["method"].as_str().unwrap_or("")) ", σ_κ " (g["sigma_kappa"].as_str().unwrap_or("")) }
                p { (g["runs"]) " runs; random rollouts' cost-to-go median " (num(&g["random_cost_to_go"]["median"])) "; run wall time median " (num(&g["run_wall_s_median"])) " s" }
                table {
                    tr { th { "iteration" } th { "solved" } th { "actual (median)" } th { "actual q1–q3" } th { "predicted (median)" } th { "predicted sd (median)" } th { "training set" } th { "iteration s" } }
                    @for it in g["iterations"].as_array().into_iter().flatten() {
                        tr {
                            td.num { (it["iteration"]) }
                            td.num { (it["solved"]) "/" (it["runs"]) }
                            td.num { (num(&it["actual_median"])) }
                            td.num { (num(&it["actual"]["q1"])) "–" (num(&it["actual"]["q3"])) }
                            td.num { (num(&it["predicted_median"])) }
                            td.num { (num(&it["predicted_std_median"])) }
                            td.num { (num(&it["training_set_size"])) }
                            td.num { (num(&it["iteration_s_median"])) }
                        }
                    }
                }
            }
            @if let Some(v) = &summary { p.muted { "Total run wall time " (sig(v["run_wall_s_total"].as_f64().unwrap_or(0.0))) " s. " } }
            p.muted { "As JSON: " a href={"/v1/studies/" (id)} { "/v1/studies/" (id) } ", " a href={"/v1/studies/" (id) "/summary"} { "summary" } }
        },
    ))
}
