//! `--retrieval-only`: retrieval recall R@k and precision P@k with the paper's criterion (a
//! reference is a true match when its camera centre is within 10 m of the query's and its
//! optical axis within 30°).

use std::collections::BTreeMap;
use std::fmt::Write;

use nalgebra::Vector3;

use crate::localizer::{Localizer, Observed};
use crate::pose::CamFromWorld;

use super::ablate::Ablation;
use super::queries::Query;
use super::run::{prepare, EvalOptions};

pub const MAX_DIST_M: f64 = 10.0;
pub const MAX_ANGLE_DEG: f64 = 30.0;
pub const RECALL_KS: [usize; 4] = [1, 5, 10, 20];
pub const PRECISION_KS: [usize; 3] = [5, 10, 20];

/// World-frame optical axis of a camera.
pub fn optical_axis(p: &CamFromWorld) -> Vector3<f64> {
    p.rotation.inverse() * Vector3::z()
}

/// Whether a reference (centre, axis) is a true match for the query pose.
pub fn is_positive(query: &CamFromWorld, centre: &Vector3<f64>, axis: &Vector3<f64>) -> bool {
    (centre - query.centre()).norm() <= MAX_DIST_M && crate::pose::rotation::angle_between_deg(&optical_axis(query), axis) <= MAX_ANGLE_DEG
}

/// Per query, the ranked list's positives (true / false in rank order).
#[derive(Debug, Clone, Default)]
pub struct RetrievalScores {
    pub ranked: BTreeMap<String, Vec<Vec<bool>>>,
}

/// (k, %) pairs.
pub type AtK = Vec<(usize, f64)>;

/// R@k: % of queries with a positive in the top k. P@k: mean % of positives in the top k
/// (a list shorter than k counts its missing ranks as negatives).
pub fn recall_precision(lists: &[Vec<bool>]) -> (AtK, AtK) {
    let n = lists.len().max(1) as f64;
    let r = RECALL_KS.iter().map(|&k| (k, 100.0 * lists.iter().filter(|l| l.iter().take(k).any(|&p| p)).count() as f64 / n)).collect();
    let p = PRECISION_KS
        .iter()
        .map(|&k| (k, 100.0 * lists.iter().map(|l| l.iter().take(k).filter(|&&p| p).count() as f64 / k as f64).sum::<f64>() / n))
        .collect();
    (r, p)
}

/// Retrieves the top 20 references for each query with ground truth, under the options'
/// retrieval mode and sensor drops.
pub fn evaluate_retrieval(loc: &Localizer, queries: &[Query], o: &EvalOptions) -> anyhow::Result<RetrievalScores> {
    let mut out = RetrievalScores::default();
    let k = *RECALL_KS.iter().max().unwrap_or(&20);
    for q in queries.iter().filter(|q| q.gt.is_some()) {
        for d in o.degradations() {
            let p = prepare(q, d, o).map_err(|e| anyhow::anyhow!("line {}: {e}", q.line))?;
            let Some(gt) = p.gt else { continue };
            let ablation = Ablation { topk: Some(k), ..o.ablation.clone() };
            let list = match loc.observe(&p.image, crate::sensor::validate(&p.meta)?, &ablation.options())? {
                Observed::NoCoverage(..) => Vec::new(),
                Observed::Ready(obs) => {
                    let info = loc.retrieve(&obs, &ablation.options_for(loc, &obs, Some(&gt))).info;
                    let map = obs.map();
                    info.reference_ids
                        .iter()
                        .filter_map(|name| map.images().iter().find(|i| &i.name == name))
                        .map(|i| is_positive(&gt, &i.centre, &i.axis))
                        .collect()
                }
            };
            out.ranked.entry(p.condition.clone()).or_default().push(list);
        }
    }
    Ok(out)
}

pub fn table(s: &RetrievalScores) -> String {
    let mut t = String::new();
    let rh: Vec<String> = RECALL_KS.iter().map(|k| format!("R@{k}")).chain(PRECISION_KS.iter().map(|k| format!("P@{k}"))).collect();
    let _ = writeln!(t, "| condition | n | {} |", rh.join(" | "));
    let _ = writeln!(t, "|---|---|{}", "---|".repeat(rh.len()));
    for (cond, lists) in &s.ranked {
        let (r, p) = recall_precision(lists);
        let cells: Vec<String> = r.iter().chain(p.iter()).map(|(_, v)| format!("{v:.1}")).collect();
        let _ = writeln!(t, "| {cond} | {} | {} |", lists.len(), cells.join(" | "));
    }
    t
}
