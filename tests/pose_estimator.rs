//! Absolute-pose estimator: recovery under outliers, gravity check, refinement, covariance,
//! bad input, and property tests on random poses and cameras.

use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};
use proptest::prelude::*;
#[allow(unused_imports)]
use rand::RngCore as _;
use rand::{Rng, SeedableRng};
use rand_distr_free::normal;
use sensloc::pose::rotation::{exp_so3, rotation_angle_deg, WORLD_DOWN};
use sensloc::pose::{
    estimate_absolute_pose, polish_absolute_pose, AbsolutePoseOptions, CamFromWorld, Camera, CameraModel, PoseError, PoseMode,
};

/// Box–Muller normal samples (keeps the dev-dependencies to proptest).
mod rand_distr_free {
    use rand::Rng;
    pub fn normal<R: Rng>(rng: &mut R) -> f64 {
        let u1: f64 = rng.random_range(f64::EPSILON..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

struct Scene {
    camera: Camera,
    pose: CamFromWorld,
    p2: Vec<Vector2<f64>>,
    p3: Vec<Vector3<f64>>,
    gravity: Vector3<f64>,
}

/// A street-level camera (pitch/roll within ±20°/±10°, like gen_pnp.py), n points at 4–40 m,
/// `noise_px` Gaussian pixel noise, and a fraction of outliers replaced by random pixels.
fn scene(seed: u64, n: usize, outlier_ratio: f64, noise_px: f64, camera: Camera) -> Scene {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let yaw: f64 = rng.random_range(-3.1..3.1);
    let pitch: f64 = rng.random_range(-20f64..20.0).to_radians();
    let roll: f64 = rng.random_range(-10f64..10.0).to_radians();
    // world_from_cam of a level camera looking along (cos yaw, sin yaw, 0), y = world down
    let (s, c) = yaw.sin_cos();
    let level = Matrix3::new(s, 0.0, c, -c, 0.0, s, 0.0, -1.0, 0.0);
    let r_wc = level * exp_so3(&Vector3::new(pitch, 0.0, 0.0)) * exp_so3(&Vector3::new(0.0, 0.0, roll));
    let r = r_wc.transpose();
    let centre = Vector3::new(rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0), rng.random_range(1.0..3.0));
    let t = -r * centre;
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut p2 = Vec::new();
    let mut p3 = Vec::new();
    for _ in 0..n {
        let px = Vector2::new(rng.random_range(0.0..w), rng.random_range(0.0..h));
        let depth: f64 = rng.random_range(4.0..40.0);
        let pc = camera.unproject(&px) * depth;
        p3.push(r.transpose() * (pc - t));
        p2.push(px + Vector2::new(normal(&mut rng), normal(&mut rng)) * noise_px);
    }
    let n_out = (outlier_ratio * n as f64).round() as usize;
    for p in p2.iter_mut().take(n_out) {
        *p = Vector2::new(rng.random_range(0.0..w), rng.random_range(0.0..h));
    }
    let pose = CamFromWorld::new(UnitQuaternion::from_matrix(&r), t);
    Scene { camera, pose, p2, p3, gravity: r * WORLD_DOWN }
}

fn pinhole() -> Camera {
    Camera::new(CameraModel::Pinhole, 1280, 960, vec![1000.0, 1000.0, 640.0, 480.0]).unwrap()
}

fn errors(est: &CamFromWorld, gt: &CamFromWorld) -> (f64, f64) {
    (rotation_angle_deg(&est.rotation_matrix(), &gt.rotation_matrix()), (est.centre() - gt.centre()).norm())
}

#[test]
fn recovers_pose_from_0_to_90_percent_outliers_in_every_mode() {
    for mode in PoseMode::ALL {
        for (k, &o) in [0.0, 0.25, 0.5, 0.75, 0.9].iter().enumerate() {
            let s = scene(100 + k as u64, 500, o, 1.0, pinhole());
            let opts = AbsolutePoseOptions::with_threshold(mode, 4.0);
            let r = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, Some((s.gravity, 0.5)), &opts).unwrap();
            let (er, ep) = errors(&r.pose, &s.pose);
            assert!(er < 0.2 && ep < 0.1, "{} at {o}: rot {er} deg, pos {ep} m", mode.name());
            let expected = 500 - (o * 500.0) as usize;
            assert!(r.stats.num_inliers + 10 >= expected, "{}: {} inliers", mode.name(), r.stats.num_inliers);
            assert_eq!(r.inliers.iter().filter(|&&b| b).count(), r.stats.num_inliers);
            assert!(r.stats.median_reproj_error_px < 2.5 && r.stats.mean_reproj_error_px < 2.5);
        }
    }
}

#[test]
fn deterministic_for_a_seed() {
    let s = scene(5, 300, 0.6, 1.0, pinhole());
    let opts = AbsolutePoseOptions::with_threshold(PoseMode::P3p, 4.0);
    let a = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, None, &opts).unwrap();
    let b = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, None, &opts).unwrap();
    assert_eq!(a.pose, b.pose);
    assert_eq!(a.stats.trials, b.stats.trials);
}

