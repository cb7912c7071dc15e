//! Exact analytic signed distance fields beyond [`crate::sdf::Sphere`]: a box, a capped
//! cylinder, and a uniform scaling adapter. They serve the tests of grasp geometry and
//! refinement, the benches, and any caller that needs a known shape.
//!
//! Every field here follows the [`Sdf`] contract (negative inside, unit gradient pointing away
//! from the surface) and never panics; at points where the gradient is not defined (the centre,
//! edges, the axis) a valid unit vector is returned.

use crate::sdf::{Sdf, Vec3};

/// An axis-aligned box (cuboid).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cuboid {
    /// Centre.
    pub center: Vec3,
    /// Half extents along x, y, z (positive).
    pub half_extents: Vec3,
}

impl Sdf for Cuboid {
    fn distance(&self, p: &Vec3) -> f32 {
        self.distance_gradient(p).0
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let w = p - self.center;
        let q = w.abs() - self.half_extents;
        let outside = q.map(|c| c.max(0.0));
        let outside_norm = outside.norm();
        if outside_norm > 0.0 {
            let g = Vec3::new(
                libm::copysignf(outside.x, w.x),
                libm::copysignf(outside.y, w.y),
                libm::copysignf(outside.z, w.z),
            ) / outside_norm;
            (outside_norm, g)
        } else {
            // Inside (or on the surface): the nearest face is the axis with the largest q.
            let (axis, qmax) = if q.x >= q.y && q.x >= q.z {
                (0, q.x)
            } else if q.y >= q.z {
                (1, q.y)
            } else {
                (2, q.z)
            };
            let mut g = Vec3::zeros();
            let sign = match axis {
                0 => libm::copysignf(1.0, w.x),
                1 => libm::copysignf(1.0, w.y),
                _ => libm::copysignf(1.0, w.z),
            };
            if let Some(c) = g.get_mut(axis) {
                *c = sign;
            }
            (qmax, g)
        }
    }
}

/// A capped cylinder of radius `radius` and half height `half_height` about the unit axis
/// `axis` through `center`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    /// Centre of the cylinder (middle of its axis).
    pub center: Vec3,
    /// Unit axis direction.
    pub axis: Vec3,
    /// Radius.
    pub radius: f32,
    /// Half of the height along the axis.
    pub half_height: f32,
}

/// A unit vector perpendicular to the unit vector `a`.
fn any_perpendicular(a: &Vec3) -> Vec3 {
    let helper = if a.x.abs() < 0.9 { Vec3::x() } else { Vec3::y() };
    let c = a.cross(&helper);
    let n = c.norm();
    if n > 0.0 { c / n } else { Vec3::z() }
}

impl Sdf for Cylinder {
    fn distance(&self, p: &Vec3) -> f32 {
        self.distance_gradient(p).0
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let w = p - self.center;
        let h = w.dot(&self.axis);
        let radial = w - self.axis * h;
        let r = radial.norm();
        let e_r = if r > 0.0 { radial / r } else { any_perpendicular(&self.axis) };
        let e_a = self.axis * libm::copysignf(1.0, h);
        let qr = r - self.radius;
        let qa = h.abs() - self.half_height;
        if qr <= 0.0 && qa <= 0.0 {
            if qr > qa { (qr, e_r) } else { (qa, e_a) }
        } else {
            let or = qr.max(0.0);
            let oa = qa.max(0.0);
            let d = libm::sqrtf(or * or + oa * oa);
            (d, (e_r * or + e_a * oa) / d)
        }
    }
}

/// A field scaled uniformly by `scale` about the origin: `distance(p) = scale *
/// inner.distance(p / scale)`. Use it to run shape-space fields (the networks, whose objects fit
/// in `[-0.5, 0.5]^3`) in the object frame in metres, where the gripper lives. A non-positive or
/// non-finite scale gives non-finite distances, which refinement marks invalid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaled<S> {
    /// The field in its own units.
    pub inner: S,
    /// The size of one inner unit in outer units (the object size `s` for shape space).
    pub scale: f32,
}

impl<S: Sdf> Sdf for Scaled<S> {
    fn distance(&self, p: &Vec3) -> f32 {
        self.scale * self.inner.distance(&(p / self.scale))
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let (d, g) = self.inner.distance_gradient(&(p / self.scale));
        (self.scale * d, g)
    }

    /// Forwards to the inner field's batched form in blocks of [`SCALED_BLOCK`] points.
    fn distance_batch(&self, points: &[Vec3], out: &mut [f32]) {
        let n = points.len().min(out.len());
        self.each_block(points.get(..n).unwrap_or(&[]), |local, start| {
            if let Some(d) = out.get_mut(start..start + local.len()) {
                self.inner.distance_batch(local, d);
                for di in d.iter_mut() {
                    *di *= self.scale;
                }
            }
        });
    }

    /// Forwards to the inner field's batched form in blocks of [`SCALED_BLOCK`] points.
    fn distance_gradient_batch(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        let n = points.len().min(distances.len()).min(gradients.len());
        self.each_block(points.get(..n).unwrap_or(&[]), |local, start| {
            let end = start + local.len();
            if let (Some(d), Some(g)) =
                (distances.get_mut(start..end), gradients.get_mut(start..end))
            {
                self.inner.distance_gradient_batch(local, d, g);
                for di in d.iter_mut() {
                    *di *= self.scale;
                }
            }
        });
    }
}

