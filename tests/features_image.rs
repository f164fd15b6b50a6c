//! Decoding, EXIF and bad input on real images (lund, berlin).
use std::io::Cursor;
use std::path::PathBuf;

use image::{ImageFormat, RgbImage};
use sensloc::features::{
    decode_image, decode_image_for, preprocess, FocalSource, ImageError, ImageLimits, RuntimeConfig, UprightImage, XFeat,
};

fn data(p: &str) -> Vec<u8> {
    std::fs::read(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data").join(p)).expect("data/ file")
}

fn png(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png).unwrap();
    out
}

/// The JPEG with its APP1 (EXIF) segments replaced by one holding only `Orientation = value`.
fn with_orientation(jpeg: &[u8], value: u16) -> Vec<u8> {
    let mut tiff = b"Exif\0\0MM\0\x2a\0\0\0\x08\0\x01".to_vec();
    tiff.extend_from_slice(&[0x01, 0x12, 0x00, 0x03, 0, 0, 0, 1]);
    tiff.extend_from_slice(&value.to_be_bytes());
    tiff.extend_from_slice(&[0, 0, 0, 0, 0, 0]);
    let mut out = vec![0xFF, 0xD8, 0xFF, 0xE1];
    out.extend_from_slice(&((tiff.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(&tiff);
    let mut i = 2;
    while i + 4 <= jpeg.len() && jpeg[i] == 0xFF && jpeg[i + 1] != 0xDA {
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        if jpeg[i + 1] != 0xE1 {
            out.extend_from_slice(&jpeg[i..i + 2 + len]);
        }
        i += 2 + len;
    }
    out.extend_from_slice(&jpeg[i..]);
    out
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

/// A PNG with a valid header claiming `w` x `h` and a tiny garbage IDAT (a decompression bomb
/// shape: the header promises far more pixels than the file carries).
fn png_header_only(w: u32, h: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = b"IHDR".to_vec();
    chunk.extend_from_slice(&w.to_be_bytes());
    chunk.extend_from_slice(&h.to_be_bytes());
    chunk.extend_from_slice(&[8, 2, 0, 0, 0]);
    out.extend_from_slice(&13u32.to_be_bytes());
    out.extend_from_slice(&chunk);
    out.extend_from_slice(&crc32(&chunk).to_be_bytes());
    for (name, body) in [(&b"IDAT"[..], &[0x78u8, 0x9c, 1, 2, 3][..]), (b"IEND", &[])] {
        let mut chunk = name.to_vec();
        chunk.extend_from_slice(body);
        out.extend_from_slice(&(body.len() as u32).to_be_bytes());
        out.extend_from_slice(&chunk);
        out.extend_from_slice(&crc32(&chunk).to_be_bytes());
    }
    out
}

#[test]
fn bad_inputs_get_typed_errors() {
    let lim = ImageLimits::default();
    let jpeg = data("lund/images/01.jpg");
    assert!(matches!(decode_image(&jpeg[..jpeg.len() / 2], &lim), Err(ImageError::Malformed(m)) if m.contains("truncated JPEG")));
    assert!(matches!(decode_image(b"definitely not an image", &lim), Err(ImageError::UnknownFormat)));
    assert!(matches!(decode_image(b"", &lim), Err(ImageError::Empty)));
    let one = png(&image::DynamicImage::ImageRgb8(RgbImage::new(1, 1)));
    let e = decode_image(&one, &lim).unwrap_err();
    assert!(matches!(e, ImageError::TooSmall { width: 1, height: 1, .. }), "{e}");
    assert!(e.to_string().contains("at least 16"));
    assert!(decode_image(&png_header_only(0, 0), &lim).is_err());
    let t = std::time::Instant::now();
    let e = decode_image(&png_header_only(30000, 30000), &lim).unwrap_err();
    assert!(matches!(e, ImageError::TooManyPixels { pixels: 900_000_000, .. }), "{e}");
    assert!(t.elapsed().as_millis() < 100, "rejected from the header, before any decode");
    // The limit is configurable.
    let e = decode_image(&jpeg, &ImageLimits { max_pixels: 1000, ..lim }).unwrap_err();
    assert!(matches!(e, ImageError::TooManyPixels { width: 1024, height: 768, .. }));
    // A corrupt PNG body (valid header, no data) is an error, not a panic.
    assert!(decode_image(&png_header_only(64, 64), &lim).is_err());
    let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;";
    assert!(matches!(decode_image(gif, &lim), Err(ImageError::UnsupportedFormat(_))));
}

#[test]
fn sixteen_bit_and_grayscale_png_are_converted() {
    let lim = ImageLimits::default();
    let base = decode_image(&data("lund/images/02.jpg"), &lim).unwrap();
    let dy = image::DynamicImage::ImageRgb8(base.rgb.clone());
    let d16 = decode_image(&png(&image::DynamicImage::ImageRgb16(dy.to_rgb16())), &lim).unwrap();
    assert_eq!((d16.width, d16.height), (1024, 768));
    assert_eq!(d16.rgb, base.rgb, "16-bit PNG converts back to the same 8-bit pixels");
    let gray = decode_image(&png(&image::DynamicImage::ImageLuma8(dy.to_luma8())), &lim).unwrap();
    assert!(gray.rgb.pixels().all(|p| p[0] == p[1] && p[1] == p[2]));
    let g16 = decode_image(&png(&image::DynamicImage::ImageLuma16(dy.to_luma16())), &lim).unwrap();
    assert_eq!(g16.rgb, gray.rgb);
}

#[test]
fn garbage_orientation_is_ignored_with_a_warning() {
    let jpeg = with_orientation(&data("lund/images/03.jpg"), 42);
    let img = decode_image(&jpeg, &ImageLimits::default()).unwrap();
    assert_eq!((img.width, img.height), (1024, 768));
    assert_eq!(img.exif.orientation, 1);
    assert_eq!(img.exif.orientation_tag, Some(42));
    assert!(img.exif.warnings.iter().any(|w| w.contains("orientation")));
}

#[test]
fn exif_gps_and_focal_fields() {
    let lund = decode_image(&data("lund/images/01.jpg"), &ImageLimits::default()).unwrap();
    let g = lund.exif.gps.clone().expect("lund has GPS");
    assert!((g.latitude_deg - 55.698166666666665).abs() < 1e-6 && (g.longitude_deg - 13.195388888888889).abs() < 1e-6, "{g:?}");
    assert!((g.altitude_m.unwrap() - 37.0).abs() < 1e-6);
    assert!((lund.exif.focal_length_mm.unwrap() - 4.3).abs() < 1e-6);
    let (f, src) = lund.exif.focal_px(lund.width, lund.height).unwrap();
    assert_eq!(src, FocalSource::Equivalent35mm);
    assert!((f - 35.0 / 36.0 * 1024.0).abs() < 1e-6);
    let berlin = decode_image(&data("berlin/images/01.jpg"), &ImageLimits::default()).unwrap();
    let g = berlin.exif.gps.clone().expect("berlin has GPS");
    assert!((g.latitude_deg - 52.519).abs() < 0.01 && (g.longitude_deg - 13.401).abs() < 0.01, "{g:?}");
    assert!((g.dop.unwrap() - 5.0).abs() < 1e-9);
    assert_eq!((berlin.exif.exif_width, berlin.exif.exif_height), (Some(3264), Some(2448)));
    let (f, _) = berlin.exif.focal_px(berlin.width, berlin.height).unwrap();
    assert!((f - 35.0 / 36.0 * 3264.0).abs() < 1e-6, "{f}");
}

#[test]
fn exif_rotated_image_gives_upright_features() {
    let jpeg = data("lund/images/05.jpg");
    let stored = decode_image(&jpeg, &ImageLimits::default()).unwrap();
    let mut net = XFeat::load(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/xfeat/xfeat_dynamic.onnx"), &RuntimeConfig::default()).unwrap();
    let unrotated = net.run(&[&preprocess(&stored, 640)]).unwrap().remove(0);
    // Orientation 6 = "rotate 90° clockwise to display"; 8 = counter-clockwise.
    for (tag, rotated) in [(6u16, image::imageops::rotate90(&stored.rgb)), (8, image::imageops::rotate270(&stored.rgb))] {
        let tagged = decode_image(&with_orientation(&jpeg, tag), &ImageLimits::default()).unwrap();
        assert_eq!((tagged.width, tagged.height), (768, 1024));
        // The physically rotated pixels, through a lossless PNG.
        let physical = decode_image(&png(&image::DynamicImage::ImageRgb8(rotated)), &ImageLimits::default()).unwrap();
        let run = |img: &UprightImage, net: &mut XFeat| {
            let x = preprocess(img, 640);
            assert_eq!((x.width, x.height), (480, 640));
            net.run(&[&x]).unwrap().remove(0)
        };
        let (a, b) = (run(&tagged, &mut net), run(&physical, &mut net));
        assert_eq!((a.cells_w, a.cells_h), (60, 80));
        let d = a.descriptors.iter().zip(&b.descriptors).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
        assert!(d < 1e-4, "orientation {tag}: upright features differ from the rotated pixels' by {d}");
        // And they are not the stored (landscape) image's features.
        assert_ne!((unrotated.cells_w, unrotated.cells_h), (a.cells_w, a.cells_h));
    }
}

/// Sub-pixel shift of `b` against `a` (network pixels, x and y), one Lucas–Kanade step over
/// the luma of two CHW inputs of one size.
fn shift(a: &[f32], b: &[f32], w: usize, h: usize) -> (f64, f64) {
    let luma = |c: &[f32], i: usize| (0.299 * c[i] + 0.587 * c[w * h + i] + 0.114 * c[2 * w * h + i]) as f64;
    let (mut gxx, mut gxy, mut gyy, mut bx, mut by) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let ix = 0.5 * (luma(a, i + 1) - luma(a, i - 1));
            let iy = 0.5 * (luma(a, i + w) - luma(a, i - w));
            let it = luma(b, i) - luma(a, i);
            gxx += ix * ix;
            gxy += ix * iy;
            gyy += iy * iy;
            bx += ix * it;
            by += iy * it;
        }
    }
    let det = gxx * gyy - gxy * gxy;
    (-(gyy * bx - gxy * by) / det, -(gxx * by - gxy * bx) / det)
}

#[test]
fn a_phone_photo_decoded_at_reduced_scale_gives_the_same_network_input() {
    // A real 3264 × 2448 phone photo, for an 800-pixel network input: decoded at 1/4 scale.
    let jpeg = data("berlin/images/01.jpg");
    let full = decode_image(&jpeg, &ImageLimits::default()).unwrap();
    let small = decode_image_for(&jpeg, &ImageLimits::default(), 800, 1.0).unwrap();
    assert_eq!((small.width, small.height, small.reduction), (3264, 2448, 4));
    assert_eq!(small.rgb.dimensions(), (816, 612));
    let (a, b) = (preprocess(&full, 800), preprocess(&small, 800));
    assert_eq!((a.width, a.height, a.scale_x, a.scale_y), (b.width, b.height, b.scale_x, b.scale_y));
    // Registered to a twentieth of a network pixel (a quarter-pixel slip of the reduced image
    // would be 0.3), and the same pixels up to the filters' difference.
    let (dx, dy) = shift(&a.chw, &b.chw, a.width as usize, a.height as usize);
    eprintln!("shift ({dx:.4}, {dy:.4})");
    assert!(dx.abs() < 0.05 && dy.abs() < 0.05, "reduced decode shifted by ({dx:.3}, {dy:.3}) network px");
    let mad = a.chw.iter().zip(&b.chw).map(|(p, q)| (p - q).abs() as f64).sum::<f64>() / a.chw.len() as f64;
    assert!(mad < 3.0 / 255.0, "mean absolute difference {:.2} levels", mad * 255.0);
    // EXIF orientation applies to the reduced pixels, and the upright size stays the photo's.
    let tagged = decode_image_for(&with_orientation(&jpeg, 6), &ImageLimits::default(), 800, 1.0).unwrap();
    assert_eq!((tagged.width, tagged.height, tagged.reduction, tagged.rgb.width()), (2448, 3264, 4, 612));
    // Not twice the network size: decoded in full.
    assert_eq!(decode_image_for(&jpeg, &ImageLimits::default(), 2000, 1.0).unwrap().reduction, 1);
}
