//! Faults injected into real multi-process runs (README, "What happens when things fail"): a role
//! killed with SIGKILL at random ticks, a role stopped with SIGSTOP, the launcher killed, a
//! driver publishing poisoned measurements, a peer built for another grid, two runs at once.
//! Each checks what the user relies on: the run stops (never an endless wait), the driver
//! applies the safe command from the next tick on — checked against an independent simulation
//! of the recorded state under zero input — the launcher names the role and the last complete
//! tick in one line, the record says how the run ended, and nothing is left running.
#[path = "support/summary.rs"]
mod support;

use rand::{Rng, SeedableRng};
use rodloop_report::summary::Ended;
use rodloop_runtime::process::monotonic_ns;
use rodloop_shared::blocks::{boxed, Block, Truth};
use rodloop_shared::config::Config;
use rodloop_shared::cosserat::AppliedLoads;
use rodloop_shared::dynamics::Simulator;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The killed-launcher test checks that *its* stale files are there until a run removes them;
/// every other test starts runs that remove stale files: it runs alone.
static SERIAL: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn shared() -> std::sync::RwLockReadGuard<'static, ()> {
    SERIAL.read().unwrap_or_else(|e| e.into_inner())
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rodloop-faults-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn start(out: &Path, sets: &[String]) -> Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"));
    c.arg("run");
    for s in sets {
        c.args(["--set", s]);
    }
    c.args(["--out", out.to_str().expect("utf-8")])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rodloop starts")
}

/// The processes whose command line mentions `needle` (each run's output folder is unique).
fn processes_with(needle: &str) -> Vec<(u32, String)> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        // a zombie has an empty command line: it is gone
        if cmd.contains(needle) {
            found.push((pid, cmd));
        }
    }
    found
}

