//! Gravity-guided LO-RANSAC absolute pose (the estimator; the loop is `ransac::lo_ransac`).
//!
//! Modes (the SensLoc ablation and beyond):
//! - `P3p`: Lambda Twist P3P in LO-RANSAC, gravity ignored.
//! - `P3pGravity`: the paper's method: a hypothesis whose predicted gravity R·d_w is ≥ τ_ε
//!   (default 2°) from the sensor gravity is discarded *before* scoring.
//! - `Up2p`: 2-point upright solver with the sensor gravity (frames rotated so gravity is +y),
//!   then the same check. Gravity modes also add the gravity prior to LO and final refinement.
//!
//! up2p also keeps a wide score (threshold from the gravity accuracy) that triggers local
//! optimisation; see `AbsolutePoseOptions::up2p_gravity_sigmas`.
//!
//! Scoring: truncated MSAC on the undistorted normalized image plane scaled by (fx, fy), in
//! f32 over structure-of-arrays with world points centred on their centroid (keeps f32 error
//! below 1e-3 px for the scenes we handle); see `refine` for the error definition.

use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector2, Vector3};

use super::camera::Camera;
use super::p3p::p3p_lambda_twist;
use super::ransac::{lo_ransac, RansacOptions, RansacProblem};
use super::refine::{pose_covariance, refine_pose, GravityPrior, PoseData, RefineOptions, RobustLoss};
use super::rotation::{rotation_between, WORLD_DOWN};
use super::up2p::up2p_upright;
use super::{CamFromWorld, RtPose};

/// Which minimal solver and gravity handling the estimator uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum PoseMode {
    #[serde(rename = "p3p")]
    P3p,
    #[serde(rename = "p3p+gravity")]
    P3pGravity,
    #[serde(rename = "up2p")]
    Up2p,
}

impl PoseMode {
    pub const ALL: [PoseMode; 3] = [PoseMode::P3p, PoseMode::P3pGravity, PoseMode::Up2p];

    pub fn name(self) -> &'static str {
        match self {
            PoseMode::P3p => "p3p",
            PoseMode::P3pGravity => "p3p+gravity",
            PoseMode::Up2p => "up2p",
        }
    }

    pub fn sample_size(self) -> usize {
        match self {
            PoseMode::Up2p => 2,
            _ => 3,
        }
    }

    pub fn uses_gravity(self) -> bool {
        self != PoseMode::P3p
    }
}

impl std::str::FromStr for PoseMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        PoseMode::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown pose mode '{s}'; allowed: p3p, p3p+gravity, up2p"))
    }
}

/// Options of `estimate_absolute_pose`.
#[derive(Debug, Clone, PartialEq)]
pub struct AbsolutePoseOptions {
    pub mode: PoseMode,
    /// Inlier threshold on the reprojection error, pixels.
    pub max_reproj_error_px: f64,
    /// τ_ε: hypotheses with a gravity error ≥ this are rejected before scoring (degrees).
    pub gravity_threshold_deg: f64,
    pub ransac: RansacOptions,
    /// LM iterations of each local optimisation (truncated loss at the threshold).
    pub lo_max_iterations: usize,
    /// up2p hypotheses inherit the gravity sensor's error δ, which moves the points away from
    /// the two sampled ones by about f·tan δ pixels, so a correct sample can explain few points
    /// at τ and never reach local optimisation. up2p therefore also computes a wide score at
    /// τ_s = max(2τ, τ + f·tan(k·σ_g)) with this k (3 covers 3σ of gravity error): a new best
    /// wide score triggers local optimisation (LO+ from 3τ down to τ). Models are ranked by the
    /// score at τ; inliers and the result use τ.
    pub up2p_gravity_sigmas: f64,
    /// Final refinement on the inliers (the loss scale is in pixels).
    pub refine: RefineOptions,
}

impl Default for AbsolutePoseOptions {
    fn default() -> Self {
        Self {
            mode: PoseMode::P3pGravity,
            max_reproj_error_px: 12.0,
            gravity_threshold_deg: 2.0,
            ransac: RansacOptions::default(),
            lo_max_iterations: 5,
            up2p_gravity_sigmas: 3.0,
            refine: RefineOptions { loss: RobustLoss::Cauchy(6.0), ..Default::default() },
        }
    }
}

