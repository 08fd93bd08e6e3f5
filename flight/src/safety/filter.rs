//! The 3D safety filter: the last change to every velocity command, whatever flies it.
//!
//! Each obstacle point of the [`LocalMap`] near the vehicle bounds the command's speed
//! towards it: the vehicle flies on at its current speed towards the point for the
//! autopilot's reaction time `t` (PX4 SIH, measured in docs/px4.md: 0.2 s before the velocity
//! responds, 0.8 s and 0.74 m to stop from 0.73 m/s), then at the command for as long again
//! and brakes at `decel_m_s2`, and must still stop with its collision sphere `margin_m` clear
//! of the point. That is a barrier on the closing speed, `n . v <= s(D)` for the unit vector
//! `n` towards the point and the free distance `D` (sphere to point, less the margin, less
//! the current closing speed times `t`):
//!
//! `s(D) = a (sqrt(t^2 + 2 D / a) - t)` for `D >= 0`; inside the margin an escape,
//! `n . v <= gain * D`.
//!
//! The current speed counts only for points its line would pass within the margin: flying
//! along a corridor wall closes on the wall's points ahead, but the momentum carries the
//! vehicle past them; counted anyway, it would halve the speed in every corridor. Without that
//! term the barrier overshoots the margin with a lagging autopilot (the closed-loop test).
//!
//! The coast after a link loss (1.5 s and more) is the layer's own rule over the scan, which
//! is exact along the direction of flight; as a barrier on every point it would slow every
//! corridor.
//!
//! Why a barrier on velocity, solved as a small QP, rather than a velocity-obstacle cut or an
//! override: the constraints are half-spaces in velocity, so the safe set is convex and the
//! command closest to the guidance's (least change) is one projection. Motion along a wall,
//! under a beam or over a barrier keeps its full speed; only the component that closes on
//! something is cut, and vertically as horizontally (descents onto a ledge, a climb into a
//! ceiling, forward flight that would clip a barrier's top). The QP has three variables, so
//! it is solved exactly by trying every active set of up to three constraints over the
//! tightest constraint of each of 26 directions (the optimum is the closest feasible of those
//! candidates); the result is checked against every point, and a point it violates joins the
//! set. Nothing allocates.

use super::local_map::{Ahead, LocalMap, CAPACITY};
use policy::obs::EstState;

/// The autopilots the filter is set for, as a dead time then a first-order lag: the
/// quickest (no delay, 0.3 s) and the slowest (0.3 s, then 0.7 s) of those the falsifier
/// draws; PX4 SIH (0.2 s, 0.4 s; docs/px4.md) lies between. The push is estimated against
/// each, and each constraint takes the one that pushes harder towards its point: an
/// autopilot that answers a change of command later than the model makes the push look
/// like it is away from where the command goes, and one model alone (0.5 s, no delay) read
/// 0.45 m/s of push away from a wall while the true push was 0.2 m/s towards it
/// (`found_with_filter/apf_wall_at_the_envelope_top_1_1202`, 0.3 s of delay). Where the command holds
/// still the two agree, and nothing is lost.
const RESPONSES: [Response; 2] = [
    Response {
        delay_ns: 0,
        lag_s: 0.3,
    },
    Response {
        delay_ns: 300_000_000,
        lag_s: 0.7,
    },
];

/// Commands kept for the slowest response's delay (0.64 s at the loop's 50 Hz).
const SENT: usize = 32;

/// One autopilot's response to a velocity command.
#[derive(Debug, Clone, Copy)]
struct Response {
    /// Before the velocity moves, ns.
    delay_ns: u64,
    /// Then the first-order lag's time constant, s.
    lag_s: f32,
}

/// The push estimated against one [`Response`].
#[derive(Debug, Clone, Copy, Default)]
struct PushEstimate {
    /// The velocity the commands sent should have made, local NED, m/s.
    model_vel: [f32; 3],
    /// What the estimate shows beyond that, low-passed: tracking error, wind; m/s.
    push: [f32; 3],
}

/// Directions the constraints are binned by (a 3 x 3 x 3 cube without its centre).
const BINS: usize = 26;
/// Constraints the QP takes at most (the tightest bins).
const MAX_ACTIVE: usize = 8;
/// A constraint met within this is met, m/s (a wall's points give near-parallel planes, whose
/// intersections are ill-conditioned: a tighter tolerance calls them infeasible).
const EPS_M_S: f32 = 1e-3;
/// A command still missing a constraint by more than this after the polish is reported
/// infeasible, m/s.
const INFEASIBLE_M_S: f32 = 0.02;
/// Passes of solve-then-check against every binding constraint.
const PASSES: usize = 4;
/// Binding constraints kept for the check.
const MAX_CANDIDATES: usize = 2048;

/// Settings of the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterConfig {
    /// Off: commands pass unchanged (the falsifier's baseline).
    pub enabled: bool,
    /// Radius of the vehicle's collision sphere, metres.
    pub radius_m: f32,
    /// Height of the sphere's centre above the body origin (the feet), metres.
    pub centre_up_m: f32,
    /// Clearance kept between the sphere and every point, metres.
    pub margin_m: f32,
    /// From a command to the vehicle braking on it, delay included, seconds (PX4 SIH: 0.8 s,
    /// the layer's `braking_time_s`).
    pub reaction_s: f32,
    /// The stop's deceleration, m/s^2.
    pub decel_m_s2: f32,
    /// Inside the margin, the speed away demanded per metre of intrusion, 1/s.
    pub escape_gain_per_s: f32,
    /// ... at most this fast, m/s.
    pub escape_max_m_s: f32,
    /// Largest horizontal speed the command can have, m/s.
    pub max_horizontal_m_s: f32,
    /// Largest vertical speed the command can have, m/s.
    pub max_vertical_m_s: f32,
}

/// What the filter did to one command.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FilterReport {
    /// The command was changed (by more than 1 cm/s).
    pub changed: bool,
    /// No command met every constraint: hover was sent.
    pub infeasible: bool,
    /// Constraints that bound within the limits.
    pub constraints: u16,
    /// Smallest free distance (sphere to point, less the margin) of any point that can bind:
    /// within the reach at rest, or ahead in the corridor the momentum sweeps; metres,
    /// infinite when there is none.
    pub min_free_m: f32,
}

/// The points within reach of one decision and their barriers, structure of arrays
/// (allocated once, [`CAPACITY`] each, by [`PointBuf::new`]; the default is empty and
/// allocates nothing, for taking it out of the filter while the filter is read).
#[derive(Debug, Clone, Default)]
struct PointBuf {
    /// Offsets from the sphere's centre, north, east, down, metres.
    off: [Box<[f32]>; 3],
    /// Distances squared, m^2.
    d2: Box<[f32]>,
    /// The barriers' unit normals and bounds, m/s.
    n: [Box<[f32]>; 3],
    s: Box<[f32]>,
    /// Whether each binds within the limits.
    binds: Box<[bool]>,
}

impl PointBuf {
    fn new() -> Self {
        let zeros = || vec![0.0f32; CAPACITY].into_boxed_slice();
        Self {
            off: [zeros(), zeros(), zeros()],
            d2: zeros(),
            n: [zeros(), zeros(), zeros()],
            s: zeros(),
            binds: vec![false; CAPACITY].into_boxed_slice(),
        }
    }
}

