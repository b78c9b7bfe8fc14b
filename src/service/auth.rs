//! API keys, roles and per-tenant quotas.
//!
//! Keys come from a file (`VISAGE_API_KEYS_FILE`, `--api-keys-file`), one key
//! a line:
//!
//! ```text
//! # TENANT ROLE SHA256HEX [quota=value ...]
//! acme   user  9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08 sessions=100 fps=60
//! ops    admin 60303ae22b998861bce3b28f33eec1be758a213c86c93c076dbe9f558c11c752
//! ```
//!
//! The file holds the SHA-256 of each key as sent (hex), never the key. A
//! fast hash is enough because keys are random 256-bit strings (`visage key`
//! makes them): there is no dictionary to try, and 2^256 preimages are out
//! of reach, so the slow, salted hashes that protect human passwords would
//! only cost every request time. A request's key is hashed and compared with
//! every stored hash in constant time ([`subtle`]), without stopping at the
//! first match.
//!
//! A tenant may have several keys (rotation: add the new key, move clients,
//! delete the old line). The file is read again on SIGHUP and every
//! `VISAGE_API_KEYS_RELOAD_SECS`; a file that no longer parses is logged and
//! the keys in force stay.
//!
//! Quotas (`sessions`, `stored_bytes`, `fps`, `burst`) belong to the tenant:
//! they may stand on any of its lines, and two lines that give one quota
//! different values are an error.

use crate::service::error::ApiError;
use crate::service::tenant::Tenant;
use axum::http::{HeaderMap, StatusCode, header};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;
use subtle::ConstantTimeEq;

/// What a key may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Its own tenant's sessions.
    User,
    /// A user who may also list every tenant's sessions and read `/metrics`.
    Admin,
}

/// A tenant's limits; `None` is unlimited.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Quotas {
    /// Sessions stored at once.
    pub sessions: Option<u64>,
    /// Bytes of stored definitions (meshes, images, configs).
    pub stored_bytes: Option<u64>,
    /// Frames a second, on average (a token bucket).
    pub fps: Option<f64>,
    /// Frames that may arrive at once above the rate (the bucket's size;
    /// default: one second's worth, at least 1).
    pub burst: Option<f64>,
}

/// The caller of a request: its tenant, role and quotas.
#[derive(Debug, Clone)]
pub struct Caller {
    /// Whose sessions it sees.
    pub tenant: Tenant,
    /// What it may do.
    pub role: Role,
    /// Its tenant's limits.
    pub quotas: Quotas,
}

impl Caller {
    /// The caller of an open service (no keys configured): the public
    /// tenant, admin, unlimited.
    pub fn open() -> Caller {
        Caller {
            tenant: Tenant::public(),
            role: Role::Admin,
            quotas: Quotas::default(),
        }
    }
}

#[derive(Debug, Clone)]
struct Key {
    tenant: String,
    role: Role,
    hash: [u8; 32],
}

/// The parsed keys file.
#[derive(Debug, Clone, Default)]
pub struct KeyRing {
    keys: Vec<Key>,
    quotas: HashMap<String, Quotas>,
}

/// A keys file that does not parse: the line and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{path}: line {line}: {why}")]
pub struct KeyFileError {
    /// The file.
    pub path: String,
    /// 1-based line number (0: the file as a whole).
    pub line: usize,
    /// What is wrong.
    pub why: String,
}

