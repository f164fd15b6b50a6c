//! Validation of request metadata into typed, range-checked values.
//!
//! Heading policy: any finite value in [-360, 360] degrees is accepted and wrapped into [0, 360),
//! because Android reports azimuths in (-180, 180] while iOS uses [0, 360); values beyond ±360
//! are rejected as a likely unit or encoding error.

use nalgebra::{Unit, Vector3};

use super::request::{CameraMeta, RequestMetadata};
use crate::geodesy::Geodetic;
use crate::pose::camera::{Camera, CameraModel};
use crate::matching::Matcher;

/// A typed validation error: which field, what was wrong, what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid `{field}`: {problem}; allowed: {allowed}")]
pub struct ValidationError {
    pub field: String,
    pub problem: String,
    pub allowed: String,
}

impl ValidationError {
    pub fn new(field: &str, problem: impl Into<String>, allowed: impl Into<String>) -> Self {
        Self { field: field.to_string(), problem: problem.into(), allowed: allowed.into() }
    }
}

/// Largest accepted image side (pixels) in a camera description.
pub const MAX_CAMERA_SIDE: i64 = 65_535;
/// Accepted GPS altitudes (m, WGS84 ellipsoidal height): the deepest trench to the edge of space.
pub const ALTITUDE_RANGE_M: (f64, f64) = (-11_000.0, 100_000.0);
/// Accepted headings (degrees), wrapped into [0, 360) afterwards; see the module docs.
pub const HEADING_RANGE_DEG: (f64, f64) = (-360.0, 360.0);

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidGps {
    /// Altitude is 0 when missing; see `altitude_known`.
    pub position: Geodetic,
    pub altitude_known: bool,
    pub horizontal_accuracy_m: Option<f64>,
    pub vertical_accuracy_m: Option<f64>,
}

/// Accuracy of an EXIF GPS fix that states none (m, 1σ).
pub const DEFAULT_EXIF_GPS_ACCURACY_M: f64 = 10.0;

impl ValidGps {
    /// The image's EXIF GPS as a prior, for a request that sent none.
    pub fn from_exif(g: &crate::features::ExifGps) -> Option<Self> {
        Some(Self {
            position: g.position()?,
            altitude_known: g.altitude_m.is_some(),
            horizontal_accuracy_m: Some(g.horizontal_accuracy_m().unwrap_or(DEFAULT_EXIF_GPS_ACCURACY_M)),
            vertical_accuracy_m: None,
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidHeading {
    /// Wrapped into [0, 360).
    pub degrees: f64,
    pub accuracy_deg: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidGravity {
    /// Unit down direction in the camera frame.
    pub down: Unit<Vector3<f64>>,
    pub accuracy_deg: Option<f64>,
}

/// Everything in the request metadata, checked.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ValidatedRequest {
    pub map: Option<String>,
    pub camera: Option<Camera>,
    pub gps: Option<ValidGps>,
    pub heading: Option<ValidHeading>,
    pub gravity: Option<ValidGravity>,
    pub capture_time: Option<String>,
    pub condition: Option<String>,
    pub matcher: Option<Matcher>,
    pub query_long_side: Option<u32>,
    pub odometry: Option<ValidOdometry>,
    /// Opened (and its signature checked) by fusion, which holds the key.
    pub fusion_state: Option<String>,
}

/// The frame's odometry in the server's convention, and its time on the odometry clock.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidOdometry {
    pub odometry: crate::fusion::odometry::Odometry,
    pub timestamp_s: Option<f64>,
}

/// Bounds of `query_long_side`: below 320 px a coarse cell covers too much of the scene to
/// match; above 1600 px the network's time and memory grow past a query's budget.
pub const QUERY_LONG_SIDE_RANGE: (u32, u32) = (320, 1600);

impl ValidatedRequest {
    /// True when the client hinted a night-time capture ("night", case-insensitive).
    pub fn is_night(&self) -> bool {
        self.condition.as_deref().is_some_and(|c| c.trim().eq_ignore_ascii_case("night"))
    }
}

fn finite(field: &str, v: f64) -> Result<f64, ValidationError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ValidationError::new(field, format!("{v} is not a finite number"), "finite numbers (no NaN or infinity)"))
    }
}

