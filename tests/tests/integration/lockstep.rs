//! The lockstep API: the same endpoint and simulation, stepped by the test instead of a clock.

use mavlink::dialects::common::*;
use mavlink_bridge::codec::{decode_datagram, DecodeStats, Encoder};
use sitl::commander::FlightMode;
use sitl::endpoint::{Endpoint, LinkKind};
use sitl::sim::{Sim, SimConfig};
use world::World;

struct Harness {
    sim: Sim,
    ep: Endpoint,
    enc: Encoder,
    acks: Vec<COMMAND_ACK_DATA>,
}

impl Harness {
    /// A disarmed vehicle in `world`, one onboard link, a ground station as system 255.
    fn new(world: World) -> Self {
        Self {
            sim: Sim::new(world, SimConfig::default()).expect("sim"),
            ep: Endpoint::new(1, &[LinkKind::Onboard], FlightMode::Hold),
            enc: Encoder::new(255, 190),
            acks: Vec::new(),
        }
    }

    fn send(&mut self, msg: MavMessage) {
        let mut buf = Vec::new();
        self.enc.encode(&msg, &mut buf);
        self.ep.receive(0, &buf, &mut self.sim);
        self.collect();
    }

    fn collect(&mut self) {
        let mut out = Vec::new();
        let mut frames = Vec::new();
        self.ep
            .take_outgoing(0, &mut out, |f| frames.push(f.to_vec()));
        for f in frames {
            let mut st = DecodeStats::default();
            decode_datagram(&f, &mut st, |fr| {
                if let MavMessage::COMMAND_ACK(a) = fr.msg {
                    self.acks.push(a);
                }
            });
        }
    }

    fn command(&mut self, command: MavCmd, p: [f32; 7]) -> MavResult {
        self.send(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command,
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param7: p[6],
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }));
        self.acks
            .pop()
            .expect("every command is acknowledged")
            .result
    }

    fn velocity(&mut self, vx: f32, vy: f32, vz: f32) {
        self.send(MavMessage::SET_POSITION_TARGET_LOCAL_NED(
            SET_POSITION_TARGET_LOCAL_NED_DATA {
                vx,
                vy,
                vz,
                type_mask: PositionTargetTypemask::from_bits_truncate(0x05C7),
                target_system: 1,
                target_component: 1,
                coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            },
        ));
    }

    /// Steps `seconds` of simulated time, streaming a velocity at 50 Hz if given.
    fn run(&mut self, seconds: f64, vel: Option<[f32; 3]>) {
        let steps = (seconds / self.sim.dt_s()).round() as u64;
        for i in 0..steps {
            if let (Some(v), 0) = (vel, i % 5) {
                self.velocity(v[0], v[1], v[2]);
            }
            self.sim.step();
            self.ep.tick(&mut self.sim);
            self.collect();
        }
    }
}

#[test]
fn lockstep_flight_advances_only_when_stepped() {
    let world = World::from_toml(
        "name = \"open\"\nfloor_height_m = 0.0\n[[starts]]\nname = \"s\"\npos_m = [0.0, 0.0]\n",
    )
    .expect("map");
    let mut h = Harness::new(world);
    let wall = std::time::Instant::now();
    let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    // As PX4 SIH: pre-arm checks fail for the first seconds after boot.
    assert_eq!(
        h.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    h.run(4.5, None);
    assert_eq!(
        h.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let nan = f32::NAN;
    assert_eq!(
        h.command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [nan, 0.0, 0.0, nan, nan, nan, 2.0]
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    h.run(5.0, None);
    assert_eq!(h.sim.commander.mode(), FlightMode::Hold);
    assert!((h.sim.vehicle.state.pos_ned_m.z + 2.0).abs() < 0.15);
    // Nothing moves between steps.
    let frozen = h.sim.vehicle.state.clone();
    std::thread::sleep(std::time::Duration::from_millis(50));
    assert_eq!(h.sim.vehicle.state, frozen);

    // DO_SET_MODE is answered twice, as PX4 v1.16 does: ACCEPTED, then the real result.
    let offboard = [129.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    h.acks.clear();
    assert_eq!(
        h.command(MavCmd::MAV_CMD_DO_SET_MODE, offboard),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
        "no setpoint yet"
    );
    assert_eq!(
        h.acks.iter().map(|a| a.result).collect::<Vec<_>>(),
        vec![MavResult::MAV_RESULT_ACCEPTED]
    );
    // MAVSDK's sequence: one setpoint, the switch half a second later.
    h.velocity(0.0, 0.0, 0.0);
    h.run(0.5, None);
    assert_eq!(
        h.command(MavCmd::MAV_CMD_DO_SET_MODE, offboard),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(h.sim.commander.mode(), FlightMode::Offboard);
    // 1 m/s north for 5 s: the lag delays but does not lose distance.
    h.run(5.0, Some([1.0, 0.0, 0.0]));
    h.run(3.0, Some([0.0, 0.0, 0.0]));
    let x = h.sim.vehicle.state.pos_ned_m.x;
    assert!((x - 5.0).abs() < 0.2, "x = {x}");
    // 60 simulated seconds of hover and landing.
    assert_eq!(
        h.command(MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]),
        MavResult::MAV_RESULT_ACCEPTED
    );
    h.run(60.0, None);
    assert!(!h.sim.commander.armed(), "auto-disarmed after landing");
    assert!(h.sim.crashes().is_empty());
    assert!(h.sim.now_s() > 77.0);
    // Reported for information only; the machine is noisy, so no bound is asserted.
    eprintln!(
        "lockstep: {:.0} simulated s in {:.2} wall s",
        h.sim.now_s(),
        wall.elapsed().as_secs_f64()
    );
}

/// PX4 v1.16 has no MAVLink signing: after a SETUP_SIGNING it still answers unsigned commands
/// (measured on SIH with `scripts/signing_probe.py`). The stand-in without a key does the same.
#[test]
fn without_a_key_setup_signing_is_ignored_as_px4_v1_16_does() {
    let mut h = Harness::new(World::default_arena());
    h.send(MavMessage::SETUP_SIGNING(SETUP_SIGNING_DATA {
        initial_timestamp: 1,
        target_system: 1,
        target_component: 1,
        secret_key: [7; 32],
    }));
    // An unsigned command is still answered.
    let disarm = [0.0; 7];
    assert_eq!(
        h.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, disarm),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(h.ep.stats(0).signing, Default::default());
}
