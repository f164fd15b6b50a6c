//! `sensloc eval --sequence`: the frames of a walk in order, each localized alone and fused
//! with the window of the frames before it through simulated odometry ([`super::vio`]), side by
//! side, under every degradation.
//!
//! A sequence may draw its frames from several (map, queries) parts, all in one map frame: the
//! development benchmark localizes each lund frame against the fold map that leaves it out.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::fusion::{FrameInput, FusionConfig, Window};
use crate::fusion::odometry::{Odometry, TrackingState};
use crate::localizer::{Localizer, Status};
use crate::pose::CamFromWorld;
use crate::sensor;
use crate::stats::percentile;

use super::metrics::THRESHOLDS;
use super::queries::{pose_error, read_queries, Query};
use super::run::{prepare, EvalOptions};
use super::vio::{simulate, VioNoise};

/// How frames are put in sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Order {
    /// By query id (lund's ids follow the walk).
    Id,
    /// Along the main axis of the ground-truth camera centres.
    Position,
}

#[derive(Clone)]
pub struct SequenceOptions {
    pub eval: EvalOptions,
    pub vio: VioNoise,
    pub fusion: FusionConfig,
    pub order: Order,
    /// Seconds between consecutive frames (the odometry clock).
    pub frame_interval_s: f64,
}

/// One frame, alone and fused.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SequenceFrame {
    pub id: String,
    pub condition: String,
    pub single_status: String,
    pub single_t_err_m: Option<f64>,
    pub single_r_err_deg: Option<f64>,
    pub fused_status: String,
    pub fused_reason: Option<String>,
    pub fused_t_err_m: Option<f64>,
    pub fused_r_err_deg: Option<f64>,
    /// The fused pose's error also when it was refused.
    pub fused_candidate_t_err_m: Option<f64>,
    pub fused_candidate_r_err_deg: Option<f64>,
    pub fused_inliers: usize,
    pub frames_used: usize,
    pub agreed: Option<bool>,
    /// The agreement test's squared distance (threshold `fusion.agreement_chi2`).
    pub agreement_d2: Option<f64>,
    pub solve_ms: f64,
    /// Fused position and rotation change since the previous fused LOCALIZED frame, minus the
    /// true change (m, degrees).
    pub jump_m: Option<f64>,
    pub jump_deg: Option<f64>,
}

/// One condition's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SequenceSummary {
    pub condition: String,
    pub frames: usize,
    /// Recall (%) at the paper's thresholds, alone and fused.
    pub single_recall: Vec<f64>,
    pub fused_recall: Vec<f64>,
    pub max_jump_m: Option<f64>,
    pub max_jump_deg: Option<f64>,
    /// Fused LOCALIZED poses outside (5 m, 10°).
    pub confident_wrong: usize,
    pub solve_ms_p50: f64,
    pub solve_ms_max: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SequenceReport {
    pub vio: VioNoise,
    pub frame_interval_s: f64,
    pub max_frames: usize,
    pub summaries: Vec<SequenceSummary>,
    pub frames: Vec<SequenceFrame>,
}

