//! Building blocks shared by the families: activations, multi-head
//! attention, the pre-norm encoder layer of CLIP and SigLIP, patch embeddings
//! and attention masks.

use candle_core::{DType, Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

use super::attention::{Mask, attend};
pub(crate) use super::cpu_ops::Linear;
use super::{Activation, Taps, run_tapped};

/// Multi-head self-attention as transformers' eager implementation computes
/// it: `softmax(q kᵀ · scale + mask) v`, the softmax in `f32`, in tiles
/// within the score budget ([`attend`]). The three
/// projections run as one matmul (their weights stacked at load), and the
/// scale (`head_dim^-0.5` unless [`Attention::unscaled`]) is applied to `q`,
/// which is smaller than the scores.
pub(crate) struct Attention {
    qkv: Linear,
    out: Linear,
    num_heads: usize,
    head_dim: usize,
    scale: Option<f64>,
}

impl Attention {
    /// `q`, `k`, `v` map `D` to `num_heads * head_dim` each.
    pub fn new(
        q: candle_nn::Linear,
        k: candle_nn::Linear,
        v: candle_nn::Linear,
        out: candle_nn::Linear,
        num_heads: usize,
        head_dim: usize,
    ) -> candle_core::Result<Self> {
        let weight = Tensor::cat(&[q.weight(), k.weight(), v.weight()], 0)?;
        let biases = [q.bias(), k.bias(), v.bias()];
        let bias = if biases.iter().all(Option::is_none) {
            None
        } else {
            // A projection without a bias adds zeros.
            let rows = num_heads * head_dim;
            let parts = biases
                .iter()
                .map(|b| match b {
                    Some(b) => Ok((*b).clone()),
                    None => Tensor::zeros(rows, q.weight().dtype(), q.weight().device()),
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            Some(Tensor::cat(&parts, 0)?)
        };
        Ok(Self {
            qkv: Linear::new(weight, bias),
            out: out.into(),
            num_heads,
            head_dim,
            scale: Some((head_dim as f64).powf(-0.5)),
        })
    }

    /// From a fused `[q | k | v]` projection (`D` to `3 · num_heads ·
    /// head_dim`), as BLIP's and EVA's towers store it.
    pub fn fused(qkv: Linear, out: candle_nn::Linear, num_heads: usize, head_dim: usize) -> Self {
        Self {
            qkv,
            out: out.into(),
            num_heads,
            head_dim,
            scale: Some((head_dim as f64).powf(-0.5)),
        }
    }

    /// Without the scale: T5 folds it into its weights.
    pub fn unscaled(self) -> Self {
        Self {
            scale: None,
            ..self
        }
    }

    /// `x` `[B, T, D]`; `mask` additive, broadcastable to `[B, heads, T, T]`.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let mask = match mask {
            Some(m) => Mask::Additive(m),
            None => Mask::None,
        };
        self.forward_masked(x, &mask)
    }

    /// As [`Self::forward`] with any [`Mask`] (one built per tile, say).
    pub fn forward_masked(&self, x: &Tensor, mask: &Mask) -> candle_core::Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let (h, hd) = (self.num_heads, self.head_dim);
        // [B, T, 3·H·hd] -> [3, B, H, T, hd], one copy for all three.
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, t, 3, h, hd))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?;
        let q = match self.scale {
            Some(scale) => qkv.get(0)?.affine(scale, 0.0)?,
            None => qkv.get(0)?,
        };
        let (k, v) = (qkv.get(1)?, qkv.get(2)?);
        let ctx = attend(&q, &k, &v, None, mask)?
            .transpose(1, 2)?
            .reshape((b, t, h * hd))?;
        self.out.forward(&ctx)
    }
}

/// The sizes CLIP and SigLIP towers share.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EncoderDims {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_attention_heads: usize,
    pub layer_norm_eps: f64,
    pub hidden_act: Activation,
}

/// How an encoder layer's attention is stored: whether `q/k/v_proj` have
/// biases, and the out projection's name (CLIP/SigLIP: biased, `out_proj`;
/// Janus's SigLIP-style tower: `projection_layer`, biases per config).
#[derive(Debug, Clone, Copy)]
pub(crate) struct AttentionLayout {
    pub qkv_bias: bool,
    pub out_proj: &'static str,
}

