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

/// Keeps freed heap memory in the process for the next query. A query allocates tens of MB of
/// short-lived buffers (decoded image, network input, correlation tiles); glibc by default maps
/// the large ones afresh and returns the heap's top to the kernel, so every query paid page
/// faults on zeroed pages again: 4 % of all samples on a 1536×1024 query, and preprocessing ran
/// 2.6–3.0 ms instead of 5.2–5.8. Both limits are needed (either alone moved nothing). RSS then
/// stays at its high-water mark, which the admission limit bounds. A `GLIBC_TUNABLES` setting
/// of the operator's for malloc is left alone.
pub fn retain_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        if std::env::var("GLIBC_TUNABLES").is_ok_and(|v| v.contains("glibc.malloc.")) {
            return;
        }
        const LIMIT: libc::c_int = 256 << 20;
        // SAFETY: mallopt only sets allocator parameters, under glibc's own lock.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, LIMIT);
            libc::mallopt(libc::M_TRIM_THRESHOLD, LIMIT);
        }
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
