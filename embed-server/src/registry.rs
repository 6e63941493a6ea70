//! Which `config.json` loads which family: one table, [`FAMILIES`], one line
//! per family, keyed by `model_type` and — where one type covers several
//! families — by `architectures`, as vLLM and mistral.rs key on it. The
//! supported `model_type`s, the families that take a LoRA adapter and the
//! "unsupported" messages all come from it.
//!
//! It sits above `models` and `service`: a family only implements
//! [`EmbedModel`], and the registry boxes it as the service's [`Servable`],
//! so no model imports the service.

use std::path::Path;

use candle_core::{DType, Device};
use serde_json::Value;

use crate::models::lora::Adapter;
use crate::models::{
    EmbedModel, ModelError, Result, aya_vision, clip, dinov2, gemma3, instructblip, internvl,
    janus, llava, mllama, molmo, moondream, otter, phi4_mm, pixtral, qwen2_vl, read_json, sa2va,
    sail, siglip, smolvlm, t5,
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
    /// The `architectures` it loads among those types; empty: any (the
    /// family a type falls back to when no other claims the checkpoint).
    pub architectures: &'static [&'static str],
    /// Whether a LoRA adapter can be merged into it at load.
    pub takes_adapter: bool,
    load: Loader,
}

impl Family {
    const fn new(model_types: &'static [&'static str], load: Loader) -> Self {
        Self {
            model_types,
            architectures: &[],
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
    // A full CLIP serves its towers and OTTER's text-aware features.
    Family::new(&["clip"], |c| {
        boxed(otter::Otter::load(c.dir, c.config, c.device, c.dtype))
    }),
    Family::new(&["clip_vision_model"], |c| {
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
    Family::new(&["llava_next", "llava_onevision"], |c| {
        boxed(llava::Llava::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["llava"], |c| {
        boxed(pixtral::Pixtral::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["aya_vision"], |c| {
        boxed(aya_vision::AyaVision::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["internvl", "internvl_chat"], |c| {
        boxed(internvl::InternVl::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["sa2va_chat"], |c| {
        boxed(sa2va::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["janus"], |c| {
        boxed(janus::Janus::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["smolvlm"], |c| {
        boxed(smolvlm::SmolVlm::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["gemma3"], |c| {
        boxed(gemma3::Gemma3::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["instructblip"], |c| {
        boxed(instructblip::InstructBlip::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["mllama"], |c| {
        boxed(mllama::Mllama::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["t5", "mt5"], |c| {
        boxed(t5::T5::load(c.dir, c.config, c.device, c.dtype))
    }),
    Family::new(&["phi4_multimodal", "phi4mm"], |c| {
        boxed(phi4_mm::Phi4Mm::load(c.dir, c.device, c.dtype))
    }),
    Family::new(&["moondream1"], |c| {
        boxed(moondream::Moondream::load(c.dir, c.device, c.dtype))
    }),
    // SAIL's config is a plain `mistral` one; the loader tells it from a
    // text-only Mistral (not served) by its `model.vis_embed` weight.
    Family::new(&["mistral"], |c| {
        boxed(sail::Sail::load(c.dir, c.device, c.dtype))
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

/// The family of `table` that loads `model_type` with `architectures`:
/// the one that names one of them, else the type's family for any.
fn find<'t>(table: &'t [Family], model_type: &str, architectures: &[&str]) -> Option<&'t Family> {
    let of_type = || table.iter().filter(|f| f.model_types.contains(&model_type));
    of_type()
        .find(|f| f.architectures.iter().any(|a| architectures.contains(a)))
        .or_else(|| of_type().find(|f| f.architectures.is_empty()))
}

/// The family that loads `model_type` with `architectures`.
pub fn family(model_type: &str, architectures: &[&str]) -> Option<&'static Family> {
    find(FAMILIES, model_type, architectures)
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
    let architectures: Vec<&str> = config
        .get("architectures")
        .and_then(|a| a.as_array())
        .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
        .unwrap_or_default();
    let family = family(model_type, &architectures).ok_or_else(|| {
        let claimed: Vec<&str> = FAMILIES
            .iter()
            .filter(|f| f.model_types.contains(&model_type))
            .flat_map(|f| f.architectures.iter().copied())
            .collect();
        if claimed.is_empty() {
            ModelError::UnknownModelType {
                found: model_type.to_string(),
                supported: joined(supported_model_types()),
            }
        } else {
            ModelError::Config {
                path: config_path.clone(),
                message: format!(
                    "`{model_type}` is served for architectures {}, not {architectures:?}",
                    claimed.join(", ")
                ),
            }
        }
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
            assert!(family(t, &[]).is_some_and(|f| f.model_types.contains(t)));
            assert!(!NOT_SERVED.iter().any(|(n, _)| n == t), "{t}");
        }
        assert!(family("llama", &[]).is_none());
    }

    #[test]
    fn architectures_pick_among_the_families_of_one_type() {
        fn refuse(_: &Checkpoint<'_>) -> Result<Box<dyn Servable>> {
            Err(ModelError::InvalidInput("not loaded".into()))
        }
        let table = [
            Family {
                model_types: &["shared"],
                architectures: &["ForVision"],
                takes_adapter: false,
                load: refuse,
            },
            Family::new(&["shared", "other"], refuse).with_adapter(),
            Family {
                model_types: &["only"],
                architectures: &["Named"],
                takes_adapter: false,
                load: refuse,
            },
        ];
        let pick = |t, a: &[&str]| find(&table, t, a).map(|f| f.takes_adapter);
        assert_eq!(pick("shared", &["ForVision"]), Some(false));
        assert_eq!(pick("shared", &["ForText"]), Some(true));
        assert_eq!(pick("shared", &[]), Some(true));
        assert_eq!(pick("other", &["ForVision"]), Some(true));
        assert_eq!(pick("only", &["Named", "X"]), Some(false));
        assert_eq!(pick("only", &["X"]), None);
        assert_eq!(pick("none", &[]), None);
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
