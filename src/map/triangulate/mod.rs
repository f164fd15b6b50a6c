//! Re-triangulation of a reference model with XFeat keypoints from the known poses, as hloc's
//! `triangulation.py` and the SensLoc paper do before localizing:
//!
//! covisible pairs ([`pairs`]) → mutual-nearest-neighbour matches checked against the known
//! epipolar geometry ([`matches`]) → a COLMAP database ([`database`]) → `colmap
//! point_triangulator` with the poses and cameras held fixed ([`engine`]) → tracks of keypoints.
//!
//! COLMAP is the real external engine here (Debian's 3.8 package); nothing of it is
//! re-implemented. Its work folder is kept beside the output on failure, for its log.

pub mod database;
pub mod engine;
pub mod matches;
pub mod pairs;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::ProgressBar;
use serde::Serialize;

pub use self::matches::{MatchConfig, PairMatcher};
pub use self::pairs::PairConfig;
use super::bundle::MapImage;
use super::colmap::{ColmapError, Reconstruction};
use crate::features::Keypoint;
use crate::pose::Camera;

#[derive(Debug, thiserror::Error)]
pub enum TriangulationError {
    #[error("COLMAP is needed for --triangulate xfeat, but {exe:?} cannot be run ({why}); install it with `{hint}` (Debian's colmap 3.8) or set SENSLOC_COLMAP to its path; `--triangulate colmap` keeps the input model's points instead", hint = engine::INSTALL_HINT)]
    ColmapMissing { exe: PathBuf, why: String },
    #[error("colmap {command} failed ({status}); full log in {log}; its end:\n{tail}")]
    ColmapFailed { command: String, status: String, log: PathBuf, tail: String },
    #[error("writing the COLMAP database: {0}")]
    Database(#[from] rusqlite::Error),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("reading COLMAP's triangulated model: {0}")]
    Model(#[from] ColmapError),
    #[error("LighterGlue pair matching: {0}")]
    Glue(#[from] crate::features::FeatureError),
    #[error("triangulation gave {points} points, fewer than the {min} a usable map needs ({why})")]
    TooFewPoints { points: usize, min: usize, why: String },
}

/// One reference image as the triangulation sees it.
pub struct Reference<'a> {
    pub image: &'a MapImage,
    pub camera: &'a Camera,
    /// COLMAP camera id of the input model.
    pub camera_id: u32,
    pub keypoints: &'a [Keypoint],
    /// The descriptors the pairs are matched with (at the detection resolution), one per keypoint.
    pub match_descriptors: &'a [[f32; crate::features::DESC_DIM]],
    /// Unit global descriptor (pair ranking).
    pub global: &'a [f32],
}

#[derive(Debug, Clone)]
pub struct TriangulationConfig {
    pub pairs: PairConfig,
    pub matching: MatchConfig,
    /// Fewer points than this is an error, never a silently empty map.
    pub min_points: usize,
    /// Observations reprojecting further than this (px) are dropped by COLMAP's filters.
    pub max_reproj_error_px: f64,
    /// COLMAP's threads (1 keeps the build deterministic).
    pub threads: usize,
    pub seed: u64,
    /// Scratch folder (database, models, log); removed after a success.
    pub work_dir: PathBuf,
    /// The reference images (COLMAP reads the point colours from them).
    pub images_dir: PathBuf,
    pub progress: bool,
}

/// A triangulated point: position, colour and its track of (reference index, keypoint index).
#[derive(Debug, Clone, PartialEq)]
pub struct TriPoint {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub track: Vec<(u32, u32)>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct TriangulationStats {
    pub pairs: usize,
    pub pairs_verified: usize,
    /// Pairs dropped for fewer than `min_inliers` verified matches (no real overlap).
    pub pairs_without_overlap: usize,
    pub raw_matches: usize,
    pub verified_matches: usize,
    pub points: usize,
    pub observations: usize,
    pub match_s: f64,
    pub colmap_s: f64,
    pub warnings: Vec<String>,
}

/// LighterGlue with each reference's network input made once: its strongest keypoints (they
/// come strongest first), so a match's indices are the reference's own.
struct Glue {
    model: crate::matching::lighterglue::LighterGlue,
    sets: Vec<crate::matching::lighterglue::KeypointSet>,
}

impl Glue {
    fn new(refs: &[Reference], cfg: &MatchConfig) -> Result<Option<Self>, TriangulationError> {
        use crate::matching::lighterglue::{default_model_path, KeypointSet, LighterGlue};
        if cfg.matcher != PairMatcher::LighterGlue {
            return Ok(None);
        }
        let model = LighterGlue::load(default_model_path()?, &crate::features::RuntimeConfig::default())?;
        let sets = refs
            .iter()
            .map(|r| {
                let n = r.keypoints.len().min(cfg.glue_keypoints);
                let xy = r.keypoints[..n].iter().map(|k| [k.xy[0] as f32, k.xy[1] as f32]);
                KeypointSet::from_pixels(xy, r.match_descriptors[..n].as_flattened().to_vec(), r.camera.width, r.camera.height)
            })
            .collect();
        Ok(Some(Self { model, sets }))
    }

    fn match_pair(&mut self, a: usize, b: usize, min_score: f32) -> Result<Vec<(u32, u32)>, TriangulationError> {
        Ok(self.model.match_pair(&self.sets[a], &self.sets[b], min_score)?.into_iter().map(|m| (m.a, m.b)).collect())
    }
}

fn view<'a>(r: &Reference<'a>) -> matches::View<'a> {
    matches::View { camera: r.camera, rotation: r.image.rotation, translation: r.image.translation }
}

/// Triangulates the keypoints of `refs` with COLMAP from their known poses. `rec` is the input
/// model (its cameras and poses, in the map frame); its points are ignored.
pub fn triangulate(rec: &Reconstruction, refs: &[Reference], cfg: &TriangulationConfig) -> Result<(Vec<TriPoint>, TriangulationStats), TriangulationError> {
    let colmap = engine::Colmap::find()?;
    let mut stats = TriangulationStats::default();
    let views: Vec<(&MapImage, &[f32])> = refs.iter().map(|r| (r.image, r.global)).collect();
    let pairs = pairs::select(&views, &cfg.pairs);
    stats.pairs = pairs.len();

    let t = Instant::now();
    let mut glue = Glue::new(refs, &cfg.matching)?;
    let pb = crate::map::build::bar(cfg.progress, pairs.len() as u64, "matching");
    let mut verified = Vec::new();
    for &(a, b) in &pairs {
        let (ra, rb) = (&refs[a], &refs[b]);
        let raw = match &mut glue {
            Some(g) => g.match_pair(a, b, cfg.matching.glue_min_score)?,
            None => matches::mutual_nearest(ra.match_descriptors, rb.match_descriptors, cfg.matching.min_similarity),
        };
        let good = matches::epipolar_inliers(&view(ra), ra.keypoints, &view(rb), rb.keypoints, &raw, cfg.matching.max_epipolar_px);
        stats.raw_matches += raw.len();
        if good.len() >= cfg.matching.min_inliers {
            stats.verified_matches += good.len();
            verified.push((ra.image.colmap_id, rb.image.colmap_id, good));
        } else {
            stats.pairs_without_overlap += 1;
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    stats.pairs_verified = verified.len();
    stats.match_s = t.elapsed().as_secs_f64();
    if stats.pairs_without_overlap > 0 {
        stats.warnings.push(format!("{} of {} reference pairs had fewer than {} verified matches (no overlap) and were dropped", stats.pairs_without_overlap, stats.pairs, cfg.matching.min_inliers));
    }
    let unmatched: Vec<&str> = refs.iter().filter(|r| !verified.iter().any(|(a, b, _)| *a == r.image.colmap_id || *b == r.image.colmap_id)).map(|r| r.image.name.as_str()).collect();
    if !unmatched.is_empty() {
        stats.warnings.push(format!("{} reference(s) matched no other and observe no point: {}", unmatched.len(), unmatched.join(", ")));
    }

    let t = Instant::now();
    let spinner = if cfg.progress { ProgressBar::new_spinner() } else { ProgressBar::hidden() };
    spinner.set_message(format!("triangulation: colmap point_triangulator on {} pairs", verified.len()));
    spinner.enable_steady_tick(std::time::Duration::from_millis(200));
    let work = &cfg.work_dir;
    let io = |path: &Path| { let path = path.to_path_buf(); move |source| TriangulationError::Io { path, source } };
    if work.exists() {
        std::fs::remove_dir_all(work).map_err(io(work))?;
    }
    let (db, input, output) = (work.join("database.db"), work.join("input"), work.join("triangulated"));
    for d in [work, &input, &output] {
        std::fs::create_dir_all(d).map_err(io(d))?;
    }
    colmap.run("database_creator", &[("database_path", db.display().to_string())], &work.join("database_creator.log"))?;
    let cameras: Vec<&super::colmap::Camera> = rec.cameras.values().collect();
    let db_images: Vec<database::DbImage> = refs
        .iter()
        .map(|r| database::DbImage { id: r.image.colmap_id, name: &r.image.name, camera_id: r.camera_id, keypoints: r.keypoints.iter().map(|k| [k.xy[0] as f32, k.xy[1] as f32]).collect() })
        .collect();
    database::fill(&db, &cameras, &db_images, &verified)?;
    let mut model = Reconstruction { cameras: rec.cameras.clone(), images: BTreeMap::new(), points: BTreeMap::new() };
    for r in refs {
        let mut im = rec.images[&r.image.colmap_id].clone();
        im.points2d.clear();
        model.images.insert(im.id, im);
    }
    model.write_bin(&input).map_err(io(&input))?;
    let log = work.join("point_triangulator.log");
    colmap.run(
        "point_triangulator",
        &[
            ("database_path", db.display().to_string()),
            ("image_path", cfg.images_dir.display().to_string()),
            ("input_path", input.display().to_string()),
            ("output_path", output.display().to_string()),
            ("clear_points", "1".into()),
            ("log_to_stderr", "1".into()),
            ("random_seed", cfg.seed.to_string()),
            ("Mapper.num_threads", cfg.threads.max(1).to_string()),
            ("Mapper.ba_refine_focal_length", "0".into()),
            ("Mapper.ba_refine_principal_point", "0".into()),
            ("Mapper.ba_refine_extra_params", "0".into()),
            ("Mapper.filter_max_reproj_error", cfg.max_reproj_error_px.to_string()),
            ("Mapper.tri_merge_max_reproj_error", cfg.max_reproj_error_px.to_string()),
            ("Mapper.tri_complete_max_reproj_error", cfg.max_reproj_error_px.to_string()),
        ],
        &log,
    )?;
    let out = Reconstruction::read(&output)?;
    spinner.finish_and_clear();
    stats.colmap_s = t.elapsed().as_secs_f64();

    let index: BTreeMap<u32, usize> = refs.iter().enumerate().map(|(i, r)| (r.image.colmap_id, i)).collect();
    let mut points = Vec::with_capacity(out.points.len());
    for p in out.points.values() {
        let mut track = Vec::with_capacity(p.track.len());
        for t in &p.track {
            let i = *index.get(&t.image_id).ok_or_else(|| ColmapError::Inconsistent(format!("point {} is observed by image {}, which is not a reference", p.id, t.image_id)))?;
            if t.point2d_idx as usize >= refs[i].keypoints.len() {
                return Err(ColmapError::Inconsistent(format!("point {} observes keypoint {} of {}, which has {}", p.id, t.point2d_idx, refs[i].image.name, refs[i].keypoints.len())).into());
            }
            track.push((i as u32, t.point2d_idx));
        }
        points.push(TriPoint { xyz: p.xyz, rgb: p.rgb, track });
    }
    stats.points = points.len();
    stats.observations = points.iter().map(|p| p.track.len()).sum();
    if points.len() < cfg.min_points {
        let why = format!("{} of {} pairs verified with {} matches; COLMAP log {}", stats.pairs_verified, stats.pairs, stats.verified_matches, log.display());
        return Err(TriangulationError::TooFewPoints { points: points.len(), min: cfg.min_points, why });
    }
    let _ = std::fs::remove_dir_all(work);
    Ok((points, stats))
}
