//! The dashboard: server-rendered HTML pages (maud, so every interpolated
//! value is HTML-escaped) at `/` (jobs) and under `/ui/`, with every asset
//! (the style, the live-update script) compiled into the binary and
//! inlined: no CDN, no front-end build, works offline. Everything but the
//! live updates works with scripts off (the cancel button is a form).
//!
//! The pages read what the API answers (they call its handlers and render
//! their JSON), so they show exactly what `GET /v1/…` shows. The script
//! follows every unfinished job on the page over
//! `GET /v1/jobs/{id}/events` (progress bars, status, elapsed time; parts
//! marked `data-refresh` are fetched again as the job progresses, e.g. an
//! experiment's learning curve), and the jobs page polls
//! `GET /v1/jobs?updated_since=…` for new jobs. With tokens configured the
//! pages need the login cookie set by `/ui/login` (see [`super::auth`]).

pub mod chart;
mod data;
mod jobs;
mod login;
mod runs;

pub use login::login_required;

use axum::Router;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use maud::{DOCTYPE, Markup, PreEscaped, html};
use serde_json::Value;

use super::AppState;
use super::error::{ApiError, ApiResult};

/// The dashboard's routes (not part of the OpenAPI document: HTML).
pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/", get(jobs::list))
        .route("/ui/jobs/{id}", get(jobs::show))
        .route("/ui/jobs/{id}/cancel", post(jobs::cancel))
        .route("/ui/datasets", get(data::datasets))
        .route("/ui/datasets/{id}", get(data::dataset))
        .route("/ui/models", get(data::models))
        .route("/ui/models/{id}", get(data::model))
        .route("/ui/policies", get(data::policies))
        .route("/ui/policies/{id}", get(data::policy))
        .route("/ui/experiments", get(runs::experiments))
        .route("/ui/experiments/{id}", get(runs::experiment))
        .route("/ui/experiments/{id}/curve", get(runs::experiment_curve))
        .route("/ui/studies", get(runs::studies))
        .route("/ui/studies/{id}", get(runs::study))
        .route(
            super::auth::LOGIN_PATH,
            get(login::login_form).post(login::login),
        )
        .route("/ui/logout", post(login::logout))
}

/// An error as a page (the API's status code and message).
#[derive(Debug)]
pub struct PageError(ApiError);

impl From<ApiError> for PageError {
    fn from(e: ApiError) -> Self {
        PageError(e)
    }
}

impl From<crate::store::StoreError> for PageError {
    fn from(e: crate::store::StoreError) -> Self {
        PageError(e.into())
    }
}

impl IntoResponse for PageError {
    fn into_response(self) -> Response {
        if let ApiError::Internal(e) = &self.0 {
            tracing::error!(error = ?e, "internal error (dashboard)");
        }
        let status = self.0.status();
        let (_, message) = self.0.code_and_message();
        let title = status.canonical_reason().unwrap_or("error");
        let body = page(
            title,
            html! {
                h1 { (status.as_u16()) " " (title) }
                p { (message) }
                p { a href="/" { "Back to the jobs" } }
            },
        );
        (status, body).into_response()
    }
}

pub type PageResult<T = Markup> = Result<T, PageError>;

/// The JSON an API handler answered.
pub fn json_of<T: serde::Serialize>(r: ApiResult<axum::Json<T>>) -> PageResult<Value> {
    let axum::Json(v) = r?;
    serde_json::to_value(v).map_err(|e| PageError(ApiError::internal(e)))
}

/// The style every page inlines.
const STYLE: &str = include_str!("style.css");
/// The live-update script every page inlines.
const SCRIPT: &str = include_str!("live.js");

