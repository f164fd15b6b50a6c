//! Security features of `sensloc serve` against real servers on loopback over the demo map:
//! per-key and per-address rate limits (HTTP 429 + Retry-After, gRPC RESOURCE_EXHAUSTED, the
//! metric), direct TLS (a self-signed certificate made at test time; HTTPS and gRPC over TLS;
//! start-up errors for bad files) and CORS (off by default; exactly the listed origins).

use std::time::Duration;

use sensloc::client::{multipart_body, Client};
use sensloc::server::proto::v1 as pb;
use sensloc::server::rate_limit::RateLimitConfig;
use sensloc::server::tls::TlsFiles;
use sensloc::server;

mod common;
use common::{maps_dir, queries, start_with, MP};

const ALICE: &str = "alice-key-0123456789";
const BOB: &str = "bob-key-0123456789abc";

async fn get_as(c: &Client, path: &str, key: &str) -> (u16, Option<String>, String) {
    let r = c.http.get(format!("{}{path}", c.base)).header("x-api-key", key).send().await.unwrap();
    let retry = r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string());
    (r.status().as_u16(), retry, r.text().await.unwrap())
}

fn with_key<T>(msg: T, key: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut().insert("x-api-key", key.parse().unwrap());
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn per_key_rate_limit_gives_429_then_recovers_and_spares_other_keys() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, format!("alice {ALICE}\nbob {BOB}\n")).unwrap();
    let mut cfg = common::server_config(maps_dir());
    cfg.api_keys = server::auth::ApiKeys::from_file(&keys).unwrap();
    // Slow enough that a loaded machine cannot refill a token between the calls below.
    cfg.rate_limit = RateLimitConfig { per_s: 0.2, burst: 3, max_clients: 100, per_address: false };
    let srv = start_with(cfg).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();

    // A burst of 3: three calls pass, the 4th is refused.
    let q = &queries()[0];
    let body = multipart_body(&q.image, Some(&serde_json::to_vec(&q.request_json).unwrap()));
    for _ in 0..3 {
        assert_eq!(get_as(&c, "/v1/maps", ALICE).await.0, 200);
    }
    let (s, retry, text) = get_as(&c, "/v1/maps", ALICE).await;
    assert_eq!(s, 429, "{text}");
    assert_eq!(retry.as_deref(), Some("5"), "429 without the time to the next token as Retry-After");
    assert!(text.contains("rate limit exceeded for API key 'alice'") && text.contains("0.2 requests/s") && text.contains("burst of 3"), "{text}");
    assert!(text.contains("rate_limited") && !text.contains(ALICE), "{text}");
    // A refused localization: 429 before the body is parsed.
    let r = c.http.post(format!("{}/v1/localize", c.base)).header("content-type", MP).header("x-api-key", ALICE).body(body.clone()).send().await.unwrap();
    assert_eq!(r.status(), 429);
    // Another key is unaffected, over both transports.
    assert_eq!(get_as(&c, "/v1/maps", BOB).await.0, 200);
    let mut g = c.grpc.clone();
    assert!(g.list_maps(with_key(pb::ListMapsRequest {}, BOB)).await.is_ok());
    // gRPC shares the bucket: RESOURCE_EXHAUSTED with retry-after, for calls and stream frames.
    let e = g.list_maps(with_key(pb::ListMapsRequest {}, ALICE)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e}");
    assert!(e.message().contains("rate limit exceeded for API key 'alice'"), "{e}");
    assert_eq!(e.metadata().get("retry-after").map(|v| v.to_str().unwrap()), Some("5"));
    let frame = pb::LocalizeRequest { image: q.image.clone(), ..Default::default() };
    let results: Vec<pb::StreamResult> = {
        use futures_util::StreamExt;
        let out = g.localize_stream(with_key(tokio_stream::iter(vec![frame]), ALICE)).await.unwrap().into_inner();
        out.map(|r| r.expect("stream item")).collect().await
    };
    match results.first().and_then(|r| r.outcome.as_ref()) {
        Some(pb::stream_result::Outcome::Error(e)) => {
            assert_eq!(e.code, "RESOURCE_EXHAUSTED", "{e:?}");
            assert!(e.message.contains("rate limit"), "{e:?}");
        }
        other => panic!("a stream frame over the rate limit was not refused: {other:?}"),
    }
    // Wait for one token (5 s at 0.2/s): alice is served again, by a real localization.
    tokio::time::sleep(Duration::from_millis(5100)).await;
    let r = c.http.post(format!("{}/v1/localize", c.base)).header("content-type", MP).header("x-api-key", ALICE).body(body).send().await.unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    // The metric counts refusals by key name, never by secret.
    let text = c.http.get(format!("{}/metrics", c.base)).send().await.unwrap().text().await.unwrap();
    let line = text.lines().find(|l| l.starts_with("sensloc_rate_limited_total{key=\"alice\"}")).unwrap_or_else(|| panic!("no rate_limited series in\n{text}"));
    let n: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
    assert!(n >= 4.0, "{line}");
    assert!(!text.contains("sensloc_rate_limited_total{key=\"bob\"}") && !text.contains(ALICE) && !text.contains(BOB), "{text}");
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_keys_an_explicit_rate_limits_each_address() {
    let mut cfg = common::server_config(maps_dir());
    cfg.rate_limit = RateLimitConfig { per_s: 0.2, burst: 2, max_clients: 100, per_address: true };
    let srv = start_with(cfg).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    for _ in 0..2 {
        assert_eq!(get_as(&c, "/v1/maps", "").await.0, 200);
    }
    let (s, retry, text) = get_as(&c, "/v1/maps", "").await;
    assert_eq!((s, retry.as_deref()), (429, Some("5")), "{text}");
    assert!(text.contains("client address 127.0.0.1"), "{text}");
    // Open routes are never limited.
    for _ in 0..5 {
        assert_eq!(c.http.get(format!("{}/healthz", c.base)).send().await.unwrap().status(), 200);
    }
    let e = c.grpc.clone().list_maps(pb::ListMapsRequest {}).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    let text = c.http.get(format!("{}/metrics", c.base)).send().await.unwrap().text().await.unwrap();
    assert!(text.contains("sensloc_rate_limited_total{key=\"anonymous\"} 2"), "{text}");
    assert_eq!(srv.core.rate_limit.tracked(), 1);
    srv.shutdown().await;
}

