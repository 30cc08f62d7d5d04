//! The one error type of the HTTP edge. Status codes are decided in one
//! `match` ([`ApiError::status`]); the body is always
//! `{"error": {"code", "message"}}`; internal details are logged, never sent.

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::core::CoreError;
use crate::store::StoreError;

/// An error answer.
#[derive(Debug)]
pub enum ApiError {
    /// The body is not JSON, or not the JSON the endpoint takes (400).
    BadRequest {
        code: &'static str,
        message: String,
    },
    /// A named resource does not exist (404).
    NotFound {
        what: &'static str,
        id: String,
    },
    /// No valid bearer token (401, with `WWW-Authenticate`); or a read-only
    /// token on a writing route (403).
    Unauthorized(String),
    Forbidden(String),
    /// The route exists but not with this method (405; axum adds `Allow`).
    MethodNotAllowed,
    /// The request took longer than the configured timeout (408).
    Timeout,
    /// The request conflicts with the resource's state (409).
    Conflict(String),
    /// The body is larger than the configured limit (413).
    PayloadTooLarge(String),
    /// The body must be `application/json` (415).
    UnsupportedMediaType(String),
    /// Well-formed but invalid: wrong shapes, non-finite or out-of-range
    /// numbers, non-PSD covariances, limits exceeded (422).
    Invalid {
        code: &'static str,
        message: String,
    },
    /// Not ready to serve (503).
    Unavailable(String),
    /// Too many heavy computations or large uploads at once (503 with
    /// `Retry-After`, seconds).
    Busy {
        retry_after_secs: u64,
    },
    /// A fault of ours (500). Logged in full; the client sees a generic message.
    Internal(anyhow::Error),
}

/// The error body.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable machine-readable code, e.g. `invalid_shape`, `not_found`.
    #[schema(example = "invalid_shape")]
    pub code: String,
    /// What is wrong, naming the field.
    #[schema(example = "states[7]: has 3 values, dataset expects 2")]
    pub message: String,
}

impl ApiError {
    pub fn invalid(code: &'static str, message: impl Into<String>) -> Self {
        ApiError::Invalid {
            code,
            message: message.into(),
        }
    }

    pub fn bad_request(code: &'static str, message: impl Into<String>) -> Self {
        ApiError::BadRequest {
            code,
            message: message.into(),
        }
    }

    pub fn not_found(what: &'static str, id: impl ToString) -> Self {
        ApiError::NotFound {
            what,
            id: id.to_string(),
        }
    }

    pub fn internal(e: impl Into<anyhow::Error>) -> Self {
        ApiError::Internal(e.into())
    }

    /// The status code of each kind of error, in one place.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest { .. } => StatusCode::BAD_REQUEST,
            ApiError::NotFound { .. } => StatusCode::NOT_FOUND,
            ApiError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Timeout => StatusCode::REQUEST_TIMEOUT,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Unavailable(_) | ApiError::Busy { .. } => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn code_and_message(&self) -> (&'static str, String) {
        match self {
            ApiError::BadRequest { code, message } | ApiError::Invalid { code, message } => {
                (code, message.clone())
            }
            ApiError::NotFound { what, id } => ("not_found", format!("{what} {id} not found")),
            ApiError::Unauthorized(m) => ("unauthorized", m.clone()),
            ApiError::Forbidden(m) => ("forbidden", m.clone()),
            ApiError::MethodNotAllowed => (
                "method_not_allowed",
                "method not allowed on this route (see the Allow header)".to_string(),
            ),
            ApiError::Timeout => (
                "timeout",
                "the request took longer than the server's request timeout".to_string(),
            ),
            ApiError::Conflict(m) => ("conflict", m.clone()),
            ApiError::PayloadTooLarge(m) => ("payload_too_large", m.clone()),
            ApiError::UnsupportedMediaType(m) => ("unsupported_media_type", m.clone()),
            ApiError::Unavailable(m) => ("unavailable", m.clone()),
            ApiError::Busy { retry_after_secs } => (
                "busy",
                format!(
                    "the server is at capacity (heavy computations or large uploads at once); retry after {retry_after_secs} s"
                ),
            ),
            ApiError::Internal(_) => (
                "internal",
                "internal error; details are in the server log".to_string(),
            ),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let ApiError::Internal(e) = &self {
            tracing::error!(error = ?e, "internal error");
        }
        let status = self.status();
        let (code, message) = self.code_and_message();
        let body = ErrorBody {
            error: ErrorDetail {
                code: code.to_string(),
                message,
            },
        };
        let mut response = (status, Json(body)).into_response();
        let headers = response.headers_mut();
        match &self {
            ApiError::Unauthorized(_) => {
                headers.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"pilcod\""),
                );
            }
            ApiError::Busy { retry_after_secs } => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from(*retry_after_secs));
            }
            _ => {}
        }
        response
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { what, id } => ApiError::NotFound { what, id },
            StoreError::Conflict(m) => ApiError::Conflict(m),
            StoreError::CancelRequested(id) => {
                ApiError::Conflict(format!("job {id} was cancelled"))
            }
            other => ApiError::Internal(other.into()),
        }
    }
}

/// A core error from a user's request: 422 with the core's message.
pub fn core_invalid(field: &str, e: CoreError) -> ApiError {
    let code = match &e {
        CoreError::DimensionMismatch { .. } => "invalid_shape",
        CoreError::NonFinite { .. } => "non_finite",
        CoreError::NotPositiveDefinite { .. } => "not_psd",
        CoreError::NotEnoughData { .. } => "not_enough_data",
        _ => "invalid_spec",
    };
    ApiError::invalid(code, format!("{field}: {e}"))
}

pub type ApiResult<T> = Result<T, ApiError>;
