//! Landmark sessions over HTTP: MediaPipe's canonical face uploaded as the
//! mesh (so landmark i must land on vertex i), frames of landmarks with a
//! turned head and missed points, the head pose in every output, and the
//! bad-input cases.

mod common;

use nalgebra::{Rotation3, Vector3};
use serde_json::{Value, json};
use visage::engine::landmarks::{CANONICAL_OBJ, MEDIAPIPE_FEATURES, MEDIAPIPE_POINTS};

/// 478 MediaPipe-convention points (pixels, y down, z negative toward the
/// camera) of the canonical model turned by `r`, 20 px per unit, centred
/// at (320, 240); the 10 iris points copy the eye corners.
fn canonical_landmarks(r: &Rotation3<f64>, depth: bool) -> Vec<Value> {
    let model = visage::engine::landmarks::canonical().unwrap();
    let mut out: Vec<Value> = model
        .positions
        .iter()
        .map(|p| {
            let q = r * Vector3::from(*p);
            let (x, y, z) = (320.0 + 20.0 * q.x, 240.0 - 20.0 * q.y, -20.0 * q.z);
            if depth {
                json!([x, y, z])
            } else {
                json!([x, y])
            }
        })
        .collect();
    while out.len() < MEDIAPIPE_POINTS {
        out.push(out[33].clone());
    }
    out
}

fn form(config: Value) -> reqwest::multipart::Form {
    reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(CANONICAL_OBJ.as_bytes().to_vec())
                .mime_str("model/obj")
                .unwrap(),
        )
        .text("config", config.to_string())
}

