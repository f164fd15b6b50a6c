//! `sensloc bench ...`: commands that print figures, one file each.

pub mod calibrate;
pub mod confidence;
pub mod features;
pub mod localize;
pub mod matching;
pub mod pnp;
pub mod pnp_multi;
pub mod server;

use std::path::PathBuf;

use crate::pose::PoseMode;
use pnp::{format_table, run_pnp_bench, PnpBenchConfig};

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Warm end-to-end localization latency per stage (p50/p90/p99) over repeated runs.
    Localize(localize::BenchLocalizeArgs),
    /// Calibrate τ, θ and the sub-pixel refinement against the demo queries' ground truth.
    Calibrate(calibrate::CalibrateArgs),
    /// Absolute pose (PnP) LO-RANSAC on problems written by gen_pnp.py (single-threaded).
    Pnp(PnpArgs),
    /// Multi-frame (generalized camera) problems of bench/pnp_multi/gen_multi.py: the generalized
    /// upright solver vs per-frame up2p + pose averaging (single-threaded).
    PnpMulti(PnpMultiArgs),
    /// Map load time and resident memory per point (`sensloc map synth` makes a large map).
    MapLoad(crate::cli::map::MapLoadArgs),
    /// Direct 2D-3D matcher: dual-softmax + MNN timing and confidence statistics.
    Matching(matching::MatchingBenchArgs),
    /// Server overhead per route beyond the localizer, and multipart/JSON/gRPC agreement.
    Server(server::ServerBenchArgs),
    /// XFeat ms per image at 640x640, 640x480 and 1024x768, batch 1/4/8, 1 and 2 intra-op
    /// threads, on real images, beside Python onnxruntime on the original model at 640x640.
    Features(FeaturesArgs),
}

#[derive(clap::Args)]
pub struct FeaturesArgs {
    /// Write the records as JSON ({"records": [{"width","height","batch","threads","ms_per_image"}], ...}).
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long, default_value = "data/lund/images")]
    images: PathBuf,
    /// Model to time (default: models/xfeat/xfeat_dynamic.onnx of this checkout).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Original fixed-size export for the Python reference.
    #[arg(long, default_value = "models/xfeat/xfeat.onnx")]
    original: PathBuf,
    #[arg(long, default_value = ".venv/bin/python")]
    python: PathBuf,
    /// Timed images per configuration.
    #[arg(long, default_value_t = 16)]
    images_per_config: usize,
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    #[arg(long, value_delimiter = ',', default_value = "1,4,8")]
    batches: Vec<usize>,
    /// Run on the CUDA execution provider (build with `--features cuda`, onnxruntime-gpu via
    /// ORT_DYLIB_PATH); falls back to CPU with a warning.
    #[arg(long)]
    cuda: bool,
    /// Back-to-back Python/sensloc rounds at 640x640 2 threads for the headline ratio.
    #[arg(long, default_value_t = 3)]
    pairs: usize,
    /// Let intra-op threads spin (ONNX Runtime's and Python's default; sensloc's is off).
    #[arg(long)]
    spin: bool,
    /// Network sizes WxH (multiples of 32).
    #[arg(long, value_delimiter = ',', default_value = "640x640,640x480,1024x768")]
    sizes: Vec<String>,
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

#[derive(clap::Args)]
pub struct PnpMultiArgs {
    /// Folder with manifest.json and the problems' .json/.bin files.
    #[arg(long)]
    pub problems: PathBuf,
    /// Timed runs per problem and method (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Inlier threshold, pixels.
    #[arg(long, default_value_t = 4.0)]
    pub threshold: f64,
    /// Tilt σ of the generalized solver and gravity σ of per-frame up2p, degrees.
    #[arg(long, default_value_t = 0.5)]
    pub sigma_deg: f64,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Localize(a) => localize::bench(a),
        BenchCommand::Calibrate(a) => calibrate::run(a),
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
        BenchCommand::PnpMulti(a) => {
            if a.repeats == 0 {
                anyhow::bail!("--repeats must be at least 1");
            }
            let s = pnp_multi::MultiSettings { threshold_px: a.threshold, sigma_deg: a.sigma_deg, seed: a.seed };
            let records = pnp_multi::run_bench(&a.problems, &s, a.repeats)?;
            print!("{}", pnp_multi::format_table(&records, &s, a.repeats));
            Ok(())
        }
        BenchCommand::MapLoad(a) => crate::cli::map::run_load_bench(a),
        BenchCommand::Matching(a) => matching::run(a),
        BenchCommand::Server(a) => server::run(a),
        BenchCommand::Features(a) => run_features(a),
    }
}

fn run_features(a: FeaturesArgs) -> anyhow::Result<()> {
    let sizes = a
        .sizes
        .iter()
        .map(|s| {
            let (w, h) = s.split_once('x').ok_or_else(|| anyhow::anyhow!("size {s:?} is not WxH"))?;
            Ok((w.trim().parse()?, h.trim().parse()?))
        })
        .collect::<anyhow::Result<Vec<(u32, u32)>>>()?;
    if let Some((w, h)) = sizes.iter().find(|(w, h): &&(u32, u32)| *w == 0 || *h == 0 || w % 32 != 0 || h % 32 != 0) {
        anyhow::bail!("size {w}x{h}: width and height must be non-zero multiples of 32");
    }
    if a.batches.iter().chain(&a.threads).any(|&v| v == 0) || a.images_per_config == 0 {
        anyhow::bail!("batches, threads and --images-per-config must be at least 1");
    }
    let model = match a.model {
        Some(m) => m,
        None => crate::features::xfeat::default_model_path()?,
    };
    features::run(&features::BenchOptions {
        images: a.images,
        model,
        original: a.original,
        python: a.python,
        json: a.json,
        images_per_config: a.images_per_config,
        threads: a.threads,
        batches: a.batches,
        sizes,
        spinning: a.spin,
        pairs: a.pairs,
        target: if a.cuda { crate::features::ExecutionTarget::Cuda { device_id: 0 } } else { crate::features::ExecutionTarget::Cpu },
    })
}

/// The CPU's model name (Linux /proc/cpuinfo), for benchmark headers.
pub(crate) fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}
