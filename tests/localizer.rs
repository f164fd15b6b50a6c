//! End to end on the real demo map, the real XFeat model and the held-out lund frames.

use std::sync::OnceLock;

use sensloc::eval::ablate::Ablation;
use sensloc::eval::demo::{run_queries, DemoRow};
use sensloc::eval::{pose_error, read_queries};
use sensloc::localizer::{DecisionConfig, LocalizeError, LocalizeResult, Localizer, LocalizerConfig, QueryOptions, Reason, Status};
use sensloc::sensor::{RequestMetadata, DEFAULT_MAX_METADATA_BYTES};

const MAP: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/lund");
const QUERIES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/lund/queries/queries.jsonl");

fn localizer() -> &'static Localizer {
    static L: OnceLock<Localizer> = OnceLock::new();
    L.get_or_init(|| Localizer::from_maps_dir(MAP.as_ref(), LocalizerConfig::default()).expect("demo map loads"))
}

fn run(drop: &[&str]) -> Vec<DemoRow> {
    let (queries, bad) = read_queries(QUERIES.as_ref()).unwrap();
    assert!(bad.is_empty(), "{bad:?}");
    assert_eq!(queries.len(), 5);
    let ablation = Ablation { drop: drop.iter().map(|s| s.to_string()).collect(), ..Default::default() };
    run_queries(localizer(), &queries, &ablation).unwrap()
}

/// Every row LOCALIZED within `max_t_m` and 2° of the truth, and meeting the decision rule.
fn assert_all_within(rows: &[DemoRow], max_t_m: f64, what: &str) {
    let d = DecisionConfig::default();
    for r in rows {
        let (t, rot) = r.errors.unwrap_or((f64::INFINITY, f64::INFINITY));
        assert!(r.status == Status::Localized && t <= max_t_m && rot <= 2.0, "{what}: {} → {:?} {} t={t:.3} m r={rot:.2}°", r.id, r.status, r.reason);
        assert!(
            r.inliers >= d.min_inliers && r.inliers as f64 >= d.min_inlier_ratio * r.matches as f64,
            "{what}: {} LOCALIZED with {} inliers of {} matches (rule: ≥ {} and ≥ {} of the matches)",
            r.id,
            r.inliers,
            r.matches,
            d.min_inliers,
            d.min_inlier_ratio
        );
    }
}

/// What LOCALIZED promises (`localizer::decision::judge` with the default thresholds): at least
/// `min_inliers` RANSAC inliers and `min_inlier_ratio` of the matches, a predicted accuracy within
/// every limit, and a pose.
fn assert_meets_decision_rule(r: &LocalizeResult, what: &str) {
    let d = DecisionConfig::default();
    let s = &r.inliers;
    assert!(s.num_inliers >= d.min_inliers, "{what}: LOCALIZED with {} inliers, under the minimum {}", s.num_inliers, d.min_inliers);
    assert!(
        s.num_inliers <= s.num_matches && s.num_inliers as f64 >= d.min_inlier_ratio * s.num_matches as f64,
        "{what}: LOCALIZED with {} inliers of {} matches, under the minimum ratio {}",
        s.num_inliers,
        s.num_matches,
        d.min_inlier_ratio
    );
    let a = r.accuracy.unwrap_or_else(|| panic!("{what}: LOCALIZED without a predicted accuracy"));
    assert!(
        a.horizontal_m <= d.max_horizontal_m && a.vertical_m <= d.max_vertical_m && a.heading_deg <= d.max_heading_deg,
        "{what}: LOCALIZED with predicted accuracy {a:?}, outside the limits {} m / {} m / {}°",
        d.max_horizontal_m,
        d.max_vertical_m,
        d.max_heading_deg
    );
    assert!(r.cam_from_world.is_some() && r.world_from_cam.is_some() && r.geo.is_some(), "{what}: LOCALIZED without a pose");
}

#[test]
fn demo_queries_with_all_sensors() {
    assert_all_within(&run(&[]), 0.5, "all sensors");
}

#[test]
fn demo_queries_without_gravity() {
    // Plain P3P: 0.45 m at worst with the int8 VNNI product, 0.61 m (query 21) with the f32
    // product of CPUs without AVX512_VNNI (docs/results.md).
    assert_all_within(&run(&["gravity"]), 1.0, "no gravity");
}

