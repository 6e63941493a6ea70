//! Weight initialisation shared by every net.
//!
//! LAPO and LAOM start convolution and linear weights orthogonal and biases
//! at zero (DESIGN §4). Instead of re-initialising a built `VarStore`, every
//! conv and linear layer of the nets is created through the constructors
//! here, so no layer can be missed and no variable is drawn twice.
//!
//! The gain is 1: a square weight then satisfies `W·Wᵀ = I` exactly, and a
//! `[out, in·k·k]` conv weight has orthonormal rows (or columns when it is
//! tall), which keeps activations and gradients at unit scale through the
//! deep residual stacks without per-layer tuning.

use tch::{Tensor, nn};

/// Orthogonal weights, gain 1; a conv kernel `[out, in, k, k]` is made
/// orthogonal as the matrix `[out, in·k·k]`, as PyTorch's `orthogonal_` does.
pub const WEIGHT_INIT: nn::Init = nn::Init::Orthogonal { gain: 1.0 };

/// Biases start at zero.
pub const BIAS_INIT: nn::Init = nn::Init::Const(0.0);

/// `Linear(in_dim, out_dim)` with orthogonal weight and zero bias.
pub fn linear(p: nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    nn::linear(
        p,
        in_dim,
        out_dim,
        nn::LinearConfig {
            ws_init: WEIGHT_INIT,
            bs_init: Some(BIAS_INIT),
            bias: true,
        },
    )
}

/// `Linear(in_dim, out_dim)` without a bias, orthogonal weight. For
/// attention keys: a key bias adds the same `q·b` to every logit of a
/// query, which softmax cancels, so it could never learn.
pub fn linear_no_bias(p: nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    nn::linear(
        p,
        in_dim,
        out_dim,
        nn::LinearConfig {
            ws_init: WEIGHT_INIT,
            bs_init: None,
            bias: false,
        },
    )
}

/// Square-kernel `Conv2d` with orthogonal weight and zero bias (filled in
/// place after creation, see [`orthogonal_var`]).
pub fn conv2d(
    p: nn::Path,
    in_channels: i64,
    out_channels: i64,
    kernel: i64,
    stride: i64,
    padding: i64,
) -> nn::Conv2D {
    let mut conv = nn::conv2d(
        p,
        in_channels,
        out_channels,
        kernel,
        nn::ConvConfig {
            stride,
            padding,
            ws_init: nn::Init::Const(0.0),
            bs_init: BIAS_INIT,
            ..Default::default()
        },
    );
    conv.ws.init(WEIGHT_INIT);
    conv
}

