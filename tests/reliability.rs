//! Map integrity at start-up, hot reload under load, the admin keys,
//! and panic safety. Real servers on loopback over real (and really corrupted) copies of the
//! demo bundle `maps/lund`, with the real XFeat model.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use sensloc::server::auth::ApiKeys;
use sensloc::client::{Client, DemoQuery};
use sensloc::server::proto::v1 as pb;
use sensloc::server::{self, convert, RunningServer, ServerConfig};

mod common;
use common::serve_command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn demo_bundle() -> PathBuf {
    root().join("maps/lund")
}

fn queries() -> &'static [DemoQuery] {
    static Q: OnceLock<Vec<DemoQuery>> = OnceLock::new();
    Q.get_or_init(|| sensloc::client::load_queries(&demo_bundle().join("queries/queries.jsonl")).expect("demo queries"))
}

/// The bundle's files (not the demo queries or the plot) copied to `to`.
fn copy_bundle(to: &Path) {
    sensloc::map::bundle::copy_bundle(&demo_bundle(), to).unwrap();
    std::fs::copy(demo_bundle().join("LICENSE"), to.join("LICENSE")).unwrap();
}

fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("manifest.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

/// A copy of the demo bundle under its own map id, so that it does not clash with `lund`.
fn copy_as(to: &Path, id: &str) {
    copy_bundle(to);
    edit_manifest(to, |m| m["map_id"] = id.into());
}

fn flip_byte(file: &Path) {
    let mut b = std::fs::read(file).unwrap();
    let i = b.len() * 2 / 3;
    b[i] ^= 0x5a;
    std::fs::write(file, b).unwrap();
}

fn truncate(file: &Path) {
    let b = std::fs::read(file).unwrap();
    std::fs::write(file, &b[..b.len() / 2]).unwrap();
}

async fn start_over(cfg: ServerConfig, wrap_faults: bool) -> (RunningServer, Option<common::faults::FaultSwitch>) {
    let dir = cfg.maps_dir.clone();
    let switch: Arc<Mutex<Option<common::faults::FaultSwitch>>> = Arc::default();
    let s = switch.clone();
    let loader: server::Loader = Box::new(move || {
        let e = server::engine::localizer_engine(&dir, Default::default())?;
        if !wrap_faults {
            return Ok(e);
        }
        let (e, sw) = common::faults::inject_faults(e);
        *s.lock().unwrap() = Some(sw);
        Ok(e)
    });
    let srv = server::start(cfg, loader).await.expect("server start");
    srv.wait_ready(Duration::from_secs(60)).await.expect("ready");
    let sw = switch.lock().unwrap().take();
    (srv, sw)
}

async fn get_json(url: String) -> (u16, serde_json::Value) {
    let r = reqwest::get(url).await.unwrap();
    let s = r.status().as_u16();
    (s, r.json().await.unwrap())
}

async fn metrics(srv: &RunningServer) -> String {
    reqwest::get(format!("http://{}/metrics", srv.http_addr)).await.unwrap().text().await.unwrap()
}

fn metric_value(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.trim().parse().ok())
}

