//! dm_control's `rewards.tolerance`: 1 inside `bounds`, falling off with the distance to the
//! nearest bound through a sigmoid that equals `value_at_margin` at distance `margin`.
//!
//! Squares are taken with `powf(·, 2)` because dm_control's `(x*scale)**2` on a NumPy float64
//! scalar is the C library's `pow` (checked against dm_control 1.0.50 over 10⁵ values: `pow`
//! matches bit for bit, `x*x` differs in 75). The exponentials are the C library's `exp`; NumPy
//! on a CPU with AVX-512 uses its own vectorised `exp` instead, which differs from it in the last
//! bit for about 5 % of arguments — the one place where our dm_control rewards are not
//! bit-identical to the reference (tests/conformance.rs states the tolerance).

/// Shape of the fall-off outside the bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sigmoid {
    /// `exp(-½ (x·s)²)`, dm_control's default.
    Gaussian,
    /// `1 / cosh(x·s)`.
    Hyperbolic,
    /// `1 / ((x·s)² + 1)`.
    LongTail,
    /// `1 / (|x|·s + 1)`.
    Reciprocal,
    /// `(1 + cos(π x s)) / 2` within `|x s| < 1`, else 0.
    Cosine,
    /// `1 − x·s` within `|x s| < 1`, else 0.
    Linear,
    /// `1 − (x·s)²` within `|x s| < 1`, else 0.
    Quadratic,
    /// `1 − tanh(x·s)²`.
    TanhSquared,
}

/// Why a tolerance's parameters are invalid (dm_control raises `ValueError` for the same).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ToleranceError {
    /// `bounds.0 > bounds.1`.
    #[error("tolerance: lower bound {0} is above upper bound {1}")]
    Bounds(f64, f64),
    /// A negative margin.
    #[error("tolerance: margin {0} is negative")]
    Margin(f64),
    /// `value_at_margin` outside what the sigmoid allows.
    #[error("tolerance: value_at_margin {value} must be in {allowed} for {sigmoid:?}")]
    ValueAtMargin {
        /// The sigmoid.
        sigmoid: Sigmoid,
        /// The given value.
        value: f64,
        /// The allowed interval.
        allowed: &'static str,
    },
}

/// The reward's shape: where it is 1 and how it falls off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    /// Inclusive `(lower, upper)` bounds where the value is 1 (either may be infinite).
    pub bounds: (f64, f64),
    /// Distance from the nearest bound at which the value is `value_at_margin`; 0 makes the
    /// value 0 everywhere outside the bounds.
    pub margin: f64,
    /// The fall-off.
    pub sigmoid: Sigmoid,
    /// Value at distance `margin` (dm_control's default 0.1).
    pub value_at_margin: f64,
}

impl Tolerance {
    /// dm_control's defaults (`margin` 0, Gaussian, `value_at_margin` 0.1) with `bounds`.
    pub fn new(bounds: (f64, f64)) -> Self {
        Self {
            bounds,
            margin: 0.0,
            sigmoid: Sigmoid::Gaussian,
            value_at_margin: 0.1,
        }
    }

    /// Checks the parameters as dm_control does.
    pub fn validate(&self) -> Result<(), ToleranceError> {
        let (lower, upper) = self.bounds;
        if lower > upper {
            return Err(ToleranceError::Bounds(lower, upper));
        }
        if self.margin < 0.0 {
            return Err(ToleranceError::Margin(self.margin));
        }
        let v = self.value_at_margin;
        let (ok, allowed) = match self.sigmoid {
            Sigmoid::Cosine | Sigmoid::Linear | Sigmoid::Quadratic => {
                ((0.0..1.0).contains(&v), "[0, 1)")
            }
            _ => (v > 0.0 && v < 1.0, "(0, 1)"),
        };
        if ok {
            Ok(())
        } else {
            Err(ToleranceError::ValueAtMargin {
                sigmoid: self.sigmoid,
                value: v,
                allowed,
            })
        }
    }

