//! `sensloc bench features`: ms per image of XFeat at several sizes, batches and thread counts
//! on real images, with Python onnxruntime on the original export as a same-run reference.
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use crate::stats::median;
use serde::Serialize;

use crate::features::preprocess::preprocess_exact;
use crate::features::{decode_image, ImageLimits, NetInput, RuntimeConfig, XFeat};

pub struct BenchOptions {
    pub images: PathBuf,
    pub model: PathBuf,
    /// Original fixed-size export, run by Python onnxruntime for the reference.
    pub original: PathBuf,
    pub python: PathBuf,
    pub json: Option<PathBuf>,
    /// Timed images per configuration (runs = max(3, images / batch)).
    pub images_per_config: usize,
    pub threads: Vec<usize>,
    pub batches: Vec<usize>,
    pub sizes: Vec<(u32, u32)>,
    pub target: crate::features::ExecutionTarget,
    pub spinning: bool,
    /// Back-to-back python/sensloc rounds for the headline ratio.
    pub pairs: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct Record {
    pub width: u32,
    pub height: u32,
    pub batch: usize,
    pub threads: usize,
    pub ms_per_image: f64,
}

#[derive(Serialize)]
struct Report<'a> {
    records: &'a [Record],
    /// Python onnxruntime on the original model, before and after the grid.
    python_reference: &'a [Record],
    /// Back-to-back rounds (python, then sensloc) at 640x640, 2 threads, batch 1.
    paired: &'a [Pair],
    checks: &'a [Check],
    note: &'static str,
    load_before: Option<f64>,
    load_after: Option<f64>,
    cpus: usize,
}

#[derive(Serialize)]
struct Pair {
    python_ms: f64,
    sensloc_ms: f64,
    ratio: f64,
}

#[derive(Serialize)]
struct Check {
    name: String,
    value: f64,
    target: f64,
    pass: bool,
}

fn load_images(dir: &Path) -> anyhow::Result<Vec<crate::features::UprightImage>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading image folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("jpg") || x.eq_ignore_ascii_case("png")))
        .collect();
    paths.sort();
    paths.truncate(16);
    if paths.is_empty() {
        bail!("no .jpg/.png images in {}", dir.display());
    }
    paths
        .iter()
        .map(|p| {
            let bytes = std::fs::read(p).with_context(|| p.display().to_string())?;
            decode_image(&bytes, &ImageLimits::default()).with_context(|| p.display().to_string())
        })
        .collect()
}

fn python_reference(o: &BenchOptions, threads: &[usize]) -> anyhow::Result<Vec<Record>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/bench_xfeat_python.py");
    let threads: Vec<String> = threads.iter().map(|t| t.to_string()).collect();
    let out = Command::new(&o.python)
        .arg(&script)
        .args(["--model".as_ref(), o.original.as_os_str(), "--images".as_ref(), o.images.as_os_str()])
        .args(["--size", "640x640", "--threads", &threads.join(","), "--reps", &o.images_per_config.max(3).to_string()])
        .output()
        .with_context(|| format!("running {} {}", o.python.display(), script.display()))?;
    if !out.status.success() {
        bail!("python reference failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let mut recs = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines().filter(|l| l.starts_with('{')) {
        let v: serde_json::Value = serde_json::from_str(line)?;
        let num = |k: &str| v[k].as_f64().with_context(|| format!("python output lacks {k}: {line}"));
        recs.push(Record { width: num("width")? as u32, height: num("height")? as u32, batch: num("batch")? as usize, threads: num("threads")? as usize, ms_per_image: num("ms_per_image")? });
    }
    Ok(recs)
}

/// 1-minute load average (Linux), to judge how noisy the figures are.
fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

