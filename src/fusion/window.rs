//! The sliding window of one sequence, and the fused estimate of each new frame.
//!
//! [`Window::fuse`] reads as the method: check the odometry against the last frame, fold the
//! frames that leave the window (too many, too old or too far back along the path) into the
//! marginal, add this frame's correspondences (in the odometry frame through its
//! `cam_from_odom`), estimate `map_from_odom` over the window with the generalized
//! gravity-aware solver in LO-RANSAC (the marginal, grown by the drift, as its prior), test this
//! frame's own pose against the earlier frames' prediction, and decide. It is a sliding-window
//! filter: no frame is counted twice.

use std::collections::VecDeque;
use std::time::Instant;

use nalgebra::{Matrix6, Vector2, Vector3};

use crate::localizer::decision::{self, DecisionConfig};
use crate::localizer::{Accuracy, FrameMatches, Reason, Status};
use crate::pose::generalized::{estimate_generalized_pose, GeneralizedPoseOptions, PosePrior, RigFrame, RigObservation};
use crate::pose::{CamFromWorld, PoseError};

use super::anchor::{inverse, mahalanobis2, pose_difference, Anchor};
use super::config::FusionConfig;
use super::odometry::{self, Odometry, OdometryError, TrackingState};
use super::state::{pose_from_array, pose_to_array, FrameSummary, FusionState, MAX_FRAMES};

/// One frame of the window: its odometry pose and its correspondences.
#[derive(Clone)]
struct WindowFrame {
    time_s: f64,
    path_m: f64,
    cam_from_odom: CamFromWorld,
    focal: (f64, f64),
    xn: Vec<Vector2<f64>>,
    xw: Vec<Vector3<f64>>,
    /// Its inliers in the latest estimate (before the first: those of its own pose, or all its
    /// correspondences).
    num_inliers: usize,
}

/// This frame, as fusion sees it.
pub struct FrameInput<'a> {
    /// Odometry clock, seconds.
    pub time_s: f64,
    pub odometry: &'a Odometry,
    /// The localizer's correspondences for this frame (None: it matched nothing).
    pub matches: Option<&'a FrameMatches>,
    /// Inlier threshold for this frame's image size, pixels.
    pub reproj_threshold_px: f64,
    /// The GPS fix in map ENU and its gate radius.
    pub gps: Option<(Vector3<f64>, f64)>,
}

/// The fused estimate for one frame.
#[derive(Debug, Clone)]
pub struct Fused {
    pub status: Status,
    pub reason: Option<Reason>,
    /// This frame's pose from the anchor (also when refused: for evaluation).
    pub cam_from_map: Option<CamFromWorld>,
    pub accuracy: Option<Accuracy>,
    pub anchor: Option<Anchor>,
    /// Frames with correspondences in the estimate, and the inliers over all of them.
    pub frames_used: usize,
    pub num_inliers: usize,
    /// Whether this frame's own (single-frame) pose agreed with the earlier frames' prediction
    /// (or started the sequence over, after two that did not); None when it
    /// did not localize alone. A disagreeing frame is left out of the estimate.
    pub agreed: Option<bool>,
    /// The squared Mahalanobis distance behind `agreed` (as tested: inflated, with the floors).
    pub agreement_d2: Option<f64>,
    pub solve_ms: f64,
}

impl Fused {
    fn refused(reason: Reason) -> Self {
        Self { status: Status::NotLocalized, reason: Some(reason), cam_from_map: None, accuracy: None, anchor: None, frames_used: 0, num_inliers: 0, agreed: None, agreement_d2: None, solve_ms: 0.0 }
    }
}

/// Why a frame could not be fused at all; the window starts over after it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    #[error("{0}")]
    Odometry(#[from] OdometryError),
}

/// One sequence: the frames of the last few seconds and the current anchor.
#[derive(Clone, Default)]
pub struct Window {
    session: Option<String>,
    frames: VecDeque<WindowFrame>,
    anchor: Option<Anchor>,
    /// The anchor from the frames that have left the window (each folded in as it leaves,
    /// with the marginal before it as prior): the window's prior, which counts none of the
    /// window's own frames.
    marginal: Option<Anchor>,
    /// Frames in a row whose own pose disagreed with the prediction.
    disagreements: usize,
    /// The last accepted odometry pose, its time and path length.
    last: Option<(CamFromWorld, f64, f64)>,
    summaries: VecDeque<FrameSummary>,
}

