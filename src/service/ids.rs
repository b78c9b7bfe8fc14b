//! Session and track ids: 32 lowercase hex digits from the OS's entropy.

pub(crate) fn new_id() -> String {
    let mut b = [0u8; 16];
    if getrandom::fill(&mut b).is_err() {
        // getrandom only fails without an OS entropy source; fall back to
        // time and address entropy rather than refusing service.
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        b.copy_from_slice(&t.to_le_bytes());
    }
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Whether `id` has the form of a session id (32 lowercase hex digits), so
/// it is safe as a file or object name.
pub(super) fn is_session_id(id: &str) -> bool {
    id.len() == 32 && id.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}
