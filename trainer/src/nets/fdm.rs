//! Forward dynamics models: FDM(o_t, z_t) → target_{t+1}.
//!
//! [`PixelFdm`] predicts the next frame (LAPO, and LAPO-Twin where the
//! target is the clean twin frame). It follows LAOM's convolutional
//! encoder–decoder rather than LAPO's U-Net: a ResNet trunk
//! (`fdm_encoder_*`) encodes the observation down to its bottleneck (1×1 at
//! the paper's sizes), `z` is projected linearly to a bottleneck-sized map
//! and concatenated along the channels, and a mirrored stack of
//! transposed-conv stages decodes back to pixels. Without U-Net skips all
//! information about the next frame must pass through the bottleneck, where
//! `z` enters, so the decoder cannot copy o_t's pixels around the latent
//! action; LAPO's U-Net also injected `z` at its input and bottleneck to
//! the same end. The output goes through `tanh`: targets are frames scaled
//! to [-1, 1].
//!
//! [`LatentFdm`] predicts an embedding (LAPO+VLM): LAOM's latent head of
//! transformer-style MLP blocks `x → LayerNorm(x + W2·ReLU6(W1·x))`, with
//! `z` concatenated again before every block so that the action cannot be
//! washed out by depth.

use tch::Tensor;
use tch::nn::{self, Module};

use super::encoder::{ResNetSpec, ResNetTrunk, ResidualBlock, apply_all, residual_blocks};
use super::{FrameSize, ImageShape, NetError, RGB, check_input, check_min, init};
use crate::config::Config;

/// The pixel FDM's trunk from the paper's `fdm_encoder_*` keys.
fn spec(c: &Config) -> ResNetSpec {
    ResNetSpec {
        scale: c.lam.fdm_encoder_scale,
        channels: c.lam.fdm_encoder_channels.clone(),
        num_res_blocks: c.lam.fdm_encoder_num_res_blocks,
    }
}

/// A stride-2 transposed conv that undoes one encoder stage exactly.
///
/// Where the encoder halved an even side this is LAOM's 2×2 stride-2
/// kernel. Otherwise (odd sides, or the 1 → 1 stage a 64 px input meets at
/// the bottom of seven stages) it is a 3×3 kernel with padding 1, whose
/// output `2n − 1 + output_padding` hits the encoder's side for the
/// per-axis output padding 0 or 1; tch's `ConvTranspose2D` takes a single
/// output padding for both axes, hence the hand-made layer.
#[derive(Debug)]
struct UpConv {
    weight: Tensor,
    bias: Tensor,
    padding: i64,
    output_padding: [i64; 2],
}

impl UpConv {
    fn new(
        p: &nn::Path,
        in_channels: i64,
        out_channels: i64,
        from: ImageShape,
        to: ImageShape,
    ) -> Self {
        let doubles = to.height == 2 * from.height && to.width == 2 * from.width;
        let (kernel, padding, output_padding) = if doubles {
            (2, 0, [0, 0])
        } else {
            (
                3,
                1,
                [
                    to.height - (2 * from.height - 1),
                    to.width - (2 * from.width - 1),
                ],
            )
        };
        UpConv {
            weight: init::orthogonal_var(p, "weight", &[in_channels, out_channels, kernel, kernel]),
            bias: p.var("bias", &[out_channels], init::BIAS_INIT),
            padding,
            output_padding,
        }
    }
}

impl Module for UpConv {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.conv_transpose2d(
            &self.weight,
            Some(&self.bias),
            [2, 2],
            [self.padding, self.padding],
            self.output_padding,
            1,
            [1, 1],
        )
    }
}

#[derive(Debug)]
struct DecoderStage {
    up: UpConv,
    blocks: Vec<ResidualBlock>,
}

/// `(observation, z) → next frame` in pixels.
#[derive(Debug)]
pub struct PixelFdm {
    encoder: ResNetTrunk,
    act_proj: nn::Linear,
    decoder: Vec<DecoderStage>,
    out: nn::Conv2D,
    input: ImageShape,
    bottleneck: ImageShape,
    latent_action_dim: i64,
}

