//! LAPO-Trans: ViT backbones for the IDM and the pixel FDM.
//!
//! The paper swaps the ResNets for ViTs to show that the distractor
//! failure does not depend on the backbone. Both nets cut the image into
//! `patch_size × patch_size` patches with a strided conv (one token per
//! patch, frames stacked along the channels as in the ResNet IDM), add
//! learned positional embeddings and run `*_num_layers` transformer blocks.
//!
//! * [`VitIdm`] prepends a learned class token and maps its final state to
//!   `z`.
//! * [`VitFdm`] encodes o_t's patches and decodes each token back to its
//!   patch of the next frame (`Linear(d, 3·p·p)`, then `tanh`, so targets
//!   are in [-1, 1]). `z` enters as an extra token of the self-attention
//!   sequence, or — with `fdm_use_cross_attn` — through a cross-attention
//!   sublayer in every block over [`CROSS_ATTN_TOKENS`] memory tokens
//!   projected from `z`. (With a single memory token softmax would always
//!   give it weight 1, leaving the query and key maps without gradient.)
//!
//! `pre_norm` picks `x + f(LN(x))` blocks with a final LayerNorm, or
//! post-norm `LN(x + f(x))`. `normalize_qk` applies a LayerNorm (scale
//! only) over each head's queries and keys, which bounds the logits.
//! Keys carry no bias and the QK norms no shift: either would add a
//! constant to all logits of a query, which softmax removes.

use tch::Tensor;
use tch::nn::{self, Module};

use super::{FrameSize, ImageShape, NetError, RGB, check_input, check_min, config_error, init};
use crate::config::{Config, Lam};

/// Hidden width of each block's MLP, as a multiple of the model width (ViT's).
const MLP_RATIO: i64 = 4;

/// Memory tokens the cross-attention FDM projects `z` to.
pub const CROSS_ATTN_TOKENS: i64 = 4;

/// Standard deviation of positional embeddings and the class token (ViT's).
pub(crate) const EMBED_INIT: nn::Init = nn::Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

const LN_EPS: f64 = 1e-5;

/// Width, depth and heads of one transformer, with the keys they came from.
pub(crate) struct BodySpec {
    pub dim: i64,
    pub layers: i64,
    pub heads: i64,
    pub pre_norm: bool,
    pub normalize_qk: bool,
    pub cross_attn: bool,
}

impl BodySpec {
    /// The IDM's transformer, from the `idm_*` keys, checked.
    pub(crate) fn idm(net: &'static str, cfg: &Lam) -> Result<Self, NetError> {
        let spec = BodySpec {
            dim: cfg.idm_hidden_dim,
            layers: cfg.idm_num_layers,
            heads: cfg.idm_num_heads,
            pre_norm: cfg.pre_norm,
            normalize_qk: cfg.normalize_qk,
            cross_attn: false,
        };
        spec.check(net, "idm")?;
        Ok(spec)
    }

    /// The FDM's transformer, from the `fdm_*` keys, checked.
    pub(crate) fn fdm(net: &'static str, cfg: &Lam) -> Result<Self, NetError> {
        let spec = BodySpec {
            dim: cfg.fdm_hidden_dim,
            layers: cfg.fdm_num_layers,
            heads: cfg.fdm_num_heads,
            pre_norm: cfg.pre_norm,
            normalize_qk: cfg.normalize_qk,
            cross_attn: cfg.fdm_use_cross_attn,
        };
        spec.check(net, "fdm")?;
        Ok(spec)
    }

    fn check(&self, net: &'static str, prefix: &str) -> Result<(), NetError> {
        check_min(net, &format!("{prefix}_hidden_dim"), self.dim, 1)?;
        check_min(net, &format!("{prefix}_num_layers"), self.layers, 1)?;
        check_min(net, &format!("{prefix}_num_heads"), self.heads, 1)?;
        if self.dim % self.heads != 0 {
            return Err(config_error(
                net,
                format!(
                    "{prefix}_hidden_dim ({}) must be a multiple of {prefix}_num_heads ({})",
                    self.dim, self.heads
                ),
            ));
        }
        Ok(())
    }
}

