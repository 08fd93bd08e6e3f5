//! A short-lived local obstacle map: the returns of every range sensor (the planar scan, the
//! forward and the downward depth image) as points in the estimate's frame (local NED), held
//! for a few seconds, so that what has left the field of view (a barrier now under the
//! vehicle, a beam now above it) is not forgotten.
//!
//! One point per voxel: a fixed-size ring of points (structure of arrays, so the filter's scan
//! over them vectorises) and an open-addressed table from voxel to ring slot that merges
//! repeated returns. Nothing allocates after [`LocalMap::new`]. A voxel counts as an obstacle
//! once it was hit twice: a lone speckle pixel of a depth camera does not stop the vehicle.
//!
//! Forgetting: a point is dropped when a sensor looks through where it was (a return from
//! farther along the same ray: a team-mate that moved on, a speckle), or when it was not seen
//! for `hold_s` while farther than `keep_m` from the vehicle. Near the vehicle time alone
//! never drops a point: no sensor looks straight up, so a beam, a slab or a ceiling overhead
//! is known only from having been seen ahead, however long the vehicle stays under it. A
//! return from within a team-mate's reported body is the exception: it is held for the hold
//! time only. A full ring passes over the points seen within the hold time, and then gives
//! a dropped, a far or an unconfirmed point's slot before a near one's.

use perception::samples::{DepthImage, LidarScan, Validate};
use policy::obs::{EstState, MoverNed};

/// Points the map holds; the oldest is overwritten first. At 4096 a vehicle hovering in a
/// cluttered corridor filled the ring with points within `keep_m`, overwrote them anyway, and
/// forgot a shelf's corner overhead that no sensor could see from under it (the falsifier's
/// `falsify_1_806`, docs/safety.md); 8192 holds that corridor, at a third more of the
/// filter's pass (docs/benchmarks.md).
pub const CAPACITY: usize = 8192;
/// Slots of the voxel table (a power of two, twice the capacity).
const TABLE: usize = 2 * CAPACITY;
/// Probes of the voxel table before a voxel is inserted anew (at half load, linear probing
/// finds a voxel or a free slot within 8 all but rarely).
const PROBES: usize = 8;
/// Depth closer than this is the camera's own noise, metres.
const DEPTH_MIN_M: f32 = 0.1;
/// A return this much (plus a share of the range) beyond a point shows the ray passed it,
/// metres.
const SEE_THROUGH_M: f32 = 0.2;
/// ... the share: a surface seen at a slant reads a pixel's width farther along it.
const SEE_THROUGH_SHARE: f32 = 0.1;
/// Points this far above a camera are never cleared by it, metres: a ceiling seen at a
/// grazing angle reads farther a pixel away, and a thin shelf's edge is missed by the rays
/// beside it (at 0.5 m, the falsifier found a vehicle backing into a shelf 0.45 m above its
/// camera).
const OVERHEAD_M: f32 = 0.2;
/// The scan clears only points this close to its plane (the pose's noise), metres: its beam
/// is thin and proves free only the space along it. With a voxel's width, 0.15 m, as the band,
/// the scan passing over a shelf dropped its edge 0.14 m under the plane; with 2-5 cm it
/// dropped the top of a shelf 2 cm under it, and the vehicle later drifted back into the
/// shelf (both found by the falsifier).
const SCAN_BAND_M: f32 = 0.01;
/// Each sample clears this share of the map (the next share with the next sample): a point
/// seen through is dropped within four samples of the sensor, at a quarter of the cost.
const CLEAR_SHARE: usize = CAPACITY / 4;
/// The downward camera's returns nearer than this need a neighbouring pixel that agrees, mm:
/// so near, one 0.15 m voxel spans many pixels' rays and speckle piles up in it; farther,
/// a lone pixel may be a thin edge (a shelf's), and speckle is spread thin.
const SPECKLE_NEAR_MM: u16 = 600;
/// Team-mates whose bodies the map knows ([`LocalMap::set_movers`]).
pub const MAX_MOVERS: usize = 8;
/// A team-mate's body, for its returns: its airframe's half-width plus what a report
/// 0.25 s old at 1 m/s lags, metres.
const MOVER_RADIUS_M: f32 = world::TEAM_MATE_HALF_WIDTH_M as f32 + 0.25;
/// ... its height above its feet, metres.
const MOVER_HEIGHT_M: f32 = world::TEAM_MATE_HEIGHT_M as f32;
/// ... and the lag's slack below its feet and above its top, metres.
const MOVER_SLACK_M: f32 = 0.25;
/// Near, unseen points the hand passes over before it overwrites the first of them anyway.
const OVERWRITE_TRIES: usize = 32;
/// Slots the scout looks at for one insert, at most, when the hand's window holds nothing to
/// give away (a bound on an insert's cost; [`LocalMap::victim`]).
const SCOUT_TRIES: usize = 256;
/// Points seen within the hold time that the hand passes over for one insert, at most: a
/// bound on an insert's cost (a ring mostly seen within the hold time would otherwise cost
/// thousands of slots per insert, hundreds of inserts per image).
const HAND_TRIES: usize = 256;

/// Where the sensors sit and how the map keeps what they see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapConfig {
    /// Edge of a voxel, metres.
    pub voxel_m: f32,
    /// A point not seen again for this long is dropped, seconds, unless it is within
    /// `keep_m` of the vehicle.
    pub hold_s: f32,
    /// Points this close to the vehicle are kept until a sensor sees through them, metres
    /// (unless a team-mate's body was there: [`LocalMap::set_movers`]).
    pub keep_m: f32,
    /// Sensors take in and clear points up to this far from them, metres. Farther returns
    /// lie beyond any bound the filter draws (about 3 m at full speed) and would only turn
    /// the ring over faster: a camera's 6 m of floor and walls pushed out the points of a
    /// shelf 2 m behind the vehicle, which then drifted back into it.
    pub clear_range_m: f32,
    /// Hits before a voxel counts as an obstacle.
    pub min_hits: u8,
    /// Every n-th row and column of the forward image is used (it sees far, the map
    /// accumulates it as the vehicle moves).
    pub forward_stride: u32,
    /// Every n-th row and column of the downward image is used.
    pub down_stride: u32,
    /// Height of the scan plane above the body origin (the feet), metres.
    pub lidar_up_m: f32,
    /// Height of both cameras above the body origin, metres.
    pub camera_up_m: f32,
    /// Height of the upward ranger above the body origin, metres.
    pub ranger_up_m: f32,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.15,
            hold_s: 2.0,
            keep_m: 3.0,
            clear_range_m: 4.0,
            min_hits: 2,
            forward_stride: 4,
            down_stride: 2,
            lidar_up_m: 0.3,
            camera_up_m: 0.2,
            ranger_up_m: 0.2,
        }
    }
}

/// Which way a depth camera looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthView {
    /// Along the heading; image right is body right, image down is body down.
    Forward,
    /// Straight down; image right is body right, image down is body backward.
    Down,
    /// Straight up (the upward ranger); image right is body right, image down is body
    /// forward.
    Up,
}

/// The obstacle points around the vehicle, local NED.
#[derive(Debug, Clone)]
pub struct LocalMap {
    config: MapConfig,
    north: Box<[f32]>,
    east: Box<[f32]>,
    down: Box<[f32]>,
    /// When each point was last seen, ms after `epoch_ns` (32 bits, so the query's pass
    /// over the ring runs four slots at a time: baseline x86-64 has no 64-bit compare).
    seen_ms: Box<[u32]>,
    hits: Box<[u8]>,
    /// 1 while every return into the voxel came from within a team-mate's body: such a
    /// point is held for the hold time only, near the vehicle or not. One return from
    /// outside shows fixed structure there, and it stays structure: a team-mate hovering
    /// beside a wall, whose reported body took in the wall's points, would otherwise have
    /// made them expire like its own.
    mover: Box<[u8]>,
    /// 1 where a camera's return is in the voxel: the scan never drops it. Its beam proves
    /// free only its own plane, and a camera sees surfaces just off it: with the plane 5 mm
    /// under a shelf's underside the scan read past and dropped the underside's points, and the
    /// vehicle drifted back into the shelf
    /// (`found_with_filter/apf_shelf_underside_cleared_by_the_scan_2_1734`).
    camera: Box<[u8]>,
    key: Box<[u64]>,
    /// Ring slot + 1 per voxel-table slot; 0 is empty.
    table: Box<[u32]>,
    head: usize,
    /// Where the search for a point to give away, beyond the hand's window, goes on from.
    scout: usize,
    len: usize,
    /// Newest sample stamp taken in: the map's clock, ns.
    now_ns: u64,
    /// The stamp that `seen_ms` counts from (moved on before it overflows), ns.
    epoch_ns: u64,
    /// Where the vehicle was at the newest sample (local NED).
    at_ned_m: [f32; 3],
    /// The team-mates' reported positions (body origin, local NED; NaN: none).
    movers: [[f32; 3]; MAX_MOVERS],
    last_scan_ns: u64,
    last_fwd_ns: u64,
    last_down_ns: u64,
    last_up_ns: u64,
    /// Where the next clearing pass starts, per sensor (scan, forward, down, up).
    clear_from: [usize; 4],
    /// A depth image's clearing pass: each slot's depth in the camera (negative: not in
    /// view) and pixel coordinates ([`LocalMap::clear_by_depth`]), `CLEAR_SHARE` each.
    proj_z: Box<[f32]>,
    proj_col: Box<[f32]>,
    proj_row: Box<[f32]>,
}

