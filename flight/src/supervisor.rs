//! The flight supervisor: the mission's phases and every transition between them, as one pure
//! function of inputs and time. PX4's commander is the model. Nothing here does I/O, so every
//! transition is tested in stepped time (below); `onboard` is the driver that turns MAVLink,
//! control-loop, team-link and timer events into [`Supervisor::step`] calls and carries out
//! the [`Action`]s it returns. The table of phases is in ARCHITECTURE.md.

use crate::config::TakeoffKind;
use crate::mission::Waypoint;
use crate::vocab::{LoopEvent, Phase};
use mavlink_bridge::Px4Mode;
use std::fmt;
use std::time::Duration;
use team_link::client::{ClientLeg, Instruction, SERVER_SILENT};

/// Longest the final leg's landing waits for the loop to hold the pad ([`LoopEvent::Settled`]):
/// from the goal tolerance at the hold's 0.3 m/s it takes 1-2 s.
pub const SETTLE_WAIT: Duration = Duration::from_secs(5);

/// Longest the offboard descent before the landing may take (from the take-off height at
/// the vertical limit it takes about 5 s); then the autopilot lands from wherever it is.
pub const DESCENT_WAIT: Duration = Duration::from_secs(20);

/// The way home after a mission's timeout gets as long as the mission had, and at least this:
/// a short timeout must still leave time to come back.
pub const HOME_WAIT_MIN: Duration = Duration::from_secs(60);

/// No decision for this long while guiding: the control loop is stuck (the streamer hovers the
/// vehicle meanwhile).
pub const LOOP_STALL: Duration = Duration::from_secs(1);
/// Longest the arming waits, after the autopilot's pre-arm checks passed, for the control
/// loop's own ([`LoopEvent::PreflightPassed`]: its first 100 IMU samples judged).
pub const LOOP_PREFLIGHT_WAIT: Duration = Duration::from_secs(10);

/// Where the flight is.
#[derive(Debug, Clone, PartialEq)]
pub enum FlightPhase {
    /// Waiting for the autopilot on the link (and the flight's setup around it).
    Connecting,
    /// On the ground, waiting for the autopilot's pre-arm checks.
    PreflightChecks,
    /// Arming.
    Arming,
    /// Leaving the ground (or, taking over a flying vehicle, switching to OFFBOARD).
    TakingOff(TakeoffStep),
    /// Guidance flies the mission or a team leg.
    Guiding,
    /// Team missions: a leg is flown; hovering for the next leg or the landing order.
    Holding,
    /// Team missions: flying the last leg home, then settling over the pad.
    Returning,
    /// The mission's time ran out: flying home the way it came, then landing there.
    Homing,
    /// Landing at the mission's end.
    Landing,
    /// Landing early, for this reason.
    Failsafe(Failsafe),
    /// Down and done (or never flown).
    Landed,
    /// Someone else flies it now: no more commands.
    HandedOver,
}

/// The steps of [`FlightPhase::TakingOff`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TakeoffStep {
    /// The autopilot's own take-off (MAV_CMD_NAV_TAKEOFF).
    Autopilot,
    /// Switching to OFFBOARD.
    Offboard,
    /// The control loop's offboard climb to the take-off height.
    Climb,
}

/// Why the flight lands early.
#[derive(Debug, Clone, PartialEq)]
pub enum Failsafe {
    /// A command failed (what it was, and the autopilot's or the link's answer).
    Command {
        /// The command, as the log names it.
        what: &'static str,
        /// Why it failed.
        error: String,
    },
    /// The offboard climb did not reach the take-off height in time.
    ClimbTimedOut {
        /// The take-off height, metres.
        height_m: f32,
    },
    /// The sensors stayed stale (the control loop's [`LoopEvent::LandNow`]).
    SensorsStale {
        /// The loop's reason.
        why: &'static str,
        /// It happened in the offboard climb.
        climbing: bool,
    },
    /// The autopilot left OFFBOARD for a mode no pilot flies (its own failsafe, a GCS).
    LeftOffboard(&'static str),
    /// The vehicle disarmed in the air.
    Disarmed,
    /// No decision for [`LOOP_STALL`].
    LoopStalled {
        /// How long without a decision, milliseconds.
        ms: u128,
    },
    /// The control loop ended on its own.
    LoopEnded,
    /// The autopilot reported a crash.
    Collision,
    /// SIGINT or SIGTERM.
    Signal(&'static str),
    /// The mission's time ran out (team missions; a mission of its own flies home first).
    Timeout {
        /// The configured timeout, seconds.
        s: f32,
    },
    /// Flying home after the mission's timeout took as long again (at least [`HOME_WAIT_MIN`]).
    HomeTimedOut {
        /// The configured timeout, seconds.
        s: f32,
        /// How long the way home had, seconds.
        home_s: f32,
    },
    /// The allocation server has been silent with no leg left to fly.
    ServerLost,
    /// The team client stopped.
    TeamStopped,
    /// Before the take-off, the control loop refused the flight (the loop's
    /// [`LoopEvent::PreflightRefused`]).
    Preflight(&'static str),
}

impl fmt::Display for Failsafe {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Command { what, error } => write!(f, "{what}: {error}"),
            Self::ClimbTimedOut { height_m } => {
                write!(f, "offboard climb to {height_m} m timed out")
            }
            Self::SensorsStale { why, climbing } => match climbing {
                true => write!(f, "during the climb: {why}"),
                false => write!(f, "landed early: {why}"),
            },
            Self::LeftOffboard(mode) => {
                write!(f, "the autopilot left OFFBOARD for {mode}: landing")
            }
            Self::Disarmed => f.write_str("the vehicle disarmed in flight"),
            Self::LoopStalled { ms } => {
                write!(f, "the control loop stalled: no decision for {ms} ms")
            }
            Self::LoopEnded => f.write_str("control loop ended"),
            Self::Collision => f.write_str("collision"),
            Self::Signal(s) => f.write_str(s),
            Self::Timeout { s } => write!(f, "mission timeout {s} s"),
            Self::HomeTimedOut { s, home_s } => write!(
                f,
                "mission timeout {s} s, and not home {home_s} s later: landing where it is"
            ),
            Self::ServerLost => write!(
                f,
                "the allocation server has been silent for {} s: landing",
                SERVER_SILENT.as_secs()
            ),
            Self::TeamStopped => f.write_str("team client stopped"),
            Self::Preflight(why) => write!(f, "pre-flight: {why}"),
        }
    }
}

/// A command the driver carries out; its outcome comes back as [`Input::Done`] (the land as
/// [`Input::Down`]). A new command replaces one still in flight.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Wait for the pre-arm checks.
    WaitArmable,
    /// Arm (retried while the autopilot answers TEMPORARILY_REJECTED).
    Arm,
    /// The autopilot's take-off to this height, metres.
    Takeoff(f32),
    /// Switch to OFFBOARD once setpoints have streamed this long.
    Offboard {
        /// Setpoints streamed before the switch (PX4 wants them flowing first).
        pre_stream: Duration,
        /// Retried while the autopilot answers TEMPORARILY_REJECTED.
        retry: bool,
    },
    /// Land unless down already, then disarm.
    Land,
}

/// What the supervisor reads of the vehicle's telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VehicleView {
    /// Armed (HEARTBEAT).
    pub armed: bool,
    /// Flight mode (HEARTBEAT; None for a mode PX4 does not define).
    pub mode: Option<Px4Mode>,
    /// A HEARTBEAT came within the link timeout.
    pub link_alive: bool,
}

/// What happens to the supervisor.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// The autopilot answers and the flight is set up; `airborne` names its mode when it is
    /// armed and in the air already (a restarted flight process takes it over).
    Connected {
        /// The mode of an armed vehicle in the air, if it is one.
        airborne: Option<&'static str>,
    },
    /// No vehicle, or a setup step failed: nothing flies.
    ConnectFailed(String),
    /// A command's outcome.
    Done(Command, Result<(), String>),
    /// [`Command::Land`] ended: whether the vehicle is landed and disarmed, and when it
    /// touched down under this command (CLOCK_MONOTONIC, ns), if it did.
    Down {
        /// Landed and disarmed.
        landed_disarmed: bool,
        /// Touch-down time, when this command landed it.
        touchdown_ns: Option<u64>,
    },
    /// From the control loop.
    Loop(LoopEvent),
    /// The control loop's event channel closed.
    LoopEnded,
    /// From the allocation server.
    Team(Instruction),
    /// The team client stopped.
    TeamStopped,
    /// The vehicle's armed state, mode or link changed.
    Vehicle(VehicleView),
    /// The driver's periodic tick, with the control loop's decision count.
    Tick {
        /// Decisions the loop has made so far.
        decisions: u64,
    },
    /// The autopilot reported a crash.
    Collision,
    /// SIGINT or SIGTERM (the abort reason's text).
    Signal(&'static str),
}

