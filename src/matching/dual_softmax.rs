//! Direct 2D-3D matching (SensLoc §3.3): C = <f2d, f3d>/τ, dual-softmax
//! P = softmax_rows(C) ⊙ softmax_cols(C), mutual nearest neighbours, confidence ≥ θ.
//!
//! The M×P correlation is never stored. With unit descriptors C ∈ [-1/τ, 1/τ], so
//! E = exp(C - 1/τ) cannot overflow and one tiled pass accumulates both the row sums r_i and
//! the column sums c_j without per-row maxima. In the log domain
//! log P_ij = 2(C_ij - 1/τ) - ln r_i - ln c_j, so
//! - the column argmax over i of (2C_ij - ln r_i) is exact after each row tile (r_i is then
//!   final) and is tracked during the same pass;
//! - the row argmax over j of (2C_ij - ln c_j) needs the final c_j. Only rows that are some
//!   column's best can be mutual. Pass 1 keeps, per row, the columns with C_ij ≥ max_j C_ij - Δ
//!   and the largest C_ij among the others, b_i; any other column scores ≤ 2b_i - min_j ln c_j,
//!   so when the best kept column beats that bound the row argmax is certified exact.
//!   Otherwise only the columns whose ln c_j is small enough to beat the best kept one can still
//!   win: sorted by ln c_j they are a prefix, scored on exact dot products when it is short
//!   (`MatchResult::rows_rescored`); the other rows (rare on real descriptors;
//!   `rows_recomputed`) get C recomputed by a second, small product.
//!
//! With an approximate product (int8, bf16) the sums come from it, but the decisions do not:
//! pass 1 keeps each column's two best rows, and the kept columns, the top two and the matched
//! pairs are scored again on exact f32 dot products, so a near-tie is settled as f32 would.

use faer::{Accum, MatMut, MatRef, Par};

use super::bf16::{self, PackedPoints};
use super::f32_tile;
use super::int8;
use super::kernels;
use super::MatchError;

/// Descriptor dimension of XFeat.
pub const DESCRIPTOR_DIM: usize = 64;

/// The kernel a product resolves to on this CPU (within the SIMD cap).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    Int8(int8::Kernel),
    Bf16,
    /// This crate's f32 tile, below AVX-512.
    F32Tile(f32_tile::Kernel),
    /// faer's f32 product, which picks AVX-512 by itself.
    Faer,
}

impl Kernel {
    fn resolve(product: Product) -> Kernel {
        let isa = super::simd::isa();
        match (product, int8::Kernel::best(&isa)) {
            (Product::Int8, Some(k)) => Kernel::Int8(k),
            (Product::Int8 | Product::Bf16, _) if bf16::available() => Kernel::Bf16,
            _ if !isa.avx512f => Kernel::F32Tile(f32_tile::Kernel::best(&isa)),
            _ => Kernel::Faer,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Kernel::Int8(k) => k.name(),
            Kernel::Bf16 => "bf16 (AVX512_BF16)",
            Kernel::F32Tile(k) => k.name(),
            Kernel::Faer => "f32 (faer)",
        }
    }
}

/// The points in the layout of their kernel.
#[derive(Debug, Clone)]
enum Packed {
    Int8(int8::Kernel, int8::PackedPoints),
    Bf16(PackedPoints),
    F32Tile(f32_tile::Kernel, f32_tile::PackedPoints),
    /// Column-major [P × 64] (64 runs of P): the layout faer reads fastest.
    Faer(Vec<f32>),
}

impl Default for Packed {
    fn default() -> Self {
        Packed::Faer(Vec::new())
    }
}

/// A sub-map's point descriptors, L2-normalised once, row-major [P × 64] in f32, and packed for
/// the kernel of one product.
#[derive(Debug, Clone, Default)]
pub struct PointDescriptors {
    data: Vec<f32>,
    packed: Packed,
}

/// The kernel `product` runs on this CPU now, e.g. "int8 (AVX2 maddubs)" (for reports).
pub fn kernel_name(product: Product) -> &'static str {
    Kernel::resolve(product).name()
}

impl PointDescriptors {
    /// From f32 rows for the default product (int8 where the CPU has VNNI); each row is
    /// re-normalised (zero rows stay zero and never match strongly).
    pub fn from_f32(desc: &[f32]) -> Result<Self, MatchError> {
        Self::for_product(desc, Product::default())
    }

