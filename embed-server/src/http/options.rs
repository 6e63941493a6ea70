//! The pooling options, defined once for every embedding route (JSON
//! fields of `/v1/embed` and `/v1/embeddings`, multipart text parts): which
//! hidden state, positions and pooling, as one representation (`layer`,
//! `source`, `reduce`, `normalize`) or several (`outputs`).
//!
//! serde cannot combine `flatten` with `deny_unknown_fields`, so a route's
//! body is split by key instead ([`WithOptions`]): the option keys go to
//! [`PoolingOptions`], the rest to the route's own struct, and both refuse
//! unknown fields.

use serde::de::{DeserializeOwned, Error as _};
use serde::{Deserialize, Deserializer};
use utoipa::ToSchema;
use utoipa::openapi::RefOr;
use utoipa::openapi::schema::Schema;

use super::{ApiError, ErrorKind};
use crate::pooling::{Reduce, Source};
pub use crate::service::DEFAULT_LAYER;
use crate::service::{EmbedOptions, OutputSpec};

/// How each item's vectors are made.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoolingOptions {
    /// Index into the `hidden_states` tuple (0 = embeddings, negative from
    /// the end); default -2.
    #[schema(default = -2)]
    pub layer: Option<i64>,
    pub source: Option<Source>,
    pub reduce: Option<Reduce>,
    /// L2-normalise each vector.
    pub normalize: Option<bool>,
    /// Most answer tokens for `source=generated` (greedy, stops after EOS);
    /// default 32, at most the server's `--max-new-tokens-limit`.
    #[schema(minimum = 1, default = 32)]
    pub max_new_tokens: Option<usize>,
    /// Several representations of every item from one forward (and one
    /// generation for the `generated` ones), instead of `layer`, `source`,
    /// `reduce` and `normalize`: the response then gives
    /// `data[i].embeddings[j]` for `outputs[j]`.
    #[schema(min_items = 1, max_items = 32)]
    pub outputs: Option<Vec<OutputSpec>>,
}

impl PoolingOptions {
    /// The JSON keys that belong to the options.
    pub const FIELDS: [&'static str; 6] = [
        "layer",
        "source",
        "reduce",
        "normalize",
        "max_new_tokens",
        "outputs",
    ];

    /// Whether the response lists several vectors per item.
    pub fn listed(&self) -> bool {
        self.outputs.is_some()
    }

    /// The layer the single-output form names (for the response).
    pub fn layer(&self) -> i64 {
        self.layer.unwrap_or(DEFAULT_LAYER)
    }

    /// The service's form; `outputs` together with a single-output field is
    /// refused, since one would silently win (the service checks the rest,
    /// their count included).
    pub fn to_service(&self) -> Result<EmbedOptions, ApiError> {
        let Some(outputs) = &self.outputs else {
            return Ok(EmbedOptions::single(
                OutputSpec {
                    layer: self.layer(),
                    source: self.source.unwrap_or_default(),
                    reduce: self.reduce.unwrap_or_default(),
                    normalize: self.normalize.unwrap_or(false),
                },
                self.max_new_tokens,
            ));
        };
        let single = [
            ("layer", self.layer.is_some()),
            ("source", self.source.is_some()),
            ("reduce", self.reduce.is_some()),
            ("normalize", self.normalize.is_some()),
        ];
        if let Some((field, _)) = single.iter().find(|(_, given)| *given) {
            return Err(ApiError::new(
                ErrorKind::InvalidRequest,
                format!("give `{field}` inside each of `outputs`, or drop `outputs`"),
            )
            .with_param(*field));
        }
        // Their count is the service's to check, with the rest.
        Ok(EmbedOptions {
            outputs: outputs.clone(),
            max_new_tokens: self.max_new_tokens,
            listed: true,
            dimensions: None,
        })
    }
}

/// A route's own request `R` plus the pooling options, from one JSON
/// object. Its OpenAPI schema is `R`'s object with the options' properties
/// added, under `R`'s name (both refuse unknown fields, so an `allOf` of
/// the two would accept no option at all).
#[derive(Debug)]
pub struct WithOptions<R> {
    pub request: R,
    pub options: PoolingOptions,
}

