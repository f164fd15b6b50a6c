//! Georeference: put a COLMAP model into local ENU about a WGS84 origin.
//!
//! `--origin LAT,LON,ALT` declares the model already is in that ENU frame. `--align-to-gps`
//! estimates the similarity SfM → ENU from the reference images' EXIF GPS: Umeyama's closed form
//! inside RANSAC (GPS has outliers: urban canyons, stale fixes), refit on the inliers, residuals
//! reported; then the similarity is baked into points and poses.

use std::path::Path;

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use super::colmap::Reconstruction;
use crate::features::ExifInfo;
use crate::geodesy::{EnuFrame, GeodesyError, Geodetic};

#[derive(Debug, thiserror::Error)]
pub enum GeorefError {
    #[error("origin {input:?}: expected LAT,LON,ALT in degrees and metres (e.g. 55.698,13.195,37.0)")]
    OriginSyntax { input: String },
    #[error("origin {input:?}: {reason}")]
    OriginRange { input: String, reason: GeodesyError },
    #[error("{path}: cannot read image for its EXIF GPS: {source}")]
    Io { path: std::path::PathBuf, source: std::io::Error },
    #[error("align-to-gps needs at least 3 reference images with EXIF GPS; found {found} of {total}")]
    TooFewGps { found: usize, total: usize },
    #[error("align-to-gps: the images with GPS are (nearly) collinear or coincident, so the rotation is undetermined")]
    Degenerate,
    #[error("align-to-gps: only {inliers} of {total} GPS positions agree within {threshold_m} m; the model or the GPS is unusable")]
    TooFewInliers { inliers: usize, total: usize, threshold_m: f64 },
}

/// y = s R x + t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Similarity {
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * x) + self.translation
    }

    pub fn inverse(&self) -> Similarity {
        let ri = self.rotation.inverse();
        Similarity { scale: 1.0 / self.scale, rotation: ri, translation: -(ri * self.translation) / self.scale }
    }

    /// Bakes the similarity into a model: points move, and each cam_from_world becomes
    /// R' = R Sᵣᵀ, t' = s t − R' t_S (the camera frame is scaled by s so depths stay metric).
    pub fn apply_to(&self, rec: &mut Reconstruction) {
        for p in rec.points.values_mut() {
            let y = self.apply(&Vector3::from(p.xyz));
            p.xyz = [y.x, y.y, y.z];
        }
        for img in rec.images.values_mut() {
            let [w, x, y, z] = img.qvec;
            let r = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z));
            let r2 = r * self.rotation.inverse();
            let t2 = self.scale * Vector3::from(img.tvec) - r2 * self.translation;
            let q = r2.quaternion();
            img.qvec = [q.w, q.i, q.j, q.k];
            img.tvec = [t2.x, t2.y, t2.z];
        }
    }
}

/// Parses `LAT,LON,ALT` and checks the WGS84 ranges.
pub fn parse_origin(s: &str) -> Result<Geodetic, GeorefError> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let syntax = || GeorefError::OriginSyntax { input: s.to_string() };
    if parts.len() != 3 {
        return Err(syntax());
    }
    let v: Vec<f64> = parts.iter().map(|p| p.parse::<f64>().map_err(|_| syntax())).collect::<Result<_, _>>()?;
    Geodetic::new(v[0], v[1], v[2]).map_err(|reason| GeorefError::OriginRange { input: s.to_string(), reason })
}

/// Umeyama (1991): least-squares similarity dst ≈ s R src + t. None when degenerate.
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Similarity> {
    umeyama_with_up(src, dst, None)
}

/// Relative weight of the "cameras are upright on average" direction term (see [`umeyama_with_up`]).
pub const UP_PRIOR_WEIGHT: f64 = 0.1;

