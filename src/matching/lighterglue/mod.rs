//! The attention matcher: XFeat keypoints of the query against the stored keypoints of each
//! retrieved reference, matched pair by pair with LighterGlue, then lifted to 2D-3D through the
//! references' point ids. A query keypoint matched in several references keeps its best match.

pub mod model;
pub mod queue;

pub use model::{default_model_path, GlueMatch, KeypointSet, LighterGlue, MODEL_REL_PATH};
pub use queue::{GlueJob, GlueOutcome, GlueQueue};

use crate::features::Keypoint;
use crate::map::bundle::{ImageKeypoints, NO_POINT};

/// LighterGlue settings (README, "Night": chosen on the development benchmark's calibration half).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct LighterGlueConfig {
    /// The best-ranked retrieved references matched (one network run each).
    pub references: usize,
    /// Strongest query keypoints given to the network.
    pub query_keypoints: usize,
    /// Reference keypoints per pair: the triangulated ones first, strongest first.
    pub reference_keypoints: usize,
    /// Lowest match score kept (XFeat's LighterGlue default 0.1).
    pub min_score: f32,
    /// Match the query against all references in one run, side by side on one canvas, instead
    /// of one run per reference (the query's self-attention is then computed once).
    pub joint: bool,
}

impl Default for LighterGlueConfig {
    fn default() -> Self {
        Self { references: 3, query_keypoints: 2048, reference_keypoints: 2048, min_score: 0.1, joint: false }
    }
}

/// The query's keypoints as the network's input (they come strongest first from `detect`).
pub fn query_set(kps: &[Keypoint], width: u32, height: u32, cap: usize) -> KeypointSet {
    let kps = &kps[..kps.len().min(cap)];
    KeypointSet::from_pixels(kps.iter().map(|k| [k.xy[0] as f32, k.xy[1] as f32]), kps.iter().flat_map(|k| k.descriptor).collect(), width, height)
}

/// A reference's keypoints as the network's input, with the 3D point of each (or `NO_POINT`).
/// At most `cap`: the triangulated keypoints first, since only they can become 2D-3D matches,
/// then the strongest of the rest, which still give the attention its context.
pub fn reference_set(kps: &ImageKeypoints, width: u32, height: u32, cap: usize) -> (KeypointSet, Vec<u32>) {
    let mut order: Vec<usize> = (0..kps.len()).collect();
    order.sort_by(|&i, &j| (kps.points[i] == NO_POINT).cmp(&(kps.points[j] == NO_POINT)).then(kps.scores[j].total_cmp(&kps.scores[i])).then(i.cmp(&j)));
    order.truncate(cap);
    let set = KeypointSet::from_pixels(order.iter().map(|&i| kps.xy[i]), order.iter().flat_map(|&i| kps.descriptor(i).iter().map(|h| h.to_f32())).collect(), width, height);
    (set, order.iter().map(|&i| kps.points[i]).collect())
}

/// A query keypoint matched to a 3D point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lifted {
    pub query: u32,
    pub point: u32,
    pub score: f32,
}

/// 2D-3D matches from the per-reference 2D-2D matches (`matches[r]` against the reference whose
/// keypoints observe `points[r]`): matches to untriangulated keypoints are dropped, and each
/// query keypoint keeps its best-scoring match over all references. Sorted by query keypoint.
pub fn lift(points: &[Vec<u32>], matches: &[Vec<GlueMatch>]) -> Vec<Lifted> {
    let mut best: std::collections::BTreeMap<u32, Lifted> = std::collections::BTreeMap::new();
    for (pts, ms) in points.iter().zip(matches) {
        for m in ms {
            let Some(&point) = pts.get(m.b as usize) else { continue };
            if point == NO_POINT {
                continue;
            }
            let cand = Lifted { query: m.a, point, score: m.score };
            best.entry(m.a).and_modify(|b| if cand.score > b.score { *b = cand }).or_insert(cand);
        }
    }
    best.into_values().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use half::f16;

    #[test]
    fn lift_keeps_each_query_keypoint_best_and_drops_untriangulated() {
        let points = vec![vec![10, NO_POINT, 12], vec![20, 21]];
        let m = |a, b, score| GlueMatch { a, b, score };
        let matches = vec![vec![m(0, 0, 0.5), m(1, 1, 0.9), m(2, 2, 0.3)], vec![m(0, 1, 0.7), m(2, 0, 0.2), m(3, 5, 0.9)]];
        let l = lift(&points, &matches);
        // 0: 0.7 in the second reference beats 0.5; 1: untriangulated; 2: 0.3 beats 0.2; 3: out of range.
        assert_eq!(l, vec![Lifted { query: 0, point: 21, score: 0.7 }, Lifted { query: 2, point: 12, score: 0.3 }]);
    }

    #[test]
    fn reference_set_puts_triangulated_keypoints_first() {
        let xy = [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0]];
        let desc: Vec<f16> = (0..4).flat_map(|i| (0..64).map(move |c| f16::from_f32(if c == i { 1.0 } else { 0.0 }))).collect();
        let scores = [0.9, 0.2, 0.5, 0.8];
        let points = [NO_POINT, 7, NO_POINT, 9];
        let kps = ImageKeypoints { xy: &xy, descriptors: &desc, scores: &scores, points: &points };
        let (set, ids) = reference_set(&kps, 100, 50, 3);
        assert_eq!(ids, vec![9, 7, NO_POINT]);
        assert_eq!(set.positions, vec![[-0.92, -0.42], [-0.96, -0.46], [-0.98, -0.48]]);
        assert_eq!(set.descriptors[3], 1.0, "row 0 is keypoint 3's descriptor");
        assert_eq!(set.descriptors.len(), 3 * 64);
    }
}