/// What every point's constraint shares within one decision.
#[derive(Debug, Clone, Copy)]
struct PerDecision {
    /// The vehicle's speed, squared, (m/s)^2.
    speed2: f32,
    /// Sphere plus margin, metres, and squared.
    clear: f32,
    clear2: f32,
    /// The reach at rest ([`SafetyFilter::reach_m`] at zero speed), squared, m^2.
    still2: f32,
    /// The largest horizontal command squared, (m/s)^2, and the largest vertical, m/s.
    h_max2: f32,
    v_max: f32,
    /// The reaction time the bound of a point outside the margin counts, seconds: the
    /// filter's, or half of it when boxed in ([`SafetyFilter::filter`]).
    outside_reaction_s: f32,
}

/// One half-space of the velocity command: `n . v <= s`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Halfspace {
    n: [f32; 3],
    s: f32,
}

impl Halfspace {
    fn slack(&self, v: [f32; 3]) -> f32 {
        self.s - dot(self.n, v)
    }
}

/// The safety filter (a plain struct: no clock, no I/O).
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    config: FilterConfig,
    /// Every binding constraint of the current decision (allocated once).
    cands: Box<[Halfspace]>,
    /// The points within reach and their barriers (allocated once).
    points: PointBuf,
    /// 2 / the deceleration, s^2/m.
    two_over_decel: f32,
    /// The map clock at the last command, ns.
    last_ns: u64,
    /// The commands sent and when (map clock, ns), a ring; `sent_at` is the newest.
    sent: [(u64, [f32; 3]); SENT],
    sent_at: usize,
    /// The push as each of [`RESPONSES`] explains the estimated velocity.
    pushes: [PushEstimate; 2],
}

impl SafetyFilter {
    /// A filter with these settings.
    pub fn new(config: FilterConfig) -> Self {
        Self {
            config,
            cands: vec![Halfspace::default(); MAX_CANDIDATES].into_boxed_slice(),
            points: PointBuf::new(),
            two_over_decel: 2.0 / config.decel_m_s2.max(0.1),
            last_ns: 0,
            sent: [(0, [0.0; 3]); SENT],
            sent_at: 0,
            pushes: [PushEstimate::default(); 2],
        }
    }

    /// The disturbances the filter allows for now (local NED, m/s), one per response it is
    /// set for (the quickest, the slowest): the estimated velocity less what the commands
    /// sent should have made with that response, low-passed over 0.2 s.
    pub fn disturbances_m_s(&self) -> [[f32; 3]; 2] {
        self.pushes.map(|p| p.push)
    }

    /// The push towards unit direction `n` that the filter allows for, m/s: the larger of
    /// the two responses' (signed: negative is a push away).
    #[inline(always)]
    fn push_towards(&self, n: [f32; 3]) -> f32 {
        dot(n, self.pushes[0].push).max(dot(n, self.pushes[1].push))
    }

    /// The largest push, m/s: horizontal, vertical and whole.
    fn push_sizes_m_s(&self) -> (f32, f32, f32) {
        let mut out = (0.0f32, 0.0f32, 0.0f32);
        for p in &self.pushes {
            let [dn, de, dd] = p.push;
            out.0 = out.0.max(dn.hypot(de));
            out.1 = out.1.max(dd.abs());
            out.2 = out.2.max(dot(p.push, p.push).sqrt());
        }
        out
    }

    /// The command the autopilot acted on at `t_ns` (map clock): the newest one sent by
    /// then, or the oldest kept.
    fn sent_by(&self, t_ns: u64) -> [f32; 3] {
        let mut cmd = self.sent[self.sent_at].1;
        for k in 0..SENT {
            let (t, c) = self.sent[(self.sent_at + SENT - k) % SENT];
            cmd = c;
            if t <= t_ns {
                break;
            }
        }
        cmd
    }

    /// Updates the disturbance estimate at the map clock `now_ns` from the estimated
    /// velocity `vel`. A gap of more than 0.2 s (the climb was the autopilot's) restarts it.
    fn observe_disturbance(&mut self, now_ns: u64, vel: [f32; 3]) {
        const LOW_PASS_S: f32 = 0.2;
        const MAX_M_S: f32 = 1.5;
        // The estimate moves by at most 1 m/s per second. A push changes slower (the drawn
        // tracking error at its largest by about 0.5 m/s within a second); a faster swing is
        // the model missing the autopilot's response to the filter's own changes of command,
        // and followed, it fed back into them: in a corridor under a 0.3 s delay the estimate
        // swung by 2.4 m/s within a second and the vehicle across the corridor at 1 m/s into
        // a wall. On that search's eleven collisions (five APF, six trained) a cap of 1.5
        // left three, 1.0 and 0.7 none (1.0 with the larger clearances).
        const MAX_SLEW_M_S2: f32 = 1.0;
        let dt = now_ns.saturating_sub(self.last_ns) as f32 * 1e-9;
        if self.last_ns == 0 || dt > 0.2 || now_ns < self.last_ns {
            for p in &mut self.pushes {
                *p = PushEstimate {
                    model_vel: vel,
                    push: [0.0; 3],
                };
            }
            // The commands before the gap were not this filter's to model.
            self.sent = [(0, vel); SENT];
        } else if dt > 0.0 {
            let j = (dt / LOW_PASS_S).min(1.0);
            let cap = MAX_SLEW_M_S2 * dt;
            let cmds = RESPONSES.map(|r| self.sent_by(self.last_ns.saturating_sub(r.delay_ns)));
            for ((p, r), cmd) in self.pushes.iter_mut().zip(&RESPONSES).zip(cmds) {
                let k = (dt / r.lag_s).min(1.0);
                for (a, &va) in vel.iter().enumerate() {
                    p.model_vel[a] += k * (cmd[a] - p.model_vel[a]);
                    let e = va - p.model_vel[a];
                    p.push[a] += (j * (e - p.push[a])).clamp(-cap, cap);
                }
                let n = dot(p.push, p.push).sqrt();
                if n > MAX_M_S {
                    p.push = p.push.map(|d| d * MAX_M_S / n);
                }
            }
        }
        self.last_ns = now_ns;
    }

    /// The largest horizontal and vertical command, m/s: the limits (an escape's speed
    /// horizontally, if it is larger) plus the disturbance's size on that axis. The limits
    /// hold for the velocity flown, command plus disturbance; clamped to the limits alone, a
    /// command cannot answer a push as large as them (a vehicle pushed at a wall at 0.9 m/s,
    /// told to fly away at the 0.8 m/s limit, drifted into it at 0.15 m/s).
    fn command_limits_m_s(&self) -> (f32, f32) {
        let c = &self.config;
        let (h, z, _) = self.push_sizes_m_s();
        (
            c.max_horizontal_m_s.max(c.escape_max_m_s) + h,
            c.max_vertical_m_s + z,
        )
    }

    /// The settings in use.
    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    /// The greatest closing speed (m/s) towards a point at free distance `free_m` (sphere
    /// to point, less the margin) when the vehicle's momentum closes on it at `closing_m_s`.
    pub fn closing_bound_m_s(&self, free_m: f32, closing_m_s: f32) -> f32 {
        self.closing_bound_within(self.config.reaction_s, free_m, closing_m_s)
    }

