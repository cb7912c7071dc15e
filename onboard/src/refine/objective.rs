//! The refinement objective of one grasp ([`GraspObjective`]): the gripper points posed by
//! Algorithm 2 and culled, the losses and their analytic gradients, the culling's anchors and
//! the palm's back-off; and Adam over it ([`refine_objective`]).

use super::lanes::{Anchors, Lanes};
use super::*;

/// The refinement objective of one grasp: its losses and their analytic gradient as functions
/// of the offsets. Public so that hosts can inspect losses and tests can check gradients.
#[derive(Debug, Clone)]
pub struct GraspObjective<'a, S: ?Sized> {
    sdf: &'a S,
    config: RefineConfig,
    culling: Culling,
    initial: GraspPoints,
    points: GripperPoints<MAX_GRIPPER_POINTS>,
    /// `points` by coordinate (zero beyond them), for the posing and culling in lanes.
    lanes: Lanes,
    /// The culling bound's measured pairs, one per gripper point.
    pub(super) anchors: Anchors,
}

impl<'a, S: Sdf + ?Sized> GraspObjective<'a, S> {
    /// The objective of `initial`, with gripper points sampled at the initial width plus the
    /// margin (from `config.seed`) and [`Culling::DEFAULT`].
    pub fn new(
        sdf: &'a S,
        gripper: &GripperGeometry,
        initial: &GraspPoints,
        config: &RefineConfig,
    ) -> Result<Self, RefineError> {
        Self::with_culling(sdf, gripper, initial, config, Culling::DEFAULT)
    }

    /// [`GraspObjective::new`] with a chosen [`Culling`]. With culling on, this evaluates the
    /// field's distance at every gripper point once (the anchors).
    pub fn with_culling(
        sdf: &'a S,
        gripper: &GripperGeometry,
        initial: &GraspPoints,
        config: &RefineConfig,
        culling: Culling,
    ) -> Result<Self, RefineError> {
        config.validate()?;
        culling.validate()?;
        gripper.validate().map_err(RefineError::Gripper)?;
        let sample = SurfaceSample::new(gripper, config.point_counts, config.seed)
            .map_err(RefineError::Points)?;
        Self::with_sample(sdf, gripper, initial, config, culling, &sample)
    }

    /// [`GraspObjective::with_culling`] with the gripper points of `sample` (drawn for
    /// `gripper` from `config`'s counts and seed: a batch draws them once), placed at this
    /// grasp's opening.
    pub(super) fn with_sample(
        sdf: &'a S,
        gripper: &GripperGeometry,
        initial: &GraspPoints,
        config: &RefineConfig,
        culling: Culling,
        sample: &SurfaceSample<MAX_GRIPPER_POINTS>,
    ) -> Result<Self, RefineError> {
        let opening = Self::opening(gripper, initial, config);
        let points = sample.place(gripper, opening).map_err(RefineError::Points)?;
        let mut objective = GraspObjective {
            sdf,
            config: *config,
            culling,
            initial: *initial,
            lanes: Lanes::of(points.points()),
            points,
            anchors: Anchors::none(config.collision_margin, culling.lipschitz()),
        };
        objective.set_anchors();
        Ok(objective)
    }

