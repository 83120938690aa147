//! Desired motions of the whole arm: p*(s,t), R*(s,t) with v* = p*_t, R*_t = R*ω*^ (paper eq. (10))
//! and their time derivatives v*_t, ω*_t, all analytic.
//!
//! The family: a planar arc in the yz-plane whose uniform curvature κ(t) swings sinusoidally —
//! the paper's "swinging motion on the yz-plane" —
//!
//! ```text
//! κ(t) = offset + amplitude · sin(2π t / period + phase)   (swing)
//! κ(t) = offset                                      (setpoint)
//! φ(s,t) = κ(t) s,  R*(s,t) = exp(−φ e_x^),  p*(s,t) = p₀ + s (0, h(φ), g(φ)),
//! g(φ) = sin φ / φ,  h(φ) = (1 − cos φ)/φ,
//! ```
//!
//! i.e. the clamped rod (along +z at rest) bent toward +y for κ > 0, inextensible and unsheared
//! (q* = [0,0,1], u* = [−κ,0,0]). The body angular velocity is ω* = −φ_t e_x and
//! v* = s (0, h'(φ), g'(φ)) φ_t. A swing that starts away from straight (κ(0) ≠ 0) is the initial
//! difference from the actual, straight arm; with phase π/2 the desired arm starts at rest at the
//! end of its swing, so the initial error is in shape only, not in velocity.

use nalgebra::{Matrix3, Vector3};
use rodloop_shared::so3;
use serde::{Deserialize, Serialize};

/// One node's desired state and its time derivatives at one time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Desired {
    pub p: Vector3<f64>,
    pub r: Matrix3<f64>,
    pub v: Vector3<f64>,
    /// Body-frame angular velocity ω*.
    pub w: Vector3<f64>,
    /// v*_t
    pub v_t: Vector3<f64>,
    /// ω*_t
    pub w_t: Vector3<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    Swing,
    Setpoint,
}

/// How the curvature is spread along the arm.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// κ(s) = κ: a circular arc. Its bending moment does not vanish at the free tip, so holding it
    /// needs a concentrated end moment (m(L) = 0 is violated by the target).
    Uniform,
    /// κ(s) = κ (1 − s/L)²: bent most at the base, straight at the tip, so the target itself
    /// satisfies the free-end conditions m(L) = 0 and m_s(L) = 0 and needs no concentrated load.
    Tapered,
}

/// The swinging (or constant) planar arc.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArcTrajectory {
    pub shape: Shape,
    pub profile: Profile,
    /// Arm length L, m (for the tapered profile).
    pub length: f64,
    /// Curvature swing amplitude, 1/m.
    pub amplitude: f64,
    /// Swing period, s.
    pub period: f64,
    /// Constant curvature offset, 1/m.
    pub offset: f64,
    /// Phase of the swing at t = 0, rad.
    pub phase: f64,
    /// A change of the motion still ahead ([`ArcTrajectory::retarget`]): from its time on, the
    /// curvature is the switch's.
    pub switch: Option<Switch>,
}

/// The curvature law from a time on: a setpoint of the desired motion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Switch {
    /// From this time on, s.
    pub at: f64,
    pub offset: f64,
    pub amplitude: f64,
    pub period: f64,
    /// The swing's phase that keeps its argument w t + phase continuous at `at`, rad.
    pub phase: f64,
}

impl ArcTrajectory {
    /// (κ, κ_t, κ_tt) at time t: the switch's law from its time on.
    pub fn curvature(&self, t: f64) -> (f64, f64, f64) {
        let (offset, amplitude, period, phase) = match self.switch {
            Some(w) if t >= w.at => (w.offset, w.amplitude, w.period, w.phase),
            _ => (self.offset, self.amplitude, self.period, self.phase),
        };
        match self.shape {
            Shape::Setpoint => (offset, 0.0, 0.0),
            Shape::Swing => {
                let w = 2.0 * std::f64::consts::PI / period;
                let (s, c) = (w * t + phase).sin_cos();
                (
                    offset + amplitude * s,
                    amplitude * w * c,
                    -amplitude * w * w * s,
                )
            }
        }
    }

