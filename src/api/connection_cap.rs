//! How many connections a listener holds open at once. Past the cap a new connection is not left waiting
//! in the accept queue (where a liveness probe would time out behind it): HTTP still answers the health
//! probes on a few reserve connections and 503 to anything else, and closes new connections beyond those;
//! gRPC closes them at once, which its clients see as UNAVAILABLE and retry with backoff.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Connections beyond the cap on which HTTP answers probes, so that a saturated server still says it is alive.
/// A flood of connections can still take them all for up to [`PROBE_TIMEOUT`] at a time; probes that must
/// never wait behind clients need a listener of their own.
pub const PROBE_RESERVE: usize = 16;

/// A probe sends its request as soon as it connects: a reserve connection that sends nothing, or not all of
/// its head, is closed after this long (or the configured timeouts, if shorter), so that idle connections
/// cannot hold the reserve for long.
pub const PROBE_TIMEOUT: Duration = Duration::from_secs(1);

/// Paths answered on reserve connections: liveness and readiness, ours and KServe's.
pub const PROBE_PATHS: [&str; 4] = ["/health", "/ready", "/v2/health/live", "/v2/health/ready"];

#[derive(Clone)]
pub struct ConnectionCap {
    slots: Arc<Semaphore>,
    reserve: Arc<Semaphore>,
}

/// What a new connection gets. The permit is the connection's slot: it is freed when the permit is dropped
/// with the connection.
pub enum Admission {
    Full(OwnedSemaphorePermit),
    ProbesOnly(OwnedSemaphorePermit),
    Refused,
}

impl ConnectionCap {
    /// `max` connections served fully (at least one), `reserve` more for probes only.
    pub fn new(max: usize, reserve: usize) -> Self {
        Self { slots: Arc::new(Semaphore::new(max.max(1))), reserve: Arc::new(Semaphore::new(reserve)) }
    }

    pub fn admit(&self) -> Admission {
        if let Ok(permit) = self.slots.clone().try_acquire_owned() {
            return Admission::Full(permit);
        }
        match self.reserve.clone().try_acquire_owned() {
            Ok(permit) => Admission::ProbesOnly(permit),
            Err(_) => Admission::Refused,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_then_reserve_then_refusal_and_slots_come_back() {
        let cap = ConnectionCap::new(2, 1);
        let a = cap.admit();
        let b = cap.admit();
        assert!(matches!((&a, &b), (Admission::Full(_), Admission::Full(_))));
        let probe = cap.admit();
        assert!(matches!(probe, Admission::ProbesOnly(_)));
        assert!(matches!(cap.admit(), Admission::Refused));
        drop(a);
        let c = cap.admit();
        assert!(matches!(c, Admission::Full(_)), "a closed connection frees its slot");
        drop(probe);
        assert!(matches!(cap.admit(), Admission::ProbesOnly(_)), "and a probe connection its reserve slot");
    }
}
