//! Face detection and landmarks: the models against Google's MediaPipe on a real photo (committed
//! with its reference, made by `tools/reference/mediapipe_reference.py`), `/v1/landmarks`, bad
//! images, and detection tracks through the real server.

mod common;

use common::{small, start};
use image::{ImageEncoder, Rgb, RgbImage};
use serde_json::{Value, json};
use visage::face::FaceModels;

const ASTRONAUT: &[u8] = include_bytes!("../assets/photo/astronaut.png");
const SHUTTLE: &[u8] = include_bytes!("data/face/shuttle.png");
const CMYK: &[u8] = include_bytes!("data/face/cmyk.jpg");
const REFERENCE: &str = include_str!("data/face/astronaut.mediapipe.json");

/// The ICT face's 16 feature vertices (brows, eyes, nose, mouth corners, lips).
const ICT_FEATURES: [u32; 16] = [
    268, 1401, 3615, 2509, 1507, 1528, 3742, 3721, 4857, 1140, 3360, 1147, 5708, 6213, 0, 5518,
];

fn reference() -> Value {
    serde_json::from_str(REFERENCE).unwrap()
}

fn mean_distance(ours: &[[f32; 3]], theirs: &Value) -> (f64, f64) {
    let theirs = theirs.as_array().unwrap();
    assert_eq!(ours.len(), theirs.len());
    let mut sum = 0.0;
    let mut max: f64 = 0.0;
    for (p, q) in ours.iter().zip(theirs) {
        let (x, y) = (q[0].as_f64().unwrap(), q[1].as_f64().unwrap());
        let d = ((f64::from(p[0]) - x).powi(2) + (f64::from(p[1]) - y).powi(2)).sqrt();
        sum += d;
        max = max.max(d);
    }
    (sum / ours.len() as f64, max)
}

fn decode(bytes: &[u8]) -> RgbImage {
    image::load_from_memory(bytes).unwrap().to_rgb8()
}

fn png(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// The photo with everything below the nose stretched down by 15 %: the mouth and chin move.
fn stretched_jaw() -> Vec<u8> {
    let img = decode(ASTRONAUT);
    let out = RgbImage::from_fn(img.width(), img.height(), |x, y| {
        let cut = 135.0;
        let sy = if (y as f32) < cut {
            y as f32
        } else {
            cut + (y as f32 - cut) / 1.15
        };
        *img.get_pixel(x, sy.round().min(img.height() as f32 - 1.0) as u32)
    });
    png(&image::DynamicImage::ImageRgb8(out))
}

#[test]
fn the_models_match_mediapipe_on_a_real_photo() {
    let models = FaceModels::load().unwrap();
    let img = decode(ASTRONAUT);
    let r = reference();
    let faces = models.faces(&img, 1).unwrap();
    assert_eq!(faces.len(), 1);
    let (mean, max) = mean_distance(&faces[0].landmarks.points, &r["faces"][0]);
    assert!(mean < 0.5, "landmarks {mean} px mean from MediaPipe's");
    assert!(max < 2.0, "landmarks {max} px max from MediaPipe's");
    let b = &r["detections"][0]["box"];
    for k in 0..4 {
        let d = (f64::from(faces[0].bbox[k]) - b[k].as_f64().unwrap()).abs();
        assert!(d < 0.5, "box[{k}] {d} px from MediaPipe's");
    }
    // z follows x's scale: the nose tip is toward the camera
    assert!(faces[0].landmarks.points[1][2] < faces[0].landmarks.points[234][2]);
}

#[test]
fn an_image_without_a_face_has_none() {
    let models = FaceModels::load().unwrap();
    assert!(models.faces(&decode(SHUTTLE), 4).unwrap().is_empty());
    let grey = RgbImage::from_pixel(64, 64, Rgb([128, 128, 128]));
    assert!(models.faces(&grey, 1).unwrap().is_empty());
}

#[test]
fn video_mode_follows_the_face_and_detects_again_after_it_is_lost() {
    let models = FaceModels::load().unwrap();
    let face = decode(ASTRONAUT);
    let empty = decode(SHUTTLE);
    let mut state = visage::face::VideoState::default();
    let first = state.step(&models, &face).unwrap().unwrap();
    assert!(first.detected);
    let second = state.step(&models, &face).unwrap().unwrap();
    assert!(
        !second.detected,
        "the second frame's region comes from the first's landmarks"
    );
    let (mean, _) = mean_distance(&second.landmarks.points, &reference()["faces"][0]);
    assert!(
        mean < 1.0,
        "tracked landmarks {mean} px from the static ones"
    );
    assert!(state.step(&models, &empty).unwrap().is_none());
    // the state survives serialisation (another replica continues the track)
    let stored = serde_json::to_string(&state).unwrap();
    let mut state: visage::face::VideoState = serde_json::from_str(&stored).unwrap();
    let again = state.step(&models, &face).unwrap().unwrap();
    assert!(again.detected);
}

#[test]
fn a_detected_frame_is_reproduced_by_the_next_identical_one() {
    let models = FaceModels::load().unwrap();
    let face = decode(ASTRONAUT);
    let mut state = visage::face::VideoState::default();
    let first = state.step(&models, &face).unwrap().unwrap();
    let second = state.step(&models, &face).unwrap().unwrap();
    assert!(first.detected && !second.detected);
    let d: Vec<f32> = first
        .landmarks
        .points
        .iter()
        .zip(&second.landmarks.points)
        .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt())
        .collect();
    let mean = d.iter().sum::<f32>() / d.len() as f32;
    let max = d.iter().copied().fold(0.0, f32::max);
    eprintln!("identical frames: landmarks {mean:.3} px apart on average, {max:.3} px at most");
    // the detector's region alone gave about 2 px
    assert!(mean < 0.1 && max < 0.3, "mean {mean} px, max {max} px");
}

