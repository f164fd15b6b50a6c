//! GPU check (cargo feature `cuda`; needs the onnxruntime-gpu library via ORT_DYLIB_PATH and a
//! GPU). Fails when the session fell back to CPU (no CUDA provider in the library, or no GPU).
//! Not run by CI.
//!   ORT_DYLIB_PATH=/path/to/onnxruntime-gpu/capi/libonnxruntime.so \
//!     cargo test --release --features cuda --test features_cuda -- --nocapture
#![cfg(feature = "cuda")]
use std::path::PathBuf;
use std::time::Instant;

use sensloc::features::{decode_image, preprocess, ExecutionTarget, ImageLimits, NetInput, RuntimeConfig, XFeat};

#[test]
fn cuda_runs_and_matches_cpu() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let model = root.join("models/xfeat/xfeat_dynamic.onnx");
    let img = decode_image(&std::fs::read(root.join("data/lund/images/01.jpg")).unwrap(), &ImageLimits::default()).unwrap();
    let x = preprocess(&img, 640);
    let mut cpu = XFeat::load(&model, &RuntimeConfig::default()).unwrap();
    let mut gpu = XFeat::load(&model, &RuntimeConfig { target: ExecutionTarget::Cuda { device_id: 0 }, ..Default::default() }).unwrap();
    assert_eq!(
        gpu.execution_target(),
        ExecutionTarget::Cuda { device_id: 0 },
        "the session fell back to CPU: ORT_DYLIB_PATH ({:?}) must point at the onnxruntime-gpu library (`bash scripts/setup.sh --gpu`, then ORT_DYLIB_PATH=third_party/onnxruntime-gpu/libonnxruntime.so) with the CUDA 12 / cuDNN 9 libraries on the loader path, on a machine with a GPU",
        std::env::var("ORT_DYLIB_PATH").ok()
    );
    let a = cpu.run(&[&x]).unwrap().remove(0);
    let b = gpu.run(&[&x]).unwrap().remove(0);
    let d = a.descriptors.iter().zip(&b.descriptors).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    assert!(d < 1e-2, "CUDA vs CPU descriptors differ by {d}");
    println!("execution target: {:?}; max |d| vs CPU {d:.2e}", gpu.execution_target());
    for batch in [1usize, 8] {
        let xs: Vec<&NetInput> = (0..batch).map(|_| &x).collect();
        gpu.run(&xs).unwrap();
        let t = Instant::now();
        for _ in 0..10 {
            gpu.run(&xs).unwrap();
        }
        println!("640x480 batch {batch}: {:.2} ms/image on {:?}", t.elapsed().as_secs_f64() * 1e3 / (10 * batch) as f64, gpu.execution_target());
    }
}
