//! Hostile and careless clients and operators, against real servers on loopback: connections
//! that trickle headers, uploads that stall, idle streams, SIGTERM with watchers and idle
//! connections open, and map files changed under a running server.

use std::io::Write as _;
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use sensloc::client::Client;
use sensloc::server::auth::ApiKeys;
use sensloc::server::proto::v1 as pb;
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::TcpStream;

mod common;
use common::{maps_dir, queries, root, start_with, MP};

fn vm_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: f64 = s.lines().find_map(|l| l.strip_prefix("VmRSS:")).unwrap().trim().trim_end_matches("kB").trim().parse().unwrap();
    kb / 1024.0
}

/// Reads until the peer closes; the time it took and the first line it sent (if any).
async fn read_until_closed(mut s: TcpStream, limit: Duration) -> (Option<Duration>, String) {
    let t = Instant::now();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(limit.saturating_sub(t.elapsed()), s.read(&mut buf)).await {
            Err(_) => return (None, String::from_utf8_lossy(&got).lines().next().unwrap_or("").to_string()),
            Ok(Ok(0)) | Ok(Err(_)) => return (Some(t.elapsed()), String::from_utf8_lossy(&got).lines().next().unwrap_or("").to_string()),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

/// 200 connections trickling their headers at 1 byte/s: each is closed by the header timeout,
/// and a normal localization is answered within 1 s (or twice its own time) throughout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_headers_are_cut_at_the_header_timeout_and_others_are_served() {
    const HEADER_TIMEOUT: Duration = Duration::from_secs(2);
    let mut cfg = common::server_config(maps_dir());
    cfg.conn.header_read_timeout = HEADER_TIMEOUT;
    let srv = start_with(cfg).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let q = &queries()[0];
    c.multipart(q).await.unwrap();
    // The same query's time before the slow connections, on this machine under its current load
    // (the other tests of this file run beside it).
    let mut alone = Duration::ZERO;
    for _ in 0..3 {
        let t = Instant::now();
        c.multipart(q).await.unwrap();
        alone = alone.max(t.elapsed());
    }

    let mut slow = Vec::new();
    for _ in 0..200 {
        let addr = srv.http_addr;
        slow.push(tokio::spawn(async move {
            let s = TcpStream::connect(addr).await.unwrap();
            let (mut r, mut w) = s.into_split();
            let t = Instant::now();
            let trickle = async {
                for b in b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n".iter() {
                    if w.write_all(&[*b]).await.is_err() {
                        return;
                    }
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            };
            let mut buf = [0u8; 256];
            let closed = async {
                loop {
                    match r.read(&mut buf).await {
                        Ok(0) | Err(_) => return t.elapsed(),
                        Ok(_) => {}
                    }
                }
            };
            tokio::select! {
                d = closed => Some(d),
                _ = async { trickle.await; tokio::time::sleep(Duration::from_secs(30)).await } => None,
            }
        }));
    }
    // Normal traffic meanwhile.
    let t0 = Instant::now();
    let mut worst = Duration::ZERO;
    while t0.elapsed() < HEADER_TIMEOUT + Duration::from_secs(1) {
        let t = Instant::now();
        let (s, v) = c.multipart(q).await.unwrap();
        assert_eq!(s, 200, "{v}");
        worst = worst.max(t.elapsed());
    }
    let mut closed_after = Vec::new();
    for t in slow {
        closed_after.push(t.await.unwrap().expect("a slow connection was never closed"));
    }
    let latest = closed_after.iter().max().unwrap();
    eprintln!("200 slow connections closed after at most {latest:?}; slowest normal localization {worst:?} ({alone:?} before them)");
    assert!(*latest <= HEADER_TIMEOUT + Duration::from_millis(500), "a slow connection stayed open {latest:?}");
    // 1 s, or twice the query's own time where the machine is slower than that: requests held
    // behind the slow connections would wait for their header timeout instead.
    let bound = Duration::from_secs(1).max(alone * 2);
    assert!(worst < bound, "a normal localization took {worst:?} beside the slow connections ({alone:?} before them; bound {bound:?})");
    srv.shutdown().await;
}

/// 50 uploads that announce 19 MiB and stall: memory stays under idle + the upload budget,
/// uploads past the budget get 429 at once, and every one is closed by the body deadline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_uploads_hold_no_more_than_the_budget_and_are_closed_at_the_body_deadline() {
    const BODY_TIMEOUT: Duration = Duration::from_secs(2);
    const CAP: usize = 64 << 20;
    let mut cfg = common::server_config(maps_dir());
    cfg.limits.body_read_timeout = BODY_TIMEOUT;
    cfg.limits.max_upload_bytes = CAP;
    let srv = start_with(cfg).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    c.multipart(&queries()[0]).await.unwrap();
    let idle = vm_rss_mib();

    let announced = 19 << 20;
    let head = format!(
        "POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: {MP}\r\nContent-Length: {announced}\r\n\r\n"
    );
    let mut uploads = Vec::new();
    for _ in 0..50 {
        let (addr, head) = (srv.http_addr, head.clone());
        uploads.push(tokio::spawn(async move {
            let mut s = TcpStream::connect(addr).await.unwrap();
            s.write_all(head.as_bytes()).await.unwrap();
            s.write_all(&[b'x'; 1024]).await.unwrap();
            read_until_closed(s, BODY_TIMEOUT + Duration::from_secs(5)).await
        }));
    }
    let mut peak = idle;
    while uploads.iter().any(|u| !u.is_finished()) {
        peak = peak.max(vm_rss_mib());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut statuses = std::collections::BTreeMap::<String, usize>::new();
    let mut latest = Duration::ZERO;
    for u in uploads {
        let (closed, status) = u.await.unwrap();
        let closed = closed.expect("a stalled upload was never closed");
        latest = latest.max(closed);
        *statuses.entry(status.split_whitespace().nth(1).unwrap_or("none").to_string()).or_default() += 1;
    }
    let cap_mib = (CAP >> 20) as f64;
    eprintln!("50 stalled 19 MiB uploads: RSS idle {idle:.0} MiB, peak {peak:.0} MiB (cap {cap_mib} MiB); statuses {statuses:?}; all closed within {latest:?}");
    assert!(peak < idle + cap_mib, "RSS {peak:.0} MiB ≥ idle {idle:.0} + cap {cap_mib} MiB");
    assert!(latest <= BODY_TIMEOUT + Duration::from_millis(500), "an upload stayed open {latest:?}");
    // 64 MiB holds three 19 MiB bodies: those wait for the deadline (408), the rest are refused.
    assert_eq!(statuses.get("408"), Some(&3), "{statuses:?}");
    assert_eq!(statuses.get("429"), Some(&47), "{statuses:?}");
    assert_eq!(srv.core.uploads.used(), 0, "the budget is given back");
    let (s, v) = c.multipart(&queries()[0]).await.unwrap();
    assert_eq!(s, 200, "after the stalled uploads: {v}");
    srv.shutdown().await;
}

/// A stream opened without `grpc-timeout` lives past the default deadline: that bounds each
/// frame, not an AR session that streams for minutes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_without_grpc_timeout_outlives_the_default_deadline() {
    let mut cfg = common::server_config(maps_dir());
    cfg.limits.default_deadline = Duration::from_secs(2);
    let srv = start_with(cfg).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let q = &queries()[0];
    let frame = sensloc::server::convert::metadata_to_proto(q.image.clone(), &q.request).unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
    let mut out = c.grpc.clone().localize_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let t0 = Instant::now();
    // The second frame is sent after the 2 s default has passed since the stream opened.
    for (i, sent_at) in [Duration::ZERO, Duration::from_millis(2500)].into_iter().enumerate() {
        tokio::time::sleep(sent_at.saturating_sub(t0.elapsed())).await;
        tx.send(frame.clone()).await.unwrap();
        let r = out.message().await.unwrap_or_else(|e| panic!("frame {i} at {:?}: {e}", t0.elapsed())).expect("a result");
        match r.outcome.unwrap() {
            pb::stream_result::Outcome::Result(res) => assert_eq!(res.status, pb::Status::Localized as i32, "frame {i}"),
            pb::stream_result::Outcome::Error(e) => panic!("frame {i} at {:?}: {e:?}", t0.elapsed()),
        }
    }
    drop(tx);
    assert!(out.message().await.unwrap().is_none(), "the stream ends when the client closes it");
    srv.shutdown().await;
}

