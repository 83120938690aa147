//! `rodloop bench envelope`: the loop's robustness envelope. Each scenario of the matrix (the
//! paper's, an uncertain start, a wrong start, harsher swings, a bent setpoint, other sensor
//! noises) runs single-process and deterministic for each seed, two at a time (one on each
//! core), and is judged by what a person trusting the loop with an arm asks: did it converge,
//! how close does it track, how well does the filter know the arm, and does the filter know
//! how well it knows it (its consistency).

use plotters::prelude::*;
use rodloop_controller::tracking::{Controller, SupErrors};
use rodloop_recorder::{estimation_errors, max_errors};
use rodloop_report::RunError;
use rodloop_runtime::closed_loop::SingleLoop;
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::V3;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// One row of the matrix: `--set` overrides of the default configuration.
pub struct Scenario {
    pub name: &'static str,
    /// The name short enough for the figure's margin.
    pub label: &'static str,
    pub sets: &'static [&'static str],
    /// Whether the filter is expected to be consistent (all rows but the harsh swing, where
    /// linearization error is large by design).
    pub consistent: bool,
    /// The plant under [`DISTURBANCE`] and the filter's process noise the one it implies
    /// (`rodloop_shared::disturbance::process_noise_for_disturbance`): the truth has the noise
    /// the filter assumes, and the filter's consistency is testable.
    pub disturbed: bool,
    /// What the row's NEES is held to.
    pub nees: NeesTarget,
}

/// What a row's positions' NEES per dimension is held to (issue 37's consistency targets).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NeesTarget {
    /// Nothing: the truth has none of the noise the filter assumes (an undisturbed arm), so
    /// the filter is conservative by construction, or the row is inconsistent by design.
    None,
    /// Inside the 95 % χ² band: the model is the plant and the truth has the filter's noise.
    Band,
    /// Not overconfident: NEES/d at most this (a model error).
    AtMost(f64),
    /// Not overconfident: NEES/d not above its 95 % band (a start the filter is unsure of,
    /// the model the plant's).
    NotAbove,
}

impl NeesTarget {
    /// Whether `nees` meets the target (`None`: no target, met).
    pub fn met(self, nees: &Nees) -> bool {
        match self {
            NeesTarget::None => true,
            NeesTarget::Band => nees.consistent,
            NeesTarget::AtMost(x) => nees.per_dim <= x,
            NeesTarget::NotAbove => nees.per_dim <= nees.hi,
        }
    }

    fn describe(self) -> String {
        match self {
            NeesTarget::None => "—".into(),
            NeesTarget::Band => "in band".into(),
            NeesTarget::AtMost(x) => format!("≤ {x}"),
            NeesTarget::NotAbove => "not above band".into(),
        }
    }
}

/// Not overconfident beyond this factor: the rows whose model is not the arm.
const MODEL_ERROR: NeesTarget = NeesTarget::AtMost(3.0);

/// The disturbed rows' plant: a random force and moment per unit length, σ_f = 0.08 N/m per
/// √Hz, σ_l = 8e-5 N·m/m per √Hz, white (docs/estimator.md, "Process noise from a
/// disturbance"): on the paper's rod q_v = 1.01e-3 m²/s³, q_ω = 0.101 rad²/s³.
pub const DISTURBANCE: [&str; 2] = ["sim.disturbance_force=0.08", "sim.disturbance_moment=8e-5"];

/// The uncertain start: the filter starts where it believes the arm is, this unsure of it.
const UNCERTAIN: [&str; 4] = [
    "estimator.initial_std_p=0.01",
    "estimator.initial_std_eta=0.05",
    "estimator.initial_std_v=0.3",
    "estimator.initial_std_w=1",
];

/// The wrong start: uncertain, and the arm bent and turning where the filter believes it
/// straight and at rest.
const WRONG_START: [&str; 6] = join(
    UNCERTAIN,
    [
        "sim.initial_curvature=[0.2,0,0]",
        "sim.initial_spin=[0.5,0,0]",
    ],
);

