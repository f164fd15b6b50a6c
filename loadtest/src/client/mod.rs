//! One request to the server, over either transport, classified the same way.

pub mod grpc;
pub mod http;

use std::collections::BTreeMap;
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::Path;

use bytes::Bytes;
use futures_util::future::BoxFuture;
use sensloc::client::{load_queries, multipart_body};
use sensloc::server::convert;
use sensloc::server::proto::v1 as pb;

/// Where the load goes.
#[derive(Debug, Clone, PartialEq)]
pub enum Target {
    /// Multipart `POST` to `path` (`/v1/localize` or `/v1/maps/{id}/localize`).
    Http { authority: String, path: String },
    /// `sensloc.v1.Localization/Localize`.
    Grpc { authority: String },
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TargetError {
    #[error("target `{0}`: expected http://HOST:PORT[/path] or grpc://HOST:PORT")]
    Scheme(String),
    #[error("target `{0}`: no HOST:PORT")]
    NoAuthority(String),
    #[error("target `{0}`: a gRPC target takes no path")]
    GrpcPath(String),
    #[error("target `{target}`: cannot resolve `{authority}`: {message}")]
    Resolve { target: String, authority: String, message: String },
    #[error("target `{target}` resolves to {addr}, which is not loopback; pass --allow-remote to load a remote server")]
    NotLoopback { target: String, addr: SocketAddr },
}

impl Target {
    pub fn parse(s: &str) -> Result<Self, TargetError> {
        let (grpc, rest) = if let Some(r) = s.strip_prefix("http://") {
            (false, r)
        } else if let Some(r) = s.strip_prefix("grpc://") {
            (true, r)
        } else {
            return Err(TargetError::Scheme(s.into()));
        };
        let (authority, path) = match rest.find('/') {
            Some(i) => (&rest[..i], &rest[i..]),
            None => (rest, ""),
        };
        if authority.is_empty() {
            return Err(TargetError::NoAuthority(s.into()));
        }
        if grpc {
            if !(path.is_empty() || path == "/") {
                return Err(TargetError::GrpcPath(s.into()));
            }
            return Ok(Target::Grpc { authority: authority.into() });
        }
        let path = if path.is_empty() || path == "/" { "/v1/localize" } else { path };
        Ok(Target::Http { authority: authority.into(), path: path.into() })
    }

    pub fn authority(&self) -> &str {
        match self {
            Target::Http { authority, .. } | Target::Grpc { authority } => authority,
        }
    }

    pub fn is_grpc(&self) -> bool {
        matches!(self, Target::Grpc { .. })
    }

    /// Every address the host resolves to must be loopback unless `allow_remote`.
    pub fn check_loopback(&self, allow_remote: bool) -> Result<(), TargetError> {
        let addrs: Vec<SocketAddr> = self
            .authority()
            .to_socket_addrs()
            .map_err(|e| TargetError::Resolve { target: self.to_string(), authority: self.authority().into(), message: e.to_string() })?
            .collect();
        if addrs.is_empty() {
            return Err(TargetError::Resolve { target: self.to_string(), authority: self.authority().into(), message: "no address".into() });
        }
        if allow_remote {
            return Ok(());
        }
        match addrs.iter().find(|a| !a.ip().is_loopback()) {
            Some(a) => Err(TargetError::NotLoopback { target: self.to_string(), addr: *a }),
            None => Ok(()),
        }
    }
}

impl std::fmt::Display for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Target::Http { authority, path } => write!(f, "http://{authority}{path}"),
            Target::Grpc { authority } => write!(f, "grpc://{authority}"),
        }
    }
}

/// The requests, encoded once before the clock starts; request i uses item `i % len`.
#[derive(Debug, Clone)]
pub struct Workload {
    pub ids: Vec<String>,
    pub multipart: Vec<Bytes>,
    pub grpc: Vec<pb::LocalizeRequest>,
}

impl Workload {
    /// From a `queries.jsonl` file; `limit` keeps only the first queries.
    pub fn from_queries_file(path: &Path, limit: Option<usize>) -> anyhow::Result<Self> {
        let mut queries = load_queries(path)?;
        if let Some(n) = limit {
            anyhow::ensure!(n > 0, "--limit-queries must be at least 1");
            queries.truncate(n);
        }
        let mut w = Workload { ids: Vec::new(), multipart: Vec::new(), grpc: Vec::new() };
        for q in &queries {
            let meta = serde_json::to_vec(&q.request_json)?;
            w.ids.push(q.id.clone());
            w.multipart.push(Bytes::from(multipart_body(&q.image, Some(&meta))));
            w.grpc.push(convert::metadata_to_proto(q.image.clone(), &q.request).map_err(|e| anyhow::anyhow!("{}: {e}", q.id))?);
        }
        Ok(w)
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

/// How one request ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StatusClass {
    Ok,
    /// HTTP 429 / gRPC RESOURCE_EXHAUSTED: the server shed the request.
    Rejected,
    ClientError,
    ServerError,
    /// No answer before the client's timeout (counted from the scheduled send time).
    Timeout,
    /// The connection failed (refused, reset) before any status.
    Transport,
    /// The open loop had `max_outstanding` requests waiting, so this one was never sent.
    NotSent,
    /// Still waiting when the run was interrupted.
    Cancelled,
}

impl StatusClass {
    pub fn from_http(code: u16) -> Self {
        match code {
            200..=299 => StatusClass::Ok,
            429 => StatusClass::Rejected,
            400..=499 => StatusClass::ClientError,
            _ => StatusClass::ServerError,
        }
    }

