//! The OpenAPI document is the contract: every router route is in it (and
//! nothing else), and every example validates against its schema.

use serde_json::Value;
use std::collections::BTreeSet;

mod common;

fn spec() -> Value {
    serde_yaml_ng::from_str(visage::service::OPENAPI_YAML).expect("openapi.yaml parses")
}

fn resolve<'a>(root: &'a Value, v: &'a Value) -> &'a Value {
    match v.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let mut cur = root;
            for part in r.trim_start_matches("#/").split('/') {
                cur = &cur[part];
            }
            assert!(!cur.is_null(), "dangling $ref {r}");
            resolve(root, cur)
        }
        None => v,
    }
}

/// A small JSON-Schema checker for the keywords the spec uses.
fn check(root: &Value, schema: &Value, v: &Value, at: &str) -> Result<(), String> {
    let schema = resolve(root, schema);
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array)
        && !alts.iter().any(|a| check(root, a, v, at).is_ok())
    {
        let why: Vec<String> = alts
            .iter()
            .filter_map(|a| check(root, a, v, at).err())
            .collect();
        return Err(format!("{at}: matches none of oneOf: {}", why.join("; ")));
    }
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
            _ => vec![],
        };
        let ok = types.iter().any(|t| match *t {
            "object" => v.is_object(),
            "array" => v.is_array(),
            "string" => v.is_string(),
            "number" => v.is_number(),
            "integer" => v.is_i64() || v.is_u64(),
            "boolean" => v.is_boolean(),
            "null" => v.is_null(),
            _ => false,
        });
        if !ok {
            return Err(format!("{at}: {v} is not of type {types:?}"));
        }
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array)
        && !e.contains(v)
    {
        return Err(format!("{at}: {v} not in {e:?}"));
    }
    if let (Some(m), Some(x)) = (schema.get("minimum").and_then(Value::as_f64), v.as_f64())
        && x < m
    {
        return Err(format!("{at}: {x} < minimum {m}"));
    }
    if let Some(o) = v.as_object() {
        for r in schema
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            let r = r.as_str().unwrap_or("");
            if !o.contains_key(r) {
                return Err(format!("{at}: missing required '{r}'"));
            }
        }
        let props = schema.get("properties").and_then(Value::as_object);
        for (k, val) in o {
            match props.and_then(|p| p.get(k)) {
                Some(s) => check(root, s, val, &format!("{at}.{k}"))?,
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return Err(format!("{at}: unexpected property '{k}'"));
                }
                None => {}
            }
        }
    }
    if let Some(a) = v.as_array() {
        if let Some(n) = schema.get("minItems").and_then(Value::as_u64)
            && (a.len() as u64) < n
        {
            return Err(format!("{at}: fewer than {n} items"));
        }
        if let Some(n) = schema.get("maxItems").and_then(Value::as_u64)
            && (a.len() as u64) > n
        {
            return Err(format!("{at}: more than {n} items"));
        }
        if let Some(items) = schema.get("items") {
            for (i, x) in a.iter().enumerate() {
                check(root, items, x, &format!("{at}[{i}]"))?;
            }
        }
    }
    Ok(())
}

#[test]
fn router_and_spec_list_the_same_routes() {
    let s = spec();
    let mut in_spec = BTreeSet::new();
    for (path, item) in s["paths"].as_object().unwrap() {
        for m in ["get", "post", "put", "delete", "patch"] {
            if item.get(m).is_some() {
                in_spec.insert((m.to_string(), path.clone()));
            }
        }
    }
    let in_router: BTreeSet<(String, String)> = visage::service::routes()
        .into_iter()
        .map(|(m, p, _)| (m.to_string(), p))
        .collect();
    assert_eq!(in_spec, in_router);
}

