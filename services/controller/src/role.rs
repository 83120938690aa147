//! The controller role over blocks: the state it is driven by (Estimate_k, or Truth_k when the
//! run has no estimator: [`FromTruth`]) in, Command_k out, then the preparation of the next
//! command. The single-process run, the controller process and the experiments all step it
//! through its [`Role`] lifecycle.

use crate::tracking::{Controller, Gains};
use crate::trajectory::{ArcTrajectory, Profile, Retargets, Shape};
use rodloop_shared::blocks::{Command, Estimate, Layout, Truth};
use rodloop_shared::config::Role as RoleName;
use rodloop_shared::config::{Config, ConfigError, CurvatureProfile, TrajectoryShape};
use rodloop_shared::cosserat::{AppliedLoads, Grid, RodState, V3};
use rodloop_shared::grids::Interpolation;
use rodloop_shared::guard::{Guard, Verdict};
use rodloop_shared::role::{Role, RoleError};
use rodloop_shared::schedule::Tick;
use rodloop_shared::setpoint::Setpoint;

/// The trajectory the configuration asks for.
pub fn trajectory(config: &Config) -> ArcTrajectory {
    let c = &config.control;
    ArcTrajectory {
        shape: match c.trajectory {
            TrajectoryShape::Swing => Shape::Swing,
            TrajectoryShape::Setpoint => Shape::Setpoint,
        },
        profile: match c.profile {
            CurvatureProfile::Tapered => Profile::Tapered,
            CurvatureProfile::Uniform => Profile::Uniform,
        },
        length: config.rod.length,
        amplitude: c.amplitude,
        phase: c.phase,
        period: c.period,
        offset: c.offset,
        switch: None,
    }
}

/// The configured tracking controller (uniform gains along s) on the estimator's grid and
/// model of the arm (`config.model_config()`): the plant's grid is the plant's own.
pub fn controller(config: &Config) -> Result<Controller, ConfigError> {
    let model = config.model_config();
    let c = &config.control;
    Controller::new(
        &model,
        trajectory(&model),
        Gains::uniform(model.rod.nodes, c.k_p, c.k_v, c.k_r, c.k_w),
    )
}

pub struct ControllerRole {
    ctl: Controller,
    guard: Guard,
    x: RodState,
    /// Truth (a run without estimator) is on the plant's grid: read there, then taken to the
    /// controller's nodes.
    truth: RodState,
    from_truth: Interpolation,
    u: AppliedLoads,
    dt: f64,
    /// `link.delay_ticks`·dt: how long after its tick a command is applied.
    delay: f64,
    /// With a delay, what carries the estimate over it.
    predictor: Option<Predictor>,
    layout: Layout,
    /// The setpoints of the motion not yet in it ([`ControllerRole::setpoint`]), and one that
    /// came too late to follow: the next tick's error.
    retargets: Retargets,
    late: Option<RoleError>,
}

/// The arm over a command delay of d ticks, predicted as a Smith predictor does: the commands
/// the arm gets in ticks k … k + d − 1 are this controller's own of ticks k − d … k − 1 (none
/// before tick d), so the model (the simulator on the estimator's grid and material) stepped
/// from the estimate of tick k under them gives the arm at tick k + d, where the command of
/// tick k lands.
struct Predictor {
    model: rodloop_shared::dynamics::Simulator,
    /// The last d commands' loads, by tick modulo d.
    sent: Vec<AppliedLoads>,
    none: AppliedLoads,
    material: [f64; 2],
}

impl Predictor {
    fn new(config: &Config) -> Result<Option<Predictor>, ConfigError> {
        let d = config.link.delay_ticks as usize;
        if d == 0 {
            return Ok(None);
        }
        let model = config.model_config();
        let nodes = model.rod.nodes;
        Ok(Some(Predictor {
            model: rodloop_shared::dynamics::Simulator::new(&model)?,
            sent: (0..d).map(|_| AppliedLoads::zeros(nodes)).collect(),
            none: AppliedLoads::zeros(nodes),
            material: [1.0, 1.0],
        }))
    }

    /// `x` (the arm at tick `tick`) carried to tick `tick + d`.
    fn carry(&mut self, tick: u64, x: &mut RodState) {
        let d = self.sent.len() as u64;
        for j in 0..d {
            // the arm at tick + j gets the command of tick + j − d
            let applied = match (tick + j).checked_sub(d) {
                Some(i) => &self.sent[(i % d) as usize],
                None => &self.none,
            };
            match j {
                0 => self
                    .model
                    .load_scaled(x, applied, self.material[0], self.material[1]),
                _ => self.model.set_applied(applied),
            }
            self.model.step();
        }
        x.load_from(self.model.state());
    }

