//! Poses and the pinhole camera.
//!
//! The robot moves in the plane, so poses are SE(2) in the site's map frame: `x`, `y` in metres and `yaw`
//! in radians, counter-clockwise, yaw 0 looking along +x; the map's z axis points up. The camera sits at a
//! fixed height above the floor with a small downward pitch. Its 3D frame follows the OpenCV convention:
//! x right, y down, z forward (the optical axis). A pixel `(u, v)` has its centre at `(i + 0.5, j + 0.5)`
//! for column `i`, row `j`; depth is the z coordinate in the camera frame (not the ray length).

use super::math::Vec3;
use serde::{Deserialize, Serialize};

/// A planar pose in the map frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose2 {
    /// Position along the map x axis, metres.
    pub x: f64,
    /// Position along the map y axis, metres.
    pub y: f64,
    /// Heading, radians, counter-clockwise from +x.
    pub yaw: f64,
}

impl From<Pose2> for crate::vision::calibrated::PlanarPose {
    fn from(p: Pose2) -> Self {
        Self { x: p.x, y: p.y, yaw: p.yaw }
    }
}

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point u, pixels (continuous coordinates, pixel centres at `i + 0.5`).
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the image centre, about 64° horizontal field of view
    /// (`fx = 0.8 * width`), like a typical robot RGB-D camera.
    pub fn for_size(width: u32, height: u32) -> Self {
        let f = 0.8 * width as f64;
        Self { width, height, fx: f, fy: f, cx: width as f64 / 2.0, cy: height as f64 / 2.0 }
    }
}

/// Intrinsics plus the mounting of the camera on the robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Height of the optical centre above the floor, metres.
    pub height_m: f64,
    /// Downward pitch of the optical axis, radians (positive looks down).
    pub pitch_rad: f64,
}

/// The camera's 3D frame in map coordinates for one pose.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrame {
    /// Optical centre in the map frame.
    pub origin: Vec3,
    /// Camera x axis (image right) in the map frame.
    pub right: Vec3,
    /// Camera y axis (image down) in the map frame.
    pub down: Vec3,
    /// Camera z axis (optical axis) in the map frame.
    pub forward: Vec3,
    intr: Intrinsics,
}

impl Camera {
    /// This camera as a site is told it: the principal point in the OpenCV / ROS convention, pixel centres
    /// at integers (here at `i + 0.5`).
    pub fn site_camera(&self) -> crate::domain::Camera {
        let i = self.intrinsics;
        crate::domain::Camera {
            width: i.width,
            height: i.height,
            fx: i.fx,
            fy: i.fy,
            cx: i.cx - 0.5,
            cy: i.cy - 0.5,
            height_m: self.height_m,
            pitch_rad: self.pitch_rad,
        }
    }

    /// The 3D camera frame for a robot pose.
    pub fn frame(&self, pose: Pose2) -> CameraFrame {
        let (sy, cy) = pose.yaw.sin_cos();
        let (sp, cp) = self.pitch_rad.sin_cos();
        let forward = Vec3::new((cy * cp) as f32, (sy * cp) as f32, -sp as f32);
        let right = Vec3::new(sy as f32, -cy as f32, 0.0);
        let down = forward.cross(right);
        CameraFrame {
            origin: Vec3::new(pose.x as f32, pose.y as f32, self.height_m as f32),
            right,
            down,
            forward,
            intr: self.intrinsics,
        }
    }
}

impl CameraFrame {
    /// Ray direction through continuous pixel coordinates `(u, v)`, scaled so that the ray parameter equals
    /// camera depth (z): a hit at `origin + dir * t` has depth `t`.
    #[inline]
    pub fn ray_dir(&self, u: f32, v: f32) -> Vec3 {
        let a = (u - self.intr.cx as f32) / self.intr.fx as f32;
        let b = (v - self.intr.cy as f32) / self.intr.fy as f32;
        self.forward + self.right * a + self.down * b
    }

    /// Map point to camera coordinates (x right, y down, z forward).
    #[inline]
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        let d = p - self.origin;
        Vec3::new(d.dot(self.right), d.dot(self.down), d.dot(self.forward))
    }

    /// Projects a map point to continuous pixel coordinates and depth; `None` behind the camera.
    #[inline]
    pub fn project(&self, p: Vec3) -> Option<(f32, f32, f32)> {
        let c = self.to_camera(p);
        if c.z <= 1e-6 {
            return None;
        }
        let u = self.intr.fx as f32 * c.x / c.z + self.intr.cx as f32;
        let v = self.intr.fy as f32 * c.y / c.z + self.intr.cy as f32;
        Some((u, v, c.z))
    }

    /// Map point seen at continuous pixel `(u, v)` with camera depth `z`.
    #[inline]
    pub fn backproject(&self, u: f32, v: f32, z: f32) -> Vec3 {
        self.origin + self.ray_dir(u, v) * z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_inverts_backproject_and_axes_follow_convention() {
        let cam = Camera { intrinsics: Intrinsics::for_size(64, 48), height_m: 1.0, pitch_rad: 0.1 };
        let f = cam.frame(Pose2 { x: 1.0, y: 2.0, yaw: std::f64::consts::FRAC_PI_2 });
        // Yaw 90° looks along +y; image right is then +x; image down has a negative z component.
        assert!(f.forward.y > 0.99 * 0.1f32.cos());
        assert!((f.right.x - 1.0).abs() < 1e-6);
        assert!(f.down.z < -0.99);
        let p = f.backproject(10.3, 40.7, 3.5);
        let (u, v, z) = f.project(p).unwrap();
        assert!((u - 10.3).abs() < 1e-3 && (v - 40.7).abs() < 1e-3 && (z - 3.5).abs() < 1e-4);
    }
}
