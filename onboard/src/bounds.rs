//! Measured distances of a field as bounds on it elsewhere.
//!
//! A field whose gradient norm is at most `L` that is `s` at `q` is more than `limit` wherever
//! `|p - q| < (s - limit) / L`. The refinement's culling anchors (`refine`) and the palm
//! back-off (`palm`) use such pairs to spare queries; both keep the pairs by coordinate, so
//! that a search over them runs in vector lanes.

use wide::f32x4;

use crate::sdf::Vec3;

/// The squared radius around a point where a field of gradient norm at most `lipschitz`
/// measured `s` is proven more than `limit` (`|p - q|^2 < reach2`, the bound
/// `s - lipschitz |p - q| > limit` without a square root): `((s - limit) / lipschitz)^2`, or
/// -1 where the measurement proves nothing (NaN, `s <= limit`).
#[inline]
pub(crate) fn reach2(s: f32, limit: f32, lipschitz: f32) -> f32 {
    let reach = (s - limit) / lipschitz;
    // NaN and non-positive reaches prove nothing.
    if reach > 0.0 { reach * reach } else { -1.0 }
}

/// Up to `N` measured `(point, distance)` pairs, each with the squared radius within which it
/// proves the field more than `limit` (`s - lipschitz |p - q| > limit`). Beyond `N` pairs the
/// rest are ignored: they only spare queries.
pub(crate) struct KnownDistances<const N: usize> {
    len: usize,
    limit: f32,
    lipschitz: f32,
    x: [f32; N],
    y: [f32; N],
    z: [f32; N],
    d: [f32; N],
    /// `((s - limit) / lipschitz)^2`, or -1 where the pair proves nothing (NaN, `s <= limit`).
    reach2: [f32; N],
}

impl<const N: usize> KnownDistances<N> {
    /// No pairs yet; bounds above `limit` for a field of gradient norm at most `lipschitz`.
    pub(crate) fn new(limit: f32, lipschitz: f32) -> Self {
        let zero = [0.0; N];
        KnownDistances {
            len: 0,
            limit,
            lipschitz,
            x: zero,
            y: zero,
            z: zero,
            d: zero,
            reach2: [-1.0; N],
        }
    }

    /// Adds the pair `(q, s)` (ignored when full).
    pub(crate) fn push(&mut self, q: &Vec3, s: f32) {
        let i = self.len;
        if let (Some(x), Some(y), Some(z), Some(d), Some(r)) = (
            self.x.get_mut(i),
            self.y.get_mut(i),
            self.z.get_mut(i),
            self.d.get_mut(i),
            self.reach2.get_mut(i),
        ) {
            (*x, *y, *z, *d) = (q.x, q.y, q.z, s);
            *r = reach2(s, self.limit, self.lipschitz);
            self.len += 1;
        }
    }

    /// The squared distance from `p` to each lane's point less its squared reach (negative:
    /// the pair proves the field more than the limit at `p`; unused lanes never do). Over
    /// every lane, branch-free, so that it vectorises.
    fn margin(&self, p: &Vec3, lane: (((&f32, &f32), &f32), &f32)) -> f32 {
        let (((&x, &y), &z), &reach2) = lane;
        let (dx, dy, dz) = (p.x - x, p.y - y, p.z - z);
        dx * dx + dy * dy + dz * dz - reach2
    }

