//! The safety layer (REFERENCE.md section 5): the last stage, and the only one that can build a
//! [`SafeSetpoint`], the one type the setpoint output accepts.
//!
//! Two parts, in order: the paper's rules over the planar scan (emergency override, ledge
//! hold, vertical limit, goal slow-down, the link-loss coast), then the 3D safety filter
//! ([`filter`]) over the local obstacle map ([`local_map`]) that every range sensor feeds.
//! The filter sees what the scan plane misses (a platform's edge, a barrier's top, a beam, a
//! ceiling) and changes the command as little as keeps the vehicle clear of it.

pub mod filter;
pub mod headroom;
pub mod local_map;

use crate::altitude::FloorRegions;
use crate::config::{Limits, SafetyConfig};
use filter::{FilterConfig, FilterReport, SafetyFilter};
use headroom::Headroom;
use local_map::{DepthView, LocalMap, MapConfig};
use perception::samples::{DepthImage, LidarScan};
use policy::apf::sector_angle;
use policy::obs::{EstState, Observation};
use policy::Action;

/// A setpoint that went through the safety layer: heading-aligned body velocity and yaw rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeSetpoint {
    vel_body_frd_m_s: [f32; 3],
    yaw_rate_rad_s: f32,
}

impl SafeSetpoint {
    /// Zero velocity and yaw rate.
    pub const HOVER: Self = Self {
        vel_body_frd_m_s: [0.0; 3],
        yaw_rate_rad_s: 0.0,
    };

    /// Velocity, heading-aligned body frame (forward, right, down), m/s.
    pub fn vel_body_frd_m_s(&self) -> [f32; 3] {
        self.vel_body_frd_m_s
    }

    /// Yaw rate, rad/s, positive clockwise seen from above.
    pub fn yaw_rate_rad_s(&self) -> f32 {
        self.yaw_rate_rad_s
    }
}

/// What the safety layer changed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Interventions {
    /// The emergency override replaced the horizontal command.
    pub emergency: bool,
    /// The vertical speed was clipped.
    pub vz_limited: bool,
    /// A descent was refused over a ledge.
    pub ledge_hold: bool,
    /// Forward speed was reduced near the goal.
    pub slowed: bool,
    /// Slowed so that the command, flown on after a link loss, stops clear of the scan.
    pub link_loss_limited: bool,
    /// The 3D safety filter changed the command.
    pub filtered: bool,
}

/// Floor-depth spread under the vehicle, metres: the spread of the five altimetry regions'
/// medians ([`FloorRegions::spread_m`]), so depth outliers and walls at the edge of the view
/// are not taken for a ledge.
pub fn floor_spread_m(d: &DepthImage) -> Option<f32> {
    FloorRegions::of(d).map(|r| r.spread_m())
}

/// Horizontal velocity of an estimate in the heading-aligned body frame (forward, right), m/s,
/// as [`SafetyLayer::apply`] takes it.
pub fn body_velocity(state: &policy::obs::EstState) -> [f32; 2] {
    let (s, c) = state.yaw_rad.sin_cos();
    let [n, e, _] = state.vel_ned_m_s;
    [c * n + s * e, -s * n + c * e]
}

/// Edge of a cell of the headroom grid, metres.
const HEADROOM_CELL_M: f32 = 0.2;
/// The forward camera's rays count for the headroom this far ahead, metres (as far as its
/// returns clear the map): a cell seen from 4 m is known free 2.2 m above the camera.
const HEADROOM_RANGE_M: f32 = 4.0;

/// How far the autopilot's own landing (AUTO.LAND) drifts from where it was handed the
/// vehicle, metres: 0.4-0.6 m on PX4 SIH (docs/px4.md), and it flies without this layer.
const AUTOLAND_DRIFT_M: f32 = 0.5;
/// How far [`SafetyLayer::landing_point`] may move the descent from the pad, metres.
const LANDING_SHIFT_MAX_M: f32 = 0.5;

/// Which space a command may climb into.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Climb {
    /// Only what a sensor saw free, or the vehicle flew (guided flight, holding).
    IntoSeen,
    /// Up to the take-off height, seen or not.
    TakeOff,
}

/// The safety layer.
#[derive(Debug, Clone)]
pub struct SafetyLayer {
    limits: Limits,
    config: SafetyConfig,
    map: LocalMap,
    headroom: Headroom,
    filter: SafetyFilter,
    last_filter: FilterReport,
}

/// How fast the filter sends a vehicle out of its margin, m/s per metre inside it.
pub const ESCAPE_GAIN_PER_S: f32 = 2.0;