/// The pid of the `role` process of the run writing to `out`, once it exists.
fn role_pid(out: &Path, role: &str) -> Option<u32> {
    let needle = out.to_str().expect("utf-8");
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) {
        if let Some((pid, _)) = processes_with(needle)
            .into_iter()
            .find(|(_, cmd)| cmd.contains(&format!(" role {role} ")))
        {
            return Some(pid);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    None
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill() only sends a signal.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// Waits for the launcher to end; its exit code and stderr.
fn finish(mut child: Child) -> (Option<i32>, String) {
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    let status = child.wait().expect("the launcher ends");
    (status.code(), err)
}

/// Every block of `topic` in a record, by tick (a record cut short is read to where it ends).
fn recorded(path: &Path, topic: &str) -> std::collections::BTreeMap<u64, Vec<u8>> {
    let bytes = std::fs::read(path).expect("run.mcap");
    let mut blocks = std::collections::BTreeMap::new();
    let Ok(stream) = mcap::MessageStream::new(&bytes) else {
        return blocks;
    };
    for m in stream {
        let Ok(m) = m else { break };
        if m.channel.topic == format!("/rodloop/{topic}") {
            let tick = u64::from_le_bytes(m.data[..8].try_into().expect("a header"));
            blocks.insert(tick, m.data.into_owned());
        }
    }
    blocks
}

/// The tip after `ticks` ticks of zero input from the recorded Truth of `from`: what the safe
/// command must have left, computed here with the simulator alone.
fn tip_under_zero_input(config: &Config, record: &Path, from: u64, ticks: u64) -> Option<[f64; 3]> {
    let truths = recorded(record, "truth");
    let bytes = truths.get(&from)?;
    let mut truth = boxed::<Truth>();
    truth.decode(bytes).expect("a Truth block");
    let mut sim = Simulator::new(config).expect("valid config");
    let mut x = sim.state().clone();
    truth.state(&mut x);
    sim.load_state(&x);
    let zero = AppliedLoads::zeros(config.rod.nodes);
    for _ in 0..ticks {
        sim.set_applied(&zero);
        sim.step();
    }
    let tip = sim.tip();
    Some([tip.x, tip.y, tip.z])
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The settings of the fault runs: a small grid (fast), long enough never to end by itself, and
/// a peer deadline far beyond the test, so that only the detection of a death can stop a run.
fn fault_sets(extra: &[&str]) -> Vec<String> {
    let mut sets: Vec<String> = [
        "rod.nodes=11",
        "sim.duration=20",
        "safety.peer_deadline_ms=60000",
        // the record of every block: the checks below read the Truth of any tick
        "output.record_every=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    sets.extend(extra.iter().map(|s| s.to_string()));
    sets
}

#[test]
fn a_role_killed_at_random_ticks_is_named_and_the_driver_holds_the_safe_command() {
    let _serial = shared();
    let kills: usize = std::env::var("RODLOOP_KILLS")
        .ok()
        .and_then(|k| k.parse().ok())
        .unwrap_or(20);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
    let sets = fault_sets(&[]);
    let config = Config::load(None, &sets).expect("valid");
    for (role, label) in [
        ("estimator", "estimator"),
        ("controller", "controller"),
        ("plant", "driver"),
    ] {
        let (mut launcher_ms, mut driver_ms) = (Vec::new(), Vec::new());
        let (mut death_ms, mut after_death_ms) = (Vec::new(), Vec::new());
        let mut safe_checked = 0;
        for i in 0..kills {
            let out = scratch(&format!("kill-{role}-{i}"));
            let child = start(&out, &sets);
            let pid = role_pid(&out, role).expect("the role starts");
            // a random moment: start-up, or any tick of the first few thousand
            std::thread::sleep(Duration::from_micros(rng.random_range(0..600_000)));
            let killed = monotonic_ns();
            signal(pid, libc::SIGKILL);
            // when it is dead (a zombie, or reaped): a SIGKILLed process still has to be
            // scheduled to die, on a core its peers keep busy
            let died = std::thread::spawn(move || loop {
                let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
                let state = stat
                    .rsplit(')')
                    .next()
                    .and_then(|r| r.split_whitespace().next());
                if matches!(state, None | Some("Z") | Some("X")) {
                    return monotonic_ns();
                }
                std::thread::sleep(Duration::from_micros(100));
            });
            let (code, err) = finish(child);
            let died = died.join().expect("the watch ends");
            death_ms.push(died.saturating_sub(killed) as f64 * 1e-6);
            assert_eq!(code, Some(1), "{role} kill {i}: {err}");
            assert_eq!(err.trim().lines().count(), 1, "{role} kill {i}: {err}");
            assert!(
                err.contains(&format!(
                    "the {label} process was killed by signal 9 (SIGKILL)"
                )),
                "{role} kill {i}: {err}"
            );
            // nothing of the run is left running
            let left = processes_with(out.to_str().expect("utf-8"));
            assert!(left.is_empty(), "{role} kill {i}: left running: {left:?}");
            let ended = support::summary(&out).ended;
            let ended = ended.failure().expect("status failed");
            assert_eq!(ended.role, label, "{ended:?}");
            let noticed = ended.noticed_monotonic_ns;
            launcher_ms.push(noticed.saturating_sub(killed) as f64 * 1e-6);
            after_death_ms.push(noticed.saturating_sub(died) as f64 * 1e-6);
            let safe = ended.safe_command.as_ref();
            if let (Some(last), true) = (ended.last_complete_tick, label != "driver") {
                assert!(
                    err.contains(&format!("after tick {last}")),
                    "{role} kill {i}: {err}"
                );
                // the safe command from the tick after the last complete one
                let safe = safe
                    .unwrap_or_else(|| panic!("{role} kill {i}: no safe command: {ended:?} {err}"));
                let from = safe.from_tick;
                // the safe command starts a tick later only for a tick the arm got and the
                // record lacks a block of: a publisher hands a sample to its subscribers one
                // after another, and one SIGKILLed between the driver's (or controller's)
                // delivery and the recorder's never gives the recorder its block; or the
                // recorder, draining once it sees the death, looks for the tick's command or
                // truth before the live peers have sent it (both rare)
                if from == last + 2 {
                    let topics: &[&str] = if role == "estimator" {
                        &["estimate", "command", "truth"]
                    } else {
                        &["command", "truth"]
                    };
                    let lacking = topics.iter().find(|topic| {
                        !recorded(&out.join("run.mcap"), topic).contains_key(&(last + 1))
                    });
                    assert!(
                        lacking.is_some(),
                        "{role} kill {i}: tick {} recorded whole, yet not complete: {ended:?}",
                        last + 1
                    );
                } else {
                    assert_eq!(from, last + 1, "{ended:?}");
                }
                assert_eq!(safe.command, "zero", "{ended:?}");
                let noticed = safe.noticed_monotonic_ns.expect("a time");
                driver_ms.push(noticed.saturating_sub(killed) as f64 * 1e-6);
                // and it was zero input: the simulator alone, from the recorded state, lands
                // where the driver did, bit for bit
                let held = safe.ticks;
                if let Some(tip) = tip_under_zero_input(&config, &out.join("run.mcap"), from, held)
                {
                    let state = safe.state.expect("the driver's state");
                    assert_eq!(state.tip, tip, "{role} kill {i}");
                    assert_eq!(state.tick, from + held);
                    safe_checked += 1;
                }
            }
            let _ = std::fs::remove_dir_all(&out);
        }
        // a death is noticed by waiting on it, not by a deadline (60 s here): each within a
        // bound no deadline would meet (wall times are reported, not asserted, beyond that)
        let max = launcher_ms.iter().copied().fold(0.0, f64::max);
        assert!(max < 5000.0, "{role}: noticed after {max} ms");
        eprintln!(
            "{role}: {kills} SIGKILLs; dead p50 {:.2} ms, max {:.2} ms after kill(); the launcher noticed p50 {:.2} ms, max {:.2} ms after the death, p50 {:.2} ms, max {max:.2} ms after kill(){}",
            percentile(&mut death_ms, 0.5),
            percentile(&mut death_ms, 1.0),
            percentile(&mut after_death_ms, 0.5),
            percentile(&mut after_death_ms, 1.0),
            percentile(&mut launcher_ms, 0.5),
            if driver_ms.is_empty() {
                String::new()
            } else {
                format!(
                    "; driver noticed p50 {:.2} ms, max {:.2} ms",
                    percentile(&mut driver_ms, 0.5),
                    percentile(&mut driver_ms, 1.0)
                )
            }
        );
        if label != "driver" && kills >= 5 {
            assert!(safe_checked >= 1, "{role}: no kill landed mid-run");
        }
    }
}

#[test]
fn a_stopped_role_is_treated_as_dead_after_its_deadline() {
    let _serial = shared();
    for (role, label, block) in [
        ("estimator", "estimator", "Estimate"),
        ("controller", "controller", "Command"),
        ("plant", "driver", "Measurement"),
    ] {
        let out = scratch(&format!("stop-{role}"));
        let child = start(&out, &fault_sets(&["safety.peer_deadline_ms=200"]));
        let pid = role_pid(&out, role).expect("the role starts");
        // stopped mid-run: once the record on disk has its first flush (500 ticks)
        let going = Instant::now();
        while rodloop_replay::Recording::open(&out.join("run.mcap")).map_or(0, |r| r.ticks()) == 0 {
            assert!(
                going.elapsed() < Duration::from_secs(60),
                "the run does not advance"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        signal(pid, libc::SIGSTOP);
        let (code, err) = finish(child);
        assert_eq!(code, Some(1), "{role}: {err}");
        // the driver publishes two blocks a tick: a stop can land between its Measurement and
        // its Truth, and then the Truth is the block that does not come
        let missing = |b: &str| err.contains(&format!("the {label} published no {b} of tick"));
        assert!(
            (missing(block) || (label == "driver" && missing("Truth")))
                && err.contains("within 200 ms"),
            "{role}: {err}"
        );
        if label != "driver" {
            assert!(err.contains("the driver applied the safe command"), "{err}");
        }
        let left = processes_with(out.to_str().expect("utf-8"));
        assert!(left.is_empty(), "{role}: left running: {left:?}");
        let ended = support::summary(&out).ended;
        assert_eq!(ended.failure().map(|f| f.role.as_str()), Some(label));
        let _ = std::fs::remove_dir_all(&out);
    }
}

#[test]
fn a_killed_launcher_leaves_a_record_that_replays_and_the_next_run_cleans_up() {
    let _alone = SERIAL.write().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("launcher");
    let a = dir.join("a");
    let sets = fault_sets(&[]);
    let child = start(&a, &sets);
    let launcher = child.id();
    role_pid(&a, "controller").expect("the roles start");
    // killed once the record on disk reads back 1000 ticks: at least one flush (every 500
    // ticks) is then behind it, however slow the machine
    let grown = Instant::now();
    while rodloop_replay::Recording::open(&a.join("run.mcap")).map_or(0, |r| r.ticks()) < 1000 {
        assert!(
            grown.elapsed() < Duration::from_secs(60),
            "the run does not advance"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // the run's domain, as its run file registers it
    let prefix = rodloop_shared::domain::live_runs()
        .expect("the runs folder")
        .into_iter()
        .find(|r| r.pid == launcher)
        .expect("the live run is listed")
        .prefix;
    signal(launcher, libc::SIGKILL);
    let (code, _) = finish(child);
    assert_eq!(code, None, "killed");
    // the roles see their launcher go and end
    let start_wait = Instant::now();
    while !processes_with(a.to_str().expect("utf-8")).is_empty() {
        assert!(
            start_wait.elapsed() < Duration::from_secs(5),
            "roles outlive their launcher"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // the record reads back to its last complete tick; flushed at least every 100 ms of
    // simulated time (500 ticks), so a run 1000 ticks in holds at least 500
    let recording =
        rodloop_replay::Recording::open(&a.join("run.mcap")).expect("a readable record");
    let held = recording.ticks() as u64;
    assert!(held >= 500, "only {held} ticks recorded");
    // the killed launcher's iceoryx2 files are still there — its shared memory, its root
    // folder and its run file, no longer locked; the next run removes them
    let runs = rodloop_shared::domain::runs_dir().expect("the runs folder");
    let leftovers = || {
        let shm = std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                    .count()
            })
            .unwrap_or(0);
        let files = [runs.join(&prefix), runs.join(format!("{prefix}.run"))]
            .iter()
            .filter(|p| p.exists())
            .count();
        shm + files
    };
    assert!(
        leftovers() > 2,
        "a killed launcher leaves its segments and files"
    );
    assert!(
        !rodloop_shared::domain::live_runs()
            .expect("the runs folder")
            .iter()
            .any(|r| r.prefix == prefix),
        "a dead run is not listed as live"
    );
    // the replay driver plays the cut record; estimator and controller give the same blocks
    let record = a.join("run.mcap");
    let duration = format!("sim.duration={}", (held - 1) as f64 * 2e-4);
    let replay = vec![
        "rod.nodes=11".to_string(),
        "services.driver=replay".to_string(),
        format!("services.record={}", record.display()),
        duration,
        "output.record_every=1".to_string(),
    ];
    let b = dir.join("b");
    let (code, err) = finish(start(&b, &replay));
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(leftovers(), 0, "the next run removed the stale files");
    let removed = support::summary(&b).multi().stale_runs_removed.clone();
    assert!(removed.contains(&prefix), "{removed:?}");
    for topic in ["estimate", "command"] {
        let (original, replayed) = (
            recorded(&record, topic),
            recorded(&b.join("run.mcap"), topic),
        );
        let mut compared = 0;
        for (tick, block) in &replayed {
            if let Some(o) = original.get(tick) {
                assert_eq!(o, block, "{topic} of tick {tick}");
                compared += 1;
            }
        }
        assert!(
            compared + 2 >= held as usize,
            "{topic}: {compared} of {held} compared"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A driver script: this build's poisoning driver (`rodloop role poison`).
fn poison_driver(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).expect("scratch");
    let path = dir.join("poison.sh");
    std::fs::write(
        &path,
        format!(
            "#!/bin/sh\nexec '{}' role poison \"$@\"\n",
            env!("CARGO_BIN_EXE_rodloop-e2e")
        ),
    )
    .expect("script");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    path
}

fn poisoned_run(out: &Path, driver: &Path, poison: &str, sets: &[&str]) -> (Option<i32>, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rodloop-e2e"));
    c.arg("run")
        .env("RODLOOP_POISON", poison)
        .args(["--set", &format!("services.driver={}", driver.display())]);
    for s in sets {
        c.args(["--set", s]);
    }
    let o = c
        .args(["--out", out.to_str().expect("utf-8")])
        .output()
        .expect("rodloop starts");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    )
}

#[test]
fn poisoned_measurements_are_rejected_counted_and_a_run_of_them_stops_the_loop() {
    let _serial = shared();
    let dir = scratch("poison");
    let driver = poison_driver(&dir);
    // three isolated poisons: rejected, counted, the filter coasts and the run completes
    let a = dir.join("a");
    let (code, err) = poisoned_run(
        &a,
        &driver,
        "nan@100,inf@101,jump@300",
        &["sim.duration=0.2", "output.record_every=1"],
    );
    assert_eq!(code, Some(0), "{err}");
    let s = support::summary(&a);
    let rejected = &s.multi().rejected;
    assert_eq!(rejected.measurement, Some(3), "{rejected:?}");
    assert_eq!(s.ended, Ended::Completed);
    // every estimate is finite, and the coasted ones are as good as their neighbours: the
    // estimate of tick 100 is the prediction, within a millimetre of the truth
    let estimates = recorded(&a.join("run.mcap"), "estimate");
    let truths = recorded(&a.join("run.mcap"), "truth");
    assert_eq!(estimates.len(), 1001);
    for tick in [100u64, 101, 300] {
        let mut e = boxed::<rodloop_shared::blocks::Estimate>();
        e.decode(&estimates[&tick]).expect("an Estimate");
        e.check_finite().expect("finite");
        let mut t = boxed::<Truth>();
        t.decode(&truths[&tick]).expect("a Truth");
        for i in 0..11 {
            let d: f64 = (0..3)
                .map(|c| (e.p[c][i] - t.p[c][i]).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(d < 1e-3, "tick {tick} node {i}: {d} m off");
        }
    }
    // poison from tick 400 on: the fifth rejection in a row (tick 404) stops the run
    let b = dir.join("b");
    let (code, err) = poisoned_run(
        &b,
        &driver,
        "nan@400+",
        &["sim.duration=0.2", "safety.max_rejections=5"],
    );
    assert_eq!(code, Some(1), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("tick 404: 5 Measurement blocks in a row rejected"),
        "{err}"
    );
    assert!(
        err.contains("the driver applied the safe command (zero input) from tick 404"),
        "{err}"
    );
    let ended = support::summary(&b).ended;
    let ended = ended.failure().expect("status failed");
    assert_eq!(ended.role, "estimator", "{ended:?}");
    assert_eq!(ended.last_complete_tick, Some(403), "{ended:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_peer_for_another_grid_is_refused_across_processes() {
    let _serial = shared();
    let dir = scratch("mismatch");
    std::fs::create_dir_all(&dir).expect("scratch");
    // a driver that reads another configuration than the run's: 11 nodes against 21
    let other = dir.join("other.toml");
    std::fs::write(&other, "[rod]\nnodes = 11\n").expect("config");
    let script = dir.join("driver.sh");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\nshift 2\nexec '{}' role plant --config '{}' \"$@\"\n",
            env!("CARGO_BIN_EXE_rodloop-e2e"),
            other.display()
        ),
    )
    .expect("script");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let out = dir.join("run");
    let (code, err) = finish(start(
        &out,
        &[
            format!("services.driver={}", script.display()),
            "sim.duration=0.1".to_string(),
        ],
    ));
    assert_eq!(code, Some(1), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("is for another run") && err.contains("21 nodes") && err.contains("11 nodes"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn two_runs_at_once_do_not_see_each_other() {
    let _serial = shared();
    let dir = scratch("twice");
    let sets = vec!["sim.duration=0.2".to_string()];
    let (a, b) = (start(&dir.join("a"), &sets), start(&dir.join("b"), &sets));
    let ((ca, ea), (cb, eb)) = (finish(a), finish(b));
    assert_eq!(ca, Some(0), "{ea}");
    assert_eq!(cb, Some(0), "{eb}");
    assert_eq!(
        support::summary(&dir.join("a")).digest,
        support::summary(&dir.join("b")).digest
    );
    let _ = std::fs::remove_dir_all(&dir);
}
