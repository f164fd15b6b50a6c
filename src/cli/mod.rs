//! Command-line front ends, one file per subcommand group.

pub mod bench;
pub mod calibrate;
pub mod eval;
pub mod localize;
pub mod map;

/// Logs go to stderr so that stdout stays machine-readable; `RUST_LOG` filters them.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}
