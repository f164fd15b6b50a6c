//! Conversions between the wire forms and the library types, in one place:
//! - the HTTP JSON body (`RequestMetadata` fields plus `image_base64`) → image + metadata;
//! - proto `LocalizeRequest` → image + `RequestMetadata`;
//! - `LocalizeResult` / `MapInfo` → proto;
//! - the streaming prior (last localized pose → GPS prior for the next frame).
//!
//! Both transports end in the same `RequestMetadata`, so they share validation and semantics.

use axum::body::Bytes;
use base64::Engine as _;

use super::engine::{GeoPoint, MapInfo};
use super::error::ApiError;
use super::proto::v1 as pb;
use crate::localizer::{Accuracy, FusedPose, GeoPose, LocalizeResult, Reason, Rigid, Status};
use crate::pose::camera::CameraModel;
use crate::sensor::{RequestMetadata, ValidationError};
use crate::sensor::request::{CameraMeta, GpsMeta, GravityMeta, HeadingMeta, OdometryMeta};

/// The JSON body field that carries the image.
pub const IMAGE_BASE64_FIELD: &str = "image_base64";

/// Parses `application/json`: the metadata schema plus `image_base64`. The metadata part (the
/// body without the image) is held to the metadata limit, like the multipart `metadata` part.
pub fn json_body(body: &[u8], max_metadata_bytes: usize) -> Result<(Bytes, RequestMetadata), ApiError> {
    let mut obj: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(body).map_err(|e| {
        if e.is_data() {
            ApiError::malformed("body", "the body is not a JSON object", "a JSON object with `image_base64` and the metadata fields")
        } else {
            ApiError::malformed("body", format!("not valid JSON: {e}"), "a JSON object with `image_base64` and the metadata fields")
        }
    })?;
    let image = match obj.remove(IMAGE_BASE64_FIELD) {
        None => {
            return Err(ApiError::malformed(IMAGE_BASE64_FIELD, "missing", "the JPEG or PNG file as a base64 string"))
        }
        Some(serde_json::Value::String(s)) => decode_base64(&s)?,
        Some(_) => {
            return Err(ApiError::malformed(IMAGE_BASE64_FIELD, "not a string", "the JPEG or PNG file as a base64 string"))
        }
    };
    // Re-encoding the few remaining fields lets the one schema parser give the same messages
    // (field paths, NaN hints, size limit) as for a multipart `metadata` part.
    let rest = serde_json::to_vec(&serde_json::Value::Object(obj))
        .map_err(|e| ApiError::internal(format!("re-encoding metadata: {e}")))?;
    let meta = RequestMetadata::from_json_bytes(&rest, max_metadata_bytes)?;
    Ok((image, meta))
}

/// Standard or URL-safe alphabet, padding optional: what proto3's JSON mapping accepts for bytes.
fn decode_base64(s: &str) -> Result<Bytes, ApiError> {
    use base64::engine::{DecodePaddingMode, GeneralPurpose, GeneralPurposeConfig};
    let cfg = GeneralPurposeConfig::new().with_decode_padding_mode(DecodePaddingMode::Indifferent);
    let standard = GeneralPurpose::new(&base64::alphabet::STANDARD, cfg);
    let url_safe = GeneralPurpose::new(&base64::alphabet::URL_SAFE, cfg);
    standard
        .decode(s)
        .or_else(|_| url_safe.decode(s))
        .map(Bytes::from)
        .map_err(|e| ApiError::malformed(IMAGE_BASE64_FIELD, format!("not base64: {e}"), "standard or URL-safe base64"))
}

fn camera_model_name(v: i32) -> Result<&'static str, ApiError> {
    let allowed = || {
        CameraModel::ALL
            .iter()
            .filter_map(|m| pb::CameraModel::from_str_name(m.name()).map(|p| format!("{} ({})", m.name(), p as i32)))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match pb::CameraModel::try_from(v) {
        Ok(pb::CameraModel::Unspecified) => {
            Err(ApiError::invalid("camera.model", "CAMERA_MODEL_UNSPECIFIED: a camera needs a model", allowed()))
        }
        Ok(m) => {
            let name = m.as_str_name();
            CameraModel::from_name(name)
                .map(|c| c.name())
                .ok_or_else(|| ApiError::internal(format!("proto camera model {name} has no library model")))
        }
        Err(_) => Err(ApiError::invalid("camera.model", format!("unknown enum value {v}"), allowed())),
    }
}