/// What keeps a held point in the map now ([`LocalMap::freshness`]).
#[derive(Debug, Clone, Copy)]
struct Freshness {
    oldest_ms: u32,
    at_ned_m: [f32; 3],
    keep2: f32,
}

/// The corridor that a sphere flying at `vel_ned_m_s` sweeps: the points up to `reach_m`
/// from its centre whose distance from the velocity's line ahead is under `width_m`
/// ([`LocalMap::near_into`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ahead {
    /// The velocity, local NED, m/s.
    pub vel_ned_m_s: [f32; 3],
    /// How far ahead, metres.
    pub reach_m: f32,
    /// Half-width of the corridor, metres.
    pub width_m: f32,
}

/// A point of the map, as [`LocalMap::points`] yields it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapPoint {
    /// Position, local NED, metres.
    pub pos_ned_m: [f32; 3],
}

impl LocalMap {
    /// An empty map.
    pub fn new(config: MapConfig) -> Self {
        Self {
            config,
            north: vec![0.0; CAPACITY].into_boxed_slice(),
            east: vec![0.0; CAPACITY].into_boxed_slice(),
            down: vec![0.0; CAPACITY].into_boxed_slice(),
            seen_ms: vec![0; CAPACITY].into_boxed_slice(),
            hits: vec![0; CAPACITY].into_boxed_slice(),
            mover: vec![0; CAPACITY].into_boxed_slice(),
            camera: vec![0; CAPACITY].into_boxed_slice(),
            movers: [[f32::NAN; 3]; MAX_MOVERS],
            key: vec![0; CAPACITY].into_boxed_slice(),
            table: vec![0; TABLE].into_boxed_slice(),
            head: 0,
            scout: 0,
            len: 0,
            now_ns: 0,
            epoch_ns: 0,
            at_ned_m: [0.0; 3],
            last_scan_ns: 0,
            last_fwd_ns: 0,
            last_down_ns: 0,
            last_up_ns: 0,
            clear_from: [0; 4],
            proj_z: vec![0.0; CLEAR_SHARE].into_boxed_slice(),
            proj_col: vec![0.0; CLEAR_SHARE].into_boxed_slice(),
            proj_row: vec![0.0; CLEAR_SHARE].into_boxed_slice(),
        }
    }

    /// The settings in use.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }

    /// Forgets everything (a new flight, or an estimate that jumped).
    pub fn clear(&mut self) {
        self.table.fill(0);
        self.hits.fill(0);
        self.head = 0;
        self.scout = 0;
        self.len = 0;
        self.last_scan_ns = 0;
        self.last_fwd_ns = 0;
        self.last_down_ns = 0;
        self.last_up_ns = 0;
    }

    /// Points held (obstacles or not yet confirmed).
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The map's clock: the newest stamp taken in, ns.
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// Takes a scan seen from `state` (each sample once: a stamp not newer than the last
    /// scan's is ignored, so the caller may pass the latest scan every decision).
    pub fn observe_scan(&mut self, scan: &LidarScan, state: &EstState) {
        let t = scan.header.stamp_ns;
        if t <= self.last_scan_ns || !pose_ok(state) {
            return;
        }
        self.last_scan_ns = t;
        self.advance_to(t);
        self.at_ned_m = state.pos_ned_m;
        let n = (scan.count as usize).min(scan.ranges_m.len());
        let [pn, pe, pd] = state.pos_ned_m;
        let d = pd - self.config.lidar_up_m;
        self.clear_by_scan(scan, n, [pn, pe, d], state.yaw_rad);
        for (i, &r) in scan.ranges_m[..n].iter().enumerate() {
            // No return reads the longest range; below the shortest is the sensor's own.
            if !(r.is_finite() && r > scan.range_min_m && r < scan.range_max_m)
                || r > self.config.clear_range_m
            {
                continue;
            }
            let a = state.yaw_rad + scan.angle_min_rad + i as f32 * scan.angle_increment_rad;
            let (s, c) = a.sin_cos();
            self.insert([pn + r * c, pe + r * s, d], t, false);
        }
    }

    /// Takes a depth image from the camera looking `view`, seen from `state` (each sample
    /// once, as [`LocalMap::observe_scan`]).
    pub fn observe_depth(&mut self, view: DepthView, img: &DepthImage, state: &EstState) {
        let t = img.header.stamp_ns;
        let last = match view {
            DepthView::Forward => &mut self.last_fwd_ns,
            DepthView::Down => &mut self.last_down_ns,
            DepthView::Up => &mut self.last_up_ns,
        };
        if t <= *last || !pose_ok(state) {
            return;
        }
        *last = t;
        self.advance_to(t);
        self.at_ned_m = state.pos_ned_m;
        let (w, h) = (img.width as usize, img.height as usize);
        let px = img.pixels();
        if img.validate().is_err() {
            return;
        }
        self.clear_by_depth(view, img, state);
        let stride = match view {
            DepthView::Forward => self.config.forward_stride,
            DepthView::Down => self.config.down_stride,
            // A handful of zones: every one.
            DepthView::Up => 1,
        }
        // At most 255: a pixel's place in its block fits the search key's low 16 bits.
        .clamp(1, 255) as usize;
        let (sy, cy) = state.yaw_rad.sin_cos();
        let [pn, pe, pd] = state.pos_ned_m;
        let cam_d = pd - self.mount_up_m(view);
        // One point per block of stride x stride pixels. Forward: the block's nearest return,
        // so that a thin shelf seen edge-on (a row or two of pixels) is in the map whichever
        // rows it falls on (a fixed pixel per block missed one 10 cm thick at the camera's
        // height, and the vehicle later drifted back into it). Down: the block's centre
        // pixel, since the nearest of a block would pick the downward camera's speckle.
        let nearest = view == DepthView::Forward;
        let valid = |i: usize| {
            let mm = px[i];
            (mm != 0 && f32::from(mm) * 1e-3 >= DEPTH_MIN_M).then_some(mm)
        };
        for row0 in (0..h).step_by(stride) {
            for col0 in (0..w).step_by(stride) {
                let pick = if nearest {
                    // The least (depth, row, column) of the block as one key, depth in the
                    // high half and the pixel's place in the block in the low, so the search
                    // is a minimum without a branch (with one per pixel it was a third of
                    // the forward image's cost).
                    let mut best = u32::MAX;
                    for r in row0..(row0 + stride).min(h) {
                        let line = &px[r * w + col0..r * w + (col0 + stride).min(w)];
                        let base = ((r - row0) * stride) as u32;
                        for (k, &mm) in line.iter().enumerate() {
                            let ok = (mm != 0) & (f32::from(mm) * 1e-3 >= DEPTH_MIN_M);
                            let key = (u32::from(mm) << 16) | (base + k as u32);
                            best = best.min(if ok { key } else { u32::MAX });
                        }
                    }
                    let local = (best & 0xFFFF) as usize;
                    (best != u32::MAX).then(|| {
                        (
                            (best >> 16) as u16,
                            row0 + local / stride,
                            col0 + local % stride,
                        )
                    })
                } else {
                    let (r, c) = (row0 + stride / 2, col0 + stride / 2);
                    (r < h && c < w)
                        .then(|| valid(r * w + c).map(|mm| (mm, r, c)))
                        .flatten()
                };
                let Some((mm, row, col)) = pick else { continue };
                if !nearest && mm < SPECKLE_NEAR_MM && !has_a_neighbour_near(px, w, h, row, col, mm)
                {
                    continue;
                }
                let z = f32::from(mm) * 1e-3;
                if z > self.config.clear_range_m {
                    continue;
                }
                let xc = (col as f32 - img.cx) / img.fx;
                let yc = (row as f32 - img.cy) / img.fy;
                // Body frame (forward, right, down) of the point.
                let (f, r, dn) = match view {
                    DepthView::Forward => (z, xc * z, yc * z),
                    DepthView::Down => (-yc * z, xc * z, z),
                    DepthView::Up => (yc * z, xc * z, -z),
                };
                self.insert(
                    [pn + cy * f - sy * r, pe + sy * f + cy * r, cam_d + dn],
                    t,
                    true,
                );
            }
        }
    }

    /// Height of the sensor looking `view` above the body origin, metres.
    fn mount_up_m(&self, view: DepthView) -> f32 {
        match view {
            DepthView::Forward | DepthView::Down => self.config.camera_up_m,
            DepthView::Up => self.config.ranger_up_m,
        }
    }

    /// The slots sensor `which` clears this time, and the start of its next share.
    fn clear_slice(&mut self, which: usize) -> std::ops::Range<usize> {
        let from = self.clear_from[which];
        let from = if from >= self.len { 0 } else { from };
        let to = (from + CLEAR_SHARE).min(self.len);
        self.clear_from[which] = to;
        from..to
    }

