//! The configuration's reference: every key with its type, default, accepted values and
//! meaning, as Markdown (`rodloop config --reference`; `docs/reference/config.md` is its
//! output, and a test fails when the two differ). The keys and defaults come from
//! [`Config::default`] itself, so a key added without a line here fails the test too.

use crate::config::{Config, Range};

/// A key's accepted values (with its unit) and what it means.
pub struct KeyDoc {
    pub key: &'static str,
    pub accepted: &'static str,
    pub meaning: &'static str,
}

const fn doc(key: &'static str, accepted: &'static str, meaning: &'static str) -> KeyDoc {
    KeyDoc {
        key,
        accepted,
        meaning,
    }
}

/// The sections in the order the reference lists them, with a sentence on each.
pub const SECTIONS: [(&str, &str); 10] = [
    (
        "rod",
        "The arm the plant simulates (the paper's rod by default).",
    ),
    (
        "sim",
        "The simulation: tick, length, seed, gravity, the arm's start, the disturbance on it.",
    ),
    (
        "control",
        "The tracking controller and the desired motion (paper section III).",
    ),
    (
        "sensor",
        "What the sensor measures: noisy positions at markers, at a rate, late or not.",
    ),
    (
        "estimator",
        "The extended Kalman filter on SO(3) and its own model of the arm (paper section IV).",
    ),
    ("output", "What a run writes, and the live view."),
    (
        "safety",
        "What ends a run, and what the driver applies when it does.",
    ),
    (
        "services",
        "The processes of a run: who drives, on which cores, on which clock, on which host.",
    ),
    (
        "link",
        "The other host of a run split across two (`services.here`), reached over Zenoh (docs/two-hosts.md).",
    ),
    (
        "ros",
        "The arm on ROS 2 topics over rmw_zenoh's wire format, off the loop's path (docs/ros2.md).",
    ),
];

