//! SIGTERM in the middle of a load, against the real `sensloc serve` binary.
//! Requests in flight finish; new connections are refused at once; open gRPC streams are told
//! to close (the stream ends with UNAVAILABLE, and the HTTP/2 connection gets a GOAWAY); the
//! process exits 0 within the drain timeout.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use sensloc::client::Client;
use sensloc::server::proto::v1 as pb;
use sensloc::server::convert;

mod common;
use common::{queries, root, serve_command};

/// Kills the server if the test fails half-way.
struct Server(Child);
impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn wait_line(rx: &mpsc::Receiver<String>, prefix: &str) -> String {
    let t0 = Instant::now();
    loop {
        let left = Duration::from_secs(120).saturating_sub(t0.elapsed());
        let line = rx.recv_timeout(left).unwrap_or_else(|_| panic!("no {prefix:?} line from serve"));
        if line.starts_with(prefix) {
            return line;
        }
    }
}

const DRAIN_TIMEOUT_S: f64 = 15.0;
const NOT_STARTED: u64 = u64::MAX;

/// One finished load request: when it was sent and answered, and whether it succeeded.
struct Outcome {
    sent: Instant,
    done: Instant,
    result: Result<(), String>,
}

async fn refused(addr: SocketAddr) -> bool {
    matches!(tokio::net::TcpStream::connect(addr).await, Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_mid_load_finishes_in_flight_refuses_new_connections_and_closes_streams() {
    let mut child = serve_command(&root().join("maps/lund"))
        .args(["--drain-timeout-s", &DRAIN_TIMEOUT_S.to_string()])
        // Room for every client at once: the production default (CPUs + 1) would shed some with 429.
        .args(["--max-in-flight", "16"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut child = Server(child);
    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let listening = wait_line(&rx, "sensloc listening");
    let addr = |key: &str| -> SocketAddr { listening.split_whitespace().find_map(|w| w.strip_prefix(key)).unwrap().parse().unwrap() };
    let (http_addr, grpc_addr) = (addr("http="), addr("grpc="));
    wait_line(&rx, "sensloc ready");

    // An open gRPC stream: one frame answered, then idle (the phone between frames).
    let streamer = Client::connect(http_addr, grpc_addr).await.unwrap();
    let (frames, frames_rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(2);
    let mut results =
        streamer.grpc.clone().localize_stream(tokio_stream::wrappers::ReceiverStream::new(frames_rx)).await.unwrap().into_inner();
    frames.send(convert::metadata_to_proto(queries()[0].image.clone(), &queries()[0].request).unwrap()).await.unwrap();
    let first = results.message().await.unwrap().expect("frame 0 answered");
    assert!(matches!(first.outcome, Some(pb::stream_result::Outcome::Result(_))), "{first:?}");

    // An idle raw HTTP/2 connection to the gRPC port, to see the GOAWAY itself.
    let tcp = tokio::net::TcpStream::connect(grpc_addr).await.unwrap();
    let (mut h2_send, h2_conn) = h2::client::handshake(tcp).await.unwrap();
    let h2_conn = tokio::spawn(h2_conn);

    // The load: three HTTP clients and one unary gRPC client, each on its own connections.
    let t0 = Instant::now();
    let stop = Arc::new(AtomicBool::new(false));
    let outcomes: Arc<Mutex<Vec<Outcome>>> = Arc::default();
    let mut current = Vec::new();
    let mut clients = Vec::new();
    for k in 0..4 {
        let c = Client::connect(http_addr, grpc_addr).await.unwrap();
        let started = Arc::new(AtomicU64::new(NOT_STARTED));
        current.push(started.clone());
        let (stop, outcomes) = (stop.clone(), outcomes.clone());
        clients.push(tokio::spawn(async move {
            let mut i = k;
            while !stop.load(Ordering::SeqCst) {
                let q = &queries()[i % queries().len()];
                i += 1;
                let sent = Instant::now();
                started.store(sent.duration_since(t0).as_micros() as u64, Ordering::SeqCst);
                let result = if k == 3 {
                    c.grpc(q).await.map(|_| ()).map_err(|s| format!("gRPC {s}"))
                } else {
                    match c.multipart(q).await {
                        Ok((200, _)) => Ok(()),
                        Ok((s, v)) => Err(format!("HTTP {s}: {v}")),
                        Err(e) => Err(format!("HTTP {e:#}")),
                    }
                };
                started.store(NOT_STARTED, Ordering::SeqCst);
                outcomes.lock().unwrap().push(Outcome { sent, done: Instant::now(), result });
            }
        }));
    }

    // Mid-load: every client has had a request in the server for at least 30 ms, so each is
    // surely in flight (read by the server), not racing the signal on the wire.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let settle = Instant::now();
    loop {
        let now = t0.elapsed().as_micros() as u64;
        let all_busy = current.iter().all(|s| {
            let v = s.load(Ordering::SeqCst);
            v != NOT_STARTED && now.saturating_sub(v) >= 30_000
        });
        if all_busy || settle.elapsed() > Duration::from_secs(5) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    stop.store(true, Ordering::SeqCst);
    let t_sig = Instant::now();
    let pid = child.0.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());

    // New connections are refused once shutdown has begun (both listeners closed).
    let mut t_refused = None;
    while t_sig.elapsed() < Duration::from_secs(2) {
        if refused(http_addr).await && refused(grpc_addr).await {
            t_refused = Some(Instant::now());
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let t_refused = t_refused.expect("new connections were still accepted 2 s after SIGTERM");

    // The open stream is told to close: it ends with UNAVAILABLE, asking to reconnect.
    let end = tokio::time::timeout(Duration::from_secs(5), results.message()).await.expect("the stream was not closed");
    let status = end.expect_err("the stream should end with a status");
    assert_eq!(status.code(), tonic::Code::Unavailable, "{status}");
    assert!(status.message().contains("shutting down"), "{status}");
    let t_stream_closed = Instant::now();
    drop(frames);
    // The idle HTTP/2 connection gets a GOAWAY and closes cleanly.
    let conn = tokio::time::timeout(Duration::from_secs(5), h2_conn).await.expect("the HTTP/2 connection stayed open").unwrap();
    assert!(conn.is_ok(), "the HTTP/2 connection ended with an error instead of a GOAWAY: {conn:?}");
    let e = std::future::poll_fn(|cx| h2_send.poll_ready(cx)).await.expect_err("a closed connection cannot take new streams");
    assert!(e.is_go_away(), "expected GOAWAY, got {e:?}");

    for c in clients {
        c.await.unwrap();
    }
    let outcomes = std::mem::take(&mut *outcomes.lock().unwrap());
    let in_flight: Vec<&Outcome> = outcomes.iter().filter(|o| o.sent < t_sig && o.done > t_sig).collect();
    let failed: Vec<&String> = outcomes.iter().filter_map(|o| o.result.as_ref().err()).collect();
    assert!(failed.is_empty(), "{} of {} requests failed: {failed:?}", failed.len(), outcomes.len());
    assert!(in_flight.len() >= 3, "only {} requests were in flight at SIGTERM", in_flight.len());
    let last_done = in_flight.iter().map(|o| o.done).max().unwrap();
    assert!(last_done > t_refused, "no in-flight request was still running when new connections were refused");

    let t_exit = loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            assert!(s.success(), "exit status {s}");
            break Instant::now();
        }
        assert!(t_sig.elapsed() < Duration::from_secs_f64(DRAIN_TIMEOUT_S), "serve did not exit within the drain timeout");
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert_eq!(wait_line(&rx, "sensloc stopped"), "sensloc stopped drained=true");
    eprintln!(
        "{} requests, {} in flight at SIGTERM, all OK; refused after {:?}, stream closed after {:?}, last in-flight answer after {:?}, exit after {:?}",
        outcomes.len(),
        in_flight.len(),
        t_refused - t_sig,
        t_stream_closed - t_sig,
        last_done - t_sig,
        t_exit - t_sig
    );
}
