//! Repair and inspection of imported meshes: weld coincident vertices, drop degenerate
//! triangles, report what is open or non-manifold, and move the mesh into the object frame.
//!
//! Scanned meshes arrive with vertices split along texture seams: the same position appears once
//! per UV island, so before welding every seam looks like a boundary. [`clean_mesh`] welds
//! (within a tolerance relative to the bounding-box diagonal), drops triangles that collapse or
//! have zero area, and removes unused vertices; [`MeshReport`] then says whether the result is
//! watertight, edge-manifold and consistently oriented.

use std::collections::HashMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{MeshError, TriMesh, norm, sub};

/// Vertices closer than this fraction of the bounding-box diagonal are welded into one.
pub const WELD_RELATIVE_TOLERANCE: f32 = 1e-6;

/// Triangles with area below this fraction of the squared bounding-box diagonal are degenerate.
pub const DEGENERATE_RELATIVE_AREA: f64 = 1e-14;

/// What [`clean_mesh`] changed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CleanStats {
    /// Vertices in the input.
    pub vertices_before: usize,
    /// Vertices after welding and removing unused ones.
    pub vertices_after: usize,
    /// Triangles in the input.
    pub triangles_before: usize,
    /// Triangles kept.
    pub triangles_after: usize,
    /// Vertices merged into another by welding.
    pub welded_vertices: usize,
    /// Triangles dropped because welding made two of their corners one vertex, or with zero area.
    pub degenerate_triangles: usize,
    /// Vertices no triangle used (removed).
    pub unused_vertices: usize,
}

/// Merges vertices closer than `tolerance` (0: identical positions only). Returns the welded
/// mesh (triangles re-indexed, possibly degenerate) and the number of vertices merged. The first
/// vertex of a cluster represents it, so the result is deterministic.
pub fn weld(mesh: &TriMesh, tolerance: f32) -> (TriMesh, usize) {
    let mut remap = vec![0u32; mesh.vertices.len()];
    let mut kept: Vec<[f32; 3]> = Vec::with_capacity(mesh.vertices.len());
    if tolerance > 0.0 {
        let cell = |v: [f32; 3]| v.map(|c| (c / tolerance).floor() as i64);
        let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::with_capacity(mesh.vertices.len());
        for (i, &v) in mesh.vertices.iter().enumerate() {
            let c = cell(v);
            let mut found = None;
            'search: for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(list) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz])
                            && let Some(&k) =
                                list.iter().find(|&&k| norm(sub(kept[k as usize], v)) <= tolerance)
                        {
                            found = Some(k);
                            break 'search;
                        }
                    }
                }
            }
            remap[i] = match found {
                Some(k) => k,
                None => {
                    let k = kept.len() as u32;
                    kept.push(v);
                    grid.entry(c).or_default().push(k);
                    k
                }
            };
        }
    } else {
        let mut exact: HashMap<[u32; 3], u32> = HashMap::with_capacity(mesh.vertices.len());
        for (i, &v) in mesh.vertices.iter().enumerate() {
            // +0.0 and -0.0 are one position.
            let key = v.map(|c| if c == 0.0 { 0 } else { c.to_bits() });
            remap[i] = *exact.entry(key).or_insert_with(|| {
                kept.push(v);
                kept.len() as u32 - 1
            });
        }
    }
    let merged = mesh.vertices.len() - kept.len();
    let triangles = mesh.triangles.iter().map(|t| t.map(|v| remap[v as usize])).collect();
    (TriMesh { vertices: kept, triangles }, merged)
}

