//! `sensloc bench matching`: timing and confidence statistics of the direct 2D-3D matcher.
//!
//! Random unit descriptors by default (with a fraction of the points planted as noisy copies of
//! query cells, so recall can be checked); real descriptors via `--query-f32/--points-f32`
//! (raw little-endian f32, rows of 64).

use std::time::Instant;

use anyhow::{bail, Context};
use rand::{Rng, SeedableRng};

use crate::stats::percentile;
use super::confidence::{ConfidenceStats, THRESHOLD_GRID};
use crate::matching::{match_descriptors, DualSoftmaxParams, PointDescriptors, Product, DESCRIPTOR_DIM};

#[derive(Debug, clap::Args)]
pub struct MatchingBenchArgs {
    /// Query coarse cells (random mode).
    #[arg(long, default_value_t = 4800)]
    pub cells: usize,
    /// Sub-map points (random mode).
    #[arg(long, default_value_t = 8000)]
    pub points: usize,
    /// Fraction of points planted as noisy copies of random query cells (random mode).
    #[arg(long, default_value_t = 0.3)]
    pub planted: f64,
    /// Noise added to planted copies (per component, before re-normalising).
    #[arg(long, default_value_t = 0.08)]
    pub noise: f32,
    #[arg(long, default_value_t = 30)]
    pub repeats: usize,
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long, default_value_t = 128)]
    pub row_block: usize,
    /// Correlation product: f32 (faer), bf16 (AVX512_BF16) or int8 (the best int8 kernel the
    /// SIMD cap allows: AVX512_VNNI, AVX-VNNI or AVX2; NEON sdot on aarch64).
    #[arg(long, default_value = "int8", value_parser = ["f32", "bf16", "int8"])]
    pub product: String,
    /// Δ: columns kept per row in pass 1 (cosine units).
    #[arg(long, default_value_t = crate::matching::DualSoftmaxParams::default().candidate_margin)]
    pub margin: f32,
    /// τ of the dual-softmax (default: the calibrated value).
    #[arg(long, default_value_t = crate::matching::CALIBRATED_TAU)]
    pub temperature: f32,
    /// θ used for the reported match count (default: the calibrated day value).
    #[arg(long, default_value_t = crate::matching::CALIBRATED_THETA_DAY)]
    pub threshold: f32,
    /// Real query descriptors: raw little-endian f32 [M × 64].
    #[arg(long, requires = "points_f32")]
    pub query_f32: Option<std::path::PathBuf>,
    /// Real point descriptors: raw little-endian f32 [P × 64].
    #[arg(long, requires = "query_f32")]
    pub points_f32: Option<std::path::PathBuf>,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Most SIMD the kernels may use: native, avx2-vnni, avx2 or baseline (default: SENSLOC_SIMD,
    /// else native). `avx2` runs this machine like an AVX2-only CPU (AMD Zen 2/3).
    #[arg(long)]
    pub simd: Option<crate::matching::simd::Cap>,
}

