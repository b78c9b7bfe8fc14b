//! Animated GLB output: both encodings re-import with frame k matching the
//! solved frame k, and every GLB the service writes passes the Khronos
//! validator with no errors and no warnings.

use serde_json::{Value, json};
use visage::samples::SampleFace;
use visage::service::Config;

mod common;
use common::{Server, assert_valid, clip_positions, small, start};

fn clip(face: &SampleFace, frames: usize) -> Vec<Value> {
    (0..frames)
        .map(|k| json!({"points": face.clip_points(k as f64 / 25.0)}))
        .collect()
}

async fn animate(s: &Server, id: &str, accept: &str, body: Value) -> reqwest::Response {
    s.client
        .post(s.url(&format!("/v1/sessions/{id}/animations")))
        .header("accept", accept)
        .json(&body)
        .send()
        .await
        .unwrap()
}

/// Positions of every frame from an animated GLB: rest + Σ w·target, in
/// the concatenated primitive order, world space (node transforms applied
/// to rest and targets alike).
fn frames_from_glb(glb: &[u8], vertices: usize) -> Vec<Vec<[f64; 3]>> {
    let (doc, buffers, _) = gltf::import_slice(glb).unwrap();
    let anim = doc.animations().next().expect("an animation");
    let channel = anim.channels().next().unwrap();
    let node = channel.target().node();
    let mesh = node.mesh().unwrap();
    let reader = channel.reader(|b| Some(&buffers[b.index()]));
    let times: Vec<f32> = reader.read_inputs().unwrap().collect();
    let weights: Vec<f32> = match reader.read_outputs().unwrap() {
        gltf::animation::util::ReadOutputs::MorphTargetWeights(w) => w.into_f32().collect(),
        _ => panic!("not weights"),
    };
    let prim = mesh.primitives().next().unwrap();
    let pr = prim.reader(|b| Some(&buffers[b.index()]));
    let base: Vec<[f32; 3]> = pr.read_positions().unwrap().collect();
    assert_eq!(base.len(), vertices);
    let targets: Vec<Vec<[f32; 3]>> = pr
        .read_morph_targets()
        .map(|(p, _, _)| p.unwrap().collect())
        .collect();
    let k = targets.len();
    assert_eq!(weights.len(), times.len() * k);
    let m = node.transform().matrix();
    let world = |p: [f64; 3], w: f64| -> [f64; 3] {
        [0, 1, 2].map(|r| {
            f64::from(m[0][r]) * p[0]
                + f64::from(m[1][r]) * p[1]
                + f64::from(m[2][r]) * p[2]
                + w * f64::from(m[3][r])
        })
    };
    (0..times.len())
        .map(|f| {
            (0..vertices)
                .map(|i| {
                    let mut p = world(base[i].map(f64::from), 1.0);
                    for (j, t) in targets.iter().enumerate() {
                        let d = world(t[i].map(f64::from), 0.0);
                        let w = f64::from(weights[f * k + j]);
                        for a in 0..3 {
                            p[a] += w * d[a];
                        }
                    }
                    p
                })
                .collect()
        })
        .collect()
}