/// Welds coincident vertices, drops degenerate triangles and unused vertices. The input must pass
/// [`TriMesh::validate`]; `name` names it in errors. Fails with [`MeshError::ZeroArea`] when no
/// triangle with area is left.
pub fn clean_mesh(
    mesh: &TriMesh,
    name: impl Into<PathBuf>,
) -> Result<(TriMesh, CleanStats), MeshError> {
    let name = name.into();
    mesh.validate(name.clone())?;
    let diag = mesh.diagonal();
    let (welded, welded_vertices) = weld(mesh, WELD_RELATIVE_TOLERANCE * diag);
    let min_area = DEGENERATE_RELATIVE_AREA * f64::from(diag) * f64::from(diag);
    let mut triangles = Vec::with_capacity(welded.triangles.len());
    for (t, &[a, b, c]) in welded.triangles.iter().enumerate() {
        if a == b || b == c || a == c {
            continue;
        }
        if f64::from(norm(welded.area_vector(t))) <= min_area {
            continue;
        }
        triangles.push([a, b, c]);
    }
    if triangles.is_empty() {
        return Err(MeshError::ZeroArea { path: name, triangles: mesh.triangles.len() });
    }
    let degenerate_triangles = mesh.triangles.len() - triangles.len();
    // Compact: keep used vertices in their order.
    let mut new_index = vec![u32::MAX; welded.vertices.len()];
    let mut vertices = Vec::with_capacity(welded.vertices.len());
    for t in &mut triangles {
        for v in t.iter_mut() {
            if new_index[*v as usize] == u32::MAX {
                new_index[*v as usize] = vertices.len() as u32;
                vertices.push(welded.vertices[*v as usize]);
            }
            *v = new_index[*v as usize];
        }
    }
    let stats = CleanStats {
        vertices_before: mesh.vertices.len(),
        vertices_after: vertices.len(),
        triangles_before: mesh.triangles.len(),
        triangles_after: triangles.len(),
        welded_vertices,
        degenerate_triangles,
        unused_vertices: welded.vertices.len() - vertices.len(),
    };
    Ok((TriMesh { vertices, triangles }, stats))
}

/// Topology and orientation of a mesh.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeshReport {
    /// Vertices.
    pub vertices: usize,
    /// Triangles.
    pub triangles: usize,
    /// Undirected edges.
    pub edges: usize,
    /// Edges used by one triangle only (the rims of holes).
    pub boundary_edges: usize,
    /// Edges used by more than two triangles.
    pub non_manifold_edges: usize,
    /// Edges shared by two triangles that traverse it in the same direction (a flipped
    /// neighbour): zero for a consistently oriented mesh.
    pub inconsistent_edges: usize,
    /// Connected components (triangles connected through shared vertices).
    pub components: usize,
    /// Surface area.
    pub area: f64,
    /// Signed volume (divergence theorem): positive when outward, meaningful when watertight.
    pub signed_volume: f64,
}

impl MeshReport {
    /// Inspects `mesh` (indices must be valid).
    pub fn of(mesh: &TriMesh) -> Self {
        // (min, max, forward?) per triangle edge, sorted so the uses of one edge are adjacent.
        let mut edges: Vec<(u32, u32, bool)> = Vec::with_capacity(mesh.triangles.len() * 3);
        for &[a, b, c] in &mesh.triangles {
            for (u, v) in [(a, b), (b, c), (c, a)] {
                edges.push((u.min(v), u.max(v), u < v));
            }
        }
        edges.sort_unstable();
        let (mut unique, mut boundary, mut non_manifold, mut inconsistent) = (0, 0, 0, 0);
        let mut i = 0;
        while i < edges.len() {
            let mut j = i + 1;
            while j < edges.len() && edges[j].0 == edges[i].0 && edges[j].1 == edges[i].1 {
                j += 1;
            }
            unique += 1;
            match j - i {
                1 => boundary += 1,
                2 => {
                    if edges[i].2 == edges[i + 1].2 {
                        inconsistent += 1;
                    }
                }
                _ => non_manifold += 1,
            }
            i = j;
        }
        // Union-find over vertices.
        let mut parent: Vec<u32> = (0..mesh.vertices.len() as u32).collect();
        fn find(parent: &mut [u32], mut x: u32) -> u32 {
            while parent[x as usize] != x {
                parent[x as usize] = parent[parent[x as usize] as usize];
                x = parent[x as usize];
            }
            x
        }
        for &[a, b, c] in &mesh.triangles {
            let ra = find(&mut parent, a);
            for v in [b, c] {
                let rv = find(&mut parent, v);
                if rv != ra {
                    parent[rv as usize] = ra;
                }
            }
        }
        let mut used = vec![false; mesh.vertices.len()];
        mesh.triangles.iter().flatten().for_each(|&v| used[v as usize] = true);
        let components = (0..mesh.vertices.len() as u32)
            .filter(|&v| used[v as usize] && find(&mut parent, v) == v)
            .count();
        MeshReport {
            vertices: mesh.vertices.len(),
            triangles: mesh.triangles.len(),
            edges: unique,
            boundary_edges: boundary,
            non_manifold_edges: non_manifold,
            inconsistent_edges: inconsistent,
            components,
            area: mesh.area(),
            signed_volume: mesh.signed_volume(),
        }
    }