async fn create(s: &common::Server, landmarks: Value) -> (u16, Value) {
    let r = s
        .create_multipart(form(json!({
            "features": MEDIAPIPE_FEATURES,
            "mouth_corners": [12, 13],
            "landmarks": landmarks,
        })))
        .await;
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

#[tokio::test]
async fn canonical_face_corresponds_to_itself_and_frames_remove_the_head_pose() {
    let s = common::start(common::small()).await;
    let reference = canonical_landmarks(&Rotation3::identity(), true);
    let (status, v) = create(&s, json!({"scheme": "mediapipe", "reference": reference})).await;
    assert_eq!(status, 201, "{v}");
    let lm = &v["landmarks"];
    assert_eq!(lm["points"], 478);
    assert_eq!(lm["attached"], 468);
    assert_eq!(lm["ignored"], 10);
    let atts = lm["attachments"].as_array().unwrap();
    for (i, a) in atts.iter().take(468).enumerate() {
        assert_eq!(a, &json!({"vertex": i}), "landmark {i}");
    }
    assert!(atts[470].is_null());
    assert!(lm["fit"]["residual_rms"].as_f64().unwrap() < 1e-9);
    assert_eq!(v["head_pose"], "remove");
    let id = v["id"].as_str().unwrap().to_string();

    // the head turns 20° and nods 10°, no expression: the pose comes back
    // and the face barely moves
    let turn = Rotation3::from_euler_angles(0.17, 0.35, 0.0);
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"landmarks": canonical_landmarks(&turn, true)}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let f: Value = r.json().await.unwrap();
    let st = &f["stats"];
    let q = st["head_pose"]["rotation"].as_array().unwrap();
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[3].as_f64().unwrap(),
        q[0].as_f64().unwrap(),
        q[1].as_f64().unwrap(),
        q[2].as_f64().unwrap(),
    ));
    let err = visage::engine::pose::rotation_angle(&(q.to_rotation_matrix().inverse() * turn));
    assert!(err.to_degrees() < 0.1, "{}", err.to_degrees());
    assert!(st["max_displacement"].as_f64().unwrap() < 1e-3, "{st}");
    assert_eq!(st["implausible"], false);

    // X–Y only, with two points missed (null and presence)
    let mut pts = canonical_landmarks(&turn, false);
    pts[61] = Value::Null;
    let mut presence = vec![true; 478];
    presence[291] = false;
    let r = s
        .frame(
            &id,
            "application/octet-stream",
            json!({"landmarks": pts, "presence": presence}),
        )
        .await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-missing-points"], "2");
    let hp: Value = serde_json::from_str(r.headers()["x-head-pose"].to_str().unwrap()).unwrap();
    assert_eq!(hp["rotation"].as_array().unwrap().len(), 4);

    // GLB: the pose is the root node's transform, and the file validates
    let r = s
        .frame(
            &id,
            "model/gltf-binary",
            json!({"landmarks": canonical_landmarks(&turn, true)}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let glb = r.bytes().await.unwrap();
    let (doc, _, _) = gltf::import_slice(&glb).unwrap();
    let root = doc.default_scene().unwrap().nodes().next().unwrap();
    assert_eq!(root.name(), Some("head_pose"));
    let (_, rot, _) = root.transform().decomposed();
    assert!((f64::from(rot[1]) - q.j).abs() < 1e-4);
    common::assert_valid(&glb, "posed frame GLB");

    // a clip: rotation and translation channels on that node
    let frames: Vec<Value> = (0..6)
        .map(|k| {
            let r = Rotation3::from_euler_angles(0.0, 0.05 * k as f64, 0.0);
            json!({"landmarks": canonical_landmarks(&r, true)})
        })
        .collect();
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/animations")))
        .json(&json!({"frames": frames, "encoding": "frames"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let glb = r.bytes().await.unwrap();
    let (doc, _, _) = gltf::import_slice(&glb).unwrap();
    let paths: Vec<String> = doc
        .animations()
        .flat_map(|a| a.channels().map(|c| format!("{:?}", c.target().property())))
        .collect();
    assert!(
        paths.iter().any(|p| p == "Rotation") && paths.iter().any(|p| p == "Translation"),
        "{paths:?}"
    );
    common::assert_valid(&glb, "posed clip GLB");
}

#[tokio::test]
async fn explicit_vertices_and_bad_landmark_input() {
    let s = common::start(common::small()).await;
    let reference = canonical_landmarks(&Rotation3::identity(), false);
    // ibug68 needs vertices
    let (status, v) = create(
        &s,
        json!({"scheme": "ibug68", "reference": reference[..68]}),
    )
    .await;
    assert_eq!(status, 422);
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .contains("landmarks.vertices is required"),
        "{v}"
    );
    // a missing reference: required but for the mediapipe scheme, whose neutral can come from
    // face detection (the reference image's face, or a detection track's first frame)
    let (status, v) = create(&s, json!({"scheme": "mediapipe"})).await;
    assert_eq!(status, 201, "{v}");
    let (status, v) = create(
        &s,
        json!({"scheme": "custom", "vertices": [0, 1], "mouth_corners": [0, 1]}),
    )
    .await;
    assert_eq!(status, 422);
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .contains("landmarks.reference is required"),
        "{v}"
    );
    // the wrong reference count
    let (status, v) = create(
        &s,
        json!({"scheme": "mediapipe", "reference": reference[..400]}),
    )
    .await;
    assert_eq!(status, 422);
    assert!(
        v["detail"].as_str().unwrap().contains("has 400 entries"),
        "{v}"
    );
    // custom with explicit vertices and mouth corners: 20 points
    let ids: Vec<usize> = (0..20).map(|k| k * 20).chain([61, 291]).collect();
    let custom_ref: Vec<Value> = ids.iter().map(|&i| reference[i].clone()).collect();
    let (status, v) = create(
        &s,
        json!({"scheme": "custom", "vertices": ids, "reference": custom_ref, "mouth_corners": [20, 21]}),
    )
    .await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["points"], 22);
    let id = v["id"].as_str().unwrap().to_string();
    // frames: wrong count, NaN-like (a string is a 422 from JSON), mixed depth
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"landmarks": custom_ref[..5]}),
        )
        .await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .contains("has 5 entries but the session takes 22"),
        "{v}"
    );
    let mut mixed = custom_ref.clone();
    mixed[3] = json!([1.0, 2.0, 3.0]);
    let r = s
        .frame(&id, "application/json", json!({"landmarks": mixed}))
        .await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["pointer"], "landmarks[3]", "{v}");
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"landmarks": custom_ref, "points": [[0, 0]]}),
        )
        .await;
    assert_eq!(r.status(), 422);
    // NaN cannot be written in JSON; an overflowing number is the same case
    let body = format!(
        "{{\"landmarks\": [{}]}}",
        std::iter::repeat_n("[1e999, 2]", 22)
            .collect::<Vec<_>>()
            .join(",")
    );
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/frames")))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_client_error(), "{}", r.status());
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    // too few points for a pose
    let sparse: Vec<Value> = custom_ref
        .iter()
        .enumerate()
        .map(|(k, p)| if k < 2 { p.clone() } else { Value::Null })
        .collect();
    let r = s
        .frame(&id, "application/json", json!({"landmarks": sparse}))
        .await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert!(v["detail"].as_str().unwrap().contains("head pose"), "{v}");
}

