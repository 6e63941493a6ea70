//! Qwen2-VL's processor as transformers' PIL backend runs it: `smart_resize`
//! to multiples of `patch_size * merge_size` within `min_pixels` /
//! `max_pixels`, a Pillow-exact resize, rescale and normalise, then the
//! image flattened into patches (each repeated `temporal_patch_size` times)
//! in merge-block order; the prompt through the checkpoint's chat template
//! with `<|image_pad|>` expanded to the merged patch count; and the M-RoPE
//! positions of `get_rope_index`.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::DynamicImage;
use serde::Deserialize;

use crate::models::{ModelError, Result, read_json};
use crate::preprocess::{
    Filter, ImageProcessor, OPENAI_CLIP_MEAN, OPENAI_CLIP_STD, ProcessorKind, ResizeTo,
};

#[derive(Debug, Clone, Default, Deserialize)]
struct RawSize {
    shortest_edge: Option<u64>,
    longest_edge: Option<u64>,
    min_pixels: Option<u64>,
    max_pixels: Option<u64>,
}

/// `preprocessor_config.json` (or `processor_config.json`'s
/// `image_processor`) of `Qwen2VLImageProcessor`.
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
struct RawProcessor {
    do_resize: bool,
    size: Option<RawSize>,
    min_pixels: Option<u64>,
    max_pixels: Option<u64>,
    resample: u8,
    do_rescale: bool,
    rescale_factor: f64,
    do_normalize: bool,
    image_mean: Option<[f32; 3]>,
    image_std: Option<[f32; 3]>,
    do_convert_rgb: bool,
    patch_size: usize,
    temporal_patch_size: usize,
    merge_size: usize,
}

impl Default for RawProcessor {
    fn default() -> Self {
        Self {
            do_resize: true,
            size: None,
            min_pixels: None,
            max_pixels: None,
            resample: 3,
            do_rescale: true,
            rescale_factor: 1.0 / 255.0,
            do_normalize: true,
            image_mean: None,
            image_std: None,
            do_convert_rgb: true,
            patch_size: 14,
            temporal_patch_size: 2,
            merge_size: 2,
        }
    }
}

/// One image, ready for the vision tower.
#[derive(Debug, Clone)]
pub struct ImagePatches {
    /// `[grid_h * grid_w, C * T * p * p]` `f32`, merge-block order.
    pub pixel_values: Tensor,
    /// `(t, h, w)` in patches (`image_grid_thw`).
    pub grid: (usize, usize, usize),
}

impl ImagePatches {
    /// Tokens the image gives the language model.
    pub fn num_tokens(&self, merge: usize) -> usize {
        self.grid.0 * self.grid.1 * self.grid.2 / (merge * merge)
    }
}

/// The image side of the processor.
#[derive(Debug, Clone)]
pub struct QwenImageProcessor {
    base: ImageProcessor,
    filter: Filter,
    do_resize: bool,
    pub min_pixels: u64,
    pub max_pixels: u64,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
}

impl QwenImageProcessor {
    /// From `processor_config.json`'s `image_processor` (transformers 5) or
    /// `preprocessor_config.json` (the hub).
    pub fn load(dir: &Path) -> Result<Self> {
        let v5 = dir.join("processor_config.json");
        let hub = dir.join("preprocessor_config.json");
        let (path, value) = if v5.is_file() {
            match read_json(&v5)?.get("image_processor") {
                Some(v) => (v5, v.clone()),
                None if hub.is_file() => (hub.clone(), read_json(&hub)?),
                None => return Err(bad(&v5, "no `image_processor`")),
            }
        } else if hub.is_file() {
            (hub.clone(), read_json(&hub)?)
        } else {
            return Err(bad(
                &hub,
                "missing: a Qwen-VL checkpoint needs preprocessor_config.json or processor_config.json",
            ));
        };
        let raw: RawProcessor =
            serde_json::from_value(value).map_err(|e| bad(&path, e.to_string()))?;
        Self::from_raw(raw).map_err(|m| bad(&path, m))
    }

    fn from_raw(raw: RawProcessor) -> std::result::Result<Self, String> {
        let size = raw.size.clone().unwrap_or_default();
        // transformers: `size` first, then the `min_pixels`/`max_pixels`
        // keys override it.
        let min_pixels = raw
            .min_pixels
            .or(size.min_pixels)
            .or(size.shortest_edge)
            .unwrap_or(56 * 56);
        let max_pixels = raw
            .max_pixels
            .or(size.max_pixels)
            .or(size.longest_edge)
            .unwrap_or(28 * 28 * 1280);
        if raw.patch_size == 0 || raw.merge_size == 0 || raw.temporal_patch_size == 0 {
            return Err("patch_size, merge_size and temporal_patch_size must be positive".into());
        }
        if min_pixels > max_pixels {
            return Err(format!(
                "min_pixels {min_pixels} is larger than max_pixels {max_pixels}"
            ));
        }
        let base = ImageProcessor {
            kind: ProcessorKind::Clip,
            do_convert_rgb: raw.do_convert_rgb,
            resize: None,
            center_crop: None,
            rescale_factor: raw.do_rescale.then_some(raw.rescale_factor),
            normalize: raw.do_normalize.then(|| {
                (
                    raw.image_mean.unwrap_or(OPENAI_CLIP_MEAN.map(|v| v as f32)),
                    raw.image_std.unwrap_or(OPENAI_CLIP_STD.map(|v| v as f32)),
                )
            }),
        };
        Ok(Self {
            base,
            filter: Filter::from_pil_code(raw.resample).map_err(|e| e.to_string())?,
            do_resize: raw.do_resize,
            min_pixels,
            max_pixels,
            patch_size: raw.patch_size,
            temporal_patch_size: raw.temporal_patch_size,
            merge_size: raw.merge_size,
        })
    }

