//! The deployment's server config files (deploy/sensloc.toml in the image, the Kubernetes
//! ConfigMap's deploy/k8s/base/sensloc.toml) parse with the server's own strict TOML reader
//! (unknown keys rejected) and agree with the ports the Dockerfile and manifests expose.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use sensloc::server::ServeSettings;

fn settings(rel: &str) -> ServeSettings {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    ServeSettings::from_toml_file(&p).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

#[test]
fn image_config_resolves_and_listens_on_the_exposed_ports() {
    let s = settings("deploy/sensloc.toml");
    assert_eq!(s.maps.as_deref(), Some(Path::new("/maps")));
    let cfg = s.resolve().expect("the image's default config resolves (no key file needed)");
    assert_eq!(cfg.http_addr.port(), 8080, "Dockerfile EXPOSE/HEALTHCHECK use 8080");
    assert_eq!(cfg.grpc_addr.port(), 50051, "Dockerfile EXPOSE uses 50051");
    assert!(cfg.http_addr.ip().is_unspecified(), "a container must listen on all interfaces");
}

#[test]
fn k8s_config_parses_and_fits_the_pod_spec() {
    let s = settings("deploy/k8s/base/sensloc.toml");
    assert_eq!(s.maps.as_deref(), Some(Path::new("/maps")));
    assert_eq!(s.http_addr.map(|a| a.port()), Some(8080), "containerPort http");
    assert_eq!(s.grpc_addr.map(|a| a.port()), Some(50051), "containerPort grpc");
    assert_eq!(s.api_keys_file.as_deref(), Some(Path::new("/etc/sensloc-keys/api-keys")), "Secret mount");
    // terminationGracePeriodSeconds 45 = shutdown delay + drain + margin.
    let drain = s.drain_timeout_s.expect("drain_timeout_s set explicitly");
    let delay = s.shutdown_delay_s.expect("shutdown_delay_s set explicitly (no preStop sleep)");
    assert!(drain + delay < 45.0, "delay {delay} + drain {drain} s do not fit the 45 s grace period");
    assert!(s.max_in_flight.is_some_and(|n| n >= 1), "max_in_flight sizes the memory limit");
}

#[test]
fn strict_reader_rejects_unknown_keys() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "maps = \"/maps\"\nmax_inflight = 8\n").unwrap();
    assert!(ServeSettings::from_toml_file(&p).is_err(), "a misspelt key must not pass");
}

/// Kills the server if an assertion fails before the test does.
struct KillOnDrop(Child);
impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The image's HEALTHCHECK command (`sensloc healthcheck --url ...`) against the real server,
/// started with the image's own config file (addresses and maps overridden by flags).
#[test]
fn healthcheck_command_against_the_real_server() {
    let exe = env!("CARGO_BIN_EXE_sensloc");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut child = Command::new(exe)
        .arg("serve")
        .arg("--config")
        .arg(root.join("deploy/sensloc.toml"))
        .arg("--maps")
        .arg(root.join("maps/lund"))
        .args(["--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start sensloc serve");
    let stdout = child.stdout.take().expect("piped stdout");
    let mut server = KillOnDrop(child);
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let wait_for = |prefix: &str| -> String {
        loop {
            match rx.recv_timeout(Duration::from_secs(120)) {
                Ok(l) if l.starts_with(prefix) => return l,
                Ok(_) => {}
                Err(e) => panic!("no `{prefix}` line from sensloc serve: {e}"),
            }
        }
    };
    let listening = wait_for("sensloc listening");
    let http = listening
        .split_whitespace()
        .find_map(|w| w.strip_prefix("http="))
        .unwrap_or_else(|| panic!("no http= in {listening:?}"))
        .to_string();
    wait_for("sensloc ready");
    let check = |path: &str| {
        Command::new(exe)
            .args(["healthcheck", "--url", &format!("http://{http}{path}"), "--timeout-s", "5"])
            .output()
            .expect("run sensloc healthcheck")
    };
    for path in ["/healthz", "/readyz"] {
        let out = check(path);
        assert!(out.status.success(), "{path}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stdout).contains("healthy: HTTP 200"));
    }
    let out = check("/no-such-route");
    assert!(!out.status.success(), "a 404 must fail the check");
    assert!(String::from_utf8_lossy(&out.stderr).contains("HTTP 404"), "{}", String::from_utf8_lossy(&out.stderr));
    let _ = server.0.kill();
    let _ = server.0.wait();
    let out = check("/healthz");
    assert!(!out.status.success(), "a stopped server must fail the check");
}
