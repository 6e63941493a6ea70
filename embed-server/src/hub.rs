//! Where a model's files come from: a local folder, or a Hugging Face hub id
//! resolved through `hf-hub` and its cache (honouring `HF_HOME`,
//! `HF_HUB_OFFLINE` and `HF_ENDPOINT`).
//!
//! Either way the result is one folder in the transformers layout, which the
//! model loaders read; from the hub that is the cache's snapshot folder.

use std::path::{Path, PathBuf};

use hf_hub::{Cache, Repo, RepoType};

/// Files a checkpoint may have besides its weights; absent ones are fine.
const OPTIONAL_FILES: &[&str] = &[
    "preprocessor_config.json",
    "processor_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "generation_config.json",
    // The chat template, when not inside tokenizer_config.json.
    "chat_template.jinja",
    "chat_template.json",
];

/// Adapter folders a family applies itself, fetched for its `model_type`:
/// Phi-4-multimodal merges `vision-lora/` for image inputs.
const FAMILY_ADAPTERS: &[(&str, &str)] = &[
    ("phi4mm", "vision-lora"),
    ("phi4_multimodal", "vision-lora"),
];

#[derive(Debug, thiserror::Error)]
pub enum HubError {
    #[error(
        "`{spec}` is neither a local folder nor a hub id like `org/name`; pass a folder with config.json or a model id"
    )]
    NotAModel { spec: String },
    #[error(
        "`{file}` of `{repo}` (revision {revision}) is not in the local cache {cache} and HF_HUB_OFFLINE is set: download it once online, or unset HF_HUB_OFFLINE"
    )]
    NotCached {
        repo: String,
        revision: String,
        file: String,
        cache: PathBuf,
    },
    #[error("fetching `{file}` of `{repo}` (revision {revision}): {message}")]
    Fetch {
        repo: String,
        revision: String,
        file: String,
        message: String,
    },
    #[error("`{repo}` has no model.safetensors nor model.safetensors.index.json")]
    NoWeights { repo: String },
    #[error("reading {path}: {message}")]
    Index { path: PathBuf, message: String },
    #[error(
        "`{spec}` is a LoRA adapter without `base_model_name_or_path` in adapter_config.json: name its base model there"
    )]
    AdapterWithoutBase { spec: String },
    #[error(
        "the base model `{base}` of adapter `{spec}` is itself an adapter; merge one adapter at a time"
    )]
    NestedAdapter { spec: String, base: String },
}

/// A model folder ready to load, and what to call it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSource {
    /// The model's folder (for an adapter: its base model's).
    pub dir: PathBuf,
    /// The hub id, or the folder's name.
    pub name: String,
    /// The hub revision asked for (absent for a local folder).
    pub revision: Option<String>,
    /// The LoRA adapter folder, when `name` is an adapter (PEFT layout).
    pub adapter: Option<PathBuf>,
}

/// Files of a PEFT LoRA adapter.
const ADAPTER_FILES: [&str; 2] = ["adapter_config.json", "adapter_model.safetensors"];

/// Resolves `spec` (a folder or a hub id) at `revision` (default `main`).
/// A LoRA adapter (a folder or repo with `adapter_config.json` and no
/// `config.json`) resolves to its base model (`base_model_name_or_path`: a
/// folder, relative to the adapter or the working directory, or a hub id)
/// with the adapter beside it.
pub fn resolve(spec: &str, revision: Option<&str>) -> Result<ModelSource, HubError> {
    let model = resolve_one(spec, revision)?;
    let Some(adapter) = model.adapter.clone() else {
        return Ok(model);
    };
    let base = adapter_base(&adapter, spec)?;
    let relative = adapter.join(&base);
    let base_spec = if relative.is_dir() {
        relative.to_string_lossy().into_owned()
    } else {
        base.clone()
    };
    let base_model = resolve_one(&base_spec, None)?;
    if base_model.adapter.is_some() {
        return Err(HubError::NestedAdapter {
            spec: spec.to_string(),
            base,
        });
    }
    Ok(ModelSource {
        dir: base_model.dir,
        adapter: Some(adapter),
        ..model
    })
}

