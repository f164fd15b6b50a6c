//! The localizer: request → sensor prior → retrieval → matching → pose → `LocalizeResult`.
//!
//! [`Localizer::localize`] reads top to bottom as the paper's figure: validate the metadata and
//! decode the frame, build the sensor prior in the chosen map's frame, run XFeat through the
//! batching queue, gate and rank the reference images, match the query's coarse cells to the
//! sub-map's 3-D points, and estimate the pose with gravity-guided LO-RANSAC.

pub mod camera;
pub mod decision;
pub mod error;
pub mod result;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use nalgebra::{Rotation3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

pub use decision::DecisionConfig;
pub use error::LocalizeError;
pub use result::{Accuracy, GeoPose, InlierStats, LocalizeResult, Reason, RetrievalInfo, Rigid, Status};

use crate::features::{self, runtime::RuntimeConfig, FeatureError, FeatureQueue, ImageLimits, QueueConfig};
use crate::map::{vlad, LoadOptions, Map};
use crate::matching::{self, KeypointHeatmap, MatcherConfig, PointDescriptors};
use crate::pose::{self, AbsolutePoseOptions, CamFromWorld, PoseMode};
use crate::retrieval::{self, GateOutcome};
use crate::sensor::{self, PriorConfig, RequestMetadata, SensorPrior, ValidatedRequest};

/// How much lower the feature network's threads run than the request threads (nice steps): on
/// a saturated CPU, parsing, admission and 429s must not wait behind a convolution. Measured on
/// the 2-core machine at 2× capacity: 94.4 % of the 429s within 10 ms at 0 (`loadtest/capacity.sh`).
const INFERENCE_NICE: i32 = 10;

/// Every knob of the pipeline; defaults are the calibrated values (README, "Calibration").
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct LocalizerConfig {
    pub prior: PriorConfig,
    /// Retrieval: references kept after ranking, and the sub-map's point cap.
    pub top_k: usize,
    pub max_points: usize,
    pub matcher: MatcherConfig,
    /// None: up2p when gravity is known, else p3p.
    pub pose_mode: Option<PoseMode>,
    /// RANSAC inlier threshold in pixels for a 1024-pixel long side; scaled with the image.
    pub reproj_threshold_px: f64,
    pub ransac_seed: u64,
    pub decision: DecisionConfig,
    pub refine: Refinement,
    /// Network input long side.
    pub long_side: u32,
    pub max_pixels: u64,
    pub queue_capacity: usize,
    pub max_batch: usize,
    pub max_wait_ms: f64,
    pub intra_threads: usize,
    /// The feature model; None finds `models/xfeat/xfeat_dynamic.onnx`.
    pub model: Option<PathBuf>,
    pub verify_map_checksums: bool,
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        let mut matcher = MatcherConfig::default();
        // Calibrated on the demo map (README, "Calibration"): XFeat's dual-softmax is flatter
        // than the paper's network; at τ = 0.1 no pair reaches θ = 0.05.
        matcher.dual_softmax.temperature = CALIBRATED_TAU;
        matcher.threshold = CALIBRATED_THETA_DAY;
        matcher.low_light_threshold = CALIBRATED_THETA_NIGHT;
        Self {
            prior: PriorConfig::default(),
            top_k: 10,
            max_points: 8000,
            matcher,
            pose_mode: None,
            reproj_threshold_px: 12.0,
            ransac_seed: 0,
            decision: DecisionConfig::default(),
            refine: Refinement::Descriptor,
            long_side: QUERY_LONG_SIDE,
            max_pixels: features::preprocess::DEFAULT_MAX_PIXELS,
            queue_capacity: 64,
            max_batch: 8,
            max_wait_ms: 2.0,
            intra_threads: 2,
            model: None,
            verify_map_checksums: true,
        }
    }
}

/// Query network long side. The map is built at 640; querying at 800 (800×600 for lund's
/// 1024×768) halves the worst demo error (0.89 → 0.41 m on query 21, README "Calibration"),
/// since a coarse cell shrinks from 12.8 to 10.2 original pixels.
pub const QUERY_LONG_SIDE: u32 = 800;

/// τ and θ for XFeat (see the README's calibration table).
pub const CALIBRATED_TAU: f32 = 0.05;
pub const CALIBRATED_THETA_DAY: f32 = 0.005;
pub const CALIBRATED_THETA_NIGHT: f32 = 0.002;