fn self_signed(dir: &std::path::Path, name: &str) -> (TlsFiles, String) {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let cert = dir.join(format!("{name}.crt"));
    let key = dir.join(format!("{name}.key"));
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.key_pair.serialize_pem()).unwrap();
    (TlsFiles { cert, key }, ck.cert.pem())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_listener_serves_https_and_grpc_and_refuses_bad_files() {
    #[allow(deprecated)]
    let _ = tokio_rustls::rustls::crypto::ring::default_provider().install_default();
    let dir = tempfile::tempdir().unwrap();
    let (files, pem) = self_signed(dir.path(), "a");
    let (other, _) = self_signed(dir.path(), "b");

    // Start-up errors name the file and the problem.
    let garbage = dir.path().join("garbage.pem");
    std::fs::write(&garbage, "not a pem file\n").unwrap();
    let bad = [
        (TlsFiles { cert: dir.path().join("missing.crt"), key: files.key.clone() }, "cannot read the TLS certificate file"),
        (TlsFiles { cert: garbage.clone(), key: files.key.clone() }, "holds no certificate"),
        (TlsFiles { cert: files.cert.clone(), key: garbage.clone() }, "holds no private key"),
        (TlsFiles { cert: files.cert.clone(), key: other.key.clone() }, "does not match the certificate"),
    ];
    for (tls, needle) in bad {
        let mut cfg = common::server_config(maps_dir());
        cfg.tls = Some(tls);
        let err = match server::start(cfg, Box::new(|| anyhow::bail!("the loader must not run"))).await {
            Ok(_) => panic!("started with bad TLS files ({needle})"),
            Err(e) => format!("{e:#}"),
        };
        assert!(err.contains(needle), "{err:?} lacks {needle:?}");
    }

    let mut cfg = common::server_config(maps_dir());
    cfg.tls = Some(files);
    let srv = start_with(cfg).await;
    let https = reqwest::Client::builder()
        .use_rustls_tls()
        .add_root_certificate(reqwest::Certificate::from_pem(pem.as_bytes()).unwrap())
        .resolve("localhost", srv.http_addr)
        .build()
        .unwrap();
    let base = format!("https://localhost:{}", srv.http_addr.port());
    let r = https.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    // A real localization over HTTPS.
    let q = &queries()[0];
    let body = multipart_body(&q.image, Some(&serde_json::to_vec(&q.request_json).unwrap()));
    let r = https.post(format!("{base}/v1/localize")).header("content-type", MP).body(body).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    assert!(v["status"].is_string(), "{v}");
    // A client that does not trust the certificate fails the handshake.
    let untrusting = reqwest::Client::builder().use_rustls_tls().resolve("localhost", srv.http_addr).build().unwrap();
    assert!(untrusting.get(format!("{base}/readyz")).send().await.is_err(), "an untrusted certificate was accepted");
    // Plain HTTP on the TLS port gets no answer.
    let plain = reqwest::Client::new();
    assert!(plain.get(format!("http://{}/readyz", srv.http_addr)).send().await.is_err(), "plain HTTP answered on the TLS listener");

    // gRPC over TLS (ALPN h2).
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&pem))
        .domain_name("localhost");
    let channel = tonic::transport::Endpoint::from_shared(format!("https://127.0.0.1:{}", srv.grpc_addr.port()))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut g = pb::localization_client::LocalizationClient::new(channel)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    let maps = g.list_maps(pb::ListMapsRequest {}).await.unwrap().into_inner();
    assert!(maps.maps.iter().any(|m| m.id == "lund"));
    let req = sensloc::server::convert::metadata_to_proto(q.image.clone(), &q.request).unwrap();
    let res = g.localize(req).await.unwrap().into_inner();
    assert_eq!(res.map, "lund");
    let report = srv.shutdown().await;
    assert!(report.drained, "{report:?}");
}

