//! Surface extraction from any scalar field on a regular grid: marching tetrahedra.
//!
//! Each grid cube is split into the six tetrahedra of the Kuhn (Freudenthal) triangulation, all
//! sharing the cube's main diagonal; neighbouring cubes split their common faces along the same
//! diagonal, so the tetrahedra form one conforming mesh of the box. The extracted surface is
//! the zero level set of the field's piecewise-linear interpolant over that mesh, with every
//! grid vertex classified strictly (value < 0 inside, >= 0 outside, so no vertex lies on the
//! surface). The level set of a piecewise-linear function at a value no vertex takes is a
//! closed 2-manifold, so the mesh is watertight and edge-manifold by construction, with no
//! ambiguous cases (the reason marching cubes needs special tables). Vertices on the grid's
//! outer layer count as outside, which closes the surface even when the field is negative on
//! the box boundary. Surface vertices are shared through their grid edge, and each triangle
//! is oriented combinatorially from the tetrahedron's orientation, so normals point from
//! negative to positive (outward for a signed distance).
//!
//! Narrow band: for a field with a known Lipschitz bound L (1 for a distance field), blocks of
//! 8^3 cells whose centre value exceeds L times the block's half-diagonal cannot contain the
//! surface and are skipped, which cuts evaluations from O(n^3) to about O(n^2).
//!
//! The field is any `FnMut(&[[f32; 3]]) -> Vec<f32>` (batched, so a network evaluates blocks of
//! points), or an [`Sdf`] through [`march_sdf`].

use std::collections::HashMap;

use rustc_hash::FxHashMap;

use transgrasp_onboard::{Sdf, Vec3};

use super::TriMesh;

/// Cells per block side of the narrow-band test.
const BLOCK: usize = 8;
/// Points per call of the field.
const BATCH: usize = 4096;
/// Largest grid accepted (cells), about 1.3 GB of vertex values.
pub const MAX_CELLS: usize = 320_000_000;
/// Interpolation parameters are kept in [T_MIN, 1 - T_MIN] so no two surface vertices coincide.
const T_MIN: f32 = 1.0e-4;

/// Why a grid or a field could not be meshed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MarchError {
    /// The box is empty, inverted or not finite, or the cell size is not positive.
    #[error("invalid meshing grid: {0}")]
    InvalidGrid(&'static str),
    /// The grid has more cells than [`MAX_CELLS`].
    #[error(
        "meshing grid of {cells} cells is larger than the limit of {MAX_CELLS}; lower the resolution"
    )]
    TooLarge {
        /// Number of cells requested.
        cells: usize,
    },
    /// The field returned the wrong number of values.
    #[error("the field returned {got} values for {expected} points")]
    FieldLength {
        /// Points passed.
        expected: usize,
        /// Values returned.
        got: usize,
    },
    /// The field returned NaN.
    #[error("the field returned NaN at ({0}, {1}, {2})")]
    NotANumber(f32, f32, f32),
}

/// A regular grid of cubic cells over a box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// Position of vertex (0, 0, 0).
    pub origin: [f32; 3],
    /// Cell edge length.
    pub cell: f32,
    /// Number of cells along x, y, z.
    pub cells: [usize; 3],
}

impl Grid {
    /// A grid covering `[min, max]` with `resolution` cells along the longest side.
    pub fn new(min: [f32; 3], max: [f32; 3], resolution: usize) -> Result<Self, MarchError> {
        if resolution == 0 {
            return Err(MarchError::InvalidGrid("resolution must be at least 1"));
        }
        let longest = (0..3).map(|k| max[k] - min[k]).fold(0.0f32, f32::max);
        Self::with_cell(min, max, longest / resolution as f32)
    }

