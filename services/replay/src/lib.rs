//! The replay driver's library: reads a run record (`run.mcap`, see `rodloop-recorder`)
//! and yields, tick by tick, the Measurement and Truth blocks the original driver published
//! (Measurements only, from a driver without Truth).
//! It is the template of a hardware driver: it speaks the driver contract but has no rod of its
//! own (docs/driver.md).

mod driver;
pub use driver::ReplayDriver;

use rodloop_shared::blocks::{Block, Layout, Measurement, Truth};
use std::path::Path;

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
}

impl Recording {
    /// Reads the `/rodloop/measurement` and `/rodloop/truth` channels of `path`. A record cut
    /// short (a killed run leaves its last chunk unfinished and no summary) is read up to its
    /// last complete tick: every chunk the run flushed ([`Recording::cut_short`] says so).
    pub fn open(path: &Path) -> Result<Recording, String> {
        let fail = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
        let file = std::fs::File::open(path).map_err(|e| fail(&e))?;
        let (mut measurements, mut truths) = (Vec::new(), Vec::new());
        let mut cut_short = None;
        let mut truth_every = 1;
        for message in mcap::io::MessageReader::new(std::io::BufReader::new(file)) {
            let message = match message {
                Ok(m) => m,
                // the end of what a killed run wrote: keep what came before
                Err(e) if !measurements.is_empty() => {
                    cut_short = Some(e.to_string());
                    break;
                }
                Err(e) => return Err(fail(&e)),
            };
            let topic = message.channel.topic.as_str();
            let list = match topic {
                "/rodloop/measurement" => {
                    if message.sequence as usize != measurements.len() {
                        return Err(fail(&format!(
                            "{topic} message {} where {} was due",
                            message.sequence,
                            measurements.len()
                        )));
                    }
                    let tick = message
                        .data
                        .get(..8)
                        .and_then(|b| <[u8; 8]>::try_from(b).ok())
                        .map(u64::from_le_bytes)
                        .ok_or_else(|| {
                            fail(&format!(
                                "{topic} message {} is cut short",
                                message.sequence
                            ))
                        })?;
                    measurements.push((tick, message.data.into_owned()));
                    continue;
                }
                "/rodloop/truth" => {
                    if let Some(every) = message.channel.metadata.get("every_ticks") {
                        truth_every = every.parse().map_err(|_| {
                            fail(&format!("{topic} every_ticks = `{every}` is not a count"))
                        })?;
                    }
                    &mut truths
                }
                _ => continue,
            };
            if message.sequence as usize != list.len() {
                return Err(fail(&format!(
                    "{topic} message {} where {} was due",
                    message.sequence,
                    list.len()
                )));
            }
            list.push(message.data.into_owned());
        }
        // a run whose driver had no Truth (services.truth = false) recorded measurements only;
        // one recorded with output.record_every > 1 has the Truth of every so many ticks
        if truth_every > 1 {
            truths.clear();
        }
        let with_truth = !truths.is_empty();
        let framed = measurements.last().map_or(0, |(k, _)| k + 1);
        if cut_short.is_some() && with_truth {
            // the last complete tick: every block of it was written
            let complete = framed.min(truths.len() as u64);
            measurements.retain(|(k, _)| *k < complete);
            truths.truncate(complete as usize);
        }
        let framed = measurements.last().map_or(0, |(k, _)| k + 1);
        if measurements.is_empty() || (with_truth && framed > truths.len() as u64) {
            return Err(fail(&format!(
                "{} frames to tick {framed} and {} truths: not the record of a run (the frames of the sensor, and a truth for every tick or none)",
                measurements.len(),
                truths.len()
            )));
        }
        Ok(Recording {
            measurements,
            truths,
            truth_every,
            cut_short,
        })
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
    ) -> Result<bool, String> {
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
    pub fn truth(&self, k: u64, grid: &Layout, out: &mut Truth) -> Result<(), String> {
        decode(&self.truths, "recorded Truth", k, grid, out)
    }
}

fn decode<B: Block>(
    list: &[Vec<u8>],
    what: &str,
    k: u64,
    grid: &Layout,
    out: &mut B,
) -> Result<(), String> {
    let bytes = usize::try_from(k)
        .ok()
        .and_then(|at| list.get(at))
        .ok_or_else(|| format!("the record ends before tick {k}"))?;
    out.decode(bytes)?;
    grid.check(out.header(), what, k)
}
