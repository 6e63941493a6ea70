//! UniVLA's latent action stage (Bu et al. 2025): two LAMs in a row over
//! per-frame features (`lam.target = "embedding:KEY"`, DINOv2 in the
//! paper), each trained for half of `lam.num_epochs` so that the total
//! matches LAPO's, as the paper runs its baseline.
//!
//! 1. Task-irrelevant: IDM and FDM both see the task instruction's
//!    embedding (`lam.instruction`); checkpoint [`STAGE1_CHECKPOINT`], its
//!    summary in [`STAGE1_SUMMARY`].
//! 2. Task-centric: the first stage's IDM frozen; a new IDM (without the
//!    instruction) learns the latent that the FDM needs besides the frozen
//!    task-irrelevant one. It is the LAM's checkpoint ([`lam::CHECKPOINT`])
//!    and summary, so BC, the decoders and the report read it like any
//!    other method's.
//!
//! UniVLA's own code loads only the first stage's codebook and action
//! queries into the second (VQ latents); with continuous latents the
//! first stage's IDM is what fixes the task-irrelevant latent, so it is
//! frozen whole. Each stage resumes from its own checkpoint.

use std::sync::Arc;

use tch::{Device, nn};

use super::lam::{
    self, Epochs, InputDims, InverseModel, LamLearner, LatentActionModel, UnivlaStage,
};
use super::{RunDir, StageProgress};
use crate::TrainerError;
use crate::config::Config;
use crate::data::Trajectories;
use crate::run_folder::LamSummary;

/// The first stage's checkpoint and metrics name.
pub const STAGE1_CHECKPOINT: &str = "lam-stage1";
/// The first stage's summary (the LAM's summary is the second stage's).
pub const STAGE1_SUMMARY: &str = "lam_stage1_summary.json";

/// Seeds the second stage's nets and batch order apart from the first's.
const STAGE2_SEED: u64 = 0x2;

/// `lam.num_epochs` split into the two stages (the first gets half,
/// rounded down).
pub fn stage_epochs(num_epochs: usize) -> (usize, usize) {
    let first = num_epochs / 2;
    (first, num_epochs - first)
}