    /// A grid of cells of edge `cell` covering `[min, max]` (rounded up to whole cells).
    pub fn with_cell(min: [f32; 3], max: [f32; 3], cell: f32) -> Result<Self, MarchError> {
        if !(cell.is_finite() && cell > 0.0) {
            return Err(MarchError::InvalidGrid("the cell size must be positive and finite"));
        }
        let mut cells = [0usize; 3];
        for k in 0..3 {
            let span = max[k] - min[k];
            if !(span.is_finite() && min[k].is_finite() && span > 0.0) {
                return Err(MarchError::InvalidGrid("the box must be finite and non-empty"));
            }
            cells[k] = ((span / cell).ceil() as usize).max(1);
        }
        let total = cells[0].saturating_mul(cells[1]).saturating_mul(cells[2]);
        if total > MAX_CELLS {
            return Err(MarchError::TooLarge { cells: total });
        }
        Ok(Self { origin: min, cell, cells })
    }

    fn vertex_dims(&self) -> [usize; 3] {
        [self.cells[0] + 1, self.cells[1] + 1, self.cells[2] + 1]
    }

    fn position(&self, i: usize, j: usize, k: usize) -> [f32; 3] {
        [
            self.origin[0] + i as f32 * self.cell,
            self.origin[1] + j as f32 * self.cell,
            self.origin[2] + k as f32 * self.cell,
        ]
    }
}

/// Cube corner c has offset (c & 1, (c >> 1) & 1, (c >> 2) & 1).
const fn corner_offset(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// The six Kuhn tetrahedra of a cube as corner indices, each positively oriented.
const TETS: [[usize; 4]; 6] = {
    // Axis permutations (i, j, k): tet (0, e_i, e_i + e_j, 1 1 1). Its orientation is the
    // permutation's sign; odd ones get their last two vertices swapped.
    let perms = [[0, 1, 2], [1, 2, 0], [2, 0, 1], [0, 2, 1], [2, 1, 0], [1, 0, 2]];
    let mut out = [[0usize; 4]; 6];
    let mut n = 0;
    while n < 6 {
        let p = perms[n];
        let a = 1usize << p[0];
        let b = a | (1usize << p[1]);
        out[n] = if n < 3 { [0, a, b, 7] } else { [0, a, 7, b] };
        n += 1;
    }
    out
};

/// Even permutations of a tetrahedron that bring vertex i first (one vertex on its own side).
const SINGLE: [[usize; 4]; 4] = [[0, 1, 2, 3], [1, 0, 3, 2], [2, 0, 1, 3], [3, 0, 2, 1]];

/// Even permutations that bring the pair {i, j} first (two vertices on each side), indexed by
/// the inside mask.
fn pair_permutation(mask: u8) -> [usize; 4] {
    match mask {
        0b0011 => [0, 1, 2, 3],
        0b0101 => [0, 2, 3, 1],
        0b1001 => [0, 3, 1, 2],
        0b0110 => [1, 2, 0, 3],
        0b1010 => [1, 3, 2, 0],
        _ => [2, 3, 0, 1], // 0b1100
    }
}

struct Builder<'g> {
    grid: &'g Grid,
    dims: [usize; 3],
    values: Vec<f32>,
    edge_vertex: FxHashMap<u64, u32>,
    mesh: TriMesh,
}