    pub fn from_grpc(code: tonic::Code) -> Self {
        use tonic::Code::*;
        match code {
            Ok => StatusClass::Ok,
            ResourceExhausted => StatusClass::Rejected,
            InvalidArgument | NotFound | AlreadyExists | PermissionDenied | FailedPrecondition | OutOfRange | Unauthenticated
            | Aborted | Cancelled => StatusClass::ClientError,
            Unknown | DeadlineExceeded | Unimplemented | Internal | Unavailable | DataLoss => StatusClass::ServerError,
        }
    }
}

/// The answer to one request.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub class: StatusClass,
    /// The server's per-stage `timing_ms` of a successful answer (the localizer's profile).
    pub stages_ms: BTreeMap<String, f64>,
    /// A rejection's advice on when to retry (`retry-after-ms` or `Retry-After` over HTTP,
    /// `grpc-retry-pushback-ms` over gRPC), when it gave one.
    pub retry_after: Option<std::time::Duration>,
}

impl Outcome {
    pub fn of(class: StatusClass) -> Self {
        Self { class, stages_ms: BTreeMap::new(), retry_after: None }
    }
    pub fn rejected(retry_after: Option<std::time::Duration>) -> Self {
        Self { retry_after, ..Self::of(StatusClass::Rejected) }
    }
}

/// A retry advice header's value as milliseconds or seconds (both whole numbers).
pub fn retry_after_from(ms: Option<&str>, seconds: Option<&str>) -> Option<std::time::Duration> {
    let whole = |v: &str| v.trim().parse::<u64>().ok();
    ms.and_then(whole).map(std::time::Duration::from_millis).or_else(|| seconds.and_then(whole).map(std::time::Duration::from_secs))
}

/// Sends request `i`; the future owns what it needs, so it can be spawned at its due time.
pub trait Sender: Send + Sync + 'static {
    fn send(&self, i: u64) -> BoxFuture<'static, Outcome>;
}

/// The real client for a target.
pub async fn connect(target: &Target, workload: Workload, max_outstanding: usize) -> anyhow::Result<std::sync::Arc<dyn Sender>> {
    anyhow::ensure!(!workload.is_empty(), "no queries to send");
    Ok(match target {
        Target::Http { authority, path } => {
            std::sync::Arc::new(http::HttpSender::new(&format!("http://{authority}{path}"), workload, max_outstanding)?)
        }
        Target::Grpc { authority } => std::sync::Arc::new(grpc::GrpcSender::connect(authority, workload).await?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_parse() {
        assert_eq!(
            Target::parse("http://127.0.0.1:8080").unwrap(),
            Target::Http { authority: "127.0.0.1:8080".into(), path: "/v1/localize".into() }
        );
        assert_eq!(
            Target::parse("http://localhost:8080/v1/maps/lund/localize").unwrap(),
            Target::Http { authority: "localhost:8080".into(), path: "/v1/maps/lund/localize".into() }
        );
        assert_eq!(Target::parse("grpc://[::1]:50051").unwrap(), Target::Grpc { authority: "[::1]:50051".into() });
        assert!(matches!(Target::parse("https://x:1"), Err(TargetError::Scheme(_))));
        assert!(matches!(Target::parse("grpc://x:1/v1"), Err(TargetError::GrpcPath(_))));
        assert!(matches!(Target::parse("http:///v1"), Err(TargetError::NoAuthority(_))));
    }

    #[test]
    fn only_loopback_without_allow_remote() {
        assert!(Target::parse("http://127.0.0.1:8080").unwrap().check_loopback(false).is_ok());
        assert!(Target::parse("grpc://[::1]:1").unwrap().check_loopback(false).is_ok());
        let remote = Target::parse("http://192.0.2.7:80").unwrap();
        assert!(matches!(remote.check_loopback(false), Err(TargetError::NotLoopback { .. })));
        assert!(remote.check_loopback(true).is_ok());
    }

    #[test]
    fn statuses_are_classified() {
        assert_eq!(StatusClass::from_http(200), StatusClass::Ok);
        assert_eq!(StatusClass::from_http(429), StatusClass::Rejected);
        assert_eq!(StatusClass::from_http(422), StatusClass::ClientError);
        assert_eq!(StatusClass::from_http(504), StatusClass::ServerError);
        assert_eq!(StatusClass::from_grpc(tonic::Code::ResourceExhausted), StatusClass::Rejected);
        assert_eq!(StatusClass::from_grpc(tonic::Code::InvalidArgument), StatusClass::ClientError);
        assert_eq!(StatusClass::from_grpc(tonic::Code::Internal), StatusClass::ServerError);
    }
}
