//! `sensloc map build|inspect|plot|synth` and `sensloc bench map-load`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};

use crate::map::build::{build_map, BuildConfig, Georef, Triangulate};
use crate::map::bundle::{LoadOptions, Map};
use crate::map::{georef, inspect, plot, synth};

#[derive(clap::Subcommand)]
pub enum MapCommand {
    /// Build a map bundle from a COLMAP model and its images.
    Build(BuildArgs),
    /// Print a human summary of a map bundle (validates it fully).
    Inspect {
        dir: PathBuf,
        /// Skip the sha256 checks (for very large maps).
        #[arg(long)]
        skip_verify: bool,
    },
    /// Draw a top-down PNG: points, camera centres, viewing directions, scale bar; or, with
    /// --image, one reference with its keypoints (green: triangulated, red: not).
    Plot {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Longest side of the image in pixels.
        #[arg(long, default_value_t = 1600)]
        size: u32,
        #[arg(long)]
        skip_verify: bool,
        /// A reference image name (e.g. 12.jpg): draw its keypoints over the photo instead.
        #[arg(long, requires = "images")]
        image: Option<String>,
        /// Folder of the reference photos (with --image).
        #[arg(long)]
        images: Option<PathBuf>,
    },
    /// Write held-out evaluation queries (queries.jsonl + images) from a COLMAP model.
    Queries(QueriesArgs),
    /// Write a synthetic (benchmark-only) map bundle of a given size.
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1_000_000)]
        points: usize,
        #[arg(long, default_value_t = 2000)]
        images: usize,
        /// Observations per point.
        #[arg(long, default_value_t = 4)]
        track_len: usize,
        #[arg(long, default_value_t = 64)]
        vlad_k: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Record this feature model's sha256 (the served one: models/xfeat/xfeat_dynamic.onnx), so that a server
        /// running it loads the bundle: for viewer and load tests (its points match nothing)
        #[arg(long)]
        feature_model: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("georef").required(true).args(["origin", "align_to_gps"])))]