/// What the driver does for the supervisor.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Start a command (replacing one in flight).
    Run(Command),
    /// Set the control loop's phase.
    LoopPhase(Phase),
    /// Hand the control loop a team leg.
    Leg {
        /// The server's id of the leg.
        id: u32,
        /// Its waypoints.
        waypoints: Vec<Waypoint>,
    },
    /// Tell the allocation server that leg `id` is flown.
    Reached(u32),
    /// Log an event (kind, text).
    Event(&'static str, String),
    /// The flight is over: summarise.
    Finish,
}

/// The current team leg.
#[derive(Debug, Clone, Copy, Default)]
struct LegState {
    id: u32,
    flying: bool,
    land_at_end: bool,
    hold_at_end: bool,
    /// Legs received so far (names the waypoints).
    seen: u32,
}

/// The supervisor of one flight.
#[derive(Debug)]
pub struct Supervisor {
    phase: FlightPhase,
    takeoff: TakeoffKind,
    height_m: f32,
    mission_timeout_s: f32,
    team: bool,
    guidance: String,
    vehicle: VehicleView,
    /// OFFBOARD was confirmed: from now on, leaving it is the pilot's or a failsafe's doing.
    offboard: bool,
    /// Taking over a vehicle found in the air.
    takeover: bool,
    /// The control loop's pre-flight check passed ([`LoopEvent::PreflightPassed`]).
    loop_preflight_ok: bool,
    /// Until when the arming waits for it, once the autopilot's checks passed.
    loop_preflight_by: Option<Duration>,
    climb_by: Option<Duration>,
    mission_by: Option<Duration>,
    settle_by: Option<Duration>,
    /// Flying home after the mission's timeout runs until then.
    home_by: Option<Duration>,
    /// The offboard descent before the landing runs until then.
    descend_by: Option<Duration>,
    last_decisions: u64,
    last_progress: Duration,
    leg: LegState,
    /// Team instructions that came before guiding began, in order.
    early: Vec<Instruction>,
    abort: Option<String>,
    landed: (bool, Option<u64>),
}

impl Supervisor {
    /// A supervisor for a flight of `guidance`, taking off by `takeoff` to `height_m`, with
    /// `mission_timeout_s` from the start of guiding; `team` when legs come from a server.
    pub fn new(
        takeoff: TakeoffKind,
        height_m: f32,
        mission_timeout_s: f32,
        team: bool,
        guidance: &str,
    ) -> Self {
        Self {
            phase: FlightPhase::Connecting,
            takeoff,
            height_m,
            mission_timeout_s,
            team,
            guidance: guidance.to_string(),
            vehicle: VehicleView {
                armed: false,
                mode: None,
                link_alive: true,
            },
            offboard: false,
            takeover: false,
            loop_preflight_ok: false,
            loop_preflight_by: None,
            climb_by: None,
            mission_by: None,
            settle_by: None,
            home_by: None,
            descend_by: None,
            last_decisions: 0,
            last_progress: Duration::ZERO,
            leg: LegState::default(),
            early: Vec::new(),
            abort: None,
            landed: (false, None),
        }
    }

    /// The current phase.
    pub fn phase(&self) -> &FlightPhase {
        &self.phase
    }

    /// Why the flight ended early, if it did.
    pub fn abort_reason(&self) -> Option<&str> {
        self.abort.as_deref()
    }

    /// Whether the vehicle ended landed and disarmed, and its touch-down time under our land
    /// command (CLOCK_MONOTONIC, ns).
    pub fn landed(&self) -> (bool, Option<u64>) {
        self.landed
    }

    /// True once the flight is over.
    pub fn finished(&self) -> bool {
        matches!(self.phase, FlightPhase::Landed | FlightPhase::HandedOver)
    }

    /// True between leaving the ground and the landing.
    fn airborne(&self) -> bool {
        matches!(
            self.phase,
            FlightPhase::TakingOff(_)
                | FlightPhase::Guiding
                | FlightPhase::Holding
                | FlightPhase::Returning
                | FlightPhase::Homing
        )
    }

    /// True while guidance flies (a mission or team legs, or the way home).
    fn guiding(&self) -> bool {
        matches!(
            self.phase,
            FlightPhase::Guiding
                | FlightPhase::Holding
                | FlightPhase::Returning
                | FlightPhase::Homing
        )
    }

    /// One transition: `input` at `now` (time since the supervisor began). Returns what the
    /// driver must do, in order.
    pub fn step(&mut self, input: Input, now: Duration) -> Vec<Action> {
        let mut out = Vec::new();
        if self.finished() {
            return out;
        }
        self.timers(now, &mut out);
        match input {
            Input::Connected { airborne } => self.connected(airborne, &mut out),
            Input::ConnectFailed(why) => {
                if self.phase == FlightPhase::Connecting {
                    self.abort = Some(why);
                    self.end(FlightPhase::Landed, &mut out);
                }
            }
            Input::Done(command, result) => self.done(command, result, now, &mut out),
            Input::Down {
                landed_disarmed,
                touchdown_ns,
            } => {
                if matches!(self.phase, FlightPhase::Landing | FlightPhase::Failsafe(_)) {
                    self.landed = (landed_disarmed, touchdown_ns);
                    self.end(FlightPhase::Landed, &mut out);
                }
            }
            Input::Loop(event) => self.loop_event(event, now, &mut out),
            Input::LoopEnded => self.fail(Failsafe::LoopEnded, &mut out),
            Input::Team(instruction) => {
                if self.guiding() {
                    self.instruction(instruction, now, &mut out);
                } else if !matches!(self.phase, FlightPhase::Landing | FlightPhase::Failsafe(_)) {
                    self.early.push(instruction);
                }
            }
            Input::TeamStopped => self.fail(Failsafe::TeamStopped, &mut out),
            Input::Vehicle(v) => self.vehicle_changed(v, &mut out),
            Input::Tick { decisions } => {
                if decisions != self.last_decisions {
                    (self.last_decisions, self.last_progress) = (decisions, now);
                } else if self.guiding() && now.saturating_sub(self.last_progress) >= LOOP_STALL {
                    let ms = now.saturating_sub(self.last_progress).as_millis();
                    self.fail(Failsafe::LoopStalled { ms }, &mut out);
                }
            }
            Input::Collision => {
                if self.airborne() {
                    self.fail(Failsafe::Collision, &mut out);
                }
            }
            Input::Signal(what) => self.fail(Failsafe::Signal(what), &mut out),
        }
        out
    }

    /// Deadlines, checked at every step.
    fn timers(&mut self, now: Duration, out: &mut Vec<Action>) {
        let past = |t: Option<Duration>| t.is_some_and(|t| now >= t);
        if self.phase == FlightPhase::PreflightChecks && past(self.loop_preflight_by) {
            self.fail(
                Failsafe::Preflight(
                    "no pre-flight check from the control loop within 10 s of the autopilot's: no IMU samples?",
                ),
                out,
            );
        } else if self.phase == FlightPhase::TakingOff(TakeoffStep::Climb) && past(self.climb_by) {
            let height_m = self.height_m;
            self.fail(Failsafe::ClimbTimedOut { height_m }, out);
        } else if self.guiding() && past(self.mission_by) {
            let s = self.mission_timeout_s;
            match self.team {
                // The allocation server owns a team's goals and its way home.
                true => self.fail(Failsafe::Timeout { s }, out),
                false => self.fly_home(now, out),
            }
        } else if self.phase == FlightPhase::Homing && past(self.home_by) {
            let (s, home_s) = (self.mission_timeout_s, self.home_wait().as_secs_f32());
            self.fail(Failsafe::HomeTimedOut { s, home_s }, out);
        } else if self.phase == FlightPhase::Returning && past(self.settle_by) {
            out.push(Action::Event(
                "mission_complete",
                format!(
                    "not settled over the pad within {} s",
                    SETTLE_WAIT.as_secs()
                ),
            ));
            self.land(now, out);
        } else if self.phase == FlightPhase::Landing && past(self.descend_by) {
            out.push(Action::Event(
                "descent_timeout",
                format!("not down to the floor within {} s", DESCENT_WAIT.as_secs()),
            ));
            self.autopilot_lands(out);
        }
    }