#[test]
fn gravity_modes_reject_hypotheses_before_scoring() {
    let s = scene(9, 400, 0.75, 1.0, pinhole());
    let mut opts = AbsolutePoseOptions::with_threshold(PoseMode::P3pGravity, 4.0);
    let r = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, Some((s.gravity, 0.5)), &opts).unwrap();
    // Most hypotheses from outlier samples have a random rotation.
    assert!(r.stats.gravity_rejected > r.stats.trials / 2, "{:?}", r.stats);
    opts.mode = PoseMode::P3p;
    let r = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, Some((s.gravity, 0.5)), &opts).unwrap();
    assert_eq!(r.stats.gravity_rejected, 0);
}

/// The gravity check on the true correspondences: a sensor gravity tilted by 3° from the truth
/// rejects every hypothesis (no pose), tilted by 1° keeps them.
#[test]
fn gravity_check_rejects_3_degrees_and_keeps_1_degree() {
    let s = scene(21, 200, 0.0, 0.0, pinhole());
    let axis = s.gravity.cross(&Vector3::x()).normalize();
    let tilt = |deg: f64| exp_so3(&(axis * deg.to_radians())) * s.gravity;
    let mut opts = AbsolutePoseOptions::with_threshold(PoseMode::P3pGravity, 4.0);
    opts.ransac.max_trials = 200;
    let kept = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, Some((tilt(1.0), 0.5)), &opts).unwrap();
    assert_eq!(kept.stats.gravity_rejected, 0, "noise-free hypotheses are 1° off: all kept");
    let rejected = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, Some((tilt(3.0), 0.5)), &opts);
    assert!(matches!(rejected, Err(PoseError::NoPoseFound(_))), "{rejected:?}");
}

#[test]
fn refinement_lowers_the_error() {
    let s = scene(33, 800, 0.3, 1.0, pinhole());
    let mut opts = AbsolutePoseOptions::with_threshold(PoseMode::P3p, 4.0);
    opts.lo_max_iterations = 0; // the RANSAC model is then the raw minimal solution
    opts.refine.max_iterations = 0;
    let raw = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, None, &opts).unwrap();
    opts.lo_max_iterations = 5;
    opts.refine.max_iterations = 100;
    let refined = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, None, &opts).unwrap();
    assert!(refined.stats.mean_reproj_error_px < raw.stats.mean_reproj_error_px);
    let (er0, ep0) = errors(&raw.pose, &s.pose);
    let (er1, ep1) = errors(&refined.pose, &s.pose);
    assert!(er1 < er0 && ep1 < ep0, "raw {er0} {ep0}, refined {er1} {ep1}");
}

/// A pose found from 40 matches, polished with 800 more: closer to the truth, the polished
/// inliers include the new matches, and a start outside every correspondence's threshold is
/// refused rather than moved.
#[test]
fn polishing_with_more_matches_lowers_the_error() {
    let s = scene(35, 840, 0.2, 1.5, pinhole());
    let opts = AbsolutePoseOptions::with_threshold(PoseMode::Up2p, 6.0);
    let g = Some((s.gravity, 0.5));
    // The last 40 correspondences alone (all inliers, the outliers are the first 168), as a weak
    // first pass.
    let first = estimate_absolute_pose(&s.p2[800..], &s.p3[800..], &s.camera, g, &opts).unwrap();
    let polished = polish_absolute_pose(&s.p2, &s.p3, &s.camera, g, &first.pose, &opts).unwrap();
    let (er0, ep0) = errors(&first.pose, &s.pose);
    let (er1, ep1) = errors(&polished.pose, &s.pose);
    assert!(ep1 < 0.5 * ep0 && er1 < er0, "first {er0}° {ep0} m, polished {er1}° {ep1} m");
    assert!(polished.stats.num_inliers > 600, "{}", polished.stats.num_inliers);
    // Moved 30 m: nothing reprojects within the threshold, so there is nothing to polish on.
    let far = CamFromWorld::new(s.pose.rotation, s.pose.translation + Vector3::new(30.0, 0.0, 0.0));
    assert!(matches!(polish_absolute_pose(&s.p2, &s.p3, &s.camera, g, &far, &opts), Err(PoseError::NoPoseFound(_))));
}

