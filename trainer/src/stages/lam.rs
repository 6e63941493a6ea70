//! Stage 1: the latent action model.
//!
//! The IDM infers `z` from (o_{t-k+1..t}, o_{t+1}); the FDM predicts the
//! target of o_{t+1} from (o_t, z) — the current frame only, as in the
//! paper: the frame itself (LAPO), its
//! clean twin (LAPO-Twin) or its embedding (LAPO+VLM, where the FDM works in
//! embedding space from the embedding of o_t). A linear probe is trained on
//! the stop-gradient `z` with its own optimiser; its MSE against the true
//! actions measures how much of the action the latents carry.
//!
//! UniVLA (`lam.architecture = "univla"`) trains two such models in a row,
//! each for half of `lam.num_epochs` ([`super::univla`]); this module holds
//! the nets of both and the one learner they share.

use std::sync::Arc;

use tch::{Device, Kind, Tensor, nn};

use super::train_loop::{self, EpochBatches, Learner, Logged};
use super::{RunDir, StageProgress};
use crate::TrainerError;
use crate::config::{Config, FdmTarget, LamArchitecture};
use crate::data::{Batch, Trajectories, frames_to_tensor};
use crate::nets::{
    ActionProbe, FrameSize, Idm, LatentFdm, PixelFdm, TokenFdm, TokenIdm, TokenInputs, VitFdm,
    VitIdm,
};
use crate::optim::AdamW;
use crate::run_folder::LamSummary;

/// The IDM and FDM of one architecture and target.
pub struct LatentActionModel {
    idm: InverseModel,
    fdm: Forward,
    target: FdmTarget,
    frame_stack: usize,
    /// UniVLA's second stage: the frozen first-stage IDM, whose
    /// task-irrelevant latent the FDM also decodes from.
    task_irrelevant: Option<(nn::VarStore, InverseModel)>,
}

/// What a LAM reads besides the frames' pixels: the sizes in its data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputDims {
    pub img_size: usize,
    /// Width of the per-frame embeddings, when loaded.
    pub embedding_dim: Option<usize>,
    /// Width of the task instruction's embedding, when loaded.
    pub instruction_dim: Option<usize>,
}

impl InputDims {
    pub fn of(data: &Trajectories) -> Self {
        Self {
            img_size: data.img_size,
            embedding_dim: data.embeddings.as_ref().map(|(d, _)| *d),
            instruction_dim: data.instruction.as_ref().map(|v| v.len()),
        }
    }

    /// Frames alone (no embeddings, no instruction).
    pub fn pixels(img_size: usize) -> Self {
        Self {
            img_size,
            embedding_dim: None,
            instruction_dim: None,
        }
    }
}

/// UniVLA's two stages (Bu et al. 2025, Sec. 3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnivlaStage {
    /// IDM and FDM both see the task instruction, so their latent need
    /// only carry what the instruction does not explain: task-irrelevant
    /// dynamics.
    TaskIrrelevant,
    /// With the first stage frozen, a new IDM (no instruction) learns the
    /// task-centric latent; the FDM decodes from it and the frozen
    /// task-irrelevant one. Later stages (BC, decoders) use this IDM.
    TaskCentric,
}

impl UnivlaStage {
    fn takes_instruction(self) -> bool {
        self == Self::TaskIrrelevant
    }
}

fn two_models() -> TrainerError {
    TrainerError::Config(
        "UniVLA trains two models, one per stage: build them with LatentActionModel::univla".into(),
    )
}

/// The IDM alone: what the later stages use to label transitions with z.
pub struct InverseModel(Inverse);

enum Inverse {
    Resnet(Box<Idm>),
    Vit(Box<VitIdm>),
    Token {
        idm: Box<TokenIdm>,
        instructed: bool,
    },
}

/// What UniVLA's nets read, for `stage`.
fn token_inputs(
    config: &Config,
    dims: InputDims,
    stage: UnivlaStage,
) -> Result<TokenInputs, TrainerError> {
    let feature_dim = dims.embedding_dim.ok_or_else(|| {
        TrainerError::Config(format!(
            "UniVLA needs the per-frame features of lam.target = {} in the dataset",
            config.lam.target
        ))
    })?;
    let instruction_dim = if stage.takes_instruction() {
        Some(dims.instruction_dim.ok_or_else(|| {
            TrainerError::Config(format!(
                "UniVLA's first stage needs the task instruction's embedding `{}` in the dataset",
                config.lam.instruction.as_deref().unwrap_or("")
            ))
        })? as i64)
    } else {
        None
    };
    Ok(TokenInputs {
        feature_dim: feature_dim as i64,
        instruction_dim,
    })
}

