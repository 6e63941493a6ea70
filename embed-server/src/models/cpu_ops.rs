//! CPU fast paths for the two ops that dominate an encoder tower after its
//! matmuls, where candle's CPU backend does more passes over memory than the
//! math needs:
//!
//! * [`Linear`]: candle zero-fills the output, multiplies into it, then adds
//!   the bias in a second, broadcasting pass that allocates another output.
//!   Here the output starts as the bias rows and gemm accumulates `x·Wᵀ` onto
//!   them (the same sums; the last addition may round differently, by one
//!   ulp, when gemm fuses it into a multiply-add).
//! * [`apply_activation`]: candle's elementwise ops run on one thread; here
//!   the same per-element functions run in chunks on candle's rayon threads.
//!
//! Every other device and dtype takes candle's own path.

use candle_core::op::{GeluErf, Relu, Silu, UnaryOpT};
use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Module, Shape, Tensor};
use half::{bf16, f16};
use rayon::prelude::*;

use super::layers::Activation;

/// Elements per rayon task: below this, splitting costs more than it saves.
const CHUNK: usize = 1 << 14;

/// `x Wᵀ + b` over the last axis, as `candle_nn::Linear` (whose weights and
/// names it takes), with a fused bias on the CPU in `f32`.
#[derive(Debug, Clone)]
pub(crate) struct Linear(candle_nn::Linear);

impl Linear {
    /// `weight` `[out, in]`, `bias` `[out]`.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self(candle_nn::Linear::new(weight, bias))
    }
}

impl From<candle_nn::Linear> for Linear {
    fn from(linear: candle_nn::Linear) -> Self {
        Self(linear)
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self.0.bias() {
            Some(bias)
                if x.device().is_cpu()
                    && x.dtype() == DType::F32
                    && self.0.weight().dtype() == DType::F32
                    && bias.dtype() == DType::F32 =>
            {
                x.contiguous()?
                    .apply_op3_no_bwd(self.0.weight(), bias, &BiasMatmul)
            }
            _ => self.0.forward(x),
        }
    }
}

/// `[.., K] · [N, K]ᵀ + [N]` into a buffer that starts as the bias rows.
struct BiasMatmul;

impl CustomOp3 for BiasMatmul {
    fn name(&self) -> &'static str {
        "bias-matmul"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        x_layout: &Layout,
        ws: &CpuStorage,
        w_layout: &Layout,
        bs: &CpuStorage,
        b_layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) = (xs, ws, bs) else {
            candle_core::bail!("bias-matmul: only f32 tensors");
        };
        let Some((x_start, _)) = x_layout.contiguous_offsets() else {
            candle_core::bail!("bias-matmul: the input must be contiguous");
        };
        let Some((b_start, b_end)) = b_layout.contiguous_offsets() else {
            candle_core::bail!("bias-matmul: the bias must be contiguous");
        };
        let dims = x_layout.dims();
        let Some((&k, rows)) = dims.split_last() else {
            candle_core::bail!("bias-matmul: the input has no axes");
        };
        let (n, w_k) = w_layout.shape().dims2()?;
        if w_k != k || b_end - b_start != n {
            candle_core::bail!(
                "bias-matmul: input {dims:?}, weight {:?} and bias {:?} do not fit",
                w_layout.dims(),
                b_layout.dims()
            );
        }
        let m: usize = rows.iter().product();
        let bias = &b[b_start..b_end];
        let mut out = Vec::with_capacity(m * n);
        for _ in 0..m {
            out.extend_from_slice(bias);
        }
        if m > 0 && n > 0 && k > 0 {
            let (w_row, w_col) = (w_layout.stride()[0], w_layout.stride()[1]);
            let threads = candle_core::utils::get_num_threads();
            let parallelism = if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            };
            // SAFETY: `out` holds m·n values, row-major (column stride 1,
            // row stride n); `x` holds m·k contiguous values from `x_start`;
            // Wᵀ's element (i, j) is W[j, i], at `w_start + j·w_row + i·w_col`
            // inside `w` for i < k, j < n, as the layout guarantees.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    out.as_mut_ptr(),
                    1,
                    n as isize,
                    true,
                    x[x_start..].as_ptr(),
                    1,
                    k as isize,
                    w[w_layout.start_offset()..].as_ptr(),
                    w_row as isize,
                    w_col as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    parallelism,
                );
            }
        }
        let mut out_dims = rows.to_vec();
        out_dims.push(n);
        Ok((CpuStorage::F32(out), Shape::from(out_dims)))
    }
}

/// `act(xs)`: on the CPU in parallel chunks, elsewhere candle's own op.
pub(crate) fn apply_activation(act: Activation, xs: &Tensor) -> candle_core::Result<Tensor> {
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
    use candle_core::Device;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn the_fused_linear_equals_candles_to_rounding() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 0.5, (7, 5), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 7, &dev).unwrap();
        let candle = candle_nn::Linear::new(w.clone(), Some(b.clone()));
        let ours = Linear::new(w.clone(), Some(b));
        // 3-D and 2-D inputs, and a transposed (non-contiguous) one.
        let x3 = Tensor::randn(0f32, 1.0, (2, 3, 5), &dev).unwrap();
        let x2 = Tensor::randn(0f32, 1.0, (4, 5), &dev).unwrap();
        let xt = Tensor::randn(0f32, 1.0, (5, 4), &dev).unwrap().t().unwrap();
        for x in [&x3, &x2, &xt] {
            let (a, b) = (ours.forward(x).unwrap(), candle.forward(x).unwrap());
            assert_eq!(a.dims(), b.dims());
            assert!(max_diff(&a, &b) < 1e-6, "{}", max_diff(&a, &b));
        }
        // Not candle's output by accident: a different bias shows.
        let other = Linear::new(w.clone(), Some(Tensor::zeros(7, DType::F32, &dev).unwrap()));
        assert!(max_diff(&other.forward(&x2).unwrap(), &candle.forward(&x2).unwrap()) > 1e-3);
        // A weight seen through a transpose (a non-trivial stride).
        let wt = Tensor::randn(0f32, 0.5, (5, 7), &dev).unwrap().t().unwrap();
        let bias = Tensor::ones(7, DType::F32, &dev).unwrap();
        let (a, b) = (
            Linear::new(wt.clone(), Some(bias.clone()))
                .forward(&x3)
                .unwrap(),
            candle_nn::Linear::new(wt, Some(bias)).forward(&x3).unwrap(),
        );
        assert!(max_diff(&a, &b) < 1e-6, "{}", max_diff(&a, &b));
        // Without a bias, and in f64, candle's path.
        let plain = Linear::new(w.clone(), None);
        assert_eq!(plain.forward(&x2).unwrap().dims(), [4, 7]);
        let x64 = x2.to_dtype(DType::F64).unwrap();
        let w64 = Linear::new(w.to_dtype(DType::F64).unwrap(), None);
        assert_eq!(w64.forward(&x64).unwrap().dtype(), DType::F64);
    }

    #[test]
    fn a_bias_of_the_wrong_size_is_an_error() {
        let dev = Device::Cpu;
        let w = Tensor::zeros((7, 5), DType::F32, &dev).unwrap();
        let bad = Linear::new(w, Some(Tensor::zeros(6, DType::F32, &dev).unwrap()));
        let x = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        assert!(bad.forward(&x).is_err());
    }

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
