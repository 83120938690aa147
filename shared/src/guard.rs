//! The check every role makes of each block it receives before it acts on it
//! (docs/failures.md): a value that is not a finite number, or a node position that
//! moved further since the last good block than the arm can (`safety.max_position_jump` per
//! tick), is *rejected* — counted, reported, and not acted on — and `safety.max_rejections`
//! rejections in a row stop the run. What a role does instead of acting on a rejected block is
//! its own: the estimator coasts on its prediction, the controller holds its last good command,
//! the driver applies the safe command.

use crate::blocks::{Block, Command, CAPACITY};
use crate::config::{Config, SafeCommand};
use crate::role::RoleError;

pub struct Guard {
    what: &'static str,
    /// Largest accepted change of a position per tick, m.
    jump: f64,
    limit: u64,
    consecutive: u64,
    rejected: u64,
    /// The positions (x, y, z columns) and tick of the last good block, when it has any.
    last: Option<(Box<[[f64; CAPACITY]; 3]>, u64)>,
}

/// The verdict on one block.
#[derive(Debug, PartialEq)]
pub enum Verdict {
    Good,
    /// Not to be acted on: why.
    Rejected(String),
}

impl Guard {
    /// The guard of a role's `what` blocks ("Measurement", ...) under the run's safety settings.
    pub fn new(what: &'static str, config: &Config) -> Guard {
        Guard {
            what,
            jump: config.safety.max_position_jump,
            limit: config.safety.max_rejections,
            consecutive: 0,
            rejected: 0,
            last: None,
        }
    }

    /// Rejected blocks so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Judges `block`; `Err` once `safety.max_rejections` blocks in a row were rejected (the
    /// run must stop), naming the last reason.
    pub fn admit<B: Block>(&mut self, block: &B) -> Result<Verdict, RoleError> {
        let tick = block.header().tick;
        match self.judge(block) {
            None => {
                self.consecutive = 0;
                if let Some(p) = block.positions_columns() {
                    let (last, at) = self
                        .last
                        .get_or_insert_with(|| (Box::new([[0.0; CAPACITY]; 3]), tick));
                    // the grid's entries only: the rest of a column is never read
                    let n = (block.header().nodes as usize).min(CAPACITY);
                    for (l, c) in last.iter_mut().zip(p) {
                        l[..n].copy_from_slice(&c[..n]);
                    }
                    *at = tick;
                }
                Ok(Verdict::Good)
            }
            Some(why) => self.reject(tick, why),
        }
    }

    /// Counts a rejection of the block of `tick` for `why`; `Err` once
    /// `safety.max_rejections` blocks in a row were rejected.
    pub fn reject(&mut self, tick: u64, why: String) -> Result<Verdict, RoleError> {
        let verdict = format!("{} block of tick {tick} rejected: {why}", self.what);
        self.consecutive += 1;
        self.rejected += 1;
        if self.consecutive >= self.limit {
            return Err(RoleError::Rejections {
                what: self.what,
                count: self.consecutive,
                limit: self.limit,
                last: verdict,
            });
        }
        Ok(Verdict::Rejected(verdict))
    }

    fn judge<B: Block>(&self, block: &B) -> Option<String> {
        if let Err(why) = block.check_finite() {
            return Some(why.to_string());
        }
        let (p, (last, at)) = (block.positions_columns()?, self.last.as_ref()?);
        // a rod's node moves at most `jump` per tick: over the ticks since the last good
        // block, that many times as far
        let ticks = block.header().tick.saturating_sub(*at).max(1) as f64;
        let bound = self.jump * ticks;
        let n = (block.header().nodes as usize).min(CAPACITY);
        for i in 0..n {
            let d2: f64 = (0..3).map(|c| (p[c][i] - last[c][i]).powi(2)).sum();
            if d2 > bound * bound {
                return Some(format!(
                    "node {i} moved {:.3} m in {ticks} tick(s), more than safety.max_position_jump = {} m per tick",
                    d2.sqrt(),
                    self.jump
                ));
            }
        }
        None
    }
}

/// The judgement of every command, made alike by the driver (which applies it) and the
/// estimator (which predicts with it): a command that is not finite, or that asks for a force
/// or moment density beyond the actuators' limits (`safety.max_force`, `safety.max_moment`, the
/// Euclidean norm at any node of the grid), is rejected, and the arm gets the run's safe
/// command instead (`safety.safe_command`: zero input, or the last good command held with its
/// rates zeroed, so that it does not ramp on).
pub struct CommandGuard {
    guard: Guard,
    max_force: f64,
    max_moment: f64,
    safe_command: SafeCommand,
    last_good: Box<Command>,
    has_good: bool,
    safe: Box<Command>,
}

/// What the arm gets for a command.
pub enum Applied<'a> {
    /// The command itself.
    Command,
    /// The safe command (`Some`: the last good one held; `None`: zero input), and why the
    /// command was rejected.
    Safe(Option<&'a Command>, String),
}

