//! The HTTP API (axum). Routes:
//! - `POST /v1/localize` and `POST /v1/maps/{id}/localize`: multipart (`image` + optional
//!   `metadata` JSON) or JSON (the metadata schema + `image_base64`);
//! - `GET /v1/maps`, `GET /v1/maps/{id}`, `GET /v1/coverage?lat=&lon=&radius_m=`;
//! - `GET /v1/maps/{id}/scene?max_points=`: what the map viewer draws;
//! - the browser client ([`super::web`]): `GET /app`, `GET /maps/{id}/view`, `GET /web/{file}`;
//! - open: `GET /healthz` (`?deep=1` runs one real inference), `GET /readyz`, `GET /metrics`,
//!   `GET /openapi.json`, `GET /docs`.
//!
//! Query parameters: a route takes exactly those in [`QUERY_PARAMS`] (the OpenAPI document lists
//! the same), each at most once; any other is refused with 400 on every route, as a typo must not
//! silently drop a parameter (the same policy as unknown JSON fields and multipart parts).

use std::collections::HashMap;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Query, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Serialize;

use super::convert;
use super::deadline::Deadline;
use super::error::{ApiError, ErrorKind};
use super::{request_id, Core, MapInfo, Phase};
use crate::localizer::LocalizeResult;
use crate::sensor::RequestMetadata;

pub fn router(core: Arc<Core>) -> Router {
    // Multipart framing adds a few hundred bytes; the body limit is on the whole request.
    let body_limit = core.limits.max_body_bytes;
    let api = Router::new()
        .route("/v1/localize", post(localize))
        .route("/v1/maps/{id}/localize", post(localize_in_map))
        .route("/v1/maps", get(list_maps))
        .route("/v1/maps/{id}", get(get_map))
        .route("/v1/maps/{id}/scene", get(map_scene))
        .route("/v1/coverage", get(coverage))
        .route_layer(middleware::from_fn_with_state(core.clone(), refuse_unknown_query))
        .route_layer(middleware::from_fn_with_state(core.clone(), require_key));
    let open = Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi_json))
        .route("/docs", get(docs))
        .route_layer(middleware::from_fn_with_state(core.clone(), refuse_unknown_query));
    let open = if core.web_client {
        open.merge(super::web::router().route_layer(middleware::from_fn_with_state(core.clone(), refuse_unknown_query)))
    } else {
        open
    };
    let app = api
        .merge(super::reload::admin_router(core.clone()))
        .merge(open)
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(super::panic::catch_layer(core.panics.clone(), false))
        .layer(middleware::from_fn_with_state(core.clone(), request_id::http_layer));
    // Outermost, so that preflights are answered before authentication (browsers send none).
    let app = match super::cors::layer(&core.cors_allowed_origins) {
        Some(cors) => app.layer(cors),
        None => app,
    };
    app.with_state(core)
}

async fn require_key(State(core): State<Arc<Core>>, req: Request, next: Next) -> Response {
    let checked = core
        .keys
        .authenticate(req.headers())
        .and_then(|caller| core.check_rate(&caller, super::peer_ip(req.extensions())).map(|()| caller));
    match checked {
        Ok(caller) => {
            let mut req = req;
            req.extensions_mut().insert(caller);
            next.run(req).await
        }
        Err(e) => {
            drain(req.into_body(), 2 * core.limits.max_body_bytes).await;
            e.into_response()
        }
    }
}

/// The query parameters of each route that takes any; every other route takes none.
pub const QUERY_PARAMS: &[(&str, &[&str])] =
    &[("/v1/coverage", &["lat", "lon", "radius_m"]), ("/v1/maps/{id}/scene", &["max_points"]), ("/healthz", &["deep"])];

/// The query parameters `route` (a matched path such as `/v1/maps/{id}`) takes.
pub fn query_params(route: &str) -> &'static [&'static str] {
    QUERY_PARAMS.iter().find(|(r, _)| *r == route).map_or(&[], |(_, p)| p)
}

