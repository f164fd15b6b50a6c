//! `sensloc bench pnp-multi`: multi-frame (generalized camera) problems written by
//! `bench/pnp_multi/gen_multi.py` (a JSON header + little-endian float64 `.bin` per problem).
//! Compares the generalized upright solver (`estimate_generalized_pose`) with per-frame up2p
//! (`estimate_absolute_pose`, gravity from each frame's `cam_from_rig`) plus pose averaging.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use nalgebra::{Matrix3, Vector2, Vector3};
use serde::Deserialize;

use super::pnp::{f64_array, read_problem_files};

use super::pnp::{SUCCESS_POS_M, SUCCESS_ROT_DEG};
use crate::pose::rotation::{orthonormalize, rotation_angle_deg, WORLD_DOWN};
use crate::pose::{
    estimate_absolute_pose, estimate_generalized_pose, AbsolutePoseOptions, Camera, CameraModel,
    GeneralizedPoseOptions, PoseMode, RigFrame, RigObservation, RtPose,
};
use crate::pose::refine::RobustLoss;

/// A frame's estimate enters the average only with at least this many inliers (the same rule
/// as `bench/pnp_multi/peers.py`; 4 is the fewest a 20-point frame at 80 % outliers has).
pub const MIN_FRAME_INLIERS: usize = 4;
pub const METHODS: [&str; 2] = ["generalized", "up2p_perframe"];

/// One multi-frame problem (pinhole camera shared by all frames).
#[derive(Debug, Clone)]
pub struct MultiProblem {
    pub name: String,
    pub outlier_ratio: f64,
    pub size: (u32, u32),
    /// fx, fy, cx, cy.
    pub params: [f64; 4],
    pub cam_from_rig: Vec<RtPose>,
    /// Ground-truth rig_from_world rotation and the rig origin in the world.
    pub r_gt: Matrix3<f64>,
    pub c_gt: Vector3<f64>,
    /// Per frame: observed pixels and world points.
    pub points2d: Vec<Vec<Vector2<f64>>>,
    pub points3d: Vec<Vec<Vector3<f64>>>,
}

impl MultiProblem {
    pub fn frames(&self) -> usize {
        self.cam_from_rig.len()
    }
    pub fn points_per_frame(&self) -> usize {
        self.points2d.first().map_or(0, Vec::len)
    }
}

#[derive(Deserialize)]
struct Manifest {
    problems: Vec<ManifestEntry>,
}

#[derive(Deserialize)]
struct ManifestEntry {
    name: String,
    frames: usize,
    points: usize,
    outlier_ratio: f64,
}

fn load_problem(dir: &Path, e: &ManifestEntry) -> Result<MultiProblem> {
    let (h, bin) = read_problem_files(dir, &e.name, "pnp_multi_v1")?;
    if h.camera_model != "PINHOLE" {
        bail!("{}: camera {}; expected PINHOLE", e.name, h.camera_model);
    }
    let array = |name: &str, len: usize| f64_array(&bin, &h, name, Some(len));
    let (nf, np) = (e.frames, e.points);
    let size = array("image_size", 2)?;
    let k = array("camera_params", 4)?;
    let rcr = array("cam_from_rig_R", 9 * nf)?;
    let tcr = array("cam_from_rig_t", 3 * nf)?;
    let r = array("R_rig_from_world_gt", 9)?;
    let c = array("C_rig_gt", 3)?;
    let p2 = array("points2d", 2 * nf * np)?;
    let p3 = array("points3d", 3 * nf * np)?;
    if !(size[0] >= 1.0 && size[1] >= 1.0 && size[0] < 1e6 && size[1] < 1e6) || nf == 0 {
        bail!("{}: image size {}x{} or {nf} frames is invalid", e.name, size[0], size[1]);
    }
    Ok(MultiProblem {
        name: e.name.clone(),
        outlier_ratio: e.outlier_ratio,
        size: (size[0] as u32, size[1] as u32),
        params: [k[0], k[1], k[2], k[3]],
        cam_from_rig: (0..nf)
            .map(|f| RtPose {
                r: Matrix3::from_row_slice(&rcr[9 * f..9 * f + 9]),
                t: Vector3::from_column_slice(&tcr[3 * f..3 * f + 3]),
            })
            .collect(),
        r_gt: Matrix3::from_row_slice(&r),
        c_gt: Vector3::from_column_slice(&c),
        points2d: p2.chunks_exact(2 * np).map(|f| f.chunks_exact(2).map(|c| Vector2::new(c[0], c[1])).collect()).collect(),
        points3d: p3
            .chunks_exact(3 * np)
            .map(|f| f.chunks_exact(3).map(|c| Vector3::new(c[0], c[1], c[2])).collect())
            .collect(),
    })
}