/// A new orthogonal variable of any rank ≥ 2 (e.g. a transposed-conv
/// kernel). tch 0.24 creates an `Init::Orthogonal` variable with the
/// flattened 2-D shape, so it is created at its real shape and then filled
/// in place, which keeps the shape.
pub fn orthogonal_var(p: &nn::Path, name: &str, dims: &[i64]) -> Tensor {
    let mut var = p.var(name, dims, nn::Init::Const(0.0));
    var.init(WEIGHT_INIT);
    var
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::nets::{
        ActionDecoder, ActionProbe, FrameSize, Idm, LatentFdm, PixelActor, PixelFdm, VitFdm, VitIdm,
    };
    use tch::{Device, Kind};

    /// Max |M − I| where M is W·Wᵀ (wide W) or Wᵀ·W (tall W), W flattened to 2-D.
    fn orthogonality_error(w: &Tensor) -> f64 {
        let rows = w.size()[0];
        let w = w.reshape([rows, -1]);
        let cols = w.size()[1];
        let gram = if rows <= cols {
            w.matmul(&w.tr())
        } else {
            w.tr().matmul(&w)
        };
        let n = gram.size()[0];
        let eye = Tensor::eye(n, (Kind::Float, Device::Cpu));
        (gram - eye).abs().max().double_value(&[])
    }

    /// Every `*.bias` is zero and every ≥2-D `*.weight` is (semi-)orthogonal.
    fn assert_initialised(vs: &nn::VarStore) {
        let variables = vs.variables();
        let mut weights = 0;
        for (name, var) in &variables {
            if name.ends_with("bias") {
                let max = var.abs().max().double_value(&[]);
                assert_eq!(max, 0.0, "{name} is not zero");
            } else if name.ends_with("weight") && var.dim() >= 2 {
                let err = orthogonality_error(var);
                assert!(err < 1e-4, "{name} {:?} is off by {err}", var.size());
                weights += 1;
            }
        }
        assert!(weights > 0, "no conv/linear weights found");
    }

    #[test]
    fn square_linear_weight_is_orthogonal_and_bias_zero() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let l = linear(vs.root() / "l", 32, 32);
        let gram = l.ws.matmul(&l.ws.tr());
        let eye = Tensor::eye(32, (Kind::Float, Device::Cpu));
        let err = (gram - eye).abs().max().double_value(&[]);
        assert!(err < 1e-5, "W·Wᵀ differs from I by {err}");
        let bias = l.bs.as_ref().unwrap();
        assert_eq!(bias.abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn a_random_matrix_is_not_reported_orthogonal() {
        // Guards the checker itself: it must be able to fail.
        tch::manual_seed(0);
        let w = Tensor::randn([16, 16], (Kind::Float, Device::Cpu));
        assert!(orthogonality_error(&w) > 0.1);
    }

    #[test]
    fn conv_weights_wide_and_tall_are_semi_orthogonal() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        // [8, 4·9]: wide → orthonormal rows; [64, 2·1]: tall → orthonormal columns.
        let wide = conv2d(vs.root() / "wide", 4, 8, 3, 1, 1);
        let tall = conv2d(vs.root() / "tall", 2, 64, 1, 1, 0);
        assert_eq!(wide.ws.size(), [8, 4, 3, 3]);
        assert!(orthogonality_error(&wide.ws) < 1e-5);
        assert!(orthogonality_error(&tall.ws) < 1e-5);
        assert_initialised(&vs);
    }

    #[test]
    fn every_net_starts_orthogonal_with_zero_biases() {
        tch::manual_seed(0);
        let frame = FrameSize::square(64);
        // One tiny config holds every net's keys.
        let mut c = Config::default();
        let tiny = vec![2, 2, 4, 4, 4, 4, 4];
        let lam = &mut c.lam;
        lam.latent_action_dim = 8;
        (lam.idm_encoder_scale, lam.idm_encoder_channels) = (1, tiny.clone());
        lam.fdm_encoder_channels = tiny.clone();
        (lam.fdm_hidden_dim, lam.fdm_num_layers, lam.fdm_expand) = (16, 2, 2);
        (lam.patch_size, lam.normalize_qk, lam.fdm_use_cross_attn) = (16, true, true);
        (lam.idm_hidden_dim, lam.idm_num_layers, lam.idm_num_heads) = (16, 1, 2);
        lam.fdm_num_heads = 2;
        (c.bc.encoder_scale, c.bc.encoder_channels) = (1, tiny);
        c.decoder.hidden_dim = 16;

        type Build<'a> = &'a dyn Fn(&nn::Path);
        let nets: [(&str, Build); 5] = [
            ("IDM", &|p| {
                Idm::new(p, &c, frame).unwrap();
            }),
            ("pixel FDM", &|p| {
                PixelFdm::new(p, &c, frame, 1).unwrap();
            }),
            ("latent FDM", &|p| {
                LatentFdm::new(p, &c, 12, 10).unwrap();
            }),
            ("ViT IDM", &|p| {
                VitIdm::new(p, &c, frame).unwrap();
            }),
            ("ViT FDM", &|p| {
                VitFdm::new(p, &c, frame, 1).unwrap();
            }),
        ];
        for (name, build) in nets {
            let vs = nn::VarStore::new(Device::Cpu);
            build(&vs.root());
            eprintln!("checking {name}");
            assert_initialised(&vs);
        }

        let vs = nn::VarStore::new(Device::Cpu);
        PixelActor::latent(&vs.root(), &c, frame).unwrap();
        ActionDecoder::new(&(vs.root() / "decoder"), &c, 4).unwrap();
        ActionProbe::new(&(vs.root() / "probe"), 8, 4).unwrap();
        assert_initialised(&vs);

        // The init is what makes these pass: the same check fails on a layer
        // built with tch's default (Kaiming-uniform, random bias) init.
        let vs = nn::VarStore::new(Device::Cpu);
        let l = nn::linear(vs.root() / "l", 16, 16, Default::default());
        assert!(orthogonality_error(&l.ws) > 0.1);
    }
}
