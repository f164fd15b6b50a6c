use rand::{Rng, SeedableRng};

use super::*;

const D: usize = DESCRIPTOR_DIM;

/// Rows of 64-D descriptors from their first few components.
fn rows(v: &[&[f32]]) -> Vec<f32> {
    let mut out = vec![0.0; v.len() * D];
    for (i, r) in v.iter().enumerate() {
        out[i * D..i * D + r.len()].copy_from_slice(r);
    }
    out
}

/// Points for the exact f32 product (faer); the SIMD products are tested against it.
fn f32_points(p: &[f32]) -> PointDescriptors {
    PointDescriptors::for_product(p, Product::F32).unwrap()
}

fn params(threads: usize, block: usize) -> DualSoftmaxParams {
    DualSoftmaxParams { temperature: 0.1, row_block: block, threads, ..Default::default() }
}

fn pairs(r: &MatchResult) -> Vec<(u32, u32)> {
    r.matches.iter().map(|m| (m.cell, m.point)).collect()
}

#[test]
fn two_by_three_hand_computed() {
    // q0 = e1, q1 = e2; p0 = e1, p1 = e2, p2 = (e1 + e2)/√2.  C = 10·[[1, 0, s], [0, 1, s]], s = 1/√2.
    let s = std::f32::consts::FRAC_1_SQRT_2;
    let q = rows(&[&[1.0], &[0.0, 1.0]]);
    let pts = f32_points(&rows(&[&[1.0], &[0.0, 1.0], &[s, s]]));
    let r = match_descriptors(&q, &pts, &params(1, 32), 0.0).unwrap();
    assert_eq!(pairs(&r), vec![(0, 0), (1, 1)]);
    assert_eq!(r.num_mutual, 2);
    // P_00 = softmax_row · softmax_col = e^10/(e^10 + 1 + e^{10 s}) · e^10/(e^10 + 1).
    let (e10, es) = (10f64.exp(), (10.0 * s as f64).exp());
    let want = e10 / (e10 + 1.0 + es) * e10 / (e10 + 1.0);
    for m in &r.matches {
        assert!((m.confidence as f64 - want).abs() < 1e-5, "{} vs {want}", m.confidence);
    }
    // Threshold just above / below the confidence.
    assert_eq!(match_descriptors(&q, &pts, &params(1, 32), want as f32 + 1e-4).unwrap().matches.len(), 0);
    let r = match_descriptors(&q, &pts, &params(1, 32), want as f32 - 1e-4).unwrap();
    assert_eq!((r.matches.len(), r.num_mutual), (2, 2));
    // The default (SIMD where available) product: these levels quantise exactly.
    let fast = PointDescriptors::from_f32(&rows(&[&[1.0], &[0.0, 1.0], &[s, s]])).unwrap();
    let r = match_descriptors(&q, &fast, &params(2, 32), 0.0).unwrap();
    assert_eq!(pairs(&r), vec![(0, 0), (1, 1)]);
    assert!((r.matches[0].confidence as f64 - want).abs() < 1e-3 * want, "{:?}", fast.product());
}

#[test]
fn three_by_three_permutation() {
    let q = rows(&[&[1.0], &[0.0, 1.0], &[0.0, 0.0, 1.0]]);
    let pts = f32_points(&rows(&[&[0.0, 0.0, 1.0], &[1.0], &[0.0, 1.0]]));
    let r = match_descriptors(&q, &pts, &params(2, 1), 0.0).unwrap();
    assert_eq!(pairs(&r), vec![(0, 1), (1, 2), (2, 0)]);
}

#[test]
fn non_mutual_pairs_are_dropped() {
    // q0 = e1 and q1 ≈ e1 both prefer p0 = e1; only q0 is mutual. p1 = e3 prefers q1 (its row sum
    // is smaller) but q1 prefers p0, so p1 stays unmatched.
    let n = (1.0f32 + 0.01).sqrt();
    let q = rows(&[&[1.0], &[1.0 / n, 0.1 / n]]);
    let pts = f32_points(&rows(&[&[1.0], &[0.0, 0.0, 1.0]]));
    let r = match_descriptors(&q, &pts, &params(1, 32), 0.0).unwrap();
    assert_eq!(pairs(&r), vec![(0, 0)]);
    assert_eq!(r.num_mutual, 1);
}

