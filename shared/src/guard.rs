//! The check every role makes of each block it receives before it acts on it
//! (docs/failures.md): a value that is not a finite number, or a node position that
//! moved further since the last good block than the arm can (`safety.max_position_jump` per
//! tick), is *rejected* — counted, reported, and not acted on — and `safety.max_rejections`
//! rejections in a row stop the run. What a role does instead of acting on a rejected block is
//! its own: the estimator coasts on its prediction, the controller holds its last good command,
//! the driver applies the safe command.

use crate::blocks::{Block, CAPACITY};
use crate::config::Config;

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
    pub fn admit<B: Block>(&mut self, block: &B) -> Result<Verdict, String> {
        let tick = block.header().tick;
        let verdict = match self.judge(block) {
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
                return Ok(Verdict::Good);
            }
            Some(why) => format!("{} block of tick {tick} rejected: {why}", self.what),
        };
        self.consecutive += 1;
        self.rejected += 1;
        if self.consecutive >= self.limit {
            return Err(format!(
                "{} {} blocks in a row rejected (safety.max_rejections = {}); the last: {verdict}",
                self.consecutive, self.what, self.limit
            ));
        }
        Ok(Verdict::Rejected(verdict))
    }

    fn judge<B: Block>(&self, block: &B) -> Option<String> {
        if let Err(why) = block.check_finite() {
            return Some(why);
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
            .expect_err("the third in a row stops the run");
        assert!(stop.contains("3 Measurement blocks in a row"), "{stop}");
        assert_eq!(g.rejected(), 5);
    }
}
