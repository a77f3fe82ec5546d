//! When an observer attached by hand (`testbed log`, `testbed record`) ends: once the service
//! it reads has had no publisher for `GONE_AFTER`, its pipeline has ended, and it says so and
//! stops. A daemon the supervisor restarts leaves its service without a publisher for well
//! under a second, so that is not an end.

use std::time::{Duration, Instant};

use crate::channel::Channel;

pub const GONE_AFTER: Duration = Duration::from_secs(5);

/// The decision, pure: since when the service has been without a publisher (`None`: it has
/// one), and whether that is long enough to call the pipeline ended.
pub fn gone(publishers: usize, since: Option<Instant>, now: Instant) -> (Option<Instant>, bool) {
    match (publishers, since) {
        (0, None) => (Some(now), false),
        (0, Some(t)) => (Some(t), now.duration_since(t) >= GONE_AFTER),
        _ => (None, false),
    }
}

/// Watches one channel's publishers.
pub struct PipelineEnd<'a> {
    publishers: Box<dyn Fn() -> usize + 'a>,
    name: String,
    since: Option<Instant>,
    ended: bool,
}

impl<'a> PipelineEnd<'a> {
    pub fn new<P, H>(channel: &'a Channel<P, H>) -> Self
    where
        P: std::fmt::Debug + iceoryx2::prelude::IceoryxSend + ?Sized + 'static,
        H: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend,
    {
        PipelineEnd {
            publishers: Box::new(|| channel.number_of_publishers()),
            name: channel.full_name.clone(),
            since: None,
            ended: false,
        }
    }

    /// Look now; true once the pipeline has ended.
    pub fn check(&mut self) -> bool {
        let (since, ended) = gone((self.publishers)(), self.since, Instant::now());
        self.since = since;
        self.ended |= ended;
        self.ended
    }

    /// Why the observer stopped, if its pipeline ended.
    pub fn why(&self) -> Option<String> {
        self.ended.then(|| {
            format!("the pipeline ended: nothing has published {} for {GONE_AFTER:?}", self.name)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pipeline_ends_only_after_its_publisher_has_been_gone_a_while() {
        let t0 = Instant::now();
        assert_eq!(gone(1, None, t0), (None, false));
        let (since, ended) = gone(0, None, t0);
        assert_eq!((since, ended), (Some(t0), false));
        // A restarted daemon's gap: back within a second, no end.
        assert_eq!(gone(0, since, t0 + Duration::from_millis(900)), (Some(t0), false));
        assert_eq!(gone(1, since, t0 + Duration::from_secs(1)), (None, false));
        // Gone for good.
        assert_eq!(gone(0, since, t0 + GONE_AFTER), (Some(t0), true));
    }
}
