//! ROS 2 messages to our samples, or the reason not: units, frames (through
//! [`crate::frames`]), encodings, sizes. Pure functions of a message, its mounting and its
//! mapped stamp; the caller maps the stamp ([`crate::clock`]) and publishes.

use crate::frames::{attitude_ned_from_frd, position_ned, MapFrame, Mount};
use crate::msg::{CameraInfo, Image, Imu, LaserScan, Pose};
use perception::samples::{
    DepthImage, ImuSample, LidarScan, SampleHeader, SlamPose, Validate, DEPTH_MAX_PIXELS,
    SCAN_MAX_SECTORS,
};

/// The largest image the bridge takes at all, pixels (a 4K depth image is 8.3 M): beyond it a
/// message is refused before any pixel is read. Smaller ones larger than our layout are
/// reduced to fit.
pub const IMAGE_MAX_PIXELS: u64 = 4096 * 4096;
/// The largest number of beams a scan may have (a 0.1 degree scanner has 3600).
pub const SCAN_MAX_BEAMS: usize = 16_384;
/// Largest width and height of our depth image (its layout holds 96 x 72).
const DEPTH_MAX_W: u32 = 96;
const DEPTH_MAX_H: u32 = 72;

/// Why a message was not turned into a sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Refusal {
    /// An image encoding the bridge does not read.
    #[error("image encoding {0:?}: expected 16UC1 (mm) or 32FC1 (m)")]
    Encoding(String),
    /// Sizes that disagree (data against width x height x bytes, step against width).
    #[error("image size: {0}")]
    Size(String),
    /// Far larger than anything the bridge takes.
    #[error("image of {0} pixels: more than {IMAGE_MAX_PIXELS}")]
    TooLarge(u64),
    /// No camera info yet for the camera, or one of another size.
    #[error("no camera info for this image ({0})")]
    NoCameraInfo(&'static str),
    /// A scan's geometry that makes no sense.
    #[error("scan: {0}")]
    Scan(&'static str),
    /// A value is NaN or infinite where none may be.
    #[error("non-finite {0}")]
    NonFinite(&'static str),
    /// The stamp could not be mapped onto our clock, or runs backwards.
    #[error("stamp: {0}")]
    Stamp(#[from] crate::clock::StampError),
    /// The sample failed our own validation.
    #[error("invalid sample: {0}")]
    Invalid(#[from] perception::samples::SampleError),
}

fn header(stamp_ns: u64) -> SampleHeader {
    SampleHeader { stamp_ns, seq: 0 }
}

fn finite3(v: &crate::msg::Vector3) -> bool {
    v.x.is_finite() && v.y.is_finite() && v.z.is_finite()
}

/// An IMU message as our sample: specific force and rate in body FRD.
///
/// # Errors
/// [`Refusal`] for non-finite values or a sample that fails validation.
pub fn imu(m: &Imu, mount: &Mount, stamp_ns: u64) -> Result<ImuSample, Refusal> {
    if !finite3(&m.linear_acceleration) || !finite3(&m.angular_velocity) {
        return Err(Refusal::NonFinite("imu"));
    }
    let a = &m.linear_acceleration;
    let w = &m.angular_velocity;
    let s = ImuSample {
        header: header(stamp_ns),
        accel_body_m_s2: mount.to_body_frd([a.x, a.y, a.z]),
        gyro_body_rad_s: mount.to_body_frd([w.x, w.y, w.z]),
    };
    s.validate()?;
    Ok(s)
}

/// What a scan's conversion met on the way (REP 117's special ranges).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ScanNotes {
    /// +inf or beyond range_max: no return (read as range_max, as our scan says).
    pub no_return: u32,
    /// -inf or under range_min: too close (read as range_min: the nearest it can be).
    pub too_close: u32,
    /// NaN: erroneous (read as no return, and counted).
    pub erroneous: u32,
}

/// A planar scan as ours: bearings clockwise in the body, at most [`SCAN_MAX_SECTORS`]
/// sectors (a denser scan is reduced to its nearest return per group of beams).
///
/// # Errors
/// [`Refusal::Scan`] for a geometry that makes no sense, [`Refusal::Invalid`] after.
pub fn scan(
    m: &LaserScan,
    mount: &Mount,
    stamp_ns: u64,
) -> Result<(LidarScan, ScanNotes), Refusal> {
    let n = m.ranges.len();
    if n == 0 {
        return Err(Refusal::Scan("no beams"));
    }
    if n > SCAN_MAX_BEAMS {
        return Err(Refusal::Scan("more beams than any scanner has"));
    }
    if ![m.angle_min, m.angle_increment, m.range_min, m.range_max]
        .iter()
        .all(|v| v.is_finite())
    {
        return Err(Refusal::NonFinite("scan geometry"));
    }
    if m.angle_increment == 0.0 || !(m.range_min >= 0.0 && m.range_max > m.range_min) {
        return Err(Refusal::Scan("angle increment or range limits"));
    }
    // Our sectors go clockwise; which way the beams go in the body depends on the mounting.
    let b0 = mount.bearing_rad(f64::from(m.angle_min));
    let b1 = mount.bearing_rad(f64::from(m.angle_min + m.angle_increment));
    let step = wrap(b1 - b0);
    let group = n.div_ceil(SCAN_MAX_SECTORS);
    let sectors = n.div_ceil(group);
    let mut out = LidarScan {
        header: header(stamp_ns),
        range_min_m: m.range_min,
        range_max_m: m.range_max,
        count: sectors as u32,
        ..LidarScan::default()
    };
    let mut notes = ScanNotes::default();
    let read = |r: f32, notes: &mut ScanNotes| -> f32 {
        if r.is_nan() {
            notes.erroneous += 1;
            m.range_max
        } else if r >= m.range_max {
            notes.no_return += 1;
            m.range_max
        } else if r <= m.range_min {
            notes.too_close += 1;
            m.range_min
        } else {
            r
        }
    };
    let ranges: Vec<f32> = m.ranges.iter().map(|&r| read(r, &mut notes)).collect();
    // Stepping clockwise: sector i from beam i. Counter-clockwise: reversed, so that sector 0
    // is the last beam and the increment stays positive, as our layout wants.
    let (first, inc) = if step > 0.0 {
        (b0, step)
    } else {
        (b0 + step * (n - 1) as f64, -step)
    };
    for (i, sector) in out.ranges_m[..sectors].iter_mut().enumerate() {
        let beams = i * group..((i + 1) * group).min(n);
        let nearest = beams
            .map(|b| {
                if step > 0.0 {
                    ranges[b]
                } else {
                    ranges[n - 1 - b]
                }
            })
            .fold(f32::INFINITY, f32::min);
        *sector = nearest;
    }
    out.angle_min_rad = wrap(first) as f32;
    out.angle_increment_rad = (inc * group as f64) as f32;
    out.validate()?;
    Ok((out, notes))
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let a = a.rem_euclid(t);
    if a > std::f64::consts::PI {
        a - t
    } else {
        a
    }
}

/// Intrinsics from a camera info (fx, fy, cx, cy) for an image of its size.
pub fn intrinsics(info: &CameraInfo) -> Option<[f32; 4]> {
    let k = info.k;
    let v = [k[0], k[4], k[2], k[5]];
    (v.iter().all(|x| x.is_finite()) && k[0] > 0.0 && k[4] > 0.0).then(|| v.map(|x| x as f32))
}

/// A depth image (16UC1 millimetres or 32FC1 metres, either byte order) as ours, with the
/// camera's intrinsics; an image larger than our layout is reduced by a whole factor to fit,
/// each pixel the nearest valid depth of its block (what a safety layer must not lose).
///
/// # Errors
/// [`Refusal`] for an unknown encoding, sizes that disagree, an image far too large, or
/// intrinsics of another size.
pub fn depth(
    m: &Image,
    info: Option<&CameraInfo>,
    stamp_ns: u64,
    which: &'static str,
) -> Result<DepthImage, Refusal> {
    let bpp: u32 = match m.encoding.as_str() {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        other => return Err(Refusal::Encoding(other.to_string())),
    };
    let (w, h) = (m.width, m.height);
    let px = u64::from(w) * u64::from(h);
    if px > IMAGE_MAX_PIXELS {
        return Err(Refusal::TooLarge(px));
    }
    if w == 0 || h == 0 {
        return Err(Refusal::Size("zero width or height".into()));
    }
    let row = u64::from(w) * u64::from(bpp);
    if u64::from(m.step) < row {
        return Err(Refusal::Size(format!(
            "step {} < width {w} x {bpp}",
            m.step
        )));
    }
    if m.data.len() as u64 != u64::from(m.step) * u64::from(h) {
        return Err(Refusal::Size(format!(
            "{} bytes, step {} x height {h} = {}",
            m.data.len(),
            m.step,
            u64::from(m.step) * u64::from(h)
        )));
    }
    let info = info.ok_or(Refusal::NoCameraInfo(which))?;
    if (info.width, info.height) != (w, h) {
        return Err(Refusal::NoCameraInfo(which));
    }
    let [fx, fy, cx, cy] = intrinsics(info).ok_or(Refusal::NonFinite("camera intrinsics"))?;
    let f = w.div_ceil(DEPTH_MAX_W).max(h.div_ceil(DEPTH_MAX_H)).max(1);
    let (ow, oh) = (w / f, h / f);
    if ow == 0 || oh == 0 || (ow * oh) as usize > DEPTH_MAX_PIXELS {
        return Err(Refusal::Size(format!(
            "{w} x {h} does not reduce to our layout"
        )));
    }
    let big = m.is_bigendian != 0;
    let mm_at = |x: u32, y: u32| -> u16 {
        let at = (y * m.step + x * bpp) as usize;
        let b = &m.data[at..at + bpp as usize];
        if bpp == 2 {
            let v = [b[0], b[1]];
            if big {
                u16::from_be_bytes(v)
            } else {
                u16::from_le_bytes(v)
            }
        } else {
            let v = [b[0], b[1], b[2], b[3]];
            let metres = if big {
                f32::from_be_bytes(v)
            } else {
                f32::from_le_bytes(v)
            };
            // NaN, infinities, zero and negatives are no depth; beyond u16 millimetres too.
            if metres.is_finite() && metres > 0.0 && metres < 65.535 {
                (metres * 1000.0).round() as u16
            } else {
                0
            }
        }
    };
    let mut out = DepthImage {
        header: header(stamp_ns),
        width: ow,
        height: oh,
        fx: fx / f as f32,
        fy: fy / f as f32,
        cx: (cx + 0.5) / f as f32 - 0.5,
        cy: (cy + 0.5) / f as f32 - 0.5,
        ..DepthImage::default()
    };
    for oy in 0..oh {
        for ox in 0..ow {
            let mut nearest = 0u16;
            for y in oy * f..(oy + 1) * f {
                for x in ox * f..(ox + 1) * f {
                    let d = mm_at(x, y);
                    if d != 0 && (nearest == 0 || d < nearest) {
                        nearest = d;
                    }
                }
            }
            out.depth_mm[(oy * ow + ox) as usize] = nearest;
        }
    }
    out.validate()?;
    Ok(out)
}

/// How sure a pose with this position variance (m^2, the largest of x, y, z) is: 1 when the
/// source gives none (zero), falling to 0 at a standard deviation of 1 m (lost); `None` for
/// a variance that is not one (NaN, negative).
pub fn quality_of(variance_m2: f64) -> Option<f32> {
    if !variance_m2.is_finite() || variance_m2 < 0.0 {
        return None;
    }
    Some((1.0 - variance_m2.sqrt()).clamp(0.0, 1.0) as f32)
}

/// A pose in the SLAM map's frame as our SLAM pose.
///
/// # Errors
/// [`Refusal::NonFinite`] for a NaN position or a quaternion that is not one, then
/// [`Refusal::Invalid`].
pub fn pose(p: &Pose, map: MapFrame, quality: f32, stamp_ns: u64) -> Result<SlamPose, Refusal> {
    let pos = [p.position.x, p.position.y, p.position.z];
    if !pos.iter().all(|v| v.is_finite()) {
        return Err(Refusal::NonFinite("pose position"));
    }
    let o = p.orientation;
    let q = attitude_ned_from_frd(map, [o.x, o.y, o.z, o.w])
        .ok_or(Refusal::NonFinite("pose orientation"))?;
    let s = SlamPose {
        header: header(stamp_ns),
        pos_ned_m: position_ned(map, pos),
        q_ned_from_body: q,
        quality,
    };
    s.validate()?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Header, Quaternion, Vector3};

    #[test]
    fn an_imu_at_rest_reads_minus_g_down() {
        let m = Imu {
            linear_acceleration: Vector3 {
                x: 0.1,
                y: 0.2,
                z: 9.81,
            },
            angular_velocity: Vector3 {
                x: 0.0,
                y: 0.0,
                z: 0.3,
            },
            ..Imu::default()
        };
        let s = imu(&m, &Mount::default(), 7).expect("imu");
        assert_eq!(s.header.stamp_ns, 7);
        assert!((s.accel_body_m_s2[2] + 9.81).abs() < 1e-5);
        assert!((s.accel_body_m_s2[1] + 0.2).abs() < 1e-5, "left is -right");
        assert!(
            (s.gyro_body_rad_s[2] + 0.3).abs() < 1e-5,
            "a left turn is negative yaw rate"
        );
        let bad = Imu {
            angular_velocity: Vector3 {
                x: f64::NAN,
                y: 0.0,
                z: 0.0,
            },
            ..m.clone()
        };
        assert!(matches!(
            imu(&bad, &Mount::default(), 7),
            Err(Refusal::NonFinite(_))
        ));
        let huge = Imu {
            linear_acceleration: Vector3 {
                x: 500.0,
                y: 0.0,
                z: 0.0,
            },
            ..m
        };
        assert!(matches!(
            imu(&huge, &Mount::default(), 7),
            Err(Refusal::Invalid(_))
        ));
    }

    fn scan_msg(n: usize) -> LaserScan {
        let inc = std::f32::consts::TAU / n as f32;
        LaserScan {
            angle_min: -std::f32::consts::PI,
            angle_max: std::f32::consts::PI - inc,
            angle_increment: inc,
            range_min: 0.15,
            range_max: 12.0,
            ranges: vec![5.0; n],
            ..LaserScan::default()
        }
    }

    /// Our range at bearing `b` (radians clockwise).
    fn at(s: &LidarScan, b: f32) -> f32 {
        let i = ((b - s.angle_min_rad) / s.angle_increment_rad)
            .rem_euclid(s.count as f32)
            .round() as usize
            % s.count as usize;
        s.ranges_m[i]
    }

    #[test]
    fn a_beam_on_the_left_is_a_sector_on_the_left_and_specials_read_as_rep_117_says() {
        let mut m = scan_msg(360);
        // ROS's +90 degrees is the left: an obstacle there at 1 m.
        m.ranges[270] = 1.0;
        m.ranges[0] = f32::INFINITY;
        m.ranges[1] = f32::NEG_INFINITY;
        m.ranges[2] = f32::NAN;
        let (s, notes) = scan(&m, &Mount::default(), 1).expect("scan");
        assert_eq!(s.count, 360);
        assert!(s.angle_increment_rad > 0.0);
        assert_eq!(
            at(&s, -std::f32::consts::FRAC_PI_2),
            1.0,
            "left is -90 degrees clockwise"
        );
        assert_eq!(at(&s, std::f32::consts::FRAC_PI_2), 5.0);
        assert_eq!(
            notes,
            ScanNotes {
                no_return: 1,
                too_close: 1,
                erroneous: 1
            }
        );
        // Mounted backwards, the same beam is on the body's right.
        let (s, _) = scan(&m, &Mount::from_rpy_deg([0.0, 0.0, 180.0]), 1).expect("scan");
        assert_eq!(at(&s, std::f32::consts::FRAC_PI_2), 1.0);
    }

    #[test]
    fn a_dense_scan_keeps_its_nearest_returns() {
        let mut m = scan_msg(1440);
        m.ranges[1000] = 0.7;
        let (s, _) = scan(&m, &Mount::default(), 1).expect("scan");
        assert_eq!(s.count, 360);
        assert_eq!(
            s.ranges_m[..360]
                .iter()
                .copied()
                .fold(f32::INFINITY, f32::min),
            0.7
        );
        assert!((s.angle_increment_rad - std::f32::consts::TAU / 360.0).abs() < 1e-5);
        for bad in [
            LaserScan {
                ranges: vec![],
                ..scan_msg(4)
            },
            LaserScan {
                angle_increment: 0.0,
                ..scan_msg(4)
            },
            LaserScan {
                range_max: f32::NAN,
                ..scan_msg(4)
            },
            LaserScan {
                ranges: vec![1.0; SCAN_MAX_BEAMS + 1],
                ..scan_msg(4)
            },
        ] {
            assert!(scan(&bad, &Mount::default(), 1).is_err());
        }
    }

    fn info(w: u32, h: u32) -> CameraInfo {
        CameraInfo {
            width: w,
            height: h,
            k: [
                w as f64,
                0.0,
                w as f64 / 2.0,
                0.0,
                w as f64,
                h as f64 / 2.0,
                0.0,
                0.0,
                1.0,
            ],
            ..CameraInfo::default()
        }
    }

    fn image16(w: u32, h: u32, mm: impl Fn(u32, u32) -> u16) -> Image {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&mm(x, y).to_le_bytes());
            }
        }
        Image {
            header: Header::default(),
            width: w,
            height: h,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: w * 2,
            data,
        }
    }

    #[test]
    fn depth_images_in_either_encoding_reduce_to_our_layout_keeping_the_nearest() {
        // A RealSense's 848 x 480: factor 9 -> 94 x 53.
        let m = image16(
            848,
            480,
            |x, y| if (x, y) == (400, 200) { 600 } else { 3000 },
        );
        let d = depth(&m, Some(&info(848, 480)), 5, "forward").expect("depth");
        assert_eq!((d.width, d.height), (94, 53));
        assert!((d.fx - 848.0 / 9.0).abs() < 1e-3);
        assert_eq!(
            d.depth_mm[(200 / 9 * 94 + 400 / 9) as usize],
            600,
            "the nearest of its block"
        );
        // 32FC1 metres, NaN no depth, big-endian.
        let mut data = Vec::new();
        for i in 0..(64 * 48) {
            let v: f32 = if i == 0 { f32::NAN } else { 1.25 };
            data.extend_from_slice(&v.to_be_bytes());
        }
        let m = Image {
            width: 64,
            height: 48,
            encoding: "32FC1".into(),
            is_bigendian: 1,
            step: 256,
            data,
            ..Image::default()
        };
        let d = depth(&m, Some(&info(64, 48)), 5, "forward").expect("depth");
        assert_eq!((d.width, d.height), (64, 48));
        assert_eq!(d.depth_mm[0], 0);
        assert_eq!(d.depth_mm[1], 1250);
    }

    #[test]
    fn bad_images_are_refused_with_the_reason() {
        let ok = image16(64, 48, |_, _| 1000);
        let i = info(64, 48);
        let other = info(32, 24);
        let cases: Vec<(Image, Option<&CameraInfo>)> = vec![
            (
                Image {
                    encoding: "rgb8".into(),
                    ..ok.clone()
                },
                Some(&i),
            ),
            (
                Image {
                    data: vec![0; 10],
                    ..ok.clone()
                },
                Some(&i),
            ),
            (
                Image {
                    step: 10,
                    ..ok.clone()
                },
                Some(&i),
            ),
            (
                Image {
                    width: 100_000,
                    height: 100_000,
                    ..ok.clone()
                },
                Some(&i),
            ),
            (ok.clone(), None),
            (ok.clone(), Some(&other)),
        ];
        let want = [
            "encoding",
            "size",
            "size",
            "pixels",
            "camera info",
            "camera info",
        ];
        for ((m, inf), w) in cases.iter().zip(want) {
            let e = depth(m, *inf, 1, "forward").expect_err(w);
            assert!(e.to_string().contains(w), "{e} should say {w}");
        }
    }

    #[test]
    fn poses_convert_and_nan_ones_are_refused() {
        let p = Pose {
            position: Vector3 {
                x: 1.0,
                y: 2.0,
                z: 1.5,
            },
            orientation: Quaternion::default(),
        };
        let s = pose(&p, MapFrame::Enu, 1.0, 3).expect("pose");
        assert_eq!(s.pos_ned_m, [2.0, 1.0, -1.5]);
        let nan = Pose {
            position: Vector3 {
                x: f64::NAN,
                ..p.position
            },
            ..p
        };
        assert!(pose(&nan, MapFrame::Enu, 1.0, 3).is_err());
        let zero_q = Pose {
            orientation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 0.0,
            },
            ..p
        };
        assert!(pose(&zero_q, MapFrame::Enu, 1.0, 3).is_err());
        assert_eq!(quality_of(0.0), Some(1.0));
        assert!(quality_of(0.01).is_some_and(|q| (q - 0.9).abs() < 1e-6));
        assert_eq!(quality_of(4.0), Some(0.0));
        assert_eq!(quality_of(f64::NAN), None);
        assert_eq!(quality_of(-1.0), None);
    }
}