    /// `(height, width)` an image of `height x width` is resized to.
    pub fn target_size(&self, height: u32, width: u32) -> Result<(u32, u32)> {
        smart_resize(
            height,
            width,
            (self.patch_size * self.merge_size) as u32,
            self.min_pixels,
            self.max_pixels,
        )
    }

    /// The patches of one image.
    pub fn process(&self, image: &DynamicImage, channels: usize) -> Result<ImagePatches> {
        let (w, h) = (image.width(), image.height());
        let (th, tw) = if self.do_resize {
            self.target_size(h, w)?
        } else {
            (h, w)
        };
        let factor = (self.patch_size * self.merge_size) as u32;
        if th % factor != 0 || tw % factor != 0 || th == 0 || tw == 0 {
            return Err(ModelError::UnservableImage(format!(
                "a {w}x{h} image is not a multiple of {factor} px and the processor does not resize"
            )));
        }
        let processor = ImageProcessor {
            resize: Some((
                ResizeTo::Exact {
                    height: th,
                    width: tw,
                },
                self.filter,
            )),
            ..self.base.clone()
        };
        let chw = processor.preprocess(image)?;
        if channels != 3 {
            return Err(ModelError::InvalidInput(format!(
                "the vision tower takes {channels} channels; images have 3"
            )));
        }
        let values = chw.flatten_all()?.to_vec1::<f32>()?;
        let (p, m, t) = (self.patch_size, self.merge_size, self.temporal_patch_size);
        let (gh, gw) = (th as usize / p, tw as usize / p);
        let (hh, ww) = (th as usize, tw as usize);
        let per_patch = 3 * t * p * p;
        let mut out = Vec::with_capacity(gh * gw * per_patch);
        // Patch order (block row, block col, row in block, col in block);
        // values (channel, frame, y, x), each frame the same image.
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for mh in 0..m {
                    for mw in 0..m {
                        let (py, px) = ((bh * m + mh) * p, (bw * m + mw) * p);
                        for c in 0..3 {
                            for _ in 0..t {
                                for y in 0..p {
                                    let row = c * hh * ww + (py + y) * ww + px;
                                    out.extend_from_slice(&values[row..row + p]);
                                }
                            }
                        }
                    }
                }
            }
        }
        Ok(ImagePatches {
            pixel_values: Tensor::from_vec(out, (gh * gw, per_patch), &Device::Cpu)?,
            grid: (1, gh, gw),
        })
    }
}

fn bad(path: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Config {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// transformers' `smart_resize`: both sides multiples of `factor`, the area
/// within `[min_pixels, max_pixels]`, the aspect ratio kept as closely as
/// possible. Python's `round` (half to even) included.
pub fn smart_resize(
    height: u32,
    width: u32,
    factor: u32,
    min_pixels: u64,
    max_pixels: u64,
) -> Result<(u32, u32)> {
    let (h, w, f) = (f64::from(height), f64::from(width), f64::from(factor));
    if height == 0 || width == 0 {
        return Err(ModelError::UnservableImage(format!(
            "the image is {width}x{height}: it has no pixels"
        )));
    }
    if h.max(w) / h.min(w) > 200.0 {
        return Err(ModelError::UnservableImage(format!(
            "a {width}x{height} image is too thin: the aspect ratio must be below 200"
        )));
    }
    let mut h_bar = (h / f).round_ties_even() * f;
    let mut w_bar = (w / f).round_ties_even() * f;
    if h_bar * w_bar > max_pixels as f64 {
        let beta = (h * w / max_pixels as f64).sqrt();
        h_bar = f.max((h / beta / f).floor() * f);
        w_bar = f.max((w / beta / f).floor() * f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as u32, w_bar as u32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_matches_transformers() {
        // Values from transformers' smart_resize (factor 28).
        let r = |h, w, min, max| smart_resize(h, w, 28, min, max).unwrap();
        assert_eq!(r(128, 128, 3136, 12_845_056), (140, 140));
        // 70 / 28 = 2.5 rounds to even: 56.
        assert_eq!(r(70, 42, 56 * 56, 28 * 28 * 1280), (56, 56));
        // Upscaled to min_pixels, downscaled to max_pixels.
        assert_eq!(r(45, 31, 3136, 23520), (84, 56));
        assert_eq!(r(240, 320, 3136, 23520), (112, 168));
        assert!(matches!(
            smart_resize(1, 300, 28, 3136, 23520),
            Err(ModelError::UnservableImage(_))
        ));
    }
}