impl AbsolutePoseOptions {
    /// Options for a threshold, with the final Cauchy loss scale at half of it (PoseLib's choice).
    pub fn with_threshold(mode: PoseMode, max_reproj_error_px: f64) -> Self {
        Self {
            mode,
            max_reproj_error_px,
            refine: RefineOptions { loss: RobustLoss::Cauchy(0.5 * max_reproj_error_px), ..Default::default() },
            ..Default::default()
        }
    }
}

/// Figures of one estimation.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct AbsolutePoseStats {
    pub trials: usize,
    /// Hypotheses discarded by the gravity check before scoring.
    pub gravity_rejected: usize,
    pub local_optimizations: usize,
    pub refine_iterations: usize,
    pub num_inliers: usize,
    pub inlier_ratio: f64,
    /// Truncated MSAC score Σ min(e², τ²) of the final pose, px².
    pub score: f64,
    pub mean_reproj_error_px: f64,
    pub median_reproj_error_px: f64,
}

/// The estimated pose with its inliers, stats and covariance.
#[derive(Debug, Clone)]
pub struct AbsolutePoseResult {
    pub pose: CamFromWorld,
    /// One flag per correspondence: reprojection error below the threshold at `pose`.
    pub inliers: Vec<bool>,
    pub stats: AbsolutePoseStats,
    /// 6×6 covariance of [ω (rad), C (m)]: ω a world-frame rotation perturbation
    /// (R_world_from_cam ← exp([ω]×)·R_world_from_cam), C the camera centre in world axes.
    /// `None` if the pose is not identifiable from the inliers.
    pub covariance: Option<Matrix6<f64>>,
}

impl AbsolutePoseResult {
    /// 1-σ camera-centre uncertainty per world axis, metres.
    pub fn position_std_m(&self) -> Option<Vector3<f64>> {
        self.covariance.map(|c| Vector3::new(c[(3, 3)].sqrt(), c[(4, 4)].sqrt(), c[(5, 5)].sqrt()))
    }

    /// 1-σ rotation uncertainty about each world axis, degrees.
    pub fn rotation_axis_std_deg(&self) -> Option<Vector3<f64>> {
        self.covariance.map(|c| Vector3::new(c[(0, 0)].sqrt(), c[(1, 1)].sqrt(), c[(2, 2)].sqrt()).map(f64::to_degrees))
    }

    /// Overall 1-σ rotation uncertainty sqrt(tr Σ_ω), degrees.
    pub fn rotation_std_deg(&self) -> Option<f64> {
        self.covariance.map(|c| (c[(0, 0)] + c[(1, 1)] + c[(2, 2)]).sqrt().to_degrees())
    }
}

/// Why no pose could be estimated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    #[error("got {points2d} 2D points but {points3d} 3D points; they must correspond one to one")]
    LengthMismatch { points2d: usize, points3d: usize },
    #[error("{got} correspondences; mode {mode} needs at least {need}")]
    TooFewPoints { got: usize, need: usize, mode: &'static str },
    #[error("2D point {index} is not finite ({x}, {y})")]
    NonFinitePoint2d { index: usize, x: f64, y: f64 },
    #[error("3D point {index} is not finite ({x}, {y}, {z})")]
    NonFinitePoint3d { index: usize, x: f64, y: f64, z: f64 },
    #[error("the 3D points are {0}; the pose is not determined (they must span a plane at least)")]
    DegeneratePoints(&'static str),
    #[error("mode {mode} needs a gravity measurement; pass gravity_cam or use mode p3p")]
    GravityRequired { mode: &'static str },
    #[error(
        "gravity vector ({x}, {y}, {z}) is zero or not finite; expected a unit 'down' direction in the camera frame"
    )]
    InvalidGravity { x: f64, y: f64, z: f64 },
    #[error("gravity accuracy {0} deg must be finite and positive")]
    InvalidGravitySigma(f64),
    #[error("reprojection threshold {0} px must be finite and positive")]
    InvalidThreshold(f64),
    #[error("gravity threshold {0} deg must be finite and in (0, 180]")]
    InvalidGravityThreshold(f64),
    #[error("invalid RANSAC options: {0}")]
    InvalidOptions(String),
    #[error("frame {frame}: {reason}")]
    InvalidFrame { frame: usize, reason: &'static str },
    #[error("observation {index} refers to frame {frame}, but there are {frames} frames")]
    FrameOutOfRange { index: usize, frame: usize, frames: usize },
    #[error("no pose found: no hypothesis had more than {0} inliers")]
    NoPoseFound(usize),
}

/// The estimation problem seen by the generic loop.
struct AbsolutePoseProblem<'a> {
    mode: PoseMode,
    // f64 data for the solvers and LM
    bearings: &'a [Vector3<f64>],
    xn: &'a [Vector2<f64>],
    xw: &'a [Vector3<f64>],
    // up2p: gravity-aligned copies and the alignment rotations
    bearings_up: Vec<Vector3<f64>>,
    xw_up: Vec<Vector3<f64>>,
    rc: Matrix3<f64>,
    rw: Matrix3<f64>,
    // f32 structure-of-arrays for scoring; world points relative to `centroid`
    centroid: Vector3<f64>,
    sx: Vec<f32>,
    sy: Vec<f32>,
    sz: Vec<f32>,
    su: Vec<f32>,
    sv: Vec<f32>,
    fx: f64,
    fy: f64,
    thr2: f64,
    /// Squared threshold τ_s² of the wide score (= τ² except for up2p; see the options).
    score_thr2: f64,
    gravity: Option<GravityPrior>,
    cos_gravity_thr: f64,
    lo_opts: RefineOptions,
    scratch_idx: Vec<usize>,
}