/// `base_model_name_or_path` of the adapter in `dir`.
fn adapter_base(dir: &Path, spec: &str) -> Result<String, HubError> {
    let path = dir.join("adapter_config.json");
    let err = |message: String| HubError::Index {
        path: path.clone(),
        message,
    };
    let text = std::fs::read_to_string(&path).map_err(|e| err(e.to_string()))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
    value
        .get("base_model_name_or_path")
        .and_then(|b| b.as_str())
        .filter(|b| !b.is_empty())
        .map(str::to_string)
        .ok_or_else(|| HubError::AdapterWithoutBase {
            spec: spec.to_string(),
        })
}

/// One folder or repo: a model, or an adapter (not yet joined to its base).
fn resolve_one(spec: &str, revision: Option<&str>) -> Result<ModelSource, HubError> {
    let path = Path::new(spec);
    if path.is_dir() {
        let is_adapter =
            !path.join("config.json").is_file() && path.join(ADAPTER_FILES[0]).is_file();
        let name = path
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| spec.to_string());
        return Ok(ModelSource {
            dir: path.to_path_buf(),
            name,
            revision: None,
            adapter: is_adapter.then(|| path.to_path_buf()),
        });
    }
    let looks_like_id = spec.split('/').count() == 2
        && spec.split('/').all(|part| {
            !part.is_empty()
                && part
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        });
    if !looks_like_id {
        return Err(HubError::NotAModel {
            spec: spec.to_string(),
        });
    }
    let revision = revision.unwrap_or("main").to_string();
    let offline = std::env::var("HF_HUB_OFFLINE").is_ok_and(|v| !v.is_empty() && v != "0");
    let fetcher = Fetcher::new(spec, &revision, offline)?;
    let config = match fetcher.required("config.json") {
        Ok(config) => config,
        Err(missing) => {
            // No config.json: a LoRA adapter, or not a model at all.
            let Ok(adapter_config) = fetcher.required(ADAPTER_FILES[0]) else {
                return Err(missing);
            };
            fetcher.required(ADAPTER_FILES[1])?;
            let dir = adapter_config
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from("."));
            return Ok(ModelSource {
                dir: dir.clone(),
                name: spec.to_string(),
                revision: Some(revision),
                adapter: Some(dir),
            });
        }
    };
    for file in OPTIONAL_FILES {
        if let Err(e) = fetcher.required(file) {
            tracing::debug!(file, error = %e, "optional file not fetched");
        }
    }
    let model_type = std::fs::read_to_string(&config)
        .ok()
        .and_then(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
        .and_then(|v| v.get("model_type")?.as_str().map(str::to_string));
    for (kind, folder) in FAMILY_ADAPTERS {
        if model_type.as_deref() == Some(*kind) {
            for file in ADAPTER_FILES {
                let file = format!("{folder}/{file}");
                if let Err(e) = fetcher.required(&file) {
                    tracing::warn!(file, error = %e, "the family's adapter was not fetched");
                }
            }
        }
    }
    if fetcher.required("model.safetensors").is_err() {
        let index = fetcher
            .required("model.safetensors.index.json")
            .map_err(|_| HubError::NoWeights {
                repo: spec.to_string(),
            })?;
        for shard in shard_names(&index)? {
            fetcher.required(&shard)?;
        }
    }
    let dir = config
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    Ok(ModelSource {
        dir,
        name: spec.to_string(),
        revision: Some(revision),
        adapter: None,
    })
}

/// The shard file names of a `model.safetensors.index.json`.
fn shard_names(index: &Path) -> Result<Vec<String>, HubError> {
    let err = |message: String| HubError::Index {
        path: index.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(index).map_err(|e| err(e.to_string()))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
    let map = value
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| err("no `weight_map` object".into()))?;
    let mut names: Vec<String> = map
        .values()
        .filter_map(|v| v.as_str().map(str::to_string))
        .collect();
    names.sort();
    names.dedup();
    Ok(names)
}

