//! The knobs of sequence fusion, with the defaults chosen on the development benchmark's
//! calibration half (docs/eval.md, "Sequences").

use serde::{Deserialize, Serialize};

/// How VIO drifts between two frames: the anchor of an earlier frame is this much less certain
/// for a later one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DriftModel {
    /// Translation drift per metre travelled (ARKit/ARCore: about 1 %).
    pub translation_per_m: f64,
    /// Yaw drift, degrees per minute.
    pub yaw_deg_per_min: f64,
}

impl Default for DriftModel {
    fn default() -> Self {
        Self { translation_per_m: 0.01, yaw_deg_per_min: 1.0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FusionConfig {
    /// Frames in the window, the current one included; those that leave it live on in the
    /// marginal, the window's prior.
    pub max_frames: usize,
    /// Frames older than this (odometry clock, seconds) leave the window.
    pub max_age_s: f64,
    /// Frames further than this along the odometry path leave the window: drift grows with
    /// distance, and a window longer than a street block gains little.
    pub max_path_m: f64,
    /// The most confident correspondences each frame contributes.
    pub max_matches_per_frame: usize,
    /// Fewest inliers, over the window and the frame last folded into the marginal, of a
    /// LOCALIZED fused pose.
    pub min_inliers: usize,
    /// σ of the odometry's tilt against true gravity (degrees).
    pub tilt_sigma_deg: f64,
    pub drift: DriftModel,
    /// A frame's own pose agrees with the earlier frames' prediction when the Mahalanobis distance of their
    /// difference (both covariances, inflated by `agreement_inflation`) is under this:
    /// χ²₆ at 99.9 %.
    pub agreement_chi2: f64,
    /// Scale on the standard deviations of that test, chosen on the calibration walk as the one
    /// whose distances come closest to χ²₆'s (docs/eval.md, "Sequences"), not below 1. The
    /// single-frame accuracy's inflation is larger: it covers a pose's error alone, while the
    /// prediction's covariance here already holds the drift.
    pub agreement_inflation: f64,
    /// Floors on the agreement test's standard deviations (m, degrees): covariances from a few
    /// hundred correlated matches are optimistic.
    pub agreement_floor_m: f64,
    pub agreement_floor_deg: f64,
    /// The marginal of the frames that left the window (or a client's `fusion_state`), its
    /// covariance grown by the drift, as the window's prior.
    pub use_prior: bool,
    /// Odometry drift is one error shared by all of an earlier frame's points, so that frame
    /// weighs as one pose with that error, not as its points with independent noise.
    pub shared_drift: bool,
    /// A `fusion_state` older than this is refused (seconds).
    pub state_max_age_s: f64,
}

impl Default for FusionConfig {
    fn default() -> Self {
        Self {
            max_frames: 2,
            max_age_s: 120.0,
            max_path_m: 60.0,
            max_matches_per_frame: 400,
            min_inliers: 50,
            tilt_sigma_deg: 0.5,
            drift: DriftModel::default(),
            agreement_chi2: 22.46,
            agreement_inflation: 1.0,
            agreement_floor_m: 0.1,
            agreement_floor_deg: 0.5,
            use_prior: true,
            shared_drift: true,
            state_max_age_s: 600.0,
        }
    }
}
