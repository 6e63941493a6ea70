//! Molmo's processor (`MolmoProcessor.process` with the remote
//! `MolmoImageProcessor`): the global crop plus overlapping tiled crops of
//! one image, the image tokens that go before the prompt, and
//! `image_input_idx` / `image_masks`, which say where each pooled patch
//! feature lands and how much of each patch is padding.
//!
//! The bookkeeping follows the reference step for step (including its
//! quirks: the mask rows are shifted by one crop, and the patch order goes
//! through an inverse permutation), because the model was trained on it.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::DynamicImage;
use serde::Deserialize;
use tokenizers::Tokenizer;

use super::resize::resize;
use crate::models::{ImageMarkers, ModelError, Result, read_json};

/// `preprocessor_config.json` of a Molmo checkpoint; absent keys take the
/// remote code's defaults (the values every released Molmo uses).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct ProcessorConfig {
    pub max_crops: usize,
    pub overlap_margins: [usize; 2],
    pub base_image_input_size: [usize; 2],
    pub image_token_length_w: usize,
    pub image_token_length_h: usize,
    pub image_patch_size: usize,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
}

impl Default for ProcessorConfig {
    fn default() -> Self {
        Self {
            max_crops: 12,
            overlap_margins: [4, 4],
            base_image_input_size: [336, 336],
            image_token_length_w: 12,
            image_token_length_h: 12,
            image_patch_size: 14,
            // transformers' OPENAI_CLIP_MEAN / OPENAI_CLIP_STD.
            image_mean: [0.481_454_66, 0.457_827_5, 0.408_210_73],
            image_std: [0.268_629_54, 0.261_302_6, 0.275_777_1],
        }
    }
}

impl ProcessorConfig {
    /// `dir/preprocessor_config.json` when present, else the defaults.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("preprocessor_config.json");
        let config: Self = if path.is_file() {
            crate::models::parse_config(read_json(&path)?, &path)?
        } else {
            Self::default()
        };
        config.validate().map_err(|message| ModelError::Config {
            path: path.clone(),
            message,
        })?;
        Ok(config)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let [h, w] = self.base_image_input_size;
        let p = self.image_patch_size;
        let [left, right] = self.overlap_margins;
        if p == 0 || h != w || h % p != 0 {
            return Err(format!(
                "base_image_input_size {h}x{w} must be square and a multiple of image_patch_size {p}"
            ));
        }
        let patches = h / p;
        if left % 2 != 0 || left + right >= patches {
            return Err(format!(
                "overlap_margins [{left}, {right}] do not fit {patches} patches per crop"
            ));
        }
        if patches.div_ceil(2) != self.image_token_length_h
            || patches.div_ceil(2) != self.image_token_length_w
        {
            return Err("image_token_length_{w,h} must be half the patches per crop".into());
        }
        if self.max_crops == 0 {
            return Err("max_crops must be positive".into());
        }
        Ok(())
    }

    fn crop_size(&self) -> usize {
        self.base_image_input_size[0]
    }

    /// Patches per crop side.
    fn crop_patches(&self) -> usize {
        self.crop_size() / self.image_patch_size
    }

    pub(crate) fn tokens_per_crop(&self) -> usize {
        self.image_token_length_w * self.image_token_length_h
    }
}

/// The token ids the image block is written with, and the text's BOS.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpecialTokens {
    pub im_start: u32,
    pub im_end: u32,
    pub im_patch: u32,
    pub im_col: u32,
    /// `bos_token_id or eos_token_id`: `<|endoftext|>` for Qwen2 / OLMo.
    pub bos: u32,
    /// Greedy decoding stops after this token.
    pub eos: u32,
}

/// What the model takes for one image + prompt, as the reference processor
/// returns it (without the batch dimension). Tensors are on the CPU.
#[derive(Debug, Clone)]
pub struct MolmoInputs {
    /// `[BOS] + image tokens + prompt tokens`.
    pub input_ids: Vec<u32>,
    /// `[T, patches, patch_size² · 3]` `f32` normalised crops, crop 0 the
    /// global image; each patch flattened as (row, col, RGB).
    pub images: Tensor,
    /// `[T, tokens_per_crop]` `i64`: the `input_ids` position each pooled
    /// patch feature is added to; negative = dropped (overlap margin).
    pub image_input_idx: Tensor,
    /// `[T, patches]` `f32`: the non-padding fraction of each patch, for crop
    /// `t + 1` in row `t` and `-1` in the last row (the reference's layout).
    pub image_masks: Tensor,
}

