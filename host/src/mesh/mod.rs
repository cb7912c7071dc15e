//! Triangle meshes: the one mesh type of the host, its IO, validation and signed distance.
//!
//! Vertices are `f32` metres (object frame) or shape-space units, triangles are counter-clockwise
//! seen from outside (outward normals by the right-hand rule).
//!
//! File names say what they compute:
//! - [`io`]: load OBJ / STL / PLY, save OBJ / STL / PLY, by file extension;
//! - [`ply`]: the PLY reader and writer shared by meshes and point clouds;
//! - [`clean`]: welding coincident vertices, dropping degenerate triangles, the [`MeshReport`]
//!   (open, non-manifold, orientation, volume) and the transform into the object frame;
//! - [`winding`]: the fast hierarchical generalised winding number (Barill et al. 2018);
//! - [`inside_ray_parity`]: an independent inside test (ray parity, majority vote) to check it;
//! - [`sdf`]: [`MeshSdf`], the signed distance of an arbitrary mesh (parry's BVH for the distance,
//!   the winding number for the sign).

pub mod clean;
pub mod inside_ray_parity;
pub mod io;
pub mod marching;
pub mod ply;
pub mod sdf;
pub mod winding;

use std::path::PathBuf;

pub use clean::{CleanStats, MeshReport, ObjectFrame, UpAxis, clean_mesh, to_object_frame};
pub use io::{load_mesh, save_mesh};
pub use sdf::MeshSdf;

/// An indexed triangle mesh.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<[f32; 3]>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

/// Why a mesh could not be read, written or used. Every message names the file, the problem and
/// what to do about it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MeshError {
    /// The file could not be opened or read.
    #[error("cannot read mesh {path}: {source}; check that the path exists and is readable")]
    Read {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// The file could not be created or written.
    #[error("cannot write mesh {path}: {source}; check that the folder exists and is writable")]
    Write {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// The extension names no mesh format this program reads or writes.
    #[error(
        "{path}: unsupported mesh file extension {extension:?}; use .obj, .stl or .ply (convert \
         other formats first, e.g. with meshlab or blender)"
    )]
    UnsupportedExtension {
        /// The file.
        path: PathBuf,
        /// The extension found (empty when there is none).
        extension: String,
    },
    /// The file is not a valid file of its format.
    #[error("{path} is not a valid {format} file: {detail}; re-export the mesh or check the file")]
    Parse {
        /// The file.
        path: PathBuf,
        /// "OBJ", "STL" or "PLY".
        format: &'static str,
        /// What was wrong, where.
        detail: String,
    },
    /// The file holds no triangles.
    #[error(
        "{path} holds no triangles (empty file, or points and lines only); export the surface as a triangle mesh"
    )]
    Empty {
        /// The file (or a name for an in-memory mesh).
        path: PathBuf,
    },
    /// A vertex coordinate is NaN or infinite.
    #[error("{path}: vertex {index} is not finite ({value:?}); repair or re-export the mesh")]
    NonFiniteVertex {
        /// The file (or a name for an in-memory mesh).
        path: PathBuf,
        /// Index of the vertex.
        index: usize,
        /// Its coordinates.
        value: [f32; 3],
    },
    /// A triangle refers to a vertex that does not exist.
    #[error(
        "{path}: triangle {triangle} uses vertex {vertex} but there are only {vertex_count} \
         vertices; the file is truncated or corrupt"
    )]
    IndexOutOfRange {
        /// The file (or a name for an in-memory mesh).
        path: PathBuf,
        /// Index of the triangle.
        triangle: usize,
        /// The bad vertex index.
        vertex: u32,
        /// Number of vertices.
        vertex_count: usize,
    },
    /// Every triangle has zero area: there is no surface.
    #[error(
        "{path}: all {triangles} triangles have zero area (collapsed to lines or points); the \
         mesh holds no surface, re-export it"
    )]
    ZeroArea {
        /// The file (or a name for an in-memory mesh).
        path: PathBuf,
        /// Number of triangles in the input.
        triangles: usize,
    },
}

impl TriMesh {
    /// A mesh from vertices and triangles.
    pub fn new(vertices: Vec<[f32; 3]>, triangles: Vec<[u32; 3]>) -> Self {
        Self { vertices, triangles }
    }

    /// Checks what every consumer of a mesh relies on: at least one triangle, finite vertices,
    /// indices in range. `name` names the mesh in the error (a path or a label).
    pub fn validate(&self, name: impl Into<PathBuf>) -> Result<(), MeshError> {
        let path = name.into();
        if self.triangles.is_empty() {
            return Err(MeshError::Empty { path });
        }
        if let Some((index, v)) =
            self.vertices.iter().enumerate().find(|(_, v)| v.iter().any(|c| !c.is_finite()))
        {
            return Err(MeshError::NonFiniteVertex { path, index, value: *v });
        }
        let n = self.vertices.len();
        for (t, tri) in self.triangles.iter().enumerate() {
            if let Some(&v) = tri.iter().find(|&&v| v as usize >= n) {
                return Err(MeshError::IndexOutOfRange {
                    path,
                    triangle: t,
                    vertex: v,
                    vertex_count: n,
                });
            }
        }
        Ok(())
    }

