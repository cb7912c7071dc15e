//! Pose and scale of an object from a segmented partial cloud in the camera frame, by analysis
//! by synthesis against a shape prior's SDF.
//!
//! The object pose maps the object frame (z up, metres) to the camera frame:
//! `p_cam = R p_obj + t`; shape space is `x = R^T (p_cam - t) / s` with `s` the object's size
//! (its bounding-box diagonal).
//!
//! # Method
//! 1. **Upright prior.** With a gravity direction (given, or the normal of a RANSAC table plane,
//!    [`plane`]) the object's z axis is the camera-frame up and only the yaw is unknown;
//!    without one, the up axis is searched over a Fibonacci sphere of directions (full SO(3)).
//! 2. **Hypotheses.** For every up direction, [`PoseOptions::yaw_hypotheses`] yaws (the mug's
//!    handle makes the yaw matter), each with an initial translation (the visible surface's
//!    centre pushed back along the view ray) and scale (the cloud's extent along and across
//!    the up axis). Each is scored by the robust mean |SDF| of a subsample at the prior's mean
//!    code; the best [`PoseOptions::prealign_hypotheses`] get a short pose fit on that
//!    subsample, the encoder's code of their own canonicalised cloud, and are ranked again by
//!    the SDF cost at that code plus the free-space cost ([`freespace`]: the model's
//!    camera-facing surface must fall inside the observed silhouette, which is what tells a
//!    hidden handle's side from the other).
//! 3. **Pose refinement** of the best few, at least [`PoseOptions::min_yaw_separation`]
//!    apart: Levenberg-Marquardt over (yaw or a rotation increment, translation, log scale) on
//!    the residuals `r_i = s sdf(x_i)` (metres, Huber weights), the code fixed at the
//!    encoder's code of the canonicalised cloud; the winner has the least SDF + free-space
//!    cost.
//!    With a table plane, a support term holds the object's centre (the shape space's
//!    origin, the middle of its bounding box) halfway between the table and the highest
//!    observed point, in every fit, and every hypothesis starts there, sized with the
//!    observed height: the observed points alone let a bowl seen from above pass for a
//!    deeper, larger bowl set higher (measured: 13.7% too large, 33 mm too high), whose
//!    inside fits the seen one as well.
//! 4. **Joint refinement** of the best: the same with the latent code added (a latent prior
//!    pulls it towards the encoder's code). The normal equations are dense ((7 + L)^2) and
//!    solved by `faer`'s Cholesky; 3x3 algebra is `nalgebra`'s.
//!
//! Metrics ([`metrics`]) are NOCS-style: rotation error (about the symmetry axis only for
//! rotationally symmetric categories), translation error, relative scale error.

pub mod freespace;
pub mod handle;
pub mod metrics;
pub mod plane;
pub mod prior;
pub mod scene;

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use freespace::{SurfaceSample, ViewMap};
pub use prior::{DifPrior, ExactPrior, ShapePrior};

/// Errors of the pose estimation.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PoseError {
    /// Too few usable points.
    #[error(
        "the cloud has {got} usable points, at least {needed} are needed for a pose: segment \
         the object with more of its surface in view"
    )]
    TooFewPoints {
        /// Points given (finite).
        got: usize,
        /// Points needed.
        needed: usize,
    },
    /// The gravity direction is unusable.
    #[error("the gravity direction {0:?} is not a finite non-zero vector: pass --gravity X,Y,Z")]
    BadGravity([f32; 3]),
    /// Every hypothesis gave non-finite values.
    #[error("no pose hypothesis could be evaluated (the shape prior returned non-finite values)")]
    NoHypothesis,
}

/// Object frame -> camera frame, with the object's size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectPose {
    /// Rotation object -> camera (its columns are the object axes in the camera frame).
    pub rotation: Matrix3<f32>,
    /// The object frame's origin in the camera frame (m).
    pub translation: Vector3<f32>,
    /// The object's size (bounding-box diagonal, m).
    pub scale: f32,
}

impl ObjectPose {
    /// The true pose and size of a rendered view.
    pub fn of_view(meta: &crate::render::ViewMeta) -> Self {
        let p = meta.object_to_camera;
        Self {
            rotation: Matrix3::from_fn(|i, j| p.rotation[i][j]),
            translation: Vector3::from(p.translation),
            scale: meta.size,
        }
    }

    /// Camera-frame point -> shape space.
    pub fn to_shape(&self, p: &Vector3<f32>) -> Vector3<f32> {
        self.rotation.transpose() * (p - self.translation) / self.scale
    }

    /// Object-frame point (m) -> camera frame.
    pub fn object_to_camera(&self, p: &Vector3<f32>) -> Vector3<f32> {
        self.rotation * p + self.translation
    }

    /// Camera-frame point -> object frame (m).
    pub fn camera_to_object(&self, p: &Vector3<f32>) -> Vector3<f32> {
        self.rotation.transpose() * (p - self.translation)
    }
}

