//! `sensloc bench localize`: per-stage latency of warm end-to-end localization over repeated runs.

use crate::cli::localize::AblationArgs;
use crate::eval::read_queries;
use crate::localizer::Localizer;
use crate::pose::CamFromWorld;
use crate::sensor::RequestMetadata;

#[derive(clap::Args)]
pub struct BenchLocalizeArgs {
    #[command(flatten)]
    pub input: crate::cli::MapQueries,
    /// Timed passes over the queries (after one warm-up pass).
    #[arg(long, default_value_t = 10)]
    pub repeats: usize,
    #[command(flatten)]
    pub ablation: AblationArgs,
    /// JSON file of pipeline settings (the `LocalizerConfig` keys, e.g. `{"frustum_sigmas": 0}`);
    /// keys left out keep their defaults.
    #[arg(long)]
    pub pipeline: Option<std::path::PathBuf>,
}

/// Per-stage p50/p90/p99 of warm end-to-end localization, sequential requests.
pub fn bench(a: BenchLocalizeArgs) -> anyhow::Result<()> {
    let loc = Localizer::from_maps_dir(&a.input.map, crate::cli::eval::pipeline_config(a.pipeline.as_deref())?)?;
    let path = a.input.queries_path();
    let (queries, _) = read_queries(&path)?;
    let ablation = a.ablation.ablation();
    let inputs: Vec<(Vec<u8>, RequestMetadata, Option<CamFromWorld>)> = queries
        .iter()
        .map(|q| Ok((std::fs::read(&q.image_path)?, ablation.request(&q.record.request)?, q.gt)))
        .collect::<anyhow::Result<_>>()?;
    for (img, m, gt) in &inputs {
        ablation.localize(&loc, img, m, gt.as_ref())?;
    }
    let mut stages: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    let (mut points, mut pruned) = (0usize, 0usize);
    let bar = indicatif::ProgressBar::new((a.repeats * inputs.len()) as u64);
    for _ in 0..a.repeats {
        for (img, m, gt) in &inputs {
            let r = ablation.localize(&loc, img, m, gt.as_ref())?;
            points += r.retrieval.num_submap_points;
            pruned += r.retrieval.num_pruned_points;
            for (k, v) in r.timing_ms {
                stages.entry(k).or_default().push(v);
            }
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let n = stages.get("total").map_or(0, Vec::len);
    println!("{n} warm runs over {} queries, sequential, {} intra-op threads", inputs.len(), loc.config().intra_threads);
    let runs = (a.repeats * inputs.len()).max(1);
    println!("sub-map: {} points a query on average, {} more left out by the prior frustum", points / runs, pruned / runs);
    let isa = crate::matching::simd::isa();
    let product = crate::matching::dual_softmax::kernel_name(loc.config().matcher.dual_softmax.product);
    println!(
        "CPU: {}; matcher kernels use {} (SIMD cap {}; SENSLOC_SIMD), product {product}; ONNX Runtime picks its own instructions\n",
        crate::cli::bench::cpu_model(),
        isa.describe(),
        crate::matching::simd::cap().name()
    );

    println!("| stage | p50 ms | p90 ms | p99 ms |");
    println!("|---|---|---|---|");
    for (k, v) in stages {
        let q = |p: f64| crate::stats::percentile(&v, p);
        println!("| {k} | {:.1} | {:.1} | {:.1} |", q(0.5), q(0.9), q(0.99));
    }
    Ok(())
}