/// CLIP's and SigLIP's attention layout.
pub(crate) const CLIP_ATTENTION: AttentionLayout = AttentionLayout {
    qkv_bias: true,
    out_proj: "out_proj",
};

/// CLIP's / SigLIP's encoder layer: pre-norm attention and MLP, each with a
/// residual. Tensor names: `layer_norm1`, `self_attn.{q,k,v,out}_proj`
/// (see [`AttentionLayout`]), `layer_norm2`, `mlp.fc1`, `mlp.fc2`.
pub struct EncoderLayer {
    layer_norm1: LayerNorm,
    self_attn: Attention,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    act: Activation,
}

impl EncoderLayer {
    pub(crate) fn load(
        vb: VarBuilder,
        dims: EncoderDims,
        layout: AttentionLayout,
    ) -> candle_core::Result<Self> {
        let d = dims.hidden_size;
        if dims.num_attention_heads == 0 || !d.is_multiple_of(dims.num_attention_heads) {
            candle_core::bail!(
                "hidden_size {d} is not a multiple of num_attention_heads {}",
                dims.num_attention_heads
            );
        }
        let attn = vb.pp("self_attn");
        let self_attn = Attention::new(
            candle_nn::linear_b(d, d, layout.qkv_bias, attn.pp("q_proj"))?,
            candle_nn::linear_b(d, d, layout.qkv_bias, attn.pp("k_proj"))?,
            candle_nn::linear_b(d, d, layout.qkv_bias, attn.pp("v_proj"))?,
            candle_nn::linear(d, d, attn.pp(layout.out_proj))?,
            dims.num_attention_heads,
            d / dims.num_attention_heads,
        )?;
        Self::with_attention(vb, dims, self_attn)
    }

    /// The layer of BLIP's / EVA's towers (InstructBLIP, BLIP-2): q, k and v
    /// as one `self_attn.qkv` (its bias, when `qkv_bias`, stored whole),
    /// the out projection `self_attn.projection`; the rest as CLIP's.
    pub(crate) fn load_fused(
        vb: VarBuilder,
        dims: EncoderDims,
        qkv_bias: bool,
    ) -> candle_core::Result<Self> {
        let d = dims.hidden_size;
        if dims.num_attention_heads == 0 || !d.is_multiple_of(dims.num_attention_heads) {
            candle_core::bail!(
                "hidden_size {d} is not a multiple of num_attention_heads {}",
                dims.num_attention_heads
            );
        }
        let attn = vb.pp("self_attn");
        let qkv = candle_nn::linear_b(d, 3 * d, qkv_bias, attn.pp("qkv"))?;
        let self_attn = Attention::fused(
            qkv.into(),
            candle_nn::linear(d, d, attn.pp("projection"))?,
            dims.num_attention_heads,
            d / dims.num_attention_heads,
        );
        Self::with_attention(vb, dims, self_attn)
    }

    /// The norms and MLP under `vb` around `self_attn`.
    fn with_attention(
        vb: VarBuilder,
        dims: EncoderDims,
        self_attn: Attention,
    ) -> candle_core::Result<Self> {
        let d = dims.hidden_size;
        Ok(Self {
            layer_norm1: candle_nn::layer_norm(d, dims.layer_norm_eps, vb.pp("layer_norm1"))?,
            self_attn,
            layer_norm2: candle_nn::layer_norm(d, dims.layer_norm_eps, vb.pp("layer_norm2"))?,
            fc1: candle_nn::linear(d, dims.intermediate_size, vb.pp("mlp.fc1"))?.into(),
            fc2: candle_nn::linear(dims.intermediate_size, d, vb.pp("mlp.fc2"))?.into(),
            act: dims.hidden_act,
        })
    }

    /// A layer from its parts, for towers stored another way (Moondream's
    /// fused `qkv`, split by the caller).
    pub(crate) fn from_parts(
        layer_norm1: LayerNorm,
        self_attn: Attention,
        layer_norm2: LayerNorm,
        fc1: candle_nn::Linear,
        fc2: candle_nn::Linear,
        act: Activation,
    ) -> Self {
        Self {
            layer_norm1,
            self_attn,
            layer_norm2,
            fc1: fc1.into(),
            fc2: fc2.into(),
            act,
        }
    }