impl PixelFdm {
    /// `input_frames` is how many stacked frames the observation holds: 1
    /// in the paper ("FDM uses only the current frame"), `frame_stack` to
    /// give it the IDM's stack. Reads `lam.latent_action_dim` and the
    /// `lam.fdm_encoder_*` keys.
    pub fn new(
        p: &nn::Path,
        c: &Config,
        frame: FrameSize,
        input_frames: i64,
    ) -> Result<Self, NetError> {
        const NET: &str = "pixel FDM";
        let latent_action_dim = c.lam.latent_action_dim;
        check_min(NET, "latent_action_dim", latent_action_dim, 1)?;
        check_min(NET, "input_frames", input_frames, 1)?;
        frame.check(NET)?;
        let spec = spec(c);
        spec.check(NET, "fdm_encoder_")?;

        let input = frame.stacked(input_frames);
        let encoder = ResNetTrunk::new(&(p / "encoder"), input, &spec);
        let bottleneck = encoder.output_shape();
        let act_proj = init::linear(p / "act_proj", latent_action_dim, bottleneck.numel());

        // Decoder stage i undoes encoder stage n-1-i: from that stage's
        // output size to its input size, to that stage's width.
        let shapes = encoder.shapes();
        let widths: Vec<i64> = spec.widths().collect();
        let n = widths.len();
        let mut in_channels = 2 * bottleneck.channels;
        let mut decoder = Vec::with_capacity(n);
        for i in 0..n {
            let k = n - 1 - i;
            let sp = p / format!("decoder{i}");
            decoder.push(DecoderStage {
                up: UpConv::new(
                    &(&sp / "up"),
                    in_channels,
                    widths[k],
                    shapes[k + 1],
                    shapes[k],
                ),
                blocks: residual_blocks(&sp, widths[k], spec.num_res_blocks),
            });
            in_channels = widths[k];
        }
        let out = init::conv2d(p / "out", widths[0], RGB, 1, 1, 0);
        Ok(PixelFdm {
            encoder,
            act_proj,
            decoder,
            out,
            input,
            bottleneck,
            latent_action_dim,
        })
    }

    /// `obs`: `[B, 3·input_frames, H, W]`, `z`: `[B, latent_action_dim]` →
    /// `[B, 3, H, W]` in [-1, 1].
    pub fn forward(&self, obs: &Tensor, z: &Tensor) -> Result<Tensor, NetError> {
        const NET: &str = "pixel FDM";
        let s = self.input;
        let obs_dims = [None, Some(s.channels), Some(s.height), Some(s.width)];
        let batch = check_input(NET, "obs", obs, &obs_dims, &self.act_proj.ws)?;
        let z_dims = [Some(batch), Some(self.latent_action_dim)];
        check_input(NET, "z", z, &z_dims, &self.act_proj.ws)?;

        let b = self.bottleneck;
        let features = self.encoder.forward(obs);
        let action = z
            .apply(&self.act_proj)
            .reshape([batch, b.channels, b.height, b.width]);
        let mut x = Tensor::cat(&[features, action], 1);
        for stage in &self.decoder {
            x = apply_all(x.apply(&stage.up), &stage.blocks);
        }
        Ok(x.relu6().apply(&self.out).tanh())
    }
}

/// `x → LayerNorm(x + W2·ReLU6(W1·x))`, W1: `d → expand·d`, W2 back to `d`.
#[derive(Debug)]
struct MlpBlock {
    fc1: nn::Linear,
    fc2: nn::Linear,
    norm: nn::LayerNorm,
}

impl MlpBlock {
    fn new(p: &nn::Path, dim: i64, expand: i64) -> Self {
        MlpBlock {
            fc1: init::linear(p / "fc1", dim, expand * dim),
            fc2: init::linear(p / "fc2", expand * dim, dim),
            norm: nn::layer_norm(p / "norm", vec![dim], Default::default()),
        }
    }
}