/// Per-query switches for evaluation and ablations; the server uses the defaults.
#[derive(Debug, Clone, Default)]
pub struct QueryOptions {
    /// Ignore the image's EXIF GPS when the request has none (to simulate "no GPS").
    pub no_exif_gps: bool,
    pub pose_mode: Option<PoseMode>,
    pub theta: Option<f32>,
    pub top_k: Option<usize>,
    /// Skip the sensor gate and rank every reference image.
    pub ungated: bool,
    /// RANSAC threshold (px at a 1024-pixel long side).
    pub reproj_threshold_px: Option<f64>,
    /// Which prior gates retrieval (None: the sensor gate, or none at all when `ungated`).
    pub retrieval: Option<RetrievalMode>,
    /// The query's true pose; only [`RetrievalMode::Gt`] reads it.
    pub gt_cam_from_world: Option<CamFromWorld>,
}

/// Retrieval ablations (the paper's Tables 2 and 4): which sensor prior gates the references
/// before VLAD ranking, or the ground-truth covisibility upper bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RetrievalMode {
    /// Rank every reference image by VLAD alone.
    #[serde(rename = "none")]
    None,
    /// Principal-axis gate only (heading), no radius.
    #[serde(rename = "axis")]
    Axis,
    /// GPS radius only, no axis gate.
    #[serde(rename = "gps")]
    Gps,
    /// Both: the system's default.
    #[serde(rename = "axis+gps")]
    AxisGps,
    /// The references that see the most map points inside the query's ground-truth view.
    #[serde(rename = "gt")]
    Gt,
}

impl RetrievalMode {
    pub const ALL: [RetrievalMode; 5] = [Self::None, Self::Axis, Self::Gps, Self::AxisGps, Self::Gt];

    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Axis => "axis",
            Self::Gps => "gps",
            Self::AxisGps => "axis+gps",
            Self::Gt => "gt",
        }
    }
}

impl std::str::FromStr for RetrievalMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown retrieval mode '{s}'; allowed: none, axis, gps, axis+gps, gt"))
    }
}

/// A map and what the server says about it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MapSummary {
    pub id: String,
    pub name: String,
    pub version: String,
    pub origin: crate::geodesy::Geodetic,
    pub num_images: usize,
    pub num_points: usize,
    /// Centre of the reference cameras' x-y box, and the radius that covers it (m).
    pub coverage_center: crate::geodesy::Geodetic,
    pub coverage_radius_m: f64,
}

/// How a matched coarse cell becomes a pixel (README, "Calibration").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Refinement {
    /// The centre of the 8×8 cell.
    CellCentre,
    /// Soft-argmax of XFeat's keypoint heatmap in the cell plus a 1-cell margin.
    Heatmap,
    /// Peak of the point descriptor's similarity to the bilinearly sampled dense map, ±1 cell.
    Descriptor,
}

/// What stages 1–3 saw of a query.
pub struct Observation<'a> {
    pub req: ValidatedRequest,
    pub camera: pose::Camera,
    map: &'a LoadedMap,
    pub prior: SensorPrior,
    pub features: features::DenseFeatures,
    pub brightness: Option<f32>,
    pub timing: BTreeMap<String, f64>,
}

impl Observation<'_> {
    pub fn map(&self) -> &Map {
        &self.map.map
    }
}

pub enum Observed<'a> {
    Ready(Observation<'a>),
    /// The GPS fix is outside every map (or outside the requested one).
    NoCoverage(ValidatedRequest, BTreeMap<String, f64>),
}

struct LoadedMap {
    map: Map,
    version: String,
    axes: Vec<Vector3<f64>>,
}

/// The stateless core shared by the CLI, HTTP and gRPC. Send + Sync; share it as `Arc`.
pub struct Localizer {
    maps: Vec<LoadedMap>,
    queue: FeatureQueue,
    cfg: LocalizerConfig,
    batches: Arc<BatchSizes>,
    /// sha256 of the feature model the queue runs; every map must have been built with it.
    served_model_sha256: String,
    /// Where the maps came from (`from_maps_dir*`), so that a reload can read it again.
    maps_dir: Option<PathBuf>,
    /// Bundles found but refused by the tolerant loaders (empty for the strict ones).
    failures: Vec<MapLoadFailure>,
}

/// A bundle the tolerant loader refused, and why (for logs, `/readyz` and metrics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapLoadFailure {
    /// The bundle folder.
    pub dir: PathBuf,
    /// The manifest's map id, when the manifest itself could be read.
    pub map_id: Option<String>,
    pub error: String,
}

