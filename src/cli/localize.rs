//! `sensloc localize`: one image (JSON result on stdout) or the demo queries (a table against
//! the ground truth); `sensloc bench localize`: per-stage latency over repeated runs.

use std::path::PathBuf;

use anyhow::Context;

use crate::eval::{drop_sensors, pose_error, read_queries, Query};
use crate::localizer::{Localizer, LocalizerConfig, QueryOptions, Status};
use crate::pose::{CamFromWorld, PoseMode};
use crate::sensor::{RequestMetadata, DEFAULT_MAX_METADATA_BYTES};

#[derive(clap::Args)]
pub struct LocalizeArgs {
    /// Map bundle folder (or a folder of bundles).
    #[arg(long, default_value = "maps/lund")]
    pub map: PathBuf,
    /// Query image (JPEG or PNG).
    pub image: Option<PathBuf>,
    /// Request metadata JSON (the schema in the README).
    #[arg(long)]
    pub meta: Option<PathBuf>,
    /// Localize every query of <map>/queries/queries.jsonl and compare with its ground truth.
    #[arg(long)]
    pub demo: bool,
    /// Queries file for --demo (default <map>/queries/queries.jsonl).
    #[arg(long)]
    pub queries: Option<PathBuf>,
    #[command(flatten)]
    pub ablation: AblationArgs,
}

/// Switches that simulate missing sensors or change the estimator.
#[derive(clap::Args, Clone, Default)]
pub struct AblationArgs {
    /// Sensors to remove from every request: gps,heading,gravity (also ignores EXIF GPS).
    #[arg(long, value_delimiter = ',')]
    pub drop: Vec<String>,
    /// p3p, p3p+gravity or up2p (default: up2p with gravity, else p3p).
    #[arg(long)]
    pub ransac: Option<PoseMode>,
    /// Matching confidence threshold θ.
    #[arg(long)]
    pub theta: Option<f32>,
    /// Retrieval top-k.
    #[arg(long)]
    pub topk: Option<usize>,
    /// RANSAC inlier threshold, px at a 1024-pixel long side.
    #[arg(long)]
    pub threshold_px: Option<f64>,
    /// Retrieval gate: none, axis, gps, axis+gps (default) or gt (ground-truth covisibility).
    #[arg(long)]
    pub retrieval: Option<String>,
}

impl AblationArgs {
    pub fn apply(&self, meta: &mut RequestMetadata) -> anyhow::Result<QueryOptions> {
        drop_sensors(meta, &self.drop)?;
        Ok(QueryOptions {
            no_exif_gps: self.drop.iter().any(|d| d == "gps"),
            pose_mode: self.ransac,
            theta: self.theta,
            top_k: self.topk,
            ungated: false,
            reproj_threshold_px: self.threshold_px,
            retrieval: self.retrieval.as_deref().map(str::parse).transpose().map_err(|e: String| anyhow::anyhow!(e))?,
            gt_cam_from_world: None,
        })
    }
}

