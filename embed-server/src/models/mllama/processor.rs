//! The image processor of Mllama (`MllamaImageProcessorPil`, transformers'
//! PIL backend): the tile arrangement by the optimal-canvas rule (the
//! smallest upscale of the image to a canvas of at most `max_image_tiles`
//! tiles, else its largest downscale; a tie goes to the smallest canvas),
//! the image resized into that canvas keeping its aspect (Pillow's
//! BILINEAR unless `resample` says otherwise), padded with black to the
//! canvas, rescaled, normalized (mean and std 0.5 by default), and cut into
//! tiles row by row; zero tiles fill up to `max_image_tiles`. The
//! arrangement's index among the supported ones, plus 1, is the
//! `aspect_ratio_id`.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::DynamicImage;
use serde::Deserialize;

use crate::models::vlm::{bad, processor_configs};
use crate::models::{ModelError, Result};
use crate::preprocess::{Filter, ImageProcessor, ProcessorKind, convert_to_rgb, resample};

#[derive(Debug, Clone, Deserialize)]
struct RawSize {
    height: Option<u32>,
    width: Option<u32>,
}

#[derive(Debug, Clone, Deserialize)]
struct RawImages {
    do_resize: Option<bool>,
    do_pad: Option<bool>,
    size: Option<RawSize>,
    resample: Option<u8>,
    do_convert_rgb: Option<bool>,
    max_image_tiles: Option<usize>,
}

/// One image, processed.
#[derive(Debug, Clone)]
pub struct MllamaImage {
    /// `[max_image_tiles, 3, tile, tile]` `f32`: the tiles, then zeros.
    pub pixel_values: Tensor,
    /// Tiles holding the image (`num_tiles`).
    pub num_tiles: usize,
    /// The arrangement's index among [`supported_aspect_ratios`], plus 1.
    pub aspect_ratio_id: usize,
}

/// The image processor, from its config.
#[derive(Debug, Clone)]
pub struct MllamaProcessor {
    /// Rescale and normalize of the padded canvas.
    steps: ImageProcessor,
    filter: Filter,
    do_convert_rgb: bool,
    /// The side of a (square) tile.
    pub tile: u32,
    pub max_image_tiles: usize,
}

/// transformers' `get_all_supported_aspect_ratios`: every `(a, b)` with
/// `a × b ≤ max` in that loop order; `a` counts the canvas's tile rows.
pub fn supported_aspect_ratios(max: usize) -> Vec<(usize, usize)> {
    (1..=max)
        .flat_map(|a| (1..=max).map(move |b| (a, b)))
        .filter(|&(a, b)| a * b <= max)
        .collect()
}

impl MllamaProcessor {
    /// From `processor_config.json` (transformers 5) or the hub's
    /// `preprocessor_config.json`.
    pub fn load(dir: &Path) -> Result<Self> {
        let (_, path, mut images) = processor_configs(dir, "an Mllama")?;
        let raw: RawImages =
            serde_json::from_value(images.clone()).map_err(|e| bad(&path, e.to_string()))?;
        if raw.do_resize == Some(false) || raw.do_pad == Some(false) {
            return Err(bad(
                &path,
                "MllamaImageProcessor supports do_resize and do_pad true only",
            ));
        }
        let tile = match raw.size {
            None => 224,
            Some(RawSize {
                height: Some(h),
                width: Some(w),
            }) if h == w && h > 0 => h,
            Some(_) => return Err(bad(&path, "size needs one positive height and width")),
        };
        let max_image_tiles = raw.max_image_tiles.unwrap_or(4);
        if max_image_tiles == 0 {
            return Err(bad(&path, "max_image_tiles must be positive"));
        }
        let object = images
            .as_object_mut()
            .ok_or_else(|| bad(&path, "not a JSON object"))?;
        // Rescale and normalize are the shared steps with Mllama's defaults
        // (IMAGENET_STANDARD mean and std: SigLIP's); the resize is the
        // canvas's.
        for key in ["image_processor_type", "size", "crop_size"] {
            object.remove(key);
        }
        object.insert("do_resize".into(), false.into());
        object.insert("do_center_crop".into(), false.into());
        object.retain(|_, v| !v.is_null());
        let steps = ImageProcessor::from_json(&images.to_string(), ProcessorKind::Siglip)?;
        Ok(Self {
            steps,
            filter: Filter::from_pil_code(raw.resample.unwrap_or(2))?,
            do_convert_rgb: raw.do_convert_rgb.unwrap_or(true),
            tile,
            max_image_tiles,
        })
    }

