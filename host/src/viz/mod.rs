//! Pictures without a display: software rendering of objects, point clouds and grasps into PNG
//! files (tiny-skia), and a glTF scene export ([`gltf`]).
//!
//! - [`render_panel`] draws one orthographic view of [`Layers`]: a triangle mesh (z-buffered,
//!   flat-shaded), point clouds (splats that pass the mesh's depth test) and grippers (their
//!   palm and finger boxes as wireframes, drawn over everything, worst first);
//! - [`scene_figure`]: the partial cloud, the reconstruction and the top grasps coloured by rank,
//!   with a legend; [`refinement_figure`]: the same grasps before (red) and after (green)
//!   refinement side by side, the paper's figure;
//! - [`font`]: a 5x7 bitmap font for captions.
//!
//! Everything is in one frame chosen by the caller (metres); a [`ViewDir`] says where the viewer
//! is and which way is up. Same input, same pixels.
//!
//! ```
//! use transgrasp::viz::{Layers, ViewDir, render_panel, BACKGROUND};
//! use transgrasp::mesh::TriMesh;
//! let cube = TriMesh::cuboid([0.0; 3], [0.05; 3]);
//! let layers = Layers { mesh: Some(&cube), ..Layers::default() };
//! let gripper = transgrasp_protocol::gripper::GripperGeometry::FRANKA;
//! let p = render_panel(&layers, &gripper, &ViewDir::orbit(30.0, 20.0), 200, 150, None);
//! let centre = p.pixel(100, 75).unwrap();
//! assert_ne!([centre.red(), centre.green(), centre.blue()], BACKGROUND);
//! ```

pub mod font;
pub mod gltf;

use std::path::Path;

use tiny_skia::{Color, LineCap, LineJoin, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};
use transgrasp_onboard::grasp::GraspPose;
use transgrasp_onboard::sdf::Vec3;
use transgrasp_protocol::gripper::{BoxShape, Finger, GripperGeometry};

use crate::mesh::TriMesh;

/// The background colour.
pub const BACKGROUND: [u8; 3] = [255, 255, 255];
/// The reconstruction's colour.
pub const MESH_COLOUR: [u8; 3] = [190, 190, 200];
/// The partial cloud's colour.
pub const CLOUD_COLOUR: [u8; 3] = [30, 100, 220];
/// Grasps before refinement (the paper's red).
pub const BEFORE_COLOUR: [u8; 3] = [220, 30, 30];
/// Grasps after refinement (the paper's green).
pub const AFTER_COLOUR: [u8; 3] = [20, 160, 40];
/// Caption colour.
pub const TEXT_COLOUR: [u8; 3] = [20, 20, 20];

/// Why a picture could not be written.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// The image size is zero or too large.
    #[error("cannot make a {width}x{height} picture: use sides of 1 to 16384 pixels")]
    Size {
        /// Width asked for.
        width: u32,
        /// Height asked for.
        height: u32,
    },
    /// PNG encoding or writing failed.
    #[error("cannot write picture {path}: {message}; check that the folder exists and is writable")]
    Write {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
}

/// Where the viewer looks from: `eye` points from the scene towards the viewer, `up` appears up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewDir {
    /// Direction from the scene to the viewer (need not be unit length).
    pub eye: [f32; 3],
    /// The scene direction shown up in the picture.
    pub up: [f32; 3],
}

impl ViewDir {
    /// A viewer around a z-up scene: `azimuth_deg` from +x towards +y, `elevation_deg` above the
    /// horizontal plane.
    pub fn orbit(azimuth_deg: f32, elevation_deg: f32) -> Self {
        let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
        ViewDir { eye: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], up: [0.0, 0.0, 1.0] }
    }

    /// The orthonormal screen basis: right, up, towards the viewer.
    fn basis(&self) -> ([f32; 3], [f32; 3], [f32; 3]) {
        let e = normalize(self.eye).unwrap_or([0.0, 0.0, 1.0]);
        let right = normalize(cross(self.up, e))
            .or_else(|| normalize(cross([1.0, 0.0, 0.0], e)))
            .or_else(|| normalize(cross([0.0, 1.0, 0.0], e)))
            .unwrap_or([1.0, 0.0, 0.0]);
        let up = cross(e, right);
        (right, up, e)
    }
}