    /// [`Self::closing_bound_m_s`] with a reaction time of `reaction_s`.
    #[inline(always)]
    fn closing_bound_within(&self, reaction_s: f32, free_m: f32, closing_m_s: f32) -> f32 {
        let c = &self.config;
        let t = reaction_s.max(0.0);
        let free = free_m - closing_m_s.max(0.0) * t;
        // Both sides computed and one picked (no branch: the pass over the points runs
        // several at once). 2 / a is held: a division per point was a fifth of the bound.
        let a = c.decel_m_s2.max(0.1);
        let stop = a * ((t * t + free.max(0.0) * self.two_over_decel).sqrt() - t);
        let escape = (c.escape_gain_per_s * free).max(-c.escape_max_m_s);
        if free >= 0.0 {
            stop
        } else {
            escape
        }
    }

    /// How far from the sphere's centre a point can bind at all when the vehicle flies at
    /// `speed_m_s`, metres (a push shortens every point's bound by up to its size). A
    /// direction's largest command is at most the hypotenuse of the two limits (Cauchy-Schwarz
    /// on `|n_h| h + |n_z| z`), so beyond this the bound exceeds any command.
    fn reach_m(&self, speed_m_s: f32) -> f32 {
        let c = &self.config;
        let (h, z) = self.command_limits_m_s();
        let v = h.hypot(z) + self.push_sizes_m_s().2;
        let t = c.reaction_s.max(0.0);
        let a = c.decel_m_s2.max(0.1);
        c.radius_m + c.margin_m + (v + speed_m_s) * t + v * v / (2.0 * a) + 0.05
    }

    /// The half-space a point at offset `off` (from the sphere's centre, NED) and squared
    /// distance `d2` puts on the command of a vehicle flying at `vel`; None where it cannot
    /// bind for a command within the limits. `k` holds what is the same for every point.
    fn constraint(
        &self,
        off: [f32; 3],
        d2: f32,
        vel: [f32; 3],
        k: &PerDecision,
    ) -> Option<Halfspace> {
        let (h, binds) = self.barrier(off, d2, vel, k);
        binds.then_some(h)
    }

    /// [`Self::constraint`]'s half-space, and whether it binds, without a branch: the pass
    /// over every point within reach then runs four at a time (one at a time, each point's
    /// two roots and a division waited on the last, and its jumps ended the overlap).
    #[inline(always)]
    fn barrier(&self, off: [f32; 3], d2: f32, vel: [f32; 3], k: &PerDecision) -> (Halfspace, bool) {
        // Momentum counts where the velocity's line passes within the margin (squared and
        // multiplied out).
        let along = dot(off, vel);
        let passes_within = (along > 0.0)
            & (k.speed2 > 1e-6)
            & (d2 * k.speed2 - along * along < k.clear2 * k.speed2);
        // A point that the momentum does not close on binds only within the reach at rest
        // (an exact cut: the same bound as `reach_m`).
        let within = passes_within | (d2 <= k.still2);
        let dist = d2.sqrt();
        let inv = 1.0 / dist;
        let n = [off[0] * inv, off[1] * inv, off[2] * inv];
        let momentum = if passes_within { dot(n, vel) } else { 0.0 };
        // A disturbance towards the point is flown whatever the command: it shortens the free
        // distance by what it carries the vehicle in a reaction time, and the command leaves
        // room for it.
        let push = self.push_towards(n);
        let free = dist - k.clear;
        let t = if free >= 0.0 {
            k.outside_reaction_s
        } else {
            self.config.reaction_s
        };
        let s = self.closing_bound_within(t, free, momentum) - push;
        // It binds where s < |n_h| h_max + |n_z| v_max (squared where both sides are
        // positive: no third root).
        let rest = s - n[2].abs() * k.v_max;
        let reachable = (rest < 0.0) | (rest * rest < (n[0] * n[0] + n[1] * n[1]) * k.h_max2);
        // A point at the centre has no direction (a return inside the sphere: no bound).
        (Halfspace { n, s }, within & reachable & (d2 >= 1e-6))
    }

    /// What every point's constraint shares, for a vehicle flying at `speed2` (squared, (m/s)^2).
    fn per_decision(&self, speed2: f32) -> PerDecision {
        let c = &self.config;
        let clear = c.radius_m + c.margin_m;
        let still = self.reach_m(0.0);
        let (h_max, v_max) = self.command_limits_m_s();
        PerDecision {
            speed2,
            clear,
            clear2: clear * clear,
            still2: still * still,
            h_max2: h_max * h_max,
            v_max,
            outside_reaction_s: c.reaction_s,
        }
    }

    /// The bound on the climb under space known free up to `top_up_m` (metres up) for the
    /// sphere at `centre` (NED) flying at `vel`: the same barrier as a point's, never below
    /// zero (what is unknown is not an obstacle: the vehicle is not pushed down from it).
    fn headroom_constraint(
        &self,
        top_up_m: f32,
        centre: [f32; 3],
        vel: [f32; 3],
    ) -> Option<Halfspace> {
        let c = &self.config;
        let up = [0.0, 0.0, -1.0];
        let push = self.push_towards(up);
        let free = top_up_m - (-centre[2] + c.radius_m) - c.margin_m;
        let s = if free.is_nan() {
            0.0
        } else {
            (self.closing_bound_m_s(free.max(-1.0), -vel[2]) - push).max(0.0)
        };
        (s < c.max_vertical_m_s).then_some(Halfspace { n: up, s })
    }

    /// The command closest to `v_ned_m_s` (local NED) that keeps the vehicle clear of every
    /// point of `map`, for the vehicle in `state`; with `headroom_up_m` (the height up to
    /// which the space over the sphere's footprint is known free, [`super::headroom`]), it
    /// climbs only into that space. None: the climb is bounded by the map's points alone
    /// (the take-off climb, whose height the operator chose).
    pub fn filter(
        &mut self,
        v_ned_m_s: [f32; 3],
        state: &EstState,
        map: &LocalMap,
        headroom_up_m: Option<f32>,
    ) -> ([f32; 3], FilterReport) {
        let mut report = FilterReport {
            min_free_m: f32::INFINITY,
            ..FilterReport::default()
        };
        let c = self.config;
        let v_ok = v_ned_m_s.iter().all(|x| x.is_finite());
        if !c.enabled || !v_ok || !state.pos_ned_m.iter().all(|x| x.is_finite()) {
            return (v_ned_m_s, report);
        }
        let [pn, pe, pd] = state.pos_ned_m;
        let centre = [pn, pe, pd - c.centre_up_m];
        let vel = if state.vel_ned_m_s.iter().all(|x| x.is_finite()) {
            state.vel_ned_m_s
        } else {
            [0.0; 3]
        };
        self.observe_disturbance(map.now_ns(), vel);
        let speed2 = dot(vel, vel);
        let reach = self.reach_m(speed2.sqrt());
        let pd = self.per_decision(speed2);
        let headroom = headroom_up_m.and_then(|top| self.headroom_constraint(top, centre, vel));
        let found = self.gather_constraints(map, centre, vel, reach, &pd, headroom);
        report.constraints = u16::try_from(found.n_cands).unwrap_or(u16::MAX);
        report.min_free_m = found.min_d2.sqrt() - pd.clear;
        let (mut v, mut worst) = self.solve_constraints(v_ned_m_s, found.n_cands);
        if worst > INFEASIBLE_M_S && !found.overflow {
            // Boxed in: no command both leaves the margin it is in and stops in time for
            // everything else. The points outside the margin then bound the closing speed
            // by what stops within their free distance after half the reaction time, and
            // the escape can be met. Treating every bound alike, the projections settled on
            // a compromise: in a 1.24 m gap between a pillar and a wall, pushed at the wall
            // at 0.2 m/s, the vehicle escaped the wall at 0.28 m/s of the 0.56 it needed (a
            // 1 s reaction towards the pillar 0.3 m off allowed 0.27 m/s) and met the wall
            // (`trained_wall_by_a_pillar_1_915`). With no reaction time at all, four
            // regression maps collided instead: the vehicle escaped into what it had
            // relaxed (docs/safety.md).
            let boxed = PerDecision {
                outside_reaction_s: 0.5 * self.config.reaction_s,
                ..pd
            };
            let again = self.gather_constraints(map, centre, vel, reach, &boxed, headroom);
            if !again.overflow {
                let (v2, worst2) = self.solve_constraints(v_ned_m_s, again.n_cands);
                if worst2 < worst {
                    (v, worst) = (v2, worst2);
                    report.constraints = u16::try_from(again.n_cands).unwrap_or(u16::MAX);
                }
            }
        }
        report.infeasible = worst > INFEASIBLE_M_S;
        if found.overflow {
            // More candidates than the buffer holds: the unchecked ones too.
            report.infeasible = self.sweep_every_point(&mut v, map, centre, reach, vel, &pd);
        }
        // Within the limits, and what answers the disturbance (an escape may ask for more).
        let (hmax, vmax) = self.command_limits_m_s();
        let h = v[0].hypot(v[1]);
        if h > hmax {
            v[0] *= hmax / h;
            v[1] *= hmax / h;
        }
        v[2] = v[2].clamp(-vmax, vmax);
        let dv = [
            v[0] - v_ned_m_s[0],
            v[1] - v_ned_m_s[1],
            v[2] - v_ned_m_s[2],
        ];
        report.changed = dot(dv, dv) > 1e-4;
        self.sent_at = (self.sent_at + 1) % SENT;
        self.sent[self.sent_at] = (map.now_ns(), v);
        (v, report)
    }

