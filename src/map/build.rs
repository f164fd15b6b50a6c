//! The map builder: COLMAP model + reference images → bundle.
//!
//! The paper's "preprocess" step: every reference image goes through XFeat (via the batching
//! queue); each 3D point's descriptor is the re-normalised mean of the dense coarse descriptors
//! bilinearly sampled at its track observations, so query-time matching is a single product
//! of query cells against point descriptors. Per image it also stores pose, centre, principal axis,
//! intrinsics and the observed points (CSR), and a VLAD global descriptor.
//!
//! Results are consumed in image order (a small reorder buffer), so the bundle is bit-reproducible
//! whatever order the worker threads finish in (with `batch = 1`, the default).

use std::collections::{BTreeMap, BTreeSet};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use half::f16;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::bundle::{BundleError, KeypointArrays, MapContents, MapImage, DESCRIPTOR_DIM, NO_POINT};
use super::colmap::{ColmapError, Reconstruction};
use super::georef::{self, AlignReport, GeorefError};
use super::triangulate::{self, MatchConfig, PairConfig, TriangulationError, TriangulationStats};
use super::vlad;
use crate::features::{self, DenseFeatures, FeatureError, FeatureQueue, ImageLimits, Keypoint, KeypointConfig, QueueConfig, RuntimeConfig, XFeat};
use crate::geodesy::Geodetic;
use crate::pose::Camera;

const D: usize = DESCRIPTOR_DIM;

#[derive(Debug, Clone)]
pub enum Georef {
    /// The model is already in ENU about this origin.
    Origin(Geodetic),
    /// Estimate SfM → ENU from EXIF GPS; inlier threshold in metres.
    AlignToGps { threshold_m: f64 },
}

/// Where the map's 3D points come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Triangulate {
    /// The input model's points (COLMAP SIFT), described by dense XFeat samples.
    Colmap,
    /// XFeat keypoints matched across covisible references and triangulated by COLMAP from the
    /// input model's poses; its points are dropped.
    Xfeat,
    /// Both point sets: the XFeat-triangulated points and the input model's.
    Both,
}

impl Triangulate {
    pub fn name(self) -> &'static str {
        match self {
            Triangulate::Colmap => "colmap",
            Triangulate::Xfeat => "xfeat",
            Triangulate::Both => "both",
        }
    }
}

#[derive(Debug, Clone)]
pub struct BuildConfig {
    pub colmap_dir: PathBuf,
    pub images_dir: PathBuf,
    pub georef: Georef,
    /// Image names (as in the COLMAP model) left out of the map.
    pub exclude: Vec<String>,
    pub map_id: String,
    pub name: String,
    pub out: PathBuf,
    /// Network input long side (px).
    pub long_side: u32,
    pub vlad_k: usize,
    pub kmeans_iterations: usize,
    pub kmeans_samples: usize,
    pub seed: u64,
    /// XFeat model; `None` = the project's `models/xfeat/xfeat_dynamic.onnx`.
    pub model: Option<PathBuf>,
    /// Largest inference batch (1 keeps the build bit-reproducible).
    pub batch: usize,
    /// Decode/sample worker threads feeding the queue.
    pub workers: usize,
    pub progress: bool,
    pub triangulate: Triangulate,
    /// Sparse XFeat detection.
    pub keypoints: KeypointConfig,
    /// Network long side of the keypoint detection; 0 = the full image, up to 1600 px. The
    /// stored keypoint and point descriptors are sampled at `long_side` (the query's scale)
    /// whatever this is.
    pub keypoint_long_side: u32,
    pub pairs: PairConfig,
    pub matching: MatchConfig,
    /// A triangulation with fewer points is an error.
    pub min_points: usize,
    /// COLMAP drops observations reprojecting further than this, pixels.
    pub max_reproj_error_px: f64,
}

/// Detection at the full input by default, capped (XFeat was trained near 640; beyond ~1600
/// px its keypoints thin out and the cost grows with the area).
pub const MAX_DETECTION_LONG_SIDE: u32 = 1600;
/// COLMAP's filter on triangulated observations, pixels (COLMAP's own default is 4; 2 keeps
/// the points that reproject within 2 px everywhere, and was even with 4 on the calibration folds).
pub const DEFAULT_MAX_REPROJ_ERROR_PX: f64 = 2.0;

impl BuildConfig {
    /// The network long side keypoints are detected at, for a `width` × `height` reference.
    pub fn detection_long_side(&self, width: u32, height: u32) -> u32 {
        match self.keypoint_long_side {
            0 => width.max(height).min(MAX_DETECTION_LONG_SIDE),
            s => s,
        }
    }

