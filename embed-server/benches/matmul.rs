//! GFLOPS of the `f32` CPU matmuls a ViT-B tower runs, as the towers call
//! them (a `Linear` on `[B, T, D]`, and the per-head attention products), to
//! tell how much of the server's speed is the GEMM's.
//!
//! `cargo bench -p embed-server --bench matmul [-- SECONDS]`; the thread
//! count is candle's (`RAYON_NUM_THREADS`, else every core).

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::Linear;

/// Seconds of repeats per case (after one warm-up call).
const DEFAULT_SECONDS: f64 = 1.0;

fn time(seconds: f64, mut f: impl FnMut() -> candle_core::Result<Tensor>) -> Duration {
    let mut run = || f().map(|t| drop(std::hint::black_box(t)));
    run().expect("warm-up");
    let (start, mut n) = (Instant::now(), 0u32);
    while n == 0 || start.elapsed().as_secs_f64() < seconds {
        run().expect("matmul");
        n += 1;
    }
    start.elapsed() / n
}

fn main() -> candle_core::Result<()> {
    let seconds = std::env::args()
        .skip(1)
        .find_map(|a| a.parse::<f64>().ok())
        .unwrap_or(DEFAULT_SECONDS);
    let dev = Device::Cpu;
    println!(
        "threads {}, {seconds} s per case",
        candle_core::utils::get_num_threads()
    );
    // (name, tokens) for CLIP B/16 and DINOv2 B/14 at 224 px.
    for (model, t) in [("clip-b16", 197), ("dinov2-b14", 257)] {
        for b in [1, 32] {
            let (d, heads, hd) = (768, 12, 64);
            for (name, k, n) in [
                ("qkv", d, 3 * d),
                ("out", d, d),
                ("fc1", d, 4 * d),
                ("fc2", 4 * d, d),
            ] {
                let x = Tensor::randn(0f32, 1.0, (b, t, k), &dev)?;
                let w = Tensor::randn(0f32, 0.02, (n, k), &dev)?;
                let linear = Linear::new(w, Some(Tensor::zeros(n, DType::F32, &dev)?));
                let per = time(seconds, || linear.forward(&x));
                let flops = 2.0 * (b * t * k * n) as f64;
                report(model, b, name, flops, per);
            }
            let q = Tensor::randn(0f32, 1.0, (b, heads, t, hd), &dev)?;
            let k = Tensor::randn(0f32, 1.0, (b, heads, t, hd), &dev)?;
            let p = Tensor::randn(0f32, 1.0, (b, heads, t, t), &dev)?;
            let flops = 2.0 * (b * heads * t * t * hd) as f64;
            report(model, b, "q·kᵀ", flops, time(seconds, || q.matmul(&k.t()?)));
            report(model, b, "p·v", flops, time(seconds, || p.matmul(&k)));
        }
    }
    Ok(())
}

fn report(model: &str, b: usize, name: &str, flops: f64, per: Duration) {
    println!(
        "{model:10} b{b:<2} {name:5} {:8.2} ms {:7.1} GFLOPS",
        per.as_secs_f64() * 1e3,
        flops / per.as_secs_f64() / 1e9
    );
}
