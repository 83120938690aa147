//! The plant as the run's *driver* (docs/driver.md): each tick it publishes what the sensor
//! sees (a [`Measurement`]) and, being a simulator, the ground truth (a [`Truth`]); then it takes
//! the tick's [`Command`] and advances the rod by one tick. Pure: blocks in, blocks out, so the
//! single-process run and the plant process call exactly this.

use crate::scenario;
use rodloop_shared::blocks::{Command, Header, Imu, Layout, Measurement, Truth};
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{AppliedLoads, Grid, V3};
use rodloop_shared::driver::{Driver, DriverError, DriverState};
use rodloop_shared::dynamics::Simulator;
use rodloop_shared::grids::{Interpolation, LoadMap};
use rodloop_shared::imu::{ImuSample, ImuSensor};
use rodloop_shared::sensor::PositionSensor;
use std::collections::VecDeque;

/// A frame taken and not yet delivered: its capture tick and the markers' noisy positions.
struct Frame {
    capture: u64,
    y: Vec<V3>,
}

/// The IMUs (`sensor.imus`): the sensor, its samples in flight (as late as the frames), spent
/// ones to reuse, and the IMUs' arclengths and layout.
struct Imus {
    sensor: ImuSensor,
    in_flight: VecDeque<ImuSample>,
    spare: Vec<ImuSample>,
    s: Vec<f64>,
    layout: Layout,
}

pub struct SimDriver {
    sim: Simulator,
    sensor: PositionSensor,
    imus: Option<Imus>,
    /// The markers: their arclengths and where they sit on the plant's grid.
    markers: Vec<f64>,
    at_markers: Interpolation,
    /// Frames in flight (`sensor.latency_ms`), oldest first, and spent ones to reuse: no
    /// allocation once the pipe is full.
    in_flight: VecDeque<Frame>,
    spare: Vec<Frame>,
    frame_every: u64,
    latency: u64,
    /// The command's loads on the controller's grid, and mapped onto the plant's.
    commanded: AppliedLoads,
    u: AppliedLoads,
    loads: LoadMap,
    /// The simulator holds the zero loads a tick without a command set (and nothing else has
    /// set loads since).
    unloaded: bool,
    tick: u64,
    dt: f64,
    layout: Layout,
    sensor_layout: Layout,
}

impl SimDriver {
    pub fn new(config: &Config) -> Result<SimDriver, ConfigError> {
        let sim = scenario::plant(config)?;
        let n = config.rod.nodes;
        let grid = Grid::new(config.rod.length, n);
        let model = config.model_rod();
        let model_grid = Grid::new(model.length, model.nodes);
        let markers = config.marker_arclengths();
        let (frame_every, latency) = (config.frame_every(), config.latency_ticks());
        // frames in flight at once: one per frame period within the latency, and the new one
        let pipe = (latency / frame_every + 2) as usize;
        let imus = ImuSensor::new(config, &grid)?.map(|sensor| {
            let pipe = (latency / sensor.every() + 2) as usize;
            let count = sensor.count();
            Imus {
                sensor,
                in_flight: VecDeque::with_capacity(pipe),
                spare: (0..pipe).map(|_| ImuSample::zeros(count)).collect(),
                s: config.sensor.imus.clone(),
                layout: Layout::imu(config),
            }
        });
        Ok(SimDriver {
            imus,
            sim,
            sensor: PositionSensor::new(config.sensor.noise_cov, config.sim.seed)?.ahead(),
            at_markers: Interpolation::at(&grid, &markers),
            in_flight: VecDeque::with_capacity(pipe),
            spare: (0..pipe)
                .map(|_| Frame {
                    capture: 0,
                    y: vec![V3::zeros(); markers.len()],
                })
                .collect(),
            markers,
            frame_every,
            latency,
            commanded: AppliedLoads::zeros(model.nodes),
            u: AppliedLoads::zeros(n),
            loads: LoadMap::new(&model_grid, &grid),
            unloaded: false,
            tick: 0,
            dt: config.sim.dt,
            layout: Layout::plant(config),
            sensor_layout: Layout::sensor(config),
        })
    }

    /// The tick the rod is at.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }

