//! Generalized gravity-aware LO-RANSAC absolute pose: several frames with known `cam_from_rig`
//! (the cameras of a generalized camera, e.g. the phone's odometry over a few frames) localized
//! jointly as one `rig_from_world`.
//!
//! The rig is the odometry's gravity-aligned frame (z up, like the world), so hypotheses come
//! from the upright generalized 2-point solver ([`ugp2p`]). The odometry's gravity is not
//! perfect: local optimisation and the final LM refine all six degrees of freedom, with a
//! residual r_tilt = (R·ẑ − ẑ)/σ_tilt that keeps R close to upright, and an optional Gaussian
//! prior on the pose. Errors, scoring (truncated MSAC, here in f64), LO+ and the covariance
//! follow the single-frame estimator ([`super::absolute`]); the parametrisation of the LM step
//! and of the covariance is that of [`super::refine`] with the rig in place of the camera:
//! R_world_from_rig ← exp([ω]×)·R_world_from_rig, C ← C + δC (C the rig origin in the world).

use nalgebra::{Matrix3, Matrix6, Rotation3, Vector2, Vector3, Vector6};

use super::absolute::{AbsolutePoseStats, PoseError};
use super::ransac::{lo_ransac, RansacOptions, RansacProblem};
use super::refine::{covariance_from_information, levenberg_marquardt, RefineOptions, RobustLoss};
use super::rotation::skew;
use super::ugp2p::ugp2p;
use super::{CamFromWorld, RtPose};

/// One frame of the generalized camera: its pose in the rig and its focal lengths (pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigFrame {
    pub cam_from_rig: RtPose,
    pub fx: f64,
    pub fy: f64,
    /// Weight of this frame's squared errors in the least squares (1: independent pixel noise
    /// only). Below 1 where an error the frame's points share, such as odometry drift, caps
    /// what its many points can tell; inlier tests ignore it.
    pub weight: f64,
}

impl RigFrame {
    /// A frame whose points carry independent pixel noise only.
    pub fn new(cam_from_rig: RtPose, fx: f64, fy: f64) -> Self {
        Self { cam_from_rig, fx, fy, weight: 1.0 }
    }
}

/// A 2D–3D correspondence seen by one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigObservation {
    /// Index into the frames.
    pub frame: usize,
    /// Undistorted normalized image point (x/z, y/z).
    pub xn: Vector2<f64>,
    /// World point.
    pub xw: Vector3<f64>,
}

/// Gaussian prior on the rig pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePrior {
    pub rig_from_world: RtPose,
    /// 6×6 covariance of [ω (rad, world-frame rotation perturbation), C (m, rig origin in the
    /// world)], as in `AbsolutePoseResult`.
    pub covariance: Matrix6<f64>,
}

/// Options of `estimate_generalized_pose`.
#[derive(Debug, Clone, PartialEq)]
pub struct GeneralizedPoseOptions {
    /// Inlier threshold, pixels: the normalized-plane error scaled by the frame's (fx, fy).
    pub max_reproj_error_px: f64,
    pub ransac: RansacOptions,
    /// LM iterations of each local optimisation (truncated loss at the threshold).
    pub lo_max_iterations: usize,
    /// 1-σ error of the rig's vertical axis, degrees (LO and the final LM weigh the tilt by it).
    pub tilt_sigma_deg: f64,
    /// Optional prior on the pose: a residual in LO and the final LM, and the first hypothesis.
    pub prior: Option<PosePrior>,
    /// Final refinement on the inliers (the loss scale is in pixels).
    pub refine: RefineOptions,
}

impl Default for GeneralizedPoseOptions {
    fn default() -> Self {
        Self {
            max_reproj_error_px: 12.0,
            ransac: RansacOptions::default(),
            lo_max_iterations: 5,
            tilt_sigma_deg: 0.5,
            prior: None,
            refine: RefineOptions { loss: RobustLoss::Cauchy(6.0), ..Default::default() },
        }
    }
}

/// The estimated rig pose with its inliers, stats and covariance.
#[derive(Debug, Clone)]
pub struct GeneralizedPoseResult {
    pub rig_from_world: CamFromWorld,
    /// One flag per observation: reprojection error below the threshold at the pose.
    pub inliers: Vec<bool>,
    /// Inliers of each frame.
    pub inliers_per_frame: Vec<usize>,
    /// `gravity_rejected` is always 0 (hypotheses are upright by construction).
    pub stats: AbsolutePoseStats,
    /// 6×6 covariance of [ω (rad), C (m)] (see the module docs), tilt and prior included; `None`
    /// with fewer than 4 inliers (the pixel noise cannot be estimated) or if not identifiable.
    pub covariance: Option<Matrix6<f64>>,
}

/// Squared residual standing in for a point behind its camera during LM (as `refine` does).
const BEHIND_S: f64 = 1e6;
/// Depth below which a point counts as behind the camera.
const MIN_DEPTH: f64 = 1e-9;
/// Inlier-threshold factors of the LO rounds (LO+, as in the single-frame estimator).
const LO_THRESHOLD_FACTORS: [f64; 5] = [3.0, 2.0, 1.0, 1.0, 1.0];
const SAMPLE_SIZE: usize = 2;
/// Early-exit check interval of the scoring loop.
const SCORE_BLOCK: usize = 64;

struct Frame {
    rc: Matrix3<f64>,
    tc: Vector3<f64>,
    fx: f64,
    fy: f64,
    weight: f64,
    /// The frame's observations in the sorted arrays.
    range: std::ops::Range<usize>,
}

/// Observations sorted by frame, so that scoring composes each frame's pose once.
struct Data {
    frames: Vec<Frame>,
    frame_of: Vec<usize>,
    xn: Vec<Vector2<f64>>,
    xw: Vec<Vector3<f64>>,
    thr2: f64,
}

impl Data {
    /// cam_from_world of frame `f` at rig_from_world (r, t).
    #[inline]
    fn cam_from_world(&self, f: usize, r: &Matrix3<f64>, t: &Vector3<f64>) -> (Matrix3<f64>, Vector3<f64>) {
        let fr = &self.frames[f];
        (fr.rc * r, fr.rc * t + fr.tc)
    }

