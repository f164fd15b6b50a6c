//! Covisible reference pairs from the pose prior: the other references within a distance whose
//! optical axes are within an angle (a shared frustum is likely), ranked by VLAD similarity, the
//! top n per image. The reference poses are known, so no exhaustive matching is needed.

use std::collections::BTreeSet;

use crate::map::bundle::MapImage;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairConfig {
    /// Pairs per image (before symmetric de-duplication).
    pub per_image: usize,
    /// Largest distance between the two camera centres, metres.
    pub max_distance_m: f64,
    /// Largest angle between the two optical axes, degrees.
    pub max_axis_angle_deg: f64,
}

impl Default for PairConfig {
    /// Twice the paper's retrieval radius τ_t (two references that a query within τ_t of each
    /// may both retrieve), and axes within 90°; 10 pairs per image.
    fn default() -> Self {
        Self { per_image: 10, max_distance_m: 40.0, max_axis_angle_deg: 90.0 }
    }
}

/// Unordered pairs (i < j) of image indices, sorted. Each reference is its image and its unit
/// global descriptor (any length, all equal).
pub fn select(refs: &[(&MapImage, &[f32])], cfg: &PairConfig) -> Vec<(usize, usize)> {
    let cos_max = cfg.max_axis_angle_deg.to_radians().cos();
    let mut pairs = BTreeSet::new();
    for (i, &(a, ga)) in refs.iter().enumerate() {
        let mut cand: Vec<(f32, usize)> = refs
            .iter()
            .enumerate()
            .filter(|&(j, &(b, _))| j != i && (a.centre - b.centre).norm() <= cfg.max_distance_m && a.axis.dot(&b.axis) >= cos_max)
            .map(|(j, &(_, gb))| (ga.iter().zip(gb).map(|(x, y)| x * y).sum::<f32>(), j))
            .collect();
        cand.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        pairs.extend(cand.into_iter().take(cfg.per_image).map(|(_, j)| (i.min(j), i.max(j))));
    }
    pairs.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn image(x: f64, yaw: f64) -> MapImage {
        // A level camera looking along azimuth `yaw` (0 = north): rows of cam_from_world are
        // the camera's right, down and forward axes in the map frame.
        let (fwd, right) = (Vector3::new(yaw.sin(), yaw.cos(), 0.0), Vector3::new(yaw.cos(), -yaw.sin(), 0.0));
        let m = nalgebra::Matrix3::from_rows(&[right.transpose(), fwd.cross(&right).transpose(), fwd.transpose()]);
        let r = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m));
        let c = Vector3::new(x, 0.0, 1.6);
        MapImage::new(1, "x".into(), 0, r, -(r * c))
    }

    #[test]
    fn distance_angle_and_rank() {
        let imgs = vec![image(0.0, 0.0), image(5.0, 0.0), image(10.0, 0.0), image(100.0, 0.0), image(2.0, std::f64::consts::PI)];
        let g = vec![vec![1.0, 0.0], vec![0.6, 0.8], vec![0.9, 0.436], vec![1.0, 0.0], vec![1.0, 0.0]];
        let cfg = PairConfig { per_image: 1, ..Default::default() };
        let refs: Vec<(&MapImage, &[f32])> = imgs.iter().zip(&g).map(|(i, g)| (i, g.as_slice())).collect();
        let p = select(&refs, &cfg);
        // 0's best candidate is 2 (more similar than 1); 3 is too far, 4 faces the other way.
        assert!(p.contains(&(0, 2)) && !p.contains(&(0, 1)), "{p:?}");
        assert!(!p.iter().any(|&(i, j)| i == 3 || j == 3 || i == 4 || j == 4), "{p:?}");
        let all = select(&refs, &PairConfig::default());
        assert_eq!(all, vec![(0, 1), (0, 2), (1, 2)]);
    }
}
