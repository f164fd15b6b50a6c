//! Levenberg–Marquardt pose refinement with a robust loss and an optional gravity prior, and
//! the pose covariance from JᵀJ.
//!
//! Parametrisation (used for the LM step *and* for the returned covariance): the state is the
//! camera orientation and centre in the world frame. A step (ω, δC) ∈ ℝ⁶ updates
//!   R_world_from_cam ← exp([ω]×) · R_world_from_cam   (ω: rotation vector in world axes, rad)
//!   C ← C + δC                                        (camera centre, world metres)
//! so the 6×6 covariance is ordered [ω_x, ω_y, ω_z, C_x, C_y, C_z] in world (ENU) axes.
//!
//! Residuals are pixel errors measured in the undistorted image:
//! r = (fx·(x/z − x̂), fy·(y/z − ŷ)) with (x̂, ŷ) the undistorted normalized observation. For the
//! pinhole models this is exactly the pixel reprojection error; with distortion it is the error
//! after undistortion (the solvers work on undistorted bearings, and this keeps scoring cheap).
//! The gravity prior adds r_g = (R·d_w − g_sensor)/σ_g, with d_w the world down direction.

use nalgebra::{Matrix3, Matrix6, Vector2, Vector3, Vector6};

use super::rotation::{exp_so3, skew, WORLD_DOWN};
use super::RtPose;

/// Robust loss on the squared pixel residual s = |r|²; the scale is in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustLoss {
    Trivial,
    Huber(f64),
    Cauchy(f64),
    Truncated(f64),
}

impl RobustLoss {
    /// ρ(s).
    pub fn cost(self, s: f64) -> f64 {
        match self {
            RobustLoss::Trivial => s,
            RobustLoss::Huber(c) => {
                if s <= c * c {
                    s
                } else {
                    2.0 * c * s.sqrt() - c * c
                }
            }
            RobustLoss::Cauchy(c) => c * c * (s / (c * c)).ln_1p(),
            RobustLoss::Truncated(c) => s.min(c * c),
        }
    }

    /// IRLS weight ρ'(s).
    pub fn weight(self, s: f64) -> f64 {
        match self {
            RobustLoss::Trivial => 1.0,
            RobustLoss::Huber(c) => {
                if s <= c * c {
                    1.0
                } else {
                    c / s.sqrt()
                }
            }
            RobustLoss::Cauchy(c) => 1.0 / (1.0 + s / (c * c)),
            RobustLoss::Truncated(c) => {
                if s <= c * c {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }
}

/// Options of `refine_pose`.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineOptions {
    pub loss: RobustLoss,
    pub max_iterations: usize,
    /// Stop when the max-norm of the gradient falls below this.
    pub gradient_tol: f64,
    /// Stop when the step's norm falls below this.
    pub step_tol: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self { loss: RobustLoss::Cauchy(2.0), max_iterations: 100, gradient_tol: 1e-10, step_tol: 1e-10 }
    }
}

/// A gravity measurement in the camera frame ("down", unit) with its 1-σ accuracy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GravityPrior {
    pub g_cam: Vector3<f64>,
    pub sigma_rad: f64,
}

/// Correspondences in the form the refinement needs.
#[derive(Debug, Clone, Copy)]
pub struct PoseData<'a> {
    /// Undistorted normalized image coordinates of the observations.
    pub xn: &'a [Vector2<f64>],
    /// World points.
    pub xw: &'a [Vector3<f64>],
    pub fx: f64,
    pub fy: f64,
}

/// Outcome of `refine_pose`.
#[derive(Debug, Clone)]
pub struct RefineResult {
    pub pose: RtPose,
    pub iterations: usize,
    pub initial_cost: f64,
    pub final_cost: f64,
}

/// Penalty squared residual for a point behind the camera (keeps the cost honest when a step
/// would push inliers behind the camera).
const BEHIND_S: f64 = 1e6;

/// Relative cost decrease below which LM stops.
const REL_COST_TOL: f64 = 1e-9;

/// Pixel residual (rx, ry), rows ax, ay of ∂r/∂p · R, and d = X − C of one correspondence.
type Residual = (f64, f64, Vector3<f64>, Vector3<f64>, Vector3<f64>);

