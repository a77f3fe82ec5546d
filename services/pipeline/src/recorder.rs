//! `testbed record`: a subscriber on `frames` that saves every frame it receives as PNG with an
//! index row (a frames directory the replay source reads back). It attaches to a running
//! pipeline; frames it could not keep up with show as gaps in the sequence and are reported,
//! never skipped silently.

use std::path::Path;

use anyhow::Result;
use testbed_config::Config;

use crate::channel;
use crate::frames_dir::Recorder;
use crate::runner::{Runner, Woke};

pub fn run(config: &Config, domain: &str, out: &Path) -> Result<()> {
    let mut rec = Recorder::create(out)?;
    let runner = Runner::new(channel::node("record")?)?;
    let frames = channel::frames(runner.node(), config, domain)?;
    let input = frames.receiver()?;
    let _input = runner.waitset.attach_notification(&input.listener)?;
    let _tick = runner.waitset.attach_interval(std::time::Duration::from_secs(1))?;
    let mut ended = crate::observer::PipelineEnd::new(&frames);
    let mut last: Option<u64> = None;
    let mut missed = 0u64;
    tracing::info!("recording {} into {}", input.name(), out.display());
    loop {
        let woke = runner.wait(std::time::Duration::MAX, |_| Ok(()))?;
        input.take_wakeups()?;
        while let Some(sample) = input.receive()? {
            let h = *sample.user_header();
            if let Some(prev) = last.filter(|p| h.seq > p + 1) {
                tracing::warn!(
                    "frames {}..{} were not recorded (the recorder fell behind)",
                    prev + 1,
                    h.seq - 1
                );
                missed += h.seq - prev - 1;
            }
            last = Some(h.seq);
            // Encoded straight from the shared-memory payload.
            rec.write(&h, sample.payload())?;
        }
        if woke == Woke::Stop {
            break;
        }
        if ended.check() {
            if let Some(why) = ended.why() {
                tracing::info!("{why}: the recorder stops");
            }
            break;
        }
    }
    tracing::info!(
        "recorded {} frames into {}{}",
        rec.frames,
        out.display(),
        if missed > 0 { format!("; {missed} missed") } else { String::new() }
    );
    if missed > 0 {
        anyhow::bail!(
            "{missed} frames were not recorded (see the warnings); the {} recorded are complete",
            rec.frames
        );
    }
    Ok(())
}
