//! `sensloc bench pnp`: runs the estimator modes on a folder of problems written by
//! `gen_pnp.py` (a JSON header + little-endian float64 `.bin` per problem) and prints figures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use nalgebra::{Matrix3, Vector2, Vector3};
use crate::stats::median;
use serde::{Deserialize, Serialize};

use crate::pose::rotation::rotation_angle_deg;
use crate::pose::{estimate_absolute_pose, AbsolutePoseOptions, Camera, CameraModel, PoseMode};

/// Success criterion of the issue: rotation error < 1° and position error < 0.25 m.
pub const SUCCESS_ROT_DEG: f64 = 1.0;
pub const SUCCESS_POS_M: f64 = 0.25;

/// One benchmark problem.
#[derive(Debug, Clone)]
pub struct PnpProblem {
    pub name: String,
    pub n: usize,
    pub outlier_ratio: f64,
    pub camera: Camera,
    pub r_gt: Matrix3<f64>,
    pub c_gt: Vector3<f64>,
    pub gravity_prior_cam: Vector3<f64>,
    pub points2d: Vec<Vector2<f64>>,
    pub points3d: Vec<Vector3<f64>>,
}

#[derive(Deserialize)]
struct Manifest {
    problems: Vec<ManifestEntry>,
}

#[derive(Deserialize)]
struct ManifestEntry {
    name: String,
    #[serde(rename = "N")]
    n: usize,
    outlier_ratio: f64,
    index: usize,
}

#[derive(Deserialize)]
pub(super) struct Header {
    pub format: String,
    bin_file: String,
    pub camera_model: String,
    arrays: Vec<ArrayLayout>,
}

#[derive(Deserialize)]
struct ArrayLayout {
    name: String,
    dtype: String,
    shape: Vec<usize>,
    offset: usize,
    nbytes: usize,
}

pub(super) fn f64_array(bin: &[u8], h: &Header, name: &str, expect_len: Option<usize>) -> Result<Vec<f64>> {
    let a = h.arrays.iter().find(|a| a.name == name).ok_or_else(|| anyhow!("array '{name}' missing from header"))?;
    if a.dtype != "<f8" {
        bail!("array '{name}' has dtype {}; expected <f8", a.dtype);
    }
    let len: usize = a.shape.iter().product();
    if let Some(e) = expect_len {
        if len != e {
            bail!("array '{name}' has {len} values; expected {e}");
        }
    }
    if a.nbytes != len * 8 || a.offset + a.nbytes > bin.len() {
        bail!("array '{name}' at offset {} ({} bytes) does not fit the {}-byte .bin", a.offset, a.nbytes, bin.len());
    }
    Ok(bin[a.offset..a.offset + a.nbytes]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect())
}

/// One problem's header (`<name>.json`, of `format`) and the bytes of its `.bin`.
pub(super) fn read_problem_files(dir: &Path, name: &str, format: &str) -> Result<(Header, Vec<u8>)> {
    let hp = dir.join(format!("{name}.json"));
    let h: Header = serde_json::from_slice(&std::fs::read(&hp).with_context(|| format!("reading {}", hp.display()))?)
        .with_context(|| format!("parsing {}", hp.display()))?;
    if h.format != format {
        bail!("{}: format {} is not {format}", hp.display(), h.format);
    }
    let bin = std::fs::read(dir.join(&h.bin_file)).with_context(|| format!("reading {}", h.bin_file))?;
    Ok((h, bin))
}

