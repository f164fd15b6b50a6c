//! `--degrade night`: a hard night simulation, much harder than `dark`. In linear light, in
//! order (parameters are the constants below; every random choice is drawn from a PCG stream
//! seeded with the seed and the query id, so a seed gives the same image every time):
//!
//! 1. **Light pools.** The scene's albedo is re-lit by a dim ambient term plus 2–3 street lights:
//!    coloured pools (sodium orange, LED white, mercury green-blue) at random places in the lower
//!    two thirds of the frame, each falling off as 1 / (1 + (d / r)²)² with r 10–22 % of the
//!    diagonal, 3–6× daylight at the centre, over an ambient of 3 %. Day shadows and shading
//!    stay in the albedo. The day sky (bright pixels of the upper half, blue above red) emits
//!    nothing at night: it keeps `SKY` of its light.
//! 2. **Lit windows.** 4–8 rectangles in the upper half, off the sky, glow warm at 4–12× white:
//!    they clip.
//! 3. **Under-exposure** at the sensor: 2^−6.5 (6.5 stops), then **motion blur**: a line
//!    kernel of 0.6–1.2 % of the long side at a random angle (hand shake in a long exposure).
//! 4. **Sensor noise** in electrons: white at full exposure is `FULL_WELL_E` electrons, so the
//!    under-exposed white is ≈ 230 e⁻; Poisson shot noise (Gaussian approximation) plus
//!    `READ_NOISE_E` read noise, per channel.
//! 5. **ISO gain** of 2^4 (the phone brightens what it could not expose), sRGB, clipped to 8 bits:
//!    the image ends ≈ 2.5 stops darker than day, with the noise amplified.
//! 6. **JPEG** at quality 70.

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};

pub const EXPOSURE_STOPS: f32 = 6.5;
pub const GAIN_STOPS: f32 = 4.0;
pub const AMBIENT: f32 = 0.03;
pub const FULL_WELL_E: f32 = 20_000.0;
pub const READ_NOISE_E: f32 = 4.0;
pub const JPEG_QUALITY: u8 = 70;
/// What the day sky keeps.
pub const SKY: f32 = 0.05;
/// Street-light colours (linear RGB, relative): sodium, white LED, mercury.
pub const LIGHT_COLOURS: [[f32; 3]; 3] = [[1.0, 0.55, 0.18], [0.95, 0.95, 1.0], [0.55, 0.9, 0.8]];
pub const WINDOW_RGB: [f32; 3] = [1.0, 0.75, 0.4];

/// One street light: position (px), radius (px), colour × intensity.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Pool {
    x: f32,
    y: f32,
    r: f32,
    rgb: [f32; 3],
}

/// The random choices for one image.
#[derive(Debug, Clone, PartialEq)]
struct Scene {
    pools: Vec<Pool>,
    /// x0, y0, x1, y1 (px) and brightness × white.
    windows: Vec<([u32; 4], f32)>,
    blur_len: f32,
    blur_angle: f32,
}

fn draw_scene(rng: &mut impl Rng, w: u32, h: u32, is_sky: impl Fn(u32, u32) -> bool) -> Scene {
    let (wf, hf) = (w as f32, h as f32);
    let diag = (wf * wf + hf * hf).sqrt();
    let n_pools = rng.random_range(2..=3);
    let first = rng.random_range(0..LIGHT_COLOURS.len());
    let pools = (0..n_pools)
        .map(|i| {
            let c = LIGHT_COLOURS[(first + i) % LIGHT_COLOURS.len()];
            let k = rng.random_range(3.0..6.0f32);
            Pool { x: rng.random_range(0.0..wf), y: rng.random_range(hf / 3.0..hf), r: diag * rng.random_range(0.10..0.22), rgb: c.map(|v| v * k) }
        })
        .collect();
    let n_windows = rng.random_range(4..=8);
    let windows = (0..4 * n_windows)
        .map(|_| {
            let ww = (wf * rng.random_range(0.02..0.06)).max(2.0);
            let wh = ww * rng.random_range(0.8..1.6);
            let x0 = rng.random_range(0.0..(wf - ww).max(1.0));
            let y0 = rng.random_range(0.0..(hf / 2.0 - wh).max(1.0));
            ([x0 as u32, y0 as u32, ((x0 + ww) as u32).min(w), ((y0 + wh) as u32).min(h)], rng.random_range(4.0..12.0))
        })
        .filter(|([x0, y0, x1, y1], _)| !is_sky((x0 + x1) / 2, (y0 + y1) / 2))
        .take(n_windows)
        .collect();
    let long = wf.max(hf);
    Scene { pools, windows, blur_len: long * rng.random_range(0.006..0.012), blur_angle: rng.random_range(0.0..std::f32::consts::PI) }
}

