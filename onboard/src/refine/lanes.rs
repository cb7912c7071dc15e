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
    /// Each anchor's [`crate::bounds::reach2`] (-1 where there is none), so that a test
    /// costs no square root.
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
            *r = crate::bounds::reach2(d, self.limit, self.lipschitz);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gripper_points::SplitMix64;

    /// An anchor's squared reach proves a point outside exactly where the Lipschitz bound
    /// `s - lambda |p - q| > limit` does (away from rounding's reach of the boundary), and
    /// nothing where there is no anchor or its distance is NaN or within the limit.
    #[test]
    fn an_anchors_reach_is_the_lipschitz_bound() {
        let (limit, lambda) = (0.004f32, 2.0f32);
        let mut rng = SplitMix64::new(11);
        let mut uniform = |lo: f32, hi: f32| lo + (hi - lo) * rng.next_f32();
        let mut anchors = Anchors::none(limit, lambda);
        let never = anchors.reach2_chunk(0).to_array();
        assert!(never.iter().all(|&r| r < 0.0), "no anchor proves nothing: {never:?}");
        let (mut proved, mut tested) = (0, 0);
        for round in 0..2000 {
            let k = round % MAX_GRIPPER_POINTS;
            let q = Vec3::new(uniform(-0.1, 0.1), uniform(-0.1, 0.1), uniform(-0.1, 0.1));
            let s = if round % 97 == 0 { f32::NAN } else { uniform(-0.02, 0.1) };
            anchors.set(k, &q, s);
            let reach2 = anchors.reach2_chunk(k / 4).to_array()[k % 4];
            let p = q + Vec3::new(uniform(-0.05, 0.05), uniform(-0.05, 0.05), uniform(-0.05, 0.05));
            let dist = (p - q).norm();
            let bound = s - lambda * dist - limit;
            let culled = (p - q).norm_squared() < reach2;
            if s.is_nan() || s <= limit {
                assert!(!culled, "round {round}: s = {s} proves nothing");
            } else if bound.abs() > 1e-6 {
                assert_eq!(culled, bound > 0.0, "round {round}: s {s}, |p - q| {dist}");
                tested += 1;
                proved += usize::from(culled);
            }
        }
        // Both sides of the boundary are exercised.
        assert!(proved > 100 && tested - proved > 100, "{proved} of {tested} proved");
    }
}
