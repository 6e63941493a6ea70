//! The nets of stages 2 and 3, and the latent-action probe.
//!
//! * [`LatentActor`] (latent BC): the paper always uses a ResNet actor,
//!   `encoder_*` keys, on the same frame stack the IDM sees minus the
//!   future frame, regressing the IDM's `z`.
//! * [`ActionDecoder`]: the paper's "small three-layer MLP" `z → a`, ReLU6
//!   between layers as in LAOM, `hidden_dim` wide. It sees only `z`, so
//!   success depends on what the latent actions encode.
//! * [`ActionProbe`]: `Linear(latent_action_dim, action_dim)`, trained on
//!   `z.detach()` during stage 1; its MSE is the latent-quality metric, and
//!   being linear it measures how plainly `z` encodes the true action.

use serde::{Deserialize, Serialize};
use tch::{Tensor, nn};

use super::encoder::{ResNetEncoder, ResNetSpec};
use super::{FrameSize, NetError, check_input, check_min, init};
use crate::config::Config;

/// The actor's keys from the paper's "Latent behavior cloning" rows.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct ActorConfig {
    pub frame_stack: i64,
    pub latent_action_dim: i64,
    pub encoder_scale: i64,
    pub encoder_num_res_blocks: i64,
    pub encoder_channels: Vec<i64>,
}

impl From<&Config> for ActorConfig {
    fn from(c: &Config) -> Self {
        ActorConfig {
            frame_stack: c.general.frame_stack as i64,
            latent_action_dim: c.lam.latent_action_dim,
            encoder_scale: c.bc.encoder_scale,
            encoder_num_res_blocks: c.bc.encoder_num_res_blocks,
            encoder_channels: c.bc.encoder_channels.clone(),
        }
    }
}

/// The paper's values, as `config.rs` defines them.
impl Default for ActorConfig {
    fn default() -> Self {
        Self::from(&Config::default())
    }
}

/// `frame stack → z`.
#[derive(Debug)]
pub struct LatentActor {
    encoder: ResNetEncoder,
}

impl LatentActor {
    pub fn new(p: &nn::Path, cfg: &ActorConfig, frame: FrameSize) -> Result<Self, NetError> {
        const NET: &str = "latent actor";
        check_min(NET, "frame_stack", cfg.frame_stack, 1)?;
        check_min(NET, "latent_action_dim", cfg.latent_action_dim, 1)?;
        frame.check(NET)?;
        let spec = ResNetSpec {
            scale: cfg.encoder_scale,
            channels: cfg.encoder_channels.clone(),
            num_res_blocks: cfg.encoder_num_res_blocks,
        };
        spec.check(NET, "encoder_")?;
        let input = frame.stacked(cfg.frame_stack);
        Ok(LatentActor {
            encoder: ResNetEncoder::new(p, input, &spec, cfg.latent_action_dim)?,
        })
    }

    /// `obs_stack`: `[B, 3·frame_stack, H, W]` → `[B, latent_action_dim]`.
    pub fn forward(&self, obs_stack: &Tensor) -> Result<Tensor, NetError> {
        let s = self.encoder.input_shape();
        let dims = [None, Some(s.channels), Some(s.height), Some(s.width)];
        check_input(
            "latent actor",
            "obs_stack",
            obs_stack,
            &dims,
            self.encoder.weight(),
        )?;
        self.encoder.forward(obs_stack)
    }
}

/// The decoder's keys from the paper's "Latent actions decoding" rows.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct ActionDecoderConfig {
    pub latent_action_dim: i64,
    pub hidden_dim: i64,
}

impl From<&Config> for ActionDecoderConfig {
    fn from(c: &Config) -> Self {
        ActionDecoderConfig {
            latent_action_dim: c.lam.latent_action_dim,
            hidden_dim: c.decoder.hidden_dim,
        }
    }
}

/// The paper's values, as `config.rs` defines them.
impl Default for ActionDecoderConfig {
    fn default() -> Self {
        Self::from(&Config::default())
    }
}

/// `z → a`: Linear → ReLU6 → Linear → ReLU6 → Linear.
#[derive(Debug)]
pub struct ActionDecoder {
    fc1: nn::Linear,
    fc2: nn::Linear,
    fc3: nn::Linear,
    latent_action_dim: i64,
}

impl ActionDecoder {
    /// `action_dim`: the environment's (4 for MetaWorld).
    pub fn new(p: &nn::Path, cfg: &ActionDecoderConfig, action_dim: i64) -> Result<Self, NetError> {
        const NET: &str = "action decoder";
        check_min(NET, "latent_action_dim", cfg.latent_action_dim, 1)?;
        check_min(NET, "hidden_dim", cfg.hidden_dim, 1)?;
        check_min(NET, "action_dim", action_dim, 1)?;
        let h = cfg.hidden_dim;
        Ok(ActionDecoder {
            fc1: init::linear(p / "fc1", cfg.latent_action_dim, h),
            fc2: init::linear(p / "fc2", h, h),
            fc3: init::linear(p / "fc3", h, action_dim),
            latent_action_dim: cfg.latent_action_dim,
        })
    }

    /// `[B, latent_action_dim]` → `[B, action_dim]`.
    pub fn forward(&self, z: &Tensor) -> Result<Tensor, NetError> {
        let dims = [None, Some(self.latent_action_dim)];
        check_input("action decoder", "z", z, &dims, &self.fc1.ws)?;
        Ok(z.apply(&self.fc1)
            .relu6()
            .apply(&self.fc2)
            .relu6()
            .apply(&self.fc3))
    }
}

