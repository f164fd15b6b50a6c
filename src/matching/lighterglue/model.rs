//! LighterGlue (XFeat's 3-layer LightGlue) in an ONNX Runtime session: one image pair per run.
//! The export takes LightGlue-normalised keypoints, `(xy − size/2) / (max(w, h)/2)`, and
//! L2-normalised 64-d XFeat descriptors; it returns every mutual match with its score.
//! Measured on lund reference pairs (sampson distance under the COLMAP poses): with this
//! normalisation 92–95 % of the matches are within 4 px; with raw pixels 71–81 %.

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorRef;

use crate::features::runtime::{session_builder, RuntimeConfig};
use crate::features::FeatureError;

pub const DIM: usize = 64;
const IN_KPTS: [&str; 2] = ["kpts0", "kpts1"];
const IN_DESC: [&str; 2] = ["desc0", "desc1"];
const OUT_MATCHES: &str = "matches";
const OUT_SCORES: &str = "scores";
/// Path of the project-owned model, relative to the repository root.
pub const MODEL_REL_PATH: &str = "models/lighterglue/lighterglue_L3.onnx";

/// Keypoints as the network takes them: LightGlue-normalised positions and `len × 64` unit
/// descriptors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct KeypointSet {
    pub positions: Vec<[f32; 2]>,
    pub descriptors: Vec<f32>,
}

impl KeypointSet {
    /// From original-image pixels of a `width × height` image: centred, the long side spanning [−1, 1].
    pub fn from_pixels(xy: impl IntoIterator<Item = [f32; 2]>, descriptors: Vec<f32>, width: u32, height: u32) -> Self {
        let (cx, cy) = (width as f32 / 2.0, height as f32 / 2.0);
        let s = width.max(height).max(1) as f32 / 2.0;
        Self { positions: xy.into_iter().map(|p| [(p[0] - cx) / s, (p[1] - cy) / s]).collect(), descriptors }
    }

    /// Several images' keypoints as one canvas, side by side along x, `CANVAS_GAP` apart:
    /// each keeps its own trained scale, and one network run matches a query against all.
    pub fn side_by_side(sets: &[KeypointSet]) -> Self {
        let mut out = KeypointSet::default();
        for (i, s) in sets.iter().enumerate() {
            let dx = i as f32 * (2.0 + CANVAS_GAP);
            out.positions.extend(s.positions.iter().map(|p| [p[0] + dx, p[1]]));
            out.descriptors.extend_from_slice(&s.descriptors);
        }
        out
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    fn check(&self, which: &str) -> Result<(), FeatureError> {
        if self.descriptors.len() != self.positions.len() * DIM {
            return Err(FeatureError::BadInput(format!("{which}: {} descriptor values for {} keypoints of 64", self.descriptors.len(), self.positions.len())));
        }
        if self.positions.iter().flatten().chain(&self.descriptors).any(|v| !v.is_finite()) {
            return Err(FeatureError::BadInput(format!("{which}: keypoints or descriptors are not finite")));
        }
        Ok(())
    }
}

/// Normalised units between two images of a canvas (an image spans 2 along its long side).
pub const CANVAS_GAP: f32 = 1.0;

/// A match between keypoint `a` of the first set and `b` of the second, with its score in (0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlueMatch {
    pub a: u32,
    pub b: u32,
    pub score: f32,
}

/// The LighterGlue session.
pub struct LighterGlue {
    session: Session,
    path: PathBuf,
}

impl LighterGlue {
    pub fn load(path: impl AsRef<Path>, cfg: &RuntimeConfig) -> Result<Self, FeatureError> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|e| FeatureError::ModelFile { path: path.clone(), message: e.to_string() })?;
        let session = session_builder(cfg)?.0.commit_from_memory(&bytes)?;
        let ins: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        let outs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        let ok = IN_KPTS.iter().chain(&IN_DESC).all(|n| ins.contains(n)) && [OUT_MATCHES, OUT_SCORES].iter().all(|n| outs.contains(n));
        if !ok {
            return Err(FeatureError::ModelShape {
                path,
                message: format!("expected LighterGlue's inputs kpts0, kpts1, desc0, desc1 and outputs matches, scores; found {ins:?} → {outs:?}"),
            });
        }
        Ok(Self { session, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The matches of one pair scoring at least `min_score`. An empty set matches nothing
    /// (the network needs at least one keypoint on each side).
    pub fn match_pair(&mut self, a: &KeypointSet, b: &KeypointSet, min_score: f32) -> Result<Vec<GlueMatch>, FeatureError> {
        a.check("first keypoint set")?;
        b.check("second keypoint set")?;
        if a.is_empty() || b.is_empty() {
            return Ok(Vec::new());
        }
        let (ka, kb) = (a.positions.as_flattened(), b.positions.as_flattened());
        let (na, nb) = (a.len() as i64, b.len() as i64);
        let outputs = self.session.run(ort::inputs![
            IN_KPTS[0] => TensorRef::from_array_view(([1, na, 2], ka))?,
            IN_KPTS[1] => TensorRef::from_array_view(([1, nb, 2], kb))?,
            IN_DESC[0] => TensorRef::from_array_view(([1, na, DIM as i64], a.descriptors.as_slice()))?,
            IN_DESC[1] => TensorRef::from_array_view(([1, nb, DIM as i64], b.descriptors.as_slice()))?,
        ])?;
        let (_, idx) = outputs[OUT_MATCHES].try_extract_tensor::<i64>()?;
        let (_, scores) = outputs[OUT_SCORES].try_extract_tensor::<f32>()?;
        if idx.len() != 2 * scores.len() {
            return Err(FeatureError::Ort(format!("LighterGlue returned {} index values for {} scores", idx.len(), scores.len())));
        }
        let valid = |i: i64, n: i64| (0..n).contains(&i);
        Ok(idx
            .chunks_exact(2)
            .zip(scores)
            .filter(|(m, &s)| s >= min_score && valid(m[0], na) && valid(m[1], nb))
            .map(|(m, &score)| GlueMatch { a: m[0] as u32, b: m[1] as u32, score })
            .collect())
    }
}

/// Finds `models/lighterglue/lighterglue_L3.onnx` where the XFeat model is looked for.
pub fn default_model_path() -> Result<PathBuf, FeatureError> {
    crate::features::runtime::search_roots().iter().map(|r| r.join(MODEL_REL_PATH)).find(|p| p.is_file()).ok_or_else(|| FeatureError::ModelFile {
        path: PathBuf::from(MODEL_REL_PATH),
        message: "not found next to the executable, in the current directory or the source tree".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_centres_and_scales_by_the_long_side() {
        let k = KeypointSet::from_pixels([[0.0, 0.0], [512.0, 384.0], [1024.0, 768.0]], vec![0.0; 3 * DIM], 1024, 768);
        assert_eq!(k.positions, vec![[-1.0, -0.75], [0.0, 0.0], [1.0, 0.75]]);
        let two = KeypointSet::side_by_side(&[k.clone(), k.clone()]);
        assert_eq!((two.len(), two.positions[3], two.positions[4]), (6, [2.0, -0.75], [3.0, 0.0]));
        let bad = KeypointSet { descriptors: vec![0.0; DIM], ..k.clone() };
        assert!(bad.check("q").is_err());
        let nan = KeypointSet { positions: vec![[f32::NAN, 0.0]], descriptors: vec![0.0; DIM] };
        assert!(nan.check("q").unwrap_err().to_string().contains("not finite"));
    }
}
