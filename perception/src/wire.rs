//! The samples as bytes, in the layout of `perception/LAYOUT.md` (C layout, little-endian):
//! what a sample is off shared memory, on a network relay (`relay`) or in a file.
//!
//! Written field by field, with no `unsafe`: the same bytes on every host, whatever its
//! endianness, and a short or long buffer is an error, not a read past its end.

use crate::samples::{
    DepthImage, ImuSample, LidarScan, SampleHeader, SlamPose, VehicleStatus, DEPTH_MAX_PIXELS,
    SCAN_MAX_SECTORS,
};

/// A byte buffer that is not one sample of the type asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{type_name}: {got} bytes, the layout has {want}")]
pub struct WireError {
    /// The layout's type name.
    pub type_name: &'static str,
    /// Bytes given.
    pub got: usize,
    /// Bytes the layout has.
    pub want: usize,
}

/// A sample with a fixed byte layout.
pub trait Wire: Sized {
    /// The layout's type name (`sar::ImuSample`, ...).
    const TYPE_NAME: &'static str;
    /// Bytes in the layout (the struct's size: padding included, written as zeros).
    const SIZE: usize;
    /// Writes the sample into `out`, or says why not.
    ///
    /// # Errors
    /// [`WireError`] when `out` is not [`Self::SIZE`] long.
    fn encode_into(&self, out: &mut [u8]) -> Result<(), WireError> {
        if out.len() != Self::SIZE {
            return Err(Self::wrong_size(out.len()));
        }
        self.write_le(out);
        Ok(())
    }
    /// The sample as a fresh buffer.
    fn to_bytes(&self) -> Vec<u8> {
        let mut out = vec![0u8; Self::SIZE];
        self.write_le(&mut out);
        out
    }
    /// One sample from `bytes`, or why not.
    ///
    /// # Errors
    /// [`WireError`] when `bytes` is not [`Self::SIZE`] long.
    fn from_bytes(bytes: &[u8]) -> Result<Self, WireError> {
        if bytes.len() != Self::SIZE {
            return Err(Self::wrong_size(bytes.len()));
        }
        Ok(Self::read_le(bytes))
    }
    /// The error for a buffer of `got` bytes.
    fn wrong_size(got: usize) -> WireError {
        WireError {
            type_name: Self::TYPE_NAME,
            got,
            want: Self::SIZE,
        }
    }
    /// Writes the fields into `out`, [`Self::SIZE`] bytes (checked by the callers above).
    #[doc(hidden)]
    fn write_le(&self, out: &mut [u8]);
    /// Reads the fields from `bytes`, [`Self::SIZE`] bytes (checked by the callers above).
    #[doc(hidden)]
    fn read_le(bytes: &[u8]) -> Self;
}

/// Writes little-endian fields one after another.
struct Put<'a> {
    out: &'a mut [u8],
    at: usize,
}

impl Put<'_> {
    fn bytes<const N: usize>(&mut self, b: [u8; N]) {
        self.out[self.at..self.at + N].copy_from_slice(&b);
        self.at += N;
    }
    fn u64(&mut self, v: u64) {
        self.bytes(v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.bytes(v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.bytes(v.to_le_bytes());
    }
    fn f32s(&mut self, v: &[f32]) {
        for &x in v {
            self.f32(x);
        }
    }
    fn header(&mut self, h: &SampleHeader) {
        self.u64(h.stamp_ns);
        self.u64(h.seq);
    }
}

/// Reads little-endian fields one after another.
struct Get<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Get<'_> {
    fn bytes<const N: usize>(&mut self) -> [u8; N] {
        let mut b = [0; N];
        b.copy_from_slice(&self.bytes[self.at..self.at + N]);
        self.at += N;
        b
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.bytes())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.bytes())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.bytes())
    }
    fn f32s(&mut self, out: &mut [f32]) {
        for x in out {
            *x = self.f32();
        }
    }
    fn header(&mut self) -> SampleHeader {
        SampleHeader {
            stamp_ns: self.u64(),
            seq: self.u64(),
        }
    }
}

impl Wire for ImuSample {
    const TYPE_NAME: &'static str = "sar::ImuSample";
    const SIZE: usize = 40;
    fn write_le(&self, out: &mut [u8]) {
        let mut p = Put { out, at: 0 };
        p.header(&self.header);
        p.f32s(&self.accel_body_m_s2);
        p.f32s(&self.gyro_body_rad_s);
    }
    fn read_le(bytes: &[u8]) -> Self {
        let mut g = Get { bytes, at: 0 };
        let mut s = Self {
            header: g.header(),
            ..Self::default()
        };
        g.f32s(&mut s.accel_body_m_s2);
        g.f32s(&mut s.gyro_body_rad_s);
        s
    }
}

