//! f32 correlation kernels for CPUs without AVX-512, so that the f32 product honours the SIMD
//! cap (faer's matrix product picks AVX-512 by itself where the CPU has it, and is used there).
//! Points are packed [64][p_pad]; a micro-tile is 4 query rows × 16 points: 8 accumulators, two
//! point vectors and a broadcast fit AVX2's 16 registers, and each step is 8 FMAs to 6 loads.

use super::simd::Isa;
use super::DESCRIPTOR_DIM;

/// Points per micro-tile column group.
pub(crate) const GROUP: usize = 16;
/// Query rows per micro-tile.
pub(crate) const QUAD: usize = 4;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kernel {
    Avx2,
    /// The portable body as the compiler vectorises it for the target's baseline.
    Portable,
}

impl Kernel {
    pub(crate) fn best(isa: &Isa) -> Kernel {
        if isa.avx2_fma {
            Kernel::Avx2
        } else {
            Kernel::Portable
        }
    }

    pub(crate) fn name(self) -> &'static str {
        match self {
            Kernel::Avx2 => "f32 (AVX2+FMA)",
            Kernel::Portable => "f32 (portable)",
        }
    }
}

#[derive(Debug, Clone, Default)]
pub(crate) struct PackedPoints {
    pub p_pad: usize,
    pub data: Vec<f32>,
}

pub(crate) fn pack_points(rows: &[f32]) -> PackedPoints {
    let p = rows.len() / DESCRIPTOR_DIM;
    let p_pad = p.div_ceil(GROUP) * GROUP;
    let mut data = vec![0.0f32; DESCRIPTOR_DIM * p_pad];
    for (j, r) in rows.chunks_exact(DESCRIPTOR_DIM).enumerate() {
        for (k, &v) in r.iter().enumerate() {
            data[k * p_pad + j] = v;
        }
    }
    PackedPoints { p_pad, data }
}

/// tile[r·p_pad + j] = <q_r, p_j>; `q` holds whole rows of 64, padded here to a multiple of 4.
pub(crate) fn correlate(kernel: Kernel, q_rows: &[f32], padded: &mut Vec<f32>, pts: &PackedPoints, tile: &mut [f32]) {
    let n = q_rows.len() / DESCRIPTOR_DIM;
    let n_pad = n.div_ceil(QUAD) * QUAD;
    let q = if n_pad == n {
        q_rows
    } else {
        padded.clear();
        padded.extend_from_slice(q_rows);
        padded.resize(n_pad * DESCRIPTOR_DIM, 0.0);
        padded.as_slice()
    };
    // Internal invariants (not input-derived): shapes come from pack_points and the tile.
    assert!(pts.p_pad.is_multiple_of(GROUP) && pts.data.len() == DESCRIPTOR_DIM * pts.p_pad && tile.len() >= n_pad * pts.p_pad);
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => {
            assert!(super::simd::detected_isa().avx2_fma);
            // SAFETY: AVX2 and FMA are present (asserted); offsets stay inside the slices by the
            // shape assertions above.
            unsafe { correlate_avx2(q, n_pad, pts, tile) }
        }
        _ => correlate_portable(q, n_pad, pts, tile),
    }
}

/// The micro-tile loop in plain Rust: 16 independent lanes that LLVM turns into vectors.
fn correlate_portable(q: &[f32], n_pad: usize, pts: &PackedPoints, tile: &mut [f32]) {
    let p_pad = pts.p_pad;
    for j in (0..p_pad).step_by(GROUP) {
        for r in (0..n_pad).step_by(QUAD) {
            let mut acc = [[0.0f32; GROUP]; QUAD];
            for k in 0..DESCRIPTOR_DIM {
                let b = &pts.data[k * p_pad + j..k * p_pad + j + GROUP];
                for (qq, accq) in acc.iter_mut().enumerate() {
                    let a = q[(r + qq) * DESCRIPTOR_DIM + k];
                    for l in 0..GROUP {
                        accq[l] += a * b[l];
                    }
                }
            }
            for (qq, accq) in acc.iter().enumerate() {
                tile[(r + qq) * p_pad + j..(r + qq) * p_pad + j + GROUP].copy_from_slice(accq);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn correlate_avx2(q: &[f32], n_pad: usize, pts: &PackedPoints, tile: &mut [f32]) {
    use std::arch::x86_64::*;
    let p_pad = pts.p_pad;
    let (bp, qp, tp) = (pts.data.as_ptr(), q.as_ptr(), tile.as_mut_ptr());
    for j in (0..p_pad).step_by(GROUP) {
        for r in (0..n_pad).step_by(QUAD) {
            let mut acc = [[_mm256_setzero_ps(); 2]; QUAD];
            for k in 0..DESCRIPTOR_DIM {
                let row = unsafe { bp.add(k * p_pad + j) };
                let b: [__m256; 2] = std::array::from_fn(|v| unsafe { _mm256_loadu_ps(row.add(8 * v)) });
                for (qq, accq) in acc.iter_mut().enumerate() {
                    let a = _mm256_set1_ps(unsafe { *qp.add((r + qq) * DESCRIPTOR_DIM + k) });
                    for v in 0..2 {
                        accq[v] = _mm256_fmadd_ps(a, b[v], accq[v]);
                    }
                }
            }
            for (qq, accq) in acc.iter().enumerate() {
                for (v, x) in accq.iter().enumerate() {
                    unsafe { _mm256_storeu_ps(tp.add((r + qq) * p_pad + j + 8 * v), *x) };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_match_scalar_dot() {
        let (n, p) = (7, 37);
        let q: Vec<f32> = (0..n * DESCRIPTOR_DIM).map(|i| ((i * 7919) % 201) as f32 / 100.0 - 1.0).collect();
        let pr: Vec<f32> = (0..p * DESCRIPTOR_DIM).map(|i| ((i * 104_729) % 199) as f32 / 100.0 - 1.0).collect();
        let pts = pack_points(&pr);
        let mut kernels = vec![Kernel::Portable];
        if super::super::simd::detected_isa().avx2_fma {
            kernels.push(Kernel::Avx2);
        }
        for k in kernels {
            let mut tile = vec![f32::NAN; 8 * pts.p_pad];
            correlate(k, &q, &mut Vec::new(), &pts, &mut tile);
            for i in 0..n {
                for j in 0..p {
                    let want: f32 = (0..DESCRIPTOR_DIM).map(|d| q[i * DESCRIPTOR_DIM + d] * pr[j * DESCRIPTOR_DIM + d]).sum();
                    let got = tile[i * pts.p_pad + j];
                    assert!((got - want).abs() <= 1e-4 * want.abs().max(1.0), "{}: {got} vs {want}", k.name());
                }
            }
        }
    }
}
