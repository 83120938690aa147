//! The record's view channels read by a reader nobody here wrote: the PyPI `mcap` reader with
//! `mcap-protobuf-support` (pinned in `tests/python/requirements.txt`, in a virtual environment
//! this test makes itself, or the one `.ci/run` made and names in `RODLOOP_PYTHON`) decodes every
//! message of `/rodloop/scene`, `/rodloop/errors` and `/rodloop/tip` of a short run
//! (`tests/python/read_view.py`); the decoded arm is the true state of the same tick, bit for
//! bit, as the Truth block, `tip.csv` and `errors.csv` give it, and the markers are the last
//! Measurement that arrived. The same readers, with the PyPI `xxhash`, recompute a run's
//! digests from its record (`tests/python/check_digests.py`).
use rodloop_shared::blocks::{boxed, Block, Estimate, Measurement, Truth};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-view-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[path = "support/python.rs"]
mod python;
#[path = "support/summary.rs"]
mod support;
use python::{python, python_json};

/// A camera at 500 Hz (a frame every 10 ticks), 1 ms (5 ticks) late, and every block in the
/// record.
const CAMERA_EVERY_BLOCK: &[&str] = &[
    "--set",
    "sensor.rate_hz=500",
    "--set",
    "sensor.latency_ms=1",
    "--set",
    "output.record_every=1",
];

/// `rodloop run ARGS --out DIR`, which must succeed.
fn run_into(dir: &Path, args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(dir)
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Every block of `topic` in a record, by tick.
fn recorded(path: &Path, topic: &str) -> BTreeMap<u64, Vec<u8>> {
    let bytes = std::fs::read(path).expect("run.mcap");
    let mut blocks = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = m.expect("a message");
        if m.channel.topic == format!("/rodloop/{topic}") {
            let tick = u64::from_le_bytes(m.data[..8].try_into().expect("a header"));
            blocks.insert(tick, m.data.into_owned());
        }
    }
    blocks
}

/// The rows of a CSV of numbers, by their first column's tick (t / dt).
fn rows(path: &Path, dt: f64) -> BTreeMap<u64, Vec<f64>> {
    std::fs::read_to_string(path)
        .expect("csv")
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().expect("a number")).collect();
            ((v[0] / dt).round() as u64, v)
        })
        .collect()
}

fn xyz(v: &serde_json::Value) -> [f64; 3] {
    [v["x"].as_f64(), v["y"].as_f64(), v["z"].as_f64()].map(|c| c.expect("a coordinate"))
}

fn point(v: &serde_json::Value) -> [f64; 3] {
    let a = v.as_array().expect("[x, y, z]");
    [0, 1, 2].map(|k| a[k].as_f64().expect("a coordinate"))
}

