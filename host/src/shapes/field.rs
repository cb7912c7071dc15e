//! The signed distance field of a generated shape: a union of swept profiles and tubes.
//!
//! The union is the minimum of the components' fields. That is exact outside the shape and on
//! its surface (the distance to a union is the least distance to its parts). Inside, where two
//! components overlap (the handle's ends buried in the mug wall, the bottle neck sitting in a
//! non-round body, a bowl's foot ring), min(d1, d2) = -max(depth1, depth2) is a lower bound on
//! the true depth: at a point inside both, the nearest surface of the union can be farther
//! than the nearest surface of either part. Within a band of width w of the surface the
//! underestimate is at most (sqrt 2 - 1) w for the right-angle junctions the generators build.
//! A lower bound on |d| keeps the field 1-Lipschitz, so sphere tracing and the mesher's
//! narrow band stay correct.
//!
//! Each component is culled by its bounding box: the distance to a box lower-bounds the distance
//! to what it contains, so a component whose box is farther than the best value so far cannot
//! change the minimum.

use transgrasp_onboard::{Sdf, Vec3};

use super::Part;
use super::profile::Revolved;
use super::tube::Tube;

/// One part of a shape's union.
#[derive(Debug, Clone, PartialEq)]
pub enum Component {
    /// A profile swept around a core (a solid of revolution for the axis).
    Revolved(Revolved),
    /// A tube around a planar curve (the mug handle).
    Tube(Tube),
}

impl Component {
    fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        match self {
            Component::Revolved(r) => r.bounds(),
            Component::Tube(t) => t.bounds(),
        }
    }
}

/// What a field query found at a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldHit {
    /// Signed distance (metres, negative inside).
    pub distance: f32,
    /// Gradient (unit length wherever the field is exact).
    pub gradient: [f32; 3],
    /// Index of the component the value came from.
    pub component: usize,
    /// Part label of the nearest surface feature.
    pub part: Part,
}

/// The field of a shape: a union of components with per-component bounding boxes.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeField {
    components: Vec<(Component, [f32; 3], [f32; 3])>,
    lo: [f32; 3],
    hi: [f32; 3],
}

#[inline]
fn box_distance(p: [f32; 3], lo: [f32; 3], hi: [f32; 3]) -> f32 {
    let mut s = 0.0;
    for k in 0..3 {
        let d = (lo[k] - p[k]).max(p[k] - hi[k]).max(0.0);
        s += d * d;
    }
    s.sqrt()
}

impl ShapeField {
    /// The union of `components` (the first is the main body; at least one is needed for a
    /// meaningful field).
    pub fn new(components: Vec<Component>) -> Self {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let components: Vec<_> = components
            .into_iter()
            .map(|c| {
                let (l, h) = c.bounds();
                for k in 0..3 {
                    lo[k] = lo[k].min(l[k]);
                    hi[k] = hi[k].max(h[k]);
                }
                (c, l, h)
            })
            .collect();
        Self { components, lo, hi }
    }

    /// The components of the union.
    pub fn components(&self) -> impl Iterator<Item = &Component> {
        self.components.iter().map(|(c, _, _)| c)
    }

    /// Bounding box `(min, max)` of the whole shape.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        (self.lo, self.hi)
    }

    /// Bounding box of component `index`.
    pub fn component_bounds(&self, index: usize) -> Option<([f32; 3], [f32; 3])> {
        self.components.get(index).map(|(_, l, h)| (*l, *h))
    }

    /// Distance, gradient, component and part at `p`.
    #[inline]
    pub fn query(&self, p: [f32; 3]) -> FieldHit {
        let mut best = FieldHit {
            distance: f32::INFINITY,
            gradient: [0.0, 0.0, 1.0],
            component: 0,
            part: Part::Body,
        };
        for (i, (c, lo, hi)) in self.components.iter().enumerate() {
            if i > 0 && box_distance(p, *lo, *hi) >= best.distance {
                continue;
            }
            match c {
                Component::Revolved(r) => {
                    let (v, part) = r.query(p);
                    if v[0] < best.distance {
                        best = FieldHit {
                            distance: v[0],
                            gradient: [v[1], v[2], v[3]],
                            component: i,
                            part,
                        };
                    }
                }
                Component::Tube(t) => {
                    let h = t.query(p);
                    if h.distance < best.distance {
                        best = FieldHit {
                            distance: h.distance,
                            gradient: h.gradient,
                            component: i,
                            part: Part::Handle,
                        };
                    }
                }
            }
        }
        best
    }
}

impl Sdf for ShapeField {
    fn distance(&self, p: &Vec3) -> f32 {
        self.query([p.x, p.y, p.z]).distance
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let h = self.query([p.x, p.y, p.z]);
        (h.distance, Vec3::new(h.gradient[0], h.gradient[1], h.gradient[2]))
    }
}