    /// From f32 rows, packing only the layout `product` resolves to on this CPU (packing is on
    /// the per-query path: the sub-map changes with every query).
    pub fn for_product(desc: &[f32], product: Product) -> Result<Self, MatchError> {
        let data = normalised_rows(desc, "point descriptors", 1.0)?;
        let packed = match Kernel::resolve(product) {
            Kernel::Int8(k) => Packed::Int8(k, int8::pack_points(&data)),
            Kernel::Bf16 => Packed::Bf16(bf16::pack_points(&data)),
            Kernel::F32Tile(k) => Packed::F32Tile(k, f32_tile::pack_points(&data)),
            Kernel::Faer => {
                let p = data.len() / DESCRIPTOR_DIM;
                let mut t = vec![0.0f32; data.len()];
                for (j, row) in data.chunks_exact(DESCRIPTOR_DIM).enumerate() {
                    for (k, &v) in row.iter().enumerate() {
                        t[k * p + j] = v;
                    }
                }
                Packed::Faer(t)
            }
        };
        Ok(Self { data, packed })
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

    fn kernel(&self) -> Kernel {
        match &self.packed {
            Packed::Int8(k, _) => Kernel::Int8(*k),
            Packed::Bf16(_) => Kernel::Bf16,
            Packed::F32Tile(k, _) => Kernel::F32Tile(*k),
            Packed::Faer(_) => Kernel::Faer,
        }
    }

    /// The product these points were packed for (`for_product`); matching uses it.
    pub fn product(&self) -> Product {
        match self.kernel() {
            Kernel::Int8(_) => Product::Int8,
            Kernel::Bf16 => Product::Bf16,
            Kernel::F32Tile(_) | Kernel::Faer => Product::F32,
        }
    }

    /// The kernel behind [`Self::product`], e.g. "int8 (AVX2 maddubs)".
    pub fn kernel_name(&self) -> &'static str {
        self.kernel().name()
    }

    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
}

/// Copies rows, L2-normalises them and multiplies by `scale`.
fn normalised_rows(desc: &[f32], what: &str, scale: f32) -> Result<Vec<f32>, MatchError> {
    if !desc.len().is_multiple_of(DESCRIPTOR_DIM) {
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
    /// Candidate rows whose argmax could not be certified from pass 1 and were recomputed.
    pub rows_recomputed: usize,
    /// Candidate rows settled by exact scores of the few columns that could beat their best
    /// kept one.
    pub rows_rescored: usize,
}

/// How the product is tiled and threaded.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct DualSoftmaxParams {
    /// τ; C = <f2d, f3d>/τ. Allowed [0.01, 10]; exp(C - 1/τ) is clamped at e^-87 (the smallest
    /// normal f32), which only matters for entries that are negligible anyway.
    pub temperature: f32,
    /// Query rows per tile at most (tile = rows × P f32). Fewer are used when the tile would
    /// exceed 256 KiB, so that it stays in L2 (e.g. 8 rows against 8000 points), down to 4 rows
    /// (16 for the f32 product).
    pub row_block: usize,
    /// Worker threads; 0 = all available cores.
    pub threads: usize,
    /// Δ in cosine units: pass 1 keeps the columns within Δ/τ (in C) of each row's maximum. Larger
    /// Δ keeps more columns but certifies more rows; results are exact for any Δ ≥ 0. 0.12: on
    /// real XFeat descriptors at τ = 0.05 it keeps ~60 columns per row and leaves ~1 % of the
    /// candidate rows to the recompute pass (0.15 keeps 130, 13 % over the cap; 0.08 recomputes 25 %).
    pub candidate_margin: f32,
    /// The arithmetic of the product (the best the CPU has of it; see [`Product`]).
    pub product: Product,
}

/// The arithmetic of the correlation product, chosen when the points are packed
/// (`PointDescriptors::for_product`). Default int8: 2× faster than f32 here, and MNN and
/// confident matches unchanged on the tests; it falls back to bf16, then f32, where the CPU
/// (or the SIMD cap) lacks the instructions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Product {
    /// faer's f32 product (exact to f32 rounding).
    F32,
    /// AVX512_BF16 `vdpbf16ps` (C within ~2e-3 at τ = 0.1).
    Bf16,
    /// u8·i8 products on per-vector-scaled int8 (C within ~2e-2 at τ = 0.05): AVX512_VNNI,
    /// AVX-VNNI or AVX2 `vpmaddubsw`, the best the CPU has.
    #[default]
    Int8,
}

