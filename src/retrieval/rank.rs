//! Ranking the gated references by global-descriptor similarity, and the sub-map they observe.

use half::f16;

/// Cosine similarity of L2-normalised global descriptors (a dot product); the map stores f16.
fn cosine(a: &[f32], b: &[f16]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y.to_f32()).sum()
}

/// The `top_k` candidates most similar to `query`, best first, with their similarity.
/// `global(i)` returns reference `i`'s descriptor. Ties keep the lower index first.
pub fn rank_top_k<'a>(
    query: &[f32],
    candidates: &[usize],
    global: impl Fn(usize) -> &'a [f16],
    top_k: usize,
) -> Vec<(usize, f32)> {
    let mut scored: Vec<(usize, f32)> = candidates.iter().map(|&i| (i, cosine(query, global(i)))).collect();
    scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    scored.truncate(top_k);
    scored
}

/// The union of the points seen by `chosen` references that pass `keep`, capped at
/// `max_points`, and how many `keep` refused. When capped, points seen by more of the chosen
/// references win: they are the best-supported, and the likeliest to be visible from the query
/// too. Returned ids are sorted.
pub fn sub_map<'a>(
    chosen: &[usize],
    points_of: impl Fn(usize) -> &'a [u32],
    keep: impl Fn(u32) -> bool,
    max_points: usize,
) -> (Vec<u32>, usize) {
    let mut ids: Vec<u32> = chosen.iter().flat_map(|&i| points_of(i).iter().copied()).collect();
    ids.sort_unstable();
    // Run-length encode: (point id, how many chosen references observe it).
    let mut counted: Vec<(u32, u32)> = Vec::with_capacity(ids.len());
    for id in ids {
        match counted.last_mut() {
            Some((last, n)) if *last == id => *n += 1,
            _ => counted.push((id, 1)),
        }
    }
    let before = counted.len();
    counted.retain(|&(id, _)| keep(id));
    let refused = before - counted.len();
    if counted.len() > max_points {
        counted.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        counted.truncate(max_points);
        counted.sort_unstable();
    }
    (counted.into_iter().map(|(id, _)| id).collect(), refused)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranks_by_cosine() {
        let g: Vec<Vec<f16>> =
            [[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]].iter().map(|v| v.iter().map(|&x| f16::from_f32(x)).collect()).collect();
        let r = rank_top_k(&[0.0, 1.0], &[0, 1, 2], |i| g[i].as_slice(), 2);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), vec![2, 1]);
    }

    #[test]
    fn sub_map_union_and_cap() {
        let obs: [Vec<u32>; 3] = [vec![1, 2, 3], vec![3, 4], vec![3, 4, 5]];
        let all = |_| true;
        assert_eq!(sub_map(&[0, 1, 2], |i| obs[i].as_slice(), all, 100), (vec![1, 2, 3, 4, 5], 0));
        // Capped at 2: point 3 (seen 3 times) and point 4 (twice) survive.
        assert_eq!(sub_map(&[0, 1, 2], |i| obs[i].as_slice(), all, 2).0, vec![3, 4]);
        assert!(sub_map(&[], |i| obs[i].as_slice(), all, 2).0.is_empty());
        // Refused points are counted once and leave room under the cap for the others.
        assert_eq!(sub_map(&[0, 1, 2], |i| obs[i].as_slice(), |id| id != 3, 2), (vec![1, 4], 1));
    }
}