/// The matrix, in the order of its rows (docs/envelope.md numbers them): 1–8 the paper's arm
/// and its neighbours, 9–15 the estimator of a real arm, 16–25 rows 1–8, 11 and 12 under the
/// disturbance with the process noise it implies, 26–33 the model-error box (row 9 is its
/// ninth point: plant 81, estimator 21, no parameter error). Every row runs the shipped
/// defaults but for what it names.
pub const SCENARIOS: [Scenario; 34] = [
    Scenario {
        name: "paper",
        label: "paper",
        sets: &PAPER_Q,
        consistent: true,
        disturbed: false,
        nees: NeesTarget::None,
    },
    Scenario {
        name: "uncertain start",
        label: "uncertain start",
        sets: &UNCERTAIN,
        consistent: true,
        disturbed: false,
        nees: NeesTarget::NotAbove,
    },
    Scenario {
        name: "wrong start (arc 0.2/m, spin 0.5 rad/s)",
        label: "wrong start (arc 0.2/m, spin 0.5 rad/s)",
        sets: &WRONG_START,
        consistent: true,
        disturbed: false,
        nees: NeesTarget::NotAbove,
    },
    Scenario {
        name: "swing amplitude 1",
        label: "swing amplitude 1",
        sets: &["control.amplitude=1"],
        consistent: true,
        disturbed: false,
        nees: NeesTarget::None,
    },
    Scenario {
        name: "harsh swing (amplitude 2, offset 1, phase 0)",
        label: "harsh swing (amplitude 2, offset 1, phase 0)",
        sets: &HARSH,
        consistent: false,
        disturbed: false,
        nees: NeesTarget::None,
    },
    Scenario {
        name: "setpoint to a bent arc (offset 1)",
        label: "setpoint to a bent arc (offset 1)",
        sets: &SETPOINT,
        consistent: true,
        disturbed: false,
        nees: NeesTarget::None,
    },
    Scenario {
        name: "sensor noise 1e-4 m²",
        label: "sensor noise 1e-4 m²",
        sets: &["sensor.noise_cov=1e-4"],
        consistent: true,
        disturbed: false,
        nees: NeesTarget::None,
    },
    Scenario {
        name: "sensor noise 0.05 m²",
        label: "sensor noise 0.05 m²",
        sets: &["sensor.noise_cov=0.05"],
        consistent: true,
        disturbed: false,
        nees: NeesTarget::None,
    },
    // rows 9–15: the estimator of a real arm (its own grid and parameters, a camera's markers)
    Scenario {
        name: "plant 81 nodes, estimator 21 (its inertia the continuum's, \"auto\")",
        label: "plant 81 nodes, estimator 21",
        sets: &PLANT_81,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "plant 41, estimator E +10 %, ρ −5 %, process noise 1e-2, 1e-1, a gain every tick",
        label: "plant 41, estimator E +10 %, ρ −5 %",
        sets: &MISMODELED,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "markers at the estimator's nodes, 200 Hz, 10 ms late",
        label: "markers at the nodes, 200 Hz, 10 ms late",
        sets: &CAMERA_200,
        consistent: true,
        disturbed: false,
        nees: NeesTarget::None,
    },
    Scenario {
        name: "markers every 0.1 m (5, the tip included; the base is clamped), 100 Hz",
        label: "5 markers every 0.1 m, 100 Hz",
        sets: &MARKERS_6,
        consistent: true,
        disturbed: false,
        nees: NeesTarget::None,
    },
    Scenario {
        name: "realistic: plant 81, estimator 21 with E +10 % and ρ −5 %, markers every 0.1 m at 100 Hz, 10 ms late",
        label: "realistic: rows 9, 10, 12, 10 ms late",
        sets: &REALISTIC,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "realistic, uncertain start",
        label: "realistic, uncertain start",
        sets: &REALISTIC_UNCERTAIN,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "realistic with a tracker (σ = 1 mm), the material estimated, process noise 1e-2, 1e-1",
        label: "realistic, a tracker, the material estimated",
        sets: &REALISTIC_TRACKER,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    // rows 16–25: rows 1–8, 11, 12 under the disturbance, Q the one it implies
    Scenario {
        name: "paper, disturbed",
        label: "paper, disturbed",
        sets: &PAPER_Q,
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "uncertain start, disturbed",
        label: "uncertain start, disturbed",
        sets: &UNCERTAIN,
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "wrong start (arc 0.2/m, spin 0.5 rad/s), disturbed",
        label: "wrong start (arc 0.2/m, spin 0.5 rad/s), disturbed",
        sets: &WRONG_START,
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "swing amplitude 1, disturbed",
        label: "swing amplitude 1, disturbed",
        sets: &["control.amplitude=1"],
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "harsh swing (amplitude 2, offset 1, phase 0), disturbed",
        label: "harsh swing (amplitude 2, offset 1, phase 0), disturbed",
        sets: &HARSH,
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "setpoint to a bent arc (offset 1), disturbed",
        label: "setpoint to a bent arc (offset 1), disturbed",
        sets: &SETPOINT,
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "sensor noise 1e-4 m², disturbed",
        label: "sensor noise 1e-4 m², disturbed",
        sets: &["sensor.noise_cov=1e-4"],
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "sensor noise 0.05 m², disturbed",
        label: "sensor noise 0.05 m², disturbed",
        sets: &["sensor.noise_cov=0.05"],
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "markers at the estimator's nodes, 200 Hz, 10 ms late, disturbed",
        label: "markers at the nodes, 200 Hz, 10 ms late, disturbed",
        sets: &CAMERA_200,
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    Scenario {
        name: "markers every 0.1 m (5, the tip included; the base is clamped), 100 Hz, disturbed",
        label: "5 markers every 0.1 m, 100 Hz, disturbed",
        sets: &MARKERS_6,
        consistent: true,
        disturbed: true,
        nees: NeesTarget::Band,
    },
    // rows 26–33: the model-error box, the defaults only (plant 41, estimator 21)
    Scenario {
        name: "box: plant 41, estimator E −15 %, ρ −6 %",
        label: "box: plant 41, estimator E −15 %, ρ −6 %",
        sets: &BOX_EM15_RM6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "box: plant 41, estimator E −15 %, ρ +6 %",
        label: "box: plant 41, estimator E −15 %, ρ +6 %",
        sets: &BOX_EM15_RP6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "box: plant 41, estimator E −10 %, ρ −6 %",
        label: "box: plant 41, estimator E −10 %, ρ −6 %",
        sets: &BOX_EM10_RM6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "box: plant 41, estimator E −10 %, ρ +6 %",
        label: "box: plant 41, estimator E −10 %, ρ +6 %",
        sets: &BOX_EM10_RP6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "box: plant 41, estimator E +10 %, ρ −6 %",
        label: "box: plant 41, estimator E +10 %, ρ −6 %",
        sets: &BOX_EP10_RM6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "box: plant 41, estimator E +10 %, ρ +6 %",
        label: "box: plant 41, estimator E +10 %, ρ +6 %",
        sets: &BOX_EP10_RP6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "box: plant 41, estimator E +15 %, ρ −6 %",
        label: "box: plant 41, estimator E +15 %, ρ −6 %",
        sets: &BOX_EP15_RM6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "box: plant 41, estimator E +15 %, ρ +6 %",
        label: "box: plant 41, estimator E +15 %, ρ +6 %",
        sets: &BOX_EP15_RP6,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
    Scenario {
        name: "realistic with a tip IMU (500 Hz, gyro 0.01 rad/s/√Hz)",
        label: "realistic, a tip IMU",
        sets: &REALISTIC_IMU,
        consistent: true,
        disturbed: false,
        nees: MODEL_ERROR,
    },
];

const HARSH: [&str; 3] = ["control.amplitude=2", "control.offset=1", "control.phase=0"];
const SETPOINT: [&str; 2] = ["control.trajectory=\"setpoint\"", "control.offset=1"];
/// The box's corners: the arm's E = 3.0e7 Pa, ρ = 2000 kg/m³; the model's E off by ±10 %,
/// ±15 % and ρ by ±6 %.
const BOX_EM15_RM6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=2.55e7",
    "estimator.rod.density=1880",
];
const BOX_EM15_RP6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=2.55e7",
    "estimator.rod.density=2120",
];
const BOX_EM10_RM6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=2.7e7",
    "estimator.rod.density=1880",
];
const BOX_EM10_RP6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=2.7e7",
    "estimator.rod.density=2120",
];
const BOX_EP10_RM6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=3.3e7",
    "estimator.rod.density=1880",
];
const BOX_EP10_RP6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=3.3e7",
    "estimator.rod.density=2120",
];
const BOX_EP15_RM6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=3.45e7",
    "estimator.rod.density=1880",
];
const BOX_EP15_RP6: [&str; 3] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=3.45e7",
    "estimator.rod.density=2120",
];

