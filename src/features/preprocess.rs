//! Image decoding and network preprocessing, shared by map building and queries.
//!
//! EXIF orientation is applied at decode time: the `UprightImage`, every keypoint and every
//! intrinsic refer to the rotated (upright) image. A camera model given by the caller is
//! therefore interpreted in the upright frame (e.g. a portrait phone photo stored landscape with
//! orientation 6 has width < height after decoding, and fx/cx refer to that portrait image).
use std::io::Cursor;

use image::metadata::Orientation;
use image::{DynamicImage, ImageReader, RgbImage};

use super::error::{FeatureError, ImageError};
use super::image_check::{check_image, ImageHeader};
use super::exif::ExifInfo;

pub const DEFAULT_LONG_SIDE: u32 = 640;
pub const DEFAULT_MAX_PIXELS: u64 = 50_000_000;
/// The network's stride: network sizes are multiples of this.
pub const NET_MULTIPLE: u32 = 32;

/// Decode limits, checked on the header before any pixel is decoded.
#[derive(Clone, Copy, Debug)]
pub struct ImageLimits {
    pub max_pixels: u64,
    /// Both sides must be at least this (smaller images carry no usable features).
    pub min_side: u32,
}

impl Default for ImageLimits {
    fn default() -> Self {
        ImageLimits { max_pixels: DEFAULT_MAX_PIXELS, min_side: 16 }
    }
}

/// Decoded, EXIF-oriented (upright) RGB8 image.
#[derive(Clone, Debug)]
pub struct UprightImage {
    /// The upright image's size in its own pixels, the frame of every intrinsic and keypoint.
    pub width: u32,
    pub height: u32,
    /// Its pixels: `width × height`, or `width / reduction × height / reduction` when the JPEG
    /// was decoded at reduced scale (pixel (i, j) then covers the original pixels
    /// [r·i, r·(i + 1)) × [r·j, r·(j + 1)), so scaling by r maps it back exactly).
    pub rgb: RgbImage,
    /// 1, or the DCT scale denominator (2, 4, 8) of a reduced decode.
    pub reduction: u32,
    pub exif: ExifInfo,
}

impl UprightImage {
    /// Wraps pixels that are already upright (no EXIF).
    pub fn from_rgb(rgb: RgbImage) -> Self {
        UprightImage { width: rgb.width(), height: rgb.height(), rgb, reduction: 1, exif: ExifInfo::default() }
    }
}

/// Decodes a JPEG or PNG: [`check_image`] (format, size limits, a complete container) → decode → RGB8 (16-bit, grayscale and
/// alpha are converted) → EXIF orientation. A garbage orientation value is ignored with a warning.
pub fn decode_image(bytes: &[u8], limits: &ImageLimits) -> Result<UprightImage, ImageError> {
    let header = checked_header(bytes, limits)?;
    decode_full(bytes, &header)
}

/// [`decode_image`] for a network input of `long_side`. A JPEG over twice the network size is
/// decoded at 1/2, 1/4 or 1/8 scale inside its inverse DCT (from each 8 × 8 block's lowest
/// frequencies, so the decode is also the first, low-pass, step of the resize), which skips
/// most of the IDCT, colour conversion and resize work of a phone-size frame. The factor is the
/// largest that divides both sides (so that the mapping back is exact) and keeps the long side
/// at least `headroom` × the network's (0: always in full). Anything else, or a JPEG the scaled
/// decoder cannot read, is decoded in full.
pub fn decode_image_for(bytes: &[u8], limits: &ImageLimits, long_side: u32, headroom: f64) -> Result<UprightImage, ImageError> {
    let header = checked_header(bytes, limits)?;
    let ImageHeader { format, width, height } = header;
    let (nw, nh) = net_size(width, height, long_side);
    let min_long = if headroom > 0.0 { (headroom.max(1.0) * nw.max(nh) as f64).ceil() as u32 } else { u32::MAX };
    let r = dct_reduction(width, height, min_long);
    let small = (format == image::ImageFormat::Jpeg && r > 1).then(|| decode_jpeg_reduced(bytes, width, height, r)).flatten();
    match small {
        Some(small) => Ok(upright(DynamicImage::ImageRgb8(small), ExifInfo::parse(bytes), r)),
        None => decode_full(bytes, &header),
    }
}

/// [`check_image`], and both sides at least the minimum.
fn checked_header(bytes: &[u8], limits: &ImageLimits) -> Result<ImageHeader, ImageError> {
    let header = check_image(bytes, limits.max_pixels)?;
    if header.width < limits.min_side || header.height < limits.min_side {
        return Err(ImageError::TooSmall { width: header.width, height: header.height, min_side: limits.min_side });
    }
    Ok(header)
}

