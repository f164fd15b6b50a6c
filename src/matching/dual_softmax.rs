//! Direct 2D-3D matching (SensLoc §3.3): C = <f2d, f3d>/τ, dual-softmax
//! P = softmax_rows(C) ⊙ softmax_cols(C), mutual nearest neighbours, confidence ≥ θ.
//!
//! The M×P correlation is never stored. With unit descriptors C ∈ [-1/τ, 1/τ], so
//! E = exp(C - 1/τ) cannot overflow and one tiled pass accumulates both the row sums r_i and
//! the column sums c_j without per-row maxima. In the log domain
//! log P_ij = 2(C_ij - 1/τ) - ln r_i - ln c_j, so
//! - the column argmax over i of (2C_ij - ln r_i) is exact after each row tile (r_i is then
//!   final) and is tracked during the same pass;
//! - the row argmax over j of (2C_ij - ln c_j) needs the final c_j: a second pass recomputes
//!   C only for the rows that are some column's best (the only ones that can be mutual).

use faer::{Accum, MatMut, MatRef, Par};

use super::kernels;
use super::MatchError;

/// Descriptor dimension of XFeat.
pub const DESCRIPTOR_DIM: usize = 64;

/// A sub-map's point descriptors, L2-normalised once, row-major [P × 64] in f32.
#[derive(Debug, Clone, Default)]
pub struct PointDescriptors {
    data: Vec<f32>,
}

impl PointDescriptors {
    /// From f32 rows; each row is re-normalised (zero rows stay zero and never match strongly).
    pub fn from_f32(desc: &[f32]) -> Result<Self, MatchError> {
        Ok(Self { data: normalised_rows(desc, "point descriptors", 1.0)? })
    }

    /// From the map's f16 storage, converted once.
    pub fn from_f16(desc: &[half::f16]) -> Result<Self, MatchError> {
        let f: Vec<f32> = desc.iter().map(|h| h.to_f32()).collect();
        Self::from_f32(&f)
    }

    pub fn len(&self) -> usize {
        self.data.len() / DESCRIPTOR_DIM
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
}

/// Copies rows, L2-normalises them and multiplies by `scale`.
fn normalised_rows(desc: &[f32], what: &str, scale: f32) -> Result<Vec<f32>, MatchError> {
    if desc.len() % DESCRIPTOR_DIM != 0 {
        return Err(MatchError::Shape(format!("{what}: {} values is not a multiple of {DESCRIPTOR_DIM}", desc.len())));
    }
    if let Some(k) = desc.iter().position(|v| !v.is_finite()) {
        return Err(MatchError::NonFinite(format!("{what}: value {k} (row {}) is {}", k / DESCRIPTOR_DIM, desc[k])));
    }
    let mut out = desc.to_vec();
    for row in out.chunks_exact_mut(DESCRIPTOR_DIM) {
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        let s = if n > 1e-12 { scale / n } else { 0.0 };
        row.iter_mut().for_each(|v| *v *= s);
    }
    Ok(out)
}

/// One 2D-3D correspondence: query coarse cell (row-major index) ↔ sub-map point index.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Match {
    pub cell: u32,
    pub point: u32,
    /// Dual-softmax probability P_ij ∈ (0, 1].
    pub confidence: f32,
}

#[derive(Debug, Clone, Default)]
pub struct MatchResult {
    /// Mutual nearest neighbours with confidence ≥ threshold, sorted by cell.
    pub matches: Vec<Match>,
    /// Number of mutual nearest neighbours before the threshold.
    pub num_mutual: usize,
    pub threshold: f32,
}

/// How the product is tiled and threaded.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DualSoftmaxParams {
    /// τ; C = <f2d, f3d>/τ. Allowed [0.025, 10] so that exp(C - 1/τ) stays a normal f32.
    pub temperature: f32,
    /// Query rows per tile (tile = rows × P f32; 32 × 8000 = 1 MiB stays in L2).
    pub row_block: usize,
    /// Worker threads; 0 = all available cores.
    pub threads: usize,
}

impl Default for DualSoftmaxParams {
    fn default() -> Self {
        Self { temperature: 0.1, row_block: 32, threads: 0 }
    }
}

/// Per-thread column accumulators of pass 1.
struct ColumnState {
    sum: Vec<f32>,
    best: Vec<f32>,
    arg: Vec<u32>,
}

