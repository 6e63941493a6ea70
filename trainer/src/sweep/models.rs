//! `trainer sweep models`: the benchmark over a list of models on one
//! machine. For each model in turn: start `embed-server --model PATH` (or
//! use a server already running), wait until it is ready, sweep into
//! `OUT/<model-slug>/`, stop the server with SIGTERM; then compare them
//! all into `OUT`. Resumable: a model whose folder holds a plan with every
//! run finished is skipped without starting its server, and a partial one
//! goes on where it stopped (the per-model sweep skips finished runs).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::compare::{CompareOptions, Compared, compare};
use super::model::slug;
use super::plan::{PLAN_FILE, PlanOptions, plan};
use super::run::{RunTally, run};
use super::{SweepError, collect};
use crate::encode::{Client, RetryPolicy};
use crate::report::stats::Bootstrap;

/// One model of the list.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    /// Start `embed-server --model MODEL` (a folder or hub id) for it.
    Start { model: String, embedding_vlm: bool },
    /// An embed-server already serving it.
    Running { url: String, embedding_vlm: bool },
}

/// `trainer sweep models`' options.
#[derive(Debug, Clone)]
pub struct ModelsOptions {
    pub models: Vec<ModelSource>,
    /// The embed-server binary.
    pub embed_server: PathBuf,
    /// More arguments for every embed-server started (`--device cuda`).
    pub server_args: Vec<String>,
    /// How long a started server may take to become ready.
    pub ready_timeout: Duration,
    /// Every model's sweep; its servers, out, embedding_vlm and label are
    /// set per model, `out` is the parent of the model folders.
    pub sweep: PlanOptions,
    pub device: tch::Device,
    pub common_tasks: bool,
    pub bootstrap: Bootstrap,
}

/// What happened to one model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelDone {
    pub slug: String,
    pub dir: PathBuf,
    /// `None`: every run had finished before; nothing was started.
    pub tally: Option<RunTally>,
}

/// What `run_models` did.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelsRun {
    pub models: Vec<ModelDone>,
    pub compared: Compared,
}

/// An embed-server this process started, stopped (SIGTERM, then a kill if
/// it outlives its drain) when dropped, so an error or a panic leaves no
/// server behind.
struct StartedServer {
    child: Option<Child>,
    url: String,
    log: PathBuf,
}

/// How long a server gets after SIGTERM: its default drain plus margin.
const STOP_GRACE: Duration = Duration::from_secs(45);

impl StartedServer {
    /// Starts `binary --model MODEL --host 127.0.0.1 --port P ARGS` on a
    /// free port, its log in `log`, and waits until `/health/ready` says
    /// ready.
    fn start(
        binary: &Path,
        model: &str,
        args: &[String],
        log: &Path,
        timeout: Duration,
    ) -> Result<Self, SweepError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| SweepError::Io { path, source }
        };
        if let Some(parent) = log.parent() {
            std::fs::create_dir_all(parent).map_err(io(parent))?;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map_err(io(Path::new("127.0.0.1:0")))?
            .port();
        let log_file = File::create(log).map_err(io(log))?;
        let child = Command::new(binary)
            .args(["--model", model, "--host", "127.0.0.1", "--port"])
            .arg(port.to_string())
            .args(args)
            // The log is a file: no colour codes in it.
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log_file)
            .spawn()
            .map_err(|source| SweepError::Io {
                path: binary.to_path_buf(),
                source,
            })?;
        let mut server = Self {
            child: Some(child),
            url: format!("http://127.0.0.1:{port}"),
            log: log.to_path_buf(),
        };
        server.wait_ready(model, timeout)?;
        Ok(server)
    }

    fn wait_ready(&mut self, model: &str, timeout: Duration) -> Result<(), SweepError> {
        let http = reqwest::blocking::Client::builder()
            .timeout(Duration::from_secs(5))
            .build()
            .map_err(|e| SweepError::Options(format!("HTTP client: {e}")))?;
        let ready = format!("{}/health/ready", self.url);
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(child) = self.child.as_mut()
                && let Ok(Some(status)) = child.try_wait()
            {
                self.child = None;
                return Err(self.failed(model, &format!("exited ({status}) before it was ready")));
            }
            if http
                .get(&ready)
                .send()
                .is_ok_and(|r| r.status().is_success())
            {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(self.failed(model, &format!("was not ready within {timeout:?}")));
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// The error for a server that did not come up, with its log's end.
    fn failed(&self, model: &str, what: &str) -> SweepError {
        let log = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = log.lines().collect();
        let tail = lines[lines.len().saturating_sub(8)..].join("\n");
        SweepError::Options(format!(
            "embed-server for `{model}` {what}; its log ({}) ends:\n{tail}",
            self.log.display()
        ))
    }

    /// SIGTERM, then wait for it to drain and exit (killed after
    /// [`STOP_GRACE`]).
    fn stop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        if let Ok(pid) = libc::pid_t::try_from(child.id()) {
            // SAFETY: kill(2) on the pid of a child this process started
            // and has not reaped, so the pid is still its.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + STOP_GRACE;
        loop {
            match child.try_wait() {
                Ok(Some(status)) => {
                    tracing::info!(url = %self.url, %status, "embed-server stopped");
                    return;
                }
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(100));
                }
                _ => {
                    tracing::warn!(url = %self.url, "embed-server outlived SIGTERM; killed");
                    let _ = child.kill();
                    let _ = child.wait();
                    return;
                }
            }
        }
    }
}

