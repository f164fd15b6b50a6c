//! A client of `sensloc serve`'s three routes (HTTP multipart, HTTP JSON, gRPC) and the request
//! bodies they take; `sensloc bench server`, the load generator and the tests use it.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use axum::body::Bytes;
use base64::Engine as _;

use crate::server::convert;
use crate::server::proto::v1 as pb;
use crate::server::proto::v1::localization_client::LocalizationClient;
use crate::sensor::RequestMetadata;

/// A query of a `queries.jsonl` file (the eval-harness contract) with its image read.
#[derive(Debug, Clone)]
pub struct DemoQuery {
    pub id: String,
    pub image_path: PathBuf,
    pub image: Bytes,
    pub request: RequestMetadata,
    /// The request as a JSON object, for the JSON and multipart bodies.
    pub request_json: serde_json::Value,
}

/// Reads `queries.jsonl` with the evaluation's reader ([`crate::eval::read_queries`]); any bad
/// line is an error here.
pub fn load_queries(path: &Path) -> anyhow::Result<Vec<DemoQuery>> {
    let (queries, bad) = crate::eval::read_queries(path)?;
    if let Some(b) = bad.first() {
        anyhow::bail!("{}: {b}", path.display());
    }
    let mut out = Vec::new();
    for q in queries {
        let image = std::fs::read(&q.image_path).with_context(|| format!("reading {}", q.image_path.display()))?;
        let request_json = serde_json::to_value(&q.record.request)?;
        out.push(DemoQuery { id: q.record.id, image_path: q.image_path, image: Bytes::from(image), request: q.record.request, request_json });
    }
    anyhow::ensure!(!out.is_empty(), "{} has no queries", path.display());
    Ok(out)
}

pub const MULTIPART_BOUNDARY: &str = "sensloc-bench-boundary-7c1f";

/// A `multipart/form-data` body with parts `image` and (if given) `metadata`.
pub fn multipart_body(image: &[u8], metadata: Option<&[u8]>) -> Vec<u8> {
    multipart_parts(Some(image), metadata)
}

/// A `multipart/form-data` body with any of the two parts.
pub fn multipart_parts(image: Option<&[u8]>, metadata: Option<&[u8]>) -> Vec<u8> {
    let b = MULTIPART_BOUNDARY;
    let mut body = Vec::with_capacity(image.map_or(0, <[u8]>::len) + 512);
    if let Some(m) = metadata {
        body.extend_from_slice(
            format!("--{b}\r\nContent-Disposition: form-data; name=\"metadata\"\r\nContent-Type: application/json\r\n\r\n").as_bytes(),
        );
        body.extend_from_slice(m);
        body.extend_from_slice(b"\r\n");
    }
    if let Some(image) = image {
        body.extend_from_slice(
            format!("--{b}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"frame.jpg\"\r\nContent-Type: application/octet-stream\r\n\r\n")
                .as_bytes(),
        );
        body.extend_from_slice(image);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{b}--\r\n").as_bytes());
    body
}

/// The `application/json` body: the metadata object plus `image_base64`.
pub fn json_body(image: &[u8], request_json: &serde_json::Value) -> Vec<u8> {
    let mut obj = request_json.as_object().cloned().unwrap_or_default();
    obj.insert(convert::IMAGE_BASE64_FIELD.into(), base64::engine::general_purpose::STANDARD.encode(image).into());
    serde_json::to_vec(&obj).unwrap_or_default()
}

/// What the three routes are compared on.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub status: String,
    pub reason: Option<String>,
    pub map: String,
    pub rotation_wxyz: Vec<f64>,
    pub translation: Vec<f64>,
    pub localizer_ms: f64,
}

impl Answer {
    pub fn from_json(v: &serde_json::Value) -> anyhow::Result<Self> {
        let nums = |x: &serde_json::Value| -> Vec<f64> { x.as_array().map(|a| a.iter().filter_map(|n| n.as_f64()).collect()).unwrap_or_default() };
        Ok(Self {
            status: v["status"].as_str().context("no status")?.to_string(),
            reason: v["reason"].as_str().map(str::to_owned),
            map: v["map"].as_str().unwrap_or_default().to_string(),
            rotation_wxyz: nums(&v["cam_from_world"]["rotation_wxyz"]),
            translation: nums(&v["cam_from_world"]["translation"]),
            localizer_ms: v["timing_ms"]["total"].as_f64().unwrap_or(f64::NAN),
        })
    }

