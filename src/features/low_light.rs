//! Low-light contrast for a query frame before the feature network.
//!
//! XFeat normalises its grey input once per image (an InstanceNorm over the whole frame), so at
//! night the lit pools and windows set the scale and the dark street reaches the network as a
//! handful of grey levels near zero. Contrast-limited adaptive histogram equalisation (CLAHE,
//! Zuiderveld, "Contrast Limited Adaptive Histogram Equalization", Graphics Gems IV, 1994)
//! spreads each tile's own grey levels; the clip limit bounds how far it amplifies noise. The
//! map's references are day images and are never equalised.

use serde::{Deserialize, Serialize};

/// How a dark query's grey levels are remapped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Left as decoded.
    None,
    /// One global power law that takes the mean grey to `target_mean`.
    Gamma,
    /// Contrast-limited adaptive histogram equalisation.
    Clahe,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LowLightConfig {
    pub method: Method,
    /// Mean luma in [0, 1] under which a query is remapped (0: never).
    pub below_brightness: f32,
    /// CLAHE: a tile's histogram bins are clipped at this multiple of the uniform bin height.
    pub clip_limit: f32,
    /// CLAHE: tiles across the image's long side (the short side gets as many of the same size).
    pub tiles: u32,
    /// Gamma: the mean grey after the remap.
    pub target_mean: f32,
    /// A Gaussian of this σ (network pixels) before the remap, so that it spreads the scene's
    /// levels rather than the sensor's noise (0: none).
    pub denoise_sigma_px: f32,
}

impl Default for LowLightConfig {
    fn default() -> Self {
        LowLightConfig { method: Method::None, below_brightness: 0.3, clip_limit: 3.0, tiles: 8, target_mean: 0.4, denoise_sigma_px: 0.0 }
    }
}

impl LowLightConfig {
    /// Whether a frame of this mean luma is remapped.
    pub fn applies(&self, brightness: Option<f32>) -> bool {
        (self.method != Method::None || self.denoise_sigma_px > 0.0) && brightness.is_some_and(|b| b < self.below_brightness)
    }

    /// Remaps a planar RGB network input (`[3, h, w]`, values in [0, 1]) in place: the grey
    /// that the network computes (the channels' mean) is remapped and written to all three.
    pub fn apply(&self, chw: &mut [f32], w: usize, h: usize) {
        let n = w * h;
        if n == 0 || chw.len() != 3 * n {
            return;
        }
        let mut grey: Vec<f32> = (0..n).map(|i| (chw[i] + chw[n + i] + chw[2 * n + i]) / 3.0).collect();
        if self.denoise_sigma_px > 0.0 {
            grey = gaussian_blur(&grey, w, h, self.denoise_sigma_px);
        }
        match self.method {
            Method::None => {}
            Method::Gamma => gamma(&mut grey, self.target_mean),
            Method::Clahe => grey = clahe(&grey, w, h, self.tiles.max(1) as usize, self.clip_limit),
        }
        for c in 0..3 {
            chw[c * n..(c + 1) * n].copy_from_slice(&grey);
        }
    }
}

/// x ↦ x^γ with γ = ln(target) / ln(mean), so that the mean maps near `target`; a frame
/// already at or above it is left alone.
fn gamma(grey: &mut [f32], target: f32) {
    let mean = grey.iter().map(|&v| v as f64).sum::<f64>() / grey.len() as f64;
    if !(mean > 1e-6 && mean < target as f64) {
        return;
    }
    let g = ((target as f64).ln() / mean.ln()) as f32;
    grey.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0).powf(g));
}

const BINS: usize = 256;

/// CLAHE with `tiles` tiles across the long side. Each tile's histogram is clipped at
/// `clip_limit` × its mean bin count, the excess spread evenly over all bins, and its cumulative
/// sum is the tile's mapping, evaluated piecewise-linearly inside a bin (so that the sub-level
/// detail of a resized frame survives). A pixel blends the mappings of the four tiles whose
/// centres surround it, bilinearly by position.
fn clahe(grey: &[f32], w: usize, h: usize, tiles: usize, clip_limit: f32) -> Vec<f32> {
    let side = w.max(h).div_ceil(tiles).max(1);
    let (tx, ty) = (w.div_ceil(side), h.div_ceil(side));
    let bin = |v: f32| (v.clamp(0.0, 1.0) * BINS as f32).min(BINS as f32 - 1e-3);
    // maps[t][k]: the mapping at the lower edge of bin k (k = BINS is 1).
    let mut maps = vec![[0f32; BINS + 1]; tx * ty];
    for j in 0..ty {
        for i in 0..tx {
            let mut hist = [0f32; BINS];
            let (x0, x1, y0, y1) = (i * side, ((i + 1) * side).min(w), j * side, ((j + 1) * side).min(h));
            for y in y0..y1 {
                for &v in &grey[y * w + x0..y * w + x1] {
                    hist[bin(v) as usize] += 1.0;
                }
            }
            let count = ((x1 - x0) * (y1 - y0)) as f32;
            let limit = (clip_limit.max(1.0) * count / BINS as f32).max(1.0);
            let excess: f32 = hist.iter().map(|&c| (c - limit).max(0.0)).sum();
            let spread = excess / BINS as f32;
            let map = &mut maps[j * tx + i];
            let mut acc = 0f32;
            for k in 0..BINS {
                acc += hist[k].min(limit) + spread;
                map[k + 1] = acc / count;
            }
        }
    }
    // A tile's mapping at bin k, a fraction f into it.
    let lookup = |t: usize, (k, f): (usize, f32)| {
        let m = &maps[t];
        m[k] + f * (m[k + 1] - m[k])
    };
    // Tile-centre coordinates of a pixel: tile index and the weight of the next tile.
    let axis = |p: usize, n: usize| {
        let c = (p as f32 + 0.5) / side as f32 - 0.5;
        let lo = c.floor().clamp(0.0, (n - 1) as f32) as usize;
        let hi = (lo + 1).min(n - 1);
        let t = (c - lo as f32).clamp(0.0, 1.0);
        (lo, hi, if hi == lo { 0.0 } else { t })
    };
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let (j0, j1, fy) = axis(y, ty);
        for x in 0..w {
            let (i0, i1, fx) = axis(x, tx);
            let b = bin(grey[y * w + x]);
            let v = (b as usize, b.fract());
            let top = (1.0 - fx) * lookup(j0 * tx + i0, v) + fx * lookup(j0 * tx + i1, v);
            let bottom = (1.0 - fx) * lookup(j1 * tx + i0, v) + fx * lookup(j1 * tx + i1, v);
            out[y * w + x] = (1.0 - fy) * top + fy * bottom;
        }
    }
    out
}

