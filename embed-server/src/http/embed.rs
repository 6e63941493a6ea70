//! `POST /v1/embed`: the native embedding API, as JSON (images as base64 or
//! data URIs) or as `multipart/form-data` (raw image parts).

use axum::Json;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::options::{PoolingOptions, WithOptions};
use super::output::{
    EmbeddingValue, Encoding, OutputDtype, body_error, encode_item, json_content_type, read_json,
    respond,
};
use super::{ApiError, EmbeddingErrors, ErrorKind};
use crate::ServerState;
use crate::images::decode_base64_field;
use crate::service::{EmbeddingService, ItemInput};
use crate::state::MAX_ITEMS_PER_REQUEST;

/// One image, one prompt, or (promptable models) both.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EmbedItem {
    /// Echoed back in the response.
    pub id: Option<String>,
    /// Base64 or a data URI (`data:image/png;base64,...`).
    pub image: Option<String>,
    /// A prompt: for promptable models together with the image; for encoders
    /// with a text tower (CLIP, SigLIP) alone, to embed the text.
    pub prompt: Option<String>,
}

/// A `/v1/embed` JSON body, besides the pooling options.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EmbedRequest {
    #[schema(min_items = 1, max_items = 256)]
    pub items: Vec<EmbedItem>,
    #[serde(default)]
    pub encoding: Encoding,
    /// The element type of base64 vectors.
    #[serde(default)]
    pub dtype: OutputDtype,
}

/// The whole JSON body of `/v1/embed`.
pub type EmbedBody = WithOptions<EmbedRequest>;

/// The `multipart/form-data` form of a request: repeat `image` (a file part)
/// per item; `prompt` and `id` parts, when given, pair up with the images in
/// order; the options are text parts (`outputs` as a JSON array).
#[derive(ToSchema)]
#[allow(dead_code)] // Only describes the form for the OpenAPI document.
pub struct EmbedForm {
    #[schema(content_media_type = "application/octet-stream")]
    image: Vec<Vec<u8>>,
    prompt: Option<Vec<String>>,
    id: Option<Vec<String>>,
    encoding: Option<Encoding>,
    dtype: Option<OutputDtype>,
}

