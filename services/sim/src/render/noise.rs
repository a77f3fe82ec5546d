//! Randomness for sensor noise: each image row draws from its own stream, a pure function of
//! (seed, frame, row), so rows render in parallel in any order and a frame is reproducible.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// SplitMix64: a full-period 64-bit mixer (Steele, Lea, Flood 2014).
#[inline]
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The stream of row `y` of the frame keyed `key`. ChaCha8 (portable, unlike `SmallRng`)
/// drawn through rand_distr's ziggurat: a draw costs a few nanoseconds where a per-pixel
/// Box-Muller's logarithm and cosine took a quarter of a one-ray frame.
pub fn row_stream(key: u64, y: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix64(key ^ (y as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand_distr::StandardNormal;

    #[test]
    fn rows_draw_reproducible_independent_standard_normals() {
        let row = |key, y| {
            let mut s = row_stream(key, y);
            (0..50_000).map(|_| s.sample::<f32, _>(StandardNormal) as f64).collect::<Vec<_>>()
        };
        let (a, again, next, other) = (row(7, 3), row(7, 3), row(7, 4), row(8, 3));
        assert_eq!(a, again, "a row's draws are a pure function of (key, row)");
        let n = a.len() as f64;
        let mean = a.iter().sum::<f64>() / n;
        let var = a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.02 && (var - 1.0).abs() < 0.03, "{mean} {var}");
        let tail = a.iter().filter(|x| x.abs() > 3.0).count() as f64 / n;
        assert!((tail - 0.0027).abs() < 0.0012, "{tail}");
        // Neighbouring rows and frames are uncorrelated streams, not shifted copies.
        for b in [&next, &other] {
            let r = a.iter().zip(b.iter()).map(|(x, y)| x * y).sum::<f64>() / n;
            assert!(r.abs() < 0.02, "correlation {r}");
        }
    }
}
