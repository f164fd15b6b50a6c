//! The XFeat network in an ONNX Runtime session: any batch of same-size inputs in one run.
use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorRef;

use super::dense::{normalize, DenseFeatures, CELL, DESC_DIM};
use super::error::FeatureError;
use super::preprocess::NetInput;
use super::runtime::{session_builder, ExecutionTarget, RuntimeConfig};

/// Input / output names of `models/xfeat/xfeat_dynamic.onnx` (and of the original export).
const IN_IMAGE: &str = "input";
const OUT_DESC: &str = "output";
const OUT_KPTS: &str = "1266";
const OUT_REL: &str = "266";
/// 64 cell pixels + the "no keypoint" dustbin.
const KPT_CHANNELS: usize = CELL * CELL + 1;
/// Path of the project-owned model, relative to the repository root.
pub const MODEL_REL_PATH: &str = "models/xfeat/xfeat_dynamic.onnx";

/// Owns the ONNX Runtime sessions of XFeat.
///
/// On CPU, one image is run by the `intra_threads`-thread session (lowest latency), but a batch
/// is split across `intra_threads` single-thread sessions run side by side (data parallelism):
/// XFeat's small convolutions scale poorly inside one run (640x480: 1 thread ≈ 1.3-1.7x the
/// 2-thread time, not 2x), and one big batched run only adds cache traffic, so the shards are
/// what makes batch throughput exceed batch-1 throughput on a CPU. On CUDA a batch is one run.
pub struct XFeat {
    main: Worker,
    /// Single-thread CPU sessions for the shards of a batch; empty on CUDA or with 1 thread.
    shards: Vec<Worker>,
    path: PathBuf,
    cfg: RuntimeConfig,
    last: RunTiming,
    target: ExecutionTarget,
}

/// One session and its reused batch buffer (batches > 1 must be contiguous NCHW).
struct Worker {
    session: Session,
    staging: Vec<f32>,
}

/// Where the time of the last `run` went.
#[derive(Clone, Copy, Debug, Default)]
pub struct RunTiming {
    /// ONNX Runtime's session run.
    pub session_ms: f64,
    /// Output decoding: transpose + L2 normalisation, softmax + pixel shuffle.
    pub decode_ms: f64,
}

impl XFeat {
    /// Loads the model; checks it has XFeat's input and outputs.
    pub fn load(path: impl AsRef<Path>, cfg: &RuntimeConfig) -> Result<Self, FeatureError> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|e| FeatureError::ModelFile { path: path.clone(), message: e.to_string() })?;
        let (mut builder, target) = session_builder(cfg)?;
        let session = builder.commit_from_memory(&bytes)?;
        check_signature(&session, &path)?;
        let threads = match cfg.intra_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            t => t,
        };
        let mut shards = Vec::new();
        if target == ExecutionTarget::Cpu && threads > 1 {
            let one = RuntimeConfig { intra_threads: 1, ..cfg.clone() };
            for _ in 0..threads {
                let session = session_builder(&one)?.0.commit_from_memory(&bytes)?;
                shards.push(Worker { session, staging: Vec::new() });
            }
        }
        let main = Worker { session, staging: Vec::new() };
        Ok(XFeat { main, shards, path, cfg: cfg.clone(), last: RunTiming::default(), target })
    }

    /// Loads the project model found by [`default_model_path`].
    pub fn load_default(cfg: &RuntimeConfig) -> Result<Self, FeatureError> {
        Self::load(default_model_path()?, cfg)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn config(&self) -> &RuntimeConfig {
        &self.cfg
    }

    /// The execution provider in use (CPU when a requested CUDA provider was unavailable).
    pub fn execution_target(&self) -> ExecutionTarget {
        self.target
    }

    /// How many single-thread sessions a CPU batch is split over (0: batches run in one session).
    pub fn shard_sessions(&self) -> usize {
        self.shards.len()
    }

    /// Timing of the last successful `run`.
    pub fn last_timing(&self) -> RunTiming {
        self.last
    }

    /// Runs a batch of same-size inputs: one session run, or on CPU one run per shard with the
    /// shards side by side. An empty batch returns no features.
    pub fn run(&mut self, batch: &[&NetInput]) -> Result<Vec<DenseFeatures>, FeatureError> {
        let Some(first) = batch.first() else { return Ok(Vec::new()) };
        for (k, x) in batch.iter().enumerate() {
            x.validate()?;
            if (x.width, x.height) != (first.width, first.height) {
                return Err(FeatureError::BadInput(format!(
                    "batch item {k} is {}x{} but item 0 is {}x{}; a batch must share one size",
                    x.width, x.height, first.width, first.height
                )));
            }
        }
        if batch.len() == 1 || self.shards.is_empty() {
            let (feats, timing) = self.main.run(batch)?;
            self.last = timing;
            return Ok(feats);
        }
        let per = batch.len().div_ceil(self.shards.len());
        let results: Vec<_> = std::thread::scope(|scope| {
            let jobs: Vec<_> = self
                .shards
                .iter_mut()
                .zip(batch.chunks(per))
                .map(|(worker, part)| scope.spawn(move || worker.run(part)))
                .collect();
            jobs.into_iter()
                .map(|j| j.join().unwrap_or_else(|_| Err(FeatureError::Ort("a shard's inference thread panicked".into()))))
                .collect()
        });
        let mut feats = Vec::with_capacity(batch.len());
        let mut timing = RunTiming::default();
        for r in results {
            let (f, t) = r?;
            feats.extend(f);
            timing.session_ms = timing.session_ms.max(t.session_ms);
            timing.decode_ms = timing.decode_ms.max(t.decode_ms);
        }
        self.last = timing;
        Ok(feats)
    }
}