    /// Squared pixel error of observation `i` given its frame's cam_from_world; ∞ behind it.
    #[inline(always)]
    fn err2(&self, i: usize, fr: &Frame, r: &Matrix3<f64>, t: &Vector3<f64>) -> f64 {
        let p = r * self.xw[i] + t;
        if !(p.z > MIN_DEPTH) {
            return f64::INFINITY;
        }
        let iz = 1.0 / p.z;
        let ex = fr.fx * (p.x * iz - self.xn[i].x);
        let ey = fr.fy * (p.y * iz - self.xn[i].y);
        ex * ex + ey * ey
    }

    /// Σ weight·min(e², τ²), or `None` as soon as the partial sum exceeds `bound`.
    fn score(&self, m: &RtPose, bound: f64) -> Option<f64> {
        let mut total = 0.0;
        for (f, fr) in self.frames.iter().enumerate() {
            let (r, t) = self.cam_from_world(f, &m.r, &m.t);
            let mut start = fr.range.start;
            while start < fr.range.end {
                let end = (start + SCORE_BLOCK).min(fr.range.end);
                let mut block = 0.0;
                for i in start..end {
                    block += self.err2(i, fr, &r, &t).min(self.thr2);
                }
                total += fr.weight * block;
                if total > bound {
                    return None;
                }
                start = end;
            }
        }
        Some(total)
    }

    /// Sorted indices with squared error below `thr2` (px²).
    fn inliers_at(&self, m: &RtPose, thr2: f64, out: &mut Vec<usize>) {
        out.clear();
        for (f, fr) in self.frames.iter().enumerate() {
            let (r, t) = self.cam_from_world(f, &m.r, &m.t);
            out.extend(fr.range.clone().filter(|&i| self.err2(i, fr, &r, &t) < thr2));
        }
    }

    fn depth(&self, i: usize, m: &RtPose) -> f64 {
        let (r, t) = self.cam_from_world(self.frame_of[i], &m.r, &m.t);
        (r * self.xw[i] + t).z
    }
}

/// The prior as a whitened residual L⁻¹·[log(R_wr·R_wr,pᵀ), C − C_p] with Σ = L·Lᵀ.
struct WhitenedPrior {
    pose: RtPose,
    /// R_world_from_rig of the prior, and the rig origin.
    r_wr: Matrix3<f64>,
    c: Vector3<f64>,
    l_inv: Matrix6<f64>,
}

/// The non-pixel residuals: tilt and prior.
struct Priors {
    tilt_sigma_rad: f64,
    prior: Option<WhitenedPrior>,
}

/// Inverse left Jacobian of SO(3): log(exp(δ)·exp(φ)) ≈ φ + J_l⁻¹(φ)·δ.
fn so3_left_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let th2 = phi.norm_squared();
    let k = skew(phi);
    let coef = if th2 < 1e-8 {
        1.0 / 12.0 + th2 / 720.0
    } else {
        let th = th2.sqrt();
        1.0 / th2 - (1.0 + th.cos()) / (2.0 * th * th.sin())
    };
    Matrix3::identity() - 0.5 * k + coef * k * k
}

fn log_so3(m: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix_unchecked(*m).scaled_axis()
}

impl Priors {
    /// Σ|r|², JᵀJ and Jᵀr of the tilt and prior residuals at rig_from_world rotation `r` and
    /// rig origin `c`.
    fn terms(&self, r: &Matrix3<f64>, c: &Vector3<f64>) -> (f64, Matrix6<f64>, Vector6<f64>) {
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        // Tilt: R·ẑ → ẑ; ∂(R·ẑ)/∂ω = R·[ẑ]× (R ← R·exp(−ω)).
        let z = Vector3::z();
        let rt = (r * z - z) / self.tilt_sigma_rad;
        let jt = r * skew(&z) / self.tilt_sigma_rad;
        let mut cost = rt.norm_squared();
        h.fixed_view_mut::<3, 3>(0, 0).copy_from(&(jt.transpose() * jt));
        g.fixed_rows_mut::<3>(0).copy_from(&(jt.transpose() * rt));
        if let Some(p) = &self.prior {
            let e_w = log_so3(&(r.transpose() * p.r_wr.transpose()));
            let mut e = Vector6::zeros();
            e.fixed_rows_mut::<3>(0).copy_from(&e_w);
            e.fixed_rows_mut::<3>(3).copy_from(&(c - p.c));
            let mut je = Matrix6::identity();
            je.fixed_view_mut::<3, 3>(0, 0).copy_from(&so3_left_jacobian_inv(&e_w));
            let res = p.l_inv * e;
            let j = p.l_inv * je;
            cost += res.norm_squared();
            h += j.transpose() * j;
            g += j.transpose() * res;
        }
        (cost, h, g)
    }
}

/// Σ loss(|r|²) over `idx` plus the tilt and prior terms.
fn lm_cost(data: &Data, pri: &Priors, idx: &[usize], r: &Matrix3<f64>, c: &Vector3<f64>, loss: RobustLoss) -> f64 {
    let t = -(r * c);
    let cams: Vec<_> = (0..data.frames.len()).map(|f| data.cam_from_world(f, r, &t)).collect();
    let mut total = 0.0;
    for &i in idx {
        let f = data.frame_of[i];
        let fr = &data.frames[f];
        let e2 = data.err2(i, fr, &cams[f].0, &cams[f].1);
        total += fr.weight * loss.cost(if e2.is_finite() { e2 } else { BEHIND_S });
    }
    total + pri.terms(r, c).0
}

