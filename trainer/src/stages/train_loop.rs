//! The one training loop every stage plugs into: resume from the latest
//! checkpoint, the learning-rate schedule, progress, metrics lines,
//! checkpoints and the `--max-steps` stop. A stage says what its parts are
//! and what one step does ([`Learner`]); the loop does the rest the same
//! way for all, so resume equals an uninterrupted run for every stage.

use std::sync::Arc;

use tch::nn;

use super::{RunDir, StageProgress, StageState};
use crate::TrainerError;
use crate::data::{Batch, Prefetcher, Trajectories};
use crate::optim::{AdamW, learning_rate};

/// How a stage's loop runs.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// The checkpoint's and metrics lines' name.
    pub name: String,
    /// What the progress bar says.
    pub label: String,
    pub total_steps: usize,
    pub warmup_steps: usize,
    /// Peak learning rate of the warm-up/decay schedule.
    pub learning_rate: f64,
    /// Steps between metrics lines (the last step is always logged).
    pub log_every: usize,
}

/// Values one step logs, the training loss first.
pub type Logged = Vec<(&'static str, f64)>;

/// What the loop drives.
pub trait Learner {
    /// The (weights, optimiser) pairs a checkpoint holds, in a fixed order.
    fn parts(&self) -> Vec<(&nn::VarStore, &AdamW)>;
    fn parts_mut(&mut self) -> Vec<(&mut nn::VarStore, &mut AdamW)>;
    /// Called once the loop knows its first step (after resuming), before
    /// any [`Learner::step`]: where batch streams start.
    fn begin(&mut self, step: usize);
    /// One update at learning rate `lr` (the loop's step `step`, 0-based);
    /// `None` when the data ran out.
    fn step(&mut self, step: usize, lr: f64) -> Result<Option<Logged>, TrainerError>;
}

/// Where the loop stopped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Finished {
    pub steps: usize,
    /// The loss of the last step (also of a resumed run that had nothing
    /// left to do); NaN when unknown.
    pub last_loss: f64,
}

/// Runs `learner` to `schedule.total_steps` (or the `--max-steps` budget)
/// in `run`.
pub fn train(
    schedule: &Schedule,
    learner: &mut dyn Learner,
    run: &RunDir,
    progress: &dyn StageProgress,
) -> Result<Finished, TrainerError> {
    let resumed = run.resume_step(&schedule.name, &mut learner.parts_mut())?;
    let total = schedule.total_steps;
    let mut step = resumed.step;
    learner.begin(step);
    progress.start(&schedule.label, total, step);
    let mut last_loss = resumed.state.last_loss();
    while step < total && !run.should_stop(step) {
        let lr = learning_rate(schedule.learning_rate, step, schedule.warmup_steps, total);
        let Some(mut values) = learner.step(step, lr)? else {
            break;
        };
        step += 1;
        last_loss = values.first().map_or(f64::NAN, |v| v.1);
        progress.step(step, &values);
        if step.is_multiple_of(schedule.log_every.max(1)) || step == total {
            values.push(("lr", lr));
            run.log_metrics(&schedule.name, step, &values)?;
        }
        if run.checkpoint_due(step) || step == total {
            run.save_checkpoint(
                &schedule.name,
                step,
                &learner.parts(),
                &StageState::new(last_loss),
            )?;
        }
    }
    progress.finish();
    Ok(Finished {
        steps: step,
        last_loss,
    })
}

/// Batches of a stage that goes over its data in shuffled epochs; started
/// at any step, it yields what an uninterrupted run would from there.
pub struct EpochBatches {
    data: Arc<Trajectories>,
    frame_stack: usize,
    batch_size: usize,
    seed: u64,
    num_epochs: usize,
    prefetch: Option<Prefetcher>,
}

impl EpochBatches {
    pub fn new(
        data: Arc<Trajectories>,
        frame_stack: usize,
        batch_size: usize,
        seed: u64,
        num_epochs: usize,
    ) -> Self {
        Self {
            data,
            frame_stack,
            batch_size,
            seed,
            num_epochs,
            prefetch: None,
        }
    }

    pub fn steps_per_epoch(&self) -> usize {
        (self.data.num_transitions() / self.batch_size.max(1)).max(1)
    }

    pub fn total_steps(&self) -> usize {
        self.steps_per_epoch() * self.num_epochs
    }

    /// A stage's schedule over these epochs, logging every step.
    pub fn schedule(&self, name: &str, warmup_epochs: usize, learning_rate: f64) -> Schedule {
        Schedule {
            name: name.to_string(),
            label: format!("train-{name}"),
            total_steps: self.total_steps(),
            warmup_steps: self.steps_per_epoch() * warmup_epochs,
            learning_rate,
            log_every: 1,
        }
    }

    /// Starts the prefetch thread at `step`.
    pub fn begin(&mut self, step: usize) {
        let per_epoch = self.steps_per_epoch();
        let prefetch = Prefetcher::start(
            self.data.clone(),
            self.frame_stack,
            self.batch_size,
            self.seed,
            step / per_epoch,
            self.num_epochs,
            4,
        );
        for _ in 0..step % per_epoch {
            prefetch.next_batch();
        }
        self.prefetch = Some(prefetch);
    }

    /// The next batch; `None` when the epochs are done (or before `begin`).
    pub fn next_batch(&self) -> Option<Batch> {
        self.prefetch.as_ref()?.next_batch()
    }
}
