//! The one error envelope every failing response uses:
//! `{"error":{"message","type","param","code"}}` (OpenAI's shape).

use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::queue::QueueError;
use crate::service::ServiceError;

/// The kinds of failure, each with one HTTP status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    InvalidRequest,
    Unauthorized,
    NotFound,
    MethodNotAllowed,
    RequestTimeout,
    PayloadTooLarge,
    UriTooLong,
    Unprocessable,
    Overloaded,
    HeadersTooLarge,
    Unavailable,
    Timeout,
    Internal,
}

impl ErrorKind {
    pub const ALL: [ErrorKind; 13] = [
        Self::InvalidRequest,
        Self::Unauthorized,
        Self::NotFound,
        Self::MethodNotAllowed,
        Self::RequestTimeout,
        Self::PayloadTooLarge,
        Self::UriTooLong,
        Self::Unprocessable,
        Self::Overloaded,
        Self::HeadersTooLarge,
        Self::Unavailable,
        Self::Timeout,
        Self::Internal,
    ];

    pub fn status(self) -> StatusCode {
        match self {
            Self::InvalidRequest => StatusCode::BAD_REQUEST,
            Self::Unauthorized => StatusCode::UNAUTHORIZED,
            Self::NotFound => StatusCode::NOT_FOUND,
            Self::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            Self::RequestTimeout => StatusCode::REQUEST_TIMEOUT,
            Self::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            Self::UriTooLong => StatusCode::URI_TOO_LONG,
            Self::Unprocessable => StatusCode::UNPROCESSABLE_ENTITY,
            Self::Overloaded => StatusCode::TOO_MANY_REQUESTS,
            Self::HeadersTooLarge => StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            Self::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            Self::Timeout => StatusCode::GATEWAY_TIMEOUT,
            Self::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The envelope's `type`, also the label of the failure metric.
    pub fn name(self) -> &'static str {
        match self {
            Self::InvalidRequest => "invalid_request",
            Self::Unauthorized => "unauthorized",
            Self::NotFound => "not_found",
            Self::MethodNotAllowed => "method_not_allowed",
            Self::RequestTimeout => "request_timeout",
            Self::PayloadTooLarge => "payload_too_large",
            Self::UriTooLong => "uri_too_long",
            Self::Unprocessable => "unprocessable",
            Self::Overloaded => "overloaded",
            Self::HeadersTooLarge => "headers_too_large",
            Self::Unavailable => "unavailable",
            Self::Timeout => "timeout",
            Self::Internal => "internal",
        }
    }

    /// The kind a status code stands for (for responses built elsewhere).
    pub fn from_status(status: StatusCode) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.status() == status)
    }
}

/// What went wrong, and the request field at fault.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ApiError {
    pub message: String,
    #[serde(rename = "type")]
    pub kind: ErrorKind,
    /// The request field at fault, when there is one.
    pub param: Option<String>,
    pub code: u16,
}

impl ApiError {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            message: message.into(),
            kind,
            param: None,
            code: kind.status().as_u16(),
        }
    }

    pub fn with_param(mut self, param: impl Into<String>) -> Self {
        self.param = Some(param.into());
        self
    }
}

