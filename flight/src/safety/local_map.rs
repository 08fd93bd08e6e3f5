//! A short-lived local obstacle map: the returns of every range sensor (the planar scan, the
//! forward and the downward depth image) as points in the estimate's frame (local NED), held
//! for a few seconds, so that what has left the field of view (a barrier now under the
//! vehicle, a beam now above it) is not forgotten.
//!
//! One point per voxel: a fixed-size ring of points (structure of arrays, so the filter's scan
//! over them vectorises) and an open-addressed table from voxel to ring slot that merges
//! repeated returns. Nothing allocates after [`LocalMap::new`]. A voxel counts as an obstacle
//! once it was hit twice: a lone speckle pixel of a depth camera does not stop the vehicle.

use perception::samples::{DepthImage, LidarScan};
use policy::obs::EstState;

/// Points the map holds; the oldest is overwritten first.
pub const CAPACITY: usize = 4096;
/// Slots of the voxel table (a power of two, twice the capacity).
const TABLE: usize = 2 * CAPACITY;
/// Probes of the voxel table before a voxel is inserted anew.
const PROBES: usize = 4;
/// Depth closer than this is the camera's own noise, metres.
const DEPTH_MIN_M: f32 = 0.1;

/// Where the sensors sit and how the map keeps what they see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapConfig {
    /// Edge of a voxel, metres.
    pub voxel_m: f32,
    /// A point not seen again for this long is dropped, seconds.
    pub hold_s: f32,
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
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.15,
            hold_s: 2.0,
            min_hits: 2,
            forward_stride: 4,
            down_stride: 2,
            lidar_up_m: 0.3,
            camera_up_m: 0.2,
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
}