/// Three really damaged bundles beside a good one: each is refused with its file and what was
/// wrong, the server serves the good one, and /readyz and the metrics name the refused ones.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn damaged_bundles_are_refused_and_the_good_one_serves() {
    let tmp = tempfile::tempdir().unwrap();
    let maps = tmp.path().join("maps");
    copy_bundle(&maps.join("lund"));
    copy_as(&maps.join("flipped"), "lund-flipped");
    flip_byte(&maps.join("flipped/points.safetensors"));
    copy_as(&maps.join("truncated"), "lund-truncated");
    truncate(&maps.join("truncated/global.safetensors"));
    copy_as(&maps.join("resummed"), "lund-resummed");
    edit_manifest(&maps.join("resummed"), |m| m["files"]["images.safetensors"] = "0".repeat(64).into());
    std::fs::create_dir_all(maps.join("garbled")).unwrap();
    std::fs::write(maps.join("garbled/manifest.json"), b"{\"format\": \"sensloc-map\", \"format_ver").unwrap();

    let (srv, _) = start_over(common::server_config(&maps), false).await;
    let (code, ready) = get_json(format!("http://{}/readyz", srv.http_addr)).await;
    assert_eq!(code, 200, "{ready}");
    let ids: Vec<&str> = ready["maps"].as_array().unwrap().iter().map(|m| m["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["lund"], "{ready}");
    let failures = ready["map_failures"].as_array().unwrap();
    let failure = |map: &str| -> String {
        let f = failures.iter().find(|f| f["map"] == map).unwrap_or_else(|| panic!("{map} not in map_failures: {ready}"));
        format!("{} {}", f["dir"].as_str().unwrap(), f["error"].as_str().unwrap())
    };
    assert_eq!(failures.len(), 4, "{ready}");
    let flipped = failure("lund-flipped");
    assert!(flipped.contains("points.safetensors") && flipped.contains("sha256 mismatch"), "{flipped}");
    let truncated = failure("lund-truncated");
    assert!(truncated.contains("global.safetensors") && truncated.contains("sha256 mismatch"), "{truncated}");
    let resummed = failure("lund-resummed");
    assert!(resummed.contains("images.safetensors") && resummed.contains(&"0".repeat(64)), "{resummed}");
    let garbled = failures.iter().find(|f| f["dir"].as_str().unwrap().ends_with("garbled")).expect("the garbled bundle");
    assert!(garbled["error"].as_str().unwrap().contains("manifest.json"), "{garbled}");

    let m = metrics(&srv).await;
    assert_eq!(metric_value(&m, "sensloc_map_load_failures"), Some(4.0), "{m}");
    assert_eq!(metric_value(&m, "sensloc_map_status{map=\"lund\"}"), Some(1.0), "{m}");
    for id in ["lund-flipped", "lund-truncated", "lund-resummed"] {
        assert_eq!(metric_value(&m, &format!("sensloc_map_status{{map=\"{id}\"}}")), Some(0.0), "{id}: {m}");
    }
    // And the good map answers.
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let (s, v) = c.multipart(&queries()[0]).await.unwrap();
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["map"], "lund");
    assert_eq!(v["map_generation"], 1, "{v}");
    srv.shutdown().await;
}

/// With no good bundle, start-up fails: `server::start`'s readiness wait errors, and
/// `sensloc serve` logs each refused bundle and exits non-zero.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_good_bundle_fails_start_up() {
    let tmp = tempfile::tempdir().unwrap();
    let maps = tmp.path().join("maps");
    copy_bundle(&maps.join("lund"));
    flip_byte(&maps.join("lund/images.safetensors"));
    let dir = maps.clone();
    let srv = server::start(common::server_config(&maps), Box::new(move || server::engine::localizer_engine(&dir, Default::default())))
        .await
        .unwrap();
    let e = srv.wait_ready(Duration::from_secs(30)).await.unwrap_err().to_string();
    assert!(e.contains("start-up failed") && e.contains("images.safetensors") && e.contains("sha256 mismatch"), "{e}");
    let (code, ready) = get_json(format!("http://{}/readyz", srv.http_addr)).await;
    assert_eq!(code, 503);
    assert_eq!(ready["phase"], "failed", "{ready}");
    srv.shutdown().await;

    let out = serve_command(&maps)
        .output()
        .unwrap();
    assert!(!out.status.success(), "serve must fail without a good map");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("map bundle refused") && log.contains("images.safetensors") && log.contains("sha256 mismatch"), "{log}");
}

const USER_KEY: &str = "user-0123456789abcdef";
const ADMIN_KEY: &str = "admin-0123456789abcdef";

async fn reload(http: &reqwest::Client, srv: &RunningServer, key: Option<&str>) -> (u16, serde_json::Value) {
    let mut req = http.post(format!("http://{}/v1/admin/maps/reload", srv.http_addr));
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    let r = req.send().await.unwrap();
    let s = r.status().as_u16();
    (s, r.json().await.unwrap())
}

/// Which map set answered one request, and when it was sent and answered.
#[derive(Debug)]
struct Answered {
    sent: Instant,
    done: Instant,
    generation: u64,
    version: String,
    how: &'static str,
}