    /// Drops the points the scan (from `origin`, NED, heading `yaw`) looks through.
    fn clear_by_scan(&mut self, scan: &LidarScan, n: usize, origin: [f32; 3], yaw: f32) {
        let inc = scan.angle_increment_rad;
        if n == 0 || !(inc.is_finite() && inc.abs() > 1e-6) || !scan.angle_min_rad.is_finite() {
            return;
        }
        let r2max = self.config.clear_range_m * self.config.clear_range_m;
        for i in self.clear_slice(0) {
            let dd = self.down[i] - origin[2];
            if self.hits[i] == 0 || self.camera[i] != 0 || dd.abs() > SCAN_BAND_M {
                continue;
            }
            let (dn, de) = (self.north[i] - origin[0], self.east[i] - origin[1]);
            let r2 = dn * dn + de * de;
            if r2 > r2max || r2 < 0.01 {
                continue;
            }
            let bearing = de.atan2(dn) - yaw - scan.angle_min_rad;
            let k = floor_i64(bearing / inc + 0.5);
            let k = k.rem_euclid(n as i64) as usize;
            let r = r2.sqrt();
            // The beam and both its neighbours read past the point (as a depth image's
            // neighbourhood, for an edge); no return reads the longest range: the ray went on.
            let past = r + SEE_THROUGH_M + 0.03 * r;
            let seen_past = [n - 1, 0, 1].iter().all(|&dk| {
                let seen = scan.ranges_m[(k + dk) % n];
                seen.is_finite() && seen > past
            });
            if seen_past {
                self.hits[i] = 0;
            }
        }
    }