    /// Closed and edge-manifold: every edge is shared by exactly two triangles.
    pub fn is_watertight(&self) -> bool {
        self.boundary_edges == 0 && self.non_manifold_edges == 0
    }

    /// Neighbouring triangles agree on orientation.
    pub fn is_consistently_oriented(&self) -> bool {
        self.inconsistent_edges == 0
    }

    /// Consistently oriented with a positive signed volume (normals point out).
    pub fn is_outward(&self) -> bool {
        self.is_consistently_oriented() && self.signed_volume > 0.0
    }
}

/// Which axis of a file points up.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    /// z up (the project's convention, scans in `shared/meshes/real/`).
    #[default]
    Z,
    /// y up (ShapeNet, most OBJ exporters): rotated +90 degrees about x, so +y becomes +z.
    Y,
}

/// The transform from a file's frame into the object frame: `p_object = rotation * p_file +
/// translation`, and the object's size (bounding-box diagonal in the object frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObjectFrame {
    /// Rotation, row-major (rows are the object axes in file coordinates).
    pub rotation: [[f32; 3]; 3],
    /// Translation (metres).
    pub translation: [f32; 3],
    /// Bounding-box diagonal (metres): divide by it to reach shape space.
    pub size: f32,
}

impl ObjectFrame {
    /// Maps a point of the file's frame into the object frame.
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + self.translation[i])
    }

    /// The transform as an isometry (file frame -> object frame).
    pub fn isometry(&self) -> nalgebra::Isometry3<f32> {
        let r = &self.rotation;
        let m = nalgebra::Matrix3::new(
            r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
        );
        let rot = nalgebra::UnitQuaternion::from_matrix(&m);
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(nalgebra::Vector3::from(self.translation)),
            rot,
        )
    }
}