/// Settings of the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseOptions {
    /// Yaw hypotheses per up direction.
    pub yaw_hypotheses: usize,
    /// Up directions searched without an upright prior.
    pub up_hypotheses: usize,
    /// Points used to score hypotheses.
    pub score_points: usize,
    /// Points used in the refinements.
    pub fit_points: usize,
    /// Hypotheses (best by the raw score) given a short pose fit at the mean code on the
    /// score points before they are ranked: the raw score of a hypothesis is dominated by
    /// its initial translation and scale, not by its yaw. Default 8 of the 12 yaws (12 until
    /// 2026-12-22: the mug within 5 deg on seeds 0-2's 120 views 57.5% -> 58.3%, by NOCS's rule
    /// 79.2% -> 80.0%, the pose stage about 20% faster; MEASUREMENTS issue 6).
    pub prealign_hypotheses: usize,
    /// Levenberg-Marquardt iterations of that short fit.
    pub prealign_iterations: usize,
    /// Score the pre-aligned hypotheses at the encoder's code of their own canonicalised cloud
    /// (the mean shape is a poor judge of where a particular mug's handle is).
    pub prealign_encode: bool,
    /// Rank the pre-aligned hypotheses with the free-space term too.
    pub prealign_free_space: bool,
    /// Hypotheses refined in pose.
    pub refine_hypotheses: usize,
    /// Levenberg-Marquardt iterations of the pose refinement.
    pub pose_iterations: usize,
    /// Iterations of the joint pose + latent refinement (0: keep the encoder's code).
    pub joint_iterations: usize,
    /// Huber threshold of the residuals (m).
    pub huber: f32,
    /// Weight of the latent prior per point: `w |z - z_0|^2 * n_points`.
    pub latent_prior: f32,
    /// Weight of the free-space term ([`freespace`]) in the scores that choose among yaw
    /// hypotheses (0: observed points only).
    pub free_space_weight: f32,
    /// Depth margin of the free-space term (m), when its depth test is on: a model point this
    /// much in front of the observed surface is not yet a contradiction. `None`: silhouette
    /// only (the default; see [`freespace`]).
    pub free_space_margin: Option<f32>,
    /// Model surface points of the free-space term.
    pub surface_samples: usize,
    /// Smallest yaw difference between two hypotheses refined (radians; neighbours of a good
    /// yaw are the same basin).
    pub min_yaw_separation: f32,
    /// Weight, in observed points' worth, of the support term when the object stands on a
    /// known table plane (0: none): the object's centre (the shape space's origin, the middle
    /// of its bounding box) halfway between the table and the highest observed point (why:
    /// the module documentation, step 3).
    pub support_weight: f32,
    /// Split a double well in yaw (0: off). A mug's learned handle is not quite the handle
    /// seen, so the fit's score often has two minima a few degrees either side of the true
    /// yaw, one on each face of the seen handle, and a local maximum between them; the fit
    /// ends in one. When the score at 1-degree yaws about the fit has a second minimum 4-16
    /// deg away at least this deep relative to the fit's (down from the highest score between
    /// them), the yaw is set halfway between the two. Default 0.3: the mug within 5 deg on
    /// seeds 0-2's 120 views 58.3% -> 63.3% (NOCS's rule 80.0% -> 85.8%), the same for any
    /// depth in 0.15-0.6 (MEASUREMENTS issue 6).
    pub yaw_well_depth: f32,
    /// Turn the fitted yaw onto the seen handle's own plane ([`handle::handle_plane_offset`]:
    /// the middle of the seen handle's lateral extent) when the camera is within this many
    /// degrees of the handle's direction about the axis (0: off; off for categories
    /// symmetric about their axis). The learned handle is not the seen one, so the fit's yaw
    /// leans a few degrees onto one of its faces; the seen handle's middle does not depend on
    /// its width; a seen handle far from the fit's turns the fit round. Default 120 (behind
    /// the handle the view shows its inside only): the mug within 5 deg on the 200 views of
    /// seeds 0-4 62.0% -> 74.0% (NOCS's rule 85.5% -> 97.5%; on the held-out seeds 3 and 4
    /// 85.0% -> 95.0%), the median error 3.4 -> 1.2 deg; 180 gave the same on seeds 0-2
    /// (MEASUREMENTS issue 6).
    pub handle_plane_azimuth: f32,
    /// Seed of the point subsampling.
    pub seed: u64,
}

impl PoseOptions {
    /// These options for a category: no yaw double-well split
    /// ([`PoseOptions::yaw_well_depth`]) on one symmetric about its axis, whose yaw is not
    /// observed (its profile's wells are noise; on seed 2's 30 bowls the split cost one
    /// selected grasp).
    pub fn for_category(self, category: crate::shapes::Category) -> Self {
        if metrics::symmetric_about_z(category) {
            Self { yaw_well_depth: 0.0, handle_plane_azimuth: 0.0, ..self }
        } else {
            self
        }
    }
}

impl Default for PoseOptions {
    fn default() -> Self {
        Self {
            yaw_hypotheses: 12,
            up_hypotheses: 30,
            score_points: 64,
            fit_points: 160,
            prealign_hypotheses: 8,
            prealign_iterations: 3,
            prealign_encode: true,
            prealign_free_space: true,
            refine_hypotheses: 3,
            pose_iterations: 8,
            joint_iterations: 4,
            huber: 0.004,
            latent_prior: 2e-3,
            free_space_weight: 1.0,
            free_space_margin: None,
            surface_samples: 250,
            min_yaw_separation: 0.8,
            support_weight: 1.0,
            yaw_well_depth: 0.3,
            handle_plane_azimuth: 120.0,
            seed: 0,
        }
    }
}

/// The result of [`estimate_pose`].
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
    /// The pose and size.
    pub pose: ObjectPose,
    /// The fitted latent code.
    pub latent: Vec<f32>,
    /// Robust RMS residual of the fit (m).
    pub residual: f32,
    /// Hypotheses scored.
    pub hypotheses: usize,
}

/// Code initialisation: the encoder on a canonical (shape-space) cloud, or a fixed code.
pub trait LatentInit {
    /// The code for `canonical` (shape space).
    fn code(&self, canonical: &[[f32; 3]]) -> Vec<f32>;
}

/// A fixed code (the mean training code, or nothing for an [`ExactPrior`]).
#[derive(Debug, Clone, PartialEq)]
pub struct FixedCode(pub Vec<f32>);

impl LatentInit for FixedCode {
    fn code(&self, _canonical: &[[f32; 3]]) -> Vec<f32> {
        self.0.clone()
    }
}

fn v3(p: &[f32; 3]) -> Vector3<f32> {
    Vector3::new(p[0], p[1], p[2])
}

/// A rotation whose third column is `up` and whose first column is the horizontal direction
/// `away` (projected, normalised).
fn upright_frame(up: &Vector3<f32>, away: &Vector3<f32>) -> Matrix3<f32> {
    let mut x = away - up * up.dot(away);
    if x.norm() < 1e-6 {
        x = up.cross(&Vector3::x());
        if x.norm() < 1e-6 {
            x = up.cross(&Vector3::y());
        }
    }
    let x = x.normalize();
    let y = up.cross(&x);
    Matrix3::from_columns(&[x, y, *up])
}

fn rot_z(a: f32) -> Matrix3<f32> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), a).into_inner()
}

