//! Evaluation: the latent actor and a decoder drive the env from pixels;
//! the references of the success ladder ([`Reference`]: the scripted expert
//! on the state, a uniformly random policy) and BC on the true actions
//! ([`evaluate_action_bc`]) drive the same episodes.
//!
//! Each episode starts from a seeded reset (`eval_seed`, episode index); the
//! learned policy sees the last `frame_stack` rendered frames (the first
//! repeated at the start), as in training; an episode counts as a success
//! if the task reports success at any step, as MetaWorld's evaluation does.

use std::collections::VecDeque;

use promptlam_env::Task;
use promptlam_env::distractors::DistractorSpec;
use promptlam_env::experts::{Expert, expert_for};
use promptlam_env::observed::ObservedEnv;
use promptlam_env::render::RenderConfig;
use promptlam_env::sawyer::{ACTION_DIM, MAX_PATH_LENGTH, OBS_DIM};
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
    /// The policy, for the references ([`Reference::name`]); the run's
    /// method otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    pub task: String,
    pub num_labeled_trajectories: usize,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub distractors: String,
}

/// A policy driving the env in an evaluation.
trait Policy {
    /// Whether it reads the rendered frames (else they are not rendered).
    fn sees_frames(&self) -> bool;
    /// A new episode, from its seed.
    fn start(&mut self, episode_seed: u64) -> Result<(), TrainerError>;
    /// The action for the frame stack (`frame_stack` frames, oldest first;
    /// empty when it does not see frames) and the state.
    fn act(&mut self, frames: &[u8], obs: &[f64; OBS_DIM]) -> Result<Vec<f64>, TrainerError>;
}

/// A policy from pixels: the latent actor and a decoder, or the true-action
/// actor alone (no decoder).
struct Learned {
    actor: crate::nets::PixelActor,
    decoder: Option<crate::nets::ActionDecoder>,
    frame_stack: usize,
    img: usize,
    device: Device,
}

impl Policy for Learned {
    fn sees_frames(&self) -> bool {
        true
    }

    fn start(&mut self, _: u64) -> Result<(), TrainerError> {
        Ok(())
    }

    fn act(&mut self, frames: &[u8], _: &[f64; OBS_DIM]) -> Result<Vec<f64>, TrainerError> {
        tch::no_grad(|| {
            let obs = frames_to_tensor(frames, 1, self.frame_stack, self.img, self.device);
            let out = self.actor.forward(&obs)?;
            let a = match &self.decoder {
                Some(decoder) => decoder.forward(&out)?,
                None => out,
            }
            .clamp(-1.0, 1.0);
            Ok(Vec::<f64>::try_from(
                a.flatten(0, -1).to_kind(tch::Kind::Double),
            )?)
        })
    }
}

/// The references of the success ladder: what the env allows at best and
/// at chance, on the same episodes as the learned policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reference {
    /// The task's scripted expert, on the state (it collected the data).
    Expert,
    /// Actions uniform in [-1, 1], seeded per episode.
    Random,
}

impl std::str::FromStr for Reference {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "expert" => Ok(Self::Expert),
            "random" => Ok(Self::Random),
            other => Err(format!(
                "unknown reference policy `{other}`: use expert or random"
            )),
        }
    }
}

impl Reference {
    /// Its method name in `eval.json` and reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Expert => "scripted expert",
            Self::Random => "random policy",
        }
    }
}

struct ExpertPolicy {
    task: Task,
    expert: Option<Box<dyn Expert>>,
}

impl Policy for ExpertPolicy {
    fn sees_frames(&self) -> bool {
        false
    }

    fn start(&mut self, _: u64) -> Result<(), TrainerError> {
        let expert = expert_for(self.task).map_err(|e| TrainerError::Env(e.to_string()))?;
        self.expert = Some(expert);
        Ok(())
    }

    fn act(&mut self, _: &[u8], obs: &[f64; OBS_DIM]) -> Result<Vec<f64>, TrainerError> {
        match &mut self.expert {
            Some(expert) => Ok(expert.act(obs).to_vec()),
            None => Err(TrainerError::Env(
                "the expert acted before an episode".into(),
            )),
        }
    }
}

struct RandomPolicy(ChaCha8Rng);

impl Policy for RandomPolicy {
    fn sees_frames(&self) -> bool {
        false
    }

    fn start(&mut self, episode_seed: u64) -> Result<(), TrainerError> {
        self.0 = ChaCha8Rng::seed_from_u64(episode_seed);
        Ok(())
    }

    fn act(&mut self, _: &[u8], _: &[f64; OBS_DIM]) -> Result<Vec<f64>, TrainerError> {
        Ok((0..ACTION_DIM)
            .map(|_| self.0.random_range(-1.0..=1.0))
            .collect())
    }
}

