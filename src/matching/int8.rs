//! int8 correlation kernels. Each descriptor is quantised with its own scale (max |component| ↦
//! the top level), so a unit 64-D cosine moves by ~1e-3, i.e. C by ~0.02 at τ = 0.05. On x86 the
//! query side is offset to u8 (u8·i8 is what the instructions multiply); the offset is removed
//! with a per-point correction offset·Σb. Four kernels, the best the CPU allows ([`super::simd`]):
//! - AVX-512 VNNI `vpdpbusd` zmm: four u8·i8 products per i32 lane, 64 per instruction;
//! - AVX-VNNI `vpdpbusd` ymm: the same on 256 bits;
//! - AVX2 `vpmaddubsw` + `vpmaddwd`: pairs of u8·i8 summed to i16 (saturating), then to i32.
//!   The query keeps 7 bits (levels ±63, offset 64) so that a pair never exceeds
//!   2·127·127 = 32 258 < 32 767;
//! - aarch64 `sdot` (FEAT_DotProd: Neoverse N1 and later, Graviton 2+, Ampere Altra, Apple M1+):
//!   four i8·i8 products per i32 lane, 16 per instruction, the query signed (no offset).

use super::simd::Isa;

/// Points per micro-kernel column group of the zmm kernel (4 vectors of 16 lanes); every
/// kernel's group divides it.
pub(crate) const GROUP: usize = 64;
/// Query rows per micro-kernel.
pub(crate) const QUAD: usize = 4;
const KQUADS: usize = super::DESCRIPTOR_DIM / 4;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kernel {
    Avx512Vnni,
    AvxVnni,
    Avx2,
    NeonDot,
}

impl Kernel {
    /// Fastest first (the x86 ones and the aarch64 one never meet on one CPU).
    pub(crate) const ALL: [Kernel; 4] = [Kernel::Avx512Vnni, Kernel::AvxVnni, Kernel::Avx2, Kernel::NeonDot];

    pub(crate) fn supported(self, isa: &Isa) -> bool {
        match self {
            Kernel::Avx512Vnni => isa.avx512_vnni,
            Kernel::AvxVnni => isa.avx_vnni,
            Kernel::Avx2 => isa.avx2_fma,
            Kernel::NeonDot => isa.neon_dotprod,
        }
    }

    pub(crate) fn best(isa: &Isa) -> Option<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.supported(isa))
    }

    pub(crate) fn name(self) -> &'static str {
        match self {
            Kernel::Avx512Vnni => "int8 (AVX512_VNNI)",
            Kernel::AvxVnni => "int8 (AVX-VNNI)",
            Kernel::Avx2 => "int8 (AVX2 maddubs)",
            Kernel::NeonDot => "int8 (NEON sdot)",
        }
    }

    /// Largest query level and the offset that makes it unsigned (0: the kernel multiplies i8·i8).
    fn query_levels(self) -> (f32, i32) {
        match self {
            Kernel::Avx2 => (63.0, 64),
            Kernel::NeonDot => (127.0, 0),
            _ => (127.0, 128),
        }
    }
}

/// Per-row scale and rounded levels in [-top, top].
fn quantise(row: &[f32], top: f32) -> (f32, [i32; super::DESCRIPTOR_DIM]) {
    let m = row.iter().fold(0.0f32, |a, v| if v.abs() > a { v.abs() } else { a });
    let scale = if m > 0.0 { m / top } else { 1.0 };
    let inv = 1.0 / scale;
    let lim = top as i32;
    let mut q = [0i32; super::DESCRIPTOR_DIM];
    for (o, v) in q.iter_mut().zip(row) {
        // Round half away from zero without libm's `round` (not inlined on baseline x86-64).
        let x = v * inv;
        *o = ((x + 0.5f32.copysign(x)) as i32).clamp(-lim, lim);
    }
    (scale, q)
}

/// Points as i8 quads [16 k-quads][p_pad], with per-point scale and Σb (for the offset).
#[derive(Debug, Clone, Default)]
pub(crate) struct PackedPoints {
    pub p_pad: usize,
    pub quads: Vec<u32>,
    pub scale: Vec<f32>,
    pub sum: Vec<f32>,
}

