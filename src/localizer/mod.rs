//! The localizer: request → sensor prior → retrieval → matching → pose → `LocalizeResult`.
//!
//! [`Localizer::localize`] reads top to bottom as the paper's figure: validate the metadata and
//! decode the frame, build the sensor prior in the chosen map's frame, run XFeat through the
//! batching queue, gate and rank the reference images, match the query's coarse cells to the
//! sub-map's 3-D points, and estimate the pose with gravity-guided LO-RANSAC.
//!
//! [`config`] holds the knobs, [`maps`] the served map set, and this file the pipeline.

pub mod camera;
pub mod config;
pub mod decision;
pub mod error;
pub mod maps;
pub mod result;
pub mod sequence;
pub mod submap_cache;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use nalgebra::{Rotation3, Vector2, Vector3};

pub use config::{Gate, LocalizerConfig, QueryOptions, INFERENCE_NICE, QUERY_LONG_SIDE};
pub use crate::matching::Matcher;
pub use decision::DecisionConfig;
pub use error::LocalizeError;
pub use maps::{find_bundles, LoadedMap, MapLoadFailure, MapSet, MapSummary};
pub use result::{Accuracy, FusedPose, GeoPose, InlierStats, LocalizeResult, Reason, RetrievalInfo, Rigid, Status};

use crate::features::{self, runtime::RuntimeConfig, FeatureError, FeatureQueue, ImageLimits, QueueConfig};
use crate::map::{vlad, LoadOptions, Map};
use crate::matching::lighterglue::{self, GlueJob, GlueQueue};
use crate::matching::{self, MatcherConfig};
use crate::pose::{self, AbsolutePoseOptions, CamFromWorld, PoseMode};
use crate::retrieval::{self, GateOutcome};
use crate::sensor::{self, RequestMetadata, SensorPrior, ValidatedRequest};

/// What stages 1–3 saw of a query.
pub struct Observation<'a> {
    pub req: ValidatedRequest,
    pub camera: pose::Camera,
    map: &'a LoadedMap,
    pub prior: SensorPrior,
    pub features: features::DenseFeatures,
    pub brightness: Option<f32>,
    pub timing: BTreeMap<String, f64>,
    t_start: Instant,
}

impl Observation<'_> {
    pub fn map(&self) -> &Map {
        &self.map.map
    }
}

pub enum Observed<'a> {
    Ready(Observation<'a>),
    /// The GPS fix is outside every map (or outside the requested one).
    NoCoverage(LocalizeResult),
}

/// Where the 2D-3D correspondences of one pose estimate come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Correspond {
    Direct,
    #[serde(rename = "lighterglue")]
    Glue,
    /// Both matchers' correspondences in one RANSAC: more inliers where each alone has few.
    #[serde(rename = "direct+lighterglue")]
    Both,
}

impl Correspond {
    pub fn name(self) -> &'static str {
        match self {
            Correspond::Direct => "direct",
            Correspond::Glue => "lighterglue",
            Correspond::Both => "direct+lighterglue",
        }
    }
}

/// What retrieval chose: the sub-map's point ids, the references best first, and the report.
pub struct Retrieved {
    pub points: Vec<u32>,
    pub references: Vec<usize>,
    pub info: RetrievalInfo,
}

/// 2D-3D correspondences: refined pixels in the upright image, world points, and each match's
/// dual-softmax confidence.
#[derive(Clone)]
pub struct Correspondences {
    pub points2d: Vec<Vector2<f64>>,
    pub points3d: Vec<Vector3<f64>>,
    pub confidence: Vec<f32>,
}

/// What a frame's answering pass matched and estimated, for fusion over a sequence: every
/// correspondence (not only the inliers: a frame that does not localize alone still feeds the
/// window) and, when the frame localized alone, its pose with the covariance.
#[derive(Clone)]
pub struct FrameMatches {
    pub camera: pose::Camera,
    pub correspondences: Correspondences,
    pub single: Option<(CamFromWorld, Option<nalgebra::Matrix6<f64>>)>,
}