    fn connected(&mut self, airborne: Option<&'static str>, out: &mut Vec<Action>) {
        if self.phase != FlightPhase::Connecting {
            return;
        }
        match airborne {
            Some(mode) => {
                // A restarted flight process (or a second one) finds the vehicle in the air:
                // take it over where it is, rather than arm and take off again.
                self.takeover = true;
                self.vehicle.armed = true;
                out.push(Action::Event(
                    "takeover",
                    format!("the vehicle is armed and in the air ({mode}): taking it over"),
                ));
                // The same switch the offboard take-off makes (`expected` says which).
                self.switch_to_offboard(out);
            }
            None => {
                self.phase = FlightPhase::PreflightChecks;
                out.push(Action::Run(Command::WaitArmable));
            }
        }
    }

    /// The command the current phase waits for.
    fn expected(&self) -> Option<Command> {
        Some(match self.phase {
            FlightPhase::PreflightChecks => Command::WaitArmable,
            FlightPhase::Arming => Command::Arm,
            FlightPhase::TakingOff(TakeoffStep::Autopilot) => Command::Takeoff(self.height_m),
            FlightPhase::TakingOff(TakeoffStep::Offboard) => Command::Offboard {
                pre_stream: Duration::from_millis(
                    if self.takeoff == TakeoffKind::Autopilot && !self.takeover {
                        1200
                    } else {
                        500
                    },
                ),
                retry: self.takeoff != TakeoffKind::Autopilot || self.takeover,
            },
            _ => return None,
        })
    }

    fn done(
        &mut self,
        command: Command,
        result: Result<(), String>,
        now: Duration,
        out: &mut Vec<Action>,
    ) {
        // A command the phase no longer waits for (replaced, or answered late) changes nothing.
        if self.expected().as_ref() != Some(&command) {
            return;
        }
        let what = match (&command, self.takeover, self.takeoff) {
            (Command::WaitArmable, ..) => "pre-arm checks",
            (Command::Arm, ..) => "arm",
            (Command::Takeoff(_), ..) => "take off",
            (Command::Offboard { .. }, true, _) => "offboard, taking over a flying vehicle",
            (Command::Offboard { .. }, false, TakeoffKind::Offboard) => "offboard on the ground",
            (Command::Offboard { .. }, false, TakeoffKind::Autopilot) => "offboard",
            (Command::Land, ..) => "land",
        };
        if let Err(error) = result {
            self.fail(Failsafe::Command { what, error }, out);
            return;
        }
        let h = self.height_m;
        match command {
            Command::WaitArmable => {
                if self.loop_preflight_ok {
                    self.arm(out);
                } else {
                    self.loop_preflight_by = Some(now + LOOP_PREFLIGHT_WAIT);
                }
            }
            Command::Arm => {
                out.push(Action::Event("armed", String::new()));
                match self.takeoff {
                    TakeoffKind::Autopilot => {
                        self.phase = FlightPhase::TakingOff(TakeoffStep::Autopilot);
                        out.push(Action::Run(Command::Takeoff(h)));
                    }
                    TakeoffKind::Offboard => self.switch_to_offboard(out),
                }
            }
            Command::Takeoff(_) => {
                out.push(Action::Event("took_off", format!("{h} m")));
                self.switch_to_offboard(out);
            }
            Command::Offboard { .. } => {
                // The switch is confirmed from HEARTBEAT; a view that says otherwise is older.
                self.offboard = true;
                self.vehicle.mode = Some(Px4Mode::Offboard);
                if self.takeoff == TakeoffKind::Autopilot && !self.takeover {
                    self.start_guiding(now, out);
                } else {
                    self.phase = FlightPhase::TakingOff(TakeoffStep::Climb);
                    self.climb_by = Some(now + Duration::from_secs_f32(10.0 + 4.0 * h.max(0.0)));
                    out.push(Action::LoopPhase(Phase::Climbing));
                }
            }
            Command::Land => {}
        }
    }

    /// Both pre-flight checks passed (the autopilot's and the loop's): arm.
    fn arm(&mut self, out: &mut Vec<Action>) {
        self.loop_preflight_by = None;
        self.phase = FlightPhase::Arming;
        out.push(Action::Run(Command::Arm));
    }

    fn switch_to_offboard(&mut self, out: &mut Vec<Action>) {
        self.phase = FlightPhase::TakingOff(TakeoffStep::Offboard);
        if let Some(c) = self.expected() {
            out.push(Action::Run(c));
        }
    }

    fn start_guiding(&mut self, now: Duration, out: &mut Vec<Action>) {
        out.push(Action::Event("offboard", self.guidance.clone()));
        out.push(Action::LoopPhase(Phase::Guiding));
        self.phase = FlightPhase::Guiding;
        self.mission_by = Some(now + Duration::from_secs_f32(self.mission_timeout_s.max(0.0)));
        self.last_progress = now;
        // What the vehicle did meanwhile counts now.
        let v = self.vehicle;
        self.vehicle_changed(v, out);
        for i in std::mem::take(&mut self.early) {
            if self.guiding() {
                self.instruction(i, now, out);
            }
        }
    }

    fn loop_event(&mut self, event: LoopEvent, now: Duration, out: &mut Vec<Action>) {
        if event == LoopEvent::PreflightPassed {
            self.loop_preflight_ok = true;
            // The autopilot's checks passed first: arm now.
            if self.phase == FlightPhase::PreflightChecks && self.loop_preflight_by.is_some() {
                self.arm(out);
            }
            return;
        }
        if let LoopEvent::PreflightRefused(why) = event {
            // Only while nothing is armed yet: a vehicle already flying is not dropped for it.
            if matches!(
                self.phase,
                FlightPhase::Connecting | FlightPhase::PreflightChecks | FlightPhase::Arming
            ) && !self.vehicle.armed
            {
                self.fail(Failsafe::Preflight(why), out);
            } else {
                out.push(Action::Event("preflight_warning", why.to_string()));
            }
            return;
        }
        let climbing = self.phase == FlightPhase::TakingOff(TakeoffStep::Climb);
        if self.phase == FlightPhase::Landing && self.descend_by.is_some() {
            match event {
                LoopEvent::DescentDone => {
                    out.push(Action::Event("descended", String::new()));
                    self.autopilot_lands(out);
                }
                // Sensors stale in the descent: the autopilot lands from here.
                LoopEvent::LandNow(why) => {
                    out.push(Action::Event("degraded", format!("in the descent: {why}")));
                    self.autopilot_lands(out);
                }
                _ => {}
            }
            return;
        }
        if !climbing && !self.guiding() {
            // The loop speaks only while climbing, guiding or descending; anything else is
            // late.
            return;
        }
        match event {
            LoopEvent::Degraded(why) if climbing => out.push(Action::Event(
                "degraded",
                format!("hovering in the climb: {why}"),
            )),
            LoopEvent::Degraded(why) => {
                out.push(Action::Event("degraded", format!("hovering: {why}")))
            }
            LoopEvent::Recovered => out.push(Action::Event("recovered", String::new())),
            LoopEvent::LandNow(why) => self.fail(Failsafe::SensorsStale { why, climbing }, out),
            LoopEvent::ClimbDone if climbing => {
                let h = self.height_m;
                out.push(match self.takeover {
                    true => Action::Event("took_over", format!("holding {h} m or higher")),
                    false => Action::Event("took_off", format!("{h} m, offboard climb")),
                });
                self.start_guiding(now, out);
            }
            _ if climbing => {}
            // Handled above, before the phase matters.
            LoopEvent::ClimbDone
            | LoopEvent::DescentDone
            | LoopEvent::PreflightPassed
            | LoopEvent::PreflightRefused(_) => {}
            LoopEvent::GoalReached(name) => out.push(Action::Event("goal_reached", name)),
            LoopEvent::MissionComplete => {
                let text = match self.phase == FlightPhase::Homing {
                    true => "home, after the mission's timeout".to_string(),
                    false => String::new(),
                };
                out.push(Action::Event("mission_complete", text));
                self.land(now, out);
            }
            LoopEvent::LegComplete(id) => {
                // Only the leg being flown counts: a replaced leg's completion may still be on
                // its way.
                if !(self.team && self.leg.flying && id == self.leg.id) {
                    return;
                }
                self.leg.flying = false;
                out.push(Action::Reached(id));
                if self.leg.hold_at_end {
                    out.push(Action::Event(
                        "ready",
                        "hovering for the landing order".into(),
                    ));
                    self.phase = FlightPhase::Holding;
                } else if !self.leg.land_at_end {
                    out.push(Action::Event("leg_done", String::new()));
                    self.phase = FlightPhase::Holding;
                } else {
                    // Land once the loop holds the pad, or after SETTLE_WAIT.
                    self.settle_by = Some(now + SETTLE_WAIT);
                }
            }
            LoopEvent::Settled(id) => {
                if self.phase == FlightPhase::Returning
                    && self.settle_by.is_some()
                    && id == self.leg.id
                {
                    out.push(Action::Event("mission_complete", String::new()));
                    self.land(now, out);
                }
            }
        }
    }