/// One grasp to draw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspDraw {
    /// The gripper pose (its width opens the fingers).
    pub pose: GraspPose,
    /// Line colour.
    pub colour: [u8; 3],
    /// Line width (pixels).
    pub line_width: f32,
}

/// What one panel shows, all in one frame (metres).
#[derive(Debug, Clone, Default)]
pub struct Layers<'a> {
    /// A triangle mesh (the reconstruction or the object).
    pub mesh: Option<&'a TriMesh>,
    /// Point clouds with their colours.
    pub clouds: Vec<(&'a [[f32; 3]], [u8; 3])>,
    /// Grasps, drawn in order (put the most important last).
    pub grasps: Vec<GraspDraw>,
}

/// The scene box and scale a view is fitted to, so that several panels share one framing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fit {
    /// Screen-space bounds `[xmin, ymin, xmax, ymax]` of the content (metres).
    pub bounds: [f32; 4],
}

impl Fit {
    /// The framing of everything in `panels` seen from `view`.
    pub fn of(panels: &[&Layers<'_>], gripper: &GripperGeometry, view: &ViewDir) -> Fit {
        let (r, u, _) = view.basis();
        let mut b = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
        let mut add = |p: [f32; 3]| {
            if p.iter().all(|c| c.is_finite()) {
                let (x, y) = (dot(p, r), dot(p, u));
                b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
            }
        };
        for layers in panels {
            if let Some(m) = layers.mesh {
                m.vertices.iter().for_each(|v| add(*v));
            }
            for (pts, _) in &layers.clouds {
                pts.iter().for_each(|p| add(*p));
            }
            for g in &layers.grasps {
                for bx in gripper_boxes(gripper, &g.pose) {
                    bx.iter().for_each(|p| add(*p));
                }
            }
        }
        if !b.iter().all(|c| c.is_finite()) {
            b = [-0.1, -0.1, 0.1, 0.1];
        }
        Fit { bounds: b }
    }
}

/// The eight corners of each of the gripper's three boxes (palm, `-y` finger, `+y` finger) at
/// `pose`, opened to the pose's width.
pub fn gripper_boxes(gripper: &GripperGeometry, pose: &GraspPose) -> [[[f32; 3]; 8]; 3] {
    let opening = pose.width;
    let boxes = [
        gripper.palm,
        gripper.finger_box(Finger::Negative, opening),
        gripper.finger_box(Finger::Positive, opening),
    ];
    boxes.map(|b| {
        box_corners(&b).map(|c| to_arr(&pose.transform_point(&Vec3::new(c[0], c[1], c[2]))))
    })
}

fn box_corners(b: &BoxShape) -> [[f32; 3]; 8] {
    let (lo, hi) = (b.min(), b.max());
    std::array::from_fn(|i| {
        [
            if i & 1 == 0 { lo[0] } else { hi[0] },
            if i & 2 == 0 { lo[1] } else { hi[1] },
            if i & 4 == 0 { lo[2] } else { hi[2] },
        ]
    })
}

/// The 12 edges of a box as corner index pairs (corner bits: x, y, z).
const BOX_EDGES: [(usize, usize); 12] = [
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

/// Screen mapping of one panel.
struct Projector {
    right: [f32; 3],
    up: [f32; 3],
    toward: [f32; 3],
    scale: f32,
    offset: [f32; 2],
}

impl Projector {
    fn new(view: &ViewDir, fit: &Fit, width: u32, height: u32) -> Self {
        let (right, up, toward) = view.basis();
        let margin = 0.08;
        let (w, h) = (width as f32, height as f32);
        let bw = (fit.bounds[2] - fit.bounds[0]).max(1e-6);
        let bh = (fit.bounds[3] - fit.bounds[1]).max(1e-6);
        let scale = ((1.0 - 2.0 * margin) * w / bw).min((1.0 - 2.0 * margin) * h / bh);
        let cx = 0.5 * (fit.bounds[0] + fit.bounds[2]);
        let cy = 0.5 * (fit.bounds[1] + fit.bounds[3]);
        Projector { right, up, toward, scale, offset: [0.5 * w - scale * cx, 0.5 * h + scale * cy] }
    }

    /// Pixel x, pixel y (down), depth (larger is nearer the viewer).
    fn project(&self, p: [f32; 3]) -> [f32; 3] {
        [
            self.offset[0] + self.scale * dot(p, self.right),
            self.offset[1] - self.scale * dot(p, self.up),
            dot(p, self.toward),
        ]
    }
}

/// A colour buffer with depth.
struct Raster {
    width: usize,
    height: usize,
    colour: Vec<[u8; 3]>,
    depth: Vec<f32>,
}

impl Raster {
    fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Raster {
            width: width as usize,
            height: height as usize,
            colour: vec![BACKGROUND; n],
            depth: vec![f32::NEG_INFINITY; n],
        }
    }

    /// Fills a triangle with a flat colour, depth-tested.
    fn triangle(&mut self, a: [f32; 3], b: [f32; 3], c: [f32; 3], colour: [u8; 3]) {
        let area = edge(a, b, c);
        if !area.is_finite() || area.abs() < 1e-12 {
            return;
        }
        let xmin = a[0].min(b[0]).min(c[0]).floor().max(0.0) as usize;
        let ymin = a[1].min(b[1]).min(c[1]).floor().max(0.0) as usize;
        let xmax = (a[0].max(b[0]).max(c[0]).ceil() as isize).min(self.width as isize - 1);
        let ymax = (a[1].max(b[1]).max(c[1]).ceil() as isize).min(self.height as isize - 1);
        if xmax < 0 || ymax < 0 {
            return;
        }
        for y in ymin..=ymax as usize {
            for x in xmin..=xmax as usize {
                let p = [x as f32 + 0.5, y as f32 + 0.5, 0.0];
                let (w0, w1, w2) =
                    (edge(b, c, p) / area, edge(c, a, p) / area, edge(a, b, p) / area);
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let z = w0 * a[2] + w1 * b[2] + w2 * c[2];
                let i = y * self.width + x;
                if z > self.depth[i] {
                    self.depth[i] = z;
                    self.colour[i] = colour;
                }
            }
        }
    }

    /// A square splat of half size `r` pixels, drawn where it is not behind the surface by more
    /// than `tolerance` (scene units).
    fn splat(&mut self, p: [f32; 3], r: i32, tolerance: f32, colour: [u8; 3]) {
        let (cx, cy) = (p[0].floor() as i64, p[1].floor() as i64);
        for dy in -r..=r {
            for dx in -r..=r {
                let (x, y) = (cx + i64::from(dx), cy + i64::from(dy));
                if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
                    continue;
                }
                let i = y as usize * self.width + x as usize;
                if p[2] + tolerance >= self.depth[i] {
                    self.depth[i] = self.depth[i].max(p[2]);
                    self.colour[i] = colour;
                }
            }
        }
    }