/// Dense f64 reference: full C, row and column softmax with max subtraction, MNN on P.
fn reference(q: &[f32], p: &[f32], tau: f64) -> Vec<(u32, u32, f64)> {
    let norm = |r: &[f32]| -> Vec<f64> {
        let n = r.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        r.iter().map(|&v| v as f64 / n).collect()
    };
    let qs: Vec<Vec<f64>> = q.chunks(D).map(norm).collect();
    let ps: Vec<Vec<f64>> = p.chunks(D).map(norm).collect();
    let (m, n) = (qs.len(), ps.len());
    let c: Vec<Vec<f64>> = qs.iter().map(|a| ps.iter().map(|b| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>() / tau).collect()).collect();
    let mut pr = vec![vec![0.0; n]; m];
    for i in 0..m {
        let mx = c[i].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = c[i].iter().map(|v| (v - mx).exp()).sum();
        for j in 0..n {
            pr[i][j] = (c[i][j] - mx).exp() / s;
        }
    }
    for j in 0..n {
        let mx = (0..m).map(|i| c[i][j]).fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = (0..m).map(|i| (c[i][j] - mx).exp()).sum();
        for i in 0..m {
            pr[i][j] *= (c[i][j] - mx).exp() / s;
        }
    }
    let mut out = Vec::new();
    for i in 0..m {
        let j = (0..n).fold(0, |b, j| if pr[i][j] > pr[i][b] { j } else { b });
        let ib = (0..m).fold(0, |b, k| if pr[k][j] > pr[b][j] { k } else { b });
        if ib == i {
            out.push((i as u32, j as u32, pr[i][j]));
        }
    }
    out
}

fn random_problem(seed: u64, m: usize, n: usize) -> (Vec<f32>, Vec<f32>) {
    random_problem_planted(seed, m, n, false)
}

/// `distinct`: each query row is planted at most once (no near-duplicate points, hence no near-ties).
fn random_problem_planted(seed: u64, m: usize, n: usize, distinct: bool) -> (Vec<f32>, Vec<f32>) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let q: Vec<f32> = (0..m * D).map(|_| rng.random::<f32>() - 0.5).collect();
    let mut p: Vec<f32> = (0..n * D).map(|_| rng.random::<f32>() - 0.5).collect();
    // Plant noisy copies so that there are confident matches as well as ambiguous ones.
    for j in 0..n / 2 {
        if distinct && j >= m {
            break;
        }
        let i = if distinct { j } else { rng.random_range(0..m) };
        for k in 0..D {
            p[j * D + k] = q[i * D + k] + 0.05 * (rng.random::<f32>() - 0.5);
        }
    }
    (q, p)
}

#[test]
fn tiled_threaded_matches_dense_reference() {
    let (mut recomputed, mut rescored) = (0, 0);
    for &(seed, m, n, threads, block) in &[(1, 37, 53, 1, 8), (2, 37, 53, 2, 5), (3, 64, 17, 2, 32), (4, 1, 9, 2, 4), (5, 9, 1, 3, 2), (6, 100, 250, 2, 7)] {
        let (q, p) = random_problem(seed, m, n);
        let want = reference(&q, &p, 0.1);
        let pts = f32_points(&p);
        let got = match_descriptors(&q, &pts, &params(threads, block), 0.0).unwrap();
        assert_eq!(pairs(&got), want.iter().map(|w| (w.0, w.1)).collect::<Vec<_>>(), "seed {seed}");
        for (g, w) in got.matches.iter().zip(&want) {
            assert!((g.confidence as f64 - w.2).abs() <= 1e-4 * w.2.max(1e-3), "seed {seed}: {} vs {}", g.confidence, w.2);
        }
        // Exact for any margin: Δ = 0 leaves most rows uncertified, Δ = 2 keeps all.
        for margin in [0.0, 2.0] {
            let p2 = DualSoftmaxParams { candidate_margin: margin, ..params(threads, block) };
            let alt = match_descriptors(&q, &pts, &p2, 0.0).unwrap();
            assert_eq!(pairs(&alt), pairs(&got), "seed {seed} margin {margin}");
            if margin == 0.0 && m > 8 && n > 8 {
                assert!(alt.rows_recomputed + alt.rows_rescored > 0, "seed {seed}: none recomputed or rescored of {} mutual", alt.num_mutual);
                (recomputed, rescored) = (recomputed + alt.rows_recomputed, rescored + alt.rows_rescored);
            }
        }
        // The threshold only removes pairs.
        let th = match_descriptors(&q, &pts, &params(threads, block), 0.05).unwrap();
        assert_eq!(th.num_mutual, got.num_mutual);
        assert_eq!(th.matches.len(), want.iter().filter(|w| w.2 >= 0.05).count(), "seed {seed}");
    }
    // Both ways of settling an uncertified row ran (and were exact above).
    assert!(recomputed > 0 && rescored > 0, "recomputed {recomputed}, rescored {rescored}");
}

