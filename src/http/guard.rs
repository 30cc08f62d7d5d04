//! The token check in front of every route ([`require_token`]): what
//! [`super::auth`] decides (which paths are protected, which token has
//! which scope, the login cookie) applied to a request, with the
//! dashboard's login form as the answer to an unauthenticated page read.
//! Its own file so that the dashboard, which uses [`super::auth`]'s cookie,
//! and the token rules do not import each other.

use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::auth::{COOKIE, Scope, cookie, protected, same_origin_headers};
use super::error::ApiError;

/// How a request presented its token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Via {
    Header,
    Cookie,
}

/// The token of an `Authorization: Bearer <token>` header.
fn bearer(req: &Request) -> Option<&str> {
    let value = req.headers().get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// The presented token: the `Authorization` header when there is one,
/// else the dashboard's cookie.
fn presented(req: &Request) -> Option<(&str, Via)> {
    if req.headers().contains_key(header::AUTHORIZATION) {
        return bearer(req).map(|t| (t, Via::Header));
    }
    cookie(req.headers(), COOKIE).map(|t| (t, Via::Cookie))
}

/// Whether a request's `Origin` (else `Referer`) is this server (its
/// `Host`): a cookie-authenticated request that changes anything must come
/// from the dashboard's own pages (besides `SameSite=Strict`, against
/// cross-site request forgery).
fn same_origin(req: &Request) -> bool {
    same_origin_headers(req.headers())
}

/// Answers 401 (with `WWW-Authenticate`) without a valid token on a
/// protected path — the login form instead on the dashboard's pages —,
/// 403 for a read-only token on anything but GET/HEAD, and 403 for a
/// cookie-authenticated write from another origin.
pub async fn require_token(State(app): State<AppState>, req: Request, next: Next) -> Response {
    let path = req.uri().path();
    if !app.tokens.enabled() || !protected(path, &app.config) {
        return next.run(req).await;
    }
    let reading = matches!(*req.method(), Method::GET | Method::HEAD);
    let scope = presented(&req).and_then(|(t, via)| Some((app.tokens.scope_of(t)?, via)));
    match scope {
        None if !path.starts_with("/v1") && reading => {
            super::dashboard::login_required(req.uri()).into_response()
        }
        None => ApiError::Unauthorized(
            "a valid bearer token is required (Authorization: Bearer <token>, \
             or the dashboard's login cookie)"
                .into(),
        )
        .into_response(),
        Some((Scope::ReadOnly, _)) if !reading => {
            ApiError::Forbidden("this token is read-only (GET and HEAD only)".into())
                .into_response()
        }
        Some((_, Via::Cookie)) if !reading && !same_origin(&req) => ApiError::Forbidden(
            "a cookie-authenticated write must come from this server's own pages \
             (Origin); other clients send Authorization: Bearer <token>"
                .into(),
        )
        .into_response(),
        Some(_) => next.run(req).await,
    }
}
