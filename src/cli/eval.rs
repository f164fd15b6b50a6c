//! `sensloc eval`: the paper's tables on any `queries.jsonl` (recall at the pose thresholds per
//! condition, stage timings), with ablation flags, retrieval R@k/P@k, the ablation grid, CDF
//! plots, a low-light degradation and a side-by-side comparison with another report.

use std::path::PathBuf;
use std::time::Instant;

use crate::cli::localize::AblationArgs;
use crate::eval::degrade::Degradation;
use crate::eval::{ablate, plot, read_queries, report, retrieval, run, EvalOptions, EvalReport};
use crate::localizer::{Localizer, LocalizerConfig};
use crate::stats::percentile;

#[derive(clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub input: crate::cli::MapQueries,
    /// Write the report as JSON (schema in docs/eval.md).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the CDFs of translation and rotation error per condition as PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[command(flatten)]
    pub ablation: AblationArgs,
    /// Only retrieval: R@1/5/10/20 and P@5/10/20 (a reference within 10 m and 30° is a match).
    #[arg(long)]
    pub retrieval_only: bool,
    /// Run the standard ablation grid and print one combined table.
    #[arg(long)]
    pub ablate: bool,
    /// Query degradations, each a run of its own: none, dark, night, night-exposed (e.g.
    /// `none,dark,night`).
    #[arg(long, value_delimiter = ',')]
    pub degrade: Vec<Degradation>,
    /// Seed of the degradation noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop at the first bad line instead of skipping it.
    #[arg(long)]
    pub strict: bool,
    /// Another report (e.g. bench/colmap_baseline.py's) to print side by side, with ratios.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// Read this report instead of running the queries (for --compare / --plot).
    #[arg(long)]
    pub from: Option<PathBuf>,
    /// Write the degraded queries (each --degrade) as PNGs plus a queries.jsonl into this
    /// folder, and stop (for other tools, e.g. the COLMAP baseline).
    #[arg(long)]
    pub export_degraded: Option<PathBuf>,
    /// Measure the harness against a bare loop of localizer calls, this many times each.
    #[arg(long)]
    pub overhead: Option<usize>,
    /// Localize the queries as one sequence, alone and fused through simulated odometry
    /// (docs/eval.md, "Sequences"); needs ground truth.
    #[arg(long)]
    pub sequence: bool,
    /// More frames of the sequence: `MAP,QUERIES` (repeatable), each localized against its own
    /// map; every map must share one frame (e.g. the fold maps of one reconstruction).
    #[arg(long, value_name = "MAP,QUERIES")]
    pub sequence_part: Vec<String>,
    /// Order of the frames: id, or position along the walk's main axis.
    #[arg(long, value_enum, default_value = "id")]
    pub order: crate::eval::sequence::Order,
    /// Seconds between frames on the odometry clock.
    #[arg(long, default_value_t = 4.0)]
    pub frame_interval_s: f64,
    /// Simulated VIO: translation drift as a fraction of distance travelled.
    #[arg(long, default_value_t = 0.01)]
    pub vio_drift: f64,
    /// Simulated VIO: yaw drift, degrees per minute.
    #[arg(long, default_value_t = 1.0)]
    pub vio_yaw_drift: f64,
    /// Simulated VIO: per-frame noise, metres and degrees.
    #[arg(long, default_value_t = 0.01)]
    pub vio_noise_m: f64,
    #[arg(long, default_value_t = 0.1)]
    pub vio_noise_deg: f64,
    /// Simulated VIO: tilt of the odometry frame against true gravity, degrees.
    #[arg(long, default_value_t = 0.2)]
    pub vio_tilt: f64,
    /// JSON file of pipeline settings (the `LocalizerConfig` keys, e.g.
    /// `{"lighterglue": {"query_keypoints": 1024}}`); keys left out keep their defaults.
    #[arg(long)]
    pub pipeline: Option<PathBuf>,
}

/// The calibrated defaults, with a `--pipeline` file's keys over them.
pub fn pipeline_config(path: Option<&std::path::Path>) -> anyhow::Result<LocalizerConfig> {
    let Some(p) = path else { return Ok(LocalizerConfig::default()) };
    let text = std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()))?;
    let mut de = serde_json::Deserializer::from_str(&text);
    serde_path_to_error::deserialize(&mut de).map_err(|e| anyhow::anyhow!("{}: not pipeline settings: {e}", p.display()))
}

pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let queries = a.input.queries_path();
    let o = EvalOptions { ablation: a.ablation.ablation(), degrade: a.degrade.clone(), seed: a.seed, strict: a.strict, progress: true };
    if let Some(dir) = &a.export_degraded {
        let (qs, bad) = read_queries(&queries)?;
        for b in &bad {
            eprintln!("{}: {b} (skipped)", queries.display());
        }
        for d in o.degradations() {
            let sub = if o.degradations().len() > 1 { dir.join(d.name()) } else { dir.clone() };
            let n = crate::eval::degrade::export(&qs, d, a.seed, &sub)?;
            eprintln!("wrote {n} {} queries to {}", d.name(), sub.join("queries.jsonl").display());
        }
        return Ok(());
    }
    if a.sequence {
        return sequence(&a, o);
    }
    let report = match &a.from {
        Some(p) => EvalReport::read(p)?,
        None => {
            let loc = Localizer::from_maps_dir(&a.input.map, pipeline_config(a.pipeline.as_deref())?)?;
            loc.warm_up()?;
            if a.ablate {
                let rows = ablate::run_grid(&loc, &queries, &o)?;
                println!("{}", report::grid_table(&rows));
                return Ok(());
            }
            if a.retrieval_only {
                let (qs, bad) = read_queries(&queries)?;
                for b in &bad {
                    if a.strict {
                        anyhow::bail!("{}: {b}", queries.display());
                    }
                    eprintln!("{}: {b} (skipped)", queries.display());
                }
                let scores = retrieval::evaluate_retrieval(&loc, &qs, &o)?;
                println!("{}", retrieval::table(&scores));
                return Ok(());
            }
            let r = run::evaluate(&loc, &queries, &o)?.report;
            if let Some(n) = a.overhead {
                overhead(&loc, &queries, &o, n.max(1))?;
            }
            r
        }
    };
    println!("{}", report::condition_tables(&report));
    println!("{}", report::risk_tables(&report));
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
        eprintln!("wrote {}", p.display());
    }
    if let Some(p) = &a.plot {
        plot::write(&report, p)?;
        eprintln!("wrote {}", p.display());
    }
    if let Some(p) = &a.compare {
        let other = EvalReport::read(p)?;
        let name = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "other".into());
        println!("{}", report::compare_tables(&report, &other, "sensloc", &name));
    }
    Ok(())
}

fn sequence(a: &EvalArgs, o: EvalOptions) -> anyhow::Result<()> {
    use crate::eval::sequence::{evaluate_sequence, table, SequenceOptions};
    let cfg = pipeline_config(a.pipeline.as_deref())?;
    let first = Localizer::from_maps_dir(&a.input.map, cfg.clone())?;
    first.warm_up()?;
    let mut parts = vec![(a.input.map.clone(), a.input.queries_path())];
    for p in &a.sequence_part {
        let (m, q) = p.split_once(',').ok_or_else(|| anyhow::anyhow!("--sequence-part {p:?}: expected MAP,QUERIES"))?;
        parts.push((m.into(), q.into()));
    }
    // Further maps share the first localizer's feature network.
    let mut locs = vec![first];
    for (m, _) in &parts[1..] {
        let l = locs[0].reload_maps_dir(m)?;
        locs.push(l);
    }
    let pairs: Vec<_> = locs.iter().zip(&parts).map(|(l, (_, q))| (l, q.as_path())).collect();
    let vio = crate::eval::vio::VioNoise {
        drift_per_m: a.vio_drift,
        yaw_drift_deg_per_min: a.vio_yaw_drift,
        noise_m: a.vio_noise_m,
        noise_deg: a.vio_noise_deg,
        tilt_deg: a.vio_tilt,
        seed: a.seed,
    };
    let so = SequenceOptions { eval: o, vio, fusion: cfg.fusion.clone(), order: a.order, frame_interval_s: a.frame_interval_s };
    let r = evaluate_sequence(&pairs, &so)?;
    println!("{}", table(&r));
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&r)?).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

/// Wall time of the whole harness (parse, read, degrade, localize, score, summarize) against a
/// bare loop of `localize_with` over pre-loaded inputs, alternating, `n` times each.
fn overhead(loc: &Localizer, queries: &std::path::Path, o: &EvalOptions, n: usize) -> anyhow::Result<()> {
    let (qs, _) = read_queries(queries)?;
    let mut inputs = Vec::new();
    for q in &qs {
        for d in o.degradations() {
            if let Ok(p) = run::prepare(q, d, o) {
                inputs.push(p);
            }
        }
    }
    let quiet = EvalOptions { progress: false, ..o.clone() };
    let (mut harness, mut bare, mut inside) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let t = Instant::now();
        let r = run::evaluate(loc, queries, &quiet)?;
        harness.push(t.elapsed().as_secs_f64() * 1e3);
        inside.push(100.0 * (r.wall_ms - r.localize_ms) / r.localize_ms);
        let t = Instant::now();
        for p in &inputs {
            o.ablation.localize(loc, &p.image, &p.meta, p.gt.as_ref())?;
        }
        bare.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (h, b) = (percentile(&harness, 0.5), percentile(&bare, 0.5));
    let (hmin, bmin) = (harness.iter().copied().fold(f64::INFINITY, f64::min), bare.iter().copied().fold(f64::INFINITY, f64::min));
    println!("harness overhead over {n} alternating passes of {} queries:\n", inputs.len());
    println!("| | harness ms | bare loop ms | overhead |");
    println!("|---|---|---|---|");
    println!("| median | {h:.1} | {b:.1} | {:+.2} % |", 100.0 * (h - b) / b);
    println!("| min | {hmin:.1} | {bmin:.1} | {:+.2} % |\n", 100.0 * (hmin - bmin) / bmin);
    // The pass-to-pass comparison above carries the machine's noise; this one does not: the
    // harness's own time (parsing, reading, scoring, summarizing) inside the same pass.
    println!(
        "harness's own time within a pass, relative to its localizer calls: median {:+.2} %, max {:+.2} %\n",
        percentile(&inside, 0.5),
        inside.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    );
    Ok(())
}
