//! PEFT LoRA adapters merged into the base weights at load, so a fine-tune
//! shipped as an adapter (VLM2Vec-V2 on Qwen2-VL-2B, ...) serves at the
//! base model's speed: `W += (alpha / r) * B @ A` for every adapted linear
//! layer (`alpha / sqrt(r)` with `use_rslora`), in `f32`.
//!
//! Adapter tensors are named `base_model.model.<module>.lora_A.weight` /
//! `lora_B.weight` after the module path of the model PEFT wrapped; the
//! family maps that path onto its checkpoint names.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::Init;
use candle_nn::var_builder::SimpleBackend;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{ModelError, Result, read_json};

/// `adapter_config.json`: the keys that change what a merge computes.
#[derive(Debug, Clone, Deserialize)]
struct AdapterConfig {
    peft_type: Option<String>,
    base_model_name_or_path: Option<String>,
    r: usize,
    lora_alpha: f64,
    #[serde(default)]
    use_rslora: bool,
    #[serde(default)]
    use_dora: bool,
    #[serde(default)]
    fan_in_fan_out: bool,
    #[serde(default)]
    alpha_pattern: HashMap<String, f64>,
    bias: Option<String>,
}

/// What was merged, for `/info`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct LoraInfo {
    /// The adapter folder or hub id.
    pub adapter: String,
    /// `base_model_name_or_path` of the adapter.
    pub base_model: String,
    pub r: usize,
    pub lora_alpha: f64,
    /// Linear layers the adapter changed.
    pub merged_modules: usize,
}

/// An adapter folder: `adapter_config.json` + `adapter_model.safetensors`.
#[derive(Debug, Clone)]
pub struct Adapter {
    pub dir: PathBuf,
    /// The adapter's name for `/info` (hub id or folder name).
    pub name: String,
    config: AdapterConfig,
}

