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
//! directory, the default: `file://./visage-data`) and [`MemoryStore`]
//! (`memory:`, nothing outlives the process). An object-store backend is one
//! more implementation. [`Definitions`] adds the byte limit and the codec.
//!
//! File format (`<id>.def`): the line `visage-definition 1\n`, a JSON
//! header line (id, part lengths, mesh content type, CRC-32 of the parts,
//! the summary at create time), then the parts: config, mesh, image.
//! Writes are atomic: a temporary file in the same directory, fsync,
//! rename, fsync of the directory. A process killed mid-write leaves only
//! a temporary file, removed at the next start; it is never served.

use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use thiserror::Error;

/// Why the store could not do what was asked.
#[derive(Debug, Error)]
pub enum PersistError {
    /// The store's byte limit would be exceeded.
    #[error(
        "the session store holds {used} of its {limit} bytes; this definition needs {needed} more"
    )]
    Full {
        /// Bytes held now.
        used: u64,
        /// The configured limit.
        limit: u64,
        /// Bytes of the new definition.
        needed: u64,
    },
    /// The backend failed (disk full, permissions, ...).
    #[error("session store: {0}")]
    Io(#[from] std::io::Error),
    /// A stored definition does not decode (truncated, altered, or from
    /// another version).
    #[error("stored definition of session '{id}' is unreadable: {why}")]
    Corrupt {
        /// The session id.
        id: String,
        /// What was wrong.
        why: String,
    },
    /// The store URL is not one we know.
    #[error("VISAGE_STORE = '{0}': use file://<directory> or memory:")]
    BadUrl(String),
}

/// Byte storage of definitions by session id (32 hex digits).
pub trait DefinitionStore: Send + Sync + std::fmt::Debug {
    /// Stores `bytes` under `id`, atomically: a reader sees the old value,
    /// the new one, or nothing, never a part.
    ///
    /// # Errors
    /// The backend's.
    fn put(&self, id: &str, bytes: &[u8]) -> Result<(), PersistError>;
    /// The bytes under `id`, if any.
    ///
    /// # Errors
    /// The backend's.
    fn get(&self, id: &str) -> Result<Option<Vec<u8>>, PersistError>;
    /// Removes `id`; `false` when absent.
    ///
    /// # Errors
    /// The backend's.
    fn delete(&self, id: &str) -> Result<bool, PersistError>;
    /// Every stored id with its size in bytes.
    ///
    /// # Errors
    /// The backend's.
    fn list(&self) -> Result<Vec<(String, u64)>, PersistError>;
    /// Where the definitions live, for logs.
    fn describe(&self) -> String;
}

/// Definitions in process memory (`memory:`): eviction still drops only
/// the factor, but nothing survives a restart.
#[derive(Debug, Default)]
pub struct MemoryStore(Mutex<HashMap<String, Vec<u8>>>);

impl MemoryStore {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Vec<u8>>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl DefinitionStore for MemoryStore {
    fn put(&self, id: &str, bytes: &[u8]) -> Result<(), PersistError> {
        self.lock().insert(id.to_string(), bytes.to_vec());
        Ok(())
    }
    fn get(&self, id: &str) -> Result<Option<Vec<u8>>, PersistError> {
        Ok(self.lock().get(id).cloned())
    }
    fn delete(&self, id: &str) -> Result<bool, PersistError> {
        Ok(self.lock().remove(id).is_some())
    }
    fn list(&self) -> Result<Vec<(String, u64)>, PersistError> {
        Ok(self
            .lock()
            .iter()
            .map(|(k, v)| (k.clone(), v.len() as u64))
            .collect())
    }
    fn describe(&self) -> String {
        "memory: (definitions do not survive a restart)".into()
    }
}

/// Definitions as files `<id>.def` in one directory.
#[derive(Debug)]
pub struct FileStore {
    dir: PathBuf,
}

impl FileStore {
    /// Opens (creating) `dir` and removes temporary files left by a
    /// process killed mid-write.
    ///
    /// # Errors
    /// When the directory cannot be created or read.
    pub fn open(dir: &Path) -> Result<FileStore, PersistError> {
        std::fs::create_dir_all(dir)?;
        for e in std::fs::read_dir(dir)?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.ends_with(".tmp") {
                let _ = std::fs::remove_file(e.path());
            }
        }
        Ok(FileStore {
            dir: dir.to_path_buf(),
        })
    }

    fn path(&self, id: &str) -> PathBuf {
        self.dir.join(format!("{id}.def"))
    }
}