/// ≥ 200 noisy re-draws of one problem: empirical centre covariance within a factor 2 of the
/// predicted one on every axis.
#[test]
fn covariance_matches_monte_carlo() {
    let base = scene(44, 60, 0.0, 0.0, pinhole());
    let mut rng = rand_pcg::Pcg64::seed_from_u64(99);
    let opts = AbsolutePoseOptions::with_threshold(PoseMode::P3p, 6.0);
    let mut centres = Vec::new();
    let mut predicted = Vector3::zeros();
    let draws = 250;
    for _ in 0..draws {
        let p2: Vec<Vector2<f64>> =
            base.p2.iter().map(|p| p + Vector2::new(normal(&mut rng), normal(&mut rng))).collect();
        let r = estimate_absolute_pose(&p2, &base.p3, &base.camera, None, &opts).unwrap();
        centres.push(r.pose.centre());
        predicted += r.position_std_m().unwrap().map(|s| s * s);
    }
    predicted /= draws as f64;
    let mean = centres.iter().sum::<Vector3<f64>>() / draws as f64;
    let emp = centres.iter().map(|c| (c - mean).map(|v| v * v)).sum::<Vector3<f64>>() / (draws - 1) as f64;
    for k in 0..3 {
        let ratio = emp[k] / predicted[k];
        eprintln!("covariance axis {k}: empirical/predicted = {ratio:.3}");
        assert!((0.5..2.0).contains(&ratio), "axis {k}: empirical {} predicted {}", emp[k], predicted[k]);
    }
}

/// The gravity prior (up2p mode, σ = 0.05°) constrains roll and pitch: the predicted rotation
/// uncertainty about the horizontal world axes shrinks below the plain estimate and the prior.
#[test]
fn gravity_prior_tightens_the_predicted_tilt() {
    let s = scene(45, 40, 0.0, 1.0, pinhole());
    let plain = AbsolutePoseOptions::with_threshold(PoseMode::P3p, 4.0);
    let grav = AbsolutePoseOptions::with_threshold(PoseMode::Up2p, 4.0);
    let a = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, None, &plain).unwrap();
    let b = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, Some((s.gravity, 0.05)), &grav).unwrap();
    let (sa, sb) = (a.rotation_axis_std_deg().unwrap(), b.rotation_axis_std_deg().unwrap());
    for k in 0..2 {
        assert!(sb[k] < sa[k] && sb[k] < 0.05, "axis {k}: {} -> {}", sa[k], sb[k]);
    }
    assert!(b.rotation_std_deg().unwrap() > 0.0 && b.position_std_m().unwrap().iter().all(|v| *v > 0.0));
}

#[test]
fn bad_input_is_a_typed_error() {
    let s = scene(3, 50, 0.0, 1.0, pinhole());
    let cam = &s.camera;
    let g = Some((s.gravity, 0.5));
    let opts = AbsolutePoseOptions::with_threshold(PoseMode::P3p, 4.0);
    let est = |p2: &[Vector2<f64>], p3: &[Vector3<f64>], g, o: &AbsolutePoseOptions| {
        estimate_absolute_pose(p2, p3, cam, g, o)
    };

    let mut p2 = s.p2.clone();
    p2[7].x = f64::NAN;
    assert!(matches!(est(&p2, &s.p3, g, &opts), Err(PoseError::NonFinitePoint2d { index: 7, .. })));
    let mut p3 = s.p3.clone();
    p3[4].z = f64::INFINITY;
    assert!(matches!(est(&s.p2, &p3, g, &opts), Err(PoseError::NonFinitePoint3d { index: 4, .. })));
    assert!(matches!(est(&s.p2[..2], &s.p3[..2], g, &opts), Err(PoseError::TooFewPoints { got: 2, .. })));
    assert!(matches!(est(&s.p2, &s.p3[..10], g, &opts), Err(PoseError::LengthMismatch { .. })));
    let line: Vec<Vector3<f64>> = (0..50).map(|i| Vector3::new(i as f64, 2.0 * i as f64, 1.0)).collect();
    assert!(matches!(est(&s.p2, &line, g, &opts), Err(PoseError::DegeneratePoints("collinear"))));
    let same = vec![Vector3::new(1.0, 2.0, 3.0); 50];
    assert!(matches!(est(&s.p2, &same, g, &opts), Err(PoseError::DegeneratePoints("coincident"))));

    let gopts = AbsolutePoseOptions::with_threshold(PoseMode::Up2p, 4.0);
    assert!(matches!(est(&s.p2, &s.p3, Some((Vector3::zeros(), 0.5)), &gopts), Err(PoseError::InvalidGravity { .. })));
    assert!(matches!(
        est(&s.p2, &s.p3, Some((Vector3::new(f64::NAN, 1.0, 0.0), 0.5)), &gopts),
        Err(PoseError::InvalidGravity { .. })
    ));
    assert!(matches!(est(&s.p2, &s.p3, Some((s.gravity, -1.0)), &gopts), Err(PoseError::InvalidGravitySigma(_))));
    assert!(matches!(est(&s.p2, &s.p3, None, &gopts), Err(PoseError::GravityRequired { .. })));
    for thr in [-1.0, 0.0, f64::NAN] {
        let o = AbsolutePoseOptions::with_threshold(PoseMode::P3p, thr);
        assert!(matches!(est(&s.p2, &s.p3, g, &o), Err(PoseError::InvalidThreshold(_))));
    }
    let mut o = opts.clone();
    o.gravity_threshold_deg = -2.0;
    assert!(matches!(est(&s.p2, &s.p3, g, &o), Err(PoseError::InvalidGravityThreshold(_))));
    let mut o = opts.clone();
    o.ransac.min_trials = 10;
    o.ransac.max_trials = 5;
    assert!(matches!(est(&s.p2, &s.p3, g, &o), Err(PoseError::InvalidOptions(_))));
    let mut o = opts.clone();
    o.ransac.confidence = 1.0;
    assert!(matches!(est(&s.p2, &s.p3, g, &o), Err(PoseError::InvalidOptions(_))));
    // Error messages name the problem.
    let e = est(&s.p2, &s.p3, None, &gopts).unwrap_err().to_string();
    assert!(e.contains("gravity") && e.contains("up2p"), "{e}");
}

