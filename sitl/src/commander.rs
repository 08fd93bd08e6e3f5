//! PX4-like commander and position controller: arming, flight modes, offboard rules, failsafes.
//!
//! A pure state machine: time comes in as an argument, events go out into a caller's buffer.

use crate::params::{OffboardLossAction, Params};
use crate::vehicle::{wrap_pi, Actuation, CrashCause, StepEvent, VehicleState};
use mavlink::dialects::common::MavResult;
use mavlink_bridge::px4::Px4Mode;
use nalgebra::Vector3;

/// Position-loop gain, 1/s.
const POS_GAIN_XY: f64 = 1.0;
/// Vertical position-loop gain, 1/s.
const POS_GAIN_Z: f64 = 1.5;
/// Yaw-angle loop gain, 1/s.
const YAW_GAIN: f64 = 2.0;
/// Yaw-rate limit of the position controller, rad/s.
const MAX_YAW_RATE_RAD_S: f64 = 1.5;
/// Take-off is complete within this distance of the target height.
const TAKEOFF_DONE_TOL_M: f64 = 0.1;
/// Battery level below which arming is refused, fraction.
const MIN_ARMING_BATTERY: f64 = 0.15;

/// PX4 flight modes this stand-in flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    /// POSCTL: holds position (no RC here).
    Position,
    /// AUTO.TAKEOFF.
    Takeoff,
    /// AUTO.LOITER ("Hold").
    Hold,
    /// AUTO.LAND.
    Land,
    /// OFFBOARD.
    Offboard,
}

impl FlightMode {
    /// The PX4 mode this is.
    pub fn px4(self) -> Px4Mode {
        match self {
            FlightMode::Position => Px4Mode::Position,
            FlightMode::Takeoff => Px4Mode::Takeoff,
            FlightMode::Hold => Px4Mode::Hold,
            FlightMode::Land => Px4Mode::Land,
            FlightMode::Offboard => Px4Mode::Offboard,
        }
    }

    /// The mode this stand-in flies for a PX4 mode, if it flies it.
    pub fn from_px4(mode: Px4Mode) -> Option<Self> {
        Some(match mode {
            Px4Mode::Position => FlightMode::Position,
            Px4Mode::Takeoff => FlightMode::Takeoff,
            Px4Mode::Hold => FlightMode::Hold,
            Px4Mode::Land => FlightMode::Land,
            Px4Mode::Offboard => FlightMode::Offboard,
            _ => return None,
        })
    }

    /// PX4's custom_mode encoding for HEARTBEAT.
    pub fn custom_mode(self) -> u32 {
        self.px4().custom_mode()
    }

    /// The mode for a HEARTBEAT custom_mode value.
    pub fn from_custom_mode(custom_mode: u32) -> Option<Self> {
        Px4Mode::from_custom_mode(custom_mode).and_then(Self::from_px4)
    }

    /// PX4's display name.
    pub fn name(self) -> &'static str {
        self.px4().name()
    }
}

/// MAV_LANDED_STATE as PX4 reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandedState {
    /// On the ground.
    OnGround,
    /// Climbing in take-off mode.
    Takeoff,
    /// Flying.
    InAir,
    /// Descending in land mode.
    Landing,
}

/// One offboard setpoint, already in local NED; `None` axes are ignored (type_mask bits).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Setpoint {
    /// Position target, local NED, metres.
    pub pos_ned_m: [Option<f64>; 3],
    /// Velocity target or feed-forward, local NED, m/s.
    pub vel_ned_m_s: [Option<f64>; 3],
    /// Heading target, radians.
    pub yaw_rad: Option<f64>,
    /// Yaw-rate target, rad/s.
    pub yaw_rate_rad_s: Option<f64>,
}

/// A refused command: the MAV_RESULT PX4 would answer and the STATUSTEXT it would print.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    /// Result for COMMAND_ACK.
    pub result: MavResult,
    /// Reason, for STATUSTEXT.
    pub text: String,
}

fn refuse(result: MavResult, text: impl Into<String>) -> Refusal {
    Refusal {
        result,
        text: text.into(),
    }
}