fn parse_hex32(s: &str) -> Option<[u8; 32]> {
    if s.len() != 64 {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, b) in out.iter_mut().enumerate() {
        *b = u8::from_str_radix(s.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(out)
}

fn parse_count(s: &str) -> Option<u64> {
    let (digits, scale) = match s.as_bytes().last()? {
        b'k' | b'K' => (&s[..s.len() - 1], 1u64 << 10),
        b'm' | b'M' => (&s[..s.len() - 1], 1 << 20),
        b'g' | b'G' => (&s[..s.len() - 1], 1 << 30),
        _ => (s, 1),
    };
    digits.parse::<u64>().ok()?.checked_mul(scale)
}

fn valid_tenant(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
}

/// Sets quota `name` of `q` from `value`.
fn set_quota(q: &mut Quotas, name: &str, value: &str) -> Result<(), String> {
    let rate = |v: &str| {
        v.parse::<f64>()
            .ok()
            .filter(|r| r.is_finite() && *r > 0.0)
            .ok_or_else(|| format!("quota {name}={v}: give a positive number"))
    };
    let count = |v: &str| {
        parse_count(v).ok_or_else(|| {
            format!("quota {name}={v}: give a whole number (bytes may end in k, M or G)")
        })
    };
    match name {
        "sessions" => q.sessions = Some(count(value)?),
        "stored_bytes" | "bytes" => q.stored_bytes = Some(count(value)?),
        "fps" => q.fps = Some(rate(value)?),
        "burst" => q.burst = Some(rate(value)?),
        other => {
            return Err(format!(
                "unknown quota '{other}'; known: sessions, stored_bytes, fps, burst"
            ));
        }
    }
    Ok(())
}

/// Merges `line`'s quotas into the tenant's, refusing a conflict.
fn merge_quotas(into: &mut Quotas, from: &Quotas) -> Result<(), String> {
    fn one<T: PartialEq + Copy + std::fmt::Debug>(
        a: &mut Option<T>,
        b: Option<T>,
        name: &str,
    ) -> Result<(), String> {
        match (*a, b) {
            (Some(x), Some(y)) if x != y => Err(format!(
                "quota {name} is {x:?} on an earlier line of this tenant and {y:?} here; give it once"
            )),
            (_, Some(y)) => {
                *a = Some(y);
                Ok(())
            }
            _ => Ok(()),
        }
    }
    one(&mut into.sessions, from.sessions, "sessions")?;
    one(&mut into.stored_bytes, from.stored_bytes, "stored_bytes")?;
    one(&mut into.fps, from.fps, "fps")?;
    one(&mut into.burst, from.burst, "burst")
}

impl KeyRing {
    /// Parses a keys file's text (`path` names it in errors).
    ///
    /// # Errors
    /// The first line that is not `TENANT ROLE SHA256HEX [quota=value ...]`.
    pub fn parse(path: &str, text: &str) -> Result<KeyRing, KeyFileError> {
        let mut ring = KeyRing::default();
        for (n, raw) in text.lines().enumerate() {
            let fail = |why: String| KeyFileError {
                path: path.to_string(),
                line: n + 1,
                why,
            };
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let mut words = line.split_whitespace();
            let (Some(tenant), Some(role), Some(hash)) = (words.next(), words.next(), words.next())
            else {
                return Err(fail(
                    "expected TENANT ROLE SHA256HEX [quota=value ...]".into(),
                ));
            };
            if !valid_tenant(tenant) {
                return Err(fail(format!(
                    "tenant '{tenant}': use 1 to 64 letters, digits, '-', '_' or '.'"
                )));
            }
            let role = match role {
                "user" => Role::User,
                "admin" => Role::Admin,
                other => return Err(fail(format!("role '{other}': use user or admin"))),
            };
            let hash = parse_hex32(hash).ok_or_else(|| {
                fail("the third word must be the key's SHA-256 as 64 hex digits (`visage key` prints the line)".into())
            })?;
            let mut q = Quotas::default();
            for w in words {
                let (name, value) = w
                    .split_once('=')
                    .ok_or_else(|| fail(format!("'{w}': quotas are name=value")))?;
                set_quota(&mut q, name, value).map_err(&fail)?;
            }
            merge_quotas(ring.quotas.entry(tenant.to_string()).or_default(), &q).map_err(&fail)?;
            if ring.keys.iter().any(|k| k.hash == hash) {
                return Err(fail("this key's hash is on an earlier line too".into()));
            }
            ring.keys.push(Key {
                tenant: tenant.to_string(),
                role,
                hash,
            });
        }
        Ok(ring)
    }

    /// Number of keys.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether there is no key (every request is then refused).
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The caller whose key is `token`, comparing its hash with every
    /// stored one in constant time.
    fn find(&self, token: &str) -> Option<Caller> {
        let digest = ring::digest::digest(&ring::digest::SHA256, token.as_bytes());
        let mut found: Option<&Key> = None;
        for k in &self.keys {
            if bool::from(k.hash.ct_eq(digest.as_ref())) {
                found = Some(k);
            }
        }
        found.map(|k| Caller {
            tenant: Tenant::new(&k.tenant),
            role: k.role,
            quotas: self.quotas.get(&k.tenant).copied().unwrap_or_default(),
        })
    }
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// Authentication and quotas in force.
#[derive(Debug)]
pub struct Auth {
    file: Option<PathBuf>,
    ring: RwLock<Arc<KeyRing>>,
    buckets: Mutex<HashMap<String, Bucket>>,
}

/// The `WWW-Authenticate` challenge of a request without a key.
const CHALLENGE: &str = "Bearer realm=\"visage\"";
/// The challenge of a request whose key is not known (RFC 6750 §3).
const CHALLENGE_INVALID: &str = "Bearer realm=\"visage\", error=\"invalid_token\"";

impl Auth {
    /// No keys: every request is the open caller.
    pub fn open() -> Auth {
        Auth {
            file: None,
            ring: RwLock::new(Arc::new(KeyRing::default())),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Keys from `path`, none in force yet: every key is refused until a
    /// [`Auth::reload`] succeeds (a keys file that cannot be read fails
    /// closed, never open).
    pub fn closed(path: &Path) -> Auth {
        Auth {
            file: Some(path.to_path_buf()),
            ring: RwLock::new(Arc::new(KeyRing::default())),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Keys from `path`, read now.
    ///
    /// # Errors
    /// When the file cannot be read or does not parse.
    pub fn from_file(path: &Path) -> Result<Auth, KeyFileError> {
        let ring = read_ring(path)?;
        Ok(Auth {
            file: Some(path.to_path_buf()),
            ring: RwLock::new(Arc::new(ring)),
            buckets: Mutex::new(HashMap::new()),
        })
    }

    /// Whether requests need a key.
    pub fn enabled(&self) -> bool {
        self.file.is_some()
    }

    /// The keys file, when there is one.
    pub fn file(&self) -> Option<&Path> {
        self.file.as_deref()
    }

    /// Reads the keys file again; on an error the keys in force stay.
    /// Returns the number of keys now.
    ///
    /// # Errors
    /// When the file cannot be read or does not parse.
    pub fn reload(&self) -> Result<usize, KeyFileError> {
        let Some(path) = &self.file else {
            return Ok(0);
        };
        let ring = read_ring(path)?;
        let n = ring.len();
        *self.ring.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(ring);
        Ok(n)
    }

    fn ring(&self) -> Arc<KeyRing> {
        self.ring.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The caller of a request with `headers`.
    ///
    /// # Errors
    /// 401 with a `WWW-Authenticate` challenge when keys are configured and
    /// the request has none, or one that is not known.
    pub fn authenticate(&self, headers: &HeaderMap) -> Result<Caller, ApiError> {
        self.authenticate_or_token(headers, None)
    }

    /// As [`Auth::authenticate`], taking `token` (a WebSocket's
    /// `access_token` query parameter, RFC 6750 §2.3: browsers cannot set a
    /// WebSocket's headers) when the request has no `Authorization` header.
    ///
    /// # Errors
    /// As [`Auth::authenticate`].
    pub fn authenticate_or_token(
        &self,
        headers: &HeaderMap,
        token: Option<&str>,
    ) -> Result<Caller, ApiError> {
        if !self.enabled() {
            return Ok(Caller::open());
        }
        if let (None, Some(t)) = (headers.get(header::AUTHORIZATION), token) {
            return self.ring().find(t).ok_or_else(|| {
                unauthorized("the access_token is not a known API key", CHALLENGE_INVALID)
            });
        }
        let Some(value) = headers.get(header::AUTHORIZATION) else {
            return Err(unauthorized(
                "this service needs an API key: send Authorization: Bearer <key>",
                CHALLENGE,
            ));
        };
        let token = value
            .to_str()
            .ok()
            .and_then(|v| {
                let (scheme, rest) = v.trim().split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
            })
            .filter(|t| !t.is_empty())
            .ok_or_else(|| {
                unauthorized(
                    "the Authorization header must be 'Bearer <key>'",
                    CHALLENGE_INVALID,
                )
            })?;
        self.ring().find(token).ok_or_else(|| {
            unauthorized(
                "the API key is not known (revoked, mistyped, or for another deployment)",
                CHALLENGE_INVALID,
            )
        })
    }

    /// Takes `frames` frames from the caller's rate quota.
    ///
    /// A bucket of `burst` tokens refills at `fps` a second; a request is let
    /// in while the bucket is not empty and may take it below zero (a batch
    /// larger than the burst), so the debt is paid by waiting.
    ///
    /// # Errors
    /// 429 with `Retry-After` while the bucket is empty.
    pub fn charge_frames(&self, caller: &Caller, frames: usize) -> Result<(), ApiError> {
        let Some(fps) = caller.quotas.fps else {
            return Ok(());
        };
        let burst = caller.quotas.burst.unwrap_or(fps).max(1.0);
        let now = Instant::now();
        let mut g = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        let b = g.entry(caller.tenant.name().to_string()).or_insert(Bucket {
            tokens: burst,
            at: now,
        });
        b.tokens = (b.tokens + now.duration_since(b.at).as_secs_f64() * fps).min(burst);
        b.at = now;
        if b.tokens < 1.0 {
            let wait = ((1.0 - b.tokens) / fps).ceil().max(1.0) as u64;
            return Err(quota_error(
                format!(
                    "quota fps: tenant '{}' may send {fps} frames a second (burst {burst}); retry in {wait} s",
                    caller.tenant.name()
                ),
                wait,
            ));
        }
        b.tokens -= frames as f64;
        Ok(())
    }
}

impl Auth {
    /// Takes `frames` more frames from the caller's rate quota without
    /// refusing (the rest of a batch whose first frame [`Auth::charge_frames`]
    /// let in): the debt is paid by the requests that follow waiting.
    pub fn debit(&self, caller: &Caller, frames: usize) {
        if caller.quotas.fps.is_none() || frames == 0 {
            return;
        }
        let mut g = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(b) = g.get_mut(caller.tenant.name()) {
            b.tokens -= frames as f64;
        }
    }
}

fn read_ring(path: &Path) -> Result<KeyRing, KeyFileError> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| KeyFileError {
        path: shown.clone(),
        line: 0,
        why: format!("cannot be read: {e}"),
    })?;
    KeyRing::parse(&shown, &text)
}

fn unauthorized(detail: &str, challenge: &'static str) -> ApiError {
    ApiError::new(StatusCode::UNAUTHORIZED, detail).challenge(challenge)
}

/// A 429 naming the quota, with `Retry-After` seconds.
pub fn quota_error(detail: String, retry_after: u64) -> ApiError {
    ApiError {
        retry_after: Some(retry_after),
        ..ApiError::new(StatusCode::TOO_MANY_REQUESTS, detail)
    }
}

/// A new random key (256 bits, URL-safe base64 without padding) and its
/// keys-file line for `tenant` and `role`.
pub fn new_key(tenant: &str, role: &str) -> Result<(String, String), String> {
    use base64::Engine as _;
    if !valid_tenant(tenant) {
        return Err(format!(
            "tenant '{tenant}': use 1 to 64 letters, digits, '-', '_' or '.'"
        ));
    }
    if !matches!(role, "user" | "admin") {
        return Err(format!("role '{role}': use user or admin"));
    }
    let mut b = [0u8; 32];
    getrandom::fill(&mut b).map_err(|e| format!("no OS entropy for a key: {e}"))?;
    let key = format!(
        "vsg_{}",
        base64::engine::general_purpose::URL_SAFE_NO_PAD.encode(b)
    );
    let hash: String = ring::digest::digest(&ring::digest::SHA256, key.as_bytes())
        .as_ref()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    Ok((key, format!("{tenant} {role} {hash}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn sha(s: &str) -> String {
        ring::digest::digest(&ring::digest::SHA256, s.as_bytes())
            .as_ref()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }

    fn headers(v: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, HeaderValue::from_str(v).unwrap());
        h
    }

    #[test]
    fn keys_file_lines_parse_and_errors_name_the_line() {
        let text = format!(
            "# keys\n\nacme user {} sessions=3 fps=2.5\nacme user {} stored_bytes=1M\nops admin {}  # on call\n",
            sha("a1"),
            sha("a2").to_uppercase(),
            sha("o")
        );
        let ring = KeyRing::parse("keys", &text).unwrap();
        assert_eq!(ring.len(), 3);
        let a = ring.find("a2").unwrap();
        assert_eq!(a.tenant, Tenant::new("acme"));
        assert_eq!(a.role, Role::User);
        assert_eq!(a.quotas.sessions, Some(3));
        assert_eq!(a.quotas.stored_bytes, Some(1 << 20));
        assert_eq!(a.quotas.fps, Some(2.5));
        assert_eq!(ring.find("o").unwrap().role, Role::Admin);
        assert!(ring.find("nope").is_none() && ring.find("").is_none());
        for (bad, line, says) in [
            ("acme user", 1, "expected"),
            ("acme root 00", 1, "role"),
            ("acme user abc", 1, "SHA-256"),
            ("a/b user x", 1, "tenant"),
            (&*format!("acme user {} fps=0", sha("x")), 1, "positive"),
            (
                &*format!("acme user {} limit=3", sha("x")),
                1,
                "unknown quota",
            ),
            (
                &*format!("acme user {} fps=1\nacme user {} fps=2", sha("x"), sha("y")),
                2,
                "give it once",
            ),
            (
                &*format!("acme user {}\nb user {}", sha("x"), sha("x")),
                2,
                "earlier line",
            ),
        ] {
            let e = KeyRing::parse("keys", bad).unwrap_err();
            assert_eq!(e.line, line, "{bad}: {e}");
            assert!(e.to_string().contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn requests_need_a_known_bearer_key_and_keys_rotate() {
        let dir = std::env::temp_dir().join(format!("visage-keys-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("keys");
        std::fs::write(&path, format!("acme user {}\n", sha("old"))).unwrap();
        let auth = Auth::from_file(&path).unwrap();
        let no = auth.authenticate(&HeaderMap::new()).unwrap_err();
        assert_eq!(no.status, StatusCode::UNAUTHORIZED);
        assert_eq!(no.challenge, Some(CHALLENGE));
        for bad in ["Bearer new", "Basic b2xk", "Bearer ", "old"] {
            let e = auth.authenticate(&headers(bad)).unwrap_err();
            assert_eq!(e.challenge, Some(CHALLENGE_INVALID), "{bad}");
        }
        assert!(auth.authenticate(&headers("bearer  old ")).is_ok());
        // rotation: the new key is added, then the old one removed
        std::fs::write(
            &path,
            format!("acme user {}\nacme user {}\n", sha("old"), sha("new")),
        )
        .unwrap();
        assert_eq!(auth.reload().unwrap(), 2);
        assert!(auth.authenticate(&headers("Bearer new")).is_ok());
        std::fs::write(&path, format!("acme user {}\n", sha("new"))).unwrap();
        auth.reload().unwrap();
        assert!(auth.authenticate(&headers("Bearer old")).is_err());
        // a broken file keeps the keys in force
        std::fs::write(&path, "acme user zz\n").unwrap();
        assert!(auth.reload().is_err());
        assert!(auth.authenticate(&headers("Bearer new")).is_ok());
        let _ = std::fs::remove_dir_all(&dir);
        assert!(Auth::open().authenticate(&HeaderMap::new()).is_ok());
    }

    #[test]
    fn the_frame_bucket_refuses_past_its_burst_and_names_the_quota() {
        let auth = Auth::open();
        let mut c = Caller::open();
        assert!(auth.charge_frames(&c, 1000).is_ok(), "unlimited");
        c.quotas.fps = Some(2.0);
        c.quotas.burst = Some(3.0);
        for _ in 0..3 {
            auth.charge_frames(&c, 1).unwrap();
        }
        let e = auth.charge_frames(&c, 1).unwrap_err();
        assert_eq!(e.status, StatusCode::TOO_MANY_REQUESTS);
        assert!(e.detail.contains("quota fps"), "{}", e.detail);
        assert_eq!(e.retry_after, Some(1));
        // another tenant has its own bucket
        let mut d = c.clone();
        d.tenant = Tenant::new("other");
        assert!(auth.charge_frames(&d, 1).is_ok());
    }

    #[test]
    fn new_keys_parse_back() {
        let (key, line) = new_key("acme", "user").unwrap();
        assert!(key.len() > 40);
        let ring = KeyRing::parse("k", &line).unwrap();
        assert_eq!(ring.find(&key).unwrap().tenant.name(), "acme");
        assert!(new_key("a b", "user").is_err() && new_key("a", "root").is_err());
    }
}