impl SafetyLayer {
    /// A safety layer with these limits and settings.
    pub fn new(limits: Limits, config: SafetyConfig) -> Self {
        let fs = config.filter;
        let map = LocalMap::new(MapConfig {
            voxel_m: fs.voxel_m,
            hold_s: fs.hold_s,
            lidar_up_m: fs.lidar_up_m,
            camera_up_m: fs.camera_up_m,
            ranger_up_m: fs.ranger_up_m,
            ..MapConfig::default()
        });
        let filter = SafetyFilter::new(FilterConfig {
            enabled: fs.enabled,
            radius_m: fs.radius_m,
            centre_up_m: fs.centre_up_m,
            margin_m: fs.margin_m,
            reaction_s: config.braking_time_s.max(fs.reaction_s),
            decel_m_s2: config.failsafe_decel_m_s2,
            // Inside the margin the vehicle is sent out at 2 m/s per metre. At 1 m/s per
            // metre, a push growing faster than its estimate (a tracking error of 0.3 m/s,
            // 1 sigma, reaches 0.9 m/s for seconds) settled 0.15-0.2 m into the margin, and
            // five falsifier flights at the envelope's top met corridor walls
            // (docs/safety.md).
            escape_gain_per_s: ESCAPE_GAIN_PER_S,
            escape_max_m_s: config.emergency_speed_m_s,
            max_horizontal_m_s: limits.max_forward_m_s,
            max_vertical_m_s: limits.max_vertical_m_s,
        });
        let headroom = Headroom::new(HEADROOM_CELL_M, HEADROOM_RANGE_M);
        Self {
            limits,
            config,
            map,
            headroom,
            filter,
            last_filter: FilterReport::default(),
        }
    }

    /// Takes the range sensors' newest samples seen from `state` into the local obstacle
    /// map; a sample already taken (same stamp) is skipped, so passing the latest of each
    /// every decision is fine.
    pub fn observe(
        &mut self,
        state: &EstState,
        scan: Option<&LidarScan>,
        forward: Option<&DepthImage>,
        down: Option<&DepthImage>,
        up: Option<&DepthImage>,
    ) {
        if let Some(s) = scan {
            self.map.observe_scan(s, state);
        }
        if let Some(d) = forward {
            self.map.observe_depth(DepthView::Forward, d, state);
            self.headroom
                .observe_forward(d, state, self.config.filter.camera_up_m);
        }
        let fs = self.config.filter;
        self.headroom.sweep(state, fs.centre_up_m, fs.radius_m);
        if let Some(d) = down {
            self.map.observe_depth(DepthView::Down, d, state);
        }
        if let Some(d) = up {
            self.map.observe_depth(DepthView::Up, d, state);
            self.headroom.observe_up(d, state, fs.ranger_up_m);
        }
    }

    /// The team-mates' latest reported states, for the map's returns from their bodies
    /// ([`LocalMap::set_movers`]); called before [`SafetyLayer::observe`].
    pub fn set_movers(&mut self, movers: &[policy::obs::MoverNed]) {
        self.map.set_movers(movers);
    }

    /// The local obstacle map.
    pub fn local_map(&self) -> &LocalMap {
        &self.map
    }

    /// What is known free overhead.
    pub fn headroom(&self) -> &Headroom {
        &self.headroom
    }

    /// The 3D filter (its disturbance estimate, for reports).
    pub fn filter(&self) -> &SafetyFilter {
        &self.filter
    }

    /// What the filter did at the last setpoint.
    pub fn last_filter(&self) -> FilterReport {
        self.last_filter
    }

    /// The 3D filter over a body-frame command (forward, right, down) of a vehicle in `state`;
    /// `climb` bounded by the seen headroom where the settings ask for it.
    fn filter_body(&mut self, v_frd: [f32; 3], state: &EstState, climb: Climb) -> ([f32; 3], bool) {
        let (s, c) = state.yaw_rad.sin_cos();
        let ned = [
            c * v_frd[0] - s * v_frd[1],
            s * v_frd[0] + c * v_frd[1],
            v_frd[2],
        ];
        let fs = self.config.filter;
        let headroom = (fs.seen_headroom && climb == Climb::IntoSeen).then(|| {
            self.headroom
                .top_over_m(state.pos_ned_m[0], state.pos_ned_m[1], fs.radius_m)
        });
        let (out, report) = self.filter.filter(ned, state, &self.map, headroom);
        self.last_filter = report;
        (
            [c * out[0] + s * out[1], -s * out[0] + c * out[1], out[2]],
            report.changed,
        )
    }

