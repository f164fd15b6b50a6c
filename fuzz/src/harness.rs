//! What each fuzz target runs, one function per target. Plain functions of the input bytes so
//! that `tests/fuzz_regressions.rs` replays saved inputs (crashes and the corpora) through the
//! same code under `cargo test`. A harness panics only on a real defect: a panic inside the
//! library, a broken invariant (NaN out of validation, header/decoder disagreement), or a
//! server-side error kind (`Internal`) for what is only bad client input.

use std::path::Path;
use std::sync::OnceLock;

use axum::body::Bytes;
use prost::Message as _;

use sensloc::features::{decode_image, decode_image_for, preprocess, ExifInfo, ImageLimits};
use sensloc::geodesy::{EnuFrame, Geodetic};
use sensloc::localizer::camera::query_camera;
use sensloc::map::{bundle, colmap};
use sensloc::sensor::{self, PriorConfig, RequestMetadata, SensorPrior, ValidatedRequest};
use sensloc::server::proto::v1 as pb;
use sensloc::features::check_image;
use sensloc::server::{convert, http, ApiError, ErrorKind, Limits};

/// Pixel limit of the header check: the server default.
pub const CHECK_MAX_PIXELS: u64 = sensloc::features::preprocess::DEFAULT_MAX_PIXELS;
/// Pixel limit of the fuzzed decode. Lower than the server's 50 MP so that one input stays
/// within libFuzzer's `-rss_limit_mb=2048` (the limit logic itself is the same code).
pub const DECODE_MAX_PIXELS: u64 = 4_000_000;
/// Network long side used after decoding (small: the resize is exercised, not timed).
const NET_LONG_SIDE: u32 = 64;

/// Splits a multi-file input on this line (used by the `colmap` and `bundle` targets).
pub const PART_SEPARATOR: &[u8] = b"\n@@sensloc-fuzz-part@@\n";

/// `data` cut at every [`PART_SEPARATOR`]; always exactly `n` parts (missing ones empty).
pub fn split_parts(data: &[u8], n: usize) -> Vec<&[u8]> {
    let mut out = Vec::with_capacity(n);
    let mut rest = data;
    while out.len() + 1 < n {
        match rest.windows(PART_SEPARATOR.len()).position(|w| w == PART_SEPARATOR) {
            Some(i) => {
                out.push(&rest[..i]);
                rest = &rest[i + PART_SEPARATOR.len()..];
            }
            None => break,
        }
    }
    out.push(rest);
    while out.len() < n {
        out.push(&[]);
    }
    out
}

/// The map frame the priors are built in (the demo map's origin, Lund).
fn map_frame() -> EnuFrame {
    EnuFrame::new(Geodetic::new(55.6984, 13.1950, 30.0).expect("constant origin"))
}

fn assert_not_internal(e: &ApiError, what: &str) {
    assert!(e.kind != ErrorKind::Internal, "{what}: bad input gave an internal error: {}", e.message);
}

/// (a) Image bytes: the server's header check, the EXIF reader, the decoder with its limits,
/// the EXIF camera and the network resize.
pub fn image(data: &[u8]) {
    let header = check_image(data, CHECK_MAX_PIXELS);
    if let Err(e) = &header {
        assert_not_internal(&ApiError::from(e.clone()), "check_image");
    }
    let exif = ExifInfo::parse(data);
    assert!((1..=8).contains(&exif.orientation), "orientation {} out of 1..=8", exif.orientation);
    if let Some(s) = exif.sensor_size_mm() {
        let _ = s;
    }
    if let Some((f, _)) = exif.focal_px(640, 480) {
        assert!(f.is_finite() && f > 0.0, "EXIF focal {f}");
    }
    let limits = ImageLimits { max_pixels: DECODE_MAX_PIXELS, min_side: 16 };
    let Ok(img) = decode_image(data, &limits) else { return };
    assert_eq!((img.width, img.height), img.rgb.dimensions());
    assert!(u64::from(img.width) * u64::from(img.height) <= DECODE_MAX_PIXELS);
    if let Ok(h) = &header {
        // The header check bounds memory with its own parse; it must agree with the decoder.
        let stored = if img.exif.swaps_axes() { (img.height, img.width) } else { (img.width, img.height) };
        assert_eq!((h.width, h.height), stored, "check_image header size vs decoded size");
    }
    // The camera from EXIF alone (no `camera` in the request): an error is a 4xx, never a 500.
    if let Err(e) = query_camera(None, &img) {
        assert_not_internal(&ApiError::from(e), "query_camera from EXIF");
    }
    let net = preprocess(&img, NET_LONG_SIDE);
    net.validate().expect("preprocess output invariants");
    // The reduced-scale decode of the same bytes: the same upright size, its pixels 1/r of it.
    if let Ok(small) = decode_image_for(data, &limits, 32, 1.0) {
        let r = small.reduction;
        assert!([1, 2, 4, 8].contains(&r), "reduction {r}");
        assert_eq!((small.width, small.height), (img.width, img.height), "reduced decode's upright size");
        assert_eq!((small.rgb.width() * r, small.rgb.height() * r), (small.width, small.height));
        preprocess(&small, NET_LONG_SIDE).validate().expect("preprocess of a reduced decode");
    }
}

