//! The ResNet image encoder of LAPO/LAOM (DESIGN §4), used by the IDM, the
//! pixel FDM and the latent BC actor.
//!
//! Each stage is a 3×3 stride-2 conv (padding 1: `n → ⌈n/2⌉`) to
//! `scale × channels[i]` followed by `num_res_blocks` pre-activation residual
//! blocks `x + conv(relu6(conv(relu6(x))))`. A strided conv rather than
//! max-pooling downsamples (LAOM found it faster at equal quality). With the
//! paper's seven stages a 128 px input ends at 1×1; at 64 px the last stage
//! keeps 1×1. [`ResNetEncoder`] then applies ReLU6 (the trunk ends in a
//! residual sum, so its output is not yet activated), flattens whatever
//! spatial size remains and maps it linearly to `out_dim`. There is no
//! normalisation layer, so the nets behave the same in training and
//! evaluation.

use tch::Tensor;
use tch::nn::{self, Module};

use super::{ImageShape, NetError, check_input, check_min, config_error, init};

/// Widths and depth of a ResNet trunk: stage `i` has `scale × channels[i]`
/// channels and `num_res_blocks` residual blocks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResNetSpec {
    pub scale: i64,
    pub channels: Vec<i64>,
    pub num_res_blocks: i64,
}

impl ResNetSpec {
    /// Validates the spec; `prefix` turns the field names into the config
    /// keys the user wrote (`idm_encoder_` → `idm_encoder_channels`).
    pub(crate) fn check(&self, net: &'static str, prefix: &str) -> Result<(), NetError> {
        check_min(net, &format!("{prefix}scale"), self.scale, 1)?;
        check_min(
            net,
            &format!("{prefix}num_res_blocks"),
            self.num_res_blocks,
            0,
        )?;
        if self.channels.is_empty() || self.channels.iter().any(|&c| c < 1) {
            return Err(config_error(
                net,
                format!(
                    "{prefix}channels must be a non-empty list of positive widths, got {:?}",
                    self.channels
                ),
            ));
        }
        Ok(())
    }

    /// The scaled width of each stage.
    pub fn widths(&self) -> impl DoubleEndedIterator<Item = i64> + '_ {
        self.channels.iter().map(|&c| c * self.scale)
    }
}

/// `x + conv2(relu6(conv1(relu6(x))))`, both convs 3×3 keeping the width.
#[derive(Debug)]
pub(crate) struct ResidualBlock {
    conv1: nn::Conv2D,
    conv2: nn::Conv2D,
}

impl ResidualBlock {
    pub(crate) fn new(p: &nn::Path, channels: i64) -> Self {
        ResidualBlock {
            conv1: init::conv2d(p / "conv1", channels, channels, 3, 1, 1),
            conv2: init::conv2d(p / "conv2", channels, channels, 3, 1, 1),
        }
    }
}

impl Module for ResidualBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        x + x.relu6().apply(&self.conv1).relu6().apply(&self.conv2)
    }
}

/// `num_res_blocks` residual blocks of one width, applied in order.
pub(crate) fn residual_blocks(p: &nn::Path, channels: i64, count: i64) -> Vec<ResidualBlock> {
    (0..count)
        .map(|j| ResidualBlock::new(&(p / format!("res{j}")), channels))
        .collect()
}

pub(crate) fn apply_all(x: Tensor, blocks: &[ResidualBlock]) -> Tensor {
    blocks.iter().fold(x, |x, b| x.apply(b))
}

/// Side length after a 3×3 stride-2 conv with padding 1.
pub(crate) const fn halve(n: i64) -> i64 {
    (n + 1) / 2
}

#[derive(Debug)]
struct Stage {
    down: nn::Conv2D,
    blocks: Vec<ResidualBlock>,
}

/// The stages without a head: `[B, C, H, W] → [B, C_last, h, w]`. The pixel
/// FDM decodes from this feature map; [`ResNetEncoder`] flattens it.
#[derive(Debug)]
pub(crate) struct ResNetTrunk {
    stages: Vec<Stage>,
    /// `shapes[0]` is the input, `shapes[i + 1]` the output of stage `i`.
    shapes: Vec<ImageShape>,
}