impl Window {
    pub fn new() -> Self {
        Self::default()
    }

    /// A window resumed from a client's `fusion_state` (stateless HTTP): the anchor and the last
    /// odometry pose, no correspondences.
    pub fn from_state(s: &FusionState) -> Option<Self> {
        let cam_from_odom = pose_from_array(&s.last_cam_from_odom)?;
        let map_from_odom = pose_from_array(&s.map_from_odom)?;
        let covariance = Matrix6::from_fn(|i, j| s.covariance[upper_index(i.min(j), i.max(j))]);
        let num_inliers = s.frames.iter().map(|f| f.num_inliers as usize).max().unwrap_or(0);
        let anchor = Anchor { map_from_odom, covariance, time_s: s.odom_time_s, path_m: 0.0, num_inliers };
        Some(Self {
            session: s.session.clone(),
            frames: VecDeque::new(),
            anchor: Some(anchor.clone()),
            marginal: Some(anchor),
            disagreements: 0,
            last: Some((cam_from_odom, s.odom_time_s, 0.0)),
            summaries: s.frames.iter().cloned().collect(),
        })
    }

    /// The state to hand back to an HTTP client after this frame (None before any anchor).
    pub fn to_state(&self, map_id: &str, map_version: &str, now_unix_s: f64) -> Option<FusionState> {
        let a = self.anchor.as_ref()?;
        let (last, time_s, _) = self.last?;
        let mut covariance = [0.0; 21];
        for i in 0..6 {
            for j in i..6 {
                covariance[upper_index(i, j)] = a.covariance[(i, j)];
            }
        }
        Some(FusionState {
            map_id: map_id.to_string(),
            map_version: map_version.to_string(),
            session: self.session.clone(),
            issued_unix_s: now_unix_s,
            odom_time_s: time_s,
            last_cam_from_odom: pose_to_array(&last),
            map_from_odom: pose_to_array(&a.map_from_odom),
            covariance,
            frames: self.summaries.iter().cloned().collect(),
        })
    }

