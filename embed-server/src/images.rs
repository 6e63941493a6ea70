//! Decoding request images safely: base64 or data URIs (JSON) and raw bytes
//! (multipart), with limits on encoded size and on decoded pixels so a
//! small file cannot expand into gigabytes (decompression bombs), a JPEG
//! structure check so a truncated upload is refused (see [`jpeg`]), and the
//! EXIF orientation applied as transformers' `load_image` applies it
//! (`PIL.ImageOps.exif_transpose`) to the base64 images and files a
//! processor is given, so a portrait photo is upright.

use base64::Engine;
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits};

mod jpeg;

/// Bounds on one image.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    pub max_encoded_bytes: usize,
    pub max_pixels: u64,
    pub max_side: u32,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self {
            max_encoded_bytes: 20 << 20,
            max_pixels: 40_000_000,
            max_side: 16_384,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    #[error("image is not valid base64 (or a data URI `data:image/...;base64,...`): {0}")]
    Base64(String),
    #[error("data URI media type `{0}` is not an image; use image/png, image/jpeg, ...")]
    MediaType(String),
    #[error("image is {size} bytes encoded; the limit is {limit}")]
    TooLarge { size: usize, limit: usize },
    #[error("image is {width}x{height}; the limit is {max_side} pixels per side")]
    SideTooLong {
        width: u32,
        height: u32,
        max_side: u32,
    },
    #[error(
        "image is {width}x{height} = {pixels} pixels; the limit is {limit} pixels ({max_side} per side)"
    )]
    TooManyPixels {
        width: u32,
        height: u32,
        pixels: u64,
        limit: u64,
        max_side: u32,
    },
    #[error("could not decode the image (corrupt, truncated or unsupported format): {0}")]
    Decode(String),
}

/// The bytes of a JSON image field: a data URI or plain base64.
pub fn decode_base64_field(field: &str) -> Result<Vec<u8>, ImageError> {
    let field = field.trim();
    let payload = match field.strip_prefix("data:") {
        Some(rest) => {
            let (meta, data) = rest
                .split_once(',')
                .ok_or_else(|| ImageError::Base64("data URI without a comma".into()))?;
            // Media types and their parameters are case-insensitive (RFC 2045).
            let media_type = meta.split(';').next().unwrap_or_default().trim();
            if !media_type.to_ascii_lowercase().starts_with("image/") {
                return Err(ImageError::MediaType(media_type.to_string()));
            }
            if !meta
                .split(';')
                .any(|p| p.trim().eq_ignore_ascii_case("base64"))
            {
                return Err(ImageError::Base64("data URI is not base64-encoded".into()));
            }
            data
        }
        None => field,
    };
    base64::engine::general_purpose::STANDARD
        .decode(payload)
        .map_err(|e| ImageError::Base64(e.to_string()))
}

