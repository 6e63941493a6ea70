//! Evaluation: the latent actor and a decoder drive the env from pixels.
//!
//! Each episode starts from a seeded reset (`eval_seed`, episode index); the
//! policy sees the last `frame_stack` rendered frames (the first repeated at
//! the start), as in training; an episode counts as a success if the task
//! reports success at any step, as MetaWorld's evaluation does.

use std::collections::VecDeque;

use promptlam_env::Task;
use promptlam_env::distractors::DistractorSpec;
use promptlam_env::observed::ObservedEnv;
use promptlam_env::render::RenderConfig;
use promptlam_env::sawyer::MAX_PATH_LENGTH;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, nn};

use super::{RunDir, StageProgress};
use crate::TrainerError;
use crate::config::Config;
use crate::data::frames_to_tensor;

/// Where and how to evaluate.
#[derive(Debug, Clone)]
pub struct EvalSetup {
    pub task: Task,
    pub img_size: u32,
    /// The distractors seen in evaluation (none when `disable_distractors`).
    pub distractors: DistractorSpec,
    pub max_steps: usize,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalResult {
    pub task: String,
    pub num_labeled_trajectories: usize,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub distractors: String,
}

/// Rolls out actor + the decoder trained on `n` labelled trajectories.
pub fn evaluate(
    config: &Config,
    setup: &EvalSetup,
    n: usize,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<EvalResult, TrainerError> {
    let img = setup.img_size as usize;
    let mut actor_vs = nn::VarStore::new(device);
    let actor = super::bc::actor(&actor_vs.root(), config, img)?;
    run.load_weights(super::bc::CHECKPOINT, 0, &mut actor_vs)?;
    let mut decoder_vs = nn::VarStore::new(device);
    let decoder = super::decoder::decoder(
        &decoder_vs.root(),
        config,
        promptlam_env::sawyer::ACTION_DIM,
    )?;
    run.load_weights(&super::decoder::checkpoint_name(n), 0, &mut decoder_vs)?;

    let render = RenderConfig {
        width: setup.img_size,
        height: setup.img_size,
        ..RenderConfig::default()
    };
    let env_err = |e: promptlam_env::EnvError| TrainerError::Env(e.to_string());
    let mut env = ObservedEnv::new(
        setup.task,
        &render,
        &setup.distractors,
        config.general.eval_seed,
    )
    .map_err(env_err)?;
    let k = config.general.frame_stack;
    let episodes = config.general.eval_episodes;
    progress.start(&format!("eval ({n} labelled)"), episodes, 0);
    let mut successes = 0;
    for episode in 0..episodes {
        let mut rng = ChaCha8Rng::seed_from_u64(
            config.general.eval_seed.wrapping_mul(1_000_003) ^ episode as u64,
        );
        let distractor_seed = rng.random();
        env.reset(|| rng.random::<f64>(), distractor_seed)
            .map_err(env_err)?;
        let first = env.frames().map_err(env_err)?.distracted;
        let mut stack: VecDeque<Vec<u8>> = std::iter::repeat_n(first, k).collect();
        let mut solved = false;
        for _ in 0..setup.max_steps.min(MAX_PATH_LENGTH) {
            let frames: Vec<u8> = stack.iter().flatten().copied().collect();
            let action = tch::no_grad(|| -> Result<Vec<f64>, TrainerError> {
                let obs = frames_to_tensor(&frames, 1, k, img, device);
                let a = decoder.forward(&actor.forward(&obs)?)?.clamp(-1.0, 1.0);
                Ok(Vec::<f64>::try_from(
                    a.flatten(0, -1).to_kind(tch::Kind::Double),
                )?)
            })?;
            let step = env.step(&action).map_err(env_err)?;
            if step.success {
                solved = true;
                break;
            }
            stack.pop_front();
            stack.push_back(env.frames().map_err(env_err)?.distracted);
            if step.truncated {
                break;
            }
        }
        successes += usize::from(solved);
        progress.step(
            episode + 1,
            &[("success_rate", successes as f64 / (episode + 1) as f64)],
        );
    }
    progress.finish();
    let result = EvalResult {
        task: setup.task.name().to_string(),
        num_labeled_trajectories: n,
        episodes,
        successes,
        success_rate: successes as f64 / episodes.max(1) as f64,
        distractors: setup.distractors.describe(),
    };
    Ok(result)
}
