//! What the server integration tests share: the demo map, its queries, one loaded engine per
//! test binary, and an in-process server on loopback.
#![allow(dead_code)] // each test binary uses its own subset

pub mod faults;

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use sensloc::client::DemoQuery;
use sensloc::server::{self, Engine, RunningServer, ServerConfig};

/// The multipart content type of `client::multipart_body`.
pub const MP: &str = "multipart/form-data; boundary=sensloc-bench-boundary-7c1f";

/// Loopback defaults with room for 32 requests in flight: these tests send several requests at
/// once on purpose (a test of admission sets its own limit).
pub fn server_config(maps: impl Into<PathBuf>) -> ServerConfig {
    let mut cfg = ServerConfig::loopback(maps);
    cfg.limits.max_in_flight = 32;
    cfg
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn maps_dir() -> PathBuf {
    root().join("maps/lund")
}

/// The demo map's engine, loaded once per test binary (loading is the slow part).
pub fn engine() -> Arc<dyn Engine> {
    static ENGINE: OnceLock<Arc<dyn Engine>> = OnceLock::new();
    ENGINE
        .get_or_init(|| server::engine::localizer_engine(&maps_dir(), Default::default()).expect("loading the lund demo map"))
        .clone()
}

pub fn queries() -> &'static [DemoQuery] {
    static Q: OnceLock<Vec<DemoQuery>> = OnceLock::new();
    Q.get_or_init(|| sensloc::client::load_queries(&maps_dir().join("queries/queries.jsonl")).expect("demo queries"))
}

/// A real server on loopback over the shared engine, once it reports ready.
pub async fn start_with(cfg: ServerConfig) -> RunningServer {
    let e = tokio::task::spawn_blocking(engine).await.unwrap();
    let srv = server::start(cfg, Box::new(move || Ok(e))).await.expect("server start");
    srv.wait_ready(Duration::from_secs(60)).await.expect("ready");
    srv
}

/// `sensloc serve --maps <maps>` of this build on ephemeral loopback ports, run from the
/// repository root (where it finds the model and the ONNX Runtime library).
pub fn serve_command(maps: &std::path::Path) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_sensloc"));
    c.args(["serve", "--maps"]).arg(maps).args(["--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"]).current_dir(root());
    c
}

/// `sensloc serve` with `extra` arguments as a child process, its stdout lines on a channel
/// (stderr discarded).
#[allow(dead_code)]
pub fn spawn_serve(maps: &std::path::Path, extra: &[&str]) -> (std::process::Child, std::sync::mpsc::Receiver<String>) {
    use std::io::BufRead as _;
    let mut child = serve_command(maps).args(extra).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    (child, rx)
}

/// Every `HASH  NAME` line of `DIR/SHA256SUMS` (relative to the repository) matches its file.
pub fn assert_matches_sha256sums(dir: &str) {
    use sha2::Digest;
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
    let sums = std::fs::read_to_string(dir.join("SHA256SUMS")).unwrap();
    for line in sums.lines().filter(|l| !l.trim().is_empty()) {
        let (want, name) = line.split_once("  ").expect("sha256sum format");
        let bytes = std::fs::read(dir.join(name.trim())).unwrap();
        assert_eq!(hex::encode(sha2::Sha256::digest(&bytes)), want, "{}", name.trim());
    }
}