impl Module for MlpBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        (x + x.apply(&self.fc1).relu6().apply(&self.fc2)).apply(&self.norm)
    }
}

/// `(embedding of o_t, z) → predicted embedding of o_{t+1}`.
///
/// Layer `i` is `block_i(proj_i([x, z]))` with `x` the input embedding for
/// `i = 0` and the previous block's output after; a final linear map gives
/// `target_dim`.
#[derive(Debug)]
pub struct LatentFdm {
    projs: Vec<nn::Linear>,
    blocks: Vec<MlpBlock>,
    out: nn::Linear,
    input_dim: i64,
    latent_action_dim: i64,
}

impl LatentFdm {
    /// `input_dim`: size of the o_t representation fed in (the VLM
    /// embedding of o_t, or an encoder's output); `target_dim`: size of the
    /// embedding to predict. Reads `lam.latent_action_dim`,
    /// `lam.fdm_hidden_dim`, `lam.fdm_num_layers` and `lam.fdm_expand`.
    pub fn new(
        p: &nn::Path,
        c: &Config,
        input_dim: i64,
        target_dim: i64,
    ) -> Result<Self, NetError> {
        const NET: &str = "latent FDM";
        let cfg = &c.lam;
        check_min(NET, "latent_action_dim", cfg.latent_action_dim, 1)?;
        check_min(NET, "fdm_hidden_dim", cfg.fdm_hidden_dim, 1)?;
        check_min(NET, "fdm_num_layers", cfg.fdm_num_layers, 1)?;
        check_min(NET, "fdm_expand", cfg.fdm_expand, 1)?;
        check_min(NET, "input_dim", input_dim, 1)?;
        check_min(NET, "target_dim", target_dim, 1)?;
        let d = cfg.fdm_hidden_dim;
        let mut projs = Vec::new();
        let mut blocks = Vec::new();
        for i in 0..cfg.fdm_num_layers {
            let from = if i == 0 { input_dim } else { d };
            projs.push(init::linear(
                p / format!("proj{i}"),
                from + cfg.latent_action_dim,
                d,
            ));
            blocks.push(MlpBlock::new(&(p / format!("block{i}")), d, cfg.fdm_expand));
        }
        Ok(LatentFdm {
            projs,
            blocks,
            out: init::linear(p / "out", d, target_dim),
            input_dim,
            latent_action_dim: cfg.latent_action_dim,
        })
    }

