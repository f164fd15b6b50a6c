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

use super::kernels;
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
    // Every sample within ±1 cell blends (bilinearly) cells of the 3×3 block around the matched
    // cell; a fourth row or column can only enter with weight 0. The blend is linear, so
    // <Σ w_k d_k, p> = Σ w_k <d_k, p> and ‖Σ w_k d_k‖² = Σ w_k w_l <d_k, d_l>: the block's 9
    // similarities and its Gram matrix, computed once, replace a 64-D blend per sample.
    let (r0, c0) = ((cell / cells_w).saturating_sub(1), (cell % cells_w).saturating_sub(1));
    let (r1, c1) = ((cell / cells_w + 1).min(cells_h - 1), (cell % cells_w + 1).min(cells_w - 1));
    let desc = |k: usize| {
        let (r, c) = (r0 + k / 3, c0 + k % 3);
        &dense[(r * cells_w + c) * D..(r * cells_w + c + 1) * D]
    };
    let present = |k: usize| r0 + k / 3 <= r1 && c0 + k % 3 <= c1;
    let mut to_point = [0f32; 9];
    let mut gram = [0f32; 81];
    for k in (0..9).filter(|&k| present(k)) {
        to_point[k] = kernels::dot(desc(k), point);
        // Only cells of one 2×2 blend meet in a sample: neighbours, diagonals included.
        for l in (k..9).filter(|&l| present(l) && (l / 3).abs_diff(k / 3) <= 1 && (l % 3).abs_diff(k % 3) <= 1) {
            let g = kernels::dot(desc(k), desc(l));
            (gram[k * 9 + l], gram[l * 9 + k]) = (g, g);
        }
    }
    // Offsets past the map's edge are clamped onto it: the similarity there is the edge's anyway,
    // and an unclamped tie would place a border match outside the image.
    let at = |i: usize, j: usize| {
        let u = col + (j as f64 - steps as f64) / steps as f64;
        let v = row + (i as f64 - steps as f64) / steps as f64;
        (u.clamp(0.0, (cells_w - 1) as f64), v.clamp(0.0, (cells_h - 1) as f64))
    };
    // Per axis and grid step: the block row (column) of the lower cell centre and the fraction
    // towards the next. A fraction is 0 wherever the next would leave the block or the map.
    let axis = |x: f64, first: usize| (x.floor() as usize - first, (x - x.floor()) as f32);
    let rows: Vec<(usize, f32)> = (0..n).map(|i| axis(at(i, 0).1, r0)).collect();
    let cols: Vec<(usize, f32)> = (0..n).map(|j| axis(at(0, j).0, c0)).collect();
    // The cosine of the bilinear blend at a grid step: Σ w_k <d_k, p> / √(Σ w_k w_l <d_k, d_l>).
    let sim = |(a, fv): (usize, f32), (b, fu): (usize, f32)| -> f32 {
        let (a1, b1) = ((a + 1).min(2), (b + 1).min(2));
        let k = [a * 3 + b, a * 3 + b1, a1 * 3 + b, a1 * 3 + b1];
        let w = [(1.0 - fu) * (1.0 - fv), fu * (1.0 - fv), (1.0 - fu) * fv, fu * fv];
        let num: f32 = (0..4).map(|s| w[s] * to_point[k[s]]).sum();
        let sq: f32 = (0..4).map(|s| w[s] * (0..4).map(|t| w[t] * gram[k[s] * 9 + k[t]]).sum::<f32>()).sum();
        num / sq.max(0.0).sqrt().max(1e-12)
    };
    let mut grid = vec![f32::MIN; n * n];
    let mut best = (0usize, 0usize);
    for (i, &r) in rows.iter().enumerate() {
        for (j, &c) in cols.iter().enumerate() {
            let s = sim(r, c);
            grid[i * n + j] = s;
            if s > grid[best.0 * n + best.1] {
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
    let (u, v) = ((u + dx / steps as f64).clamp(0.0, (cells_w - 1) as f64), (v + dy / steps as f64).clamp(0.0, (cells_h - 1) as f64));
    // Cell coordinate u is the column of cell centres: net x = 8 (u + 0.5).
    [(u + 0.5) * CELL as f64, (v + 0.5) * CELL as f64]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    const D: usize = crate::matching::DESCRIPTOR_DIM;
    const STEPS: usize = 4; // what the localizer uses

    /// A [cells_h × cells_w × D] map of random unit descriptors.
    fn dense_map(cells_w: usize, cells_h: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let mut d: Vec<f32> = (0..cells_w * cells_h * D).map(|_| rng.random::<f32>() - 0.5).collect();
        for row in d.chunks_mut(D) {
            let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            row.iter_mut().for_each(|x| *x /= n);
        }
        d
    }

    /// The unit descriptor bilinearly interpolated between the cell centres at cell coordinates
    /// (u, v): cell (col, row) has its centre at (col, row), i.e. network pixel 8·(col + 0.5).
    fn sample(dense: &[f32], cells_w: usize, u: f64, v: f64) -> Vec<f32> {
        let (c0, r0) = (u.floor() as usize, v.floor() as usize);
        let (fu, fv) = ((u - c0 as f64) as f32, (v - r0 as f64) as f32);
        let at = |r: usize, c: usize| &dense[(r * cells_w + c) * D..(r * cells_w + c + 1) * D];
        let mut s = vec![0f32; D];
        for (r, c, w) in [(r0, c0, (1.0 - fu) * (1.0 - fv)), (r0, c0 + 1, fu * (1.0 - fv)), (r0 + 1, c0, (1.0 - fu) * fv), (r0 + 1, c0 + 1, fu * fv)] {
            if w == 0.0 {
                continue; // also keeps (c0 + 1, r0 + 1) in range on the last column / row
            }
            s.iter_mut().zip(at(r, c)).for_each(|(a, b)| *a += w * b);
        }
        let n = s.iter().map(|x| x * x).sum::<f32>().sqrt();
        s.iter_mut().for_each(|x| *x /= n);
        s
    }

    fn net_px(u: f64, v: f64) -> [f64; 2] {
        [(u + 0.5) * CELL as f64, (v + 0.5) * CELL as f64]
    }

    /// The search as first written: every grid sample blends the 64-D descriptors and takes the
    /// cosine (the oracle of the Gram-matrix form).
    fn blended_search(dense: &[f32], cw: usize, ch: usize, cell: usize, point: &[f32], steps: usize) -> (usize, usize) {
        let (row, col) = ((cell / cw) as f64, (cell % cw) as f64);
        let n = 2 * steps + 1;
        let mut best = (f32::MIN, 0, 0);
        for i in 0..n {
            for j in 0..n {
                let u = (col + (j as f64 - steps as f64) / steps as f64).clamp(0.0, (cw - 1) as f64);
                let v = (row + (i as f64 - steps as f64) / steps as f64).clamp(0.0, (ch - 1) as f64);
                let (u0, v0) = (u.floor() as usize, v.floor() as usize);
                let (u1, v1) = ((u0 + 1).min(cw - 1), (v0 + 1).min(ch - 1));
                let (fu, fv) = ((u - u0 as f64) as f32, (v - v0 as f64) as f32);
                let mut acc = [0f32; D];
                for (r, c, w) in [(v0, u0, (1.0 - fu) * (1.0 - fv)), (v0, u1, fu * (1.0 - fv)), (v1, u0, (1.0 - fu) * fv), (v1, u1, fu * fv)] {
                    acc.iter_mut().zip(&dense[(r * cw + c) * D..(r * cw + c + 1) * D]).for_each(|(a, d)| *a += w * d);
                }
                let norm = acc.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
                let s = acc.iter().zip(point).map(|(a, p)| a * p).sum::<f32>() / norm;
                if s > best.0 {
                    best = (s, i, j);
                }
            }
        }
        (best.1, best.2)
    }

    #[test]
    fn the_gram_form_picks_the_sample_the_blended_descriptors_pick() {
        // Interior, edge and corner cells; points near the cell, far from it and random. The
        // refined position must lie within half a grid step of the oracle's best sample.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        // Maps one cell wide or high too: the block then has missing rows or columns.
        for (seed, (cw, ch)) in (0..16).map(|s| (s, (9, 7))).chain([(16, (1, 5)), (17, (5, 1)), (18, (2, 2)), (19, (1, 1))]) {
            let dense = dense_map(cw, ch, 200 + seed);
            let interior = [3 * cw + 4, 2 * cw, cw + cw - 1].into_iter().filter(|&c| cw >= 5 && ch >= 4 && c < cw * ch);
            for cell in [0, cw - 1, (ch - 1) * cw, ch * cw - 1].into_iter().chain(interior) {
                let (col, row) = ((cell % cw) as f64, (cell / cw) as f64);
                let near = sample(&dense, cw, (col + rng.random_range(-0.9..0.9)).clamp(0.0, (cw - 1) as f64), (row + rng.random_range(-0.9..0.9)).clamp(0.0, (ch - 1) as f64));
                let random: Vec<f32> = (0..D).map(|_| rng.random::<f32>() - 0.5).collect();
                for point in [&near[..], &random[..]] {
                    let (i, j) = blended_search(&dense, cw, ch, cell, point, STEPS);
                    let s = STEPS as f64;
                    let u = (col + (j as f64 - s) / s).clamp(0.0, (cw - 1) as f64);
                    let v = (row + (i as f64 - s) / s).clamp(0.0, (ch - 1) as f64);
                    let [x, y] = refine_by_descriptor(&dense, cw, ch, cell, point, STEPS);
                    let [wx, wy] = net_px(u, v);
                    let tol = 0.5 * CELL as f64 / s + 1e-9;
                    assert!((x - wx).abs() <= tol && (y - wy).abs() <= tol, "seed {seed}, cell {cell}: ({x}, {y}) against the oracle's sample ({wx}, {wy})");
                }
            }
        }
    }

    #[test]
    fn border_matches_stay_inside_the_feature_map() {
        // A point whose descriptor is exactly a border cell's: every offset past the edge ties
        // with the edge, and the answer must still be a position inside the map.
        let (cw, ch) = (6, 5);
        let dense = dense_map(cw, ch, 7);
        for cell in [0, cw - 1, (ch - 1) * cw, ch * cw - 1, 2 * cw, 3] {
            let point = dense[cell * D..(cell + 1) * D].to_vec();
            let [x, y] = refine_by_descriptor(&dense, cw, ch, cell, &point, STEPS);
            let (lo, hi_x, hi_y) = (0.5 * CELL as f64, (cw as f64 - 0.5) * CELL as f64, (ch as f64 - 0.5) * CELL as f64);
            assert!((lo..=hi_x).contains(&x) && (lo..=hi_y).contains(&y), "cell {cell}: ({x}, {y}) outside [{lo}, {hi_x}] × [{lo}, {hi_y}]");
        }
    }

    #[test]
    fn recovers_a_sub_cell_position() {
        let (cw, ch) = (12, 10);
        let (col, row) = (5usize, 4usize);
        let cell = row * cw + col;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let mut errors = Vec::new();
        for k in 0..64 {
            let dense = dense_map(cw, ch, 100 + k);
            let (du, dv) = (rng.random_range(-0.9..0.9), rng.random_range(-0.9..0.9));
            let (u, v) = (col as f64 + du, row as f64 + dv);
            let got = refine_by_descriptor(&dense, cw, ch, cell, &sample(&dense, cw, u, v), STEPS);
            let want = net_px(u, v);
            let err = (got[0] - want[0]).hypot(got[1] - want[1]);
            // The best grid sample is about half a step (1 px) from the peak per axis and the
            // parabola moves it by at most half a step: far under a cell's half (4 px).
            assert!(err < 2.0, "offset ({du:.3}, {dv:.3}) cells: got {got:?}, want {want:?} ({err:.3} px off)");
            errors.push(err);
        }
        // The similarity is not a parabola across cell borders, so single points can be ~1 px
        // off, but on average the refinement must beat the grid alone (≈ 0.8 px here).
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(mean < 0.5, "mean error {mean:.3} px over {} positions", errors.len());
    }

    #[test]
    fn a_peak_on_the_border_of_the_search_window() {
        let (cw, ch) = (12, 10);
        let dense = dense_map(cw, ch, 2);
        let (col, row) = (5usize, 4usize);
        let cell = row * cw + col;
        let (c, r) = (col as f64, row as f64);
        // On the window's corners the best sample has no neighbour beyond it: no parabola, the
        // sample itself, exactly.
        for (u, v) in [(c + 1.0, r - 1.0), (c - 1.0, r + 1.0), (c + 1.0, r + 1.0), (c - 1.0, r - 1.0)] {
            let got = refine_by_descriptor(&dense, cw, ch, cell, &sample(&dense, cw, u, v), STEPS);
            let want = net_px(u, v);
            assert!((got[0] - want[0]).abs() < 1e-9 && (got[1] - want[1]).abs() < 1e-9, "corner ({u}, {v}): got {got:?}, want {want:?}");
        }
        // On one edge: exact across it, refined along it.
        let (u, v) = (c + 1.0, r + 0.3);
        let got = refine_by_descriptor(&dense, cw, ch, cell, &sample(&dense, cw, u, v), STEPS);
        let want = net_px(u, v);
        assert!((got[0] - want[0]).abs() < 1e-9 && (got[1] - want[1]).abs() < 1.0, "edge ({u}, {v}): got {got:?}, want {want:?}");
    }

    #[test]
    fn the_result_stays_within_the_search_window() {
        let (cw, ch) = (12, 10);
        let dense = dense_map(cw, ch, 3);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        // Peaks far outside the ±1-cell window (descriptors of distant cells) and random points,
        // around interior cells and the image's corner and edge cells.
        for cell in [0, cw - 1, (ch - 1) * cw, ch * cw - 1, 3 * cw + 6, 5 * cw, 2 * cw + cw - 1] {
            let (col, row) = ((cell % cw) as f64, (cell / cw) as f64);
            let far = ((cell + 5 * cw + 6) % (cw * ch)) * D;
            let random: Vec<f32> = (0..D).map(|_| rng.random::<f32>() - 0.5).collect();
            for point in [&dense[far..far + D], &random[..]] {
                let [x, y] = refine_by_descriptor(&dense, cw, ch, cell, point, STEPS);
                let [cx, cy] = net_px(col, row);
                assert!(
                    (x - cx).abs() <= CELL as f64 + 1e-9 && (y - cy).abs() <= CELL as f64 + 1e-9,
                    "cell {cell}: ({x}, {y}) is more than a cell from the centre ({cx}, {cy})"
                );
            }
        }
    }
}
