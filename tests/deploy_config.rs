//! The deployment's server config files (deploy/sensloc.toml in the image, the Kubernetes
//! ConfigMap's deploy/k8s/base/sensloc.toml) parse with the server's own strict TOML reader
//! (unknown keys rejected) and agree with the ports the Dockerfile and manifests expose.

use std::path::Path;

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
    // terminationGracePeriodSeconds 45 = preStop 5 + drain + margin.
    let drain = s.drain_timeout_s.expect("drain_timeout_s set explicitly");
    assert!(drain + 5.0 < 45.0, "drain {drain} s does not fit the 45 s grace period");
    assert!(s.max_in_flight.is_some_and(|n| n >= 1), "max_in_flight sizes the memory limit");
}

#[test]
fn strict_reader_rejects_unknown_keys() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "maps = \"/maps\"\nmax_inflight = 8\n").unwrap();
    assert!(ServeSettings::from_toml_file(&p).is_err(), "a misspelt key must not pass");
}