impl Worker {
    /// Runs a validated batch of same-size inputs in ONE session run.
    fn run(&mut self, batch: &[&NetInput]) -> Result<(Vec<DenseFeatures>, RunTiming), FeatureError> {
        let Some(first) = batch.first() else { return Ok((Vec::new(), RunTiming::default())) };
        let (w, h) = (first.width as usize, first.height as usize);
        let n = batch.len();
        let shape = [n as i64, 3, h as i64, w as i64];
        let input = if n == 1 {
            TensorRef::from_array_view((shape, first.chw.as_slice()))?
        } else {
            self.staging.clear();
            for x in batch {
                self.staging.extend_from_slice(&x.chw);
            }
            TensorRef::from_array_view((shape, self.staging.as_slice()))?
        };
        let t0 = std::time::Instant::now();
        let outputs = self.session.run(ort::inputs![IN_IMAGE => input])?;
        let t1 = std::time::Instant::now();
        let (cw, ch) = (w / CELL, h / CELL);
        let cells = cw * ch;
        let expect = |name: &str, c: usize| -> Result<&[f32], FeatureError> {
            let v = outputs.get(name).ok_or_else(|| FeatureError::Ort(format!("missing output {name}")))?;
            let (s, data) = v.try_extract_tensor::<f32>()?;
            let want = [n as i64, c as i64, ch as i64, cw as i64];
            if s.as_ref() != want {
                return Err(FeatureError::Ort(format!("output {name} has shape {s:?}, expected {want:?}")));
            }
            Ok(data)
        };
        let desc = expect(OUT_DESC, DESC_DIM)?;
        let kpts = expect(OUT_KPTS, KPT_CHANNELS)?;
        let rel = expect(OUT_REL, 1)?;
        let feats: Vec<DenseFeatures> = batch
            .iter()
            .enumerate()
            .map(|(b, x)| DenseFeatures {
                cells_w: cw,
                cells_h: ch,
                descriptors: descriptors_hwc(&desc[b * DESC_DIM * cells..(b + 1) * DESC_DIM * cells], cells),
                heatmap: heatmap_from_logits(&kpts[b * KPT_CHANNELS * cells..(b + 1) * KPT_CHANNELS * cells], cw, ch),
                reliability: rel[b * cells..(b + 1) * cells].to_vec(),
                scale_x: x.scale_x,
                scale_y: x.scale_y,
            })
            .collect();
        let timing = RunTiming { session_ms: (t1 - t0).as_secs_f64() * 1e3, decode_ms: t1.elapsed().as_secs_f64() * 1e3 };
        Ok((feats, timing))
    }
}

/// [64, cells] channel-major → [cells, 64], each L2-normalised. Blocked by 64 cells so the
/// scattered writes stay in L1.
fn descriptors_hwc(chw: &[f32], cells: usize) -> Vec<f32> {
    const BLOCK: usize = 64;
    let mut out = vec![0f32; cells * DESC_DIM];
    for start in (0..cells).step_by(BLOCK) {
        let end = (start + BLOCK).min(cells);
        for c in 0..DESC_DIM {
            let plane = &chw[c * cells + start..c * cells + end];
            for (k, &v) in plane.iter().enumerate() {
                out[(start + k) * DESC_DIM + c] = v;
            }
        }
    }
    out.chunks_exact_mut(DESC_DIM).for_each(normalize);
    out
}