/// Umeyama with an optional direction correspondence `up = (up_src, up_dst)` added to the
/// cross-covariance with weight `UP_PRIOR_WEIGHT × ‖Σ‖`. A street walk is nearly collinear, so
/// positions alone leave the roll about the walking direction free (tens of metres of error off
/// the line); the reference cameras' mean up direction fixes it. Scale comes from the points only.
pub fn umeyama_with_up(src: &[Vector3<f64>], dst: &[Vector3<f64>], up: Option<(Vector3<f64>, Vector3<f64>)>) -> Option<Similarity> {
    let n = src.len();
    if n < 2 || dst.len() != n || (n < 3 && up.is_none()) {
        return None;
    }
    let ms = src.iter().sum::<Vector3<f64>>() / n as f64;
    let md = dst.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        cov += (d - md) * (s - ms).transpose();
        var_s += (s - ms).norm_squared();
    }
    cov /= n as f64;
    var_s /= n as f64;
    if var_s < 1e-18 || cov.norm() < 1e-18 {
        return None;
    }
    if let Some((us, ud)) = up {
        cov += UP_PRIOR_WEIGHT * cov.norm() * ud.normalize() * us.normalize().transpose();
    }
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut sv = [svd.singular_values[0], svd.singular_values[1], svd.singular_values[2]];
    sv.sort_by(|a, b| b.total_cmp(a));
    // Without a direction term the second singular value vanishes for collinear points.
    if sv[1] < 1e-9 * sv[0] {
        return None;
    }
    let mut s = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let rotation = UnitQuaternion::from_matrix(&(u * s * vt));
    let scale = src.iter().zip(dst).map(|(s, d)| (d - md).dot(&(rotation * (s - ms)))).sum::<f64>() / (n as f64 * var_s);
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    Some(Similarity { scale, rotation, translation: md - scale * (rotation * ms) })
}

#[derive(Debug, Clone, Serialize)]
pub struct AlignReport {
    pub num_images: usize,
    pub num_with_gps: usize,
    pub num_inliers: usize,
    pub threshold_m: f64,
    pub scale: f64,
    /// Distance between each GPS position and its aligned camera centre (image name, metres).
    pub residuals_m: Vec<(String, f64)>,
    pub inlier_rmse_m: f64,
    pub median_m: f64,
    pub max_m: f64,
}

/// Umeyama inside RANSAC over minimal 3-point samples, then a least-squares refit on the inliers.
pub fn ransac_similarity(src: &[Vector3<f64>], dst: &[Vector3<f64>], up: Option<(Vector3<f64>, Vector3<f64>)>, threshold_m: f64, iterations: usize, seed: u64) -> Result<(Similarity, Vec<bool>), GeorefError> {
    let n = src.len();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let inliers_of = |sim: &Similarity| -> (Vec<bool>, f64) {
        let mut cost = 0.0;
        let inl = src
            .iter()
            .zip(dst)
            .map(|(s, d)| {
                let e = (sim.apply(s) - d).norm();
                cost += e.min(threshold_m).powi(2); // MSAC score: robust to ties in count
                e <= threshold_m
            })
            .collect();
        (inl, cost)
    };
    let mut best: Option<(Similarity, Vec<bool>, f64)> = None;
    for _ in 0..iterations {
        let (a, b, c) = (rng.random_range(0..n), rng.random_range(0..n), rng.random_range(0..n));
        if a == b || b == c || a == c {
            continue;
        }
        let Some(sim) = umeyama_with_up(&[src[a], src[b], src[c]], &[dst[a], dst[b], dst[c]], up) else { continue };
        let (inl, cost) = inliers_of(&sim);
        if best.as_ref().is_none_or(|(_, _, bc)| cost < *bc) {
            best = Some((sim, inl, cost));
        }
    }
    let (mut sim, mut inl, _) = best.ok_or(GeorefError::Degenerate)?;
    for _ in 0..3 {
        let (s2, d2): (Vec<_>, Vec<_>) = src.iter().zip(dst).zip(&inl).filter(|(_, &i)| i).map(|((s, d), _)| (*s, *d)).unzip();
        let Some(refit) = umeyama_with_up(&s2, &d2, up) else { break };
        let (inl2, _) = inliers_of(&refit);
        sim = refit;
        if inl2 == inl {
            break;
        }
        inl = inl2;
    }
    let count = inl.iter().filter(|&&i| i).count();
    if count < 3 || count * 2 < n {
        return Err(GeorefError::TooFewInliers { inliers: count, total: n, threshold_m });
    }
    Ok((sim, inl))
}

/// EXIF GPS of an image file, if any: the position (altitude 0 when absent) and its stated
/// horizontal accuracy ([`crate::features::ExifGps::horizontal_accuracy_m`]).
pub fn exif_gps(path: &Path) -> Result<Option<(Geodetic, Option<f64>)>, GeorefError> {
    let bytes = std::fs::read(path).map_err(|source| GeorefError::Io { path: path.to_path_buf(), source })?;
    let info = ExifInfo::parse(&bytes);
    Ok(info.gps.and_then(|g| g.position().map(|p| (p, g.horizontal_accuracy_m()))))
}

