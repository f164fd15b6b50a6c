//! `sensloc serve` settings: flags, each with an env var, over an optional TOML file, over the
//! defaults (flag > env > file > default). One struct serves clap and the TOML parser, so a new
//! setting cannot be forgotten in one of them.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use super::auth::ApiKeys;
use super::rate_limit::{self, RateLimitConfig};
use super::tls::TlsFiles;

pub const DEFAULT_MAPS_DIR: &str = "maps";
pub const DEFAULT_HTTP_ADDR: &str = "127.0.0.1:8080";
pub const DEFAULT_GRPC_ADDR: &str = "127.0.0.1:50051";
pub const DEFAULT_MAX_BODY_BYTES: usize = 20 * 1024 * 1024;
pub const DEFAULT_MAX_METADATA_BYTES: usize = 64 * 1024;
pub const DEFAULT_MAX_PIXELS: u64 = 50_000_000;
pub const DEFAULT_DEADLINE_MS: u64 = 10_000;
pub const DEFAULT_MAX_DEADLINE_MS: u64 = 60_000;

/// Default admission limit: one localization per CPU plus one ready to start when a core frees
/// up (at least 3). Admitted requests share the cores, so by Little's law an overloaded server
/// answers them after ≈ max_in_flight / capacity, about one service time here, and the excess
/// gets 429 at once. The old fixed 32 let 2× capacity on 2 cores queue for seconds (p99 4.4 s
/// against 0.3 s at capacity, 1.1 GiB peak RSS instead of 0.3 GiB; docs/capacity.md), and
/// throughput does not gain from more: on 2 cores the closed loop peaks at 2–3 outstanding.
/// Exactly one per CPU sheds a few % already below capacity (a core idles between requests).
pub fn default_max_in_flight() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get()) + 1
}
pub const DEFAULT_DRAIN_TIMEOUT_S: f64 = 30.0;
/// HTTP/1 headers must arrive within this (s); hyper also runs it on an idle keep-alive wait.
pub const DEFAULT_HEADER_READ_TIMEOUT_S: f64 = 10.0;
/// A connection with no request in flight is closed after this (s).
pub const DEFAULT_IDLE_TIMEOUT_S: f64 = 60.0;
/// HTTP/2 PING interval and ack timeout (s).
pub const DEFAULT_H2_KEEPALIVE_INTERVAL_S: f64 = 20.0;
pub const DEFAULT_H2_KEEPALIVE_TIMEOUT_S: f64 = 10.0;
/// A request body must arrive whole within this of its headers (s): 20 MiB at 6 Mbit/s.
pub const DEFAULT_BODY_READ_TIMEOUT_S: f64 = 30.0;
/// Bytes of request bodies being received at once, over all connections.
pub const DEFAULT_MAX_UPLOAD_BYTES: usize = 128 * 1024 * 1024;
/// A `LocalizeStream` with no frame for this long ends with DEADLINE_EXCEEDED (s).
pub const DEFAULT_STREAM_IDLE_TIMEOUT_S: f64 = 60.0;
/// Default cap on requests waiting at once, whatever the prediction: their bodies are in memory.
pub fn default_max_queued(max_in_flight: usize) -> usize {
    4 * max_in_flight
}

