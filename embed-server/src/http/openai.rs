//! `POST /v1/embeddings` and `GET /v1/models`: the OpenAI/vLLM-style API, so
//! OpenAI clients work unchanged.
//!
//! `input` (a string or list of strings; each an image data URI or a text)
//! gives one item per entry; `messages` (a vLLM-style chat with `image_url`
//! and `text` parts) gives one item: its image with its text as the prompt.
//! Our pooling options (`layer`, `source`, `reduce`, `normalize`, or several
//! representations as `outputs`) may be added to the body (`extra_body` in
//! the OpenAI Python client).

use axum::Json;
use axum::extract::{Request, State};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::embed::service;
use super::options::WithOptions;
use super::output::{EmbeddingValue, Encoding, OutputDtype, encode_item, read_json, respond};
use super::{ApiError, EmbeddingErrors, ErrorEnvelope, ErrorKind};
use crate::ServerState;
use crate::images::decode_base64_field;
use crate::service::{ItemInput, Timings};
use crate::state::MAX_ITEMS_PER_REQUEST;

/// A string or a list of strings.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum Input {
    One(String),
    Many(Vec<String>),
}

/// A chat message's content: plain text or typed parts.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum MessageContent {
    Text(String),
    Parts(Vec<ContentPart>),
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ContentPart {
    Text { text: String },
    ImageUrl { image_url: ImageUrl },
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct ImageUrl {
    /// A data URI (`data:image/png;base64,...`); remote URLs are not fetched.
    pub url: String,
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct ChatMessage {
    pub role: String,
    pub content: MessageContent,
}

/// OpenAI's `encoding_format`: base64 is little-endian f32.
#[derive(Debug, Clone, Copy, Default, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum EncodingFormat {
    #[default]
    Float,
    Base64,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EmbeddingsRequest {
    /// The served model's name; any other is refused with 404.
    pub model: Option<String>,
    pub input: Option<Input>,
    pub messages: Option<Vec<ChatMessage>>,
    #[serde(default)]
    pub encoding_format: EncodingFormat,
    /// Must equal the model's width when given (no truncation).
    pub dimensions: Option<usize>,
    /// The end user, for the logs.
    pub user: Option<String>,
}

/// The whole JSON body of `/v1/embeddings`.
pub type EmbeddingsBody = WithOptions<EmbeddingsRequest>;

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct EmbeddingObject {
    /// Always `embedding`.
    pub object: String,
    pub index: usize,
    /// The vector (without `outputs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embedding: Option<EmbeddingValue>,
    /// One vector per entry of `outputs`, in order (with `outputs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embeddings: Option<Vec<EmbeddingValue>>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct EmbeddingsUsage {
    pub prompt_tokens: usize,
    pub total_tokens: usize,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct EmbeddingsResponse {
    /// Always `list`.
    pub object: String,
    pub data: Vec<EmbeddingObject>,
    pub model: String,
    pub usage: EmbeddingsUsage,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ModelCard {
    pub id: String,
    /// Always `model`.
    pub object: String,
    pub created: u64,
    pub owned_by: String,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ModelList {
    /// Always `list`.
    pub object: String,
    pub data: Vec<ModelCard>,
}

fn invalid(message: impl Into<String>, param: &str) -> ApiError {
    ApiError::new(ErrorKind::InvalidRequest, message).with_param(param.to_string())
}

/// One entry of `input`: a data URI is an image, anything else a prompt.
fn input_item(i: usize, entry: String) -> Result<ItemInput, ApiError> {
    if entry.trim_start().starts_with("data:") {
        let bytes = decode_base64_field(&entry)
            .map_err(|e| invalid(e.to_string(), &format!("input[{i}]")))?;
        Ok(ItemInput {
            image: Some(bytes),
            prompt: None,
        })
    } else {
        Ok(ItemInput {
            image: None,
            prompt: Some(entry),
        })
    }
}

/// The one item of a chat: its image and its text parts joined by newlines.
fn chat_item(messages: Vec<ChatMessage>) -> Result<ItemInput, ApiError> {
    let mut image = None;
    let mut texts = Vec::new();
    for (m, message) in messages.into_iter().enumerate() {
        if !["system", "user", "assistant"].contains(&message.role.as_str()) {
            return Err(invalid(
                format!(
                    "role `{}`: expected system, user or assistant",
                    message.role
                ),
                &format!("messages[{m}].role"),
            ));
        }
        let parts = match message.content {
            MessageContent::Text(text) => vec![ContentPart::Text { text }],
            MessageContent::Parts(parts) => parts,
        };
        for (p, part) in parts.into_iter().enumerate() {
            match part {
                ContentPart::Text { text } => texts.push(text),
                ContentPart::ImageUrl { image_url } => {
                    let param = format!("messages[{m}].content[{p}].image_url.url");
                    if image.is_some() {
                        return Err(ApiError::new(
                            ErrorKind::Unprocessable,
                            "one image per request in `messages`; send several requests or use /v1/embed",
                        )
                        .with_param(param));
                    }
                    if !image_url.url.trim_start().starts_with("data:") {
                        return Err(invalid(
                            "image_url must be a data URI (data:image/png;base64,...); the server fetches nothing",
                            &param,
                        ));
                    }
                    image = Some(
                        decode_base64_field(&image_url.url)
                            .map_err(|e| invalid(e.to_string(), &param))?,
                    );
                }
            }
        }
    }
    let prompt = (!texts.is_empty()).then(|| texts.join("\n"));
    if image.is_none() && prompt.is_none() {
        return Err(invalid("`messages` hold no image and no text", "messages"));
    }
    Ok(ItemInput { image, prompt })
}

impl EmbeddingsRequest {
    fn items(&mut self) -> Result<Vec<ItemInput>, ApiError> {
        let input = match self.input.take() {
            None => Vec::new(),
            Some(Input::One(s)) if s.is_empty() => Vec::new(),
            Some(Input::One(s)) => vec![s],
            Some(Input::Many(v)) => v,
        };
        let items = match (self.messages.take(), input.is_empty()) {
            (Some(_), false) => {
                return Err(invalid(
                    "give `input` or `messages`, not both (an empty `input` is allowed with `messages`)",
                    "input",
                ));
            }
            (Some(messages), true) => vec![chat_item(messages)?],
            (None, true) => {
                return Err(invalid(
                    "`input` or `messages` is required and must not be empty",
                    "input",
                ));
            }
            (None, false) => {
                if input.len() > MAX_ITEMS_PER_REQUEST {
                    return Err(ApiError::new(
                        ErrorKind::PayloadTooLarge,
                        format!(
                            "{} inputs; at most {MAX_ITEMS_PER_REQUEST} per request",
                            input.len()
                        ),
                    )
                    .with_param("input"));
                }
                input
                    .into_iter()
                    .enumerate()
                    .map(|(i, e)| input_item(i, e))
                    .collect::<Result<_, _>>()?
            }
        };
        Ok(items)
    }
}

/// OpenAI/vLLM-compatible embeddings.
#[utoipa::path(
    post,
    path = "/v1/embeddings",
    tag = "openai",
    request_body(content = EmbeddingsBody, content_type = "application/json"),
    responses(
        (status = 200, description = "One vector per input, or one for `messages`", body = EmbeddingsResponse),
        EmbeddingErrors,
    ),
    security((), ("bearer" = []))
)]
pub async fn embeddings(State(state): State<ServerState>, request: Request) -> Response {
    let started = std::time::Instant::now();
    respond(embeddings_inner(&state, request).await, started)
}

async fn embeddings_inner(
    state: &ServerState,
    request: Request,
) -> Result<(Response, Timings), ApiError> {
    let WithOptions {
        mut request,
        options: pooling,
    } = read_json::<WithOptions<EmbeddingsRequest>>(request, state).await?;
    let service = service(state)?;
    if let Some(model) = &request.model
        && model != service.model_name()
    {
        return Err(ApiError::new(
            ErrorKind::NotFound,
            format!(
                "model `{model}` is not served here; this server serves `{}`",
                service.model_name()
            ),
        )
        .with_param("model"));
    }
    if let Some(user) = &request.user {
        tracing::debug!(user, "embeddings request");
    }
    let items = request.items()?;
    let mut options = pooling.to_service()?;
    options.dimensions = request.dimensions;
    let output = service.embed(items, options).await?;
    let encoding = match request.encoding_format {
        EncodingFormat::Float => Encoding::Float,
        EncodingFormat::Base64 => Encoding::Base64,
    };
    let mut tokens = 0;
    let data = output
        .items
        .into_iter()
        .enumerate()
        .map(|(index, item)| {
            let encoded = encode_item(item, pooling.listed(), encoding, OutputDtype::F32)?;
            tokens += encoded.n_tokens;
            Ok(EmbeddingObject {
                object: "embedding".into(),
                index,
                embedding: encoded.embedding,
                embeddings: encoded.embeddings,
            })
        })
        .collect::<Result<_, ApiError>>()?;
    let response = EmbeddingsResponse {
        object: "list".into(),
        data,
        model: service.model_name().to_string(),
        usage: EmbeddingsUsage {
            prompt_tokens: tokens,
            total_tokens: tokens,
        },
    };
    Ok((Json(response).into_response(), output.timings))
}

/// The served model, as OpenAI's model list.
#[utoipa::path(
    get,
    path = "/v1/models",
    tag = "openai",
    responses(
        (status = 200, description = "The served model (empty without one)", body = ModelList),
        (status = 401, description = "Missing or wrong API key", body = ErrorEnvelope),
    ),
    security((), ("bearer" = []))
)]
pub async fn models(State(state): State<ServerState>) -> Json<ModelList> {
    let data = state
        .service()
        .map(|s| ModelCard {
            id: s.model_name().to_string(),
            object: "model".into(),
            created: 0,
            owned_by: "embed-server".into(),
        })
        .into_iter()
        .collect();
    Json(ModelList {
        object: "list".into(),
        data,
    })
}
