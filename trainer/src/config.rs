//! Run configuration: the paper's hyperparameter tables as TOML.
//!
//! Keys are exactly the paper's names (its appendix tables follow the
//! configuration files of the reference code), grouped by stage:
//! `[general]`, `[lam]`, `[bc]`, `[decoder]`. Defaults are the paper's
//! values; one preset per table (`lapo-resnet`, `lapo-trans`, `lapo-vlm`).
//! `--set section.key=value` overrides a key (the value is parsed as a TOML
//! literal), and the resolved configuration is saved with every run.

use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::TrainerError;

const PAPER_CHANNELS: [i64; 7] = [16, 16, 32, 32, 128, 128, 256];

/// Settings every stage shares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct General {
    pub frame_stack: usize,
    pub probe_learning_rate: f64,
    /// Evaluate the policy in the env without distractors.
    pub disable_distractors: bool,
    pub seed: u64,
    pub eval_seed: u64,
    pub eval_episodes: usize,
    /// Steps per evaluation episode (not in the paper's tables: there it is
    /// always the env's 500-step horizon, the default).
    pub eval_max_steps: usize,
}

impl Default for General {
    fn default() -> Self {
        Self {
            frame_stack: 4,
            probe_learning_rate: 3e-4,
            disable_distractors: true,
            seed: 0,
            eval_seed: 0,
            eval_episodes: 50,
            eval_max_steps: 500,
        }
    }
}

/// Which network family the latent action model uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LamArchitecture {
    /// ResNet IDM and FDM (LAPO).
    Resnet,
    /// ViT IDM and FDM (LAPO-Trans).
    Trans,
    /// UniVLA's two-stage task-centric LAM on the LAPO-Trans blocks, over
    /// per-frame features (`lam.target = "embedding:KEY"`, DINOv2 in the
    /// paper) and the task instruction's embedding (`lam.instruction`).
    Univla,
}

/// What the forward dynamics model predicts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FdmTarget {
    /// The next frame, as observed (LAPO).
    Next,
    /// The clean twin of the next frame (LAPO-Twin).
    Twin,
    /// A precomputed embedding of the next frame stored in the dataset
    /// under `embeddings/KEY` (LAPO+VLM).
    Embedding(String),
}

impl FromStr for FdmTarget {
    type Err = TrainerError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "next" => Ok(Self::Next),
            "twin" => Ok(Self::Twin),
            other => match other.strip_prefix("embedding:") {
                Some(key) if !key.is_empty() => Ok(Self::Embedding(key.to_string())),
                _ => Err(TrainerError::Config(format!(
                    "lam.target `{other}`: expected next, twin or embedding:KEY"
                ))),
            },
        }
    }
}

impl std::fmt::Display for FdmTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Next => f.write_str("next"),
            Self::Twin => f.write_str("twin"),
            Self::Embedding(key) => write!(f, "embedding:{key}"),
        }
    }
}

impl Serialize for FdmTarget {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for FdmTarget {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?
            .parse()
            .map_err(serde::de::Error::custom)
    }
}

/// The method a run trains, parsed once from `lam.architecture`,
/// `lam.target` and `lam.instruction` ([`Config::method`]): the pipeline
/// dispatches on it, `lam_summary.json` records it and reports name runs
/// by it, so nothing downstream re-reads the keys or parses key strings.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Method {
    /// LAPO: an FDM predicting the next frame, its clean twin, or a stored
    /// embedding of it (LAPO+VLM).
    Lapo {
        backbone: Backbone,
        target: FdmTarget,
    },
    /// The OTTER baseline: LAPO+VLM whose target is OTTER's text-aware
    /// CLIP features (`trainer encode --source otter`), stored under
    /// `features`.
    Otter {
        backbone: Backbone,
        features: String,
    },
    /// UniVLA's two-stage task-centric LAM over per-frame `features`,
    /// conditioned on the task instruction's embedding `instruction`.
    Univla {
        features: String,
        instruction: String,
    },
}

/// The IDM/FDM backbone of a LAPO-style method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backbone {
    /// ResNet IDM and FDM (LAPO).
    Resnet,
    /// ViT IDM and FDM (LAPO-Trans).
    Trans,
}