const Z_EPS: f32 = 1e-6;

impl AbsolutePoseProblem<'_> {
    /// Model in f32 relative to the centroid: p = R (X − c) + (t + R c).
    #[inline]
    fn model_f32(&self, m: &RtPose) -> ([f32; 9], [f32; 3]) {
        let t = m.t + m.r * self.centroid;
        let r = &m.r;
        (
            [
                r[(0, 0)] as f32,
                r[(0, 1)] as f32,
                r[(0, 2)] as f32,
                r[(1, 0)] as f32,
                r[(1, 1)] as f32,
                r[(1, 2)] as f32,
                r[(2, 0)] as f32,
                r[(2, 1)] as f32,
                r[(2, 2)] as f32,
            ],
            [t.x as f32, t.y as f32, t.z as f32],
        )
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn err2(r: &[f32; 9], t: &[f32; 3], fx2: f32, fy2: f32, x: f32, y: f32, z: f32, u: f32, v: f32) -> (f32, bool) {
        let px = r[0] * x + r[1] * y + r[2] * z + t[0];
        let py = r[3] * x + r[4] * y + r[5] * z + t[1];
        let pz = r[6] * x + r[7] * y + r[8] * z + t[2];
        let iz = 1.0 / pz;
        let ex = px * iz - u;
        let ey = py * iz - v;
        (fx2 * ex * ex + fy2 * ey * ey, pz > Z_EPS)
    }

    /// For each cap c, Σ min(e², c) over all points (e² = f32::MAX behind the camera), in blocks
    /// of 128 with 8 accumulator lanes (so that the loop vectorizes); `None` as soon as `stop`
    /// holds for the running totals.
    #[inline(always)]
    fn truncated_sums<const K: usize>(&self, m: &RtPose, caps: [f32; K], stop: impl Fn(&[f64; K]) -> bool) -> Option<[f64; K]> {
        let (r, t) = self.model_f32(m);
        let (fx2, fy2) = ((self.fx * self.fx) as f32, (self.fy * self.fy) as f32);
        let e2_at = |x: f32, y: f32, z: f32, u: f32, v: f32| {
            let (e2, ok) = Self::err2(&r, &t, fx2, fy2, x, y, z, u, v);
            if ok { e2 } else { f32::MAX }
        };
        const BLOCK: usize = 128;
        let n = self.sx.len();
        let mut totals = [0.0f64; K];
        let mut start = 0;
        while start < n {
            let end = (start + BLOCK).min(n);
            let (xs, _) = self.sx[start..end].as_chunks::<8>();
            let (ys, _) = self.sy[start..end].as_chunks::<8>();
            let (zs, _) = self.sz[start..end].as_chunks::<8>();
            let (us, _) = self.su[start..end].as_chunks::<8>();
            let (vs, _) = self.sv[start..end].as_chunks::<8>();
            let mut acc = [[0.0f32; 8]; K];
            for c in 0..xs.len() {
                let (x, y, z, u, v) = (&xs[c], &ys[c], &zs[c], &us[c], &vs[c]);
                for k in 0..8 {
                    let e2 = e2_at(x[k], y[k], z[k], u[k], v[k]);
                    for (a, cap) in acc.iter_mut().zip(caps) {
                        a[k] += e2.min(cap);
                    }
                }
            }
            let mut block = acc.map(|a| a.iter().sum::<f32>());
            for i in start + xs.len() * 8..end {
                let e2 = e2_at(self.sx[i], self.sy[i], self.sz[i], self.su[i], self.sv[i]);
                for (b, cap) in block.iter_mut().zip(caps) {
                    *b += e2.min(cap);
                }
            }
            for (tot, b) in totals.iter_mut().zip(block) {
                *tot += b as f64;
            }
            if stop(&totals) {
                return None;
            }
            start = end;
        }
        Some(totals)
    }

    fn inlier_indices(&self, m: &RtPose, out: &mut Vec<usize>) {
        self.inlier_indices_at(m, self.thr2, out)
    }

    /// Indices with squared error below `thr2` (px²).
    fn inlier_indices_at(&self, m: &RtPose, thr2: f64, out: &mut Vec<usize>) {
        out.clear();
        let (r, t) = self.model_f32(m);
        let (fx2, fy2, thr2) = ((self.fx * self.fx) as f32, (self.fy * self.fy) as f32, thr2 as f32);
        for i in 0..self.sx.len() {
            let (e2, ok) = Self::err2(&r, &t, fx2, fy2, self.sx[i], self.sy[i], self.sz[i], self.su[i], self.sv[i]);
            if ok && e2 < thr2 {
                out.push(i);
            }
        }
    }

    fn gravity_ok(&self, m: &RtPose) -> bool {
        match &self.gravity {
            // R·d_w with d_w = (0, 0, −1) is minus the third column.
            Some(g) => -(m.r.column(2).dot(&g.g_cam)) > self.cos_gravity_thr,
            None => true,
        }
    }
}

