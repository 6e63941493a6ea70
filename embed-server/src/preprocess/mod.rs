//! Image preprocessing, matching the HF image processors.
//!
//! [`ImageProcessor`] reads a `preprocessor_config.json` and runs the steps of
//! transformers' PIL backend (`PilBackend._preprocess`) in its order:
//! convert to RGB (alpha composited onto white), resize with Pillow's
//! resampling on `u8` ([`resample`]), center crop (zero-padding when the crop
//! is larger), rescale (`f64` multiply, then `f32`), normalise (in `f32`).
//! The three processors used by our families differ only in their defaults:
//!
//! | processor              | resize                | crop | mean/std        |
//! |------------------------|-----------------------|------|-----------------|
//! | `CLIPImageProcessor`   | shortest edge 224     | 224  | OpenAI CLIP     |
//! | `SiglipImageProcessor` | 224 x 224             | none | 0.5 / 0.5       |
//! | `BitImageProcessor`    | shortest edge 224     | 224  | OpenAI CLIP     |
//!
//! (DINOv2 checkpoints set shortest edge 256, crop 224 and ImageNet mean/std
//! in their config.) The output is a `[3, H, W]` `f32` tensor on the CPU.

pub mod resample;
pub mod torch_resize;

use std::ops::Range;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use image::{DynamicImage, RgbImage};
use serde::Deserialize;

use resample::resize_window;
pub use resample::{Filter, resize};

#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("parsing {path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("unsupported image processor `{found}`; supported: {}", SUPPORTED_PROCESSORS.join(", "))]
    UnsupportedProcessor { found: String },
    #[error("invalid preprocessor config: {0}")]
    Config(String),
    #[error(
        "unsupported resample filter {0} (supported: 0 nearest, 1 lanczos, 2 bilinear, 3 bicubic, 4 box, 5 hamming)"
    )]
    UnsupportedResample(u8),
    #[error("image of {width}x{height} pixels is empty")]
    EmptyImage { width: u32, height: u32 },
    #[error("image has {channels} channels and do_convert_rgb is false; 3 are needed")]
    NotRgb { channels: u8 },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// The `image_processor_type`s this module implements (a `Fast` or `Pil`
/// suffix is accepted too).
pub const SUPPORTED_PROCESSORS: &[&str] = &[
    "CLIPImageProcessor",
    "SiglipImageProcessor",
    "BitImageProcessor",
];

/// Which HF image processor class supplies the defaults for keys the config
/// leaves out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcessorKind {
    Clip,
    Siglip,
    Bit,
}

impl ProcessorKind {
    fn from_class_name(name: &str) -> Result<Self, PreprocessError> {
        let base = name
            .strip_suffix("Fast")
            .or_else(|| name.strip_suffix("Pil"))
            .unwrap_or(name);
        match base {
            "CLIPImageProcessor" | "CLIPFeatureExtractor" => Ok(Self::Clip),
            "SiglipImageProcessor" => Ok(Self::Siglip),
            "BitImageProcessor" => Ok(Self::Bit),
            _ => Err(PreprocessError::UnsupportedProcessor {
                found: name.to_string(),
            }),
        }
    }
}

pub const OPENAI_CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
pub const OPENAI_CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

/// How the resize step picks the output size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResizeTo {
    /// The shorter side becomes this long, the other keeps the aspect ratio
    /// (truncated, as `get_resize_output_image_size` does).
    ShortestEdge(u32),
    /// Exactly this size.
    Exact { height: u32, width: u32 },
}