impl Wire for LidarScan {
    const TYPE_NAME: &'static str = "sar::LidarScan";
    const SIZE: usize = 40 + 4 * SCAN_MAX_SECTORS;
    fn write_le(&self, out: &mut [u8]) {
        let mut p = Put { out, at: 0 };
        p.header(&self.header);
        p.f32(self.angle_min_rad);
        p.f32(self.angle_increment_rad);
        p.f32(self.range_min_m);
        p.f32(self.range_max_m);
        p.u32(self.count);
        p.u32(self.reserved);
        p.f32s(&self.ranges_m);
    }
    fn read_le(bytes: &[u8]) -> Self {
        let mut g = Get { bytes, at: 0 };
        let mut s = Self {
            header: g.header(),
            angle_min_rad: g.f32(),
            angle_increment_rad: g.f32(),
            range_min_m: g.f32(),
            range_max_m: g.f32(),
            count: g.u32(),
            reserved: g.u32(),
            ..Self::default()
        };
        g.f32s(&mut s.ranges_m);
        s
    }
}

impl Wire for DepthImage {
    const TYPE_NAME: &'static str = "sar::DepthImage";
    const SIZE: usize = 40 + 2 * DEPTH_MAX_PIXELS;
    fn write_le(&self, out: &mut [u8]) {
        let mut p = Put { out, at: 0 };
        p.header(&self.header);
        p.u32(self.width);
        p.u32(self.height);
        p.f32(self.fx);
        p.f32(self.fy);
        p.f32(self.cx);
        p.f32(self.cy);
        for (o, d) in p.out[p.at..].chunks_exact_mut(2).zip(&self.depth_mm) {
            o.copy_from_slice(&d.to_le_bytes());
        }
    }
    fn read_le(bytes: &[u8]) -> Self {
        let mut g = Get { bytes, at: 0 };
        let mut s = Self {
            header: g.header(),
            width: g.u32(),
            height: g.u32(),
            fx: g.f32(),
            fy: g.f32(),
            cx: g.f32(),
            cy: g.f32(),
            ..Self::default()
        };
        for (d, b) in s.depth_mm.iter_mut().zip(bytes[g.at..].chunks_exact(2)) {
            *d = u16::from_le_bytes([b[0], b[1]]);
        }
        s
    }
}

impl Wire for SlamPose {
    const TYPE_NAME: &'static str = "sar::SlamPose";
    const SIZE: usize = 48;
    fn write_le(&self, out: &mut [u8]) {
        let mut p = Put { out, at: 0 };
        p.header(&self.header);
        p.f32s(&self.pos_ned_m);
        p.f32s(&self.q_ned_from_body);
        p.f32(self.quality);
    }
    fn read_le(bytes: &[u8]) -> Self {
        let mut g = Get { bytes, at: 0 };
        let mut s = Self {
            header: g.header(),
            ..Self::default()
        };
        g.f32s(&mut s.pos_ned_m);
        g.f32s(&mut s.q_ned_from_body);
        s.quality = g.f32();
        s
    }
}

