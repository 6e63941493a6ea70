//! `embed-server`: serve promptable embeddings over HTTP.

use std::net::SocketAddr;
use std::time::Duration;

use std::sync::Arc;

use anyhow::Context;
use candle_core::{DType, Device};
use clap::Parser;
use embed_server::metrics::Metrics;
use embed_server::queue::BatchLimits;
use embed_server::serve::{Drained, ServeOptions, serve};
use embed_server::service::{EmbeddingService, ServiceLimits};
use embed_server::{ServerState, http};
use tokio::net::TcpListener;

#[derive(Parser)]
#[command(
    version,
    about = "Batched promptable embeddings from a vision-language model"
)]
struct Args {
    /// Address to bind; localhost unless told otherwise.
    #[arg(long, env = "EMBED_SERVER_HOST", default_value = "127.0.0.1")]
    host: std::net::IpAddr,
    /// Port to bind; 0 picks a free one (the log line says which).
    #[arg(long, env = "EMBED_SERVER_PORT", default_value_t = 8080)]
    port: u16,
    /// Seconds in-flight requests get to finish after SIGTERM/SIGINT.
    #[arg(long, env = "EMBED_SERVER_DRAIN_SECS", default_value_t = 30)]
    drain_secs: u64,
    /// A hub id (`org/name`, fetched through the Hugging Face cache: HF_HOME,
    /// HF_HUB_OFFLINE) or a local folder in the transformers layout
    /// (config.json, safetensors, preprocessor and tokenizer configs).
    /// Without it only the health and info routes answer.
    #[arg(long, env = "EMBED_SERVER_MODEL")]
    model: Option<String>,
    /// Hub revision (branch, tag or commit) of a hub `--model`.
    #[arg(long, env = "EMBED_SERVER_REVISION")]
    revision: Option<String>,
    /// f32, f16 or bf16.
    #[arg(long, env = "EMBED_SERVER_DTYPE", default_value = "f32")]
    dtype: String,
    /// cpu or cuda (needs a build with `--features cuda`).
    #[arg(long, env = "EMBED_SERVER_DEVICE", default_value = "cpu")]
    device: String,
    /// With a key, every route but health and metrics needs
    /// `Authorization: Bearer KEY`.
    #[arg(long, env = "EMBED_SERVER_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Print the OpenAPI document and exit.
    #[arg(long)]
    openapi: bool,
    /// Items per batch on the model.
    #[arg(long, env = "EMBED_SERVER_MAX_BATCH_SIZE", default_value_t = 32)]
    max_batch_size: usize,
    /// Items queued or running at once; beyond it requests get 429.
    #[arg(long, env = "EMBED_SERVER_MAX_QUEUED_ITEMS", default_value_t = 512)]
    max_queued_items: usize,
    /// Working memory one batch may use beyond the weights (bytes, or with
    /// a K/M/G/T suffix): a batch takes items while their estimated
    /// activations (items x the largest item's) fit, and an item that alone
    /// needs more gets 413. Default: half the memory available (MemAvailable
    /// or the cgroup's limit, the smaller) once the model is loaded.
    #[arg(long, env = "EMBED_SERVER_MAX_BATCH_MEMORY", value_parser = embed_server::memory::parse_bytes)]
    max_batch_memory: Option<usize>,
    /// Side in pixels of the square grey image the start-up warm-up runs:
    /// the size clients send (128-px frames), not the processor's largest,
    /// which for Qwen-VL's released max_pixels would be a 3584-px image.
    #[arg(long, env = "EMBED_SERVER_WARMUP_IMAGE_SIZE", default_value_t = 128)]
    warmup_image_size: u32,
    /// Seconds a request may take before it gets 504.
    #[arg(long, env = "EMBED_SERVER_REQUEST_TIMEOUT_SECS", default_value_t = 60)]
    request_timeout_secs: u64,
    /// Seconds a client has to send its request head, and again its body
    /// (then 408); idle and half-sent connections close at shutdown.
    #[arg(long, env = "EMBED_SERVER_CLIENT_TIMEOUT_SECS", default_value_t = 30)]
    client_timeout_secs: u64,
    /// Largest `max_new_tokens` a request may ask for (`source=generated`
    /// holds the inference thread while it answers).
    #[arg(long, env = "EMBED_SERVER_MAX_NEW_TOKENS_LIMIT", default_value_t = embed_server::service::DEFAULT_MAX_NEW_TOKENS_LIMIT)]
    max_new_tokens_limit: usize,
}

fn device(name: &str) -> anyhow::Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        // A CUDA build starts only where libcuda.so.1 (the driver's) loads;
        // with the driver but no usable GPU, the driver says why here.
        "cuda" if candle_core::utils::cuda_is_available() => Device::new_cuda(0).map_err(|e| {
            anyhow::anyhow!(
                "--device cuda: no usable NVIDIA GPU or driver on this machine ({e}); check `nvidia-smi`, or use --device cpu"
            )
        }),
        "cuda" => anyhow::bail!(
            "--device cuda: this build has no CUDA backend; build one with `make build-cuda` (README: GPU builds)"
        ),
        other => anyhow::bail!("--device {other}: expected cpu or cuda"),
    }
}

