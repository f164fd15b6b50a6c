//! Command-line front ends, one file per subcommand group.

pub mod bench;
pub mod eval;
pub mod healthcheck;
pub mod localize;
pub mod map;
pub mod serve;

/// `--map` and `--queries`, for the commands that run a queries file against a map.
#[derive(clap::Args, Clone)]
pub struct MapQueries {
    /// Map bundle folder (or a folder of bundles).
    #[arg(long, default_value = "maps/lund")]
    pub map: std::path::PathBuf,
    /// The queries file [default: <map>/queries/queries.jsonl].
    #[arg(long)]
    pub queries: Option<std::path::PathBuf>,
}

impl MapQueries {
    pub fn queries_path(&self) -> std::path::PathBuf {
        self.queries.clone().unwrap_or_else(|| self.map.join("queries/queries.jsonl"))
    }
}

/// Logs go to stderr so that stdout stays machine-readable; `RUST_LOG` filters them.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let fmt = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    // SENSLOC_LOG_FORMAT=json: one JSON object per line (span fields such as request_id included).
    let _ = if std::env::var("SENSLOC_LOG_FORMAT").is_ok_and(|v| v.eq_ignore_ascii_case("json")) {
        fmt.json().try_init()
    } else {
        fmt.try_init()
    };
}