pub fn run(a: LocalizeArgs) -> anyhow::Result<()> {
    let loc = Localizer::from_maps_dir(&a.map, LocalizerConfig::default())?;
    if a.demo {
        let queries = a.queries.clone().unwrap_or_else(|| a.map.join("queries/queries.jsonl"));
        return demo(&loc, &queries, &a.ablation);
    }
    let image = a.image.as_ref().context("give an IMAGE to localize, or --demo")?;
    let bytes = std::fs::read(image).with_context(|| format!("reading {}", image.display()))?;
    let mut meta = match &a.meta {
        Some(p) => {
            let raw = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            RequestMetadata::from_json_bytes(&raw, DEFAULT_MAX_METADATA_BYTES).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => RequestMetadata::default(),
    };
    let opts = a.ablation.apply(&mut meta)?;
    let res = loc.localize_with(&bytes, &meta, &opts)?;
    println!("{}", serde_json::to_string_pretty(&res)?);
    Ok(())
}

/// One demo query's outcome.
pub struct DemoRow {
    pub id: String,
    pub status: Status,
    pub reason: String,
    pub errors: Option<(f64, f64)>,
    pub inliers: usize,
    pub matches: usize,
    pub total_ms: f64,
}

/// Localizes every query of a file; the CLI table and the tests share it.
pub fn run_queries(loc: &Localizer, queries: &[Query], ablation: &AblationArgs) -> anyhow::Result<Vec<DemoRow>> {
    let mut rows = Vec::new();
    for q in queries {
        let bytes = std::fs::read(&q.image_path)?;
        let mut meta = q.record.request.clone();
        let mut opts = ablation.apply(&mut meta)?;
        opts.gt_cam_from_world = q.gt;
        let res = loc.localize_with(&bytes, &meta, &opts).map_err(|e| anyhow::anyhow!("{}: {e}", q.record.id))?;
        let est = res.cam_from_world.and_then(|p| CamFromWorld::from_wxyz(p.rotation_wxyz, p.translation));
        rows.push(DemoRow {
            id: q.record.id.clone(),
            status: res.status,
            reason: res.reason.map(|r| format!("{r:?}")).unwrap_or_default(),
            errors: est.zip(q.gt).map(|(e, g)| pose_error(&e, &g)),
            inliers: res.inliers.num_inliers,
            matches: res.inliers.num_matches,
            total_ms: res.timing_ms.get("total").copied().unwrap_or(0.0),
        });
    }
    Ok(rows)
}

fn demo(loc: &Localizer, path: &std::path::Path, ablation: &AblationArgs) -> anyhow::Result<()> {
    let (queries, bad) = read_queries(path)?;
    for b in &bad {
        eprintln!("{}: {b}", path.display());
    }
    let rows = run_queries(loc, &queries, ablation)?;
    println!("| query | status | t err (m) | R err (deg) | inliers / matches | ms |");
    println!("|---|---|---|---|---|---|");
    for r in &rows {
        let (t, rr) = r.errors.map(|(t, r)| (format!("{t:.3}"), format!("{r:.2}"))).unwrap_or(("-".into(), "-".into()));
        let status = if r.status == Status::Localized { "LOCALIZED".to_string() } else { format!("NOT_LOCALIZED ({})", r.reason) };
        println!("| {} | {} | {t} | {rr} | {} / {} | {:.0} |", r.id, status, r.inliers, r.matches, r.total_ms);
    }
    let ok = rows.iter().filter(|r| r.status == Status::Localized && r.errors.is_some_and(|(t, r)| t <= 0.5 && r <= 2.0)).count();
    println!("\n{ok}/{} localized within 0.5 m and 2°", rows.len());
    Ok(())
}

#[derive(clap::Args)]
pub struct BenchLocalizeArgs {
    #[arg(long, default_value = "maps/lund")]
    pub map: PathBuf,
    /// Default <map>/queries/queries.jsonl.
    #[arg(long)]
    pub queries: Option<PathBuf>,
    /// Timed passes over the queries (after one warm-up pass).
    #[arg(long, default_value_t = 10)]
    pub repeats: usize,
    #[command(flatten)]
    pub ablation: AblationArgs,
}

/// Per-stage p50/p90/p99 of warm end-to-end localization, sequential requests.
pub fn bench(a: BenchLocalizeArgs) -> anyhow::Result<()> {
    let loc = Localizer::from_maps_dir(&a.map, LocalizerConfig::default())?;
    let path = a.queries.clone().unwrap_or_else(|| a.map.join("queries/queries.jsonl"));
    let (queries, _) = read_queries(&path)?;
    let inputs: Vec<(Vec<u8>, RequestMetadata, crate::localizer::QueryOptions)> = queries
        .iter()
        .map(|q| {
            let mut m = q.record.request.clone();
            let o = a.ablation.apply(&mut m)?;
            Ok((std::fs::read(&q.image_path)?, m, o))
        })
        .collect::<anyhow::Result<_>>()?;
    for (img, m, o) in &inputs {
        loc.localize_with(img, m, o)?;
    }
    let mut stages: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    let bar = indicatif::ProgressBar::new((a.repeats * inputs.len()) as u64);
    for _ in 0..a.repeats {
        for (img, m, o) in &inputs {
            let r = loc.localize_with(img, m, o)?;
            for (k, v) in r.timing_ms {
                stages.entry(k).or_default().push(v);
            }
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let n = stages.get("total").map_or(0, Vec::len);
    println!("{n} warm runs over {} queries, sequential, {} intra-op threads\n", inputs.len(), loc.config().intra_threads);
    println!("| stage | p50 ms | p90 ms | p99 ms |");
    println!("|---|---|---|---|");
    for (k, mut v) in stages {
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        println!("| {k} | {:.1} | {:.1} | {:.1} |", q(0.5), q(0.9), q(0.99));
    }
    Ok(())
}