/// Sends `LocalizeStream` through hyper directly (no tonic client deadline) with `grpc-timeout`
/// and no frame: the server ends it with DEADLINE_EXCEEDED at the deadline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_stream_ends_at_its_grpc_timeout_and_at_the_idle_timeout() {
    let mut cfg = common::server_config(maps_dir());
    cfg.limits.stream_idle_timeout = Duration::from_secs(2);
    let srv = start_with(cfg).await;
    let mut long_idle = common::server_config(maps_dir());
    long_idle.limits.stream_idle_timeout = Duration::from_secs(60);
    let srv_deadline_only = start_with(long_idle).await;
    let open = |addr: SocketAddr, timeout: Option<&'static str>| async move {
        {
            let http = hyper_util::client::legacy::Client::builder(hyper_util::rt::TokioExecutor::new())
                .http2_only(true)
                .build_http::<tonic::body::Body>();
            let uri: http::Uri = format!("http://{addr}").parse().unwrap();
            let mut client = pb::localization_client::LocalizationClient::with_origin(http, uri);
            let (_frames, rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
            let mut r = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
            if let Some(t) = timeout {
                r.metadata_mut().insert("grpc-timeout", t.parse().unwrap());
            }
            let t0 = Instant::now();
            let mut results = client.localize_stream(r).await.unwrap().into_inner();
            let end = results.message().await;
            (t0.elapsed(), end)
        }
    };
    // The client's deadline alone (the idle timeout raised past it), then the idle timeout alone.
    let (took, end) = open(srv_deadline_only.grpc_addr, Some("5S")).await;
    let e = end.expect_err("an idle stream with grpc-timeout 5S produced a message");
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "{e}");
    assert!(took >= Duration::from_secs(5) && took < Duration::from_secs(6), "ended after {took:?}");
    let (took, end) = open(srv.grpc_addr, None).await;
    let e = end.expect_err("an idle stream produced a message");
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "{e}");
    assert!(e.message().contains("stream_idle_timeout_s"), "{e}");
    assert!(took >= Duration::from_secs(2) && took < Duration::from_millis(2500), "ended after {took:?}");
    srv.shutdown().await;
    srv_deadline_only.shutdown().await;
}

