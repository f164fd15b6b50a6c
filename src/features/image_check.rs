//! Cheap checks on the image bytes before any pixel is decoded: the format, the pixel count
//! from the header (a 30000×30000 PNG header must not allocate 3.6 GB), and the container's
//! structure, so that a truncated file is refused instead of being decoded leniently into a
//! half-grey frame and a confident wrong pose.

use image::ImageFormat;

use super::error::ImageError;

/// What every accepted image must be (for error messages).
pub const ALLOWED_IMAGES: &str = "a complete JPEG or PNG file";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageHeader {
    pub format: ImageFormat,
    pub width: u32,
    pub height: u32,
}

/// The format, the size from the header, the pixel limit, and a complete container; no pixel
/// is decoded.
pub fn check_image(bytes: &[u8], max_pixels: u64) -> Result<ImageHeader, ImageError> {
    if bytes.is_empty() {
        return Err(ImageError::Empty);
    }
    let format = match image::guess_format(bytes) {
        Ok(f @ (ImageFormat::Jpeg | ImageFormat::Png)) => f,
        Ok(other) => return Err(ImageError::UnsupportedFormat(format!("{other:?}"))),
        Err(_) => return Err(ImageError::UnknownFormat),
    };
    // Our own header parse: the decoders' header readers want more than the header (png reads
    // up to the first IDAT), and a header-only bomb must still get the pixel-limit answer.
    let (dims, structure) = match format {
        ImageFormat::Jpeg => jpeg_structure(bytes),
        _ => png_structure(bytes),
    };
    let Some((width, height)) = dims else {
        return Err(ImageError::Malformed(structure.err().unwrap_or_else(|| format!("no {format:?} size header"))));
    };
    if width == 0 || height == 0 {
        return Err(ImageError::NoPixels { width, height });
    }
    let pixels = u64::from(width) * u64::from(height);
    if pixels > max_pixels {
        return Err(ImageError::TooManyPixels { width, height, pixels, max_pixels });
    }
    structure.map_err(ImageError::Malformed)?;
    Ok(ImageHeader { format, width, height })
}

/// Walks the JPEG marker segments and every scan's entropy-coded data up to EOI. Segment
/// lengths let it skip APPn payloads, which may hold an EXIF thumbnail with its own EOI.
/// Returns the frame size from the first SOFn segment, and whether the file is complete.
fn jpeg_structure(b: &[u8]) -> (Option<(u32, u32)>, Result<(), String>) {
    let mut dims = None;
    let r = jpeg_walk(b, &mut dims);
    (dims, r)
}

fn jpeg_walk(b: &[u8], dims: &mut Option<(u32, u32)>) -> Result<(), String> {
    let truncated = |what: &str| format!("truncated JPEG ({what}; no end-of-image marker)");
    let mut i = 2; // after SOI, which guess_format checked
    loop {
        // Markers may be preceded by fill bytes 0xFF.
        while i < b.len() && b[i] == 0xFF && i + 1 < b.len() && b[i + 1] == 0xFF {
            i += 1;
        }
        if i + 1 >= b.len() {
            return Err(truncated("ends between segments"));
        }
        if b[i] != 0xFF {
            return Err(format!("corrupt JPEG: expected a marker at byte {i}"));
        }
        let marker = b[i + 1];
        i += 2;
        match marker {
            0xD9 => return Ok(()),                     // EOI
            0x01 | 0xD0..=0xD7 => continue,            // TEM, RSTn: no length
            _ => {}
        }
        if i + 2 > b.len() {
            return Err(truncated("ends inside a segment header"));
        }
        let len = usize::from(u16::from_be_bytes([b[i], b[i + 1]]));
        if len < 2 {
            return Err(format!("corrupt JPEG: segment length {len} at byte {i}"));
        }
        if i + len > b.len() {
            return Err(truncated("ends inside a segment"));
        }
        // SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC): precision, height, width.
        if matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC) && dims.is_none() && len >= 7 {
            let h = u16::from_be_bytes([b[i + 3], b[i + 4]]);
            let w = u16::from_be_bytes([b[i + 5], b[i + 6]]);
            *dims = Some((u32::from(w), u32::from(h)));
        }
        i += len;
        if marker == 0xDA {
            // SOS: entropy-coded data follows until a marker that is not a stuffed 0xFF00 or RSTn.
            loop {
                match b[i..].iter().position(|&x| x == 0xFF) {
                    None => return Err(truncated("ends inside the scan data")),
                    Some(p) => {
                        i += p;
                        if i + 1 >= b.len() {
                            return Err(truncated("ends inside the scan data"));
                        }
                        match b[i + 1] {
                            0x00 | 0xD0..=0xD7 | 0xFF => i += 1,
                            _ => break,
                        }
                    }
                }
            }
        }
    }
}

