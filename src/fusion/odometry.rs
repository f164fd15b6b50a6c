//! The client's visual-inertial odometry pose, converted to the server's conventions.
//!
//! Whatever the client's convention, an [`Odometry`] holds `cam_from_odom` with
//! - the odometry frame gravity-aligned with z UP (as the map's ENU frame), so that
//!   `map_from_odom` is a yaw, a translation and at most a small tilt;
//! - the camera in COLMAP axes (x right, y down, z forward).
//!
//! For ARKit and ARCore (y-up world, OpenGL camera) the odometry frame is their world turned by
//! +90° about x: odom x = their x, odom y = their −z, odom z = their y. Their "forward" (−z)
//! becomes odom +y, so a phone that starts facing its own −z looks north-like in odom (with ARKit's
//! `.gravityAndHeading` alignment, −z is north and odom is ENU up to the compass error).

// `!(x <= a)` is deliberate: it is also true for NaN, which must be rejected.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::fmt;
use std::str::FromStr;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::pose::rotation::quat_from_wxyz;
use crate::pose::CamFromWorld;

/// Default speed limit between frames: a phone carried by a walker or in a car in town.
pub const MAX_SPEED_M_S: f64 = 10.0;
/// Default rotation-rate limit between frames: a quick turn of a hand-held phone.
pub const MAX_ROTATION_DEG_S: f64 = 360.0;
/// Motion always allowed between two frames whatever the time gap (timestamp jitter, a frame
/// sent twice, odometry re-estimating its recent past).
pub const MIN_ALLOWED_TRANSLATION_M: f64 = 0.5;
/// Rotation always allowed between two frames, as [`MIN_ALLOWED_TRANSLATION_M`].
pub const MIN_ALLOWED_ROTATION_DEG: f64 = 30.0;
/// How far a frame's time may go back and still count as the same instant (clock jitter).
pub const TIME_JITTER_S: f64 = 1e-3;
/// Quaternions must have a norm within this of 1 (catches swapped or non-quaternion fields).
pub const UNIT_QUATERNION_TOLERANCE: f64 = 1e-3;
/// Longest accepted odometry session id, in bytes (it travels in every `fusion_state`).
pub const MAX_SESSION_LEN: usize = 64;

/// How the client expresses its odometry pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Convention {
    /// ARKit `ARFrame.camera.transform`: world_from_cam; world y up (gravity −y); camera x right,
    /// y up, looking down −z.
    Arkit,
    /// ARCore `Frame.getCamera().getPose()`: the same as ARKit (OpenGL style).
    Arcore,
    /// cam_from_world with COLMAP camera axes (x right, y down, z forward). The odometry world
    /// must be gravity-aligned with z UP (as ENU); it is used unchanged.
    Colmap,
}

impl Convention {
    pub const ALLOWED: &'static str = "ARKIT, ARCORE, COLMAP";

    pub fn as_str(self) -> &'static str {
        match self {
            Convention::Arkit => "ARKIT",
            Convention::Arcore => "ARCORE",
            Convention::Colmap => "COLMAP",
        }
    }
}

impl fmt::Display for Convention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Convention {
    type Err = OdometryError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "ARKIT" => Ok(Convention::Arkit),
            "ARCORE" => Ok(Convention::Arcore),
            "COLMAP" => Ok(Convention::Colmap),
            _ => Err(OdometryError::UnknownConvention(clip(s))),
        }
    }
}

/// The client's own view of its tracking quality.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum TrackingState {
    Normal,
    /// ARKit `.limited` / ARCore `PAUSED` recovering: the pose may drift or jump.
    Limited,
}

impl TrackingState {
    pub const ALLOWED: &'static str = "NORMAL, LIMITED";

    pub fn as_str(self) -> &'static str {
        match self {
            TrackingState::Normal => "NORMAL",
            TrackingState::Limited => "LIMITED",
        }
    }
}

