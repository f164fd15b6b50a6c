//! `sensloc localize`: one image (JSON result on stdout) or the demo queries (a table against
//! the ground truth).

use std::path::PathBuf;

use anyhow::Context;

use crate::eval::ablate::{Ablation, RetrievalMode};
use crate::eval::demo::run_queries;
use crate::eval::read_queries;
use crate::localizer::{Localizer, LocalizerConfig, Matcher, Status};
use crate::pose::PoseMode;
use crate::sensor::{RequestMetadata, DEFAULT_MAX_METADATA_BYTES};

#[derive(clap::Args)]
pub struct LocalizeArgs {
    #[command(flatten)]
    pub input: crate::cli::MapQueries,
    /// Query image (JPEG or PNG).
    pub image: Option<PathBuf>,
    /// Request metadata JSON (the schema in the README).
    #[arg(long)]
    pub meta: Option<PathBuf>,
    /// Localize every query of the queries file and compare with its ground truth.
    #[arg(long)]
    pub demo: bool,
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
    pub retrieval: Option<RetrievalMode>,
    /// 2D-3D matcher: direct, lighterglue or auto (default: the request's, else the server's).
    #[arg(long)]
    pub matcher: Option<Matcher>,
    /// Query long side in pixels for the feature network (default: the request's, else 800).
    #[arg(long)]
    pub long_side: Option<u32>,
}

impl AblationArgs {
    pub fn ablation(&self) -> Ablation {
        Ablation {
            drop: self.drop.clone(),
            ransac: self.ransac,
            theta: self.theta,
            topk: self.topk,
            threshold_px: self.threshold_px,
            retrieval: self.retrieval,
            matcher: self.matcher,
            long_side: self.long_side,
        }
    }
}

pub fn run(a: LocalizeArgs) -> anyhow::Result<()> {
    let loc = Localizer::from_maps_dir(&a.input.map, LocalizerConfig::default())?;
    if a.demo {
        let queries = a.input.queries_path();
        return demo(&loc, &queries, &a.ablation.ablation());
    }
    let image = a.image.as_ref().context("give an IMAGE to localize, or --demo")?;
    let bytes = std::fs::read(image).with_context(|| format!("reading {}", image.display()))?;
    let meta = match &a.meta {
        Some(p) => {
            let raw = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            RequestMetadata::from_json_bytes(&raw, DEFAULT_MAX_METADATA_BYTES).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => RequestMetadata::default(),
    };
    let ablation = a.ablation.ablation();
    let meta = ablation.request(&meta)?;
    let res = ablation.localize(&loc, &bytes, &meta, None)?;
    println!("{}", serde_json::to_string_pretty(&res)?);
    Ok(())
}

fn demo(loc: &Localizer, path: &std::path::Path, ablation: &Ablation) -> anyhow::Result<()> {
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

