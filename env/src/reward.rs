//! Reward shaping primitives of MetaWorld's v2 rewards (`reward_utils`):
//! bounded tolerances with sigmoid fall-off and the Hamacher t-norm.

/// How a tolerance falls off outside its bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sigmoid {
    Gaussian,
    Hyperbolic,
    LongTail,
    Reciprocal,
    Cosine,
    Linear,
    Quadratic,
    TanhSquared,
}

/// The fall-off value at `value_at_margin` = 0.1 unless given.
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

/// Maps a distance `x` (in margins) to (0, 1]; equals `value_at_1` at x = 1.
fn sigmoid(x: f64, value_at_1: f64, kind: Sigmoid) -> f64 {
    use std::f64::consts::PI;
    match kind {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * value_at_1.ln()).sqrt();
            (-0.5 * (x * scale).powi(2)).exp()
        }
        Sigmoid::Hyperbolic => 1.0 / (x * (1.0 / value_at_1).acosh()).cosh(),
        Sigmoid::LongTail => {
            let scale = (1.0 / value_at_1 - 1.0).sqrt();
            1.0 / ((x * scale).powi(2) + 1.0)
        }
        Sigmoid::Reciprocal => 1.0 / (x.abs() * (1.0 / value_at_1 - 1.0) + 1.0),
        Sigmoid::Cosine => {
            let s = x * (2.0 * value_at_1 - 1.0).acos() / PI;
            if s.abs() < 1.0 {
                (1.0 + (PI * s).cos()) / 2.0
            } else {
                0.0
            }
        }
        Sigmoid::Linear => {
            let s = x * (1.0 - value_at_1);
            if s.abs() < 1.0 { 1.0 - s } else { 0.0 }
        }
        Sigmoid::Quadratic => {
            let s = x * (1.0 - value_at_1).sqrt();
            if s.abs() < 1.0 { 1.0 - s * s } else { 0.0 }
        }
        Sigmoid::TanhSquared => {
            let scale = (1.0 - value_at_1).sqrt().atanh();
            1.0 - (x * scale).tanh().powi(2)
        }
    }
}

/// 1 inside `[lower, upper]`; outside, a sigmoid of the distance to the
/// nearest bound measured in `margin`s (0 outside when `margin` is 0).
pub fn tolerance(x: f64, bounds: (f64, f64), margin: f64, kind: Sigmoid) -> f64 {
    tolerance_at(x, bounds, margin, kind, DEFAULT_VALUE_AT_MARGIN)
}

/// [`tolerance`] with an explicit value at one margin.
pub fn tolerance_at(
    x: f64,
    (lower, upper): (f64, f64),
    margin: f64,
    kind: Sigmoid,
    value_at_margin: f64,
) -> f64 {
    debug_assert!(lower <= upper && margin >= 0.0);
    if lower <= x && x <= upper {
        1.0
    } else if margin == 0.0 {
        0.0
    } else {
        let d = if x < lower { lower - x } else { x - upper } / margin;
        sigmoid(d, value_at_margin, kind)
    }
}

/// The Hamacher t-norm `ab / (a + b - ab)`, 0 when both are 0.
pub fn hamacher_product(a: f64, b: f64) -> f64 {
    let denominator = a + b - a * b;
    if denominator > 0.0 {
        a * b / denominator
    } else {
        0.0
    }
}

/// Inside the box spanned by `zero` and `one`: the product of the per-axis
/// fractions from `zero` towards `one`; outside it: 1.
pub fn rect_prism_tolerance(curr: [f64; 3], zero: [f64; 3], one: [f64; 3]) -> f64 {
    let in_range = |a: f64, b: f64, c: f64| {
        if c >= b {
            b <= a && a <= c
        } else {
            c <= a && a <= b
        }
    };
    if (0..3).all(|i| in_range(curr[i], zero[i], one[i])) {
        (0..3)
            .map(|i| (curr[i] - zero[i]) / (one[i] - zero[i]))
            .product()
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_is_one_inside_and_value_at_margin_one_margin_out() {
        assert_eq!(tolerance(0.3, (0.0, 0.5), 1.0, Sigmoid::LongTail), 1.0);
        for kind in [
            Sigmoid::Gaussian,
            Sigmoid::LongTail,
            Sigmoid::Reciprocal,
            Sigmoid::Linear,
        ] {
            let v = tolerance(1.5, (0.0, 0.5), 1.0, kind);
            assert!((v - 0.1).abs() < 1e-12, "{kind:?}: {v}");
        }
        assert_eq!(tolerance(0.6, (0.0, 0.5), 0.0, Sigmoid::Gaussian), 0.0);
    }

    #[test]
    fn hamacher_product_is_a_t_norm() {
        assert_eq!(hamacher_product(1.0, 0.7), 0.7);
        assert_eq!(hamacher_product(0.0, 0.0), 0.0);
        assert!((hamacher_product(0.5, 0.5) - 1.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn rect_prism_is_one_outside() {
        let (zero, one) = ([0.0; 3], [1.0; 3]);
        assert_eq!(rect_prism_tolerance([2.0, 0.5, 0.5], zero, one), 1.0);
        assert!((rect_prism_tolerance([0.5, 0.5, 0.5], zero, one) - 0.125).abs() < 1e-12);
    }
}
