//! The built-in samples over HTTP: the ICT-FaceKit face is the default
//! `{"sample": "face"}`, the procedural face takes a vertex count, and the
//! sample clip has a head-motion variant.

use serde_json::{Value, json};

mod common;
use common::{assert_valid, small, start};

fn pt(v: &Value) -> [f64; 2] {
    [v[0].as_f64().unwrap(), v[1].as_f64().unwrap()]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_default_sample_is_the_real_ict_face() {
    let s = start(small()).await;
    let (st, v) = s.create(json!({"sample": "face"})).await;
    assert_eq!(st, 201, "{v}");
    assert_eq!(v["uploaded_vertices"], 11_248, "{v}");
    assert_eq!(v["sample"], "face");
    let ids: Vec<u64> = v["feature_vertices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    let expected: Vec<u64> = visage::samples::ICT_FEATURES
        .iter()
        .map(|&x| x as u64)
        .collect();
    assert_eq!(ids, expected);
    assert_eq!(v["mouth_corners"], json!([12, 13]));
    assert_eq!(v["has_reference_image"], true);
    let id = v["id"].as_str().unwrap();
    // the clip's ground truth drives the session; the result is a face
    let truth = s.get_json("/v1/samples/face/points").await;
    assert_eq!(truth["sample"], "face");
    assert_eq!(truth["vertices"], 11_248);
    assert_eq!(truth["reference_points"], v["reference_points"]);
    for p in truth["reference_points"].as_array().unwrap() {
        let [x, y] = pt(p);
        assert!(
            (40.0..600.0).contains(&x) && (40.0..440.0).contains(&y),
            "{p} is off the frame"
        );
    }
    let r = s
        .frame(
            id,
            "model/gltf-binary",
            json!({"points": truth["points"][30]}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let glb = r.bytes().await.unwrap();
    assert_valid(&glb, "ICT frame");
    let r = s
        .frame(
            id,
            "application/json",
            json!({"points": truth["points"][30]}),
        )
        .await;
    let f: Value = r.json().await.unwrap();
    assert_eq!(f["positions"].as_array().unwrap().len(), 3 * 11_248);
    // the mouth opens at frame 30: the lower lip goes down, the upper lip stays
    let y = |k: usize| f["positions"][3 * k + 1].as_f64().unwrap();
    let rest = visage::samples::SampleFace::ict().unwrap();
    let lower = visage::samples::ICT_FEATURES[15];
    assert!(
        y(lower) < rest.mesh.positions[lower][1] - 0.3,
        "lower lip {}",
        y(lower)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn samples_are_chosen_and_sized_with_clear_errors() {
    let s = start(small()).await;
    let (st, v) = s
        .create(json!({"sample": "procedural", "vertices": 800}))
        .await;
    assert_eq!(st, 201, "{v}");
    let n = v["uploaded_vertices"].as_u64().unwrap();
    assert!((700..900).contains(&n), "{n}");
    let (st, v) = s.create(json!({"sample": "procedural"})).await;
    assert_eq!(st, 201);
    let n = v["uploaded_vertices"].as_u64().unwrap();
    assert!((1800..2200).contains(&n), "configured default: {n}");
    for (body, pointer) in [
        (json!({"sample": "face", "vertices": 800}), "vertices"),
        (json!({"sample": "procedural", "vertices": 10}), "vertices"),
        (json!({"sample": "egg"}), "sample"),
    ] {
        let (st, v) = s.create(body.clone()).await;
        assert_eq!(st, 422, "{body}: {v}");
        assert_eq!(v["pointer"], pointer, "{v}");
    }
    let (st, v) = s
        .create(json!({"sample": "procedural", "vertices": 100_000_000_u64}))
        .await;
    assert_eq!(st, 413, "{v}");
    let r = s.get("/v1/samples/egg/points").await;
    assert_eq!(r.status(), 404);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let r = s.get("/v1/samples/procedural/points?motion=spin").await;
    assert_eq!(r.status(), 400);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_head_motion_clip_turns_the_head_from_the_same_reference() {
    let s = start(small()).await;
    let still = s.get_json("/v1/samples/procedural/points").await;
    let moving = s
        .get_json("/v1/samples/procedural/points?motion=head")
        .await;
    assert_eq!(moving["motion"], "head");
    assert_eq!(still["reference_points"], moving["reference_points"]);
    let d = |n: usize, k: usize| {
        let (a, b) = (pt(&still["points"][n][k]), pt(&moving["points"][n][k]));
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    };
    assert!(d(0, 8) < 1e-9, "frame 0 is the reference pose");
    // at t = 1 s the yaw is at its largest (20°): the nose tip moves a lot
    assert!(d(25, 8) > 40.0, "nose tip moved {} px", d(25, 8));
    let a = s.get_bytes("/v1/samples/procedural/frames/25.png").await;
    let b = s
        .get_bytes("/v1/samples/procedural/frames/25.png?motion=head")
        .await;
    assert_ne!(a, b);
}
