//! What is known to be free overhead: per horizontal cell around the vehicle, the height up
//! to which a sensor has looked through the space, or the vehicle itself has been.
//!
//! No sensor looks up. A ceiling or a slab the forward camera never had in view is not in the
//! [`LocalMap`](super::local_map::LocalMap), so a barrier on the map's points alone lets the
//! vehicle climb into it (the falsifier's most common crash: a take-off under a ceiling and a
//! climb towards a goal a metre ahead). The rule here is the one a pilot flies by: climb only
//! into space that has been seen. The forward camera's upper rays show the space they pass
//! through as free up to their height over each cell; the vehicle's own sphere shows where it
//! has been. The filter bounds the climb by the lowest such height over the sphere's
//! footprint, so the vehicle climbs along its view (up to 0.55 m per metre flown forward)
//! and not straight up into the unseen.
//!
//! A rolling grid of fixed size, tagged per cell so that a cell that left the grid reads as
//! unknown; nothing allocates after [`Headroom::new`] and nothing expires (what was seen free
//! stays free; anything that comes into it later is an obstacle point of the map).

use super::local_map::{floor_i64, pose_ok};
use perception::samples::{DepthImage, Validate};
use policy::obs::EstState;

/// Cells along each side of the grid (a power of two).
const SIDE: usize = 64;
/// A cell never seen nor flown: nothing above it is known free.
const UNKNOWN_UP_M: f32 = f32::NEG_INFINITY;
/// Depth closer than this is the camera's own noise, metres.
const DEPTH_MIN_M: f32 = 0.1;
/// A ray counts as free up to this short of its return, metres.
const RETURN_GAP_M: f32 = 0.1;

/// The known free height over the cells around the vehicle, local NED.
#[derive(Debug, Clone)]
pub struct Headroom {
    /// Edge of a cell, metres.
    cell_m: f32,
    /// Rays count up to this far ahead of the camera, metres (where a pixel with no return
    /// counts as free: the camera's range, or less).
    range_m: f32,
    /// Height (up, local frame) up to which each cell is known free, metres.
    top_up_m: Box<[f32]>,
    /// The cell each slot stands for (packed), so that one that rolled off reads as unknown.
    tag: Box<[u64]>,
    last_fwd_ns: u64,
    last_up_ns: u64,
}

impl Headroom {
    /// An empty grid of `cell_m` cells; rays count up to `range_m` ahead.
    pub fn new(cell_m: f32, range_m: f32) -> Self {
        Self {
            cell_m: cell_m.max(0.05),
            range_m: range_m.max(0.0),
            top_up_m: vec![UNKNOWN_UP_M; SIDE * SIDE].into_boxed_slice(),
            tag: vec![u64::MAX; SIDE * SIDE].into_boxed_slice(),
            last_fwd_ns: 0,
            last_up_ns: 0,
        }
    }

    /// Forgets everything (a new flight, or an estimate that jumped).
    pub fn clear(&mut self) {
        self.top_up_m.fill(UNKNOWN_UP_M);
        self.tag.fill(u64::MAX);
        self.last_fwd_ns = 0;
        self.last_up_ns = 0;
    }

    /// The cell index of a horizontal position (north, east).
    fn cell(&self, n: f32, e: f32) -> (i64, i64) {
        let inv = 1.0 / self.cell_m;
        (floor_i64(n * inv), floor_i64(e * inv))
    }

    /// Slot and tag of cell (i, j).
    fn slot(i: i64, j: i64) -> (usize, u64) {
        let m = SIDE as i64 - 1;
        let slot = ((i & m) as usize) * SIDE + (j & m) as usize;
        let tag = ((i as u64 & 0xFFFF_FFFF) << 32) | (j as u64 & 0xFFFF_FFFF);
        (slot, tag)
    }

    /// Raises cell (i, j)'s known free height to `up_m`.
    fn raise(&mut self, i: i64, j: i64, up_m: f32) {
        let (s, tag) = Self::slot(i, j);
        if self.tag[s] != tag {
            self.tag[s] = tag;
            self.top_up_m[s] = up_m;
        } else if up_m > self.top_up_m[s] {
            self.top_up_m[s] = up_m;
        }
    }

    /// The known free height of cell (i, j), metres up.
    fn top(&self, i: i64, j: i64) -> f32 {
        let (s, tag) = Self::slot(i, j);
        if self.tag[s] == tag {
            self.top_up_m[s]
        } else {
            UNKNOWN_UP_M
        }
    }

