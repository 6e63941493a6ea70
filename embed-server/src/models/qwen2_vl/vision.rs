//! The Qwen-VL vision tower: a linear patch embedding (the Conv3d whose
//! kernel equals its stride), 2-D rotary positions in merge-block order,
//! pre-norm blocks — Qwen2-VL: LayerNorm and a plain MLP; Qwen2.5-VL:
//! RMSNorm, a SwiGLU MLP and window attention, the tokens reordered window
//! by window, except in `fullatt_block_indexes` — and the patch merger (each
//! `merge x merge` block normed, concatenated and projected by an MLP).
//!
//! The images of a batch are packed into one sequence, as transformers packs
//! them; attention runs per image (or per window), so each image sees only
//! itself. candle-transformers has no Qwen-VL tower, and its `qwen3_vl` /
//! `paddleocr_vl` pieces assume other norms and merges.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder};

use super::config::{Generation, VisionConfig};
use crate::models::Activation;
use crate::models::attention::{Mask, attend};
use crate::models::decoder::{RmsNorm, RopeAngles, inverse_frequencies};

enum Norm {
    Layer(LayerNorm),
    Rms(RmsNorm),
}

impl Norm {
    fn load(generation: Generation, size: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(match generation {
            Generation::Qwen2Vl => Self::Layer(candle_nn::layer_norm(size, 1e-6, vb)?),
            Generation::Qwen25Vl => Self::Rms(RmsNorm::load(size, 1e-6, vb)?),
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Layer(n) => n.forward(x),
            Self::Rms(n) => n.forward(x),
        }
    }
}

enum Mlp {
    Plain {
        fc1: Linear,
        fc2: Linear,
    },
    Gated {
        gate: Linear,
        up: Linear,
        down: Linear,
    },
}

struct Block {
    norm1: Norm,
    norm2: Norm,
    qkv: Linear,
    proj: Linear,
    mlp: Mlp,
    act: Activation,
    heads: usize,
}

impl Block {
    fn load(c: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (d, i) = (c.width, c.intermediate_size);
        let m = vb.pp("mlp");
        let mlp = match c.generation {
            Generation::Qwen2Vl => Mlp::Plain {
                fc1: candle_nn::linear(d, i, m.pp("fc1"))?,
                fc2: candle_nn::linear(i, d, m.pp("fc2"))?,
            },
            Generation::Qwen25Vl => Mlp::Gated {
                gate: candle_nn::linear(d, i, m.pp("gate_proj"))?,
                up: candle_nn::linear(d, i, m.pp("up_proj"))?,
                down: candle_nn::linear(i, d, m.pp("down_proj"))?,
            },
        };
        Ok(Self {
            norm1: Norm::load(c.generation, d, vb.pp("norm1"))?,
            norm2: Norm::load(c.generation, d, vb.pp("norm2"))?,
            qkv: candle_nn::linear(d, 3 * d, vb.pp("attn").pp("qkv"))?,
            proj: candle_nn::linear(d, d, vb.pp("attn").pp("proj"))?,
            mlp,
            act: c.hidden_act,
            heads: c.num_heads,
        })
    }

    /// `x` `[N, D]`; attention within each of `segments` (`start..end`).
    fn forward(
        &self,
        x: &Tensor,
        rope: &RopeAngles,
        segments: &[(usize, usize)],
    ) -> candle_core::Result<Tensor> {
        let (n, d) = x.dims2()?;
        let hd = d / self.heads;
        let qkv = self
            .qkv
            .forward(&self.norm1.forward(x)?)?
            .reshape((n, 3, self.heads, hd))?
            .permute((1, 2, 0, 3))?; // [3, H, N, hd]
        let q = rope.apply(&qkv.get(0)?.unsqueeze(0)?)?;
        let k = rope.apply(&qkv.get(1)?.unsqueeze(0)?)?;
        let v = qkv.get(2)?.unsqueeze(0)?;
        let scale = (hd as f64).powf(-0.5);
        let att = attend(&q, &k, &v, Some(scale), &Mask::Segments(segments))?
            .squeeze(0)?
            .transpose(0, 1)?
            .reshape((n, d))?;
        let h = (x + self.proj.forward(&att)?)?;
        let y = self.norm2.forward(&h)?;
        let ff = match &self.mlp {
            Mlp::Plain { fc1, fc2 } => fc2.forward(&self.act.forward(&fc1.forward(&y)?)?)?,
            Mlp::Gated { gate, up, down } => {
                down.forward(&(self.act.forward(&gate.forward(&y)?)? * up.forward(&y)?)?)?
            }
        };
        h + ff
    }
}

struct Merger {
    ln_q: Norm,
    fc1: Linear,
    fc2: Linear,
    unit: usize,
}

impl Merger {
    fn load(c: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let unit = c.spatial_merge_size * c.spatial_merge_size;
        let wide = c.width * unit;
        Ok(Self {
            ln_q: Norm::load(c.generation, c.width, vb.pp("ln_q"))?,
            fc1: candle_nn::linear(wide, wide, vb.pp("mlp").pp("0"))?,
            fc2: candle_nn::linear(wide, c.out_width, vb.pp("mlp").pp("2"))?,
            unit,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (n, d) = x.dims2()?;
        let x = self
            .ln_q
            .forward(x)?
            .reshape((n / self.unit, d * self.unit))?;
        self.fc2.forward(&self.fc1.forward(&x)?.gelu_erf()?)
    }
}

/// The tower.
pub(crate) struct VisionTower {
    patch_embed: Tensor,
    blocks: Vec<Block>,
    merger: Merger,
    config: VisionConfig,
    inv_freq: Vec<f32>,
    device: Device,
    dtype: DType,
}

/// One image's place in the packed sequence.
struct Layout {
    /// Order of the merge units in the sequence the blocks see (identity
    /// for Qwen2-VL; window by window for Qwen2.5-VL).
    units: Vec<usize>,
    /// Window segments (`start..end` in patches), in that order.
    windows: Vec<(usize, usize)>,
}

impl VisionTower {
    pub fn load(c: &VisionConfig, vb: VarBuilder, dtype: DType) -> candle_core::Result<Self> {
        let patch_embed = vb
            .pp("patch_embed")
            .pp("proj")
            .get(
                (
                    c.width,
                    c.in_channels,
                    c.temporal_patch_size,
                    c.patch_size,
                    c.patch_size,
                ),
                "weight",
            )?
            .reshape((c.width, c.patch_values()))?;
        let blocks = (0..c.depth)
            .map(|i| Block::load(c, vb.pp("blocks").pp(i)))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            patch_embed,
            blocks,
            merger: Merger::load(c, vb.pp("merger"))?,
            inv_freq: inverse_frequencies(c.rope_theta, c.head_dim() / 2),
            config: c.clone(),
            device: vb.device().clone(),
            dtype,
        })
    }

