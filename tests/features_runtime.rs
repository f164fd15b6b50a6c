//! Library discovery (own test binary: it changes ORT_DYLIB_PATH, which is process-global).
use sensloc::features::runtime::{find_library, init_runtime, ORT_VERSION};
use sensloc::features::FeatureError;

#[test]
fn dylib_override_and_default_lookup() {
    std::env::set_var("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so");
    let e = find_library().unwrap_err();
    assert!(matches!(e, FeatureError::DylibPathMissing(_)), "{e}");
    assert!(e.to_string().contains("/nonexistent/libonnxruntime.so") && e.to_string().contains("bash scripts/setup.sh"));
    std::env::remove_var("ORT_DYLIB_PATH");
    let p = find_library().expect("third_party/onnxruntime/libonnxruntime.so (run bash scripts/setup.sh)");
    assert!(p.ends_with("third_party/onnxruntime/libonnxruntime.so"), "{}", p.display());
    std::env::set_var("ORT_DYLIB_PATH", &p);
    assert_eq!(find_library().unwrap(), p);
    let info = init_runtime().unwrap();
    assert!(info.version.starts_with(&ORT_VERSION[..5]), "{} vs pinned {ORT_VERSION}", info.version);
}
