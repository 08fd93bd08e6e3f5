//! The lockstep simulation: world, vehicle and commander advanced together by fixed steps.
//!
//! Nothing here reads a clock: the world advances only when [`Sim::step`] is called, so tests
//! and training run as fast as the CPU allows. The real-time runner calls the same `step`.

use crate::commander::{Commander, CommanderEvent};
use crate::estimate::{Estimate, EstimateParams};
use crate::params::Params;
use crate::vehicle::{CrashCause, StepEvent, Vehicle, VehicleParams};
use world::World;

/// Battery drain while armed, fraction of capacity per second (about 20 minutes of flight).
const BATTERY_DRAIN_PER_S: f64 = 1.0 / 1200.0;

/// Configuration of a simulation.
#[derive(Debug, Clone)]
pub struct SimConfig {
    /// Vehicle model parameters.
    pub vehicle: VehicleParams,
    /// Initial PX4 parameters.
    pub params: Params,
    /// Physics step, seconds.
    pub dt_s: f64,
    /// Index of the map's start pose to begin at.
    pub start_index: usize,
    /// Seconds after start before the pre-arm checks pass (PX4 SIH: about 4 s).
    pub health_after_s: f64,
    /// How far the autopilot's estimate is off the truth (exact by default).
    pub estimate: EstimateParams,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            vehicle: VehicleParams::default(),
            params: Params::default(),
            dt_s: 0.0025,
            start_index: 0,
            health_after_s: 4.0,
            estimate: EstimateParams::default(),
        }
    }
}

impl SimConfig {
    /// The real-time stand-in's default: the autopilot flies on, and reports, an estimate off
    /// the truth as PX4 SIH's EKF2 is ([`EstimateParams::PX4_SIH`] with its velocity-tracking
    /// error), both seeded from `seed`. The lockstep default stays exact, so training and the
    /// falsifier draw their own errors.
    pub fn px4_sih_estimate(seed: u64) -> Self {
        Self {
            vehicle: VehicleParams {
                hold_noise_m_s: crate::estimate::PX4_SIH_TRACKING_M_S,
                hold_noise_seed: seed.wrapping_add(1000),
                ..VehicleParams::default()
            },
            estimate: EstimateParams {
                seed: seed.wrapping_add(2000),
                ..EstimateParams::PX4_SIH
            },
            ..Self::default()
        }
    }
}

/// Why a simulation could not be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// The start index names no start pose of the map.
    #[error("start pose {index} does not exist (the map has {count})")]
    NoSuchStart {
        /// Index asked for.
        index: usize,
        /// Number of start poses in the map.
        count: usize,
    },
    /// The physics step is not a positive finite number below 0.1 s.
    #[error("physics step {0} s must be in (0, 0.1]")]
    BadStep(f64),
}

/// A crash as recorded by the simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct CrashRecord {
    /// Simulation time of the crash, seconds.
    pub time_s: f64,
    /// What was hit.
    pub cause: CrashCause,
}

/// World, vehicle and commander stepped in lockstep.
#[derive(Debug, Clone)]
pub struct Sim {
    /// The map.
    pub world: World,
    /// The vehicle (true state).
    pub vehicle: Vehicle,
    /// PX4-like mode logic: it flies on the estimate, as PX4 does.
    pub commander: Commander,
    estimate: Estimate,
    now_s: f64,
    dt_s: f64,
    battery: f64,
    events: Vec<CommanderEvent>,
    crashes: Vec<CrashRecord>,
}

impl Sim {
    /// Builds a simulation with the vehicle on the ground at a start pose.
    ///
    /// # Errors
    /// [`SimError`] for a start index the map lacks or a bad step.
    pub fn new(world: World, config: SimConfig) -> Result<Self, SimError> {
        if !(config.dt_s > 0.0 && config.dt_s <= 0.1) {
            return Err(SimError::BadStep(config.dt_s));
        }
        let start = world
            .starts
            .get(config.start_index)
            .ok_or(SimError::NoSuchStart {
                index: config.start_index,
                count: world.starts.len(),
            })?
            .clone();
        let vehicle = Vehicle::on_surface(
            config.vehicle,
            world.start_ground_m(&start),
            start.north_m,
            start.east_m,
            start.yaw_rad,
        );
        let commander =
            Commander::new(config.params, &vehicle.state).ready_from(config.health_after_s);
        let estimate = Estimate::new(config.estimate, &vehicle.state);
        Ok(Self {
            world,
            vehicle,
            commander,
            estimate,
            now_s: 0.0,
            dt_s: config.dt_s,
            battery: 1.0,
            events: Vec::with_capacity(16),
            crashes: Vec::new(),
        })
    }

    /// Simulation time, seconds since start.
    pub fn now_s(&self) -> f64 {
        self.now_s
    }

    /// Physics step, seconds.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// Remaining battery, fraction 0..1.
    pub fn battery(&self) -> f64 {
        self.battery
    }

    /// Crashes so far (at most one per flight: a crashed vehicle stays down).
    pub fn crashes(&self) -> &[CrashRecord] {
        &self.crashes
    }

    /// What the autopilot believes now (its estimate): what it flies on and reports.
    pub fn believed(&self) -> &crate::vehicle::VehicleState {
        self.estimate.believed()
    }

