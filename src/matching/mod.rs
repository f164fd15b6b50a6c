//! `matching`: the direct 2D-3D matcher (SensLoc §3.3). Query coarse XFeat descriptors are
//! correlated with the sub-map's averaged 3D-point descriptors; dual-softmax, mutual nearest
//! neighbours and a confidence threshold give cell ↔ point matches, then the keypoint heatmap
//! refines each matched cell to a sub-pixel position.

pub mod bench;
mod bf16;
mod int8;
pub mod calibrate;
pub mod dual_softmax;
mod kernels;
pub mod refine;

pub use calibrate::ConfidenceStats;
pub use dual_softmax::{match_descriptors, DualSoftmaxParams, Match, MatchResult, PointDescriptors, Product, DESCRIPTOR_DIM};
pub use refine::{refine_cells, KeypointHeatmap};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchError {
    #[error("matching input has the wrong shape: {0}")]
    Shape(String),
    #[error("matching input is not finite: {0}")]
    NonFinite(String),
    #[error("invalid matching configuration: {0}")]
    Config(String),
}

/// Matcher settings. τ and θ must be calibrated on data (`sensloc bench matching` prints the
/// confidence distribution): with XFeat the dual-softmax is flat, at τ = 0.1 peak probabilities on
/// the lund data are ≈ 0.005.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MatcherConfig {
    pub dual_softmax: DualSoftmaxParams,
    /// θ for ordinary captures.
    pub threshold: f32,
    /// θ for night captures (hint "night" or low measured brightness).
    pub low_light_threshold: f32,
    /// Mean Rec.601 luma in [0, 1] below which the image counts as low light.
    pub low_light_brightness: f32,
    /// Soft-argmax temperature of the fine refinement, on the log-heatmap (see `refine`).
    pub refine_temperature: f32,
}

impl Default for MatcherConfig {
    fn default() -> Self {
        Self {
            dual_softmax: DualSoftmaxParams::default(),
            threshold: 0.05,
            low_light_threshold: 0.005,
            low_light_brightness: 0.15,
            refine_temperature: 0.25,
        }
    }
}

impl MatcherConfig {
    /// θ for a request: the low-light value when the client says "night" or the image is dark.
    pub fn threshold_for(&self, night_hint: bool, mean_brightness: Option<f32>) -> f32 {
        let dark = mean_brightness.is_some_and(|b| b < self.low_light_brightness);
        if night_hint || dark {
            self.low_light_threshold
        } else {
            self.threshold
        }
    }
}

/// Mean Rec.601 luma of a planar RGB image in [0, 1] (the network input's CHW layout);
/// None if the slice is not 3 equal non-empty planes.
pub fn mean_brightness_chw(chw: &[f32]) -> Option<f32> {
    if chw.is_empty() || !chw.len().is_multiple_of(3) {
        return None;
    }
    let n = chw.len() / 3;
    let (r, rest) = chw.split_at(n);
    let (g, b) = rest.split_at(n);
    let s: f64 = r.iter().zip(g).zip(b).map(|((&r, &g), &b)| (0.299 * r + 0.587 * g + 0.114 * b) as f64).sum();
    let m = (s / n as f64) as f32;
    m.is_finite().then_some(m)
}

/// A matched cell with its refined keypoint.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Correspondence {
    pub cell: u32,
    pub point: u32,
    pub confidence: f32,
    /// Refined keypoint in original-image pixels (distorted; pose undistorts).
    pub xy: [f64; 2],
}

/// Matching + refinement for one query. `query` is [cells_h·cells_w × 64] row-major, `heatmap`
/// [cells_h·8 × cells_w·8]; orig px = net px · scale.
pub fn match_and_refine(
    query: &[f32],
    heatmap: &KeypointHeatmap,
    scale: [f64; 2],
    points: &PointDescriptors,
    cfg: &MatcherConfig,
    threshold: f32,
) -> Result<(Vec<Correspondence>, MatchResult), MatchError> {
    let cells = heatmap.cells_w * heatmap.cells_h;
    if query.len() != cells * DESCRIPTOR_DIM {
        return Err(MatchError::Shape(format!("{} query values for {} cells × {DESCRIPTOR_DIM}", query.len(), cells)));
    }
    let res = match_descriptors(query, points, &cfg.dual_softmax, threshold)?;
    let xy = refine_cells(heatmap, res.matches.iter().map(|m| m.cell as usize), cfg.refine_temperature, scale[0], scale[1])?;
    let corr = res.matches.iter().zip(xy).map(|(m, xy)| Correspondence { cell: m.cell, point: m.point, confidence: m.confidence, xy }).collect();
    Ok((corr, res))
}

#[cfg(test)]
mod tests;