    /// The attention branch alone, `self_attn(layer_norm1(x))`, before the
    /// residual: what OTTER takes from CLIP's last layer.
    pub fn attention(&self, x: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        self.self_attn.forward(&self.layer_norm1.forward(x)?, mask)
    }

    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let x = (x + self.attention(x, mask)?)?;
        let h = self.layer_norm2.forward(&x)?;
        let h = self
            .fc2
            .forward(&self.act.forward(&self.fc1.forward(&h)?)?)?;
        x + h
    }
}

/// `encoder.layers.{i}` for `i < n`.
pub(crate) fn load_encoder(
    vb: VarBuilder,
    n: usize,
    dims: EncoderDims,
) -> candle_core::Result<Vec<EncoderLayer>> {
    load_encoder_with(vb, n, dims, CLIP_ATTENTION)
}

/// [`load_encoder`] with another attention layout.
pub(crate) fn load_encoder_with(
    vb: VarBuilder,
    n: usize,
    dims: EncoderDims,
    layout: AttentionLayout,
) -> candle_core::Result<Vec<EncoderLayer>> {
    let vb = vb.pp("encoder.layers");
    (0..n)
        .map(|i| EncoderLayer::load(vb.pp(i), dims, layout))
        .collect()
}

/// `[first, layer_1(first), layer_2(..), ...]`: transformers' hidden_states.
pub(crate) fn run_encoder(
    layers: &[EncoderLayer],
    first: Tensor,
    mask: Option<&Tensor>,
    taps: &Taps,
) -> candle_core::Result<Vec<Tensor>> {
    run_tapped(layers, first, taps, |layer, x| layer.forward(x, mask))
}

/// A `Conv2d` whose stride equals its kernel, as a matmul over flattened
/// patches: `[B, C, H, W]` to `[B, (H/ph)·(W/pw), D]` in row-major patch
/// order, like `conv(x).flatten(2).transpose(1, 2)`. Rows and columns beyond
/// the last whole patch are dropped, as the convolution does.
pub(crate) struct PatchEmbed {
    proj: Linear,
    channels: usize,
    patch: (usize, usize),
}

impl PatchEmbed {
    /// From the linear `[D, C·ph·pw]` a checkpoint stores instead of the
    /// conv (Moondream's `patch_emb`), its inputs in (C, ph, pw) order.
    pub fn from_linear(proj: candle_nn::Linear, channels: usize, patch: (usize, usize)) -> Self {
        Self {
            proj: proj.into(),
            channels,
            patch,
        }
    }

    /// `weight` `[D, C, ph, pw]` (plus `bias` `[D]` when `bias`).
    pub fn load(
        vb: VarBuilder,
        channels: usize,
        hidden: usize,
        patch: (usize, usize),
        bias: bool,
    ) -> candle_core::Result<Self> {
        let (ph, pw) = patch;
        let weight = vb
            .get((hidden, channels, ph, pw), "weight")?
            .reshape((hidden, channels * ph * pw))?;
        let bias = if bias {
            Some(vb.get(hidden, "bias")?)
        } else {
            None
        };
        Ok(Self {
            proj: Linear::new(weight, bias),
            channels,
            patch,
        })
    }

    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, h, w) = pixels.dims4()?;
        let (ph, pw) = self.patch;
        let (gh, gw) = (h / ph, w / pw);
        let x = pixels
            .narrow(2, 0, gh * ph)?
            .narrow(3, 0, gw * pw)?
            .reshape((b, self.channels, gh, ph, gw, pw))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b, gh * gw, self.channels * ph * pw))?;
        self.proj.forward(&x)
    }
}

