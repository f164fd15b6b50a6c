//! The accept loop and the limits on every connection, for both listeners (HTTP/1, HTTP/2 and
//! gRPC alike): hyper's connection builder directly, because `axum::serve` has no timeouts.
//!
//! - HTTP/1 headers must arrive within `header_read_timeout`. Hyper runs that timer whenever a
//!   connection waits for a request, so it also closes a silent or idle keep-alive connection.
//! - A connection with no request in flight for `idle_timeout` is closed (HTTP/2 gets a GOAWAY).
//! - HTTP/2 sends a PING every `h2_keepalive_interval` and closes the connection when one is
//!   not acknowledged within `h2_keepalive_timeout`.
//! - On shutdown: no new connections, a GOAWAY (HTTP/2) or `Connection: close` (HTTP/1) on every
//!   open one, and each closes as soon as it has no request in flight. A request still being
//!   sent (headers or a body not yet handed to a handler) is not in flight, so it does not hold
//!   the drain; streams end themselves (see `grpc`).
//!
//! "In flight" is from the request's arrival until its response body has been sent or dropped.

use std::convert::Infallible;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Body;
use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use tokio::sync::watch;
use tokio::time::Instant;
use tower_service::Service as _;

use super::PeerAddr;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConnLimits {
    pub header_read_timeout: Duration,
    pub idle_timeout: Duration,
    pub h2_keepalive_interval: Duration,
    pub h2_keepalive_timeout: Duration,
}

impl Default for ConnLimits {
    fn default() -> Self {
        use super::config::*;
        Self {
            header_read_timeout: Duration::from_secs_f64(DEFAULT_HEADER_READ_TIMEOUT_S),
            idle_timeout: Duration::from_secs_f64(DEFAULT_IDLE_TIMEOUT_S),
            h2_keepalive_interval: Duration::from_secs_f64(DEFAULT_H2_KEEPALIVE_INTERVAL_S),
            h2_keepalive_timeout: Duration::from_secs_f64(DEFAULT_H2_KEEPALIVE_TIMEOUT_S),
        }
    }
}

/// Requests in flight on one connection, and since when it has had none.
struct Activity {
    in_flight: AtomicUsize,
    idle_since: Mutex<Instant>,
}

impl Activity {
    fn new() -> Arc<Self> {
        Arc::new(Self { in_flight: AtomicUsize::new(0), idle_since: Mutex::new(Instant::now()) })
    }
    fn begin(self: &Arc<Self>) -> InFlight {
        self.in_flight.fetch_add(1, Ordering::AcqRel);
        InFlight(self.clone())
    }
    /// How long the connection has had nothing in flight; None while it has.
    fn idle_for(&self) -> Option<Duration> {
        let since = *self.idle_since.lock().unwrap_or_else(|p| p.into_inner());
        (self.in_flight.load(Ordering::Acquire) == 0).then(|| since.elapsed())
    }
}

/// One request in flight; dropped with its response body.
struct InFlight(Arc<Activity>);
impl Drop for InFlight {
    fn drop(&mut self) {
        if self.0.in_flight.fetch_sub(1, Ordering::AcqRel) == 1 {
            *self.0.idle_since.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
        }
    }
}

/// A response body that keeps its request counted in flight until it is done.
struct Counted {
    body: Body,
    _in_flight: InFlight,
}

impl http_body::Body for Counted {
    type Data = axum::body::Bytes;
    type Error = axum::Error;
    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }
    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }
    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

const CLOSING_TICK: Duration = Duration::from_millis(20);
/// How long a closing connection may stay after its GOAWAY and after its last response ended,
/// for those bytes to leave hyper's buffers.
const CLOSE_GRACE: Duration = Duration::from_millis(250);

fn builder(limits: &ConnLimits) -> hyper_util::server::conn::auto::Builder<TokioExecutor> {
    let mut b = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    b.http1().timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout);
    b.http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(limits.h2_keepalive_interval)
        .keep_alive_timeout(limits.h2_keepalive_timeout);
    b
}

/// Serves `app` on `listener` until `stop` turns true, then drains as described above.
pub async fn serve<L>(mut listener: L, app: axum::Router, limits: ConnLimits, mut stop: watch::Receiver<bool>) -> std::io::Result<()>
where
    L: axum::serve::Listener<Addr = SocketAddr>,
{
    let builder = Arc::new(builder(&limits));
    let mut conns = tokio::task::JoinSet::new();
    loop {
        let (io, peer) = tokio::select! {
            accepted = listener.accept() => accepted,
            _ = stop.wait_for(|s| *s) => break,
        };
        // Reap finished connection tasks so the set does not grow with the server's age.
        while conns.try_join_next().is_some() {}
        conns.spawn(connection(io, peer, app.clone(), builder.clone(), limits, stop.clone()));
    }
    drop(listener);
    while conns.join_next().await.is_some() {}
    Ok(())
}

async fn connection<I>(
    io: I,
    peer: SocketAddr,
    app: axum::Router,
    builder: Arc<hyper_util::server::conn::auto::Builder<TokioExecutor>>,
    limits: ConnLimits,
    mut stop: watch::Receiver<bool>,
) where
    I: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let activity = Activity::new();
    let a = activity.clone();
    let service = hyper::service::service_fn(move |req: hyper::Request<hyper::body::Incoming>| {
        let in_flight = a.begin();
        let mut app = app.clone();
        let mut req = req.map(Body::new);
        req.extensions_mut().insert(ConnectInfo(PeerAddr(peer)));
        async move {
            let resp = app.call(req).await.unwrap_or_else(|never: Infallible| match never {});
            Ok::<_, Infallible>(resp.map(|body| Counted { body, _in_flight: in_flight }))
        }
    });
    let conn = builder.serve_connection_with_upgrades(TokioIo::new(io), service);
    tokio::pin!(conn);
    let tick = (limits.idle_timeout / 4).clamp(Duration::from_millis(10), Duration::from_secs(1));
    // When graceful_shutdown was called: the GOAWAY or the last response gets CLOSE_GRACE to
    // leave before the connection is dropped.
    let mut closing: Option<Instant> = None;
    loop {
        tokio::select! {
            r = conn.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!(%peer, error = %e, "connection ended with an error");
                }
                return;
            }
            _ = stop.wait_for(|s| *s), if closing.is_none() => {
                closing = Some(Instant::now());
                conn.as_mut().graceful_shutdown();
            }
            // Draining: look often, so that the process exits soon after the last answer.
            _ = tokio::time::sleep(if closing.is_some() { CLOSING_TICK } else { tick }) => {}
        }
        match activity.idle_for() {
            // Closing: a connection with nothing in flight has nothing left to finish once its
            // last bytes are out. Hyper usually ends it itself first (HTTP/1 after the response,
            // HTTP/2 after the GOAWAY); the grace is for what it keeps open (a half-sent request).
            Some(idle) if closing.is_some_and(|t| t.elapsed() >= CLOSE_GRACE) && idle >= CLOSE_GRACE => return,
            Some(idle) if closing.is_none() && idle >= limits.idle_timeout => {
                tracing::debug!(%peer, idle_s = idle.as_secs_f64(), "closing an idle connection");
                closing = Some(Instant::now());
                conn.as_mut().graceful_shutdown();
            }
            _ => {}
        }
    }
}
