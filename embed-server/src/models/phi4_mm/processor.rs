//! `Phi4MultimodalImageProcessor` (transformers' torchvision backend, the
//! only one it has): the "dynamic HD" transform. An image is resized to a
//! grid of crops — `ceil(w / crop) x ceil(h / crop)` crops, or, when that is
//! more than `dynamic_hd`, the grid of at most `dynamic_hd` crops closest to
//! its aspect ratio — keeping its aspect ratio with torchvision's `uint8`
//! antialiased bilinear resize, and padded white on the right or bottom; a
//! mask marks the patches that are image. Then rescale and normalise (fused
//! as transformers fuses them), and a global view: the whole HD image
//! resized to one crop (bicubic, no antialiasing, on the normalised floats).
//! The image tokens follow the model's layout: the global view's pooled
//! feature map with one separator per row, one global separator, and the
//! crops' pooled map cut to the image's useful rows and columns, again with
//! a separator per row.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::{DynamicImage, RgbImage};
use serde::Deserialize;

use crate::models::{ModelError, Result, read_json};
use crate::preprocess::convert_to_rgb;
use crate::preprocess::torch_resize::{bicubic_matrix, bilinear_aa_u8};

#[derive(Debug, Clone, Deserialize)]
struct Size {
    height: usize,
    width: usize,
}

/// The image processor's keys, with `Phi4MultimodalImageProcessor`'s
/// defaults.
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
struct RawProcessor {
    size: Size,
    patch_size: usize,
    dynamic_hd: usize,
    image_mean: Vec<f32>,
    image_std: Vec<f32>,
    do_rescale: bool,
    rescale_factor: f64,
    do_normalize: bool,
    resample: u8,
}

impl Default for RawProcessor {
    fn default() -> Self {
        Self {
            size: Size {
                height: 448,
                width: 448,
            },
            patch_size: 14,
            dynamic_hd: 36,
            image_mean: vec![0.5; 3],
            image_std: vec![0.5; 3],
            do_rescale: true,
            rescale_factor: 1.0 / 255.0,
            do_normalize: true,
            resample: 3,
        }
    }
}

/// One image, processed.
#[derive(Debug, Clone)]
pub struct HdImage {
    /// `[1 + crops, 3, crop, crop]` `f32`: the global view, then the crops
    /// row by row.
    pub pixel_values: Tensor,
    /// `[1 + crops, patches, patches]` `u8`: 1 where a patch is image.
    pub attention_mask: Tensor,
    /// The HD image's `(height, width)` (`image_sizes`).
    pub size: (usize, usize),
    /// Crops `(rows, cols)`.
    pub grid: (usize, usize),
    /// Pooled rows and columns of the crops that hold the image.
    pub useful: (usize, usize),
    /// Image tokens in the prompt.
    pub tokens: usize,
}

pub struct HdProcessor {
    pub crop: usize,
    pub patch: usize,
    pub dynamic_hd: usize,
    /// `(mean, std)` per channel applied to `u8` values.
    normalize: Vec<(f32, f32)>,
    rescale: Option<f32>,
}