impl Method {
    /// The paper's name: LAPO (`-Trans` for the ViT backbones, `-Twin` for
    /// the clean-twin target, `+VLM(KEY)` for an embedding target), OTTER,
    /// UniVLA.
    pub fn name(&self) -> String {
        let base = |backbone: &Backbone| match backbone {
            Backbone::Resnet => "LAPO",
            Backbone::Trans => "LAPO-Trans",
        };
        match self {
            Self::Lapo { backbone, target } => match target {
                FdmTarget::Next => base(backbone).to_string(),
                FdmTarget::Twin => format!("{}-Twin", base(backbone)),
                FdmTarget::Embedding(key) => format!("{}+VLM({key})", base(backbone)),
            },
            Self::Otter { .. } => "OTTER".to_string(),
            Self::Univla { .. } => "UniVLA".to_string(),
        }
    }

    /// The dataset key of the per-frame vectors the method reads, if any.
    pub fn embedding_key(&self) -> Option<&str> {
        match self {
            Self::Lapo {
                target: FdmTarget::Embedding(key),
                ..
            } => Some(key),
            Self::Lapo { .. } => None,
            Self::Otter { features, .. } | Self::Univla { features, .. } => Some(features),
        }
    }
}

/// Latent action learning (IDM + FDM + probe).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Lam {
    pub architecture: LamArchitecture,
    pub target: FdmTarget,
    pub latent_action_dim: i64,
    // ResNet backbones.
    pub idm_encoder_scale: i64,
    pub idm_encoder_num_res_blocks: i64,
    pub idm_encoder_channels: Vec<i64>,
    pub fdm_encoder_scale: i64,
    pub fdm_encoder_num_res_blocks: i64,
    pub fdm_encoder_channels: Vec<i64>,
    // Transformer backbones (LAPO-Trans) and the latent-space FDM (LAPO+VLM).
    pub patch_size: i64,
    pub fdm_use_cross_attn: bool,
    pub idm_hidden_dim: i64,
    pub idm_num_layers: i64,
    pub idm_num_heads: i64,
    pub fdm_hidden_dim: i64,
    pub fdm_num_layers: i64,
    pub fdm_num_heads: i64,
    pub fdm_expand: i64,
    pub normalize_qk: bool,
    pub pre_norm: bool,
    /// UniVLA: the key of the task instruction's embedding in the dataset
    /// (`/instructions/KEY`, a T5 encoding in the paper).
    pub instruction: Option<String>,
    // Optimisation.
    /// For UniVLA, split between its two stages (the first gets half,
    /// rounded down).
    pub num_epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub warmup_epochs: usize,
    /// Gradient-norm clipping; none in the paper.
    pub grad_norm: Option<f64>,
}

impl Default for Lam {
    fn default() -> Self {
        Self {
            architecture: LamArchitecture::Resnet,
            target: FdmTarget::Next,
            latent_action_dim: 128,
            idm_encoder_scale: 5,
            idm_encoder_num_res_blocks: 1,
            idm_encoder_channels: PAPER_CHANNELS.to_vec(),
            fdm_encoder_scale: 1,
            fdm_encoder_num_res_blocks: 1,
            fdm_encoder_channels: PAPER_CHANNELS.to_vec(),
            patch_size: 32,
            fdm_use_cross_attn: false,
            idm_hidden_dim: 896,
            idm_num_layers: 4,
            idm_num_heads: 16,
            fdm_hidden_dim: 256,
            fdm_num_layers: 4,
            fdm_num_heads: 8,
            fdm_expand: 4,
            normalize_qk: false,
            pre_norm: true,
            instruction: None,
            num_epochs: 10,
            batch_size: 64,
            learning_rate: 1e-4,
            weight_decay: 0.0,
            warmup_epochs: 1,
            grad_norm: None,
        }
    }
}

/// Latent behaviour cloning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bc {
    pub num_epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub warmup_epochs: usize,
    pub encoder_scale: i64,
    pub encoder_num_res_blocks: i64,
    pub encoder_channels: Vec<i64>,
}

impl Default for Bc {
    fn default() -> Self {
        Self {
            num_epochs: 10,
            batch_size: 64,
            learning_rate: 1e-4,
            weight_decay: 0.0,
            warmup_epochs: 0,
            encoder_scale: 5,
            encoder_num_res_blocks: 1,
            encoder_channels: PAPER_CHANNELS.to_vec(),
        }
    }
}

/// Decoding latent actions into true actions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Decoder {
    pub total_updates: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub hidden_dim: i64,
    pub num_labeled_trajectories: Vec<usize>,
}

