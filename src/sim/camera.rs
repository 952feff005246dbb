//! The front camera: a pinhole with intrinsics K, mounted on the ego and looking along
//! +x with no pitch or roll.
//!
//! Pixel convention (OpenCV's): pixel (i, j) has its centre at (u, v) = (i, j), so the
//! centre of a 224-pixel axis is 111.5. A pixel shows whatever is at its centre's ray.

use nalgebra::{Matrix3, Point2, Point3, Vector3};

/// Width and height of the rendered frames and maps (METHOD.md's 224x224).
pub const SIZE: usize = 224;

/// The front camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Intrinsics: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
    pub k: Matrix3<f64>,
    /// Position relative to the ego's front bumper at ground level: (x, y, z), m.
    pub mount: Vector3<f64>,
}

impl Default for Camera {
    /// 90 degree field of view (f = 112 px at 224 px, harl's default focal length),
    /// 0.8 m behind the bumper and 2.4 m up (CARLA's usual front mount; the height also
    /// keeps the 10-row band under a pedestrian on the surface it stands on).
    fn default() -> Self {
        let f = 112.0;
        let c = (SIZE as f64 - 1.0) / 2.0;
        Self {
            k: Matrix3::new(f, 0.0, c, 0.0, f, c, 0.0, 0.0, 1.0),
            mount: Vector3::new(-0.8, 0.0, 2.4),
        }
    }
}

/// World axes (x forward, y left, z up) to camera axes (x right, y down, z forward).
fn world_to_camera_axes() -> Matrix3<f64> {
    Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0)
}

impl Camera {
    /// fx in pixels.
    pub fn fx(&self) -> f64 {
        self.k[(0, 0)]
    }

    /// fy in pixels.
    pub fn fy(&self) -> f64 {
        self.k[(1, 1)]
    }

    /// Principal point column.
    pub fn cx(&self) -> f64 {
        self.k[(0, 2)]
    }

    /// Principal point row.
    pub fn cy(&self) -> f64 {
        self.k[(1, 2)]
    }

    /// K row-major, as foxglove.CameraCalibration wants it.
    pub fn k_row_major(&self) -> [f64; 9] {
        let k = &self.k;
        [
            k[(0, 0)],
            k[(0, 1)],
            k[(0, 2)],
            k[(1, 0)],
            k[(1, 1)],
            k[(1, 2)],
            k[(2, 0)],
            k[(2, 1)],
            k[(2, 2)],
        ]
    }

    /// The camera's position in the world for an ego whose bumper is at `(front_x, y)`.
    pub fn eye(&self, front_x: f64, y: f64) -> Point3<f64> {
        Point3::new(front_x + self.mount.x, y + self.mount.y, self.mount.z)
    }

    /// A world point in camera coordinates (z is the depth along the optical axis).
    pub fn to_camera(&self, eye: &Point3<f64>, p: &Point3<f64>) -> Vector3<f64> {
        world_to_camera_axes() * (p - eye)
    }

    /// Where a world point lands in the image, (u, v); `None` behind the camera.
    pub fn project(&self, eye: &Point3<f64>, p: &Point3<f64>) -> Option<Point2<f64>> {
        let c = self.to_camera(eye, p);
        if c.z <= 0.0 {
            return None;
        }
        let h = self.k * c;
        Some(Point2::new(h.x / h.z, h.y / h.z))
    }

    /// The pixel (column, row) whose centre is nearest to where `p` lands, if in frame.
    pub fn pixel(&self, eye: &Point3<f64>, p: &Point3<f64>) -> Option<(usize, usize)> {
        let uv = self.project(eye, p)?;
        let (i, j) = (uv.x.round(), uv.y.round());
        let inside = |x: f64| (0.0..SIZE as f64).contains(&x);
        (inside(i) && inside(j)).then_some((i as usize, j as usize))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_at_known_distance_lands_on_the_expected_pixel() {
        let cam = Camera::default();
        let eye = cam.eye(10.0, 1.625);
        assert_eq!(eye, Point3::new(9.2, 1.625, 2.4));
        // Straight ahead at camera height: the principal point, between four pixels.
        let ahead = cam.project(&eye, &Point3::new(29.2, 1.625, 2.4)).unwrap();
        assert_eq!((ahead.x, ahead.y), (111.5, 111.5));
        // 20 m ahead, 2 m to the right, on the ground: u = 111.5 + 112 * 2 / 20 = 122.7,
        // v = 111.5 + 112 * 2.4 / 20 = 124.94.
        let p = Point3::new(29.2, -0.375, 0.0);
        let uv = cam.project(&eye, &p).unwrap();
        assert!((uv.x - 122.7).abs() < 1e-9 && (uv.y - 124.94).abs() < 1e-9);
        assert_eq!(cam.pixel(&eye, &p), Some((123, 125)));
        // 5 m ahead, 1 m left, 1 m up.
        let q = Point3::new(14.2, 2.625, 3.4);
        assert_eq!(cam.pixel(&eye, &q), Some((89, 89)));
        // Behind the camera, or outside the 90 degree field of view.
        assert_eq!(cam.project(&eye, &Point3::new(9.0, 1.625, 2.4)), None);
        assert_eq!(cam.pixel(&eye, &Point3::new(14.2, 10.0, 2.4)), None);
    }

    #[test]
    fn calibration_matches_the_projection() {
        let cam = Camera::default();
        let k = cam.k_row_major();
        assert_eq!(k, [112.0, 0.0, 111.5, 0.0, 112.0, 111.5, 0.0, 0.0, 1.0]);
        assert_eq!(
            (cam.fx(), cam.fy(), cam.cx(), cam.cy()),
            (k[0], k[4], k[2], k[5])
        );
    }
}
