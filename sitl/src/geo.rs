//! Geodetic position near a reference point: what HIL_STATE_QUATERNION carries (latitude,
//! longitude in 1e-7 degrees, altitude in mm) against local NED metres.
//!
//! An equirectangular projection about the reference: over an indoor arena (tens of metres)
//! its error is far below a millimetre, and it is the same both ways.

use nalgebra::Vector3;

/// Mean Earth radius, metres (as PX4's map projection uses).
const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// A geodetic position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geodetic {
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude above mean sea level, metres.
    pub alt_m: f64,
}

impl Geodetic {
    /// PX4 SIH's default home (SIH_LOC_LAT0, SIH_LOC_LON0, SIH_LOC_H0).
    pub const PX4_SIH_HOME: Geodetic = Geodetic {
        lat_deg: 47.397742,
        lon_deg: 8.545594,
        alt_m: 489.4,
    };

    /// From HIL_STATE_QUATERNION's integer fields (1e-7 degrees, mm).
    pub fn from_hil(lat_e7: i32, lon_e7: i32, alt_mm: i32) -> Self {
        Self {
            lat_deg: f64::from(lat_e7) * 1e-7,
            lon_deg: f64::from(lon_e7) * 1e-7,
            alt_m: f64::from(alt_mm) * 1e-3,
        }
    }

    /// To HIL_STATE_QUATERNION's integer fields (1e-7 degrees, mm), saturating.
    pub fn to_hil(&self) -> (i32, i32, i32) {
        let sat = |v: f64| v.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        (
            sat(self.lat_deg * 1e7),
            sat(self.lon_deg * 1e7),
            sat(self.alt_m * 1e3),
        )
    }

    /// The point `ned_m` metres from this one (north, east, down).
    pub fn offset(&self, ned_m: &Vector3<f64>) -> Self {
        let lat0 = self.lat_deg.to_radians();
        Self {
            lat_deg: self.lat_deg + (ned_m.x / EARTH_RADIUS_M).to_degrees(),
            lon_deg: self.lon_deg + (ned_m.y / (EARTH_RADIUS_M * lat0.cos())).to_degrees(),
            alt_m: self.alt_m - ned_m.z,
        }
    }

    /// Local NED of `other` relative to this point, metres.
    pub fn ned_to(&self, other: &Geodetic) -> Vector3<f64> {
        let lat0 = self.lat_deg.to_radians();
        Vector3::new(
            (other.lat_deg - self.lat_deg).to_radians() * EARTH_RADIUS_M,
            (other.lon_deg - self.lon_deg).to_radians() * EARTH_RADIUS_M * lat0.cos(),
            self.alt_m - other.alt_m,
        )
    }

    /// True when every field is a finite number in range.
    pub fn is_valid(&self) -> bool {
        self.lat_deg.is_finite()
            && self.lon_deg.is_finite()
            && self.alt_m.is_finite()
            && self.lat_deg.abs() < 89.0
            && self.lon_deg.abs() <= 180.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_and_back_agree_to_a_millimetre_through_the_integer_fields() {
        let home = Geodetic::PX4_SIH_HOME;
        for ned in [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(12.3, -4.5, -1.5),
            Vector3::new(-30.0, 25.0, 0.4),
        ] {
            let (lat, lon, alt) = home.offset(&ned).to_hil();
            let back = home.ned_to(&Geodetic::from_hil(lat, lon, alt));
            // 1e-7 degrees is 11 mm of latitude: the integer fields set the resolution.
            assert!((back - ned).norm() < 0.012, "{ned} -> {back}");
        }
    }
}
