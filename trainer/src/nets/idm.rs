//! The ResNet inverse dynamics model (LAPO-ResNet and LAPO+VLM).
//!
//! IDM(o_{t-k+1..t}, o_{t+1}) → z_t with `k = frame_stack`. The paper stacks
//! frames only in the IDM, so the past is what lets it tell motion apart
//! from pose; the next frame is appended as the last three channels and the
//! whole `3·(frame_stack + 1)`-channel image goes through one
//! [`ResNetEncoder`] whose head outputs `z` directly. Following the paper
//! (and LAOM) the latent action is continuous: LAPO's vector quantiser is
//! left out.

use tch::{Tensor, nn};

use super::encoder::{ResNetEncoder, ResNetSpec};
use super::{FrameSize, NetError, RGB, check_input, check_min};
use crate::config::Config;

const NET: &str = "IDM";

/// The IDM's trunk from the paper's `idm_encoder_*` keys.
fn spec(c: &Config) -> ResNetSpec {
    ResNetSpec {
        scale: c.lam.idm_encoder_scale,
        channels: c.lam.idm_encoder_channels.clone(),
        num_res_blocks: c.lam.idm_encoder_num_res_blocks,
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
    /// Reads `general.frame_stack`, `lam.latent_action_dim` and the
    /// `lam.idm_encoder_*` keys.
    pub fn new(p: &nn::Path, c: &Config, frame: FrameSize) -> Result<Self, NetError> {
        let frame_stack = c.general.frame_stack as i64;
        check_min(NET, "frame_stack", frame_stack, 1)?;
        check_min(NET, "latent_action_dim", c.lam.latent_action_dim, 1)?;
        frame.check(NET)?;
        let spec = spec(c);
        spec.check(NET, "idm_encoder_")?;
        let input = frame.stacked(frame_stack + 1);
        let encoder = ResNetEncoder::new(p, input, &spec, c.lam.latent_action_dim)?;
        Ok(Idm {
            encoder,
            frame_stack,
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

    fn tiny() -> Config {
        let mut c = Config::default();
        c.lam.latent_action_dim = 6;
        c.lam.idm_encoder_scale = 1;
        c.lam.idm_encoder_channels = vec![2, 2, 4, 4, 4, 4, 8];
        c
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
        let idm = Idm::new(&vs.root(), &Config::default(), FrameSize::square(128)).unwrap();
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
        let mut bad = tiny();
        bad.lam.idm_encoder_channels = vec![4, 0];
        let err = Idm::new(&vs.root(), &bad, FrameSize::square(64)).unwrap_err();
        assert!(err.to_string().contains("idm_encoder_channels"), "{err}");
        let mut bad = tiny();
        bad.general.frame_stack = 0;
        assert!(Idm::new(&vs.root(), &bad, FrameSize::square(64)).is_err());
    }
}
