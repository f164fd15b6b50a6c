//! Search by projection: once a pose is known, each sub-map point is looked for only in the few
//! cells around where that pose projects it.
//!
//! The dual-softmax compares every cell with every point, so a point whose descriptor resembles
//! many others (a window among windows, a dark facade at night) never wins a mutual nearest
//! neighbour. Near its projection it has few rivals, and the best cell there is kept when its
//! cosine is high enough and no other point claims the same cell with a higher one. The matches
//! found this way only polish a pose: they are drawn towards the pose that found them, so they
//! can never vouch for it.

use serde::{Deserialize, Serialize};

use super::{refine, Correspondence, DESCRIPTOR_DIM};
use crate::features::DenseFeatures;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GuidedConfig {
    /// Polish every candidate pose with matches found by projection.
    pub enabled: bool,
    /// Cells searched on each side of the projected cell (1: a 3 × 3 block).
    pub radius_cells: usize,
    /// Least cosine between a point's descriptor and the cell's.
    pub min_cosine: f32,
    /// A first pass with this many inliers or more is not polished: its LM barely moves, and on
    /// 1536 × 1024 queries the search costs ~12 ms. The smallest of 100, 200, 300 and 500 that
    /// lost nothing on the calibration half.
    pub max_first_pass_inliers: usize,
}

impl Default for GuidedConfig {
    fn default() -> Self {
        // Chosen on the development benchmark's calibration half among cosines 0.5–0.9 and
        // radii 0–2 (docs/eval.md, "Search by projection").
        Self { enabled: true, radius_cells: 1, min_cosine: 0.7, max_first_pass_inliers: 300 }
    }
}

/// The best cell near each projection, one point per cell, refined to sub-pixel.
///
/// `points` is `n × 64` (the rows of the sub-map), `projected` each point's row with its
/// projection in original-image pixels; cells under `min_reliability` are not searched, as the
/// direct matcher leaves them out.
pub fn search_by_projection(
    f: &DenseFeatures,
    points: &[f32],
    projected: &[(u32, [f64; 2])],
    cfg: &GuidedConfig,
    min_reliability: f32,
) -> Vec<Correspondence> {
    const D: usize = DESCRIPTOR_DIM;
    let (w, h) = (f.cells_w as i64, f.cells_h as i64);
    let r = cfg.radius_cells as i64;
    // Per cell, the best claim so far: (cosine, point row).
    let mut claim: Vec<Option<(f32, u32)>> = vec![None; f.cells_w * f.cells_h];
    for &(row, xy) in projected {
        let Some(pd) = points.get(row as usize * D..(row as usize + 1) * D) else { continue };
        let [u, v] = f.to_cell(xy);
        if !(u.is_finite() && v.is_finite()) {
            continue;
        }
        let (cu, cv) = (u.round() as i64, v.round() as i64);
        if cu < 0 || cv < 0 || cu >= w || cv >= h {
            continue;
        }
        let mut best: Option<(f32, usize)> = None;
        for y in (cv - r).max(0)..=(cv + r).min(h - 1) {
            for x in (cu - r).max(0)..=(cu + r).min(w - 1) {
                let cell = (y * w + x) as usize;
                if f.reliability.get(cell).is_some_and(|&rel| rel < min_reliability) {
                    continue;
                }
                let cos = super::kernels::dot(&f.descriptors[cell * D..(cell + 1) * D], pd);
                if best.is_none_or(|(b, _)| cos > b) {
                    best = Some((cos, cell));
                }
            }
        }
        if let Some((cos, cell)) = best.filter(|&(c, _)| c >= cfg.min_cosine) {
            if claim[cell].is_none_or(|(c, _)| cos > c) {
                claim[cell] = Some((cos, row));
            }
        }
    }
    claim
        .iter()
        .enumerate()
        .filter_map(|(cell, c)| c.map(|(cos, row)| (cell, cos, row)))
        .map(|(cell, cos, row)| {
            let pd = &points[row as usize * D..(row as usize + 1) * D];
            let net = refine::refine_by_descriptor(&f.descriptors, f.cells_w, f.cells_h, cell, pd, 4);
            Correspondence { cell: cell as u32, point: row, confidence: cos, xy: [net[0] * f.scale_x, net[1] * f.scale_y] }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 6 × 4 grid of random unit descriptors, scale 8 (a cell is 64 px).
    fn features(seed: u64) -> DenseFeatures {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let (cw, ch) = (6, 4);
        let mut descriptors = Vec::new();
        for _ in 0..cw * ch {
            let mut d: Vec<f32> = (0..DESCRIPTOR_DIM).map(|_| rng.random_range(-1.0..1.0)).collect();
            let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
            d.iter_mut().for_each(|x| *x /= n);
            descriptors.extend(d);
        }
        DenseFeatures { cells_w: cw, cells_h: ch, descriptors, heatmap: vec![0.0; cw * ch * 64], reliability: vec![0.5; cw * ch], scale_x: 8.0, scale_y: 8.0 }
    }

    fn centre(f: &DenseFeatures, cell: usize) -> [f64; 2] {
        f.cell_center(cell / f.cells_w, cell % f.cells_w)
    }

    #[test]
    fn finds_the_point_in_the_neighbouring_cell() {
        let f = features(1);
        // Point 0 is cell 9's descriptor; projected one cell to the left of it.
        let points = f.descriptor(1, 3).to_vec();
        let out = search_by_projection(&f, &points, &[(0, centre(&f, 8))], &GuidedConfig::default(), 0.1);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].cell, 9);
        assert!((out[0].confidence - 1.0).abs() < 1e-5);
        // Refined onto its own cell's centre, where the descriptor peaks, up to the parabola
        // through the unequal neighbours (within a tenth of a 64-px cell).
        let c = centre(&f, 9);
        assert!((out[0].xy[0] - c[0]).hypot(out[0].xy[1] - c[1]) < 6.4, "{:?} against {c:?}", out[0].xy);
    }

    #[test]
    fn too_far_unreliable_or_dissimilar_is_not_matched() {
        let f = features(2);
        let points = f.descriptor(1, 4).to_vec(); // cell 10
        let cfg = GuidedConfig::default();
        // Two cells away: outside a radius of 1.
        assert!(search_by_projection(&f, &points, &[(0, centre(&f, 8))], &cfg, 0.1).is_empty());
        // Inside the radius, but under the reliability floor.
        assert!(search_by_projection(&f, &points, &[(0, centre(&f, 10))], &cfg, 0.6).is_empty());
        // Outside the image.
        assert!(search_by_projection(&f, &points, &[(0, [-200.0, 10.0])], &cfg, 0.1).is_empty());
        // A descriptor unlike any cell.
        let other: Vec<f32> = features(3).descriptor(0, 0).to_vec();
        assert!(search_by_projection(&f, &other, &[(0, centre(&f, 10))], &cfg, 0.1).is_empty());
    }

    #[test]
    fn a_cell_goes_to_the_more_similar_point() {
        let f = features(4);
        let exact = f.descriptor(2, 2).to_vec(); // cell 14
        let mut near = exact.clone();
        near[0] += 0.4;
        let n = near.iter().map(|x| x * x).sum::<f32>().sqrt();
        near.iter_mut().for_each(|x| *x /= n);
        let points = [near, exact].concat();
        let out = search_by_projection(&f, &points, &[(0, centre(&f, 14)), (1, centre(&f, 14))], &GuidedConfig::default(), 0.1);
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].cell, out[0].point), (14, 1));
    }
}