impl CommandGuard {
    pub fn new(config: &Config) -> CommandGuard {
        CommandGuard {
            guard: Guard::new("Command", config),
            max_force: config.safety.max_force,
            max_moment: config.safety.max_moment,
            safe_command: config.safety.safe_command,
            last_good: crate::blocks::boxed::<Command>(),
            has_good: false,
            safe: crate::blocks::boxed::<Command>(),
        }
    }

    /// Commands rejected so far.
    pub fn rejected(&self) -> u64 {
        self.guard.rejected()
    }

    /// Judges `c`: what the arm gets for it; `Err` once `safety.max_rejections` commands in a
    /// row were rejected (the run must stop), naming the last reason.
    pub fn admit(&mut self, c: &Command) -> Result<Applied<'_>, RoleError> {
        let verdict = match self.beyond_limits(c) {
            Some(why) => self.guard.reject(c.header.tick, why)?,
            None => self.guard.admit(c)?,
        };
        match verdict {
            Verdict::Good => {
                // kept only for a safe command that holds it: a block copy a tick otherwise
                if self.safe_command == SafeCommand::Hold {
                    *self.last_good = *c;
                    self.has_good = true;
                }
                Ok(Applied::Command)
            }
            Verdict::Rejected(why) => Ok(Applied::Safe(self.safe(), why)),
        }
    }

    /// The run's safe command: the last good command held (its rates zeroed), or none.
    pub fn safe(&mut self) -> Option<&Command> {
        match (self.safe_command, self.has_good) {
            (SafeCommand::Hold, true) => {
                *self.safe = *self.last_good;
                self.safe.zero_rates();
                Some(&*self.safe)
            }
            _ => None,
        }
    }

    /// The first node whose force or moment density is beyond the limits, if one is.
    fn beyond_limits(&self, c: &Command) -> Option<String> {
        let n = (c.header.nodes as usize).min(CAPACITY);
        // squared norms against squared limits: no root per node and tick
        let (force2, moment2) = (self.max_force.powi(2), self.max_moment.powi(2));
        for i in 0..n {
            let norm2 = |x: &[crate::blocks::Column; 3]| {
                x[0][i] * x[0][i] + x[1][i] * x[1][i] + x[2][i] * x[2][i]
            };
            let (f2, l2) = (norm2(&c.f), norm2(&c.l));
            // a NaN is not beyond a limit: the finiteness check names it
            if f2 > force2 {
                return Some(format!(
                    "its force density at node {i} is {:.4e} N/m, beyond safety.max_force = {} N/m",
                    f2.sqrt(),
                    self.max_force
                ));
            }
            if l2 > moment2 {
                return Some(format!(
                    "its moment density at node {i} is {:.4e} N·m/m, beyond safety.max_moment = {} N·m/m",
                    l2.sqrt(),
                    self.max_moment
                ));
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::{boxed, Header, Measurement};

    fn measurement(tick: u64, x: f64) -> Box<Measurement> {
        let mut m = boxed::<Measurement>();
        m.header = Header::new(tick, 2e-4, 5);
        for i in 0..5 {
            m.y[0][i] = x + i as f64 * 0.1;
        }
        m
    }

    #[test]
    fn nan_inf_and_a_jump_are_rejected_and_a_run_of_them_stops() {
        let mut config = Config::default();
        config.safety.max_rejections = 3;
        config.safety.max_position_jump = 0.5;
        let mut g = Guard::new("Measurement", &config);
        assert_eq!(g.admit(&*measurement(0, 0.0)), Ok(Verdict::Good));
        // within the bound
        assert_eq!(g.admit(&*measurement(1, 0.4)), Ok(Verdict::Good));
        let mut nan = measurement(2, 0.4);
        nan.y[2][3] = f64::NAN;
        match g.admit(&*nan) {
            Ok(Verdict::Rejected(why)) => assert!(why.contains("y[2] of node 3 is NaN"), "{why}"),
            other => panic!("{other:?}"),
        }
        // 1.5 m from the last good block in 2 ticks: beyond 2 × 0.5 m
        match g.admit(&*measurement(3, 1.9)) {
            Ok(Verdict::Rejected(why)) => assert!(why.contains("moved 1.500 m"), "{why}"),
            other => panic!("{other:?}"),
        }
        // a good block resets the run of rejections; an Inf after it is the first again
        assert_eq!(g.admit(&*measurement(4, 0.5)), Ok(Verdict::Good));
        let mut inf = measurement(5, 0.5);
        inf.y[0][0] = f64::INFINITY;
        assert!(matches!(g.admit(&*inf), Ok(Verdict::Rejected(_))));
        assert!(matches!(g.admit(&*inf), Ok(Verdict::Rejected(_))));
        let stop = g
            .admit(&*inf)
            .expect_err("the third in a row stops the run")
            .to_string();
        assert!(stop.contains("3 Measurement blocks in a row"), "{stop}");
        assert_eq!(g.rejected(), 5);
    }
}