/// The realistic row with one IMU at the tip, its gyro read with each marker frame
/// (docs/driver.md, "IMU frames").
const REALISTIC_IMU: [&str; 9] = join(REALISTIC, IMU_TIP);
const IMU_TIP: [&str; 3] = [
    "sensor.imus=[0.5]",
    "sensor.imu_rate_hz=500",
    "sensor.gyro_noise=0.01",
];

/// The paper's filter: no process noise (the default has some, for a model that is not the
/// arm).
const PAPER_Q: [&str; 2] = ["estimator.process_noise_v=0", "estimator.process_noise_w=0"];
/// A finer plant is a model error too (the discretization's): the coarse grid's lumped masses
/// make its first mode 0.13 % too heavy, so its estimator, a model of a finer arm, takes the
/// continuum's inertia — what `estimator.rod.continuum_inertia = "auto"` (the default) gives a
/// grid other than the plant's: without it no process noise meets the 1 % target on every seed
/// (docs/decisions/0007-continuum-inertia.md).
const PLANT_81: [&str; 1] = ["rod.nodes=81"];
/// A model known to be off by ~10 % runs with the process noise that covers it
/// (docs/decisions/0012-process-noise-defaults.md), and with a gain every tick: the exact
/// filter, which approximates nothing. A gain every 2 ticks converges here too, its covariance
/// linearized tick by tick (docs/decisions/0008-every-k-linearized-per-tick.md).
const MISMODELED: [&str; 6] = [
    "rod.nodes=41",
    "estimator.rod.youngs_modulus=3.3e7",
    "estimator.rod.density=1900",
    "estimator.process_noise_v=1e-2",
    "estimator.process_noise_w=1e-1",
    "estimator.gain_every=1",
];
const CAMERA_200: [&str; 2] = ["sensor.rate_hz=200", "sensor.latency_ms=10"];
const MARKERS_6: [&str; 2] = ["sensor.markers=5", "sensor.rate_hz=100"];
const REALISTIC: [&str; 6] = [
    "rod.nodes=81",
    "estimator.rod.youngs_modulus=3.3e7",
    "estimator.rod.density=1900",
    "sensor.markers=5",
    "sensor.rate_hz=100",
    "sensor.latency_ms=10",
];
const REALISTIC_UNCERTAIN: [&str; 10] = join(REALISTIC, UNCERTAIN);
/// The realistic row with a motion-capture tracker's noise instead of the paper's 0.14 m: the
/// frames then carry enough to learn the material (`rodloop bench identifiability`: its
/// Cramér–Rao bound leaves the final position 0.04 mm, against 7.7 mm with σ = 0.14 m), so the
/// filter estimates it (`estimator.material`), with row 2's process noise for the model's
/// error while it is unknown.
const REALISTIC_TRACKER: [&str; 10] = join(
    REALISTIC,
    [
        "sensor.noise_cov=1e-6",
        "estimator.material=estimated",
        "estimator.process_noise_v=1e-2",
        "estimator.process_noise_w=1e-1",
    ],
);

/// `a` then `b`, one list of overrides.
const fn join<const A: usize, const B: usize, const C: usize>(
    a: [&'static str; A],
    b: [&'static str; B],
) -> [&'static str; C] {
    assert!(A + B == C, "the joined list's length");
    let mut out = [""; C];
    let mut i = 0;
    while i < C {
        out[i] = if i < A { a[i] } else { b[i - A] };
        i += 1;
    }
    out
}

#[derive(clap::Args, Clone)]
pub struct EnvelopeArgs {
    /// Seeds of every scenario (sim.seed = 1..=N).
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// Simulated seconds of every run.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// The rows to run, numbered as in the table (default: all), e.g. `--rows 1,3`.
    #[arg(long, value_delimiter = ',')]
    pub rows: Vec<usize>,
    /// Override one key in every scenario after its own, e.g. `--set estimator.process_noise_v=1e-2`;
    /// repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run nothing: redraw envelope.md and envelope.svg in --out from an existing
    /// envelope.json.
    #[arg(long, value_name = "FILE")]
    pub from: Option<PathBuf>,
    /// Also write the table as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Folder for envelope.md, envelope.json and envelope.svg.
    #[arg(long, value_name = "DIR", default_value = "runs/envelope")]
    pub out: PathBuf,
}

/// The time-averaged normalized estimation error squared of the positions (Bar-Shalom, Li &
/// Kirubarajan, *Estimation with Applications to Tracking and Navigation*, §5.4.2): ε_k =
/// ẽ_kᵀ P_k⁻¹ ẽ_k over the d = 3(n − 1) free position coordinates, sampled every
/// [`NEES_EVERY_S`] after [`SETTLED_S`]; for a consistent filter with independent samples
/// K·ε̄ ~ χ²(K·d), so ε̄/d lies in [lo, hi] with 95 % probability. Samples 10 ms apart are not
/// independent — they share the slow modes' errors, whose correlation time is a good part of a
/// second — and the band of K·d degrees of freedom is then far narrower than the seeds' spread
/// of an exact filter. The band is that of the effective degrees of freedom ν_eff the run's own
/// samples show, by batch means (Law & Kelton, *Simulation Modeling and Analysis*, §9.5.3):
/// the K samples of ε/d in B = [`BATCHES`] consecutive batches, their means' variance s²/B the
/// time average's, and a χ² of mean m and variance 2m²/ν gives ν_eff = 2 ε̄²/(s²/B), at most K·d;
/// lo, hi are χ²(ν_eff)'s 2.5 % and 97.5 % quantiles over ν_eff.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Nees {
    pub per_dim: f64,
    pub lo: f64,
    pub hi: f64,
    pub samples: u64,
    pub dim: usize,
    /// ν_eff of the band (K·d for independent samples).
    #[serde(default)]
    pub dof: f64,
    pub consistent: bool,
    /// "consistent"; "conservative" below the band (P larger than the errors it has);
    /// "overconfident" above it (errors larger than P says: the dangerous side).
    pub verdict: String,
}

/// One run of one scenario.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Outcome {
    pub row: usize,
    pub scenario: String,
    pub seed: u64,
    /// "converged", "not converged" or "diverged".
    pub status: String,
    pub diverged_tick: Option<u64>,
    pub reason: Option<String>,
    pub initial_tracking: SupErrors,
    pub final_tracking: SupErrors,
    /// Final tracking error over initial, p and R.
    pub ratio_p: f64,
    #[serde(rename = "ratio_R")]
    pub ratio_r: f64,
    /// The estimation error's sup over the last second (what "below twice the final
    /// estimation error" compares with).
    pub final_estimation: SupErrors,
    /// The estimation error's sup after [`SETTLED_S`].
    pub max_estimation_after_1s: SupErrors,
    pub nees: Nees,
    /// With `estimator.material = "estimated"`: the scales of `estimator.rod`'s bending
    /// stiffness and density the filter ends with.
    #[serde(default)]
    pub material: Option<[f64; 2]>,
    /// Seed 1 of a row whose model's material is not the arm's: the Cramér–Rao bound of its
    /// final position (`rodloop bench identifiability`) beside the run's own errors.
    #[serde(default)]
    pub efficiency: Option<Efficiency>,
}