    /// The sensor at the current tick k (call once per tick): takes a frame if one is due
    /// (drawing its noise), and writes the frame that arrives at k, if one does — `false`
    /// when none arrives (nothing to publish).
    fn frame(&mut self, measurement: &mut Measurement) -> bool {
        let k = self.tick;
        self.sample_imus();
        if k.is_multiple_of(self.frame_every) {
            // a spare frame exists: at most `pipe` are in flight (see `new`)
            if let Some(mut frame) = self.spare.pop() {
                frame.capture = k;
                self.at_markers.positions(self.sim.state(), &mut frame.y);
                self.sensor.perturb(&mut frame.y);
                self.in_flight.push_back(frame);
            }
        }
        match self.in_flight.front() {
            Some(f) if f.capture + self.latency == k => {
                let header = self.sensor_layout.header_of(k, f.capture, self.dt);
                measurement.fill(header, &self.markers, &f.y);
                if let Some(f) = self.in_flight.pop_front() {
                    self.spare.push(f);
                }
                true
            }
            _ => false,
        }
    }

    /// The IMUs at the current tick k: the sample [`SimDriver::sample_imus`] took, if one
    /// arrives at k, into `out`.
    fn imu_frame(&mut self, out: &mut Imu) -> bool {
        let k = self.tick;
        let Some(imus) = self.imus.as_mut() else {
            return false;
        };
        match imus.in_flight.front() {
            Some(f) if f.capture + self.latency == k => {
                let header = imus.layout.header_of(k, f.capture, self.dt);
                out.fill(header, &imus.s, &f.w, &f.f);
                if let Some(f) = imus.in_flight.pop_front() {
                    imus.spare.push(f);
                }
                true
            }
            _ => false,
        }
    }

    /// The IMUs see tick k's state (each tick, from [`SimDriver::frame`]: the accelerometer
    /// differences the velocity), and take a sample if one is due.
    fn sample_imus(&mut self) {
        let k = self.tick;
        let Some(imus) = self.imus.as_mut() else {
            return;
        };
        // a spare sample exists: at most `pipe` are in flight (see `new`)
        let Some(mut sample) = imus.spare.pop() else {
            return;
        };
        if imus.sensor.tick(k, self.sim.state(), &mut sample) {
            imus.in_flight.push_back(sample);
        } else {
            imus.spare.push(sample);
        }
    }

    /// Truth_k of the current tick k.
    pub fn fill_truth(&self, truth: &mut Truth) {
        truth.fill(self.truth_header(), self.sim.state());
    }

    /// The header of Truth_k (its content: the simulator's state).
    pub fn truth_header(&self) -> Header {
        self.layout.header(self.tick, self.dt)
    }

    /// x_{k+1} = step(x_k, u_k) with the command's densities mapped onto the plant's grid;
    /// `None` applies no loads (no controller in the run).
    fn step(&mut self, command: Option<&Command>) -> Result<(), DriverError> {
        match command {
            Some(c) => {
                c.loads(&mut self.commanded);
                self.loads.apply(&self.commanded, &mut self.u);
                self.sim.set_applied(&self.u);
                self.unloaded = false;
            }
            // the zero loads again would give the simulator the same loads, bit for bit, and in
            // a run without a controller clearing, copying and integrating them over the nodes
            // each tick is a large share of the loop's thread
            // (docs/decisions/0009-record-off-the-loop.md)
            None if self.unloaded => {}
            None => {
                self.u.clear();
                self.sim.set_applied(&self.u);
                self.unloaded = true;
            }
        }
        self.sim.step();
        self.tick += 1;
        if !self.sim.state().is_finite() {
            return Err(DriverError::Diverged {
                tick: self.tick,
                time: self.sim.time(),
            });
        }
        Ok(())
    }
}

/// The simulator answers for the tick it is at: `k` is always its own tick.
impl Driver for SimDriver {
    fn measure(&mut self, _k: u64, out: &mut Measurement) -> Result<bool, DriverError> {
        Ok(self.frame(out))
    }
    fn imu(&mut self, _k: u64, out: &mut Imu) -> Result<bool, DriverError> {
        Ok(self.imu_frame(out))
    }
    fn truth(&mut self, _k: u64, out: &mut Truth) -> Result<(), DriverError> {
        self.fill_truth(out);
        Ok(())
    }
    fn apply(&mut self, command: Option<&Command>) -> Result<(), DriverError> {
        self.step(command)
    }
    /// Tick k's frame is of the state that applying u_{k−1} made.
    fn measures_ahead(&self) -> bool {
        true
    }
    /// The tick the rod is at and its tip (how the safe command left it).
    fn state(&self) -> Option<DriverState> {
        let tip = self.sim.tip();
        Some(DriverState {
            tick: self.tick,
            tip: [tip.x, tip.y, tip.z],
        })
    }
}