/// Trains both stages into `run`; returns (and writes) the second's summary.
pub fn train(
    config: &Config,
    data: Arc<Trajectories>,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<LamSummary, TrainerError> {
    let dims = InputDims::of(&data);
    let (first, second) = stage_epochs(config.lam.num_epochs);
    let seed = config.general.seed;

    tch::manual_seed(seed as i64);
    let mut learner = LamLearner::with_model(config, data.action_dim, device, |p| {
        LatentActionModel::univla(p, config, dims, UnivlaStage::TaskIrrelevant, None)
    })?;
    let epochs = Epochs {
        name: STAGE1_CHECKPOINT,
        count: first,
        seed,
    };
    let summary = lam::train_learner(&mut learner, &data, epochs, config, run, device, progress)?;
    run.write_json(STAGE1_SUMMARY, &summary)?;
    drop(learner);

    let frozen = frozen_stage1(config, dims, run, device)?;
    tch::manual_seed((seed ^ STAGE2_SEED) as i64);
    let mut learner = LamLearner::with_model(config, data.action_dim, device, |p| {
        LatentActionModel::univla(p, config, dims, UnivlaStage::TaskCentric, Some(frozen))
    })?;
    let epochs = Epochs {
        name: lam::CHECKPOINT,
        count: second,
        seed: seed ^ STAGE2_SEED,
    };
    let summary = lam::train_learner(&mut learner, &data, epochs, config, run, device, progress)?;
    run.write_json(crate::run_folder::LAM_SUMMARY, &summary)?;
    Ok(summary)
}

/// The first stage's trained IDM, frozen, in its own VarStore.
fn frozen_stage1(
    config: &Config,
    dims: InputDims,
    run: &RunDir,
    device: Device,
) -> Result<(nn::VarStore, InverseModel), TrainerError> {
    let mut vs = nn::VarStore::new(device);
    let idm = InverseModel::univla(&vs.root(), config, dims, UnivlaStage::TaskIrrelevant)?;
    run.load_weights(STAGE1_CHECKPOINT, 0, &mut vs)?;
    vs.freeze();
    Ok((vs, idm))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{FdmTarget, LamArchitecture};
    use crate::stages::Quiet;
    use crate::stages::lam::tests::{checkpoint_weights, same_weights, tiny_data};

    fn tiny_config() -> Config {
        let mut c = Config::preset(crate::config::Preset::Univla);
        c.general.frame_stack = 2;
        c.lam.latent_action_dim = 4;
        c.lam.idm_hidden_dim = 8;
        c.lam.idm_num_layers = 1;
        c.lam.idm_num_heads = 2;
        c.lam.fdm_hidden_dim = 8;
        c.lam.fdm_num_layers = 1;
        c.lam.fdm_num_heads = 2;
        c.lam.batch_size = 8;
        c.lam.num_epochs = 3;
        c.lam.target = FdmTarget::Embedding("features".into());
        c.lam.instruction = Some("instruction".into());
        c
    }

    /// [`tiny_data`] with 6-d features that follow the frame's content and
    /// a 3-d instruction.
    fn data() -> Trajectories {
        let mut data = tiny_data();
        let fl = 16 * 16 * 3;
        let features: Vec<f32> = data
            .frames
            .chunks(fl)
            .flat_map(|f| {
                let x = f.iter().step_by(3).position(|&v| v == 255).unwrap_or(0) as f32;
                [x / 16.0, 1.0 - x / 16.0, 0.5, (x / 4.0).sin(), 0.0, 1.0]
            })
            .collect();
        data.embeddings = Some((6, features));
        data.instruction = Some(vec![0.25, -0.5, 1.0].into());
        data
    }

    fn temp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("univla-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn epochs_are_split_in_half_first_rounded_down() {
        assert_eq!(stage_epochs(10), (5, 5));
        assert_eq!(stage_epochs(3), (1, 2));
        assert_eq!(stage_epochs(2), (1, 1));
    }

    #[test]
    fn both_stages_train_and_the_second_leaves_the_first_untouched() {
        let dir = temp("stages");
        let config = tiny_config();
        let run = RunDir::open(&dir, &config, false, 100, None).unwrap();
        let summary = train(&config, Arc::new(data()), &run, Device::Cpu, &Quiet).unwrap();
        // 36 transitions / batch 8 = 4 steps per epoch; 1 + 2 epochs.
        let first: LamSummary =
            serde_json::from_slice(&std::fs::read(dir.join(STAGE1_SUMMARY)).unwrap()).unwrap();
        assert_eq!((first.steps, summary.steps), (4, 8));
        assert!(summary.final_fdm_loss.is_finite() && summary.final_probe_mse.is_finite());
        assert!(dir.join(crate::run_folder::LAM_SUMMARY).is_file());
        let stage1 = checkpoint_weights(&dir, STAGE1_CHECKPOINT);
        assert!(stage1.iter().any(|(n, _)| n == "idm.instruction.weight"));
        let stage2 = checkpoint_weights(&dir, lam::CHECKPOINT);
        let names: Vec<&str> = stage2.iter().map(|(n, _)| n.as_str()).collect();
        assert!(
            names.contains(&"fdm.action1.weight") && !names.contains(&"idm.instruction.weight"),
            "the task-centric FDM decodes two latents, its IDM has no instruction: {names:?}"
        );

        // The frozen first stage: resuming both stages changes neither.
        let again = RunDir::open(&dir, &config, true, 100, None).unwrap();
        let resumed = train(&config, Arc::new(data()), &again, Device::Cpu, &Quiet).unwrap();
        assert_eq!(resumed.steps, 8);
        assert!(same_weights(
            &stage1,
            &checkpoint_weights(&dir, STAGE1_CHECKPOINT)
        ));
        assert!(same_weights(
            &stage2,
            &checkpoint_weights(&dir, lam::CHECKPOINT)
        ));

        // The later stages label transitions with the task-centric IDM,
        // which needs no instruction.
        let mut no_instruction = data();
        no_instruction.instruction = None;
        let (vs, idm) =
            crate::stages::bc::frozen_idm(&config, &no_instruction, &again, Device::Cpu).unwrap();
        assert!(
            vs.variables().values().all(|t| !t.requires_grad()),
            "frozen"
        );
        let batch = no_instruction.batch(&[(0, 0), (1, 3)], 2);
        let z = idm
            .latent_actions(&lam::BatchTensors::new(&batch, Device::Cpu))
            .unwrap();
        assert_eq!(z.size(), [2, 4]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_inputs_and_bad_configs_are_named() {
        let dir = temp("missing");
        let config = tiny_config();
        let run = RunDir::open(&dir, &config, false, 100, None).unwrap();
        let mut no_instruction = data();
        no_instruction.instruction = None;
        let err = train(&config, Arc::new(no_instruction), &run, Device::Cpu, &Quiet)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("instruction"), "{err}");
        let err = train(&config, Arc::new(tiny_data()), &run, Device::Cpu, &Quiet)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("features"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();

        let mut c = tiny_config();
        c.lam.num_epochs = 1;
        assert!(c.validate().unwrap_err().to_string().contains("at least 2"));
        let mut c = tiny_config();
        c.lam.target = FdmTarget::Next;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("embedding:KEY")
        );
        let mut c = tiny_config();
        c.lam.instruction = None;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("lam.instruction")
        );
        assert_eq!(tiny_config().lam.architecture, LamArchitecture::Univla);
    }
}
