//! Moondream's overlapping crops (`moondream/torch/image_crops.py`,
//! `overlap_crop_image`, and `vision.py`'s `prepare_crops`): a global crop
//! (the whole image resized to one crop) and a grid of crops of the image
//! resized so that the grid's crops overlap by `overlap_margin` patches on
//! each side, then `(x / 255 - 0.5) / 0.5`. The resizes are PIL's LANCZOS,
//! the code's fallback when pyvips is absent (pyvips' own `resize`, used
//! when it is installed, is not reproduced).

use candle_core::{Device, Tensor};
use image::{DynamicImage, RgbImage};

use super::config::VisionConfig;
use crate::models::Result;
use crate::preprocess::{Filter, resample};

/// One image's crops.
#[derive(Debug, Clone)]
pub struct Crops {
    /// `f32` `[1 + rows·cols, 3, crop, crop]`: the global crop, then the
    /// grid's crops in row-major order.
    pub pixel_values: Tensor,
    /// `(rows, cols)` of the grid.
    pub tiling: (usize, usize),
}

/// `overlap_crop_image`'s settings.
#[derive(Debug, Clone)]
pub struct OverlapCrops {
    crop: usize,
    patch: usize,
    margin: usize,
    max_crops: usize,
}

impl OverlapCrops {
    pub fn new(c: &VisionConfig) -> Self {
        Self {
            crop: c.crop_size,
            patch: c.enc_patch_size,
            margin: c.overlap_margin,
            max_crops: c.max_crops,
        }
    }

    /// Pixels a crop keeps past its margins.
    fn window(&self) -> usize {
        (self.crop / self.patch - 2 * self.margin) * self.patch
    }

    /// `select_tiling(h - 2·margin, w - 2·margin, window, max_crops)`.
    pub fn tiling(&self, height: usize, width: usize) -> (usize, usize) {
        let margins = 2 * (self.margin * self.patch) as i64;
        select_tiling(
            height as i64 - margins,
            width as i64 - margins,
            self.window() as i64,
            self.max_crops,
        )
    }

    /// The crops as `u8` RGB `[1 + rows·cols]` of `crop x crop`, and the
    /// tiling.
    pub fn crop_images(&self, image: &RgbImage) -> Result<(Vec<RgbImage>, (usize, usize))> {
        let (w, h) = image.dimensions();
        let (rows, cols) = self.tiling(h as usize, w as usize);
        let margins = 2 * self.margin * self.patch;
        let (target_h, target_w) = (
            rows * self.window() + margins,
            cols * self.window() + margins,
        );
        let side = self.crop as u32;
        let resized = resample::resize(image, target_w as u32, target_h as u32, Filter::Lanczos)?;
        let mut crops = Vec::with_capacity(1 + rows * cols);
        crops.push(resample::resize(image, side, side, Filter::Lanczos)?);
        for i in 0..rows {
            for j in 0..cols {
                let (y0, x0) = ((i * self.window()) as u32, (j * self.window()) as u32);
                // The region within the resized image; the rest stays 0.
                let mut crop = RgbImage::new(side, side);
                for y in 0..side.min(target_h as u32 - y0) {
                    for x in 0..side.min(target_w as u32 - x0) {
                        crop.put_pixel(x, y, *resized.get_pixel(x0 + x, y0 + y));
                    }
                }
                crops.push(crop);
            }
        }
        Ok((crops, (rows, cols)))
    }

    /// `prepare_crops` in `f32`: the image as RGB (`convert("RGB")`, alpha
    /// dropped), its crops, channels first, `(x / 255 - 0.5) / 0.5`.
    pub fn process(&self, image: &DynamicImage) -> Result<Crops> {
        let (crops, tiling) = self.crop_images(&image.to_rgb8())?;
        let s = self.crop;
        let mut data = Vec::with_capacity(crops.len() * 3 * s * s);
        for crop in &crops {
            for c in 0..3 {
                data.extend(crop.pixels().map(|p| normalise(p.0[c])));
            }
        }
        Ok(Crops {
            pixel_values: Tensor::from_vec(data, (crops.len(), 3, s, s), &Device::Cpu)?,
            tiling,
        })
    }
}

/// `x.div_(255.0).sub_(0.5).div_(0.5)` in `f32`.
pub fn normalise(x: u8) -> f32 {
    (x as f32 / 255.0 - 0.5) / 0.5
}

/// `select_tiling`: the grid of `window`-sized crops for an image of
/// `height x width` (margins taken off), at most `max_crops` of them.
fn select_tiling(height: i64, width: i64, window: i64, max_crops: usize) -> (usize, usize) {
    if height <= window || width <= window {
        return (1, 1);
    }
    let ceil = |a: i64| (a as f64 / window as f64).ceil() as usize;
    let (min_h, min_w) = (ceil(height), ceil(width));
    let max = max_crops as f64;
    if min_h * min_w > max_crops {
        let ratio = (max / (min_h * min_w) as f64).sqrt();
        let scaled = |m: usize| ((m as f64 * ratio).floor() as usize).max(1);
        return (scaled(min_h), scaled(min_w));
    }
    let (h, w) = (height as f64, width as f64);
    let mut h_tiles = ((max * h / w).sqrt().floor() as usize).max(min_h);
    let mut w_tiles = ((max * w / h).sqrt().floor() as usize).max(min_w);
    if h_tiles * w_tiles > max_crops {
        if w_tiles > h_tiles {
            w_tiles = max_crops / h_tiles;
        } else {
            h_tiles = max_crops / w_tiles;
        }
    }
    (h_tiles.max(1), w_tiles.max(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tilings_follow_select_tiling() {
        let c = OverlapCrops::new(&VisionConfig::default());
        assert_eq!(c.window(), 266);
        assert_eq!(c.tiling(128, 128), (1, 1));
        assert_eq!(c.tiling(480, 640), (2, 4));
        assert_eq!(c.tiling(700, 400), (4, 2));
        // More than max_crops at the minimum: scaled down.
        assert_eq!(c.tiling(4000, 4000), (3, 3));
    }
}