fn media_examples(root: &Value, content: &Value, at: &str, count: &mut usize) {
    for (mt, media) in content.as_object().into_iter().flatten() {
        let Some(schema) = media.get("schema") else {
            continue;
        };
        let mut examples: Vec<(String, &Value)> = Vec::new();
        if let Some(e) = media.get("example") {
            examples.push(("example".into(), e));
        }
        for (k, e) in media
            .get("examples")
            .and_then(Value::as_object)
            .into_iter()
            .flatten()
        {
            examples.push((k.clone(), &e["value"]));
        }
        for (name, e) in examples {
            if mt == "multipart/form-data" {
                // validate the config part against its own schema
                let cfg = &resolve(root, schema)["properties"]["config"];
                check(root, cfg, &e["config"], &format!("{at} {mt} {name}")).unwrap();
            } else {
                check(root, schema, e, &format!("{at} {mt} {name}")).unwrap();
            }
            *count += 1;
        }
    }
}

#[test]
fn every_example_validates_against_its_schema() {
    let s = spec();
    let mut count = 0;
    for (path, item) in s["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            if method == "parameters" {
                continue;
            }
            if let Some(rb) = op.get("requestBody") {
                media_examples(
                    &s,
                    &resolve(&s, rb)["content"],
                    &format!("{method} {path} request"),
                    &mut count,
                );
            }
            for (status, resp) in op["responses"].as_object().unwrap() {
                let resp = resolve(&s, resp);
                if let Some(c) = resp.get("content") {
                    media_examples(&s, c, &format!("{method} {path} {status}"), &mut count);
                }
            }
        }
    }
    assert!(count >= 25, "only {count} examples");
}

#[test]
fn real_responses_match_the_schemas() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let srv = common::start(visage::service::Config {
            sample_vertices: 1500,
            ..Default::default()
        })
        .await;
        let s = spec();
        let (_, summary) = srv
            .create(serde_json::json!({"sample": "procedural"}))
            .await;
        check(
            &s,
            &s["components"]["schemas"]["SessionSummary"],
            &summary,
            "summary",
        )
        .unwrap();
        let id = summary["id"].as_str().unwrap();
        let frame: Value = srv
            .frame(
                id,
                "application/json",
                serde_json::json!({"displacements": vec![[1.0, 0.5]; 16]}),
            )
            .await
            .json()
            .await
            .unwrap();
        check(
            &s,
            &s["components"]["schemas"]["FrameResult"],
            &frame,
            "frame",
        )
        .unwrap();
        let err: Value = srv.get_json("/v1/sessions/nope").await;
        check(&s, &s["components"]["schemas"]["Problem"], &err, "problem").unwrap();
    });
}

/// The real router answers every path and method the spec lists: nothing
/// is a route-level 404 ("no such route") or a 405. Parameters get made-up
/// values, so resource-level 404s (unknown session) are fine.
#[tokio::test]
async fn the_router_serves_every_path_of_the_spec() {
    let s = spec();
    let server = common::start(common::small()).await;
    let mut asked = 0;
    for (path, item) in s["paths"].as_object().unwrap() {
        let concrete = path
            .replace("{id}", "0123456789abcdef0123456789abcdef")
            .replace("{track}", "fedcba9876543210fedcba9876543210")
            .replace("{file}", "0.png");
        for m in ["get", "post", "put", "delete", "patch"] {
            if item.get(m).is_none() {
                continue;
            }
            let method = reqwest::Method::from_bytes(m.to_uppercase().as_bytes()).unwrap();
            let r = server
                .client
                .request(method, server.url(&concrete))
                .header("content-type", "application/json")
                .body("{}")
                .send()
                .await
                .unwrap();
            let status = r.status().as_u16();
            let body = r.text().await.unwrap_or_default();
            assert_ne!(status, 405, "{m} {path}: {body}");
            assert!(
                !(status == 404 && body.contains("no such route")),
                "{m} {path} is not routed: {body}"
            );
            asked += 1;
        }
    }
    assert!(asked >= 18, "{asked} operations");
}