/// One bundle, loaded and checked (checksums when enabled, schema, shapes); the version is the
/// manifest's sha256 prefix, and the manifest lists every file's sha256, so the version changes
/// whenever any byte of the bundle does.
fn load_map(dir: &Path, opts: &LoadOptions) -> anyhow::Result<LoadedMap> {
    let map = Map::load(dir, opts).map_err(|e| anyhow::anyhow!("{e}"))?;
    let manifest_sha = crate::map::build::file_sha256(&dir.join("manifest.json"))?;
    let version = manifest_sha[..12.min(manifest_sha.len())].to_string();
    let axes = map.images().iter().map(|i| i.axis).collect();
    Ok(LoadedMap { map, version, axes })
}

/// Loads every bundle it can; a bundle that fails (I/O, checksum, schema, a duplicate id, a
/// different feature model) is reported in the second list instead of failing the others.
fn load_maps_tolerant(dirs: &[PathBuf], opts: &LoadOptions, served_model_sha256: &str) -> (Vec<LoadedMap>, Vec<MapLoadFailure>) {
    let mut maps: Vec<LoadedMap> = Vec::new();
    let mut failures = Vec::new();
    for dir in dirs {
        let map_id = crate::map::bundle::read_manifest(dir).ok().map(|m| m.map_id);
        let fail = |error: String| MapLoadFailure { dir: dir.clone(), map_id: map_id.clone(), error };
        match load_map(dir, opts) {
            Err(e) => failures.push(fail(format!("{e:#}"))),
            Ok(m) if maps.iter().any(|o| o.map.id() == m.map.id()) => {
                failures.push(fail(format!("another bundle already has the map id '{}'", m.map.id())))
            }
            Ok(m) if m.map.manifest().feature_model_sha256 != served_model_sha256 => failures.push(fail(format!(
                "built with feature model {}, but the served model is {served_model_sha256}; rebuild the map",
                m.map.manifest().feature_model_sha256
            ))),
            Ok(m) => maps.push(m),
        }
    }
    (maps, failures)
}

fn describe_failures(failures: &[MapLoadFailure]) -> String {
    failures.iter().map(|f| format!("{}: {}", f.dir.display(), f.error)).collect::<Vec<_>>().join("; ")
}

/// Counts of feature-network runs by batch size (index = frames per run), for metrics.
pub struct BatchSizes {
    counts: [AtomicU64; MAX_COUNTED_BATCH + 1],
}

impl Default for BatchSizes {
    fn default() -> Self {
        Self { counts: std::array::from_fn(|_| AtomicU64::new(0)) }
    }
}

/// Larger batches are counted in the last slot.
pub const MAX_COUNTED_BATCH: usize = 32;

impl features::QueueObserver for BatchSizes {
    fn batch(&self, info: &features::BatchInfo) {
        self.counts[info.request_ids.len().min(MAX_COUNTED_BATCH)].fetch_add(1, Ordering::Relaxed);
    }
}

impl Localizer {
    /// Loads the given bundles and starts the feature network.
    pub fn new(map_dirs: &[PathBuf], cfg: LocalizerConfig) -> anyhow::Result<Self> {
        let opts = LoadOptions { verify_checksums: cfg.verify_map_checksums };
        let mut maps = Vec::new();
        for dir in map_dirs {
            let map = load_map(dir, &opts).map_err(|e| anyhow::anyhow!("map {}: {e}", dir.display()))?;
            if maps.iter().any(|m: &LoadedMap| m.map.id() == map.map.id()) {
                anyhow::bail!("two bundles have the map id '{}' ({})", map.map.id(), dir.display());
            }
            maps.push(map);
        }
        if maps.is_empty() {
            anyhow::bail!("no map bundles given");
        }
        let model = match &cfg.model {
            Some(p) => p.clone(),
            None => features::xfeat::default_model_path()?,
        };
        let served = crate::map::build::file_sha256(&model)?;
        for m in &maps {
            let built = &m.map.manifest().feature_model_sha256;
            if built != &served {
                // Point descriptors from another network do not match this one's query features.
                anyhow::bail!("map '{}' was built with feature model {built}, but {} is {served}; rebuild the map", m.map.id(), model.display());
            }
        }
        let (queue, batches) = start_feature_queue(&model, &cfg)?;
        Ok(Self { maps, queue, cfg, batches, served_model_sha256: served, maps_dir: None, failures: Vec::new() })
    }

    /// Loads every bundle (a folder with `manifest.json`) at or below `dir`.
    pub fn from_maps_dir(dir: &Path, cfg: LocalizerConfig) -> anyhow::Result<Self> {
        let dirs = find_bundles(dir)?;
        if dirs.is_empty() {
            anyhow::bail!("no map bundle (a folder with manifest.json) under {}", dir.display());
        }
        let mut l = Self::new(&dirs, cfg)?;
        l.maps_dir = Some(dir.to_path_buf());
        Ok(l)
    }