fn copy_bundle(to: &Path) {
    sensloc::map::bundle::copy_bundle(&maps_dir(), to).unwrap();
}

/// Writing over a served bundle's arrays in place, then truncating one, changes no answer and
/// crashes nothing; a reload then refuses the damaged bundle, keeps serving the old set, and
/// says so in /readyz and /v1/maps.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn maps_changed_on_disk_change_no_answer() {
    const ADMIN_KEY: &str = "admin-key-for-the-disk-test-0123456789";
    let dir = tempfile::tempdir().unwrap();
    let bundle = dir.path().join("lund");
    copy_bundle(&bundle);
    let mut cfg = common::server_config(dir.path());
    cfg.admin_keys = ApiKeys::parse(&format!("ops {ADMIN_KEY}")).unwrap();
    let engine = {
        let d = dir.path().to_path_buf();
        tokio::task::spawn_blocking(move || sensloc::server::engine::localizer_engine(&d, Default::default())).await.unwrap().unwrap()
    };
    let srv = sensloc::server::start(cfg, Box::new(move || Ok(engine))).await.unwrap();
    srv.wait_ready(Duration::from_secs(60)).await.unwrap();
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let q = &queries()[0];
    let answer = || async {
        let (s, v) = c.multipart(q).await.unwrap();
        assert_eq!(s, 200, "{v}");
        (v["cam_from_world"].clone(), v["map_version"].clone(), v["map_generation"].clone())
    };
    let before = answer().await;
    assert!(before.0.is_object(), "{before:?}");

    // In place (same inode), as a careless `cp` or an editor would: every point moved.
    let points = bundle.join("points.safetensors");
    let len = std::fs::metadata(&points).unwrap().len() as usize;
    let mut f = std::fs::OpenOptions::new().write(true).open(&points).unwrap();
    f.write_all(&vec![0x41u8; len]).unwrap();
    drop(f);
    assert_eq!(answer().await, before, "an in-place write changed the answer");

    // Truncated under the server: no SIGBUS, the same answer.
    std::fs::OpenOptions::new().write(true).open(&points).unwrap().set_len(1000).unwrap();
    assert_eq!(answer().await, before, "a truncation changed the answer");

    // A reload now refuses the damaged bundle and keeps the old set.
    let http = reqwest::Client::new();
    let r = http
        .post(format!("http://{}/v1/admin/maps/reload", srv.http_addr))
        .bearer_auth(ADMIN_KEY)
        .send()
        .await
        .unwrap();
    let code = r.status().as_u16();
    let v: serde_json::Value = r.json().await.unwrap();
    assert!((400..500).contains(&code), "reload of a truncated bundle: {code} {v}");
    assert_eq!(answer().await, before, "after the refused reload");
    let r = http.get(format!("http://{}/readyz", srv.http_addr)).send().await.unwrap();
    assert_eq!(r.status(), 200, "the old set still serves, so still ready");
    let v: serde_json::Value = r.json().await.unwrap();
    let why = v["last_reload_failure"]["error"].as_str().unwrap_or_else(|| panic!("/readyz hides the failed reload: {v}"));
    assert!(why.contains("points.safetensors"), "{v}");
    assert_eq!(v["last_reload_failure"]["kept_generation"], before.2, "{v}");
    let maps: serde_json::Value = c.http.get(format!("{}/v1/maps", c.base)).send().await.unwrap().json().await.unwrap();
    assert!(maps["last_reload_failure"]["error"].as_str().is_some_and(|e| e.contains("points.safetensors")), "{maps}");
    let listed = c.grpc.clone().list_maps(pb::ListMapsRequest {}).await.unwrap().into_inner();
    assert!(listed.last_reload_failure.is_some_and(|f| f.error.contains("points.safetensors")));
    srv.shutdown().await;
}

