//! `sensloc bench ...`: commands that print figures.
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// XFeat ms per image at 640x640, 640x480 and 1024x768, batch 1/4/8, 1 and 2 intra-op
    /// threads, on real images, beside Python onnxruntime on the original model at 640x640.
    Features(FeaturesArgs),
}

#[derive(clap::Args)]
pub struct FeaturesArgs {
    /// Write the records as JSON ({"records": [{"width","height","batch","threads","ms_per_image"}], ...}).
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long, default_value = "../shared/data/lund/images")]
    images: PathBuf,
    /// Model to time (default: models/xfeat/xfeat_dynamic.onnx of this checkout).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Original fixed-size export for the Python reference.
    #[arg(long, default_value = "../shared/models/xfeat/xfeat.onnx")]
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

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Features(a) => features(a),
    }
}

fn features(a: FeaturesArgs) -> anyhow::Result<()> {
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
    crate::features::bench::run(&crate::features::bench::BenchOptions {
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
