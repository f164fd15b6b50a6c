//! The LOCALIZED decision and the reported accuracy. A wrong pose reported as localized is the
//! worst outcome, so a pose must clear every test here; the defaults were chosen on the
//! development benchmark's calibration half (docs/eval.md, "Night").

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::result::{Accuracy, Reason};
use crate::pose::AbsolutePoseResult;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DecisionConfig {
    /// Minimum RANSAC inliers, and inliers / matches.
    pub min_inliers: usize,
    pub min_inlier_ratio: f64,
    /// Factor on the covariance's standard deviations: its residuals are not independent (map
    /// points and matched cells carry correlated errors), so JᵀJ alone is over-confident.
    pub accuracy_inflation: f64,
    /// Largest predicted 1-σ horizontal / vertical error (m) and heading error (deg).
    pub max_horizontal_m: f64,
    pub max_vertical_m: f64,
    pub max_heading_deg: f64,
    /// The pose's camera centre may lie at most this many GPS gate radii from the GPS fix.
    pub max_gps_offset_radii: f64,
}

impl Default for DecisionConfig {
    fn default() -> Self {
        Self {
            min_inliers: 50,
            min_inlier_ratio: 0.25,
            accuracy_inflation: 3.0,
            max_horizontal_m: 1.0,
            max_vertical_m: 1.0,
            max_heading_deg: 5.0,
            max_gps_offset_radii: 2.0,
        }
    }
}

/// 68 % accuracies from the pose covariance ([ω world-frame rad, C m]), inflated by
/// `inflation`. Horizontal: the radius of the 68 % circle of an isotropic 2-D Gaussian with the
/// same mean variance (1.515 σ).
pub fn accuracy(pose: &AbsolutePoseResult, inflation: f64) -> Option<Accuracy> {
    accuracy_from_covariance(&pose.covariance?, inflation)
}

/// `accuracy` of any [ω, C] covariance (a fused pose's too).
pub fn accuracy_from_covariance(covariance: &nalgebra::Matrix6<f64>, inflation: f64) -> Option<Accuracy> {
    let c = covariance * (inflation * inflation);
    let (vx, vy, vz) = (c[(3, 3)], c[(4, 4)], c[(5, 5)]);
    let horizontal_m = 1.515 * ((vx + vy) / 2.0).sqrt();
    let acc = Accuracy { horizontal_m, vertical_m: vz.sqrt(), heading_deg: c[(2, 2)].sqrt().to_degrees() };
    [acc.horizontal_m, acc.vertical_m, acc.heading_deg].iter().all(|v| v.is_finite()).then_some(acc)
}

/// None when the pose is trusted, else the reason it is not.
pub fn judge(
    cfg: &DecisionConfig,
    num_inliers: usize,
    num_matches: usize,
    accuracy: Option<&Accuracy>,
    centre: &Vector3<f64>,
    gps: Option<(Vector3<f64>, f64)>,
) -> Option<Reason> {
    if num_inliers < cfg.min_inliers || (num_inliers as f64) < cfg.min_inlier_ratio * num_matches as f64 {
        return Some(Reason::PoseNotFound);
    }
    let Some(a) = accuracy else { return Some(Reason::LowConfidence) };
    if a.horizontal_m > cfg.max_horizontal_m || a.vertical_m > cfg.max_vertical_m || a.heading_deg > cfg.max_heading_deg {
        return Some(Reason::LowConfidence);
    }
    if let Some((p, radius)) = gps {
        if (centre.xy() - p.xy()).norm() > cfg.max_gps_offset_radii * radius {
            return Some(Reason::LowConfidence);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn acc(h: f64) -> Accuracy {
        Accuracy { horizontal_m: h, vertical_m: 0.1, heading_deg: 0.5 }
    }

    #[test]
    fn each_test_can_refuse() {
        let cfg = DecisionConfig::default();
        let c = Vector3::new(0.0, 0.0, 1.5);
        assert_eq!(judge(&cfg, 60, 100, Some(&acc(0.1)), &c, None), None);
        assert_eq!(judge(&cfg, cfg.min_inliers - 1, 100, Some(&acc(0.1)), &c, None), Some(Reason::PoseNotFound));
        // 60 inliers of 300 matches is under the 25 % ratio.
        assert_eq!(judge(&cfg, 60, 300, Some(&acc(0.1)), &c, None), Some(Reason::PoseNotFound));
        assert_eq!(judge(&cfg, 60, 100, Some(&acc(1.1)), &c, None), Some(Reason::LowConfidence));
        assert_eq!(judge(&cfg, 60, 100, None, &c, None), Some(Reason::LowConfidence));
        // 45 m from a GPS fix with a 20 m gate: more than two radii away.
        let far = Some((Vector3::new(45.0, 0.0, 0.0), 20.0));
        assert_eq!(judge(&cfg, 60, 100, Some(&acc(0.1)), &c, far), Some(Reason::LowConfidence));
        assert_eq!(judge(&cfg, 60, 100, Some(&acc(0.1)), &c, Some((Vector3::new(30.0, 0.0, 0.0), 20.0))), None);
    }
}
