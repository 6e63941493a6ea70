//! `trainer doctor`: checks the libtorch stack end to end.
//!
//! It reports what the process can see (CUDA, cuDNN, threads) and runs a few
//! Adam steps of a small conv net on synthetic data on the chosen device, so
//! a broken install, a missing GPU library or a non-learning optimiser shows
//! up before a long run does.

use std::time::Instant;

use serde::Serialize;
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use crate::TrainerError;

/// Synthetic images: 3×32×32, the target is each channel's mean after ReLU.
const IMG: i64 = 32;
const BATCH: i64 = 32;

#[derive(Debug, Clone, Serialize)]
pub struct DoctorReport {
    pub device: String,
    pub cuda_available: bool,
    pub cuda_device_count: i64,
    pub cudnn_available: bool,
    /// Why `libtorch_cuda.so` could not be loaded, if it could not.
    pub cuda_backend_error: Option<String>,
    /// libtorch's own answer when asked for a CUDA tensor: tells "no CUDA
    /// backend in this process" apart from "backend loaded, no driver/GPU".
    pub cuda_init_error: Option<String>,
    pub libtorch_lib_dir: Option<&'static str>,
    pub num_threads: i32,
    pub steps: usize,
    pub losses: Vec<f64>,
    pub mean_step_ms: f64,
}

/// A small conv net in the tch-rs examples' style: two strided convs, global
/// average pooling, a linear head.
fn conv_net(p: &nn::Path) -> impl Module + use<> {
    let conv = |c_in, c_out, name: &str| {
        nn::conv2d(
            p / name,
            c_in,
            c_out,
            3,
            nn::ConvConfig {
                stride: 2,
                padding: 1,
                ..Default::default()
            },
        )
    };
    nn::seq()
        .add(conv(3, 16, "conv1"))
        .add_fn(Tensor::relu)
        .add(conv(16, 32, "conv2"))
        .add_fn(Tensor::relu)
        .add_fn(|x| x.mean_dim([2i64, 3].as_slice(), false, Kind::Float))
        .add(nn::linear(p / "head", 32, 3, Default::default()))
}

/// Runs `steps` Adam steps (lr 1e-2) on fresh synthetic batches.
pub fn run(device: Device, steps: usize, seed: i64) -> Result<DoctorReport, TrainerError> {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(device);
    let net = conv_net(&vs.root());
    let mut opt = nn::Adam::default().build(&vs, 1e-2)?;
    let mut losses = Vec::with_capacity(steps);
    let start = Instant::now();
    for _ in 0..steps {
        let x = Tensor::randn([BATCH, 3, IMG, IMG], (Kind::Float, device));
        let target = x.relu().mean_dim([2i64, 3].as_slice(), false, Kind::Float);
        let loss = net.forward(&x).mse_loss(&target, tch::Reduction::Mean);
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    let elapsed = start.elapsed().as_secs_f64();
    Ok(DoctorReport {
        device: format!("{device:?}"),
        cuda_available: tch::Cuda::is_available(),
        cuda_device_count: tch::Cuda::device_count(),
        cudnn_available: tch::Cuda::cudnn_is_available(),
        cuda_backend_error: crate::device::load_cuda_backend().err(),
        cuda_init_error: Tensor::f_zeros([1], (Kind::Float, Device::Cuda(0)))
            .err()
            .map(|e| first_line(&e.to_string())),
        libtorch_lib_dir: crate::device::libtorch_lib_dir(),
        num_threads: tch::get_num_threads(),
        steps,
        losses,
        mean_step_ms: if steps == 0 {
            0.0
        } else {
            1e3 * elapsed / steps as f64
        },
    })
}

/// libtorch errors carry a C++ backtrace after the first line.
fn first_line(message: &str) -> String {
    message.lines().next().unwrap_or_default().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_steps_make_the_loss_fall() {
        let report = run(Device::Cpu, 60, 0).unwrap();
        assert_eq!(report.losses.len(), 60);
        let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
        let (first, last) = (mean(&report.losses[..5]), mean(&report.losses[55..]));
        assert!(
            last < 0.25 * first,
            "loss did not fall: first {first:.4} last {last:.4}"
        );
    }
}