impl MolmoInputs {
    pub fn seq_len(&self) -> usize {
        self.input_ids.len()
    }

    pub fn num_crops(&self) -> usize {
        self.images.dims().first().copied().unwrap_or(0)
    }
}

/// `" User: " + prompt + " Assistant:"` (`message_format="role"`,
/// `always_start_with_space=True`).
pub fn prompt_text(prompt: &str) -> String {
    format!(" User: {prompt} Assistant:")
}

/// The processor alone (tokenizer + image crops), without the model:
/// thread-safe, CPU only.
pub struct MolmoProcessor {
    config: ProcessorConfig,
    tokens: SpecialTokens,
    tokenizer: Tokenizer,
    /// The image tokens' text, which a prompt must not hold: the processor
    /// counts image positions by these ids.
    markers: ImageMarkers,
}

/// The text of Molmo's image tokens: start, end, patch, column end.
const IMAGE_TOKENS: [&str; 4] = ["<im_start>", "<im_end>", "<im_patch>", "<im_col>"];

/// A normalised, padded image: `h x w x 3` values and the rectangle of real
/// (non-padding) pixels.
struct Canvas {
    pixels: Vec<f32>,
    w: usize,
    /// `(top, left, height, width)` of the resized image inside the canvas.
    content: (usize, usize, usize, usize),
}

/// A token named in `tokenizer_config.json` (a string or `{content}`).
fn named_token<'a>(config: &'a serde_json::Value, key: &str) -> Option<&'a str> {
    match config.get(key)? {
        serde_json::Value::String(s) => Some(s),
        serde_json::Value::Object(o) => o.get("content")?.as_str(),
        _ => None,
    }
}

impl MolmoProcessor {
    /// `tokenizer.json`, `tokenizer_config.json` (its `eos_token` and
    /// `bos_token`) and, when present, `preprocessor_config.json` in `dir`.
    pub fn load(dir: &Path) -> Result<Self> {
        let tok_err = |message: String| ModelError::Tokenizer {
            dir: dir.to_path_buf(),
            message,
        };
        let tokenizer = Tokenizer::from_file(dir.join("tokenizer.json"))
            .map_err(|e| tok_err(format!("reading tokenizer.json: {e}")))?;
        let tok_config = read_json(&dir.join("tokenizer_config.json"))?;
        let eos = named_token(&tok_config, "eos_token")
            .ok_or_else(|| tok_err("tokenizer_config.json names no eos_token".into()))?;
        let bos = named_token(&tok_config, "bos_token");
        Self::new(tokenizer, ProcessorConfig::load(dir)?, eos, bos).map_err(tok_err)
    }

    /// The processor for `tokenizer`, whose image tokens (`<im_start>`,
    /// `<im_end>`, `<im_patch>`, `<im_col>`) are looked up in its vocabulary.
    /// The BOS is `bos_token`, or `eos_token` when there is none (Qwen2).
    pub fn new(
        tokenizer: Tokenizer,
        config: ProcessorConfig,
        eos_token: &str,
        bos_token: Option<&str>,
    ) -> std::result::Result<Self, String> {
        let id = |name: &str| {
            tokenizer
                .token_to_id(name)
                .ok_or_else(|| format!("`{name}` is not in the vocabulary"))
        };
        let eos = id(eos_token)?;
        let [start, end, patch, col] = IMAGE_TOKENS;
        let tokens = SpecialTokens {
            im_start: id(start)?,
            im_end: id(end)?,
            im_patch: id(patch)?,
            im_col: id(col)?,
            bos: bos_token.map_or(Ok(eos), id)?,
            eos,
        };
        config.validate()?;
        Ok(Self {
            config,
            tokens,
            tokenizer,
            markers: ImageMarkers::new(IMAGE_TOKENS),
        })
    }

    /// What a prompt must not hold ([`ImageMarkers`]).
    pub fn markers(&self) -> &ImageMarkers {
        &self.markers
    }

    pub fn config(&self) -> &ProcessorConfig {
        &self.config
    }

