//! Dense XFeat outputs of one image, and sampling them at sub-pixel points.
//!
//! Coordinates: original-image pixels, COLMAP convention. Network pixel (x_net) maps to
//! x_orig = x_net * scale. Coarse cell (row i, col j) covers network pixels [8j, 8j+8) x
//! [8i, 8i+8), centre (8j+4, 8i+4), so in cell units u = x_net / 8 - 0.5 is the column.

/// Descriptor length of XFeat.
pub const DESC_DIM: usize = 64;
/// Side of a coarse cell in network pixels.
pub const CELL: usize = 8;

/// Dense XFeat outputs for one image.
#[derive(Clone, Debug)]
pub struct DenseFeatures {
    /// Network width / 8 and height / 8.
    pub cells_w: usize,
    pub cells_h: usize,
    /// [cells_h, cells_w, 64], row-major, each vector L2-normalised.
    pub descriptors: Vec<f32>,
    /// [cells_h*8, cells_w*8]: keypoint probability per network pixel (softmax over the 65
    /// channels, dustbin dropped, pixel-shuffled).
    pub heatmap: Vec<f32>,
    /// [cells_h, cells_w]: reliability in (0, 1).
    pub reliability: Vec<f32>,
    /// orig px = net px * scale.
    pub scale_x: f64,
    pub scale_y: f64,
}

impl DenseFeatures {
    /// Network input width and height in pixels.
    pub fn net_size(&self) -> (usize, usize) {
        (self.cells_w * CELL, self.cells_h * CELL)
    }

    /// The descriptor of cell (row, col); panics only on an out-of-range index (caller bug).
    pub fn descriptor(&self, row: usize, col: usize) -> &[f32] {
        let o = (row * self.cells_w + col) * DESC_DIM;
        &self.descriptors[o..o + DESC_DIM]
    }

    /// Centre of cell (row, col) in original-image pixels.
    pub fn cell_center(&self, row: usize, col: usize) -> [f64; 2] {
        [(col * CELL + CELL / 2) as f64 * self.scale_x, (row * CELL + CELL / 2) as f64 * self.scale_y]
    }

    /// Original-image point → continuous cell coordinates (u = column, v = row).
    pub fn to_cell(&self, p: [f64; 2]) -> [f64; 2] {
        [p[0] / self.scale_x / CELL as f64 - 0.5, p[1] / self.scale_y / CELL as f64 - 0.5]
    }

    /// Bilinear sample of the dense descriptors at points in ORIGINAL-image pixels,
    /// re-normalised. Points outside the image clamp to the border cells; a non-finite point
    /// yields an all-zero descriptor (it matches nothing under a dot product).
    pub fn sample_descriptors(&self, pts: &[[f64; 2]]) -> Vec<[f32; DESC_DIM]> {
        pts.iter().map(|&p| self.sample_descriptor(p)).collect()
    }

    /// Cell grid non-empty and consistent with the buffers (the fields are public).
    fn consistent(&self) -> bool {
        let cells = self.cells_w * self.cells_h;
        cells > 0 && self.descriptors.len() == cells * DESC_DIM && self.reliability.len() == cells
    }

    pub fn sample_descriptor(&self, p: [f64; 2]) -> [f32; DESC_DIM] {
        let mut out = [0f32; DESC_DIM];
        if !(p[0].is_finite() && p[1].is_finite() && self.consistent()) {
            return out;
        }
        let [u, v] = self.to_cell(p);
        let (taps, n) = bilinear_taps(u, v, self.cells_w, self.cells_h);
        for &(idx, w) in &taps[..n] {
            let d = &self.descriptors[idx * DESC_DIM..(idx + 1) * DESC_DIM];
            for k in 0..DESC_DIM {
                out[k] += w * d[k];
            }
        }
        normalize(&mut out);
        out
    }

    /// Bilinear reliability at a point in original-image pixels (border-clamped; 0 if non-finite).
    pub fn sample_reliability(&self, p: [f64; 2]) -> f32 {
        if !(p[0].is_finite() && p[1].is_finite() && self.consistent()) {
            return 0.0;
        }
        let [u, v] = self.to_cell(p);
        let (taps, n) = bilinear_taps(u, v, self.cells_w, self.cells_h);
        taps[..n].iter().map(|&(i, w)| w * self.reliability[i]).sum()
    }
}

/// Up to four (flat index, weight) taps of a border-clamped bilinear interpolation.
fn bilinear_taps(u: f64, v: f64, w: usize, h: usize) -> ([(usize, f32); 4], usize) {
    let u = u.clamp(0.0, (w - 1) as f64);
    let v = v.clamp(0.0, (h - 1) as f64);
    let (u0, v0) = (u.floor() as usize, v.floor() as usize);
    let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
    let (fu, fv) = ((u - u0 as f64) as f32, (v - v0 as f64) as f32);
    let taps = [
        (v0 * w + u0, (1.0 - fu) * (1.0 - fv)),
        (v0 * w + u1, fu * (1.0 - fv)),
        (v1 * w + u0, (1.0 - fu) * fv),
        (v1 * w + u1, fu * fv),
    ];
    (taps, 4)
}

/// In-place L2 normalisation; a zero vector stays zero.
pub fn normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 && n.is_finite() {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2x3 cells whose descriptor is e_(row*3+col) so interpolation weights are visible.
    fn toy() -> DenseFeatures {
        let (w, h) = (3, 2);
        let mut d = vec![0f32; w * h * DESC_DIM];
        for i in 0..w * h {
            d[i * DESC_DIM + i] = 1.0;
        }
        DenseFeatures { cells_w: w, cells_h: h, descriptors: d, heatmap: vec![0.0; w * h * 64], reliability: (0..6).map(|i| i as f32).collect(), scale_x: 2.0, scale_y: 2.0 }
    }

    #[test]
    fn sample_at_cell_centre_returns_cell_descriptor() {
        let f = toy();
        let c = f.cell_center(1, 2);
        assert_eq!(c, [40.0, 24.0]);
        let s = f.sample_descriptor(c);
        assert!((s[5] - 1.0).abs() < 1e-6);
        assert!((f.sample_reliability(c) - 5.0).abs() < 1e-6);
    }

    #[test]
    fn sample_between_cells_is_bilinear_and_normalised() {
        let f = toy();
        let a = f.cell_center(0, 0);
        let b = f.cell_center(0, 1);
        let s = f.sample_descriptor([(a[0] + b[0]) / 2.0, a[1]]);
        let h = 1.0 / 2f32.sqrt();
        assert!((s[0] - h).abs() < 1e-6 && (s[1] - h).abs() < 1e-6);
        assert!((s.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn outside_points_clamp_and_nan_gives_zero() {
        let f = toy();
        let s = f.sample_descriptor([-1000.0, 1e9]);
        assert!((s[3] - 1.0).abs() < 1e-6); // row 1, col 0
        let z = f.sample_descriptor([f64::NAN, 3.0]);
        assert!(z.iter().all(|&x| x == 0.0));
        assert_eq!(f.sample_reliability([f64::INFINITY, 0.0]), 0.0);
        let mut broken = toy();
        broken.descriptors.truncate(10);
        assert!(broken.sample_descriptor([1.0, 1.0]).iter().all(|&x| x == 0.0), "inconsistent buffers: zero, no panic");
    }
}
