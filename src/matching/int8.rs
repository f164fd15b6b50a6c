//! AVX-512 VNNI int8 correlation kernel: `vpdpbusd` does four u8·i8 products per i32 lane, four
//! times the multiplies of an f32 FMA. Each descriptor is quantised with its own scale
//! (max |component| ↦ 127), so a unit 64-D cosine moves by ~1e-3, i.e. C by ~0.01 at τ = 0.1.
//! The query side is offset to u8 (a + 128); the offset is removed with a per-point correction.

/// Points per micro-kernel column group (4 vectors of 16 lanes).
pub(crate) const GROUP: usize = 64;
/// Query rows per micro-kernel.
pub(crate) const QUAD: usize = 4;
const KQUADS: usize = super::DESCRIPTOR_DIM / 4;

pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Per-row scale and rounded levels in [-127, 127].
fn quantise(row: &[f32]) -> (f32, [i32; super::DESCRIPTOR_DIM]) {
    let m = row.iter().fold(0.0f32, |a, v| if v.abs() > a { v.abs() } else { a });
    let scale = if m > 0.0 { m / 127.0 } else { 1.0 };
    let inv = 1.0 / scale;
    let mut q = [0i32; super::DESCRIPTOR_DIM];
    for (o, v) in q.iter_mut().zip(row) {
        // Round half away from zero without libm's `round` (not inlined on baseline x86-64).
        let x = v * inv;
        *o = ((x + 0.5f32.copysign(x)) as i32).clamp(-127, 127);
    }
    (scale, q)
}

/// Points as i8 quads [16 k-quads][p_pad], with per-point scale and offset correction 128·Σb.
#[derive(Debug, Clone, Default)]
pub(crate) struct PackedPoints {
    pub p_pad: usize,
    pub quads: Vec<u32>,
    pub scale: Vec<f32>,
    pub correction: Vec<f32>,
}

pub(crate) fn pack_points(rows: &[f32]) -> PackedPoints {
    let d = super::DESCRIPTOR_DIM;
    let p = rows.len() / d;
    let p_pad = p.div_ceil(GROUP) * GROUP;
    let mut out = PackedPoints { p_pad, quads: vec![0; KQUADS * p_pad], scale: vec![0.0; p_pad], correction: vec![0.0; p_pad] };
    for (j, r) in rows.chunks_exact(d).enumerate() {
        let (s, q) = quantise(r);
        out.scale[j] = s;
        out.correction[j] = 128.0 * q.iter().sum::<i32>() as f32;
        for kq in 0..KQUADS {
            let b = |k: usize| (q[4 * kq + k] as i8 as u8) as u32;
            out.quads[kq * p_pad + j] = b(0) | (b(1) << 8) | (b(2) << 16) | (b(3) << 24);
        }
    }
    out
}

/// Query rows as u8 quads (level + 128) [rows_pad][16] and their scales; rows padded to 4.
pub(crate) fn pack_query(rows: &[f32], quads: &mut Vec<u32>, scales: &mut Vec<f32>) -> usize {
    let d = super::DESCRIPTOR_DIM;
    let n = rows.len() / d;
    let n_pad = n.div_ceil(QUAD) * QUAD;
    quads.clear();
    // Padding rows: level 0 (u8 128), scale 0 → C = 0.
    quads.resize(n_pad * KQUADS, 0x8080_8080);
    scales.clear();
    scales.resize(n_pad, 0.0);
    for (i, r) in rows.chunks_exact(d).enumerate() {
        let (s, q) = quantise(r);
        scales[i] = s;
        for kq in 0..KQUADS {
            let a = |k: usize| (q[4 * kq + k] + 128) as u32;
            quads[i * KQUADS + kq] = a(0) | (a(1) << 8) | (a(2) << 16) | (a(3) << 24);
        }
    }
    n_pad
}

/// tile[r·p_pad + j] ≈ <q_r, p_j> for the packed query rows (n_pad rows) and all packed points.
pub(crate) fn correlate(q: &[u32], q_scale: &[f32], n_pad: usize, pts: &PackedPoints, tile: &mut [f32]) {
    // Internal invariants (not input-derived): shapes come from pack_query/pack_points.
    assert!(n_pad.is_multiple_of(QUAD) && q.len() >= n_pad * KQUADS && q_scale.len() >= n_pad);
    assert!(pts.p_pad.is_multiple_of(GROUP) && pts.quads.len() == KQUADS * pts.p_pad && pts.scale.len() == pts.p_pad && pts.correction.len() == pts.p_pad);
    assert!(tile.len() >= n_pad * pts.p_pad && available());
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX512F/VNNI present (asserted); every offset stays inside the slices by the
    // shape assertions above.
    unsafe {
        correlate_avx512(q, q_scale, n_pad, pts, tile)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
unsafe fn correlate_avx512(q: &[u32], q_scale: &[f32], n_pad: usize, pts: &PackedPoints, tile: &mut [f32]) {
    use std::arch::x86_64::*;
    let p_pad = pts.p_pad;
    let (bp, qp, tp) = (pts.quads.as_ptr(), q.as_ptr(), tile.as_mut_ptr());
    for j in (0..p_pad).step_by(GROUP) {
        let t: [__m512; 4] = std::array::from_fn(|v| unsafe { _mm512_loadu_ps(pts.scale.as_ptr().add(j + 16 * v)) });
        let corr: [__m512; 4] = std::array::from_fn(|v| unsafe { _mm512_loadu_ps(pts.correction.as_ptr().add(j + 16 * v)) });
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
                let s = _mm512_set1_ps(unsafe { *q_scale.as_ptr().add(r + qq) });
                for v in 0..4 {
                    let x = _mm512_sub_ps(_mm512_cvtepi32_ps(accq[v]), corr[v]);
                    let x = _mm512_mul_ps(_mm512_mul_ps(x, t[v]), s);
                    unsafe { _mm512_storeu_ps(tp.add((r + qq) * p_pad + j + 16 * v), x) };
                }
            }
        }
    }
}