    /// Every constraint that binds within the limits into `self.cands` (the headroom's
    /// last): the map's points within reach, their barriers, then the binding ones.
    fn gather_constraints(
        &mut self,
        map: &LocalMap,
        centre: [f32; 3],
        vel: [f32; 3],
        reach: f32,
        pd: &PerDecision,
        headroom: Option<Halfspace>,
    ) -> Gathered {
        let mut n_cands = 0;
        let mut overflow = false;
        // Both buffers leave `self` while `self.barrier` reads it (empty ones in their place:
        // no allocation). Three passes: the points within reach into `buf`, the barrier of
        // each (no branch: several at once), then the binding ones into `cands`.
        let mut cands = std::mem::take(&mut self.cands);
        let mut buf = std::mem::take(&mut self.points);
        // Only the points that can bind: within the reach at rest, or in the corridor that
        // the momentum sweeps up to the reach (the barrier's own cut, made in the map's
        // vector pass: a quarter fewer points for the barriers).
        let m = {
            let [on, oe, od] = &mut buf.off;
            let ahead = Ahead {
                vel_ned_m_s: vel,
                reach_m: reach,
                width_m: pd.clear,
            };
            map.near_into(
                centre,
                self.reach_m(0.0),
                Some(ahead),
                [on, oe, od],
                &mut buf.d2,
            )
        };
        let min_d2 = buf.d2[..m]
            .iter()
            .copied()
            .filter(|&d2| d2 >= 1e-6)
            .fold(f32::INFINITY, f32::min);
        {
            let PointBuf {
                off,
                d2,
                n,
                s,
                binds,
            } = &mut buf;
            let (on, oe, od, d2) = (&off[0][..m], &off[1][..m], &off[2][..m], &d2[..m]);
            let [nn, ne, nd] = n;
            let (nn, ne, nd, s, binds) = (
                &mut nn[..m],
                &mut ne[..m],
                &mut nd[..m],
                &mut s[..m],
                &mut binds[..m],
            );
            for j in 0..m {
                let (h, b) = self.barrier([on[j], oe[j], od[j]], d2[j], vel, pd);
                nn[j] = h.n[0];
                ne[j] = h.n[1];
                nd[j] = h.n[2];
                s[j] = h.s;
                binds[j] = b;
            }
        }
        // The binding ones into the candidates, without a branch per point (each is written,
        // and the count moves on only past one that binds), then the headroom's, for which
        // a slot is kept (the overflow's check walks the map's points only).
        {
            let cap = cands.len().saturating_sub(1);
            let PointBuf { n, s, binds, .. } = &buf;
            for j in 0..m {
                if n_cands == cap {
                    overflow = true;
                    break;
                }
                cands[n_cands] = Halfspace {
                    n: [n[0][j], n[1][j], n[2][j]],
                    s: s[j],
                };
                n_cands += usize::from(binds[j]);
            }
        }
        if let Some(h) = headroom {
            match cands.get_mut(n_cands) {
                Some(slot) => {
                    *slot = h;
                    n_cands += 1;
                }
                None => overflow = true,
            }
        }
        self.points = buf;
        self.cands = cands;
        Gathered {
            n_cands,
            overflow,
            min_d2,
        }
    }

    /// The command nearest `v_ned_m_s` meeting the first `n_cands` of `self.cands`: the
    /// exact optimum over an active set grown from the tightest constraint of each
    /// direction, then a polish onto whatever it still misses; and by how much the worst
    /// one is missed, m/s.
    fn solve_constraints(&self, v_ned_m_s: [f32; 3], n_cands: usize) -> ([f32; 3], f32) {
        let cands = &self.cands[..n_cands];
        // The tightest at the command in each direction.
        let mut bins = [None::<Halfspace>; BINS];
        let mut bin_slack = [f32::INFINITY; BINS];
        for h in cands {
            let b = bin_of(h.n);
            let slack = h.slack(v_ned_m_s);
            if slack < bin_slack[b] {
                bin_slack[b] = slack;
                bins[b] = Some(*h);
            }
        }
        let mut set = [Halfspace::default(); MAX_ACTIVE];
        let mut k = gather(&bins, v_ned_m_s, &mut set);
        let mut v = v_ned_m_s;
        for _ in 0..PASSES {
            if k == 0 {
                break;
            }
            match solve(v_ned_m_s, &set[..k]) {
                Some(sol) => v = sol,
                // No exact optimum within the set: the polish below finds the nearest
                // command it can. Hovering would not do: a vehicle pushed by a disturbance
                // hovers into the wall.
                None => break,
            }
            // A constraint the solution misses, that its bin's representative did not stand
            // for, joins the set.
            let worst = cands
                .iter()
                .filter(|h| h.slack(v) < -EPS_M_S)
                .min_by(|a, b| a.slack(v).total_cmp(&b.slack(v)));
            let Some(w) = worst else { break };
            if k < MAX_ACTIVE {
                set[k] = *w;
                k += 1;
            } else {
                set[MAX_ACTIVE - 1] = *w;
            }
        }
        // Whatever is still missed: cyclic projections onto the missed half-spaces, which
        // move the command into (or, boxed in, towards) the safe set.
        let mut worst = polish(&mut v, cands);
        if worst > EPS_M_S {
            // The polish's figure is each miss as its turn came, and a later projection can
            // undo an earlier one: what the command misses is measured at the end (a wall's
            // escape missed by 0.04 m/s read as 0.017).
            worst = cands.iter().map(|h| -h.slack(v)).fold(0.0, f32::max);
        }
        (v, worst)
    }