impl Default for Decoder {
    fn default() -> Self {
        Self {
            total_updates: 100_000,
            batch_size: 64,
            learning_rate: 1e-3,
            hidden_dim: 128,
            num_labeled_trajectories: vec![16, 8, 2, 4],
        }
    }
}

/// A whole run's configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub general: General,
    pub lam: Lam,
    pub bc: Bc,
    pub decoder: Decoder,
}

/// The paper's three tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    LapoResnet,
    LapoTrans,
    LapoVlm,
    /// The UniVLA baseline on the LAPO-Trans table.
    Univla,
}

impl FromStr for Preset {
    type Err = TrainerError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lapo-resnet" => Ok(Self::LapoResnet),
            "lapo-trans" => Ok(Self::LapoTrans),
            "lapo-vlm" => Ok(Self::LapoVlm),
            "univla" => Ok(Self::Univla),
            other => Err(TrainerError::Config(format!(
                "unknown preset `{other}`; expected lapo-resnet, lapo-trans, lapo-vlm or univla"
            ))),
        }
    }
}

impl Config {
    /// The configuration of one of the paper's tables.
    pub fn preset(preset: Preset) -> Self {
        let mut config = Config::default();
        match preset {
            Preset::LapoResnet => {}
            Preset::LapoTrans => config.lam.architecture = LamArchitecture::Trans,
            Preset::LapoVlm => {
                // The VLM target's key is the user's: `--set lam.target=embedding:KEY`.
                config.lam.target = FdmTarget::Embedding("vlm".into());
                config.lam.fdm_hidden_dim = 1024;
                config.lam.fdm_num_layers = 4;
                config.lam.fdm_expand = 4;
                config.lam.num_epochs = 200;
            }
            Preset::Univla => {
                // Both keys are the user's: `--set lam.target=embedding:KEY`
                // (per-frame DINOv2 features) and `--set lam.instruction=KEY`.
                config.lam.architecture = LamArchitecture::Univla;
                config.lam.target = FdmTarget::Embedding("dinov2".into());
                config.lam.instruction = Some("t5".into());
            }
        }
        config
    }

    /// Parses a TOML file; unknown keys and invalid values are errors that
    /// name the key.
    pub fn from_toml(text: &str) -> Result<Self, TrainerError> {
        let bad = |e: toml::de::Error| TrainerError::Config(e.to_string());
        // Through a table, so a wrong value's error names its `section.key`.
        let table: toml::Table = text.parse().map_err(bad)?;
        let config: Self = table.try_into().map_err(bad)?;
        config.validate()?;
        Ok(config)
    }

    /// Refuses values no stage can run with, naming the key.
    pub fn validate(&self) -> Result<(), TrainerError> {
        let at_least_one = [
            ("general.frame_stack", self.general.frame_stack),
            ("lam.batch_size", self.lam.batch_size),
            ("bc.batch_size", self.bc.batch_size),
            ("decoder.batch_size", self.decoder.batch_size),
        ];
        for (key, value) in at_least_one {
            if value == 0 {
                return Err(TrainerError::Config(format!(
                    "{key} = 0: it must be at least 1"
                )));
            }
        }
        self.method()?;
        if self.lam.architecture == LamArchitecture::Univla && self.lam.num_epochs < 2 {
            return Err(TrainerError::Config(format!(
                "lam.num_epochs = {}: UniVLA's two stages need at least 2 (each gets half)",
                self.lam.num_epochs
            )));
        }
        Ok(())
    }

    /// The method `lam.architecture`, `lam.target` and `lam.instruction`
    /// describe; an error names the key that does not fit the others.
    pub fn method(&self) -> Result<Method, TrainerError> {
        let lam = &self.lam;
        let backbone = match lam.architecture {
            LamArchitecture::Resnet => Backbone::Resnet,
            LamArchitecture::Trans => Backbone::Trans,
            LamArchitecture::Univla => {
                let FdmTarget::Embedding(features) = &lam.target else {
                    return Err(TrainerError::Config(format!(
                        "lam.architecture = \"univla\" works on per-frame features: lam.target must be embedding:KEY, not {}",
                        lam.target
                    )));
                };
                let instruction = lam.instruction.clone().filter(|k| !k.is_empty()).ok_or_else(|| {
                    TrainerError::Config(
                        "lam.architecture = \"univla\" needs lam.instruction = KEY (the task instruction's embedding; `trainer encode --instruction` stores it)".into(),
                    )
                })?;
                return Ok(Method::Univla {
                    features: features.clone(),
                    instruction,
                });
            }
        };
        Ok(match &lam.target {
            FdmTarget::Embedding(key)
                if crate::encode::key::key_source(key)
                    == Some(crate::encode::Source::Otter.as_str()) =>
            {
                Method::Otter {
                    backbone,
                    features: key.clone(),
                }
            }
            target => Method::Lapo {
                backbone,
                target: target.clone(),
            },
        })
    }

