//! Axis-aligned 3D boxes: centre + size, corners, IoU, ray intersection.

use nalgebra::Vector3;

/// An axis-aligned box given by its min and max corners.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Minimum corner.
    pub min: [f64; 3],
    /// Maximum corner.
    pub max: [f64; 3],
}

impl Aabb {
    /// From centre and size.
    pub fn from_center_size(c: [f64; 3], s: [f64; 3]) -> Self {
        Self {
            min: [c[0] - s[0] / 2.0, c[1] - s[1] / 2.0, c[2] - s[2] / 2.0],
            max: [c[0] + s[0] / 2.0, c[1] + s[1] / 2.0, c[2] + s[2] / 2.0],
        }
    }
    /// Centre.
    pub fn center(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| (self.min[i] + self.max[i]) / 2.0)
    }
    /// Size (max - min).
    pub fn size(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.max[i] - self.min[i])
    }
    /// Volume.
    pub fn volume(&self) -> f64 {
        self.size().iter().product()
    }
    /// Smallest box containing both.
    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb {
            min: [0, 1, 2].map(|i| self.min[i].min(o.min[i])),
            max: [0, 1, 2].map(|i| self.max[i].max(o.max[i])),
        }
    }
    /// Volume of the intersection (0 if disjoint).
    pub fn intersection_volume(&self, o: &Aabb) -> f64 {
        (0..3)
            .map(|i| (self.max[i].min(o.max[i]) - self.min[i].max(o.min[i])).max(0.0))
            .product()
    }
    /// Axis-aligned 3D IoU with mmdet3d's clamp: I / max(V1 + V2 - I, 1e-8) (docs/reference.md, "Evaluation: IoU").
    pub fn iou(&self, o: &Aabb) -> f64 {
        let i = self.intersection_volume(o);
        i / (self.volume() + o.volume() - i).max(1e-8)
    }
    /// True when the boxes overlap with positive volume.
    pub fn overlaps(&self, o: &Aabb) -> bool {
        (0..3).all(|i| self.min[i] < o.max[i] && o.min[i] < self.max[i])
    }
    /// True when `p` is inside, expanded by `tol` on every side.
    pub fn contains(&self, p: &Vector3<f64>, tol: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - tol && p[i] <= self.max[i] + tol)
    }
    /// The 8 corners (x fastest).
    pub fn corners(&self) -> [Vector3<f64>; 8] {
        std::array::from_fn(|k| {
            Vector3::new(
                if k & 1 == 0 { self.min[0] } else { self.max[0] },
                if k & 2 == 0 { self.min[1] } else { self.max[1] },
                if k & 4 == 0 { self.min[2] } else { self.max[2] },
            )
        })
    }
    /// The 12 edges as corner index pairs (into [`Aabb::corners`]).
    pub const EDGES: [(usize, usize); 12] = [
        (0, 1),
        (2, 3),
        (4, 5),
        (6, 7),
        (0, 2),
        (1, 3),
        (4, 6),
        (5, 7),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
    ];

    /// Slab-method ray intersection: entry and exit ray parameters and the axis of the entry face, if the ray
    /// (origin o, direction d) meets the box at t in (t_min, ∞).
    pub fn ray_hit(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, f64, usize)> {
        let mut t0 = f64::NEG_INFINITY;
        let mut t1 = f64::INFINITY;
        let mut axis = 0;
        for i in 0..3 {
            if d[i].abs() < 1e-15 {
                if o[i] < self.min[i] || o[i] > self.max[i] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / d[i];
            let (mut a, mut b) = ((self.min[i] - o[i]) * inv, (self.max[i] - o[i]) * inv);
            if a > b {
                std::mem::swap(&mut a, &mut b);
            }
            if a > t0 {
                t0 = a;
                axis = i;
            }
            t1 = t1.min(b);
        }
        (t0 <= t1).then_some((t0, t1, axis))
    }

    /// Distance from a point to the box surface (0 on the surface).
    pub fn surface_distance(&self, p: &Vector3<f64>) -> f64 {
        let inside = self.contains(p, 0.0);
        if inside {
            (0..3)
                .map(|i| (p[i] - self.min[i]).min(self.max[i] - p[i]))
                .fold(f64::INFINITY, f64::min)
        } else {
            (0..3)
                .map(|i| (self.min[i] - p[i]).max(0.0).max(p[i] - self.max[i]))
                .map(|d| d * d)
                .sum::<f64>()
                .sqrt()
        }
    }
}