    /// Drops the points a depth image looks through.
    ///
    /// Two passes, as [`LocalMap::near_into`]: every slot of this share projected into the
    /// image over the arrays (four at a time: the view's axes as coefficients, no branch),
    /// into `proj`; then the pixel tests for the ones that fall in it. Slot by slot, this
    /// was most of a depth image's cost (docs/benchmarks.md).
    fn clear_by_depth(&mut self, view: DepthView, img: &DepthImage, state: &EstState) {
        let (w, h) = (img.width as i64, img.height as i64);
        let (sy, cy) = state.yaw_rad.sin_cos();
        let [pn, pe, pd] = state.pos_ned_m;
        let cam = [pn, pe, pd - self.mount_up_m(view)];
        let r2max = self.config.clear_range_m * self.config.clear_range_m;
        let which = match view {
            DepthView::Forward => 1,
            DepthView::Down => 2,
            DepthView::Up => 3,
        };
        // The camera's optical frame (depth, image right, image down) from the body frame
        // (forward, right, down) of a point, one coefficient row per axis; then each row
        // times the heading's rotation, so a point's offset (north, east, down) maps
        // straight to it.
        let (kz, kx, ky) = match view {
            DepthView::Forward => ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
            DepthView::Down => ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]),
            DepthView::Up => ([0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
        };
        let ned = |k: [f32; 3]| [k[0] * cy - k[1] * sy, k[0] * sy + k[1] * cy, k[2]];
        let (kz, kx, ky) = (ned(kz), ned(kx), ned(ky));
        // No camera clears what hangs over the vehicle: a ceiling seen at a grazing angle
        // reads farther a pixel away, which would pass for seeing through it. The upward
        // ranger looks at it squarely.
        let overhead_d = if view == DepthView::Up {
            f32::NEG_INFINITY
        } else {
            -OVERHEAD_M
        };
        let (wf, hf) = (w as f32, h as f32);
        let slice = self.clear_slice(which);
        let from = slice.start;
        let n = slice.len().min(self.proj_z.len());
        let slots = from..from + n;
        for ((((((z_out, c_out), r_out), &pn_), &pe_), &pd_), &hit) in self
            .proj_z
            .iter_mut()
            .zip(self.proj_col.iter_mut())
            .zip(self.proj_row.iter_mut())
            .zip(&self.north[slots.clone()])
            .zip(&self.east[slots.clone()])
            .zip(&self.down[slots.clone()])
            .zip(&self.hits[slots.clone()])
        {
            let rel = [pn_ - cam[0], pe_ - cam[1], pd_ - cam[2]];
            let r2 = rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2];
            let z = kz[0] * rel[0] + kz[1] * rel[1] + kz[2] * rel[2];
            let x = kx[0] * rel[0] + kx[1] * rel[1] + kx[2] * rel[2];
            let y = ky[0] * rel[0] + ky[1] * rel[1] + ky[2] * rel[2];
            let iz = 1.0 / z;
            // The pixel's corner coordinates; its index is their floor.
            let col = img.cx + img.fx * x * iz + 0.5;
            let row = img.cy + img.fy * y * iz + 0.5;
            let inside = (col >= 0.0) & (col < wf) & (row >= 0.0) & (row < hf);
            let candidate =
                (hit != 0) & (r2 <= r2max) & (z >= DEPTH_MIN_M) & (rel[2] >= overhead_d) & inside;
            *z_out = if candidate { z } else { -1.0 };
            *c_out = col;
            *r_out = row;
        }
        let px = img.pixels();
        for k in 0..n {
            let z = self.proj_z[k];
            if z < 0.0 {
                continue;
            }
            // Non-negative and inside: truncation is the floor.
            let (col, row) = (self.proj_col[k] as i64, self.proj_row[k] as i64);
            // The pixel and its 8 neighbours must all read past the point: a point at an
            // object's edge, or on a surface seen at a grazing angle (a beam's underside from
            // just below it), projects a pixel off onto what lies beyond, and that pixel
            // alone would drop it (the falsifier found a vehicle under a beam that the
            // descending camera had cleared so). 0: no depth there (beyond the camera's
            // range, or invalid): no evidence.
            let past = z + SEE_THROUGH_M + SEE_THROUGH_SHARE * z;
            let reads_past = |rr: i64, cc: i64| {
                let mm = px[(rr * w + cc) as usize];
                mm != 0 && f32::from(mm) * 1e-3 > past
            };
            // The point's own pixel first: most points are seen where they are, and that
            // settles it without the neighbours.
            let seen_past = reads_past(row, col)
                && ((row - 1).max(0)..=(row + 1).min(h - 1)).all(|rr| {
                    ((col - 1).max(0)..=(col + 1).min(w - 1)).all(|cc| reads_past(rr, cc))
                });
            if seen_past {
                self.hits[from + k] = 0;
            }
        }
    }

    /// The team-mates' latest reported states (the team link's relay, as the observation
    /// takes them); the first [`MAX_MOVERS`] count. A return from within a team-mate's body
    /// is held only for the hold time: kept until seen through, as near points are, a
    /// team-mate that flew on left its points where no sensor of the vehicle looked again,
    /// and they held the vehicle in place (team flights reached every task in 12 of 20
    /// layouts instead of 18, `sar team-copy --episodes 20 --seed 5000000`).
    pub fn set_movers(&mut self, movers: &[MoverNed]) {
        self.movers = [[f32::NAN; 3]; MAX_MOVERS];
        for (slot, m) in self.movers.iter_mut().zip(movers) {
            if m.pos_ned_m.iter().all(|v| v.is_finite()) {
                *slot = m.pos_ned_m;
            }
        }
    }

    /// True when `p` (local NED) lies within a team-mate's body, widened by what its report
    /// may lag.
    fn in_a_mover(&self, p: [f32; 3]) -> bool {
        self.movers.iter().any(|m| {
            let (dn, de) = (p[0] - m[0], p[1] - m[1]);
            // Up from the team-mate's feet (NaN compares false: no team-mate).
            let up = m[2] - p[2];
            dn * dn + de * de <= MOVER_RADIUS_M * MOVER_RADIUS_M
                && (-MOVER_SLACK_M..=MOVER_HEIGHT_M + MOVER_SLACK_M).contains(&up)
        })
    }

    /// Moves the map's clock to `t_ns` with the vehicle at `at_ned_m` (no sensor seen), for
    /// tests that fly a hand-built map in time.
    #[cfg(test)]
    pub(crate) fn age_to(&mut self, t_ns: u64, at_ned_m: [f32; 3]) {
        self.advance_to(t_ns);
        self.at_ned_m = at_ned_m;
    }

    /// A confirmed obstacle point at `p` (local NED), for tests that build a map by hand.
    #[cfg(test)]
    pub(crate) fn insert_confirmed(&mut self, p: [f32; 3], t_ns: u64) {
        self.advance_to(t_ns);
        self.insert(p, t_ns, false);
        self.insert(p, t_ns, false);
    }

    /// ... as a camera saw it.
    #[cfg(test)]
    pub(crate) fn insert_confirmed_by_camera(&mut self, p: [f32; 3], t_ns: u64) {
        self.advance_to(t_ns);
        self.insert(p, t_ns, true);
        self.insert(p, t_ns, true);
    }

    /// Merges a return at `p` (local NED) seen at `t_ns` into its voxel: the voxel keeps the
    /// return nearest the vehicle. `camera`: a depth camera's return, not the scan's.
    fn insert(&mut self, p: [f32; 3], t_ns: u64, camera: bool) {
        let inv = 1.0 / self.config.voxel_m.max(0.01);
        let q = |v: f32| (floor_i64(v * inv) & 0x1F_FFFF) as u64;
        let key = (q(p[0]) << 42) | (q(p[1]) << 21) | q(p[2]);
        let h = home(key);
        let mut free = None;
        for k in 0..PROBES {
            let slot = (h + k) & (TABLE - 1);
            let idx = self.table[slot] as usize;
            if idx == 0 || self.hits[idx - 1] == 0 {
                free.get_or_insert(slot);
                continue;
            }
            if self.key[idx - 1] != key {
                // Another live voxel's entry, unless its ring slot was overwritten by a voxel
                // that lives elsewhere in the table. Taking every entry of another key as
                // free (as before) cut live voxels off from their later returns: each of
                // those then took a ring slot of its own, and the ring turned over faster.
                if !in_window(home(self.key[idx - 1]), slot) {
                    free.get_or_insert(slot);
                }
                continue;
            }
            let i = idx - 1;
            // The voxel stands for the surface nearest the vehicle: a corner or an edge inside
            // it is what the sphere meets first. Keeping the latest return instead, the point
            // could lie up to a voxel's diagonal (0.26 m) beyond the surface, more than the
            // filter's margin (a shelf's corner met with 0.05 m to spare on the map).
            if dist2(p, self.at_ned_m) <= self.offset(i, self.at_ned_m).1 {
                self.north[i] = p[0];
                self.east[i] = p[1];
                self.down[i] = p[2];
            }
            self.seen_ms[i] = self.tick(t_ns);
            self.hits[i] = self.hits[i].saturating_add(1);
            self.mover[i] &= u8::from(self.in_a_mover(p));
            self.camera[i] |= u8::from(camera);
            return;
        }
        let i = if self.len == CAPACITY {
            self.victim()
        } else {
            self.head
        };
        self.head = (i + 1) % CAPACITY;
        self.len = (self.len + 1).min(CAPACITY);
        self.north[i] = p[0];
        self.east[i] = p[1];
        self.down[i] = p[2];
        self.seen_ms[i] = self.tick(t_ns);
        self.hits[i] = 1;
        self.mover[i] = u8::from(self.in_a_mover(p));
        self.camera[i] = u8::from(camera);
        self.key[i] = key;
        // With every probed slot taken by live voxels, the point is still held, only not
        // merged with its later returns.
        if let Some(slot) = free {
            self.table[slot] = (i + 1) as u32;
        }
    }

    /// The slot a new point takes in a full ring, with the hand moved on past the points
    /// that stay. A point seen within the hold time is passed over: with the oldest slot
    /// alone, a vehicle hovering beside a shelf's end had the shelf's one point there
    /// overwritten while its scan still saw it, then backed into the shelf (the falsifier's
    /// `shelf_end_overwritten_in_the_ring_1_806`). At the first point not seen so lately, a
    /// dropped point, a far one or an unconfirmed one within `OVERWRITE_TRIES` goes instead
    /// (in that order), and the hand's point moves into its slot, so the hand moves one slot
    /// per insert. Protecting every near point for 2048 slots instead kept a team-mate's
    /// points long after it had flown on, and team flights got worse (docs/safety.md).
    ///
    /// With none of those in the window, the scout looks on around the ring (from where it
    /// stopped, `SCOUT_TRIES` slots at most) for one: points go into the ring an image at a
    /// time, so a window at the hand may hold one object's points only, while most of the
    /// ring is far or unconfirmed. After 70 s in front of a beam the window held the beam's
    /// near edge alone, which went, and the vehicle backed into it
    /// (`found_with_filter/apf_beam_across_a_corridor_2_181`). Only with none there either does
    /// a near point go: the farthest in the window.
    fn victim(&mut self) -> usize {
        let fresh_ms = self.freshness().oldest_ms;
        for _ in 0..HAND_TRIES {
            if !self.is_fresh(self.head, fresh_ms) {
                break;
            }
            self.head = (self.head + 1) % CAPACITY;
        }
        let (mut best, mut rank) = (self.head, 0u8);
        let (mut far_j, mut far_d2) = (self.head, -1.0f32);
        for k in 0..OVERWRITE_TRIES {
            let j = (self.head + k) % CAPACITY;
            let (r, d2) = self.give_away_rank(j, fresh_ms);
            if r == 0 && d2 > far_d2 {
                (far_j, far_d2) = (j, d2);
            }
            if r > rank {
                (best, rank) = (j, r);
                if r == 3 {
                    break;
                }
            }
        }
        if rank == 0 {
            for _ in 0..SCOUT_TRIES {
                let j = self.scout;
                self.scout = (self.scout + 1) % CAPACITY;
                if j != self.head && self.give_away_rank(j, fresh_ms).0 > 0 {
                    (best, rank) = (j, 1);
                    break;
                }
            }
        }
        if rank == 0 && far_d2 >= 0.0 {
            best = far_j;
        }
        if best != self.head {
            // The hand's point moves into the slot freed, so the ring stays in order.
            self.move_slot(self.head, best);
        }
        self.head
    }

    /// Whether slot `j` holds a point seen since `fresh_ms`.
    fn is_fresh(&self, j: usize, fresh_ms: u32) -> bool {
        self.hits[j] != 0 && self.seen_ms[j] >= fresh_ms
    }

    /// How readily a full ring gives slot `j` away: 3 dropped, 2 a team-mate's or farther
    /// than `keep_m`, 1 unconfirmed, 0 a near, confirmed point or one seen since `fresh_ms`
    /// (with its distance squared from the vehicle, or -1 when seen since).
    fn give_away_rank(&self, j: usize, fresh_ms: u32) -> (u8, f32) {
        if self.hits[j] == 0 {
            return (3, 0.0);
        }
        if self.is_fresh(j, fresh_ms) {
            return (0, -1.0);
        }
        let d2 = self.offset(j, self.at_ned_m).1;
        let keep2 = self.config.keep_m * self.config.keep_m;
        if self.mover[j] != 0 || d2 > keep2 {
            (2, d2)
        } else if self.hits[j] < self.config.min_hits {
            (1, d2)
        } else {
            (0, d2)
        }
    }

    /// Moves the point in slot `from` into slot `to` (whose point is dropped), table included.
    fn move_slot(&mut self, from: usize, to: usize) {
        self.north[to] = self.north[from];
        self.east[to] = self.east[from];
        self.down[to] = self.down[from];
        self.seen_ms[to] = self.seen_ms[from];
        self.hits[to] = self.hits[from];
        self.mover[to] = self.mover[from];
        self.camera[to] = self.camera[from];
        self.key[to] = self.key[from];
        let h = home(self.key[from]);
        for k in 0..PROBES {
            let slot = (h + k) & (TABLE - 1);
            if self.table[slot] as usize == from + 1 {
                self.table[slot] = (to + 1) as u32;
            }
        }
        self.hits[from] = 0;
    }

    /// The confirmed obstacle points within `radius_m` of `centre_ned_m`, seen within the
    /// hold time or near the vehicle: each with its offset from the centre (north, east,
    /// down) and its distance squared (the filter takes the root only where a point binds).
    pub fn near(
        &self,
        centre_ned_m: [f32; 3],
        radius_m: f32,
    ) -> impl Iterator<Item = ([f32; 3], f32)> + '_ {
        let fresh = self.freshness();
        let r2 = radius_m * radius_m;
        (0..self.len).filter_map(move |i| {
            let (off, d2, kept) = self.sample(i, centre_ned_m, r2, &fresh);
            kept.then_some((off, d2))
        })
    }

    /// [`LocalMap::near`] into buffers: the offsets (north, east, down) and distances squared
    /// of the points it yields, in order, into the first slots of `off` and `d2`; how many
    /// (at most the shortest buffer's length).
    ///
    /// Two passes: the first writes every slot's distance squared into `d2` (infinite for
    /// one not kept) with nothing but arithmetic over the arrays, so it runs four slots at
    /// a time; the second moves the kept ones to the buffers' front, in place (a point goes
    /// to a slot at or before its own). As
    /// one pass per slot, with its outputs written at a moving count, it compiled to scalar
    /// code with spilled registers and was half the filter's time (docs/benchmarks.md).
    /// With `ahead`, the points beyond `radius_m` within its corridor are yielded too.
    pub fn near_into(
        &self,
        centre_ned_m: [f32; 3],
        radius_m: f32,
        ahead: Option<Ahead>,
        off: [&mut [f32]; 3],
        d2: &mut [f32],
    ) -> usize {
        let fresh = self.freshness();
        let r2 = radius_m * radius_m;
        let ahead = ahead.unwrap_or(Ahead {
            vel_ned_m_s: [0.0; 3],
            reach_m: 0.0,
            width_m: 0.0,
        });
        let v = ahead.vel_ned_m_s;
        let speed2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
        // No corridor without a speed (its test divides by it, multiplied out).
        let reach2 = if speed2 > 1e-6 {
            ahead.reach_m * ahead.reach_m
        } else {
            -1.0
        };
        let width2_speed2 = ahead.width_m * ahead.width_m * speed2;
        let [on, oe, od] = off;
        let cap = on.len().min(oe.len()).min(od.len()).min(d2.len());
        // Slots beyond the buffers cannot be staged in `d2`: the slot-at-a-time pass.
        if d2.len() < self.len {
            let mut m = 0;
            for i in 0..self.len {
                if m == cap {
                    break;
                }
                let (o, dd, kept) = self.sample(i, centre_ned_m, r2.max(reach2), &fresh);
                let along = o[0] * v[0] + o[1] * v[1] + o[2] * v[2];
                let within =
                    (dd <= r2) | ((along > 0.0) & (dd * speed2 - along * along < width2_speed2));
                on[m] = o[0];
                oe[m] = o[1];
                od[m] = o[2];
                d2[m] = dd;
                m += usize::from(kept & within);
            }
            return m;
        }
        let n = self.len;
        let min_hits = self.config.min_hits;
        let [cn, ce, cd] = centre_ned_m;
        let [an, ae, ad] = fresh.at_ned_m;
        let staged = &mut d2[..n];
        for ((((((q, &x), &y), &z), &h), &seen), &mv) in staged
            .iter_mut()
            .zip(&self.north[..n])
            .zip(&self.east[..n])
            .zip(&self.down[..n])
            .zip(&self.hits[..n])
            .zip(&self.seen_ms[..n])
            .zip(&self.mover[..n])
        {
            let (a, b, c) = (x - cn, y - ce, z - cd);
            let dd = a * a + b * b + c * c;
            let along = a * v[0] + b * v[1] + c * v[2];
            let within = (dd <= r2)
                | ((dd <= reach2) & (along > 0.0) & (dd * speed2 - along * along < width2_speed2));
            let (a, b, c) = (x - an, y - ae, z - ad);
            let at2 = a * a + b * b + c * c;
            let kept = (h >= min_hits)
                & within
                & ((seen >= fresh.oldest_ms) | ((at2 <= fresh.keep2) & (mv == 0)));
            *q = if kept { dd } else { f32::INFINITY };
        }
        let mut m = 0;
        for i in 0..n {
            let dd = d2[i];
            if dd == f32::INFINITY {
                continue;
            }
            if m == cap {
                break;
            }
            on[m] = self.north[i] - cn;
            oe[m] = self.east[i] - ce;
            od[m] = self.down[i] - cd;
            d2[m] = dd;
            m += 1;
        }
        m
    }

    /// Slot `i`'s offset from `centre`, its distance squared, and whether it is a confirmed
    /// point within `r2` of it, seen within the hold time or near the vehicle; without a
    /// branch.
    #[inline(always)]
    fn sample(
        &self,
        i: usize,
        centre: [f32; 3],
        r2: f32,
        fresh: &Freshness,
    ) -> ([f32; 3], f32, bool) {
        let (off, d2) = self.offset(i, centre);
        let at2 = self.offset(i, fresh.at_ned_m).1;
        let seen =
            (self.seen_ms[i] >= fresh.oldest_ms) | ((at2 <= fresh.keep2) & (self.mover[i] == 0));
        let kept = (d2 <= r2) & (self.hits[i] >= self.config.min_hits) & seen;
        (off, d2, kept)
    }

    /// Slot `i`'s offset from `centre` and its distance squared.
    #[inline]
    fn offset(&self, i: usize, centre: [f32; 3]) -> ([f32; 3], f32) {
        let off = [
            self.north[i] - centre[0],
            self.east[i] - centre[1],
            self.down[i] - centre[2],
        ];
        (off, off[0] * off[0] + off[1] * off[1] + off[2] * off[2])
    }

    /// `t_ns` as `seen_ms` counts it (stamps before the epoch count as it).
    fn tick(&self, t_ns: u64) -> u32 {
        u32::try_from(t_ns.saturating_sub(self.epoch_ns) / 1_000_000).unwrap_or(u32::MAX)
    }

    /// Moves the clock to `t_ns`; the epoch moves on by 2^30 ms (12 days) when `seen_ms`
    /// nears half its range, the points' stamps with it.
    fn advance_to(&mut self, t_ns: u64) {
        const SHIFT_MS: u32 = 1 << 30;
        if self.epoch_ns == 0 {
            // A second before the first stamp: another sensor's samples may be stamped a
            // little earlier, and a stamp before the epoch would count as the epoch itself,
            // so its point would expire early.
            self.epoch_ns = t_ns.saturating_sub(1_000_000_000).max(1);
        }
        self.now_ns = self.now_ns.max(t_ns);
        if self.tick(self.now_ns) >= 2 * SHIFT_MS {
            self.epoch_ns += u64::from(SHIFT_MS) * 1_000_000;
            for s in self.seen_ms.iter_mut() {
                *s = s.saturating_sub(SHIFT_MS);
            }
        }
    }

    /// What keeps a point now: seen within the hold time, or near the vehicle.
    fn freshness(&self) -> Freshness {
        let hold_ns = (self.config.hold_s.max(0.0) * 1e9) as u64;
        Freshness {
            oldest_ms: self.tick(self.now_ns.saturating_sub(hold_ns)),
            at_ned_m: self.at_ned_m,
            keep2: self.config.keep_m * self.config.keep_m,
        }
    }

    /// Every confirmed point within the hold time (for logs and tests).
    pub fn points(&self) -> impl Iterator<Item = MapPoint> + '_ {
        self.near([0.0; 3], f32::INFINITY)
            .map(|(p, _)| MapPoint { pos_ned_m: p })
    }
}

