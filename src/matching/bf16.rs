//! AVX-512 BF16 correlation kernel: C = Q·Pᵀ with `vdpbf16ps` (two bf16 products per f32 lane),
//! twice the multiply throughput of f32 FMA. Rounding descriptors to bf16 (8-bit mantissa) moves a
//! cosine by ~2e-4 (unit 64-D vectors), i.e. C by ~2e-3 at τ = 0.1: negligible next to the
//! dual-softmax's spread, and the map already stores f16. Used when the CPU has AVX512_BF16;
//! otherwise faer's f32 product runs.

/// Points per micro-kernel column group (4 vectors of 16 lanes).
pub(crate) const GROUP: usize = 64;
/// Query rows per micro-kernel.
pub(crate) const QUAD: usize = 4;
const KPAIRS: usize = super::DESCRIPTOR_DIM / 2;

pub(crate) fn available() -> bool {
    super::simd::isa().avx512_bf16
}

/// Round-to-nearest-even f32 → bf16 bits (inputs are finite).
#[inline]
fn bf16_bits(x: f32) -> u32 {
    let b = x.to_bits();
    (b.wrapping_add(0x7FFF + ((b >> 16) & 1))) >> 16
}

#[inline]
fn pair(a: f32, b: f32) -> u32 {
    bf16_bits(a) | (bf16_bits(b) << 16)
}

/// Points as bf16 pairs, [32 k-pairs][p_pad], p_pad a multiple of 64 (zero padding).
#[derive(Debug, Clone, Default)]
pub(crate) struct PackedPoints {
    pub p_pad: usize,
    pub pairs: Vec<u32>,
}

pub(crate) fn pack_points(rows: &[f32]) -> PackedPoints {
    let d = super::DESCRIPTOR_DIM;
    let p = rows.len() / d;
    let p_pad = p.div_ceil(GROUP) * GROUP;
    let mut pairs = vec![0u32; KPAIRS * p_pad];
    for (j, r) in rows.chunks_exact(d).enumerate() {
        for kp in 0..KPAIRS {
            pairs[kp * p_pad + j] = pair(r[2 * kp], r[2 * kp + 1]);
        }
    }
    PackedPoints { p_pad, pairs }
}

/// Query rows as bf16 pairs [rows_pad][32], rows padded with zeros to a multiple of 4.
pub(crate) fn pack_query(rows: &[f32], out: &mut Vec<u32>) -> usize {
    let d = super::DESCRIPTOR_DIM;
    let n = rows.len() / d;
    let n_pad = n.div_ceil(QUAD) * QUAD;
    out.clear();
    out.resize(n_pad * KPAIRS, 0);
    for (i, r) in rows.chunks_exact(d).enumerate() {
        for kp in 0..KPAIRS {
            out[i * KPAIRS + kp] = pair(r[2 * kp], r[2 * kp + 1]);
        }
    }
    n_pad
}

/// tile[r·p_pad + j] = <q_r, p_j> for the packed query rows (n_pad rows) and all packed points.
pub(crate) fn correlate(q: &[u32], n_pad: usize, pts: &PackedPoints, tile: &mut [f32]) {
    // Internal invariants (not input-derived): shapes come from pack_query/pack_points.
    assert!(n_pad.is_multiple_of(QUAD) && q.len() >= n_pad * KPAIRS);
    assert!(pts.p_pad.is_multiple_of(GROUP) && pts.pairs.len() == KPAIRS * pts.p_pad && tile.len() >= n_pad * pts.p_pad);
    assert!(super::simd::detected_isa().avx512_bf16);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX512F/BF16 present (asserted); every pointer offset stays inside the slices by the
    // shape assertions above.
    unsafe {
        correlate_avx512(q, n_pad, pts, tile)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn correlate_avx512(q: &[u32], n_pad: usize, pts: &PackedPoints, tile: &mut [f32]) {
    use std::arch::x86_64::*;
    let p_pad = pts.p_pad;
    let bp = pts.pairs.as_ptr();
    let qp = q.as_ptr();
    let tp = tile.as_mut_ptr();
    // Column groups outer (a group's 8 KiB of points stays in L1 across all query quads).
    for j in (0..p_pad).step_by(GROUP) {
        for r in (0..n_pad).step_by(QUAD) {
            let mut acc = [[_mm512_setzero_ps(); 4]; QUAD];
            for kp in 0..KPAIRS {
                let row = unsafe { bp.add(kp * p_pad + j) };
                let b: [__m512bh; 4] = std::array::from_fn(|v| unsafe {
                    std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(row.add(16 * v) as *const __m512i))
                });
                for (qq, accq) in acc.iter_mut().enumerate() {
                    let a = unsafe { *qp.add((r + qq) * KPAIRS + kp) };
                    let a = unsafe { std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(a as i32)) };
                    for v in 0..4 {
                        accq[v] = _mm512_dpbf16_ps(accq[v], a, b[v]);
                    }
                }
            }
            for (qq, accq) in acc.iter().enumerate() {
                for (v, &x) in accq.iter().enumerate() {
                    unsafe { _mm512_storeu_ps(tp.add((r + qq) * p_pad + j + 16 * v), x) };
                }
            }
        }
    }
}