/// Something the commander did that a ground station should hear about.
#[derive(Debug, Clone, PartialEq)]
pub enum CommanderEvent {
    /// The flight mode changed.
    ModeChanged(FlightMode),
    /// The vehicle armed.
    Armed,
    /// The vehicle disarmed, with the reason.
    Disarmed(&'static str),
    /// The vehicle crashed.
    Crashed(CrashCause),
    /// Offboard setpoints stopped; the vehicle holds.
    OffboardLost,
    /// The failsafe action after the hold delay started.
    FailsafeAction(OffboardLossAction),
    /// Home was set (at arming).
    HomeSet,
}

/// Offboard stream bookkeeping: PX4 v1.16 counts the stream as live while the last setpoint is
/// younger than `COM_OF_LOSS_T` (measured: MAVSDK's one setpoint and `offboard.start()` half a
/// second later is accepted).
#[derive(Debug, Clone, Default)]
struct Stream {
    last: Option<(f64, Setpoint)>,
}

impl Stream {
    fn push(&mut self, now_s: f64, sp: Setpoint) {
        self.last = Some((now_s, sp));
    }

    fn age_s(&self, now_s: f64) -> Option<f64> {
        self.last.as_ref().map(|(t, _)| now_s - t)
    }

    /// A setpoint arrived within `timeout_s`.
    fn live(&self, now_s: f64, timeout_s: f64) -> bool {
        self.age_s(now_s).is_some_and(|age| age <= timeout_s)
    }
}

/// The commander: PX4's flight-mode and arming logic plus a position controller.
#[derive(Debug, Clone)]
pub struct Commander {
    /// Parameters (PARAM_SET writes here).
    pub params: Params,
    armed: bool,
    mode: FlightMode,
    crashed: Option<CrashCause>,
    armed_at_s: f64,
    took_off_since_arming: bool,
    touched_down_at_s: Option<f64>,
    hold_pos_ned_m: Vector3<f64>,
    hold_yaw_rad: f64,
    takeoff_target_z_ned_m: f64,
    /// Height above home the next take-off climbs to (NAV_TAKEOFF param7 or MIS_TAKEOFF_ALT).
    takeoff_height_m: f64,
    stream: Stream,
    /// Set while holding after offboard loss, with the time the hold started.
    failsafe_hold_since_s: Option<f64>,
    home_ned_m: Vector3<f64>,
    home_yaw_rad: f64,
    /// Pre-arm checks pass from this time on (PX4's estimator settles after boot).
    ready_at_s: f64,
}

impl Commander {
    /// A disarmed commander in hold (PX4's default mode), home at the vehicle's position.
    pub fn new(params: Params, vehicle: &VehicleState) -> Self {
        let takeoff_height_m = f64::from(params.mis_takeoff_alt_m);
        Self {
            params,
            armed: false,
            mode: FlightMode::Hold,
            crashed: None,
            armed_at_s: 0.0,
            took_off_since_arming: false,
            touched_down_at_s: None,
            hold_pos_ned_m: vehicle.pos_ned_m,
            hold_yaw_rad: vehicle.yaw_rad,
            takeoff_target_z_ned_m: vehicle.pos_ned_m.z,
            takeoff_height_m,
            stream: Stream::default(),
            failsafe_hold_since_s: None,
            home_ned_m: vehicle.pos_ned_m,
            home_yaw_rad: vehicle.yaw_rad,
            ready_at_s: 0.0,
        }
    }

    /// The same commander whose pre-arm checks pass only from `ready_at_s` on: PX4 SIH
    /// reports the pre-arm and position bits healthy about 4 s after boot, and refuses to arm
    /// before (TEMPORARILY_REJECTED).
    pub fn ready_from(mut self, ready_at_s: f64) -> Self {
        self.ready_at_s = ready_at_s;
        self
    }

    /// True once the boot-time checks pass.
    pub fn booted(&self, now_s: f64) -> bool {
        now_s >= self.ready_at_s
    }