    pub fn new(colmap_dir: PathBuf, images_dir: PathBuf, georef: Georef, map_id: String, out: PathBuf) -> Self {
        BuildConfig {
            colmap_dir,
            images_dir,
            georef,
            exclude: Vec::new(),
            name: map_id.clone(),
            map_id,
            out,
            long_side: features::DEFAULT_LONG_SIDE,
            vlad_k: 64,
            kmeans_iterations: 25,
            kmeans_samples: 100_000,
            seed: 0,
            model: None,
            batch: 1,
            workers: 2,
            progress: true,
            triangulate: Triangulate::Colmap,
            keypoints: KeypointConfig::default(),
            keypoint_long_side: 0,
            pairs: PairConfig::default(),
            matching: MatchConfig::default(),
            min_points: 100,
            max_reproj_error_px: DEFAULT_MAX_REPROJ_ERROR_PX,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    Colmap(#[from] ColmapError),
    #[error(transparent)]
    Georef(#[from] GeorefError),
    #[error(transparent)]
    Bundle(#[from] BundleError),
    #[error("feature network: {0}")]
    Features(#[from] FeatureError),
    #[error("{path}: reference image listed in the COLMAP model is missing from --images ({dir})")]
    MissingImage { path: PathBuf, dir: PathBuf },
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {what}")]
    Image { path: PathBuf, what: String },
    #[error("--exclude names {name:?}, which is not an image of the COLMAP model")]
    UnknownExclude { name: String },
    #[error("invalid build: {0}")]
    Invalid(String),
    #[error(transparent)]
    Triangulation(#[from] TriangulationError),
}

#[derive(Debug, Clone, Serialize)]
pub struct BuildSummary {
    pub triangulate: Triangulate,
    pub num_images: usize,
    pub num_excluded: usize,
    pub num_points: usize,
    pub num_points_dropped: usize,
    pub num_observations: usize,
    pub num_keypoints: usize,
    pub extract_s: f64,
    pub images_per_second: f64,
    pub mean_inference_ms: f64,
    pub kmeans_s: f64,
    pub triangulation_s: f64,
    pub total_s: f64,
    /// Share of observations whose point descriptor's best cell in the image's own dense map lies
    /// within one cell of the observation.
    pub self_consistency: f64,
    pub align: Option<AlignReport>,
    pub triangulation: Option<TriangulationStats>,
    /// Problems that did not stop the build (references without keypoints or overlap).
    pub warnings: Vec<String>,
}

pub(crate) fn bar(show: bool, len: u64, msg: &'static str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    pb.set_style(ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} {per_sec} eta {eta}").unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> "));
    pb.set_message(msg);
    pb
}

/// One observation of a kept point in a kept image.
struct Obs {
    point: u32,
    xy: [f64; 2],
}

/// Removes excluded images, their observations, and points left with < 2 observations.
/// Returns the number of points dropped.
fn apply_exclude(rec: &mut Reconstruction, exclude: &[String]) -> Result<usize, BuildError> {
    let names: BTreeMap<&str, u32> = rec.images.values().map(|i| (i.name.as_str(), i.id)).collect();
    let mut drop_ids = BTreeSet::new();
    for n in exclude {
        let id = names.get(n.as_str()).ok_or_else(|| BuildError::UnknownExclude { name: n.clone() })?;
        drop_ids.insert(*id);
    }
    for id in &drop_ids {
        rec.images.remove(id);
    }
    let before = rec.points.len();
    for p in rec.points.values_mut() {
        p.track.retain(|t| !drop_ids.contains(&t.image_id));
    }
    let gone: Vec<u64> = rec.points.iter().filter(|(_, p)| p.track.len() < 2).map(|(&id, _)| id).collect();
    for id in &gone {
        rec.points.remove(id);
    }
    for img in rec.images.values_mut() {
        for p in &mut img.points2d {
            if p.point3d_id.is_some_and(|id| !rec.points.contains_key(&id)) {
                p.point3d_id = None;
            }
        }
    }
    rec.validate()?;
    Ok(before - rec.points.len())
}

/// What a worker hands back for one image.
struct Extracted {
    index: usize,
    keypoints: Vec<Keypoint>,
    /// Descriptors at the detection resolution, for matching the references (xfeat only).
    match_descriptors: Vec<[f32; D]>,
    dense: DenseFeatures,
    inference_ms: f64,
}

pub fn file_sha256(path: &Path) -> Result<String, BuildError> {
    let mut f = std::fs::File::open(path).map_err(|source| BuildError::Io { path: path.to_path_buf(), source })?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|source| BuildError::Io { path: path.to_path_buf(), source })?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// (byte offset, cells_w, cells_h, scale_x, scale_y) of one image's block.
type SpillEntry = (u64, usize, usize, f64, f64);

/// Dense descriptors of every image, spilled to a scratch file as f16 (they are needed again after
/// the codebook is trained, and do not fit in memory for large maps). Removed on drop.
struct Spill {
    path: PathBuf,
    file: std::fs::File,
    index: Vec<Option<SpillEntry>>,
    len: u64,
}

impl Spill {
    fn new(dir: &Path, n: usize) -> Result<Self, BuildError> {
        let path = dir.join(".dense-spill.tmp");
        let file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(true).open(&path).map_err(|source| BuildError::Io { path: path.clone(), source })?;
        Ok(Spill { path, file, index: vec![None; n], len: 0 })
    }
    fn put(&mut self, i: usize, f: &DenseFeatures) -> Result<(), BuildError> {
        let bytes: Vec<u8> = f.descriptors.iter().flat_map(|&v| f16::from_f32(v).to_bits().to_le_bytes()).collect();
        self.file.write_all(&bytes).map_err(|source| BuildError::Io { path: self.path.clone(), source })?;
        self.index[i] = Some((self.len, f.cells_w, f.cells_h, f.scale_x, f.scale_y));
        self.len += bytes.len() as u64;
        Ok(())
    }
    /// (descriptors as f32, cells_w, cells_h, scale_x, scale_y).
    fn get(&mut self, i: usize) -> Result<(Vec<f32>, usize, usize, f64, f64), BuildError> {
        let (off, w, h, sx, sy) = self.index[i].ok_or_else(|| BuildError::Invalid(format!("no features for image {i}")))?;
        let mut bytes = vec![0u8; w * h * D * 2];
        let io = |source| BuildError::Io { path: self.path.clone(), source };
        self.file.seek(SeekFrom::Start(off)).map_err(io)?;
        self.file.read_exact(&mut bytes).map_err(|source| BuildError::Io { path: self.path.clone(), source })?;
        let v = bytes.chunks_exact(2).map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()).collect();
        Ok((v, w, h, sx, sy))
    }
}

impl Drop for Spill {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Builds the bundle described by `cfg`.
pub fn build_map(cfg: &BuildConfig) -> Result<BuildSummary, BuildError> {
    let t0 = Instant::now();
    if cfg.long_side < 32 || cfg.vlad_k == 0 || cfg.batch == 0 || cfg.workers == 0 || cfg.keypoints.max_keypoints == 0 {
        return Err(BuildError::Invalid("long_side ≥ 32, vlad_k ≥ 1, batch ≥ 1, workers ≥ 1 and max_keypoints ≥ 1 are required".into()));
    }
    if !super::bundle::valid_map_id(&cfg.map_id) {
        return Err(BuildError::Invalid(format!("map id {:?} must match [a-z0-9_-]{{1,64}}", cfg.map_id)));
    }
    let mut rec = Reconstruction::read(&cfg.colmap_dir)?;
    let num_points_in = rec.points.len();
    let dropped = apply_exclude(&mut rec, &cfg.exclude)?;
    if rec.images.is_empty() || (cfg.triangulate == Triangulate::Colmap && rec.points.is_empty()) {
        return Err(BuildError::Invalid("no images or no points left after --exclude".into()));
    }
    // Every reference image must be present before any heavy work starts.
    for img in rec.images.values() {
        let p = cfg.images_dir.join(&img.name);
        if !p.is_file() {
            return Err(BuildError::MissingImage { path: p, dir: cfg.images_dir.clone() });
        }
    }
    if cfg.triangulate != Triangulate::Colmap {
        // Fail before the feature pass when the engine is not there.
        triangulate::engine::Colmap::find()?;
    }
    let (origin, align) = match &cfg.georef {
        Georef::Origin(g) => (*g, None),
        Georef::AlignToGps { threshold_m } => {
            let (o, _, report) = georef::align_to_gps(&mut rec, &cfg.images_dir, *threshold_m, cfg.seed)?;
            tracing::info!(inliers = report.num_inliers, rmse_m = report.inlier_rmse_m, max_m = report.max_m, "aligned to EXIF GPS");
            (o, Some(report))
        }
    };

    // Stable order: images by name, points by COLMAP id.
    let mut imgs: Vec<_> = rec.images.values().collect();
    imgs.sort_by(|a, b| a.name.cmp(&b.name));
    let point_index: BTreeMap<u64, u32> = rec.points.keys().enumerate().map(|(i, &id)| (id, i as u32)).collect();
    let cam_index: BTreeMap<u32, usize> = rec.cameras.keys().enumerate().map(|(i, &id)| (id, i)).collect();
    let cameras: Vec<Camera> = rec
        .cameras
        .values()
        .map(|c| {
            Ok(Camera {
                model: c.model,
                width: u32::try_from(c.width).map_err(|_| BuildError::Invalid(format!("camera {} width", c.id)))?,
                height: u32::try_from(c.height).map_err(|_| BuildError::Invalid(format!("camera {} height", c.id)))?,
                params: c.params.clone(),
            })
        })
        .collect::<Result<_, BuildError>>()?;
    let mut images = Vec::with_capacity(imgs.len());
    // The input model's observations: the keypoints of `--triangulate colmap`.
    let mut obs: Vec<Vec<Obs>> = Vec::with_capacity(imgs.len());
    for img in &imgs {
        let q = nalgebra::Quaternion::new(img.qvec[0], img.qvec[1], img.qvec[2], img.qvec[3]);
        images.push(MapImage::new(img.id, img.name.clone(), cam_index[&img.camera_id], UnitQuaternion::new_normalize(q), Vector3::from(img.tvec)));
        let mut o: Vec<Obs> = match cfg.triangulate {
            Triangulate::Colmap | Triangulate::Both => img.points2d.iter().filter_map(|p| p.point3d_id.map(|id| Obs { point: point_index[&id], xy: p.xy })).collect(),
            Triangulate::Xfeat => Vec::new(),
        };
        o.sort_by_key(|o| o.point);
        obs.push(o);
    }
    let n = images.len();
    let mut warnings = Vec::new();

    // ---- Phase 1: features through the queue: keypoints per image, spill of the dense maps.
    let model_path = match &cfg.model {
        Some(m) => m.clone(),
        None => features::xfeat::default_model_path()?,
    };
    let feature_model_sha256 = file_sha256(&model_path)?;
    let xfeat = XFeat::load(&model_path, &RuntimeConfig::default())?;
    let queue = FeatureQueue::start(xfeat, QueueConfig { max_batch: cfg.batch, max_wait: std::time::Duration::from_millis(if cfg.batch > 1 { 20 } else { 0 }), capacity: 2 * cfg.workers.max(cfg.batch) + 2 })?;
    std::fs::create_dir_all(&cfg.out).map_err(|source| BuildError::Io { path: cfg.out.clone(), source })?;
    let mut spill = Spill::new(&cfg.out, n)?;
    let mut keypoints: Vec<Vec<Keypoint>> = Vec::with_capacity(n);
    let mut match_descriptors: Vec<Vec<[f32; D]>> = Vec::with_capacity(n);
    let mut samples: Vec<f32> = Vec::new();
    let per_image_samples = (cfg.kmeans_samples / n).max(cfg.vlad_k.div_ceil(n).max(1));
    let pb = bar(cfg.progress, n as u64, "features");
    let t_extract = Instant::now();
    let mut inference_ms = 0.0;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let (tx, rx) = crossbeam_channel::bounded::<Result<Extracted, BuildError>>(cfg.workers * 2);
    let result: Result<(), BuildError> = std::thread::scope(|s| {
        for _ in 0..cfg.workers {
            let (tx, queue, next, imgs, obs, cameras, images) = (tx.clone(), queue.clone(), &next, &imgs, &obs, &cameras, &images);
            s.spawn(move || loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= imgs.len() {
                    break;
                }
                let r = extract_one(cfg, &queue, i, &imgs[i].name, &cameras[images[i].camera], &obs[i]);
                let failed = r.is_err();
                if tx.send(r).is_err() || failed {
                    break;
                }
            });
        }
        drop(tx);
        // Owned here so an early error return drops it and unblocks the workers' sends.
        let rx = rx;
        // Consume strictly in image order.
        let mut pending: BTreeMap<usize, Extracted> = BTreeMap::new();
        for r in rx.iter() {
            let e = r?;
            pending.insert(e.index, e);
            while let Some(e) = pending.remove(&keypoints.len()) {
                inference_ms += e.inference_ms;
                let cells = e.dense.cells_w * e.dense.cells_h;
                let stride = (cells / per_image_samples).max(1);
                for c in (0..cells).step_by(stride).take(per_image_samples) {
                    samples.extend_from_slice(&e.dense.descriptors[c * D..(c + 1) * D]);
                }
                spill.put(e.index, &e.dense)?;
                if e.keypoints.is_empty() && cfg.triangulate == Triangulate::Xfeat {
                    warnings.push(format!("{}: XFeat found no keypoints (a black or blank image?); it observes no point", images[e.index].name));
                }
                keypoints.push(e.keypoints);
                match_descriptors.push(e.match_descriptors);
                pb.inc(1);
            }
        }
        if keypoints.len() != n {
            return Err(BuildError::Invalid(format!("feature extraction stopped after {} of {n} images", keypoints.len())));
        }
        Ok(())
    });
    result?;
    pb.finish_and_clear();
    let extract_s = t_extract.elapsed().as_secs_f64();
    drop(queue);

    // ---- Phase 2: codebook and VLAD (pairs are ranked by it).
    let t_km = Instant::now();
    if samples.len() / D < cfg.vlad_k {
        return Err(BuildError::Invalid(format!("only {} descriptors to train k = {} clusters", samples.len() / D, cfg.vlad_k)));
    }
    let spinner = if cfg.progress { ProgressBar::new_spinner() } else { ProgressBar::hidden() };
    spinner.set_message(format!("k-means: k = {} on {} descriptors", cfg.vlad_k, samples.len() / D));
    spinner.enable_steady_tick(std::time::Duration::from_millis(200));
    let centroids = vlad::kmeans(&samples, cfg.vlad_k, cfg.kmeans_iterations, cfg.seed);
    spinner.finish_and_clear();
    drop(samples);
    let kmeans_s = t_km.elapsed().as_secs_f64();
    let pb = bar(cfg.progress, n as u64, "vlad");
    let mut global = Vec::with_capacity(n);
    for i in 0..n {
        global.push(vlad::encode(&centroids, &spill.get(i)?.0));
        pb.inc(1);
    }
    pb.finish_and_clear();

    // ---- Phase 3: tracks: which 3D point each keypoint observes.
    let t_tri = Instant::now();
    let (points, tri_stats) = match cfg.triangulate {
        Triangulate::Colmap => {
            let pts: Vec<Track> = rec.points.values().map(|p| Track { xyz: p.xyz, rgb: p.rgb }).collect();
            let kp_point: Vec<Vec<u32>> = obs.iter().map(|o| o.iter().map(|o| o.point).collect()).collect();
            ((pts, kp_point), None)
        }
        Triangulate::Xfeat | Triangulate::Both => {
            let refs: Vec<triangulate::Reference> = imgs
                .iter()
                .enumerate()
                .map(|(i, img)| triangulate::Reference { image: &images[i], camera: &cameras[images[i].camera], camera_id: img.camera_id, keypoints: &keypoints[i][..match_descriptors[i].len()], match_descriptors: &match_descriptors[i], global: &global[i] })
                .collect();
            let tcfg = triangulate::TriangulationConfig {
                pairs: cfg.pairs,
                matching: cfg.matching,
                min_points: cfg.min_points,
                max_reproj_error_px: cfg.max_reproj_error_px,
                threads: 1,
                seed: cfg.seed,
                work_dir: cfg.out.join(".triangulation"),
                images_dir: cfg.images_dir.clone(),
                progress: cfg.progress,
            };
            let (tri, stats) = triangulate::triangulate(&rec, &refs, &tcfg)?;
            let mut kp_point: Vec<Vec<u32>> = keypoints.iter().map(|k| vec![NO_POINT; k.len()]).collect();
            for (q, p) in tri.iter().enumerate() {
                for &(i, k) in &p.track {
                    kp_point[i as usize][k as usize] = q as u32;
                }
            }
            warnings.extend(stats.warnings.iter().cloned());
            let base = tri.len() as u32;
            let mut tracks: Vec<Track> = tri.into_iter().map(|p| Track { xyz: p.xyz, rgb: p.rgb }).collect();
            if cfg.triangulate == Triangulate::Both {
                tracks.extend(rec.points.values().map(|p| Track { xyz: p.xyz, rgb: p.rgb }));
                for (i, o) in obs.iter().enumerate() {
                    let m = match_descriptors[i].len();
                    for (k, o) in o.iter().enumerate() {
                        kp_point[i][m + k] = base + o.point;
                    }
                }
            }
            ((tracks, kp_point), Some(stats))
        }
    };
    let (tracks, kp_point) = points;
    let triangulation_s = t_tri.elapsed().as_secs_f64();
    let p = tracks.len();

    // ---- Phase 4: point descriptors = re-normalised mean of their keypoints' descriptors.
    let mut sums = vec![0f32; p * D];
    for (kps, pts) in keypoints.iter().zip(&kp_point) {
        for (k, &q) in kps.iter().zip(pts) {
            if q != NO_POINT {
                sums[q as usize * D..(q as usize + 1) * D].iter_mut().zip(&k.descriptor).for_each(|(a, v)| *a += v);
            }
        }
    }
    let mut point_descriptors = Vec::with_capacity(p * D);
    for (i, row) in sums.chunks_exact_mut(D).enumerate() {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        if !(norm > 1e-6 && norm.is_finite()) {
            return Err(BuildError::Invalid(format!("point {i}: its sampled descriptors cancel out (zero mean)")));
        }
        point_descriptors.extend(row.iter().map(|v| f16::from_f32(v / norm)));
    }
    drop(sums);
    let pd32: Vec<f32> = point_descriptors.iter().map(|v| v.to_f32()).collect();

    let mut offsets = vec![0u64];
    let mut ids = Vec::new();
    let mut kp = KeypointArrays { offsets: vec![0], ..Default::default() };
    let (mut consistent, mut total) = (0usize, 0usize);
    for i in 0..n {
        let mut row: Vec<u32> = kp_point[i].iter().copied().filter(|&q| q != NO_POINT).collect();
        row.sort_unstable();
        ids.extend_from_slice(&row);
        offsets.push(ids.len() as u64);
        for (k, &q) in keypoints[i].iter().zip(&kp_point[i]) {
            kp.xy.push([k.xy[0] as f32, k.xy[1] as f32]);
            kp.descriptors.extend(k.descriptor.iter().map(|&v| f16::from_f32(v)));
            kp.scores.push(k.score.clamp(0.0, 1.0));
            kp.points.push(q);
        }
        kp.offsets.push(kp.xy.len() as u64);
        let (c, t) = self_consistency(&mut spill, i, &keypoints[i], &kp_point[i], &pd32)?;
        (consistent, total) = (consistent + c, total + t);
    }
    drop(spill);
    let mut num_obs = vec![0u32; p];
    ids.iter().for_each(|&i| num_obs[i as usize] += 1);
    if let Some(q) = num_obs.iter().position(|&c| c < 2) {
        return Err(BuildError::Invalid(format!("point {q} has {} observation(s); every point needs two", num_obs[q])));
    }
    let point_xyz: Vec<[f32; 3]> = tracks.iter().map(|p| [p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32]).collect();
    let point_rgb: Vec<[u8; 3]> = tracks.iter().map(|p| p.rgb).collect();

    let images_per_second = n as f64 / extract_s.max(1e-9);
    let self_consistency = if total > 0 { consistent as f64 / total as f64 } else { 0.0 };
    let mut summary = BuildSummary {
        triangulate: cfg.triangulate,
        num_images: n,
        num_excluded: cfg.exclude.len(),
        num_points: p,
        num_points_dropped: dropped,
        num_observations: ids.len(),
        num_keypoints: kp.xy.len(),
        extract_s,
        images_per_second,
        mean_inference_ms: inference_ms / n as f64,
        kmeans_s,
        triangulation_s,
        total_s: 0.0,
        self_consistency,
        align: align.clone(),
        triangulation: tri_stats.clone(),
        warnings: warnings.clone(),
    };
    let mut excluded = cfg.exclude.clone();
    excluded.sort();
    let build = serde_json::json!({
        "tool": format!("sensloc {}", env!("CARGO_PKG_VERSION")),
        "triangulate": cfg.triangulate.name(),
        "source_points": num_points_in,
        "excluded_images": excluded,
        "georeference": match &cfg.georef { Georef::Origin(_) => serde_json::json!({"method": "origin"}), Georef::AlignToGps { threshold_m } => serde_json::json!({"method": "align_to_gps", "threshold_m": threshold_m, "report": align}) },
        "long_side": cfg.long_side,
        "keypoints": {"detection_long_side": if cfg.keypoint_long_side == 0 { serde_json::json!(format!("full image, at most {MAX_DETECTION_LONG_SIDE}")) } else { cfg.keypoint_long_side.into() }, "descriptor_long_side": cfg.long_side, "max_keypoints": cfg.keypoints.max_keypoints, "threshold": cfg.keypoints.threshold, "nms_window": 2 * cfg.keypoints.nms_radius + 1},
        "triangulation": tri_stats.as_ref().map(|s| serde_json::json!({
            "engine": "colmap point_triangulator (poses and cameras fixed)",
            "pairs": {"per_image": cfg.pairs.per_image, "max_distance_m": cfg.pairs.max_distance_m, "max_axis_angle_deg": cfg.pairs.max_axis_angle_deg},
            "matching": {"method": cfg.matching.matcher.name(), "glue_keypoints": cfg.matching.glue_keypoints, "glue_min_score": cfg.matching.glue_min_score, "min_similarity": cfg.matching.min_similarity, "max_epipolar_px": cfg.matching.max_epipolar_px, "min_inliers": cfg.matching.min_inliers}, "max_reproj_error_px": cfg.max_reproj_error_px,
            "stats": s,
        })),
        "vlad": {"k": cfg.vlad_k, "kmeans_iterations": cfg.kmeans_iterations, "kmeans_samples": cfg.kmeans_samples, "normalisation": "ssr+intra+l2", "input": "all dense coarse cells"},
        "seed": cfg.seed,
        "batch": cfg.batch,
        "self_consistency": self_consistency,
        "warnings": warnings,
    });
    let image_global = global.iter().flat_map(|g| g.iter().map(|&v| f16::from_f32(v))).collect();
    let contents = MapContents {
        map_id: cfg.map_id.clone(),
        name: cfg.name.clone(),
        origin,
        cameras,
        images,
        image_point_offsets: offsets,
        image_point_ids: ids,
        point_xyz,
        point_descriptors,
        point_num_obs: num_obs,
        point_rgb,
        vlad_centroids: centroids,
        image_global,
        feature_model_sha256,
        build,
        keypoints: Some(kp),
    };
    contents.write(&cfg.out)?;
    summary.total_s = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// A 3D point of the map before its descriptor is known.
struct Track {
    xyz: [f64; 3],
    rgb: [u8; 3],
}

/// Self-consistency of image `i`: of its keypoints that observe a point, how many find that
/// point's descriptor best matched within one cell of themselves in the image's own dense map.
fn self_consistency(spill: &mut Spill, i: usize, kps: &[Keypoint], pts: &[u32], pd32: &[f32]) -> Result<(usize, usize), BuildError> {
    let observed: Vec<(&Keypoint, u32)> = kps.iter().zip(pts).filter(|(_, &q)| q != NO_POINT).map(|(k, &q)| (k, q)).collect();
    if observed.is_empty() {
        return Ok((0, 0));
    }
    let (dense, w, h, sx, sy) = spill.get(i)?;
    let od: Vec<f32> = observed.iter().flat_map(|&(_, q)| pd32[q as usize * D..(q as usize + 1) * D].iter().copied()).collect();
    let sim = faer::MatRef::from_row_major_slice(&dense, w * h, D) * faer::MatRef::from_row_major_slice(&od, observed.len(), D).transpose();
    let mut consistent = 0;
    for (j, (k, _)) in observed.iter().enumerate() {
        let best = (0..w * h).max_by(|&a, &b| sim[(a, j)].total_cmp(&sim[(b, j)])).unwrap_or(0);
        let (bc, br) = ((best % w) as f64, (best / w) as f64);
        let (oc, or) = ((k.xy[0] / sx / 8.0).floor(), (k.xy[1] / sy / 8.0).floor());
        if (bc - oc).abs() <= 1.0 && (br - or).abs() <= 1.0 {
            consistent += 1;
        }
    }
    Ok((consistent, observed.len()))
}

/// Decode → check size → preprocess → queue → keypoints: XFeat's own (`--triangulate xfeat`)
/// or the input model's observations (`colmap`), described by the dense map either way.
fn extract_one(cfg: &BuildConfig, queue: &FeatureQueue, index: usize, name: &str, cam: &Camera, obs: &[Obs]) -> Result<Extracted, BuildError> {
    let path = cfg.images_dir.join(name);
    let bytes = std::fs::read(&path).map_err(|source| BuildError::Io { path: path.clone(), source })?;
    let img = features::decode_image(&bytes, &ImageLimits::default()).map_err(|e| BuildError::Image { path: path.clone(), what: e.to_string() })?;
    if (img.width, img.height) != (cam.width, cam.height) {
        return Err(BuildError::Image {
            path,
            what: format!("upright image is {}x{} but its COLMAP camera is {}x{} (EXIF rotation or a different file?)", img.width, img.height, cam.width, cam.height),
        });
    }
    let input = features::preprocess(&img, cfg.long_side);
    let ex = queue.extract(input)?;
    let f = &ex.features;
    let mut inference_ms = ex.inference_ms;
    // The input model's observations as keypoints, described by the dense map.
    let at_observations = || obs.iter().map(|o| Keypoint { xy: o.xy, score: features::keypoints::heat_at(f, o.xy) * f.sample_reliability(o.xy), descriptor: f.sample_descriptor(o.xy) });
    let (keypoints, match_descriptors) = match cfg.triangulate {
        Triangulate::Xfeat | Triangulate::Both => {
            let side = cfg.detection_long_side(img.width, img.height);
            let mut kps = if side == cfg.long_side {
                features::keypoints::detect(f, &cfg.keypoints)
            } else {
                let hi = queue.extract(features::preprocess(&img, side))?;
                inference_ms += hi.inference_ms;
                features::keypoints::detect(&hi.features, &cfg.keypoints)
            };
            let matching = kps.iter().map(|k| k.descriptor).collect();
            // Stored descriptors at the query's scale: XFeat's are not scale-invariant.
            if side != cfg.long_side {
                for k in &mut kps {
                    k.descriptor = f.sample_descriptor(k.xy);
                }
            }
            if cfg.triangulate == Triangulate::Both {
                kps.extend(at_observations());
            }
            (kps, matching)
        }
        Triangulate::Colmap => {
            (at_observations().collect(), Vec::new())
        }
    };
    Ok(Extracted { index, keypoints, match_descriptors, dense: ex.features, inference_ms })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::bundle::{LoadOptions, Map};

    fn lund() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/lund")
    }

    fn lund_origin() -> Georef {
        Georef::Origin(Geodetic::new(55.698166666666665, 13.195388888888889, 37.0).unwrap())
    }

    const HELD_OUT: [&str; 5] = ["03.jpg", "09.jpg", "15.jpg", "21.jpg", "27.jpg"];

    /// Builds lund (network included) and checks the paper's preprocessing is self-consistent:
    /// a point's averaged descriptor finds its own observation's cell (±1) in the image's dense map.
    #[test]
    fn lund_build_is_self_consistent_and_excludes_queries() {
        let out = tempfile::tempdir().unwrap();
        let mut cfg = BuildConfig::new(lund().join("colmap"), lund().join("images"), lund_origin(), "lund".into(), out.path().to_path_buf());
        cfg.exclude = HELD_OUT.iter().map(|s| s.to_string()).collect();
        cfg.kmeans_samples = 20_000;
        cfg.progress = false;
        let s = build_map(&cfg).unwrap();
        assert_eq!(s.num_images, 24);
        assert!(s.self_consistency >= 0.8, "self-consistency {}", s.self_consistency);
        let map = Map::load(out.path(), &LoadOptions::default()).unwrap();
        assert_eq!((map.num_images(), map.num_points(), map.num_observations()), (24, s.num_points, s.num_observations));
        assert!(map.images().iter().all(|i| !HELD_OUT.contains(&i.name.as_str())));
        assert!(map.point_num_obs().iter().all(|&n| n >= 2), "points left with < 2 observations are dropped");
        // Global descriptors: an image is most similar to itself, and neighbours along the walk
        // are more similar than the far end of it.
        let g = |i: usize| map.global_descriptor(i).iter().map(|v| v.to_f32()).collect::<Vec<f32>>();
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        assert!((dot(&g(0), &g(0)) - 1.0).abs() < 1e-2);
        assert!(dot(&g(0), &g(1)) > dot(&g(0), &g(23)), "{} vs {}", dot(&g(0), &g(1)), dot(&g(0), &g(23)));
    }

    /// The input model restricted to `keep` (everything else excluded).
    fn keep_only(cfg: &mut BuildConfig, keep: &[&str]) {
        cfg.exclude = (1..=29).map(|i| format!("{i:02}.jpg")).filter(|n| !keep.contains(&n.as_str())).collect();
    }

    fn xfeat_cfg(out: &Path) -> BuildConfig {
        let mut cfg = BuildConfig::new(lund().join("colmap"), lund().join("images"), lund_origin(), "lund".into(), out.to_path_buf());
        cfg.triangulate = Triangulate::Xfeat;
        cfg.kmeans_samples = 20_000;
        cfg.progress = false;
        cfg
    }

    /// XFeat keypoints re-triangulated by the real COLMAP from lund's poses: the points are
    /// geometrically right (≥ 90 % reproject within 2 px in every image of their track), every
    /// triangulated keypoint is in the bundle, and the build is deterministic for a seed.
    #[test]
    fn lund_xfeat_triangulation_reprojects_and_is_deterministic() {
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let mut cfg = xfeat_cfg(a.path());
        cfg.exclude = HELD_OUT.iter().map(|s| s.to_string()).collect();
        let s = build_map(&cfg).unwrap();
        let t = s.triangulation.as_ref().unwrap();
        assert!(s.num_points >= 1000 && t.pairs_verified >= 24, "{s:?}");
        assert!(!s.warnings.iter().any(|w| w.contains("no keypoints")), "{:?}", s.warnings);
        let map = Map::load(a.path(), &LoadOptions::default()).unwrap();
        assert!(map.has_keypoints());
        assert_eq!(map.manifest().build["triangulate"], "xfeat");
        let mut good = 0;
        let mut worst = Vec::new();
        for q in 0..map.num_points() {
            let x = map.point_position(q);
            let mut max_err: f64 = 0.0;
            for i in 0..map.num_images() {
                let k = map.image_keypoints(i).unwrap();
                for j in (0..k.len()).filter(|&j| k.points[j] == q as u32) {
                    let im = &map.images()[i];
                    let px = map.camera_of(i).project(&(im.rotation * x + im.translation)).map_or(f64::INFINITY, |p| (p - nalgebra::Vector2::new(k.xy[j][0] as f64, k.xy[j][1] as f64)).norm());
                    max_err = max_err.max(px);
                }
            }
            worst.push(max_err);
            good += (max_err <= 2.0) as usize;
        }
        let share = good as f64 / map.num_points() as f64;
        assert!(share >= 0.9, "{:.1} % of points reproject within 2 px in every image of their track", 100.0 * share);
        // Same seed, same bundle, bit for bit.
        cfg.out = b.path().to_path_buf();
        build_map(&cfg).unwrap();
        let files = |d: &Path| crate::map::bundle::read_manifest(d).unwrap().files;
        assert_eq!(files(a.path()), files(b.path()), "two builds with one seed differ");
    }

    /// LighterGlue pair matching on a stretch of lund: a larger share of its matches agrees
    /// with the known epipolar geometry than of mutual nearest neighbours' (on the full lund
    /// folds, 71 % against 44 %), and the build records which matcher made the map.
    #[test]
    fn lund_lighterglue_pairs_are_more_often_epipolar_consistent_than_mnn() {
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let build = |out: &Path, matcher| {
            let mut cfg = xfeat_cfg(out);
            keep_only(&mut cfg, &["05.jpg", "06.jpg", "07.jpg", "08.jpg", "10.jpg", "11.jpg"]);
            cfg.vlad_k = 8;
            cfg.matching.matcher = matcher;
            build_map(&cfg).unwrap()
        };
        let share = |s: &BuildSummary| {
            let t = s.triangulation.as_ref().unwrap();
            t.verified_matches as f64 / t.raw_matches.max(1) as f64
        };
        let mnn = build(a.path(), triangulate::PairMatcher::Mnn);
        let glue = build(b.path(), triangulate::PairMatcher::LighterGlue);
        assert!(share(&glue) > share(&mnn) + 0.1, "epipolar-consistent share: lighterglue {:.2} vs mnn {:.2}", share(&glue), share(&mnn));
        assert!(glue.num_points >= 300, "{} points", glue.num_points);
        let m = Map::load(b.path(), &LoadOptions::default()).unwrap();
        assert_eq!(m.manifest().build["triangulation"]["matching"]["method"], "lighterglue");
    }

    /// `both` keeps every point of the input model, with its observations, beside the
    /// XFeat-triangulated ones: the same two builds' points and observations, added.
    #[test]
    fn both_keeps_the_model_points_beside_the_xfeat_ones() {
        let keep = ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "10.jpg", "11.jpg"];
        let build = |how| {
            let out = tempfile::tempdir().unwrap();
            let mut cfg = xfeat_cfg(out.path());
            cfg.triangulate = how;
            keep_only(&mut cfg, &keep);
            cfg.vlad_k = 8;
            let s = build_map(&cfg).unwrap();
            let map = Map::load(out.path(), &LoadOptions::default()).unwrap();
            assert_eq!(map.manifest().build["triangulate"], how.name());
            (s.num_points, s.num_observations, map)
        };
        let (colmap, xfeat, (np, no, both)) = (build(Triangulate::Colmap), build(Triangulate::Xfeat), build(Triangulate::Both));
        assert!(colmap.0 >= 100 && xfeat.0 >= 100, "{} and {} points", colmap.0, xfeat.0);
        assert_eq!((np, no), (colmap.0 + xfeat.0, colmap.1 + xfeat.1));
        // Each reference's keypoints: its XFeat ones, then the model's observations, which see
        // the model's points (numbered after the XFeat ones).
        for i in 0..both.num_images() {
            let k = both.image_keypoints(i).unwrap();
            let model = k.points.iter().filter(|&&p| p != crate::map::bundle::NO_POINT && p as usize >= xfeat.0).count();
            assert_eq!(model, colmap.2.image_points(i).len(), "reference {i}");
        }
    }

    /// A black reference yields no keypoints: a warning in the summary, not a failure; its
    /// pairs have no overlap, also reported.
    #[test]
    fn black_reference_is_a_warning() {
        let imgs = tempfile::tempdir().unwrap();
        let keep = ["05.jpg", "06.jpg", "07.jpg", "08.jpg", "10.jpg", "11.jpg"];
        for n in keep {
            std::fs::copy(lund().join("images").join(n), imgs.path().join(n)).unwrap();
        }
        image::RgbImage::new(1024, 768).save(imgs.path().join("07.jpg")).unwrap();
        let out = tempfile::tempdir().unwrap();
        let mut cfg = xfeat_cfg(out.path());
        cfg.images_dir = imgs.path().to_path_buf();
        keep_only(&mut cfg, &keep);
        let s = build_map(&cfg).unwrap();
        assert!(s.warnings.iter().any(|w| w.contains("07.jpg: XFeat found no keypoints")), "{:?}", s.warnings);
        assert!(s.warnings.iter().any(|w| w.contains("without") || w.contains("no overlap")), "{:?}", s.warnings);
        let map = Map::load(out.path(), &LoadOptions::default()).unwrap();
        let black = map.images().iter().position(|i| i.name == "07.jpg").unwrap();
        assert!(map.image_points(black).is_empty() && map.num_points() >= 100);
        assert_eq!(map.manifest().build["warnings"].as_array().unwrap().len(), s.warnings.len());
    }

    #[test]
    fn too_few_triangulated_points_is_an_error() {
        let out = tempfile::tempdir().unwrap();
        let mut cfg = xfeat_cfg(out.path());
        keep_only(&mut cfg, &["05.jpg", "06.jpg", "07.jpg"]);
        cfg.min_points = 1_000_000;
        let e = build_map(&cfg).unwrap_err().to_string();
        assert!(e.contains("fewer than the 1000000 a usable map needs") && e.contains("pairs verified"), "{e}");
        assert!(!out.path().join("manifest.json").exists(), "no map written");
    }

    #[test]
    fn missing_image_is_refused_before_any_work() {
        let imgs = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(lund().join("images")).unwrap() {
            let e = e.unwrap();
            if e.file_name() != "12.jpg" {
                std::fs::copy(e.path(), imgs.path().join(e.file_name())).unwrap();
            }
        }
        let out = tempfile::tempdir().unwrap();
        let cfg = BuildConfig::new(lund().join("colmap"), imgs.path().to_path_buf(), lund_origin(), "lund".into(), out.path().join("m"));
        let e = build_map(&cfg).unwrap_err();
        assert!(matches!(e, BuildError::MissingImage { .. }), "{e}");
        assert!(e.to_string().contains("12.jpg"), "{e}");
        assert!(!out.path().join("m").exists(), "nothing written");
    }

    #[test]
    fn unknown_exclude_and_bad_id_are_refused() {
        let mut cfg = BuildConfig::new(lund().join("colmap"), lund().join("images"), lund_origin(), "lund".into(), PathBuf::from("/nonexistent/out"));
        cfg.exclude = vec!["99.jpg".into()];
        assert!(matches!(build_map(&cfg).unwrap_err(), BuildError::UnknownExclude { .. }));
        cfg.map_id = "Bad Id".into();
        assert!(matches!(build_map(&cfg).unwrap_err(), BuildError::Invalid(_)));
    }

    /// The committed demo map is a valid bundle built by this tool, without its queries.
    #[test]
    fn committed_demo_map_is_valid() {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("maps/lund");
        let map = Map::load(&dir, &LoadOptions::default()).unwrap();
        assert_eq!(map.id(), "lund");
        assert_eq!(map.num_images(), 24);
        assert!(map.images().iter().all(|i| !HELD_OUT.contains(&i.name.as_str())));
        let q = std::fs::read_to_string(dir.join("queries/queries.jsonl")).unwrap();
        let names: Vec<String> = q.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["image"].as_str().unwrap().to_string()).collect();
        assert_eq!(names, HELD_OUT);
        assert!(map.manifest().build["self_consistency"].as_f64().unwrap() >= 0.8);
        // The sensor fields agree with the ground truth within their stated noise (3σ).
        for l in q.lines() {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let r = &v["request"];
            let gt = &v["gt"]["cam_from_world"];
            let f = |x: &serde_json::Value| x.as_f64().unwrap();
            let qv: Vec<f64> = gt["rotation_wxyz"].as_array().unwrap().iter().map(f).collect();
            let rot = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(qv[0], qv[1], qv[2], qv[3]));
            let t: Vec<f64> = gt["translation"].as_array().unwrap().iter().map(f).collect();
            let g = Vector3::new(f(&r["gravity"]["x"]), f(&r["gravity"]["y"]), f(&r["gravity"]["z"]));
            assert!(g.angle(&crate::map::queries::gravity(&rot)).to_degrees() < 1.5, "{l}");
            let dh = (f(&r["heading"]["degrees"]) - crate::map::queries::heading_deg(&rot) + 540.0).rem_euclid(360.0) - 180.0;
            assert!(dh.abs() < 30.0, "{dh}");
            let gps = Geodetic::new(f(&r["gps"]["latitude"]), f(&r["gps"]["longitude"]), f(&r["gps"]["altitude"])).unwrap();
            let centre = -(rot.inverse() * Vector3::new(t[0], t[1], t[2]));
            let e = map.enu_frame().to_enu(&gps) - centre;
            assert!(e.xy().norm() < 3.0 * f(&r["gps"]["horizontal_accuracy_m"]), "GPS {:.1} m from the gt centre", e.xy().norm());
            assert_eq!(r["camera"]["model"], "SIMPLE_RADIAL");
        }
    }
}