impl Builder<'_> {
    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    /// The surface vertex on the grid edge from vertex `a` to `a + offset(code)`.
    fn edge_point(&mut self, a: [usize; 3], code: usize, va: f32, vb: f32) -> u32 {
        let ia = self.index(a[0], a[1], a[2]);
        let key = (ia as u64) * 8 + code as u64;
        if let Some(&v) = self.edge_vertex.get(&key) {
            return v;
        }
        let o = corner_offset(code);
        let pa = self.grid.position(a[0], a[1], a[2]);
        let pb = self.grid.position(a[0] + o[0], a[1] + o[1], a[2] + o[2]);
        let t = (va / (va - vb)).clamp(T_MIN, 1.0 - T_MIN);
        let p =
            [pa[0] + (pb[0] - pa[0]) * t, pa[1] + (pb[1] - pa[1]) * t, pa[2] + (pb[2] - pa[2]) * t];
        let id = self.mesh.vertices.len() as u32;
        self.mesh.vertices.push(p);
        self.edge_vertex.insert(key, id);
        id
    }

    fn cell(&mut self, i: usize, j: usize, k: usize) {
        let mut vals = [0.0f32; 8];
        let mut inside = 0u8;
        for (c, v) in vals.iter_mut().enumerate() {
            let o = corner_offset(c);
            *v = self.values[self.index(i + o[0], j + o[1], k + o[2])];
            if *v < 0.0 {
                inside |= 1 << c;
            }
        }
        if inside == 0 || inside == 0xff {
            return;
        }
        let base = [i, j, k];
        for tet in TETS {
            let mut mask = 0u8;
            for (n, &c) in tet.iter().enumerate() {
                if vals[c] < 0.0 {
                    mask |= 1 << n;
                }
            }
            if mask == 0 || mask == 0b1111 {
                continue;
            }
            // Corner ids of the tetrahedron, in an even permutation chosen per case.
            let edge = |this: &mut Self, a: usize, b: usize| -> u32 {
                let (ca, cb) = (tet[a], tet[b]);
                // Tet edges are monotone: one corner's offset dominates the other's.
                let (lo, hi) = if ca & cb == ca { (ca, cb) } else { (cb, ca) };
                let o = corner_offset(lo);
                let code = hi ^ lo;
                this.edge_point(
                    [base[0] + o[0], base[1] + o[1], base[2] + o[2]],
                    code,
                    vals[lo],
                    vals[hi],
                )
            };
            let count = mask.count_ones();
            if count == 1 || count == 3 {
                let single = if count == 1 { mask } else { !mask & 0b1111 };
                let s = SINGLE[single.trailing_zeros() as usize];
                let (ab, ac, ad) =
                    (edge(self, s[0], s[1]), edge(self, s[0], s[2]), edge(self, s[0], s[3]));
                let tri = if count == 1 { [ab, ac, ad] } else { [ab, ad, ac] };
                self.mesh.triangles.push(tri);
            } else {
                let p = pair_permutation(mask);
                let ac = edge(self, p[0], p[2]);
                let ad = edge(self, p[0], p[3]);
                let bd = edge(self, p[1], p[3]);
                let bc = edge(self, p[1], p[2]);
                self.mesh.triangles.push([ac, ad, bd]);
                self.mesh.triangles.push([ac, bd, bc]);
            }
        }
    }
}

/// Extracts the zero level set of `field` on `grid` (see the module docs). `lipschitz`, when
/// given, enables the narrow band; pass it only when the field really is L-Lipschitz (a signed
/// distance or a lower bound of one: L = 1), otherwise parts of the surface may be skipped.
pub fn march<F>(mut field: F, grid: &Grid, lipschitz: Option<f32>) -> Result<TriMesh, MarchError>
where
    F: FnMut(&[[f32; 3]]) -> Vec<f32>,
{
    let dims = grid.vertex_dims();
    let n_vertices = dims[0] * dims[1] * dims[2];
    let block_range = |b: [usize; 3]| block_range(grid, b);
    let all_blocks = all_blocks(grid);
    let mut call = |points: &[[f32; 3]]| -> Result<Vec<f32>, MarchError> {
        let mut out = Vec::with_capacity(points.len());
        for chunk in points.chunks(BATCH) {
            let v = field(chunk);
            if v.len() != chunk.len() {
                return Err(MarchError::FieldLength { expected: chunk.len(), got: v.len() });
            }
            if let Some(i) = v.iter().position(|x| x.is_nan()) {
                let p = chunk[i];
                return Err(MarchError::NotANumber(p[0], p[1], p[2]));
            }
            out.extend(v);
        }
        Ok(out)
    };
    // Narrow band: keep the blocks that may contain the surface.
    let active: Vec<[usize; 3]> = match lipschitz {
        Some(l) if l.is_finite() && l > 0.0 => {
            let mut centres = Vec::with_capacity(all_blocks.len());
            let mut radii = Vec::with_capacity(all_blocks.len());
            for &b in &all_blocks {
                let (lo, hi) = block_range(b);
                let c = [
                    grid.origin[0] + 0.5 * (lo[0] + hi[0]) as f32 * grid.cell,
                    grid.origin[1] + 0.5 * (lo[1] + hi[1]) as f32 * grid.cell,
                    grid.origin[2] + 0.5 * (lo[2] + hi[2]) as f32 * grid.cell,
                ];
                let ext = [(hi[0] - lo[0]) as f32, (hi[1] - lo[1]) as f32, (hi[2] - lo[2]) as f32];
                let half_diag =
                    0.5 * grid.cell * (ext[0] * ext[0] + ext[1] * ext[1] + ext[2] * ext[2]).sqrt();
                centres.push(c);
                radii.push(half_diag);
            }
            let values = call(&centres)?;
            all_blocks
                .iter()
                .zip(values.iter().zip(&radii))
                // A small relative margin covers float rounding of the field.
                .filter(|(_, (v, r))| v.abs() <= l * **r * 1.001 + 1.0e-6)
                .map(|(b, _)| *b)
                .collect()
        }
        _ => all_blocks,
    };
    // Evaluate the vertices of the active blocks.
    let mut values = vec![f32::NAN; n_vertices];
    let mut needed = vec![false; n_vertices];
    let mut positions = Vec::new();
    let mut order = Vec::new();
    for &b in &active {
        let (lo, hi) = block_range(b);
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    let id = (k * dims[1] + j) * dims[0] + i;
                    if !needed[id] {
                        needed[id] = true;
                        positions.push(grid.position(i, j, k));
                        order.push(id);
                    }
                }
            }
        }
    }
    let evaluated = call(&positions)?;
    for (&id, &v) in order.iter().zip(&evaluated) {
        values[id] = v;
    }
    let at = |id: usize| [id % dims[0], (id / dims[0]) % dims[1], id / (dims[0] * dims[1])];
    keep_boundary_outside(grid, &mut values, order.iter().map(|&id| at(id)));
    Ok(build(grid, values, &active))
}

