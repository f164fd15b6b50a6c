//! The sensor prior (SensLoc §3.1): GPS → position in the map's ENU frame, heading + gravity →
//! rotation prior, and the retrieval / PnP gates derived from the reported accuracies.
//!
//! Accuracies are read as one standard deviation (iOS/Android report roughly 68 % radii).

use crate::pose::rotation::angle_between_deg;
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

use super::validate::ValidatedRequest;
use crate::geodesy::EnuFrame;

/// Gate parameters; defaults are the paper's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PriorConfig {
    /// τ_t: minimum retrieval radius (m).
    pub tau_t_m: f64,
    /// τ_o: minimum principal-axis gate (degrees).
    pub tau_o_deg: f64,
    /// τ_ε: minimum gravity-direction tolerance for pose hypotheses (degrees).
    pub tau_eps_deg: f64,
    /// The retrieval radius grows past τ_t to this many σ_h of the fix. 2, chosen on the
    /// development benchmark's calibration half over 3: a wider disc lets the global descriptor
    /// pick references farther from the fix, and at night it picks wrong ones.
    #[serde(default = "default_gate_sigmas")]
    pub gate_sigmas: f64,
}

fn default_gate_sigmas() -> f64 {
    2.0
}

impl Default for PriorConfig {
    fn default() -> Self {
        Self { tau_t_m: 20.0, tau_o_deg: 60.0, tau_eps_deg: 2.0, gate_sigmas: default_gate_sigmas() }
    }
}

/// How many σ_h a map's coverage test allows: generous, since a miss answers NO_MAP_COVERAGE.
const COVERAGE_SIGMAS: f64 = 3.0;

impl PriorConfig {
    /// Effective retrieval radius max(τ_t, gate_sigmas·σ_h); σ unknown → τ_t.
    pub fn radius_m(&self, horizontal_sigma_m: Option<f64>) -> f64 {
        self.disc_m(self.gate_sigmas, horizontal_sigma_m)
    }
    /// The disc about the fix that must meet a map's coverage: max(τ_t, 3σ_h).
    pub fn coverage_radius_m(&self, horizontal_sigma_m: Option<f64>) -> f64 {
        self.disc_m(COVERAGE_SIGMAS, horizontal_sigma_m)
    }
    fn disc_m(&self, sigmas: f64, horizontal_sigma_m: Option<f64>) -> f64 {
        self.tau_t_m.max(sigmas * horizontal_sigma_m.unwrap_or(0.0))
    }
    /// Principal-axis gate max(τ_o, 3σ_heading), capped at 180° (beyond that it gates nothing).
    pub fn axis_gate_deg(&self, heading_sigma_deg: Option<f64>) -> f64 {
        self.tau_o_deg.max(3.0 * heading_sigma_deg.unwrap_or(0.0)).min(180.0)
    }
    /// Gravity tolerance max(τ_ε, 3σ_gravity), capped at 180°.
    pub fn gravity_gate_deg(&self, gravity_sigma_deg: Option<f64>) -> f64 {
        self.tau_eps_deg.max(3.0 * gravity_sigma_deg.unwrap_or(0.0)).min(180.0)
    }
}

/// Below this horizontal component of the optical axis (sin of ~0.6°), the azimuth is undefined.
const MIN_HORIZONTAL_AXIS: f64 = 0.01;

/// Rotation prior R (cam_from_world, world = ENU) such that the camera's optical axis (z) has
/// azimuth `heading_deg` (clockwise from north = +y, east = +x) and R·(0,0,-1) = `down`.
/// None when the optical axis is (nearly) vertical, where the heading does not fix the yaw.
pub fn rotation_from_heading_gravity(heading_deg: f64, down: &Unit<Vector3<f64>>) -> Option<Rotation3<f64>> {
    let up_c = -down.into_inner();
    // Horizontal part of the optical axis, in the camera frame and in the world frame.
    let z = Vector3::z();
    let f_c = z - up_c * z.dot(&up_c);
    if f_c.norm() < MIN_HORIZONTAL_AXIS {
        return None;
    }
    let f_c = f_c.normalize();
    let h = heading_deg.to_radians();
    let f_w = Vector3::new(h.sin(), h.cos(), 0.0);
    let up_w = Vector3::z();
    // Orthonormal triads (forward, left, up) in both frames; R maps the world triad onto the camera's.
    let a_c = Matrix3::from_columns(&[f_c, up_c.cross(&f_c), up_c]);
    let a_w = Matrix3::from_columns(&[f_w, up_w.cross(&f_w), up_w]);
    Some(Rotation3::from_matrix_unchecked(a_c * a_w.transpose()))
}

