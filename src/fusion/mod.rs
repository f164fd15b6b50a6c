//! Sequence localization: the client's visual-inertial odometry anchored in the map.
//!
//! Each frame may carry its pose in the client's gravity-aligned odometry frame ([`odometry`]).
//! The 2D-3D matches of a window of recent frames are placed in that frame through their known
//! `odom_from_cam` and one `map_from_odom` is estimated for all of them with the generalized
//! gravity-aware solver in LO-RANSAC (`pose::generalized`). gRPC keeps the window inside the
//! stream; HTTP clients carry the anchor between requests in a signed [`state`] blob.

pub mod anchor;
pub mod config;
pub mod odometry;
pub mod state;
pub mod window;

pub use anchor::Anchor;
pub use config::{DriftModel, FusionConfig};
pub use window::{FrameInput, Fused, FusionError, Window};

#[cfg(test)]
mod tests;
