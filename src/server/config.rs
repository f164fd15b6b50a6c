//! `sensloc serve` settings: flags, each with an env var, over an optional TOML file, over the
//! defaults (flag > env > file > default). One struct serves clap and the TOML parser, so a new
//! setting cannot be forgotten in one of them.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use super::auth::ApiKeys;

pub const DEFAULT_MAPS_DIR: &str = "maps";
pub const DEFAULT_HTTP_ADDR: &str = "127.0.0.1:8080";
pub const DEFAULT_GRPC_ADDR: &str = "127.0.0.1:50051";
pub const DEFAULT_MAX_BODY_BYTES: usize = 20 * 1024 * 1024;
pub const DEFAULT_MAX_METADATA_BYTES: usize = 64 * 1024;
pub const DEFAULT_MAX_PIXELS: u64 = 50_000_000;
pub const DEFAULT_DEADLINE_MS: u64 = 10_000;
pub const DEFAULT_MAX_DEADLINE_MS: u64 = 60_000;
/// The old fixed admission limit, kept for comparison (`loadtest/capacity.sh`).
pub const LEGACY_MAX_IN_FLIGHT: usize = 32;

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
    /// Localizations running or queued at once; beyond it requests get 429 at once [default: the number of CPUs + 1]
    #[arg(long, env = "SENSLOC_MAX_IN_FLIGHT")]
    pub max_in_flight: Option<usize>,
    /// On SIGTERM/SIGINT, how long in-flight requests may take to finish (s) [default: 30]
    #[arg(long, env = "SENSLOC_DRAIN_TIMEOUT_S")]
    pub drain_timeout_s: Option<f64>,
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
}

/// Per-request limits, shared by both transports.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub max_body_bytes: usize,
    pub max_metadata_bytes: usize,
    pub max_pixels: u64,
    pub default_deadline: Duration,
    pub max_deadline: Duration,
    pub max_in_flight: usize,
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
    pub limits: Limits,
    pub drain_timeout: Duration,
}

impl ServerConfig {
    /// Defaults with both listeners on ephemeral loopback ports (tests, benches), except the
    /// admission limit: tests send several requests at once on purpose, so they keep the old 32
    /// (a test of admission sets its own).
    pub fn ephemeral(maps_dir: impl Into<PathBuf>) -> Self {
        let any: SocketAddr = ([127, 0, 0, 1], 0).into();
        Self {
            maps_dir: maps_dir.into(),
            http_addr: any,
            grpc_addr: any,
            api_keys: ApiKeys::disabled(),
            limits: Limits { max_in_flight: LEGACY_MAX_IN_FLIGHT, ..Limits::default() },
            drain_timeout: Duration::from_secs_f64(DEFAULT_DRAIN_TIMEOUT_S),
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
            max_body_bytes: self.max_body_bytes.or(lower.max_body_bytes),
            max_metadata_bytes: self.max_metadata_bytes.or(lower.max_metadata_bytes),
            max_pixels: self.max_pixels.or(lower.max_pixels),
            default_deadline_ms: self.default_deadline_ms.or(lower.default_deadline_ms),
            max_deadline_ms: self.max_deadline_ms.or(lower.max_deadline_ms),
            max_in_flight: self.max_in_flight.or(lower.max_in_flight),
            drain_timeout_s: self.drain_timeout_s.or(lower.drain_timeout_s),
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
        let drain = self.drain_timeout_s.unwrap_or(DEFAULT_DRAIN_TIMEOUT_S);
        if !(drain.is_finite() && (0.0..=3600.0).contains(&drain)) {
            return Err(ConfigError::Invalid { name: "drain_timeout_s", problem: format!("{drain}"), allowed: "[0, 3600] seconds" });
        }
        let parse_addr = |s: &str| s.parse::<SocketAddr>().expect("valid built-in default address");
        let api_keys = match &self.api_keys_file {
            Some(p) => ApiKeys::from_file(p)?,
            None => ApiKeys::disabled(),
        };
        Ok(ServerConfig {
            maps_dir: self.maps.unwrap_or_else(|| PathBuf::from(DEFAULT_MAPS_DIR)),
            http_addr: self.http_addr.unwrap_or_else(|| parse_addr(DEFAULT_HTTP_ADDR)),
            grpc_addr: self.grpc_addr.unwrap_or_else(|| parse_addr(DEFAULT_GRPC_ADDR)),
            api_keys,
            limits: Limits {
                max_body_bytes,
                max_metadata_bytes,
                max_pixels,
                default_deadline: Duration::from_millis(default_ms),
                max_deadline: Duration::from_millis(max_ms),
                max_in_flight,
            },
            drain_timeout: Duration::from_secs_f64(drain),
        })
    }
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
