//! The jobs pages: the list (newest first) and one job, with live progress.

use axum::extract::{Path, State};
use axum::response::{IntoResponse, Redirect, Response};
use chrono::{DateTime, Utc};
use maud::{Markup, html};
use serde_json::Value;

use super::{PageResult, page, product_links, short, sig, status_badge};
use crate::http::error::ApiError;
use crate::http::extract::parse_id;
use crate::http::jobs::JobDto;
use crate::http::{AppState, auth};
use crate::store::PageRequest;
use crate::store::jobs::Parent;

/// Jobs shown on the list.
const LIST_LIMIT: i64 = 100;

fn value(dto: JobDto) -> Value {
    serde_json::to_value(dto).unwrap_or(Value::Null)
}

/// Seconds as `1 h 02 min`, `3 min 04 s` or `5.2 s`.
pub fn duration(secs: f64) -> String {
    let s = secs.max(0.0);
    if s < 60.0 {
        format!("{s:.1} s")
    } else if s < 3600.0 {
        format!("{} min {:02} s", (s / 60.0) as u64, (s % 60.0) as u64)
    } else {
        format!(
            "{} h {:02} min",
            (s / 3600.0) as u64,
            ((s % 3600.0) / 60.0) as u64
        )
    }
}

fn time(v: &Value) -> Option<DateTime<Utc>> {
    v.as_str()
        .and_then(|s| DateTime::parse_from_rfc3339(s).ok())
        .map(|t| t.with_timezone(&Utc))
}

/// Elapsed time: from start to finish, or to now (ticking with scripts on).
fn elapsed(job: &Value) -> Markup {
    let Some(start) = time(&job["started_at"]) else {
        return html! { span.muted data-field="elapsed" { "not started" } };
    };
    let end = time(&job["finished_at"]);
    let secs = (end.unwrap_or_else(Utc::now) - start).num_milliseconds() as f64 / 1e3;
    html! {
        span data-field="elapsed" data-started=(start.to_rfc3339()) data-finished=[end.map(|e| e.to_rfc3339())] {
            (duration(secs))
        }
    }
}

/// The progress bar and its text.
pub fn progress(job: &Value) -> Markup {
    let p = &job["progress"];
    let step = p["step"].as_u64();
    let of = p["of"].as_u64();
    let terminal = matches!(
        job["status"].as_str(),
        Some("succeeded" | "failed" | "cancelled")
    );
    html! {
        progress data-field="bar" max=[of.filter(|o| *o > 0)] value=[step.filter(|_| of.is_some())] {
            @if let (Some(s), Some(o)) = (step, of) { (s) " / " (o) }
        }
        " "
        span data-field="stage" {
            @if let Some(stage) = p["stage"].as_str() {
                (stage) " " (step.unwrap_or(0)) @if let Some(o) = of { " / " (o) }
                @if let Some(v) = p["value"].as_f64() { " (" (sig(v)) ")" }
            } @else if !terminal { span.muted { "waiting" } }
        }
    }
}

fn cancel_button(job: &Value) -> Markup {
    let id = job["id"].as_str().unwrap_or("");
    let open = matches!(job["status"].as_str(), Some("queued" | "running"));
    html! {
        @if open && !job["cancel_requested"].as_bool().unwrap_or(false) {
            form.inline method="post" action={"/ui/jobs/" (id) "/cancel"} data-field="cancel" {
                button type="submit" { "cancel" }
            }
        } @else if open { span.muted { "cancelling" } }
    }
}

/// `GET /`: the top-level jobs, newest first (a study's runs are on its
/// job's page).
pub async fn list(State(app): State<AppState>) -> PageResult {
    let jobs = app
        .store
        .list_jobs(
            None,
            None,
            Parent::None,
            None,
            &PageRequest {
                limit: LIST_LIMIT,
                before: None,
            },
        )
        .await?;
    let jobs: Vec<Value> = jobs.items.into_iter().map(|j| value(j.into())).collect();
    let newest = jobs
        .iter()
        .filter_map(|j| j["updated_at"].as_str())
        .max()
        .map(str::to_string);
    Ok(page(
        "jobs",
        html! {
            h1 { "Jobs" }
            p.muted { "Newest first (the latest " (LIST_LIMIT) "). Progress moves live while scripts are on." }
            @if jobs.is_empty() {
                p { "No jobs yet. Start one with " code { "POST /v1/experiments" } " (see the README's walkthrough)." }
            }
            table #jobs data-poll-since=[newest] {
                tr { th { "job" } th { "kind" } th { "status" } th { "progress" } th { "elapsed" } th { "created" } th { "result" } th {} }
                @for j in &jobs {
                    @let id = j["id"].as_str().unwrap_or("");
                    @let status = j["status"].as_str().unwrap_or("");
                    tr data-job=(id) data-status=(status) {
                        td { a href={"/ui/jobs/" (id)} { code { (short(id)) } } }
                        td { (j["kind"].as_str().unwrap_or("")) }
                        td { (status_badge(status)) }
                        td { (progress(j)) }
                        td { (elapsed(j)) }
                        td { (j["created_at"].as_str().unwrap_or("")) }
                        td { (product_links(&j["result"])) }
                        td { (cancel_button(j)) }
                    }
                    @if let Some(e) = j["error"].as_str() {
                        tr.error { td colspan="8" { pre.error { (e) } } }
                    }
                }
            }
        },
    ))
}