/// 400 for a query parameter that `route` does not take, or one given twice.
pub fn check_query(route: &str, uri: &axum::http::Uri) -> Result<(), ApiError> {
    if uri.query().is_none_or(str::is_empty) {
        return Ok(());
    }
    let allowed = query_params(route);
    let expected = || if allowed.is_empty() { "no query parameters on this route".to_string() } else { allowed.join(", ") };
    let Query(pairs) = Query::<Vec<(String, String)>>::try_from_uri(uri)
        .map_err(|e| ApiError::malformed("query", format!("unreadable query string: {e}"), expected()))?;
    for (i, (k, _)) in pairs.iter().enumerate() {
        if !allowed.contains(&k.as_str()) {
            return Err(ApiError::malformed(k, "unknown query parameter", expected()));
        }
        if pairs[..i].iter().any(|(seen, _)| seen == k) {
            return Err(ApiError::malformed(k, "query parameter given more than once", "each query parameter at most once"));
        }
    }
    Ok(())
}

pub(super) async fn refuse_unknown_query(State(core): State<Arc<Core>>, req: Request, next: Next) -> Response {
    let route = req.extensions().get::<MatchedPath>().map_or("", |m| m.as_str());
    match check_query(route, req.uri()) {
        Ok(()) => next.run(req).await,
        Err(e) => {
            drain(req.into_body(), 2 * core.limits.max_body_bytes).await;
            e.into_response()
        }
    }
}

/// Reads and discards what is left of a rejected request's body (bounded in bytes and time).
/// Closing a socket with unread data makes the kernel send a reset, which can destroy the
/// error response before the client reads it; HTTP/1 clients also could not reuse the
/// connection.
async fn drain(body: axum::body::Body, bound: usize) {
    use futures_util::StreamExt as _;
    let mut stream = body.into_data_stream();
    let mut seen = 0usize;
    let _ = tokio::time::timeout(std::time::Duration::from_secs(2), async {
        while let Some(Ok(chunk)) = stream.next().await {
            seen += chunk.len();
            if seen > bound {
                break;
            }
        }
    })
    .await;
}

async fn not_found(req: Request) -> ApiError {
    ApiError::new(ErrorKind::NotFound, format!("no route {} {}", req.method(), req.uri().path()))
        .with_field("path", "see /openapi.json")
}

/// The request body as image + metadata, by content type.
async fn read_body(core: &Core, req: Request) -> Result<(Bytes, RequestMetadata), ApiError> {
    let (max_body, max_meta) = (core.limits.max_body_bytes, core.limits.max_metadata_bytes);
    let (parts, body) = req.into_parts();
    let announced = parts.headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<usize>().ok());
    if let Some(len) = announced {
        if len > max_body {
            drain(body, 2 * max_body).await;
            return Err(ApiError::too_large("body", len, max_body));
        }
    }
    let ctype = parts.headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let multipart = ctype.starts_with("multipart/form-data");
    if !multipart && !ctype.starts_with("application/json") {
        drain(body, max_body).await;
        return Err(ApiError::new(ErrorKind::UnsupportedMediaType, format!("unsupported Content-Type {ctype:?}"))
            .with_field("content-type", "multipart/form-data (parts `image`, `metadata`) or application/json"));
    }
    // The whole body first (bounded in size, time and server-wide memory), so that a parse
    // error never leaves unread bytes behind.
    let limits = super::upload::BodyLimits {
        max_bytes: max_body,
        timeout: core.limits.body_read_timeout,
        budget: &core.uploads,
        shutdown: core.shutdown_signal(),
    };
    let (bytes, _held) = super::upload::collect(body, announced, limits).await?;
    if multipart {
        let raw_ctype = parts.headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
        parse_multipart(raw_ctype, bytes, max_body, max_meta).await
    } else {
        convert::json_body(&bytes, max_meta)
    }
}

fn multipart_error(e: multer::Error, max_body: usize) -> ApiError {
    if matches!(e, multer::Error::FieldSizeExceeded { .. } | multer::Error::StreamSizeExceeded { .. }) {
        ApiError::too_large("body", max_body + 1, max_body)
    } else {
        ApiError::malformed("body", format!("bad multipart body: {e}"), "multipart/form-data with parts `image` and `metadata`")
    }
}