/// Reads one problem (`<name>.json` + its `.bin`).
pub fn load_problem(dir: &Path, name: &str, n: usize, outlier_ratio: f64) -> Result<PnpProblem> {
    let (h, bin) = read_problem_files(dir, name, "pnp_v1")?;
    let model = CameraModel::from_name(&h.camera_model)
        .ok_or_else(|| anyhow!("camera model {}; supported: {}", h.camera_model, CameraModel::supported_names()))?;
    let size = f64_array(&bin, &h, "image_size", Some(2))?;
    let params = f64_array(&bin, &h, "camera_params", None)?;
    let r = f64_array(&bin, &h, "R_gt", Some(9))?;
    let c = f64_array(&bin, &h, "C_gt", Some(3))?;
    let g = f64_array(&bin, &h, "gravity_prior_cam", Some(3))?;
    let p2 = f64_array(&bin, &h, "points2d", Some(2 * n))?;
    let p3 = f64_array(&bin, &h, "points3d", Some(3 * n))?;
    if !(size[0] >= 1.0 && size[1] >= 1.0 && size[0] < 1e6 && size[1] < 1e6) {
        bail!("{name}: image size {}x{} is invalid", size[0], size[1]);
    }
    let camera = Camera::new(model, size[0] as u32, size[1] as u32, params)?;
    Ok(PnpProblem {
        name: name.to_string(),
        n,
        outlier_ratio,
        camera,
        r_gt: Matrix3::from_row_slice(&r),
        c_gt: Vector3::from_column_slice(&c),
        gravity_prior_cam: Vector3::from_column_slice(&g),
        points2d: p2.chunks_exact(2).map(|c| Vector2::new(c[0], c[1])).collect(),
        points3d: p3.chunks_exact(3).map(|c| Vector3::new(c[0], c[1], c[2])).collect(),
    })
}

/// One JSON record per problem and mode.
#[derive(Debug, Clone, Serialize)]
pub struct PnpRecord {
    pub name: String,
    pub mode: String,
    #[serde(rename = "N")]
    pub n: usize,
    pub outlier_ratio: f64,
    pub ms: f64,
    pub rot_err_deg: Option<f64>,
    pub pos_err_m: Option<f64>,
    pub inliers: usize,
    pub trials: usize,
    pub gravity_rejected: usize,
    pub local_optimizations: usize,
    pub refine_iterations: usize,
    pub success: bool,
    pub error: Option<String>,
}

/// Settings of the benchmark.
#[derive(Debug, Clone)]
pub struct PnpBenchConfig {
    pub problems: PathBuf,
    pub modes: Vec<PoseMode>,
    pub threshold_px: f64,
    pub gravity_sigma_deg: f64,
    pub repeats: usize,
    pub limit_per_config: Option<usize>,
    pub seed: u64,
}