/// Solver settings shared by both methods.
#[derive(Debug, Clone)]
pub struct MultiSettings {
    pub threshold_px: f64,
    /// Tilt σ of the generalized solver and gravity σ of per-frame up2p, degrees.
    pub sigma_deg: f64,
    pub seed: u64,
}

/// rig_from_world estimate as (R_rig_from_world, rig origin in the world).
type RigEstimate = (Matrix3<f64>, Vector3<f64>);

/// The generalized upright solver on all frames at once.
pub fn solve_generalized(p: &MultiProblem, s: &MultiSettings) -> Option<RigEstimate> {
    let [fx, fy, cx, cy] = p.params;
    let frames: Vec<RigFrame> = p.cam_from_rig.iter().map(|&cam_from_rig| RigFrame::new(cam_from_rig, fx, fy)).collect();
    let obs: Vec<RigObservation> = p
        .points2d
        .iter()
        .zip(&p.points3d)
        .enumerate()
        .flat_map(|(frame, (x2, x3))| {
            x2.iter().zip(x3).map(move |(u, xw)| RigObservation {
                frame,
                xn: Vector2::new((u.x - cx) / fx, (u.y - cy) / fy),
                xw: *xw,
            })
        })
        .collect();
    let mut opts = GeneralizedPoseOptions {
        max_reproj_error_px: s.threshold_px,
        tilt_sigma_deg: s.sigma_deg,
        ..Default::default()
    };
    opts.refine.loss = RobustLoss::Cauchy(0.5 * s.threshold_px);
    opts.ransac.seed = s.seed;
    let r = estimate_generalized_pose(&frames, &obs, &opts).ok()?;
    Some((r.rig_from_world.rotation_matrix(), r.rig_from_world.centre()))
}

/// Per-frame up2p (gravity = the rig's down in each camera, from cam_from_rig), each frame's
/// rig_from_world = cam_from_rig⁻¹ ∘ cam_from_world, then the chordal mean of the rotations and
/// the mean of the rig origins over the frames with ≥ MIN_FRAME_INLIERS inliers.
pub fn solve_up2p_perframe(p: &MultiProblem, camera: &Camera, s: &MultiSettings) -> Option<RigEstimate> {
    let mut opts = AbsolutePoseOptions::with_threshold(PoseMode::Up2p, s.threshold_px);
    opts.ransac.seed = s.seed;
    let (mut rsum, mut csum, mut k) = (Matrix3::zeros(), Vector3::zeros(), 0usize);
    for (f, cr) in p.cam_from_rig.iter().enumerate() {
        let g = cr.r * WORLD_DOWN;
        let Ok(r) = estimate_absolute_pose(&p.points2d[f], &p.points3d[f], camera, Some((g, s.sigma_deg)), &opts) else {
            continue;
        };
        if r.stats.num_inliers < MIN_FRAME_INLIERS {
            continue;
        }
        let rcw = r.pose.rotation_matrix();
        let rrw = cr.r.transpose() * rcw;
        let trw = cr.r.transpose() * (r.pose.translation - cr.t);
        rsum += rrw;
        csum += -(rrw.transpose() * trw);
        k += 1;
    }
    (k > 0).then(|| (orthonormalize(&rsum).to_rotation_matrix().into_inner(), csum / k as f64))
}

