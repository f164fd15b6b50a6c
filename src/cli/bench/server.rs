//! `sensloc bench server`: the server's own overhead and the agreement of its three routes.
//!
//! It starts the real server in-process on loopback ports over the real localizer, sends every
//! demo query through HTTP multipart, HTTP JSON and gRPC, and prints, per route, the client's
//! wall time, the localizer's own `timing_ms.total`, and their difference: the server overhead
//! (body decode, routing, queue hand-off, serialisation, loopback). Bodies are encoded before
//! the clock starts, so client-side encoding is not counted. It also checks that the three
//! routes agree (same status, poses within 1e-6).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use axum::body::Bytes;

use crate::stats::percentile;
use crate::client::{json_body, load_queries, multipart_body, Answer, Client, DemoQuery, MULTIPART_BOUNDARY};
use crate::server::proto::v1 as pb;
use crate::server::{self, convert, ServerConfig};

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

pub fn run(args: ServerBenchArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(bench(args))
}

async fn bench(args: ServerBenchArgs) -> anyhow::Result<()> {
    let queries_path = args.queries.clone().unwrap_or_else(|| args.maps.join("queries/queries.jsonl"));
    let queries = load_queries(&queries_path)?;
    let engine = {
        let maps = args.maps.clone();
        tokio::task::spawn_blocking(move || server::engine::localizer_engine(&maps, crate::localizer::LocalizerConfig::default())).await??
    };
    let e2 = engine.clone();
    let srv = server::start(ServerConfig::loopback(&args.maps), Box::new(move || Ok(e2))).await?;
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
            let (e, img, req) = (engine.clone(), q.image.clone(), crate::sensor::validate(&q.request)?);
            let (wall, r) = tokio::task::spawn_blocking(move || {
                let t0 = Instant::now();
                let r = e.localize(&img, &req, &mut crate::fusion::Window::new(), true);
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
    let (dw, dg) = (&direct_wall, &direct_gap);
    println!(
        "| library call (baseline) | {} | {:.1} | {:.1} | – | {:.2} | {:.2} | {:.2} |",
        dw.len(),
        percentile(dw, 0.5),
        percentile(dw, 0.9),
        percentile(dg, 0.5),
        percentile(dg, 0.9),
        percentile(dg, 1.0)
    );
    for route in ["http multipart", "http json", "grpc"] {
        let (mut wall, mut local, mut over): (Vec<f64>, Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new(), Vec::new());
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
            percentile(&wall, 0.5),
            percentile(&wall, 0.9),
            percentile(&local, 0.5),
            percentile(&over, 0.5),
            percentile(&over, 0.9),
            percentile(&over, 1.0)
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
    let sample = engine.localize(&queries[0].image, &crate::sensor::validate(&queries[0].request)?, &mut crate::fusion::Window::new(), true).map_err(|e| anyhow::anyhow!("{e}"))?;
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
    let limits = server::Limits::default();
    let meta_json = serde_json::to_vec(&q.request_json)?;
    let mp = multipart_body(&q.image, Some(&meta_json));
    let json = json_body(&q.image, &q.request_json);
    let grpc = convert::metadata_to_proto(q.image.clone(), &q.request)?.encode_to_vec();
    let mut out = Vec::new();
    macro_rules! time {
        ($name:expr, $body:expr) => {{
            let mut v = Vec::with_capacity(n);
            for _ in 0..n {
                let t = Instant::now();
                $body;
                v.push(t.elapsed().as_secs_f64() * 1e3);
            }
            out.push(($name, crate::stats::median(&v)));
        }};
    }
    time!("image header + structure check", crate::features::check_image(&q.image, limits.max_pixels).map_err(|e| anyhow::anyhow!("{e}"))?);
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

