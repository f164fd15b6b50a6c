//! Inner loops of the dual-softmax over one row of the correlation tile: portable bodies written
//! so LLVM vectorises them (16 independent lanes, branch-free selects), plus explicit AVX-512 and
//! AVX2 versions of the two sweeps LLVM does not vectorise well, picked at run time within the
//! SIMD cap ([`super::simd`]).

/// exp(x) for x ≤ 0 (clamped below at -87 so 2^n stays a normal float); relative error < 8e-6,
/// which only the softmax normalisers see (a match's confidence is then taken with the exact
/// exp). Reduction x = n·ln2 + r, |r| ≤ ln2/2, a degree-4 minimax polynomial in r (fitted for
/// relative error), and 2^n added to the result's exponent bits as an integer: the exponential
/// sweep's time against the product's fell by 29 % (perf samples, Zen 1) against a two-constant reduction, a
/// degree-6 Taylor polynomial and a multiply by 2^n. Degree 3 (7.5e-5) moved confidences by 1e-4.
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    let x = x.clamp(-87.0, 0.0);
    let t = x * std::f32::consts::LOG2_E + EXP_MAGIC;
    let n = t - EXP_MAGIC;
    let r = x - n * std::f32::consts::LN_2;
    let [c0, c1, c2, c3, c4] = EXP_COEF;
    let p = c0 + r * (c1 + r * (c2 + r * (c3 + r * c4)));
    f32::from_bits(p.to_bits().wrapping_add(t.to_bits() << 23))
}

/// <a, b> of two descriptor rows in eight independent partial sums, so that the loop vectorises
/// (a single running sum is a chain of dependent adds).
#[inline]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum()
}

/// 1.5·2^23: adding it rounds to an integer n, which then sits in the low mantissa bits, so that
/// `t.to_bits() << 23` is n·2^23 modulo 2^32 (the constant's own bits shift out).
const EXP_MAGIC: f32 = 12_582_912.0;

/// exp(r) ≈ Σ_k c_k r^k on [-ln2/2, ln2/2], degree 4, minimax in relative error (2.6e-6).
const EXP_COEF: [f32; 5] = [0.999_999_3, 0.999_963_4, 0.500_043_6, 0.167_909, 0.041_458_514];

const LANES: usize = 16;

/// (Σ_j exp(c_j - shift), max_j c_j), adding every term to `col_sum[j]` on the way.
#[inline(always)]
fn exp_row_col_sums_body(c: &[f32], shift: f32, col_sum: &mut [f32]) -> (f32, f32) {
    let col_sum = &mut col_sum[..c.len()];
    let mut acc = [0.0f32; LANES];
    let mut mx = [f32::NEG_INFINITY; LANES];
    let mut cc = c.chunks_exact(LANES);
    let mut cs = col_sum.chunks_exact_mut(LANES);
    for (a, s) in (&mut cc).zip(&mut cs) {
        for l in 0..LANES {
            let e = exp_nonpositive(a[l] - shift);
            acc[l] += e;
            s[l] += e;
            mx[l] = if a[l] > mx[l] { a[l] } else { mx[l] };
        }
    }
    let mut total: f32 = acc.iter().sum();
    let mut max = mx.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for (a, s) in cc.remainder().iter().zip(cs.into_remainder()) {
        let e = exp_nonpositive(a - shift);
        total += e;
        *s += e;
        max = max.max(*a);
    }
    (total, max)
}

/// Per column, the best and second-best (value, row) of 2·C_ij - ln r_i over the rows seen so
/// far (ties keep the earlier row). The second lets an approximate product's column argmax be
/// decided again on exact values.
#[derive(Debug, Clone)]
pub(crate) struct ColumnTop2 {
    pub best: Vec<f32>,
    pub arg: Vec<u32>,
    pub second: Vec<f32>,
    pub arg2: Vec<u32>,
}