/// One record per problem and method.
#[derive(Debug, Clone)]
pub struct MultiRecord {
    pub frames: usize,
    pub points: usize,
    pub outlier_ratio: f64,
    pub method: &'static str,
    pub ms: f64,
    /// Infinite when the method returned no pose.
    pub rot_err_deg: f64,
    pub pos_err_m: f64,
    pub success: bool,
}

fn record(p: &MultiProblem, method: &'static str, ms: f64, est: Option<RigEstimate>) -> MultiRecord {
    let (rot, pos) = est.map_or((f64::INFINITY, f64::INFINITY), |(r, c)| {
        (rotation_angle_deg(&r, &p.r_gt), (c - p.c_gt).norm())
    });
    MultiRecord {
        frames: p.frames(),
        points: p.points_per_frame(),
        outlier_ratio: p.outlier_ratio,
        method,
        ms,
        rot_err_deg: rot,
        pos_err_m: pos,
        success: rot < SUCCESS_ROT_DEG && pos < SUCCESS_POS_M,
    }
}

fn timed<T>(repeats: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut times = Vec::with_capacity(repeats);
    let mut out = None;
    for _ in 0..repeats.max(1) {
        let t0 = Instant::now();
        let r = f();
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        out.get_or_insert(r);
    }
    (median_all(&mut times), out.expect("repeats ≥ 1"))
}