/// JᵀWJ, JᵀWr, Σ|r|² and the count of the pixel residuals over `idx` (W from the loss; `None` =
/// unweighted), plus the tilt and prior terms if `pri` is given.
fn normal_equations(
    data: &Data,
    pri: Option<&Priors>,
    idx: &[usize],
    r: &Matrix3<f64>,
    c: &Vector3<f64>,
    loss: Option<RobustLoss>,
) -> (Matrix6<f64>, Vector6<f64>, f64, usize) {
    let rcam: Vec<Matrix3<f64>> = data.frames.iter().map(|fr| fr.rc * r).collect();
    let mut h = Matrix6::zeros();
    let mut grad = Vector6::zeros();
    let mut sum_s = 0.0;
    let mut used = 0;
    for &i in idx {
        let f = data.frame_of[i];
        let fr = &data.frames[f];
        let d = data.xw[i] - c;
        let p = rcam[f] * d + fr.tc;
        if !(p.z > MIN_DEPTH) {
            continue;
        }
        let iz = 1.0 / p.z;
        let (u, v) = (p.x * iz, p.y * iz);
        let rx = fr.fx * (u - data.xn[i].x);
        let ry = fr.fy * (v - data.xn[i].y);
        let s = rx * rx + ry * ry;
        let w = fr.weight * loss.map_or(1.0, |l| l.weight(s));
        sum_s += s;
        used += 1;
        if w == 0.0 {
            continue;
        }
        // ∂r/∂p_cam rows times R_cam; with p_cam = R_cam·(X − C) + t_c the Jacobian rows are
        // [a × d, −a] exactly as for a single camera.
        let ax = rcam[f].tr_mul(&Vector3::new(fr.fx * iz, 0.0, -fr.fx * u * iz));
        let ay = rcam[f].tr_mul(&Vector3::new(0.0, fr.fy * iz, -fr.fy * v * iz));
        let (wx, wy) = (ax.cross(&d), ay.cross(&d));
        let jx = Vector6::new(wx.x, wx.y, wx.z, -ax.x, -ax.y, -ax.z);
        let jy = Vector6::new(wy.x, wy.y, wy.z, -ay.x, -ay.y, -ay.z);
        h.syger(w, &jx, &jx, 1.0);
        h.syger(w, &jy, &jy, 1.0);
        grad += (w * rx) * jx + (w * ry) * jy;
    }
    // `syger` fills the lower triangle only.
    h.fill_upper_triangle_with_lower_triangle();
    if let Some(pri) = pri {
        let (_, hp, gp) = pri.terms(r, c);
        h += hp;
        grad += gp;
    }
    (h, grad, sum_s, used)
}

/// LM on `idx` with the loss, the tilt residual and the prior (as `refine::refine_pose`).
fn refine(data: &Data, pri: &Priors, idx: &[usize], init: &RtPose, opts: &RefineOptions) -> (RtPose, usize) {
    let out = levenberg_marquardt(
        init,
        opts,
        |r, c| lm_cost(data, pri, idx, r, c, opts.loss),
        |r, c| {
            let (h, g, _, _) = normal_equations(data, Some(pri), idx, r, c, Some(opts.loss));
            (h, g)
        },
    );
    (out.pose, out.iterations)
}

/// (JᵀJ/σ̂² + J_tiltᵀJ_tilt + J_priorᵀJ_prior)⁻¹ at `pose`, σ̂² = Σ|r|²/(2n − 6) per coordinate
/// (as `refine::pose_covariance`).
fn covariance(data: &Data, pri: &Priors, idx: &[usize], pose: &RtPose) -> Option<Matrix6<f64>> {
    let c = -(pose.r.transpose() * pose.t);
    let (h, _, sum_s, used) = normal_equations(data, None, idx, &pose.r, &c, None);
    if used < 4 {
        return None;
    }
    let sigma2 = (sum_s / ((2 * used) as f64 - 6.0)).max(1e-12);
    covariance_from_information(&(h / sigma2 + pri.terms(&pose.r, &c).1))
}

/// The estimation problem seen by the generic loop.
struct GeneralizedProblem<'a> {
    data: &'a Data,
    pri: &'a Priors,
    /// Ray of each observation in the rig: camera centre and unit direction.
    origins: Vec<Vector3<f64>>,
    dirs: Vec<Vector3<f64>>,
    /// The prior pose, handed to the loop with the first sample's hypotheses.
    prior_pending: Option<RtPose>,
    lo_opts: RefineOptions,
    scratch_idx: Vec<usize>,
}

impl RansacProblem for GeneralizedProblem<'_> {
    type Model = RtPose;

    fn sample_size(&self) -> usize {
        SAMPLE_SIZE
    }

    fn num_data(&self) -> usize {
        self.data.xw.len()
    }

    fn minimal_solve(&mut self, s: &[usize], out: &mut Vec<RtPose>) {
        out.clear();
        let (a, b) = (s[0], s[1]);
        // One world point twice (the same observation, or one point seen by two frames) leaves
        // the rotation free.
        if a != b && self.data.xw[a] != self.data.xw[b] {
            ugp2p(
                [&self.origins[a], &self.origins[b]],
                [&self.dirs[a], &self.dirs[b]],
                [&self.data.xw[a], &self.data.xw[b]],
                out,
            );
            // Both sampled points must lie in front of their cameras.
            out.retain(|m| self.data.depth(a, m) > MIN_DEPTH && self.data.depth(b, m) > MIN_DEPTH);
        }
        if let Some(p) = self.prior_pending.take() {
            out.push(p);
        }
    }

    fn score(&self, m: &RtPose, bound: f64) -> Option<f64> {
        self.data.score(m, bound)
    }

    fn count_inliers(&self, m: &RtPose) -> usize {
        let mut idx = Vec::new();
        self.data.inliers_at(m, self.data.thr2, &mut idx);
        idx.len()
    }

    fn local_optimize(&mut self, m: &RtPose) -> Option<RtPose> {
        // LO+: inliers at a threshold shrinking from 3τ to τ, LM on them, re-collect (hypotheses
        // are exactly upright while the rig may be tilted, so they explain more points at 3τ).
        let mut idx = std::mem::take(&mut self.scratch_idx);
        let thr2 = self.data.thr2;
        let mut cur = *m;
        let mut prev = 0;
        let mut refined = false;
        for &k in LO_THRESHOLD_FACTORS.iter() {
            self.data.inliers_at(&cur, k * k * thr2, &mut idx);
            if idx.len() <= SAMPLE_SIZE || (k == 1.0 && idx.len() <= prev && refined) {
                break;
            }
            prev = idx.len();
            let opts = RefineOptions { loss: RobustLoss::Truncated(k * thr2.sqrt()), ..self.lo_opts.clone() };
            cur = refine(self.data, self.pri, &idx, &cur, &opts).0;
            refined = true;
        }
        self.scratch_idx = idx;
        refined.then_some(cur)
    }
}

fn rotation_ok(r: &Matrix3<f64>) -> bool {
    r.iter().all(|v| v.is_finite()) && (r.transpose() * r - Matrix3::identity()).norm() < 1e-6 && r.determinant() > 0.0
}

