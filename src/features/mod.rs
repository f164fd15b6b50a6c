//! Learned local features: XFeat through ONNX Runtime.
//!
//! `decode_image` → `preprocess` → `XFeat::run` (or the batching `FeatureQueue`) → `DenseFeatures`
//! (coarse 1/8-scale descriptors for direct 2D-3D matching, the keypoint heatmap and reliability),
//! and `keypoints::detect` for sparse sub-pixel keypoints. Every coordinate handed out is in the
//! ORIGINAL upright image's pixels, COLMAP convention (pixel centres at +0.5).


pub mod bench;
pub mod dense;
pub mod error;
pub mod exif;
pub mod keypoints;
pub mod preprocess;
pub mod queue;


pub mod runtime;
pub mod xfeat;

pub use self::dense::{DenseFeatures, DESC_DIM};
pub use self::error::{FeatureError, ImageError};
pub use self::exif::{ExifGps, ExifInfo, FocalSource};
pub use self::keypoints::{detect_keypoints, Keypoint, KeypointConfig};
pub use self::preprocess::{decode_image, preprocess, ImageLimits, NetInput, UprightImage, DEFAULT_LONG_SIDE};
pub use self::queue::{BatchInfo, Extracted, FeatureQueue, QueueConfig, QueueObserver, Ticket};


pub use self::runtime::{ExecutionTarget, RuntimeConfig, ORT_VERSION};
pub use self::xfeat::XFeat;