/// The settings as given; every field optional so that the layers can be merged.
#[derive(Debug, Clone, Default, PartialEq, clap::Args, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeSettings {
    /// TOML file with any of the settings below (snake_case keys); flags and env vars override it.
    #[arg(long, env = "SENSLOC_CONFIG")]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Directory of map bundles; every bundle below it is loaded [default: maps]
    #[arg(long, env = "SENSLOC_MAPS")]
    pub maps: Option<PathBuf>,
    /// HTTP listen address [default: 127.0.0.1:8080]
    #[arg(long, env = "SENSLOC_HTTP_ADDR")]
    pub http_addr: Option<SocketAddr>,
    /// gRPC listen address [default: 127.0.0.1:50051]
    #[arg(long, env = "SENSLOC_GRPC_ADDR")]
    pub grpc_addr: Option<SocketAddr>,
    /// File of API keys (`KEY` or `NAME KEY` per line); without it authentication is off.
    #[arg(long, env = "SENSLOC_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// File of admin keys (same format), for `/v1/admin/*` (map reload); distinct from the API
    /// keys. Without it the admin API is disabled (403).
    #[arg(long, visible_alias = "admin-keys", env = "SENSLOC_ADMIN_KEYS_FILE")]
    pub admin_keys_file: Option<PathBuf>,
    /// File holding the secret (at least 16 bytes) that signs `fusion_state`: every replica
    /// needs the same one, and a restart keeps states valid. Without it a random key is drawn
    /// at start (states then die with the process).
    #[arg(long, env = "SENSLOC_FUSION_SECRET_FILE")]
    pub fusion_secret_file: Option<PathBuf>,
    /// Largest request body in bytes [default: 20 MiB]
    #[arg(long, env = "SENSLOC_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    /// Largest metadata JSON in bytes [default: 64 KiB]
    #[arg(long, env = "SENSLOC_MAX_METADATA_BYTES")]
    pub max_metadata_bytes: Option<usize>,
    /// Largest image in pixels, checked from the header before decoding [default: 50 000 000]
    #[arg(long, env = "SENSLOC_MAX_PIXELS")]
    pub max_pixels: Option<u64>,
    /// Deadline of a request that sends none (ms) [default: 10000]
    #[arg(long, env = "SENSLOC_DEFAULT_DEADLINE_MS")]
    pub default_deadline_ms: Option<u64>,
    /// Cap on a client-requested deadline (ms) [default: 60000]
    #[arg(long, env = "SENSLOC_MAX_DEADLINE_MS")]
    pub max_deadline_ms: Option<u64>,
    /// Localizations running at once; more wait in the queue [default: the number of CPUs + 1]
    #[arg(long, env = "SENSLOC_MAX_IN_FLIGHT")]
    pub max_in_flight: Option<usize>,
    /// Admit a request to the queue only while its predicted wait (queued × service time /
    /// max_in_flight) is under this, or under its deadline if shorter; else 429 at once with
    /// Retry-After. 0: no queue [default: two service quanta, 2 × service time / max_in_flight,
    /// measured as the server runs: about 100 ms on 2 quiet cores]
    #[arg(long, env = "SENSLOC_MAX_QUEUE_WAIT_MS")]
    pub max_queue_wait_ms: Option<u64>,
    /// Most requests waiting in the queue at once, whatever the prediction [default: 4 × max_in_flight]
    #[arg(long, env = "SENSLOC_MAX_QUEUED")]
    pub max_queued: Option<usize>,
    /// On SIGTERM/SIGINT, how long in-flight requests may take to finish (s) [default: 30]
    #[arg(long, env = "SENSLOC_DRAIN_TIMEOUT_S")]
    pub drain_timeout_s: Option<f64>,
    /// On SIGTERM/SIGINT, keep accepting and answer /readyz 503 `draining` (gRPC health
    /// NOT_SERVING) for this long before closing the listeners, so that load balancers see the
    /// drain (s) [default: 0]
    #[arg(long, env = "SENSLOC_SHUTDOWN_DELAY_S")]
    pub shutdown_delay_s: Option<f64>,
    /// HTTP/1 request headers must arrive within this; also the idle keep-alive wait (s) [default: 10]
    #[arg(long, env = "SENSLOC_HEADER_READ_TIMEOUT_S")]
    pub header_read_timeout_s: Option<f64>,
    /// A connection (HTTP/1 or HTTP/2) with no request in flight is closed after this (s) [default: 60]
    #[arg(long, env = "SENSLOC_IDLE_TIMEOUT_S")]
    pub idle_timeout_s: Option<f64>,
    /// HTTP/2 keepalive PING interval (s) [default: 20]
    #[arg(long, env = "SENSLOC_H2_KEEPALIVE_INTERVAL_S")]
    pub h2_keepalive_interval_s: Option<f64>,
    /// An HTTP/2 PING not acknowledged within this closes the connection (s) [default: 10]
    #[arg(long, env = "SENSLOC_H2_KEEPALIVE_TIMEOUT_S")]
    pub h2_keepalive_timeout_s: Option<f64>,
    /// A request body must arrive whole within this of its headers; else 408 and the
    /// connection is closed (s) [default: 30]
    #[arg(long, env = "SENSLOC_BODY_READ_TIMEOUT_S")]
    pub body_read_timeout_s: Option<f64>,
    /// Bytes of request bodies being received at once, over all connections; a body that
    /// would pass it (by Content-Length, or as it arrives) gets 429 at once [default: 128 MiB]
    #[arg(long, env = "SENSLOC_MAX_UPLOAD_BYTES")]
    pub max_upload_bytes: Option<usize>,
    /// A LocalizeStream that sends no frame for this long ends with DEADLINE_EXCEEDED (s) [default: 60]
    #[arg(long, env = "SENSLOC_STREAM_IDLE_TIMEOUT_S")]
    pub stream_idle_timeout_s: Option<f64>,
    /// Requests per second per API key (token bucket; 0 = off). Set explicitly, it also limits
    /// each client address when authentication is off [default: 20 with API keys, off without]
    #[arg(long, env = "SENSLOC_RATE_LIMIT_PER_S")]
    pub rate_limit_per_s: Option<f64>,
    /// Token-bucket size: requests a client may send at once before the rate applies [default: 40]
    #[arg(long, env = "SENSLOC_RATE_LIMIT_BURST")]
    pub rate_limit_burst: Option<u32>,
    /// Clients (keys or addresses) whose buckets are kept at once [default: 10000]
    #[arg(long, env = "SENSLOC_RATE_LIMIT_MAX_CLIENTS")]
    pub rate_limit_max_clients: Option<usize>,
    /// PEM certificate chain: with `tls_key`, both listeners serve TLS only [default: plain TCP]
    #[arg(long, env = "SENSLOC_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `tls_cert`
    #[arg(long, env = "SENSLOC_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Origins allowed by CORS, comma-separated (`https://app.example.com`) [default: none, CORS off]
    #[arg(long, env = "SENSLOC_CORS_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub cors_allowed_origins: Option<Vec<String>>,
    /// Serve the browser client (`/app`, `/maps/{id}/view`): true or false [default: true]
    #[arg(long, env = "SENSLOC_WEB_CLIENT")]
    pub web_client: Option<bool>,
    /// The matcher of a request that names none: direct, lighterglue or auto [default: the
    /// calibrated default, README "Night"]
    #[arg(long, env = "SENSLOC_MATCHER")]
    pub matcher: Option<crate::matching::Matcher>,
    /// The query long side (px) of a request that names none, in [320, 1600] [default: 800]
    #[arg(long, env = "SENSLOC_QUERY_LONG_SIDE")]
    pub query_long_side: Option<u32>,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("config file {path}: {message}")]
    Parse { path: String, message: String },
    #[error("invalid setting `{name}`: {problem} (allowed: {allowed})")]
    Invalid { name: &'static str, problem: String, allowed: &'static str },
    #[error(transparent)]
    Keys(#[from] super::auth::KeyFileError),
    #[error("invalid setting `cors_allowed_origins`: {0}")]
    Cors(String),
}