    /// Sets the anchors of the culling bound at the initial pose; leaves them NaN (every point
    /// evaluated) without culling or for an initial grasp without a pose.
    ///
    /// Every [`ANCHOR_PIVOT_STRIDE`]-th gripper point (a *pivot*) is measured first; another
    /// point that a pivot's distance already proves outside (`s_j - lambda |q_k - q_j| > 0`)
    /// takes that pivot's pair as its anchor (the one with the most slack: any measured pair
    /// bounds the field everywhere), and only the rest are measured. Exact like the culling
    /// itself; most of the 150 points lie centimetres from the object, so two batches measure
    /// a fraction of them.
    fn set_anchors(&mut self) {
        self.anchors = Anchors::none(self.config.collision_margin, self.culling.lipschitz());
        let Culling::Lipschitz { constant } = self.culling else { return };
        if !self.initial.is_finite() {
            return;
        }
        let Ok(frame) = Algorithm2::new(&self.initial) else { return };
        let pose = frame.pose(self.initial.depth);
        let n = self.points.len();
        let mut posed = [Vec3::zeros(); MAX_GRIPPER_POINTS];
        for (a, q) in posed.iter_mut().zip(self.points.points()) {
            *a = pose.transform_point(q);
        }
        let mut batch = [Vec3::zeros(); MAX_GRIPPER_POINTS];
        let mut which = [0usize; MAX_GRIPPER_POINTS];
        let mut measured = [0.0f32; MAX_GRIPPER_POINTS];
        // The pivots.
        let mut m = 0;
        for ((k, q), (b, w)) in posed
            .iter()
            .enumerate()
            .take(n)
            .step_by(ANCHOR_PIVOT_STRIDE)
            .zip(batch.iter_mut().zip(which.iter_mut()))
        {
            (*b, *w) = (*q, k);
            m += 1;
        }
        self.measure_anchors(&batch, &which, &mut measured, m);
        // Pairs that prove a point outside (the field > 0).
        let mut pivots = KnownDistances::<MAX_PIVOTS>::new(self.config.collision_margin, constant);
        for (q, &d) in batch.iter().zip(&measured).take(m) {
            pivots.push(q, d);
        }
        // The others: anchored to a pivot that proves them outside, else measured.
        let mut rest = 0;
        for k in (0..n).filter(|k| k % ANCHOR_PIVOT_STRIDE != 0) {
            let Some(&q) = posed.get(k) else { continue };
            match pivots.best(&q) {
                Some((p, d)) => self.anchors.set(k, &p, d),
                None => {
                    if let (Some(b), Some(w)) = (batch.get_mut(rest), which.get_mut(rest)) {
                        (*b, *w) = (q, k);
                        rest += 1;
                    }
                }
            }
        }
        self.measure_anchors(&batch, &which, &mut measured, rest);
    }

    /// Measures the first `m` points of `batch` and makes them the anchors of the gripper
    /// points `which`.
    fn measure_anchors(
        &mut self,
        batch: &[Vec3; MAX_GRIPPER_POINTS],
        which: &[usize; MAX_GRIPPER_POINTS],
        measured: &mut [f32; MAX_GRIPPER_POINTS],
        m: usize,
    ) {
        let (Some(pts), Some(out)) = (batch.get(..m), measured.get_mut(..m)) else { return };
        self.sdf.distance_batch(pts, out);
        for ((&k, q), &d) in which.iter().zip(pts).zip(out.iter()) {
            self.anchors.set(k, q, d);
        }
    }

    pub(super) fn opening(
        gripper: &GripperGeometry,
        initial: &GraspPoints,
        config: &RefineConfig,
    ) -> f32 {
        let width = initial.width();
        let width = if width.is_finite() { width } else { gripper.stroke };
        // At least the opening the gripper approaches with (the execution's), so that
        // refinement clears the fingers where they will be, not where they close to.
        gripper.clamp_opening(width + config.opening_margin).max(gripper.approach_opening(width))
    }

    /// Resamples the gripper points from `seed` (same opening), and their anchors.
    fn resample(&mut self, gripper: &GripperGeometry, seed: u64) -> Result<(), RefineError> {
        let opening = Self::opening(gripper, &self.initial, &self.config);
        self.points = GripperPoints::sample(gripper, opening, self.config.point_counts, seed)
            .map_err(RefineError::Points)?;
        self.lanes = Lanes::of(self.points.points());
        self.set_anchors();
        Ok(())
    }

    /// The gripper points in use (gripper frame).
    pub fn gripper_points(&self) -> &GripperPoints<MAX_GRIPPER_POINTS> {
        &self.points
    }

    /// The culling in use.
    pub fn culling(&self) -> Culling {
        self.culling
    }