/// Separable Gaussian blur (radius 3σ, edges clamped).
fn gaussian_blur(src: &[f32], w: usize, h: usize, sigma: f32) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r).map(|d| (-(d * d) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    let pass = |src: &[f32], along_x: bool| {
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0f32;
                for (o, &kv) in (-r..=r).zip(&k) {
                    let (xx, yy) = if along_x {
                        ((x as isize + o).clamp(0, w as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + o).clamp(0, h as isize - 1) as usize)
                    };
                    acc += kv * src[yy * w + xx];
                }
                out[y * w + x] = acc;
            }
        }
        out
    };
    pass(&pass(src, true), false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planes(grey: &[f32]) -> Vec<f32> {
        [grey, grey, grey].concat()
    }

    #[test]
    fn clahe_spreads_a_dark_ramp_over_the_range() {
        // A 64×64 horizontal ramp in [0, 0.05]: six stops under, what a night street looks like.
        let (w, h) = (64, 64);
        let grey: Vec<f32> = (0..w * h).map(|i| 0.05 * (i % w) as f32 / (w - 1) as f32).collect();
        let cfg = LowLightConfig { method: Method::Clahe, tiles: 1, clip_limit: 100.0, ..Default::default() };
        let mut chw = planes(&grey);
        cfg.apply(&mut chw, w, h);
        let row = &chw[..w];
        // One tile, no clipping: plain equalisation of a uniform ramp is the identity on ranks.
        assert!(row[0] < 0.05 && row[w - 1] > 0.95, "{} {}", row[0], row[w - 1]);
        assert!(row.windows(2).all(|p| p[1] >= p[0]), "monotone");
        // All three planes carry the remapped grey.
        assert_eq!(&chw[..w * h], &chw[2 * w * h..]);
    }

    #[test]
    fn clahe_clip_limit_bounds_the_gain() {
        // A flat tile with faint noise: unclipped it would be stretched to the full range.
        let (w, h) = (32, 32);
        let grey: Vec<f32> = (0..w * h).map(|i| 0.02 + 0.008 * ((i * 7919) % 13) as f32 / 12.0).collect();
        let spread = |clip: f32| {
            let mut chw = planes(&grey);
            LowLightConfig { method: Method::Clahe, tiles: 1, clip_limit: clip, ..Default::default() }.apply(&mut chw, w, h);
            let g = &chw[..w * h];
            g.iter().cloned().fold(f32::MIN, f32::max) - g.iter().cloned().fold(f32::MAX, f32::min)
        };
        assert!(spread(1.0) < 0.05, "clip 1 is the identity up to a shift: {}", spread(1.0));
        assert!(spread(1000.0) > 0.8, "unclipped: {}", spread(1000.0));
    }

    #[test]
    fn gamma_takes_the_mean_to_the_target_and_leaves_bright_frames() {
        let mut dark = vec![0.04f32; 100];
        gamma(&mut dark, 0.4);
        assert!((dark[0] - 0.4).abs() < 1e-4, "{}", dark[0]);
        let mut bright = vec![0.5f32; 100];
        gamma(&mut bright, 0.4);
        assert_eq!(bright[0], 0.5);
    }

    #[test]
    fn only_dark_frames_and_a_chosen_method_apply() {
        let cfg = LowLightConfig { method: Method::Clahe, below_brightness: 0.3, ..Default::default() };
        assert!(cfg.applies(Some(0.1)));
        assert!(!cfg.applies(Some(0.4)));
        assert!(!cfg.applies(None));
        assert!(!LowLightConfig { method: Method::None, ..cfg }.applies(Some(0.1)));
        assert!(LowLightConfig { method: Method::None, denoise_sigma_px: 1.0, ..cfg }.applies(Some(0.1)));
    }

    #[test]
    fn blur_keeps_the_mean_and_lowers_the_variance() {
        let (w, h) = (16, 16);
        let src: Vec<f32> = (0..w * h).map(|i| ((i * 31) % 7) as f32 / 7.0).collect();
        let out = gaussian_blur(&src, w, h, 1.0);
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        let var = |v: &[f32]| {
            let m = mean(v);
            v.iter().map(|x| (x - m).powi(2)).sum::<f32>() / v.len() as f32
        };
        assert!((mean(&src) - mean(&out)).abs() < 0.02);
        assert!(var(&out) < 0.5 * var(&src));
    }
}