/// Initial translation and scale for the up axis `up` (the same for every yaw about it): the
/// cloud's centre pushed back along the view, its size from the cloud's extent along and
/// across up; with `support`, the centre where the support term holds it and the height at
/// least the observed one (the table to the highest point).
fn initial_translation_scale(
    pts: &[Vector3<f32>],
    up: &Vector3<f32>,
    support: Option<&Support>,
) -> (Vector3<f32>, f32) {
    let n = pts.len() as f32;
    let c = pts.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let (mut hmin, mut hmax) = (f32::INFINITY, f32::NEG_INFINITY);
    for p in pts {
        let h = up.dot(p);
        hmin = hmin.min(h);
        hmax = hmax.max(h);
    }
    let view = c.normalize();
    let away = (view - up * up.dot(&view)).try_normalize(1e-6).unwrap_or_else(Vector3::zeros);
    let side = up.cross(&away).try_normalize(1e-6).unwrap_or_else(Vector3::x);
    let (mut smin, mut smax) = (f32::INFINITY, f32::NEG_INFINITY);
    for p in pts {
        let w = side.dot(p);
        smin = smin.min(w);
        smax = smax.max(w);
    }
    let (mut h, w) = (hmax - hmin, smax - smin);
    let base = c - up * (up.dot(&c) - 0.5 * (hmin + hmax));
    let mut translation = base + away * (0.2 * w);
    if let Some(sup) = support {
        let n = sup.plane.normal;
        translation += n * (sup.centre - sup.plane.distance(&translation));
        h = h.max(2.0 * sup.centre);
    }
    let scale = (h * h + 2.0 * w * w).sqrt().max(1e-3);
    (translation, scale)
}

/// Fibonacci sphere directions.
fn fibonacci(n: usize) -> Vec<Vector3<f32>> {
    let g = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - y * y).max(0.0).sqrt();
            let a = g * i as f32;
            Vector3::new(r * a.cos(), y, r * a.sin())
        })
        .collect()
}

fn huber_weight(r: f32, delta: f32) -> f32 {
    let a = r.abs();
    if a <= delta { 1.0 } else { delta / a }
}

fn huber_cost(r: f32, delta: f32) -> f32 {
    let a = r.abs();
    if a <= delta { 0.5 * r * r } else { delta * (a - 0.5 * delta) }
}

/// One state of the fit.
#[derive(Debug, Clone)]
struct State {
    rotation: Matrix3<f32>,
    translation: Vector3<f32>,
    log_scale: f32,
    latent: Vec<f32>,
}

impl State {
    fn scale(&self) -> f32 {
        self.log_scale.exp()
    }

    fn canonical(&self, pts: &[Vector3<f32>]) -> Vec<[f32; 3]> {
        let rt = self.rotation.transpose();
        let inv = 1.0 / self.scale();
        pts.iter()
            .map(|p| {
                let x = rt * (p - self.translation) * inv;
                [x.x, x.y, x.z]
            })
            .collect()
    }

    fn cost(&self, prior: &dyn ShapePrior, pts: &[Vector3<f32>], huber: f32) -> f32 {
        let x = self.canonical(pts);
        let s = self.scale();
        let d = prior.sdf(&self.latent, &x);
        let c: f32 = d.iter().map(|v| huber_cost(s * v, huber)).sum::<f32>() / pts.len() as f32;
        if c.is_finite() { c } else { f32::INFINITY }
    }

    /// Mean Huber cost of the free-space residuals of the model's camera-facing surface
    /// points (0 without a map or facing points).
    fn free_space_cost(
        &self,
        view: Option<&ViewMap>,
        model: &[SurfaceSample],
        margin: Option<f32>,
        huber: f32,
    ) -> f32 {
        let Some(view) = view else {
            return 0.0;
        };
        let s = self.scale();
        let (mut sum, mut n) = (0.0f32, 0usize);
        for m in model {
            let p = self.rotation * v3(&m.point) * s + self.translation;
            let nrm = self.rotation * v3(&m.normal);
            if let Some(r) = view.residual(&p, &nrm, margin) {
                sum += huber_cost(r, huber);
                n += 1;
            }
        }
        if n == 0 { 0.0 } else { sum / n as f32 }
    }
}

/// What the free-space term needs: the view and the model's surface.
struct FreeSpace<'a> {
    view: Option<ViewMap>,
    model: Vec<SurfaceSample>,
    opts: &'a PoseOptions,
}

impl FreeSpace<'_> {
    /// SDF cost of `pts` plus the weighted free-space cost of the model's surface at the
    /// state's own code (the mean shape's samples projected onto it: the mean shape is too
    /// far from a particular mug to say where its handle may be).
    fn score(&self, st: &State, prior: &dyn ShapePrior, pts: &[Vector3<f32>]) -> f32 {
        self.score_projected(st, prior, pts, &self.project(prior, &st.latent))
    }

    /// The model's surface samples projected onto the shape of code `latent` (none when the
    /// term is off).
    fn project(&self, prior: &dyn ShapePrior, latent: &[f32]) -> Vec<SurfaceSample> {
        if self.opts.free_space_weight > 0.0 && self.view.is_some() && !self.model.is_empty() {
            prior.project_samples(latent, &self.model)
        } else {
            Vec::new()
        }
    }

    /// [`FreeSpace::score`] with the samples already projected at the state's code.
    fn score_projected(
        &self,
        st: &State,
        prior: &dyn ShapePrior,
        pts: &[Vector3<f32>],
        model: &[SurfaceSample],
    ) -> f32 {
        let c = st.cost(prior, pts, self.opts.huber);
        if model.is_empty() {
            return c;
        }
        c + self.opts.free_space_weight
            * st.free_space_cost(
                self.view.as_ref(),
                model,
                self.opts.free_space_margin,
                self.opts.huber,
            )
    }
}

/// Share of the object's points above [`Support::new`]'s top height (outliers, mixed
/// pixels).
const TOP_QUANTILE_SKIP: f32 = 0.005;

/// The support term of [`refine`]: where the object's centre must be, from the table plane it
/// stands on and the highest observed point (the top of an upright object on a table faces
/// a camera above it).
#[derive(Debug, Clone, Copy)]
struct Support {
    plane: plane::Plane,
    /// Height (m) of the object's centre above the plane.
    centre: f32,
}