    fn instruction(&mut self, instruction: Instruction, now: Duration, out: &mut Vec<Action>) {
        match instruction {
            Instruction::Land => {
                out.push(Action::Event("land_commanded", "all vehicles ready".into()));
                self.land(now, out);
            }
            Instruction::ServerLost => self.fail(Failsafe::ServerLost, out),
            Instruction::Fly(leg) => {
                self.leg.seen += 1;
                out.push(Action::Event("leg", describe(&leg)));
                let waypoints = waypoints_of(&leg, self.leg.seen);
                self.leg = LegState {
                    id: leg.id,
                    flying: true,
                    land_at_end: leg.land_at_end,
                    hold_at_end: leg.hold_at_end,
                    seen: self.leg.seen,
                };
                // A re-tasking on the way home: no landing yet.
                self.settle_by = None;
                self.phase = match leg.land_at_end {
                    true => FlightPhase::Returning,
                    false => FlightPhase::Guiding,
                };
                out.push(Action::Leg {
                    id: leg.id,
                    waypoints,
                });
            }
        }
    }

    fn vehicle_changed(&mut self, v: VehicleView, out: &mut Vec<Action>) {
        let was = self.vehicle;
        self.vehicle = v;
        if v.link_alive != was.link_alive {
            out.push(Action::Event(
                "link",
                match v.link_alive {
                    true => "MAVLink link back".to_string(),
                    // PX4's offboard-loss failsafe owns a lost link; when the link is back,
                    // the mode it left the vehicle in decides (below).
                    false => "MAVLink link lost: the vehicle's own failsafe takes over".to_string(),
                },
            ));
        }
        if !self.airborne() {
            return;
        }
        // An autopilot other than ours says nothing on MAVLink when a simulator force-disarms
        // it after contact (or its own failsafe does): disarmed in the air ends the mission.
        if !v.armed && (was.armed || self.guiding()) {
            self.fail(Failsafe::Disarmed, out);
            return;
        }
        // The autopilot leaving OFFBOARD while the link is up: a pilot, a GCS or its own
        // failsafe has the vehicle now.
        let left = self.offboard
            && v.armed
            && v.link_alive
            && v.mode.is_some_and(|m| m != Px4Mode::Offboard);
        if let (true, Some(mode)) = (left, v.mode) {
            if mode.is_piloted() {
                // Someone flies it by hand: do not fight them for it.
                self.abort = Some(format!(
                    "the autopilot left OFFBOARD for {}: handed over",
                    mode.name()
                ));
                out.push(Action::Event(
                    "handed_over",
                    "no more commands: the vehicle is the pilot's".into(),
                ));
                self.end(FlightPhase::HandedOver, out);
            } else {
                self.fail(Failsafe::LeftOffboard(mode.name()), out);
            }
        }
    }

    /// The mission is over: land. After an offboard take-off the loop first descends over the
    /// pad, holding it with the safety filter on, as it climbed ([`Phase::Descending`]): PX4
    /// SIH's AUTO.LAND drifts as its AUTO.TAKEOFF does, and from the take-off height it put a
    /// vehicle into the wall beside its pad.
    fn land(&mut self, now: Duration, out: &mut Vec<Action>) {
        self.phase = FlightPhase::Landing;
        match self.takeoff {
            TakeoffKind::Offboard => {
                self.descend_by = Some(now + DESCENT_WAIT);
                out.push(Action::LoopPhase(Phase::Descending));
            }
            TakeoffKind::Autopilot => out.push(Action::Run(Command::Land)),
        }
    }

    /// The mission's time ran out: give up the goals left and fly home the way the vehicle
    /// came ([`Phase::Homing`]), for as long again ([`Self::home_wait`]), then land as at the
    /// mission's end. Landing where the time ran out (the autopilot's AUTO.LAND, without the safety filter) put PX4
    /// SIH vehicles onto a mezzanine's deck and beside a wall into it.
    fn fly_home(&mut self, now: Duration, out: &mut Vec<Action>) {
        let s = self.mission_timeout_s;
        self.abort = Some(format!(
            "{}: flew home the way it came",
            Failsafe::Timeout { s }
        ));
        self.phase = FlightPhase::Homing;
        self.mission_by = None;
        self.home_by = Some(now + self.home_wait());
        out.push(Action::Event(
            "mission_timeout",
            format!("{s} s: the goals left are given up; flying home the way it came"),
        ));
        out.push(Action::LoopPhase(Phase::Homing));
    }

    /// How long the way home has: as long as the mission had, at least [`HOME_WAIT_MIN`].
    fn home_wait(&self) -> Duration {
        Duration::from_secs_f32(self.mission_timeout_s.max(0.0)).max(HOME_WAIT_MIN)
    }

    /// The autopilot's landing, after the descent (or in place of it).
    fn autopilot_lands(&mut self, out: &mut Vec<Action>) {
        self.descend_by = None;
        out.push(Action::Run(Command::Land));
    }

    /// Lands early for `why` (the first reason stands); nothing to land before connecting.
    fn fail(&mut self, why: Failsafe, out: &mut Vec<Action>) {
        if self.finished() || matches!(self.phase, FlightPhase::Landing | FlightPhase::Failsafe(_))
        {
            return;
        }
        self.abort = Some(why.to_string());
        if self.phase == FlightPhase::Connecting {
            self.end(FlightPhase::Landed, out);
            return;
        }
        self.phase = FlightPhase::Failsafe(why);
        out.push(Action::Run(Command::Land));
    }

    fn end(&mut self, phase: FlightPhase, out: &mut Vec<Action>) {
        self.phase = phase;
        out.push(Action::LoopPhase(Phase::Finished));
        out.push(Action::Finish);
    }
}

/// A team leg's waypoints: the server's corners are passed, as the mission's own are; the
/// last is a goal unless the leg goes home.
fn waypoints_of(leg: &ClientLeg, seen: u32) -> Vec<Waypoint> {
    let n = leg.waypoints_ned_m.len();
    let home = leg.land_at_end || leg.hold_at_end;
    leg.waypoints_ned_m
        .iter()
        .enumerate()
        .map(|(i, p)| Waypoint {
            name: if i + 1 < n {
                format!("leg {seen} waypoint {}", i + 1)
            } else if home {
                "home".into()
            } else {
                format!("task {seen}")
            },
            pos_ned_m: *p,
            is_goal: i + 1 == n && !home,
            via: i + 1 < n,
        })
        .collect()
}

/// The log's line for a leg.
fn describe(leg: &ClientLeg) -> String {
    let last = leg.waypoints_ned_m.last().copied().unwrap_or_default();
    format!(
        "{} waypoint(s) to ({:.2}, {:.2}){}",
        leg.waypoints_ned_m.len(),
        last[0],
        last[1],
        if leg.land_at_end {
            ", then land"
        } else if leg.hold_at_end {
            ", then hold for the landing order"
        } else {
            ""
        }
    )
}

#[cfg(test)]
mod tests {
    //! Scenarios in stepped time: every transition and failsafe, from each phase it can
    //! happen in.
    use super::*;

    const H: f32 = 1.5;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    fn view(armed: bool, mode: Option<Px4Mode>, link_alive: bool) -> Input {
        Input::Vehicle(VehicleView {
            armed,
            mode,
            link_alive,
        })
    }

    fn offboard_cmd(pre_ms: u64, retry: bool) -> Command {
        Command::Offboard {
            pre_stream: ms(pre_ms),
            retry,
        }
    }