/// Every key, in the order of its section.
pub const KEYS: &[KeyDoc] = &[
    doc("rod.length", "", "The arm's length."),
    doc("rod.radius", "below `rod.length`", "The radius of its circular section."),
    doc("rod.density", "", "Its density."),
    doc("rod.youngs_modulus", "", "Young's modulus E: bending and stretch."),
    doc("rod.shear_modulus", "", "The shear modulus G: shear and twist."),
    doc("rod.nodes", "", "The plant's grid nodes, the clamped base among them. The plant's alone: the estimator and controller work on `estimator.nodes`."),
    doc("rod.damping", "", "Viscous damping c: force −c·ρA·v and moment −c·ρJ·ω on every node."),
    doc("rod.continuum_inertia", "true or false", "false: the grid's lumped masses (the paper's discretization). true: the lumped mass and rotational inertia (not the weight) scaled so that the grid has the continuous rod's first bending frequency; the static sag is unchanged (docs/decisions/0007-continuum-inertia.md)."),
    doc("sim.dt", "one the integrator can take in `sim.max_substeps` sub-steps", "The control tick: 2e-4 s is 5 kHz."),
    doc("sim.duration", "at most 1e10 ticks of `sim.dt`", "The run's simulated length; the run has round(duration/dt) ticks."),
    doc("sim.seed", "an integer ≥ 0", "The seed of every noise stream (ChaCha20, one named stream per source)."),
    doc("sim.gravity", "three components", "Gravity in the global frame; the arm hangs along +z from its clamped base."),
    doc("sim.max_substeps", "", "A dt that needs more integrator sub-steps than this is refused, naming the bound."),
    doc("sim.initial_curvature", "three components, body frame", "The arm starts as the arc R(s) = exp(sκ^), inextensible and unsheared; `[0.2,0,0]` bends it toward −y, a twist component makes a helix. The estimator still starts from what it believes: straight and at rest."),
    doc("sim.initial_spin", "three components, global frame", "The arm starts turning rigidly about its base: v = spin × p, ω = Rᵀ·spin (the base node at rest)."),
    doc("sim.disturbance_force", "", "σ_f: a random force per unit length on every free node of the plant (air, cable drag, actuator noise), each global component independent with intensity σ_f² (two-sided PSD, (N/m)²/Hz) at low frequencies, drawn from its own ChaCha20 stream of `sim.seed`, one value a tick; the node takes its length share times the value's impulse over the tick at the tick's end. 0: none (the paper's). The filter's matching process noise is `estimator.process_noise_v` = (σ_f/ρA)²·ds/ds_est, ρA the estimator's mass per length, ds and ds_est the plant's and the estimator's node spacing (docs/estimator.md, \"Process noise from a disturbance\")."),
    doc("sim.disturbance_moment", "", "σ_l: the same for a moment per unit length (global components). Its process noise is `estimator.process_noise_w` = (σ_l/ρJ₁)²·ds/ds_est, ρJ₁ the estimator's bending inertia per length (the torsion axis, ρJ₃ = 2ρJ₁, gets a quarter of that)."),
    doc("sim.disturbance_time_constant", "", "τ: 0, the disturbance is white (an independent value each tick, variance σ²/dt); τ > 0, an Ornstein–Uhlenbeck process of time constant τ with the same low-frequency intensity σ² (stationary variance σ²·tanh(dt/2τ)/dt ≈ σ²/2τ), started in its stationary distribution."),
    doc("control.enabled", "true or false", "false: the arm gets no input."),
    doc("control.law", "\"reference\" or \"paper\"", "Where eq. (11)'s feedforward (the rod's internal loads) comes from: \"reference\", the desired arm p*, R* at t, t + dt/2, t + dt; \"paper\", the state fed back (the estimate) and the motion predicted from it. The feedback terms (16)–(17) act on the estimate either way (docs/decisions/0003-reference-feedforward.md)."),
    doc("control.k_p", "", "Position gain of eq. (16)."),
    doc("control.k_v", "", "Velocity gain of eq. (16)."),
    doc("control.k_R", "", "Rotation gain of eq. (17)."),
    doc("control.k_w", "", "Angular-velocity gain of eq. (17)."),
    doc("control.trajectory", "\"swing\" or \"setpoint\"", "The desired motion: a swinging arc, or a setpoint to a fixed arc."),
    doc("control.profile", "\"tapered\" or \"uniform\"", "The desired curvature along s: κ(s) = κ(1 − s/L)², straight at the free tip; or uniform (an arc)."),
    doc("control.amplitude", "", "κ(t) = offset + amplitude·sin(2πt/period + phase)."),
    doc("control.period", "", "The swing's period."),
    doc("control.offset", "", "The swing's mean curvature; the setpoint's curvature."),
    doc("control.phase", "", "The swing's phase at t = 0."),
    doc("sensor.noise_cov", "per axis", "The measurement noise: the paper's N(0, 0.02 I) read as a covariance."),
    doc("sensor.markers", "0; a count M ≥ 1; or a list of arclengths in (0, L] (m)", "Where the markers sit: 0, one at each free node of the estimator's grid (the paper's sensor); M, evenly spaced with the last at the tip (s = mL/M); or the given arclengths. A marker measures the plant's centreline there, piecewise linear between its nodes."),
    doc("sensor.rate_hz", "0, or a divisor of 1/dt", "Frames per second: 0 is one every tick; a camera is 100–500."),
    doc("sensor.latency_ms", "at most 10000 ticks of `sim.dt`", "A frame taken at tick k arrives at tick k + round(latency/dt)."),
    doc("sensor.imus", "up to 16 arclengths in (0, L] (m)", "The arm's IMUs: each measures its section's body-frame angular velocity and specific force Rᵀ(a − g), interpolated between the plant's nodes as a marker is. Its samples come with the marker frames, as late (docs/driver.md, \"IMU frames\"); the filter fuses each frame's gyro beside the markers. None by default."),
    doc("sensor.imu_rate_hz", "0, or a divisor of 1/dt that is a multiple of `sensor.rate_hz`", "IMU samples per second: 0 is one every tick. A sample is the mean over its interval (the gyro's of ω, the accelerometer's of the specific force), as an integrating IMU reports it; the rate sets the noise's discrete standard deviation σ·√rate."),
    doc("sensor.gyro_noise", "", "The gyros' white-noise density σ_g: each sample's noise has standard deviation σ_g·√`sensor.imu_rate_hz` per axis (every tick's rate when 0); also the filter's R for the gyro rows."),
    doc("sensor.accel_noise", "", "The accelerometers' white-noise density, the same way."),
    doc("sensor.gyro_bias_walk", "", "The gyros' bias random walk σ_b: the bias takes a step of standard deviation σ_b·√(sample interval) per sample, from 0. 0: no bias. The filter does not estimate it."),
    doc("estimator.enabled", "true or false", "true: the controller is driven by the estimate; false: by the true state, interpolated onto the estimator's grid."),
    doc("estimator.nodes", "", "The estimator's own grid, on which the controller works too: Estimate and Command are on it, and the plant maps the command's load densities onto its own nodes."),
    doc("estimator.rod.length", "default `rod.length`", "The estimator's (and the controller's) model of the arm. A key not given follows the plant's `rod.*`: `estimator.rod.youngs_modulus=3.3e7` alone is a model 10 % stiffer than the arm."),
    doc("estimator.rod.radius", "below `estimator.rod.length`; default `rod.radius`", "The model's section radius."),
    doc("estimator.rod.density", "default `rod.density`", "The model's density."),
    doc("estimator.rod.youngs_modulus", "default `rod.youngs_modulus`", "The model's Young's modulus."),
    doc("estimator.rod.shear_modulus", "default `rod.shear_modulus`", "The model's shear modulus."),
    doc("estimator.rod.damping", "default `rod.damping`", "The model's viscous damping."),
    doc("estimator.rod.continuum_inertia", "true, false or \"auto\"", "The model's inertia as for `rod.continuum_inertia`. \"auto\" (the default) decides it by what the model stands for: the plant's `rod.continuum_inertia` when the model's grid is the plant's (`estimator.nodes` = `rod.nodes`, the same length: the simulator's own discretization), true otherwise — a model on a grid other than the arm's stands for a continuum, a real arm or a finer plant (docs/decisions/0007-continuum-inertia.md)."),
    doc("estimator.process_noise_v", "", "White acceleration noise density on the velocities. The paper's is 0, under which the covariance collapses and the filter stops listening (docs/decisions/0012-process-noise-defaults.md)."),
    doc("estimator.process_noise_w", "", "White angular-acceleration noise density on the angular velocities."),
    doc("estimator.initial_prior", "\"smooth\", \"shape\" or \"nodes\"", "The form of the initial covariance: \"smooth\", the arm's shape uncertain as an arc is (edge curvatures and their rates a random walk along s, rotations their sums, positions and velocities following as for an inextensible arm); \"shape\", the node rotations the random walk; \"nodes\", every node independent (docs/decisions/0004-smooth-initial-prior.md)."),
    doc("estimator.initial_std_p", "", "The initial standard deviation of the positions (at the tip, for the walk priors)."),
    doc("estimator.initial_std_eta", "", "The initial standard deviation of the rotations."),
    doc("estimator.initial_std_v", "", "The initial standard deviation of the velocities."),
    doc("estimator.initial_std_w", "", "The initial standard deviation of the angular velocities."),
    doc("estimator.gain_delay", "", "d: tick k's correction uses the gain the covariance thread made for tick k − d + 1. 0: the covariance inline on the critical path; 1: the same filter, off it (docs/decisions/0002-covariance-off-the-critical-path.md)."),
    doc("estimator.catch_up_ticks", "more than the frames' interval acts as the interval", "With late frames: the ticks over which a frame's stepping forward from capture to arrival is spread, off the critical path; 0: all of it at the arrival (docs/decisions/0005-late-frames-at-capture.md)."),
    doc("estimator.gain_every", "", "k: the covariance makes a new gain every k ticks and the ticks between are corrected with it. 1 with \"dense\" is the exact filter (docs/decisions/0008-every-k-linearized-per-tick.md)."),
    doc("estimator.covariance_substeps", "", "Sub-steps per tick of the covariance's linearized kick–drift–kick; 0: the fewest stable."),
    doc("estimator.covariance_core", "a CPU of this machine", "The CPU of the covariance thread."),
    doc("estimator.covariance", "\"sparse\" or \"dense\"", "The covariance's form: \"dense\", the full covariance; \"sparse\", a reduced error subspace — the estimate at full resolution, the covariance of the hat interpolation from `covariance_nodes` control nodes, one Crank–Nicolson step between refreshes; needs `gain_delay` ≥ 1 (docs/decisions/0001-reduced-error-subspace.md, docs/estimator.md)."),
    doc("estimator.covariance_nodes", "0, or 2 to `estimator.nodes`", "Control nodes of the \"sparse\" covariance, the base among them; 0: 70 % of the estimator's nodes, at most 16."),
    doc("estimator.material", "\"fixed\" or \"estimated\"", "The model's bending stiffness and density: `estimator.rod`'s, or estimated as factors of them by a recursive prediction-error method on the innovations; the Estimate block carries them and the controller's feedforward takes them. Needs a gain: `gain_delay` ≥ 1 or `gain_every` ≥ 2 (docs/decisions/0006-material-estimation.md)."),
    doc("output.tip_every", "", "Ticks per `tip.csv` row."),
    doc("output.flush_ms", "", "`run.mcap` reaches the disk at least this often."),
    doc("output.record", "true or false", "Write `run.mcap` (off for long soaks)."),
    doc("output.record_every", "", "`run.mcap` holds every Measurement, and the Truth, Estimate and Command of every this many ticks; 1: every block, which a replay with Truth needs."),
    doc("output.compression", "\"none\" or \"zstd\"", "`run.mcap`'s chunks, uncompressed or zstd level 1 (docs/decisions/0009-record-off-the-loop.md)."),
    doc("output.view_hz", "at most 1/dt", "The rate of the view channels `/rodloop/scene`, `/rodloop/errors`, `/rodloop/tip`."),
    doc("output.live", "\"\" or IP:PORT", "Off, or serve the view channels over the Foxglove WebSocket protocol while the run goes (e.g. \"127.0.0.1:8765\")."),
    doc("safety.peer_deadline_ms", "", "A block this late (after tick 0) means its publisher is hung or gone: the run ends, naming it."),
    doc("safety.safe_command", "\"zero\" or \"hold\"", "What the driver applies once the loop is broken: zero input, or the last good command held (its rates zeroed)."),
    doc("safety.hold_ms", "", "How long the driver keeps the safe command before it ends."),
    doc("safety.max_rejections", "", "Rejected blocks (not finite, or a jump) in a row that stop the run."),
    doc("safety.max_position_jump", "", "How far a node may move between good blocks; the paper's noise moves a measurement 0.35 m a tick on average."),
    doc("safety.max_force", "", "The actuators' limit on the force density, N/m: a Command with a node's |f| beyond it is rejected and counted like a non-finite one, the driver applies the safe command and the estimator predicts with what the arm got. The default is about ten times the largest the controller commands in the default scenario (28.3 N/m) and the paper's (`control.law = \"paper\"`: 29 458 N/m at the tip, the estimate's noise fed forward)."),
    doc("safety.max_moment", "", "The actuators' limit on the moment density, N·m/m, as `safety.max_force` (the scenarios' largest: 5.92 and 15.5 N·m/m)."),
    doc("services.driver", "\"sim\", \"replay\", or the path of an executable", "Who holds the driver role: the simulator, the replay of `services.record`, or your own driver (docs/driver.md)."),
    doc("services.record", "\"\" or the path of a `run.mcap`", "The record that `services.driver = \"replay\"` plays back."),
    doc("services.critical_core", "a CPU of this machine", "The CPU of the role processes (the critical path); the recorder takes another."),
    doc("services.overrun", "\"skip\" or \"catch_up\"", "With `--realtime`, the driver's clock after a late command: \"skip\", the periods it ran into are missed and counted and the next tick starts in the first period still ahead; \"catch_up\", the ticks behind start at once until the loop is back on the clock (docs/decisions/0010-realtime-clock.md)."),
    doc("services.truth", "true or false", "The driver publishes `Truth` (the arm's actual state). false for an arm without ground truth: the recorder then tracks against the estimate and has no estimation errors (needs the estimator)."),
    doc("services.here", "a list of \"driver\", \"estimator\", \"controller\"", "The roles this host runs. All three (the default), or some: the others run on the host `[link]` reaches, which runs the same configuration with the rest (e.g. `[\"driver\"]` on the arm's computer, `[\"estimator\", \"controller\"]` on a workstation)."),
    doc("services.idle_poll", "true or false", "With `--realtime`, a SCHED_IDLE thread spins on every core for the run, so that no core halts between ticks (a virtual machine's halted vCPU waits for the hypervisor at each wake-up)."),
    doc("link.run", "1 to 64 letters, digits, `-`, `_`, `.`", "The run's name on the network: its blocks travel on `rodloop/<run>/<topic>`. Both hosts give the same; two split runs on one network give two."),
    doc("link.host", "\"\" or a name as `link.run`", "This host's name in the other host's lines (\"\": the kernel's host name)."),
    doc("link.listen", "a list of `tcp/<host>:<port>`", "Where this host waits for the other (e.g. `[\"tcp/0.0.0.0:7450\"]`). One host listens, the other connects (or both list each other)."),
    doc("link.connect", "a list of `tcp/<host>:<port>`", "Where this host reaches the other (e.g. `[\"tcp/arm-pc.local:7450\"]`); it keeps trying until the other host is there."),
    doc("link.wait_s", "", "How long a host waits at the start for the other; the two are started by hand, in either order."),
    doc("link.delay_ticks", "", "The ticks from a command's computation to its application: the driver applies at tick k the command of tick k − delay_ticks (no input before tick delay_ticks), and the controller computes it for that tick: the desired motion then, on the arm its model reaches from the estimate under the commands still to be applied (a Smith predictor). A split `--realtime` run whose two hops do not fit one tick takes 1 or 2 (docs/two-hosts.md); a run on one host takes it alike."),
    doc("link.multicast", "true or false", "Whether the link also looks for the other host by UDP multicast (Zenoh's scouting). Off: the endpoints above are all it uses, and no other Zenoh peer on the network joins."),
    doc("ros.enabled", "true or false", "true: the launcher starts `rodloop role ros` (multi-process runs), which reads the observer copies of the blocks and publishes them as ROS 2 topics; it never holds the loop up, and its failure does not fail the run."),
    doc("ros.rate_hz", "", "Messages per second on each topic: the first block of every round(1/(rate·dt)) ticks."),
    doc("ros.domain_id", "", "The ROS 2 side's `ROS_DOMAIN_ID`."),
    doc("ros.distro", "\"jazzy\" or \"humble\"", "The type-hash segment of keys and tokens: \"jazzy\" (RIHS01 hashes: Jazzy, Kilted, Lyrical, Rolling) or \"humble\" (`TypeHashNotSupported`)."),
    doc("ros.listen", "at most 16 `tcp/<host>:<port>`", "Zenoh endpoints the role listens on (peer mode, no scouting)."),
    doc("ros.connect", "at most 16 `tcp/<host>:<port>`", "Zenoh endpoints it connects to, e.g. `[\"tcp/localhost:7447\"]`, the `rmw_zenohd` router of this host. With `ros.enabled`, this or `ros.listen` is given."),
    doc("ros.namespace", "\"/\" or an absolute ROS namespace", "The node's namespace; its topics are `<namespace>/estimate`, …"),
    doc("ros.node", "a ROS node name", "The node's name in the ROS graph."),
];

