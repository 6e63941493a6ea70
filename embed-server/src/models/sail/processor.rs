//! SAIL's image processing and prompt, as GitHub ByteDance-Seed/SAIL's
//! `example.py` does them (the checkpoint ships no processor class and no
//! chat template; its model card runs example.py):
//!
//! - `Image.open(...).convert('RGB')`: alpha is dropped, not composited.
//! - `get_resize_output_image_size`: the longer side rounded up to a
//!   multiple of the patch, the shorter scaled with it (truncated) and
//!   rounded up too; past 4096 patches both sides shrink by the square root
//!   of the excess, rounded down to the patch.
//! - `get_transform`: torchvision `Resize((h, w))` on the PIL image, which
//!   is Pillow's BILINEAR `Image.resize` ([`crate::preprocess::resize`]),
//!   then `ToTensor` (`u8 / 255` in `f32`) and `Normalize` with ImageNet's
//!   mean and std (in `f32`).
//! - `preprocess_image`: non-overlapping patches, row by row, each flattened
//!   channel first (`[3, p, p]`).
//! - `prepare_image_textual_seq_norowsep` (`add_cls=False`) and the prompt:
//!   `<vision>` + `<vpatch>` per patch + `</vision>` + bos +
//!   `[INST] {prompt} [/INST]`, tokenised without special tokens.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::DynamicImage;

use crate::models::chat::token_text;
use crate::models::{ImageMarkers, ModelError, Result, read_json};
use crate::preprocess::{Filter, resize};

/// `get_resize_output_image_size`'s `max_token_num`.
pub const MAX_PATCHES: usize = 4096;

/// `get_transform`'s `Normalize` mean and std (Python floats, made `f32`
/// tensors by torchvision).
const MEAN: [f64; 3] = [0.485, 0.456, 0.406];
const STD: [f64; 3] = [0.229, 0.224, 0.225];

/// `get_transformer_and_tokenizer`'s vision tokens: the image's opening,
/// patch and closing tokens, then those example.py never writes (row and
/// frame separators, the class token), all reserved.
pub const VISION_BEGIN: &str = "<vision>";
pub const VISION_PATCH: &str = "<vpatch>";
pub const VISION_END: &str = "</vision>";
const UNUSED_VISION_TOKENS: [&str; 3] = ["<vrow_sep>", "<vframe_sep>", "<|vis_cls|>"];

/// `(width, height)` that `get_resize_output_image_size` gives an image of
/// `width x height` for `patch`-pixel patches, in the same `f64` steps as
/// Python; a side it rounds to 0 (an extreme aspect ratio past the patch
/// cap) is refused.
pub fn resized_size(width: u32, height: u32, patch: usize) -> Result<(u32, u32)> {
    let p = patch as f64;
    let (short, long) = if height <= width {
        (height, width)
    } else {
        (width, height)
    };
    let long_out = (f64::from(long) / p).ceil() * p;
    // `int(requested_new_long * short / long)`: an exact product, one division.
    let short_scaled = ((long_out as u64 * u64::from(short)) as f64 / f64::from(long)).trunc();
    let short_out = (short_scaled / p).ceil() * p;
    let (mut long_out, mut short_out) = (long_out, short_out);
    let patches = long_out * short_out / (p * p);
    if patches > MAX_PATCHES as f64 {
        let scale = (patches / MAX_PATCHES as f64).sqrt();
        long_out = (long_out / scale / p).trunc() * p;
        short_out = (short_out / scale / p).trunc() * p;
    }
    if short_out < 1.0 || long_out < 1.0 || long_out > f64::from(u32::MAX) {
        return Err(ModelError::UnservableImage(format!(
            "a {width}x{height} image resizes to no whole {patch}-pixel patch on one side (SAIL caps an image at {MAX_PATCHES} patches)"
        )));
    }
    let (long_out, short_out) = (long_out as u32, short_out as u32);
    Ok(if height <= width {
        (long_out, short_out)
    } else {
        (short_out, long_out)
    })
}

/// One image's patches.
#[derive(Debug, Clone)]
pub struct SailImage {
    /// `[rows * cols, 3 * p * p]` `f32` on the CPU (example.py's
    /// `vision_patches`).
    pub pixel_values: Tensor,
    /// `(rows, cols)` of the patch grid.
    pub grid: (usize, usize),
}

impl SailImage {
    pub fn num_patches(&self) -> usize {
        self.grid.0 * self.grid.1
    }
}

/// The pixels of one image as SAIL's `convert_image_base64_to_patches`
/// gives them for `patch`-pixel patches.
pub fn image_patches(image: &DynamicImage, patch: usize) -> Result<SailImage> {
    let (w, h) = (image.width(), image.height());
    if w == 0 || h == 0 {
        return Err(ModelError::UnservableImage(format!(
            "the image is {w}x{h}: it has no pixels"
        )));
    }
    let (out_w, out_h) = resized_size(w, h, patch)?;
    // Pillow's `convert('RGB')` drops alpha (16-bit images are reduced to
    // 8 bits by the `image` crate first).
    let rgb = resize(&image.to_rgb8(), out_w, out_h, Filter::Bilinear)?;
    let (rows, cols) = (out_h as usize / patch, out_w as usize / patch);
    let width = out_w as usize;
    let scale: [(f32, f32); 3] = std::array::from_fn(|c| (MEAN[c] as f32, STD[c] as f32));
    let raw = rgb.as_raw();
    let mut values = Vec::with_capacity(rows * cols * 3 * patch * patch);
    for r in 0..rows {
        for c in 0..cols {
            for (ch, (mean, std)) in scale.iter().enumerate() {
                for y in r * patch..(r + 1) * patch {
                    let row = &raw[(y * width + c * patch) * 3..(y * width + (c + 1) * patch) * 3];
                    values.extend(
                        row.chunks_exact(3)
                            .map(|px| (f32::from(px[ch]) / 255.0 - mean) / std),
                    );
                }
            }
        }
    }
    let n = rows * cols;
    Ok(SailImage {
        pixel_values: Tensor::from_vec(values, (n, 3 * patch * patch), &Device::Cpu)?,
        grid: (rows, cols),
    })
}