impl Drop for StartedServer {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Whether `dir` holds a plan whose runs have all finished.
fn finished(dir: &Path) -> Result<bool, SweepError> {
    if !dir.join(PLAN_FILE).is_file() {
        return Ok(false);
    }
    let (_, _, found) = collect::read_rows(dir)?;
    Ok(found.missing == 0)
}

/// One model's whole sweep (plan, every run, collect) into `dir`.
fn sweep_one(
    options: &ModelsOptions,
    dir: &Path,
    server: &str,
    embedding_vlm: bool,
) -> Result<RunTally, SweepError> {
    let mut sweep = options.sweep.clone();
    sweep.servers = vec![server.to_string()];
    sweep.out = dir.to_path_buf();
    sweep.embedding_vlm = embedding_vlm;
    let planned = plan(&sweep)?;
    let indices: Vec<usize> = (0..planned.runs.len()).collect();
    let tally = run(dir, &indices, None, options.device)?;
    collect::collect(dir)?;
    Ok(tally)
}

/// Sweeps every model in `options.models` in turn into
/// `options.sweep.out/<slug>/`, then compares them into `options.sweep.out`.
pub fn run_models(options: &ModelsOptions) -> Result<ModelsRun, SweepError> {
    if options.models.is_empty() {
        return Err(SweepError::Options(
            "give at least one --model or --server".into(),
        ));
    }
    let out = &options.sweep.out;
    let total = options.models.len();
    let mut done: Vec<ModelDone> = Vec::new();
    for (i, source) in options.models.iter().enumerate() {
        let (slug, embedding_vlm) = match source {
            ModelSource::Start {
                model,
                embedding_vlm,
            } => (slug(model), *embedding_vlm),
            ModelSource::Running { url, embedding_vlm } => {
                let client = Client::new(std::slice::from_ref(url), RetryPolicy::default())
                    .map_err(crate::encode::EncodeError::from)?;
                let served = client.model().map_err(crate::encode::EncodeError::from)?;
                (slug(&served.name), *embedding_vlm)
            }
        };
        if done.iter().any(|d| d.slug == slug) {
            return Err(SweepError::Options(format!(
                "two models of the list would share the folder {}: each model is swept once",
                out.join(&slug).display()
            )));
        }
        let dir = out.join(&slug);
        let progress = format!("model {}/{total} {slug}", i + 1);
        if finished(&dir)? {
            tracing::info!(model = %slug, dir = %dir.display(), "{progress}: every run finished before; skipped");
            done.push(ModelDone {
                slug,
                dir,
                tally: None,
            });
            continue;
        }
        let tally = match source {
            ModelSource::Start { model, .. } => {
                tracing::info!(model = %model, "{progress}: starting embed-server");
                let mut server = StartedServer::start(
                    &options.embed_server,
                    model,
                    &options.server_args,
                    &dir.join("embed-server.log"),
                    options.ready_timeout,
                )?;
                tracing::info!(url = %server.url, "{progress}: sweeping");
                let tally = sweep_one(options, &dir, &server.url, embedding_vlm);
                server.stop();
                tally?
            }
            ModelSource::Running { url, .. } => {
                tracing::info!(url = %url, "{progress}: sweeping on a running server");
                sweep_one(options, &dir, url, embedding_vlm)?
            }
        };
        tracing::info!(model = %slug, trained = tally.trained, skipped = tally.skipped, "{progress}: done");
        done.push(ModelDone {
            slug,
            dir,
            tally: Some(tally),
        });
    }
    let compared = compare(&CompareOptions {
        sweeps: done.iter().map(|d| d.dir.clone()).collect(),
        out: out.clone(),
        common_tasks: options.common_tasks,
        bootstrap: options.bootstrap,
    })?;
    Ok(ModelsRun {
        models: done,
        compared,
    })
}
