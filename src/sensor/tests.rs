use nalgebra::{Rotation3, Unit, Vector3};
use proptest::prelude::*;

use super::prior::*;
use super::*;
use crate::geodesy::{EnuFrame, Geodetic};

const EXAMPLE: &str = r#"{
  "map": "lund",
  "camera":  {"model": "SIMPLE_RADIAL", "width": 1024, "height": 768, "params": [740.1, 512, 384, -0.0127]},
  "gps":     {"latitude": 55.6982, "longitude": 13.1954, "altitude": 37.0,
              "horizontal_accuracy_m": 10.0, "vertical_accuracy_m": 15.0},
  "heading": {"degrees": 312.5, "accuracy_deg": 10.0},
  "gravity": {"x": 0.01, "y": 0.99, "z": -0.07, "accuracy_deg": 0.5},
  "capture_time": "2026-12-13T10:00:00Z"
}"#;

/// Parse errors and validation errors, as a caller that takes raw JSON sees them.
#[derive(Debug, PartialEq)]
enum MetadataError {
    Parse(MetadataParseError),
    Invalid(ValidationError),
}

fn parse_and_validate(bytes: &[u8], max_bytes: usize) -> Result<ValidatedRequest, MetadataError> {
    let meta = RequestMetadata::from_json_bytes(bytes, max_bytes).map_err(MetadataError::Parse)?;
    validate(&meta).map_err(MetadataError::Invalid)
}

fn parse(s: &str) -> Result<ValidatedRequest, MetadataError> {
    parse_and_validate(s.as_bytes(), DEFAULT_MAX_METADATA_BYTES)
}

fn invalid_field(s: &str) -> (String, String) {
    match parse(s) {
        Err(MetadataError::Invalid(e)) => (e.field, e.allowed),
        Err(MetadataError::Parse(MetadataParseError::Field { path, message })) => (path, message),
        other => panic!("expected a field error for {s}, got {other:?}"),
    }
}

#[test]
fn issue_example_parses_and_validates() {
    let r = parse(EXAMPLE).unwrap();
    assert_eq!(r.map.as_deref(), Some("lund"));
    let c = r.camera.as_ref().unwrap();
    assert_eq!((c.width, c.height, c.params.len()), (1024, 768, 4));
    let g = r.gravity.unwrap();
    assert!((g.down.norm() - 1.0).abs() < 1e-12 && g.down.y > 0.99);
    assert_eq!(r.heading.unwrap().degrees, 312.5);
    assert!(r.gps.unwrap().altitude_known);
}

#[test]
fn empty_metadata_is_valid() {
    let r = parse("{}").unwrap();
    assert_eq!(r, ValidatedRequest::default());
    let frame = EnuFrame::new(Geodetic::new(55.7, 13.2, 37.0).unwrap());
    let p = SensorPrior::from_request(&r, &frame, &PriorConfig::default());
    assert!(p.position_enu.is_none() && p.radius_m.is_none() && p.axis_gate_deg.is_none() && p.rotation.is_none());
    assert!(p.within_radius([1e6, 1e6], 1.0) && p.axis_gate_accepts(&Vector3::x(), 1.0));
    assert!(p.gravity_accepts(&Rotation3::identity()));
}

