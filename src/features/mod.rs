//! Learned local features: XFeat through ONNX Runtime.
//!
//! `check_image` → `decode_image` → `preprocess` → `XFeat::run` (or the batching `FeatureQueue`)
//! → `DenseFeatures` (coarse 1/8-scale descriptors for direct 2D-3D matching, the keypoint heatmap
//! and reliability). Every coordinate handed out is in the ORIGINAL upright image's pixels,
//! COLMAP convention (pixel centres at +0.5).
//!
//! Runtime: ONNX Runtime {`runtime::ORT_VERSION`} loaded at run time (`bash scripts/setup.sh`
//! installs it into third_party/onnxruntime/; `ORT_DYLIB_PATH` overrides).
//!
//! GPU: build with `--features cuda`, install the GPU runtime with `bash scripts/setup.sh --gpu`
//! (the `onnxruntime-gpu` wheel of the same version; it needs the CUDA 12 and cuDNN 9 runtime
//! libraries on the loader path, e.g. `pip install nvidia-cudnn-cu12 nvidia-cublas-cu12` in
//! .venv-gpu and their lib folders in LD_LIBRARY_PATH), then run with
//! `ORT_DYLIB_PATH=third_party/onnxruntime-gpu/libonnxruntime.so` and
//! `RuntimeConfig { target: ExecutionTarget::Cuda { device_id: 0 }, .. }` (bench: `--cuda`). When
//! the library has no CUDA provider, or registering it fails, sessions run on CPU with a warning
//! and `XFeat::execution_target()` reports `Cpu`. GPU check:
//! `cargo test --release --features cuda --test features_cuda -- --nocapture`.

pub mod dense;
pub mod error;
pub mod exif;
pub mod image_check;
pub mod keypoints;
pub mod low_light;
pub mod preprocess;
pub mod queue;
pub mod runtime;
pub mod xfeat;

pub use self::dense::{DenseFeatures, DESC_DIM};
pub use self::error::{FeatureError, ImageError};
pub use self::keypoints::{Keypoint, KeypointConfig};
pub use self::image_check::{check_image, ImageHeader, ALLOWED_IMAGES};
pub use self::exif::{ExifGps, ExifInfo, FocalSource};
pub use self::preprocess::{decode_image, decode_image_for, preprocess, ImageLimits, NetInput, UprightImage, DEFAULT_LONG_SIDE};
pub use self::queue::{BatchInfo, Extracted, FeatureQueue, QueueConfig, QueueObserver, Ticket};


pub use self::runtime::{ExecutionTarget, RuntimeConfig, ORT_VERSION};
pub use self::xfeat::XFeat;