    pub fn load(path: &Path) -> Result<Self, TrainerError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainerError::Config(format!("could not read {}: {e}", path.display())))?;
        Self::from_toml(&text).map_err(|e| TrainerError::Config(format!("{}: {e}", path.display())))
    }

    pub fn to_toml(&self) -> Result<String, TrainerError> {
        toml::to_string_pretty(self).map_err(|e| TrainerError::Config(e.to_string()))
    }

    /// Applies one `section.key=value` override.
    pub fn set(&mut self, assignment: &str) -> Result<(), TrainerError> {
        let bad = |why: String| TrainerError::Config(format!("--set {assignment}: {why}"));
        let (path, raw) = assignment
            .split_once('=')
            .ok_or_else(|| bad("expected section.key=value".into()))?;
        let (section, key) = path.trim().split_once('.').ok_or_else(|| {
            bad("expected section.key (sections: general, lam, bc, decoder)".into())
        })?;
        let value = parse_value(raw.trim());
        let mut tree = toml::Value::try_from(&*self).map_err(|e| bad(e.to_string()))?;
        let table = tree
            .get_mut(section)
            .and_then(toml::Value::as_table_mut)
            .ok_or_else(|| {
                bad(format!(
                    "no section `{section}` (sections: general, lam, bc, decoder)"
                ))
            })?;
        let optional =
            OPTIONAL_KEYS.contains(&format!("{}.{}", section.trim(), key.trim()).as_str());
        if !table.contains_key(key) && !optional {
            let known: Vec<&str> = table.keys().map(String::as_str).collect();
            return Err(bad(format!(
                "no key `{key}` in [{section}]; keys: {}",
                known.join(", ")
            )));
        }
        table.insert(key.to_string(), value);
        let config: Self = tree
            .try_into()
            .map_err(|e: toml::de::Error| bad(e.message().to_string()))?;
        config.validate().map_err(|e| match e {
            TrainerError::Config(why) => bad(why),
            other => other,
        })?;
        *self = config;
        Ok(())
    }

    /// Writes the resolved configuration atomically.
    pub fn save(&self, path: &Path) -> Result<(), TrainerError> {
        crate::io::write_atomic(path, self.to_toml()?.as_bytes())
    }
}

/// Keys that TOML leaves out while unset.
const OPTIONAL_KEYS: [&str; 2] = ["lam.grad_norm", "lam.instruction"];