fn validate(frames: &[RigFrame], obs: &[RigObservation], opts: &GeneralizedPoseOptions) -> Result<Priors, PoseError> {
    let thr = opts.max_reproj_error_px;
    if !(thr.is_finite() && thr > 0.0) {
        return Err(PoseError::InvalidThreshold(thr));
    }
    let ro = &opts.ransac;
    if !(ro.confidence > 0.0 && ro.confidence < 1.0) {
        return Err(PoseError::InvalidOptions(format!("confidence {} must be in (0, 1)", ro.confidence)));
    }
    if ro.max_trials == 0 || ro.min_trials > ro.max_trials {
        return Err(PoseError::InvalidOptions(format!(
            "trials must satisfy 0 ≤ min ({}) ≤ max ({}) and max > 0",
            ro.min_trials, ro.max_trials
        )));
    }
    if !(ro.dyn_trials_mult.is_finite() && ro.dyn_trials_mult > 0.0) {
        return Err(PoseError::InvalidOptions(format!("dyn_trials_mult {} must be positive", ro.dyn_trials_mult)));
    }
    let ts = opts.tilt_sigma_deg;
    if !(ts.is_finite() && ts > 0.0) {
        return Err(PoseError::InvalidOptions(format!("tilt_sigma_deg {ts} must be finite and positive")));
    }
    for (frame, f) in frames.iter().enumerate() {
        let reason = if !rotation_ok(&f.cam_from_rig.r) {
            "cam_from_rig rotation is not a finite rotation matrix"
        } else if !f.cam_from_rig.t.iter().all(|v| v.is_finite()) {
            "cam_from_rig translation is not finite"
        } else if !(f.fx.is_finite() && f.fx > 0.0 && f.fy.is_finite() && f.fy > 0.0) {
            "focal lengths must be finite and positive"
        } else if !(f.weight.is_finite() && f.weight > 0.0) {
            "weight must be finite and positive"
        } else {
            continue;
        };
        return Err(PoseError::InvalidFrame { frame, reason });
    }
    if obs.len() < SAMPLE_SIZE {
        return Err(PoseError::TooFewPoints { got: obs.len(), need: SAMPLE_SIZE, mode: "ugp2p" });
    }
    for (index, o) in obs.iter().enumerate() {
        if o.frame >= frames.len() {
            return Err(PoseError::FrameOutOfRange { index, frame: o.frame, frames: frames.len() });
        }
        if !(o.xn.x.is_finite() && o.xn.y.is_finite()) {
            return Err(PoseError::NonFinitePoint2d { index, x: o.xn.x, y: o.xn.y });
        }
        if !o.xw.iter().all(|v| v.is_finite()) {
            return Err(PoseError::NonFinitePoint3d { index, x: o.xw.x, y: o.xw.y, z: o.xw.z });
        }
    }
    let n = obs.len() as f64;
    let centroid = obs.iter().map(|o| o.xw).sum::<Vector3<f64>>() / n;
    let spread = obs.iter().map(|o| (o.xw - centroid).norm_squared()).sum::<f64>() / n;
    if !(spread > 1e-20 * (1.0 + centroid.norm_squared())) {
        return Err(PoseError::DegeneratePoints("coincident"));
    }
    let prior = match &opts.prior {
        None => None,
        Some(p) => {
            let pose = p.rig_from_world;
            if !rotation_ok(&pose.r) || !pose.t.iter().all(|v| v.is_finite()) {
                return Err(PoseError::InvalidOptions("prior pose is not a finite rigid transform".into()));
            }
            let cov = p.covariance;
            let asym = (cov - cov.transpose()).amax();
            let chol =
                (cov.iter().all(|v| v.is_finite()) && asym <= 1e-9 * cov.amax()).then(|| cov.cholesky()).flatten();
            let l_inv = chol.and_then(|ch| ch.l().try_inverse()).filter(|m| m.iter().all(|v| v.is_finite()));
            let Some(l_inv) = l_inv else {
                return Err(PoseError::InvalidOptions(
                    "prior covariance must be finite, symmetric and positive definite".into(),
                ));
            };
            Some(WhitenedPrior { pose, r_wr: pose.r.transpose(), c: -(pose.r.transpose() * pose.t), l_inv })
        }
    };
    Ok(Priors { tilt_sigma_rad: ts.to_radians(), prior })
}

