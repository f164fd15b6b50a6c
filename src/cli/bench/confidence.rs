//! Calibration statistics for τ and θ: the distribution of dual-softmax confidences of the mutual
//! nearest neighbours (the peak probability of each mutual row), and how many survive each θ.

use std::fmt;

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ConfidenceStats {
    pub count: usize,
    pub min: f32,
    pub p10: f32,
    pub p50: f32,
    pub p90: f32,
    pub p99: f32,
    pub max: f32,
    /// (θ, number of mutual pairs with confidence ≥ θ)
    pub kept_at: Vec<(f32, usize)>,
}

/// Default θ grid for the report.
pub const THRESHOLD_GRID: [f32; 7] = [0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05];

impl ConfidenceStats {
    pub fn from_confidences(conf: &[f32], thresholds: &[f32]) -> Self {
        let mut v: Vec<f32> = conf.iter().copied().filter(|c| c.is_finite()).collect();
        v.sort_by(f32::total_cmp);
        let q = |p: f64| -> f32 {
            if v.is_empty() {
                return f32::NAN;
            }
            v[((v.len() - 1) as f64 * p).round() as usize]
        };
        let kept_at = thresholds.iter().map(|&t| (t, v.len() - v.partition_point(|&c| c < t))).collect();
        Self { count: v.len(), min: q(0.0), p10: q(0.1), p50: q(0.5), p90: q(0.9), p99: q(0.99), max: q(1.0), kept_at }
    }
}

impl fmt::Display for ConfidenceStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.count == 0 {
            return write!(f, "no mutual nearest neighbours");
        }
        writeln!(
            f,
            "MNN confidences: n={} min={:.3e} p10={:.3e} p50={:.3e} p90={:.3e} p99={:.3e} max={:.3e}",
            self.count, self.min, self.p10, self.p50, self.p90, self.p99, self.max
        )?;
        let kept: Vec<String> = self.kept_at.iter().map(|(t, n)| format!("θ={t}: {n}")).collect();
        write!(f, "kept at {}", kept.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::ConfidenceStats;

    #[test]
    fn calibration_stats() {
        let s = ConfidenceStats::from_confidences(&[0.001, 0.002, 0.01, 0.1, f32::NAN], &[0.005, 0.05]);
        assert_eq!(s.count, 4);
        assert_eq!(s.kept_at, vec![(0.005, 2), (0.05, 1)]);
        assert_eq!((s.min, s.max), (0.001, 0.1));
        assert!(s.to_string().contains("n=4"));
        assert_eq!(ConfidenceStats::from_confidences(&[], &[0.1]).to_string(), "no mutual nearest neighbours");
    }
}