impl DefinitionStore for FileStore {
    fn put(&self, id: &str, bytes: &[u8]) -> Result<(), PersistError> {
        let tmp = self
            .dir
            .join(format!(".{id}.{}.tmp", super::handlers::new_id()));
        let result = (|| -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(bytes)?;
            f.sync_all()?;
            drop(f);
            std::fs::rename(&tmp, self.path(id))?;
            // the rename itself must reach the disk
            std::fs::File::open(&self.dir)?.sync_all()
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        Ok(result?)
    }
    fn get(&self, id: &str) -> Result<Option<Vec<u8>>, PersistError> {
        match std::fs::read(self.path(id)) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e.into()),
        }
    }
    fn delete(&self, id: &str) -> Result<bool, PersistError> {
        match std::fs::remove_file(self.path(id)) {
            Ok(()) => Ok(true),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
            Err(e) => Err(e.into()),
        }
    }
    fn list(&self) -> Result<Vec<(String, u64)>, PersistError> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(&self.dir)?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(id) = name.strip_suffix(".def")
                && is_session_id(id)
            {
                out.push((id.to_string(), e.metadata().map(|m| m.len()).unwrap_or(0)));
            }
        }
        Ok(out)
    }
    fn describe(&self) -> String {
        format!("file://{}", self.dir.display())
    }
}

/// Whether `id` has the form of a session id (32 lowercase hex digits), so
/// it is safe as a file or object name.
pub fn is_session_id(id: &str) -> bool {
    id.len() == 32 && id.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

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
    sizes: Mutex<HashMap<String, u64>>,
}

impl Definitions {
    /// Opens the store named by `url` (`file://<dir>` or `memory:`) with a
    /// limit of `limit` bytes, and indexes what it holds.
    ///
    /// # Errors
    /// A bad URL, or a directory that cannot be opened.
    pub fn open(url: &str, limit: u64) -> Result<Definitions, PersistError> {
        let backend: Box<dyn DefinitionStore> = if url == "memory:" || url == "memory" {
            Box::new(MemoryStore::default())
        } else if let Some(dir) = url.strip_prefix("file://") {
            Box::new(FileStore::open(Path::new(dir))?)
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
        let sizes = backend.list()?.into_iter().collect();
        Ok(Definitions {
            backend,
            limit,
            sizes: Mutex::new(sizes),
        })
    }

    fn sizes(&self) -> std::sync::MutexGuard<'_, HashMap<String, u64>> {
        self.sizes.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// (definitions, bytes) held.
    pub fn usage(&self) -> (usize, u64) {
        let s = self.sizes();
        (s.len(), s.values().sum())
    }

    /// Stores `def`, refusing past the limit (nothing stored is dropped).
    ///
    /// # Errors
    /// [`PersistError::Full`], or the backend's.
    pub fn put(&self, def: &Definition) -> Result<(), PersistError> {
        let bytes = def.encode();
        let needed = bytes.len() as u64;
        {
            let s = self.sizes();
            let used: u64 = s.values().sum::<u64>() - s.get(&def.id).copied().unwrap_or(0);
            if used + needed > self.limit {
                return Err(PersistError::Full {
                    used,
                    limit: self.limit,
                    needed,
                });
            }
        }
        self.backend.put(&def.id, &bytes)?;
        self.sizes().insert(def.id.clone(), needed);
        Ok(())
    }

    /// The definition of `id`, if stored.
    ///
    /// # Errors
    /// [`PersistError::Corrupt`], or the backend's.
    pub fn get(&self, id: &str) -> Result<Option<Definition>, PersistError> {
        if !is_session_id(id) {
            return Ok(None);
        }
        match self.backend.get(id)? {
            None => Ok(None),
            Some(b) => Definition::decode(id, &b).map(Some),
        }
    }

    /// Removes `id`'s definition; `false` when there was none.
    ///
    /// # Errors
    /// The backend's.
    pub fn delete(&self, id: &str) -> Result<bool, PersistError> {
        if !is_session_id(id) {
            return Ok(false);
        }
        let found = self.backend.delete(id)?;
        self.sizes().remove(id);
        Ok(found)
    }

    /// Ids of every stored definition.
    pub fn ids(&self) -> Vec<String> {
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
        s.put(&d).unwrap();
        assert_eq!(s.get(ID).unwrap().unwrap(), d);
        // rewriting the same id fits; a second one does not
        s.put(&d).unwrap();
        let other = def("abcdef0123456789abcdef0123456789");
        assert!(matches!(s.put(&other), Err(PersistError::Full { .. })));
        // reopened: still there
        let s = Definitions::open(&format!("file://{}", dir.display()), 1 << 20).unwrap();
        assert_eq!(s.ids(), vec![ID.to_string()]);
        assert!(s.get("../etc/passwd").unwrap().is_none());
        assert!(s.delete(ID).unwrap());
        assert!(s.get(ID).unwrap().is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