impl ColumnTop2 {
    pub(crate) fn new(p: usize) -> Self {
        Self { best: vec![f32::NEG_INFINITY; p], arg: vec![0; p], second: vec![f32::NEG_INFINITY; p], arg2: vec![0; p] }
    }

    /// Folds in `later`, which holds only rows after this one's (so ties keep this one's).
    pub(crate) fn merge(&mut self, later: &ColumnTop2) {
        for j in 0..self.best.len() {
            let (b, s) = ((self.best[j], self.arg[j]), (self.second[j], self.arg2[j]));
            let (lb, ls) = ((later.best[j], later.arg[j]), (later.second[j], later.arg2[j]));
            let (first, second) = if lb.0 > b.0 { (lb, if b.0 >= ls.0 { b } else { ls }) } else { (b, if s.0 >= lb.0 { s } else { lb }) };
            (self.best[j], self.arg[j], self.second[j], self.arg2[j]) = (first.0, first.1, second.0, second.1);
        }
    }
}

/// One sweep over the row: the column-wise running top-2 of 2·c_j - lr (ties keep the earlier
/// row), and the kept columns (j, c_j) with c_j ≥ thr; false (and stops keeping) beyond `cap`.
/// Chunks are screened with a vectorised hit count so the scalar push runs only on hits.
/// Also returns the largest c_j under `thr` (−∞ if none): the bound on every column not kept.
#[inline(always)]
fn col_argmax_collect_body(c: &[f32], lr: f32, row: u32, top: &mut ColumnTop2, thr: f32, cap: usize, out: &mut Vec<(u32, f32)>) -> (bool, f32) {
    let n = c.len();
    let (b1, a1, b2, a2) = (&mut top.best[..n], &mut top.arg[..n], &mut top.second[..n], &mut top.arg2[..n]);
    let start = out.len();
    let mut complete = true;
    let mut below = f32::NEG_INFINITY;
    for k in (0..n).step_by(LANES) {
        let e = (k + LANES).min(n);
        let mut hits = 0u32;
        for l in k..e {
            below = if c[l] < thr && c[l] > below { c[l] } else { below };
            let v = 2.0 * c[l] - lr;
            let (m1, m2) = (v > b1[l], v > b2[l]);
            let nb2 = if m1 { b1[l] } else if m2 { v } else { b2[l] };
            let na2 = if m1 { a1[l] } else if m2 { row } else { a2[l] };
            b1[l] = if m1 { v } else { b1[l] };
            a1[l] = if m1 { row } else { a1[l] };
            b2[l] = nb2;
            a2[l] = na2;
            hits += (c[l] >= thr) as u32;
        }
        if hits > 0 && complete {
            for (l, &v) in c[k..e].iter().enumerate() {
                if v >= thr {
                    out.push(((k + l) as u32, v));
                }
            }
            complete = out.len() - start <= cap;
        }
    }
    (complete, below)
}

/// argmax_j of 2·c_j - lc_j (first index on ties) and its value.
#[inline(always)]
fn row_argmax_body(c: &[f32], lc: &[f32]) -> (usize, f32) {
    let lc = &lc[..c.len()];
    let mut bv = [f32::NEG_INFINITY; LANES];
    let mut bi = [u32::MAX; LANES];
    let mut cc = c.chunks_exact(LANES);
    let mut ll = lc.chunks_exact(LANES);
    let mut base = 0u32;
    for (a, b) in (&mut cc).zip(&mut ll) {
        for l in 0..LANES {
            let v = 2.0 * a[l] - b[l];
            let better = v > bv[l];
            bv[l] = if better { v } else { bv[l] };
            bi[l] = if better { base + l as u32 } else { bi[l] };
        }
        base += LANES as u32;
    }
    let (mut best_v, mut best_i) = (f32::NEG_INFINITY, u32::MAX);
    for l in 0..LANES {
        if bv[l] > best_v || (bv[l] == best_v && bi[l] < best_i) {
            best_v = bv[l];
            best_i = bi[l];
        }
    }
    for (k, (&a, &b)) in cc.remainder().iter().zip(ll.remainder()).enumerate() {
        let v = 2.0 * a - b;
        if v > best_v {
            best_v = v;
            best_i = base + k as u32;
        }
    }
    (if best_i == u32::MAX { 0 } else { best_i as usize }, best_v)
}