    /// The value at `x`, in [0, 1]. The parameters must be valid ([`Tolerance::validate`]).
    pub fn value(&self, x: f64) -> f64 {
        let (lower, upper) = self.bounds;
        if lower <= x && x <= upper {
            return 1.0;
        }
        if self.margin == 0.0 {
            return 0.0;
        }
        let d = if x < lower { lower - x } else { x - upper } / self.margin;
        sigmoid(d, self.value_at_margin, self.sigmoid)
    }
}

/// dm_control's `_sigmoids`: 1 at `x = 0`, `value_at_1` at `x = 1`.
fn sigmoid(x: f64, value_at_1: f64, kind: Sigmoid) -> f64 {
    let sq = |y: f64| y.powf(std::hint::black_box(2.0));
    let within = |scaled: f64, v: f64| if scaled.abs() < 1.0 { v } else { 0.0 };
    match kind {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * value_at_1.ln()).sqrt();
            (-0.5 * sq(x * scale)).exp()
        }
        Sigmoid::Hyperbolic => 1.0 / (x * (1.0 / value_at_1).acosh()).cosh(),
        Sigmoid::LongTail => 1.0 / (sq(x * (1.0 / value_at_1 - 1.0).sqrt()) + 1.0),
        Sigmoid::Reciprocal => 1.0 / (x.abs() * (1.0 / value_at_1 - 1.0) + 1.0),
        Sigmoid::Cosine => {
            let scaled = x * ((2.0 * value_at_1 - 1.0).acos() / std::f64::consts::PI);
            within(scaled, (1.0 + (std::f64::consts::PI * scaled).cos()) / 2.0)
        }
        Sigmoid::Linear => {
            let scaled = x * (1.0 - value_at_1);
            within(scaled, 1.0 - scaled)
        }
        Sigmoid::Quadratic => {
            let scaled = x * (1.0 - value_at_1).sqrt();
            within(scaled, 1.0 - sq(scaled))
        }
        Sigmoid::TanhSquared => 1.0 - sq((x * (1.0 - value_at_1).sqrt().atanh()).tanh()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [Sigmoid; 8] = [
        Sigmoid::Gaussian,
        Sigmoid::Hyperbolic,
        Sigmoid::LongTail,
        Sigmoid::Reciprocal,
        Sigmoid::Cosine,
        Sigmoid::Linear,
        Sigmoid::Quadratic,
        Sigmoid::TanhSquared,
    ];

    #[test]
    fn one_inside_value_at_margin_at_the_margin_and_falling_beyond() {
        for sigmoid in ALL {
            let t = Tolerance {
                bounds: (1.0, 2.0),
                margin: 0.5,
                sigmoid,
                value_at_margin: 0.25,
            };
            t.validate().unwrap();
            assert_eq!(t.value(1.5), 1.0, "{sigmoid:?}");
            assert!((t.value(0.5) - 0.25).abs() < 1e-12, "{sigmoid:?}");
            assert!((t.value(2.5) - 0.25).abs() < 1e-12, "{sigmoid:?}");
            assert!(t.value(0.7) > t.value(0.5), "{sigmoid:?}");
        }
        let hard = Tolerance::new((0.0, 1.0));
        assert_eq!((hard.value(1.0), hard.value(1.0 + 1e-9)), (1.0, 0.0));
    }

    #[test]
    fn invalid_parameters_are_named() {
        let mut t = Tolerance::new((2.0, 1.0));
        assert_eq!(t.validate(), Err(ToleranceError::Bounds(2.0, 1.0)));
        t.bounds = (0.0, 1.0);
        t.value_at_margin = 0.0;
        assert!(t.validate().unwrap_err().to_string().contains("(0, 1)"));
        t.sigmoid = Sigmoid::Linear;
        assert_eq!(t.validate(), Ok(()));
    }
}
