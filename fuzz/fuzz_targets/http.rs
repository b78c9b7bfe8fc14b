//! The request parsers behind the router: session configs (JSON and
//! multipart), frame bodies, animation bodies and track images, sent to the
//! real router in process. The first byte picks the route; the rest is the
//! body. Any answer but a 5xx is fine; a panic or a 5xx is a finding.
#![no_main]
use axum::body::Body;
use axum::http::{Request, header};
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;
use tower::ServiceExt;

struct Fixture {
    rt: tokio::runtime::Runtime,
    app: axum::Router,
    id: String,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        let config = visage::service::Config {
            sample_vertices: 600,
            max_vertices: 20_000,
            max_animation_frames: 50,
            ..Default::default()
        };
        let app = visage::service::app(visage::service::Shared::new(config));
        let id = rt.block_on(async {
            let r = app
                .clone()
                .oneshot(
                    Request::post("/v1/sessions")
                        .header(header::CONTENT_TYPE, "application/json")
                        .body(Body::from(r#"{"sample":"procedural"}"#))
                        .expect("request"),
                )
                .await
                .expect("answer");
            let b = http_body_util::BodyExt::collect(r.into_body())
                .await
                .expect("body")
                .to_bytes();
            let v: serde_json_lite::Value = serde_json_lite::from_slice(&b);
            v.id
        });
        Fixture { rt, app, id }
    })
}

/// The smallest JSON reader we need: the `id` field of the summary.
mod serde_json_lite {
    pub struct Value {
        pub id: String,
    }
    pub fn from_slice(b: &[u8]) -> Value {
        let s = String::from_utf8_lossy(b);
        let id = s
            .split("\"id\":\"")
            .nth(1)
            .and_then(|r| r.split('"').next())
            .unwrap_or("")
            .to_string();
        Value { id }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&pick, body)) = data.split_first() else {
        return;
    };
    let f = fixture();
    let (path, ct) = match pick % 6 {
        0 => ("/v1/sessions".to_string(), "application/json"),
        1 => (
            "/v1/sessions".to_string(),
            "multipart/form-data; boundary=XyZ",
        ),
        2 => (format!("/v1/sessions/{}/frames", f.id), "application/json"),
        3 => (
            format!("/v1/sessions/{}/animations", f.id),
            "application/json",
        ),
        4 => (
            format!("/v1/sessions/{}/tracks/none/frames", f.id),
            "image/png",
        ),
        _ => (
            format!("/v1/sessions/{}/frames", f.id),
            "multipart/form-data; boundary=XyZ",
        ),
    };
    let req = Request::post(path)
        .header(header::CONTENT_TYPE, ct)
        .header(header::ACCEPT, "application/json")
        .body(Body::from(body.to_vec()))
        .expect("request");
    let status =
        f.rt.block_on(f.app.clone().oneshot(req))
            .expect("infallible")
            .status();
    assert!(!status.is_server_error(), "{status} for route {}", pick % 6);
});
