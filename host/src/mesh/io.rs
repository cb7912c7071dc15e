//! Mesh files in and out, chosen by extension: OBJ (`tobj`), STL ascii and binary (`stl_io`),
//! PLY ascii and binary (the reader in [`super::ply`]).
//!
//! Loading keeps positions only: texture coordinates and normals are dropped, a material file
//! that is missing is ignored (scanned meshes reference one that is rarely shipped), polygons
//! are fan-triangulated and OBJ groups concatenated. Every loaded mesh passes
//! [`TriMesh::validate`] (triangles present, finite vertices, indices in range); welding and
//! repair are the next step ([`super::clean_mesh`]).

use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};

use super::ply::{PlyFormat, parse_ply, write_ply};
use super::{MeshError, TriMesh};

/// The mesh formats, by file extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    /// Wavefront OBJ.
    Obj,
    /// STL (binary when written).
    Stl,
    /// PLY (binary little-endian when written).
    Ply,
}

impl MeshFormat {
    /// The format named by the extension of `path` (case-insensitive).
    pub fn from_path(path: &Path) -> Result<Self, MeshError> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match ext.as_str() {
            "obj" => Ok(MeshFormat::Obj),
            "stl" => Ok(MeshFormat::Stl),
            "ply" => Ok(MeshFormat::Ply),
            _ => Err(MeshError::UnsupportedExtension { path: path.to_path_buf(), extension: ext }),
        }
    }
}

/// Loads a mesh from an OBJ, STL or PLY file.
pub fn load_mesh(path: impl AsRef<Path>) -> Result<TriMesh, MeshError> {
    let path = path.as_ref();
    let format = MeshFormat::from_path(path)?;
    let bytes =
        std::fs::read(path).map_err(|source| MeshError::Read { path: path.into(), source })?;
    parse_mesh(&bytes, format, path)
}

/// Parses mesh bytes of a known format; `path` names the mesh in errors.
pub fn parse_mesh(bytes: &[u8], format: MeshFormat, path: &Path) -> Result<TriMesh, MeshError> {
    let mesh = match format {
        MeshFormat::Obj => parse_obj(bytes, path)?,
        MeshFormat::Stl => parse_stl(bytes, path)?,
        MeshFormat::Ply => {
            let d = parse_ply(bytes).map_err(|e| parse_error(path, "PLY", e.0))?;
            TriMesh { vertices: d.positions, triangles: d.triangles }
        }
    };
    mesh.validate(path)?;
    Ok(mesh)
}

fn parse_error(path: &Path, format: &'static str, detail: impl Into<String>) -> MeshError {
    MeshError::Parse { path: PathBuf::from(path), format, detail: detail.into() }
}

fn parse_obj(bytes: &[u8], path: &Path) -> Result<TriMesh, MeshError> {
    if bytes.contains(&0) {
        return Err(parse_error(path, "OBJ", "it contains binary data (NUL bytes), not OBJ text"));
    }
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
    };
    // Materials are never needed: answer every material request with "not found", so a missing
    // .mtl (the usual case for scans) is no error and no file beside the mesh is opened.
    let (models, _materials) = tobj::load_obj_buf(&mut Cursor::new(bytes), &options, |_| {
        Err(tobj::LoadError::OpenFileFailed)
    })
    .map_err(|e| parse_error(path, "OBJ", format!("{e} (tobj {e:?})")))?;
    let mut mesh = TriMesh::default();
    for model in models {
        let m = model.mesh;
        let offset = mesh.vertices.len() as u64;
        if m.positions.len() % 3 != 0 || m.indices.len() % 3 != 0 {
            return Err(parse_error(path, "OBJ", "a group's positions or faces are incomplete"));
        }
        mesh.vertices.extend(m.positions.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        for t in m.indices.chunks_exact(3) {
            let idx = [t[0], t[1], t[2]].map(|i| u64::from(i) + offset);
            if idx.iter().any(|&i| i > u64::from(u32::MAX)) {
                return Err(parse_error(path, "OBJ", "more than 2^32 vertices"));
            }
            mesh.triangles.push(idx.map(|i| i as u32));
        }
    }
    Ok(mesh)
}