/// Per-request limits, shared by both transports.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub max_body_bytes: usize,
    pub max_metadata_bytes: usize,
    pub max_pixels: u64,
    pub default_deadline: Duration,
    pub max_deadline: Duration,
    /// Localizations running at once.
    pub max_in_flight: usize,
    /// Longest predicted wait a queued request is admitted with; None: two service quanta.
    pub max_queue_wait: Option<Duration>,
    /// Most requests waiting at once.
    pub max_queued: usize,
    /// A body must arrive whole within this of its headers.
    pub body_read_timeout: Duration,
    /// Bytes of bodies being received at once, over all connections.
    pub max_upload_bytes: usize,
    /// A stream with no frame for this long ends.
    pub stream_idle_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            max_metadata_bytes: DEFAULT_MAX_METADATA_BYTES,
            max_pixels: DEFAULT_MAX_PIXELS,
            default_deadline: Duration::from_millis(DEFAULT_DEADLINE_MS),
            max_deadline: Duration::from_millis(DEFAULT_MAX_DEADLINE_MS),
            max_in_flight: default_max_in_flight(),
            max_queue_wait: None,
            max_queued: default_max_queued(default_max_in_flight()),
            body_read_timeout: Duration::from_secs_f64(DEFAULT_BODY_READ_TIMEOUT_S),
            max_upload_bytes: DEFAULT_MAX_UPLOAD_BYTES,
            stream_idle_timeout: Duration::from_secs_f64(DEFAULT_STREAM_IDLE_TIMEOUT_S),
        }
    }
}

