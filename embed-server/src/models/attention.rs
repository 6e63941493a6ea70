//! Scaled dot-product attention, `softmax(q kᵀ · scale + mask) v` with the
//! scores and softmax in `f32` as transformers' eager implementation computes
//! them, without ever holding more scores than a byte budget.
//!
//! Every family's attention (vision towers, decoders, connectors) goes
//! through [`attend`], so the memory a forward needs is bounded by the budget
//! whatever the sequence length: a Qwen-VL image of 65,536 patches would
//! otherwise ask for a `heads × 65,536²` score matrix (275 GB at 16 heads).
//!
//! Three plans, chosen from the shapes ([`Plan::new`]):
//! - **whole**: the full score matrix fits the budget — one pass, exactly the
//!   eager computation (small inputs keep their speed and their numbers);
//! - **query blocks**: one query block's row of scores over every key fits —
//!   the queries are processed in blocks, each an exact softmax over all keys
//!   (the same arithmetic per row as the whole pass);
//! - **tiles**: even a minimal query block over every key is too much — each
//!   query block walks the keys in blocks with the online softmax of
//!   FlashAttention (running row maximum, rescaled sum and accumulator).
//!
//! Masks are applied per tile ([`Mask`]): an additive tensor is sliced, a
//! block-diagonal mask (Qwen-VL's `cu_seqlens` windows) runs each block on
//! its own, and a [`TileMask`] (the decoders' causal / sliding-window masks)
//! builds only the tile it is asked for, so no `T × K` mask is materialised
//! either. Pure candle tensor ops: the same code runs on the CPU and CUDA.

use std::ops::Range;

use candle_core::{D, DType, Tensor};

use crate::memory::SCORE_BUDGET_BYTES;

/// Queries per block when the keys have to be tiled too: large enough that
/// the matmuls stay efficient.
const MIN_QUERY_BLOCK: usize = 64;

