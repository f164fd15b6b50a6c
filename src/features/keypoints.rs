//! Sparse XFeat keypoints from the dense outputs, as XFeat's own `detectAndCompute`: local maxima
//! of the keypoint heatmap (5×5 non-maximum suppression above a threshold), scored by heatmap ×
//! reliability, the top-k kept. Positions are refined to sub-pixel by a parabola through the
//! heatmap's neighbours on each axis, and descriptors are bilinear samples of the dense map.

use super::dense::{DenseFeatures, DESC_DIM};

/// Detection parameters (XFeat's defaults: threshold 0.05, 5×5 window).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeypointConfig {
    /// At most this many keypoints per image, highest score first.
    pub max_keypoints: usize,
    /// Minimum heatmap probability of a keypoint.
    pub threshold: f32,
    /// Half side of the suppression window (2 = 5×5).
    pub nms_radius: usize,
}

impl Default for KeypointConfig {
    fn default() -> Self {
        Self { max_keypoints: 4096, threshold: 0.05, nms_radius: 2 }
    }
}

/// One detected keypoint in original-image pixels (COLMAP convention: pixel centres at +0.5).
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoint {
    pub xy: [f64; 2],
    /// Heatmap × reliability, in (0, 1].
    pub score: f32,
    pub descriptor: [f32; DESC_DIM],
}

/// Detects, refines and describes the keypoints of one image. Deterministic: ties in score are
/// broken by raster order.
pub fn detect(f: &DenseFeatures, cfg: &KeypointConfig) -> Vec<Keypoint> {
    let (w, h) = f.net_size();
    if f.heatmap.len() != w * h || w == 0 || h == 0 {
        return Vec::new();
    }
    let heat = |x: usize, y: usize| f.heatmap[y * w + x];
    let r = cfg.nms_radius;
    let mut maxima: Vec<(f32, usize, usize)> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = heat(x, y);
            if !(v > cfg.threshold) {
                continue;
            }
            let (x0, x1, y0, y1) = (x.saturating_sub(r), (x + r).min(w - 1), y.saturating_sub(r), (y + r).min(h - 1));
            // A plateau keeps its first pixel in raster order only.
            let is_max = (y0..=y1).all(|yy| (x0..=x1).all(|xx| {
                let u = heat(xx, yy);
                u < v || (u == v && (yy, xx) >= (y, x))
            }));
            if is_max {
                maxima.push((v, x, y));
            }
        }
    }
    let mut kps: Vec<(f32, usize, usize, [f64; 2])> = maxima
        .into_iter()
        .map(|(v, x, y)| {
            let dx = parabola_offset(x.checked_sub(1).map(|xm| heat(xm, y)), v, (x + 1 < w).then(|| heat(x + 1, y)));
            let dy = parabola_offset(y.checked_sub(1).map(|ym| heat(x, ym)), v, (y + 1 < h).then(|| heat(x, y + 1)));
            let xy = [(x as f64 + 0.5 + dx) * f.scale_x, (y as f64 + 0.5 + dy) * f.scale_y];
            (v * f.sample_reliability(xy), x, y, xy)
        })
        .collect();
    kps.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.2, a.1).cmp(&(b.2, b.1))));
    kps.truncate(cfg.max_keypoints);
    kps.into_iter().filter(|k| k.0 > 0.0).map(|(score, _, _, xy)| Keypoint { xy, score, descriptor: f.sample_descriptor(xy) }).collect()
}

/// Vertex of the parabola through (−1, l), (0, c), (1, r), clamped to ±0.5 px; 0 at a border or
/// on a flat neighbourhood.
fn parabola_offset(l: Option<f32>, c: f32, r: Option<f32>) -> f64 {
    let (Some(l), Some(r)) = (l, r) else { return 0.0 };
    let curv = (l - 2.0 * c + r) as f64;
    if curv >= -1e-12 {
        return 0.0;
    }
    (0.5 * (l - r) as f64 / curv).clamp(-0.5, 0.5)
}

/// Heatmap probability at the network pixel under a point in original-image pixels (nearest;
/// 0 outside the image): the detection score of a keypoint that XFeat did not detect itself.
pub fn heat_at(f: &DenseFeatures, xy: [f64; 2]) -> f32 {
    let (w, h) = f.net_size();
    let (x, y) = ((xy[0] / f.scale_x).floor(), (xy[1] / f.scale_y).floor());
    if !(x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h) || f.heatmap.len() != w * h {
        return 0.0;
    }
    f.heatmap[y as usize * w + x as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2×2 cells (16×16 network pixels) at scale 2, with a given heatmap.
    fn features(heat: Vec<f32>) -> DenseFeatures {
        let mut d = vec![0f32; 4 * DESC_DIM];
        for c in 0..4 {
            d[c * DESC_DIM + c] = 1.0;
        }
        DenseFeatures { cells_w: 2, cells_h: 2, descriptors: d, heatmap: heat, reliability: vec![1.0; 4], scale_x: 2.0, scale_y: 2.0 }
    }

    #[test]
    fn maxima_above_threshold_with_suppression_and_top_k() {
        let mut heat = vec![0.0f32; 256];
        heat[3 * 16 + 4] = 0.5; // (4, 3)
        heat[3 * 16 + 5] = 0.3; // suppressed by its neighbour
        heat[12 * 16 + 12] = 0.9; // (12, 12)
        heat[8 * 16 + 1] = 0.04; // below threshold
        let f = features(heat);
        let k = detect(&f, &KeypointConfig::default());
        assert_eq!(k.len(), 2, "{k:?}");
        assert_eq!(k[0].xy, [25.0, 25.0], "strongest first, centre of pixel (12, 12) at scale 2");
        assert!((k[0].score - 0.9).abs() < 1e-6);
        assert!(k[0].descriptor[3] > 0.99, "bottom-right cell's descriptor");
        // (4, 3) with a right neighbour 0.3 and a left one 0: parabola vertex right of the pixel.
        let dx = k[1].xy[0] / 2.0 - 4.5;
        assert!(dx > 0.0 && dx < 0.5, "sub-pixel offset {dx}");
        assert_eq!(k[1].xy[1], 7.0);
        let one = detect(&f, &KeypointConfig { max_keypoints: 1, ..Default::default() });
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].xy, k[0].xy);
    }

    #[test]
    fn parabola_recovers_a_sampled_peak() {
        // y = 1 − (x − 0.3)² sampled at −1, 0, 1.
        let f = |x: f64| (1.0 - (x - 0.3) * (x - 0.3)) as f32;
        assert!((parabola_offset(Some(f(-1.0)), f(0.0), Some(f(1.0))) - 0.3).abs() < 1e-6);
        assert_eq!(parabola_offset(None, 1.0, Some(0.5)), 0.0);
        assert_eq!(parabola_offset(Some(1.0), 1.0, Some(1.0)), 0.0);
    }

    #[test]
    fn flat_or_dark_heatmap_gives_no_keypoints() {
        assert!(detect(&features(vec![0.0; 256]), &KeypointConfig::default()).is_empty());
        let plateau = detect(&features(vec![0.2; 256]), &KeypointConfig::default());
        assert!(plateau.len() < 20, "a plateau is not a field of keypoints: {}", plateau.len());
        assert!(detect(&features(vec![0.9; 10]), &KeypointConfig::default()).is_empty(), "inconsistent buffer: none, no panic");
        let f = features((0..256).map(|i| i as f32 / 256.0).collect());
        assert_eq!(heat_at(&f, [3.0, 1.0]), 1.0 / 256.0);
        assert_eq!(heat_at(&f, [-1.0, 1.0]), 0.0);
    }
}