    /// The cells whose centre lies within `radius_m` of (north, east), as (i, j); never none
    /// (the radius is at least 0.75 of a cell, more than a cell centre can be from any point
    /// of its cell).
    fn footprint(&self, n: f32, e: f32, radius_m: f32) -> impl Iterator<Item = (i64, i64)> {
        let c = self.cell_m;
        let radius_m = radius_m.max(0.75 * c);
        let (i0, j0) = self.cell(n - radius_m, e - radius_m);
        let (i1, j1) = self.cell(n + radius_m, e + radius_m);
        let r2 = radius_m * radius_m;
        (i0..=i1).flat_map(move |i| {
            (j0..=j1).filter_map(move |j| {
                let dn = (i as f32 + 0.5) * c - n;
                let de = (j as f32 + 0.5) * c - e;
                (dn * dn + de * de <= r2).then_some((i, j))
            })
        })
    }

    /// Where the vehicle's sphere (`radius_m` about the point `centre_up_m` above the body
    /// origin of `state`) is, the space is free: raises the cells under it to its top.
    pub fn sweep(&mut self, state: &EstState, centre_up_m: f32, radius_m: f32) {
        let [n, e, d] = state.pos_ned_m;
        if ![n, e, d].iter().all(|v| v.is_finite()) {
            return;
        }
        let top = -d + centre_up_m + radius_m;
        for (i, j) in self.footprint(n, e, radius_m) {
            self.raise(i, j, top);
        }
    }

    /// The lowest known free height over the cells within `radius_m` of the vehicle's
    /// position (north, east), metres up; `-inf` where one of them is unknown.
    pub fn top_over_m(&self, n: f32, e: f32, radius_m: f32) -> f32 {
        if !(n.is_finite() && e.is_finite()) {
            return UNKNOWN_UP_M;
        }
        self.footprint(n, e, radius_m)
            .map(|(i, j)| self.top(i, j))
            .fold(f32::INFINITY, f32::min)
    }

    /// Takes a forward depth image seen from `state`, the camera `camera_up_m` above the body
    /// origin (each sample once: a stamp not newer than the last is ignored). Each upper
    /// ray marks the cells it passes over as free up to its height there. A pixel without
    /// depth counts as seeing to the range only where its row neighbours have none either;
    /// otherwise as far as the nearer of them (a lone invalid pixel under a ceiling is not
    /// a view through it).
    pub fn observe_forward(&mut self, img: &DepthImage, state: &EstState, camera_up_m: f32) {
        // Every 2nd column (0.066 rad apart at 87 degrees over 64 columns: no 0.2 m cell
        // falls between two rays within 3 m) and 4th row, steps of half a cell along the
        // ground track.
        const COL_STRIDE: usize = 2;
        const ROW_STRIDE: usize = 4;
        const STEP_CELLS: f32 = 0.5;
        let t = img.header.stamp_ns;
        if t <= self.last_fwd_ns || !pose_ok(state) {
            return;
        }
        self.last_fwd_ns = t;
        let [pn, pe, pd] = state.pos_ned_m;
        let (w, h) = (img.width as usize, img.height as usize);
        let px = img.pixels();
        if img.validate().is_err() || w < 3 {
            return;
        }
        let (sy, cy) = state.yaw_rad.sin_cos();
        let cam_up = -pd + camera_up_m;
        let depth_m = |row: usize, col: usize| {
            let mm = px[row * w + col];
            let z = f32::from(mm) * 1e-3;
            (mm != 0 && z >= DEPTH_MIN_M).then_some(z)
        };
        // Rows above the optical axis only, top down: over the part of its path that a
        // higher ray passed, a lower one shows nothing more, so each ray is marched only
        // beyond the reach of those above it, and a column ends at the first ray that sees
        // to the range.
        let last_row = (img.cy.max(0.0) as usize).min(h);
        for col in (1..w - 1).step_by(COL_STRIDE) {
            let xc = (col as f32 - img.cx) / img.fx;
            // Horizontal direction per metre of depth (forward 1, right xc), local NED.
            let (dn, de) = (cy - sy * xc, sy + cy * xc);
            let step = STEP_CELLS * self.cell_m / (1.0 + xc * xc).sqrt();
            let mut done_m = 0.0f32;
            for row in (0..last_row).step_by(ROW_STRIDE) {
                let near = [col - 1, col, col + 1]
                    .map(|c| depth_m(row, c))
                    .into_iter()
                    .flatten()
                    .fold(f32::INFINITY, f32::min);
                let reach = if near.is_finite() {
                    near - RETURN_GAP_M
                } else {
                    self.range_m
                }
                .min(self.range_m);
                let yc = (row as f32 - img.cy) / img.fy;
                let mut f = (done_m / step).floor().max(1.0) * step;
                while f <= reach {
                    // The height a step nearer along the ray: the cell's lower side.
                    let up = cam_up - yc * (f - step).max(0.0);
                    let (i, j) = self.cell(pn + dn * f, pe + de * f);
                    self.raise(i, j, up);
                    f += step;
                }
                done_m = done_m.max(reach);
                if reach >= self.range_m {
                    break;
                }
            }
        }
    }