    /// True while armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Current flight mode.
    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    /// The crash that ended the flight, if any.
    pub fn crashed(&self) -> Option<&CrashCause> {
        self.crashed.as_ref()
    }

    /// Home position (set at arming), local NED, and heading.
    pub fn home(&self) -> (Vector3<f64>, f64) {
        (self.home_ned_m, self.home_yaw_rad)
    }

    /// True while a setpoint has arrived within `COM_OF_LOSS_T`, as OFFBOARD entry needs.
    pub fn offboard_stream_ready(&self, now_s: f64) -> bool {
        self.stream
            .live(now_s, f64::from(self.params.com_of_loss_t_s))
    }

    /// The latest offboard setpoint, if one was received.
    pub fn last_setpoint(&self) -> Option<&Setpoint> {
        self.stream.last.as_ref().map(|(_, sp)| sp)
    }

    /// MAV_LANDED_STATE for EXTENDED_SYS_STATE.
    pub fn landed_state(&self, vehicle: &VehicleState) -> LandedState {
        if vehicle.on_ground {
            LandedState::OnGround
        } else if self.mode == FlightMode::Takeoff && self.armed {
            LandedState::Takeoff
        } else if self.mode == FlightMode::Land && self.armed {
            LandedState::Landing
        } else {
            LandedState::InAir
        }
    }

    fn enter(
        &mut self,
        mode: FlightMode,
        vehicle: &VehicleState,
        events: &mut Vec<CommanderEvent>,
    ) {
        if matches!(
            mode,
            FlightMode::Hold | FlightMode::Position | FlightMode::Land
        ) {
            self.hold_pos_ned_m = vehicle.pos_ned_m;
            self.hold_yaw_rad = vehicle.yaw_rad;
        }
        if mode == FlightMode::Takeoff {
            self.hold_pos_ned_m = vehicle.pos_ned_m;
            self.hold_yaw_rad = vehicle.yaw_rad;
        }
        if self.mode != mode {
            self.mode = mode;
            events.push(CommanderEvent::ModeChanged(mode));
        }
    }

    /// Handles MAV_CMD_COMPONENT_ARM_DISARM with param1 = 1.
    ///
    /// # Errors
    /// A [`Refusal`] with PX4's result when a pre-arm check fails.
    pub fn arm(
        &mut self,
        now_s: f64,
        vehicle: &VehicleState,
        battery: f64,
        events: &mut Vec<CommanderEvent>,
    ) -> Result<(), Refusal> {
        if self.armed {
            return Ok(());
        }
        if self.crashed.is_some() {
            return Err(refuse(
                MavResult::MAV_RESULT_DENIED,
                "Arming denied: crash detected, restart the simulator",
            ));
        }
        if !vehicle.on_ground {
            return Err(refuse(
                MavResult::MAV_RESULT_DENIED,
                "Arming denied: not landed",
            ));
        }
        if !self.booted(now_s) {
            return Err(refuse(
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                "Arming denied: system not ready, estimator settling",
            ));
        }
        if battery < MIN_ARMING_BATTERY {
            return Err(refuse(
                MavResult::MAV_RESULT_DENIED,
                "Arming denied: low battery",
            ));
        }
        if self.mode == FlightMode::Offboard && !self.offboard_stream_ready(now_s) {
            return Err(refuse(
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                "Arming denied: no offboard signal",
            ));
        }
        self.armed = true;
        self.armed_at_s = now_s;
        self.took_off_since_arming = false;
        self.touched_down_at_s = None;
        self.home_ned_m = vehicle.pos_ned_m;
        self.home_yaw_rad = vehicle.yaw_rad;
        self.hold_pos_ned_m = vehicle.pos_ned_m;
        self.hold_yaw_rad = vehicle.yaw_rad;
        if self.mode == FlightMode::Takeoff {
            // A take-off asked for while disarmed starts now, from the new home.
            self.takeoff_target_z_ned_m = vehicle.pos_ned_m.z - self.takeoff_height_m;
        }
        events.push(CommanderEvent::Armed);
        events.push(CommanderEvent::HomeSet);
        Ok(())
    }