    /// No frame and no anchor yet: a new sequence.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty() && self.anchor.is_none() && self.last.is_none()
    }

    pub fn anchor(&self) -> Option<&Anchor> {
        self.anchor.as_ref()
    }

    fn reset(&mut self) {
        self.frames.clear();
        self.anchor = None;
        self.marginal = None;
        self.disagreements = 0;
        self.last = None;
        self.summaries.clear();
    }

    /// Adds a frame and fuses it with the window.
    pub fn fuse(&mut self, f: &FrameInput, cfg: &FusionConfig, decision: &DecisionConfig) -> Result<Fused, FusionError> {
        let t0 = Instant::now();
        let odo = f.odometry;
        // 1. The same sequence, moving plausibly; anything else starts over.
        if odo.session != self.session {
            self.reset();
            self.session = odo.session.clone();
        }
        let mut path_m = 0.0;
        if let Some((prev, prev_t, prev_path)) = self.last {
            if let Err(e) = odometry::plausible_motion(&prev, prev_t, &odo.cam_from_odom, f.time_s, odometry::MAX_SPEED_M_S, odometry::MAX_ROTATION_DEG_S) {
                self.reset();
                return Err(e.into());
            }
            path_m = prev_path + (odo.cam_from_odom.centre() - prev.centre()).norm();
        }
        self.last = Some((odo.cam_from_odom, f.time_s, path_m));
        // Limited tracking: the odometry may re-anchor itself, so nothing before it holds.
        if odo.tracking == TrackingState::Limited {
            let last = self.last;
            self.reset();
            self.last = last;
            return Ok(Fused::refused(Reason::TrackingLimited));
        }

        // 2. The window: bounded in frames, age and path. A frame that leaves is folded into
        // the marginal.
        while self.frames.len() >= cfg.max_frames.max(1)
            || self.frames.front().is_some_and(|w| f.time_s - w.time_s > cfg.max_age_s || path_m - w.path_m > cfg.max_path_m)
        {
            let Some(old) = self.frames.pop_front() else { break };
            if cfg.use_prior && !old.xn.is_empty() {
                let prior = self.marginal.as_ref().map(|m| (m.clone(), m.grown(old.time_s, old.path_m, &cfg.drift)));
                if let Some((a, _)) = estimate(&[&old], prior.as_ref(), f.reproj_threshold_px, cfg, old.time_s, old.path_m) {
                    self.marginal = Some(a);
                }
            }
        }
        let current = f.matches.map(|m| window_frame(m, odo, f.time_s, path_m, cfg.max_matches_per_frame, f.reproj_threshold_px));

        // 3. The joint estimate, with the marginal, grown by the drift since, as prior (the
        // latest anchor would count the window's frames twice).
        let prior = if cfg.use_prior { self.marginal.as_ref().map(|a| (a.clone(), a.grown(f.time_s, path_m, &cfg.drift))) } else { None };
        let mut frames: Vec<&WindowFrame> = self.frames.iter().collect();
        frames.extend(current.as_ref());
        let mut est = estimate(&frames, prior.as_ref(), f.reproj_threshold_px, cfg, f.time_s, path_m);

        // 4. This frame's own pose against the prediction of the frames before it (the window's
        // earlier frames and the marginal): a disagreeing frame is an outlier and is left out,
        // never averaged in. (Against the fused pose, a frame whose many matches fit one wrong
        // pose pulls the fused pose to itself and agrees.) Two disagreeing frames in a row mean
        // that the anchor, not the frames, is wrong: the sequence starts over from this one.
        let single = f.matches.and_then(|m| m.single);
        let earlier = &frames[..frames.len() - usize::from(current.is_some())];
        let prediction = match single {
            None => None,
            Some(_) if earlier.iter().any(|w| !w.xn.is_empty()) => estimate(earlier, prior.as_ref(), f.reproj_threshold_px, cfg, f.time_s, path_m),
            Some(_) => prior.as_ref().map(|p| (Anchor { num_inliers: 0, ..dead_reckoning(p, f.time_s, path_m) }, Vec::new())),
        };
        let mut agreed = None;
        let mut agreement_d2 = None;
        let mut restart = false;
        if let (Some((pose, cov)), Some((a, _))) = (single, prediction.as_ref().or(est.as_ref())) {
            let (fused_pose, fused_cov) = a.camera_pose(&odo.cam_from_odom);
            let infl = cfg.agreement_inflation * cfg.agreement_inflation;
            let total = (cov.unwrap_or_else(Matrix6::zeros) + fused_cov) * infl;
            agreement_d2 = mahalanobis2(&pose_difference(&pose, &fused_pose), &total, cfg.agreement_floor_m, cfg.agreement_floor_deg.to_radians());
            let ok = agreement_d2.is_some_and(|d2| d2 <= cfg.agreement_chi2);
            self.disagreements = if ok { 0 } else { self.disagreements + 1 };
            restart = self.disagreements >= 2;
            agreed = Some(ok || restart);
            if !ok && !restart {
                est = prediction;
            }
        }
        drop(frames);
        let prior = if restart {
            self.frames.clear();
            self.marginal = None;
            self.disagreements = 0;
            est = current.as_ref().and_then(|c| estimate(&[c], None, f.reproj_threshold_px, cfg, f.time_s, path_m));
            None
        } else {
            prior
        };
        let used_current = agreed != Some(false);
        if let (Some(c), true) = (current, used_current) {
            self.frames.push_back(c);
        }
        let frames_used = self.frames.iter().filter(|w| !w.xn.is_empty()).count();
        if let Some((_, per_frame)) = est.as_ref().filter(|(_, p)| p.len() == self.frames.len()) {
            for (w, &n) in self.frames.iter_mut().zip(per_frame) {
                w.num_inliers = n;
            }
        }

        // The support of the decision: the inliers of the window and those of the marginal
        // behind its prior.
        let prior_support = match (&est, &prior) {
            (Some(_), Some((m, _))) => m.num_inliers,
            _ => 0,
        };
        // 5. Dead reckoning when nothing matched: the grown prior carries the anchor.
        let anchor = match est {
            Some((a, _)) => Some(a),
            None => prior.as_ref().map(|p| dead_reckoning(p, f.time_s, path_m)),
        };
        let Some(anchor) = anchor else {
            self.push_summary(f.time_s, 0, agreed);
            return Ok(Fused { solve_ms: ms(t0), frames_used, agreed, agreement_d2, ..Fused::refused(Reason::TooFewMatches) });
        };
        self.anchor = Some(anchor.clone());
        self.push_summary(f.time_s, anchor.num_inliers, agreed);

        // 6. The decision, with the single-frame tests on the fused pose.
        let (cam_from_map, cov) = anchor.camera_pose(&odo.cam_from_odom);
        let accuracy = decision::accuracy_from_covariance(&cov, decision.accuracy_inflation);
        let limits = DecisionConfig { min_inliers: cfg.min_inliers, min_inlier_ratio: 0.0, ..*decision };
        let support = anchor.num_inliers + prior_support;
        let reason = decision::judge(&limits, support, support, accuracy.as_ref(), &cam_from_map.centre(), f.gps);
        Ok(Fused {
            status: if reason.is_none() { Status::Localized } else { Status::NotLocalized },
            reason,
            cam_from_map: Some(cam_from_map),
            accuracy,
            num_inliers: anchor.num_inliers,
            anchor: Some(anchor),
            frames_used,
            agreed,
            agreement_d2,
            solve_ms: ms(t0),
        })
    }

    fn push_summary(&mut self, time_s: f64, num_inliers: usize, agreed: Option<bool>) {
        self.summaries.push_back(FrameSummary { odom_time_s: time_s, num_inliers: num_inliers.min(u32::MAX as usize) as u32, agreed });
        while self.summaries.len() > MAX_FRAMES {
            self.summaries.pop_front();
        }
    }
}