/// Applies the night model; deterministic for (`seed`, `id`).
pub fn night(img: &RgbImage, seed: u64, id: &str) -> RgbImage {
    relit(img, seed, id, GAIN_STOPS)
}

/// `--degrade night-exposed`: the same night (the same light pools, windows, blur and noise
/// for a seed) with the gain raised by all the stops the scene lost, as a phone's
/// auto-exposure does: the frame is about as bright as by day, with every electron's noise
/// amplified 2^6.5 times and the pools clipped.
pub fn night_exposed(img: &RgbImage, seed: u64, id: &str) -> RgbImage {
    relit(img, seed, id, EXPOSURE_STOPS)
}

fn relit(img: &RgbImage, seed: u64, id: &str, gain_stops: f32) -> RgbImage {
    let (w, h) = img.dimensions();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ super::degrade::fnv1a(id) ^ 0x6e69_6768_74);
    let is_sky = |x: u32, y: u32| {
        let p = img.get_pixel(x.min(w - 1), y.min(h - 1));
        y < h / 2 && p[2] > p[0].saturating_add(10) && p[2] > 120
    };
    let scene = draw_scene(&mut rng, w, h, is_sky);
    let lin: Vec<f32> = (0..256).map(|v| super::degrade::to_linear(v as f32 / 255.0)).collect();
    let exposure = (-EXPOSURE_STOPS).exp2();
    // 1–3: re-lit albedo, windows, exposure (linear, relative to full-exposure white).
    let mut buf = vec![0f32; (w * h * 3) as usize];
    for (x, y, p) in img.enumerate_pixels() {
        let (xf, yf) = (x as f32 + 0.5, y as f32 + 0.5);
        let mut e = [AMBIENT; 3];
        for pool in &scene.pools {
            let d2 = ((xf - pool.x).powi(2) + (yf - pool.y).powi(2)) / (pool.r * pool.r);
            let g = 1.0 / ((1.0 + d2) * (1.0 + d2));
            for c in 0..3 {
                e[c] += pool.rgb[c] * g;
            }
        }
        let sky = if is_sky(x, y) { SKY } else { 1.0 };
        let i = ((y * w + x) * 3) as usize;
        for c in 0..3 {
            buf[i + c] = lin[p[c] as usize] * e[c] * exposure * sky;
        }
    }
    for &([x0, y0, x1, y1], k) in &scene.windows {
        for y in y0..y1 {
            for x in x0..x1 {
                let i = ((y * w + x) * 3) as usize;
                for c in 0..3 {
                    buf[i + c] = WINDOW_RGB[c] * k * exposure;
                }
            }
        }
    }
    let buf = motion_blur(&buf, w as usize, h as usize, scene.blur_len, scene.blur_angle);
    // 4–5: electrons, shot + read noise, gain, sRGB.
    let gain = gain_stops.exp2();
    let mut out = RgbImage::new(w, h);
    for (k, px) in out.pixels_mut().enumerate() {
        let mut v = [0u8; 3];
        for c in 0..3 {
            let electrons = buf[k * 3 + c].max(0.0) * FULL_WELL_E;
            let sigma = (electrons + READ_NOISE_E * READ_NOISE_E).sqrt();
            let noisy = (electrons + sigma * super::degrade::gaussian(&mut rng)).max(0.0) / FULL_WELL_E * gain;
            v[c] = (super::degrade::to_srgb(noisy.min(1.0)) * 255.0).round() as u8;
        }
        *px = Rgb(v);
    }
    out
}