/// Runs the sequence made of every part's queries, in `order`, once per degradation.
pub fn evaluate_sequence(parts: &[(&Localizer, &Path)], o: &SequenceOptions) -> anyhow::Result<SequenceReport> {
    let mut frames: Vec<(usize, Query)> = Vec::new();
    for (k, (_, path)) in parts.iter().enumerate() {
        let (qs, bad) = read_queries(path)?;
        if let Some(b) = bad.first() {
            anyhow::bail!("{}: {b}", path.display());
        }
        frames.extend(qs.into_iter().map(|q| (k, q)));
    }
    if frames.iter().any(|(_, q)| q.gt.is_none()) {
        anyhow::bail!("every query of a sequence needs its ground truth (`gt`): the odometry is simulated from it");
    }
    order_frames(&mut frames, o.order);
    let gt: Vec<CamFromWorld> = frames.iter().map(|(_, q)| q.gt.unwrap()).collect();
    let times: Vec<f64> = (0..frames.len()).map(|i| i as f64 * o.frame_interval_s).collect();
    let odom = simulate(&gt, &times, &o.vio);

    let how = o.eval.degradations();
    let bar = if o.eval.progress { indicatif::ProgressBar::new((frames.len() * how.len()) as u64) } else { indicatif::ProgressBar::hidden() };
    let (mut out, mut summaries) = (Vec::new(), Vec::new());
    for &d in &how {
        let mut window = Window::new();
        let mut rows = Vec::new();
        let mut last_fused: Option<(CamFromWorld, CamFromWorld)> = None;
        for (i, (k, q)) in frames.iter().enumerate() {
            let loc = parts[*k].0;
            let p = prepare(q, d, &o.eval).map_err(|e| anyhow::anyhow!("{}: {e}", q.record.id))?;
            let req = sensor::validate(&p.meta).map_err(|e| anyhow::anyhow!("{}: {e}", q.record.id))?;
            let frame = loc.localize_frame(&p.image, req, &o.eval.ablation.options())?;
            let odometry = Odometry { cam_from_odom: odom[i], session: None, tracking: TrackingState::Normal };
            let input = FrameInput { time_s: times[i], odometry: &odometry, matches: frame.matches.as_ref(), reproj_threshold_px: frame.reproj_threshold_px, gps: frame.gps };
            let fused = window.fuse(&input, &o.fusion, &loc.config().decision)?;

            let single = frame.result.cam_from_world.and_then(|c| CamFromWorld::from_wxyz(c.rotation_wxyz, c.translation));
            let single_err = single.filter(|_| frame.result.status == Status::Localized).map(|e| pose_error(&e, &gt[i]));
            let cand_err = fused.cam_from_map.map(|e| pose_error(&e, &gt[i]));
            let ok = fused.status == Status::Localized;
            let (mut jump_m, mut jump_deg) = (None, None);
            if let (true, Some(est)) = (ok, fused.cam_from_map) {
                if let Some((prev_est, prev_gt)) = last_fused {
                    let dc = (est.centre() - prev_est.centre()) - (gt[i].centre() - prev_gt.centre());
                    // Relative rotations (world_from_cam ∘ cam_from_world of the previous frame).
                    let rel_est = est.rotation.inverse() * prev_est.rotation;
                    let rel_gt = gt[i].rotation.inverse() * prev_gt.rotation;
                    jump_m = Some(dc.norm());
                    jump_deg = Some(rel_est.angle_to(&rel_gt).to_degrees());
                }
                last_fused = Some((est, gt[i]));
            }
            rows.push(SequenceFrame {
                id: q.record.id.clone(),
                condition: p.condition.clone(),
                single_status: status_name(frame.result.status).into(),
                single_t_err_m: single_err.map(|e| e.0),
                single_r_err_deg: single_err.map(|e| e.1),
                fused_status: status_name(fused.status).into(),
                fused_reason: fused.reason.and_then(|r| serde_json::to_value(r).ok()).and_then(|v| v.as_str().map(String::from)),
                fused_t_err_m: cand_err.filter(|_| ok).map(|e| e.0),
                fused_r_err_deg: cand_err.filter(|_| ok).map(|e| e.1),
                fused_candidate_t_err_m: cand_err.map(|e| e.0),
                fused_candidate_r_err_deg: cand_err.map(|e| e.1),
                fused_inliers: fused.num_inliers,
                frames_used: fused.frames_used,
                agreed: fused.agreed,
                agreement_d2: fused.agreement_d2,
                solve_ms: fused.solve_ms,
                jump_m,
                jump_deg,
            });
            bar.inc(1);
        }
        summaries.push(summarize(&rows));
        out.extend(rows);
    }
    bar.finish_and_clear();
    Ok(SequenceReport { vio: o.vio, frame_interval_s: o.frame_interval_s, max_frames: o.fusion.max_frames, summaries, frames: out })
}

fn status_name(s: Status) -> &'static str {
    match s {
        Status::Localized => super::metrics::LOCALIZED,
        Status::NotLocalized => super::metrics::NOT_LOCALIZED,
    }
}