impl RansacProblem for AbsolutePoseProblem<'_> {
    type Model = RtPose;

    fn sample_size(&self) -> usize {
        self.mode.sample_size()
    }

    fn num_data(&self) -> usize {
        self.xw.len()
    }

    fn minimal_solve(&mut self, s: &[usize], out: &mut Vec<RtPose>) {
        match self.mode {
            PoseMode::P3p | PoseMode::P3pGravity => p3p_lambda_twist(
                [&self.bearings[s[0]], &self.bearings[s[1]], &self.bearings[s[2]]],
                [&self.xw[s[0]], &self.xw[s[1]], &self.xw[s[2]]],
                out,
            ),
            PoseMode::Up2p => {
                up2p_upright(
                    [&self.bearings_up[s[0]], &self.bearings_up[s[1]]],
                    [&self.xw_up[s[0]], &self.xw_up[s[1]]],
                    out,
                );
                // Back to the original frames: R = Rcᵀ·R_up·Rw, t = Rcᵀ·t_up.
                for m in out.iter_mut() {
                    m.r = self.rc.tr_mul(&(m.r * self.rw));
                    m.t = self.rc.tr_mul(&m.t);
                }
            }
        }
    }

    fn accept(&self, m: &RtPose) -> bool {
        !self.mode.uses_gravity() || self.gravity_ok(m)
    }

    fn score(&self, m: &RtPose, bound: f64) -> Option<f64> {
        self.truncated_sums(m, [self.thr2 as f32], |t| t[0] > bound).map(|t| t[0])
    }

    fn score_pair(&self, m: &RtPose, bound: f64, bound_wide: f64) -> Option<(f64, f64)> {
        if self.score_thr2 <= self.thr2 {
            return self.score(m, bound).map(|s| (s, s));
        }
        self.truncated_sums(m, [self.thr2 as f32, self.score_thr2 as f32], |t| t[0] > bound && t[1] > bound_wide).map(|t| (t[0], t[1]))
    }

    fn count_inliers(&self, m: &RtPose) -> usize {
        let mut idx = Vec::new();
        self.inlier_indices(m, &mut idx);
        idx.len()
    }

    fn local_optimize(&mut self, m: &RtPose) -> Option<RtPose> {
        // LO+ (Lebeda et al., BMVC 2012): collect inliers at a threshold shrinking from 3τ to τ,
        // refine on them, re-collect. A hypothesis from a noisy sample (or a noisy gravity
        // prior for up2p) may explain only a few inliers at τ but most of them at 3τ. The
        // result is kept by the loop only if its truncated score at τ is better.
        let mut idx = std::mem::take(&mut self.scratch_idx);
        let data = PoseData { xn: self.xn, xw: self.xw, fx: self.fx, fy: self.fy };
        let g = if self.mode.uses_gravity() { self.gravity.as_ref() } else { None };
        let thr = self.thr2.sqrt();
        let mut cur = *m;
        let mut prev = 0;
        let mut refined = false;
        for &k in LO_THRESHOLD_FACTORS.iter() {
            self.inlier_indices_at(&cur, k * k * self.thr2, &mut idx);
            if idx.len() <= self.mode.sample_size() || (k == 1.0 && idx.len() <= prev && refined) {
                break;
            }
            prev = idx.len();
            let opts = RefineOptions { loss: RobustLoss::Truncated(k * thr), ..self.lo_opts.clone() };
            cur = refine_pose(&data, &idx, &cur, g, &opts).pose;
            refined = true;
        }
        self.scratch_idx = idx;
        refined.then_some(cur)
    }
}