    /// Like `from_maps_dir`, but a bundle that fails to load (corrupt, truncated, checksum
    /// mismatch, duplicate id, other feature model) is skipped and reported by `map_failures`;
    /// an error only when no bundle at all loads. Each refusal is logged with its folder.
    pub fn from_maps_dir_tolerant(dir: &Path, cfg: LocalizerConfig) -> anyhow::Result<Self> {
        let dirs = find_bundles(dir)?;
        if dirs.is_empty() {
            anyhow::bail!("no map bundle (a folder with manifest.json) under {}", dir.display());
        }
        let model = match &cfg.model {
            Some(p) => p.clone(),
            None => features::xfeat::default_model_path()?,
        };
        let served = crate::map::build::file_sha256(&model)?;
        let opts = LoadOptions { verify_checksums: cfg.verify_map_checksums };
        let (maps, failures) = load_maps_tolerant(&dirs, &opts, &served);
        log_failures(&failures);
        if maps.is_empty() {
            anyhow::bail!("no map bundle under {} could be loaded: {}", dir.display(), describe_failures(&failures));
        }
        let (queue, batches) = start_feature_queue(&model, &cfg)?;
        Ok(Self { maps, queue, cfg, batches, served_model_sha256: served, maps_dir: Some(dir.to_path_buf()), failures })
    }

    /// A new localizer over the bundles now at or below `dir`, sharing this one's feature
    /// network, queue and configuration (so a reload costs only the map loading). Strict: if any
    /// bundle fails, the error lists every failure and nothing is returned, so that a bad new
    /// bundle can never silently drop a map that is being served.
    pub fn reload_maps_dir(&self, dir: &Path) -> anyhow::Result<Self> {
        let dirs = find_bundles(dir)?;
        if dirs.is_empty() {
            anyhow::bail!("no map bundle (a folder with manifest.json) under {}", dir.display());
        }
        let opts = LoadOptions { verify_checksums: self.cfg.verify_map_checksums };
        let (maps, failures) = load_maps_tolerant(&dirs, &opts, &self.served_model_sha256);
        log_failures(&failures);
        if !failures.is_empty() {
            anyhow::bail!("{} of {} bundles failed: {}", failures.len(), dirs.len(), describe_failures(&failures));
        }
        Ok(Self {
            maps,
            queue: self.queue.clone(),
            cfg: self.cfg.clone(),
            batches: self.batches.clone(),
            served_model_sha256: self.served_model_sha256.clone(),
            maps_dir: Some(dir.to_path_buf()),
            failures: Vec::new(),
        })
    }

    /// The maps folder this localizer was loaded from, if it was loaded from one.
    pub fn maps_dir(&self) -> Option<&Path> {
        self.maps_dir.as_deref()
    }

    /// Bundles refused by `from_maps_dir_tolerant`.
    pub fn map_failures(&self) -> &[MapLoadFailure] {
        &self.failures
    }

    pub fn config(&self) -> &LocalizerConfig {
        &self.cfg
    }

    pub fn queue(&self) -> &FeatureQueue {
        &self.queue
    }

    /// Session runs so far by batch size: element i counts runs of i frames.
    pub fn batch_size_counts(&self) -> Vec<u64> {
        self.batches.counts.iter().map(|c| c.load(Ordering::Relaxed)).collect()
    }

    pub fn maps(&self) -> Vec<MapSummary> {
        self.maps.iter().map(summary).collect()
    }

    /// Ids of the maps whose coverage intersects the circle.
    pub fn coverage(&self, lat: f64, lon: f64, radius_m: f64) -> Vec<String> {
        let Ok(g) = crate::geodesy::Geodetic::new(lat, lon, 0.0) else { return Vec::new() };
        self.maps.iter().filter(|m| m.map.covers(&g, radius_m.max(0.0))).map(|m| m.map.id().to_string()).collect()
    }

    /// One real inference through the queue (readiness checks call this).
    pub fn warm_up(&self) -> Result<(), LocalizeError> {
        let img = features::UprightImage::from_rgb(image::RgbImage::from_pixel(64, 48, image::Rgb([128, 128, 128])));
        let input = features::preprocess(&img, self.cfg.long_side);
        self.queue.extract(input).map(|_| ()).map_err(feature_error)
    }

