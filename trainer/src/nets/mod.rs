//! The networks of the three stages, built from `nn::Path`s.
//!
//! Stage 1 (latent action model): an inverse dynamics model
//! ([`idm::Idm`] or [`trans::VitIdm`]) turns a frame stack and the next frame
//! into a continuous latent action `z`; a forward dynamics model predicts the
//! FDM target from the current observation and `z` — the next frame
//! ([`fdm::PixelFdm`], [`trans::VitFdm`]) or the next VLM embedding
//! ([`fdm::LatentFdm`]); UniVLA's baseline ([`univla`]) runs the LAPO-Trans
//! blocks over per-frame features and the task instruction instead. Stage 2:
//! [`heads::PixelActor`] imitates `z` from the frame stack. Stage 3:
//! [`heads::ActionDecoder`] maps `z` to true actions; [`heads::ActionProbe`]
//! is the linear probe whose MSE is the quality metric.
//!
//! Every net is built in one call from a `nn::Path` and the run's
//! [`Config`](crate::config::Config), reading the paper's keys (its appendix
//! tables) where `config.rs` defines them, once, with the paper's values: a
//! net keeps no copy of its keys. Construction validates the config and the frame size and
//! returns a [`NetError`] instead of panicking inside libtorch; `forward`
//! checks the inputs' shapes, kind and device for the same reason. All
//! convolution and linear weights start orthogonal with zero biases
//! ([`init`]).
//!
//! Images are `f32 [B, C, H, W]` with frames stacked along the channels,
//! oldest first, each frame RGB (so `C = 3 × frames`). Pixel FDMs end in
//! `tanh`, so their targets must be scaled to [-1, 1].

pub mod encoder;
pub mod fdm;
pub mod heads;
pub mod idm;
pub mod init;
pub mod trans;
pub mod univla;

use tch::{Tensor, nn};

pub use encoder::{ResNetEncoder, ResNetSpec};
pub use fdm::{LatentFdm, PixelFdm};
pub use heads::{ActionDecoder, ActionProbe, PixelActor};
pub use idm::Idm;
pub use trans::{VitFdm, VitIdm};
pub use univla::{TokenFdm, TokenIdm, TokenInputs};

pub use crate::error::NetError;

/// Colour channels of one frame.
pub const RGB: i64 = 3;

/// Height and width of one frame, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSize {
    pub height: i64,
    pub width: i64,
}

impl FrameSize {
    pub const fn square(side: i64) -> Self {
        FrameSize {
            height: side,
            width: side,
        }
    }

    /// The shape of `frames` stacked RGB frames of this size.
    pub const fn stacked(self, frames: i64) -> ImageShape {
        ImageShape {
            channels: RGB * frames,
            height: self.height,
            width: self.width,
        }
    }

    fn check(self, net: &'static str) -> Result<(), NetError> {
        if self.height < 1 || self.width < 1 {
            return Err(config_error(
                net,
                format!(
                    "the frame size must be positive, got {}x{}",
                    self.height, self.width
                ),
            ));
        }
        Ok(())
    }
}

/// Channels, height and width of one image tensor (without the batch).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageShape {
    pub channels: i64,
    pub height: i64,
    pub width: i64,
}

impl ImageShape {
    pub const fn numel(self) -> i64 {
        self.channels * self.height * self.width
    }
}

/// Number of scalars in all trainable variables of `vs`.
pub fn num_parameters(vs: &nn::VarStore) -> i64 {
    vs.trainable_variables()
        .iter()
        .map(Tensor::numel)
        .sum::<usize>() as i64
}

pub(crate) fn config_error(net: &'static str, reason: String) -> NetError {
    NetError::Config { net, reason }
}

/// Fails unless `value` ≥ `min`; `key` is the config key it came from.
pub(crate) fn check_min(
    net: &'static str,
    key: &str,
    value: i64,
    min: i64,
) -> Result<(), NetError> {
    if value < min {
        return Err(config_error(
            net,
            format!("{key} must be at least {min}, got {value}"),
        ));
    }
    Ok(())
}

