//! The login form: a token typed once becomes the `HttpOnly`,
//! `SameSite=Strict` cookie [`auth::COOKIE`] that the dashboard and
//! `GET /v1/jobs/{id}/events` accept in place of the `Authorization` header.

use axum::Form;
use axum::extract::{Query, State};
use axum::http::{HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Redirect, Response};
use maud::{Markup, html};
use serde::Deserialize;

use super::page;
use crate::http::AppState;
use crate::http::auth::{self, LOGIN_PATH};

#[derive(Debug, Deserialize)]
pub struct Next {
    next: Option<String>,
}

#[derive(Debug, Deserialize)]
pub struct Login {
    token: String,
    next: Option<String>,
}

/// Where to go after logging in: a path on this server only (no open
/// redirect to another host).
fn local(next: Option<&str>) -> &str {
    match next {
        Some(n) if n.starts_with('/') && !n.starts_with("//") && !n.contains('\\') => n,
        _ => "/",
    }
}

fn form(next: &str, message: Option<&str>) -> Markup {
    page(
        "log in",
        html! {
            h1 { "Log in" }
            p { "This server needs an API token. The token is kept as an HttpOnly cookie of this site." }
            @if let Some(m) = message { p.warning { (m) } }
            form method="post" action=(LOGIN_PATH) {
                input type="hidden" name="next" value=(next);
                label { "Token " input type="password" name="token" autocomplete="current-password" required; }
                " "
                button type="submit" { "Log in" }
            }
        },
    )
}

/// `GET /ui/login`.
pub async fn login_form(Query(q): Query<Next>) -> Markup {
    form(local(q.next.as_deref()), None)
}

/// The answer to an unauthenticated page request: 401 with the form.
pub fn login_required(uri: &Uri) -> Response {
    let next = uri.path_and_query().map(|p| p.as_str()).unwrap_or("/");
    (StatusCode::UNAUTHORIZED, form(local(Some(next)), None)).into_response()
}

/// `POST /ui/login`: a valid token is set as the cookie (303 to `next`);
/// anything else is the form again (401).
pub async fn login(State(app): State<AppState>, Form(f): Form<Login>) -> Response {
    let next = local(f.next.as_deref()).to_string();
    if !app.tokens.enabled() {
        return Redirect::to(&next).into_response();
    }
    let token = f.token.trim();
    let cookie_safe = token
        .bytes()
        .all(|b| b.is_ascii_graphic() && !matches!(b, b';' | b',' | b'"' | b'\\'));
    if app.tokens.scope_of(token).is_none() || !cookie_safe {
        let message = if cookie_safe {
            "That is not a token of this server."
        } else {
            "That token cannot be kept as a cookie (it has spaces, quotes, commas or semicolons); use the API with Authorization: Bearer."
        };
        return (StatusCode::UNAUTHORIZED, form(&next, Some(message))).into_response();
    }
    let cookie = format!(
        "{}={token}; Path=/; HttpOnly; SameSite=Strict",
        auth::COOKIE
    );
    match HeaderValue::from_str(&cookie) {
        Ok(v) => ([(header::SET_COOKIE, v)], Redirect::to(&next)).into_response(),
        Err(_) => (StatusCode::UNAUTHORIZED, form(&next, Some("Not a token."))).into_response(),
    }
}

/// `POST /ui/logout`: forgets the cookie.
pub async fn logout() -> Response {
    let cookie = format!(
        "{}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0",
        auth::COOKIE
    );
    (
        [(
            header::SET_COOKIE,
            HeaderValue::from_str(&cookie).unwrap_or(HeaderValue::from_static("")),
        )],
        Redirect::to(LOGIN_PATH),
    )
        .into_response()
}
