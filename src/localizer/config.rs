//! Every knob of the pipeline, with the calibrated defaults, and the per-query switches that
//! evaluation uses (the server always runs the defaults).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::decision::DecisionConfig;
use crate::features;
use crate::matching::lighterglue::LighterGlueConfig;
use crate::matching::{Matcher, MatcherConfig};
use crate::pose::PoseMode;
use crate::sensor::PriorConfig;

/// How much lower the feature network's threads run than the request threads (nice steps): on
/// a saturated CPU, parsing, admission and 429s must not wait behind a convolution. Measured on
/// the 2-core machine at 2× capacity: 94.4 % of the 429s within 10 ms at 0, 98.2 % at 10
/// (`loadtest/capacity.sh`, docs/capacity.md).
pub const INFERENCE_NICE: i32 = 10;

/// Query network long side. The map is built at 640; querying at 800 (800×600 for lund's
/// 1024×768) halves the worst demo error (0.89 → 0.41 m on query 21, README "Calibration"),
/// since a coarse cell shrinks from 12.8 to 10.2 original pixels.
pub const QUERY_LONG_SIDE: u32 = 800;

/// Every knob of the pipeline; defaults are the calibrated values (README, "Calibration").
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct LocalizerConfig {
    pub prior: PriorConfig,
    /// Retrieval: references kept after ranking, and the sub-map's point cap.
    pub top_k: usize,
    pub max_points: usize,
    /// Sub-maps whose packed descriptors each map keeps for the next queries that retrieve the
    /// same points (0: pack every query's anew).
    pub submap_cache: usize,
    /// The sub-map keeps only points that a camera within this many σ of the GPS and compass
    /// (and within the gravity tolerance) could see (0: no pruning).
    pub frustum_sigmas: f64,
    pub matcher: MatcherConfig,
    /// The matcher a request without `matcher` gets. `auto`, chosen on the development
    /// benchmark's calibration half (README, "Night"): direct alone by day, and the night
    /// recall of direct + LighterGlue.
    pub default_matcher: Matcher,
    /// What `auto` runs when direct is not confident: both matchers' correspondences in one
    /// RANSAC (calibration half, night: 80/80/80 against 53/60/60 for LighterGlue's alone).
    pub fallback: super::Correspond,
    /// Mean luma in [0, 1] under which `auto` runs its fallback at once instead of direct first
    /// (0: never). 0.3 lies between the brightest low-light query (0.22) and the darkest day
    /// query (0.41) of the calibration half, where running both at once raised night from
    /// 73/100/100 to 93/100/100 and dark from 80/100/100 to 93/100/100.
    pub auto_both_below_brightness: f32,
    pub lighterglue: LighterGlueConfig,
    /// The LighterGlue model; None finds `models/lighterglue/lighterglue_L3.onnx`.
    pub lighterglue_model: Option<PathBuf>,
    /// None: up2p when gravity is known, else p3p.
    pub pose_mode: Option<PoseMode>,
    /// RANSAC inlier threshold in pixels for a 1024-pixel long side; scaled with the image.
    pub reproj_threshold_px: f64,
    pub ransac_seed: u64,
    pub decision: DecisionConfig,
    /// Sequence fusion of frames that carry odometry.
    pub fusion: crate::fusion::FusionConfig,
    /// Secret of the `fusion_state` signature (`SENSLOC_FUSION_SECRET`); never serialized.
    #[serde(skip)]
    pub fusion_secret: Option<String>,
    /// Contrast remapping of a dark query's grey before the network; off (`none`), which the
    /// calibration half chose over CLAHE, gamma and denoising (docs/eval.md, "Low-light contrast").
    pub low_light: features::low_light::LowLightConfig,
    /// Search by projection after the first pose (`matching::guided`).
    pub guided: crate::matching::guided::GuidedConfig,
    /// Network input long side.
    pub long_side: u32,
    /// A JPEG query is decoded at the smallest DCT scale (1/2, 1/4, 1/8) that keeps its long
    /// side at least this × the network's (`features::decode_image_for`); 0 decodes in full.
    pub decode_headroom: f64,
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
        Self {
            prior: PriorConfig::default(),
            top_k: 10,
            max_points: 8000,
            submap_cache: 4,
            frustum_sigmas: 3.0,
            matcher: MatcherConfig::default(),
            default_matcher: Matcher::Auto,
            fallback: super::Correspond::Both,
            auto_both_below_brightness: 0.3,
            lighterglue: LighterGlueConfig::default(),
            lighterglue_model: None,
            pose_mode: None,
            reproj_threshold_px: 12.0,
            ransac_seed: 0,
            decision: DecisionConfig::default(),
            fusion: crate::fusion::FusionConfig::default(),
            fusion_secret: None,
            low_light: features::low_light::LowLightConfig::default(),
            guided: crate::matching::guided::GuidedConfig::default(),
            long_side: QUERY_LONG_SIDE,
            decode_headroom: 1.0,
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

/// Which sensor prior gates the references before VLAD ranking (the paper's Tables 2 and 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Gate {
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
    #[default]
    #[serde(rename = "axis+gps")]
    AxisGps,
}

impl Gate {
    pub const ALL: [Gate; 4] = [Gate::None, Gate::Axis, Gate::Gps, Gate::AxisGps];

    pub fn name(self) -> &'static str {
        match self {
            Gate::None => "none",
            Gate::Axis => "axis",
            Gate::Gps => "gps",
            Gate::AxisGps => "axis+gps",
        }
    }
}

/// Per-query switches for evaluation and ablations; the server uses the defaults.
#[derive(Debug, Clone, Default)]
pub struct QueryOptions {
    /// Ignore the image's EXIF GPS when the request has none (to simulate "no GPS").
    pub no_exif_gps: bool,
    pub pose_mode: Option<PoseMode>,
    pub theta: Option<f32>,
    pub top_k: Option<usize>,
    /// RANSAC threshold (px at a 1024-pixel long side).
    pub reproj_threshold_px: Option<f64>,
    pub gate: Gate,
    /// Use exactly these reference images (indices into the map) instead of gating and ranking.
    pub references: Option<Vec<usize>>,
    /// Overrides the request's matcher.
    pub matcher: Option<Matcher>,
    /// Overrides the request's query long side.
    pub long_side: Option<u32>,
}
