//! The replay driver's library: reads a run record (`run.mcap`, see `rodloop-recorder`)
//! and yields, tick by tick, the Measurement and Truth blocks the original driver published
//! (Measurements only, from a driver without Truth).
//! It is the template of a hardware driver: it speaks the driver contract but has no rod of its
//! own (docs/driver.md).

mod driver;
pub mod scan;
pub use driver::{check_source, ReplayDriver};

use mcap::records::Record;
use rodloop_shared::blocks::{Block, BlockError, Layout, Measurement, Truth};
use rodloop_shared::setpoint::Setpoint;
use std::path::{Path, PathBuf};

/// Why a record cannot be played.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplayError {
    /// The file cannot be read whole, or is not the record of a run: the file and what is wrong.
    #[error("{}: {reason}", path.display())]
    Record { path: PathBuf, reason: String },
    /// The record does not hold what the run needs (its Truth, its ticks): what to change.
    #[error("{0}")]
    Unfit(String),
    /// A run's record is the file it would play.
    #[error(
        "services.record = `{}` is this run's own record `{}` (both {}): a replay never writes where it reads; set --out to another folder",
        record.display(), own.display(), whole.display()
    )]
    OwnRecord {
        record: PathBuf,
        own: PathBuf,
        whole: PathBuf,
    },
    /// The record ends before a tick it is asked for.
    #[error("the record ends before tick {0}")]
    Ended(u64),
    /// A recorded block is not of this run's grid or tick.
    #[error(transparent)]
    Block(#[from] BlockError),
}

impl From<ReplayError> for rodloop_shared::driver::DriverError {
    fn from(e: ReplayError) -> Self {
        rodloop_shared::driver::DriverError::Device(e.to_string())
    }
}

/// The topics a replay reads.
enum Topic {
    Measurement,
    Truth,
    Setpoint,
    Other,
}

/// The recorded Measurement and Truth blocks of a run, in tick order.
pub struct Recording {
    /// The frames, with the tick each arrived in (one per tick, or fewer: the sensor's rate).
    measurements: Vec<(u64, Vec<u8>)>,
    truths: Vec<Vec<u8>>,
    /// The ticks between two recorded Truth blocks (the channel's `every_ticks`; 1 in a record
    /// of every block): a replay with Truth needs 1.
    truth_every: u64,
    /// Why the record ends early, when it was cut short (its run was killed before it closed
    /// the file): it is read up to its last complete tick.
    cut_short: Option<String>,
    /// The setpoints of the motion the run took (`/rodloop/setpoint`), in order.
    setpoints: Vec<Setpoint>,
}

impl Recording {
    /// Reads the `/rodloop/measurement` and `/rodloop/truth` channels of `path`, every CRC of
    /// the file checked ([`scan`]): a corrupted record is refused, naming the chunk. A record
    /// cut short (a killed run, a full disk: no data end, no footer) is read up to its last
    /// complete tick: every complete chunk the run wrote ([`Recording::cut_short`] says so).
    pub fn open(path: &Path) -> Result<Recording, ReplayError> {
        Recording::read(path, true)
    }

    /// [`Recording::open`]'s reading and checks without keeping the blocks (their bytes are
    /// empty): what the launcher asks before a replay starts.
    pub fn check(path: &Path) -> Result<Recording, ReplayError> {
        Recording::read(path, false)
    }