pub(crate) fn pack_points(rows: &[f32]) -> PackedPoints {
    let d = super::DESCRIPTOR_DIM;
    let p = rows.len() / d;
    let p_pad = p.div_ceil(GROUP) * GROUP;
    let mut out = PackedPoints { p_pad, quads: vec![0; KQUADS * p_pad], scale: vec![0.0; p_pad], sum: vec![0.0; p_pad] };
    for (j, r) in rows.chunks_exact(d).enumerate() {
        let (s, q) = quantise(r, 127.0);
        out.scale[j] = s;
        out.sum[j] = q.iter().sum::<i32>() as f32;
        for kq in 0..KQUADS {
            let b = |k: usize| (q[4 * kq + k] as i8 as u8) as u32;
            out.quads[kq * p_pad + j] = b(0) | (b(1) << 8) | (b(2) << 16) | (b(3) << 24);
        }
    }
    out
}

/// The packed query rows of one kernel: quads [rows_pad][16] (u8 when `offset` > 0, else i8),
/// scales, and the offset.
#[derive(Debug, Default)]
pub(crate) struct PackedQuery {
    pub quads: Vec<u32>,
    pub scales: Vec<f32>,
    pub offset: f32,
    pub n_pad: usize,
}

/// Query rows as quads of level + offset; rows padded to 4 with level 0, scale 0 (C = 0).
pub(crate) fn pack_query(kernel: Kernel, rows: &[f32], out: &mut PackedQuery) {
    let d = super::DESCRIPTOR_DIM;
    let (top, offset) = kernel.query_levels();
    let n = rows.len() / d;
    out.n_pad = n.div_ceil(QUAD) * QUAD;
    out.offset = offset as f32;
    let pad = (offset as u32) * 0x0101_0101;
    out.quads.clear();
    out.quads.resize(out.n_pad * KQUADS, pad);
    out.scales.clear();
    out.scales.resize(out.n_pad, 0.0);
    for (i, r) in rows.chunks_exact(d).enumerate() {
        let (s, q) = quantise(r, top);
        out.scales[i] = s;
        for kq in 0..KQUADS {
            // Masked: a negative level (offset 0) is its two's-complement byte.
            let a = |k: usize| ((q[4 * kq + k] + offset) as u32) & 0xFF;
            out.quads[i * KQUADS + kq] = a(0) | (a(1) << 8) | (a(2) << 16) | (a(3) << 24);
        }
    }
}

/// tile[r·p_pad + j] ≈ <q_r, p_j> for the packed query rows and all packed points.
pub(crate) fn correlate(kernel: Kernel, q: &PackedQuery, pts: &PackedPoints, tile: &mut [f32]) {
    // Internal invariants (not input-derived): shapes come from pack_query/pack_points.
    let n_pad = q.n_pad;
    assert!(n_pad.is_multiple_of(QUAD) && q.quads.len() >= n_pad * KQUADS && q.scales.len() >= n_pad);
    assert!(pts.p_pad.is_multiple_of(GROUP) && pts.quads.len() == KQUADS * pts.p_pad && pts.scale.len() == pts.p_pad && pts.sum.len() == pts.p_pad);
    assert!(tile.len() >= n_pad * pts.p_pad && kernel.supported(&super::simd::detected_isa()));
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the kernel's instructions are present (asserted); every offset stays inside the
    // slices by the shape assertions above.
    unsafe {
        match kernel {
            Kernel::Avx512Vnni => correlate_avx512(q, pts, tile),
            Kernel::AvxVnni => correlate_avxvnni(q, pts, tile),
            Kernel::Avx2 => correlate_avx2(q, pts, tile),
            Kernel::NeonDot => unreachable!("asserted supported"),
        }
    }
    #[cfg(target_arch = "aarch64")]
    // SAFETY: as above; `NeonDot` is the only kernel an aarch64 CPU supports.
    unsafe {
        correlate_neon_dot(q, pts, tile)
    }
}