    /// The loads of the command of `tick`, kept until it is applied (`rates` false: held, its
    /// rates zeroed, as `ControllerRole::hold` sends it).
    fn sent(&mut self, tick: u64, u: &AppliedLoads, rates: bool) {
        let d = self.sent.len() as u64;
        let slot = &mut self.sent[(tick % d) as usize];
        // copied into the slot's own columns: no allocation a tick
        for c in 0..3 {
            slot.force[c].copy_from_slice(&u.force[c]);
            slot.moment[c].copy_from_slice(&u.moment[c]);
            match rates {
                true => {
                    slot.force_rate[c].copy_from_slice(&u.force_rate[c]);
                    slot.moment_rate[c].copy_from_slice(&u.moment_rate[c]);
                }
                false => {
                    slot.force_rate[c].fill(0.0);
                    slot.moment_rate[c].fill(0.0);
                }
            }
        }
    }
}

impl ControllerRole {
    pub fn new(config: &Config) -> Result<ControllerRole, ConfigError> {
        let model = config.model_rod();
        let grid = Grid::new(model.length, model.nodes);
        let plant = Grid::new(config.rod.length, config.rod.nodes);
        let straight =
            |g: &Grid| RodState::straight(g, &V3::zeros(), &nalgebra::Matrix3::identity());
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
            x: straight(&grid),
            truth: straight(&plant),
            from_truth: Interpolation::nodes_of(&plant, &grid),
            u: AppliedLoads::zeros(model.nodes),
            dt: config.sim.dt,
            delay: config.link.delay_ticks as f64 * config.sim.dt,
            predictor: Predictor::new(config)?,
            layout: Layout::model(config),
            retargets: Retargets::default(),
            late: None,
        })
    }

    /// Blocks rejected so far ([`Guard`]).
    pub fn rejected(&self) -> u64 {
        self.guard.rejected()
    }

    /// A setpoint of the motion: from its tick on, the desired curvature's offset, amplitude
    /// and period are its values ([`ArcTrajectory::retarget`]). It waits until the motion
    /// before it has come; one that comes after its tick's command was prepared is an error.
    pub fn setpoint(&mut self, s: &Setpoint) -> Result<(), RoleError> {
        let at = crate::trajectory::switch_time(s.tick, self.dt);
        self.retargets.push(at, s.values).map_err(|e| {
            RoleError::Setpoint(format!("setpoint {} for tick {}: {e}", s.seq, s.tick))
        })
    }

    /// u_k = law(x̂_k, ref(t_k)), eqs. (11), (16), (17). A rejected estimate ([`Guard`]) is
    /// not acted on: the last good command is held ([`ControllerRole::hold`]). `Err` once
    /// `safety.max_rejections` estimates in a row were rejected.
    pub fn command(
        &mut self,
        estimate: &Estimate,
        out: &mut Command,
    ) -> Result<Verdict, RoleError> {
        let verdict = self.guard.admit(estimate)?;
        let tick = estimate.header.tick;
        match verdict {
            Verdict::Good => {
                estimate.state(&mut self.x);
                self.ctl.set_material(estimate.material());
                if let Some(p) = self.predictor.as_mut() {
                    p.material = estimate.material();
                }
                self.finish(tick, out);
            }
            Verdict::Rejected(_) => self.hold(tick, out),
        }
        Ok(verdict)
    }

    /// u_k = law(x_k, ref(t_k)) on the true state (a run without estimator), guarded the same.
    pub fn command_from_truth(
        &mut self,
        truth: &Truth,
        out: &mut Command,
    ) -> Result<Verdict, RoleError> {
        let verdict = self.guard.admit(truth)?;
        let tick = truth.header.tick;
        match verdict {
            Verdict::Good => {
                truth.state(&mut self.truth);
                self.from_truth.state(&self.truth, &mut self.x);
                self.finish(tick, out);
            }
            Verdict::Rejected(_) => self.hold(tick, out),
        }
        Ok(verdict)
    }

    /// The work of the command of tick `tick` that does not wait for its estimate
    /// ([`Controller::prepare`]): called once Command_{tick−1} is sent.
    pub fn prepare(&mut self, tick: u64) {
        let header = self.layout.header(tick, self.dt);
        self.ctl.prepare(header.time + self.delay);
    }

    /// Command_k as the last good command held: its loads, without their ramp over the tick
    /// (zero before there was a good one).
    pub fn hold(&mut self, tick: u64, out: &mut Command) {
        let header = self.layout.header(tick, self.dt);
        out.fill(header, &self.u);
        out.zero_rates();
        if let Some(p) = self.predictor.as_mut() {
            p.sent(tick, &self.u, false);
        }
    }

    /// The command of `tick`, for the tick it is applied at (`link.delay_ticks` later): the law
    /// at that time, on the arm predicted to it ([`Predictor`]).
    fn finish(&mut self, tick: u64, out: &mut Command) {
        let header = self.layout.header(tick, self.dt);
        if let Some(p) = self.predictor.as_mut() {
            p.carry(tick, &mut self.x);
        }
        self.ctl
            .step(&self.x, header.time + self.delay, &mut self.u);
        out.fill(header, &self.u);
        if let Some(p) = self.predictor.as_mut() {
            p.sent(tick, &self.u, true);
        }
    }
}

