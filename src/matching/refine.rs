//! Sub-pixel refinement of a matched coarse cell, two ways (`super::Refinement`):
//!
//! - [`refine_by_descriptor`] (the default): the peak of the point descriptor's similarity to the
//!   bilinearly sampled dense map within ±1 cell. SfM points are not XFeat corners, so this beats
//!   the heatmap on the demo map (README, "Calibration").
//! - [`KeypointHeatmap::soft_argmax`]: the soft-argmax of the keypoint heatmap inside the matched
//!   8×8 cell plus a 1-cell margin (a 24×24 window, clipped at the borders).
//!
//! The soft-argmax runs on the log-heatmap (XFeat's heatmap is a softmax output, so ln h are its
//! logits up to a per-cell constant) with temperature T: w = exp((ln h - ln h_max)/T) = (h/h_max)^(1/T).
//! Default T = 0.25 (weights h⁴), chosen on synthetic peaks: a softmax on the probabilities
//! themselves is dragged toward the window centre by the 24×24 background (576 pixels × e^(-Δ/T)),
//! while on the logits T = 0.25 suppresses a 1 % background completely and still interpolates:
//! max error 0.03 px for Gaussian peaks of σ = 1 px, < 0.001 px for σ ≥ 1.5 px (T = 0.1: 0.25 px;
//! T = 0.5: 0.29 px). Peaks narrower than ~0.7 px cannot be interpolated by any centroid.
//! A window without positive values falls back to the cell centre.

use super::MatchError;

/// The network-resolution keypoint heatmap, row-major [cells_h·8 × cells_w·8].
#[derive(Debug, Clone, Copy)]
pub struct KeypointHeatmap<'a> {
    pub data: &'a [f32],
    pub cells_w: usize,
    pub cells_h: usize,
}

/// Side of a coarse cell in network pixels.
pub const CELL: usize = 8;

impl<'a> KeypointHeatmap<'a> {
    pub fn new(data: &'a [f32], cells_w: usize, cells_h: usize) -> Result<Self, MatchError> {
        let want = cells_w.checked_mul(cells_h).and_then(|n| n.checked_mul(CELL * CELL));
        if want != Some(data.len()) {
            return Err(MatchError::Shape(format!(
                "heatmap has {} values; {}×{} cells need {}×{} = {:?}",
                data.len(),
                cells_w,
                cells_h,
                cells_w * CELL,
                cells_h * CELL,
                want
            )));
        }
        Ok(Self { data, cells_w, cells_h })
    }