fn order_frames(frames: &mut [(usize, Query)], order: Order) {
    match order {
        Order::Id => frames.sort_by(|a, b| a.1.record.id.cmp(&b.1.record.id)),
        Order::Position => {
            // The principal axis of the centres: the direction of the walk.
            let c: Vec<_> = frames.iter().map(|(_, q)| q.gt.unwrap().centre()).collect();
            let mean = c.iter().sum::<nalgebra::Vector3<f64>>() / c.len().max(1) as f64;
            let cov = c.iter().fold(nalgebra::Matrix3::zeros(), |m, p| m + (p - mean) * (p - mean).transpose());
            let eig = cov.symmetric_eigen();
            let axis = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
            frames.sort_by(|a, b| {
                let (pa, pb) = (a.1.gt.unwrap().centre().dot(&axis), b.1.gt.unwrap().centre().dot(&axis));
                pa.total_cmp(&pb)
            });
        }
    }
}

fn recall(errs: impl Iterator<Item = (Option<f64>, Option<f64>)> + Clone, n: usize) -> Vec<f64> {
    THRESHOLDS
        .iter()
        .map(|&(t, r, _)| {
            let hits = errs.clone().filter(|e| matches!(e, (Some(a), Some(b)) if *a <= t && *b <= r)).count();
            100.0 * hits as f64 / n.max(1) as f64
        })
        .collect()
}

fn summarize(rows: &[SequenceFrame]) -> SequenceSummary {
    let n = rows.len();
    let solve: Vec<f64> = rows.iter().map(|r| r.solve_ms).collect();
    let max = |v: Vec<f64>| v.into_iter().reduce(f64::max);
    SequenceSummary {
        condition: rows.first().map(|r| r.condition.clone()).unwrap_or_default(),
        frames: n,
        single_recall: recall(rows.iter().map(|r| (r.single_t_err_m, r.single_r_err_deg)), n),
        fused_recall: recall(rows.iter().map(|r| (r.fused_t_err_m, r.fused_r_err_deg)), n),
        max_jump_m: max(rows.iter().filter_map(|r| r.jump_m).collect()),
        max_jump_deg: max(rows.iter().filter_map(|r| r.jump_deg).collect()),
        confident_wrong: rows.iter().filter(|r| r.fused_t_err_m.zip(r.fused_r_err_deg).is_some_and(|(t, a)| t > 5.0 || a > 10.0)).count(),
        solve_ms_p50: if solve.is_empty() { 0.0 } else { percentile(&solve, 0.5) },
        solve_ms_max: max(solve).unwrap_or(0.0),
    }
}

/// The summary as a markdown table.
pub fn table(r: &SequenceReport) -> String {
    let mut s = format!(
        "sequence: window ≤ {} frames, VIO drift {} % of distance, yaw {} °/min, noise {} m / {} °, frames every {} s\n\n",
        r.max_frames,
        100.0 * r.vio.drift_per_m,
        r.vio.yaw_drift_deg_per_min,
        r.vio.noise_m,
        r.vio.noise_deg,
        r.frame_interval_s
    );
    s += "| condition | frames | single (25cm,2°)/(50cm,5°)/(1m,10°) | fused | max jump m / ° | fused LOCALIZED outside (5 m, 10°) | fused solve p50 / max ms |\n|---|---|---|---|---|---|---|\n";
    let pct = |v: &[f64]| v.iter().map(|x| format!("{x:.0}")).collect::<Vec<_>>().join("/");
    for m in &r.summaries {
        s += &format!(
            "| {} | {} | {} | {} | {} / {} | {} | {:.1} / {:.1} |\n",
            m.condition,
            m.frames,
            pct(&m.single_recall),
            pct(&m.fused_recall),
            m.max_jump_m.map_or("-".into(), |v| format!("{v:.2}")),
            m.max_jump_deg.map_or("-".into(), |v| format!("{v:.2}")),
            m.confident_wrong,
            m.solve_ms_p50,
            m.solve_ms_max
        );
    }
    s
}
