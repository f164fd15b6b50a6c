//! `sensloc bench ...`: commands that print figures.

use std::path::PathBuf;

use crate::pose::bench::{format_table, run_pnp_bench, PnpBenchConfig};
use crate::pose::PoseMode;

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Absolute pose (PnP) LO-RANSAC on problems written by gen_pnp.py (single-threaded).
    Pnp(PnpArgs),
    /// Map load time and resident memory per point (`sensloc map synth` makes a large map).
    MapLoad(crate::cli::map::MapLoadArgs),
    /// Direct 2D-3D matcher: dual-softmax + MNN timing and confidence statistics.
    Matching(crate::matching::bench::MatchingBenchArgs),
    /// Server overhead per route beyond the localizer, and multipart/JSON/gRPC agreement.
    Server(crate::server::bench::ServerBenchArgs),
}

#[derive(clap::Args)]
pub struct PnpArgs {
    /// Folder with manifest.json and the problems' .json/.bin files.
    #[arg(long)]
    pub problems: PathBuf,
    /// p3p, p3p+gravity, up2p or all.
    #[arg(long, default_value = "all")]
    pub mode: String,
    /// Write one JSON record per problem and mode to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Inlier threshold, pixels.
    #[arg(long, default_value_t = 4.0)]
    pub threshold: f64,
    /// Stated accuracy of the gravity prior, degrees (gen_pnp.py draws 0.5° RMS).
    #[arg(long, default_value_t = 0.5)]
    pub gravity_sigma_deg: f64,
    /// Timed runs per problem and mode (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Only the first K problems of every (N, outlier ratio) configuration.
    #[arg(long)]
    pub limit_per_config: Option<usize>,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Pnp(a) => {
            let modes: Vec<PoseMode> = if a.mode == "all" {
                PoseMode::ALL.to_vec()
            } else {
                vec![a.mode.parse().map_err(|e: String| anyhow::anyhow!(e))?]
            };
            if a.repeats == 0 {
                anyhow::bail!("--repeats must be at least 1");
            }
            let cfg = PnpBenchConfig {
                problems: a.problems,
                modes: modes.clone(),
                threshold_px: a.threshold,
                gravity_sigma_deg: a.gravity_sigma_deg,
                repeats: a.repeats,
                limit_per_config: a.limit_per_config,
                seed: a.seed,
            };
            let records = run_pnp_bench(&cfg)?;
            print!("{}", format_table(&records, &modes));
            if let Some(p) = a.json {
                std::fs::write(&p, serde_json::to_string_pretty(&records)?)?;
                eprintln!("wrote {} records to {}", records.len(), p.display());
            }
            Ok(())
        }
        BenchCommand::MapLoad(a) => crate::cli::map::run_load_bench(a),
        BenchCommand::Matching(a) => crate::matching::bench::run(a),
        BenchCommand::Server(a) => crate::server::bench::run(a),
    }
}