    /// Long because one pass over the file sorts every record into its channel and checks
    /// its sequence; the checks of the whole that follow need what the pass gathered.
    fn read(path: &Path, keep: bool) -> Result<Recording, ReplayError> {
        let fail = |e: &dyn std::fmt::Display| ReplayError::Record {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let (mut measurements, mut truths) = (Vec::new(), Vec::new());
        let mut setpoints = Vec::new();
        let mut truth_every = 1;
        // each channel's topic: the frames, the truths, or another (the view, the estimate...)
        let mut channels = std::collections::HashMap::new();
        let end = scan::scan(path, &mut |record| {
            let (header, data) = match record {
                Record::Channel(c) => {
                    let topic = match c.topic.as_str() {
                        "/rodloop/measurement" => Topic::Measurement,
                        "/rodloop/truth" => {
                            if let Some(every) = c.metadata.get("every_ticks") {
                                truth_every = every.parse().map_err(|_| {
                                    format!("/rodloop/truth every_ticks = `{every}` is not a count")
                                })?;
                            }
                            Topic::Truth
                        }
                        "/rodloop/setpoint" => Topic::Setpoint,
                        _ => Topic::Other,
                    };
                    channels.insert(c.id, topic);
                    return Ok(());
                }
                Record::Message { header, data } => (header, data),
                _ => return Ok(()),
            };
            let (topic, list_len) = match channels.get(&header.channel_id) {
                Some(Topic::Measurement) => ("/rodloop/measurement", measurements.len()),
                Some(Topic::Truth) => ("/rodloop/truth", truths.len()),
                Some(Topic::Setpoint) => {
                    setpoints.push(setpoint(&data).map_err(|e| {
                        format!("/rodloop/setpoint message {}: {e}", header.sequence)
                    })?);
                    return Ok(());
                }
                Some(Topic::Other) => return Ok(()),
                None => {
                    return Err(format!(
                        "a message of channel {} before that channel's record",
                        header.channel_id
                    ))
                }
            };
            if header.sequence as usize != list_len {
                return Err(format!(
                    "{topic} message {} where {list_len} was due",
                    header.sequence
                ));
            }
            let keep = |data: std::borrow::Cow<'_, [u8]>| match keep {
                true => data.into_owned(),
                false => Vec::new(),
            };
            if topic == "/rodloop/truth" {
                truths.push(keep(data));
                return Ok(());
            }
            let tick = data
                .get(..8)
                .and_then(|b| <[u8; 8]>::try_from(b).ok())
                .map(u64::from_le_bytes)
                .ok_or_else(|| format!("{topic} message {} is cut short", header.sequence))?;
            measurements.push((tick, keep(data)));
            Ok(())
        })
        .map_err(|e| fail(&e))?;
        let cut_short = match end {
            scan::End::Complete => None,
            scan::End::Cut { at, why } => Some(format!("{why}; read to byte {at}")),
        };
        // a run whose driver had no Truth (services.truth = false) recorded measurements only
        // (its record may still declare the channel); one recorded with output.record_every > 1
        // has the Truth of every so many ticks
        if truths.is_empty() {
            truth_every = 1;
        }
        if truth_every > 1 {
            truths.clear();
        }
        let with_truth = !truths.is_empty();
        let framed = measurements.last().map_or(0, |(k, _)| k + 1);
        if with_truth {
            // the last complete tick: every block of it was written (a record cut short, or
            // ended early and closed by its recorder, may end between a frame and its truth)
            let complete = match cut_short {
                Some(_) => framed.min(truths.len() as u64),
                None => truths.len() as u64,
            };
            measurements.retain(|(k, _)| *k < complete);
            truths.truncate(complete as usize);
        }
        let framed = measurements.last().map_or(0, |(k, _)| k + 1);
        if measurements.is_empty() || (with_truth && framed > truths.len() as u64) {
            return Err(fail(&format!(
                "{} frames to tick {framed} and {} truths{}: not the record of a run (the frames of the sensor, and a truth for every tick or none)",
                measurements.len(),
                truths.len(),
                cut_short
                    .as_ref()
                    .map_or(String::new(), |why| format!(" (cut short: {why})"))
            )));
        }
        // a setpoint for a tick the record does not reach was never applied
        let reached = measurements
            .last()
            .map_or(0, |(k, _)| *k)
            .max(truths.len() as u64);
        setpoints.retain(|s: &Setpoint| s.tick < reached);
        Ok(Recording {
            measurements,
            truths,
            truth_every,
            cut_short,
            setpoints,
        })
    }

    /// The setpoints of the motion the recorded run took, in the order it took them.
    pub fn setpoints(&self) -> &[Setpoint] {
        &self.setpoints
    }

    /// Why the record ends before its run did, if it does (see [`Recording::open`]).
    pub fn cut_short(&self) -> Option<&str> {
        self.cut_short.as_deref()
    }

    /// Whether the record holds the Truth block of every tick of its run (its driver had them,
    /// and the run recorded every block).
    pub fn has_truth(&self) -> bool {
        !self.truths.is_empty()
    }

    /// The ticks between two recorded Truth blocks (`output.record_every` of the recorded run;
    /// 1 when it has none).
    pub fn truth_every(&self) -> u64 {
        self.truth_every
    }

    /// Recorded ticks: those with Truth, or to the last frame.
    pub fn ticks(&self) -> usize {
        match self.truths.len() {
            0 => self.measurements.last().map_or(0, |(k, _)| *k as usize + 1),
            n => n,
        }
    }

    /// The frame that arrived at tick k, checked against the sensor's markers: `false` when
    /// none did.
    pub fn measurement(
        &self,
        k: u64,
        grid: &Layout,
        out: &mut Measurement,
    ) -> Result<bool, ReplayError> {
        match self.measurements.binary_search_by_key(&k, |(t, _)| *t) {
            Ok(at) => {
                out.decode(&self.measurements[at].1)?;
                grid.check(out.header(), "recorded Measurement", k)?;
                Ok(true)
            }
            Err(_) => Ok(false),
        }
    }

    /// Truth_k, checked the same way.
    pub fn truth(&self, k: u64, grid: &Layout, out: &mut Truth) -> Result<(), ReplayError> {
        decode(&self.truths, "recorded Truth", k, grid, out)
    }
}

/// A recorded setpoint: the JSON the recorder writes (`rodloop-recorder`'s `SETPOINT_SCHEMA`);
/// its numbers read back to the bits they were written from.
fn setpoint(data: &[u8]) -> Result<Setpoint, String> {
    let v: serde_json::Value = serde_json::from_slice(data).map_err(|e| e.to_string())?;
    let int = |k: &str| v[k].as_u64().ok_or_else(|| format!("no integer `{k}`"));
    let num = |k: &str| v[k].as_f64().ok_or_else(|| format!("no number `{k}`"));
    Ok(Setpoint {
        tick: int("tick")?,
        stamped: int("stamped")?,
        seq: int("seq")?,
        values: [num("offset")?, num("amplitude")?, num("period")?],
    })
}

fn decode<B: Block>(
    list: &[Vec<u8>],
    what: &'static str,
    k: u64,
    grid: &Layout,
    out: &mut B,
) -> Result<(), ReplayError> {
    let bytes = usize::try_from(k)
        .ok()
        .and_then(|at| list.get(at))
        .ok_or(ReplayError::Ended(k))?;
    out.decode(bytes)?;
    Ok(grid.check(out.header(), what, k)?)
}