/// A run's final position error against the Cramér–Rao bound of its sensor on the arm's
/// material (`crate::identifiability::bound`: what any estimator not given the material is
/// left with at the worst node).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Efficiency {
    /// The bound at the worst node, m.
    pub bound_m: f64,
    /// The run's final estimation error (the worst node's, at the last tick) and its final
    /// tracking error (sup over the nodes), m.
    pub estimation_m: f64,
    pub tracking_m: f64,
    /// The estimation error over the bound (1: efficient), and the tracking error over it
    /// (the floor the bound implies for the tracking).
    pub estimation_over_bound: f64,
    pub tracking_over_bound: f64,
}

/// Whether the row's model's material differs from its plant's (then its efficiency is
/// bounded: the estimator does not know what the arm is made of).
pub fn has_material_error(row: usize) -> bool {
    let Some(scenario) = SCENARIOS.get(row.wrapping_sub(1)) else {
        return false;
    };
    if scenario.disturbed {
        // the bound holds for the frames' noise alone; a disturbed arm's frames carry more
        return false;
    }
    match config(scenario, 1, 1.0, &[]) {
        Ok(c) => {
            c.estimator.rod.youngs_modulus != c.rod.youngs_modulus
                || c.estimator.rod.density != c.rod.density
        }
        Err(_) => false,
    }
}

/// The estimate is judged from this time on (the filter's transient is excluded).
pub const SETTLED_S: f64 = 1.0;
/// Batches of the NEES samples whose means give the time average's variance ([`Nees`]).
pub const BATCHES: usize = 10;
/// NEES samples this far apart (at least).
pub const NEES_EVERY_S: f64 = 0.01;
/// Ticks of errors kept for the NEES of a posterior that comes late (a covariance thread's is
/// up to 2k + d ticks old: gain every k, gain delay d).
const RING: usize = 512;

/// χ²(ν) quantile by the Wilson–Hilferty approximation, χ²_q ≈ ν(1 − 2/(9ν) + z_q √(2/(9ν)))³
/// (Johnson, Kotz & Balakrishnan, *Continuous Univariate Distributions* 1, eq. 18.24); its
/// relative error is below 1e-3 for ν ≥ 100, and ν = K·d is in the thousands here.
fn chi2_quantile(nu: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * nu);
    nu * (1.0 - a + z * a.sqrt()).powi(3)
}

/// ẽᵀ P⁻¹ ẽ by a Cholesky factorization of the positions' block of P, and the dimension it
/// is over (d). A block of rank r < d — the reduced subspace's prolonged Φ_p P_z Φ_pᵀ, of rank
/// 3(M_c − 1) for M_c control nodes — is inverted on its range: ẽᵀ P⁺ ẽ = Σ_i (u_iᵀẽ)²/λ_i over
/// its eigenpairs with λ_i > 1e-10·λ_max, a χ²(r) variable for a consistent filter (the
/// Moore–Penrose form of the NEES for a singular Gaussian: Rao, *Linear Statistical Inference
/// and its Applications*, §8a.4); the error outside the range, which the filter claims is zero,
/// is not in it.
fn nees_sample(p_block: &[f64], err: &[f64]) -> Option<(f64, usize)> {
    let d = err.len();
    let p = nalgebra::DMatrix::from_column_slice(d, d, p_block);
    let e = nalgebra::DVector::from_column_slice(err);
    if let Some(chol) = p.clone().cholesky() {
        return Some((e.dot(&chol.solve(&e)), d));
    }
    let eig = p.symmetric_eigen();
    let max = eig.eigenvalues.max();
    if max.is_nan() || max <= 0.0 {
        return None;
    }
    let (mut sum, mut rank) = (0.0, 0);
    for (i, &l) in eig.eigenvalues.iter().enumerate() {
        if l > 1e-10 * max {
            sum += eig.eigenvectors.column(i).dot(&e).powi(2) / l;
            rank += 1;
        }
    }
    Some((sum, rank))
}

/// The configuration of a scenario's run: the shipped defaults, its overrides, the seed and
/// duration — the filter users run (its form, gain interval, gain delay and catch-up) unless
/// the row names another. A disturbed row adds [`DISTURBANCE`] and then the process noise it
/// implies on the row's model (`process_noise_for_disturbance`, after `extra`, so that a
/// `--set` of the model is mapped too).
pub fn config(
    scenario: &Scenario,
    seed: u64,
    duration: f64,
    extra: &[String],
) -> Result<Config, String> {
    let mut sets: Vec<String> = scenario.sets.iter().map(|s| s.to_string()).collect();
    if scenario.disturbed {
        sets.extend(DISTURBANCE.iter().map(|s| s.to_string()));
    }
    sets.extend(extra.iter().cloned());
    sets.extend([
        format!("sim.seed={seed}"),
        format!("sim.duration={duration}"),
        "output.record=false".to_string(),
    ]);
    let config = Config::load(None, &sets).map_err(|e| e.to_string())?;
    if !scenario.disturbed {
        return Ok(config);
    }
    let (q_v, q_w) = rodloop_shared::disturbance::process_noise_for_disturbance(&config);
    sets.extend([
        format!("estimator.process_noise_v={q_v:e}"),
        format!("estimator.process_noise_w={q_w:e}"),
    ]);
    Config::load(None, &sets).map_err(|e| e.to_string())
}

/// The rows asked for, the duration and every row's configuration, checked before anything
/// runs (`bench envelope`'s and `bench identifiability`'s).
pub fn check(rows: &[usize], seed: u64, duration: f64, extra: &[String]) -> Result<(), String> {
    if let Some(bad) = rows.iter().find(|r| **r == 0 || **r > SCENARIOS.len()) {
        return Err(format!(
            "--rows: no row {bad}; accepted: 1 to {} (the envelope's rows)",
            SCENARIOS.len()
        ));
    }
    if !(duration.is_finite() && duration > 0.0) {
        return Err(format!(
            "--duration {duration}: accepted: a positive number of seconds"
        ));
    }
    for &r in rows {
        config(&SCENARIOS[r - 1], seed, duration, extra).map_err(|e| format!("row {r}: {e}"))?;
    }
    Ok(())
}