    pub fn special_tokens(&self) -> SpecialTokens {
        self.tokens
    }

    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }

    /// The reference processor's outputs for one image and prompt.
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<MolmoInputs> {
        let text = prompt_text(prompt);
        let text_ids = self
            .tokenizer
            .encode(text.as_str(), false)
            .map_err(|e| ModelError::InvalidInput(format!("tokenizing {prompt:?}: {e}")))?
            .get_ids()
            .to_vec();
        let rgb = image.to_rgb8();
        let (w, h) = rgb.dimensions();
        let (h, w) = (h as usize, w as usize);
        if h == 0 || w == 0 {
            return Err(ModelError::InvalidInput("the image is empty".into()));
        }
        // tf.image.convert_image_dtype: cast, then times f32(1 / 255).
        let inv = (1.0f64 / 255.0) as f32;
        let src: Vec<f32> = rgb.as_raw().iter().map(|&v| f32::from(v) * inv).collect();

        let c = &self.config;
        let (tokens_h, tokens_w) = (c.image_token_length_h, c.image_token_length_w);
        let per_crop = c.tokens_per_crop();
        let patches = c.crop_patches();
        let [left_margin, right_margin] = c.overlap_margins;
        let margin_px = c.image_patch_size * (left_margin + right_margin);
        let window_patches = patches - (left_margin + right_margin);
        let window = window_patches * c.image_patch_size;
        let (rows, cols) = select_tiling(
            h as f32 - margin_px as f32,
            w as f32 - margin_px as f32,
            window,
            c.max_crops,
        );
        let tiled = self.resize_and_pad(
            &src,
            (h, w),
            (rows * window + margin_px, cols * window + margin_px),
        )?;

        let n_tiled = rows * cols;
        let crop = c.crop_size();
        let patch_dim = c.image_patch_size * c.image_patch_size * 3;
        let mut crops = Vec::with_capacity((n_tiled + 1) * patches * patches * patch_dim);
        let global = self.resize_and_pad(&src, (h, w), (crop, crop))?;
        self.push_patches(&global, 0, 0, &mut crops);
        let mut masks = Vec::with_capacity((n_tiled + 1) * patches * patches);
        let mut order = vec![-1i64; n_tiled * per_crop];
        let mut on = 0i64;
        for i in 0..rows {
            let (crop_y0, crop_h) = crop_extent(i, rows, patches, left_margin, right_margin);
            for j in 0..cols {
                let (crop_x0, crop_w) = crop_extent(j, cols, patches, left_margin, right_margin);
                let (pooled_h, pooled_w) = (crop_h.div_ceil(2), crop_w.div_ceil(2));
                let base = (i * cols + j) * per_crop;
                for y in 0..pooled_h {
                    for x in 0..pooled_w {
                        order[base + (y + crop_y0) * tokens_w + x + crop_x0] = on;
                        on += 1;
                    }
                }
                let (y0, x0) = (i * window, j * window);
                self.push_patches(&tiled, y0, x0, &mut crops);
                self.push_masks(&tiled, y0, x0, &mut masks);
            }
        }
        masks.extend(std::iter::repeat_n(-1.0f32, patches * patches));

        // Crop-by-crop order to left-to-right order, projected back onto the
        // valid slots.
        let mut row_major = Vec::with_capacity(order.len());
        for i in 0..rows {
            for y in 0..tokens_h {
                for j in 0..cols {
                    let base = (i * cols + j) * per_crop + y * tokens_w;
                    row_major.extend(order[base..base + tokens_w].iter().filter(|&&o| o >= 0));
                }
            }
        }
        let mut next = row_major.into_iter();
        for o in order.iter_mut().filter(|o| **o >= 0) {
            *o = next.next().unwrap_or(-1);
        }
        // The global crop comes first.
        let order: Vec<i64> = (0..per_crop as i64)
            .chain(
                order
                    .iter()
                    .map(|&o| if o >= 0 { o + per_crop as i64 } else { -1 }),
            )
            .collect();

        // Image tokens: global, then the tiled grid.
        let t = &self.tokens;
        let mut image_tokens = vec![t.im_start];
        for _ in 0..tokens_h {
            image_tokens.extend(std::iter::repeat_n(t.im_patch, tokens_w));
            image_tokens.push(t.im_col);
        }
        image_tokens.push(t.im_end);
        let grid_h = rows * window_patches + left_margin + right_margin;
        let grid_w = cols * window_patches + left_margin + right_margin;
        image_tokens.push(t.im_start);
        for _ in 0..grid_h.div_ceil(2) {
            image_tokens.extend(std::iter::repeat_n(t.im_patch, grid_w.div_ceil(2)));
            image_tokens.push(t.im_col);
        }
        image_tokens.push(t.im_end);

        let image_input_idx = image_input_idx(&image_tokens, &order, t.im_patch)?;
        let mut input_ids = Vec::with_capacity(1 + image_tokens.len() + text_ids.len());
        input_ids.push(t.bos);
        input_ids.extend(image_tokens);
        input_ids.extend(text_ids);
        // Shift by one for the BOS.
        let image_input_idx: Vec<i64> = image_input_idx
            .into_iter()
            .map(|i| if i < 0 { i } else { i + 1 })
            .collect();

        let n = n_tiled + 1;
        Ok(MolmoInputs {
            input_ids,
            images: Tensor::from_vec(crops, (n, patches * patches, patch_dim), &Device::Cpu)?,
            image_input_idx: Tensor::from_vec(image_input_idx, (n, per_crop), &Device::Cpu)?,
            image_masks: Tensor::from_vec(masks, (n, patches * patches), &Device::Cpu)?,
        })
    }

    /// `resize_and_pad`: keep the aspect ratio (an `f32` scale, truncated
    /// sizes), resize, clip to `[0, 1]`, centre on a zero canvas, normalise.
    /// An image so thin that one side truncates to zero pixels is refused:
    /// the reference cannot resize to an empty size either, and padding it
    /// would silently drop its content.
    fn resize_and_pad(
        &self,
        src: &[f32],
        (h, w): (usize, usize),
        (out_h, out_w): (usize, usize),
    ) -> Result<Canvas> {
        let scale = (out_h as f32 / h as f32).min(out_w as f32 / w as f32);
        let sh = ((h as f32 * scale) as usize).min(out_h);
        let sw = ((w as f32 * scale) as usize).min(out_w);
        if sh == 0 || sw == 0 {
            return Err(ModelError::UnservableImage(format!(
                "the image is {w}x{h} (width x height): too thin for Molmo's processor, which scales it to {sw}x{sh} inside a {out_w}x{out_h} canvas; pad or crop it to a less extreme aspect ratio"
            )));
        }
        let mut resized = resize(src, (h, w, 3), (sh, sw));
        for v in &mut resized {
            *v = v.clamp(0.0, 1.0);
        }
        let (top, left) = ((out_h - sh) / 2, (out_w - sw) / 2);
        let mut pixels = vec![0f32; out_h * out_w * 3];
        for y in 0..sh {
            let dst = ((top + y) * out_w + left) * 3;
            pixels[dst..dst + sw * 3].copy_from_slice(&resized[y * sw * 3..(y + 1) * sw * 3]);
        }
        let c = &self.config;
        for px in pixels.chunks_exact_mut(3) {
            for ((v, m), s) in px.iter_mut().zip(c.image_mean).zip(c.image_std) {
                *v = (*v - m) / s;
            }
        }
        Ok(Canvas {
            pixels,
            w: out_w,
            content: (top, left, sh, sw),
        })
    }

    /// The crop at `(y0, x0)` as patches `(h w) (dh dw c)`.
    fn push_patches(&self, canvas: &Canvas, y0: usize, x0: usize, out: &mut Vec<f32>) {
        let p = self.config.image_patch_size;
        for py in 0..self.config.crop_patches() {
            for px in 0..self.config.crop_patches() {
                for dy in 0..p {
                    let row = ((y0 + py * p + dy) * canvas.w + x0 + px * p) * 3;
                    out.extend_from_slice(&canvas.pixels[row..row + p * 3]);
                }
            }
        }
    }

    /// The non-padding fraction of each patch of the crop at `(y0, x0)`.
    fn push_masks(&self, canvas: &Canvas, y0: usize, x0: usize, out: &mut Vec<f32>) {
        let p = self.config.image_patch_size;
        let (top, left, ch, cw) = canvas.content;
        let overlap = |a: usize, len: usize, b: usize, blen: usize| {
            (a + len).min(b + blen).saturating_sub(a.max(b))
        };
        for py in 0..self.config.crop_patches() {
            let ny = overlap(y0 + py * p, p, top, ch);
            for px in 0..self.config.crop_patches() {
                let nx = overlap(x0 + px * p, p, left, cw);
                out.push((ny * nx) as f32 / (p * p) as f32);
            }
        }
    }
}

