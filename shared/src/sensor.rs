//! The simulated position sensor: y = p + w at each marker (or node), w ~ N(0, σ²I) per node (paper
//! section IV; "N(0, 0.02 I)" read as a covariance). The noise is one seeded, named ChaCha20
//! stream, so a run's measurements are the same on every repeat.

use crate::config::ConfigError;
use crate::cosserat::{RodState, V3};
use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, Normal};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};

/// The ChaCha stream of the measurement noise (streams of one seed are independent).
pub const MEASUREMENT_STREAM: u64 = 1;

pub struct PositionSensor {
    draws: Draws,
}

/// Where the sensor's noise comes from: drawn when it is needed, or ahead on a thread of its
/// own ([`PositionSensor::ahead`]). Either way it is the one stream, in the same order.
enum Draws {
    Inline {
        noise: Normal<f64>,
        rng: Box<ChaCha20Rng>,
    },
    Ahead(Ahead),
}

/// Draws of the stream, a batch at a time, made on a thread of its own: the buffer being
/// read, the full ones coming, the read ones going back. A fixed set of buffers goes round, so
/// nothing is allocated once the run has started.
struct Ahead {
    current: Vec<f64>,
    at: usize,
    full: Receiver<Vec<f64>>,
    read: SyncSender<Vec<f64>>,
}

/// Draws a batch: at 21 nodes (60 a tick) ≈ 550 ticks. Each batch handed back wakes the
/// drawing thread (a futex wake on the loop's thread), so batches are large: smaller ones make
/// the wakes a large part of a plant-only run (docs/decisions/0009-record-off-the-loop.md).
const AHEAD_BATCH: usize = 32768;
/// Batches in flight besides the one being read: how far ahead the thread may draw.
const AHEAD_BATCHES: usize = 4;

impl PositionSensor {
    /// A sensor with per-axis noise variance `noise_cov` (m²), seeded with `seed`.
    pub fn new(noise_cov: f64, seed: u64) -> Result<PositionSensor, ConfigError> {
        let noise = Normal::new(0.0, noise_cov.sqrt())
            .map_err(|e| ConfigError::new("sensor.noise_cov", e.to_string()))?;
        let mut rng = ChaCha20Rng::seed_from_u64(seed);
        rng.set_stream(MEASUREMENT_STREAM);
        Ok(PositionSensor {
            draws: Draws::Inline {
                noise,
                rng: Box::new(rng),
            },
        })
    }

    /// The same sensor, its noise drawn ahead on a thread of its own (the same values in the
    /// same order): the ziggurat and ChaCha20 are a large share of a plant-only run's loop
    /// thread (docs/decisions/0009-record-off-the-loop.md). The thread runs under the ordinary
    /// scheduler on any core, whatever its creator's; it ends when the sensor is dropped. A
    /// thread that cannot be started leaves the noise inline.
    pub fn ahead(self) -> PositionSensor {
        let Draws::Inline { noise, rng } = self.draws else {
            return self;
        };
        let (filled, full) = sync_channel::<Vec<f64>>(AHEAD_BATCHES);
        let (read, to_fill) = sync_channel::<Vec<f64>>(AHEAD_BATCHES + 1);
        for _ in 0..AHEAD_BATCHES {
            // the channel has room for every buffer: this neither blocks nor fails
            let _ = read.send(vec![0.0; AHEAD_BATCH]);
        }
        // the thread draws from a copy of the generator, which stays here should it not start
        let (noise_t, rng_t) = (noise, rng.clone());
        let started = std::thread::Builder::new()
            .name("sensor-noise".into())
            .spawn(move || {
                let mut rng = *rng_t;
                // not a real-time driver's SCHED_FIFO priority and pinned core, which a thread
                // inherits
                rodloop_telemetry::pinning::ordinary_scheduling();
                rodloop_telemetry::pinning::any_core();
                for mut batch in to_fill {
                    for x in batch.iter_mut() {
                        *x = noise_t.sample(&mut rng);
                    }
                    if filled.send(batch).is_err() {
                        break;
                    }
                }
            });
        match started {
            Ok(_) => PositionSensor {
                draws: Draws::Ahead(Ahead {
                    current: Vec::new(),
                    at: 0,
                    full,
                    read,
                }),
            },
            Err(_) => PositionSensor {
                draws: Draws::Inline { noise, rng },
            },
        }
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
        // the frame's draws at once when the batch being read holds them all (the same values
        // in the same order as one `draw` each, which costs a plant-only run a few per cent)
        if let Draws::Ahead(a) = &mut self.draws {
            if let Some(w) = a.current.get(a.at..a.at + 3 * y.len()) {
                for (yi, w) in y.iter_mut().zip(w.chunks_exact(3)) {
                    *yi += V3::new(w[0], w[1], w[2]);
                }
                a.at += 3 * y.len();
                return;
            }
        }
        for yi in y.iter_mut() {
            let w = V3::new(self.draw(), self.draw(), self.draw());
            *yi += w;
        }
    }

    /// The stream's next value.
    fn draw(&mut self) -> f64 {
        match &mut self.draws {
            Draws::Inline { noise, rng } => noise.sample(&mut **rng),
            Draws::Ahead(a) => {
                if a.at == a.current.len() {
                    let next = a.full.recv().unwrap_or_default();
                    let read = std::mem::replace(&mut a.current, next);
                    if !read.is_empty() {
                        // the thread is gone only if it panicked, and then `recv` says so next
                        let _ = a.read.send(read);
                    }
                    a.at = 0;
                }
                // a thread that stopped drawing (it cannot, short of a panic) gives NaN: the
                // measurement guard rejects it by name
                let x = a.current.get(a.at).copied().unwrap_or(f64::NAN);
                a.at += 1;
                x
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cosserat::Grid;
    use nalgebra::Matrix3;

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

    #[test]
    fn noise_drawn_ahead_is_the_stream_drawn_inline() {
        // the reference: the stream itself, drawn value by value
        let mut rng = ChaCha20Rng::seed_from_u64(5);
        rng.set_stream(MEASUREMENT_STREAM);
        let normal = Normal::new(0.0, 0.02f64.sqrt()).expect("valid");
        let mut ahead = PositionSensor::new(0.02, 5).expect("valid").ahead();
        assert!(matches!(ahead.draws, Draws::Ahead(_)));
        // frames of 7 and 20 markers in turn: their draws straddle the batches' ends, over
        // more batches than are in flight
        let mut drawn = 0;
        for frame in 0..(6 * AHEAD_BATCH / 40) {
            let mut y = vec![V3::zeros(); if frame % 2 == 0 { 7 } else { 20 }];
            ahead.perturb(&mut y);
            for yi in &y {
                for k in 0..3 {
                    assert_eq!(yi[k], normal.sample(&mut rng), "draw {drawn}");
                    drawn += 1;
                }
            }
        }
        assert!(drawn > 5 * AHEAD_BATCH, "{drawn}");
    }
}