    /// Handles MAV_CMD_COMPONENT_ARM_DISARM with param1 = 0 (`force` for param2 = 21196).
    ///
    /// # Errors
    /// Refused in the air unless forced.
    pub fn disarm(
        &mut self,
        force: bool,
        vehicle: &VehicleState,
        events: &mut Vec<CommanderEvent>,
    ) -> Result<(), Refusal> {
        if !self.armed {
            return Ok(());
        }
        if !vehicle.on_ground && !force {
            return Err(refuse(
                MavResult::MAV_RESULT_DENIED,
                "Disarming denied: not landed",
            ));
        }
        self.do_disarm("commanded", events);
        Ok(())
    }

    fn do_disarm(&mut self, reason: &'static str, events: &mut Vec<CommanderEvent>) {
        self.armed = false;
        self.failsafe_hold_since_s = None;
        events.push(CommanderEvent::Disarmed(reason));
    }

    /// Handles MAV_CMD_DO_SET_MODE or a mode implied by another command.
    ///
    /// # Errors
    /// OFFBOARD while armed without a live stream is TEMPORARILY_REJECTED, as on PX4.
    pub fn set_mode(
        &mut self,
        mode: FlightMode,
        now_s: f64,
        vehicle: &VehicleState,
        events: &mut Vec<CommanderEvent>,
    ) -> Result<(), Refusal> {
        if self.crashed.is_some() {
            return Err(refuse(
                MavResult::MAV_RESULT_DENIED,
                "Mode change denied: crashed",
            ));
        }
        if mode == FlightMode::Offboard && self.armed && !self.offboard_stream_ready(now_s) {
            return Err(refuse(
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                "Switching to Offboard is currently not available",
            ));
        }
        if mode == FlightMode::Position && self.params.com_rc_in_mode == 4 {
            // PX4 v1.16 SIH with COM_RC_IN_MODE = 4, measured: POSCTL from a GCS is ACCEPTED,
            // then TEMPORARILY_REJECTED, and the vehicle stays in its mode.
            return Err(refuse(
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                "Switching to Position is currently not available: no manual control",
            ));
        }
        if mode == FlightMode::Takeoff {
            self.takeoff_height_m = f64::from(self.params.mis_takeoff_alt_m);
            self.takeoff_target_z_ned_m = vehicle.pos_ned_m.z - self.takeoff_height_m;
        }
        self.failsafe_hold_since_s = None;
        self.enter(mode, vehicle, events);
        Ok(())
    }

    /// Handles MAV_CMD_NAV_TAKEOFF; `height_m` above home, or MIS_TAKEOFF_ALT if `None`.
    ///
    /// # Errors
    /// Refused after a crash or when already flying.
    pub fn takeoff(
        &mut self,
        height_m: Option<f64>,
        now_s: f64,
        vehicle: &VehicleState,
        events: &mut Vec<CommanderEvent>,
    ) -> Result<(), Refusal> {
        if !vehicle.on_ground {
            return Err(refuse(
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                "Takeoff denied: already in air",
            ));
        }
        let h = height_m.unwrap_or(f64::from(self.params.mis_takeoff_alt_m));
        if !(0.3..=50.0).contains(&h) {
            return Err(refuse(
                MavResult::MAV_RESULT_DENIED,
                "Takeoff denied: height out of range",
            ));
        }
        self.set_mode(FlightMode::Takeoff, now_s, vehicle, events)?;
        self.takeoff_height_m = h;
        self.takeoff_target_z_ned_m = self.home_z_for_takeoff(vehicle) - h;
        Ok(())
    }

    fn home_z_for_takeoff(&self, vehicle: &VehicleState) -> f64 {
        // Height is relative to where the vehicle stands (home once armed).
        if self.armed {
            self.home_ned_m.z
        } else {
            vehicle.pos_ned_m.z
        }
    }

    /// Records an offboard setpoint received at `now_s`.
    pub fn offboard_setpoint(&mut self, now_s: f64, sp: Setpoint) {
        self.stream.push(now_s, sp);
    }