fn parse_stl(bytes: &[u8], path: &Path) -> Result<TriMesh, MeshError> {
    if bytes.is_empty() {
        return Err(MeshError::Empty { path: path.into() });
    }
    // A binary STL is an 80-byte header, a triangle count and 50 bytes per triangle; check the
    // length first so a lying count or a truncated file is named as such.
    let looks_ascii = bytes.trim_ascii_start().starts_with(b"solid")
        && bytes.windows(5).take(1024).any(|w| w == b"facet");
    if !looks_ascii {
        if bytes.len() < 84 {
            return Err(parse_error(
                path,
                "STL",
                format!(
                    "{} bytes is too short for binary STL (84-byte header) and it is not ascii STL",
                    bytes.len()
                ),
            ));
        }
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        let expected = 84 + 50 * n;
        if bytes.len() < expected {
            return Err(parse_error(
                path,
                "STL",
                format!(
                    "binary STL header announces {n} triangles ({expected} bytes) but the file has {} \
                 bytes (truncated, or not STL)",
                    bytes.len()
                ),
            ));
        }
    }
    let m = stl_io::read_stl(&mut Cursor::new(bytes))
        .map_err(|e| parse_error(path, "STL", e.to_string()))?;
    let mut mesh = TriMesh {
        vertices: m.vertices.iter().map(|v| v.0).collect(),
        triangles: Vec::with_capacity(m.faces.len()),
    };
    for f in &m.faces {
        let [a, b, c] = f.vertices;
        mesh.triangles.push([a as u32, b as u32, c as u32]);
    }
    Ok(mesh)
}

/// Saves a mesh as OBJ, STL (binary) or PLY (binary little-endian), by the extension of `path`.
/// The bytes depend only on the mesh (same mesh, same file).
pub fn save_mesh(mesh: &TriMesh, path: impl AsRef<Path>) -> Result<(), MeshError> {
    let path = path.as_ref();
    let format = MeshFormat::from_path(path)?;
    let bytes = encode_mesh(mesh, format, PlyFormat::BinaryLittleEndian);
    std::fs::write(path, bytes).map_err(|source| MeshError::Write { path: path.into(), source })
}

/// Encodes a mesh in memory (`ply` chooses the PLY encoding).
pub fn encode_mesh(mesh: &TriMesh, format: MeshFormat, ply: PlyFormat) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = match format {
        MeshFormat::Obj => write_obj(&mut out, mesh),
        MeshFormat::Ply => write_ply(&mut out, ply, &mesh.vertices, None, &mesh.triangles),
        MeshFormat::Stl => {
            let tris: Vec<stl_io::Triangle> = (0..mesh.triangles.len())
                .map(|t| {
                    let [a, b, c] = mesh.corners(t);
                    let n = super::normalize(mesh.area_vector(t));
                    stl_io::Triangle {
                        normal: stl_io::Normal::new(n),
                        vertices: [
                            stl_io::Vertex::new(a),
                            stl_io::Vertex::new(b),
                            stl_io::Vertex::new(c),
                        ],
                    }
                })
                .collect();
            stl_io::write_stl(&mut out, tris.iter())
        }
    };
    out
}

