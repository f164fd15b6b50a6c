//! `sensloc serve`: HTTP (axum) and gRPC (tonic) over one localizer.
//!
//! Both transports call the same `Core`, which owns the admission control, the limits, the
//! deadline handling, the metrics and the readiness state; the transports only parse and
//! serialise. Start-up: bind both listeners (so /healthz and /readyz answer at once), load the
//! maps, run one real inference, then report ready. Shutdown: stop accepting, drain in-flight
//! requests within a bound, exit.

pub mod admission;
pub mod auth;
pub mod codec;
pub mod config;
pub mod conn;
pub mod convert;
pub mod cors;
pub mod scene;
pub mod web;
pub mod deadline;
pub mod engine;
pub mod error;
pub mod grpc;
pub mod health;
pub mod http;
pub mod metrics;
pub mod openapi;
pub mod panic;
pub mod proto;
pub mod reload;
pub mod rate_limit;
pub mod request_id;
pub mod tls;
pub mod upload;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use arc_swap::ArcSwapOption;
use axum::body::Bytes;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

pub use config::{Limits, ServeSettings, ServerConfig};
pub use engine::{Engine, GeoPoint, MapInfo, MapLoadFailure, Window};
pub use error::{ApiError, ErrorKind};

use crate::localizer::LocalizeResult;
use crate::sensor::RequestMetadata;
use deadline::Deadline;

/// Where the server is in its life; `/readyz` is 200 only in `Ready`.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    LoadingMaps,
    WarmingUp,
    Ready,
    Draining,
    Failed(String),
}

impl Phase {
    pub fn name(&self) -> &'static str {
        match self {
            Phase::LoadingMaps => "loading_maps",
            Phase::WarmingUp => "warming_up",
            Phase::Ready => "ready",
            Phase::Draining => "draining",
            Phase::Failed(_) => "failed",
        }
    }
}

/// The shared state behind both transports.
pub struct Core {
    /// The serving map set; swapped whole by a hot reload (see `reload`).
    served: ArcSwapOption<reload::Served>,
    /// Bundles refused when the serving set was loaded.
    refused: Mutex<Vec<MapLoadFailure>>,
    /// The last refused hot reload since the serving set was installed.
    last_reload_failure: Mutex<Option<reload::ReloadFailure>>,
    reload_lock: tokio::sync::Mutex<()>,
    phase: RwLock<Phase>,
    pub limits: Limits,
    pub keys: auth::ApiKeys,
    pub admin_keys: auth::ApiKeys,
    pub metrics: metrics::Metrics,
    pub map_metrics: reload::MapMetrics,
    /// `sensloc_panics_total`.
    pub panics: prometheus::IntCounter,
    pub rate_limit: rate_limit::RateLimiter,
    pub cors_allowed_origins: Vec<axum::http::HeaderValue>,
    pub web_client: bool,
    admission: Arc<admission::Admission>,
    /// Bytes of request bodies being received, over all connections.
    pub uploads: Arc<upload::UploadBudget>,
    pub scenes: scene::SceneCache,
    health: HealthReporter,
    shutdown: watch::Receiver<bool>,
}

/// Decrements the in-flight gauge however the job ends (including a panic).
struct InFlight(prometheus::IntGauge);
impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.dec();
    }
}

/// Largest coverage-query radius (m), as for a GPS accuracy.
pub const MAX_COVERAGE_RADIUS_M: f64 = crate::sensor::validate::MAX_ACCURACY_M;

