//! `summary.json`, as one typed value: what every run's recorder writes ([`Summary`]) and, in a
//! three-process run, what the launcher adds from the roles' reports ([`MultiProcess`]). The
//! writers fill it and [`Summary::write`] writes it; the tests read it back with
//! [`Summary::read`]. docs/reference/summary.md documents every field.

use crate::{write_json, RunError};
use rodloop_shared::config::Config;
use rodloop_shared::driver::DriverState;
use rodloop_shared::dynamics::{Energy, StepBound};
use serde::{Deserialize, Deserializer, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// A number that JSON wrote as `null` (not finite: a diverged run's) reads back as NaN.
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn nan_if_null3<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    Ok(<[Option<f64>; 3]>::deserialize(d)?.map(|x| x.unwrap_or(f64::NAN)))
}

/// The whole of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub config: Config,
    pub mode: Mode,
    pub ticks: u64,
    pub dt: f64,
    pub final_time: f64,
    pub wall_time_s: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub realtime_factor: f64,
    #[serde(deserialize_with = "nan_if_null3")]
    pub final_tip_position: [f64; 3],
    pub tip_csv: TipCsv,
    pub measurement_noise: MeasurementNoise,
    pub roles: Roles,
    pub initial_tracking_error: Errors,
    pub final_tracking_error: Errors,
    /// `None` (null) with `services.truth = false`, and for a run that ended before
    /// `max_estimation_error_after_s` (no tick to take the maximum over).
    pub max_estimation_error: Option<Errors>,
    pub max_estimation_error_after_s: f64,
    pub reference: String,
    /// `None` (null) when the run has no estimator.
    pub final_estimate_material: Option<Material>,
    pub integrator: Integrator,
    pub energy_initial: EnergyReport,
    pub energy_final: EnergyReport,
    pub digest: String,
    pub digests: Digests,
    pub ended: Ended,
    /// The keys of a three-process run (`--mode multi`), at the top level beside the others;
    /// `None` in one process.
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub multi: Option<MultiProcess>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Single,
    Multi,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TipCsv {
    pub every_ticks: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeasurementNoise {
    pub reading: String,
    pub variance_m2: f64,
    pub std_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Roles {
    pub controller: bool,
    pub estimator: bool,
}

/// Sup-norms over the nodes of the estimator's grid: position m, rotation angle rad, velocity
/// m/s, angular velocity rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Errors {
    #[serde(deserialize_with = "nan_if_null")]
    pub p: f64,
    #[serde(rename = "R", deserialize_with = "nan_if_null")]
    pub r: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub v: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub w: f64,
}

/// The filter's material at the end, as factors of `estimator.rod`'s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Material {
    pub bending_stiffness: f64,
    pub density: f64,
    pub of: String,
}

impl Material {
    pub fn new([bending, density]: [f64; 2]) -> Material {
        Material {
            bending_stiffness: bending,
            density,
            of: "estimator.rod's: factors of its bending stiffness E·J and its density".into(),
        }
    }
}

/// The integrator's step analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Integrator {
    pub scheme: String,
    pub substeps: u32,
    pub substep_s: f64,
    pub stable_step_limit_s: f64,
    pub omega_max_rad_s: f64,
}

impl From<&StepBound> for Integrator {
    fn from(b: &StepBound) -> Integrator {
        Integrator {
            scheme: "kick-drift-kick, split gyroscopic precession, exponential map".into(),
            substeps: b.substeps,
            substep_s: b.h,
            stable_step_limit_s: b.h_limit,
            omega_max_rad_s: b.omega_max,
        }
    }
}

/// The rod's energy, J.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnergyReport {
    #[serde(deserialize_with = "nan_if_null")]
    pub kinetic: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub elastic: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub gravity: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub total: f64,
}

impl From<&Energy> for EnergyReport {
    fn from(e: &Energy) -> EnergyReport {
        EnergyReport {
            kinetic: e.kinetic,
            elastic: e.elastic,
            gravity: e.gravity,
            total: e.total(),
        }
    }
}

/// Per topic: the digest of its block encodings and how many blocks.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Digests {
    Topics {
        measurement: TopicDigest,
        truth: TopicDigest,
        estimate: TopicDigest,
        command: TopicDigest,
    },
    /// The hashing thread stopped: no digests.
    Lost { error: String },
}

