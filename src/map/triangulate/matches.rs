//! Reference-pair matching: mutual nearest neighbours on the keypoint descriptors, or
//! LighterGlue on the keypoints, then a check against the epipolar geometry of the known poses
//! (Sampson distance), since both poses are given and a match off its epipolar line can only be
//! wrong.

use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};

use crate::features::{Keypoint, DESC_DIM};
use crate::pose::Camera;

/// How the keypoints of a reference pair are matched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairMatcher {
    /// Mutual nearest neighbours above `min_similarity`.
    Mnn,
    /// LighterGlue (models/lighterglue) on the strongest `glue_keypoints` of each image.
    LighterGlue,
}

impl PairMatcher {
    pub fn name(self) -> &'static str {
        match self {
            PairMatcher::Mnn => "mutual nearest neighbours",
            PairMatcher::LighterGlue => "lighterglue",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchConfig {
    pub matcher: PairMatcher,
    /// LighterGlue: keypoints per image given to the network (its cost grows with their square).
    pub glue_keypoints: usize,
    /// LighterGlue: lowest match score kept (XFeat's default 0.1).
    pub glue_min_score: f32,
    /// Smallest cosine similarity of a match (XFeat's `match` uses 0.82).
    pub min_similarity: f32,
    /// Largest Sampson distance to the known epipolar geometry, pixels (COLMAP's two-view
    /// default is 4).
    pub max_epipolar_px: f64,
    /// A pair with fewer verified matches is dropped (COLMAP's `min_num_inliers`, 15).
    pub min_inliers: usize,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self { matcher: PairMatcher::Mnn, glue_keypoints: 2048, glue_min_score: 0.1, min_similarity: 0.82, max_epipolar_px: 4.0, min_inliers: 15 }
    }
}

/// Mutual nearest neighbours of two sets of unit descriptors whose similarity is at least `min_sim`.
pub fn mutual_nearest(a: &[[f32; DESC_DIM]], b: &[[f32; DESC_DIM]], min_sim: f32) -> Vec<(u32, u32)> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    let (fa, fb): (&[f32], &[f32]) = (a.as_flattened(), b.as_flattened());
    // The product in blocks of columns (a few MB, cache-sized, not one large allocation per
    // pair), each scanned once for the best of every row and of every column.
    const BLOCK: usize = 256;
    let ma = faer::MatRef::from_row_major_slice(&fa, a.len(), DESC_DIM);
    let mut row_best = vec![(0usize, f32::NEG_INFINITY); a.len()];
    let mut col_best = vec![0usize; b.len()];
    for (blk, cols) in col_best.chunks_mut(BLOCK).enumerate() {
        let j0 = blk * BLOCK;
        let mb = faer::MatRef::from_row_major_slice(&fb[j0 * DESC_DIM..(j0 + cols.len()) * DESC_DIM], cols.len(), DESC_DIM);
        let sim = ma * mb.transpose();
        for (jj, cb) in cols.iter_mut().enumerate() {
            let mut best = (0usize, f32::NEG_INFINITY);
            for (i, rb) in row_best.iter_mut().enumerate() {
                let v = sim[(i, jj)];
                if v > best.1 {
                    best = (i, v);
                }
                if v > rb.1 {
                    *rb = (j0 + jj, v);
                }
            }
            *cb = best.0;
        }
    }
    row_best.iter().enumerate().filter(|&(i, &(j, s))| s >= min_sim && col_best[j] == i).map(|(i, &(j, _))| (i as u32, j as u32)).collect()
}

/// A reference's camera and cam_from_world pose.
pub struct View<'a> {
    pub camera: &'a Camera,
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

/// The essential matrix of b relative to a (x_bᵀ E x_a = 0 for normalized points), or `None`
/// when the two centres coincide (no epipolar geometry).
pub fn essential(a: &View, b: &View) -> Option<Matrix3<f64>> {
    let r = (b.rotation * a.rotation.inverse()).to_rotation_matrix();
    let t = b.translation - r * a.translation;
    (t.norm() > 1e-9).then(|| t.cross_matrix() * r.matrix())
}