    /// Takes note of what the vehicle model reported for the last step.
    pub fn on_vehicle_event(
        &mut self,
        now_s: f64,
        event: &StepEvent,
        events: &mut Vec<CommanderEvent>,
    ) {
        match event {
            StepEvent::Crashed(cause) => {
                if self.crashed.is_none() {
                    self.crashed = Some(cause.clone());
                    events.push(CommanderEvent::Crashed(cause.clone()));
                    if self.armed {
                        self.do_disarm("crash", events);
                    }
                }
            }
            StepEvent::TouchedDown => self.touched_down_at_s = Some(now_s),
            StepEvent::LiftedOff => {
                self.took_off_since_arming = true;
                self.touched_down_at_s = None;
            }
            StepEvent::None => {}
        }
    }

    /// Runs the mode logic and position controller; returns what the motors do next step.
    pub fn step(
        &mut self,
        now_s: f64,
        vehicle: &VehicleState,
        events: &mut Vec<CommanderEvent>,
    ) -> Actuation {
        if !self.armed {
            return Actuation::MotorsOff;
        }
        self.auto_disarm(now_s, vehicle, events);
        self.offboard_failsafe(now_s, vehicle, events);
        if !self.armed {
            return Actuation::MotorsOff;
        }
        let (vel, yaw_rate) = match self.mode {
            FlightMode::Position | FlightMode::Hold => {
                if vehicle.on_ground {
                    (Vector3::zeros(), 0.0)
                } else {
                    self.track_position(
                        vehicle,
                        &self.hold_pos_ned_m,
                        None,
                        Some(self.hold_yaw_rad),
                    )
                }
            }
            FlightMode::Takeoff => {
                let target = Vector3::new(
                    self.hold_pos_ned_m.x,
                    self.hold_pos_ned_m.y,
                    self.takeoff_target_z_ned_m,
                );
                if (vehicle.pos_ned_m.z - target.z).abs() < TAKEOFF_DONE_TOL_M {
                    self.enter(FlightMode::Hold, vehicle, events);
                    self.hold_pos_ned_m = target;
                }
                let (mut v, r) =
                    self.track_position(vehicle, &target, None, Some(self.hold_yaw_rad));
                v.z = v.z.max(-f64::from(self.params.mpc_tko_speed_m_s));
                (v, r)
            }
            FlightMode::Land => {
                let mut target = self.hold_pos_ned_m;
                target.z = vehicle.pos_ned_m.z;
                let (mut v, r) =
                    self.track_position(vehicle, &target, None, Some(self.hold_yaw_rad));
                v.z = f64::from(self.params.mpc_land_speed_m_s);
                (v, r)
            }
            FlightMode::Offboard => match self.stream.last {
                Some((_, sp)) => self.track_setpoint(vehicle, &sp),
                None => (Vector3::zeros(), 0.0),
            },
        };
        Actuation::Track {
            vel_ned_m_s: vel,
            yaw_rate_rad_s: yaw_rate,
        }
    }

    fn auto_disarm(
        &mut self,
        now_s: f64,
        vehicle: &VehicleState,
        events: &mut Vec<CommanderEvent>,
    ) {
        if !vehicle.on_ground {
            return;
        }
        let land = f64::from(self.params.com_disarm_land_s);
        let prflt = f64::from(self.params.com_disarm_prflt_s);
        if let Some(t) = self.touched_down_at_s {
            if land > 0.0 && now_s - t >= land {
                self.do_disarm("landed", events);
                return;
            }
        }
        if !self.took_off_since_arming && prflt > 0.0 && now_s - self.armed_at_s >= prflt {
            self.do_disarm("no takeoff", events);
        }
    }