/// One live map set: its generation, version and when the swap to it happened (between the
/// reload request being sent and answered).
#[derive(Debug, Clone)]
struct Swap {
    generation: u64,
    version: String,
    after: Instant,
    before: Instant,
}

/// Three clients (multipart, JSON, gRPC) loop over the demo queries while the maps are reloaded
/// four times: the same bundle, a bundle with another version, a damaged bundle (refused; the
/// old set keeps serving) and the first bundle again. No request fails, and each answer names a
/// map set that was live while it ran.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hot_reload_under_load_drops_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let maps = tmp.path().join("maps");
    copy_bundle(&maps.join("lund"));
    let v2 = tmp.path().join("v2");
    copy_bundle(&v2);
    // Another build of the same map: new manifest, new version.
    edit_manifest(&v2, |m| m["build"]["tool"] = "sensloc 0.1.0 (rebuilt)".into());
    let bad = tmp.path().join("bad");
    copy_bundle(&bad);
    flip_byte(&bad.join("global.safetensors"));
    let v1_parked = tmp.path().join("v1");

    let mut cfg = common::server_config(&maps);
    cfg.admin_keys = ApiKeys::parse(&format!("ops {ADMIN_KEY}")).unwrap();
    let (srv, _) = start_over(cfg, false).await;
    let http = reqwest::Client::new();
    let (_, ready) = get_json(format!("http://{}/readyz", srv.http_addr)).await;
    let v1 = ready["maps"][0]["version"].as_str().unwrap().to_string();
    assert_eq!(ready["map_generation"], 1);
    let t_start = Instant::now();
    let mut swaps = vec![Swap { generation: 1, version: v1.clone(), after: t_start, before: t_start }];

    let stop = Arc::new(AtomicBool::new(false));
    let answers: Arc<Mutex<Vec<Answered>>> = Arc::default();
    let failures: Arc<Mutex<Vec<String>>> = Arc::default();
    let mut clients = Vec::new();
    for (k, how) in ["multipart", "json", "grpc"].into_iter().enumerate() {
        let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
        let (stop, answers, failures) = (stop.clone(), answers.clone(), failures.clone());
        clients.push(tokio::spawn(async move {
            let mut i = k;
            while !stop.load(Ordering::SeqCst) {
                let q = &queries()[i % queries().len()];
                i += 1;
                let sent = Instant::now();
                let got: Result<(u64, String), String> = match how {
                    "grpc" => c.grpc(q).await.map(|r| (r.map_generation, r.map_version)).map_err(|s| s.to_string()),
                    _ => {
                        let r = if how == "json" { c.json(q).await } else { c.multipart(q).await };
                        match r {
                            Ok((200, v)) => Ok((v["map_generation"].as_u64().unwrap_or(0), v["map_version"].as_str().unwrap_or("").into())),
                            Ok((s, v)) => Err(format!("{s}: {v}")),
                            Err(e) => Err(e.to_string()),
                        }
                    }
                };
                match got {
                    Ok((generation, version)) => {
                        answers.lock().unwrap().push(Answered { sent, done: Instant::now(), generation, version, how })
                    }
                    Err(e) => failures.lock().unwrap().push(format!("{how} {}: {e}", q.id)),
                }
            }
        }));
    }

    let pause = Duration::from_millis(700);
    let do_reload = |expect_ok: bool| {
        let (http, srv) = (&http, &srv);
        async move {
            tokio::time::sleep(pause).await;
            let after = Instant::now();
            let (code, v) = reload(http, srv, Some(ADMIN_KEY)).await;
            let before = Instant::now();
            assert_eq!(code == 200, expect_ok, "reload gave {code}: {v}");
            eprintln!("reload: {code} in {:?} (server: {} s)", before - after, v["seconds"]);
            (v, after, before)
        }
    };
    // 1. The same bundle again: a new generation, the same version.
    let (v, after, before) = do_reload(true).await;
    assert_eq!((v["generation"].as_u64(), v["maps"][0]["version"].as_str()), (Some(2), Some(v1.as_str())), "{v}");
    swaps.push(Swap { generation: 2, version: v1.clone(), after, before });
    // 2. Another version of the map, moved into place beside the serving one.
    std::fs::rename(maps.join("lund"), &v1_parked).unwrap();
    std::fs::rename(&v2, maps.join("lund")).unwrap();
    let (v, after, before) = do_reload(true).await;
    let v2_version = v["maps"][0]["version"].as_str().unwrap().to_string();
    assert_ne!(v2_version, v1, "the rebuilt bundle must have another version");
    assert_eq!(v["generation"], 3);
    swaps.push(Swap { generation: 3, version: v2_version.clone(), after, before });
    // 3. A damaged bundle: refused with the reason; generation 3 keeps serving.
    std::fs::rename(maps.join("lund"), &v2).unwrap();
    std::fs::rename(&bad, maps.join("lund")).unwrap();
    let (v, _, _) = do_reload(false).await;
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(msg.contains("still serving generation 3") && msg.contains("global.safetensors") && msg.contains("sha256 mismatch"), "{v}");
    // 4. Back to the first bundle.
    std::fs::rename(maps.join("lund"), &bad).unwrap();
    std::fs::rename(&v1_parked, maps.join("lund")).unwrap();
    let (v, after, before) = do_reload(true).await;
    assert_eq!(v["generation"], 4, "{v}");
    swaps.push(Swap { generation: 4, version: v1.clone(), after, before });
    tokio::time::sleep(pause).await;
    stop.store(true, Ordering::SeqCst);
    for c in clients {
        c.await.unwrap();
    }
    let elapsed = t_start.elapsed();

    let failures = std::mem::take(&mut *failures.lock().unwrap());
    assert!(failures.is_empty(), "{} requests failed across reloads: {failures:?}", failures.len());
    let answers = std::mem::take(&mut *answers.lock().unwrap());
    let mut per_generation = [0usize; 5];
    for a in answers.iter() {
        let i = swaps.iter().position(|s| s.generation == a.generation).unwrap_or_else(|| panic!("unknown generation: {a:?}"));
        let s = &swaps[i];
        assert_eq!(a.version, s.version, "generation {} answered with another version: {a:?}", s.generation);
        // Live at some moment of the request: swapped in before it ended, not yet replaced when it began.
        assert!(s.after <= a.done, "{a:?} answered by generation {} before that reload began", s.generation);
        if let Some(next) = swaps.get(i + 1) {
            assert!(a.sent <= next.before, "{a:?} answered by generation {} after generation {} was live", s.generation, next.generation);
        }
        per_generation[a.generation as usize] += 1;
    }
    // Under load: requests were running during every reload (between its request and answer).
    for s in &swaps[1..] {
        let during = answers.iter().filter(|a| a.sent < s.before && a.done > s.after).count();
        assert!(during > 0, "no request ran during the reload to generation {}", s.generation);
    }
    eprintln!("{} answers in {elapsed:?} by generation {:?}", answers.len(), &per_generation[1..]);
    for how in ["multipart", "json", "grpc"] {
        assert!(answers.iter().any(|a| a.how == how), "no {how} answer");
    }
    assert!(per_generation[3] > 0, "no request was answered by the second version");
    let m = metrics(&srv).await;
    assert_eq!(metric_value(&m, "sensloc_map_generation"), Some(4.0), "{m}");
    assert_eq!(metric_value(&m, "sensloc_map_reloads_total{outcome=\"ok\"}"), Some(3.0), "{m}");
    assert_eq!(metric_value(&m, "sensloc_map_reloads_total{outcome=\"failed\"}"), Some(1.0), "{m}");
    srv.shutdown().await;
}

