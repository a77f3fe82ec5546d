//! Randomness for sensor noise: each image row draws from its own stream, a pure function of
//! (seed, frame, row), so rows render in parallel in any order and a frame is reproducible.

use std::sync::LazyLock;

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// SplitMix64: a full-period 64-bit mixer (Steele, Lea, Flood 2014).
#[inline]
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Bits of the stream a draw takes: one of 2^16 equally likely values.
const BITS: u32 = 16;

/// The standard normal's quantiles at the midpoints of 2^16 equally likely bins, scaled to
/// unit variance: a draw is an index into them (inverse transform sampling). The values are
/// 1.6e-5 apart near the mean and stop at 4.33 sigma, where the mass beyond is 1.5e-5 of the
/// draws; a pixel's noise (a few DN) is then rounded to whole DN, far coarser than either.
static QUANTILES: LazyLock<Vec<f32>> = LazyLock::new(|| {
    let n = 1usize << BITS;
    let z: Vec<f64> = (0..n)
        .map(|k| {
            let p = (k as f64 + 0.5) / n as f64;
            -std::f64::consts::SQRT_2 * statrs::function::erf::erfc_inv(2.0 * p)
        })
        .collect();
    let sd = (z.iter().map(|v| v * v).sum::<f64>() / n as f64).sqrt();
    z.iter().map(|v| (v / sd) as f32).collect()
});

/// Standard normal draws of one image row: four a 64-bit word of a ChaCha8 stream
/// (portable, unlike `SmallRng`). The ziggurat took one word and about 5 ns a draw, a fifth
/// of a one-ray frame; a lookup takes a quarter word and about 1 ns.
pub struct RowNormals {
    /// `QUANTILES`, looked up once per row rather than through the lazy static per draw.
    quantiles: &'static [f32],
    stream: ChaCha8Rng,
    bits: u64,
    left: u32,
}

impl RowNormals {
    /// The draws of row `y` of the frame keyed `key`.
    pub fn new(key: u64, y: usize) -> RowNormals {
        let seed = splitmix64(key ^ (y as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let quantiles = QUANTILES.as_slice();
        RowNormals { quantiles, stream: ChaCha8Rng::seed_from_u64(seed), bits: 0, left: 0 }
    }

    #[inline]
    pub fn draw(&mut self) -> f32 {
        if self.left == 0 {
            (self.bits, self.left) = (self.stream.next_u64(), u64::BITS / BITS);
        }
        let i = (self.bits & ((1 << BITS) - 1)) as usize;
        (self.bits, self.left) = (self.bits >> BITS, self.left - 1);
        self.quantiles[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_draw_reproducible_independent_standard_normals() {
        let row = |key, y| {
            let mut s = RowNormals::new(key, y);
            (0..200_000).map(|_| s.draw() as f64).collect::<Vec<_>>()
        };
        let (a, again, next, other) = (row(7, 3), row(7, 3), row(7, 4), row(8, 3));
        assert_eq!(a, again, "a row's draws are a pure function of (key, row)");
        let n = a.len() as f64;
        let mean = a.iter().sum::<f64>() / n;
        let var = a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.015, "{mean} {var}");
        // The normal's mass beyond 1, 2 and 3 sigma (binomial scatter at most 4 sigma).
        for (k, want) in [(1.0, 0.317_31), (2.0, 0.045_50), (3.0, 0.002_70)] {
            let tail = a.iter().filter(|x| x.abs() > k).count() as f64 / n;
            let sd = (want * (1.0 - want) / n).sqrt();
            assert!((tail - want).abs() < 4.0 * sd, "beyond {k} sigma: {tail}, want {want}");
        }
        // Neighbouring rows and frames are uncorrelated streams, not shifted copies; a draw
        // is not correlated with the next (the four of a word use disjoint bits).
        for b in [&next, &other, &a[1..].to_vec()] {
            let r = a.iter().zip(b.iter()).map(|(x, y)| x * y).sum::<f64>() / n;
            assert!(r.abs() < 0.01, "correlation {r}");
        }
    }

    #[test]
    fn the_quantiles_are_the_normals_at_unit_variance() {
        let q = &*QUANTILES;
        let n = q.len() as f64;
        let var = q.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / n;
        assert!((var - 1.0).abs() < 1e-6, "{var}");
        assert!(q.windows(2).all(|w| w[0] < w[1]), "increasing");
        // Symmetric, the median bin at 0 and the last at the 1 - 2^-17 quantile.
        assert!(q.iter().zip(q.iter().rev()).all(|(a, b)| (a + b).abs() < 1e-6));
        assert!((q[q.len() - 1] - 4.3249).abs() < 1e-3, "{}", q[q.len() - 1]);
    }
}