async fn post_image(s: &common::Server, path: &str, ct: &str, body: Vec<u8>) -> reqwest::Response {
    s.client
        .post(s.url(path))
        .header("content-type", ct)
        .body(body)
        .send()
        .await
        .unwrap()
}

#[tokio::test]
async fn landmarks_of_a_photo_over_http() {
    let s = start(small()).await;
    let r = post_image(&s, "/v1/landmarks", "image/png", ASTRONAUT.to_vec()).await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(320), Some(240))
    );
    let faces = v["faces"].as_array().unwrap();
    assert_eq!(faces.len(), 1);
    let ours: Vec<[f32; 3]> = serde_json::from_value(faces[0]["landmarks"].clone()).unwrap();
    assert_eq!(ours.len(), 468);
    let (mean, _) = mean_distance(&ours, &reference()["faces"][0]);
    assert!(mean < 0.5, "{mean}");
    assert!(faces[0]["score"].as_f64().unwrap() > 0.9);

    let r = post_image(
        &s,
        "/v1/landmarks?max_faces=3",
        "image/png",
        SHUTTLE.to_vec(),
    )
    .await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["faces"], json!([]));
}

#[tokio::test]
async fn bad_images_get_a_problem_and_odd_ones_are_read() {
    let s = start(small()).await;
    let tiny = png(&image::DynamicImage::ImageRgb8(RgbImage::new(1, 1)));
    let p = common::problem(
        post_image(&s, "/v1/landmarks", "image/png", tiny).await,
        422,
    )
    .await;
    assert_eq!(p["pointer"], "body");
    // a header declaring 20000×20000 pixels is refused before any pixel is decoded
    let mut huge = Vec::new();
    image::codecs::png::PngEncoder::new(&mut huge)
        .write_image(&[0u8; 3], 1, 1, image::ExtendedColorType::Rgb8)
        .unwrap();
    huge[16..20].copy_from_slice(&20000u32.to_be_bytes());
    huge[20..24].copy_from_slice(&20000u32.to_be_bytes());
    let crc = crc32fast::hash(&huge[12..29]);
    huge[29..33].copy_from_slice(&crc.to_be_bytes());
    common::problem(
        post_image(&s, "/v1/landmarks", "image/png", huge).await,
        413,
    )
    .await;
    let truncated = ASTRONAUT[..ASTRONAUT.len() / 2].to_vec();
    common::problem(
        post_image(&s, "/v1/landmarks", "image/png", truncated).await,
        422,
    )
    .await;
    // a JPEG cut short is refused, not answered as a half-grey picture without a face
    let mut jpeg = Vec::new();
    image::load_from_memory(ASTRONAUT)
        .unwrap()
        .to_rgb8()
        .write_to(
            &mut std::io::Cursor::new(&mut jpeg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
    let p = common::problem(
        post_image(&s, "/v1/landmarks", "image/jpeg", jpeg[..3000].to_vec()).await,
        422,
    )
    .await;
    assert!(p["detail"].as_str().unwrap().contains("truncated"), "{p}");
    common::problem(
        post_image(&s, "/v1/landmarks", "text/plain", b"hi".to_vec()).await,
        415,
    )
    .await;
    common::problem(
        post_image(
            &s,
            "/v1/landmarks?max_faces=0",
            "image/png",
            ASTRONAUT.to_vec(),
        )
        .await,
        422,
    )
    .await;
    common::problem(
        post_image(&s, "/v1/landmarks?faces=2", "image/png", ASTRONAUT.to_vec()).await,
        400,
    )
    .await;
    // grey, 16-bit and CMYK images are real photos too: read, converted to 8-bit RGB
    let photo = image::load_from_memory(ASTRONAUT).unwrap();
    let grey = png(&image::DynamicImage::ImageLuma8(photo.to_luma8()));
    let deep = png(&image::DynamicImage::ImageRgb16(photo.to_rgb16()));
    for (what, ct, body, faces) in [
        ("grey", "image/png", grey, 1),
        ("16-bit", "image/png", deep, 1),
        ("CMYK, 80×60", "image/jpeg", CMYK.to_vec(), 1),
    ] {
        let r = post_image(&s, "/v1/landmarks", ct, body).await;
        assert_eq!(r.status(), 200, "{what}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["faces"].as_array().unwrap().len(), faces, "{what}");
    }
    // and the service is unharmed
    let r = post_image(&s, "/v1/landmarks", "image/png", ASTRONAUT.to_vec()).await;
    assert_eq!(r.status(), 200);
}

async fn track_frame(s: &common::Server, id: &str, track: &str, body: Vec<u8>) -> Value {
    let r = post_image(
        s,
        &format!("/v1/sessions/{id}/tracks/{track}/frames"),
        "image/png",
        body,
    )
    .await;
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

fn rms_from(a: &Value, b: &Value) -> f64 {
    let (a, b) = (a.as_array().unwrap(), b.as_array().unwrap());
    let s: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x.as_f64().unwrap() - y.as_f64().unwrap()).powi(2))
        .sum();
    (s / a.len() as f64).sqrt()
}

/// The session's neutral mesh, from a frame of zero displacements.
async fn rest(s: &common::Server, id: &str) -> Value {
    rest_of(s, id, 16).await
}

/// The neutral mesh of a session of `points` points.
async fn rest_of(s: &common::Server, id: &str, points: usize) -> Value {
    let r = s
        .frame(
            id,
            "application/json",
            json!({"displacements_3d": vec![[0.0; 3]; points]}),
        )
        .await;
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

#[tokio::test]
async fn a_detection_track_needs_no_points_placed_by_hand() {
    let s = start(small()).await;
    // the ICT face with its 16 features and nothing else: the track's first frame is the
    // reference, here taken as the neutral as it is (the paper's)
    let (st, v) = s
        .create(json!({"sample": "face", "features": ICT_FEATURES, "mouth_corners": [12, 13], "neutral": "reference"}))
        .await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let rest = rest(&s, &id).await;
    let r = s.post_track(&id).await;
    assert_eq!(r.status(), 201);
    let t: Value = r.json().await.unwrap();
    assert_eq!(t["method"], "landmarks");
    assert_eq!(
        t["neutral"],
        Value::Null,
        "no reference before the first face"
    );
    let track = t["id"].as_str().unwrap().to_string();

    let first = track_frame(&s, &id, &track, ASTRONAUT.to_vec()).await;
    assert_eq!(first["stats"]["face"], true);
    assert_eq!(first["status"].as_array().unwrap().len(), 16);
    assert!(
        first["status"]
            .as_array()
            .unwrap()
            .iter()
            .all(|x| x == "detected")
    );
    assert_eq!(first["landmarks"].as_array().unwrap().len(), 468);
    let b = &reference()["detections"][0]["box"];
    assert!((first["face"]["box"][0].as_f64().unwrap() - b[0].as_f64().unwrap()).abs() < 15.0);
    // the neutral frame gives the neutral mesh
    let moved = rms_from(&first["positions"], &rest["positions"]);
    assert!(moved < 1e-3, "the neutral frame moved the mesh by {moved}");

    let open = track_frame(&s, &id, &track, stretched_jaw()).await;
    let moved = rms_from(&open["positions"], &rest["positions"]);
    assert!(
        moved > 1e-3,
        "a stretched jaw did not move the mesh ({moved})"
    );

    // no face: 200, face false, the previous frame's mesh, the frame counted
    let none = track_frame(&s, &id, &track, SHUTTLE.to_vec()).await;
    assert_eq!(none["stats"]["face"], false);
    assert_eq!(none["face"], Value::Null);
    assert_eq!(none["frame"], 3);
    assert_eq!(none["positions"], open["positions"]);
    assert!(
        none["status"]
            .as_array()
            .unwrap()
            .iter()
            .all(|x| x == "missing")
    );

    // and the face is found again
    let back = track_frame(&s, &id, &track, ASTRONAUT.to_vec()).await;
    assert_eq!(back["stats"]["face"], true);
    assert_eq!(back["face"]["detected"], true);
    let moved = rms_from(&back["positions"], &rest["positions"]);
    assert!(
        moved < 1e-3,
        "back at the neutral face the mesh is {moved} from rest"
    );
}

#[tokio::test]
async fn the_reference_image_gives_the_neutral_and_lk_stays_available() {
    let s = start(small()).await;
    use base64::Engine as _;
    let b64 = base64::engine::general_purpose::STANDARD.encode(ASTRONAUT);
    let (st, v) = s
        .create(json!({"sample": "face", "features": ICT_FEATURES, "mouth_corners": [12, 13], "reference_image": b64}))
        .await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let mk = |body: Option<Value>| {
        let mut req = s.client.post(s.url(&format!("/v1/sessions/{id}/tracks")));
        if let Some(b) = body {
            req = req.json(&b);
        }
        req.send()
    };
    // a detected reference has its expression estimated (the default); this photo's, a slight
    // smile, is within what a face of another shape reads as, so nothing is taken away
    assert_eq!(v["neutral"]["mode"], "estimate", "{}", v["neutral"]);
    assert_eq!(v["neutral"]["expression"]["size"], 0.0, "{}", v["neutral"]);
    assert!(v["neutral"]["expression"]["residual"].as_f64().unwrap() > 0.0);
    assert_eq!(
        v["neutral"]["expression"]["coefficients"]
            .as_array()
            .unwrap()
            .len(),
        15
    );
    let t: Value = mk(None).await.unwrap().json().await.unwrap();
    assert_eq!(t["method"], "landmarks");
    assert_eq!(t["reference"], "session");
    assert_eq!(t["neutral"], v["neutral"]);
    let lk: Value = mk(Some(json!({"method": "lk"})))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(lk["method"], "lk");
    let r = mk(Some(json!({"method": "sift"}))).await.unwrap();
    common::problem(r, 422).await;
    // the reference frame itself gives (nearly) the neutral mesh on both
    let rest = rest(&s, &id).await;
    for t in [&t, &lk] {
        let f = track_frame(&s, &id, t["id"].as_str().unwrap(), ASTRONAUT.to_vec()).await;
        let moved = rms_from(&f["positions"], &rest["positions"]);
        assert!(moved < 1e-2, "{}: {moved}", t["method"]);
    }
    // a reference image without a face is refused at creation, naming the field
    let b64 = base64::engine::general_purpose::STANDARD.encode(SHUTTLE);
    let (st, p) = s
        .create(json!({"sample": "face", "features": ICT_FEATURES, "mouth_corners": [12, 13], "reference_image": b64}))
        .await;
    assert_eq!(st, 422);
    assert_eq!(p["pointer"], "reference_image");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_replica_continues_a_detection_track() {
    let dir = std::env::temp_dir().join(format!("visage-face-store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = || visage::service::Config {
        store: format!("file://{}", dir.display()),
        ..small()
    };
    let (a, b) = (start(config()).await, start(config()).await);
    let (st, v) = a
        .create(json!({"sample": "face", "features": ICT_FEATURES, "mouth_corners": [12, 13]}))
        .await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let track = a.track(&id, json!({"method": "landmarks"})).await;
    let first = track_frame(&a, &id, &track, stretched_jaw()).await;
    assert_eq!(first["face"]["detected"], true);
    // replica b: the stored state carries the region (no detector run) and the track's neutral
    // (the stretched first frame), so it answers as a track that never moved would
    let next = track_frame(&b, &id, &track, stretched_jaw()).await;
    assert_eq!(next["frame"], 2);
    assert_eq!(next["face"]["detected"], false);
    let control = a.track(&id, json!({"method": "landmarks"})).await;
    track_frame(&a, &id, &control, stretched_jaw()).await;
    let same = track_frame(&a, &id, &control, stretched_jaw()).await;
    let d = rms_from(&next["positions"], &same["positions"]);
    assert!(
        d < 1e-3,
        "the resumed track answers {d} away from one that stayed"
    );
    // and it is near the first frame's answer (the same face, cropped from the previous
    // landmarks): the resumed track kept its reference and the estimate on it
    let moved = rms_from(&next["positions"], &first["positions"]);
    assert!(moved < 0.05, "the resumed track lost its neutral: {moved}");
    let summary = b
        .get_json(&format!("/v1/sessions/{id}/tracks/{track}"))
        .await;
    assert_eq!(summary["method"], "landmarks");
    assert_eq!(summary["reference"], "first_frame");
    assert_eq!(summary["neutral"]["mode"], "estimate");
    assert_eq!(summary["frames"], 2);
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test]
async fn a_mediapipe_scheme_session_needs_no_reference_for_detection() {
    let s = start(small()).await;
    let (st, v) = s
        .create(json!({"sample": "face", "landmarks": {"scheme": "mediapipe"}}))
        .await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let r = s.post_track(&id).await;
    let track = common::created_id(r).await;
    let first = track_frame(&s, &id, &track, ASTRONAUT.to_vec()).await;
    let status = first["status"].as_array().unwrap();
    assert_eq!(status.len(), 478);
    assert_eq!(status.iter().filter(|x| *x == "detected").count(), 468);
    assert_eq!(
        status[470], "missing",
        "the iris points are not given by this model"
    );
    let open = track_frame(&s, &id, &track, stretched_jaw()).await;
    assert_eq!(open["stats"]["face"], true);
    // frames of absolute points need a reference, which this session leaves to detection
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"landmarks": vec![[100.0, 100.0, 0.0]; 478]}),
        )
        .await;
    assert_eq!(r.status(), 422);
}

/// `reference: first_frame` (formerly `neutral`) makes a webcam's face the reference even on a
/// session with a reference of its own (here the sample face, whose reference points are its
/// rendered image's); `lk` refuses it. A binary answer with `landmarks=true` carries the positions, then the 468 landmarks, and
/// the frame's stats as headers.
#[tokio::test]
async fn a_track_can_take_its_first_frame_as_the_neutral_and_answer_landmarks_in_binary() {
    let s = start(small()).await;
    let (st, v) = s
        .create(json!({"sample": "face", "neutral": "reference"}))
        .await;
    assert_eq!(st, 201, "{v}");
    assert_eq!(v["neutral"]["mode"], "reference");
    assert_eq!(v["neutral"]["expression"], Value::Null);
    let id = v["id"].as_str().unwrap().to_string();
    let mk = |body: Value| {
        s.client
            .post(s.url(&format!("/v1/sessions/{id}/tracks")))
            .json(&body)
            .send()
    };
    common::problem(
        mk(json!({"method": "lk", "neutral": "first_frame"}))
            .await
            .unwrap(),
        422,
    )
    .await;
    let session: Value = mk(json!({"method": "landmarks"}))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(session["reference"], "session");
    let own: Value = mk(json!({"method": "landmarks", "neutral": "first_frame"}))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(own["reference"], "first_frame");
    let rest = rest(&s, &id).await;
    // the photo against the rendered reference is far from neutral; as its own neutral it is neutral
    let far = track_frame(&s, &id, session["id"].as_str().unwrap(), ASTRONAUT.to_vec()).await;
    let near = track_frame(&s, &id, own["id"].as_str().unwrap(), ASTRONAUT.to_vec()).await;
    let (far, near) = (
        rms_from(&far["positions"], &rest["positions"]),
        rms_from(&near["positions"], &rest["positions"]),
    );
    assert!(
        near < 1e-2 && far > 10.0 * near,
        "first frame {near}, session reference {far}"
    );
    // binary with landmarks: the jaw frame
    let track = own["id"].as_str().unwrap();
    let url = s.url(&format!(
        "/v1/sessions/{id}/tracks/{track}/frames?landmarks=true"
    ));
    let post = |accept: &'static str| {
        s.client
            .post(&url)
            .header("content-type", "image/png")
            .header("accept", accept)
            .body(stretched_jaw())
            .send()
    };
    let r = post("application/octet-stream").await.unwrap();
    assert_eq!(r.status(), 200);
    let h = r.headers().clone();
    assert_eq!(h["x-landmark-count"], "468");
    assert_eq!(h["x-face"], "true");
    assert!(h.contains_key("x-head-pose") && h.contains_key("x-solve-ms"));
    let n: usize = h["x-vertex-count"].to_str().unwrap().parse().unwrap();
    let body = r.bytes().await.unwrap();
    assert_eq!(body.len(), 12 * (n + 468));
    let f: Vec<f32> = body
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    // the landmarks are in the photo's pixels (320 x 240), the positions moved from the neutral
    let lm = &f[3 * n..];
    assert!(
        lm.chunks(3)
            .all(|p| (0.0..320.0).contains(&p[0]) && (0.0..240.0).contains(&p[1]))
    );
    let moved = (0..3 * n)
        .map(|i| (f64::from(f[i]) - rest["positions"][i].as_f64().unwrap()).abs())
        .fold(0.0, f64::max);
    assert!(moved > 0.1, "the jaw frame moved the mesh by {moved}");
    // JSON positions carry the landmarks anyway; GLB cannot
    let r = post("application/json").await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["landmarks"].as_array().map(Vec::len), Some(468));
    let p = common::problem(post("model/gltf-binary").await.unwrap(), 422).await;
    assert_eq!(p["pointer"], "landmarks");
}