/// Orientation of a camera in the response's geo block.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GeoOrientation {
    /// Azimuth of the optical axis, degrees clockwise from north, in [0, 360).
    pub heading_deg: f64,
    /// Elevation of the optical axis above the horizon, degrees in [-90, 90] (positive: looking up).
    pub pitch_deg: f64,
    /// Rotation about the optical axis, degrees in (-180, 180]: positive when the image's right
    /// side dips (gravity gains a +x component); roll = atan2(g_x, g_y) for down vector g.
    pub roll_deg: f64,
}

/// Down direction in the camera frame for a cam_from_world rotation: R·(0,0,-1).
pub fn gravity_from_rotation(r: &Rotation3<f64>) -> Unit<Vector3<f64>> {
    Unit::new_normalize(r * Vector3::new(0.0, 0.0, -1.0))
}

/// Heading (azimuth of the optical axis); None when the axis is (nearly) vertical.
pub fn heading_from_rotation(r: &Rotation3<f64>) -> Option<f64> {
    let axis_w = r.inverse() * Vector3::z();
    if axis_w.xy().norm() < MIN_HORIZONTAL_AXIS {
        return None;
    }
    Some(axis_w.x.atan2(axis_w.y).to_degrees().rem_euclid(360.0) % 360.0)
}

/// Heading/pitch/roll of a cam_from_world rotation in an ENU world. Such that
/// R = R_z(roll)·R_x(pitch)·R_0(heading) in camera axes; the heading is reported as 0 when the
/// optical axis is vertical.
pub fn orientation_from_rotation(r: &Rotation3<f64>) -> GeoOrientation {
    let g = gravity_from_rotation(r);
    let pitch = (-g.z).clamp(-1.0, 1.0).asin().to_degrees();
    let roll = g.x.atan2(g.y).to_degrees();
    GeoOrientation { heading_deg: heading_from_rotation(r).unwrap_or(0.0), pitch_deg: pitch, roll_deg: if roll <= -180.0 { 180.0 } else { roll } }
}

/// Down vector in the camera for a given pitch (up positive) and roll, the inverse of the above.
pub fn gravity_from_pitch_roll(pitch_deg: f64, roll_deg: f64) -> Unit<Vector3<f64>> {
    let (p, r) = (pitch_deg.to_radians(), roll_deg.to_radians());
    Unit::new_normalize(Vector3::new(r.sin() * p.cos(), r.cos() * p.cos(), -p.sin()))
}


/// The prior for one request. Missing sensors leave the matching parts `None`.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorPrior {
    /// GPS position in the map's ENU frame (m). When the altitude is unknown, z is 0 (the origin's
    /// height) and `altitude_known` is false: only x-y should be used.
    pub position_enu: Option<Vector3<f64>>,
    pub altitude_known: bool,
    /// Retrieval radius max(τ_t, 3σ_h); present with the position.
    pub radius_m: Option<f64>,
    /// The GPS's own horizontal σ, when it reported one.
    pub horizontal_sigma_m: Option<f64>,
    pub vertical_sigma_m: Option<f64>,
    /// Heading in [0, 360) and the principal-axis gate max(τ_o, 3σ_heading).
    pub heading_deg: Option<f64>,
    /// The compass's own σ, when it reported one.
    pub heading_sigma_deg: Option<f64>,
    pub axis_gate_deg: Option<f64>,
    /// Measured down direction in the camera frame and the tolerance max(τ_ε, 3σ_gravity).
    pub gravity: Option<Unit<Vector3<f64>>>,
    pub gravity_gate_deg: Option<f64>,
    /// Full rotation prior (cam_from_world, ENU) when heading and gravity are both present.
    pub rotation: Option<Rotation3<f64>>,
}

