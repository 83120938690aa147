//! A fault-injecting driver for tests and drills (`rodloop role poison`, started as
//! `services.driver` through a wrapper script): the simulator, whose measurements are poisoned
//! at the ticks `RODLOOP_POISON` names — `nan@120,inf@121,jump@300,tick@350,nan@400+` (a value
//! that is not a number, an infinite one, a node 50 m away, a block stamped with the next tick —
//! a protocol error, not a bad value — and `+`: that tick and every one after it).
//! The rest of the driver contract is the plant's, so the estimator and controller meet exactly
//! what a broken sensor would give them.
use crate::driving::drive;
use crate::process::{exit_with, Ended, ProcessArgs};
use rodloop_plant::driver::SimDriver;
use rodloop_shared::blocks::{Command, Measurement, Truth};
use rodloop_shared::driver::{Driver, DriverError};

#[derive(Clone, Copy, Debug)]
enum Poison {
    Nan,
    Inf,
    Jump,
    Tick,
}

/// One rule of `RODLOOP_POISON`: a kind, a tick, and whether every later tick is poisoned too.
#[derive(Debug)]
struct Rule {
    kind: Poison,
    tick: u64,
    onwards: bool,
}

fn parse(spec: &str) -> Result<Vec<Rule>, String> {
    spec.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|item| {
            let item = item.trim();
            let bad = || {
                format!("RODLOOP_POISON item `{item}`; accepted: KIND@TICK or KIND@TICK+ with KIND nan, inf, jump or tick")
            };
            let (kind, at) = item.split_once('@').ok_or_else(bad)?;
            let kind = match kind {
                "nan" => Poison::Nan,
                "inf" => Poison::Inf,
                "jump" => Poison::Jump,
                "tick" => Poison::Tick,
                _ => return Err(bad()),
            };
            let (at, onwards) = match at.strip_suffix('+') {
                Some(a) => (a, true),
                None => (at, false),
            };
            let tick = at.parse().map_err(|_| bad())?;
            Ok(Rule {
                kind,
                tick,
                onwards,
            })
        })
        .collect()
}

struct Poisoned {
    sim: SimDriver,
    rules: Vec<Rule>,
}

impl Driver for Poisoned {
    fn measure(&mut self, k: u64, out: &mut Measurement) -> Result<bool, DriverError> {
        if !self.sim.measure(k, out)? {
            return Ok(false);
        }
        let hit = self
            .rules
            .iter()
            .find(|r| r.tick == k || (r.onwards && k > r.tick));
        match hit.map(|r| r.kind) {
            Some(Poison::Nan) => out.y[1][1] = f64::NAN,
            Some(Poison::Inf) => out.y[0][2] = f64::INFINITY,
            Some(Poison::Jump) => out.y[2][3] += 50.0,
            Some(Poison::Tick) => out.header.tick += 1,
            None => {}
        }
        Ok(true)
    }
    fn truth(&mut self, k: u64, out: &mut Truth) -> Result<(), DriverError> {
        self.sim.truth(k, out)
    }
    fn apply(&mut self, command: Option<&Command>) -> Result<(), DriverError> {
        self.sim.apply(command)
    }
}

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with(
        "poison",
        args.load().map_err(Ended::from).and_then(|config| {
            let rules = parse(&std::env::var("RODLOOP_POISON").unwrap_or_default())?;
            let sim = SimDriver::new(&config).map_err(|e| e.to_string())?;
            drive(args, &config, "plant", &mut Poisoned { sim, rules })
        }),
    );
}
