//! The demo run: every query of a file through the localizer, with its error against the truth.

use crate::localizer::{Localizer, Status};
use crate::pose::CamFromWorld;

use super::ablate::Ablation;
use super::queries::{pose_error, Query};

/// One demo query's outcome.
pub struct DemoRow {
    pub id: String,
    pub status: Status,
    pub reason: String,
    pub errors: Option<(f64, f64)>,
    pub inliers: usize,
    pub matches: usize,
    pub total_ms: f64,
}

/// Localizes every query of a file; `sensloc localize --demo` and the tests share it.
pub fn run_queries(loc: &Localizer, queries: &[Query], ablation: &Ablation) -> anyhow::Result<Vec<DemoRow>> {
    let mut rows = Vec::new();
    for q in queries {
        let bytes = std::fs::read(&q.image_path)?;
        let meta = ablation.request(&q.record.request)?;
        let res = ablation.localize(loc, &bytes, &meta, q.gt.as_ref()).map_err(|e| anyhow::anyhow!("{}: {e}", q.record.id))?;
        let est = res.cam_from_world.and_then(|p| CamFromWorld::from_wxyz(p.rotation_wxyz, p.translation));
        rows.push(DemoRow {
            id: q.record.id.clone(),
            status: res.status,
            reason: res.reason.map(|r| format!("{r:?}")).unwrap_or_default(),
            errors: est.zip(q.gt).map(|(e, g)| pose_error(&e, &g)),
            inliers: res.inliers.num_inliers,
            matches: res.inliers.num_matches,
            total_ms: res.timing_ms.get("total").copied().unwrap_or(0.0),
        });
    }
    Ok(rows)
}