/// Rolls out a reference policy on the evaluation episodes.
pub fn evaluate_reference(
    config: &Config,
    setup: &EvalSetup,
    reference: Reference,
    progress: &dyn StageProgress,
) -> Result<EvalResult, TrainerError> {
    let mut policy: Box<dyn Policy> = match reference {
        Reference::Expert => Box::new(ExpertPolicy {
            task: setup.task,
            expert: None,
        }),
        Reference::Random => Box::new(RandomPolicy(ChaCha8Rng::seed_from_u64(0))),
    };
    let mut result = rollout(config, setup, reference.name(), policy.as_mut(), progress)?;
    result.method = Some(reference.name().to_string());
    Ok(result)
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
    let decoder = super::decoder::decoder(&decoder_vs.root(), config, ACTION_DIM)?;
    run.load_weights(&super::decoder::checkpoint_name(n), 0, &mut decoder_vs)?;
    let mut policy = Learned {
        actor,
        decoder: Some(decoder),
        frame_stack: config.general.frame_stack,
        img,
        device,
    };
    let mut result = rollout(
        config,
        setup,
        &format!("eval ({n} labelled)"),
        &mut policy,
        progress,
    )?;
    result.num_labeled_trajectories = n;
    Ok(result)
}

/// Its method name in `eval.json` and reports.
pub const ACTION_BC_NAME: &str = "BC (true actions)";

/// Rolls out the actor that BC trained on the true actions (the ladder's
/// ceiling from pixels).
pub fn evaluate_action_bc(
    config: &Config,
    setup: &EvalSetup,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<EvalResult, TrainerError> {
    let img = setup.img_size as usize;
    let mut vs = nn::VarStore::new(device);
    let actor = super::bc::action_actor(&vs.root(), config, img, ACTION_DIM)?;
    run.load_weights(super::bc::ACTIONS_CHECKPOINT, 0, &mut vs)?;
    let mut policy = Learned {
        actor,
        decoder: None,
        frame_stack: config.general.frame_stack,
        img,
        device,
    };
    let mut result = rollout(config, setup, ACTION_BC_NAME, &mut policy, progress)?;
    result.method = Some(ACTION_BC_NAME.to_string());
    Ok(result)
}

/// `policy` on the evaluation episodes of `setup` (no labelled count).
fn rollout(
    config: &Config,
    setup: &EvalSetup,
    label: &str,
    policy: &mut dyn Policy,
    progress: &dyn StageProgress,
) -> Result<EvalResult, TrainerError> {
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
    let sees = policy.sees_frames();
    progress.start(label, episodes, 0);
    let mut successes = 0;
    for episode in 0..episodes {
        let mut rng = ChaCha8Rng::seed_from_u64(
            config.general.eval_seed.wrapping_mul(1_000_003) ^ episode as u64,
        );
        let distractor_seed = rng.random();
        let mut obs = env
            .reset(|| rng.random::<f64>(), distractor_seed)
            .map_err(env_err)?;
        policy.start(distractor_seed)?;
        let mut stack: VecDeque<Vec<u8>> = if sees {
            let first = env.frames().map_err(env_err)?.distracted;
            std::iter::repeat_n(first, k).collect()
        } else {
            VecDeque::new()
        };
        let mut solved = false;
        for _ in 0..setup.max_steps.min(MAX_PATH_LENGTH) {
            let frames: Vec<u8> = stack.iter().flatten().copied().collect();
            let action = policy.act(&frames, &obs)?;
            let step = env.step(&action).map_err(env_err)?;
            if step.success {
                solved = true;
                break;
            }
            obs = step.obs;
            if sees {
                stack.pop_front();
                stack.push_back(env.frames().map_err(env_err)?.distracted);
            }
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
    Ok(EvalResult {
        method: None,
        task: setup.task.name().to_string(),
        num_labeled_trajectories: 0,
        episodes,
        successes,
        success_rate: successes as f64 / episodes.max(1) as f64,
        distractors: setup.distractors.describe(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::Quiet;

    fn reach(episodes: usize) -> (Config, EvalSetup) {
        let mut config = Config::default();
        config.general.eval_episodes = episodes;
        let setup = EvalSetup {
            task: Task::Reach,
            img_size: 32,
            distractors: DistractorSpec::None,
            max_steps: 150,
        };
        (config, setup)
    }

    #[test]
    fn the_expert_solves_reach_and_chance_rarely_does() {
        let (config, setup) = reach(4);
        let expert = evaluate_reference(&config, &setup, Reference::Expert, &Quiet).unwrap();
        assert_eq!(expert.method.as_deref(), Some("scripted expert"));
        assert_eq!((expert.task.as_str(), expert.episodes), ("reach", 4));
        assert!(expert.successes >= 3, "{expert:?}");
        let random = evaluate_reference(&config, &setup, Reference::Random, &Quiet).unwrap();
        assert_eq!(random.method.as_deref(), Some("random policy"));
        assert!(random.successes < expert.successes, "{random:?}");
        // The same episodes give the same result.
        let again = evaluate_reference(&config, &setup, Reference::Random, &Quiet).unwrap();
        assert_eq!(again, random);
        assert!(
            "noise"
                .parse::<Reference>()
                .unwrap_err()
                .contains("expert or random")
        );
    }
}