/// Runs one scenario with one seed.
/// `extra`: `--set` overrides applied after the scenario's own.
///
/// Long because one loop gathers every column of the row's outcome (tracking, estimation,
/// NEES per dimension) tick by tick, as the recorder does for a run.
pub fn run_one(row: usize, seed: u64, duration: f64, extra: &[String]) -> Result<Outcome, String> {
    let scenario = &SCENARIOS[row - 1];
    let config = config(scenario, seed, duration, extra)?;
    let mut l = SingleLoop::new(&config).map_err(|e| e.to_string())?;
    let mut tracker: Controller =
        rodloop_controller::role::controller(&config).map_err(|e| e.to_string())?;
    // tracking and estimation are measured on the estimator's grid, against the truth
    // interpolated there
    let model = config.model_rod();
    let grid = rodloop_shared::cosserat::Grid::new(model.length, model.nodes);
    let to_model =
        rodloop_shared::grids::Interpolation::nodes_of(&l.driver.simulator().model().grid, &grid);
    let n = model.nodes;
    let d = 3 * (n - 1);
    let mut plant_truth = l.driver.simulator().state().clone();
    let mut truth = rodloop_shared::cosserat::RodState::straight(
        &grid,
        &rodloop_shared::cosserat::V3::zeros(),
        &nalgebra::Matrix3::identity(),
    );
    // the NEES compares the posterior P_j of the tick j the filter names
    // (`Ekf::covariance_tick`) with that tick's error, kept in a ring of the last RING ticks
    // (a covariance thread's posterior is some ticks old): the estimate after tick j's update
    // and the truth at j; with late frames, the estimate a frame captured at j corrected there
    // (`Ekf::captured_estimate`) and the truth at j
    let late = config.latency_ticks() > 0;
    let mut p_block = vec![0.0; d * d];
    let mut err = vec![0.0; d];
    // (the tick an entry is of, the error then)
    let mut ring = vec![(u64::MAX, vec![0.0; d]); RING];
    let mut truths = vec![vec![V3::zeros(); n]; RING];
    let mut last_captured: Option<u64> = None;
    let mut last_sampled: Option<u64> = None;
    let dt = config.sim.dt;
    let ticks = config.ticks();
    // a run shorter than 2 s (a smoke test) is judged on its second half
    let settled = (SETTLED_S.min(0.5 * duration) / dt).round() as u64;
    let last_second = ticks.saturating_sub((1.0 / dt).round() as u64);
    let nees_every = ((NEES_EVERY_S / dt).round() as u64).max(1);
    let (mut initial, mut last) = (SupErrors::default(), SupErrors::default());
    let (mut final_est, mut max_est) = (SupErrors::default(), SupErrors::default());
    let (mut nees_sum, mut nees_n, mut nees_rank) = (0.0, 0u64, 0u64);
    // every sample of ε/r (r its dimension), for the batch means
    let mut nees_series: Vec<f64> = Vec::with_capacity(ticks as usize / nees_every as usize + 1);
    let mut diverged: Option<(u64, String)> = None;
    let ran = l.run(|l, t| {
        let k = t.k;
        l.t.state(&mut plant_truth);
        to_model.state(&plant_truth, &mut truth);
        let tracking = tracker.errors(&truth, k as f64 * dt);
        if k == 0 {
            initial = tracking;
        }
        last = tracking;
        if !(tracking.p.is_finite() && tracking.r.is_finite()) || tracking.p > 10.0 {
            diverged = Some((
                k,
                "the arm left its workspace (tracking error > 10 m)".into(),
            ));
            return ControlFlow::Break(());
        }
        if let Some(est) = &l.estimator {
            let x = est.ekf().estimate();
            let e = estimation_errors(x, &truth);
            if k >= settled {
                max_errors(&mut max_est, &e);
            }
            if k >= last_second {
                max_errors(&mut final_est, &e);
            }
            // tick k's error, for the NEES of its posterior when it comes
            let at = |j: u64| (j % RING as u64) as usize;
            for (a, t) in truths[at(k)].iter_mut().enumerate() {
                *t = truth.position(a);
            }
            let captured = est.ekf().captured_estimate();
            let (of, estimate): (u64, &[V3]) = match (late, captured) {
                (false, _) => (k, &[]),
                (true, Some((c, x_c))) if last_captured != Some(c) && k - c < RING as u64 => {
                    last_captured = Some(c);
                    (c, x_c)
                }
                (true, _) => (u64::MAX, &[]),
            };
            if of != u64::MAX {
                let slot = &mut ring[at(of)];
                slot.0 = of;
                for a in 1..n {
                    let x_a = match late {
                        true => estimate[a],
                        false => x.position(a),
                    };
                    let r = x_a - truths[at(of)][a];
                    slot.1[3 * (a - 1)..3 * a].copy_from_slice(r.as_slice());
                }
            }
            if let Some(j) = est.ekf().covariance_tick().filter(|&j| {
                j >= settled
                    && ring[at(j)].0 == j
                    && last_sampled.is_none_or(|l| j >= l + nees_every)
            }) {
                // P_j's positions: the dense block, or the reduced subspace's prolonged
                // (Φ_p P_z Φ_pᵀ, `Ekf::position_covariance`)
                est.ekf().position_covariance(&mut p_block);
                err.copy_from_slice(&ring[at(j)].1);
                if let Some((s, r)) = nees_sample(&p_block, &err) {
                    nees_sum += s;
                    nees_n += 1;
                    nees_rank += r as u64;
                    nees_series.push(s / r.max(1) as f64);
                }
                last_sampled = Some(j);
            }
        }
        ControlFlow::Continue(())
    });
    if let Err(broke) = ran {
        diverged = Some(divergence(broke.tick, broke.error));
    }
    // the dimension the samples are over: d, or the reduced subspace's rank
    let mut nees = nees_of(
        nees_sum,
        nees_n,
        match nees_n {
            0 => d,
            n => ((nees_rank as f64) / n as f64).round() as usize,
        },
    );
    with_batch_means(&mut nees, &nees_series);
    let ratio_p = last.p / initial.p;
    let ratio_r = last.r / initial.r;
    let converged = |ratio: f64, fin: f64, est: f64| ratio < 0.01 || fin < 2.0 * est;
    let status = match &diverged {
        Some(_) => "diverged",
        None if converged(ratio_p, last.p, final_est.p)
            && converged(ratio_r, last.r, final_est.r) =>
        {
            "converged"
        }
        None => "not converged",
    };
    Ok(Outcome {
        row,
        scenario: scenario.name.to_string(),
        seed,
        status: status.to_string(),
        diverged_tick: diverged.as_ref().map(|d| d.0),
        reason: diverged.map(|d| d.1),
        initial_tracking: initial,
        final_tracking: last,
        ratio_p,
        ratio_r,
        final_estimation: final_est,
        max_estimation_after_1s: max_est,
        nees,
        material: l
            .estimator
            .as_ref()
            .and_then(|e| e.ekf().material_estimator())
            .map(|m| m.scales()),
        efficiency: None,
    })
}

