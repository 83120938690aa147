//! Run configuration: TOML file plus `--set KEY=VALUE` overrides, the paper's values as defaults
//! (Zheng & Lin, section V: L = 0.5 m, r = 0.02 m, ρ = 2000 kg/m³, E = 0.03 GPa, G = 0.01 GPa,
//! ds = 0.025 m, dt = 2e-4 s).
//!
//! Every key is checked against the default tree before anything runs: an unknown key, a value of
//! the wrong type or out of range is one [`ConfigError`] that names the key and what is accepted.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// Largest node count a run accepts: blocks on the wire are sized for at most this many nodes.
pub const MAX_NODES: usize = 161;

/// Largest number of integrator sub-steps per control tick `sim.max_substeps` may ask for.
pub const SUBSTEP_LIMIT: u32 = 1000;

/// `safety.max_force`'s default, N/m: about ten times the largest force density the controller
/// commands in the default scenario (28.3 N/m, at tick 3 near the base, gravity's 24.7 N/m
/// among it) and in the paper's (`control.law = "paper"`: 29 458 N/m at the tip, where the
/// estimate's internal loads feed forward its noise; above 1e4 N/m in 5690 of its 50 000 ticks),
/// rounded.
pub const MAX_FORCE_DEFAULT: f64 = 3e5;

/// `safety.max_moment`'s default, N·m/m: as for [`MAX_FORCE_DEFAULT`] (5.92 N·m/m in the
/// default scenario, 15.5 in the paper's).
pub const MAX_MOMENT_DEFAULT: f64 = 150.0;

/// A numeric key's accepted values: finite, from `lo` to `hi` (`lo` itself excluded when
/// `above`), every component of an array alike. Every number of a configuration is one of
/// [`RANGES`] (or of [`OWN_RULE`]), checked on the configuration's tree before it is read into a
/// [`Config`]: no value reaches an allocation, a loop bound, a name or a run's arithmetic
/// unbounded. The bounds are wide for a soft arm (millimetres to 100 m long, a gel to diamond)
/// and every shipped and tested configuration sits well inside them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    pub key: &'static str,
    pub lo: f64,
    pub hi: f64,
    /// `lo` itself is not accepted ("more than 0").
    pub above: bool,
    /// The unit, as the reference and the error line show it ("" for a count).
    pub unit: &'static str,
}

const fn within(key: &'static str, lo: f64, hi: f64, unit: &'static str) -> Range {
    Range {
        key,
        lo,
        hi,
        above: false,
        unit,
    }
}

const fn above(key: &'static str, lo: f64, hi: f64, unit: &'static str) -> Range {
    Range {
        key,
        lo,
        hi,
        above: true,
        unit,
    }
}

/// The numeric keys whose values a rule of their own bounds: `sim.seed` (any integer ≥ 0 that
/// TOML writes is a seed), `sensor.markers` (a count to [`MAX_NODES`], or arclengths on the
/// arm) and `sensor.imus` (up to [`MAX_IMUS`] arclengths on the arm).
pub const OWN_RULE: [&str; 3] = ["sim.seed", "sensor.markers", "sensor.imus"];

/// Every numeric key's range, in the configuration's order.
pub const RANGES: &[Range] = &[
    within("rod.length", 1e-3, 100.0, "m"),
    within("rod.radius", 1e-5, 10.0, "m"),
    within("rod.density", 1.0, 1e5, "kg/m³"),
    within("rod.youngs_modulus", 100.0, 1e12, "Pa"),
    within("rod.shear_modulus", 100.0, 1e12, "Pa"),
    within("rod.nodes", 3.0, MAX_NODES as f64, ""),
    within("rod.damping", 0.0, 1e4, "1/s"),
    within("sim.dt", 1e-9, 0.1, "s"),
    above("sim.duration", 0.0, 1e6, "s"),
    within("sim.gravity", -1000.0, 1000.0, "m/s²"),
    within("sim.max_substeps", 1.0, SUBSTEP_LIMIT as f64, ""),
    within("sim.initial_curvature", -1000.0, 1000.0, "1/m"),
    within("sim.initial_spin", -1000.0, 1000.0, "rad/s"),
    within("sim.disturbance_force", 0.0, 1e6, "N/m per √Hz"),
    within("sim.disturbance_moment", 0.0, 1e6, "N·m/m per √Hz"),
    within("sim.disturbance_time_constant", 0.0, 1e6, "s"),
    above("control.k_p", 0.0, 1e6, "1/s²"),
    above("control.k_v", 0.0, 1e6, "1/s"),
    above("control.k_R", 0.0, 1e6, "1/s²"),
    above("control.k_w", 0.0, 1e6, "1/s"),
    within("control.amplitude", -1000.0, 1000.0, "1/m"),
    within("control.period", 1e-3, 1e6, "s"),
    within("control.offset", -1000.0, 1000.0, "1/m"),
    within("control.phase", -1000.0, 1000.0, "rad"),
    within("sensor.noise_cov", 1e-12, 100.0, "m²"),
    within("sensor.rate_hz", 0.0, 1e7, "Hz"),
    within("sensor.latency_ms", 0.0, 1e4, "ms"),
    within("sensor.imu_rate_hz", 0.0, 1e7, "Hz"),
    above("sensor.gyro_noise", 0.0, 100.0, "rad/s/√Hz"),
    above("sensor.accel_noise", 0.0, 1000.0, "m/s²/√Hz"),
    within("sensor.gyro_bias_walk", 0.0, 100.0, "rad/s²/√Hz"),
    within("estimator.nodes", 3.0, MAX_NODES as f64, ""),
    within("estimator.rod.length", 1e-3, 100.0, "m"),
    within("estimator.rod.radius", 1e-5, 10.0, "m"),
    within("estimator.rod.density", 1.0, 1e5, "kg/m³"),
    within("estimator.rod.youngs_modulus", 100.0, 1e12, "Pa"),
    within("estimator.rod.shear_modulus", 100.0, 1e12, "Pa"),
    within("estimator.rod.damping", 0.0, 1e4, "1/s"),
    within("estimator.process_noise_v", 0.0, 1e4, "m²/s³"),
    within("estimator.process_noise_w", 0.0, 1e4, "rad²/s³"),
    within("estimator.initial_std_p", 1e-12, 1000.0, "m"),
    within("estimator.initial_std_eta", 1e-12, 10.0, "rad"),
    within("estimator.initial_std_v", 1e-12, 1000.0, "m/s"),
    within("estimator.initial_std_w", 1e-12, 1000.0, "rad/s"),
    within("estimator.catch_up_ticks", 0.0, 1e6, "ticks"),
    within("estimator.gain_delay", 0.0, 1000.0, "ticks"),
    within("estimator.gain_every", 1.0, 1000.0, "ticks"),
    within("estimator.covariance_substeps", 0.0, 16.0, ""),
    within("estimator.covariance_core", 0.0, MAX_CPU as f64, "a CPU"),
    within("estimator.covariance_nodes", 0.0, MAX_NODES as f64, ""),
    within("output.tip_every", 1.0, 1e9, "ticks"),
    above("output.flush_ms", 0.0, 100.0, "simulated ms"),
    within("output.record_every", 1.0, 1e9, "ticks"),
    within("output.view_hz", 1e-3, 1e7, "Hz"),
    within("services.critical_core", 0.0, MAX_CPU as f64, "a CPU"),
    within("safety.peer_deadline_ms", 1.0, 3.6e6, "ms"),
    within("safety.hold_ms", 0.0, 3.6e6, "simulated ms"),
    within("safety.max_rejections", 1.0, 1e6, ""),
    above("safety.max_position_jump", 0.0, 1000.0, "m per tick"),
    above("safety.max_force", 0.0, 1e12, "N/m"),
    above("safety.max_moment", 0.0, 1e12, "N·m/m"),
    within("link.wait_s", 0.0, 3600.0, "s"),
    within("link.delay_ticks", 0.0, 64.0, "ticks"),
    within("ros.rate_hz", 0.1, 1000.0, "Hz"),
    within("ros.domain_id", 0.0, 232.0, ""),
];

/// The highest CPU number a core key takes (Linux's `CPU_SETSIZE` is 1024).
pub const MAX_CPU: u64 = 1023;

/// The most IMUs `sensor.imus` takes.
pub const MAX_IMUS: usize = 16;

/// A number as the error lines and the reference write it: short (`1e300`, not its 301 digits).
pub fn shown_number(x: f64) -> String {
    if x.is_nan() {
        "NaN".to_string()
    } else if x != 0.0 && (x.abs() >= 1e6 || x.abs() < 1e-4) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

impl Range {
    /// Whether `x` is accepted.
    pub fn admits(&self, x: f64) -> bool {
        x.is_finite() && x <= self.hi && (x > self.lo || (!self.above && x == self.lo))
    }

    /// What is accepted, e.g. "1e-3 to 100 (m)" or "more than 0, at most 1e6 (s)".
    pub fn describe(&self) -> String {
        let (lo, hi) = (shown_number(self.lo), shown_number(self.hi));
        let range = match self.above {
            true => format!("more than {lo}, at most {hi}"),
            false => format!("{lo} to {hi}"),
        };
        match self.unit {
            "" => range,
            unit => format!("{range} ({unit})"),
        }
    }

    /// The range of `key`, if it has one.
    pub fn of(key: &str) -> Option<&'static Range> {
        RANGES.iter().find(|r| r.key == key)
    }

    /// The value `tree` (a configuration as TOML) holds at this range's key in range: each
    /// number, or each component of an array of numbers.
    fn check(&self, tree: &toml::Value) -> Result<(), ConfigError> {
        let Some(value) = self.key.split('.').try_fold(tree, |v, part| v.get(part)) else {
            return Ok(());
        };
        let number = |v: &toml::Value| match v {
            toml::Value::Float(x) => Some(*x),
            toml::Value::Integer(i) => Some(*i as f64),
            _ => None,
        };
        let bad = match value {
            toml::Value::Array(items) => items
                .iter()
                .filter_map(number)
                .find(|x| !self.admits(*x))
                .map(|x| (x, true)),
            v => number(v).filter(|x| !self.admits(*x)).map(|x| (x, false)),
        };
        match bad {
            None => Ok(()),
            Some((x, component)) => {
                let what = match (x.is_finite(), component) {
                    (true, false) => format!("= {} is out of range", shown_number(x)),
                    (false, false) => format!("= {} is not a finite number", shown_number(x)),
                    (true, true) => format!("has the component {} out of range", shown_number(x)),
                    (false, true) => {
                        format!("has the component {}, not a finite number", shown_number(x))
                    }
                };
                let each = if component { "each component " } else { "" };
                Err(ConfigError::new(
                    self.key,
                    format!("{what}; accepted: {each}{}", self.describe()),
                ))
            }
        }
    }
}

/// Every number of `tree` (a configuration as TOML) in its key's range ([`RANGES`]).
fn check_ranges(tree: &toml::Value) -> Result<(), ConfigError> {
    RANGES.iter().try_for_each(|r| r.check(tree))
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub rod: RodConfig,
    pub sim: SimConfig,
    pub control: ControlConfig,
    pub sensor: SensorConfig,
    pub estimator: EstimatorConfig,
    pub output: OutputConfig,
    pub services: ServicesConfig,
    pub safety: SafetyConfig,
    pub link: LinkConfig,
    pub ros: RosConfig,
}

