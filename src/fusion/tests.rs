//! The window on a synthetic walk: a camera moving north along a street of points, with exact
//! or drifting odometry, and per-frame correspondences with outliers.

use nalgebra::{Matrix6, UnitQuaternion, Vector2, Vector3, Vector6};
use rand::{Rng, SeedableRng};

use super::anchor::{compose, inverse};
use super::odometry::{Odometry, TrackingState};
use super::state::StateKey;
use super::{FrameInput, FusionConfig, Window};
use crate::localizer::decision::DecisionConfig;
use crate::localizer::{Correspondences, FrameMatches, Reason, Status};
use crate::pose::{CamFromWorld, Camera, CameraModel};

fn camera() -> Camera {
    Camera::new(CameraModel::Pinhole, 1024, 768, vec![800.0, 800.0, 512.0, 384.0]).unwrap()
}

/// Frame k of the walk: 3 m apart, looking north (map +y), level.
fn cam_from_map(k: usize) -> CamFromWorld {
    // COLMAP camera looking north: z_cam = map +y, x_cam = map +x, y_cam = map −z.
    let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0));
    let q = UnitQuaternion::from_rotation_matrix(&r);
    let centre = Vector3::new(0.0, 3.0 * k as f64, 1.6);
    CamFromWorld::new(q, -(q * centre))
}

/// `n` correspondences of frame `pose`, a fraction `outliers` of them wrong, pixel noise σ=1.
fn matches(rng: &mut rand_pcg::Pcg64, pose: &CamFromWorld, n: usize, outliers: f64, single: bool) -> FrameMatches {
    let cam = camera();
    let (mut p2, mut p3, mut conf) = (Vec::new(), Vec::new(), Vec::new());
    while p2.len() < n {
        let xw = Vector3::new(rng.random_range(-8.0..8.0), pose.centre().y + rng.random_range(4.0..30.0), rng.random_range(0.0..8.0));
        let pc = pose.transform(&xw);
        let px = Vector2::new(800.0 * pc.x / pc.z + 512.0, 800.0 * pc.y / pc.z + 384.0);
        if !(0.0..1024.0).contains(&px.x) || !(0.0..768.0).contains(&px.y) {
            continue;
        }
        let px = if rng.random_bool(outliers) {
            Vector2::new(rng.random_range(0.0..1024.0), rng.random_range(0.0..768.0))
        } else {
            px + Vector2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0))
        };
        p2.push(px);
        p3.push(xw);
        conf.push(rng.random_range(0.2f32..1.0));
    }
    let single = single.then_some((*pose, Some(Matrix6::identity() * 1e-4)));
    FrameMatches { camera: cam, correspondences: Correspondences { points2d: p2, points3d: p3, confidence: conf }, single }
}

/// The true map_from_odom: odometry turned 40° and offset.
fn map_from_odom() -> CamFromWorld {
    CamFromWorld::new(UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 40f64.to_radians()), Vector3::new(5.0, -3.0, 0.5))
}

fn odometry(k: usize) -> Odometry {
    Odometry { cam_from_odom: compose(&cam_from_map(k), &map_from_odom()), session: Some("walk".into()), tracking: TrackingState::Normal }
}

fn fuse_walk(frames: &[(usize, usize, f64)], cfg: &FusionConfig) -> Vec<super::Fused> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    let mut w = Window::new();
    let decision = DecisionConfig::default();
    frames
        .iter()
        .map(|&(k, n, outliers)| {
            let m = (n > 0).then(|| matches(&mut rng, &cam_from_map(k), n, outliers, false));
            let odo = odometry(k);
            let f = FrameInput { time_s: 2.0 * k as f64, odometry: &odo, matches: m.as_ref(), reproj_threshold_px: 8.0, gps: None };
            w.fuse(&f, cfg, &decision).unwrap()
        })
        .collect()
}

fn error(f: &super::Fused, k: usize) -> (f64, f64) {
    let p = f.cam_from_map.expect("a fused pose");
    ((p.centre() - cam_from_map(k).centre()).norm(), p.rotation.angle_to(&cam_from_map(k).rotation).to_degrees())
}

#[test]
fn frames_too_weak_alone_localize_together() {
    // 40 matches a frame at 50 % outliers: under the 50-inlier bar alone, over it with the
    // window's other frame and the marginal of those that left it.
    let frames: Vec<_> = (0..6).map(|k| (k, 40, 0.5)).collect();
    let fused = fuse_walk(&frames, &FusionConfig::default());
    assert_ne!(fused[0].status, Status::Localized, "one weak frame must not localize");
    let last = fused.last().unwrap();
    assert_eq!(last.status, Status::Localized, "{:?}", last.reason);
    assert_eq!(last.frames_used, FusionConfig::default().max_frames);
    let (t, r) = error(last, 5);
    assert!(t < 0.1 && r < 0.5, "{t} m {r}°");
}

