//! The table-driven bad-input suite: hostile or broken requests against the
//! real server on loopback over the demo map, over HTTP multipart, HTTP JSON and gRPC (unary,
//! raw protobuf bytes, streams). Every case must get a 4xx (or the matching gRPC code), an error
//! message naming what was wrong, and the server must answer the next good request.

use std::time::Instant;

use base64::Engine as _;
use prost::bytes::BufMut as _;
use sensloc::client::{json_body, multipart_parts, Client, MULTIPART_BOUNDARY};
use sensloc::server::proto::v1 as pb;
use sensloc::server::{self, convert, RunningServer};
use tonic::Code;

mod common;
use common::{maps_dir, queries, start_with};

async fn start() -> RunningServer {
    start_with(common::server_config(maps_dir())).await
}

// ---------- inputs ----------

fn mp_type() -> String {
    format!("multipart/form-data; boundary={MULTIPART_BOUNDARY}")
}

/// A multipart body with the given parts in order (names may repeat).
fn parts(list: &[(&str, &[u8])]) -> Vec<u8> {
    let b = MULTIPART_BOUNDARY;
    let mut body = Vec::new();
    for (name, data) in list {
        body.extend_from_slice(format!("--{b}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes());
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{b}--\r\n").as_bytes());
    body
}

fn good_meta() -> serde_json::Value {
    queries()[0].request_json.clone()
}

/// The good metadata with top-level fields replaced (`null` removes one).
fn meta_with(patch: serde_json::Value) -> Vec<u8> {
    let mut m = good_meta();
    for (k, v) in patch.as_object().unwrap() {
        if v.is_null() {
            m.as_object_mut().unwrap().remove(k);
        } else {
            m[k] = v.clone();
        }
    }
    serde_json::to_vec(&m).unwrap()
}

/// The good metadata with one field of a nested object replaced.
fn meta_nested(obj: &str, field: &str, v: serde_json::Value) -> Vec<u8> {
    let mut m = good_meta();
    m[obj][field] = v;
    serde_json::to_vec(&m).unwrap()
}

fn image() -> &'static [u8] {
    &queries()[0].image
}

fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::GrayImage::from_fn(w, h, |x, y| image::Luma([((x * 7 + y * 3) % 256) as u8]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A PNG signature and an IHDR claiming `w`×`h`, without pixel data.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    let mut v = b"\x89PNG\r\n\x1a\n".to_vec();
    v.extend(13u32.to_be_bytes());
    v.extend(b"IHDR");
    v.extend(w.to_be_bytes());
    v.extend(h.to_be_bytes());
    v.extend([8, 2, 0, 0, 0]);
    v.extend([0, 0, 0, 0]);
    v
}

/// SOI + a baseline SOF0 frame header claiming `w`×`h` + EOI: no tables, no scan.
fn jpeg_header(w: u16, h: u16) -> Vec<u8> {
    let mut v = vec![0xFF, 0xD8, 0xFF, 0xC0, 0x00, 0x11, 8];
    v.extend(h.to_be_bytes());
    v.extend(w.to_be_bytes());
    v.extend([3, 1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1]);
    v.extend([0xFF, 0xD9]);
    v
}

fn good_proto() -> pb::LocalizeRequest {
    let q = &queries()[0];
    convert::metadata_to_proto(q.image.clone(), &q.request).unwrap()
}

fn proto(f: impl FnOnce(&mut pb::LocalizeRequest)) -> pb::LocalizeRequest {
    let mut r = good_proto();
    f(&mut r);
    r
}

// ---------- the cases ----------

enum Req {
    Http { path: &'static str, ctype: Option<String>, body: Vec<u8>, headers: Vec<(&'static str, &'static str)> },
    Grpc { req: pb::LocalizeRequest, timeout: Option<&'static str> },
    /// Bytes sent as the `Localize` request message, unparsed.
    GrpcRaw(Vec<u8>),
    /// A stream whose last frame is expected to fail (the earlier ones to succeed).
    GrpcStream(Vec<pb::LocalizeRequest>),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Want {
    Http(u16),
    Grpc(Code),
}

struct Case {
    name: &'static str,
    req: Req,
    want: Want,
    /// A phrase the error message must contain.
    needle: &'static str,
}

fn mp(body: Vec<u8>) -> Req {
    Req::Http { path: "/v1/localize", ctype: Some(mp_type()), body, headers: vec![] }
}

fn mp_meta(meta: Vec<u8>) -> Req {
    mp(multipart_parts(Some(image()), Some(&meta)))
}

fn mp_image(img: &[u8], meta: Option<Vec<u8>>) -> Req {
    mp(multipart_parts(Some(img), meta.as_deref()))
}

fn json(body: Vec<u8>) -> Req {
    Req::Http { path: "/v1/localize", ctype: Some("application/json".into()), body, headers: vec![] }
}

fn grpc(req: pb::LocalizeRequest) -> Req {
    Req::Grpc { req, timeout: None }
}

fn case(name: &'static str, req: Req, want: Want, needle: &'static str) -> Case {
    Case { name, req, want, needle }
}

fn cases() -> Vec<Case> {
    use serde_json::json as j;
    use Want::{Grpc as G, Http as H};
    let img = image();
    let half = img[..img.len() / 2].to_vec();
    let no_camera = || Some(meta_with(j!({"camera": null})));
    let camera = |model: &str, w: i64, h: i64, params: serde_json::Value| {
        meta_with(j!({"camera": {"model": model, "width": w, "height": h, "params": params}}))
    };
    let over_body = vec![0u8; 21 * 1024 * 1024];
    let good_json: serde_json::Value = serde_json::from_slice(&json_body(img, &good_meta())).unwrap();
    let json_with = |patch: serde_json::Value| {
        let mut v = good_json.clone();
        for (k, x) in patch.as_object().unwrap() {
            v[k] = x.clone();
        }
        serde_json::to_vec(&v).unwrap()
    };
    let b64 = base64::engine::general_purpose::STANDARD.encode(b"GIF89a not really");
    vec![
        // --- images (multipart) ---
        case("truncated JPEG", mp_image(&half, Some(meta_with(j!({}))))  , H(422), "truncated JPEG"),
        case("JPEG without its last 2 bytes", mp_image(&img[..img.len() - 2], None), H(422), "truncated JPEG"),
        case("non-image bytes", mp_image(b"GET / HTTP/1.1 definitely not a picture", None), H(422), "not a JPEG or PNG"),
        case("empty image", mp_image(b"", None), H(422), "empty"),
        case("GIF image", mp_image(b"GIF89a\x01\x00\x01\x00\x00\x00\x00", None), H(422), "Gif"),
        case("0x0 PNG", mp_image(&png_header(0, 0), no_camera()), H(422), "0x0 has no pixels"),
        case("1x1 PNG", mp_image(&png(1, 1), no_camera()), H(422), "1x1"),
        case("15x40 PNG", mp_image(&png(15, 40), Some(camera("SIMPLE_PINHOLE", 15, 40, j!([20.0, 7.5, 20.0])))), H(422), "15x40; both sides must be at least 16 pixels"),
        case("PNG without camera or EXIF", mp_image(&png(64, 48), no_camera()), H(422), "EXIF"),
        case("30000x30000 PNG header", mp_image(&png_header(30_000, 30_000), None), H(413), "900.0 MP"),
        case("30000x30000 JPEG header", mp_image(&jpeg_header(30_000, 30_000), None), H(413), "900.0 MP"),
        case("camera size is not the image size", mp_meta(camera("SIMPLE_RADIAL", 1000, 1000, j!([740.0, 500.0, 500.0, 0.0]))), H(422), "camera is 1000x1000 but the image is 1024x768"),
        // --- multipart framing ---
        case("no image part", mp(multipart_parts(None, Some(&meta_with(j!({}))))), H(400), "no `image` part"),
        case("no parts at all", mp(parts(&[])), H(400), "no `image` part"),
        case("image part twice", mp(parts(&[("image", img), ("image", img)])), H(400), "sent twice"),
        case("metadata part twice", mp(parts(&[("metadata", b"{}"), ("metadata", b"{}"), ("image", img)])), H(400), "sent twice"),
        case("unknown part", mp(parts(&[("image", img), ("photo", img)])), H(400), "unknown multipart part \"photo\""),
        case("multipart without a boundary", Req::Http { path: "/v1/localize", ctype: Some("multipart/form-data".into()), body: parts(&[("image", img)]), headers: vec![] }, H(400), "boundary"),
        case("multipart body not matching its boundary", Req::Http { path: "/v1/localize", ctype: Some("multipart/form-data; boundary=other".into()), body: parts(&[("image", img)]), headers: vec![] }, H(400), "image"),
        case("wrong content type", Req::Http { path: "/v1/localize", ctype: Some("text/plain".into()), body: b"hello".to_vec(), headers: vec![] }, H(415), "Content-Type"),
        case("no content type", Req::Http { path: "/v1/localize", ctype: None, body: img.to_vec(), headers: vec![] }, H(415), "Content-Type"),
        case("body over the 20 MiB limit", mp(multipart_parts(Some(&over_body), None)), H(413), "at most 20971520 bytes"),
        // --- metadata (multipart) ---
        case("metadata not JSON", mp_meta(b"{\"gps\": [".to_vec()), H(400), "not valid JSON"),
        case("metadata a JSON array", mp_meta(b"[\"lund\"]".to_vec()), H(400), "a JSON object"),
        case("metadata over 64 KiB", mp_meta(meta_with(j!({"condition": "x".repeat(70 * 1024)}))), H(413), "metadata"),
        case("unknown top-level field", mp_meta(meta_with(j!({"lat": 55.7}))), H(400), "`lat`: unknown field"),
        case("unknown nested field", mp_meta(meta_nested("gps", "lat", j!(55.7))), H(400), "gps"),
        case("latitude of the wrong type", mp_meta(meta_nested("gps", "latitude", j!("north"))), H(400), "gps.latitude"),
        case("latitude 91", mp_meta(meta_nested("gps", "latitude", j!(91.0))), H(422), "[-90, 90]"),
        case("longitude -180.5", mp_meta(meta_nested("gps", "longitude", j!(-180.5))), H(422), "gps.longitude"),
        case("NaN latitude as a string", mp_meta(meta_nested("gps", "latitude", j!("NaN"))), H(400), "NaN"),
        case("Infinity longitude as a string", mp_meta(meta_nested("gps", "longitude", j!("Infinity"))), H(400), "NaN and infinities"),
        case("latitude 1e999 (overflows f64)", mp_meta(br#"{"gps": {"latitude": 1e999, "longitude": 13.2}}"#.to_vec()), H(400), "metadata"),
        case("negative horizontal accuracy", mp_meta(meta_nested("gps", "horizontal_accuracy_m", j!(-5.0))), H(422), "horizontal_accuracy_m"),
        case("zero vertical accuracy", mp_meta(meta_nested("gps", "vertical_accuracy_m", j!(0.0))), H(422), "vertical_accuracy_m"),
        case("heading 720", mp_meta(meta_with(j!({"heading": {"degrees": 720.0}}))), H(422), "heading"),
        case("negative heading accuracy", mp_meta(meta_with(j!({"heading": {"degrees": 10.0, "accuracy_deg": -1.0}}))), H(422), "heading.accuracy_deg"),
        case("zero gravity", mp_meta(meta_with(j!({"gravity": {"x": 0.0, "y": 0.0, "z": 0.0}}))), H(422), "no direction"),
        case("gravity without z", mp_meta(meta_with(j!({"gravity": {"x": 0.0, "y": 1.0}}))), H(400), "gravity"),
        case("negative gravity accuracy", mp_meta(meta_with(j!({"gravity": {"x": 0.0, "y": 1.0, "z": 0.0, "accuracy_deg": -2.0}}))), H(422), "gravity.accuracy_deg"),
        case("unknown camera model", mp_meta(camera("FISHEYE", 1024, 768, j!([700.0, 512.0, 384.0]))), H(422), "camera.model"),
        case("wrong parameter count", mp_meta(camera("SIMPLE_RADIAL", 1024, 768, j!([700.0, 512.0, 384.0]))), H(422), "camera.params"),
        case("negative focal length", mp_meta(camera("SIMPLE_PINHOLE", 1024, 768, j!([-700.0, 512.0, 384.0]))), H(422), "focal length -700 is not positive"),
        case("huge camera width", mp_meta(camera("SIMPLE_PINHOLE", 1_000_000_000, 768, j!([700.0, 512.0, 384.0]))), H(422), "camera.width"),
        case("zero camera height", mp_meta(camera("SIMPLE_PINHOLE", 1024, 0, j!([700.0, 512.0, 384.0]))), H(422), "camera.height"),
        case("capture time not RFC 3339", mp_meta(meta_with(j!({"capture_time": "yesterday at noon"}))), H(422), "capture_time"),
        case("capture time month 13", mp_meta(meta_with(j!({"capture_time": "2026-13-01T10:00:00Z"}))), H(422), "RFC 3339"),
        case("capture time a number", mp_meta(meta_with(j!({"capture_time": 1765620000}))), H(400), "capture_time"),
        case("empty map id", mp_meta(meta_with(j!({"map": ""}))), H(422), "empty map id"),
        case("unknown map in metadata", mp_meta(meta_with(j!({"map": "atlantis"}))), H(404), "atlantis"),
        case("unknown matcher", mp_meta(meta_with(j!({"matcher": "superglue"}))), H(422), "allowed: direct, lighterglue, auto"),
        case("matcher a number", mp_meta(meta_with(j!({"matcher": 3}))), H(400), "matcher"),
        case("query long side 100", mp_meta(meta_with(j!({"query_long_side": 100}))), H(422), "query_long_side"),
        case("query long side 5000", mp_meta(meta_with(j!({"query_long_side": 5000}))), H(422), "[320, 1600] pixels"),
        // --- routes and headers ---
        case("unknown map on the map-addressed route", Req::Http { path: "/v1/maps/atlantis/localize", ctype: Some(mp_type()), body: multipart_parts(Some(img), Some(&meta_with(j!({"map": null})))), headers: vec![] }, H(404), "atlantis"),
        case("metadata map differs from the route's", Req::Http { path: "/v1/maps/lund/localize", ctype: Some(mp_type()), body: multipart_parts(Some(img), Some(&meta_with(j!({"map": "atlantis"})))), headers: vec![] }, H(422), "route"),
        case("x-request-timeout-ms not a number", Req::Http { path: "/v1/localize", ctype: Some(mp_type()), body: multipart_parts(Some(img), None), headers: vec![("x-request-timeout-ms", "soon")] }, H(400), "x-request-timeout-ms"),
        case("x-request-timeout-ms negative", Req::Http { path: "/v1/localize", ctype: Some(mp_type()), body: multipart_parts(Some(img), None), headers: vec![("x-request-timeout-ms", "-5")] }, H(400), "x-request-timeout-ms"),
        case("grpc-timeout garbage on HTTP", Req::Http { path: "/v1/localize", ctype: Some(mp_type()), body: multipart_parts(Some(img), None), headers: vec![("grpc-timeout", "5x")] }, H(400), "grpc-timeout"),
        case("unknown route", Req::Http { path: "/v1/localise", ctype: Some(mp_type()), body: multipart_parts(Some(img), None), headers: vec![] }, H(404), "no route POST /v1/localise"),
        // --- HTTP JSON ---
        case("JSON body not JSON", json(b"{\"image_base64\": \"AAAA\", \"gps\": {".to_vec()), H(400), "not valid JSON"),
        case("JSON body not an object", json(b"[1, 2, 3]".to_vec()), H(400), "not a JSON object"),
        case("JSON without image_base64", json(meta_with(j!({}))), H(400), "image_base64"),
        case("JSON image_base64 not base64", json(json_with(j!({"image_base64": "!!! not base64 !!!"}))), H(400), "not base64"),
        case("JSON image_base64 a number", json(json_with(j!({"image_base64": 42}))), H(400), "not a string"),
        case("JSON image_base64 a GIF", json(json_with(j!({"image_base64": b64}))), H(422), "Gif images are not supported"),
        case("JSON latitude out of range", json(json_with(j!({"gps": {"latitude": -90.5, "longitude": 13.2}}))), H(422), "gps.latitude"),
        case("JSON unknown field", json(json_with(j!({"imagebase64": "AAAA"}))), H(400), "unknown field"),
        case("JSON body over the limit", json(json_body(&over_body, &good_meta())), H(413), "body"),
        // --- gRPC ---
        case("gRPC empty image", grpc(proto(|r| r.image = Default::default())), G(Code::InvalidArgument), "empty"),
        case("gRPC truncated JPEG", grpc(proto(|r| r.image = half.clone().into())), G(Code::InvalidArgument), "truncated JPEG"),
        case("gRPC non-image bytes", grpc(proto(|r| r.image = b"\x00\x01garbage".to_vec().into())), G(Code::InvalidArgument), "not a JPEG or PNG"),
        case("gRPC 30000x30000 header", grpc(proto(|r| r.image = png_header(30_000, 30_000).into())), G(Code::InvalidArgument), "900.0 MP"),
        case("gRPC camera model 99", grpc(proto(|r| r.camera.as_mut().unwrap().model = 99)), G(Code::InvalidArgument), "unknown enum value 99"),
        case("gRPC camera model unspecified", grpc(proto(|r| r.camera.as_mut().unwrap().model = 0)), G(Code::InvalidArgument), "CAMERA_MODEL_UNSPECIFIED"),
        case("gRPC negative camera width", grpc(proto(|r| r.camera.as_mut().unwrap().width = -1024)), G(Code::InvalidArgument), "camera.width"),
        case("gRPC no camera params", grpc(proto(|r| r.camera.as_mut().unwrap().params.clear())), G(Code::InvalidArgument), "camera.params"),
        case("gRPC NaN latitude", grpc(proto(|r| r.gps.as_mut().unwrap().latitude = f64::NAN)), G(Code::InvalidArgument), "not a finite number"),
        case("gRPC infinite longitude", grpc(proto(|r| r.gps.as_mut().unwrap().longitude = f64::INFINITY)), G(Code::InvalidArgument), "gps.longitude"),
        case("gRPC NaN accuracy", grpc(proto(|r| r.gps.as_mut().unwrap().horizontal_accuracy_m = Some(f64::NAN))), G(Code::InvalidArgument), "horizontal_accuracy_m"),
        case("gRPC NaN heading", grpc(proto(|r| r.heading = Some(pb::Heading { degrees: f64::NAN, accuracy_deg: None }))), G(Code::InvalidArgument), "heading"),
        case("gRPC NaN gravity", grpc(proto(|r| r.gravity.as_mut().unwrap().y = f64::NAN)), G(Code::InvalidArgument), "gravity"),
        case("gRPC zero gravity", grpc(proto(|r| r.gravity = Some(pb::Gravity { x: 0.0, y: 0.0, z: 0.0, accuracy_deg: None }))), G(Code::InvalidArgument), "no direction"),
        case("gRPC bad capture time", grpc(proto(|r| r.capture_time = Some("13/12/2026".into()))), G(Code::InvalidArgument), "capture_time"),
        case("gRPC unknown map", grpc(proto(|r| r.map = Some("atlantis".into()))), G(Code::NotFound), "atlantis"),
        case("gRPC unknown matcher", grpc(proto(|r| r.matcher = Some("LightGlue".into()))), G(Code::InvalidArgument), "allowed: direct, lighterglue, auto"),
        case("gRPC query long side 4000", grpc(proto(|r| r.query_long_side = Some(4000))), G(Code::InvalidArgument), "query_long_side"),
        case("gRPC grpc-timeout garbage", Req::Grpc { req: good_proto(), timeout: Some("abc") }, G(Code::InvalidArgument), "grpc-timeout"),
        case("gRPC grpc-timeout of 9 digits", Req::Grpc { req: good_proto(), timeout: Some("123456789m") }, G(Code::InvalidArgument), "grpc-timeout"),
        case("gRPC message over the limit", grpc(proto(|r| r.image = over_body.clone().into())), G(Code::OutOfRange), "too large"),
        case("gRPC bytes that are not protobuf", Req::GrpcRaw(vec![0xFF; 64]), G(Code::InvalidArgument), "malformed protobuf message"),
        case("gRPC truncated protobuf", Req::GrpcRaw({ use prost::Message as _; let b = good_proto().encode_to_vec(); b[..b.len() / 3].to_vec() }), G(Code::InvalidArgument), "malformed protobuf message"),
        case("gRPC stream: camera changed on frame 1", Req::GrpcStream(vec![good_proto(), proto(|r| r.camera.as_mut().unwrap().params[0] += 10.0)]), G(Code::InvalidArgument), "differs from the stream's"),
        case("gRPC stream: NaN latitude on frame 0", Req::GrpcStream(vec![proto(|r| r.gps.as_mut().unwrap().latitude = f64::NAN)]), G(Code::InvalidArgument), "not a finite number"),
    ]
}

// ---------- sending ----------

/// A gRPC client over plain hyper: no client-side deadline or header checks, so the server
/// sees exactly what the case sends.
fn raw_grpc(addr: std::net::SocketAddr) -> tonic::client::Grpc<hyper_util::client::legacy::Client<hyper_util::client::legacy::connect::HttpConnector, tonic::body::Body>> {
    let http = hyper_util::client::legacy::Client::builder(hyper_util::rt::TokioExecutor::new())
        .http2_only(true)
        .build_http::<tonic::body::Body>();
    let uri: http::Uri = format!("http://{addr}").parse().unwrap();
    tonic::client::Grpc::with_origin(http, uri).max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20)
}

/// Sends request bytes as they are.
#[derive(Default, Clone)]
struct RawCodec;

struct RawEncoder;

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = pb::LocalizeResult;
    type Encoder = RawEncoder;
    type Decoder = tonic_prost::ProstDecoder<pb::LocalizeResult>;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> Self::Decoder {
        tonic_prost::ProstCodec::<pb::LocalizeRequest, pb::LocalizeResult>::raw_decoder(Default::default())
    }
}

/// What came back: HTTP status or gRPC code, and the error message.
async fn send(c: &Client, grpc_addr: std::net::SocketAddr, req: Req) -> (Want, String) {
    match req {
        Req::Http { path, ctype, body, headers } => {
            let mut r = c.http.post(format!("{}{path}", c.base)).body(body);
            if let Some(t) = ctype {
                r = r.header("content-type", t);
            }
            for (k, v) in headers {
                r = r.header(k, v);
            }
            let resp = r.send().await.expect("HTTP request");
            let status = resp.status().as_u16();
            let text = resp.text().await.unwrap_or_default();
            let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
            assert!(status < 400 || v["error"]["code"].is_string(), "error body without error.code: {text}");
            let msg = v["error"]["message"].as_str().map(str::to_owned).unwrap_or(text);
            (Want::Http(status), msg)
        }
        Req::Grpc { req, timeout } => {
            let mut g = raw_grpc(grpc_addr);
            let mut r = tonic::Request::new(req);
            if let Some(t) = timeout {
                r.metadata_mut().insert("grpc-timeout", t.parse().unwrap());
            }
            g.ready().await.unwrap();
            let path = http::uri::PathAndQuery::from_static("/sensloc.v1.Localization/Localize");
            let codec = tonic_prost::ProstCodec::<pb::LocalizeRequest, pb::LocalizeResult>::default();
            match g.unary(r, path, codec).await {
                Ok(_) => (Want::Grpc(Code::Ok), String::new()),
                Err(s) => (Want::Grpc(s.code()), s.message().to_string()),
            }
        }
        Req::GrpcRaw(bytes) => {
            let mut g = raw_grpc(grpc_addr);
            g.ready().await.unwrap();
            let path = http::uri::PathAndQuery::from_static("/sensloc.v1.Localization/Localize");
            match g.unary(tonic::Request::new(bytes), path, RawCodec).await {
                Ok(_) => (Want::Grpc(Code::Ok), String::new()),
                Err(s) => (Want::Grpc(s.code()), s.message().to_string()),
            }
        }
        Req::GrpcStream(frames) => {
            use futures_util::StreamExt;
            let n = frames.len();
            let out = c.grpc.clone().localize_stream(tokio_stream::iter(frames)).await.expect("stream opens");
            let results: Vec<pb::StreamResult> = out.into_inner().map(|r| r.expect("stream item")).collect().await;
            assert_eq!(results.len(), n, "one result per frame");
            for r in &results[..n - 1] {
                assert!(matches!(r.outcome, Some(pb::stream_result::Outcome::Result(_))), "an earlier frame failed: {r:?}");
            }
            match results[n - 1].outcome.as_ref() {
                Some(pb::stream_result::Outcome::Error(e)) => {
                    let code = [Code::InvalidArgument, Code::NotFound, Code::OutOfRange, Code::ResourceExhausted]
                        .into_iter()
                        .find(|c| server::error::grpc_code_name(*c) == e.code)
                        .unwrap_or(Code::Unknown);
                    (Want::Grpc(code), e.message.clone())
                }
                other => (Want::Grpc(Code::Ok), format!("{other:?}")),
            }
        }
    }
}

/// The number of cases in [`cases`], as README.md and SECURITY.md state it.
const CASES: usize = 94;

/// Every "N cases" that README.md and SECURITY.md say of this suite (a mention within a few
/// words after `bad-input` or `bad_input`, line breaks included).
fn documented_case_counts(text: &str) -> Vec<usize> {
    let words: Vec<&str> = text.split_whitespace().collect();
    let mut counts = Vec::new();
    for (i, w) in words.iter().enumerate().skip(1) {
        if !w.starts_with("cases") {
            continue;
        }
        let Ok(n) = words[i - 1].trim_start_matches('(').parse::<usize>() else { continue };
        if words[i.saturating_sub(16)..i].iter().any(|w| w.contains("bad-input") || w.contains("bad_input")) {
            counts.push(n);
        }
    }
    counts
}

#[test]
fn the_documented_case_count_is_the_real_one() {
    let n = cases().len();
    assert_eq!(n, CASES, "the table has {n} cases: update CASES and the count in README.md and SECURITY.md");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for doc in ["README.md", "SECURITY.md"] {
        let counts = documented_case_counts(&std::fs::read_to_string(root.join(doc)).unwrap());
        assert!(!counts.is_empty(), "{doc} no longer says how many cases the bad-input suite has");
        assert!(counts.iter().all(|&c| c == n), "{doc} says the bad-input suite has {counts:?} cases; it has {n}");
    }
}

/// A good request over the same transport must succeed after every case.
async fn still_serves(c: &Client, grpc_transport: bool) {
    let q = &queries()[0];
    if grpc_transport {
        let r = c.grpc(q).await.unwrap_or_else(|s| panic!("the next good gRPC request failed: {s}"));
        assert!(!r.map.is_empty(), "{r:?}");
    } else {
        let (s, v) = c.multipart(q).await.unwrap();
        assert_eq!(s, 200, "the next good request failed: {v}");
        assert!(v["status"].is_string(), "{v}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_gets_a_clear_4xx_and_the_server_keeps_serving() {
    let srv = start().await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let t0 = Instant::now();
    let cases = cases();
    let n = cases.len();
    assert_eq!(n, CASES, "the table has {n} cases: update CASES and the count in README.md and SECURITY.md");
    let mut failures = Vec::new();
    for Case { name, req, want, needle } in cases {
        let t = Instant::now();
        let (got, msg) = send(&c, srv.grpc_addr, req).await;
        let client_side = match got {
            Want::Http(s) => (400..500).contains(&s),
            Want::Grpc(code) => matches!(code, Code::InvalidArgument | Code::NotFound | Code::OutOfRange | Code::ResourceExhausted | Code::Unauthenticated),
        };
        if got != want || !client_side {
            failures.push(format!("{name}: want {want:?}, got {got:?}: {msg:?}"));
        } else if !msg.contains(needle) {
            failures.push(format!("{name}: message {msg:?} lacks {needle:?}"));
        }
        still_serves(&c, matches!(want, Want::Grpc(_))).await;
        eprintln!("{name}: {got:?} in {:.0} ms: {msg}", t.elapsed().as_secs_f64() * 1e3);
    }
    assert!(failures.is_empty(), "{} of {n} cases failed:\n{}", failures.len(), failures.join("\n"));
    eprintln!("{n} bad-input cases in {:.1} s", t0.elapsed().as_secs_f64());
    srv.shutdown().await;
}

/// Not errors: values the schema accepts and normalises.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn accepted_edge_values_are_normalised_not_refused() {
    let srv = start().await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    use serde_json::json as j;
    for (name, meta) in [
        ("non-unit gravity (scaled by 9.81)", meta_with(j!({"gravity": {"x": -0.63, "y": 9.78, "z": 0.5}}))),
        ("heading -90 (wrapped to 270)", meta_with(j!({"heading": {"degrees": -90.0}}))),
        ("no metadata fields at all", b"{}".to_vec()),
    ] {
        let (s, v) = c.post("/v1/localize", &mp_type(), multipart_parts(Some(image()), Some(&meta))).await.unwrap();
        assert_eq!(s, 200, "{name}: {v}");
        assert!(v["status"].is_string(), "{name}: {v}");
    }
    srv.shutdown().await;
}
