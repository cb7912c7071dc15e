//! The PLY reader and writer shared by meshes and point clouds.
//!
//! Written here rather than taken from a crate: the maintained PLY crate (`ply-rs-bw`, a fork of
//! the unmaintained `ply-rs`) reads every element into a map of named properties, which is
//! slow for the 300k-point clouds a depth camera gives and reports errors we would have to
//! re-word; what this project needs of PLY is small (vertex positions, optional normals, faces),
//! so a careful reader of all three encodings (ascii, binary little- and big-endian) with every
//! scalar type is about as long as the glue to a crate would be.
//!
//! Reading never panics: counts are checked against the bytes present before anything is
//! allocated, and every malformed header line or value gives a [`PlyError`] naming it.

use std::io::Write;

/// The encoding of a PLY file's body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    /// Whitespace-separated text.
    Ascii,
    /// Binary, little-endian (what most tools write).
    BinaryLittleEndian,
    /// Binary, big-endian.
    BinaryBigEndian,
}

/// A malformed PLY file: what is wrong and where.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct PlyError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, PlyError> {
    Err(PlyError(msg.into()))
}

/// What a PLY file holds that this project uses.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlyData {
    /// Vertex positions (`x`, `y`, `z`).
    pub positions: Vec<[f32; 3]>,
    /// Vertex normals (`nx`, `ny`, `nz`) when the file has all three.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Faces, fan-triangulated (faces with fewer than three corners are skipped).
    pub triangles: Vec<[u32; 3]>,
    /// The body encoding the file used.
    pub format: Option<PlyFormat>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Debug, Clone)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

/// A cursor over the body: ascii tokens or binary bytes.
enum Body<'a> {
    Ascii { tokens: std::str::SplitAsciiWhitespace<'a> },
    Binary { bytes: &'a [u8], pos: usize, little: bool },
}

impl Body<'_> {
    fn read(&mut self, ty: Scalar, what: &str) -> Result<f64, PlyError> {
        match self {
            Body::Ascii { tokens } => {
                let Some(tok) = tokens.next() else {
                    return err(format!("the body ends early, while reading {what}"));
                };
                let v: f64 = if ty.is_integer() {
                    match tok.parse::<i64>() {
                        Ok(v) => v as f64,
                        Err(_) => return err(format!("{what}: {tok:?} is not an integer")),
                    }
                } else {
                    match tok.parse::<f64>() {
                        Ok(v) => v,
                        Err(_) => return err(format!("{what}: {tok:?} is not a number")),
                    }
                };
                Ok(v)
            }
            Body::Binary { bytes, pos, little } => {
                let n = ty.size();
                let Some(raw) = bytes.get(*pos..*pos + n) else {
                    return err(format!("the body ends early (byte {pos}), while reading {what}"));
                };
                *pos += n;
                let mut b = [0u8; 8];
                b[..n].copy_from_slice(raw);
                if !*little {
                    b[..n].reverse();
                }
                Ok(match ty {
                    Scalar::I8 => f64::from(b[0] as i8),
                    Scalar::U8 => f64::from(b[0]),
                    Scalar::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
                    Scalar::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
                    Scalar::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                    Scalar::U32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                    Scalar::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                    Scalar::F64 => f64::from_le_bytes(b),
                })
            }
        }
    }

    fn remaining_bytes(&self) -> usize {
        match self {
            Body::Ascii { .. } => usize::MAX,
            Body::Binary { bytes, pos, .. } => bytes.len().saturating_sub(*pos),
        }
    }
}

/// Splits the header from the body; returns the header text and the body start.
fn split_header(bytes: &[u8]) -> Result<(&str, usize), PlyError> {
    if !bytes.starts_with(b"ply") {
        return err(if bytes.is_empty() {
            "the file is empty".to_string()
        } else {
            "it does not start with the magic word \"ply\"".to_string()
        });
    }
    let marker = b"end_header";
    let Some(at) = bytes.windows(marker.len()).position(|w| w == marker) else {
        return err("the header has no \"end_header\" line");
    };
    let mut body = at + marker.len();
    // The header ends with end_header and one line break (\n or \r\n).
    while body < bytes.len() && bytes[body] == b' ' {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\n') {
        body += 1;
    }
    let Ok(header) = std::str::from_utf8(&bytes[..at]) else {
        return err("the header is not text");
    };
    Ok((header, body))
}