/// Runs the benchmark (single-threaded) and returns one record per problem and mode.
pub fn run_pnp_bench(cfg: &PnpBenchConfig) -> Result<Vec<PnpRecord>> {
    let mp = cfg.problems.join("manifest.json");
    let manifest: Manifest =
        serde_json::from_slice(&std::fs::read(&mp).with_context(|| format!("reading {}", mp.display()))?)
            .with_context(|| format!("parsing {}", mp.display()))?;
    let entries: Vec<&ManifestEntry> =
        manifest.problems.iter().filter(|e| cfg.limit_per_config.is_none_or(|k| e.index < k)).collect();
    if entries.is_empty() {
        bail!("{} lists no problems", mp.display());
    }
    let bar = indicatif::ProgressBar::new((entries.len() * cfg.modes.len()) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} {msg} [{elapsed_precise}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut records = Vec::new();
    let mut warmed = false;
    for e in entries {
        let p = load_problem(&cfg.problems, &e.name, e.n, e.outlier_ratio)?;
        for &mode in &cfg.modes {
            let mut opts = AbsolutePoseOptions::with_threshold(mode, cfg.threshold_px);
            opts.ransac.seed = cfg.seed;
            let gravity = Some((p.gravity_prior_cam, cfg.gravity_sigma_deg));
            let run = || estimate_absolute_pose(&p.points2d, &p.points3d, &p.camera, gravity, &opts);
            if !warmed {
                let _ = run(); // untimed warm-up (page faults, caches), as bench_peers.py does
            }
            let mut times = Vec::with_capacity(cfg.repeats);
            let mut result = None;
            for _ in 0..cfg.repeats.max(1) {
                let t0 = Instant::now();
                let r = run();
                times.push(t0.elapsed().as_secs_f64() * 1e3);
                result.get_or_insert(r);
            }
            let ms = median(&times);
            let rec = match result {
                Some(Ok(r)) => {
                    let rot = rotation_angle_deg(&r.pose.rotation_matrix(), &p.r_gt);
                    let pos = (r.pose.centre() - p.c_gt).norm();
                    PnpRecord {
                        name: p.name.clone(),
                        mode: mode.name().into(),
                        n: p.n,
                        outlier_ratio: p.outlier_ratio,
                        ms,
                        rot_err_deg: Some(rot),
                        pos_err_m: Some(pos),
                        inliers: r.stats.num_inliers,
                        trials: r.stats.trials,
                        gravity_rejected: r.stats.gravity_rejected,
                        local_optimizations: r.stats.local_optimizations,
                        refine_iterations: r.stats.refine_iterations,
                        success: rot < SUCCESS_ROT_DEG && pos < SUCCESS_POS_M,
                        error: None,
                    }
                }
                Some(Err(err)) => PnpRecord {
                    name: p.name.clone(),
                    mode: mode.name().into(),
                    n: p.n,
                    outlier_ratio: p.outlier_ratio,
                    ms,
                    rot_err_deg: None,
                    pos_err_m: None,
                    inliers: 0,
                    trials: 0,
                    gravity_rejected: 0,
                    local_optimizations: 0,
                    refine_iterations: 0,
                    success: false,
                    error: Some(err.to_string()),
                },
                None => unreachable!("repeats ≥ 1"),
            };
            records.push(rec);
            bar.set_message(p.name.clone());
            bar.inc(1);
        }
        warmed = true;
    }
    bar.finish_and_clear();
    Ok(records)
}

/// The per-(N, outlier ratio, mode) table as markdown.
pub fn format_table(records: &[PnpRecord], modes: &[PoseMode]) -> String {
    let mut cells: BTreeMap<(usize, u32, usize), Vec<&PnpRecord>> = BTreeMap::new();
    for r in records {
        let mi = modes.iter().position(|m| m.name() == r.mode).unwrap_or(usize::MAX);
        cells.entry((r.n, (r.outlier_ratio * 100.0).round() as u32, mi)).or_default().push(r);
    }
    let mut s = String::from(
        "| N | outl | mode | #prob | median ms | success % | median rot deg | median pos m | mean trials | mean gravity-rejected |\n\
         |---:|---:|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for ((n, o, mi), rs) in &cells {
        let mode = modes.get(*mi).map_or("?", |m| m.name());
        let ms: Vec<f64> = rs.iter().map(|r| r.ms).collect();
        let rot: Vec<f64> = rs.iter().map(|r| r.rot_err_deg.unwrap_or(f64::INFINITY)).collect();
        let pos: Vec<f64> = rs.iter().map(|r| r.pos_err_m.unwrap_or(f64::INFINITY)).collect();
        let k = rs.len() as f64;
        let succ = 100.0 * rs.iter().filter(|r| r.success).count() as f64 / k;
        let trials = rs.iter().map(|r| r.trials as f64).sum::<f64>() / k;
        let rej = rs.iter().map(|r| r.gravity_rejected as f64).sum::<f64>() / k;
        s += &format!(
            "| {n} | {:.2} | {mode} | {} | {:.3} | {succ:.0} | {:.4} | {:.4} | {trials:.0} | {rej:.0} |\n",
            *o as f64 / 100.0,
            rs.len(),
            median(&ms),
            median(&rot),
            median(&pos)
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::rotation::exp_so3;
    use rand::{Rng, SeedableRng};

    /// Writes one problem in gen_pnp.py's format (JSON header + little-endian .bin).
    fn write_problem(dir: &Path, name: &str, n: usize, drop_array: Option<&str>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let r = exp_so3(&Vector3::new(-1.5, 0.1, 0.05));
        let c = Vector3::new(3.0, -2.0, 1.5);
        let t = -r * c;
        let (f, cx, cy) = (900.0, 640.0, 480.0);
        let mut p2 = Vec::new();
        let mut p3 = Vec::new();
        for i in 0..n {
            let (u, v, d): (f64, f64, f64) =
                (rng.random_range(0.0..1280.0), rng.random_range(0.0..960.0), rng.random_range(4.0..40.0));
            let pc = Vector3::new((u - cx) / f * d, (v - cy) / f * d, d);
            p3.extend_from_slice((r.transpose() * (pc - t)).as_slice());
            if i % 2 == 0 {
                p2.extend_from_slice(&[u, v]);
            } else {
                p2.extend_from_slice(&[rng.random_range(0.0..1280.0), rng.random_range(0.0..960.0)]);
            }
        }
        let g = r * Vector3::new(0.0, 0.0, -1.0);
        let arrays: Vec<(&str, Vec<usize>, Vec<f64>)> = vec![
            ("camera_params", vec![4], vec![f, f, cx, cy]),
            ("image_size", vec![2], vec![1280.0, 960.0]),
            ("R_gt", vec![3, 3], r.transpose().as_slice().to_vec()), // row-major
            ("C_gt", vec![3], c.as_slice().to_vec()),
            ("gravity_prior_cam", vec![3], g.as_slice().to_vec()),
            ("points2d", vec![n, 2], p2),
            ("points3d", vec![n, 3], p3),
        ];
        let mut bin = Vec::new();
        let mut layout = Vec::new();
        for (name, shape, vals) in arrays {
            if Some(name) == drop_array {
                continue;
            }
            let offset = bin.len();
            for v in &vals {
                bin.extend_from_slice(&v.to_le_bytes());
            }
            layout.push(serde_json::json!({"name": name, "dtype": "<f8", "shape": shape, "offset": offset,
                                           "nbytes": vals.len() * 8}));
        }
        std::fs::write(dir.join(format!("{name}.bin")), &bin).unwrap();
        let header = serde_json::json!({"format": "pnp_v1", "bin_file": format!("{name}.bin"),
                                        "camera_model": "PINHOLE", "arrays": layout});
        std::fs::write(dir.join(format!("{name}.json")), header.to_string()).unwrap();
        let manifest = serde_json::json!({"problems": [{"name": name, "N": n, "outlier_ratio": 0.5, "index": 0}]});
        std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
    }

    fn config(dir: &Path) -> PnpBenchConfig {
        PnpBenchConfig {
            problems: dir.to_path_buf(),
            modes: PoseMode::ALL.to_vec(),
            threshold_px: 4.0,
            gravity_sigma_deg: 0.5,
            repeats: 1,
            limit_per_config: None,
            seed: 0,
        }
    }

    #[test]
    fn reads_the_gen_pnp_format_and_solves_it() {
        let dir = tempfile::tempdir().unwrap();
        write_problem(dir.path(), "pnp_N0200_o50_i00", 200, None);
        let recs = run_pnp_bench(&config(dir.path())).unwrap();
        assert_eq!(recs.len(), 3);
        for r in &recs {
            assert!(r.success, "{r:?}");
            assert!(r.rot_err_deg.unwrap() < 1e-3 && r.pos_err_m.unwrap() < 1e-3, "{r:?}");
            assert_eq!(r.inliers, 100);
        }
        let table = format_table(&recs, &PoseMode::ALL);
        assert_eq!(table.lines().count(), 2 + 3);
        let json = serde_json::to_value(&recs[0]).unwrap();
        for k in ["name", "mode", "ms", "rot_err_deg", "pos_err_m", "inliers", "trials", "success"] {
            assert!(json.get(k).is_some(), "missing {k}");
        }
    }

    #[test]
    fn malformed_problem_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        write_problem(dir.path(), "p", 50, Some("points3d"));
        let err = run_pnp_bench(&config(dir.path())).unwrap_err().to_string();
        assert!(err.contains("points3d"), "{err}");
        let empty = tempfile::tempdir().unwrap();
        assert!(run_pnp_bench(&config(empty.path())).is_err());
    }
}
