//! A generic LO-RANSAC loop (kept apart from any particular estimator, as in PoseLib).
//!
//! Scoring is truncated MSAC: Σ min(eᵢ², τ²). The problem's `score` receives the best score so
//! far and gives up as soon as its partial sum exceeds it (every term is ≥ 0, so the
//! hypothesis can no longer win) — this early exit is exact, not a statistical test.
//! Every new best model is locally optimised (LM on its inliers) and re-scored. The number of
//! trials adapts to the best inlier ratio w: k = mult · ln(1 − confidence) / ln(1 − wˢ), bounded
//! by `min_trials` and `max_trials` (no hidden floor).

use rand::{RngCore, SeedableRng};

/// Options of the LO-RANSAC loop.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacOptions {
    /// Trials run even if the dynamic bound is lower.
    pub min_trials: usize,
    /// Hard cap on the number of trials.
    pub max_trials: usize,
    /// Probability of having drawn at least one all-inlier sample when stopping.
    pub confidence: f64,
    /// Multiplier on the dynamic trial count (PoseLib uses 3; 1 is the textbook bound).
    pub dyn_trials_mult: f64,
    /// Seed of the sampler; equal seeds give equal results.
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self { min_trials: 0, max_trials: 100_000, confidence: 0.9999, dyn_trials_mult: 1.0, seed: 0 }
    }
}

/// What the loop did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RansacStats {
    pub trials: usize,
    /// Hypotheses rejected by `RansacProblem::accept` before scoring.
    pub rejected: usize,
    /// Hypotheses scored (fully or until the early exit).
    pub scored: usize,
    pub local_optimizations: usize,
    pub num_inliers: usize,
    pub inlier_ratio: f64,
    /// Truncated MSAC score of the returned model (lower is better).
    pub score: f64,
}

/// A robust estimation problem for `lo_ransac`.
pub trait RansacProblem {
    type Model: Clone;
    /// Size of a minimal sample.
    fn sample_size(&self) -> usize;
    /// Number of data points.
    fn num_data(&self) -> usize;
    /// Solves for all models of a minimal sample (appends to `out`, which is cleared first).
    fn minimal_solve(&mut self, sample: &[usize], out: &mut Vec<Self::Model>);
    /// Cheap check before scoring (e.g. gravity); `false` discards the hypothesis.
    fn accept(&self, _model: &Self::Model) -> bool {
        true
    }
    /// Truncated score, or `None` as soon as it is certain to exceed `bound`.
    fn score(&self, model: &Self::Model, bound: f64) -> Option<f64>;
    /// The score and a "wide" score (a looser threshold) in one pass; `None` once both exceed
    /// their bounds. The score ranks models; a new best wide score also triggers local
    /// optimisation, for problems whose hypotheses are systematically less accurate than the
    /// threshold (up2p with a noisy gravity prior). By default the wide score is the score.
    fn score_pair(&self, model: &Self::Model, bound: f64, bound_wide: f64) -> Option<(f64, f64)> {
        self.score(model, bound.max(bound_wide)).map(|s| (s, s))
    }
    /// Number of inliers of a model.
    fn count_inliers(&self, model: &Self::Model) -> usize;
    /// Local optimisation of a model (typically LM on its inliers); `None` if it failed.
    fn local_optimize(&mut self, model: &Self::Model) -> Option<Self::Model>;
}

/// Trials needed so that an all-inlier sample has been drawn with probability `confidence`.
pub fn dynamic_trials(inlier_ratio: f64, sample_size: usize, confidence: f64, mult: f64) -> usize {
    let p_good = inlier_ratio.clamp(0.0, 1.0).powi(sample_size as i32);
    if p_good >= 1.0 {
        return 0;
    }
    if p_good <= 0.0 {
        return usize::MAX;
    }
    let k = mult * (1.0 - confidence).ln() / (1.0 - p_good).ln();
    if k.is_finite() && k >= 0.0 {
        k.ceil().min(usize::MAX as f64 / 2.0) as usize
    } else {
        usize::MAX
    }
}

/// Uniform integer in [0, n) by Lemire's multiply-shift (bias below 2⁻³² for n < 2³²).
#[inline]
fn below(rng: &mut rand_pcg::Pcg64Mcg, n: usize) -> usize {
    ((rng.next_u64() as u128 * n as u128) >> 64) as usize
}