    /// The three corners of triangle `t` (indices must be valid, see [`TriMesh::validate`]).
    #[inline]
    pub fn corners(&self, t: usize) -> [[f32; 3]; 3] {
        let [a, b, c] = self.triangles[t];
        [self.vertices[a as usize], self.vertices[b as usize], self.vertices[c as usize]]
    }

    /// Axis-aligned bounding box `(min, max)` of the vertices, `None` without vertices.
    pub fn bounding_box(&self) -> Option<([f32; 3], [f32; 3])> {
        let first = *self.vertices.first()?;
        Some(self.vertices.iter().fold((first, first), |(mut lo, mut hi), v| {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
            (lo, hi)
        }))
    }

    /// Length of the bounding-box diagonal (0 without vertices).
    pub fn diagonal(&self) -> f32 {
        self.bounding_box().map_or(0.0, |(lo, hi)| norm(sub(hi, lo)))
    }

    /// The largest distance between vertex `i` of `self` and vertex `i` of `other` (the same
    /// mesh moved: how far the motion took any vertex); `None` when the vertex counts differ.
    pub fn largest_vertex_offset(&self, other: &TriMesh) -> Option<f32> {
        (self.vertices.len() == other.vertices.len()).then(|| {
            let offsets = self.vertices.iter().zip(&other.vertices);
            offsets.map(|(a, b)| norm(sub(*a, *b))).fold(0.0f32, f32::max)
        })
    }

    /// Area vector of triangle `t`: half the cross product, its length is the area and its
    /// direction the (right-hand rule) normal.
    #[inline]
    pub fn area_vector(&self, t: usize) -> [f32; 3] {
        let [a, b, c] = self.corners(t);
        scale(cross(sub(b, a), sub(c, a)), 0.5)
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len()).map(|t| f64::from(norm(self.area_vector(t)))).sum()
    }

    /// Signed enclosed volume by the divergence theorem: positive for a closed, outward-oriented
    /// mesh, negative when it is inside out, meaningless for an open one.
    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|tri| {
                let [a, b, c] = tri.map(|i| self.vertices[i as usize].map(f64::from));
                let cr = [
                    b[1] * c[2] - b[2] * c[1],
                    b[2] * c[0] - b[0] * c[2],
                    b[0] * c[1] - b[1] * c[0],
                ];
                (a[0] * cr[0] + a[1] * cr[1] + a[2] * cr[2]) / 6.0
            })
            .sum()
    }

    /// Unit normals of the triangles (zero for a degenerate triangle).
    pub fn triangle_normals(&self) -> Vec<[f32; 3]> {
        (0..self.triangles.len()).map(|t| normalize(self.area_vector(t))).collect()
    }

    /// Area-weighted unit vertex normals (zero for an unused vertex).
    pub fn vertex_normals(&self) -> Vec<[f32; 3]> {
        let mut acc = vec![[0.0f32; 3]; self.vertices.len()];
        for (t, tri) in self.triangles.iter().enumerate() {
            let a = self.area_vector(t);
            for &v in tri {
                acc[v as usize] = add(acc[v as usize], a);
            }
        }
        acc.into_iter().map(normalize).collect()
    }

    /// The mesh with every vertex mapped by `f`.
    pub fn map_vertices(&self, f: impl Fn([f32; 3]) -> [f32; 3]) -> TriMesh {
        TriMesh {
            vertices: self.vertices.iter().map(|&v| f(v)).collect(),
            triangles: self.triangles.clone(),
        }
    }

    /// The mesh with every triangle reversed (normals flipped).
    pub fn flipped(&self) -> TriMesh {
        TriMesh {
            vertices: self.vertices.clone(),
            triangles: self.triangles.iter().map(|&[a, b, c]| [a, c, b]).collect(),
        }
    }

    /// An axis-aligned box with outward triangles, centred at `center` with half extents `half`
    /// (12 triangles, 8 vertices): the simplest closed mesh, for tests and examples.
    pub fn cuboid(center: [f32; 3], half: [f32; 3]) -> TriMesh {
        let mut vertices = Vec::with_capacity(8);
        for i in 0..8u32 {
            let s = |bit: u32| if i & bit != 0 { 1.0 } else { -1.0 };
            vertices.push([
                center[0] + s(1) * half[0],
                center[1] + s(2) * half[1],
                center[2] + s(4) * half[2],
            ]);
        }
        // Vertex i has x from bit 0, y from bit 1, z from bit 2.
        let triangles = vec![
            [0, 2, 1],
            [1, 2, 3], // z-
            [4, 5, 6],
            [5, 7, 6], // z+
            [0, 1, 4],
            [1, 5, 4], // y-
            [2, 6, 3],
            [3, 6, 7], // y+
            [0, 4, 2],
            [2, 4, 6], // x-
            [1, 3, 5],
            [3, 7, 5], // x+
        ];
        TriMesh { vertices, triangles }
    }

    /// A UV sphere with outward triangles (`rings` >= 2 latitude bands, `segments` >= 3
    /// longitudes), for tests and examples.
    pub fn uv_sphere(center: [f32; 3], radius: f32, rings: u32, segments: u32) -> TriMesh {
        let rings = rings.max(2);
        let segments = segments.max(3);
        let mut vertices = vec![[center[0], center[1], center[2] + radius]];
        for r in 1..rings {
            let theta = std::f32::consts::PI * r as f32 / rings as f32;
            for s in 0..segments {
                let phi = std::f32::consts::TAU * s as f32 / segments as f32;
                vertices.push([
                    center[0] + radius * theta.sin() * phi.cos(),
                    center[1] + radius * theta.sin() * phi.sin(),
                    center[2] + radius * theta.cos(),
                ]);
            }
        }
        vertices.push([center[0], center[1], center[2] - radius]);
        let south = vertices.len() as u32 - 1;
        let ring = |r: u32, s: u32| 1 + (r - 1) * segments + (s % segments);
        let mut triangles = Vec::new();
        for s in 0..segments {
            triangles.push([0, ring(1, s), ring(1, s + 1)]);
            triangles.push([south, ring(rings - 1, s + 1), ring(rings - 1, s)]);
        }
        for r in 1..rings - 1 {
            for s in 0..segments {
                let (a, b, c, d) = (ring(r, s), ring(r, s + 1), ring(r + 1, s), ring(r + 1, s + 1));
                triangles.push([a, c, d]);
                triangles.push([a, d, b]);
            }
        }
        TriMesh { vertices, triangles }
    }
}