    /// Sub-pixel keypoint position in network pixels (COLMAP convention, pixel centres at +0.5)
    /// for coarse cell `cell` (row-major index).
    pub fn soft_argmax(&self, cell: usize, temperature: f32) -> Result<[f64; 2], MatchError> {
        if cell >= self.cells_w * self.cells_h {
            return Err(MatchError::Shape(format!("cell {cell} is outside {}×{} cells", self.cells_w, self.cells_h)));
        }
        if !(temperature.is_finite() && temperature > 0.0) {
            return Err(MatchError::Config(format!("soft-argmax temperature {temperature} must be finite and > 0")));
        }
        let (row, col) = (cell / self.cells_w, cell % self.cells_w);
        let w = self.cells_w * CELL;
        let (x0, x1) = ((col * CELL).saturating_sub(CELL), ((col + 2) * CELL).min(w));
        let (y0, y1) = ((row * CELL).saturating_sub(CELL), ((row + 2) * CELL).min(self.cells_h * CELL));
        let window = |y: usize| &self.data[y * w + x0..y * w + x1];
        let h_max = (y0..y1).flat_map(window).copied().filter(|v| v.is_finite() && *v > 0.0).fold(0.0f32, f32::max);
        let centre = cell_centre(cell, self.cells_w);
        if h_max <= 0.0 {
            return Ok(centre);
        }
        let (inv_t, ln_max) = (1.0 / temperature as f64, (h_max as f64).ln());
        let (mut sw, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
        for y in y0..y1 {
            for (dx, &h) in window(y).iter().enumerate() {
                if !(h.is_finite() && h > 0.0) {
                    continue;
                }
                let wgt = (((h as f64).ln() - ln_max) * inv_t).exp();
                sw += wgt;
                sx += wgt * ((x0 + dx) as f64 + 0.5);
                sy += wgt * (y as f64 + 0.5);
            }
        }
        Ok(if sw > 0.0 { [sx / sw, sy / sw] } else { centre })
    }
}

/// The centre of coarse cell `cell` (row-major) in network pixels.
pub fn cell_centre(cell: usize, cells_w: usize) -> [f64; 2] {
    [((cell % cells_w) * CELL) as f64 + 4.0, ((cell / cells_w) * CELL) as f64 + 4.0]
}

/// Descriptor-guided refinement: the map point's descriptor is the average of dense features
/// sampled bilinearly at its exact observations, so the query's dense map, sampled the same way,
/// is most similar to it where the point projects. Search ±1 cell around the matched cell's
/// centre on a grid of `steps` per cell, then refine the best sample with a parabola per axis.
/// `dense` is [cells_h × cells_w × 64] (unit rows); returns network pixels (pixel centres +0.5).
pub fn refine_by_descriptor(
    dense: &[f32],
    cells_w: usize,
    cells_h: usize,
    cell: usize,
    point: &[f32],
    steps: usize,
) -> [f64; 2] {
    const D: usize = super::DESCRIPTOR_DIM;
    let (row, col) = ((cell / cells_w) as f64, (cell % cells_w) as f64);
    let steps = steps.max(1);
    let n = 2 * steps + 1;
    // Similarity at cell coordinates (u, v) = (col, row) + offset; bilinear over cell centres.
    let sim = |u: f64, v: f64| -> f32 {
        let u = u.clamp(0.0, (cells_w - 1) as f64);
        let v = v.clamp(0.0, (cells_h - 1) as f64);
        let (u0, v0) = (u.floor() as usize, v.floor() as usize);
        let (u1, v1) = ((u0 + 1).min(cells_w - 1), (v0 + 1).min(cells_h - 1));
        let (fu, fv) = ((u - u0 as f64) as f32, (v - v0 as f64) as f32);
        let mut acc = [0f32; D];
        for (r, c, w) in [(v0, u0, (1.0 - fu) * (1.0 - fv)), (v0, u1, fu * (1.0 - fv)), (v1, u0, (1.0 - fu) * fv), (v1, u1, fu * fv)] {
            let d = &dense[(r * cells_w + c) * D..(r * cells_w + c + 1) * D];
            for k in 0..D {
                acc[k] += w * d[k];
            }
        }
        let norm = acc.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        acc.iter().zip(point).map(|(a, p)| a * p).sum::<f32>() / norm
    };
    let at = |i: usize, j: usize| (col + (j as f64 - steps as f64) / steps as f64, row + (i as f64 - steps as f64) / steps as f64);
    let mut grid = vec![f32::MIN; n * n];
    let mut best = (0usize, 0usize);
    for i in 0..n {
        for j in 0..n {
            let (u, v) = at(i, j);
            grid[i * n + j] = sim(u, v);
            if grid[i * n + j] > grid[best.0 * n + best.1] {
                best = (i, j);
            }
        }
    }
    // Parabolic vertex along each axis where both neighbours exist.
    let vertex = |a: f32, b: f32, c: f32| -> f64 {
        let den = (a - 2.0 * b + c) as f64;
        if den < -1e-9 { (0.5 * (a - c) as f64 / den).clamp(-0.5, 0.5) } else { 0.0 }
    };
    let (bi, bj) = best;
    let dx = if bj > 0 && bj + 1 < n { vertex(grid[bi * n + bj - 1], grid[bi * n + bj], grid[bi * n + bj + 1]) } else { 0.0 };
    let dy = if bi > 0 && bi + 1 < n { vertex(grid[(bi - 1) * n + bj], grid[bi * n + bj], grid[(bi + 1) * n + bj]) } else { 0.0 };
    let (u, v) = at(bi, bj);
    let (u, v) = (u + dx / steps as f64, v + dy / steps as f64);
    // Cell coordinate u is the column of cell centres: net x = 8 (u + 0.5).
    [(u + 0.5) * CELL as f64, (v + 0.5) * CELL as f64]
}
