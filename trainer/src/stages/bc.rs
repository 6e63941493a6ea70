//! Stage 2: latent behaviour cloning. The actor learns to predict, from the
//! frame stack alone, the latent action the frozen IDM infers with the next
//! frame in view.

use std::sync::Arc;

use tch::{Device, nn};

use super::lam::{BatchTensors, InverseModel};
use super::{RunDir, StageProgress, StageState};
use crate::TrainerError;
use crate::config::Config;
use crate::data::{Prefetcher, Trajectories};
use crate::nets::{ActorConfig, FrameSize, LatentActor};
use crate::optim::{AdamW, learning_rate};

pub const CHECKPOINT: &str = "bc";

/// The actor of `config` for frames of `img_size`, under `p / "actor"`.
pub fn actor(p: &nn::Path, config: &Config, img_size: usize) -> Result<LatentActor, TrainerError> {
    let cfg = ActorConfig {
        frame_stack: config.general.frame_stack as i64,
        latent_action_dim: config.lam.latent_action_dim,
        encoder_scale: config.bc.encoder_scale,
        encoder_num_res_blocks: config.bc.encoder_num_res_blocks,
        encoder_channels: config.bc.encoder_channels.clone(),
    };
    Ok(LatentActor::new(
        &(p / "actor"),
        &cfg,
        FrameSize::square(img_size as i64),
    )?)
}

/// The trained IDM of the run, frozen.
pub fn frozen_idm(
    config: &Config,
    img_size: usize,
    run: &RunDir,
    device: Device,
) -> Result<(nn::VarStore, InverseModel), TrainerError> {
    let mut vs = nn::VarStore::new(device);
    let idm = InverseModel::new(&vs.root(), config, img_size)?;
    run.load_weights(super::lam::CHECKPOINT, 0, &mut vs)?;
    vs.freeze();
    Ok((vs, idm))
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BcSummary {
    pub steps: usize,
    pub final_loss: f64,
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
    let (_idm_vs, idm) = frozen_idm(config, data.img_size, run, device)?;
    let mut vs = nn::VarStore::new(device);
    let actor = actor(&vs.root(), config, data.img_size)?;
    let mut opt = AdamW::new(&vs, bc.weight_decay);
    let per_epoch = (data.num_transitions() / bc.batch_size.max(1)).max(1);
    let total = per_epoch * bc.num_epochs;
    let warmup = per_epoch * bc.warmup_epochs;
    let resumed = run.resume_step(CHECKPOINT, &mut [(&mut vs, &mut opt)])?;
    let mut step = resumed.step;
    let prefetch = Prefetcher::start(
        data.clone(),
        config.general.frame_stack,
        bc.batch_size,
        config.general.seed ^ 0xBC,
        step / per_epoch,
        bc.num_epochs,
        4,
    );
    for _ in 0..step % per_epoch {
        prefetch.next_batch();
    }
    progress.start("train-bc", total, step);
    // A resumed run that is already done trains nothing and reports the
    // loss its last step had.
    let mut last_loss = resumed.state.last_loss();
    while step < total && !run.should_stop(step) {
        let Some(batch) = prefetch.next_batch() else {
            break;
        };
        let t = BatchTensors::new(&batch, device);
        let target = tch::no_grad(|| idm.latent_actions(&t))?;
        let loss = actor
            .forward(&t.stack)?
            .mse_loss(&target, tch::Reduction::Mean);
        opt.zero_grad();
        loss.backward();
        let lr = learning_rate(bc.learning_rate, step, warmup, total);
        opt.step(lr);
        step += 1;
        last_loss = loss.double_value(&[]);
        progress.step(step, last_loss, f64::NAN);
        run.log_metrics(CHECKPOINT, step, &[("bc_loss", last_loss), ("lr", lr)])?;
        if run.checkpoint_due(step) || step == total {
            run.save_checkpoint(
                CHECKPOINT,
                step,
                &[(&vs, &opt)],
                &StageState::new(last_loss),
            )?;
        }
    }
    progress.finish();
    let summary = BcSummary {
        steps: step,
        final_loss: last_loss,
    };
    run.write_json("bc_summary.json", &summary)?;
    Ok(summary)
}