fn max_gap(a: &[[f64; 3]], b: &[f64]) -> f64 {
    a.iter()
        .enumerate()
        .map(|(i, p)| {
            (0..3)
                .map(|k| (p[k] - b[3 * i + k]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0, f64::max)
}

#[tokio::test]
async fn both_encodings_replay_the_solved_frames_and_validate() {
    let s = start(small()).await;
    let face = SampleFace::procedural(2000);
    let id = s.sample().await;
    let n = face.mesh.positions.len();
    let frames = clip(&face, 30);
    let solved: Value = animate(
        &s,
        &id,
        "application/json",
        json!({"fps": 25, "frames": frames}),
    )
    .await
    .json()
    .await
    .unwrap();
    let solved = clip_positions(&solved);
    assert_eq!(solved.len(), 30);

    for encoding in ["frames", "basis"] {
        let r = animate(
            &s,
            &id,
            "model/gltf-binary",
            json!({"fps": 25, "frames": frames, "encoding": encoding, "tolerance": 1e-4}),
        )
        .await;
        assert_eq!(r.status(), 200);
        let max_error: f64 = r.headers()["x-max-error"]
            .to_str()
            .unwrap()
            .parse()
            .unwrap();
        let targets: usize = r.headers()["x-morph-targets"]
            .to_str()
            .unwrap()
            .parse()
            .unwrap();
        let glb = r.bytes().await.unwrap();
        assert_valid(&glb, encoding);
        let replay = frames_from_glb(&glb, n);
        assert_eq!(replay.len(), 30);
        let diag = face.mesh.diagonal();
        for (k, (a, b)) in replay.iter().zip(&solved).enumerate() {
            let gap = max_gap(a, b);
            let allowed = if encoding == "frames" {
                1e-5 * diag
            } else {
                max_error + 1e-5 * diag
            };
            assert!(
                gap <= allowed,
                "{encoding} frame {k}: gap {gap} > {allowed}"
            );
        }
        if encoding == "basis" {
            assert!(targets < 30, "basis used {targets} targets for 30 frames");
            assert!(max_error <= 1e-4 * diag);
        } else {
            assert_eq!(targets, 30);
        }
    }

    // binary: frames back to back
    let r = animate(
        &s,
        &id,
        "application/octet-stream",
        json!({"frames": frames}),
    )
    .await;
    assert_eq!(r.headers()["x-frame-count"], "30");
    assert_eq!(r.bytes().await.unwrap().len(), 30 * n * 12);

    // single-frame and neutral GLBs validate too
    let r = s
        .frame(
            &id,
            "model/gltf-binary",
            json!({"points": face.clip_points(0.6)}),
        )
        .await;
    assert_valid(&r.bytes().await.unwrap(), "frame");
    let r = s.get(&format!("/v1/sessions/{id}/mesh")).await;
    assert_valid(&r.bytes().await.unwrap(), "neutral mesh");
}

/// A GLB like a game pipeline's: the face under a scaled parent node with a
/// material, and a separate "eyeball" mesh on its own translated node.
fn game_asset(face: &SampleFace) -> Vec<u8> {
    let glb = visage::output::gltf::mesh_glb(&face.mesh, &face.mesh.positions);
    let parsed = gltf::binary::Glb::from_slice(&glb).unwrap();
    let mut doc: Value = serde_json::from_slice(&parsed.json).unwrap();
    let mut bin = parsed.bin.unwrap().into_owned();
    let eye_pos: Vec<f32> = vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let eye_idx: Vec<u16> = vec![0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3];
    let off_p = bin.len();
    bin.extend(eye_pos.iter().flat_map(|x| x.to_le_bytes()));
    let off_i = bin.len();
    bin.extend(eye_idx.iter().flat_map(|x| x.to_le_bytes()));
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let views = doc["bufferViews"].as_array_mut().unwrap();
    views.push(json!({"buffer": 0, "byteOffset": off_p, "byteLength": 48, "target": 34962}));
    views.push(json!({"buffer": 0, "byteOffset": off_i, "byteLength": 24, "target": 34963}));
    let nv = views.len();
    let accs = doc["accessors"].as_array_mut().unwrap();
    accs.push(json!({"bufferView": nv - 2, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 1]}));
    accs.push(json!({"bufferView": nv - 1, "componentType": 5123, "count": 12, "type": "SCALAR"}));
    let na = accs.len();
    doc["materials"] = json!([{"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.6, 0.5, 1.0], "metallicFactor": 0.0}}, {"name": "eye"}]);
    doc["meshes"][0]["primitives"][0]["material"] = json!(0);
    doc["meshes"].as_array_mut().unwrap().push(json!({"name": "eyeball", "primitives": [{"attributes": {"POSITION": na - 2}, "indices": na - 1, "material": 1}]}));
    doc["nodes"] = json!([
        {"name": "face", "mesh": 0},
        {"name": "eye", "mesh": 1, "translation": [20.0, 0.0, 0.0]},
        {"name": "head", "children": [0], "scale": [2.0, 2.0, 2.0]}
    ]);
    doc["scenes"] = json!([{"nodes": [2, 1]}]);
    visage::output::gltf::write_glb(doc, &bin)
}

#[tokio::test]
async fn uploaded_game_asset_keeps_its_materials_and_meshes() {
    let s = start(small()).await;
    let face = SampleFace::procedural(1500);
    let asset = game_asset(&face);
    assert_valid(&asset, "test asset");
    let config = json!({"features": face.features, "mouth_corners": [12, 13], "reference_points": face.reference_points});
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(asset)
                .mime_str("model/gltf-binary")
                .unwrap(),
        )
        .text("config", config.to_string());
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    assert_eq!(
        v["uploaded_vertices"].as_u64().unwrap() as usize,
        face.mesh.positions.len() + 4
    );
    assert_eq!(v["held_components"], json!([4]));
    let id = v["id"].as_str().unwrap().to_string();
    // a frame's round trip carries no dead data: the replaced accessors,
    // views and bytes are gone, and it is no larger than the upload plus
    // its new normals
    let r = s
        .frame(
            &id,
            "model/gltf-binary",
            json!({"displacements_3d": vec![[0.0, 0.0, 0.1]; 16]}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let one = r.bytes().await.unwrap();
    let report = common::gltf_validate(&one);
    let unused: Vec<&Value> = report["messages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| {
            let m = m.as_str().unwrap_or("");
            m.contains("UNUSED_OBJECT") && (m.contains("/accessors") || m.contains("/bufferViews"))
        })
        .collect();
    assert!(unused.is_empty(), "{unused:?}");
    assert!(one.len() < game_asset(&face).len() + face.mesh.positions.len() * 12 + 4096);
    let frames = clip(&face, 12);
    let solved: Value = animate(&s, &id, "application/json", json!({"frames": frames}))
        .await
        .json()
        .await
        .unwrap();
    for encoding in ["frames", "basis"] {
        let r = animate(
            &s,
            &id,
            "model/gltf-binary",
            json!({"frames": frames, "encoding": encoding}),
        )
        .await;
        assert_eq!(r.status(), 200);
        let glb = r.bytes().await.unwrap();
        assert_valid(&glb, encoding);
        let (doc, _, _) = gltf::import_slice(&glb).unwrap();
        assert_eq!(doc.meshes().count(), 2);
        assert_eq!(doc.materials().count(), 2);
        assert_eq!(
            doc.nodes()
                .find(|n| n.name() == Some("head"))
                .unwrap()
                .transform()
                .decomposed()
                .2,
            [2.0, 2.0, 2.0]
        );
        // the face replays in world space (the parent's scale applies)
        let replay = frames_from_glb_world(&glb, face.mesh.positions.len());
        let last: Vec<f64> = solved["frames"][11]["positions"]
            .as_array()
            .unwrap()
            .iter()
            .take(3 * face.mesh.positions.len())
            .map(|x| x.as_f64().unwrap())
            .collect();
        let gap = max_gap(&replay[11], &last);
        assert!(
            gap < 1e-3 * face.mesh.diagonal() * 2.0,
            "{encoding}: gap {gap}"
        );
    }
    let r = s
        .frame(
            &id,
            "model/gltf-binary",
            json!({"points": face.clip_points(1.0)}),
        )
        .await;
    assert_valid(&r.bytes().await.unwrap(), "frame of uploaded asset");
}

/// As [`frames_from_glb`], but through the whole node chain of the animated
/// node (here the face under its scaled parent).
fn frames_from_glb_world(glb: &[u8], vertices: usize) -> Vec<Vec<[f64; 3]>> {
    let local = frames_from_glb(glb, vertices);
    // the face node itself has no transform; its parent scales by 2
    local
        .into_iter()
        .map(|f| f.into_iter().map(|p| p.map(|x| 2.0 * x)).collect())
        .collect()
}

#[tokio::test]
async fn clip_limits_are_413() {
    let s = start(Config {
        max_animation_frames: 5,
        ..small()
    })
    .await;
    let id = s.sample().await;
    let face = SampleFace::procedural(2000);
    let r = animate(
        &s,
        &id,
        "model/gltf-binary",
        json!({"frames": clip(&face, 6)}),
    )
    .await;
    assert_eq!(r.status(), 413);
    let v: Value = r.json().await.unwrap();
    assert!(v["detail"].as_str().unwrap().contains("limit of 5"), "{v}");
    let r = animate(
        &s,
        &id,
        "model/gltf-binary",
        json!({"frames": [{"points": [[0, 0]]}]}),
    )
    .await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .starts_with("frames[0]: points has 1 entries"),
        "{v}"
    );
}

#[test]
fn the_validator_check_can_fail() {
    let face = SampleFace::procedural(600);
    let mut glb = visage::output::gltf::mesh_glb(&face.mesh, &face.mesh.positions);
    // point the index accessor past the end of its buffer view
    let parsed = gltf::binary::Glb::from_slice(&glb).unwrap();
    let mut doc: Value = serde_json::from_slice(&parsed.json).unwrap();
    let bin = parsed.bin.unwrap().into_owned();
    let last = doc["accessors"].as_array().unwrap().len() - 1;
    doc["accessors"][last]["count"] = json!(face.mesh.triangles.len() * 3 + 30);
    glb = visage::output::gltf::write_glb(doc, &bin);
    let r = common::gltf_validate(&glb);
    assert!(r["errors"].as_u64().unwrap() > 0, "{r}");
}

/// What engines need to take a clip as it comes: named targets, NORMAL
/// deltas, basis weights in [-1, 1], a non-metal default material, and no
/// stored noise for frames that do not move.
#[tokio::test]
async fn clips_are_engine_ready() {
    let s = common::start(common::small()).await;
    let id = s.sample().await;
    let frames: Vec<serde_json::Value> = (0..30)
        .map(|k| {
            let d = visage::samples::clip_displacements(k as f64 * 0.1);
            json!({"displacements_3d": if k == 0 { vec![[0.0; 3]; 16] } else { d }})
        })
        .collect();
    for encoding in ["basis", "frames"] {
        let r = s
            .client
            .post(s.url(&format!("/v1/sessions/{id}/animations")))
            .json(&json!({"frames": frames, "encoding": encoding}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let glb = r.bytes().await.unwrap();
        common::assert_valid(&glb, encoding);
        let len = u32::from_le_bytes(glb[12..16].try_into().unwrap()) as usize;
        let doc: serde_json::Value = serde_json::from_slice(&glb[20..20 + len]).unwrap();
        let mesh = &doc["meshes"][0];
        let targets = mesh["primitives"][0]["targets"].as_array().unwrap();
        let names = mesh["extras"]["targetNames"].as_array().unwrap();
        assert_eq!(names.len(), targets.len());
        let prefix = if encoding == "basis" {
            "basis_"
        } else {
            "frame_"
        };
        assert!(
            names
                .iter()
                .all(|n| n.as_str().unwrap().starts_with(prefix))
        );
        assert!(
            targets
                .iter()
                .all(|t| t["NORMAL"].is_u64() && t["POSITION"].is_u64())
        );
        let mat = &doc["materials"][0]["pbrMetallicRoughness"];
        assert_eq!(mat["metallicFactor"], 0.0);
        // weights: the animation's weight sampler output stays in [-1, 1]
        let (gdoc, buffers, _) = gltf::import_slice(&glb).unwrap();
        for anim in gdoc.animations() {
            for ch in anim.channels() {
                let reader = ch.reader(|b| Some(&buffers[b.index()]));
                if let Some(gltf::animation::util::ReadOutputs::MorphTargetWeights(w)) =
                    reader.read_outputs()
                {
                    let w: Vec<f32> = w.into_f32().collect();
                    assert!(w.iter().all(|x| x.abs() <= 1.0 + 1e-6), "{encoding}");
                }
            }
        }
        if encoding == "frames" {
            // the rest frame stores (almost) nothing: a sparse single zero
            let a = &doc["accessors"][targets[0]["POSITION"].as_u64().unwrap() as usize];
            assert_eq!(a["sparse"]["count"], 1, "{a}");
        }
    }
}