/// Loads the model, warms it up at the largest batch, and starts the service.
fn start_service(
    args: &Args,
    metrics: Arc<Metrics>,
) -> anyhow::Result<Option<Arc<EmbeddingService>>> {
    let device = device(&args.device)?;
    let Some(spec) = &args.model else {
        tracing::warn!("no --model given: serving health and info only");
        return Ok(None);
    };
    let dtype = match args.dtype.as_str() {
        "f32" => DType::F32,
        "f16" => DType::F16,
        "bf16" => DType::BF16,
        other => anyhow::bail!("--dtype {other}: expected f32, f16 or bf16"),
    };
    let source = embed_server::hub::resolve(spec, args.revision.as_deref())?;
    let adapter = source
        .adapter
        .as_deref()
        .map(|dir| embed_server::models::lora::Adapter::load(dir, &source.name))
        .transpose()?;
    let model = embed_server::registry::load(&source.dir, adapter.as_ref(), &device, dtype)
        .with_context(|| format!("loading the model in {}", source.dir.display()))?;
    let info = model.info().clone();
    let max_batch_memory = args
        .max_batch_memory
        .unwrap_or_else(embed_server::memory::default_budget);
    let started = std::time::Instant::now();
    model
        .warm_up(
            args.max_batch_size.max(1),
            args.warmup_image_size,
            max_batch_memory,
        )
        .with_context(|| {
            format!(
                "warm-up forward at the largest batch of {}-px images (--warmup-image-size; --dtype {}; try --dtype f32 if it gives NaN)",
                args.warmup_image_size, args.dtype
            )
        })?;
    tracing::info!(model_type = %info.model_type, hidden_size = info.hidden_size, layers = info.num_hidden_states, max_batch_memory, warmup_s = started.elapsed().as_secs_f64(), "model loaded");
    let limits = ServiceLimits {
        batch: BatchLimits {
            max_items: args.max_batch_size.max(1),
            max_cost: max_batch_memory,
        },
        max_queued_items: args.max_queued_items.max(1),
        request_timeout: Duration::from_secs(args.request_timeout_secs.max(1)),
        max_new_tokens: args.max_new_tokens_limit.max(1),
        ..ServiceLimits::default()
    };
    let (service, _inference_thread) =
        EmbeddingService::start(model, source.name, source.revision, limits, metrics)?;
    Ok(Some(Arc::new(service)))
}

/// Keeps freed memory in the heap for the next forward pass. glibc serves
/// every block over 32 MiB (a ViT-B batch's activations are 60-80 MB) with a
/// fresh `mmap` and unmaps it on free, so each op of each layer page-faults
/// and zeroes its output anew: a fifth of a batch-32 forward's time. Without
/// `mmap` and trimming, freed blocks are reused; the heap stays at its peak
/// (one batch's activations), as a long-running server's would anyway. One
/// arena: a thread's own arena unmaps its sub-heaps once they are free.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: mallopt only sets allocator parameters; a rejected value
    // (return 0) leaves glibc's defaults, which are correct, only slower.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX);
        libc::mallopt(libc::M_ARENA_MAX, 1);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory() {}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    // An empty key would turn authentication off without a word: whoever
    // passed `--api-key "$UNSET_VAR"` meant to protect the server.
    if args.api_key.as_deref().is_some_and(|k| k.trim().is_empty()) {
        anyhow::bail!(
            "--api-key (or EMBED_SERVER_API_KEY) is empty: that would serve without authentication; give a non-empty key, or leave the option out to serve without one"
        );
    }
    if args.openapi {
        print!("{}", http::openapi_json());
        return Ok(());
    }
    let addr = SocketAddr::new(args.host, args.port);
    let listener = TcpListener::bind(addr).await.with_context(|| {
        format!("could not bind {addr}: is another server on that port? try --port")
    })?;
    let bound = listener.local_addr()?;
    let metrics = Arc::new(Metrics::default());
    let service = start_service(&args, metrics.clone())?;
    let state = ServerState::with_service(service.clone(), metrics, args.api_key.clone());
    state.set_ready(true);
    tracing::info!(addr = %bound, "listening on http://{bound}");

    // On SIGTERM/SIGINT: readiness goes 503, the listener stops accepting,
    // idle connections close, and requests in progress get `drain_secs`.
    let drain_state = state.clone();
    let shutdown = async move {
        shutdown_signal().await;
        tracing::info!("shutting down: readiness off, draining in-flight requests");
        drain_state.set_ready(false);
    };
    let options = ServeOptions {
        client_timeout: Duration::from_secs(args.client_timeout_secs.max(1)),
        drain: Duration::from_secs(args.drain_secs),
    };
    match serve(listener, http::router(state), options, shutdown).await {
        Drained::Clean => {}
        Drained::TimedOut { requests_in_flight } => tracing::warn!(
            drain_secs = args.drain_secs,
            requests_in_flight,
            "drain deadline passed; exiting with requests in flight"
        ),
    }
    if let Some(service) = &service {
        service.close();
    }
    tracing::info!("stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "could not listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut sig) => {
                sig.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "could not listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