impl Core {
    fn new(cfg: &ServerConfig, health: HealthReporter, shutdown: watch::Receiver<bool>) -> anyhow::Result<Self> {
        let metrics = metrics::Metrics::new().context("creating the metrics registry")?;
        let map_metrics = reload::MapMetrics::new(metrics.registry()).context("registering the map metrics")?;
        let panics = panic::panics_counter(metrics.registry()).context("registering the panic counter")?;
        Ok(Self {
            served: ArcSwapOption::empty(),
            refused: Mutex::new(Vec::new()),
            last_reload_failure: Mutex::new(None),
            reload_lock: tokio::sync::Mutex::new(()),
            phase: RwLock::new(Phase::LoadingMaps),
            limits: cfg.limits.clone(),
            keys: cfg.api_keys.clone(),
            admin_keys: cfg.admin_keys.clone(),
            metrics,
            map_metrics,
            panics,
            rate_limit: rate_limit::RateLimiter::new(cfg.rate_limit.clone()),
            cors_allowed_origins: cfg.cors_allowed_origins.clone(),
            web_client: cfg.web_client,
            admission: admission::Admission::new(admission::AdmissionConfig {
                workers: cfg.limits.max_in_flight,
                max_wait: cfg.limits.max_queue_wait,
                max_queued: cfg.limits.max_queued,
            }),
            uploads: upload::UploadBudget::new(cfg.limits.max_upload_bytes),
            scenes: Default::default(),
            health,
            shutdown,
        })
    }

    pub fn phase(&self) -> Phase {
        self.phase.read().map(|p| p.clone()).unwrap_or_else(|p| p.into_inner().clone())
    }

    async fn set_phase(&self, phase: Phase) {
        let ready = phase == Phase::Ready;
        match self.phase.write() {
            Ok(mut p) => *p = phase,
            Err(p) => *p.into_inner() = phase,
        }
        self.metrics.ready.set(i64::from(ready));
        let status = if ready { ServingStatus::Serving } else { ServingStatus::NotServing };
        self.health.set_service_status("", status).await;
        self.health.set_service_status(proto::SERVICE_NAME, status).await;
    }

    /// The serving map set, once maps are loaded and warm-up is done.
    pub fn served(&self) -> Result<Arc<reload::Served>, ApiError> {
        match self.phase() {
            Phase::Ready | Phase::Draining => {}
            p => return Err(ApiError::unavailable(format!("not ready ({}); retry when /readyz is 200", p.name()))),
        }
        self.served_now().ok_or_else(|| ApiError::unavailable("not ready: no maps loaded"))
    }

    /// The engine of the serving map set, once maps are loaded and warm-up is done.
    pub fn engine(&self) -> Result<Arc<dyn Engine>, ApiError> {
        self.served().map(|s| s.engine.clone())
    }

    /// The per-client rate limit (after authentication, before any parsing); counts refusals.
    pub fn check_rate(&self, caller: &auth::Caller, peer: Option<std::net::IpAddr>) -> Result<(), ApiError> {
        self.rate_limit.check(caller, peer).map_err(|(label, e)| {
            self.metrics.rate_limited.with_label_values(&[&label]).inc();
            e
        })
    }