/// Radial coefficients (k1, k2) of a generated camera (0 for the pinhole models).
fn radial_coefficients(cam: &Camera) -> (f64, f64) {
    match cam.model {
        CameraModel::SimpleRadial => (cam.params[3], 0.0),
        CameraModel::Radial => (cam.params[3], cam.params[4]),
        CameraModel::Opencv => (cam.params[4], cam.params[5]),
        _ => (0.0, 0.0),
    }
}

/// The largest distorted normalised radius r·(1 + k1 r² + k2 r⁴) reaches while it still grows.
fn reachable_radius(cam: &Camera) -> f64 {
    let (k1, k2) = radial_coefficients(cam);
    let (mut best, mut r) = (0.0f64, 0.0f64);
    while r < 4.0 {
        let g = r * (1.0 + k1 * r * r + k2 * r.powi(4));
        if g < best {
            break;
        }
        best = g;
        r += 1e-3;
    }
    best
}

fn distorted_radius(cam: &Camera, px: &Vector2<f64>) -> f64 {
    let (fx, fy) = cam.focal();
    let (cx, cy) = cam.principal_point();
    Vector2::new((px.x - cx) / fx, (px.y - cy) / fy).norm()
}

fn any_camera() -> impl Strategy<Value = Camera> {
    (0usize..5, 300.0f64..2000.0, 0.9f64..1.1, -0.15f64..0.05, -0.01f64..0.01, -1e-3f64..1e-3).prop_map(
        |(m, f, aspect, k1, k2, p)| {
            let model = CameraModel::ALL[m];
            let params = match model {
                CameraModel::SimplePinhole => vec![f, 640.0, 480.0],
                CameraModel::Pinhole => vec![f, f * aspect, 640.0, 480.0],
                CameraModel::SimpleRadial => vec![f, 640.0, 480.0, k1],
                CameraModel::Radial => vec![f, 640.0, 480.0, k1, k2],
                CameraModel::Opencv => vec![f, f * aspect, 640.0, 480.0, k1, k2, p, -p],
            };
            Camera::new(model, 1280, 960, params).unwrap()
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Noise-free data, any camera model, random street-level pose: every mode finds it.
    #[test]
    fn exact_data_gives_exact_pose(seed in 0u64..1_000_000, cam in any_camera(), m in 0usize..3) {
        let s = scene(seed, 60, 0.3, 0.0, cam);
        let mode = PoseMode::ALL[m];
        let opts = AbsolutePoseOptions::with_threshold(mode, 2.0);
        let r = estimate_absolute_pose(&s.p2, &s.p3, &s.camera, Some((s.gravity, 0.5)), &opts).unwrap();
        let (er, ep) = errors(&r.pose, &s.pose);
        prop_assert!(er < 1e-3 && ep < 1e-3, "{}: rot {} pos {}", mode.name(), er, ep);
        prop_assert!(r.stats.num_inliers >= 42);
    }

    /// Projection and unprojection are inverse for every model.
    #[test]
    fn camera_round_trip(cam in any_camera(), x in 0.0f64..1280.0, y in 0.0f64..960.0) {
        let px = Vector2::new(x, y);
        // Strong barrel distortion folds back before the image corner: such pixels have no
        // undistorted preimage, so only pixels inside the invertible disc can round-trip.
        prop_assume!(distorted_radius(&cam, &px) < 0.95 * reachable_radius(&cam));
        let back = cam.project(&(cam.unproject(&px) * 7.0)).unwrap();
        prop_assert!((back - px).norm() < 1e-6, "{:?}: {} -> {}", cam.model, px, back);
    }
}