/// One frame's result with its inputs to fusion.
pub struct FrameOutcome {
    pub result: LocalizeResult,
    pub matches: Option<FrameMatches>,
    /// The GPS fix in map ENU and its gate radius.
    pub gps: Option<(Vector3<f64>, f64)>,
    pub reproj_threshold_px: f64,
}

/// The stateless core shared by the CLI, HTTP and gRPC. Send + Sync; share it as `Arc`.
pub struct Localizer {
    maps: MapSet,
    queue: FeatureQueue,
    glue: GlueQueue,
    cfg: LocalizerConfig,
    batches: Arc<BatchSizes>,
    /// sha256 of the feature model the queue runs; every map must have been built with it.
    served_model_sha256: String,
    /// Signs the `fusion_state` of stateless sequence calls.
    fusion_key: Arc<crate::fusion::state::StateKey>,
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
        Self::start(cfg, |policy| MapSet::load(map_dirs, policy))
    }

    /// Loads every bundle (a folder with `manifest.json`) at or below `dir`.
    pub fn from_maps_dir(dir: &Path, cfg: LocalizerConfig) -> anyhow::Result<Self> {
        Self::start(cfg, |policy| MapSet::load_dir(dir, policy, false))
    }

    /// Like `from_maps_dir`, but a bundle that fails to load (corrupt, truncated, checksum
    /// mismatch, duplicate id, other feature model) is skipped and reported by `map_failures`;
    /// an error only when no bundle at all loads. Each refusal is logged with its folder.
    pub fn from_maps_dir_tolerant(dir: &Path, cfg: LocalizerConfig) -> anyhow::Result<Self> {
        Self::start(cfg, |policy| MapSet::load_dir(dir, policy, true))
    }

    fn start(cfg: LocalizerConfig, load: impl FnOnce(&maps::LoadPolicy) -> anyhow::Result<MapSet>) -> anyhow::Result<Self> {
        let model = match &cfg.model {
            Some(p) => p.clone(),
            None => features::xfeat::default_model_path()?,
        };
        let served = crate::map::build::file_sha256(&model)?;
        let maps = load(&Self::policy(&cfg, &served))?;
        let (queue, batches) = start_feature_queue(&model, &cfg)?;
        let glue = start_glue_queue(&cfg)?;
        let fusion_key = Arc::new(fusion_key(&cfg)?);
        Ok(Self { maps, queue, glue, cfg, batches, served_model_sha256: served, fusion_key })
    }

    fn policy<'a>(cfg: &LocalizerConfig, served_model_sha256: &'a str) -> maps::LoadPolicy<'a> {
        maps::LoadPolicy { options: LoadOptions { verify_checksums: cfg.verify_map_checksums }, served_model_sha256 }
    }

    /// A new localizer over the bundles now at or below `dir`, sharing this one's feature
    /// network, queue and configuration (so a reload costs only the map loading). Strict: if any
    /// bundle fails, the error lists every failure and nothing is returned, so that a bad new
    /// bundle can never silently drop a map that is being served.
    pub fn reload_maps_dir(&self, dir: &Path) -> anyhow::Result<Self> {
        let maps = MapSet::load_dir(dir, &Self::policy(&self.cfg, &self.served_model_sha256), false)?;
        Ok(Self {
            maps,
            queue: self.queue.clone(),
            glue: self.glue.clone(),
            cfg: self.cfg.clone(),
            batches: self.batches.clone(),
            served_model_sha256: self.served_model_sha256.clone(),
            fusion_key: self.fusion_key.clone(),
        })
    }

    /// The maps folder this localizer was loaded from, if it was loaded from one.
    pub fn maps_dir(&self) -> Option<&Path> {
        self.maps.dir()
    }

    /// Bundles refused by `from_maps_dir_tolerant`.
    pub fn map_failures(&self) -> &[MapLoadFailure] {
        self.maps.failures()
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
        self.maps.summaries()
    }

    /// Packed sub-maps held for the next queries, over every map.
    pub fn cached_submaps(&self) -> usize {
        self.maps.cached_submaps()
    }

    /// Ids of the maps whose coverage intersects the circle.
    pub fn coverage(&self, lat: f64, lon: f64, radius_m: f64) -> Vec<String> {
        self.maps.coverage(lat, lon, radius_m)
    }

    /// What a viewer draws of map `id` (at most `max_points` points); `None` for an unknown id.
    pub fn scene(&self, id: &str, max_points: usize) -> Option<crate::map::scene::MapScene> {
        self.maps.by_id(id).map(|m| crate::map::scene::scene(&m.map, &m.version, max_points))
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
        self.localize_validated(image, sensor::validate(meta)?, opts)
    }

    /// The pipeline on metadata that has been validated already (the server validates it once,
    /// before admission).
    pub fn localize_validated(&self, image: &[u8], req: ValidatedRequest, opts: &QueryOptions) -> Result<LocalizeResult, LocalizeError> {
        match self.observe(image, req, opts)? {
            Observed::Ready(obs) => self.localize_observed(obs, opts),
            Observed::NoCoverage(result) => Ok(result),
        }
    }

    /// The whole pipeline on one frame of a sequence: the result, and what fusion needs (the
    /// answering pass's correspondences, the GPS gate, the inlier threshold for this frame).
    pub fn localize_frame(&self, image: &[u8], req: ValidatedRequest, opts: &QueryOptions) -> Result<FrameOutcome, LocalizeError> {
        match self.observe(image, req, opts)? {
            Observed::NoCoverage(result) => Ok(FrameOutcome { result, matches: None, gps: None, reproj_threshold_px: 0.0 }),
            Observed::Ready(obs) => {
                let gps = obs.prior.position_enu.zip(obs.prior.radius_m);
                let scale = obs.camera.width.max(obs.camera.height) as f64 / 1024.0;
                let reproj_threshold_px = opts.reproj_threshold_px.unwrap_or(self.cfg.reproj_threshold_px) * scale;
                let (result, matches) = self.localize_observed_matches(obs, opts)?;
                Ok(FrameOutcome { result, matches, gps, reproj_threshold_px })
            }
        }
    }

    /// Stages 1–3: decoded frame, camera, map, sensor prior and features.
    pub fn observe(&self, image: &[u8], mut req: ValidatedRequest, opts: &QueryOptions) -> Result<Observed<'_>, LocalizeError> {
        let t_start = Instant::now();
        let mut timing = BTreeMap::new();
        let long_side = opts.long_side.or(req.query_long_side).unwrap_or(self.cfg.long_side);
        let limits = ImageLimits { max_pixels: self.cfg.max_pixels, ..Default::default() };
        let img = features::decode_image_for(image, &limits, long_side, self.cfg.decode_headroom)
            .map_err(|e| LocalizeError::validation("image", e.to_string(), "a JPEG or PNG image"))?;
        if req.gps.is_none() && !opts.no_exif_gps {
            req.gps = img.exif.gps.as_ref().and_then(sensor::validate::ValidGps::from_exif);
        }
        let camera = camera::query_camera(req.camera.as_ref(), &img)?;
        lap(&mut timing, "decode", t_start);

        let gps = req.gps.as_ref().map(|g| (g, self.cfg.prior.coverage_radius_m(g.horizontal_accuracy_m)));
        let Some(map) = self.maps.select(req.map.as_deref(), gps)? else {
            return Ok(Observed::NoCoverage(not_localized(None, Reason::NoMapCoverage, timing, t_start, &req)));
        };
        let prior = SensorPrior::from_request(&req, map.map.enu_frame(), &self.cfg.prior);
        if self.matcher_for(&req, opts) == Matcher::Lighterglue && !map.map.has_keypoints() {
            return Err(LocalizeError::validation(
                "matcher",
                format!("map '{}' has no per-reference keypoints (bundle format 1), which lighterglue matches against", map.map.id()),
                "direct or auto with this map; or rebuild it with `sensloc map build` (format 2)",
            ));
        }

        let t_pre = Instant::now();
        let mut input = features::preprocess(&img, long_side);
        // The brightness of the frame as shot: it also picks θ and `auto`'s path.
        let brightness = matching::mean_brightness_chw(&input.chw);
        if self.cfg.low_light.applies(brightness) {
            self.cfg.low_light.apply(&mut input.chw, input.width as usize, input.height as usize);
        }
        lap(&mut timing, "preprocess", t_pre);
        let ex = self.queue.extract(input).map_err(feature_error)?;
        timing.insert("queue".into(), ex.queue_ms);
        timing.insert("inference".into(), ex.inference_ms);
        Ok(Observed::Ready(Observation { req, camera, map, prior, features: ex.features, brightness, timing, t_start }))
    }

    /// Stages 4–7 on an observed query.
    pub fn localize_observed(&self, obs: Observation, opts: &QueryOptions) -> Result<LocalizeResult, LocalizeError> {
        self.localize_observed_matches(obs, opts).map(|(r, _)| r)
    }

    /// Stages 4–7, and the answering pass's correspondences (for fusion).
    pub fn localize_observed_matches(&self, mut obs: Observation, opts: &QueryOptions) -> Result<(LocalizeResult, Option<FrameMatches>), LocalizeError> {
        let t_start = obs.t_start;
        let mut result = not_localized(Some(obs.map), Reason::NoCandidates, BTreeMap::new(), t_start, &obs.req);

        // 4. Sensor-guided retrieval → sub-map.
        let t = Instant::now();
        let retrieved = self.retrieve(&obs, opts);
        lap(&mut obs.timing, "retrieval", t);
        result.retrieval = retrieved.info.clone();
        if retrieved.points.is_empty() {
            result.timing_ms = finish(obs.timing, t_start);
            return Ok((result, None));
        }

        // 5–7. Matching, gravity-guided LO-RANSAC PnP, decision. `auto` runs direct and
        // LighterGlue together on a dark frame; otherwise direct first, and both only when direct
        // gave no confident pose.
        let matcher = self.matcher_for(&obs.req, opts);
        // The direct matcher's correspondences, computed once even when `auto` falls back.
        let mut direct = None;
        let mut solve = |obs: &mut Observation, how, result, stage| self.match_and_solve(obs, &retrieved, how, opts, result, stage, &mut direct);
        let result = match matcher {
            Matcher::Direct => solve(&mut obs, Correspond::Direct, result, "")?,
            Matcher::Lighterglue => solve(&mut obs, Correspond::Glue, result, "")?,
            Matcher::Auto if obs.map().has_keypoints() && obs.brightness.is_some_and(|b| b < self.cfg.auto_both_below_brightness) => {
                solve(&mut obs, self.cfg.fallback, result, "")?
            }
            Matcher::Auto => {
                let direct = solve(&mut obs, Correspond::Direct, result.clone(), "")?;
                if direct.0.status == Status::Localized || !obs.map().has_keypoints() {
                    direct
                } else {
                    let glue = solve(&mut obs, self.cfg.fallback, result, "fallback_")?;
                    // The timing of both passes, whichever answers.
                    let chosen = if glue.0.status == Status::Localized || glue.0.inliers.num_inliers > direct.0.inliers.num_inliers { glue } else { direct };
                    (LocalizeResult { timing_ms: finish(obs.timing.clone(), t_start), ..chosen.0 }, chosen.1)
                }
            }
        };
        Ok(result)
    }

    /// The request's matcher, unless evaluation overrides it, else the configured default.
    pub fn matcher_for(&self, req: &ValidatedRequest, opts: &QueryOptions) -> Matcher {
        opts.matcher.or(req.matcher).unwrap_or(self.cfg.default_matcher)
    }

    /// Stages 5–7 with one matcher; stage timings are recorded as `{stage}matching`, `{stage}pose`.
    /// `direct` holds the direct matcher's correspondences once they have been computed.
    #[allow(clippy::too_many_arguments)]
    fn match_and_solve(
        &self,
        obs: &mut Observation,
        retrieved: &Retrieved,
        how: Correspond,
        opts: &QueryOptions,
        mut result: LocalizeResult,
        stage: &str,
        direct: &mut Option<Correspondences>,
    ) -> Result<(LocalizeResult, Option<FrameMatches>), LocalizeError> {
        let t_start = obs.t_start;
        result.matcher = how.name().to_string();

        // 5. 2D-3D matching: direct (dual-softmax + MNN over the sub-map, sub-pixel refinement)
        // or LighterGlue against the best references' keypoints, lifted through their points.
        let t = Instant::now();
        let c = match how {
            Correspond::Glue => self.correspond_lighterglue(obs, &retrieved.references, stage)?,
            Correspond::Direct | Correspond::Both => {
                let mut c = match direct {
                    Some(d) => d.clone(),
                    None => {
                        let theta = opts.theta.unwrap_or_else(|| self.cfg.matcher.threshold_for(obs.req.is_night(), obs.brightness));
                        direct.insert(self.correspond(obs, &retrieved.points, &self.cfg.matcher, theta)?).clone()
                    }
                };
                if how == Correspond::Both {
                    let g = self.correspond_lighterglue(obs, &retrieved.references, stage)?;
                    c.points2d.extend(g.points2d);
                    c.points3d.extend(g.points3d);
                    c.confidence.extend(g.confidence);
                }
                c
            }
        };
        let (p2, p3) = (&c.points2d, &c.points3d);
        lap(&mut obs.timing, &format!("{stage}matching"), t);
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
            result.timing_ms = finish(obs.timing.clone(), t_start);
            return Ok((result, frame_matches(&obs.camera, &c, None)));
        }
        let scale = obs.camera.width.max(obs.camera.height) as f64 / 1024.0;
        let mut popts = AbsolutePoseOptions::with_threshold(mode, opts.reproj_threshold_px.unwrap_or(self.cfg.reproj_threshold_px) * scale);
        popts.gravity_threshold_deg = obs.prior.gravity_gate_deg.unwrap_or(self.cfg.prior.tau_eps_deg);
        popts.ransac.seed = self.cfg.ransac_seed;
        let est = pose::estimate_absolute_pose(p2, p3, &obs.camera, gravity, &popts);
        lap(&mut obs.timing, &format!("{stage}pose"), t);
        let est = match est {
            Ok(e) => e,
            Err(pose::PoseError::NoPoseFound(_)) | Err(pose::PoseError::DegeneratePoints(_)) => {
                result.reason = Some(Reason::PoseNotFound);
                result.timing_ms = finish(obs.timing.clone(), t_start);
                return Ok((result, frame_matches(&obs.camera, &c, None)));
            }
            Err(e) => return Err(internal(e)),
        };
        let polish = self.cfg.guided.enabled && est.stats.num_inliers < self.cfg.guided.max_first_pass_inliers;
        let est = if polish { self.polish_by_projection(obs, retrieved, &c, est, gravity, &popts, stage) } else { est };
        let s = &est.stats;
        result.inliers = InlierStats {
            num_matches: p2.len(),
            num_inliers: s.num_inliers,
            inlier_ratio: s.inlier_ratio,
            median_reproj_error_px: s.median_reproj_error_px,
            ransac_trials: s.trials,
            gravity_rejected: s.gravity_rejected,
        };

        // 7. Decision and response. A refused pose is never returned as if it were one, but it
        // is kept as the `candidate` for evaluation.
        let accuracy = decision::accuracy(&est, self.cfg.decision.accuracy_inflation);
        let gps = obs.prior.position_enu.zip(obs.prior.radius_m);
        let verdict = decision::judge(&self.cfg.decision, s.num_inliers, p2.len(), accuracy.as_ref(), &est.pose.centre(), gps);
        result.accuracy = accuracy;
        result.reason = verdict;
        result.candidate = Some(Rigid { rotation_wxyz: est.pose.to_wxyz(), translation: est.pose.translation.into() });
        if verdict.is_none() {
            result.status = Status::Localized;
            fill_pose(&mut result, &est.pose, &obs.map.map);
        }
        result.timing_ms = finish(obs.timing.clone(), t_start);
        let single = verdict.is_none().then_some((est.pose, est.covariance));
        Ok((result, frame_matches(&obs.camera, &c, single)))
    }

    /// Stage 6b (for a first pass under `guided.max_first_pass_inliers`): the pose polished on its
    /// inliers and on the sub-map points found near where it projects them (`matching::guided`).
    /// Those matches are drawn towards the pose that found them, so the inlier figures, the
    /// covariance and hence the decision stay the first pass's; and a polished pose that loses a
    /// tenth of the first pass's inliers is not taken.
    #[allow(clippy::too_many_arguments)]
    fn polish_by_projection(
        &self,
        obs: &mut Observation,
        retrieved: &Retrieved,
        c: &Correspondences,
        est: pose::AbsolutePoseResult,
        gravity: Option<(Vector3<f64>, f64)>,
        popts: &AbsolutePoseOptions,
        stage: &str,
    ) -> pose::AbsolutePoseResult {
        let t = Instant::now();
        let map = &obs.map.map;
        let mut desc = Vec::new();
        map.gather_descriptors(&retrieved.points, &mut desc);
        let projected: Vec<(u32, [f64; 2])> = retrieved
            .points
            .iter()
            .enumerate()
            .filter_map(|(row, &id)| obs.camera.project(&est.pose.transform(&map.point_position(id as usize))).map(|p| (row as u32, [p.x, p.y])))
            .collect();
        let found = matching::guided::search_by_projection(&obs.features, &desc, &projected, &self.cfg.guided, self.cfg.matcher.min_cell_reliability);
        // The first pass's inliers, then the points found that they do not already hold.
        let key = |x: &Vector3<f64>| [x.x.to_bits(), x.y.to_bits(), x.z.to_bits()];
        let first: Vec<usize> = (0..c.points2d.len()).filter(|&i| est.inliers[i]).collect();
        let held: std::collections::HashSet<[u64; 3]> = first.iter().map(|&i| key(&c.points3d[i])).collect();
        let mut p2: Vec<Vector2<f64>> = first.iter().map(|&i| c.points2d[i]).collect();
        let mut p3: Vec<Vector3<f64>> = first.iter().map(|&i| c.points3d[i]).collect();
        for m in &found {
            let x = map.point_position(retrieved.points[m.point as usize] as usize);
            if !held.contains(&key(&x)) {
                p2.push(Vector2::new(m.xy[0], m.xy[1]));
                p3.push(x);
            }
        }
        let added = p2.len() - first.len();
        let polished = pose::polish_absolute_pose(&p2, &p3, &obs.camera, gravity, &est.pose, popts);
        lap(&mut obs.timing, &format!("{stage}guided"), t);
        tracing::debug!(found = found.len(), added, "search by projection");
        match polished {
            Ok(p) if 10 * p.inliers[..first.len()].iter().filter(|&&b| b).count() >= 9 * first.len() => pose::AbsolutePoseResult { pose: p.pose, ..est },
            _ => est,
        }
    }

    /// Stage 4: the sensor gate, VLAD ranking, top-k, and the sub-map's point ids.
    pub fn retrieve(&self, obs: &Observation, opts: &QueryOptions) -> Retrieved {
        let map = &obs.map.map;
        let top_k = opts.top_k.unwrap_or(self.cfg.top_k);
        let gate = |prior: &SensorPrior| retrieval::sensor_gate(prior, &obs.map.axes, &|xy, r| map.images_within(xy, r));
        let (chosen, gated, gate_name) = if let Some(refs) = &opts.references {
            let refs: Vec<usize> = refs.iter().copied().filter(|&i| i < map.num_images()).take(top_k).collect();
            (refs, None, "GIVEN".to_string())
        } else {
            let gated = match opts.gate {
                Gate::None => retrieval::Gated { candidates: (0..map.num_images()).collect(), num_in_radius: map.num_images(), outcome: GateOutcome::Ungated },
                Gate::AxisGps => gate(&obs.prior),
                Gate::Gps => gate(&SensorPrior { heading_deg: None, axis_gate_deg: None, ..obs.prior.clone() }),
                Gate::Axis => gate(&SensorPrior { position_enu: None, radius_m: None, ..obs.prior.clone() }),
            };
            let query_global = vlad::encode(map.vlad_centroids(), &obs.features.descriptors);
            let chosen = retrieval::rank_top_k(&query_global, &gated.candidates, |i| map.global_descriptor(i), top_k).into_iter().map(|c| c.0).collect();
            let name = gated.outcome.name().to_string();
            (chosen, Some(gated), name)
        };
        // The prior frustum prunes only when the prior held: a widened or failed gate, or
        // references given by evaluation, say nothing about where the camera is.
        let frustum = match gated.as_ref().map(|g| g.outcome) {
            Some(GateOutcome::Gated) if self.cfg.frustum_sigmas > 0.0 => retrieval::PriorFrustum::new(&obs.prior, &obs.camera, self.cfg.frustum_sigmas),
            _ => None,
        };
        let keep = |id: u32| frustum.as_ref().is_none_or(|f| f.may_see(&map.point_position(id as usize)));
        let (submap, pruned) = retrieval::sub_map(&chosen, |i| map.image_points(i), keep, self.cfg.max_points);
        let info = RetrievalInfo {
            num_in_radius: gated.as_ref().map_or(map.num_images(), |g| g.num_in_radius),
            num_gated: gated.as_ref().map_or(chosen.len(), |g| g.candidates.len()),
            gate: gate_name,
            fell_back: gated.is_some_and(|g| g.outcome == GateOutcome::FellBack),
            reference_ids: chosen.iter().map(|&i| map.images()[i].name.clone()).collect(),
            num_submap_points: submap.len(),
            num_pruned_points: pruned,
        };
        Retrieved { points: submap, references: chosen, info }
    }

    /// Stage 5: 2D-3D correspondences of the sub-map's points under `matcher` at θ = `theta`.
    pub fn correspond(&self, obs: &Observation, submap: &[u32], matcher: &MatcherConfig, theta: f32) -> Result<Correspondences, LocalizeError> {
        let map = &obs.map.map;
        let packed = obs.map.submaps.get(submap, matcher.dual_softmax.product, self.cfg.submap_cache, |rows| map.gather_descriptors(submap, rows)).map_err(internal)?;
        let corr = matching::match_and_refine_packed(&obs.features, &packed.rows, &packed.packed, matcher, theta).map_err(internal)?;
        Ok(Correspondences {
            points2d: corr.iter().map(|c| Vector2::new(c.xy[0], c.xy[1])).collect(),
            points3d: corr.iter().map(|c| map.point_position(submap[c.point as usize] as usize)).collect(),
            confidence: corr.iter().map(|c| c.confidence).collect(),
        })
    }

    /// Stage 5 with LighterGlue: the query's strongest XFeat keypoints against the keypoints of
    /// the best `lighterglue.references` references (one run per reference, or one joint run
    /// over them side by side), lifted to 2D-3D.
    pub fn correspond_lighterglue(&self, obs: &mut Observation, references: &[usize], stage: &str) -> Result<Correspondences, LocalizeError> {
        let map = &obs.map.map;
        let cfg = &self.cfg.lighterglue;
        let t = Instant::now();
        let kcfg = features::KeypointConfig { max_keypoints: cfg.query_keypoints, ..Default::default() };
        let kps = features::keypoints::detect(&obs.features, &kcfg);
        let query = lighterglue::query_set(&kps, obs.camera.width, obs.camera.height, cfg.query_keypoints);
        let mut sets = Vec::new();
        let mut points = Vec::new();
        for &i in references.iter().take(cfg.references) {
            let Some(kps) = map.image_keypoints(i) else { continue };
            let cam = map.camera_of(i);
            let (set, ids) = lighterglue::reference_set(&kps, cam.width, cam.height, cfg.reference_keypoints);
            sets.push(set);
            points.push(ids);
        }
        if cfg.joint && sets.len() > 1 {
            sets = vec![lighterglue::KeypointSet::side_by_side(&sets)];
            points = vec![points.concat()];
        }
        lap(&mut obs.timing, &format!("{stage}keypoints"), t);
        let out = self.glue.run(GlueJob { query, references: sets, min_score: cfg.min_score }).map_err(feature_error)?;
        obs.timing.insert(format!("{stage}lighterglue_queue"), out.queue_ms);
        obs.timing.insert(format!("{stage}lighterglue"), out.inference_ms);
        let lifted = lighterglue::lift(&points, &out.matches);
        Ok(Correspondences {
            points2d: lifted.iter().map(|l| Vector2::from(kps[l.query as usize].xy)).collect(),
            points3d: lifted.iter().map(|l| map.point_position(l.point as usize)).collect(),
            confidence: lifted.iter().map(|l| l.score).collect(),
        })
    }
}

