//! Sparse keypoints from the dense XFeat outputs: heatmap peaks (NMS), scored by heatmap ×
//! reliability, top-k, sub-pixel refined, with bilinearly sampled descriptors.
use super::dense::{DenseFeatures, DESC_DIM};

#[derive(Clone, Copy, Debug)]
pub struct KeypointConfig {
    /// Keep at most this many keypoints (highest score first).
    pub top_k: usize,
    /// NMS window radius in network pixels (2 = XFeat's 5x5 max-pool).
    pub nms_radius: usize,
    /// Minimum heatmap probability of a peak (XFeat's detection threshold).
    pub min_heat: f32,
}

impl Default for KeypointConfig {
    fn default() -> Self {
        KeypointConfig { top_k: 4096, nms_radius: 2, min_heat: 0.05 }
    }
}

#[derive(Clone, Debug)]
pub struct Keypoint {
    /// Position in ORIGINAL-image pixels (COLMAP convention), sub-pixel.
    pub xy: [f64; 2],
    /// heat × reliability, the ranking score.
    pub score: f32,
    pub heat: f32,
    pub reliability: f32,
    /// L2-normalised, bilinearly sampled at `xy`.
    pub descriptor: [f32; DESC_DIM],
}

/// Detects up to `top_k` keypoints, sorted by decreasing score.
pub fn detect_keypoints(f: &DenseFeatures, cfg: &KeypointConfig) -> Vec<Keypoint> {
    let (w, h) = f.net_size();
    if w == 0 || h == 0 || f.heatmap.len() != w * h || cfg.top_k == 0 {
        return Vec::new();
    }
    let heat = &f.heatmap;
    let local_max = max_filter(heat, w, h, cfg.nms_radius);
    let mut peaks: Vec<(f32, usize)> = Vec::new();
    for (i, (&v, &m)) in heat.iter().zip(&local_max).enumerate() {
        if v > cfg.min_heat && v >= m {
            peaks.push((v, i));
        }
    }
    let mut kps: Vec<Keypoint> = peaks
        .into_iter()
        .map(|(v, i)| {
            let (r, c) = (i / w, i % w);
            let (dx, dy) = subpixel_offset(heat, w, h, r, c);
            // Network pixel centre (c + 0.5, r + 0.5) plus the refinement, then to original px.
            let xy = [(c as f64 + 0.5 + dx) * f.scale_x, (r as f64 + 0.5 + dy) * f.scale_y];
            let rel = f.sample_reliability(xy);
            Keypoint { xy, score: v * rel, heat: v, reliability: rel, descriptor: [0.0; DESC_DIM] }
        })
        .collect();
    kps.sort_by(|a, b| b.score.total_cmp(&a.score));
    kps.truncate(cfg.top_k);
    for k in &mut kps {
        k.descriptor = f.sample_descriptor(k.xy);
    }
    kps
}

/// Separable (2r+1)x(2r+1) max filter, borders clamped (same as max-pool with -inf padding).
fn max_filter(v: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut rows = vec![0f32; v.len()];
    for y in 0..h {
        let line = &v[y * w..(y + 1) * w];
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            rows[y * w + x] = line[a..=b].iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        }
    }
    let mut out = vec![0f32; v.len()];
    for y in 0..h {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            out[y * w + x] = (a..=b).map(|yy| rows[yy * w + x]).fold(f32::NEG_INFINITY, f32::max);
        }
    }
    out
}

/// Vertex of the parabola through the peak and its two neighbours, per axis, in pixels
/// (clamped to ±0.5; 0 at the border or on a flat/degenerate neighbourhood).
fn subpixel_offset(heat: &[f32], w: usize, h: usize, r: usize, c: usize) -> (f64, f64) {
    let at = |y: usize, x: usize| heat[y * w + x] as f64;
    let vertex = |m: f64, p0: f64, p1: f64| {
        let curv = m - 2.0 * p0 + p1; // < 0 at a strict maximum
        if curv < -1e-12 {
            (0.5 * (m - p1) / curv).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let dx = if c > 0 && c + 1 < w { vertex(at(r, c - 1), at(r, c), at(r, c + 1)) } else { 0.0 };
    let dy = if r > 0 && r + 1 < h { vertex(at(r - 1, c), at(r, c), at(r + 1, c)) } else { 0.0 };
    (dx, dy)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features_with_heat(heat: Vec<f32>, cw: usize, ch: usize) -> DenseFeatures {
        let mut descriptors = vec![0f32; cw * ch * DESC_DIM];
        descriptors.chunks_exact_mut(DESC_DIM).for_each(|d| d[0] = 1.0);
        DenseFeatures { cells_w: cw, cells_h: ch, descriptors, heatmap: heat, reliability: vec![0.5; cw * ch], scale_x: 2.0, scale_y: 1.0 }
    }

    #[test]
    fn sub_pixel_peak_of_a_sampled_parabola() {
        // A symmetric bump centred at x = 10.8 (net px centre coords), y = 5.5 exactly.
        let (w, h) = (16, 16);
        let mut heat = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 + 0.5 - 10.8, y as f64 + 0.5 - 5.5);
                heat[y * w + x] = (0.9 - 0.1 * (dx * dx + dy * dy)).max(0.0) as f32;
            }
        }
        let kps = detect_keypoints(&features_with_heat(heat, 2, 2), &KeypointConfig::default());
        assert_eq!(kps.len(), 1, "NMS keeps one peak");
        let k = &kps[0];
        assert!((k.xy[0] - 10.8 * 2.0).abs() < 1e-3, "{:?}", k.xy);
        assert!((k.xy[1] - 5.5).abs() < 1e-3, "{:?}", k.xy);
        assert!((k.score - k.heat * 0.5).abs() < 1e-6);
        assert!((k.descriptor[0] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn nms_threshold_and_top_k() {
        let (w, h) = (16, 8);
        let mut heat = vec![0.01f32; w * h];
        heat[2 * w + 2] = 0.5;
        heat[2 * w + 3] = 0.4; // suppressed by its neighbour
        heat[5 * w + 12] = 0.3;
        heat[6 * w + 6] = 0.04; // under the threshold
        let f = features_with_heat(heat, 2, 1);
        let kps = detect_keypoints(&f, &KeypointConfig::default());
        assert_eq!(kps.len(), 2);
        assert!(kps[0].heat == 0.5 && kps[1].heat == 0.3);
        let one = detect_keypoints(&f, &KeypointConfig { top_k: 1, ..Default::default() });
        assert_eq!(one.len(), 1);
    }
}