    pub fn localize(&self, image: &[u8], meta: &RequestMetadata) -> Result<LocalizeResult, LocalizeError> {
        self.localize_with(image, meta, &QueryOptions::default())
    }

    pub fn localize_with(&self, image: &[u8], meta: &RequestMetadata, opts: &QueryOptions) -> Result<LocalizeResult, LocalizeError> {
        let t_start = Instant::now();
        // 1–3. Request, map, sensor prior and features.
        let mut obs = match self.observe(image, meta, opts)? {
            Observed::Ready(o) => o,
            Observed::NoCoverage(req, timing) => return Ok(self.not_localized(None, Reason::NoMapCoverage, timing, t_start, &req)),
        };
        let mut result = self.not_localized(Some(obs.map), Reason::NoCandidates, BTreeMap::new(), t_start, &obs.req);

        // 4. Sensor-guided retrieval → sub-map.
        let t = Instant::now();
        let (submap, info) = self.retrieve(&obs, opts);
        lap(&mut obs.timing, "retrieval", t);
        result.retrieval = info;
        if submap.is_empty() {
            result.timing_ms = finish(obs.timing, t_start);
            return Ok(result);
        }

        // 5. Direct 2D-3D matching: dual-softmax + MNN over the sub-map, then sub-pixel refinement.
        let t = Instant::now();
        let theta = opts.theta.unwrap_or_else(|| self.cfg.matcher.threshold_for(obs.req.is_night(), obs.brightness));
        let (p2, p3, _) = self.correspond(&obs, &submap, &self.cfg.matcher, theta)?;
        lap(&mut obs.timing, "matching", t);
        result.inliers.num_matches = p2.len();

        // 6. Gravity-guided LO-RANSAC PnP.
        let t = Instant::now();
        let gravity = obs.prior.gravity.map(|g| (g.into_inner(), obs.req.gravity.and_then(|g| g.accuracy_deg).unwrap_or(1.0)));
        let mode = match gravity {
            None => PoseMode::P3p,
            Some(_) => opts.pose_mode.or(self.cfg.pose_mode).unwrap_or(PoseMode::Up2p),
        };
        if p2.len() < mode.sample_size().max(4) {
            result.reason = Some(Reason::TooFewMatches);
            result.timing_ms = finish(obs.timing, t_start);
            return Ok(result);
        }
        let scale = obs.camera.width.max(obs.camera.height) as f64 / 1024.0;
        let mut popts = AbsolutePoseOptions::with_threshold(mode, opts.reproj_threshold_px.unwrap_or(self.cfg.reproj_threshold_px) * scale);
        popts.gravity_threshold_deg = obs.prior.gravity_gate_deg.unwrap_or(self.cfg.prior.tau_eps_deg);
        popts.ransac.seed = self.cfg.ransac_seed;
        let est = pose::estimate_absolute_pose(&p2, &p3, &obs.camera, gravity, &popts);
        lap(&mut obs.timing, "pose", t);
        let est = match est {
            Ok(e) => e,
            Err(pose::PoseError::NoPoseFound(_)) | Err(pose::PoseError::DegeneratePoints(_)) => {
                result.reason = Some(Reason::PoseNotFound);
                result.timing_ms = finish(obs.timing, t_start);
                return Ok(result);
            }
            Err(e) => return Err(internal(e)),
        };
        let s = &est.stats;
        result.inliers = InlierStats {
            num_matches: p2.len(),
            num_inliers: s.num_inliers,
            inlier_ratio: s.inlier_ratio,
            median_reproj_error_px: s.median_reproj_error_px,
            ransac_trials: s.trials,
            gravity_rejected: s.gravity_rejected,
        };

        // 7. Decision and response. A refused pose is never returned as if it were one.
        let accuracy = decision::accuracy(&est, self.cfg.decision.accuracy_inflation);
        let gps = obs.prior.position_enu.zip(obs.prior.radius_m);
        let verdict = decision::judge(&self.cfg.decision, s.num_inliers, p2.len(), accuracy.as_ref(), &est.pose.centre(), gps);
        result.accuracy = accuracy;
        result.reason = verdict;
        if verdict.is_none() {
            result.status = Status::Localized;
            fill_pose(&mut result, &est.pose, &obs.map.map);
        }
        result.timing_ms = finish(obs.timing, t_start);
        Ok(result)
    }