    fn ran(actions: &[Action]) -> Vec<Command> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Run(c) => Some(c.clone()),
                _ => None,
            })
            .collect()
    }

    fn has_event(actions: &[Action], kind: &str) -> bool {
        actions
            .iter()
            .any(|a| matches!(a, Action::Event(k, _) if *k == kind))
    }

    /// A flight driven in stepped time.
    struct Sim {
        sup: Supervisor,
        now: Duration,
    }

    impl Sim {
        /// A supervisor whose control loop's pre-flight check has passed (a sound IMU).
        fn new(takeoff: TakeoffKind, team: bool) -> Self {
            let mut s = Self::unchecked(takeoff, team);
            s.at(0, Input::Loop(LoopEvent::PreflightPassed));
            s
        }

        /// ... and one whose loop has not spoken yet.
        fn unchecked(takeoff: TakeoffKind, team: bool) -> Self {
            Self {
                sup: Supervisor::new(takeoff, H, 300.0, team, "apf"),
                now: Duration::ZERO,
            }
        }

        fn at(&mut self, dt_ms: u64, input: Input) -> Vec<Action> {
            self.now += ms(dt_ms);
            self.sup.step(input, self.now)
        }

        fn phase(&self) -> FlightPhase {
            self.sup.phase().clone()
        }

        /// Connected, through the pre-arm checks, armed (the heartbeat not yet saying so).
        fn armed(takeoff: TakeoffKind, team: bool) -> Self {
            let mut s = Self::new(takeoff, team);
            s.at(0, view(false, Some(Px4Mode::Hold), true));
            s.at(0, Input::Connected { airborne: None });
            s.at(10, Input::Done(Command::WaitArmable, Ok(())));
            s.at(10, Input::Done(Command::Arm, Ok(())));
            s
        }

        /// In the offboard take-off's climb.
        fn climbing(team: bool) -> Self {
            let mut s = Self::armed(TakeoffKind::Offboard, team);
            s.at(10, view(true, Some(Px4Mode::Hold), true));
            s.at(10, Input::Done(offboard_cmd(500, true), Ok(())));
            s.at(10, view(true, Some(Px4Mode::Offboard), true));
            assert_eq!(s.phase(), FlightPhase::TakingOff(TakeoffStep::Climb));
            s
        }

        /// Through the take-off to guiding, checking each step.
        fn to_guiding(takeoff: TakeoffKind, team: bool) -> Self {
            let mut s = Self::new(takeoff, team);
            s.at(0, view(false, Some(Px4Mode::Hold), true));
            let a = s.at(10, Input::Connected { airborne: None });
            assert_eq!(ran(&a), vec![Command::WaitArmable]);
            assert_eq!(s.phase(), FlightPhase::PreflightChecks);
            let a = s.at(10, Input::Done(Command::WaitArmable, Ok(())));
            assert_eq!(ran(&a), vec![Command::Arm]);
            assert_eq!(s.phase(), FlightPhase::Arming);
            let a = s.at(10, Input::Done(Command::Arm, Ok(())));
            assert!(has_event(&a, "armed"));
            s.at(10, view(true, Some(Px4Mode::Hold), true));
            match takeoff {
                TakeoffKind::Autopilot => {
                    assert_eq!(ran(&a), vec![Command::Takeoff(H)]);
                    assert_eq!(s.phase(), FlightPhase::TakingOff(TakeoffStep::Autopilot));
                    s.at(10, view(true, Some(Px4Mode::Takeoff), true));
                    let a = s.at(10, Input::Done(Command::Takeoff(H), Ok(())));
                    assert!(has_event(&a, "took_off"));
                    assert_eq!(ran(&a), vec![offboard_cmd(1200, false)]);
                    s.at(10, view(true, Some(Px4Mode::Hold), true));
                    let a = s.at(10, Input::Done(offboard_cmd(1200, false), Ok(())));
                    assert!(a.contains(&Action::LoopPhase(Phase::Guiding)));
                }
                TakeoffKind::Offboard => {
                    assert_eq!(ran(&a), vec![offboard_cmd(500, true)]);
                    let a = s.at(10, Input::Done(offboard_cmd(500, true), Ok(())));
                    assert_eq!(a, vec![Action::LoopPhase(Phase::Climbing)]);
                    assert_eq!(s.phase(), FlightPhase::TakingOff(TakeoffStep::Climb));
                    s.at(10, view(true, Some(Px4Mode::Offboard), true));
                    let a = s.at(10, Input::Loop(LoopEvent::ClimbDone));
                    assert!(has_event(&a, "took_off"));
                    assert!(a.contains(&Action::LoopPhase(Phase::Guiding)));
                }
            }
            s.at(10, view(true, Some(Px4Mode::Offboard), true));
            assert_eq!(s.phase(), FlightPhase::Guiding);
            s
        }

        /// The landing, answered: after an offboard take-off the loop's descent first (done),
        /// then the land command; the flight ends landed.
        fn lands(&mut self, a: &[Action]) {
            // Failsafes land at once; the mission's end descends first after an offboard
            // take-off (`the_offboard_take_off_lands_through_a_descent_over_the_pad`).
            let a = if a.contains(&Action::LoopPhase(Phase::Descending)) {
                assert_eq!(self.sup.takeoff, TakeoffKind::Offboard);
                assert!(ran(a).is_empty(), "no landing before the descent: {a:?}");
                assert_eq!(self.phase(), FlightPhase::Landing);
                let d = self.at(100, Input::Loop(LoopEvent::DescentDone));
                assert!(has_event(&d, "descended"), "{d:?}");
                d
            } else {
                a.to_vec()
            };
            assert_eq!(ran(&a), vec![Command::Land], "{a:?}");
            let a = self.at(
                1000,
                Input::Down {
                    landed_disarmed: true,
                    touchdown_ns: Some(7),
                },
            );
            assert_eq!(a, vec![Action::LoopPhase(Phase::Finished), Action::Finish]);
            assert_eq!(self.phase(), FlightPhase::Landed);
            assert_eq!(self.sup.landed(), (true, Some(7)));
            assert!(self.sup.finished());
        }
    }

    fn leg(id: u32, land: bool, hold: bool) -> Instruction {
        Instruction::Fly(ClientLeg {
            id,
            waypoints_ned_m: vec![[1.0, 0.0, -1.5], [2.0, 1.0, -1.5]],
            land_at_end: land,
            hold_at_end: hold,
        })
    }

    #[test]
    fn a_mission_flies_from_connect_to_landed_with_either_take_off() {
        for kind in [TakeoffKind::Autopilot, TakeoffKind::Offboard] {
            let mut s = Sim::to_guiding(kind, false);
            let a = s.at(100, Input::Loop(LoopEvent::GoalReached("g1".into())));
            assert_eq!(a, vec![Action::Event("goal_reached", "g1".into())]);
            let a = s.at(100, Input::Loop(LoopEvent::MissionComplete));
            assert!(has_event(&a, "mission_complete"));
            assert_eq!(s.phase(), FlightPhase::Landing);
            // The autopilot's AUTO.LAND is not a pilot taking over.
            assert!(s.at(10, view(true, Some(Px4Mode::Land), true)).is_empty());
            s.lands(&a);
            assert_eq!(s.sup.abort_reason(), None);
            // Nothing moves a finished flight.
            assert!(s.at(10, Input::Signal("interrupted (Ctrl-C)")).is_empty());
        }
    }

    #[test]
    fn a_flying_vehicle_is_taken_over_where_it_is() {
        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        s.at(0, view(true, Some(Px4Mode::Hold), true));
        let a = s.at(
            0,
            Input::Connected {
                airborne: Some("Hold"),
            },
        );
        assert!(has_event(&a, "takeover"));
        assert_eq!(ran(&a), vec![offboard_cmd(500, true)]);
        let a = s.at(600, Input::Done(offboard_cmd(500, true), Ok(())));
        assert_eq!(a, vec![Action::LoopPhase(Phase::Climbing)]);
        let a = s.at(1000, Input::Loop(LoopEvent::ClimbDone));
        assert!(has_event(&a, "took_over"));
        assert_eq!(s.phase(), FlightPhase::Guiding);
        // The takeover's switch failing lands it.
        let mut s = Sim::new(TakeoffKind::Offboard, false);
        s.at(
            0,
            Input::Connected {
                airborne: Some("Hold"),
            },
        );
        let a = s.at(
            600,
            Input::Done(offboard_cmd(500, true), Err("denied".into())),
        );
        assert_eq!(ran(&a), vec![Command::Land]);
        assert_eq!(
            s.sup.abort_reason(),
            Some("offboard, taking over a flying vehicle: denied")
        );
    }

    #[test]
    fn no_vehicle_or_a_failed_setup_ends_the_flight_without_a_command() {
        // A policy that does not load is a failed setup (the driver loads it first).
        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        let a = s.at(
            0,
            Input::ConnectFailed("policy manifest x: bad weights".into()),
        );
        assert_eq!(a, vec![Action::LoopPhase(Phase::Finished), Action::Finish]);
        assert!(ran(&a).is_empty());
        assert_eq!(s.sup.abort_reason(), Some("policy manifest x: bad weights"));
        // Ctrl-C while connecting: nothing to land either.
        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        let a = s.at(0, Input::Signal("interrupted (Ctrl-C)"));
        assert!(ran(&a).is_empty() && a.contains(&Action::Finish));
    }

    #[test]
    fn a_failed_command_in_each_phase_lands_with_its_name() {
        let cases: [(usize, &str); 4] = [
            (0, "pre-arm checks: timed out"),
            (1, "arm: timed out"),
            (2, "take off: timed out"),
            (3, "offboard: timed out"),
        ];
        for (fail_at, reason) in cases {
            let mut s = Sim::new(TakeoffKind::Autopilot, false);
            s.at(0, Input::Connected { airborne: None });
            let steps = [
                Command::WaitArmable,
                Command::Arm,
                Command::Takeoff(H),
                offboard_cmd(1200, false),
            ];
            for (i, c) in steps.iter().enumerate() {
                if i == fail_at {
                    let a = s.at(10, Input::Done(c.clone(), Err("timed out".into())));
                    assert!(matches!(s.phase(), FlightPhase::Failsafe(_)));
                    s.lands(&a);
                    assert_eq!(s.sup.abort_reason(), Some(reason));
                    break;
                }
                s.at(10, Input::Done(c.clone(), Ok(())));
            }
        }
    }

    #[test]
    fn an_answer_the_phase_does_not_wait_for_changes_nothing() {
        let mut s = Sim::to_guiding(TakeoffKind::Autopilot, false);
        assert!(s
            .at(10, Input::Done(Command::Arm, Err("late".into())))
            .is_empty());
        assert!(s
            .at(10, Input::Done(Command::WaitArmable, Ok(())))
            .is_empty());
        assert_eq!(s.phase(), FlightPhase::Guiding);
    }

    #[test]
    fn the_offboard_climb_times_out_or_lands_on_stale_sensors() {
        let mut s = Sim::climbing(false);
        let a = s.at(1000, Input::Loop(LoopEvent::Degraded("pose or scan stale")));
        assert_eq!(
            a,
            vec![Action::Event(
                "degraded",
                "hovering in the climb: pose or scan stale".into()
            )]
        );
        let a = s.at(100, Input::Loop(LoopEvent::Recovered));
        assert!(has_event(&a, "recovered"));
        let a = s.at(100, Input::Loop(LoopEvent::LandNow("sensors stale")));
        s.lands(&a);
        assert_eq!(
            s.sup.abort_reason(),
            Some("during the climb: sensors stale")
        );

        // 10 + 4 h seconds without reaching the height.
        let mut s = Sim::climbing(false);
        assert!(ran(&s.at(15_000, Input::Tick { decisions: 1 })).is_empty());
        let a = s.at(1_000, Input::Tick { decisions: 2 });
        s.lands(&a);
        assert_eq!(
            s.sup.abort_reason(),
            Some("offboard climb to 1.5 m timed out")
        );
    }

    #[test]
    fn stale_sensors_land_from_guiding_holding_and_returning() {
        for setup in 0..3 {
            let mut s = Sim::to_guiding(TakeoffKind::Autopilot, true);
            match setup {
                0 => {}
                1 => {
                    s.at(10, Input::Team(leg(1, false, true)));
                    s.at(10, Input::Loop(LoopEvent::LegComplete(1)));
                    assert_eq!(s.phase(), FlightPhase::Holding);
                }
                _ => {
                    s.at(10, Input::Team(leg(1, true, false)));
                    assert_eq!(s.phase(), FlightPhase::Returning);
                }
            }
            let a = s.at(10, Input::Loop(LoopEvent::Degraded("pose or scan stale")));
            assert!(has_event(&a, "degraded") && ran(&a).is_empty());
            let a = s.at(10, Input::Loop(LoopEvent::LandNow("sensors stale")));
            s.lands(&a);
            assert_eq!(s.sup.abort_reason(), Some("landed early: sensors stale"));
        }
    }

    #[test]
    fn arming_waits_for_both_pre_flight_checks_and_gives_up_without_the_loops() {
        // The autopilot's checks pass first: the arming waits for the loop's.
        let mut s = Sim::unchecked(TakeoffKind::Autopilot, false);
        s.at(0, view(false, Some(Px4Mode::Hold), true));
        s.at(0, Input::Connected { airborne: None });
        let a = s.at(10, Input::Done(Command::WaitArmable, Ok(())));
        assert!(ran(&a).is_empty(), "{a:?}");
        assert_eq!(s.phase(), FlightPhase::PreflightChecks);
        let a = s.at(500, Input::Loop(LoopEvent::PreflightPassed));
        assert_eq!(ran(&a), vec![Command::Arm]);
        assert_eq!(s.phase(), FlightPhase::Arming);
        // The loop's first: armed as soon as the autopilot's pass (Sim::new, every other test).
        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        s.at(0, Input::Connected { airborne: None });
        let a = s.at(10, Input::Done(Command::WaitArmable, Ok(())));
        assert_eq!(ran(&a), vec![Command::Arm]);
        // The loop silent (no IMU): 10 s after the autopilot's checks, nothing armed, the end.
        let mut s = Sim::unchecked(TakeoffKind::Autopilot, false);
        s.at(0, Input::Connected { airborne: None });
        s.at(10, Input::Done(Command::WaitArmable, Ok(())));
        let a = s.at(9_000, Input::Tick { decisions: 0 });
        assert!(ran(&a).is_empty(), "{a:?}");
        let a = s.at(1_100, Input::Tick { decisions: 0 });
        assert_eq!(ran(&a), vec![Command::Land], "{a:?}");
        assert!(
            s.sup
                .abort_reason()
                .is_some_and(|r| r.contains("no pre-flight check from the control loop")),
            "{:?}",
            s.sup.abort_reason()
        );
    }

    #[test]
    fn a_preflight_refusal_before_arming_flies_nothing_and_after_it_is_only_logged() {
        // In the pre-arm checks: the flight ends there, nothing armed.
        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        s.at(0, view(false, Some(Px4Mode::Hold), true));
        s.at(0, Input::Connected { airborne: None });
        assert_eq!(s.phase(), FlightPhase::PreflightChecks);
        let a = s.at(10, Input::Loop(LoopEvent::PreflightRefused("imu mounting")));
        assert_eq!(
            ran(&a),
            vec![Command::Land],
            "a land on the ground only disarms"
        );
        assert_eq!(s.sup.abort_reason(), Some("pre-flight: imu mounting"));
        // The pre-arm checks passing afterwards arm nothing.
        let a = s.at(10, Input::Done(Command::WaitArmable, Ok(())));
        assert!(ran(&a).is_empty(), "{a:?}");
        let a = s.at(
            10,
            Input::Down {
                landed_disarmed: true,
                touchdown_ns: None,
            },
        );
        assert!(a.contains(&Action::Finish), "{a:?}");
        // While the arm command is out: the same.
        let mut s = Sim::new(TakeoffKind::Offboard, false);
        s.at(0, view(false, Some(Px4Mode::Hold), true));
        s.at(0, Input::Connected { airborne: None });
        s.at(10, Input::Done(Command::WaitArmable, Ok(())));
        assert_eq!(s.phase(), FlightPhase::Arming);
        let a = s.at(10, Input::Loop(LoopEvent::PreflightRefused("imu mounting")));
        assert_eq!(ran(&a), vec![Command::Land]);
        // Flying: only an event, the flight goes on.
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, false);
        let a = s.at(10, Input::Loop(LoopEvent::PreflightRefused("imu mounting")));
        assert!(
            has_event(&a, "preflight_warning") && ran(&a).is_empty(),
            "{a:?}"
        );
        assert_eq!(s.phase(), FlightPhase::Guiding);
    }

    #[test]
    fn a_lost_link_is_the_autopilots_to_handle_and_the_mode_it_leaves_decides() {
        // On the ground: logged; the command in flight decides (it times out).
        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        s.at(0, Input::Connected { airborne: None });
        let a = s.at(10, view(false, None, false));
        assert!(has_event(&a, "link") && ran(&a).is_empty());
        assert_eq!(s.phase(), FlightPhase::PreflightChecks);
        let a = s.at(10, Input::Done(Command::WaitArmable, Err("no link".into())));
        s.lands(&a);

        // In the autopilot's take-off: logged, the take-off goes on.
        let mut s = Sim::armed(TakeoffKind::Autopilot, false);
        s.at(10, view(true, Some(Px4Mode::Takeoff), true));
        let a = s.at(10, view(true, Some(Px4Mode::Takeoff), false));
        assert!(has_event(&a, "link") && ran(&a).is_empty());
        let a = s.at(10, view(true, Some(Px4Mode::Hold), true));
        assert!(has_event(&a, "link") && ran(&a).is_empty());
        assert_eq!(s.phase(), FlightPhase::TakingOff(TakeoffStep::Autopilot));

        // Guiding, holding, returning: lost, back in OFFBOARD: flies on; back in the
        // autopilot's Hold (its offboard-loss failsafe): lands.
        for setup in 0..3 {
            let mut s = Sim::to_guiding(TakeoffKind::Offboard, true);
            match setup {
                0 => {}
                1 => {
                    s.at(10, Input::Team(leg(1, false, false)));
                    s.at(10, Input::Loop(LoopEvent::LegComplete(1)));
                }
                _ => {
                    s.at(10, Input::Team(leg(1, true, false)));
                }
            }
            let before = s.phase();
            let a = s.at(10, view(true, Some(Px4Mode::Offboard), false));
            assert!(has_event(&a, "link") && ran(&a).is_empty());
            // While the link is down, a mode in the last heartbeat does not count.
            assert!(ran(&s.at(10, view(true, Some(Px4Mode::Hold), false))).is_empty());
            let a = s.at(10, view(true, Some(Px4Mode::Offboard), true));
            assert!(has_event(&a, "link") && ran(&a).is_empty());
            assert_eq!(s.phase(), before);
            s.at(10, view(true, Some(Px4Mode::Offboard), false));
            let a = s.at(1000, view(true, Some(Px4Mode::Hold), true));
            assert!(matches!(
                s.phase(),
                FlightPhase::Failsafe(Failsafe::LeftOffboard(_))
            ));
            s.lands(&a);
            assert_eq!(
                s.sup.abort_reason(),
                Some("the autopilot left OFFBOARD for AUTO.LOITER: landing")
            );
        }
    }

    #[test]
    fn a_pilot_taking_over_gets_the_vehicle_without_a_landing() {
        for kind in [TakeoffKind::Autopilot, TakeoffKind::Offboard] {
            let mut s = Sim::to_guiding(kind, false);
            let a = s.at(10, view(true, Some(Px4Mode::Position), true));
            assert!(ran(&a).is_empty());
            assert!(has_event(&a, "handed_over") && a.contains(&Action::Finish));
            assert_eq!(s.phase(), FlightPhase::HandedOver);
            assert!(s.sup.finished());
            assert!(s
                .sup
                .abort_reason()
                .is_some_and(|r| r.ends_with("handed over")));
        }
        // In the offboard climb too.
        let mut s = Sim::climbing(false);
        s.at(10, view(true, Some(Px4Mode::Altitude), true));
        assert_eq!(s.phase(), FlightPhase::HandedOver);
        // Before OFFBOARD, the autopilot's own modes are its take-off, not a pilot.
        let mut s = Sim::armed(TakeoffKind::Autopilot, false);
        s.at(10, view(true, Some(Px4Mode::Takeoff), true));
        s.at(10, view(true, Some(Px4Mode::Hold), true));
        assert_eq!(s.phase(), FlightPhase::TakingOff(TakeoffStep::Autopilot));
    }

    #[test]
    fn disarmed_in_the_air_lands_and_says_so() {
        let mut s = Sim::to_guiding(TakeoffKind::Autopilot, false);
        let a = s.at(10, view(false, Some(Px4Mode::Offboard), true));
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), Some("the vehicle disarmed in flight"));
        // In the take-off, once it was armed.
        let mut s = Sim::armed(TakeoffKind::Autopilot, false);
        // A heartbeat from before the arm is not a disarm.
        assert!(ran(&s.at(10, view(false, Some(Px4Mode::Hold), true))).is_empty());
        s.at(10, view(true, Some(Px4Mode::Takeoff), true));
        let a = s.at(10, view(false, Some(Px4Mode::Takeoff), true));
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), Some("the vehicle disarmed in flight"));
    }

    #[test]
    fn the_team_server_retasks_and_only_the_flown_legs_completion_counts() {
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, true);
        let a = s.at(10, Input::Team(leg(1, false, false)));
        assert!(has_event(&a, "leg"));
        let Some(Action::Leg { id: 1, waypoints }) = a.last() else {
            panic!("no leg in {a:?}");
        };
        assert_eq!(waypoints.len(), 2);
        assert!(waypoints[0].via && !waypoints[0].is_goal);
        assert!(waypoints[1].is_goal && waypoints[1].name == "task 1");
        // Re-tasked before the leg is flown: the old leg's completion is ignored.
        s.at(10, Input::Team(leg(2, false, false)));
        assert!(s.at(10, Input::Loop(LoopEvent::LegComplete(1))).is_empty());
        let a = s.at(10, Input::Loop(LoopEvent::LegComplete(2)));
        assert_eq!(
            a,
            vec![Action::Reached(2), Action::Event("leg_done", String::new())]
        );
        assert_eq!(s.phase(), FlightPhase::Holding);
        // Home: settle over the pad, re-tasked meanwhile, home again, then land once settled.
        let a = s.at(10, Input::Team(leg(3, true, false)));
        let Some(Action::Leg { waypoints, .. }) = a.last() else {
            panic!("no leg in {a:?}");
        };
        assert!(waypoints[1].name == "home" && !waypoints[1].is_goal);
        assert_eq!(s.phase(), FlightPhase::Returning);
        s.at(10, Input::Loop(LoopEvent::LegComplete(3)));
        s.at(10, Input::Team(leg(4, false, false)));
        assert_eq!(s.phase(), FlightPhase::Guiding);
        // The settle deadline went with the re-tasking.
        assert!(ran(&s.at(6000, Input::Tick { decisions: 9 })).is_empty());
        s.at(10, Input::Loop(LoopEvent::LegComplete(4)));
        s.at(10, Input::Team(leg(5, true, false)));
        s.at(10, Input::Loop(LoopEvent::LegComplete(5)));
        assert!(s.at(10, Input::Loop(LoopEvent::Settled(4))).is_empty());
        let a = s.at(10, Input::Loop(LoopEvent::Settled(5)));
        assert!(has_event(&a, "mission_complete"));
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), None);
    }

    #[test]
    fn an_unsettled_return_lands_after_the_settle_wait() {
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, true);
        s.at(10, Input::Team(leg(1, true, false)));
        s.at(10, Input::Loop(LoopEvent::LegComplete(1)));
        assert!(ran(&s.at(4900, Input::Tick { decisions: 1 })).is_empty());
        let a = s.at(200, Input::Tick { decisions: 2 });
        assert!(has_event(&a, "mission_complete"));
        s.lands(&a);
    }

    #[test]
    fn a_synchronised_delivery_holds_for_the_landing_order() {
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, true);
        s.at(10, Input::Team(leg(1, false, true)));
        let a = s.at(10, Input::Loop(LoopEvent::LegComplete(1)));
        assert!(has_event(&a, "ready") && a.contains(&Action::Reached(1)));
        assert_eq!(s.phase(), FlightPhase::Holding);
        let a = s.at(10, Input::Team(Instruction::Land));
        assert!(has_event(&a, "land_commanded"));
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), None);
    }

    #[test]
    fn legs_sent_during_the_take_off_are_flown_once_guiding() {
        let mut s = Sim::new(TakeoffKind::Offboard, true);
        s.at(0, view(false, Some(Px4Mode::Hold), true));
        s.at(0, Input::Connected { airborne: None });
        assert!(s.at(10, Input::Team(leg(7, false, false))).is_empty());
        s.at(10, Input::Done(Command::WaitArmable, Ok(())));
        s.at(10, Input::Done(Command::Arm, Ok(())));
        s.at(10, view(true, Some(Px4Mode::Hold), true));
        s.at(10, Input::Done(offboard_cmd(500, true), Ok(())));
        s.at(10, view(true, Some(Px4Mode::Offboard), true));
        let a = s.at(10, Input::Loop(LoopEvent::ClimbDone));
        assert!(matches!(a.last(), Some(Action::Leg { id: 7, .. })), "{a:?}");
    }

    #[test]
    fn the_team_failsafes_land() {
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, true);
        s.at(10, Input::Team(leg(1, false, false)));
        s.at(10, Input::Loop(LoopEvent::LegComplete(1)));
        let a = s.at(10, Input::Team(Instruction::ServerLost));
        s.lands(&a);
        assert_eq!(
            s.sup.abort_reason(),
            Some("the allocation server has been silent for 5 s: landing")
        );
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, true);
        let a = s.at(10, Input::TeamStopped);
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), Some("team client stopped"));
    }

    #[test]
    fn a_stalled_or_ended_control_loop_lands() {
        let mut s = Sim::to_guiding(TakeoffKind::Autopilot, false);
        s.at(250, Input::Tick { decisions: 10 });
        assert!(ran(&s.at(750, Input::Tick { decisions: 10 })).is_empty());
        let a = s.at(250, Input::Tick { decisions: 10 });
        s.lands(&a);
        assert!(s
            .sup
            .abort_reason()
            .is_some_and(|r| r.starts_with("the control loop stalled")));
        let mut s = Sim::to_guiding(TakeoffKind::Autopilot, false);
        let a = s.at(10, Input::LoopEnded);
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), Some("control loop ended"));
    }

    /// Ticks 250 ms apart with decisions coming, `count` of them from decision `n`; every
    /// action they gave.
    fn tick_for(s: &mut Sim, n: &mut u64, count: usize) -> Vec<Action> {
        let mut all = Vec::new();
        for _ in 0..count {
            *n += 1;
            all.extend(s.at(250, Input::Tick { decisions: *n }));
        }
        all
    }

    #[test]
    fn the_mission_timeout_counts_from_guiding_and_flies_home_before_it_lands() {
        for takeoff in [TakeoffKind::Autopilot, TakeoffKind::Offboard] {
            let mut s = Sim::to_guiding(takeoff, false);
            let mut n = 0;
            let a = tick_for(&mut s, &mut n, 1199);
            assert!(a.is_empty(), "nothing before 300 s: {a:?}");
            let a = tick_for(&mut s, &mut n, 1);
            // The time runs out: no landing where it is, the loop flies home.
            assert!(ran(&a).is_empty(), "{a:?}");
            assert!(a.contains(&Action::LoopPhase(Phase::Homing)), "{a:?}");
            assert!(has_event(&a, "mission_timeout"), "{a:?}");
            assert_eq!(s.phase(), FlightPhase::Homing);
            // Home after another minute: landed as at the mission's end, the timeout said.
            assert!(ran(&tick_for(&mut s, &mut n, 240)).is_empty());
            let a = s.at(10, Input::Loop(LoopEvent::MissionComplete));
            assert!(has_event(&a, "mission_complete"), "{a:?}");
            s.lands(&a);
            assert_eq!(
                s.sup.abort_reason(),
                Some("mission timeout 300 s: flew home the way it came")
            );
        }
    }

    #[test]
    fn not_home_as_long_again_after_the_timeout_lands_where_it_is() {
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, false);
        let mut n = 0;
        tick_for(&mut s, &mut n, 1200);
        assert_eq!(s.phase(), FlightPhase::Homing);
        let a = tick_for(&mut s, &mut n, 1199);
        assert!(ran(&a).is_empty(), "{a:?}");
        // 300 s more: the autopilot lands it at once (no descent over a pad it never reached).
        let a = tick_for(&mut s, &mut n, 1);
        assert_eq!(ran(&a), vec![Command::Land], "{a:?}");
        assert!(!a.contains(&Action::LoopPhase(Phase::Descending)), "{a:?}");
        s.lands(&a);
        assert_eq!(
            s.sup.abort_reason(),
            Some("mission timeout 300 s, and not home 300 s later: landing where it is")
        );
    }

    #[test]
    fn a_team_mission_lands_at_its_timeout_where_it_is() {
        let mut s = Sim::to_guiding(TakeoffKind::Autopilot, true);
        let mut n = 0;
        let a = tick_for(&mut s, &mut n, 1200);
        assert_eq!(ran(&a), vec![Command::Land], "{a:?}");
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), Some("mission timeout 300 s"));
    }

    #[test]
    fn signals_and_crashes_land_from_any_phase_and_the_first_reason_stands() {
        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        s.at(0, Input::Connected { airborne: None });
        let a = s.at(10, Input::Signal("terminated (SIGTERM)"));
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), Some("terminated (SIGTERM)"));

        let mut s = Sim::new(TakeoffKind::Autopilot, false);
        s.at(0, Input::Connected { airborne: None });
        // On the ground a crash report is not ours to act on.
        assert!(s.at(10, Input::Collision).is_empty());

        let mut s = Sim::to_guiding(TakeoffKind::Autopilot, false);
        let a = s.at(10, Input::Collision);
        assert_eq!(ran(&a), vec![Command::Land]);
        // Landing already: a later reason changes nothing.
        assert!(s.at(10, Input::Signal("interrupted (Ctrl-C)")).is_empty());
        assert!(s.at(10, view(false, Some(Px4Mode::Land), true)).is_empty());
        s.lands(&a);
        assert_eq!(s.sup.abort_reason(), Some("collision"));
    }

    #[test]
    fn the_offboard_take_off_lands_through_a_descent_over_the_pad() {
        // The mission's end after an offboard take-off: the loop descends, then the autopilot
        // lands; after the autopilot's take-off, the autopilot lands at once.
        for takeoff in [TakeoffKind::Autopilot, TakeoffKind::Offboard] {
            let mut s = Sim::to_guiding(takeoff, false);
            let a = s.at(10, Input::Loop(LoopEvent::MissionComplete));
            assert_eq!(s.phase(), FlightPhase::Landing);
            match takeoff {
                TakeoffKind::Autopilot => assert_eq!(ran(&a), vec![Command::Land]),
                TakeoffKind::Offboard => {
                    assert_eq!(ran(&a), vec![], "{a:?}");
                    assert!(a.contains(&Action::LoopPhase(Phase::Descending)), "{a:?}");
                    // Nothing else the loop says lands it early, nor twice.
                    assert!(ran(&s.at(10, Input::Loop(LoopEvent::Recovered))).is_empty());
                    let a = s.at(10, Input::Loop(LoopEvent::DescentDone));
                    assert_eq!(ran(&a), vec![Command::Land]);
                    assert!(ran(&s.at(10, Input::Loop(LoopEvent::DescentDone))).is_empty());
                }
            }
        }
        // A descent that does not get down lands by the autopilot after DESCENT_WAIT.
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, false);
        s.at(10, Input::Loop(LoopEvent::MissionComplete));
        let wait = DESCENT_WAIT.as_millis() as u64;
        assert!(ran(&s.at(wait - 100, Input::Tick { decisions: 1 })).is_empty());
        let a = s.at(200, Input::Tick { decisions: 2 });
        assert!(has_event(&a, "descent_timeout"), "{a:?}");
        assert_eq!(ran(&a), vec![Command::Land]);
        // Sensors stale in the descent: the autopilot lands from there at once.
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, false);
        s.at(10, Input::Loop(LoopEvent::MissionComplete));
        let a = s.at(10, Input::Loop(LoopEvent::LandNow("sensors stale")));
        assert_eq!(ran(&a), vec![Command::Land]);
        // A failsafe after an offboard take-off lands at once (the loop may be the cause).
        let mut s = Sim::to_guiding(TakeoffKind::Offboard, false);
        let a = s.at(10, Input::Loop(LoopEvent::LandNow("sensors stale")));
        assert_eq!(ran(&a), vec![Command::Land]);
    }
}