impl InverseModel {
    /// Builds the IDM under `p / "idm"` (the same names as in the LAM's
    /// checkpoint, so its weights load into it); for UniVLA the
    /// task-centric IDM, the one the later stages use.
    pub fn new(p: &nn::Path, config: &Config, dims: InputDims) -> Result<Self, TrainerError> {
        let lam = &config.lam;
        let frame = FrameSize::square(dims.img_size as i64);
        Ok(Self(match lam.architecture {
            LamArchitecture::Resnet => {
                Inverse::Resnet(Box::new(Idm::new(&(p / "idm"), config, frame)?))
            }
            LamArchitecture::Trans => {
                Inverse::Vit(Box::new(VitIdm::new(&(p / "idm"), config, frame)?))
            }
            LamArchitecture::Univla => {
                return Self::univla(p, config, dims, UnivlaStage::TaskCentric);
            }
        }))
    }

    /// UniVLA's IDM of `stage`, under `p / "idm"`.
    pub fn univla(
        p: &nn::Path,
        config: &Config,
        dims: InputDims,
        stage: UnivlaStage,
    ) -> Result<Self, TrainerError> {
        let inputs = token_inputs(config, dims, stage)?;
        let idm = TokenIdm::new(&(p / "idm"), config, inputs)?;
        Ok(Self(Inverse::Token {
            idm: Box::new(idm),
            instructed: stage.takes_instruction(),
        }))
    }

    /// z for a batch: the IDM on (stack, next).
    pub fn latent_actions(&self, tensors: &BatchTensors) -> Result<Tensor, TrainerError> {
        Ok(match &self.0 {
            Inverse::Resnet(idm) => idm.forward(&tensors.stack, &tensors.next)?,
            Inverse::Vit(idm) => idm.forward(&tensors.stack, &tensors.next)?,
            Inverse::Token { idm, instructed } => idm.forward(
                tensors.feature_stack()?,
                instructed.then(|| tensors.instruction()).transpose()?,
            )?,
        })
    }
}

enum Forward {
    Pixel(Box<PixelFdm>),
    Vit(Box<VitFdm>),
    Latent(Box<LatentFdm>),
    Token {
        fdm: Box<TokenFdm>,
        instructed: bool,
    },
}

impl LatentActionModel {
    /// Builds the nets under `p` for frames of `dims.img_size` (and, for
    /// embedding targets, embeddings of `dims.embedding_dim`). UniVLA's two
    /// models are built by [`LatentActionModel::univla`].
    pub fn new(p: &nn::Path, config: &Config, dims: InputDims) -> Result<Self, TrainerError> {
        let lam = &config.lam;
        if lam.architecture == LamArchitecture::Univla {
            return Err(two_models());
        }
        let frame = FrameSize::square(dims.img_size as i64);
        let embedding_dim = dims.embedding_dim;
        let idm = InverseModel::new(p, config, dims)?;
        let fdm = match (&lam.target, lam.architecture) {
            (FdmTarget::Embedding(key), _) => {
                let dim = embedding_dim.ok_or_else(|| {
                    TrainerError::Config(format!(
                        "lam.target embedding:{key} needs embeddings in the dataset"
                    ))
                })? as i64;
                Forward::Latent(Box::new(LatentFdm::new(&(p / "fdm"), config, dim, dim)?))
            }
            (_, LamArchitecture::Resnet) => {
                Forward::Pixel(Box::new(PixelFdm::new(&(p / "fdm"), config, frame, 1)?))
            }
            (_, LamArchitecture::Trans) => {
                Forward::Vit(Box::new(VitFdm::new(&(p / "fdm"), config, frame, 1)?))
            }
            (_, LamArchitecture::Univla) => return Err(two_models()),
        };
        Ok(Self {
            idm,
            fdm,
            target: lam.target.clone(),
            frame_stack: config.general.frame_stack,
            task_irrelevant: None,
        })
    }

