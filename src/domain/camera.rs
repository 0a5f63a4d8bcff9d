//! A site's robot camera: what lets stage 1 use the two-view geometry instead of one homography.
//!
//! Optional per site, given at creation. The intrinsics follow the OpenCV / ROS `camera_info` convention
//! (pixel centres at integer coordinates, so a centred principal point of a 640 px row is 319.5) and are
//! for frames of `width × height`; frames of another size are taken to be the same view resized, and the
//! intrinsics are scaled with them. The mounting is the optical centre's height above the floor and the
//! optical axis's downward pitch; the pose a robot sends is the camera's position on the floor and its
//! heading (no roll, no sideways offset).

use super::Invalid;

/// Largest `width` or `height` a camera may state, pixels.
pub const MAX_CAMERA_SIDE_PX: u32 = 16_384;
/// Smallest focal length, in multiples of the frame's side: below it the view is wider than about 160°,
/// which no pinhole model describes.
pub const MIN_FOCAL_PER_SIDE: f64 = 0.1;
/// Largest focal length, in multiples of the frame's side: beyond it the view is a few degrees wide.
pub const MAX_FOCAL_PER_SIDE: f64 = 100.0;
/// Lowest mounting height, metres: a camera on the floor sees no floor to set the baseline's length by.
pub const MIN_CAMERA_HEIGHT_M: f64 = 0.05;
/// Largest mounting height, metres.
pub const MAX_CAMERA_HEIGHT_M: f64 = 10.0;
/// Largest |pitch|, radians: at ±π/2 the optical axis is vertical and the heading is lost.
pub const MAX_CAMERA_PITCH_RAD: f64 = 1.5;

/// Largest relative difference of aspect ratio between a frame and the camera it is said to come from.
pub const ASPECT_TOLERANCE: f64 = 0.01;

/// Pinhole intrinsics and mounting of the camera every robot of a site carries.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Width of the frames the intrinsics are for, pixels.
    pub width: u32,
    /// Height of those frames, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel centres at integers).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Height of the optical centre above the floor, metres.
    pub height_m: f64,
    /// Downward pitch of the optical axis, radians (positive looks down).
    pub pitch_rad: f64,
}

impl Camera {
    /// Checks a camera from the outside world; the error names the field (`camera.fx`, ...).
    pub fn validate(self) -> Result<Self, Invalid> {
        let field = |name: &str| format!("camera.{name}");
        for (name, side) in [("width", self.width), ("height", self.height)] {
            if !(1..=MAX_CAMERA_SIDE_PX).contains(&side) {
                return Err(Invalid::new(
                    field(name),
                    format!("must be in 1..={MAX_CAMERA_SIDE_PX} pixels, got {side}"),
                ));
            }
        }
        let check = |name: &str, value: f64, low: f64, high: f64, unit: &str| {
            if !value.is_finite() || value < low || value > high {
                return Err(Invalid::new(field(name), format!("must be in [{low}, {high}] {unit}, got {value}")));
            }
            Ok(())
        };
        let (w, h) = (f64::from(self.width), f64::from(self.height));
        check("fx", self.fx, MIN_FOCAL_PER_SIDE * w, MAX_FOCAL_PER_SIDE * w, "pixels")?;
        check("fy", self.fy, MIN_FOCAL_PER_SIDE * h, MAX_FOCAL_PER_SIDE * h, "pixels")?;
        check("cx", self.cx, -0.5, w - 0.5, "pixels")?;
        check("cy", self.cy, -0.5, h - 0.5, "pixels")?;
        check("height_m", self.height_m, MIN_CAMERA_HEIGHT_M, MAX_CAMERA_HEIGHT_M, "metres")?;
        check("pitch_rad", self.pitch_rad, -MAX_CAMERA_PITCH_RAD, MAX_CAMERA_PITCH_RAD, "radians")?;
        Ok(self)
    }