impl fmt::Display for TrackingState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for TrackingState {
    type Err = OdometryError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "NORMAL" => Ok(TrackingState::Normal),
            "LIMITED" => Ok(TrackingState::Limited),
            _ => Err(OdometryError::UnknownTrackingState(clip(s))),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OdometryError {
    #[error("unknown odometry convention {0:?}; allowed: {allowed}", allowed = Convention::ALLOWED)]
    UnknownConvention(String),
    #[error("unknown odometry tracking state {0:?}; allowed: {allowed}", allowed = TrackingState::ALLOWED)]
    UnknownTrackingState(String),
    #[error("odometry {field} contains NaN or infinity; send finite numbers")]
    NonFinite { field: &'static str },
    #[error(
        "odometry rotation has quaternion norm {norm:.6}; it must be a unit quaternion [w, x, y, z] \
         (norm 1 within {tol})",
        tol = UNIT_QUATERNION_TOLERANCE
    )]
    NotUnitQuaternion { norm: f64 },
    #[error(
        "odometry session id is not allowed: {reason}; use at most {max} printable ASCII characters",
        max = MAX_SESSION_LEN
    )]
    BadSession { reason: &'static str },
    #[error("odometry timestamps must be finite seconds (got {prev_s} then {cur_s})")]
    NonFiniteTime { prev_s: f64, cur_s: f64 },
    #[error(
        "odometry time went backwards ({prev_s} s then {cur_s} s); send frames in capture order, or start \
         a new sequence"
    )]
    TimeWentBackwards { prev_s: f64, cur_s: f64 },
    #[error(
        "odometry camera moved {distance_m:.2} m in {dt_s:.3} s (at most {allowed_m:.2} m allowed); the \
         odometry jumped or was reset: start a new sequence"
    )]
    ImplausibleTranslation { distance_m: f64, dt_s: f64, allowed_m: f64 },
    #[error(
        "odometry camera turned {angle_deg:.1}° in {dt_s:.3} s (at most {allowed_deg:.1}° allowed); the \
         odometry jumped or was reset: start a new sequence"
    )]
    ImplausibleRotation { angle_deg: f64, dt_s: f64, allowed_deg: f64 },
    #[error("motion limits must be finite and ≥ 0 (got {max_speed_m_s} m/s, {max_rot_deg_s}°/s)")]
    BadLimits { max_speed_m_s: f64, max_rot_deg_s: f64 },
}

/// A validated odometry pose: odom frame z up, camera in COLMAP axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Odometry {
    pub cam_from_odom: CamFromWorld,
    /// The client's odometry session (a new one after an odometry reset), if it sends one.
    pub session: Option<String>,
    pub tracking: TrackingState,
}

impl Odometry {
    /// Converts and validates a client's odometry (see [`cam_from_odom`]); the session id must
    /// be 1 to [`MAX_SESSION_LEN`] printable ASCII characters.
    pub fn new(
        convention: Convention,
        rotation_wxyz: [f64; 4],
        translation: [f64; 3],
        session: Option<String>,
        tracking: TrackingState,
    ) -> Result<Self, OdometryError> {
        if let Some(s) = &session {
            validate_session(s)?;
        }
        Ok(Self { cam_from_odom: cam_from_odom(convention, rotation_wxyz, translation)?, session, tracking })
    }
}

fn validate_session(s: &str) -> Result<(), OdometryError> {
    let reason = if s.is_empty() {
        "it is empty"
    } else if s.len() > MAX_SESSION_LEN {
        "it is too long"
    } else if !s.bytes().all(|b| b.is_ascii_graphic()) {
        "it has a character that is not printable ASCII"
    } else {
        return Ok(());
    };
    Err(OdometryError::BadSession { reason })
}

