//! Global descriptors: VLAD (Jégou et al. 2010) over XFeat's dense descriptors, with a k-means
//! codebook trained on the map's own reference descriptors.
//!
//! No learned global descriptor with usable weights is reachable, so retrieval ranks references
//! by VLAD built from what the map has. Normalisation follows Arandjelović & Zisserman (2013):
//! signed square root (power), then per-cluster L2 (intra), then global L2. The same
//! [`encode`] must be used for the reference images (at build time) and the query (at run time).

use rand::{Rng, SeedableRng};

pub const DIM: usize = 64;

/// Row-major `a (n×64) · b (k×64)ᵀ`, n×k, through faer's matrix product.
fn dots(a: &[f32], b: &[f32]) -> faer::Mat<f32> {
    let (n, k) = (a.len() / DIM, b.len() / DIM);
    let am = faer::MatRef::from_row_major_slice(a, n, DIM);
    let bm = faer::MatRef::from_row_major_slice(b, k, DIM);
    am * bm.transpose()
}

/// Index of the nearest centroid (squared L2) of every descriptor. ‖x−c‖² = ‖x‖² + ‖c‖² − 2x·c,
/// and ‖x‖² does not change the argmin.
pub fn assign(centroids: &[f32], descs: &[f32]) -> Vec<usize> {
    let k = centroids.len() / DIM;
    let norms: Vec<f32> = centroids.chunks_exact(DIM).map(|c| c.iter().map(|v| v * v).sum()).collect();
    let d = dots(descs, centroids);
    (0..descs.len() / DIM)
        .map(|i| {
            let mut best = (f32::INFINITY, 0);
            for j in 0..k {
                let cost = norms[j] - 2.0 * d[(i, j)];
                if cost < best.0 {
                    best = (cost, j);
                }
            }
            best.1
        })
        .collect()
}

/// Lloyd's k-means with k-means++ seeding (seeded, deterministic). `data` is n×64, n ≥ k.
/// Empty clusters are re-seeded from the point farthest from its centroid.
pub fn kmeans(data: &[f32], k: usize, iterations: usize, seed: u64) -> Vec<f32> {
    let n = data.len() / DIM;
    assert!(k >= 1 && n >= k, "kmeans needs at least k samples (caller checks)");
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let row = |i: usize| &data[i * DIM..(i + 1) * DIM];
    let d2 = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>();
    // k-means++ seeding.
    let mut cents = Vec::with_capacity(k * DIM);
    cents.extend_from_slice(row(rng.random_range(0..n)));
    let mut best_d: Vec<f32> = (0..n).map(|i| d2(row(i), &cents[..DIM])).collect();
    for _ in 1..k {
        let total: f64 = best_d.iter().map(|&v| v as f64).sum();
        let mut target = rng.random_range(0.0..total.max(f64::MIN_POSITIVE));
        let mut pick = n - 1;
        for (i, &v) in best_d.iter().enumerate() {
            target -= v as f64;
            if target <= 0.0 {
                pick = i;
                break;
            }
        }
        let c = row(pick).to_vec();
        for (i, b) in best_d.iter_mut().enumerate() {
            *b = b.min(d2(row(i), &c));
        }
        cents.extend_from_slice(&c);
    }
    for _ in 0..iterations {
        let a = assign(&cents, data);
        let mut sums = vec![0f64; k * DIM];
        let mut counts = vec![0usize; k];
        for (i, &c) in a.iter().enumerate() {
            counts[c] += 1;
            for (s, &v) in sums[c * DIM..(c + 1) * DIM].iter_mut().zip(row(i)) {
                *s += v as f64;
            }
        }
        let mut moved = false;
        for c in 0..k {
            if counts[c] == 0 {
                // Re-seed at the worst-fitted sample.
                let far = (0..n).max_by(|&i, &j| d2(row(i), &cents[a[i] * DIM..(a[i] + 1) * DIM]).total_cmp(&d2(row(j), &cents[a[j] * DIM..(a[j] + 1) * DIM]))).unwrap_or(0);
                cents[c * DIM..(c + 1) * DIM].copy_from_slice(row(far));
                moved = true;
                continue;
            }
            for j in 0..DIM {
                let v = (sums[c * DIM + j] / counts[c] as f64) as f32;
                moved |= v != cents[c * DIM + j];
                cents[c * DIM + j] = v;
            }
        }
        if !moved {
            break;
        }
    }
    cents
}

fn l2_normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 1e-12 && n.is_finite() {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// VLAD of one image's descriptors (n×64) against `centroids` (k×64): residual sums per cluster,
/// signed square root, per-cluster L2, global L2. An image with no descriptors gives zeros.
pub fn encode(centroids: &[f32], descs: &[f32]) -> Vec<f32> {
    let k = centroids.len() / DIM;
    let mut v = vec![0f32; k * DIM];
    for (x, c) in descs.chunks_exact(DIM).zip(assign(centroids, descs)) {
        let (acc, cent) = (&mut v[c * DIM..(c + 1) * DIM], &centroids[c * DIM..(c + 1) * DIM]);
        for j in 0..DIM {
            acc[j] += x[j] - cent[j];
        }
    }
    v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
    v.chunks_exact_mut(DIM).for_each(l2_normalise);
    l2_normalise(&mut v);
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs(seed: u64, per: usize) -> (Vec<f32>, Vec<usize>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let mut data = Vec::new();
        let mut label = Vec::new();
        for c in 0..4 {
            for _ in 0..per {
                for j in 0..DIM {
                    let centre = if j == c * 3 { 5.0 } else { 0.0 };
                    data.push(centre + rng.random_range(-0.3..0.3));
                }
                label.push(c);
            }
        }
        (data, label)
    }

    #[test]
    fn kmeans_separates_blobs() {
        let (data, label) = blobs(1, 50);
        let c = kmeans(&data, 4, 20, 3);
        let a = assign(&c, &data);
        // Same blob ⇒ same cluster, different blob ⇒ different cluster.
        for i in 0..data.len() / DIM {
            for j in 0..data.len() / DIM {
                assert_eq!(label[i] == label[j], a[i] == a[j]);
            }
        }
    }

    #[test]
    fn vlad_is_normalised_and_discriminative() {
        // Encode data the codebook was not trained on (on the training set itself the residuals
        // of each cluster sum to zero by construction).
        let c = kmeans(&blobs(1, 50).0, 4, 20, 3);
        let (data, _) = blobs(2, 50);
        let v1 = encode(&c, &data[..100 * DIM]); // blobs 0, 1
        let v2 = encode(&c, &data[..100 * DIM].iter().rev().copied().collect::<Vec<_>>().chunks(DIM).flat_map(|r| r.iter().rev().copied()).collect::<Vec<_>>());
        let v3 = encode(&c, &data[100 * DIM..]); // blobs 2, 3
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        assert!((dot(&v1, &v1) - 1.0).abs() < 1e-5);
        assert!((dot(&v1, &v2) - 1.0).abs() < 1e-4, "order-invariant");
        assert!(dot(&v1, &v3).abs() < 0.2, "disjoint content is dissimilar: {}", dot(&v1, &v3));
        assert!(encode(&c, &[]).iter().all(|&x| x == 0.0));
    }
}