    /// The motion with `[offset, amplitude, period]` from time `at` on (a setpoint): the
    /// swing's argument 2π t / period + phase stays continuous at `at` — the new phase is
    /// φ' = (w − w') at + φ, w = 2π/period — so a new period changes the pace, not the place
    /// in the swing; offset and amplitude change the arc at once. `false` (nothing changed)
    /// while a switch is pending: at most one is ([`Retargets`] holds the rest).
    pub fn retarget(&mut self, at: f64, [offset, amplitude, period]: [f64; 3]) -> bool {
        if self.switch.is_some() {
            return false;
        }
        let tau = 2.0 * std::f64::consts::PI;
        let phase = ((tau / self.period - tau / period) * at + self.phase).rem_euclid(tau);
        self.switch = Some(Switch {
            at,
            offset,
            amplitude,
            period,
            phase,
        });
        true
    }

    /// Makes a switch whose time has come (at ≤ t) the motion itself: the same curvature at
    /// every time from `t` on.
    pub fn settle(&mut self, t: f64) {
        if let Some(w) = self.switch.filter(|w| w.at <= t) {
            (self.offset, self.amplitude, self.period, self.phase) =
                (w.offset, w.amplitude, w.period, w.phase);
            self.switch = None;
        }
    }

    /// The desired state of the section at arc length `s` at time `t`.
    pub fn at(&self, s: f64, t: f64) -> Desired {
        match self.profile {
            Profile::Uniform => self.uniform_at(s, t),
            Profile::Tapered => self.tapered_at(s, t),
        }
    }

    /// The desired states at the increasing arclengths `s` (from 0), all at time `t`, into
    /// `out` — [`ArcTrajectory::at`] for each, at a fraction of its cost: the tapered profile's
    /// integrals over [0, s_i] are accumulated segment by segment, [s_{i−1}, s_i] with 6-point
    /// Gauss–Legendre (the integrands are entire; on a segment of 2.5 cm the rule's error,
    /// ∝ h¹³ f⁽¹²⁾/12!, is below 1e-20 for |κ| of a few per m), instead of 16 points over each
    /// whole [0, s_i]. No allocation.
    pub fn at_all(&self, s: &[f64], t: f64, out: &mut [Desired]) {
        if self.profile == Profile::Uniform {
            for (o, &si) in out.iter_mut().zip(s) {
                *o = self.uniform_at(si, t);
            }
            return;
        }
        let mut arm = TaperedSum::new(self, t);
        let mut from = 0.0;
        for (o, &si) in out.iter_mut().zip(s) {
            let (half, mid) = (0.5 * (si - from), 0.5 * (si + from));
            for (x, w) in GL6_X.iter().zip(GL6_W.iter()) {
                arm.add(mid + half * x, half * w);
            }
            from = si;
            *o = arm.at(si);
        }
    }

    /// Tapered profile: φ(s,t) = κ(t) Φ(s), Φ(s) = ∫₀ˢ(1 − σ/L)²dσ = (L/3)(1 − (1 − s/L)³);
    /// R* = exp(−φ e_x^), ω* = −φ_t e_x, and p*, v*, v*_t the integrals over [0, s] of the
    /// tangent (0, sin φ, cos φ) and its time derivatives, by 16-point Gauss–Legendre
    /// quadrature (the integrands are entire functions of σ; the rule is exact to rounding for
    /// |φ| of a few radians).
    fn tapered_at(&self, s: f64, t: f64) -> Desired {
        let mut arm = TaperedSum::new(self, t);
        for (x, w) in GL16_X.iter().zip(GL16_W.iter()) {
            arm.add(0.5 * s * (x + 1.0), 0.5 * s * w);
        }
        arm.at(s)
    }