    /// Stages 1–3: validated request, decoded frame, camera, map, sensor prior and features.
    pub fn observe(&self, image: &[u8], meta: &RequestMetadata, opts: &QueryOptions) -> Result<Observed<'_>, LocalizeError> {
        let mut timing = BTreeMap::new();
        let t = Instant::now();
        let mut req = sensor::validate(meta).map_err(camera::validation)?;
        let img = features::decode_image(image, &ImageLimits { max_pixels: self.cfg.max_pixels, ..Default::default() })
            .map_err(|e| LocalizeError::validation("image", e.to_string(), "a JPEG or PNG image"))?;
        if req.gps.is_none() && !opts.no_exif_gps {
            req.gps = exif_gps(&img.exif);
        }
        let camera = camera::query_camera(req.camera.as_ref(), &img)?;
        lap(&mut timing, "decode", t);

        let Some(map) = self.select_map(&req)? else { return Ok(Observed::NoCoverage(req, timing)) };
        let prior = SensorPrior::from_request(&req, map.map.enu_frame(), &self.cfg.prior);

        let t_pre = Instant::now();
        let input = features::preprocess(&img, self.cfg.long_side);
        let brightness = matching::mean_brightness_chw(&input.chw);
        lap(&mut timing, "preprocess", t_pre);
        let ex = self.queue.extract(input).map_err(feature_error)?;
        timing.insert("queue".into(), ex.queue_ms);
        timing.insert("inference".into(), ex.inference_ms);
        Ok(Observed::Ready(Observation { req, camera, map, prior, features: ex.features, brightness, timing }))
    }

    /// Stage 4: the sensor gate, VLAD ranking, top-k, and the sub-map's point ids.
    pub fn retrieve(&self, obs: &Observation, opts: &QueryOptions) -> (Vec<u32>, RetrievalInfo) {
        let map = &obs.map.map;
        let top_k = opts.top_k.unwrap_or(self.cfg.top_k);
        let mode = opts.retrieval.unwrap_or(if opts.ungated { RetrievalMode::None } else { RetrievalMode::AxisGps });
        let everything = || retrieval::Gated { candidates: (0..map.num_images()).collect(), num_in_radius: map.num_images(), outcome: GateOutcome::Ungated };
        let gate = |prior: &SensorPrior| retrieval::sensor_gate(prior, &obs.map.axes, &|xy, r| map.images_within(xy, r));
        let gated = match mode {
            RetrievalMode::None | RetrievalMode::Gt => everything(),
            RetrievalMode::AxisGps => gate(&obs.prior),
            RetrievalMode::Gps => gate(&SensorPrior { heading_deg: None, axis_gate_deg: None, ..obs.prior.clone() }),
            RetrievalMode::Axis => gate(&SensorPrior { position_enu: None, radius_m: None, ..obs.prior.clone() }),
        };
        let (chosen, gate_name): (Vec<usize>, String) = if mode == RetrievalMode::Gt {
            let chosen = opts.gt_cam_from_world.map(|gt| gt_covisible(map, &obs.camera, &gt, top_k)).unwrap_or_default();
            (chosen, if opts.gt_cam_from_world.is_some() { "GT_COVISIBILITY" } else { "NO_GT" }.into())
        } else {
            let query_global = vlad::encode(map.vlad_centroids(), &obs.features.descriptors);
            let chosen =
                retrieval::rank_top_k(&query_global, &gated.candidates, |i| map.global_descriptor(i), top_k).into_iter().map(|c| c.0).collect();
            (chosen, gated.outcome.name().into())
        };
        let submap = retrieval::sub_map(&chosen, |i| map.image_points(i), self.cfg.max_points);
        let info = RetrievalInfo {
            num_in_radius: gated.num_in_radius,
            num_gated: gated.candidates.len(),
            gate: gate_name,
            fell_back: gated.outcome == GateOutcome::FellBack,
            reference_ids: chosen.iter().map(|&i| map.images()[i].name.clone()).collect(),
            num_submap_points: submap.len(),
        };
        (submap, info)
    }

    /// Stage 5: 2D-3D correspondences (refined pixels in the upright image, world points, and
    /// each match's dual-softmax confidence).
    pub fn correspond(
        &self,
        obs: &Observation,
        submap: &[u32],
        matcher: &MatcherConfig,
        theta: f32,
    ) -> Result<(Vec<Vector2<f64>>, Vec<Vector3<f64>>, Vec<f32>), LocalizeError> {
        let (map, f) = (&obs.map.map, &obs.features);
        let mut desc = Vec::new();
        map.gather_descriptors(submap, &mut desc);
        let points = PointDescriptors::from_f32(&desc).map_err(internal)?;
        let res = matching::match_descriptors(&f.descriptors, &points, &matcher.dual_softmax, theta).map_err(internal)?;
        let heat = KeypointHeatmap::new(&f.heatmap, f.cells_w, f.cells_h).map_err(internal)?;
        let mut p2 = Vec::with_capacity(res.matches.len());
        for m in &res.matches {
            let (cell, pt) = (m.cell as usize, m.point as usize);
            let net = match self.cfg.refine {
                Refinement::CellCentre => [((cell % f.cells_w) * 8) as f64 + 4.0, ((cell / f.cells_w) * 8) as f64 + 4.0],
                Refinement::Heatmap => heat.soft_argmax(cell, matcher.refine_temperature).map_err(internal)?,
                Refinement::Descriptor => {
                    matching::refine::refine_by_descriptor(&f.descriptors, f.cells_w, f.cells_h, cell, &desc[pt * 64..pt * 64 + 64], 4)
                }
            };
            p2.push(Vector2::new(net[0] * f.scale_x, net[1] * f.scale_y));
        }
        let p3 = res.matches.iter().map(|m| map.point_position(submap[m.point as usize] as usize)).collect();
        Ok((p2, p3, res.matches.iter().map(|m| m.confidence).collect()))
    }

    /// The request's map: by id, else the one whose coverage holds the GPS fix, else the only one.
    /// `Ok(None)` is "no coverage" (a result, not an error).
    fn select_map(&self, req: &ValidatedRequest) -> Result<Option<&LoadedMap>, LocalizeError> {
        let ids = || self.maps.iter().map(|m| m.map.id()).collect::<Vec<_>>().join(", ");
        let gps = req.gps.as_ref().map(|g| (g.position, self.cfg.prior.radius_m(g.horizontal_accuracy_m)));
        if let Some(id) = &req.map {
            let m = self.maps.iter().find(|m| m.map.id() == id).ok_or_else(|| LocalizeError::UnknownMap { id: id.clone(), available: ids() })?;
            return Ok(match gps {
                Some((g, r)) if !m.map.covers(&g, r) => None,
                _ => Some(m),
            });
        }
        match gps {
            Some((g, r)) => {
                let hits: Vec<&LoadedMap> = self.maps.iter().filter(|m| m.map.covers(&g, r)).collect();
                match hits.len() {
                    0 => Ok(None),
                    1 => Ok(Some(hits[0])),
                    _ => Err(LocalizeError::validation(
                        "map",
                        format!("the GPS position is covered by several maps: {}", hits.iter().map(|m| m.map.id()).collect::<Vec<_>>().join(", ")),
                        "one of those map ids",
                    )),
                }
            }
            None if self.maps.len() == 1 => Ok(Some(&self.maps[0])),
            None => Err(LocalizeError::validation("map", "missing, and there is no GPS to choose a map by", format!("one of: {}", ids()))),
        }
    }

    fn not_localized(
        &self,
        map: Option<&LoadedMap>,
        reason: Reason,
        timing: BTreeMap<String, f64>,
        t_start: Instant,
        req: &ValidatedRequest,
    ) -> LocalizeResult {
        LocalizeResult {
            status: Status::NotLocalized,
            reason: Some(reason),
            map: map.map(|m| m.map.id().to_string()).unwrap_or_default(),
            map_version: map.map(|m| m.version.clone()).unwrap_or_default(),
            map_generation: 0,
            cam_from_world: None,
            world_from_cam: None,
            geo: None,
            accuracy: None,
            inliers: InlierStats::default(),
            retrieval: RetrievalInfo::default(),
            timing_ms: finish(timing, t_start),
            capture_time: req.capture_time.clone(),
        }
    }
}