    /// Scales `action` to the limits and applies every rule, then the 3D filter;
    /// `floor_spread_m` is from the downward camera, `state` the estimate.
    pub fn apply(
        &mut self,
        action: Action,
        obs: &Observation,
        floor_spread_m: Option<f32>,
        state: &EstState,
    ) -> (SafeSetpoint, Interventions) {
        let vel_body_m_s = body_velocity(state);
        let a = action.clamped();
        let mut iv = Interventions::default();
        let mut fwd = a.vx * self.limits.max_forward_m_s;
        let mut right = 0.0;
        let mut yaw_rate = a.yaw_rate * self.limits.max_yaw_rate_rad_s;
        let mut vz_up = a.vz_up * self.limits.max_vertical_m_s;

        let range = obs.goal_range_m();
        if range < self.config.goal_slowdown_within_m && fwd > 0.0 {
            fwd *= (range / self.config.goal_slowdown_within_m).max(0.25);
            iv.slowed = true;
        }
        let (sector, nearest) = self.nearest_after_braking(obs, vel_body_m_s);
        if nearest < self.config.emergency_within_m {
            // Move straight away from the nearest return, lateral component included.
            let th = sector_angle(sector);
            let v = self.config.emergency_speed_m_s;
            fwd = -v * th.cos();
            right = -v * th.sin();
            yaw_rate = 0.0;
            iv.emergency = true;
        } else {
            // The autopilot flies the last command on for `link_loss_coast_s` when the link
            // drops (PX4: COM_OF_LOSS_T, then its failsafe), then brakes: keep every command
            // one it can coast on and stop from clear of the scan. It rotates into the local
            // frame when received, so the coast is a straight line even while yawing.
            let speed = (fwd * fwd + right * right).sqrt();
            let allowed = self.coast_speed_m_s(obs, [fwd, right]);
            if speed > allowed {
                let k = allowed / speed;
                fwd *= k;
                right *= k;
                iv.link_loss_limited = true;
            }
        }
        if floor_spread_m.is_some_and(|s| s > self.config.ledge_depth_spread_m) && vz_up < 0.0 {
            vz_up = 0.0;
            iv.ledge_hold = true;
        }
        let vmax = self.limits.max_vertical_m_s;
        if vz_up.abs() > vmax {
            vz_up = vz_up.clamp(-vmax, vmax);
            iv.vz_limited = true;
        }
        let (v, filtered) = self.filter_body([fwd, right, -vz_up], state, Climb::IntoSeen);
        iv.filtered = filtered;
        (
            SafeSetpoint {
                vel_body_frd_m_s: v,
                yaw_rate_rad_s: yaw_rate,
            },
            iv,
        )
    }
}

impl SafetyLayer {
    /// The offboard climb: up at the vertical limit to `target_up_m` above the floor below,
    /// holding `hold_ned_m` (north, east) by the estimate (gain 1/s, at most 0.3 m/s), with
    /// the emergency override as in flight. Returns the setpoint and whether the height is
    /// reached (within 0.1 m).
    pub fn climb(
        &mut self,
        state: &policy::obs::EstState,
        hold_ned_m: [f32; 2],
        target_up_m: f32,
        obs: &Observation,
    ) -> (SafeSetpoint, bool) {
        let up = state.height_above_floor_m.unwrap_or(-state.pos_ned_m[2]);
        // The take-off climb goes up into space no sensor saw, to the height the operator
        // chose (as the autopilot's own take-off would).
        self.vertical(
            state,
            hold_ned_m,
            target_up_m - up,
            up >= target_up_m - 0.1,
            obs,
            Climb::TakeOff,
        )
    }

    /// The offboard descent before the landing: down over `hold_ned_m` (north, east), held by
    /// the estimate as the climb is, to `target_up_m` above the floor (true when there),
    /// through the filter, which refuses a descent onto anything below.
    pub fn descend(
        &mut self,
        state: &policy::obs::EstState,
        hold_ned_m: [f32; 2],
        target_up_m: f32,
        obs: &Observation,
    ) -> (SafeSetpoint, bool) {
        let up = state.height_above_floor_m.unwrap_or(-state.pos_ned_m[2]);
        self.vertical(
            state,
            hold_ned_m,
            target_up_m - up,
            up <= target_up_m + 0.05,
            obs,
            Climb::IntoSeen,
        )
    }

    /// The climb's and the descent's setpoint: `to_go_up_m` up (negative: down) at the vertical
    /// limit, slowing over its last 0.2 m, holding `hold_ned_m`; level once `done`.
    fn vertical(
        &mut self,
        state: &policy::obs::EstState,
        hold_ned_m: [f32; 2],
        to_go_up_m: f32,
        done: bool,
        obs: &Observation,
        climb: Climb,
    ) -> (SafeSetpoint, bool) {
        let [fwd, right] = self.hold_horizontal(state, hold_ned_m, obs);
        let vz_up = if done {
            0.0
        } else {
            to_go_up_m.signum() * self.limits.max_vertical_m_s.min(to_go_up_m.abs() + 0.1)
        };
        let (v, _) = self.filter_body([fwd, right, -vz_up], state, climb);
        (
            SafeSetpoint {
                vel_body_frd_m_s: v,
                yaw_rate_rad_s: 0.0,
            },
            done,
        )
    }