impl Support {
    /// The term for `pts` (camera frame) standing on `plane`; `None` when no point is above it.
    fn new(plane: &plane::Plane, pts: &[Vector3<f32>]) -> Option<Self> {
        let mut h: Vec<f32> =
            pts.iter().map(|p| plane.distance(p)).filter(|h| h.is_finite()).collect();
        // The highest after skipping the top share (less than all of them for any length).
        let skip = (h.len() as f32 * TOP_QUANTILE_SKIP) as usize;
        let k = h.len().checked_sub(1 + skip)?;
        let (_, &mut top, _) = h.select_nth_unstable_by(k, f32::total_cmp);
        (top > 0.0).then_some(Self { plane: *plane, centre: 0.5 * top })
    }

    /// How far (m) the centre at `st` is above where it should be.
    fn residual(&self, st: &State) -> f32 {
        self.plane.distance(&st.translation) - self.centre
    }
}

/// Levenberg-Marquardt over the pose (and the code when `latent` is set), with the support
/// term when `support` is given and the fit is upright.
#[allow(clippy::too_many_arguments)]
fn refine(
    prior: &dyn ShapePrior,
    pts: &[Vector3<f32>],
    mut st: State,
    upright: bool,
    latent: bool,
    z0: &[f32],
    iterations: usize,
    opts: &PoseOptions,
    support: Option<&Support>,
) -> (State, f32) {
    let nr = if upright { 1 } else { 3 };
    let nl = if latent { prior.latent_dim() } else { 0 };
    let np = nr + 4 + nl;
    let lam_z = opts.latent_prior * pts.len() as f32;
    let support = support.filter(|_| upright && opts.support_weight > 0.0);
    let w_support = opts.support_weight * pts.len() as f32;
    let total_cost = |s: &State| {
        let mut c = s.cost(prior, pts, opts.huber) * pts.len() as f32;
        if latent {
            c += 0.5 * lam_z * s.latent.iter().zip(z0).map(|(a, b)| (a - b) * (a - b)).sum::<f32>();
        }
        if let Some(sup) = support {
            c += 0.5 * w_support * sup.residual(s).powi(2);
        }
        c
    };
    let mut cost = total_cost(&st);
    let mut mu = 1e-3f64;
    for _ in 0..iterations {
        let x = st.canonical(pts);
        let s = st.scale();
        let (d, g, gz) = if latent {
            prior.sdf_grad_latent(&st.latent, &x)
        } else {
            let (d, g) = prior.sdf_grad(&st.latent, &x);
            (d, g, Vec::new())
        };
        let mut jtj = faer::Mat::<f64>::zeros(np, np);
        let mut jtr = faer::Mat::<f64>::zeros(np, 1);
        let mut row = vec![0.0f64; np];
        for i in 0..pts.len() {
            let r = s * d[i];
            if !r.is_finite() {
                continue;
            }
            let w = f64::from(huber_weight(r, opts.huber));
            let gi = v3(&g[i]);
            let xi = v3(&x[i]);
            let gxx = gi.cross(&xi) * s;
            if upright {
                row[0] = f64::from(gxx.z);
            } else {
                row[0] = f64::from(gxx.x);
                row[1] = f64::from(gxx.y);
                row[2] = f64::from(gxx.z);
            }
            let rg = -(st.rotation * gi);
            row[nr] = f64::from(rg.x);
            row[nr + 1] = f64::from(rg.y);
            row[nr + 2] = f64::from(rg.z);
            row[nr + 3] = f64::from(s * (d[i] - gi.dot(&xi)));
            for j in 0..nl {
                row[nr + 4 + j] = f64::from(s * gz[i * nl + j]);
            }
            for a in 0..np {
                let ra = row[a] * w;
                if ra == 0.0 {
                    continue;
                }
                jtr[(a, 0)] += ra * f64::from(r);
                for b in a..np {
                    jtj[(a, b)] += ra * row[b];
                }
            }
        }
        if latent {
            for j in 0..nl {
                let k = nr + 4 + j;
                jtj[(k, k)] += f64::from(lam_z);
                jtr[(k, 0)] += f64::from(lam_z * (st.latent[j] - z0[j]));
            }
        }
        if let Some(sup) = support {
            // The centre's height above the plane depends on the translation only (d/dt = n).
            let n = sup.plane.normal;
            let r = f64::from(sup.residual(&st));
            let w = f64::from(w_support);
            let dn = [f64::from(n.x), f64::from(n.y), f64::from(n.z)];
            for a in 0..3 {
                jtr[(nr + a, 0)] += w * dn[a] * r;
                for b in a..3 {
                    jtj[(nr + a, nr + b)] += w * dn[a] * dn[b];
                }
            }
        }
        for a in 0..np {
            for b in 0..a {
                jtj[(a, b)] = jtj[(b, a)];
            }
        }
        let mut improved = false;
        for _ in 0..4 {
            let mut m = jtj.clone();
            for a in 0..np {
                m[(a, a)] += mu * (jtj[(a, a)] + 1e-9);
            }
            let Ok(llt) = m.llt(faer::Side::Lower) else {
                mu *= 10.0;
                continue;
            };
            let delta = faer::linalg::solvers::Solve::solve(&llt, &jtr);
            let dv = |k: usize| -(delta[(k, 0)] as f32);
            let mut next = st.clone();
            let w = if upright {
                Vector3::new(0.0, 0.0, dv(0))
            } else {
                Vector3::new(dv(0), dv(1), dv(2))
            };
            next.rotation = st.rotation * Rotation3::new(w).into_inner();
            next.translation += Vector3::new(dv(nr), dv(nr + 1), dv(nr + 2));
            next.log_scale += dv(nr + 3).clamp(-0.3, 0.3);
            for j in 0..nl {
                next.latent[j] += dv(nr + 4 + j);
            }
            let c = total_cost(&next);
            if c < cost {
                st = next;
                cost = c;
                mu = (mu * 0.3).max(1e-7);
                improved = true;
                break;
            }
            mu *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let mean = st.cost(prior, pts, opts.huber);
    (st, mean)
}

fn subsample(pts: &[Vector3<f32>], n: usize, rng: &mut ChaCha8Rng) -> Vec<Vector3<f32>> {
    if pts.len() <= n {
        return pts.to_vec();
    }
    let mut idx: Vec<usize> = (0..pts.len()).collect();
    idx.shuffle(rng);
    idx.truncate(n);
    idx.sort_unstable();
    idx.into_iter().map(|i| pts[i]).collect()
}

/// The two costs the estimator compares hypotheses by, for `pose` and code `z` on `cloud`
/// (camera frame): the mean Huber SDF cost of the observed points, and the free-space cost of
/// the model's surface at `z` against the view ([`freespace`]). For diagnosis and tests.
pub fn pose_costs(
    prior: &dyn ShapePrior,
    z: &[f32],
    cloud: &[[f32; 3]],
    pose: &ObjectPose,
    opts: &PoseOptions,
) -> (f32, f32) {
    let pts: Vec<Vector3<f32>> =
        cloud.iter().filter(|p| p.iter().all(|c| c.is_finite())).map(v3).collect();
    let st = State {
        rotation: pose.rotation,
        translation: pose.translation,
        log_scale: pose.scale.max(1e-6).ln(),
        latent: z.to_vec(),
    };
    let view = ViewMap::new(&pts);
    let model = prior.surface_samples(z, opts.surface_samples);
    (
        st.cost(prior, &pts, opts.huber),
        st.free_space_cost(view.as_ref(), &model, opts.free_space_margin, opts.huber),
    )
}

/// The category's canonical frame of a whole object: where a complete scan of it (object
/// frame, z up, metres) sits in the frame the model's shapes are generated in (a mug's body
/// centred at the origin, its handle along +x). A scanned mesh's own frame is its bounding box
/// with the handle anywhere, which is not the frame of the model's ground-truth poses: an
/// evaluation "at the true pose" of a scan needs this frame as its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct CanonicalFit {
    /// Yaw about +z of the canonical frame in the object frame (rad).
    pub yaw: f32,
    /// The canonical origin in the object frame (m).
    pub origin: Vector3<f32>,
    /// Robust RMS residual of the fit (m).
    pub residual: f32,
}

impl core::fmt::Display for CanonicalFit {
    /// `yaw Y deg, axis (X, Y) mm from the bounding box's centre, residual R mm`.
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "yaw {:.1} deg, axis ({:.1}, {:.1}) mm from the bounding box's centre, residual {:.2} mm",
            self.yaw.to_degrees(),
            self.origin.x * 1e3,
            self.origin.y * 1e3,
            self.residual * 1e3
        )
    }
}