    /// Gripper points `4 c .. 4 c + 4` posed by `pose` (lanes `[x, y, z]`; per coordinate
    /// `((r0 qx + r1 qy) + r2 qz) + t`, [`GraspPose::transform_point`]'s operations: the same
    /// bits), and a mask of those the culling bound cannot prove outside the object (bit `l`
    /// for point `4 c + l`: not `s0 - lambda |p - q0| > margin` for its anchor `(q0, s0)`,
    /// tested as `|p - q0|^2 < ((s0 - margin) / lambda)^2`). Points beyond the sample are in
    /// no mask.
    fn pose_and_cull(&self, pose: &GraspPose, c: usize) -> ([f32x4; 3], u32) {
        let [qx, qy, qz] = self.lanes.chunk(c);
        let (r, t) = (&pose.rotation, &pose.translation);
        let row = |[r0, r1, r2]: [f32; 3], t: f32| {
            let s = f32x4::splat;
            ((s(r0) * qx + s(r1) * qy) + s(r2) * qz) + s(t)
        };
        let posed = [
            row([r.m11, r.m12, r.m13], t.x),
            row([r.m21, r.m22, r.m23], t.y),
            row([r.m31, r.m32, r.m33], t.z),
        ];
        let n = self.points.len();
        let valid = if 4 * c + 4 <= n { 0b1111 } else { (1u32 << n.saturating_sub(4 * c)) - 1 };
        if self.culling == Culling::Off {
            return (posed, valid);
        }
        let [ax, ay, az] = self.anchors.point.chunk(c);
        let [px, py, pz] = posed;
        let (dx, dy, dz) = (px - ax, py - ay, pz - az);
        // Within the anchor's reach (-1 without one; a NaN distance compares false): the
        // point is evaluated otherwise.
        let outside = ((dx * dx + dy * dy) + dz * dz).simd_lt(self.anchors.reach2_chunk(c));
        (posed, !outside.to_bitmask() & valid)
    }

    /// Losses at the offsets `params`; with `gradient`, also writes `dL/dparams` into it.
    pub fn evaluate(
        &self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
    ) -> Result<LossTerms, InvalidReason> {
        self.evaluate_at(params, gradient, &mut Scratch::new())
    }

    /// [`GraspObjective::evaluate`], then the gripper points it evaluated become the culling
    /// bound's anchors (their distances where they are now). A refinement moves each point by
    /// a millimetre or so per step, so the bound from the last evaluated state rules out far
    /// more points than the one from the initial state; it is as exact (the same
    /// [`Culling::Lipschitz`] constant, measured distances), so the losses do not change.
    pub fn evaluate_and_reanchor(
        &mut self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
    ) -> Result<LossTerms, InvalidReason> {
        self.evaluate_and_reanchor_with(params, gradient, &mut Scratch::new())
    }

    /// [`GraspObjective::evaluate_and_reanchor`] in `scratch`'s buffers (a refinement passes
    /// the same ones to each of its evaluations).
    pub(super) fn evaluate_and_reanchor_with(
        &mut self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
        scratch: &mut Scratch,
    ) -> Result<LossTerms, InvalidReason> {
        let terms = self.evaluate_at(params, gradient, scratch)?;
        if self.culling != Culling::Off {
            let posed = scratch.query.get(CONTACTS..scratch.n).unwrap_or(&[]);
            let measured = scratch.dist.get(CONTACTS..scratch.n).unwrap_or(&[]);
            for ((&k, q), &d) in scratch.which.iter().zip(posed).zip(measured) {
                self.anchors.set(k, q, d);
            }
        }
        Ok(terms)
    }

