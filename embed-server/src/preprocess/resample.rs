//! Pillow's resampling for 8-bit RGB images, ported so that a resize here
//! gives the same bytes as `PIL.Image.resize` does for the HF image
//! processors, at any pair of sizes (checked against Pillow 13 on random
//! sizes, up and down, by `tests/pillow_resize.rs`).
//!
//! The convolution filters (`ImagingResample` in `libImaging/Resample.c`):
//! two separable passes, each rounding back to `u8`, in the order Pillow 13
//! picks (see [`resize`]); a horizontal pass that comes first covers only the
//! rows the vertical pass reads. A pass is skipped when its size does not
//! change. Per output pixel the filter is stretched by the downscale factor
//! (that is the antialiasing), its taps are normalised to sum to one in
//! `f64`, then turned into fixed-point integers with 22 fractional bits, and
//! the sum starts at one half for rounding.
//!
//! NEAREST is not a convolution: Pillow runs it as an affine transform
//! (`ImagingScaleAffine` in `libImaging/Geometry.c`) whose source coordinate
//! starts at half a step and is advanced by adding the step in `f64`, then
//! truncated. The accumulated sum rounds differently from `(i + 0.5) * step`
//! for many size pairs, so it is reproduced as it is.

use std::ops::Range;

use image::RgbImage;

use super::PreprocessError;

/// The filters of `PIL.Image.Resampling` that HF processors name (Pillow
/// 13's MKS2013 and MKS2021, codes 6 and 7, are not supported).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    Nearest,
    Box,
    Bilinear,
    Hamming,
    Bicubic,
    Lanczos,
}

impl Filter {
    /// The filter for PIL's integer code, as HF stores it in `resample`.
    pub fn from_pil_code(code: u8) -> Result<Self, PreprocessError> {
        match code {
            0 => Ok(Self::Nearest),
            1 => Ok(Self::Lanczos),
            2 => Ok(Self::Bilinear),
            3 => Ok(Self::Bicubic),
            4 => Ok(Self::Box),
            5 => Ok(Self::Hamming),
            other => Err(PreprocessError::UnsupportedResample(other)),
        }
    }

    /// The convolution kernel's support, or `None` for NEAREST.
    fn support(self) -> Option<f64> {
        Some(match self {
            Self::Nearest => return None,
            Self::Box => 0.5,
            Self::Bilinear | Self::Hamming => 1.0,
            Self::Bicubic => 2.0,
            Self::Lanczos => 3.0,
        })
    }