fn read_f32(path: &std::path::Path) -> anyhow::Result<Vec<f32>> {
    let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if b.len() % (4 * DESCRIPTOR_DIM) != 0 {
        bail!("{}: {} bytes is not a whole number of 64-float rows", path.display(), b.len());
    }
    Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

fn gaussian(rng: &mut impl Rng) -> f32 {
    // Box–Muller; 1 - u keeps the log argument in (0, 1].
    let (u, v): (f64, f64) = (rng.random(), rng.random());
    ((-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
}

fn unit_rows(rng: &mut impl Rng, n: usize) -> Vec<f32> {
    let mut d: Vec<f32> = (0..n * DESCRIPTOR_DIM).map(|_| gaussian(rng)).collect();
    for r in d.chunks_exact_mut(DESCRIPTOR_DIM) {
        let s = r.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        r.iter_mut().for_each(|v| *v /= s);
    }
    d
}

pub fn run(a: MatchingBenchArgs) -> anyhow::Result<()> {
    if let Some(c) = a.simd {
        crate::matching::simd::set_cap(c);
    }
    let mut planted_truth: Vec<(u32, u32)> = Vec::new();
    let (query, pts_raw, source) = match (&a.query_f32, &a.points_f32) {
        (Some(q), Some(p)) => (read_f32(q)?, read_f32(p)?, "real descriptors from files"),
        _ => {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(a.seed);
            let q = unit_rows(&mut rng, a.cells);
            let mut p = unit_rows(&mut rng, a.points);
            if a.cells > 0 {
                let n_plant = ((a.points as f64) * a.planted.clamp(0.0, 1.0)) as usize;
                for j in 0..n_plant {
                    let i = rng.random_range(0..a.cells);
                    let row = &mut p[j * DESCRIPTOR_DIM..(j + 1) * DESCRIPTOR_DIM];
                    for (k, v) in row.iter_mut().enumerate() {
                        *v = q[i * DESCRIPTOR_DIM + k] + a.noise * gaussian(&mut rng);
                    }
                    planted_truth.push((i as u32, j as u32));
                }
            }
            (q, p, "random unit descriptors (synthetic; NOT XFeat)")
        }
    };
    let product = match a.product.as_str() {
        "f32" => Product::F32,
        "bf16" => Product::Bf16,
        _ => Product::Int8,
    };
    // Packing is per query (the sub-map changes): report the best of 5.
    let mut pack_ms = f64::INFINITY;
    let mut packed = None;
    for _ in 0..5 {
        let t_pack = Instant::now();
        packed = Some(PointDescriptors::for_product(&pts_raw, product)?);
        pack_ms = pack_ms.min(t_pack.elapsed().as_secs_f64() * 1e3);
    }
    let points = packed.unwrap_or_default();
    let m = query.len() / DESCRIPTOR_DIM;
    let params = DualSoftmaxParams { temperature: a.temperature, row_block: a.row_block, threads: a.threads, candidate_margin: a.margin, product };
    let threads = if a.threads == 0 { std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) } else { a.threads };
    println!("matching bench: {source}");
    println!(
        "  {m} cells x {} points x {DESCRIPTOR_DIM}, tau={}, row_block={}, threads={threads}, product={}",
        points.len(),
        a.temperature,
        a.row_block,
        points.kernel_name()
    );

    let isa = crate::matching::simd::isa();
    println!(
        "  CPU: {}; detected {}; kernels use {} (SIMD cap {})",
        crate::cli::bench::cpu_model(),
        crate::matching::simd::detected_isa().describe(),
        isa.describe(),
        crate::matching::simd::cap().name()
    );
    println!("  packing the sub-map points (normalise + layout, once per query; best of 5): {pack_ms:.2} ms");
    for _ in 0..a.warmup {
        match_descriptors(&query, &points, &params, a.threshold)?;
    }
    let bar = indicatif::ProgressBar::new(a.repeats as u64);
    let mut times = Vec::with_capacity(a.repeats);
    let mut last = None;
    let cpu0 = process_cpu_seconds();
    for _ in 0..a.repeats.max(1) {
        let t = Instant::now();
        let r = match_descriptors(&query, &points, &params, 0.0)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        last = Some(r);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let cpu_ms = process_cpu_seconds().zip(cpu0).map(|(b, a0)| (b - a0) * 1e3 / times.len() as f64);
    times.sort_by(f64::total_cmp);
    println!(
        "  time ms: min {:.2}  p50 {:.2}  p90 {:.2}  max {:.2}  (over {} runs; includes threshold 0 so all MNN are kept)",
        times[0],
        percentile(&times, 0.5),
        percentile(&times, 0.9),
        times[times.len() - 1],
        times.len()
    );
    if let Some(c) = cpu_ms {
        println!("  CPU time per call (all threads, /proc/self/stat): {c:.1} ms  (on a busy machine wall time overstates; CPU/threads is the quiet-machine estimate)");
    }
    println!("  load average at start: {}", std::fs::read_to_string("/proc/loadavg").unwrap_or_default().trim());
    // Split: the product alone, same tiles and threads.
    let mut prod = Vec::with_capacity(times.len());
    for _ in 0..times.len() {
        let t = Instant::now();
        std::hint::black_box(crate::matching::dual_softmax::correlation_only(&query, &points, &params)?);
        prod.push(t.elapsed().as_secs_f64() * 1e3);
    }
    prod.sort_by(f64::total_cmp);
    println!("  product alone ms: min {:.2}  p50 {:.2}  (the rest of the p50 is dual-softmax sweeps, MNN and threading)", prod[0], percentile(&prod, 0.5));
    let flops = 2.0 * m as f64 * points.len() as f64 * DESCRIPTOR_DIM as f64;
    println!("  product: {:.2} GFLOP per call, {:.1} GFLOP/s at p50 (both passes counted once)", flops / 1e9, flops / 1e6 / percentile(&times, 0.5));
    let r = last.unwrap_or_default();
    let conf: Vec<f32> = r.matches.iter().map(|m| m.confidence).collect();
    let kept = conf.iter().filter(|&&c| c >= a.threshold).count();
    println!("  mutual nearest neighbours: {}; with confidence >= {}: {kept}; rows rescored on their possible winners: {}; recomputed in pass 2: {}", r.num_mutual, a.threshold, r.rows_rescored, r.rows_recomputed);
    println!("  {}", ConfidenceStats::from_confidences(&conf, &THRESHOLD_GRID).to_string().replace('\n', "\n  "));
    if points.product() != Product::F32 {
        // Agreement with the f32 product on the same inputs.
        let f32_points = PointDescriptors::for_product(&pts_raw, Product::F32)?;
        let reference = match_descriptors(&query, &f32_points, &params, 0.0)?;
        let pairs = |r: &crate::matching::MatchResult, thr: f32| -> std::collections::HashSet<(u32, u32)> {
            r.matches.iter().filter(|m| m.confidence >= thr).map(|m| (m.cell, m.point)).collect()
        };
        for (label, thr) in [("all mutual nearest neighbours", 0.0), ("confidence >= threshold", a.threshold)] {
            let (want, got) = (pairs(&reference, thr), pairs(&r, thr));
            let shared = want.intersection(&got).count();
            println!(
                "  agreement with the f32 product, {label}: {shared}/{} of f32's kept ({:.2} %), {} extra",
                want.len(),
                100.0 * shared as f64 / want.len().max(1) as f64,
                got.len() - shared
            );
        }
    }
    if !planted_truth.is_empty() {
        let found: std::collections::HashSet<(u32, u32)> = r.matches.iter().map(|m| (m.cell, m.point)).collect();
        let hit = planted_truth.iter().filter(|t| found.contains(t)).count();
        println!("  planted pairs recovered as MNN: {hit}/{} (several points may share a cell, only one can be mutual)", planted_truth.len());
    }
    Ok(())
}

/// utime + stime of this process (all threads, including finished ones) in seconds.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (u, s): (f64, f64) = (f.get(11)?.parse().ok()?, f.get(12)?.parse().ok()?);
    Some((u + s) / 100.0) // USER_HZ is 100 on Linux
}