impl Wire for VehicleStatus {
    const TYPE_NAME: &'static str = "sar::VehicleStatus";
    const SIZE: usize = 80;
    fn write_le(&self, out: &mut [u8]) {
        let mut p = Put { out, at: 0 };
        p.header(&self.header);
        p.f32s(&self.pos_ned_m);
        p.f32s(&self.vel_ned_m_s);
        p.f32(self.yaw_rad);
        p.f32s(&self.target_ned_m);
        p.f32s(&self.setpoint_body_frd_m_s);
        p.u32(self.leg_id);
        p.bytes(self.goals_reached.to_le_bytes());
        p.bytes(self.goal_count.to_le_bytes());
        p.bytes([self.phase, self.flags]);
        p.bytes(self.reserved);
    }
    fn read_le(bytes: &[u8]) -> Self {
        let mut g = Get { bytes, at: 0 };
        let mut s = Self {
            header: g.header(),
            ..Self::default()
        };
        g.f32s(&mut s.pos_ned_m);
        g.f32s(&mut s.vel_ned_m_s);
        s.yaw_rad = g.f32();
        g.f32s(&mut s.target_ned_m);
        g.f32s(&mut s.setpoint_body_frd_m_s);
        s.leg_id = g.u32();
        s.goals_reached = u16::from_le_bytes(g.bytes());
        s.goal_count = u16::from_le_bytes(g.bytes());
        [s.phase, s.flags] = g.bytes();
        s.reserved = g.bytes();
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_layout_is_the_struct_size() {
        assert_eq!(ImuSample::SIZE, std::mem::size_of::<ImuSample>());
        assert_eq!(LidarScan::SIZE, std::mem::size_of::<LidarScan>());
        assert_eq!(DepthImage::SIZE, std::mem::size_of::<DepthImage>());
        assert_eq!(SlamPose::SIZE, std::mem::size_of::<SlamPose>());
        assert_eq!(VehicleStatus::SIZE, std::mem::size_of::<VehicleStatus>());
    }

    #[test]
    fn samples_read_back_as_written_and_fields_sit_at_the_documented_offsets() {
        let imu = ImuSample {
            header: SampleHeader {
                stamp_ns: 0x0102_0304_0506_0708,
                seq: 9,
            },
            accel_body_m_s2: [1.0, -2.0, -9.81],
            gyro_body_rad_s: [0.1, 0.2, 0.3],
        };
        let b = imu.to_bytes();
        assert_eq!(&b[0..8], &0x0102_0304_0506_0708u64.to_le_bytes());
        assert_eq!(&b[8..16], &9u64.to_le_bytes());
        assert_eq!(&b[24..28], &(-9.81f32).to_le_bytes());
        assert_eq!(&b[28..32], &0.1f32.to_le_bytes());
        assert_eq!(ImuSample::from_bytes(&b), Ok(imu));

        let mut scan = LidarScan {
            count: 72,
            range_max_m: 12.0,
            ..LidarScan::default()
        };
        scan.ranges_m[71] = 3.5;
        let b = scan.to_bytes();
        assert_eq!(&b[32..36], &72u32.to_le_bytes());
        assert_eq!(&b[40 + 71 * 4..40 + 72 * 4], &3.5f32.to_le_bytes());
        assert_eq!(LidarScan::from_bytes(&b), Ok(scan));

        let mut depth = DepthImage {
            width: 96,
            height: 72,
            fx: 80.0,
            ..DepthImage::default()
        };
        depth.depth_mm[100] = 1234;
        let b = depth.to_bytes();
        assert_eq!(&b[16..20], &96u32.to_le_bytes());
        assert_eq!(&b[40 + 200..40 + 202], &1234u16.to_le_bytes());
        assert_eq!(DepthImage::from_bytes(&b), Ok(depth));

        let pose = SlamPose {
            pos_ned_m: [1.0, 2.0, -1.5],
            q_ned_from_body: [1.0, 0.0, 0.0, 0.0],
            quality: 0.9,
            ..SlamPose::default()
        };
        let b = pose.to_bytes();
        assert_eq!(&b[28..32], &1.0f32.to_le_bytes());
        assert_eq!(&b[44..48], &0.9f32.to_le_bytes());
        assert_eq!(SlamPose::from_bytes(&b), Ok(pose));

        let status = VehicleStatus {
            pos_ned_m: [1.0, 2.0, -1.5],
            yaw_rad: 0.5,
            target_ned_m: [4.0, 5.0, -1.2],
            leg_id: 7,
            goals_reached: 2,
            goal_count: 3,
            phase: 1,
            flags: crate::samples::STATUS_HAS_TARGET,
            ..VehicleStatus::default()
        };
        let b = status.to_bytes();
        assert_eq!(&b[40..44], &0.5f32.to_le_bytes());
        assert_eq!(&b[44..48], &4.0f32.to_le_bytes());
        assert_eq!(&b[68..72], &7u32.to_le_bytes());
        assert_eq!(&b[72..76], &[2, 0, 3, 0]);
        assert_eq!(&b[76..80], &[1, 2, 0, 0]);
        assert_eq!(VehicleStatus::from_bytes(&b), Ok(status));
    }

    #[test]
    fn a_buffer_of_another_size_is_refused_with_both_sizes() {
        let e = ImuSample::from_bytes(&[0; 39]).expect_err("39 bytes");
        assert_eq!((e.got, e.want), (39, 40));
        assert!(e.to_string().contains("sar::ImuSample"), "{e}");
        assert!(DepthImage::from_bytes(&[]).is_err());
        assert!(SlamPose::from_bytes(&[0; 49]).is_err());
    }
}
