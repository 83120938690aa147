//! Each role of a three-process run times its parts of a tick into HDR histograms in the run's
//! folder (docs/guide.md, "What a run writes"): the driver's frame and step, the estimator's and
//! the controller's answer, work after the tick and wait — one value per tick each part has,
//! counted against the run's own tick count in `summary.json`, read back as the standard
//! `.hgrm` percentile text (HdrHistogram's `outputPercentileDistribution` format).
#[path = "support/summary.rs"]
mod support;

use std::path::Path;
use std::process::Command;

/// The `Total count` and the percentile rows (value µs, percentile) of an `.hgrm` file.
fn read_hgrm(path: &Path) -> (u64, Vec<(f64, f64)>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let total = text
        .lines()
        .find_map(|l| l.split("Total count    =").nth(1))
        .and_then(|t| t.trim().trim_end_matches(']').trim().parse().ok())
        .unwrap_or_else(|| panic!("{}: no Total count", path.display()));
    let rows = text
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            let v = w.next()?.parse::<f64>().ok()?;
            let q = w.next()?.parse::<f64>().ok()?;
            Some((v, q))
        })
        .collect();
    (total, rows)
}

#[test]
fn a_three_process_run_writes_each_roles_parts_once_a_tick() {
    let out = std::env::temp_dir().join(format!("rodloop-role-parts-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"))
        .args(["run", "--mode", "multi", "--set", "sim.duration=0.1"])
        .args(["--set", "output.record=false", "--out"])
        .arg(&out)
        .output()
        .expect("rodloop starts");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // `ticks` steps join ticks 0 … ticks
    let steps = support::summary(&out).ticks;
    assert!(steps > 100);
    let ticks = steps + 1;
    // every tick publishes a frame (the default sensor) and the estimator answers it; every
    // tick but the last is stepped, has work after it and a command (the last has none to
    // give: its controller does not wait for it)
    for (name, count) in [
        ("driver_frame", ticks),
        ("driver_step", steps),
        ("estimator_process", ticks),
        ("estimator_after", steps),
        ("estimator_wait", ticks),
        ("controller_process", steps),
        ("controller_after", steps),
        ("controller_wait", steps),
        // no clock to be late for outside --realtime
        ("driver_wake", 0),
    ] {
        let (total, rows) = read_hgrm(&out.join(format!("{name}.hgrm")));
        assert_eq!(total, count, "{name}: values recorded, of {ticks} ticks");
        if count > 0 {
            assert!(rows.len() > 3, "{name}: percentile rows");
            assert!(
                rows.windows(2)
                    .all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1),
                "{name}: percentiles in order"
            );
            assert!(rows[0].0 > 0.0, "{name}: a part takes time");
        }
    }
    let _ = std::fs::remove_dir_all(&out);
}