impl ResNetTrunk {
    /// `spec` must have passed [`ResNetSpec::check`].
    pub(crate) fn new(p: &nn::Path, input: ImageShape, spec: &ResNetSpec) -> Self {
        let mut shapes = vec![input];
        let mut stages = Vec::with_capacity(spec.channels.len());
        for (i, width) in spec.widths().enumerate() {
            let prev = shapes[i];
            let sp = p / format!("stage{i}");
            stages.push(Stage {
                down: init::conv2d(&sp / "down", prev.channels, width, 3, 2, 1),
                blocks: residual_blocks(&sp, width, spec.num_res_blocks),
            });
            shapes.push(ImageShape {
                channels: width,
                height: halve(prev.height),
                width: halve(prev.width),
            });
        }
        ResNetTrunk { stages, shapes }
    }

    pub(crate) fn shapes(&self) -> &[ImageShape] {
        &self.shapes
    }

    pub(crate) fn output_shape(&self) -> ImageShape {
        // `new` pushes the input shape, so `shapes` is never empty.
        self.shapes[self.shapes.len() - 1]
    }
}

impl Module for ResNetTrunk {
    fn forward(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        for stage in &self.stages {
            x = apply_all(x.apply(&stage.down), &stage.blocks);
        }
        x
    }
}

/// ResNet trunk → ReLU6 → flatten → `Linear(C_last·h·w, out_dim)`.
#[derive(Debug)]
pub struct ResNetEncoder {
    trunk: ResNetTrunk,
    head: nn::Linear,
}

impl ResNetEncoder {
    pub fn new(
        p: &nn::Path,
        input: ImageShape,
        spec: &ResNetSpec,
        out_dim: i64,
    ) -> Result<Self, NetError> {
        const NET: &str = "ResNet encoder";
        spec.check(NET, "")?;
        check_min(NET, "out_dim", out_dim, 1)?;
        check_min(NET, "input channels", input.channels, 1)?;
        check_min(NET, "input height", input.height, 1)?;
        check_min(NET, "input width", input.width, 1)?;
        let trunk = ResNetTrunk::new(p, input, spec);
        let head = init::linear(p / "head", trunk.output_shape().numel(), out_dim);
        Ok(ResNetEncoder { trunk, head })
    }

    pub fn input_shape(&self) -> ImageShape {
        self.trunk.shapes()[0]
    }

    /// Spatial shape the stages leave before flattening.
    pub fn feature_shape(&self) -> ImageShape {
        self.trunk.output_shape()
    }