/// The frame's most confident correspondences, as normalized image points and map points.
fn window_frame(m: &FrameMatches, odo: &Odometry, time_s: f64, path_m: f64, max_matches: usize, threshold_px: f64) -> WindowFrame {
    let c = &m.correspondences;
    let mut order: Vec<usize> = (0..c.points2d.len()).collect();
    order.sort_by(|&a, &b| c.confidence[b].total_cmp(&c.confidence[a]));
    order.truncate(max_matches);
    let focal = m.camera.focal();
    let xn: Vec<Vector2<f64>> = order.iter().map(|&i| m.camera.pixel_to_normalized(&c.points2d[i])).collect();
    let xw: Vec<Vector3<f64>> = order.iter().map(|&i| c.points3d[i]).collect();
    let num_inliers = match &m.single {
        Some((pose, _)) => xn.iter().zip(&xw).filter(|(x, p)| reprojects_within(pose, x, p, focal, threshold_px)).count(),
        None => xn.len(),
    };
    WindowFrame { time_s, path_m, cam_from_odom: odo.cam_from_odom, focal, xn, xw, num_inliers }
}

/// Whether the map point reprojects within the threshold of its observation (pixels, through
/// the frame's focal lengths, as the joint estimate measures errors).
fn reprojects_within(pose: &CamFromWorld, xn: &Vector2<f64>, xw: &Vector3<f64>, (fx, fy): (f64, f64), threshold_px: f64) -> bool {
    let p = pose.transform(xw);
    p.z > 0.0 && (fx * (p.x / p.z - xn.x)).hypot(fy * (p.y / p.z - xn.y)) <= threshold_px
}

/// The prior's anchor carried to this frame by the odometry alone: its covariance grown by the
/// drift since.
fn dead_reckoning((a, grown): &(Anchor, Matrix6<f64>), time_s: f64, path_m: f64) -> Anchor {
    Anchor { covariance: *grown, time_s, path_m, ..a.clone() }
}