/// A TOML literal (`3e-4`, `true`, `[1, 2]`) or else a plain string.
fn parse_value(raw: &str) -> toml::Value {
    format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_lapo_resnet_table() {
        let c = Config::preset(Preset::LapoResnet);
        assert_eq!(c.general.frame_stack, 4);
        assert_eq!(c.general.probe_learning_rate, 3e-4);
        assert_eq!(c.lam.latent_action_dim, 128);
        assert_eq!(c.lam.idm_encoder_scale, 5);
        assert_eq!(c.lam.fdm_encoder_scale, 1);
        assert_eq!(
            c.lam.idm_encoder_channels,
            vec![16, 16, 32, 32, 128, 128, 256]
        );
        assert_eq!(
            (c.lam.num_epochs, c.lam.batch_size, c.lam.warmup_epochs),
            (10, 64, 1)
        );
        assert_eq!(c.bc.warmup_epochs, 0);
        assert_eq!((c.bc.encoder_scale, c.bc.encoder_num_res_blocks), (5, 1));
        assert_eq!(c.bc.encoder_channels, vec![16, 16, 32, 32, 128, 128, 256]);
        assert_eq!(c.decoder.total_updates, 100_000);
        assert_eq!(c.decoder.hidden_dim, 128);
        assert_eq!(c.decoder.num_labeled_trajectories, vec![16, 8, 2, 4]);
        let vlm = Config::preset(Preset::LapoVlm);
        assert_eq!((vlm.lam.fdm_hidden_dim, vlm.lam.num_epochs), (1024, 200));
        assert_eq!(Config::preset(Preset::LapoTrans).lam.idm_hidden_dim, 896);
        // UniVLA on the LAPO-Trans table, its two keys left to the user.
        let univla = Config::preset(Preset::Univla);
        assert_eq!(univla.lam.architecture, LamArchitecture::Univla);
        assert_eq!(
            (univla.lam.idm_hidden_dim, univla.lam.num_epochs),
            (896, 10)
        );
        assert!(univla.validate().is_ok());
        assert_eq!("univla".parse::<Preset>().unwrap(), Preset::Univla);
    }

    #[test]
    fn the_instruction_key_is_set_saved_and_loaded() {
        let mut c = Config::preset(Preset::Univla);
        c.set("lam.instruction=clip__instruction__layer-1-prompt-mean-text__0123456789")
            .unwrap();
        c.set("lam.target=embedding:dinov2__noprompt__x").unwrap();
        assert_eq!(
            c.lam.instruction.as_deref(),
            Some("clip__instruction__layer-1-prompt-mean-text__0123456789")
        );
        assert_eq!(Config::from_toml(&c.to_toml().unwrap()).unwrap(), c);
        // Unset on other presets, and settable there too.
        let mut lapo = Config::default();
        assert!(!lapo.to_toml().unwrap().contains("instruction"));
        lapo.set("lam.instruction=k").unwrap();
        assert_eq!(lapo.lam.instruction.as_deref(), Some("k"));
        let err = lapo.set("bc.instruction=k").unwrap_err().to_string();
        assert!(err.contains("no key `instruction` in [bc]"), "{err}");
    }

    #[test]
    fn toml_round_trips_and_overrides_apply() {
        let mut c = Config::preset(Preset::LapoResnet);
        c.set("lam.learning_rate=3e-4").unwrap();
        c.set("lam.target=twin").unwrap();
        c.set("lam.idm_encoder_channels=[4, 8]").unwrap();
        c.set("general.frame_stack = 2").unwrap();
        c.set("lam.grad_norm=1.0").unwrap();
        assert_eq!(c.lam.learning_rate, 3e-4);
        assert_eq!(c.lam.target, FdmTarget::Twin);
        assert_eq!(c.lam.idm_encoder_channels, vec![4, 8]);
        assert_eq!(c.general.frame_stack, 2);
        assert_eq!(c.lam.grad_norm, Some(1.0));
        assert_eq!(Config::from_toml(&c.to_toml().unwrap()).unwrap(), c);
    }

    #[test]
    fn bad_keys_and_values_are_named() {
        let mut c = Config::default();
        let err = c.set("lam.learning_rat=1").unwrap_err().to_string();
        assert!(
            err.contains("learning_rat") && err.contains("learning_rate"),
            "{err}"
        );
        let err = c.set("lam.batch_size=big").unwrap_err().to_string();
        assert!(err.contains("batch_size"), "{err}");
        let err = c.set("optim.lr=1").unwrap_err().to_string();
        assert!(err.contains("optim"), "{err}");
        let err = Config::from_toml("[lam]\nlatent_dim = 3\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("latent_dim"), "{err}");
        let err = c.set("lam.target=pixels").unwrap_err().to_string();
        assert!(err.contains("embedding:KEY"), "{err}");
    }

    #[test]
    fn zero_batch_sizes_are_refused_naming_the_key() {
        for key in [
            "lam.batch_size",
            "bc.batch_size",
            "decoder.batch_size",
            "general.frame_stack",
        ] {
            let mut c = Config::default();
            let err = c.set(&format!("{key}=0")).unwrap_err().to_string();
            assert!(err.contains(key) && err.contains("at least 1"), "{err}");
            assert_eq!(c, Config::default(), "a refused --set changes nothing");
            let (section, name) = key.split_once('.').unwrap();
            let err = Config::from_toml(&format!("[{section}]\n{name} = 0\n"))
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{err}");
        }
        // A config built in code is checked when a run opens with it.
        let mut c = Config::default();
        c.bc.batch_size = 0;
        let dir = std::env::temp_dir().join(format!("config-zero-{}", std::process::id()));
        let err = crate::stages::RunDir::open(&dir, &c, false, 1, None)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("bc.batch_size"), "{err}");
        assert!(!dir.exists(), "nothing is written for a refused config");
    }
}
