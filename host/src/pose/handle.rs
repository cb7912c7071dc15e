//! A mug's handle plane from the observed points themselves.
//!
//! The pose fit places the *learned* handle, and a particular mug's handle is often wider or
//! flatter than that one: the fit's score then has a minimum on either face of the seen handle
//! (MEASUREMENTS issue 6, "Splitting the yaw's double well"). The handle of every mug is
//! symmetric about the plane through the mug's axis and the handle, so the middle of the seen
//! handle's lateral extent lies on that plane whatever its width, as long as the view shows
//! both of its sides' silhouettes: a camera in front of the handle, not beside it.
//! [`handle_plane_offset`] measures that middle in the fit's canonical frame.

/// Height bins of the body's radius profile.
const BINS: usize = 12;
/// How far beyond the body's radius at its height a point must lie to count as the handle's
/// (shape units: about 7 mm on a 0.17 m mug; the handle reaches 22-48 mm beyond the wall).
const HANDLE_MARGIN: f32 = 0.04;
/// Fewest handle points to measure from.
const MIN_POINTS: usize = 20;
/// How far (radians) from the fit's handle direction the seen handle must lie for the fit to
/// have taken the wrong side of the mug.
const FAR_SIDE: f32 = 60.0 * std::f32::consts::PI / 180.0;
/// Share of the lateral coordinates cut at either end (depth noise and stray points).
const TRIM: f32 = 0.02;

/// Degrees to turn the fit's yaw (about the canonical z axis, positive towards +y) so that its
/// handle plane (`y = 0`, the handle along `+x`) passes through the middle of the seen handle's
/// lateral extent, from `canonical` object points (the fit's canonical frame, shape units: the
/// body's axis is `x = y = 0`) and the camera's position in that frame. The handle's points
/// are those beyond the body's radius at their height within 45 deg of `+x`, or, when the
/// densest 45-degree sector of such points lies more than 60 deg from `+x` (the fit took the
/// wrong side of the mug), within 45 deg of that sector. `None` when the view cannot tell:
/// fewer than `MIN_POINTS` handle points, or the camera more than `max_azimuth_deg` from the
/// handle's direction about the axis (beside or behind it, where one side's silhouette is out
/// of view), or a middle more than `max_turn_deg` off the handle's direction.
pub fn handle_plane_offset(
    canonical: &[[f32; 3]],
    camera: &[f32; 3],
    max_azimuth_deg: f32,
    max_turn_deg: f32,
) -> Option<f32> {
    let pts: Vec<[f32; 3]> =
        canonical.iter().copied().filter(|p| p.iter().all(|c| c.is_finite())).collect();
    if pts.len() < MIN_POINTS {
        return None;
    }
    let (lo, hi) = pts
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| (lo.min(p[2]), hi.max(p[2])));
    let span = hi - lo;
    if span.is_nan() || span <= 0.0 {
        return None;
    }
    let bin = |z: f32| (((z - lo) / span * BINS as f32) as usize).min(BINS - 1);
    // The body's radius at each height: the median radius of the bin (the handle is a small
    // share of any height's points).
    let mut radii: Vec<Vec<f32>> = vec![Vec::new(); BINS];
    for p in &pts {
        radii[bin(p[2])].push(p[0].hypot(p[1]));
    }
    let body: Vec<f32> = radii
        .iter_mut()
        .map(|r| {
            r.sort_by(f32::total_cmp);
            r.get(r.len() / 2).copied().unwrap_or(f32::INFINITY)
        })
        .collect();
    // Points beyond the body at any azimuth: the handle's, wherever the fit put it.
    let beyond: Vec<[f32; 3]> = pts
        .iter()
        .copied()
        .filter(|p| p[0].hypot(p[1]) > body[bin(p[2])] + HANDLE_MARGIN)
        .collect();
    // Where the fit put the handle (+x) unless the seen handle lies far from it: then the fit
    // took the wrong side of the mug, and the handle's side is the seen one.
    let phi = match densest_azimuth(&beyond) {
        Some(a) if a.abs() > FAR_SIDE => a,
        _ => 0.0,
    };
    let azimuth = camera[1].atan2(camera[0]) - phi;
    let azimuth = azimuth.sin().atan2(azimuth.cos()).to_degrees();
    if azimuth.is_nan() || azimuth.abs() > max_azimuth_deg {
        return None;
    }
    // In the frame turned by `phi`: the handle's points within 45 deg of +x.
    let (sp, cp) = phi.sin_cos();
    let handle: Vec<[f32; 2]> = beyond
        .iter()
        .map(|p| [p[0] * cp + p[1] * sp, -p[0] * sp + p[1] * cp])
        .filter(|q| q[0] > 0.0 && q[1].abs() < q[0])
        .collect();
    if handle.len() < MIN_POINTS {
        return None;
    }
    let mut lateral: Vec<f32> = handle.iter().map(|q| q[1]).collect();
    lateral.sort_by(f32::total_cmp);
    let cut = ((lateral.len() as f32 * TRIM) as usize).min(lateral.len() / 2 - 1);
    let middle = 0.5 * (lateral[cut] + lateral[lateral.len() - 1 - cut]);
    let reach = handle.iter().map(|q| q[0]).sum::<f32>() / handle.len() as f32;
    let turn = middle.atan2(reach).to_degrees();
    (turn.abs() <= max_turn_deg).then_some(phi.to_degrees() + turn)
}