async fn preflight(c: &Client, origin: &str) -> reqwest::Response {
    c.http
        .request(reqwest::Method::OPTIONS, format!("{}/v1/localize", c.base))
        .header("origin", origin)
        .header("access-control-request-method", "POST")
        .header("access-control-request-headers", "content-type,x-api-key")
        .send()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_is_off_by_default_and_exact_when_configured() {
    const APP: &str = "https://app.example.com";
    const EVIL: &str = "https://evil.example.com";
    // Off: no CORS header on a preflight or on a cross-origin GET.
    let srv = start_with(common::server_config(maps_dir())).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let r = preflight(&c, APP).await;
    assert!(r.headers().get("access-control-allow-origin").is_none(), "CORS header with CORS off: {:?}", r.headers());
    let r = c.http.get(format!("{}/v1/maps", c.base)).header("origin", APP).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().keys().all(|k| !k.as_str().starts_with("access-control-")), "{:?}", r.headers());
    srv.shutdown().await;

    // On for APP only.
    let mut cfg = common::server_config(maps_dir());
    cfg.cors_allowed_origins = vec![server::cors::parse_origin(APP).unwrap()];
    let srv = start_with(cfg).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let r = preflight(&c, APP).await;
    assert_eq!(r.status(), 200);
    let h = r.headers();
    assert_eq!(h["access-control-allow-origin"], APP);
    let methods = h["access-control-allow-methods"].to_str().unwrap();
    assert!(methods.contains("POST"), "{methods}");
    let allowed = h["access-control-allow-headers"].to_str().unwrap().to_ascii_lowercase();
    assert!(allowed.contains("x-api-key") && allowed.contains("content-type"), "{allowed}");
    let r = preflight(&c, EVIL).await;
    assert!(r.headers().get("access-control-allow-origin").is_none(), "{EVIL} allowed: {:?}", r.headers());
    let r = c.http.get(format!("{}/v1/maps", c.base)).header("origin", APP).send().await.unwrap();
    assert_eq!(r.headers()["access-control-allow-origin"], APP);
    let exposed = r.headers()["access-control-expose-headers"].to_str().unwrap().to_ascii_lowercase();
    assert!(exposed.contains("x-request-id") && exposed.contains("retry-after"), "{exposed}");
    let r = c.http.get(format!("{}/v1/maps", c.base)).header("origin", EVIL).send().await.unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    srv.shutdown().await;
}