/// A whole `multipart/form-data` body (already read, so bounded by `max_body`) → image +
/// metadata, exactly as the localize routes parse it; `content_type` is the raw header value
/// (the boundary is case-sensitive). Built on `multer`, which axum's extractor wraps; no I/O,
/// so the fuzz target drives it directly.
pub async fn parse_multipart(content_type: &str, body: Bytes, max_body: usize, max_meta: usize) -> Result<(Bytes, RequestMetadata), ApiError> {
    let boundary = multer::parse_boundary(content_type).map_err(|_| {
        ApiError::malformed("body", "Invalid `boundary` for `multipart/form-data` request", "multipart/form-data with a boundary")
    })?;
    let stream = futures_util::stream::once(async move { Ok::<Bytes, std::convert::Infallible>(body) });
    let mut mp = multer::Multipart::new(stream, boundary);
    let mut image: Option<Bytes> = None;
    let mut meta: Option<RequestMetadata> = None;
    while let Some(mut field) = mp.next_field().await.map_err(|e| multipart_error(e, max_body))? {
        let name = field.name().unwrap_or("").to_string();
        match name.as_str() {
            "image" => {
                if image.is_some() {
                    return Err(ApiError::malformed("image", "sent twice", "one `image` part"));
                }
                image = Some(field.bytes().await.map_err(|e| multipart_error(e, max_body))?);
            }
            "metadata" => {
                if meta.is_some() {
                    return Err(ApiError::malformed("metadata", "sent twice", "one `metadata` part"));
                }
                // Read chunk by chunk so that an oversized part is refused without buffering it.
                let mut buf = Vec::new();
                while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, max_body))? {
                    if buf.len() + chunk.len() > max_meta {
                        return Err(ApiError::too_large("metadata", buf.len() + chunk.len(), max_meta));
                    }
                    buf.extend_from_slice(&chunk);
                }
                meta = Some(RequestMetadata::from_json_bytes(&buf, max_meta)?);
            }
            other => {
                return Err(ApiError::malformed(
                    "body",
                    format!("unknown multipart part {other:?}"),
                    "parts `image` (JPEG/PNG) and `metadata` (JSON)",
                ))
            }
        }
    }
    let image = image.ok_or_else(|| ApiError::malformed("image", "no `image` part", "a multipart part named `image` with the JPEG or PNG bytes"))?;
    Ok((image, meta.unwrap_or_default()))
}

async fn localize_impl(core: Arc<Core>, route_map: Option<String>, req: Request) -> Result<Json<LocalizeResult>, ApiError> {
    let deadline = req
        .extensions()
        .get::<Deadline>()
        .copied()
        .unwrap_or_else(|| Deadline::after(core.limits.default_deadline));
    let (image, meta) = read_body(&core, req).await?;
    let r = core.localize("http", image, meta, route_map.as_deref(), deadline, None).await?;
    Ok(Json(r))
}

async fn localize(State(core): State<Arc<Core>>, req: Request) -> Result<Json<LocalizeResult>, ApiError> {
    localize_impl(core, None, req).await
}

async fn localize_in_map(State(core): State<Arc<Core>>, Path(id): Path<String>, req: Request) -> Result<Json<LocalizeResult>, ApiError> {
    localize_impl(core, Some(id), req).await
}

#[derive(Serialize)]
pub struct MapsResponse {
    pub maps: Vec<MapInfo>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_reload_failure: Option<super::reload::ReloadFailure>,
}

async fn list_maps(State(core): State<Arc<Core>>) -> Result<Json<MapsResponse>, ApiError> {
    Ok(Json(MapsResponse { maps: core.maps()?, last_reload_failure: core.last_reload_failure() }))
}

fn unknown_map(id: &str, maps: &[MapInfo]) -> ApiError {
    let available = maps.iter().map(|m| m.id.as_str()).collect::<Vec<_>>().join(", ");
    ApiError::new(ErrorKind::UnknownMap, format!("unknown map '{id}' (loaded maps: {available})")).with_field("map", available)
}

async fn get_map(State(core): State<Arc<Core>>, Path(id): Path<String>) -> Result<Json<MapInfo>, ApiError> {
    let maps = core.maps()?;
    maps.iter().find(|m| m.id == id).cloned().map(Json).ok_or_else(|| unknown_map(&id, &maps))
}

/// `max_points` of `GET /v1/maps/{id}/scene`: absent = the default, else an integer in range.
fn max_points(q: &HashMap<String, String>) -> Result<usize, ApiError> {
    use crate::map::scene::{DEFAULT_SCENE_POINTS, MAX_SCENE_POINTS};
    let Some(s) = q.get("max_points") else { return Ok(DEFAULT_SCENE_POINTS) };
    let allowed = format!("an integer in [1, {MAX_SCENE_POINTS}]");
    let n: i64 = s.trim().parse().map_err(|_| ApiError::malformed("max_points", format!("{s:?} is not an integer"), &allowed))?;
    if !(1..=MAX_SCENE_POINTS as i64).contains(&n) {
        return Err(ApiError::invalid("max_points", format!("{n} is out of range"), allowed));
    }
    Ok(n as usize)
}