/// Checks the validated request the way the localizer uses it: the prior must be finite.
fn use_validated(req: &ValidatedRequest, image_w: u32, image_h: u32) {
    let prior = SensorPrior::from_request(req, &map_frame(), &PriorConfig::default());
    if let Some(p) = prior.position_enu {
        assert!(p.iter().all(|v| v.is_finite()), "non-finite ENU position {p:?}");
    }
    for v in [prior.radius_m, prior.heading_deg, prior.axis_gate_deg, prior.gravity_gate_deg].into_iter().flatten() {
        assert!(v.is_finite(), "non-finite prior value {v} in {prior:?}");
    }
    if let Some(r) = prior.rotation {
        assert!(r.matrix().iter().all(|v| v.is_finite()), "non-finite rotation prior");
    }
    if let Some(h) = prior.heading_deg {
        assert!((0.0..360.0).contains(&h), "heading {h} not wrapped into [0, 360)");
    }
    if let Some(cam) = &req.camera {
        let _ = sensor::check_camera_size(cam, image_w, image_h);
        // query_camera reads only the upright size; the pixels are irrelevant.
        let img = sensloc::features::UprightImage {
            width: image_w,
            height: image_h,
            rgb: Default::default(),
            reduction: 1,
            exif: ExifInfo::default(),
        };
        if let Err(e) = query_camera(Some(cam), &img) {
            assert_not_internal(&ApiError::from(e), "query_camera with a validated camera");
        }
    }
}

/// Validation as the server runs it, plus the prior built from the result.
fn validate_metadata(meta: &RequestMetadata, image_w: u32, image_h: u32) {
    match sensor::validate(meta) {
        Ok(req) => use_validated(&req, image_w, image_h),
        Err(e) => assert_not_internal(&ApiError::from(e), "validate"),
    }
}

/// (b) Metadata JSON → validated request: the multipart `metadata` part parser, the
/// `application/json` body parser (with `image_base64`), validation and the sensor prior.
pub fn metadata_json(data: &[u8]) {
    let limits = Limits::default();
    match RequestMetadata::from_json_bytes(data, limits.max_metadata_bytes) {
        Ok(meta) => validate_metadata(&meta, 1024, 768),
        Err(e) => assert_not_internal(&ApiError::from(e), "from_json_bytes"),
    }
    if let Ok(meta) = sensor::RequestMetadata::from_json_bytes(data, limits.max_metadata_bytes) {
        let _ = sensor::validate(&meta);
    }
    match convert::json_body(data, limits.max_metadata_bytes) {
        Ok((image, meta)) => {
            let _ = check_image(&image, CHECK_MAX_PIXELS);
            validate_metadata(&meta, 768, 1024);
        }
        Err(e) => assert_not_internal(&e, "json_body"),
    }
}

/// (c) Protobuf `LocalizeRequest` (the gRPC body): prost decode, the conversion to the shared
/// metadata, validation; a decoded message must re-encode and decode to itself.
pub fn proto_request(data: &[u8]) {
    let Ok(req) = pb::LocalizeRequest::decode(data) else { return };
    let again = pb::LocalizeRequest::decode(req.encode_to_vec().as_slice()).expect("re-encoded message decodes");
    // NaN != NaN: compare the encodings instead of the messages.
    assert_eq!(again.encode_to_vec(), req.encode_to_vec(), "proto round trip");
    match convert::proto_request(req) {
        Ok((image, meta)) => {
            let _ = check_image(&image, CHECK_MAX_PIXELS);
            validate_metadata(&meta, 1024, 768);
            // The client-side conversion back must accept what the server accepted.
            if sensor::validate(&meta).is_ok() {
                if let Err(e) = convert::metadata_to_proto(image, &meta) {
                    panic!("metadata_to_proto refused valid metadata: {}", e.message);
                }
            }
        }
        Err(e) => assert_not_internal(&e, "proto_request"),
    }
}