/// Decodes image bytes within `limits`.
pub fn decode_image(bytes: &[u8], limits: &ImageLimits) -> Result<DynamicImage, ImageError> {
    if bytes.len() > limits.max_encoded_bytes {
        return Err(ImageError::TooLarge {
            size: bytes.len(),
            limit: limits.max_encoded_bytes,
        });
    }
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ImageError::Decode(e.to_string()))?;
    if reader.format() == Some(ImageFormat::Jpeg) {
        jpeg::check_complete(bytes).map_err(|why| ImageError::Decode(why.describe().into()))?;
    }
    let (width, height) = reader
        .into_dimensions()
        .map_err(|e| ImageError::Decode(e.to_string()))?;
    // The side limit first: a 20000x100 strip is refused for its side,
    // not for a pixel count it does not exceed.
    if width > limits.max_side || height > limits.max_side {
        return Err(ImageError::SideTooLong {
            width,
            height,
            max_side: limits.max_side,
        });
    }
    let pixels = u64::from(width) * u64::from(height);
    let too_many = || ImageError::TooManyPixels {
        width,
        height,
        pixels,
        limit: limits.max_pixels,
        max_side: limits.max_side,
    };
    if pixels > limits.max_pixels {
        return Err(too_many());
    }
    let mut reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ImageError::Decode(e.to_string()))?;
    let max_alloc = limits.max_pixels.saturating_mul(16);
    let mut decode_limits = Limits::default();
    decode_limits.max_image_width = Some(limits.max_side);
    decode_limits.max_image_height = Some(limits.max_side);
    decode_limits.max_alloc = Some(max_alloc);
    reader.limits(decode_limits);
    let decode = |e: image::ImageError| ImageError::Decode(e.to_string());
    let mut decoder = reader.into_decoder().map_err(decode)?;
    // What `ImageReader::decode` checks and `into_decoder` does not: the
    // pixel buffer fits the allocation limit.
    if decoder.total_bytes() > max_alloc {
        return Err(too_many());
    }
    // As exif_transpose: the orientation tag of EXIF (JPEG APP1, PNG eXIf,
    // WebP, TIFF) turns and flips the pixels; a file without one is as is.
    let orientation = decoder.orientation().map_err(decode)?;
    let mut image = DynamicImage::from_decoder(decoder).map_err(decode)?;
    image.apply_orientation(orientation);
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn base64_and_data_uris_decode() {
        let bytes = png(5, 3);
        let b64 = base64::engine::general_purpose::STANDARD.encode(&bytes);
        assert_eq!(decode_base64_field(&b64).unwrap(), bytes);
        assert_eq!(
            decode_base64_field(&format!("data:image/png;base64,{b64}")).unwrap(),
            bytes
        );
        let img = decode_image(&bytes, &ImageLimits::default()).unwrap();
        assert_eq!((img.width(), img.height()), (5, 3));
    }

    #[test]
    fn bad_images_are_named() {
        assert!(matches!(
            decode_base64_field("%%%"),
            Err(ImageError::Base64(_))
        ));
        assert!(matches!(
            decode_base64_field("data:text/plain;base64,aGk="),
            Err(ImageError::MediaType(_))
        ));
        let bytes = png(8, 8);
        let truncated = &bytes[..bytes.len() / 2];
        assert!(matches!(
            decode_image(truncated, &ImageLimits::default()),
            Err(ImageError::Decode(_))
        ));
        let tight = ImageLimits {
            max_pixels: 20,
            ..ImageLimits::default()
        };
        let err = decode_image(&bytes, &tight).unwrap_err();
        assert!(err.to_string().contains("8x8 = 64 pixels"), "{err}");
        let tiny = ImageLimits {
            max_encoded_bytes: 10,
            ..ImageLimits::default()
        };
        assert!(matches!(
            decode_image(&bytes, &tiny),
            Err(ImageError::TooLarge { .. })
        ));
    }

    fn jpeg(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([(x * 9) as u8, (y * 5) as u8, 200])
        });
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), ImageFormat::Jpeg)
            .unwrap();
        out
    }

    #[test]
    fn truncated_jpegs_are_refused_whole_ones_decode() {
        let bytes = jpeg(32, 24);
        let img = decode_image(&bytes, &ImageLimits::default()).unwrap();
        assert_eq!((img.width(), img.height()), (32, 24));
        for cut in [bytes.len() - 2, bytes.len() * 3 / 4, bytes.len() / 2] {
            let err = decode_image(&bytes[..cut], &ImageLimits::default()).unwrap_err();
            assert!(matches!(err, ImageError::Decode(_)), "cut at {cut}: {err}");
        }
        // Trailing bytes after EOI (camera trailers) are fine.
        let mut trailer = bytes.clone();
        trailer.extend_from_slice(b"trailer");
        assert!(decode_image(&trailer, &ImageLimits::default()).is_ok());
    }

    #[test]
    fn data_uri_media_types_are_case_insensitive() {
        let bytes = png(2, 2);
        let b64 = base64::engine::general_purpose::STANDARD.encode(&bytes);
        for uri in [
            format!("data:IMAGE/PNG;BASE64,{b64}"),
            format!("data:Image/Png; base64,{b64}"),
        ] {
            assert_eq!(decode_base64_field(&uri).unwrap(), bytes, "{uri}");
        }
    }

    /// A PNG header claiming 100k x 100k pixels is refused before decoding.
    #[test]
    fn decompression_bombs_are_refused_from_the_header() {
        let mut bytes = png(1, 1);
        // IHDR width/height live at bytes 16..24 of a PNG.
        bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        // Re-seal the IHDR chunk: CRC-32 over its type and data (bytes 12..29).
        let crc = bytes[12..29].iter().fold(!0u32, |mut c, b| {
            c ^= u32::from(*b);
            for _ in 0..8 {
                c = if c & 1 == 1 {
                    (c >> 1) ^ 0xEDB8_8320
                } else {
                    c >> 1
                };
            }
            c
        });
        bytes[29..33].copy_from_slice(&(!crc).to_be_bytes());
        let err = decode_image(&bytes, &ImageLimits::default()).unwrap_err();
        assert!(matches!(err, ImageError::SideTooLong { .. }), "{err}");
    }

    /// Pillow's camera-style file (tests/data/jpeg/exif_thumbnail.jpg,
    /// 96x64 with EXIF orientation 6, "rotate 90 CW") decodes upright as
    /// exif_transpose gives it, 64x96; the same pixels without the tag stay
    /// 96x64, and the turned image is them rotated.
    #[test]
    fn exif_orientation_is_applied_as_exif_transpose_does() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/jpeg/exif_thumbnail.jpg");
        let bytes = std::fs::read(path).unwrap();
        let img = decode_image(&bytes, &ImageLimits::default()).unwrap();
        assert_eq!((img.width(), img.height()), (64, 96));
        let raw = ImageReader::new(std::io::Cursor::new(&bytes))
            .with_guessed_format()
            .unwrap()
            .decode()
            .unwrap();
        assert_eq!((raw.width(), raw.height()), (96, 64));
        assert_eq!(img.to_rgb8(), raw.rotate90().to_rgb8());
    }

    /// A long strip within the pixel budget but over the side limit is
    /// refused naming the side limit; a square over the budget names the
    /// pixel count.
    #[test]
    fn the_limit_that_refuses_an_image_is_the_one_named() {
        let limits = ImageLimits {
            max_pixels: 3_000,
            max_side: 100,
            ..ImageLimits::default()
        };
        let err = decode_image(&png(200, 10), &limits).unwrap_err();
        assert_eq!(
            err.to_string(),
            "image is 200x10; the limit is 100 pixels per side"
        );
        let err = decode_image(&png(60, 60), &limits).unwrap_err();
        assert!(matches!(err, ImageError::TooManyPixels { .. }), "{err}");
        assert!(err.to_string().contains("60x60 = 3600 pixels"), "{err}");
    }
}