pub struct BuildArgs {
    /// COLMAP model directory (cameras/images/points3D as .bin or .txt).
    #[arg(long)]
    pub colmap: PathBuf,
    /// Directory of the reference images named in the model.
    #[arg(long)]
    pub images: PathBuf,
    /// The model is already local ENU about this WGS84 origin: LAT,LON,ALT.
    #[arg(long, allow_hyphen_values = true)]
    pub origin: Option<String>,
    /// Estimate the SfM → ENU similarity from the images' EXIF GPS (robust Umeyama).
    #[arg(long)]
    pub align_to_gps: bool,
    /// Inlier threshold for --align-to-gps, metres.
    #[arg(long, default_value_t = 15.0)]
    pub gps_threshold: f64,
    /// File of image names to leave out (one per line, `#` comments).
    #[arg(long)]
    pub exclude: Option<PathBuf>,
    /// Display name; the map id is derived from it unless --id is given.
    #[arg(long)]
    pub name: Option<String>,
    /// Map id ([a-z0-9_-]{1,64}); default: from --name, else the output folder's name.
    #[arg(long)]
    pub id: Option<String>,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = crate::features::DEFAULT_LONG_SIDE)]
    pub long_side: u32,
    #[arg(long, default_value_t = 64)]
    pub vlad_k: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Inference batch size (1 keeps the bundle bit-reproducible).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Decode/sampling threads feeding the feature queue.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// XFeat ONNX model (default: models/xfeat/xfeat_dynamic.onnx).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long)]
    pub no_progress: bool,
    /// Where the 3D points come from: `xfeat` re-triangulates XFeat keypoints with COLMAP from
    /// the model's poses (needs `bash scripts/setup.sh --mapping`); `colmap` keeps the model's
    /// points; `both` keeps them beside the XFeat-triangulated ones.
    #[arg(long, value_enum, default_value_t = TriangulateArg::Colmap)]
    pub triangulate: TriangulateArg,
    /// XFeat keypoints per reference, highest score first (`--triangulate xfeat`).
    #[arg(long, default_value_t = 4096)]
    pub max_keypoints: usize,
    /// Network long side of keypoint detection; 0 = the full image up to 1600 px. Descriptors
    /// are stored at --long-side (the query scale) either way.
    #[arg(long, default_value_t = 0)]
    pub keypoint_long_side: u32,
    /// Covisible pairs per reference (`--triangulate xfeat`).
    #[arg(long, default_value_t = 10)]
    pub pairs_per_image: usize,
    /// COLMAP drops triangulated observations reprojecting further than this, px (`--triangulate xfeat`).
    #[arg(long, default_value_t = crate::map::build::DEFAULT_MAX_REPROJ_ERROR_PX)]
    pub max_reproj_error: f64,
    /// Largest distance between the centres of a pair, metres (`--triangulate xfeat`).
    #[arg(long, default_value_t = 40.0)]
    pub pair_max_distance: f64,
    /// How reference pairs are matched (`--triangulate xfeat`): mutual nearest neighbours, or
    /// LighterGlue on each image's strongest --glue-keypoints
    #[arg(long, value_enum, default_value_t = PairMatcherArg::Mnn)]
    pub pair_matcher: PairMatcherArg,
    /// Keypoints per reference given to LighterGlue (`--pair-matcher lighterglue`)
    #[arg(long, default_value_t = 2048)]
    pub glue_keypoints: usize,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum PairMatcherArg {
    Mnn,
    Lighterglue,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum TriangulateArg {
    Colmap,
    Xfeat,
    Both,
}

#[derive(clap::Args)]
pub struct QueriesArgs {
    #[arg(long)]
    pub colmap: PathBuf,
    #[arg(long)]
    pub images: PathBuf,
    /// File of image names (one per line, `#` comments): the held-out frames.
    #[arg(long)]
    pub names: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Value of `request.map` (omitted when absent).
    #[arg(long)]
    pub map_id: Option<String>,
    #[arg(long, default_value = "queries")]
    pub id_prefix: String,
    #[arg(long, default_value = "day")]
    pub condition: String,
    #[arg(long, default_value_t = 10.0)]
    pub heading_sigma: f64,
    #[arg(long, default_value_t = 0.5)]
    pub gravity_sigma: f64,
    #[arg(long, default_value_t = 10.0)]
    pub default_gps_accuracy: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn read_name_list(f: &std::path::Path) -> anyhow::Result<Vec<String>> {
    let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
    Ok(text.lines().map(|l| l.split('#').next().unwrap_or("").trim().to_string()).filter(|l| !l.is_empty()).collect())
}

#[derive(clap::Args)]
pub struct MapLoadArgs {
    pub dir: PathBuf,
    #[arg(long)]
    pub skip_verify: bool,
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
}

fn slug(s: &str) -> String {
    let mut out: String = s.to_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '-' }).collect();
    out.truncate(64);
    out
}