    fn uniform_at(&self, s: f64, t: f64) -> Desired {
        let (k, k_t, k_tt) = self.curvature(t);
        let phi = k * s;
        let (phi_t, phi_tt) = (k_t * s, k_tt * s);
        let [g, g1, g2, h, h1, h2] = arc_functions(phi);
        let along = |y: f64, z: f64| Vector3::new(0.0, s * y, s * z);
        Desired {
            p: along(h, g),
            r: so3::exp(&Vector3::new(-phi, 0.0, 0.0)),
            v: along(h1, g1) * phi_t,
            w: Vector3::new(-phi_t, 0.0, 0.0),
            v_t: along(h2, g2) * (phi_t * phi_t) + along(h1, g1) * phi_tt,
            w_t: Vector3::new(-phi_tt, 0.0, 0.0),
        }
    }
}

/// The tapered profile's quadrature sums at one time: p*, v*, v*_t as the weighted sums of the
/// tangent (0, sin φ, cos φ) and its time derivatives at the points added so far
/// ([`ArcTrajectory::tapered_at`] over [0, s] at once, [`ArcTrajectory::at_all`] segment by
/// segment).
struct TaperedSum {
    /// κ, κ_t, κ_tt.
    k: (f64, f64, f64),
    length: f64,
    p: Vector3<f64>,
    v: Vector3<f64>,
    a: Vector3<f64>,
}

impl TaperedSum {
    fn new(tr: &ArcTrajectory, t: f64) -> TaperedSum {
        TaperedSum {
            k: tr.curvature(t),
            length: tr.length,
            p: Vector3::zeros(),
            v: Vector3::zeros(),
            a: Vector3::zeros(),
        }
    }

    /// Φ(σ) = (L/3)(1 − (1 − σ/L)³).
    fn big_phi(&self, sigma: f64) -> f64 {
        let l = self.length;
        l / 3.0 * (1.0 - (1.0 - sigma / l).powi(3))
    }

    /// The integrands at σ, with quadrature weight `weight`.
    fn add(&mut self, sigma: f64, weight: f64) {
        let (k, k_t, k_tt) = self.k;
        let f = self.big_phi(sigma);
        let (sn, cs) = (k * f).sin_cos();
        let (phi_t, phi_tt) = (k_t * f, k_tt * f);
        self.p += Vector3::new(0.0, sn, cs) * weight;
        self.v += Vector3::new(0.0, cs, -sn) * (phi_t * weight);
        self.a += (Vector3::new(0.0, -sn, -cs) * (phi_t * phi_t)
            + Vector3::new(0.0, cs, -sn) * phi_tt)
            * weight;
    }

    /// The section at arclength s, the sums being the integrals over [0, s].
    fn at(&self, s: f64) -> Desired {
        let (k, k_t, k_tt) = self.k;
        let f = self.big_phi(s);
        Desired {
            p: self.p,
            r: so3::exp(&Vector3::new(-k * f, 0.0, 0.0)),
            v: self.v,
            w: Vector3::new(-k_t * f, 0.0, 0.0),
            v_t: self.a,
            w_t: Vector3::new(-k_tt * f, 0.0, 0.0),
        }
    }
}

// Gauss–Legendre nodes and weights on [−1, 1], 6 points (Abramowitz & Stegun, table 25.4).
const GL6_X: [f64; 6] = [
    -0.932_469_514_203_152,
    -0.661_209_386_466_264_5,
    -0.238_619_186_083_196_9,
    0.238_619_186_083_196_9,
    0.661_209_386_466_264_5,
    0.932_469_514_203_152,
];
const GL6_W: [f64; 6] = [
    0.171_324_492_379_170_4,
    0.360_761_573_048_138_6,
    0.467_913_934_572_691,
    0.467_913_934_572_691,
    0.360_761_573_048_138_6,
    0.171_324_492_379_170_4,
];

