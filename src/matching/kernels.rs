//! Inner loops of the dual-softmax over one row of the correlation tile, written so LLVM
//! vectorises them (16 independent lanes, branch-free selects) and compiled three times:
//! AVX-512, AVX2+FMA and the baseline, picked at run time.

/// exp(x) for x ≤ 0 (clamped below at -87 so 2^n stays a normal float); relative error < 5e-7.
/// Cody–Waite reduction x = n·ln2 + r, |r| ≤ ln2/2, then a degree-6 Taylor polynomial (degree 5
/// measured no faster).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5·2^23: adding it rounds to an integer, which then sits in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 0.0);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let ni = (t.to_bits() as i32).wrapping_sub(0x4B40_0000);
    p * f32::from_bits(((ni + 127) << 23) as u32)
}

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

/// One sweep over the row: the column-wise running argmax of 2·c_j - lr (ties keep the earlier
/// row), and the kept columns (j, c_j) with c_j ≥ thr; false (and stops keeping) beyond `cap`.
/// Chunks are screened with a vectorised hit count so the scalar push runs only on hits.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn col_argmax_collect_body(c: &[f32], lr: f32, row: u32, best: &mut [f32], arg: &mut [u32], thr: f32, cap: usize, out: &mut Vec<(u32, f32)>) -> bool {
    let n = c.len();
    let (best, arg) = (&mut best[..n], &mut arg[..n]);
    let start = out.len();
    let mut complete = true;
    let mut cc = c.chunks_exact(LANES);
    let mut bb = best.chunks_exact_mut(LANES);
    let mut aa = arg.chunks_exact_mut(LANES);
    for (k, ((cv, b), a)) in (&mut cc).zip(&mut bb).zip(&mut aa).enumerate() {
        let mut hits = 0u32;
        for l in 0..LANES {
            let v = 2.0 * cv[l] - lr;
            let better = v > b[l];
            b[l] = if better { v } else { b[l] };
            a[l] = if better { row } else { a[l] };
            hits += (cv[l] >= thr) as u32;
        }
        if hits > 0 && complete {
            for (l, &v) in cv.iter().enumerate() {
                if v >= thr {
                    out.push(((k * LANES + l) as u32, v));
                }
            }
            complete = out.len() - start <= cap;
        }
    }
    let base = n - cc.remainder().len();
    for (l, ((&cv, b), a)) in cc.remainder().iter().zip(bb.into_remainder()).zip(aa.into_remainder()).enumerate() {
        let v = 2.0 * cv - lr;
        if v > *b {
            *b = v;
            *a = row;
        }
        if complete && cv >= thr {
            out.push(((base + l) as u32, cv));
            complete = out.len() - start <= cap;
        }
    }
    complete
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
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports AVX-512F (checked above).
                    return unsafe { v512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports AVX2 and FMA (checked above).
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
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F is present (checked above).
        return unsafe { exp_row_col_sums_avx512(c, shift, col_sum) };
    }
    exp_row_col_sums_portable(c, shift, col_sum)
}

dispatch!(
    /// Portable/AVX2 version of `exp_row_col_sums`.
    exp_row_col_sums_portable => exp_row_col_sums_body(c: &[f32], shift: f32, col_sum: &mut [f32]) -> (f32, f32)
);

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp_row_col_sums_avx512(c: &[f32], shift: f32, col_sum: &mut [f32]) -> (f32, f32) {
    use std::arch::x86_64::*;
    let n = c.len();
    assert!(col_sum.len() >= n);
    let (cp, sp) = (c.as_ptr(), col_sum.as_mut_ptr());
    let shiftv = _mm512_set1_ps(shift);
    let (lo, hi) = (_mm512_set1_ps(-87.0), _mm512_setzero_ps());
    let (log2e, magic) = (_mm512_set1_ps(std::f32::consts::LOG2_E), _mm512_set1_ps(12_582_912.0));
    let (ln2_hi, ln2_lo) = (_mm512_set1_ps(-0.693_145_75), _mm512_set1_ps(-1.428_606_8e-6));
    let coef = [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0f32].map(|k| _mm512_set1_ps(k));
    let bias = _mm512_set1_epi32(127 - 0x4B40_0000);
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
            let r = _mm512_fmadd_ps(nf, ln2_lo, _mm512_fmadd_ps(nf, ln2_hi, x));
            let mut p = coef[0];
            for k in &coef[1..] {
                p = _mm512_fmadd_ps(p, r, *k);
            }
            let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_castps_si512(t), bias)));
            let e = _mm512_mul_ps(p, scale);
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


