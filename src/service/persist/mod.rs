//! Session definitions that survive restarts.
//!
//! A definition is what a create request carried: its JSON config (the
//! body, or the multipart `config` part), the mesh bytes as uploaded with
//! their content type, and the reference image. A session's factor is
//! rebuilt from it on first use after a restart or an eviction, with the
//! same id; the build is deterministic, and frames stop within the
//! tolerance of the fixed point, so the frames equal those before.
//!
//! One small trait, [`DefinitionStore`], holds the bytes: [`FileStore`] (a
//! directory, the default: `file://./visage-data`), [`s3::S3Store`]
//! (`s3://bucket/prefix`, any S3-compatible server, through the
//! `object_store` crate) and [`MemoryStore`] (`memory:`, nothing outlives
//! the process). [`Definitions`] adds the byte limit and the codec.
//!
//! Several replicas may share one store (a shared volume or a bucket); a
//! directory behaves exactly as a bucket does. Definitions never change once
//! written (ids are random and never reused), so the only news a replica
//! can miss is a deletion: a replica checks that a session it holds in
//! memory is still stored when it last checked more than
//! `VISAGE_STORE_RECHECK_MS` ago (default 1000 ms), which bounds how long a
//! session deleted through another replica keeps answering there. The byte
//! limit counts what this replica has seen: its own writes, every read,
//! and a full listing at start and every minute.
//!
//! File format (`<id>.def`): the line `visage-definition 1\n`, a JSON
//! header line (id, part lengths, mesh content type, CRC-32 of the parts,
//! the summary at create time), then the parts: config, mesh, image.
//! Writes are atomic: a temporary file in the same directory, fsync,
//! rename, fsync of the directory. A process killed mid-write leaves only
//! a temporary file, removed at the next start; it is never served.

mod backend;
mod local;
pub mod s3;

pub use backend::{DefinitionStore, PersistError};
pub use local::{FileStore, MemoryStore};

use crate::service::ids::is_session_id;
use crate::service::tenant::{StoreKey, Tenant, is_tenant_dir};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

/// What a create request carried: enough to build the session again.
#[derive(Debug, Clone, PartialEq)]
pub struct Definition {
    /// The session id.
    pub id: String,
    /// The create request's JSON config, as sent.
    pub config: Vec<u8>,
    /// The mesh bytes as uploaded, with their content type.
    pub mesh: Option<(Vec<u8>, Option<String>)>,
    /// The reference image bytes as uploaded.
    pub image: Option<Vec<u8>>,
    /// The summary answered at create time.
    pub summary: serde_json::Value,
}

const MAGIC: &[u8] = b"visage-definition 1\n";

#[derive(Serialize, Deserialize)]
struct Header {
    id: String,
    config_len: u64,
    mesh_len: Option<u64>,
    mesh_type: Option<String>,
    image_len: Option<u64>,
    crc32: u32,
    summary: serde_json::Value,
}