/// Checks the keys both nets share and returns the patch grid.
fn check_common(net: &'static str, cfg: &Lam, frame: FrameSize) -> Result<(i64, i64), NetError> {
    check_min(net, "latent_action_dim", cfg.latent_action_dim, 1)?;
    check_min(net, "patch_size", cfg.patch_size, 1)?;
    frame.check(net)?;
    let p = cfg.patch_size;
    if frame.height % p != 0 || frame.width % p != 0 {
        return Err(config_error(
            net,
            format!(
                "patch_size ({p}) must divide the frame size {}x{}",
                frame.height, frame.width
            ),
        ));
    }
    Ok((frame.height / p, frame.width / p))
}

/// LayerNorm over the last dim with a learned scale and no shift.
#[derive(Debug)]
struct ScaleNorm {
    weight: Tensor,
    dim: i64,
}

impl ScaleNorm {
    fn new(p: nn::Path, dim: i64) -> Self {
        ScaleNorm {
            weight: p.var("weight", &[dim], nn::Init::Const(1.0)),
            dim,
        }
    }
}

impl Module for ScaleNorm {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.layer_norm([self.dim], Some(&self.weight), None, LN_EPS, true)
    }
}

/// Multi-head attention of `x`'s tokens over `context`'s tokens.
#[derive(Debug)]
struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    out: nn::Linear,
    qk_norm: Option<(ScaleNorm, ScaleNorm)>,
    heads: i64,
}

impl Attention {
    fn new(p: &nn::Path, dim: i64, heads: i64, normalize_qk: bool) -> Self {
        let head_dim = dim / heads;
        Attention {
            q: init::linear(p / "q", dim, dim),
            k: init::linear_no_bias(p / "k", dim, dim),
            v: init::linear(p / "v", dim, dim),
            out: init::linear(p / "out", dim, dim),
            qk_norm: normalize_qk.then(|| {
                (
                    ScaleNorm::new(p / "q_norm", head_dim),
                    ScaleNorm::new(p / "k_norm", head_dim),
                )
            }),
            heads,
        }
    }

    /// `[B, N, d]` → `[B, heads, N, d / heads]`.
    fn split(&self, x: Tensor) -> Tensor {
        let size = x.size();
        x.reshape([size[0], size[1], self.heads, -1])
            .transpose(1, 2)
    }

    fn forward(&self, x: &Tensor, context: &Tensor) -> Tensor {
        let mut q = self.split(x.apply(&self.q));
        let mut k = self.split(context.apply(&self.k));
        let v = self.split(context.apply(&self.v));
        if let Some((q_norm, k_norm)) = &self.qk_norm {
            q = q.apply(q_norm);
            k = k.apply(k_norm);
        }
        let o = Tensor::scaled_dot_product_attention(
            &q,
            &k,
            &v,
            None::<&Tensor>,
            0.0,
            false,
            None,
            false,
        );
        o.transpose(1, 2).flatten(2, 3).apply(&self.out)
    }
}

/// One transformer block: self-attention, optional cross-attention, MLP.
#[derive(Debug)]
struct Block {
    attn_norm: nn::LayerNorm,
    attn: Attention,
    cross: Option<(nn::LayerNorm, Attention)>,
    mlp_norm: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    pre_norm: bool,
}

impl Block {
    fn new(p: &nn::Path, spec: &BodySpec) -> Self {
        let d = spec.dim;
        let ln = |name: &str| nn::layer_norm(p / name, vec![d], Default::default());
        Block {
            attn_norm: ln("attn_norm"),
            attn: Attention::new(&(p / "attn"), d, spec.heads, spec.normalize_qk),
            cross: spec.cross_attn.then(|| {
                (
                    ln("cross_norm"),
                    Attention::new(&(p / "cross"), d, spec.heads, spec.normalize_qk),
                )
            }),
            mlp_norm: ln("mlp_norm"),
            fc1: init::linear(p / "fc1", d, MLP_RATIO * d),
            fc2: init::linear(p / "fc2", MLP_RATIO * d, d),
            pre_norm: spec.pre_norm,
        }
    }

    fn mlp(&self, x: &Tensor) -> Tensor {
        x.apply(&self.fc1).gelu("none").apply(&self.fc2)
    }

