//! The one event loop every daemon and tool runs: a WaitSet over its listeners, intervals and
//! deadlines (iceoryx2's `event_based_communication` and `health_monitoring` examples).
//! SIGINT and SIGTERM stop it; any other interrupted wait (SIGSTOP then SIGCONT, a child's
//! SIGCHLD) resumes it, so a paused pipeline carries on where it was.

use std::time::Duration;

use anyhow::{anyhow, Result};
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

use crate::channel::Svc;

/// Whether SIGINT or SIGTERM has arrived (iceoryx2's handler records them).
pub fn termination_requested(node: &Node<Svc>) -> bool {
    matches!(node.wait(Duration::ZERO), Err(NodeWaitFailure::TerminationRequest))
}

/// Sleep `d`, resuming across interrupted sleeps; `false` once a termination was requested.
pub fn sleep(node: &Node<Svc>, d: Duration) -> bool {
    // `Duration::MAX` (no timeout) sleeps until a signal, a day at a time.
    let until = std::time::Instant::now().checked_add(d);
    loop {
        let left = until.map_or(Duration::from_secs(86_400), |u| {
            u.saturating_duration_since(std::time::Instant::now())
        });
        match node.wait(left) {
            Ok(()) if until.is_none() => {}
            Ok(()) => return true,
            Err(NodeWaitFailure::TerminationRequest) => return false,
            Err(NodeWaitFailure::Interrupt) if left.is_zero() => return true,
            Err(NodeWaitFailure::Interrupt) => {}
        }
    }
}

/// Why a wait returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Woke {
    /// Attachments were handled (or the timeout passed).
    Handled,
    /// SIGINT or SIGTERM: stop.
    Stop,
}

pub struct Runner {
    node: Node<Svc>,
    pub waitset: WaitSet<Svc>,
}

impl Runner {
    pub fn new(node: Node<Svc>) -> Result<Self> {
        let waitset = WaitSetBuilder::new()
            .create::<Svc>()
            .map_err(|e| anyhow!("creating the WaitSet: {e}"))?;
        Ok(Runner { node, waitset })
    }

    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    /// Wait for the attachments (at most `timeout`), calling `on_wake` for each one that is
    /// ready. An error from `on_wake` ends the wait and is returned.
    pub fn wait(
        &self,
        timeout: Duration,
        mut on_wake: impl FnMut(WaitSetAttachmentId<Svc>) -> Result<()>,
    ) -> Result<Woke> {
        if self.waitset.is_empty() {
            // Nothing attached (a caller that only waits for time): a plain sleep.
            return Ok(if sleep(&self.node, timeout) { Woke::Handled } else { Woke::Stop });
        }
        let mut failed = None;
        let result = self.waitset.wait_and_process_once_with_timeout(
            |id| match on_wake(id) {
                Ok(()) => CallbackProgression::Continue,
                Err(e) => {
                    failed = Some(e);
                    CallbackProgression::Stop
                }
            },
            timeout,
        );
        if let Some(e) = failed {
            return Err(e);
        }
        match result.map_err(|e| anyhow!("waiting for events: {e}"))? {
            WaitSetRunResult::TerminationRequest => Ok(Woke::Stop),
            // EINTR: a termination signal, or any other (SIGCONT after a pause) to ignore.
            WaitSetRunResult::Interrupt if termination_requested(&self.node) => Ok(Woke::Stop),
            WaitSetRunResult::Interrupt
            | WaitSetRunResult::AllEventsHandled
            | WaitSetRunResult::StopRequest => Ok(Woke::Handled),
        }
    }

    /// Call `poll` on every wake (and at least every `tick`) until it returns a value; `None`
    /// once `deadline` has passed. The caller attaches what should wake it (a reply's listener,
    /// say); `tick` covers what raises no event (a history sample arriving).
    pub fn wait_until<T>(
        &self,
        deadline: std::time::Instant,
        tick: Duration,
        mut poll: impl FnMut() -> Result<Option<T>>,
    ) -> Result<Option<T>> {
        loop {
            if let Some(v) = poll()? {
                return Ok(Some(v));
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            if self.wait(left.min(tick), |_| Ok(()))? == Woke::Stop {
                return Err(anyhow!("interrupted (SIGINT or SIGTERM)"));
            }
        }
    }

    /// Wait and handle until SIGINT or SIGTERM (`Ok`) or until `on_wake` fails.
    pub fn run(
        &self,
        mut on_wake: impl FnMut(WaitSetAttachmentId<Svc>) -> Result<()>,
    ) -> Result<()> {
        while self.wait(Duration::MAX, &mut on_wake)? == Woke::Handled {}
        Ok(())
    }
}