impl<R: ToSchema> utoipa::PartialSchema for WithOptions<R> {
    fn schema() -> RefOr<Schema> {
        match (R::schema(), PoolingOptions::schema()) {
            (RefOr::T(Schema::Object(mut object)), RefOr::T(Schema::Object(options))) => {
                object.properties.extend(options.properties);
                RefOr::T(Schema::Object(object))
            }
            (own, _) => own,
        }
    }
}

impl<R: ToSchema> ToSchema for WithOptions<R> {
    fn name() -> std::borrow::Cow<'static, str> {
        R::name()
    }

    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        R::schemas(schemas);
        PoolingOptions::schemas(schemas);
    }
}

impl<R: DeserializeOwned> WithOptions<R> {
    /// Splits `object` by key into `R` and the options.
    pub fn from_object(
        mut object: serde_json::Map<String, serde_json::Value>,
    ) -> Result<Self, serde_json::Error> {
        let mut options = serde_json::Map::new();
        for key in PoolingOptions::FIELDS {
            if let Some(v) = object.remove(key) {
                options.insert(key.to_string(), v);
            }
        }
        Ok(Self {
            request: serde_json::from_value(serde_json::Value::Object(object))?,
            options: serde_json::from_value(serde_json::Value::Object(options))?,
        })
    }
}

impl<'de, R: DeserializeOwned> Deserialize<'de> for WithOptions<R> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let object = serde_json::Map::deserialize(deserializer)?;
        Self::from_object(object).map_err(D::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Route {
        items: Vec<u32>,
    }

    fn parse(json: &str) -> Result<WithOptions<Route>, serde_json::Error> {
        serde_json::from_str(json)
    }

    #[test]
    fn fields_lists_every_option() {
        // Each listed key is accepted by the options and nothing else is.
        for key in PoolingOptions::FIELDS {
            let value = match key {
                "layer" | "max_new_tokens" => "1",
                "normalize" => "true",
                "source" => "\"prompt\"",
                "reduce" => "\"mean\"",
                _ => "[{}]",
            };
            let one: PoolingOptions = serde_json::from_str(&format!("{{\"{key}\": {value}}}"))
                .unwrap_or_else(|e| panic!("{key}: {e}"));
            assert_ne!(one, PoolingOptions::default(), "{key}");
        }
        assert!(serde_json::from_str::<PoolingOptions>(r#"{"pooling": 1}"#).is_err());
    }

    #[test]
    fn bodies_split_and_unknown_fields_are_refused() {
        let parsed = parse(r#"{"items": [1], "layer": -1, "reduce": "last"}"#).unwrap();
        assert_eq!(parsed.request.items, vec![1]);
        assert_eq!(parsed.options.layer, Some(-1));
        assert_eq!(parsed.options.reduce, Some(Reduce::Last));
        for bad in [
            r#"{"items": [1], "lyer": -1}"#,
            r#"{"items": [1], "outputs": [{"layer": -1, "pool": "mean"}]}"#,
            r#"{"items": [1], "layer": "deep"}"#,
        ] {
            assert!(parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn outputs_become_the_service_options_and_exclude_single_fields() {
        let parsed = parse(
            r#"{"items": [1], "max_new_tokens": 4, "outputs": [{"layer": -1}, {"source": "generated", "reduce": "last", "normalize": true}]}"#,
        )
        .unwrap();
        let options = parsed.options.to_service().unwrap();
        assert!(options.listed);
        assert_eq!(options.max_new_tokens, Some(4));
        assert_eq!(options.outputs.len(), 2);
        assert_eq!(options.outputs[0].layer, -1);
        assert_eq!(options.outputs[1].layer, DEFAULT_LAYER);
        assert_eq!(options.outputs[1].source, Source::Generated);
        let both = parse(r#"{"items": [1], "layer": -1, "outputs": [{}]}"#).unwrap();
        let err = both.options.to_service().unwrap_err();
        assert_eq!(err.param.as_deref(), Some("layer"));
        let single = parse(r#"{"items": [1]}"#)
            .unwrap()
            .options
            .to_service()
            .unwrap();
        assert!(!single.listed);
        assert_eq!(single.outputs[0].layer, DEFAULT_LAYER);
    }
}