    /// `memory` is used only by blocks built with cross-attention.
    fn forward(&self, x: &Tensor, memory: Option<&Tensor>) -> Tensor {
        let cross = self.cross.as_ref().zip(memory);
        if self.pre_norm {
            let h = x.apply(&self.attn_norm);
            let mut x = x + self.attn.forward(&h, &h);
            if let Some(((norm, attn), memory)) = cross {
                x = &x + attn.forward(&x.apply(norm), memory);
            }
            &x + self.mlp(&x.apply(&self.mlp_norm))
        } else {
            let mut x = (x + self.attn.forward(x, x)).apply(&self.attn_norm);
            if let Some(((norm, attn), memory)) = cross {
                x = (&x + attn.forward(&x, memory)).apply(norm);
            }
            (&x + self.mlp(&x)).apply(&self.mlp_norm)
        }
    }
}

/// The block stack, plus the final LayerNorm a pre-norm stack needs (a
/// post-norm stack already ends normalised).
#[derive(Debug)]
pub(crate) struct Body {
    blocks: Vec<Block>,
    final_norm: Option<nn::LayerNorm>,
}

impl Body {
    pub(crate) fn new(p: &nn::Path, spec: &BodySpec) -> Self {
        Body {
            blocks: (0..spec.layers)
                .map(|i| Block::new(&(p / format!("block{i}")), spec))
                .collect(),
            final_norm: spec
                .pre_norm
                .then(|| nn::layer_norm(p / "final_norm", vec![spec.dim], Default::default())),
        }
    }

    pub(crate) fn forward(&self, x: &Tensor, memory: Option<&Tensor>) -> Tensor {
        let x = self
            .blocks
            .iter()
            .fold(x.shallow_clone(), |x, b| b.forward(&x, memory));
        match &self.final_norm {
            Some(norm) => x.apply(norm),
            None => x,
        }
    }
}

/// Patches → tokens: a `p×p` stride-`p` conv and learned positions.
#[derive(Debug)]
struct PatchEmbed {
    proj: nn::Conv2D,
    pos_embedding: Tensor,
}

impl PatchEmbed {
    fn new(p: &nn::Path, channels: i64, patch: i64, tokens: i64, dim: i64) -> Self {
        PatchEmbed {
            proj: init::conv2d(p / "proj", channels, dim, patch, patch, 0),
            pos_embedding: p.var("pos_embedding", &[1, tokens, dim], EMBED_INIT),
        }
    }
}

impl Module for PatchEmbed {
    /// `[B, C, H, W]` → `[B, (H/p)·(W/p), d]`, row-major over the grid.
    fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.proj).flatten(2, 3).transpose(1, 2) + &self.pos_embedding
    }
}

/// `[B, gh·gw, 3·p·p]` (per token: channel, row, column) → `[B, 3, gh·p, gw·p]`.
fn unpatchify(x: &Tensor, grid: (i64, i64), patch: i64) -> Tensor {
    let b = x.size()[0];
    let (gh, gw) = grid;
    x.reshape([b, gh, gw, RGB, patch, patch])
        .permute([0, 3, 1, 4, 2, 5])
        .reshape([b, RGB, gh * patch, gw * patch])
}

/// ViT `(frame stack, next frame) → z`.
#[derive(Debug)]
pub struct VitIdm {
    embed: PatchEmbed,
    cls_token: Tensor,
    body: Body,
    head: nn::Linear,
    frame: FrameSize,
    frame_stack: i64,
}

impl VitIdm {
    /// Reads `general.frame_stack` and the paper's LAPO-Trans keys in `lam`.
    pub fn new(p: &nn::Path, c: &Config, frame: FrameSize) -> Result<Self, NetError> {
        const NET: &str = "ViT IDM";
        let (cfg, frame_stack) = (&c.lam, c.general.frame_stack as i64);
        let (gh, gw) = check_common(NET, cfg, frame)?;
        check_min(NET, "frame_stack", frame_stack, 1)?;
        let spec = BodySpec::idm(NET, cfg)?;
        let d = spec.dim;
        let channels = RGB * (frame_stack + 1);
        Ok(VitIdm {
            embed: PatchEmbed::new(&(p / "embed"), channels, cfg.patch_size, gh * gw, d),
            cls_token: p.var("cls_token", &[1, 1, d], EMBED_INIT),
            body: Body::new(&(p / "body"), &spec),
            head: init::linear(p / "head", d, cfg.latent_action_dim),
            frame,
            frame_stack,
        })
    }

