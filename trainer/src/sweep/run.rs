//! `trainer sweep run`: does planned runs by index. A run whose folder has
//! its `lam_summary.json` is done and skipped; a partial one resumes from
//! its checkpoint. Processes may run any indices at once (a Slurm array, a
//! Kubernetes indexed Job, two shells): file locks keep one writer per
//! dataset (encoding writes into it; loading waits) and one trainer per run
//! folder.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use promptlam_env::dataset::Split;

use super::SweepError;
use super::plan::{self, PlannedRun};
use crate::encode::{self, Client, RetryPolicy};
use crate::run_folder;
use crate::run_folder::LamSummary;
use crate::stages::{self, Quiet, RunDir};

/// What `run` did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RunTally {
    pub runs: usize,
    pub trained: usize,
    /// Finished before.
    pub skipped: usize,
    /// Encode calls that embedded at least one trajectory.
    pub encode_passes: usize,
}

/// An advisory lock on `PATH.lock`, released when dropped.
struct Lock(File);

impl Lock {
    fn take(path: &Path, exclusive: bool) -> Result<Self, SweepError> {
        let mut name = path.as_os_str().to_owned();
        name.push(".lock");
        let lock_path = std::path::PathBuf::from(name);
        let io_err = |source| SweepError::Io {
            path: lock_path.clone(),
            source,
        };
        let file = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(io_err)?;
        if exclusive {
            file.lock().map_err(io_err)?;
        } else {
            file.lock_shared().map_err(io_err)?;
        }
        Ok(Self(file))
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let _ = self.0.unlock();
    }
}

