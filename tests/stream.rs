//! The WebSocket stream on the real server: images and JSON frames in,
//! answers per target session out, latest wins under a flood, bad input
//! answered and survived, the track continued after a reconnect.

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

mod common;
use common::{Server, start};

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(s: &Server, path: &str) -> (Socket, String) {
    let url = format!("{}{path}", s.base.replace("http://", "ws://"));
    let (ws, resp) = tokio_tungstenite::connect_async(url).await.unwrap();
    let track = resp.headers()["x-track-id"].to_str().unwrap().to_string();
    (ws, track)
}

/// The next text message as JSON (answers or errors), skipping pings.
async fn next_json(ws: &mut Socket) -> Value {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(60), ws.next())
            .await
            .expect("an answer within 60 s")
            .expect("the stream is open")
            .unwrap();
        match m {
            Message::Text(t) => return serde_json::from_str(&t).unwrap(),
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("expected a text message, got {other:?}"),
        }
    }
}

async fn create(s: &Server, body: Value) -> (String, usize) {
    let (st, v) = s.create(body).await;
    assert_eq!(st, 201, "{v}");
    (
        v["id"].as_str().unwrap().to_string(),
        v["uploaded_vertices"].as_u64().unwrap() as usize,
    )
}

async fn metric(s: &Server, name: &str) -> f64 {
    s.get_text("/metrics")
        .await
        .lines()
        .find(|l| l.starts_with(name))
        .and_then(|l| l.rsplit(' ').next()?.parse().ok())
        .unwrap_or(0.0)
}

/// A flood: latest wins, drops reported, the last frame always answered.
async fn flood_keeps_the_latest(ws: &mut Socket, frames: &[Vec<u8>], face: &str) {
    // a flood: latest wins, drops reported, the last frame always answered
    let sent = 30;
    for k in 0..sent {
        ws.send(Message::Binary(frames[k % frames.len()].clone().into()))
            .await
            .unwrap();
    }
    let (mut answered, mut dropped, mut last) = (0, 0, 7);
    while last < 7 + sent {
        let a = next_json(ws).await;
        let n = a["frame"].as_u64().unwrap() as usize;
        assert!(n >= last, "in order: {n} after {last}");
        if a["session"] == json!(face) {
            answered += 1;
            dropped += a["stats"]["dropped"].as_u64().unwrap() as usize;
        }
        last = n;
    }
    let _ = next_json(ws).await; // the last frame's second answer
    assert_eq!(
        answered + dropped,
        sent,
        "every frame answered or counted as dropped"
    );
    assert!(dropped > 0, "a flood drops stale frames");
    eprintln!("flood of {sent} frames: {answered} answered, {dropped} dropped");
}

