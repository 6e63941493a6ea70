//! Background-video distractors (Distracting MetaWorld).
//!
//! Background pixels of the clean frame (see
//! [`crate::render::BackgroundMask`]) are replaced by the current frame of a
//! background video. As in the reference setups, a video is picked at every
//! reset, starts at a random frame and moves one frame per env step,
//! bouncing at either end; a separate RNG drives it, so distractors never
//! change the env's own randomness.

mod davis;
mod procedural;

use std::path::PathBuf;
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use davis::DavisSource;
pub use procedural::ProceduralSource;

use crate::EnvError;
use crate::render::{BackgroundMask, RgbFrame};

/// A collection of background videos.
pub trait VideoSource: Send {
    fn num_videos(&self) -> usize;
    fn num_frames(&self, video: usize) -> usize;
    /// Frame `index` of `video`, resized to `width`×`height`.
    fn frame(
        &mut self,
        video: usize,
        index: usize,
        width: u32,
        height: u32,
    ) -> Result<RgbFrame, EnvError>;
    /// What this is, for dataset attributes.
    fn describe(&self) -> String;
}

/// `--distractors`: `none`, `procedural`, or `davis:PATH`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DistractorSpec {
    None,
    Procedural,
    Davis(PathBuf),
}

impl FromStr for DistractorSpec {
    type Err = EnvError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "none" => Ok(Self::None),
            "procedural" => Ok(Self::Procedural),
            other => match other.strip_prefix("davis:") {
                Some(path) if !path.is_empty() => Ok(Self::Davis(PathBuf::from(path))),
                _ => Err(EnvError::InvalidDistractors(other.to_string())),
            },
        }
    }
}

impl DistractorSpec {
    /// The video source, or `None` for no distractors.
    pub fn open(&self, seed: u64) -> Result<Option<Box<dyn VideoSource>>, EnvError> {
        Ok(match self {
            Self::None => None,
            Self::Procedural => Some(Box::new(ProceduralSource::new(seed))),
            Self::Davis(path) => Some(Box::new(DavisSource::open(path)?)),
        })
    }

    pub fn describe(&self) -> String {
        match self {
            Self::None => "none".into(),
            Self::Procedural => "procedural".into(),
            Self::Davis(path) => format!("davis:{}", path.display()),
        }
    }
}

/// Plays background videos behind the scene.
pub struct Distractor {
    source: Box<dyn VideoSource>,
    rng: ChaCha8Rng,
    video: usize,
    frame: usize,
    forward: bool,
}

impl Distractor {
    pub fn new(source: Box<dyn VideoSource>, seed: u64) -> Self {
        Self {
            source,
            rng: ChaCha8Rng::seed_from_u64(seed),
            video: 0,
            frame: 0,
            forward: true,
        }
    }

    pub fn source(&self) -> &dyn VideoSource {
        self.source.as_ref()
    }

    /// Restarts the distractor's own random stream (one per episode, so
    /// episodes do not depend on each other).
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// A new episode: a random video, start frame and direction.
    pub fn reset(&mut self) {
        self.video = self.rng.random_range(0..self.source.num_videos());
        self.frame = self.rng.random_range(0..self.source.num_frames(self.video));
        self.forward = self.rng.random_bool(0.5);
    }

    /// One env step: the next frame, turning around at either end.
    pub fn advance(&mut self) {
        let len = self.source.num_frames(self.video);
        if len < 2 {
            return;
        }
        if (self.forward && self.frame + 1 >= len) || (!self.forward && self.frame == 0) {
            self.forward = !self.forward;
        }
        self.frame = if self.forward {
            self.frame + 1
        } else {
            self.frame - 1
        };
    }

    /// (video, frame) now showing.
    pub fn position(&self) -> (usize, usize) {
        (self.video, self.frame)
    }

    /// The clean frame with its background replaced by the current video frame.
    pub fn composite(
        &mut self,
        clean: &RgbFrame,
        mask: &BackgroundMask,
    ) -> Result<RgbFrame, EnvError> {
        let background = self
            .source
            .frame(self.video, self.frame, clean.width, clean.height)?;
        let mut out = clean.clone();
        for (i, is_background) in mask.background.iter().enumerate() {
            if *is_background {
                out.pixels[3 * i..3 * i + 3].copy_from_slice(&background.pixels[3 * i..3 * i + 3]);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_specs_and_names_bad_ones() {
        assert_eq!(
            "none".parse::<DistractorSpec>().unwrap(),
            DistractorSpec::None
        );
        assert_eq!(
            "procedural".parse::<DistractorSpec>().unwrap(),
            DistractorSpec::Procedural
        );
        assert_eq!(
            "davis:/data/DAVIS".parse::<DistractorSpec>().unwrap(),
            DistractorSpec::Davis("/data/DAVIS".into())
        );
        let err = "youtube".parse::<DistractorSpec>().unwrap_err().to_string();
        assert!(
            err.contains("youtube") && err.contains("davis:PATH"),
            "{err}"
        );
    }

    #[test]
    fn playback_moves_one_frame_a_step_and_bounces() {
        let mut d = Distractor::new(Box::new(ProceduralSource::new(3)), 7);
        d.reset();
        let len = d.source().num_frames(d.position().0);
        let mut previous = d.position().1;
        for _ in 0..3 * len {
            d.advance();
            let now = d.position().1;
            assert_eq!(now.abs_diff(previous), 1, "moved from {previous} to {now}");
            assert!(now < len);
            previous = now;
        }
    }

    #[test]
    fn composite_replaces_only_background_pixels() {
        let mut d = Distractor::new(Box::new(ProceduralSource::new(0)), 0);
        d.reset();
        let clean = RgbFrame {
            width: 4,
            height: 2,
            pixels: vec![9; 24],
        };
        let mask = BackgroundMask {
            width: 4,
            height: 2,
            background: vec![true, false, true, false, false, false, false, true],
        };
        let out = d.composite(&clean, &mask).unwrap();
        for (i, bg) in mask.background.iter().enumerate() {
            if !bg {
                assert_eq!(&out.pixels[3 * i..3 * i + 3], &[9, 9, 9]);
            }
        }
        assert_ne!(out.pixels, clean.pixels);
    }
}