// Gauss–Legendre nodes and weights on [−1, 1], 16 points.
const GL16_X: [f64; 16] = [
    -0.9894009349916499,
    -0.9445750230732326,
    -0.8656312023878318,
    -0.755404408355003,
    -0.6178762444026438,
    -0.45801677765722737,
    -0.2816035507792589,
    -0.09501250983763744,
    0.09501250983763744,
    0.2816035507792589,
    0.45801677765722737,
    0.6178762444026438,
    0.755404408355003,
    0.8656312023878318,
    0.9445750230732326,
    0.9894009349916499,
];
const GL16_W: [f64; 16] = [
    0.027152459411754176,
    0.062253523938647456,
    0.0951585116824926,
    0.12462897125553407,
    0.1495959888165767,
    0.16915651939500265,
    0.18260341504492364,
    0.18945061045506864,
    0.18945061045506864,
    0.18260341504492364,
    0.16915651939500265,
    0.1495959888165767,
    0.12462897125553407,
    0.0951585116824926,
    0.062253523938647456,
    0.027152459411754176,
];

/// [g, g', g'', h, h', h''] of φ for g = sin φ/φ and h = (1 − cos φ)/φ: closed forms, and Taylor
/// series below |φ| = 0.1 where the closed forms cancel catastrophically (truncation < 1e-17).
pub fn arc_functions(phi: f64) -> [f64; 6] {
    let x = phi;
    if x.abs() < 0.1 {
        let x2 = x * x;
        let g = 1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0)));
        let g1 = x * (-1.0 / 3.0 + x2 * (1.0 / 30.0 + x2 * (-1.0 / 840.0 + x2 / 45360.0)));
        let g2 = -1.0 / 3.0 + x2 * (1.0 / 10.0 + x2 * (-1.0 / 168.0 + x2 / 6480.0));
        let h = x
            * (0.5
                + x2 * (-1.0 / 24.0 + x2 * (1.0 / 720.0 + x2 * (-1.0 / 40320.0 + x2 / 3628800.0))));
        let h1 =
            0.5 + x2 * (-1.0 / 8.0 + x2 * (1.0 / 144.0 + x2 * (-1.0 / 5760.0 + x2 / 403200.0)));
        let h2 = x * (-1.0 / 4.0 + x2 * (1.0 / 36.0 + x2 * (-1.0 / 960.0 + x2 / 50400.0)));
        [g, g1, g2, h, h1, h2]
    } else {
        let (s, c) = x.sin_cos();
        let (x2, x3) = (x * x, x * x * x);
        [
            s / x,
            (x * c - s) / x2,
            (-x2 * s - 2.0 * x * c + 2.0 * s) / x3,
            (1.0 - c) / x,
            (x * s - 1.0 + c) / x2,
            (x2 * c - 2.0 * x * s + 2.0 - 2.0 * c) / x3,
        ]
    }
}

/// The time a setpoint of tick `tick` switches the motion at: a quarter tick before tick·dt.
/// The motion of a tick's time is sampled as k·dt and as (k − 1)·dt + dt, which differ in the
/// last bits as often as not; with the switch a quarter tick early both fall after it, and the
/// sample half a tick before (the first-order hold's midpoint) before it, whatever the bits.
pub fn switch_time(tick: u64, dt: f64) -> f64 {
    (tick as f64 - 0.25) * dt
}

/// The setpoints of a motion not yet in it, in time order, at most [`Retargets::CAPACITY`]:
/// each goes into the trajectory once the one before it has come ([`ArcTrajectory`] holds one
/// switch). Preallocated: no allocation as they come and go.
pub struct Retargets {
    queue: std::collections::VecDeque<(f64, [f64; 3])>,
}

/// Why a setpoint could not be taken.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum RetargetError {
    #[error("{} setpoints wait already", Retargets::CAPACITY)]
    Full,
    #[error("a setpoint for t = {at} s comes after the one for t = {last} s")]
    OutOfOrder { at: f64, last: f64 },
    #[error("the setpoint for t = {at} s came when the motion was wanted at t = {now} s already")]
    Late { at: f64, now: f64 },
}