/// Every pixel of a checked image, within the memory its header allows.
fn decode_full(bytes: &[u8], &ImageHeader { format, width, height }: &ImageHeader) -> Result<UprightImage, ImageError> {
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut lim = image::Limits::default();
    lim.max_image_width = Some(width);
    lim.max_image_height = Some(height);
    // 16-bit RGBA is the largest decoded form (8 bytes/px), plus the RGB8 copy.
    lim.max_alloc = Some((width as u64 * height as u64).saturating_mul(8 + 3).saturating_add(1 << 20));
    reader.limits(lim);
    let decoded = reader.decode().map_err(|e| ImageError::Decode(e.to_string()))?;
    let img = match decoded {
        DynamicImage::ImageRgb8(rgb) => DynamicImage::ImageRgb8(rgb),
        other => DynamicImage::ImageRgb8(other.to_rgb8()),
    };
    Ok(upright(img, ExifInfo::parse(bytes), 1))
}

/// The decoded pixels turned by the EXIF orientation; the upright size is theirs × `reduction`.
fn upright(mut img: DynamicImage, exif: ExifInfo, reduction: u32) -> UprightImage {
    if let Some(o) = u8::try_from(exif.orientation).ok().and_then(Orientation::from_exif) {
        img.apply_orientation(o);
    }
    let rgb = img.into_rgb8();
    UprightImage { width: rgb.width() * reduction, height: rgb.height() * reduction, rgb, reduction, exif }
}

/// The largest DCT scale denominator r ∈ {8, 4, 2} that divides both sides and keeps the long
/// side at least `min_long`; 1 when none does.
pub fn dct_reduction(width: u32, height: u32, min_long: u32) -> u32 {
    [8, 4, 2].into_iter().find(|&r| width % r == 0 && height % r == 0 && width.max(height) / r >= min_long).unwrap_or(1)
}

/// The JPEG at 1/r scale as RGB8, or None when the scaled decoder refuses it or gives another
/// size (the caller then decodes in full).
fn decode_jpeg_reduced(bytes: &[u8], width: u32, height: u32, r: u32) -> Option<RgbImage> {
    let (w, h) = (width / r, height / r);
    // A second decoder on client bytes: a panic in it falls back to the full decode.
    let (px, format) = std::panic::catch_unwind(|| {
        let mut dec = jpeg_decoder::Decoder::new(Cursor::new(bytes));
        dec.set_max_decoding_buffer_size((w as usize * h as usize * 4).saturating_add(1 << 20));
        let out = dec.scale(u16::try_from(w).ok()?, u16::try_from(h).ok()?).ok()?;
        if (out.0 as u32, out.1 as u32) != (w, h) {
            return None;
        }
        let px = dec.decode().ok()?;
        Some((px, dec.info()?.pixel_format))
    })
    .ok()??;
    match format {
        jpeg_decoder::PixelFormat::RGB24 => RgbImage::from_raw(w, h, px),
        jpeg_decoder::PixelFormat::L8 => image::GrayImage::from_raw(w, h, px).map(|g| DynamicImage::ImageLuma8(g).to_rgb8()),
        _ => None,
    }
}

/// Network input: RGB in [0, 1], CHW.
#[derive(Clone, Debug)]
pub struct NetInput {
    pub width: u32,
    pub height: u32,
    /// [3, height, width].
    pub chw: Vec<f32>,
    /// orig px = net px * scale.
    pub scale_x: f64,
    pub scale_y: f64,
    pub orig_width: u32,
    pub orig_height: u32,
}

impl NetInput {
    /// Checks the invariants the network relies on.
    pub fn validate(&self) -> Result<(), FeatureError> {
        let bad = |m: String| Err(FeatureError::BadInput(m));
        if self.width == 0 || self.height == 0 || !self.width.is_multiple_of(NET_MULTIPLE) || !self.height.is_multiple_of(NET_MULTIPLE) {
            return bad(format!("network size {}x{} must be non-zero multiples of {NET_MULTIPLE}", self.width, self.height));
        }
        let n = 3 * self.width as usize * self.height as usize;
        if self.chw.len() != n {
            return bad(format!("chw has {} values, expected 3*{}*{} = {n}", self.chw.len(), self.width, self.height));
        }
        if !(self.scale_x.is_finite() && self.scale_x > 0.0 && self.scale_y.is_finite() && self.scale_y > 0.0) {
            return bad(format!("scale ({}, {}) must be finite and positive", self.scale_x, self.scale_y));
        }
        // Branch-free within a chunk so that it vectorises (a million values per frame).
        if self.chw.chunks(4096).any(|c| c.iter().fold(false, |bad, v| bad | !v.is_finite())) {
            return bad("chw contains NaN or infinite values".into());
        }
        Ok(())
    }
}