impl Default for DualSoftmaxParams {
    fn default() -> Self {
        Self { temperature: super::CALIBRATED_TAU, row_block: 128, threads: 0, candidate_margin: 0.12, product: Product::default() }
    }
}

/// Cosine window below a row's maximum in which an approximate product's values are replaced by
/// exact ones (measured on real XFeat descriptors: about 8 columns per row).
const EXACT_MARGIN: f32 = 0.05;

/// A row whose possible winners outside its kept columns are more than 1/this of the columns is
/// left to the recompute pass: an exact f32 dot costs several times an int8 product entry.
const RESCORE_FRACTION: usize = 16;

/// Most kept columns per row; beyond that the row is left to the recompute pass.
const MAX_KEPT_PER_ROW: usize = 256;

/// Per-thread state of pass 1: column accumulators and the kept columns of its rows.
struct Pass1 {
    sum: Vec<f32>,
    top: kernels::ColumnTop2,
    /// Kept (column, C) of row k are kept[offsets[k]..offsets[k+1]]; `complete[k]` false when capped.
    kept: Vec<(u32, f32)>,
    offsets: Vec<usize>,
    complete: Vec<bool>,
    /// The row's largest C among the columns not kept (below its maximum - Δ).
    below_kept: Vec<f32>,
}

/// Dual-softmax + MNN + threshold. `query` is [M × 64] (re-normalised here).
pub fn match_descriptors(query: &[f32], points: &PointDescriptors, params: &DualSoftmaxParams, threshold: f32) -> Result<MatchResult, MatchError> {
    let tau = params.temperature;
    if !(tau.is_finite() && (0.01..=10.0).contains(&tau)) {
        return Err(MatchError::Config(format!("temperature {tau} is outside [0.01, 10]")));
    }
    if !(threshold.is_finite() && (0.0..=1.0).contains(&threshold)) {
        return Err(MatchError::Config(format!("threshold {threshold} is outside [0, 1]")));
    }
    // Fold 1/τ into the query so that the product is C directly.
    let q = normalised_rows(query, "query descriptors", 1.0 / tau)?;
    let m = q.len() / DESCRIPTOR_DIM;
    let p = points.len();
    if m == 0 || p == 0 {
        return Ok(MatchResult { matches: Vec::new(), num_mutual: 0, threshold, rows_recomputed: 0, rows_rescored: 0 });
    }
    if m > u32::MAX as usize || p > u32::MAX as usize {
        return Err(MatchError::Shape(format!("{m} cells × {p} points exceeds the u32 index range")));
    }
    let shift = 1.0 / tau;
    let block = tile_rows(params.row_block, p, min_tile_rows(points.product()));
    let threads = effective_threads(params.threads, m, block);
    let corr = Correlator::of(points);
    let corr = &corr;

    let margin = if params.candidate_margin.is_finite() { params.candidate_margin.max(0.0) / tau } else { 0.0 };

    let exact_points = (points.product() != Product::F32).then(|| points.as_slice());
    // Pass 1: row sums, column sums, column top-2 of 2C - ln r, kept columns per row.
    let mut log_row = vec![0.0f32; m];
    let rows_per_thread = m.div_ceil(threads).div_ceil(block) * block;
    let states: Vec<Pass1> = std::thread::scope(|s| {
        let handles: Vec<_> = log_row
            .chunks_mut(rows_per_thread)
            .enumerate()
            .map(|(t, lr)| {
                let q = &q;
                s.spawn(move || pass1(q, corr, exact_points, p, t * rows_per_thread, lr, block, shift, margin))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
    });
    let mut col_sum = vec![0.0f32; p];
    let mut top = kernels::ColumnTop2::new(p);
    for st in &states {
        col_sum.iter_mut().zip(&st.sum).for_each(|(a, b)| *a += b);
        // Later threads hold later rows.
        top.merge(&st.top);
    }
    let log_col: Vec<f32> = col_sum.iter().map(|&c| c.max(f32::MIN_POSITIVE).ln()).collect();
    let min_log_col = log_col.iter().copied().fold(f32::INFINITY, f32::min);
    // The sums are aggregates and robust to an approximate product; the argmax decisions are not,
    // so every decision below is taken on exact f32 values of C.
    let exact = |i: u32, j: u32| exact_c(&q, points.as_slice(), i as usize, j as usize);

    // Row argmax for the rows that are some column's best or second best.
    let mut cand: Vec<u32> = top.arg.iter().copied().chain(top.arg2.iter().zip(&top.second).filter(|(_, s)| s.is_finite()).map(|(a, _)| *a)).collect();
    cand.sort_unstable();
    cand.dedup();
    let mut row_best: Vec<(u32, u32, f32)> = Vec::with_capacity(cand.len());
    let mut recompute: Vec<u32> = Vec::new();
    // (ln c_j, j) ascending, built the first time a row needs it.
    let by_log_col = std::cell::OnceCell::new();
    let by_log_col = || {
        by_log_col.get_or_init(|| {
            let mut v: Vec<(f32, u32)> = log_col.iter().enumerate().map(|(j, &l)| (l, j as u32)).collect();
            v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            v
        })
    };
    let max_rescored = p / RESCORE_FRACTION;
    let mut rows_rescored = 0;
    for &i in &cand {
        let (t, k) = ((i as usize) / rows_per_thread, (i as usize) % rows_per_thread);
        let st = &states[t];
        let certified = st.complete[k].then(|| {
            let (mut bj, mut bv) = (0u32, f32::NEG_INFINITY);
            // The kept values near the maximum are exact already (pass 1 replaced them).
            for &(j, c) in &st.kept[st.offsets[k]..st.offsets[k + 1]] {
                let v = 2.0 * c - log_col[j as usize];
                if v > bv {
                    bj = j;
                    bv = v;
                }
            }
            // Every column not kept has C ≤ the row's largest C not kept (< row max - Δ), hence a
            // score within this bound.
            let below = st.below_kept[k];
            let bound = 2.0 * below - min_log_col;
            if bv > bound {
                return Some((bj, bv));
            }
            // Column j not kept scores at most 2·below - ln c_j, so only those with ln c_j
            // under this can beat the best kept one.
            let t = 2.0 * below - bv;
            let sorted = by_log_col();
            let n = sorted.partition_point(|&(l, _)| l <= t);
            if n > max_rescored {
                return None;
            }
            for &(l, j) in &sorted[..n] {
                let v = 2.0 * exact(i, j) - l;
                if v > bv || (v == bv && j < bj) {
                    bj = j;
                    bv = v;
                }
            }
            rows_rescored += 1;
            Some((bj, bv))
        });
        match certified.flatten() {
            Some((j, v)) => row_best.push((i, j, v)),
            None => recompute.push(i),
        }
    }
    let rows_recomputed = recompute.len();
    if !recompute.is_empty() {
        let per = recompute.len().div_ceil(threads).max(1);
        let extra: Vec<(u32, u32, f32)> = std::thread::scope(|s| {
            let handles: Vec<_> = recompute
                .chunks(per)
                .map(|rows| {
                    let (q, log_col) = (&q, &log_col);
                    s.spawn(move || pass2(q, corr, p, rows, log_col, block))
                })
                .collect();
            handles.into_iter().flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
        });
        row_best.extend(extra.into_iter().map(|(i, j, _)| (i, j, 2.0 * exact(i, j) - log_col[j as usize])));
        row_best.sort_unstable_by_key(|r| r.0);
    }

    // Mutual: the row is its column's best on exact values among the column's top two.
    let col_winner = |j: usize| {
        let a1 = top.arg[j];
        if !top.second[j].is_finite() {
            return a1;
        }
        let a2 = top.arg2[j];
        let (s1, s2) = (2.0 * exact(a1, j as u32) - log_row[a1 as usize], 2.0 * exact(a2, j as u32) - log_row[a2 as usize]);
        if s1 > s2 || (s1 == s2 && a1 < a2) {
            a1
        } else {
            a2
        }
    };
    let mut matches = Vec::new();
    let mut num_mutual = 0;
    for (i, j, score) in row_best {
        if col_winner(j as usize) != i {
            continue;
        }
        num_mutual += 1;
        let log_p = score - 2.0 * shift - log_row[i as usize];
        let confidence = log_p.min(0.0).exp();
        if confidence >= threshold {
            matches.push(Match { cell: i, point: j, confidence });
        }
    }
    Ok(MatchResult { matches, num_mutual, threshold, rows_recomputed, rows_rescored })
}

/// C_ij in f32 from the normalised rows (the query rows carry 1/τ).
fn exact_c(q: &[f32], p: &[f32], i: usize, j: usize) -> f32 {
    kernels::dot(&q[i * DESCRIPTOR_DIM..(i + 1) * DESCRIPTOR_DIM], &p[j * DESCRIPTOR_DIM..(j + 1) * DESCRIPTOR_DIM])
}

/// Bytes of one correlation tile at most: the product writes it and the two sweeps read it back,
/// so it should stay in a core's L2 (512 KiB on AMD Zen 2/3, 1 MiB and more on newer cores).
/// Each tile also re-reads all packed points, which bounds how short it may get (`min_rows`).
/// Measured in one run on 4800 real query cells, 2 threads, AVX2 (docs/results.md): int8 against
/// 32k points 155 ms p50 with this budget (4 rows) against 177 ms with 128 rows.
const TILE_BYTES: usize = 256 << 10;

/// Fewest rows per tile: 4 (a micro-kernel) for the int8 and bf16 products, 16 for f32, whose
/// packed points are four times larger (f32 against 32k points, AVX2: 315 ms at 16 rows, 368 ms
/// at 4, 336 ms at 128).
fn min_tile_rows(product: Product) -> usize {
    match product {
        Product::F32 => 16,
        Product::Int8 | Product::Bf16 => bf16::QUAD,
    }
}

/// Query rows per tile: `row_block` at most, fewer when the sub-map is large, never under
/// `min_rows`.
fn tile_rows(row_block: usize, p: usize, min_rows: usize) -> usize {
    row_block.clamp(1, 4096).min(TILE_BYTES / (4 * p.max(1))).max(min_rows).max(bf16::QUAD)
}

fn effective_threads(requested: usize, m: usize, block: usize) -> usize {
    let avail = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let t = if requested == 0 { avail } else { requested };
    t.clamp(1, m.div_ceil(block).max(1))
}

/// Per-thread packing buffers of the SIMD products.
#[derive(Default)]
struct Scratch {
    packed: Vec<u32>,
    padded: Vec<f32>,
    query: int8::PackedQuery,
}

/// The matrix product behind the tiles.
enum Correlator<'a> {
    /// faer f32 product with the column-major points.
    F32(&'a [f32]),
    F32Tile(f32_tile::Kernel, &'a f32_tile::PackedPoints),
    Bf16(&'a PackedPoints),
    Int8(int8::Kernel, &'a int8::PackedPoints),
}

impl<'a> Correlator<'a> {
    fn of(points: &'a PointDescriptors) -> Self {
        match &points.packed {
            Packed::Int8(k, b) => Correlator::Int8(*k, b),
            Packed::Bf16(b) => Correlator::Bf16(b),
            Packed::F32Tile(k, b) => Correlator::F32Tile(*k, b),
            Packed::Faer(t) => Correlator::F32(t),
        }
    }

    /// Distance between consecutive rows in a tile.
    fn stride(&self, p: usize) -> usize {
        match self {
            Correlator::F32(_) => p,
            Correlator::Bf16(b) => b.p_pad,
            Correlator::Int8(_, b) => b.p_pad,
            Correlator::F32Tile(_, b) => b.p_pad,
        }
    }

    fn tile(&self, block: usize, p: usize) -> Vec<f32> {
        vec![0.0; block.div_ceil(bf16::QUAD) * bf16::QUAD * self.stride(p)]
    }

    /// Tile C for the query rows in `q_rows` against all points: row k at tile[k·stride..][..p].
    fn run(&self, q_rows: &[f32], p: usize, tile: &mut [f32], scratch: &mut Scratch) {
        match self {
            Correlator::F32(pts_t) => {
                let rows = q_rows.len() / DESCRIPTOR_DIM;
                // C_blockᵀ (P × rows, column-major) = points (P × 64, column-major) · q_blockᵀ (64 × rows).
                let dst = MatMut::from_column_major_slice_mut(&mut tile[..p * rows], p, rows);
                let lhs = MatRef::from_column_major_slice(pts_t, p, DESCRIPTOR_DIM);
                let rhs = MatRef::from_column_major_slice(q_rows, DESCRIPTOR_DIM, rows);
                faer::linalg::matmul::matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
            }
            Correlator::F32Tile(k, b) => f32_tile::correlate(*k, q_rows, &mut scratch.padded, b, tile),
            Correlator::Bf16(b) => {
                let n_pad = bf16::pack_query(q_rows, &mut scratch.packed);
                bf16::correlate(&scratch.packed, n_pad, b, tile);
            }
            Correlator::Int8(k, b) => {
                int8::pack_query(*k, q_rows, &mut scratch.query);
                int8::correlate(*k, &scratch.query, b, tile);
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
/// `exact_points`: the f32 point rows when the product is approximate (None when it is f32).
fn pass1(q: &[f32], corr: &Correlator, exact_points: Option<&[f32]>, p: usize, row0: usize, log_row: &mut [f32], block: usize, shift: f32, margin: f32) -> Pass1 {
    let n = log_row.len();
    let mut st = Pass1 {
        sum: vec![0.0; p],
        top: kernels::ColumnTop2::new(p),
        kept: Vec::with_capacity(n * 16),
        offsets: Vec::with_capacity(n + 1),
        complete: Vec::with_capacity(n),
        below_kept: Vec::with_capacity(n),
    };
    st.offsets.push(0);
    let (mut tile, mut scratch, stride) = (corr.tile(block, p), Scratch::default(), corr.stride(p));
    // A row's exact rescoring reads point rows scattered over the sub-map (out of cache at 8000
    // points), so it is done one row later, after their loads were issued and the next row's
    // sweeps ran. Its collect sweep used the approximate sum, so nothing waits for it.
    let mut pending: Option<Rescore> = None;
    for b in 0..n.div_ceil(block) {
        let (r0, rows) = (row0 + b * block, block.min(n - b * block));
        corr.run(&q[r0 * DESCRIPTOR_DIM..(r0 + rows) * DESCRIPTOR_DIM], p, &mut tile, &mut scratch);
        for k in 0..rows {
            let c = &tile[k * stride..k * stride + p];
            let (r, max) = kernels::exp_row_col_sums(c, shift, &mut st.sum);
            let i = r0 + k;
            let before = st.kept.len();
            let (complete, below) = kernels::col_argmax_collect(c, r.max(f32::MIN_POSITIVE).ln(), i as u32, &mut st.top, max - margin, MAX_KEPT_PER_ROW, &mut st.kept);
            if !complete {
                st.kept.truncate(before);
            }
            st.complete.push(complete);
            st.below_kept.push(below);
            st.offsets.push(st.kept.len());
            if let (Some(done), Some(pts)) = (pending.take(), exact_points) {
                done.apply(&mut st, q, pts, shift, log_row, row0);
            }
            let this = Rescore { i, r, top: max - EXACT_MARGIN * shift, kept: before..st.kept.len() };
            match exact_points {
                Some(pts) if complete => {
                    this.prefetch(&st.kept, pts);
                    pending = Some(this);
                }
                _ => log_row[i - row0] = r.max(f32::MIN_POSITIVE).ln(),
            }
        }
    }
    if let (Some(done), Some(pts)) = (pending, exact_points) {
        done.apply(&mut st, q, pts, shift, log_row, row0);
    }
    st
}

/// Row i's exact rescoring: its kept columns within EXACT_MARGIN of its maximum (`top`) get
/// exact values, in the row's and their columns' sums and for the argmax. These are the terms a
/// near-tie and most of a sum's mass come from.
struct Rescore {
    i: usize,
    r: f32,
    top: f32,
    kept: std::ops::Range<usize>,
}

impl Rescore {
    fn prefetch(&self, kept: &[(u32, f32)], pts: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        for &(j, _) in kept[self.kept.clone()].iter().filter(|kc| kc.1 >= self.top) {
            let row = pts[j as usize * DESCRIPTOR_DIM..][..DESCRIPTOR_DIM].as_ptr();
            for line in 0..DESCRIPTOR_DIM / 16 {
                // SAFETY: a prefetch has no effect on memory; the address lies in `pts`.
                unsafe { std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(row.add(line * 16) as *const i8) };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (kept, pts);
    }

    /// Rescores row i and writes its ln r_i into `log_row` (whose first row is `row0`).
    fn apply(self, st: &mut Pass1, q: &[f32], pts: &[f32], shift: f32, log_row: &mut [f32], row0: usize) {
        let mut r = self.r;
        for kc in st.kept[self.kept].iter_mut().filter(|kc| kc.1 >= self.top) {
            let ce = exact_c(q, pts, self.i, kc.0 as usize);
            let d = kernels::exp_nonpositive(ce - shift) - kernels::exp_nonpositive(kc.1 - shift);
            r += d;
            st.sum[kc.0 as usize] += d;
            kc.1 = ce;
        }
        log_row[self.i - row0] = r.max(f32::MIN_POSITIVE).ln();
    }
}

fn pass2(q: &[f32], corr: &Correlator, p: usize, rows: &[u32], log_col: &[f32], block: usize) -> Vec<(u32, u32, f32)> {
    let mut out = Vec::with_capacity(rows.len());
    let (mut tile, mut scratch, stride) = (corr.tile(block, p), Scratch::default(), corr.stride(p));
    let mut gathered = vec![0.0f32; block * DESCRIPTOR_DIM];
    for chunk in rows.chunks(block) {
        for (k, &i) in chunk.iter().enumerate() {
            let i = i as usize;
            gathered[k * DESCRIPTOR_DIM..(k + 1) * DESCRIPTOR_DIM].copy_from_slice(&q[i * DESCRIPTOR_DIM..(i + 1) * DESCRIPTOR_DIM]);
        }
        corr.run(&gathered[..chunk.len() * DESCRIPTOR_DIM], p, &mut tile, &mut scratch);
        for (k, &i) in chunk.iter().enumerate() {
            let (j, v) = kernels::row_argmax(&tile[k * stride..k * stride + p], log_col);
            out.push((i, j as u32, v));
        }
    }
    out
}

/// Benchmark aid: runs only the tiled correlation product (same threads, tiles and product as
/// `match_descriptors`, no softmax), so the bench can split the time. Returns a checksum.
#[doc(hidden)]
pub fn correlation_only(query: &[f32], points: &PointDescriptors, params: &DualSoftmaxParams) -> Result<f32, MatchError> {
    let tau = params.temperature;
    let q = normalised_rows(query, "query descriptors", 1.0 / tau)?;
    let (m, p) = (q.len() / DESCRIPTOR_DIM, points.len());
    if m == 0 || p == 0 {
        return Ok(0.0);
    }
    let block = tile_rows(params.row_block, p, min_tile_rows(points.product()));
    let threads = effective_threads(params.threads, m, block);
    let corr = Correlator::of(points);
    let corr = &corr;
    let rows_per_thread = m.div_ceil(threads).div_ceil(block) * block;
    let sums: Vec<f32> = std::thread::scope(|s| {
        let handles: Vec<_> = q
            .chunks(rows_per_thread * DESCRIPTOR_DIM)
            .map(|qt| {
                s.spawn(move || {
                    let (mut tile, mut scratch) = (corr.tile(block, p), Scratch::default());
                    let mut acc = 0.0f32;
                    for qb in qt.chunks(block * DESCRIPTOR_DIM) {
                        corr.run(qb, p, &mut tile, &mut scratch);
                        acc += tile[0];
                    }
                    acc
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
    });
    Ok(sums.iter().sum())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tiles stay within the L2 budget whatever the sub-map, and never under the micro-kernel's
    /// rows nor over the configured height.
    #[test]
    fn tiles_fit_the_l2_budget() {
        let q = min_tile_rows(Product::Int8);
        assert_eq!(tile_rows(128, 8000, q), 8);
        assert_eq!(tile_rows(128, 2000, q), 32);
        assert_eq!(tile_rows(128, 500, q), 128);
        assert_eq!(tile_rows(16, 500, q), 16);
        assert_eq!(tile_rows(128, 1_000_000, q), bf16::QUAD);
        assert_eq!(tile_rows(128, 32_000, min_tile_rows(Product::F32)), 16);
        assert_eq!(tile_rows(1, 32_000, 1), bf16::QUAD);
        for p in [1usize, 64, 1000, 8000, 16_384, 65_536] {
            let rows = tile_rows(128, p, q);
            assert!(rows * p * 4 <= TILE_BYTES || rows == q, "{p} points: {rows} rows");
        }
    }
}
