//! The simulated world: a floor, axis-aligned boxes, goals and start poses, loaded from TOML.
//!
//! Map files use the map frame: `x` north, `y` east, heights up (metres). The simulator works
//! in local NED, whose origin is the map origin; the only conversion is `z_ned = -height`.

use nalgebra::Vector3;
use serde::Deserialize;
use std::path::Path;

/// The default arena, modelled on the SAR paper's test structure (see `maps/README.md`).
pub const DEFAULT_ARENA_TOML: &str = include_str!("../maps/sar_arena.toml");

/// Why a map could not be loaded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MapError {
    /// The file could not be read.
    #[error("cannot read map file {path}: {source}")]
    Io {
        /// Path of the file.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The TOML did not parse or a field had the wrong type; the message names the field.
    #[error("map file is not valid: {0}")]
    Syntax(String),
    /// A field parsed but its value is not acceptable.
    #[error("map field `{field}`: {reason}")]
    Invalid {
        /// Dotted path of the offending field, e.g. `boxes[2].max_m`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
}

/// What a box stands for; only used for reporting and drawing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoxKind {
    /// A wall of the structure.
    Wall,
    /// A free-standing obstacle.
    Obstacle,
    /// A raised floor the vehicle may land or hover on.
    Platform,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMap {
    name: String,
    floor_height_m: f64,
    #[serde(default)]
    ceiling_height_m: Option<f64>,
    #[serde(default)]
    boxes: Vec<RawBox>,
    #[serde(default)]
    goals: Vec<RawGoal>,
    starts: Vec<RawStart>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBox {
    name: String,
    kind: BoxKind,
    min_m: [f64; 3],
    max_m: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGoal {
    name: String,
    pos_m: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStart {
    name: String,
    /// `[north, east]`, or `[north, east, up]` to stand on the first surface below `up`.
    pos_m: Vec<f64>,
    #[serde(default)]
    yaw_deg: f64,
}

/// A team-mate's airframe, half its width, metres: the box the SITL renders for it and the
/// body whose returns the onboard map holds briefly (`flight::safety::local_map`).
pub const TEAM_MATE_HALF_WIDTH_M: f64 = 0.3;
/// ... its height above its feet, metres.
pub const TEAM_MATE_HEIGHT_M: f64 = 0.5;

/// An axis-aligned box in the map frame (x north, y east, z up).
#[derive(Debug, Clone, PartialEq)]
pub struct MapBox {
    /// Name from the map file.
    pub name: String,
    /// What the box represents.
    pub kind: BoxKind,
    /// Minimum corner, map frame (x north, y east, z up), metres.
    pub min_m: [f64; 3],
    /// Maximum corner, map frame (x north, y east, z up), metres.
    pub max_m: [f64; 3],
}

/// A named point to fly to.
#[derive(Debug, Clone, PartialEq)]
pub struct Goal {
    /// Name from the map file.
    pub name: String,
    /// Position in local NED, metres (z negative above the floor).
    pub pos_ned_m: Vector3<f64>,
}

/// A named take-off pose on the floor or a platform.
#[derive(Debug, Clone, PartialEq)]
pub struct StartPose {
    /// Name from the map file.
    pub name: String,
    /// North, metres.
    pub north_m: f64,
    /// East, metres.
    pub east_m: f64,
    /// Heading, radians clockwise from north.
    pub yaw_rad: f64,
    /// Height given in the map file, metres up: the pose stands on the first surface below
    /// it (under a table, a shelf). None: on the topmost surface there.
    pub up_m: Option<f64>,
}

/// A validated map.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// Name of the map.
    pub name: String,
    /// Height of the floor, metres up.
    pub floor_height_m: f64,
    /// Height of a ceiling over the whole map, metres up (None: open above). A ceiling over
    /// part of the map is a box.
    pub ceiling_height_m: Option<f64>,
    /// Walls, obstacles and platforms.
    pub boxes: Vec<MapBox>,
    /// Goals in mission order.
    pub goals: Vec<Goal>,
    /// Start poses; the first is the default.
    pub starts: Vec<StartPose>,
    /// Other vehicles of a team, as boxes around them: set by the runner while it flies
    /// several vehicles in one world, never from a map file. Sensors see them and touching
    /// one is a crash, like any box.
    pub movers: Vec<MapBox>,
}

/// Where the vehicle's collision sphere touches the world, if it does.
#[derive(Debug, Clone, PartialEq)]
pub enum Contact {
    /// The sphere intersects the named box (`ceiling` for the map's ceiling).
    Box(String),
}

/// The name a contact with the map's ceiling carries.
pub const CEILING: &str = "ceiling";

fn finite3(field: &str, v: &[f64]) -> Result<(), MapError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(MapError::Invalid {
            field: field.to_string(),
            reason: "every coordinate must be a finite number".into(),
        })
    }
}

impl World {
    /// Parses and validates a map from TOML text.
    ///
    /// # Errors
    /// [`MapError::Syntax`] for TOML or type errors, [`MapError::Invalid`] naming the field
    /// for values out of range (empty boxes, goals inside boxes, no start pose, ...).
    pub fn from_toml(text: &str) -> Result<Self, MapError> {
        let raw: RawMap = toml::from_str(text).map_err(|e| MapError::Syntax(e.to_string()))?;
        Self::validate(raw)
    }

    /// Reads and validates a map file.
    ///
    /// # Errors
    /// As [`World::from_toml`], plus [`MapError::Io`] when the file cannot be read.
    pub fn from_file(path: &Path) -> Result<Self, MapError> {
        let text = std::fs::read_to_string(path).map_err(|source| MapError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text)
    }

    /// The bundled default arena.
    pub fn default_arena() -> Self {
        // The bundled map is checked by a unit test, so this cannot fail at run time.
        Self::from_toml(DEFAULT_ARENA_TOML).unwrap_or_else(|e| panic!("bundled arena: {e}"))
    }

    fn validate(raw: RawMap) -> Result<Self, MapError> {
        if !raw.floor_height_m.is_finite() {
            return Err(MapError::Invalid {
                field: "floor_height_m".into(),
                reason: "must be a finite number".into(),
            });
        }
        if let Some(c) = raw.ceiling_height_m {
            if !(c.is_finite() && c > raw.floor_height_m + 0.5) {
                return Err(MapError::Invalid {
                    field: "ceiling_height_m".into(),
                    reason: format!("{c} must be a finite number over 0.5 m above the floor"),
                });
            }
        }
        let mut boxes = Vec::with_capacity(raw.boxes.len());
        for (i, b) in raw.boxes.into_iter().enumerate() {
            finite3(&format!("boxes[{i}].min_m"), &b.min_m)?;
            finite3(&format!("boxes[{i}].max_m"), &b.max_m)?;
            if (0..3).any(|k| b.max_m[k] <= b.min_m[k]) {
                return Err(MapError::Invalid {
                    field: format!("boxes[{i}].max_m"),
                    reason: "must exceed min_m on every axis".into(),
                });
            }
            boxes.push(MapBox {
                name: b.name,
                kind: b.kind,
                min_m: b.min_m,
                max_m: b.max_m,
            });
        }
        if raw.starts.is_empty() {
            return Err(MapError::Invalid {
                field: "starts".into(),
                reason: "at least one start pose is required".into(),
            });
        }
        let mut world = World {
            name: raw.name,
            floor_height_m: raw.floor_height_m,
            ceiling_height_m: raw.ceiling_height_m,
            boxes,
            goals: Vec::new(),
            starts: Vec::new(),
            movers: Vec::new(),
        };
        for (i, s) in raw.starts.into_iter().enumerate() {
            let field = format!("starts[{i}].pos_m");
            finite3(&field, &s.pos_m)?;
            let (north_m, east_m, up_m) = match s.pos_m[..] {
                [n, e] => (n, e, None),
                [n, e, u] => (n, e, Some(u)),
                _ => {
                    return Err(MapError::Invalid {
                        field,
                        reason: "must be [north, east] or [north, east, up]".into(),
                    })
                }
            };
            if !s.yaw_deg.is_finite() {
                return Err(MapError::Invalid {
                    field: format!("starts[{i}].yaw_deg"),
                    reason: "must be a finite number".into(),
                });
            }
            let start = StartPose {
                name: s.name,
                north_m,
                east_m,
                yaw_rad: s.yaw_deg.to_radians(),
                up_m,
            };
            let ground = world.start_ground_m(&start);
            let probe = Vector3::new(north_m, east_m, -ground);
            if let Some(Contact::Box(name)) = world.sphere_contact(&probe, 0.05) {
                return Err(MapError::Invalid {
                    field,
                    reason: format!("lies inside box `{name}`"),
                });
            }
            world.starts.push(start);
        }
        for (i, g) in raw.goals.into_iter().enumerate() {
            finite3(&format!("goals[{i}].pos_m"), &g.pos_m)?;
            let pos_ned_m = Vector3::new(g.pos_m[0], g.pos_m[1], -g.pos_m[2]);
            if world.inside_any_box(&pos_ned_m).is_some() {
                return Err(MapError::Invalid {
                    field: format!("goals[{i}].pos_m"),
                    reason: "lies inside a box".into(),
                });
            }
            if g.pos_m[2] <= world.floor_height_m {
                return Err(MapError::Invalid {
                    field: format!("goals[{i}].pos_m"),
                    reason: "must be above the floor".into(),
                });
            }
            if world.ceiling_height_m.is_some_and(|c| g.pos_m[2] >= c) {
                return Err(MapError::Invalid {
                    field: format!("goals[{i}].pos_m"),
                    reason: "must be below the ceiling".into(),
                });
            }
            world.goals.push(Goal {
                name: g.name,
                pos_ned_m,
            });
        }
        Ok(world)
    }

    /// The map's boxes and the team-mates' ([`World::movers`]).
    pub fn solid_boxes(&self) -> impl Iterator<Item = &MapBox> {
        self.boxes.iter().chain(self.movers.iter())
    }

    /// Places a box around each team-mate (positions local NED, body origin at the feet):
    /// [`TEAM_MATE_HALF_WIDTH_M`] either side, from the feet to [`TEAM_MATE_HEIGHT_M`] above.
    /// Reuses the boxes when the count is unchanged.
    pub fn set_movers(&mut self, positions_ned_m: &[Vector3<f64>]) {
        if self.movers.len() != positions_ned_m.len() {
            self.movers = (0..positions_ned_m.len())
                .map(|i| MapBox {
                    name: format!("team-mate {i}"),
                    kind: BoxKind::Obstacle,
                    min_m: [0.0; 3],
                    max_m: [0.0; 3],
                })
                .collect();
        }
        for (b, p) in self.movers.iter_mut().zip(positions_ned_m) {
            let w = TEAM_MATE_HALF_WIDTH_M;
            b.min_m = [p.x - w, p.y - w, -p.z];
            b.max_m = [p.x + w, p.y + w, -p.z + TEAM_MATE_HEIGHT_M];
        }
    }

    /// Height (up, metres) of the topmost surface at a plan point: the floor or the top of
    /// the highest box whose footprint contains it. What stands under an overhang is
    /// [`World::surface_below_m`]'s.
    pub fn ground_height_m(&self, north_m: f64, east_m: f64) -> f64 {
        self.surface_below_m(north_m, east_m, f64::INFINITY)
    }

    /// Height (up, metres) of the first surface at or below `up_m` at a plan point: the floor
    /// or the highest box top there that is not above `up_m`. Under a beam, a shelf or a
    /// table this is the floor, not the top of what hangs over it.
    pub fn surface_below_m(&self, north_m: f64, east_m: f64, up_m: f64) -> f64 {
        self.boxes
            .iter()
            .filter(|b| {
                b.max_m[2] <= up_m
                    && (b.min_m[0]..=b.max_m[0]).contains(&north_m)
                    && (b.min_m[1]..=b.max_m[1]).contains(&east_m)
            })
            .map(|b| b.max_m[2])
            .fold(self.floor_height_m, f64::max)
    }

    /// Height (up, metres) of the surface a start pose stands on: below its `up_m` when the
    /// map gives one, else the topmost there.
    pub fn start_ground_m(&self, s: &StartPose) -> f64 {
        self.surface_below_m(s.north_m, s.east_m, s.up_m.unwrap_or(f64::INFINITY))
    }

    fn inside_any_box(&self, pos_ned_m: &Vector3<f64>) -> Option<&MapBox> {
        let p = [pos_ned_m.x, pos_ned_m.y, -pos_ned_m.z];
        self.solid_boxes()
            .find(|b| (0..3).all(|k| p[k] > b.min_m[k] && p[k] < b.max_m[k]))
    }

    /// Distance from a NED point down to the ceiling, metres (infinite without one; 0 above it).
    fn ceiling_distance_m(&self, pos_ned_m: &Vector3<f64>) -> f64 {
        self.ceiling_height_m
            .map_or(f64::INFINITY, |c| (c + pos_ned_m.z).max(0.0))
    }

    /// Distance from a NED point to the surface of a box (0 inside it).
    fn box_distance_m(b: &MapBox, pos_ned_m: &Vector3<f64>) -> f64 {
        let p = [pos_ned_m.x, pos_ned_m.y, -pos_ned_m.z];
        let d2: f64 = (0..3)
            .map(|k| {
                let excess = (b.min_m[k] - p[k]).max(p[k] - b.max_m[k]).max(0.0);
                excess * excess
            })
            .sum();
        d2.sqrt()
    }

    /// The first box a sphere of `radius_m` centred at `centre_ned_m` intersects. Touching a
    /// face (a vehicle resting on a platform) is not an intersection.
    pub fn sphere_contact(&self, centre_ned_m: &Vector3<f64>, radius_m: f64) -> Option<Contact> {
        // A small tolerance so a sphere resting exactly on a surface does not count.
        const TOUCH_TOLERANCE_M: f64 = 1e-6;
        if self.ceiling_distance_m(centre_ned_m) < radius_m - TOUCH_TOLERANCE_M {
            return Some(Contact::Box(CEILING.into()));
        }
        self.solid_boxes()
            .find(|b| Self::box_distance_m(b, centre_ned_m) < radius_m - TOUCH_TOLERANCE_M)
            .map(|b| Contact::Box(b.name.clone()))
    }

    /// Distance from a NED point to the nearest box surface or the ceiling, metres (infinite
    /// with neither).
    pub fn clearance_m(&self, pos_ned_m: &Vector3<f64>) -> f64 {
        self.solid_boxes()
            .map(|b| Self::box_distance_m(b, pos_ned_m))
            .fold(self.ceiling_distance_m(pos_ned_m), f64::min)
    }
}

/// Distance along `dir` (in units of `|dir|`) to the first surface hit from `origin`, NED.
pub fn raycast(world: &World, origin_ned: &Vector3<f64>, dir_ned: &Vector3<f64>) -> Option<f64> {
    // Map frame: x north, y east, z up.
    let o = [origin_ned.x, origin_ned.y, -origin_ned.z];
    let d = [dir_ned.x, dir_ned.y, -dir_ned.z];
    let mut best = f64::INFINITY;
    if d[2] < 0.0 {
        let t = (world.floor_height_m - o[2]) / d[2];
        if t > 0.0 {
            best = t;
        }
    }
    if let Some(c) = world.ceiling_height_m.filter(|_| d[2] > 0.0) {
        let t = (c - o[2]) / d[2];
        if t > 0.0 {
            best = best.min(t);
        }
    }
    for b in world.solid_boxes() {
        let (mut t0, mut t1) = (0.0_f64, best);
        let mut hit = true;
        for k in 0..3 {
            if d[k].abs() < 1e-12 {
                if o[k] < b.min_m[k] || o[k] > b.max_m[k] {
                    hit = false;
                    break;
                }
            } else {
                let inv = 1.0 / d[k];
                let (mut a, mut c) = ((b.min_m[k] - o[k]) * inv, (b.max_m[k] - o[k]) * inv);
                if a > c {
                    std::mem::swap(&mut a, &mut c);
                }
                t0 = t0.max(a);
                t1 = t1.min(c);
                if t0 > t1 {
                    hit = false;
                    break;
                }
            }
        }
        if hit && t0 < best {
            best = t0;
        }
    }
    best.is_finite().then_some(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_arena_loads_with_paper_dimensions() {
        let w = World::default_arena();
        let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
        for b in &w.boxes {
            for k in 0..3 {
                lo[k] = lo[k].min(b.min_m[k]);
                hi[k] = hi[k].max(b.max_m[k]);
            }
        }
        assert!((hi[0] - lo[0] - 10.8).abs() < 1e-9, "north extent");
        assert!((hi[1] - lo[1] - 6.0).abs() < 1e-9, "east extent");
        assert!((hi[2] - 2.4).abs() < 1e-9, "wall height");
        let platform = w
            .boxes
            .iter()
            .find(|b| b.kind == BoxKind::Platform)
            .expect("platform");
        assert!((platform.max_m[2] - 1.0).abs() < 1e-9);
        let dims = [
            platform.max_m[0] - platform.min_m[0],
            platform.max_m[1] - platform.min_m[1],
        ];
        assert!((dims[0] - 4.8).abs() < 1e-9 && (dims[1] - 3.6).abs() < 1e-9);
        assert!(!w.goals.is_empty());
        assert!((w.ground_height_m(2.0, 4.0) - 1.0).abs() < 1e-9);
        assert!(w.ground_height_m(5.0, 1.0).abs() < 1e-9);
    }

    #[test]
    fn bad_maps_name_the_field() {
        let base = r#"
name = "t"
floor_height_m = 0.0
[[starts]]
name = "s"
pos_m = [0.0, 0.0]
"#;
        assert!(World::from_toml(base).is_ok());
        let err = World::from_toml(&format!(
            "{base}\n[[boxes]]\nname = \"b\"\nkind = \"wall\"\nmin_m = [0.0, 2.0, 0.0]\nmax_m = [1.0, 1.0, 1.0]\n"
        ))
        .expect_err("inverted box");
        assert!(err.to_string().contains("boxes[0].max_m"), "{err}");
        let err =
            World::from_toml(&base.replace("floor_height_m", "floor_hieght_m")).expect_err("typo");
        assert!(err.to_string().contains("floor_hieght_m"), "{err}");
        let err = World::from_toml(&format!(
            "{base}\n[[goals]]\nname = \"g\"\npos_m = [1.0, 1.0, -1.0]\n"
        ))
        .expect_err("goal under floor");
        assert!(err.to_string().contains("goals[0].pos_m"), "{err}");
        let err = World::from_toml("name = \"t\"\nfloor_height_m = 0.0\nstarts = []\n")
            .expect_err("no start");
        assert!(err.to_string().contains("starts"), "{err}");
    }

    #[test]
    fn sphere_contact_and_resting() {
        let w = World::default_arena();
        // Resting on the platform top: touching, not intersecting.
        let on_platform = Vector3::new(2.5, 4.1, -1.0 - 0.4);
        assert_eq!(w.sphere_contact(&on_platform, 0.4), None);
        // Inside the outer west wall.
        let in_wall = Vector3::new(5.0, 0.05, -1.5);
        assert!(w.sphere_contact(&in_wall, 0.4).is_some());
    }

    const OVERHANG_MAP: &str = r#"
name = "overhangs"
floor_height_m = 0.0
ceiling_height_m = 2.6
[[boxes]]
name = "beam"
kind = "obstacle"
min_m = [2.0, 0.0, 1.8]
max_m = [2.3, 4.0, 2.0]
[[boxes]]
name = "table"
kind = "obstacle"
min_m = [4.0, 1.0, 0.7]
max_m = [5.0, 2.0, 0.75]
[[goals]]
name = "under_beam"
pos_m = [2.15, 1.0, 1.2]
[[goals]]
name = "over_beam"
pos_m = [2.15, 1.0, 2.3]
[[starts]]
name = "pad"
pos_m = [0.5, 0.5]
[[starts]]
name = "under_table"
pos_m = [4.5, 1.5, 0.3]
"#;

    #[test]
    fn the_floor_under_an_overhang_is_the_first_surface_below() {
        let w = World::from_toml(OVERHANG_MAP).expect("a goal under a beam is accepted");
        assert_eq!(w.ceiling_height_m, Some(2.6));
        // Under the beam the floor; over it, the beam's top.
        assert_eq!(w.surface_below_m(2.15, 1.0, 1.2), 0.0);
        assert!((w.surface_below_m(2.15, 1.0, 2.3) - 2.0).abs() < 1e-9);
        assert!((w.ground_height_m(2.15, 1.0) - 2.0).abs() < 1e-9);
        // A start with a height stands on what is below it, the floor under the table.
        assert_eq!(w.start_ground_m(&w.starts[1]), 0.0);
        assert!((w.ground_height_m(4.5, 1.5) - 0.75).abs() < 1e-9);
        // Flying under the beam at 1.2 m (sphere 0.4 m) is clear; at 1.5 m it touches.
        assert_eq!(w.sphere_contact(&Vector3::new(2.15, 1.0, -1.2), 0.4), None);
        assert!(w
            .sphere_contact(&Vector3::new(2.15, 1.0, -1.5), 0.4)
            .is_some());
        // The ceiling: seen by rays, touched by the sphere, counted in clearance.
        let up = raycast(
            &w,
            &Vector3::new(0.5, 0.5, -1.0),
            &Vector3::new(0.0, 0.0, -1.0),
        );
        assert!((up.expect("ceiling") - 1.6).abs() < 1e-9);
        assert_eq!(
            w.sphere_contact(&Vector3::new(0.5, 0.5, -2.3), 0.4),
            Some(Contact::Box(CEILING.into()))
        );
        assert!((w.clearance_m(&Vector3::new(0.5, 0.5, -2.1)) - 0.5).abs() < 1e-9);
        // It round-trips through the map format.
        let back = World::from_toml(&w.to_toml()).expect("reads back");
        assert_eq!(back.ceiling_height_m, w.ceiling_height_m);
        assert_eq!(back.starts[1].up_m, Some(0.3));
    }

    #[test]
    fn a_goal_above_the_ceiling_or_a_bad_ceiling_is_refused() {
        let err = World::from_toml(&OVERHANG_MAP.replace("2.6", "2.1")).expect_err("goal");
        assert!(err.to_string().contains("goals[1].pos_m"), "{err}");
        let err = World::from_toml(&OVERHANG_MAP.replace("2.6", "0.2")).expect_err("ceiling");
        assert!(err.to_string().contains("ceiling_height_m"), "{err}");
        let err = World::from_toml(&OVERHANG_MAP.replace("[4.5, 1.5, 0.3]", "[4.5, 1.5, 0.3, 1]"))
            .expect_err("start");
        assert!(err.to_string().contains("starts[1].pos_m"), "{err}");
    }

    #[test]
    fn raycast_hits_walls_and_floor() {
        let w = World::default_arena();
        // From the pad looking west: the outer wall's inner face is at y = 0.1.
        let o = Vector3::new(1.1, 1.1, -1.0);
        let d = raycast(&w, &o, &Vector3::new(0.0, -1.0, 0.0)).expect("hit");
        assert!((d - 1.0).abs() < 1e-9, "{d}");
        let down = raycast(&w, &o, &Vector3::new(0.0, 0.0, 1.0)).expect("floor");
        assert!((down - 1.0).abs() < 1e-9);
        // Over the raised floor the ground is 1 m closer.
        let over = raycast(
            &w,
            &Vector3::new(2.5, 4.1, -2.0),
            &Vector3::new(0.0, 0.0, 1.0),
        );
        assert!((over.expect("platform") - 1.0).abs() < 1e-9);
    }
}