/// Brings a mesh into the object frame (ARCHITECTURE: z up, origin at the centre of the bounding
/// box, size = bounding-box diagonal): rotates `up` onto +z, then centres the bounding box.
/// Fails on a mesh with no extent (all vertices at one point).
pub fn to_object_frame(
    mesh: &TriMesh,
    up: UpAxis,
    name: impl Into<PathBuf>,
) -> Result<(TriMesh, ObjectFrame), MeshError> {
    let name = name.into();
    mesh.validate(name.clone())?;
    let rotation = match up {
        UpAxis::Z => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        // (x, y, z) -> (x, -z, y)
        UpAxis::Y => [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
    };
    let rotate = ObjectFrame { rotation, translation: [0.0; 3], size: 0.0 };
    let rotated = mesh.map_vertices(|p| rotate.apply(p));
    let Some((lo, hi)) = rotated.bounding_box() else {
        return Err(MeshError::Empty { path: name });
    };
    let size = norm(sub(hi, lo));
    if size <= 0.0 || !size.is_finite() {
        return Err(MeshError::ZeroArea { path: name, triangles: mesh.triangles.len() });
    }
    let center = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
    let frame = ObjectFrame { rotation, translation: center.map(|c| -c), size };
    let out = mesh.map_vertices(|p| frame.apply(p));
    Ok((out, frame))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tolerance of positions after the object-frame transform.
    const FRAME_TOLERANCE: f32 = 1e-6;

    /// A box whose 6 faces each have their own 4 vertices (as texture seams split a scan).
    fn seamed_box() -> TriMesh {
        let b = TriMesh::cuboid([0.0; 3], [1.0, 2.0, 3.0]);
        let mut m = TriMesh::default();
        for pair in b.triangles.chunks(2) {
            let base = m.vertices.len() as u32;
            let mut local: Vec<u32> = Vec::new();
            let mut tris = Vec::new();
            for t in pair {
                tris.push(t.map(|v| {
                    let k = local.iter().position(|&x| x == v).unwrap_or_else(|| {
                        local.push(v);
                        local.len() - 1
                    });
                    base + k as u32
                }));
            }
            m.vertices.extend(local.iter().map(|&v| b.vertices[v as usize]));
            m.triangles.extend(tris);
        }
        m
    }

    #[test]
    fn welding_closes_texture_seams() {
        let m = seamed_box();
        assert_eq!(m.vertices.len(), 24);
        let before = MeshReport::of(&m);
        assert_eq!(before.boundary_edges, 24);
        assert_eq!(before.components, 6);
        let (clean, stats) = clean_mesh(&m, "box").unwrap();
        assert_eq!(stats.vertices_after, 8);
        assert_eq!(stats.welded_vertices, 16);
        let r = MeshReport::of(&clean);
        assert!(r.is_watertight() && r.is_outward(), "{r:?}");
        assert_eq!(r.components, 1);
        assert_eq!(r.edges, 18);
    }

    #[test]
    fn tolerant_weld_merges_near_points_only() {
        let m = TriMesh::new(
            vec![[0.0; 3], [1e-7, 0.0, 0.0], [1.0, 0.0, 0.0], [-0.0, 0.0, 0.0]],
            vec![],
        );
        assert_eq!(weld(&m, 1e-6).0.vertices.len(), 2);
        assert_eq!(weld(&m, 0.0).0.vertices.len(), 3);
    }

    #[test]
    fn report_finds_holes_flips_and_fins() {
        let b = TriMesh::cuboid([0.0; 3], [1.0; 3]);
        let mut open = b.clone();
        open.triangles.pop();
        let r = MeshReport::of(&open);
        assert_eq!(r.boundary_edges, 3);
        assert!(!r.is_watertight());
        let mut flipped = b.clone();
        flipped.triangles[0] =
            [flipped.triangles[0][0], flipped.triangles[0][2], flipped.triangles[0][1]];
        let r = MeshReport::of(&flipped);
        assert_eq!(r.inconsistent_edges, 3);
        assert!(r.is_watertight() && !r.is_consistently_oriented());
        let mut fin = b.clone();
        fin.vertices.push([5.0, 5.0, 5.0]);
        fin.triangles.push([0, 1, 8]);
        let r = MeshReport::of(&fin);
        assert_eq!(r.non_manifold_edges, 1);
        assert!(MeshReport::of(&b.flipped()).signed_volume < 0.0);
    }

    #[test]
    fn degenerate_triangles_are_dropped_and_all_degenerate_is_an_error() {
        let mut m = TriMesh::cuboid([0.0; 3], [1.0; 3]);
        m.triangles.push([0, 0, 1]);
        m.vertices.push([2.0, -1.0, -1.0]);
        m.vertices.push([3.0, -1.0, -1.0]);
        m.triangles.push([0, 8, 9]); // collinear
        let (clean, stats) = clean_mesh(&m, "m").unwrap();
        assert_eq!(stats.degenerate_triangles, 2);
        assert_eq!(clean.triangles.len(), 12);
        assert_eq!(stats.unused_vertices, 2);
        let line = TriMesh::new(vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], vec![[0, 1, 2]]);
        let e = clean_mesh(&line, "line.obj").unwrap_err();
        assert!(matches!(e, MeshError::ZeroArea { .. }));
        assert!(e.to_string().contains("line.obj"));
    }

    #[test]
    fn object_frame_centres_rotates_and_sizes() {
        let m = TriMesh::cuboid([1.0, 2.0, 3.0], [0.1, 0.2, 0.3]);
        let (o, f) = to_object_frame(&m, UpAxis::Z, "m").unwrap();
        let (lo, hi) = o.bounding_box().unwrap();
        for k in 0..3 {
            assert!((lo[k] + hi[k]).abs() < FRAME_TOLERANCE);
        }
        let expected = (0.2f32 * 0.2 + 0.4 * 0.4 + 0.6 * 0.6).sqrt();
        assert!((f.size - expected).abs() < FRAME_TOLERANCE);
        // y up: the tall file axis (y) becomes z.
        let tall_y = TriMesh::cuboid([0.0; 3], [0.1, 0.5, 0.2]);
        let (o, f) = to_object_frame(&tall_y, UpAxis::Y, "y").unwrap();
        let (lo, hi) = o.bounding_box().unwrap();
        assert!((hi[2] - lo[2] - 1.0).abs() < FRAME_TOLERANCE);
        assert!(o.signed_volume() > 0.0, "a rotation keeps orientation");
        let iso = f.isometry();
        let p = iso * nalgebra::Point3::new(0.1, 0.5, 0.2);
        let q = f.apply([0.1, 0.5, 0.2]);
        assert!((p.x - q[0]).abs() + (p.y - q[1]).abs() + (p.z - q[2]).abs() < FRAME_TOLERANCE);
        let point = TriMesh::new(vec![[1.0; 3]; 3], vec![[0, 1, 2]]);
        assert!(to_object_frame(&point, UpAxis::Z, "p").is_err());
    }
}
