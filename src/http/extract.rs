//! Extractors that turn axum's rejections into [`ApiError`]s, so that a
//! malformed body or query gets the same error shape as everything else.

use axum::extract::rejection::{JsonRejection, QueryRejection};
use axum::extract::{FromRef, FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use serde::de::DeserializeOwned;
use uuid::Uuid;

use super::AppState;
use super::error::ApiError;

/// `Json<T>` with our error shape: 400 for syntax, 422 for a wrong type or
/// missing field (the message names the field), 413 for an oversized body,
/// 415 without `Content-Type: application/json`. Integral numbers are
/// integers ([`super::wire::integral_numbers`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiJson<T>(pub T);

impl<T, S> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
    AppState: FromRef<S>,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        if !json_content_type(req.headers()) {
            return Err(ApiError::UnsupportedMediaType(
                "Expected request with `Content-Type: application/json`".to_string(),
            ));
        }
        let limit = AppState::from_ref(state).config.max_body_bytes;
        let mut bytes = read_body(req, limit).await?;
        super::wire::integral_numbers(&mut bytes);
        match axum::Json::<T>::from_bytes(&bytes) {
            Ok(axum::Json(v)) => Ok(ApiJson(v)),
            Err(rejection) => Err(json_rejection(rejection, &bytes)),
        }
    }
}

/// `application/json` or `application/<anything>+json`, parameters allowed
/// (what axum's `Json` accepts).
fn json_content_type(headers: &HeaderMap) -> bool {
    let Some(v) = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    let essence = v
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    match essence.split_once('/') {
        Some((ty, sub)) => ty == "application" && (sub == "json" || sub.ends_with("+json")),
        None => false,
    }
}

/// Reads the whole body into one buffer sized by `Content-Length`, each
/// received chunk freed as it is copied in: a body costs its size once
/// (collecting chunks and then joining them costs it twice). 413 past
/// `limit`, 400 when the client stops sending.
async fn read_body(req: Request, limit: usize) -> Result<Vec<u8>, ApiError> {
    use http_body_util::BodyExt;
    let too_large = || {
        ApiError::PayloadTooLarge(format!(
            "request body too large: more than {limit} bytes (--max-body-bytes)"
        ))
    };
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    if declared.is_some_and(|n| n > limit) {
        return Err(too_large());
    }
    let mut buf = Vec::with_capacity(declared.unwrap_or(0));
    let mut body = req.into_body();
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| {
            ApiError::bad_request(
                "bad_request",
                format!("reading the request body failed: {e}"),
            )
        })?;
        if let Ok(chunk) = frame.into_data() {
            if buf.len() + chunk.len() > limit {
                return Err(too_large());
            }
            buf.extend_from_slice(&chunk);
        }
    }
    Ok(buf)
}

fn json_rejection(r: JsonRejection, body: &[u8]) -> ApiError {
    let text = r.body_text();
    match r.status() {
        StatusCode::PAYLOAD_TOO_LARGE => {
            ApiError::PayloadTooLarge(format!("request body too large: {text}"))
        }
        StatusCode::UNSUPPORTED_MEDIA_TYPE => ApiError::UnsupportedMediaType(text),
        StatusCode::UNPROCESSABLE_ENTITY => ApiError::invalid("invalid_field", text),
        _ => match r {
            // serde_json calls an array longer than its Rust type (a pair
            // of three) "trailing characters", a syntax error; the body is
            // JSON, only its shape is wrong.
            JsonRejection::JsonSyntaxError(_)
                if serde_json::from_slice::<serde::de::IgnoredAny>(body).is_ok() =>
            {
                ApiError::invalid("invalid_field", text)
            }
            JsonRejection::JsonSyntaxError(_) => ApiError::bad_request("malformed_json", text),
            _ => ApiError::bad_request("bad_request", text),
        },
    }
}

/// `Query<T>` with our error shape (400, naming the parameter).
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiQuery<T>(pub T);

impl<T, S> FromRequestParts<S> for ApiQuery<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        match axum::extract::Query::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Query(v)) => Ok(ApiQuery(v)),
            Err(r) => Err(query_rejection(r)),
        }
    }
}

fn query_rejection(r: QueryRejection) -> ApiError {
    ApiError::bad_request("invalid_query", r.body_text())
}

/// Parses a path id; an id that is not a UUID in its canonical hyphenated
/// form (the only form the API writes) cannot name anything, so it is a 404
/// like any unknown id.
pub fn parse_id(what: &'static str, raw: &str) -> Result<Uuid, ApiError> {
    canonical_uuid(raw).ok_or_else(|| ApiError::not_found(what, raw))
}

/// A UUID in the canonical hyphenated form `8-4-4-4-12` only (not braced,
/// `urn:uuid:` or unhyphenated, which `Uuid::parse_str` also takes).
pub fn canonical_uuid(raw: &str) -> Option<Uuid> {
    if raw.len() != 36 {
        return None;
    }
    Uuid::parse_str(raw).ok()
}

/// `deserialize_with` helpers for ids in request bodies: only the
/// canonical form (see [`canonical_uuid`]) deserializes.
pub mod ids {
    use serde::Deserialize;
    use serde::de::{Deserializer, Error};
    use uuid::Uuid;

    fn parse<E: Error>(s: &str) -> Result<Uuid, E> {
        super::canonical_uuid(s).ok_or_else(|| {
            E::custom(format!(
                "{s:?} is not an id (a UUID in the hyphenated form 8-4-4-4-12)"
            ))
        })
    }

    pub fn one<'de, D: Deserializer<'de>>(d: D) -> Result<Uuid, D::Error> {
        parse(&String::deserialize(d)?)
    }

    pub fn optional<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Uuid>, D::Error> {
        Option::<String>::deserialize(d)?
            .map(|s| parse(&s))
            .transpose()
    }

    pub fn optional_list<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<Uuid>>, D::Error> {
        Option::<Vec<String>>::deserialize(d)?
            .map(|v| v.iter().map(|s| parse(s)).collect())
            .transpose()
    }
}
