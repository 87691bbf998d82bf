//! What the simulated camera looks at and how it looks: shapes, their poses and colours, the
//! light, and the pinhole camera model (intrinsics, the optical frame's pose, projection).
//!
//! Owns: the plain scene data ([`Scene`], [`Item`], [`Shape`], [`Iso`]), the camera model
//! ([`Intrinsics`], [`CameraPose`], [`look_at`]) and the small rigid-motion arithmetic both of
//! them need. Must never: rasterize or touch pixels (that is `render`), allocate per call, read
//! a clock, or panic on a bad value (constructors taking configuration return [`CameraError`]).
//!
//! Frames and conventions: every pose is in the robot's base frame, metres and radians. The
//! camera frame `camera_{name}` follows the optical convention: +z forward along the view, +x
//! right in the image, +y down. Roll-pitch-yaw is the URDF/ROS fixed-axis convention,
//! R = Rz(yaw)·Ry(pitch)·Rx(roll). Pixel (i, j) has its centre at image coordinates (u, v) =
//! (i, j), as in ROS `sensor_msgs/CameraInfo` and OpenCV, so the image centre of a `width` ×
//! `height` picture is ((width − 1)/2, (height − 1)/2).

use thiserror::Error;

/// A 3×3 matrix, rows first.
pub type Mat3 = [[f64; 3]; 3];

/// Largest picture side [`Intrinsics::from_fov`] accepts (8K UHD width).
pub const MAX_SIDE_PX: u32 = 7680;

/// Why a camera model could not be built from the values given.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CameraError {
    /// Width or height is zero or above [`MAX_SIDE_PX`].
    #[error("picture size {width}x{height} is outside 1..={max} pixels a side", max = MAX_SIDE_PX)]
    Size {
        /// The width asked for.
        width: u32,
        /// The height asked for.
        height: u32,
    },
    /// The horizontal field of view is not a finite angle strictly between 0 and 180 degrees.
    #[error("horizontal field of view {0} deg is not strictly between 0 and 180")]
    FieldOfView(f64),
    /// A focal length or principal point is not finite, or a focal length is not positive.
    #[error(
        "intrinsics fx={fx} fy={fy} cx={cx} cy={cy} are not finite with positive focal lengths"
    )]
    Intrinsics {
        /// Focal length along x, pixels.
        fx: f64,
        /// Focal length along y, pixels.
        fy: f64,
        /// Principal point x, pixels.
        cx: f64,
        /// Principal point y, pixels.
        cy: f64,
    },
    /// A position or angle is NaN or infinite.
    #[error("camera {what} {value:?} is not finite")]
    NotFinite {
        /// Which value: "position", "rpy", "rotation", "target" or "up".
        what: &'static str,
        /// The offending value.
        value: [f64; 3],
    },
    /// The eye and the target of [`look_at`] coincide, so there is no view direction.
    #[error("camera eye and target coincide at {0:?}")]
    EyeAtTarget([f64; 3]),
    /// The `up` of [`look_at`] is zero or parallel to the view direction.
    #[error("camera up {up:?} is zero or parallel to the view direction {forward:?}")]
    UpAlongView {
        /// The up vector given.
        up: [f64; 3],
        /// The unit view direction.
        forward: [f64; 3],
    },
}

// ---- vector arithmetic (crate-internal) ----

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `v / |v|`, or `None` when `v` is zero or not finite.
pub(crate) fn normalized(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = dot(v, v).sqrt();
    (n.is_finite() && n > 1e-12).then(|| [v[0] / n, v[1] / n, v[2] / n])
}