    /// Projects `v` onto every point's constraint straight from the map, for a decision
    /// with more candidates than the buffer holds; true when one is still missed by more
    /// than [`INFEASIBLE_M_S`].
    fn sweep_every_point(
        &self,
        v: &mut [f32; 3],
        map: &LocalMap,
        centre: [f32; 3],
        reach: f32,
        vel: [f32; 3],
        pd: &PerDecision,
    ) -> bool {
        let mut infeasible = false;
        for _ in 0..POLISH_SWEEPS {
            let mut missed = 0.0f32;
            for (off, d2) in map.near(centre, reach) {
                if let Some(h) = (d2 >= 1e-6)
                    .then(|| self.constraint(off, d2, vel, pd))
                    .flatten()
                {
                    let e = -h.slack(*v);
                    if e > 0.0 {
                        missed = missed.max(e);
                        for (x, n) in v.iter_mut().zip(h.n) {
                            *x -= e * n;
                        }
                    }
                }
            }
            infeasible = missed > INFEASIBLE_M_S;
            if missed <= EPS_M_S {
                break;
            }
        }
        infeasible
    }
}

/// What [`SafetyFilter::gather_constraints`] found.
struct Gathered {
    /// Constraints in `cands`.
    n_cands: usize,
    /// More bound than `cands` holds.
    overflow: bool,
    /// The nearest point's distance squared (from the sphere's centre), m^2.
    min_d2: f32,
}

/// Sweeps of the polish.
const POLISH_SWEEPS: usize = 6;

/// Projects `v` onto each half-space of `hs` it misses, in turn, `POLISH_SWEEPS` times at
/// most; the largest miss of the last sweep, m/s.
fn polish(v: &mut [f32; 3], hs: &[Halfspace]) -> f32 {
    let mut missed = 0.0f32;
    for _ in 0..POLISH_SWEEPS {
        missed = 0.0;
        for h in hs {
            let e = -h.slack(*v);
            if e > EPS_M_S {
                missed = missed.max(e);
                for (x, n) in v.iter_mut().zip(h.n) {
                    *x -= e * n;
                }
            }
        }
        if missed <= EPS_M_S {
            break;
        }
    }
    missed
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Which of the 26 direction bins a unit vector falls in.
fn bin_of(n: [f32; 3]) -> usize {
    // Components beyond sin(22.5 deg) count as a side; every unit vector has one. Counted
    // without a branch: 2 above the side, 1 between, 0 below.
    const SIDE: f32 = 0.383;
    let t = |x: f32| usize::from(x > SIDE) + usize::from(x >= -SIDE);
    let i = t(n[0]) * 9 + t(n[1]) * 3 + t(n[2]);
    // Index 13 is the centre, which no unit vector reaches.
    (i - usize::from(i > 13)).min(BINS - 1)
}

/// The tightest bins (smallest slack at `v`) into `set`; how many.
fn gather(
    bins: &[Option<Halfspace>; BINS],
    v: [f32; 3],
    set: &mut [Halfspace; MAX_ACTIVE],
) -> usize {
    let mut k = 0;
    for h in bins.iter().flatten() {
        if k < MAX_ACTIVE {
            set[k] = *h;
            k += 1;
        } else {
            // Replace the loosest kept one if this is tighter.
            let (j, loosest) =
                set.iter()
                    .enumerate()
                    .fold((0, f32::NEG_INFINITY), |acc, (j, s)| {
                        if s.slack(v) > acc.1 {
                            (j, s.slack(v))
                        } else {
                            acc
                        }
                    });
            if h.slack(v) < loosest {
                set[j] = *h;
            }
        }
    }
    // Unused entries have a zero normal: keep them out.
    for s in set.iter_mut().skip(k) {
        *s = Halfspace::default();
    }
    k
}

/// The point closest to `v` meeting every half-space of `hs`, or None if none does. Exact:
/// the optimum has an active set of at most three independent constraints, and the
/// projection of `v` onto the intersection of some of the half-spaces that meets all of them
/// is the optimum (the safe set lies inside that intersection). So the first feasible one,
/// by increasing active-set size, is returned.
fn solve(v: [f32; 3], hs: &[Halfspace]) -> Option<[f32; 3]> {
    let feasible = |x: [f32; 3]| hs.iter().all(|h| h.slack(x) >= -EPS_M_S);
    if feasible(v) {
        return Some(v);
    }
    let n = hs.len();
    for h in hs {
        // Only a violated plane can be active alone.
        let e = -h.slack(v);
        if e > 0.0 {
            let x = [v[0] - e * h.n[0], v[1] - e * h.n[1], v[2] - e * h.n[2]];
            if feasible(x) {
                return Some(x);
            }
        }
    }
    for i in 0..n {
        for j in i + 1..n {
            if let Some(x) = project(v, &[hs[i], hs[j]]).filter(|&x| feasible(x)) {
                return Some(x);
            }
        }
    }
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                if let Some(x) = project(v, &[hs[i], hs[j], hs[k]]).filter(|&x| feasible(x)) {
                    return Some(x);
                }
            }
        }
    }
    None
}