fn divergence(k: u64, e: RunError) -> (u64, String) {
    match e {
        RunError::Role { tick, reason, role } => (tick, format!("{role}: {reason}")),
        other => (k, other.to_string()),
    }
}

/// The band of `nees` from the effective degrees of freedom of its samples `series` (ε/d, in
/// order) by batch means ([`Nees`]); left as it is with fewer than 2 samples a batch.
fn with_batch_means(nees: &mut Nees, series: &[f64]) {
    let per = series.len() / BATCHES;
    if per < 2 {
        return;
    }
    let means: Vec<f64> = series
        .chunks_exact(per)
        .take(BATCHES)
        .map(|c| c.iter().sum::<f64>() / per as f64)
        .collect();
    let b = means.len() as f64;
    let m = means.iter().sum::<f64>() / b;
    let var_of_mean = means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (b - 1.0) / b;
    if var_of_mean.is_nan() || var_of_mean <= 0.0 {
        return;
    }
    let nu = (2.0 * m * m / var_of_mean).min(nees.dof);
    nees.dof = nu;
    nees.lo = chi2_quantile(nu, -1.959964) / nu;
    nees.hi = chi2_quantile(nu, 1.959964) / nu;
    nees.consistent = nees.per_dim >= nees.lo && nees.per_dim <= nees.hi;
    nees.verdict = verdict(nees.per_dim, nees.lo, nees.hi);
}

fn verdict(x: f64, lo: f64, hi: f64) -> String {
    match x {
        x if x < lo => "conservative",
        x if x > hi => "overconfident",
        _ => "consistent",
    }
    .to_string()
}

fn nees_of(sum: f64, samples: u64, dim: usize) -> Nees {
    if samples == 0 {
        return Nees {
            dim,
            ..Nees::default()
        };
    }
    let (k, d) = (samples as f64, dim as f64);
    let nu = k * d;
    // 95 %: z = ±1.959964
    let lo = chi2_quantile(nu, -1.959964) / nu;
    let hi = chi2_quantile(nu, 1.959964) / nu;
    let per_dim = sum / k / d;
    Nees {
        per_dim,
        lo,
        hi,
        samples,
        dim,
        dof: nu,
        consistent: per_dim >= lo && per_dim <= hi,
        verdict: verdict(per_dim, lo, hi),
    }
}

/// Runs the matrix: every selected row with every seed, on two worker threads pinned one to
/// each core, the outcomes in row and seed order.
pub fn run(args: &EnvelopeArgs) -> Result<Vec<Outcome>, String> {
    if let Some(path) = &args.from {
        let text =
            std::fs::read_to_string(path).map_err(|e| format!("--from {}: {e}", path.display()))?;
        return serde_json::from_str(&text)
            .map_err(|e| format!("--from {}: not an envelope.json ({e})", path.display()));
    }
    let rows: Vec<usize> = match args.rows.is_empty() {
        true => (1..=SCENARIOS.len()).collect(),
        false => args.rows.clone(),
    };
    if args.seeds == 0 {
        return Err("--seeds: 0 runs nothing; accepted: 1 or more".into());
    }
    check(&rows, 1, args.duration, &args.sets)?;
    // seed 1's bound of each row with a material error first (the longest jobs), then the runs
    let jobs: Vec<(usize, u64)> = rows
        .iter()
        .filter(|&&r| has_material_error(r))
        .map(|&r| (r, 0))
        .chain(
            rows.iter()
                .flat_map(|&r| (1..=args.seeds).map(move |s| (r, s))),
        )
        .collect();
    let next = Mutex::new(0usize);
    let results: Mutex<Vec<Option<Job>>> = Mutex::new(vec![None; jobs.len()]);
    std::thread::scope(|scope| {
        for core in 0..2 {
            let (jobs, next, results) = (&jobs, &next, &results);
            scope.spawn(move || {
                rodloop_telemetry::pinning::pin_to(core);
                loop {
                    let i = {
                        let mut n = next.lock().unwrap_or_else(|p| p.into_inner());
                        *n += 1;
                        *n - 1
                    };
                    let Some(&(row, seed)) = jobs.get(i) else {
                        break;
                    };
                    let done = match seed {
                        0 => Job::Bound(crate::identifiability::bound(
                            row,
                            1,
                            args.duration,
                            0.05,
                            &args.sets,
                            crate::identifiability::STEP,
                        )),
                        _ => Job::Run(run_one(row, seed, args.duration, &args.sets)),
                    };
                    eprintln!(
                        "rodloop: envelope row {row} {}: {}",
                        match seed {
                            0 => "bound".to_string(),
                            s => format!("seed {s}"),
                        },
                        match &done {
                            Job::Run(Ok(o)) => o.status.clone(),
                            Job::Bound(Ok(b)) => format!("{:.3e} m", b.final_position_std_m),
                            Job::Run(Err(e)) | Job::Bound(Err(e)) => e.clone(),
                        }
                    );
                    results.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(done);
                }
            });
        }
    });
    let results = results.into_inner().unwrap_or_else(|p| p.into_inner());
    let mut bounds = Vec::new();
    let mut outcomes = Vec::new();
    for (job, result) in jobs.iter().zip(results) {
        match result {
            Some(Job::Bound(b)) => bounds.push((job.0, b?)),
            Some(Job::Run(o)) => outcomes.push(o?),
            None => return Err("a run did not report".into()),
        }
    }
    for o in outcomes.iter_mut().filter(|o| o.seed == 1) {
        if let Some((_, b)) = bounds.iter().find(|(r, _)| *r == o.row) {
            // the bound's run is the row's seed 1 itself (deterministic), its errors at the end
            let bound = b.final_position_std_m;
            o.efficiency = Some(Efficiency {
                bound_m: bound,
                estimation_m: b.final_estimation_p_m,
                tracking_m: b.final_tracking_p_m,
                estimation_over_bound: b.final_estimation_p_m / bound,
                tracking_over_bound: b.final_tracking_p_m / bound,
            });
        }
    }
    Ok(outcomes)
}

