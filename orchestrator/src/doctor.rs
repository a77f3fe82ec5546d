//! `testbed doctor`: what this machine has of what the testbed needs, and what to fix. On a
//! laptop the rig's checks (GPIO, PWM, camera) come out as warnings: the simulated pipeline
//! does not need them.

use std::path::Path;
use std::process::Command;

use anyhow::Result;
use testbed_config::Config;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Level {
    Ok,
    Warn,
    Fail,
}

struct Check {
    name: &'static str,
    level: Level,
    found: String,
    fix: String,
}

fn check(
    name: &'static str,
    level: Level,
    found: impl Into<String>,
    fix: impl Into<String>,
) -> Check {
    Check { name, level, found: found.into(), fix: fix.into() }
}

fn read(path: &str) -> Option<String> {
    std::fs::read_to_string(path)
        .ok()
        .map(|s| s.trim_matches(|c: char| c.is_whitespace() || c == '\0').to_string())
}

fn on_path(program: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join(program).is_file()))
}

fn checks(config: &Config) -> Vec<Check> {
    let mut out = Vec::new();
    let model = read("/proc/device-tree/model");
    let is_pi = model.as_deref().is_some_and(|m| m.contains("Raspberry Pi"));
    let rig = if is_pi { Level::Fail } else { Level::Warn };
    out.push(match &model {
        Some(m) => check("machine", Level::Ok, m.clone(), ""),
        None => check(
            "machine",
            Level::Warn,
            "not a Raspberry Pi (no /proc/device-tree/model)",
            "fine for the simulated pipeline; the rig needs a Pi 5",
        ),
    });

    out.push(match testbed_vision::opencv_version() {
        Ok(v) if v.starts_with("4.") => {
            check("OpenCV", Level::Ok, format!("{v} (aruco, calib3d, imgproc, videoio linked)"), "")
        }
        Ok(v) => check(
            "OpenCV",
            Level::Warn,
            v,
            "built and tested against 4.6 (Debian 12, Raspberry Pi OS bookworm)",
        ),
        Err(e) => check(
            "OpenCV",
            Level::Fail,
            e.to_string(),
            "apt install libopencv-dev libopencv-contrib-dev",
        ),
    });

    let need = testbed_pipeline::channel::frames_shm_bytes(config);
    out.push(match testbed_pipeline::channel::free_bytes("/dev/shm") {
        Some(free) if free >= 2 * need => check(
            "/dev/shm",
            Level::Ok,
            format!("{} MiB free; the frames service needs {} MiB", free >> 20, need >> 20),
            "",
        ),
        Some(free) => check(
            "/dev/shm",
            Level::Fail,
            format!("{} MiB free; the frames service needs {} MiB", free >> 20, need >> 20),
            "enlarge it (mount -o remount,size=1G /dev/shm) or lower ipc.frame_buffers",
        ),
        None => check("/dev/shm", Level::Fail, "missing", "iceoryx2 needs a tmpfs at /dev/shm"),
    });
    let stale = std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten().filter(|e| e.file_name().to_string_lossy().starts_with("iox2_")).count()
        })
        .unwrap_or(0);
    out.push(if stale == 0 {
        check("iceoryx2 leftovers", Level::Ok, "none", "")
    } else {
        check("iceoryx2 leftovers", Level::Warn, format!("{stale} iox2_* segments in /dev/shm"),
            "from running pipelines, or from crashed ones: with no pipeline running, rm /dev/shm/iox2_* and /tmp/iceoryx2 together")
    });

    let chips: Vec<String> = std::fs::read_dir("/dev")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("gpiochip"))
                .collect()
        })
        .unwrap_or_default();
    out.push(if chips.is_empty() {
        check(
            "GPIO",
            rig,
            "no /dev/gpiochip*",
            "the stage's rppal backend needs the Pi's GPIO; --backend sim runs anywhere",
        )
    } else {
        let writable = chips.iter().all(|c| {
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .open(Path::new("/dev").join(c))
                .is_ok()
        });
        if writable {
            check("GPIO", Level::Ok, chips.join(", "), "")
        } else {
            check(
                "GPIO",
                rig,
                format!("{} not writable by this user", chips.join(", ")),
                "sudo usermod -aG gpio $USER, then log in again",
            )
        }
    });

    out.push(match testbed_stage::light::find_rp1_pwm_chip(Path::new("/sys")) {
        Ok(n) => check("light PWM", Level::Ok, format!("pwmchip{n} is RP1's PWM0 (GPIO {} on channel {:?})", config.light.pwm_pin, testbed_stage::light::rp1_channel(config.light.pwm_pin)), ""),
        Err(e) => check("light PWM", rig, e.0, format!("add dtoverlay=pwm,pin={},func=2 to /boot/firmware/config.txt and reboot (else the light falls back to software PWM)", config.light.pwm_pin)),
    });

    out.push(if on_path("rpicam-vid") {
        let listed = Command::new("rpicam-hello").arg("--list-cameras").output().ok().map(|o| {
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr)
        });
        match listed {
            Some(l) if l.contains("imx708") || (l.contains(": ") && !l.contains("No cameras")) => {
                check(
                    "camera",
                    Level::Ok,
                    l.lines().find(|x| x.contains(':')).unwrap_or("listed").trim().to_string(),
                    "",
                )
            }
            _ => check(
                "camera",
                rig,
                "rpicam-vid is installed but lists no camera",
                "check the ribbon cable and camera_auto_detect=1 in config.txt",
            ),
        }
    } else {
        let video = std::fs::read_dir("/dev")
            .map(|d| {
                d.flatten().filter(|e| e.file_name().to_string_lossy().starts_with("video")).count()
            })
            .unwrap_or(0);
        check(
            "camera",
            rig,
            format!("no rpicam-vid; {video} /dev/video* devices"),
            "on the Pi: apt install rpicam-apps",
        )
    });

    out.push(match read("/sys/devices/system/clocksource/clocksource0/current_clocksource") {
        Some(c) if c == "jiffies" => check(
            "clock source",
            Level::Warn,
            c,
            "a jiffies clock makes the stamps coarse: check the kernel's clocksource",
        ),
        Some(c) => check(
            "clock source",
            Level::Ok,
            format!("{c} (CLOCK_MONOTONIC stamps are system-wide)"),
            "",
        ),
        None => check("clock source", Level::Warn, "unknown", ""),
    });

    out.push(realtime());
    out
}