pub(crate) fn finite3(v: [f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// `m · v`.
pub(crate) fn mul(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// `mᵀ · v`.
pub(crate) fn mul_t(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

/// The rotation of fixed-axis roll-pitch-yaw: Rz(yaw)·Ry(pitch)·Rx(roll).
pub fn rotation_from_rpy(rpy_rad: [f64; 3]) -> Mat3 {
    let (sr, cr) = rpy_rad[0].sin_cos();
    let (sp, cp) = rpy_rad[1].sin_cos();
    let (sy, cy) = rpy_rad[2].sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// Fixed-axis roll-pitch-yaw of a rotation matrix (the inverse of [`rotation_from_rpy`]), pitch
/// in [−π/2, π/2]. At pitch ±π/2 only roll ∓ yaw is defined; yaw is then reported as 0.
pub fn rpy_from_rotation(r: &Mat3) -> [f64; 3] {
    let cp = (r[0][0] * r[0][0] + r[1][0] * r[1][0]).sqrt();
    let pitch = (-r[2][0]).atan2(cp);
    if cp > 1e-9 {
        [r[2][1].atan2(r[2][2]), pitch, r[1][0].atan2(r[0][0])]
    } else {
        // Gimbal lock: Rx(roll) and Rz(yaw) turn about the same axis; put it all in roll.
        [(-r[1][2]).atan2(r[1][1]), pitch, 0.0]
    }
}

// ---- scene data ----

/// A rigid pose in the base frame: translation plus unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Iso {
    /// Translation: the item frame's origin in the base frame, metres.
    pub p_base_m: [f64; 3],
    /// Rotation base ← item as a quaternion `[x, y, z, w]`; normalised when used, so any
    /// non-zero length works.
    pub q_xyzw: [f64; 4],
}

impl Iso {
    /// No translation, no rotation.
    pub const IDENTITY: Iso = Iso {
        p_base_m: [0.0; 3],
        q_xyzw: [0.0, 0.0, 0.0, 1.0],
    };

    /// A pure translation.
    pub fn from_translation(p_base_m: [f64; 3]) -> Self {
        Iso {
            p_base_m,
            ..Iso::IDENTITY
        }
    }

    /// From a translation and a rotation matrix (rows first, proper rotation assumed).
    pub fn from_rotation_matrix(p_base_m: [f64; 3], r: &Mat3) -> Self {
        // Shepperd's method: pick the largest of w, x, y, z to divide by.
        let tr = r[0][0] + r[1][1] + r[2][2];
        let q = if tr > 0.0 {
            let s = 2.0 * (1.0 + tr).sqrt();
            [
                (r[2][1] - r[1][2]) / s,
                (r[0][2] - r[2][0]) / s,
                (r[1][0] - r[0][1]) / s,
                0.25 * s,
            ]
        } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
            let s = 2.0 * (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt();
            [
                0.25 * s,
                (r[0][1] + r[1][0]) / s,
                (r[0][2] + r[2][0]) / s,
                (r[2][1] - r[1][2]) / s,
            ]
        } else if r[1][1] > r[2][2] {
            let s = 2.0 * (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt();
            [
                (r[0][1] + r[1][0]) / s,
                0.25 * s,
                (r[1][2] + r[2][1]) / s,
                (r[0][2] - r[2][0]) / s,
            ]
        } else {
            let s = 2.0 * (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt();
            [
                (r[0][2] + r[2][0]) / s,
                (r[1][2] + r[2][1]) / s,
                0.25 * s,
                (r[1][0] - r[0][1]) / s,
            ]
        };
        Iso {
            p_base_m,
            q_xyzw: q,
        }
    }

    /// From a translation and URDF roll-pitch-yaw (an `<origin xyz rpy>`).
    pub fn from_xyz_rpy(p_base_m: [f64; 3], rpy_rad: [f64; 3]) -> Self {
        Iso::from_rotation_matrix(p_base_m, &rotation_from_rpy(rpy_rad))
    }

    /// The rotation matrix base ← item, or `None` when the translation or quaternion is not
    /// finite or the quaternion is (close to) zero.
    pub fn rotation_matrix(&self) -> Option<Mat3> {
        let [x, y, z, w] = self.q_xyzw;
        let n2 = x * x + y * y + z * z + w * w;
        if !(n2.is_finite() && n2 > 1e-12 && finite3(self.p_base_m)) {
            return None;
        }
        let s = 2.0 / n2;
        Some([
            [
                1.0 - s * (y * y + z * z),
                s * (x * y - z * w),
                s * (x * z + y * w),
            ],
            [
                s * (x * y + z * w),
                1.0 - s * (x * x + z * z),
                s * (y * z - x * w),
            ],
            [
                s * (x * z - y * w),
                s * (y * z + x * w),
                1.0 - s * (x * x + y * y),
            ],
        ])
    }
}

/// A primitive solid, centred on its item frame's origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A cuboid with full extents along the item's x, y, z.
    Box {
        /// Full extents, metres.
        size_m: [f64; 3],
    },
    /// A capped cylinder, axis along the item's z (the URDF convention).
    Cylinder {
        /// Radius, metres.
        radius_m: f64,
        /// Full length along z, metres.
        length_m: f64,
    },
    /// A sphere.
    Sphere {
        /// Radius, metres.
        radius_m: f64,
    },
    /// A finite rectangle in the item's x-y plane, normal +z, seen from both sides (the table
    /// top). Items above it cast a shadow straight down onto it.
    Plane {
        /// Half extents along x and y, metres.
        half_extent_m: [f64; 2],
    },
}

/// One coloured solid of the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Item {
    /// What it is.
    pub shape: Shape,
    /// Where it is: item frame in the base frame.
    pub pose: Iso,
    /// Its colour under full light.
    pub color_rgb: [u8; 3],
}

/// Everything the camera may see.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The solids.
    pub items: Vec<Item>,
    /// The colour of pixels that show no item.
    pub background_rgb: [u8; 3],
    /// The light's direction in the base frame, pointing from the light into the scene
    /// (e.g. `[0, 0, -1]` for light from straight above); normalised when used.
    pub light_dir_base: [f64; 3],
}

// ---- camera model ----

/// Pinhole intrinsics of a `width` × `height` picture, in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Picture width, pixels.
    pub width: u32,
    /// Picture height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel centres at integers).
    pub cx: f64,
    /// Principal point y, pixels (pixel centres at integers).
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the picture's centre, and `fov_deg` the HORIZONTAL
    /// field of view: the left edge of pixel 0 to the right edge of pixel `width − 1`.
    pub fn from_fov(width: u32, height: u32, fov_deg: f64) -> Result<Self, CameraError> {
        if !(fov_deg.is_finite() && fov_deg > 0.0 && fov_deg < 180.0) {
            return Err(CameraError::FieldOfView(fov_deg));
        }
        let f = 0.5 * f64::from(width) / (0.5 * fov_deg.to_radians()).tan();
        Intrinsics {
            width,
            height,
            fx: f,
            fy: f,
            cx: 0.5 * (f64::from(width) - 1.0),
            cy: 0.5 * (f64::from(height) - 1.0),
        }
        .validated()
    }

    /// `self` if its size is within 1..=[`MAX_SIDE_PX`] and its numbers are finite with
    /// positive focal lengths.
    pub fn validated(self) -> Result<Self, CameraError> {
        let side_ok = |s: u32| (1..=MAX_SIDE_PX).contains(&s);
        if !(side_ok(self.width) && side_ok(self.height)) {
            return Err(CameraError::Size {
                width: self.width,
                height: self.height,
            });
        }
        let finite = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|x| x.is_finite());
        if !(finite && self.fx > 0.0 && self.fy > 0.0) {
            return Err(CameraError::Intrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            });
        }
        Ok(self)
    }

    /// The camera matrix K, row-major (`foxglove.CameraCalibration.K`).
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// The 3×4 projection matrix P = [K | 0], row-major (`foxglove.CameraCalibration.P`).
    pub fn projection_matrix(&self) -> [f64; 12] {
        [
            self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ]
    }

    /// Image coordinates (u, v) of a point in the camera's optical frame, or `None` when it is
    /// not in front of the camera (z ≤ 0) or not finite. The point may fall outside the picture.
    pub fn project_camera(&self, p_cam_m: [f64; 3]) -> Option<(f64, f64)> {
        let [x, y, z] = p_cam_m;
        if !(finite3(p_cam_m) && z > 0.0) {
            return None;
        }
        Some((self.fx * x / z + self.cx, self.fy * y / z + self.cy))
    }
}