/// `GET /ui/jobs/{id}`: one job in full.
pub async fn show(State(app): State<AppState>, Path(id): Path<String>) -> PageResult {
    let id = parse_id("job", &id)?;
    let job = app.store.get_job(id).await?;
    let parent = job.parent_id.map(|p| p.to_string());
    // A study's runs (its parts), newest first; static rows (no live
    // events per part: a browser holds only a few connections per server),
    // refreshed when the page reloads at the study's end.
    let parts: Vec<Value> = app
        .store
        .list_jobs(
            None,
            None,
            Parent::Of(id),
            None,
            &PageRequest {
                limit: LIST_LIMIT,
                before: None,
            },
        )
        .await?
        .items
        .into_iter()
        .map(|p| value(p.into()))
        .collect();
    let j = value(job.into());
    let id = j["id"].as_str().unwrap_or("").to_string();
    let status = j["status"].as_str().unwrap_or("").to_string();
    Ok(page(
        &format!("job {}", short(&id)),
        html! {
            h1 { "Job " code { (id) } }
            div data-job=(id) data-status=(status) data-reload-on-end {
                table {
                    tr { th { "kind" } td { (j["kind"].as_str().unwrap_or("")) } }
                    tr { th { "status" } td { (status_badge(&status)) " " (cancel_button(&j)) } }
                    tr { th { "progress" } td { (progress(&j)) } }
                    tr { th { "elapsed" } td { (elapsed(&j)) } }
                    tr { th { "attempts" } td { (j["attempts"]) " of " (j["max_attempts"]) } }
                    tr { th { "created" } td { (j["created_at"].as_str().unwrap_or("")) } }
                    tr { th { "started" } td { (j["started_at"].as_str().unwrap_or("—")) } }
                    tr { th { "finished" } td { (j["finished_at"].as_str().unwrap_or("—")) } }
                    tr { th { "result" } td { (product_links(&j["result"])) } }
                    @if let Some(p) = &parent {
                        tr { th { "part of" } td { a href={"/ui/jobs/" (p)} { code { (short(p)) } } } }
                    }
                }
                @if let Some(e) = j["error"].as_str() {
                    h2 { "Error" }
                    pre.error { (e) }
                }
                @if !j["result"].is_null() {
                    h2 { "Result" }
                    pre { (serde_json::to_string_pretty(&j["result"]).unwrap_or_default()) }
                }
            }
            @if !parts.is_empty() {
                h2 { "Parts (" (parts.len()) ")" }
                p.muted { "This job's runs, newest first (as of the page's load; " code { "/v1/jobs?parent_id=" (id) } " has them all)." }
                table #parts {
                    tr { th { "job" } th { "kind" } th { "status" } th { "attempts" } th { "finished" } th { "result" } }
                    @for p in &parts {
                        @let pid = p["id"].as_str().unwrap_or("");
                        tr data-part=(pid) {
                            td { a href={"/ui/jobs/" (pid)} { code { (short(pid)) } } }
                            td { (p["kind"].as_str().unwrap_or("")) }
                            td { (status_badge(p["status"].as_str().unwrap_or(""))) }
                            td { (p["attempts"]) }
                            td { (p["finished_at"].as_str().unwrap_or("—")) }
                            td { (product_links(&p["result"])) }
                        }
                    }
                }
            }
            p.muted { "As JSON: " a href={"/v1/jobs/" (id)} { "/v1/jobs/" (id) } "; live: " code { "/v1/jobs/" (id) "/events" } }
        },
    ))
}

/// `POST /ui/jobs/{id}/cancel` (the cancel button): cancels, then back to
/// the page the button was on (303); a finished job is a 409 page.
pub async fn cancel(
    State(app): State<AppState>,
    Path(id): Path<String>,
    headers: axum::http::HeaderMap,
) -> PageResult<Response> {
    let id = parse_id("job", &id)?;
    // A form posted from another site (the browser says so in `Origin`).
    if headers.contains_key(axum::http::header::ORIGIN) && !auth::same_origin_headers(&headers) {
        return Err(ApiError::Forbidden(
            "the cancel form must be posted from this server's own pages".into(),
        )
        .into());
    }
    app.store.cancel_job(id).await?;
    let back = headers
        .get(axum::http::header::REFERER)
        .and_then(|r| r.to_str().ok())
        .and_then(|r| r.split_once("://").map(|(_, rest)| rest))
        .and_then(|rest| rest.find('/').map(|i| rest[i..].to_string()))
        .filter(|p| p.starts_with('/') && !p.starts_with("//"))
        .unwrap_or_else(|| format!("/ui/jobs/{id}"));
    Ok(Redirect::to(&back).into_response())
}