/// The `k` references that see the most map points inside the query's ground-truth view
/// (projected with the query camera), most first; references that see none are left out.
fn gt_covisible(map: &Map, camera: &pose::Camera, gt: &CamFromWorld, k: usize) -> Vec<usize> {
    let (w, h) = (camera.width as f64, camera.height as f64);
    let visible = |p: u32| {
        camera.project(&gt.transform(&map.point_position(p as usize))).is_some_and(|px| px.x >= 0.0 && px.y >= 0.0 && px.x < w && px.y < h)
    };
    let mut counts: Vec<(usize, usize)> =
        (0..map.num_images()).map(|i| (i, map.image_points(i).iter().filter(|&&p| visible(p)).count())).filter(|c| c.1 > 0).collect();
    counts.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    counts.into_iter().take(k).map(|c| c.0).collect()
}

fn lap(timing: &mut BTreeMap<String, f64>, name: &str, t: Instant) {
    timing.insert(name.to_string(), t.elapsed().as_secs_f64() * 1e3);
}

fn fill_pose(result: &mut LocalizeResult, pose: &CamFromWorld, map: &Map) {
    let centre = pose.centre();
    let inv = pose.rotation.inverse();
    result.cam_from_world = Some(Rigid { rotation_wxyz: pose.to_wxyz(), translation: pose.translation.into() });
    result.world_from_cam = Some(Rigid { rotation_wxyz: crate::pose::rotation::quat_to_wxyz(&inv), translation: centre.into() });
    let g = map.enu_frame().to_geodetic(&centre);
    let o = sensor::prior::orientation_from_rotation(&Rotation3::from(pose.rotation));
    result.geo = Some(GeoPose {
        latitude: g.latitude,
        longitude: g.longitude,
        altitude: g.altitude,
        heading_deg: o.heading_deg,
        pitch_deg: o.pitch_deg,
        roll_deg: o.roll_deg,
    });
}

