//! Our geometry as Foxglove draws it: NED to the NWU `map` frame, the arena and the plan as
//! scene updates. The flight log uses these, and so does a ground station's view of a fleet
//! (`sar watch`), so both draw the same arena the same way.

use crate::mission::Waypoint;
use foxglove::schemas::{
    Color, CubePrimitive, LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate,
    SpherePrimitive, Timestamp, Vector3,
};
use world::{BoxKind, World};

/// A CLOCK_MONOTONIC time in ns as Foxglove's timestamp.
pub fn stamp(t_ns: u64) -> Option<Timestamp> {
    Some(Timestamp::new(
        u32::try_from(t_ns / 1_000_000_000).unwrap_or(u32::MAX),
        (t_ns % 1_000_000_000) as u32,
    ))
}

/// NED position to the NWU `map` frame.
pub fn nwu(p: [f32; 3]) -> Vector3 {
    Vector3 {
        x: f64::from(p[0]),
        y: -f64::from(p[1]),
        z: -f64::from(p[2]),
    }
}

/// Heading about NED down (clockwise) to a quaternion about NWU up.
pub fn yaw_quat(yaw_ned_rad: f32) -> Quaternion {
    let h = -f64::from(yaw_ned_rad) / 2.0;
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: h.sin(),
        w: h.cos(),
    }
}

/// An attitude NED-from-FRD (w, x, y, z) as NWU-from-FLU: both frames turn half a turn about
/// their x axes, which flips the sign of y and z.
pub fn nwu_quat(q: [f32; 4]) -> Quaternion {
    Quaternion {
        w: f64::from(q[0]),
        x: f64::from(q[1]),
        y: -f64::from(q[2]),
        z: -f64::from(q[3]),
    }
}

/// A NED position and an NWU attitude as a pose in `map`.
pub fn pose_nwu(p: [f32; 3], q: Quaternion) -> Option<Pose> {
    Some(Pose {
        position: Some(nwu(p)),
        orientation: Some(q),
    })
}

/// A colour.
pub fn rgba(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

/// The arena as Foxglove draws it (`/map`): its boxes and its goals.
pub fn map_scene(world: &World, t_ns: u64) -> SceneUpdate {
    let cubes = world
        .boxes
        .iter()
        .map(|b| {
            let c = [
                (b.min_m[0] + b.max_m[0]) / 2.0,
                (b.min_m[1] + b.max_m[1]) / 2.0,
                (b.min_m[2] + b.max_m[2]) / 2.0,
            ];
            let color = match b.kind {
                BoxKind::Wall => rgba(0.6, 0.6, 0.65, 0.6),
                BoxKind::Obstacle => rgba(0.9, 0.4, 0.2, 0.8),
                BoxKind::Platform => rgba(0.3, 0.6, 0.9, 0.5),
            };
            // Boxes are stored north, east, up.
            CubePrimitive {
                pose: Some(Pose {
                    position: Some(Vector3 {
                        x: c[0],
                        y: -c[1],
                        z: c[2],
                    }),
                    orientation: Some(Quaternion {
                        w: 1.0,
                        ..Quaternion::default()
                    }),
                }),
                size: Some(Vector3 {
                    x: b.max_m[0] - b.min_m[0],
                    y: b.max_m[1] - b.min_m[1],
                    z: b.max_m[2] - b.min_m[2],
                }),
                color,
            }
        })
        .collect();
    let spheres = world
        .goals
        .iter()
        .map(|g| SpherePrimitive {
            pose: pose_nwu(
                [
                    g.pos_ned_m.x as f32,
                    g.pos_ned_m.y as f32,
                    g.pos_ned_m.z as f32,
                ],
                Quaternion {
                    w: 1.0,
                    ..Quaternion::default()
                },
            ),
            size: Some(Vector3 {
                x: 0.25,
                y: 0.25,
                z: 0.25,
            }),
            color: rgba(0.1, 0.9, 0.2, 1.0),
        })
        .collect();
    let entity = |id: &str| SceneEntity {
        timestamp: stamp(t_ns),
        frame_id: "map".into(),
        id: id.into(),
        frame_locked: true,
        ..SceneEntity::default()
    };
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![
            SceneEntity {
                cubes,
                ..entity(&world.name)
            },
            SceneEntity {
                spheres,
                ..entity("goals")
            },
        ],
    }
}

/// The planned waypoints as a line through them (`/mission/plan`).
pub fn plan_scene(waypoints: &[Waypoint], t_ns: u64) -> SceneUpdate {
    let points = waypoints
        .iter()
        .map(|w| Point3 {
            x: f64::from(w.pos_ned_m[0]),
            y: -f64::from(w.pos_ned_m[1]),
            z: -f64::from(w.pos_ned_m[2]),
        })
        .collect();
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            timestamp: stamp(t_ns),
            frame_id: "map".into(),
            id: "plan".into(),
            frame_locked: true,
            lines: vec![LinePrimitive {
                r#type: 0,
                pose: pose_nwu(
                    [0.0; 3],
                    Quaternion {
                        w: 1.0,
                        ..Quaternion::default()
                    },
                ),
                thickness: 0.04,
                scale_invariant: false,
                points,
                color: rgba(1.0, 0.85, 0.1, 0.9),
                ..LinePrimitive::default()
            }],
            ..SceneEntity::default()
        }],
    }
}