impl CanonicalFit {
    /// Object-frame point -> canonical frame (m).
    pub fn to_canonical(&self, p: [f32; 3]) -> [f32; 3] {
        let (s, c) = self.yaw.sin_cos();
        let d = [p[0] - self.origin.x, p[1] - self.origin.y, p[2] - self.origin.z];
        [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
    }
}

/// Fits the canonical frame of a whole object to `points` of its surface (object frame, z
/// up): [`estimate_pose`] with the up direction known, no free-space term (the points are not
/// one camera's view) and no handle-plane term (every side is seen), twice the yaw
/// hypotheses; the fitted rotation is reduced to its yaw (the object stands upright), and to
/// none for a category symmetric about its axis, whose yaw the shape does not tell (the
/// file's is kept: only the origin moves).
pub fn fit_canonical_frame(
    prior: &dyn ShapePrior,
    init: &dyn LatentInit,
    mean_code: &[f32],
    points: &[[f32; 3]],
    category: crate::shapes::Category,
    seed: u64,
) -> Result<CanonicalFit, PoseError> {
    let base = PoseOptions::default();
    let opts = PoseOptions {
        free_space_weight: 0.0,
        prealign_free_space: false,
        handle_plane_azimuth: 0.0,
        yaw_hypotheses: 2 * base.yaw_hypotheses,
        seed,
        ..base
    }
    .for_category(category);
    let fit = estimate_pose(prior, init, mean_code, points, Some(Vector3::z()), None, &opts)?;
    let r = fit.pose.rotation;
    let yaw = if metrics::symmetric_about_z(category) { 0.0 } else { r[(1, 0)].atan2(r[(0, 0)]) };
    Ok(CanonicalFit { yaw, origin: fit.pose.translation, residual: fit.residual })
}

/// Points of a whole mesh [`canonical_mesh`] fits the canonical frame to.
pub const CANONICAL_FIT_POINTS: usize = 2000;

/// `mesh` (object frame, z up: a scan as `shapes import` leaves it, centred on its bounding
/// box) moved into its category's canonical frame, fitted to [`CANONICAL_FIT_POINTS`] of its
/// surface ([`fit_canonical_frame`], one seed: the frame is the mesh's, not a run's), with the
/// fit; `None` and the mesh as it is for a category symmetric about its axis, whose generated
/// shapes are centred on their bounding box as the mesh already is. Only the yaw and the axis's
/// place move a mesh: the generators centre every shape's height on its bounding box too, so
/// the fit's height (a millimetre or a few off) is not taken.
pub fn canonical_mesh(
    mesh: &crate::mesh::TriMesh,
    prior: &dyn ShapePrior,
    init: &dyn LatentInit,
    mean_code: &[f32],
    category: crate::shapes::Category,
) -> Result<(crate::mesh::TriMesh, Option<CanonicalFit>), PoseError> {
    if metrics::symmetric_about_z(category) {
        return Ok((mesh.clone(), None));
    }
    let sampler = crate::samples::SurfaceSampler::new(mesh)
        .map_err(|_| PoseError::TooFewPoints { got: 0, needed: MIN_POINTS })?;
    let mut rng = ChaCha8Rng::seed_from_u64(0xCA_0F17);
    let (points, _) = sampler.sample_n(CANONICAL_FIT_POINTS, &mut rng);
    let fit = fit_canonical_frame(prior, init, mean_code, &points, category, 0)?;
    let fit = CanonicalFit { origin: Vector3::new(fit.origin.x, fit.origin.y, 0.0), ..fit };
    Ok((mesh.map_vertices(|v| fit.to_canonical(v)), Some(fit)))
}

/// A rigid motion `p -> rotation p + translation` (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidMotion {
    /// Rotation.
    pub rotation: Matrix3<f32>,
    /// Translation (m).
    pub translation: Vector3<f32>,
}