/// The admin route takes admin keys only: no key 401, a user key 403, an admin key 200; and
/// with no admin keys configured it is disabled (403 saying how to enable it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_route_needs_an_admin_key() {
    let mut cfg = common::server_config(demo_bundle());
    cfg.api_keys = ApiKeys::parse(&format!("app {USER_KEY}")).unwrap();
    cfg.admin_keys = ApiKeys::parse(&format!("ops {ADMIN_KEY}")).unwrap();
    let (srv, _) = start_over(cfg.clone(), false).await;
    let http = reqwest::Client::new();
    let (code, v) = reload(&http, &srv, None).await;
    assert_eq!(code, 401, "{v}");
    let (code, v) = reload(&http, &srv, Some("not-a-key-0123456789")).await;
    assert_eq!(code, 401, "{v}");
    let (code, v) = reload(&http, &srv, Some(USER_KEY)).await;
    assert_eq!(code, 403, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("not an admin key"), "{v}");
    // An admin key is not a user key either.
    let r = http.get(format!("http://{}/v1/maps", srv.http_addr)).bearer_auth(ADMIN_KEY).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let (code, v) = reload(&http, &srv, Some(ADMIN_KEY)).await;
    assert_eq!(code, 200, "{v}");
    assert_eq!(v["generation"], 2, "{v}");
    srv.shutdown().await;

    // A key in both files is a configuration error.
    let dir = tempfile::tempdir().unwrap();
    let (u, a) = (dir.path().join("users"), dir.path().join("admins"));
    std::fs::write(&u, format!("app {USER_KEY}\n")).unwrap();
    std::fs::write(&a, format!("ops {USER_KEY}\n")).unwrap();
    let s = server::ServeSettings { api_keys_file: Some(u), admin_keys_file: Some(a), ..Default::default() };
    let e = s.resolve().unwrap_err().to_string();
    assert!(e.contains("admin_keys_file"), "{e}");

    cfg.admin_keys = ApiKeys::disabled();
    let (srv, _) = start_over(cfg, false).await;
    let (code, v) = reload(&http, &srv, Some(ADMIN_KEY)).await;
    assert_eq!(code, 403, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("--admin-keys-file"), "{v}");
    srv.shutdown().await;
}