impl Definition {
    /// Encodes the definition (see the module docs for the layout).
    pub fn encode(&self) -> Vec<u8> {
        let mesh = self.mesh.as_ref().map(|m| m.0.as_slice());
        let image = self.image.as_deref();
        let mut crc = crc32fast::Hasher::new();
        crc.update(&self.config);
        crc.update(mesh.unwrap_or_default());
        crc.update(image.unwrap_or_default());
        let header = Header {
            id: self.id.clone(),
            config_len: self.config.len() as u64,
            mesh_len: mesh.map(|m| m.len() as u64),
            mesh_type: self.mesh.as_ref().and_then(|m| m.1.clone()),
            image_len: image.map(|i| i.len() as u64),
            crc32: crc.finalize(),
            summary: self.summary.clone(),
        };
        let h = serde_json::to_vec(&header).unwrap_or_default();
        let mut out = Vec::with_capacity(
            MAGIC.len() + h.len() + 1 + self.config.len() + mesh.map_or(0, <[u8]>::len),
        );
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&h);
        out.push(b'\n');
        out.extend_from_slice(&self.config);
        out.extend_from_slice(mesh.unwrap_or_default());
        out.extend_from_slice(image.unwrap_or_default());
        out
    }

    /// Decodes what [`Definition::encode`] wrote for `id`.
    ///
    /// # Errors
    /// [`PersistError::Corrupt`] naming what is wrong.
    pub fn decode(id: &str, bytes: &[u8]) -> Result<Definition, PersistError> {
        let corrupt = |why: &str| PersistError::Corrupt {
            id: id.to_string(),
            why: why.to_string(),
        };
        let rest = bytes
            .strip_prefix(MAGIC)
            .ok_or_else(|| corrupt("not a visage definition (bad first line)"))?;
        let nl = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| corrupt("no header line"))?;
        let header: Header =
            serde_json::from_slice(&rest[..nl]).map_err(|e| corrupt(&format!("header: {e}")))?;
        if header.id != id {
            return Err(corrupt(&format!("it names session '{}'", header.id)));
        }
        let body = &rest[nl + 1..];
        let lens = [
            header.config_len,
            header.mesh_len.unwrap_or(0),
            header.image_len.unwrap_or(0),
        ];
        let total = lens
            .iter()
            .try_fold(0u64, |a, &b| a.checked_add(b))
            .ok_or_else(|| corrupt("part lengths overflow"))?;
        if total != body.len() as u64 {
            return Err(corrupt(&format!(
                "holds {} bytes of parts, the header says {total} (truncated?)",
                body.len()
            )));
        }
        let (config, rest) = body.split_at(lens[0] as usize);
        let (mesh, image) = rest.split_at(lens[1] as usize);
        let mut crc = crc32fast::Hasher::new();
        crc.update(body);
        if crc.finalize() != header.crc32 {
            return Err(corrupt("checksum mismatch"));
        }
        Ok(Definition {
            id: id.to_string(),
            config: config.to_vec(),
            mesh: header.mesh_len.map(|_| (mesh.to_vec(), header.mesh_type)),
            image: header.image_len.map(|_| image.to_vec()),
            summary: header.summary,
        })
    }
}

/// The definition store in use, with its byte limit.
#[derive(Debug)]
pub struct Definitions {
    backend: Box<dyn DefinitionStore>,
    limit: u64,
    sizes: Mutex<HashMap<StoreKey, u64>>,
}

impl Definitions {
    /// Opens the store named by `url` (`file://<dir>`, `s3://<bucket>/<prefix>`
    /// or `memory:`) with a limit of `limit` bytes, and indexes what it holds.
    ///
    /// # Errors
    /// A bad URL, a directory that cannot be opened, or a bucket that cannot
    /// be listed.
    pub fn open(url: &str, limit: u64) -> Result<Definitions, PersistError> {
        let backend: Box<dyn DefinitionStore> = if url == "memory:" || url == "memory" {
            Box::new(MemoryStore::default())
        } else if let Some(dir) = url.strip_prefix("file://") {
            Box::new(FileStore::open(Path::new(dir))?)
        } else if url.starts_with("s3://") {
            Box::new(s3::S3Store::open(url)?)
        } else {
            return Err(PersistError::BadUrl(url.to_string()));
        };
        Self::with_backend(backend, limit)
    }

    /// An empty in-memory store (`memory:`) with a limit of `limit` bytes.
    pub fn memory(limit: u64) -> Definitions {
        Definitions {
            backend: Box::<MemoryStore>::default(),
            limit,
            sizes: Mutex::new(HashMap::new()),
        }
    }

    /// Wraps `backend` with a limit of `limit` bytes.
    ///
    /// # Errors
    /// When the backend cannot list what it holds.
    pub fn with_backend(
        backend: Box<dyn DefinitionStore>,
        limit: u64,
    ) -> Result<Definitions, PersistError> {
        let d = Definitions {
            backend,
            limit,
            sizes: Mutex::new(HashMap::new()),
        };
        d.refresh()?;
        Ok(d)
    }

    /// Lists the store again (the public space and every tenant folder), so
    /// that definitions written or deleted by other replicas count in
    /// [`Definitions::usage`], [`Definitions::keys`] and the byte limit.
    ///
    /// # Errors
    /// The backend's.
    pub fn refresh(&self) -> Result<(), PersistError> {
        let mut dirs = vec![String::new()];
        for d in self.backend.list_dirs("t")? {
            if is_tenant_dir(&d) {
                dirs.push(format!("t/{d}"));
            }
        }
        let mut listed = HashMap::new();
        for dir in &dirs {
            for (name, size) in self.backend.list(dir)? {
                if let Some(key) = StoreKey::from_listing(dir, &name) {
                    listed.insert(key, size);
                }
            }
        }
        *self.sizes() = listed;
        Ok(())
    }