#[test]
fn demo_queries_without_gps() {
    assert_all_within(&run(&["gps"]), 0.5, "no GPS");
}

/// Search by projection polishes every demo pose (it moves, and stays within 0.5 m and 2° of the
/// truth) without touching the decision: the inlier figures are the first pass's.
#[test]
fn search_by_projection_polishes_the_pose_and_leaves_the_decision_alone() {
    let (queries, _) = read_queries(QUERIES.as_ref()).unwrap();
    let cfg = |enabled| LocalizerConfig { guided: sensloc::matching::guided::GuidedConfig { enabled, ..Default::default() }, ..Default::default() };
    let first_only = Localizer::from_maps_dir(MAP.as_ref(), cfg(false)).unwrap();
    let polished = Localizer::from_maps_dir(MAP.as_ref(), cfg(true)).unwrap();
    let pose = |r: &LocalizeResult| {
        let p = r.cam_from_world.clone().expect("a LOCALIZED pose");
        sensloc::pose::CamFromWorld::from_wxyz(p.rotation_wxyz, p.translation).unwrap()
    };
    for (i, q) in queries.iter().enumerate() {
        let (jpeg, meta) = query(i);
        let a = first_only.localize(&jpeg, &meta).unwrap();
        let b = polished.localize(&jpeg, &meta).unwrap();
        assert_eq!((a.status, b.status), (Status::Localized, Status::Localized), "{}", q.record.id);
        assert_eq!(a.inliers, b.inliers, "{}: the decision's figures changed", q.record.id);
        assert!(b.timing_ms.contains_key("guided") && !a.timing_ms.contains_key("guided"));
        let moved = (pose(&a).centre() - pose(&b).centre()).norm();
        let (t, rot) = pose_error(&pose(&b), &q.gt.expect("demo queries have ground truth"));
        eprintln!("{}: polished {t:.3} m, {rot:.2}°, moved {moved:.3} m", q.record.id);
        assert!(moved > 1e-6, "{}: the polish did not move the pose", q.record.id);
        assert!(t <= 0.5 && rot <= 2.0, "{}: polished {t:.3} m / {rot:.2}° from the truth", q.record.id);
    }
}

/// A query whose sub-map was packed before (the same references) reuses it and is answered
/// exactly as a localizer without the cache answers it.
#[test]
fn a_cached_sub_map_gives_the_answer_a_fresh_one_gives() {
    let uncached = Localizer::from_maps_dir(MAP.as_ref(), LocalizerConfig { submap_cache: 0, ..Default::default() }).unwrap();
    let cached = Localizer::from_maps_dir(MAP.as_ref(), LocalizerConfig::default()).unwrap();
    let answer = |r: &LocalizeResult| (r.status, r.cam_from_world.map(|p| (p.rotation_wxyz, p.translation)), r.inliers);
    for i in 0..2 {
        let (jpeg, meta) = query(i);
        let fresh = answer(&uncached.localize(&jpeg, &meta).unwrap());
        let first = answer(&cached.localize(&jpeg, &meta).unwrap());
        let held = cached.cached_submaps();
        let hit = answer(&cached.localize(&jpeg, &meta).unwrap());
        assert_eq!(cached.cached_submaps(), held, "query {i}: the second answer packed a new sub-map");
        assert_eq!(first, fresh, "query {i}: cached localizer, first answer");
        assert_eq!(hit, fresh, "query {i}: answer from the cached sub-map");
    }
    assert!(cached.cached_submaps() >= 1);
    assert_eq!(uncached.cached_submaps(), 0);
}

