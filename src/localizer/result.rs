//! The answer to one query: the `LocalizeResult` schema shared by the library, the CLI, HTTP
//! JSON and (mirrored) gRPC. Field names are the proto's JSON names.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Status {
    Localized,
    NotLocalized,
}

/// Why a query was not localized. A wrong pose reported as localized is the worst outcome, so
/// each failure mode has its own name instead of a silent fallback pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Reason {
    /// The GPS position is outside every map's coverage.
    NoMapCoverage,
    /// Retrieval found no reference image (or the sub-map was empty).
    NoCandidates,
    /// Fewer 2D-3D matches than the minimal sample needs.
    TooFewMatches,
    /// RANSAC found no pose with enough inliers.
    PoseNotFound,
    /// A pose was found, but its predicted accuracy is outside the configured limits.
    LowConfidence,
    /// Fused results only: the client's odometry reported limited tracking, so this frame is
    /// not fused and the sequence starts over.
    TrackingLimited,
}

/// A rigid transform; `rotation_wxyz` is a unit quaternion written w, x, y, z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rigid {
    pub rotation_wxyz: [f64; 4],
    pub translation: [f64; 3],
}

/// The camera's geodetic pose. Heading: optical axis azimuth clockwise from true north; pitch:
/// elevation of the optical axis above the horizon; roll: rotation about it (positive clockwise
/// as seen from behind the camera), all in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoPose {
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    pub heading_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
}

/// 1-σ (68 %) accuracies predicted from the pose covariance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Accuracy {
    pub horizontal_m: f64,
    pub vertical_m: f64,
    pub heading_deg: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct InlierStats {
    pub num_matches: usize,
    pub num_inliers: usize,
    pub inlier_ratio: f64,
    pub median_reproj_error_px: f64,
    pub ransac_trials: usize,
    pub gravity_rejected: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RetrievalInfo {
    /// References inside the GPS radius, then also inside the axis gate.
    pub num_in_radius: usize,
    pub num_gated: usize,
    /// The gate outcome: UNGATED, GATED, WIDENED or FELL_BACK.
    pub gate: String,
    pub fell_back: bool,
    /// Names of the chosen references, best first.
    pub reference_ids: Vec<String>,
    pub num_submap_points: usize,
    /// Points of the chosen references outside the prior frustum, left out of the sub-map.
    #[serde(default)]
    pub num_pruned_points: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocalizeResult {
    pub status: Status,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<Reason>,
    /// The map used, with its content version (the bundle's checksum prefix).
    pub map: String,
    pub map_version: String,
    /// The server's map-set generation that answered (1 at start-up, +1 per hot reload);
    /// 0, and left out, outside the server.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub map_generation: u64,
    /// The matcher whose correspondences gave this result ("direct", "lighterglue",
    /// "direct+lighterglue"); empty, and left out, when no matcher ran.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub matcher: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cam_from_world: Option<Rigid>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub world_from_cam: Option<Rigid>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub geo: Option<GeoPose>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy: Option<Accuracy>,
    pub inliers: InlierStats,
    pub retrieval: RetrievalInfo,
    /// Milliseconds per stage, plus `total`.
    pub timing_ms: BTreeMap<String, f64>,
    /// The capture time echoed from the request, so the pose is tied to its frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub capture_time: Option<String>,
    /// RANSAC's pose whether or not the decision trusted it, for evaluation (the risk of a
    /// decision rule is measured on the poses it refused too). Never sent to clients.
    #[serde(skip)]
    pub candidate: Option<Rigid>,
    /// The pose from the sequence's anchor, when the request carried odometry.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fused: Option<FusedPose>,
    /// HTTP: the state to send with the next frame of the sequence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fusion_state: Option<String>,
}

/// The frame's pose from `map_from_odom`, estimated over the sequence's recent frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusedPose {
    pub status: Status,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<Reason>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cam_from_world: Option<Rigid>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub world_from_cam: Option<Rigid>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub geo: Option<GeoPose>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy: Option<Accuracy>,
    /// X_map = R·X_odom + t (odometry frame z up, as the server converts it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map_from_odom: Option<Rigid>,
    /// 6×6 row-major covariance of [rotation (rad, map axes), translation (m)]; empty without
    /// an anchor.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub map_from_odom_covariance: Vec<f64>,
    pub frames_used: usize,
    pub num_inliers: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agreed: Option<bool>,
    pub solve_ms: f64,
}

impl LocalizeResult {
    /// NOT_LOCALIZED for `reason` on `map` (empty: no map), with nothing else filled in.
    pub fn not_localized(reason: Reason, map: &str, map_version: &str) -> Self {
        Self {
            status: Status::NotLocalized,
            reason: Some(reason),
            map: map.to_string(),
            map_version: map_version.to_string(),
            map_generation: 0,
            matcher: String::new(),
            cam_from_world: None,
            world_from_cam: None,
            geo: None,
            accuracy: None,
            inliers: InlierStats::default(),
            retrieval: RetrievalInfo::default(),
            timing_ms: BTreeMap::new(),
            capture_time: None,
            candidate: None,
            fused: None,
            fusion_state: None,
        }
    }
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}