    fn evaluate_at(
        &self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
        scratch: &mut Scratch,
    ) -> Result<LossTerms, InvalidReason> {
        scratch.n = 0;
        if params.iter().any(|p| !p.is_finite()) {
            return Err(InvalidReason::NonFiniteGrasp);
        }
        let g = apply_offsets(&self.initial, params);
        if !g.is_finite() {
            return Err(InvalidReason::NonFiniteGrasp);
        }
        let frame = Algorithm2::new(&g).map_err(|_| InvalidReason::Degenerate)?;
        let pose = frame.pose(g.depth);
        let want_hessian =
            gradient.is_some() && self.config.normal_derivative != NormalDerivative::ConstantNormal;

        // One batch: p1, p2, the gripper points the culling bound cannot rule out.
        let Scratch { query, dist, grad, which, n: filled, batch } = scratch;
        let mut n = 0usize;
        let mut push = |q: Vec3, n: &mut usize| {
            if let Some(slot) = query.get_mut(*n) {
                *slot = q;
                *n += 1;
            }
        };
        push(g.p1, &mut n);
        push(g.p2, &mut n);
        // `CONTACTS` (both pushes land: the buffers hold `MAX_QUERY_POINTS`).
        let gripper_start = n;
        for c in 0..self.points.len().div_ceil(4).min(MAX_GRIPPER_POINTS / 4) {
            let ([px, py, pz], mask) = self.pose_and_cull(&pose, c);
            let (px, py, pz) = (px.to_array(), py.to_array(), pz.to_array());
            // Branch-free compaction: every lane is written at the next free slot, which
            // advances only past the lanes the bound cannot rule out (a loop over the mask's
            // bits mispredicted its unpredictable trip count). A slot is never past its lane
            // (`n - gripper_start <= 4 c + l`), so every write lands.
            for (l, ((&x, &y), &z)) in px.iter().zip(&py).zip(&pz).enumerate() {
                if let (Some(w), Some(slot)) = (which.get_mut(n - gripper_start), query.get_mut(n))
                {
                    *w = 4 * c + l;
                    *slot = Vec3::new(x, y, z);
                }
                n += (mask >> l) as usize & 1;
            }
        }
        let (Some(qs), Some(ds), Some(gs)) = (query.get(..n), dist.get_mut(..n), grad.get_mut(..n))
        else {
            return Err(InvalidReason::NonFiniteField);
        };
        // The buffers hold the last evaluation's values: what the field calls below do not
        // write reads as zero, as in fresh buffers.
        ds.fill(0.0);
        gs.fill(Vec3::zeros());
        *filled = n;
        // The contacts need their normals; the gripper points their distances, and their
        // gradients only where they are inside (L_collision's gradient is zero outside), so
        // the gradient pass (twice a distance's cost) runs on the penetrating points alone.
        let (contacts, points) = qs.split_at(gripper_start.min(qs.len()));
        let (contact_d, point_d) = ds.split_at_mut(gripper_start.min(ds.len()));
        let (contact_g, point_g) = gs.split_at_mut(gripper_start.min(gs.len()));
        self.sdf.distance_batch(points, point_d);
        let margin = self.config.collision_margin;
        let inside = if gradient.is_some() { Some((point_g, margin)) } else { None };
        contacts_and_inside(
            self.sdf, batch, contacts, contact_d, contact_g, points, point_d, inside,
        );
        // Folded without branches, so that the test runs in lanes.
        let finite = ds.iter().fold(true, |ok, d| ok & d.is_finite());
        if !gs.iter().fold(finite, |ok, g| ok & finite3(g)) {
            return Err(InvalidReason::NonFiniteField);
        }
        let at = |i: usize| {
            (dist.get(i).copied().unwrap_or(0.0), grad.get(i).copied().unwrap_or_else(Vec3::zeros))
        };

        // L_anti.
        let (s1, g1) = at(0);
        let (s2, g2) = at(1);
        let (g1n, g2n) = (g1.norm(), g2.norm());
        if !(g1n > MIN_GRADIENT_NORM && g2n > MIN_GRADIENT_NORM) {
            return Err(InvalidReason::ZeroGradient);
        }
        let n1 = g1 / g1n;
        let n2 = g2 / g2n;
        let a = g.p1 - g.p2;
        let len = frame.width;
        let u = a / len;
        let w = n1 - n2;
        let anti = 2.0 - w.dot(&u);
        // L_touch.
        let touch = s1.abs() + s2.abs();
        // L_collision.
        let count = self.points.len();
        let inv_count = match self.config.collision_reduction {
            CollisionReduction::Mean if count > 0 => 1.0 / count as f32,
            CollisionReduction::Mean => 0.0,
            CollisionReduction::Sum => 1.0,
        };
        let mut collision = 0.0f32;
        for i in gripper_start..n {
            let (s, _) = at(i);
            if s < margin {
                collision += margin - s;
            }
        }
        collision *= inv_count;
        // L_reg.
        let dp1 = vec_at(params, 0);
        let dp2 = vec_at(params, 3);
        let dd = params.get(6).copied().unwrap_or(0.0);
        let dv = vec_at(params, 7);
        let reg = match self.config.reg_norm {
            RegNorm::Euclidean => dp1.norm() + dp2.norm() + dd.abs() + dv.norm(),
            RegNorm::Squared => {
                dp1.norm_squared() + dp2.norm_squared() + dd * dd + dv.norm_squared()
            }
        };

        let wts = &self.config.weights;
        let total = wts.anti * anti + wts.collision * collision + wts.touch * touch + wts.reg * reg;
        let terms = LossTerms { anti, touch, collision, reg, total };
        if !total.is_finite() {
            return Err(InvalidReason::NonFiniteField);
        }

        let Some(out) = gradient else {
            return Ok(terms);
        };

        // dL_anti / dp: through u = unit(p1 - p2) ...
        let pu_w = (w - u * u.dot(&w)) / len;
        let mut gp1 = -pu_w * wts.anti;
        let mut gp2 = pu_w * wts.anti;
        // ... and through the normals (Hessian option): dn/dp^T u = H (u - n (n . u)) / |grad|.
        if want_hessian {
            let t1 = u - n1 * n1.dot(&u);
            let t2 = u - n2 * n2.dot(&u);
            let [h1t1, h2t2] = self.hessian_products(&[(g.p1, t1, g1), (g.p2, t2, g2)])?;
            gp1 -= h1t1 * (wts.anti / g1n);
            gp2 += h2t2 * (wts.anti / g2n);
        }
        // dL_touch / dp.
        gp1 += g1 * (sign_or_zero(s1) * wts.touch);
        gp2 += g2 * (sign_or_zero(s2) * wts.touch);

        // dL_collision: upstream gradients on R's columns, the mid-point and the depth.
        let mut gx = Vec3::zeros();
        let mut gy = Vec3::zeros();
        let mut gz = Vec3::zeros();
        let mut gm = Vec3::zeros();
        for (slot, &k) in which.iter().enumerate().take(n - gripper_start) {
            let (s, gq) = at(gripper_start + slot);
            let Some(c) = self.points.points().get(k) else { continue };
            if s < margin {
                let dq = gq * (-inv_count * wts.collision);
                gx += dq * c.x;
                gy += dq * c.y;
                gz += dq * (c.z - g.depth);
                gm += dq;
            }
        }
        let g_depth_coll = -frame.z.dot(&gm);
        // Back through Algorithm 2: z = x cross y, x = unit(c), c = y cross v, y = unit(p2 - p1).
        gx += frame.y.cross(&gz);
        gy += gz.cross(&frame.x);
        let gc = (gx - frame.x * frame.x.dot(&gx)) / frame.cross_norm;
        gy += g.approach.cross(&gc);
        let gv = gc.cross(&frame.y);
        let ga = (gy - frame.y * frame.y.dot(&gy)) / len;
        gp2 += ga + gm * 0.5;
        gp1 += -ga + gm * 0.5;

        // dL_reg (Euclidean: subgradient 0 at 0).
        let (r1, r2, rd, rv) = match self.config.reg_norm {
            RegNorm::Euclidean => {
                (unit_or_zero(&dp1), unit_or_zero(&dp2), sign_or_zero(dd), unit_or_zero(&dv))
            }
            RegNorm::Squared => (dp1 * 2.0, dp2 * 2.0, 2.0 * dd, dv * 2.0),
        };
        gp1 += r1 * wts.reg;
        gp2 += r2 * wts.reg;
        let g_depth = g_depth_coll + rd * wts.reg;
        let gv = gv + rv * wts.reg;

        set_vec(out, 0, &gp1);
        set_vec(out, 3, &gp2);
        if let Some(slot) = out.get_mut(6) {
            *slot = g_depth;
        }
        set_vec(out, 7, &gv);
        if out.iter().any(|x| !x.is_finite()) {
            return Err(InvalidReason::NonFiniteField);
        }
        Ok(terms)
    }

