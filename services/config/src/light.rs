//! A light setting: what the sweep sets, the stage command carries and run.csv records.

/// One setting of the LED panel: its duty cycle and where the hand-set arm puts it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Duty cycle in [0, 1].
    pub level: f64,
    /// The arm's protractor azimuth from the rail axis, about up (rad).
    pub arm_rad: f64,
    /// Elevation above the horizontal plane through the turntable's pivot (rad).
    pub elevation_rad: f64,
}

impl Light {
    /// The same arm setting: no one needs to walk to the protractor between the two.
    pub fn same_arm(&self, other: &Light) -> bool {
        self.arm_rad == other.arm_rad && self.elevation_rad == other.elevation_rad
    }
}