impl SensorPrior {
    /// Builds the prior in the map frame `map_frame` (the map's ENU frame about its WGS84 origin).
    pub fn from_request(req: &ValidatedRequest, map_frame: &EnuFrame, cfg: &PriorConfig) -> Self {
        let (position_enu, altitude_known, radius_m, vertical_sigma_m) = match &req.gps {
            None => (None, false, None, None),
            Some(g) => {
                let mut pos = g.position;
                if !g.altitude_known {
                    pos.altitude = map_frame.origin.altitude;
                }
                let mut p = map_frame.to_enu(&pos);
                if !g.altitude_known {
                    p.z = 0.0;
                }
                (Some(p), g.altitude_known, Some(cfg.radius_m(g.horizontal_accuracy_m)), g.vertical_accuracy_m)
            }
        };
        let horizontal_sigma_m = req.gps.as_ref().and_then(|g| g.horizontal_accuracy_m);
        let heading_deg = req.heading.map(|h| h.degrees);
        let heading_sigma_deg = req.heading.and_then(|h| h.accuracy_deg);
        let axis_gate_deg = req.heading.map(|h| cfg.axis_gate_deg(h.accuracy_deg));
        let gravity = req.gravity.map(|g| g.down);
        let gravity_gate_deg = req.gravity.map(|g| cfg.gravity_gate_deg(g.accuracy_deg));
        let rotation = match (heading_deg, &gravity) {
            (Some(h), Some(g)) => rotation_from_heading_gravity(h, g),
            _ => None,
        };
        Self {
            position_enu,
            altitude_known,
            radius_m,
            horizontal_sigma_m,
            vertical_sigma_m,
            heading_deg,
            heading_sigma_deg,
            axis_gate_deg,
            gravity,
            gravity_gate_deg,
            rotation,
        }
    }

    /// The query's optical axis in the world when the full rotation prior exists.
    pub fn optical_axis_world(&self) -> Option<Vector3<f64>> {
        self.rotation.map(|r| r.inverse() * Vector3::z())
    }

    /// Principal-axis gate for a reference camera with optical axis `ref_axis_world` (ENU).
    /// With a full rotation prior the 3-D angle between the axes is gated; with a heading only,
    /// the azimuth difference; with no heading everything passes. `widen` multiplies the gate
    /// (retrieval widens it once by 2×).
    pub fn axis_gate_accepts(&self, ref_axis_world: &Vector3<f64>, widen: f64) -> bool {
        let (Some(gate), Some(heading)) = (self.axis_gate_deg, self.heading_deg) else { return true };
        let gate = (gate * widen).min(180.0);
        if let Some(q) = self.optical_axis_world() {
            return angle_between_deg(&q, ref_axis_world) <= gate;
        }
        if ref_axis_world.xy().norm() < MIN_HORIZONTAL_AXIS {
            return true; // a vertical reference axis has no azimuth to compare
        }
        let ref_az = ref_axis_world.x.atan2(ref_axis_world.y).to_degrees();
        let d = (ref_az - heading).rem_euclid(360.0);
        d.min(360.0 - d) <= gate
    }

    /// Horizontal distance test against the retrieval radius (always true without GPS).
    pub fn within_radius(&self, xy: [f64; 2], widen: f64) -> bool {
        match (self.position_enu, self.radius_m) {
            (Some(p), Some(r)) => (p.x - xy[0]).hypot(p.y - xy[1]) <= r * widen,
            _ => true,
        }
    }

    /// Whether a pose hypothesis' rotation agrees with the measured gravity (true without gravity).
    pub fn gravity_accepts(&self, cam_from_world: &Rotation3<f64>) -> bool {
        match (&self.gravity, self.gravity_gate_deg) {
            (Some(g), Some(gate)) => angle_between_deg(&gravity_from_rotation(cam_from_world), g) <= gate,
            _ => true,
        }
    }
}