fn in_range(field: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<f64, ValidationError> {
    let v = finite(field, v)?;
    if (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(ValidationError::new(field, format!("{v} is out of range"), format!("[{lo}, {hi}] {unit}")))
    }
}

/// Largest accepted GPS accuracy (1000 km): a larger σ says nothing about the position, and the
/// retrieval radius 3σ of a huge finite σ overflows to infinity (found by fuzzing).
pub const MAX_ACCURACY_M: f64 = 1.0e6;
/// Largest accepted heading / gravity accuracy: a full turn.
pub const MAX_ACCURACY_DEG: f64 = 360.0;

fn accuracy(field: &str, v: Option<f64>, unit: &str, max: f64) -> Result<Option<f64>, ValidationError> {
    match v {
        None => Ok(None),
        Some(a) => {
            let a = finite(field, a)?;
            if a > 0.0 && a <= max {
                Ok(Some(a))
            } else if a > max {
                Err(ValidationError::new(field, format!("{a} is out of range"), format!("> 0 and <= {max} {unit} (omit the field if unknown)")))
            } else {
                Err(ValidationError::new(field, format!("{a} is not positive"), format!("> 0 {unit} (omit the field if unknown)")))
            }
        }
    }
}

fn validate_camera(c: &CameraMeta) -> Result<Camera, ValidationError> {
    let model = CameraModel::from_name(&c.model).ok_or_else(|| {
        ValidationError::new("camera.model", format!("unknown camera model {:?}", c.model), CameraModel::supported_names())
    })?;
    let side = |field: &str, v: i64| -> Result<u32, ValidationError> {
        if (1..=MAX_CAMERA_SIDE).contains(&v) {
            Ok(v as u32)
        } else {
            Err(ValidationError::new(field, format!("{v} is out of range"), format!("[1, {MAX_CAMERA_SIDE}] pixels")))
        }
    };
    let width = side("camera.width", c.width)?;
    let height = side("camera.height", c.height)?;
    if c.params.len() != model.num_params() {
        return Err(ValidationError::new(
            "camera.params",
            format!("{} parameters given for {}", c.params.len(), model.name()),
            format!("exactly {} parameters for {} in COLMAP order", model.num_params(), model.name()),
        ));
    }
    for (i, &p) in c.params.iter().enumerate() {
        finite(&format!("camera.params[{i}]"), p)?;
    }
    // Focal length(s) come first in every supported COLMAP model.
    let n_focal = match model {
        CameraModel::Pinhole | CameraModel::Opencv => 2,
        _ => 1,
    };
    for (i, &f) in c.params.iter().take(n_focal).enumerate() {
        if f <= 0.0 {
            return Err(ValidationError::new(&format!("camera.params[{i}]"), format!("focal length {f} is not positive"), "> 0 pixels"));
        }
    }
    Ok(Camera { model, width, height, params: c.params.clone() })
}

/// Wraps a heading into [0, 360) under the policy in the module docs.
pub fn wrap_heading(field: &str, deg: f64) -> Result<f64, ValidationError> {
    let d = in_range(field, deg, HEADING_RANGE_DEG.0, HEADING_RANGE_DEG.1, "degrees clockwise from true north (wrapped into [0, 360))")?;
    let w = d.rem_euclid(360.0);
    // rem_euclid can return 360.0 for tiny negative inputs due to rounding.
    Ok(if w >= 360.0 { 0.0 } else { w })
}

/// Checks and types the metadata. The first problem found is reported.
pub fn validate(meta: &RequestMetadata) -> Result<ValidatedRequest, ValidationError> {
    let map = match &meta.map {
        None => None,
        Some(m) if m.trim().is_empty() => return Err(ValidationError::new("map", "empty map id", "a map id, or omit the field")),
        Some(m) => Some(m.clone()),
    };
    let camera = meta.camera.as_ref().map(validate_camera).transpose()?;
    let gps = match &meta.gps {
        None => None,
        Some(g) => {
            let lat = in_range("gps.latitude", g.latitude, -90.0, 90.0, "degrees")?;
            let lon = in_range("gps.longitude", g.longitude, -180.0, 180.0, "degrees")?;
            let alt = match g.altitude {
                None => None,
                Some(a) => Some(in_range("gps.altitude", a, ALTITUDE_RANGE_M.0, ALTITUDE_RANGE_M.1, "metres (WGS84 ellipsoidal height)")?),
            };
            let position = Geodetic::new(lat, lon, alt.unwrap_or(0.0))
                .map_err(|e| ValidationError::new("gps", e.to_string(), "a WGS84 position"))?;
            Some(ValidGps {
                position,
                altitude_known: alt.is_some(),
                horizontal_accuracy_m: accuracy("gps.horizontal_accuracy_m", g.horizontal_accuracy_m, "metres", MAX_ACCURACY_M)?,
                vertical_accuracy_m: accuracy("gps.vertical_accuracy_m", g.vertical_accuracy_m, "metres", MAX_ACCURACY_M)?,
            })
        }
    };
    let heading = match &meta.heading {
        None => None,
        Some(h) => Some(ValidHeading {
            degrees: wrap_heading("heading.degrees", h.degrees)?,
            accuracy_deg: accuracy("heading.accuracy_deg", h.accuracy_deg, "degrees", MAX_ACCURACY_DEG)?,
        }),
    };
    let gravity = match &meta.gravity {
        None => None,
        Some(g) => {
            let v = Vector3::new(finite("gravity.x", g.x)?, finite("gravity.y", g.y)?, finite("gravity.z", g.z)?);
            // Scale by the largest component first: the norm of a huge finite vector overflows.
            let m = v.amax();
            let v = if m > 0.0 { v / m } else { v };
            let n = v.norm();
            if !(n > 1e-9 && n.is_finite()) {
                return Err(ValidationError::new("gravity", format!("vector ({}, {}, {}) has no direction", g.x, g.y, g.z), "a non-zero down vector in the camera frame (any scale; it is normalised)"));
            }
            Some(ValidGravity { down: Unit::new_unchecked(v / n), accuracy_deg: accuracy("gravity.accuracy_deg", g.accuracy_deg, "degrees", MAX_ACCURACY_DEG)? })
        }
    };
    if let Some(t) = &meta.capture_time {
        check_rfc3339(t)?;
    }
    let matcher = meta.matcher.as_deref().map(|m| m.parse::<Matcher>().map_err(|e| ValidationError::new("matcher", e, Matcher::ALLOWED))).transpose()?;
    let query_long_side = meta.query_long_side.map(validate_long_side).transpose()?;
    let odometry = meta.odometry.as_ref().map(validate_odometry).transpose()?;
    if let Some(t) = &meta.fusion_state {
        let max = crate::fusion::state::MAX_TOKEN_BYTES;
        if t.len() > max {
            return Err(ValidationError::new("fusion_state", format!("{} bytes", t.len()), format!("at most {max} bytes: the fusion_state of the previous answer, unchanged")));
        }
    }
    if meta.fusion_state.is_some() && odometry.is_none() {
        return Err(ValidationError::new("fusion_state", "sent without odometry", "fusion_state together with the frame's odometry"));
    }
    Ok(ValidatedRequest {
        map,
        camera,
        gps,
        heading,
        gravity,
        capture_time: meta.capture_time.clone(),
        condition: meta.condition.clone(),
        matcher,
        query_long_side,
        odometry,
        fusion_state: meta.fusion_state.clone(),
    })
}

fn validate_odometry(o: &crate::sensor::request::OdometryMeta) -> Result<ValidOdometry, ValidationError> {
    use crate::fusion::odometry::{Convention, Odometry, OdometryError, TrackingState};
    let convention: Convention = o.convention.parse().map_err(|e: OdometryError| ValidationError::new("odometry.convention", e.to_string(), Convention::ALLOWED))?;
    let q: [f64; 4] = o.rotation_wxyz.as_slice().try_into().map_err(|_| {
        ValidationError::new("odometry.rotation_wxyz", format!("{} numbers", o.rotation_wxyz.len()), "4 numbers: a unit quaternion w, x, y, z")
    })?;
    let t: [f64; 3] = o.translation.as_slice().try_into().map_err(|_| {
        ValidationError::new("odometry.translation", format!("{} numbers", o.translation.len()), "3 numbers, metres")
    })?;
    let tracking = match &o.tracking_state {
        None => TrackingState::Normal,
        Some(s) => s.parse().map_err(|e: OdometryError| ValidationError::new("odometry.tracking_state", e.to_string(), TrackingState::ALLOWED))?,
    };
    if let Some(ts) = o.timestamp_s {
        finite("odometry.timestamp_s", ts)?;
    }
    let odometry = Odometry::new(convention, q, t, o.session_id.clone(), tracking).map_err(|e| {
        let (field, allowed) = match e {
            OdometryError::BadSession { .. } => ("odometry.session_id", "1 to 64 printable ASCII characters"),
            OdometryError::NotUnitQuaternion { .. } => ("odometry.rotation_wxyz", "a unit quaternion w, x, y, z (norm 1 within 1e-3)"),
            OdometryError::NonFinite { field: "translation" } => ("odometry.translation", "finite numbers, metres"),
            _ => ("odometry.rotation_wxyz", "finite numbers: a unit quaternion w, x, y, z"),
        };
        ValidationError::new(field, e.to_string(), allowed)
    })?;
    Ok(ValidOdometry { odometry, timestamp_s: o.timestamp_s })
}

fn validate_long_side(v: i64) -> Result<u32, ValidationError> {
    let (lo, hi) = QUERY_LONG_SIDE_RANGE;
    u32::try_from(v)
        .ok()
        .filter(|v| (lo..=hi).contains(v))
        .ok_or_else(|| ValidationError::new("query_long_side", format!("{v} is out of range"), format!("[{lo}, {hi}] pixels (omit the field for the server's default)")))
}

/// A strict structural RFC 3339 check (date-time with 'T' and a Z or ±hh:mm offset), without a
/// calendar crate: fields are range-checked, day-of-month against the month length.
pub fn check_rfc3339(s: &str) -> Result<(), ValidationError> {
    let bad = || ValidationError::new("capture_time", format!("{s:?} is not an RFC 3339 date-time"), "an RFC 3339 date-time, e.g. \"2026-12-13T10:00:00Z\" or \"2026-12-13T11:00:00.5+01:00\"");
    let b = s.as_bytes();
    if b.len() < 20 || !s.is_ascii() {
        return Err(bad());
    }
    let num = |r: std::ops::Range<usize>| -> Option<u32> {
        let t = &s[r];
        if t.bytes().all(|c| c.is_ascii_digit()) { t.parse().ok() } else { None }
    };
    let (y, mo, d, h, mi, se) = match (num(0..4), num(5..7), num(8..10), num(11..13), num(14..16), num(17..19)) {
        (Some(y), Some(mo), Some(d), Some(h), Some(mi), Some(se)) => (y, mo, d, h, mi, se),
        _ => return Err(bad()),
    };
    if b[4] != b'-' || b[7] != b'-' || !matches!(b[10], b'T' | b't') || b[13] != b':' || b[16] != b':' {
        return Err(bad());
    }
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let mdays = [31, if leap { 29 } else { 28 }, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31];
    if !(1..=12).contains(&mo) || d == 0 || d > mdays[(mo - 1) as usize] || h > 23 || mi > 59 || se > 60 {
        return Err(bad());
    }
    let mut rest = &s[19..];
    if let Some(frac) = rest.strip_prefix('.') {
        let n = frac.bytes().take_while(|c| c.is_ascii_digit()).count();
        if n == 0 {
            return Err(bad());
        }
        rest = &frac[n..];
    }
    let ok = match rest {
        "Z" | "z" => true,
        r if r.len() == 6 && matches!(r.as_bytes()[0], b'+' | b'-') && r.as_bytes()[3] == b':' => {
            matches!((num(s.len() - 5..s.len() - 3), num(s.len() - 2..s.len())), (Some(oh), Some(om)) if oh <= 23 && om <= 59)
        }
        _ => false,
    };
    if ok { Ok(()) } else { Err(bad()) }
}

/// Checks the camera's width/height against the decoded (upright) image, allowing a 90° rotation
/// (width and height swapped), which happens when a client reports sensor-native dimensions.
/// Returns true when the sides are swapped.
pub fn check_camera_size(camera: &Camera, image_width: u32, image_height: u32) -> Result<bool, ValidationError> {
    if camera.width == image_width && camera.height == image_height {
        Ok(false)
    } else if camera.width == image_height && camera.height == image_width {
        Ok(true)
    } else {
        Err(ValidationError::new(
            "camera.width/camera.height",
            format!("camera is {}x{} but the image is {}x{}", camera.width, camera.height, image_width, image_height),
            format!("{image_width}x{image_height} or, rotated by 90°, {image_height}x{image_width}"),
        ))
    }
}