/// Network size for an image: long side = `long_side` (rounded to a multiple of 32, at least
/// 32), the other side scaled by the same factor and rounded to a multiple of 32.
pub fn net_size(width: u32, height: u32, long_side: u32) -> (u32, u32) {
    let round32 = |x: f64| ((x / NET_MULTIPLE as f64).round() as u32).max(1) * NET_MULTIPLE;
    let long = round32(long_side as f64);
    let s = long as f64 / width.max(height).max(1) as f64;
    (round32(width as f64 * s), round32(height as f64 * s))
}

/// Resizes (bilinear with area support when shrinking) and converts to CHW floats; records the
/// per-axis scale so outputs map back to original pixels exactly (x_orig = x_net * scale_x).
pub fn preprocess(img: &UprightImage, long_side: u32) -> NetInput {
    let (w, h) = net_size(img.width, img.height, long_side);
    resize_to_net(img, w, h)
}

/// Like [`preprocess`] but to an explicit network size (e.g. 640x640 for the benchmark, which
/// changes the aspect ratio; the per-axis scales still map outputs back exactly).
pub fn preprocess_exact(img: &UprightImage, width: u32, height: u32) -> Result<NetInput, FeatureError> {
    if width == 0 || height == 0 || !width.is_multiple_of(NET_MULTIPLE) || !height.is_multiple_of(NET_MULTIPLE) {
        return Err(FeatureError::BadInput(format!("network size {width}x{height} must be non-zero multiples of {NET_MULTIPLE}")));
    }
    Ok(resize_to_net(img, width, height))
}

fn resize_to_net(img: &UprightImage, w: u32, h: u32) -> NetInput {
    let chw = resize_rgb8_to_chw(&img.rgb, w as usize, h as usize);
    NetInput {
        width: w,
        height: h,
        chw,
        scale_x: img.width as f64 / w as f64,
        scale_y: img.height as f64 / h as f64,
        orig_width: img.width,
        orig_height: img.height,
    }
}

