//! Finding and loading the pinned ONNX Runtime library (ort `load-dynamic`), and session options.
//!
//! Lookup order: `ORT_DYLIB_PATH`; else `third_party/onnxruntime/libonnxruntime.so` under the
//! executable's folder or its ancestors, the current directory or its ancestors, or the crate
//! root this binary was built from. `bash scripts/setup.sh` installs the library there.
use std::ffi::CStr;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};

use super::error::FeatureError;

/// The ONNX Runtime release this code is built and tested for (ort's `api-31`); keep in sync
/// with `ORT_VERSION` in scripts/setup.sh.
pub const ORT_VERSION: &str = "1.31.1";
/// Major.minor that must match; patch releases are accepted.
const ORT_MAJOR_MINOR: &str = "1.31.";
const LIB_NAME: &str = "libonnxruntime.so";
const LIB_DIR: &str = "third_party/onnxruntime";

/// Where a session runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ExecutionTarget {
    #[default]
    Cpu,
    /// CUDA execution provider (cargo feature `cuda` + the onnxruntime-gpu library); falls back
    /// to CPU with a warning when unavailable.
    Cuda { device_id: i32 },
}

/// Session options shared by every XFeat session.
#[derive(Clone, Debug)]
pub struct RuntimeConfig {
    /// Intra-op threads (the convolution thread pool). 0 = ONNX Runtime's default (all cores).
    pub intra_threads: usize,
    pub target: ExecutionTarget,
    /// Let idle pool threads spin between parallel sections. Off by default: on a busy machine
    /// (and in the server, where matching and RANSAC share the cores) spinning workers steal the
    /// CPU the other threads need; measured 640x480 2 threads under load 7-9: 143-162 ms with
    /// spinning vs 73-98 ms without. On an idle machine spinning gains a few percent at most.
    pub spinning: bool,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig { intra_threads: 2, target: ExecutionTarget::Cpu, spinning: false }
    }
}

/// The loaded library.
#[derive(Clone, Debug)]
pub struct RuntimeInfo {
    pub path: PathBuf,
    pub version: String,
}

struct Loaded {
    info: RuntimeInfo,
    env: ort::environment::Environment,
}

static RUNTIME: OnceLock<Result<Loaded, String>> = OnceLock::new();

/// Folders where the project's files (the runtime, the model) are looked for, in order: the
/// executable's ancestors, the current directory's ancestors, the source tree it was built from.
pub fn search_roots() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).take(5).map(Path::to_path_buf));
    }
    if let Ok(cwd) = std::env::current_dir() {
        roots.extend(cwd.ancestors().take(4).map(Path::to_path_buf));
    }
    roots.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    roots
}

/// Candidate library paths in lookup order (`ORT_DYLIB_PATH` excluded).
pub fn library_candidates() -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = Vec::new();
    for r in search_roots() {
        let p = r.join(LIB_DIR).join(LIB_NAME);
        if !out.contains(&p) {
            out.push(p);
        }
    }
    out
}

/// Resolves the library path without loading it.
pub fn find_library() -> Result<PathBuf, FeatureError> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|s| !s.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() { Ok(p) } else { Err(FeatureError::DylibPathMissing(p)) };
    }
    let cands = library_candidates();
    cands.iter().find(|p| p.is_file()).cloned().ok_or_else(|| FeatureError::RuntimeNotFound {
        searched: cands.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
        version: ORT_VERSION,
    })
}

/// Reads `OrtGetApiBase()->GetVersionString()` of a library file.
fn library_version(path: &Path) -> Result<String, FeatureError> {
    let load_err = |m: String| FeatureError::RuntimeLoad { path: path.to_path_buf(), message: m };
    // SAFETY: loading ONNX Runtime runs its (trusted) initialisers; the symbol has the C ABI
    // declared by ort-sys, and the returned string is static inside the library, copied before
    // the handle drops (ort keeps its own handle, so the library stays mapped anyway).
    unsafe {
        let lib = libloading::Library::new(path).map_err(|e| load_err(e.to_string()))?;
        let get_base: libloading::Symbol<unsafe extern "system" fn() -> *const ort::sys::OrtApiBase> =
            lib.get(b"OrtGetApiBase").map_err(|_| load_err("no OrtGetApiBase symbol: not an ONNX Runtime library".into()))?;
        let base = get_base();
        if base.is_null() {
            return Err(load_err("OrtGetApiBase returned null".into()));
        }
        let v = ((*base).GetVersionString)();
        if v.is_null() {
            return Err(load_err("GetVersionString returned null".into()));
        }
        Ok(CStr::from_ptr(v).to_string_lossy().into_owned())
    }
}

/// Finds, version-checks and initialises ONNX Runtime once per process.
pub fn init_runtime() -> Result<RuntimeInfo, FeatureError> {
    loaded().map(|l| l.info.clone())
}