/// The controller of a run without estimator: driven by the true state.
pub struct FromTruth(pub ControllerRole);

impl ControllerRole {
    /// A role's answer at tick `t`: the setpoint that came too late first (the run stops), then
    /// Command_k from the state block `x` by `command`, or the last good command held in a tick
    /// without one.
    fn answer<B>(
        &mut self,
        t: &Tick,
        x: Option<&B>,
        out: &mut Command,
        command: fn(&mut ControllerRole, &B, &mut Command) -> Result<Verdict, RoleError>,
    ) -> Result<(), RoleError> {
        if let Some(e) = self.late.take() {
            return Err(e);
        }
        match x {
            Some(x) => command(self, x, out).map(|_| ()),
            None => {
                self.hold(t.k, out);
                Ok(())
            }
        }
    }
}

impl Role for ControllerRole {
    const NAME: RoleName = RoleName::Controller;
    type Input = Estimate;
    type Output = Command;

    /// The estimate of each tick that has a command.
    fn input_at(&self, t: &Tick) -> Option<u64> {
        t.commands.then_some(t.k)
    }

    fn answers(&self, t: &Tick) -> bool {
        t.commands
    }

    /// Command_k from Estimate_k; a tick without its estimate holds the last good command.
    fn process(
        &mut self,
        t: &Tick,
        estimate: Option<&Estimate>,
        out: &mut Command,
    ) -> Result<(), RoleError> {
        self.answer(t, estimate, out, ControllerRole::command)
    }

    /// The next command's work that needs no estimate ([`ControllerRole::prepare`]), on the
    /// motion with the setpoints whose time has come.
    fn after(&mut self, t: &Tick, _: Option<&Command>) {
        let now = self.layout.header(t.k + 1, self.dt).time + self.delay;
        if let Err(e) = self.ctl.advance_motion(&mut self.retargets, now) {
            self.late.get_or_insert(RoleError::Setpoint(e.to_string()));
        }
        self.prepare(t.k + 1);
    }
}

impl Role for FromTruth {
    const NAME: RoleName = RoleName::Controller;
    type Input = Truth;
    type Output = Command;

    fn input_at(&self, t: &Tick) -> Option<u64> {
        self.0.input_at(t)
    }

    fn answers(&self, t: &Tick) -> bool {
        self.0.answers(t)
    }

    fn process(
        &mut self,
        t: &Tick,
        truth: Option<&Truth>,
        out: &mut Command,
    ) -> Result<(), RoleError> {
        self.0
            .answer(t, truth, out, ControllerRole::command_from_truth)
    }