impl RigidMotion {
    /// The motion of `p`.
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        (self.rotation * Vector3::from(p) + self.translation).into()
    }
}

/// `mesh` in its file's coordinates (z up, metres, anywhere: a user's scan) moved into its
/// category's canonical frame: its bounding box centred (the object frame of
/// [`crate::mesh::to_object_frame`]), then [`canonical_mesh`]. Returns the placed mesh, the
/// motion from the file's coordinates to the canonical frame, and the fit (`None` for a
/// category symmetric about its axis, whose frame is the centred bounding box).
pub fn place_in_canonical_frame(
    mesh: &crate::mesh::TriMesh,
    prior: &dyn ShapePrior,
    init: &dyn LatentInit,
    mean_code: &[f32],
    category: crate::shapes::Category,
) -> Result<(crate::mesh::TriMesh, RigidMotion, Option<CanonicalFit>), PoseError> {
    let (centred, to_centre) =
        centre_bounding_box(mesh).ok_or(PoseError::TooFewPoints { got: 0, needed: MIN_POINTS })?;
    let (placed, fit) = canonical_mesh(&centred, prior, init, mean_code, category)?;
    // canonical: Rz(-yaw) (p - centre - origin).
    let (yaw, origin) = fit.as_ref().map_or((0.0, Vector3::zeros()), |f| (f.yaw, f.origin));
    let rotation = *Rotation3::from_axis_angle(&Vector3::z_axis(), -yaw).matrix();
    let translation = rotation * (to_centre.translation - origin);
    Ok((placed, RigidMotion { rotation, translation }, fit))
}

/// `mesh` moved so that its bounding box is centred at the origin, and the motion (a
/// translation); `None` for a mesh without vertices. For a category symmetric about its axis
/// this is [`place_in_canonical_frame`] without a model.
pub fn centre_bounding_box(
    mesh: &crate::mesh::TriMesh,
) -> Option<(crate::mesh::TriMesh, RigidMotion)> {
    let (lo, hi) = mesh.bounding_box()?;
    let translation = -(Vector3::from(lo) + Vector3::from(hi)) * 0.5;
    let motion = RigidMotion { rotation: Matrix3::identity(), translation };
    Some((mesh.map_vertices(|p| motion.apply(p)), motion))
}

/// Minimum number of points for a pose.
pub const MIN_POINTS: usize = 30;

/// Estimates the pose, size and code of the object seen as `cloud` (camera frame, metres;
/// finite points of the object only). `up` is the camera-frame up direction (minus gravity),
/// when known; `table` the plane the object stands on, when found (its normal should be `up`):
/// it places the object's centre ([`PoseOptions::support_weight`]).
pub fn estimate_pose(
    prior: &dyn ShapePrior,
    init: &dyn LatentInit,
    mean_code: &[f32],
    cloud: &[[f32; 3]],
    up: Option<Vector3<f32>>,
    table: Option<&plane::Plane>,
    opts: &PoseOptions,
) -> Result<PoseEstimate, PoseError> {
    let pts: Vec<Vector3<f32>> =
        cloud.iter().filter(|p| p.iter().all(|c| c.is_finite())).map(v3).collect();
    if pts.len() < MIN_POINTS {
        return Err(PoseError::TooFewPoints { got: pts.len(), needed: MIN_POINTS });
    }
    let up = match up {
        Some(u) => {
            let n = u.norm();
            if !(n.is_finite() && n > 0.0) {
                return Err(PoseError::BadGravity([-u.x, -u.y, -u.z]));
            }
            Some(u / n)
        }
        None => None,
    };
    let support = table.and_then(|plane| Support::new(plane, &pts));
    let support = support.as_ref();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let score_pts = subsample(&pts, opts.score_points, &mut rng);
    let fit_pts = subsample(&pts, opts.fit_points, &mut rng);
    let centroid = pts.iter().fold(Vector3::zeros(), |a, p| a + p) / pts.len() as f32;
    let ups: Vec<Vector3<f32>> = match up {
        Some(u) => vec![u],
        None => fibonacci(opts.up_hypotheses.max(1)),
    };
    let yaws = opts.yaw_hypotheses.max(1);
    let free = FreeSpace {
        view: if opts.free_space_weight > 0.0 { ViewMap::new(&pts) } else { None },
        model: if opts.free_space_weight > 0.0 {
            prior.surface_samples(mean_code, opts.surface_samples)
        } else {
            Vec::new()
        },
        opts,
    };
    let mut hyps: Vec<(f32, State)> = Vec::new();
    for u in &ups {
        let base = upright_frame(u, &centroid);
        let (translation, scale) =
            initial_translation_scale(&pts, &base.column(2).into_owned(), support);
        for k in 0..yaws {
            let rotation = base * rot_z(std::f32::consts::TAU * k as f32 / yaws as f32);
            let st =
                State { rotation, translation, log_scale: scale.ln(), latent: mean_code.to_vec() };
            let c = st.cost(prior, &score_pts, opts.huber);
            if c.is_finite() {
                hyps.push((c, st));
            }
        }
    }
    let n_hyp = hyps.len();
    if hyps.is_empty() {
        return Err(PoseError::NoHypothesis);
    }
    hyps.sort_by(|a, b| a.0.total_cmp(&b.0));
    if opts.prealign_hypotheses > 0 {
        let k = opts.prealign_hypotheses.min(hyps.len());
        for h in &mut hyps[..k] {
            let (st, _) = refine(
                prior,
                &score_pts,
                h.1.clone(),
                up.is_some(),
                false,
                &[],
                opts.prealign_iterations,
                opts,
                support,
            );
            let mut st = st;
            if opts.prealign_encode {
                let z = init.code(&st.canonical(&pts));
                if z.len() == prior.latent_dim() {
                    st.latent = z;
                }
            }
            let c = if opts.prealign_free_space {
                free.score(&st, prior, &score_pts)
            } else {
                st.cost(prior, &score_pts, opts.huber)
            };
            if c.is_finite() {
                *h = (c, st);
            }
        }
        hyps.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    // The best few, each at least `min_yaw_separation` from those already taken.
    let mut chosen: Vec<(f32, State)> = Vec::new();
    for h in hyps {
        if chosen.len() >= opts.refine_hypotheses.max(1) {
            break;
        }
        let apart = chosen.iter().all(|(_, c)| {
            let r = c.rotation.transpose() * h.1.rotation;
            let angle = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0).acos();
            angle >= opts.min_yaw_separation
        });
        if apart {
            tracing::debug!(
                score = h.0,
                yaw_deg = h.1.rotation[(1, 0)].atan2(h.1.rotation[(0, 0)]).to_degrees(),
                "pose hypothesis chosen for refinement"
            );
            chosen.push(h);
        }
    }
    let hyps = chosen;
    let upright = up.is_some();
    let mut best: Option<(f32, State, Vec<f32>)> = None;
    for (_, mut st) in hyps {
        // A first pose step at the mean code brings the cloud near the canonical frame, then
        // the encoder sees it.
        let (s1, _) = refine(
            prior,
            &fit_pts,
            st.clone(),
            upright,
            false,
            &[],
            opts.pose_iterations / 2,
            opts,
            support,
        );
        st = s1;
        let z = init.code(&st.canonical(&pts));
        if z.len() == prior.latent_dim() {
            st.latent = z;
        }
        let (s2, _) = refine(
            prior,
            &fit_pts,
            st,
            upright,
            false,
            &[],
            opts.pose_iterations - opts.pose_iterations / 2,
            opts,
            support,
        );
        let c = free.score(&s2, prior, &fit_pts);
        tracing::debug!(
            sdf = s2.cost(prior, &fit_pts, opts.huber),
            total = c,
            yaw_deg = s2.rotation[(1, 0)].atan2(s2.rotation[(0, 0)]).to_degrees(),
            "pose hypothesis refined"
        );
        if best.as_ref().is_none_or(|(b, _, _)| c < *b) {
            let z0 = s2.latent.clone();
            best = Some((c, s2, z0));
        }
    }
    let (_, st, z0) = best.ok_or(PoseError::NoHypothesis)?;
    let (st, c) = if opts.joint_iterations > 0 && prior.latent_dim() > 0 {
        refine(prior, &fit_pts, st, upright, true, &z0, opts.joint_iterations, opts, support)
    } else {
        let c = st.cost(prior, &fit_pts, opts.huber);
        (st, c)
    };
    let st = if opts.yaw_well_depth > 0.0 {
        split_yaw_wells(st, prior, &free, &fit_pts, opts.yaw_well_depth)
    } else {
        st
    };
    let az = opts.handle_plane_azimuth;
    let st = if az > 0.0 {
        let camera = st.canonical(&[Vector3::zeros()]);
        let turn = camera.first().and_then(|c| {
            handle::handle_plane_offset(&st.canonical(&pts), c, az, HANDLE_MAX_TURN_DEG)
        });
        tracing::debug!(turn_deg = ?turn, "handle plane");
        match turn {
            Some(deg) => State { rotation: yawed(&st.rotation, deg), ..st },
            None => st,
        }
    } else {
        st
    };
    let pose = ObjectPose { rotation: st.rotation, translation: st.translation, scale: st.scale() };
    Ok(PoseEstimate { pose, latent: st.latent, residual: (2.0 * c).sqrt(), hypotheses: n_hyp })
}

