//! PyTorch's resampling, for the processors that run on tensors
//! (transformers' torchvision backend) rather than on PIL images:
//!
//! - [`bilinear_aa_u8`]: `torchvision.transforms.v2.functional.resize` of a
//!   `uint8` image with bilinear antialiasing, which on AVX2 CPUs is
//!   PyTorch's `upsample_avx_bilinear_uint8` (after Pillow-SIMD): PIL's
//!   triangle-filter taps, but as `int16` fixed-point weights whose precision
//!   depends on the largest tap (at most 22 bits, so that twice the largest
//!   weight stays below 2^15), always the horizontal pass first, each pass
//!   rounding and clamping to `u8`. Its bytes differ from PIL's by up to 2.
//! - [`bicubic_matrix`]: `F.interpolate(mode="bicubic", align_corners=False)`
//!   weights along one axis.

use image::RgbImage;

use super::PreprocessError;

/// One output pixel's taps along an axis: the first input index and the
/// `int16` weights.
struct Taps {
    start: usize,
    weights: Vec<i32>,
}

/// `_compute_indices_int16_weights_aa` for the bilinear (triangle) filter
/// with antialiasing: the taps of every output index and the weights'
/// fractional bits.
fn int16_taps(input: usize, output: usize) -> (Vec<Taps>, u32) {
    let scale = input as f64 / output as f64;
    let support = if scale >= 1.0 { scale } else { 1.0 };
    let invscale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let mut taps = Vec::with_capacity(output);
    let mut float_weights = Vec::with_capacity(output);
    for i in 0..output {
        let center = scale * (i as f64 + 0.5);
        // C++ casts truncate toward zero.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(input as i64) as usize;
        let mut w: Vec<f64> = (xmin..xmax)
            .map(|j| {
                let x = ((j as f64 - center + 0.5) * invscale).abs();
                if x < 1.0 { 1.0 - x } else { 0.0 }
            })
            .collect();
        let total: f64 = w.iter().sum();
        if total != 0.0 {
            w.iter_mut().for_each(|v| *v /= total);
        }
        float_weights.push((xmin, w));
    }
    let w_max = float_weights
        .iter()
        .flat_map(|(_, w)| w.iter().copied())
        .fold(0.0f64, f64::max);
    let mut precision = 0u32;
    while precision < 22 {
        let next = (0.5 + w_max * f64::from(1u32 << (precision + 1))) as i32;
        if next >= 1 << 15 {
            break;
        }
        precision += 1;
    }
    let unit = f64::from(1u32 << precision);
    for (start, w) in float_weights {
        let weights = w
            .iter()
            .map(|&v| {
                let q = if v < 0.0 {
                    -0.5 + v * unit
                } else {
                    0.5 + v * unit
                };
                // Stored as int16.
                (q as i32) as i16 as i32
            })
            .collect();
        taps.push(Taps { start, weights });
    }
    (taps, precision)
}

/// The fixed-point sum of one output value, rounded and clamped to `u8`.
fn convolve(taps: &Taps, precision: u32, value: impl Fn(usize) -> u8) -> u8 {
    let mut sum: i32 = 1 << (precision - 1);
    for (k, &w) in taps.weights.iter().enumerate() {
        sum += i32::from(value(taps.start + k)) * w;
    }
    (sum >> precision).clamp(0, 255) as u8
}

/// A `uint8` RGB image resized to `width` x `height` as torchvision's
/// antialiased bilinear resize of a `uint8` tensor does on the CPU.
pub fn bilinear_aa_u8(
    image: &RgbImage,
    width: u32,
    height: u32,
) -> Result<RgbImage, PreprocessError> {
    let (in_w, in_h) = (image.width() as usize, image.height() as usize);
    let (out_w, out_h) = (width as usize, height as usize);
    if in_w == 0 || in_h == 0 || out_w == 0 || out_h == 0 {
        return Err(PreprocessError::EmptyImage {
            width: width.min(image.width()),
            height: height.min(image.height()),
        });
    }
    let mut data = image.as_raw().clone();
    let mut w = in_w;
    if out_w != in_w {
        let (taps, precision) = int16_taps(in_w, out_w);
        let mut next = vec![0u8; in_h * out_w * 3];
        for y in 0..in_h {
            for (x, t) in taps.iter().enumerate() {
                for c in 0..3 {
                    next[(y * out_w + x) * 3 + c] =
                        convolve(t, precision, |j| data[(y * w + j) * 3 + c]);
                }
            }
        }
        data = next;
        w = out_w;
    }
    if out_h != in_h {
        let (taps, precision) = int16_taps(in_h, out_h);
        let mut next = vec![0u8; out_h * w * 3];
        for (y, t) in taps.iter().enumerate() {
            for x in 0..w {
                for c in 0..3 {
                    next[(y * w + x) * 3 + c] =
                        convolve(t, precision, |j| data[(j * w + x) * 3 + c]);
                }
            }
        }
        data = next;
    }
    RgbImage::from_raw(width, height, data).ok_or(PreprocessError::EmptyImage { width, height })
}

