//! Small dense 3×3 algebra, quaternion → rotation, `Σ = R·S·Sᵀ·Rᵀ`, and their
//! vector–Jacobian products (VJPs), generic over the scalar.

use super::Real;
use crate::Camera;

/// Row-major 3×3 matrix.
pub type Mat3<T> = [[T; 3]; 3];

/// A pinhole camera in the reference's scalar type.
#[derive(Clone, Copy, Debug)]
pub struct CameraModel<T> {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: T,
    /// Focal length y, pixels.
    pub fy: T,
    /// Principal point x, pixels from the left edge.
    pub cx: T,
    /// Principal point y, pixels from the top edge.
    pub cy: T,
    /// World→camera rotation `W` (row-major; `p_cam = W·p + t`).
    pub rot: Mat3<T>,
    /// World→camera translation `t`.
    pub trans: [T; 3],
    /// Camera centre in world coordinates `−Wᵀ·t`.
    pub center: [T; 3],
}

impl<T: Real> CameraModel<T> {
    /// Converts a [`Camera`] (its world→camera matrix is taken as rigid).
    pub fn new(cam: &Camera) -> Self {
        let m = cam.world_to_camera;
        let c = |x: f32| T::c(x as f64);
        let mut rot = [[T::zero(); 3]; 3];
        for (r, row) in rot.iter_mut().enumerate() {
            for (k, v) in row.iter_mut().enumerate() {
                // glam is column-major: col(k).row(r).
                *v = c(m.col(k)[r]);
            }
        }
        let trans = [c(m.w_axis.x), c(m.w_axis.y), c(m.w_axis.z)];
        let mut center = [T::zero(); 3];
        for (k, ck) in center.iter_mut().enumerate() {
            for r in 0..3 {
                *ck -= rot[r][k] * trans[r];
            }
        }
        CameraModel {
            width: cam.width,
            height: cam.height,
            fx: c(cam.fx),
            fy: c(cam.fy),
            cx: c(cam.cx),
            cy: c(cam.cy),
            rot,
            trans,
            center,
        }
    }
}

/// `a·b` for 3×3 matrices.
#[inline]
pub fn matmul<T: Real>(a: &Mat3<T>, b: &Mat3<T>) -> Mat3<T> {
    let mut o = [[T::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}

/// Transpose.
#[inline]
pub fn transpose<T: Real>(a: &Mat3<T>) -> Mat3<T> {
    let mut o = [[T::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[j][i];
        }
    }
    o
}

/// `a·v`.
#[inline]
pub fn matvec<T: Real>(a: &Mat3<T>, v: &[T; 3]) -> [T; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

/// `aᵀ·v`.
#[inline]
pub fn matvec_t<T: Real>(a: &Mat3<T>, v: &[T; 3]) -> [T; 3] {
    [
        a[0][0] * v[0] + a[1][0] * v[1] + a[2][0] * v[2],
        a[0][1] * v[0] + a[1][1] * v[1] + a[2][1] * v[2],
        a[0][2] * v[0] + a[1][2] * v[1] + a[2][2] * v[2],
    ]
}

/// Normalised `wxyz` quaternion → rotation matrix. Returns `None` for a zero or non-finite
/// quaternion (such a Gaussian is culled).
#[inline]
pub fn quat_to_rotmat<T: Real>(q: [T; 4]) -> Option<(Mat3<T>, [T; 4], T)> {
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if !(n2.is_finite() && n2 > T::c(1e-24)) {
        return None;
    }
    let norm = n2.sqrt();
    let (w, x, y, z) = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm);
    let one = T::one();
    let two = T::c(2.0);
    let r = [
        [
            one - two * (y * y + z * z),
            two * (x * y - w * z),
            two * (x * z + w * y),
        ],
        [
            two * (x * y + w * z),
            one - two * (x * x + z * z),
            two * (y * z - w * x),
        ],
        [
            two * (x * z - w * y),
            two * (y * z + w * x),
            one - two * (x * x + y * y),
        ],
    ];
    Some((r, [w, x, y, z], norm))
}

/// VJP of [`quat_to_rotmat`]: `v_r` is ∂L/∂R; `qn` the normalised quaternion and `norm`
/// the input's length. Returns ∂L/∂q for the unnormalised input quaternion.
pub fn quat_to_rotmat_vjp<T: Real>(qn: [T; 4], norm: T, v_r: &Mat3<T>) -> [T; 4] {
    let [w, x, y, z] = qn;
    let two = T::c(2.0);
    let g = v_r;
    // ∂L/∂(normalised q) term by term from the rotation formula.
    let vw =
        two * (-z * g[0][1] + y * g[0][2] + z * g[1][0] - x * g[1][2] - y * g[2][0] + x * g[2][1]);
    let vx = two
        * (y * g[0][1] + z * g[0][2] + y * g[1][0] - two * x * g[1][1] - w * g[1][2]
            + z * g[2][0]
            + w * g[2][1]
            - two * x * g[2][2]);
    let vy = two
        * (-two * y * g[0][0] + x * g[0][1] + w * g[0][2] + x * g[1][0] + z * g[1][2]
            - w * g[2][0]
            + z * g[2][1]
            - two * y * g[2][2]);
    let vz = two
        * (-two * z * g[0][0] - w * g[0][1] + x * g[0][2] + w * g[1][0] - two * z * g[1][1]
            + y * g[1][2]
            + x * g[2][0]
            + y * g[2][1]);
    let vn = [vw, vx, vy, vz];
    let dot = w * vw + x * vx + y * vy + z * vz;
    [
        (vn[0] - w * dot) / norm,
        (vn[1] - x * dot) / norm,
        (vn[2] - y * dot) / norm,
        (vn[3] - z * dot) / norm,
    ]
}

/// World-space covariance `Σ = M·Mᵀ`, `M = R·diag(s)`; also returns `M`.
#[inline]
pub fn covariance<T: Real>(r: &Mat3<T>, s: [T; 3]) -> (Mat3<T>, Mat3<T>) {
    let mut m = [[T::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] * s[j];
        }
    }
    let mut c = [[T::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = m[i][0] * m[j][0] + m[i][1] * m[j][1] + m[i][2] * m[j][2];
        }
    }
    (c, m)
}

/// VJP of [`covariance`]: from ∂L/∂Σ (full, not assumed symmetric) to (∂L/∂R, ∂L/∂s).
pub fn covariance_vjp<T: Real>(
    r: &Mat3<T>,
    s: [T; 3],
    m: &Mat3<T>,
    v_c: &Mat3<T>,
) -> (Mat3<T>, [T; 3]) {
    // Σ = M·Mᵀ ⇒ ∂L/∂M = (G + Gᵀ)·M.
    let mut gs = [[T::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            gs[i][j] = v_c[i][j] + v_c[j][i];
        }
    }
    let v_m = matmul(&gs, m);
    let mut v_r = [[T::zero(); 3]; 3];
    let mut v_s = [T::zero(); 3];
    for i in 0..3 {
        for j in 0..3 {
            v_r[i][j] = v_m[i][j] * s[j];
            v_s[j] += v_m[i][j] * r[i][j];
        }
    }
    (v_r, v_s)
}
