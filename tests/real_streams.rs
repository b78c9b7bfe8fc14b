//! Real streams through the public API (issue 42): the webcam stream that
//! once made the solve diverge to 1e18 and NaN, and the Megamind clip at
//! 320×240, each replayed in order through a detection track of a
//! `{"sample": "face"}` session as the page sends them (binary answers with
//! landmarks). Every value must be finite and inside the mesh's box by a
//! margin, and at most 1 % of frames may end unconverged.
//!
//! The footage is third-party and not shipped: the tests read it from
//! `../shared/data/video/` and skip, saying so, when it is absent.

mod common;

use serde_json::json;
use std::path::{Path, PathBuf};

fn frames_in(dir: &Path) -> Option<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "jpg" || e == "png"))
        .collect();
    files.sort();
    (!files.is_empty()).then_some(files)
}

/// What a replay saw.
#[derive(Debug, Default)]
struct Replay {
    frames: usize,
    unconverged: usize,
    bad_values: usize,
    outside: usize,
    implausible_diverged: usize,
}

/// Replays JPEG `images` in order through a first-frame detection track.
async fn replay(images: Vec<Vec<u8>>) -> Replay {
    let s = common::start(visage::service::Config::default()).await;
    let (status, created) = s.create(json!({"sample": "face"})).await;
    assert!(status.is_success(), "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/tracks")))
        .json(&json!({"method": "landmarks", "reference": "first_frame"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap_or_default());
    let track: serde_json::Value = r.json().await.unwrap();
    let track = track["id"].as_str().unwrap().to_string();
    let mut seen = Replay::default();
    // the first frame is the track's neutral, so its answer is the rest mesh: its box, grown by its
    // own size on every side, is where every answer must stay
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    let mut margin = [0.0; 3];
    for (k, img) in images.into_iter().enumerate() {
        let r = s
            .client
            .post(s.url(&format!(
                "/v1/sessions/{id}/tracks/{track}/frames?landmarks=true"
            )))
            .header("content-type", "image/jpeg")
            .header("accept", "application/octet-stream")
            .body(img)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "frame {k}");
        let h = r.headers().clone();
        let header = |n: &str| {
            h.get(n)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("")
                .to_string()
        };
        let n: usize = header("x-vertex-count").parse().unwrap();
        let body = r.bytes().await.unwrap();
        let values: Vec<f32> = body
            .chunks_exact(4)
            .take(3 * n)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if k == 0 {
            for p in values.chunks_exact(3) {
                for c in 0..3 {
                    lo[c] = lo[c].min(f64::from(p[c]));
                    hi[c] = hi[c].max(f64::from(p[c]));
                }
            }
            margin = [0, 1, 2].map(|c| hi[c] - lo[c]);
        }
        seen.frames += 1;
        seen.unconverged += usize::from(header("x-converged") != "true");
        seen.implausible_diverged += usize::from(header("x-implausible-reason") == "diverged");
        seen.bad_values += values.iter().filter(|v| !v.is_finite()).count();
        seen.outside += values
            .chunks_exact(3)
            .filter(|p| {
                (0..3).any(|c| {
                    let v = f64::from(p[c]);
                    v < lo[c] - margin[c] || v > hi[c] + margin[c]
                })
            })
            .count();
    }
    seen
}

fn jpeg_files(dir: &Path) -> Option<Vec<Vec<u8>>> {
    let files = frames_in(dir)?;
    Some(files.iter().map(|f| std::fs::read(f).unwrap()).collect())
}

/// The frames scaled to 320×240 JPEG, as the page sends a webcam's.
fn as_webcam(dir: &Path) -> Option<Vec<Vec<u8>>> {
    let files = frames_in(dir)?;
    Some(
        files
            .iter()
            .map(|f| {
                let img = image::open(f).unwrap().to_rgb8();
                let small =
                    image::imageops::resize(&img, 320, 240, image::imageops::FilterType::Triangle);
                let mut out = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
                    .encode_image(&small)
                    .unwrap();
                out
            })
            .collect(),
    )
}

fn check(name: &str, seen: &Replay) {
    eprintln!("{name}: {seen:?}");
    assert_eq!(seen.bad_values, 0, "{name}: non-finite values");
    assert_eq!(
        seen.outside, 0,
        "{name}: vertices outside the mesh's box by its size"
    );
    assert_eq!(
        seen.implausible_diverged, 0,
        "{name}: frames with a diverged solve"
    );
    assert!(
        seen.unconverged * 100 <= seen.frames,
        "{name}: {} of {} frames unconverged (at most 1 %)",
        seen.unconverged,
        seen.frames
    );
}

/// The frames of `dir` read by `read`, or `None` after saying the test is skipped.
fn shared_frames(dir: &Path, read: fn(&Path) -> Option<Vec<Vec<u8>>>) -> Option<Vec<Vec<u8>>> {
    let images = read(dir);
    if images.is_none() {
        eprintln!(
            "skipped: {} is absent (the shared data is not beside this checkout)",
            dir.display()
        );
    }
    images
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_webcam_stream_that_broke_the_solve_stays_finite_and_converged() {
    let dir = Path::new("../shared/data/video/webcam-stream");
    let Some(images) = shared_frames(dir, jpeg_files) else {
        return;
    };
    let seen = replay(images).await;
    assert_eq!(seen.frames, 218);
    check("webcam-stream", &seen);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn megamind_at_webcam_size_stays_finite_and_converged() {
    let dir = Path::new("../shared/data/video/megamind/frames");
    let Some(images) = shared_frames(dir, as_webcam) else {
        return;
    };
    let seen = replay(images).await;
    check("megamind 320x240", &seen);
}