/// PyTorch's bicubic resampling weights along one axis, as a dense
/// `[out_size, in_size]` matrix: `upsample_bicubic2d` with
/// `align_corners=False` and no scale factor (cubic convolution with
/// A = -0.75, source index `scale * (i + 0.5) - 0.5` with `scale = in / out`,
/// taps clamped to the border), all in `f32` as PyTorch's CPU kernel does.
pub(crate) fn bicubic_matrix(in_size: usize, out_size: usize) -> Vec<f32> {
    const A: f32 = -0.75;
    let conv1 = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let conv2 = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = in_size as f32 / out_size as f32;
    let last = in_size as i64 - 1;
    let mut m = vec![0f32; out_size * in_size];
    for o in 0..out_size {
        let real = scale * (o as f32 + 0.5) - 0.5;
        let index = (real.floor() as i64).min(last);
        let t = (real - index as f32).clamp(0.0, 1.0);
        let weights = [conv2(t + 1.0), conv1(t), conv1(1.0 - t), conv2(2.0 - t)];
        for (j, w) in weights.into_iter().enumerate() {
            let i = (index - 1 + j as i64).clamp(0, last) as usize;
            m[o * in_size + i] += w;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_weights_match_torch() {
        // F.interpolate(torch.eye(n).reshape(1, n, 1, n), size=(1, m),
        // mode="bicubic", align_corners=False): the weights of n -> m.
        let cases: [(usize, usize, &[f32]); 2] = [
            (
                5,
                4,
                &[
                    0.895_507_8,
                    0.114_746_09,
                    -0.010_253_906,
                    0.0,
                    0.0, //
                    -0.109_863_28,
                    0.749_511_7,
                    0.426_269_53,
                    -0.065_917_97,
                    0.0, //
                    0.0,
                    -0.065_917_97,
                    0.426_269_53,
                    0.749_511_7,
                    -0.109_863_28, //
                    0.0,
                    0.0,
                    -0.010_253_906,
                    0.114_746_09,
                    0.895_507_8,
                ],
            ),
            (
                2,
                3,
                &[
                    1.086_805_8,
                    -0.086_805_58,
                    0.5,
                    0.5,
                    -0.086_805_34,
                    1.086_805_5,
                ],
            ),
        ];
        for (n, m, want) in cases {
            let got = bicubic_matrix(n, m);
            for (g, w) in got.iter().zip(want) {
                // Within a couple of f32 ulps: PyTorch's vectorised loop may
                // round a product or sum differently.
                assert!((g - w).abs() < 1e-6, "{n}->{m}: {got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn bilinear_u8_matches_torchvision() {
        // torchvision.transforms.v2.functional.resize(x, [2, 3]) of the
        // uint8 image x[c, i, j] = (40 * i + 13 * j + 70 * c) % 256, 3x5.
        let mut img = RgbImage::new(5, 3);
        for (j, i, p) in img.enumerate_pixels_mut() {
            p.0 = [0, 1, 2].map(|c| ((40 * i + 13 * j + 70 * c) % 256) as u8);
        }
        let out = bilinear_aa_u8(&img, 3, 2).unwrap();
        let want: [[u8; 3]; 6] = [
            [21, 91, 161],
            [41, 111, 181],
            [61, 131, 201],
            [71, 141, 211],
            [91, 161, 195],
            [111, 181, 91],
        ];
        for (p, w) in out.pixels().zip(want) {
            assert_eq!(p.0, w);
        }
    }
}