/// Scalar reference of `correlate` (same quantised inputs, exact integer sums).
#[cfg(test)]
pub(crate) fn correlate_reference(q: &PackedQuery, pts: &PackedPoints, tile: &mut [f32]) {
    for r in 0..q.n_pad {
        for j in 0..pts.p_pad {
            let mut acc = 0i32;
            for kq in 0..KQUADS {
                let (a, b) = (q.quads[r * KQUADS + kq], pts.quads[kq * pts.p_pad + j]);
                for k in 0..4 {
                    let (ak, bk) = (((a >> (8 * k)) & 0xFF) as u8, ((b >> (8 * k)) & 0xFF) as u8 as i8 as i32);
                    acc += if q.offset > 0.0 { ak as i32 } else { ak as i8 as i32 } * bk;
                }
            }
            tile[r * pts.p_pad + j] = (acc as f32 - q.offset * pts.sum[j]) * pts.scale[j] * q.scales[r];
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
unsafe fn correlate_avx512(q: &PackedQuery, pts: &PackedPoints, tile: &mut [f32]) {
    use std::arch::x86_64::*;
    let (p_pad, n_pad) = (pts.p_pad, q.n_pad);
    let (bp, qp, tp) = (pts.quads.as_ptr(), q.quads.as_ptr(), tile.as_mut_ptr());
    let off = _mm512_set1_ps(q.offset);
    for j in (0..p_pad).step_by(GROUP) {
        let t: [__m512; 4] = std::array::from_fn(|v| unsafe { _mm512_loadu_ps(pts.scale.as_ptr().add(j + 16 * v)) });
        let corr: [__m512; 4] = std::array::from_fn(|v| unsafe { _mm512_mul_ps(off, _mm512_loadu_ps(pts.sum.as_ptr().add(j + 16 * v))) });
        for r in (0..n_pad).step_by(QUAD) {
            let mut acc = [[_mm512_setzero_si512(); 4]; QUAD];
            for kq in 0..KQUADS {
                let row = unsafe { bp.add(kq * p_pad + j) };
                let b: [__m512i; 4] = std::array::from_fn(|v| unsafe { _mm512_loadu_si512(row.add(16 * v) as *const __m512i) });
                for (qq, accq) in acc.iter_mut().enumerate() {
                    let a = _mm512_set1_epi32(unsafe { *qp.add((r + qq) * KQUADS + kq) } as i32);
                    for v in 0..4 {
                        accq[v] = _mm512_dpbusd_epi32(accq[v], a, b[v]);
                    }
                }
            }
            for (qq, accq) in acc.iter().enumerate() {
                let s = _mm512_set1_ps(unsafe { *q.scales.as_ptr().add(r + qq) });
                for v in 0..4 {
                    let x = _mm512_sub_ps(_mm512_cvtepi32_ps(accq[v]), corr[v]);
                    let x = _mm512_mul_ps(_mm512_mul_ps(x, t[v]), s);
                    unsafe { _mm512_storeu_ps(tp.add((r + qq) * p_pad + j + 16 * v), x) };
                }
            }
        }
    }
}

/// u8·i8 quads summed into i32 lanes on 256 bits: `vpdpbusd` where AVX-VNNI exists, else
/// `vpmaddubsw` (pairs to i16) then `vpmaddwd` by ones (to i32) and an add.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn dot_quads<const VNNI: bool>(acc: std::arch::x86_64::__m256i, a: std::arch::x86_64::__m256i, b: std::arch::x86_64::__m256i) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    if VNNI {
        _mm256_dpbusd_avx_epi32(acc, a, b)
    } else {
        _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_maddubs_epi16(a, b), _mm256_set1_epi16(1)))
    }
}

