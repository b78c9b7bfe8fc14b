//! Definitions in an S3-compatible bucket (`VISAGE_STORE=s3://bucket/prefix`),
//! through the `object_store` crate (Apache Arrow; MIT/Apache-2.0).
//!
//! Credentials, region and endpoint come from the standard AWS variables
//! (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_SESSION_TOKEN`,
//! `AWS_DEFAULT_REGION` or `AWS_REGION`, `AWS_ENDPOINT_URL` or
//! `AWS_ENDPOINT`, `AWS_ALLOW_HTTP=true` for a plain-HTTP server such as a
//! local test server), read by `AmazonS3Builder::from_env`, plus the web
//! identity and container credential variables of EKS and ECS. TLS is
//! rustls with ring.
//!
//! An S3 `PUT` is atomic (a reader sees the old object or the new one), so
//! writes need no temporary object. The store's calls are synchronous, as
//! [`DefinitionStore`] is: the service makes them from the blocking pool.
//! They run on a small runtime of the store's own, so they work from any
//! thread, async or not.

use super::{DefinitionStore, PersistError};
use object_store::aws::AmazonS3Builder;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt as _, PutPayload};
use std::sync::Arc;

/// A bucket and a prefix holding definitions.
pub struct S3Store {
    store: Arc<dyn ObjectStore>,
    bucket: String,
    prefix: String,
    runtime: Option<tokio::runtime::Runtime>,
}

impl std::fmt::Debug for S3Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "S3Store(s3://{}/{})", self.bucket, self.prefix)
    }
}

impl Drop for S3Store {
    fn drop(&mut self) {
        // dropping a runtime blocks, which is refused on an async thread
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

fn remote(e: impl std::fmt::Display) -> PersistError {
    PersistError::Remote(e.to_string())
}

impl S3Store {
    /// Opens `s3://bucket/prefix` with the AWS variables of the process.
    ///
    /// # Errors
    /// [`PersistError::BadUrl`] for a URL without a bucket;
    /// [`PersistError::Remote`] when the client cannot be configured.
    pub fn open(url: &str) -> Result<S3Store, PersistError> {
        Self::open_with(url, &[])
    }

    /// Opens `s3://bucket/prefix` with the AWS variables of the process,
    /// overridden by `options`: `object_store`'s S3 configuration keys
    /// (`aws_endpoint`, `aws_allow_http`, `aws_access_key_id`, ...).
    ///
    /// # Errors
    /// As [`S3Store::open`], and for an unknown key.
    pub fn open_with(url: &str, options: &[(&str, &str)]) -> Result<S3Store, PersistError> {
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| PersistError::BadUrl(url.to_string()))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(PersistError::BadUrl(url.to_string()));
        }
        // reqwest is built without a default crypto provider: ring is ours
        // (aws-lc would add post-quantum key exchange, under OpenSSL terms)
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        let mut builder = AmazonS3Builder::from_env().with_bucket_name(bucket);
        // the AWS SDKs' variable; object_store reads AWS_ENDPOINT
        if std::env::var_os("AWS_ENDPOINT").is_none()
            && let Ok(endpoint) = std::env::var("AWS_ENDPOINT_URL")
        {
            builder = builder.with_endpoint(endpoint);
        }
        if std::env::var_os("AWS_DEFAULT_REGION").is_none()
            && let Ok(region) = std::env::var("AWS_REGION")
        {
            builder = builder.with_region(region);
        }
        for (key, value) in options {
            let key = key
                .parse::<object_store::aws::AmazonS3ConfigKey>()
                .map_err(remote)?;
            builder = builder.with_config(key, *value);
        }
        let store = builder.build().map_err(remote)?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("visage-s3")
            .enable_all()
            .build()
            .map_err(PersistError::Io)?;
        Ok(S3Store {
            store: Arc::new(store),
            bucket: bucket.to_string(),
            prefix: prefix.trim_matches('/').to_string(),
            runtime: Some(runtime),
        })
    }