#[test]
fn bad_inputs_name_field_and_range() {
    let cases: &[(&str, &str, &str)] = &[
        (r#"{"gps":{"latitude":91,"longitude":0}}"#, "gps.latitude", "[-90, 90]"),
        (r#"{"gps":{"latitude":-90.5,"longitude":0}}"#, "gps.latitude", "[-90, 90]"),
        (r#"{"gps":{"latitude":0,"longitude":180.1}}"#, "gps.longitude", "[-180, 180]"),
        (r#"{"gps":{"latitude":0,"longitude":0,"horizontal_accuracy_m":0}}"#, "gps.horizontal_accuracy_m", "> 0"),
        (r#"{"gps":{"latitude":0,"longitude":0,"vertical_accuracy_m":-3}}"#, "gps.vertical_accuracy_m", "> 0"),
        (r#"{"heading":{"degrees":10,"accuracy_deg":0}}"#, "heading.accuracy_deg", "> 0"),
        (r#"{"heading":{"degrees":400}}"#, "heading.degrees", "[-360, 360]"),
        // Found by fuzzing: a huge finite σ made the retrieval radius 3σ infinite.
        (r#"{"gps":{"latitude":0,"longitude":0,"horizontal_accuracy_m":1e308}}"#, "gps.horizontal_accuracy_m", "<= 1000000"),
        (r#"{"gps":{"latitude":0,"longitude":0,"vertical_accuracy_m":2e6}}"#, "gps.vertical_accuracy_m", "<= 1000000"),
        (r#"{"heading":{"degrees":10,"accuracy_deg":1e300}}"#, "heading.accuracy_deg", "<= 360"),
        (r#"{"gravity":{"x":0,"y":1,"z":0,"accuracy_deg":361}}"#, "gravity.accuracy_deg", "<= 360"),
        (r#"{"gravity":{"x":0,"y":0,"z":0}}"#, "gravity", "non-zero"),
        (r#"{"gravity":{"x":0,"y":1,"z":0,"accuracy_deg":-1}}"#, "gravity.accuracy_deg", "> 0"),
        (r#"{"camera":{"model":"PINHOLE","width":640,"height":480,"params":[500,320,240]}}"#, "camera.params", "exactly 4"),
        (r#"{"camera":{"model":"OPENCV","width":640,"height":480,"params":[500,500,320,240]}}"#, "camera.params", "exactly 8"),
        (r#"{"camera":{"model":"FISHEYE","width":640,"height":480,"params":[500,320,240]}}"#, "camera.model", "SIMPLE_PINHOLE, PINHOLE"),
        (r#"{"camera":{"model":"PINHOLE","width":0,"height":480,"params":[500,500,320,240]}}"#, "camera.width", "[1, 65535]"),
        (r#"{"camera":{"model":"PINHOLE","width":640,"height":-480,"params":[500,500,320,240]}}"#, "camera.height", "[1, 65535]"),
        (r#"{"camera":{"model":"SIMPLE_PINHOLE","width":640,"height":480,"params":[-5,320,240]}}"#, "camera.params[0]", "> 0"),
        (r#"{"capture_time":"yesterday"}"#, "capture_time", "RFC"),
        (r#"{"capture_time":"2026-02-30T10:00:00Z"}"#, "capture_time", "RFC"),
        (r#"{"map":""}"#, "map", "map id"),
    ];
    for (json, field, allowed) in cases {
        let (f, a) = invalid_field(json);
        assert_eq!(&f, field, "{json}");
        assert!(a.contains(allowed), "{json}: allowed text {a:?} lacks {allowed:?}");
    }
}

#[test]
fn nan_strings_and_wrong_types_name_the_path() {
    for (json, path) in [
        (r#"{"gps":{"latitude":"NaN","longitude":0}}"#, "gps.latitude"),
        (r#"{"gravity":{"x":0,"y":"Infinity","z":0}}"#, "gravity.y"),
        (r#"{"camera":{"model":"PINHOLE","width":640,"height":480,"params":[500,"nan",320,240]}}"#, "camera.params[1]"),
    ] {
        match parse(json) {
            Err(MetadataError::Parse(MetadataParseError::Field { path: p, message })) => {
                assert_eq!(p, path);
                assert!(message.contains("NaN and infinities are not allowed"), "{message}");
            }
            other => panic!("{json}: {other:?}"),
        }
    }
    let (p, m) = invalid_field(r#"{"camera":{"model":"PINHOLE","width":"wide","height":480,"params":[]}}"#);
    assert_eq!(p, "camera.width");
    assert!(m.contains("invalid type"), "{m}");
    let (p, _) = invalid_field(r#"{"gps":{"latitude":1,"longitude":2,"speed":3}}"#);
    assert_eq!(p, "gps.speed");
    let (p, m) = invalid_field(r#"{"map":"lund","gsp":{}}"#);
    assert_eq!(p, "gsp");
    assert!(m.contains("allowed: map, camera"), "{m}");
    // Wrappers can flatten the schema (the top level itself accepts extra keys).
    #[derive(serde::Deserialize)]
    struct Line {
        image: String,
        #[serde(flatten)]
        meta: RequestMetadata,
    }
    let l: Line = serde_json::from_str(r#"{"image":"q1.jpg","map":"lund","gps":{"latitude":1,"longitude":2}}"#).unwrap();
    assert_eq!((l.image.as_str(), l.meta.map.as_deref()), ("q1.jpg", Some("lund")));
    // 1e400 overflows f64: serde_json refuses it rather than producing infinity.
    assert!(parse(r#"{"gps":{"latitude":1e400,"longitude":0}}"#).is_err());
}

#[test]
fn syntax_and_size_errors() {
    assert!(matches!(parse("{\"map\": "), Err(MetadataError::Parse(MetadataParseError::Syntax(_)))));
    assert!(matches!(parse("[1,2]"), Err(MetadataError::Parse(_))));
    // An array would otherwise be read positionally as the struct's fields.
    match parse(r#"  ["lund"]"#) {
        Err(MetadataError::Parse(MetadataParseError::Syntax(m))) => assert!(m.contains("JSON object"), "{m}"),
        other => panic!("an array was accepted as metadata: {other:?}"),
    }
    let big = format!("{{\"map\":\"{}\"}}", "a".repeat(100));
    assert!(matches!(
        parse_and_validate(big.as_bytes(), 50),
        Err(MetadataError::Parse(MetadataParseError::TooLarge { size: _, limit: 50 }))
    ));
}

#[test]
fn heading_wraps() {
    let r = parse(r#"{"heading":{"degrees":-90}}"#).unwrap();
    assert_eq!(r.heading.unwrap().degrees, 270.0);
    let r = parse(r#"{"heading":{"degrees":360}}"#).unwrap();
    assert_eq!(r.heading.unwrap().degrees, 0.0);
    let r = parse(r#"{"heading":{"degrees":-1e-20}}"#).unwrap();
    assert!((0.0..360.0).contains(&r.heading.unwrap().degrees));
}

#[test]
fn rfc3339_accepts_offsets_and_fractions() {
    for t in ["2026-12-13T10:00:00Z", "2026-12-13T11:00:00.123+01:00", "2024-02-29T23:59:60-05:30"] {
        validate::check_rfc3339(t).unwrap();
    }
    for t in ["2026-12-13 10:00:00", "2026-13-01T00:00:00Z", "2026-12-13T10:00:00", "2026-12-13T10:00:00+1:00", "2025-02-29T00:00:00Z"] {
        assert!(validate::check_rfc3339(t).is_err(), "{t}");
    }
}

#[test]
fn camera_size_allows_rotation_only() {
    let r = parse(EXAMPLE).unwrap();
    let c = r.camera.unwrap();
    assert_eq!(check_camera_size(&c, 1024, 768), Ok(false));
    assert_eq!(check_camera_size(&c, 768, 1024), Ok(true));
    let e = check_camera_size(&c, 1024, 576).unwrap_err();
    assert_eq!(e.field, "camera.width/camera.height");
    assert!(e.allowed.contains("1024x576") && e.allowed.contains("576x1024"), "{}", e.allowed);
}

#[test]
fn gates_from_accuracies() {
    let cfg = PriorConfig::default();
    assert_eq!(cfg.radius_m(None), 20.0);
    assert_eq!(cfg.radius_m(Some(5.0)), 20.0);
    assert_eq!(cfg.radius_m(Some(10.0)), 20.0);
    assert_eq!(cfg.radius_m(Some(15.0)), 30.0);
    assert_eq!(cfg.coverage_radius_m(Some(10.0)), 30.0);
    assert_eq!(cfg.coverage_radius_m(None), 20.0);
    assert_eq!(cfg.axis_gate_deg(Some(10.0)), 60.0);
    assert_eq!(cfg.axis_gate_deg(Some(25.0)), 75.0);
    assert_eq!(cfg.axis_gate_deg(Some(90.0)), 180.0);
    assert_eq!(cfg.gravity_gate_deg(Some(0.5)), 2.0);
    assert_eq!(cfg.gravity_gate_deg(Some(1.0)), 3.0);

    let frame = EnuFrame::new(Geodetic::new(55.6982, 13.1954, 37.0).unwrap());
    let r = parse(EXAMPLE).unwrap();
    let p = SensorPrior::from_request(&r, &frame, &cfg);
    assert_eq!(p.radius_m, Some(20.0));
    assert_eq!(p.axis_gate_deg, Some(60.0));
    assert_eq!(p.gravity_gate_deg, Some(2.0));
    assert!(p.position_enu.unwrap().norm() < 1e-6);
    // Hand-made layout: points 15 m and 25 m north of the GPS position.
    assert!(p.within_radius([0.0, 15.0], 1.0));
    assert!(!p.within_radius([0.0, 25.0], 1.0));
    assert!(p.within_radius([0.0, 25.0], 2.0));
    // Reference axes: along the query heading passes; 90° away fails; passes when widened 2×.
    let az = |deg: f64| Vector3::new(deg.to_radians().sin(), deg.to_radians().cos(), 0.0);
    assert!(p.axis_gate_accepts(&az(312.5 + 30.0), 1.0));
    assert!(!p.axis_gate_accepts(&az(312.5 - 90.0), 1.0));
    assert!(p.axis_gate_accepts(&az(312.5 - 90.0), 2.0));
    // Heading only (no gravity): azimuth comparison with wrap-around.
    let h = parse(r#"{"heading":{"degrees":350}}"#).unwrap();
    let ph = SensorPrior::from_request(&h, &frame, &cfg);
    assert!(ph.rotation.is_none() && ph.heading_deg == Some(350.0));
    assert!(ph.axis_gate_accepts(&az(40.0), 1.0));
    assert!(!ph.axis_gate_accepts(&az(60.0), 1.0));
    // Gravity gate on pose hypotheses.
    let rot = p.rotation.unwrap();
    assert!(p.gravity_accepts(&rot));
    let tilted = Rotation3::from_axis_angle(&Vector3::x_axis(), 3f64.to_radians()) * rot;
    assert!(!p.gravity_accepts(&tilted));
}

#[test]
fn gps_moves_to_enu_and_missing_altitude_is_flagged() {
    let frame = EnuFrame::new(Geodetic::new(55.7, 13.2, 37.0).unwrap());
    let r = parse(r#"{"gps":{"latitude":55.7009,"longitude":13.2}}"#).unwrap();
    let p = SensorPrior::from_request(&r, &frame, &PriorConfig::default());
    let e = p.position_enu.unwrap();
    assert!(!p.altitude_known && e.z == 0.0);
    assert!((e.y - 100.2).abs() < 0.5 && e.x.abs() < 1e-6, "{e}");
    assert_eq!(p.radius_m, Some(20.0));
}

#[test]
fn level_camera_rotation_prior() {
    // Level camera looking north: camera z = north (+y), x = east, y = down.
    let down = Unit::new_normalize(Vector3::new(0.0, 1.0, 0.0));
    let r = rotation_from_heading_gravity(0.0, &down).unwrap();
    assert!((r * Vector3::y() - Vector3::z()).norm() < 1e-12, "north → camera z");
    assert!((r * Vector3::x() - Vector3::x()).norm() < 1e-12, "east → camera x");
    assert!((r * Vector3::z() - -Vector3::y()).norm() < 1e-12, "up → camera -y");
    // Looking east.
    let r = rotation_from_heading_gravity(90.0, &down).unwrap();
    assert!((r.inverse() * Vector3::z() - Vector3::x()).norm() < 1e-12);
    let o = orientation_from_rotation(&r);
    assert!((o.heading_deg - 90.0).abs() < 1e-9 && o.pitch_deg.abs() < 1e-9 && o.roll_deg.abs() < 1e-9, "{o:?}");
    // Straight down: no heading.
    assert!(rotation_from_heading_gravity(0.0, &Unit::new_normalize(Vector3::z())).is_none());
}

proptest! {
    #[test]
    fn prior_round_trip(heading in 0.0f64..360.0, pitch in -85.0f64..85.0, roll in -179.9f64..179.9) {
        let g = gravity_from_pitch_roll(pitch, roll);
        let r = rotation_from_heading_gravity(heading, &g).unwrap();
        // A proper rotation.
        prop_assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);
        prop_assert!((r.matrix() * r.matrix().transpose() - nalgebra::Matrix3::identity()).norm() < 1e-9);
        // R·(0,0,-1) = gravity.
        prop_assert!((gravity_from_rotation(&r).into_inner() - g.into_inner()).norm() < 1e-9);
        let h = heading_from_rotation(&r).unwrap();
        let dh = (h - heading).rem_euclid(360.0);
        prop_assert!(dh.min(360.0 - dh) < 1e-7, "heading {} → {}", heading, h);
        let o = orientation_from_rotation(&r);
        prop_assert!((o.pitch_deg - pitch).abs() < 1e-7);
        prop_assert!((o.roll_deg - roll).abs() < 1e-7);
    }

    #[test]
    fn rotation_to_prior_round_trip(ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in -1.0f64..1.0, angle in 0.0f64..3.1) {
        let axis = Vector3::new(ax, ay, az);
        prop_assume!(axis.norm() > 1e-3);
        let r = Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle);
        let g = gravity_from_rotation(&r);
        prop_assume!(g.z.abs() < 0.99);
        let h = heading_from_rotation(&r).unwrap();
        let back = rotation_from_heading_gravity(h, &g).unwrap();
        prop_assert!((back.matrix() - r.matrix()).norm() < 1e-9);
    }
}

#[test]
fn huge_finite_gravity_keeps_its_direction() {
    // |v| of these components overflows f64; the direction is still well defined.
    let r = parse(r#"{"gravity":{"x":0,"y":1e300,"z":-1e300}}"#).unwrap();
    let d = r.gravity.unwrap().down;
    let h = std::f64::consts::FRAC_1_SQRT_2;
    assert!(d.x.abs() < 1e-15 && (d.y - h).abs() < 1e-12 && (d.z + h).abs() < 1e-12, "{d:?}");
}
