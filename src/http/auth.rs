//! Bearer-token authentication (`--api-token`, `--read-only-token`).
//!
//! Tokens are kept only as SHA-256 digests and a presented token's digest
//! is compared with every configured one in constant time (`subtle`), so
//! neither the comparison's time nor an early exit tells how much of a
//! guess was right, or which token matched. With no token configured the
//! API is open (the server then refuses to listen beyond loopback unless
//! `--insecure-no-auth` says so, see [`crate::startup`]). `/healthz` and
//! `/readyz` are always open; `/metrics` and the documentation
//! (`/docs`, `/api/openapi.json`) need a token with `--metrics-auth` and
//! `--docs-auth`. A read-only token may only read (GET, HEAD): anything
//! else is 403.

use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::AppState;
use super::error::ApiError;
use crate::config::Config;

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Everything.
    Full,
    /// GET and HEAD only.
    ReadOnly,
}

/// The configured tokens, as digests.
#[derive(Debug, Clone, Default)]
pub struct Tokens {
    tokens: Vec<([u8; 32], Scope)>,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

impl Tokens {
    pub fn from_config(config: &Config) -> Self {
        let full = config.api_token.iter().map(|t| (t, Scope::Full));
        let read = config.read_only_token.iter().map(|t| (t, Scope::ReadOnly));
        Self {
            tokens: full
                .chain(read)
                .filter(|(t, _)| !t.expose().is_empty())
                .map(|(t, s)| (digest(t.expose()), s))
                .collect(),
        }
    }

    /// True when requests must carry a token.
    pub fn enabled(&self) -> bool {
        !self.tokens.is_empty()
    }

    /// The scope of a presented token, if it is one of ours: every
    /// configured digest is compared (constant time each, no early exit).
    pub fn scope_of(&self, presented: &str) -> Option<Scope> {
        let d = digest(presented);
        let mut found = None;
        for (t, scope) in &self.tokens {
            if bool::from(t.ct_eq(&d)) {
                found = found.or(Some(*scope));
            }
        }
        found
    }
}

/// Whether `path` needs a token (when tokens are configured).
pub fn protected(path: &str, config: &Config) -> bool {
    path == "/v1"
        || path.starts_with("/v1/")
        || (config.metrics_auth && path == "/metrics")
        || (config.docs_auth && (path.starts_with("/docs") || path == "/api/openapi.json"))
}

/// The token of an `Authorization: Bearer <token>` header.
fn bearer(req: &Request) -> Option<&str> {
    let value = req.headers().get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// Answers 401 (with `WWW-Authenticate`) without a valid token on a
/// protected path, 403 for a read-only token on anything but GET/HEAD.
pub async fn require_token(State(app): State<AppState>, req: Request, next: Next) -> Response {
    if !app.tokens.enabled() || !protected(req.uri().path(), &app.config) {
        return next.run(req).await;
    }
    match bearer(&req).and_then(|t| app.tokens.scope_of(t)) {
        None => ApiError::Unauthorized(
            "a valid bearer token is required (Authorization: Bearer <token>)".into(),
        )
        .into_response(),
        Some(Scope::ReadOnly) if !matches!(*req.method(), Method::GET | Method::HEAD) => {
            ApiError::Forbidden("this token is read-only (GET and HEAD only)".into())
                .into_response()
        }
        Some(_) => next.run(req).await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Digest comparison finds each token's scope and nothing else.
    #[test]
    fn tokens_are_recognised_with_their_scope() {
        let mut c = Config::for_database("sqlite::memory:");
        assert!(!Tokens::from_config(&c).enabled());
        c.api_token = vec!["alpha".into(), "beta".into()];
        c.read_only_token = vec!["gamma".into()];
        let t = Tokens::from_config(&c);
        assert!(t.enabled());
        assert_eq!(t.scope_of("alpha"), Some(Scope::Full));
        assert_eq!(t.scope_of("beta"), Some(Scope::Full));
        assert_eq!(t.scope_of("gamma"), Some(Scope::ReadOnly));
        for wrong in ["", "alph", "alphaa", "Alpha", "gamma "] {
            assert_eq!(t.scope_of(wrong), None, "{wrong:?}");
        }
    }
}
