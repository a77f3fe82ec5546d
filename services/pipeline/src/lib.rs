//! The pipeline's daemons, each thin wiring over a processor that lives in its domain crate
//! (the filter in core, detectors in vision, the renderer in sim, the stage in stage). The
//! `testbed` binary runs each as `testbed daemon <name>` with the typed arguments of [`args`],
//! and the supervisor launches them as child processes with the same structs.
//!
//! Every service is opened in [`channel`] with its QoS (delivery is explicit per channel);
//! every daemon waits in [`runner`]'s WaitSet loop: a consumer sleeps until its producer
//! notifies, a command server until a request arrives; nothing busy-polls.

pub mod args;
pub mod capture;
pub mod channel;
pub mod checkpoint;
pub mod detect;
pub mod direct;
pub mod estimate;
pub mod frames_dir;
pub mod logger;
pub mod natural;
pub mod observer;
pub mod recorder;
pub mod runner;
pub mod stage;
pub mod viewed;
pub mod wire;