/// Robust rig_from_world from observations of world points by frames with known cam_from_rig.
///
/// The rig frame must be gravity-aligned with z up (as the world): hypotheses are upright, and
/// the final pose deviates from upright only as far as the data and `tilt_sigma_deg` allow.
pub fn estimate_generalized_pose(
    frames: &[RigFrame],
    obs: &[RigObservation],
    opts: &GeneralizedPoseOptions,
) -> Result<GeneralizedPoseResult, PoseError> {
    let pri = validate(frames, obs, opts)?;
    let n = obs.len();
    let thr = opts.max_reproj_error_px;
    // Sort by frame (stable, so equal seeds give equal results); `order[k]` is the input index.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&i| obs[i].frame);
    let mut data = Data {
        frames: Vec::with_capacity(frames.len()),
        frame_of: order.iter().map(|&i| obs[i].frame).collect(),
        xn: order.iter().map(|&i| obs[i].xn).collect(),
        xw: order.iter().map(|&i| obs[i].xw).collect(),
        thr2: thr * thr,
    };
    let mut start = 0;
    for (f, fr) in frames.iter().enumerate() {
        let end = start + data.frame_of[start..].iter().take_while(|&&g| g == f).count();
        data.frames.push(Frame {
            rc: fr.cam_from_rig.r,
            tc: fr.cam_from_rig.t,
            fx: fr.fx,
            fy: fr.fy,
            weight: fr.weight,
            range: start..end,
        });
        start = end;
    }
    let origins: Vec<Vector3<f64>> = frames.iter().map(|f| -(f.cam_from_rig.r.tr_mul(&f.cam_from_rig.t))).collect();
    let mut problem = GeneralizedProblem {
        data: &data,
        pri: &pri,
        origins: data.frame_of.iter().map(|&f| origins[f]).collect(),
        dirs: (0..n)
            .map(|i| {
                frames[data.frame_of[i]]
                    .cam_from_rig
                    .r
                    .tr_mul(&Vector3::new(data.xn[i].x, data.xn[i].y, 1.0))
                    .normalize()
            })
            .collect(),
        prior_pending: pri.prior.as_ref().map(|p| p.pose),
        lo_opts: RefineOptions {
            loss: RobustLoss::Truncated(thr),
            max_iterations: opts.lo_max_iterations,
            ..opts.refine.clone()
        },
        scratch_idx: Vec::with_capacity(n),
    };
    let (best, rstats) = lo_ransac(&mut problem, &opts.ransac).ok_or(PoseError::NoPoseFound(0))?;
    if rstats.num_inliers <= SAMPLE_SIZE {
        return Err(PoseError::NoPoseFound(SAMPLE_SIZE));
    }

    // Final refinement on the inliers. It is kept unless it is worse in the truncated score plus
    // the tilt and prior terms (the score alone would undo the prior's pull).
    let mut idx = Vec::with_capacity(n);
    data.inliers_at(&best, data.thr2, &mut idx);
    let (refined, refine_iterations) = refine(&data, &pri, &idx, &best, &opts.refine);
    let objective =
        |m: &RtPose| data.score(m, f64::INFINITY).unwrap_or(f64::INFINITY) + pri.terms(&m.r, &-(m.r.tr_mul(&m.t))).0;
    let pose = if objective(&refined) <= objective(&best) * 1.01 { refined } else { best };

    // Inliers, errors and covariance at the final pose.
    let mut inliers = vec![false; n];
    let mut inliers_per_frame = vec![0; frames.len()];
    let mut errs = Vec::with_capacity(n);
    let mut score = 0.0;
    idx.clear();
    for (f, fr) in data.frames.iter().enumerate() {
        let (r, t) = data.cam_from_world(f, &pose.r, &pose.t);
        for i in fr.range.clone() {
            let e2 = data.err2(i, fr, &r, &t);
            score += e2.min(data.thr2);
            if e2 < data.thr2 {
                inliers[order[i]] = true;
                inliers_per_frame[f] += 1;
                errs.push(e2.sqrt());
                idx.push(i);
            }
        }
    }
    if errs.len() <= SAMPLE_SIZE {
        return Err(PoseError::NoPoseFound(SAMPLE_SIZE));
    }
    let m = errs.len();
    let mean = errs.iter().sum::<f64>() / m as f64;
    errs.sort_by(|a, b| a.total_cmp(b));
    let median = if m % 2 == 1 { errs[m / 2] } else { 0.5 * (errs[m / 2 - 1] + errs[m / 2]) };
    let stats = AbsolutePoseStats {
        trials: rstats.trials,
        gravity_rejected: rstats.rejected,
        local_optimizations: rstats.local_optimizations,
        refine_iterations,
        num_inliers: m,
        inlier_ratio: m as f64 / n as f64,
        score,
        mean_reproj_error_px: mean,
        median_reproj_error_px: median,
    };
    Ok(GeneralizedPoseResult {
        rig_from_world: CamFromWorld::from_rt(&pose),
        inliers,
        inliers_per_frame,
        stats,
        covariance: covariance(&data, &pri, &idx, &pose),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::rotation::{exp_so3, rotation_angle_deg};
    use rand::{Rng, SeedableRng};
    use std::f64::consts::PI;

    type TestRng = rand_pcg::Pcg64;

    fn gauss(rng: &mut TestRng) -> f64 {
        let u: f64 = rng.random_range(1e-12..1.0);
        let v: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
    }

    /// A camera at `o` in the rig looking along yaw/pitch, image y down (rig z up).
    fn cam_from_rig(o: Vector3<f64>, yaw: f64, pitch: f64) -> RtPose {
        let z = Vector3::new(yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), pitch.sin());
        let x = (-Vector3::z()).cross(&z).normalize();
        let y = z.cross(&x);
        let r = Matrix3::from_columns(&[x, y, z]).transpose();
        RtPose { r, t: -(r * o) }
    }

    fn centre(p: &RtPose) -> Vector3<f64> {
        -(p.r.transpose() * p.t)
    }

    /// (rig-origin error m, rotation error deg).
    fn errors(est: &CamFromWorld, truth: &RtPose) -> (f64, f64) {
        ((est.centre() - centre(truth)).norm(), rotation_angle_deg(&est.rotation_matrix(), &truth.r))
    }

    struct Scene {
        frames: Vec<RigFrame>,
        obs: Vec<RigObservation>,
        truth: RtPose,
        is_inlier: Vec<bool>,
    }

    /// A rig pose with yaw anywhere and the given tilt, a few metres of camera baseline, and
    /// `per_frame[f]` observations of frame f (depth 2–20 m), a fraction of them outliers
    /// (random image points), pixel noise σ = `noise_px`. Observations of frames interleave.
    fn scene(rng: &mut TestRng, per_frame: &[usize], outliers: f64, noise_px: f64, tilt: Vector2<f64>) -> Scene {
        let yaw: f64 = rng.random_range(-PI..PI);
        let r = exp_so3(&Vector3::new(tilt.x, tilt.y, 0.0)) * exp_so3(&Vector3::new(0.0, 0.0, yaw));
        let c = Vector3::new(rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0), rng.random_range(-2.0..2.0));
        let truth = RtPose { r, t: -(r * c) };
        let frames: Vec<RigFrame> = (0..per_frame.len())
            .map(|f| {
                let o = Vector3::new(0.6 * f as f64, 0.4 * (f as f64).sin(), 0.05 * f as f64);
                let cam = cam_from_rig(o, rng.random_range(-PI..PI), rng.random_range(-0.2..0.2));
                let focal = 500.0 + 100.0 * f as f64;
                RigFrame::new(cam, focal, focal * 1.01)
            })
            .collect();
        let mut obs = Vec::new();
        let mut is_inlier = Vec::new();
        let mut left = per_frame.to_vec();
        while left.iter().any(|&k| k > 0) {
            for (f, k) in left.iter_mut().enumerate() {
                if *k == 0 {
                    continue;
                }
                *k -= 1;
                let fr = &frames[f];
                let z: f64 = rng.random_range(2.0..20.0);
                let (a, b): (f64, f64) = (rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6));
                let x_rig = fr.cam_from_rig.r.tr_mul(&(Vector3::new(a * z, b * z, z) - fr.cam_from_rig.t));
                let xw = truth.r.tr_mul(&(x_rig - truth.t));
                let inlier = rng.random::<f64>() >= outliers;
                let xn = if inlier {
                    Vector2::new(a + noise_px * gauss(rng) / fr.fx, b + noise_px * gauss(rng) / fr.fy)
                } else {
                    Vector2::new(rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6))
                };
                obs.push(RigObservation { frame: f, xn, xw });
                is_inlier.push(inlier);
            }
        }
        Scene { frames, obs, truth, is_inlier }
    }

    fn opts(seed: u64) -> GeneralizedPoseOptions {
        GeneralizedPoseOptions { ransac: RansacOptions { seed, ..Default::default() }, ..Default::default() }
    }

    #[test]
    fn recovers_rig_pose_from_four_frames_with_outliers() {
        for seed in 0..5 {
            let mut rng = TestRng::seed_from_u64(100 + seed);
            let s = scene(&mut rng, &[100; 4], 0.3, 1.0, Vector2::zeros());
            let res = estimate_generalized_pose(&s.frames, &s.obs, &opts(seed)).unwrap();
            let (dc, dr) = errors(&res.rig_from_world, &s.truth);
            assert!(dc < 0.05 && dr < 0.2, "seed {seed}: {dc} m, {dr} deg");
            let hits = (0..s.obs.len()).filter(|&i| res.inliers[i] && s.is_inlier[i]).count();
            let false_pos = (0..s.obs.len()).filter(|&i| res.inliers[i] && !s.is_inlier[i]).count();
            let true_inliers = s.is_inlier.iter().filter(|&&b| b).count();
            assert!(hits as f64 >= 0.98 * true_inliers as f64, "seed {seed}: {hits}/{true_inliers}");
            assert!(false_pos <= 3, "seed {seed}: {false_pos} outliers accepted");
            assert_eq!(res.stats.num_inliers, hits + false_pos);
            assert!(res.stats.median_reproj_error_px < 2.0, "{:?}", res.stats);
        }
    }

    /// Hypotheses are exactly upright, so a tilted rig is only found if LO and the final LM
    /// refine the tilt (0.3° is 2.6–5 px here, well inside the threshold).
    #[test]
    fn tilted_rig_is_recovered() {
        for seed in 0..3 {
            let mut rng = TestRng::seed_from_u64(200 + seed);
            let tilt = Vector2::new(0.3f64.to_radians(), 0.0);
            let s = scene(&mut rng, &[100; 4], 0.3, 1.0, tilt);
            let res = estimate_generalized_pose(&s.frames, &s.obs, &opts(seed)).unwrap();
            let (dc, dr) = errors(&res.rig_from_world, &s.truth);
            assert!(dc < 0.05 && dr < 0.05, "seed {seed}: {dc} m, {dr} deg");
            let up = res.rig_from_world.rotation * Vector3::z();
            let est_tilt = up.angle(&Vector3::z()).to_degrees();
            assert!((est_tilt - 0.3).abs() < 0.05, "seed {seed}: tilt {est_tilt} deg");
        }
    }

    #[test]
    fn inliers_per_frame_are_counted() {
        let mut rng = TestRng::seed_from_u64(300);
        let s = scene(&mut rng, &[50, 0, 80, 20], 0.3, 1.0, Vector2::zeros());
        let o = opts(1);
        let res = estimate_generalized_pose(&s.frames, &s.obs, &o).unwrap();
        assert_eq!(res.inliers.len(), s.obs.len());
        assert_eq!(res.inliers_per_frame.len(), 4);
        assert_eq!(res.inliers_per_frame[1], 0);
        // The mask is in input order: recompute each observation's error at the pose.
        let pose = res.rig_from_world.to_rt();
        let thr = o.max_reproj_error_px;
        for (i, ob) in s.obs.iter().enumerate() {
            let fr = &s.frames[ob.frame];
            let p = fr.cam_from_rig.r * (pose.r * ob.xw + pose.t) + fr.cam_from_rig.t;
            let e = Vector2::new(fr.fx * (p.x / p.z - ob.xn.x), fr.fy * (p.y / p.z - ob.xn.y)).norm();
            assert_eq!(res.inliers[i], p.z > 0.0 && e < thr, "observation {i}: {e} px");
        }
        for f in 0..4 {
            let from_mask = (0..s.obs.len()).filter(|&i| s.obs[i].frame == f && res.inliers[i]).count();
            let truth = (0..s.obs.len()).filter(|&i| s.obs[i].frame == f && s.is_inlier[i]).count();
            assert_eq!(res.inliers_per_frame[f], from_mask, "frame {f}");
            assert!(from_mask.abs_diff(truth) <= 1, "frame {f}: {from_mask} vs {truth} true inliers");
        }
        assert_eq!(res.inliers_per_frame.iter().sum::<usize>(), res.stats.num_inliers);
    }

    /// ω error with R_wr,est = exp(ω)·R_wr,true, and the rig-origin error.
    fn error_vector(est: &CamFromWorld, truth: &RtPose) -> Vector6<f64> {
        let e = est.to_rt();
        let w = log_so3(&(e.r.transpose() * truth.r));
        let dc = est.centre() - centre(truth);
        Vector6::new(w.x, w.y, w.z, dc.x, dc.y, dc.z)
    }

    /// 2 px of noise, so that the σ̂² scaling matters.
    #[test]
    fn covariance_is_consistent() {
        let sigma_tilt = 0.5f64.to_radians();
        let seeds = 12;
        let mut chi2 = 0.0;
        for seed in 0..seeds {
            let mut rng = TestRng::seed_from_u64(400 + seed);
            // Tilt drawn from the prior the estimator assumes.
            let tilt = Vector2::new(gauss(&mut rng), gauss(&mut rng)) * sigma_tilt;
            let s = scene(&mut rng, &[40; 3], 0.2, 2.0, tilt);
            let res = estimate_generalized_pose(&s.frames, &s.obs, &opts(seed)).unwrap();
            let cov = res.covariance.expect("covariance");
            let e = error_vector(&res.rig_from_world, &s.truth);
            for k in 0..6 {
                assert!(
                    e[k].abs() < 4.0 * cov[(k, k)].sqrt(),
                    "seed {seed} axis {k}: {} vs σ {}",
                    e[k],
                    cov[(k, k)].sqrt()
                );
            }
            chi2 += (e.transpose() * cov.try_inverse().unwrap() * e)[0];
        }
        // E[χ²₆] = 6; the mean over 12 seeds has σ ≈ 1.
        let mean = chi2 / seeds as f64;
        assert!(mean > 2.5 && mean < 12.0, "mean χ² {mean}");
    }

    #[test]
    fn a_frame_weight_scales_its_pull() {
        // Frame 1's observations all come from a pose 1 m off; at weight 1 they pull the rig
        // towards it, at a small weight frame 0 decides.
        let mut rng = TestRng::seed_from_u64(21);
        let s = scene(&mut rng, &[100, 100], 0.0, 0.5, Vector2::zeros());
        let shift = Vector3::new(1.0, 0.0, 0.0);
        let obs: Vec<RigObservation> = s
            .obs
            .iter()
            .map(|o| if o.frame == 1 { RigObservation { xw: o.xw + shift, ..*o } } else { *o })
            .collect();
        // Every observation an inlier, least squares without a robust loss.
        let mut opts = opts(5);
        opts.max_reproj_error_px = 1e4;
        opts.refine.loss = RobustLoss::Cauchy(1e4);
        let err = |w: f64| {
            let mut frames = s.frames.clone();
            frames[1].weight = w;
            let r = estimate_generalized_pose(&frames, &obs, &opts).unwrap();
            (centre(&r.rig_from_world.to_rt()) - centre(&s.truth)).norm()
        };
        let (heavy, light) = (err(1.0), err(1e-3));
        assert!(light < 0.05, "{light} m");
        assert!(heavy > 0.3, "{heavy} m");
    }

    /// One frame, three far points in a narrow cone: the distance along the view axis is weakly
    /// determined (2 m moves the points ~1 px), so a tight prior 2 m behind the truth wins.
    #[test]
    fn prior_pulls_a_weak_case_toward_it() {
        let r = exp_so3(&Vector3::new(0.0, 0.0, 0.7));
        let truth = RtPose { r, t: -(r * Vector3::new(10.0, -20.0, 1.5)) };
        let frame = RigFrame::new(cam_from_rig(Vector3::zeros(), 0.3, 0.0), 500.0, 500.0);
        let pts = [(0.04, -0.03, 45.0), (-0.05, 0.02, 55.0), (0.01, 0.05, 50.0)];
        let obs: Vec<RigObservation> = pts
            .iter()
            .map(|&(a, b, z)| {
                let x_rig = frame.cam_from_rig.r.tr_mul(&(Vector3::new(a * z, b * z, z) - frame.cam_from_rig.t));
                RigObservation { frame: 0, xn: Vector2::new(a, b), xw: truth.r.tr_mul(&(x_rig - truth.t)) }
            })
            .collect();
        // View axis in the world; the prior centre sits 2 m behind the true one along it.
        let axis = truth.r.tr_mul(&frame.cam_from_rig.r.tr_mul(&Vector3::z()));
        let prior_c = centre(&truth) - 2.0 * axis;
        let prior_pose = RtPose { r: truth.r, t: -(truth.r * prior_c) };
        let cov = Matrix6::from_diagonal(&Vector6::new(1e-4, 1e-4, 1e-4, 0.0025, 0.0025, 0.0025));
        let frames = [frame];

        let free = estimate_generalized_pose(&frames, &obs, &opts(0)).unwrap();
        assert!((free.rig_from_world.centre() - centre(&truth)).norm() < 1e-3);

        let o = GeneralizedPoseOptions {
            prior: Some(PosePrior { rig_from_world: prior_pose, covariance: cov }),
            ..opts(0)
        };
        let res = estimate_generalized_pose(&frames, &obs, &o).unwrap();
        let c = res.rig_from_world.centre();
        assert!((c - prior_c).norm() < 0.3, "{} m from the prior", (c - prior_c).norm());
        assert_eq!(res.stats.num_inliers, 3);
    }

    /// The prior is scored with the first sample: with one trial at 80 % outliers only it
    /// can give the pose.
    #[test]
    fn prior_is_scored_as_first_hypothesis() {
        let mut rng = TestRng::seed_from_u64(500);
        let s = scene(&mut rng, &[60; 2], 0.8, 1.0, Vector2::zeros());
        let one_trial = GeneralizedPoseOptions {
            ransac: RansacOptions { max_trials: 1, seed: 3, ..Default::default() },
            ..Default::default()
        };
        let without = estimate_generalized_pose(&s.frames, &s.obs, &one_trial);
        assert!(without.map_or(true, |r| errors(&r.rig_from_world, &s.truth).0 > 1.0));
        // The prior is 0.3 m and 0.5° off; the result must be the data's, not the prior's.
        let off = exp_so3(&Vector3::new(0.0, 0.0, 0.5f64.to_radians()));
        let prior_c = centre(&s.truth) + Vector3::new(0.3, 0.0, 0.0);
        let pr = s.truth.r * off;
        let prior = PosePrior {
            rig_from_world: RtPose { r: pr, t: -(pr * prior_c) },
            covariance: Matrix6::from_diagonal(&Vector6::new(1e-4, 1e-4, 1e-4, 1.0, 1.0, 1.0)),
        };
        let o = GeneralizedPoseOptions { prior: Some(prior), ..one_trial };
        let res = estimate_generalized_pose(&s.frames, &s.obs, &o).unwrap();
        let (dc, dr) = errors(&res.rig_from_world, &s.truth);
        assert!(dc < 0.05 && dr < 0.2, "{dc} m, {dr} deg");
        assert_eq!(res.stats.trials, 1);
    }

    #[test]
    fn lm_jacobians_match_finite_differences() {
        let mut rng = TestRng::seed_from_u64(600);
        let s = scene(&mut rng, &[10; 3], 0.0, 3.0, Vector2::new(0.01, -0.02));
        let o = GeneralizedPoseOptions {
            prior: Some(PosePrior {
                rig_from_world: RtPose {
                    r: exp_so3(&Vector3::new(0.1, -0.2, 0.3)) * s.truth.r,
                    t: s.truth.t + Vector3::new(0.5, 0.2, -0.1),
                },
                covariance: Matrix6::from_fn(|i, j| if i == j { 0.01 } else { 0.002 }),
            }),
            ..Default::default()
        };
        let pri = validate(&s.frames, &s.obs, &o).unwrap();
        let mut data = Data { frames: Vec::new(), frame_of: Vec::new(), xn: Vec::new(), xw: Vec::new(), thr2: 144.0 };
        for (f, fr) in s.frames.iter().enumerate() {
            let start = data.xw.len();
            for ob in s.obs.iter().filter(|ob| ob.frame == f) {
                data.frame_of.push(f);
                data.xn.push(ob.xn);
                data.xw.push(ob.xw);
            }
            let range = start..data.xw.len();
            data.frames.push(Frame { rc: fr.cam_from_rig.r, tc: fr.cam_from_rig.t, fx: fr.fx, fy: fr.fy, weight: fr.weight, range });
        }
        let idx: Vec<usize> = (0..data.xw.len()).collect();
        let r = s.truth.r;
        let c = centre(&s.truth);
        let (_, g, _, _) = normal_equations(&data, Some(&pri), &idx, &r, &c, Some(RobustLoss::Trivial));
        let h = 1e-6;
        for k in 0..6 {
            let mut step = Vector6::zeros();
            step[k] = h;
            let at = |sg: f64| {
                let st = step * sg;
                let r2 = r * exp_so3(&-st.fixed_rows::<3>(0).into_owned());
                lm_cost(&data, &pri, &idx, &r2, &(c + st.fixed_rows::<3>(3)), RobustLoss::Trivial)
            };
            let num = (at(1.0) - at(-1.0)) / (2.0 * h);
            assert!((num - 2.0 * g[k]).abs() < 1e-4 * (1.0 + num.abs()), "component {k}: {num} vs {}", 2.0 * g[k]);
        }
    }

    /// A point on the back-projection of its ray behind the camera projects onto the
    /// observation exactly; it must still be an outlier.
    #[test]
    fn points_behind_a_camera_are_outliers() {
        let mut rng = TestRng::seed_from_u64(650);
        let mut s = scene(&mut rng, &[60; 3], 0.0, 1.0, Vector2::zeros());
        let n_front = s.obs.len();
        for f in 0..3 {
            let fr = s.frames[f];
            for _ in 0..20 {
                let z: f64 = rng.random_range(2.0..20.0);
                let (a, b): (f64, f64) = (rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6));
                let x_rig = fr.cam_from_rig.r.tr_mul(&(-Vector3::new(a * z, b * z, z) - fr.cam_from_rig.t));
                let xw = s.truth.r.tr_mul(&(x_rig - s.truth.t));
                s.obs.push(RigObservation { frame: f, xn: Vector2::new(a, b), xw });
            }
        }
        let res = estimate_generalized_pose(&s.frames, &s.obs, &opts(2)).unwrap();
        let (dc, dr) = errors(&res.rig_from_world, &s.truth);
        assert!(dc < 0.05 && dr < 0.2, "{dc} m, {dr} deg");
        assert!(res.inliers[n_front..].iter().all(|&b| !b));
        assert!(res.stats.num_inliers >= n_front - 2, "{}", res.stats.num_inliers);
    }

    #[test]
    fn eight_frames_half_outliers() {
        let mut rng = TestRng::seed_from_u64(700);
        let s = scene(&mut rng, &[150; 8], 0.5, 1.0, Vector2::new(0.002, 0.003));
        let res = estimate_generalized_pose(&s.frames, &s.obs, &opts(0)).unwrap();
        let (dc, dr) = errors(&res.rig_from_world, &s.truth);
        assert!(dc < 0.05 && dr < 0.1, "{dc} m, {dr} deg");
    }

    #[test]
    fn bad_input_is_rejected() {
        let mut rng = TestRng::seed_from_u64(800);
        let s = scene(&mut rng, &[10; 2], 0.0, 0.0, Vector2::zeros());
        let ok = GeneralizedPoseOptions::default();
        let run = |frames: &[RigFrame], obs: &[RigObservation], o: &GeneralizedPoseOptions| {
            estimate_generalized_pose(frames, obs, o).unwrap_err()
        };
        assert!(estimate_generalized_pose(&s.frames, &s.obs, &ok).is_ok());
        for thr in [0.0, -1.0, f64::NAN] {
            let o = GeneralizedPoseOptions { max_reproj_error_px: thr, ..ok.clone() };
            assert!(matches!(run(&s.frames, &s.obs, &o), PoseError::InvalidThreshold(_)));
        }
        assert!(matches!(run(&s.frames, &s.obs[..1], &ok), PoseError::TooFewPoints { got: 1, need: 2, .. }));
        assert!(matches!(run(&s.frames, &[], &ok), PoseError::TooFewPoints { got: 0, .. }));
        let mut obs = s.obs.clone();
        obs[3].frame = 2;
        assert_eq!(run(&s.frames, &obs, &ok), PoseError::FrameOutOfRange { index: 3, frame: 2, frames: 2 });
        assert!(matches!(run(&[], &s.obs, &ok), PoseError::FrameOutOfRange { index: 0, .. }));
        let mut obs = s.obs.clone();
        obs[4].xn.y = f64::NAN;
        assert!(matches!(run(&s.frames, &obs, &ok), PoseError::NonFinitePoint2d { index: 4, .. }));
        let mut obs = s.obs.clone();
        obs[5].xw.z = f64::INFINITY;
        assert!(matches!(run(&s.frames, &obs, &ok), PoseError::NonFinitePoint3d { index: 5, .. }));
        let mut obs = s.obs.clone();
        for o in obs.iter_mut() {
            o.xw = s.obs[0].xw;
        }
        assert_eq!(run(&s.frames, &obs, &ok), PoseError::DegeneratePoints("coincident"));
        let mut frames = s.frames.clone();
        frames[1].fy = 0.0;
        assert!(matches!(run(&frames, &s.obs, &ok), PoseError::InvalidFrame { frame: 1, .. }));
        let mut frames = s.frames.clone();
        frames[0].cam_from_rig.r *= 2.0;
        assert!(matches!(run(&frames, &s.obs, &ok), PoseError::InvalidFrame { frame: 0, .. }));
        let mut frames = s.frames.clone();
        frames[1].cam_from_rig.t.x = f64::NAN;
        assert!(matches!(run(&frames, &s.obs, &ok), PoseError::InvalidFrame { frame: 1, .. }));
        let bad_opts = [
            GeneralizedPoseOptions { tilt_sigma_deg: 0.0, ..ok.clone() },
            GeneralizedPoseOptions { ransac: RansacOptions { confidence: 1.0, ..Default::default() }, ..ok.clone() },
            GeneralizedPoseOptions { ransac: RansacOptions { max_trials: 0, ..Default::default() }, ..ok.clone() },
            GeneralizedPoseOptions {
                prior: Some(PosePrior { rig_from_world: s.truth, covariance: -Matrix6::identity() }),
                ..ok.clone()
            },
            GeneralizedPoseOptions {
                prior: Some(PosePrior {
                    rig_from_world: s.truth,
                    covariance: Matrix6::from_fn(|i, j| (i + 2 * j) as f64 + 10.0 * (i == j) as u8 as f64),
                }),
                ..ok.clone()
            },
            GeneralizedPoseOptions {
                prior: Some(PosePrior {
                    rig_from_world: RtPose { r: Matrix3::zeros(), t: s.truth.t },
                    covariance: Matrix6::identity(),
                }),
                ..ok.clone()
            },
        ];
        for (k, o) in bad_opts.iter().enumerate() {
            assert!(matches!(run(&s.frames, &s.obs, o), PoseError::InvalidOptions(_)), "case {k}");
        }
    }
}