// Small vector helpers on `[f32; 3]`, shared by the mesh, sample and render modules.
#[inline]
pub(crate) fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
pub(crate) fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
pub(crate) fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline]
pub(crate) fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
pub(crate) fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
#[inline]
pub(crate) fn norm(a: [f32; 3]) -> f32 {
    dot(a, a).sqrt()
}
#[inline]
pub(crate) fn normalize(a: [f32; 3]) -> [f32; 3] {
    let n = norm(a);
    if n > 0.0 { scale(a, 1.0 / n) } else { [0.0; 3] }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tolerance of closed-form areas and volumes of the test meshes.
    const GEOMETRY_TOLERANCE: f64 = 1e-5;

    #[test]
    fn cuboid_is_closed_outward_with_the_right_volume_and_area() {
        let m = TriMesh::cuboid([0.1, 0.0, -0.2], [0.5, 1.0, 1.5]);
        assert!((m.signed_volume() - 6.0).abs() < GEOMETRY_TOLERANCE);
        assert!((m.area() - 22.0).abs() < GEOMETRY_TOLERANCE);
        assert!((m.flipped().signed_volume() + 6.0).abs() < GEOMETRY_TOLERANCE);
        let (lo, hi) = m.bounding_box().unwrap();
        assert_eq!(lo, [-0.4, -1.0, -1.7]);
        assert_eq!(hi, [0.6, 1.0, 1.3]);
    }

    #[test]
    fn uv_sphere_volume_approaches_the_ball() {
        let m = TriMesh::uv_sphere([0.0; 3], 1.0, 64, 128);
        let ball = 4.0 / 3.0 * std::f64::consts::PI;
        assert!(m.signed_volume() > 0.99 * ball && m.signed_volume() < ball);
        for (v, n) in m.vertices.iter().zip(m.vertex_normals()) {
            assert!(dot(*v, n) > 0.99, "vertex normals point outward");
        }
    }

    #[test]
    fn validate_names_each_problem() {
        let good = TriMesh::cuboid([0.0; 3], [1.0; 3]);
        assert!(good.validate("box").is_ok());
        assert!(matches!(TriMesh::default().validate("e"), Err(MeshError::Empty { .. })));
        let mut nan = good.clone();
        nan.vertices[3][1] = f32::NAN;
        assert!(matches!(nan.validate("n"), Err(MeshError::NonFiniteVertex { index: 3, .. })));
        let mut bad = good;
        bad.triangles[2][0] = 99;
        let err = bad.validate("b").unwrap_err();
        assert!(matches!(err, MeshError::IndexOutOfRange { triangle: 2, vertex: 99, .. }));
        assert!(err.to_string().contains("truncated or corrupt"));
    }
}