/// Every LOCALIZED answer meets the decision rule and is within the rule's accuracy limits of
/// the truth, also when a tighter RANSAC threshold and a stricter matching threshold push the
/// inliers down to the rule's limits (on the demo queries these settings give, among others,
/// 37 inliers of 50 matches and 41 of 142, both refused, next to 42 of 111 and 47 of 50,
/// accepted). A refused answer carries no pose.
#[test]
fn every_localized_result_meets_the_decision_rule() {
    let (queries, _) = read_queries(QUERIES.as_ref()).unwrap();
    let mut refused_poses = 0;
    for q in &queries {
        let img = std::fs::read(&q.image_path).unwrap();
        for (threshold, theta) in [(None, None), (Some(3.0), None), (None, Some(0.05)), (Some(3.0), Some(0.05))] {
            let what = format!("{} (RANSAC threshold {threshold:?} px, θ {theta:?})", q.record.id);
            let opts = QueryOptions { reproj_threshold_px: threshold, theta, ..Default::default() };
            let r = localizer().localize_with(&img, &q.record.request, &opts).unwrap();
            let s = &r.inliers;
            eprintln!("{what}: {:?} {:?}, {} / {} inliers, accuracy {:?}", r.status, r.reason, s.num_inliers, s.num_matches, r.accuracy);
            if r.status == Status::Localized {
                assert_meets_decision_rule(&r, &what);
                let p = r.cam_from_world.unwrap();
                let est = sensloc::pose::CamFromWorld::from_wxyz(p.rotation_wxyz, p.translation).unwrap();
                let (t, rot) = pose_error(&est, &q.gt.expect("demo queries have ground truth"));
                // Measured: at most 0.43 m and 0.9° at these settings.
                let d = DecisionConfig::default();
                assert!(t <= d.max_horizontal_m && rot <= d.max_heading_deg, "{what}: LOCALIZED {t:.3} m / {rot:.2}° from the truth");
            } else {
                assert!(r.cam_from_world.is_none() && r.world_from_cam.is_none() && r.geo.is_none(), "{what}: refused ({:?}) but a pose was returned", r.reason);
                // A pose that RANSAC found (it has a predicted accuracy) and the rule refused.
                refused_poses += usize::from(r.accuracy.is_some());
            }
        }
    }
    assert!(refused_poses > 0, "no pose was refused: these settings no longer reach the decision rule's limits");
}

fn query(i: usize) -> (Vec<u8>, RequestMetadata) {
    let (queries, _) = read_queries(QUERIES.as_ref()).unwrap();
    let q = &queries[i];
    (std::fs::read(&q.image_path).unwrap(), q.record.request.clone())
}

#[test]
fn far_gps_is_not_localized() {
    let (img, mut meta) = query(0);
    // ~5 km north of the map.
    meta.gps.as_mut().unwrap().latitude += 5000.0 / 111_320.0;
    let r = localizer().localize(&img, &meta).unwrap();
    assert_eq!((r.status, r.reason), (Status::NotLocalized, Some(Reason::NoMapCoverage)));
    assert!(r.cam_from_world.is_none() && r.geo.is_none());
}

#[test]
fn localized_result_carries_geo_accuracy_and_stats() {
    let (img, meta) = query(1);
    let r = localizer().localize(&img, &meta).unwrap();
    assert_eq!(r.status, Status::Localized);
    let geo = r.geo.unwrap();
    assert!((geo.latitude - 55.6985).abs() < 0.001 && (geo.longitude - 13.195).abs() < 0.001, "{geo:?}");
    let acc = r.accuracy.unwrap();
    assert!(acc.horizontal_m > 0.0 && acc.horizontal_m < 0.5, "{acc:?}");
    assert_meets_decision_rule(&r, "query 1");
    assert!(r.retrieval.num_gated >= 1 && !r.retrieval.reference_ids.is_empty());
    for stage in ["decode", "inference", "retrieval", "matching", "pose", "total"] {
        assert!(r.timing_ms.contains_key(stage), "missing stage {stage}");
    }
    // world_from_cam is the inverse of cam_from_world.
    let c = r.world_from_cam.unwrap().translation;
    let p = sensloc::pose::CamFromWorld::from_wxyz(r.cam_from_world.unwrap().rotation_wxyz, r.cam_from_world.unwrap().translation).unwrap();
    assert!((p.centre() - nalgebra::Vector3::from(c)).norm() < 1e-9);
}

