//! What the embedding routes share: reading JSON bodies with enveloped
//! errors, encoding vectors, and the timing headers.

use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{ApiError, ErrorKind};
use crate::ServerState;
use crate::models::Tower;
use crate::service::{Embedding, Timings};

/// How vectors are written in the response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// JSON numbers.
    #[default]
    Float,
    /// Little-endian bytes of `dtype`, base64-encoded.
    Base64,
}

/// Element type of base64-encoded vectors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum OutputDtype {
    #[default]
    F32,
    F16,
}

/// A vector as JSON numbers or as base64 bytes.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum EmbeddingValue {
    Float(Vec<f32>),
    Base64(String),
}

/// Writes a vector in the requested form; values beyond f16's range are
/// refused rather than sent as infinities.
pub fn encode(
    vector: Vec<f32>,
    encoding: Encoding,
    dtype: OutputDtype,
) -> Result<EmbeddingValue, ApiError> {
    let b64 = |bytes: Vec<u8>| base64::engine::general_purpose::STANDARD.encode(bytes);
    Ok(match (encoding, dtype) {
        (Encoding::Float, _) => EmbeddingValue::Float(vector),
        (Encoding::Base64, OutputDtype::F32) => {
            EmbeddingValue::Base64(b64(vector.iter().flat_map(|v| v.to_le_bytes()).collect()))
        }
        (Encoding::Base64, OutputDtype::F16) => {
            let halves: Vec<half::f16> = vector.iter().map(|v| half::f16::from_f32(*v)).collect();
            if halves.iter().any(|h| !h.is_finite()) {
                return Err(ApiError::new(
                    ErrorKind::Unprocessable,
                    "the vector has values beyond f16's range (65504): use dtype f32 or normalize",
                )
                .with_param("dtype"));
            }
            EmbeddingValue::Base64(b64(halves.iter().flat_map(|h| h.to_le_bytes()).collect()))
        }
    })
}

/// One item's vectors as a response writes them.
pub struct EncodedItem {
    /// The single output's vector (without `outputs`).
    pub embedding: Option<EmbeddingValue>,
    /// Every output's vector (with `outputs`).
    pub embeddings: Option<Vec<EmbeddingValue>>,
    /// Positions pooled over by the first output.
    pub n_tokens: usize,
    pub n_tokens_per_output: Option<Vec<usize>>,
    pub tower: Tower,
}

/// Encodes one item's embeddings: one vector, or a list when the request
/// gave `outputs` (`listed`).
pub fn encode_item(
    item: Vec<Embedding>,
    listed: bool,
    encoding: Encoding,
    dtype: OutputDtype,
) -> Result<EncodedItem, ApiError> {
    let first = item
        .first()
        .ok_or_else(|| ApiError::new(ErrorKind::Internal, "an item came back without vectors"))?;
    let (n_tokens, tower) = (first.n_tokens, first.tower);
    let counts: Vec<usize> = item.iter().map(|e| e.n_tokens).collect();
    let mut vectors = item
        .into_iter()
        .map(|e| encode(e.vector, encoding, dtype))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(if listed {
        EncodedItem {
            embedding: None,
            embeddings: Some(vectors),
            n_tokens,
            n_tokens_per_output: Some(counts),
            tower,
        }
    } else {
        EncodedItem {
            embedding: vectors.pop(),
            embeddings: None,
            n_tokens,
            n_tokens_per_output: None,
            tower,
        }
    })
}

/// The request's media type, lower-cased, without parameters.
pub fn json_content_type(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// axum's rejections of a body that could not be read.
pub trait BodyRejection: std::error::Error + 'static {
    fn status(&self) -> StatusCode;
    fn body_text(&self) -> String;
}

macro_rules! body_rejection {
    ($($t:ty),*) => {$(
        impl BodyRejection for $t {
            fn status(&self) -> StatusCode {
                <$t>::status(self)
            }
            fn body_text(&self) -> String {
                <$t>::body_text(self)
            }
        }
    )*};
}
body_rejection!(
    axum::extract::rejection::BytesRejection,
    axum::extract::multipart::MultipartRejection,
    axum::extract::multipart::MultipartError
);

/// The request body did not arrive in time.
#[derive(Debug, thiserror::Error)]
#[error(
    "the request body did not arrive within {0:?}; send it faster or raise --client-timeout-secs"
)]
pub struct BodyTimedOut(pub Duration);

/// A body that could not be read: 408 when it arrived too slowly
/// ([`BodyTimedOut`]), 413 when over the limit, 400 otherwise.
pub fn body_error(e: &impl BodyRejection) -> ApiError {
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(err) = source {
        if let Some(late) = err.downcast_ref::<BodyTimedOut>() {
            return ApiError::new(ErrorKind::RequestTimeout, late.to_string());
        }
        source = err.source();
    }
    let kind = if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ErrorKind::PayloadTooLarge
    } else {
        ErrorKind::InvalidRequest
    };
    ApiError::new(kind, format!("could not read the body: {}", e.body_text()))
}

/// Reads a JSON body (Content-Type `application/json`) into `T`.
pub async fn read_json<T: DeserializeOwned>(
    request: Request,
    state: &ServerState,
) -> Result<T, ApiError> {
    let content_type = json_content_type(request.headers());
    if !content_type.starts_with("application/json") {
        return Err(ApiError::new(
            ErrorKind::InvalidRequest,
            format!(
                "Content-Type must be application/json (or multipart/form-data on /v1/embed), got `{content_type}`"
            ),
        )
        .with_param("Content-Type"));
    }
    let body = Bytes::from_request(request, state)
        .await
        .map_err(|e| body_error(&e))?;
    serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            ErrorKind::InvalidRequest,
            format!("invalid request body: {e}"),
        )
    })
}

fn millis(d: std::time::Duration) -> Option<HeaderValue> {
    HeaderValue::from_str(&format!("{:.3}", d.as_secs_f64() * 1e3)).ok()
}

/// The response of an embedding route: on success, with where the time went.
pub fn respond(
    result: Result<(Response, Timings), ApiError>,
    started: std::time::Instant,
) -> Response {
    let (mut response, timings) = match result {
        Ok(ok) => ok,
        Err(e) => return e.into_response(),
    };
    let headers = response.headers_mut();
    for (name, d) in [
        ("x-preprocess-time-ms", timings.preprocess),
        ("x-queue-time-ms", timings.queue),
        ("x-inference-time-ms", timings.inference),
        ("x-total-time-ms", started.elapsed()),
    ] {
        if let Some(v) = millis(d) {
            headers.insert(name, v);
        }
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_vectors_are_little_endian_of_the_dtype() {
        let v = vec![1.0f32, -2.5];
        let Ok(EmbeddingValue::Base64(s)) = encode(v.clone(), Encoding::Base64, OutputDtype::F32)
        else {
            panic!("expected base64");
        };
        let bytes = base64::engine::general_purpose::STANDARD.decode(s).unwrap();
        let back: Vec<f32> = bytes
            .chunks(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        assert_eq!(back, v);
        let Ok(EmbeddingValue::Base64(s)) = encode(v, Encoding::Base64, OutputDtype::F16) else {
            panic!("expected base64");
        };
        let bytes = base64::engine::general_purpose::STANDARD.decode(s).unwrap();
        assert_eq!(bytes.len(), 4);
        assert_eq!(
            half::f16::from_le_bytes([bytes[2], bytes[3]]).to_f32(),
            -2.5
        );
    }
}