/// The first patch row (column) of tiled crop `i` of `n` in its 2x2-pooled
/// token grid, and how many patches it contributes: inner crops lose both
/// margins, the outer ones keep the margin at the image border.
fn crop_extent(i: usize, n: usize, patches: usize, left: usize, right: usize) -> (usize, usize) {
    let start = if i == 0 { 0 } else { left / 2 };
    let mut len = patches - (left + right);
    if i == 0 {
        len += left;
    }
    if i == n - 1 {
        len += right;
    }
    (start, len)
}

/// `select_tiling`: the (rows, cols) with `rows * cols <= max_crops` that
/// needs the least upscaling to fit, or the least downscaling when every
/// tiling needs some. Ties go to fewer crops, then fewer rows.
fn select_tiling(h: f32, w: f32, window: usize, max_crops: usize) -> (usize, usize) {
    let mut tilings: Vec<(usize, usize)> = (1..=max_crops)
        .flat_map(|i| (1..=max_crops).map(move |j| (i, j)))
        .filter(|(i, j)| i * j <= max_crops)
        .collect();
    tilings.sort_by_key(|&(i, j)| (i * j, i));
    let scales: Vec<f32> = tilings
        .iter()
        .map(|&(i, j)| ((i * window) as f32 / h).min((j * window) as f32 / w))
        .collect();
    let pick = if scales.iter().all(|&s| s < 1.0) {
        // np.argmax: the first maximum.
        let best = scales.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        scales.iter().position(|&s| s == best)
    } else {
        let masked: Vec<f32> = scales
            .iter()
            .map(|&s| if s < 1.0 { 10e9 } else { s })
            .collect();
        let best = masked.iter().copied().fold(f32::INFINITY, f32::min);
        masked.iter().position(|&s| s == best)
    };
    tilings[pick.unwrap_or(0)]
}