/// Projection of `v` onto the intersection of the planes `n . x = s` of `hs` (two or three),
/// with every multiplier non-negative; None where the planes are dependent or a multiplier
/// is negative (that set is not an active set).
fn project(v: [f32; 3], hs: &[Halfspace]) -> Option<[f32; 3]> {
    // x = v - sum(l_i n_i), with G l = N v - s, G the Gram matrix of the normals.
    let m = hs.len();
    let mut g = [[0.0f32; 3]; 3];
    let mut r = [0.0f32; 3];
    for i in 0..m {
        for j in 0..m {
            g[i][j] = dot(hs[i].n, hs[j].n);
        }
        r[i] = dot(hs[i].n, v) - hs[i].s;
    }
    let l = if m == 2 {
        let det = g[0][0] * g[1][1] - g[0][1] * g[1][0];
        if det.abs() < 1e-6 {
            return None;
        }
        [
            (r[0] * g[1][1] - g[0][1] * r[1]) / det,
            (g[0][0] * r[1] - g[1][0] * r[0]) / det,
            0.0,
        ]
    } else {
        let det = g[0][0] * (g[1][1] * g[2][2] - g[1][2] * g[2][1])
            - g[0][1] * (g[1][0] * g[2][2] - g[1][2] * g[2][0])
            + g[0][2] * (g[1][0] * g[2][1] - g[1][1] * g[2][0]);
        if det.abs() < 1e-6 {
            return None;
        }
        // Cramer's rule.
        let col = |k: usize| {
            let mut a = g;
            for (row, rv) in a.iter_mut().zip(r) {
                row[k] = rv;
            }
            a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
                - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
                + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
        };
        [col(0) / det, col(1) / det, col(2) / det]
    };
    if l[..m].iter().any(|&x| x < -1e-6) {
        return None;
    }
    let mut x = v;
    for (h, li) in hs.iter().zip(l) {
        for (xk, n) in x.iter_mut().zip(h.n) {
            *xk -= li * n;
        }
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::safety::local_map::MapConfig;
    use perception::samples::LidarScan;

    fn config() -> FilterConfig {
        FilterConfig {
            enabled: true,
            radius_m: 0.4,
            centre_up_m: 0.4,
            margin_m: 0.1,
            reaction_s: 0.8,
            decel_m_s2: 2.0,
            escape_gain_per_s: 1.0,
            escape_max_m_s: 0.35,
            max_horizontal_m_s: 1.0,
            max_vertical_m_s: 0.3,
        }
    }

    fn at(pos: [f32; 3]) -> EstState {
        EstState {
            pos_ned_m: pos,
            ..EstState::default()
        }
    }

    /// A map holding the given points (NED), confirmed.
    fn map_of(points: &[[f32; 3]]) -> LocalMap {
        // Voxels finer than the test planes' 0.1 m grid: every point is held as it is.
        let mut m = LocalMap::new(MapConfig {
            voxel_m: 0.05,
            ..MapConfig::default()
        });
        for p in points {
            m.insert_confirmed(*p, 1);
        }
        m
    }

    /// A plane of points: all (n, e, d) on a grid over two axes, the third fixed.
    fn plane(fixed_axis: usize, value: f32, a: (f32, f32), b: (f32, f32)) -> Vec<[f32; 3]> {
        let mut out = Vec::new();
        let step = 0.1;
        let mut x = a.0;
        while x <= a.1 {
            let mut y = b.0;
            while y <= b.1 {
                let p = match fixed_axis {
                    0 => [value, x, y],
                    1 => [x, value, y],
                    _ => [x, y, value],
                };
                out.push(p);
                y += step;
            }
            x += step;
        }
        out
    }

    #[test]
    fn a_free_command_passes_unchanged() {
        let mut f = SafetyFilter::new(config());
        let m = map_of(&plane(0, 6.0, (-2.0, 2.0), (-3.0, 0.0)));
        let v = [0.8, 0.1, -0.2];
        let (out, r) = f.filter(v, &at([0.0, 0.0, -1.5]), &m, None);
        assert_eq!(out, v);
        assert!(!r.changed && !r.infeasible);
    }

    #[test]
    fn flying_at_a_wall_is_slowed_to_the_speed_that_stops_in_time_and_sliding_along_it_is_not() {
        let mut f = SafetyFilter::new(config());
        // A wall 1.0 m north of the sphere's centre (centre at 1.9 m up).
        let m = map_of(&plane(0, 1.0, (-3.0, 3.0), (-2.6, -1.2)));
        let st = at([0.0, 0.0, -1.5]);
        let (out, r) = f.filter([1.0, 0.0, 0.0], &st, &m, None);
        assert!(r.changed);
        // Free distance 0.5 m, 0.8 s to react: 2 (sqrt(0.64 + 0.5) - 0.8) = 0.535 m/s.
        assert!((out[0] - 0.535).abs() < 0.02, "{out:?}");
        assert!(out[1].abs() < 0.02 && out[2].abs() < 0.02, "{out:?}");
        // Along the wall: unchanged.
        let (out, r) = f.filter([0.0, 1.0, 0.0], &st, &m, None);
        assert!(!r.changed, "{out:?}");
        // Diagonally: towards the wall cut, along it mostly kept.
        let (out, _) = f.filter([0.7, 0.7, 0.0], &st, &m, None);
        assert!(out[0] < 0.55 && out[1] > 0.3, "{out:?}");
    }

    #[test]
    fn no_descent_onto_a_platform_edge_below() {
        let mut f = SafetyFilter::new(config());
        // A platform top 0.25 m under the feet, ahead and below (its edge under the vehicle).
        let top = plane(2, -0.75, (-0.2, 2.0), (-1.0, 1.0));
        let m = map_of(&top);
        let st = at([0.0, 0.0, -1.0]);
        let (out, r) = f.filter([0.0, 0.0, 0.3], &st, &m, None);
        assert!(r.changed);
        // Free distance 0.15 m: 2 (sqrt(0.64 + 0.15) - 0.8) = 0.178 m/s down at most.
        assert!(out[2] < 0.185 && out[2] >= 0.0, "{out:?}");
        // Within the margin of the top: it climbs away.
        let st = at([0.0, 0.0, -0.8]);
        let (out, _) = f.filter([0.0, 0.0, 0.3], &st, &m, None);
        assert!(
            out[2] < 0.0,
            "climbs away from a top 0.05 m under the feet: {out:?}"
        );
    }

    #[test]
    fn forward_flight_that_would_clip_a_barrier_top_is_cut_but_flying_over_it_is_not() {
        let mut f = SafetyFilter::new(config());
        // A barrier face 1.0 m ahead whose top is at 1.0 m up: the sphere (centre 1.3 m up,
        // bottom 0.9 m) would clip it.
        let mut pts = plane(0, 1.0, (-2.0, 2.0), (-1.0, 0.0));
        pts.extend(plane(2, -1.0, (1.0, 1.3), (-2.0, 2.0)));
        let m = map_of(&pts);
        let low = at([0.0, 0.0, -0.9]);
        let (out, r) = f.filter([1.0, 0.0, 0.0], &low, &m, None);
        // The top's edge: free 0.544 m at 17 degrees down: 0.576 / 0.958 = 0.60 m/s.
        assert!(r.changed && out[0] < 0.65, "{out:?}");
        // The same command 1 m higher passes.
        let high = at([0.0, 0.0, -1.9]);
        let (out, r) = f.filter([1.0, 0.0, 0.0], &high, &m, None);
        assert!(!r.changed, "{out:?}");
    }

    #[test]
    fn boxed_in_between_a_wall_it_is_inside_the_margin_of_and_a_pillar_it_escapes_the_wall() {
        let mut f = SafetyFilter::new(config());
        // A wall 0.4 m east of the sphere's centre (0.1 m into the 0.1 m margin: sphere
        // touching) and a pillar's face 0.55 m west (free 0.05 m).
        let c = -1.3;
        let mut pts = plane(1, 0.4, (-1.0, 1.0), (c - 0.5, c + 0.5));
        pts.extend(plane(1, -0.55, (-0.2, 0.2), (c - 0.5, c + 0.5)));
        let m = map_of(&pts);
        let st = at([0.0, 0.0, -0.9]);
        let (out, r) = f.filter([0.0, 0.0, 0.0], &st, &m, None);
        // The wall's escape asks for 1/s x 0.1 m = 0.1 m/s west; a 0.8 s reaction towards
        // the pillar allows 2 (sqrt(0.64 + 0.05) - 0.8) = 0.061 m/s, half of it (0.4 s)
        // 2 (sqrt(0.16 + 0.05) - 0.4) = 0.117 m/s: the escape is met, and within that.
        assert!(out[1] <= -0.1 + 2e-3, "{out:?}");
        assert!(out[1] > -0.118, "{out:?}");
        assert!(!r.infeasible, "{r:?}");
        // Not boxed in (the wall alone): the same escape.
        let m = map_of(&plane(1, 0.4, (-1.0, 1.0), (c - 0.5, c + 0.5)));
        let (out, _) = f.filter([0.0, 0.0, 0.0], &st, &m, None);
        assert!(out[1] <= -0.1 + 2e-3, "{out:?}");
    }

    #[test]
    fn no_climb_into_a_beam_or_a_ceiling_above() {
        let mut f = SafetyFilter::new(config());
        // A beam's underside 0.6 m above the sphere's top: centre at 1.9 m up, beam at 2.9 m.
        let m = map_of(&plane(2, -2.9, (-0.5, 0.5), (-2.0, 2.0)));
        let st = at([0.0, 0.0, -1.5]);
        let (out, r) = f.filter([0.0, 0.0, -0.3], &st, &m, None);
        // Free 0.5 m: 0.535 m/s: a 0.3 m/s climb is still allowed.
        assert!(!r.changed, "{out:?}");
        let st = at([0.0, 0.0, -1.9]);
        let (out, r) = f.filter([0.0, 0.0, -0.3], &st, &m, None);
        // Free 0.1 m: 2 (sqrt(0.74) - 0.8) = 0.120 m/s up at most (the voxel's point may sit
        // 0.1 m off the vertical).
        assert!(r.changed && out[2] > -0.14, "{out:?}");
    }

    #[test]
    fn the_climb_stays_under_the_seen_headroom_and_is_never_pushed_down_from_the_unseen() {
        let mut f = SafetyFilter::new(config());
        let m = map_of(&[]);
        // Sphere top at 1.5 + 0.4 + 0.4 = 2.3 m; known free to 3.3 m: 0.9 m less the margin.
        let st = at([0.0, 0.0, -1.5]);
        let (out, _) = f.filter([0.0, 0.0, -0.3], &st, &m, Some(3.3));
        assert!((out[2] + 0.3).abs() < 1e-4, "{out:?}");
        // Known free to 2.45 m: 0.05 m left, the climb is cut to what stops in it.
        let (out, r) = f.filter([0.0, 0.0, -0.3], &st, &m, Some(2.45));
        let cut = f.closing_bound_m_s(0.05, 0.0);
        assert!(r.changed && (out[2] + cut).abs() < 1e-4, "{out:?} {cut}");
        // Nothing known above (or the vehicle above what is known): no climb, no push down,
        // and level flight and descents pass.
        for top in [f32::NEG_INFINITY, 1.0] {
            let (out, _) = f.filter([0.5, 0.0, -0.3], &st, &m, Some(top));
            assert!(
                out[2].abs() < 1e-4 && (out[0] - 0.5).abs() < 1e-4,
                "{out:?}"
            );
            let (out, _) = f.filter([0.0, 0.0, 0.2], &st, &m, Some(top));
            assert!((out[2] - 0.2).abs() < 1e-4, "{out:?}");
        }
        // Already climbing at 0.3 m/s with 0.3 m left: the momentum counts.
        let climbing = EstState {
            vel_ned_m_s: [0.0, 0.0, -0.3],
            ..st
        };
        let (out, _) = f.filter([0.0, 0.0, -0.3], &climbing, &m, Some(2.7));
        assert!(out[2] > -f.closing_bound_m_s(0.3, 0.3) - 1e-4, "{out:?}");
    }

    #[test]
    fn the_bound_accounts_for_the_speed_already_flown() {
        let mut f = SafetyFilter::new(config());
        let m = map_of(&plane(0, 1.0, (-3.0, 3.0), (-2.6, -1.2)));
        let still = at([0.0, 0.0, -1.5]);
        let moving = EstState {
            vel_ned_m_s: [1.0, 0.0, 0.0],
            ..still
        };
        let (a, _) = f.filter([1.0, 0.0, 0.0], &still, &m, None);
        let (b, _) = f.filter([1.0, 0.0, 0.0], &moving, &m, None);
        assert!(
            b[0] < a[0] - 0.05,
            "already closing at 1 m/s: {b:?} vs {a:?}"
        );
    }

    #[test]
    fn a_corridor_keeps_forward_speed_and_a_dead_end_corner_stops_it() {
        let mut f = SafetyFilter::new(config());
        // Walls 0.9 m either side of the centre.
        let mut pts = plane(1, 0.9, (-3.0, 3.0), (-2.4, -0.4));
        pts.extend(plane(1, -0.9, (-3.0, 3.0), (-2.4, -0.4)));
        let st = at([0.0, 0.0, -1.0]);
        let (out, _) = f.filter([1.0, 0.0, 0.0], &st, &map_of(&pts), None);
        assert!(out[0] > 0.9, "{out:?}");
        // An end wall 0.7 m ahead: free 0.2 m, 2 (sqrt(0.84) - 0.8) = 0.233 m/s forward; the
        // side wall (free 0.4 m, 0.44 m/s) and the corner leave some sideways.
        pts.extend(plane(0, 0.7, (-0.9, 0.9), (-2.4, -0.4)));
        let (out, r) = f.filter([1.0, 0.5, 0.0], &st, &map_of(&pts), None);
        assert!(r.changed && out[0] < 0.25 && out[1] > 0.2, "{out:?}");
    }

    #[test]
    fn a_lone_speckle_does_not_stop_the_vehicle_and_a_disabled_filter_changes_nothing() {
        let mut f = SafetyFilter::new(config());
        let mut m = LocalMap::new(MapConfig::default());
        let mut s = LidarScan {
            angle_increment_rad: std::f32::consts::TAU / 72.0,
            range_min_m: 0.1,
            range_max_m: 12.0,
            count: 72,
            ..LidarScan::default()
        };
        s.ranges_m[..72].fill(12.0);
        s.ranges_m[0] = 0.3;
        s.header.stamp_ns = 1;
        let st = at([0.0, 0.0, -1.0]);
        m.observe_scan(&s, &st);
        let (out, r) = f.filter([1.0, 0.0, 0.0], &st, &m, None);
        assert!(!r.changed && out == [1.0, 0.0, 0.0]);
        let mut off = SafetyFilter::new(FilterConfig {
            enabled: false,
            ..config()
        });
        let m = map_of(&plane(0, 0.6, (-1.0, 1.0), (-2.0, -0.5)));
        assert_eq!(
            off.filter([1.0, 0.0, 0.0], &st, &m, None).0,
            [1.0, 0.0, 0.0]
        );
        // A non-finite command passes through for the layer's own hover rule to catch.
        let (out, _) = f.filter([f32::NAN, 0.0, 0.0], &st, &m, None);
        assert!(out[0].is_nan());
    }

    /// A vehicle with PX4 SIH's response (0.2 s delay, first-order lag 0.4 s, 3 m/s^2)
    /// commanded `cmd` for `seconds` through the filter at 50 Hz; the smallest free distance.
    fn fly(pts: &[[f32; 3]], start: [f32; 3], cmd: [f32; 3], seconds: f32) -> f32 {
        fly_pushed(pts, start, cmd, [0.0; 3], seconds).0
    }

    /// As [`fly`], with `push` (m/s) added to every command the vehicle tracks (PX4's
    /// tracking error, wind); also the largest command the filter sent, m/s.
    fn fly_pushed(
        pts: &[[f32; 3]],
        start: [f32; 3],
        cmd: [f32; 3],
        push: [f32; 3],
        seconds: f32,
    ) -> (f32, f32) {
        let mut f = SafetyFilter::new(config());
        let mut m = map_of(pts);
        let dt = 0.02;
        let mut pos = start;
        let mut vel = [0.0f32; 3];
        let mut queue = std::collections::VecDeque::from(vec![[0.0f32; 3]; 10]);
        let mut worst = f32::INFINITY;
        let mut fastest = 0.0f32;
        for i in 0..(seconds / dt) as usize {
            // The map's clock is the filter's: it estimates the push over time.
            m.age_to(1 + i as u64 * 20_000_000, pos);
            let st = EstState {
                pos_ned_m: pos,
                vel_ned_m_s: vel,
                ..EstState::default()
            };
            let (v, r) = f.filter(cmd, &st, &m, None);
            worst = worst.min(r.min_free_m);
            fastest = fastest.max(dot(v, v).sqrt());
            queue.push_back(v);
            let acting = queue.pop_front().unwrap_or_default();
            for k in 0..3 {
                let a = ((acting[k] + push[k] - vel[k]) / 0.4).clamp(-3.0, 3.0);
                vel[k] += a * dt;
                pos[k] += vel[k] * dt;
            }
        }
        (worst, fastest)
    }

    #[test]
    fn the_cut_at_the_reach_at_rest_drops_only_points_that_cannot_bind() {
        // Random points, velocities and pushes: a point beyond the reach at rest that the
        // momentum does not close on gives no constraint when computed in full either.
        let mut rng = world::rng::Rng::new(27);
        let mut u = |lo: f32, hi: f32| rng.uniform(f64::from(lo), f64::from(hi)) as f32;
        let mut cut = 0;
        for _ in 0..20_000 {
            let mut f = SafetyFilter::new(config());
            f.pushes[0].push = [u(-0.4, 0.4), u(-0.4, 0.4), u(-0.2, 0.2)];
            f.pushes[1].push = [u(-0.4, 0.4), u(-0.4, 0.4), u(-0.2, 0.2)];
            let vel = [u(-1.2, 1.2), u(-1.2, 1.2), u(-0.5, 0.5)];
            let off = [u(-3.5, 3.5), u(-3.5, 3.5), u(-2.0, 2.0)];
            let d2 = dot(off, off);
            if d2 < 1e-6 {
                continue;
            }
            // The cut at the reach at rest changes no constraint.
            let pd = f.per_decision(dot(vel, vel));
            let uncut = PerDecision {
                still2: f32::INFINITY,
                ..pd
            };
            let full = f.constraint(off, d2, vel, &uncut);
            assert_eq!(f.constraint(off, d2, vel, &pd), full, "{off:?} {vel:?}");
            cut += usize::from(d2 > pd.still2 && full.is_none());
        }
        assert!(cut > 1000, "the cut was tried: {cut}");
        // And the reach bounds every constraint: none binds from farther.
        let f = SafetyFilter::new(config());
        let reach = f.reach_m(1.0);
        for k in 0..100 {
            let a = k as f32 * 0.0628;
            let off = [reach * a.cos(), 0.0, reach * a.sin()];
            let vel = [a.cos(), 0.0, a.sin() * 0.3];
            let uncut = PerDecision {
                still2: f32::INFINITY,
                ..f.per_decision(dot(vel, vel))
            };
            assert_eq!(
                f.constraint(off, reach * reach, vel, &uncut),
                None,
                "{off:?}"
            );
        }
    }

    #[test]
    fn a_push_larger_than_the_speed_limit_is_answered_beyond_it() {
        // Hovering 0.8 m from a wall, pushed at it at 1.2 m/s (more than the 1.0 m/s limit):
        // the filter asks for more than the limit away, and the margin holds.
        let wall = plane(1, 1.35, (-3.0, 3.0), (-2.6, -0.2));
        let (worst, fastest) = fly_pushed(&wall, [0.0, 0.0, -1.5], [0.0; 3], [0.0, 1.2, 0.0], 8.0);
        assert!(worst > -0.05, "{worst}");
        assert!(fastest > 1.0, "{fastest}");
    }

    #[test]
    fn the_disturbance_estimate_moves_at_most_a_metre_per_second_each_second() {
        // The estimated velocity jumps by 2 m/s with no command: the estimate follows at the
        // cap, not at its 0.2 s low-pass (a swing that fast is the plant model's miss).
        let mut f = SafetyFilter::new(config());
        f.observe_disturbance(1, [0.0; 3]);
        let mut last = 0.0f32;
        for i in 1..=100u64 {
            f.observe_disturbance(1 + i * 20_000_000, [2.0, 0.0, 0.0]);
            for d in f.disturbances_m_s() {
                assert!(d[0] - last <= 1.0 * 0.02 + 1e-6, "{i}: {last} -> {}", d[0]);
            }
            last = f.disturbances_m_s()[0][0];
        }
        // It gets there (capped at 1.5 m/s) within two seconds.
        assert!((last - 1.5).abs() < 0.01, "{last}");
    }

    #[test]
    fn closed_loop_with_px4_like_response_the_margin_holds() {
        // Straight at a wall at full speed.
        let wall = plane(0, 3.0, (-2.0, 2.0), (-2.6, -0.2));
        let worst = fly(&wall, [0.0, 0.0, -1.5], [1.0, 0.0, 0.0], 8.0);
        assert!(worst > -0.02, "{worst}");
        // At the wall 30 degrees off its normal.
        let worst = fly(&wall, [0.0, 0.0, -1.5], [0.87, 0.5, 0.0], 8.0);
        assert!(worst > -0.02, "{worst}");
        // Along a corridor wall 0.9 m away: full speed, and the margin holds.
        let side = plane(1, 0.9, (-1.0, 12.0), (-2.6, -0.2));
        let worst = fly(&side, [0.0, 0.0, -1.5], [1.0, 0.0, 0.0], 6.0);
        assert!((worst - 0.0).abs() < 0.5 && worst > 0.3, "{worst}");
        // Descending onto a platform top at full vertical speed.
        let top = plane(2, -0.7, (-1.0, 1.0), (-1.0, 1.0));
        let worst = fly(&top, [0.0, 0.0, -2.0], [0.0, 0.0, 0.3], 10.0);
        assert!(worst > -0.02, "{worst}");
        // Forward at a barrier whose top the sphere would clip, climbing slowly meanwhile.
        let mut barrier = plane(0, 2.0, (-2.0, 2.0), (-1.1, 0.0));
        barrier.extend(plane(2, -1.1, (2.0, 2.3), (-2.0, 2.0)));
        let worst = fly(&barrier, [0.0, 0.0, -0.9], [1.0, 0.0, -0.1], 8.0);
        assert!(worst > -0.02, "{worst}");
    }

    #[test]
    fn the_qp_finds_the_closest_command_meeting_every_constraint() {
        // Two planes: x <= 0.2 and y <= 0.1; from (1, 1, 0) the closest is (0.2, 0.1, 0).
        let hs = [
            Halfspace {
                n: [1.0, 0.0, 0.0],
                s: 0.2,
            },
            Halfspace {
                n: [0.0, 1.0, 0.0],
                s: 0.1,
            },
        ];
        let x = solve([1.0, 1.0, 0.0], &hs).expect("feasible");
        assert!((x[0] - 0.2).abs() < 1e-5 && (x[1] - 0.1).abs() < 1e-5 && x[2].abs() < 1e-5);
        // Only the x plane is active from (1, 0, 0).
        let x = solve([1.0, 0.0, 0.0], &hs).expect("feasible");
        assert!((x[0] - 0.2).abs() < 1e-5 && x[1].abs() < 1e-5);
        // Opposite planes that leave nothing: x <= -0.1 and -x <= -0.1.
        let none = [
            Halfspace {
                n: [1.0, 0.0, 0.0],
                s: -0.1,
            },
            Halfspace {
                n: [-1.0, 0.0, 0.0],
                s: -0.1,
            },
        ];
        assert_eq!(solve([0.0; 3], &none), None);
        // Every unit direction lands in a bin.
        for k in 0..1000 {
            let a = k as f32 * 0.37;
            let b = k as f32 * 0.11;
            let n = [a.cos() * b.cos(), a.sin() * b.cos(), b.sin()];
            assert!(bin_of(n) < BINS);
        }
    }
}