/// The IHDR size (the first chunk, by the spec), and a walk of the chunks up to IEND.
fn png_structure(b: &[u8]) -> (Option<(u32, u32)>, Result<(), String>) {
    let be = |o: usize| u32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    let dims = (b.len() >= 24 && &b[12..16] == b"IHDR").then(|| (be(16), be(20)));
    (dims, png_walk(b))
}

fn png_walk(b: &[u8]) -> Result<(), String> {
    let mut i = 8; // after the signature
    loop {
        if i + 8 > b.len() {
            return Err("truncated PNG (no IEND chunk)".into());
        }
        let len = u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as usize;
        let kind = &b[i + 4..i + 8];
        let end = i.saturating_add(12).saturating_add(len);
        if end > b.len() {
            return Err(format!("truncated PNG (chunk {} ends past the file)", String::from_utf8_lossy(kind)));
        }
        if kind == b"IEND" {
            return Ok(());
        }
        i = end;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::io::Cursor;

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 3) as u8, 128]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = image::GrayImage::from_fn(w, h, |x, _| image::Luma([x as u8]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, ImageFormat::Png).unwrap();
        out.into_inner()
    }

    /// A PNG signature and IHDR claiming `w`×`h`, without pixel data.
    pub fn png_header(w: u32, h: u32) -> Vec<u8> {
        let mut v = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = b"IHDR".to_vec();
        ihdr.extend(w.to_be_bytes());
        ihdr.extend(h.to_be_bytes());
        ihdr.extend([8, 2, 0, 0, 0]);
        v.extend(13u32.to_be_bytes());
        v.extend(&ihdr);
        v.extend(crc32(&ihdr).to_be_bytes());
        v
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in data {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }

    #[test]
    fn good_images_pass() {
        let h = check_image(&jpeg(64, 48), 50_000_000).unwrap();
        assert_eq!((h.format, h.width, h.height), (ImageFormat::Jpeg, 64, 48));
        let h = check_image(&png(10, 20), 50_000_000).unwrap();
        assert_eq!((h.width, h.height), (10, 20));
    }

    #[test]
    fn empty_and_foreign_bytes() {
        assert!(matches!(check_image(b"", 1), Err(ImageError::Empty)));
        let e = check_image(b"hello, I am not an image", 1).unwrap_err();
        assert!(e.to_string().contains("not a JPEG or PNG"), "{e}");
        let e = check_image(b"GIF89a\x01\x00\x01\x00\x00\x00\x00", 100).unwrap_err();
        assert!(e.to_string().contains("Gif"), "{e}");
    }

    #[test]
    fn truncated_files_are_refused() {
        let j = jpeg(64, 48);
        for cut in [j.len() - 2, j.len() / 2, 200] {
            let e = check_image(&j[..cut], 50_000_000).unwrap_err().to_string();
            assert!(e.contains("truncated") || e.contains("header"), "cut {cut}: {e}");
        }
        let p = png(64, 48);
        let e = check_image(&p[..p.len() - 5], 50_000_000).unwrap_err().to_string();
        assert!(e.contains("truncated PNG"), "{e}");
    }

    #[test]
    fn thumbnail_eoi_does_not_end_the_file() {
        let j = jpeg(64, 48);
        // An APP1 segment holding a thumbnail's end-of-image marker, right after SOI.
        let mut with_app1 = j[..2].to_vec();
        with_app1.extend_from_slice(&[0xFF, 0xE1, 0, 6, 0xFF, 0xD9, 0, 0]);
        with_app1.extend_from_slice(&j[2..]);
        assert!(check_image(&with_app1, 50_000_000).is_ok());
        let cut = &with_app1[..with_app1.len() - 40];
        assert!(check_image(cut, 50_000_000).unwrap_err().to_string().contains("truncated"));
    }

    #[test]
    fn huge_header_is_refused_before_decoding() {
        let e = check_image(&png_header(30_000, 30_000), 50_000_000).unwrap_err();
        assert!(matches!(e, ImageError::TooManyPixels { pixels: 900_000_000, .. }));
        assert!(e.to_string().contains("30000x30000 = 900.0 MP"), "{e}");
    }
}
