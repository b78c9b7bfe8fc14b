//! `/v1/sessions`: create, list, get, delete, and the neutral mesh.

use crate::service::AppState;
use crate::service::error::ApiError;
use crate::service::http::{glb_for, glb_response, missing, persist_error};
use crate::service::ids::new_id;
use crate::service::persist::{Definition, PersistError};
use crate::service::recipe::{Plan, build_entry, read_create};
use crate::service::spec::SessionSpec;
use crate::service::store::{Missing, SessionEntry};
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};
use std::sync::Arc;

/// Charges what `e`'s tracks and warm streams hold now against the
/// session budget, evicting other sessions' factors if needed.
///
/// # Errors
/// 413 when this session alone would exceed the whole budget.
pub(crate) fn recharge(state: &AppState, e: &SessionEntry) -> Result<(), ApiError> {
    let evicted = state.store.recharge(e).map_err(|budget| {
        ApiError::too_large(format!(
            "this session's tracks and streams would take it past the whole session memory budget of {budget} bytes; delete tracks first"
        ))
    })?;
    state.metrics.evicted.inc_by(evicted.len() as u64);
    for id in &evicted {
        tracing::info!(session = %id, "factor evicted (memory budget); its definition stays stored");
    }
    state.refresh_gauges();
    Ok(())
}

/// Puts a built session in memory, evicting others' factors to make room.
pub(crate) fn admit(state: &AppState, entry: Arc<SessionEntry>) -> Result<(), ApiError> {
    let evicted = state.store.insert(entry.clone()).map_err(|budget| ApiError::too_large(format!("this session needs {} bytes, more than the whole session memory budget of {budget} bytes", entry.bytes)))?;
    state.metrics.evicted.inc_by(evicted.len() as u64);
    for id in &evicted {
        tracing::info!(session = %id, "factor evicted (memory budget); its definition stays stored");
    }
    state.refresh_gauges();
    Ok(())
}

/// `POST /v1/sessions`: builds the session, stores its definition
/// (atomically, before answering), then answers 201.
pub async fn create_session(
    State(state): State<AppState>,
    req: Request,
) -> Result<Response, ApiError> {
    let plan = read_create(&state, req).await?;
    let mut def = Definition {
        id: new_id(),
        config: plan.config_raw.clone(),
        mesh: plan.mesh_bytes.clone(),
        image: plan.image_bytes.clone(),
        summary: Value::Null,
    };
    let entry = Arc::new(build_entry(&state, plan, def.id.clone()).await?);
    def.summary = entry.summary.clone();
    let st = state.clone();
    tokio::task::spawn_blocking(move || st.definitions.put(&def))
        .await
        .map_err(ApiError::internal)?
        .map_err(persist_error)?;
    state.refresh_gauges();
    admit(&state, entry.clone())?;
    let mut resp = (StatusCode::CREATED, axum::Json(entry.summary.clone())).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/sessions/{}", entry.id)) {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    Ok(resp)
}

/// A session by id: in memory, or rebuilt from its stored definition (the
/// first request after a restart or an eviction builds it; concurrent ones
/// wait for that one build).
pub(crate) async fn session(state: &AppState, id: &str) -> Result<Arc<SessionEntry>, ApiError> {
    if let Ok(e) = state.store.get(id) {
        return still_stored(state, e).await;
    }
    let gate = state.building_gate(id);
    let _g = gate.lock().await;
    let result = async {
        if let Ok(e) = state.store.get(id) {
            return Ok(e);
        }
        let st = state.clone();
        let key = id.to_string();
        let def = tokio::task::spawn_blocking(move || st.definitions.get(&key))
            .await
            .map_err(ApiError::internal)?;
        let def = match def {
            Ok(Some(d)) => d,
            Ok(None) => return Err(missing(id, Missing::Unknown)),
            Err(e @ PersistError::Corrupt { .. }) => {
                tracing::error!(session = %id, error = %e, "stored definition unreadable");
                state.metrics.store_corrupt.inc();
                return Err(ApiError::not_found(format!(
                    "session '{id}' cannot be restored: {e}"
                )));
            }
            Err(e) => return Err(persist_error(e)),
        };
        let req: SessionSpec = serde_json::from_slice(&def.config).map_err(|e| {
            state.metrics.store_corrupt.inc();
            ApiError::not_found(format!(
                "session '{id}' cannot be restored: its stored config no longer parses ({e})"
            ))
        })?;
        let plan = Plan {
            mesh_bytes: def.mesh,
            image_bytes: def.image,
            req,
            config_raw: def.config,
        };
        let entry = Arc::new(build_entry(state, plan, id.to_string()).await?);
        state.metrics.rebuilds.inc();
        tracing::info!(session = %id, "rebuilt from its stored definition");
        admit(state, entry.clone())?;
        Ok(entry)
    }
    .await;
    state.release_gate(id);
    result
}