#[test]
fn the_view_channels_decode_in_the_pypi_mcap_reader_and_show_the_true_state_of_their_tick() {
    let Some(py) = python() else { return };
    let dir = scratch("pypi");
    // 0.2 s, a view frame every 5 ticks, and every block in the record to check each frame
    // against; a camera at 500 Hz (a frame every 10 ticks), 1 ms (5 ticks) late, so that half
    // the view frames show a sensor frame taken before the last one and the first shows none
    run_into(
        &dir,
        &[
            &["--set", "sim.duration=0.2", "--set", "output.view_hz=1000"][..],
            CAMERA_EVERY_BLOCK,
        ]
        .concat(),
    );
    let record = dir.join("run.mcap");
    let view = python_json(&py, "read_view.py", &record);

    let schemas = &view["schemas"];
    assert_eq!(
        schemas["/rodloop/scene"],
        serde_json::json!(["foxglove.SceneUpdate", "protobuf", "protobuf"])
    );
    assert_eq!(
        schemas["/rodloop/errors"],
        serde_json::json!(["rodloop.Errors", "jsonschema", "json"])
    );
    assert_eq!(
        schemas["/rodloop/tip"],
        serde_json::json!(["rodloop.Tip", "jsonschema", "json"])
    );

    let (dt, n, every) = (2e-4, 21usize, 5u64);
    let truths = recorded(&record, "truth");
    let estimates = recorded(&record, "estimate");
    let frames_in = recorded(&record, "measurement");
    assert_eq!(
        frames_in.len(),
        100,
        "1000 ticks, a frame every 10, each 5 ticks late"
    );
    let mut frame_in = boxed::<Measurement>();
    let tips = rows(&dir.join("tip.csv"), dt);
    let errors = rows(&dir.join("errors.csv"), dt);
    let (mut truth, mut estimate) = (boxed::<Truth>(), boxed::<Estimate>());
    truth.decode(&truths[&0]).expect("Truth 0");
    // the frame `base`: at the clamped base, with the global axes (the base is not rotated)
    let base = [0, 1, 2].map(|c| truth.p[c][0]);
    for (k, expect) in [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        .iter()
        .enumerate()
    {
        assert_eq!(truth.r[k][0], *expect, "R of the base");
    }
    let local = |p: [f64; 3]| [p[0] - base[0], p[1] - base[1], p[2] - base[2]];
    let frames = 0.2 / dt / every as f64 + 1.0;
    for channel in ["scene", "errors", "tip"] {
        let got = view[channel].as_array().expect("messages").len();
        assert_eq!(got as f64, frames, "{channel}: messages");
    }

    for (j, scene) in view["scene"].as_array().expect("scenes").iter().enumerate() {
        let tick = j as u64 * every;
        let ns = (tick as f64 * dt * 1e9).round() as u64;
        assert_eq!(scene["log_time"].as_u64(), Some(ns), "frame {j}");
        truth.decode(&truths[&tick]).expect("a Truth");
        estimate.decode(&estimates[&tick]).expect("an Estimate");
        let entities = scene["entities"].as_array().expect("entities");
        let ids: Vec<&str> = entities
            .iter()
            .map(|e| e["id"].as_str().expect("id"))
            .collect();
        assert_eq!(
            ids,
            ["actual", "desired", "estimate", "markers", "uncertainty"],
            "tick {tick}"
        );
        // the markers: the last frame arrived by this tick (none before the first), as spheres
        let spheres = entities[3]["spheres"].as_array().expect("spheres");
        match frames_in.range(..=tick).next_back() {
            None => assert!(spheres.is_empty(), "tick {tick}: no frame has arrived"),
            Some((_, bytes)) => {
                frame_in.decode(bytes).expect("a Measurement");
                assert_eq!(spheres.len(), 20, "tick {tick}: the estimator's free nodes");
                for (j, sphere) in spheres.iter().enumerate() {
                    let y = local([0, 1, 2].map(|c| frame_in.y[c][j]));
                    assert_eq!(point(&sphere["at"]), y, "tick {tick} marker {j}");
                    assert!(point(&sphere["size"]).iter().all(|&d| d > 0.0));
                }
            }
        }
        let arm = |e: &serde_json::Value| -> Vec<[f64; 3]> {
            assert_eq!(e["frame_id"], "base");
            assert_eq!(e["stamp_ns"].as_u64(), Some(ns));
            assert_eq!(e["type"], serde_json::json!([0]), "one LINE_STRIP");
            e["points"][0]
                .as_array()
                .expect("points")
                .iter()
                .map(point)
                .collect()
        };
        let (actual, desired, estimated) =
            (arm(&entities[0]), arm(&entities[1]), arm(&entities[2]));
        assert_eq!(actual.len(), n);
        assert_eq!(desired.len(), n);
        for i in 0..n {
            // the decoded rod is the Truth block of the same tick, to the bit
            let p = local([0, 1, 2].map(|c| truth.p[c][i]));
            assert_eq!(actual[i], p, "tick {tick} node {i}: actual");
            let e = local([0, 1, 2].map(|c| estimate.p[c][i]));
            assert_eq!(estimated[i], e, "tick {tick} node {i}: estimate");
        }
        // the desired arm is the one the tracking error is measured from: its largest distance
        // to the actual arm is e_p of errors.csv
        let farthest = (0..n)
            .map(|i| {
                (0..3)
                    .map(|c| (actual[i][c] - desired[i][c]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.0, f64::max);
        let row = &errors[&tick];
        assert!(
            (farthest - row[1]).abs() <= 1e-12 * (1.0 + row[1]),
            "tick {tick}: desired arm {farthest} m from the actual, e_p = {}",
            row[1]
        );
    }

    let names = [
        "e_p", "e_R", "e_v", "e_w", "eps_p", "eps_R", "eps_v", "eps_w",
    ];
    for (j, m) in view["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .enumerate()
    {
        let tick = j as u64 * every;
        let msg = &m["message"];
        let row = &errors[&tick];
        assert_eq!(msg["t"].as_f64(), Some(row[0]), "tick {tick}");
        for (c, name) in names.iter().enumerate() {
            assert_eq!(msg[name].as_f64(), Some(row[c + 1]), "tick {tick}: {name}");
        }
    }
    for (j, m) in view["tip"].as_array().expect("tips").iter().enumerate() {
        let tick = j as u64 * every;
        let msg = &m["message"];
        let row = &tips[&tick];
        assert_eq!(
            xyz(&msg["truth"]),
            local([row[1], row[2], row[3]]),
            "tick {tick}: the true tip against tip.csv"
        );
        estimate.decode(&estimates[&tick]).expect("an Estimate");
        assert_eq!(
            xyz(&msg["estimate"]),
            local([0, 1, 2].map(|c| estimate.p[c][n - 1])),
            "tick {tick}: the estimated tip"
        );
    }
    layout_shows(&view);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `foxglove/layout.json` draws what the record has: its 3D panel the scene in its frame, every
/// plotted path a field of the decoded messages.
fn layout_shows(view: &serde_json::Value) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../foxglove/layout.json");
    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("the layout")).expect("JSON");
    let panels = layout["configById"].as_object().expect("panels");
    let mut plotted = 0;
    for (id, panel) in panels {
        if id.starts_with("3D!") {
            assert_eq!(panel["followTf"], "base", "{id}");
            let topics = panel["topics"].as_object().expect("topics");
            assert!(
                topics.keys().all(|t| view["schemas"].get(t).is_some()),
                "{id}"
            );
            assert!(topics.contains_key("/rodloop/scene"), "{id}");
        }
        for p in panel["paths"].as_array().into_iter().flatten() {
            let value = p["value"].as_str().expect("a message path");
            let (topic, fields) = value.split_once('.').expect("topic.field");
            let channel = topic.strip_prefix("/rodloop/").expect("a rodloop topic");
            let first = &view[channel][0]["message"];
            let field = fields.split('.').fold(first, |v, f| &v[f]);
            assert!(
                field.is_number(),
                "{id}: {value} is not a number of {first}"
            );
            plotted += 1;
        }
    }
    assert!(plotted >= 8, "the errors are plotted");
}

/// A run's digests recomputed by readers nobody here wrote: the PyPI mcap reader and the PyPI
/// `xxhash` take XXH3-128 of each topic's recorded blocks end to end, and of the four digests
/// (`tests/python/check_digests.py`), for a single-process run (whose digests are hashed on
/// the loop's side thread) and a three-process one (on the recorder's). With
/// `output.record_every = 1` the record holds every block the digests saw.
#[test]
fn the_digests_are_xxh3_of_the_recorded_blocks_as_pythons_xxhash_computes_them() {
    let Some(py) = python() else { return };
    let mut run_digests = Vec::new();
    for mode in ["single", "multi"] {
        let dir = scratch(&format!("digests-{mode}"));
        // a camera, so that Measurement has fewer blocks than the other topics
        run_into(
            &dir,
            &[
                &["--mode", mode, "--set", "sim.duration=0.1"][..],
                CAMERA_EVERY_BLOCK,
            ]
            .concat(),
        );
        let summary = support::summary(&dir);
        let python = python_json(&py, "check_digests.py", &dir.join("run.mcap"));
        let blocks = |v: &serde_json::Value, t: &str| v["digests"][t]["blocks"].as_u64();
        assert_eq!(
            blocks(&python, "measurement"),
            Some(50),
            "{mode}: 500 ticks, a frame every 10"
        );
        for t in ["truth", "estimate", "command"] {
            assert!(blocks(&python, t) >= Some(500), "{mode}: {t} every tick");
        }
        let digests = serde_json::to_value(&summary.digests).expect("digests");
        assert_eq!(digests, python["digests"], "{mode}");
        assert_eq!(summary.digest, python["digest"], "{mode}");
        run_digests.push(summary.digest);
        let _ = std::fs::remove_dir_all(&dir);
    }
    assert_eq!(run_digests[0], run_digests[1], "single = multi");
}