fn bad(path: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Config {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

impl Adapter {
    /// Reads and checks `dir/adapter_config.json`.
    pub fn load(dir: &Path, name: &str) -> Result<Self> {
        let path = dir.join("adapter_config.json");
        let config: AdapterConfig =
            serde_json::from_value(read_json(&path)?).map_err(|e| bad(&path, e.to_string()))?;
        if let Some(kind) = &config.peft_type
            && kind != "LORA"
        {
            return Err(bad(
                &path,
                format!("peft_type `{kind}`: only LORA adapters are merged"),
            ));
        }
        if config.use_dora {
            return Err(bad(&path, "DoRA adapters (use_dora) are not implemented"));
        }
        if config.fan_in_fan_out {
            return Err(bad(
                &path,
                "fan_in_fan_out adapters (Conv1D layers) are not implemented",
            ));
        }
        if config.bias.as_deref().is_some_and(|b| b != "none") {
            return Err(bad(&path, "adapters that train biases are not implemented"));
        }
        if config.r == 0 {
            return Err(bad(&path, "r must be positive"));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            name: name.to_string(),
            config,
        })
    }

    /// `base_model_name_or_path`.
    pub fn base_model(&self) -> Option<&str> {
        self.config.base_model_name_or_path.as_deref()
    }

    /// The `alpha` of a module: `alpha_pattern`'s entry whose key ends the
    /// module path at a dot boundary, else `lora_alpha`.
    fn alpha(&self, module: &str) -> f64 {
        self.config
            .alpha_pattern
            .iter()
            .find(|(k, _)| module == k.as_str() || module.ends_with(&format!(".{k}")))
            .map_or(self.config.lora_alpha, |(_, a)| *a)
    }

    /// `weights` with the adapter merged into every layer it adapts, as the
    /// layers read them. `name_of` maps a PEFT module path to the name of
    /// its weight in `weights`.
    pub fn merged(
        &self,
        weights: Box<dyn SimpleBackend>,
        name_of: impl Fn(&str) -> String,
    ) -> Result<(Box<dyn SimpleBackend>, LoraInfo)> {
        let file = self.dir.join("adapter_model.safetensors");
        if !file.is_file() {
            return Err(bad(&file, "missing: the adapter's weights"));
        }
        let adapter = candle_core::safetensors::load(&file, &Device::Cpu)
            .map_err(|e| bad(&file, e.to_string()))?;
        let mut deltas = HashMap::new();
        for (key, a) in &adapter {
            let Some(module) = key.strip_suffix(".lora_A.weight") else {
                if key.ends_with(".lora_B.weight") {
                    continue;
                }
                return Err(bad(
                    &file,
                    format!(
                        "`{key}` is not a LoRA A/B matrix (only linear LoRA layers are merged)"
                    ),
                ));
            };
            let b = adapter
                .get(&format!("{module}.lora_B.weight"))
                .ok_or_else(|| bad(&file, format!("`{key}` has no lora_B")))?;
            let path = module.strip_prefix("base_model.model.").unwrap_or(module);
            let target = name_of(&format!("{path}.weight"));
            if !weights.contains_tensor(&target) {
                return Err(bad(
                    &file,
                    format!("`{key}` adapts `{target}`, which the base model does not have"),
                ));
            }
            let (r, _) = a.dims2()?;
            let (_, rb) = b.dims2()?;
            if rb != r {
                return Err(bad(
                    &file,
                    format!(
                        "`{module}`: A {:?} and B {:?} differ in rank",
                        a.dims(),
                        b.dims()
                    ),
                ));
            }
            let alpha = self.alpha(path);
            let scale = if self.config.use_rslora {
                alpha / (r as f64).sqrt()
            } else {
                alpha / r as f64
            };
            let delta = (b.to_dtype(DType::F32)?.matmul(&a.to_dtype(DType::F32)?)? * scale)?;
            deltas.insert(target, delta);
        }
        if deltas.is_empty() {
            return Err(bad(&file, "the adapter has no LoRA layers"));
        }
        let info = LoraInfo {
            adapter: self.name.clone(),
            base_model: self.base_model().unwrap_or_default().to_string(),
            r: self.config.r,
            lora_alpha: self.config.lora_alpha,
            merged_modules: deltas.len(),
        };
        Ok((Box::new(Merged { weights, deltas }), info))
    }
}

/// Base weights with LoRA deltas `[out, in]` (`f32`) added as they are read,
/// so a merge holds no second copy of the model.
struct Merged {
    weights: Box<dyn SimpleBackend>,
    deltas: HashMap<String, Tensor>,
}

impl Merged {
    fn add(&self, name: &str, w: Tensor) -> candle_core::Result<Tensor> {
        let Some(delta) = self.deltas.get(name) else {
            return Ok(w);
        };
        if w.dims() != delta.dims() {
            candle_core::bail!(
                "the LoRA update of `{name}` is {:?}; the weight is {:?}",
                delta.dims(),
                w.dims()
            );
        }
        let dtype = w.dtype();
        (w.to_dtype(DType::F32)? + delta.to_device(w.device())?)?.to_dtype(dtype)
    }
}

impl SimpleBackend for Merged {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let w = self.weights.get(s, name, h, DType::F32, dev)?;
        self.add(name, w)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let w = self.weights.get_unchecked(name, DType::F32, dev)?;
        self.add(name, w)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.weights.contains_tensor(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_adapter(dir: &Path, config: serde_json::Value, tensors: &[(&str, Tensor)]) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("adapter_config.json"), config.to_string()).unwrap();
        let map: HashMap<String, Tensor> = tensors
            .iter()
            .map(|(k, t)| (k.to_string(), t.clone()))
            .collect();
        candle_core::safetensors::save(&map, dir.join("adapter_model.safetensors")).unwrap();
    }

    #[test]
    fn merge_adds_the_scaled_product_and_refuses_what_it_cannot_merge() {
        let dir = std::env::temp_dir().join(format!("lora-unit-{}", std::process::id()));
        let dev = Device::Cpu;
        let a = Tensor::new(&[[1f32, 2.0, 3.0]], &dev).unwrap(); // r = 1, in = 3
        let b = Tensor::new(&[[1f32], [-1.0]], &dev).unwrap(); // out = 2
        write_adapter(
            &dir,
            serde_json::json!({"peft_type": "LORA", "r": 1, "lora_alpha": 2.0,
                "base_model_name_or_path": "org/base", "alpha_pattern": {"k": 4.0}}),
            &[
                ("base_model.model.m.q.lora_A.weight", a.clone()),
                ("base_model.model.m.q.lora_B.weight", b.clone()),
                ("base_model.model.m.k.lora_A.weight", a),
                ("base_model.model.m.k.lora_B.weight", b),
            ],
        );
        let adapter = Adapter::load(&dir, "mine").unwrap();
        assert_eq!(adapter.base_model(), Some("org/base"));
        let zeros = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
        let base = |names: &[&str]| -> Box<dyn SimpleBackend> {
            let map: HashMap<String, Tensor> = names
                .iter()
                .map(|n| (n.to_string(), zeros.clone()))
                .collect();
            Box::new(map)
        };
        let (merged, info) = adapter
            .merged(base(&["x.m.q.weight", "x.m.k.weight", "x.other"]), |p| {
                format!("x.{p}")
            })
            .unwrap();
        assert_eq!(info.merged_modules, 2);
        let vb = candle_nn::VarBuilder::from_backend(merged, DType::F32, dev.clone());
        let q = vb
            .get((2, 3), "x.m.q.weight")
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(q, vec![vec![2.0, 4.0, 6.0], vec![-2.0, -4.0, -6.0]]);
        // alpha_pattern gives `k` alpha 4.
        let k = vb
            .get((2, 3), "x.m.k.weight")
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(k[0], vec![4.0, 8.0, 12.0]);
        assert_eq!(
            vb.get((2, 3), "x.other")
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
        // A module the base lacks is an error naming it.
        let e = adapter
            .merged(base(&["x.m.q.weight"]), |p| format!("x.{p}"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("x.m.k.weight"), "{e}");
        std::fs::write(
            dir.join("adapter_config.json"),
            r#"{"peft_type": "LORA", "r": 1, "lora_alpha": 2, "use_dora": true}"#,
        )
        .unwrap();
        assert!(
            Adapter::load(&dir, "mine")
                .unwrap_err()
                .to_string()
                .contains("DoRA")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
