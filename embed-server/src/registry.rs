//! Which `config.json` loads which family: one table, [`FAMILIES`], one line
//! per family. The supported `model_type`s, the families that take a LoRA
//! adapter and the "unsupported" messages all come from it.
//!
//! It sits above `models` and `service`: a family only implements
//! [`EmbedModel`], and the registry boxes it as the service's [`Servable`],
//! so no model imports the service.

use std::path::Path;

use candle_core::{DType, Device};
use serde_json::Value;

use crate::models::lora::Adapter;
use crate::models::{
    EmbedModel, ModelError, Result, clip, dinov2, llava, molmo, phi4_mm, qwen2_vl, read_json,
    siglip, t5,
};
use crate::service::Servable;

/// What a family's loader gets: the checkpoint folder, its parsed
/// `config.json`, the adapter to merge (only for families that take one),
/// and where and in which dtype to load.
pub struct Checkpoint<'a> {
    pub dir: &'a Path,
    pub config: &'a Value,
    pub adapter: Option<&'a Adapter>,
    pub device: &'a Device,
    pub dtype: DType,
}

type Loader = fn(&Checkpoint<'_>) -> Result<Box<dyn Servable>>;

/// One family: the `model_type`s whose checkpoints it loads, and how.
pub struct Family {
    pub model_types: &'static [&'static str],
    /// Whether a LoRA adapter can be merged into it at load.
    pub takes_adapter: bool,
    load: Loader,
}

impl Family {
    const fn new(model_types: &'static [&'static str], load: Loader) -> Self {
        Self {
            model_types,
            takes_adapter: false,
            load,
        }
    }

    const fn with_adapter(self) -> Self {
        Self {
            takes_adapter: true,
            ..self
        }
    }
}

fn boxed<M: EmbedModel>(model: Result<M>) -> Result<Box<dyn Servable>> {
    Ok(Box::new(model?))
}

/// Every family served, keyed by `config.json`'s `model_type`.
pub static FAMILIES: &[Family] = &[
    Family::new(&["clip", "clip_vision_model"], |c| {
        boxed(clip::Clip::load(c.dir, c.config, c.device, c.dtype))
    }),
    Family::new(&["siglip", "siglip_vision_model"], |c| {
        boxed(siglip::Siglip::load(c.dir, c.config, c.device, c.dtype))
    }),
    Family::new(&["dinov2"], |c| {
        boxed(dinov2::Dinov2::load(c.dir, c.config, c.device, c.dtype))
    }),
    Family::new(&["molmo"], |c| {
        boxed(molmo::Molmo::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["qwen2_vl", "qwen2_5_vl"], |c| {
        boxed(qwen2_vl::QwenVl::load(c.dir, c.adapter, c.device, c.dtype))
    })
    .with_adapter(),
    Family::new(
        &["llava_next", "llava_onevision", "llava", "aya_vision"],
        |c| boxed(llava::Llava::load(c.dir, c.device, c.dtype)),
    ),
    Family::new(&["t5", "mt5"], |c| {
        boxed(t5::T5::load(c.dir, c.config, c.device, c.dtype))
    }),
    Family::new(&["phi4_multimodal", "phi4mm"], |c| {
        boxed(phi4_mm::Phi4Mm::load(c.dir, c.device, c.dtype))
    }),
];

/// `model_type`s a user may expect but that are not served, and why.
pub static NOT_SERVED: &[(&str, &str)] = &[(
    "umt5",
    "umt5 (a relative-position bias in every block) is not served; t5 and mt5 are",
)];

/// Every `model_type` [`load`] accepts, in table order.
pub fn supported_model_types() -> impl Iterator<Item = &'static str> {
    FAMILIES.iter().flat_map(|f| f.model_types.iter().copied())
}

/// The family that loads `model_type`.
pub fn family(model_type: &str) -> Option<&'static Family> {
    FAMILIES
        .iter()
        .find(|f| f.model_types.contains(&model_type))
}

fn joined(types: impl Iterator<Item = &'static str>) -> String {
    types.collect::<Vec<_>>().join(", ")
}

/// Load the model in `dir` (`config.json`, `model.safetensors` or a sharded
/// `model.safetensors.index.json`, `preprocessor_config.json`, and for text
/// towers `tokenizer.json` + `tokenizer_config.json`), with a LoRA `adapter`
/// merged into it when given.
pub fn load(
    dir: &Path,
    adapter: Option<&Adapter>,
    device: &Device,
    dtype: DType,
) -> Result<Box<dyn Servable>> {
    let config_path = dir.join("config.json");
    let config = read_json(&config_path)?;
    let model_type = config
        .get("model_type")
        .and_then(|v| v.as_str())
        .ok_or_else(|| ModelError::MissingModelType {
            path: config_path.clone(),
        })?;
    if let Some((_, why)) = NOT_SERVED.iter().find(|(t, _)| *t == model_type) {
        return Err(ModelError::Config {
            path: config_path,
            message: (*why).to_string(),
        });
    }
    let family = family(model_type).ok_or_else(|| ModelError::UnknownModelType {
        found: model_type.to_string(),
        supported: joined(supported_model_types()),
    })?;
    if let Some(adapter) = adapter
        && !family.takes_adapter
    {
        let takers = FAMILIES
            .iter()
            .filter(|f| f.takes_adapter)
            .flat_map(|f| f.model_types.iter().copied());
        return Err(ModelError::Config {
            path: adapter.dir.join("adapter_config.json"),
            message: format!(
                "LoRA adapters are merged for {} only; the base model is `{model_type}`",
                joined(takers)
            ),
        });
    }
    (family.load)(&Checkpoint {
        dir,
        config: &config,
        adapter,
        device,
        dtype,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!(
            "embed-server-registry-{name}-{}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn every_model_type_has_one_family() {
        let types: Vec<_> = supported_model_types().collect();
        let mut distinct = types.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), types.len(), "{types:?}");
        for t in &types {
            assert!(family(t).is_some_and(|f| f.model_types.contains(t)));
            assert!(!NOT_SERVED.iter().any(|(n, _)| n == t), "{t}");
        }
        assert!(family("llama").is_none());
    }

    #[test]
    fn unknown_model_type_names_the_supported_ones() {
        let dir = temp_dir("unknown");
        std::fs::write(dir.join("config.json"), r#"{"model_type": "llama"}"#).unwrap();
        let err = load(&dir, None, &Device::Cpu, DType::F32)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("`llama`"), "{err}");
        for t in supported_model_types() {
            assert!(err.contains(t), "{err}");
        }
        std::fs::write(dir.join("config.json"), r#"{"model_type": "umt5"}"#).unwrap();
        let err = load(&dir, None, &Device::Cpu, DType::F32)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("relative-position bias"), "{err}");
        std::fs::write(dir.join("config.json"), r#"{"hidden_size": 3}"#).unwrap();
        let err = load(&dir, None, &Device::Cpu, DType::F32).err().unwrap();
        assert!(matches!(err, ModelError::MissingModelType { .. }), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
        let err = load(&dir, None, &Device::Cpu, DType::F32).err().unwrap();
        assert!(matches!(err, ModelError::Io { .. }), "{err}");
    }
}