fn finish(mut timing: BTreeMap<String, f64>, t_start: Instant) -> BTreeMap<String, f64> {
    timing.insert("total".into(), t_start.elapsed().as_secs_f64() * 1e3);
    timing
}

fn summary(m: &LoadedMap) -> MapSummary {
    let man = m.map.manifest();
    let [x0, y0, x1, y1] = man.coverage_xy;
    let centre = Vector3::new((x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0);
    MapSummary {
        id: man.map_id.clone(),
        name: man.name.clone(),
        version: m.version.clone(),
        origin: man.origin,
        num_images: man.num_images,
        num_points: man.num_points,
        coverage_center: m.map.enu_frame().to_geodetic(&centre),
        coverage_radius_m: ((x1 - x0).hypot(y1 - y0)) / 2.0,
    }
}

/// EXIF GPS as a prior; its accuracy is the DOP read as metres (phones write ~5–10), else 10 m.
fn exif_gps(exif: &features::ExifInfo) -> Option<sensor::validate::ValidGps> {
    let g = exif.gps.as_ref()?;
    let position = crate::geodesy::Geodetic::new(g.latitude_deg, g.longitude_deg, g.altitude_m.unwrap_or(0.0)).ok()?;
    let h = g.horizontal_error_m.or(g.dop).filter(|v| v.is_finite() && *v > 0.0).unwrap_or(10.0);
    Some(sensor::validate::ValidGps { position, altitude_known: g.altitude_m.is_some(), horizontal_accuracy_m: Some(h), vertical_accuracy_m: None })
}

fn feature_error(e: FeatureError) -> LocalizeError {
    match e {
        FeatureError::Overloaded { capacity } => LocalizeError::Overloaded(format!("{capacity} requests already in the feature queue")),
        other => LocalizeError::Internal(other.to_string()),
    }
}

fn internal(e: impl std::fmt::Display) -> LocalizeError {
    LocalizeError::Internal(e.to_string())
}

/// Bundles (folders holding `manifest.json`) at or below `dir`, sorted.
fn log_failures(failures: &[MapLoadFailure]) {
    for f in failures {
        tracing::error!(bundle = %f.dir.display(), map = f.map_id.as_deref().unwrap_or("?"), error = %f.error, "map bundle refused");
    }
}

pub fn find_bundles(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    if dir.join("manifest.json").is_file() {
        out.push(dir.to_path_buf());
        return Ok(out);
    }
    let entries = std::fs::read_dir(dir).map_err(|e| anyhow::anyhow!("reading maps folder {}: {e}", dir.display()))?;
    let mut subdirs: Vec<PathBuf> = entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect();
    subdirs.sort();
    for d in subdirs {
        out.extend(find_bundles(&d)?);
    }
    Ok(out)
}

/// The XFeat batching queue of a new localizer, with its batch-size histogram.
fn start_feature_queue(model: &Path, cfg: &LocalizerConfig) -> anyhow::Result<(FeatureQueue, Arc<BatchSizes>)> {
    let batches = Arc::new(BatchSizes::default());
    let runtime = RuntimeConfig { intra_threads: cfg.intra_threads, ..Default::default() };
    let model_path = model.to_path_buf();
    let queue = FeatureQueue::start_loading(
        move || features::XFeat::load(&model_path, &runtime),
        QueueConfig {
            max_batch: cfg.max_batch,
            max_wait: std::time::Duration::from_secs_f64(cfg.max_wait_ms / 1000.0),
            capacity: cfg.queue_capacity,
        },
        batches.clone(),
        INFERENCE_NICE,
    )?;
    Ok((queue, batches))
}