/// A default as the reference shows it: TOML's own form (strings quoted, arrays bracketed).
fn shown(value: &toml::Value) -> String {
    match value {
        toml::Value::Float(x) => {
            let s = format!("{x}");
            if x.abs() >= 1e5 || (*x != 0.0 && x.abs() < 1e-3) {
                format!("{x:e}")
            } else {
                s
            }
        }
        toml::Value::Array(items) => {
            let inner: Vec<String> = items.iter().map(shown).collect();
            format!("[{}]", inner.join(", "))
        }
        other => other.to_string(),
    }
}

/// The TOML type of a key's value, as a user writes it.
fn type_of(key: &str, value: &toml::Value) -> &'static str {
    match (key, value) {
        ("sensor.markers", _) => "integer or array",
        (_, toml::Value::String(_)) => "string",
        (_, toml::Value::Integer(_)) => "integer",
        (_, toml::Value::Float(_)) => "float",
        (_, toml::Value::Boolean(_)) => "boolean",
        (_, toml::Value::Array(_)) => "array",
        _ => "table",
    }
}

/// Every key of [`Config::default`] with its default value, flattened (`rod.length`, …).
pub fn defaults() -> Vec<(String, toml::Value)> {
    let mut out = Vec::new();
    if let Ok(toml::Value::Table(t)) = toml::Value::try_from(Config::default()) {
        flatten("", &t, &mut out);
    }
    out
}