pub fn run(o: &BenchOptions) -> anyhow::Result<()> {
    let images = load_images(&o.images)?;
    let load_before = load_average();
    let have_python = o.python.is_file() && o.original.is_file();
    if !have_python {
        eprintln!("python reference skipped: need {} and {}", o.python.display(), o.original.display());
    }
    let mut python = Vec::new();
    if have_python {
        eprintln!("python onnxruntime on {} (pass 1)...", o.original.display());
        python.extend(python_reference(o, &o.threads)?);
    }
    let total: usize = o.threads.len() * o.sizes.len() * o.batches.len();
    let bar = indicatif::ProgressBar::new(total as u64).with_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut records = Vec::new();
    for &threads in &o.threads {
        let mut net = XFeat::load(&o.model, &RuntimeConfig { intra_threads: threads, target: o.target, spinning: o.spinning })?;
        if threads == o.threads[0] {
            eprintln!("execution target: {:?}", net.execution_target());
        }
        for &(w, h) in &o.sizes {
            let inputs: Vec<NetInput> = images.iter().map(|im| preprocess_exact(im, w, h)).collect::<Result<_, _>>()?;
            // Batches are interleaved run by run, so load drift on a shared machine hits them alike.
            let pick = |k: usize, batch: usize| -> Vec<&NetInput> { (0..batch).map(|b| &inputs[(k * batch + b) % inputs.len()]).collect() };
            for &batch in &o.batches {
                net.run(&pick(0, batch))?; // warm-up: shape-specific planning and allocation
            }
            let rounds = (o.images_per_config / 3).max(5);
            let mut ms: Vec<Vec<f64>> = vec![Vec::with_capacity(rounds); o.batches.len()];
            bar.set_message(format!("{w}x{h} threads {threads}"));
            for k in 0..rounds {
                for (bi, &batch) in o.batches.iter().enumerate() {
                    let b = pick(k + 1, batch);
                    let t = Instant::now();
                    net.run(&b)?;
                    ms[bi].push(t.elapsed().as_secs_f64() * 1e3 / batch as f64);
                }
            }
            for (bi, &batch) in o.batches.iter().enumerate() {
                records.push(Record { width: w, height: h, batch, threads, ms_per_image: median(&ms[bi]) });
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    // Paired rounds for the headline ratio: Python then ours, back to back, 640x640 2 threads.
    let mut pairs: Vec<Pair> = Vec::new();
    if have_python && o.pairs > 0 {
        let mut net = XFeat::load(&o.model, &RuntimeConfig { intra_threads: 2, target: o.target, spinning: o.spinning })?;
        let inputs: Vec<NetInput> = images.iter().map(|im| preprocess_exact(im, 640, 640)).collect::<Result<_, _>>()?;
        net.run(&[&inputs[0]])?;
        for round in 0..o.pairs {
            eprintln!("paired round {}/{}: python then sensloc, 640x640 2 threads batch 1", round + 1, o.pairs);
            let py = python_reference(o, &[2])?.first().map(|r| r.ms_per_image).context("python printed no record")?;
            let mut ms: Vec<f64> = Vec::new();
            for k in 0..o.images_per_config.max(3) {
                let t = Instant::now();
                net.run(&[&inputs[k % inputs.len()]])?;
                ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let ours = median(&ms);
            pairs.push(Pair { python_ms: py, sensloc_ms: ours, ratio: ours / py });
        }
    }
    if have_python {
        eprintln!("python onnxruntime (pass 2)...");
        python.extend(python_reference(o, &o.threads)?);
    }

    println!("XFeat ({}), ms per image, median; includes output decoding (softmax, transpose, L2)", o.model.display());
    println!("{:>10} {:>6} {:>8} {:>12}", "size", "batch", "threads", "ms/image");
    for r in &records {
        println!("{:>10} {:>6} {:>8} {:>12.2}", format!("{}x{}", r.width, r.height), r.batch, r.threads, r.ms_per_image);
    }
    for r in &python {
        println!("{:>10} {:>6} {:>8} {:>12.2}   python onnxruntime, original model", format!("{}x{}", r.width, r.height), r.batch, r.threads, r.ms_per_image);
    }
    let find = |w, h, b, t| records.iter().find(|r| (r.width, r.height, r.batch, r.threads) == (w, h, b, t)).map(|r| r.ms_per_image);
    let mut checks = Vec::new();
    for p in &pairs {
        println!("paired 640x640 2 threads batch 1: python {:.2} ms, sensloc {:.2} ms, ratio {:.3}", p.python_ms, p.sensloc_ms, p.ratio);
    }
    if !pairs.is_empty() {
        let r = median(&pairs.iter().map(|p| p.ratio).collect::<Vec<_>>());
        checks.push(Check { name: format!("640x640 2 threads batch 1: sensloc / python (median of {} pairs)", pairs.len()), value: r, target: 1.1, pass: r <= 1.1 });
    }
    if let Some(ms) = find(640, 480, 1, 2) {
        checks.push(Check { name: "640x480 2 threads batch 1 ms/image".into(), value: ms, target: 40.0, pass: ms <= 40.0 });
    }
    for &t in &o.threads {
        for &(w, h) in &o.sizes {
            if let (Some(b1), Some(b8)) = (find(w, h, 1, t), find(w, h, 8, t)) {
                checks.push(Check { name: format!("{w}x{h} {t} threads: batch-8 / batch-1 ms per image"), value: b8 / b1, target: 1.0, pass: b8 <= b1 });
            }
        }
    }
    for c in &checks {
        println!("{} {:<58} {:>8.3} (target {})", if c.pass { "PASS" } else { "FAIL" }, c.name, c.value, c.target);
    }
    let note = "timings on a shared machine are noisy; rerun on a quiet machine for final figures";
    let load_after = load_average();
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    println!("load average (1 min) before {:?}, after {:?}, on {cpus} CPUs", load_before, load_after);
    println!("note: {note}");
    if let Some(path) = &o.json {
        let report = Report { records: &records, python_reference: &python, paired: &pairs, checks: &checks, note, load_before, load_after, cpus };
        std::fs::write(path, serde_json::to_string_pretty(&report)?).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
