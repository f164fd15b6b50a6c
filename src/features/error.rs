//! Typed errors of the features stage.
use std::path::PathBuf;

/// Why an image was refused before it reached the network.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    #[error("the image is empty (0 bytes)")]
    Empty,
    #[error("not a JPEG or PNG file (unrecognised signature)")]
    UnknownFormat,
    #[error("{0} images are not supported")]
    UnsupportedFormat(String),
    /// The container's structure is broken: truncated, corrupt, or without a size header.
    #[error("{0}")]
    Malformed(String),
    #[error("{width}x{height} has no pixels")]
    NoPixels { width: u32, height: u32 },
    #[error("image is {width}x{height} = {:.1} MP; at most {:.1} MP are allowed", *pixels as f64 / 1e6, *max_pixels as f64 / 1e6)]
    TooManyPixels { width: u32, height: u32, pixels: u64, max_pixels: u64 },
    #[error("image is {width}x{height}; both sides must be at least {min_side} pixels")]
    TooSmall { width: u32, height: u32, min_side: u32 },
    #[error("image data is corrupt or truncated: {0}")]
    Decode(String),
}

/// Errors of the runtime, the network and the queue.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("ONNX Runtime library not found (looked in: {searched}). Run `bash scripts/setup.sh` to install it into third_party/onnxruntime/, or set ORT_DYLIB_PATH to a libonnxruntime.so {version}")]
    RuntimeNotFound { searched: String, version: &'static str },
    #[error("ORT_DYLIB_PATH={0} does not exist; point it at libonnxruntime.so, or unset it and run `bash scripts/setup.sh`")]
    DylibPathMissing(PathBuf),
    #[error("ONNX Runtime at {path} is version {found}, but sensloc is built for {expected}.x; run `bash scripts/setup.sh` to install the pinned version")]
    RuntimeVersion { path: PathBuf, found: String, expected: &'static str },
    #[error("could not load ONNX Runtime from {path}: {message}")]
    RuntimeLoad { path: PathBuf, message: String },
    #[error("model file {path} not found or unreadable: {message}")]
    ModelFile { path: PathBuf, message: String },
    #[error("model {path} has the wrong inputs or outputs: {message}")]
    ModelShape { path: PathBuf, message: String },
    #[error("ONNX Runtime unavailable: {0}")]
    Runtime(String),
    #[error("ONNX Runtime error: {0}")]
    Ort(String),
    #[error("invalid network input: {0}")]
    BadInput(String),
    #[error("feature queue is full ({capacity} requests in flight); retry later")]
    Overloaded { capacity: usize },
    #[error("feature queue has shut down")]
    QueueClosed,
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Image(#[from] ImageError),
}

impl<R> From<ort::Error<R>> for FeatureError {
    fn from(e: ort::Error<R>) -> Self {
        FeatureError::Ort(e.message().to_string())
    }
}