/// The obstacle points around the vehicle, local NED.
#[derive(Debug, Clone)]
pub struct LocalMap {
    config: MapConfig,
    north: Box<[f32]>,
    east: Box<[f32]>,
    down: Box<[f32]>,
    seen_ns: Box<[u64]>,
    hits: Box<[u8]>,
    key: Box<[u64]>,
    /// Ring slot + 1 per voxel-table slot; 0 is empty.
    table: Box<[u32]>,
    head: usize,
    len: usize,
    /// Newest sample stamp taken in: the map's clock, ns.
    now_ns: u64,
    last_scan_ns: u64,
    last_fwd_ns: u64,
    last_down_ns: u64,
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
            seen_ns: vec![0; CAPACITY].into_boxed_slice(),
            hits: vec![0; CAPACITY].into_boxed_slice(),
            key: vec![0; CAPACITY].into_boxed_slice(),
            table: vec![0; TABLE].into_boxed_slice(),
            head: 0,
            len: 0,
            now_ns: 0,
            last_scan_ns: 0,
            last_fwd_ns: 0,
            last_down_ns: 0,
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
        self.len = 0;
        self.last_scan_ns = 0;
        self.last_fwd_ns = 0;
        self.last_down_ns = 0;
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
        self.now_ns = self.now_ns.max(t);
        let n = (scan.count as usize).min(scan.ranges_m.len());
        let [pn, pe, pd] = state.pos_ned_m;
        let d = pd - self.config.lidar_up_m;
        for (i, &r) in scan.ranges_m[..n].iter().enumerate() {
            // No return reads the longest range; below the shortest is the sensor's own.
            if !(r.is_finite() && r > scan.range_min_m && r < scan.range_max_m) {
                continue;
            }
            let a = state.yaw_rad + scan.angle_min_rad + i as f32 * scan.angle_increment_rad;
            let (s, c) = a.sin_cos();
            self.insert([pn + r * c, pe + r * s, d], t);
        }
    }

    /// Takes a depth image from the camera looking `view`, seen from `state` (each sample
    /// once, as [`LocalMap::observe_scan`]).
    pub fn observe_depth(&mut self, view: DepthView, img: &DepthImage, state: &EstState) {
        let t = img.header.stamp_ns;
        let last = match view {
            DepthView::Forward => &mut self.last_fwd_ns,
            DepthView::Down => &mut self.last_down_ns,
        };
        if t <= *last || !pose_ok(state) {
            return;
        }
        *last = t;
        self.now_ns = self.now_ns.max(t);
        let (w, h) = (img.width as usize, img.height as usize);
        let px = img.pixels();
        let intrinsics_ok = [img.fx, img.fy, img.cx, img.cy]
            .iter()
            .all(|v| v.is_finite())
            && img.fx > 0.0
            && img.fy > 0.0;
        if px.len() != w * h || !intrinsics_ok {
            return;
        }
        let stride = match view {
            DepthView::Forward => self.config.forward_stride,
            DepthView::Down => self.config.down_stride,
        }
        .max(1) as usize;
        let (sy, cy) = state.yaw_rad.sin_cos();
        let [pn, pe, pd] = state.pos_ned_m;
        let cam_d = pd - self.config.camera_up_m;
        for row in (stride / 2..h).step_by(stride) {
            let yc = (row as f32 - img.cy) / img.fy;
            for col in (stride / 2..w).step_by(stride) {
                let mm = px[row * w + col];
                let z = f32::from(mm) * 1e-3;
                if mm == 0 || z < DEPTH_MIN_M {
                    continue;
                }
                let xc = (col as f32 - img.cx) / img.fx;
                // Body frame (forward, right, down) of the point.
                let (f, r, dn) = match view {
                    DepthView::Forward => (z, xc * z, yc * z),
                    DepthView::Down => (-yc * z, xc * z, z),
                };
                self.insert([pn + cy * f - sy * r, pe + sy * f + cy * r, cam_d + dn], t);
            }
        }
    }

    /// Merges a return at `p` (local NED) seen at `t_ns` into its voxel.
    fn insert(&mut self, p: [f32; 3], t_ns: u64) {
        let inv = 1.0 / self.config.voxel_m.max(0.01);
        let q = |v: f32| ((v * inv).floor() as i64 & 0x1F_FFFF) as u64;
        let key = (q(p[0]) << 42) | (q(p[1]) << 21) | q(p[2]);
        // Fibonacci hashing of the packed voxel.
        let h = (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as usize;
        let mut free = None;
        for k in 0..PROBES {
            let slot = (h + k) & (TABLE - 1);
            let idx = self.table[slot] as usize;
            if idx == 0 || self.key[idx - 1] != key || self.hits[idx - 1] == 0 {
                // Empty, or its ring slot was overwritten by another voxel.
                free.get_or_insert(slot);
                continue;
            }
            let i = idx - 1;
            self.north[i] = p[0];
            self.east[i] = p[1];
            self.down[i] = p[2];
            self.seen_ns[i] = t_ns;
            self.hits[i] = self.hits[i].saturating_add(1);
            return;
        }
        let i = self.head;
        self.head = (self.head + 1) % CAPACITY;
        self.len = (self.len + 1).min(CAPACITY);
        self.north[i] = p[0];
        self.east[i] = p[1];
        self.down[i] = p[2];
        self.seen_ns[i] = t_ns;
        self.hits[i] = 1;
        self.key[i] = key;
        // With every probed slot taken by live voxels, the point is still held, only not
        // merged with its later returns.
        if let Some(slot) = free {
            self.table[slot] = (i + 1) as u32;
        }
    }

    /// The confirmed obstacle points seen within the hold time, within `radius_m` of
    /// `centre_ned_m`: each with its offset from the centre (north, east, down) and distance.
    pub fn near(
        &self,
        centre_ned_m: [f32; 3],
        radius_m: f32,
    ) -> impl Iterator<Item = ([f32; 3], f32)> + '_ {
        let hold_ns = (self.config.hold_s.max(0.0) * 1e9) as u64;
        let oldest = self.now_ns.saturating_sub(hold_ns);
        let r2 = radius_m * radius_m;
        let [cn, ce, cd] = centre_ned_m;
        (0..self.len).filter_map(move |i| {
            let (dn, de, dd) = (self.north[i] - cn, self.east[i] - ce, self.down[i] - cd);
            let d2 = dn * dn + de * de + dd * dd;
            (d2 <= r2 && self.hits[i] >= self.config.min_hits && self.seen_ns[i] >= oldest)
                .then(|| ([dn, de, dd], d2.sqrt()))
        })
    }

    /// Every confirmed point within the hold time (for logs and tests).
    pub fn points(&self) -> impl Iterator<Item = MapPoint> + '_ {
        self.near([0.0; 3], f32::INFINITY)
            .map(|(p, _)| MapPoint { pos_ned_m: p })
    }
}

/// A pose the map can place returns from.
fn pose_ok(state: &EstState) -> bool {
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
    fn points_are_held_for_the_hold_time_then_dropped() {
        let mut m = LocalMap::new(MapConfig::default());
        let st = state([0.0, 0.0, -1.0], 0.0);
        m.observe_scan(&scan(1, &[(0, 1.0)]), &st);
        m.observe_scan(&scan(2, &[(0, 1.0)]), &st);
        // Out of view (nothing returned) for 1.9 s: still held.
        m.observe_scan(&scan(1_900_000_000, &[]), &st);
        assert_eq!(m.near([0.0; 3], 5.0).count(), 1);
        m.observe_scan(&scan(2_100_000_000, &[]), &st);
        assert_eq!(m.near([0.0; 3], 5.0).count(), 0, "older than 2 s");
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
        let mut m = LocalMap::new(cfg);
        m.observe_depth(DepthView::Down, &img, &st);
        let [n, e, d] = m.points().next().expect("point").pos_ned_m;
        // Looking down: 1.5 m behind, 0.5 m left, 2 m below the camera.
        assert!((n + 1.5).abs() < 1e-5 && (e + 0.5).abs() < 1e-5 && (d - 0.8).abs() < 1e-5);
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