/// Patches the first query's metadata JSON, then expects a validation error naming `field`.
fn expect_invalid(patch: serde_json::Value, field: &str) {
    let (img, meta) = query(0);
    let mut json = serde_json::to_value(&meta).unwrap();
    merge(&mut json, patch);
    let bytes = serde_json::to_vec(&json).unwrap();
    let err = match RequestMetadata::from_json_bytes(&bytes, DEFAULT_MAX_METADATA_BYTES) {
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains(field), "parse error for {field} should name it: {msg}");
            return;
        }
        Ok(m) => localizer().localize(&img, &m).unwrap_err(),
    };
    match &err {
        LocalizeError::Validation { field: f, allowed, .. } => {
            assert!(f.contains(field), "expected field {field}, got {err}");
            assert!(!allowed.is_empty());
        }
        other => panic!("expected a validation error for {field}, got {other}"),
    }
}

fn merge(a: &mut serde_json::Value, b: serde_json::Value) {
    match (a, b) {
        (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
            for (k, v) in b {
                merge(a.entry(k).or_insert(serde_json::Value::Null), v);
            }
        }
        (a, b) => *a = b,
    }
}

#[test]
fn bad_metadata_is_refused_with_the_field_named() {
    use serde_json::json;
    expect_invalid(json!({"gps": {"latitude": 91.0}}), "latitude");
    expect_invalid(json!({"gps": {"longitude": "NaN"}}), "longitude");
    expect_invalid(json!({"gravity": {"x": 0.0, "y": 0.0, "z": 0.0}}), "gravity");
    expect_invalid(json!({"gps": {"horizontal_accuracy_m": 0.0}}), "horizontal_accuracy_m");
    expect_invalid(json!({"heading": {"accuracy_deg": -1.0}}), "accuracy_deg");
    expect_invalid(json!({"camera": {"params": [740.0, 512.0]}}), "camera");
    expect_invalid(json!({"camera": {"model": "FISHEYE"}}), "camera");
    expect_invalid(json!({"camera": {"width": 1000, "height": 700}}), "camera.width");
}

#[test]
fn unknown_map_lists_the_loaded_ones() {
    let (img, mut meta) = query(0);
    meta.map = Some("atlantis".into());
    match localizer().localize(&img, &meta) {
        Err(LocalizeError::UnknownMap { id, available }) => assert_eq!((id.as_str(), available.as_str()), ("atlantis", "lund")),
        other => panic!("{other:?}"),
    }
}

#[test]
fn bad_images_are_refused() {
    let (img, meta) = query(0);
    for (bytes, what) in [(Vec::new(), "empty"), (b"hello world".to_vec(), "not an image"), (img[..img.len() / 2].to_vec(), "truncated")] {
        match localizer().localize(&bytes, &meta) {
            Err(LocalizeError::Validation { field, .. }) => assert_eq!(field, "image", "{what}"),
            other => panic!("{what}: {other:?}"),
        }
    }
}

#[test]
fn the_request_chooses_the_matcher_and_the_query_long_side() {
    let (img, mut meta) = query(0);
    meta.matcher = Some("lighterglue".into());
    let r = localizer().localize(&img, &meta).unwrap();
    assert_eq!((r.status, r.matcher.as_str()), (Status::Localized, "lighterglue"), "{:?}", r.reason);
    assert!(r.timing_ms.contains_key("lighterglue"), "{:?}", r.timing_ms.keys());
    meta.matcher = Some("direct".into());
    meta.query_long_side = Some(1024);
    let r = localizer().localize(&img, &meta).unwrap();
    assert_eq!((r.status, r.matcher.as_str()), (Status::Localized, "direct"));
    for (m, side, field, allowed) in [(Some("superglue"), None, "matcher", "direct, lighterglue, auto"), (None, Some(100), "query_long_side", "[320, 1600]"), (None, Some(4000), "query_long_side", "[320, 1600]")] {
        meta.matcher = m.map(String::from);
        meta.query_long_side = side;
        match localizer().localize(&img, &meta) {
            Err(LocalizeError::Validation { field: f, allowed: a, .. }) => assert!(f == field && a.contains(allowed), "{f}: {a}"),
            other => panic!("{m:?} {side:?}: {other:?}"),
        }
    }
}

