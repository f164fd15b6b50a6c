//! `sensloc eval --ablate`: the standard grid (the paper's Tables 2–4 as settings), one
//! combined table.

use std::path::Path;

use crate::cli::localize::AblationArgs;
use crate::localizer::Localizer;
use crate::pose::PoseMode;

use super::metrics::EvalReport;
use super::run::{evaluate, EvalOptions};

/// (name, setting) of the standard grid; each changes one thing from the default.
pub fn standard_grid() -> Vec<(String, AblationArgs)> {
    let base = AblationArgs::default();
    let with = |f: &dyn Fn(&mut AblationArgs)| {
        let mut a = base.clone();
        f(&mut a);
        a
    };
    let drop = |s: &[&str]| with(&|a| a.drop = s.iter().map(|x| x.to_string()).collect());
    vec![
        ("default (axis+gps, up2p)".into(), base.clone()),
        ("--retrieval none".into(), with(&|a| a.retrieval = Some("none".into()))),
        ("--retrieval gps".into(), with(&|a| a.retrieval = Some("gps".into()))),
        ("--retrieval axis".into(), with(&|a| a.retrieval = Some("axis".into()))),
        ("--retrieval gt".into(), with(&|a| a.retrieval = Some("gt".into()))),
        ("--ransac p3p".into(), with(&|a| a.ransac = Some(PoseMode::P3p))),
        ("--ransac p3p+gravity".into(), with(&|a| a.ransac = Some(PoseMode::P3pGravity))),
        ("--topk 3".into(), with(&|a| a.topk = Some(3))),
        ("--topk 20".into(), with(&|a| a.topk = Some(20))),
        ("--theta 0.02".into(), with(&|a| a.theta = Some(0.02))),
        ("--drop gravity".into(), drop(&["gravity"])),
        ("--drop heading".into(), drop(&["heading"])),
        ("--drop gps".into(), drop(&["gps"])),
        ("--drop gps,heading,gravity".into(), drop(&["gps", "heading", "gravity"])),
    ]
}

/// Runs each setting (with `base`'s degradation, seed and strictness) and returns (name,
/// report, mean gravity-rejected hypotheses per query).
pub fn run_grid(loc: &Localizer, queries: &Path, base: &EvalOptions) -> anyhow::Result<Vec<(String, EvalReport, f64)>> {
    let grid = standard_grid();
    let bar = if base.progress { indicatif::ProgressBar::new(grid.len() as u64) } else { indicatif::ProgressBar::hidden() };
    let mut out = Vec::new();
    for (name, ablation) in grid {
        bar.set_message(name.clone());
        let o = EvalOptions { ablation, progress: false, ..base.clone() };
        let run = evaluate(loc, queries, &o)?;
        let grav = run.results.iter().map(|r| r.inliers.gravity_rejected as f64).sum::<f64>() / run.results.len().max(1) as f64;
        out.push((name, run.report, grav));
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(out)
}