/// Largest turn (degrees) the handle plane may make ([`PoseOptions::handle_plane_azimuth`]):
/// the search and the well split leave the yaw within a few degrees when the handle is seen.
const HANDLE_MAX_TURN_DEG: f32 = 15.0;

/// Yaw profile half-width (degrees) of [`split_yaw_wells`].
const WELL_SPAN_DEG: i32 = 16;

/// The fit's score at 1-degree yaws about the object's up axis; when it has a second minimum
/// 4-16 deg from the fit's, at least `depth` as deep as the fit's (both measured down from the
/// highest score between them), the yaw halfway between the two (why:
/// [`PoseOptions::yaw_well_depth`]). The code, translation and size are kept.
fn split_yaw_wells(
    st: State,
    prior: &dyn ShapePrior,
    free: &FreeSpace<'_>,
    pts: &[Vector3<f32>],
    depth: f32,
) -> State {
    // One state turned to each yaw: the code (and so the projected samples) stays the fit's.
    let model = free.project(prior, &st.latent);
    let mut turned = st.clone();
    let profile: Vec<f32> = (-WELL_SPAN_DEG..=WELL_SPAN_DEG)
        .map(|k| {
            turned.rotation = yawed(&st.rotation, k as f32);
            free.score_projected(&turned, prior, pts, &model)
        })
        .collect();
    let split = well_midpoint(&profile, depth);
    tracing::debug!(
        profile = ?profile.iter().map(|c| c / profile[WELL_SPAN_DEG as usize]).collect::<Vec<_>>(),
        split_deg = ?split,
        "yaw profile about the fit (relative to the fit's score)"
    );
    match split {
        Some(yaw) => State { rotation: yawed(&st.rotation, yaw), ..st },
        None => st,
    }
}

/// `rotation` turned by `deg` degrees about the object's up (z) axis.
fn yawed(rotation: &Matrix3<f32>, deg: f32) -> Matrix3<f32> {
    rotation * Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()).into_inner()
}