/// Dual-softmax + MNN + threshold. `query` is [M × 64] (re-normalised here).
pub fn match_descriptors(query: &[f32], points: &PointDescriptors, params: &DualSoftmaxParams, threshold: f32) -> Result<MatchResult, MatchError> {
    let tau = params.temperature;
    if !(tau.is_finite() && (0.025..=10.0).contains(&tau)) {
        return Err(MatchError::Config(format!("temperature {tau} is outside [0.025, 10]")));
    }
    if !(threshold.is_finite() && (0.0..=1.0).contains(&threshold)) {
        return Err(MatchError::Config(format!("threshold {threshold} is outside [0, 1]")));
    }
    // Fold 1/τ into the query so that the product is C directly.
    let q = normalised_rows(query, "query descriptors", 1.0 / tau)?;
    let m = q.len() / DESCRIPTOR_DIM;
    let p = points.len();
    if m == 0 || p == 0 {
        return Ok(MatchResult { matches: Vec::new(), num_mutual: 0, threshold });
    }
    if m > u32::MAX as usize || p > u32::MAX as usize {
        return Err(MatchError::Shape(format!("{m} cells × {p} points exceeds the u32 index range")));
    }
    let shift = 1.0 / tau;
    let block = params.row_block.clamp(1, 4096);
    let threads = effective_threads(params.threads, m, block);
    let pts = points.as_slice();

    // Pass 1: row sums, column sums, column argmax of 2C - ln r.
    let mut log_row = vec![0.0f32; m];
    let rows_per_thread = m.div_ceil(threads).div_ceil(block) * block;
    let states: Vec<ColumnState> = std::thread::scope(|s| {
        let handles: Vec<_> = log_row
            .chunks_mut(rows_per_thread)
            .enumerate()
            .map(|(t, lr)| {
                let q = &q;
                s.spawn(move || pass1(q, pts, p, t * rows_per_thread, lr, block, shift))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
    });
    let mut states = states.into_iter();
    let mut acc = states.next().ok_or_else(|| MatchError::Shape("no rows".into()))?;
    for st in states {
        for j in 0..p {
            acc.sum[j] += st.sum[j];
            // Later threads hold later rows: strictly greater keeps the earliest row on ties.
            if st.best[j] > acc.best[j] {
                acc.best[j] = st.best[j];
                acc.arg[j] = st.arg[j];
            }
        }
    }
    let log_col: Vec<f32> = acc.sum.iter().map(|&c| c.max(f32::MIN_POSITIVE).ln()).collect();

    // Pass 2: the rows that are some column's best.
    let mut cand: Vec<u32> = acc.arg.clone();
    cand.sort_unstable();
    cand.dedup();
    let per = cand.len().div_ceil(threads).max(1);
    let row_best: Vec<(u32, u32, f32)> = std::thread::scope(|s| {
        let handles: Vec<_> = cand
            .chunks(per)
            .map(|rows| {
                let (q, log_col) = (&q, &log_col);
                s.spawn(move || pass2(q, pts, p, rows, log_col, block))
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
    });

    let mut matches = Vec::new();
    let mut num_mutual = 0;
    for (i, j, score) in row_best {
        if acc.arg[j as usize] != i {
            continue;
        }
        num_mutual += 1;
        let log_p = score - 2.0 * shift - log_row[i as usize];
        let confidence = log_p.min(0.0).exp();
        if confidence >= threshold {
            matches.push(Match { cell: i, point: j, confidence });
        }
    }
    Ok(MatchResult { matches, num_mutual, threshold })
}

fn effective_threads(requested: usize, m: usize, block: usize) -> usize {
    let avail = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let t = if requested == 0 { avail } else { requested };
    t.clamp(1, m.div_ceil(block).max(1))
}

/// Tile C for `rows` query rows (contiguous in `q_rows`) against all points: the result is
/// stored as `rows` contiguous runs of P values.
fn correlate(q_rows: &[f32], pts: &[f32], p: usize, tile: &mut [f32]) {
    let rows = q_rows.len() / DESCRIPTOR_DIM;
    // C_blockᵀ (P × rows, column-major) = points (P × 64) · q_blockᵀ (64 × rows).
    let dst = MatMut::from_column_major_slice_mut(&mut tile[..p * rows], p, rows);
    let lhs = MatRef::from_row_major_slice(pts, p, DESCRIPTOR_DIM);
    let rhs = MatRef::from_column_major_slice(q_rows, DESCRIPTOR_DIM, rows);
    faer::linalg::matmul::matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
}

fn pass1(q: &[f32], pts: &[f32], p: usize, row0: usize, log_row: &mut [f32], block: usize, shift: f32) -> ColumnState {
    let mut st = ColumnState { sum: vec![0.0; p], best: vec![f32::NEG_INFINITY; p], arg: vec![0; p] };
    let mut tile = vec![0.0f32; block * p];
    for (b, lr_block) in log_row.chunks_mut(block).enumerate() {
        let r0 = row0 + b * block;
        let rows = lr_block.len();
        correlate(&q[r0 * DESCRIPTOR_DIM..(r0 + rows) * DESCRIPTOR_DIM], pts, p, &mut tile);
        for (k, lr) in lr_block.iter_mut().enumerate() {
            let c = &tile[k * p..(k + 1) * p];
            let r = kernels::exp_row_col_sums(c, shift, &mut st.sum);
            *lr = r.max(f32::MIN_POSITIVE).ln();
            kernels::col_argmax_update(c, *lr, (r0 + k) as u32, &mut st.best, &mut st.arg);
        }
    }
    st
}

fn pass2(q: &[f32], pts: &[f32], p: usize, rows: &[u32], log_col: &[f32], block: usize) -> Vec<(u32, u32, f32)> {
    let mut out = Vec::with_capacity(rows.len());
    let mut tile = vec![0.0f32; block * p];
    let mut gathered = vec![0.0f32; block * DESCRIPTOR_DIM];
    for chunk in rows.chunks(block) {
        for (k, &i) in chunk.iter().enumerate() {
            let i = i as usize;
            gathered[k * DESCRIPTOR_DIM..(k + 1) * DESCRIPTOR_DIM].copy_from_slice(&q[i * DESCRIPTOR_DIM..(i + 1) * DESCRIPTOR_DIM]);
        }
        correlate(&gathered[..chunk.len() * DESCRIPTOR_DIM], pts, p, &mut tile);
        for (k, &i) in chunk.iter().enumerate() {
            let (j, v) = kernels::row_argmax(&tile[k * p..(k + 1) * p], log_col);
            out.push((i, j as u32, v));
        }
    }
    out
}