/// The `Residual` of correspondence `i`, or `None` if the point is behind the camera.
#[inline]
fn residual(data: &PoseData, i: usize, r: &Matrix3<f64>, c: &Vector3<f64>) -> Option<Residual> {
    let d = data.xw[i] - c;
    let p = r * d;
    if !(p.z > 1e-9) {
        return None;
    }
    let iz = 1.0 / p.z;
    let (u, v) = (p.x * iz, p.y * iz);
    let rx = data.fx * (u - data.xn[i].x);
    let ry = data.fy * (v - data.xn[i].y);
    // ∂r/∂p rows, then times R (row vector · R = Rᵀ · column).
    let gx = Vector3::new(data.fx * iz, 0.0, -data.fx * u * iz);
    let gy = Vector3::new(0.0, data.fy * iz, -data.fy * v * iz);
    Some((rx, ry, r.tr_mul(&gx), r.tr_mul(&gy), d))
}

fn cost(
    data: &PoseData,
    idx: &[usize],
    r: &Matrix3<f64>,
    c: &Vector3<f64>,
    g: Option<&GravityPrior>,
    loss: RobustLoss,
) -> f64 {
    let mut total = 0.0;
    for &i in idx {
        let d = data.xw[i] - c;
        let p = r * d;
        let s = if p.z > 1e-9 {
            let iz = 1.0 / p.z;
            let rx = data.fx * (p.x * iz - data.xn[i].x);
            let ry = data.fy * (p.y * iz - data.xn[i].y);
            rx * rx + ry * ry
        } else {
            BEHIND_S
        };
        total += loss.cost(s);
    }
    if let Some(g) = g {
        total += ((r * WORLD_DOWN - g.g_cam) / g.sigma_rad).norm_squared();
    }
    total
}

/// Accumulates JᵀWJ and JᵀWr (W from the loss; `None` = unweighted) over `idx`.
fn normal_equations(
    data: &PoseData,
    idx: &[usize],
    r: &Matrix3<f64>,
    c: &Vector3<f64>,
    g: Option<&GravityPrior>,
    loss: Option<RobustLoss>,
) -> (Matrix6<f64>, Vector6<f64>, f64, usize) {
    let mut h = [0.0f64; 21];
    let mut grad = [0.0f64; 6];
    let mut sum_s = 0.0;
    let mut used = 0;
    for &i in idx {
        let Some((rx, ry, ax, ay, d)) = residual(data, i, r, c) else { continue };
        let s = rx * rx + ry * ry;
        let w = loss.map_or(1.0, |l| l.weight(s));
        sum_s += s;
        used += 1;
        if w == 0.0 {
            continue;
        }
        // J rows: [a × d, −a]
        let wx = ax.cross(&d);
        let wy = ay.cross(&d);
        let jx = [wx.x, wx.y, wx.z, -ax.x, -ax.y, -ax.z];
        let jy = [wy.x, wy.y, wy.z, -ay.x, -ay.y, -ay.z];
        let mut k = 0;
        for a in 0..6 {
            let (xa, ya) = (w * jx[a], w * jy[a]);
            grad[a] += xa * rx + ya * ry;
            for b in a..6 {
                h[k] += xa * jx[b] + ya * jy[b];
                k += 1;
            }
        }
    }
    let mut hm = Matrix6::zeros();
    let mut k = 0;
    for a in 0..6 {
        for b in a..6 {
            hm[(a, b)] = h[k];
            hm[(b, a)] = h[k];
            k += 1;
        }
    }
    let mut gv = Vector6::from_column_slice(&grad);
    if let Some(g) = g {
        let rg = (r * WORLD_DOWN - g.g_cam) / g.sigma_rad;
        let jg = r * skew(&WORLD_DOWN) / g.sigma_rad; // ∂r_g/∂ω
        let jtj = jg.transpose() * jg;
        let jtr = jg.transpose() * rg;
        for a in 0..3 {
            gv[a] += jtr[a];
            for b in 0..3 {
                hm[(a, b)] += jtj[(a, b)];
            }
        }
    }
    (hm, gv, sum_s, used)
}

fn apply_step(r: &Matrix3<f64>, c: &Vector3<f64>, step: &Vector6<f64>) -> (Matrix3<f64>, Vector3<f64>) {
    let w = Vector3::new(step[0], step[1], step[2]);
    // R_wc ← exp(ω) R_wc  ⇔  R ← R · exp(−ω)
    (r * exp_so3(&(-w)), c + Vector3::new(step[3], step[4], step[5]))
}

