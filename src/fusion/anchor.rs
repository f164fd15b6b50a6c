//! `map_from_odom`, the anchor of the client's odometry frame in the map, and what follows from
//! it for one frame: its pose in the map, that pose's covariance, and the agreement test.
//!
//! Covariances are 6×6 over [ω, C] as everywhere in `pose`: ω a map-frame rotation perturbation
//! of the "to map" rotation (R ← exp([ω]×)·R), C the origin (of the odometry frame, or the camera
//! centre) in map axes.

use nalgebra::{Matrix6, Vector6};

use crate::pose::rotation::skew;
use crate::pose::CamFromWorld;

use super::config::DriftModel;

/// X_map = R·X_odom + t, with its covariance and what it was estimated from.
#[derive(Debug, Clone, PartialEq)]
pub struct Anchor {
    pub map_from_odom: CamFromWorld,
    pub covariance: Matrix6<f64>,
    /// Odometry time (s) and path length (m) of the newest frame that fed it.
    pub time_s: f64,
    pub path_m: f64,
    /// Inliers over the window that supported it.
    pub num_inliers: usize,
}

/// `a_from_c = a_from_b ∘ b_from_c`.
pub fn compose(a_from_b: &CamFromWorld, b_from_c: &CamFromWorld) -> CamFromWorld {
    CamFromWorld::new(a_from_b.rotation * b_from_c.rotation, a_from_b.rotation * b_from_c.translation + a_from_b.translation)
}

pub fn inverse(a_from_b: &CamFromWorld) -> CamFromWorld {
    let r = a_from_b.rotation.inverse();
    CamFromWorld::new(r, -(r * a_from_b.translation))
}

impl Anchor {
    /// The frame's cam_from_map, and its [ω, C] covariance: the camera centre is
    /// C = R·c_odom + t, so a perturbation ω of R moves it by ω × (R·c_odom).
    pub fn camera_pose(&self, cam_from_odom: &CamFromWorld) -> (CamFromWorld, Matrix6<f64>) {
        let cam_from_map = compose(cam_from_odom, &inverse(&self.map_from_odom));
        let arm = self.map_from_odom.rotation * cam_from_odom.centre();
        let mut j = Matrix6::identity();
        j.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-skew(&arm)));
        (cam_from_map, j * self.covariance * j.transpose())
    }

    /// The anchor as a prior for a later frame: VIO drift since then (path travelled, time
    /// passed) makes it less certain, in yaw and position.
    pub fn grown(&self, time_s: f64, path_m: f64, drift: &DriftModel) -> Matrix6<f64> {
        let d = (path_m - self.path_m).abs();
        let dt = (time_s - self.time_s).abs();
        let mut c = self.covariance;
        let sigma_t = drift.translation_per_m * d;
        let sigma_yaw = (drift.yaw_deg_per_min * dt / 60.0).to_radians();
        for i in 3..6 {
            c[(i, i)] += sigma_t * sigma_t;
        }
        c[(2, 2)] += sigma_yaw * sigma_yaw;
        c
    }
}

/// The difference of two camera poses as [ω, C] (map-frame rotation from `b` to `a`, centre
/// offset).
pub fn pose_difference(a: &CamFromWorld, b: &CamFromWorld) -> Vector6<f64> {
    // world_from_cam rotations: R_a = exp(ω)·R_b.
    let w = (a.rotation.inverse() * b.rotation).scaled_axis();
    let dc = a.centre() - b.centre();
    Vector6::new(w.x, w.y, w.z, dc.x, dc.y, dc.z)
}

/// Mahalanobis distance² of `diff` under `cov` with floors (m, rad) added on the diagonal; None
/// when the sum is singular.
pub fn mahalanobis2(diff: &Vector6<f64>, cov: &Matrix6<f64>, floor_m: f64, floor_rad: f64) -> Option<f64> {
    let mut c = *cov;
    for i in 0..3 {
        c[(i, i)] += floor_rad * floor_rad;
        c[(i + 3, i + 3)] += floor_m * floor_m;
    }
    let inv = c.try_inverse()?;
    let d2 = (diff.transpose() * inv * diff)[(0, 0)];
    d2.is_finite().then_some(d2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn pose(yaw: f64, t: [f64; 3]) -> CamFromWorld {
        CamFromWorld::new(UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw), Vector3::from(t))
    }

    #[test]
    fn camera_pose_is_the_composition() {
        // Odometry frame turned 90° and shifted 10 m east in the map; a camera 2 m along odom x.
        let a = Anchor { map_from_odom: pose(std::f64::consts::FRAC_PI_2, [10.0, 0.0, 0.0]), covariance: Matrix6::identity() * 1e-4, time_s: 0.0, path_m: 0.0, num_inliers: 100 };
        let cam_from_odom = inverse(&pose(0.0, [2.0, 0.0, 0.0]));
        let (cam_from_map, cov) = a.camera_pose(&cam_from_odom);
        // odom x is map north: the camera stands at (10, 2, 0).
        assert!((cam_from_map.centre() - Vector3::new(10.0, 2.0, 0.0)).norm() < 1e-12);
        // A yaw uncertainty moves the camera 2 m away from the odometry origin sideways: σ_x
        // gains 2·σ_yaw (1e-2 rad → 2 cm).
        assert!((cov[(3, 3)] - (1e-4 + 4.0 * 1e-4)).abs() < 1e-12, "{}", cov[(3, 3)]);
        assert!((cov[(4, 4)] - 1e-4).abs() < 1e-12);
    }

    #[test]
    fn drift_grows_the_prior() {
        let a = Anchor { map_from_odom: pose(0.0, [0.0; 3]), covariance: Matrix6::zeros(), time_s: 0.0, path_m: 0.0, num_inliers: 0 };
        let c = a.grown(60.0, 50.0, &DriftModel { translation_per_m: 0.01, yaw_deg_per_min: 1.0 });
        assert!((c[(3, 3)].sqrt() - 0.5).abs() < 1e-12);
        assert!((c[(2, 2)].sqrt().to_degrees() - 1.0).abs() < 1e-9);
        assert_eq!(c[(0, 0)], 0.0);
    }

    #[test]
    fn difference_and_distance() {
        let a = pose(0.01, [1.0, 0.0, 0.0]);
        let b = pose(0.0, [1.0, 0.0, 0.0]);
        let d = pose_difference(&a, &b);
        // Same centre up to the rotation's effect on C = −Rᵀt.
        assert!((d.fixed_rows::<3>(0).norm() - 0.01).abs() < 1e-9);
        let d2 = mahalanobis2(&d, &Matrix6::zeros(), 0.1, 0.01).unwrap();
        assert!(d2 > 0.5 && d2 < 2.0 + 1e-6, "{d2}");
        assert_eq!(mahalanobis2(&Vector6::zeros(), &Matrix6::zeros(), 0.0, 0.0), None);
    }
}