/// `shoot` in X–Y with a deterministic spread of `amplitude` pixels.
fn noisy_xy(r: &Rotation3<f64>, seed: &mut u64, amplitude: f64) -> Vec<Value> {
    let mut next = || {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        (*seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    canonical_landmarks(r, false)
        .iter()
        .map(|p| {
            let (x, y) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
            json!([x + amplitude * next(), y + amplitude * next()])
        })
        .collect()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[tokio::test]
async fn a_named_stream_carries_the_expression_prior_and_a_lone_frame_does_not() {
    let s = common::start(common::small()).await;
    let reference = canonical_landmarks(&Rotation3::identity(), false);
    let (status, v) = create(&s, json!({"scheme": "mediapipe", "reference": reference})).await;
    assert_eq!(status, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let mut seed = 0x9E37_79B9_7F4A_7C15u64;
    let frames: Vec<Vec<Value>> = (0..3)
        .map(|k| {
            noisy_xy(
                &Rotation3::from_euler_angles(0.0, 0.02 * k as f64, 0.0),
                &mut seed,
                6.0,
            )
        })
        .collect();
    let answer = |body: Value| {
        let s = &s;
        let id = id.clone();
        async move {
            let r = s.frame(&id, "application/json", body).await;
            assert_eq!(r.status(), 200);
            let v: Value = r.json().await.unwrap();
            floats(&v["positions"])
        }
    };
    let mut largest = 0.0f64;
    for (k, pts) in frames.iter().enumerate() {
        let held =
            answer(json!({"landmarks": pts, "stream": "live", "time": k as f64 / 30.0, "warm_start": false})).await;
        let own =
            answer(json!({"landmarks": pts, "stream": "plain", "expression_drift": false, "warm_start": false})).await;
        let lone = answer(json!({"landmarks": pts, "warm_start": false})).await;
        // a frame without a stream key is fitted on its own (every solve
        // cold, so the answers are exactly comparable)
        let apart = lone
            .iter()
            .zip(&own)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            apart < 1e-6,
            "frame {k}: lone and unprimed differ by {apart}"
        );
        let moved = held
            .iter()
            .zip(&own)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if k == 0 {
            assert!(moved < 1e-9, "the first frame has no prior, moved {moved}");
        }
        largest = largest.max(moved);
    }
    assert!(largest > 1e-4, "the prior never acted ({largest})");

    // bad values, at the session and per frame
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"landmarks": frames[0], "stream": "live", "expression_drift": -1}),
        )
        .await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["pointer"], "expression_drift", "{v}");
    assert!(v["detail"].as_str().unwrap().contains("(0, 100]"), "{v}");
    let r = s
        .create_multipart(form(json!({
            "features": MEDIAPIPE_FEATURES,
            "mouth_corners": [12, 13],
            "landmarks": {"scheme": "mediapipe"},
            "expression_drift": "slow",
        })))
        .await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .contains("expression_drift must be a number"),
        "{v}"
    );
}