    /// True once shutdown has begun; long-lived streams end after their current frame.
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.shutdown.clone()
    }

    /// One localization, the same for every transport: cheap checks first (image header,
    /// metadata validation, deadline), then admission (a worker at once, a short predicted
    /// wait in the queue, or 429 at once with the predicted wait as Retry-After), then the
    /// blocking localizer on the blocking pool, bounded by the deadline.
    pub async fn localize(
        &self,
        protocol: &'static str,
        image: Bytes,
        meta: RequestMetadata,
        route_map: Option<&str>,
        deadline: Deadline,
        stream: Option<&mut engine::Window>,
    ) -> Result<LocalizeResult, ApiError> {
        let r = self.localize_inner(protocol, image, meta, route_map, deadline, stream).await;
        if let Err(e) = &r {
            if e.kind == ErrorKind::Internal {
                // The client gets a generic message; the details go to the log, in the request's span.
                tracing::error!(error = %e.message, "internal error");
            }
        }
        r
    }

    async fn localize_inner(
        &self,
        protocol: &'static str,
        image: Bytes,
        mut meta: RequestMetadata,
        route_map: Option<&str>,
        deadline: Deadline,
        stream: Option<&mut engine::Window>,
    ) -> Result<LocalizeResult, ApiError> {
        // One snapshot for the whole request: a reload meanwhile does not change its maps.
        let served = self.served()?;
        let (engine, generation) = (served.engine.clone(), served.generation);
        drop(served);
        if let Some(id) = route_map {
            match meta.map.as_deref() {
                Some(m) if m != id => {
                    return Err(ApiError::invalid(
                        "map",
                        format!("the metadata names map '{m}' but the route is /v1/maps/{id}/localize"),
                        format!("omit `map` or set it to '{id}'"),
                    ))
                }
                _ => meta.map = Some(id.to_string()),
            }
        }
        crate::features::check_image(&image, self.limits.max_pixels)?;
        let req = crate::sensor::validate(&meta)?;
        deadline.check()?;
        let permit = self.admit(deadline).await?;
        self.metrics.in_flight.inc();
        let gauge = InFlight(self.metrics.in_flight.clone());
        // A stream's window travels into the job and back; a stateless call starts from an
        // empty one (resumed from its `fusion_state`). A frame that times out loses the window:
        // the stream's next frame starts a new sequence.
        let stateless = stream.is_none();
        let mut stream = stream;
        let mut window = stream.as_deref_mut().map(std::mem::take).unwrap_or_default();
        let job = tokio::task::spawn_blocking(move || {
            // The permit and gauge live until the localizer returns, even if the client's
            // deadline fired first: admission counts real CPU work, not waiting clients.
            let _permit = permit;
            let _gauge = gauge;
            let r = engine.localize(&image, &req, &mut window, stateless);
            (r, window)
        });
        let result = match tokio::time::timeout_at(deadline.at, job).await {
            Err(_) => return Err(ApiError::deadline(deadline.elapsed_ms())),
            Ok(Err(join)) => {
                // A panic ends this request's task only; the server keeps serving.
                let what = if join.is_panic() {
                    self.panics.inc();
                    "the localizer panicked"
                } else {
                    "the localizer task was cancelled"
                };
                return Err(ApiError::internal(format!("{what}: {}", panic_message(join))));
            }
            Ok(Ok((r, window))) => {
                if let Some(w) = stream {
                    *w = window;
                }
                r.map_err(ApiError::from)?
            }
        };
        let mut result = result;
        result.map_generation = generation;
        self.metrics.observe_result(protocol, &result, deadline.start.elapsed().as_secs_f64());
        Ok(result)
    }

    /// A worker for one localization, or the 429 / 504 that says why not.
    async fn admit(&self, deadline: Deadline) -> Result<admission::Permit, ApiError> {
        match self.admission.admit(deadline.at).await {
            Ok(p) => Ok(p),
            Err(admission::Refusal::Busy { predicted, bound, queued }) => Err(ApiError::overloaded(format!(
                "{} localizations running and {queued} queued: the predicted wait of {} ms is over the {} ms allowed; retry later",
                self.limits.max_in_flight,
                predicted.as_millis(),
                bound.as_millis()
            ))
            .with_retry_after(predicted)),
            Err(admission::Refusal::Deadline) => Err(ApiError::deadline(deadline.elapsed_ms())),
        }
    }

    pub fn maps(&self) -> Result<Vec<MapInfo>, ApiError> {
        Ok(self.engine()?.maps())
    }

    pub fn coverage(&self, latitude: f64, longitude: f64, radius_m: f64) -> Result<Vec<String>, ApiError> {
        let check = |field: &str, v: f64, lo: f64, hi: f64, unit: &str| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(ApiError::invalid(field, format!("{v} is out of range"), format!("[{lo}, {hi}] {unit}")))
            }
        };
        check("latitude", latitude, -90.0, 90.0, "degrees")?;
        check("longitude", longitude, -180.0, 180.0, "degrees")?;
        check("radius_m", radius_m, 0.0, MAX_COVERAGE_RADIUS_M, "metres")?;
        Ok(self.engine()?.coverage(latitude, longitude, radius_m))
    }

    /// Runs one real inference (deep health check), through admission like any request.
    pub async fn deep_health(&self) -> Result<(), ApiError> {
        let engine = self.engine()?;
        let permit = self.admission.try_now().ok_or_else(|| {
            let wait = self.admission.predicted_wait(self.admission.queued() + 1);
            ApiError::overloaded("the server is at capacity").with_retry_after(wait)
        })?;
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            engine.warm_up()
        })
        .await
        .map_err(|e| {
            if e.is_panic() {
                self.panics.inc();
            }
            ApiError::internal(format!("warm-up task: {}", panic_message(e)))
        })?
        .map_err(ApiError::from)
    }

    fn refresh_gauges(&self) {
        self.metrics.admission_queued.set(self.admission.queued() as i64);
        self.metrics.admission_service_seconds.set(self.admission.service_time().as_secs_f64());
        if let Some(s) = self.served_now() {
            let e = &s.engine;
            if let Some(d) = e.queue_depth() {
                self.metrics.queue_depth.set(d as i64);
            }
            if let Some(counts) = e.batch_size_counts() {
                self.metrics.observe_batch_counts("features", &counts);
            }
        }
    }
}