    fn sizes(&self) -> std::sync::MutexGuard<'_, HashMap<StoreKey, u64>> {
        self.sizes.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// (definitions, bytes) held, as of this replica's last write, read or
    /// [`Definitions::refresh`].
    pub fn usage(&self) -> (usize, u64) {
        let s = self.sizes();
        (s.len(), s.values().sum())
    }

    /// (definitions, bytes) of `tenant`, as [`Definitions::usage`] counts.
    pub fn usage_of(&self, tenant: &Tenant) -> (usize, u64) {
        let s = self.sizes();
        s.iter()
            .filter(|(k, _)| k.belongs_to(tenant))
            .fold((0, 0), |(n, b), (_, size)| (n + 1, b + size))
    }

    /// Whether other processes may write the same store.
    pub fn shared(&self) -> bool {
        self.backend.shared()
    }

    /// Stores `def` under `key`, refusing past the limit (nothing stored is
    /// dropped).
    ///
    /// # Errors
    /// [`PersistError::Full`], or the backend's.
    pub fn put(&self, key: &StoreKey, def: &Definition) -> Result<(), PersistError> {
        let bytes = def.encode();
        let needed = bytes.len() as u64;
        {
            let s = self.sizes();
            let used: u64 = s.values().sum::<u64>() - s.get(key).copied().unwrap_or(0);
            if used + needed > self.limit {
                return Err(PersistError::Full {
                    used,
                    limit: self.limit,
                    needed,
                });
            }
        }
        self.backend.put(&key.def_name(), &bytes)?;
        self.sizes().insert(key.clone(), needed);
        Ok(())
    }

    /// The definition under `key`, if stored.
    ///
    /// # Errors
    /// [`PersistError::Corrupt`], or the backend's.
    pub fn get(&self, key: &StoreKey) -> Result<Option<Definition>, PersistError> {
        if !key.well_formed() {
            return Ok(None);
        }
        match self.backend.get(&key.def_name())? {
            None => {
                self.sizes().remove(key);
                Ok(None)
            }
            Some(b) => {
                self.sizes().insert(key.clone(), b.len() as u64);
                Definition::decode(key.id(), &b).map(Some)
            }
        }
    }

    /// Whether `key` is still stored (another replica may have deleted it).
    ///
    /// # Errors
    /// The backend's.
    pub fn exists(&self, key: &StoreKey) -> Result<bool, PersistError> {
        if !key.well_formed() {
            return Ok(false);
        }
        let found = self.backend.exists(&key.def_name())?;
        if !found {
            self.sizes().remove(key);
        }
        Ok(found)
    }

    /// Removes `key`'s definition and its tracks' states; `false` when there
    /// was no definition.
    ///
    /// # Errors
    /// The backend's.
    pub fn delete(&self, key: &StoreKey) -> Result<bool, PersistError> {
        if !key.well_formed() {
            return Ok(false);
        }
        // the definition first: once it is gone, no replica resumes a track
        let found = self.backend.delete(&key.def_name())?;
        self.sizes().remove(key);
        for (track, _) in self.backend.list(&key.tracks_dir())? {
            if is_session_id(&track) {
                self.backend.delete(&key.track_name(&track))?;
            }
        }
        Ok(found)
    }

    /// Stores the state of track `track` of session `key` (small: see
    /// `service::routes::tracks`).
    ///
    /// # Errors
    /// The backend's.
    pub fn put_track(&self, key: &StoreKey, track: &str, bytes: &[u8]) -> Result<(), PersistError> {
        if !(key.well_formed() && is_session_id(track)) {
            return Ok(());
        }
        self.backend.put(&key.track_name(track), bytes)
    }

    /// The stored state of track `track` of session `key`.
    ///
    /// # Errors
    /// The backend's.
    pub fn get_track(&self, key: &StoreKey, track: &str) -> Result<Option<Vec<u8>>, PersistError> {
        if !(key.well_formed() && is_session_id(track)) {
            return Ok(None);
        }
        self.backend.get(&key.track_name(track))
    }

    /// Removes the stored state of a track; `false` when there was none.
    ///
    /// # Errors
    /// The backend's.
    pub fn delete_track(&self, key: &StoreKey, track: &str) -> Result<bool, PersistError> {
        if !(key.well_formed() && is_session_id(track)) {
            return Ok(false);
        }
        self.backend.delete(&key.track_name(track))
    }

    /// Keys of every stored definition (all tenants').
    pub fn keys(&self) -> Vec<StoreKey> {
        self.sizes().keys().cloned().collect()
    }