    pub fn from_proto(r: &pb::LocalizeResult) -> Self {
        let pose = r.cam_from_world.clone().unwrap_or_default();
        Self {
            status: pb::Status::try_from(r.status).map(|s| s.as_str_name().to_string()).unwrap_or_default(),
            reason: r.reason.and_then(|x| pb::Reason::try_from(x).ok()).map(|x| x.as_str_name().to_string()),
            map: r.map.clone(),
            rotation_wxyz: pose.rotation_wxyz,
            translation: pose.translation,
            localizer_ms: r.timing_ms.get("total").copied().unwrap_or(f64::NAN),
        }
    }

    /// Same status, reason and map; poses within `tol` per component.
    pub fn agrees(&self, other: &Answer, tol: f64) -> Result<(), String> {
        if (&self.status, &self.reason, &self.map) != (&other.status, &other.reason, &other.map) {
            return Err(format!("{:?}/{:?}/{} vs {:?}/{:?}/{}", self.status, self.reason, self.map, other.status, other.reason, other.map));
        }
        let a = self.rotation_wxyz.iter().chain(&self.translation);
        let b = other.rotation_wxyz.iter().chain(&other.translation);
        if self.rotation_wxyz.len() != other.rotation_wxyz.len() || self.translation.len() != other.translation.len() {
            return Err("pose present in one answer only".into());
        }
        let worst = a.zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        if worst > tol {
            return Err(format!("poses differ by {worst:e} > {tol:e}"));
        }
        Ok(())
    }
}

/// A small client for the three routes, shared by the bench and the tests.
pub struct Client {
    pub http: reqwest::Client,
    pub base: String,
    pub grpc: LocalizationClient<tonic::transport::Channel>,
}

impl Client {
    pub async fn connect(http_addr: std::net::SocketAddr, grpc_addr: std::net::SocketAddr) -> anyhow::Result<Self> {
        let http = reqwest::Client::builder().tcp_nodelay(true).build()?;
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{grpc_addr}"))?
            .tcp_nodelay(true)
            .connect()
            .await
            .context("connecting the gRPC client")?;
        let grpc = LocalizationClient::new(channel).max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
        Ok(Self { http, base: format!("http://{http_addr}"), grpc })
    }

    pub async fn post(&self, path: &str, content_type: &str, body: Vec<u8>) -> anyhow::Result<(u16, serde_json::Value)> {
        let resp = self.http.post(format!("{}{path}", self.base)).header("content-type", content_type).body(body).send().await?;
        let status = resp.status().as_u16();
        let bytes = resp.bytes().await?;
        let v = serde_json::from_slice(&bytes).unwrap_or_else(|_| serde_json::Value::String(String::from_utf8_lossy(&bytes).into()));
        Ok((status, v))
    }

    pub async fn multipart(&self, q: &DemoQuery) -> anyhow::Result<(u16, serde_json::Value)> {
        let meta = serde_json::to_vec(&q.request_json)?;
        let body = multipart_body(&q.image, Some(&meta));
        self.post("/v1/localize", &format!("multipart/form-data; boundary={MULTIPART_BOUNDARY}"), body).await
    }

    pub async fn json(&self, q: &DemoQuery) -> anyhow::Result<(u16, serde_json::Value)> {
        self.post("/v1/localize", "application/json", json_body(&q.image, &q.request_json)).await
    }

    pub async fn grpc(&self, q: &DemoQuery) -> Result<pb::LocalizeResult, tonic::Status> {
        let req = convert::metadata_to_proto(q.image.clone(), &q.request).map_err(tonic::Status::from)?;
        self.grpc.clone().localize(req).await.map(|r| r.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multipart_body_parses_back() {
        let body = multipart_body(b"\xff\xd8abc", Some(br#"{"map":"lund"}"#));
        let text = String::from_utf8_lossy(&body);
        assert!(text.contains("name=\"metadata\"") && text.contains("name=\"image\""));
        assert!(text.ends_with(&format!("--{MULTIPART_BOUNDARY}--\r\n")));
    }

    #[test]
    fn answers_compare_poses() {
        let a = Answer { status: "LOCALIZED".into(), reason: None, map: "m".into(), rotation_wxyz: vec![1.0, 0.0, 0.0, 0.0], translation: vec![1.0, 2.0, 3.0], localizer_ms: 1.0 };
        let mut b = a.clone();
        assert!(a.agrees(&b, 1e-6).is_ok());
        b.translation[2] += 2e-6;
        assert!(a.agrees(&b, 1e-6).is_err());
        b = a.clone();
        b.status = "NOT_LOCALIZED".into();
        assert!(a.agrees(&b, 1e-6).is_err());
    }
}
