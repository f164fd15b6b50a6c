//! Map integrity and hot reload.
//!
//! The served map set is one immutable [`Served`] (engine + generation) behind an `ArcSwap`:
//! every request loads it once and uses that snapshot to the end, so a reload never changes
//! the maps under a running request. A reload (`POST /v1/admin/maps/reload` with an admin key,
//! or SIGHUP in `sensloc serve`) loads and validates the new set beside the old one, which
//! keeps serving, and swaps it in atomically only if every bundle passed; otherwise the old set
//! stays and the caller gets the list of failures.
//!
//! Metrics: `sensloc_map_status{map}` (1 loaded, 0 refused at load), `sensloc_map_load_failures`
//! (bundles refused in the serving set's load), `sensloc_map_generation`, and
//! `sensloc_map_reloads_total{outcome}`.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{Request, State};
use axum::http::HeaderMap;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Json, Router};
use prometheus::{IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry};
use serde::Serialize;

use super::auth::Caller;
use super::error::{ApiError, ErrorKind};
use super::{Core, Engine, MapLoadFailure};

/// One served map set: the engine and its generation (1 at start-up, +1 per successful reload).
pub struct Served {
    pub engine: Arc<dyn Engine>,
    pub generation: u64,
}

/// A map as the admin API and `/readyz` list it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapVersion {
    pub id: String,
    pub version: String,
}

/// What a successful reload reports.
#[derive(Debug, Clone, Serialize)]
pub struct ReloadReport {
    pub generation: u64,
    pub previous_generation: u64,
    pub maps: Vec<MapVersion>,
    pub seconds: f64,
}

/// The map collectors, registered in the server's registry.
pub struct MapMetrics {
    status: IntGaugeVec,
    failures: IntGauge,
    generation: IntGauge,
    reloads: IntCounterVec,
}

impl MapMetrics {
    pub fn new(registry: &Registry) -> Result<Self, prometheus::Error> {
        let status = IntGaugeVec::new(
            Opts::new("map_status", "Per map bundle: 1 loaded and serving, 0 refused at load (corrupt, truncated, checksum mismatch)"),
            &["map"],
        )?;
        let failures = IntGauge::new("map_load_failures", "Map bundles refused when the serving map set was loaded")?;
        let generation = IntGauge::new("map_generation", "Generation of the serving map set: 1 at start-up, +1 per hot reload")?;
        let reloads = IntCounterVec::new(Opts::new("map_reloads_total", "Hot reloads by outcome (ok, failed)"), &["outcome"])?;
        registry.register(Box::new(status.clone()))?;
        registry.register(Box::new(failures.clone()))?;
        registry.register(Box::new(generation.clone()))?;
        registry.register(Box::new(reloads.clone()))?;
        Ok(Self { status, failures, generation, reloads })
    }

    fn observe(&self, served: &Served, refused: &[MapLoadFailure]) {
        self.status.reset();
        for m in served.engine.maps() {
            self.status.with_label_values(&[m.id.as_str()]).set(1);
        }
        for f in refused {
            self.status.with_label_values(&[failure_label(f).as_str()]).set(0);
        }
        self.failures.set(refused.len() as i64);
        self.generation.set(served.generation as i64);
    }
}

/// A refused bundle's metric label: its map id when the manifest was readable, else its folder.
fn failure_label(f: &MapLoadFailure) -> String {
    f.map_id.clone().unwrap_or_else(|| f.dir.display().to_string())
}

/// A hot reload that was refused; the serving set stayed.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReloadFailure {
    pub error: String,
    pub kept_generation: u64,
    pub at_unix_s: f64,
}

/// The refused bundles as `/readyz` shows them.
pub fn failures_json(refused: &[MapLoadFailure]) -> serde_json::Value {
    refused
        .iter()
        .map(|f| serde_json::json!({"map": failure_label(f), "dir": f.dir.display().to_string(), "error": f.error}))
        .collect()
}

fn versions(engine: &dyn Engine) -> Vec<MapVersion> {
    engine.maps().into_iter().map(|m| MapVersion { id: m.id, version: m.version }).collect()
}

impl Core {
    /// Installs the start-up engine as generation 1.
    pub(super) fn install_initial(&self, engine: Arc<dyn Engine>) {
        let refused = engine.map_failures();
        let served = Arc::new(Served { engine, generation: 1 });
        self.map_metrics.observe(&served, &refused);
        self.metrics.maps_loaded.set(served.engine.maps().len() as i64);
        *self.refused.lock().unwrap_or_else(|p| p.into_inner()) = refused;
        self.served.store(Some(served));
    }

    /// The serving map set (any phase), if one is installed.
    pub fn served_now(&self) -> Option<Arc<Served>> {
        self.served.load_full()
    }

    /// Bundles refused when the serving set was loaded.
    pub fn refused_maps(&self) -> Vec<MapLoadFailure> {
        self.refused.lock().map(|r| r.clone()).unwrap_or_else(|p| p.into_inner().clone())
    }