    fn into_pixmap(self) -> Pixmap {
        let mut pixmap =
            Pixmap::new(self.width as u32, self.height as u32).unwrap_or_else(unreachable_pixmap);
        for (px, c) in pixmap.data_mut().chunks_exact_mut(4).zip(&self.colour) {
            px.copy_from_slice(&[c[0], c[1], c[2], 255]);
        }
        pixmap
    }
}

/// Sizes are checked by every public entry before a pixmap is made; this keeps the type total.
fn unreachable_pixmap() -> Pixmap {
    // A 1x1 pixmap always exists.
    Pixmap::new(1, 1).unwrap_or_else(|| unreachable!("tiny-skia cannot make a 1x1 pixmap"))
}

fn edge(a: [f32; 3], b: [f32; 3], p: [f32; 3]) -> f32 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

/// Largest picture side accepted.
pub const MAX_SIDE: u32 = 16384;

fn check_size(width: u32, height: u32) -> Result<(), VizError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(VizError::Size { width, height });
    }
    Ok(())
}

/// Draws one panel of `width` x `height` pixels (sides clamped to 1..=[`MAX_SIDE`]); `fit`
/// frames it (default: its own content).
pub fn render_panel(
    layers: &Layers<'_>,
    gripper: &GripperGeometry,
    view: &ViewDir,
    width: u32,
    height: u32,
    fit: Option<Fit>,
) -> Pixmap {
    let (width, height) = (width.clamp(1, MAX_SIDE), height.clamp(1, MAX_SIDE));
    let fit = fit.unwrap_or_else(|| Fit::of(&[layers], gripper, view));
    let proj = Projector::new(view, &fit, width, height);
    let mut raster = Raster::new(width, height);
    let extent = (fit.bounds[2] - fit.bounds[0]).max(fit.bounds[3] - fit.bounds[1]);
    if let Some(mesh) = layers.mesh {
        // A light from over the viewer's right shoulder; two-sided Lambert with ambient.
        let light = normalize(add(add(proj.toward, scale3(proj.up, 0.6)), scale3(proj.right, 0.4)))
            .unwrap_or(proj.toward);
        let projected: Vec<[f32; 3]> = mesh.vertices.iter().map(|v| proj.project(*v)).collect();
        for t in &mesh.triangles {
            let idx = t.map(|i| i as usize);
            if idx.iter().any(|&i| i >= mesh.vertices.len()) {
                continue;
            }
            let [a, b, c] = idx.map(|i| mesh.vertices[i]);
            let n = normalize(cross(sub(b, a), sub(c, a)));
            let shade = n.map_or(0.6, |n| 0.35 + 0.65 * dot(n, light).abs());
            let colour =
                MESH_COLOUR.map(|c| (f32::from(c) * shade).round().clamp(0.0, 255.0) as u8);
            raster.triangle(projected[idx[0]], projected[idx[1]], projected[idx[2]], colour);
        }
    }
    let tolerance = 0.03 * extent.max(1e-6);
    let r = ((width.min(height) as f32 / 300.0).round() as i32).clamp(1, 4);
    for (pts, colour) in &layers.clouds {
        for p in pts.iter() {
            if p.iter().all(|c| c.is_finite()) {
                raster.splat(proj.project(*p), r, tolerance, *colour);
            }
        }
    }
    let mut pixmap = raster.into_pixmap();
    for g in &layers.grasps {
        draw_gripper(&mut pixmap, &proj, gripper, g);
    }
    pixmap
}