    /// Takes an image of the upward ranger seen from `state`, the ranger `sensor_up_m` above
    /// the body origin (each sample once). Each zone's ray marks the cells it passes over as
    /// free up to its height there (the height a step nearer, as the forward rays), up to its
    /// return less a gap; a zone without a return sees to the range only where its four
    /// neighbours have none either, otherwise as far as the nearest of them.
    pub fn observe_up(&mut self, img: &DepthImage, state: &EstState, sensor_up_m: f32) {
        // Depth steps: at most half a cell across, at most 0.1 m up.
        const STEP_CELLS: f32 = 0.5;
        const MAX_STEP_M: f32 = 0.1;
        let t = img.header.stamp_ns;
        if t <= self.last_up_ns || !pose_ok(state) {
            return;
        }
        self.last_up_ns = t;
        let (w, h) = (img.width as usize, img.height as usize);
        if img.validate().is_err() || w == 0 || h == 0 {
            return;
        }
        let px = img.pixels();
        let depth_m = |row: usize, col: usize| {
            let mm = px[row * w + col];
            let z = f32::from(mm) * 1e-3;
            (mm != 0 && z >= DEPTH_MIN_M).then_some(z)
        };
        let [pn, pe, pd] = state.pos_ned_m;
        let (sy, cy) = state.yaw_rad.sin_cos();
        let sensor_up = -pd + sensor_up_m;
        for row in 0..h {
            for col in 0..w {
                let reach = match depth_m(row, col) {
                    Some(z) => z - RETURN_GAP_M,
                    None => {
                        let near = [
                            (row.wrapping_sub(1), col),
                            (row + 1, col),
                            (row, col.wrapping_sub(1)),
                            (row, col + 1),
                        ]
                        .into_iter()
                        .filter(|&(r, c)| r < h && c < w)
                        .filter_map(|(r, c)| depth_m(r, c))
                        .fold(f32::INFINITY, f32::min);
                        if near.is_finite() {
                            near - RETURN_GAP_M
                        } else {
                            self.range_m
                        }
                    }
                }
                .min(self.range_m);
                // Per metre of depth (up): image right is body right, image down is body
                // forward.
                let (f, r) = (
                    (row as f32 - img.cy) / img.fy,
                    (col as f32 - img.cx) / img.fx,
                );
                let (dn, de) = (cy * f - sy * r, sy * f + cy * r);
                let across = (dn * dn + de * de).sqrt();
                let step = if across > 1e-6 {
                    (STEP_CELLS * self.cell_m / across).min(MAX_STEP_M)
                } else {
                    MAX_STEP_M
                };
                let mut z = step;
                while z <= reach {
                    let (i, j) = self.cell(pn + dn * z, pe + de * z);
                    self.raise(i, j, sensor_up + z - step);
                    z += step;
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use perception::samples::SampleHeader;

    fn at(pos: [f32; 3]) -> EstState {
        EstState {
            pos_ned_m: pos,
            ..EstState::default()
        }
    }

    /// A 64 x 48 forward image (87 x 58 degrees), every pixel `mm`.
    fn image(mm: u16, stamp_ns: u64) -> DepthImage {
        let mut img = DepthImage {
            header: SampleHeader { stamp_ns, seq: 0 },
            width: 64,
            height: 48,
            fx: 32.0 / (43.5f32.to_radians()).tan(),
            fy: 24.0 / (29.0f32.to_radians()).tan(),
            cx: 31.5,
            cy: 23.5,
            ..DepthImage::default()
        };
        img.depth_mm[..64 * 48].fill(mm);
        img
    }

    /// An 8 x 8 image of the upward ranger (45 degrees), every zone `mm` (also the layer's
    /// tests').
    pub(crate) fn ranger(mm: u16, stamp_ns: u64) -> DepthImage {
        let f = 4.0 / 22.5f32.to_radians().tan();
        let mut img = DepthImage {
            header: SampleHeader { stamp_ns, seq: 0 },
            width: 8,
            height: 8,
            fx: f,
            fy: f,
            cx: 3.5,
            cy: 3.5,
            ..DepthImage::default()
        };
        img.depth_mm[..64].fill(mm);
        img
    }

    #[test]
    fn the_upward_ranger_shows_the_space_over_the_vehicle_free_up_to_its_returns() {
        let st = at([0.0, 0.0, -1.5]);
        // Nothing within its 4 m: the footprint is known free far above the sphere (the
        // ranger 1.7 m up; the footprint's edge is passed by the slanted zones 1-4 m up).
        let mut h = Headroom::new(0.2, 4.0);
        h.observe_up(&ranger(0, 1), &st, 0.2);
        let open = h.top_over_m(0.0, 0.0, 0.4);
        assert!(open > 1.7 + 2.0, "{open}");
        // Out of its cone, 2 m to the side: unknown.
        assert_eq!(h.top_over_m(0.0, 2.0, 0.4), f32::NEG_INFINITY);
        // A ceiling 0.75 m above it: free up to about 0.1 m short of the returns.
        let mut h = Headroom::new(0.2, 4.0);
        h.observe_up(&ranger(750, 1), &st, 0.2);
        let under = h.top_over_m(0.0, 0.0, 0.4);
        assert!(under <= 1.7 + 0.75 && under > 1.7 + 0.4, "{under}");
        // A bad image (no zones) changes nothing.
        let mut bad = ranger(0, 2);
        bad.width = 0;
        h.observe_up(&bad, &st, 0.2);
        assert_eq!(h.top_over_m(0.0, 0.0, 0.4), under);
    }

    #[test]
    fn nothing_is_known_free_above_an_unseen_cell_and_the_vehicle_knows_where_it_has_been() {
        let mut h = Headroom::new(0.2, 4.0);
        assert_eq!(h.top_over_m(0.0, 0.0, 0.4), f32::NEG_INFINITY);
        h.sweep(&at([0.0, 0.0, -1.0]), 0.4, 0.4);
        // Sphere top: 1.0 + 0.4 + 0.4.
        assert!((h.top_over_m(0.0, 0.0, 0.4) - 1.8).abs() < 1e-5);
        // A metre to the side is still unknown.
        assert_eq!(h.top_over_m(0.0, 1.0, 0.4), f32::NEG_INFINITY);
        h.clear();
        assert_eq!(h.top_over_m(0.0, 0.0, 0.4), f32::NEG_INFINITY);
    }

    #[test]
    fn the_camera_shows_the_space_ahead_free_up_to_its_upper_rays_and_not_beyond_a_return() {
        let mut h = Headroom::new(0.2, 4.0);
        let st = at([0.0, 0.0, -1.0]);
        // No return anywhere: free to the range; 2 m ahead the top ray is 2 tan(29°) = 1.1 m
        // above the camera (1.2 m up).
        h.observe_forward(&image(0, 1), &st, 0.2);
        let top = h.top_over_m(2.0, 0.0, 0.2);
        assert!(top > 2.0 && top < 2.4, "{top}");
        // Behind the camera and beyond the range nothing is known.
        assert_eq!(h.top_over_m(-1.0, 0.0, 0.2), f32::NEG_INFINITY);
        assert_eq!(h.top_over_m(4.5, 0.0, 0.2), f32::NEG_INFINITY);
        // A wall 1.5 m ahead: nothing is known beyond it.
        let mut h = Headroom::new(0.2, 4.0);
        h.observe_forward(&image(1500, 1), &st, 0.2);
        assert!(h.top_over_m(1.0, 0.0, 0.2) > 1.4);
        assert_eq!(h.top_over_m(2.0, 0.0, 0.2), f32::NEG_INFINITY);
        // The same stamp again is not taken twice; bad pose is ignored.
        h.observe_forward(&image(0, 1), &st, 0.2);
        assert_eq!(h.top_over_m(2.0, 0.0, 0.2), f32::NEG_INFINITY);
        h.observe_forward(&image(0, 2), &at([f32::NAN, 0.0, -1.0]), 0.2);
        assert_eq!(h.top_over_m(2.0, 0.0, 0.2), f32::NEG_INFINITY);
    }

    #[test]
    fn a_lone_pixel_without_depth_under_a_ceiling_is_not_a_view_through_it() {
        let mut h = Headroom::new(0.2, 4.0);
        let mut img = image(1200, 1);
        // Every used column's own pixel has no depth, its neighbours see the ceiling.
        for row in 0..48 {
            for col in (1..63).step_by(4) {
                img.depth_mm[row * 64 + col] = 0;
            }
        }
        h.observe_forward(&img, &at([0.0, 0.0, -1.0]), 0.2);
        assert_eq!(h.top_over_m(2.0, 0.0, 0.2), f32::NEG_INFINITY);
    }

    #[test]
    fn cells_that_rolled_off_the_grid_read_as_unknown() {
        let mut h = Headroom::new(0.2, 4.0);
        h.sweep(&at([0.0, 0.0, -1.0]), 0.4, 0.4);
        // 64 cells of 0.2 m later the same slots stand for other cells.
        h.sweep(&at([12.8, 0.0, -3.0]), 0.4, 0.4);
        assert_eq!(h.top_over_m(0.0, 0.0, 0.4), f32::NEG_INFINITY);
        assert!((h.top_over_m(12.8, 0.0, 0.4) - 3.8).abs() < 1e-5);
    }
}
