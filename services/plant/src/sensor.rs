//! The simulated position sensor: y = p + w at each marker (or node), w ~ N(0, σ²I) per node (paper
//! section IV; "N(0, 0.02 I)" read as a covariance). The noise is one seeded, named ChaCha20
//! stream, so a run's measurements are the same on every repeat.

use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, Normal};
use rodloop_shared::config::ConfigError;
use rodloop_shared::cosserat::{RodState, V3};

/// The ChaCha stream of the measurement noise (streams of one seed are independent).
pub const MEASUREMENT_STREAM: u64 = 1;

pub struct PositionSensor {
    noise: Normal<f64>,
    rng: ChaCha20Rng,
}

impl PositionSensor {
    /// A sensor with per-axis noise variance `noise_cov` (m²), seeded with `seed`.
    pub fn new(noise_cov: f64, seed: u64) -> Result<PositionSensor, ConfigError> {
        let noise = Normal::new(0.0, noise_cov.sqrt())
            .map_err(|e| ConfigError::new("sensor.noise_cov", e.to_string()))?;
        let mut rng = ChaCha20Rng::seed_from_u64(seed);
        rng.set_stream(MEASUREMENT_STREAM);
        Ok(PositionSensor { noise, rng })
    }

    /// Noisy positions of every node of `truth` into `y`. No allocation.
    pub fn measure(&mut self, truth: &RodState, y: &mut [V3]) {
        for (i, yi) in y.iter_mut().enumerate() {
            *yi = truth.position(i);
        }
        self.perturb(y);
    }

    /// Adds the noise to true positions `y`, x, y, z of each in turn. No allocation.
    pub fn perturb(&mut self, y: &mut [V3]) {
        for yi in y.iter_mut() {
            let mut sample = || self.noise.sample(&mut self.rng);
            let w = V3::new(sample(), sample(), sample());
            *yi += w;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;
    use rodloop_shared::cosserat::Grid;

    #[test]
    fn noise_has_the_configured_variance_and_repeats_with_the_seed() {
        let grid = Grid::new(0.5, 21);
        let x = RodState::straight(&grid, &V3::zeros(), &Matrix3::identity());
        let (mut a, mut b) = (
            PositionSensor::new(0.02, 7).expect("valid"),
            PositionSensor::new(0.02, 7).expect("valid"),
        );
        let (mut ya, mut yb) = (vec![V3::zeros(); 21], vec![V3::zeros(); 21]);
        let (mut sum, mut count) = (0.0, 0);
        for _ in 0..2000 {
            a.measure(&x, &mut ya);
            b.measure(&x, &mut yb);
            assert_eq!(ya, yb);
            for i in 0..21 {
                let w = ya[i] - x.position(i);
                sum += w.norm_squared();
                count += 3;
            }
        }
        let var = sum / count as f64;
        // 126 000 samples: the variance estimate's relative spread is √(2/n) ≈ 0.4 %
        assert!((var / 0.02 - 1.0).abs() < 0.02, "{var}");
        assert!(PositionSensor::new(-1.0, 0).is_err());
    }
}