    /// `H(p) t` for two `(p, t, grad(p))` triples by differences of the gradient along `t`, in
    /// one batch: central ([`HESSIAN_PROBES`] points) or forward from the given gradient (half
    /// as many), by [`RefineConfig::normal_derivative`] (`t = 0` gives 0).
    fn hessian_products(&self, at: &[(Vec3, Vec3, Vec3); 2]) -> Result<[Vec3; 2], InvalidReason> {
        let h = self.config.hessian_step;
        let central = self.config.normal_derivative == NormalDerivative::FiniteDifferenceHessian;
        // Per contact: `p + h t^`, and for the central difference `p - h t^` after it.
        let signs: &[f32] = if central { &[1.0, -1.0] } else { &[1.0] };
        let per_point = signs.len();
        let mut probes = [Vec3::zeros(); HESSIAN_PROBES];
        let mut lengths = [0.0f32; 2];
        for ((pair, (p, t, _)), len) in
            probes.chunks_exact_mut(per_point).zip(at).zip(lengths.iter_mut())
        {
            *len = t.norm();
            let dir = if *len > 0.0 { t / *len } else { Vec3::zeros() };
            for (probe, sign) in pair.iter_mut().zip(signs) {
                *probe = p + dir * (sign * h);
            }
        }
        let n = 2 * per_point;
        let mut dist = [0.0f32; HESSIAN_PROBES];
        let mut grad = [Vec3::zeros(); HESSIAN_PROBES];
        let (Some(pr), Some(d), Some(gr)) = (probes.get(..n), dist.get_mut(..n), grad.get_mut(..n))
        else {
            return Err(InvalidReason::NonFiniteField);
        };
        self.sdf.distance_gradient_batch(pr, d, gr);
        if gr.iter().any(|g| !finite3(g)) {
            return Err(InvalidReason::NonFiniteField);
        }
        let mut products = [Vec3::zeros(); 2];
        let pairs = gr.chunks_exact(per_point).zip(at).zip(lengths);
        for (prod, ((probed, (_, _, g0)), len)) in products.iter_mut().zip(pairs) {
            *prod = match probed {
                [plus, minus] => (plus - minus) * (len / (2.0 * h)),
                [plus] => (plus - g0) * (len / h),
                _ => Vec3::zeros(),
            };
        }
        Ok(products)
    }
}