impl Default for Retargets {
    fn default() -> Retargets {
        Retargets {
            queue: std::collections::VecDeque::with_capacity(Retargets::CAPACITY),
        }
    }
}

impl Retargets {
    pub const CAPACITY: usize = 64;

    /// A setpoint from time `at` on, after every one waiting.
    pub fn push(&mut self, at: f64, values: [f64; 3]) -> Result<(), RetargetError> {
        if self.queue.len() >= Retargets::CAPACITY {
            return Err(RetargetError::Full);
        }
        if let Some(&(last, _)) = self.queue.back() {
            if at <= last {
                return Err(RetargetError::OutOfOrder { at, last });
            }
        }
        self.queue.push_back((at, values));
        Ok(())
    }

    /// `tr` about to be asked for time `now` and later only: a switch whose time came is
    /// settled, and the next setpoint goes in. `Late` for one whose time is before `now` (the
    /// motion was sampled there without it).
    pub fn advance(&mut self, tr: &mut ArcTrajectory, now: f64) -> Result<(), RetargetError> {
        tr.settle(now);
        if let (None, Some(&(at, values))) = (tr.switch, self.queue.front()) {
            if at < now {
                return Err(RetargetError::Late { at, now });
            }
            self.queue.pop_front();
            tr.retarget(at, values);
        }
        Ok(())
    }