    fn eval(self, x: f64) -> f64 {
        match self {
            // Never evaluated: NEAREST has no support (see `support`).
            Self::Nearest => 0.0,
            Self::Box => {
                if x > -0.5 && x <= 0.5 {
                    1.0
                } else {
                    0.0
                }
            }
            Self::Bilinear => {
                let x = x.abs();
                if x < 1.0 { 1.0 - x } else { 0.0 }
            }
            Self::Hamming => {
                let x = x.abs();
                if x == 0.0 {
                    1.0
                } else if x >= 1.0 {
                    0.0
                } else {
                    let x = x * std::f64::consts::PI;
                    // Pillow writes these constants as C `float` literals.
                    x.sin() / x * (f64::from(0.54f32) + f64::from(0.46f32) * x.cos())
                }
            }
            Self::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            Self::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
        }
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Fixed-point taps for one axis: output `i` reads `len[i]` input samples
/// starting at `start[i]`, weighted by `weights[i * ksize ..]`.
struct Coeffs {
    ksize: usize,
    start: Vec<usize>,
    len: Vec<usize>,
    weights: Vec<i32>,
}

/// `precompute_coeffs` + `normalize_coeffs_8bpc` for the box `[0, in_size)`
/// of a convolution filter whose kernel has `support`.
fn precompute(in_size: usize, out_size: usize, filter: Filter, support: f64) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = support * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut start = Vec::with_capacity(out_size);
    let mut len = Vec::with_capacity(out_size);
    let mut weights = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates toward zero; negatives are clamped anyway.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin);
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(n) {
            let w = filter.eval(((x + xmin) as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for (x, kx) in k.iter().enumerate().take(n) {
            let w = if ww != 0.0 { kx / ww } else { *kx };
            let fixed = w * f64::from(1u32 << PRECISION_BITS);
            weights[xx * ksize + x] = if w < 0.0 {
                (-0.5 + fixed) as i32
            } else {
                (0.5 + fixed) as i32
            };
        }
        start.push(xmin);
        len.push(n);
    }
    Coeffs {
        ksize,
        start,
        len,
        weights,
    }
}

fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// The horizontal pass: output columns `cols` for `rows` rows of `src`
/// (`src_w` wide) starting at row `src_y0`. Column `c` of `src` is source
/// column `src_x0 + c`.
fn horizontal(
    src: &[u8],
    src_w: usize,
    src_x0: usize,
    src_y0: usize,
    rows: usize,
    c: &Coeffs,
    cols: Range<usize>,
) -> Vec<u8> {
    let mut out = Vec::with_capacity(rows * cols.len() * 3);
    for yy in 0..rows {
        let row = &src[(yy + src_y0) * src_w * 3..(yy + src_y0 + 1) * src_w * 3];
        for xx in cols.clone() {
            let k = &c.weights[xx * c.ksize..xx * c.ksize + c.len[xx]];
            let x0 = c.start[xx] - src_x0;
            let mut acc = [1i64 << (PRECISION_BITS - 1); 3];
            for (x, &kx) in k.iter().enumerate() {
                let px = &row[(x0 + x) * 3..(x0 + x) * 3 + 3];
                for ch in 0..3 {
                    acc[ch] += i64::from(px[ch]) * i64::from(kx);
                }
            }
            out.extend(acc.map(clip8));
        }
    }
    out
}

/// The vertical pass: output rows `rows` for the columns `src_cols` of `src`
/// (`src_w` wide). Row `r` of `src` is source row `src_y0 + r`.
fn vertical(
    src: &[u8],
    src_w: usize,
    src_y0: usize,
    c: &Coeffs,
    rows: Range<usize>,
    src_cols: Range<usize>,
) -> Vec<u8> {
    let mut out = Vec::with_capacity(rows.len() * src_cols.len() * 3);
    for yy in rows {
        let k = &c.weights[yy * c.ksize..yy * c.ksize + c.len[yy]];
        let y0 = c.start[yy] - src_y0;
        for xx in src_cols.clone() {
            let mut acc = [1i64 << (PRECISION_BITS - 1); 3];
            for (y, &ky) in k.iter().enumerate() {
                let at = ((y0 + y) * src_w + xx) * 3;
                for ch in 0..3 {
                    acc[ch] += i64::from(src[at + ch]) * i64::from(ky);
                }
            }
            out.extend(acc.map(clip8));
        }
    }
    out
}

/// `ImagingScaleAffine`'s source index for every output index along one
/// axis: the position starts at half a step and the step is added, in `f64`
/// (the step is `(double)(float)in_size / out_size`, as Pillow's box is
/// `float`); `None` where it falls outside the source (Pillow leaves such
/// pixels zero, which no size pair reaches in practice).
fn nearest_indices(in_size: usize, out_size: usize) -> Vec<Option<usize>> {
    let step = f64::from(in_size as f32) / out_size as f64;
    let mut pos = step * 0.5;
    (0..out_size)
        .map(|_| {
            // C's COORD(): -1 below zero, else truncation toward zero.
            let index = (pos >= 0.0)
                .then_some(pos as usize)
                .filter(|&i| i < in_size);
            pos += step;
            index
        })
        .collect()
}

/// NEAREST: the window `rows` x `cols` of the `out` (width, height) resize
/// of `src` (`size` = (width, height), rows `stride` pixels long).
fn nearest(
    src: &[u8],
    stride: usize,
    size: (usize, usize),
    out: (usize, usize),
    rows: Range<usize>,
    cols: Range<usize>,
) -> Vec<u8> {
    let xs = nearest_indices(size.0, out.0);
    let ys = nearest_indices(size.1, out.1);
    let mut data = Vec::with_capacity(rows.len() * cols.len() * 3);
    for y in rows {
        for x in cols.clone() {
            match (ys[y], xs[x]) {
                (Some(sy), Some(sx)) => {
                    let at = (sy * stride + sx) * 3;
                    data.extend_from_slice(&src[at..at + 3]);
                }
                _ => data.extend_from_slice(&[0; 3]),
            }
        }
    }
    data
}

/// Resize an RGB image to `width` x `height` exactly as Pillow 13's
/// `Image.resize((width, height), resample=filter)` does for mode "RGB".
///
/// Pillow 13 runs the vertical pass first when the height shrinks by more
/// than twice as many pixels as the width (`in_h - h > 2 (in_w - w)`);
/// earlier Pillows always ran the horizontal pass first, which gives
/// different roundings for those sizes.
pub fn resize(
    image: &RgbImage,
    width: u32,
    height: u32,
    filter: Filter,
) -> Result<RgbImage, PreprocessError> {
    let data = resize_window(
        image,
        width,
        height,
        filter,
        0..height as usize,
        0..width as usize,
    )?;
    RgbImage::from_raw(width, height, data).ok_or(PreprocessError::EmptyImage { width, height })
}

/// The pixels `rows` x `cols` of [`resize`]'s result, computed alone (each
/// output pixel depends only on its own taps, so they are the same bytes):
/// a center crop of an extreme aspect ratio never materialises the whole
/// resized image. Row-major RGB, `rows.len() x cols.len()`.
pub(crate) fn resize_window(
    image: &RgbImage,
    width: u32,
    height: u32,
    filter: Filter,
    rows: Range<usize>,
    cols: Range<usize>,
) -> Result<Vec<u8>, PreprocessError> {
    let (in_w, in_h) = image.dimensions();
    if in_w == 0 || in_h == 0 || width == 0 || height == 0 {
        return Err(PreprocessError::EmptyImage {
            width: in_w.min(width),
            height: in_h.min(height),
        });
    }
    let (in_w, in_h, out_w, out_h) = (
        in_w as usize,
        in_h as usize,
        width as usize,
        height as usize,
    );
    if rows.is_empty() || cols.is_empty() || rows.end > out_h || cols.end > out_w {
        return Err(PreprocessError::EmptyImage {
            width: cols.len() as u32,
            height: rows.len() as u32,
        });
    }
    let src = image.as_raw();
    let Some(support) = filter.support() else {
        return Ok(nearest(src, in_w, (in_w, in_h), (out_w, out_h), rows, cols));
    };
    let need_horizontal = out_w != in_w;
    let need_vertical = out_h != in_h;
    let shrink_h = in_h as i64 - out_h as i64;
    let shrink_w = in_w as i64 - out_w as i64;
    let horizontal_first = !(shrink_h > 0 && shrink_h > shrink_w * 2);

    Ok(match (need_horizontal, need_vertical) {
        (false, false) => rows
            .flat_map(|y| {
                src[(y * in_w + cols.start) * 3..(y * in_w + cols.end) * 3]
                    .iter()
                    .copied()
            })
            .collect(),
        (true, false) => {
            let horiz = precompute(in_w, out_w, filter, support);
            horizontal(src, in_w, 0, rows.start, rows.len(), &horiz, cols)
        }
        (false, true) => vertical(
            src,
            in_w,
            0,
            &precompute(in_h, out_h, filter, support),
            rows,
            cols,
        ),
        (true, true) => {
            let horiz = precompute(in_w, out_w, filter, support);
            let vert = precompute(in_h, out_h, filter, support);
            if horizontal_first {
                // Only the source rows the vertical pass reads.
                let first = vert.start[rows.start];
                let last = vert.start[rows.end - 1] + vert.len[rows.end - 1];
                let n = cols.len();
                let temp = horizontal(src, in_w, 0, first, last - first, &horiz, cols);
                vertical(&temp, n, first, &vert, rows, 0..n)
            } else {
                // Only the source columns the horizontal pass reads.
                let first = horiz.start[cols.start];
                let last = horiz.start[cols.end - 1] + horiz.len[cols.end - 1];
                let n = rows.len();
                let temp = vertical(src, in_w, 0, &vert, rows, first..last);
                horizontal(&temp, last - first, first, 0, n, &horiz, cols)
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_a_copy() {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 70, 9]));
        let out = resize(&img, 5, 3, Filter::Bicubic).unwrap();
        assert_eq!(out, img);
    }

    #[test]
    fn constant_image_stays_constant() {
        let img = RgbImage::from_pixel(17, 9, image::Rgb([200, 3, 77]));
        for filter in [
            Filter::Nearest,
            Filter::Box,
            Filter::Bilinear,
            Filter::Hamming,
            Filter::Bicubic,
            Filter::Lanczos,
        ] {
            for (w, h) in [(5, 4), (40, 23), (17, 2)] {
                let out = resize(&img, w, h, filter).unwrap();
                assert!(
                    out.pixels().all(|p| p.0 == [200, 3, 77]),
                    "{filter:?} {w}x{h}"
                );
            }
        }
    }

    #[test]
    fn windows_are_the_same_bytes_as_the_whole() {
        let img = RgbImage::from_fn(23, 50, |x, y| {
            image::Rgb([
                (x * 11 % 256) as u8,
                (y * 37 % 256) as u8,
                ((x * y) % 256) as u8,
            ])
        });
        // Horizontal-first, vertical-first, one pass only, no pass.
        for (w, h) in [(11, 61), (71, 45), (13, 7), (23, 61), (9, 50), (23, 50)] {
            let whole = resize(&img, w, h, Filter::Bicubic).unwrap();
            let whole = &whole;
            let (rows, cols) = (h as usize / 3..h as usize - 1, 1..w as usize / 2 + 1);
            let window =
                resize_window(&img, w, h, Filter::Bicubic, rows.clone(), cols.clone()).unwrap();
            let want: Vec<u8> = rows
                .flat_map(|y| {
                    cols.clone()
                        .flat_map(move |x| whole.get_pixel(x as u32, y as u32).0)
                })
                .collect();
            assert_eq!(window, want, "{w}x{h}");
        }
        assert!(resize_window(&img, 5, 5, Filter::Bicubic, 0..6, 0..5).is_err());
        assert!(resize_window(&img, 5, 5, Filter::Bicubic, 2..2, 0..5).is_err());
    }

    #[test]
    fn unsupported_codes_are_errors() {
        assert_eq!(Filter::from_pil_code(0).unwrap(), Filter::Nearest);
        // Pillow 13's MKS2013 and MKS2021.
        assert!(Filter::from_pil_code(6).is_err());
        assert!(Filter::from_pil_code(7).is_err());
        assert_eq!(Filter::from_pil_code(3).unwrap(), Filter::Bicubic);
        assert!(resize(&RgbImage::new(0, 3), 2, 2, Filter::Bicubic).is_err());
    }
}