/// Capacity of the pivots of `GraspObjective::set_anchors`.
const MAX_PIVOTS: usize = MAX_GRIPPER_POINTS / ANCHOR_PIVOT_STRIDE + 1;

/// The contacts `p1`, `p2`: the first queries of an evaluation's batch.
const CONTACTS: usize = 2;

// The posing and culling loop reads the gripper points in whole chunks of four.
const _: () = assert!(MAX_GRIPPER_POINTS.is_multiple_of(4));

/// The buffers of an evaluation, which a refinement reuses across its evaluations (filling
/// some 12 KB of fresh arrays each time was 3% of a refinement): the query batch (`p1`, `p2`,
/// then the gripper points the culling bound cannot rule out), its distances and gradients,
/// the gripper point of each slot after the contacts, and the gradient batch.
pub(super) struct Scratch {
    query: [Vec3; MAX_QUERY_POINTS],
    dist: [f32; MAX_QUERY_POINTS],
    grad: [Vec3; MAX_QUERY_POINTS],
    which: [usize; MAX_GRIPPER_POINTS],
    /// Queries in the batch of the last evaluation that reached the field.
    pub(super) n: usize,
    batch: GradientBatch,
}

impl Scratch {
    pub(super) fn new() -> Self {
        Scratch {
            query: [Vec3::zeros(); MAX_QUERY_POINTS],
            dist: [0.0; MAX_QUERY_POINTS],
            grad: [Vec3::zeros(); MAX_QUERY_POINTS],
            which: [0; MAX_GRIPPER_POINTS],
            n: 0,
            batch: GradientBatch {
                query: [Vec3::zeros(); MAX_QUERY_POINTS],
                slot: [usize::MAX; MAX_QUERY_POINTS],
                d: [0.0; MAX_QUERY_POINTS],
                g: [Vec3::zeros(); MAX_QUERY_POINTS],
            },
        }
    }
}