/// The rod: geometry, material, discretization (paper, section II and V).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RodConfig {
    /// Undeformed length L, m.
    pub length: f64,
    /// Radius r of the circular cross-section, m.
    pub radius: f64,
    /// Density ρ, kg/m³.
    pub density: f64,
    /// Young's modulus E, Pa.
    pub youngs_modulus: f64,
    /// Shear modulus G, Pa.
    pub shear_modulus: f64,
    /// Number of grid nodes including the clamped base; ds = L/(nodes-1).
    pub nodes: usize,
    /// Viscous damping rate, 1/s: force density -damping·ρA·v, moment density -damping·ρJ·ω.
    pub damping: f64,
    /// The grid's lumped inertia corrected to the continuum's: mass and rotational inertia per
    /// length (not the weight) times the factor that gives this grid the continuous rod's
    /// lowest bending frequency ([`crate::dynamics::continuum_inertia_factor`]: 0.9987 at 21
    /// nodes, whose lumped masses make the first mode that much heavier; its statics are the
    /// continuum's already). Off (the default): the paper's discretization.
    pub continuum_inertia: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Control tick, s. The simulator sub-steps inside a tick as stability requires.
    pub dt: f64,
    /// Simulated duration, s; the run takes round(duration/dt) ticks.
    pub duration: f64,
    /// Seed of every noise stream of the run.
    pub seed: u64,
    /// Gravitational acceleration in the global frame, m/s² (the rod lies along +z at rest).
    pub gravity: [f64; 3],
    /// Most integrator sub-steps per tick the run may use; a dt that needs more is refused.
    pub max_substeps: u32,
    /// Body-frame curvature κ of the arm at t = 0, 1/m: the plant starts as the arc
    /// R(s) = exp(s κ^) from its clamped base, inextensible and unsheared
    /// ([`crate::rod_state::RodState::arc`]). The estimator still starts from what it believes
    /// (straight, at rest; `estimator.initial_std_*`).
    pub initial_curvature: [f64; 3],
    /// Angular velocity of the arm at t = 0 in the global frame, rad/s: the plant starts
    /// rotating rigidly about its base, v = spin × p, body ω = Rᵀ spin (the clamped base node
    /// itself at rest).
    pub initial_spin: [f64; 3],
    /// σ_f, N/m per √Hz: on every free node of the plant, a force per unit length whose
    /// components are independent, white (or Ornstein–Uhlenbeck) of intensity σ_f² at low
    /// frequencies (`crate::disturbance`). 0 (the default): none, the paper's scenario.
    pub disturbance_force: f64,
    /// σ_l, N·m/m per √Hz: the same for a moment per unit length (global frame).
    pub disturbance_moment: f64,
    /// τ, s: 0 (the default) draws the disturbance white, a value a tick; τ > 0 makes it
    /// an Ornstein–Uhlenbeck process of time constant τ with the same low-frequency density.
    pub disturbance_time_constant: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    pub enabled: bool,
    /// Where eq. (11)'s internal loads come from: "reference" (the desired trajectory's states)
    /// or "paper" (the estimate, as the paper writes it). The feedback terms (16)–(17) are on the
    /// estimate either way.
    pub law: ControlLaw,
    /// Position gain k_p, 1/s² (paper: 1).
    pub k_p: f64,
    /// Velocity gain k_v, 1/s (paper: 2).
    pub k_v: f64,
    /// Rotation gain k_R, 1/s² (paper: 1).
    #[serde(rename = "k_R")]
    pub k_r: f64,
    /// Angular-velocity gain k_ω, 1/s (paper: 2).
    pub k_w: f64,
    /// Desired motion: "swing" (curvature swinging sinusoidally) or "setpoint" (constant).
    pub trajectory: TrajectoryShape,
    /// Curvature along the arm: "tapered" (straight at the free tip) or "uniform" (an arc).
    pub profile: CurvatureProfile,
    /// Curvature swing amplitude, 1/m.
    pub amplitude: f64,
    /// Swing period, s.
    pub period: f64,
    /// Constant curvature added to the swing, 1/m.
    pub offset: f64,
    /// Phase of the swing at t = 0, rad: κ(t) = offset + amplitude·sin(2πt/period + phase).
    /// π/2 starts the desired arm at rest at the end of its swing.
    pub phase: f64,
}

/// The position sensor: markers on the arm that a camera or tracker sees, with the noise the
/// simulator adds to their true positions, at its frame rate and latency.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Measurement noise covariance per axis, m² (the paper's "N(0, 0.02 I)" read as a
    /// covariance); also the estimator's R.
    pub noise_cov: f64,
    /// Where the markers sit: a count M (evenly spaced, the last at the tip: s = mL/M), a list
    /// of arclengths in m, or 0 (the default): one at each free node of the estimator's grid.
    pub markers: Markers,
    /// Frames per second; 0 (the default): one every tick (1/sim.dt). Otherwise a divisor of
    /// 1/sim.dt (a camera: 100–500).
    pub rate_hz: f64,
    /// A frame taken at tick k arrives at tick k + round(latency_ms/(1000 sim.dt)), ms.
    pub latency_ms: f64,
    /// Arclengths of the arm's IMUs, m (none by default): each measures its section's
    /// body-frame angular velocity and specific force ([`crate::imu`]).
    pub imus: Vec<f64>,
    /// IMU samples per second; 0: one every tick. A divisor of 1/sim.dt and a multiple of
    /// `rate_hz` (a marker frame's capture is an IMU sample's).
    pub imu_rate_hz: f64,
    /// The gyros' white-noise density, rad/s/√Hz (discrete std σ·√imu_rate_hz).
    pub gyro_noise: f64,
    /// The accelerometers' white-noise density, m/s²/√Hz.
    pub accel_noise: f64,
    /// The gyros' bias random walk, rad/s²/√Hz; 0 (the default): no bias.
    pub gyro_bias_walk: f64,
}

/// `sensor.markers`: a count or the arclengths.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Markers {
    Count(u64),
    At(Vec<f64>),
}

/// What the estimator believes the arm is (defaults: the plant's `rod.*`; a key not given
/// follows the plant's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelRodConfig {
    pub length: f64,
    pub radius: f64,
    pub density: f64,
    pub youngs_modulus: f64,
    pub shear_modulus: f64,
    pub damping: f64,
    /// See [`RodConfig::continuum_inertia`]: a model on a grid coarser than the arm's
    /// resolution (a real arm's is the continuum's) is that much too slow without it. Given as
    /// true, false or "auto" (the default, resolved by [`Config::load`]): the plant's own
    /// choice when the model's grid is the plant's (the same nodes and length: the model is the
    /// simulator's own discretization), the continuum's (true) otherwise.
    pub continuum_inertia: bool,
}

impl ModelRodConfig {
    /// The keys of `rod.*` this mirrors (each `estimator.rod.K` not given takes `rod.K`).
    const KEYS: [&'static str; 7] = [
        "length",
        "radius",
        "density",
        "youngs_modulus",
        "shear_modulus",
        "damping",
        "continuum_inertia",
    ];

    fn of(rod: &RodConfig) -> ModelRodConfig {
        ModelRodConfig {
            length: rod.length,
            radius: rod.radius,
            density: rod.density,
            youngs_modulus: rod.youngs_modulus,
            shear_modulus: rod.shear_modulus,
            damping: rod.damping,
            continuum_inertia: rod.continuum_inertia,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    pub enabled: bool,
    /// Nodes of the estimator's own grid, base included (the controller works on it too; the
    /// plant's `rod.nodes` is the plant's alone).
    pub nodes: usize,
    /// The estimator's model of the arm.
    pub rod: ModelRodConfig,
    /// White acceleration noise density on v, m²/s³ (paper: 0).
    pub process_noise_v: f64,
    /// White angular-acceleration noise density on ω, rad²/s³ (paper: 0).
    pub process_noise_w: f64,
    /// The initial covariance's form: "smooth" (the arm's shape is what is uncertain, as an
    /// arc's is: edge curvatures a random walk along s, the node rotations their sums reaching
    /// `initial_std_eta` at the tip, the rates alike reaching `initial_std_w`, positions and
    /// velocities following from them as for an inextensible, unsheared rod), "shape" (the same
    /// with the node rotations and rates the random walk) or "nodes" (every node's p, η, v, ω
    /// independent).
    pub initial_prior: InitialPrior,
    /// Initial standard deviation of the position estimate, m (with the shape priors: of its
    /// stretch and shear part only, at 0.1 % of this).
    pub initial_std_p: f64,
    /// Initial standard deviation of the rotation estimate (δη), rad.
    pub initial_std_eta: f64,
    /// Initial standard deviation of the velocity estimate, m/s.
    pub initial_std_v: f64,
    /// Initial standard deviation of the angular-velocity estimate, rad/s.
    pub initial_std_w: f64,
    /// Late frames (`sensor.latency_ms` > 0): the ticks over which a frame's stepping forward
    /// from its capture to its arrival is spread, off the loop's critical path; the corrected
    /// estimate replaces the live one this many ticks after the frame arrives (at most the
    /// frames' interval). 0: all of it on the critical path at the frame's arrival.
    pub catch_up_ticks: u64,
    /// 0: the covariance update runs on the critical path before each correction. d ≥ 1: on a
    /// thread of its own; tick k uses the gain made for tick k − d + 1 (1: the same filter).
    pub gain_delay: u64,
    /// k: the covariance takes a measurement update (and makes a new gain) every k ticks; the
    /// ticks between are corrected with the last gain (1: every tick, the exact filter).
    pub gain_every: u64,
    /// Sub-steps per tick of the covariance's transition (the linearized kick–drift–kick);
    /// 0: the fewest whose step is below the stability limit 2/ω_max (1 at 21 nodes, where the
    /// plant, keeping a safety factor, takes 2).
    pub covariance_substeps: u64,
    /// The CPU the covariance thread is pinned to.
    pub covariance_core: u64,
    /// The covariance's form: "dense" (the full covariance; between refreshes a chain of
    /// explicit sub-steps) or "sparse" (a reduced error subspace of `covariance_nodes` control
    /// nodes, the gain prolonged to every node, one implicit Crank–Nicolson step between
    /// refreshes; needs `gain_delay` ≥ 1).
    pub covariance: CovarianceStructure,
    /// The control nodes of the "sparse" covariance, the base among them (0: 70 % of the
    /// nodes, at most 16; at most `rod.nodes`).
    pub covariance_nodes: u64,
    /// "fixed": the model's bending stiffness and density are `estimator.rod`'s; "estimated":
    /// the filter estimates both, as scales of `estimator.rod`'s, from the innovations
    /// (a recursive prediction-error method; `rodloop-estimator`'s `material`).
    pub material: MaterialModel,
}

/// Which process holds the driver role (docs/driver.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServicesConfig {
    /// "sim" (the simulator), "replay" (plays `services.record` back) or the path of an
    /// executable that speaks the driver contract.
    pub driver: DriverProcess,
    /// The `run.mcap` the replay driver plays.
    pub record: String,
    /// The CPU of the critical path: driver, estimator (its state update) and controller.
    pub critical_core: u64,
    /// With `--realtime`, what the driver's clock does after a command came after its tick
    /// (an overrun, or a stall of the host): "skip" — the periods it ran into are missed and
    /// counted, and the next tick starts in the first period still ahead (a real-time loop's
    /// overrun handling: the arm's time goes on, the missed periods are not made up), or
    /// "catch_up" — the clock stays, and the ticks behind it start at once until the loop is
    /// back on it (every one of them late).
    pub overrun: Overrun,
    /// Whether the driver publishes `Truth` (the arm's actual state). The simulator and a
    /// replay of a simulated run can; a real arm cannot: with `false` the driver publishes
    /// measurements only, and the recorder measures the tracking against the estimate and
    /// records no estimation errors (there is nothing to compare the estimate with).
    pub truth: bool,
    /// With `--realtime`, whether the launcher keeps every core from halting between ticks: a
    /// thread per core spins under SCHED_IDLE (preempted at once by any other thread), so that
    /// on a virtual machine the loop's wake-ups do not wait for the hypervisor to run a halted
    /// vCPU again (the kernel's `idle=poll`, done from user space). Costs power, not the run's
    /// time. Off by default: it helps on a busy host and hurts on a quiet one
    /// (docs/decisions/0010-realtime-clock.md).
    pub idle_poll: bool,
    /// The roles this host runs: all three (the default), or some, the others on the host
    /// `[link]` reaches — e.g. `["driver"]` on the arm's computer and `["estimator",
    /// "controller"]` on a workstation, each running the same configuration
    /// (docs/two-hosts.md).
    pub here: Vec<Role>,
}

/// A role of the loop, as `services.here` names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Driver,
    Estimator,
    Controller,
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Role {
    pub const ALL: [Role; 3] = [Role::Driver, Role::Estimator, Role::Controller];

    pub fn name(self) -> &'static str {
        match self {
            Role::Driver => "driver",
            Role::Estimator => "estimator",
            Role::Controller => "controller",
        }
    }
}