/// The cells `[lo, hi)` of block `b` (block coordinates: blocks of `BLOCK` cells a side).
fn block_range(grid: &Grid, b: [usize; 3]) -> ([usize; 3], [usize; 3]) {
    let lo = [b[0] * BLOCK, b[1] * BLOCK, b[2] * BLOCK];
    let hi = [
        (lo[0] + BLOCK).min(grid.cells[0]),
        (lo[1] + BLOCK).min(grid.cells[1]),
        (lo[2] + BLOCK).min(grid.cells[2]),
    ];
    (lo, hi)
}

/// Every block of `grid`, x fastest (the order the cells are marched in).
fn all_blocks(grid: &Grid) -> Vec<[usize; 3]> {
    let n = grid.cells.map(|c| c.div_ceil(BLOCK));
    let mut blocks = Vec::with_capacity(n[0] * n[1] * n[2]);
    for bz in 0..n[2] {
        for by in 0..n[1] {
            for bx in 0..n[0] {
                blocks.push([bx, by, bz]);
            }
        }
    }
    blocks
}

/// Raises the values of those of the vertices `at` (grid indices) that lie on the grid's outer
/// faces to at least a thousandth of a cell outside, so that every mesh closes at the box.
fn keep_boundary_outside(grid: &Grid, values: &mut [f32], at: impl Iterator<Item = [usize; 3]>) {
    let dims = grid.vertex_dims();
    let boundary_value = 1.0e-3 * grid.cell;
    for [i, j, k] in at {
        let on_boundary =
            i == 0 || j == 0 || k == 0 || i + 1 == dims[0] || j + 1 == dims[1] || k + 1 == dims[2];
        if let Some(v) = values.get_mut((k * dims[1] + j) * dims[0] + i).filter(|_| on_boundary) {
            *v = v.max(boundary_value);
        }
    }
}

/// Marches the cells of the blocks `active` (block coordinates) over vertex `values`.
fn build(grid: &Grid, values: Vec<f32>, active: &[[usize; 3]]) -> TriMesh {
    let dims = grid.vertex_dims();
    let mut builder =
        Builder { grid, dims, values, edge_vertex: FxHashMap::default(), mesh: TriMesh::default() };
    for &b in active {
        let (lo, hi) = block_range(grid, b);
        for k in lo[2]..hi[2] {
            for j in lo[1]..hi[1] {
                for i in lo[0]..hi[0] {
                    builder.cell(i, j, k);
                }
            }
        }
    }
    builder.mesh
}

