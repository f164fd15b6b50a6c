//! A synthetic large-map generator for the load-time and memory benchmarks.
//!
//! The bundle is complete and valid (it passes every load check), with realistic sizes: cameras
//! along a random walk, points scattered around them, each point observed by `track_len` nearby
//! images, random unit f16 descriptors. It is a benchmark fixture, not a map of anything.

use half::f16;
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

use super::bundle::{MapContents, MapImage, DESCRIPTOR_DIM};
use crate::geodesy::Geodetic;
use crate::pose::camera::{Camera, CameraModel};

#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub num_points: usize,
    pub num_images: usize,
    pub track_len: usize,
    pub vlad_k: usize,
    pub seed: u64,
}

fn unit_f16(rng: &mut impl Rng, out: &mut Vec<f16>, dim: usize) {
    let v: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
    out.extend(v.iter().map(|x| f16::from_f32(x / n)));
}

pub fn generate(cfg: &SynthConfig) -> MapContents {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.seed);
    let (n, p, k) = (cfg.num_images.max(1), cfg.num_points, cfg.vlad_k.max(1));
    let track = cfg.track_len.clamp(1, n);
    let mut images = Vec::with_capacity(n);
    let mut pos = Vector3::new(0.0, 0.0, 1.6);
    for i in 0..n {
        pos += Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), 0.0);
        let yaw = rng.random_range(0.0..std::f64::consts::TAU);
        // cam_from_world of a level camera looking along `yaw` (x right, y down, z forward).
        let (fwd, right) = (Vector3::new(yaw.sin(), yaw.cos(), 0.0), Vector3::new(yaw.cos(), -yaw.sin(), 0.0));
        let down = fwd.cross(&right);
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[right.transpose(), down.transpose(), fwd.transpose()]));
        let r = UnitQuaternion::from_rotation_matrix(&r);
        images.push(MapImage::new(i as u32 + 1, format!("synth_{i:07}.jpg"), 0, r, -(r * pos)));
    }
    let mut point_xyz = Vec::with_capacity(p);
    let mut per_image: Vec<Vec<u32>> = vec![Vec::new(); n];
    let mut point_descriptors = Vec::with_capacity(p * DESCRIPTOR_DIM);
    for j in 0..p {
        let first = rng.random_range(0..n);
        let c = images[first].centre;
        point_xyz.push([(c.x + rng.random_range(-20.0..20.0)) as f32, (c.y + rng.random_range(-20.0..20.0)) as f32, rng.random_range(0.0..15.0) as f32]);
        for t in 0..track {
            per_image[(first + t) % n].push(j as u32);
        }
        unit_f16(&mut rng, &mut point_descriptors, DESCRIPTOR_DIM);
    }
    let mut offsets = vec![0u64];
    let mut ids = Vec::with_capacity(p * track);
    for v in &per_image {
        ids.extend_from_slice(v);
        offsets.push(ids.len() as u64);
    }
    let mut image_global = Vec::with_capacity(n * k * DESCRIPTOR_DIM);
    for _ in 0..n {
        unit_f16(&mut rng, &mut image_global, k * DESCRIPTOR_DIM);
    }
    MapContents {
        map_id: "synthetic".into(),
        name: format!("Synthetic map ({p} points, {n} images)"),
        origin: Geodetic { latitude: 55.7, longitude: 13.2, altitude: 40.0 },
        cameras: vec![Camera { model: CameraModel::SimpleRadial, width: 1024, height: 768, params: vec![740.0, 512.0, 384.0, -0.01] }],
        images,
        image_point_offsets: offsets,
        image_point_ids: ids,
        point_xyz,
        point_descriptors,
        point_num_obs: vec![track as u32; p],
        point_rgb: vec![[128, 128, 128]; p],
        vlad_centroids: (0..k * DESCRIPTOR_DIM).map(|_| rng.random_range(-0.2f32..0.2)).collect(),
        image_global,
        feature_model_sha256: "0".repeat(64),
        build: serde_json::json!({"synthetic": true, "seed": cfg.seed, "track_len": track}),
        // Random points have no images to detect keypoints in.
        keypoints: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::bundle::{LoadOptions, Map};

    #[test]
    fn synthetic_map_loads_and_validates() {
        let c = generate(&SynthConfig { num_points: 2000, num_images: 50, track_len: 4, vlad_k: 8, seed: 1 });
        let d = tempfile::tempdir().unwrap();
        c.write(d.path()).unwrap();
        let m = Map::load(d.path(), &LoadOptions::default()).unwrap();
        assert_eq!((m.num_points(), m.num_images(), m.num_observations()), (2000, 50, 8000));
        // Camera centres are where the poses say.
        assert!(m.images().iter().all(|i| (i.axis.z).abs() < 1e-9));
    }
}