/// SAIL's prompt: the tokenizer, its bos text and the vision token ids.
pub struct SailPrompter {
    tokenizer: tokenizers::Tokenizer,
    bos: String,
    pub begin_id: u32,
    pub patch_id: u32,
    pub end_id: u32,
    markers: ImageMarkers,
}

impl SailPrompter {
    /// `tokenizer.json` and the bos token of `tokenizer_config.json` of the
    /// checkpoint in `dir`; the vocabulary must hold the vision tokens.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("tokenizer.json");
        let tokenizer =
            tokenizers::Tokenizer::from_file(&path).map_err(|e| ModelError::Tokenizer {
                dir: dir.to_path_buf(),
                message: e.to_string(),
            })?;
        let bos = token_text(&read_json(&dir.join("tokenizer_config.json"))?, "bos_token");
        let id = |token: &str| {
            tokenizer
                .token_to_id(token)
                .ok_or_else(|| ModelError::Tokenizer {
                    dir: dir.to_path_buf(),
                    message: format!("`{token}` is not in the vocabulary: not a SAIL tokenizer"),
                })
        };
        if bos.is_empty() {
            return Err(ModelError::Tokenizer {
                dir: dir.to_path_buf(),
                message:
                    "tokenizer_config.json names no bos_token, which SAIL's prompt starts with"
                        .into(),
            });
        }
        id(&bos)?;
        Ok(Self {
            begin_id: id(VISION_BEGIN)?,
            patch_id: id(VISION_PATCH)?,
            end_id: id(VISION_END)?,
            markers: ImageMarkers::new(
                [VISION_BEGIN, VISION_PATCH, VISION_END]
                    .into_iter()
                    .chain(UNUSED_VISION_TOKENS),
            ),
            tokenizer,
            bos,
        })
    }

    /// The vision tokens, which a prompt must not hold.
    pub fn markers(&self) -> &ImageMarkers {
        &self.markers
    }

    /// The ids of an image of `patches` patches and `prompt`, as example.py
    /// tokenises them.
    pub fn ids(&self, prompt: &str, patches: usize) -> Result<Vec<u32>> {
        let text = format!(
            "{VISION_BEGIN}{}{VISION_END}{}[INST] {prompt} [/INST]",
            VISION_PATCH.repeat(patches),
            self.bos
        );
        let encoding = self
            .tokenizer
            .encode(text, false)
            .map_err(|e| ModelError::Tokenizer {
                dir: Default::default(),
                message: e.to_string(),
            })?;
        let ids = encoding.get_ids().to_vec();
        // example.py asserts as much: the image block leads, one token per patch.
        let block = patches + 2;
        let laid_out = ids.len() > block
            && ids[0] == self.begin_id
            && ids[1..=patches].iter().all(|&i| i == self.patch_id)
            && ids[block - 1] == self.end_id
            && !ids[block..].contains(&self.patch_id);
        if !laid_out {
            return Err(ModelError::InvalidInput(
                "the tokenizer does not keep SAIL's vision tokens whole".into(),
            ));
        }
        Ok(ids)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_follows_get_resize_output_image_size() {
        // example.py's values (32-pixel patches).
        assert_eq!(resized_size(128, 128, 32).unwrap(), (128, 128));
        assert_eq!(resized_size(640, 480, 32).unwrap(), (640, 480));
        assert_eq!(resized_size(61, 22, 8).unwrap(), (64, 24));
        assert_eq!(resized_size(19, 45, 8).unwrap(), (24, 48));
        assert_eq!(resized_size(1, 1, 32).unwrap(), (32, 32));
        // 4096 patches are kept, more shrink.
        assert_eq!(resized_size(2048, 2048, 32).unwrap(), (2048, 2048));
        let (w, h) = resized_size(4000, 3000, 32).unwrap();
        assert!(w as usize / 32 * (h as usize / 32) <= MAX_PATCHES);
        assert!(matches!(
            resized_size(200_000, 10, 32),
            Err(ModelError::UnservableImage(_))
        ));
    }

    #[test]
    fn patches_are_row_major_and_channel_first() {
        // A 16x8 image of 8-pixel patches: two patches side by side.
        let img = image::RgbImage::from_fn(16, 8, |x, y| image::Rgb([x as u8, y as u8, 255]));
        let p = image_patches(&DynamicImage::ImageRgb8(img), 8).unwrap();
        assert_eq!(p.grid, (1, 2));
        let v = p.pixel_values.to_vec2::<f32>().unwrap();
        let norm = |x: u8, c: usize| (f32::from(x) / 255.0 - MEAN[c] as f32) / STD[c] as f32;
        // Patch 1, red channel, row 0, column 3: pixel x = 8 + 3.
        assert_eq!(v[1][3], norm(11, 0));
        // Patch 0, green channel (offset 64), row 2: y = 2.
        assert_eq!(v[0][64 + 2 * 8], norm(2, 1));
        assert_eq!(v[0][128], norm(255, 2));
    }
}