    /// `(tile rows, tile columns)` of an image of `(height, width)`
    /// (`get_optimal_tiled_canvas`).
    pub fn arrangement(&self, (h, w): (u32, u32)) -> (usize, usize) {
        let ts = f64::from(self.tile);
        let options = supported_aspect_ratios(self.max_image_tiles);
        let scales: Vec<f64> = options
            .iter()
            .map(|&(a, b)| {
                let scale_h = a as f64 * ts / f64::from(h);
                let scale_w = b as f64 * ts / f64::from(w);
                if scale_w > scale_h { scale_h } else { scale_w }
            })
            .collect();
        let up = scales
            .iter()
            .copied()
            .filter(|&s| s >= 1.0)
            .reduce(f64::min);
        let selected = up.unwrap_or_else(|| {
            scales
                .iter()
                .copied()
                .filter(|&s| s < 1.0)
                .fold(f64::NEG_INFINITY, f64::max)
        });
        // numpy's argmin: the first of the smallest area.
        let mut best: Option<(usize, usize)> = None;
        for (&(a, b), &s) in options.iter().zip(&scales) {
            if s == selected && best.is_none_or(|(ba, bb)| a * b < ba * bb) {
                best = Some((a, b));
            }
        }
        best.unwrap_or((1, 1))
    }

    /// `(height, width)` the image is resized to inside a canvas of
    /// `(ch, cw)` (`get_image_size_fit_to_canvas`).
    fn fit_to_canvas(&self, (h, w): (u32, u32), (ch, cw): (u32, u32)) -> (u32, u32) {
        let target_w = w.clamp(self.tile, cw);
        let target_h = h.clamp(self.tile, ch);
        let scale_h = f64::from(target_h) / f64::from(h);
        let scale_w = f64::from(target_w) / f64::from(w);
        // `math.floor(x) or 1`, at most the target.
        let floor = |x: f64| (x.floor() as u32).max(1);
        if scale_w < scale_h {
            (floor(f64::from(h) * scale_w).min(target_h), target_w)
        } else {
            (target_h, floor(f64::from(w) * scale_h).min(target_w))
        }
    }

    /// One image's tiles, tile count and aspect-ratio id.
    pub fn process(&self, image: &DynamicImage) -> Result<MllamaImage> {
        let rgb = if self.do_convert_rgb {
            convert_to_rgb(image)
        } else {
            match image {
                DynamicImage::ImageRgb8(rgb) => rgb.clone(),
                _ => {
                    return Err(ModelError::InvalidInput(
                        "the processor does not convert to RGB and the image is not RGB".into(),
                    ));
                }
            }
        };
        let (w, h) = rgb.dimensions();
        if w == 0 || h == 0 {
            return Err(ModelError::UnservableImage(format!(
                "the image is {w}x{h}: it has no pixels"
            )));
        }
        let (rows, cols) = self.arrangement((h, w));
        let ts = self.tile;
        let canvas = (rows as u32 * ts, cols as u32 * ts);
        let (nh, nw) = self.fit_to_canvas((h, w), canvas);
        let resized = resample::resize(&rgb, nw, nh, self.filter)?;
        // Padded with zeros at the bottom and right before the rescale.
        let mut padded = image::RgbImage::new(canvas.1, canvas.0);
        image::imageops::replace(&mut padded, &resized, 0, 0);
        let pixels = self.steps.preprocess(&DynamicImage::ImageRgb8(padded))?;
        let t = ts as usize;
        let tiles = pixels
            .reshape((3, rows, t, cols, t))?
            .permute((1, 3, 0, 2, 4))?
            .reshape((rows * cols, 3, t, t))?;
        let num_tiles = rows * cols;
        let pixel_values = if num_tiles < self.max_image_tiles {
            tiles.pad_with_zeros(0, 0, self.max_image_tiles - num_tiles)?
        } else {
            tiles
        };
        let aspect_ratio_id = supported_aspect_ratios(self.max_image_tiles)
            .iter()
            .position(|&r| r == (rows, cols))
            .map_or(0, |i| i + 1);
        Ok(MllamaImage {
            pixel_values: pixel_values.contiguous()?.to_device(&Device::Cpu)?,
            num_tiles,
            aspect_ratio_id,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn processor(tile: u32, max: usize) -> MllamaProcessor {
        let dir =
            std::env::temp_dir().join(format!("mllama-processor-{}-{tile}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("preprocessor_config.json"),
            serde_json::json!({"size": {"height": tile, "width": tile}, "max_image_tiles": max})
                .to_string(),
        )
        .unwrap();
        MllamaProcessor::load(&dir).unwrap()
    }

    #[test]
    fn released_aspect_ratios_and_canvas_rule() {
        assert_eq!(
            supported_aspect_ratios(4),
            vec![
                (1, 1),
                (1, 2),
                (1, 3),
                (1, 4),
                (2, 1),
                (2, 2),
                (3, 1),
                (4, 1)
            ]
        );
        let p = processor(560, 4);
        // A 128-px frame upscales to one tile; 1120x560 (w x h) to two
        // columns; a large square to 2x2.
        assert_eq!(p.arrangement((128, 128)), (1, 1));
        assert_eq!(p.arrangement((560, 1120)), (1, 2));
        assert_eq!(p.arrangement((2000, 2000)), (2, 2));
        let frame = DynamicImage::ImageRgb8(image::RgbImage::new(128, 128));
        let out = p.process(&frame).unwrap();
        assert_eq!(out.pixel_values.dims(), [4, 3, 560, 560]);
        assert_eq!((out.num_tiles, out.aspect_ratio_id), (1, 1));
    }
}
