//! HF's activations (`hidden_act`), and on the CPU a fast path for them:
//! candle's elementwise ops run on one thread; here the same per-element
//! functions run in chunks on candle's rayon threads. Every other device
//! takes candle's own op.

use candle_core::op::{GeluErf, Relu, Silu, UnaryOpT};
use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use half::{bf16, f16};
use rayon::prelude::*;
use serde::Deserialize;

/// Elements per rayon task: below this, splitting costs more than it saves.
const CHUNK: usize = 1 << 14;

/// HF's `hidden_act` names (`ACT2FN`) for the activations these families use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum Activation {
    /// `gelu`: the exact, erf-based GELU.
    #[serde(rename = "gelu")]
    Gelu,
    /// `gelu_pytorch_tanh` / `gelu_new` / `gelu_fast`: the tanh approximation.
    #[serde(rename = "gelu_pytorch_tanh", alias = "gelu_new", alias = "gelu_fast")]
    GeluTanh,
    /// `quick_gelu`: `x * sigmoid(1.702 x)`.
    #[serde(rename = "quick_gelu")]
    QuickGelu,
    #[serde(rename = "relu")]
    Relu,
    #[serde(rename = "silu", alias = "swish")]
    Silu,
}

impl Activation {
    /// On the CPU in parallel chunks, elsewhere candle's ops.
    pub fn forward(self, xs: &Tensor) -> candle_core::Result<Tensor> {
        apply_activation(self, xs)
    }

    /// candle's own ops, on any device.
    pub(crate) fn forward_on_device(self, xs: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Gelu => xs.gelu_erf(),
            Self::GeluTanh => xs.gelu(),
            Self::QuickGelu => xs * candle_nn::ops::sigmoid(&(xs * 1.702)?)?,
            Self::Relu => xs.relu(),
            Self::Silu => xs.silu(),
        }
    }
}

/// `act(xs)`: on the CPU in parallel chunks, elsewhere candle's own op.
fn apply_activation(act: Activation, xs: &Tensor) -> candle_core::Result<Tensor> {
    if xs.device().is_cpu() {
        xs.contiguous()?.apply_op1_no_bwd(&ParallelActivation(act))
    } else {
        act.forward_on_device(xs)
    }
}

struct ParallelActivation(Activation);

/// `x · sigmoid(1.702 x)`.
fn quick_gelu_f32(x: f32) -> f32 {
    x / (1.0 + (-1.702 * x).exp())
}

fn quick_gelu_f64(x: f64) -> f64 {
    x / (1.0 + (-1.702 * x).exp())
}

/// One elementwise function per dtype.
trait Elementwise: Copy + Send + Sync {
    fn apply(self, act: Activation) -> Self;
}

macro_rules! elementwise {
    ($t:ty, $method:ident, $quick:expr) => {
        impl Elementwise for $t {
            fn apply(self, act: Activation) -> Self {
                match act {
                    Activation::Gelu => GeluErf::$method(self),
                    Activation::GeluTanh => candle_core::op::Gelu::$method(self),
                    Activation::QuickGelu => $quick(self),
                    Activation::Relu => Relu::$method(self),
                    Activation::Silu => Silu::$method(self),
                }
            }
        }
    };
}

elementwise!(f32, f32, quick_gelu_f32);
elementwise!(f64, f64, quick_gelu_f64);
elementwise!(f16, f16, |x: f16| f16::from_f32(quick_gelu_f32(x.to_f32())));
elementwise!(bf16, bf16, |x: bf16| bf16::from_f32(quick_gelu_f32(
    x.to_f32()
)));

fn par_map<T: Elementwise>(xs: &[T], act: Activation) -> Vec<T> {
    xs.par_iter()
        .with_min_len(CHUNK)
        .map(|&x| x.apply(act))
        .collect()
}

impl CustomOp1 for ParallelActivation {
    fn name(&self) -> &'static str {
        "activation"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("activation: the input must be contiguous");
        };
        let act = self.0;
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(par_map(&v[start..end], act)),
            CpuStorage::F64(v) => CpuStorage::F64(par_map(&v[start..end], act)),
            CpuStorage::F16(v) => CpuStorage::F16(par_map(&v[start..end], act)),
            CpuStorage::BF16(v) => CpuStorage::BF16(par_map(&v[start..end], act)),
            _ => candle_core::bail!("activation: only float tensors"),
        };
        Ok((out, layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::test_support::max_diff;
    use candle_core::{DType, Device};

    #[test]
    fn parallel_activations_equal_candles_ops_in_every_dtype() {
        let dev = Device::Cpu;
        // More elements than one chunk, so several rayon tasks run.
        let x = Tensor::randn(0f32, 3.0, (3, CHUNK + 17), &dev).unwrap();
        for act in [
            Activation::Gelu,
            Activation::GeluTanh,
            Activation::QuickGelu,
            Activation::Relu,
            Activation::Silu,
        ] {
            for dtype in [DType::F32, DType::F64, DType::BF16, DType::F16] {
                let x = x.to_dtype(dtype).unwrap();
                let ours = apply_activation(act, &x).unwrap();
                let reference = act.forward_on_device(&x).unwrap();
                let diff = max_diff(
                    &ours.to_dtype(DType::F32).unwrap(),
                    &reference.to_dtype(DType::F32).unwrap(),
                );
                // candle has no QuickGelu: its reference is composed of
                // three ops (in halves, rounding between them).
                let tol = match (act, dtype) {
                    (Activation::QuickGelu, DType::F32 | DType::F64) => 1e-6,
                    (Activation::QuickGelu, _) => 0.05,
                    _ => 0.0,
                };
                assert!(diff <= tol, "{act:?} {dtype:?}: {diff}");
            }
        }
        // A strided input is made contiguous first.
        let xt = x.t().unwrap();
        let a = apply_activation(Activation::Silu, &xt).unwrap();
        let b = xt.silu().unwrap();
        assert_eq!(max_diff(&a, &b), 0.0);
    }
}