/// A row whose winner is a column it does not keep: row 0 equals A, but four more rows lean
/// to A and away from B (cos 0.95 with A, 0.80 with B), so A's column sum is three times B's
/// and B (cos 0.95 with row 0, outside Δ = 0) wins row 0's dual-softmax. Thirty-two filler
/// columns, each the double of three rows, keep the columns that could beat A few, so the row is
/// settled by rescoring them, not by the second product.
#[test]
fn a_winner_outside_the_kept_columns_is_found_by_rescoring() {
    let (c, s) = (0.95f32, (1.0f32 - 0.95 * 0.95).sqrt());
    let mut q = vec![rows(&[&[1.0]])];
    q.extend((0..4).map(|_| rows(&[&[c, -s]])));
    let mut p = vec![rows(&[&[1.0]]), rows(&[&[c, s]])];
    for k in 0..32 {
        let mut e = vec![0.0f32; D];
        e[2 + k] = 1.0;
        p.push(e.clone());
        q.extend((0..3).map(|_| e.clone()));
    }
    let (q, p) = (q.concat(), p.concat());
    let want = reference(&q, &p, 0.1);
    assert!(want.iter().any(|w| (w.0, w.1) == (0, 1)), "the problem lost its point: {want:?}");
    let params = DualSoftmaxParams { candidate_margin: 0.0, ..params(1, 8) };
    let got = match_descriptors(&q, &f32_points(&p), &params, 0.0).unwrap();
    assert_eq!(pairs(&got), want.iter().map(|w| (w.0, w.1)).collect::<Vec<_>>());
    assert!(got.rows_rescored > 0 && got.rows_recomputed == 0, "rescored {}, recomputed {}", got.rows_rescored, got.rows_recomputed);
}

#[test]
fn simd_products_agree_with_f32() {
    for (product, tol) in [(Product::Bf16, 0.02f32), (Product::Int8, 0.06)] {
    for &(seed, m, n, block) in &[(11, 37, 53, 8), (12, 100, 250, 7), (13, 300, 500, 128)] {
        let (q, p) = random_problem_planted(seed, m, n, true);
        let exact = match_descriptors(&q, &f32_points(&p), &params(2, block), 0.0).unwrap();
        let pts = PointDescriptors::for_product(&p, product).unwrap();
        let fast = match_descriptors(&q, &pts, &params(2, block), 0.0).unwrap();
        if pts.product() == Product::F32 {
            assert_eq!(pairs(&fast), pairs(&exact));
            continue;
        }
        // Weak, ambiguous pairs may flip on near-ties; every confident pair must survive.
        let strong: Vec<_> = exact.matches.iter().filter(|e| e.confidence >= 0.05).collect();
        assert!(!strong.is_empty());
        for e in strong {
            let f = fast.matches.iter().find(|f| (f.cell, f.point) == (e.cell, e.point));
            let f = f.unwrap_or_else(|| panic!("seed {seed}: lost {e:?}"));
            assert!((f.confidence - e.confidence).abs() <= tol * e.confidence, "{product:?}: {} vs {}", f.confidence, e.confidence);
        }
        assert!(fast.num_mutual.abs_diff(exact.num_mutual) <= exact.num_mutual / 20 + 1, "{product:?}");
    }
    }
}