impl<S> Scaled<S> {
    /// Calls `f(local, start)` for each block of `points` (up to [`SCALED_BLOCK`]) in the
    /// inner field's units, `start` the block's first index: a few points (the Hessian
    /// probes) go through a small buffer, so that no call clears a whole block's.
    #[inline]
    fn each_block(&self, points: &[Vec3], f: impl FnMut(&[Vec3], usize)) {
        const SMALL: usize = 8;
        if points.len() <= SMALL {
            self.in_blocks::<SMALL>(points, f);
        } else {
            self.in_blocks::<SCALED_BLOCK>(points, f);
        }
    }

    #[inline]
    fn in_blocks<const B: usize>(&self, points: &[Vec3], mut f: impl FnMut(&[Vec3], usize)) {
        let mut local = [Vec3::zeros(); B];
        for (b, pts) in points.chunks(B).enumerate() {
            for (l, p) in local.iter_mut().zip(pts) {
                *l = p / self.scale;
            }
            if let Some(l) = local.get(..pts.len()) {
                f(l, b * B);
            }
        }
    }
}

/// Block size of [`Scaled`]'s batched forwarding.
pub const SCALED_BLOCK: usize = 64;

#[cfg(test)]
mod tests {
    use super::*;

    const TOLERANCE: f32 = 1e-6;
    const FD_STEP: f32 = 1e-3;
    const FD_TOLERANCE: f32 = 1e-3;

    fn check_gradient<S: Sdf>(s: &S, p: Vec3) {
        let (_, g) = s.distance_gradient(&p);
        for axis in 0..3 {
            let mut e = Vec3::zeros();
            e[axis] = FD_STEP;
            let fd = (s.distance(&(p + e)) - s.distance(&(p - e))) / (2.0 * FD_STEP);
            assert!((fd - g[axis]).abs() < FD_TOLERANCE, "axis {axis}: fd {fd} vs {}", g[axis]);
        }
        assert!((g.norm() - 1.0).abs() < TOLERANCE);
    }

    #[test]
    fn cuboid_distances_and_gradients() {
        let b = Cuboid { center: Vec3::new(0.1, 0.0, 0.0), half_extents: Vec3::new(0.1, 0.2, 0.3) };
        assert!((b.distance(&Vec3::new(0.5, 0.0, 0.0)) - 0.3).abs() < TOLERANCE);
        assert!((b.distance(&Vec3::new(0.1, 0.0, 0.0)) + 0.1).abs() < TOLERANCE);
        let corner = b.distance(&Vec3::new(0.3, 0.3, 0.0));
        assert!((corner - libm::sqrtf(0.02)).abs() < TOLERANCE);
        check_gradient(&b, Vec3::new(0.35, 0.1, -0.05));
        check_gradient(&b, Vec3::new(0.15, 0.05, 0.29));
        check_gradient(&b, Vec3::new(0.3, 0.3, 0.4));
    }

    #[test]
    fn cylinder_distances_and_gradients() {
        let c = Cylinder { center: Vec3::zeros(), axis: Vec3::x(), radius: 0.05, half_height: 0.1 };
        assert!((c.distance(&Vec3::new(0.0, 0.0, 0.08)) - 0.03).abs() < TOLERANCE);
        assert!((c.distance(&Vec3::new(0.15, 0.0, 0.0)) - 0.05).abs() < TOLERANCE);
        assert!((c.distance(&Vec3::new(0.0, 0.0, 0.0)) + 0.05).abs() < TOLERANCE);
        check_gradient(&c, Vec3::new(0.02, 0.03, 0.07));
        check_gradient(&c, Vec3::new(0.13, 0.07, 0.01));
        check_gradient(&c, Vec3::new(0.09, 0.01, 0.02));
        // On the axis the gradient is still a unit vector.
        let (_, g) = c.distance_gradient(&Vec3::new(0.01, 0.0, 0.0));
        assert!((g.norm() - 1.0).abs() < TOLERANCE);
    }

    #[test]
    fn scaled_field_is_in_outer_units() {
        let unit = crate::sdf::Sphere { center: Vec3::zeros(), radius: 0.5 };
        let s = Scaled { inner: unit, scale: 0.2 };
        assert!((s.distance(&Vec3::new(0.2, 0.0, 0.0)) - 0.1).abs() < TOLERANCE);
        check_gradient(&s, Vec3::new(0.05, 0.12, -0.03));
        // The batched forms agree with the single-point forms across block boundaries.
        let pts: std::vec::Vec<Vec3> =
            (0..150).map(|i| Vec3::new(0.001 * i as f32, 0.05, -0.02)).collect();
        let mut d = std::vec![0.0; 150];
        let mut g = std::vec![Vec3::zeros(); 150];
        s.distance_gradient_batch(&pts, &mut d, &mut g);
        let mut d2 = std::vec![0.0; 150];
        s.distance_batch(&pts, &mut d2);
        for (i, p) in pts.iter().enumerate() {
            let (di, gi) = s.distance_gradient(p);
            assert!((d[i] - di).abs() < TOLERANCE && (d2[i] - di).abs() < TOLERANCE);
            assert!((g[i] - gi).norm() < TOLERANCE);
        }
    }
}