/// [`march`] over field values already known at every vertex of `grid` (x fastest), without
/// a narrow band: the same mesh as `march` with a field that returns them, without the round
/// trip through vertex positions. A NaN value is an error, as `march` makes it.
pub fn march_precomputed(grid: &Grid, mut values: Vec<f32>) -> Result<TriMesh, MarchError> {
    let dims = grid.vertex_dims();
    let expected = dims[0] * dims[1] * dims[2];
    if values.len() != expected {
        return Err(MarchError::FieldLength { expected, got: values.len() });
    }
    if let Some(id) = values.iter().position(|v| v.is_nan()) {
        let (i, j, k) = (id % dims[0], (id / dims[0]) % dims[1], id / (dims[0] * dims[1]));
        let p = grid.position(i, j, k);
        return Err(MarchError::NotANumber(p[0], p[1], p[2]));
    }
    let [nx, ny, nz] = dims;
    let every =
        (0..nz).flat_map(move |k| (0..ny).flat_map(move |j| (0..nx).map(move |i| [i, j, k])));
    keep_boundary_outside(grid, &mut values, every);
    Ok(build(grid, values, &all_blocks(grid)))
}

/// [`march`] over an [`Sdf`].
pub fn march_sdf<S: Sdf + ?Sized>(
    sdf: &S,
    grid: &Grid,
    lipschitz: Option<f32>,
) -> Result<TriMesh, MarchError> {
    march(
        |points: &[[f32; 3]]| {
            let pts: Vec<Vec3> = points.iter().map(|p| Vec3::new(p[0], p[1], p[2])).collect();
            let mut out = vec![0.0; pts.len()];
            sdf.distance_batch(&pts, &mut out);
            out
        },
        grid,
        lipschitz,
    )
}

/// The closedness of a triangle mesh, as the mesher guarantees it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Topology {
    /// Undirected edges used by exactly one triangle.
    pub boundary_edges: usize,
    /// Undirected edges used by more than two triangles.
    pub non_manifold_edges: usize,
    /// Edges whose two triangles traverse them in the same direction.
    pub inconsistent_edges: usize,
    /// Triangles with a repeated vertex index.
    pub degenerate_triangles: usize,
    /// Signed volume (positive for outward orientation).
    pub signed_volume: f64,
}

impl Topology {
    /// Watertight, edge-manifold and consistently oriented with outward normals.
    pub fn is_closed_manifold(&self) -> bool {
        self.boundary_edges == 0
            && self.non_manifold_edges == 0
            && self.inconsistent_edges == 0
            && self.degenerate_triangles == 0
            && self.signed_volume > 0.0
    }
}

