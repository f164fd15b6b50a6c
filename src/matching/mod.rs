//! `matching`: the direct 2D-3D matcher (SensLoc §3.3). Query coarse XFeat descriptors are
//! correlated with the sub-map's averaged 3D-point descriptors; dual-softmax, mutual nearest
//! neighbours and a confidence threshold give cell ↔ point matches, then each matched cell is
//! refined to a sub-pixel position ([`Refinement`]). [`lighterglue`] is the attention matcher
//! of query keypoints against the references' stored keypoints; [`Matcher`] picks between them.

mod bf16;
mod f32_tile;
pub mod simd;
mod int8;
pub mod dual_softmax;
mod kernels;
pub mod lighterglue;
pub mod guided;
pub mod refine;

pub use dual_softmax::{match_descriptors, DualSoftmaxParams, Match, MatchResult, PointDescriptors, Product, DESCRIPTOR_DIM};
pub use refine::KeypointHeatmap;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchError {
    #[error("matching input has the wrong shape: {0}")]
    Shape(String),
    #[error("matching input is not finite: {0}")]
    NonFinite(String),
    #[error("invalid matching configuration: {0}")]
    Config(String),
}

/// Which 2D-3D matcher runs: the paper's direct matcher, LighterGlue against the references'
/// keypoints, or direct first and LighterGlue when direct is not confident.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Matcher {
    #[default]
    Direct,
    Lighterglue,
    Auto,
}

impl Matcher {
    pub const ALL: [Matcher; 3] = [Matcher::Direct, Matcher::Lighterglue, Matcher::Auto];
    pub const ALLOWED: &'static str = "direct, lighterglue, auto";

    pub fn name(self) -> &'static str {
        match self {
            Matcher::Direct => "direct",
            Matcher::Lighterglue => "lighterglue",
            Matcher::Auto => "auto",
        }
    }
}

impl std::str::FromStr for Matcher {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Matcher::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| format!("unknown matcher {s:?}; allowed: {}", Matcher::ALLOWED))
    }
}

/// Matcher settings; the defaults are the values calibrated for XFeat (README, "Calibration").
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct MatcherConfig {
    pub dual_softmax: DualSoftmaxParams,
    /// θ for ordinary captures.
    pub threshold: f32,
    /// θ for night captures (hint "night" or low measured brightness).
    pub low_light_threshold: f32,
    /// Mean Rec.601 luma in [0, 1] below which the image counts as low light.
    pub low_light_brightness: f32,
    /// How a matched cell becomes a pixel.
    pub refinement: Refinement,
    /// Soft-argmax temperature of [`Refinement::Heatmap`], on the log-heatmap (see `refine`).
    pub refine_temperature: f32,
    /// Cells whose XFeat reliability is below this (sky, blur, blank walls) are left out of the
    /// dual-softmax altogether: fewer rows to correlate. 0 keeps every cell.
    pub min_cell_reliability: f32,
}

/// τ for XFeat. The paper's τ = 0.1 leaves XFeat's dual-softmax so flat that its peak
/// probability is ≈ 0.008 and the paper's θ = 0.05 keeps no match at all.
pub const CALIBRATED_TAU: f32 = 0.05;
/// θ by day: ≈ 200 matches per demo query at 69 % correct.
pub const CALIBRATED_THETA_DAY: f32 = 0.005;
/// θ at night: 20 % more matches at a lower precision, as the paper's night threshold does.
pub const CALIBRATED_THETA_NIGHT: f32 = 0.002;

/// Cells below this XFeat reliability are not matched: chosen on the development benchmark's
/// calibration half (docs/results.md, "Speed on every CPU"); it keeps about 55 % of a day query's
/// cells, and the recall there went up, not down.
pub const CALIBRATED_MIN_CELL_RELIABILITY: f32 = 0.1;

impl Default for MatcherConfig {
    fn default() -> Self {
        Self {
            dual_softmax: DualSoftmaxParams::default(),
            threshold: CALIBRATED_THETA_DAY,
            low_light_threshold: CALIBRATED_THETA_NIGHT,
            low_light_brightness: 0.15,
            refinement: Refinement::Descriptor,
            refine_temperature: 0.25,
            min_cell_reliability: CALIBRATED_MIN_CELL_RELIABILITY,
        }
    }
}

/// How a matched coarse cell becomes a pixel (README, "Calibration").
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Refinement {
    /// The centre of the 8×8 cell.
    CellCentre,
    /// Soft-argmax of XFeat's keypoint heatmap in the cell plus a 1-cell margin.
    Heatmap,
    /// Peak of the point descriptor's similarity to the bilinearly sampled dense map, ±1 cell.
    Descriptor,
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
    /// Row of the point descriptors given to [`match_and_refine`].
    pub point: u32,
    pub confidence: f32,
    /// Refined keypoint in original-image pixels (distorted; pose undistorts).
    pub xy: [f64; 2],
}

/// Matching + refinement for one query: the dense features against `points` (`n × 64` f32, the
/// rows that [`PointDescriptors`] packs), θ = `threshold`.
pub fn match_and_refine(
    features: &crate::features::DenseFeatures,
    points: &[f32],
    cfg: &MatcherConfig,
    threshold: f32,
) -> Result<Vec<Correspondence>, MatchError> {
    let packed = PointDescriptors::for_product(points, cfg.dual_softmax.product)?;
    match_and_refine_packed(features, points, &packed, cfg, threshold)
}

/// [`match_and_refine`] with `points` already packed for `cfg`'s product (`packed` must be
/// `PointDescriptors::for_product(points, ..)`).
pub fn match_and_refine_packed(
    features: &crate::features::DenseFeatures,
    points: &[f32],
    packed: &PointDescriptors,
    cfg: &MatcherConfig,
    threshold: f32,
) -> Result<Vec<Correspondence>, MatchError> {
    let f = features;
    // `kept` is increasing, so the matches stay sorted by cell.
    let res = if cfg.min_cell_reliability > 0.0 {
        let kept: Vec<u32> = (0..f.reliability.len() as u32).filter(|&c| f.reliability[c as usize] >= cfg.min_cell_reliability).collect();
        let rows: Vec<f32> = kept.iter().flat_map(|&c| f.descriptors[c as usize * DESCRIPTOR_DIM..(c as usize + 1) * DESCRIPTOR_DIM].iter().copied()).collect();
        let mut r = match_descriptors(&rows, packed, &cfg.dual_softmax, threshold)?;
        r.matches.iter_mut().for_each(|m| m.cell = kept[m.cell as usize]);
        r
    } else {
        match_descriptors(&f.descriptors, packed, &cfg.dual_softmax, threshold)?
    };
    let heat = KeypointHeatmap::new(&f.heatmap, f.cells_w, f.cells_h)?;
    res.matches
        .iter()
        .map(|m| {
            let (cell, pt) = (m.cell as usize, m.point as usize);
            let net = match cfg.refinement {
                Refinement::CellCentre => refine::cell_centre(cell, f.cells_w),
                Refinement::Heatmap => heat.soft_argmax(cell, cfg.refine_temperature)?,
                Refinement::Descriptor => {
                    refine::refine_by_descriptor(&f.descriptors, f.cells_w, f.cells_h, cell, &points[pt * DESCRIPTOR_DIM..(pt + 1) * DESCRIPTOR_DIM], 4)
                }
            };
            Ok(Correspondence { cell: m.cell, point: m.point, confidence: m.confidence, xy: [net[0] * f.scale_x, net[1] * f.scale_y] })
        })
        .collect()
}

#[cfg(test)]
mod tests;
