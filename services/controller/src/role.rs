//! The controller role over blocks: the state it is driven by (Estimate_k, or Truth_k when the
//! run has no estimator) in, Command_k out. The single-process run and the controller process
//! both call exactly this.

use crate::tracking::{Controller, Gains};
use crate::trajectory::{ArcTrajectory, Profile, Shape};
use rodloop_shared::blocks::{Block, Command, Estimate, Layout, Truth};
use rodloop_shared::config::{Config, ConfigError};
use rodloop_shared::cosserat::{AppliedLoads, Grid, RodState, V3};
use rodloop_shared::guard::{Guard, Verdict};

/// The trajectory the configuration asks for.
pub fn trajectory(config: &Config) -> ArcTrajectory {
    let c = &config.control;
    ArcTrajectory {
        shape: if c.trajectory == "setpoint" {
            Shape::Setpoint
        } else {
            Shape::Swing
        },
        profile: if c.profile == "uniform" {
            Profile::Uniform
        } else {
            Profile::Tapered
        },
        length: config.rod.length,
        amplitude: c.amplitude,
        phase: c.phase,
        period: c.period,
        offset: c.offset,
    }
}

/// The configured tracking controller (uniform gains along s).
pub fn controller(config: &Config) -> Result<Controller, ConfigError> {
    let c = &config.control;
    Controller::new(
        config,
        trajectory(config),
        Gains::uniform(config.rod.nodes, c.k_p, c.k_v, c.k_r, c.k_w),
    )
}

pub struct ControllerRole {
    ctl: Controller,
    guard: Guard,
    x: RodState,
    u: AppliedLoads,
    dt: f64,
    layout: Layout,
}

impl ControllerRole {
    pub fn new(config: &Config) -> Result<ControllerRole, ConfigError> {
        let grid = Grid::new(config.rod.length, config.rod.nodes);
        Ok(ControllerRole {
            ctl: controller(config)?,
            guard: Guard::new(
                if config.estimator.enabled {
                    "Estimate"
                } else {
                    "Truth"
                },
                config,
            ),
            x: RodState::straight(&grid, &V3::zeros(), &nalgebra::Matrix3::identity()),
            u: AppliedLoads::zeros(config.rod.nodes),
            dt: config.sim.dt,
            layout: Layout::new(config.rod.nodes),
        })
    }

    /// Blocks rejected so far ([`Guard`]).
    pub fn rejected(&self) -> u64 {
        self.guard.rejected()
    }

    /// u_k = law(x̂_k, ref(t_k)), eqs. (11), (16), (17). A rejected estimate ([`Guard`]) is
    /// not acted on: the last good command is held ([`ControllerRole::hold`]). `Err` once
    /// `safety.max_rejections` estimates in a row were rejected.
    pub fn command(&mut self, estimate: &Estimate, out: &mut Command) -> Result<Verdict, String> {
        self.guarded(estimate, Estimate::state, out)
    }

    /// u_k = law(x_k, ref(t_k)) on the true state (a run without estimator), guarded the same.
    pub fn command_from_truth(
        &mut self,
        truth: &Truth,
        out: &mut Command,
    ) -> Result<Verdict, String> {
        self.guarded(truth, Truth::state, out)
    }

    /// The law on the state `block` carries (read by `state`), or the held command when the
    /// guard rejects the block.
    fn guarded<B: Block>(
        &mut self,
        block: &B,
        state: fn(&B, &mut RodState),
        out: &mut Command,
    ) -> Result<Verdict, String> {
        let verdict = self.guard.admit(block)?;
        let tick = block.header().tick;
        match verdict {
            Verdict::Good => {
                state(block, &mut self.x);
                self.finish(tick, out);
            }
            Verdict::Rejected(_) => self.hold(tick, out),
        }
        Ok(verdict)
    }

    /// Command_k as the last good command held: its loads, without their ramp over the tick
    /// (zero before there was a good one).
    pub fn hold(&mut self, tick: u64, out: &mut Command) {
        let header = self.layout.header(tick, self.dt);
        out.fill(header, &self.u);
        out.zero_rates();
    }

    fn finish(&mut self, tick: u64, out: &mut Command) {
        let header = self.layout.header(tick, self.dt);
        self.ctl.step(&self.x, header.time, &mut self.u);
        out.fill(header, &self.u);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rodloop_shared::blocks::{boxed, Estimate};
    use rodloop_shared::config::Config;

    /// A rejected estimate is not acted on: the command of that tick is the last good one,
    /// its loads kept and its ramp dropped; a good estimate after it is acted on again.
    #[test]
    fn a_rejected_estimate_holds_the_last_good_command() {
        let config = Config::default();
        let mut role = ControllerRole::new(&config).expect("valid");
        let grid = Grid::new(config.rod.length, config.rod.nodes);
        // an arm off its trajectory, so that the law commands loads and ramps
        let x = RodState::straight(
            &grid,
            &V3::new(0.0, 0.01, 0.0),
            &nalgebra::Matrix3::identity(),
        );
        let layout = Layout::new(config.rod.nodes);
        let mut e = boxed::<Estimate>();
        let q = vec![V3::new(0.0, 0.0, 1.0); config.rod.nodes - 1];
        let u = vec![V3::zeros(); config.rod.nodes - 1];
        e.fill(layout.header(7, config.sim.dt), &x, &q, &u);
        let (mut good, mut held) = (boxed::<Command>(), boxed::<Command>());
        assert_eq!(role.command(&e, &mut good), Ok(Verdict::Good));
        assert!(good
            .f_rate
            .iter()
            .chain(good.l_rate.iter())
            .flatten()
            .any(|r| *r != 0.0));
        let mut bad = e.clone();
        bad.header = layout.header(8, config.sim.dt);
        bad.v[1][4] = f64::NAN;
        assert!(matches!(
            role.command(&bad, &mut held),
            Ok(Verdict::Rejected(_))
        ));
        assert_eq!(held.header.tick, 8);
        assert_eq!(held.f, good.f);
        assert_eq!(held.l, good.l);
        assert!(held
            .f_rate
            .iter()
            .chain(held.l_rate.iter())
            .flatten()
            .all(|r| *r == 0.0));
        assert_eq!(role.rejected(), 1);
        held.check_finite().expect("the held command is finite");
    }
}