    fn path(&self, name: &str) -> ObjectPath {
        if self.prefix.is_empty() {
            ObjectPath::from(name)
        } else {
            ObjectPath::from(format!("{}/{name}", self.prefix))
        }
    }

    /// Runs `f` on the store's runtime and waits for it.
    fn run<T: Send + 'static>(
        &self,
        f: impl std::future::Future<Output = Result<T, PersistError>> + Send + 'static,
    ) -> Result<T, PersistError> {
        let rt = self
            .runtime
            .as_ref()
            .ok_or_else(|| remote("the store is shut down"))?;
        let (tx, rx) = std::sync::mpsc::channel();
        rt.spawn(async move {
            let _ = tx.send(f.await);
        });
        rx.recv()
            .map_err(|_| remote("the object store's task stopped"))?
    }
}

impl DefinitionStore for S3Store {
    fn put(&self, name: &str, bytes: &[u8]) -> Result<(), PersistError> {
        let (store, path) = (self.store.clone(), self.path(name));
        let payload = PutPayload::from(bytes.to_vec());
        self.run(async move {
            store.put(&path, payload).await.map_err(remote)?;
            Ok(())
        })
    }

    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, PersistError> {
        let (store, path) = (self.store.clone(), self.path(name));
        self.run(async move {
            match store.get(&path).await {
                Ok(r) => Ok(Some(r.bytes().await.map_err(remote)?.to_vec())),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(remote(e)),
            }
        })
    }

    fn exists(&self, name: &str) -> Result<bool, PersistError> {
        let (store, path) = (self.store.clone(), self.path(name));
        self.run(async move {
            match store.head(&path).await {
                Ok(_) => Ok(true),
                Err(object_store::Error::NotFound { .. }) => Ok(false),
                Err(e) => Err(remote(e)),
            }
        })
    }

    fn delete(&self, name: &str) -> Result<bool, PersistError> {
        // S3's DELETE succeeds on a missing key: ask first, for the 404
        let found = self.exists(name)?;
        let (store, path) = (self.store.clone(), self.path(name));
        self.run(async move {
            match store.delete(&path).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(remote(e)),
            }
        })?;
        Ok(found)
    }

    fn list(&self, dir: &str) -> Result<Vec<(String, u64)>, PersistError> {
        let store = self.store.clone();
        let prefix = if dir.is_empty() {
            (!self.prefix.is_empty()).then(|| ObjectPath::from(self.prefix.as_str()))
        } else {
            Some(self.path(dir))
        };
        self.run(async move {
            let listed = store
                .list_with_delimiter(prefix.as_ref())
                .await
                .map_err(remote)?;
            Ok(listed
                .objects
                .into_iter()
                .filter_map(|o| Some((o.location.filename()?.to_string(), o.size)))
                .collect())
        })
    }

    fn list_dirs(&self, dir: &str) -> Result<Vec<String>, PersistError> {
        let (store, prefix) = (self.store.clone(), self.path(dir));
        self.run(async move {
            let listed = store
                .list_with_delimiter(Some(&prefix))
                .await
                .map_err(remote)?;
            Ok(listed
                .common_prefixes
                .into_iter()
                .filter_map(|p| Some(p.filename()?.to_string()))
                .collect())
        })
    }

    fn describe(&self) -> String {
        format!("s3://{}/{}", self.bucket, self.prefix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_name_a_bucket_and_a_prefix() {
        assert!(matches!(
            S3Store::open("s3://"),
            Err(PersistError::BadUrl(_))
        ));
        assert!(matches!(
            S3Store::open("s3:///x"),
            Err(PersistError::BadUrl(_))
        ));
        let s = S3Store::open("s3://bucket/a/b/").unwrap();
        assert_eq!(s.describe(), "s3://bucket/a/b");
        assert_eq!(s.path("x.def").as_ref(), "a/b/x.def");
        let s = S3Store::open("s3://bucket").unwrap();
        assert_eq!(s.path("tracks/i/t").as_ref(), "tracks/i/t");
    }
}