    /// UniVLA's model of `stage` under `p`; the task-centric one takes the
    /// frozen first-stage IDM (`task_irrelevant`, its own VarStore).
    pub fn univla(
        p: &nn::Path,
        config: &Config,
        dims: InputDims,
        stage: UnivlaStage,
        task_irrelevant: Option<(nn::VarStore, InverseModel)>,
    ) -> Result<Self, TrainerError> {
        let latents = match (stage, &task_irrelevant) {
            (UnivlaStage::TaskIrrelevant, None) => 1,
            (UnivlaStage::TaskCentric, Some(_)) => 2,
            _ => {
                return Err(TrainerError::Config(
                    "UniVLA's task-centric stage (and only it) takes the frozen first-stage IDM"
                        .into(),
                ));
            }
        };
        let idm = InverseModel::univla(p, config, dims, stage)?;
        let inputs = token_inputs(config, dims, stage)?;
        let fdm = TokenFdm::new(&(p / "fdm"), config, inputs, latents)?;
        Ok(Self {
            idm,
            fdm: Forward::Token {
                fdm: Box::new(fdm),
                instructed: stage.takes_instruction(),
            },
            target: config.lam.target.clone(),
            frame_stack: config.general.frame_stack,
            task_irrelevant,
        })
    }

    /// z for a batch: the IDM on (stack, next).
    pub fn latent_actions(&self, tensors: &BatchTensors) -> Result<Tensor, TrainerError> {
        self.idm.latent_actions(tensors)
    }

    /// The FDM loss of a batch given its z.
    pub fn fdm_loss(&self, tensors: &BatchTensors, z: &Tensor) -> Result<Tensor, TrainerError> {
        let (prediction, target) = match &self.fdm {
            Forward::Latent(fdm) => {
                let (now, next) = tensors.features()?;
                (fdm.forward(now, z)?, next.shallow_clone())
            }
            Forward::Pixel(fdm) => (
                fdm.forward(&tensors.current, z)?,
                self.pixel_target(tensors),
            ),
            Forward::Vit(fdm) => (
                fdm.forward(&tensors.current, z)?,
                self.pixel_target(tensors),
            ),
            Forward::Token { fdm, instructed } => {
                let (now, next) = tensors.features()?;
                let frozen = match &self.task_irrelevant {
                    Some((_, idm)) => Some(tch::no_grad(|| idm.latent_actions(tensors))?),
                    None => None,
                };
                let mut latents = vec![z];
                latents.extend(frozen.as_ref());
                let instruction = instructed.then(|| tensors.instruction()).transpose()?;
                (
                    fdm.forward(now, &latents, instruction)?,
                    next.shallow_clone(),
                )
            }
        };
        Ok(prediction.mse_loss(&target, tch::Reduction::Mean))
    }

    /// The next frame (or its clean twin) scaled to [-1, 1]: pixel FDMs end in tanh.
    fn pixel_target(&self, tensors: &BatchTensors) -> Tensor {
        let frame = match self.target {
            FdmTarget::Twin => &tensors.clean_next,
            _ => &tensors.next,
        };
        frame * 2.0 - 1.0
    }

    pub fn frame_stack(&self) -> usize {
        self.frame_stack
    }
}

/// A batch on the device.
pub struct BatchTensors {
    /// [B, 3k, H, W] in [0, 1].
    pub stack: Tensor,
    /// o_t alone: [B, 3, H, W].
    pub current: Tensor,
    /// [B, 3, H, W] in [0, 1].
    pub next: Tensor,
    pub clean_next: Tensor,
    /// Embeddings of o_t and o_{t+1}: ([B, D], [B, D]).
    pub embeddings: Option<(Tensor, Tensor)>,
    /// Embeddings of the stack and the next frame: [B, k+1, D].
    pub embedding_stack: Option<Tensor>,
    /// The task instruction's embedding: [B, D_text].
    pub instruction: Option<Tensor>,
    /// [B, action_dim].
    pub actions: Tensor,
}

impl BatchTensors {
    /// The embeddings of (o_t, o_{t+1}), which embedding targets need.
    pub fn features(&self) -> Result<&(Tensor, Tensor), TrainerError> {
        self.embeddings.as_ref().ok_or_else(|| {
            TrainerError::Config("an embedding target, and no embeddings were loaded".into())
        })
    }

    /// The embeddings of the stack and the next frame.
    pub fn feature_stack(&self) -> Result<&Tensor, TrainerError> {
        self.embedding_stack.as_ref().ok_or_else(|| {
            TrainerError::Config("an IDM on embeddings, and no embeddings were loaded".into())
        })
    }

    pub fn instruction(&self) -> Result<&Tensor, TrainerError> {
        self.instruction.as_ref().ok_or_else(|| {
            TrainerError::Config(
                "a net that takes the task instruction, and no instruction embedding was loaded (lam.instruction)"
                    .into(),
            )
        })
    }

