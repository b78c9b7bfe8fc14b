//! Input far beyond the image or the face is a 422 naming the field; a
//! detail stays short whatever the number; a wrongly shaped value names
//! where it is.

mod common;

use common::{small, start};
use serde_json::{Value, json};

fn zeros(n: usize) -> Vec<[f64; 2]> {
    vec![[0.0, 0.0]; n]
}

/// A frame of `body` on session `id`: its status and problem body.
async fn frame_problem(server: &common::Server, id: &str, body: Value) -> (u16, Value) {
    common::any_problem(server.frame(id, "application/json", body).await).await
}

/// A 422 whose detail starts with `field` and whose pointer is it.
fn assert_names(status: u16, body: &Value, field: &str) {
    assert_eq!(status, 422, "{body}");
    let detail = body["detail"].as_str().unwrap_or("");
    assert!(detail.starts_with(field), "{body}");
    assert_eq!(body["pointer"], field, "{body}");
}

#[tokio::test]
async fn values_beyond_the_image_or_the_face_are_refused_by_name() {
    let server = start(small()).await;
    let id = server.sample().await;
    let mut d = zeros(16);
    d[3] = [0.0, 1e6];
    let (status, body) = frame_problem(&server, &id, json!({ "displacements": d })).await;
    assert_names(status, &body, "displacements[3]");

    let mut d3 = vec![[0.0f64; 3]; 16];
    d3[15] = [0.0, 0.0, 1e300];
    let (status, body) = frame_problem(&server, &id, json!({ "displacements_3d": d3 })).await;
    assert_names(status, &body, "displacements_3d[15]");

    // a reasonable frame still answers
    let ok = server
        .frame(
            &id,
            "application/json",
            json!({ "displacements": zeros(16) }),
        )
        .await;
    assert_eq!(ok.status().as_u16(), 200);
}

#[tokio::test]
async fn a_huge_exaggeration_gets_a_short_detail() {
    let server = start(small()).await;
    let id = server.sample().await;
    let (status, body) = frame_problem(
        &server,
        &id,
        json!({ "displacements": zeros(16), "exaggeration": 1e308 }),
    )
    .await;
    assert_eq!(status, 422);
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.len() < 120, "{detail}");
    assert!(detail.contains("exaggeration"), "{detail}");
}

#[tokio::test]
async fn a_three_number_pair_names_its_field() {
    let server = start(small()).await;
    let id = server.sample().await;
    let mut points: Vec<Vec<f64>> = vec![vec![0.0, 0.0]; 16];
    points[5] = vec![1.0, 2.0, 3.0];
    let (status, body) = frame_problem(&server, &id, json!({ "points": points })).await;
    assert!(status == 400 || status == 422, "{status} {body}");
    assert!(
        body["detail"].as_str().unwrap().contains("points[5]"),
        "{body}"
    );
}