/// Writes OBJ text: `v` lines in the shortest exact `f32` form, then 1-based `f` lines.
pub fn write_obj<W: Write>(out: &mut W, mesh: &TriMesh) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let mut s = String::with_capacity(mesh.vertices.len() * 32 + mesh.triangles.len() * 20);
    s.push_str("# written by transgrasp\n");
    for v in &mesh.vertices {
        let _ = writeln!(s, "v {} {} {}", v[0], v[1], v[2]);
    }
    for t in &mesh.triangles {
        let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    out.write_all(s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("transgrasp-mesh-io-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn every_format_round_trips_a_box() {
        let dir = temp_dir("roundtrip");
        let m = TriMesh::cuboid([0.1, -0.2, 0.3], [0.05, 0.07, 0.11]);
        for ext in ["obj", "stl", "ply", "OBJ"] {
            let p = dir.join(format!("box.{ext}"));
            save_mesh(&m, &p).unwrap();
            let back = load_mesh(&p).unwrap();
            assert_eq!(back.triangles.len(), 12, "{ext}");
            // OBJ and PLY keep vertex order; STL is rebuilt from corners (deduplicated exactly).
            assert_eq!(back.vertices.len(), 8, "{ext}");
            for t in 0..12 {
                let a = m.corners(t);
                let b = back.corners(t);
                assert_eq!(a, b, "{ext} triangle {t}");
            }
        }
        for ply in [PlyFormat::Ascii, PlyFormat::BinaryBigEndian] {
            let bytes = encode_mesh(&m, MeshFormat::Ply, ply);
            assert_eq!(parse_mesh(&bytes, MeshFormat::Ply, Path::new("x.ply")).unwrap(), m);
        }
    }

    #[test]
    fn ascii_stl_and_obj_polygons_load() {
        let stl =
            b"solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\n\
            endloop\nendfacet\nendsolid t\n";
        let m = parse_mesh(stl, MeshFormat::Stl, Path::new("t.stl")).unwrap();
        assert_eq!(m.triangles.len(), 1);
        let obj = b"mtllib missing.mtl\nusemtl m\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\n\
            f 1/1 2/1 3/1 4/1\ng other\nv 0 0 1\nv 1 0 1\nv 0 1 1\nf 5 6 7\n";
        let m = parse_mesh(obj, MeshFormat::Obj, Path::new("q.obj")).unwrap();
        assert_eq!(m.triangles.len(), 3);
        assert!((m.area() - 1.5).abs() < 1e-6);
    }

    #[test]
    fn bad_input_gives_errors_that_name_the_problem() {
        let dir = temp_dir("bad");
        let missing = load_mesh(dir.join("nope.obj")).unwrap_err();
        assert!(matches!(missing, MeshError::Read { .. }));
        assert!(missing.to_string().contains("nope.obj"));
        let wrong = load_mesh(dir.join("mesh.fbx")).unwrap_err();
        assert!(matches!(wrong, MeshError::UnsupportedExtension { .. }));
        assert!(wrong.to_string().contains(".obj, .stl or .ply"));
        assert!(matches!(
            load_mesh(dir.join("noext")),
            Err(MeshError::UnsupportedExtension { .. })
        ));

        for ext in ["obj", "stl", "ply"] {
            let empty = dir.join(format!("empty.{ext}"));
            std::fs::write(&empty, b"").unwrap();
            let e = load_mesh(&empty).unwrap_err();
            assert!(matches!(e, MeshError::Empty { .. } | MeshError::Parse { .. }), "{ext}: {e}");
            let garbage = dir.join(format!("garbage.{ext}"));
            std::fs::write(&garbage, b"\x7fELF\x02\x01\x01\x00 this is not a mesh at all \xff\xfe")
                .unwrap();
            let e = load_mesh(&garbage).unwrap_err();
            assert!(matches!(e, MeshError::Empty { .. } | MeshError::Parse { .. }), "{ext}: {e}");
        }
        let nan = parse_mesh(
            b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n",
            MeshFormat::Obj,
            Path::new("n.obj"),
        );
        assert!(matches!(nan, Err(MeshError::NonFiniteVertex { index: 1, .. })), "{nan:?}");
        let truncated = {
            let mut b = encode_mesh(
                &TriMesh::cuboid([0.0; 3], [1.0; 3]),
                MeshFormat::Stl,
                PlyFormat::Ascii,
            );
            b.truncate(b.len() - 20);
            b
        };
        let e = parse_mesh(&truncated, MeshFormat::Stl, Path::new("t.stl")).unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
        let out_of_range = parse_mesh(b"v 0 0 0\nf 1 2 3\n", MeshFormat::Obj, Path::new("o.obj"));
        assert!(out_of_range.is_err());
        assert!(matches!(
            save_mesh(&TriMesh::cuboid([0.0; 3], [1.0; 3]), dir.join("no/such/dir/x.obj")),
            Err(MeshError::Write { .. })
        ));
    }
}