/// A copy of the demo bundle as format 1: no keypoints file, no `num_keypoints`.
fn version_1_bundle(dir: &std::path::Path) {
    sensloc::map::bundle::copy_bundle(MAP.as_ref(), dir).unwrap();
    std::fs::remove_file(dir.join("keypoints.safetensors")).unwrap();
    let p = dir.join("manifest.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    v["format_version"] = 1.into();
    v.as_object_mut().unwrap().remove("num_keypoints");
    v["files"].as_object_mut().unwrap().remove("keypoints.safetensors");
    std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

#[test]
fn lighterglue_on_a_version_1_bundle_is_refused_and_auto_runs_direct() {
    let d = tempfile::tempdir().unwrap();
    let bundle = d.path().join("lund");
    version_1_bundle(&bundle);
    let loc = Localizer::from_maps_dir(d.path(), LocalizerConfig::default()).expect("a format-1 bundle loads");
    let (img, mut meta) = query(0);
    meta.matcher = Some("lighterglue".into());
    match loc.localize(&img, &meta) {
        Err(LocalizeError::Validation { field, problem, allowed }) => {
            assert_eq!(field, "matcher");
            assert!(problem.contains("format 1") && allowed.contains("sensloc map build"), "{problem} / {allowed}");
        }
        other => panic!("{other:?}"),
    }
    meta.matcher = Some("auto".into());
    let r = loc.localize(&img, &meta).unwrap();
    assert_eq!((r.status, r.matcher.as_str()), (Status::Localized, "direct"));
}

/// A demo query as a phone would send it: 4× the size (4096 × 3072), its intrinsics scaled.
fn phone_size(i: usize) -> (Vec<u8>, RequestMetadata) {
    let (img, mut meta) = query(i);
    let small = image::load_from_memory(&img).unwrap().to_rgb8();
    let big = image::imageops::resize(&small, 4 * small.width(), 4 * small.height(), image::imageops::FilterType::CatmullRom);
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 92).encode_image(&big).unwrap();
    let cam = meta.camera.as_mut().expect("demo queries carry their camera");
    (cam.width, cam.height) = (4 * cam.width, 4 * cam.height);
    // f, cx, cy scale with the image (pixel centres at +0.5); distortion does not.
    for p in cam.params.iter_mut().take(3) {
        *p *= 4.0;
    }
    (jpeg, meta)
}

#[test]
fn a_phone_size_frame_decoded_at_reduced_scale_localizes_as_the_original() {
    let (queries, _) = read_queries(QUERIES.as_ref()).unwrap();
    let full_decode = Localizer::from_maps_dir(MAP.as_ref(), LocalizerConfig { decode_headroom: 0.0, ..Default::default() }).unwrap();
    for (i, q) in queries.iter().enumerate() {
        let (jpeg, meta) = phone_size(i);
        assert_eq!(sensloc::features::decode_image_for(&jpeg, &Default::default(), 800, 1.0).unwrap().reduction, 4);
        let gt = q.gt.expect("demo queries have ground truth");
        let mut inliers = Vec::new();
        for (what, l) in [("reduced decode", localizer()), ("full decode", &full_decode)] {
            let r = l.localize(&jpeg, &meta).unwrap();
            assert_eq!(r.status, Status::Localized, "{} ({what}): {:?}", q.record.id, r.reason);
            let p = r.cam_from_world.unwrap();
            let (t, rot) = pose_error(&sensloc::pose::CamFromWorld::from_wxyz(p.rotation_wxyz, p.translation).unwrap(), &gt);
            eprintln!("{} ({what}): {t:.3} m, {rot:.2}°, {} inliers, decode {:.1} ms", q.record.id, r.inliers.num_inliers, r.timing_ms["decode"]);
            // Measured (2026-12-24): at most 0.63 m (query 21 reduced; 0.38 m in full) and 0.4°.
            assert!(t <= 1.0 && rot <= 2.0, "{} ({what}): {t:.3} m / {rot:.2}° from the truth", q.record.id);
            inliers.push(r.inliers.num_inliers as f64);
        }
        // The same matches, up to the filters' difference (measured: within 6 %).
        let rel = (inliers[0] - inliers[1]).abs() / inliers[1];
        assert!(rel <= 0.15, "{}: {} inliers with the reduced decode against {} in full", q.record.id, inliers[0], inliers[1]);
    }
}