/// Parses a PLY file held in memory.
pub fn parse_ply(bytes: &[u8]) -> Result<PlyData, PlyError> {
    let (header, body_start) = split_header(bytes)?;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (lineno, line) in header.lines().enumerate().skip(1) {
        let words: Vec<&str> = line.split_ascii_whitespace().collect();
        let at = || format!("header line {}", lineno + 1);
        match words.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _version] => {
                format = Some(match *f {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::BinaryLittleEndian,
                    "binary_big_endian" => PlyFormat::BinaryBigEndian,
                    other => return err(format!("{}: unknown format {other:?}", at())),
                });
            }
            ["element", name, count] => {
                let Ok(count) = count.parse::<usize>() else {
                    return err(format!("{}: element count {count:?} is not a number", at()));
                };
                elements.push(Element { name: (*name).to_string(), count, properties: Vec::new() });
            }
            ["property", "list", count, item, name] => {
                let (Some(count), Some(item)) = (Scalar::parse(count), Scalar::parse(item)) else {
                    return err(format!("{}: unknown list type in {line:?}", at()));
                };
                if !count.is_integer() {
                    return err(format!("{}: a list count must be an integer type", at()));
                }
                let Some(el) = elements.last_mut() else {
                    return err(format!("{}: a property before any element", at()));
                };
                el.properties
                    .push(Property { name: (*name).to_string(), kind: Kind::List { count, item } });
            }
            ["property", ty, name] => {
                let Some(ty) = Scalar::parse(ty) else {
                    return err(format!("{}: unknown property type {ty:?}", at()));
                };
                let Some(el) = elements.last_mut() else {
                    return err(format!("{}: a property before any element", at()));
                };
                el.properties.push(Property { name: (*name).to_string(), kind: Kind::Scalar(ty) });
            }
            _ => return err(format!("{}: cannot read {line:?}", at())),
        }
    }
    let Some(format) = format else {
        return err("the header has no \"format\" line");
    };
    let rest = &bytes[body_start..];
    let mut body = match format {
        PlyFormat::Ascii => {
            let Ok(text) = std::str::from_utf8(rest) else {
                return err("the ascii body is not text");
            };
            Body::Ascii { tokens: text.split_ascii_whitespace() }
        }
        PlyFormat::BinaryLittleEndian => Body::Binary { bytes: rest, pos: 0, little: true },
        PlyFormat::BinaryBigEndian => Body::Binary { bytes: rest, pos: 0, little: false },
    };

    let mut data = PlyData { format: Some(format), ..PlyData::default() };
    let mut saw_vertex = false;
    for el in &elements {
        // The smallest an instance can be: guards the allocations below against a lying count.
        let min_size: usize = el
            .properties
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List { count, .. } => count.size(),
            })
            .sum::<usize>()
            .max(1);
        if el.count.saturating_mul(min_size) > body.remaining_bytes() {
            return err(format!(
                "element {:?} claims {} entries but the file is too short to hold them (truncated?)",
                el.name, el.count
            ));
        }
        let reserve = el.count.min(rest.len());
        match el.name.as_str() {
            "vertex" => {
                saw_vertex = true;
                let find = |n: &str| el.properties.iter().position(|p| p.name == n);
                let (Some(x), Some(y), Some(z)) = (find("x"), find("y"), find("z")) else {
                    return err("the vertex element has no x, y and z properties");
                };
                let normal_ix = match (find("nx"), find("ny"), find("nz")) {
                    (Some(a), Some(b), Some(c)) => Some([a, b, c]),
                    _ => None,
                };
                let mut normals = normal_ix.map(|_| Vec::with_capacity(reserve));
                data.positions.reserve(reserve);
                let mut values = vec![0.0f64; el.properties.len()];
                for i in 0..el.count {
                    for (k, p) in el.properties.iter().enumerate() {
                        match p.kind {
                            Kind::Scalar(s) => {
                                values[k] =
                                    body.read(s, &format!("vertex {i} property {}", p.name))?
                            }
                            Kind::List { count, item } => skip_list(
                                &mut body,
                                count,
                                item,
                                &format!("vertex {i} list {}", p.name),
                            )?,
                        }
                    }
                    data.positions.push([values[x] as f32, values[y] as f32, values[z] as f32]);
                    if let (Some(ns), Some([a, b, c])) = (normals.as_mut(), normal_ix) {
                        ns.push([values[a] as f32, values[b] as f32, values[c] as f32]);
                    }
                }
                data.normals = normals;
            }
            "face" => {
                let list_ix = el.properties.iter().position(|p| {
                    (p.name == "vertex_indices" || p.name == "vertex_index")
                        && matches!(p.kind, Kind::List { .. })
                });
                let Some(list_ix) = list_ix else {
                    return err("the face element has no vertex_indices list");
                };
                data.triangles.reserve(reserve);
                let mut corners: Vec<u32> = Vec::with_capacity(8);
                for i in 0..el.count {
                    for (k, p) in el.properties.iter().enumerate() {
                        let what = || format!("face {i} property {}", p.name);
                        match p.kind {
                            Kind::Scalar(s) => {
                                body.read(s, &what())?;
                            }
                            Kind::List { count, item } if k == list_ix => {
                                let n = read_count(&mut body, count, &what())?;
                                corners.clear();
                                for _ in 0..n {
                                    let v = body.read(item, &what())?;
                                    if !(0.0..=f64::from(u32::MAX)).contains(&v) || v.fract() != 0.0
                                    {
                                        return err(format!(
                                            "face {i}: vertex index {v} is not a valid index"
                                        ));
                                    }
                                    corners.push(v as u32);
                                }
                                for j in 1..corners.len().saturating_sub(1) {
                                    data.triangles.push([corners[0], corners[j], corners[j + 1]]);
                                }
                            }
                            Kind::List { count, item } => {
                                skip_list(&mut body, count, item, &what())?
                            }
                        }
                    }
                }
            }
            _ => {
                for i in 0..el.count {
                    for p in &el.properties {
                        let what = format!("{} {i} property {}", el.name, p.name);
                        match p.kind {
                            Kind::Scalar(s) => {
                                body.read(s, &what)?;
                            }
                            Kind::List { count, item } => skip_list(&mut body, count, item, &what)?,
                        }
                    }
                }
            }
        }
    }
    if !saw_vertex {
        return err("the header declares no vertex element");
    }
    Ok(data)
}

