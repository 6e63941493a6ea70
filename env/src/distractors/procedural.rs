//! A built-in source of background videos for offline use: moving,
//! textured, coloured shapes and soft blobs over a drifting gradient.
//! Every frame is a pure function of (seed, video, frame index).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::VideoSource;
use crate::EnvError;
use crate::render::RgbFrame;

const NUM_VIDEOS: usize = 32;
const NUM_FRAMES: usize = 120;
const SHAPES: usize = 7;

#[derive(Debug, Clone, Copy)]
enum Kind {
    Disc,
    Square,
    Blob,
}

#[derive(Debug, Clone, Copy)]
enum Texture {
    Flat,
    Stripes(f64),
    Checker(f64),
}

/// One shape on a smooth looping path (coordinates in [0, 1]).
#[derive(Debug, Clone, Copy)]
struct Shape {
    kind: Kind,
    texture: Texture,
    colour: [f64; 3],
    centre: [f64; 2],
    amplitude: [f64; 2],
    speed: [f64; 2],
    phase: [f64; 2],
    size: f64,
}

#[derive(Debug, Clone)]
struct Video {
    top: [f64; 3],
    bottom: [f64; 3],
    drift: f64,
    shapes: Vec<Shape>,
}

pub struct ProceduralSource {
    seed: u64,
    videos: Vec<Video>,
}

impl ProceduralSource {
    pub fn new(seed: u64) -> Self {
        let videos = (0..NUM_VIDEOS)
            .map(|v| {
                let mut rng =
                    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ v as u64);
                let mut colour = || {
                    [
                        rng.random::<f64>(),
                        rng.random::<f64>(),
                        rng.random::<f64>(),
                    ]
                };
                let (top, bottom) = (colour(), colour());
                let shapes = (0..SHAPES)
                    .map(|_| Shape {
                        kind: [Kind::Disc, Kind::Square, Kind::Blob][rng.random_range(0..3)],
                        texture: match rng.random_range(0..3) {
                            0 => Texture::Flat,
                            1 => Texture::Stripes(rng.random_range(4.0..16.0)),
                            _ => Texture::Checker(rng.random_range(3.0..10.0)),
                        },
                        colour: [rng.random(), rng.random(), rng.random()],
                        centre: [rng.random(), rng.random()],
                        amplitude: [rng.random_range(0.05..0.4), rng.random_range(0.05..0.4)],
                        speed: [rng.random_range(0.5..3.0), rng.random_range(0.5..3.0)],
                        phase: [rng.random_range(0.0..6.3), rng.random_range(0.0..6.3)],
                        size: rng.random_range(0.06..0.22),
                    })
                    .collect();
                Video {
                    top,
                    bottom,
                    drift: rng.random_range(0.2..1.0),
                    shapes,
                }
            })
            .collect();
        Self { seed, videos }
    }
}

impl VideoSource for ProceduralSource {
    fn num_videos(&self) -> usize {
        NUM_VIDEOS
    }

    fn num_frames(&self, _video: usize) -> usize {
        NUM_FRAMES
    }

    fn frame(
        &mut self,
        video: usize,
        index: usize,
        width: u32,
        height: u32,
    ) -> Result<RgbFrame, EnvError> {
        let v = &self.videos[video % NUM_VIDEOS];
        let t = index as f64 / NUM_FRAMES as f64 * std::f64::consts::TAU;
        let mut pixels = Vec::with_capacity(3 * (width * height) as usize);
        for py in 0..height {
            let y = (py as f64 + 0.5) / height as f64;
            for px in 0..width {
                let x = (px as f64 + 0.5) / width as f64;
                let g = (y + 0.25 * (t * v.drift + x * 3.0).sin()).clamp(0.0, 1.0);
                let mut rgb: [f64; 3] =
                    std::array::from_fn(|c| v.top[c] * (1.0 - g) + v.bottom[c] * g);
                for s in &v.shapes {
                    let cx = s.centre[0] + s.amplitude[0] * (s.speed[0] * t + s.phase[0]).sin();
                    let cy = s.centre[1] + s.amplitude[1] * (s.speed[1] * t + s.phase[1]).cos();
                    let (dx, dy) = (x - cx, y - cy);
                    let coverage = match s.kind {
                        Kind::Disc => f64::from(dx * dx + dy * dy <= s.size * s.size),
                        Kind::Square => f64::from(dx.abs() <= s.size && dy.abs() <= s.size),
                        Kind::Blob => (-(dx * dx + dy * dy) / (s.size * s.size)).exp(),
                    };
                    if coverage <= 0.0 {
                        continue;
                    }
                    let shade = match s.texture {
                        Texture::Flat => 1.0,
                        Texture::Stripes(f) => {
                            0.6 + 0.4 * ((dx + dy) * f * std::f64::consts::TAU).sin().signum()
                        }
                        Texture::Checker(f) => {
                            if ((dx * f).floor() + (dy * f).floor()) as i64 % 2 == 0 {
                                1.0
                            } else {
                                0.45
                            }
                        }
                    };
                    for (value, colour) in rgb.iter_mut().zip(s.colour) {
                        *value = *value * (1.0 - coverage) + colour * shade * coverage;
                    }
                }
                pixels.extend(rgb.map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8));
            }
        }
        Ok(RgbFrame {
            width,
            height,
            pixels,
        })
    }

    fn describe(&self) -> String {
        format!(
            "procedural(seed={}, videos={NUM_VIDEOS}, frames={NUM_FRAMES})",
            self.seed
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_deterministic_and_move() {
        let (mut a, mut b) = (ProceduralSource::new(5), ProceduralSource::new(5));
        let f0 = a.frame(2, 10, 32, 32).unwrap();
        assert_eq!(f0, b.frame(2, 10, 32, 32).unwrap());
        assert_ne!(
            f0,
            a.frame(2, 11, 32, 32).unwrap(),
            "consecutive frames differ"
        );
        assert_ne!(
            f0,
            ProceduralSource::new(6).frame(2, 10, 32, 32).unwrap(),
            "seeds differ"
        );
        assert!(f0.distinct_colors() > 20, "textured, not flat");
    }
}