/// Gets files from the cache, downloading them unless offline.
struct Fetcher {
    repo: Repo,
    cache: Cache,
    api: Option<hf_hub::api::sync::Api>,
    id: String,
    revision: String,
}

impl Fetcher {
    fn new(id: &str, revision: &str, offline: bool) -> Result<Self, HubError> {
        let repo = Repo::with_revision(id.to_string(), RepoType::Model, revision.to_string());
        let api = if offline {
            None
        } else {
            Some(
                hf_hub::api::sync::ApiBuilder::from_env()
                    .with_progress(false)
                    .build()
                    .map_err(|e| HubError::Fetch {
                        repo: id.to_string(),
                        revision: revision.to_string(),
                        file: String::new(),
                        message: e.to_string(),
                    })?,
            )
        };
        Ok(Self {
            repo,
            cache: Cache::from_env(),
            api,
            id: id.to_string(),
            revision: revision.to_string(),
        })
    }

    /// A cached file: by the ref of a branch or tag, or, for a commit hash,
    /// straight from its snapshot folder (the cache keeps no ref for those).
    fn cached(&self, file: &str) -> Option<PathBuf> {
        if let Some(path) = self.cache.repo(self.repo.clone()).get(file) {
            return Some(path);
        }
        let snapshot = self
            .cache
            .path()
            .join(self.repo.folder_name())
            .join("snapshots")
            .join(&self.revision)
            .join(file);
        snapshot.exists().then_some(snapshot)
    }

    fn required(&self, file: &str) -> Result<PathBuf, HubError> {
        if let Some(path) = self.cached(file) {
            return Ok(path);
        }
        let Some(api) = &self.api else {
            return Err(HubError::NotCached {
                repo: self.id.clone(),
                revision: self.revision.clone(),
                file: file.to_string(),
                cache: self.cache.path().clone(),
            });
        };
        api.repo(self.repo.clone())
            .get(file)
            .map_err(|e| HubError::Fetch {
                repo: self.id.clone(),
                revision: self.revision.clone(),
                file: file.to_string(),
                message: e.to_string(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_adapter_folder_resolves_to_its_base_and_itself() {
        let root = std::env::temp_dir().join(format!("hub-adapter-{}", std::process::id()));
        let (base, adapter) = (root.join("base"), root.join("adapter"));
        std::fs::create_dir_all(&base).unwrap();
        std::fs::create_dir_all(&adapter).unwrap();
        std::fs::write(base.join("config.json"), "{}").unwrap();
        let config = adapter.join("adapter_config.json");
        std::fs::write(&config, r#"{"base_model_name_or_path": "../base"}"#).unwrap();
        let source = resolve(adapter.to_str().unwrap(), None).unwrap();
        assert_eq!(source.adapter.as_deref(), Some(adapter.as_path()));
        assert!(source.dir.join("config.json").is_file(), "{:?}", source.dir);
        assert_eq!(source.name, "adapter");
        // No base named, or a base that is itself an adapter: refused.
        std::fs::write(&config, "{}").unwrap();
        assert!(matches!(
            resolve(adapter.to_str().unwrap(), None),
            Err(HubError::AdapterWithoutBase { .. })
        ));
        std::fs::write(&config, r#"{"base_model_name_or_path": "."}"#).unwrap();
        assert!(matches!(
            resolve(adapter.to_str().unwrap(), None),
            Err(HubError::NestedAdapter { .. })
        ));
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn local_folders_and_bad_specs() {
        let dir = std::env::temp_dir().join(format!("hub-local-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let source = resolve(dir.to_str().unwrap(), None).unwrap();
        assert_eq!(source.dir, dir);
        assert_eq!(source.revision, None);
        assert!(source.name.starts_with("hub-local-"));
        for bad in ["no/such/three", "has space/x", "", "/definitely/not/here"] {
            assert!(
                matches!(resolve(bad, None), Err(HubError::NotAModel { .. })),
                "{bad}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