/// The azimuth (radians) of the densest 45-degree sector of `points` about the z axis, when it
/// holds at least [`MIN_POINTS`].
fn densest_azimuth(points: &[[f32; 3]]) -> Option<f32> {
    const SECTORS: usize = 72;
    const HALF: usize = 4;
    let sector = |p: &[f32; 3]| {
        let a = p[1].atan2(p[0]).rem_euclid(std::f32::consts::TAU);
        ((a / std::f32::consts::TAU * SECTORS as f32) as usize).min(SECTORS - 1)
    };
    let mut count = [0usize; SECTORS];
    for p in points {
        count[sector(p)] += 1;
    }
    let window = |c: usize| {
        (c + SECTORS - HALF..=c + SECTORS + HALF).map(|k| count[k % SECTORS]).sum::<usize>()
    };
    let best = (0..SECTORS).max_by_key(|&c| window(c))?;
    if window(best) < MIN_POINTS {
        return None;
    }
    let in_window = |p: &&[f32; 3]| {
        let d = (sector(p) + SECTORS - best) % SECTORS;
        d <= HALF || d >= SECTORS - HALF
    };
    let (sx, sy) = points.iter().filter(in_window).fold((0.0f32, 0.0f32), |(sx, sy), p| {
        let r = p[0].hypot(p[1]).max(f32::MIN_POSITIVE);
        (sx + p[0] / r, sy + p[1] / r)
    });
    Some(sy.atan2(sx))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A body of radius 0.25 (height -0.3..0.3) seen from `camera`'s side, and a handle of
    /// half-width `w` whose plane is turned `yaw` degrees: points on its outer face at x = 0.4
    /// and on the side facing the camera.
    fn mug_view(yaw: f32, w: f32, camera_azimuth: f32) -> (Vec<[f32; 3]>, [f32; 3]) {
        let mut pts = Vec::new();
        let c = camera_azimuth.to_radians();
        for i in 0..40 {
            let z = -0.3 + 0.6 * i as f32 / 39.0;
            for k in 0..30 {
                let a = c - 1.2 + 2.4 * k as f32 / 29.0;
                pts.push([0.25 * a.cos(), 0.25 * a.sin(), z]);
            }
        }
        let (s, co) = yaw.to_radians().sin_cos();
        let mut handle = |x: f32, y: f32, z: f32| pts.push([x * co - y * s, x * s + y * co, z]);
        for i in 0..10 {
            let z = -0.15 + 0.3 * i as f32 / 9.0;
            for k in 0..7 {
                handle(0.4, -w + 2.0 * w * k as f32 / 6.0, z);
            }
            // The side towards the camera.
            let side = if camera_azimuth >= 0.0 { w } else { -w };
            for k in 0..5 {
                handle(0.3 + 0.1 * k as f32 / 4.0, side, z);
            }
        }
        (pts, [3.0 * c.cos(), 3.0 * c.sin(), 1.0])
    }

    #[test]
    fn the_seen_handles_middle_gives_its_plane_whatever_its_width() {
        for (yaw, w, cam) in [(6.0, 0.03, 20.0), (-7.0, 0.06, -30.0), (0.0, 0.02, 10.0)] {
            let (pts, camera) = mug_view(yaw, w, cam);
            let turn = handle_plane_offset(&pts, &camera, 50.0, 15.0).unwrap();
            assert!((turn - yaw).abs() < 0.5, "yaw {yaw}, width {w}: {turn}");
        }
    }

    #[test]
    fn a_handle_seen_on_the_far_side_turns_the_fit_round() {
        // The fit put the handle (+x) on the side away from the seen one, at 185 deg.
        let (pts, camera) = mug_view(185.0, 0.03, 170.0);
        let turn = handle_plane_offset(&pts, &camera, 120.0, 15.0).unwrap();
        let off = (turn - 185.0).rem_euclid(360.0);
        assert!(off.min(360.0 - off) < 0.5, "{turn}");
        // Near the fit's direction the plain middle is taken (no flip).
        let (pts, camera) = mug_view(10.0, 0.03, 20.0);
        let turn = handle_plane_offset(&pts, &camera, 120.0, 15.0).unwrap();
        assert!((turn - 10.0).abs() < 1.0, "{turn}");
    }

    #[test]
    fn views_that_cannot_tell_give_none() {
        // The camera beside the handle.
        let (pts, camera) = mug_view(5.0, 0.03, 80.0);
        assert_eq!(handle_plane_offset(&pts, &camera, 50.0, 15.0), None);
        // No handle in view.
        let body: Vec<[f32; 3]> = mug_view(0.0, 0.03, 20.0).0.into_iter().take(1200).collect();
        assert_eq!(handle_plane_offset(&body, &[3.0, 0.0, 1.0], 50.0, 15.0), None);
        // Too few points, non-finite points, an empty cloud.
        assert_eq!(handle_plane_offset(&[[f32::NAN; 3]; 30], &[3.0, 0.0, 1.0], 50.0, 15.0), None);
        assert_eq!(handle_plane_offset(&[], &[3.0, 0.0, 1.0], 50.0, 15.0), None);
        assert_eq!(handle_plane_offset(&pts, &[f32::NAN; 3], 50.0, 15.0), None);
    }
}
