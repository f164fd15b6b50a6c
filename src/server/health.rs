//! gRPC health (`grpc.health.v1.Health`), from tonic-health, with one change: on shutdown every
//! `Watch` stream sends a last NOT_SERVING and ends with OK. Client-side health checking keeps
//! such a stream open for the life of the channel; left open, it would hold the drain until its
//! timeout, and every rollout would wait for it.

use std::pin::Pin;

use futures_util::{Stream, StreamExt as _};
use tokio::sync::watch;
use tonic::{Request, Response, Status};
use tonic_health::pb::health_server::{Health, HealthServer};
use tonic_health::pb::{health_check_response::ServingStatus, HealthCheckRequest, HealthCheckResponse};
use tonic_health::server::{HealthReporter, HealthService};

pub struct DrainingHealth {
    inner: HealthService,
    shutdown: watch::Receiver<bool>,
}

/// The reporter that sets statuses, and the service to route, ending watchers on `shutdown`.
pub fn service(shutdown: watch::Receiver<bool>) -> (HealthReporter, HealthServer<DrainingHealth>) {
    let reporter = HealthReporter::new();
    let inner = HealthService::from_health_reporter(reporter.clone());
    (reporter, HealthServer::new(DrainingHealth { inner, shutdown }))
}

type WatchStream = Pin<Box<dyn Stream<Item = Result<HealthCheckResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Health for DrainingHealth {
    async fn check(&self, request: Request<HealthCheckRequest>) -> Result<Response<HealthCheckResponse>, Status> {
        self.inner.check(request).await
    }

    type WatchStream = WatchStream;

    async fn watch(&self, request: Request<HealthCheckRequest>) -> Result<Response<Self::WatchStream>, Status> {
        let statuses = self.inner.watch(request).await?.into_inner();
        let mut stop = self.shutdown.clone();
        let stopped = async move {
            let _ = stop.wait_for(|s| *s).await;
        };
        let last = HealthCheckResponse { status: ServingStatus::NotServing as i32 };
        let stream = statuses.take_until(stopped).chain(futures_util::stream::once(async move { Ok(last) }));
        Ok(Response::new(Box::pin(stream)))
    }
}