    /// Loads the map bundles again beside the serving set and swaps them in if every one
    /// passes its checks and a warm-up inference; otherwise the serving set stays. Reloads are
    /// serialised: a second one waits for the first.
    pub async fn reload_maps(&self) -> Result<ReloadReport, ApiError> {
        let _one_at_a_time = self.reload_lock.lock().await;
        let t0 = Instant::now();
        let current = self
            .served_now()
            .ok_or_else(|| ApiError::unavailable("no map set is loaded yet; retry when /readyz is 200"))?;
        let old = current.engine.clone();
        let loaded = tokio::task::spawn_blocking(move || {
            let new = old.reload().ok_or_else(|| anyhow::anyhow!("this server's engine cannot reload its maps"))??;
            // Validation beside the old set: one real inference through the new engine.
            new.warm_up().map_err(|e| anyhow::anyhow!("warm-up on the new map set: {e}"))?;
            Ok::<_, anyhow::Error>(new)
        })
        .await;
        let new = match loaded {
            Ok(Ok(e)) => e,
            Ok(Err(e)) => return Err(self.reload_failed(format!("{e:#}"), &current)),
            Err(join) => {
                if join.is_panic() {
                    self.panics.inc();
                }
                return Err(self.reload_failed(format!("the reload task failed: {join}"), &current));
            }
        };
        let served = Arc::new(Served { engine: new, generation: current.generation + 1 });
        let report = ReloadReport {
            generation: served.generation,
            previous_generation: current.generation,
            maps: versions(served.engine.as_ref()),
            seconds: t0.elapsed().as_secs_f64(),
        };
        // The swap: requests that loaded `current` finish on it; the next ones get `served`.
        self.map_metrics.observe(&served, &[]);
        self.metrics.maps_loaded.set(report.maps.len() as i64);
        *self.refused.lock().unwrap_or_else(|p| p.into_inner()) = Vec::new();
        *self.last_reload_failure.lock().unwrap_or_else(|p| p.into_inner()) = None;
        self.served.store(Some(served));
        self.map_metrics.reloads.with_label_values(&["ok"]).inc();
        let maps: Vec<String> = report.maps.iter().map(|m| format!("{}@{}", m.id, m.version)).collect();
        tracing::info!(generation = report.generation, ?maps, seconds = report.seconds, "maps reloaded");
        Ok(report)
    }

    /// The last failed reload since the serving set was installed (`/readyz`, `/v1/maps`).
    pub fn last_reload_failure(&self) -> Option<ReloadFailure> {
        self.last_reload_failure.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    fn reload_failed(&self, why: String, kept: &Served) -> ApiError {
        self.map_metrics.reloads.with_label_values(&["failed"]).inc();
        let at_unix_s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        *self.last_reload_failure.lock().unwrap_or_else(|p| p.into_inner()) =
            Some(ReloadFailure { error: why.clone(), kept_generation: kept.generation, at_unix_s });
        tracing::error!(error = %why, kept_generation = kept.generation, "map reload failed; the serving map set is unchanged");
        ApiError::invalid(
            "maps",
            format!("map reload failed, still serving generation {}: {why}", kept.generation),
            "every bundle under the maps folder loads and passes its checksums",
        )
    }

    /// Admin routes: a key from the admin keys file. A valid *user* key is 403, no key or an
    /// unknown key 401, and without an admin keys file the admin API is off (403).
    pub fn authorize_admin(&self, headers: &HeaderMap) -> Result<String, ApiError> {
        if !self.admin_keys.is_enabled() {
            return Err(ApiError::new(
                ErrorKind::Forbidden,
                "the admin API is disabled: start the server with --admin-keys-file to enable /v1/admin",
            ));
        }
        match self.admin_keys.authenticate(headers) {
            Ok(Caller::Key(name)) => Ok(name),
            Ok(Caller::Anonymous) => Err(ApiError::internal("admin keys enabled but the caller is anonymous")),
            Err(e) => {
                let user_key = self.keys.is_enabled() && matches!(self.keys.authenticate(headers), Ok(Caller::Key(_)));
                if user_key {
                    Err(ApiError::new(ErrorKind::Forbidden, "this API key is not an admin key; /v1/admin needs a key from --admin-keys-file"))
                } else {
                    Err(e)
                }
            }
        }
    }
}

/// `POST /v1/admin/maps/reload`, behind the admin-key check.
pub fn admin_router(core: Arc<Core>) -> Router<Arc<Core>> {
    Router::new()
        .route("/v1/admin/maps/reload", post(reload_handler))
        .route_layer(middleware::from_fn_with_state(core.clone(), super::http::refuse_unknown_query))
        .route_layer(middleware::from_fn_with_state(core, require_admin))
}

async fn require_admin(State(core): State<Arc<Core>>, req: Request, next: Next) -> Response {
    match core.authorize_admin(req.headers()) {
        Ok(name) => {
            tracing::info!(admin = %name, path = %req.uri().path(), "admin request");
            next.run(req).await
        }
        Err(e) => e.into_response(),
    }
}

async fn reload_handler(State(core): State<Arc<Core>>) -> Result<Json<ReloadReport>, ApiError> {
    core.reload_maps().await.map(Json)
}