/// The pose of the optical frame `camera_{name}` in the base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    /// The camera's optical centre in the base frame, metres.
    pub p_base_m: [f64; 3],
    /// Rotation base ← camera, rows first: its columns are the camera's x (image right),
    /// y (image down) and z (forward) axes in the base frame.
    pub r_base_cam: Mat3,
}

impl CameraPose {
    /// From the URDF-style `xyz` / `rpy` of the frame `camera_{name}` (optical convention).
    pub fn from_xyz_rpy(p_base_m: [f64; 3], rpy_rad: [f64; 3]) -> Result<Self, CameraError> {
        if !finite3(p_base_m) {
            return Err(CameraError::NotFinite {
                what: "position",
                value: p_base_m,
            });
        }
        if !finite3(rpy_rad) {
            return Err(CameraError::NotFinite {
                what: "rpy",
                value: rpy_rad,
            });
        }
        Ok(CameraPose {
            p_base_m,
            r_base_cam: rotation_from_rpy(rpy_rad),
        })
    }

    /// The roll-pitch-yaw of this pose's rotation (see [`rpy_from_rotation`]).
    pub fn rpy_rad(&self) -> [f64; 3] {
        rpy_from_rotation(&self.r_base_cam)
    }

    /// The rotation base ← camera as a quaternion `[x, y, z, w]` (for `foxglove.FrameTransform`).
    pub fn q_xyzw(&self) -> [f64; 4] {
        Iso::from_rotation_matrix(self.p_base_m, &self.r_base_cam).q_xyzw
    }

