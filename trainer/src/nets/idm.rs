//! The ResNet inverse dynamics model (LAPO-ResNet and LAPO+VLM).
//!
//! IDM(o_{t-k+1..t}, o_{t+1}) → z_t with `k = frame_stack`. The paper stacks
//! frames only in the IDM, so the past is what lets it tell motion apart
//! from pose; the next frame is appended as the last three channels and the
//! whole `3·(frame_stack + 1)`-channel image goes through one
//! [`ResNetEncoder`] whose head outputs `z` directly. Following the paper
//! (and LAOM) the latent action is continuous: LAPO's vector quantiser is
//! left out.

use serde::{Deserialize, Serialize};
use tch::{Tensor, nn};

use super::encoder::{ResNetEncoder, ResNetSpec};
use super::{FrameSize, NetError, RGB, check_input, check_min};
use crate::config::Config;

const NET: &str = "IDM";

/// The IDM's keys from the paper's LAPO-ResNet / LAPO+VLM tables.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct IdmConfig {
    pub frame_stack: i64,
    pub latent_action_dim: i64,
    pub idm_encoder_scale: i64,
    pub idm_encoder_num_res_blocks: i64,
    pub idm_encoder_channels: Vec<i64>,
}

impl From<&Config> for IdmConfig {
    fn from(c: &Config) -> Self {
        IdmConfig {
            frame_stack: c.general.frame_stack as i64,
            latent_action_dim: c.lam.latent_action_dim,
            idm_encoder_scale: c.lam.idm_encoder_scale,
            idm_encoder_num_res_blocks: c.lam.idm_encoder_num_res_blocks,
            idm_encoder_channels: c.lam.idm_encoder_channels.clone(),
        }
    }
}

/// The paper's values, as `config.rs` defines them.
impl Default for IdmConfig {
    fn default() -> Self {
        Self::from(&Config::default())
    }
}

impl IdmConfig {
    fn spec(&self) -> ResNetSpec {
        ResNetSpec {
            scale: self.idm_encoder_scale,
            channels: self.idm_encoder_channels.clone(),
            num_res_blocks: self.idm_encoder_num_res_blocks,
        }
    }
}

/// `(frame stack, next frame) → z`.
#[derive(Debug)]
pub struct Idm {
    encoder: ResNetEncoder,
    frame_stack: i64,
    frame: FrameSize,
}

impl Idm {
    pub fn new(p: &nn::Path, cfg: &IdmConfig, frame: FrameSize) -> Result<Self, NetError> {
        check_min(NET, "frame_stack", cfg.frame_stack, 1)?;
        check_min(NET, "latent_action_dim", cfg.latent_action_dim, 1)?;
        frame.check(NET)?;
        let spec = cfg.spec();
        spec.check(NET, "idm_encoder_")?;
        let input = frame.stacked(cfg.frame_stack + 1);
        let encoder = ResNetEncoder::new(p, input, &spec, cfg.latent_action_dim)?;
        Ok(Idm {
            encoder,
            frame_stack: cfg.frame_stack,
            frame,
        })
    }

