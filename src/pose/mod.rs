//! Camera models, minimal solvers, robust estimation and refinement.
//!
//! # API used by the localizer
//! - [`camera::Camera`] (`Camera::new(model, width, height, params)` validates the COLMAP
//!   parameters): `project`, `project_with_jacobian`, `unproject` (normalized ray (x, y, 1),
//!   undistorted), `bearing` (unit ray), `pixel_to_normalized`. Pixels use COLMAP's convention
//!   (centre of the top-left pixel at (0.5, 0.5)), the same as COLMAP's cx, cy.
//! - [`CamFromWorld`]: X_cam = R·X_world + t, quaternion w, x, y, z; `centre()`.
//! - [`estimate_absolute_pose`]`(points2d, points3d, &camera, gravity_cam, &opts)` with
//!   `gravity_cam: Option<(down_in_camera, sigma_deg)>` and [`AbsolutePoseOptions`] (mode
//!   [`PoseMode::P3p`] / [`PoseMode::P3pGravity`] / [`PoseMode::Up2p`], threshold in px, τ_ε in
//!   degrees (default 2), RANSAC trials/confidence/seed, refinement). Returns
//!   [`AbsolutePoseResult`]: pose, inlier mask, [`AbsolutePoseStats`], and a 6×6 covariance of
//!   [ω (rad, world-frame rotation perturbation), C (m, camera centre)], with
//!   `position_std_m()` and `rotation_std_deg()`.
//! - [`estimate_generalized_pose`]`(&[RigFrame], &[RigObservation], &opts)`: one z-up
//!   `rig_from_world` for frames with known `cam_from_rig` (tilt σ, optional [`PosePrior`]);
//!   [`GeneralizedPoseResult`] has inliers per frame and the same [ω, C] covariance.
//! - [`ugp2p::ugp2p`]`(origins, dirs, world_points, &mut out)`: upright generalized 2-point solver.
//!
//! # Choices
//! - Solvers work on undistorted unit bearings; scoring and refinement measure the error in the
//!   undistorted normalized image plane scaled by (fx, fy) — the pixel error for pinhole models
//!   (see [`refine`]).
//! - The RANSAC loop ([`ransac::lo_ransac`]) knows nothing about poses; the estimator
//!   ([`absolute`]) implements [`ransac::RansacProblem`].

// `!(x > a)` is deliberate throughout: it is also true for NaN, which must be rejected.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod absolute;
pub mod camera;
pub mod p3p;
pub mod ransac;
pub mod refine;
pub mod rotation;
pub mod generalized;
pub mod ugp2p;
pub mod up2p;
pub(crate) mod upright;

#[cfg(test)]
pub(crate) mod test_util;

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

pub use absolute::{
    estimate_absolute_pose, polish_absolute_pose, AbsolutePoseOptions, AbsolutePoseResult, AbsolutePoseStats, PoseError, PoseMode,
};
pub use camera::{Camera, CameraError, CameraModel};
pub use generalized::{
    estimate_generalized_pose, GeneralizedPoseOptions, GeneralizedPoseResult, PosePrior, RigFrame, RigObservation,
};

/// A pose as a plain rotation matrix and translation (the solvers' and RANSAC's model type).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtPose {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

/// Camera-from-world pose: X_cam = rotation · X_world + translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CamFromWorld {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl CamFromWorld {
    pub fn new(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self { rotation, translation }
    }

    /// From a quaternion `[w, x, y, z]` (normalized) and a translation; `None` if invalid.
    pub fn from_wxyz(q: [f64; 4], t: [f64; 3]) -> Option<Self> {
        let rotation = rotation::quat_from_wxyz(q)?;
        let translation = Vector3::from(t);
        translation.iter().all(|v| v.is_finite()).then_some(Self { rotation, translation })
    }

    /// Quaternion `[w, x, y, z]` (w ≥ 0).
    pub fn to_wxyz(&self) -> [f64; 4] {
        rotation::quat_to_wxyz(&self.rotation)
    }

    /// Camera centre in the world frame, C = −Rᵀ t.
    pub fn centre(&self) -> Vector3<f64> {
        -(self.rotation.inverse() * self.translation)
    }

    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.rotation.to_rotation_matrix().into_inner()
    }

    /// Maps a world point into the camera frame.
    pub fn transform(&self, x_world: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * x_world + self.translation
    }

    /// Predicted gravity ("down") in the camera frame, R·(0, 0, −1).
    pub fn gravity_cam(&self) -> Vector3<f64> {
        self.rotation * rotation::WORLD_DOWN
    }

    /// From a rotation matrix (projected onto SO(3)) and a translation.
    pub fn from_rt(p: &RtPose) -> Self {
        Self { rotation: rotation::orthonormalize(&p.r), translation: p.t }
    }

    pub fn to_rt(&self) -> RtPose {
        RtPose { r: self.rotation_matrix(), t: self.translation }
    }
}