    /// `obs_stack`: `[B, 3·frame_stack, H, W]`, `next_obs`: `[B, 3, H, W]` →
    /// `z`: `[B, latent_action_dim]`.
    pub fn forward(&self, obs_stack: &Tensor, next_obs: &Tensor) -> Result<Tensor, NetError> {
        const NET: &str = "ViT IDM";
        let (h, w) = (Some(self.frame.height), Some(self.frame.width));
        let like = &self.head.ws;
        let stack = [None, Some(RGB * self.frame_stack), h, w];
        let batch = check_input(NET, "obs_stack", obs_stack, &stack, like)?;
        check_input(
            NET,
            "next_obs",
            next_obs,
            &[Some(batch), Some(RGB), h, w],
            like,
        )?;
        let tokens = Tensor::cat(&[obs_stack, next_obs], 1).apply(&self.embed);
        let cls = self.cls_token.expand([batch, -1, -1], false);
        let x = self.body.forward(&Tensor::cat(&[&cls, &tokens], 1), None);
        Ok(x.select(1, 0).apply(&self.head))
    }
}

/// ViT `(observation, z) → next frame`.
#[derive(Debug)]
pub struct VitFdm {
    embed: PatchEmbed,
    /// `z` → one token, or `CROSS_ATTN_TOKENS` memory tokens.
    action: nn::Linear,
    body: Body,
    head: nn::Linear,
    input: ImageShape,
    grid: (i64, i64),
    patch_size: i64,
    dim: i64,
    cross_attn: bool,
    latent_action_dim: i64,
}

impl VitFdm {
    /// `input_frames`: stacked frames in the observation (1 in the paper).
    /// Reads the paper's LAPO-Trans keys in `lam`.
    pub fn new(
        p: &nn::Path,
        c: &Config,
        frame: FrameSize,
        input_frames: i64,
    ) -> Result<Self, NetError> {
        const NET: &str = "ViT FDM";
        let cfg = &c.lam;
        let grid = check_common(NET, cfg, frame)?;
        check_min(NET, "input_frames", input_frames, 1)?;
        let spec = BodySpec::fdm(NET, cfg)?;
        let (d, patch) = (spec.dim, cfg.patch_size);
        let input = frame.stacked(input_frames);
        let action_tokens = if cfg.fdm_use_cross_attn {
            CROSS_ATTN_TOKENS
        } else {
            1
        };
        Ok(VitFdm {
            embed: PatchEmbed::new(&(p / "embed"), input.channels, patch, grid.0 * grid.1, d),
            action: init::linear(p / "action", cfg.latent_action_dim, action_tokens * d),
            body: Body::new(&(p / "body"), &spec),
            head: init::linear(p / "head", d, RGB * patch * patch),
            input,
            grid,
            patch_size: patch,
            dim: d,
            cross_attn: cfg.fdm_use_cross_attn,
            latent_action_dim: cfg.latent_action_dim,
        })
    }

