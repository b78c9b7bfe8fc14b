//! Shared helpers of the integration tests: the real server on
//! 127.0.0.1:0 and a reqwest client.
#![allow(dead_code)]

use reqwest::header::ACCEPT;
use serde_json::{Value, json};
use visage::service::{Config, Shared, app};

pub struct Server {
    pub base: String,
    pub client: reqwest::Client,
}

pub async fn start(config: Config) -> Server {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let state = Shared::new(config);
    tokio::spawn(async move {
        axum::serve(listener, app(state)).await.unwrap();
    });
    Server {
        base: format!("http://{addr}"),
        client: reqwest::Client::new(),
    }
}

pub fn small() -> Config {
    Config {
        sample_vertices: 2000,
        ..Config::default()
    }
}

impl Server {
    pub fn url(&self, p: &str) -> String {
        format!("{}{p}", self.base)
    }
    pub async fn create(&self, body: Value) -> (reqwest::StatusCode, Value) {
        let r = self
            .client
            .post(self.url("/v1/sessions"))
            .json(&body)
            .send()
            .await
            .unwrap();
        let s = r.status();
        (s, r.json().await.unwrap_or(Value::Null))
    }
    pub async fn sample(&self) -> String {
        let (s, v) = self.create(json!({"sample": "face"})).await;
        assert_eq!(s, 201, "{v}");
        v["id"].as_str().unwrap().to_string()
    }
    pub async fn frame(&self, id: &str, accept: &str, body: Value) -> reqwest::Response {
        self.client
            .post(self.url(&format!("/v1/sessions/{id}/frames")))
            .header(ACCEPT, accept)
            .json(&body)
            .send()
            .await
            .unwrap()
    }
    pub async fn create_multipart(&self, form: reqwest::multipart::Form) -> reqwest::Response {
        self.client
            .post(self.url("/v1/sessions"))
            .multipart(form)
            .send()
            .await
            .unwrap()
    }
}
