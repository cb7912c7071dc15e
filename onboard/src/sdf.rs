//! The one field every stage runs on: signed distance and its gradient at a point.
//!
//! Implemented by analytic shapes and meshes (host), by the float decoder (host) and by the
//! quantized decoder (here), so that labelling, transfer, refinement and evaluation run unchanged
//! over any of them. Sign convention: negative inside, positive outside; units are those of the
//! frame the field lives in (metres in the object frame, shape-space units for the networks).

/// The vector type of the geometric API.
pub type Vec3 = nalgebra::Vector3<f32>;

/// A signed distance field with a gradient.
///
/// Only [`Sdf::distance`] and [`Sdf::distance_gradient`] are required; the batched forms exist
/// so that implementations with per-call set-up (a network evaluating a block of points) can
/// amortise it. Batched calls process `min(points.len(), out.len())` points.
pub trait Sdf {
    /// Signed distance at `p`.
    fn distance(&self, p: &Vec3) -> f32;

    /// Signed distance and its gradient at `p`. Where the field is a true distance the gradient
    /// has unit length and points away from the surface (the outward normal on the surface).
    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3);

    /// Signed distances at many points.
    fn distance_batch(&self, points: &[Vec3], out: &mut [f32]) {
        for (p, o) in points.iter().zip(out.iter_mut()) {
            *o = self.distance(p);
        }
    }

    /// Signed distances and gradients at many points.
    fn distance_gradient_batch(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        for ((p, d), g) in points.iter().zip(distances.iter_mut()).zip(gradients.iter_mut()) {
            let (dist, grad) = self.distance_gradient(p);
            *d = dist;
            *g = grad;
        }
    }
}

impl<T: Sdf + ?Sized> Sdf for &T {
    fn distance(&self, p: &Vec3) -> f32 {
        (**self).distance(p)
    }
    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        (**self).distance_gradient(p)
    }
    fn distance_batch(&self, points: &[Vec3], out: &mut [f32]) {
        (**self).distance_batch(points, out)
    }
    fn distance_gradient_batch(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        (**self).distance_gradient_batch(points, distances, gradients)
    }
}

/// A sphere of radius `radius` centred at `center`: the simplest exact field, for tests and
/// examples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    /// Centre.
    pub center: Vec3,
    /// Radius.
    pub radius: f32,
}

impl Sdf for Sphere {
    fn distance(&self, p: &Vec3) -> f32 {
        (p - self.center).norm() - self.radius
    }
    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let d = p - self.center;
        let n = d.norm();
        if n > 0.0 { (n - self.radius, d / n) } else { (-self.radius, Vec3::z()) }
    }
}

/// A field that counts the points it is asked about, distances only and with gradients (the
/// tests' and benches' measure of work); batched queries go to the inner field's batched forms.
#[cfg(any(test, feature = "std"))]
pub struct Counting<S> {
    /// The field asked.
    pub inner: S,
    /// Points asked for a distance only.
    pub values: core::cell::Cell<usize>,
    /// Points asked for a distance and its gradient.
    pub gradients: core::cell::Cell<usize>,
}

#[cfg(any(test, feature = "std"))]
impl<S> Counting<S> {
    /// Counts from zero.
    pub fn new(inner: S) -> Self {
        Counting { inner, values: core::cell::Cell::new(0), gradients: core::cell::Cell::new(0) }
    }

    /// Points asked about, of either kind.
    pub fn points(&self) -> usize {
        self.values.get() + self.gradients.get()
    }
}

#[cfg(any(test, feature = "std"))]
impl<S: Sdf> Sdf for Counting<S> {
    fn distance(&self, p: &Vec3) -> f32 {
        self.values.set(self.values.get() + 1);
        self.inner.distance(p)
    }
    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        self.gradients.set(self.gradients.get() + 1);
        self.inner.distance_gradient(p)
    }
    fn distance_batch(&self, points: &[Vec3], out: &mut [f32]) {
        self.values.set(self.values.get() + points.len().min(out.len()));
        self.inner.distance_batch(points, out)
    }
    fn distance_gradient_batch(&self, points: &[Vec3], d: &mut [f32], g: &mut [Vec3]) {
        self.gradients.set(self.gradients.get() + points.len().min(d.len()).min(g.len()));
        self.inner.distance_gradient_batch(points, d, g)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_is_a_distance_with_unit_gradient() {
        let s = Sphere { center: Vec3::new(0.1, 0.0, 0.0), radius: 0.5 };
        let (d, g) = s.distance_gradient(&Vec3::new(1.1, 0.0, 0.0));
        assert!((d - 0.5).abs() < 1e-6);
        assert!((g - Vec3::x()).norm() < 1e-6);
        let mut out = [0.0; 2];
        s.distance_batch(&[Vec3::new(0.1, 0.0, 0.0), Vec3::new(0.1, 0.5, 0.0)], &mut out);
        assert!((out[0] + 0.5).abs() < 1e-6 && out[1].abs() < 1e-6);
    }
}
