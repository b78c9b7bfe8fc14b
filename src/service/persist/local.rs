//! Stores on this machine: process memory and a directory.

use super::{DefinitionStore, PersistError};
use std::collections::HashMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Objects in process memory (`memory:`): eviction still drops only the
/// factor, but nothing survives a restart.
#[derive(Debug, Default)]
pub struct MemoryStore(Mutex<HashMap<String, Vec<u8>>>);

impl MemoryStore {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Vec<u8>>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl DefinitionStore for MemoryStore {
    fn put(&self, name: &str, bytes: &[u8]) -> Result<(), PersistError> {
        self.lock().insert(name.to_string(), bytes.to_vec());
        Ok(())
    }
    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, PersistError> {
        Ok(self.lock().get(name).cloned())
    }
    fn exists(&self, name: &str) -> Result<bool, PersistError> {
        Ok(self.lock().contains_key(name))
    }
    fn delete(&self, name: &str) -> Result<bool, PersistError> {
        Ok(self.lock().remove(name).is_some())
    }
    fn list(&self, dir: &str) -> Result<Vec<(String, u64)>, PersistError> {
        let prefix = if dir.is_empty() {
            String::new()
        } else {
            format!("{dir}/")
        };
        Ok(self
            .lock()
            .iter()
            .filter_map(|(k, v)| {
                let rest = k.strip_prefix(&prefix)?;
                (!rest.contains('/')).then(|| (rest.to_string(), v.len() as u64))
            })
            .collect())
    }
    fn list_dirs(&self, dir: &str) -> Result<Vec<String>, PersistError> {
        let prefix = format!("{dir}/");
        let mut dirs: Vec<String> = self
            .lock()
            .keys()
            .filter_map(|k| {
                let (first, _) = k.strip_prefix(&prefix)?.split_once('/')?;
                Some(first.to_string())
            })
            .collect();
        dirs.sort();
        dirs.dedup();
        Ok(dirs)
    }
    fn describe(&self) -> String {
        "memory: (definitions do not survive a restart)".into()
    }
    fn shared(&self) -> bool {
        false
    }
}

/// Objects as files under one directory (`file://<dir>`): `<id>.def`,
/// `tracks/<id>/<track>`. Several replicas may share the directory (a
/// shared volume): writes are atomic renames, so they see whole objects.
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

    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// The entries of folder `dir` that are not hidden (temporary files
    /// start with a dot), with their metadata; none when it does not exist.
    fn entries(
        &self,
        dir: &str,
    ) -> Result<impl Iterator<Item = (String, std::fs::Metadata)>, PersistError> {
        let read = match std::fs::read_dir(self.path(dir)) {
            Ok(d) => Some(d),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(e.into()),
        };
        Ok(read.into_iter().flatten().flatten().filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let meta = e.metadata().ok()?;
            (!name.starts_with('.')).then_some((name, meta))
        }))
    }
}

impl DefinitionStore for FileStore {
    fn put(&self, name: &str, bytes: &[u8]) -> Result<(), PersistError> {
        let target = self.path(name);
        let parent = target.parent().unwrap_or(&self.dir).to_path_buf();
        let base = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = parent.join(format!(".{base}.{}.tmp", crate::service::ids::new_id()));
        let result = (|| -> std::io::Result<()> {
            std::fs::create_dir_all(&parent)?;
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(bytes)?;
            f.sync_all()?;
            drop(f);
            std::fs::rename(&tmp, &target)?;
            // the rename itself must reach the disk
            std::fs::File::open(&parent)?.sync_all()
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        Ok(result?)
    }
    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, PersistError> {
        match std::fs::read(self.path(name)) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e.into()),
        }
    }
    fn exists(&self, name: &str) -> Result<bool, PersistError> {
        match std::fs::metadata(self.path(name)) {
            Ok(_) => Ok(true),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
            Err(e) => Err(e.into()),
        }
    }
    fn delete(&self, name: &str) -> Result<bool, PersistError> {
        match std::fs::remove_file(self.path(name)) {
            Ok(()) => Ok(true),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
            Err(e) => Err(e.into()),
        }
    }
    fn list(&self, dir: &str) -> Result<Vec<(String, u64)>, PersistError> {
        Ok(self
            .entries(dir)?
            .filter_map(|(name, meta)| meta.is_file().then_some((name, meta.len())))
            .collect())
    }
    fn list_dirs(&self, dir: &str) -> Result<Vec<String>, PersistError> {
        Ok(self
            .entries(dir)?
            .filter_map(|(name, meta)| meta.is_dir().then_some(name))
            .collect())
    }
    fn describe(&self) -> String {
        format!("file://{}", self.dir.display())
    }
}
