//! `/v1/sessions`: create, list, get, delete, and the neutral mesh.

use crate::service::AppState;
use crate::service::auth::Caller;
use crate::service::auth::{Role, quota_error};
use crate::service::error::ApiError;
use crate::service::http::{glb_for, glb_response, missing, persist_error};
use crate::service::ids::new_id;
use crate::service::persist::{Definition, PersistError};
use crate::service::recipe::{Plan, build_entry, read_create};
use crate::service::spec::SessionSpec;
use crate::service::store::{Missing, SessionEntry};
use crate::service::tenant::StoreKey;
use axum::Extension;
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
pub(crate) async fn create_session(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    req: Request,
) -> Result<Response, ApiError> {
    check_session_quota(&state, &caller)?;
    let plan = read_create(&state, req).await?;
    let mut def = Definition {
        id: new_id(),
        config: plan.config_raw.clone(),
        mesh: plan.mesh_bytes.clone(),
        image: plan.image_bytes.clone(),
        summary: Value::Null,
    };
    let key = caller.tenant.key(&def.id);
    let entry = Arc::new(build_entry(&state, plan, key.clone()).await?);
    def.summary = entry.summary.clone();
    check_bytes_quota(&state, &caller, def.encode().len())?;
    let st = state.clone();
    tokio::task::spawn_blocking(move || st.definitions.put(&key, &def))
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

/// 429 when the caller's tenant already stores its quota of sessions.
fn check_session_quota(state: &AppState, caller: &Caller) -> Result<(), ApiError> {
    let Some(limit) = caller.quotas.sessions else {
        return Ok(());
    };
    let (held, _) = state.definitions.usage_of(&caller.tenant);
    if held as u64 >= limit {
        return Err(quota_error(
            format!(
                "quota sessions: tenant '{}' stores {held} of its {limit} sessions; delete one first",
                caller.tenant.name()
            ),
            60,
        ));
    }
    Ok(())
}

/// 429 when `needed` more bytes would take the caller's tenant past its
/// stored-bytes quota.
fn check_bytes_quota(state: &AppState, caller: &Caller, needed: usize) -> Result<(), ApiError> {
    let Some(limit) = caller.quotas.stored_bytes else {
        return Ok(());
    };
    let (_, used) = state.definitions.usage_of(&caller.tenant);
    if used + needed as u64 > limit {
        return Err(quota_error(
            format!(
                "quota stored_bytes: tenant '{}' stores {used} of its {limit} bytes and this session needs {needed}; delete sessions first",
                caller.tenant.name()
            ),
            60,
        ));
    }
    Ok(())
}

/// A session by key: in memory, or rebuilt from its stored definition (the
/// first request after a restart or an eviction builds it; concurrent ones
/// wait for that one build). The key is in the caller's space, so another
/// tenant's session is not found here, by the same path as an absent one.
pub(crate) async fn session(
    state: &AppState,
    key: &StoreKey,
) -> Result<Arc<SessionEntry>, ApiError> {
    let id = key.id();
    if let Ok(e) = state.store.get(key) {
        return still_stored(state, e).await;
    }
    let scoped = key.scoped();
    let gate = state.building_gate(&scoped);
    let _g = gate.lock().await;
    let result = async {
        if let Ok(e) = state.store.get(key) {
            return Ok(e);
        }
        let st = state.clone();
        let k = key.clone();
        let def = tokio::task::spawn_blocking(move || st.definitions.get(&k))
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
        let entry = Arc::new(build_entry(state, plan, key.clone()).await?);
        state.metrics.rebuilds.inc();
        tracing::info!(session = %id, "rebuilt from its stored definition");
        admit(state, entry.clone())?;
        Ok(entry)
    }
    .await;
    state.release_gate(&scoped);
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
    let key = e.key.clone();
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
    state.store.remove(&e.key);
    state.refresh_gauges();
    tracing::info!(session = %e.id, "deleted from the store by another replica; dropped here");
    Err(ApiError::not_found(format!(
        "session '{}' was deleted",
        e.id
    )))
}

/// `GET /v1/sessions`: the summaries of the caller's sessions in memory,
/// and the ids of its stored sessions whose factor is not built now (any
/// request to one builds it). An admin sees every tenant's.
pub(crate) async fn list_sessions(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
) -> Response {
    if state.definitions.shared() {
        // other replicas' sessions too
        let st = state.clone();
        if let Ok(Err(e)) = tokio::task::spawn_blocking(move || st.definitions.refresh()).await {
            tracing::warn!(error = %e, "listing the session store failed");
        }
    }
    let all = caller.role == Role::Admin;
    let mine = |k: &StoreKey| all || k.belongs_to(&caller.tenant);
    let live: Vec<_> = state
        .store
        .list()
        .into_iter()
        .filter(|e| mine(&e.key))
        .collect();
    let live_keys: std::collections::HashSet<&StoreKey> = live.iter().map(|e| &e.key).collect();
    let mut stored: Vec<String> = state
        .definitions
        .keys()
        .into_iter()
        .filter(|k| mine(k) && !live_keys.contains(k))
        .map(|k| k.id().to_string())
        .collect();
    stored.sort();
    let list: Vec<Value> = live.iter().map(|e| e.summary.clone()).collect();
    axum::Json(json!({ "sessions": list, "stored": stored })).into_response()
}

/// `GET /v1/sessions/{id}`
pub(crate) async fn get_session(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let e = session(&state, &caller.tenant.key(&id)).await?;
    Ok(axum::Json(e.summary.clone()).into_response())
}

/// `DELETE /v1/sessions/{id}`
pub(crate) async fn delete_session(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let key = caller.tenant.key(&id);
    let st = state.clone();
    let k = key.clone();
    let stored = tokio::task::spawn_blocking(move || st.definitions.delete(&k))
        .await
        .map_err(ApiError::internal)?
        .map_err(persist_error)?;
    let live = state.store.remove(&key);
    if !(stored || live) {
        return Err(missing(
            &id,
            state.store.get(&key).err().unwrap_or(Missing::Unknown),
        ));
    }
    state.refresh_gauges();
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// `GET /v1/sessions/{id}/mesh`: the neutral mesh as GLB.
pub(crate) async fn get_mesh(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    q: crate::service::routes::samples::QueryResult<MeshQuery>,
) -> Result<Response, ApiError> {
    let q = crate::service::routes::samples::query(q)?;
    let e = session(&state, &caller.tenant.key(&id)).await?;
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
pub(crate) struct MeshQuery {
    /// `true`: the session's mesh alone as one primitive in upload order and world units (what
    /// binary frame positions index directly), without the uploaded asset's other meshes,
    /// materials and nodes. Default `false`: the uploaded asset itself.
    #[serde(default)]
    pub plain: bool,
}