fn draw_gripper(pixmap: &mut Pixmap, proj: &Projector, gripper: &GripperGeometry, g: &GraspDraw) {
    let mut pb = PathBuilder::new();
    for corners in gripper_boxes(gripper, &g.pose) {
        let c = corners.map(|p| proj.project(p));
        for (i, j) in BOX_EDGES {
            if c[i].iter().chain(&c[j]).all(|v| v.is_finite()) {
                pb.move_to(c[i][0], c[i][1]);
                pb.line_to(c[j][0], c[j][1]);
            }
        }
    }
    let Some(path) = pb.finish() else {
        return;
    };
    let mut paint = Paint::default();
    paint.set_color(Color::from_rgba8(g.colour[0], g.colour[1], g.colour[2], 255));
    paint.anti_alias = true;
    let stroke = Stroke {
        width: g.line_width.max(0.5),
        line_cap: LineCap::Round,
        line_join: LineJoin::Round,
        ..Stroke::default()
    };
    pixmap.stroke_path(&path, &paint, &stroke, Transform::identity(), None);
}

/// The colour of rank `rank` of `count` (0 = best): green through yellow to red.
pub fn rank_colour(rank: usize, count: usize) -> [u8; 3] {
    let t = if count <= 1 { 0.0 } else { rank as f32 / (count - 1) as f32 };
    let stops: [[f32; 3]; 3] = [[20.0, 170.0, 50.0], [235.0, 190.0, 20.0], [215.0, 40.0, 30.0]];
    let (a, b, f) =
        if t < 0.5 { (stops[0], stops[1], t * 2.0) } else { (stops[1], stops[2], t * 2.0 - 1.0) };
    std::array::from_fn(|k| (a[k] + (b[k] - a[k]) * f).round() as u8)
}

