//! Shared helpers: start a stand-in vehicle on loopback and connect a bridge to it.

#![allow(dead_code)]

use mavlink_bridge::{BridgeConfig, Vehicle};
use sitl::runner::{start, SitlHandle, SitlOptions};
use std::time::Duration;
use world::World;

/// An open 30 m x 30 m floor with the start in the middle, for manoeuvres away from walls.
pub const OPEN_FLOOR: &str = r#"
name = "open_floor"
floor_height_m = 0.0
[[starts]]
name = "centre"
pos_m = [0.0, 0.0]
"#;

/// A floor with one wall 3 m east of the start, to fly into.
pub const ONE_WALL: &str = r#"
name = "one_wall"
floor_height_m = 0.0
[[boxes]]
name = "east_wall"
kind = "wall"
min_m = [-5.0, 3.0, 0.0]
max_m = [5.0, 3.2, 2.4]
[[starts]]
name = "centre"
pos_m = [0.0, 0.0]
"#;

/// Starts a stand-in vehicle on PX4 instance `instance` with the given map, its estimate exact.
pub async fn start_sitl(instance: u8, map: &str) -> SitlHandle {
    // The bridge's tests check telemetry against the truth (a square's corners, a hover's
    // stop): the autopilot's estimate is exact here. The conformance suite and the missions
    // fly the stand-in's default, PX4 SIH's imperfect estimate.
    start_sitl_with(instance, map, sitl::sim::SimConfig::default()).await
}

/// Starts a stand-in vehicle on PX4 instance `instance` with the given map and simulation.
pub async fn start_sitl_with(instance: u8, map: &str, sim: sitl::sim::SimConfig) -> SitlHandle {
    let world = World::from_toml(map).expect("test map");
    start(
        world,
        SitlOptions {
            instance,
            sim,
            ..SitlOptions::default()
        },
    )
    .await
    .expect("sitl starts")
}

/// Connects a bridge the way MAVSDK does: listening where the offboard link sends.
pub async fn connect(sitl: &SitlHandle) -> Vehicle {
    let url = format!("udpin:127.0.0.1:{}", sitl.ports.onboard_remote);
    let v = Vehicle::connect(
        &url,
        BridgeConfig {
            system_id: sitl.system_id,
            ..BridgeConfig::default()
        },
    )
    .await
    .expect("bridge connects");
    v.wait_connected(Duration::from_secs(5))
        .await
        .expect("vehicle seen");
    // The stand-in, as PX4, fails its pre-arm checks for a few seconds after boot.
    v.wait_armable(Duration::from_secs(10))
        .await
        .expect("pre-arm checks pass");
    v
}

/// Horizontal distance between two NED points, metres.
pub fn dist_xy(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}