/// A task's panic payload as text (for the log; clients get a generic message).
fn panic_message(e: tokio::task::JoinError) -> String {
    match e.try_into_panic() {
        Ok(p) => panic::payload_text(p.as_ref()),
        Err(e) => e.to_string(),
    }
}

/// What `RunningServer::join` reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrainReport {
    /// All connections closed within the drain timeout.
    pub drained: bool,
    pub seconds: f64,
}

/// A started server: both listeners bound, maps loading or loaded.
pub struct RunningServer {
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub core: Arc<Core>,
    shutdown_tx: watch::Sender<bool>,
    servers: tokio::task::JoinSet<std::io::Result<()>>,
    drain_timeout: Duration,
    shutdown_delay: Duration,
}

/// Loads the engine (blocking). `serve` passes `Localizer::from_maps_dir`; tests may delay it
/// to observe the not-ready phase.
pub type Loader = Box<dyn FnOnce() -> anyhow::Result<Arc<dyn Engine>> + Send>;

/// The client's address, in each request's extensions as `ConnectInfo<PeerAddr>` (for the
/// per-address rate limit), whatever the listener (plain TCP or TLS).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeerAddr(pub SocketAddr);

/// The peer address recorded by the listener, from a request's extensions.
pub fn peer_ip(ext: &::http::Extensions) -> Option<std::net::IpAddr> {
    ext.get::<axum::extract::ConnectInfo<PeerAddr>>().map(|c| c.0 .0.ip())
}

async fn bind(addr: SocketAddr, what: &str) -> anyhow::Result<TcpListener> {
    TcpListener::bind(addr).await.with_context(|| format!("binding the {what} listener on {addr}"))
}