/// A whole page: the title, the navigation and `body`.
pub fn page(title: &str, body: Markup) -> Markup {
    html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                meta name="viewport" content="width=device-width, initial-scale=1";
                title { (title) " · pilcod" }
                style { (PreEscaped(STYLE)) }
            }
            body {
                nav {
                    a.brand href="/" { "pilcod" }
                    a href="/" { "jobs" }
                    a href="/ui/datasets" { "datasets" }
                    a href="/ui/models" { "models" }
                    a href="/ui/policies" { "policies" }
                    a href="/ui/experiments" { "experiments" }
                    a href="/ui/studies" { "studies" }
                    a href="/docs" { "API" }
                }
                main { (body) }
                script { (PreEscaped(SCRIPT)) }
            }
        }
    }
}

/// A status badge.
pub fn status_badge(status: &str) -> Markup {
    html! { span class={"status status-" (status)} data-field="status" { (status) } }
}

/// A number for a table: 4 significant digits, `—` for none.
pub fn num(v: &Value) -> String {
    match v {
        Value::Number(n) => match n.as_f64() {
            Some(f) if n.is_f64() => sig(f),
            _ => n.to_string(),
        },
        Value::Null => "—".into(),
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// `v` to 4 significant digits.
pub fn sig(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if !(1e-3..1e6).contains(&a) {
        return format!("{v:.3e}");
    }
    let decimals = (3 - a.log10().floor() as i32).max(0) as usize;
    format!("{v:.decimals$}")
}

/// A list of numbers, e.g. lengthscales.
pub fn nums(v: &Value) -> String {
    match v.as_array() {
        Some(a) => a.iter().map(num).collect::<Vec<_>>().join(", "),
        None => num(v),
    }
}

/// A table of objects: one column per key (in first-seen order), nested
/// values as compact JSON. For diagnostics whose fields the API documents.
pub fn object_table(rows: &[Value]) -> Markup {
    let mut keys: Vec<&str> = Vec::new();
    for r in rows {
        if let Some(o) = r.as_object() {
            for k in o.keys() {
                if !keys.contains(&k.as_str()) {
                    keys.push(k);
                }
            }
        }
    }
    html! {
        table {
            tr { @for k in &keys { th { (k) } } }
            @for r in rows {
                tr {
                    @for k in &keys {
                        @let v = &r[*k];
                        @if v.is_number() { td.num { (num(v)) } }
                        @else if v.is_array() && v.as_array().is_some_and(|a| a.iter().all(Value::is_number)) { td { (nums(v)) } }
                        @else if v.is_string() || v.is_null() { td { (num(v)) } }
                        @else { td { code { (v.to_string()) } } }
                    }
                }
            }
        }
    }
}

/// A short form of an id for tables (the link carries the whole): its
/// last 8 characters, the random part (ids are UUIDv7, whose first
/// characters are the time, shared by everything made in the same minute).
pub fn short(id: &str) -> &str {
    id.get(id.len().saturating_sub(8)..).unwrap_or(id)
}

/// A link to whatever a job produced, from its result.
pub fn product_links(result: &Value) -> Markup {
    let links = [
        ("experiment_id", "/ui/experiments/", "experiment"),
        ("study_id", "/ui/studies/", "study"),
        ("model_id", "/ui/models/", "model"),
        ("policy_id", "/ui/policies/", "policy"),
        ("dataset_id", "/ui/datasets/", "dataset"),
    ];
    html! {
        @for (key, base, what) in links {
            @if let Some(id) = result[key].as_str() {
                a href={(base) (id)} { (what) " " (short(id)) } " "
            }
        }
    }
}

/// Rows `[[f64]]` of a JSON matrix.
pub fn matrix(v: &Value) -> Vec<Vec<f64>> {
    v.as_array()
        .map(|rows| {
            rows.iter()
                .map(|r| {
                    r.as_array()
                        .map(|c| c.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
                        .unwrap_or_default()
                })
                .collect()
        })
        .unwrap_or_default()
}

/// A JSON vector of numbers.
pub fn vector(v: &Value) -> Vec<f64> {
    v.as_array()
        .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
        .unwrap_or_default()
}

/// A page that is not there (e.g. a bad id in a form).
pub fn not_found(what: &'static str, id: &str) -> PageError {
    PageError(ApiError::not_found(what, id))
}
