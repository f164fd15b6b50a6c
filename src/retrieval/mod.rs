//! Sensor-guided retrieval (SensLoc §3.2): gate the reference images by the GPS position and
//! the compass/gravity axis, rank the survivors by global-descriptor similarity, keep the top k,
//! and gather the 3-D points they observe into the sub-map, less those outside the prior frustum.

pub mod frustum;
pub mod gate;
pub mod rank;

pub use frustum::PriorFrustum;
pub use gate::{sensor_gate, GateOutcome, Gated};
pub use rank::{rank_top_k, sub_map};