/// Fully resolved server configuration.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub maps_dir: PathBuf,
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub api_keys: ApiKeys,
    /// Keys for `/v1/admin/*`; disabled (the admin API answers 403) when empty.
    pub admin_keys: ApiKeys,
    pub limits: Limits,
    /// Timeouts on every connection.
    pub conn: super::conn::ConnLimits,
    pub drain_timeout: Duration,
    /// How long /readyz says `draining` before the listeners close.
    pub shutdown_delay: Duration,
    pub rate_limit: RateLimitConfig,
    /// Direct TLS on both listeners; `None`: plain TCP (behind an ingress).
    pub tls: Option<TlsFiles>,
    /// CORS origins; empty: CORS off.
    pub cors_allowed_origins: Vec<axum::http::HeaderValue>,
    /// Whether `/app` and `/maps/{id}/view` are served.
    pub web_client: bool,
    /// The pipeline's configuration (matcher, query long side; the rest calibrated defaults).
    pub localizer: crate::localizer::LocalizerConfig,
}

impl ServerConfig {
    /// Defaults with both listeners on ephemeral loopback ports (in-process servers).
    pub fn loopback(maps_dir: impl Into<PathBuf>) -> Self {
        let any: SocketAddr = ([127, 0, 0, 1], 0).into();
        Self {
            maps_dir: maps_dir.into(),
            http_addr: any,
            grpc_addr: any,
            api_keys: ApiKeys::disabled(),
            admin_keys: ApiKeys::disabled(),
            limits: Limits::default(),
            conn: super::conn::ConnLimits::default(),
            drain_timeout: Duration::from_secs_f64(DEFAULT_DRAIN_TIMEOUT_S),
            shutdown_delay: Duration::ZERO,
            rate_limit: RateLimitConfig::off(),
            tls: None,
            cors_allowed_origins: Vec::new(),
            web_client: true,
            localizer: crate::localizer::LocalizerConfig::default(),
        }
    }
}