    pub fn new(batch: &Batch, device: Device) -> Self {
        let (b, k, s) = (batch.size, batch.frame_stack, batch.img_size);
        let all = frames_to_tensor(&batch.frames, b, k + 1, s, device);
        let stack = all.narrow(1, 0, 3 * k as i64);
        let current = all.narrow(1, 3 * (k as i64 - 1), 3);
        let next = all.narrow(1, 3 * k as i64, 3);
        let clean_next = frames_to_tensor(&batch.clean_next, b, 1, s, device);
        let embedding_stack = batch.embeddings.as_ref().map(|(d, values)| {
            Tensor::from_slice(values)
                .to_device(device)
                .view([b as i64, k as i64 + 1, *d as i64])
        });
        let embeddings = embedding_stack
            .as_ref()
            .map(|e| (e.select(1, k as i64 - 1), e.select(1, k as i64)));
        let instruction = batch.instruction.as_ref().map(|v| {
            Tensor::from_slice(v)
                .to_device(device)
                .view([1, v.len() as i64])
                .expand([b as i64, -1], false)
        });
        let actions = Tensor::from_slice(&batch.actions)
            .to_device(device)
            .view([b as i64, batch.action_dim as i64]);
        Self {
            stack,
            current,
            next,
            clean_next,
            embeddings,
            embedding_stack,
            instruction,
            actions,
        }
    }
}

pub const CHECKPOINT: &str = "lam";

/// The LAM and its action probe with their optimisers: what one training
/// step updates. [`train`] drives it over a dataset; `trainer bench-lam`
/// times the same [`LamLearner::step`] on synthetic frames.
pub struct LamLearner {
    vs: nn::VarStore,
    model: LatentActionModel,
    opt: AdamW,
    probe_vs: nn::VarStore,
    probe: ActionProbe,
    probe_opt: AdamW,
    grad_norm: Option<f64>,
    probe_learning_rate: f64,
}

/// The losses of one step.
#[derive(Debug, Clone, Copy)]
pub struct StepLosses {
    pub fdm_loss: f64,
    pub probe_mse: f64,
}

/// Trainable scalars of each part.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ParameterCounts {
    pub idm: i64,
    pub fdm: i64,
    pub probe: i64,
}

impl LamLearner {
    /// Seeds libtorch with `general.seed` and builds the nets on `device`.
    pub fn new(
        config: &Config,
        dims: InputDims,
        action_dim: usize,
        device: Device,
    ) -> Result<Self, TrainerError> {
        tch::manual_seed(config.general.seed as i64);
        Self::with_model(config, action_dim, device, |p| {
            LatentActionModel::new(p, config, dims)
        })
    }

    /// The learner of the model `build` makes under its VarStore's root
    /// (libtorch seeded by the caller), with a fresh probe.
    pub(super) fn with_model(
        config: &Config,
        action_dim: usize,
        device: Device,
        build: impl FnOnce(&nn::Path) -> Result<LatentActionModel, TrainerError>,
    ) -> Result<Self, TrainerError> {
        let lam = &config.lam;
        let vs = nn::VarStore::new(device);
        let model = build(&vs.root())?;
        let probe_vs = nn::VarStore::new(device);
        let probe = ActionProbe::new(&probe_vs.root(), lam.latent_action_dim, action_dim as i64)?;
        Ok(Self {
            opt: AdamW::new(&vs, lam.weight_decay),
            probe_opt: AdamW::new(&probe_vs, 0.0),
            vs,
            model,
            probe_vs,
            probe,
            grad_norm: lam.grad_norm,
            probe_learning_rate: config.general.probe_learning_rate,
        })
    }

    /// One update of the LAM at learning rate `lr` and one of the probe on
    /// the stop-gradient `z`. Reading the losses back waits for the device.
    pub fn step(&mut self, t: &BatchTensors, lr: f64) -> Result<StepLosses, TrainerError> {
        let z = self.model.latent_actions(t)?;
        let loss = self.model.fdm_loss(t, &z)?;
        self.opt.zero_grad();
        loss.backward();
        if let Some(max) = self.grad_norm {
            self.opt.clip_grad_norm(max);
        }
        self.opt.step(lr);

        let probe_loss = self
            .probe
            .forward(&z.detach())?
            .mse_loss(&t.actions, tch::Reduction::Mean);
        self.probe_opt.zero_grad();
        probe_loss.backward();
        self.probe_opt.step(self.probe_learning_rate);
        Ok(StepLosses {
            fdm_loss: loss.double_value(&[]),
            probe_mse: probe_loss.double_value(&[]),
        })
    }

