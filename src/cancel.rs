//! Cooperative cancellation of CPU work whose requester has gone.
//!
//! The service runs each job with a [`Token`] installed on its thread
//! ([`scope`]); when the request is dropped (the client went away, or the
//! request timeout fired) the token is set, and long loops (clips, track
//! animations) stop at their next frame with [`Cancelled`]. Work started
//! by [`crate::animation::in_chunks`] inherits the token on its threads.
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
    pub fn is_cancelled(&self) -> bool {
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