/// The whole multipart form of `/v1/embed`: [`EmbedForm`] and the options.
pub type EmbedFormBody = WithOptions<EmbedForm>;

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct EmbedData {
    pub id: Option<String>,
    /// The item's position in the request.
    pub index: usize,
    /// The vector (without `outputs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embedding: Option<EmbeddingValue>,
    /// One vector per entry of `outputs`, in order (with `outputs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embeddings: Option<Vec<EmbeddingValue>>,
    /// Positions pooled over (by the first output).
    pub n_tokens: usize,
    /// Positions pooled over by each output (with `outputs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_tokens_per_output: Option<Vec<usize>>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Usage {
    pub items: usize,
    /// Positions pooled over, from images.
    pub image_tokens: usize,
    /// Positions pooled over, from prompts (for promptable models: the image
    /// and prompt sequence, or the answer with `source=generated`).
    pub prompt_tokens: usize,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct EmbedResponse {
    pub model: String,
    pub revision: Option<String>,
    /// The requested layer, as given (the first output's with `outputs`).
    pub layer: i64,
    /// Length of every vector.
    pub hidden_size: usize,
    /// In item order.
    pub data: Vec<EmbedData>,
    pub usage: Usage,
}

/// The loaded model, or 503.
pub(super) fn service(state: &ServerState) -> Result<&EmbeddingService, ApiError> {
    state.service().map(|s| s.as_ref()).ok_or_else(|| {
        ApiError::new(
            ErrorKind::Unavailable,
            "no model is loaded: start embed-server with --model",
        )
    })
}

/// Checks the item count.
fn check_items(n: usize) -> Result<(), ApiError> {
    if n == 0 {
        return Err(ApiError::new(
            ErrorKind::InvalidRequest,
            "`items` must hold at least one item",
        )
        .with_param("items"));
    }
    if n > MAX_ITEMS_PER_REQUEST {
        return Err(ApiError::new(
            ErrorKind::PayloadTooLarge,
            format!("{n} items; at most {MAX_ITEMS_PER_REQUEST} per request"),
        )
        .with_param("items"));
    }
    Ok(())
}

impl EmbedRequest {
    /// Decodes the JSON images; every failure names its item.
    fn inputs(&mut self) -> Result<(Vec<ItemInput>, Vec<Option<String>>), ApiError> {
        check_items(self.items.len())?;
        let mut inputs = Vec::with_capacity(self.items.len());
        let mut ids = Vec::with_capacity(self.items.len());
        for (i, item) in self.items.iter_mut().enumerate() {
            let image = match &item.image {
                Some(field) => Some(decode_base64_field(field).map_err(|e| {
                    ApiError::new(ErrorKind::InvalidRequest, e.to_string())
                        .with_param(format!("items[{i}].image"))
                })?),
                None => None,
            };
            if image.is_none() && item.prompt.is_none() {
                return Err(ApiError::new(
                    ErrorKind::InvalidRequest,
                    format!("items[{i}] has neither an image nor a prompt"),
                )
                .with_param(format!("items[{i}]")));
            }
            inputs.push(ItemInput {
                image,
                prompt: item.prompt.take(),
            });
            ids.push(item.id.take());
        }
        Ok((inputs, ids))
    }
}

/// Reads a multipart form into the same request (items without images) plus
/// the raw image bytes.
async fn read_multipart(
    mut form: Multipart,
) -> Result<
    (
        WithOptions<EmbedRequest>,
        Vec<ItemInput>,
        Vec<Option<String>>,
    ),
    ApiError,
> {
    let bad = |m: String, param: &str| {
        ApiError::new(ErrorKind::InvalidRequest, m).with_param(param.to_string())
    };
    let mut images = Vec::new();
    let mut prompts = Vec::new();
    let mut ids = Vec::new();
    let mut options = serde_json::Map::new();
    while let Some(field) = form.next_field().await.map_err(|e| body_error(&e))? {
        let name = field.name().unwrap_or_default().to_string();
        match name.as_str() {
            "image" => images.push(field.bytes().await.map_err(|e| body_error(&e))?.to_vec()),
            name if name == "prompt"
                || name == "id"
                || name == "encoding"
                || name == "dtype"
                || PoolingOptions::FIELDS.contains(&name) =>
            {
                let text = field.text().await.map_err(|e| body_error(&e))?;
                match name {
                    "prompt" => prompts.push(text),
                    "id" => ids.push(text),
                    _ => {
                        // Numbers, booleans and `outputs` as JSON, anything
                        // else as a string.
                        let value = serde_json::from_str::<serde_json::Value>(&text)
                            .ok()
                            .filter(|v| v.is_number() || v.is_boolean() || name == "outputs")
                            .unwrap_or(serde_json::Value::String(text));
                        options.insert(name.to_string(), value);
                    }
                }
            }
            other => {
                return Err(bad(
                    format!(
                        "unknown form part `{other}`; expected image, prompt, id, encoding, dtype or an option ({})",
                        PoolingOptions::FIELDS.join(", ")
                    ),
                    other,
                ));
            }
        }
    }
    check_items(images.len().max(prompts.len()))?;
    if !images.is_empty() && !prompts.is_empty() && prompts.len() != images.len() {
        return Err(bad(
            format!(
                "{} prompt parts for {} image parts: give one per image or none",
                prompts.len(),
                images.len()
            ),
            "prompt",
        ));
    }
    let n = images.len().max(prompts.len());
    if !ids.is_empty() && ids.len() != n {
        return Err(bad(
            format!(
                "{} id parts for {n} items: give one per item or none",
                ids.len()
            ),
            "id",
        ));
    }
    options.insert("items".into(), serde_json::Value::Array(Vec::new()));
    let request = WithOptions::<EmbedRequest>::from_object(options)
        .map_err(|e| ApiError::new(ErrorKind::InvalidRequest, format!("invalid form: {e}")))?;
    let mut images = images.into_iter().map(Some);
    let mut prompts = prompts.into_iter().map(Some);
    let inputs = (0..n)
        .map(|_| ItemInput {
            image: images.next().flatten(),
            prompt: prompts.next().flatten(),
        })
        .collect();
    let mut ids = ids.into_iter().map(Some);
    let ids = (0..n).map(|_| ids.next().flatten()).collect();
    Ok((request, inputs, ids))
}

/// Embed images (and prompts) with the chosen layer, positions and pooling.
#[utoipa::path(
    post,
    path = "/v1/embed",
    tag = "embeddings",
    request_body(content(
        (EmbedBody = "application/json"),
        (EmbedFormBody = "multipart/form-data")
    )),
    responses(
        (status = 200, description = "One vector per item, in item order", body = EmbedResponse,
            headers(
                ("x-preprocess-time-ms" = String, description = "Decoding and preprocessing"),
                ("x-queue-time-ms" = String, description = "Waiting for the model"),
                ("x-inference-time-ms" = String, description = "The model's batch"),
                ("x-total-time-ms" = String, description = "The whole request"),
            )),
        EmbeddingErrors,
    ),
    security((), ("bearer" = []))
)]
pub async fn embed(State(state): State<ServerState>, request: Request) -> Response {
    let started = std::time::Instant::now();
    respond(embed_inner(&state, request).await, started)
}