/// The voxel table's first slot for a packed voxel (Fibonacci hashing).
fn home(key: u64) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as usize & (TABLE - 1)
}

/// True when table slot `slot` lies within the probes from `home`.
fn in_window(home: usize, slot: usize) -> bool {
    slot.wrapping_sub(home) & (TABLE - 1) < PROBES
}

/// True when a pixel next to (`row`, `col`) of a `w` x `h` image reads within 10 % (at least
/// 5 cm) of `mm`: a surface spans pixels, a speckle is one. Two speckles 0.14 m under the
/// downward camera made a point inside the vehicle's sphere, and the filter's escape from it
/// lifted a vehicle into a door's lintel (docs/safety.md, the local obstacle map).
fn has_a_neighbour_near(px: &[u16], w: usize, h: usize, row: usize, col: usize, mm: u16) -> bool {
    let tol = (u32::from(mm) / 10).max(50);
    (row.saturating_sub(1)..(row + 2).min(h)).any(|r| {
        (col.saturating_sub(1)..(col + 2).min(w)).any(|c| {
            let v = px[r * w + c];
            (r, c) != (row, col) && v != 0 && u32::from(v).abs_diff(u32::from(mm)) <= tol
        })
    })
}

/// Squared distance between two points, m^2.
fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// `x.floor() as i64` without a call into libm: the baseline x86-64 target has no rounding
/// instruction, and `floor` and `round` were a tenth of the map update's time.
#[inline]
pub(super) fn floor_i64(x: f32) -> i64 {
    let i = x as i64;
    i - i64::from((i as f32) > x)
}