#[test]
fn a_frame_without_matches_gets_the_anchor() {
    let frames = [(0, 200, 0.3), (1, 200, 0.3), (2, 0, 0.0)];
    let fused = fuse_walk(&frames, &FusionConfig::default());
    assert_eq!(fused[2].status, Status::Localized, "{:?}", fused[2].reason);
    let (t, r) = error(&fused[2], 2);
    assert!(t < 0.1 && r < 0.5, "{t} m {r}°");
}

#[test]
fn a_disagreeing_frame_is_an_outlier_and_left_out() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
    let mut w = Window::new();
    let (cfg, decision) = (FusionConfig::default(), DecisionConfig::default());
    for k in 0..3 {
        let m = matches(&mut rng, &cam_from_map(k), 200, 0.2, true);
        let odo = odometry(k);
        let f = w.fuse(&FrameInput { time_s: k as f64, odometry: &odo, matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
        assert_eq!(f.agreed, Some(true));
    }
    // Frame 3 claims a pose 2 m east of the truth, from matches that fit that wrong pose.
    let wrong = CamFromWorld::new(cam_from_map(3).rotation, cam_from_map(3).translation - cam_from_map(3).rotation * Vector3::new(2.0, 0.0, 0.0));
    let m = matches(&mut rng, &wrong, 200, 0.0, true);
    let odo = odometry(3);
    let f = w.fuse(&FrameInput { time_s: 3.0, odometry: &odo, matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
    assert_eq!(f.agreed, Some(false));
    assert_eq!(f.status, Status::Localized);
    let (t, _) = error(&f, 3);
    assert!(t < 0.1, "the outlier was averaged in: {t} m");
    // The window of two holds frame 2 alone: frame 3 stays out.
    assert_eq!(f.frames_used, 1, "the outlier frame stays out of the window");
}

/// Frame k's correspondences placed `bias_m` east of the truth (all points shifted alike, as
/// VIO drift shifts a frame), noise σ = 1 px.
fn biased(rng: &mut rand_pcg::Pcg64, k: usize, n: usize, bias_m: f64) -> FrameMatches {
    let p = cam_from_map(k);
    let shifted = CamFromWorld::new(p.rotation, p.translation - p.rotation * Vector3::new(bias_m, 0.0, 0.0));
    FrameMatches { single: None, ..matches(rng, &shifted, n, 0.0, false) }
}

#[test]
fn frames_that_leave_the_window_still_hold_the_anchor() {
    // Three strong frames, then weak ones: a window of two weak frames alone is loose, the
    // marginal of the strong frames that left keeps it.
    let frames: Vec<_> = (0..3).map(|k| (k, 300, 0.1)).chain((3..7).map(|k| (k, 20, 0.0))).collect();
    let with = fuse_walk(&frames, &FusionConfig::default());
    let without = fuse_walk(&frames, &FusionConfig { use_prior: false, ..FusionConfig::default() });
    let last = with.last().unwrap();
    assert_eq!(last.status, Status::Localized, "{:?}", last.reason);
    let (t, r) = error(last, 6);
    assert!(t < 0.1 && r < 0.5, "{t} m {r}°");
    assert_ne!(without.last().unwrap().status, Status::Localized, "40 inliers alone localized");
    let cov = |f: &super::Fused| f.anchor.as_ref().map_or(f64::INFINITY, |a| a.covariance.fixed_view::<3, 3>(3, 3).trace());
    assert!(cov(last) < cov(without.last().unwrap()), "the marginal added no information");
}

#[test]
fn an_earlier_frames_drift_is_not_averaged_down_by_its_points() {
    // Frame 0, 40 m back along the path, with 400 points all shifted 0.5 m by drift; frame 1
    // (the current one) with 40 exact points. The drift is one error of the whole frame, so
    // its many points must not outvote the current frame.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
    let decision = DecisionConfig::default();
    let run = |shared_drift: bool, rng: &mut rand_pcg::Pcg64| {
        let cfg = FusionConfig { shared_drift, use_prior: false, ..FusionConfig::default() };
        let mut w = Window::new();
        let m0 = biased(rng, 0, 400, 0.5);
        let m1 = biased(rng, 13, 40, 0.0);
        let (o0, o1) = (odometry(0), odometry(13));
        w.fuse(&FrameInput { time_s: 0.0, odometry: &o0, matches: Some(&m0), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
        let f = w.fuse(&FrameInput { time_s: 8.0, odometry: &o1, matches: Some(&m1), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
        assert_eq!(f.frames_used, 2);
        error(&f, 13).0
    };
    let (shared, independent) = (run(true, &mut rng), run(false, &mut rng));
    assert!(shared < 0.2, "the current frame was outvoted: {shared} m");
    assert!(independent > 2.0 * shared, "the weighting made no difference: {independent} against {shared} m");
}

#[test]
fn limited_tracking_and_jumps_start_over() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    let mut w = Window::new();
    let (cfg, decision) = (FusionConfig::default(), DecisionConfig::default());
    let m = matches(&mut rng, &cam_from_map(0), 200, 0.2, false);
    let odo = odometry(0);
    w.fuse(&FrameInput { time_s: 0.0, odometry: &odo, matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
    assert!(w.anchor().is_some());
    let limited = Odometry { tracking: TrackingState::Limited, ..odometry(1) };
    let f = w.fuse(&FrameInput { time_s: 1.0, odometry: &limited, matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
    assert_eq!(f.reason, Some(Reason::TrackingLimited));
    assert!(w.anchor().is_none());
    // 300 m in one second.
    let far = odometry(100);
    let e = w.fuse(&FrameInput { time_s: 2.0, odometry: &far, matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision);
    assert!(e.is_err(), "an implausible jump was fused");
    assert!(w.is_empty(), "the window must start over after a jump");
}

#[test]
fn a_state_carries_the_anchor_across_requests() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
    let (cfg, decision) = (FusionConfig::default(), DecisionConfig::default());
    let key = StateKey::from_secret(b"0123456789abcdef0123").unwrap();
    let mut w = Window::new();
    let m = matches(&mut rng, &cam_from_map(0), 300, 0.2, false);
    let odo = odometry(0);
    w.fuse(&FrameInput { time_s: 0.0, odometry: &odo, matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
    let token = w.to_state("lund", "v1", 1000.0).unwrap().seal(&key);
    // A new request: the window comes back from the token alone, and a frame with no matches
    // is placed by the anchor.
    let state = super::state::FusionState::open(&token, &key, "lund", "v1", 1001.0, 600.0).unwrap();
    let mut resumed = Window::from_state(&state).unwrap();
    let odo = odometry(1);
    let f = resumed.fuse(&FrameInput { time_s: 2.0, odometry: &odo, matches: None, reproj_threshold_px: 8.0, gps: None }, &cfg, &decision).unwrap();
    let (t, r) = error(&f, 1);
    assert!(t < 0.1 && r < 0.5, "{t} m {r}°");
    let a = inverse(&f.anchor.unwrap().map_from_odom);
    assert!((a.centre() - inverse(&map_from_odom()).centre()).norm() < 0.1);
}

/// The agreement test at its calibrated scale (the covariances as estimated, with the floors)
/// catches a frame whose matches all fit a pose 1 m off, with a single-frame σ of 0.15 m, which
/// the single-frame accuracy's 3× inflation let through.
#[test]
fn the_agreement_test_catches_a_frame_a_metre_off() {
    let run = |cfg: &FusionConfig| {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let mut w = Window::new();
        let decision = DecisionConfig::default();
        for k in 0..3 {
            let m = matches(&mut rng, &cam_from_map(k), 200, 0.2, true);
            w.fuse(&FrameInput { time_s: k as f64, odometry: &odometry(k), matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, cfg, &decision).unwrap();
        }
        let truth = cam_from_map(3);
        let wrong = CamFromWorld::new(truth.rotation, truth.translation - truth.rotation * Vector3::new(1.0, 0.0, 0.0));
        // [ω, C]: 0.3° and 0.15 m, as a night frame of a hundred inliers claims.
        let sigma = Vector6::new(0.005, 0.005, 0.005, 0.15, 0.15, 0.15);
        let m = FrameMatches { single: Some((wrong, Some(Matrix6::from_diagonal(&sigma.component_mul(&sigma))))), ..matches(&mut rng, &wrong, 200, 0.0, true) };
        w.fuse(&FrameInput { time_s: 3.0, odometry: &odometry(3), matches: Some(&m), reproj_threshold_px: 8.0, gps: None }, cfg, &decision).unwrap()
    };
    let calibrated = run(&FusionConfig::default());
    let loose = run(&FusionConfig { agreement_inflation: 3.0, ..FusionConfig::default() });
    assert_eq!(calibrated.agreed, Some(false), "d² {:?}", calibrated.agreement_d2);
    assert_eq!(loose.agreed, Some(true), "d² {:?}", loose.agreement_d2);
    let d2 = calibrated.agreement_d2.unwrap();
    assert!(d2 > FusionConfig::default().agreement_chi2);
    let (t, _) = error(&calibrated, 3);
    assert!(t < 0.1, "the outlier was averaged in: {t} m");
}