/// Checks that `x` has the given sizes (`None` = any), and the kind and
/// device of `like` (one of the net's weights), so that a wrong input is an
/// error here rather than a panic inside libtorch. Returns the batch size.
pub(crate) fn check_input(
    net: &'static str,
    input: &'static str,
    x: &Tensor,
    dims: &[Option<i64>],
    like: &Tensor,
) -> Result<i64, NetError> {
    let size = x.size();
    let shape_ok = size.len() == dims.len()
        && size
            .iter()
            .zip(dims)
            .all(|(&got, want)| want.is_none_or(|w| w == got));
    let batch_ok = size.first().is_some_and(|&b| b > 0);
    if shape_ok && batch_ok && x.kind() == like.kind() && x.device() == like.device() {
        return Ok(size[0]);
    }
    let dims: Vec<String> = dims
        .iter()
        .enumerate()
        .map(|(i, d)| match d {
            Some(d) => d.to_string(),
            None if i == 0 => "B".to_string(),
            None => "_".to_string(),
        })
        .collect();
    Err(NetError::Input {
        net,
        input,
        expected: format!(
            "a {:?} tensor on {:?} of shape [{}] with B > 0",
            like.kind(),
            like.device(),
            dims.join(", ")
        ),
        got: format!(
            "a {:?} tensor on {:?} of shape {size:?}",
            x.kind(),
            x.device()
        ),
    })
}

#[cfg(test)]
pub(crate) mod test_util {
    use tch::{Device, Kind, Reduction, Tensor, nn};

    /// Random frames in [0, 1], the range the data loader produces.
    pub fn frames(batch: i64, channels: i64, side: i64) -> Tensor {
        Tensor::rand([batch, channels, side, side], (Kind::Float, Device::Cpu))
    }

    pub fn randn(dims: &[i64]) -> Tensor {
        Tensor::randn(dims, (Kind::Float, Device::Cpu))
    }

    /// Back-propagates an MSE against a random target and checks that every
    /// trainable variable of `vs` received a gradient with a non-zero entry.
    pub fn assert_all_grads_nonzero(vs: &nn::VarStore, output: &Tensor) {
        let target = output.randn_like();
        output.mse_loss(&target, Reduction::Mean).backward();
        let variables = vs.variables();
        assert!(!variables.is_empty(), "the net has no variables");
        let mut dead = Vec::new();
        for (name, var) in &variables {
            let grad = var.grad();
            if !grad.defined() || grad.abs().max().double_value(&[]) == 0.0 {
                dead.push(name.clone());
            }
        }
        dead.sort();
        assert!(dead.is_empty(), "no gradient reached {dead:?}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn check_input_accepts_matching_and_rejects_the_rest() {
        let like = Tensor::zeros([1], (Kind::Float, Device::Cpu));
        let x = Tensor::zeros([2, 3, 8, 8], (Kind::Float, Device::Cpu));
        let dims = [None, Some(3), Some(8), Some(8)];
        assert_eq!(check_input("t", "x", &x, &dims, &like).unwrap(), 2);
        let wrong_c = Tensor::zeros([2, 4, 8, 8], (Kind::Float, Device::Cpu));
        assert!(check_input("t", "x", &wrong_c, &dims, &like).is_err());
        let wrong_rank = Tensor::zeros([2, 3, 8], (Kind::Float, Device::Cpu));
        assert!(check_input("t", "x", &wrong_rank, &dims, &like).is_err());
        let wrong_kind = Tensor::zeros([2, 3, 8, 8], (Kind::Uint8, Device::Cpu));
        let err = check_input("t", "x", &wrong_kind, &dims, &like).unwrap_err();
        assert!(err.to_string().contains("Uint8"), "{err}");
        let empty = Tensor::zeros([0, 3, 8, 8], (Kind::Float, Device::Cpu));
        assert!(check_input("t", "x", &empty, &dims, &like).is_err());
    }

    #[test]
    fn num_parameters_counts_every_scalar() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _ = init::linear(vs.root() / "l", 3, 5);
        assert_eq!(num_parameters(&vs), 3 * 5 + 5);
    }
}