/// Inlier-threshold factors of the LO rounds (the final ones repeat while the set grows).
const LO_THRESHOLD_FACTORS: [f64; 5] = [3.0, 2.0, 1.0, 1.0, 1.0];

fn validate(
    points2d: &[Vector2<f64>],
    points3d: &[Vector3<f64>],
    gravity_cam: Option<(Vector3<f64>, f64)>,
    opts: &AbsolutePoseOptions,
) -> Result<Option<GravityPrior>, PoseError> {
    if points2d.len() != points3d.len() {
        return Err(PoseError::LengthMismatch { points2d: points2d.len(), points3d: points3d.len() });
    }
    let thr = opts.max_reproj_error_px;
    if !(thr.is_finite() && thr > 0.0) {
        return Err(PoseError::InvalidThreshold(thr));
    }
    let gt = opts.gravity_threshold_deg;
    if !(gt.is_finite() && gt > 0.0 && gt <= 180.0) {
        return Err(PoseError::InvalidGravityThreshold(gt));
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
    if !(opts.up2p_gravity_sigmas.is_finite() && opts.up2p_gravity_sigmas >= 0.0) {
        return Err(PoseError::InvalidOptions(format!("up2p_gravity_sigmas {} must be ≥ 0", opts.up2p_gravity_sigmas)));
    }
    if !(ro.dyn_trials_mult.is_finite() && ro.dyn_trials_mult > 0.0) {
        return Err(PoseError::InvalidOptions(format!("dyn_trials_mult {} must be positive", ro.dyn_trials_mult)));
    }
    let need = opts.mode.sample_size().max(3);
    if points2d.len() < need {
        return Err(PoseError::TooFewPoints { got: points2d.len(), need, mode: opts.mode.name() });
    }
    for (index, p) in points2d.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite()) {
            return Err(PoseError::NonFinitePoint2d { index, x: p.x, y: p.y });
        }
    }
    for (index, p) in points3d.iter().enumerate() {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(PoseError::NonFinitePoint3d { index, x: p.x, y: p.y, z: p.z });
        }
    }
    // Spread of the 3D points: coincident (no extent) or collinear (one direction only).
    let n = points3d.len() as f64;
    let centroid = points3d.iter().sum::<Vector3<f64>>() / n;
    let mut scatter = Matrix3::zeros();
    for p in points3d {
        let d = p - centroid;
        scatter += d * d.transpose();
    }
    let mut ev = SymmetricEigen::new(scatter / n).eigenvalues;
    ev.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    let scale2 = 1.0 + centroid.norm_squared();
    if !(ev[0] > 1e-20 * scale2) {
        return Err(PoseError::DegeneratePoints("coincident"));
    }
    if !(ev[1] > 1e-12 * ev[0]) {
        return Err(PoseError::DegeneratePoints("collinear"));
    }
    let gravity = match gravity_cam {
        Some((g, sigma_deg)) => {
            let norm = g.norm();
            if !(norm.is_finite() && norm > 1e-9) {
                return Err(PoseError::InvalidGravity { x: g.x, y: g.y, z: g.z });
            }
            if !(sigma_deg.is_finite() && sigma_deg > 0.0) {
                return Err(PoseError::InvalidGravitySigma(sigma_deg));
            }
            Some(GravityPrior { g_cam: g / norm, sigma_rad: sigma_deg.to_radians() })
        }
        None => None,
    };
    if opts.mode.uses_gravity() && gravity.is_none() {
        return Err(PoseError::GravityRequired { mode: opts.mode.name() });
    }
    Ok(gravity)
}

