//! `POST /v1/embed`: the native embedding API.
//!
//! Body: `{"items":[{"id","image","prompt"}], "layer":-2, "source":"prompt",
//! "reduce":"mean", "normalize":false, "encoding":"float"|"base64",
//! "dtype":"f32"|"f16"}` with images as base64 or data URIs. The response's
//! `data` is in item order.

use std::time::Instant;

use axum::Json;
use axum::body::Bytes;
use axum::extract::State;
use axum::extract::rejection::BytesRejection;
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use serde::{Deserialize, Serialize};

use super::{ApiError, ErrorKind};
use crate::ServerState;
use crate::images::decode_base64_field;
use crate::pooling::{Reduce, layer_index};
use crate::queue::QueueError;
use crate::service::{PoolOptions, ServiceError};

/// Most items one request may carry.
pub const MAX_ITEMS_PER_REQUEST: usize = 256;

fn default_layer() -> i64 {
    -2
}

/// Which positions are pooled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// The positions of the prompt forward pass (image and prompt tokens).
    #[default]
    Prompt,
    /// The positions of a greedy answer (generative models only).
    Generated,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    #[default]
    Float,
    /// Little-endian bytes of `dtype`, base64-encoded.
    Base64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputDtype {
    #[default]
    F32,
    F16,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmbedItem {
    pub id: Option<String>,
    pub image: String,
    pub prompt: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmbedRequest {
    pub items: Vec<EmbedItem>,
    #[serde(default = "default_layer")]
    pub layer: i64,
    #[serde(default)]
    pub source: Source,
    #[serde(default)]
    pub reduce: Reduce,
    pub max_new_tokens: Option<usize>,
    #[serde(default)]
    pub normalize: bool,
    #[serde(default)]
    pub encoding: Encoding,
    #[serde(default)]
    pub dtype: OutputDtype,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum EmbeddingValue {
    Float(Vec<f32>),
    Base64(String),
}

#[derive(Debug, Serialize, Deserialize)]
pub struct EmbedData {
    pub id: Option<String>,
    pub index: usize,
    pub embedding: EmbeddingValue,
    pub n_tokens: usize,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct Usage {
    pub items: usize,
    pub image_tokens: usize,
    pub prompt_tokens: usize,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct EmbedResponse {
    pub model: String,
    pub revision: Option<String>,
    /// The requested layer, as given.
    pub layer: i64,
    pub hidden_size: usize,
    pub data: Vec<EmbedData>,
    pub usage: Usage,
}

/// Parses and validates the body; every failure names the field.
fn parse(
    headers: &HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<EmbedRequest, ApiError> {
    let body = body.map_err(|e| {
        let kind = if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
            ErrorKind::PayloadTooLarge
        } else {
            ErrorKind::InvalidRequest
        };
        ApiError::new(kind, format!("could not read the body: {e}"))
    })?;
    let content_type = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !content_type.starts_with("application/json") {
        return Err(ApiError::new(
            ErrorKind::InvalidRequest,
            format!("Content-Type must be application/json, got `{content_type}`"),
        )
        .with_param("Content-Type"));
    }
    let request: EmbedRequest = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            ErrorKind::InvalidRequest,
            format!("invalid request body: {e}"),
        )
    })?;
    if request.items.is_empty() {
        return Err(ApiError::new(
            ErrorKind::InvalidRequest,
            "`items` must hold at least one item",
        )
        .with_param("items"));
    }
    if request.items.len() > MAX_ITEMS_PER_REQUEST {
        return Err(ApiError::new(
            ErrorKind::PayloadTooLarge,
            format!(
                "{} items; at most {MAX_ITEMS_PER_REQUEST} per request",
                request.items.len()
            ),
        )
        .with_param("items"));
    }
    Ok(request)
}

fn service_error(e: ServiceError) -> ApiError {
    match e {
        ServiceError::Image(message) => {
            ApiError::new(ErrorKind::InvalidRequest, message).with_param("items")
        }
        ServiceError::Model(message) => ApiError::new(ErrorKind::Internal, message),
        ServiceError::Queue(QueueError::Full { .. }) => {
            ApiError::new(ErrorKind::Overloaded, e.to_string())
        }
        ServiceError::Queue(QueueError::DeadlineExceeded) | ServiceError::Timeout => {
            ApiError::new(ErrorKind::Timeout, e.to_string())
        }
        ServiceError::Queue(QueueError::ShuttingDown) => {
            ApiError::new(ErrorKind::Unavailable, e.to_string())
        }
    }
}

fn encode(vector: Vec<f32>, encoding: Encoding, dtype: OutputDtype) -> EmbeddingValue {
    match (encoding, dtype) {
        (Encoding::Float, _) => EmbeddingValue::Float(vector),
        (Encoding::Base64, OutputDtype::F32) => {
            let bytes: Vec<u8> = vector.iter().flat_map(|v| v.to_le_bytes()).collect();
            EmbeddingValue::Base64(base64::engine::general_purpose::STANDARD.encode(bytes))
        }
        (Encoding::Base64, OutputDtype::F16) => {
            let bytes: Vec<u8> = vector
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect();
            EmbeddingValue::Base64(base64::engine::general_purpose::STANDARD.encode(bytes))
        }
    }
}

pub async fn embed(
    State(state): State<ServerState>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let started = Instant::now();
    let request = parse(&headers, body)?;
    let service = state.service().ok_or_else(|| {
        ApiError::new(
            ErrorKind::Unavailable,
            "no model is loaded: start embed-server with --model",
        )
    })?;
    let info = service.info();
    if request.source == Source::Generated && !info.can_generate {
        return Err(ApiError::new(
            ErrorKind::Unprocessable,
            format!(
                "source=generated needs a generative model; `{}` is an encoder: use source=prompt",
                info.model_type
            ),
        )
        .with_param("source"));
    }
    if request.max_new_tokens.is_some() && request.source != Source::Generated {
        return Err(ApiError::new(
            ErrorKind::Unprocessable,
            "max_new_tokens only applies to source=generated",
        )
        .with_param("max_new_tokens"));
    }
    if let Some(i) = request.items.iter().position(|item| item.prompt.is_some()) {
        return Err(ApiError::new(
            ErrorKind::Unprocessable,
            format!(
                "`{}` is not promptable (an image encoder); omit the prompt",
                info.model_type
            ),
        )
        .with_param(format!("items[{i}].prompt")));
    }
    let layer = layer_index(request.layer, info.num_hidden_states)
        .map_err(|e| ApiError::new(ErrorKind::Unprocessable, e.to_string()).with_param("layer"))?;
    let options = PoolOptions {
        layer,
        reduce: request.reduce,
        normalize: request.normalize,
    };
    let mut images = Vec::with_capacity(request.items.len());
    for (i, item) in request.items.iter().enumerate() {
        images.push(decode_base64_field(&item.image).map_err(|e| {
            ApiError::new(ErrorKind::InvalidRequest, e.to_string())
                .with_param(format!("items[{i}].image"))
        })?);
    }
    let embeddings = service
        .embed(images, options)
        .await
        .map_err(service_error)?;
    let image_tokens = embeddings.iter().map(|e| e.n_tokens).sum();
    let data = request
        .items
        .into_iter()
        .zip(embeddings)
        .enumerate()
        .map(|(index, (item, e))| EmbedData {
            id: item.id,
            index,
            embedding: encode(e.vector, request.encoding, request.dtype),
            n_tokens: e.n_tokens,
        })
        .collect::<Vec<_>>();
    let response = EmbedResponse {
        model: service.model_name().to_string(),
        revision: None,
        layer: request.layer,
        hidden_size: info.hidden_size,
        usage: Usage {
            items: data.len(),
            image_tokens,
            prompt_tokens: 0,
        },
        data,
    };
    let mut http = Json(response).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("{:.3}", started.elapsed().as_secs_f64() * 1e3)) {
        http.headers_mut().insert("x-total-time-ms", v);
    }
    Ok(http)
}