fn frame(q: &DemoQuery, first: bool) -> pb::LocalizeRequest {
    if first {
        convert::metadata_to_proto(q.image.clone(), &q.request).unwrap()
    } else {
        pb::LocalizeRequest { image: q.image.clone(), ..Default::default() }
    }
}

/// A panic inside one request's pipeline (the test-only fault hook) is a 500 / INTERNAL for
/// that request only, over HTTP, unary gRPC and a gRPC stream; the next request succeeds, the
/// admission slot is given back, and `sensloc_panics_total` counts each.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_request_is_a_500_and_the_server_keeps_serving() {
    let mut cfg = common::server_config(demo_bundle());
    // One slot: a leaked permit would turn the next request into a 429.
    cfg.limits.max_in_flight = 1;
    let (srv, switch) = start_over(cfg, true).await;
    let switch = switch.unwrap();
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let q = &queries()[0];

    switch.panic_next(1);
    let (s, v) = c.multipart(q).await.unwrap();
    assert_eq!(s, 500, "{v}");
    assert_eq!(v["error"]["kind"], "internal", "{v}");
    assert!(!v["error"]["message"].as_str().unwrap().contains("injected"), "panic details stay in the log: {v}");
    let (s, v) = c.multipart(q).await.unwrap();
    assert_eq!(s, 200, "the next request after a panic: {v}");

    switch.panic_next(1);
    let e = c.grpc(q).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal, "{e}");
    c.grpc(q).await.expect("the next gRPC request after a panic");

    // In a stream: the panicking frame gets an INTERNAL frame error, the stream goes on.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut out = c.grpc.clone().localize_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    tx.send(frame(q, true)).await.unwrap();
    let r0 = out.message().await.unwrap().unwrap();
    assert!(matches!(r0.outcome, Some(pb::stream_result::Outcome::Result(_))), "{r0:?}");
    switch.panic_next(1);
    tx.send(frame(q, false)).await.unwrap();
    let r1 = out.message().await.unwrap().unwrap();
    match r1.outcome {
        Some(pb::stream_result::Outcome::Error(e)) => assert_eq!(e.code, "INTERNAL", "{e:?}"),
        other => panic!("frame 1 should have failed: {other:?}"),
    }
    tx.send(frame(q, false)).await.unwrap();
    let r2 = out.message().await.unwrap().unwrap();
    assert!(matches!(r2.outcome, Some(pb::stream_result::Outcome::Result(_))), "{r2:?}");
    drop(tx);
    assert!(out.message().await.unwrap().is_none());

    // A panic in an async handler (here: listing the maps) is caught too, on both listeners.
    switch.panic_next_listing(1);
    let r = reqwest::get(format!("http://{}/v1/maps", srv.http_addr)).await.unwrap();
    assert_eq!(r.status(), 500);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["error"]["kind"], "internal", "{v}");
    let r = reqwest::get(format!("http://{}/v1/maps", srv.http_addr)).await.unwrap();
    assert_eq!(r.status(), 200);
    switch.panic_next_listing(1);
    let e = c.grpc.clone().list_maps(pb::ListMapsRequest {}).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal, "{e}");
    let maps = c.grpc.clone().list_maps(pb::ListMapsRequest {}).await.expect("ListMaps after a panic").into_inner();
    assert_eq!(maps.maps.len(), 1);

    let m = metrics(&srv).await;
    assert_eq!(metric_value(&m, "sensloc_panics_total"), Some(5.0), "{m}");
    assert_eq!(metric_value(&m, "sensloc_in_flight_localizations"), Some(0.0), "{m}");
    let (code, _) = get_json(format!("http://{}/readyz", srv.http_addr)).await;
    assert_eq!(code, 200);
    srv.shutdown().await;
}

