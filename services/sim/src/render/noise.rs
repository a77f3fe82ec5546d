//! Counter-based randomness for sensor noise: every pixel's draw is a pure function of
//! (seed, frame, pixel), so rows render in parallel in any order and a frame is reproducible.

/// SplitMix64: a full-period 64-bit mixer (Steele, Lea, Flood 2014).
#[inline]
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A standard normal draw for `key` (Box-Muller on two 32-bit uniforms from one hash).
#[inline]
pub fn normal(key: u64) -> f32 {
    let h = splitmix64(key);
    // Uniforms in (0, 1]: the +1 keeps ln away from zero.
    let u1 = ((h >> 32) as f32 + 1.0) / 4_294_967_296.0;
    let u2 = ((h & 0xFFFF_FFFF) as f32) / 4_294_967_296.0;
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_standard_normal() {
        let n = 200_000u64;
        let xs: Vec<f64> = (0..n).map(|k| normal(k * 7919) as f64).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.02, "{mean} {var}");
        let tail = xs.iter().filter(|x| x.abs() > 3.0).count() as f64 / n as f64;
        assert!((tail - 0.0027).abs() < 0.0008, "{tail}");
    }
}