/// A track's first frame mid-expression: its expression is estimated and shown (`neutral:
/// estimate`, the default for a detected reference); with `neutral_refine` a calmer frame of the
/// same face becomes the neutral, counted in the stats and kept in the track's summary.
#[tokio::test]
async fn a_track_estimates_its_first_frames_expression_and_refines_its_neutral() {
    let s = start(small()).await;
    let (st, v) = s
        .create(json!({"sample": "face", "landmarks": {"scheme": "mediapipe"}}))
        .await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let mk = |body: Value| {
        s.client
            .post(s.url(&format!("/v1/sessions/{id}/tracks")))
            .json(&body)
            .send()
    };
    // refining is for landmarks tracks on their own frames
    let p = common::problem(
        mk(json!({"method": "lk", "neutral_refine": true}))
            .await
            .unwrap(),
        422,
    )
    .await;
    assert_eq!(p["pointer"], "neutral_refine");
    let p = common::problem(mk(json!({"neutral_refine": "yes"})).await.unwrap(), 422).await;
    assert!(
        p["detail"].as_str().unwrap().contains("neutral_refine"),
        "{p}"
    );
    let t: Value = mk(json!({"neutral_refine": true}))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(t["neutral_refine"], true);
    let track = t["id"].as_str().unwrap().to_string();
    let rest = rest_of(&s, &id, 478).await;
    let plain: Value = mk(json!({})).await.unwrap().json().await.unwrap();
    // the sample clip rendered: its most expressive frame first, then its neutral face (the same
    // face as the mesh, so the estimate is not held back by a shape of another face)
    let clip = visage::samples::SampleClip::new(
        std::sync::Arc::new(visage::samples::SampleFace::ict().unwrap()),
        visage::samples::ClipMotion::None,
    )
    .unwrap();
    let moved = |n: usize| -> f64 {
        clip.points[n]
            .iter()
            .zip(&clip.face.reference_points)
            .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
            .sum()
    };
    let most = (0..clip.points.len())
        .max_by(|&a, &b| moved(a).total_cmp(&moved(b)))
        .unwrap();
    let expressive = clip.frame_image(most).unwrap();
    let open = visage::samples::png(&expressive);
    let calm = visage::samples::png(&clip.reference_image());
    let first = track_frame(&s, &id, &track, open.clone()).await;
    assert_eq!(first["stats"]["face"], true);
    assert_eq!(first["stats"]["neutral_revision"], 0);
    let shown = rms_from(&first["positions"], &rest["positions"]);
    assert!(
        shown > 1e-3,
        "the reference's expression is shown ({shown})"
    );
    let summary = s
        .get_json(&format!("/v1/sessions/{id}/tracks/{track}"))
        .await;
    let size = summary["neutral"]["expression"]["size"].as_f64().unwrap();
    assert_eq!(summary["neutral"]["mode"], "estimate");
    assert!(size > 0.0);
    // then the calm face. Whether it becomes the neutral depends on the two estimates, which the
    // detector's own offsets from the mesh's points hold back here (the engine's tests check the
    // rule with synthetic truth); the frame's revision and the summary's agree either way, and a
    // refined neutral is a calmer one
    let settled = track_frame(&s, &id, &track, calm.clone()).await;
    let revision = settled["stats"]["neutral_revision"].as_u64().unwrap();
    let summary = s
        .get_json(&format!("/v1/sessions/{id}/tracks/{track}"))
        .await;
    assert_eq!(summary["neutral_revision"], revision);
    let now = summary["neutral"]["expression"]["size"].as_f64().unwrap();
    assert!(
        revision == 0 && now == size || revision == 1 && now < 0.8 * size,
        "{revision}: {now} against {size}"
    );
    // a track that does not refine keeps its first neutral
    let plain_id = plain["id"].as_str().unwrap();
    track_frame(&s, &id, plain_id, open).await;
    let kept = track_frame(&s, &id, plain_id, calm).await;
    assert_eq!(kept["stats"]["neutral_revision"], 0);
    // and a session can refuse the estimate: then refining has nothing to compare
    let (st, v) = s
        .create(
            json!({"sample": "face", "landmarks": {"scheme": "mediapipe"}, "neutral": "reference"}),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    let other = v["id"].as_str().unwrap();
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{other}/tracks")))
        .json(&json!({"neutral_refine": true}))
        .send()
        .await
        .unwrap();
    common::problem(r, 422).await;
    let (st, p) = s
        .create(json!({"sample": "face", "neutral": "guess"}))
        .await;
    assert!(st == 400 || st == 422, "{st}");
    assert!(p["detail"].as_str().unwrap().contains("neutral"), "{p}");
}