/// Does the runs `indices` of the plan in `out`, in that order, encoding on
/// `servers` (default: the plan's).
pub fn run(
    out: &Path,
    indices: &[usize],
    servers: Option<&[String]>,
    device: tch::Device,
) -> Result<RunTally, SweepError> {
    let plan = plan::read(out)?;
    if let Some(&bad) = indices.iter().find(|&&i| i >= plan.runs.len()) {
        return Err(SweepError::Options(format!(
            "index {bad} is past the plan's {} runs (0..{})",
            plan.runs.len(),
            plan.runs.len()
        )));
    }
    let servers = servers.unwrap_or(&plan.header.servers);
    // Made on the first run that has to encode: finished sweeps need no server.
    let mut client: Option<Client> = None;
    let bar = indicatif::ProgressBar::new(indices.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "sweep [{bar:30}] {pos}/{len} runs eta {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let mut tally = RunTally {
        runs: indices.len(),
        ..RunTally::default()
    };
    for &index in indices {
        let planned = &plan.runs[index];
        bar.set_message(format!("{} {}", planned.task, planned.run_dir.display()));
        let dir = out.join(&planned.run_dir);
        std::fs::create_dir_all(&dir).map_err(|source| SweepError::Io {
            path: dir.clone(),
            source,
        })?;
        let _busy = Lock::take(&dir, true)?;
        let summary_path = dir.join(run_folder::LAM_SUMMARY);
        let summary = match run_folder::read_lam_summary(&summary_path)? {
            Some(summary) => {
                tally.skipped += 1;
                summary
            }
            None => {
                if let Some(needed) = &planned.encode {
                    if client.is_none() {
                        client = Some(
                            Client::new(servers, RetryPolicy::default())
                                .map_err(encode::EncodeError::from)?,
                        );
                    }
                    if let Some(client) = &client
                        && encode_missing(planned, needed, client)?
                    {
                        tally.encode_passes += 1;
                    }
                }
                let summary = train(planned, &dir, device)?;
                tally.trained += 1;
                summary
            }
        };
        tracing::info!(index, task = %planned.task, run = %planned.run_dir.display(), probe_mse = summary.final_probe_mse, "run done");
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(tally)
}

/// Stores the embeddings `planned` trains on if its dataset lacks them;
/// whether anything was encoded.
fn encode_missing(
    planned: &PlannedRun,
    needed: &plan::PlannedEncode,
    client: &Client,
) -> Result<bool, SweepError> {
    let _writer = Lock::take(&planned.dataset, true)?;
    let options = needed.options(planned.limit_trajectories);
    let task = planned.task.parse()?;
    let encode_plan = encode::plan(client, &options, task)?;
    if !encode_plan.keys.iter().any(|k| k.key == needed.key) {
        return Err(SweepError::Options(format!(
            "run {} was planned on embeddings `{}`, but the server now gives `{}`: \
             plan the sweep again for this model",
            planned.index,
            needed.key,
            encode_plan.key_names().join("`, `")
        )));
    }
    let summary =
        encode::encode(&planned.dataset, client, &encode_plan, &options).map_err(|source| {
            crate::pipeline::PipelineError::Encoding {
                path: planned.dataset.clone(),
                source,
            }
        })?;
    tracing::info!(keys = ?summary.keys, encoded = summary.trajectories_encoded, skipped = summary.trajectories_skipped, seconds = summary.seconds, "encoded");
    Ok(summary.trajectories_encoded > 0)
}

fn train(planned: &PlannedRun, dir: &Path, device: tch::Device) -> Result<LamSummary, SweepError> {
    let data = {
        let _reader = Lock::take(&planned.dataset, false)?;
        crate::pipeline::load_for(
            &planned.config,
            &planned.dataset,
            Split::Unlabeled,
            Some(planned.limit_trajectories),
        )?
    };
    let run_dir = RunDir::open(dir, &planned.config, true, planned.checkpoint_every, None)?;
    stages::train_lam(&planned.config, Arc::new(data), &run_dir, device, &Quiet).map_err(|source| {
        crate::pipeline::PipelineError::Stage {
            stage: "train-lam",
            dir: dir.to_path_buf(),
            source,
        }
        .into()
    })
}

/// `--index` values: `N`, `A..B` (B excluded) or a comma-separated list
/// of them, e.g. `0,2,4` or `0..100`.
pub fn parse_indices(text: &str) -> Result<Vec<usize>, SweepError> {
    let bad = |part: &str| {
        SweepError::Options(format!(
            "--index `{part}`: expected N, A..B or a comma-separated list of them"
        ))
    };
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim) {
        match part.split_once("..") {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (
                    a.trim().parse().map_err(|_| bad(part))?,
                    b.trim().parse().map_err(|_| bad(part))?,
                );
                out.extend(a..b);
            }
            None => out.push(part.parse().map_err(|_| bad(part))?),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Duration;

    /// Whether a second taker of `second` (exclusive or shared) gets the lock
    /// while `first` is held: it must wait exactly when one of them is
    /// exclusive, and get it once the first is dropped.
    fn waits(first: bool, second: bool) -> bool {
        let dir = std::env::temp_dir().join(format!(
            "promptlam-lock-{}-{first}-{second}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let dataset = dir.join("data.h5");
        let held = Lock::take(&dataset, first).unwrap();
        let got = Arc::new(AtomicBool::new(false));
        let taker = {
            let (dataset, got) = (dataset.clone(), got.clone());
            std::thread::spawn(move || {
                let _lock = Lock::take(&dataset, second).unwrap();
                got.store(true, Ordering::SeqCst);
            })
        };
        std::thread::sleep(Duration::from_millis(300));
        let waited = !got.load(Ordering::SeqCst);
        drop(held);
        taker.join().unwrap();
        assert!(got.load(Ordering::SeqCst), "the lock was never handed over");
        std::fs::remove_dir_all(&dir).unwrap();
        waited
    }

    #[test]
    fn one_writer_or_many_readers_hold_a_dataset() {
        assert!(waits(true, true), "two writers at once");
        assert!(waits(true, false), "a reader during a write");
        assert!(waits(false, true), "a write during a read");
        assert!(!waits(false, false), "readers shut each other out");
    }

    #[test]
    fn indices_are_numbers_ranges_and_lists() {
        assert_eq!(parse_indices("3").unwrap(), [3]);
        assert_eq!(parse_indices("0..3, 7").unwrap(), [0, 1, 2, 7]);
        assert_eq!(parse_indices("5..5").unwrap(), Vec::<usize>::new());
        for bad in ["", "a", "1..", "-1", "1..x"] {
            let err = parse_indices(bad).unwrap_err().to_string();
            assert!(err.contains("--index"), "{bad}: {err}");
        }
    }

    #[test]
    fn an_index_past_the_plan_is_refused() {
        let out = std::env::temp_dir().join(format!("sweep-run-index-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        plan::write(&out, &plan::tests::two_task_plan()).unwrap();
        let err = run(&out, &[1, 4], None, tch::Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(err.contains("index 4") && err.contains("4 runs"), "{err}");
        std::fs::remove_dir_all(&out).unwrap();
    }
}
