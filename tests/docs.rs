//! The sample answers in docs/samples/ (shown by the README and docs/server.md) against a live
//! server given the same requests as `scripts/doc_samples.sh`: they cannot drift from the code.

mod common;

use std::collections::BTreeSet;

use common::{queries, server_config, start_with, MP};
use sensloc::client::{multipart_body, Client};

fn sample(name: &str) -> serde_json::Value {
    let path = common::root().join("docs/samples").join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}; run bash scripts/doc_samples.sh", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// Every key path of a JSON value (objects only; arrays as one level).
fn keys(v: &serde_json::Value, prefix: &str, out: &mut BTreeSet<String>) {
    if let Some(o) = v.as_object() {
        for (k, x) in o {
            let p = format!("{prefix}.{k}");
            out.insert(p.clone());
            keys(x, &p, out);
        }
    }
}

fn nums(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn samples_match_a_live_server() {
    let srv = start_with(server_config(common::maps_dir())).await;
    let client = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    let q = &queries()[0];
    assert!(q.id.ends_with("03.jpg"), "the sample is query 03, got {}", q.id);

    let meta = serde_json::to_vec(&q.request_json).unwrap();
    let (status, live) = client.post("/v1/localize", MP, multipart_body(&q.image, Some(&meta))).await.unwrap();
    assert_eq!(status, 200, "{live}");
    let doc = sample("localize-03.json");
    let (mut kd, mut kl) = (BTreeSet::new(), BTreeSet::new());
    keys(&doc, "", &mut kd);
    keys(&live, "", &mut kl);
    // Stage timings may gain or lose a stage name only with the code; the rest is the schema.
    assert_eq!(kd, kl, "docs/samples/localize-03.json has another schema than the live answer; rerun bash scripts/doc_samples.sh");
    for k in ["status", "reason", "map", "map_version", "map_generation"] {
        assert_eq!(doc[k], live[k], "`{k}` differs from the live answer; rerun bash scripts/doc_samples.sh");
    }
    let (ni_doc, ni_live) = (doc["inliers"]["num_inliers"].as_f64().unwrap(), live["inliers"]["num_inliers"].as_f64().unwrap());
    assert!((ni_doc - ni_live).abs() <= 0.1 * ni_live, "inliers {ni_doc} in the doc vs {ni_live} live");
    let (c_doc, c_live) = (nums(&doc["world_from_cam"]["translation"]), nums(&live["world_from_cam"]["translation"]));
    let d = c_doc.iter().zip(&c_live).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    assert!(d < 0.05, "the documented camera centre is {d:.3} m from the live one");

    let bad = br#"{"gps":{"latitude":91,"longitude":13.19}}"#;
    let (status, live) = client.post("/v1/localize", MP, multipart_body(&q.image, Some(bad))).await.unwrap();
    assert_eq!(status, 422);
    assert_eq!(sample("error-latitude.json"), live, "rerun bash scripts/doc_samples.sh");
    srv.shutdown().await;
}

/// The README and docs/server.md point at the generated samples instead of pasting them.
#[test]
fn docs_link_the_samples() {
    for doc in ["README.md", "docs/server.md"] {
        let text = std::fs::read_to_string(common::root().join(doc)).unwrap();
        assert!(text.contains("docs/samples/localize-03.json") || text.contains("samples/localize-03.json"), "{doc} does not link the sample");
        // Request examples may show an odometry pose (an input); an answer's pose can drift.
        for key in ["\"cam_from_world\": {", "\"world_from_cam\": {"] {
            assert!(!text.contains(key), "{doc} pastes a pose that can drift; link docs/samples/ instead");
        }
    }
}