    /// `obs_stack`: `[B, 3·frame_stack, H, W]` (o_{t-k+1} … o_t), `next_obs`:
    /// `[B, 3, H, W]` (o_{t+1}) → `z`: `[B, latent_action_dim]`.
    pub fn forward(&self, obs_stack: &Tensor, next_obs: &Tensor) -> Result<Tensor, NetError> {
        let (h, w) = (Some(self.frame.height), Some(self.frame.width));
        let like = self.encoder.weight();
        let stack = [None, Some(RGB * self.frame_stack), h, w];
        let batch = check_input(NET, "obs_stack", obs_stack, &stack, like)?;
        let next = [Some(batch), Some(RGB), h, w];
        check_input(NET, "next_obs", next_obs, &next, like)?;
        self.encoder
            .forward(&Tensor::cat(&[obs_stack, next_obs], 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::num_parameters;
    use crate::nets::test_util::{assert_all_grads_nonzero, frames};
    use tch::Device;

    fn tiny() -> IdmConfig {
        IdmConfig {
            latent_action_dim: 6,
            idm_encoder_scale: 1,
            idm_encoder_channels: vec![2, 2, 4, 4, 4, 4, 8],
            ..Default::default()
        }
    }

    #[test]
    fn defaults_are_the_papers() {
        let cfg: IdmConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(cfg, IdmConfig::default());
        assert_eq!(cfg.frame_stack, 4);
        assert_eq!(cfg.latent_action_dim, 128);
        assert_eq!(cfg.idm_encoder_scale, 5);
        assert_eq!(cfg.idm_encoder_num_res_blocks, 1);
        assert_eq!(cfg.idm_encoder_channels, [16, 16, 32, 32, 128, 128, 256]);
        let json = serde_json::to_value(&cfg).unwrap();
        assert!(json.get("idm_encoder_channels").is_some(), "{json}");
    }

    #[test]
    fn tiny_idm_shapes_at_64_and_128_px() {
        for side in [64, 128] {
            let vs = nn::VarStore::new(Device::Cpu);
            let idm = Idm::new(&vs.root(), &tiny(), FrameSize::square(side)).unwrap();
            let z = idm
                .forward(&frames(3, 12, side), &frames(3, 3, side))
                .unwrap();
            assert_eq!(z.size(), [3, 6], "{side} px");
        }
    }

    #[test]
    fn paper_default_idm_at_128_px() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let idm = Idm::new(&vs.root(), &IdmConfig::default(), FrameSize::square(128)).unwrap();
        let z = tch::no_grad(|| {
            idm.forward(&frames(2, 12, 128), &frames(2, 3, 128))
                .unwrap()
        });
        assert_eq!(z.size(), [2, 128]);
        // 15 input channels, widths 5·[16, 16, 32, 32, 128, 128, 256], one
        // residual block per stage, 1×1×1280 → 128 head.
        let conv = |i: i64, o: i64| i * o * 9 + o;
        let widths = [80, 80, 160, 160, 640, 640, 1280];
        let mut expected = 0;
        let mut prev = 15;
        for w in widths {
            expected += conv(prev, w) + 2 * conv(w, w);
            prev = w;
        }
        expected += 1280 * 128 + 128;
        let count = num_parameters(&vs);
        eprintln!("paper-default IDM at 128 px: {count} parameters");
        assert_eq!(count, expected);
    }

    #[test]
    fn z_depends_on_the_next_frame_and_the_stack() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let idm = Idm::new(&vs.root(), &tiny(), FrameSize::square(64)).unwrap();
        let (stack, next) = (frames(2, 12, 64), frames(2, 3, 64));
        let z = idm.forward(&stack, &next).unwrap();
        let z_next = idm.forward(&stack, &frames(2, 3, 64)).unwrap();
        let z_stack = idm.forward(&frames(2, 12, 64), &next).unwrap();
        assert!((&z - z_next).abs().max().double_value(&[]) > 1e-6);
        assert!((z - z_stack).abs().max().double_value(&[]) > 1e-6);
    }

    #[test]
    fn gradients_reach_every_parameter() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let idm = Idm::new(&vs.root(), &tiny(), FrameSize::square(64)).unwrap();
        let z = idm.forward(&frames(4, 12, 64), &frames(4, 3, 64)).unwrap();
        assert_all_grads_nonzero(&vs, &z);
    }

    #[test]
    fn wrong_inputs_and_configs_are_errors() {
        let vs = nn::VarStore::new(Device::Cpu);
        let idm = Idm::new(&vs.root(), &tiny(), FrameSize::square(64)).unwrap();
        // Three stacked frames instead of four, a batch mismatch, a wrong size.
        assert!(idm.forward(&frames(2, 9, 64), &frames(2, 3, 64)).is_err());
        assert!(idm.forward(&frames(2, 12, 64), &frames(3, 3, 64)).is_err());
        assert!(
            idm.forward(&frames(2, 12, 128), &frames(2, 3, 128))
                .is_err()
        );
        let bad = IdmConfig {
            idm_encoder_channels: vec![4, 0],
            ..tiny()
        };
        let err = Idm::new(&vs.root(), &bad, FrameSize::square(64)).unwrap_err();
        assert!(err.to_string().contains("idm_encoder_channels"), "{err}");
        let bad = IdmConfig {
            frame_stack: 0,
            ..tiny()
        };
        assert!(Idm::new(&vs.root(), &bad, FrameSize::square(64)).is_err());
    }
}
