//! A number of points that requests may hold at once, as a semaphore: each holder takes its points' permits
//! without waiting and gives them back when it is dropped. A holder that finds too few left is refused as an
//! overload (HTTP 429, RESOURCE_EXHAUSTED: retry later) instead of allocating beyond what the server was sized for.

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::{Error, Result};

#[derive(Clone)]
pub struct PointBudget {
    permits: Arc<Semaphore>,
    /// What the budget counts, as an overload names it ("the <what> queue is full").
    what: &'static str,
}

impl PointBudget {
    pub fn new(points: usize, what: &'static str) -> Self {
        Self { permits: Arc::new(Semaphore::new(points.min(Semaphore::MAX_PERMITS))), what }
    }

    /// Points still free.
    pub fn available(&self) -> usize {
        self.permits.available_permits()
    }

    /// `points` of the budget, held until the permit is dropped.
    pub fn take(&self, points: usize) -> Result<OwnedSemaphorePermit> {
        let overloaded = || Error::Overloaded { queue: self.what.into() };
        let n = u32::try_from(points).map_err(|_| overloaded())?;
        self.permits.clone().try_acquire_many_owned(n).map_err(|_| overloaded())
    }
}