#[test]
fn f16_points_give_the_same_matches() {
    // The f16 rounding alone, on the exact product: an approximate product's own rounding has
    // its tests, and on random descriptors (near-ties everywhere) it would be counted twice.
    let (q, p) = random_problem(9, 40, 60);
    let p16: Vec<half::f16> = p.iter().map(|&v| half::f16::from_f32(v)).collect();
    let widened: Vec<f32> = p16.iter().map(|h| h.to_f32()).collect();
    assert_eq!(PointDescriptors::from_f16(&p16).unwrap().as_slice(), f32_points(&widened).as_slice());
    let a = match_descriptors(&q, &f32_points(&p), &params(1, 16), 0.0).unwrap();
    let b = match_descriptors(&q, &f32_points(&widened), &params(1, 16), 0.0).unwrap();
    let common = pairs(&a).iter().filter(|x| pairs(&b).contains(x)).count();
    assert!(common as f64 >= 0.95 * a.matches.len() as f64, "{common} of {}", a.matches.len());
}

#[test]
fn degenerate_and_bad_inputs() {
    let pts = PointDescriptors::from_f32(&rows(&[&[1.0]])).unwrap();
    let empty_pts = PointDescriptors::from_f32(&[]).unwrap();
    let q = rows(&[&[1.0]]);
    for r in [
        match_descriptors(&[], &pts, &params(0, 32), 0.05).unwrap(),
        match_descriptors(&q, &empty_pts, &params(0, 32), 0.05).unwrap(),
        match_descriptors(&[], &empty_pts, &params(0, 32), 0.05).unwrap(),
    ] {
        assert!(r.matches.is_empty() && r.num_mutual == 0);
    }
    // A zero query row still yields a finite answer.
    let r = match_descriptors(&vec![0.0; 2 * D], &pts, &params(0, 32), 0.0).unwrap();
    assert!(r.matches.iter().all(|m| m.confidence.is_finite()));
    assert!(matches!(match_descriptors(&q[..10], &pts, &params(0, 32), 0.05), Err(MatchError::Shape(_))));
    assert!(matches!(PointDescriptors::from_f32(&[1.0; 65]), Err(MatchError::Shape(_))));
    let mut nan = q.clone();
    nan[3] = f32::NAN;
    assert!(matches!(match_descriptors(&nan, &pts, &params(0, 32), 0.05), Err(MatchError::NonFinite(_))));
    assert!(matches!(PointDescriptors::from_f32(&nan), Err(MatchError::NonFinite(_))));
    for t in [0.0, 0.005, -1.0, f32::NAN, 100.0] {
        let p = DualSoftmaxParams { temperature: t, ..params(0, 32) };
        assert!(matches!(match_descriptors(&q, &pts, &p, 0.05), Err(MatchError::Config(_))), "{t}");
    }
    for th in [f32::NAN, -0.1, 1.5] {
        assert!(matches!(match_descriptors(&q, &pts, &params(0, 32), th), Err(MatchError::Config(_))));
    }
    // Block of 0 and absurd thread counts are clamped, not fatal.
    let r = match_descriptors(&q, &pts, &DualSoftmaxParams { temperature: 0.1, row_block: 0, threads: 64, candidate_margin: f32::NAN, ..Default::default() }, 0.0).unwrap();
    assert_eq!(pairs(&r), vec![(0, 0)]);
}

#[test]
fn threshold_selection() {
    // The defaults are the calibrated XFeat values, not the paper's (τ = 0.1, θ = 0.05 keep nothing).
    let cfg = MatcherConfig::default();
    assert_eq!(cfg.dual_softmax.temperature, CALIBRATED_TAU);
    assert_eq!(cfg.refinement, Refinement::Descriptor);
    assert_eq!(cfg.threshold_for(false, None), CALIBRATED_THETA_DAY);
    assert_eq!(cfg.threshold_for(true, None), CALIBRATED_THETA_NIGHT);
    assert_eq!(cfg.threshold_for(false, Some(0.05)), CALIBRATED_THETA_NIGHT);
    assert_eq!(cfg.threshold_for(false, Some(0.5)), CALIBRATED_THETA_DAY);
    let dark = vec![0.05f32; 3 * 16];
    assert!((mean_brightness_chw(&dark).unwrap() - 0.05).abs() < 1e-6);
    assert_eq!(mean_brightness_chw(&[0.1; 4]), None);
}

