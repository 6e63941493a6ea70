//! TensorFlow's antialiased bilinear resize (`tf.image.resize(..., BILINEAR,
//! antialias=True)`, the `ScaleAndTranslate` op with its `triangle` kernel),
//! which Molmo's processor uses on `f32` images in `[0, 1]`. Ported operation
//! for operation, in `f32`, so the crops match the reference bit for bit:
//! per output index a span of input taps whose weights are normalised to sum
//! to one, a vertical pass into an `out_h x in_w` buffer, then a horizontal
//! pass.

/// The taps of one axis: for output `i`, inputs `starts[i]..` with weights
/// `weights[i * span .. (i + 1) * span]` (zero past the tap's own span).
struct Spans {
    span: usize,
    starts: Vec<usize>,
    weights: Vec<f32>,
}

/// `ComputeSpansCore` for the triangle kernel (radius 1) with no translation.
fn spans(out_size: usize, in_size: usize) -> Spans {
    // TF passes the scale as `f32(out) / f32(in)` and inverts it in `f64`.
    let scale = out_size as f32 / in_size as f32;
    let inv_scale = (1.0 / f64::from(scale)) as f32;
    let kernel_scale = inv_scale.max(1.0);
    let span = ((2.0 * kernel_scale.ceil()) as usize + 1).min(in_size);
    let one_over_kernel_scale = 1.0 / kernel_scale;
    let mut starts = vec![0; out_size];
    let mut weights = vec![0f32; span * out_size];
    let mut taps = Vec::with_capacity(span);
    for (x, start) in starts.iter_mut().enumerate() {
        let sample = (x as f32 + 0.5) * inv_scale;
        if sample < 0.0 || sample > in_size as f32 {
            continue;
        }
        let last = in_size as i64 - 1;
        let first_tap = ((sample - kernel_scale - 0.5).ceil() as i64).clamp(0, last);
        let end_tap = ((sample + kernel_scale - 0.5).floor() as i64).clamp(0, last) + 1;
        taps.clear();
        let mut total = 0f32;
        for source in first_tap..end_tap {
            let pos = (source as f32 + 0.5 - sample) * one_over_kernel_scale;
            let pos = pos.abs();
            let w = if pos < 1.0 { 1.0 - pos } else { 0.0 };
            total += w;
            taps.push(w);
        }
        if total.abs() >= 1000.0 * f32::MIN_POSITIVE {
            let inv_total = 1.0 / total;
            for (slot, w) in weights[x * span..].iter_mut().zip(&taps) {
                *slot = w * inv_total;
            }
        }
        *start = first_tap as usize;
    }
    Spans {
        span,
        starts,
        weights,
    }
}

/// Resize an `h x w x c` row-major image to `out_h x out_w`.
pub(crate) fn resize(
    image: &[f32],
    (h, w, c): (usize, usize, usize),
    (out_h, out_w): (usize, usize),
) -> Vec<f32> {
    let rows = spans(out_h, h);
    let cols = spans(out_w, w);
    let in_row = w * c;
    // Vertical pass: out_h x w.
    let mut mid = vec![0f32; out_h * in_row];
    for (y, out) in mid.chunks_exact_mut(in_row).enumerate() {
        let start = rows.starts[y];
        let taps = (start + rows.span).min(h) - start;
        let weights = &rows.weights[y * rows.span..y * rows.span + taps];
        for (k, &wt) in weights.iter().enumerate() {
            let src = &image[(start + k) * in_row..(start + k + 1) * in_row];
            for (o, &s) in out.iter_mut().zip(src) {
                *o += s * wt;
            }
        }
    }
    // Horizontal pass: out_h x out_w.
    let mut out = vec![0f32; out_h * out_w * c];
    for (y, out_row) in out.chunks_exact_mut(out_w * c).enumerate() {
        let src_row = &mid[y * in_row..(y + 1) * in_row];
        for (x, px) in out_row.chunks_exact_mut(c).enumerate() {
            let start = cols.starts[x];
            let taps = (start + cols.span).min(w) - start;
            let weights = &cols.weights[x * cols.span..x * cols.span + taps];
            for (k, &wt) in weights.iter().enumerate() {
                let src = &src_row[(start + k) * c..(start + k + 1) * c];
                for (o, &s) in px.iter_mut().zip(src) {
                    *o += wt * s;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_the_identity_and_weights_sum_to_one() {
        let img: Vec<f32> = (0..4 * 5 * 3).map(|i| (i % 7) as f32 / 7.0).collect();
        assert_eq!(resize(&img, (4, 5, 3), (4, 5)), img);
        for (out, inp) in [(3, 10), (10, 3), (252, 480), (336, 128)] {
            let s = spans(out, inp);
            for x in 0..out {
                let sum: f32 = s.weights[x * s.span..(x + 1) * s.span].iter().sum();
                assert!((sum - 1.0).abs() < 1e-5, "{out} <- {inp} at {x}: {sum}");
            }
        }
    }

    #[test]
    fn a_2x_downscale_averages_with_the_stretched_triangle() {
        // 4 -> 2: kernel scale 2, taps at distance 0.25 and 0.75 (in output
        // units: weights 0.75 and 0.25 each side, normalised).
        let out = resize(&[0.0, 1.0, 2.0, 3.0], (1, 4, 1), (1, 2));
        let want0 = (0.75 * 0.0 + 0.75 * 1.0 + 0.25 * 2.0) / 1.75;
        assert!((out[0] - want0).abs() < 1e-6, "{out:?}");
    }
}