/// transformers' `(1 - mask) * min` additive mask, `f32` `[B, 1, Lq, L]`:
/// 0 where a query may attend a key, `f32::MIN` elsewhere. `keep` is the
/// `[B, L]` 0/1 padding mask; `causal` also hides later keys.
pub(crate) fn additive_mask(keep: &Tensor, causal: bool) -> candle_core::Result<Tensor> {
    let (b, l) = keep.dims2()?;
    let keep = keep.to_dtype(DType::F32)?.reshape((b, 1, 1, l))?;
    let allowed = if causal {
        let tri: Vec<f32> = (0..l)
            .flat_map(|q| (0..l).map(move |k| if k <= q { 1.0 } else { 0.0 }))
            .collect();
        let tri = Tensor::from_vec(tri, (1, 1, l, l), keep.device())?;
        keep.broadcast_mul(&tri)?
    } else {
        keep
    };
    let min = f64::from(f32::MIN);
    allowed.affine(-min, min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn activations_match_torch() {
        // Values from torch 2.11: F.gelu, F.gelu(approximate="tanh"),
        // x * sigmoid(1.702 x), relu, silu at x = -1.5, 0.3, 2.0.
        let x = Tensor::new(&[-1.5f32, 0.3, 2.0], &Device::Cpu).unwrap();
        let cases: [(&str, [f32; 3]); 5] = [
            ("\"gelu\"", [-0.100_210_86, 0.185_373_44, 1.954_499_7]),
            (
                "\"gelu_pytorch_tanh\"",
                [-0.100_428_43, 0.185_370_94, 1.954_597_7],
            ),
            ("\"quick_gelu\"", [-0.108_337_8, 0.187_484_15, 1.935_658_6]),
            ("\"relu\"", [0.0, 0.3, 2.0]),
            ("\"silu\"", [-0.273_638_28, 0.172_332_76, 1.761_594]),
        ];
        for (name, want) in cases {
            let act: Activation = serde_json::from_str(name).unwrap();
            let got = act.forward(&x).unwrap().to_vec1::<f32>().unwrap();
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 1e-5, "{name}: {got:?} vs {want:?}");
            }
        }
        let alias: Activation = serde_json::from_str("\"gelu_new\"").unwrap();
        assert_eq!(alias, Activation::GeluTanh);
        assert!(serde_json::from_str::<Activation>("\"mish\"").is_err());
    }

    #[test]
    fn masks_hide_padding_and_the_future() {
        let keep = Tensor::new(&[[1u32, 1, 0]], &Device::Cpu).unwrap();
        let min = f32::MIN;
        let m = additive_mask(&keep, true)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .squeeze(0)
            .unwrap();
        assert_eq!(
            m.to_vec2::<f32>().unwrap(),
            vec![
                vec![0.0, min, min],
                vec![0.0, 0.0, min],
                vec![0.0, 0.0, min]
            ]
        );
        let m = additive_mask(&keep, false).unwrap();
        assert_eq!(m.dims(), &[1, 1, 1, 3]);
        assert_eq!(
            m.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![0.0, 0.0, min]
        );
    }

    #[test]
    fn patch_embed_is_a_strided_convolution() {
        // 1 channel, 2x3 patches, a 5x7 image: 2x2 patches, last row/col dropped.
        let dev = Device::Cpu;
        let w: Vec<f32> = (0..12).map(|i| i as f32 * 0.1 - 0.5).collect();
        let weight = Tensor::from_vec(w, (2, 1, 2, 3), &dev).unwrap();
        let bias = Tensor::new(&[0.25f32, -1.0], &dev).unwrap();
        let vb = VarBuilder::from_tensors(
            [
                ("weight".to_string(), weight.clone()),
                ("bias".to_string(), bias.clone()),
            ]
            .into(),
            DType::F32,
            &dev,
        );
        let pe = PatchEmbed::load(vb, 1, 2, (2, 3), true).unwrap();
        let px: Vec<f32> = (0..35).map(|i| ((i * 7) % 11) as f32).collect();
        let px = Tensor::from_vec(px, (1, 1, 5, 7), &dev).unwrap();
        let got = pe.forward(&px).unwrap();
        let conv = px
            .conv2d(&weight, 0, 1, 1, 1)
            .unwrap()
            .broadcast_add(&bias.reshape((1, 2, 1, 1)).unwrap())
            .unwrap();
        // Strided: pick every (2, 3)-th output of the stride-1 convolution.
        let mut want = vec![];
        for gy in 0..2 {
            for gx in 0..2 {
                for d in 0..2 {
                    let v = conv
                        .get(0)
                        .unwrap()
                        .get(d)
                        .unwrap()
                        .get(gy * 2)
                        .unwrap()
                        .get(gx * 3)
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                    want.push(v);
                }
            }
        }
        let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
        }
    }
}