/// Column argmax update plus the kept columns (c_j ≥ thr); false when more than `cap`.
/// LLVM does not vectorise the portable body (mixed-type selects plus the rare push), so the
/// AVX-512 path uses explicit mask compares and masked stores.
#[allow(clippy::too_many_arguments)]
pub(crate) fn col_argmax_collect(c: &[f32], lr: f32, row: u32, best: &mut [f32], arg: &mut [u32], thr: f32, cap: usize, out: &mut Vec<(u32, f32)>) -> bool {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F is present (checked above).
        return unsafe { col_argmax_collect_avx512(c, lr, row, best, arg, thr, cap, out) };
    }
    col_argmax_collect_body(c, lr, row, best, arg, thr, cap, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
fn col_argmax_collect_avx512(c: &[f32], lr: f32, row: u32, best: &mut [f32], arg: &mut [u32], thr: f32, cap: usize, out: &mut Vec<(u32, f32)>) -> bool {
    use std::arch::x86_64::*;
    let n = c.len();
    assert!(best.len() >= n && arg.len() >= n);
    let start = out.len();
    let mut complete = true;
    let (lrv, rowv, thrv) = (_mm512_set1_ps(lr), _mm512_set1_epi32(row as i32), _mm512_set1_ps(thr));
    let (cp, bp, ap) = (c.as_ptr(), best.as_mut_ptr(), arg.as_mut_ptr() as *mut i32);
    let mut j = 0;
    while j + LANES <= n {
        // SAFETY: j + 16 ≤ n ≤ len of c, best and arg (asserted above).
        unsafe {
            let cv = _mm512_loadu_ps(cp.add(j));
            let v = _mm512_sub_ps(_mm512_add_ps(cv, cv), lrv);
            let b = _mm512_loadu_ps(bp.add(j));
            let better = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, b);
            _mm512_mask_storeu_ps(bp.add(j), better, v);
            _mm512_mask_storeu_epi32(ap.add(j), better, rowv);
            let mut hits = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(cv, thrv);
            if hits != 0 && complete {
                while hits != 0 {
                    let l = hits.trailing_zeros() as usize;
                    out.push(((j + l) as u32, *cp.add(j + l)));
                    hits &= hits - 1;
                }
                complete = out.len() - start <= cap;
            }
        }
        j += LANES;
    }
    for jj in j..n {
        let v = 2.0 * c[jj] - lr;
        if v > best[jj] {
            best[jj] = v;
            arg[jj] = row;
        }
        if complete && c[jj] >= thr {
            out.push((jj as u32, c[jj]));
            complete = out.len() - start <= cap;
        }
    }
    complete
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
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1000.0) > 0.0);
    }

    #[test]
    fn simd_exp_matches_portable() {
        let c: Vec<f32> = (0..1000).map(|j| ((j * 7919) % 2001) as f32 / 100.0 - 10.0).collect();
        let (mut a, mut b) = (vec![0.0f32; 1000], vec![0.0f32; 1000]);
        let (sa, ma) = exp_row_col_sums(&c, 10.0, &mut a);
        let (sb, mb) = exp_row_col_sums_portable(&c, 10.0, &mut b);
        assert_eq!(ma, mb);
        assert!((sa - sb).abs() <= 1e-5 * sb, "{sa} vs {sb}");
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-6 * y.max(1e-30), "{x} vs {y}");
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
        // Fused sweep against a scalar reference.
        let (mut b1, mut a1) = (vec![0.5f32; 37], vec![7u32; 37]);
        let mut out = Vec::new();
        assert!(col_argmax_collect(&c, 1.0, 3, &mut b1, &mut a1, 4.0, 100, &mut out));
        for j in 0..37 {
            let v = 2.0 * c[j] - 1.0;
            assert_eq!((b1[j], a1[j]), if v > 0.5 { (v, 3) } else { (0.5, 7) });
        }
        assert_eq!(out, c.iter().enumerate().filter(|(_, &v)| v >= 4.0).map(|(j, &v)| (j as u32, v)).collect::<Vec<_>>());
        assert!(!out.is_empty());
        assert!(!col_argmax_collect(&c, 1.0, 3, &mut [0.0; 37], &mut [0; 37], -100.0, 5, &mut Vec::new()));
        let lc: Vec<f32> = (0..37).map(|j| (j % 5) as f32).collect();
        let (j, v) = row_argmax(&c, &lc);
        let (wj, wv) = c.iter().zip(&lc).map(|(a, b)| 2.0 * a - b).enumerate().fold((0, f32::NEG_INFINITY), |acc, (k, v)| if v > acc.1 { (k, v) } else { acc });
        assert_eq!((j, v), (wj, wv));
    }
}
