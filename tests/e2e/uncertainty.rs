//! The Estimate carries the filter's uncertainty, and readers nobody here wrote see it: the PyPI
//! `mcap` reader, with the columns placed by the Python mirror of the blocks
//! (`tests/python/read_uncertainty.py`), decodes each recorded Estimate's `p_cov` and `r_cov`
//! from `run.mcap` of a three-process run, and they are, bit for bit, the position and rotation
//! covariance of the filter's P at the tick its covariance names, as the estimator library
//! computes it in-process for the same run (`SingleLoop`: the same blocks, `modes.rs`); the
//! Foxglove scene's ellipsoids, decoded with `mcap-protobuf-support` (`read_view.py`), are the
//! 2σ ellipsoids of those covariances, and the tip message's standard deviations their tip's.
//!
//! On a build without the uncertainty the record's Estimate has 26 columns, not 38, and
//! `read_uncertainty.py` finds no `p_cov`: the tests fail there.
#[path = "support/python.rs"]
mod python;

use python::{python, python_json};
use rodloop_runtime::closed_loop::SingleLoop;
use rodloop_shared::blocks::COVARIANCE_ENTRIES;
use rodloop_shared::config::Config;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-unc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// 0.1 s (500 ticks), every block recorded, a view frame every 5 ticks.
const RUN: &[&str] = &[
    "--set",
    "sim.duration=0.1",
    "--set",
    "output.record_every=1",
    "--set",
    "output.view_hz=1000",
];

fn config() -> Config {
    let mut c = Config::default();
    c.sim.duration = 0.1;
    c.output.record_every = 1;
    c.output.view_hz = 1000.0;
    c
}

