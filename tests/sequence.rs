//! Sequence localization over the real server on loopback: the demo queries as one walk, each
//! with its odometry pose (made from the ground truth through a known map_from_odom), over
//! stateless HTTP (the signed `fusion_state` carried by the client) and in one gRPC stream.

use nalgebra::{UnitQuaternion, Vector3};
use sensloc::client::{json_body, Client};
use sensloc::eval::read_queries;
use sensloc::fusion::anchor::compose;
use sensloc::pose::CamFromWorld;
use sensloc::server::proto::v1 as pb;
use sensloc::server::{convert, RunningServer};
use serde_json::{json, Value};

mod common;
use common::{maps_dir, start_with};

/// The odometry frame: the map turned 70° and shifted (what the client's VIO would start at).
fn map_from_odom() -> CamFromWorld {
    CamFromWorld::new(UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 70f64.to_radians()), Vector3::new(-12.0, 30.0, -1.5))
}

/// The demo queries in walk order: (image, request JSON, ground truth, COLMAP odometry JSON).
fn walk() -> Vec<(Vec<u8>, Value, CamFromWorld, Value)> {
    let (mut qs, bad) = read_queries(&maps_dir().join("queries/queries.jsonl")).unwrap();
    assert!(bad.is_empty());
    qs.sort_by(|a, b| a.record.id.cmp(&b.record.id));
    qs.iter()
        .enumerate()
        .map(|(i, q)| {
            let gt = q.gt.unwrap();
            let cam_from_odom = compose(&gt, &map_from_odom());
            let odometry = json!({
                "convention": "COLMAP",
                "rotation_wxyz": cam_from_odom.to_wxyz(),
                "translation": [cam_from_odom.translation.x, cam_from_odom.translation.y, cam_from_odom.translation.z],
                "session_id": "demo-walk",
                "timestamp_s": 10.0 * i as f64,
            });
            (std::fs::read(&q.image_path).unwrap(), serde_json::to_value(&q.record.request).unwrap(), gt, odometry)
        })
        .collect()
}

async fn start() -> (RunningServer, Client) {
    let srv = start_with(common::server_config(maps_dir())).await;
    let client = Client::connect(srv.http_addr, srv.grpc_addr).await.unwrap();
    (srv, client)
}

async fn post(c: &Client, image: &[u8], mut req: Value, odometry: &Value, state: Option<&str>) -> (u16, Value) {
    req["odometry"] = odometry.clone();
    if let Some(s) = state {
        req["fusion_state"] = json!(s);
    }
    c.post("/v1/localize", "application/json", json_body(image, &req)).await.unwrap()
}

