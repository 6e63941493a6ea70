//! The nets of stages 2 and 3, and the latent-action probe.
//!
//! * [`PixelActor`] (latent BC): the paper always uses a ResNet actor,
//!   `encoder_*` keys, on the same frame stack the IDM sees minus the
//!   future frame, regressing the IDM's `z`; with action outputs it is the
//!   success ladder's ceiling, BC on the true actions.
//! * [`ActionDecoder`]: the paper's "small three-layer MLP" `z → a`, ReLU6
//!   between layers as in LAOM, `hidden_dim` wide. It sees only `z`, so
//!   success depends on what the latent actions encode.
//! * [`ActionProbe`]: `Linear(latent_action_dim, action_dim)`, trained on
//!   `z.detach()` during stage 1; its MSE is the latent-quality metric, and
//!   being linear it measures how plainly `z` encodes the true action.

use tch::{Tensor, nn};

use super::encoder::{ResNetEncoder, ResNetSpec};
use super::{FrameSize, NetError, check_input, check_min, init};
use crate::config::Config;

/// `frame stack → z` (latent BC) or `frame stack → a` (BC on the true
/// actions, the success ladder's ceiling): the same ResNet on the same
/// inputs, so the ceiling differs from latent BC only in its targets.
#[derive(Debug)]
pub struct PixelActor {
    encoder: ResNetEncoder,
}

impl PixelActor {
    /// The latent actor: reads `general.frame_stack`, `lam.latent_action_dim`
    /// and the paper's "Latent behavior cloning" keys `bc.encoder_*`.
    pub fn latent(p: &nn::Path, c: &Config, frame: FrameSize) -> Result<Self, NetError> {
        check_min(
            "latent actor",
            "latent_action_dim",
            c.lam.latent_action_dim,
            1,
        )?;
        Self::build("latent actor", p, c, frame, c.lam.latent_action_dim)
    }

    /// The true-action actor, `action_dim` outputs, with the latent actor's
    /// keys.
    pub fn actions(
        p: &nn::Path,
        c: &Config,
        frame: FrameSize,
        action_dim: i64,
    ) -> Result<Self, NetError> {
        check_min("action actor", "action_dim", action_dim, 1)?;
        Self::build("action actor", p, c, frame, action_dim)
    }

    fn build(
        net: &'static str,
        p: &nn::Path,
        c: &Config,
        frame: FrameSize,
        outputs: i64,
    ) -> Result<Self, NetError> {
        let frame_stack = c.general.frame_stack as i64;
        check_min(net, "frame_stack", frame_stack, 1)?;
        frame.check(net)?;
        let spec = ResNetSpec {
            scale: c.bc.encoder_scale,
            channels: c.bc.encoder_channels.clone(),
            num_res_blocks: c.bc.encoder_num_res_blocks,
        };
        spec.check(net, "encoder_")?;
        let input = frame.stacked(frame_stack);
        Ok(PixelActor {
            encoder: ResNetEncoder::new(p, input, &spec, outputs)?,
        })
    }

    /// `obs_stack`: `[B, 3·frame_stack, H, W]` → `[B, outputs]`.
    pub fn forward(&self, obs_stack: &Tensor) -> Result<Tensor, NetError> {
        let s = self.encoder.input_shape();
        let dims = [None, Some(s.channels), Some(s.height), Some(s.width)];
        check_input(
            "actor",
            "obs_stack",
            obs_stack,
            &dims,
            self.encoder.weight(),
        )?;
        self.encoder.forward(obs_stack)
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
    /// `action_dim`: the environment's (4 for MetaWorld). Reads
    /// `lam.latent_action_dim` and the paper's "Latent actions decoding" key
    /// `decoder.hidden_dim`.
    pub fn new(p: &nn::Path, c: &Config, action_dim: i64) -> Result<Self, NetError> {
        const NET: &str = "action decoder";
        let latent_action_dim = c.lam.latent_action_dim;
        check_min(NET, "latent_action_dim", latent_action_dim, 1)?;
        check_min(NET, "hidden_dim", c.decoder.hidden_dim, 1)?;
        check_min(NET, "action_dim", action_dim, 1)?;
        let h = c.decoder.hidden_dim;
        Ok(ActionDecoder {
            fc1: init::linear(p / "fc1", latent_action_dim, h),
            fc2: init::linear(p / "fc2", h, h),
            fc3: init::linear(p / "fc3", h, action_dim),
            latent_action_dim,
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

    fn tiny_actor() -> Config {
        let mut c = Config::default();
        c.lam.latent_action_dim = 6;
        c.bc.encoder_scale = 1;
        c.bc.encoder_channels = vec![2, 2, 4, 4, 4, 4, 8];
        c
    }

    fn tiny_decoder() -> Config {
        let mut c = Config::default();
        c.lam.latent_action_dim = 6;
        c.decoder.hidden_dim = 16;
        c
    }

    #[test]
    fn actor_shapes_at_64_and_128_px() {
        for side in [64, 128] {
            let vs = nn::VarStore::new(Device::Cpu);
            let actor =
                PixelActor::latent(&vs.root(), &tiny_actor(), FrameSize::square(side)).unwrap();
            assert_eq!(actor.forward(&frames(3, 12, side)).unwrap().size(), [3, 6]);
            // The actor sees no future frame: an IDM-sized input is refused.
            assert!(actor.forward(&frames(3, 15, side)).is_err());
            // The ladder's ceiling: the same net with one output per action.
            let vs = nn::VarStore::new(Device::Cpu);
            let actions =
                PixelActor::actions(&vs.root(), &tiny_actor(), FrameSize::square(side), 4).unwrap();
            assert_eq!(
                actions.forward(&frames(3, 12, side)).unwrap().size(),
                [3, 4]
            );
        }
    }

    #[test]
    fn decoder_and_probe_shapes_and_sizes() {
        let vs = nn::VarStore::new(Device::Cpu);
        let decoder = ActionDecoder::new(&(vs.root() / "decoder"), &Config::default(), 4).unwrap();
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
        let actor = PixelActor::latent(&vs.root(), &tiny_actor(), FrameSize::square(64)).unwrap();
        assert_all_grads_nonzero(&vs, &actor.forward(&frames(4, 12, 64)).unwrap());

        let vs = nn::VarStore::new(Device::Cpu);
        let decoder = ActionDecoder::new(&vs.root(), &tiny_decoder(), 4).unwrap();
        assert_all_grads_nonzero(&vs, &decoder.forward(&randn(&[8, 6])).unwrap());

        let vs = nn::VarStore::new(Device::Cpu);
        let probe = ActionProbe::new(&vs.root(), 6, 4).unwrap();
        assert_all_grads_nonzero(&vs, &probe.forward(&randn(&[8, 6])).unwrap());
    }

    #[test]
    fn bad_configs_are_errors() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut bad = tiny_actor();
        bad.bc.encoder_num_res_blocks = -1;
        let err = PixelActor::latent(&vs.root(), &bad, FrameSize::square(64)).unwrap_err();
        assert!(err.to_string().contains("encoder_num_res_blocks"), "{err}");
        let mut bad = tiny_decoder();
        bad.decoder.hidden_dim = 0;
        assert!(ActionDecoder::new(&vs.root(), &bad, 4).is_err());
        assert!(ActionProbe::new(&vs.root(), 128, 0).is_err());
    }
}