/// The failures an embedding route can answer, for the OpenAPI document
/// (each has the envelope as its body).
#[derive(utoipa::IntoResponses)]
pub enum EmbeddingErrors {
    /// Malformed request or image
    #[response(status = 400)]
    BadRequest(ErrorEnvelope),
    /// Missing or wrong API key
    #[response(status = 401)]
    Unauthorized(ErrorEnvelope),
    /// Another model was asked for (`/v1/embeddings`)
    #[response(status = 404)]
    NotFound(ErrorEnvelope),
    /// The body did not arrive within `--client-timeout-secs`
    #[response(status = 408)]
    RequestTimeout(ErrorEnvelope),
    /// Body, image or item count over a limit (`GET /info` lists them)
    #[response(status = 413)]
    PayloadTooLarge(ErrorEnvelope),
    /// An option this model cannot serve
    #[response(status = 422)]
    Unprocessable(ErrorEnvelope),
    /// At capacity; retry after `Retry-After` seconds
    #[response(status = 429, headers(("retry-after" = String, description = "Seconds to wait")))]
    Overloaded(ErrorEnvelope),
    /// The model failed
    #[response(status = 500)]
    Internal(ErrorEnvelope),
    /// No model loaded, or shutting down
    #[response(status = 503)]
    Unavailable(ErrorEnvelope),
    /// The request's deadline passed
    #[response(status = 504)]
    Timeout(ErrorEnvelope),
}

/// Every failing response's body.
#[derive(Serialize, ToSchema)]
pub struct ErrorEnvelope {
    pub error: ApiError,
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> Self {
        match e {
            ServiceError::Invalid { param, message } => Self {
                param,
                ..Self::new(ErrorKind::InvalidRequest, message)
            },
            ServiceError::TooLarge { param, message } => Self {
                param,
                ..Self::new(ErrorKind::PayloadTooLarge, message)
            },
            ServiceError::Unprocessable { param, message } => Self {
                param,
                ..Self::new(ErrorKind::Unprocessable, message)
            },
            ServiceError::Model(message) => {
                // The whole error (with a backtrace when RUST_BACKTRACE is set)
                // goes to the log; the client gets its first line.
                tracing::error!(error = %message, "the model failed on a request");
                let first = message.lines().next().unwrap_or("internal error");
                let first: String = first.chars().take(300).collect();
                Self::new(
                    ErrorKind::Internal,
                    format!("the model failed: {first} (details in the server log)"),
                )
            }
            ServiceError::Queue(QueueError::Full { .. }) => {
                Self::new(ErrorKind::Overloaded, e.to_string())
            }
            ServiceError::Queue(QueueError::NeverFits { .. }) => {
                Self::new(ErrorKind::PayloadTooLarge, e.to_string()).with_param("items")
            }
            ServiceError::Queue(QueueError::TooCostly { .. }) => {
                Self::new(ErrorKind::PayloadTooLarge, e.to_string())
            }
            ServiceError::Queue(QueueError::DeadlineExceeded) | ServiceError::Timeout => {
                Self::new(ErrorKind::Timeout, e.to_string())
            }
            ServiceError::Queue(QueueError::ShuttingDown) => {
                Self::new(ErrorKind::Unavailable, e.to_string())
            }
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.kind.status();
        let overloaded = self.kind == ErrorKind::Overloaded;
        let mut response = (status, Json(ErrorEnvelope { error: self })).into_response();
        if overloaded {
            // Capacity frees as soon as the running batch finishes.
            response.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from_static("1"),
            );
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn internal_errors_send_one_line_and_keep_the_rest_for_the_log() {
        let detail = "index-select invalid index 4096\nStack backtrace:\n   0: candle_core::error::Error::bt\n   1: main";
        let e = ApiError::from(ServiceError::Model(detail.into()));
        assert_eq!(e.kind, ErrorKind::Internal);
        assert_eq!(
            e.message,
            "the model failed: index-select invalid index 4096 (details in the server log)"
        );
        let long = ApiError::from(ServiceError::Model("x".repeat(5000)));
        assert!(long.message.len() < 400, "{}", long.message.len());
    }

    #[test]
    fn requests_that_can_never_fit_are_413_naming_items() {
        let e = ApiError::from(ServiceError::Queue(QueueError::NeverFits {
            items: 9,
            capacity: 4,
        }));
        assert_eq!(e.kind.status(), StatusCode::PAYLOAD_TOO_LARGE);
        assert_eq!(e.param.as_deref(), Some("items"));
        assert!(e.message.contains("--max-queued-items"), "{}", e.message);
    }
}
