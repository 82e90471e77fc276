//! Pinhole cameras as every reader produces them and every renderer consumes them.

use glam::{Mat3, Mat4, Vec3};

/// A pinhole camera with a world→camera pose in OpenCV axes (x right, y down, z forward).
///
/// Pixel centres are at `(i + 0.5, j + 0.5)`; `cx, cy` are in pixels, measured from the
/// image's top-left corner (COLMAP's convention).
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Image name or stem this camera belongs to (used for output file names).
    pub name: String,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// World→camera rigid transform (OpenCV axes).
    pub world_to_camera: Mat4,
}

impl Camera {
    /// Camera centre in world coordinates.
    pub fn center(&self) -> Vec3 {
        self.world_to_camera.inverse().w_axis.truncate()
    }

    /// Pixel coordinates `(u, v)` of the camera-space point `q` (no depth test: callers
    /// check `q.z > 0` first).
    pub fn to_pixel(&self, q: Vec3) -> (f32, f32) {
        (self.fx * q.x / q.z + self.cx, self.fy * q.y / q.z + self.cy)
    }

    /// The camera-space point of world point `p` and its pixel coordinates `(u, v)`.
    pub fn project(&self, p: Vec3) -> (Vec3, f32, f32) {
        let q = self.world_to_camera.transform_point3(p);
        let (u, v) = self.to_pixel(q);
        (q, u, v)
    }

    /// Rotation part of world→camera.
    pub fn rotation(&self) -> Mat3 {
        Mat3::from_mat4(self.world_to_camera)
    }

    /// Builds the world→camera matrix of a camera-to-world pose given in OpenGL axes
    /// (x right, y up, z backward; nerfstudio/Blender `transforms.json`).
    pub fn world_to_camera_from_opengl_c2w(c2w: Mat4) -> Mat4 {
        let flip = Mat4::from_diagonal(glam::Vec4::new(1.0, -1.0, -1.0, 1.0));
        (c2w * flip).inverse()
    }

    /// The same camera at `1/factor` resolution (for `images_2/4/8`).
    pub fn downscaled(&self, factor: u32) -> Camera {
        let f = factor.max(1) as f32;
        let width = self.width.div_ceil(factor.max(1));
        let height = self.height.div_ceil(factor.max(1));
        Camera {
            name: self.name.clone(),
            width,
            height,
            fx: self.fx * width as f32 / self.width as f32,
            fy: self.fy * height as f32 / self.height as f32,
            cx: self.cx / f,
            cy: self.cy / f,
            world_to_camera: self.world_to_camera,
        }
    }
}