/// SIGTERM to the real binary with an open Health/Watch stream, an idle LocalizeStream, a
/// half-sent request and an idle keep-alive connection beside one localization in flight: the
/// localization completes, the watcher sees NOT_SERVING and its stream ends, and the process
/// exits 0 within 2 s of the localization's answer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_with_watchers_and_idle_connections_exits_0_soon_after_the_last_answer() {
    let (mut child, rx) = common::spawn_serve(&root().join("maps/lund"), &["--drain-timeout-s", "30"]);
    let wait_line = |prefix: &str| loop {
        let line = rx.recv_timeout(Duration::from_secs(120)).unwrap_or_else(|_| panic!("no {prefix:?} line"));
        if line.starts_with(prefix) {
            break line;
        }
    };
    let listening = wait_line("sensloc listening");
    let addr = |key: &str| -> SocketAddr { listening.split_whitespace().find_map(|w| w.strip_prefix(key)).unwrap().parse().unwrap() };
    let (http_addr, grpc_addr) = (addr("http="), addr("grpc="));
    wait_line("sensloc ready");
    let c = Client::connect(http_addr, grpc_addr).await.unwrap();

    // A health watcher, as client-side health checking keeps one.
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{grpc_addr}")).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut watch = health.watch(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.unwrap().into_inner();
    let first = watch.message().await.unwrap().unwrap();
    assert_eq!(first.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    // An idle LocalizeStream (opened, no frame yet).
    let (_frames, frames_rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
    let mut idle_stream =
        c.grpc.clone().localize_stream(tokio_stream::wrappers::ReceiverStream::new(frames_rx)).await.unwrap().into_inner();
    // A half-sent request and an idle keep-alive connection.
    let mut half = TcpStream::connect(http_addr).await.unwrap();
    half.write_all(b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Le").await.unwrap();
    let mut keep = TcpStream::connect(http_addr).await.unwrap();
    keep.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut buf = [0u8; 1024];
    assert!(keep.read(&mut buf).await.unwrap() > 0);
    // One localization in flight at SIGTERM.
    let q = queries()[0].clone();
    let c2 = Client::connect(http_addr, grpc_addr).await.unwrap();
    let in_flight = tokio::spawn(async move {
        let r = c2.multipart(&q).await;
        (r, Instant::now())
    });
    tokio::time::sleep(Duration::from_millis(30)).await;
    let term = Instant::now();
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };

    let (answered, answered_at) = in_flight.await.unwrap();
    let (status, v) = answered.unwrap();
    assert_eq!(status, 200, "the localization in flight at SIGTERM: {v}");
    let exit = tokio::task::spawn_blocking(move || {
        let t = Instant::now();
        loop {
            if let Some(s) = child.try_wait().unwrap() {
                return (s, Instant::now());
            }
            if t.elapsed() > Duration::from_secs(40) {
                let _ = child.kill();
                panic!("serve did not exit");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    })
    .await
    .unwrap();
    let (status, exited_at) = exit;
    let after_answer = exited_at.saturating_duration_since(answered_at);
    eprintln!("SIGTERM → exit {:?} ({status}); {after_answer:?} after the last answer", exited_at - term);
    assert!(status.success(), "exit status {status}");
    assert!(wait_line("sensloc stopped").contains("drained=true"));
    assert!(after_answer < Duration::from_secs(2), "exit {after_answer:?} after the last answer");
    // The watcher saw the drain and its stream ended; the idle stream was told to reconnect.
    let mut statuses = Vec::new();
    while let Ok(Some(m)) = watch.message().await {
        statuses.push(m.status);
    }
    assert_eq!(statuses.last(), Some(&(tonic_health::pb::health_check_response::ServingStatus::NotServing as i32)), "{statuses:?}");
    let e = idle_stream.message().await.expect_err("the idle stream ended without a status");
    assert_eq!(e.code(), tonic::Code::Unavailable, "{e}");
}

/// An HTTP/2 connection with nothing in flight is closed (GOAWAY) at the idle timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_http2_connection_is_closed_at_the_idle_timeout() {
    let mut cfg = common::server_config(maps_dir());
    cfg.conn.idle_timeout = Duration::from_secs(1);
    let srv = start_with(cfg).await;
    let tcp = TcpStream::connect(srv.grpc_addr).await.unwrap();
    let (_send, conn) = h2::client::handshake(tcp).await.unwrap();
    let t = Instant::now();
    let ended = tokio::time::timeout(Duration::from_secs(10), conn).await.expect("the idle HTTP/2 connection was never closed");
    eprintln!("idle HTTP/2 connection closed after {:?}: {ended:?}", t.elapsed());
    assert!(t.elapsed() >= Duration::from_secs(1) && t.elapsed() < Duration::from_secs(2), "closed after {:?}", t.elapsed());
    srv.shutdown().await;
}

/// During the shutdown delay the server still accepts and answers, and /readyz says draining
/// (503), so that a load balancer sees the drain; then the listeners close.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readyz_shows_draining_during_the_shutdown_delay() {
    let mut cfg = common::server_config(maps_dir());
    cfg.shutdown_delay = Duration::from_millis(1500);
    let srv = std::sync::Arc::new(start_with(cfg).await);
    let http = reqwest::Client::new();
    let url = format!("http://{}/readyz", srv.http_addr);
    assert_eq!(http.get(&url).send().await.unwrap().status(), 200);
    let s = srv.clone();
    let t = Instant::now();
    let begin = tokio::spawn(async move { s.begin_shutdown().await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    // A fresh connection during the delay.
    let r = reqwest::Client::new().get(&url).send().await.expect("a connection during the shutdown delay");
    assert_eq!(r.status(), 503);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["phase"], "draining", "{v}");
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let (code, v) = c.multipart(&queries()[0]).await.unwrap();
    assert_eq!(code, 200, "a localization during the shutdown delay: {v}");
    begin.await.unwrap();
    assert!(t.elapsed() >= Duration::from_millis(1500));
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(TcpStream::connect(srv.http_addr).await.is_err(), "still accepting after the delay");
}
