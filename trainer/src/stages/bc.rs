//! Stage 2: latent behaviour cloning. The actor learns to predict, from the
//! frame stack alone, the latent action the frozen IDM infers with the next
//! frame in view.

use std::sync::Arc;

use tch::{Device, nn};

use super::lam::{BatchTensors, InputDims, InverseModel};
use super::train_loop::{self, EpochBatches, Learner, Logged};
use super::{RunDir, StageProgress};
use crate::TrainerError;
use crate::config::Config;
use crate::data::Trajectories;
use crate::nets::{FrameSize, LatentActor};
use crate::optim::AdamW;

pub const CHECKPOINT: &str = "bc";

/// The actor of `config` for frames of `img_size`, under `p / "actor"`.
pub fn actor(p: &nn::Path, config: &Config, img_size: usize) -> Result<LatentActor, TrainerError> {
    Ok(LatentActor::new(
        &(p / "actor"),
        config,
        FrameSize::square(img_size as i64),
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

/// The actor's part in the training loop.
struct BcStage {
    vs: nn::VarStore,
    opt: AdamW,
    actor: LatentActor,
    idm: InverseModel,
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
        let target = tch::no_grad(|| self.idm.latent_actions(&t))?;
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

pub fn train(
    config: &Config,
    data: Arc<Trajectories>,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<BcSummary, TrainerError> {
    let bc = &config.bc;
    tch::manual_seed(config.general.seed as i64 + 1);
    let (_idm_vs, idm) = frozen_idm(config, &data, run, device)?;
    let vs = nn::VarStore::new(device);
    let actor = actor(&vs.root(), config, data.img_size)?;
    let batches = EpochBatches::new(
        data.clone(),
        config.general.frame_stack,
        bc.batch_size,
        config.general.seed ^ 0xBC,
        bc.num_epochs,
    );
    let schedule = batches.schedule(CHECKPOINT, bc.warmup_epochs, bc.learning_rate);
    let mut stage = BcStage {
        opt: AdamW::new(&vs, bc.weight_decay),
        vs,
        actor,
        idm,
        batches,
        device,
    };
    let finished = train_loop::train(&schedule, &mut stage, run, progress)?;
    let summary = BcSummary {
        steps: finished.steps,
        final_loss: finished.last_loss,
    };
    run.write_json("bc_summary.json", &summary)?;
    Ok(summary)
}
