//! Pinhole cameras in the ScanNet / OpenCV convention: x right, y down, z forward; u = fx·X/Z + cx.

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// A camera: 4x4 intrinsic (only the top-left 3x3 is used) and a camera-to-world pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// 4x4 intrinsic matrix (ScanNet `intrinsic.txt` layout).
    pub intrinsic: Matrix4<f64>,
    /// Camera-to-world pose.
    pub cam_to_world: Matrix4<f64>,
}

impl Camera {
    /// Builds the 4x4 intrinsic from focal lengths and principal point.
    pub fn intrinsic_from(fx: f64, fy: f64, cx: f64, cy: f64) -> Matrix4<f64> {
        Matrix4::new(
            fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        )
    }
    /// (fx, fy, cx, cy).
    pub fn fxfycxcy(&self) -> (f64, f64, f64, f64) {
        let k = &self.intrinsic;
        (k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)])
    }
    /// World-to-camera transform.
    pub fn world_to_cam(&self) -> Matrix4<f64> {
        rigid_inverse(&self.cam_to_world)
    }
    /// The camera centre in world coordinates.
    pub fn center(&self) -> Vector3<f64> {
        self.cam_to_world.fixed_view::<3, 1>(0, 3).into_owned()
    }
    /// Projects a world point: (u, v, depth z in the camera frame).
    pub fn project(&self, p: &Vector3<f64>) -> (f64, f64, f64) {
        let c = self.world_to_cam() * Vector4::new(p.x, p.y, p.z, 1.0);
        let (fx, fy, cx, cy) = self.fxfycxcy();
        (fx * c.x / c.z + cx, fy * c.y / c.z + cy, c.z)
    }
    /// The world point seen at pixel (u, v) (continuous pixel coordinates) at camera depth z.
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> Vector3<f64> {
        let (fx, fy, cx, cy) = self.fxfycxcy();
        let pc = Vector4::new((u - cx) / fx * z, (v - cy) / fy * z, z, 1.0);
        let w = self.cam_to_world * pc;
        Vector3::new(w.x, w.y, w.z)
    }
    /// The ray direction for pixel (u, v) with camera-frame z = 1 (so the ray parameter is camera depth).
    pub fn ray_dir(&self, u: f64, v: f64) -> Vector3<f64> {
        let (fx, fy, cx, cy) = self.fxfycxcy();
        self.rotation() * Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0)
    }
    /// The camera-to-world rotation.
    pub fn rotation(&self) -> Matrix3<f64> {
        self.cam_to_world.fixed_view::<3, 3>(0, 0).into_owned()
    }
}

/// Inverse of a rigid 4x4 transform [R t; 0 1] -> [Rᵀ -Rᵀt; 0 1].
pub fn rigid_inverse(m: &Matrix4<f64>) -> Matrix4<f64> {
    let r = m.fixed_view::<3, 3>(0, 0).transpose();
    let t = -(r * m.fixed_view::<3, 1>(0, 3));
    let mut o = Matrix4::identity();
    o.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    o.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    o
}

/// A look-at camera-to-world pose in the OpenCV convention (z toward `target`, y pointing down, world z up).
pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>) -> Matrix4<f64> {
    let z = (target - eye).normalize();
    let up = Vector3::new(0.0, 0.0, 1.0);
    let x = z.cross(&up).normalize(); // right
    let y = z.cross(&x); // down
    let mut m = Matrix4::identity();
    for i in 0..3 {
        m[(i, 0)] = x[i];
        m[(i, 1)] = y[i];
        m[(i, 2)] = z[i];
        m[(i, 3)] = eye[i];
    }
    m
}

/// Rotation about z by `yaw` radians followed by a translation, as a 4x4 transform.
pub fn z_rotation_translation(yaw: f64, t: Vector3<f64>) -> Matrix4<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix4::new(
        c, -s, 0.0, t.x, s, c, 0.0, t.y, 0.0, 0.0, 1.0, t.z, 0.0, 0.0, 0.0, 1.0,
    )
}

/// Rodrigues: the rotation matrix of an axis-angle vector.
pub fn axis_angle_to_matrix(r: Vector3<f64>) -> Matrix3<f64> {
    let theta = r.norm();
    if theta < 1e-12 {
        return Matrix3::identity();
    }
    let k = r / theta;
    let kx = Matrix3::new(0.0, -k.z, k.y, k.z, 0.0, -k.x, -k.y, k.x, 0.0);
    Matrix3::identity() + kx * theta.sin() + kx * kx * (1.0 - theta.cos())
}

/// The axis-angle vector of a rotation matrix (inverse of [`axis_angle_to_matrix`]).
pub fn matrix_to_axis_angle(m: &Matrix3<f64>) -> Vector3<f64> {
    let rot = nalgebra::Rotation3::from_matrix_unchecked(*m);
    rot.scaled_axis()
}