impl Digests {
    /// The digest of `topic` (`"measurement"`, `"truth"`, `"estimate"`, `"command"`); `None`
    /// when the digests were lost or there is no such topic.
    pub fn topic(&self, topic: &str) -> Option<&TopicDigest> {
        match (self, topic) {
            (Digests::Topics { measurement, .. }, "measurement") => Some(measurement),
            (Digests::Topics { truth, .. }, "truth") => Some(truth),
            (Digests::Topics { estimate, .. }, "estimate") => Some(estimate),
            (Digests::Topics { command, .. }, "command") => Some(command),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TopicDigest {
    pub digest: String,
    pub blocks: u64,
}

/// How the run ended: `{"status": "completed"}` or `{"status": "failed", …}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "lowercase")]
pub enum Ended {
    Completed,
    Failed(Box<Failure>),
}

impl Ended {
    /// The failure, if the run stopped early.
    pub fn failure(&self) -> Option<&Failure> {
        match self {
            Ended::Completed => None,
            Ended::Failed(f) => Some(f),
        }
    }
}

/// Who broke a three-process run, when, and what the arm got.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Failure {
    pub role: String,
    pub reason: String,
    pub last_complete_tick: Option<u64>,
    pub noticed_monotonic_ns: u64,
    pub safe_command: Option<SafeCommand>,
}

/// What the driver did once the loop broke, from its report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafeCommand {
    /// `"zero"` or `"hold"`.
    pub command: String,
    pub from_tick: u64,
    pub ticks: u64,
    pub refused: Option<String>,
    pub reason: String,
    /// Absent from a driver that does not report it (the Python one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noticed_monotonic_ns: Option<u64>,
    pub state: Option<DriverState>,
}

/// The keys of a three-process run: the roles' timing and rejections, the launcher's watch.
/// A field a driver's report lacks is `None` (null).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiProcess {
    pub realtime: bool,
    pub deadline_misses: Option<u64>,
    pub late_commands: Option<u64>,
    pub overrun: Option<String>,
    pub deadline_miss_causes: Option<MissCauses>,
    pub host_cpus: Option<Vec<HostCpu>>,
    pub rt_throttle: Option<RtThrottle>,
    pub scheduling: Option<String>,
    pub idle_poll: Option<IdlePoll>,
    pub latency_us: Latency,
    pub rejected: Rejected,
    pub memory: Memory,
    pub prefix: String,
    pub stale_runs_removed: Vec<String>,
}

/// Why the `--realtime` loop's commands were late.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MissCauses {
    pub overrun: u64,
    pub behind: u64,
    pub runs: u64,
    pub longest_run: u64,
    pub max_start_delay_us: f64,
}

/// One core over the run, from `/proc/stat`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostCpu {
    pub cpu: usize,
    pub steal_s: f64,
    pub idle: f64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RtThrottle {
    pub sched_rt_runtime_us: i64,
    pub sched_rt_period_us: i64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct IdlePoll {
    pub cores_polled: usize,
}

/// The latency distributions; `None` (null) where no role reported one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Latency {
    pub tick_period: Option<Percentiles>,
    pub critical_path: Option<Percentiles>,
    pub riccati: Option<Percentiles>,
}

/// A latency distribution's percentiles, µs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub p9999_us: f64,
    pub max_us: f64,
}

/// The blocks each role would not act on; `None` (null) without the role.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rejected {
    pub measurement: Option<u64>,
    pub estimate_or_truth: Option<u64>,
    pub command: Option<u64>,
}

/// The processes' resident memory.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Memory {
    pub warmup_ticks: u64,
    /// Per process (`driver`, `estimator`, `controller`, `launcher`).
    pub kb: BTreeMap<String, ProcessMemory>,
}

/// One process's resident kB after the warm-up and at the end, and the difference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcessMemory {
    pub after_warmup: Option<u64>,
    pub end: Option<u64>,
    pub growth: Option<i64>,
}

impl Summary {
    /// `dir/summary.json`, pretty-printed, staged and renamed into place.
    pub fn write(&self, dir: &Path) -> Result<(), RunError> {
        write_json(dir, "summary.json", self)
    }

    /// `dir/summary.json` read back. A three-process run's keys that do not read say so (the
    /// flattened [`MultiProcess`] would otherwise read as absent).
    pub fn read(dir: &Path) -> Result<Summary, String> {
        let path = dir.join("summary.json");
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let summary =
            Summary::deserialize(&value).map_err(|e| format!("{}: {e}", path.display()))?;
        if summary.mode == Mode::Multi && summary.multi.is_none() {
            let err = MultiProcess::deserialize(&value).err();
            return Err(format!(
                "{}: a three-process run's keys do not read: {err:?}",
                path.display()
            ));
        }
        Ok(summary)
    }