fn frame_matches(camera: &pose::Camera, c: &Correspondences, single: Option<(CamFromWorld, Option<nalgebra::Matrix6<f64>>)>) -> Option<FrameMatches> {
    Some(FrameMatches { camera: camera.clone(), correspondences: c.clone(), single })
}

fn not_localized(map: Option<&LoadedMap>, reason: Reason, timing: BTreeMap<String, f64>, t_start: Instant, req: &ValidatedRequest) -> LocalizeResult {
    let (id, version) = map.map_or(("", ""), |m| (m.map.id(), m.version.as_str()));
    LocalizeResult { timing_ms: finish(timing, t_start), capture_time: req.capture_time.clone(), ..LocalizeResult::not_localized(reason, id, version) }
}

fn lap(timing: &mut BTreeMap<String, f64>, name: &str, t: Instant) {
    timing.insert(name.to_string(), t.elapsed().as_secs_f64() * 1e3);
}

pub(crate) fn fill_pose(result: &mut LocalizeResult, pose: &CamFromWorld, map: &Map) {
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

fn feature_error(e: FeatureError) -> LocalizeError {
    match e {
        FeatureError::Overloaded { capacity } => LocalizeError::Overloaded(format!("{capacity} requests already in the feature queue")),
        other => LocalizeError::Internal(other.to_string()),
    }
}

fn internal(e: impl std::fmt::Display) -> LocalizeError {
    LocalizeError::Internal(e.to_string())
}

/// The key of `fusion_state`: from the configured secret, so that states survive a restart and
/// are shared by replicas; else a random one (states then last until the process ends).
fn fusion_key(cfg: &LocalizerConfig) -> anyhow::Result<crate::fusion::state::StateKey> {
    use crate::fusion::state::StateKey;
    match &cfg.fusion_secret {
        Some(s) => StateKey::from_secret(s.as_bytes()).map_err(|e| anyhow::anyhow!("fusion secret: {e}")),
        None => Ok(StateKey::random()),
    }
}

/// The LighterGlue queue: as many queries in flight as the feature queue admits.
fn start_glue_queue(cfg: &LocalizerConfig) -> anyhow::Result<GlueQueue> {
    let model = match &cfg.lighterglue_model {
        Some(p) => p.clone(),
        None => lighterglue::default_model_path()?,
    };
    let runtime = RuntimeConfig { intra_threads: cfg.intra_threads, ..Default::default() };
    Ok(GlueQueue::start_loading(move || lighterglue::LighterGlue::load(&model, &runtime), cfg.queue_capacity, INFERENCE_NICE)?)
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