fn centre(rigid: &Value) -> Vector3<f64> {
    let n = |i: usize, k: &str| rigid[k][i].as_f64().unwrap();
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(n(0, "rotation_wxyz"), n(1, "rotation_wxyz"), n(2, "rotation_wxyz"), n(3, "rotation_wxyz")));
    let t = Vector3::new(n(0, "translation"), n(1, "translation"), n(2, "translation"));
    -(q.inverse() * t)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_clients_fuse_through_the_signed_state() {
    let (srv, c) = start().await;
    let frames = walk();
    let mut state: Option<String> = None;
    for (i, (image, req, gt, odo)) in frames.iter().enumerate() {
        let (s, v) = post(&c, image, req.clone(), odo, state.as_deref()).await;
        assert_eq!(s, 200, "frame {i}: {v}");
        let fused = &v["fused"];
        assert!(fused.is_object(), "frame {i}: no fused result: {v}");
        assert!(fused["frames_used"].as_u64().unwrap() <= 1, "stateless calls carry the anchor, not the frames: {fused}");
        if fused["status"] == "LOCALIZED" {
            let err = (centre(&fused["cam_from_world"]) - gt.centre()).norm();
            assert!(err < 0.5, "frame {i}: fused pose {err:.2} m from the truth");
            // map_from_odom's translation is the odometry origin in the map.
            let t = &fused["map_from_odom"]["translation"];
            let origin = Vector3::new(t[0].as_f64().unwrap(), t[1].as_f64().unwrap(), t[2].as_f64().unwrap());
            assert!((origin - map_from_odom().translation).norm() < 1.0, "frame {i}: map_from_odom {origin:?}");
        }
        state = v["fusion_state"].as_str().map(String::from);
        assert!(state.is_some(), "frame {i}: no fusion_state to send back: {v}");
    }
    let last = &frames[frames.len() - 1];

    // A state altered by one character is refused, naming the field; the server still serves.
    let mut bad = state.clone().unwrap().into_bytes();
    let k = bad.len() / 2;
    bad[k] = if bad[k] == b'A' { b'B' } else { b'A' };
    let (s, v) = post(&c, &last.0, last.1.clone(), &last.3, Some(std::str::from_utf8(&bad).unwrap())).await;
    assert!((400..500).contains(&s), "{s}: {v}");
    assert_eq!(v["error"]["field"], "fusion_state", "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("integrity"), "{v}");

    // Odometry that jumps 2 km from the state's last frame is refused, never fused.
    let mut far = last.3.clone();
    far["translation"][0] = json!(far["translation"][0].as_f64().unwrap() + 2000.0);
    let (s, v) = post(&c, &last.0, last.1.clone(), &far, state.as_deref()).await;
    assert!((400..500).contains(&s), "{s}: {v}");
    assert_eq!(v["error"]["field"], "odometry", "{v}");

    // Bad odometry values name the field and what is allowed.
    for (field, value, name) in [
        ("rotation_wxyz", json!([0.9, 0.0, 0.0, 0.0]), "odometry.rotation_wxyz"),
        ("convention", json!("OPENGL"), "odometry.convention"),
        ("translation", json!([1.0, 2.0]), "odometry.translation"),
    ] {
        let mut o = last.3.clone();
        o[field] = value;
        let (s, v) = post(&c, &last.0, last.1.clone(), &o, None).await;
        assert!((400..500).contains(&s), "{field}: {s}: {v}");
        assert_eq!(v["error"]["field"], name, "{v}");
        assert!(!v["error"]["allowed"].as_str().unwrap_or("").is_empty(), "{v}");
    }
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_keeps_its_window() {
    let (srv, c) = start().await;
    let frames = walk();
    let reqs: Vec<pb::LocalizeRequest> = frames
        .iter()
        .map(|(image, req, _, odo)| {
            let mut req = req.clone();
            req["odometry"] = odo.clone();
            let meta: sensloc::sensor::RequestMetadata = serde_json::from_value(req).unwrap();
            convert::metadata_to_proto(image.clone().into(), &meta).unwrap()
        })
        .collect();
    let n = reqs.len();
    let results: Vec<pb::StreamResult> = {
        use futures_util::StreamExt;
        let out = c.grpc.clone().localize_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
        out.map(|r| r.expect("stream item")).collect().await
    };
    assert_eq!(results.len(), n);
    let mut used = Vec::new();
    for (i, r) in results.iter().enumerate() {
        let res = match r.outcome.as_ref().unwrap() {
            pb::stream_result::Outcome::Result(res) => res,
            pb::stream_result::Outcome::Error(e) => panic!("frame {i}: {e:?}"),
        };
        let fused = res.fused.as_ref().unwrap_or_else(|| panic!("frame {i}: no fused result"));
        assert!(res.fusion_state.is_none(), "a stream keeps its state inside");
        used.push(fused.frames_used);
        if fused.status == pb::Status::Localized as i32 {
            let off = |w: &pb::Rigid| (Vector3::new(w.translation[0], w.translation[1], w.translation[2]) - frames[i].2.centre()).norm();
            let err = off(fused.world_from_cam.as_ref().unwrap());
            // Against the frame's own pose rather than a fixed radius: two of these frames are
            // 0.4 m off alone, and which inliers the window solve gets depends on the product
            // (int8 or f32) within those 0.4 m.
            let own = res.world_from_cam.as_ref().map(off);
            let bound = own.map_or(0.5, |o| (o + 0.2).max(0.5));
            assert!(err < bound, "frame {i}: fused {err:.2} m from the truth, its own pose {own:?} m");
            assert_eq!(fused.map_from_odom_covariance.len(), 36);
        }
    }
    // The demo frames are ~20 m apart: the 60 m window path holds two or three of them.
    assert!(used.iter().max().copied().unwrap_or(0) >= 2, "the window never grew: {used:?}");
    assert_eq!(results.last().and_then(|r| match r.outcome.as_ref() {
        Some(pb::stream_result::Outcome::Result(res)) => res.fused.as_ref().map(|f| f.status),
        _ => None,
    }), Some(pb::Status::Localized as i32));
    srv.shutdown().await;
}