/// `[link]`: the other host of a run split across two (`services.here`), reached over Zenoh
/// (docs/two-hosts.md). Unused when every role runs here.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// The run's name on the network: its blocks travel on the keys `rodloop/<run>/<topic>`.
    /// Both hosts give the same; two runs on one network give two.
    pub run: String,
    /// This host's name in the other host's lines ("": the host name the kernel gives).
    pub host: String,
    /// Zenoh endpoints this host listens on for the other, e.g. `["tcp/0.0.0.0:7450"]`.
    pub listen: Vec<String>,
    /// Zenoh endpoints of the other host, e.g. `["tcp/arm-pc.local:7450"]`.
    pub connect: Vec<String>,
    /// How long a host waits at the start for the other, s (the two are started by hand).
    pub wait_s: f64,
    /// Whether the link also looks for its peer by UDP multicast (Zenoh's scouting): off, the
    /// endpoints above are all it uses.
    pub multicast: bool,
    /// The ticks between a command's computation and its application: the driver applies at
    /// tick k the command of tick k − delay_ticks (none before), and the controller computes it
    /// for that tick, on the arm its model predicts from the estimate over the delay. A split
    /// `--realtime` run whose hops do not fit one tick takes 1 or 2; a run on one host may take it
    /// too (to compare).
    pub delay_ticks: u64,
}

/// `[ros]`: the arm on ROS 2 topics (`rodloop role ros`, docs/ros2.md): the run's state in
/// rmw_zenoh's wire format on a Zenoh peer of its own, off the loop's path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RosConfig {
    /// Whether the launcher starts the ros role.
    pub enabled: bool,
    /// Messages per second on each topic: one block of every round(1/(rate·dt)) ticks.
    pub rate_hz: f64,
    /// `ROS_DOMAIN_ID` of the ROS 2 side (the first segment of every key).
    pub domain_id: u32,
    /// The ROS 2 distribution: it decides the type hashes in keys and tokens.
    pub distro: RosDistro,
    /// Zenoh endpoints the role listens on, e.g. `["tcp/127.0.0.1:7451"]`.
    pub listen: Vec<String>,
    /// Zenoh endpoints it connects to, e.g. `["tcp/localhost:7447"]` (rmw_zenohd).
    pub connect: Vec<String>,
    /// The ROS namespace of the node and of its topics.
    pub namespace: String,
    /// The ROS node name.
    pub node: String,
}

/// `ros.distro`: the ROS 2 side's distribution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RosDistro {
    /// "jazzy": Jazzy, Kilted, Lyrical and Rolling (RIHS01 type hashes, the same for these
    /// standard types across them).
    Jazzy,
    /// "humble": Humble (no type hashes).
    Humble,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputConfig {
    /// Write one row of `tip.csv` every this many ticks.
    pub tip_every: u64,
    /// The run record (`run.mcap`) is flushed to disk at least this often, in simulated
    /// milliseconds: a run that is killed leaves a record readable up to that point.
    pub flush_ms: f64,
    /// Whether the run writes `run.mcap` (a soak of hours turns it off; the digests are
    /// computed either way).
    pub record: bool,
    /// `run.mcap` holds every Measurement (what a replay plays) and the Truth, Estimate and
    /// Command blocks of every this many ticks: 1 records every block (8.5 kB a tick at 21
    /// nodes, zstd-compressed: the 10 s run's record is 425 MB), the default 10 keeps it at 86 MB
    /// (67 MB with zstd).
    /// A replay with Truth needs 1.
    pub record_every: u64,
    /// How `run.mcap`'s chunks are compressed: "zstd" (level 1) or "none"
    /// (docs/decisions/0009-record-off-the-loop.md for what each costs).
    pub compression: Compression,
    /// The rate of the record's view channels (`/rodloop/scene`, `/rodloop/errors`,
    /// `/rodloop/tip`), Hz of simulated time: a frame every round(1/(view_hz·dt)) ticks.
    pub view_hz: f64,
    /// "" (off) or HOST:PORT: the recorder serves the view channels there over the Foxglove
    /// WebSocket protocol while the run goes (e.g. "127.0.0.1:8765").
    pub live: String,
}

/// What the loop does when something fails (docs/failures.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// A peer whose block is this late (after tick 0) is treated as gone: hung or stopped, ms.
    pub peer_deadline_ms: f64,
    /// What the driver applies once the loop is broken: "zero" (no control input) or "hold"
    /// (the last good command, kept).
    pub safe_command: SafeCommand,
    /// How long the driver keeps applying the safe command before it ends, in simulated ms
    /// (a hardware driver keeps it until its own watchdog takes over).
    pub hold_ms: f64,
    /// A received block with a value that is not finite, or a position that moved more than
    /// `max_position_jump` since the last good block, is rejected and counted; this many
    /// rejections in a row stop the run.
    pub max_rejections: u64,
    /// The largest accepted change of a node's position per tick between two good blocks, m.
    pub max_position_jump: f64,
    /// The actuators' limit on the commanded force density, N/m: a Command with a node's
    /// |f| above it is rejected like a non-finite one (and counted). The default is about ten
    /// times the largest the controller commands in the default and the paper's scenario
    /// (docs/failures.md).
    pub max_force: f64,
    /// The actuators' limit on the commanded moment density, N·m/m: a Command with a node's
    /// |l| above it is rejected like a non-finite one (and counted); the default as for
    /// `max_force`.
    pub max_moment: f64,
}

/// `control.law`: where eq. (11)'s internal loads come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlLaw {
    /// "reference": the desired trajectory's states.
    Reference,
    /// "paper": the estimate, as the paper writes it.
    Paper,
}

/// `control.trajectory`: the desired motion.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrajectoryShape {
    /// "swing": the curvature swinging sinusoidally.
    Swing,
    /// "setpoint": the curvature constant.
    Setpoint,
}

/// `control.profile`: the desired curvature along the arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CurvatureProfile {
    /// "tapered": straight at the free tip.
    Tapered,
    /// "uniform": an arc.
    Uniform,
}

/// `estimator.initial_prior`: the initial covariance's form.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialPrior {
    /// "smooth": an uncertain arc, the edge curvatures a random walk along s.
    Smooth,
    /// "shape": an uncertain chain of kinks, the node rotations a random walk.
    Shape,
    /// "nodes": every node's p, η, v, ω independent.
    Nodes,
}

/// `estimator.covariance`: the covariance's form.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CovarianceStructure {
    /// "dense": the full covariance.
    Dense,
    /// "sparse": a reduced error subspace of `estimator.covariance_nodes` control nodes (needs
    /// `estimator.gain_delay` ≥ 1).
    Sparse,
}

/// `estimator.material`: whether the filter estimates the bending stiffness and the density.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaterialModel {
    /// "fixed": `estimator.rod`'s.
    Fixed,
    /// "estimated": as scales of `estimator.rod`'s, from the innovations.
    Estimated,
}

/// `services.overrun`: what the `--realtime` clock does after a late command.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Overrun {
    /// "skip": the periods it ran into are missed, the next tick starts in the first period
    /// still ahead.
    Skip,
    /// "catch_up": the clock stays, the ticks behind it start at once.
    CatchUp,
}

/// `output.compression`: how `run.mcap`'s chunks are compressed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Compression {
    /// "none": uncompressed.
    None,
    /// "zstd": zstd, level 1.
    Zstd,
}

/// `safety.safe_command`: what the driver applies once the loop is broken.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafeCommand {
    /// "zero": no control input.
    Zero,
    /// "hold": the last good command, kept.
    Hold,
}

/// `services.driver`: which process holds the driver role. Written as the string it was given:
/// "sim", "replay" or the executable's path.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DriverProcess {
    /// "sim": the simulator.
    Sim,
    /// "replay": plays `services.record` back.
    Replay,
    /// The path of an executable that speaks the driver contract (any other string).
    Executable(PathBuf),
}

impl From<&str> for DriverProcess {
    fn from(word: &str) -> DriverProcess {
        match word {
            "sim" => DriverProcess::Sim,
            "replay" => DriverProcess::Replay,
            path => DriverProcess::Executable(PathBuf::from(path)),
        }
    }
}

impl fmt::Display for DriverProcess {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DriverProcess::Sim => f.write_str("sim"),
            DriverProcess::Replay => f.write_str("replay"),
            DriverProcess::Executable(path) => write!(f, "{}", path.display()),
        }
    }
}

impl Serialize for DriverProcess {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            DriverProcess::Sim => s.serialize_str("sim"),
            DriverProcess::Replay => s.serialize_str("replay"),
            DriverProcess::Executable(path) => match path.to_str() {
                Some(p) => s.serialize_str(p),
                None => Err(serde::ser::Error::custom(format!(
                    "services.driver `{}` is not UTF-8",
                    path.display()
                ))),
            },
        }
    }
}

impl<'de> Deserialize<'de> for DriverProcess {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<DriverProcess, D::Error> {
        Ok(DriverProcess::from(String::deserialize(d)?.as_str()))
    }
}

/// A key that takes one of a few words, its value one of them: the key, and what the error of
/// any other word says is accepted.
pub trait Choice: Sized + serde::de::DeserializeOwned {
    /// The dotted key.
    const KEY: &'static str;
    /// The accepted words, each with what it means.
    const ACCEPTED: &'static str;

    /// The value `word` names; else the error that names the key and the accepted words.
    fn parse(word: &str) -> Result<Self, ConfigError> {
        Self::from_toml(&toml::Value::String(word.to_string()))
    }

    /// The value a configuration tree holds at [`Choice::KEY`] (a string: `set_key` checked
    /// its type), with serde's unknown-variant error mapped to the key.
    fn from_toml(value: &toml::Value) -> Result<Self, ConfigError> {
        Self::deserialize(value.clone()).map_err(|_| {
            let shown = match value {
                toml::Value::String(s) => format!("`{s}`"),
                other => other.to_string(),
            };
            ConfigError::new(
                Self::KEY,
                format!("= {shown}; accepted: {}", Self::ACCEPTED),
            )
        })
    }
}