impl HdProcessor {
    /// The processor of the checkpoint in `dir`: `processor_config.json`'s
    /// `image_processor` (native) or `preprocessor_config.json` (hub).
    pub fn load(dir: &Path) -> Result<Self> {
        let combined = dir.join("processor_config.json");
        let (path, value) = if combined.is_file() {
            let v = read_json(&combined)?;
            (
                combined,
                v.get("image_processor").cloned().unwrap_or_default(),
            )
        } else {
            let path = dir.join("preprocessor_config.json");
            let v = read_json(&path)?;
            (path, v)
        };
        let raw: RawProcessor = serde_json::from_value(value).map_err(|e| ModelError::Config {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let bad = |message: String| ModelError::Config {
            path: path.clone(),
            message,
        };
        if raw.size.height != raw.size.width {
            return Err(bad(
                "only square crop sizes are supported (as transformers)".into(),
            ));
        }
        if raw.patch_size == 0
            || !raw.size.height.is_multiple_of(raw.patch_size)
            || raw.dynamic_hd == 0
        {
            return Err(bad(format!(
                "crop size {} must be a multiple of patch_size {}, dynamic_hd positive",
                raw.size.height, raw.patch_size
            )));
        }
        if raw.resample != 3 {
            return Err(bad(format!(
                "resample {} for the global view: only bicubic (3) is implemented",
                raw.resample
            )));
        }
        if raw.image_mean.len() != 3 || raw.image_std.len() != 3 {
            return Err(bad("image_mean and image_std need 3 values".into()));
        }
        let rescale = raw.do_rescale.then_some(raw.rescale_factor as f32);
        let inverse = (1.0 / raw.rescale_factor) as f32;
        let normalize = raw
            .image_mean
            .iter()
            .zip(&raw.image_std)
            .map(|(&m, &s)| match (raw.do_normalize, raw.do_rescale) {
                // Fused: (x - mean / factor) / (std / factor).
                (true, true) => (m * inverse, s * inverse),
                (true, false) => (m, s),
                _ => (0.0, 1.0),
            })
            .collect();
        Ok(Self {
            crop: raw.size.height,
            patch: raw.patch_size,
            dynamic_hd: raw.dynamic_hd,
            normalize,
            rescale: rescale.filter(|_| !raw.do_normalize),
        })
    }

    /// Patches per crop side (`mask_size`).
    pub fn patches(&self) -> usize {
        self.crop / self.patch
    }

    /// `find_closest_aspect_ratio` over the grids of at most `dynamic_hd`
    /// crops, `(cols, rows)`.
    fn closest_grid(&self, width: usize, height: usize) -> (usize, usize) {
        let max = self.dynamic_hd;
        let mut ratios: Vec<(usize, usize)> = (1..=max)
            .flat_map(|i| (1..=max).map(move |j| (i, j)))
            .filter(|&(i, j)| i * j <= max)
            .collect();
        // Python sorts the set by area, stably from its (hash) order; ties
        // in area are broken by the area test below.
        ratios.sort_by_key(|&(i, j)| (i * j, i, j));
        let aspect = width as f64 / height as f64;
        let area = (width * height) as f64;
        let side = self.crop as f64;
        let mut best = (1, 1);
        let mut best_diff = f64::INFINITY;
        for (i, j) in ratios {
            let diff = (aspect - i as f64 / j as f64).abs();
            if diff < best_diff {
                best_diff = diff;
                best = (i, j);
            } else if diff == best_diff && area > 0.5 * side * side * (i * j) as f64 {
                best = (i, j);
            }
        }
        best
    }

    /// The processor's outputs for one image (CPU only).
    pub fn process(&self, image: &DynamicImage) -> Result<HdImage> {
        let rgb = convert_to_rgb(image);
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        if w == 0 || h == 0 {
            return Err(ModelError::UnservableImage("the image is empty".into()));
        }
        let side = self.crop;
        let (cols, rows) = {
            let (wc, hc) = (w.div_ceil(side), h.div_ceil(side));
            if wc * hc > self.dynamic_hd {
                self.closest_grid(w, h)
            } else {
                (wc, hc)
            }
        };
        let (tw, th) = (side * cols, side * rows);
        let ratio_w = tw as f64 / w as f64;
        let ratio_h = th as f64 / h as f64;
        let (new_w, new_h, pad_w, pad_h) = if ratio_w < ratio_h {
            let nh = (h as f64 * ratio_w) as usize;
            (tw, nh, 0, th.saturating_sub(nh))
        } else {
            let nw = (w as f64 * ratio_h) as usize;
            (nw, th, tw.saturating_sub(nw), 0)
        };
        if new_h.min(th) < 10 || new_w.min(tw) < 10 {
            return Err(ModelError::UnservableImage(format!(
                "a {w}x{h} image has too extreme an aspect ratio for this model's crops"
            )));
        }
        let resized = bilinear_aa_u8(&rgb, new_w as u32, new_h as u32)?;
        let hd = pad_white(&resized, tw, th);
        let p = self.patches();
        // The mask at patch resolution over the whole HD image.
        let (mask_h, mask_w) = (p * rows, p * cols);
        let cut_w = if pad_w >= self.patch {
            pad_w / self.patch
        } else {
            0
        };
        let cut_h = if pad_h >= self.patch {
            pad_h / self.patch
        } else {
            0
        };
        let keep = |y: usize, x: usize| y < mask_h - cut_h && x < mask_w - cut_w;
        let values = self.normalised(&hd);
        let global = self.global_view(&values, th, tw);
        let crops = rows * cols;
        let mut pixels = Vec::with_capacity((1 + crops) * 3 * side * side);
        pixels.extend_from_slice(&global);
        let mut mask = vec![1u8; p * p];
        for r in 0..rows {
            for c in 0..cols {
                for ch in 0..3 {
                    for y in 0..side {
                        let row = (ch * th + r * side + y) * tw + c * side;
                        pixels.extend_from_slice(&values[row..row + side]);
                    }
                }
                for y in 0..p {
                    mask.extend((0..p).map(|x| u8::from(keep(r * p + y, c * p + x))));
                }
            }
        }
        // Pooled rows/columns of image: the 2x2-subsampled mask's counts.
        let pooled = p.div_ceil(2);
        let useful_h = (0..rows * pooled)
            .filter(|&i| keep((i / pooled) * p + (i % pooled) * 2, 0))
            .count();
        let useful_w = (0..cols * pooled)
            .filter(|&i| keep(0, (i / pooled) * p + (i % pooled) * 2))
            .count();
        let tokens = pooled * (pooled + 1) + 1 + useful_h * (useful_w + 1);
        Ok(HdImage {
            pixel_values: Tensor::from_vec(pixels, (1 + crops, 3, side, side), &Device::Cpu)?,
            attention_mask: Tensor::from_vec(mask, (1 + crops, p, p), &Device::Cpu)?,
            size: (th, tw),
            grid: (rows, cols),
            useful: (useful_h, useful_w),
            tokens,
        })
    }

    /// `[3, H, W]` row-major `f32` of the padded HD image.
    fn normalised(&self, hd: &RgbImage) -> Vec<f32> {
        let (w, h) = (hd.width() as usize, hd.height() as usize);
        let raw = hd.as_raw();
        let mut out = vec![0f32; 3 * h * w];
        for (i, px) in raw.chunks_exact(3).enumerate() {
            for (c, &v) in px.iter().enumerate() {
                let x = f32::from(v);
                let (mean, std) = self.normalize[c];
                out[c * h * w + i] = match self.rescale {
                    Some(f) => x * f,
                    None => (x - mean) / std,
                };
            }
        }
        out
    }

    /// The HD image resized to one crop: `F.interpolate(mode="bicubic",
    /// align_corners=False)`, along the width then the height.
    fn global_view(&self, values: &[f32], h: usize, w: usize) -> Vec<f32> {
        let s = self.crop;
        let wx = bicubic_matrix(w, s);
        let wy = bicubic_matrix(h, s);
        let taps = |m: &[f32], n: usize, o: usize| -> Vec<(usize, f32)> {
            m[o * n..(o + 1) * n]
                .iter()
                .enumerate()
                .filter(|(_, w)| **w != 0.0)
                .map(|(i, w)| (i, *w))
                .collect()
        };
        let xt: Vec<_> = (0..s).map(|o| taps(&wx, w, o)).collect();
        let yt: Vec<_> = (0..s).map(|o| taps(&wy, h, o)).collect();
        let mut out = vec![0f32; 3 * s * s];
        let mut row = vec![0f32; s];
        for c in 0..3 {
            let plane = &values[c * h * w..(c + 1) * h * w];
            for (oy, ys) in yt.iter().enumerate() {
                let dst = &mut out[(c * s + oy) * s..(c * s + oy + 1) * s];
                dst.fill(0.0);
                for &(iy, wyv) in ys {
                    let src = &plane[iy * w..(iy + 1) * w];
                    for (ox, xs) in xt.iter().enumerate() {
                        row[ox] = xs.iter().map(|&(ix, wxv)| src[ix] * wxv).sum();
                    }
                    for (d, r) in dst.iter_mut().zip(&row) {
                        *d += r * wyv;
                    }
                }
            }
        }
        out
    }
}

/// `image` in the top-left corner of a white `width x height` canvas.
fn pad_white(image: &RgbImage, width: usize, height: usize) -> RgbImage {
    let mut out = RgbImage::from_pixel(width as u32, height as u32, image::Rgb([255, 255, 255]));
    image::imageops::replace(&mut out, image, 0, 0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn processor(dynamic_hd: usize) -> HdProcessor {
        HdProcessor {
            crop: 448,
            patch: 14,
            dynamic_hd,
            normalize: vec![(127.5, 127.5); 3],
            rescale: None,
        }
    }

    #[test]
    fn crops_follow_the_size_or_the_closest_aspect_ratio() {
        let p = processor(4);
        let img = |w, h| DynamicImage::ImageRgb8(RgbImage::new(w, h));
        let one = p.process(&img(128, 128)).unwrap();
        assert_eq!((one.grid, one.size), ((1, 1), (448, 448)));
        assert_eq!(one.tokens, 256 + 16 + 1 + 256 + 16);
        let wide = p.process(&img(150, 60)).unwrap();
        // 448 x 179 of image: 19 of 32 patch rows are padding.
        assert_eq!(wide.useful, (7, 16));
        assert_eq!(wide.tokens, 273 + 7 * 17);
        assert_eq!(p.process(&img(700, 500)).unwrap().grid, (2, 2));
        assert_eq!(p.process(&img(900, 950)).unwrap().grid, (2, 2));
        assert_eq!(p.process(&img(1000, 300)).unwrap().grid, (1, 3));
        assert!(matches!(
            p.process(&img(2000, 5)),
            Err(ModelError::UnservableImage(_))
        ));
    }
}
