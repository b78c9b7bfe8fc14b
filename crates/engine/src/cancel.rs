//! Cooperative cancellation of CPU work whose requester has gone, and
//! chunked parallel work that inherits it ([`in_chunks`]).
//!
//! The service runs each job with a [`Token`] installed on its thread
//! ([`scope`]); when the request is dropped (the client went away, or the
//! request timeout fired) the token is set, and long loops (clips, track
//! animations) stop at their next frame with [`Cancelled`]. Work started
//! by [`in_chunks`] inherits the token on its threads.
//! Outside a scope nothing is ever cancelled, so library users see no
//! change.

use std::cell::RefCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A cancellation flag shared between a request and its job.
#[derive(Debug, Clone, Default)]
pub struct Token(Arc<AtomicBool>);

impl Token {
    /// Asks the work to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether stopping was asked.
    pub(crate) fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// The work was stopped because its requester went away.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the work was cancelled: its request went away")]
pub struct Cancelled;

thread_local! {
    static CURRENT: RefCell<Option<Token>> = const { RefCell::new(None) };
}

/// Runs `f` with `token` as this thread's cancellation token.
pub fn scope<T>(token: Option<Token>, f: impl FnOnce() -> T) -> T {
    let prev = CURRENT.with(|c| c.replace(token));
    struct Restore(Option<Token>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let t = self.0.take();
            CURRENT.with(|c| *c.borrow_mut() = t);
        }
    }
    let _restore = Restore(prev);
    f()
}

/// This thread's token, to hand to threads it spawns.
pub fn current() -> Option<Token> {
    CURRENT.with(|c| c.borrow().clone())
}

/// `Err(Cancelled)` once this thread's token is set.
///
/// # Errors
/// [`Cancelled`].
pub fn check() -> Result<(), Cancelled> {
    if current().is_some_and(|t| t.is_cancelled()) {
        Err(Cancelled)
    } else {
        Ok(())
    }
}

/// Runs `f` over contiguous chunks of `items` on up to `threads` threads
/// (at most 8, at least 16 items a chunk) and concatenates the results in
/// order. `f` gets a chunk's first index and its items; a chunk whose
/// thread panicked gives `on_panic(first index)`.
///
/// # Errors
/// The first chunk's error, in order.
pub(crate) fn in_chunks<I: Sync, T: Send, E: Send>(
    items: &[I],
    threads: usize,
    f: impl Fn(usize, &[I]) -> Result<Vec<T>, E> + Sync,
    on_panic: impl Fn(usize) -> E,
) -> Result<Vec<T>, E> {
    let chunks = threads.clamp(1, 8).min(items.len().div_ceil(16)).max(1);
    let per = items.len().div_ceil(chunks).max(1);
    let f = &f;
    let token = current();
    type Joined<T, E> = (usize, std::thread::Result<Result<Vec<T>, E>>);
    let results: Vec<Joined<T, E>> = std::thread::scope(|s| {
        let handles: Vec<_> = items
            .chunks(per)
            .enumerate()
            .map(|(c, chunk)| {
                let token = token.clone();
                (c * per, s.spawn(move || scope(token, || f(c * per, chunk))))
            })
            .collect();
        handles.into_iter().map(|(k, h)| (k, h.join())).collect()
    });
    let mut all = Vec::with_capacity(items.len());
    for (k, r) in results {
        all.extend(r.unwrap_or_else(|_| Err(on_panic(k)))?);
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_stops_work_in_its_scope_only() {
        let t = Token::default();
        assert!(check().is_ok());
        scope(Some(t.clone()), || {
            assert!(check().is_ok());
            t.cancel();
            assert_eq!(check(), Err(Cancelled));
            let inner = current();
            std::thread::scope(|s| {
                s.spawn(|| scope(inner, || assert_eq!(check(), Err(Cancelled))));
            });
        });
        assert!(check().is_ok(), "the scope restores the previous token");
    }
}