/// Of a yaw profile (scores at -span..=span whole degrees, `profile.len() == 2 span + 1`): the
/// fit's minimum (the lowest within 3 deg of 0) and, when there is one, the other local minimum
/// at least 4 deg from it whose depth below the highest score between the two is at least
/// `depth` times the fit's (the deepest such); the yaw (degrees) halfway between them.
fn well_midpoint(profile: &[f32], depth: f32) -> Option<f32> {
    let span = i32::try_from(profile.len() / 2).ok()?;
    if profile.len() != 2 * span as usize + 1 || span < 4 {
        return None;
    }
    let at = |k: i32| profile[(k + span) as usize];
    let m0 = (-3..=3).min_by(|a, b| at(*a).total_cmp(&at(*b)))?;
    let local_min = |k: i32| at(k) <= at(k - 1) && at(k) <= at(k + 1);
    let mut best: Option<(f32, i32)> = None;
    for k in -span + 1..span {
        if (k - m0).abs() < 4 || !local_min(k) {
            continue;
        }
        let barrier = (k.min(m0)..=k.max(m0)).map(at).fold(f32::MIN, f32::max);
        let wall = barrier - at(m0);
        // No barrier (or a NaN score): one well, not two.
        if wall.is_nan() || wall <= 0.0 {
            continue;
        }
        let rel = (barrier - at(k)) / wall;
        if rel >= depth && best.is_none_or(|(b, _)| rel > b) {
            best = Some((rel, k));
        }
    }
    best.map(|(_, k)| 0.5 * (k + m0) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A vertical cylinder of radius 0.3 in shape space, endless along z: observed points fit
    /// it at any height, as a bowl's inside fits a deeper bowl set higher.
    struct Column;

    impl ShapePrior for Column {
        fn latent_dim(&self) -> usize {
            0
        }
        fn sdf(&self, _z: &[f32], points: &[[f32; 3]]) -> Vec<f32> {
            points.iter().map(|p| p[0].hypot(p[1]) - 0.3).collect()
        }
        fn sdf_grad(&self, z: &[f32], points: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
            let g = points
                .iter()
                .map(|p| {
                    let r = p[0].hypot(p[1]).max(1e-9);
                    [p[0] / r, p[1] / r, 0.0]
                })
                .collect();
            (self.sdf(z, points), g)
        }
        fn sdf_grad_latent(
            &self,
            z: &[f32],
            points: &[[f32; 3]],
        ) -> (Vec<f32>, Vec<[f32; 3]>, Vec<f32>) {
            let (d, g) = self.sdf_grad(z, points);
            (d, g, Vec::new())
        }
    }

    /// A profile of -16..=16 deg from a function of the yaw.
    fn profile(f: impl Fn(f32) -> f32) -> Vec<f32> {
        (-WELL_SPAN_DEG..=WELL_SPAN_DEG).map(|k| f(k as f32)).collect()
    }

    #[test]
    fn a_double_well_in_yaw_is_split_and_a_single_one_kept() {
        // Two equal wells at -1 and +11 deg (the truth at +5), the fit in the first.
        let double = profile(|y| ((y - 5.0).powi(2) - 36.0).powi(2));
        assert_eq!(well_midpoint(&double, 0.3), Some(5.0));
        // The second well shallower than asked for: kept.
        let shallow = profile(|y| ((y - 5.0).powi(2) - 36.0).powi(2) + 400.0 * y.max(0.0));
        assert_eq!(well_midpoint(&shallow, 0.3), None);
        // One well, and a flat (symmetric object's) profile: nothing to split.
        assert_eq!(well_midpoint(&profile(|y| y * y), 0.3), None);
        assert_eq!(well_midpoint(&profile(|_| 1.0), 0.3), None);
        // A second well only 2 deg away is the same well.
        let near = profile(|y| ((y - 1.0).powi(2) - 1.0).powi(2));
        assert_eq!(well_midpoint(&near, 0.3), None);
        // Malformed profiles are no split, not a panic.
        assert_eq!(well_midpoint(&[], 0.3), None);
        assert_eq!(well_midpoint(&[1.0, 0.0], 0.3), None);
    }

    #[test]
    fn the_support_centre_is_half_the_top_height_without_the_highest_outliers() {
        let plane = plane::Plane { normal: Vector3::new(0.0, 0.0, 1.0), offset: 0.1 };
        // 1000 points 0..40 mm above the plane z = -0.1, and 3 stray points 0.5 m above it.
        let mut pts: Vec<Vector3<f32>> =
            (0..1000).map(|i| Vector3::new(0.0, 0.0, -0.1 + 0.04 * i as f32 / 999.0)).collect();
        pts.extend((0..3).map(|_| Vector3::new(0.0, 0.0, 0.4)));
        let s = Support::new(&plane, &pts).unwrap();
        assert!((s.centre - 0.02).abs() < 2e-4, "{s:?}");
        // Nothing above the plane: no term.
        assert!(Support::new(&plane, &[Vector3::new(0.0, 0.0, -0.2)]).is_none());
    }

    #[test]
    fn the_support_term_places_a_fit_that_the_points_leave_free_along_up() {
        // Points on a 3 cm radius ring of a cylinder of size 0.1 m (radius 0.3 of it), 1 to 5 cm
        // above the table z = 0, seen in a frame where up is +z; the state starts 4 cm high.
        let plane = plane::Plane { normal: Vector3::new(0.0, 0.0, 1.0), offset: 0.0 };
        let pts: Vec<Vector3<f32>> = (0..200)
            .map(|i| {
                let a = i as f32 * 0.7;
                Vector3::new(0.03 * a.cos(), 0.03 * a.sin(), 0.01 + 0.04 * (i % 10) as f32 / 9.0)
            })
            .collect();
        let start = State {
            rotation: Matrix3::identity(),
            translation: Vector3::new(0.002, -0.001, 0.07),
            log_scale: 0.1f32.ln(),
            latent: Vec::new(),
        };
        let opts = PoseOptions::default();
        let support = Support::new(&plane, &pts).unwrap();
        let (free, _) = refine(&Column, &pts, start.clone(), true, false, &[], 10, &opts, None);
        let (held, _) = refine(&Column, &pts, start, true, false, &[], 10, &opts, Some(&support));
        // Without the term the height stays where it started; with it, the centre goes halfway
        // to the top (2.5 cm).
        assert!((free.translation.z - 0.07).abs() < 1e-3, "{:?}", free.translation);
        assert!((held.translation.z - 0.025).abs() < 1e-3, "{:?}", held.translation);
        // Across up, both fit the ring.
        for st in [&free, &held] {
            assert!(st.translation.xy().norm() < 1e-3, "{:?}", st.translation);
            assert!((st.scale() - 0.1).abs() < 2e-3, "{}", st.scale());
        }
    }

    #[test]
    fn upright_frame_is_a_rotation_with_up_as_z() {
        let up = Vector3::new(0.1, -0.9, -0.3).normalize();
        let r = upright_frame(&up, &Vector3::new(0.0, 0.0, 1.0));
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-5);
        assert!((r.determinant() - 1.0).abs() < 1e-5);
        assert!((r.column(2) - up).norm() < 1e-6);
    }
}