/// Caption height in pixels (title strip above each panel).
const CAPTION_H: u32 = 28;
/// Font scale of captions.
const CAPTION_SCALE: u32 = 2;

fn blank(width: u32, height: u32) -> Result<Pixmap, VizError> {
    check_size(width, height)?;
    let mut p = Pixmap::new(width, height).ok_or(VizError::Size { width, height })?;
    p.fill(Color::from_rgba8(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 255));
    Ok(p)
}

fn swatch(p: &mut Pixmap, x: f32, y: f32, colour: [u8; 3]) {
    let mut paint = Paint::default();
    paint.set_color(Color::from_rgba8(colour[0], colour[1], colour[2], 255));
    if let Some(r) = Rect::from_xywh(x, y, 14.0, 14.0) {
        p.fill_rect(r, &paint, Transform::identity(), None);
    }
}

/// The demo's main picture: the partial `cloud`, a `mesh` with its legend label (the
/// reconstruction) and the `ranked` grasps (best first) coloured by rank, with a `title` and a legend, `width` x `height` pixels.
#[allow(clippy::too_many_arguments)]
pub fn scene_figure(
    mesh: Option<(&TriMesh, &str)>,
    cloud: &[[f32; 3]],
    ranked: &[GraspPose],
    gripper: &GripperGeometry,
    view: &ViewDir,
    title: &str,
    width: u32,
    height: u32,
) -> Result<Pixmap, VizError> {
    let mut out = blank(width, height)?;
    if height <= CAPTION_H + 1 {
        return Err(VizError::Size { width, height });
    }
    let n = ranked.len();
    let grasps = ranked
        .iter()
        .enumerate()
        .rev()
        .map(|(i, pose)| GraspDraw {
            pose: *pose,
            colour: rank_colour(i, n),
            line_width: if i == 0 { 3.0 } else { 1.6 },
        })
        .collect();
    let layers = Layers { mesh: mesh.map(|m| m.0), clouds: vec![(cloud, CLOUD_COLOUR)], grasps };
    let panel = render_panel(&layers, gripper, view, width, height - CAPTION_H, None);
    out.draw_pixmap(
        0,
        CAPTION_H as i32,
        panel.as_ref(),
        &Default::default(),
        Transform::identity(),
        None,
    );
    font::draw_text(&mut out, title, 8.0, 7.0, CAPTION_SCALE, TEXT_COLOUR);
    // Legend, bottom left: cloud, reconstruction, ranks.
    let mut y = height as f32 - 22.0;
    let mut entries: Vec<(String, [u8; 3])> = Vec::new();
    if let Some((_, label)) = mesh {
        entries.push((label.to_string(), MESH_COLOUR));
    }
    entries.push(("partial cloud".into(), CLOUD_COLOUR));
    for i in (0..n.min(10)).rev() {
        entries.push((
            format!("rank {}{}", i + 1, if i == 0 { " (chosen)" } else { "" }),
            rank_colour(i, n),
        ));
    }
    for (label, colour) in entries {
        swatch(&mut out, 8.0, y, colour);
        font::draw_text(&mut out, &label, 28.0, y + 1.0, 2, TEXT_COLOUR);
        y -= 20.0;
    }
    Ok(out)
}

