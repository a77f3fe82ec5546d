//! The pipeline's daemons, each a loop over iceoryx2 services of one domain. The `testbed`
//! binary runs each as `testbed daemon <name>` (the same binary a person runs by hand), and
//! the supervisor launches them as child processes.
//!
//! Every consumer blocks on the event service that accompanies its input (a listener woken by
//! the producer's notifier) and drains its subscriber on every wake; nothing busy-polls. The
//! command servers (stage, capture) are checked every few milliseconds: commands are rare and
//! not on the frame path.

pub mod capture;
pub mod detect;
pub mod direct;
pub mod estimate;
pub mod frames_dir;
pub mod ipc;
pub mod logger;
pub mod natural;
pub mod recorder;
pub mod stage;