fn realtime() -> Check {
    let granted = std::thread::spawn(testbed_stage::io::try_realtime)
        .join()
        .unwrap_or_else(|_| Err("probe thread panicked".into()));
    match granted {
        Ok(()) => check("real-time priority", Level::Ok, "SCHED_FIFO granted: step threads run at priority 50", ""),
        Err(e) => check("real-time priority", Level::Warn, format!("SCHED_FIFO refused ({e})"),
            "steps will jitter (BENCHMARKS.md): add '@gpio - rtprio 80' to /etc/security/limits.d/testbed.conf and log in again, or give the stage daemon CAP_SYS_NICE"),
    }
}

pub fn run(config: &Config) -> Result<()> {
    let checks = checks(config);
    for c in &checks {
        let tag = match c.level {
            Level::Ok => "ok  ",
            Level::Warn => "warn",
            Level::Fail => "FAIL",
        };
        println!("{tag}  {:<20} {}", c.name, c.found);
        if !c.fix.is_empty() && c.level != Level::Ok {
            println!("      {:<20} fix: {}", "", c.fix);
        }
    }
    let failed = checks.iter().filter(|c| c.level == Level::Fail).count();
    if failed > 0 {
        anyhow::bail!("{failed} check(s) failed");
    }
    Ok(())
}
