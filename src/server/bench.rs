//! `sensloc bench server`: the server's own overhead and the agreement of its three routes.
//!
//! It starts the real server in-process on loopback ports over the real localizer, sends every
//! demo query through HTTP multipart, HTTP JSON and gRPC, and prints, per route, the client's
//! wall time, the localizer's own `timing_ms.total`, and their difference: the server overhead
//! (body decode, routing, queue hand-off, serialisation, loopback). Bodies are encoded before
//! the clock starts, so client-side encoding is not counted. It also checks that the three
//! routes agree (same status, poses within 1e-6).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use axum::body::Bytes;
use base64::Engine as _;

use super::proto::v1 as pb;
use super::proto::v1::localization_client::LocalizationClient;
use super::{convert, ServerConfig};
use crate::sensor::RequestMetadata;

/// One line of a `queries.jsonl` file (the eval-harness contract), with its image read.
#[derive(Debug, Clone)]
pub struct DemoQuery {
    pub id: String,
    pub image_path: PathBuf,
    pub image: Bytes,
    pub request: RequestMetadata,
    /// The line's `request` object as written, for the JSON and multipart bodies.
    pub request_json: serde_json::Value,
}

/// Reads `queries.jsonl`: `{"id", "image" (relative to the file's folder), "request"?, ...}`.
pub fn load_queries(path: &Path) -> anyhow::Result<Vec<DemoQuery>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))?;
        let image_rel = v["image"].as_str().with_context(|| format!("{} line {}: no `image`", path.display(), i + 1))?;
        let image_path = dir.join(image_rel);
        let image = std::fs::read(&image_path).with_context(|| format!("reading {}", image_path.display()))?;
        let request_json = v.get("request").cloned().unwrap_or_else(|| serde_json::json!({}));
        let request = RequestMetadata::from_json_bytes(&serde_json::to_vec(&request_json)?, usize::MAX)
            .with_context(|| format!("{} line {}: `request`", path.display(), i + 1))?;
        let id = v["id"].as_str().unwrap_or(image_rel).to_string();
        out.push(DemoQuery { id, image_path, image: Bytes::from(image), request, request_json });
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

#[derive(clap::Args, Debug)]
pub struct ServerBenchArgs {
    /// Maps directory to serve.
    #[arg(long, default_value = "maps/lund")]
    pub maps: PathBuf,
    /// Queries file [default: <maps>/queries/queries.jsonl]
    #[arg(long)]
    pub queries: Option<PathBuf>,
    /// Passes over the queries per route (the first, a warm-up, is not timed).
    #[arg(long, default_value_t = 6)]
    pub rounds: usize,
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i.min(v.len() - 1)]
}

pub fn run(args: ServerBenchArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(bench(args))
}

