//! XFeat on the real model and real lund images.
use std::path::PathBuf;

mod common;

use sensloc::features::preprocess::preprocess_exact;
use sensloc::features::{decode_image, preprocess, ImageLimits, NetInput, RuntimeConfig, XFeat, DESC_DIM};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn lund(i: usize) -> sensloc::features::UprightImage {
    let p = root().join(format!("data/lund/images/{i:02}.jpg"));
    decode_image(&std::fs::read(&p).expect("lund image"), &ImageLimits::default()).expect("decode")
}

fn model() -> XFeat {
    XFeat::load(root().join("models/xfeat/xfeat_dynamic.onnx"), &RuntimeConfig::default()).expect("load model")
}

#[test]
fn real_image_gives_finite_normalised_descriptors() {
    let mut net = model();
    let x = preprocess(&lund(1), 640);
    assert_eq!((x.width, x.height), (640, 480));
    let f = net.run(&[&x]).unwrap().remove(0);
    assert_eq!((f.cells_w, f.cells_h), (80, 60));
    assert_eq!(f.descriptors.len(), 80 * 60 * DESC_DIM);
    assert_eq!(f.heatmap.len(), 640 * 480);
    for d in f.descriptors.chunks_exact(DESC_DIM) {
        let n: f32 = d.iter().map(|v| v * v).sum();
        assert!(d.iter().all(|v| v.is_finite()) && (n - 1.0).abs() < 1e-4, "norm² {n}");
    }
    assert!(f.heatmap.iter().all(|&p| p.is_finite() && (0.0..=1.0).contains(&p)));
    assert!(f.reliability.iter().all(|&r| r.is_finite() && (0.0..=1.0).contains(&r)));
    // A street scene has structure: the heatmap is not flat.
    let max = f.heatmap.iter().cloned().fold(0.0f32, f32::max);
    assert!(max > 0.1, "max keypoint prob {max}");
    assert!((f.scale_x - 1.6).abs() < 1e-12 && (f.scale_y - 1.6).abs() < 1e-12);
    // Sampling at a cell centre reproduces that cell's descriptor.
    let s = f.sample_descriptors(&[f.cell_center(10, 20)]);
    let d = f.descriptor(10, 20);
    assert!(s[0].iter().zip(d).all(|(a, b)| (a - b).abs() < 1e-5));
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn batch_of_four_equals_four_single_runs() {
    let mut net = model();
    // Default config: 2 intra-op threads, so a CPU batch runs as 2 single-thread shards.
    assert_eq!(net.shard_sessions(), 2);
    let xs: Vec<NetInput> = (2..6).map(|i| preprocess(&lund(i), 640)).collect();
    // 4 splits evenly over the shards, 3 does not (2 + 1): both must keep the order.
    for n in [4, 3] {
        let refs: Vec<&NetInput> = xs[..n].iter().collect();
        let batched = net.run(&refs).unwrap();
        assert_eq!(batched.len(), n);
        for (x, b) in xs.iter().zip(&batched) {
            let s = net.run(&[x]).unwrap().remove(0);
            assert!(max_abs(&s.descriptors, &b.descriptors) <= 1e-4);
            assert!(max_abs(&s.heatmap, &b.heatmap) <= 1e-4);
            assert!(max_abs(&s.reliability, &b.reliability) <= 1e-4);
        }
    }
}

#[test]
fn dynamic_model_equals_original_at_640x640() {
    let orig_path = root().join("models/xfeat/xfeat.onnx");
    let mut orig = XFeat::load(&orig_path, &RuntimeConfig::default()).expect("original model");
    let mut dynamic = model();
    let x = preprocess_exact(&lund(7), 640, 640).unwrap();
    let a = orig.run(&[&x]).unwrap().remove(0);
    let b = dynamic.run(&[&x]).unwrap().remove(0);
    assert!(max_abs(&a.descriptors, &b.descriptors) <= 1e-4);
    assert!(max_abs(&a.heatmap, &b.heatmap) <= 1e-4);
    assert!(max_abs(&a.reliability, &b.reliability) <= 1e-4);
}

#[test]
fn other_sizes_and_bad_inputs() {
    let mut net = model();
    let x = preprocess(&lund(3), 1024);
    assert_eq!((x.width, x.height), (1024, 768));
    let f = net.run(&[&x]).unwrap().remove(0);
    assert_eq!((f.cells_w, f.cells_h), (128, 96));
    assert!(net.run(&[]).unwrap().is_empty());
    let small = preprocess(&lund(3), 320);
    let e = net.run(&[&x, &small]).unwrap_err();
    assert!(e.to_string().contains("share one size"), "{e}");
    let mut bad = small.clone();
    bad.chw[7] = f32::NAN;
    assert!(net.run(&[&bad]).unwrap_err().to_string().contains("NaN"));
    let mut bad = small.clone();
    bad.width = 100;
    assert!(net.run(&[&bad]).is_err());
    let e = XFeat::load(root().join("no/such/model.onnx"), &RuntimeConfig::default()).err().unwrap();
    assert!(e.to_string().contains("no/such/model.onnx"));
    let e = XFeat::load(root().join("Cargo.toml"), &RuntimeConfig::default()).err().unwrap();
    assert!(matches!(e, sensloc::features::FeatureError::Ort(_)), "{e}");
}

#[test]
fn committed_model_matches_its_sha256sums() {
    common::assert_matches_sha256sums("models/xfeat");
}