pub fn run(cmd: MapCommand) -> anyhow::Result<()> {
    match cmd {
        MapCommand::Build(a) => run_build(a),
        MapCommand::Inspect { dir, skip_verify } => {
            let map = Map::load(&dir, &LoadOptions { verify_checksums: !skip_verify })?;
            print!("{}", inspect::summary(&map));
            Ok(())
        }
        MapCommand::Plot { dir, out, size, skip_verify, image, images } => {
            let map = Map::load(&dir, &LoadOptions { verify_checksums: !skip_verify })?;
            let img = match (&image, &images) {
                (Some(name), Some(folder)) => {
                    let i = map.images().iter().position(|im| &im.name == name).with_context(|| format!("{name} is not a reference of {}", dir.display()))?;
                    let path = folder.join(name);
                    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
                    let photo = crate::features::decode_image(&bytes, &crate::features::ImageLimits::default()).with_context(|| path.display().to_string())?;
                    plot::render_keypoints(&map, i, &photo.rgb).with_context(|| format!("{} has no keypoints (a version-1 bundle); rebuild it with `sensloc map build`", dir.display()))?
                }
                _ => plot::render(&map, size),
            };
            img.save(&out).with_context(|| format!("writing {}", out.display()))?;
            eprintln!("wrote {} ({}x{})", out.display(), img.width(), img.height());
            Ok(())
        }
        MapCommand::Queries(a) => {
            let cfg = crate::map::queries::QueryConfig {
                colmap_dir: a.colmap,
                images_dir: a.images,
                names: read_name_list(&a.names)?,
                out_dir: a.out.clone(),
                map_id: a.map_id,
                id_prefix: a.id_prefix,
                condition: a.condition,
                heading_sigma_deg: a.heading_sigma,
                gravity_sigma_deg: a.gravity_sigma,
                default_gps_accuracy_m: a.default_gps_accuracy,
                seed: a.seed,
            };
            let lines = crate::map::queries::write_queries(&cfg)?;
            eprintln!("wrote {} queries to {}", lines.len(), a.out.join("queries.jsonl").display());
            Ok(())
        }
        MapCommand::Synth { out, points, images, track_len, vlad_k, seed, feature_model } => {
            if points == 0 || images == 0 || points > u32::MAX as usize {
                bail!("--points must be in 1..=4294967295 and --images ≥ 1");
            }
            let t = Instant::now();
            let mut c = synth::generate(&synth::SynthConfig { num_points: points, num_images: images, track_len, vlad_k, seed });
            if let Some(model) = &feature_model {
                c.feature_model_sha256 = crate::map::build::file_sha256(model)?;
            }
            let m = c.write(&out)?;
            eprintln!("wrote synthetic map {} ({} points, {} images, {} observations) in {:.1} s", out.display(), m.num_points, m.num_images, m.num_observations, t.elapsed().as_secs_f64());
            Ok(())
        }
    }
}

fn run_build(a: BuildArgs) -> anyhow::Result<()> {
    let georef = match (&a.origin, a.align_to_gps) {
        (Some(o), false) => Georef::Origin(georef::parse_origin(o)?),
        (None, true) => Georef::AlignToGps { threshold_m: a.gps_threshold },
        _ => bail!("give exactly one of --origin LAT,LON,ALT and --align-to-gps"),
    };
    let name = a.name.clone().unwrap_or_else(|| a.out.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "map".into()));
    let id = a.id.clone().unwrap_or_else(|| slug(&name));
    let mut cfg = BuildConfig::new(a.colmap, a.images, georef, id, a.out);
    cfg.name = name;
    if let Some(f) = &a.exclude {
        cfg.exclude = read_name_list(f)?;
    }
    cfg.long_side = a.long_side;
    cfg.vlad_k = a.vlad_k;
    cfg.seed = a.seed;
    cfg.batch = a.batch;
    cfg.workers = a.workers;
    cfg.model = a.model;
    cfg.progress = !a.no_progress;
    cfg.triangulate = match a.triangulate {
        TriangulateArg::Colmap => Triangulate::Colmap,
        TriangulateArg::Xfeat => Triangulate::Xfeat,
        TriangulateArg::Both => Triangulate::Both,
    };
    cfg.keypoints.max_keypoints = a.max_keypoints;
    cfg.keypoint_long_side = a.keypoint_long_side;
    cfg.max_reproj_error_px = a.max_reproj_error;
    cfg.pairs.per_image = a.pairs_per_image;
    cfg.pairs.max_distance_m = a.pair_max_distance;
    cfg.matching.matcher = match a.pair_matcher {
        PairMatcherArg::Mnn => crate::map::triangulate::PairMatcher::Mnn,
        PairMatcherArg::Lighterglue => crate::map::triangulate::PairMatcher::LighterGlue,
    };
    cfg.matching.glue_keypoints = a.glue_keypoints;
    let s = build_map(&cfg)?;
    println!("built map {:?} in {}", cfg.map_id, cfg.out.display());
    println!("  images        {} ({} excluded)", s.num_images, s.num_excluded);
    println!("  points        {} ({} dropped: < 2 observations left)", s.num_points, s.num_points_dropped);
    println!("  observations  {} ({:.2} per point)", s.num_observations, s.num_observations as f64 / s.num_points.max(1) as f64);
    println!("  keypoints     {} ({} triangulation)", s.num_keypoints, s.triangulate.name());
    if let Some(t) = &s.triangulation {
        println!("  pairs         {} ({} verified, {} without overlap), matches {} raw / {} verified", t.pairs, t.pairs_verified, t.pairs_without_overlap, t.raw_matches, t.verified_matches);
        println!("  triangulation {:.1} s (matching {:.1} s, colmap {:.1} s)", s.triangulation_s, t.match_s, t.colmap_s);
    }
    println!("  features      {:.1} s, {:.2} img/s (mean inference {:.0} ms)", s.extract_s, s.images_per_second, s.mean_inference_ms);
    println!("  k-means       {:.1} s", s.kmeans_s);
    println!("  self-consistency {:.1} % of observations within one cell", 100.0 * s.self_consistency);
    if let Some(r) = &s.align {
        println!("  GPS alignment {} / {} inliers, rmse {:.2} m, median {:.2} m, max {:.2} m, scale {:.4}", r.num_inliers, r.num_with_gps, r.inlier_rmse_m, r.median_m, r.max_m, r.scale);
    }
    println!("  total         {:.1} s ({:.2} s per reference)", s.total_s, s.total_s / s.num_images.max(1) as f64);
    for w in &s.warnings {
        println!("  warning: {w}");
    }
    Ok(())
}