/// The linear action probe, `Linear(latent_action_dim, action_dim)`.
#[derive(Debug)]
pub struct ActionProbe {
    linear: nn::Linear,
    latent_action_dim: i64,
}

impl ActionProbe {
    /// Its only paper key is `latent_action_dim`, so it takes the sizes
    /// directly; `probe_learning_rate` belongs to its optimiser.
    pub fn new(p: &nn::Path, latent_action_dim: i64, action_dim: i64) -> Result<Self, NetError> {
        const NET: &str = "action probe";
        check_min(NET, "latent_action_dim", latent_action_dim, 1)?;
        check_min(NET, "action_dim", action_dim, 1)?;
        Ok(ActionProbe {
            linear: init::linear(p / "linear", latent_action_dim, action_dim),
            latent_action_dim,
        })
    }

    /// `[B, latent_action_dim]` → `[B, action_dim]`. Pass `z.detach()`:
    /// the probe must measure `z`, not shape it.
    pub fn forward(&self, z: &Tensor) -> Result<Tensor, NetError> {
        let dims = [None, Some(self.latent_action_dim)];
        check_input("action probe", "z", z, &dims, &self.linear.ws)?;
        Ok(z.apply(&self.linear))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::num_parameters;
    use crate::nets::test_util::{assert_all_grads_nonzero, frames, randn};
    use tch::Device;

    fn tiny_actor() -> ActorConfig {
        ActorConfig {
            latent_action_dim: 6,
            encoder_scale: 1,
            encoder_channels: vec![2, 2, 4, 4, 4, 4, 8],
            ..Default::default()
        }
    }

    #[test]
    fn defaults_are_the_papers() {
        let actor: ActorConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(actor, ActorConfig::default());
        assert_eq!((actor.encoder_scale, actor.encoder_num_res_blocks), (5, 1));
        assert_eq!(actor.encoder_channels, [16, 16, 32, 32, 128, 128, 256]);
        let decoder: ActionDecoderConfig = serde_json::from_str("{}").unwrap();
        assert_eq!((decoder.latent_action_dim, decoder.hidden_dim), (128, 128));
    }

    #[test]
    fn actor_shapes_at_64_and_128_px() {
        for side in [64, 128] {
            let vs = nn::VarStore::new(Device::Cpu);
            let actor =
                LatentActor::new(&vs.root(), &tiny_actor(), FrameSize::square(side)).unwrap();
            assert_eq!(actor.forward(&frames(3, 12, side)).unwrap().size(), [3, 6]);
            // The actor sees no future frame: an IDM-sized input is refused.
            assert!(actor.forward(&frames(3, 15, side)).is_err());
        }
    }

    #[test]
    fn decoder_and_probe_shapes_and_sizes() {
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = ActionDecoderConfig::default();
        let decoder = ActionDecoder::new(&(vs.root() / "decoder"), &cfg, 4).unwrap();
        assert_eq!(decoder.forward(&randn(&[5, 128])).unwrap().size(), [5, 4]);
        // Three layers: 128·128+128, 128·128+128, 128·4+4.
        assert_eq!(num_parameters(&vs), 2 * (128 * 128 + 128) + 128 * 4 + 4);

        let vs = nn::VarStore::new(Device::Cpu);
        let probe = ActionProbe::new(&vs.root(), 128, 4).unwrap();
        assert_eq!(probe.forward(&randn(&[5, 128])).unwrap().size(), [5, 4]);
        assert_eq!(num_parameters(&vs), 128 * 4 + 4);
        assert!(probe.forward(&randn(&[5, 64])).is_err());
    }

    #[test]
    fn probe_is_linear() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let probe = ActionProbe::new(&vs.root(), 8, 4).unwrap();
        let (a, b) = (randn(&[3, 8]), randn(&[3, 8]));
        let f = |x: &Tensor| probe.forward(x).unwrap();
        // Zero bias at init, so f(a + b) = f(a) + f(b).
        let diff = (f(&(&a + &b)) - f(&a) - f(&b)).abs().max();
        assert!(diff.double_value(&[]) < 1e-5);
    }

    #[test]
    fn gradients_reach_every_parameter() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = LatentActor::new(&vs.root(), &tiny_actor(), FrameSize::square(64)).unwrap();
        assert_all_grads_nonzero(&vs, &actor.forward(&frames(4, 12, 64)).unwrap());

        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = ActionDecoderConfig {
            latent_action_dim: 6,
            hidden_dim: 16,
        };
        let decoder = ActionDecoder::new(&vs.root(), &cfg, 4).unwrap();
        assert_all_grads_nonzero(&vs, &decoder.forward(&randn(&[8, 6])).unwrap());

        let vs = nn::VarStore::new(Device::Cpu);
        let probe = ActionProbe::new(&vs.root(), 6, 4).unwrap();
        assert_all_grads_nonzero(&vs, &probe.forward(&randn(&[8, 6])).unwrap());
    }

    #[test]
    fn bad_configs_are_errors() {
        let vs = nn::VarStore::new(Device::Cpu);
        let bad = ActorConfig {
            encoder_num_res_blocks: -1,
            ..tiny_actor()
        };
        let err = LatentActor::new(&vs.root(), &bad, FrameSize::square(64)).unwrap_err();
        assert!(err.to_string().contains("encoder_num_res_blocks"), "{err}");
        let bad = ActionDecoderConfig {
            hidden_dim: 0,
            ..Default::default()
        };
        assert!(ActionDecoder::new(&vs.root(), &bad, 4).is_err());
        assert!(ActionProbe::new(&vs.root(), 128, 0).is_err());
    }
}
