//! An env seen through the camera: the task, its renderer and (optionally)
//! background-video distractors, stepping together. Collection records it
//! with the expert; evaluation drives it with a learned policy.

use crate::distractors::{Distractor, DistractorSpec};
use crate::render::{FrameRenderer, RenderConfig};
use crate::sawyer::{OBS_DIM, SawyerEnv, Step};
use crate::{EnvError, Task};

/// One step's two images: with distractors, and the clean twin (the same
/// frame when there are no distractors).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frames {
    pub distracted: Vec<u8>,
    pub clean: Vec<u8>,
}

pub struct ObservedEnv {
    task: Task,
    env: SawyerEnv,
    renderer: FrameRenderer,
    distractor: Option<Distractor>,
    img_size: u32,
}

impl ObservedEnv {
    /// Square images only (the datasets' layout).
    pub fn new(
        task: Task,
        render: &RenderConfig,
        distractors: &DistractorSpec,
        seed: u64,
    ) -> Result<Self, EnvError> {
        if render.width != render.height {
            return Err(EnvError::NonSquareImage {
                width: render.width,
                height: render.height,
            });
        }
        let mut env = task.make_env()?;
        let renderer = FrameRenderer::new(env.model_mut(), render)?;
        let distractor = distractors
            .open(seed)?
            .map(|source| Distractor::new(source, seed));
        Ok(Self {
            task,
            env,
            renderer,
            distractor,
            img_size: render.width,
        })
    }

    pub fn task(&self) -> Task {
        self.task
    }

    pub fn img_size(&self) -> u32 {
        self.img_size
    }

    /// A new episode: the env from `draw` (uniform in [0, 1)), the
    /// distractor from its own `distractor_seed`.
    pub fn reset(
        &mut self,
        draw: impl FnMut() -> f64,
        distractor_seed: u64,
    ) -> Result<[f64; OBS_DIM], EnvError> {
        let obs = self.env.reset(draw)?;
        if let Some(d) = &mut self.distractor {
            d.reseed(distractor_seed);
            d.reset();
        }
        Ok(obs)
    }

    /// One env step; the background video moves on by one frame.
    pub fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let step = self.env.step(action)?;
        if let Some(d) = &mut self.distractor {
            d.advance();
        }
        Ok(step)
    }

    /// Renders the current state.
    pub fn frames(&mut self) -> Result<Frames, EnvError> {
        match &mut self.distractor {
            None => {
                let clean = self.renderer.render(self.env.data_mut())?;
                Ok(Frames {
                    distracted: clean.pixels.clone(),
                    clean: clean.pixels,
                })
            }
            Some(distractor) => {
                let (clean, mask) = self.renderer.render_with_background(self.env.data_mut())?;
                let distracted = distractor.composite(&clean, &mask)?;
                Ok(Frames {
                    distracted: distracted.pixels,
                    clean: clean.pixels,
                })
            }
        }
    }
}