/// The client's pose (`rotation_wxyz`, `translation` as the convention defines them) as
/// cam_from_odom with the odometry frame z up and the camera in COLMAP axes.
pub fn cam_from_odom(
    convention: Convention,
    rotation_wxyz: [f64; 4],
    translation: [f64; 3],
) -> Result<CamFromWorld, OdometryError> {
    if !rotation_wxyz.iter().all(|v| v.is_finite()) {
        return Err(OdometryError::NonFinite { field: "rotation" });
    }
    if !translation.iter().all(|v| v.is_finite()) {
        return Err(OdometryError::NonFinite { field: "translation" });
    }
    let norm = rotation_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !((norm - 1.0).abs() <= UNIT_QUATERNION_TOLERANCE) {
        return Err(OdometryError::NotUnitQuaternion { norm });
    }
    let q = quat_from_wxyz(rotation_wxyz).ok_or(OdometryError::NotUnitQuaternion { norm })?;
    let t = Vector3::from(translation);
    Ok(match convention {
        Convention::Colmap => CamFromWorld::new(q, t),
        Convention::Arkit | Convention::Arcore => {
            // odom_from_colmapcam = odom_from_world · world_from_glcam · glcam_from_colmapcam
            let odom_from_world = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
            let gl_from_colmap = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
            let odom_from_cam = odom_from_world * q * gl_from_colmap;
            let centre = odom_from_world * t;
            let rotation = odom_from_cam.inverse();
            CamFromWorld::new(rotation, -(rotation * centre))
        }
    })
}

/// Refuses odometry that moved more than physically plausible between two frames: more than
/// `max_speed_m_s · dt` (camera centre) or `max_rot_deg_s · dt` (orientation), with a floor of
/// [`MIN_ALLOWED_TRANSLATION_M`] and [`MIN_ALLOWED_ROTATION_DEG`] whatever the gap. A frame at the
/// same time (or up to [`TIME_JITTER_S`] earlier) gets only the floor; an earlier one is refused.
pub fn plausible_motion(
    prev: &CamFromWorld,
    prev_time_s: f64,
    cur: &CamFromWorld,
    cur_time_s: f64,
    max_speed_m_s: f64,
    max_rot_deg_s: f64,
) -> Result<(), OdometryError> {
    if !(max_speed_m_s >= 0.0 && max_speed_m_s.is_finite() && max_rot_deg_s >= 0.0 && max_rot_deg_s.is_finite()) {
        return Err(OdometryError::BadLimits { max_speed_m_s, max_rot_deg_s });
    }
    if !(prev_time_s.is_finite() && cur_time_s.is_finite()) {
        return Err(OdometryError::NonFiniteTime { prev_s: prev_time_s, cur_s: cur_time_s });
    }
    let raw_dt = cur_time_s - prev_time_s;
    if raw_dt < -TIME_JITTER_S {
        return Err(OdometryError::TimeWentBackwards { prev_s: prev_time_s, cur_s: cur_time_s });
    }
    let dt_s = raw_dt.max(0.0);
    let distance_m = (cur.centre() - prev.centre()).norm();
    let allowed_m = MIN_ALLOWED_TRANSLATION_M + max_speed_m_s * dt_s;
    // `!(a <= b)` also refuses NaN (a pose built by hand with a non-finite translation).
    if !(distance_m <= allowed_m) {
        return Err(OdometryError::ImplausibleTranslation { distance_m, dt_s, allowed_m });
    }
    let angle_deg = prev.rotation.angle_to(&cur.rotation).to_degrees();
    let allowed_deg = MIN_ALLOWED_ROTATION_DEG + max_rot_deg_s * dt_s;
    if !(angle_deg <= allowed_deg) {
        return Err(OdometryError::ImplausibleRotation { angle_deg, dt_s, allowed_deg });
    }
    Ok(())
}