    /// True when a pair proves the field more than the limit at `p`: eight pairs at a time,
    /// branch-free within them (they vectorise), stopping at the first eight with a proof
    /// (the palm's face points are proven by the palm's own points, which come first).
    pub(crate) fn proves<'a>(&'a self, p: &Vec3) -> bool {
        const L: usize = 8;
        // The pairs in use, to a whole chunk (the lanes past them never prove).
        let used = (self.len.div_ceil(L) * L).min(N);
        let part = |v: &'a [f32; N]| v.get(..used).unwrap_or(&[]).chunks(L);
        let chunks = part(&self.x).zip(part(&self.y)).zip(part(&self.z));
        for (((x, y), z), r) in chunks.zip(part(&self.reach2)) {
            let lanes = x.iter().zip(y).zip(z).zip(r);
            if lanes.fold(false, |any, lane| any | (self.margin(p, lane) < 0.0)) {
                return true;
            }
        }
        false
    }

    /// The pair that proves the field more than the limit at `p` with the most room (the
    /// largest squared reach less squared distance), if any.
    pub(crate) fn best(&self, p: &Vec3) -> Option<(Vec3, f32)> {
        let mut margins = [0.0f32; N];
        let lanes = self.x.iter().zip(&self.y).zip(&self.z).zip(&self.reach2);
        for (m, lane) in margins.iter_mut().zip(lanes) {
            *m = self.margin(p, lane);
        }
        // The first index of the smallest negative margin: the smallest by four lanes
        // (`minps`' select, `m < l ? m : l`: NaN never wins; a scalar select chain was a third
        // of this function), then its first position (the scalar fold that carried the index
        // was 5% of a refinement). The least negative value is the same in any order.
        let (chunks, rest) = margins.as_chunks::<4>();
        let mut lanes = f32x4::splat(0.0);
        for chunk in chunks {
            lanes = f32x4::from(*chunk).fast_min(lanes);
        }
        let least =
            lanes.to_array().iter().chain(rest).fold(0.0f32, |a, &m| if m < a { m } else { a });
        if least >= 0.0 {
            return None;
        }
        let splat = f32x4::splat(least);
        let first = |(c, chunk): (usize, &[f32; 4])| {
            let bits = f32x4::from(*chunk).simd_eq(splat).to_bitmask();
            (bits != 0).then(|| 4 * c + bits.trailing_zeros() as usize)
        };
        let j = chunks
            .iter()
            .enumerate()
            .find_map(first)
            .or_else(|| rest.iter().position(|&m| m == least).map(|i| 4 * chunks.len() + i))?;
        Some((Vec3::new(*self.x.get(j)?, *self.y.get(j)?, *self.z.get(j)?), *self.d.get(j)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_pair_is_the_first_with_the_most_room() {
        // 41 pairs (a pivot set's size: not a multiple of eight lanes), equal margins
        // included: the answer of a sequential first-minimum search.
        let mut rng = crate::gripper_points::SplitMix64::new(3);
        for round in 0..300 {
            let mut k = KnownDistances::<41>::new(0.0, 2.0);
            let mut pairs = std::vec::Vec::new();
            // Points on a coarse grid and few distinct distances: equal margins happen.
            let mut grid = || (rng.next_f32() * 4.0).floor() * 0.25;
            for _ in 0..(round % 41 + 1) {
                let q = Vec3::new(grid(), grid(), 0.0);
                let s = grid();
                k.push(&q, s);
                pairs.push((q, s));
            }
            let p = Vec3::new(grid(), grid(), 0.0);
            let (mut want, mut best) = (None, 0.0f32);
            for &(q, s) in &pairs {
                let reach = s / 2.0;
                let r2 = if reach > 0.0 { reach * reach } else { -1.0 };
                let (dx, dy, dz) = (p.x - q.x, p.y - q.y, p.z - q.z);
                let m = dx * dx + dy * dy + dz * dz - r2;
                if m < best {
                    (best, want) = (m, Some((q, s)));
                }
            }
            assert_eq!(k.best(&p), want, "round {round}");
        }
        let k = KnownDistances::<4>::new(0.0, 1.0);
        assert_eq!(k.best(&Vec3::new(f32::NAN, 0.0, 0.0)), None);
    }

    #[test]
    fn a_pair_proves_the_field_within_its_reach_and_nothing_beyond() {
        // 0.3 at the origin, Lipschitz 2, limit 0.1: proves the field > 0.1 within 0.1.
        let mut k = KnownDistances::<4>::new(0.1, 2.0);
        k.push(&Vec3::zeros(), 0.3);
        assert!(k.proves(&Vec3::new(0.099, 0.0, 0.0)));
        assert!(!k.proves(&Vec3::new(0.101, 0.0, 0.0)));
        // A second pair with more room at the query point is the best.
        k.push(&Vec3::new(0.2, 0.0, 0.0), 0.5);
        assert_eq!(k.best(&Vec3::new(0.15, 0.0, 0.0)), Some((Vec3::new(0.2, 0.0, 0.0), 0.5)));
        assert_eq!(k.best(&Vec3::new(1.0, 0.0, 0.0)), None);
        // NaN and too-small distances prove nothing; beyond the capacity pairs are ignored.
        let mut k = KnownDistances::<2>::new(0.0, 1.0);
        k.push(&Vec3::zeros(), f32::NAN);
        k.push(&Vec3::zeros(), -0.1);
        k.push(&Vec3::zeros(), 1.0);
        assert!(!k.proves(&Vec3::zeros()));
        assert_eq!(k.best(&Vec3::zeros()), None);
    }
}