macro_rules! choice {
    ($t:ty, $key:literal, $accepted:expr) => {
        impl Choice for $t {
            const KEY: &'static str = $key;
            const ACCEPTED: &'static str = $accepted;
        }

        impl std::str::FromStr for $t {
            type Err = ConfigError;
            fn from_str(word: &str) -> Result<$t, ConfigError> {
                <$t as Choice>::parse(word)
            }
        }
    };
}

choice!(
    ControlLaw,
    "control.law",
    "\"reference\" (internal loads of the desired arm) or \"paper\" (of the estimate)"
);
choice!(
    TrajectoryShape,
    "control.trajectory",
    "\"swing\" or \"setpoint\""
);
choice!(
    CurvatureProfile,
    "control.profile",
    "\"tapered\" or \"uniform\""
);
choice!(InitialPrior, "estimator.initial_prior", "\"smooth\" (an uncertain arc of an inextensible arm), \"shape\" (an uncertain chain of kinks: the node rotations a random walk) or \"nodes\" (independent nodes)");
choice!(CovarianceStructure, "estimator.covariance", "\"dense\" (the full covariance) or \"sparse\" (a reduced error subspace of estimator.covariance_nodes control nodes)");
choice!(MaterialModel, "estimator.material", "\"fixed\" (estimator.rod's) or \"estimated\" (the filter estimates the bending stiffness and the density)");
choice!(
    Overrun,
    "services.overrun",
    "\"skip\" (the missed periods are skipped) or \"catch_up\" (the ticks behind start at once)"
);
choice!(Compression, "output.compression", "\"zstd\" or \"none\"");
choice!(
    RosDistro,
    "ros.distro",
    "\"jazzy\" (Jazzy, Kilted, Lyrical, Rolling) or \"humble\""
);
choice!(
    SafeCommand,
    "safety.safe_command",
    "\"zero\" (no control input) or \"hold\" (the last good command)"
);

/// `<section>.listen` and `<section>.connect`: at most 16 TCP endpoints each (`example` in the
/// line that refuses one).
fn check_endpoints(
    section: &str,
    listen: &[String],
    connect: &[String],
    example: &str,
) -> Result<(), ConfigError> {
    for (key, endpoints) in [("listen", listen), ("connect", connect)] {
        let key = format!("{section}.{key}");
        if endpoints.len() > 16 {
            return Err(ConfigError::new(
                &key,
                format!("has {} endpoints; accepted: at most 16", endpoints.len()),
            ));
        }
        if let Some(bad) = endpoints.iter().find(|e| !tcp_endpoint(e)) {
            return Err(ConfigError::new(
                &key,
                format!(
                    "has `{bad}`; accepted: TCP endpoints `tcp/<host>:<port>` (e.g. {example})"
                ),
            ));
        }
    }
    Ok(())
}

/// The keys whose value is a list of strings of any length (up to 16).
const STRING_LISTS: [&str; 5] = [
    "services.here",
    "link.listen",
    "link.connect",
    "ros.listen",
    "ros.connect",
];

/// Whether `e` is a TCP endpoint Zenoh takes: `tcp/<host>:<port>`, the port a number.
fn tcp_endpoint(e: &str) -> bool {
    let Some(rest) = e.strip_prefix("tcp/") else {
        return false;
    };
    let Some((host, port)) = rest.rsplit_once(':') else {
        return false;
    };
    !host.is_empty()
        && host.len() <= 255
        && !host.contains(['/', '#', '?', ' '])
        && port.parse::<u16>().is_ok()
}

/// Each word-valued key of `tree` (a configuration as TOML) one of its words.
fn check_choices(tree: &toml::Value) -> Result<(), ConfigError> {
    fn check<T: Choice>(tree: &toml::Value) -> Result<(), ConfigError> {
        let value = T::KEY
            .split('.')
            .try_fold(tree, |v, part| v.get(part))
            .ok_or_else(|| ConfigError::new(T::KEY, "missing"))?;
        T::from_toml(value).map(|_| ())
    }
    check::<ControlLaw>(tree)?;
    check::<TrajectoryShape>(tree)?;
    check::<CurvatureProfile>(tree)?;
    check::<InitialPrior>(tree)?;
    check::<CovarianceStructure>(tree)?;
    check::<MaterialModel>(tree)?;
    check::<Overrun>(tree)?;
    check::<Compression>(tree)?;
    check::<SafeCommand>(tree)?;
    check::<RosDistro>(tree)?;
    check_roles(tree)
}

/// `services.here`: a list of role names.
fn check_roles(tree: &toml::Value) -> Result<(), ConfigError> {
    let accepted = "a list of \"driver\", \"estimator\" and \"controller\" (e.g. [\"driver\"])";
    let Some(value) = tree.get("services").and_then(|s| s.get("here")) else {
        return Ok(());
    };
    let toml::Value::Array(items) = value else {
        return Err(ConfigError::new(
            "services.here",
            format!("= {value}; accepted: {accepted}"),
        ));
    };
    for item in items {
        if Role::deserialize(item.clone()).is_err() {
            return Err(ConfigError::new(
                "services.here",
                format!("has {item}; accepted: {accepted}"),
            ));
        }
    }
    Ok(())
}

impl Default for Config {
    /// The paper's scenario, every key's default in one literal (docs/reference/config.md
    /// lists them). Long because it is that literal.
    fn default() -> Self {
        let rod = RodConfig {
            length: 0.5,
            radius: 0.02,
            density: 2000.0,
            youngs_modulus: 0.03e9,
            shear_modulus: 0.01e9,
            nodes: 21,
            damping: 0.0,
            continuum_inertia: false,
        };
        Config {
            sim: SimConfig {
                dt: 2e-4,
                duration: 10.0,
                seed: 0,
                gravity: [0.0, -9.81, 0.0],
                max_substeps: 16,
                initial_curvature: [0.0; 3],
                initial_spin: [0.0; 3],
                disturbance_force: 0.0,
                disturbance_moment: 0.0,
                disturbance_time_constant: 0.0,
            },
            control: ControlConfig {
                enabled: true,
                law: ControlLaw::Reference,
                k_p: 1.0,
                k_v: 2.0,
                k_r: 1.0,
                k_w: 2.0,
                trajectory: TrajectoryShape::Swing,
                profile: CurvatureProfile::Tapered,
                amplitude: 0.5,
                period: 2.0,
                offset: 0.0,
                phase: std::f64::consts::FRAC_PI_2,
            },
            sensor: SensorConfig {
                noise_cov: 0.02,
                markers: Markers::Count(0),
                rate_hz: 0.0,
                latency_ms: 0.0,
                imus: Vec::new(),
                imu_rate_hz: 0.0,
                gyro_noise: 0.01,
                accel_noise: 0.01,
                gyro_bias_walk: 0.0,
            },
            // The paper's start (section V): the arm starts undeformed and at rest, so the
            // initial estimate is precise. Not the paper's Q = 0, under which the covariance
            // collapses and the filter stops listening: the default Q leaves the filter about
            // consistent against the discretization error of its 21-node grid
            // (docs/decisions/0012-process-noise-defaults.md). A model known to be off sets more.
            estimator: EstimatorConfig {
                enabled: true,
                nodes: 21,
                rod: ModelRodConfig::of(&rod),
                process_noise_v: 1e-5,
                process_noise_w: 1e-4,
                initial_prior: InitialPrior::Smooth,
                initial_std_p: 1e-6,
                initial_std_eta: 1e-6,
                initial_std_v: 1e-6,
                initial_std_w: 1e-6,
                gain_delay: 1,
                catch_up_ticks: 10,
                // the fastest form within 5 % of the exact every-tick filter's position RMSE
                // with the same Q > 0 (bench/tests/sparse_accuracy.rs, bench riccati): the
                // sparse covariance (15 of 21 nodes), a gain every 10 ticks
                gain_every: 10,
                covariance_substeps: 0,
                covariance_core: 1,
                covariance: CovarianceStructure::Sparse,
                covariance_nodes: 0,
                material: MaterialModel::Fixed,
            },
            rod,
            output: OutputConfig {
                tip_every: 1,
                flush_ms: 100.0,
                record: true,
                record_every: 10,
                compression: Compression::None,
                view_hz: 50.0,
                live: String::new(),
            },
            services: ServicesConfig {
                driver: DriverProcess::Sim,
                record: String::new(),
                critical_core: 0,
                overrun: Overrun::Skip,
                truth: true,
                idle_poll: false,
                here: Role::ALL.to_vec(),
            },
            // the paper's sensor noise (variance 0.02 m² per axis) moves a measured position by
            // 0.35 m per tick on average; 2 m is beyond 40 standard deviations of that
            safety: SafetyConfig {
                peer_deadline_ms: 1000.0,
                safe_command: SafeCommand::Zero,
                hold_ms: 100.0,
                max_rejections: 10,
                max_position_jump: 2.0,
                max_force: MAX_FORCE_DEFAULT,
                max_moment: MAX_MOMENT_DEFAULT,
            },
            link: LinkConfig {
                run: "arm".into(),
                host: String::new(),
                listen: Vec::new(),
                connect: Vec::new(),
                wait_s: 60.0,
                multicast: false,
                delay_ticks: 0,
            },
            ros: RosConfig {
                enabled: false,
                rate_hz: 100.0,
                domain_id: 0,
                distro: RosDistro::Jazzy,
                listen: Vec::new(),
                connect: Vec::new(),
                namespace: "/rodloop".into(),
                node: "rodloop".into(),
            },
        }
    }
}

/// What is wrong with a configuration: the key (or file) and what is accepted.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigError {
    pub key: String,
    pub message: String,
}

impl ConfigError {
    pub fn new(key: impl Into<String>, message: impl Into<String>) -> Self {
        ConfigError {
            key: key.into(),
            message: message.into(),
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "config `{}`: {}", self.key, self.message)
    }
}

impl std::error::Error for ConfigError {}

