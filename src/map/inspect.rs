//! `map inspect`: a human summary of a loaded map.

use std::fmt::Write as _;

use super::bundle::Map;

pub fn summary(map: &Map) -> String {
    let m = map.manifest();
    let mut s = String::new();
    let o = m.origin;
    let _ = writeln!(s, "map {} ({}), format v{}", m.map_id, m.name, m.format_version);
    let _ = writeln!(s, "origin      lat {:.8} lon {:.8} alt {:.2} m (WGS84); map frame = local ENU", o.latitude, o.longitude, o.altitude);
    let [x0, y0, x1, y1] = m.coverage_xy;
    let _ = writeln!(s, "coverage    x {x0:.1}..{x1:.1} m, y {y0:.1}..{y1:.1} m ({:.0} x {:.0} m, camera centres)", x1 - x0, y1 - y0);
    let _ = writeln!(s, "images      {}   cameras {}", m.num_images, m.num_cameras);
    for (i, c) in map.cameras().iter().enumerate() {
        let _ = writeln!(s, "  camera {i}: {} {}x{} {:?}", c.model.name(), c.width, c.height, c.params);
    }
    let nobs = map.point_num_obs();
    let mean_track = if nobs.is_empty() { 0.0 } else { nobs.iter().map(|&v| v as f64).sum::<f64>() / nobs.len() as f64 };
    let max_track = nobs.iter().copied().max().unwrap_or(0);
    let _ = writeln!(s, "points      {}   observations {}   track length mean {mean_track:.2} max {max_track}", m.num_points, m.num_observations);
    let per_img: Vec<usize> = (0..map.num_images()).map(|i| map.image_points(i).len()).collect();
    if let (Some(mn), Some(mx)) = (per_img.iter().min(), per_img.iter().max()) {
        let _ = writeln!(s, "per image   {mn}..{mx} observed points");
    }
    let xyz = map.point_xyz();
    if !xyz.is_empty() {
        let zs: Vec<f32> = xyz.iter().map(|p| p[2]).collect();
        let (zmin, zmax) = zs.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &z| (a.min(z), b.max(z)));
        let _ = writeln!(s, "point z     {zmin:.1}..{zmax:.1} m");
    }
    if map.has_keypoints() {
        let (mut total, mut observing) = (0usize, 0usize);
        for i in 0..map.num_images() {
            if let Some(k) = map.image_keypoints(i) {
                total += k.len();
                observing += k.points.iter().filter(|&&q| q != super::bundle::NO_POINT).count();
            }
        }
        let how = m.build.get("triangulate").and_then(|v| v.as_str()).unwrap_or("unknown");
        let _ = writeln!(s, "keypoints   {total} ({observing} observe a point; triangulation {how})");
    } else {
        let _ = writeln!(s, "keypoints   none (format v1 or synthetic)");
    }
    let _ = writeln!(s, "descriptors point 64-d f16, global VLAD k={} ({}-d f16)", m.vlad_clusters, map.global_dim());
    let _ = writeln!(s, "files       {:.2} MiB mapped", map.mapped_bytes() as f64 / (1 << 20) as f64);
    let _ = writeln!(s, "feature net sha256 {}", m.feature_model_sha256);
    if let Some(sc) = m.build.get("self_consistency").and_then(|v| v.as_f64()) {
        let _ = writeln!(s, "build       self-consistency {:.1} %", 100.0 * sc);
    }
    if let Some(ex) = m.build.get("excluded_images").and_then(|v| v.as_array()) {
        if !ex.is_empty() {
            let names: Vec<&str> = ex.iter().filter_map(|v| v.as_str()).collect();
            let _ = writeln!(s, "excluded    {}", names.join(" "));
        }
    }
    s
}
