//! A request's cancellation flag, for the CPU work it starts on blocking threads.
//!
//! Dropping a request's future (its client left, or the request timeout fired) cannot stop a closure that
//! already runs on a blocking thread or in rayon: the closure has to look. The pipeline makes one [`Cancel`]
//! per request, sets it from a [`CancelOnDrop`] guard held by the request's future, and the long stages
//! check it where they already loop over chunks of points, cells or phases, so that a request nobody waits
//! for stops within one chunk's work. No tokio here, so that the geometry modules can take one.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Points a stage processes between two looks at the flag: one relaxed load per chunk costs nothing next to
/// the chunk's neighbour searches, and a chunk takes well under a millisecond.
pub const CHECK_EVERY: usize = 4096;

/// What a stage returns once it has seen its request cancelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the request was cancelled")]
pub struct Cancelled;

/// Shared flag, cheap to clone and to check.
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    pub fn new() -> Self {
        Self::default()
    }

    /// A flag that nobody sets, for callers that have no request to lose (benchmarks, tools, tests).
    pub fn never() -> Self {
        Self::default()
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// `Err(Cancelled)` once the flag is set, for `?` at a stage's loop boundaries.
    pub fn check(&self) -> Result<(), Cancelled> {
        if self.is_cancelled() { Err(Cancelled) } else { Ok(()) }
    }

    /// A guard that sets the flag when it is dropped: held by a request's future, it cancels the request's
    /// work when the future is dropped before it finished.
    pub fn on_drop(&self) -> CancelOnDrop {
        CancelOnDrop(self.clone())
    }
}

/// See [`Cancel::on_drop`]. Dropping it after the work finished sets a flag nobody reads any more.
pub struct CancelOnDrop(Cancel);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_guard_cancels_every_clone_when_dropped() {
        let cancel = Cancel::new();
        let seen_by_a_stage = cancel.clone();
        let guard = cancel.on_drop();
        assert_eq!(seen_by_a_stage.check(), Ok(()));
        drop(guard);
        assert_eq!(seen_by_a_stage.check(), Err(Cancelled));
        assert!(!Cancel::never().is_cancelled());
    }
}