/// `map_from_odom` over the frames, with each frame's inliers; None when they cannot determine it.
fn estimate(frames: &[&WindowFrame], prior: Option<&(Anchor, Matrix6<f64>)>, threshold_px: f64, cfg: &FusionConfig, time_s: f64, path_m: f64) -> Option<(Anchor, Vec<usize>)> {
    // Each frame's errors are scaled by σ₀/σᵢ through its focal length, so that a frame whose
    // odometry has drifted against the current one's counts less, and its threshold widens.
    // The drift is one error shared by all of a frame's points, so it does not average down
    // over them: the frame's n inliers tell the anchor no more than σ₀²/n + σ_d² allows, which
    // weighting its squared errors by (σ₀² + σ_d²)/(σ₀² + n·σ_d²) gives.
    let sigma0 = 0.5 * threshold_px;
    let rig: Vec<RigFrame> = frames
        .iter()
        .map(|w| {
            let sd = drift_px(w, prior.map(|p| &p.0), cfg, time_s, path_m);
            let (s0, d2) = (sigma0 * sigma0, sd * sd);
            let s = sigma0 / (s0 + d2).sqrt();
            let n = if cfg.shared_drift { w.num_inliers.max(1) as f64 } else { 1.0 };
            RigFrame { weight: (s0 + d2) / (s0 + n * d2), ..RigFrame::new(w.cam_from_odom.to_rt(), w.focal.0 * s, w.focal.1 * s) }
        })
        .collect();
    let obs: Vec<RigObservation> =
        frames.iter().enumerate().flat_map(|(k, w)| w.xn.iter().zip(&w.xw).map(move |(xn, xw)| RigObservation { frame: k, xn: *xn, xw: *xw })).collect();
    // The final Cauchy scale at half the threshold, as the single-frame estimator's.
    let mut opts = GeneralizedPoseOptions { max_reproj_error_px: threshold_px, tilt_sigma_deg: cfg.tilt_sigma_deg, ..Default::default() };
    opts.refine.loss = crate::pose::refine::RobustLoss::Cauchy(0.5 * threshold_px);
    // The estimator's unknown is odom_from_map (the rig from the world).
    opts.prior = prior.map(|(a, grown)| PosePrior { rig_from_world: inverse(&a.map_from_odom).to_rt(), covariance: *grown });
    match estimate_generalized_pose(&rig, &obs, &opts) {
        Ok(r) => {
            let covariance = r.covariance?;
            let anchor = Anchor { map_from_odom: inverse(&r.rig_from_world), covariance, time_s, path_m, num_inliers: r.stats.num_inliers };
            Some((anchor, r.inliers_per_frame))
        }
        Err(PoseError::NoPoseFound(_)) | Err(PoseError::DegeneratePoints(_)) | Err(PoseError::TooFewPoints { .. }) => None,
        Err(e) => {
            tracing::warn!("fusion estimate failed: {e}");
            None
        }
    }
}

/// Depth assumed for a frame's points before any anchor places them: a street's width.
const DEFAULT_DEPTH_M: f64 = 10.0;

/// The pixel error VIO drift between frame `w` and the current frame brings, at the frame's
/// median depth: translation drift over the path between them, and the yaw drift over the
/// time between them, which turns the camera and bends the path.
fn drift_px(w: &WindowFrame, anchor: Option<&Anchor>, cfg: &FusionConfig, time_s: f64, path_m: f64) -> f64 {
    let f = 0.5 * (w.focal.0 + w.focal.1);
    let depth = anchor.and_then(|a| median_depth(w, a)).unwrap_or(DEFAULT_DEPTH_M).max(1.0);
    let yaw = (cfg.drift.yaw_deg_per_min * (time_s - w.time_s).abs() / 60.0).to_radians();
    let shift = (cfg.drift.translation_per_m + yaw) * (path_m - w.path_m).abs();
    ((f * shift / depth).powi(2) + (f * yaw).powi(2)).sqrt()
}

/// Median depth of the frame's map points in its camera, placed through `a`.
fn median_depth(w: &WindowFrame, a: &Anchor) -> Option<f64> {
    let cam_from_map = super::anchor::compose(&w.cam_from_odom, &inverse(&a.map_from_odom));
    let mut z: Vec<f64> = w.xw.iter().map(|x| cam_from_map.transform(x).z).filter(|z| *z > 0.0).collect();
    if z.is_empty() {
        return None;
    }
    let mid = z.len() / 2;
    Some(*z.select_nth_unstable_by(mid, f64::total_cmp).1)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Index of (i, j), i ≤ j, in the row-major upper triangle of a 6×6 matrix.
fn upper_index(i: usize, j: usize) -> usize {
    i * 6 - i * (i + 1) / 2 + j
}