impl ServeSettings {
    /// Reads a TOML settings file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
        toml::from_str(&text).map_err(|e| ConfigError::Parse { path: path.display().to_string(), message: e.to_string() })
    }

    /// Fills every unset field of `self` from `lower`.
    pub fn or(self, lower: ServeSettings) -> ServeSettings {
        ServeSettings {
            config: self.config.or(lower.config),
            maps: self.maps.or(lower.maps),
            http_addr: self.http_addr.or(lower.http_addr),
            grpc_addr: self.grpc_addr.or(lower.grpc_addr),
            api_keys_file: self.api_keys_file.or(lower.api_keys_file),
            fusion_secret_file: self.fusion_secret_file.or(lower.fusion_secret_file),
            admin_keys_file: self.admin_keys_file.or(lower.admin_keys_file),
            max_body_bytes: self.max_body_bytes.or(lower.max_body_bytes),
            max_metadata_bytes: self.max_metadata_bytes.or(lower.max_metadata_bytes),
            max_pixels: self.max_pixels.or(lower.max_pixels),
            default_deadline_ms: self.default_deadline_ms.or(lower.default_deadline_ms),
            max_deadline_ms: self.max_deadline_ms.or(lower.max_deadline_ms),
            max_in_flight: self.max_in_flight.or(lower.max_in_flight),
            max_queue_wait_ms: self.max_queue_wait_ms.or(lower.max_queue_wait_ms),
            max_queued: self.max_queued.or(lower.max_queued),
            drain_timeout_s: self.drain_timeout_s.or(lower.drain_timeout_s),
            shutdown_delay_s: self.shutdown_delay_s.or(lower.shutdown_delay_s),
            header_read_timeout_s: self.header_read_timeout_s.or(lower.header_read_timeout_s),
            idle_timeout_s: self.idle_timeout_s.or(lower.idle_timeout_s),
            h2_keepalive_interval_s: self.h2_keepalive_interval_s.or(lower.h2_keepalive_interval_s),
            h2_keepalive_timeout_s: self.h2_keepalive_timeout_s.or(lower.h2_keepalive_timeout_s),
            body_read_timeout_s: self.body_read_timeout_s.or(lower.body_read_timeout_s),
            max_upload_bytes: self.max_upload_bytes.or(lower.max_upload_bytes),
            stream_idle_timeout_s: self.stream_idle_timeout_s.or(lower.stream_idle_timeout_s),
            rate_limit_per_s: self.rate_limit_per_s.or(lower.rate_limit_per_s),
            rate_limit_burst: self.rate_limit_burst.or(lower.rate_limit_burst),
            rate_limit_max_clients: self.rate_limit_max_clients.or(lower.rate_limit_max_clients),
            tls_cert: self.tls_cert.or(lower.tls_cert),
            tls_key: self.tls_key.or(lower.tls_key),
            cors_allowed_origins: self.cors_allowed_origins.or(lower.cors_allowed_origins),
            web_client: self.web_client.or(lower.web_client),
            matcher: self.matcher.or(lower.matcher),
            query_long_side: self.query_long_side.or(lower.query_long_side),
        }
    }

    /// Flags/env over the config file (if any) over the defaults, checked.
    pub fn resolve(self) -> Result<ServerConfig, ConfigError> {
        let merged = match &self.config {
            Some(path) => {
                let file = Self::from_toml_file(path)?;
                self.or(file)
            }
            None => self,
        };
        merged.into_config()
    }

    fn into_config(self) -> Result<ServerConfig, ConfigError> {
        fn positive<T: PartialOrd + Default + std::fmt::Display>(
            name: &'static str,
            v: T,
            allowed: &'static str,
        ) -> Result<T, ConfigError> {
            if v > T::default() {
                Ok(v)
            } else {
                Err(ConfigError::Invalid { name, problem: format!("{v}"), allowed })
            }
        }
        let max_body_bytes = positive("max_body_bytes", self.max_body_bytes.unwrap_or(DEFAULT_MAX_BODY_BYTES), "> 0 bytes")?;
        let max_metadata_bytes =
            positive("max_metadata_bytes", self.max_metadata_bytes.unwrap_or(DEFAULT_MAX_METADATA_BYTES), "> 0 bytes")?;
        let max_pixels = positive("max_pixels", self.max_pixels.unwrap_or(DEFAULT_MAX_PIXELS), "> 0 pixels")?;
        let default_ms = positive("default_deadline_ms", self.default_deadline_ms.unwrap_or(DEFAULT_DEADLINE_MS), "> 0 ms")?;
        let max_ms = positive("max_deadline_ms", self.max_deadline_ms.unwrap_or(DEFAULT_MAX_DEADLINE_MS), "> 0 ms")?;
        if default_ms > max_ms {
            return Err(ConfigError::Invalid {
                name: "default_deadline_ms",
                problem: format!("{default_ms} exceeds max_deadline_ms {max_ms}"),
                allowed: "<= max_deadline_ms",
            });
        }
        let max_in_flight = positive("max_in_flight", self.max_in_flight.unwrap_or_else(default_max_in_flight), ">= 1")?;
        if let Some(max_queue_wait_ms) = self.max_queue_wait_ms.filter(|&w| w > max_ms) {
            return Err(ConfigError::Invalid {
                name: "max_queue_wait_ms",
                problem: format!("{max_queue_wait_ms} exceeds max_deadline_ms {max_ms}"),
                allowed: "0 (no queue) to max_deadline_ms",
            });
        }
        let max_queued = self.max_queued.unwrap_or_else(|| default_max_queued(max_in_flight));
        let drain = seconds("drain_timeout_s", self.drain_timeout_s, DEFAULT_DRAIN_TIMEOUT_S, 0.0)?;
        let shutdown_delay = seconds("shutdown_delay_s", self.shutdown_delay_s, 0.0, 0.0)?;
        let conn = super::conn::ConnLimits {
            header_read_timeout: seconds("header_read_timeout_s", self.header_read_timeout_s, DEFAULT_HEADER_READ_TIMEOUT_S, MIN_TIMEOUT_S)?,
            idle_timeout: seconds("idle_timeout_s", self.idle_timeout_s, DEFAULT_IDLE_TIMEOUT_S, MIN_TIMEOUT_S)?,
            h2_keepalive_interval: seconds("h2_keepalive_interval_s", self.h2_keepalive_interval_s, DEFAULT_H2_KEEPALIVE_INTERVAL_S, MIN_TIMEOUT_S)?,
            h2_keepalive_timeout: seconds("h2_keepalive_timeout_s", self.h2_keepalive_timeout_s, DEFAULT_H2_KEEPALIVE_TIMEOUT_S, MIN_TIMEOUT_S)?,
        };
        let body_read_timeout = seconds("body_read_timeout_s", self.body_read_timeout_s, DEFAULT_BODY_READ_TIMEOUT_S, MIN_TIMEOUT_S)?;
        let stream_idle_timeout = seconds("stream_idle_timeout_s", self.stream_idle_timeout_s, DEFAULT_STREAM_IDLE_TIMEOUT_S, MIN_TIMEOUT_S)?;
        let max_upload_bytes = self.max_upload_bytes.unwrap_or(DEFAULT_MAX_UPLOAD_BYTES);
        if max_upload_bytes < max_body_bytes {
            return Err(ConfigError::Invalid {
                name: "max_upload_bytes",
                problem: format!("{max_upload_bytes} is below max_body_bytes {max_body_bytes}"),
                allowed: ">= max_body_bytes (one largest body must fit)",
            });
        }
        let parse_addr = |s: &str| s.parse::<SocketAddr>().expect("valid built-in default address");
        let api_keys = match &self.api_keys_file {
            Some(p) => ApiKeys::from_file(p)?,
            None => ApiKeys::disabled(),
        };
        let admin_keys = match &self.admin_keys_file {
            Some(p) => ApiKeys::from_file(p)?,
            None => ApiKeys::disabled(),
        };
        if admin_keys.shares_a_key_with(&api_keys) {
            return Err(ConfigError::Invalid {
                name: "admin_keys_file",
                problem: "a key is both an API key and an admin key".into(),
                allowed: "admin keys distinct from the API keys",
            });
        }
        let rate_limit = rate_limit_config(
            self.rate_limit_per_s,
            self.rate_limit_burst,
            self.rate_limit_max_clients,
            api_keys.is_enabled(),
        )?;
        let tls = match (self.tls_cert, self.tls_key) {
            (Some(cert), Some(key)) => Some(TlsFiles { cert, key }),
            (None, None) => None,
            (c, _) => {
                return Err(ConfigError::Invalid {
                    name: if c.is_some() { "tls_key" } else { "tls_cert" },
                    problem: "missing while the other TLS file is set".into(),
                    allowed: "both tls_cert and tls_key (PEM files), or neither",
                })
            }
        };
        let cors_allowed_origins = self
            .cors_allowed_origins
            .unwrap_or_default()
            .iter()
            .map(|o| o.trim())
            .filter(|o| !o.is_empty())
            .map(super::cors::parse_origin)
            .collect::<Result<Vec<_>, _>>()
            .map_err(ConfigError::Cors)?;
        let mut localizer = crate::localizer::LocalizerConfig::default();
        if let Some(p) = &self.fusion_secret_file {
            let text = std::fs::read_to_string(p).map_err(|e| ConfigError::Read { path: p.display().to_string(), source: e })?;
            let secret = text.trim();
            if secret.len() < 16 {
                return Err(ConfigError::Invalid { name: "fusion_secret_file", problem: format!("the secret is {} bytes", secret.len()), allowed: "at least 16 bytes (32 random bytes recommended, e.g. `openssl rand -hex 32`)" });
            }
            localizer.fusion_secret = Some(secret.to_string());
        }
        if let Some(m) = self.matcher {
            localizer.default_matcher = m;
        }
        if let Some(side) = self.query_long_side {
            let (lo, hi) = crate::sensor::validate::QUERY_LONG_SIDE_RANGE;
            if !(lo..=hi).contains(&side) {
                return Err(ConfigError::Invalid { name: "query_long_side", problem: format!("{side} is out of range"), allowed: "[320, 1600] pixels" });
            }
            localizer.long_side = side;
        }
        Ok(ServerConfig {
            maps_dir: self.maps.unwrap_or_else(|| PathBuf::from(DEFAULT_MAPS_DIR)),
            http_addr: self.http_addr.unwrap_or_else(|| parse_addr(DEFAULT_HTTP_ADDR)),
            grpc_addr: self.grpc_addr.unwrap_or_else(|| parse_addr(DEFAULT_GRPC_ADDR)),
            api_keys,
            admin_keys,
            limits: Limits {
                max_body_bytes,
                max_metadata_bytes,
                max_pixels,
                default_deadline: Duration::from_millis(default_ms),
                max_deadline: Duration::from_millis(max_ms),
                max_in_flight,
                max_queue_wait: self.max_queue_wait_ms.map(Duration::from_millis),
                max_queued,
                body_read_timeout,
                max_upload_bytes,
                stream_idle_timeout,
            },
            conn,
            drain_timeout: drain,
            shutdown_delay,
            rate_limit,
            tls,
            cors_allowed_origins,
            web_client: self.web_client.unwrap_or(true),
            localizer,
        })
    }
}