/// The paper's refinement figure: the same object twice, with the grasps `before` refinement in
/// red (left) and `after` it in green (right), framed alike; `width` x `height` pixels in all.
#[allow(clippy::too_many_arguments)]
pub fn refinement_figure(
    mesh: Option<&TriMesh>,
    cloud: &[[f32; 3]],
    before: &[GraspPose],
    after: &[GraspPose],
    gripper: &GripperGeometry,
    view: &ViewDir,
    title: &str,
    width: u32,
    height: u32,
) -> Result<Pixmap, VizError> {
    let mut out = blank(width, height)?;
    if height <= 2 * CAPTION_H + 1 || width < 2 {
        return Err(VizError::Size { width, height });
    }
    let draw = |poses: &[GraspPose], colour| {
        poses.iter().map(|pose| GraspDraw { pose: *pose, colour, line_width: 1.6 }).collect()
    };
    let left =
        Layers { mesh, clouds: vec![(cloud, CLOUD_COLOUR)], grasps: draw(before, BEFORE_COLOUR) };
    let right =
        Layers { mesh, clouds: vec![(cloud, CLOUD_COLOUR)], grasps: draw(after, AFTER_COLOUR) };
    let fit = Fit::of(&[&left, &right], gripper, view);
    let half = width / 2;
    let panel_h = height - 2 * CAPTION_H;
    for (i, (layers, caption, colour)) in
        [(&left, "before refinement", BEFORE_COLOUR), (&right, "after refinement", AFTER_COLOUR)]
            .into_iter()
            .enumerate()
    {
        let x0 = i as u32 * half;
        let panel = render_panel(layers, gripper, view, half, panel_h, Some(fit));
        out.draw_pixmap(
            x0 as i32,
            2 * CAPTION_H as i32,
            panel.as_ref(),
            &Default::default(),
            Transform::identity(),
            None,
        );
        swatch(&mut out, x0 as f32 + 8.0, CAPTION_H as f32 + 6.0, colour);
        let text = format!("{caption} ({} grasps)", layers.grasps.len());
        font::draw_text(
            &mut out,
            &text,
            x0 as f32 + 28.0,
            CAPTION_H as f32 + 7.0,
            CAPTION_SCALE,
            TEXT_COLOUR,
        );
    }
    font::draw_text(&mut out, title, 8.0, 7.0, CAPTION_SCALE, TEXT_COLOUR);
    // A divider between the panels.
    let mut paint = Paint::default();
    paint.set_color(Color::from_rgba8(160, 160, 160, 255));
    if let Some(r) =
        Rect::from_xywh(half as f32 - 1.0, CAPTION_H as f32, 2.0, (height - CAPTION_H) as f32)
    {
        out.fill_rect(r, &paint, Transform::identity(), None);
    }
    Ok(out)
}