    /// A base-frame point in the camera's optical frame.
    pub fn to_camera(&self, p_base_m: [f64; 3]) -> [f64; 3] {
        mul_t(&self.r_base_cam, sub(p_base_m, self.p_base_m))
    }

    /// Image coordinates and depth (distance along the optical axis, metres) of a base-frame
    /// point, or `None` when it is not in front of the camera or not finite. The point may fall
    /// outside the picture; the caller compares (u, v) with the size.
    pub fn project(&self, k: &Intrinsics, p_base_m: [f64; 3]) -> Option<(f64, f64, f64)> {
        let p = self.to_camera(p_base_m);
        k.project_camera(p).map(|(u, v)| (u, v, p[2]))
    }
}

/// The `xyz` and `rpy` of an optical camera frame at `eye_m` looking at `target_m`, turned so
/// that `up_base` points up in the picture (towards smaller v). Feed them to
/// [`CameraPose::from_xyz_rpy`] or write them into a URDF `<origin>`.
pub fn look_at(
    eye_m: [f64; 3],
    target_m: [f64; 3],
    up_base: [f64; 3],
) -> Result<([f64; 3], [f64; 3]), CameraError> {
    for (what, value) in [("position", eye_m), ("target", target_m), ("up", up_base)] {
        if !finite3(value) {
            return Err(CameraError::NotFinite { what, value });
        }
    }
    let forward = normalized(sub(target_m, eye_m)).ok_or(CameraError::EyeAtTarget(eye_m))?;
    // Image right = forward × up; image down = forward × right.
    let along_view = CameraError::UpAlongView {
        up: up_base,
        forward,
    };
    let up = normalized(up_base).ok_or(along_view.clone())?;
    let side = cross(forward, up);
    if dot(side, side).sqrt() < 1e-6 {
        return Err(along_view);
    }
    let right = normalized(side).ok_or(along_view)?;
    let down = cross(forward, right);
    let r = [
        [right[0], down[0], forward[0]],
        [right[1], down[1], forward[1]],
        [right[2], down[2], forward[2]],
    ];
    Ok((eye_m, rpy_from_rotation(&r)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    fn mat_close(a: &Mat3, b: &Mat3, tol: f64) -> bool {
        (0..3).all(|i| (0..3).all(|j| close(a[i][j], b[i][j], tol)))
    }

    #[test]
    fn from_fov_gives_the_focal_length_of_the_horizontal_angle_and_a_centred_principal_point() {
        let k = Intrinsics::from_fov(640, 480, 90.0).unwrap();
        assert!(close(k.fx, 320.0, 1e-9) && close(k.fy, 320.0, 1e-9));
        assert!(close(k.cx, 319.5, 1e-12) && close(k.cy, 239.5, 1e-12));
        // A ray at half the field of view lands on the outer edge of the last pixel.
        let half = 45f64.to_radians();
        let (u, _) = k.project_camera([half.tan(), 0.0, 1.0]).unwrap();
        assert!(close(u, 639.5, 1e-9), "u = {u}");
        let k60 = Intrinsics::from_fov(1280, 720, 60.0).unwrap();
        assert!(close(k60.fx, 640.0 / 30f64.to_radians().tan(), 1e-9));
    }

    #[test]
    fn bad_camera_configuration_is_a_clear_error() {
        assert_eq!(
            Intrinsics::from_fov(0, 480, 60.0),
            Err(CameraError::Size {
                width: 0,
                height: 480
            })
        );
        assert!(matches!(
            Intrinsics::from_fov(640, 480, 180.0),
            Err(CameraError::FieldOfView(_))
        ));
        assert!(matches!(
            Intrinsics::from_fov(640, 480, f64::NAN),
            Err(CameraError::FieldOfView(_))
        ));
        assert!(matches!(
            Intrinsics::from_fov(MAX_SIDE_PX + 1, 480, 60.0),
            Err(CameraError::Size { .. })
        ));
        assert!(matches!(
            CameraPose::from_xyz_rpy([0.0, f64::INFINITY, 0.0], [0.0; 3]),
            Err(CameraError::NotFinite {
                what: "position",
                ..
            })
        ));
        assert!(matches!(
            look_at([1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 1.0]),
            Err(CameraError::EyeAtTarget(_))
        ));
        assert!(matches!(
            look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
            Err(CameraError::UpAlongView { .. })
        ));
        assert!(matches!(
            look_at([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
            Err(CameraError::UpAlongView { .. })
        ));
        let e = Intrinsics::from_fov(640, 480, -5.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("-5"), "{e}");
    }

    #[test]
    fn k_and_p_are_row_major_with_the_principal_point_in_the_last_column() {
        let k = Intrinsics {
            width: 100,
            height: 50,
            fx: 10.0,
            fy: 11.0,
            cx: 12.0,
            cy: 13.0,
        };
        assert_eq!(k.k(), [10.0, 0.0, 12.0, 0.0, 11.0, 13.0, 0.0, 0.0, 1.0]);
        let p = k.projection_matrix();
        assert_eq!(
            p,
            [
                10.0, 0.0, 12.0, 0.0, 0.0, 11.0, 13.0, 0.0, 0.0, 0.0, 1.0, 0.0
            ]
        );
        // P applied to a homogeneous camera point gives the same pixel as project_camera.
        let x = [0.3, -0.2, 2.0, 1.0];
        let row = |r: usize| (0..4).map(|c| p[4 * r + c] * x[c]).sum::<f64>();
        let (u, v) = k.project_camera([x[0], x[1], x[2]]).unwrap();
        assert!(close(row(0) / row(2), u, 1e-12) && close(row(1) / row(2), v, 1e-12));
    }

    #[test]
    fn rpy_is_fixed_axis_roll_then_pitch_then_yaw_and_round_trips() {
        // Yaw 90°: base x maps to base y.
        let r = rotation_from_rpy([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let v = mul(&r, [1.0, 0.0, 0.0]);
        assert!(close(v[0], 0.0, 1e-12) && close(v[1], 1.0, 1e-12));
        // Roll then pitch (fixed axes): x of Ry(p)·Rx(r) applied to y: Rx(90) sends y to z,
        // then Ry(90) sends z to x.
        let h = std::f64::consts::FRAC_PI_2;
        let v = mul(&rotation_from_rpy([h, h, 0.0]), [0.0, 1.0, 0.0]);
        assert!(close(v[0], 1.0, 1e-12), "{v:?}");
        for rpy in [
            [0.3, -0.4, 2.0],
            [-2.5, 1.2, -0.7],
            [0.0, 0.0, 0.0],
            [3.0, 0.1, -3.0],
        ] {
            let r = rotation_from_rpy(rpy);
            let back = rpy_from_rotation(&r);
            assert!(mat_close(&rotation_from_rpy(back), &r, 1e-12), "{rpy:?}");
            // And through the quaternion.
            let q = Iso::from_rotation_matrix([0.0; 3], &r);
            assert!(
                mat_close(&q.rotation_matrix().unwrap(), &r, 1e-12),
                "{rpy:?}"
            );
        }
        // Gimbal lock still reproduces the matrix.
        let r = rotation_from_rpy([0.4, h, -0.9]);
        assert!(mat_close(
            &rotation_from_rpy(rpy_from_rotation(&r)),
            &r,
            1e-9
        ));
    }

    #[test]
    fn quaternion_rotation_and_its_rejection_of_bad_values() {
        // 90° about z as [x, y, z, w], unnormalised on purpose.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let iso = Iso {
            p_base_m: [1.0, 2.0, 3.0],
            q_xyzw: [0.0, 0.0, 2.0 * s, 2.0 * s],
        };
        let r = iso.rotation_matrix().unwrap();
        let v = mul(&r, [1.0, 0.0, 0.0]);
        assert!(close(v[0], 0.0, 1e-12) && close(v[1], 1.0, 1e-12));
        assert!(
            Iso {
                q_xyzw: [0.0; 4],
                ..iso
            }
            .rotation_matrix()
            .is_none()
        );
        assert!(
            Iso {
                q_xyzw: [f64::NAN, 0.0, 0.0, 1.0],
                ..iso
            }
            .rotation_matrix()
            .is_none()
        );
        assert!(
            Iso {
                p_base_m: [f64::NAN, 0.0, 0.0],
                ..iso
            }
            .rotation_matrix()
            .is_none()
        );
        assert_eq!(
            Iso::IDENTITY.rotation_matrix(),
            Some(rotation_from_rpy([0.0; 3]))
        );
    }

    #[test]
    fn look_at_puts_the_target_on_the_optical_axis_and_up_at_the_top_of_the_picture() {
        let k = Intrinsics::from_fov(640, 480, 70.0).unwrap();
        let target = [0.5, 0.1, 0.0];
        let up = [0.0, 0.0, 1.0];
        for eye in [
            [1.6, -1.2, 1.1],
            [-0.8, 0.9, 0.6],
            [0.5, -1.0, 0.0],
            [1.0, 0.1, 2.0],
        ] {
            let (xyz, rpy) = look_at(eye, target, up).unwrap();
            assert_eq!(xyz, eye);
            let cam = CameraPose::from_xyz_rpy(xyz, rpy).unwrap();
            let (u, v, depth) = cam.project(&k, target).unwrap();
            assert!(
                close(u, k.cx, 1e-9) && close(v, k.cy, 1e-9),
                "{eye:?}: {u} {v}"
            );
            let dist = sub(target, eye).iter().map(|c| c * c).sum::<f64>().sqrt();
            assert!(close(depth, dist, 1e-9));
            // A point above the target is higher in the picture, not sideways.
            let (ua, va, _) = cam
                .project(&k, [target[0], target[1], target[2] + 0.1])
                .unwrap();
            assert!(va < k.cy - 1.0, "{eye:?}: up went to v = {va}");
            assert!(close(ua, k.cx, 1e-6), "{eye:?}: up leaned to u = {ua}");
            // The camera's own x axis is horizontal: no roll about the view.
            assert!(close(cam.r_base_cam[2][0], 0.0, 1e-12));
            let q = Iso {
                p_base_m: xyz,
                q_xyzw: cam.q_xyzw(),
            };
            assert!(mat_close(
                &q.rotation_matrix().unwrap(),
                &cam.r_base_cam,
                1e-12
            ));
        }
        // Looking along base +x with z up: base +y (left) is on the left of the picture.
        let (xyz, rpy) = look_at([0.0; 3], [1.0, 0.0, 0.0], up).unwrap();
        let cam = CameraPose::from_xyz_rpy(xyz, rpy).unwrap();
        let (u, _, _) = cam.project(&k, [1.0, 0.2, 0.0]).unwrap();
        assert!(u < k.cx - 10.0);
        // Straight down with base +x as up: +x is the top of the picture.
        let (xyz, rpy) = look_at([0.0, 0.0, 2.0], [0.0; 3], [1.0, 0.0, 0.0]).unwrap();
        let cam = CameraPose::from_xyz_rpy(xyz, rpy).unwrap();
        let (_, v, _) = cam.project(&k, [0.2, 0.0, 0.0]).unwrap();
        assert!(v < k.cy - 10.0);
    }

    #[test]
    fn project_refuses_points_behind_the_camera() {
        let k = Intrinsics::from_fov(64, 48, 60.0).unwrap();
        let (xyz, rpy) = look_at([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]).unwrap();
        let cam = CameraPose::from_xyz_rpy(xyz, rpy).unwrap();
        assert!(cam.project(&k, [-1.0, 0.0, 0.0]).is_none());
        assert!(cam.project(&k, [-0.001, 0.5, 0.3]).is_none());
        assert!(cam.project(&k, [f64::NAN, 0.0, 0.0]).is_none());
        assert!(cam.project(&k, [1.0, 0.0, 0.0]).is_some());
    }
}