/// The proto request → image + the library's metadata (not yet validated).
pub fn proto_request(req: pb::LocalizeRequest) -> Result<(Bytes, RequestMetadata), ApiError> {
    let camera = match req.camera {
        None => None,
        Some(c) => Some(CameraMeta {
            model: camera_model_name(c.model)?.to_string(),
            width: c.width.into(),
            height: c.height.into(),
            params: c.params,
        }),
    };
    let meta = RequestMetadata {
        map: req.map,
        camera,
        gps: req.gps.map(|g| GpsMeta {
            latitude: g.latitude,
            longitude: g.longitude,
            altitude: g.altitude,
            horizontal_accuracy_m: g.horizontal_accuracy_m,
            vertical_accuracy_m: g.vertical_accuracy_m,
        }),
        heading: req.heading.map(|h| HeadingMeta { degrees: h.degrees, accuracy_deg: h.accuracy_deg }),
        gravity: req.gravity.map(|g| GravityMeta { x: g.x, y: g.y, z: g.z, accuracy_deg: g.accuracy_deg }),
        capture_time: req.capture_time,
        condition: req.condition,
        matcher: req.matcher,
        query_long_side: req.query_long_side.map(i64::from),
        odometry: req.odometry.map(|o| OdometryMeta {
            convention: o.convention,
            rotation_wxyz: o.rotation_wxyz,
            translation: o.translation,
            session_id: o.session_id,
            tracking_state: o.tracking_state,
            timestamp_s: o.timestamp_s,
        }),
        fusion_state: req.fusion_state,
    };
    Ok((req.image, meta))
}

/// The library's metadata → a proto request (for clients: the bench, tests, load generators).
pub fn metadata_to_proto(image: Bytes, meta: &RequestMetadata) -> Result<pb::LocalizeRequest, ApiError> {
    let camera = match &meta.camera {
        None => None,
        Some(c) => {
            let model = pb::CameraModel::from_str_name(&c.model)
                .filter(|m| *m != pb::CameraModel::Unspecified)
                .ok_or_else(|| ApiError::invalid("camera.model", format!("unknown camera model {:?}", c.model), CameraModel::supported_names()))?;
            let side = |field: &str, v: i64| {
                i32::try_from(v).map_err(|_| ApiError::invalid(field, format!("{v} is out of range"), "a 32-bit pixel count"))
            };
            Some(pb::Camera {
                model: model as i32,
                width: side("camera.width", c.width)?,
                height: side("camera.height", c.height)?,
                params: c.params.clone(),
            })
        }
    };
    Ok(pb::LocalizeRequest {
        image,
        map: meta.map.clone(),
        camera,
        gps: meta.gps.as_ref().map(|g| pb::Gps {
            latitude: g.latitude,
            longitude: g.longitude,
            altitude: g.altitude,
            horizontal_accuracy_m: g.horizontal_accuracy_m,
            vertical_accuracy_m: g.vertical_accuracy_m,
        }),
        heading: meta.heading.as_ref().map(|h| pb::Heading { degrees: h.degrees, accuracy_deg: h.accuracy_deg }),
        gravity: meta.gravity.as_ref().map(|g| pb::Gravity { x: g.x, y: g.y, z: g.z, accuracy_deg: g.accuracy_deg }),
        capture_time: meta.capture_time.clone(),
        condition: meta.condition.clone(),
        matcher: meta.matcher.clone(),
        query_long_side: meta
            .query_long_side
            .map(|v| {
                let (lo, hi) = crate::sensor::validate::QUERY_LONG_SIDE_RANGE;
                u32::try_from(v).map_err(|_| ApiError::invalid("query_long_side", format!("{v} is out of range"), format!("[{lo}, {hi}] pixels")))
            })
            .transpose()?,
        odometry: meta.odometry.as_ref().map(|o| pb::Odometry {
            convention: o.convention.clone(),
            rotation_wxyz: o.rotation_wxyz.clone(),
            translation: o.translation.clone(),
            session_id: o.session_id.clone(),
            tracking_state: o.tracking_state.clone(),
            timestamp_s: o.timestamp_s,
        }),
        fusion_state: meta.fusion_state.clone(),
    })
}