async fn embed_inner(
    state: &ServerState,
    request: Request,
) -> Result<(Response, crate::service::Timings), ApiError> {
    let content_type = json_content_type(request.headers());
    let (request, inputs, ids) = if content_type.starts_with("multipart/form-data") {
        let form = Multipart::from_request(request, state)
            .await
            .map_err(|e| body_error(&e))?;
        read_multipart(form).await?
    } else {
        let mut parsed: WithOptions<EmbedRequest> = read_json(request, state).await?;
        let (inputs, ids) = parsed.request.inputs()?;
        (parsed, inputs, ids)
    };
    let service = service(state)?;
    let options = request.options.to_service()?;
    let output = service.embed(inputs, options).await?;
    let mut usage = Usage {
        items: output.items.len(),
        image_tokens: 0,
        prompt_tokens: 0,
    };
    let mut data = Vec::with_capacity(ids.len());
    for (index, (id, item)) in ids.into_iter().zip(output.items).enumerate() {
        let encoded = encode_item(
            item,
            request.options.listed(),
            request.request.encoding,
            request.request.dtype,
        )?;
        match encoded.tower {
            crate::models::Tower::Vision => usage.image_tokens += encoded.n_tokens,
            // OTTER's rows are one per text token.
            crate::models::Tower::Text
            | crate::models::Tower::Language
            | crate::models::Tower::TextAware => usage.prompt_tokens += encoded.n_tokens,
        }
        data.push(EmbedData {
            id,
            index,
            embedding: encoded.embedding,
            embeddings: encoded.embeddings,
            n_tokens: encoded.n_tokens,
            n_tokens_per_output: encoded.n_tokens_per_output,
        });
    }
    let response = EmbedResponse {
        model: service.model_name().to_string(),
        revision: service.revision().map(str::to_string),
        layer: first_layer(&request.options),
        hidden_size: output.hidden_size,
        data,
        usage,
    };
    Ok((Json(response).into_response(), output.timings))
}

/// The layer the response reports: the single output's, or the first of
/// `outputs`.
fn first_layer(options: &PoolingOptions) -> i64 {
    options
        .outputs
        .as_ref()
        .and_then(|o| o.first())
        .map_or(options.layer(), |o| o.layer)
}