/// `build_image_input_idx`: for each pooled slot in `order` (`-1` = none),
/// the position in `image_tokens` of the `<im_patch>` it fills, `-100` for
/// none.
fn image_input_idx(image_tokens: &[u32], order: &[i64], im_patch: u32) -> Result<Vec<i64>> {
    let positions: Vec<i64> = image_tokens
        .iter()
        .enumerate()
        .filter(|(_, t)| **t == im_patch)
        .map(|(i, _)| i as i64)
        .collect();
    let valid: Vec<usize> = order
        .iter()
        .enumerate()
        .filter(|(_, o)| **o >= 0)
        .map(|(i, _)| i)
        .collect();
    if valid.len() != positions.len() {
        return Err(ModelError::InvalidInput(format!(
            "{} pooled patches for {} patch tokens",
            valid.len(),
            positions.len()
        )));
    }
    // sorted[order[valid[k]]] = k, then slot valid[k] takes positions[sorted[k]].
    let mut sorted = vec![0usize; positions.len()];
    for (k, &slot) in valid.iter().enumerate() {
        let o = order[slot] as usize;
        let entry = sorted.get_mut(o).ok_or_else(|| {
            ModelError::InvalidInput(format!("patch order {o} past {} tokens", positions.len()))
        })?;
        *entry = k;
    }
    let mut out = vec![-100i64; order.len()];
    for (k, &slot) in valid.iter().enumerate() {
        out[slot] = positions[sorted[k]];
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiling_follows_the_reference() {
        // 128x128 and 320x240 fit one crop; 640x480 needs 2 rows x 3 cols.
        assert_eq!(select_tiling(16.0, 16.0, 224, 12), (1, 1));
        assert_eq!(select_tiling(128.0, 208.0, 224, 12), (1, 1));
        assert_eq!(select_tiling(368.0, 528.0, 224, 12), (2, 3));
        // Too large for 12 crops: the least downscaling.
        assert_eq!(select_tiling(10_000.0, 2_000.0, 224, 12), (6, 2));
    }

    #[test]
    fn crop_extents_cover_the_pooled_grid() {
        assert_eq!(crop_extent(0, 1, 24, 4, 4), (0, 24));
        assert_eq!(crop_extent(0, 2, 24, 4, 4), (0, 20));
        assert_eq!(crop_extent(1, 2, 24, 4, 4), (2, 20));
        assert_eq!(crop_extent(1, 3, 24, 4, 4), (2, 16));
    }

    #[test]
    fn config_defaults_and_validation() {
        let c = ProcessorConfig::default();
        assert!(c.validate().is_ok());
        let bad = ProcessorConfig {
            overlap_margins: [3, 4],
            ..c.clone()
        };
        assert!(bad.validate().is_err());
        let bad = ProcessorConfig {
            image_token_length_w: 10,
            ..c
        };
        assert!(bad.validate().is_err());
    }
}