/// Counts boundary, non-manifold and inconsistently oriented edges and the signed volume. This
/// is the check the mesher is tested against (the mesh-IO module has a fuller report).
pub fn topology(mesh: &TriMesh) -> Topology {
    // (min, max) -> (uses in direction min->max, uses in direction max->min)
    let mut edges: HashMap<(u32, u32), (u32, u32)> =
        HashMap::with_capacity(mesh.triangles.len() * 2);
    let mut t = Topology::default();
    for tri in &mesh.triangles {
        if tri[0] == tri[1] || tri[1] == tri[2] || tri[0] == tri[2] {
            t.degenerate_triangles += 1;
            continue;
        }
        for e in 0..3 {
            let (a, b) = (tri[e], tri[(e + 1) % 3]);
            let entry = edges.entry((a.min(b), a.max(b))).or_insert((0, 0));
            if a < b {
                entry.0 += 1;
            } else {
                entry.1 += 1;
            }
        }
        let v = |i: u32| {
            let p = mesh.vertices.get(i as usize).copied().unwrap_or([0.0; 3]);
            [p[0] as f64, p[1] as f64, p[2] as f64]
        };
        let (p, q, r) = (v(tri[0]), v(tri[1]), v(tri[2]));
        t.signed_volume += (p[0] * (q[1] * r[2] - q[2] * r[1])
            - p[1] * (q[0] * r[2] - q[2] * r[0])
            + p[2] * (q[0] * r[1] - q[1] * r[0]))
            / 6.0;
    }
    for &(f, b) in edges.values() {
        match f + b {
            1 => t.boundary_edges += 1,
            2 if f != 1 => t.inconsistent_edges += 1,
            2 => {}
            _ => t.non_manifold_edges += 1,
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use transgrasp_onboard::sdf::Sphere;

    /// Relative tolerance of the meshed sphere's volume at 40 cells per diameter.
    const VOLUME_TOLERANCE: f64 = 0.01;

    #[test]
    fn kuhn_tetrahedra_are_positively_oriented_and_fill_the_cube() {
        let mut volume = 0.0;
        for t in TETS {
            let p: Vec<[f64; 3]> = t
                .iter()
                .map(|&c| {
                    let o = corner_offset(c);
                    [o[0] as f64, o[1] as f64, o[2] as f64]
                })
                .collect();
            let d = |a: [f64; 3], b: [f64; 3]| [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let (u, v, w) = (d(p[0], p[1]), d(p[0], p[2]), d(p[0], p[3]));
            let det = u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
                + u[2] * (v[0] * w[1] - v[1] * w[0]);
            assert!((det - 1.0).abs() < 1e-12, "tet {t:?} has determinant {det}");
            volume += det / 6.0;
        }
        assert!((volume - 1.0).abs() < 1e-12);
    }

    #[test]
    fn sphere_mesh_is_closed_manifold_with_the_right_volume_and_outward_normals() {
        let s = Sphere { center: Vec3::new(0.01, -0.02, 0.005), radius: 0.05 };
        let grid = Grid::new([-0.06, -0.08, -0.06], [0.07, 0.04, 0.07], 52).unwrap();
        for band in [None, Some(1.0)] {
            let mesh = march_sdf(&s, &grid, band).unwrap();
            let t = topology(&mesh);
            assert!(t.is_closed_manifold(), "{t:?}");
            let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.05f64.powi(3);
            assert!((t.signed_volume - exact).abs() < VOLUME_TOLERANCE * exact, "{t:?}");
            // Every vertex lies (to interpolation accuracy) on the sphere.
            for v in &mesh.vertices {
                let d = s.distance(&Vec3::new(v[0], v[1], v[2]));
                assert!(d.abs() < 0.2 * grid.cell, "{d}");
            }
        }
    }

    #[test]
    fn field_negative_on_the_boundary_is_closed_by_the_box() {
        // A half-space z < 0 cut by the grid: the result is a closed slab surface.
        let grid = Grid::new([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], 10).unwrap();
        let mesh = march(|pts| pts.iter().map(|p| p[2]).collect(), &grid, None).unwrap();
        assert!(topology(&mesh).is_closed_manifold());
    }

    #[test]
    fn ambiguous_saddles_stay_manifold() {
        // A field with many sign changes per cell (a fine checkerboard of blobs).
        let grid = Grid::new([0.0; 3], [1.0; 3], 17).unwrap();
        let f = |pts: &[[f32; 3]]| -> Vec<f32> {
            pts.iter()
                .map(|p| {
                    (p[0] * 37.0).sin() * (p[1] * 41.0).sin() * (p[2] * 43.0).sin() + 0.1
                        - 0.2 * (p[0] - 0.5)
                })
                .collect()
        };
        let mesh = march(f, &grid, None).unwrap();
        let t = topology(&mesh);
        assert!(t.boundary_edges == 0 && t.non_manifold_edges == 0 && t.inconsistent_edges == 0);
        assert!(!mesh.triangles.is_empty());
    }

    #[test]
    fn bad_grids_and_fields_are_errors() {
        assert!(Grid::new([0.0; 3], [0.0; 3], 10).is_err());
        assert!(Grid::new([0.0; 3], [1.0; 3], 0).is_err());
        assert!(matches!(Grid::new([0.0; 3], [1.0; 3], 100_000), Err(MarchError::TooLarge { .. })));
        let grid = Grid::new([0.0; 3], [1.0; 3], 4).unwrap();
        assert!(matches!(march(|_| vec![], &grid, None), Err(MarchError::FieldLength { .. })));
        assert!(matches!(
            march(|p| vec![f32::NAN; p.len()], &grid, None),
            Err(MarchError::NotANumber(..))
        ));
    }
}