    /// Merged tokens `[n_i, out_width]` of each image: `pixels[i]`
    /// `[h_i * w_i, C*T*p*p]` with `grids[i] = (h_i, w_i)` in patches.
    pub fn forward(
        &self,
        pixels: &[&Tensor],
        grids: &[(usize, usize)],
    ) -> candle_core::Result<Vec<Tensor>> {
        let m = self.config.spatial_merge_size;
        let unit = m * m;
        let layouts: Vec<Layout> = grids.iter().map(|&(h, w)| self.layout(h, w)).collect();
        // The packed sequence, each image's units in its layout's order.
        let mut order = Vec::new();
        let mut angles = Vec::new();
        let mut full = Vec::new();
        let mut windows = Vec::new();
        let mut offset = 0usize;
        for (layout, &(h, w)) in layouts.iter().zip(grids) {
            let positions = patch_positions(h, w, m);
            for &u in &layout.units {
                for (p, &(y, x)) in positions.iter().enumerate().skip(u * unit).take(unit) {
                    order.push((offset + p) as u32);
                    angles.extend(self.inv_freq.iter().map(|f| y as f32 * f));
                    angles.extend(self.inv_freq.iter().map(|f| x as f32 * f));
                }
            }
            full.push((offset, offset + h * w));
            windows.extend(
                layout
                    .windows
                    .iter()
                    .map(|&(s, e)| (offset + s, offset + e)),
            );
            offset += h * w;
        }
        let n = offset;
        let x = Tensor::cat(pixels, 0)?
            .to_device(&self.device)?
            .to_dtype(self.dtype)?;
        let order_t = Tensor::from_vec(order.clone(), n, &self.device)?;
        let mut x = x
            .index_select(&order_t, 0)?
            .matmul(&self.patch_embed.t()?)?;
        let rope = RopeAngles::from_angles(&angles, 1, n, &self.device)?;
        for (i, block) in self.blocks.iter().enumerate() {
            let segments = match self.config.generation {
                Generation::Qwen25Vl if !self.config.fullatt_block_indexes.contains(&i) => &windows,
                _ => &full,
            };
            x = block.forward(&x, &rope, segments)?;
        }
        let merged = self.merger.forward(&x)?;
        // Back to each image's row-major merged order.
        let mut back = vec![0u32; n / unit];
        for (at, chunk) in order.chunks(unit).enumerate() {
            back[chunk[0] as usize / unit] = at as u32;
        }
        let merged = merged.index_select(&Tensor::from_vec(back, n / unit, &self.device)?, 0)?;
        let mut out = Vec::with_capacity(grids.len());
        let mut start = 0;
        for &(h, w) in grids {
            let tokens = h * w / unit;
            out.push(merged.narrow(0, start, tokens)?);
            start += tokens;
        }
        Ok(out)
    }

    /// The unit order and window segments of an `h x w`-patch image:
    /// `get_vision_window_index` (Qwen2.5-VL), or one window (Qwen2-VL).
    fn layout(&self, h: usize, w: usize) -> Layout {
        let m = self.config.spatial_merge_size;
        let unit = m * m;
        let (lh, lw) = (h / m, w / m);
        if self.config.generation == Generation::Qwen2Vl {
            return Layout {
                units: (0..lh * lw).collect(),
                windows: vec![(0, h * w)],
            };
        }
        let side = self.config.window_size / m / self.config.patch_size;
        let mut units = Vec::with_capacity(lh * lw);
        let mut windows = Vec::new();
        for wy in (0..lh).step_by(side) {
            for wx in (0..lw).step_by(side) {
                let start = units.len() * unit;
                for y in wy..(wy + side).min(lh) {
                    for x in wx..(wx + side).min(lw) {
                        units.push(y * lw + x);
                    }
                }
                windows.push((start, units.len() * unit));
            }
        }
        Layout { units, windows }
    }
}

/// `(row, col)` of every patch of an `h x w` grid in merge-block order.
fn patch_positions(h: usize, w: usize, m: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::with_capacity(h * w);
    for bh in 0..h / m {
        for bw in 0..w / m {
            for mh in 0..m {
                for mw in 0..m {
                    out.push((bh * m + mh, bw * m + mw));
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patch_positions_are_block_major() {
        let p = patch_positions(2, 4, 2);
        assert_eq!(p[..4], [(0, 0), (0, 1), (1, 0), (1, 1)]);
        assert_eq!(p[4], (0, 2));
    }
}