/// Runs LO-RANSAC; returns the best model and the stats, or `None` if no hypothesis scored.
pub fn lo_ransac<P: RansacProblem>(problem: &mut P, opts: &RansacOptions) -> Option<(P::Model, RansacStats)> {
    let n = problem.num_data();
    let s = problem.sample_size();
    let mut stats = RansacStats::default();
    if n < s || s == 0 {
        return None;
    }
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(opts.seed);
    let mut sample = vec![0usize; s];
    let mut models: Vec<P::Model> = Vec::with_capacity(8);
    let mut best: Option<P::Model> = None;
    let mut best_score = f64::INFINITY;
    let mut best_wide = f64::INFINITY;
    let mut dyn_trials = opts.max_trials;
    let mut lo_from: Vec<P::Model> = Vec::with_capacity(2);

    while stats.trials < opts.max_trials && (stats.trials < opts.min_trials || stats.trials < dyn_trials) {
        stats.trials += 1;
        // Distinct random indices (rejection is cheap since s ≪ n).
        for k in 0..s {
            loop {
                let i = below(&mut rng, n);
                if !sample[..k].contains(&i) {
                    sample[k] = i;
                    break;
                }
            }
        }
        problem.minimal_solve(&sample, &mut models);
        let mut improved = false;
        lo_from.clear();
        for m in models.drain(..) {
            if !problem.accept(&m) {
                stats.rejected += 1;
                continue;
            }
            stats.scored += 1;
            if let Some((sc, scw)) = problem.score_pair(&m, best_score, best_wide) {
                let new_best = sc < best_score;
                let new_wide = scw < best_wide;
                if new_best {
                    best_score = sc;
                    best = Some(m.clone());
                    improved = true;
                }
                if new_wide {
                    best_wide = scw;
                }
                if new_best || new_wide {
                    lo_from.push(m);
                }
            }
        }
        if lo_from.is_empty() {
            continue;
        }
        // Local optimisation of the new best (or new wide best), kept only if it scores better.
        for m in lo_from.drain(..) {
            stats.local_optimizations += 1;
            if let Some(lo) = problem.local_optimize(&m) {
                if let Some((sc, scw)) = problem.score_pair(&lo, best_score, best_wide) {
                    best_wide = best_wide.min(scw);
                    if sc < best_score {
                        best_score = sc;
                        best = Some(lo);
                        improved = true;
                    }
                }
            }
        }
        if improved {
            if let Some(b) = best.as_ref() {
                let w = problem.count_inliers(b) as f64 / n as f64;
                dyn_trials = dynamic_trials(w, s, opts.confidence, opts.dyn_trials_mult);
            }
        }
    }
    let best = best?;
    stats.num_inliers = problem.count_inliers(&best);
    stats.inlier_ratio = stats.num_inliers as f64 / n as f64;
    stats.score = best_score;
    Some((best, stats))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 1-D line fit y = a·x + b with outliers: the loop is generic, so a toy problem tests it.
    struct Line {
        pts: Vec<(f64, f64)>,
        thr2: f64,
    }

    impl RansacProblem for Line {
        type Model = (f64, f64);
        fn sample_size(&self) -> usize {
            2
        }
        fn num_data(&self) -> usize {
            self.pts.len()
        }
        fn minimal_solve(&mut self, s: &[usize], out: &mut Vec<(f64, f64)>) {
            out.clear();
            let (p, q) = (self.pts[s[0]], self.pts[s[1]]);
            if (q.0 - p.0).abs() > 1e-12 {
                let a = (q.1 - p.1) / (q.0 - p.0);
                out.push((a, p.1 - a * p.0));
            }
        }
        fn score(&self, m: &(f64, f64), bound: f64) -> Option<f64> {
            let mut s = 0.0;
            for &(x, y) in &self.pts {
                let e = y - m.0 * x - m.1;
                s += (e * e).min(self.thr2);
                if s > bound {
                    return None;
                }
            }
            Some(s)
        }
        fn count_inliers(&self, m: &(f64, f64)) -> usize {
            self.pts.iter().filter(|&&(x, y)| (y - m.0 * x - m.1).powi(2) < self.thr2).count()
        }
        fn local_optimize(&mut self, m: &(f64, f64)) -> Option<(f64, f64)> {
            Some(*m)
        }
    }

    #[test]
    fn dynamic_trial_count() {
        assert_eq!(dynamic_trials(1.0, 3, 0.9999, 1.0), 0);
        assert_eq!(dynamic_trials(0.0, 3, 0.9999, 1.0), usize::MAX);
        let k = dynamic_trials(0.5, 3, 0.9999, 1.0);
        // (1 - 1/8)^k ≤ 1e-4
        assert!((0.875f64).powi(k as i32) <= 1e-4 && (0.875f64).powi(k as i32 - 1) > 1e-4);
    }

    #[test]
    fn fits_line_with_outliers_and_is_deterministic() {
        let mut pts = Vec::new();
        for i in 0..200 {
            let x = i as f64 * 0.1;
            if i % 5 == 0 {
                pts.push((x, 2.0 * x + 1.0));
            } else {
                pts.push((x, ((i * 7919) % 97) as f64));
            }
        }
        let mut p = Line { pts, thr2: 0.01 };
        let opts = RansacOptions { seed: 3, ..Default::default() };
        let (m, st) = lo_ransac(&mut p, &opts).unwrap();
        assert!((m.0 - 2.0).abs() < 1e-9 && (m.1 - 1.0).abs() < 1e-9);
        assert_eq!(st.num_inliers, 40);
        let (m2, st2) = lo_ransac(&mut p, &opts).unwrap();
        assert_eq!((m, st.trials), (m2, st2.trials));
        assert!(st.trials < 1000, "dynamic stopping: {} trials", st.trials);
    }

    /// A problem whose hypotheses are all slightly off (like up2p with a noisy gravity prior):
    /// at the tight threshold a correct sample explains only itself, so without the wide
    /// score its model never becomes best and is never locally optimised.
    struct OffsetLine {
        line: Line,
        bias: f64,
        wide_thr2: f64,
    }

    impl RansacProblem for OffsetLine {
        type Model = (f64, f64);
        fn sample_size(&self) -> usize {
            2
        }
        fn num_data(&self) -> usize {
            self.line.num_data()
        }
        fn minimal_solve(&mut self, s: &[usize], out: &mut Vec<(f64, f64)>) {
            self.line.minimal_solve(s, out);
            for m in out.iter_mut() {
                m.0 += self.bias; // systematic error of every hypothesis
            }
        }
        fn score(&self, m: &(f64, f64), bound: f64) -> Option<f64> {
            self.line.score(m, bound)
        }
        fn score_pair(&self, m: &(f64, f64), bound: f64, bound_wide: f64) -> Option<(f64, f64)> {
            let s = self.line.score(m, f64::INFINITY)?;
            let wide = Line { pts: self.line.pts.clone(), thr2: self.wide_thr2 };
            let w = wide.score(m, f64::INFINITY)?;
            (s <= bound || w <= bound_wide).then_some((s, w))
        }
        fn count_inliers(&self, m: &(f64, f64)) -> usize {
            self.line.count_inliers(m)
        }
        fn local_optimize(&mut self, m: &(f64, f64)) -> Option<(f64, f64)> {
            // Least squares on the points within the wide threshold.
            let pts: Vec<_> =
                self.line.pts.iter().filter(|&&(x, y)| (y - m.0 * x - m.1).powi(2) < self.wide_thr2).copied().collect();
            let n = pts.len() as f64;
            let (sx, sy) = pts.iter().fold((0.0, 0.0), |a, p| (a.0 + p.0, a.1 + p.1));
            let (mx, my) = (sx / n, sy / n);
            let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
            let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
            let a = sxy / sxx;
            Some((a, my - a * mx))
        }
    }

    #[test]
    fn wide_score_triggers_local_optimisation() {
        let mut pts = Vec::new();
        for i in 0..100 {
            let x = i as f64 * 0.1;
            pts.push(if i % 3 == 0 { (x, 2.0 * x + 1.0) } else { (x, 50.0 + ((i * 7919) % 97) as f64) });
        }
        let mut p = OffsetLine { line: Line { pts, thr2: 1e-4 }, bias: 0.1, wide_thr2: 1.0 };
        let (m, st) = lo_ransac(&mut p, &RansacOptions { max_trials: 300, ..Default::default() }).unwrap();
        assert!((m.0 - 2.0).abs() < 1e-9 && (m.1 - 1.0).abs() < 1e-9, "{m:?}");
        assert_eq!(st.num_inliers, 34);
    }

    #[test]
    fn respects_trial_bounds() {
        let mut p = Line { pts: (0..50).map(|i| (i as f64, i as f64)).collect(), thr2: 0.01 };
        let opts = RansacOptions { min_trials: 37, ..Default::default() };
        assert_eq!(lo_ransac(&mut p, &opts).unwrap().1.trials, 37);
        let opts = RansacOptions { max_trials: 1, ..Default::default() };
        assert_eq!(lo_ransac(&mut p, &opts).unwrap().1.trials, 1);
    }
}
