//! The gripper points by coordinate, in the four-lane chunks that the evaluation's posing and
//! culling loop reads ([`Lanes`]), and the culling bound's anchors ([`Anchors`]).

use wide::f32x4;

use crate::gripper_points::MAX_GRIPPER_POINTS;
use crate::sdf::Vec3;

/// Points by coordinate: four-lane chunks of the evaluation's posing and culling loop read
/// them so.
#[derive(Debug, Clone)]
pub(super) struct Lanes {
    pub(super) x: [f32; MAX_GRIPPER_POINTS],
    pub(super) y: [f32; MAX_GRIPPER_POINTS],
    pub(super) z: [f32; MAX_GRIPPER_POINTS],
}

impl Lanes {
    pub(super) const ZERO: Lanes = Lanes {
        x: [0.0; MAX_GRIPPER_POINTS],
        y: [0.0; MAX_GRIPPER_POINTS],
        z: [0.0; MAX_GRIPPER_POINTS],
    };

    pub(super) fn of(points: &[Vec3]) -> Lanes {
        let mut lanes = Lanes::ZERO;
        for (k, q) in points.iter().enumerate() {
            lanes.set(k, q);
        }
        lanes
    }

    pub(super) fn set(&mut self, k: usize, q: &Vec3) {
        if let (Some(x), Some(y), Some(z)) =
            (self.x.get_mut(k), self.y.get_mut(k), self.z.get_mut(k))
        {
            (*x, *y, *z) = (q.x, q.y, q.z);
        }
    }

    pub(super) fn get(&self, k: usize) -> Option<Vec3> {
        Some(Vec3::new(*self.x.get(k)?, *self.y.get(k)?, *self.z.get(k)?))
    }

    /// Points `4 c .. 4 c + 4` as lanes `[x, y, z]` (zero beyond the capacity).
    #[inline(always)]
    pub(super) fn chunk(&self, c: usize) -> [f32x4; 3] {
        [lanes4(&self.x, c, 0.0), lanes4(&self.y, c, 0.0), lanes4(&self.z, c, 0.0)]
    }
}

/// Gripper point `k`'s anchor of the culling bound: a point `point[k]` where the field was
/// measured `distance[k]` (NaN: none, the point is evaluated), and the squared radius around
/// it within which that measurement proves the field more than the limit.
#[derive(Debug, Clone)]
pub(super) struct Anchors {
    pub(super) point: Lanes,
    pub(super) distance: [f32; MAX_GRIPPER_POINTS],
    /// `((s - limit) / lipschitz)^2`, or -1 where the anchor proves nothing (none, NaN,
    /// `s <= limit`): the bound `s - lipschitz |p - q| > limit` as `|p - q|^2 < reach2`, so
    /// that a test costs no square root ([`crate::bounds`]' pairs keep the same figure).
    reach2: [f32; MAX_GRIPPER_POINTS],
    limit: f32,
    lipschitz: f32,
}

impl Anchors {
    /// No anchors yet, for bounds above `limit` of a field of gradient norm at most
    /// `lipschitz`.
    pub(super) const fn none(limit: f32, lipschitz: f32) -> Anchors {
        Anchors {
            point: Lanes::ZERO,
            distance: [f32::NAN; MAX_GRIPPER_POINTS],
            reach2: [-1.0; MAX_GRIPPER_POINTS],
            limit,
            lipschitz,
        }
    }

    #[inline]
    pub(super) fn set(&mut self, k: usize, q: &Vec3, d: f32) {
        if let (Some(s), Some(r)) = (self.distance.get_mut(k), self.reach2.get_mut(k)) {
            *s = d;
            let reach = (d - self.limit) / self.lipschitz;
            // NaN and non-positive reaches prove nothing.
            *r = if reach > 0.0 { reach * reach } else { -1.0 };
            self.point.set(k, q);
        }
    }

    #[inline(always)]
    pub(super) fn reach2_chunk(&self, c: usize) -> f32x4 {
        lanes4(&self.reach2, c, -1.0)
    }
}

/// `v[4 c .. 4 c + 4]` as one vector (`fill` beyond the capacity).
#[inline(always)]
pub(super) fn lanes4(v: &[f32; MAX_GRIPPER_POINTS], c: usize, fill: f32) -> f32x4 {
    f32x4::from(v.as_chunks::<4>().0.get(c).copied().unwrap_or([fill; 4]))
}
