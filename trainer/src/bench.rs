//! `trainer bench-lam`: times full LAM training steps — the same
//! [`LamLearner::step`] `train-lam` runs, with the batch upload before it —
//! on synthetic uint8 frames. `benches/lam_step_bench.py` times an
//! equivalent PyTorch model in the same run and reports the ratio; timings
//! are reported, never asserted (they depend on the machine and its load).

use std::time::Instant;

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::Device;

use crate::TrainerError;
use crate::config::{Config, FdmTarget, Lam, LamArchitecture};
use crate::data::Batch;
use crate::stages::StageProgress;
use crate::stages::lam::{BatchTensors, InputDims, LamLearner, ParameterCounts};

/// MetaWorld's action size (the probe's output).
const ACTION_DIM: usize = 4;

/// How long to run.
#[derive(Debug, Clone, Copy)]
pub struct BenchOptions {
    /// Side of the square frames, in pixels.
    pub img_size: usize,
    /// Untimed steps first (allocator and kernel caches warm up).
    pub warmup: usize,
    /// Timed steps.
    pub steps: usize,
}

/// The model a benchmark timed: what the PyTorch side must rebuild, as
/// the run's config names it (the `lam` keys) plus what they leave out.
#[derive(Debug, Clone, Serialize)]
pub struct BenchModel {
    #[serde(flatten)]
    pub lam: Lam,
    pub frame_stack: usize,
    pub img_size: usize,
    pub action_dim: usize,
    pub probe_learning_rate: f64,
}

/// What `bench-lam` prints and writes.
#[derive(Debug, Clone, Serialize)]
pub struct LamBench {
    pub side: &'static str,
    pub device: String,
    /// libtorch's intra-op threads.
    pub threads: i32,
    pub model: BenchModel,
    pub parameters: ParameterCounts,
    pub warmup: usize,
    pub steps: usize,
    /// Wall time of each timed step, in milliseconds.
    pub step_ms: Vec<f64>,
    pub median_ms: f64,
    pub mean_ms: f64,
    pub final_fdm_loss: f64,
}

/// Median of a non-empty slice (NaN for an empty one).
pub fn median(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    if n == 0 {
        f64::NAN
    } else if n.is_multiple_of(2) {
        (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0
    } else {
        sorted[n / 2]
    }
}

/// A batch of uniformly random frames and actions, drawn from `seed`.
fn synthetic_batch(config: &Config, img_size: usize, seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (size, k) = (config.lam.batch_size, config.general.frame_stack);
    let frame = img_size * img_size * 3;
    let mut bytes = |n: usize| {
        let mut v = vec![0u8; n];
        rng.fill_bytes(&mut v);
        v
    };
    let frames = bytes(size * (k + 1) * frame);
    let clean_next = bytes(size * frame);
    let actions = (0..size * ACTION_DIM)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    Batch {
        size,
        frame_stack: k,
        img_size,
        frames,
        clean_next,
        embeddings: None,
        instruction: None,
        actions,
        action_dim: ACTION_DIM,
    }
}

/// Builds the LAM of `config` (ResNet, pixel target) and times
/// `options.steps` training steps after `options.warmup` untimed ones.
pub fn bench_lam(
    config: &Config,
    device: Device,
    options: BenchOptions,
    progress: &dyn StageProgress,
) -> Result<LamBench, TrainerError> {
    let lam = &config.lam;
    if lam.architecture != LamArchitecture::Resnet || matches!(lam.target, FdmTarget::Embedding(_))
    {
        return Err(TrainerError::Config(
            "bench-lam times the ResNet LAM with a pixel target (lam.architecture = resnet, lam.target = next or twin)".into(),
        ));
    }
    if options.steps == 0 || lam.batch_size == 0 {
        return Err(TrainerError::Config(
            "bench-lam needs --steps and lam.batch_size of at least 1".into(),
        ));
    }
    let mut learner = LamLearner::new(
        config,
        InputDims::pixels(options.img_size),
        ACTION_DIM,
        device,
    )?;
    let parameters = learner.parameter_counts();
    tracing::info!(
        idm = parameters.idm,
        fdm = parameters.fdm,
        probe = parameters.probe,
        threads = tch::get_num_threads(),
        ?device,
        "bench-lam: built the LAM"
    );
    let batch = synthetic_batch(config, options.img_size, config.general.seed);
    let total = options.warmup + options.steps;
    progress.start("bench-lam", total, 0);
    let mut step_ms = Vec::with_capacity(options.steps);
    let mut final_fdm_loss = f64::NAN;
    for i in 0..total {
        let start = Instant::now();
        let t = BatchTensors::new(&batch, device);
        let losses = learner.step(&t, lam.learning_rate)?;
        let ms = start.elapsed().as_secs_f64() * 1e3;
        if i >= options.warmup {
            step_ms.push(ms);
        }
        final_fdm_loss = losses.fdm_loss;
        progress.step(
            i + 1,
            &[
                ("fdm_loss", losses.fdm_loss),
                ("probe_mse", losses.probe_mse),
            ],
        );
    }
    progress.finish();
    let median_ms = median(&step_ms);
    let mean_ms = step_ms.iter().sum::<f64>() / step_ms.len() as f64;
    tracing::info!(
        median_ms,
        mean_ms,
        steps = options.steps,
        "bench-lam: ms/step"
    );
    Ok(LamBench {
        side: "tch",
        device: format!("{device:?}"),
        threads: tch::get_num_threads(),
        model: BenchModel {
            lam: lam.clone(),
            frame_stack: config.general.frame_stack,
            img_size: options.img_size,
            action_dim: ACTION_DIM,
            probe_learning_rate: config.general.probe_learning_rate,
        },
        parameters,
        warmup: options.warmup,
        steps: options.steps,
        step_ms,
        median_ms,
        mean_ms,
        final_fdm_loss,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
    }
}
