//! Errors of the trainer library; each says what was wrong and what to do.

#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    #[error(
        "--device cuda was asked for, but libtorch's CUDA backend could not be loaded ({reason}); \
         on a GPU machine put a PyTorch 2.11 install's torch/lib and nvidia/*/lib folders on \
         LD_LIBRARY_PATH, or use --device cpu"
    )]
    CudaUnavailable { reason: String },

    #[error(
        "cuda:{ordinal} was asked for, but libtorch's CUDA backend sees {visible} GPU(s); \
         check the NVIDIA driver (nvidia-smi) and CUDA_VISIBLE_DEVICES, or use --device cpu"
    )]
    NoCudaDevice { ordinal: usize, visible: usize },

    #[error("invalid device `{0}`; expected cpu, cuda, cuda:N or auto")]
    InvalidDevice(String),

    #[error("dataset {path}: {message}")]
    Data {
        path: std::path::PathBuf,
        message: String,
    },

    #[error("env: {0}")]
    Env(String),

    #[error("config: {0}")]
    Config(String),

    #[error("could not write {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error(transparent)]
    Net(#[from] NetError),

    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// What went wrong building or running a net.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("invalid {net} configuration: {reason}")]
    Config { net: &'static str, reason: String },

    #[error("{net}: `{input}` must be {expected}, got {got}")]
    Input {
        net: &'static str,
        input: &'static str,
        expected: String,
        got: String,
    },
}
