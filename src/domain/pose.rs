//! SE(2) poses in a site's map frame and the angle arithmetic pairing needs.
//!
//! Yaw wraps around at ±π: every comparison of angles goes through
//! [`angle_difference`] so that 179° and −179° are 2° apart, not 358°.

use std::f64::consts::{PI, TAU};

use super::Invalid;

/// Largest accepted |x| or |y|, in metres: far beyond any building, small
/// enough that squared distances stay exact in f64.
pub const MAX_COORDINATE_M: f64 = 1.0e6;

/// A robot pose: position in metres, heading in radians (counter-clockwise,
/// yaw 0 looks along +x), yaw normalised to (−π, π].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct Pose {
    /// Metres along the map's x axis.
    pub x: f64,
    /// Metres along the map's y axis.
    pub y: f64,
    /// Heading in radians; input may be in [−2π, 2π].
    pub yaw: f64,
}

impl Pose {
    /// Validates a pose from the outside world: finite values, coordinates
    /// within ±[`MAX_COORDINATE_M`], yaw within [−2π, 2π] (normalised here).
    pub fn new(x: f64, y: f64, yaw: f64) -> Result<Self, Invalid> {
        for (field, value) in [("pose.x", x), ("pose.y", y)] {
            if !value.is_finite() {
                return Err(Invalid::new(field, format!("must be a finite number, got {value}")));
            }
            if value.abs() > MAX_COORDINATE_M {
                return Err(Invalid::new(field, format!("must be within ±{MAX_COORDINATE_M} m, got {value}")));
            }
        }
        if !yaw.is_finite() {
            return Err(Invalid::new("pose.yaw", format!("must be a finite number, got {yaw}")));
        }
        if yaw.abs() > TAU {
            return Err(Invalid::new("pose.yaw", format!("must be in radians within [-2π, 2π], got {yaw}")));
        }
        // `+ 0.0` turns −0 into 0: PostgreSQL keeps the sign of a zero and SQLite does not.
        Ok(Self { x: x + 0.0, y: y + 0.0, yaw: normalize_yaw(yaw) })
    }

    /// Euclidean distance between the positions, metres.
    pub fn distance(&self, other: &Pose) -> f64 {
        (self.x - other.x).hypot(self.y - other.y)
    }
}

impl From<Pose> for crate::vision::calibrated::PlanarPose {
    fn from(p: Pose) -> Self {
        Self { x: p.x, y: p.y, yaw: p.yaw }
    }
}

/// Maps any finite angle to (−π, π]. An angle already there is returned as it is (the wrap-around
/// arithmetic would change its last bits), and −0 becomes 0, so that both databases store the same value.
pub fn normalize_yaw(yaw: f64) -> f64 {
    let normalized = if yaw > -PI && yaw <= PI {
        yaw
    } else {
        let wrapped = yaw.rem_euclid(TAU);
        if wrapped > PI { wrapped - TAU } else { wrapped }
    };
    normalized + 0.0
}

/// Absolute difference of two angles across the wrap-around, in [0, π].
pub fn angle_difference(a: f64, b: f64) -> f64 {
    normalize_yaw(a - b).abs()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn difference_wraps_at_pi() {
        let a = 179f64.to_radians();
        let b = -179f64.to_radians();
        assert!((angle_difference(a, b).to_degrees() - 2.0).abs() < 1e-9);
        assert!((angle_difference(PI, -PI)).abs() < 1e-12);
    }

    #[test]
    fn refuses_non_finite_and_out_of_range_values() {
        assert_eq!(Pose::new(f64::NAN, 0.0, 0.0).unwrap_err().field, "pose.x");
        assert_eq!(Pose::new(0.0, f64::INFINITY, 0.0).unwrap_err().field, "pose.y");
        assert_eq!(Pose::new(0.0, 0.0, 7.0).unwrap_err().field, "pose.yaw");
        assert_eq!(Pose::new(2.0e6, 0.0, 0.0).unwrap_err().field, "pose.x");
    }

    #[test]
    fn normalises_yaw_into_half_open_range() {
        assert!((Pose::new(0.0, 0.0, 1.5 * PI).unwrap().yaw + 0.5 * PI).abs() < 1e-12);
        assert!((normalize_yaw(-PI) - PI).abs() < 1e-12);
    }

    #[test]
    fn a_negative_zero_is_stored_as_zero() {
        let p = Pose::new(-0.0, -0.0, -0.0).unwrap();
        assert!(p.x.is_sign_positive() && p.y.is_sign_positive() && p.yaw.is_sign_positive(), "{p:?}");
        assert!(Pose::new(0.0, 0.0, -TAU).unwrap().yaw.is_sign_positive());
    }

    proptest! {
        #[test]
        fn a_yaw_already_in_range_is_kept_to_the_bit(yaw in -PI..=PI) {
            prop_assume!(yaw > -PI && yaw != 0.0);
            prop_assert_eq!(Pose::new(0.0, 0.0, yaw).unwrap().yaw.to_bits(), yaw.to_bits());
        }

        #[test]
        fn normalised_yaw_is_in_range_and_equivalent(yaw in -100.0f64..100.0) {
            let n = normalize_yaw(yaw);
            prop_assert!(n > -PI - 1e-12 && n <= PI + 1e-12);
            prop_assert!((n.sin() - yaw.sin()).abs() < 1e-9 && (n.cos() - yaw.cos()).abs() < 1e-9);
        }

        #[test]
        fn difference_is_symmetric_and_bounded(a in -7.0f64..7.0, b in -7.0f64..7.0) {
            let d = angle_difference(a, b);
            prop_assert!((0.0..=PI + 1e-12).contains(&d));
            prop_assert!((d - angle_difference(b, a)).abs() < 1e-9);
        }
    }
}