    fn after(&mut self, t: &Tick, applied: Option<&Command>) {
        self.0.after(t, applied);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rodloop_shared::blocks::{boxed, Block, Estimate};
    use rodloop_shared::config::{Config, ControlLaw};
    use rodloop_shared::schedule::Schedule;

    /// The estimate of tick `tick`: a straight arm moved by `offset` (off its trajectory, so
    /// that the law commands loads and ramps), with strains `q` and curvatures `u` everywhere.
    fn estimate_off_trajectory(
        config: &Config,
        tick: u64,
        offset: V3,
        q: V3,
        u: V3,
    ) -> Box<Estimate> {
        let grid = Grid::new(config.rod.length, config.rod.nodes);
        let x = RodState::straight(&grid, &offset, &nalgebra::Matrix3::identity());
        let layout = Layout::model(config);
        let mut e = boxed::<Estimate>();
        let (q, u) = (vec![q; config.rod.nodes - 1], vec![u; config.rod.nodes - 1]);
        e.fill(layout.header(tick, config.sim.dt), &x, &q, &u, [1.0, 1.0]);
        e
    }

    /// A setpoint for tick X: the commands before X − 1 are those of the configured motion, bit
    /// for bit (X − 1's ramps to the motion at X·dt); from X on those of a controller
    /// configured with the setpoint's offset,
    /// amplitude and period and the phase that continues the swing at the switch (a quarter
    /// tick before X·dt), written here from the swing's definition (2π t/T + φ continuous
    /// there).
    #[test]
    fn a_setpoint_changes_the_commands_from_its_tick() {
        let config = Config::default();
        let dt = config.sim.dt;
        let x = 600u64;
        let v = [0.4, 1.2, 0.9];
        let tau = 2.0 * std::f64::consts::PI;
        let c = &config.control;
        let at = crate::trajectory::switch_time(x, dt);
        let theta = tau / c.period * at + c.phase;
        let mut then = config.clone();
        then.control.offset = v[0];
        then.control.amplitude = v[1];
        then.control.period = v[2];
        then.control.phase = (theta - tau / v[2] * at).rem_euclid(tau);
        let mut role = ControllerRole::new(&config).expect("valid");
        let mut before = ControllerRole::new(&config).expect("valid");
        let mut after = ControllerRole::new(&then).expect("valid");
        role.setpoint(&Setpoint {
            tick: x,
            stamped: x - 512,
            seq: 0,
            values: v,
        })
        .expect("room");
        let (mut a, mut b) = (boxed::<Command>(), boxed::<Command>());
        for k in x - 3..x + 3 {
            let e = estimate_off_trajectory(
                &config,
                k,
                V3::new(0.0, 0.01, 0.0),
                V3::new(0.0, 0.0, 1.0),
                V3::zeros(),
            );
            let t = Schedule::new(&config).tick(k);
            role.process(&t, Some(&e), &mut a).expect("commands");
            let reference = match k < x {
                true => &mut before,
                false => &mut after,
            };
            reference.process(&t, Some(&e), &mut b).expect("commands");
            if k + 1 < x {
                assert_eq!(a.f, b.f, "tick {k}");
                assert_eq!(a.l_rate, b.l_rate, "tick {k}");
            } else if k + 1 == x {
                // the command over the tick that ends at X·dt ramps to the new motion's loads
                // there (its first-order hold samples t + dt): not the old motion's
                assert_ne!(a.f_rate, b.f_rate, "tick {k}");
            } else {
                let scale =
                    b.f.iter()
                        .flat_map(|c| c.iter())
                        .fold(0.0f64, |m, x| m.max(x.abs()));
                for (ca, cb) in a.columns().zip(b.columns()) {
                    for (p, q) in ca.iter().zip(cb.iter()) {
                        assert!(
                            (p - q).abs() <= 1e-9 * scale.max(1.0),
                            "tick {k}: {p} vs {q}"
                        );
                    }
                }
                // and not the configured motion's
                before.process(&t, Some(&e), &mut b).expect("commands");
                assert_ne!(a.f, b.f, "tick {k}");
            }
            for r in [&mut role, &mut before, &mut after] {
                r.after(&t, None);
            }
        }
        // one that comes after its tick's command was prepared stops the run
        let mut late = ControllerRole::new(&config).expect("valid");
        let t = Schedule::new(&config).tick(x);
        late.after(&t, None);
        late.setpoint(&Setpoint {
            tick: x,
            stamped: 0,
            seq: 1,
            values: v,
        })
        .expect("room");
        late.after(&Schedule::new(&config).tick(x + 1), None);
        let e = estimate_off_trajectory(&config, x + 2, V3::zeros(), V3::z(), V3::zeros());
        let err = late
            .process(&Schedule::new(&config).tick(x + 2), Some(&e), &mut a)
            .expect_err("late");
        assert!(
            err.to_string().contains("came when the motion was wanted"),
            "{err}"
        );
    }

    /// A rejected estimate is not acted on: the command of that tick is the last good one,
    /// its loads kept and its ramp dropped; a good estimate after it is acted on again.
    #[test]
    fn a_rejected_estimate_holds_the_last_good_command() {
        let config = Config::default();
        let mut role = ControllerRole::new(&config).expect("valid");
        let layout = Layout::model(&config);
        let e = estimate_off_trajectory(
            &config,
            7,
            V3::new(0.0, 0.01, 0.0),
            V3::new(0.0, 0.0, 1.0),
            V3::zeros(),
        );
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

    /// The command of a tick is the same bit for bit whether its estimate-free part was
    /// prepared beforehand (as the controller process does once it sent the previous command),
    /// prepared for another tick, or not prepared: for both laws, on an arm off its trajectory.
    #[test]
    fn a_prepared_command_is_the_unprepared_one() {
        for law in [ControlLaw::Reference, ControlLaw::Paper] {
            let mut config = Config::default();
            config.control.law = law;
            let tick = 1234;
            let e = estimate_off_trajectory(
                &config,
                tick,
                V3::new(0.003, 0.01, 0.0),
                V3::new(0.0, 0.01, 1.0),
                V3::new(0.2, 0.0, 0.0),
            );
            let command = |prepare: Option<u64>| {
                let mut role = ControllerRole::new(&config).expect("valid");
                if let Some(k) = prepare {
                    role.prepare(k);
                }
                let mut c = boxed::<Command>();
                assert_eq!(role.command(&e, &mut c), Ok(Verdict::Good));
                c
            };
            let unprepared = command(None);
            assert!(unprepared.f.iter().flatten().any(|f| *f != 0.0), "{law:?}");
            for prepared in [tick, tick + 1, tick - 1] {
                let c = command(Some(prepared));
                assert_eq!(c.f, unprepared.f, "{law:?}, prepared for {prepared}");
                assert_eq!(c.l, unprepared.l, "{law:?}, prepared for {prepared}");
                assert_eq!(
                    c.f_rate, unprepared.f_rate,
                    "{law:?}, prepared for {prepared}"
                );
                assert_eq!(
                    c.l_rate, unprepared.l_rate,
                    "{law:?}, prepared for {prepared}"
                );
            }
        }
    }

    /// With `link.delay_ticks = d` the command of tick k is the law at tick k + d on the arm the
    /// simulator reaches from the estimate of tick k under the commands the arm gets meanwhile:
    /// none before tick d, then this controller's own of ticks k − d … k − 1. Checked with the
    /// simulator stepped here and an undelayed controller given that arm at tick k + d.
    #[test]
    fn a_delayed_command_is_the_law_on_the_arm_carried_over_the_delay() {
        let base = Config::default();
        let d = 3u64;
        let mut delayed_config = base.clone();
        delayed_config.link.delay_ticks = d;
        let mut role = ControllerRole::new(&delayed_config).expect("valid");
        let (q, u) = (V3::new(0.0, 0.01, 1.0), V3::new(0.2, 0.0, 0.0));
        let e = |k: u64| estimate_off_trajectory(&base, k, V3::new(0.003, 0.01, 0.0), q, u);
        let mut sent: Vec<AppliedLoads> = Vec::new();
        let mut c = boxed::<Command>();
        for k in 0..6 {
            assert_eq!(role.command(&e(k), &mut c), Ok(Verdict::Good));
            assert_eq!(c.header.tick, k, "the block keeps its own tick");
            let mut loads = AppliedLoads::zeros(base.rod.nodes);
            c.loads(&mut loads);
            sent.push(loads);
        }
        let model = base.model_config();
        let layout = Layout::model(&base);
        for k in [1u64, 5] {
            // the arm the delayed command of tick k was computed for
            let grid = Grid::new(model.rod.length, model.rod.nodes);
            let mut x = RodState::straight(&grid, &V3::zeros(), &nalgebra::Matrix3::identity());
            e(k).state(&mut x);
            let mut sim =
                rodloop_shared::dynamics::Simulator::with_state(&model, x).expect("valid");
            for j in 0..d {
                let none = AppliedLoads::zeros(model.rod.nodes);
                let applied = match (k + j).checked_sub(d) {
                    Some(i) => &sent[i as usize],
                    None => &none,
                };
                sim.set_applied(applied);
                sim.step();
            }
            let carried = sim.state().clone();
            let mut later = boxed::<Estimate>();
            let strains = (vec![q; base.rod.nodes - 1], vec![u; base.rod.nodes - 1]);
            later.fill(
                layout.header(k + d, base.sim.dt),
                &carried,
                &strains.0,
                &strains.1,
                [1.0, 1.0],
            );
            let mut plain = ControllerRole::new(&base).expect("valid");
            let mut expected = boxed::<Command>();
            assert_eq!(plain.command(&later, &mut expected), Ok(Verdict::Good));
            let mut got = AppliedLoads::zeros(base.rod.nodes);
            let mut want = AppliedLoads::zeros(base.rod.nodes);
            expected.loads(&mut want);
            got.clone_from(&sent[k as usize]);
            for (a, b) in got.force.iter().flatten().zip(want.force.iter().flatten()) {
                assert!(
                    (a - b).abs() <= 1e-9 * (1.0 + b.abs()),
                    "tick {k}: force {a} against {b}"
                );
            }
            for (a, b) in got
                .moment
                .iter()
                .flatten()
                .zip(want.moment.iter().flatten())
            {
                assert!(
                    (a - b).abs() <= 1e-9 * (1.0 + b.abs()),
                    "tick {k}: moment {a} against {b}"
                );
            }
        }
    }
}