/// A job's result: a row's run with one seed, or seed 1's Cramér–Rao bound.
#[derive(Clone)]
enum Job {
    Run(Result<Outcome, String>),
    Bound(Result<crate::identifiability::Bound, String>),
}

/// The table in markdown: one line a scenario (its worst seed), then its seeds' spread.
pub fn markdown(outcomes: &[Outcome]) -> String {
    let mut s = String::from(
        "| # | scenario | seeds converged | final p / initial (worst) | final R / initial (worst) \
         | max ε_p after 1 s [m] | max ε_R after 1 s [rad] | final ε_p, p / CR bound (seed 1) \
         | NEES_p / d (95 % bounds) | in band | NEES target: met |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (row, group) in by_row(outcomes) {
        let n = group.len();
        let ok = group.iter().filter(|o| o.status == "converged").count();
        let mut line = format!("| {row} | {} | {ok}/{n}", group[0].scenario);
        let diverged: Vec<String> = group
            .iter()
            .filter(|o| o.status == "diverged")
            .map(|o| {
                format!(
                    "seed {} diverged at tick {} ({})",
                    o.seed,
                    o.diverged_tick.unwrap_or(0),
                    o.reason.as_deref().unwrap_or("")
                )
            })
            .collect();
        if !diverged.is_empty() {
            line.push_str(&format!(": {}", diverged.join("; ")));
        }
        let worst = |f: &dyn Fn(&Outcome) -> f64| group.iter().map(|o| f(o)).fold(0.0, f64::max);
        // the NEES of the seeds that have one (none for late frames, whose covariance is at
        // capture time): "—" where none was computed, never a number
        let computed: Vec<&&Outcome> = group.iter().filter(|o| o.nees.samples > 0).collect();
        let nees_worst = computed.iter().max_by(|a, b| {
            (a.nees.per_dim - 1.0)
                .abs()
                .total_cmp(&(b.nees.per_dim - 1.0).abs())
        });
        let consistent = match computed.len() {
            0 => "—".to_string(),
            c => format!(
                "{}/{c}",
                computed.iter().filter(|o| o.nees.consistent).count()
            ),
        };
        // the NEES target, seeds meeting it of those computed
        let target = SCENARIOS
            .get(row.wrapping_sub(1))
            .filter(|sc| sc.name == group[0].scenario)
            .map_or(NeesTarget::None, |sc| sc.nees);
        let met = match (target, computed.len()) {
            (NeesTarget::None, _) | (_, 0) => "—".to_string(),
            (t, c) => format!(
                "{}: {}/{c}",
                t.describe(),
                computed.iter().filter(|o| t.met(&o.nees)).count()
            ),
        };
        let efficiency =
            group
                .iter()
                .find_map(|o| o.efficiency.as_ref())
                .map_or("—".to_string(), |e| {
                    format!(
                        "{:.2} mm, {:.2} mm / {:.2} mm ({:.2}, {:.2})",
                        1e3 * e.estimation_m,
                        1e3 * e.tracking_m,
                        1e3 * e.bound_m,
                        e.estimation_over_bound,
                        e.tracking_over_bound
                    )
                });
        line.push_str(&format!(
            " | {:.2e} | {:.2e} | {:.2e} | {:.2e} | {efficiency} | {} | {consistent} | {met} |\n",
            worst(&|o| o.ratio_p),
            worst(&|o| o.ratio_r),
            worst(&|o| o.max_estimation_after_1s.p),
            worst(&|o| o.max_estimation_after_1s.r),
            nees_worst.map_or("—".to_string(), |o| format!(
                "{:.3} ({:.3}–{:.3}) {}",
                o.nees.per_dim, o.nees.lo, o.nees.hi, o.nees.verdict
            )),
        ));
        s.push_str(&line);
    }
    s
}

fn by_row(outcomes: &[Outcome]) -> Vec<(usize, Vec<&Outcome>)> {
    let mut rows: Vec<(usize, Vec<&Outcome>)> = Vec::new();
    for o in outcomes {
        match rows.last_mut() {
            Some((r, g)) if *r == o.row => g.push(o),
            _ => rows.push((o.row, vec![o])),
        }
    }
    rows
}

/// Writes envelope.md, envelope.json and envelope.svg to `out` (and the JSON to `json`).
pub fn write(outcomes: &[Outcome], out: &Path, json: Option<&Path>) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let text = serde_json::to_string_pretty(outcomes).map_err(|e| e.to_string())?;
    let write = |path: &Path, body: &str| {
        std::fs::write(path, body).map_err(|e| format!("{}: {e}", path.display()))
    };
    write(&out.join("envelope.md"), &markdown(outcomes))?;
    write(&out.join("envelope.json"), &text)?;
    if let Some(path) = json {
        write(path, &text)?;
    }
    svg(&out.join("envelope.svg"), outcomes)
}

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

const GREEN: RGBColor = RGBColor(44, 160, 44);
const ORANGE: RGBColor = RGBColor(255, 127, 14);