/// SIGHUP to the real `sensloc serve`: a good bundle set is swapped in (a new generation and
/// version in the answers); a damaged one is refused and the serving set stays.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sighup_reloads_the_maps_of_the_real_binary() {
    let tmp = tempfile::tempdir().unwrap();
    let maps = tmp.path().join("maps");
    copy_bundle(&maps.join("lund"));
    let v2 = tmp.path().join("v2");
    copy_bundle(&v2);
    edit_manifest(&v2, |m| m["build"]["tool"] = "sensloc 0.1.0 (rebuilt)".into());
    let (mut child, rx) = common::spawn_serve(&maps, &["--drain-timeout-s", "10"]);
    let wait_line = |prefix: &str| -> String {
        loop {
            let line = rx.recv_timeout(Duration::from_secs(120)).unwrap_or_else(|_| panic!("no {prefix:?} line"));
            if line.starts_with(prefix) {
                return line;
            }
        }
    };
    let listening = wait_line("sensloc listening");
    let addr = |key: &str| -> std::net::SocketAddr { listening.split_whitespace().find_map(|w| w.strip_prefix(key)).unwrap().parse().unwrap() };
    let (http_addr, grpc_addr) = (addr("http="), addr("grpc="));
    wait_line("sensloc ready");
    let c = Client::connect(http_addr, grpc_addr).await.unwrap();
    let pid = child.id().to_string();
    let signal = |sig: &str| assert!(Command::new("kill").args([sig, &pid]).status().unwrap().success());
    let answer = || async {
        let (s, v) = c.multipart(&queries()[0]).await.unwrap();
        assert_eq!(s, 200, "{v}");
        (v["map_generation"].as_u64().unwrap(), v["map_version"].as_str().unwrap().to_string())
    };
    let (g1, v1) = answer().await;
    assert_eq!(g1, 1);

    std::fs::rename(maps.join("lund"), tmp.path().join("v1")).unwrap();
    std::fs::rename(&v2, maps.join("lund")).unwrap();
    signal("-HUP");
    assert_eq!(wait_line("sensloc reload"), "sensloc reloaded generation=2");
    let (g2, version2) = answer().await;
    assert_eq!(g2, 2);
    assert_ne!(version2, v1);

    // Moved into place, never rewritten in place: the serving set maps its files.
    let bad = tmp.path().join("bad");
    copy_bundle(&bad);
    flip_byte(&bad.join("points.safetensors"));
    std::fs::rename(maps.join("lund"), tmp.path().join("v2-parked")).unwrap();
    std::fs::rename(&bad, maps.join("lund")).unwrap();
    signal("-HUP");
    assert_eq!(wait_line("sensloc reload"), "sensloc reload failed");
    assert_eq!(answer().await, (2, version2), "a failed reload must keep the serving set");

    signal("-TERM");
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
}
