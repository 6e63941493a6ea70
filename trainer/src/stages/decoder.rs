//! Stage 3: decoding latent actions into true actions, trained on the few
//! labelled trajectories (z from the frozen IDM, a from the labels), once
//! per labelled-trajectory count in `num_labeled_trajectories`.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, nn};

use super::bc::frozen_idm;
use super::lam::BatchTensors;
use super::{RunDir, StageProgress, StageState};
use crate::TrainerError;
use crate::config::Config;
use crate::data::Trajectories;
use crate::nets::{ActionDecoder, ActionDecoderConfig};
use crate::optim::{AdamW, learning_rate};

/// Checkpoint name of the decoder trained on `n` labelled trajectories.
pub fn checkpoint_name(n: usize) -> String {
    format!("decoder-{n}")
}

pub fn decoder(
    p: &nn::Path,
    config: &Config,
    action_dim: usize,
) -> Result<ActionDecoder, TrainerError> {
    let cfg = ActionDecoderConfig {
        latent_action_dim: config.lam.latent_action_dim,
        hidden_dim: config.decoder.hidden_dim,
    };
    Ok(ActionDecoder::new(
        &(p / "decoder"),
        &cfg,
        action_dim as i64,
    )?)
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct DecoderSummary {
    pub num_labeled_trajectories: usize,
    pub steps: usize,
    /// Action MSE on the labelled transitions at the end.
    pub final_mse: f64,
}

/// Trains the decoder on the first `n` trajectories of `labeled`.
pub fn train(
    config: &Config,
    labeled: Arc<Trajectories>,
    n: usize,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<DecoderSummary, TrainerError> {
    let dc = &config.decoder;
    tch::manual_seed(config.general.seed as i64 + 2 + n as i64);
    let (_idm_vs, idm) = frozen_idm(config, labeled.img_size, run, device)?;
    let mut vs = nn::VarStore::new(device);
    let net = decoder(&vs.root(), config, labeled.action_dim)?;
    let mut opt = AdamW::new(&vs, 0.0);
    let name = checkpoint_name(n);
    let resumed = run.resume_step(&name, &mut [(&mut vs, &mut opt)])?;
    let mut step = resumed.step;
    let transitions: Vec<(u32, u32)> = labeled
        .transitions()
        .into_iter()
        .filter(|(e, _)| (*e as usize) < n)
        .collect();
    if transitions.is_empty() {
        return Err(TrainerError::Config(format!(
            "no labelled transitions for num_labeled_trajectories = {n}"
        )));
    }
    let total = dc.total_updates;
    progress.start(&format!("train-decoder ({n} labelled)"), total, step);
    // A resumed run that is already done trains nothing and reports the
    // loss its last step had.
    let mut last = resumed.state.last_loss();
    while step < total && !run.should_stop(step) {
        // Batches are a pure function of (seed, n, step): resuming repeats them.
        let mut rng =
            ChaCha8Rng::seed_from_u64(config.general.seed ^ ((n as u64) << 32) ^ step as u64);
        let batch: Vec<(u32, u32)> = (0..dc.batch_size)
            .map(|_| transitions[rng.random_range(0..transitions.len())])
            .collect();
        let t = BatchTensors::new(&labeled.batch(&batch, config.general.frame_stack), device);
        let z = tch::no_grad(|| idm.latent_actions(&t))?;
        let loss = net.forward(&z)?.mse_loss(&t.actions, tch::Reduction::Mean);
        opt.zero_grad();
        loss.backward();
        let lr = learning_rate(dc.learning_rate, step, 0, total);
        opt.step(lr);
        step += 1;
        last = loss.double_value(&[]);
        progress.step(step, last, f64::NAN);
        if step.is_multiple_of(100) || step == total {
            run.log_metrics(&name, step, &[("decoder_mse", last), ("lr", lr)])?;
        }
        if run.checkpoint_due(step) || step == total {
            run.save_checkpoint(&name, step, &[(&vs, &opt)], &StageState::new(last))?;
        }
    }
    progress.finish();
    let summary = DecoderSummary {
        num_labeled_trajectories: n,
        steps: step,
        final_mse: last,
    };
    run.write_json(&format!("{name}_summary.json"), &summary)?;
    Ok(summary)
}