macro_rules! dispatch {
    ($(#[$m:meta])* $name:ident => $body:ident ( $($arg:ident : $ty:ty),* ) -> $ret:ty) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        pub(crate) fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                fn v512($($arg: $ty),*) -> $ret { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn v256($($arg: $ty),*) -> $ret { $body($($arg),*) }
                let isa = super::simd::isa();
                if isa.avx512f {
                    // SAFETY: the CPU supports AVX-512F (the cap only removes features).
                    return unsafe { v512($($arg),*) };
                }
                if isa.avx2_fma {
                    // SAFETY: the CPU supports AVX2 and FMA (as above).
                    return unsafe { v256($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

/// (Σ_j exp(c_j - shift), max_j c_j) with col_sum[j] += exp(c_j - shift). The AVX-512 path is
/// the same polynomial written with FMAs (LLVM may not contract the portable mul+add).
pub(crate) fn exp_row_col_sums(c: &[f32], shift: f32, col_sum: &mut [f32]) -> (f32, f32) {
    #[cfg(target_arch = "x86_64")]
    {
        let isa = super::simd::isa();
        if isa.avx512f {
            // SAFETY: AVX-512F is present (the cap only removes features).
            return unsafe { exp_row_col_sums_avx512(c, shift, col_sum) };
        }
        if isa.avx2_fma {
            // SAFETY: AVX2 and FMA are present (as above).
            return unsafe { exp_row_col_sums_avx2(c, shift, col_sum) };
        }
    }
    exp_row_col_sums_body(c, shift, col_sum)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp_row_col_sums_avx512(c: &[f32], shift: f32, col_sum: &mut [f32]) -> (f32, f32) {
    use std::arch::x86_64::*;
    let n = c.len();
    assert!(col_sum.len() >= n);
    let (cp, sp) = (c.as_ptr(), col_sum.as_mut_ptr());
    let shiftv = _mm512_set1_ps(shift);
    let (lo, hi) = (_mm512_set1_ps(-87.0), _mm512_setzero_ps());
    let (log2e, magic, neg_ln2) = (_mm512_set1_ps(std::f32::consts::LOG2_E), _mm512_set1_ps(EXP_MAGIC), _mm512_set1_ps(-std::f32::consts::LN_2));
    let [c0, c1, c2, c3, c4] = EXP_COEF.map(|k| _mm512_set1_ps(k));
    let (mut acc, mut mx) = (_mm512_setzero_ps(), _mm512_set1_ps(f32::NEG_INFINITY));
    let mut j = 0;
    while j + LANES <= n {
        // SAFETY: j + 16 ≤ n ≤ len of c and col_sum (asserted above).
        unsafe {
            let cv = _mm512_loadu_ps(cp.add(j));
            mx = _mm512_max_ps(mx, cv);
            let x = _mm512_min_ps(_mm512_max_ps(_mm512_sub_ps(cv, shiftv), lo), hi);
            let t = _mm512_fmadd_ps(x, log2e, magic);
            let nf = _mm512_sub_ps(t, magic);
            let r = _mm512_fmadd_ps(nf, neg_ln2, x);
            let p = _mm512_fmadd_ps(_mm512_fmadd_ps(_mm512_fmadd_ps(_mm512_fmadd_ps(c4, r, c3), r, c2), r, c1), r, c0);
            let e = _mm512_castsi512_ps(_mm512_add_epi32(_mm512_castps_si512(p), _mm512_slli_epi32::<23>(_mm512_castps_si512(t))));
            acc = _mm512_add_ps(acc, e);
            _mm512_storeu_ps(sp.add(j), _mm512_add_ps(_mm512_loadu_ps(sp.add(j)), e));
        }
        j += LANES;
    }
    let mut total = _mm512_reduce_add_ps(acc);
    let mut max = _mm512_reduce_max_ps(mx);
    for jj in j..n {
        let e = exp_nonpositive(c[jj] - shift);
        total += e;
        col_sum[jj] += e;
        max = max.max(c[jj]);
    }
    (total, max)
}


/// `exp_row_col_sums` on 256 bits: the same polynomial with FMAs, two vectors per step.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn exp_row_col_sums_avx2(c: &[f32], shift: f32, col_sum: &mut [f32]) -> (f32, f32) {
    use std::arch::x86_64::*;
    const W: usize = 8;
    let n = c.len();
    assert!(col_sum.len() >= n);
    let (cp, sp) = (c.as_ptr(), col_sum.as_mut_ptr());
    let shiftv = _mm256_set1_ps(shift);
    let (lo, hi) = (_mm256_set1_ps(-87.0), _mm256_setzero_ps());
    let (log2e, magic, neg_ln2) = (_mm256_set1_ps(std::f32::consts::LOG2_E), _mm256_set1_ps(EXP_MAGIC), _mm256_set1_ps(-std::f32::consts::LN_2));
    let [c0, c1, c2, c3, c4] = EXP_COEF.map(|k| _mm256_set1_ps(k));
    let exp = |cv: __m256| {
        let x = _mm256_min_ps(_mm256_max_ps(_mm256_sub_ps(cv, shiftv), lo), hi);
        let t = _mm256_fmadd_ps(x, log2e, magic);
        let nf = _mm256_sub_ps(t, magic);
        let r = _mm256_fmadd_ps(nf, neg_ln2, x);
        let p = _mm256_fmadd_ps(_mm256_fmadd_ps(_mm256_fmadd_ps(_mm256_fmadd_ps(c4, r, c3), r, c2), r, c1), r, c0);
        _mm256_castsi256_ps(_mm256_add_epi32(_mm256_castps_si256(p), _mm256_slli_epi32::<23>(_mm256_castps_si256(t))))
    };
    let (mut acc, mut mx) = ([_mm256_setzero_ps(); 2], [_mm256_set1_ps(f32::NEG_INFINITY); 2]);
    let mut j = 0;
    while j + 2 * W <= n {
        for v in 0..2 {
            // SAFETY: j + 16 ≤ n ≤ len of c and col_sum (asserted above).
            unsafe {
                let o = j + v * W;
                let cv = _mm256_loadu_ps(cp.add(o));
                mx[v] = _mm256_max_ps(mx[v], cv);
                let e = exp(cv);
                acc[v] = _mm256_add_ps(acc[v], e);
                _mm256_storeu_ps(sp.add(o), _mm256_add_ps(_mm256_loadu_ps(sp.add(o)), e));
            }
        }
        j += 2 * W;
    }
    let (mut a8, mut m8) = ([0.0f32; W], [0.0f32; W]);
    // SAFETY: W-float arrays.
    unsafe {
        _mm256_storeu_ps(a8.as_mut_ptr(), _mm256_add_ps(acc[0], acc[1]));
        _mm256_storeu_ps(m8.as_mut_ptr(), _mm256_max_ps(mx[0], mx[1]));
    }
    let mut total: f32 = a8.iter().sum();
    let mut max = m8.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for jj in j..n {
        let e = exp_nonpositive(c[jj] - shift);
        total += e;
        col_sum[jj] += e;
        max = max.max(c[jj]);
    }
    (total, max)
}

/// Column top-2 update plus the kept columns (c_j ≥ thr); false when more than `cap`; and the
/// largest c_j under `thr`. LLVM does not vectorise the portable body (mixed-type selects plus
/// the rare push), so the AVX-512 and AVX2 paths use explicit compares and blends.
pub(crate) fn col_argmax_collect(c: &[f32], lr: f32, row: u32, top: &mut ColumnTop2, thr: f32, cap: usize, out: &mut Vec<(u32, f32)>) -> (bool, f32) {
    assert!(top.best.len() >= c.len() && top.arg.len() >= c.len() && top.second.len() >= c.len() && top.arg2.len() >= c.len());
    #[cfg(target_arch = "x86_64")]
    {
        let isa = super::simd::isa();
        if isa.avx512f {
            // SAFETY: AVX-512F is present (the cap only removes features); lengths asserted.
            return unsafe { col_argmax_collect_avx512(c, lr, row, top, thr, cap, out) };
        }
        if isa.avx2_fma {
            // SAFETY: AVX2 is present (as above); lengths asserted.
            return unsafe { col_argmax_collect_avx2(c, lr, row, top, thr, cap, out) };
        }
    }
    col_argmax_collect_body(c, lr, row, top, thr, cap, out)
}

/// Pushes the kept columns of one chunk (bit l of `hits` set: column j + l).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn push_hits(c: &[f32], j: usize, mut hits: u32, out: &mut Vec<(u32, f32)>) {
    while hits != 0 {
        let l = hits.trailing_zeros() as usize;
        out.push(((j + l) as u32, c[j + l]));
        hits &= hits - 1;
    }
}

/// The scalar tail of the SIMD sweeps (the body on the last partial chunk).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn collect_tail(c: &[f32], j0: usize, lr: f32, row: u32, top: &mut ColumnTop2, thr: f32, cap: usize, start: usize, complete: bool, below: f32, out: &mut Vec<(u32, f32)>) -> (bool, f32) {
    let (mut complete, mut below) = (complete, below);
    for j in j0..c.len() {
        if c[j] < thr && c[j] > below {
            below = c[j];
        }
        let v = 2.0 * c[j] - lr;
        if v > top.best[j] {
            (top.second[j], top.arg2[j]) = (top.best[j], top.arg[j]);
            (top.best[j], top.arg[j]) = (v, row);
        } else if v > top.second[j] {
            (top.second[j], top.arg2[j]) = (v, row);
        }
        if complete && c[j] >= thr {
            out.push((j as u32, c[j]));
            complete = out.len() - start <= cap;
        }
    }
    (complete, below)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn col_argmax_collect_avx512(c: &[f32], lr: f32, row: u32, top: &mut ColumnTop2, thr: f32, cap: usize, out: &mut Vec<(u32, f32)>) -> (bool, f32) {
    use std::arch::x86_64::*;
    let n = c.len();
    let start = out.len();
    let mut complete = true;
    let (lrv, rowv, thrv) = (_mm512_set1_ps(lr), _mm512_set1_epi32(row as i32), _mm512_set1_ps(thr));
    let mut below = _mm512_set1_ps(f32::NEG_INFINITY);
    let (cp, b1p, a1p) = (c.as_ptr(), top.best.as_mut_ptr(), top.arg.as_mut_ptr() as *mut i32);
    let (b2p, a2p) = (top.second.as_mut_ptr(), top.arg2.as_mut_ptr() as *mut i32);
    let mut j = 0;
    while j + LANES <= n {
        // SAFETY: j + 16 ≤ n ≤ every slice's length (asserted by the caller).
        unsafe {
            let cv = _mm512_loadu_ps(cp.add(j));
            let v = _mm512_sub_ps(_mm512_add_ps(cv, cv), lrv);
            let b2 = _mm512_loadu_ps(b2p.add(j));
            let m2 = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, b2);
            let hits = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(cv, thrv);
            below = _mm512_mask_max_ps(below, _mm512_cmp_ps_mask::<_CMP_LT_OQ>(cv, thrv), below, cv);
            // After the first rows most chunks beat no column's second best: nothing to store.
            if m2 | hits == 0 {
                j += LANES;
                continue;
            }
            let b1 = _mm512_loadu_ps(b1p.add(j));
            let (a1, a2) = (_mm512_loadu_si512(a1p.add(j) as *const __m512i), _mm512_loadu_si512(a2p.add(j) as *const __m512i));
            let m1 = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, b1);
            _mm512_storeu_ps(b2p.add(j), _mm512_mask_blend_ps(m1, _mm512_mask_blend_ps(m2, b2, v), b1));
            _mm512_storeu_si512(a2p.add(j) as *mut __m512i, _mm512_mask_blend_epi32(m1, _mm512_mask_blend_epi32(m2, a2, rowv), a1));
            _mm512_mask_storeu_ps(b1p.add(j), m1, v);
            _mm512_mask_storeu_epi32(a1p.add(j), m1, rowv);
            if hits != 0 && complete {
                push_hits(c, j, hits as u32, out);
                complete = out.len() - start <= cap;
            }
        }
        j += LANES;
    }
    let below = _mm512_reduce_max_ps(below);
    collect_tail(c, j, lr, row, top, thr, cap, start, complete, below, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn col_argmax_collect_avx2(c: &[f32], lr: f32, row: u32, top: &mut ColumnTop2, thr: f32, cap: usize, out: &mut Vec<(u32, f32)>) -> (bool, f32) {
    use std::arch::x86_64::*;
    const W: usize = 8;
    let n = c.len();
    let start = out.len();
    let mut complete = true;
    let (lrv, rowv, thrv) = (_mm256_set1_ps(lr), _mm256_castsi256_ps(_mm256_set1_epi32(row as i32)), _mm256_set1_ps(thr));
    let neg_inf = _mm256_set1_ps(f32::NEG_INFINITY);
    let mut below = neg_inf;
    let (cp, b1p, a1p) = (c.as_ptr(), top.best.as_mut_ptr(), top.arg.as_mut_ptr() as *mut f32);
    let (b2p, a2p) = (top.second.as_mut_ptr(), top.arg2.as_mut_ptr() as *mut f32);
    let mut j = 0;
    while j + W <= n {
        // SAFETY: j + 8 ≤ n ≤ every slice's length (asserted by the caller). Row ids move as
        // f32 bit patterns through the blends, never through arithmetic.
        unsafe {
            let cv = _mm256_loadu_ps(cp.add(j));
            let v = _mm256_sub_ps(_mm256_add_ps(cv, cv), lrv);
            let b2 = _mm256_loadu_ps(b2p.add(j));
            let m2 = _mm256_cmp_ps::<_CMP_GT_OQ>(v, b2);
            let hit_mask = _mm256_cmp_ps::<_CMP_GE_OQ>(cv, thrv);
            below = _mm256_max_ps(below, _mm256_blendv_ps(cv, neg_inf, hit_mask));
            // After the first rows most chunks beat no column's second best: nothing to store.
            if _mm256_movemask_ps(_mm256_or_ps(m2, hit_mask)) == 0 {
                j += W;
                continue;
            }
            let b1 = _mm256_loadu_ps(b1p.add(j));
            let (a1, a2) = (_mm256_loadu_ps(a1p.add(j)), _mm256_loadu_ps(a2p.add(j)));
            let m1 = _mm256_cmp_ps::<_CMP_GT_OQ>(v, b1);
            _mm256_storeu_ps(b2p.add(j), _mm256_blendv_ps(_mm256_blendv_ps(b2, v, m2), b1, m1));
            _mm256_storeu_ps(a2p.add(j), _mm256_blendv_ps(_mm256_blendv_ps(a2, rowv, m2), a1, m1));
            _mm256_storeu_ps(b1p.add(j), _mm256_blendv_ps(b1, v, m1));
            _mm256_storeu_ps(a1p.add(j), _mm256_blendv_ps(a1, rowv, m1));
            let hits = _mm256_movemask_ps(hit_mask) as u32;
            if hits != 0 && complete {
                push_hits(c, j, hits, out);
                complete = out.len() - start <= cap;
            }
        }
        j += W;
    }
    let mut b8 = [0.0f32; W];
    // SAFETY: a W-float array.
    unsafe { _mm256_storeu_ps(b8.as_mut_ptr(), below) };
    collect_tail(c, j, lr, row, top, thr, cap, start, complete, b8.iter().copied().fold(f32::NEG_INFINITY, f32::max), out)
}

dispatch!(
    /// argmax_j (2·c_j - lc_j).
    row_argmax => row_argmax_body(c: &[f32], lc: &[f32]) -> (usize, f32)
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0.0f64;
        for k in 0..=200_000 {
            let x = -87.0 * k as f32 / 200_000.0;
            let got = exp_nonpositive(x) as f64;
            let want = (x as f64).exp();
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 8e-6, "worst relative error {worst}");
        assert!((exp_nonpositive(0.0) - 1.0).abs() < 1e-6);
        assert!(exp_nonpositive(-1000.0) > 0.0);
    }

    /// Every explicit version this CPU can run, with the portable body as the reference.
    type ExpFn = fn(&[f32], f32, &mut [f32]) -> (f32, f32);
    type CollectFn = fn(&[f32], f32, u32, &mut ColumnTop2, f32, usize, &mut Vec<(u32, f32)>) -> (bool, f32);
    fn variants() -> Vec<(&'static str, ExpFn, CollectFn)> {
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
        let mut v: Vec<(&'static str, ExpFn, CollectFn)> = vec![("portable", exp_row_col_sums_body, col_argmax_collect_body)];
        #[cfg(target_arch = "x86_64")]
        {
            let isa = crate::matching::simd::detected_isa();
            if isa.avx512f {
                // SAFETY: AVX-512F detected.
                v.push(("avx512", |c, s, cs| unsafe { exp_row_col_sums_avx512(c, s, cs) }, |c, lr, r, top, t, cap, o| unsafe { col_argmax_collect_avx512(c, lr, r, top, t, cap, o) }));
            }
            if isa.avx2_fma {
                // SAFETY: AVX2 and FMA detected.
                v.push(("avx2", |c, s, cs| unsafe { exp_row_col_sums_avx2(c, s, cs) }, |c, lr, r, top, t, cap, o| unsafe { col_argmax_collect_avx2(c, lr, r, top, t, cap, o) }));
            }
        }
        v
    }

    #[test]
    fn simd_sweeps_match_portable() {
        // Lengths with and without a remainder; values across the clamp.
        for n in [1000usize, 1013, 7] {
            let c: Vec<f32> = (0..n).map(|j| ((j * 7919) % 2001) as f32 / 100.0 - 10.0).collect();
            let mut ref_sum = vec![0.5f32; n];
            let (sr, mr) = exp_row_col_sums_body(&c, 10.0, &mut ref_sum);
            // Two rows through the reference, so that both the best and the second move.
            let sweep = |collect: CollectFn| {
                let mut top = ColumnTop2::new(n);
                top.best.iter_mut().for_each(|b| *b = 1.0);
                let mut out = Vec::new();
                let c1: Vec<f32> = c.iter().map(|v| v * 0.9 + 0.3).collect();
                let (complete0, below0) = collect(&c, 1.5, 4, &mut top, 8.0, 1000, &mut out);
                let (complete1, below1) = collect(&c1, 1.0, 5, &mut top, 8.0, 1000, &mut out);
                (complete0 && complete1, below0, below1, top.best, top.arg, top.second, top.arg2, out)
            };
            let reference = sweep(col_argmax_collect_body);
            for (name, exp, collect) in variants() {
                let mut cs = vec![0.5f32; n];
                let (s, m) = exp(&c, 10.0, &mut cs);
                assert_eq!(m, mr, "{name} n={n}");
                assert!((s - sr).abs() <= 1e-5 * sr, "{name}: {s} vs {sr}");
                for (x, y) in cs.iter().zip(&ref_sum) {
                    assert!((x - y).abs() <= 1e-6 * y.max(1e-30), "{name}: {x} vs {y}");
                }
                assert_eq!(sweep(collect), reference, "{name} n={n}");
                assert!(!collect(&c, 1.5, 4, &mut ColumnTop2::new(n), -100.0, 5, &mut Vec::new()).0, "{name}: cap");
            }
        }
    }

    #[test]
    fn kernels_match_scalar() {
        let c: Vec<f32> = (0..37).map(|j| ((j * 7919) % 101) as f32 / 10.0 - 5.0).collect();
        let mut cs = vec![1.0f32; 37];
        let (s, mx) = exp_row_col_sums(&c, 10.0, &mut cs);
        assert_eq!(mx, c.iter().copied().fold(f32::NEG_INFINITY, f32::max));
        let want: f64 = c.iter().map(|&x| ((x - 10.0) as f64).exp()).sum();
        assert!(((s as f64) - want).abs() / want < 1e-5);
        assert!((cs[3] - 1.0 - ((c[3] - 10.0) as f64).exp() as f32).abs() < 1e-6);
        // Fused sweep against a plain scalar top-2: best 0.5 (row 7), second 0.2 (row 6) before.
        let mut top = ColumnTop2::new(37);
        (top.best.fill(0.5), top.arg.fill(7), top.second.fill(0.2), top.arg2.fill(6));
        let mut out = Vec::new();
        let (complete, below) = col_argmax_collect(&c, 1.0, 3, &mut top, 4.0, 100, &mut out);
        assert!(complete);
        assert_eq!(below, c.iter().copied().filter(|&v| v < 4.0).fold(f32::NEG_INFINITY, f32::max), "largest value not kept");
        for j in 0..37 {
            let v = 2.0 * c[j] - 1.0;
            let want = if v > 0.5 { (v, 3, 0.5, 7) } else if v > 0.2 { (0.5, 7, v, 3) } else { (0.5, 7, 0.2, 6) };
            assert_eq!((top.best[j], top.arg[j], top.second[j], top.arg2[j]), want, "column {j}");
        }
        assert_eq!(out, c.iter().enumerate().filter(|(_, &v)| v >= 4.0).map(|(j, &v)| (j as u32, v)).collect::<Vec<_>>());
        assert!(!out.is_empty());
        assert!(!col_argmax_collect(&c, 1.0, 3, &mut ColumnTop2::new(37), -100.0, 5, &mut Vec::new()).0);
        // Merging keeps the earlier rows on ties.
        let mut early = ColumnTop2 { best: vec![3.0, 1.0], arg: vec![0, 1], second: vec![2.0, 0.5], arg2: vec![2, 3] };
        let later = ColumnTop2 { best: vec![3.0, 4.0], arg: vec![10, 11], second: vec![2.5, 0.7], arg2: vec![12, 13] };
        early.merge(&later);
        assert_eq!((early.best, early.arg, early.second, early.arg2), (vec![3.0, 4.0], vec![0, 11], vec![3.0, 1.0], vec![10, 1]));
        let lc: Vec<f32> = (0..37).map(|j| (j % 5) as f32).collect();
        let (j, v) = row_argmax(&c, &lc);
        let (wj, wv) = c.iter().zip(&lc).map(|(a, b)| 2.0 * a - b).enumerate().fold((0, f32::NEG_INFINITY), |acc, (k, v)| if v > acc.1 { (k, v) } else { acc });
        assert_eq!((j, v), (wj, wv));
    }
}