/// Antialiased bilinear resize of RGB8 (the support widens with the shrink factor: the filter of
/// `image`'s `FilterType::Triangle`, within one level) by `fast_image_resize`'s SIMD
/// convolution, then the three planes in [0, 1]. Its instructions follow the matcher's SIMD cap.
fn resize_rgb8_to_chw(src: &RgbImage, w: usize, h: usize) -> Vec<f32> {
    use fast_image_resize as fr;
    let (sw, sh) = (src.width(), src.height());
    let plane = w * h;
    let mut chw = vec![0f32; 3 * plane];
    if sw == 0 || sh == 0 || w == 0 || h == 0 {
        // Only reachable through `UprightImage::from_rgb` of an empty image (decode refuses it).
        tracing::warn!("preprocess: empty source image; network input is all zero");
        return chw;
    }
    let resized;
    let raw: &[u8] = if (sw as usize, sh as usize) == (w, h) {
        src.as_raw()
    } else {
        let from = fr::images::ImageRef::new(sw, sh, src.as_raw(), fr::PixelType::U8x3);
        let mut to = fr::images::Image::new(w as u32, h as u32, fr::PixelType::U8x3);
        let mut resizer = fr::Resizer::new();
        #[cfg(target_arch = "x86_64")]
        {
            let isa = crate::matching::simd::isa();
            let ext = if crate::matching::simd::cap() == crate::matching::simd::Cap::Native {
                fr::CpuExtensions::default()
            } else if isa.avx2_fma {
                fr::CpuExtensions::Avx2
            } else {
                fr::CpuExtensions::None
            };
            // SAFETY: the extension is one the CPU has (the default is detected; AVX2 only when
            // `isa` reports it; None is plain Rust).
            unsafe { resizer.set_cpu_extensions(ext) };
        }
        let opts = fr::ResizeOptions::new().resize_alg(fr::ResizeAlg::Convolution(fr::FilterType::Bilinear));
        match from.map_err(|e| e.to_string()).and_then(|from| resizer.resize(&from, &mut to, &opts).map_err(|e| e.to_string())) {
            Ok(()) => {}
            Err(e) => {
                // The sizes are checked above, so this is not reachable from input.
                tracing::error!("preprocess: resize failed ({e}); network input is all zero");
                return chw;
            }
        }
        resized = to.into_vec();
        &resized
    };
    for (i, p) in raw.chunks_exact(3).enumerate().take(plane) {
        chw[i] = p[0] as f32 / 255.0;
        chw[plane + i] = p[1] as f32 / 255.0;
        chw[2 * plane + i] = p[2] as f32 / 255.0;
    }
    chw
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_finite_value_anywhere_is_refused() {
        let (w, h) = (64u32, 32u32);
        let ok = NetInput { width: w, height: h, chw: vec![0.5; 3 * 64 * 32], scale_x: 1.0, scale_y: 1.0, orig_width: w, orig_height: h };
        assert!(ok.validate().is_ok());
        for at in [0, 4095, 4096, 3 * 64 * 32 - 1] {
            for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let mut bad = ok.clone();
                bad.chw[at] = v;
                let e = bad.validate().expect_err("a non-finite input must be refused").to_string();
                assert!(e.contains("NaN or infinite"), "{e}");
            }
        }
    }

    #[test]
    fn net_sizes_round_to_32() {
        assert_eq!(net_size(1024, 768, 640), (640, 480));
        assert_eq!(net_size(768, 1024, 640), (480, 640));
        assert_eq!(net_size(1024, 768, 1024), (1024, 768));
        assert_eq!(net_size(3264, 2448, 640), (640, 480));
        assert_eq!(net_size(1000, 10, 640), (640, 32));
        assert_eq!(net_size(100, 100, 650), (640, 640));
    }

    #[test]
    fn resize_matches_image_crate_triangle() {
        // A deterministic textured image, shrunk 1.6x (like 1024 -> 640) and enlarged.
        let src = RgbImage::from_fn(103, 77, |x, y| image::Rgb([(x * 7 + y * 3) as u8, ((x * y) % 251) as u8, (x ^ y) as u8 * 2]));
        for (w, h) in [(64, 48), (160, 128), (103, 77)] {
            let ours = resize_rgb8_to_chw(&src, w, h);
            let theirs = image::imageops::resize(&src, w as u32, h as u32, image::imageops::FilterType::Triangle);
            let plane = w * h;
            let mut worst = 0f32;
            for (i, p) in theirs.pixels().enumerate() {
                for c in 0..3 {
                    worst = worst.max((ours[c * plane + i] - p[c] as f32 / 255.0).abs());
                }
            }
            // `image` rounds to u8 (0.5/255); allow float-order slack on top.
            assert!(worst <= 1.01 / 255.0, "{w}x{h}: max diff {} levels", worst * 255.0);
        }
    }

    #[test]
    fn dct_reduction_keeps_the_network_size_and_divides_both_sides() {
        assert_eq!(dct_reduction(3264, 2448, 800), 4); // 816 × 612; 1/8 would be 408
        assert_eq!(dct_reduction(4032, 3024, 800), 4);
        assert_eq!(dct_reduction(1920, 1440, 800), 2);
        assert_eq!(dct_reduction(4032, 3024, 480), 8);
        assert_eq!(dct_reduction(1024, 768, 800), 1); // under twice the network size
        assert_eq!(dct_reduction(2049, 1537, 800), 1); // 1/2 would not map back exactly
        assert_eq!(dct_reduction(2050, 1538, 800), 2);
    }

    fn jpeg(img: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95).encode_image(img).unwrap();
        out
    }

    #[test]
    fn reduced_decode_only_for_large_jpegs() {
        let big = RgbImage::from_fn(2048, 1536, |x, y| image::Rgb([(x / 7) as u8, (y / 5) as u8, ((x + y) / 9) as u8]));
        let d = decode_image_for(&jpeg(&big), &ImageLimits::default(), 800, 1.0).unwrap();
        assert_eq!((d.width, d.height, d.reduction, d.rgb.width(), d.rgb.height()), (2048, 1536, 2, 1024, 768));
        let odd = image::imageops::crop_imm(&big, 0, 0, 2047, 1535).to_image();
        let d = decode_image_for(&jpeg(&odd), &ImageLimits::default(), 800, 1.0).unwrap();
        assert_eq!((d.width, d.height, d.reduction, d.rgb.width()), (2047, 1535, 1, 2047));
        let mut png = Vec::new();
        image::DynamicImage::ImageRgb8(big).write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert_eq!(decode_image_for(&png, &ImageLimits::default(), 800, 1.0).unwrap().reduction, 1);
        // Errors are the full decoder's.
        assert!(decode_image_for(&[0xFF, 0xD8, 0xFF], &ImageLimits::default(), 800, 1.0).is_err());
    }

    #[test]
    fn empty_upright_image_does_not_panic() {
        let x = preprocess(&UprightImage::from_rgb(RgbImage::new(0, 0)), 640);
        assert_eq!(x.chw.len(), 3 * x.width as usize * x.height as usize);
    }
}