/// Echoes at most 32 characters of a refused value back in an error.
fn clip(s: &str) -> String {
    s.chars().take(32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector3};
    use std::f64::consts::FRAC_1_SQRT_2;

    const EPS: f64 = 1e-12;
    const IDENTITY: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

    fn assert_vec(a: Vector3<f64>, b: [f64; 3]) {
        assert!((a - Vector3::from(b)).norm() < EPS, "{a:?} != {b:?}");
    }

    /// odom_from_cam applied to a camera-frame direction (COLMAP axes).
    fn cam_dir_in_odom(p: &CamFromWorld, d: [f64; 3]) -> Vector3<f64> {
        p.rotation.inverse() * Vector3::from(d)
    }

    const OPTICAL_AXIS: [f64; 3] = [0.0, 0.0, 1.0];
    const IMAGE_DOWN: [f64; 3] = [0.0, 1.0, 0.0];
    const IMAGE_RIGHT: [f64; 3] = [1.0, 0.0, 0.0];

    #[test]
    fn arkit_identity_looks_north_with_image_down_as_odom_down() {
        let p = cam_from_odom(Convention::Arkit, IDENTITY, [0.0; 3]).unwrap();
        assert_vec(cam_dir_in_odom(&p, OPTICAL_AXIS), [0.0, 1.0, 0.0]);
        assert_vec(cam_dir_in_odom(&p, IMAGE_DOWN), [0.0, 0.0, -1.0]);
        assert_vec(cam_dir_in_odom(&p, IMAGE_RIGHT), [1.0, 0.0, 0.0]);
        assert_vec(p.gravity_cam(), IMAGE_DOWN);
        assert_vec(p.centre(), [0.0; 3]);
        assert!((p.rotation_matrix().determinant() - 1.0).abs() < EPS);
    }

    #[test]
    fn arkit_yaw_left_looks_along_odom_minus_x() {
        // 90° about ARKit's y (up): the camera's −z turns to ARKit −x.
        let q = [FRAC_1_SQRT_2, 0.0, FRAC_1_SQRT_2, 0.0];
        let p = cam_from_odom(Convention::Arkit, q, [0.0; 3]).unwrap();
        assert_vec(cam_dir_in_odom(&p, OPTICAL_AXIS), [-1.0, 0.0, 0.0]);
        assert_vec(cam_dir_in_odom(&p, IMAGE_DOWN), [0.0, 0.0, -1.0]);
        assert_vec(cam_dir_in_odom(&p, IMAGE_RIGHT), [0.0, 1.0, 0.0]);
    }

    #[test]
    fn arkit_pitched_down_looks_at_the_floor() {
        // −90° about ARKit's x: camera −z → ARKit −y (down); camera GL −y → ARKit +z (south).
        let q = [FRAC_1_SQRT_2, -FRAC_1_SQRT_2, 0.0, 0.0];
        let p = cam_from_odom(Convention::Arkit, q, [0.0; 3]).unwrap();
        assert_vec(cam_dir_in_odom(&p, OPTICAL_AXIS), [0.0, 0.0, -1.0]);
        assert_vec(cam_dir_in_odom(&p, IMAGE_DOWN), [0.0, -1.0, 0.0]);
        assert_vec(p.gravity_cam(), OPTICAL_AXIS);
    }

    #[test]
    fn arkit_translation_becomes_odom_centre() {
        let q = [FRAC_1_SQRT_2, 0.0, FRAC_1_SQRT_2, 0.0];
        for rotation in [IDENTITY, q] {
            let p = cam_from_odom(Convention::Arkit, rotation, [1.0, 2.0, 3.0]).unwrap();
            assert_vec(p.centre(), [1.0, -3.0, 2.0]);
        }
    }

    #[test]
    fn arcore_equals_arkit() {
        let q = UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0);
        let wxyz = crate::pose::rotation::quat_to_wxyz(&q);
        let t = [0.5, -4.0, 7.25];
        let a = cam_from_odom(Convention::Arkit, wxyz, t).unwrap();
        let b = cam_from_odom(Convention::Arcore, wxyz, t).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn colmap_passes_through() {
        let q = UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0);
        let wxyz = crate::pose::rotation::quat_to_wxyz(&q);
        let p = cam_from_odom(Convention::Colmap, wxyz, [1.0, 2.0, 3.0]).unwrap();
        assert!(p.rotation.angle_to(&q) < EPS);
        assert_eq!(p.translation, Vector3::new(1.0, 2.0, 3.0));
    }

    #[test]
    fn gravity_in_camera_is_preserved_for_every_convention() {
        let gl_from_colmap = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
        for (i, angles) in [(0.0, 0.0, 0.0), (0.3, -1.1, 2.0), (-2.5, 0.4, -0.7), (1.5, 1.5, 1.5)].iter().enumerate() {
            let q = UnitQuaternion::from_euler_angles(angles.0, angles.1, angles.2);
            let wxyz = crate::pose::rotation::quat_to_wxyz(&q);
            let r = q.to_rotation_matrix().into_inner();
            for convention in [Convention::Arkit, Convention::Arcore, Convention::Colmap] {
                let down_cam = match convention {
                    // ARKit/ARCore: gravity is world −y; world_from_glcam is given.
                    Convention::Arkit | Convention::Arcore => {
                        gl_from_colmap * r.transpose() * Vector3::new(0.0, -1.0, 0.0)
                    }
                    Convention::Colmap => r * Vector3::new(0.0, 0.0, -1.0),
                };
                let p = cam_from_odom(convention, wxyz, [i as f64, 1.0, -2.0]).unwrap();
                assert!((p.gravity_cam() - down_cam).norm() < EPS, "{convention} {angles:?}");
            }
        }
    }

    #[test]
    fn bad_quaternions_are_refused() {
        for convention in [Convention::Arkit, Convention::Colmap] {
            let e = cam_from_odom(convention, [1.01, 0.0, 0.0, 0.0], [0.0; 3]).unwrap_err();
            assert!(matches!(e, OdometryError::NotUnitQuaternion { norm } if (norm - 1.01).abs() < 1e-12));
            assert!(e.to_string().contains("1.010000") && e.to_string().contains("unit quaternion"), "{e}");
            let e = cam_from_odom(convention, [0.0; 4], [0.0; 3]).unwrap_err();
            assert!(matches!(e, OdometryError::NotUnitQuaternion { .. }));
            // Within tolerance: accepted and normalized.
            let p = cam_from_odom(convention, [1.0005, 0.0, 0.0, 0.0], [0.0; 3]).unwrap();
            assert!((p.rotation.quaternion().norm() - 1.0).abs() < EPS);
        }
    }

    #[test]
    fn non_finite_input_is_refused() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let e = cam_from_odom(Convention::Arkit, [bad, 0.0, 0.0, 0.0], [0.0; 3]).unwrap_err();
            assert_eq!(e, OdometryError::NonFinite { field: "rotation" });
            let e = cam_from_odom(Convention::Colmap, IDENTITY, [0.0, bad, 0.0]).unwrap_err();
            assert_eq!(e, OdometryError::NonFinite { field: "translation" });
        }
    }

    #[test]
    fn names_parse_and_serialize() {
        for c in [Convention::Arkit, Convention::Arcore, Convention::Colmap] {
            assert_eq!(c.as_str().parse::<Convention>().unwrap(), c);
            assert_eq!(serde_json::to_string(&c).unwrap(), format!("\"{c}\""));
            assert_eq!(serde_json::from_str::<Convention>(&format!("\"{c}\"")).unwrap(), c);
        }
        for t in [TrackingState::Normal, TrackingState::Limited] {
            assert_eq!(t.as_str().parse::<TrackingState>().unwrap(), t);
            assert_eq!(serde_json::to_string(&t).unwrap(), format!("\"{t}\""));
        }
        let e = "arkit".parse::<Convention>().unwrap_err();
        assert!(e.to_string().contains("\"arkit\"") && e.to_string().contains("ARKIT, ARCORE, COLMAP"), "{e}");
        let e = "GOOD".parse::<TrackingState>().unwrap_err();
        assert!(e.to_string().contains("NORMAL, LIMITED"), "{e}");
        assert!(serde_json::from_str::<Convention>("\"Arkit\"").is_err());
    }

    #[test]
    fn odometry_validates_session() {
        let ok = Odometry::new(Convention::Arkit, IDENTITY, [0.0; 3], Some("abc-123".into()), TrackingState::Normal);
        assert_eq!(ok.unwrap().session.as_deref(), Some("abc-123"));
        for bad in ["", "a b", "é", &"x".repeat(MAX_SESSION_LEN + 1)] {
            let e = Odometry::new(Convention::Arkit, IDENTITY, [0.0; 3], Some(bad.into()), TrackingState::Limited);
            assert!(matches!(e, Err(OdometryError::BadSession { .. })), "{bad:?}");
        }
        let e = Odometry::new(Convention::Arkit, [2.0, 0.0, 0.0, 0.0], [0.0; 3], None, TrackingState::Normal);
        assert!(matches!(e, Err(OdometryError::NotUnitQuaternion { .. })));
    }

    fn pose_at(x: f64, yaw_deg: f64) -> CamFromWorld {
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
        CamFromWorld::new(r, -(r * Vector3::new(x, 0.0, 0.0)))
    }

    #[test]
    fn plausible_motion_limits() {
        let check = |p: &CamFromWorld, t0: f64, c: &CamFromWorld, t1: f64| {
            plausible_motion(p, t0, c, t1, MAX_SPEED_M_S, MAX_ROTATION_DEG_S)
        };
        let a = pose_at(0.0, 0.0);
        // Walking: 1.4 m in 1 s, 20° in 1 s.
        check(&a, 10.0, &pose_at(1.4, 20.0), 11.0).unwrap();
        // 10 m/s · 0.1 s + 0.5 m floor = 1.5 m allowed.
        check(&a, 10.0, &pose_at(1.45, 0.0), 10.1).unwrap();
        let e = check(&a, 10.0, &pose_at(1.6, 0.0), 10.1).unwrap_err();
        assert!(matches!(e, OdometryError::ImplausibleTranslation { allowed_m, .. } if (allowed_m - 1.5).abs() < 1e-9));
        // 360°/s · 0.1 s + 30° floor = 66° allowed.
        check(&a, 10.0, &pose_at(0.0, 65.0), 10.1).unwrap();
        let e = check(&a, 10.0, &pose_at(0.0, 67.0), 10.1).unwrap_err();
        assert!(matches!(e, OdometryError::ImplausibleRotation { .. }), "{e}");
        assert!(e.to_string().contains("start a new sequence"), "{e}");
        // Same time (or a jitter earlier): only the floor.
        check(&a, 10.0, &pose_at(0.4, 25.0), 10.0).unwrap();
        check(&a, 10.0, &pose_at(0.4, 25.0), 10.0 - 0.5 * TIME_JITTER_S).unwrap();
        assert!(matches!(check(&a, 10.0, &pose_at(0.6, 0.0), 10.0), Err(OdometryError::ImplausibleTranslation { .. })));
        assert!(matches!(check(&a, 10.0, &pose_at(0.0, 31.0), 10.0), Err(OdometryError::ImplausibleRotation { .. })));
        // Backwards, non-finite times and limits.
        assert!(matches!(check(&a, 10.0, &a, 9.0), Err(OdometryError::TimeWentBackwards { .. })));
        assert!(matches!(check(&a, f64::NAN, &a, 9.0), Err(OdometryError::NonFiniteTime { .. })));
        assert!(matches!(check(&a, 1.0, &a, f64::INFINITY), Err(OdometryError::NonFiniteTime { .. })));
        assert!(matches!(plausible_motion(&a, 0.0, &a, 1.0, f64::NAN, 1.0), Err(OdometryError::BadLimits { .. })));
        assert!(matches!(plausible_motion(&a, 0.0, &a, 1.0, 1.0, -1.0), Err(OdometryError::BadLimits { .. })));
        // A non-finite pose is refused, not waved through.
        let nan = CamFromWorld::new(a.rotation, Vector3::new(f64::NAN, 0.0, 0.0));
        assert!(check(&a, 0.0, &nan, 1.0).is_err());
    }
}
