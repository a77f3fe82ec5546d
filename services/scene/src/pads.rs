//! A marker's flat pad on the body.

use nalgebra::Vector3;

/// A flat square pad carrying one marker. `u` and `v` are the marker image's x (right) and y
/// (down) directions as seen looking at the pad against its normal, so `u x v = -normal`.
#[derive(Debug, Clone, PartialEq)]
pub struct Pad {
    pub marker_id: u32,
    pub center: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub u: Vector3<f64>,
    pub v: Vector3<f64>,
    /// Side of the black marker square (m).
    pub marker_side: f64,
    /// Side of the whole pad, quiet zone included (m).
    pub pad_side: f64,
}

impl Pad {
    /// Marker corners in OpenCV's order: top-left, top-right, bottom-right, bottom-left.
    pub fn corners(&self) -> [Vector3<f64>; 4] {
        let h = self.marker_side / 2.0;
        [
            self.center - h * self.u - h * self.v,
            self.center + h * self.u - h * self.v,
            self.center + h * self.u + h * self.v,
            self.center - h * self.u + h * self.v,
        ]
    }

    /// Pad-plane coordinates (along u, along v) of a point on the plane, origin at the centre.
    pub fn local(&self, x: &Vector3<f64>) -> (f64, f64) {
        let d = x - self.center;
        (d.dot(&self.u), d.dot(&self.v))
    }

    /// Ray parameter of the hit on the pad's front face, if the ray hits inside the pad.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        let denom = dir.dot(&self.normal);
        if denom >= 0.0 {
            return None; // parallel, or hitting the back face
        }
        let t = (self.center - origin).dot(&self.normal) / denom;
        if t <= 0.0 {
            return None;
        }
        let (a, b) = self.local(&(origin + t * dir));
        let h = self.pad_side / 2.0;
        (a.abs() <= h && b.abs() <= h).then_some(t)
    }
}
