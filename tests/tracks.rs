//! Image tracks over HTTP on the built-in sample clip: rendered frames in,
//! tracked points and deformed meshes out.

use serde_json::{Value, json};

mod common;
use common::{Server, assert_valid, clip_positions, small, start};

async fn png(s: &Server, path: &str) -> Vec<u8> {
    let r = s.client.get(s.url(path)).send().await.unwrap();
    assert_eq!(r.status(), 200, "{path}");
    assert_eq!(r.headers()["content-type"], "image/png");
    r.bytes().await.unwrap().to_vec()
}

async fn post_image(
    s: &Server,
    id: &str,
    track: &str,
    bytes: Vec<u8>,
    accept: &str,
) -> reqwest::Response {
    s.client
        .post(s.url(&format!("/v1/sessions/{id}/tracks/{track}/frames")))
        .header("content-type", "image/png")
        .header("accept", accept)
        .body(bytes)
        .send()
        .await
        .unwrap()
}

async fn new_track(s: &Server, id: &str) -> String {
    let r = s.post_track(id).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    // every point has its relative texture in the reference image: the
    // sample face is textured throughout, so none is flat
    let texture = v["texture"].as_array().unwrap();
    assert_eq!(texture.len(), v["points"].as_array().unwrap().len());
    for t in texture {
        let t = t.as_f64().unwrap();
        assert!(t >= 0.12, "texture {t} in {v}");
    }
    v["id"].as_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tracking_the_sample_clip_follows_the_ground_truth() {
    let s = start(small()).await;
    let id = s.sample().await;
    let truth: Value = s.get_json("/v1/samples/procedural/points").await;
    assert_eq!(truth["frames"], 100);
    let track = new_track(&s, &id).await;
    let (mut sum, mut count) = (0.0, 0);
    for n in 0..30 {
        let img = png(&s, &format!("/v1/samples/procedural/frames/{n}.png")).await;
        let r = post_image(&s, &id, &track, img, "application/json").await;
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["frame"], n + 1);
        assert_eq!(v["positions"].as_array().unwrap().len() % 3, 0);
        for k in 0..16 {
            assert!(
                v["status"][k] == "tracked" || v["status"][k] == "corrected",
                "frame {n} feature {k}: {}",
                v["status"][k]
            );
            let c = v["confidence"][k].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&c), "confidence {c}");
            let p = [
                v["points"][k][0].as_f64().unwrap(),
                v["points"][k][1].as_f64().unwrap(),
            ];
            let t = [
                truth["points"][n][k][0].as_f64().unwrap(),
                truth["points"][n][k][1].as_f64().unwrap(),
            ];
            sum += ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2)).sqrt();
            count += 1;
        }
    }
    let mean = sum / f64::from(count);
    assert!(mean <= 0.5, "mean tracking error {mean} px");
    let t: Value = s
        .get_json(&format!("/v1/sessions/{id}/tracks/{track}"))
        .await;
    assert_eq!(t["frames"], 30);
}

/// Two frames posted back to back on a new track are processed in order.
async fn back_to_back_frames_are_ordered(s: &Server, id: &str, frames: &[Vec<u8>]) {
    // two frames posted back to back on a new track are processed in order
    let t2 = new_track(s, id).await;
    let (a, b) = (frames[0].clone(), frames[1].clone());
    let (s1, s2) = (
        Server {
            base: s.base.clone(),
            client: s.client.clone(),
        },
        Server {
            base: s.base.clone(),
            client: s.client.clone(),
        },
    );
    let (id1, id2, tr1, tr2) = (id.to_string(), id.to_string(), t2.clone(), t2.clone());
    let first = tokio::spawn(async move {
        post_image(&s1, &id1, &tr1, a, "application/json")
            .await
            .json::<Value>()
            .await
            .unwrap()
    });
    // the first holds the track (its job is counted) before the second is sent
    loop {
        if first.is_finished() || s.metric("visage_jobs_running").await >= 1.0 {
            break;
        }
        tokio::task::yield_now().await;
    }
    let second = tokio::spawn(async move {
        post_image(&s2, &id2, &tr2, b, "application/json")
            .await
            .json::<Value>()
            .await
            .unwrap()
    });
    let (first, second) = (first.await.unwrap(), second.await.unwrap());
    assert_eq!(
        (first["frame"].as_u64(), second["frame"].as_u64()),
        (Some(1), Some(2))
    );
}

