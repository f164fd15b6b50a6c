//! What a map viewer draws of a bundle: its points (subsampled for a browser), its reference
//! cameras and its coverage, all in the map's East-North-Up frame.

use serde::Serialize;

use super::Map;
use crate::geodesy::Geodetic;

/// Points sent when the client names no limit: a few MB of JSON that a phone parses in well
/// under a second.
pub const DEFAULT_SCENE_POINTS: usize = 100_000;
/// The most points one scene may carry.
pub const MAX_SCENE_POINTS: usize = 1_000_000;

/// The subsampling rule, as the scene states it to its reader.
pub const SUBSAMPLE_RULE: &str =
    "the points seen by the most reference images (ties: lower point index), in point-index order";

#[derive(Debug, Clone, Serialize)]
pub struct SceneCamera {
    pub name: String,
    /// cam_from_world, w x y z.
    pub rotation_wxyz: [f64; 4],
    pub translation: [f64; 3],
    /// Camera centre in the map frame.
    pub centre: [f64; 3],
    pub width: u32,
    pub height: u32,
    /// Pinhole part of the COLMAP camera: fx, fy, cx, cy (pixels).
    pub pinhole: [f64; 4],
}

#[derive(Debug, Clone, Serialize)]
pub struct SceneCoverage {
    /// The reference cameras' x-y box, metres: x0, y0, x1, y1.
    pub box_xy: [f64; 4],
    pub center_xy: [f64; 2],
    pub radius_m: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MapScene {
    pub map: String,
    pub name: String,
    pub version: String,
    /// The East-North-Up origin of the map frame.
    pub origin: Geodetic,
    pub num_points_total: usize,
    /// How `points` was chosen when the map has more than were asked for.
    pub subsample_rule: &'static str,
    /// x, y, z of each sent point (metres, ENU), flattened.
    pub points: Vec<f32>,
    /// r, g, b of each sent point, flattened.
    pub colors: Vec<u8>,
    pub cameras: Vec<SceneCamera>,
    pub coverage: SceneCoverage,
}

/// Indices of at most `max` points: those with the most observations, ties to the lower index,
/// returned in increasing index order (so the subsample of a map never reorders it).
pub fn subsample(num_obs: &[u32], max: usize) -> Vec<usize> {
    if num_obs.len() <= max {
        return (0..num_obs.len()).collect();
    }
    let mut order: Vec<usize> = (0..num_obs.len()).collect();
    // Partition, then sort only the kept part: O(n) for the million-point maps.
    order.select_nth_unstable_by(max, |&a, &b| num_obs[b].cmp(&num_obs[a]).then(a.cmp(&b)));
    order.truncate(max);
    order.sort_unstable();
    order
}

pub fn scene(map: &Map, version: &str, max_points: usize) -> MapScene {
    let keep = subsample(map.point_num_obs(), max_points);
    let (xyz, rgb) = (map.point_xyz(), map.point_rgb());
    let points = keep.iter().flat_map(|&i| xyz[i]).collect();
    let colors = keep.iter().flat_map(|&i| rgb[i]).collect();
    let cameras = map
        .images()
        .iter()
        .map(|im| {
            let cam = &map.cameras()[im.camera];
            let ((fx, fy), (cx, cy)) = (cam.focal(), cam.principal_point());
            let q = im.rotation.quaternion();
            SceneCamera {
                name: im.name.clone(),
                rotation_wxyz: [q.w, q.i, q.j, q.k],
                translation: im.translation.into(),
                centre: im.centre.into(),
                width: cam.width,
                height: cam.height,
                pinhole: [fx, fy, cx, cy],
            }
        })
        .collect();
    let man = map.manifest();
    let [x0, y0, x1, y1] = man.coverage_xy;
    MapScene {
        map: man.map_id.clone(),
        name: man.name.clone(),
        version: version.to_string(),
        origin: man.origin,
        num_points_total: map.num_points(),
        subsample_rule: SUBSAMPLE_RULE,
        points,
        colors,
        cameras,
        coverage: SceneCoverage {
            box_xy: man.coverage_xy,
            center_xy: [(x0 + x1) / 2.0, (y0 + y1) / 2.0],
            radius_m: (x1 - x0).hypot(y1 - y0) / 2.0,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subsample_keeps_the_most_observed_in_index_order() {
        let obs = [2, 5, 1, 5, 3, 2];
        assert_eq!(subsample(&obs, 10), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(subsample(&obs, 3), vec![1, 3, 4]);
        // Ties go to the lower index.
        assert_eq!(subsample(&obs, 4), vec![0, 1, 3, 4]);
        assert!(subsample(&obs, 0).is_empty());
    }

    #[test]
    fn scene_of_the_demo_map_has_every_point_and_camera() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("maps/lund");
        let map = Map::load(&dir, &Default::default()).unwrap();
        let s = scene(&map, "v", DEFAULT_SCENE_POINTS);
        assert_eq!(s.points.len(), 3 * map.num_points());
        assert_eq!(s.colors.len(), 3 * map.num_points());
        assert_eq!(s.cameras.len(), map.num_images());
        let c = &s.cameras[0];
        let centre = map.images()[0].centre;
        assert!((c.centre[0] - centre.x).abs() < 1e-12 && (c.centre[2] - centre.z).abs() < 1e-12);
        let few = scene(&map, "v", 10);
        assert_eq!(few.points.len(), 30);
        assert_eq!(few.num_points_total, map.num_points());
    }
}
