//! A CPU fast path for the linear layers of an encoder tower, where candle's
//! CPU backend does more passes over memory than the math needs (the other
//! one, for activations, is [`super::activation`]).
//!
//! [`Linear`]: candle zero-fills the output, multiplies into it, then adds
//! the bias in a second, broadcasting pass that allocates another output.
//! Here the output starts as the bias rows and gemm accumulates `x·Wᵀ` onto
//! them (the same sums; the last addition may round differently, by one
//! ulp, when gemm fuses it into a multiply-add).
//!
//! Every other device and dtype takes candle's own path.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Module, Shape, Tensor};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::test_support::max_diff;
    use candle_core::Device;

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
}
