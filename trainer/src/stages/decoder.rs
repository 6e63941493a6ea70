//! Stage 3: decoding latent actions into true actions, trained on the few
//! labelled trajectories (z from the frozen IDM, a from the labels), once
//! per labelled-trajectory count in `num_labeled_trajectories`.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, nn};

use super::bc::frozen_idm;
use super::lam::{BatchTensors, InverseModel};
use super::train_loop::{self, Learner, Logged, Schedule};
use super::{RunDir, StageProgress};
use crate::TrainerError;
use crate::config::Config;
use crate::data::Trajectories;
use crate::nets::ActionDecoder;
use crate::optim::AdamW;

/// Checkpoint name of the decoder trained on `n` labelled trajectories.
pub fn checkpoint_name(n: usize) -> String {
    format!("decoder-{n}")
}

pub fn decoder(
    p: &nn::Path,
    config: &Config,
    action_dim: usize,
) -> Result<ActionDecoder, TrainerError> {
    Ok(ActionDecoder::new(
        &(p / "decoder"),
        config,
        action_dim as i64,
    )?)
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct DecoderSummary {
    pub num_labeled_trajectories: usize,
    pub steps: usize,
    /// Action MSE on the labelled transitions at the end.
    #[serde(with = "crate::run_folder::nan_as_null")]
    pub final_mse: f64,
}

/// The decoder's part in the training loop: batches drawn at random from
/// the labelled transitions.
struct DecoderStage {
    vs: nn::VarStore,
    opt: AdamW,
    net: ActionDecoder,
    idm: InverseModel,
    labeled: Arc<Trajectories>,
    transitions: Vec<(u32, u32)>,
    /// The labelled-trajectory count.
    n: usize,
    seed: u64,
    batch_size: usize,
    frame_stack: usize,
    device: Device,
}

impl Learner for DecoderStage {
    fn parts(&self) -> Vec<(&nn::VarStore, &AdamW)> {
        vec![(&self.vs, &self.opt)]
    }

    fn parts_mut(&mut self) -> Vec<(&mut nn::VarStore, &mut AdamW)> {
        vec![(&mut self.vs, &mut self.opt)]
    }

    fn begin(&mut self, _: usize) {}

    fn step(&mut self, step: usize, lr: f64) -> Result<Option<Logged>, TrainerError> {
        // Batches are a pure function of (seed, n, step): resuming repeats them.
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ ((self.n as u64) << 32) ^ step as u64);
        let batch: Vec<(u32, u32)> = (0..self.batch_size)
            .map(|_| self.transitions[rng.random_range(0..self.transitions.len())])
            .collect();
        let t = BatchTensors::new(&self.labeled.batch(&batch, self.frame_stack), self.device);
        let z = tch::no_grad(|| self.idm.latent_actions(&t))?;
        let loss = self
            .net
            .forward(&z)?
            .mse_loss(&t.actions, tch::Reduction::Mean);
        self.opt.zero_grad();
        loss.backward();
        self.opt.step(lr);
        Ok(Some(vec![("decoder_mse", loss.double_value(&[]))]))
    }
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
    let (_idm_vs, idm) = frozen_idm(config, &labeled, run, device)?;
    let vs = nn::VarStore::new(device);
    let net = decoder(&vs.root(), config, labeled.action_dim)?;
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
    let name = checkpoint_name(n);
    let schedule = Schedule {
        name: name.clone(),
        label: format!("train-decoder ({n} labelled)"),
        total_steps: dc.total_updates,
        warmup_steps: 0,
        learning_rate: dc.learning_rate,
        log_every: 100,
    };
    let mut stage = DecoderStage {
        opt: AdamW::new(&vs, 0.0),
        vs,
        net,
        idm,
        labeled,
        transitions,
        n,
        seed: config.general.seed,
        batch_size: dc.batch_size,
        frame_stack: config.general.frame_stack,
        device,
    };
    let finished = train_loop::train(&schedule, &mut stage, run, progress)?;
    let summary = DecoderSummary {
        num_labeled_trajectories: n,
        steps: finished.steps,
        final_mse: finished.last_loss,
    };
    run.write_json(&format!("{name}_summary.json"), &summary)?;
    Ok(summary)
}
