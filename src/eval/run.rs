//! The harness: every query of a `queries.jsonl` through the same [`Localizer`] the server uses,
//! scored against its ground truth. Bad lines are reported with their number and skipped (or,
//! with `strict`, stop the run).

use std::path::Path;

use crate::localizer::{LocalizeResult, Localizer, Status};
use crate::pose::CamFromWorld;
use crate::sensor::RequestMetadata;

use super::ablate::Ablation;
use super::degrade::{degrade_bytes, Degradation};
use super::metrics::{EvalReport, LineError, QueryOutcome, LOCALIZED, NOT_LOCALIZED};
use super::queries::{pose_error, read_queries, Query};

#[derive(Clone, Default)]
pub struct EvalOptions {
    pub ablation: Ablation,
    /// Each query runs once per entry; empty = as is.
    pub degrade: Vec<Degradation>,
    /// Seed of the degradation noise.
    pub seed: u64,
    /// Any bad line stops the run.
    pub strict: bool,
    pub progress: bool,
}

impl EvalOptions {
    pub fn degradations(&self) -> Vec<Degradation> {
        if self.degrade.is_empty() {
            vec![Degradation::None]
        } else {
            self.degrade.clone()
        }
    }
}

/// The report, and the localizer's full result for each of its queries (same order).
pub struct EvalRun {
    pub report: EvalReport,
    pub results: Vec<LocalizeResult>,
    /// Wall time of the whole run, and the part spent inside `Localizer::localize_with` (ms):
    /// their difference is the harness's own cost.
    pub wall_ms: f64,
    pub localize_ms: f64,
}

/// One query's input to the localizer, ready to send.
pub struct Prepared {
    pub line: usize,
    pub id: String,
    pub condition: String,
    pub gt: Option<CamFromWorld>,
    pub image: Vec<u8>,
    /// The request with the ablation's sensors dropped.
    pub meta: RequestMetadata,
}

/// Reads the image, degrades it and applies the ablation; the error names the problem.
pub fn prepare(q: &Query, how: Degradation, o: &EvalOptions) -> Result<Prepared, String> {
    let raw = std::fs::read(&q.image_path).map_err(|e| format!("reading image {}: {e}", q.image_path.display()))?;
    let image = degrade_bytes(&raw, how, o.seed, &q.record.id)?;
    let meta = o.ablation.request(&q.record.request).map_err(|e| format!("ablation: {e}"))?;
    Ok(Prepared { line: q.line, id: q.record.id.clone(), condition: how.label(&q.record.condition), gt: q.gt, image, meta })
}

/// The localizer's result, scored.
pub fn score(p: &Prepared, res: &LocalizeResult) -> QueryOutcome {
    let est = res.cam_from_world.and_then(|c| CamFromWorld::from_wxyz(c.rotation_wxyz, c.translation));
    let err = if res.status == Status::Localized { est.zip(p.gt).map(|(e, g)| pose_error(&e, &g)) } else { None };
    let cand = res.candidate.and_then(|c| CamFromWorld::from_wxyz(c.rotation_wxyz, c.translation)).zip(p.gt);
    let cand_err = cand.map(|(e, g)| pose_error(&e, &g));
    QueryOutcome {
        id: p.id.clone(),
        condition: p.condition.clone(),
        status: if res.status == Status::Localized { LOCALIZED } else { NOT_LOCALIZED }.into(),
        reason: res.reason.and_then(|r| serde_json::to_value(r).ok()).and_then(|v| v.as_str().map(String::from)),
        t_err_m: err.map(|e| e.0),
        r_err_deg: err.map(|e| e.1),
        num_inliers: res.inliers.num_inliers,
        timing_ms: res.timing_ms.clone(),
        has_gt: p.gt.is_some(),
        matcher: (!res.matcher.is_empty()).then(|| res.matcher.clone()),
        candidate_t_err_m: cand_err.map(|e| e.0),
        candidate_r_err_deg: cand_err.map(|e| e.1),
        candidate_h_err_m: cand.map(|(e, g)| (e.centre() - g.centre()).xy().norm()),
        accuracy: res.accuracy,
        num_matches: res.inliers.num_matches,
        num_submap_points: res.retrieval.num_submap_points,
        num_pruned_points: res.retrieval.num_pruned_points,
    }
}

/// Runs every query (× every degradation) and summarizes per condition.
pub fn evaluate(loc: &Localizer, queries_path: &Path, o: &EvalOptions) -> anyhow::Result<EvalRun> {
    let t_run = std::time::Instant::now();
    let mut localize_ms = 0.0;
    let (queries, bad) = read_queries(queries_path)?;
    let mut errors: Vec<LineError> = bad.into_iter().map(|b| LineError { line: b.line, problem: b.problem }).collect();
    let fail = |e: &LineError| anyhow::anyhow!("{}: line {}: {}", queries_path.display(), e.line, e.problem);
    if o.strict {
        if let Some(e) = errors.first() {
            return Err(fail(e));
        }
    }
    let how = o.degradations();
    let bar = if o.progress { indicatif::ProgressBar::new((queries.len() * how.len()) as u64) } else { indicatif::ProgressBar::hidden() };
    for e in &errors {
        bar.suspend(|| eprintln!("{}: line {}: {} (skipped)", queries_path.display(), e.line, e.problem));
    }
    let (mut outcomes, mut results) = (Vec::new(), Vec::new());
    for q in &queries {
        for &d in &how {
            let run = prepare(q, d, o).and_then(|p| {
                let t = std::time::Instant::now();
                let r = o.ablation.localize(loc, &p.image, &p.meta, p.gt.as_ref());
                localize_ms += t.elapsed().as_secs_f64() * 1e3;
                r.map(|r| (p, r)).map_err(|e| e.to_string())
            });
            match run {
                Ok((p, r)) => {
                    outcomes.push(score(&p, &r));
                    results.push(r);
                }
                Err(problem) => {
                    let e = LineError { line: q.line, problem: format!("{}: {problem}", q.record.id) };
                    if o.strict {
                        return Err(fail(&e));
                    }
                    // suspend, not println: println is silent when stderr is not a terminal.
                    bar.suspend(|| eprintln!("{}: line {}: {} (skipped)", queries_path.display(), e.line, e.problem));
                    errors.push(e);
                }
            }
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    errors.sort_by_key(|e| e.line);
    let report = EvalReport::from_outcomes(outcomes, errors);
    Ok(EvalRun { report, results, wall_ms: t_run.elapsed().as_secs_f64() * 1e3, localize_ms })
}