    fn offboard_failsafe(
        &mut self,
        now_s: f64,
        vehicle: &VehicleState,
        events: &mut Vec<CommanderEvent>,
    ) {
        if self.mode == FlightMode::Offboard {
            let timeout = f64::from(self.params.com_of_loss_t_s);
            let lost = self.stream.age_s(now_s).is_none_or(|age| age > timeout);
            if lost {
                events.push(CommanderEvent::OffboardLost);
                self.enter(FlightMode::Hold, vehicle, events);
                self.failsafe_hold_since_s = Some(now_s);
            }
        }
        if let Some(since) = self.failsafe_hold_since_s {
            if now_s - since >= f64::from(self.params.com_fail_act_t_s) {
                self.failsafe_hold_since_s = None;
                let action = self.params.offboard_loss_action();
                events.push(CommanderEvent::FailsafeAction(action));
                let mode = match action {
                    OffboardLossAction::Position => FlightMode::Position,
                    OffboardLossAction::Hold => FlightMode::Hold,
                    OffboardLossAction::Land | OffboardLossAction::ReturnToLaunch => {
                        FlightMode::Land
                    }
                };
                self.enter(mode, vehicle, events);
            }
        }
    }

    fn limit_velocity(&self, mut v: Vector3<f64>) -> Vector3<f64> {
        let vmax = f64::from(self.params.mpc_xy_vel_max_m_s);
        let vxy = (v.x * v.x + v.y * v.y).sqrt();
        if vxy > vmax {
            v.x *= vmax / vxy;
            v.y *= vmax / vxy;
        }
        v.z = v.z.clamp(
            -f64::from(self.params.mpc_z_vel_max_up_m_s),
            f64::from(self.params.mpc_z_vel_max_dn_m_s),
        );
        v
    }

    fn yaw_command(vehicle: &VehicleState, yaw: Option<f64>, yaw_rate: Option<f64>) -> f64 {
        match (yaw, yaw_rate) {
            (Some(y), _) => (YAW_GAIN * wrap_pi(y - vehicle.yaw_rad))
                .clamp(-MAX_YAW_RATE_RAD_S, MAX_YAW_RATE_RAD_S),
            (None, Some(r)) => r,
            (None, None) => 0.0,
        }
    }

    fn track_position(
        &self,
        vehicle: &VehicleState,
        target: &Vector3<f64>,
        ff: Option<Vector3<f64>>,
        yaw: Option<f64>,
    ) -> (Vector3<f64>, f64) {
        let e = target - vehicle.pos_ned_m;
        let v = Vector3::new(POS_GAIN_XY * e.x, POS_GAIN_XY * e.y, POS_GAIN_Z * e.z)
            + ff.unwrap_or_else(Vector3::zeros);
        (
            self.limit_velocity(v),
            Self::yaw_command(vehicle, yaw, None),
        )
    }