/// A pose the map can place returns from.
pub(super) fn pose_ok(state: &EstState) -> bool {
    state.pos_ned_m.iter().all(|v| v.is_finite()) && state.yaw_rad.is_finite()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(pos: [f32; 3], yaw: f32) -> EstState {
        EstState {
            pos_ned_m: pos,
            yaw_rad: yaw,
            ..EstState::default()
        }
    }

    fn scan(stamp_ns: u64, ranges: &[(usize, f32)]) -> LidarScan {
        let mut s = LidarScan {
            angle_increment_rad: std::f32::consts::TAU / 72.0,
            range_min_m: 0.1,
            range_max_m: 12.0,
            count: 72,
            ..LidarScan::default()
        };
        s.header.stamp_ns = stamp_ns;
        s.ranges_m[..72].fill(12.0);
        for &(i, r) in ranges {
            s.ranges_m[i] = r;
        }
        s
    }

    #[test]
    fn a_scan_return_is_placed_in_the_estimate_frame_and_confirmed_by_a_second_hit() {
        let mut m = LocalMap::new(MapConfig::default());
        // Facing east, a return 2 m to the right (sector 18) lies 2 m south.
        let st = state([1.0, 1.0, -1.5], std::f32::consts::FRAC_PI_2);
        m.observe_scan(&scan(1_000, &[(18, 2.0)]), &st);
        assert_eq!(m.points().count(), 0, "one hit is not an obstacle yet");
        // The same scan again (same stamp) is not a second hit.
        m.observe_scan(&scan(1_000, &[(18, 2.0)]), &st);
        assert_eq!(m.points().count(), 0);
        m.observe_scan(&scan(2_000, &[(18, 2.0)]), &st);
        let p: Vec<_> = m.points().collect();
        assert_eq!(p.len(), 1, "{p:?}");
        let [n, e, d] = p[0].pos_ned_m;
        assert!((n + 1.0).abs() < 1e-4 && (e - 1.0).abs() < 1e-4, "{n} {e}");
        assert!(
            (d + 1.8).abs() < 1e-5,
            "at the scan plane, 0.3 m above the feet: {d}"
        );
    }

    #[test]
    fn floor_without_libm_agrees_with_floor() {
        let mut rng = world::rng::Rng::new(5);
        for k in 0..20_000 {
            // Whole numbers, halves and random values on both sides of zero.
            let x = match k % 3 {
                0 => (k as f32 - 10_000.0) * 0.5,
                1 => -(k as f32) * 0.5,
                _ => rng.uniform(-1e4, 1e4) as f32,
            };
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
        assert_eq!(floor_i64(-0.0), 0);
        assert_eq!(floor_i64(f32::NAN), 0);
    }

    #[test]
    fn a_point_the_scan_sees_through_is_dropped() {
        let mut m = LocalMap::new(MapConfig::default());
        let st = state([0.0, 0.0, -1.0], 0.0);
        m.observe_scan(&scan(1, &[(0, 1.0)]), &st);
        m.observe_scan(&scan(2, &[(0, 1.0)]), &st);
        assert_eq!(m.near([0.0; 3], 5.0).count(), 1);
        // The next scan's ray in that direction returns from 3 m: what was at 1 m has gone.
        m.observe_scan(&scan(3, &[(0, 3.0)]), &st);
        let near: Vec<_> = m.near([0.0, 0.0, -1.3], 1.5).collect();
        assert!(near.is_empty(), "{near:?}");
    }

    #[test]
    fn the_scan_keeps_a_surface_it_passes_just_over() {
        let mut m = LocalMap::new(MapConfig::default());
        // The plane is 0.3 m above the feet: 1.3 m up. A shelf's top 2 cm under it, 1 m ahead.
        let top = [1.0, 0.0, -1.28];
        m.insert_confirmed(top, 1);
        let st = state([0.0, 0.0, -1.0], 0.0);
        // Every ray returns from nothing (12 m): the one over the shelf passes 2 cm above it.
        for t in 2..6 {
            m.observe_scan(&scan(t, &[]), &st);
        }
        assert_eq!(m.near(top, 0.05).count(), 1);
    }

    #[test]
    fn the_scan_keeps_what_a_camera_saw_just_off_its_plane_and_drops_its_own_points() {
        // The plane is 1.3 m up. A shelf's underside 5 mm above it, 1 m ahead, as the forward
        // camera saw it; and a point of the scan's own on the plane, 1 m to the left.
        let mut m = LocalMap::new(MapConfig::default());
        let underside = [1.0, 0.0, -1.305];
        let own = [0.0, -1.0, -1.3];
        m.insert_confirmed_by_camera(underside, 1);
        m.insert_confirmed(own, 1);
        let st = state([0.0, 0.0, -1.0], 0.0);
        // Every ray returns from nothing (12 m): each passes under the one and through the other.
        for t in 2..6 {
            m.observe_scan(&scan(t, &[]), &st);
        }
        assert_eq!(m.near(underside, 0.05).count(), 1, "the camera's point");
        assert_eq!(m.near(own, 0.05).count(), 0, "the scan's own point");
    }

    #[test]
    fn a_thin_shelf_seen_edge_on_is_in_the_map_whichever_row_it_falls_on() {
        let cfg = MapConfig::default();
        assert_eq!(cfg.forward_stride, 4);
        let mut img = DepthImage {
            width: 8,
            height: 8,
            fx: 4.0,
            fy: 4.0,
            cx: 3.5,
            cy: 3.5,
            ..DepthImage::default()
        };
        // Beyond the map's range but row 1, a shelf's edge 2 m ahead.
        img.depth_mm[..64].fill(6000);
        img.depth_mm[8..16].fill(2000);
        let st = state([0.0, 0.0, -1.0], 0.0);
        let mut m = LocalMap::new(cfg);
        for t in 1..3 {
            img.header.stamp_ns = t;
            m.observe_depth(DepthView::Forward, &img, &st);
        }
        let p: Vec<_> = m.points().collect();
        assert!(!p.is_empty());
        assert!(
            p.iter().all(|p| (p.pos_ned_m[0] - 2.0).abs() < 1e-3),
            "{p:?}"
        );
    }

    #[test]
    fn a_lone_speckle_of_the_downward_camera_is_not_taken_in_and_a_surface_is() {
        // The downward camera 1.2 m over the floor; one pixel (a block's centre) reads 0.14 m,
        // in two images: a speckle, not a surface.
        let mut img = DepthImage {
            width: 4,
            height: 4,
            fx: 4.0,
            fy: 4.0,
            cx: 1.5,
            cy: 1.5,
            ..DepthImage::default()
        };
        let st = state([0.0, 0.0, -1.0], 0.0);
        let mut m = LocalMap::new(MapConfig::default());
        let centre = [0.0, 0.0, -1.4];
        for t in [1, 2] {
            img.depth_mm[..16].fill(1200);
            img.depth_mm[4 + 1] = 140;
            img.header.stamp_ns = t;
            m.observe_depth(DepthView::Down, &img, &st);
        }
        assert_eq!(
            m.near(centre, 0.6).count(),
            0,
            "the speckle is not an obstacle"
        );
        // A surface 0.14 m under the camera over two pixels (a wall's top): taken in.
        for t in [3, 4] {
            img.depth_mm[..16].fill(1200);
            img.depth_mm[4 + 1] = 140;
            img.depth_mm[4 + 2] = 145;
            img.header.stamp_ns = t;
            m.observe_depth(DepthView::Down, &img, &st);
        }
        assert_eq!(m.near(centre, 0.6).count(), 1);
    }

    #[test]
    fn a_voxel_keeps_the_return_nearest_the_vehicle() {
        let mut m = LocalMap::new(MapConfig::default());
        // The vehicle at the origin; two returns in one 0.15 m voxel, the nearer first.
        m.age_to(1_000_000, [0.0; 3]);
        m.insert([0.91, 0.01, -0.91], 1_000_000, false);
        m.insert([1.04, 0.14, -1.04], 2_000_000, false);
        let pts: Vec<_> = m.points().collect();
        assert_eq!(pts.len(), 1);
        assert_eq!(pts[0].pos_ned_m, [0.91, 0.01, -0.91]);
        // From the voxel's other side the other return is the nearer one.
        m.age_to(3_000_000, [2.0, 0.3, -1.5]);
        m.insert([1.04, 0.14, -1.04], 3_000_000, false);
        let pts: Vec<_> = m.points().collect();
        assert_eq!(pts[0].pos_ned_m, [1.04, 0.14, -1.04]);
    }

    #[test]
    fn near_points_are_kept_out_of_view_and_far_ones_expire() {
        // Every later scan returns from 0.5 m all round: it never looks past the point.
        let short: Vec<_> = (0..72).map(|i| (i, 0.5)).collect();
        let mut m = LocalMap::new(MapConfig::default());
        let st = state([0.0, 0.0, -1.0], 0.0);
        m.observe_scan(&scan(1, &[(0, 1.0)]), &st);
        m.observe_scan(&scan(2, &[(0, 1.0)]), &st);
        let at_point = [1.0, 0.0, -1.3];
        // The vehicle stays beside it, 10 s unseen: kept (it might be the beam overhead).
        m.observe_scan(&scan(10_000_000_000, &short), &st);
        assert_eq!(m.near(at_point, 0.3).count(), 1);
        // The vehicle 5 m away: dropped after the hold time.
        let away = state([6.0, 0.0, -1.0], 0.0);
        m.observe_scan(&scan(10_000_000_001, &short), &away);
        assert_eq!(m.near(at_point, 0.3).count(), 0);
    }

    /// The buffered query yields what the plain one does, in the same order, whatever mix of
    /// confirmed, unconfirmed, fresh, stale, near and far points the ring holds.
    #[test]
    fn the_buffered_query_yields_the_points_the_plain_one_does() {
        let mut m = LocalMap::new(MapConfig::default());
        let mut rng = world::rng::Rng::new(7);
        for k in 0..3000u64 {
            let p = [
                rng.uniform(-8.0, 8.0) as f32,
                rng.uniform(-8.0, 8.0) as f32,
                rng.uniform(-3.0, 0.0) as f32,
            ];
            let t = k * 3_000_000;
            if rng.uniform(0.0, 1.0) < 0.7 {
                m.insert_confirmed(p, t);
            } else {
                m.age_to(t, [0.0; 3]);
                m.insert(p, t, false);
            }
        }
        // Late enough that the first points are past the hold time.
        m.age_to(9_500_000_000, [1.0, -2.0, -1.0]);
        let centre = [0.5, 0.5, -1.2];
        let plain: Vec<_> = m.near(centre, 4.0).collect();
        let (mut on, mut oe, mut od, mut d2) = (
            vec![0.0; CAPACITY],
            vec![0.0; CAPACITY],
            vec![0.0; CAPACITY],
            vec![0.0; CAPACITY],
        );
        let n = m.near_into(centre, 4.0, None, [&mut on, &mut oe, &mut od], &mut d2);
        let buffered: Vec<_> = (0..n).map(|i| ([on[i], oe[i], od[i]], d2[i])).collect();
        assert!(
            plain.len() > 100 && plain.len() < m.len(),
            "{}",
            plain.len()
        );
        assert_eq!(plain, buffered);
        // Buffers shorter than the ring: the first that fit.
        let short = m.near_into(
            centre,
            4.0,
            None,
            [&mut on[..50], &mut oe, &mut od],
            &mut d2[..60],
        );
        assert_eq!(short, 50);
        assert_eq!(
            on[..50],
            buffered.iter().map(|b| b.0[0]).take(50).collect::<Vec<_>>()[..]
        );
    }

    /// With a corridor: the points within the radius, and beyond it those ahead within the
    /// corridor's width up to its reach; none behind, none beside it, none past its reach;
    /// the slot-at-a-time pass (short buffers) agrees.
    #[test]
    fn the_corridor_ahead_adds_the_points_the_momentum_sweeps_and_no_others() {
        let mut m = LocalMap::new(MapConfig::default());
        let pts = [
            ([1.0, 0.0, 0.0], true),   // within the radius
            ([0.0, -1.2, 0.0], true),  // within the radius, beside
            ([2.5, 0.3, 0.0], true),   // ahead, in the corridor
            ([2.5, 0.0, 0.45], true),  // ahead, in the corridor, below
            ([2.5, 1.0, 0.0], false),  // ahead, beside the corridor
            ([-2.5, 0.0, 0.0], false), // behind
            ([3.5, 0.0, 0.0], false),  // past the reach
        ];
        for (p, _) in pts {
            m.insert_confirmed(p, 1);
        }
        let ahead = Ahead {
            vel_ned_m_s: [0.8, 0.0, 0.0],
            reach_m: 3.0,
            width_m: 0.5,
        };
        let mut b = [[0.0f32; 16]; 4];
        let [on, oe, od, d2] = &mut b;
        let n = m.near_into([0.0; 3], 1.5, Some(ahead), [on, oe, od], d2);
        let got: Vec<_> = (0..n).map(|i| [on[i], oe[i], od[i]]).collect();
        let want: Vec<_> = pts.iter().filter(|p| p.1).map(|p| p.0).collect();
        assert_eq!(got, want);
        let [on, oe, od, d2] = &mut b;
        let short = m.near_into([0.0; 3], 1.5, Some(ahead), [on, oe, od], &mut d2[..3]);
        assert_eq!(short, 3);
        assert_eq!([on[2], oe[2], od[2]], want[2]);
    }

    /// Past half the 32-bit millisecond range the epoch moves on and the points' ages hold.
    #[test]
    fn ages_hold_across_a_move_of_the_epoch() {
        let mut m = LocalMap::new(MapConfig::default());
        let t0 = 1_000_000_000;
        m.insert_confirmed([4.0, 0.0, -1.0], t0);
        // 25 days on (past 2^31 ms), the vehicle far off: the old point has expired.
        let later = t0 + 25 * 86_400 * 1_000_000_000;
        m.age_to(later, [0.0; 3]);
        m.insert_confirmed([4.0, 1.0, -1.0], later);
        m.age_to(later + 1_000_000_000, [-10.0, 0.0, -1.0]);
        assert!(m.epoch_ns > t0);
        let pts: Vec<_> = m.near([4.0, 0.5, -1.0], 1.0).collect();
        assert_eq!(pts.len(), 1, "only the point seen a second ago");
        assert!((pts[0].0[1] - 0.5).abs() < 1e-3);
    }

    #[test]
    fn a_point_a_camera_sees_through_is_dropped() {
        let cfg = MapConfig {
            forward_stride: 1,
            ..MapConfig::default()
        };
        let mut m = LocalMap::new(cfg);
        let mut img = DepthImage {
            width: 4,
            height: 4,
            fx: 2.0,
            fy: 2.0,
            cx: 1.5,
            cy: 1.5,
            ..DepthImage::default()
        };
        img.depth_mm[..16].fill(2000);
        let st = state([0.0, 0.0, -1.0], 0.0);
        for t in 1..3 {
            img.header.stamp_ns = t;
            m.observe_depth(DepthView::Forward, &img, &st);
        }
        let wall = m.points().count();
        assert!(wall > 0);
        // The wall has gone: every pixel now reads 5 m.
        img.depth_mm[..16].fill(5000);
        img.header.stamp_ns = 3;
        m.observe_depth(DepthView::Forward, &img, &st);
        // All gone but the points more than 0.5 m above the camera (at 1.2 m up): what
        // hangs overhead is never cleared.
        let left: Vec<_> = m
            .points()
            .filter(|p| p.pos_ned_m[0] < 3.0 && p.pos_ned_m[2] > -1.7)
            .collect();
        assert!(left.is_empty(), "of {wall}: {left:?}");
        assert!(m.points().count() > 0, "the overhead ones are kept");
    }

    #[test]
    fn a_point_at_an_edge_is_kept_while_a_neighbouring_pixel_still_sees_the_object() {
        let cfg = MapConfig {
            forward_stride: 1,
            ..MapConfig::default()
        };
        let mut m = LocalMap::new(cfg);
        let mut img = DepthImage {
            width: 4,
            height: 4,
            fx: 2.0,
            fy: 2.0,
            cx: 1.5,
            cy: 1.5,
            ..DepthImage::default()
        };
        // A barrier's top edge in row 2 (rows 2 and 3 read 2 m, under the camera's axis).
        img.depth_mm[..16].fill(5000);
        img.depth_mm[8..16].fill(2000);
        let st = state([0.0, 0.0, -1.0], 0.0);
        for t in 1..3 {
            img.header.stamp_ns = t;
            m.observe_depth(DepthView::Forward, &img, &st);
        }
        // Row 2's points lie 1 m above row 3's.
        let lowest = m.points().map(|p| p.pos_ned_m[2]).fold(f32::MIN, f32::max);
        let edge = move |m: &LocalMap| {
            m.points()
                .filter(|p| p.pos_ned_m[0] < 3.0 && p.pos_ned_m[2] < lowest - 0.5)
                .count()
        };
        assert!(edge(&m) > 0);
        // The camera moved a little: row 2 now reads past (a grazing view of the edge), row 3
        // still sees the barrier. Row 2's points, next to row 3: kept.
        img.depth_mm[8..12].fill(5000);
        for t in 3..8 {
            img.header.stamp_ns = t;
            m.observe_depth(DepthView::Forward, &img, &st);
        }
        assert!(edge(&m) > 0);
        // The barrier has gone: every pixel reads 5 m, and the edge goes too.
        img.depth_mm[..16].fill(5000);
        for t in 8..12 {
            img.header.stamp_ns = t;
            m.observe_depth(DepthView::Forward, &img, &st);
        }
        assert_eq!(edge(&m), 0);
    }

    #[test]
    fn depth_pixels_are_back_projected_for_both_cameras() {
        let mut img = DepthImage {
            width: 4,
            height: 4,
            fx: 2.0,
            fy: 2.0,
            cx: 1.5,
            cy: 1.5,
            ..DepthImage::default()
        };
        // One pixel (row 3, column 1) at 2 m: xc = -0.25, yc = 0.75.
        img.depth_mm[3 * 4 + 1] = 2000;
        let cfg = MapConfig {
            forward_stride: 1,
            down_stride: 1,
            min_hits: 1,
            ..MapConfig::default()
        };
        let st = state([0.0, 0.0, -1.0], 0.0);
        let mut m = LocalMap::new(cfg);
        img.header.stamp_ns = 1;
        m.observe_depth(DepthView::Forward, &img, &st);
        let p: Vec<_> = m.points().collect();
        assert_eq!(p.len(), 1);
        // Forward 2 m, left 0.5 m, 1.5 m below the camera (1.2 m up).
        let [n, e, d] = p[0].pos_ned_m;
        assert!((n - 2.0).abs() < 1e-5 && (e + 0.5).abs() < 1e-5 && (d - 0.3).abs() < 1e-5);
        // A neighbour too (near the camera the downward one takes only a surface, not a lone
        // pixel; at 2 m either).
        img.depth_mm[2 * 4 + 1] = 2000;
        let mut m = LocalMap::new(cfg);
        m.observe_depth(DepthView::Down, &img, &st);
        // Looking down: 1.5 m behind, 0.5 m left, 2 m below the camera.
        let at = |p: &MapPoint| {
            let [n, e, d] = p.pos_ned_m;
            (n + 1.5).abs() < 1e-5 && (e + 0.5).abs() < 1e-5 && (d - 0.8).abs() < 1e-5
        };
        assert!(
            m.points().any(|p| at(&p)),
            "{:?}",
            m.points().collect::<Vec<_>>()
        );
    }

    #[test]
    fn the_upward_ranger_places_its_returns_from_its_own_mount() {
        // A ranger 0.35 m above the feet, cameras at 0.2 m: a ceiling 1 m above the ranger
        // is 1.35 m above the feet, not 1.2 m.
        let cfg = MapConfig {
            min_hits: 1,
            ranger_up_m: 0.35,
            ..MapConfig::default()
        };
        let st = state([0.0, 0.0, -1.0], 0.0);
        let mut m = LocalMap::new(cfg);
        m.observe_depth(
            DepthView::Up,
            &crate::safety::headroom::tests::ranger(1000, 1),
            &st,
        );
        let highest = m.points().map(|p| p.pos_ned_m[2]).fold(f32::MAX, f32::min);
        assert!((highest - (-1.0 - 0.35 - 1.0)).abs() < 1e-4, "{highest}");
    }

    #[test]
    fn a_full_ring_gives_away_far_points_anywhere_before_an_objects_taken_in_together() {
        // The beam of `apf_beam_across_a_corridor_2_181`: its points went into the ring
        // together, so the window at the hand held nothing else when the ring was full, while
        // most of the ring held far points not seen lately.
        let mut m = LocalMap::new(MapConfig::default());
        let v = m.config().voxel_m;
        let mut t_ns = 1_000_000u64;
        m.age_to(t_ns, [0.0; 3]);
        // More points than the hand's window, all within `keep_m`.
        let beam: Vec<[f32; 3]> = (0..60)
            .map(|k| {
                [
                    0.6,
                    ((k % 20) as f32 - 10.0) * v,
                    -0.3 - (k / 20) as f32 * v,
                ]
            })
            .collect();
        // What the map took in (a voxel may merge two of them).
        for &p in &beam {
            m.insert_confirmed(p, t_ns);
        }
        let taken: Vec<[f32; 3]> = beam
            .iter()
            .copied()
            .filter(|&p| m.near(p, 0.01).count() == 1)
            .collect();
        assert!(
            taken.len() > OVERWRITE_TRIES + 20,
            "{} taken in",
            taken.len()
        );
        // Far walls (5 m off and more, beyond `keep_m`), a new voxel each millisecond: they fill
        // the ring, then each needs a slot of a full ring.
        let mut wall = (0..).map(|k: i32| {
            let e = ((k % 100) - 50) as f32 * v;
            let d = ((k / 100 % 100) - 50) as f32 * v;
            [5.0 + (k / 10_000) as f32 * v, e, d]
        });
        let mut step = |m: &mut LocalMap| {
            t_ns += 1_000_000;
            m.age_to(t_ns, [0.0; 3]);
            let p = wall.next().unwrap_or([0.0; 3]);
            m.insert_confirmed(p, t_ns);
        };
        while m.len() < CAPACITY {
            step(&mut m);
        }
        for _ in 0..2 * CAPACITY {
            step(&mut m);
        }
        assert_eq!(m.len(), CAPACITY, "the ring is full");
        let held = taken
            .iter()
            .filter(|&&p| m.near(p, 0.01).count() == 1)
            .count();
        assert_eq!(held, taken.len(), "the beam's points were given away");
    }

    #[test]
    fn a_full_ring_overwrites_its_farthest_old_points_before_a_near_one() {
        // The falsifier's `apf_beam_across_a_corridor_2_181`: a beam's near edge, seen once
        // and then out of every sensor's view, overwritten as the ring's oldest point while
        // the vehicle hovered in front of it, and backed into.
        let mut m = LocalMap::new(MapConfig::default());
        m.age_to(1_000_000, [0.0; 3]);
        let edge = [0.5, 0.0, -0.2];
        m.insert_confirmed(edge, 1_000_000);
        let v = m.config().voxel_m;
        let mut n = 0u64;
        'fill: for a in -19i32..=19 {
            for b in -19i32..=19 {
                for c in -19i32..=19 {
                    let p = [a as f32 * v, b as f32 * v, c as f32 * v];
                    let r2 = dist2(p, [0.0; 3]);
                    // Walls and floor farther off than the edge, all within `keep_m`.
                    if !(1.2 * 1.2..2.9 * 2.9).contains(&r2) {
                        continue;
                    }
                    n += 1;
                    let t_ns = 1_000_000 + n * 10_000_000;
                    m.age_to(t_ns, [0.0; 3]);
                    m.insert(p, t_ns, false);
                    m.insert(p, t_ns, false);
                    if n as usize >= 2 * CAPACITY {
                        break 'fill;
                    }
                }
            }
        }
        assert!(n as usize >= 2 * CAPACITY, "only {n} voxels");
        assert_eq!(m.len(), CAPACITY, "the ring is full");
        assert_eq!(
            m.near(edge, 0.05).count(),
            1,
            "the near edge was overwritten"
        );
    }

    #[test]
    fn a_point_still_seen_outlives_turns_of_the_ring_and_a_speckle_does_not() {
        let mut m = LocalMap::new(MapConfig::default());
        m.age_to(1_000_000, [0.0; 3]);
        // A shelf's end beside the hovering vehicle, and a speckle seen once; then three
        // rings' worth of new surfaces near the vehicle.
        let shelf = [0.5, 0.0, -0.2];
        let speckle = [-0.5, 0.0, -0.2];
        m.insert_confirmed(shelf, 1_000_000);
        m.insert(speckle, 1_000_000, false);
        let v = m.config().voxel_m;
        let mut n = 0u64;
        let mut last = [0.0; 3];
        'fill: for a in -19i32..=19 {
            for b in -19i32..=19 {
                for c in -19i32..=19 {
                    let p = [a as f32 * v, b as f32 * v, c as f32 * v];
                    let r2 = dist2(p, [0.0; 3]);
                    if r2 > 2.9 * 2.9 || dist2(p, shelf) < 0.25 || dist2(p, speckle) < 0.25 {
                        continue;
                    }
                    n += 1;
                    // Seen twice: confirmed points, as a floor or a wall is.
                    let t_ns = 1_000_000 + n * 10_000_000;
                    m.age_to(t_ns, [0.0; 3]);
                    m.insert(p, t_ns, false);
                    m.insert(p, t_ns, false);
                    last = p;
                    if n.is_multiple_of(100) {
                        // Every second the scan returns from the shelf's end again: it was
                        // held till now.
                        assert_eq!(m.near(shelf, 0.05).count(), 1, "overwritten by {n}");
                        m.insert(shelf, t_ns, false);
                    }
                    if n as usize >= 3 * CAPACITY {
                        break 'fill;
                    }
                }
            }
        }
        assert!(n as usize >= 3 * CAPACITY, "only {n} voxels");
        assert_eq!(
            m.near(shelf, 0.05).count(),
            1,
            "the shelf's end was overwritten"
        );
        let held = |p: [f32; 3]| (0..CAPACITY).any(|i| m.hits[i] > 0 && m.offset(i, p).1 < 1e-6);
        assert!(!held(speckle), "the speckle is still held");
        assert!(held(last), "the newest point is not held");
    }

    #[test]
    fn a_team_mate_s_returns_expire_near_the_vehicle_and_a_wall_s_do_not() {
        let mut m = LocalMap::new(MapConfig::default());
        m.age_to(1_000_000_000, [0.0; 3]);
        // A team-mate hovering 1 m north with its feet level with the vehicle's; a wall
        // 1 m east.
        let mate = MoverNed {
            pos_ned_m: [1.0, 0.0, 0.0],
            vel_ned_m_s: [0.0; 3],
        };
        m.set_movers(&[mate]);
        let on_mate = [0.8, 0.1, -0.3];
        let wall = [0.0, 1.0, -0.3];
        m.insert_confirmed(on_mate, 1_000_000_000);
        m.insert_confirmed(wall, 1_000_000_000);
        // It flies on; nothing looks that way again.
        m.set_movers(&[MoverNed {
            pos_ned_m: [9.0, 0.0, 0.0],
            ..mate
        }]);
        m.age_to(1_500_000_000, [0.0; 3]);
        assert_eq!(m.near(on_mate, 0.05).count(), 1, "within the hold time");
        m.age_to(4_000_000_000, [0.0; 3]);
        assert_eq!(
            m.near(on_mate, 0.05).count(),
            0,
            "the team-mate's point is held"
        );
        assert_eq!(m.near(wall, 0.05).count(), 1, "the wall was dropped");
        // A report that is not finite marks nothing.
        m.set_movers(&[MoverNed {
            pos_ned_m: [f32::NAN, 0.0, 0.0],
            ..mate
        }]);
        assert!(!m.in_a_mover(on_mate));
    }

    #[test]
    fn a_wall_seen_before_a_team_mate_hovered_beside_it_stays_held() {
        let mut m = LocalMap::new(MapConfig::default());
        m.age_to(1_000_000_000, [0.0; 3]);
        // A wall 0.6 m east, above the scan plane, seen with no team-mate about.
        let wall = [0.0, 0.6, -0.8];
        m.insert_confirmed(wall, 1_000_000_000);
        // A team-mate then hovers 0.3 m from it, its reported body taking in the wall, and
        // the wall's return comes again meanwhile.
        let mate = MoverNed {
            pos_ned_m: [0.0, 0.9, -0.5],
            vel_ned_m_s: [0.0; 3],
        };
        m.set_movers(&[mate]);
        assert!(m.in_a_mover(wall));
        m.insert(wall, 1_100_000_000, false);
        m.set_movers(&[]);
        // Nothing sees it again: near the vehicle it is held as structure.
        m.age_to(10_000_000_000, [0.0; 3]);
        assert_eq!(m.near(wall, 0.05).count(), 1, "the wall expired");
    }

    #[test]
    fn a_malformed_image_or_pose_adds_nothing_and_the_ring_wraps() {
        let mut m = LocalMap::new(MapConfig::default());
        let bad = DepthImage {
            width: 4,
            height: 4,
            fx: f32::NAN,
            ..DepthImage::default()
        };
        m.observe_depth(DepthView::Forward, &bad, &state([0.0; 3], 0.0));
        m.observe_scan(&scan(5, &[(0, 1.0)]), &state([f32::NAN, 0.0, 0.0], 0.0));
        assert!(m.is_empty());
        // More distinct voxels than the capacity: the ring keeps the newest.
        for k in 0..(CAPACITY / 72 + 2) {
            let st = state([7.0 * k as f32, 0.0, 0.0], 0.0);
            let ranges: Vec<_> = (0..72).map(|i| (i, 3.0)).collect();
            m.observe_scan(&scan(10 + k as u64, &ranges), &st);
        }
        assert_eq!(m.len(), CAPACITY);
    }
}