/// [`contacts_and_inside`]'s batch: its points, the gripper slot of each after the contacts,
/// their distances and gradients.
struct GradientBatch {
    query: [Vec3; MAX_QUERY_POINTS],
    slot: [usize; MAX_QUERY_POINTS],
    d: [f32; MAX_QUERY_POINTS],
    g: [Vec3; MAX_QUERY_POINTS],
}

/// One gradient batch (so that its blocks are full): distances and gradients at the
/// `contacts`, and, with `inside_gradients` `(out, margin)`, the gradients of the gripper points
/// whose distance (in `distances`) is below `margin`; the other gripper points keep theirs,
/// and the gripper points' distances stay those given, so that the loss and its gradient count
/// the same points.
#[allow(clippy::too_many_arguments)]
fn contacts_and_inside<S: Sdf + ?Sized>(
    sdf: &S,
    batch: &mut GradientBatch,
    contacts: &[Vec3],
    contact_d: &mut [f32],
    contact_g: &mut [Vec3],
    points: &[Vec3],
    distances: &[f32],
    inside_gradients: Option<(&mut [Vec3], f32)>,
) {
    let GradientBatch { query, slot, d, g } = batch;
    let mut m = 0usize;
    let mut push = |q: Vec3, s: usize, m: &mut usize| {
        if let (Some(dst), Some(ds)) = (query.get_mut(*m), slot.get_mut(*m)) {
            *dst = q;
            *ds = s;
            *m += 1;
        }
    };
    for c in contacts {
        push(*c, usize::MAX, &mut m);
    }
    let first_point = m;
    if let Some(margin) = inside_gradients.as_ref().map(|(_, m)| *m) {
        for (i, (p, d)) in points.iter().zip(distances).enumerate() {
            if *d < margin {
                push(*p, i, &mut m);
            }
        }
    }
    let (Some(q), Some(dm), Some(gm)) = (query.get(..m), d.get_mut(..m), g.get_mut(..m)) else {
        return;
    };
    // Zero, as in fresh buffers, what the field call might not write.
    dm.fill(0.0);
    gm.fill(Vec3::zeros());
    sdf.distance_gradient_batch(q, dm, gm);
    for (((cd, cg), dv), gv) in contact_d.iter_mut().zip(contact_g.iter_mut()).zip(&*dm).zip(&*gm) {
        (*cd, *cg) = (*dv, *gv);
    }
    if let Some((out, _)) = inside_gradients {
        for (&i, gv) in slot.iter().zip(gm.iter()).take(m).skip(first_point) {
            if let Some(o) = out.get_mut(i) {
                *o = *gv;
            }
        }
    }
}

