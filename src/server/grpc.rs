//! The gRPC API (tonic): `sensloc.v1.Localization`, `grpc.health.v1.Health` (tied to
//! readiness) and server reflection (v1 and v1alpha, so grpcurl works without the .proto).
//! Served by axum's HTTP/2 server so that both listeners share the same layers and drain logic.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures_util::Stream;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{self, StreamContext};
use super::deadline::Deadline;
use super::error::{grpc_code_name, ApiError};
use super::proto::v1 as pb;
use super::proto::v1::localization_server::{Localization, LocalizationServer};
use super::engine::Window;
use super::{request_id, Core};

pub fn router(
    core: Arc<Core>,
    health: tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
) -> anyhow::Result<axum::Router> {
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(super::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(super::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    // Room for the image plus its metadata: the body limit is the image limit here.
    let max_message = core.limits.max_body_bytes + core.limits.max_metadata_bytes;
    let localization = LocalizationServer::new(LocalizationService { core: core.clone() })
        .max_decoding_message_size(max_message)
        .max_encoding_message_size(max_message);
    let routes = tonic::service::Routes::new(localization)
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    Ok(routes
        .into_axum_router()
        .layer(super::panic::catch_layer(core.panics.clone(), true))
        .layer(axum::middleware::from_fn_with_state(core, request_id::grpc_layer)))
}

pub struct LocalizationService {
    core: Arc<Core>,
}

fn deadline_of<T>(req: &Request<T>, core: &Core) -> Deadline {
    req.extensions().get::<Deadline>().copied().unwrap_or_else(|| Deadline::after(core.limits.default_deadline))
}

impl LocalizationService {
    /// Authentication, then the caller's rate limit (one token per call).
    fn authenticate<T>(&self, req: &Request<T>) -> Result<(), ApiError> {
        let caller = self.caller(req)?;
        self.core.check_rate(&caller, super::peer_ip(req.extensions()))
    }

    fn caller<T>(&self, req: &Request<T>) -> Result<super::auth::Caller, ApiError> {
        // MetadataMap keeps the HTTP header names (authorization, x-api-key).
        let headers = req.metadata().clone().into_headers();
        self.core.keys.authenticate(&headers)
    }

    fn record<T>(&self, method: &str, t0: Instant, r: &Result<T, Status>) {
        let code = match r {
            Ok(_) => "OK",
            Err(s) => grpc_code_name(s.code()),
        };
        self.core.metrics.observe_request("grpc", method, code, t0.elapsed().as_secs_f64());
        if let Err(s) = r {
            tracing::info!(code, error = %s.message(), "call rejected");
        }
    }
}

fn frame_error(e: &ApiError) -> pb::FrameError {
    pb::FrameError {
        code: grpc_code_name(e.kind.grpc_code()).to_string(),
        message: e.client_message(),
        field: e.field.clone().unwrap_or_default(),
        allowed: e.allowed.clone().unwrap_or_default(),
    }
}

type ResultStream = Pin<Box<dyn Stream<Item = Result<pb::StreamResult, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Localization for LocalizationService {
    async fn localize(&self, req: Request<pb::LocalizeRequest>) -> Result<Response<pb::LocalizeResult>, Status> {
        let t0 = Instant::now();
        let r = async {
            self.authenticate(&req)?;
            let deadline = deadline_of(&req, &self.core);
            let (image, meta) = convert::proto_request(req.into_inner())?;
            let result = self.core.localize("grpc", image, meta, None, deadline, None).await?;
            Ok::<_, ApiError>(convert::proto_result(&result))
        }
        .await
        .map(Response::new)
        .map_err(Status::from);
        self.record("Localize", t0, &r);
        r
    }

    type LocalizeStreamStream = ResultStream;

    async fn localize_stream(
        &self,
        req: Request<Streaming<pb::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        let t0 = Instant::now();
        // Opening a stream authenticates; each frame then takes a rate-limit token.
        let caller = match self.caller(&req) {
            Ok(c) => c,
            Err(e) => {
                let r = Err(Status::from(e));
                self.record("LocalizeStream", t0, &r);
                return r;
            }
        };
        let peer = super::peer_ip(req.extensions());
        let stream_deadline = req.extensions().get::<Deadline>().copied().filter(|d| d.requested);
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel::<Result<pb::StreamResult, Status>>(2);
        let core = self.core.clone();
        let mut shutdown = core.shutdown_signal();
        tokio::spawn(async move {
            let mut ctx = StreamContext::default();
            // The stream's sequence: frames with odometry are fused with the ones before.
            let mut window = Window::new();
            let mut frame: u32 = 0;
            let mut end: Result<(), Status> = Ok(());
            let idle = core.limits.stream_idle_timeout;
            loop {
                // Waiting for a frame is bounded by the stream's deadline (`grpc-timeout`) and
                // by the idle timeout, so that a silent stream cannot stay open.
                let idle_until = tokio::time::Instant::now() + idle;
                let wait_until = stream_deadline.map_or(idle_until, |d| d.at.min(idle_until));
                // Between frames only: a frame in progress is finished before shutting down.
                let next = tokio::select! {
                    m = inbound.message() => m,
                    _ = shutdown.wait_for(|s| *s) => {
                        end = Err(Status::unavailable("the server is shutting down; reconnect to continue the stream"));
                        break;
                    }
                    _ = tokio::time::sleep_until(wait_until) => {
                        end = Err(match stream_deadline {
                            Some(d) if d.at <= idle_until => ApiError::deadline(d.elapsed_ms()).to_grpc(),
                            _ => Status::deadline_exceeded(format!(
                                "no frame for {:.0} s (stream_idle_timeout_s); send frames more often or reopen the stream",
                                idle.as_secs_f64()
                            )),
                        });
                        break;
                    }
                };
                let msg = match next {
                    Ok(Some(m)) => m,
                    Ok(None) => break,
                    Err(s) => {
                        end = Err(s);
                        break;
                    }
                };
                // Each frame gets the default deadline, bounded by the stream's own.
                let mut deadline = Deadline::after(core.limits.default_deadline);
                if let Some(d) = stream_deadline {
                    if d.expired() {
                        end = Err(ApiError::deadline(d.elapsed_ms()).to_grpc());
                        break;
                    }
                    deadline.at = deadline.at.min(d.at);
                }
                let outcome = async {
                    core.check_rate(&caller, peer)?;
                    let (image, meta) = convert::proto_request(msg)?;
                    let meta = ctx.frame_metadata(meta)?;
                    core.localize("grpc", image, meta, None, deadline, Some(&mut window)).await
                }
                .await;
                let item = match outcome {
                    Ok(r) => {
                        ctx.observe(&r);
                        pb::stream_result::Outcome::Result(convert::proto_result(&r))
                    }
                    Err(e) => {
                        tracing::info!(frame, kind = e.kind.name(), error = %e.message, "stream frame failed");
                        pb::stream_result::Outcome::Error(frame_error(&e))
                    }
                };
                if tx.send(Ok(pb::StreamResult { frame, outcome: Some(item) })).await.is_err() {
                    break; // the client went away
                }
                frame += 1;
            }
            let code = match &end {
                Ok(()) => "OK",
                Err(s) => grpc_code_name(s.code()),
            };
            core.metrics.observe_request("grpc", "LocalizeStream", code, t0.elapsed().as_secs_f64());
            if let Err(s) = end {
                let _ = tx.send(Err(s)).await;
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx)) as ResultStream))
    }

    async fn list_maps(&self, req: Request<pb::ListMapsRequest>) -> Result<Response<pb::ListMapsResponse>, Status> {
        let t0 = Instant::now();
        let r = (|| {
            self.authenticate(&req)?;
            let maps = self.core.maps()?;
            let last_reload_failure = self.core.last_reload_failure().map(|f| pb::ReloadFailure {
                error: f.error,
                kept_generation: f.kept_generation,
                at_unix_s: f.at_unix_s,
            });
            Ok::<_, ApiError>(pb::ListMapsResponse { maps: maps.iter().map(convert::proto_map).collect(), last_reload_failure })
        })()
        .map(Response::new)
        .map_err(Status::from);
        self.record("ListMaps", t0, &r);
        r
    }

    async fn check_coverage(
        &self,
        req: Request<pb::CheckCoverageRequest>,
    ) -> Result<Response<pb::CheckCoverageResponse>, Status> {
        let t0 = Instant::now();
        let r = (|| {
            self.authenticate(&req)?;
            let q = req.get_ref();
            let map_ids = self.core.coverage(q.latitude, q.longitude, q.radius_m)?;
            Ok::<_, ApiError>(pb::CheckCoverageResponse { covered: !map_ids.is_empty(), map_ids })
        })()
        .map(Response::new)
        .map_err(Status::from);
        self.record("CheckCoverage", t0, &r);
        r
    }
}
