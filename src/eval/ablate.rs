//! Ablations: the switches that simulate missing sensors or change one stage (the paper's
//! Tables 2–4 as settings), the ground-truth retrieval oracle, and `sensloc eval --ablate`'s
//! standard grid.

use std::path::Path;

use crate::localizer::{Gate, LocalizeError, LocalizeResult, Localizer, Matcher, Observation, Observed, QueryOptions};
use crate::map::Map;
use crate::pose::{self, CamFromWorld, PoseMode};
use crate::sensor::RequestMetadata;

use super::metrics::EvalReport;
use super::queries::drop_sensors;
use super::run::{evaluate, EvalOptions};

/// Which references retrieval uses: a sensor gate before VLAD ranking, or the ground-truth
/// covisibility oracle (`gt`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RetrievalMode {
    Gated(Gate),
    /// The references that see the most map points inside the query's ground-truth view.
    Gt,
}

impl RetrievalMode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Gated(g) => g.name(),
            Self::Gt => "gt",
        }
    }
}

impl std::str::FromStr for RetrievalMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "gt" => Ok(Self::Gt),
            _ => Gate::ALL
                .into_iter()
                .find(|g| g.name() == s)
                .map(Self::Gated)
                .ok_or_else(|| format!("unknown retrieval mode '{s}'; allowed: none, axis, gps, axis+gps, gt")),
        }
    }
}

/// One ablation setting; the default is the system as served.
#[derive(Debug, Clone, Default)]
pub struct Ablation {
    /// Sensors to remove from every request: gps, heading, gravity (dropping gps also ignores
    /// the image's EXIF GPS).
    pub drop: Vec<String>,
    pub ransac: Option<PoseMode>,
    pub theta: Option<f32>,
    pub topk: Option<usize>,
    /// RANSAC inlier threshold, px at a 1024-pixel long side.
    pub threshold_px: Option<f64>,
    pub retrieval: Option<RetrievalMode>,
    pub matcher: Option<Matcher>,
    pub long_side: Option<u32>,
}

impl Ablation {
    /// The request with the dropped sensors removed.
    pub fn request(&self, meta: &RequestMetadata) -> anyhow::Result<RequestMetadata> {
        let mut m = meta.clone();
        drop_sensors(&mut m, &self.drop)?;
        Ok(m)
    }

    /// The localizer's switches; with the oracle, `references` is filled per query.
    pub fn options(&self) -> QueryOptions {
        QueryOptions {
            no_exif_gps: self.drop.iter().any(|d| d == "gps"),
            pose_mode: self.ransac,
            theta: self.theta,
            top_k: self.topk,
            reproj_threshold_px: self.threshold_px,
            gate: match self.retrieval {
                Some(RetrievalMode::Gated(g)) => g,
                Some(RetrievalMode::Gt) | None => Gate::default(),
            },
            references: None,
            matcher: self.matcher,
            long_side: self.long_side,
        }
    }

    /// The switches for one observed query: with the oracle, its ground-truth references (none
    /// when the query has no ground truth).
    pub fn options_for(&self, loc: &Localizer, obs: &Observation, gt: Option<&CamFromWorld>) -> QueryOptions {
        let mut o = self.options();
        if self.retrieval == Some(RetrievalMode::Gt) {
            let k = o.top_k.unwrap_or(loc.config().top_k);
            o.references = Some(gt.map(|gt| gt_covisible(obs.map(), &obs.camera, gt, k)).unwrap_or_default());
        }
        o
    }

    /// One query through the localizer under this setting (`meta` already from [`Self::request`]).
    pub fn localize(&self, loc: &Localizer, image: &[u8], meta: &RequestMetadata, gt: Option<&CamFromWorld>) -> Result<LocalizeResult, LocalizeError> {
        match loc.observe(image, crate::sensor::validate(meta)?, &self.options())? {
            Observed::Ready(obs) => {
                let o = self.options_for(loc, &obs, gt);
                loc.localize_observed(obs, &o)
            }
            Observed::NoCoverage(r) => Ok(r),
        }
    }
}

/// The `k` references that see the most map points inside the query's ground-truth view
/// (projected with the query camera), most first; references that see none are left out.
pub fn gt_covisible(map: &Map, camera: &pose::Camera, gt: &CamFromWorld, k: usize) -> Vec<usize> {
    let (w, h) = (camera.width as f64, camera.height as f64);
    let visible = |p: u32| {
        camera.project(&gt.transform(&map.point_position(p as usize))).is_some_and(|px| px.x >= 0.0 && px.y >= 0.0 && px.x < w && px.y < h)
    };
    let mut counts: Vec<(usize, usize)> =
        (0..map.num_images()).map(|i| (i, map.image_points(i).iter().filter(|&&p| visible(p)).count())).filter(|c| c.1 > 0).collect();
    counts.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    counts.into_iter().take(k).map(|c| c.0).collect()
}

/// (name, setting) of the standard grid; each changes one thing from the default.
pub fn standard_grid() -> Vec<(String, Ablation)> {
    let base = Ablation::default();
    let with = |f: &dyn Fn(&mut Ablation)| {
        let mut a = base.clone();
        f(&mut a);
        a
    };
    let drop = |s: &[&str]| with(&|a| a.drop = s.iter().map(|x| x.to_string()).collect());
    vec![
        ("default (axis+gps, up2p)".into(), base.clone()),
        ("--retrieval none".into(), with(&|a| a.retrieval = Some(RetrievalMode::Gated(Gate::None)))),
        ("--retrieval gps".into(), with(&|a| a.retrieval = Some(RetrievalMode::Gated(Gate::Gps)))),
        ("--retrieval axis".into(), with(&|a| a.retrieval = Some(RetrievalMode::Gated(Gate::Axis)))),
        ("--retrieval gt".into(), with(&|a| a.retrieval = Some(RetrievalMode::Gt))),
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