    /// `[B, C, H, W] → [B, out_dim]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, NetError> {
        let s = self.input_shape();
        let dims = [None, Some(s.channels), Some(s.height), Some(s.width)];
        check_input("ResNet encoder", "x", x, &dims, &self.head.ws)?;
        Ok(self
            .trunk
            .forward(x)
            .relu6()
            .flatten(1, -1)
            .apply(&self.head))
    }

    /// One of the weights, to check other inputs' kind and device against.
    pub(crate) fn weight(&self) -> &Tensor {
        &self.head.ws
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::num_parameters;
    use crate::nets::test_util::{assert_all_grads_nonzero, frames};
    use tch::Device;

    fn tiny_spec(stages: usize) -> ResNetSpec {
        ResNetSpec {
            scale: 2,
            channels: [1, 2, 2, 3, 3, 4, 4][..stages].to_vec(),
            num_res_blocks: 1,
        }
    }

    fn shape(c: i64, side: i64) -> ImageShape {
        ImageShape {
            channels: c,
            height: side,
            width: side,
        }
    }

    #[test]
    fn seven_stages_reach_one_by_one_at_128_64_and_odd_sizes() {
        let vs = nn::VarStore::new(Device::Cpu);
        for side in [128, 64, 100] {
            let trunk = ResNetTrunk::new(&vs.root(), shape(3, side), &tiny_spec(7));
            let out = trunk.output_shape();
            assert_eq!(
                (out.channels, out.height, out.width),
                (8, 1, 1),
                "{side} px"
            );
            let y = trunk.forward(&frames(2, 3, side));
            assert_eq!(y.size(), [2, 8, 1, 1]);
        }
        let trunk = ResNetTrunk::new(&vs.root(), shape(3, 64), &tiny_spec(3));
        let sides: Vec<i64> = trunk.shapes().iter().map(|s| s.height).collect();
        assert_eq!(sides, [64, 32, 16, 8]);
    }

    #[test]
    fn encoder_output_shapes_at_64_and_128_px() {
        for side in [64, 128] {
            let vs = nn::VarStore::new(Device::Cpu);
            let enc = ResNetEncoder::new(&vs.root(), shape(6, side), &tiny_spec(7), 5).unwrap();
            let y = enc.forward(&frames(3, 6, side)).unwrap();
            assert_eq!(y.size(), [3, 5]);
        }
        // Fewer stages leave a spatial map, which the head flattens.
        let vs = nn::VarStore::new(Device::Cpu);
        let enc = ResNetEncoder::new(&vs.root(), shape(3, 64), &tiny_spec(4), 7).unwrap();
        assert_eq!(enc.feature_shape(), shape(6, 4));
        assert_eq!(enc.forward(&frames(2, 3, 64)).unwrap().size(), [2, 7]);
    }

    #[test]
    fn parameter_count_matches_the_stage_formula() {
        let spec = ResNetSpec {
            scale: 3,
            channels: vec![2, 4],
            num_res_blocks: 2,
        };
        let vs = nn::VarStore::new(Device::Cpu);
        ResNetEncoder::new(&vs.root(), shape(5, 16), &spec, 10).unwrap();
        let conv = |i: i64, o: i64| i * o * 9 + o;
        let expected = conv(5, 6) + 2 * 2 * conv(6, 6) // stage 0: 16 → 8
            + conv(6, 12) + 2 * 2 * conv(12, 12) // stage 1: 8 → 4
            + 12 * 4 * 4 * 10 + 10; // head
        assert_eq!(num_parameters(&vs), expected);
    }

    #[test]
    fn residual_block_adds_its_input() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut block = ResidualBlock::new(&vs.root(), 4);
        let x = frames(1, 4, 6);
        let branch = x.relu6().apply(&block.conv1).relu6().apply(&block.conv2);
        let diff = (block.forward(&x) - (&x + branch)).abs().max();
        assert!(diff.double_value(&[]) < 1e-6);
        // Zeroing the branch's last conv must leave exactly the skip.
        tch::no_grad(|| {
            let _ = block.conv2.ws.zero_();
        });
        let diff = (block.forward(&x) - &x).abs().max();
        assert_eq!(diff.double_value(&[]), 0.0);
    }

    #[test]
    fn gradients_reach_every_parameter() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let enc = ResNetEncoder::new(&vs.root(), shape(3, 64), &tiny_spec(7), 4).unwrap();
        let y = enc.forward(&frames(4, 3, 64)).unwrap();
        assert_all_grads_nonzero(&vs, &y);
    }

    #[test]
    fn bad_specs_and_inputs_are_errors() {
        let vs = nn::VarStore::new(Device::Cpu);
        let empty = ResNetSpec {
            scale: 1,
            channels: vec![],
            num_res_blocks: 1,
        };
        assert!(ResNetEncoder::new(&vs.root(), shape(3, 64), &empty, 4).is_err());
        let zero_scale = ResNetSpec {
            scale: 0,
            ..tiny_spec(2)
        };
        assert!(ResNetEncoder::new(&vs.root(), shape(3, 64), &zero_scale, 4).is_err());
        let enc = ResNetEncoder::new(&vs.root(), shape(3, 64), &tiny_spec(2), 4).unwrap();
        assert!(enc.forward(&frames(1, 3, 32)).is_err());
        assert!(enc.forward(&frames(1, 6, 64)).is_err());
    }
}