    /// `obs`: `[B, input_dim]`, `z`: `[B, latent_action_dim]` → `[B, target_dim]`.
    pub fn forward(&self, obs: &Tensor, z: &Tensor) -> Result<Tensor, NetError> {
        const NET: &str = "latent FDM";
        let like = &self.out.ws;
        let batch = check_input(NET, "obs", obs, &[None, Some(self.input_dim)], like)?;
        check_input(
            NET,
            "z",
            z,
            &[Some(batch), Some(self.latent_action_dim)],
            like,
        )?;
        let mut x = obs.shallow_clone();
        for (proj, block) in self.projs.iter().zip(&self.blocks) {
            x = Tensor::cat(&[&x, z], 1).apply(proj).apply(block);
        }
        Ok(x.apply(&self.out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use crate::nets::num_parameters;
    use crate::nets::test_util::{assert_all_grads_nonzero, frames, randn};
    use tch::{Device, Kind};

    /// Per-row mean and variance over the last dim, for the tests' LayerNorm check.
    fn row_moments(x: &Tensor) -> (f64, f64) {
        let mean = x.mean_dim(-1, false, Kind::Float);
        let var = x.var_dim(-1, false, false);
        (
            mean.abs().max().double_value(&[]),
            (var - 1.0).abs().max().double_value(&[]),
        )
    }

    fn tiny() -> Config {
        let mut c = Config::preset(Preset::LapoResnet);
        c.lam.latent_action_dim = 6;
        c.lam.fdm_encoder_channels = vec![2, 2, 4, 4, 4, 4, 8];
        c
    }

    fn tiny_latent() -> Config {
        let mut c = Config::preset(Preset::LapoVlm);
        c.lam.latent_action_dim = 6;
        c.lam.fdm_hidden_dim = 16;
        c.lam.fdm_num_layers = 3;
        c.lam.fdm_expand = 2;
        c
    }

    #[test]
    fn the_presets_hold_the_papers_fdm_keys() {
        let pixel = Config::preset(Preset::LapoResnet).lam;
        assert_eq!(pixel.latent_action_dim, 128);
        assert_eq!(pixel.fdm_encoder_scale, 1);
        assert_eq!(pixel.fdm_encoder_num_res_blocks, 1);
        assert_eq!(pixel.fdm_encoder_channels, [16, 16, 32, 32, 128, 128, 256]);
        let latent = Config::preset(Preset::LapoVlm).lam;
        assert_eq!(
            (
                latent.fdm_hidden_dim,
                latent.fdm_num_layers,
                latent.fdm_expand
            ),
            (1024, 4, 4)
        );
    }

    #[test]
    fn pixel_fdm_shapes_at_64_and_128_px() {
        for side in [64, 128] {
            for input_frames in [1, 4] {
                let vs = nn::VarStore::new(Device::Cpu);
                let fdm = PixelFdm::new(&vs.root(), &tiny(), FrameSize::square(side), input_frames)
                    .unwrap();
                let obs = frames(2, 3 * input_frames, side);
                let y = fdm.forward(&obs, &randn(&[2, 6])).unwrap();
                assert_eq!(
                    y.size(),
                    [2, 3, side, side],
                    "{side} px, {input_frames} frames"
                );
                assert!(y.abs().max().double_value(&[]) <= 1.0);
            }
        }
    }

    #[test]
    fn pixel_fdm_restores_odd_and_non_square_sizes() {
        for frame in [
            FrameSize::square(100),
            FrameSize {
                height: 64,
                width: 48,
            },
        ] {
            let vs = nn::VarStore::new(Device::Cpu);
            let fdm = PixelFdm::new(&vs.root(), &tiny(), frame, 1).unwrap();
            let obs = Tensor::rand(
                [1, 3, frame.height, frame.width],
                (Kind::Float, Device::Cpu),
            );
            let y = fdm.forward(&obs, &randn(&[1, 6])).unwrap();
            assert_eq!(y.size(), [1, 3, frame.height, frame.width]);
        }
    }

    #[test]
    fn paper_default_pixel_fdm_parameter_count_at_128_px() {
        let conv = |i: i64, o: i64| i * o * 9 + o;
        let up = |i: i64, o: i64| i * o * 4 + o;
        let widths = [16, 16, 32, 32, 128, 128, 256];
        // The paper's FDM sees one frame.
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = Config::preset(Preset::LapoResnet);
        PixelFdm::new(&vs.root(), &cfg, FrameSize::square(128), 1).unwrap();
        let mut expected = 0;
        let mut prev = 3;
        for w in widths {
            expected += conv(prev, w) + 2 * conv(w, w);
            prev = w;
        }
        expected += 128 * 256 + 256; // z → 256×1×1
        let mut prev = 2 * 256;
        for &w in widths.iter().rev() {
            expected += up(prev, w) + 2 * conv(w, w);
            prev = w;
        }
        expected += 16 * 3 + 3; // 1×1 conv to RGB
        let count = num_parameters(&vs);
        eprintln!("paper-default pixel FDM at 128 px, 1 input frame: {count} parameters");
        assert_eq!(count, expected);
    }

    #[test]
    fn pixel_prediction_depends_on_z_and_obs() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let fdm = PixelFdm::new(&vs.root(), &tiny(), FrameSize::square(64), 1).unwrap();
        let (obs, z) = (frames(2, 3, 64), randn(&[2, 6]));
        let y = fdm.forward(&obs, &z).unwrap();
        let y_z = fdm.forward(&obs, &randn(&[2, 6])).unwrap();
        let y_obs = fdm.forward(&frames(2, 3, 64), &z).unwrap();
        assert!((&y - y_z).abs().max().double_value(&[]) > 1e-6);
        assert!((y - y_obs).abs().max().double_value(&[]) > 1e-6);
    }

    #[test]
    fn pixel_fdm_gradients_reach_every_parameter() {
        // 64 px uses both up-convs: 3×3 for the 1 → 1 stage, 2×2 for the rest.
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let fdm = PixelFdm::new(&vs.root(), &tiny(), FrameSize::square(64), 1).unwrap();
        assert_eq!(fdm.decoder[0].up.weight.size()[2], 3);
        assert_eq!(fdm.decoder[1].up.weight.size()[2], 2);
        let y = fdm.forward(&frames(3, 3, 64), &randn(&[3, 6])).unwrap();
        assert_all_grads_nonzero(&vs, &y);
    }

    #[test]
    fn pixel_fdm_rejects_wrong_inputs() {
        let vs = nn::VarStore::new(Device::Cpu);
        let fdm = PixelFdm::new(&vs.root(), &tiny(), FrameSize::square(64), 1).unwrap();
        assert!(fdm.forward(&frames(2, 12, 64), &randn(&[2, 6])).is_err());
        assert!(fdm.forward(&frames(2, 3, 64), &randn(&[2, 7])).is_err());
        assert!(fdm.forward(&frames(2, 3, 64), &randn(&[1, 6])).is_err());
        assert!(PixelFdm::new(&vs.root(), &tiny(), FrameSize::square(64), 0).is_err());
    }

    #[test]
    fn latent_fdm_shapes_and_gradients() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let fdm = LatentFdm::new(&vs.root(), &tiny_latent(), 12, 10).unwrap();
        let y = fdm.forward(&randn(&[5, 12]), &randn(&[5, 6])).unwrap();
        assert_eq!(y.size(), [5, 10]);
        assert_all_grads_nonzero(&vs, &y);
    }

    #[test]
    fn latent_prediction_depends_on_z() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let fdm = LatentFdm::new(&vs.root(), &tiny_latent(), 12, 10).unwrap();
        let obs = randn(&[2, 12]);
        let a = fdm.forward(&obs, &randn(&[2, 6])).unwrap();
        let b = fdm.forward(&obs, &randn(&[2, 6])).unwrap();
        assert!((a - b).abs().max().double_value(&[]) > 1e-6);
    }

