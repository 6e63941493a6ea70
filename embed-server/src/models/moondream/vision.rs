//! Moondream's image encoder (`moondream/torch/vision.py`): a SigLIP-style
//! ViT over every crop (the patches through the linear `patch_emb`, learnt
//! `pos_emb`, pre-norm blocks with a fused `qkv`, `post_ln`; no class
//! token), then the projection: the grid crops' patch features stitched into
//! one map without their overlapping margins (`reconstruct_from_crops`),
//! adaptive-average-pooled back to one crop's grid, concatenated with the
//! global crop's features and through the `proj_mlp` MLP. The blocks are
//! `layers::EncoderLayer`s, the MLP `vlm::MlpProjector`.

use candle_core::{D, Device, Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

use super::config::VisionConfig;
use crate::models::Activation;
use crate::models::layers::{Attention, EncoderLayer, PatchEmbed};
use crate::models::vlm::MlpProjector;

pub struct Vision {
    patch_emb: PatchEmbed,
    /// `[1, grid², D]`.
    pos_emb: Tensor,
    blocks: Vec<EncoderLayer>,
    post_ln: LayerNorm,
    proj_mlp: MlpProjector,
    grid: usize,
    margin: usize,
}

/// A biased linear layer `[o, i]` under `vb`.
fn linear(i: usize, o: usize, vb: VarBuilder) -> candle_core::Result<candle_nn::Linear> {
    candle_nn::linear(i, o, vb)
}

impl Vision {
    /// The encoder under `vb` (`model.vision`).
    pub fn load(vb: VarBuilder, c: &VisionConfig) -> candle_core::Result<Self> {
        let dims = c.encoder_dims();
        let d = c.enc_dim;
        let eps = dims.layer_norm_eps;
        let patch = c.enc_patch_size;
        let grid = c.grid();
        let blocks = (0..c.enc_n_layers)
            .map(|i| {
                let b = vb.pp("blocks").pp(i);
                // `attn.qkv` `[3D, D]`: q, k, then v rows.
                let qkv = linear(d, 3 * d, b.pp("attn.qkv"))?;
                let part = |k: usize| -> candle_core::Result<candle_nn::Linear> {
                    let w = qkv.weight().narrow(0, k * d, d)?;
                    let bias = qkv.bias().map(|b| b.narrow(0, k * d, d)).transpose()?;
                    Ok(candle_nn::Linear::new(w, bias))
                };
                let heads = c.enc_n_heads;
                let attention = Attention::new(
                    part(0)?,
                    part(1)?,
                    part(2)?,
                    linear(d, d, b.pp("attn.proj"))?,
                    heads,
                    d / heads,
                )?;
                Ok(EncoderLayer::from_parts(
                    candle_nn::layer_norm(d, eps, b.pp("ln1"))?,
                    attention,
                    candle_nn::layer_norm(d, eps, b.pp("ln2"))?,
                    linear(d, c.enc_ff_dim, b.pp("mlp.fc1"))?,
                    linear(c.enc_ff_dim, d, b.pp("mlp.fc2"))?,
                    dims.hidden_act,
                ))
            })
            .collect::<candle_core::Result<_>>()?;
        let proj = vb.pp("proj_mlp");
        Ok(Self {
            patch_emb: PatchEmbed::from_linear(
                linear(c.in_channels * patch * patch, d, vb.pp("patch_emb"))?,
                c.in_channels,
                (patch, patch),
            ),
            pos_emb: vb.get((1, grid * grid, d), "pos_emb")?,
            blocks,
            post_ln: candle_nn::layer_norm(d, eps, vb.pp("post_ln"))?,
            proj_mlp: MlpProjector::from_linears(
                linear(2 * d, c.proj_inner_dim, proj.pp("fc1"))?,
                Activation::GeluTanh,
                linear(c.proj_inner_dim, c.proj_out_dim, proj.pp("fc2"))?,
            ),
            grid,
            margin: c.overlap_margin,
        })
    }

    /// `vision_encoder`: `[N, 3, crop, crop]` to `[N, grid², D]`, after
    /// `post_ln`.
    pub fn encode(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = self
            .patch_emb
            .forward(pixels)?
            .broadcast_add(&self.pos_emb)?;
        for block in &self.blocks {
            x = block.forward(&x, None)?;
        }
        self.post_ln.forward(&x)
    }

    /// One image's features `[grid², text D]` from its crops' encodings
    /// `[1 + rows·cols, grid², D]` (global first).
    pub fn project(&self, encoded: &Tensor, tiling: (usize, usize)) -> candle_core::Result<Tensor> {
        let (n, _, d) = encoded.dims3()?;
        let (rows, cols) = tiling;
        if n != 1 + rows * cols {
            candle_core::bail!("{n} crops for a {rows}x{cols} grid and the global crop");
        }
        let g = self.grid;
        let global = encoded.get(0)?;
        let local = encoded
            .narrow(0, 1, rows * cols)?
            .reshape((rows * cols, g, g, d))?;
        let stitched = self.stitch(&local, tiling)?;
        let pooled = adaptive_avg_pool(&stitched, g)?.reshape((g * g, d))?;
        self.proj_mlp
            .forward(&Tensor::cat(&[&global, &pooled], D::Minus1)?)
    }

    /// `reconstruct_from_crops` at one patch per pixel: each crop's patch
    /// grid `[g, g, D]` without the margins it shares with a neighbour,
    /// placed in one `[(g - 2m)·rows + 2m, (g - 2m)·cols + 2m, D]` map.
    fn stitch(&self, local: &Tensor, (rows, cols): (usize, usize)) -> candle_core::Result<Tensor> {
        let (g, m) = (self.grid, self.margin);
        // The kept span of a crop along one axis, by its index and count.
        let span = |i: usize, count: usize| {
            let start = if i == 0 { 0 } else { m };
            let end = if i + 1 == count { g } else { g - m };
            (start, end - start)
        };
        let mut bands = Vec::with_capacity(rows);
        for i in 0..rows {
            let (y, h) = span(i, rows);
            let pieces = (0..cols)
                .map(|j| {
                    let (x, w) = span(j, cols);
                    local.get(i * cols + j)?.narrow(0, y, h)?.narrow(1, x, w)
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            bands.push(Tensor::cat(&pieces, 1)?);
        }
        Tensor::cat(&bands, 0)
    }
}

/// `F.adaptive_avg_pool2d` of `x` `[H, W, D]` to `[out, out, D]`: cell `i`
/// averages rows `floor(i·H/out)..ceil((i+1)·H/out)` (and so for columns),
/// as two matmuls by averaging matrices.
fn adaptive_avg_pool(x: &Tensor, out: usize) -> candle_core::Result<Tensor> {
    let (h, w, d) = x.dims3()?;
    let dtype = x.dtype();
    let weights = |len: usize, device: &Device| {
        let mut m = vec![0f32; out * len];
        for i in 0..out {
            let (start, end) = (i * len / out, ((i + 1) * len).div_ceil(out));
            for j in start..end {
                m[i * len + j] = 1.0 / (end - start) as f32;
            }
        }
        Tensor::from_vec(m, (out, len), device)?.to_dtype(dtype)
    };
    let rows = weights(h, x.device())?;
    let cols = weights(w, x.device())?;
    // Rows: [out, H] x [H, W·D]; then columns: [out, W] x [W, out·D].
    let y = rows.matmul(&x.reshape((h, w * d))?)?.reshape((out, w, d))?;
    let y = y.transpose(0, 1)?.contiguous()?.reshape((w, out * d))?;
    let y = cols.matmul(&y)?.reshape((out, out, d))?;
    y.transpose(0, 1)?.contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adaptive_pooling_averages_the_windows_torch_takes() {
        // 5 -> 3: windows [0,2), [1,4), [3,5).
        let x = Tensor::arange(0f32, 5.0, &Device::Cpu)
            .unwrap()
            .reshape((5, 1, 1))
            .unwrap()
            .broadcast_as((5, 5, 1))
            .unwrap()
            .contiguous()
            .unwrap();
        let y = adaptive_avg_pool(&x, 3).unwrap();
        let col: Vec<f32> = y
            .narrow(1, 0, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(col, vec![0.5, 2.0, 3.5]);
    }
}