    /// What the sensors see now.
    pub fn scene(&self) -> crate::sensors::Scene<'_> {
        crate::sensors::Scene {
            world: &self.world,
            vehicle: &self.vehicle.state,
            now_s: self.now_s,
            armed: self.commander.armed(),
        }
    }

    /// Advances the world by one physics step.
    pub fn step(&mut self) {
        let actuation = self
            .commander
            .step(self.now_s, self.estimate.believed(), &mut self.events);
        let event = self.vehicle.step(&self.world, actuation, self.dt_s);
        self.estimate.update(
            &self.vehicle.state,
            self.vehicle.tracking_error_m_s(),
            self.dt_s,
        );
        self.now_s += self.dt_s;
        if let StepEvent::Crashed(cause) = &event {
            if self.commander.crashed().is_none() {
                self.crashes.push(CrashRecord {
                    time_s: self.now_s,
                    cause: cause.clone(),
                });
            }
        }
        self.commander
            .on_vehicle_event(self.now_s, &event, &mut self.events);
        if self.commander.armed() {
            self.battery = (self.battery - BATTERY_DRAIN_PER_S * self.dt_s).max(0.0);
        }
    }

    /// Advances the world by whole steps covering `seconds`.
    pub fn run_for(&mut self, seconds: f64) {
        let steps = (seconds / self.dt_s).round().max(0.0) as u64;
        for _ in 0..steps {
            self.step();
        }
    }

    /// Records an event raised outside `step` (by a command handler).
    pub fn events_mut(&mut self) -> &mut Vec<CommanderEvent> {
        &mut self.events
    }

    /// Moves the events raised since the last call into `out`.
    pub fn drain_events(&mut self, out: &mut Vec<CommanderEvent>) {
        out.append(&mut self.events);
    }

    /// Splits the simulation into the parts a command handler needs at once: the commander,
    /// what it believes, its events and the battery.
    pub fn parts_mut(
        &mut self,
    ) -> (
        &mut Commander,
        &crate::vehicle::VehicleState,
        &mut Vec<CommanderEvent>,
        f64,
    ) {
        (
            &mut self.commander,
            self.estimate.believed(),
            &mut self.events,
            self.battery,
        )
    }
}

/// The sensor suite polled on the built-in model: here, not in `sensors`, which the model
/// imports (a test there would import the model back).
#[cfg(test)]
mod sensor_tests {
    use super::{Sim, SimConfig};
    use crate::sensors::{LatestSamples, SensorConfig, SensorSuite};
    use perception::samples::Validate;
    use world::World;

    #[test]
    fn the_upward_ranger_sees_a_ceiling_and_nothing_else_does_overhead() {
        let mut world = World::default_arena();
        world.ceiling_height_m = Some(2.5);
        let mut sim = Sim::new(world, SimConfig::default()).expect("sim");
        let mut suite = SensorSuite::new(SensorConfig::default(), 0);
        let mut sink = LatestSamples::default();
        for _ in 0..(0.2 / sim.dt_s()).round() as usize {
            sim.step();
            suite.poll(&sim.scene(), &mut sink);
        }
        // On the ground, the ranger 0.2 m up: the ceiling 2.3 m above it along its axis,
        // farther along the slanted zones (at most 1 / cos 22.5 deg more).
        let up = sink.depth_up.expect("up");
        let valid: Vec<u16> = up.pixels().iter().copied().filter(|&mm| mm != 0).collect();
        assert!(valid.len() >= 60, "{valid:?}");
        assert!(
            valid.iter().all(|&mm| (2200..=2550).contains(&mm)),
            "{valid:?}"
        );
    }

    #[test]
    fn rates_and_validity_in_lockstep() {
        let mut sim = Sim::new(World::default_arena(), SimConfig::default()).expect("sim");
        let mut suite = SensorSuite::new(SensorConfig::default(), 0);
        let mut sink = LatestSamples::default();
        for _ in 0..(2.0 / sim.dt_s()).round() as usize {
            sim.step();
            suite.poll(&sim.scene(), &mut sink);
        }
        let [imu, scan, fwd, down, pose, up] = sink.counts;
        assert!((29..=31).contains(&up), "up {up}");
        assert!((395..=405).contains(&imu), "imu {imu}");
        assert!((19..=21).contains(&scan), "scan {scan}");
        assert!(
            (59..=61).contains(&fwd) && (59..=61).contains(&down),
            "{fwd} {down}"
        );
        assert!((59..=61).contains(&pose), "pose {pose}");
        let scan = sink.scan.expect("scan");
        assert_eq!(scan.validate(), Ok(()));
        assert_eq!(scan.count, 72);
        // At the pad (1.1, 1.1) facing north: the west wall is 1 m away at sector 54 (270 deg).
        assert!(
            (scan.ranges_m[54] - 1.0).abs() < 0.05,
            "{}",
            scan.ranges_m[54]
        );
        let down = sink.depth_down.expect("down");
        assert_eq!(down.validate(), Ok(()));
        // On the ground the downward camera (0.2 m up) sees the floor 0.2 m away.
        let centre = down.depth_mm[(12 * 32 + 16) as usize];
        assert!(centre == 0 || (150..=250).contains(&centre), "{centre}");
        // Open above: no zone of the upward ranger has a return within its 4 m.
        let up = sink.depth_up.expect("up");
        assert_eq!(up.validate(), Ok(()));
        assert!(up.pixels().iter().filter(|&&mm| mm != 0).count() <= 2);
        let imu = sink.imu.expect("imu");
        assert!((imu.accel_body_m_s2[2] + 9.81).abs() < 0.3);
        assert_eq!(sink.pose.expect("pose").validate(), Ok(()));
    }

    #[test]
    fn same_seed_same_samples() {
        let run = |seed| {
            let mut sim = Sim::new(World::default_arena(), SimConfig::default()).expect("sim");
            let mut suite = SensorSuite::new(
                SensorConfig {
                    seed,
                    ..SensorConfig::default()
                },
                0,
            );
            let mut sink = LatestSamples::default();
            for _ in 0..100 {
                sim.step();
                suite.poll(&sim.scene(), &mut sink);
            }
            (sink.imu, sink.pose)
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }
}
