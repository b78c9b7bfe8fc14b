//! What a definition store is: byte objects by name, and its errors.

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
    #[error("VISAGE_STORE = '{0}': use file://<directory>, s3://<bucket>/<prefix> or memory:")]
    BadUrl(String),
    /// The object store (S3) failed or could not be configured.
    #[error("object store: {0}")]
    Remote(String),
}

/// Byte storage of objects by name.
///
/// Names are relative paths of lowercase hex digits, dots and `/`:
/// `<id>.def` for a session's definition and `tracks/<id>/<track>` for a
/// track's state, either under a tenant's folder `t/<hex>/` (see
/// `service::tenant`). Every replica pointed at the same store sees the same
/// objects; a put is atomic (a reader sees the old value, the new one, or
/// nothing, never a part).
pub trait DefinitionStore: Send + Sync + std::fmt::Debug {
    /// Stores `bytes` under `name`, atomically.
    ///
    /// # Errors
    /// The backend's.
    fn put(&self, name: &str, bytes: &[u8]) -> Result<(), PersistError>;
    /// The bytes under `name`, if any.
    ///
    /// # Errors
    /// The backend's.
    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, PersistError>;
    /// Whether `name` exists (cheaper than [`DefinitionStore::get`]: a
    /// `stat` or an HTTP `HEAD`).
    ///
    /// # Errors
    /// The backend's.
    fn exists(&self, name: &str) -> Result<bool, PersistError>;
    /// Removes `name`; `false` when absent.
    ///
    /// # Errors
    /// The backend's.
    fn delete(&self, name: &str) -> Result<bool, PersistError>;
    /// The objects directly under the folder `dir` (`""`: the top), as
    /// (name within `dir`, size in bytes).
    ///
    /// # Errors
    /// The backend's.
    fn list(&self, dir: &str) -> Result<Vec<(String, u64)>, PersistError>;
    /// The folders directly under the folder `dir`, by name (objects sit
    /// in them or deeper).
    ///
    /// # Errors
    /// The backend's.
    fn list_dirs(&self, dir: &str) -> Result<Vec<String>, PersistError>;
    /// Where the objects live, for logs.
    fn describe(&self) -> String;
    /// Whether other processes may write the same objects (a directory or
    /// a bucket), so that cached state must be checked against it.
    fn shared(&self) -> bool {
        true
    }
}