/// The browser client: its pages are open but carry the CSP and hold no data; the data they
/// show (`/v1/maps/{id}/scene`) need the key and follow CORS like every API route; operators can
/// turn the pages off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn web_client_pages_carry_the_csp_and_their_data_the_api_key_and_cors() {
    const APP: &str = "https://app.example.com";
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, format!("alice {ALICE}\n")).unwrap();
    let mut cfg = common::server_config(maps_dir());
    cfg.api_keys = server::auth::ApiKeys::from_file(&keys).unwrap();
    cfg.cors_allowed_origins = vec![server::cors::parse_origin(APP).unwrap()];
    let srv = start_with(cfg.clone()).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    for path in ["/app", "/maps/lund/view", "/maps/anything/view", "/web/app.js", "/web/style.css"] {
        let r = c.http.get(format!("{}{path}", c.base)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        let csp = r.headers()["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("script-src 'self'") && csp.contains("connect-src 'self'") && csp.contains("frame-ancestors 'none'") && !csp.contains("unsafe"), "{path}: {csp}");
        assert_eq!(r.headers()["x-content-type-options"], "nosniff", "{path}");
    }
    let r = c.http.get(format!("{}/web/secrets.txt", c.base)).send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert!(r.text().await.unwrap().contains("app.js"), "the 404 lists the files");

    let scene = format!("{}/v1/maps/lund/scene", c.base);
    assert_eq!(c.http.get(&scene).send().await.unwrap().status(), 401);
    let r = c.http.get(&scene).header("x-api-key", ALICE).header("origin", APP).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["access-control-allow-origin"], APP);
    let s: serde_json::Value = r.json().await.unwrap();
    assert_eq!(s["points"].as_array().unwrap().len(), 3 * 1649);
    assert_eq!(s["colors"].as_array().unwrap().len(), 3 * 1649);
    assert!(!s["cameras"].as_array().unwrap().is_empty());
    assert!(s["coverage"]["radius_m"].as_f64().unwrap() > 0.0);
    // The kept body is keyed by the limit too; a second viewer gets the same bytes.
    let again = c.http.get(&scene).header("x-api-key", ALICE).send().await.unwrap().json::<serde_json::Value>().await.unwrap();
    assert_eq!(again, s);
    let r = c.http.get(format!("{scene}?max_points=100")).header("x-api-key", ALICE).send().await.unwrap();
    let s: serde_json::Value = r.json().await.unwrap();
    assert_eq!((s["points"].as_array().unwrap().len(), s["num_points_total"].as_u64()), (300, Some(1649)));
    for (query, status, says) in [("max_points=abc", 400, "not an integer"), ("max_points=0", 422, "out of range"), ("max_points=1000001", 422, "1000000"), ("points=5", 400, "unknown query parameter")] {
        let r = c.http.get(format!("{scene}?{query}")).header("x-api-key", ALICE).send().await.unwrap();
        assert_eq!(r.status(), status, "{query}");
        let text = r.text().await.unwrap();
        assert!(text.contains(says), "{query}: {text}");
    }
    let r = c.http.get(format!("{}/v1/maps/nowhere/scene", c.base)).header("x-api-key", ALICE).send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert!(r.text().await.unwrap().contains("loaded maps: lund"));
    srv.shutdown().await;

    cfg.web_client = false;
    let srv = start_with(cfg).await;
    let c = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    assert_eq!(c.http.get(format!("{}/app", c.base)).send().await.unwrap().status(), 404);
    srv.shutdown().await;
}
