//! The light arm on the rig has no motor: between arm settings the supervisor parks the
//! stage with the light off, tells the operator what to set on the protractor, and waits for
//! them to confirm. It never goes on by itself, so a run that needs a hand on the arm and has
//! no one to ask is refused before it starts.

use std::io::{BufRead, Write};

use anyhow::{bail, Result};
use testbed_config::Config;
use testbed_config::Light;

/// How many arm settings (azimuth x elevation) the sweep visits.
pub fn settings(config: &Config) -> usize {
    config.run.light_arm_deg.len() * config.run.light_elevation_deg.len()
}

/// Whether the operator must set the arm before a station lit by `next`, the arm having last
/// been set to `set` (None: not in this invocation). With one setting the config says where
/// the arm is, as it always has; with several, every change and the first one is asked for.
pub fn operator_needed(set: Option<&Light>, next: &Light, settings: usize) -> bool {
    settings > 1 && set.is_none_or(|s| !s.same_arm(next))
}

/// Refuse, before anything starts, a rig run that would need the operator without one.
pub fn refuse_unattended(config: &Config, interactive: bool) -> Result<()> {
    let n = settings(config);
    if n > 1 && !interactive {
        bail!(
            "run.light_arm_deg x run.light_elevation_deg: {n} arm settings, set by hand on the \
             rig, and no terminal to ask the operator on (stdin is not a terminal): run it \
             interactively, or one arm setting per run"
        );
    }
    Ok(())
}

/// Ask for the arm setting of `light` before `station` and wait for the Enter key; an input
/// that ends (Ctrl-D, a closed pipe) stops the run rather than going on unconfirmed.
pub fn ask(
    light: &Light,
    station: u32,
    input: &mut impl BufRead,
    out: &mut impl Write,
) -> Result<()> {
    writeln!(
        out,
        "\nStation {station}: the stage is parked and the light is off.\n  Set the light arm \
         to azimuth {:.1} deg on the protractor, elevation {:.1} deg,\n  then press Enter \
         (Ctrl-C stops the run).",
        light.arm_rad.to_degrees(),
        light.elevation_rad.to_degrees()
    )?;
    out.flush()?;
    let mut line = String::new();
    if input.read_line(&mut line)? == 0 {
        bail!(
            "station {station}: the input closed before the operator confirmed the light arm \
             at {:.1} / {:.1} deg; the run stops here",
            light.arm_rad.to_degrees(),
            light.elevation_rad.to_degrees()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn light(arm: f64, elevation: f64, level: f64) -> Light {
        Light { level, arm_rad: arm.to_radians(), elevation_rad: elevation.to_radians() }
    }

    #[test]
    fn the_operator_is_asked_at_the_first_setting_and_at_every_change_only() {
        let a = light(20.0, 30.0, 1.0);
        assert!(operator_needed(None, &a, 2));
        assert!(!operator_needed(Some(&a), &a, 2));
        // A level change is the PWM's, not the operator's.
        assert!(!operator_needed(Some(&a), &light(20.0, 30.0, 0.5), 2));
        assert!(operator_needed(Some(&a), &light(80.0, 30.0, 1.0), 2));
        assert!(operator_needed(Some(&a), &light(20.0, 12.0, 1.0), 2));
        // One setting: the config says where the arm is.
        assert!(!operator_needed(None, &a, 1));
    }

    #[test]
    fn a_closed_input_stops_instead_of_going_on() {
        let mut out = Vec::new();
        let err = ask(&light(80.0, 12.0, 1.0), 5, &mut std::io::empty(), &mut out).unwrap_err();
        assert!(err.to_string().contains("before the operator confirmed"), "{err}");
        let said = String::from_utf8(out).unwrap();
        assert!(said.contains("azimuth 80.0 deg") && said.contains("elevation 12.0 deg"));
        assert!(ask(&light(80.0, 12.0, 1.0), 5, &mut "\n".as_bytes(), &mut Vec::new()).is_ok());
    }
}