    /// The three-process keys; panics for a one-process run's summary (for tests).
    pub fn multi(&self) -> &MultiProcess {
        self.multi
            .as_ref()
            .expect("a three-process run's summary (mode \"multi\")")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn every_field_set() -> Summary {
        let e = Errors::default();
        let energy = EnergyReport {
            kinetic: 0.0,
            elastic: 0.0,
            gravity: 0.0,
            total: 0.0,
        };
        let pct = Percentiles {
            count: 1,
            p50_us: 1.0,
            p99_us: 1.0,
            p999_us: 1.0,
            p9999_us: 1.0,
            max_us: 1.0,
        };
        let topic = || TopicDigest {
            digest: "0".into(),
            blocks: 1,
        };
        Summary {
            config: Config::default(),
            mode: Mode::Multi,
            ticks: 1,
            dt: 1.0,
            final_time: 1.0,
            wall_time_s: 1.0,
            realtime_factor: 1.0,
            final_tip_position: [0.0; 3],
            tip_csv: TipCsv { every_ticks: 1 },
            measurement_noise: MeasurementNoise {
                reading: String::new(),
                variance_m2: 1.0,
                std_m: 1.0,
            },
            roles: Roles {
                controller: true,
                estimator: true,
            },
            initial_tracking_error: e,
            final_tracking_error: e,
            max_estimation_error: Some(e),
            max_estimation_error_after_s: 0.5,
            reference: "truth".into(),
            final_estimate_material: Some(Material::new([1.0, 1.0])),
            integrator: Integrator {
                scheme: String::new(),
                substeps: 1,
                substep_s: 1.0,
                stable_step_limit_s: 1.0,
                omega_max_rad_s: 1.0,
            },
            energy_initial: energy,
            energy_final: energy,
            digest: "0".into(),
            digests: Digests::Topics {
                measurement: topic(),
                truth: topic(),
                estimate: topic(),
                command: topic(),
            },
            ended: Ended::Failed(Box::new(Failure {
                role: "driver".into(),
                reason: String::new(),
                last_complete_tick: Some(1),
                noticed_monotonic_ns: 1,
                safe_command: Some(SafeCommand {
                    command: "zero".into(),
                    from_tick: 1,
                    ticks: 1,
                    refused: Some(String::new()),
                    reason: String::new(),
                    noticed_monotonic_ns: Some(1),
                    state: Some(DriverState {
                        tick: 1,
                        tip: [0.0; 3],
                    }),
                }),
            })),
            multi: Some(MultiProcess {
                realtime: false,
                deadline_misses: Some(0),
                late_commands: Some(0),
                overrun: Some("skip".into()),
                deadline_miss_causes: Some(MissCauses {
                    overrun: 0,
                    behind: 0,
                    runs: 0,
                    longest_run: 0,
                    max_start_delay_us: 0.0,
                }),
                host_cpus: Some(vec![HostCpu {
                    cpu: 0,
                    steal_s: 0.0,
                    idle: 0.0,
                }]),
                rt_throttle: Some(RtThrottle {
                    sched_rt_runtime_us: 1,
                    sched_rt_period_us: 1,
                }),
                scheduling: Some("SCHED_OTHER".into()),
                idle_poll: Some(IdlePoll { cores_polled: 1 }),
                latency_us: Latency {
                    tick_period: Some(pct.clone()),
                    critical_path: Some(pct.clone()),
                    riccati: Some(pct),
                },
                rejected: Rejected {
                    measurement: Some(0),
                    estimate_or_truth: Some(0),
                    command: Some(0),
                },
                memory: Memory {
                    warmup_ticks: 1,
                    kb: BTreeMap::from([(
                        "driver".to_string(),
                        ProcessMemory {
                            after_warmup: Some(1),
                            end: Some(1),
                            growth: Some(0),
                        },
                    )]),
                },
                prefix: "rl1_".into(),
                stale_runs_removed: vec![],
            }),
        }
    }

    /// Every key of `summary.json` — each top-level field, each of `ended`'s — is named in
    /// docs/reference/summary.md as `` `name` ``, and the page's field tables name no other.
    #[test]
    fn the_reference_page_lists_exactly_the_fields() {
        let page = include_str!("../../../docs/reference/summary.md");
        let value = serde_json::to_value(every_field_set()).expect("serializes");
        let top: Vec<&String> = value.as_object().expect("an object").keys().collect();
        let ended: Vec<&String> = value["ended"].as_object().expect("ended").keys().collect();
        for name in top.iter().chain(&ended) {
            assert!(
                page.contains(&format!("`{name}`")),
                "docs/reference/summary.md does not name `{name}`"
            );
        }
        // the tables' first column: `a`, or `a`, `b`
        let mut listed = Vec::new();
        for line in page.lines().filter(|l| l.starts_with("| `")) {
            let first = line.split('|').nth(1).unwrap_or("");
            listed.extend(
                first
                    .split(',')
                    .map(|n| n.trim().trim_matches('`').to_string()),
            );
        }
        for name in &listed {
            assert!(
                top.iter().chain(&ended).any(|k| *k == name),
                "docs/reference/summary.md lists `{name}`, which summary.json does not have"
            );
        }
    }

    /// What is written reads back the same.
    #[test]
    fn a_summary_reads_back_as_written() {
        let s = every_field_set();
        let text = serde_json::to_string(&s).expect("serializes");
        let back: Summary = serde_json::from_str(&text).expect("reads");
        assert_eq!(back, s);
        let single = Summary {
            mode: Mode::Single,
            multi: None,
            ended: Ended::Completed,
            ..s
        };
        let value = serde_json::to_value(&single).expect("serializes");
        assert_eq!(value["ended"], serde_json::json!({ "status": "completed" }));
        assert!(value.get("prefix").is_none());
        let back: Summary = serde_json::from_value(value).expect("reads");
        assert_eq!(back, single);
    }
}
