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
//!
//! Browsers cannot put a header on a link, a form or an `EventSource`, so
//! the dashboard's login form (`/ui/login`) checks a token and sets it as
//! the `HttpOnly`, `SameSite=Strict` cookie [`COOKIE`], which every
//! protected path accepts in place of the header (the header wins when
//! both are sent). A write authenticated by the cookie must also come from
//! the server's own origin (`Origin` or `Referer`), or it is 403.
//!
//! The rules live here; [`super::guard::require_token`] applies them to
//! every request.

use axum::http::header;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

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

/// Whether `path` needs a token (when tokens are configured): `/v1`, the
/// dashboard (all but its login page), and with `--metrics-auth` /
/// `--docs-auth` the metrics and the documentation.
pub fn protected(path: &str, config: &Config) -> bool {
    path == "/v1"
        || path.starts_with("/v1/")
        || (path == "/" || (path.starts_with("/ui/") && path != LOGIN_PATH))
        || (config.metrics_auth && path == "/metrics")
        || (config.docs_auth && (path.starts_with("/docs") || path == "/api/openapi.json"))
}

/// The dashboard's login form (always open).
pub const LOGIN_PATH: &str = "/ui/login";

/// The cookie the login form sets: the token itself, `HttpOnly`,
/// `SameSite=Strict`, for the whole site. Browsers' `EventSource` (and
/// plain links and forms) cannot send an `Authorization` header, so the
/// dashboard and `GET /v1/jobs/{id}/events` accept the token this way too.
pub const COOKIE: &str = "pilcod_token";

/// The value of cookie `name` among the request's `Cookie` headers.
pub fn cookie<'a>(headers: &'a axum::http::HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v.trim())
}

/// Whether a request's `Origin` (else `Referer`) is this server (its
/// `Host`), from its headers: a cookie-authenticated request that changes
/// anything must come from the dashboard's own pages (besides
/// `SameSite=Strict`, against cross-site request forgery).
pub fn same_origin_headers(h: &axum::http::HeaderMap) -> bool {
    let Some(host) = h.get(header::HOST).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let from = h
        .get(header::ORIGIN)
        .or_else(|| h.get(header::REFERER))
        .and_then(|v| v.to_str().ok());
    from.and_then(|o| o.split_once("://"))
        .map(|(_, rest)| rest.split('/').next().unwrap_or(""))
        .is_some_and(|authority| authority.eq_ignore_ascii_case(host))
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
