//! Inner loops of the dual-softmax over one row of the correlation tile, written so LLVM
//! vectorises them (16 independent lanes, branch-free selects) and compiled three times:
//! AVX-512, AVX2+FMA and the baseline, picked at run time.

/// exp(x) for x ≤ 0 (clamped below at -87 so 2^n stays a normal float); relative error < 2e-7.
/// Cody–Waite reduction x = n·ln2 + r, |r| ≤ ln2/2, then a degree-6 Taylor polynomial.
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

/// Σ_j exp(c_j - shift), adding every term to `col_sum[j]` on the way.
#[inline(always)]
fn exp_row_col_sums_body(c: &[f32], shift: f32, col_sum: &mut [f32]) -> f32 {
    let col_sum = &mut col_sum[..c.len()];
    let mut acc = [0.0f32; LANES];
    let mut cc = c.chunks_exact(LANES);
    let mut cs = col_sum.chunks_exact_mut(LANES);
    for (a, s) in (&mut cc).zip(&mut cs) {
        for l in 0..LANES {
            let e = exp_nonpositive(a[l] - shift);
            acc[l] += e;
            s[l] += e;
        }
    }
    let mut total: f32 = acc.iter().sum();
    for (a, s) in cc.remainder().iter().zip(cs.into_remainder()) {
        let e = exp_nonpositive(a - shift);
        total += e;
        *s += e;
    }
    total
}

/// Column-wise running argmax of the log-domain score 2·c_j - lr (ties keep the earlier row).
#[inline(always)]
fn col_argmax_update_body(c: &[f32], lr: f32, row: u32, best: &mut [f32], arg: &mut [u32]) {
    let n = c.len();
    for ((&cv, b), a) in c.iter().zip(best[..n].iter_mut()).zip(arg[..n].iter_mut()) {
        let v = 2.0 * cv - lr;
        let better = v > *b;
        *b = if better { v } else { *b };
        *a = if better { row } else { *a };
    }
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
        pub(crate) fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn v512($($arg: $ty),*) -> $ret { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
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

dispatch!(
    /// Σ_j exp(c_j - shift) with col_sum[j] += exp(c_j - shift).
    exp_row_col_sums => exp_row_col_sums_body(c: &[f32], shift: f32, col_sum: &mut [f32]) -> f32
);
dispatch!(
    /// best[j], arg[j] ← max(best[j], 2·c_j - lr) and its row.
    col_argmax_update => col_argmax_update_body(c: &[f32], lr: f32, row: u32, best: &mut [f32], arg: &mut [u32]) -> ()
);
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
    fn kernels_match_scalar() {
        let c: Vec<f32> = (0..37).map(|j| ((j * 7919) % 101) as f32 / 10.0 - 5.0).collect();
        let mut cs = vec![1.0f32; 37];
        let s = exp_row_col_sums(&c, 10.0, &mut cs);
        let want: f64 = c.iter().map(|&x| ((x - 10.0) as f64).exp()).sum();
        assert!(((s as f64) - want).abs() / want < 1e-5);
        assert!((cs[3] - 1.0 - ((c[3] - 10.0) as f64).exp() as f32).abs() < 1e-6);
        let lc: Vec<f32> = (0..37).map(|j| (j % 5) as f32).collect();
        let (j, v) = row_argmax(&c, &lc);
        let (wj, wv) = c.iter().zip(&lc).map(|(a, b)| 2.0 * a - b).enumerate().fold((0, f32::NEG_INFINITY), |acc, (k, v)| if v > acc.1 { (k, v) } else { acc });
        assert_eq!((j, v), (wj, wv));
    }
}