    pub fn frame_stack(&self) -> usize {
        self.model.frame_stack()
    }

    pub fn parameter_counts(&self) -> ParameterCounts {
        let count = |prefix: &str| {
            self.vs
                .variables()
                .iter()
                .filter(|(name, t)| name.starts_with(prefix) && t.requires_grad())
                .map(|(_, t)| t.numel() as i64)
                .sum()
        };
        ParameterCounts {
            idm: count("idm."),
            fdm: count("fdm."),
            probe: crate::nets::num_parameters(&self.probe_vs),
        }
    }
}

/// The LAM's part in the training loop: its batches and its step.
struct LamStage<'a> {
    learner: &'a mut LamLearner,
    batches: EpochBatches,
    device: Device,
}

impl Learner for LamStage<'_> {
    fn parts(&self) -> Vec<(&nn::VarStore, &AdamW)> {
        let l = &*self.learner;
        vec![(&l.vs, &l.opt), (&l.probe_vs, &l.probe_opt)]
    }

    fn parts_mut(&mut self) -> Vec<(&mut nn::VarStore, &mut AdamW)> {
        let l = &mut *self.learner;
        vec![(&mut l.vs, &mut l.opt), (&mut l.probe_vs, &mut l.probe_opt)]
    }

    fn begin(&mut self, step: usize) {
        self.batches.begin(step);
    }

    fn step(&mut self, _: usize, lr: f64) -> Result<Option<Logged>, TrainerError> {
        let Some(batch) = self.batches.next_batch() else {
            return Ok(None);
        };
        let losses = self
            .learner
            .step(&BatchTensors::new(&batch, self.device), lr)?;
        Ok(Some(vec![
            ("fdm_loss", losses.fdm_loss),
            ("probe_mse", losses.probe_mse),
        ]))
    }
}

