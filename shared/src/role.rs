//! A role's life, as every runner of the loop calls it — the role processes, the
//! single-process loop and the experiments alike: `new` (the role's constructor, from the run's
//! configuration) → [`Role::start`] → for each tick of the [`Schedule`](crate::schedule),
//! [`Role::process`] (the block the loop waits for) and [`Role::after`] (the role's work that
//! the loop does not wait for) → [`Role::stop`]. The role is a pure step, blocks in and blocks
//! out; where its blocks come from (shared memory, a function call, a record) is the runner's.

use crate::blocks::{Block, Command};
use crate::config::Role as RoleName;
use crate::schedule::Tick;

/// Why a role could not go on with a tick.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RoleError {
    /// `safety.max_rejections` blocks in a row were rejected (docs/failures.md).
    #[error(
        "{count} {what} blocks in a row rejected (safety.max_rejections = {limit}); the last: {last}"
    )]
    Rejections {
        what: &'static str,
        count: u64,
        limit: u64,
        last: String,
    },
    /// A block that is not of this run: another version, grid or tick.
    #[error(transparent)]
    Block(#[from] crate::blocks::BlockError),
    /// The filter's covariance failed (it diverged, or its thread could not start).
    #[error("{0}")]
    Covariance(String),
    /// A setpoint of the motion that cannot be followed: late, out of order, too many.
    #[error("{0}")]
    Setpoint(String),
}

/// One role of the loop, stepped tick by tick.
pub trait Role {
    /// Its name in the run's errors and summary.
    const NAME: RoleName;
    /// The block it waits for in a tick.
    type Input: Block + std::fmt::Debug;
    /// The block it answers with.
    type Output: Block + std::fmt::Debug;

    /// Which tick's input block tick `t` takes, if it takes one (the estimator: the frame
    /// arriving at t; the controller: the estimate of t).
    fn input_at(&self, t: &Tick) -> Option<u64>;
    /// Whether it answers at tick `t`.
    fn answers(&self, t: &Tick) -> bool;
    /// Whether [`Role::after`] needs the command the arm gets in the step after `t`.
    fn takes_applied(&self) -> bool {
        false
    }

    /// Once, before the first tick.
    fn start(&mut self) -> Result<(), RoleError> {
        Ok(())
    }
    /// Tick `t`'s answer to its input (`None` in a tick without one).
    fn process(
        &mut self,
        t: &Tick,
        input: Option<&Self::Input>,
        out: &mut Self::Output,
    ) -> Result<(), RoleError>;
    /// The work of tick `t` that the loop does not wait for: with `applied`, the command the
    /// arm gets in the step from t to t + 1 (`None`: no input), when
    /// [`Role::takes_applied`]. Not called on the run's last tick.
    fn after(&mut self, t: &Tick, applied: Option<&Command>);
    /// Once, after the last tick (or when the run breaks).
    fn stop(&mut self) {}
}
