//! Simulated visual-inertial odometry for a sequence with ground truth: what ARKit or ARCore
//! would report along the same walk.
//!
//! The odometry frame is the map turned by a random yaw, shifted, and tilted by `tilt_deg`
//! (VIO's gravity is good, not perfect). Along the walk it drifts as VIO does, step by step: the
//! heading error grows at `yaw_drift_deg_per_min` (random sign) and turns every later step and
//! the camera's orientation by it; each step adds translation drift of `drift_per_m` × its
//! length in a slowly turning random direction (so it grows about linearly with distance).
//! Each frame's reported pose then gets independent noise (`noise_m`, `noise_deg`).

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

use crate::fusion::anchor::compose;
use crate::pose::CamFromWorld;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VioNoise {
    pub drift_per_m: f64,
    pub yaw_drift_deg_per_min: f64,
    pub noise_m: f64,
    pub noise_deg: f64,
    pub tilt_deg: f64,
    pub seed: u64,
}

impl Default for VioNoise {
    fn default() -> Self {
        Self { drift_per_m: 0.01, yaw_drift_deg_per_min: 1.0, noise_m: 0.01, noise_deg: 0.1, tilt_deg: 0.2, seed: 7 }
    }
}

/// `cam_from_odom` of each frame, from the true `cam_from_map` poses and the frames' times (s).
pub fn simulate(cam_from_map: &[CamFromWorld], times_s: &[f64], n: &VioNoise) -> Vec<CamFromWorld> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(n.seed);
    let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
    // Box–Muller: a standard normal without another crate.
    let mut g = || {
        let (u, v): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random_range(0.0..1.0));
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    // map_from_odom at the start: any yaw, any offset, a small tilt.
    let tilt_axis = Vector3::new(g(), g(), 0.0).normalize();
    let r0 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * UnitQuaternion::from_scaled_axis(tilt_axis * n.tilt_deg.to_radians());
    let t0 = Vector3::new(20.0 * g(), 20.0 * g(), 2.0 * g());
    let map_from_odom0 = CamFromWorld::new(r0, t0);

    let yaw_sign = if g() >= 0.0 { 1.0 } else { -1.0 };
    let mut dir = Vector3::new(g(), g(), 0.3 * g()).normalize();
    // The reported path integrates the true steps turned by the yaw error so far, plus
    // translation drift: a heading error bends what follows, it does not swing the whole
    // past about the odometry origin.
    let truth: Vec<CamFromWorld> = cam_from_map.iter().map(|p| compose(p, &map_from_odom0)).collect();
    let mut yaw_err = 0.0f64;
    let mut centre = truth.first().map(|p| p.centre()).unwrap_or_default();
    let mut out = Vec::with_capacity(truth.len());
    for (k, t) in truth.iter().enumerate() {
        if k > 0 {
            let step = t.centre() - truth[k - 1].centre();
            let dt = (times_s[k] - times_s[k - 1]).max(0.0);
            yaw_err += yaw_sign * (n.yaw_drift_deg_per_min * dt / 60.0).to_radians();
            dir = (0.9 * dir + 0.3 * Vector3::new(g(), g(), 0.3 * g())).normalize();
            centre += UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_err) * step + dir * (n.drift_per_m * step.norm());
        }
        let odom_from_cam = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_err) * t.rotation.inverse();
        let rotation = odom_from_cam.inverse();
        let reported = CamFromWorld::new(rotation, -(rotation * centre));
        let noise = CamFromWorld::new(
            UnitQuaternion::from_scaled_axis(Vector3::new(g(), g(), g()) * n.noise_deg.to_radians()),
            Vector3::new(g(), g(), g()) * n.noise_m,
        );
        out.push(compose(&noise, &reported));
    }
    out
}