/// Levenberg–Marquardt from `init` over the orientation and centre (R, C) in the parametrisation
/// of the module docs: `cost` gives the robust cost at a state and `normal` its Gauss–Newton
/// system (H, g). `init` comes back unchanged when its cost is not finite. Shared by the single-
/// and the multi-camera refinement.
pub(crate) fn levenberg_marquardt(
    init: &RtPose,
    opts: &RefineOptions,
    cost: impl Fn(&Matrix3<f64>, &Vector3<f64>) -> f64,
    normal: impl Fn(&Matrix3<f64>, &Vector3<f64>) -> (Matrix6<f64>, Vector6<f64>),
) -> RefineResult {
    let mut r = init.r;
    let mut c = -(r.transpose() * init.t);
    let mut cur = cost(&r, &c);
    let initial_cost = cur;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    if !cur.is_finite() {
        return RefineResult { pose: *init, iterations, initial_cost, final_cost: cur };
    }
    let (mut h, mut g) = normal(&r, &c);
    while iterations < opts.max_iterations {
        iterations += 1;
        if g.amax() < opts.gradient_tol {
            break;
        }
        let mut hd = h;
        for k in 0..6 {
            hd[(k, k)] += lambda * h[(k, k)].max(1e-12);
        }
        let step = match hd.cholesky() {
            Some(ch) => -ch.solve(&g),
            None => Vector6::repeat(f64::NAN),
        };
        if !step.iter().all(|v| v.is_finite()) {
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
            continue;
        }
        if step.norm() < opts.step_tol {
            break;
        }
        let (r2, c2) = apply_step(&r, &c, &step);
        let new = cost(&r2, &c2);
        if new < cur {
            let rel = (cur - new) / cur.max(1e-300);
            (r, c, cur) = (r2, c2, new);
            lambda = (lambda * 0.1).max(1e-12);
            // Converged: the remaining decrease is negligible (the cost falls quadratically).
            if rel < REL_COST_TOL {
                break;
            }
            (h, g) = normal(&r, &c);
        } else {
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
        }
    }
    RefineResult { pose: RtPose { r, t: -(r * c) }, iterations, initial_cost, final_cost: cur }
}

/// Refines `init` on the correspondences `idx` by LM with the robust loss (and gravity prior).
pub fn refine_pose(
    data: &PoseData,
    idx: &[usize],
    init: &RtPose,
    gravity: Option<&GravityPrior>,
    opts: &RefineOptions,
) -> RefineResult {
    levenberg_marquardt(
        init,
        opts,
        |r, c| cost(data, idx, r, c, gravity, opts.loss),
        |r, c| {
            let (h, g, _, _) = normal_equations(data, idx, r, c, gravity, Some(opts.loss));
            (h, g)
        },
    )
}

/// The inverse of an information matrix, symmetrised; `None` unless finite with a positive
/// diagonal (not identifiable).
pub(crate) fn covariance_from_information(info: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let cov = info.try_inverse()?;
    let sym = (cov + cov.transpose()) * 0.5;
    (sym.iter().all(|v| v.is_finite()) && (0..6).all(|k| sym[(k, k)] > 0.0)).then_some(sym)
}

/// Covariance of (ω, C) (see the module docs) at `pose`: (JᵀJ/σ̂² + J_gᵀJ_g)⁻¹, with σ̂² the
/// residual variance per coordinate Σ|r|²/(2n − 6). `None` when it is not identifiable.
pub fn pose_covariance(
    data: &PoseData,
    idx: &[usize],
    pose: &RtPose,
    gravity: Option<&GravityPrior>,
) -> Option<Matrix6<f64>> {
    let c = -(pose.r.transpose() * pose.t);
    let (h, _, sum_s, used) = normal_equations(data, idx, &pose.r, &c, None, None);
    if used < 4 {
        return None;
    }
    let dof = (2 * used) as f64 - 6.0;
    let sigma2 = (sum_s / dof).max(1e-12);
    let mut info = h / sigma2;
    if let Some(g) = gravity {
        let jg = pose.r * skew(&WORLD_DOWN) / g.sigma_rad;
        let jtj = jg.transpose() * jg;
        for a in 0..3 {
            for b in 0..3 {
                info[(a, b)] += jtj[(a, b)];
            }
        }
    }
    covariance_from_information(&info)
}