    /// [`Retargets::advance`] for an observer that may see a time late (the ROS 2 role,
    /// which skips ticks): every setpoint whose time is before `now` goes in at once.
    pub fn catch_up(&mut self, tr: &mut ArcTrajectory, now: f64) {
        loop {
            tr.settle(now);
            match (tr.switch, self.queue.front()) {
                (None, Some(&(at, values))) => {
                    self.queue.pop_front();
                    tr.retarget(at, values);
                    if at > now {
                        return;
                    }
                }
                _ => return,
            }
        }
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rodloop_shared::so3::vee;

    fn swing(profile: Profile) -> ArcTrajectory {
        ArcTrajectory {
            shape: Shape::Swing,
            profile,
            length: 0.5,
            amplitude: 3.0,
            period: 1.7,
            offset: 0.8,
            phase: 0.4,
            switch: None,
        }
    }

    #[test]
    fn the_whole_arm_at_once_is_each_section_on_its_own() {
        // the reference: 16-point Gauss–Legendre over each whole [0, s] (`at`); the batch
        // accumulates 6-point rules over the segments between the sections
        let tr = swing(Profile::Tapered);
        for nodes in [21usize, 81] {
            let s: Vec<f64> = (0..nodes)
                .map(|i| 0.5 * i as f64 / (nodes - 1) as f64)
                .collect();
            let mut all = vec![tr.at(0.0, 0.0); nodes];
            for t in [0.0, 0.37, 1.1, 2.9] {
                tr.at_all(&s, t, &mut all);
                for (i, &si) in s.iter().enumerate() {
                    let one = tr.at(si, t);
                    let d = &all[i];
                    for (x, y, scale) in [
                        (d.p, one.p, 1.0f64),
                        (d.v, one.v, 1.0),
                        (d.v_t, one.v_t, 10.0),
                        (d.w, one.w, 1.0),
                        (d.w_t, one.w_t, 10.0),
                    ] {
                        assert!(
                            (x - y).norm() < 1e-14 * scale.max(y.norm()),
                            "{nodes} nodes, s {si}, t {t}: {x} vs {y}"
                        );
                    }
                    assert!((d.r - one.r).norm() < 1e-15);
                }
            }
        }
        // a uniform arc is its closed form either way
        let u = swing(Profile::Uniform);
        let s = [0.1, 0.25, 0.5];
        let mut all = vec![u.at(0.0, 0.0); 3];
        u.at_all(&s, 0.8, &mut all);
        for (d, &si) in all.iter().zip(&s) {
            assert_eq!(*d, u.at(si, 0.8));
        }
    }

    #[test]
    fn series_and_closed_forms_agree_at_the_switch() {
        let a = arc_functions(0.0999999);
        let b = arc_functions(0.1000001);
        for k in 0..6 {
            assert!((a[k] - b[k]).abs() < 1e-6, "{k}: {} vs {}", a[k], b[k]);
        }
        // and each derivative is the finite difference of its function
        for &x in &[0.03, 0.5, 2.0] {
            let e = 1e-6;
            let (p, m) = (arc_functions(x + e), arc_functions(x - e));
            let f = arc_functions(x);
            for (val, der) in [(0, 1), (1, 2), (3, 4), (4, 5)] {
                let fd = (p[val] - m[val]) / (2.0 * e);
                assert!((f[der] - fd).abs() < 1e-8, "x {x}: d{val}");
            }
        }
    }

    #[test]
    fn the_arc_is_a_rod_configuration_and_its_rates_are_its_time_derivatives() {
        for profile in [Profile::Uniform, Profile::Tapered] {
            check_consistency(&swing(profile));
        }
    }

    #[test]
    fn the_tapered_profile_is_straight_at_the_tip_and_matches_the_arc_near_the_base() {
        let tr = swing(Profile::Tapered);
        let e = 1e-5;
        // curvature (R*ᵀR*_s)^∨ vanishes at s = L
        let d = tr.at(0.5, 0.4);
        let rs = (tr.at(0.5, 0.4).r - tr.at(0.5 - e, 0.4).r) / e;
        assert!(vee(&(d.r.transpose() * rs)).amax() < 1e-4);
        // near the base it is the uniform arc of the same κ (Φ(s) = s + O(s²))
        let u = swing(Profile::Uniform).at(1e-3, 0.4);
        assert!((tr.at(1e-3, 0.4).p - u.p).amax() < 1e-8);
    }

    fn check_consistency(tr: &ArcTrajectory) {
        let e = 1e-6;
        for &(s, t) in &[(0.0, 0.0), (0.1, 0.3), (0.5, 1.1), (0.37, 0.05)] {
            let d = tr.at(s, t);
            // p*_s = R* e_z (inextensible, unsheared)
            let ps = (tr.at(s + e, t).p - tr.at(s - e, t).p) / (2.0 * e);
            assert!((ps - d.r.column(2)).amax() < 1e-8, "p_s at s {s}");
            // v* = p*_t, v*_t = v*_t by differences in time
            let (a, b) = (tr.at(s, t + e), tr.at(s, t - e));
            assert!(
                ((a.p - b.p) / (2.0 * e) - d.v).amax() < 1e-7,
                "v* at {s},{t}"
            );
            assert!(
                ((a.v - b.v) / (2.0 * e) - d.v_t).amax() < 1e-6,
                "v*_t at {s},{t}"
            );
            assert!(
                ((a.w - b.w) / (2.0 * e) - d.w_t).amax() < 1e-6,
                "ω*_t at {s},{t}"
            );
            // R*_t = R* ω*^
            let r_t = (a.r - b.r) / (2.0 * e);
            assert!(
                (r_t - d.r * so3::hat(&d.w)).amax() < 1e-7,
                "R*_t at {s},{t}"
            );
            assert!(so3::orthonormality_error(&d.r) < 1e-15);
        }
    }

    /// A setpoint at t₀: after it the curvature is offset' + A' sin(w'(t − t₀) + θ₀), θ₀ =
    /// w t₀ + φ the swing's argument at t₀ (written here from that definition, not from the
    /// phase `retarget` computes); before it the old law; a second setpoint settles the first.
    #[test]
    fn a_setpoint_keeps_the_swing_continuous_and_changes_it_from_its_time() {
        let mut tr = swing(Profile::Tapered);
        let old = tr;
        let (t0, v) = (0.83, [1.5, 2.5, 0.7]);
        assert!(tr.retarget(t0, v));
        let tau = 2.0 * std::f64::consts::PI;
        let theta0 = tau / old.period * t0 + old.phase;
        for t in [0.0, 0.5, t0 - 1e-9] {
            assert_eq!(tr.curvature(t), old.curvature(t), "before, t = {t}");
        }
        for t in [t0, t0 + 1e-3, 1.4, 3.9] {
            let arg = tau / v[2] * (t - t0) + theta0;
            let want = v[0] + v[1] * arg.sin();
            let (k, k_t, _) = tr.curvature(t);
            assert!((k - want).abs() < 1e-12, "after, t = {t}: {k} vs {want}");
            assert!((k_t - v[1] * tau / v[2] * arg.cos()).abs() < 1e-10);
        }
        // the swing's argument is continuous: only offset and amplitude step at t0
        let (before, after) = (old.curvature(t0), tr.curvature(t0));
        let s_old = (before.0 - old.offset) / old.amplitude;
        let s_new = (after.0 - v[0]) / v[1];
        assert!((s_old - s_new).abs() < 1e-12);
        // one switch at a time: the next waits in the queue until the first has come
        assert!(!tr.retarget(2.0, [0.0, 1.0, 1.0]));
        let mut queue = Retargets::default();
        queue.push(2.0, [0.0, 1.0, 1.0]).expect("room");
        assert_eq!(
            queue.push(1.0, [0.0, 1.0, 1.0]),
            Err(RetargetError::OutOfOrder { at: 1.0, last: 2.0 })
        );
        queue.advance(&mut tr, 0.5).expect("in time");
        assert_eq!(tr.switch.map(|w| w.at), Some(t0));
        queue.advance(&mut tr, 1.0).expect("in time");
        assert_eq!((tr.offset, tr.amplitude, tr.period), (1.5, 2.5, 0.7));
        assert_eq!(tr.switch.map(|w| w.at), Some(2.0));
        // the curvature after the second, from its own definition
        let theta = tau / 0.7 * (2.0 - t0) + theta0;
        let want = (tau / 1.0 * 0.5 + theta).sin();
        assert!((tr.curvature(2.5).0 - want).abs() < 1e-12);
        // a setpoint whose time has passed before it could go in is late
        let mut late = Retargets::default();
        let mut fresh = swing(Profile::Tapered);
        late.push(0.5, v).expect("room");
        assert_eq!(
            late.advance(&mut fresh, 0.6),
            Err(RetargetError::Late { at: 0.5, now: 0.6 })
        );
    }

    /// Every way the loop samples tick X's time falls on the new side of X's switch, and the
    /// hold's midpoint before it on the old, for every tick of a long run at the paper's dt —
    /// where k·dt and (k − 1)·dt + dt differ in the last bit at some ticks.
    #[test]
    fn a_setpoints_switch_falls_between_a_ticks_samples_whatever_the_bits() {
        let dt = 2e-4;
        let mut differ = 0;
        for x in 1..200_000u64 {
            let at = switch_time(x, dt);
            let (k_dt, step) = (x as f64 * dt, (x - 1) as f64 * dt + dt);
            differ += (k_dt != step) as u32;
            assert!(k_dt >= at && step >= at, "tick {x}");
            assert!((x - 1) as f64 * dt + 0.5 * dt < at, "tick {x}");
        }
        assert!(
            differ > 0,
            "the two samples never differ: nothing is tested"
        );
    }

    #[test]
    fn a_setpoint_stands_still() {
        let tr = ArcTrajectory {
            shape: Shape::Setpoint,
            profile: Profile::Tapered,
            length: 0.5,
            amplitude: 5.0,
            period: 1.0,
            offset: 2.0,
            phase: 0.0,
            switch: None,
        };
        let d = tr.at(0.3, 0.7);
        assert_eq!(d.v, Vector3::zeros());
        assert_eq!(d.w_t, Vector3::zeros());
        assert_eq!(tr.at(0.3, 0.0).p, d.p);
    }
}
