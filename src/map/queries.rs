//! Held-out evaluation queries from a COLMAP model: `queries.jsonl` in the eval-harness format.
//!
//! For each held-out image: GPS from its EXIF (accuracy from the DOP, OpenSfM's convention of DOP
//! in metres), the camera from the COLMAP model, heading and gravity derived from the COLMAP pose
//! with seeded Gaussian noise (defaults σ = 10° and 0.5°, stated as the accuracies), and the COLMAP
//! pose as pseudo ground truth. The map frame must be ENU (true north = +y) for the heading to be
//! meaningful, which is what a built map guarantees.

use std::path::{Path, PathBuf};

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use serde_json::json;

use super::colmap::Reconstruction;
use super::georef;

#[derive(Debug, Clone)]
pub struct QueryConfig {
    pub colmap_dir: PathBuf,
    pub images_dir: PathBuf,
    pub names: Vec<String>,
    pub out_dir: PathBuf,
    pub map_id: Option<String>,
    /// Prefix of each query id, e.g. "lund/day".
    pub id_prefix: String,
    pub condition: String,
    pub heading_sigma_deg: f64,
    pub gravity_sigma_deg: f64,
    /// Used when an image's EXIF has no DOP.
    pub default_gps_accuracy_m: f64,
    pub seed: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error(transparent)]
    Colmap(#[from] super::colmap::ColmapError),
    #[error(transparent)]
    Georef(#[from] georef::GeorefError),
    #[error("{0:?} is not an image of the COLMAP model")]
    UnknownImage(String),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("noise sigmas must be finite and ≥ 0 and the default GPS accuracy > 0")]
    BadSigma,
}

/// A standard normal sample (Box–Muller; `rand_distr` is not a dependency).
fn normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Heading of the optical axis (degrees clockwise from north) from a cam_from_world rotation in ENU.
pub fn heading_deg(r: &UnitQuaternion<f64>) -> f64 {
    let axis = r.inverse() * Vector3::z();
    axis.x.atan2(axis.y).to_degrees().rem_euclid(360.0)
}

/// Gravity ("down") in the camera frame: R · (0, 0, −1).
pub fn gravity(r: &UnitQuaternion<f64>) -> Vector3<f64> {
    r * Vector3::new(0.0, 0.0, -1.0)
}

/// Rotates unit `g` by an angle ~ N(0, σ) about a random axis perpendicular to it.
fn perturb(g: &Vector3<f64>, sigma_deg: f64, rng: &mut impl Rng) -> Vector3<f64> {
    let helper = if g.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let (a, b) = (g.cross(&helper).normalize(), g.cross(&g.cross(&helper)).normalize());
    let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let axis = nalgebra::Unit::new_normalize(a * phi.cos() + b * phi.sin());
    let angle = (normal(rng) * sigma_deg).to_radians();
    UnitQuaternion::from_axis_angle(&axis, angle) * g
}

/// Writes `out_dir/queries.jsonl` and copies the images next to it. Returns the lines written.
pub fn write_queries(cfg: &QueryConfig) -> Result<Vec<serde_json::Value>, QueryError> {
    if !(cfg.heading_sigma_deg.is_finite() && cfg.heading_sigma_deg >= 0.0 && cfg.gravity_sigma_deg.is_finite() && cfg.gravity_sigma_deg >= 0.0 && cfg.default_gps_accuracy_m > 0.0) {
        return Err(QueryError::BadSigma);
    }
    let rec = Reconstruction::read(&cfg.colmap_dir)?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.seed);
    std::fs::create_dir_all(&cfg.out_dir).map_err(|source| QueryError::Io { path: cfg.out_dir.clone(), source })?;
    let mut lines = Vec::new();
    for name in &cfg.names {
        let img = rec.images.values().find(|i| &i.name == name).ok_or_else(|| QueryError::UnknownImage(name.clone()))?;
        let cam = &rec.cameras[&img.camera_id];
        let src = cfg.images_dir.join(name);
        let r = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(img.qvec[0], img.qvec[1], img.qvec[2], img.qvec[3]));
        let heading = (heading_deg(&r) + normal(&mut rng) * cfg.heading_sigma_deg).rem_euclid(360.0);
        let g = perturb(&gravity(&r), cfg.gravity_sigma_deg, &mut rng);
        let mut request = serde_json::Map::new();
        if let Some(id) = &cfg.map_id {
            request.insert("map".into(), json!(id));
        }
        request.insert("camera".into(), json!({"model": cam.model.name(), "width": cam.width, "height": cam.height, "params": cam.params}));
        if let Some((gps, acc)) = georef::exif_gps(&src)? {
            let acc = acc.unwrap_or(cfg.default_gps_accuracy_m);
            request.insert("gps".into(), json!({"latitude": gps.latitude, "longitude": gps.longitude, "altitude": gps.altitude, "horizontal_accuracy_m": acc, "vertical_accuracy_m": 1.5 * acc}));
        }
        request.insert("heading".into(), json!({"degrees": heading, "accuracy_deg": cfg.heading_sigma_deg.max(0.1)}));
        request.insert("gravity".into(), json!({"x": g.x, "y": g.y, "z": g.z, "accuracy_deg": cfg.gravity_sigma_deg.max(0.01)}));
        let q = r.quaternion();
        let file = Path::new(name).file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| name.clone());
        lines.push(json!({
            "id": format!("{}/{}", cfg.id_prefix, file),
            "image": file,
            "condition": cfg.condition,
            "request": request,
            "gt": {"cam_from_world": {"rotation_wxyz": [q.w, q.i, q.j, q.k], "translation": img.tvec}},
        }));
        let dst = cfg.out_dir.join(&file);
        std::fs::copy(&src, &dst).map_err(|source| QueryError::Io { path: src.clone(), source })?;
    }
    let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
    let path = cfg.out_dir.join("queries.jsonl");
    std::fs::write(&path, text).map_err(|source| QueryError::Io { path, source })?;
    Ok(lines)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heading_and_gravity_of_a_level_camera() {
        // Camera looking east, level: x_cam = south... build from rows right, down, forward.
        let (fwd, right) = (Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.0, -1.0, 0.0));
        let down = fwd.cross(&right);
        let m = nalgebra::Matrix3::from_rows(&[right.transpose(), down.transpose(), fwd.transpose()]);
        let r = UnitQuaternion::from_matrix(&m);
        assert!((heading_deg(&r) - 90.0).abs() < 1e-9);
        assert!((gravity(&r) - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn perturbation_has_the_stated_spread() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let g = Vector3::new(0.0, 1.0, 0.0);
        let angles: Vec<f64> = (0..4000).map(|_| perturb(&g, 0.5, &mut rng).angle(&g).to_degrees()).collect();
        // |N(0, σ)| has RMS σ.
        let rms = (angles.iter().map(|a| a * a).sum::<f64>() / angles.len() as f64).sqrt();
        assert!((rms - 0.5).abs() < 0.03, "{rms}");
    }
}
