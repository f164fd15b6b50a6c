//! A frame of a sequence: the single-frame pipeline, then fusion with the frames before it
//! when the request carries odometry. gRPC streams keep their [`Window`]; stateless calls
//! (HTTP, unary gRPC) resume it from the client's signed `fusion_state` and get the next one.

use super::result::{FusedPose, LocalizeResult, Rigid};
use super::{fill_pose, LocalizeError, Localizer, QueryOptions};
use crate::fusion::state::{now_unix_s, FusionState, StateError};
use crate::fusion::{FrameInput, Fused, FusionError, Window};
use crate::pose::CamFromWorld;
use crate::sensor::ValidatedRequest;

impl Localizer {
    /// The pipeline on one frame, fused with `window` when the request carries odometry.
    /// `stateless`: resume the window from the request's `fusion_state` and answer with the
    /// next one.
    pub fn localize_in_sequence(&self, image: &[u8], req: ValidatedRequest, opts: &QueryOptions, window: &mut Window, stateless: bool) -> Result<LocalizeResult, LocalizeError> {
        let Some(odometry) = req.odometry.clone() else {
            return self.localize_validated(image, req, opts);
        };
        let token = req.fusion_state.clone();
        let frame = self.localize_frame(image, req, opts)?;
        let mut result = frame.result;
        // Outside every map there is nothing to anchor to.
        let Some(map) = self.maps.by_id(&result.map) else { return Ok(result) };
        let now = now_unix_s();
        if let Some(t) = token.filter(|_| window.is_empty()) {
            let state = FusionState::open(&t, &self.fusion_key, map.map.id(), &map.version, now, self.cfg.fusion.state_max_age_s).map_err(state_error)?;
            *window = Window::from_state(&state).ok_or_else(|| state_error(StateError::NonFinite { field: "pose" }))?;
        }
        let time_s = odometry.timestamp_s.unwrap_or(now);
        let input = FrameInput { time_s, odometry: &odometry.odometry, matches: frame.matches.as_ref(), reproj_threshold_px: frame.reproj_threshold_px, gps: frame.gps };
        let fused = window.fuse(&input, &self.cfg.fusion, &self.cfg.decision).map_err(|e| match e {
            FusionError::Odometry(o) => LocalizeError::validation(
                "odometry",
                o.to_string(),
                "odometry that moves plausibly from the sequence's previous frame; after a reset send a new session_id (and no fusion_state)",
            ),
        })?;
        result.fused = Some(fused_pose(&fused, &map.map));
        if stateless {
            result.fusion_state = window.to_state(map.map.id(), &map.version, now).map(|s| s.seal(&self.fusion_key));
        }
        Ok(result)
    }
}

fn fused_pose(f: &Fused, map: &crate::map::Map) -> FusedPose {
    let mut p = FusedPose {
        status: f.status,
        reason: f.reason,
        cam_from_world: None,
        world_from_cam: None,
        geo: None,
        accuracy: f.accuracy,
        map_from_odom: f.anchor.as_ref().map(|a| rigid(&a.map_from_odom)),
        map_from_odom_covariance: f.anchor.as_ref().map(|a| a.covariance.transpose().iter().copied().collect()).unwrap_or_default(),
        frames_used: f.frames_used,
        num_inliers: f.num_inliers,
        agreed: f.agreed,
        solve_ms: f.solve_ms,
    };
    if let (super::Status::Localized, Some(pose)) = (f.status, f.cam_from_map) {
        // The same fields as a single-frame answer, filled the same way.
        let mut r = LocalizeResult::not_localized(super::Reason::PoseNotFound, "", "");
        fill_pose(&mut r, &pose, map);
        p.cam_from_world = r.cam_from_world;
        p.world_from_cam = r.world_from_cam;
        p.geo = r.geo;
    }
    p
}

fn rigid(p: &CamFromWorld) -> Rigid {
    Rigid { rotation_wxyz: p.to_wxyz(), translation: p.translation.into() }
}

fn state_error(e: StateError) -> LocalizeError {
    LocalizeError::validation("fusion_state", e.to_string(), "the fusion_state of this sequence's latest answer, unchanged; or none to start a new sequence")
}
