//! The LED panel: a PWM duty cycle. On a Pi 5 the hardware PWM is RP1's, whose sysfs chip
//! number is not fixed (pwmchip0 on some kernels, pwmchip2 on others), so it is found by the
//! device it belongs to.

use std::path::Path;

use crate::io::HwError;

pub trait Light: Send {
    /// Duty cycle in [0, 1].
    fn set_level(&mut self, level: f64) -> Result<(), HwError>;
    fn level(&self) -> f64;
}

/// RP1's PWM0 block on the Pi 5 (its device-tree unit address).
pub const RP1_PWM0: &str = "1f00098000.pwm";

/// The RP1 PWM0 channel that drives a header pin (with the pin muxed to PWM by a
/// `dtoverlay=pwm-2chan` or `pwm` line in config.txt).
pub fn rp1_channel(pin: u8) -> Option<u8> {
    match pin {
        12 => Some(0),
        13 => Some(1),
        18 => Some(2),
        19 => Some(3),
        _ => None,
    }
}

/// The pwmchip number whose device is RP1's PWM0, under a sysfs root (normally `/sys`).
pub fn find_rp1_pwm_chip(sysfs: &Path) -> Result<u8, HwError> {
    let class = sysfs.join("class/pwm");
    let entries = std::fs::read_dir(&class).map_err(|e| {
        HwError(format!("{}: {e} (is a PWM overlay enabled in config.txt?)", class.display()))
    })?;
    let mut seen = Vec::new();
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(n) = name.strip_prefix("pwmchip").and_then(|n| n.parse::<u8>().ok()) else {
            continue;
        };
        let device = std::fs::read_link(entry.path().join("device")).ok();
        let device = device
            .as_ref()
            .and_then(|d| d.file_name())
            .map(|d| d.to_string_lossy().into_owned())
            .unwrap_or_default();
        if device == RP1_PWM0 {
            return Ok(n);
        }
        seen.push(format!("{name} ({device})"));
    }
    Err(HwError(format!("no pwmchip under {} belongs to {RP1_PWM0} (found: {}); not a Pi 5, or the PWM overlay is missing", class.display(),
        if seen.is_empty() { "none".to_string() } else { seen.join(", ") })))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sysfs tree as a Pi 5 kernel lays it out: two chips, RP1's not the first.
    #[test]
    fn finds_rp1_by_its_device_not_its_number() {
        let root = tempfile::tempdir().unwrap();
        let devices = root.path().join("devices/platform/axi/1000120000.pcie/1f00000000.rp1");
        for (chip, dev) in [("pwmchip0", "1f0009c000.pwm"), ("pwmchip2", RP1_PWM0)] {
            std::fs::create_dir_all(devices.join(dev)).unwrap();
            let c = root.path().join("class/pwm").join(chip);
            std::fs::create_dir_all(&c).unwrap();
            std::os::unix::fs::symlink(devices.join(dev), c.join("device")).unwrap();
        }
        assert_eq!(find_rp1_pwm_chip(root.path()).unwrap(), 2);
        std::fs::remove_dir_all(root.path().join("class/pwm/pwmchip2")).unwrap();
        let e = find_rp1_pwm_chip(root.path()).unwrap_err().0;
        assert!(e.contains("pwmchip0 (1f0009c000.pwm)") && e.contains(RP1_PWM0), "{e}");
        assert_eq!(rp1_channel(18), Some(2));
        assert_eq!(rp1_channel(17), None);
    }
}