impl Config {
    /// Defaults, then the TOML file (if any), then each `KEY=VALUE` in order; validated.
    pub fn load(file: Option<&Path>, sets: &[String]) -> Result<Config, ConfigError> {
        let defaults = toml::Value::try_from(Config::default())
            .map_err(|e| ConfigError::new("defaults", e.to_string()))?;
        let mut tree = defaults.clone();
        let mut given = Vec::new();
        if let Some(path) = file {
            let name = path.display().to_string();
            let text = std::fs::read_to_string(path)
                .map_err(|e| ConfigError::new(&name, format!("cannot read the file: {e}")))?;
            let table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
                let line = e
                    .span()
                    .map(|s| text[..s.start.min(text.len())].lines().count().max(1))
                    .unwrap_or(0);
                ConfigError::new(
                    &name,
                    format!("TOML syntax error at line {line}: {}", e.message().trim()),
                )
            })?;
            let mut pairs = Vec::new();
            flatten("", &toml::Value::Table(table), &mut pairs);
            for (key, value) in pairs {
                set_key(&mut tree, &defaults, &key, value)?;
                given.push(key);
            }
        }
        for item in sets {
            let (key, raw) = item.split_once('=').ok_or_else(|| {
                ConfigError::new(item, "a --set takes KEY=VALUE, e.g. --set rod.nodes=41")
            })?;
            let key = key.trim();
            let value = parse_value(raw.trim());
            set_key(&mut tree, &defaults, key, value)?;
            given.push(key.to_string());
        }
        // the estimator's model follows the plant's rod in every key it was not given
        // (but the inertia, which "auto" decides)
        for k in ModelRodConfig::KEYS {
            if k != "continuum_inertia" && !given.iter().any(|g| g == &format!("estimator.rod.{k}"))
            {
                let plant = tree.get("rod").and_then(|r| r.get(k)).cloned();
                let slot = tree
                    .get_mut("estimator")
                    .and_then(|e| e.get_mut("rod"))
                    .and_then(|r| r.get_mut(k));
                if let (Some(v), Some(slot)) = (plant, slot) {
                    *slot = v;
                }
            }
        }
        let unset = !given.iter().any(|g| g == CONTINUUM_INERTIA);
        resolve_continuum_inertia(&mut tree, unset);
        check_choices(&tree)?;
        // before the tree is read into the typed configuration: a number too large for its
        // field (a u32's) is out of range, named, rather than a deserialization error
        check_ranges(&tree)?;
        let config: Config = tree
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::new("config", e.message().to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Range checks that do not need the rod model (the stability bound is checked by the plant).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let tree =
            toml::Value::try_from(self).map_err(|e| ConfigError::new("config", e.to_string()))?;
        check_ranges(&tree)?;
        self.validate_rod()?;
        self.validate_sim()?;
        self.validate_sensor()?;
        self.validate_estimator()?;
        self.validate_output()?;
        self.validate_services()?;
        self.validate_link()?;
        self.validate_ros()?;
        self.validate_across()
    }

    /// The roles of this run (the driver always; the estimator and the controller when on).
    pub fn roles(&self) -> impl Iterator<Item = Role> + '_ {
        Role::ALL.into_iter().filter(|r| match r {
            Role::Driver => true,
            Role::Estimator => self.estimator.enabled,
            Role::Controller => self.control.enabled,
        })
    }

    /// Whether `role` runs on this host (`services.here`).
    pub fn runs_here(&self, role: Role) -> bool {
        self.services.here.contains(&role)
    }

    /// Whether some role of the run runs on the other host: the run is split, and its blocks
    /// cross the link.
    pub fn split(&self) -> bool {
        self.roles().any(|r| !self.runs_here(r))
    }

    /// `services.here` and `[link]`: a split run names its roles once each, runs one of them
    /// here, and says how to reach the other host.
    fn validate_link(&self) -> Result<(), ConfigError> {
        let here = &self.services.here;
        for (i, r) in here.iter().enumerate() {
            if here[..i].contains(r) {
                return Err(ConfigError::new(
                    "services.here",
                    format!("names `{}` twice; accepted: each of \"driver\", \"estimator\", \"controller\" at most once", r.name()),
                ));
            }
        }
        if !self.roles().any(|r| self.runs_here(r)) {
            return Err(ConfigError::new(
                "services.here",
                "names no role of this run; accepted: one or more of the run's roles (\"driver\", \"estimator\", \"controller\")",
            ));
        }
        let l = &self.link;
        let name_ok = |s: &str| {
            !s.is_empty()
                && s.len() <= 64
                && s.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.')
        };
        if !name_ok(&l.run) {
            return Err(ConfigError::new(
                "link.run",
                format!(
                    "= `{}`; accepted: 1 to 64 letters, digits, `-`, `_` or `.`",
                    l.run
                ),
            ));
        }
        if !l.host.is_empty() && !name_ok(&l.host) {
            return Err(ConfigError::new(
                "link.host",
                format!("= `{}`; accepted: \"\" (the host name) or 1 to 64 letters, digits, `-`, `_` or `.`", l.host),
            ));
        }
        check_endpoints(
            "link",
            &l.listen,
            &l.connect,
            "\"tcp/0.0.0.0:7450\", \"tcp/[::1]:7450\"",
        )?;
        if self.split() && l.listen.is_empty() && l.connect.is_empty() {
            let there: Vec<&str> = self
                .roles()
                .filter(|r| !self.runs_here(*r))
                .map(Role::name)
                .collect();
            return Err(ConfigError::new(
                "link.listen",
                format!("and link.connect are empty, and services.here leaves the {} to another host; accepted: link.listen (this host waits for the other, e.g. [\"tcp/0.0.0.0:7450\"]) or link.connect (it reaches the other, e.g. [\"tcp/arm-pc:7450\"]), or every role here", there.join(" and ")),
            ));
        }
        Ok(())
    }

    /// `[ros]`: endpoints as `[link]`'s, names as ROS 2 takes them (rmw's
    /// `rmw_validate_namespace` / `rmw_validate_node_name` character rules), and a way to be
    /// reached when the role runs.
    fn validate_ros(&self) -> Result<(), ConfigError> {
        let r = &self.ros;
        check_endpoints(
            "ros",
            &r.listen,
            &r.connect,
            "\"tcp/127.0.0.1:7451\", \"tcp/localhost:7447\"",
        )?;
        // a segment: letters, digits and `_`, not starting with a digit
        let segment = |s: &str| {
            !s.is_empty()
                && !s.starts_with(|c: char| c.is_ascii_digit())
                && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_')
        };
        let namespace_ok = r.namespace == "/"
            || (r.namespace.len() <= 128
                && r.namespace
                    .strip_prefix('/')
                    .is_some_and(|rest| rest.split('/').all(segment)));
        if !namespace_ok {
            return Err(ConfigError::new(
                "ros.namespace",
                format!("= `{}`; accepted: \"/\" or `/` then segments of letters, digits and `_` joined by `/`, none starting with a digit (e.g. \"/rodloop\", \"/lab/arm1\")", r.namespace),
            ));
        }
        if r.node.len() > 64 || !segment(&r.node) {
            return Err(ConfigError::new(
                "ros.node",
                format!(
                    "= `{}`; accepted: 1 to 64 letters, digits and `_`, not starting with a digit",
                    r.node
                ),
            ));
        }
        if r.enabled && r.listen.is_empty() && r.connect.is_empty() {
            return Err(ConfigError::new(
                "ros.listen",
                "and ros.connect are empty, and ros.enabled is true: nothing could reach the role; accepted: ros.connect (e.g. [\"tcp/localhost:7447\"], the rmw_zenohd router of this host) or ros.listen (e.g. [\"tcp/127.0.0.1:7451\"])",
            ));
        }
        Ok(())
    }

    /// `rod.*`: the plant's rod.
    fn validate_rod(&self) -> Result<(), ConfigError> {
        check_rod("rod", &self.rod)
    }

    /// `sim.*`: the tick count (each key's range is [`RANGES`]').
    fn validate_sim(&self) -> Result<(), ConfigError> {
        let s = &self.sim;
        let ticks = (s.duration / s.dt).round();
        if !(1.0..=1e10).contains(&ticks) {
            return Err(ConfigError::new(
                "sim.duration",
                format!(
                    "= {} gives {} ticks of sim.dt = {}; accepted: 1 to 1e10 ticks",
                    shown_number(s.duration),
                    shown_number(ticks),
                    shown_number(s.dt)
                ),
            ));
        }
        Ok(())
    }

    /// `estimator.*`: its model of the arm, its covariance's form and control nodes.
    fn validate_estimator(&self) -> Result<(), ConfigError> {
        let e = &self.estimator;
        check_rod("estimator.rod", &self.model_rod())?;
        // the one place this is checked: the estimator builds the sparse form on its
        // covariance thread and relies on it
        if let (CovarianceStructure::Sparse, 0) = (e.covariance, e.gain_delay) {
            return Err(ConfigError::new(
                "estimator.covariance",
                "= \"sparse\" runs on the covariance thread only; accepted: \"sparse\" with estimator.gain_delay >= 1, or \"dense\"",
            ));
        }
        if e.covariance_nodes == 1 || e.covariance_nodes > e.nodes as u64 {
            return Err(ConfigError::new(
                "estimator.covariance_nodes",
                format!(
                    "= {}; accepted: 0 (automatic) or 2 to estimator.nodes = {}",
                    e.covariance_nodes, e.nodes
                ),
            ));
        }
        Ok(())
    }

    /// `output.*`: the view's rate against the tick, the live view's address.
    fn validate_output(&self) -> Result<(), ConfigError> {
        let o = &self.output;
        let v = o.view_hz;
        let tick_hz = 1.0 / self.sim.dt;
        if v > tick_hz {
            return Err(ConfigError::new(
                "output.view_hz",
                format!(
                    "= {} is out of range; accepted: more than 0 and at most 1/sim.dt = {} Hz (a frame a tick)",
                    shown_number(v),
                    shown_number(tick_hz)
                ),
            ));
        }
        let live = &o.live;
        if !live.is_empty() && live.parse::<std::net::SocketAddr>().is_err() {
            return Err(ConfigError::new(
                "output.live",
                format!(
                    "= `{live}` is not an address; accepted: \"\" (off) or IP:PORT, e.g. \"127.0.0.1:8765\""
                ),
            ));
        }
        Ok(())
    }

    /// `services.*`: the driver, and the record a replay plays.
    fn validate_services(&self) -> Result<(), ConfigError> {
        let sv = &self.services;
        match &sv.driver {
            DriverProcess::Sim => {}
            DriverProcess::Replay => {
                if !std::path::Path::new(&sv.record).is_file() {
                    return Err(ConfigError::new(
                        "services.record",
                        format!(
                            "= `{}` is not a file; accepted: the run.mcap of a recorded run (services.driver = \"replay\" plays it)",
                            sv.record
                        ),
                    ));
                }
            }
            DriverProcess::Executable(path) => {
                if !path.is_file() {
                    return Err(ConfigError::new(
                        "services.driver",
                        format!("= `{}` is not a file; accepted: \"sim\", \"replay\" or the path of a driver executable", path.display()),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The rules that tie keys of two sections.
    fn validate_across(&self) -> Result<(), ConfigError> {
        if !self.services.truth && !self.estimator.enabled {
            return Err(ConfigError::new(
                "services.truth",
                "= false needs estimator.enabled = true: without Truth the estimate is the only state the controller and the recorder have; accepted: true, or false with the estimator on",
            ));
        }
        Ok(())
    }

    /// `sensor.markers` on the arm, `sensor.rate_hz` a divisor of the tick rate, the latency
    /// at most 10000 ticks.
    fn validate_sensor(&self) -> Result<(), ConfigError> {
        let s = &self.sensor;
        let length = self.rod.length;
        match &s.markers {
            Markers::Count(m) if *m as usize > MAX_NODES => {
                return Err(ConfigError::new(
                    "sensor.markers",
                    format!("= {m} is out of range; accepted: 0 (the estimator's free nodes) to {MAX_NODES} markers, or a list of arclengths"),
                ))
            }
            Markers::At(at) => {
                if at.is_empty() || at.len() > MAX_NODES {
                    return Err(ConfigError::new(
                        "sensor.markers",
                        format!("has {} arclengths; accepted: 1 to {MAX_NODES}", at.len()),
                    ));
                }
                if let Some(bad) = at.iter().find(|x| !(x.is_finite() && **x > 0.0 && **x <= length)) {
                    return Err(ConfigError::new(
                        "sensor.markers",
                        format!("has a marker at s = {} m; accepted: arclengths in (0, rod.length = {}] m", shown_number(*bad), shown_number(length)),
                    ));
                }
            }
            Markers::Count(_) => {}
        }
        let tick_hz = 1.0 / self.sim.dt;
        let r = s.rate_hz;
        let divides =
            r > 0.0 && ((tick_hz / r) - (tick_hz / r).round()).abs() < 1e-9 * (tick_hz / r);
        if !(r.is_finite() && (r == 0.0 || (r <= tick_hz * (1.0 + 1e-12) && divides))) {
            return Err(ConfigError::new(
                "sensor.rate_hz",
                format!("= {}; accepted: 0 (every tick) or a rate at most 1/sim.dt = {} Hz that divides it (a frame every whole number of ticks)", shown_number(r), shown_number(tick_hz)),
            ));
        }
        if self.latency_ticks() > 10_000 {
            return Err(ConfigError::new(
                "sensor.latency_ms",
                format!(
                    "= {} is {} ticks of sim.dt; accepted: at most 10000 ticks",
                    shown_number(s.latency_ms),
                    self.latency_ticks()
                ),
            ));
        }
        self.validate_imus()
    }

    /// `sensor.imus` on the arm, `sensor.imu_rate_hz` a divisor of the tick rate whose period
    /// divides the frames' (the filter takes the sample captured with each frame).
    fn validate_imus(&self) -> Result<(), ConfigError> {
        let s = &self.sensor;
        let length = self.rod.length;
        if s.imus.len() > MAX_IMUS {
            return Err(ConfigError::new(
                "sensor.imus",
                format!("has {} arclengths; accepted: 0 to {MAX_IMUS}", s.imus.len()),
            ));
        }
        if let Some(bad) = s
            .imus
            .iter()
            .find(|x| !(x.is_finite() && **x > 0.0 && **x <= length))
        {
            return Err(ConfigError::new(
                "sensor.imus",
                format!(
                    "has an IMU at s = {} m; accepted: arclengths in (0, rod.length = {}] m",
                    shown_number(*bad),
                    shown_number(length)
                ),
            ));
        }
        let tick_hz = 1.0 / self.sim.dt;
        let r = s.imu_rate_hz;
        let divides =
            r > 0.0 && ((tick_hz / r) - (tick_hz / r).round()).abs() < 1e-9 * (tick_hz / r);
        if !(r.is_finite() && (r == 0.0 || (r <= tick_hz * (1.0 + 1e-12) && divides))) {
            return Err(ConfigError::new(
                "sensor.imu_rate_hz",
                format!("= {}; accepted: 0 (every tick) or a rate at most 1/sim.dt = {} Hz that divides it (a sample every whole number of ticks)", shown_number(r), shown_number(tick_hz)),
            ));
        }
        if !s.imus.is_empty() && !self.frame_every().is_multiple_of(self.imu_every()) {
            return Err(ConfigError::new(
                "sensor.imu_rate_hz",
                format!("= {} takes a sample every {} ticks, which does not divide the frames' {} (sensor.rate_hz = {}); accepted: a multiple of sensor.rate_hz", shown_number(r), self.imu_every(), self.frame_every(), shown_number(s.rate_hz)),
            ));
        }
        if !s.imus.is_empty() && self.estimator.material == MaterialModel::Estimated {
            return Err(ConfigError::new(
                "sensor.imus",
                "with estimator.material = \"estimated\": the material's estimator reads marker frames only; accepted: no IMUs, or estimator.material = \"fixed\"",
            ));
        }
        Ok(())
    }

    /// Ticks from one IMU sample to the next (1: every tick).
    pub fn imu_every(&self) -> u64 {
        match self.sensor.imu_rate_hz {
            r if r > 0.0 => ((1.0 / (r * self.sim.dt)).round() as u64).max(1),
            _ => 1,
        }
    }

    /// The estimator's model as a rod: `estimator.rod.*` on `estimator.nodes` nodes.
    pub fn model_rod(&self) -> RodConfig {
        let m = &self.estimator.rod;
        RodConfig {
            length: m.length,
            radius: m.radius,
            density: m.density,
            youngs_modulus: m.youngs_modulus,
            shear_modulus: m.shear_modulus,
            nodes: self.estimator.nodes,
            damping: m.damping,
            continuum_inertia: m.continuum_inertia,
        }
    }

    /// The estimator's model as a configuration of its own: this one with `rod` the
    /// estimator's (`estimator.nodes`, `estimator.rod.*`) — what the estimator and the
    /// controller build their models and grids from.
    pub fn model_config(&self) -> Config {
        let mut c = self.clone();
        c.rod = self.model_rod();
        c
    }

    /// The markers' arclengths on the arm, m, in the order the sensor reports them.
    pub fn marker_arclengths(&self) -> Vec<f64> {
        match &self.sensor.markers {
            Markers::At(at) => at.clone(),
            Markers::Count(0) => {
                let n = self.estimator.nodes;
                let ds = self.estimator.rod.length / (n as f64 - 1.0);
                (1..n).map(|i| i as f64 * ds).collect()
            }
            Markers::Count(m) => {
                let l = self.rod.length;
                (1..=*m).map(|i| i as f64 * l / *m as f64).collect()
            }
        }
    }

    /// Ticks from one sensor frame to the next (1: every tick).
    pub fn frame_every(&self) -> u64 {
        match self.sensor.rate_hz {
            r if r > 0.0 => ((1.0 / (r * self.sim.dt)).round() as u64).max(1),
            _ => 1,
        }
    }

    /// Ticks from a frame's capture to its arrival.
    pub fn latency_ticks(&self) -> u64 {
        (self.sensor.latency_ms * 1e-3 / self.sim.dt).round() as u64
    }

    /// Number of control ticks of the run.
    pub fn ticks(&self) -> u64 {
        (self.sim.duration / self.sim.dt).round() as u64
    }

    /// The ticks between two frames of the record's view channels (`output.view_hz`).
    pub fn view_every(&self) -> u64 {
        ((1.0 / (self.output.view_hz * self.sim.dt)).round() as u64).max(1)
    }

    /// Every key with its value, `key = value` per line, for `--help`-style listings.
    pub fn keys() -> Vec<String> {
        let mut pairs = Vec::new();
        if let Ok(v) = toml::Value::try_from(Config::default()) {
            flatten("", &v, &mut pairs);
        }
        pairs.into_iter().map(|(k, _)| k).collect()
    }
}

/// The rule that ties a rod's keys under `prefix` (`rod`, the plant's; `estimator.rod`, the
/// estimator's model): a rod is long and thin (each key's range is [`RANGES`]').
fn check_rod(prefix: &str, r: &RodConfig) -> Result<(), ConfigError> {
    if r.radius >= r.length {
        return Err(ConfigError::new(
            format!("{prefix}.radius"),
            format!(
                "= {} must be below {prefix}.length = {} (a rod is long and thin)",
                shown_number(r.radius),
                shown_number(r.length)
            ),
        ));
    }
    Ok(())
}

/// A `--set` value is read as a TOML value (`41`, `2e-4`, `true`, `[0,-9.81,0]`, `nan`); anything
/// that is not one is kept as a string, so the type check names the key.
fn parse_value(raw: &str) -> toml::Value {
    match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or(toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

fn flatten(prefix: &str, value: &toml::Value, out: &mut Vec<(String, toml::Value)>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

fn kind(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a number",
        toml::Value::Boolean(_) => "a boolean",
        toml::Value::Datetime(_) => "a date",
        toml::Value::Array(_) => "an array",
        toml::Value::Table(_) => "a table",
    }
}

/// `sensor.markers`: an integer count >= 0 or an array of numbers (arclengths, m).
fn set_markers(tree: &mut toml::Value, value: toml::Value) -> Result<(), ConfigError> {
    let wrong = |v: &toml::Value| {
        ConfigError::new(
            "sensor.markers",
            format!("= {v} is {}; accepted: a count of markers (an integer >= 0) or a list of arclengths in m, e.g. [0.1, 0.3, 0.5]", kind(v)),
        )
    };
    let checked = match value {
        toml::Value::Integer(i) if i >= 0 => toml::Value::Integer(i),
        toml::Value::Array(a) => {
            let mut out = Vec::with_capacity(a.len());
            for x in &a {
                out.push(match x {
                    toml::Value::Integer(i) => toml::Value::Float(*i as f64),
                    f @ toml::Value::Float(_) => f.clone(),
                    _ => return Err(wrong(&toml::Value::Array(a.clone()))),
                });
            }
            toml::Value::Array(out)
        }
        other => return Err(wrong(&other)),
    };
    if let Some(slot) = tree.get_mut("sensor").and_then(|s| s.get_mut("markers")) {
        *slot = checked;
    }
    Ok(())
}

/// The edit distance of `a` and `b` (Levenshtein: insertions, deletions, substitutions).
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let above = row[j + 1];
            row[j + 1] = (above + 1)
                .min(row[j] + 1)
                .min(diagonal + usize::from(ca != *cb));
            diagonal = above;
        }
    }
    row[b.len()]
}

/// What an unknown `key` is told: the keys closest to it (by edit distance, or one whose
/// last part contains what was typed) and the keys of its section — or the sections, when its
/// section is no section either.
fn unknown_key(key: &str, defaults: &toml::Value) -> String {
    let keys = Config::keys();
    let typed_leaf = key.rsplit('.').next().unwrap_or(key);
    let mut near: Vec<(usize, &String)> = keys
        .iter()
        .filter_map(|k| {
            let d = edit_distance(key, k);
            let leaf = k.rsplit('.').next().unwrap_or(k);
            let contains = typed_leaf.len() >= 4 && leaf.contains(typed_leaf);
            (d <= (key.len() / 3).max(2) || contains).then_some((d, k))
        })
        .collect();
    near.sort();
    let best = near.first().map_or(0, |(d, _)| *d);
    let suggestions: Vec<String> = near
        .iter()
        .filter(|(d, _)| *d <= best + 1)
        .take(3)
        .map(|(_, k)| format!("`{k}`"))
        .collect();
    let did_you_mean = match suggestions.as_slice() {
        [] => String::new(),
        [one] => format!("did you mean {one}? "),
        more => format!("did you mean {}? ", more.join(" or ")),
    };
    // the section: the table the key's parts lead to, its last one that exists
    let parts: Vec<&str> = key.split('.').collect();
    let mut section: Option<(String, &toml::Table)> = None;
    let mut at = defaults;
    for (i, part) in parts.iter().enumerate() {
        match at.get(part) {
            Some(v @ toml::Value::Table(t)) => {
                section = Some((parts[..=i].join("."), t));
                at = v;
            }
            _ => break,
        }
    }
    let what = match section {
        Some((ref name, _)) if name == key => "a section, not a key",
        _ => "unknown key",
    };
    match section {
        Some((name, table)) => {
            let names: Vec<&str> = table.keys().map(String::as_str).collect();
            format!("{what}; {did_you_mean}[{name}] has: {}", names.join(", "))
        }
        None => {
            let names: Vec<&str> = defaults
                .as_table()
                .map(|t| t.keys().map(String::as_str).collect())
                .unwrap_or_default();
            format!(
                "{what}; {did_you_mean}the sections are: {} (docs/reference/config.md lists every key)",
                names.join(", ")
            )
        }
    }
}

/// Put `value` at dotted `key` of `tree`, if `defaults` has that key and the value has its type.
/// `estimator.rod.continuum_inertia`'s word for "decided by what the model stands for".
const AUTO: &str = "auto";
const CONTINUUM_INERTIA: &str = "estimator.rod.continuum_inertia";

/// `estimator.rod.continuum_inertia` = "auto" (or not given: `unset`) made a boolean: the plant's
/// `rod.continuum_inertia` when the estimator's grid is the plant's (the same `nodes` and
/// `length`: the model is the simulator's own discretization, whose lumped masses are the
/// truth's), true otherwise — a grid coarser or other than the arm's stands for a continuum,
/// whose first bending frequency the lumped masses miss (docs/decisions/0007-continuum-inertia.md).
/// A given boolean is left as it is.
fn resolve_continuum_inertia(tree: &mut toml::Value, unset: bool) {
    let get = |t: &toml::Value, path: &[&str]| path.iter().try_fold(t, |v, p| v.get(p)).cloned();
    let Some(word) = get(tree, &["estimator", "rod", "continuum_inertia"]) else {
        return;
    };
    if word.is_bool() && !unset {
        return;
    }
    let same_grid = get(tree, &["estimator", "nodes"]) == get(tree, &["rod", "nodes"])
        && get(tree, &["estimator", "rod", "length"]) == get(tree, &["rod", "length"]);
    let plant = get(tree, &["rod", "continuum_inertia"])
        .and_then(|v| v.as_bool())
        .unwrap_or(false);
    if let Some(slot) = tree
        .get_mut("estimator")
        .and_then(|e| e.get_mut("rod"))
        .and_then(|r| r.get_mut("continuum_inertia"))
    {
        *slot = toml::Value::Boolean(!same_grid || plant);
    }
}

fn set_key(
    tree: &mut toml::Value,
    defaults: &toml::Value,
    key: &str,
    value: toml::Value,
) -> Result<(), ConfigError> {
    let unknown = || ConfigError::new(key, unknown_key(key, defaults));
    if key == "sensor.markers" {
        return set_markers(tree, value);
    }
    if key == CONTINUUM_INERTIA {
        let ok = matches!(&value, toml::Value::Boolean(_)) || value.as_str() == Some(AUTO);
        if !ok {
            return Err(ConfigError::new(
                key,
                format!("= {value}; accepted: true, false or \"auto\""),
            ));
        }
        let slot = tree
            .get_mut("estimator")
            .and_then(|e| e.get_mut("rod"))
            .and_then(|r| r.get_mut("continuum_inertia"))
            .ok_or_else(unknown)?;
        *slot = value;
        return Ok(());
    }
    if STRING_LISTS.contains(&key) {
        let strings = match &value {
            toml::Value::Array(a) if a.len() <= 16 => a.iter().all(|v| v.is_str()),
            _ => false,
        };
        if !strings {
            return Err(ConfigError::new(
                key,
                format!("= {value}; accepted: a list of at most 16 strings"),
            ));
        }
        let (section, name) = key.split_once('.').ok_or_else(unknown)?;
        let slot = tree
            .get_mut(section)
            .and_then(|t| t.get_mut(name))
            .ok_or_else(unknown)?;
        *slot = value;
        return Ok(());
    }
    let mut expected = defaults;
    let mut slot = tree;
    for part in key.split('.') {
        expected = expected.get(part).ok_or_else(unknown)?;
        slot = slot.get_mut(part).ok_or_else(unknown)?;
    }
    let checked = match (expected, value) {
        (toml::Value::Table(_), _) => return Err(unknown()),
        (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
        (toml::Value::Float(_), v @ toml::Value::Float(_)) => v,
        (toml::Value::Integer(_), toml::Value::Integer(i)) if i < 0 => {
            return Err(ConfigError::new(
                key,
                format!("= {i} is negative; accepted: an integer >= 0"),
            ))
        }
        (toml::Value::Integer(_), v @ toml::Value::Integer(_)) => v,
        (toml::Value::Boolean(_), v @ toml::Value::Boolean(_)) => v,
        (toml::Value::String(_), v @ toml::Value::String(_)) => v,
        (toml::Value::Array(d), toml::Value::Array(a)) => {
            // `sensor.imus` is a list of any length (its own rule, `validate_imus`)
            if a.len() != d.len() && key != "sensor.imus" {
                return Err(ConfigError::new(
                    key,
                    format!(
                        "has {} entries; accepted: an array of {} numbers",
                        a.len(),
                        d.len()
                    ),
                ));
            }
            let mut out = Vec::with_capacity(a.len());
            for x in a {
                out.push(match x {
                    toml::Value::Integer(i) => toml::Value::Float(i as f64),
                    f @ toml::Value::Float(_) => f,
                    other => {
                        return Err(ConfigError::new(
                            key,
                            format!(
                                "has {} entry; accepted: an array of {} numbers",
                                kind(&other),
                                d.len()
                            ),
                        ))
                    }
                });
            }
            toml::Value::Array(out)
        }
        (e, v) => {
            let shown = match &v {
                toml::Value::String(s) => format!("`{s}`"),
                other => other.to_string(),
            };
            return Err(ConfigError::new(
                key,
                format!("= {shown} is {}; accepted: {}", kind(&v), kind(e)),
            ));
        }
    };
    *slot = checked;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sets(items: &[&str]) -> Result<Config, ConfigError> {
        let v: Vec<String> = items.iter().map(|s| s.to_string()).collect();
        Config::load(None, &v)
    }

    #[test]
    fn defaults_are_the_papers_values() {
        let c = sets(&[]).expect("defaults load");
        assert_eq!(c, Config::default());
        let ds = c.rod.length / (c.rod.nodes as f64 - 1.0);
        assert!((ds - 0.025).abs() < 1e-15);
        assert_eq!(c.ticks(), 50_000);
    }

    #[test]
    fn string_keys_are_read_from_sets_and_a_written_config_reads_back_equal() {
        let c = sets(&["control.profile=uniform", "control.trajectory=setpoint"]).expect("valid");
        assert_eq!(c.control.profile, CurvatureProfile::Uniform);
        assert_eq!(c.control.trajectory, TrajectoryShape::Setpoint);
        // what the launcher hands its role processes: the config written as TOML, read back
        let path = std::env::temp_dir().join(format!("rodloop-config-{}.toml", std::process::id()));
        std::fs::write(&path, toml::to_string(&c).expect("serializes")).expect("written");
        let back = Config::load(Some(&path), &[]).expect("reads back");
        let _ = std::fs::remove_file(&path);
        assert_eq!(back, c);
    }

    #[test]
    fn every_word_reads_into_its_variant_and_writes_back_as_itself() {
        let words = [
            ("control.law", "reference"),
            ("control.law", "paper"),
            ("control.trajectory", "swing"),
            ("control.trajectory", "setpoint"),
            ("control.profile", "tapered"),
            ("control.profile", "uniform"),
            ("estimator.initial_prior", "smooth"),
            ("estimator.initial_prior", "shape"),
            ("estimator.initial_prior", "nodes"),
            ("estimator.covariance", "dense"),
            ("estimator.covariance", "sparse"),
            ("estimator.material", "fixed"),
            ("estimator.material", "estimated"),
            ("services.overrun", "skip"),
            ("services.overrun", "catch_up"),
            ("output.compression", "none"),
            ("output.compression", "zstd"),
            ("safety.safe_command", "zero"),
            ("safety.safe_command", "hold"),
            ("services.driver", "sim"),
        ];
        for (key, word) in words {
            let c = sets(&[&format!("{key}={word}")]).expect(word);
            let tree = toml::Value::try_from(&c).expect("serializes");
            let written = key.split('.').try_fold(&tree, |v, part| v.get(part));
            assert_eq!(written.and_then(|v| v.as_str()), Some(word), "{key}");
        }
        let c = sets(&["control.law=paper", "estimator.initial_prior=shape"]).expect("valid");
        assert_eq!(c.control.law, ControlLaw::Paper);
        assert_eq!(c.estimator.initial_prior, InitialPrior::Shape);
        assert_eq!("catch_up".parse(), Ok(Overrun::CatchUp));
        let err = "drop".parse::<Overrun>().expect_err("not a word");
        assert_eq!(err.key, "services.overrun");
        // a driver's path is kept as it was written
        assert_eq!(
            DriverProcess::from("./drivers/arm"),
            DriverProcess::Executable(PathBuf::from("./drivers/arm"))
        );
        assert_eq!(DriverProcess::from("replay"), DriverProcess::Replay);
        let exe = DriverProcess::Executable(PathBuf::from("/opt/arm driver"));
        assert_eq!(exe.to_string(), "/opt/arm driver");
        let written = toml::Value::try_from(&exe).expect("serializes");
        assert_eq!(written.as_str(), Some("/opt/arm driver"));
        assert_eq!(written.try_into::<DriverProcess>(), Ok(exe));
    }

    #[test]
    fn the_arm_starts_straight_and_at_rest_unless_told_otherwise() {
        let c = sets(&[]).expect("defaults load");
        assert_eq!(c.sim.initial_curvature, [0.0; 3]);
        assert_eq!(c.sim.initial_spin, [0.0; 3]);
        let c = sets(&[
            "sim.initial_curvature=[0.2,0,-1]",
            "sim.initial_spin=[0.5,0,0]",
        ])
        .expect("valid");
        assert_eq!(c.sim.initial_curvature, [0.2, 0.0, -1.0]);
        assert_eq!(c.sim.initial_spin, [0.5, 0.0, 0.0]);
    }

    #[test]
    fn the_law_defaults_to_the_reference_feedforward() {
        assert_eq!(
            sets(&[]).expect("defaults load").control.law,
            ControlLaw::Reference
        );
        assert_eq!(
            sets(&["control.law=paper"]).expect("valid").control.law,
            ControlLaw::Paper
        );
        let err = sets(&["control.law=pd"]).expect_err("not a law");
        assert!(
            err.message.contains("\"reference\"") && err.message.contains("\"paper\""),
            "names the accepted values: {err}"
        );
    }

    #[test]
    fn overrides_of_each_type_apply() {
        let c = sets(&[
            "rod.nodes=41",
            "sim.dt=1e-4",
            "rod.length=1",
            "sim.gravity=[0,0,-9.81]",
        ])
        .expect("valid overrides");
        assert_eq!(c.rod.nodes, 41);
        assert_eq!(c.sim.dt, 1e-4);
        assert_eq!(c.rod.length, 1.0);
        assert_eq!(c.sim.gravity, [0.0, 0.0, -9.81]);
    }

    #[test]
    fn bad_values_name_their_key() {
        for (item, key) in [
            ("rod.lenght=1", "rod.lenght"),
            ("rod.length=-1", "rod.length"),
            ("rod.length=0", "rod.length"),
            ("rod.length=nan", "rod.length"),
            ("rod.length=abc", "rod.length"),
            ("rod.density=inf", "rod.density"),
            ("rod.youngs_modulus=-3e7", "rod.youngs_modulus"),
            ("rod.shear_modulus=0", "rod.shear_modulus"),
            ("rod.nodes=2", "rod.nodes"),
            ("rod.nodes=21.5", "rod.nodes"),
            ("rod.nodes=-4", "rod.nodes"),
            ("rod.nodes=100000", "rod.nodes"),
            ("rod.damping=-1", "rod.damping"),
            ("sim.dt=0", "sim.dt"),
            ("sim.duration=nan", "sim.duration"),
            ("sim.gravity=[0,1]", "sim.gravity"),
            ("sim.gravity=[0,nan,0]", "sim.gravity"),
            ("sim.gravity=3", "sim.gravity"),
            ("sim.seed=-1", "sim.seed"),
            ("control.enabled=1", "control.enabled"),
            ("control.k_p=0", "control.k_p"),
            ("control.k_R=-1", "control.k_R"),
            ("control.trajectory=circle", "control.trajectory"),
            ("control.law=pd", "control.law"),
            ("estimator.initial_prior=diag", "estimator.initial_prior"),
            ("estimator.covariance=banded", "estimator.covariance"),
            ("estimator.covariance=3", "estimator.covariance"),
            ("estimator.material=learned", "estimator.material"),
            ("estimator.covariance_nodes=1", "estimator.covariance_nodes"),
            (
                "estimator.covariance_nodes=22",
                "estimator.covariance_nodes",
            ),
            ("control.law=1", "control.law"),
            ("sim.initial_curvature=[0,nan,0]", "sim.initial_curvature"),
            ("sim.initial_curvature=[0.2,0]", "sim.initial_curvature"),
            ("sim.initial_curvature=0.2", "sim.initial_curvature"),
            ("sim.initial_spin=[inf,0,0]", "sim.initial_spin"),
            ("sim.initial_spin=[0,0,\"x\"]", "sim.initial_spin"),
            ("sim.disturbance_force=-1", "sim.disturbance_force"),
            ("sim.disturbance_force=nan", "sim.disturbance_force"),
            ("sim.disturbance_moment=-1e-3", "sim.disturbance_moment"),
            (
                "sim.disturbance_time_constant=-0.1",
                "sim.disturbance_time_constant",
            ),
            (
                "sim.disturbance_time_constant=inf",
                "sim.disturbance_time_constant",
            ),
            ("control.profile=1", "control.profile"),
            ("control.period=0", "control.period"),
            ("sensor.noise_cov=0", "sensor.noise_cov"),
            ("estimator.process_noise_v=-1", "estimator.process_noise_v"),
            ("estimator.enabled=yes", "estimator.enabled"),
            ("rod=3", "rod"),
            ("rod.nodes", "rod.nodes"),
            ("output.record_every=0", "output.record_every"),
            ("output.compression=\"lz4\"", "output.compression"),
            ("output.record_every=1.5", "output.record_every"),
            ("output.view_hz=0", "output.view_hz"),
            ("output.view_hz=nan", "output.view_hz"),
            ("output.view_hz=5001", "output.view_hz"),
            ("output.view_hz=\"fast\"", "output.view_hz"),
            ("output.live=\"localhost\"", "output.live"),
            ("output.live=\"127.0.0.1:99999\"", "output.live"),
            ("output.live=8765", "output.live"),
        ] {
            let err = sets(&[item]).expect_err(item);
            assert_eq!(err.key, key, "{item}: {err}");
            assert!(
                !err.to_string().contains('\n'),
                "{item}: one line, got {err}"
            );
        }
    }

    /// Every number the configuration holds has its range (or a rule of its own), every range
    /// is of a key the configuration has, and every default is inside its range.
    #[test]
    fn every_number_of_the_configuration_has_a_range() {
        let tree = toml::Value::try_from(Config::default()).expect("serializes");
        let mut pairs = Vec::new();
        flatten("", &tree, &mut pairs);
        let numeric = |v: &toml::Value| match v {
            toml::Value::Integer(_) | toml::Value::Float(_) => true,
            toml::Value::Array(a) => a
                .iter()
                .all(|x| matches!(x, toml::Value::Integer(_) | toml::Value::Float(_))),
            _ => false,
        };
        // a list of strings (`STRING_LISTS`) that is empty by default is no number
        let numbers = pairs
            .iter()
            .filter(|(k, v)| numeric(v) && !STRING_LISTS.contains(&k.as_str()));
        for (key, _) in numbers {
            let ranged = Range::of(key).is_some();
            let own = OWN_RULE.contains(&key.as_str());
            assert!(
                ranged != own,
                "`{key}`: a range ({ranged}) or its own rule ({own})"
            );
        }
        for r in RANGES {
            let default = pairs.iter().find(|(k, _)| k == r.key);
            assert!(default.is_some(), "`{}` has a range but is no key", r.key);
            assert_eq!(
                RANGES.iter().filter(|q| q.key == r.key).count(),
                1,
                "{}",
                r.key
            );
            assert!(r.lo < r.hi && r.lo.is_finite() && r.hi.is_finite(), "{r:?}");
        }
        assert_eq!(check_ranges(&tree), Ok(()), "the defaults are in range");
        assert!(Config::default().safety.max_force > 0.0);
        assert!(Config::default().safety.max_moment > 0.0);
    }

    /// Each numeric key set to a huge, a hugely negative or a non-finite value (each component
    /// of an array alike), and an integer key to the largest integer TOML has, is refused by one
    /// line naming the key, the value and the accepted range.
    #[test]
    fn huge_and_non_finite_values_are_refused_naming_key_value_and_range() {
        let defaults = toml::Value::try_from(Config::default()).expect("serializes");
        for r in RANGES {
            let default = r
                .key
                .split('.')
                .try_fold(&defaults, |v, part| v.get(part))
                .expect("a key");
            let values: Vec<(String, &str)> = match default {
                toml::Value::Array(_) => ["1e300", "-1e300", "nan", "inf", "-inf"]
                    .iter()
                    .map(|x| (format!("[0,{x},0]"), *x))
                    .collect(),
                toml::Value::Integer(_) => {
                    vec![("9223372036854775807".into(), "9.223372036854776e18")]
                }
                _ => ["1e300", "-1e300", "nan", "inf", "-inf", "+inf", "-nan"]
                    .iter()
                    .map(|x| (x.to_string(), *x))
                    .collect(),
            };
            for (value, shown) in values {
                let item = format!("{}={value}", r.key);
                let err = sets(&[&item]).expect_err(&item);
                assert_eq!(err.key, r.key, "{item}: {err}");
                let line = err.to_string();
                assert!(!line.contains('\n'), "{item}: one line: {line}");
                assert!(
                    line.contains(&r.describe()),
                    "{item}: names the range: {line}"
                );
                let shown = shown.trim_start_matches('+').replace("nan", "NaN");
                let shown = if shown == "-NaN" {
                    "NaN".to_string()
                } else {
                    shown
                };
                assert!(
                    line.contains(&shown),
                    "{item}: names the value {shown}: {line}"
                );
            }
            // an integer key given a huge number is refused too (by its type)
            if let toml::Value::Integer(_) = default {
                let item = format!("{}=1e300", r.key);
                assert_eq!(sets(&[&item]).expect_err(&item).key, r.key);
            }
        }
        // the bounds take the shipped scenarios' values with room: the realistic arm, a camera
        for ok in [
            "rod.length=0.05",
            "rod.length=100",
            "control.amplitude=2",
            "control.k_v=1e6",
            "estimator.rod.youngs_modulus=3.3e7",
            "sensor.noise_cov=1e-6",
            "safety.max_force=1e12",
        ] {
            sets(&[ok]).expect(ok);
        }
    }

    /// An unknown key is told the keys closest to it and the keys of its section, on one line.
    #[test]
    fn a_typo_is_told_the_closest_keys_and_its_sections_keys() {
        for (item, suggested, listed) in [
            ("rod.lenght=1", Some("`rod.length`"), "[rod] has: "),
            (
                "estimator.proces_noise_v=1",
                Some("`estimator.process_noise_v`"),
                "[estimator] has: ",
            ),
            (
                "estimator.rod.lenth=1",
                Some("`estimator.rod.length`"),
                "[estimator.rod] has: ",
            ),
            ("rdo.length=1", Some("`rod.length`"), "the sections are: "),
            (
                "safety.deadline=5",
                Some("`safety.peer_deadline_ms`"),
                "[safety] has: ",
            ),
            ("sim.zzzzzzzz=1", None, "[sim] has: "),
        ] {
            let err = sets(&[item]).expect_err(item);
            let line = err.to_string();
            assert!(!line.contains('\n'), "{item}: one line: {line}");
            match suggested {
                Some(k) => assert!(
                    line.contains(&format!("did you mean {k}")),
                    "{item}: {line}"
                ),
                None => assert!(!line.contains("did you mean"), "{item}: {line}"),
            }
            assert!(line.contains(listed), "{item}: {line}");
            // the section's keys, not every key of the configuration
            assert!(
                line.len() < 400,
                "{item}: {} characters: {line}",
                line.len()
            );
        }
        let err = sets(&["rod.lenght=1"]).expect_err("typo").to_string();
        assert!(
            err.contains("length, ") || err.contains(", length"),
            "{err}"
        );
        assert!(!err.contains("sim.dt"), "{err}");
    }

    #[test]
    fn a_file_is_checked_like_the_command_line() {
        let dir = std::env::temp_dir().join(format!("rodloop-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let good = dir.join("good.toml");
        std::fs::write(&good, "[rod]\nnodes = 41\n[sim]\ngravity = [0, 0, -9.81]\n")
            .expect("write");
        let c = Config::load(Some(&good), &["rod.nodes=81".into()]).expect("valid file");
        assert_eq!(c.rod.nodes, 81, "--set overrides the file");
        assert_eq!(c.sim.gravity, [0.0, 0.0, -9.81]);
        let bad = dir.join("bad.toml");
        std::fs::write(&bad, "[rod]\nnodse = 41\n").expect("write");
        assert_eq!(
            Config::load(Some(&bad), &[]).expect_err("typo").key,
            "rod.nodse"
        );
        let word = dir.join("word.toml");
        std::fs::write(&word, "[estimator]\ncovariance = \"banded\"\n").expect("write");
        let err = Config::load(Some(&word), &[]).expect_err("not a form");
        assert_eq!(err.key, "estimator.covariance", "{err}");
        assert!(
            err.message.contains("`banded`") && err.message.contains("\"sparse\""),
            "names the value and the accepted words: {err}"
        );
        let broken = dir.join("broken.toml");
        std::fs::write(&broken, "[rod\nnodes = 41\n").expect("write");
        let err = Config::load(Some(&broken), &[]).expect_err("syntax");
        assert!(err.message.contains("line 1"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// `estimator.rod.continuum_inertia` "auto" (the default, or given): the plant's own on the
    /// plant's grid, the continuum's (true) on any other; a boolean given is kept, in a file
    /// or a --set; anything else is one line naming what is accepted.
    #[test]
    fn the_models_inertia_is_decided_by_what_it_stands_for() {
        let inertia = |items: &[&str]| sets(items).expect("valid").estimator.rod.continuum_inertia;
        assert!(
            !inertia(&[]),
            "the default run's model is the plant's own grid"
        );
        assert!(!inertia(&["rod.nodes=41", "estimator.nodes=41"]));
        assert!(inertia(&["rod.nodes=81"]), "a finer plant: the continuum's");
        assert!(inertia(&[
            "rod.nodes=41",
            "estimator.rod.youngs_modulus=3.3e7"
        ]));
        assert!(
            inertia(&["rod.continuum_inertia=true"]),
            "the plant's own choice"
        );
        assert!(inertia(&[
            "rod.nodes=81",
            "estimator.rod.continuum_inertia=\"auto\""
        ]));
        assert!(!inertia(&[
            "rod.nodes=81",
            "estimator.rod.continuum_inertia=false"
        ]));
        assert!(inertia(&["estimator.rod.continuum_inertia=true"]));
        let dir = std::env::temp_dir().join(format!("rodloop-inertia-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let file = dir.join("auto.toml");
        std::fs::write(
            &file,
            "[rod]\nnodes = 41\n[estimator.rod]\ncontinuum_inertia = \"auto\"\n",
        )
        .expect("write");
        let c = Config::load(Some(&file), &[]).expect("a file may say \"auto\"");
        assert!(c.estimator.rod.continuum_inertia);
        let _ = std::fs::remove_dir_all(&dir);
        for bad in ["\"always\"", "1"] {
            let item = format!("estimator.rod.continuum_inertia={bad}");
            let err = sets(&[item.as_str()]).expect_err("not a boolean or \"auto\"");
            assert_eq!(err.key, "estimator.rod.continuum_inertia", "{err}");
            assert!(err.message.contains("true, false or \"auto\""), "{err}");
        }
    }
}