/// Binds both listeners, starts serving health/readiness at once, and loads + warms up the
/// engine in the background.
pub async fn start(cfg: ServerConfig, loader: Loader) -> anyhow::Result<RunningServer> {
    // Certificate problems are start-up errors, before anything listens.
    let tls = match &cfg.tls {
        Some(files) => Some(tls::server_config(files)?),
        None => None,
    };
    let http_listener = bind(cfg.http_addr, "HTTP").await?;
    let grpc_listener = bind(cfg.grpc_addr, "gRPC").await?;
    let http_addr = http_listener.local_addr()?;
    let grpc_addr = grpc_listener.local_addr()?;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (health, health_service) = health::service(shutdown_rx.clone());
    let core = Arc::new(Core::new(&cfg, health, shutdown_rx.clone())?);
    core.set_phase(Phase::LoadingMaps).await;

    let http_app = http::router(core.clone());
    let grpc_app = grpc::router(core.clone(), health_service)?;
    let mut servers = tokio::task::JoinSet::new();
    for (listener, app) in [(http_listener, http_app), (grpc_listener, grpc_app)] {
        let rx = shutdown_rx.clone();
        match &tls {
            Some(tls_cfg) => {
                let listener = tls::TlsListener::new(listener, tls_cfg.clone(), rx.clone())?;
                servers.spawn(conn::serve(listener, app, cfg.conn, rx));
            }
            None => {
                servers.spawn(conn::serve(tls::PlainListener(listener), app, cfg.conn, rx));
            }
        }
    }
    tracing::info!(%http_addr, %grpc_addr, tls = tls.is_some(), maps = %cfg.maps_dir.display(), "listening; loading maps");

    let c = core.clone();
    tokio::spawn(async move {
        let t0 = Instant::now();
        let loaded = tokio::task::spawn_blocking(loader).await;
        let engine = match loaded {
            Ok(Ok(e)) => e,
            Ok(Err(e)) => {
                tracing::error!(error = %format!("{e:#}"), "no usable map: start-up failed");
                return c.set_phase(Phase::Failed(format!("loading maps: {e:#}"))).await;
            }
            Err(e) => return c.set_phase(Phase::Failed(format!("loading maps panicked: {e}"))).await,
        };
        let maps: Vec<String> = engine.maps().into_iter().map(|m| format!("{}@{}", m.id, m.version)).collect();
        let refused: Vec<String> = engine.map_failures().iter().map(|f| f.dir.display().to_string()).collect();
        if refused.is_empty() {
            tracing::info!(?maps, seconds = t0.elapsed().as_secs_f64(), "maps loaded; warming up");
        } else {
            tracing::warn!(?maps, ?refused, seconds = t0.elapsed().as_secs_f64(), "maps loaded, some bundles refused (see /readyz); warming up");
        }
        c.install_initial(engine.clone());
        c.set_phase(Phase::WarmingUp).await;
        let t1 = Instant::now();
        match tokio::task::spawn_blocking(move || engine.warm_up()).await {
            Ok(Ok(())) => {
                tracing::info!(warm_up_ms = t1.elapsed().as_secs_f64() * 1e3, "ready");
                c.set_phase(Phase::Ready).await;
            }
            Ok(Err(e)) => c.set_phase(Phase::Failed(format!("warm-up: {e}"))).await,
            Err(e) => c.set_phase(Phase::Failed(format!("warm-up panicked: {e}"))).await,
        }
    });

    Ok(RunningServer { http_addr, grpc_addr, core, shutdown_tx, servers, drain_timeout: cfg.drain_timeout, shutdown_delay: cfg.shutdown_delay })
}

impl RunningServer {
    /// Waits until ready; an error if start-up failed or `timeout` passed.
    pub async fn wait_ready(&self, timeout: Duration) -> anyhow::Result<()> {
        let t0 = Instant::now();
        loop {
            match self.core.phase() {
                Phase::Ready => return Ok(()),
                Phase::Failed(why) => anyhow::bail!("start-up failed: {why}"),
                Phase::Draining => anyhow::bail!("the server is shutting down"),
                _ if t0.elapsed() > timeout => anyhow::bail!("not ready after {timeout:?} ({})", self.core.phase().name()),
                _ => tokio::time::sleep(Duration::from_millis(10)).await,
            }
        }
    }

    /// Turns /readyz and gRPC health to draining, keeps serving for the shutdown delay (so
    /// that load balancers see it), then stops accepting connections and tells open ones to
    /// finish (HTTP/2 GOAWAY); streams and health watchers end.
    pub async fn begin_shutdown(&self) {
        self.core.set_phase(Phase::Draining).await;
        if !self.shutdown_delay.is_zero() {
            tracing::info!(delay_s = self.shutdown_delay.as_secs_f64(), "draining: /readyz is 503; closing the listeners after the delay");
            tokio::time::sleep(self.shutdown_delay).await;
        }
        let _ = self.shutdown_tx.send(true);
    }

    /// Begins the shutdown and waits for in-flight requests, at most the drain timeout.
    pub async fn shutdown(mut self) -> DrainReport {
        let t0 = Instant::now();
        self.begin_shutdown().await;
        let drained = tokio::time::timeout(self.drain_timeout, async {
            while let Some(r) = self.servers.join_next().await {
                if let Ok(Err(e)) = r {
                    tracing::warn!(error = %e, "listener ended with an error");
                }
            }
        })
        .await
        .is_ok();
        if !drained {
            tracing::warn!(timeout_s = self.drain_timeout.as_secs_f64(), "drain timeout: closing the remaining connections");
            self.servers.abort_all();
        }
        DrainReport { drained, seconds: t0.elapsed().as_secs_f64() }
    }
}