fn loaded() -> Result<&'static Loaded, FeatureError> {
    let r = RUNTIME.get_or_init(|| {
        let load = || -> Result<Loaded, FeatureError> {
            let path = find_library()?;
            let version = library_version(&path)?;
            if !version.starts_with(ORT_MAJOR_MINOR) {
                return Err(FeatureError::RuntimeVersion { path, found: version, expected: ORT_VERSION });
            }
            let env = ort::init_from(&path).map_err(|e| FeatureError::RuntimeLoad { path: path.clone(), message: e.to_string() })?;
            let env = env.with_name("sensloc").with_telemetry(false).build()?;
            // ORT's INFO log (arena growth etc.) would flood the server log; keep warnings.
            env.set_log_level(ort::logging::LogLevel::Warning);
            tracing::debug!(path = %path.display(), %version, "ONNX Runtime loaded");
            Ok(Loaded { info: RuntimeInfo { path, version }, env })
        };
        load().map_err(|e| e.to_string())
    });
    // The first failure is cached: ONNX Runtime can be initialised only once per process.
    r.as_ref().map_err(|m| FeatureError::Runtime(m.clone()))
}

/// A session builder with the project's CPU tuning: full graph optimisation, fixed intra-op
/// pool, sequential execution (XFeat is a chain), memory-pattern planning (re-planned per shape).
/// Returns the builder and the target actually registered (CPU after a CUDA fallback). Other
/// ONNX models of sensloc should start from this builder too (one environment per process).
pub fn session_builder(cfg: &RuntimeConfig) -> Result<(SessionBuilder, ExecutionTarget), FeatureError> {
    let b = ort::session::Session::builder(&loaded()?.env)?
        .with_optimization_level(GraphOptimizationLevel::All)?
        .with_intra_threads(cfg.intra_threads)?
        .with_inter_threads(1)?
        .with_parallel_execution(false)?
        .with_memory_pattern(true)?
        .with_intra_op_spinning(cfg.spinning)?;
    register_target(b, cfg.target)
}

#[cfg(feature = "cuda")]
fn register_target(mut b: SessionBuilder, target: ExecutionTarget) -> Result<(SessionBuilder, ExecutionTarget), FeatureError> {
    use ort::ep::ExecutionProvider;
    if let ExecutionTarget::Cuda { device_id } = target {
        let cuda = ort::ep::CUDA::default().with_device_id(device_id);
        match ort::ep::CUDA::is_available() {
            Ok(true) => match cuda.register(&mut b) {
                Ok(()) => {
                    tracing::info!(device_id, "CUDA execution provider registered");
                    return Ok((b, target));
                }
                Err(e) => tracing::warn!("CUDA execution provider failed to register ({}); running on CPU", e.message()),
            },
            _ => tracing::warn!(
                "this ONNX Runtime library has no CUDA execution provider; running on CPU (install the onnxruntime-gpu wheel and point ORT_DYLIB_PATH at its libonnxruntime.so)"
            ),
        }
    }
    Ok((b, ExecutionTarget::Cpu))
}

#[cfg(not(feature = "cuda"))]
fn register_target(b: SessionBuilder, target: ExecutionTarget) -> Result<(SessionBuilder, ExecutionTarget), FeatureError> {
    if let ExecutionTarget::Cuda { .. } = target {
        tracing::warn!("CUDA requested but sensloc was built without the `cuda` cargo feature; running on CPU");
    }
    Ok((b, ExecutionTarget::Cpu))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_and_loads_pinned_runtime() {
        let info = init_runtime().expect("run `bash scripts/setup.sh` first");
        assert!(info.version.starts_with(ORT_MAJOR_MINOR), "{}", info.version);
        assert!(info.path.ends_with("libonnxruntime.so"));
    }

    #[test]
    fn setup_script_pins_the_same_version() {
        let setup = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/setup.sh")).unwrap();
        let line = setup.lines().find(|l| l.starts_with("ORT_VERSION=")).expect("ORT_VERSION= in setup.sh");
        let v = line["ORT_VERSION=".len()..].split_whitespace().next().unwrap_or("");
        assert_eq!(v, ORT_VERSION);
        assert!(ORT_VERSION.starts_with(ORT_MAJOR_MINOR));
    }

    #[test]
    fn missing_library_error_names_setup_command() {
        let e = FeatureError::RuntimeNotFound { searched: "x".into(), version: ORT_VERSION };
        assert!(e.to_string().contains("bash scripts/setup.sh"));
        // A non-library file is refused with a typed error, never a panic.
        let err = library_version(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml").as_path()).unwrap_err();
        assert!(matches!(err, FeatureError::RuntimeLoad { .. }));
    }
}