    fn track_setpoint(&self, vehicle: &VehicleState, sp: &Setpoint) -> (Vector3<f64>, f64) {
        let mut v = Vector3::zeros();
        for k in 0..3 {
            let gain = if k == 2 { POS_GAIN_Z } else { POS_GAIN_XY };
            let ff = sp.vel_ned_m_s[k].unwrap_or(0.0);
            v[k] = match sp.pos_ned_m[k] {
                Some(p) => gain * (p - vehicle.pos_ned_m[k]) + ff,
                None => ff,
            };
        }
        (
            self.limit_velocity(v),
            Self::yaw_command(vehicle, sp.yaw_rad, sp.yaw_rate_rad_s),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ground_state() -> VehicleState {
        VehicleState {
            pos_ned_m: Vector3::zeros(),
            vel_ned_m_s: Vector3::zeros(),
            accel_ned_m_s2: Vector3::zeros(),
            yaw_rad: 0.0,
            yaw_rate_rad_s: 0.0,
            on_ground: true,
        }
    }

    #[test]
    fn custom_mode_encoding_matches_px4() {
        assert_eq!(FlightMode::Offboard.custom_mode(), 0x0006_0000);
        assert_eq!(FlightMode::Hold.custom_mode(), 0x0304_0000);
        assert_eq!(FlightMode::Land.custom_mode(), 0x0604_0000);
        for m in [
            FlightMode::Position,
            FlightMode::Takeoff,
            FlightMode::Hold,
            FlightMode::Land,
            FlightMode::Offboard,
        ] {
            assert_eq!(FlightMode::from_custom_mode(m.custom_mode()), Some(m));
        }
    }

    #[test]
    fn position_mode_needs_stick_input() {
        let v = ground_state();
        let mut c = Commander::new(Params::default(), &v);
        let mut ev = Vec::new();
        let r = c.set_mode(FlightMode::Position, 0.0, &v, &mut ev);
        assert_eq!(
            r.expect_err("COM_RC_IN_MODE = 4").result,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        );
        let mut p = Params::default();
        p.set("COM_RC_IN_MODE", 0.0).expect("set");
        let mut c = Commander::new(p, &v);
        assert!(c.set_mode(FlightMode::Position, 0.0, &v, &mut ev).is_ok());
    }

    #[test]
    fn offboard_needs_a_setpoint_within_com_of_loss_t_when_armed() {
        let v = ground_state();
        let mut c = Commander::new(Params::default(), &v);
        let mut ev = Vec::new();
        c.arm(0.0, &v, 1.0, &mut ev).expect("arm");
        let r = c.set_mode(FlightMode::Offboard, 0.1, &v, &mut ev);
        assert_eq!(
            r.expect_err("no stream").result,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        );
        // One setpoint, and the switch half a second later: MAVSDK's sequence, accepted by PX4.
        c.offboard_setpoint(0.2, Setpoint::default());
        assert!(c.set_mode(FlightMode::Offboard, 0.7, &v, &mut ev).is_ok());
        c.set_mode(FlightMode::Hold, 0.8, &v, &mut ev)
            .expect("hold");
        // Older than COM_OF_LOSS_T (1 s): refused again.
        let r = c.set_mode(FlightMode::Offboard, 1.3, &v, &mut ev);
        assert!(r.is_err());
    }

    #[test]
    fn offboard_loss_holds_then_lands() {
        let mut v = ground_state();
        let mut c = Commander::new(Params::default(), &v);
        let mut ev = Vec::new();
        c.arm(0.0, &v, 1.0, &mut ev).expect("arm");
        for i in 0..20 {
            c.offboard_setpoint(f64::from(i) * 0.1, Setpoint::default());
        }
        c.set_mode(FlightMode::Offboard, 1.9, &v, &mut ev)
            .expect("offboard");
        v.on_ground = false;
        v.pos_ned_m.z = -1.5;
        c.on_vehicle_event(2.0, &StepEvent::LiftedOff, &mut ev);
        ev.clear();
        // Last setpoint at 1.9 s; COM_OF_LOSS_T = 1 s.
        c.step(2.8, &v, &mut ev);
        assert_eq!(c.mode(), FlightMode::Offboard);
        c.step(2.95, &v, &mut ev);
        assert_eq!(c.mode(), FlightMode::Hold);
        assert!(ev.contains(&CommanderEvent::OffboardLost));
        c.step(2.95 + 4.9, &v, &mut ev);
        assert_eq!(c.mode(), FlightMode::Hold);
        c.step(2.95 + 5.01, &v, &mut ev);
        assert_eq!(c.mode(), FlightMode::Land);
    }

    #[test]
    fn takeoff_asked_before_arming_keeps_its_height() {
        let v = ground_state();
        let mut c = Commander::new(Params::default(), &v);
        let mut ev = Vec::new();
        c.takeoff(Some(1.2), 0.0, &v, &mut ev).expect("takeoff");
        c.arm(0.1, &v, 1.0, &mut ev).expect("arm");
        assert_eq!(c.mode(), FlightMode::Takeoff);
        assert!((c.takeoff_target_z_ned_m + 1.2).abs() < 1e-9);
    }

    #[test]
    fn disarm_in_air_refused_unless_forced() {
        let mut v = ground_state();
        let mut c = Commander::new(Params::default(), &v);
        let mut ev = Vec::new();
        c.arm(0.0, &v, 1.0, &mut ev).expect("arm");
        v.on_ground = false;
        assert!(c.disarm(false, &v, &mut ev).is_err());
        assert!(c.disarm(true, &v, &mut ev).is_ok());
        assert!(!c.armed());
    }
}