async fn bench(args: ServerBenchArgs) -> anyhow::Result<()> {
    let queries_path = args.queries.clone().unwrap_or_else(|| args.maps.join("queries/queries.jsonl"));
    let queries = load_queries(&queries_path)?;
    let engine = {
        let maps = args.maps.clone();
        tokio::task::spawn_blocking(move || super::engine::localizer_engine(&maps)).await??
    };
    let e2 = engine.clone();
    let srv = super::start(ServerConfig::ephemeral(&args.maps), Box::new(move || Ok(e2))).await?;
    srv.wait_ready(Duration::from_secs(120)).await?;
    let client = Client::connect(srv.http_addr, srv.grpc_addr).await?;
    eprintln!("{} queries from {}, {} rounds (1 warm-up) per route", queries.len(), queries_path.display(), args.rounds);

    // Agreement across routes, on the first pass.
    let mut agreement = Vec::new();
    for q in &queries {
        let (sm, m) = client.multipart(q).await?;
        let (sj, j) = client.json(q).await?;
        anyhow::ensure!(sm == 200 && sj == 200, "{}: HTTP {sm} / {sj}: {m} {j}", q.id);
        let g = Answer::from_proto(&client.grpc(q).await.map_err(|s| anyhow::anyhow!("{}: gRPC {s}", q.id))?);
        let (m, j) = (Answer::from_json(&m)?, Answer::from_json(&j)?);
        let verdict = m.agrees(&j, 1e-6).and_then(|_| m.agrees(&g, 1e-6));
        agreement.push((q.id.clone(), m.status.clone(), verdict));
    }

    // Direct library calls, the localizer's own wall vs its own total (the baseline).
    let mut direct_wall = Vec::new();
    let mut direct_gap = Vec::new();
    for round in 0..args.rounds {
        for q in &queries {
            let (e, img, meta) = (engine.clone(), q.image.clone(), q.request.clone());
            let (wall, r) = tokio::task::spawn_blocking(move || {
                let t0 = Instant::now();
                let r = e.localize(&img, &meta);
                (t0.elapsed().as_secs_f64() * 1e3, r)
            })
            .await?;
            let total = r.map(|r| r.timing_ms.get("total").copied().unwrap_or(f64::NAN)).unwrap_or(f64::NAN);
            if round > 0 {
                direct_wall.push(wall);
                direct_gap.push(wall - total);
            }
        }
    }

    println!("\n## sensloc server overhead ({} queries × {} timed rounds, sequential, loopback)\n", queries.len(), args.rounds - 1);
    println!("| route | n | wall p50 ms | wall p90 ms | localizer total p50 ms | overhead p50 ms | overhead p90 ms | overhead max ms |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut dw = direct_wall.clone();
    let mut dg = direct_gap.clone();
    println!(
        "| library call (baseline) | {} | {:.1} | {:.1} | – | {:.2} | {:.2} | {:.2} |",
        dw.len(),
        pct(&mut dw, 0.5),
        pct(&mut dw, 0.9),
        pct(&mut dg, 0.5),
        pct(&mut dg, 0.9),
        pct(&mut dg, 1.0)
    );
    for route in ["http multipart", "http json", "grpc"] {
        let (mut wall, mut local, mut over) = (Vec::new(), Vec::new(), Vec::new());
        for round in 0..args.rounds {
            for q in &queries {
                // Bodies are built before the clock starts.
                let t;
                let answer = match route {
                    "http multipart" => {
                        let body = multipart_body(&q.image, Some(&serde_json::to_vec(&q.request_json)?));
                        let ct = format!("multipart/form-data; boundary={MULTIPART_BOUNDARY}");
                        t = Instant::now();
                        let (s, v) = client.post("/v1/localize", &ct, body).await?;
                        anyhow::ensure!(s == 200, "{s}: {v}");
                        Answer::from_json(&v)?
                    }
                    "http json" => {
                        let body = json_body(&q.image, &q.request_json);
                        t = Instant::now();
                        let (s, v) = client.post("/v1/localize", "application/json", body).await?;
                        anyhow::ensure!(s == 200, "{s}: {v}");
                        Answer::from_json(&v)?
                    }
                    _ => {
                        let req = convert::metadata_to_proto(q.image.clone(), &q.request)?;
                        t = Instant::now();
                        let r = client.grpc.clone().localize(req).await.map_err(|s| anyhow::anyhow!("gRPC {s}"))?;
                        Answer::from_proto(r.get_ref())
                    }
                };
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if round > 0 {
                    wall.push(ms);
                    local.push(answer.localizer_ms);
                    over.push(ms - answer.localizer_ms);
                }
            }
        }
        println!(
            "| {route} | {} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} |",
            wall.len(),
            pct(&mut wall, 0.5),
            pct(&mut wall, 0.9),
            pct(&mut local, 0.5),
            pct(&mut over, 0.5),
            pct(&mut over, 0.9),
            pct(&mut over, 1.0)
        );
    }
    println!("\n## route agreement (multipart vs JSON vs gRPC: status, reason, map, cam_from_world within 1e-6)\n");
    println!("| query | status | agree |");
    println!("|---|---|---|");
    let mut all = true;
    for (id, status, verdict) in &agreement {
        all &= verdict.is_ok();
        println!("| {id} | {status} | {} |", verdict.as_ref().map_or_else(|e| format!("NO: {e}"), |_| "yes".into()));
    }
    println!("\noverhead = client wall time − the localizer's own timing_ms.total; the baseline row is the same gap for a direct library call.");
    // The server's own view (request arrival → result, no loopback or client), from /metrics.
    let text = client.http.get(format!("{}/metrics", client.base)).send().await?.text().await?;
    let series = |name: &str, protocol: &str| -> Option<f64> {
        let key = format!("sensloc_server_overhead_seconds_{name}{{protocol=\"{protocol}\"}} ");
        text.lines().find_map(|l| l.strip_prefix(&key)).and_then(|v| v.trim().parse().ok())
    };
    for protocol in ["http", "grpc"] {
        if let (Some(sum), Some(n)) = (series("sum", protocol), series("count", protocol)) {
            println!("server-side mean overhead ({protocol}, all passes, from sensloc_server_overhead_seconds): {:.2} ms over {n} requests", sum / n * 1e3);
        }
    }
    let sample = engine.localize(&queries[0].image, &queries[0].request).map_err(|e| anyhow::anyhow!("{e}"))?;
    println!("\n## server CPU work per request, no I/O (median of 200, query {})\n", queries[0].id);
    println!("| step | ms |");
    println!("|---|---|");
    for (step, ms) in cpu_costs(&queries[0], &sample, 200).await? {
        println!("| {step} | {ms:.3} |");
    }
    srv.shutdown().await;
    anyhow::ensure!(all, "the routes disagree");
    Ok(())
}

/// The server's own per-request CPU steps, timed in-process without sockets or scheduling:
/// what "decode + routing + serialisation" costs on this machine.
async fn cpu_costs(q: &DemoQuery, result: &crate::localizer::LocalizeResult, n: usize) -> anyhow::Result<Vec<(&'static str, f64)>> {
    use axum::extract::FromRequest as _;
    use prost::Message as _;
    let limits = super::Limits::default();
    let meta_json = serde_json::to_vec(&q.request_json)?;
    let mp = multipart_body(&q.image, Some(&meta_json));
    let json = json_body(&q.image, &q.request_json);
    let grpc = convert::metadata_to_proto(q.image.clone(), &q.request)?.encode_to_vec();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mut out = Vec::new();
    macro_rules! time {
        ($name:expr, $body:expr) => {{
            let mut v = Vec::with_capacity(n);
            for _ in 0..n {
                let t = Instant::now();
                $body;
                v.push(t.elapsed().as_secs_f64() * 1e3);
            }
            out.push(($name, median(v)));
        }};
    }
    time!("image header + structure check", super::image_check::check_image(&q.image, limits.max_pixels).map_err(|e| anyhow::anyhow!("{e}"))?);
    time!("metadata validation", crate::sensor::validate(&q.request)?);
    time!("multipart body parse", {
        let req = http::Request::builder()
            .header("content-type", format!("multipart/form-data; boundary={MULTIPART_BOUNDARY}"))
            .body(axum::body::Body::from(mp.clone()))?;
        let mut m = axum::extract::Multipart::from_request(req, &()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
        while let Some(f) = m.next_field().await? {
            std::hint::black_box(f.bytes().await?);
        }
    });
    time!("JSON body parse + base64", std::hint::black_box(convert::json_body(&json, limits.max_metadata_bytes).map_err(|e| anyhow::anyhow!("{e}"))?));
    time!("protobuf decode + convert", {
        let req = pb::LocalizeRequest::decode(Bytes::from(grpc.clone()))?;
        std::hint::black_box(convert::proto_request(req).map_err(|e| anyhow::anyhow!("{e}"))?);
    });
    time!("result → JSON", std::hint::black_box(serde_json::to_vec(result)?));
    time!("result → protobuf", std::hint::black_box(convert::proto_result(result).encode_to_vec()));
    Ok(out)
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
