//! Stage 2: latent behaviour cloning. The actor learns to predict, from the
//! frame stack alone, the latent action the frozen IDM infers with the next
//! frame in view. The same actor regressing the true actions instead is the
//! success ladder's ceiling (what BC from these pixels reaches when every
//! trajectory is labelled).

use std::sync::Arc;

use tch::{Device, nn};

use super::lam::{BatchTensors, InputDims, InverseModel};
use super::train_loop::{self, EpochBatches, Learner, Logged};
use super::{RunDir, StageProgress};
use crate::TrainerError;
use crate::config::Config;
use crate::data::Trajectories;
use crate::nets::{FrameSize, PixelActor};
use crate::optim::AdamW;

pub const CHECKPOINT: &str = "bc";
/// The checkpoint of BC on the true actions (the success ladder's ceiling).
pub const ACTIONS_CHECKPOINT: &str = "bc-actions";

/// The latent actor of `config` for frames of `img_size`, under `p / "actor"`.
pub fn actor(p: &nn::Path, config: &Config, img_size: usize) -> Result<PixelActor, TrainerError> {
    Ok(PixelActor::latent(
        &(p / "actor"),
        config,
        FrameSize::square(img_size as i64),
    )?)
}

/// The true-action actor of `config` for frames of `img_size`, under
/// `p / "actor"`.
pub fn action_actor(
    p: &nn::Path,
    config: &Config,
    img_size: usize,
    action_dim: usize,
) -> Result<PixelActor, TrainerError> {
    Ok(PixelActor::actions(
        &(p / "actor"),
        config,
        FrameSize::square(img_size as i64),
        action_dim as i64,
    )?)
}

/// The trained IDM of the run, frozen, for transitions of `data`.
pub fn frozen_idm(
    config: &Config,
    data: &Trajectories,
    run: &RunDir,
    device: Device,
) -> Result<(nn::VarStore, InverseModel), TrainerError> {
    let mut vs = nn::VarStore::new(device);
    let idm = InverseModel::new(&vs.root(), config, InputDims::of(data))?;
    run.load_weights(super::lam::CHECKPOINT, 0, &mut vs)?;
    vs.freeze();
    Ok((vs, idm))
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BcSummary {
    pub steps: usize,
    #[serde(with = "crate::run_folder::nan_as_null")]
    pub final_loss: f64,
}

/// What the actor regresses.
enum Target {
    /// The frozen IDM's latent action (the paper's latent BC).
    Latent(InverseModel),
    /// The transition's true action.
    TrueAction,
}

/// The actor's part in the training loop.
struct BcStage {
    vs: nn::VarStore,
    opt: AdamW,
    actor: PixelActor,
    target: Target,
    batches: EpochBatches,
    device: Device,
}

impl Learner for BcStage {
    fn parts(&self) -> Vec<(&nn::VarStore, &AdamW)> {
        vec![(&self.vs, &self.opt)]
    }

    fn parts_mut(&mut self) -> Vec<(&mut nn::VarStore, &mut AdamW)> {
        vec![(&mut self.vs, &mut self.opt)]
    }

    fn begin(&mut self, step: usize) {
        self.batches.begin(step);
    }

    fn step(&mut self, _: usize, lr: f64) -> Result<Option<Logged>, TrainerError> {
        let Some(batch) = self.batches.next_batch() else {
            return Ok(None);
        };
        let t = BatchTensors::new(&batch, self.device);
        let target = match &self.target {
            Target::Latent(idm) => tch::no_grad(|| idm.latent_actions(&t))?,
            Target::TrueAction => t.actions.shallow_clone(),
        };
        let loss = self
            .actor
            .forward(&t.stack)?
            .mse_loss(&target, tch::Reduction::Mean);
        self.opt.zero_grad();
        loss.backward();
        self.opt.step(lr);
        Ok(Some(vec![("bc_loss", loss.double_value(&[]))]))
    }
}

/// Latent BC: the actor imitates the frozen IDM's `z` on `data`.
pub fn train(
    config: &Config,
    data: Arc<Trajectories>,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<BcSummary, TrainerError> {
    tch::manual_seed(config.general.seed as i64 + 1);
    let (_idm_vs, idm) = frozen_idm(config, &data, run, device)?;
    let vs = nn::VarStore::new(device);
    let actor = actor(&vs.root(), config, data.img_size)?;
    let variant = Variant {
        name: CHECKPOINT,
        summary: "bc_summary.json",
        seed: 0xBC,
        vs,
        actor,
        target: Target::Latent(idm),
    };
    variant.fit(config, data, run, device, progress)
}

/// The success ladder's ceiling: BC from pixels on the true action of every
/// transition of `data`, with latent BC's net and `bc.*` keys, so only the
/// target differs. Needs no LAM.
pub fn train_on_actions(
    config: &Config,
    data: Arc<Trajectories>,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<BcSummary, TrainerError> {
    tch::manual_seed(config.general.seed as i64 + 1);
    let vs = nn::VarStore::new(device);
    let actor = action_actor(&vs.root(), config, data.img_size, data.action_dim)?;
    let variant = Variant {
        name: ACTIONS_CHECKPOINT,
        summary: "bc_actions_summary.json",
        seed: 0xBCA,
        vs,
        actor,
        target: Target::TrueAction,
    };
    variant.fit(config, data, run, device, progress)
}

/// One BC variant: its checkpoint, summary file, batch seed and nets.
struct Variant {
    name: &'static str,
    summary: &'static str,
    seed: u64,
    vs: nn::VarStore,
    actor: PixelActor,
    target: Target,
}

impl Variant {
    fn fit(
        self,
        config: &Config,
        data: Arc<Trajectories>,
        run: &RunDir,
        device: Device,
        progress: &dyn StageProgress,
    ) -> Result<BcSummary, TrainerError> {
        let bc = &config.bc;
        let batches = EpochBatches::new(
            data,
            config.general.frame_stack,
            bc.batch_size,
            config.general.seed ^ self.seed,
            bc.num_epochs,
        );
        let schedule = batches.schedule(self.name, bc.warmup_epochs, bc.learning_rate);
        let mut stage = BcStage {
            opt: AdamW::new(&self.vs, bc.weight_decay),
            vs: self.vs,
            actor: self.actor,
            target: self.target,
            batches,
            device,
        };
        let finished = train_loop::train(&schedule, &mut stage, run, progress)?;
        let summary = BcSummary {
            steps: finished.steps,
            final_loss: finished.last_loss,
        };
        run.write_json(self.summary, &summary)?;
        Ok(summary)
    }
}