/// Trains the LAPO-style LAM on the unlabelled split of `dataset`, into
/// `run` ([`super::train_lam`] sends UniVLA to [`super::univla::train`]).
pub fn train(
    config: &Config,
    data: Arc<Trajectories>,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<LamSummary, TrainerError> {
    let mut learner = LamLearner::new(config, InputDims::of(&data), data.action_dim, device)?;
    let summary = train_learner(
        &mut learner,
        &data,
        Epochs {
            name: CHECKPOINT,
            count: config.lam.num_epochs,
            seed: config.general.seed,
        },
        config,
        run,
        device,
        progress,
    )?;
    run.write_json(crate::run_folder::LAM_SUMMARY, &summary)?;
    Ok(summary)
}

/// One LAM's share of training: its checkpoint's (and metrics') name, its
/// epochs and the seed of their batch order.
pub(super) struct Epochs {
    pub name: &'static str,
    pub count: usize,
    pub seed: u64,
}

/// Runs `learner` over `epochs` of `data` (resuming its checkpoint), then
/// measures its probe over the whole dataset.
pub(super) fn train_learner(
    learner: &mut LamLearner,
    data: &Arc<Trajectories>,
    epochs: Epochs,
    config: &Config,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<LamSummary, TrainerError> {
    let lam = &config.lam;
    let batches = EpochBatches::new(
        data.clone(),
        learner.frame_stack(),
        lam.batch_size,
        epochs.seed,
        epochs.count,
    );
    let schedule = batches.schedule(epochs.name, lam.warmup_epochs, lam.learning_rate);
    let mut stage = LamStage {
        learner,
        batches,
        device,
    };
    let finished = train_loop::train(&schedule, &mut stage, run, progress)?;
    let final_probe_mse =
        evaluate_probe(&learner.model, &learner.probe, data, lam.batch_size, device)?;
    Ok(LamSummary {
        method: Some(config.method()?),
        task: data.task.clone(),
        distractors_enabled: data.distractors_enabled,
        steps: finished.steps,
        final_fdm_loss: finished.last_loss,
        final_probe_mse,
    })
}

/// Mean probe MSE over every transition, without gradients.
pub fn evaluate_probe(
    model: &LatentActionModel,
    probe: &ActionProbe,
    data: &Trajectories,
    batch_size: usize,
    device: Device,
) -> Result<f64, TrainerError> {
    let all = data.transitions();
    let mut total = 0.0;
    tch::no_grad(|| -> Result<(), TrainerError> {
        for chunk in all.chunks(batch_size.max(1)) {
            let t = BatchTensors::new(&data.batch(chunk, model.frame_stack()), device);
            let z = model.latent_actions(&t)?;
            let err = probe.forward(&z)?.mse_loss(&t.actions, tch::Reduction::Sum);
            total += err.to_kind(Kind::Double).double_value(&[]);
        }
        Ok(())
    })?;
    Ok(total / (all.len() * data.action_dim).max(1) as f64)
}

#[cfg(test)]
pub(crate) mod tests {
    use std::io::Write;

    use super::*;
    use crate::config::Preset;
    use crate::stages::Quiet;

    /// A tiny dataset: 3 episodes of 12 transitions, 16 px frames whose
    /// content moves with the action (so z can carry it).
    pub(crate) fn tiny_data() -> Trajectories {
        let (eps, len, s) = (3usize, 12usize, 16usize);
        let fl = s * s * 3;
        let mut frames = Vec::new();
        let mut actions = Vec::new();
        let mut episodes = Vec::new();
        for e in 0..eps {
            episodes.push((e * (len + 1), len));
            let mut x = 8i64;
            for t in 0..=len {
                let mut f = vec![0u8; fl];
                for y in 0..s {
                    f[(y * s + x.clamp(0, s as i64 - 1) as usize) * 3] = 255;
                }
                frames.extend(f);
                if t < len {
                    let a = if (t + e) % 2 == 0 { 1.0 } else { -1.0 };
                    actions.extend([a, 0.0, 0.0, 0.0]);
                    x += a as i64;
                }
            }
        }
        Trajectories {
            task: None,
            distractors_enabled: None,
            img_size: s,
            action_dim: 4,
            clean: frames.clone(),
            frames,
            actions,
            embeddings: None,
            instruction: None,
            episodes,
        }
    }

    pub(crate) fn tiny_config() -> Config {
        let mut c = Config::preset(Preset::LapoResnet);
        c.general.frame_stack = 2;
        c.lam.latent_action_dim = 8;
        c.lam.idm_encoder_scale = 1;
        c.lam.fdm_encoder_scale = 1;
        c.lam.idm_encoder_channels = vec![4, 4, 4, 4];
        c.lam.fdm_encoder_channels = vec![4, 4, 4, 4];
        c.lam.batch_size = 8;
        c.lam.num_epochs = 2;
        c
    }

    fn weights(dir: &std::path::Path) -> Vec<(String, Tensor)> {
        checkpoint_weights(dir, CHECKPOINT)
    }

    /// Part 0 of stage `name`'s latest checkpoint in `dir`, sorted by name.
    pub(crate) fn checkpoint_weights(dir: &std::path::Path, name: &str) -> Vec<(String, Tensor)> {
        let latest =
            std::fs::read_to_string(dir.join(format!("checkpoints/{name}.latest"))).unwrap();
        let mut w = Tensor::load_multi(
            dir.join("checkpoints")
                .join(latest.trim())
                .join("weights0.ot"),
        )
        .unwrap();
        w.sort_by(|a, b| a.0.cmp(&b.0));
        w
    }

    #[test]
    fn resume_gives_the_same_weights_as_an_uninterrupted_run() {
        let base = std::env::temp_dir().join(format!("lam-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let config = tiny_config();
        let data = Arc::new(tiny_data());

        let full = base.join("full");
        let run = RunDir::open(&full, &config, false, 2, None).unwrap();
        let summary = train(&config, data.clone(), &run, Device::Cpu, &Quiet).unwrap();
        assert_eq!(
            summary.steps, 8,
            "36 transitions / batch 8 = 4 steps per epoch, 2 epochs"
        );

        let split = base.join("split");
        let first = RunDir::open(&split, &config, false, 2, Some(3)).unwrap();
        assert_eq!(
            train(&config, data.clone(), &first, Device::Cpu, &Quiet)
                .unwrap()
                .steps,
            3
        );
        let again = RunDir::open(&split, &config, false, 2, None).unwrap();
        let err = train(&config, data.clone(), &again, Device::Cpu, &Quiet)
            .err()
            .unwrap();
        assert!(err.to_string().contains("--resume"), "{err}");
        let mut other = config.clone();
        other.lam.learning_rate = 1.0;
        assert!(
            RunDir::open(&split, &other, true, 2, None).is_err(),
            "a different config is refused"
        );
        let second = RunDir::open(&split, &config, true, 2, None).unwrap();
        assert_eq!(
            train(&config, data, &second, Device::Cpu, &Quiet)
                .unwrap()
                .steps,
            8
        );

        let (a, b) = (weights(&full), weights(&split));
        assert_eq!(a.len(), b.len());
        for ((name, x), (_, y)) in a.iter().zip(&b) {
            let diff = (x - y).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name} differs by {diff}");
        }
        std::fs::remove_dir_all(&base).unwrap();
    }

    fn probe_mse(z: &Tensor, actions: &Tensor) -> f64 {
        let vs = nn::VarStore::new(Device::Cpu);
        let probe = ActionProbe::new(&vs.root(), z.size()[1], 4).unwrap();
        let mut opt = AdamW::new(&vs, 0.0);
        let mut last = 0.0;
        for _ in 0..600 {
            let loss = probe
                .forward(z)
                .unwrap()
                .mse_loss(actions, tch::Reduction::Mean);
            opt.zero_grad();
            loss.backward();
            opt.step(1e-2);
            last = loss.double_value(&[]);
        }
        last
    }

    #[test]
    fn probe_finds_actions_that_z_encodes_and_not_noise() {
        tch::manual_seed(1);
        let actions = Tensor::rand([512, 4], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let mixing = Tensor::randn([4, 16], (Kind::Float, Device::Cpu));
        let encoded = actions.matmul(&mixing);
        let noise = Tensor::randn([512, 16], (Kind::Float, Device::Cpu));
        let (good, bad) = (probe_mse(&encoded, &actions), probe_mse(&noise, &actions));
        assert!(good < 1e-3, "linear z: probe MSE {good}");
        // Uniform [-1, 1] actions have variance 1/3; noise explains almost none.
        assert!(bad > 0.25, "noise z: probe MSE {bad}");
    }

    #[test]
    fn latent_fdm_trains_on_embedding_targets() {
        let mut data = tiny_data();
        let frames = data.frames.len() / (16 * 16 * 3);
        data.embeddings = Some((
            6,
            (0..frames * 6).map(|i| ((i % 13) as f32) / 13.0).collect(),
        ));
        let mut config = tiny_config();
        config.lam.target = FdmTarget::Embedding("test".into());
        config.lam.fdm_hidden_dim = 16;
        config.lam.fdm_num_layers = 2;
        let dir = std::env::temp_dir().join(format!("lam-emb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let run = RunDir::open(&dir, &config, false, 100, None).unwrap();
        let summary = train(&config, Arc::new(data), &run, Device::Cpu, &Quiet).unwrap();
        assert!(summary.final_fdm_loss.is_finite() && summary.final_probe_mse.is_finite());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Whether two weight lists are bitwise equal.
    pub(crate) fn same_weights(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|((n, x), (m, y))| n == m && x.equal(y))
    }

    /// The (stage, step) of every line of `metrics.jsonl` (`("?", 0)` for a
    /// line that is not JSON).
    pub(crate) fn logged_steps(dir: &std::path::Path) -> Vec<(String, u64)> {
        std::fs::read_to_string(dir.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| match serde_json::from_str::<serde_json::Value>(l) {
                Ok(v) => (
                    v["stage"].as_str().unwrap_or("?").to_string(),
                    v["step"].as_u64().unwrap_or(0),
                ),
                Err(_) => ("?".to_string(), 0),
            })
            .collect()
    }

    #[test]
    fn a_run_killed_before_its_summary_resumes_to_the_same_summary() {
        let dir = std::env::temp_dir().join(format!("lam-summary-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = tiny_config();
        let data = Arc::new(tiny_data());
        let run = RunDir::open(&dir, &config, false, 3, None).unwrap();
        train(&config, data.clone(), &run, Device::Cpu, &Quiet).unwrap();
        let uninterrupted = std::fs::read_to_string(dir.join("lam_summary.json")).unwrap();
        assert!(
            !uninterrupted.contains("\"final_fdm_loss\": null"),
            "{uninterrupted}"
        );
        // The summary records the typed method the config describes.
        let summary: LamSummary = serde_json::from_str(&uninterrupted).unwrap();
        assert_eq!(summary.method, Some(config.method().unwrap()));

        // Killed during the final probe evaluation: the last checkpoint is
        // there, the summary is not.
        std::fs::remove_file(dir.join("lam_summary.json")).unwrap();
        let resumed = RunDir::open(&dir, &config, true, 3, None).unwrap();
        let summary = train(&config, data, &resumed, Device::Cpu, &Quiet).unwrap();
        assert_eq!(summary.steps, 8);
        assert_eq!(
            std::fs::read_to_string(dir.join("lam_summary.json")).unwrap(),
            uninterrupted
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn resuming_a_finished_run_changes_nothing() {
        let dir = std::env::temp_dir().join(format!("lam-finished-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = tiny_config();
        let data = Arc::new(tiny_data());
        // Finished by --max-steps, then resumed with the same budget.
        let run = RunDir::open(&dir, &config, false, 2, Some(3)).unwrap();
        let first = train(&config, data.clone(), &run, Device::Cpu, &Quiet).unwrap();
        let (w, metrics, summary) = (
            weights(&dir),
            std::fs::read(dir.join("metrics.jsonl")).unwrap(),
            std::fs::read(dir.join("lam_summary.json")).unwrap(),
        );
        let again = RunDir::open(&dir, &config, true, 2, Some(3)).unwrap();
        let second = train(&config, data.clone(), &again, Device::Cpu, &Quiet).unwrap();
        assert_eq!((first.steps, second.steps), (3, 3));
        assert!(same_weights(&w, &weights(&dir)), "weights changed");
        assert_eq!(std::fs::read(dir.join("metrics.jsonl")).unwrap(), metrics);
        assert_eq!(
            std::fs::read(dir.join("lam_summary.json")).unwrap(),
            summary
        );

        // Finished by reaching its epochs, then resumed.
        let rest = RunDir::open(&dir, &config, true, 2, None).unwrap();
        assert_eq!(
            train(&config, data.clone(), &rest, Device::Cpu, &Quiet)
                .unwrap()
                .steps,
            8
        );
        let (w, metrics, summary) = (
            weights(&dir),
            std::fs::read(dir.join("metrics.jsonl")).unwrap(),
            std::fs::read(dir.join("lam_summary.json")).unwrap(),
        );
        let done = RunDir::open(&dir, &config, true, 2, None).unwrap();
        assert_eq!(
            train(&config, data, &done, Device::Cpu, &Quiet)
                .unwrap()
                .steps,
            8
        );
        assert!(same_weights(&w, &weights(&dir)), "weights changed");
        assert_eq!(std::fs::read(dir.join("metrics.jsonl")).unwrap(), metrics);
        assert_eq!(
            std::fs::read(dir.join("lam_summary.json")).unwrap(),
            summary
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn steps_logged_after_the_last_checkpoint_are_logged_once_after_resume() {
        let dir = std::env::temp_dir().join(format!("lam-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = tiny_config();
        let data = Arc::new(tiny_data());
        let run = RunDir::open(&dir, &config, false, 2, Some(2)).unwrap();
        train(&config, data.clone(), &run, Device::Cpu, &Quiet).unwrap();
        let at_two = dir.join("checkpoints-at-2");
        copy_dir(&dir.join("checkpoints"), &at_two);
        // Steps 3 and 4 are logged (4 checkpointed), then the checkpoint
        // folder is put back as it was at step 2: a run killed after logging
        // steps 3 and 4 but before checkpointing them.
        let more = RunDir::open(&dir, &config, true, 2, Some(4)).unwrap();
        train(&config, data.clone(), &more, Device::Cpu, &Quiet).unwrap();
        std::fs::remove_dir_all(dir.join("checkpoints")).unwrap();
        copy_dir(&at_two, &dir.join("checkpoints"));
        // A kill can also leave half a line.
        std::fs::OpenOptions::new()
            .append(true)
            .open(dir.join("metrics.jsonl"))
            .and_then(|mut f| f.write_all(br#"{"stage":"lam","st"#))
            .unwrap();
        let rest = RunDir::open(&dir, &config, true, 2, None).unwrap();
        train(&config, data, &rest, Device::Cpu, &Quiet).unwrap();
        let expected: Vec<(String, u64)> = (1..=8).map(|s| ("lam".to_string(), s)).collect();
        assert_eq!(logged_steps(&dir), expected);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    pub(crate) fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let entry = entry.unwrap();
            let target = to.join(entry.file_name());
            if entry.file_type().unwrap().is_dir() {
                copy_dir(&entry.path(), &target);
            } else {
                std::fs::copy(entry.path(), target).unwrap();
            }
        }
    }
}