    #[test]
    fn mlp_block_is_a_normalised_residual() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let block = MlpBlock::new(&vs.root(), 16, 4);
        assert_eq!(block.fc1.ws.size(), [64, 16]);
        assert_eq!(block.fc2.ws.size(), [16, 64]);
        let x = randn(&[4, 16]) * 3.0 + 1.0;
        let y = block.forward(&x);
        let (mean, var) = row_moments(&y);
        assert!(mean < 1e-5 && var < 1e-3, "mean {mean}, var − 1 {var}");
        // And it is the residual form, not LayerNorm(MLP(x)).
        let manual = (&x + x.apply(&block.fc1).relu6().apply(&block.fc2)).layer_norm(
            [16],
            None::<&Tensor>,
            None::<&Tensor>,
            1e-5,
            false,
        );
        assert!((y - manual).abs().max().double_value(&[]) < 1e-5);
    }

    #[test]
    fn latent_fdm_rejects_bad_configs_and_inputs() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut zero_layers = tiny_latent();
        zero_layers.lam.fdm_num_layers = 0;
        let err = LatentFdm::new(&vs.root(), &zero_layers, 12, 10).unwrap_err();
        assert!(err.to_string().contains("fdm_num_layers"), "{err}");
        let fdm = LatentFdm::new(&vs.root(), &tiny_latent(), 12, 10).unwrap();
        assert!(fdm.forward(&randn(&[2, 11]), &randn(&[2, 6])).is_err());
        assert!(fdm.forward(&randn(&[2, 12]), &randn(&[3, 6])).is_err());
    }
}