    /// Where to descend for the autopilot's landing near the pad `pad_ned_m` (north, east):
    /// the pad, moved away from the scan's returns (`obs`, taken where `state` is) until each
    /// is the sphere, the margin and AUTO.LAND's drift away, by at most
    /// [`LANDING_SHIFT_MAX_M`]. A pad 0.70 m from a wall face on PX4 SIH: the descent held it,
    /// then AUTO.LAND drifted into the wall (docs/px4.md). In a corridor the walls push alike
    /// and the point stays between them.
    pub fn landing_point(
        &self,
        state: &policy::obs::EstState,
        pad_ned_m: [f32; 2],
        obs: &Observation,
    ) -> [f32; 2] {
        let f = &self.config.filter;
        let room = f.radius_m + f.margin_m + AUTOLAND_DRIFT_M;
        if !(state.pos_ned_m.iter().all(|x| x.is_finite()) && state.yaw_rad.is_finite()) {
            return pad_ned_m;
        }
        let (s, c) = state.yaw_rad.sin_cos();
        let [pn, pe, _] = state.pos_ned_m;
        let mut p = pad_ned_m;
        for _ in 0..30 {
            // The mean of the intrusions into the room, each away from its return: it never
            // steps past the deepest, and opposite walls cancel.
            let (mut push, mut k) = ([0.0f32; 2], 0u32);
            for (i, &r) in obs.scan_m.iter().enumerate() {
                if !(r.is_finite() && r > 0.0) {
                    continue;
                }
                let th = sector_angle(i);
                let (bf, br) = (r * th.cos(), r * th.sin());
                let q = [pn + c * bf - s * br, pe + s * bf + c * br];
                let d = [p[0] - q[0], p[1] - q[1]];
                let dist = d[0].hypot(d[1]);
                if dist < room && dist > 1e-3 {
                    let w = room - dist;
                    push[0] += w * d[0] / dist;
                    push[1] += w * d[1] / dist;
                    k += 1;
                }
            }
            if k == 0 {
                break;
            }
            let step = [push[0] / k as f32, push[1] / k as f32];
            if step[0].hypot(step[1]) < 1e-3 {
                break;
            }
            p = [p[0] + step[0], p[1] + step[1]];
            let off = [p[0] - pad_ned_m[0], p[1] - pad_ned_m[1]];
            let shift = off[0].hypot(off[1]);
            if shift > LANDING_SHIFT_MAX_M {
                p = [
                    pad_ned_m[0] + off[0] * LANDING_SHIFT_MAX_M / shift,
                    pad_ned_m[1] + off[1] * LANDING_SHIFT_MAX_M / shift,
                ];
            }
        }
        p
    }

    /// Hovering at a point: holds `hold_ned_m` (north, east) by the estimate as the climb
    /// does, at constant height, with the emergency override. A zero velocity would leave the
    /// vehicle where it coasted to, and the autopilot lands where the vehicle is when told.
    pub fn hold(
        &mut self,
        state: &policy::obs::EstState,
        hold_ned_m: [f32; 2],
        obs: &Observation,
    ) -> SafeSetpoint {
        let [fwd, right] = self.hold_horizontal(state, hold_ned_m, obs);
        let (v, _) = self.filter_body([fwd, right, 0.0], state, Climb::IntoSeen);
        SafeSetpoint {
            vel_body_frd_m_s: v,
            yaw_rate_rad_s: 0.0,
        }
    }

    /// Horizontal command (forward, right) towards `hold_ned_m` (gain 1/s, at most 0.3 m/s),
    /// or straight away from the nearest return inside the emergency range, m/s.
    fn hold_horizontal(
        &self,
        state: &policy::obs::EstState,
        hold_ned_m: [f32; 2],
        obs: &Observation,
    ) -> [f32; 2] {
        const HOLD_GAIN_PER_S: f32 = 1.0;
        const HOLD_MAX_M_S: f32 = 0.3;
        let en = [
            (hold_ned_m[0] - state.pos_ned_m[0]) * HOLD_GAIN_PER_S,
            (hold_ned_m[1] - state.pos_ned_m[1]) * HOLD_GAIN_PER_S,
        ];
        let n = (en[0] * en[0] + en[1] * en[1]).sqrt();
        let k = if n > HOLD_MAX_M_S {
            HOLD_MAX_M_S / n
        } else {
            1.0
        };
        let (s, c) = state.yaw_rad.sin_cos();
        let (sector, nearest) = self.nearest_after_braking(obs, body_velocity(state));
        if nearest < self.config.emergency_within_m {
            let th = sector_angle(sector);
            let v = self.config.emergency_speed_m_s;
            return [-v * th.cos(), -v * th.sin()];
        }
        [k * (c * en[0] + s * en[1]), k * (-s * en[0] + c * en[1])]
    }

    /// The fastest horizontal speed along `dir_body` (forward, right; any length) from which a
    /// coast of `link_loss_coast_s` and a failsafe stop end with the centre still
    /// `link_loss_clearance_m` from every scan return, m/s.
    fn coast_speed_m_s(&self, obs: &Observation, dir_body: [f32; 2]) -> f32 {
        let n = (dir_body[0] * dir_body[0] + dir_body[1] * dir_body[1]).sqrt();
        if !(n.is_finite() && n > 1e-6) {
            return f32::INFINITY;
        }
        let u = [dir_body[0] / n, dir_body[1] / n];
        let r_stop = self.config.link_loss_clearance_m;
        // Free path: how far the centre moves along `u` before it comes within r_stop of a
        // return (each sector's return is a point at the sector's centre angle).
        let free_m = obs
            .scan_m
            .iter()
            .enumerate()
            .filter_map(|(i, &r)| {
                let th = sector_angle(i);
                let (qf, qr) = (r * th.cos(), r * th.sin());
                let along = qf * u[0] + qr * u[1];
                let lateral = (qf * u[1] - qr * u[0]).abs();
                (along > 0.0 && lateral < r_stop)
                    .then(|| along - (r_stop * r_stop - lateral * lateral).sqrt())
            })
            .fold(f32::INFINITY, f32::min)
            .max(0.0);
        // v t + v^2 / (2 a) = free: the speed that just stops in time.
        let t = self.config.link_loss_coast_s;
        let a = self.config.failsafe_decel_m_s2;
        a * ((t * t + 2.0 * free_m / a).sqrt() - t)
    }