fn read_count(body: &mut Body<'_>, count: Scalar, what: &str) -> Result<usize, PlyError> {
    let n = body.read(count, what)?;
    if !(0.0..=1.0e9).contains(&n) || n.fract() != 0.0 {
        return err(format!("{what}: list length {n} is not valid"));
    }
    Ok(n as usize)
}

fn skip_list(body: &mut Body<'_>, count: Scalar, item: Scalar, what: &str) -> Result<(), PlyError> {
    let n = read_count(body, count, what)?;
    for _ in 0..n {
        body.read(item, what)?;
    }
    Ok(())
}

/// Writes a PLY file: vertices with optional normals, and faces when `triangles` is not empty.
/// Floats are written in the shortest form that reads back to the same `f32`, so an ascii round
/// trip is exact, and the output depends only on the input (same data, same bytes).
pub fn write_ply<W: Write>(
    out: &mut W,
    format: PlyFormat,
    positions: &[[f32; 3]],
    normals: Option<&[[f32; 3]]>,
    triangles: &[[u32; 3]],
) -> std::io::Result<()> {
    let normals = normals.filter(|n| n.len() == positions.len());
    let name = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::BinaryBigEndian => "binary_big_endian",
    };
    let mut header = format!(
        "ply\nformat {name} 1.0\ncomment written by transgrasp\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n",
        positions.len()
    );
    if normals.is_some() {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if !triangles.is_empty() {
        header.push_str(&format!(
            "element face {}\nproperty list uchar int vertex_indices\n",
            triangles.len()
        ));
    }
    header.push_str("end_header\n");
    let mut buf: Vec<u8> = header.into_bytes();
    match format {
        PlyFormat::Ascii => {
            use std::fmt::Write as _;
            let mut s = String::with_capacity(positions.len() * 40 + triangles.len() * 24);
            for (i, p) in positions.iter().enumerate() {
                let _ = write!(s, "{} {} {}", p[0], p[1], p[2]);
                if let Some(n) = normals {
                    let _ = write!(s, " {} {} {}", n[i][0], n[i][1], n[i][2]);
                }
                s.push('\n');
            }
            for t in triangles {
                let _ = writeln!(s, "3 {} {} {}", t[0], t[1], t[2]);
            }
            buf.extend_from_slice(s.as_bytes());
        }
        PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
            let little = format == PlyFormat::BinaryLittleEndian;
            let f = |buf: &mut Vec<u8>, v: f32| {
                buf.extend_from_slice(&if little { v.to_le_bytes() } else { v.to_be_bytes() })
            };
            buf.reserve(positions.len() * 24 + triangles.len() * 13);
            for (i, p) in positions.iter().enumerate() {
                p.iter().for_each(|&c| f(&mut buf, c));
                if let Some(n) = normals {
                    n[i].iter().for_each(|&c| f(&mut buf, c));
                }
            }
            for t in triangles {
                buf.push(3);
                for &v in t {
                    let v = v as i32;
                    buf.extend_from_slice(&if little { v.to_le_bytes() } else { v.to_be_bytes() });
                }
            }
        }
    }
    out.write_all(&buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[allow(clippy::type_complexity)] // a test fixture: positions, normals, faces
    fn sample() -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<[u32; 3]>) {
        let p = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 1e-7], [0.1234567, -2.5e-3, 3.0]];
        let n = vec![[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.6, 0.8, 0.0]];
        let t = vec![[0, 1, 2], [0, 2, 3]];
        (p, n, t)
    }

    #[test]
    fn every_encoding_round_trips_exactly() {
        let (p, n, t) = sample();
        for format in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian, PlyFormat::BinaryBigEndian]
        {
            let mut bytes = Vec::new();
            write_ply(&mut bytes, format, &p, Some(&n), &t).unwrap();
            let d = parse_ply(&bytes).unwrap();
            assert_eq!(d.positions, p, "{format:?}");
            assert_eq!(d.normals.as_deref(), Some(&n[..]), "{format:?}");
            assert_eq!(d.triangles, t, "{format:?}");
            assert_eq!(d.format, Some(format));
        }
    }

    #[test]
    fn reads_quads_extra_properties_and_other_elements() {
        let text = "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nelement vertex 4\r\n\
            property double x\r\nproperty double y\r\nproperty double z\r\nproperty uchar red\r\n\
            element face 1\r\nproperty uchar flags\r\nproperty list uchar uint vertex_index\r\n\
            element edge 1\r\nproperty int a\r\nproperty int b\r\nend_header\r\n\
            0 0 0 255\r\n1 0 0 0\r\n1 1 0 0\r\n0 1 0 9\r\n7 4 0 1 2 3\r\n0 1\r\n";
        let d = parse_ply(text.as_bytes()).unwrap();
        assert_eq!(d.positions.len(), 4);
        assert!(d.normals.is_none());
        assert_eq!(d.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    }

    #[test]
    fn malformed_files_are_errors_naming_the_problem() {
        let cases: [(&[u8], &str); 8] = [
            (b"", "empty"),
            (b"solid x\n", "magic"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\n", "end_header"),
            (b"ply\nelement vertex 1\nproperty float x\nend_header\n1\n", "format"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "x, y and z"),
            (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n", "ends early"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 zz\n", "not a number"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00\x00", "too short"),
        ];
        for (bytes, needle) in cases {
            let e = parse_ply(bytes).unwrap_err();
            assert!(e.0.contains(needle), "{:?} -> {e}", String::from_utf8_lossy(bytes));
        }
    }

    #[test]
    fn bad_face_index_is_an_error() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
            property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
            0 0 0\n3 0 -1 0\n";
        assert!(parse_ply(text.as_bytes()).unwrap_err().0.contains("not a valid index"));
    }
}