/// Softmax over the 65 channels per cell, dustbin dropped, pixel-shuffled: channel ky*8+kx of
/// cell (i, j) is network pixel (8i+ky, 8j+kx). Exponentials are written straight to their
/// heatmap pixel, then scaled by the cell's 1/sum in raster order.
fn heatmap_from_logits(logits: &[f32], cw: usize, ch: usize) -> Vec<f32> {
    let cells = cw * ch;
    let mut max = vec![f32::NEG_INFINITY; cells];
    for c in 0..KPT_CHANNELS {
        for (m, &v) in max.iter_mut().zip(&logits[c * cells..(c + 1) * cells]) {
            *m = m.max(v);
        }
    }
    // The dustbin's share starts the sums.
    let dust = &logits[CELL * CELL * cells..KPT_CHANNELS * cells];
    let mut sum: Vec<f32> = dust.iter().zip(&max).map(|(&l, &m)| (l - m).exp()).collect();
    let width = cw * CELL;
    let mut heat = vec![0f32; cells * CELL * CELL];
    for c in 0..CELL * CELL {
        let (ky, kx) = (c / CELL, c % CELL);
        let plane = &logits[c * cells..(c + 1) * cells];
        for i in 0..ch {
            let row = &mut heat[(i * CELL + ky) * width..(i * CELL + ky + 1) * width];
            for j in 0..cw {
                let k = i * cw + j;
                let e = (plane[k] - max[k]).exp();
                row[j * CELL + kx] = e;
                sum[k] += e;
            }
        }
    }
    let inv: Vec<f32> = sum.iter().map(|s| 1.0 / s).collect();
    for (y, row) in heat.chunks_exact_mut(width).enumerate() {
        let inv_row = &inv[(y / CELL) * cw..(y / CELL + 1) * cw];
        for (px, cell) in row.chunks_exact_mut(CELL).zip(inv_row) {
            px.iter_mut().for_each(|p| *p *= cell);
        }
    }
    heat
}

/// Checks the session has XFeat's input and outputs.
fn check_signature(session: &Session, path: &Path) -> Result<(), FeatureError> {
    let has_in = session.inputs().iter().any(|o| o.name() == IN_IMAGE);
    let outs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
    if !has_in || ![OUT_DESC, OUT_KPTS, OUT_REL].iter().all(|n| outs.contains(n)) {
        return Err(FeatureError::ModelShape {
            path: path.to_path_buf(),
            message: format!("expected input `{IN_IMAGE}` and outputs `{OUT_DESC}`, `{OUT_KPTS}`, `{OUT_REL}`; found outputs {outs:?}"),
        });
    }
    Ok(())
}

/// Finds `models/xfeat/xfeat_dynamic.onnx` next to the executable (or its ancestors), in the
/// current directory (or its ancestors), or in the crate root this binary was built from.
pub fn default_model_path() -> Result<PathBuf, FeatureError> {
    super::runtime::search_roots()
        .iter().map(|r| r.join(MODEL_REL_PATH)).find(|p| p.is_file()).ok_or_else(|| FeatureError::ModelFile {
        path: PathBuf::from(MODEL_REL_PATH),
        message: "not found next to the executable, in the current directory or the source tree".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heatmap_softmax_drops_dustbin_and_shuffles() {
        // One cell: logit 10 at channel 8*3+5 (pixel row 3, col 5), others 0.
        let mut l = vec![0f32; KPT_CHANNELS];
        l[3 * 8 + 5] = 10.0;
        let h = heatmap_from_logits(&l, 1, 1);
        let e10 = 10f32.exp();
        let p = e10 / (e10 + 64.0);
        assert!((h[3 * 8 + 5] - p).abs() < 1e-6);
        let total: f32 = h.iter().sum();
        assert!((total - (e10 + 63.0) / (e10 + 64.0)).abs() < 1e-5, "dustbin mass removed");
    }

    #[test]
    fn descriptors_transposed_and_normalised() {
        let cells = 2;
        let mut chw = vec![0f32; DESC_DIM * cells];
        chw[0] = 3.0; // channel 0, cell 0
        chw[cells] = 4.0; // channel 1, cell 0
        chw[5 * cells + 1] = -2.0; // channel 5, cell 1
        let d = descriptors_hwc(&chw, cells);
        assert!((d[0] - 0.6).abs() < 1e-6 && (d[1] - 0.8).abs() < 1e-6);
        assert!((d[DESC_DIM + 5] + 1.0).abs() < 1e-6);
    }
}