/// Writes `pixmap` as a PNG at `path`.
pub fn save_png(pixmap: &Pixmap, path: &Path) -> Result<(), VizError> {
    let bytes = pixmap.encode_png().map_err(|e| VizError::Write {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    std::fs::write(path, bytes)
        .map_err(|e| VizError::Write { path: path.display().to_string(), message: e.to_string() })
}

fn to_arr(v: &Vec3) -> [f32; 3] {
    [v.x, v.y, v.z]
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn scale3(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn normalize(a: [f32; 3]) -> Option<[f32; 3]> {
    let n = dot(a, a).sqrt();
    (n.is_finite() && n > 1e-12).then(|| scale3(a, 1.0 / n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use transgrasp_onboard::grasp::Mat3;

    fn rgb(p: &Pixmap, x: u32, y: u32) -> [u8; 3] {
        let c = p.pixel(x, y).unwrap();
        [c.red(), c.green(), c.blue()]
    }

    #[test]
    fn a_mesh_fills_the_middle_and_leaves_the_corners() {
        let cube = TriMesh::cuboid([0.0; 3], [0.05; 3]);
        let layers = Layers { mesh: Some(&cube), ..Layers::default() };
        let p = render_panel(
            &layers,
            &GripperGeometry::FRANKA,
            &ViewDir::orbit(0.0, 0.0),
            100,
            100,
            None,
        );
        assert_ne!(rgb(&p, 50, 50), BACKGROUND);
        assert_eq!(rgb(&p, 1, 1), BACKGROUND);
        // Seen face-on, the cube's square fills the 84 % framed by the 8 % margins.
        assert_ne!(rgb(&p, 10, 50), BACKGROUND);
        assert_eq!(rgb(&p, 6, 50), BACKGROUND);
    }

    #[test]
    fn hidden_points_are_not_drawn_and_visible_ones_are() {
        let cube = TriMesh::cuboid([0.0; 3], [0.05; 3]);
        // Viewer on +x: a point on the +x face is visible, one behind the -x face is not.
        let front = [[0.05f32, 0.0, 0.0]];
        let back = [[-0.2f32, 0.02, 0.02]];
        let layers = Layers {
            mesh: Some(&cube),
            clouds: vec![(&front[..], CLOUD_COLOUR), (&back[..], BEFORE_COLOUR)],
            grasps: vec![],
        };
        let fit = Fit { bounds: [-0.1, -0.1, 0.1, 0.1] };
        let p = render_panel(
            &layers,
            &GripperGeometry::FRANKA,
            &ViewDir::orbit(0.0, 0.0),
            100,
            100,
            Some(fit),
        );
        assert_eq!(rgb(&p, 50, 50), CLOUD_COLOUR);
        // The back point projects to screen (x = y-coordinate 0.02 -> right, up 0.02 -> up).
        let (x, y) = (50 + (0.02 * 420.0f32) as u32, 50 - (0.02 * 420.0f32) as u32);
        assert_ne!(rgb(&p, x, y), BEFORE_COLOUR);
    }

    #[test]
    fn a_grasp_is_drawn_in_its_colour_where_its_fingers_are() {
        // Identity pose: the gripper frame is the scene frame, viewed from +x: screen right is
        // +y, up is +z. The +y finger's box spans y in [w/2, w/2 + 2 * half thickness].
        let g = GripperGeometry::FRANKA;
        let pose =
            GraspPose { rotation: Mat3::identity(), translation: Vec3::zeros(), width: 0.04 };
        let layers = Layers {
            grasps: vec![GraspDraw { pose, colour: AFTER_COLOUR, line_width: 3.0 }],
            ..Layers::default()
        };
        let fit = Fit { bounds: [-0.15, -0.05, 0.15, 0.25] };
        let p = render_panel(&layers, &g, &ViewDir::orbit(0.0, 0.0), 300, 300, Some(fit));
        let proj = Projector::new(&ViewDir::orbit(0.0, 0.0), &fit, 300, 300);
        let fb = g.finger_box(Finger::Positive, 0.04);
        // The finger box's inner edge at mid height.
        let q = proj.project([0.0, fb.min()[1], fb.center[2]]);
        assert_eq!(rgb(&p, q[0].round() as u32, q[1].round() as u32), AFTER_COLOUR);
        assert_eq!(rgb(&p, 2, 2), BACKGROUND);
    }

    #[test]
    fn figures_have_their_size_and_reject_bad_sizes() {
        let cube = TriMesh::cuboid([0.0; 3], [0.05; 3]);
        let pose = GraspPose {
            rotation: Mat3::identity(),
            translation: Vec3::new(0.0, 0.0, -0.15),
            width: 0.1,
        };
        let g = GripperGeometry::FRANKA;
        let view = ViewDir::orbit(30.0, 20.0);
        let f = scene_figure(Some((&cube, "cube")), &[], &[pose, pose], &g, &view, "t", 320, 240)
            .unwrap();
        assert_eq!((f.width(), f.height()), (320, 240));
        let r = refinement_figure(Some(&cube), &[], &[pose], &[pose], &g, &view, "t", 400, 200)
            .unwrap();
        assert_eq!((r.width(), r.height()), (400, 200));
        assert!(scene_figure(None, &[], &[], &g, &view, "t", 0, 10).is_err());
        assert!(refinement_figure(None, &[], &[], &[], &g, &view, "t", 100, 20).is_err());
    }

    #[test]
    fn rank_colours_run_from_green_to_red() {
        let best = rank_colour(0, 5);
        let worst = rank_colour(4, 5);
        assert!(best[1] > best[0] && worst[0] > worst[1]);
        assert_eq!(rank_colour(0, 1), best);
    }
}