    /// The scan sector closest once the vehicle has braked: each range shortened by the speed
    /// towards it times `braking_time_s`. A vehicle sliding sideways into a wall (PX4 SIH lags
    /// its velocity command by about half a second) is caught before the wall is within reach,
    /// not after; one at rest sees the plain nearest range.
    fn nearest_after_braking(&self, obs: &Observation, vel_body_m_s: [f32; 2]) -> (usize, f32) {
        let [vf, vr] = vel_body_m_s;
        let vel_ok = vf.is_finite() && vr.is_finite();
        let t = self.config.braking_time_s;
        obs.scan_m
            .iter()
            .enumerate()
            .map(|(i, &r)| {
                let th = sector_angle(i);
                let towards = if vel_ok {
                    (vf * th.cos() + vr * th.sin()).max(0.0)
                } else {
                    0.0
                };
                (i, r - towards * t)
            })
            .fold((0, f32::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer() -> SafetyLayer {
        SafetyLayer::new(
            Limits {
                max_forward_m_s: 1.0,
                max_yaw_rate_rad_s: 1.0,
                max_vertical_m_s: 0.3,
            },
            SafetyConfig {
                emergency_within_m: 0.6,
                emergency_speed_m_s: 0.2,
                goal_slowdown_within_m: 1.5,
                ledge_depth_spread_m: 0.3,
                braking_time_s: 0.5,
                link_loss_coast_s: 1.5,
                link_loss_clearance_m: 0.5,
                failsafe_decel_m_s2: 2.0,
                filter: Default::default(),
            },
        )
    }

    /// A scan of straight walls, each at (direction from the body's forward, radians, clockwise;
    /// distance, metres); open (6 m) elsewhere.
    fn walls(walls: &[(f32, f32)]) -> Observation {
        let mut obs = Observation::default();
        for (i, r) in obs.scan_m.iter_mut().enumerate() {
            let th = sector_angle(i);
            for &(dir, d) in walls {
                let cos = (th - dir).cos();
                if cos > 0.2 {
                    *r = r.min(d / cos);
                }
            }
        }
        obs
    }

    #[test]
    fn the_landing_point_leaves_room_for_the_autopilots_drift() {
        let l = layer();
        let room = 0.4 + 0.15 + AUTOLAND_DRIFT_M;
        // Over the pad, facing east (yaw 90 degrees): a wall 0.70 m north, on the left.
        let state = EstState {
            pos_ned_m: [0.0, 0.0, -0.5],
            yaw_rad: std::f32::consts::FRAC_PI_2,
            ..EstState::default()
        };
        let obs = walls(&[(-std::f32::consts::FRAC_PI_2, 0.7)]);
        let p = l.landing_point(&state, [0.0, 0.0], &obs);
        assert!(
            (p[0] + (room - 0.7)).abs() < 0.03 && p[1].abs() < 0.03,
            "south by {}: {p:?}",
            room - 0.7
        );
        // In the open: the pad.
        assert_eq!(
            l.landing_point(&state, [1.0, 2.0], &Observation::default()),
            [1.0, 2.0]
        );
        // A corridor 1.6 m wide (walls east and west): between them, where it was.
        let p = l.landing_point(
            &state,
            [0.0, 0.0],
            &walls(&[(0.0, 0.8), (std::f32::consts::PI, 0.8)]),
        );
        assert!(p[0].abs() < 0.03 && p[1].abs() < 0.03, "{p:?}");
        // A corner (walls north and east): away from both, at most 0.5 m from the pad.
        let p = l.landing_point(
            &state,
            [0.0, 0.0],
            &walls(&[(-std::f32::consts::FRAC_PI_2, 0.5), (0.0, 0.5)]),
        );
        assert!(
            p[0] < -0.2 && p[1] < -0.2 && p[0].hypot(p[1]) <= LANDING_SHIFT_MAX_M + 1e-4,
            "{p:?}"
        );
        // A bad estimate: the pad.
        let mut bad = state;
        bad.yaw_rad = f32::NAN;
        assert_eq!(l.landing_point(&bad, [0.5, 0.5], &obs), [0.5, 0.5]);
    }

    /// An estimate at rest facing north, moving (forward, right) at `vf`, `vr` m/s.
    fn moving(vf: f32, vr: f32) -> EstState {
        EstState {
            pos_ned_m: [0.0, 0.0, -1.5],
            vel_ned_m_s: [vf, vr, 0.0],
            ..EstState::default()
        }
    }

    /// 2.5 m south of [`moving`]'s position, facing north.
    fn from_behind() -> EstState {
        EstState {
            pos_ned_m: [-2.5, 0.0, -1.5],
            ..EstState::default()
        }
    }

    /// A forward image (64 x 48, 87 x 58 degrees) with no return in range: open space.
    fn open_view() -> DepthImage {
        DepthImage {
            header: perception::samples::SampleHeader {
                stamp_ns: 1,
                seq: 0,
            },
            width: 64,
            height: 48,
            fx: 32.0 / 43.5f32.to_radians().tan(),
            fy: 24.0 / 29.0f32.to_radians().tan(),
            cx: 31.5,
            cy: 23.5,
            ..DepthImage::default()
        }
    }

    #[test]
    fn a_climb_goes_only_into_space_seen_or_flown_except_the_take_off() {
        let o = far_goal();
        let up = Action {
            vx: 0.0,
            yaw_rate: 0.0,
            vz_up: 1.0,
        };
        // Nothing seen overhead: no climb (the vehicle's own space is all that is known).
        let mut l = SafetyLayer::new(
            layer().limits,
            SafetyConfig {
                filter: crate::config::FilterSettings {
                    seen_headroom: true,
                    ..Default::default()
                },
                ..layer().config
            },
        );
        l.observe(&moving(0.0, 0.0), None, None, None, None);
        let (sp, iv) = l.apply(up, &o, None, &moving(0.0, 0.0));
        assert!(iv.filtered);
        assert!(sp.vel_body_frd_m_s()[2].abs() < 1e-3, "{sp:?}");
        // The take-off climb is the operator's: it goes up.
        let (sp, _) = l.climb(&moving(0.0, 0.0), [0.0, 0.0], 3.0, &o);
        assert!(sp.vel_body_frd_m_s()[2] < -0.29, "{sp:?}");
        // Seen from behind, the space over the vehicle is open: the climb is free.
        l.observe(&from_behind(), None, Some(&open_view()), None, None);
        let (sp, _) = l.apply(up, &o, None, &moving(0.0, 0.0));
        assert!(sp.vel_body_frd_m_s()[2] < -0.29, "{sp:?}");
        // Off in the settings: the map's points alone bound the climb.
        let mut off = SafetyLayer::new(
            l.limits,
            SafetyConfig {
                filter: crate::config::FilterSettings {
                    seen_headroom: false,
                    ..Default::default()
                },
                ..l.config
            },
        );
        let (sp, _) = off.apply(up, &o, None, &moving(0.0, 0.0));
        assert!(sp.vel_body_frd_m_s()[2] < -0.29, "{sp:?}");
    }

    use super::headroom::tests::ranger;

    #[test]
    fn the_upward_ranger_opens_a_climb_in_place_and_stops_one_under_a_ceiling() {
        let o = far_goal();
        let up = Action {
            vx: 0.0,
            yaw_rate: 0.0,
            vz_up: 1.0,
        };
        let layer_with_rule = || {
            SafetyLayer::new(
                layer().limits,
                SafetyConfig {
                    filter: crate::config::FilterSettings {
                        seen_headroom: true,
                        ..Default::default()
                    },
                    ..layer().config
                },
            )
        };
        // Nothing overhead within the ranger's 4 m: the climb in place is free.
        let mut l = layer_with_rule();
        l.observe(&moving(0.0, 0.0), None, None, None, Some(&ranger(0, 1)));
        let (sp, _) = l.apply(up, &o, None, &moving(0.0, 0.0));
        assert!(sp.vel_body_frd_m_s()[2] < -0.29, "{sp:?}");
        // A ceiling 0.75 m above the ranger (0.2 m above the feet, under a sphere whose top
        // is 0.8 m up): 0.15 m to the sphere's top, the margin: no climb.
        let mut l = layer_with_rule();
        for t in 1..4 {
            l.observe(&moving(0.0, 0.0), None, None, None, Some(&ranger(750, t)));
        }
        let (sp, iv) = l.apply(up, &o, None, &moving(0.0, 0.0));
        assert!(iv.filtered);
        assert!(sp.vel_body_frd_m_s()[2] > -0.05, "{sp:?}");
        // Without the seen-headroom rule the ceiling's points stop it as well.
        let mut off = SafetyLayer::new(
            layer().limits,
            SafetyConfig {
                filter: crate::config::FilterSettings {
                    seen_headroom: false,
                    ..Default::default()
                },
                ..layer().config
            },
        );
        for t in 1..4 {
            off.observe(&moving(0.0, 0.0), None, None, None, Some(&ranger(750, t)));
        }
        let (sp, _) = off.apply(up, &o, None, &moving(0.0, 0.0));
        assert!(sp.vel_body_frd_m_s()[2] > -0.05, "{sp:?}");
    }

    fn far_goal() -> Observation {
        let mut o = Observation::default();
        o.state[0] = 10.0;
        o
    }

    #[test]
    fn emergency_override_moves_away_from_the_nearest_sector() {
        let mut o = far_goal();
        o.scan_m[18] = 0.5; // right
        let (sp, iv) = layer().apply(
            Action {
                vx: 1.0,
                yaw_rate: 0.5,
                vz_up: 0.0,
            },
            &o,
            None,
            &moving(0.0, 0.0),
        );
        assert!(iv.emergency);
        let v = sp.vel_body_frd_m_s();
        assert!(v[0].abs() < 1e-6 && (v[1] + 0.2).abs() < 1e-6, "{v:?}");
    }

    #[test]
    fn sliding_towards_a_wall_triggers_the_override_before_the_wall_is_near() {
        let mut o = far_goal();
        o.scan_m[18] = 0.9; // a wall 0.9 m to the right
        let cmd = Action {
            vx: 1.0,
            yaw_rate: 0.0,
            vz_up: 0.0,
        };
        let (_, at_rest) = layer().apply(cmd, &o, None, &moving(0.0, 0.0));
        assert!(!at_rest.emergency, "0.9 m away and still: no override");
        let (_, along) = layer().apply(cmd, &o, None, &moving(1.0, 0.0));
        assert!(!along.emergency, "flying along the wall: no override");
        // Sliding right at 0.8 m/s: 0.9 - 0.4 = 0.5 m after braking, inside 0.6 m.
        let (sp, sliding) = layer().apply(cmd, &o, None, &moving(0.0, 0.8));
        assert!(sliding.emergency);
        assert!(sp.vel_body_frd_m_s()[1] < -0.19, "escape to the left");
        let (_, bad) = layer().apply(cmd, &o, None, &moving(f32::NAN, 0.8));
        assert!(
            !bad.emergency,
            "an unknown velocity falls back to the plain range"
        );
    }

    #[test]
    fn climb_holds_the_start_point_and_stops_at_the_height() {
        let o = far_goal();
        let state = policy::obs::EstState {
            pos_ned_m: [1.0, 1.2, -0.5],
            yaw_rad: std::f32::consts::FRAC_PI_2, // facing east
            height_above_floor_m: Some(0.5),
            ..Default::default()
        };
        let (sp, done) = layer().climb(&state, [1.0, 1.0], 1.5, &o);
        assert!(!done);
        let v = sp.vel_body_frd_m_s();
        // 0.2 m east of the hold point, facing east: back up at 0.2 m/s; climb at the limit.
        assert!((v[0] + 0.2).abs() < 1e-5 && v[1].abs() < 1e-5, "{v:?}");
        assert!((v[2] + 0.3).abs() < 1e-6, "{v:?}");
        let high = policy::obs::EstState {
            height_above_floor_m: Some(1.45),
            ..state
        };
        let (sp, done) = layer().climb(&high, [1.0, 1.2], 1.5, &o);
        assert!(done && sp.vel_body_frd_m_s()[2] == 0.0);
    }

    #[test]
    fn the_descent_holds_the_pad_stops_over_the_floor_and_not_onto_a_ledge() {
        let o = far_goal();
        let state = policy::obs::EstState {
            pos_ned_m: [1.0, 1.2, -1.5],
            yaw_rad: std::f32::consts::FRAC_PI_2, // facing east
            height_above_floor_m: Some(1.5),
            ..Default::default()
        };
        let (sp, done) = layer().descend(&state, [1.0, 1.0], 0.25, &o);
        assert!(!done);
        let v = sp.vel_body_frd_m_s();
        // 0.2 m east of the pad, facing east: back at 0.2 m/s; down at the limit.
        assert!((v[0] + 0.2).abs() < 1e-5 && v[1].abs() < 1e-5, "{v:?}");
        assert!((v[2] - 0.3).abs() < 1e-6, "{v:?}");
        let low = policy::obs::EstState {
            pos_ned_m: [1.0, 1.0, -0.28],
            height_above_floor_m: Some(0.28),
            ..state
        };
        let (sp, done) = layer().descend(&low, [1.0, 1.0], 0.25, &o);
        assert!(done && sp.vel_body_frd_m_s()[2] == 0.0, "{sp:?}");
        // A ledge under the sphere, the margin (0.15 m) below the feet: the filter refuses
        // the descent (0.3 m below, it slows it to what stops in time).
        let mut l = layer();
        for dn in [-0.3f32, -0.15, 0.0, 0.15, 0.3] {
            for de in [-0.3f32, -0.15, 0.0, 0.15, 0.3] {
                l.map.insert_confirmed([1.0 + dn, 1.0 + de, -1.35], 1);
            }
        }
        let over = policy::obs::EstState {
            pos_ned_m: [1.0, 1.0, -1.5],
            ..state
        };
        let (sp, done) = l.descend(&over, [1.0, 1.0], 0.25, &o);
        assert!(!done);
        assert!(sp.vel_body_frd_m_s()[2] < 0.05, "{sp:?}");
    }

    #[test]
    fn hold_flies_back_to_the_point_at_most_0_3_m_s_and_yields_to_the_override() {
        let o = far_goal();
        let state = policy::obs::EstState {
            pos_ned_m: [1.0, 2.0, -1.5],
            yaw_rad: 0.0, // facing north
            ..Default::default()
        };
        // The point 1 m north: forward at the hold's cap, level.
        let v = layer().hold(&state, [2.0, 2.0], &o).vel_body_frd_m_s();
        assert!(
            (v[0] - 0.3).abs() < 1e-5 && v[1].abs() < 1e-5 && v[2] == 0.0,
            "{v:?}"
        );
        // 0.05 m west of it: right at 0.05 m/s.
        let v = layer().hold(&state, [1.0, 2.05], &o).vel_body_frd_m_s();
        assert!(v[0].abs() < 1e-5 && (v[1] - 0.05).abs() < 1e-5, "{v:?}");
        // A return 0.5 m to the right: away from it, whatever the point.
        let mut near = far_goal();
        near.scan_m[18] = 0.5;
        let v = layer().hold(&state, [1.0, 3.0], &near).vel_body_frd_m_s();
        assert!(v[1] < -0.19, "{v:?}");
    }

    #[test]
    fn ledge_spread_sees_a_step_but_not_outliers_or_a_wall_at_the_edge() {
        let image = |f: &dyn Fn(usize, usize) -> u16| {
            let mut d = DepthImage {
                width: 32,
                height: 24,
                ..DepthImage::default()
            };
            for r in 0..24 {
                for c in 0..32 {
                    // Every 37th pixel is wild.
                    let wild = (r * 32 + c) % 37 == 0;
                    d.depth_mm[r * 32 + c] = if wild { 300 } else { f(r, c) };
                }
            }
            d
        };
        // A wall across the outer columns, flat floor elsewhere.
        let wall = image(&|_, c| if c >= 29 { 900 } else { 2000 });
        assert!(floor_spread_m(&wall).expect("spread") < 0.05);
        // A platform edge under the middle of the view.
        let ledge = image(&|_, c| if c < 14 { 1000 } else { 2000 });
        assert!((floor_spread_m(&ledge).expect("spread") - 1.0).abs() < 0.01);
    }

    #[test]
    fn vertical_limit_and_ledge() {
        let o = far_goal();
        let (sp, iv) = layer().apply(
            Action {
                vx: 0.0,
                yaw_rate: 0.0,
                vz_up: -1.0,
            },
            &o,
            Some(1.0),
            &moving(0.0, 0.0),
        );
        assert!(iv.ledge_hold);
        assert_eq!(sp.vel_body_frd_m_s()[2], 0.0);
        // The camera saw open space ahead from 2.5 m behind: the climb is the limit's alone.
        let mut l = layer();
        l.observe(&from_behind(), None, Some(&open_view()), None, None);
        let (sp, _) = l.apply(
            Action {
                vx: 0.0,
                yaw_rate: 0.0,
                vz_up: 5.0,
            },
            &o,
            None,
            &moving(0.0, 0.0),
        );
        assert!((sp.vel_body_frd_m_s()[2] + 0.3).abs() < 1e-6);
        let (sp, _) = layer().apply(
            Action {
                vx: f32::NAN,
                yaw_rate: 0.0,
                vz_up: 0.0,
            },
            &o,
            None,
            &moving(0.0, 0.0),
        );
        assert_eq!(sp, SafeSetpoint::HOVER);
    }

    #[test]
    fn slows_near_the_goal() {
        let mut o = far_goal();
        o.state[0] = 0.75;
        let (sp, iv) = layer().apply(
            Action {
                vx: 1.0,
                yaw_rate: 0.0,
                vz_up: 0.0,
            },
            &o,
            None,
            &moving(0.0, 0.0),
        );
        assert!(iv.slowed && (sp.vel_body_frd_m_s()[0] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn a_command_that_could_not_stop_after_a_link_loss_is_slowed() {
        let cmd = Action {
            vx: 1.0,
            yaw_rate: 0.0,
            vz_up: 0.0,
        };
        // A wall 1.5 m ahead: 1.0 m of free path at 0.5 m clearance; 1.5 s coast at 2 m/s^2
        // allows 2 * (sqrt(2.25 + 1) - 1.5) = 0.606 m/s.
        let mut o = far_goal();
        o.scan_m[0] = 1.5;
        let (sp, iv) = layer().apply(cmd, &o, None, &moving(0.0, 0.0));
        assert!(iv.link_loss_limited && !iv.emergency, "{iv:?}");
        let v = sp.vel_body_frd_m_s()[0];
        assert!((v - 0.606).abs() < 0.01, "{v}");
        // The same wall beside the path (a corridor 1.2 m wide) does not slow the command.
        let mut o = far_goal();
        o.scan_m[18] = 0.6;
        o.scan_m[54] = 0.6;
        let (sp, iv) = layer().apply(cmd, &o, None, &moving(0.0, 0.0));
        assert!(!iv.link_loss_limited, "{iv:?}");
        assert!((sp.vel_body_frd_m_s()[0] - 1.0).abs() < 1e-6);
    }
}