/// Shortest connection or stream timeout (s): below it a slow but honest client cannot finish.
const MIN_TIMEOUT_S: f64 = 0.1;

/// A duration setting in seconds, in `[min, 3600]`.
fn seconds(name: &'static str, v: Option<f64>, default: f64, min: f64) -> Result<Duration, ConfigError> {
    let v = v.unwrap_or(default);
    if v.is_finite() && (min..=3600.0).contains(&v) {
        Ok(Duration::from_secs_f64(v))
    } else {
        let allowed = if min == 0.0 { "[0, 3600] seconds" } else { "[0.1, 3600] seconds" };
        Err(ConfigError::Invalid { name, problem: format!("{v}"), allowed })
    }
}

/// The rate-limit defaults: per key when keys are on; per address only when a rate is set.
fn rate_limit_config(
    per_s: Option<f64>,
    burst: Option<u32>,
    max_clients: Option<usize>,
    keys_on: bool,
) -> Result<RateLimitConfig, ConfigError> {
    // Behind an ingress every anonymous client shares the ingress's address, so limiting
    // addresses by default would throttle everyone as one client.
    let per_address = per_s.is_some() && !keys_on;
    let per_s = per_s.unwrap_or(if keys_on { rate_limit::DEFAULT_RATE_PER_S } else { 0.0 });
    if !(per_s.is_finite() && (0.0..=1.0e6).contains(&per_s)) {
        return Err(ConfigError::Invalid { name: "rate_limit_per_s", problem: format!("{per_s}"), allowed: "[0, 1e6] requests/s (0 = off)" });
    }
    let burst = burst.unwrap_or(rate_limit::DEFAULT_BURST);
    if burst == 0 {
        return Err(ConfigError::Invalid { name: "rate_limit_burst", problem: "0".into(), allowed: ">= 1 requests" });
    }
    let max_clients = max_clients.unwrap_or(rate_limit::DEFAULT_MAX_CLIENTS);
    if max_clients == 0 {
        return Err(ConfigError::Invalid { name: "rate_limit_max_clients", problem: "0".into(), allowed: ">= 1" });
    }
    Ok(RateLimitConfig { per_s, burst, max_clients, per_address })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        s: ServeSettings,
    }

    #[test]
    fn defaults() {
        let c = ServeSettings::default().resolve().unwrap();
        assert_eq!(c.maps_dir, PathBuf::from("maps"));
        assert_eq!(c.http_addr.to_string(), DEFAULT_HTTP_ADDR);
        assert_eq!(c.grpc_addr.to_string(), DEFAULT_GRPC_ADDR);
        assert_eq!(c.limits, Limits::default());
        assert_eq!(c.limits.max_body_bytes, 20 * 1024 * 1024);
        assert_eq!(c.limits.default_deadline, Duration::from_secs(10));
        assert!(!c.api_keys.is_enabled());
        assert!(!c.rate_limit.is_on(), "no keys and no rate set: no rate limit");
        assert!(c.tls.is_none());
        assert!(c.cors_allowed_origins.is_empty());
    }

    #[test]
    fn security_settings() {
        let dir = tempfile::tempdir().unwrap();
        let keys = dir.path().join("keys");
        std::fs::write(&keys, "alice alice-key-0123456789\n").unwrap();
        let c = ServeSettings { api_keys_file: Some(keys.clone()), ..Default::default() }.resolve().unwrap();
        assert_eq!((c.rate_limit.per_s, c.rate_limit.burst, c.rate_limit.per_address), (20.0, 40, false));
        let c = ServeSettings { rate_limit_per_s: Some(5.0), ..Default::default() }.resolve().unwrap();
        assert!(c.rate_limit.per_address && c.rate_limit.is_on());
        let c = ServeSettings { api_keys_file: Some(keys), rate_limit_per_s: Some(0.0), ..Default::default() }.resolve().unwrap();
        assert!(!c.rate_limit.is_on());
        let e = ServeSettings { rate_limit_per_s: Some(f64::INFINITY), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("rate_limit_per_s"), "{e}");
        let e = ServeSettings { rate_limit_burst: Some(0), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("rate_limit_burst"), "{e}");
        let e = ServeSettings { tls_cert: Some("c.pem".into()), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("tls_key"), "{e}");
        let path = dir.path().join("serve.toml");
        std::fs::write(&path, "cors_allowed_origins = [\"https://a.example\", \"http://localhost:3000\"]\ntls_cert = \"c.pem\"\ntls_key = \"k.pem\"\n").unwrap();
        let c = ServeSettings { config: Some(path.clone()), ..Default::default() }.resolve().unwrap();
        assert_eq!(c.cors_allowed_origins.len(), 2);
        assert_eq!(c.tls.unwrap().key, PathBuf::from("k.pem"));
        let cli = Cli::try_parse_from(["x", "--cors-allowed-origins", "https://a.example,https://b.example"]).unwrap();
        assert_eq!(cli.s.resolve().unwrap().cors_allowed_origins.len(), 2);
        let e = ServeSettings { cors_allowed_origins: Some(vec!["https://a.example/".into()]), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("cors_allowed_origins"), "{e}");
    }

    #[test]
    fn flag_over_file_over_default() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("serve.toml");
        std::fs::write(&path, "http_addr = \"0.0.0.0:9000\"\nmax_in_flight = 4\nmaps = \"/srv/maps\"\n").unwrap();
        let cli = Cli::try_parse_from(["x", "--config", path.to_str().unwrap(), "--max-in-flight", "8"]).unwrap();
        let c = cli.s.resolve().unwrap();
        assert_eq!(c.http_addr.to_string(), "0.0.0.0:9000");
        assert_eq!(c.limits.max_in_flight, 8);
        assert_eq!(c.maps_dir, PathBuf::from("/srv/maps"));
        assert_eq!(c.grpc_addr.to_string(), DEFAULT_GRPC_ADDR);
    }

    #[test]
    fn admin_keys_file_flag_and_alias() {
        let dir = tempfile::tempdir().unwrap();
        let (users, admins) = (dir.path().join("users"), dir.path().join("admins"));
        std::fs::write(&users, "app user-0123456789abcdef\n").unwrap();
        std::fs::write(&admins, "ops admin-0123456789abcdef\n").unwrap();
        for flag in ["--admin-keys-file", "--admin-keys"] {
            let cli = Cli::try_parse_from(["x", "--api-keys-file", users.to_str().unwrap(), flag, admins.to_str().unwrap()]).unwrap();
            let c = cli.s.resolve().unwrap();
            assert_eq!(c.admin_keys.names(), ["ops"]);
            assert_eq!(c.api_keys.names(), ["app"]);
        }
        assert!(!ServeSettings::default().resolve().unwrap().admin_keys.is_enabled());
    }

    #[test]
    fn bad_settings_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("serve.toml");
        std::fs::write(&path, "max_inflight = 4\n").unwrap();
        let e = ServeSettings { config: Some(path), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("max_inflight"), "{e}");
        let e = ServeSettings { max_in_flight: Some(0), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("max_in_flight"), "{e}");
        let e = ServeSettings { drain_timeout_s: Some(f64::NAN), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("drain_timeout_s"), "{e}");
        let e = ServeSettings { default_deadline_ms: Some(90_000), ..Default::default() }.resolve().unwrap_err();
        assert!(e.to_string().contains("max_deadline_ms"), "{e}");
    }
}