/// Median counting infinities (failures) as values (the mean of the middle two for an even count).
fn median_all(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Runs both methods on every problem of `dir` (single-threaded).
pub fn run_bench(dir: &Path, s: &MultiSettings, repeats: usize) -> Result<Vec<MultiRecord>> {
    let mp = dir.join("manifest.json");
    let manifest: Manifest =
        serde_json::from_slice(&std::fs::read(&mp).with_context(|| format!("reading {}", mp.display()))?)
            .with_context(|| format!("parsing {}", mp.display()))?;
    if manifest.problems.is_empty() {
        bail!("{} lists no problems", mp.display());
    }
    let mut records = Vec::new();
    let mut warmed = false;
    for e in &manifest.problems {
        let p = load_problem(dir, e)?;
        let camera = Camera::new(CameraModel::Pinhole, p.size.0, p.size.1, p.params.to_vec())?;
        if !warmed {
            let _ = solve_generalized(&p, s); // untimed warm-up, as peers.py does
            let _ = solve_up2p_perframe(&p, &camera, s);
            warmed = true;
        }
        let (ms, est) = timed(repeats, || solve_generalized(&p, s));
        records.push(record(&p, METHODS[0], ms, est));
        let (ms, est) = timed(repeats, || solve_up2p_perframe(&p, &camera, s));
        records.push(record(&p, METHODS[1], ms, est));
    }
    Ok(records)
}

/// The per-(frames, points, outlier ratio, method) table as markdown, with a header line.
pub fn format_table(records: &[MultiRecord], s: &MultiSettings, repeats: usize) -> String {
    let mut cells: BTreeMap<(usize, usize, u32, usize), Vec<&MultiRecord>> = BTreeMap::new();
    for r in records {
        let mi = METHODS.iter().position(|m| *m == r.method).unwrap_or(usize::MAX);
        cells.entry((r.frames, r.points, (r.outlier_ratio * 100.0).round() as u32, mi)).or_default().push(r);
    }
    let mut out = format!(
        "sensloc, single-threaded, {}, threshold {} px, tilt/gravity σ {}°, {repeats} timed runs per problem \
         (median); success = rot < {SUCCESS_ROT_DEG}° and pos < {SUCCESS_POS_M} m; failures count as infinite errors.\n\n\
         | frames | pts/frame | outl | method | #prob | median ms | success % | median rot deg | median pos m |\n\
         |---:|---:|---:|---|---:|---:|---:|---:|---:|\n",
        super::cpu_model(),
        s.threshold_px,
        s.sigma_deg
    );
    for ((f, np, o, mi), rs) in &cells {
        let mut ms: Vec<f64> = rs.iter().map(|r| r.ms).collect();
        let mut rot: Vec<f64> = rs.iter().map(|r| r.rot_err_deg).collect();
        let mut pos: Vec<f64> = rs.iter().map(|r| r.pos_err_m).collect();
        let succ = 100.0 * rs.iter().filter(|r| r.success).count() as f64 / rs.len() as f64;
        out += &format!(
            "| {f} | {np} | {:.2} | {} | {} | {:.3} | {succ:.0} | {:.4} | {:.4} |\n",
            *o as f64 / 100.0,
            METHODS.get(*mi).unwrap_or(&"?"),
            rs.len(),
            median_all(&mut ms),
            median_all(&mut rot),
            median_all(&mut pos)
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::rotation::exp_so3;
    use rand::{Rng, SeedableRng};

    /// A tiny problem in gen_multi.py's geometry: 3 frames 1.5 m apart, 30 points each, half
    /// outliers, rig tilted by 0.2°.
    fn tiny_problem() -> MultiProblem {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let (f, cx, cy) = (800.0, 640.0, 480.0);
        // level camera looking along rig +x: columns (0,-1,0), (0,0,-1), (1,0,0) of R_rig_from_cam
        let r_rc = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let r_tilt = exp_so3(&Vector3::new(0.2f64.to_radians(), 0.0, 0.0));
        let r_rw = r_tilt * exp_so3(&Vector3::new(0.0, 0.0, 1.1));
        let c_rig = Vector3::new(12.0, -7.0, 0.2);
        let t_rw = -r_rw * c_rig;
        let mut p = MultiProblem {
            name: "tiny".into(),
            outlier_ratio: 0.5,
            size: (1280, 960),
            params: [f, f, cx, cy],
            cam_from_rig: Vec::new(),
            r_gt: r_rw,
            c_gt: c_rig,
            points2d: Vec::new(),
            points3d: Vec::new(),
        };
        for k in 0..3 {
            let yaw = exp_so3(&Vector3::new(0.0, 0.0, rng.random_range(-0.2..0.2)));
            let r_cr = (yaw * r_rc).transpose();
            let c = Vector3::new(1.5 * k as f64, rng.random_range(-0.2..0.2), 1.5);
            let t_cr = -r_cr * c;
            let (mut x2, mut x3) = (Vec::new(), Vec::new());
            for i in 0..30 {
                let (u, v, d): (f64, f64, f64) =
                    (rng.random_range(0.0..1280.0), rng.random_range(0.0..960.0), rng.random_range(4.0..40.0));
                let xc = Vector3::new((u - cx) / f * d, (v - cy) / f * d, d);
                let xr = r_cr.transpose() * (xc - t_cr);
                x3.push(r_rw.transpose() * (xr - t_rw));
                x2.push(if i % 2 == 0 {
                    Vector2::new(u + rng.random_range(-1.0..1.0), v + rng.random_range(-1.0..1.0))
                } else {
                    Vector2::new(rng.random_range(0.0..1280.0), rng.random_range(0.0..960.0))
                });
            }
            p.cam_from_rig.push(RtPose { r: r_cr, t: t_cr });
            p.points2d.push(x2);
            p.points3d.push(x3);
        }
        p
    }

    #[test]
    fn generalized_solver_succeeds_on_a_tiny_problem() {
        let p = tiny_problem();
        let s = MultiSettings { threshold_px: 4.0, sigma_deg: 0.5, seed: 0 };
        let rec = record(&p, METHODS[0], 0.0, solve_generalized(&p, &s));
        assert!(rec.success, "{rec:?}");
        assert!(rec.rot_err_deg < 0.2 && rec.pos_err_m < 0.1, "{rec:?}");
        let camera = Camera::new(CameraModel::Pinhole, 1280, 960, p.params.to_vec()).unwrap();
        let rec = record(&p, METHODS[1], 0.0, solve_up2p_perframe(&p, &camera, &s));
        assert!(rec.success, "{rec:?}");
        let table = format_table(&[rec], &s, 1);
        assert_eq!(table.lines().filter(|l| l.starts_with("| 3 | 30 | 0.50 | up2p_perframe | 1 |")).count(), 1, "{table}");
    }
}