/// Counts travel as uint32 on the wire (a JSON number, unlike uint64's string form).
fn u32_sat(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

fn rigid(r: &Rigid) -> pb::Rigid {
    pb::Rigid { rotation_wxyz: r.rotation_wxyz.to_vec(), translation: r.translation.to_vec() }
}

fn reason(r: Reason) -> pb::Reason {
    match r {
        Reason::NoMapCoverage => pb::Reason::NoMapCoverage,
        Reason::NoCandidates => pb::Reason::NoCandidates,
        Reason::TooFewMatches => pb::Reason::TooFewMatches,
        Reason::PoseNotFound => pb::Reason::PoseNotFound,
        Reason::LowConfidence => pb::Reason::LowConfidence,
        Reason::TrackingLimited => pb::Reason::TrackingLimited,
    }
}

fn status(s: Status) -> i32 {
    let s = match s {
        Status::Localized => pb::Status::Localized,
        Status::NotLocalized => pb::Status::NotLocalized,
    };
    s as i32
}

fn geo(g: &GeoPose) -> pb::GeoPose {
    pb::GeoPose { latitude: g.latitude, longitude: g.longitude, altitude: g.altitude, heading_deg: g.heading_deg, pitch_deg: g.pitch_deg, roll_deg: g.roll_deg }
}

fn accuracy(a: &Accuracy) -> pb::Accuracy {
    pb::Accuracy { horizontal_m: a.horizontal_m, vertical_m: a.vertical_m, heading_deg: a.heading_deg }
}

fn fused(f: &FusedPose) -> pb::FusedPose {
    pb::FusedPose {
        status: status(f.status),
        reason: f.reason.map(|x| reason(x) as i32),
        cam_from_world: f.cam_from_world.as_ref().map(rigid),
        world_from_cam: f.world_from_cam.as_ref().map(rigid),
        geo: f.geo.as_ref().map(geo),
        accuracy: f.accuracy.as_ref().map(accuracy),
        map_from_odom: f.map_from_odom.as_ref().map(rigid),
        map_from_odom_covariance: f.map_from_odom_covariance.clone(),
        frames_used: u32_sat(f.frames_used),
        num_inliers: u32_sat(f.num_inliers),
        agreed: f.agreed,
        solve_ms: f.solve_ms,
    }
}

pub fn proto_result(r: &LocalizeResult) -> pb::LocalizeResult {
    pb::LocalizeResult {
        status: status(r.status),
        reason: r.reason.map(|x| reason(x) as i32),
        map: r.map.clone(),
        map_version: r.map_version.clone(),
        map_generation: r.map_generation,
        matcher: r.matcher.clone(),
        cam_from_world: r.cam_from_world.as_ref().map(rigid),
        world_from_cam: r.world_from_cam.as_ref().map(rigid),
        geo: r.geo.as_ref().map(geo),
        accuracy: r.accuracy.as_ref().map(accuracy),
        inliers: Some(pb::InlierStats {
            num_matches: u32_sat(r.inliers.num_matches),
            num_inliers: u32_sat(r.inliers.num_inliers),
            inlier_ratio: r.inliers.inlier_ratio,
            median_reproj_error_px: r.inliers.median_reproj_error_px,
            ransac_trials: u32_sat(r.inliers.ransac_trials),
            gravity_rejected: u32_sat(r.inliers.gravity_rejected),
        }),
        retrieval: Some(pb::RetrievalInfo {
            num_in_radius: u32_sat(r.retrieval.num_in_radius),
            num_gated: u32_sat(r.retrieval.num_gated),
            gate: r.retrieval.gate.clone(),
            fell_back: r.retrieval.fell_back,
            reference_ids: r.retrieval.reference_ids.clone(),
            num_submap_points: u32_sat(r.retrieval.num_submap_points),
            num_pruned_points: u32_sat(r.retrieval.num_pruned_points),
        }),
        timing_ms: r.timing_ms.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        fused: r.fused.as_ref().map(fused),
        fusion_state: r.fusion_state.clone(),
        capture_time: r.capture_time.clone(),
    }
}

fn geo_point(p: &GeoPoint) -> pb::GeoPoint {
    pb::GeoPoint { latitude: p.latitude, longitude: p.longitude, altitude: p.altitude }
}

pub fn proto_map(m: &MapInfo) -> pb::MapInfo {
    pb::MapInfo {
        id: m.id.clone(),
        name: m.name.clone(),
        version: m.version.clone(),
        origin: Some(geo_point(&m.origin)),
        num_images: m.num_images,
        num_points: m.num_points,
        coverage_center: Some(geo_point(&m.coverage_center)),
        coverage_radius_m: m.coverage_radius_m,
    }
}

/// Horizontal accuracy given to a GPS prior taken from the previous frame's pose: a walking
/// user moves ~1.5 m between frames a second apart, well inside it, and the gate's floor
/// (τ_t = 20 m) dominates anyway.
pub const POSE_PRIOR_ACCURACY_M: f64 = 5.0;

/// Per-stream state of `LocalizeStream`: the first frame's map/camera/condition are kept (later
/// frames may repeat them, as clients that fill every message do, but not change them), and a
/// frame without GPS gets the last localized position (else the last GPS seen) as its prior.
#[derive(Debug, Default, Clone)]
pub struct StreamContext {
    frames: u32,
    map: Option<String>,
    camera: Option<CameraMeta>,
    condition: Option<String>,
    last_gps: Option<GpsMeta>,
}

/// A later frame's stream-wide field: absent, or equal to the stream's value.
fn same_as_stream<T: PartialEq + std::fmt::Debug>(field: &str, frame: u32, sent: Option<&T>, stream: Option<&T>) -> Result<(), ApiError> {
    match sent {
        Some(v) if Some(v) != stream => Err(ValidationError::new(
            field,
            format!("{v:?} on frame {frame} of a stream differs from the stream's {}", stream.map_or("(none)".to_string(), |s| format!("{s:?}"))),
            "the value of the stream's first frame, or omit it; open a new stream to change it",
        )
        .into()),
        _ => Ok(()),
    }
}

impl StreamContext {
    /// The metadata to localize this frame with. The stream-wide metadata (map, camera,
    /// condition) is set by the first frame; a later frame may omit it or repeat the same value,
    /// and a different value is refused, so a client cannot believe it changed the camera
    /// mid-stream.
    pub fn frame_metadata(&mut self, mut meta: RequestMetadata) -> Result<RequestMetadata, ApiError> {
        let first = self.frames == 0;
        let frame = self.frames;
        self.frames += 1;
        if first {
            self.map = meta.map.clone();
            self.camera = meta.camera.clone();
            self.condition = meta.condition.clone();
        } else {
            same_as_stream("map", frame, meta.map.as_ref(), self.map.as_ref())?;
            same_as_stream("camera", frame, meta.camera.as_ref(), self.camera.as_ref())?;
            same_as_stream("condition", frame, meta.condition.as_ref(), self.condition.as_ref())?;
            meta.map = self.map.clone();
            meta.camera = self.camera.clone();
            meta.condition = self.condition.clone();
        }
        match &meta.gps {
            Some(g) => self.last_gps = Some(g.clone()),
            None => meta.gps = self.last_gps.clone(),
        }
        Ok(meta)
    }

    /// Feeds a frame's result back: a localized pose becomes the next frame's GPS prior, and
    /// the map it was found in becomes the stream's map.
    pub fn observe(&mut self, r: &LocalizeResult) {
        if r.status != Status::Localized {
            return;
        }
        if let Some(g) = r.geo.filter(|g| g.latitude.is_finite() && g.longitude.is_finite()) {
            self.last_gps = Some(GpsMeta {
                latitude: g.latitude,
                longitude: g.longitude,
                altitude: g.altitude.is_finite().then_some(g.altitude),
                horizontal_accuracy_m: Some(POSE_PRIOR_ACCURACY_M),
                vertical_accuracy_m: Some(POSE_PRIOR_ACCURACY_M),
            });
        }
        if self.map.is_none() && !r.map.is_empty() {
            self.map = Some(r.map.clone());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localizer::{GeoPose, InlierStats, RetrievalInfo};
    use crate::server::error::ErrorKind;

    #[test]
    fn json_body_splits_image_and_metadata() {
        let body = br#"{"image_base64": "aGVsbG8=", "map": "lund", "gps": {"latitude": 55.7, "longitude": 13.19}}"#;
        let (img, meta) = json_body(body, 64 * 1024).unwrap();
        assert_eq!(&img[..], b"hello");
        assert_eq!(meta.map.as_deref(), Some("lund"));
        assert_eq!(meta.gps.unwrap().latitude, 55.7);
        // No padding, URL-safe alphabet.
        let (img, _) = json_body(br#"{"image_base64": "_-8"}"#, 1024).unwrap();
        assert_eq!(&img[..], &[0xff, 0xef]);
    }

    #[test]
    fn json_body_errors_name_the_field() {
        let e = json_body(b"{not json", 1024).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Malformed);
        assert!(e.message.contains("not valid JSON"), "{}", e.message);
        let e = json_body(b"[1,2]", 1024).unwrap_err();
        assert!(e.message.contains("not a JSON object"), "{}", e.message);
        let e = json_body(br#"{"map": "lund"}"#, 1024).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("image_base64"));
        let e = json_body(br#"{"image_base64": "!!!"}"#, 1024).unwrap_err();
        assert!(e.message.contains("not base64"), "{}", e.message);
        let e = json_body(br#"{"image_base64": "aGVsbG8=", "gps": {"latitude": "abc", "longitude": 1}}"#, 1024).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Malformed);
        assert_eq!(e.field.as_deref(), Some("gps.latitude"), "{}", e.message);
        let e = json_body(br#"{"image_base64": "aGVsbG8=", "gps": {"latitude": "NaN", "longitude": 1}}"#, 1024).unwrap_err();
        assert!(e.message.contains("NaN"), "{}", e.message);
        let big = format!(r#"{{"image_base64": "aGVsbG8=", "condition": "{}"}}"#, "x".repeat(2000));
        let e = json_body(big.as_bytes(), 1024).unwrap_err();
        assert_eq!(e.kind, ErrorKind::PayloadTooLarge);
    }

    #[test]
    fn proto_camera_enum() {
        let mut req = pb::LocalizeRequest {
            camera: Some(pb::Camera { model: pb::CameraModel::SimpleRadial as i32, width: 1024, height: 768, params: vec![1.0; 4] }),
            ..Default::default()
        };
        let (_, meta) = proto_request(req.clone()).unwrap();
        assert_eq!(meta.camera.unwrap().model, "SIMPLE_RADIAL");
        req.camera.as_mut().unwrap().model = 42;
        let e = proto_request(req.clone()).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Validation);
        assert!(e.message.contains("unknown enum value 42") && e.message.contains("OPENCV (5)"), "{}", e.message);
        req.camera.as_mut().unwrap().model = 0;
        assert!(proto_request(req).unwrap_err().message.contains("UNSPECIFIED"));
        // Every library model has a proto value of the same name.
        for m in CameraModel::ALL {
            assert!(pb::CameraModel::from_str_name(m.name()).is_some(), "{}", m.name());
        }
    }

    #[test]
    fn proto_round_trip_keeps_the_metadata() {
        let meta = RequestMetadata {
            map: Some("lund".into()),
            camera: Some(CameraMeta { model: "OPENCV".into(), width: 1024, height: 768, params: vec![1.0; 8] }),
            gps: Some(GpsMeta { latitude: 55.0, longitude: 13.0, altitude: Some(3.0), horizontal_accuracy_m: Some(4.0), vertical_accuracy_m: None }),
            heading: Some(HeadingMeta { degrees: 12.0, accuracy_deg: None }),
            gravity: Some(GravityMeta { x: 0.0, y: 1.0, z: 0.0, accuracy_deg: Some(0.5) }),
            capture_time: Some("2026-12-13T10:00:00Z".into()),
            condition: Some("night".into()),
            matcher: Some("lighterglue".into()),
            query_long_side: Some(1024),
            odometry: None,
            fusion_state: None,
        };
        let req = metadata_to_proto(Bytes::from_static(b"img"), &meta).unwrap();
        let (img, back) = proto_request(req).unwrap();
        assert_eq!(&img[..], b"img");
        assert_eq!(back, meta);
    }

    fn localized_at(lat: f64, lon: f64) -> LocalizeResult {
        LocalizeResult {
            status: Status::Localized,
            reason: None,
            map: "lund".into(),
            map_version: "v".into(),
            map_generation: 0,
            matcher: "direct".into(),
            cam_from_world: None,
            world_from_cam: None,
            geo: Some(GeoPose { latitude: lat, longitude: lon, altitude: 40.0, heading_deg: 0.0, pitch_deg: 0.0, roll_deg: 0.0 }),
            accuracy: None,
            inliers: InlierStats::default(),
            retrieval: RetrievalInfo::default(),
            timing_ms: Default::default(),
            capture_time: None,
            candidate: None,
            fused: None,
            fusion_state: None,
        }
    }

    #[test]
    fn stream_keeps_first_frame_metadata_and_reuses_the_pose() {
        let mut ctx = StreamContext::default();
        let first = RequestMetadata {
            map: Some("lund".into()),
            condition: Some("night".into()),
            gps: Some(GpsMeta { latitude: 55.0, longitude: 13.0, altitude: None, horizontal_accuracy_m: Some(30.0), vertical_accuracy_m: None }),
            ..Default::default()
        };
        let m0 = ctx.frame_metadata(first).unwrap();
        assert_eq!(m0.gps.as_ref().unwrap().horizontal_accuracy_m, Some(30.0));
        ctx.observe(&localized_at(55.1, 13.1));
        let m1 = ctx.frame_metadata(RequestMetadata::default()).unwrap();
        assert_eq!(m1.map.as_deref(), Some("lund"));
        assert_eq!(m1.condition.as_deref(), Some("night"));
        let g = m1.gps.unwrap();
        assert_eq!((g.latitude, g.longitude, g.horizontal_accuracy_m), (55.1, 13.1, Some(POSE_PRIOR_ACCURACY_M)));
        // A frame's own GPS wins over the pose prior.
        let own = GpsMeta { latitude: 56.0, longitude: 14.0, altitude: None, horizontal_accuracy_m: None, vertical_accuracy_m: None };
        let m2 = ctx.frame_metadata(RequestMetadata { gps: Some(own.clone()), ..Default::default() }).unwrap();
        assert_eq!(m2.gps, Some(own));
        // The stream's own values may be repeated on every frame; a different one is refused.
        let again = RequestMetadata { map: Some("lund".into()), condition: Some("night".into()), ..Default::default() };
        assert_eq!(ctx.frame_metadata(again).unwrap().map.as_deref(), Some("lund"));
        let e = ctx.frame_metadata(RequestMetadata { map: Some("other".into()), ..Default::default() }).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Validation);
        assert!(e.message.contains("\"other\" on frame 4 of a stream differs from the stream's \"lund\""), "{}", e.message);
        let e = ctx.frame_metadata(RequestMetadata { condition: Some("day".into()), ..Default::default() }).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("condition"));
    }

    #[test]
    fn not_localized_results_do_not_move_the_prior() {
        let mut ctx = StreamContext::default();
        ctx.frame_metadata(RequestMetadata::default()).unwrap();
        let mut r = localized_at(1.0, 2.0);
        r.status = Status::NotLocalized;
        ctx.observe(&r);
        assert!(ctx.frame_metadata(RequestMetadata::default()).unwrap().gps.is_none());
    }
}