    /// Where the definitions live.
    pub fn describe(&self) -> String {
        self.backend.describe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn def(id: &str) -> Definition {
        Definition {
            id: id.into(),
            config: br#"{"sample":"face"}"#.to_vec(),
            mesh: Some((b"v 0 0 0\n".to_vec(), Some("model/obj".into()))),
            image: Some(vec![1, 2, 3]),
            summary: serde_json::json!({"id": id}),
        }
    }

    const ID: &str = "0123456789abcdef0123456789abcdef";

    #[test]
    fn definitions_round_trip_and_damage_is_detected() {
        let d = def(ID);
        let b = d.encode();
        assert_eq!(Definition::decode(ID, &b).unwrap(), d);
        for cut in [0, 5, MAGIC.len() + 3, b.len() - 1] {
            assert!(matches!(
                Definition::decode(ID, &b[..cut]),
                Err(PersistError::Corrupt { .. })
            ));
        }
        let mut flipped = b.clone();
        let last = flipped.len() - 2;
        flipped[last] ^= 1;
        assert!(matches!(
            Definition::decode(ID, &flipped),
            Err(PersistError::Corrupt { .. })
        ));
        assert!(Definition::decode("ffffffffffffffffffffffffffffffff", &b).is_err());
    }

    #[test]
    fn file_store_is_atomic_limited_and_cleans_up() {
        let dir = std::env::temp_dir().join(format!("visage-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!(".{ID}.x.tmp")), b"half").unwrap();
        std::fs::write(dir.join("notes.txt"), b"not ours").unwrap();
        let d = def(ID);
        let size = d.encode().len() as u64;
        let s = Definitions::open(&format!("file://{}", dir.display()), size + 10).unwrap();
        assert!(
            !dir.join(format!(".{ID}.x.tmp")).exists(),
            "temporary file removed"
        );
        let k = Tenant::public().key(ID);
        s.put(&k, &d).unwrap();
        assert_eq!(s.get(&k).unwrap().unwrap(), d);
        // rewriting the same id fits; a second one does not
        s.put(&k, &d).unwrap();
        let other = def("abcdef0123456789abcdef0123456789");
        let ko = Tenant::public().key(&other.id);
        assert!(matches!(s.put(&ko, &other), Err(PersistError::Full { .. })));
        // reopened: still there
        let s = Definitions::open(&format!("file://{}", dir.display()), 1 << 20).unwrap();
        assert_eq!(s.keys(), vec![k.clone()]);
        assert!(
            s.get(&Tenant::public().key("../etc/passwd"))
                .unwrap()
                .is_none()
        );
        assert!(s.delete(&k).unwrap());
        assert!(s.get(&k).unwrap().is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn track_states_live_beside_the_definition_and_go_with_it() {
        const TRACK: &str = "abcdef0123456789abcdef0123456789";
        let dir = std::env::temp_dir().join(format!("visage-store-tracks-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let stores = [
            Definitions::memory(1 << 20),
            Definitions::open(&format!("file://{}", dir.display()), 1 << 20).unwrap(),
        ];
        for s in &stores {
            for tenant in [Tenant::public(), Tenant::new("acme")] {
                let k = tenant.key(ID);
                s.put(&k, &def(ID)).unwrap();
                s.put_track(&k, TRACK, b"{}").unwrap();
                assert_eq!(s.get_track(&k, TRACK).unwrap().as_deref(), Some(&b"{}"[..]));
                // track states are not definitions
                assert_eq!(s.keys(), vec![k.clone()]);
                s.refresh().unwrap();
                assert_eq!(s.usage().0, 1);
                assert_eq!(s.usage_of(&tenant).0, 1);
                assert!(s.exists(&k).unwrap());
                // another tenant's space does not hold it
                let b = Tenant::new("globex").key(ID);
                assert!(!s.exists(&b).unwrap() && s.get(&b).unwrap().is_none());
                assert!(s.get_track(&b, TRACK).unwrap().is_none());
                assert!(!s.delete(&b).unwrap() && s.exists(&k).unwrap());
                // names that are not ids never reach the backend
                assert!(s.get_track(&k, "../../etc").unwrap().is_none());
                assert!(s.delete(&k).unwrap());
                assert!(!s.exists(&k).unwrap());
                assert!(
                    s.get_track(&k, TRACK).unwrap().is_none(),
                    "{}",
                    s.describe()
                );
                assert!(!s.delete_track(&k, TRACK).unwrap());
            }
        }
        assert!(!stores[0].shared() && stores[1].shared());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