/// Robust absolute pose from 2D pixels (COLMAP convention) and 3D world points.
///
/// `gravity_cam` is the sensor's "down" direction in the camera frame with its 1-σ accuracy in
/// degrees; `P3pGravity` and `Up2p` need it, `P3p` ignores it.
pub fn estimate_absolute_pose(
    points2d: &[Vector2<f64>],
    points3d: &[Vector3<f64>],
    camera: &Camera,
    gravity_cam: Option<(Vector3<f64>, f64)>,
    opts: &AbsolutePoseOptions,
) -> Result<AbsolutePoseResult, PoseError> {
    let gravity = validate(points2d, points3d, gravity_cam, opts)?;
    let n = points2d.len();
    let xn: Vec<Vector2<f64>> = points2d.iter().map(|p| camera.pixel_to_normalized(p)).collect();
    let bearings: Vec<Vector3<f64>> = xn.iter().map(|u| Vector3::new(u.x, u.y, 1.0).normalize()).collect();
    let centroid = points3d.iter().sum::<Vector3<f64>>() / n as f64;
    let (fx, fy) = camera.focal();
    let thr = opts.max_reproj_error_px;

    let (rc, rw, bearings_up, xw_up) = match (opts.mode, &gravity) {
        (PoseMode::Up2p, Some(g)) => {
            let rc = rotation_between(&g.g_cam, &Vector3::y());
            let rw = rotation_between(&WORLD_DOWN, &Vector3::y());
            (rc, rw, bearings.iter().map(|b| rc * b).collect(), points3d.iter().map(|x| rw * x).collect())
        }
        _ => (Matrix3::identity(), Matrix3::identity(), Vec::new(), Vec::new()),
    };
    let mut problem = AbsolutePoseProblem {
        mode: opts.mode,
        bearings: &bearings,
        xn: &xn,
        xw: points3d,
        bearings_up,
        xw_up,
        rc,
        rw,
        centroid,
        sx: points3d.iter().map(|p| (p.x - centroid.x) as f32).collect(),
        sy: points3d.iter().map(|p| (p.y - centroid.y) as f32).collect(),
        sz: points3d.iter().map(|p| (p.z - centroid.z) as f32).collect(),
        su: xn.iter().map(|p| p.x as f32).collect(),
        sv: xn.iter().map(|p| p.y as f32).collect(),
        fx,
        fy,
        thr2: thr * thr,
        score_thr2: match (opts.mode, &gravity) {
            (PoseMode::Up2p, Some(g)) => {
                // τ_s = max(2τ, τ + f·tan(k·σ_g)): covers k σ of gravity error (see the options).
                let spread = (opts.up2p_gravity_sigmas * g.sigma_rad).min(0.5).tan() * fx.max(fy);
                (thr + spread).max(2.0 * thr).powi(2)
            }
            _ => thr * thr,
        },
        gravity,
        cos_gravity_thr: opts.gravity_threshold_deg.to_radians().cos(),
        lo_opts: RefineOptions {
            loss: RobustLoss::Truncated(thr),
            max_iterations: opts.lo_max_iterations,
            ..opts.refine.clone()
        },
        scratch_idx: Vec::with_capacity(n),
    };
    let (best, rstats) = lo_ransac(&mut problem, &opts.ransac).ok_or(PoseError::NoPoseFound(0))?;
    let sample_size = opts.mode.sample_size();
    if rstats.num_inliers <= sample_size {
        return Err(PoseError::NoPoseFound(sample_size));
    }

    // Final refinement on the inliers with the robust loss (and the gravity prior).
    let mut idx = Vec::with_capacity(n);
    problem.inlier_indices(&best, &mut idx);
    let data = PoseData { xn: &xn, xw: points3d, fx, fy };
    let g = if opts.mode.uses_gravity() { gravity.as_ref() } else { None };
    let refined = refine_pose(&data, &idx, &best, g, &opts.refine);
    let best_score = problem.score(&best, f64::INFINITY).unwrap_or(f64::INFINITY);
    let refined_score = problem.score(&refined.pose, f64::INFINITY).unwrap_or(f64::INFINITY);
    let pose = if refined_score <= best_score * 1.01 { refined.pose } else { best };

    let refine_stats = AbsolutePoseStats { trials: rstats.trials, gravity_rejected: rstats.rejected, local_optimizations: rstats.local_optimizations, refine_iterations: refined.iterations, ..Default::default() };
    final_result(&data, thr, pose, g, sample_size, refine_stats)
}

