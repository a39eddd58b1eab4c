//! Summaries over seeds: the mean and the half-width of its 95 % confidence interval, as the
//! study's tables and the multi-seed curves report them.

use statrs::distribution::{ContinuousCDF, StudentsT};

/// Mean of `values` and the half-width of its 95 % confidence interval (Student's t with n − 1
/// degrees of freedom; NaN for fewer than two values, where no interval exists).
pub fn mean_ci(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, f64::NAN);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let t = StudentsT::new(0.0, 1.0, n - 1.0).map_or(1.96, |d| d.inverse_cdf(0.975));
    (mean, t * (var / n).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_values_use_students_t_with_two_degrees_of_freedom() {
        // Mean 2, sample standard deviation 1, t(0.975; 2) = 4.3027: half-width 4.3027 / √3.
        let (mean, half) = mean_ci(&[1.0, 2.0, 3.0]);
        assert!((mean - 2.0).abs() < 1e-12);
        assert!((half - 4.302_653 / 3f64.sqrt()).abs() < 1e-5, "{half}");
    }

    #[test]
    fn one_value_has_no_interval() {
        let (mean, half) = mean_ci(&[5.0]);
        assert_eq!(mean, 5.0);
        assert!(half.is_nan());
    }
}