/// Line-kernel blur of `len` px at `angle` (radians), sampled bilinearly along the line.
fn motion_blur(src: &[f32], w: usize, h: usize, len: f32, angle: f32) -> Vec<f32> {
    let taps = (len.ceil() as usize).max(1) | 1;
    let (dx, dy) = (angle.cos(), angle.sin());
    let offsets: Vec<(f32, f32)> = (0..taps).map(|t| {
        let s = (t as f32 - (taps - 1) as f32 / 2.0) * len / taps as f32;
        (s * dx, s * dy)
    }).collect();
    let at = |x: isize, y: isize, c: usize| src[((y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize) * 3 + c];
    let mut out = vec![0f32; src.len()];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut acc = 0.0;
                for &(ox, oy) in &offsets {
                    let (fx, fy) = (x as f32 + ox, y as f32 + oy);
                    let (x0, y0) = (fx.floor(), fy.floor());
                    let (ax, ay) = (fx - x0, fy - y0);
                    let (xi, yi) = (x0 as isize, y0 as isize);
                    acc += (1.0 - ay) * ((1.0 - ax) * at(xi, yi, c) + ax * at(xi + 1, yi, c)) + ay * ((1.0 - ax) * at(xi, yi + 1, c) + ax * at(xi + 1, yi + 1, c));
                }
                out[(y * w + x) * 3 + c] = acc / taps as f32;
            }
        }
    }
    out
}

/// JPEG bytes at [`JPEG_QUALITY`].
pub fn encode_jpeg(img: &RgbImage) -> Result<Vec<u8>, String> {
    let mut jpg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, JPEG_QUALITY)
        .encode_image(img)
        .map_err(|e| format!("encoding the night image: {e}"))?;
    Ok(jpg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene_image() -> RgbImage {
        RgbImage::from_fn(96, 64, |x, y| Rgb([(x * 2) as u8, (y * 3) as u8, ((x + y) % 256) as u8]))
    }

    #[test]
    fn deterministic_for_a_seed_and_different_across_seeds() {
        let img = scene_image();
        let a = night(&img, 7, "q1");
        assert_eq!(a, night(&img, 7, "q1"), "same seed and id, same image");
        assert_ne!(a, night(&img, 8, "q1"), "another seed");
        assert_ne!(a, night(&img, 7, "q2"), "another query");
        assert_eq!(encode_jpeg(&a).unwrap(), encode_jpeg(&night(&img, 7, "q1")).unwrap(), "JPEG bytes too");
    }

    #[test]
    fn darker_than_the_day_image_with_clipped_windows() {
        let img = RgbImage::from_pixel(200, 150, Rgb([128, 128, 128]));
        let n = night(&img, 1, "q");
        let mean = |im: &RgbImage| im.pixels().map(|p| p.0.iter().map(|&v| v as f64).sum::<f64>() / 3.0).sum::<f64>() / (im.width() * im.height()) as f64;
        assert!(mean(&n) < 0.5 * mean(&img), "night mean {} vs day {}", mean(&n), mean(&img));
        assert!(n.pixels().any(|p| p[0] == 255), "a lit window clips");
    }

    #[test]
    fn the_exposed_night_is_the_same_night_brighter() {
        let img = RgbImage::from_pixel(200, 150, Rgb([128, 128, 128]));
        let mean = |im: &RgbImage| im.pixels().map(|p| p.0.iter().map(|&v| v as f64).sum::<f64>() / 3.0).sum::<f64>() / (im.width() * im.height()) as f64;
        let (n, e) = (night(&img, 3, "q"), night_exposed(&img, 3, "q"));
        assert_eq!(e, night_exposed(&img, 3, "q"), "deterministic for a seed");
        // 2.5 stops more gain: brighter everywhere the night image did not clip.
        assert!(mean(&e) > 1.5 * mean(&n), "exposed {} vs night {}", mean(&e), mean(&n));
        assert!(n.pixels().zip(e.pixels()).all(|(a, b)| b.0.iter().zip(&a.0).all(|(y, x)| y >= x)), "never darker, pixel by pixel");
    }
}