/// Keeps the matches within `max_px` (Sampson distance, in pixels of the mean focal length)
/// of the epipolar geometry of the known poses.
pub fn epipolar_inliers(a: &View, ka: &[Keypoint], b: &View, kb: &[Keypoint], matches: &[(u32, u32)], max_px: f64) -> Vec<(u32, u32)> {
    let Some(e) = essential(a, b) else { return Vec::new() };
    let f = (a.camera.focal().0 + a.camera.focal().1 + b.camera.focal().0 + b.camera.focal().1) / 4.0;
    let max2 = (max_px / f).powi(2);
    let norm = |c: &Camera, k: &Keypoint| c.unproject(&Vector2::new(k.xy[0], k.xy[1]));
    matches
        .iter()
        .copied()
        .filter(|&(i, j)| {
            let (xa, xb) = (norm(a.camera, &ka[i as usize]), norm(b.camera, &kb[j as usize]));
            sampson2(&e, &xa, &xb) <= max2
        })
        .collect()
}

/// Squared Sampson distance of a normalized correspondence to x_bᵀ E x_a = 0.
fn sampson2(e: &Matrix3<f64>, xa: &Vector3<f64>, xb: &Vector3<f64>) -> f64 {
    let (ea, eb) = (e * xa, e.transpose() * xb);
    let num = xb.dot(&ea);
    let den = ea.x * ea.x + ea.y * ea.y + eb.x * eb.x + eb.y * eb.y;
    if den > 0.0 { num * num / den } else { f64::INFINITY }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::camera::CameraModel;

    fn kp(xy: [f64; 2], d: usize) -> Keypoint {
        let mut descriptor = [0f32; DESC_DIM];
        descriptor[d] = 1.0;
        Keypoint { xy, score: 1.0, descriptor }
    }

    #[test]
    fn mutual_nearest_needs_both_directions_and_the_floor() {
        let d = |ks: &[Keypoint]| ks.iter().map(|k| k.descriptor).collect::<Vec<_>>();
        let a = d(&[kp([0.0, 0.0], 0), kp([0.0, 0.0], 1), kp([0.0, 0.0], 2)]);
        let mut b = d(&[kp([0.0, 0.0], 1), kp([0.0, 0.0], 0), kp([0.0, 0.0], 5)]);
        b[2][2] = 0.5; // similarity 0.5 to a[2]: below the floor
        assert_eq!(mutual_nearest(&a, &b, 0.82), vec![(0, 1), (1, 0)]);
        assert!(mutual_nearest(&a, &[], 0.82).is_empty());
    }

    #[test]
    fn epipolar_check_keeps_true_and_drops_false_matches() {
        let cam = Camera::new(CameraModel::SimpleRadial, 640, 480, vec![500.0, 320.0, 240.0, 0.02]).unwrap();
        let a = View { camera: &cam, rotation: UnitQuaternion::identity(), translation: Vector3::zeros() };
        let rb = UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0);
        let b = View { camera: &cam, rotation: rb, translation: -(rb * Vector3::new(1.0, 0.0, 0.0)) };
        let pts = [Vector3::new(0.5, 0.2, 6.0), Vector3::new(-1.0, -0.5, 9.0), Vector3::new(0.1, 1.0, 4.0)];
        let proj = |v: &View, p: &Vector3<f64>| {
            let q = cam.project(&(v.rotation * p + v.translation)).unwrap();
            [q.x, q.y]
        };
        let ka: Vec<Keypoint> = pts.iter().map(|p| kp(proj(&a, p), 0)).collect();
        let mut kb: Vec<Keypoint> = pts.iter().map(|p| kp(proj(&b, p), 0)).collect();
        kb[2].xy[1] += 30.0; // off its epipolar line (the baseline is horizontal)
        let m = epipolar_inliers(&a, &ka, &b, &kb, &[(0, 0), (1, 1), (2, 2), (0, 1)], 4.0);
        assert_eq!(m, vec![(0, 0), (1, 1)]);
        assert!(epipolar_inliers(&a, &ka, &a, &ka, &[(0, 0)], 4.0).is_empty(), "coincident centres: no geometry");
    }
}
