//! Choosing the compute device, and loading libtorch's CUDA backend.
//!
//! The binary does not list `libtorch_cuda.so` as a needed library: that
//! library pulls in cuBLAS, cuDNN, NCCL and the rest of the CUDA stack
//! (about 3 GB), which a CPU machine does not have, and then the binary
//! would not start at all. Instead the backend is loaded with `dlopen` when
//! a CUDA device may be used. Its static initialisers register libtorch's
//! CUDA hooks, after which `tch::Cuda::is_available()` answers truthfully.
//! The library is found through LD_LIBRARY_PATH or the rpath baked in by
//! `build.rs` (the libtorch the trainer was built against).

use std::ffi::{CStr, CString};
use std::str::FromStr;
use std::sync::OnceLock;

use tch::Device;

use crate::TrainerError;

/// `--device`: where tensors live.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    Cpu,
    /// A CUDA device by ordinal; an error if CUDA cannot be used.
    Cuda(usize),
    /// CUDA device 0 when usable, else the CPU.
    Auto,
}

impl FromStr for DeviceChoice {
    type Err = TrainerError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            "auto" => Ok(Self::Auto),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| TrainerError::InvalidDevice(s.to_string())),
        }
    }
}

impl DeviceChoice {
    /// Resolves the choice to a device, loading the CUDA backend if needed.
    pub fn resolve(self) -> Result<Device, TrainerError> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(ordinal) => {
                load_cuda_backend().map_err(|reason| TrainerError::CudaUnavailable { reason })?;
                let count = tch::Cuda::device_count() as usize;
                if ordinal >= count {
                    return Err(TrainerError::NoCudaDevice {
                        ordinal,
                        visible: count,
                    });
                }
                Ok(Device::Cuda(ordinal))
            }
            Self::Auto => match load_cuda_backend() {
                Ok(()) if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
                Ok(()) => Ok(Device::Cpu),
                Err(reason) => {
                    tracing::info!(%reason, "CUDA backend not loaded; using the CPU");
                    Ok(Device::Cpu)
                }
            },
        }
    }
}

/// Loads `libtorch_cuda.so` once per process; later calls return the first
/// outcome. The error is the dynamic loader's message.
pub fn load_cuda_backend() -> Result<(), String> {
    static OUTCOME: OnceLock<Result<(), String>> = OnceLock::new();
    OUTCOME.get_or_init(dlopen_cuda_backend).clone()
}

fn dlopen_cuda_backend() -> Result<(), String> {
    let name = CString::new("libtorch_cuda.so").map_err(|e| e.to_string())?;
    // SAFETY: `name` is a valid C string; the handle is deliberately never
    // closed, since libtorch keeps pointers into the library for the life of
    // the process.
    let handle = unsafe { libc::dlopen(name.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if handle.is_null() {
        // SAFETY: dlerror returns a thread-local C string or null.
        let msg = unsafe { libc::dlerror() };
        let reason = if msg.is_null() {
            "unknown dlopen error".to_string()
        } else {
            // SAFETY: non-null pointers from dlerror point to a C string.
            unsafe { CStr::from_ptr(msg) }
                .to_string_lossy()
                .into_owned()
        };
        return Err(reason);
    }
    Ok(())
}

/// Where libtorch was found at build time (for diagnostics).
pub fn libtorch_lib_dir() -> Option<&'static str> {
    option_env!("PROMPTLAM_LIBTORCH_LIB")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_device_names() {
        assert_eq!("cpu".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cpu);
        assert_eq!(
            "CUDA".parse::<DeviceChoice>().unwrap(),
            DeviceChoice::Cuda(0)
        );
        assert_eq!(
            "cuda:2".parse::<DeviceChoice>().unwrap(),
            DeviceChoice::Cuda(2)
        );
        assert_eq!("auto".parse::<DeviceChoice>().unwrap(), DeviceChoice::Auto);
        let err = "tpu".parse::<DeviceChoice>().unwrap_err().to_string();
        assert!(err.contains("tpu") && err.contains("auto"), "{err}");
    }

    #[test]
    fn auto_always_resolves() {
        // Without CUDA (this machine) auto falls back to the CPU; with it, cuda:0.
        let device = DeviceChoice::Auto.resolve().unwrap();
        assert_eq!(device.is_cuda(), tch::Cuda::is_available());
    }
}