/// Resident set size of this process, bytes (Linux; None elsewhere).
fn rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

/// `sensloc bench map-load DIR`: load time and resident memory per point.
pub fn run_load_bench(a: MapLoadArgs) -> anyhow::Result<()> {
    let opts = LoadOptions { verify_checksums: !a.skip_verify };
    let mut times = Vec::new();
    let mut report = None;
    for _ in 0..a.repeat.max(1) {
        let before = rss_bytes();
        let t = Instant::now();
        let map = Map::load(&a.dir, &opts)?;
        let dt = t.elapsed().as_secs_f64();
        let after = rss_bytes();
        times.push(dt);
        let size = |f: &str| std::fs::metadata(a.dir.join(f)).map(|m| m.len()).unwrap_or(0) as f64;
        // Per-image data: the images file (minus its CSR, counted per point) and the global descriptors.
        let images_file = size(crate::map::bundle::FILE_IMAGES) + size(crate::map::bundle::FILE_GLOBAL);
        let image_structs: f64 = map.images().iter().map(|i| (std::mem::size_of_val(i) + i.name.len()) as f64).sum();
        let csr_bytes = (map.num_observations() * 4 + (map.num_images() + 1) * 8) as f64;
        report = Some((map.num_points(), map.num_images(), map.num_observations(), before.zip(after).map(|(b, a)| a.saturating_sub(b) as f64), images_file, image_structs, csr_bytes));
        drop(map);
    }
    let (np, ni, no, delta, images_file, image_structs, csr) = report.context("no run")?;
    times.sort_by(f64::total_cmp);
    let med = times[times.len() / 2];
    println!("map load ({} checksums): {} points, {} images, {} observations", if a.skip_verify { "without" } else { "with" }, np, ni, no);
    println!("  load time   median {:.3} s over {} runs (min {:.3}, max {:.3}) = {:.3} s per million points", med, times.len(), times[0], times[times.len() - 1], med / (np as f64 / 1e6));
    if let Some(d) = delta {
        // Images (pose arrays, global descriptors, decoded structs) are excluded from the per-point figure;
        // the image → point CSR is counted per point.
        let excl = d - (images_file - csr).max(0.0) - image_structs;
        println!("  resident    +{:.1} MiB after load = {:.1} B/point; excluding images {:.1} B/point (of which CSR {:.1} B/point)", d / 1048576.0, d / np as f64, excl / np as f64, csr / np as f64);
    }
    Ok(())
}
