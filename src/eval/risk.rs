//! Risk-coverage: how many wrong poses a decision rule lets through for how many it accepts.
//! Computed from the per-query records: every query with a candidate pose (LOCALIZED, or
//! refused after RANSAC) and ground truth is accepted when its score clears a threshold; the
//! risk is the share of accepted poses outside (0.5 m, 5°), and outside (5 m, 10°).

use super::metrics::QueryOutcome;

/// "Wrong" at two severities: outside the paper's middle threshold, and grossly wrong.
pub const WRONG: (f64, f64) = (0.5, 5.0);
pub const GROSS: (f64, f64) = (5.0, 10.0);

/// One threshold of a risk-coverage table.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RiskRow {
    pub threshold: f64,
    /// Queries with ground truth (the coverage's denominator) and those accepted.
    pub n: usize,
    pub accepted: usize,
    /// accepted / n, %.
    pub coverage_pct: f64,
    /// Accepted poses outside [`WRONG`] and outside [`GROSS`], % of the accepted (0 when none).
    pub risk_pct: f64,
    pub gross_pct: f64,
}

fn outside(q: &QueryOutcome, (t, r): (f64, f64)) -> bool {
    matches!((q.candidate_t_err_m, q.candidate_r_err_deg), (Some(te), Some(re)) if te > t || re > r)
}

/// The table for `score` (larger = more confident; None = no candidate) at each threshold:
/// a query is accepted when its score is at least the threshold.
pub fn risk_coverage(queries: &[&QueryOutcome], score: impl Fn(&QueryOutcome) -> Option<f64>, thresholds: &[f64]) -> Vec<RiskRow> {
    let scored: Vec<&&QueryOutcome> = queries.iter().filter(|q| q.has_gt).collect();
    thresholds
        .iter()
        .map(|&threshold| {
            let acc: Vec<&&&QueryOutcome> = scored.iter().filter(|q| q.candidate_t_err_m.is_some() && score(q).is_some_and(|s| s >= threshold)).collect();
            let share = |sev| if acc.is_empty() { 0.0 } else { 100.0 * acc.iter().filter(|q| outside(q, sev)).count() as f64 / acc.len() as f64 };
            RiskRow {
                threshold,
                n: scored.len(),
                accepted: acc.len(),
                coverage_pct: if scored.is_empty() { 0.0 } else { 100.0 * acc.len() as f64 / scored.len() as f64 },
                risk_pct: share(WRONG),
                gross_pct: share(GROSS),
            }
        })
        .collect()
}

/// The score of the served decision: 1 for LOCALIZED, else none (so threshold 1 gives its row).
pub fn decided(q: &QueryOutcome) -> Option<f64> {
    q.localized().then_some(1.0)
}

/// RANSAC inliers of any candidate.
pub fn inliers(q: &QueryOutcome) -> Option<f64> {
    q.candidate_t_err_m.map(|_| q.num_inliers as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn q(status: &str, inl: usize, err: Option<(f64, f64)>, has_gt: bool) -> QueryOutcome {
        QueryOutcome {
            id: String::new(),
            condition: "night".into(),
            status: status.into(),
            reason: None,
            t_err_m: None,
            r_err_deg: None,
            num_inliers: inl,
            timing_ms: BTreeMap::new(),
            has_gt,
            matcher: None,
            candidate_t_err_m: err.map(|e| e.0),
            candidate_r_err_deg: err.map(|e| e.1),
            candidate_h_err_m: err.map(|e| e.0),
            accuracy: None,
            num_matches: 0,
            num_submap_points: 0,
            num_pruned_points: 0,
        }
    }

    #[test]
    fn hand_made_list() {
        let list = [
            q("LOCALIZED", 200, Some((0.1, 1.0)), true),      // right
            q("LOCALIZED", 120, Some((0.7, 1.0)), true),      // wrong (0.5 m), not gross
            q("NOT_LOCALIZED", 90, Some((8.0, 20.0)), true),  // gross, refused
            q("NOT_LOCALIZED", 60, Some((0.2, 6.0)), true),   // wrong by rotation, refused
            q("NOT_LOCALIZED", 0, None, true),                // no candidate
            q("LOCALIZED", 300, Some((9.0, 1.0)), false),     // no ground truth: not counted
        ];
        let refs: Vec<&QueryOutcome> = list.iter().collect();
        let t = risk_coverage(&refs, inliers, &[0.0, 100.0, 150.0, 500.0]);
        assert_eq!(t.iter().map(|r| (r.n, r.accepted)).collect::<Vec<_>>(), vec![(5, 4), (5, 2), (5, 1), (5, 0)]);
        assert_eq!(t[0].coverage_pct, 80.0);
        assert_eq!((t[0].risk_pct, t[0].gross_pct), (75.0, 25.0));
        assert_eq!((t[1].risk_pct, t[1].gross_pct), (50.0, 0.0));
        assert_eq!((t[2].risk_pct, t[3].risk_pct), (0.0, 0.0));
        let d = risk_coverage(&refs, decided, &[1.0]);
        assert_eq!((d[0].accepted, d[0].coverage_pct, d[0].risk_pct), (2, 40.0, 50.0));
    }
}