/// The content type the multipart seeds use (the bench client's boundary).
pub const MULTIPART_CONTENT_TYPE: &str = "multipart/form-data; boundary=sensloc-bench-boundary-7c1f";

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| tokio::runtime::Builder::new_current_thread().build().expect("tokio runtime"))
}

/// (d) A multipart body → image + metadata (`http::parse_multipart`, what the localize routes
/// call), then the server's cheap checks. A first byte of `!` means the input's first line is
/// the Content-Type header (to fuzz boundary parsing); otherwise the seeds' header is used.
pub fn multipart(data: &[u8]) {
    let (ctype, body) = match data.strip_prefix(b"!") {
        Some(rest) => {
            let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
            let Ok(ct) = std::str::from_utf8(&rest[..end]) else { return };
            (ct.to_string(), &rest[(end + 1).min(rest.len())..])
        }
        None => (MULTIPART_CONTENT_TYPE.to_string(), data),
    };
    let limits = Limits::default();
    let parsed = runtime().block_on(http::parse_multipart(&ctype, Bytes::copy_from_slice(body), limits.max_body_bytes, limits.max_metadata_bytes));
    match parsed {
        Ok((image, meta)) => {
            let _ = check_image(&image, CHECK_MAX_PIXELS);
            validate_metadata(&meta, 1024, 768);
        }
        Err(e) => assert_not_internal(&e, "parse_multipart"),
    }
}

/// (e) COLMAP model files. The first byte picks the reader (mod 8): 0–2 cameras/images/points3D
/// `.bin`, 3–5 the same `.txt`, 6/7 a whole `.bin`/`.txt` model (the rest split into the three
/// files at [`PART_SEPARATOR`]) with the cross-checks.
pub fn colmap(data: &[u8]) {
    let Some((&sel, rest)) = data.split_first() else { return };
    let p = Path::new("fuzz");
    match sel % 8 {
        0 => drop(colmap::parse_cameras_bin(p, rest)),
        1 => drop(colmap::parse_images_bin(p, rest)),
        2 => drop(colmap::parse_points3d_bin(p, rest)),
        3 => drop(colmap::parse_cameras_txt(p, rest)),
        4 => drop(colmap::parse_images_txt(p, rest)),
        5 => drop(colmap::parse_points3d_txt(p, rest)),
        bin_or_txt => {
            let parts = split_parts(rest, 3);
            let rec = if bin_or_txt == 6 {
                (colmap::parse_cameras_bin(p, parts[0]), colmap::parse_images_bin(p, parts[1]), colmap::parse_points3d_bin(p, parts[2]))
            } else {
                (colmap::parse_cameras_txt(p, parts[0]), colmap::parse_images_txt(p, parts[1]), colmap::parse_points3d_txt(p, parts[2]))
            };
            if let (Ok(cameras), Ok(images), Ok(points)) = rec {
                let rec = colmap::Reconstruction { cameras, images, points };
                if rec.validate().is_ok() {
                    let _ = rec.num_observations();
                }
            }
        }
    }
}

/// (f) A map bundle in memory: manifest.json, images.json, images/points/global.safetensors and
/// optionally keypoints.safetensors (in that order, split at [`PART_SEPARATOR`]), through every check of `Map::load`. The first
/// byte's low bit turns on the checksum verification (off by default so the fuzzer gets past
/// it; mutated files almost never keep their sha256).
pub fn bundle(data: &[u8]) {
    let Some((&flags, rest)) = data.split_first() else { return };
    let parts = split_parts(rest, 6);
    let opts = bundle::LoadOptions { verify_checksums: flags & 1 == 1 };
    let _ = bundle::parse_manifest(Path::new("manifest.json"), parts[0]);
    let keypoints = parts.get(5).copied().filter(|k| !k.is_empty());
    let _ = bundle::check_bundle_bytes(parts[0], parts[1], parts[2], parts[3], parts[4], keypoints, &opts);
}