/// `e` if its definition is still stored. A shared store is checked when
/// this replica last looked more than `store_recheck_ms` ago: another
/// replica may have deleted the session.
pub(crate) async fn still_stored(
    state: &AppState,
    e: Arc<SessionEntry>,
) -> Result<Arc<SessionEntry>, ApiError> {
    let recheck = std::time::Duration::from_millis(state.config.store_recheck_ms);
    let due = e.checked.lock().map_or(true, |t| t.elapsed() >= recheck);
    if !due || !state.definitions.shared() {
        return Ok(e);
    }
    let st = state.clone();
    let key = e.id.clone();
    let found = tokio::task::spawn_blocking(move || st.definitions.exists(&key))
        .await
        .map_err(ApiError::internal)?
        .map_err(persist_error)?;
    if found {
        if let Ok(mut t) = e.checked.lock() {
            *t = std::time::Instant::now();
        }
        return Ok(e);
    }
    state.store.remove(&e.id);
    state.refresh_gauges();
    tracing::info!(session = %e.id, "deleted from the store by another replica; dropped here");
    Err(ApiError::not_found(format!(
        "session '{}' was deleted",
        e.id
    )))
}

/// `GET /v1/sessions`: the summaries of sessions in memory, and the ids
/// of stored sessions whose factor is not built now (any request to one
/// builds it).
pub async fn list_sessions(State(state): State<AppState>) -> Response {
    if state.definitions.shared() {
        // other replicas' sessions too
        let st = state.clone();
        if let Ok(Err(e)) = tokio::task::spawn_blocking(move || st.definitions.refresh()).await {
            tracing::warn!(error = %e, "listing the session store failed");
        }
    }
    let live = state.store.list();
    let live_ids: std::collections::HashSet<&str> = live.iter().map(|e| e.id.as_str()).collect();
    let mut stored: Vec<String> = state
        .definitions
        .ids()
        .into_iter()
        .filter(|id| !live_ids.contains(id.as_str()))
        .collect();
    stored.sort();
    let list: Vec<Value> = live.iter().map(|e| e.summary.clone()).collect();
    axum::Json(json!({ "sessions": list, "stored": stored })).into_response()
}

/// `GET /v1/sessions/{id}`
pub async fn get_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let e = session(&state, &id).await?;
    Ok(axum::Json(e.summary.clone()).into_response())
}

/// `DELETE /v1/sessions/{id}`
pub async fn delete_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let st = state.clone();
    let key = id.clone();
    let stored = tokio::task::spawn_blocking(move || st.definitions.delete(&key))
        .await
        .map_err(ApiError::internal)?
        .map_err(persist_error)?;
    let live = state.store.remove(&id);
    if !(stored || live) {
        return Err(missing(
            &id,
            state.store.get(&id).err().unwrap_or(Missing::Unknown),
        ));
    }
    state.refresh_gauges();
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// `GET /v1/sessions/{id}/mesh`: the neutral mesh as GLB.
pub async fn get_mesh(
    State(state): State<AppState>,
    Path(id): Path<String>,
    q: crate::service::routes::samples::QueryResult<MeshQuery>,
) -> Result<Response, ApiError> {
    let q = crate::service::routes::samples::query(q)?;
    let e = session(&state, &id).await?;
    let bytes = state
        .run_job(move || {
            let rest = e.session().rest_positions();
            if q.plain {
                Ok(crate::output::gltf::mesh_glb(&e.mesh, rest))
            } else {
                glb_for(&e, rest, None)
            }
        })
        .await??;
    Ok(glb_response(bytes))
}

/// Query of `GET /v1/sessions/{id}/mesh`.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeshQuery {
    /// `true`: the session's mesh alone as one primitive in upload order and world units (what
    /// binary frame positions index directly), without the uploaded asset's other meshes,
    /// materials and nodes. Default `false`: the uploaded asset itself.
    #[serde(default)]
    pub plain: bool,
}
