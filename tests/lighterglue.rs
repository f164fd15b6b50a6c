//! LighterGlue on the real model and two overlapping lund references: its matches must agree
//! with the epipolar geometry of the COLMAP poses.
use std::path::{Path, PathBuf};

mod common;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use sensloc::features::keypoints::detect;
use sensloc::features::{decode_image, preprocess, ImageLimits, Keypoint, KeypointConfig, RuntimeConfig, XFeat};
use sensloc::map::colmap::Reconstruction;
use sensloc::map::triangulate::matches::{epipolar_inliers, View};
use sensloc::matching::lighterglue::{self, LighterGlue};
use sensloc::pose::Camera;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// XFeat keypoints of a lund frame at its full 1024 px, strongest 2048.
fn keypoints(xfeat: &mut XFeat, name: &str) -> Vec<Keypoint> {
    let img = decode_image(&std::fs::read(root().join("data/lund/images").join(name)).unwrap(), &ImageLimits::default()).unwrap();
    let f = xfeat.run(&[&preprocess(&img, 1024)]).unwrap().remove(0);
    detect(&f, &KeypointConfig { max_keypoints: 2048, ..Default::default() })
}

fn view<'a>(rec: &Reconstruction, cam: &'a Camera, name: &str) -> View<'a> {
    let im = rec.images.values().find(|i| i.name == name).unwrap();
    let q = im.qvec;
    View { camera: cam, rotation: UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3])), translation: Vector3::from(im.tvec) }
}

#[test]
fn matches_of_two_overlapping_references_agree_with_the_colmap_poses() {
    let rec = Reconstruction::read(&root().join("data/lund/colmap")).unwrap();
    let c = rec.cameras.values().next().unwrap();
    let cam = Camera::new(c.model, c.width as u32, c.height as u32, c.params.clone()).unwrap();
    let mut xfeat = XFeat::load(root().join("models/xfeat/xfeat_dynamic.onnx"), &RuntimeConfig::default()).unwrap();
    let mut glue = LighterGlue::load(root().join(lighterglue::MODEL_REL_PATH), &RuntimeConfig::default()).unwrap();
    for (a, b) in [("05.jpg", "06.jpg"), ("12.jpg", "13.jpg")] {
        let (ka, kb) = (keypoints(&mut xfeat, a), keypoints(&mut xfeat, b));
        let set = |k: &[Keypoint]| lighterglue::query_set(k, cam.width, cam.height, k.len());
        // Scores ≥ 0.5: the confident matches must be ≥ 90 % right. At the localizer's floor of
        // 0.1 (more matches for RANSAC) 86–88 % were, measured when this test was written.
        for (floor, min_share) in [(0.5, 0.9), (0.1, 0.8)] {
            let m = glue.match_pair(&set(&ka), &set(&kb), floor).unwrap();
            let pairs: Vec<(u32, u32)> = m.iter().map(|m| (m.a, m.b)).collect();
            let ok = epipolar_inliers(&view(&rec, &cam, a), &ka, &view(&rec, &cam, b), &kb, &pairs, 4.0);
            let share = ok.len() as f64 / pairs.len().max(1) as f64;
            eprintln!("{a}-{b}, score ≥ {floor}: {} keypoints / {}, {} matches, {:.1} % within 4 px of the epipolar line", ka.len(), kb.len(), pairs.len(), 100.0 * share);
            assert!(pairs.len() >= 100, "{a}-{b}: only {} matches", pairs.len());
            assert!(share >= min_share, "{a}-{b}, score ≥ {floor}: {:.1} % consistent with the poses", 100.0 * share);
        }
    }
}

#[test]
fn empty_sets_and_a_model_that_is_not_lighterglue() {
    let mut glue = LighterGlue::load(root().join(lighterglue::MODEL_REL_PATH), &RuntimeConfig::default()).unwrap();
    let none = lighterglue::KeypointSet::default();
    let one = lighterglue::KeypointSet::from_pixels([[10.0, 10.0]], vec![0.125; 64], 640, 480);
    assert!(glue.match_pair(&none, &one, 0.1).unwrap().is_empty());
    let err = LighterGlue::load(Path::new(&root().join("models/xfeat/xfeat_dynamic.onnx")), &RuntimeConfig::default()).err().expect("XFeat is not LighterGlue");
    assert!(err.to_string().contains("kpts0"), "{err}");
}

#[test]
fn committed_model_matches_its_sha256sums() {
    common::assert_matches_sha256sums("models/lighterglue");
}