/// `rodloop run RUN --out DIR` (three processes, the default), which must succeed.
fn run_into(dir: &Path) {
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .arg("run")
        .args(RUN)
        .arg("--out")
        .arg(dir)
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// What the in-process filter had at one tick: the tick of its covariance, and per node the
/// position and rotation covariance (row-major 3 × 3), and the d × d position covariance's
/// diagonal blocks; the Estimate block's positions.
struct Filter {
    of: Option<u64>,
    nodes: Vec<([f64; 9], [f64; 9])>,
    diagonal: Vec<[f64; 9]>,
    p: Vec<[f64; 3]>,
}

fn in_process(config: &Config) -> Vec<Filter> {
    let mut l = SingleLoop::new(config).expect("the loop starts");
    let n = config.estimator.nodes;
    let d = 3 * (n - 1);
    let mut full = vec![0.0; d * d];
    let mut kept = Vec::new();
    let r = l.run(|l, _| {
        let ekf = l.estimator.as_ref().expect("an estimator").ekf();
        ekf.position_covariance(&mut full);
        let m9 = |m: &nalgebra::Matrix3<f64>| std::array::from_fn(|k| m[(k / 3, k % 3)]);
        kept.push(Filter {
            of: ekf.covariance_tick(),
            nodes: (0..n)
                .map(|i| {
                    let (p, r) = ekf.node_covariance(i);
                    (m9(&p), m9(&r))
                })
                .collect(),
            diagonal: (0..n - 1)
                .map(|a| std::array::from_fn(|k| full[3 * a + k / 3 + d * (3 * a + k % 3)]))
                .collect(),
            p: (0..n).map(|i| [0, 1, 2].map(|c| l.e.p[c][i])).collect(),
        });
        ControlFlow::Continue(())
    });
    assert!(r.is_ok(), "the in-process run completes");
    kept
}

fn bits(v: &serde_json::Value) -> Vec<Vec<u64>> {
    v.as_array()
        .expect("columns")
        .iter()
        .map(|c| {
            c.as_array()
                .expect("a column")
                .iter()
                .map(|x| x.as_u64().expect("bits"))
                .collect()
        })
        .collect()
}

#[test]
fn the_record_carries_the_filters_covariance_of_the_tick_it_names() {
    let Some(py) = python() else { return };
    let dir = scratch("record");
    run_into(&dir);
    let decoded = python_json(&py, "read_uncertainty.py", &dir.join("run.mcap"));
    assert_eq!(decoded["schema"], "rodloop::Estimate::v3");
    assert_eq!(decoded["columns"], 38);
    let config = config();
    let n = config.estimator.nodes;
    let filter = in_process(&config);
    let ticks = decoded["ticks"].as_object().expect("ticks");
    assert_eq!(ticks.len(), filter.len(), "every tick recorded");
    // the default covariance thread: gain delay d = 1, a gain every k = 10 ticks
    let (d, k) = (
        config.estimator.gain_delay,
        config.estimator.gain_every.max(1),
    );
    for (t, f) in filter.iter().enumerate() {
        let t = t as u64;
        let block = &ticks[&t.to_string()];
        assert_eq!(block["nodes"].as_u64(), Some(n as u64));
        // the same run: the recorded estimate is the in-process one, bit for bit
        let p = bits(&block["p"]);
        for (i, pi) in f.p.iter().enumerate() {
            for c in 0..3 {
                assert_eq!(p[c][i], pi[c].to_bits(), "tick {t}, node {i}: p[{c}]");
            }
        }
        // the covariance is of refresh ⌊(t + 1 − d)/k⌋·k − k (riccati.rs), P₀ before it
        let want = (t + 1).saturating_sub(d);
        assert_eq!(f.of, (want - want % k).checked_sub(k), "tick {t}");
        let (p_cov, r_cov) = (bits(&block["p_cov"]), bits(&block["r_cov"]));
        for (i, (pos, rot)) in f.nodes.iter().enumerate() {
            for (j, &(a, b)) in COVARIANCE_ENTRIES.iter().enumerate() {
                let what = format!("tick {t}, node {i}, entry ({a}, {b})");
                assert_eq!(p_cov[j][i], pos[3 * a + b].to_bits(), "{what}: position");
                assert_eq!(r_cov[j][i], rot[3 * a + b].to_bits(), "{what}: rotation");
                if i > 0 {
                    // the node's block of the full d × d position covariance
                    let full = f.diagonal[i - 1][3 * a + b];
                    assert_eq!(p_cov[j][i], full.to_bits(), "{what}: the d × d block");
                }
            }
            let variances = [pos[0], pos[4], pos[8], rot[0], rot[4], rot[8]];
            match i {
                0 => assert!(variances.iter().all(|&v| v == 0.0), "the base is exact"),
                _ => assert!(variances.iter().all(|&v| v > 0.0), "tick {t}, node {i}"),
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Σ = R diag((s/4)²) Rᵀ of an ellipsoid of diameters s (2·2σ) turned by the quaternion q
/// (x, y, z, w), its rotation matrix nalgebra's.
fn ellipsoid_covariance(size: [f64; 3], q: [f64; 4]) -> [[f64; 3]; 3] {
    let [x, y, z, w] = q;
    let r = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
        .to_rotation_matrix()
        .into_inner();
    let l = size.map(|s| (s / 4.0).powi(2));
    std::array::from_fn(|a| {
        std::array::from_fn(|b| (0..3).map(|k| r[(a, k)] * l[k] * r[(b, k)]).sum())
    })
}

#[test]
fn the_scene_draws_each_nodes_two_sigma_ellipsoid_and_the_tip_its_deviations() {
    let Some(py) = python() else { return };
    let dir = scratch("view");
    run_into(&dir);
    let record = dir.join("run.mcap");
    let decoded = python_json(&py, "read_uncertainty.py", &record);
    let view = python_json(&py, "read_view.py", &record);
    let n = config().estimator.nodes;
    let every = 5;
    let value = |v: &serde_json::Value| f64::from_bits(v.as_u64().expect("bits"));
    for (j, scene) in view["scene"].as_array().expect("scenes").iter().enumerate() {
        let tick = (j * every).to_string();
        let block = &decoded["ticks"][&tick];
        let entities = scene["entities"].as_array().expect("entities");
        let e = entities
            .iter()
            .find(|e| e["id"] == "uncertainty")
            .expect("the uncertainty entity");
        assert_eq!(e["frame_id"], "base");
        let spheres = e["spheres"].as_array().expect("spheres");
        assert_eq!(spheres.len(), n, "tick {tick}: one per node");
        for (i, s) in spheres.iter().enumerate() {
            let num = |v: &serde_json::Value, k: usize| v[k].as_f64().expect("a number");
            // centred on the estimated node (the base frame is the world's: base at the origin)
            for c in 0..3 {
                assert_eq!(num(&s["at"], c), value(&block["p"][c][i]), "tick {tick}");
            }
            let size = [0, 1, 2].map(|k| num(&s["size"], k));
            let q = [0, 1, 2, 3].map(|k| num(&s["orientation"], k));
            let sigma = ellipsoid_covariance(size, q);
            let scale = (0..3)
                .map(|k| value(&block["p_cov"][k][i]))
                .fold(0.0, f64::max);
            for (k, &(a, b)) in COVARIANCE_ENTRIES.iter().enumerate() {
                let want = value(&block["p_cov"][k][i]);
                assert!(
                    (sigma[a][b] - want).abs() <= 1e-9 * scale + 1e-300,
                    "tick {tick}, node {i}, ({a}, {b}): ellipsoid {} against p_cov {want}",
                    sigma[a][b]
                );
            }
        }
    }
    for (j, m) in view["tip"].as_array().expect("tips").iter().enumerate() {
        let tick = (j * every).to_string();
        let block = &decoded["ticks"][&tick];
        let std = &m["message"]["estimate_std"];
        for (k, axis) in ["x", "y", "z"].iter().enumerate() {
            let want = value(&block["p_cov"][k][n - 1]).sqrt();
            assert_eq!(std[axis].as_f64(), Some(want), "tick {tick}: σ_{axis}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[global_allocator]
static ALLOCATOR: rodloop_telemetry::alloc_count::CountingAllocator =
    rodloop_telemetry::alloc_count::CountingAllocator;

/// The loop's tick — the estimator's update with the covariance it hands over and writes into
/// the Estimate, in the sparse form (the default), the dense one on the covariance thread and
/// the inline dense filter — allocates nothing after start-up.
#[test]
fn a_tick_with_the_uncertainty_allocates_nothing() {
    use rodloop_telemetry::alloc_count::{counting_active, thread_allocations};
    assert!(counting_active(), "the counting allocator is this test's");
    use rodloop_shared::config::CovarianceStructure::Dense;
    type Form = (&'static str, fn(&mut Config));
    let forms: [Form; 3] = [
        ("sparse", |_| {}),
        ("dense", |c| c.estimator.covariance = Dense),
        ("inline dense", |c| {
            c.estimator.covariance = Dense;
            c.estimator.gain_delay = 0;
        }),
    ];
    for (form, set) in forms {
        let mut config = config();
        config.sim.duration = 0.06;
        set(&mut config);
        let mut l = SingleLoop::new(&config).expect("the loop starts");
        let (mut before, mut counted) = (0, None);
        let r = l.run(|_, t| {
            match t.k {
                50 => before = thread_allocations(),
                250 => counted = Some(thread_allocations() - before),
                _ => {}
            }
            ControlFlow::Continue(())
        });
        assert!(r.is_ok(), "{form}: the run completes");
        assert_eq!(counted, Some(0), "{form}: allocations in 200 ticks");
    }
}