async fn map_scene(State(core): State<Arc<Core>>, Path(id): Path<String>, Query(q): Query<HashMap<String, String>>) -> Result<Response, ApiError> {
    let max = max_points(&q)?;
    let maps = core.maps()?;
    let Some(version) = maps.iter().find(|m| m.id == id).map(|m| m.version.clone()) else { return Err(unknown_map(&id, &maps)) };
    match core.scenes.get(core.engine()?, id.clone(), version, max).await.map_err(ApiError::internal)? {
        Some(body) => Ok(([(header::CONTENT_TYPE, "application/json")], body).into_response()),
        None => Err(unknown_map(&id, &maps)),
    }
}

#[derive(Serialize)]
pub struct CoverageResponse {
    pub covered: bool,
    pub map_ids: Vec<String>,
}

fn query_f64(q: &HashMap<String, String>, name: &str, default: Option<f64>) -> Result<f64, ApiError> {
    match q.get(name) {
        None => default.ok_or_else(|| ApiError::malformed(name, "missing query parameter", "a decimal number")),
        Some(s) => s
            .trim()
            .parse::<f64>()
            .map_err(|_| ApiError::malformed(name, format!("{s:?} is not a number"), "a decimal number")),
    }
}

async fn coverage(State(core): State<Arc<Core>>, Query(q): Query<HashMap<String, String>>) -> Result<Json<CoverageResponse>, ApiError> {
    let lat = query_f64(&q, "lat", None)?;
    let lon = query_f64(&q, "lon", None)?;
    let radius = query_f64(&q, "radius_m", Some(0.0))?;
    let map_ids = core.coverage(lat, lon, radius)?;
    Ok(Json(CoverageResponse { covered: !map_ids.is_empty(), map_ids }))
}

/// The values `GET /healthz?deep=` takes.
pub const DEEP_VALUES: [&str; 4] = ["0", "1", "false", "true"];

async fn healthz(State(core): State<Arc<Core>>, Query(q): Query<HashMap<String, String>>) -> Response {
    let deep = q.get("deep").map(String::as_str);
    if let Some(v) = deep.filter(|v| !DEEP_VALUES.contains(v)) {
        return ApiError::malformed("deep", format!("{v:?} is not one of {}", DEEP_VALUES.join(", ")), DEEP_VALUES.join(", ")).into_response();
    }
    if deep.is_some_and(|v| v == "1" || v == "true") {
        return match core.deep_health().await {
            Ok(()) => (StatusCode::OK, Json(serde_json::json!({"status": "ok", "inference": "ok"}))).into_response(),
            Err(e) => e.into_response(),
        };
    }
    (StatusCode::OK, Json(serde_json::json!({"status": "ok"}))).into_response()
}

async fn readyz(State(core): State<Arc<Core>>) -> Response {
    let phase = core.phase();
    let mut body = serde_json::json!({"ready": phase == Phase::Ready, "phase": phase.name()});
    if let Phase::Failed(why) = &phase {
        body["error"] = why.clone().into();
    }
    if phase == Phase::Ready {
        if let Ok(maps) = core.maps() {
            body["maps"] = maps.iter().map(|m| serde_json::json!({"id": m.id, "version": m.version})).collect();
        }
    }
    // Which bundles were refused (corrupt, truncated, checksum mismatch), in every phase.
    if let Some(s) = core.served_now() {
        body["map_generation"] = s.generation.into();
    }
    body["map_failures"] = super::reload::failures_json(&core.refused_maps());
    // A refused hot reload leaves the old set serving (still ready), but says so here.
    if let Some(f) = core.last_reload_failure() {
        body["last_reload_failure"] = serde_json::to_value(f).unwrap_or_default();
    }
    let code = if phase == Phase::Ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (code, Json(body)).into_response()
}

async fn metrics(State(core): State<Arc<Core>>) -> Response {
    core.refresh_gauges();
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], core.metrics.render()).into_response()
}

async fn openapi_json() -> Response {
    match super::openapi::document() {
        Ok(doc) => ([(header::CONTENT_TYPE, "application/json")], doc).into_response(),
        Err(e) => ApiError::internal(format!("building the OpenAPI document: {e}")).into_response(),
    }
}

async fn docs() -> Html<&'static str> {
    Html(super::openapi::DOCS_HTML)
}
