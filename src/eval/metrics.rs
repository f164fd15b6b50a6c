//! Per-query outcomes, recall at the paper's pose-error thresholds, and the per-condition summary.
//! The serialized form is the `--json` contract of `sensloc eval` (keys are stable; other tools,
//! e.g. `bench/colmap_baseline.py`, write and read the same file).

use std::collections::BTreeMap;

use crate::stats::percentile;
use serde::{Deserialize, Serialize};

/// The paper's thresholds (translation m, rotation deg) and their JSON keys. Inclusive:
/// an error of exactly 0.25 m and 2° counts at the first.
pub const THRESHOLDS: [(f64, f64, &str); 3] = [(0.25, 2.0, "0.25m_2deg"), (0.5, 5.0, "0.5m_5deg"), (1.0, 10.0, "1m_10deg")];

pub const LOCALIZED: &str = "LOCALIZED";
pub const NOT_LOCALIZED: &str = "NOT_LOCALIZED";

/// One query's outcome (an entry of `"queries"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryOutcome {
    pub id: String,
    pub condition: String,
    /// `LOCALIZED` or `NOT_LOCALIZED`.
    pub status: String,
    /// The localizer's reason when not localized (e.g. `TOO_FEW_MATCHES`).
    pub reason: Option<String>,
    /// Camera-centre distance and rotation angle to the ground truth; null when the query has
    /// no ground truth or was not localized.
    pub t_err_m: Option<f64>,
    pub r_err_deg: Option<f64>,
    pub num_inliers: usize,
    pub timing_ms: BTreeMap<String, f64>,
    /// Whether the query has ground truth (scored); absent in files that predate it → true.
    #[serde(default = "yes")]
    pub has_gt: bool,
    /// The matcher whose result this is ("direct", "lighterglue", "direct+lighterglue"); null when none ran.
    #[serde(default)]
    pub matcher: Option<String>,
    /// The error of RANSAC's pose whether the decision trusted it or not (LOCALIZED, or refused
    /// as LOW_CONFIDENCE / POSE_NOT_FOUND after RANSAC); null without a candidate or ground truth.
    #[serde(default)]
    pub candidate_t_err_m: Option<f64>,
    #[serde(default)]
    pub candidate_r_err_deg: Option<f64>,
    /// The candidate's horizontal (East-North) camera-centre error.
    #[serde(default)]
    pub candidate_h_err_m: Option<f64>,
    /// The candidate's predicted 68 % accuracies, and its 2D-3D matches (RANSAC's input).
    #[serde(default)]
    pub accuracy: Option<crate::localizer::Accuracy>,
    #[serde(default)]
    pub num_matches: usize,
    /// The sub-map's points, and the points the prior frustum left out of it.
    #[serde(default)]
    pub num_submap_points: usize,
    #[serde(default)]
    pub num_pruned_points: usize,
}

fn yes() -> bool {
    true
}

impl QueryOutcome {
    pub fn localized(&self) -> bool {
        self.status == LOCALIZED
    }

    /// Localized within (t_max m, r_max deg), inclusive.
    pub fn within(&self, t_max: f64, r_max: f64) -> bool {
        self.localized() && matches!((self.t_err_m, self.r_err_deg), (Some(t), Some(r)) if t <= t_max && r <= r_max)
    }
}

/// p50 and p90 of one timing stage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
}

/// One condition's row (an entry of `"conditions"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionSummary {
    /// Queries run (errors excluded).
    pub n: usize,
    pub localized: usize,
    /// % of the queries *with ground truth*, keyed by [`THRESHOLDS`]; `NOT_LOCALIZED` is a miss.
    /// Null when no query of the condition has ground truth.
    pub recall: BTreeMap<String, Option<f64>>,
    /// Medians over the localized queries with ground truth; null when there are none.
    pub median_t_err_m: Option<f64>,
    pub median_r_err_deg: Option<f64>,
    pub timing_ms: BTreeMap<String, Percentiles>,
    /// Over the localized queries with ground truth: % whose `accuracy.horizontal_m` is at least
    /// the true horizontal error, and the median of predicted / true.
    #[serde(default)]
    pub accuracy_covers_pct: Option<f64>,
    #[serde(default)]
    pub accuracy_ratio_median: Option<f64>,
}

/// A line of the queries file that was skipped, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineError {
    pub line: usize,
    pub problem: String,
}

/// The whole `--json` file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub conditions: BTreeMap<String, ConditionSummary>,
    pub queries: Vec<QueryOutcome>,
    /// Skipped lines; absent in files from tools that have none.
    #[serde(default)]
    pub errors: Vec<LineError>,
}

impl EvalReport {
    pub fn from_outcomes(queries: Vec<QueryOutcome>, errors: Vec<LineError>) -> Self {
        let mut by: BTreeMap<String, Vec<&QueryOutcome>> = BTreeMap::new();
        for q in &queries {
            by.entry(q.condition.clone()).or_default().push(q);
        }
        let conditions = by.into_iter().map(|(c, qs)| (c, summarize(&qs))).collect();
        Self { conditions, queries, errors }
    }

    pub fn read(path: &std::path::Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
        let mut de = serde_json::Deserializer::from_str(&text);
        serde_path_to_error::deserialize(&mut de).map_err(|e| anyhow::anyhow!("{}: not an eval report: {e}", path.display()))
    }
}

/// Recall (%) at each threshold over the queries with ground truth.
pub fn recall(queries: &[&QueryOutcome]) -> BTreeMap<String, Option<f64>> {
    let scored: Vec<_> = queries.iter().filter(|q| q.has_gt).collect();
    THRESHOLDS
        .iter()
        .map(|&(t, r, key)| {
            let pct = (!scored.is_empty()).then(|| 100.0 * scored.iter().filter(|q| q.within(t, r)).count() as f64 / scored.len() as f64);
            (key.to_string(), pct)
        })
        .collect()
}

pub fn summarize(queries: &[&QueryOutcome]) -> ConditionSummary {
    let errs: Vec<(f64, f64)> = queries.iter().filter(|q| q.localized()).filter_map(|q| q.t_err_m.zip(q.r_err_deg)).collect();
    let acc: Vec<(f64, f64)> = queries.iter().filter(|q| q.localized()).filter_map(|q| q.accuracy.map(|a| a.horizontal_m).zip(q.candidate_h_err_m)).collect();
    let mut stages: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for q in queries {
        for (k, v) in &q.timing_ms {
            stages.entry(k.clone()).or_default().push(*v);
        }
    }
    ConditionSummary {
        n: queries.len(),
        localized: queries.iter().filter(|q| q.localized()).count(),
        recall: recall(queries),
        median_t_err_m: median(errs.iter().map(|e| e.0).collect()),
        median_r_err_deg: median(errs.iter().map(|e| e.1).collect()),
        timing_ms: stages.into_iter().map(|(k, v)| (k, Percentiles { p50: percentile(&v, 0.5), p90: percentile(&v, 0.9) })).collect(),
        accuracy_covers_pct: (!acc.is_empty()).then(|| 100.0 * acc.iter().filter(|(p, e)| p >= e).count() as f64 / acc.len() as f64),
        accuracy_ratio_median: median(acc.iter().map(|(p, e)| p / e.max(1e-3)).collect()),
    }
}

fn median(v: Vec<f64>) -> Option<f64> {
    (!v.is_empty()).then(|| crate::stats::median(&v))
}