fn flatten(prefix: &str, table: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in table {
        let key = match prefix {
            "" => k.clone(),
            p => format!("{p}.{k}"),
        };
        match v {
            toml::Value::Table(t) => flatten(&key, t, out),
            other => out.push((key, other.clone())),
        }
    }
}

/// The reference page.
pub fn markdown() -> String {
    let defaults = defaults();
    let mut s = String::from(
        "# Configuration reference\n\n\
         Generated by `rodloop config --reference` from the configuration's code; do not edit.\n\n\
         A run takes its keys from a TOML file (`rodloop run --config FILE`, one table per \
         section: `[rod]`, `[sim]`, …) and from `--set KEY=VALUE` after it (repeatable, e.g. \
         `--set rod.nodes=41`, `--set sim.gravity=[0,-9.81,0]`). Every number is finite and \
         within its key's range below. An unknown key (the line names the closest keys and its \
         section's), a value of the wrong type or out of range is one line naming the key, the \
         value and what is accepted, exit code 2, and nothing written: no folder is made, no \
         file touched.\n",
    );
    for (section, about) in SECTIONS {
        s.push_str(&format!(
            "\n## `[{section}]`\n\n{about}\n\n| key | type | default | accepted | meaning |\n|---|---|---|---|---|\n"
        ));
        for d in KEYS
            .iter()
            .filter(|d| d.key.split('.').next() == Some(section))
        {
            let (ty, default) = match defaults.iter().find(|(k, _)| k == d.key) {
                Some((k, _)) if k == "estimator.rod.continuum_inertia" => {
                    ("boolean or string", "`\"auto\"`".to_string())
                }
                Some((k, v)) if k.starts_with("estimator.rod.") => (
                    type_of(k, v),
                    format!("`rod.{}`'s", &k["estimator.rod.".len()..]),
                ),
                Some((k, v)) => (type_of(k, v), format!("`{}`", shown(v))),
                None => ("?", "?".to_string()),
            };
            // a numeric key's range is the configuration's own (`config::RANGES`), with what
            // else it must be after it
            let accepted = match (Range::of(d.key), d.accepted) {
                (Some(r), "") => r.describe(),
                (Some(r), more) => format!("{}; {more}", r.describe()),
                (None, accepted) => accepted.to_string(),
            };
            s.push_str(&format!(
                "| `{}` | {ty} | {default} | {} | {} |\n",
                d.key,
                accepted.replace('|', "\\|"),
                d.meaning.replace('|', "\\|")
            ));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every key the configuration has is documented, once, and nothing else is.
    #[test]
    fn every_key_of_the_configuration_is_documented_once() {
        let keys: Vec<String> = defaults().into_iter().map(|(k, _)| k).collect();
        for k in &keys {
            let n = KEYS.iter().filter(|d| d.key == k).count();
            assert_eq!(
                n, 1,
                "`{k}` is documented {n} times in config_reference::KEYS"
            );
        }
        for d in KEYS {
            assert!(
                keys.iter().any(|k| k == d.key),
                "`{}` is documented but is not a key of the configuration",
                d.key
            );
        }
    }

    /// docs/reference/config.md is what `rodloop config --reference` prints.
    #[test]
    fn the_reference_page_is_the_generated_one() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/reference/config.md");
        let on_disk = std::fs::read_to_string(path).unwrap_or_default();
        assert!(
            on_disk == markdown(),
            "docs/reference/config.md differs from `rodloop config --reference`: regenerate it with `cargo run -p rodloop -- config --reference > docs/reference/config.md`"
        );
    }
}
