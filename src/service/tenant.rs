//! Tenants, and where their sessions live.
//!
//! Every session, track and stored definition belongs to the tenant that
//! created it, and ownership is a *namespace*, not a check: a tenant's
//! sessions are held in memory and in the store under its own key space
//! ([`StoreKey`]). Another tenant's id is therefore looked up in the caller's
//! space and found absent, by the very same code and the same store request
//! as an id nobody holds, so the two cannot be told apart by status, body,
//! header or timing.
//!
//! Store layout: the tenant [`Tenant::public`] (the open service, with no
//! keys configured) keeps the layout from before tenants existed,
//! `<id>.def` and `tracks/<id>/<track>`, so nothing stored earlier is lost;
//! a deployment that turns keys on gives these sessions to the tenant named
//! `public`. Every other tenant's objects are under `t/<dir>/`, where `<dir>`
//! is the first 128 bits of the SHA-256 of the tenant's name in hex: a fixed,
//! safe object name whatever the name holds, stable across restarts and
//! replicas.

/// A tenant: the owner of sessions (a name from the keys file).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Tenant {
    name: String,
    /// `t/<32 hex>` for named tenants; `None` for [`Tenant::public`].
    dir: Option<String>,
}

/// The name of the tenant of an open service (no keys configured).
pub const PUBLIC: &str = "public";

impl Tenant {
    /// The tenant called `name`.
    pub fn new(name: &str) -> Tenant {
        if name == PUBLIC {
            return Tenant::public();
        }
        let digest = ring::digest::digest(&ring::digest::SHA256, name.as_bytes());
        let hex: String = digest.as_ref()[..16]
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        Tenant {
            name: name.to_string(),
            dir: Some(format!("t/{hex}")),
        }
    }

    /// The tenant of an open service, which owns what was stored before
    /// tenants existed.
    pub fn public() -> Tenant {
        Tenant {
            name: PUBLIC.to_string(),
            dir: None,
        }
    }

    /// The tenant's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The key of session `id` in this tenant's space.
    pub fn key(&self, id: &str) -> StoreKey {
        StoreKey {
            dir: self.dir.clone(),
            id: id.to_string(),
        }
    }
}

/// A session's place: its tenant's space and its id. Two tenants' keys of
/// one id are different keys.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct StoreKey {
    dir: Option<String>,
    id: String,
}

impl StoreKey {
    /// The session id (32 lowercase hex digits when well formed).
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Whether the id has the form of a session id, so that the key is a
    /// safe object name.
    pub fn well_formed(&self) -> bool {
        crate::service::ids::is_session_id(&self.id)
    }

    /// The key as one string, for in-memory maps: `<id>` or `t/<hex>/<id>`.
    pub fn scoped(&self) -> String {
        match &self.dir {
            None => self.id.clone(),
            Some(d) => format!("{d}/{}", self.id),
        }
    }

    /// The object name of the session's definition.
    pub(crate) fn def_name(&self) -> String {
        format!("{}.def", self.scoped())
    }

    /// The folder of the session's track states.
    pub(crate) fn tracks_dir(&self) -> String {
        match &self.dir {
            None => format!("tracks/{}", self.id),
            Some(d) => format!("{d}/tracks/{}", self.id),
        }
    }

    /// The object name of track `track`'s state.
    pub(crate) fn track_name(&self, track: &str) -> String {
        format!("{}/{track}", self.tracks_dir())
    }

    /// The key of a stored object name under a tenant folder, as listed:
    /// `dir` (`""` or `t/<hex>`) and the object's file name `<id>.def`.
    pub(crate) fn from_listing(dir: &str, file: &str) -> Option<StoreKey> {
        let id = file.strip_suffix(".def")?;
        let key = StoreKey {
            dir: (!dir.is_empty()).then(|| dir.to_string()),
            id: id.to_string(),
        };
        key.well_formed().then_some(key)
    }

    /// Whether this key is in `tenant`'s space.
    pub fn belongs_to(&self, tenant: &Tenant) -> bool {
        self.dir == tenant.dir
    }
}

/// Whether `s` is a tenant folder name as written by [`Tenant::new`]
/// (32 lowercase hex digits), so a listing never strays elsewhere.
pub(crate) fn is_tenant_dir(s: &str) -> bool {
    crate::service::ids::is_session_id(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    const ID: &str = "0123456789abcdef0123456789abcdef";

    #[test]
    fn tenants_have_separate_spaces_and_public_keeps_the_old_layout() {
        let p = Tenant::public();
        assert_eq!(p.key(ID).def_name(), format!("{ID}.def"));
        assert_eq!(p.key(ID).track_name("ab"), format!("tracks/{ID}/ab"));
        let a = Tenant::new("acme");
        let b = Tenant::new("globex");
        assert_ne!(a.key(ID), b.key(ID));
        assert_ne!(a.key(ID).scoped(), p.key(ID).scoped());
        let name = a.key(ID).def_name();
        assert!(name.starts_with("t/") && name.ends_with(&format!("/{ID}.def")));
        let dir = name.split('/').nth(1).unwrap();
        assert!(is_tenant_dir(dir));
        assert_eq!(Tenant::new("acme"), a, "stable");
        assert_eq!(Tenant::new(PUBLIC), p);
        let listed = StoreKey::from_listing(&format!("t/{dir}"), &format!("{ID}.def")).unwrap();
        assert!(listed.belongs_to(&a) && !listed.belongs_to(&b));
        assert!(StoreKey::from_listing("", "notes.txt").is_none());
        assert!(!a.key("../x").well_formed());
    }
}
