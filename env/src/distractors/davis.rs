//! Background videos from a folder in DAVIS 2017 layout:
//! `JPEGImages/480p/<sequence>/00000.jpg, 00001.jpg, …`.
//!
//! Frames are centre-cropped to the output's aspect ratio and resized; a
//! sequence is decoded whole the first time it is used at a size, then kept.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use image::imageops::FilterType;

use super::VideoSource;
use crate::EnvError;
use crate::render::RgbFrame;

pub struct DavisSource {
    root: PathBuf,
    /// (name, frame paths in order) per sequence.
    sequences: Vec<(String, Vec<PathBuf>)>,
    cache: HashMap<(usize, u32, u32), Vec<RgbFrame>>,
}

impl DavisSource {
    /// Indexes the sequences under `root` (the DAVIS folder itself or its
    /// `JPEGImages/480p`).
    pub fn open(root: &Path) -> Result<Self, EnvError> {
        let frames_dir = [root.join("JPEGImages/480p"), root.to_path_buf()]
            .into_iter()
            .find(|d| d.is_dir())
            .ok_or_else(|| EnvError::Davis {
                path: root.to_path_buf(),
                message: "no such folder".into(),
            })?;
        let read_dir = |dir: &Path| {
            std::fs::read_dir(dir).map_err(|e| EnvError::Davis {
                path: dir.to_path_buf(),
                message: e.to_string(),
            })
        };
        let mut sequences = Vec::new();
        for entry in read_dir(&frames_dir)?.flatten() {
            let dir = entry.path();
            if !dir.is_dir() {
                continue;
            }
            let mut frames: Vec<PathBuf> = read_dir(&dir)?
                .flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.extension().is_some_and(|x| {
                        x.eq_ignore_ascii_case("jpg") || x.eq_ignore_ascii_case("jpeg")
                    })
                })
                .collect();
            frames.sort();
            if !frames.is_empty() {
                sequences.push((entry.file_name().to_string_lossy().into_owned(), frames));
            }
        }
        sequences.sort();
        if sequences.is_empty() {
            return Err(EnvError::Davis {
                path: frames_dir,
                message: "no sequences of .jpg frames found; expected the DAVIS 2017 layout \
                          JPEGImages/480p/<sequence>/00000.jpg"
                    .into(),
            });
        }
        Ok(Self {
            root: root.to_path_buf(),
            sequences,
            cache: HashMap::new(),
        })
    }

    fn load(&self, video: usize, width: u32, height: u32) -> Result<Vec<RgbFrame>, EnvError> {
        self.sequences[video]
            .1
            .iter()
            .map(|path| {
                let img = image::open(path)
                    .map_err(|e| EnvError::Davis {
                        path: path.clone(),
                        message: format!("{e}; replace or delete the corrupt frame"),
                    })?
                    .to_rgb8();
                Ok(resize_cover(&img, width, height))
            })
            .collect()
    }
}

/// Centre-crops `img` to the target aspect ratio, then resizes.
fn resize_cover(img: &image::RgbImage, width: u32, height: u32) -> RgbFrame {
    let (w, h) = img.dimensions();
    let scale = (w as f64 / width as f64).min(h as f64 / height as f64);
    let (cw, ch) = (
        ((width as f64 * scale) as u32).clamp(1, w),
        ((height as f64 * scale) as u32).clamp(1, h),
    );
    let cropped = image::imageops::crop_imm(img, (w - cw) / 2, (h - ch) / 2, cw, ch).to_image();
    let resized = image::imageops::resize(&cropped, width, height, FilterType::Triangle);
    RgbFrame {
        width,
        height,
        pixels: resized.into_raw(),
    }
}

impl VideoSource for DavisSource {
    fn num_videos(&self) -> usize {
        self.sequences.len()
    }

    fn num_frames(&self, video: usize) -> usize {
        self.sequences[video].1.len()
    }

    fn frame(
        &mut self,
        video: usize,
        index: usize,
        width: u32,
        height: u32,
    ) -> Result<RgbFrame, EnvError> {
        let key = (video, width, height);
        if !self.cache.contains_key(&key) {
            let frames = self.load(video, width, height)?;
            self.cache.insert(key, frames);
        }
        let frames = &self.cache[&key];
        Ok(frames[index.min(frames.len() - 1)].clone())
    }

    fn describe(&self) -> String {
        format!(
            "davis:{} ({} sequences)",
            self.root.display(),
            self.sequences.len()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_sequence(root: &Path, name: &str, n: usize) {
        let dir = root.join("JPEGImages/480p").join(name);
        std::fs::create_dir_all(&dir).unwrap();
        for i in 0..n {
            let img = image::RgbImage::from_fn(80, 48, |x, _| {
                image::Rgb([(x * 3) as u8, (i * 40) as u8, 100])
            });
            img.save(dir.join(format!("{i:05}.jpg"))).unwrap();
        }
    }

    #[test]
    fn reads_the_davis_layout_and_resizes() {
        let root = std::env::temp_dir().join(format!("davis-ok-{}", std::process::id()));
        write_sequence(&root, "bear", 3);
        write_sequence(&root, "car", 2);
        let mut src = DavisSource::open(&root).unwrap();
        assert_eq!(src.num_videos(), 2);
        assert_eq!(src.num_frames(0), 3);
        let f = src.frame(0, 2, 16, 16).unwrap();
        assert_eq!((f.width, f.height, f.pixels.len()), (16, 16, 16 * 16 * 3));
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn corrupt_jpeg_and_missing_folder_are_named() {
        let root = std::env::temp_dir().join(format!("davis-bad-{}", std::process::id()));
        write_sequence(&root, "bear", 2);
        let bad = root.join("JPEGImages/480p/bear/00001.jpg");
        std::fs::write(&bad, b"not a jpeg").unwrap();
        let mut src = DavisSource::open(&root).unwrap();
        let err = src.frame(0, 0, 8, 8).unwrap_err().to_string();
        assert!(
            err.contains("00001.jpg") && err.contains("corrupt"),
            "{err}"
        );
        std::fs::remove_dir_all(&root).unwrap();

        let err = DavisSource::open(Path::new("/nonexistent/davis"))
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("/nonexistent/davis"), "{err}");
    }
}