/// Refines `init` on every correspondence within the threshold of it (LM with the robust loss
/// and the gravity prior of `opts.mode`), without sampling: for a pose already found, with
/// more correspondences than found it. The refined pose is kept only when its truncated score
/// is not worse than the initial one's.
pub fn polish_absolute_pose(
    points2d: &[Vector2<f64>],
    points3d: &[Vector3<f64>],
    camera: &Camera,
    gravity_cam: Option<(Vector3<f64>, f64)>,
    init: &CamFromWorld,
    opts: &AbsolutePoseOptions,
) -> Result<AbsolutePoseResult, PoseError> {
    let gravity = validate(points2d, points3d, gravity_cam, opts)?;
    let xn: Vec<Vector2<f64>> = points2d.iter().map(|p| camera.pixel_to_normalized(p)).collect();
    let (fx, fy) = camera.focal();
    let thr = opts.max_reproj_error_px;
    let data = PoseData { xn: &xn, xw: points3d, fx, fy };
    let init = init.to_rt();
    let truncated = |pose: &RtPose| -> f64 {
        (0..xn.len()).map(|i| reprojection_error(&data, pose, i).map_or(thr * thr, |e| (e * e).min(thr * thr))).sum()
    };
    let idx: Vec<usize> = (0..xn.len()).filter(|&i| reprojection_error(&data, &init, i).is_some_and(|e| e < thr)).collect();
    let g = if opts.mode.uses_gravity() { gravity.as_ref() } else { None };
    let refined = refine_pose(&data, &idx, &init, g, &opts.refine);
    let pose = if truncated(&refined.pose) <= truncated(&init) { refined.pose } else { init };
    let sample_size = opts.mode.sample_size();
    final_result(&data, thr, pose, g, sample_size, AbsolutePoseStats { refine_iterations: refined.iterations, ..Default::default() })
}

/// Pixel reprojection error of correspondence `i` at `pose`; None behind the camera.
fn reprojection_error(data: &PoseData, pose: &RtPose, i: usize) -> Option<f64> {
    let p = pose.r * data.xw[i] + pose.t;
    (p.z > 1e-9).then(|| Vector2::new(data.fx * (p.x / p.z - data.xn[i].x), data.fy * (p.y / p.z - data.xn[i].y)).norm())
}

/// Inliers, errors, score and covariance at the final pose (f64).
fn final_result(data: &PoseData, thr: f64, pose: RtPose, g: Option<&GravityPrior>, sample_size: usize, stats: AbsolutePoseStats) -> Result<AbsolutePoseResult, PoseError> {
    let n = data.xn.len();
    let mut inliers = vec![false; n];
    let mut errs = Vec::with_capacity(n);
    let mut idx = Vec::with_capacity(n);
    let mut score = 0.0;
    for i in 0..n {
        score += thr * thr;
        if let Some(e) = reprojection_error(data, &pose, i) {
            score += (e * e).min(thr * thr) - thr * thr;
            if e < thr {
                inliers[i] = true;
                errs.push(e);
                idx.push(i);
            }
        }
    }
    if errs.len() <= sample_size {
        return Err(PoseError::NoPoseFound(sample_size));
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    errs.sort_by(|a, b| a.total_cmp(b));
    let m = errs.len();
    let median = if m % 2 == 1 { errs[m / 2] } else { 0.5 * (errs[m / 2 - 1] + errs[m / 2]) };
    let covariance = pose_covariance(data, &idx, &pose, g);
    let stats = AbsolutePoseStats { num_inliers: m, inlier_ratio: m as f64 / n as f64, score, mean_reproj_error_px: mean, median_reproj_error_px: median, ..stats };
    Ok(AbsolutePoseResult { pose: CamFromWorld::from_rt(&pose), inliers, stats, covariance })
}
