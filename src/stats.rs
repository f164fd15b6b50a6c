//! Order statistics shared by the evaluation, the benchmarks and the map tools.

/// The `p`-quantile (`p` in [0, 1]) of the finite values, linearly interpolated between the two
/// nearest ranks; NaN when there is none.
pub fn percentile(v: &[f64], p: f64) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let x = (s.len() - 1) as f64 * p.clamp(0.0, 1.0);
    let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (x - lo as f64)
}

/// The median of the finite values (the mean of the middle two for an even count); NaN when
/// there is none.
pub fn median(v: &[f64]) -> f64 {
    percentile(v, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_and_skips_non_finite() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(percentile(&[0.0, 10.0], 0.9), 9.0);
        assert_eq!(median(&[f64::NAN, 5.0, f64::INFINITY]), 5.0);
        assert!(median(&[]).is_nan());
        assert_eq!(percentile(&[1.0, 2.0], 7.0), 2.0);
    }
}
