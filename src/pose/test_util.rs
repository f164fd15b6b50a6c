//! Synthetic scenes for the pose tests.

use nalgebra::Vector3;
use rand::Rng;

use super::rotation::exp_so3;
use super::RtPose;

/// A random rotation (uniform-ish axis, any angle) and translation of a few metres.
pub fn random_pose<R: Rng>(rng: &mut R) -> RtPose {
    let w = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
    let angle: f64 = rng.random_range(0.0..3.1);
    let r = exp_so3(&(w.normalize() * angle));
    let t = Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0));
    RtPose { r, t }
}

/// `n` points in front of the camera (depth 2–20 m, within a ±45° cone): (bearings, world points).
pub fn random_scene<R: Rng>(rng: &mut R, pose: &RtPose, n: usize) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
    let mut b = Vec::with_capacity(n);
    let mut xw = Vec::with_capacity(n);
    for _ in 0..n {
        let z: f64 = rng.random_range(2.0..20.0);
        let pc = Vector3::new(rng.random_range(-1.0..1.0) * z, rng.random_range(-1.0..1.0) * z, z);
        b.push(pc.normalize());
        xw.push(pose.r.transpose() * (pc - pose.t));
    }
    (b, xw)
}