#[tokio::test]
async fn a_stream_drives_several_avatars_and_survives_bad_input() {
    let s = start(common::small()).await;
    let (face, face_v) = create(&s, json!({"sample": "face"})).await;
    let (proc_id, proc_v) = create(&s, json!({"sample": "procedural"})).await;
    let frames: Vec<Vec<u8>> = {
        let mut v = Vec::new();
        for n in [0, 20, 30, 40, 50] {
            v.push(
                s.get_bytes(&format!("/v1/samples/face/frames/{n}.png"))
                    .await,
            );
        }
        v
    };
    let (mut ws, track) = connect(
        &s,
        &format!("/v1/sessions/{face}/stream?format=json&reference=first_frame&also={proc_id}:1.5"),
    )
    .await;
    let detections_before = metric(&s, "visage_stream_detections_total").await;
    // every frame: one answer per session, in order, finite
    for (k, img) in frames.iter().enumerate() {
        ws.send(Message::Binary(img.clone().into())).await.unwrap();
        for (sid, n) in [(&face, face_v), (&proc_id, proc_v)] {
            let a = next_json(&mut ws).await;
            assert_eq!(a["frame"], k, "{a}");
            assert_eq!(a["session"], json!(sid));
            let p = a["positions"].as_array().unwrap();
            assert_eq!(p.len(), 3 * n);
            assert!(p.iter().all(|x| x.as_f64().is_some_and(f64::is_finite)));
            assert_eq!(a["stats"]["face"], true, "{}", a["stats"]);
        }
    }
    let detections = metric(&s, "visage_stream_detections_total").await - detections_before;
    assert_eq!(detections, frames.len() as f64, "one detection a frame");
    // a broken image and JSON of the wrong shape: an error each, then on
    ws.send(Message::Binary(frames[1][..300].to_vec().into()))
        .await
        .unwrap();
    let e = next_json(&mut ws).await;
    assert_eq!(e["error"]["frame"], 5, "{e}");
    assert!(e["error"]["status"].as_u64().unwrap() / 100 == 4, "{e}");
    ws.send(Message::Text(r#"{"points": 3}"#.into()))
        .await
        .unwrap();
    let e = next_json(&mut ws).await;
    assert_eq!(e["error"]["frame"], 6, "{e}");
    assert_eq!(e["error"]["status"], 422, "{e}");
    ws.send(Message::Binary(frames[2].clone().into()))
        .await
        .unwrap();
    assert_eq!(next_json(&mut ws).await["frame"], 7);
    assert_eq!(next_json(&mut ws).await["frame"], 7);
    flood_keeps_the_latest(&mut ws, &frames, &face).await;
    ws.close(None).await.unwrap();
    // the track stored what the stream did, and a reconnect continues it
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t: Value = serde_json::from_str(
        &s.get_text(&format!("/v1/sessions/{face}/tracks/{track}"))
            .await,
    )
    .unwrap();
    let frames_done = t["frames"].as_u64().unwrap();
    assert!(frames_done >= 6, "{t}");
    let (mut ws, again) = connect(
        &s,
        &format!("/v1/sessions/{face}/stream?format=binary&landmarks=true&track={track}"),
    )
    .await;
    assert_eq!(again, track);
    ws.send(Message::Binary(frames[3].clone().into()))
        .await
        .unwrap();
    let m = loop {
        match ws.next().await.unwrap().unwrap() {
            Message::Binary(b) => break b,
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("{other:?}"),
        }
    };
    let u32_at = |o: usize| u32::from_le_bytes(m[o..o + 4].try_into().unwrap());
    assert_eq!(u32_at(0), 0, "numbers count this connection's messages");
    assert_eq!(u32_at(24) as usize, 3 * face_v);
    assert_eq!(u32_at(28), 468);
    assert_eq!(m.len(), 64 + 4 * (3 * face_v + 3 * 468));
    let flags = u16::from_le_bytes([m[20], m[21]]);
    assert_eq!(flags & 1, 1, "face found");
    assert_eq!(flags & 16, 16, "a head pose");
    let v: Vec<f32> = m[64..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert!(v.iter().all(|x| x.is_finite()));
    ws.close(None).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t: Value = serde_json::from_str(
        &s.get_text(&format!("/v1/sessions/{face}/tracks/{track}"))
            .await,
    )
    .unwrap();
    assert_eq!(t["frames"].as_u64().unwrap(), frames_done + 1, "{t}");
}

#[tokio::test]
async fn bad_streams_are_refused_before_the_upgrade_or_closed_with_a_code() {
    let s = start(visage::service::Config {
        max_body_bytes: 1 << 20,
        ..common::small()
    })
    .await;
    let (id, _) = create(&s, json!({"sample": "procedural"})).await;
    // refused as 4xx problems before any upgrade
    for (path, status) in [
        (format!("/v1/sessions/{id}/stream?format=xml"), 400),
        (format!("/v1/sessions/{id}/stream?also=nope"), 404),
        (format!("/v1/sessions/{id}/stream?output=weights"), 422),
        (format!("/v1/sessions/{id}/stream?also={id}:x"), 422),
        (
            "/v1/sessions/0123456789abcdef0123456789abcdef/stream".into(),
            404,
        ),
    ] {
        let url = format!("{}{path}", s.base.replace("http://", "ws://"));
        match tokio_tungstenite::connect_async(url).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(r)) => {
                assert_eq!(r.status().as_u16(), status, "{path}");
            }
            other => panic!("{path}: {other:?}"),
        }
    }
    // a plain GET is not an upgrade
    assert_eq!(
        s.status(&format!("/v1/sessions/{id}/stream")).await / 100,
        4
    );
    // an oversized message closes the stream with 1009; the server goes on
    let (mut ws, _) = connect(&s, &format!("/v1/sessions/{id}/stream?format=json")).await;
    let _ = ws.send(Message::Binary(vec![0u8; 2 << 20].into())).await;
    let closed = loop {
        match tokio::time::timeout(Duration::from_secs(20), ws.next()).await {
            Ok(Some(Ok(Message::Close(Some(f))))) => break Some(u16::from(f.code)),
            Ok(Some(Ok(_))) => continue,
            _ => break None,
        }
    };
    assert!(closed.is_none_or(|c| c == 1009), "{closed:?}");
    assert_eq!(s.status("/healthz").await, 200);
    // JSON frames on a stream: displacements in, positions out
    let (mut ws, _) = connect(&s, &format!("/v1/sessions/{id}/stream?format=json")).await;
    ws.send(Message::Text(
        json!({"displacements": vec![[1.0, 0.5]; 16], "time": 0.25})
            .to_string()
            .into(),
    ))
    .await
    .unwrap();
    let a = next_json(&mut ws).await;
    assert_eq!(a["frame"], 0);
    assert_eq!(a["stats"]["time"], 0.25);
    assert!(a["positions"].as_array().unwrap().len() > 100);
}
