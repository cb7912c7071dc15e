//! Triangle meshes: the one mesh type of the host, its IO, validation and signed distance.
//!
//! Vertices are `f32` metres (object frame) or shape-space units, triangles are counter-clockwise
//! seen from outside (outward normals by the right-hand rule).

/// An indexed triangle mesh.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<[f32; 3]>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}