/// Adam on `objective` (made for `gripper`), from its initial grasp with its configuration;
/// the kept state and its result.
pub(super) fn refine_objective<S: Sdf + ?Sized>(
    mut objective: GraspObjective<'_, S>,
    gripper: &GripperGeometry,
) -> Result<RefinedGrasp, RefineError> {
    // Copies: the objective is borrowed mutably below.
    let (initial, config) = (objective.initial, objective.config);
    let (initial, config) = (&initial, &config);
    let mut result = RefinedGrasp { grasp: *initial, ..RefinedGrasp::default() };
    let mut params = [0.0f32; PARAMS];
    let mut m = [0.0f32; PARAMS];
    let mut v = [0.0f32; PARAMS];
    let mut grad = [0.0f32; PARAMS];
    // The kept state: the lowest loss among the states the hand can open round (width within
    // the stroke), any state only when none is (the grasp is then as wide as it came).
    let mut best: Option<([f32; PARAMS], LossTerms, u32, bool)> = None;
    let (b1, b2) = (config.beta1, config.beta2);
    let (mut b1t, mut b2t) = (1.0f32, 1.0f32);
    let mut scratch = Scratch::new();
    for step in 0..=config.steps {
        if step > 0 && config.point_schedule == PointSchedule::ResampleEveryStep {
            objective.resample(gripper, step_seed(config.seed, step))?;
        }
        let last = step == config.steps;
        let evaluated = objective.evaluate_and_reanchor_with(
            &params,
            if last { None } else { Some(&mut grad) },
            &mut scratch,
        );
        let loss = match evaluated {
            Ok(loss) => loss,
            Err(reason) => {
                if step == 0 {
                    result.status = GraspStatus::Invalid(reason);
                    return Ok(result);
                }
                break;
            }
        };
        if step == 0 {
            result.initial_loss = loss;
        }
        let fits = apply_offsets(initial, &params).width() <= gripper.stroke;
        if best.as_ref().is_none_or(|&(_, b, _, b_fits)| {
            (fits && !b_fits) || (fits == b_fits && loss.total < b.total)
        }) {
            best = Some((params, loss, step, fits));
        }
        if last {
            break;
        }
        b1t *= b1;
        b2t *= b2;
        for (((p, mi), vi), gi) in
            params.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(grad.iter())
        {
            *mi = b1 * *mi + (1.0 - b1) * gi;
            *vi = b2 * *vi + (1.0 - b2) * gi * gi;
            let m_hat = *mi / (1.0 - b1t);
            let v_hat = *vi / (1.0 - b2t);
            *p -= config.learning_rate * m_hat / (libm::sqrtf(v_hat) + config.epsilon);
        }
    }
    if let Some((mut p, mut loss, step, _)) = best {
        let mut g = apply_offsets(initial, &p);
        // The anchors (every gripper point's last measured distance) clear most of the palm's
        // face without a query.
        let n = objective.points.len();
        let mut known = [Vec3::zeros(); MAX_GRIPPER_POINTS];
        for (k, q) in known.iter_mut().enumerate().take(n) {
            *q = objective.anchors.point.get(k).unwrap_or_else(Vec3::zeros);
        }
        let known_points = known.get(..n).unwrap_or(&[]);
        let known_distances = objective.anchors.distance.get(..n).unwrap_or(&[]);
        if crate::palm::clear_palm_known(
            objective.sdf,
            gripper,
            &mut g,
            config.palm_trigger,
            config.palm_clearance,
            known_points,
            known_distances,
        ) {
            if let Some(depth) = p.get_mut(6) {
                *depth = g.depth - initial.depth;
            }
            if let Ok(backed_off) = objective.evaluate_and_reanchor_with(&p, None, &mut scratch) {
                loss = backed_off;
            }
        }
        result.grasp = g;
        result.pose = g.to_pose().ok();
        result.loss = loss;
        result.best_step = step;
        result.status = if result.pose.is_some() {
            GraspStatus::Refined
        } else {
            GraspStatus::Invalid(InvalidReason::Degenerate)
        };
    }
    Ok(result)
}