/// envelope.svg: one line a scenario. Left, the final tracking error over the initial (p a
/// circle, R a triangle, each seed; a diverged seed a red cross at the right edge) against
/// the 1 % target; right, the positions' NEES per dimension of each seed against its 95 %
/// band (clamped to 1e-3–1e3). Green: met, orange: missed, red: diverged or overconfident,
/// blue: conservative.
///
/// Long because it is a drawing: two panels, their axes, targets and one series per seed;
/// each part is a few plotters calls in the order they are drawn.
pub fn svg(path: &Path, outcomes: &[Outcome]) -> Result<(), String> {
    let rows = by_row(outcomes);
    let h = 120 + 44 * rows.len() as u32;
    let root = SVGBackend::new(path, (1100, h)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root
        .titled(
            "Robustness envelope: final tracking error and filter consistency, every seed",
            ("sans-serif", 20),
        )
        .map_err(err)?;
    let (left, right) = root.split_horizontally(700);
    let names: Vec<String> = rows
        .iter()
        .map(|(r, g)| match SCENARIOS.get(r.wrapping_sub(1)) {
            Some(sc) if sc.name == g[0].scenario => format!("{r}. {}", sc.label),
            _ => format!("{r}. {}", g[0].scenario),
        })
        .collect();
    let y_range = -0.5..(rows.len() as f64 - 0.5);
    let label = |y: &f64| {
        let i = y.round();
        match (i - y).abs() < 1e-9 && i >= 0.0 && (i as usize) < names.len() {
            true => names[names.len() - 1 - i as usize].clone(),
            false => String::new(),
        }
    };
    let y_of = |k: usize| (rows.len() - 1 - k) as f64;
    let mut chart = ChartBuilder::on(&left)
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(290)
        .build_cartesian_2d((1e-7f64..10.0).log_scale(), y_range.clone())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("final tracking error / initial (○ p, △ R)")
        .y_labels(rows.len() * 2 + 1)
        .y_label_formatter(&label)
        .x_label_formatter(&|x| format!("{x:.0e}"))
        .disable_y_mesh()
        .draw()
        .map_err(err)?;
    // the target: 1 % of the initial error
    chart
        .draw_series(DashedLineSeries::new(
            [(0.01, -0.5), (0.01, rows.len() as f64 - 0.5)],
            6,
            4,
            RED.stroke_width(1),
        ))
        .map_err(err)?;
    for (k, (_, group)) in rows.iter().enumerate() {
        let n = group.len() as f64;
        for (j, o) in group.iter().enumerate() {
            let y = y_of(k) + 0.3 * ((j as f64 + 0.5) / n - 0.5);
            if o.status == "diverged" {
                chart
                    .draw_series([Cross::new((5.0, y), 6, RED.stroke_width(2))])
                    .map_err(err)?;
                continue;
            }
            let color = if o.status == "converged" {
                GREEN
            } else {
                ORANGE
            };
            let (px, rx) = (o.ratio_p.clamp(1e-7, 10.0), o.ratio_r.clamp(1e-7, 10.0));
            chart
                .draw_series([Circle::new((px, y + 0.08), 5, color.filled())])
                .map_err(err)?;
            chart
                .draw_series([TriangleMarker::new(
                    (rx, y - 0.08),
                    5,
                    color.stroke_width(2),
                )])
                .map_err(err)?;
        }
    }
    // a NEES beyond three decades of 1 is drawn at the edge
    let (lo, hi) = outcomes
        .iter()
        .filter(|o| o.nees.samples > 0)
        .fold((0.5f64, 2.0f64), |(lo, hi), o| {
            (lo.min(o.nees.per_dim / 1.5), hi.max(o.nees.per_dim * 1.5))
        });
    let (lo, hi) = (lo.max(1e-3), hi.min(1e3));
    let mut nees = ChartBuilder::on(&right)
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(10)
        .build_cartesian_2d((lo..hi).log_scale(), y_range)
        .map_err(err)?;
    nees.draw_series(DashedLineSeries::new(
        [(1.0, -0.5), (1.0, rows.len() as f64 - 0.5)],
        6,
        4,
        GREEN.stroke_width(1),
    ))
    .map_err(err)?;
    nees.configure_mesh()
        .x_desc("positions' NEES / d (1: consistent; blue below, red above the 95 % band)")
        .x_labels(4)
        .x_label_formatter(&|x| format!("{x:.0e}"))
        .y_labels(0)
        .disable_y_mesh()
        .draw()
        .map_err(err)?;
    for (k, (_, group)) in rows.iter().enumerate() {
        let n = group.len() as f64;
        for (j, o) in group.iter().enumerate() {
            if o.nees.samples == 0 {
                continue;
            }
            let y = y_of(k) + 0.3 * ((j as f64 + 0.5) / n - 0.5);
            nees.draw_series(LineSeries::new(
                [(o.nees.lo, y), (o.nees.hi, y)],
                BLACK.stroke_width(3),
            ))
            .map_err(err)?;
            // consistent green; below the band (conservative) blue; above it (overconfident)
            // red, or orange where the row is allowed to be inconsistent
            let color = match (o.nees.verdict.as_str(), SCENARIOS[o.row - 1].consistent) {
                ("consistent", _) => GREEN,
                ("conservative", _) => BLUE,
                (_, false) => ORANGE,
                _ => RED,
            };
            nees.draw_series([Circle::new(
                (o.nees.per_dim.clamp(lo, hi), y),
                5,
                color.filled(),
            )])
            .map_err(err)?;
        }
    }
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(row: usize, seed: u64, nees: Nees) -> Outcome {
        Outcome {
            row,
            scenario: format!("row {row}"),
            seed,
            status: "converged".into(),
            diverged_tick: None,
            reason: None,
            initial_tracking: SupErrors::default(),
            final_tracking: SupErrors::default(),
            ratio_p: 1e-3,
            ratio_r: 1e-3,
            final_estimation: SupErrors::default(),
            max_estimation_after_1s: SupErrors::default(),
            nees,
            material: None,
            efficiency: None,
        }
    }

    /// A row whose seeds have no NEES (late frames) shows "—" for it and for its count, not a
    /// number; a row with one shows the seed farthest from 1 and the seeds consistent of those
    /// computed.
    #[test]
    fn a_nees_not_computed_reads_as_a_dash() {
        let none = nees_of(0.0, 0, 60);
        let fine = nees_of(1.01 * 60.0 * 400.0, 400, 60);
        let far = nees_of(3.0 * 60.0 * 400.0, 400, 60);
        assert!(fine.consistent && !far.consistent);
        let table = markdown(&[
            outcome(11, 1, none.clone()),
            outcome(11, 2, none.clone()),
            outcome(12, 1, fine),
            outcome(12, 2, far),
            outcome(12, 3, none),
        ]);
        let line = |row: &str| {
            table
                .lines()
                .find(|l| l.starts_with(&format!("| {row} |")))
                .unwrap_or_default()
                .to_string()
        };
        let late = line("11");
        assert!(late.ends_with("| — | — | — |"), "{late}");
        assert!(!late.contains("0.000"), "{late}");
        let mixed = line("12");
        assert!(
            mixed.contains("3.000 (") && mixed.contains("overconfident"),
            "{mixed}"
        );
        // row 12's target is none (its truth is undisturbed): "—", not a count
        assert!(mixed.ends_with("| 1/2 | — |"), "{mixed}");
    }
}