/// Aligns `rec` to the EXIF GPS of its images (in `images_dir`), in place. The ENU origin is the
/// GPS position of the first image (by name) that has one. Assumes the reference cameras are
/// upright on average (phone/street capture). Returns the origin, the similarity and the report.
pub fn align_to_gps(rec: &mut Reconstruction, images_dir: &Path, threshold_m: f64, seed: u64) -> Result<(Geodetic, Similarity, AlignReport), GeorefError> {
    let mut by_name: Vec<_> = rec.images.values().collect();
    by_name.sort_by(|a, b| a.name.cmp(&b.name));
    let mut gps = Vec::new();
    // Mean "up" of the reference cameras (−y of an upright camera) in the SfM frame.
    let mut up_src = Vector3::zeros();
    for img in &by_name {
        let [w, x, y, z] = img.qvec;
        up_src -= UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z)).inverse() * Vector3::y();
    }
    for img in &by_name {
        if let Some((g, _)) = exif_gps(&images_dir.join(&img.name))? {
            let [w, x, y, z] = img.qvec;
            let r = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z));
            gps.push((img.name.clone(), -(r.inverse() * Vector3::from(img.tvec)), g));
        }
    }
    if gps.len() < 3 {
        return Err(GeorefError::TooFewGps { found: gps.len(), total: rec.images.len() });
    }
    let origin = gps[0].2;
    let frame = EnuFrame::new(origin);
    let src: Vec<_> = gps.iter().map(|g| g.1).collect();
    let dst: Vec<_> = gps.iter().map(|g| frame.to_enu(&g.2)).collect();
    let up = (up_src.norm() > 1e-6).then(|| (up_src, Vector3::z()));
    let (sim, inl) = ransac_similarity(&src, &dst, up, threshold_m, 2000, seed)?;
    let residuals: Vec<(String, f64)> = gps.iter().zip(&src).zip(&dst).map(|((g, s), d)| (g.0.clone(), (sim.apply(s) - d).norm())).collect();
    let mut sorted: Vec<f64> = residuals.iter().map(|r| r.1).collect();
    sorted.sort_by(f64::total_cmp);
    let inl_res: Vec<f64> = residuals.iter().zip(&inl).filter(|(_, &i)| i).map(|(r, _)| r.1).collect();
    let report = AlignReport {
        num_images: rec.images.len(),
        num_with_gps: gps.len(),
        num_inliers: inl_res.len(),
        threshold_m,
        scale: sim.scale,
        inlier_rmse_m: (inl_res.iter().map(|r| r * r).sum::<f64>() / inl_res.len() as f64).sqrt(),
        median_m: sorted[sorted.len() / 2],
        max_m: sorted[sorted.len() - 1],
        residuals_m: residuals,
    };
    sim.apply_to(rec);
    Ok((origin, sim, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_sim(seed: u64) -> Similarity {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        Similarity {
            scale: rng.random_range(0.1..5.0),
            rotation: UnitQuaternion::from_euler_angles(rng.random_range(-3.0..3.0), rng.random_range(-1.5..1.5), rng.random_range(-3.0..3.0)),
            translation: Vector3::new(rng.random_range(-100.0..100.0), rng.random_range(-100.0..100.0), rng.random_range(-100.0..100.0)),
        }
    }

    #[test]
    fn umeyama_recovers_exact_similarity() {
        let sim = random_sim(1);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        let src: Vec<_> = (0..10).map(|_| Vector3::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0))).collect();
        let dst: Vec<_> = src.iter().map(|s| sim.apply(s)).collect();
        let est = umeyama(&src, &dst).unwrap();
        assert!((est.scale - sim.scale).abs() < 1e-9);
        assert!(est.rotation.angle_to(&sim.rotation) < 1e-9);
        assert!((est.translation - sim.translation).norm() < 1e-7);
        // Collinear input is degenerate.
        let line: Vec<_> = (0..5).map(|i| Vector3::new(i as f64, 2.0 * i as f64, 0.0)).collect();
        assert!(umeyama(&line, &line).is_none());
    }

    #[test]
    fn ransac_ignores_outliers() {
        let sim = random_sim(3);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let src: Vec<_> = (0..30).map(|_| Vector3::new(rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0), rng.random_range(-5.0..5.0))).collect();
        let mut dst: Vec<_> = src.iter().map(|s| sim.apply(s) + Vector3::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), 0.0)).collect();
        for d in dst.iter_mut().take(8) {
            *d += Vector3::new(300.0, -200.0, 50.0);
        }
        let (est, inl) = ransac_similarity(&src, &dst, None, 3.0 * sim.scale, 500, 7).unwrap();
        assert_eq!(inl.iter().filter(|&&i| i).count(), 22);
        assert!(inl[..8].iter().all(|&i| !i));
        assert!((est.scale / sim.scale - 1.0).abs() < 0.01, "{} vs {}", est.scale, sim.scale);
        assert!(est.rotation.angle_to(&sim.rotation).to_degrees() < 0.5);
    }

    #[test]
    fn origin_parsing_and_ranges() {
        let g = parse_origin("55.698166666666665, 13.195388888888889,37.0").unwrap();
        assert_eq!(g.latitude, 55.698166666666665);
        assert!(matches!(parse_origin("91,0,0"), Err(GeorefError::OriginRange { .. })));
        assert!(parse_origin("91,0,0").unwrap_err().to_string().contains("latitude 91 is outside [-90, 90]"));
        assert!(matches!(parse_origin("0,181,0"), Err(GeorefError::OriginRange { .. })));
        assert!(matches!(parse_origin("1,2"), Err(GeorefError::OriginSyntax { .. })));
        assert!(matches!(parse_origin("a,b,c"), Err(GeorefError::OriginSyntax { .. })));
    }

    /// The lund model is in ENU already (aligned with COLMAP's model_aligner to the same GPS).
    /// Scramble it with a similarity and align it back from EXIF GPS: the result must land near
    /// the original frame.
    #[test]
    fn align_lund_back_to_gps() {
        let base = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/lund");
        let orig = Reconstruction::read(&base.join("colmap")).unwrap();
        let mut rec = orig.clone();
        random_sim(11).apply_to(&mut rec);
        let (origin, _sim, report) = align_to_gps(&mut rec, &base.join("images"), 15.0, 42).unwrap();
        assert_eq!(report.num_with_gps, 29);
        assert!((origin.latitude - 55.698166666666665).abs() < 1e-9, "origin is 01.jpg's GPS");
        assert!(report.inlier_rmse_m < 10.0, "{report:?}");
        let mut d: Vec<f64> = orig.points.iter().map(|(id, p)| (Vector3::from(p.xyz) - Vector3::from(rec.points[id].xyz)).norm()).collect();
        d.sort_by(f64::total_cmp);
        let centre = |i: &crate::map::colmap::Image| {
            let [w, x, y, z] = i.qvec;
            -(UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z)).inverse() * Vector3::from(i.tvec))
        };
        let cd = orig.images.iter().map(|(id, i)| (centre(i) - centre(&rec.images[id])).norm()).fold(0.0, f64::max);
        let r0 = &orig.images[&1];
        let r1 = &rec.images[&1];
        let q = |i: &crate::map::colmap::Image| UnitQuaternion::new_normalize(nalgebra::Quaternion::new(i.qvec[0], i.qvec[1], i.qvec[2], i.qvec[3]));
        let angle = q(r0).angle_to(&q(r1)).to_degrees();
        eprintln!("camera centres max {cd:.2} m, points median {:.2} m, p90 {:.2}, frame rotation {angle:.2} deg", d[d.len() / 2], d[d.len() * 9 / 10]);
        // Both alignments fit the same noisy GPS (COLMAP's without the upright prior), so they
        // agree to GPS-noise level along the ~300 m walk and to a few degrees in rotation.
        assert!(cd < 8.0 && d[d.len() / 2] < 5.0 && angle < 6.0, "{report:?}");
        // Poses stay consistent with points: reprojection of a track is unchanged in depth sign.
        let img = rec.images.values().next().unwrap();
        let [w, x, y, z] = img.qvec;
        let r = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z));
        let pid = img.points2d.iter().find_map(|p| p.point3d_id).unwrap();
        assert!((r * Vector3::from(rec.points[&pid].xyz) + Vector3::from(img.tvec)).z > 0.0);
    }
}