/// A resolved image processor: every step and parameter explicit.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageProcessor {
    pub kind: ProcessorKind,
    pub do_convert_rgb: bool,
    pub resize: Option<(ResizeTo, Filter)>,
    /// `(height, width)` of the center crop.
    pub center_crop: Option<(u32, u32)>,
    pub rescale_factor: Option<f64>,
    /// Per-channel mean and std.
    pub normalize: Option<([f32; 3], [f32; 3])>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum RawSize {
    Int(u32),
    Dict {
        height: Option<u32>,
        width: Option<u32>,
        shortest_edge: Option<u32>,
        longest_edge: Option<u32>,
    },
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum FloatOrList {
    Float(f64),
    List(Vec<f64>),
}

#[derive(Debug, Default, Deserialize)]
struct RawConfig {
    image_processor_type: Option<String>,
    feature_extractor_type: Option<String>,
    do_convert_rgb: Option<bool>,
    do_resize: Option<bool>,
    size: Option<RawSize>,
    resample: Option<u8>,
    do_center_crop: Option<bool>,
    crop_size: Option<RawSize>,
    do_rescale: Option<bool>,
    rescale_factor: Option<f64>,
    do_normalize: Option<bool>,
    image_mean: Option<FloatOrList>,
    image_std: Option<FloatOrList>,
}

fn per_channel(
    value: Option<FloatOrList>,
    default: [f64; 3],
    name: &str,
) -> Result<[f32; 3], PreprocessError> {
    let v = match value {
        None => default,
        Some(FloatOrList::Float(x)) => [x; 3],
        Some(FloatOrList::List(list)) => <[f64; 3]>::try_from(list.as_slice()).map_err(|_| {
            PreprocessError::Config(format!("{name} must have 3 values, got {}", list.len()))
        })?,
    };
    // numpy builds the mean/std arrays in the image's dtype, float32.
    Ok(v.map(|x| x as f32))
}

fn resize_to(size: RawSize) -> Result<ResizeTo, PreprocessError> {
    let positive = |n: u32| {
        if n == 0 {
            Err(PreprocessError::Config("sizes must be positive".into()))
        } else {
            Ok(n)
        }
    };
    match size {
        // All three processors have default_to_square = False.
        RawSize::Int(n) => Ok(ResizeTo::ShortestEdge(positive(n)?)),
        RawSize::Dict {
            longest_edge: Some(_),
            ..
        } => Err(PreprocessError::Config(
            "size.longest_edge is not supported".into(),
        )),
        RawSize::Dict {
            shortest_edge: Some(n),
            ..
        } => Ok(ResizeTo::ShortestEdge(positive(n)?)),
        RawSize::Dict {
            height: Some(h),
            width: Some(w),
            ..
        } => Ok(ResizeTo::Exact {
            height: positive(h)?,
            width: positive(w)?,
        }),
        RawSize::Dict { .. } => Err(PreprocessError::Config(
            "size needs shortest_edge or height and width".into(),
        )),
    }
}

fn crop_to(size: RawSize) -> Result<(u32, u32), PreprocessError> {
    match size {
        RawSize::Int(n) if n > 0 => Ok((n, n)),
        RawSize::Dict {
            height: Some(h),
            width: Some(w),
            ..
        } if h > 0 && w > 0 => Ok((h, w)),
        _ => Err(PreprocessError::Config(
            "crop_size needs a positive height and width".into(),
        )),
    }
}

impl ImageProcessor {
    /// Read `preprocessor_config.json`; `default_kind` applies when the file
    /// names no processor class.
    pub fn from_file(path: &Path, default_kind: ProcessorKind) -> Result<Self, PreprocessError> {
        let text = std::fs::read_to_string(path).map_err(|source| PreprocessError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text, default_kind).map_err(|e| match e {
            PreprocessError::Json { source, .. } => PreprocessError::Json {
                path: path.to_path_buf(),
                source,
            },
            other => other,
        })
    }

    /// Parse the text of a `preprocessor_config.json`.
    pub fn from_json(text: &str, default_kind: ProcessorKind) -> Result<Self, PreprocessError> {
        let raw: RawConfig =
            serde_json::from_str(text).map_err(|source| PreprocessError::Json {
                path: PathBuf::new(),
                source,
            })?;
        let kind = match raw
            .image_processor_type
            .as_deref()
            .or(raw.feature_extractor_type.as_deref())
        {
            Some(name) => ProcessorKind::from_class_name(name)?,
            None => default_kind,
        };
        let (default_size, default_crop, default_mean, default_std) = match kind {
            ProcessorKind::Clip | ProcessorKind::Bit => (
                ResizeTo::ShortestEdge(224),
                Some((224, 224)),
                OPENAI_CLIP_MEAN,
                OPENAI_CLIP_STD,
            ),
            ProcessorKind::Siglip => (
                ResizeTo::Exact {
                    height: 224,
                    width: 224,
                },
                None,
                [0.5; 3],
                [0.5; 3],
            ),
        };
        let resize = if raw.do_resize.unwrap_or(true) {
            let to = raw.size.map(resize_to).transpose()?.unwrap_or(default_size);
            let filter = Filter::from_pil_code(raw.resample.unwrap_or(3))?;
            Some((to, filter))
        } else {
            None
        };
        let center_crop = if raw.do_center_crop.unwrap_or(default_crop.is_some()) {
            match raw.crop_size {
                Some(size) => Some(crop_to(size)?),
                None => Some(default_crop.ok_or_else(|| {
                    PreprocessError::Config("do_center_crop is set but crop_size is not".into())
                })?),
            }
        } else {
            None
        };
        let rescale_factor = raw
            .do_rescale
            .unwrap_or(true)
            .then(|| raw.rescale_factor.unwrap_or(1.0 / 255.0));
        let normalize = if raw.do_normalize.unwrap_or(true) {
            Some((
                per_channel(raw.image_mean, default_mean, "image_mean")?,
                per_channel(raw.image_std, default_std, "image_std")?,
            ))
        } else {
            None
        };
        Ok(Self {
            kind,
            do_convert_rgb: raw.do_convert_rgb.unwrap_or(true),
            resize,
            center_crop,
            rescale_factor,
            normalize,
        })
    }

    /// `(height, width)` of every output, or `None` when it depends on the
    /// input (shortest-edge resize and no crop).
    pub fn output_size(&self) -> Option<(u32, u32)> {
        match (self.center_crop, self.resize) {
            (Some(crop), _) => Some(crop),
            (None, Some((ResizeTo::Exact { height, width }, _))) => Some((height, width)),
            _ => None,
        }
    }

    /// The pixel values of one image: `[3, H, W]` `f32` on the CPU.
    pub fn preprocess(&self, image: &DynamicImage) -> Result<Tensor, PreprocessError> {
        let rgb = if self.do_convert_rgb {
            convert_to_rgb(image)
        } else {
            match image {
                DynamicImage::ImageRgb8(rgb) => rgb.clone(),
                other => {
                    return Err(PreprocessError::NotRgb {
                        channels: other.color().channel_count(),
                    });
                }
            }
        };
        let (w, h) = rgb.dimensions();
        if w == 0 || h == 0 {
            return Err(PreprocessError::EmptyImage {
                width: w,
                height: h,
            });
        }
        let (out_h, out_w) = match self.resize {
            Some((to, _)) => output_size(to, h, w),
            None => (h, w),
        };
        // Only the part of the resized image that survives the crop is
        // computed; where the crop is larger, the canvas keeps zeros.
        let (crop_h, crop_w) = self.center_crop.unwrap_or((out_h, out_w));
        let (rows, top) = crop_span(out_h, crop_h);
        let (cols, left) = crop_span(out_w, crop_w);
        // The filter does not matter when the size is unchanged (a copy).
        let filter = self.resize.map_or(Filter::Bicubic, |(_, f)| f);
        let window = resize_window(&rgb, out_w, out_h, filter, rows.clone(), cols.clone())?;
        let (ch, cw) = (crop_h as usize, crop_w as usize);
        let mut canvas = vec![0u8; ch * cw * 3];
        for (j, src_row) in window.chunks_exact(cols.len() * 3).enumerate() {
            let at = ((top + j) * cw + left) * 3;
            canvas[at..at + src_row.len()].copy_from_slice(src_row);
        }
        let plane = ch * cw;
        let mut out = vec![0f32; 3 * plane];
        for (i, px) in canvas.chunks_exact(3).enumerate() {
            for c in 0..3 {
                let v = match self.rescale_factor {
                    // numpy: astype(float64) * scale, then astype(float32).
                    Some(scale) => (f64::from(px[c]) * scale) as f32,
                    None => f32::from(px[c]),
                };
                out[c * plane + i] = match self.normalize {
                    Some((mean, std)) => (v - mean[c]) / std[c],
                    None => v,
                };
            }
        }
        Ok(Tensor::from_vec(out, (3, ch, cw), &Device::Cpu)?)
    }
}

/// `(height, width)` after the resize step, as transformers computes it.
fn output_size(to: ResizeTo, height: u32, width: u32) -> (u32, u32) {
    match to {
        ResizeTo::Exact { height, width } => (height, width),
        ResizeTo::ShortestEdge(size) => {
            // get_resize_output_image_size(default_to_square=False)
            let (short, long) = if width <= height {
                (width, height)
            } else {
                (height, width)
            };
            let new_long = (f64::from(size) * f64::from(long) / f64::from(short)) as u32;
            if width <= height {
                (new_long, size)
            } else {
                (size, new_long)
            }
        }
    }
}

/// transformers' `convert_to_rgb` on a PIL image: images with alpha are
/// composited onto opaque white with Pillow's `alpha_composite` integer
/// arithmetic, the rest converted to RGB (gray replicated).
///
/// 16-bit and float images are first reduced to 8 bits by the `image` crate,
/// which rounds where Pillow may truncate.
pub fn convert_to_rgb(image: &DynamicImage) -> RgbImage {
    if !image.color().has_alpha() {
        return image.to_rgb8();
    }
    let rgba = image.to_rgba8();
    let (w, h) = rgba.dimensions();
    let mut out = RgbImage::new(w, h);
    for (src, dst) in rgba.pixels().zip(out.pixels_mut()) {
        dst.0 = composite_on_white(src.0);
    }
    out
}

/// Pillow's `ImagingAlphaComposite` with an opaque white destination.
fn composite_on_white([r, g, b, a]: [u8; 4]) -> [u8; 3] {
    const PRECISION_BITS: u32 = 7;
    if a == 0 {
        return [255; 3];
    }
    let a = u32::from(a);
    let blend = 255 * (255 - a);
    let outa255 = a * 255 + blend;
    let coef1 = a * 255 * 255 * (1 << PRECISION_BITS) / outa255;
    let coef2 = 255 * (1 << PRECISION_BITS) - coef1;
    let shift_div_255 = |v: u32| ((v >> 8) + v) >> 8;
    [r, g, b].map(|c| {
        let tmp = u32::from(c) * coef1 + 255 * coef2;
        (shift_div_255(tmp + (0x80 << PRECISION_BITS)) >> PRECISION_BITS) as u8
    })
}

/// transformers' `center_crop` along one axis of length `size`: the crop
/// starts at `floor((size - crop) / 2)` (Python floor division, so negative
/// when the crop is larger, which zero-pads by `ceil` of half the
/// difference in front). Returns the source range that survives and where
/// it lands in the crop.
fn crop_span(size: u32, crop: u32) -> (Range<usize>, usize) {
    let start = (i64::from(size) - i64::from(crop)).div_euclid(2);
    let first = start.max(0);
    let end = (start + i64::from(crop)).min(i64::from(size));
    (first as usize..end as usize, (first - start) as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_the_processor_class() {
        let clip = ImageProcessor::from_json(
            r#"{"image_processor_type": "CLIPImageProcessor"}"#,
            ProcessorKind::Bit,
        )
        .unwrap();
        assert_eq!(clip.kind, ProcessorKind::Clip);
        assert_eq!(
            clip.resize,
            Some((ResizeTo::ShortestEdge(224), Filter::Bicubic))
        );
        assert_eq!(clip.output_size(), Some((224, 224)));
        let siglip = ImageProcessor::from_json("{}", ProcessorKind::Siglip).unwrap();
        assert_eq!(siglip.center_crop, None);
        assert_eq!(siglip.normalize, Some(([0.5; 3], [0.5; 3])));
        assert_eq!(siglip.output_size(), Some((224, 224)));
        // OpenAI's old-style config: integer sizes, a feature extractor name.
        let old = ImageProcessor::from_json(
            r#"{"feature_extractor_type": "CLIPFeatureExtractor", "size": 224, "crop_size": 224, "resample": 3}"#,
            ProcessorKind::Siglip,
        )
        .unwrap();
        assert_eq!(old.kind, ProcessorKind::Clip);
        assert_eq!(
            old.resize,
            Some((ResizeTo::ShortestEdge(224), Filter::Bicubic))
        );
        assert_eq!(old.center_crop, Some((224, 224)));
        let no_crop = ImageProcessor::from_json(
            r#"{"do_center_crop": false, "image_mean": 0.25}"#,
            ProcessorKind::Clip,
        )
        .unwrap();
        assert_eq!(no_crop.output_size(), None);
        assert_eq!(no_crop.normalize.unwrap().0, [0.25; 3]);
    }

    #[test]
    fn bad_configs_are_errors() {
        for bad in [
            r#"{"image_processor_type": "ViTImageProcessor"}"#,
            r#"{"resample": 6}"#,
            r#"{"size": {"shortest_edge": 10, "longest_edge": 20}}"#,
            r#"{"size": {"height": 10}}"#,
            r#"{"image_mean": [0.5, 0.5]}"#,
            r#"{"crop_size": 0}"#,
            r#"{"size": 0}"#,
            r#"{"size": "#,
        ] {
            assert!(
                ImageProcessor::from_json(bad, ProcessorKind::Clip).is_err(),
                "{bad}"
            );
        }
        let err = ImageProcessor::from_json(r#"{"do_center_crop": true}"#, ProcessorKind::Siglip)
            .unwrap_err();
        assert!(err.to_string().contains("crop_size"), "{err}");
        let err = ImageProcessor::from_json(
            r#"{"image_processor_type": "ViTImageProcessor"}"#,
            ProcessorKind::Clip,
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("ViTImageProcessor") && err.contains("BitImageProcessor"),
            "{err}"
        );
    }

    #[test]
    fn shortest_edge_keeps_the_aspect_ratio_truncated() {
        assert_eq!(
            output_size(ResizeTo::ShortestEdge(224), 480, 640),
            (224, 298)
        );
        assert_eq!(
            output_size(ResizeTo::ShortestEdge(224), 640, 480),
            (298, 224)
        );
        assert_eq!(output_size(ResizeTo::ShortestEdge(30), 31, 45), (30, 43));
        assert_eq!(output_size(ResizeTo::ShortestEdge(8), 8, 8), (8, 8));
    }

    #[test]
    fn center_crop_offsets_like_transformers() {
        // Cropping: (10 - 4) // 2 = 3; (9 - 4) // 2 = 2.
        assert_eq!(crop_span(10, 4), (3..7, 0));
        assert_eq!(crop_span(9, 4), (2..6, 0));
        assert_eq!(crop_span(4, 4), (0..4, 0));
        // Padding: (3 - 4) // 2 = -1, so one zero in front; (2 - 5) // 2 = -2.
        assert_eq!(crop_span(3, 4), (0..3, 1));
        assert_eq!(crop_span(2, 5), (0..2, 2));
        let p = ImageProcessor::from_json(
            r#"{"do_resize": false, "crop_size": {"height": 1, "width": 4}, "do_rescale": false, "do_normalize": false}"#,
            ProcessorKind::Clip,
        )
        .unwrap();
        let img = RgbImage::from_fn(3, 2, |x, y| {
            image::Rgb([1 + x as u8, 10 * (1 + y as u8), 0])
        });
        let px = p.preprocess(&DynamicImage::ImageRgb8(img)).unwrap();
        assert_eq!(px.dims(), &[3, 1, 4]);
        let red = px
            .get(0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let green = px
            .get(1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(red, vec![0.0, 1.0, 2.0, 3.0]);
        assert_eq!(green, vec![0.0, 10.0, 10.0, 10.0]);
    }

    #[test]
    fn alpha_is_composited_onto_white() {
        assert_eq!(composite_on_white([10, 20, 30, 0]), [255, 255, 255]);
        assert_eq!(composite_on_white([10, 20, 30, 255]), [10, 20, 30]);
        assert_eq!(composite_on_white([0, 0, 0, 128]), [127, 127, 127]);
    }

    #[test]
    fn without_convert_rgb_only_rgb_images_pass() {
        let p = ImageProcessor::from_json(r#"{"do_convert_rgb": false, "size": {"height": 2, "width": 2}, "do_center_crop": false}"#, ProcessorKind::Clip).unwrap();
        let gray = DynamicImage::ImageLuma8(image::GrayImage::new(3, 3));
        assert!(matches!(
            p.preprocess(&gray),
            Err(PreprocessError::NotRgb { channels: 1 })
        ));
        let rgb = DynamicImage::ImageRgb8(RgbImage::new(3, 3));
        assert_eq!(p.preprocess(&rgb).unwrap().dims(), &[3, 2, 2]);
    }
}