/// Synthetic probability heatmap: a Gaussian peak of amplitude 0.8 on a 1 % background.
fn gaussian_heatmap(cells_w: usize, cells_h: usize, x0: f64, y0: f64, sigma: f64) -> Vec<f32> {
    let (w, h) = (cells_w * 8, cells_h * 8);
    let mut v = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let d2 = (x as f64 + 0.5 - x0).powi(2) + (y as f64 + 0.5 - y0).powi(2);
            v[y * w + x] = (0.01 + 0.8 * (-d2 / (2.0 * sigma * sigma)).exp()) as f32;
        }
    }
    v
}

#[test]
fn soft_argmax_recovers_sub_pixel_peaks() {
    let (cw, chh) = (6, 5);
    let t = MatcherConfig::default().refine_temperature;
    for &(x0, y0, sigma) in &[(20.3, 17.8, 1.0), (22.71, 12.05, 1.5), (3.4, 2.2, 1.0), (44.9, 36.6, 1.2), (16.05, 31.95, 2.0)] {
        let data = gaussian_heatmap(cw, chh, x0, y0, sigma);
        let hm = KeypointHeatmap::new(&data, cw, chh).unwrap();
        let cell = ((y0 / 8.0) as usize) * cw + (x0 / 8.0) as usize;
        let [x, y] = hm.soft_argmax(cell, t).unwrap();
        assert!((x - x0).hypot(y - y0) < 0.1, "peak ({x0}, {y0}) σ={sigma}: got ({x:.3}, {y:.3})");
    }
}

#[test]
fn soft_argmax_degenerate_windows() {
    let (cw, chh) = (3, 2);
    let flat = vec![0.02f32; cw * chh * 64];
    let hm = KeypointHeatmap::new(&flat, cw, chh).unwrap();
    // Interior-in-x cell (row 0, col 1): flat → window centroid = cell centre in x; clipped in y.
    let [x, y] = hm.soft_argmax(1, 0.25).unwrap();
    assert!((x - 12.0).abs() < 1e-9 && (y - 8.0).abs() < 1e-9, "({x}, {y})");
    let zeros = vec![0.0f32; cw * chh * 64];
    let hz = KeypointHeatmap::new(&zeros, cw, chh).unwrap();
    assert_eq!(hz.soft_argmax(4, 0.25).unwrap(), [12.0, 12.0]);
    let mut nan = flat.clone();
    nan.iter_mut().for_each(|v| *v = f32::NAN);
    assert_eq!(KeypointHeatmap::new(&nan, cw, chh).unwrap().soft_argmax(0, 0.25).unwrap(), [4.0, 4.0]);
    assert!(matches!(hm.soft_argmax(6, 0.25), Err(MatchError::Shape(_))));
    assert!(matches!(hm.soft_argmax(0, 0.0), Err(MatchError::Config(_))));
    assert!(matches!(KeypointHeatmap::new(&flat[1..], cw, chh), Err(MatchError::Shape(_))));
}

#[test]
fn match_and_refine_end_to_end() {
    // 2×2 cells; cell 3 matches point 0; its heatmap peak is at (12.4, 11.6) network px.
    let heatmap = gaussian_heatmap(2, 2, 12.4, 11.6, 1.5);
    let descriptors = rows(&[&[0.0, 1.0], &[0.0, 0.0, 1.0], &[0.0, 0.0, 0.0, 1.0], &[1.0]]);
    let f = crate::features::DenseFeatures { cells_w: 2, cells_h: 2, descriptors, heatmap, reliability: vec![1.0; 4], scale_x: 2.0, scale_y: 2.0 };
    let pts = rows(&[&[1.0]]);
    let heat = MatcherConfig { refinement: Refinement::Heatmap, ..MatcherConfig::default() };
    let corr = match_and_refine(&f, &pts, &heat, 0.0).unwrap();
    assert_eq!(corr.len(), 1);
    assert_eq!((corr[0].cell, corr[0].point), (3, 0));
    assert!((corr[0].xy[0] - 24.8).abs() < 0.2 && (corr[0].xy[1] - 23.2).abs() < 0.2, "{:?}", corr[0].xy);
    // The cell centre of cell 3 is (12, 12) network px; scale 2 → (24, 24).
    let centre = MatcherConfig { refinement: Refinement::CellCentre, ..MatcherConfig::default() };
    assert_eq!(match_and_refine(&f, &pts, &centre, 0.0).unwrap()[0].xy, [24.0, 24.0]);
    assert!(matches!(match_and_refine(&f, &pts[..32], &heat, 0.0), Err(MatchError::Shape(_))));
}