    /// `obs`: `[B, 3·input_frames, H, W]`, `z`: `[B, latent_action_dim]` →
    /// `[B, 3, H, W]` in [-1, 1].
    pub fn forward(&self, obs: &Tensor, z: &Tensor) -> Result<Tensor, NetError> {
        const NET: &str = "ViT FDM";
        let s = self.input;
        let like = &self.head.ws;
        let obs_dims = [None, Some(s.channels), Some(s.height), Some(s.width)];
        let batch = check_input(NET, "obs", obs, &obs_dims, like)?;
        check_input(
            NET,
            "z",
            z,
            &[Some(batch), Some(self.latent_action_dim)],
            like,
        )?;
        let tokens = obs.apply(&self.embed);
        let action = z.apply(&self.action).reshape([batch, -1, self.dim]);
        let x = if self.cross_attn {
            self.body.forward(&tokens, Some(&action))
        } else {
            let n = tokens.size()[1];
            self.body
                .forward(&Tensor::cat(&[&action, &tokens], 1), None)
                .narrow(1, 1, n)
        };
        let patches = x.apply(&self.head);
        Ok(unpatchify(&patches, self.grid, self.patch_size).tanh())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use crate::nets::num_parameters;
    use crate::nets::test_util::{assert_all_grads_nonzero, frames, randn};
    use tch::{Device, Kind};

    /// A tiny LAPO-Trans config with `edit` applied to its `lam` keys.
    fn tiny_with(edit: impl FnOnce(&mut Lam)) -> Config {
        let mut c = Config::preset(Preset::LapoTrans);
        let lam = &mut c.lam;
        (lam.latent_action_dim, lam.patch_size) = (6, 16);
        (lam.idm_hidden_dim, lam.idm_num_layers, lam.idm_num_heads) = (16, 2, 2);
        (lam.fdm_hidden_dim, lam.fdm_num_layers, lam.fdm_num_heads) = (8, 2, 2);
        edit(lam);
        c
    }

    fn tiny() -> Config {
        tiny_with(|_| ())
    }

    /// Every combination of the three switches.
    fn variants() -> Vec<Config> {
        let mut out = Vec::new();
        for cross in [false, true] {
            for pre_norm in [false, true] {
                for normalize_qk in [false, true] {
                    out.push(tiny_with(|l| {
                        (l.fdm_use_cross_attn, l.pre_norm, l.normalize_qk) =
                            (cross, pre_norm, normalize_qk)
                    }));
                }
            }
        }
        out
    }

    #[test]
    fn the_preset_holds_the_papers_lapo_trans_keys() {
        let cfg = Config::preset(Preset::LapoTrans).lam;
        assert_eq!((cfg.patch_size, cfg.latent_action_dim), (32, 128));
        assert!(!cfg.fdm_use_cross_attn && !cfg.normalize_qk && cfg.pre_norm);
        assert_eq!(
            (cfg.idm_hidden_dim, cfg.idm_num_layers, cfg.idm_num_heads),
            (896, 4, 16)
        );
        assert_eq!(
            (cfg.fdm_hidden_dim, cfg.fdm_num_layers, cfg.fdm_num_heads),
            (256, 4, 8)
        );
    }

    #[test]
    fn idm_shapes_at_64_and_128_px() {
        for side in [64, 128] {
            for cfg in variants() {
                let vs = nn::VarStore::new(Device::Cpu);
                let idm = VitIdm::new(&vs.root(), &cfg, FrameSize::square(side)).unwrap();
                let z = idm
                    .forward(&frames(2, 12, side), &frames(2, 3, side))
                    .unwrap();
                assert_eq!(z.size(), [2, 6], "{side} px {cfg:?}");
            }
        }
    }

    #[test]
    fn fdm_shapes_at_64_and_128_px() {
        for side in [64, 128] {
            for cfg in variants() {
                let vs = nn::VarStore::new(Device::Cpu);
                let fdm = VitFdm::new(&vs.root(), &cfg, FrameSize::square(side), 1).unwrap();
                let y = fdm.forward(&frames(2, 3, side), &randn(&[2, 6])).unwrap();
                assert_eq!(y.size(), [2, 3, side, side], "{side} px {cfg:?}");
                assert!(y.abs().max().double_value(&[]) <= 1.0);
            }
        }
    }

    #[test]
    fn gradients_reach_every_parameter_in_every_variant() {
        tch::manual_seed(0);
        for cfg in variants() {
            let vs = nn::VarStore::new(Device::Cpu);
            let idm = VitIdm::new(&vs.root(), &cfg, FrameSize::square(64)).unwrap();
            let z = idm.forward(&frames(3, 12, 64), &frames(3, 3, 64)).unwrap();
            assert_all_grads_nonzero(&vs, &z);

            let vs = nn::VarStore::new(Device::Cpu);
            let fdm = VitFdm::new(&vs.root(), &cfg, FrameSize::square(64), 4).unwrap();
            let y = fdm.forward(&frames(3, 12, 64), &randn(&[3, 6])).unwrap();
            assert_all_grads_nonzero(&vs, &y);
        }
    }

    #[test]
    fn fdm_prediction_depends_on_z_in_both_modes() {
        tch::manual_seed(0);
        for cross in [false, true] {
            let cfg = tiny_with(|l| l.fdm_use_cross_attn = cross);
            let vs = nn::VarStore::new(Device::Cpu);
            let fdm = VitFdm::new(&vs.root(), &cfg, FrameSize::square(64), 1).unwrap();
            let obs = frames(2, 3, 64);
            let a = fdm.forward(&obs, &randn(&[2, 6])).unwrap();
            let b = fdm.forward(&obs, &randn(&[2, 6])).unwrap();
            assert!(
                (a - b).abs().max().double_value(&[]) > 1e-6,
                "cross {cross}"
            );
        }
    }

    #[test]
    fn unpatchify_inverts_row_major_patching() {
        let (b, gh, gw, p) = (2, 2, 3, 4);
        let img = randn(&[b, RGB, gh * p, gw * p]);
        let patches = img
            .reshape([b, RGB, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b, gh * gw, RGB * p * p]);
        let back = unpatchify(&patches, (gh, gw), p);
        assert!(back.equal(&img));
        // Token 1 is the patch right of token 0: its pixels come from columns p..2p.
        let top_row = img.narrow(2, 0, p).narrow(3, p, p).reshape([b, -1]);
        assert!(patches.select(1, 1).equal(&top_row));
    }

    #[test]
    fn post_norm_blocks_end_normalised_and_pre_norm_blocks_do_not() {
        tch::manual_seed(0);
        let moments = |pre_norm: bool| {
            let vs = nn::VarStore::new(Device::Cpu);
            let spec = BodySpec {
                dim: 16,
                layers: 1,
                heads: 2,
                pre_norm,
                normalize_qk: false,
                cross_attn: false,
            };
            let block = Block::new(&vs.root(), &spec);
            let x = randn(&[2, 5, 16]) * 3.0 + 2.0;
            let y = block.forward(&x, None);
            let mean = y.mean_dim(-1, false, Kind::Float).abs().max();
            mean.double_value(&[])
        };
        assert!(moments(false) < 1e-5);
        assert!(moments(true) > 0.1);
    }

    #[test]
    fn parameter_counts_match_the_block_formula() {
        // Per block: LN 2d, q d²+d, k d², v d²+d, out d²+d, LN 2d,
        // fc1 4d²+4d, fc2 4d²+d → 12d² + 12d; QK norms add 2·d/heads.
        let (d, layers, heads, p, z) = (16, 2, 2, 16, 6);
        let block = 12 * d * d + 12 * d;
        let tokens = (64 / p) * (64 / p);
        for normalize_qk in [false, true] {
            let cfg = tiny_with(|l| l.normalize_qk = normalize_qk);
            let vs = nn::VarStore::new(Device::Cpu);
            VitIdm::new(&vs.root(), &cfg, FrameSize::square(64)).unwrap();
            let qk = if normalize_qk { 2 * d / heads } else { 0 };
            let expected = (15 * p * p * d + d) + tokens * d + d // embed, positions, cls
                + layers * (block + qk)
                + 2 * d // final norm (pre-norm)
                + d * z + z; // head
            assert_eq!(num_parameters(&vs), expected, "normalize_qk {normalize_qk}");
        }
    }

    #[test]
    fn bad_configs_and_inputs_are_errors() {
        let vs = nn::VarStore::new(Device::Cpu);
        let frame = FrameSize::square(64);
        let bad_patch = tiny_with(|l| l.patch_size = 24);
        let err = VitIdm::new(&vs.root(), &bad_patch, frame).unwrap_err();
        assert!(err.to_string().contains("patch_size"), "{err}");
        let bad_heads = tiny_with(|l| l.fdm_num_heads = 3);
        let err = VitFdm::new(&vs.root(), &bad_heads, frame, 1).unwrap_err();
        assert!(err.to_string().contains("fdm_num_heads"), "{err}");
        let idm = VitIdm::new(&vs.root(), &tiny(), frame).unwrap();
        assert!(idm.forward(&frames(2, 9, 64), &frames(2, 3, 64)).is_err());
        let fdm = VitFdm::new(&vs.root(), &tiny(), frame, 1).unwrap();
        assert!(fdm.forward(&frames(2, 3, 64), &randn(&[2, 5])).is_err());
    }
}