/// Which query/key pairs may attend, applied tile by tile.
pub(crate) enum Mask<'a> {
    None,
    /// An additive `f32` mask broadcastable to `[B, H, T, K]` (a dimension
    /// of size 1 broadcasts), e.g. a padding mask `[B, 1, 1, K]` or T5's
    /// position bias.
    Additive(&'a Tensor),
    /// Block-diagonal self-attention (`T == K`): the queries of each
    /// `start..end` see the keys of that block only. The blocks cover the
    /// sequence in order; the output concatenates them.
    Segments(&'a [(usize, usize)]),
    /// A mask built per tile.
    Tiles(&'a dyn TileMask),
}

/// A mask that builds the tile of queries `q` and keys `k` on demand.
pub(crate) trait TileMask {
    /// The additive `f32` mask of that tile, broadcastable to
    /// `[B, H, q.len(), k.len()]`.
    fn tile(&self, q: Range<usize>, k: Range<usize>) -> candle_core::Result<Tensor>;
}

/// How one attention call is split.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Plan {
    Whole,
    /// Query blocks of this many rows, each over all keys.
    Queries(usize),
    /// Query blocks of `q` rows, each over key blocks of `k`.
    Tiles {
        q: usize,
        k: usize,
    },
}

impl Plan {
    /// The plan for `bh` (batch × heads) score matrices of `t × k` `f32`
    /// within `budget` bytes.
    pub fn new(bh: usize, t: usize, k: usize, budget: usize) -> Self {
        let row = bh.saturating_mul(k).saturating_mul(4).max(1);
        if row.saturating_mul(t) <= budget {
            return Self::Whole;
        }
        let rows = budget / row;
        if rows >= MIN_QUERY_BLOCK.min(t) {
            return Self::Queries(rows.min(t));
        }
        let q = t.min(MIN_QUERY_BLOCK);
        let keys = budget / (bh.max(1) * q * 4);
        Self::Tiles {
            q,
            k: keys.clamp(1, k.max(1)),
        }
    }
}

/// `softmax(q kᵀ · scale + mask) v` for `q` `[B, H, T, hd]` and `k`, `v`
/// `[B, H, K, hd]` (heads already repeated for grouped queries); `scale`
/// `None` when `q` is already scaled. Returns `[B, H, T, hd]` in `q`'s dtype.
pub(crate) fn attend(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: Option<f64>,
    mask: &Mask,
) -> candle_core::Result<Tensor> {
    attend_within(q, k, v, scale, mask, SCORE_BUDGET_BYTES)
}

/// [`attend`] with scores limited to `budget` bytes per pass or tile.
pub(crate) fn attend_within(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: Option<f64>,
    mask: &Mask,
    budget: usize,
) -> candle_core::Result<Tensor> {
    if let Mask::Segments(segments) = mask {
        let parts = segments
            .iter()
            .map(|&(start, end)| {
                let part = |x: &Tensor| x.narrow(2, start, end - start);
                attend_within(&part(q)?, &part(k)?, &part(v)?, scale, &Mask::None, budget)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        return Tensor::cat(&parts, 2);
    }
    let (b, h, t, _) = q.dims4()?;
    let keys = k.dim(2)?;
    match Plan::new(b * h, t, keys, budget) {
        Plan::Whole => exact(q, k, v, scale, mask_tile(mask, 0..t, 0..keys)?.as_ref()),
        Plan::Queries(rows) => {
            let v = v.contiguous()?;
            let blocks = blocks(t, rows)
                .map(|r| {
                    let tile = mask_tile(mask, r.clone(), 0..keys)?;
                    exact(&q.narrow(2, r.start, r.len())?, k, &v, scale, tile.as_ref())
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            Tensor::cat(&blocks, 2)
        }
        Plan::Tiles { q: rows, k: cols } => {
            let blocks = blocks(t, rows)
                .map(|r| online(q, k, v, scale, mask, r, cols))
                .collect::<candle_core::Result<Vec<_>>>()?;
            Tensor::cat(&blocks, 2)
        }
    }
}

/// `0..n` in consecutive ranges of at most `size`.
fn blocks(n: usize, size: usize) -> impl Iterator<Item = Range<usize>> {
    let size = size.max(1);
    (0..n).step_by(size).map(move |s| s..(s + size).min(n))
}

/// The mask of one tile, `None` when nothing is masked.
fn mask_tile(mask: &Mask, q: Range<usize>, k: Range<usize>) -> candle_core::Result<Option<Tensor>> {
    Ok(match mask {
        Mask::None | Mask::Segments(_) => None,
        Mask::Additive(m) => {
            let rank = m.rank();
            if rank < 2 {
                candle_core::bail!("an attention mask needs query and key dimensions");
            }
            let slice = |m: Tensor, dim: usize, r: &Range<usize>| {
                if m.dim(dim)? == 1 {
                    Ok(m)
                } else {
                    m.narrow(dim, r.start, r.len())
                }
            };
            let m = slice((*m).clone(), rank - 2, &q)?;
            Some(slice(m, rank - 1, &k)?)
        }
        Mask::Tiles(tiles) => Some(tiles.tile(q, k)?),
    })
}

/// The eager computation over all of `k`.
fn exact(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: Option<f64>,
    mask: Option<&Tensor>,
) -> candle_core::Result<Tensor> {
    let dtype = q.dtype();
    let mut scores = q.matmul(&k.t()?)?;
    if let Some(scale) = scale {
        scores = (scores * scale)?;
    }
    let mut scores = scores.to_dtype(DType::F32)?;
    if let Some(mask) = mask {
        scores = scores.broadcast_add(mask)?;
    }
    let probs = candle_nn::ops::softmax_last_dim(&scores)?.to_dtype(dtype)?;
    probs.matmul(&v.contiguous()?)
}

/// The queries `rows` over the keys in blocks of `cols`, with the online
/// softmax: per row the running maximum `m`, the sum `l` of `exp(s - m)` and
/// the accumulated `exp(s - m) v`, rescaled whenever `m` grows.
fn online(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: Option<f64>,
    mask: &Mask,
    rows: Range<usize>,
    cols: usize,
) -> candle_core::Result<Tensor> {
    let dtype = q.dtype();
    let q = q.narrow(2, rows.start, rows.len())?.contiguous()?;
    let (b, h, t, hd) = q.dims4()?;
    let device = q.device();
    let mut max = Tensor::full(f32::NEG_INFINITY, (b, h, t, 1), device)?;
    let mut sum = Tensor::zeros((b, h, t, 1), DType::F32, device)?;
    let mut acc = Tensor::zeros((b, h, t, hd), DType::F32, device)?;
    for c in blocks(k.dim(2)?, cols) {
        let kb = k.narrow(2, c.start, c.len())?.contiguous()?;
        let vb = v.narrow(2, c.start, c.len())?.contiguous()?;
        let mut s = q.matmul(&kb.t()?)?;
        if let Some(scale) = scale {
            s = (s * scale)?;
        }
        let mut s = s.to_dtype(DType::F32)?;
        if let Some(tile) = mask_tile(mask, rows.clone(), c)? {
            s = s.broadcast_add(&tile)?;
        }
        let new_max = max.maximum(&s.max_keepdim(D::Minus1)?)?;
        // Finite even while every key so far was masked with -inf, so that
        // no -inf - -inf turns NaN; those keys' exponentials are 0.
        let shift = new_max.maximum(f32::MIN)?;
        let p = s.broadcast_sub(&shift)?.exp()?;
        let rescale = max.broadcast_sub(&shift)?.exp()?;
        sum = ((sum * &rescale)? + p.sum_keepdim(D::Minus1)?)?;
        let pv = p.to_dtype(dtype)?.matmul(&vb)?.to_dtype(DType::F32)?;
        acc = (acc.broadcast_mul(&rescale)? + pv)?;
        max = new_max;
    }
    acc.broadcast_div(&sum)?.to_dtype(dtype)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::test_support::max_diff;
    use candle_core::Device;

    /// Deterministic pseudo-random values in `[-2, 2)`.
    fn random(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        let values: Vec<f32> = (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    /// Whole-pass result vs. query blocks and key tiles: budgets that force
    /// each plan.
    fn check(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Mask, label: &str) {
        let (b, h, t, _) = q.dims4().unwrap();
        let keys = k.dim(2).unwrap();
        let whole = attend_within(q, k, v, Some(0.3), mask, usize::MAX).unwrap();
        let row = b * h * keys * 4;
        for budget in [row * t.clamp(1, MIN_QUERY_BLOCK), b * h * 4 * 64 * 5, 1] {
            let got = attend_within(q, k, v, Some(0.3), mask, budget).unwrap();
            let d = max_diff(&whole, &got);
            // f32 throughout: the online softmax only reorders the sums.
            assert!(d < 1e-5, "{label}, budget {budget}: max diff {d}");
        }
    }

    #[test]
    fn plans_stay_within_the_budget() {
        assert_eq!(Plan::new(2, 10, 10, 800), Plan::Whole);
        assert_eq!(Plan::new(1, 1000, 100, 400 * 100), Plan::Queries(100));
        let Plan::Tiles { q, k } = Plan::new(4, 5000, 5000, 64 << 10) else {
            panic!("expected tiles");
        };
        assert!(4 * q * k * 4 <= 64 << 10, "{q} x {k}");
        assert_eq!(q, MIN_QUERY_BLOCK);
    }

    #[test]
    fn chunked_equals_whole_for_every_mask_kind() {
        for (seed, (b, h, t, keys, hd)) in
            [(1, 3, 130, 130, 8), (2, 2, 77, 200, 16), (1, 1, 1, 300, 4)]
                .into_iter()
                .enumerate()
        {
            let seed = seed as u64 * 10;
            let q = random(&[b, h, t, hd], seed);
            let k = random(&[b, h, keys, hd], seed + 1);
            let v = random(&[b, h, keys, hd], seed + 2);
            check(&q, &k, &v, &Mask::None, "none");
            // Padding: the last third of each row's keys hidden (f32::MIN,
            // as transformers' additive masks).
            let keep: Vec<f32> = (0..b * keys)
                .map(|i| {
                    if i % keys < keys - keys / 3 {
                        0.0
                    } else {
                        f32::MIN
                    }
                })
                .collect();
            let pad = Tensor::from_vec(keep, (b, 1, 1, keys), &Device::Cpu).unwrap();
            check(&q, &k, &v, &Mask::Additive(&pad), "padding");
            // A full additive bias per head (T5's position bias).
            let bias = random(&[1, h, t, keys], seed + 3);
            check(&q, &k, &v, &Mask::Additive(&bias), "bias");
            // Causal with a sliding window, -inf as the decoders' masks,
            // built per tile; queries sit at the end of the keys.
            let causal = Causal {
                t,
                keys,
                window: Some(17),
            };
            check(&q, &k, &v, &Mask::Tiles(&causal), "sliding causal");
            let full = Causal {
                t,
                keys,
                window: None,
            };
            check(&q, &k, &v, &Mask::Tiles(&full), "causal");
        }
        // Block-diagonal windows (Qwen-VL's cu_seqlens) against a dense
        // block-diagonal additive mask.
        let (h, t, hd) = (2, 150, 8);
        let q = random(&[1, h, t, hd], 7);
        let k = random(&[1, h, t, hd], 8);
        let v = random(&[1, h, t, hd], 9);
        let segments = [(0, 64), (64, 100), (100, 150)];
        let dense: Vec<f32> = (0..t * t)
            .map(|i| {
                let (qi, ki) = (i / t, i % t);
                let seg = |x: usize| segments.iter().position(|&(s, e)| s <= x && x < e);
                if seg(qi) == seg(ki) {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect();
        let dense = Tensor::from_vec(dense, (1, 1, t, t), &Device::Cpu).unwrap();
        let want =
            attend_within(&q, &k, &v, Some(0.3), &Mask::Additive(&dense), usize::MAX).unwrap();
        for budget in [usize::MAX, 4 * h * 64 * 10, 1] {
            let got =
                attend_within(&q, &k, &v, Some(0.3), &Mask::Segments(&segments), budget).unwrap();
            let d = max_diff(&want, &got);
            assert!(d < 1e-5, "segments, budget {budget}: max diff {d}");
        }
    }

    /// Causal (and windowed) attention of `t` queries at the end of `keys`.
    struct Causal {
        t: usize,
        keys: usize,
        window: Option<usize>,
    }

    impl TileMask for Causal {
        fn tile(&self, q: Range<usize>, k: Range<usize>) -> candle_core::Result<Tensor> {
            let offset = self.keys - self.t;
            let (rows, cols) = (q.len(), k.len());
            let values: Vec<f32> = q
                .flat_map(|qi| {
                    let pos = qi + offset;
                    k.clone().map(move |ki| {
                        let sees = ki <= pos && self.window.is_none_or(|w| pos - ki < w);
                        if sees { 0.0 } else { f32::NEG_INFINITY }
                    })
                })
                .collect();
            Tensor::from_vec(values, (1, 1, rows, cols), &Device::Cpu)
        }
    }

    #[test]
    fn a_sequence_whose_scores_exceed_the_budget_runs_in_tiles() {
        // 4096 queries and keys over 2 heads: the whole score matrix is
        // 128 MiB, the budget 1 MiB, so the keys are tiled.
        let (h, t, hd) = (2, 4096, 8);
        let budget = 1 << 20;
        assert!(h * t * t * 4 > 100 * budget);
        assert!(matches!(Plan::new(h, t, t, budget), Plan::Tiles { .. }));
        let q = random(&[1, h, t, hd], 21);
        let k = random(&[1, h, t, hd], 22);
        let v = random(&[1, h, t, hd], 23);
        let got = attend_within(&q, &k, &v, Some(0.35), &Mask::None, budget).unwrap();
        assert_eq!(got.dims(), &[1, h, t, hd]);
        // Rows checked one query at a time against the eager formula
        // (each row's scores are only `K` long).
        for row in [0, 1234, t - 1] {
            let qr = q.narrow(2, row, 1).unwrap();
            let want = exact(&qr, &k, &v, Some(0.35), None).unwrap();
            let d = max_diff(&want, &got.narrow(2, row, 1).unwrap());
            assert!(d < 1e-5, "row {row}: {d}");
        }
    }

    /// The eager single pass (the code before tiling) against [`attend`]
    /// at a medium model's shapes: small inputs take the whole plan at the
    /// same speed; long ones pay little for their bounded memory.
    #[test]
    #[ignore = "timing: cargo test --release -p embed-server --lib attention_speed -- --ignored --nocapture"]
    fn attention_speed() {
        let cases = [
            ("Qwen2-VL-2B vision, 128-px frame", 16, 100, 100, 80),
            ("Qwen2-VL-2B vision, 448-px image", 16, 1024, 1024, 80),
            (
                "Qwen2-0.5B decoder, 300 positions x 8 rows",
                8 * 14,
                300,
                300,
                64,
            ),
            ("Qwen2-0.5B decoder, 2048 positions", 14, 2048, 2048, 64),
            ("Qwen2-0.5B decoder, 4096 positions", 14, 4096, 4096, 64),
        ];
        for (label, bh, t, keys, hd) in cases {
            let q = random(&[1, bh, t, hd], 1);
            let k = random(&[1, bh, keys, hd], 2);
            let v = random(&[1, bh, keys, hd], 3);
            let time = |f: &dyn Fn() -> Tensor| {
                let _ = f();
                let started = std::time::Instant::now();
                let reps = 3;
                for _ in 0..reps {
                    let _ = f();
                }
                started.elapsed().as_secs_f64() / reps as f64
            };
            let eager = time(&|| exact(&q, &k, &v, Some(0.125), None).unwrap());
            let tiled = time(&|| attend(&q, &k, &v, Some(0.125), &Mask::None).unwrap());
            let plan = Plan::new(bh, t, keys, SCORE_BUDGET_BYTES);
            println!(
                "{label}: eager {:.2} ms, attend {:.2} ms ({plan:?}), scores {} MiB",
                eager * 1e3,
                tiled * 1e3,
                (bh * t * keys * 4) >> 20
            );
        }
    }

    #[test]
    fn a_row_that_sees_nothing_in_a_tile_stays_finite() {
        // Causal over 200 keys with the budget forcing 1-key tiles: the
        // first query sees only key 0 and every later tile is all -inf.
        let q = random(&[1, 1, 200, 4], 31);
        let k = random(&[1, 1, 200, 4], 32);
        let v = random(&[1, 1, 200, 4], 33);
        let mask = Causal {
            t: 200,
            keys: 200,
            window: None,
        };
        let got = attend_within(&q, &k, &v, None, &Mask::Tiles(&mask), 1).unwrap();
        let first = got.narrow(2, 0, 1).unwrap();
        let d = max_diff(&first, &v.narrow(2, 0, 1).unwrap());
        assert!(d < 1e-6, "{d}");
        let all: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
        assert!(all.iter().all(|x| x.is_finite()));
    }
}