#[test]
fn unreliable_cells_are_left_out_and_indices_map_back() {
    // Cells 0 and 3 both match points; cell 3 is unreliable, so only cell 0's match survives,
    // and it keeps its own cell index (not its row among the kept cells).
    let heatmap = gaussian_heatmap(2, 2, 4.0, 4.0, 1.5);
    let descriptors = rows(&[&[1.0], &[0.0, 0.0, 1.0], &[0.0, 0.0, 0.0, 0.0, 1.0], &[0.0, 1.0]]);
    let reliability = vec![0.9, 0.5, 0.05, 0.01];
    let f = crate::features::DenseFeatures { cells_w: 2, cells_h: 2, descriptors, heatmap, reliability, scale_x: 1.0, scale_y: 1.0 };
    let pts = rows(&[&[1.0], &[0.0, 1.0]]);
    let all = MatcherConfig { refinement: Refinement::CellCentre, min_cell_reliability: 0.0, ..MatcherConfig::default() };
    // θ = 0.5 keeps only the confident pairs (a tie between orthogonal vectors has P ≤ 0.25).
    let got: Vec<(u32, u32)> = match_and_refine(&f, &pts, &all, 0.5).unwrap().iter().map(|c| (c.cell, c.point)).collect();
    assert_eq!(got, vec![(0, 0), (3, 1)]);
    let reliable = MatcherConfig { min_cell_reliability: 0.1, ..all };
    let kept = match_and_refine(&f, &pts, &reliable, 0.5).unwrap();
    assert_eq!(kept.iter().map(|c| (c.cell, c.point)).collect::<Vec<_>>(), vec![(0, 0)]);
    assert_eq!(kept[0].xy, [4.0, 4.0]);
    assert_eq!(MatcherConfig::default().min_cell_reliability, CALIBRATED_MIN_CELL_RELIABILITY);
}

/// On real XFeat descriptors (the demo map's points, 600 against the other 1,049), the default
/// product of this CPU keeps ≥ 98 % of the f32 product's mutual nearest neighbours and every
/// confident one (one near-tie is 0.4 % here; 4800 × 8000 real cells give 99.2–99.5 %, bench
/// matching). The random problems above have no XFeat's bunched-up cosines.
#[test]
fn the_default_product_agrees_with_f32_on_real_descriptors() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("maps/lund");
    let map = crate::map::bundle::Map::load(&dir, &crate::map::bundle::LoadOptions { verify_checksums: false }).unwrap();
    let all: Vec<f32> = map.point_descriptors().iter().map(|h| h.to_f32()).collect();
    let (q, p) = all.split_at(600 * D);
    let params = DualSoftmaxParams { row_block: 64, threads: 2, ..Default::default() };
    let exact = match_descriptors(q, &f32_points(p), &params, 0.0).unwrap();
    let pts = PointDescriptors::for_product(p, Product::default()).unwrap();
    let fast = match_descriptors(q, &pts, &params, 0.0).unwrap();
    let (want, got) = (pairs(&exact), pairs(&fast));
    let kept = want.iter().filter(|w| got.contains(w)).count();
    eprintln!("{}: {kept}/{} of f32's mutual nearest neighbours, {} in all", dual_softmax::kernel_name(Product::default()), want.len(), got.len());
    assert!(want.len() > 100 && kept * 100 >= want.len() * 98, "{}: {kept}/{}", dual_softmax::kernel_name(Product::default()), want.len());
    for e in exact.matches.iter().filter(|e| e.confidence >= 0.05) {
        assert!(fast.matches.iter().any(|f| (f.cell, f.point) == (e.cell, e.point)), "lost {e:?}");
    }
}