/// Frames that are not images, of the wrong size, on an unknown track or
/// of the wrong type are refused, saying why.
async fn bad_frames_are_refused(s: &Server, id: &str, track: &str, frames: &[Vec<u8>]) {
    // errors
    let r = post_image(
        s,
        id,
        track,
        b"definitely not a png".to_vec(),
        "application/json",
    )
    .await;
    assert_eq!(r.status(), 422, "not an image");
    let small_png = visage::samples::png(&image::RgbImage::new(32, 32));
    let r = post_image(s, id, track, small_png, "application/json").await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    let detail = v["detail"].as_str().unwrap();
    assert!(
        detail.starts_with("the frame is 32×32 pixels but the reference image is 640×480"),
        "one image is 'the frame', not frames[0]: {v}"
    );
    assert!(
        detail.contains("method landmarks"),
        "it says what takes any size: {v}"
    );
    let r = post_image(s, id, "nope", frames[0].clone(), "application/json").await;
    assert_eq!(r.status(), 404);
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/tracks/{track}/frames")))
        .header("content-type", "text/plain")
        .body("x")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batches_order_and_errors() {
    let s = start(small()).await;
    let id = s.sample().await;
    let track = new_track(&s, &id).await;
    let frames: Vec<Vec<u8>> = futures_frames(&s, 4).await;
    // multipart batch of three, in order
    let mut form = reqwest::multipart::Form::new();
    for (k, f) in frames[..3].iter().enumerate() {
        form = form.part(
            format!("frame{k}"),
            reqwest::multipart::Part::bytes(f.clone())
                .mime_str("image/png")
                .unwrap(),
        );
    }
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/tracks/{track}/frames")))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    let got: Vec<u64> = v["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["frame"].as_u64().unwrap())
        .collect();
    assert_eq!(got, vec![1, 2, 3]);
    // binary output of one frame
    let r = post_image(
        &s,
        &id,
        &track,
        frames[3].clone(),
        "application/octet-stream",
    )
    .await;
    assert_eq!(r.headers()["x-frame-count"], "1");
    back_to_back_frames_are_ordered(&s, &id, &frames).await;
    bad_frames_are_refused(&s, &id, &track, &frames).await;
    // a session without a reference image cannot track
    let (_, v) = s.create(json!({"sample": "procedural", "features": [0, 1], "mouth_corners": [0, 1], "reference_points": [[0, 0], [10, 0]]})).await;
    let r = s
        .client
        .post(s.url(&format!(
            "/v1/sessions/{}/tracks",
            v["id"].as_str().unwrap()
        )))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    // delete
    let r = s
        .client
        .delete(s.url(&format!("/v1/sessions/{id}/tracks/{track}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(
        s.client
            .get(s.url(&format!("/v1/sessions/{id}/tracks/{track}")))
            .send()
            .await
            .unwrap()
            .status(),
        404
    );
    assert_eq!(
        s.client
            .get(s.url("/v1/samples/procedural/frames/100.png"))
            .send()
            .await
            .unwrap()
            .status(),
        404
    );
    let reference = png(&s, "/v1/samples/procedural/reference.png").await;
    assert!(reference.starts_with(b"\x89PNG"));
}

async fn futures_frames(s: &Server, n: usize) -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    for k in 0..n {
        v.push(png(s, &format!("/v1/samples/procedural/frames/{k}.png")).await);
    }
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_of_frames_becomes_one_animated_glb() {
    let s = start(small()).await;
    let id = s.sample().await;
    let track = new_track(&s, &id).await;
    let frames = futures_frames(&s, 6).await;
    let mut form = reqwest::multipart::Form::new();
    for (k, f) in frames.iter().enumerate() {
        form = form.part(
            format!("frame{k}"),
            reqwest::multipart::Part::bytes(f.clone())
                .mime_str("image/png")
                .unwrap(),
        );
    }
    let r = s
        .client
        .post(s.url(&format!(
            "/v1/sessions/{id}/tracks/{track}/animation?encoding=frames&fps=25"
        )))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "model/gltf-binary");
    assert_eq!(r.headers()["x-frame-count"], "6");
    assert_eq!(r.headers()["x-morph-targets"], "6");
    let glb = r.bytes().await.unwrap();
    assert_valid(&glb, "track animation");
    let (doc, _, _) = gltf::import_slice(&glb).unwrap();
    assert_eq!(doc.animations().count(), 1);
    let t: Value = s
        .get_json(&format!("/v1/sessions/{id}/tracks/{track}"))
        .await;
    assert_eq!(t["frames"], 6);
    let r = s
        .client
        .post(s.url(&format!(
            "/v1/sessions/{id}/tracks/{track}/animation?bogus=1"
        )))
        .header("content-type", "image/png")
        .body(frames[0].clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tracks_answered_frames_become_a_clip_without_sending_them_again() {
    let s = start(small()).await;
    let id = s.sample().await;
    let frames = futures_frames(&s, 5).await;
    let kept = new_track(&s, &id).await;
    let clip = |track: &str, query: &str| {
        s.client
            .get(s.url(&format!(
                "/v1/sessions/{id}/tracks/{track}/animation{query}"
            )))
            .header("accept", "application/json")
            .send()
    };
    // nothing answered yet: a 409 that says how to get frames
    let r = clip(&kept, "").await.unwrap();
    assert_eq!(r.status(), 409);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("/frames"), "{p}");
    for f in &frames {
        let r = post_image(&s, &id, &kept, f.clone(), "application/octet-stream").await;
        assert_eq!(r.status(), 200);
    }
    let t: Value = s
        .get_json(&format!("/v1/sessions/{id}/tracks/{kept}"))
        .await;
    assert_eq!(t["kept"]["frames"], 5, "{t}");
    assert_eq!(t["kept"]["first"], 1);
    assert_eq!(t["kept"]["last"], 5);
    // the same frames sent again as one clip, on a second track
    let other = new_track(&s, &id).await;
    let mut form = reqwest::multipart::Form::new();
    for (k, f) in frames.iter().enumerate() {
        form = form.part(
            format!("f{k}"),
            reqwest::multipart::Part::bytes(f.clone())
                .mime_str("image/png")
                .unwrap(),
        );
    }
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/tracks/{other}/animation")))
        .header("accept", "application/json")
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let sent = clip_positions(&r.json().await.unwrap());
    let r = clip(&kept, "").await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-frame-range"], "1-5");
    let again = clip_positions(&r.json().await.unwrap());
    assert_eq!(again.len(), sent.len());
    // solved again from the kept handles: the same frames to the solver's tolerance
    let worst = again
        .iter()
        .flatten()
        .zip(sent.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f64, f64::max);
    assert!(worst < 1e-2, "the kept clip is {worst} from the sent one");
    let moved = sent[4]
        .iter()
        .zip(&sent[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f64, f64::max);
    assert!(
        moved > 10.0 * worst,
        "the clip moves {moved}, the difference is {worst}"
    );
    // a range, as GLB
    let r = s
        .client
        .get(s.url(&format!(
            "/v1/sessions/{id}/tracks/{kept}/animation?from=2&to=4&encoding=frames"
        )))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "model/gltf-binary");
    assert_eq!(r.headers()["x-frame-count"], "3");
    assert_eq!(r.headers()["x-frame-range"], "2-4");
    assert_valid(&r.bytes().await.unwrap(), "kept track animation");
    for (query, status) in [
        ("?from=9", 409),
        ("?from=4&to=2", 422),
        ("?fps=0", 422),
        ("?to=x", 400),
    ] {
        let r = clip(&kept, query).await.unwrap();
        assert_eq!(r.status(), status, "{query}");
    }
}

/// Posts `bytes` with an `Idempotency-Key`; (status, frame number).
async fn post_keyed(s: &Server, id: &str, track: &str, bytes: Vec<u8>, key: &str) -> (u16, Value) {
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/tracks/{track}/frames")))
        .header("content-type", "image/png")
        .header("accept", "application/json")
        .header("idempotency-key", key)
        .body(bytes)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let v: Value = r.json().await.unwrap();
    (status, if status == 200 { v["frame"].clone() } else { v })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resent_batch_with_the_same_key_gets_the_same_frame_numbers() {
    let s = start(small()).await;
    let id = s.sample().await;
    let track = new_track(&s, &id).await;
    let f: Vec<Vec<u8>> = futures_frames(&s, 3).await;
    assert_eq!(
        post_keyed(&s, &id, &track, f[0].clone(), "a").await,
        (200, json!(1))
    );
    assert_eq!(
        post_keyed(&s, &id, &track, f[1].clone(), "b").await,
        (200, json!(2))
    );
    // the answer to "b" was lost: resent with its key, it is frame 2 again
    assert_eq!(
        post_keyed(&s, &id, &track, f[1].clone(), "b").await,
        (200, json!(2))
    );
    let again = post_image(&s, &id, &track, f[1].clone(), "application/json").await;
    assert_eq!(
        again.json::<Value>().await.unwrap()["frame"],
        3,
        "no key: the next frame"
    );
    assert_eq!(
        post_keyed(&s, &id, &track, f[2].clone(), "c").await,
        (200, json!(4))
    );
    assert_eq!(
        post_keyed(&s, &id, &track, f[2].clone(), "c").await,
        (200, json!(4))
    );
    let t: Value = s
        .get_json(&format!("/v1/sessions/{id}/tracks/{track}"))
        .await;
    assert_eq!(t["frames"], 4);
    // a key with a space or too long is refused before any work
    for bad in ["with space", &"k".repeat(256)] {
        let (st, v) = post_keyed(&s, &id, &track, f[0].clone(), bad).await;
        assert_eq!(st, 400, "{v}");
        assert!(
            v["detail"].as_str().unwrap().contains("Idempotency-Key"),
            "{v}"
        );
    }
    assert_eq!(
        s.get_json(&format!("/v1/sessions/{id}/tracks/{track}"))
            .await["frames"],
        4
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_positions_keep_the_precision_asked_for_and_sample_frames_come_as_jpeg() {
    let s = start(small()).await;
    let id = s.sample().await;
    let body = json!({"displacements_3d": vec![[0.0, 0.01, 0.02]; 16]});
    let post = |query: &'static str| {
        s.client
            .post(s.url(&format!("/v1/sessions/{id}/frames{query}")))
            .json(&body)
            .send()
    };
    let full = post("").await.unwrap().bytes().await.unwrap();
    let r = post("?precision=3").await.unwrap();
    assert_eq!(r.status(), 200);
    let short = r.bytes().await.unwrap();
    let (a, b): (Value, Value) = (
        serde_json::from_slice(&full).unwrap(),
        serde_json::from_slice(&short).unwrap(),
    );
    let (a, b) = (
        a["positions"].as_array().unwrap(),
        b["positions"].as_array().unwrap(),
    );
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
        // the two answers are two solves (to the solver's tolerance) as well as a rounding
        assert!((x - y).abs() <= 0.0005 + 2e-3, "{x} rounded to {y}");
        assert_eq!((y * 1000.0).round() / 1000.0, y);
    }
    assert!(
        short.len() * 2 < full.len(),
        "{} of {} bytes",
        short.len(),
        full.len()
    );
    for (query, status) in [
        ("?precision=10", 422),
        ("?precision=-1", 400),
        ("?bogus=1", 400),
    ] {
        assert_eq!(post(query).await.unwrap().status(), status, "{query}");
    }
    // a track's JSON answers round the same way; a JPEG frame of the sample clip is a frame
    let track = new_track(&s, &id).await;
    let jpeg = s
        .client
        .get(s.url("/v1/samples/procedural/frames/3.jpg"))
        .send()
        .await
        .unwrap();
    assert_eq!(jpeg.status(), 200);
    assert_eq!(jpeg.headers()["content-type"], "image/jpeg");
    let jpeg = jpeg.bytes().await.unwrap().to_vec();
    assert!(jpeg.starts_with(&[0xFF, 0xD8]));
    let r = s
        .client
        .post(s.url(&format!(
            "/v1/sessions/{id}/tracks/{track}/frames?precision=2"
        )))
        .header("content-type", "image/jpeg")
        .body(jpeg)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    for x in v["positions"].as_array().unwrap() {
        let x = x.as_f64().unwrap();
        assert_eq!((x * 100.0).round() / 100.0, x);
    }
}
