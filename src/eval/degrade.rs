//! `--degrade dark`: a low-light simulation of a query image, so that the demo can show day vs
//! low light without real night images. The model, in order:
//!
//! 1. **Under-exposure**: linear-light intensity × 0.04 (about 4.6 stops), in linear sRGB.
//! 2. **Colour cast** of sodium-vapour street light: linear R, G, B × 1.0, 0.72, 0.42.
//! 3. **Blur** from a long exposure / wide aperture: Gaussian, σ = 1.5 px (in the original image).
//! 4. **Sensor noise**: Gaussian shot + read noise in 8-bit sRGB, σ = √(3² + 0.8·v) levels for
//!    value v, drawn from a PCG stream seeded with `seed` and the query id (reproducible).
//!
//! The result is re-encoded as PNG (lossless, no EXIF: the request must carry the camera).
//!
//! `--degrade night` is the much harder model of [`super::night`] (light pools, lit windows,
//! 6.5 stops under-exposure, motion blur, strong noise, JPEG 70); `night-exposed` is that
//! night brightened back by the phone's gain.

use image::{ImageEncoder, RgbImage};
use rand::{Rng, SeedableRng};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Degradation {
    /// The image as it is.
    #[serde(rename = "none")]
    None,
    #[serde(rename = "dark")]
    Dark,
    #[serde(rename = "night")]
    Night,
    #[serde(rename = "night-exposed")]
    NightExposed,
}

impl Degradation {
    pub fn name(self) -> &'static str {
        match self {
            Degradation::None => "none",
            Degradation::Dark => "dark",
            Degradation::Night => "night",
            Degradation::NightExposed => "night-exposed",
        }
    }

    /// File extension of the encoded degraded image (the night models end as JPEG).
    pub fn extension(self) -> &'static str {
        match self {
            Degradation::Night | Degradation::NightExposed => "jpg",
            Degradation::None | Degradation::Dark => "png",
        }
    }

    /// The condition label of a degraded query: `day` → `day-dark`.
    pub fn label(self, condition: &str) -> String {
        match self {
            Degradation::None => condition.to_string(),
            Degradation::Dark | Degradation::Night | Degradation::NightExposed => format!("{condition}-{}", self.name()),
        }
    }
}

impl std::str::FromStr for Degradation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "dark" => Ok(Self::Dark),
            "night" => Ok(Self::Night),
            "night-exposed" => Ok(Self::NightExposed),
            other => Err(format!("unknown degradation '{other}'; allowed: none, dark, night, night-exposed")),
        }
    }
}

pub const EXPOSURE: f32 = 0.04;
pub const CAST_RGB: [f32; 3] = [1.0, 0.72, 0.42];
pub const BLUR_SIGMA_PX: f32 = 1.5;
pub const READ_NOISE: f32 = 3.0;
pub const SHOT_NOISE: f32 = 0.8;

pub(super) fn to_linear(v: f32) -> f32 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

pub(super) fn to_srgb(v: f32) -> f32 {
    if v <= 0.003_130_8 {
        v * 12.92
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// 64-bit FNV-1a, so that each query gets its own noise stream.
pub(super) fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Applies the low-light model to an RGB image.
pub fn darken(img: &RgbImage, seed: u64, id: &str) -> RgbImage {
    let lut: Vec<[f32; 3]> = (0..256)
        .map(|v| {
            let l = to_linear(v as f32 / 255.0) * EXPOSURE;
            [0, 1, 2].map(|c| to_srgb(l * CAST_RGB[c]) * 255.0)
        })
        .collect();
    let mut dark = image::ImageBuffer::<image::Rgb<f32>, Vec<f32>>::new(img.width(), img.height());
    for (d, s) in dark.pixels_mut().zip(img.pixels()) {
        *d = image::Rgb([lut[s[0] as usize][0], lut[s[1] as usize][1], lut[s[2] as usize][2]]);
    }
    let blurred = image::imageops::blur(&dark, BLUR_SIGMA_PX);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ fnv1a(id));
    let mut out = RgbImage::new(img.width(), img.height());
    for (o, b) in out.pixels_mut().zip(blurred.pixels()) {
        for c in 0..3 {
            let v = b[c];
            let sigma = (READ_NOISE * READ_NOISE + SHOT_NOISE * v.max(0.0)).sqrt();
            o[c] = (v + sigma * gaussian(&mut rng)).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// A standard normal sample (Box–Muller).
pub(super) fn gaussian(rng: &mut impl Rng) -> f32 {
    let u1: f32 = rng.random::<f32>().max(1e-7);
    let u2: f32 = rng.random::<f32>();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Decodes an encoded image, degrades it, and re-encodes it (PNG; JPEG 70 for the nights).
pub fn degrade_bytes(bytes: &[u8], how: Degradation, seed: u64, id: &str) -> Result<Vec<u8>, String> {
    let decode = || image::load_from_memory(bytes).map(|i| i.to_rgb8()).map_err(|e| format!("cannot decode the image to degrade it: {e}"));
    match how {
        Degradation::None => Ok(bytes.to_vec()),
        Degradation::Night => super::night::encode_jpeg(&super::night::night(&decode()?, seed, id)),
        Degradation::NightExposed => super::night::encode_jpeg(&super::night::night_exposed(&decode()?, seed, id)),
        Degradation::Dark => {
            let out = darken(&decode()?, seed, id);
            let mut png = Vec::new();
            image::codecs::png::PngEncoder::new_with_quality(&mut png, image::codecs::png::CompressionType::Fast, Default::default())
                .write_image(out.as_raw(), out.width(), out.height(), image::ExtendedColorType::Rgb8)
                .map_err(|e| format!("encoding the degraded image: {e}"))?;
            Ok(png)
        }
    }
}

/// Writes degraded copies of every query as `DIR/<n>.png` (`.jpg` for the nights) with a `DIR/queries.jsonl` that
/// points at them (condition relabelled, request and gt unchanged), so that other tools (e.g.
/// `bench/colmap_baseline.py`) see exactly the same images. Returns the number written.
pub fn export(queries: &[super::Query], how: Degradation, seed: u64, dir: &std::path::Path) -> anyhow::Result<usize> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))?;
    let mut lines = String::new();
    for (i, q) in queries.iter().enumerate() {
        let raw = std::fs::read(&q.image_path).map_err(|e| anyhow::anyhow!("line {}: reading {}: {e}", q.line, q.image_path.display()))?;
        let encoded = degrade_bytes(&raw, how, seed, &q.record.id).map_err(|e| anyhow::anyhow!("line {}: {e}", q.line))?;
        let name = format!("{:04}.{}", i + 1, how.extension());
        std::fs::write(dir.join(&name), encoded).map_err(|e| anyhow::anyhow!("writing {}: {e}", dir.join(&name).display()))?;
        let mut rec = q.record.clone();
        rec.image = name;
        rec.condition = how.label(&q.record.condition);
        lines.push_str(&serde_json::to_string(&rec)?);
        lines.push('\n');
    }
    std::fs::write(dir.join("queries.jsonl"), lines)?;
    Ok(queries.len())
}