// Two wrappers, so that the AVX2 one is never compiled with AVX-VNNI enabled (LLVM could fuse
// maddubs + madd into `vpdpbusd` there).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avxvnni")]
unsafe fn correlate_avxvnni(q: &PackedQuery, pts: &PackedPoints, tile: &mut [f32]) {
    unsafe { correlate_ymm::<true>(q, pts, tile) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn correlate_avx2(q: &PackedQuery, pts: &PackedPoints, tile: &mut [f32]) {
    unsafe { correlate_ymm::<false>(q, pts, tile) }
}

/// 256-bit kernel: 4 query rows × 16 points (2 ymm) per micro-tile, 8 accumulators, so that the
/// accumulators, two point vectors and the broadcast fit AVX2's 16 registers.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn correlate_ymm<const VNNI: bool>(q: &PackedQuery, pts: &PackedPoints, tile: &mut [f32]) {
    use std::arch::x86_64::*;
    const W: usize = 16;
    let (p_pad, n_pad) = (pts.p_pad, q.n_pad);
    let (bp, qp, tp) = (pts.quads.as_ptr(), q.quads.as_ptr(), tile.as_mut_ptr());
    let off = _mm256_set1_ps(q.offset);
    for j in (0..p_pad).step_by(W) {
        let t: [__m256; 2] = std::array::from_fn(|v| unsafe { _mm256_loadu_ps(pts.scale.as_ptr().add(j + 8 * v)) });
        let corr: [__m256; 2] = std::array::from_fn(|v| unsafe { _mm256_mul_ps(off, _mm256_loadu_ps(pts.sum.as_ptr().add(j + 8 * v))) });
        for r in (0..n_pad).step_by(QUAD) {
            let mut acc = [[_mm256_setzero_si256(); 2]; QUAD];
            for kq in 0..KQUADS {
                let row = unsafe { bp.add(kq * p_pad + j) };
                let b: [__m256i; 2] = std::array::from_fn(|v| unsafe { _mm256_loadu_si256(row.add(8 * v) as *const __m256i) });
                for (qq, accq) in acc.iter_mut().enumerate() {
                    let a = _mm256_set1_epi32(unsafe { *qp.add((r + qq) * KQUADS + kq) } as i32);
                    for v in 0..2 {
                        accq[v] = unsafe { dot_quads::<VNNI>(accq[v], a, b[v]) };
                    }
                }
            }
            for (qq, accq) in acc.iter().enumerate() {
                let s = _mm256_set1_ps(unsafe { *q.scales.as_ptr().add(r + qq) });
                for v in 0..2 {
                    let x = _mm256_sub_ps(_mm256_cvtepi32_ps(accq[v]), corr[v]);
                    let x = _mm256_mul_ps(_mm256_mul_ps(x, t[v]), s);
                    unsafe { _mm256_storeu_ps(tp.add((r + qq) * p_pad + j + 8 * v), x) };
                }
            }
        }
    }
}

/// `acc += Σ_k a[4·LANE + k]·b[4·l + k]` per i32 lane l (`sdot` by element); the intrinsic is
/// not stable yet, the instruction is.
#[cfg(target_arch = "aarch64")]
#[inline(always)]
unsafe fn sdot_lane<const LANE: i32>(acc: &mut std::arch::aarch64::int32x4_t, b: std::arch::aarch64::int8x16_t, a: std::arch::aarch64::int8x16_t) {
    // SAFETY: register-only; the caller's target feature provides `sdot`.
    unsafe {
        std::arch::asm!("sdot {acc:v}.4s, {b:v}.16b, {a:v}.4b[{lane}]", acc = inout(vreg) *acc, b = in(vreg) b, a = in(vreg) a, lane = const LANE, options(pure, nomem, nostack, preserves_flags));
    }
}

/// aarch64 kernel: 4 query rows × 16 points (4 vectors of 4 lanes) per micro-tile: 16
/// accumulators, 4 point vectors and 4 query vectors (each row's four k-quads, picked by lane)
/// within NEON's 32 registers.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon,dotprod")]
unsafe fn correlate_neon_dot(q: &PackedQuery, pts: &PackedPoints, tile: &mut [f32]) {
    use std::arch::aarch64::*;
    const W: usize = 16;
    let (p_pad, n_pad) = (pts.p_pad, q.n_pad);
    let (bp, qp, tp) = (pts.quads.as_ptr(), q.quads.as_ptr(), tile.as_mut_ptr());
    // A signed query has no offset, so no per-point correction.
    debug_assert_eq!(q.offset, 0.0);
    for j in (0..p_pad).step_by(W) {
        // SAFETY (this block): every offset is inside the slices by `correlate`'s shape checks.
        unsafe {
            let t: [float32x4_t; 4] = std::array::from_fn(|v| vld1q_f32(pts.scale.as_ptr().add(j + 4 * v)));
            for r in (0..n_pad).step_by(QUAD) {
                let mut acc = [[vdupq_n_s32(0); 4]; QUAD];
                for kq0 in (0..KQUADS).step_by(4) {
                    let a: [int8x16_t; QUAD] = std::array::from_fn(|qq| vld1q_s8(qp.add((r + qq) * KQUADS + kq0) as *const i8));
                    let b = |kq: usize| -> [int8x16_t; 4] { std::array::from_fn(|v| vld1q_s8(bp.add(kq * p_pad + j + 4 * v) as *const i8)) };
                    macro_rules! step {
                        ($lane:literal) => {{
                            let b = b(kq0 + $lane);
                            for (qq, accq) in acc.iter_mut().enumerate() {
                                for v in 0..4 {
                                    sdot_lane::<$lane>(&mut accq[v], b[v], a[qq]);
                                }
                            }
                        }};
                    }
                    step!(0);
                    step!(1);
                    step!(2);
                    step!(3);
                }
                for (qq, accq) in acc.iter().enumerate() {
                    let s = vdupq_n_f32(*q.scales.as_ptr().add(r + qq));
                    for v in 0..4 {
                        let x = vcvtq_f32_s32(accq[v]);
                        vst1q_f32(tp.add((r + qq) * p_pad + j + 4 * v), vmulq_f32(vmulq_f32(x, t[v]), s));
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::DESCRIPTOR_DIM;

    fn rows(n: usize, seed: u64) -> Vec<f32> {
        // Deterministic unit-ish rows with a spread of magnitudes (xorshift).
        let mut x = seed | 1;
        let mut v: Vec<f32> = (0..n * DESCRIPTOR_DIM)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x % 20_001) as f32 / 10_000.0 - 1.0
            })
            .collect();
        for r in v.chunks_exact_mut(DESCRIPTOR_DIM) {
            let s = r.iter().map(|a| a * a).sum::<f32>().sqrt();
            r.iter_mut().for_each(|a| *a /= s);
        }
        v
    }

    /// Every int8 kernel this CPU can run gives exactly the integer sums of the scalar reference
    /// (same quantised inputs), and within the quantisation error of the f32 cosines.
    #[test]
    fn kernels_match_reference() {
        let isa = crate::matching::simd::detected_isa();
        let (q, p) = (rows(10, 3), rows(70, 11));
        let pts = pack_points(&p);
        let mut ran = 0;
        for k in Kernel::ALL.into_iter().filter(|k| k.supported(&isa)) {
            let mut pq = PackedQuery::default();
            pack_query(k, &q, &mut pq);
            let mut got = vec![f32::NAN; pq.n_pad * pts.p_pad];
            let mut want = got.clone();
            correlate(k, &pq, &pts, &mut got);
            correlate_reference(&pq, &pts, &mut want);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-5, "{}: {g} vs {w}", k.name());
            }
            for i in 0..10 {
                for j in 0..70 {
                    let exact: f32 = (0..DESCRIPTOR_DIM).map(|d| q[i * DESCRIPTOR_DIM + d] * p[j * DESCRIPTOR_DIM + d]).sum();
                    let tol = if k == Kernel::Avx2 { 0.02 } else { 0.01 };
                    assert!((got[i * pts.p_pad + j] - exact).abs() < tol, "{}: {} vs {exact}", k.name(), got[i * pts.p_pad + j]);
                }
            }
            ran += 1;
        }
        eprintln!("int8 kernels checked on this CPU: {ran}");
    }

    /// Extreme levels are exact on every kernel: the AVX2 kernel's 7-bit query never saturates
    /// `vpmaddubsw` (every level at the top, same signs), and a signed query's negative levels
    /// survive packing (all at the bottom).
    #[test]
    fn extreme_levels_are_exact() {
        let isa = crate::matching::simd::detected_isa();
        let p = vec![1.0f32; DESCRIPTOR_DIM];
        let pts = pack_points(&p);
        for k in Kernel::ALL.into_iter().filter(|k| k.supported(&isa)) {
            for sign in [1.0f32, -1.0] {
                let q = vec![sign; DESCRIPTOR_DIM];
                let mut pq = PackedQuery::default();
                pack_query(k, &q, &mut pq);
                let (mut got, mut want) = (vec![0.0; pq.n_pad * pts.p_pad], vec![0.0; pq.n_pad * pts.p_pad]);
                correlate(k, &pq, &pts, &mut got);
                correlate_reference(&pq, &pts, &mut want);
                assert!((got[0] - 64.0 * sign).abs() < 1e-3 && (got[0] - want[0]).abs() < 1e-4, "{}: {} vs {}", k.name(), got[0], want[0]);
            }
        }
    }
}