    /// Whether a frame of `width × height` can be this camera's view resized: its aspect ratio is within
    /// [`ASPECT_TOLERANCE`] of the camera's (a crop, or another camera, is not).
    fn frames(&self, width: u32, height: u32) -> bool {
        let ratio = |w: u32, h: u32| f64::from(w) / f64::from(h.max(1));
        (ratio(width, height) / ratio(self.width, self.height) - 1.0).abs() <= ASPECT_TOLERANCE
    }

    /// [`Camera::frames`] as a refusal naming `field`, `what` being the frame in words.
    pub fn check_view(&self, field: &str, what: &str, width: u32, height: u32) -> Result<(), Invalid> {
        if self.frames(width, height) {
            return Ok(());
        }
        let why = format!(
            "{what} is {width}x{height}, not the site camera's {}x{} view resized (the aspect ratios differ); \
             send options.camera false",
            self.width, self.height
        );
        Err(Invalid::new(field, why))
    }

    /// The camera for frames of `width × height`, in the vision module's terms.
    pub fn for_frames(&self, width: usize, height: usize) -> crate::vision::calibrated::Camera {
        crate::vision::calibrated::Camera {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            height_m: self.height_m,
            pitch_rad: self.pitch_rad,
        }
        .resized(width as f64 / f64::from(self.width), height as f64 / f64::from(self.height))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera { width: 640, height: 480, fx: 512.0, fy: 512.0, cx: 319.5, cy: 239.5, height_m: 0.9, pitch_rad: 0.25 }
    }

    #[test]
    fn a_plausible_camera_is_accepted() {
        assert_eq!(camera().validate(), Ok(camera()));
        let edge = Camera { cx: -0.5, cy: 479.5, pitch_rad: -MAX_CAMERA_PITCH_RAD, ..camera() };
        assert_eq!(edge.validate(), Ok(edge));
    }

    /// Each field out of its range is refused by name, with the range and the value.
    #[test]
    fn each_field_out_of_range_is_named() {
        let cases = [
            (Camera { width: 0, ..camera() }, "camera.width", "1..=16384"),
            (Camera { height: MAX_CAMERA_SIDE_PX + 1, ..camera() }, "camera.height", "got 16385"),
            (Camera { fx: 0.0, ..camera() }, "camera.fx", "[64, 64000]"),
            (Camera { fx: 63.9, ..camera() }, "camera.fx", "got 63.9"),
            (Camera { fy: f64::NAN, ..camera() }, "camera.fy", "got NaN"),
            (Camera { cx: 640.0, ..camera() }, "camera.cx", "[-0.5, 639.5]"),
            (Camera { cy: -1.0, ..camera() }, "camera.cy", "got -1"),
            (Camera { height_m: 0.0, ..camera() }, "camera.height_m", "[0.05, 10]"),
            (Camera { height_m: f64::INFINITY, ..camera() }, "camera.height_m", "got inf"),
            (Camera { pitch_rad: -1.6, ..camera() }, "camera.pitch_rad", "[-1.5, 1.5] radians, got -1.6"),
        ];
        for (bad, field, said) in cases {
            let e = bad.validate().unwrap_err();
            assert_eq!(e.field, field);
            assert!(e.message.contains(said), "{field}: {}", e.message);
        }
    }

    /// A frame resized from the camera's is its view; one of another aspect ratio is not.
    #[test]
    fn a_frame_is_the_cameras_view_when_its_aspect_ratio_matches() {
        assert!(camera().frames(640, 480) && camera().frames(320, 240) && camera().frames(1282, 960));
        assert!(!camera().frames(1280, 720) && !camera().frames(480, 640));
    }

    /// A camera calibrated at 1280×960 serves 640×480 frames with half its focal lengths.
    #[test]
    fn the_intrinsics_follow_the_frame_size() {
        let full = Camera { width: 1280, height: 960, fx: 1024.0, fy: 1000.0, cx: 639.5, cy: 479.5, ..camera() };
        let half = full.for_frames(640, 480);
        assert_eq!((half.fx, half.fy, half.cx, half.cy), (512.0, 500.0, 319.5, 239.5));
    }
}
