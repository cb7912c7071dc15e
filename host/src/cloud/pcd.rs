//! PCD (the Point Cloud Library's format, version 0.7): `DATA ascii` and `DATA binary` read and
//! written; `binary_compressed` is refused with a message saying how to convert.
//!
//! Written here: the format is a short text header and a packed body, and the Rust crates for it
//! are little used; a hand reader gives exact error messages and accepts every field type PCL
//! writes (`I`, `U`, `F` of sizes 1, 2, 4, 8, any `COUNT`), keeping `x y z` and, when present,
//! `normal_x normal_y normal_z`.

use std::io::Write;

use super::PointCloud;

/// A malformed PCD file: what is wrong and where.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct PcdError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, PcdError> {
    Err(PcdError(msg.into()))
}

#[derive(Debug, Clone)]
struct Field {
    name: String,
    size: usize,
    kind: u8,
    count: usize,
}

/// Parses a PCD file held in memory.
pub fn parse_pcd(bytes: &[u8]) -> Result<PointCloud, PcdError> {
    if bytes.is_empty() {
        return err("the file is empty");
    }
    let mut names: Vec<String> = Vec::new();
    let mut sizes: Vec<usize> = Vec::new();
    let mut kinds: Vec<u8> = Vec::new();
    let mut counts: Vec<usize> = Vec::new();
    let (mut width, mut height, mut points) = (None, None, None);
    let mut pos = 0usize;
    let mut data = None;
    while pos < bytes.len() {
        let end = bytes[pos..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |i| pos + i);
        let Ok(line) = std::str::from_utf8(&bytes[pos..end]) else {
            return err(format!("header byte {pos}: the header is not text (is this a PCD file?)"));
        };
        pos = (end + 1).min(bytes.len());
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_ascii_whitespace();
        let key = words.next().unwrap_or("");
        let rest: Vec<&str> = words.collect();
        let nums = |what: &str| -> Result<Vec<usize>, PcdError> {
            rest.iter()
                .map(|w| {
                    w.parse::<usize>()
                        .map_err(|_| PcdError(format!("{what}: {w:?} is not a number")))
                })
                .collect()
        };
        match key.to_ascii_uppercase().as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => names = rest.iter().map(|s| s.to_string()).collect(),
            "SIZE" => sizes = nums("SIZE")?,
            "TYPE" => {
                kinds = rest
                    .iter()
                    .map(|s| s.bytes().next().unwrap_or(b'?').to_ascii_uppercase())
                    .collect()
            }
            "COUNT" => counts = nums("COUNT")?,
            "WIDTH" => width = nums("WIDTH")?.first().copied(),
            "HEIGHT" => height = nums("HEIGHT")?.first().copied(),
            "POINTS" => points = nums("POINTS")?.first().copied(),
            "DATA" => {
                data = Some(rest.first().copied().unwrap_or("").to_ascii_lowercase());
                break;
            }
            other => return err(format!("unknown header line {other:?} (is this a PCD file?)")),
        }
    }
    let Some(data) = data else {
        return err("the header has no DATA line (not a PCD file, or truncated)");
    };
    if names.is_empty() {
        return err("the header has no FIELDS line");
    }
    if counts.is_empty() {
        counts = vec![1; names.len()];
    }
    if sizes.len() != names.len() || kinds.len() != names.len() || counts.len() != names.len() {
        return err("FIELDS, SIZE, TYPE and COUNT do not list the same number of fields");
    }
    let fields: Vec<Field> = (0..names.len())
        .map(|i| Field { name: names[i].clone(), size: sizes[i], kind: kinds[i], count: counts[i] })
        .collect();
    for f in &fields {
        let ok = match f.kind {
            b'F' => f.size == 4 || f.size == 8,
            b'I' | b'U' => matches!(f.size, 1 | 2 | 4 | 8),
            _ => false,
        };
        if !ok {
            return err(format!(
                "field {:?} has unsupported TYPE {} SIZE {}",
                f.name, f.kind as char, f.size
            ));
        }
    }
    let n = match (points, width, height) {
        (Some(p), _, _) => p,
        (None, Some(w), Some(h)) => w.saturating_mul(h),
        _ => return err("the header gives neither POINTS nor WIDTH and HEIGHT"),
    };
    // Column (flattened, counting COUNT) of each wanted field.
    let column = |name: &str| -> Option<usize> {
        let mut c = 0;
        for f in &fields {
            if f.name == name {
                return Some(c);
            }
            c += f.count;
        }
        None
    };
    let (Some(x), Some(y), Some(z)) = (column("x"), column("y"), column("z")) else {
        return err("FIELDS has no x, y and z");
    };
    let normal_cols = match (column("normal_x"), column("normal_y"), column("normal_z")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let columns: usize = fields.iter().map(|f| f.count).sum();
    let body = &bytes[pos..];
    let mut values = vec![0.0f64; columns];
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n.min(body.len())),
        normals: normal_cols.map(|_| Vec::with_capacity(n.min(body.len()))),
    };
    let push = |values: &[f64], cloud: &mut PointCloud| {
        cloud.points.push([values[x] as f32, values[y] as f32, values[z] as f32]);
        if let (Some(ns), Some([a, b, c])) = (cloud.normals.as_mut(), normal_cols) {
            ns.push([values[a] as f32, values[b] as f32, values[c] as f32]);
        }
    };
    match data.as_str() {
        "ascii" => {
            let Ok(text) = std::str::from_utf8(body) else {
                return err("the ascii body is not text");
            };
            let mut lines = text.lines().filter(|l| !l.trim().is_empty());
            for i in 0..n {
                let Some(line) = lines.next() else {
                    return err(format!(
                        "the header announces {n} points but the body ends after {i}"
                    ));
                };
                let mut k = 0;
                for tok in line.split_ascii_whitespace() {
                    if k >= columns {
                        return err(format!("point {i} has more than {columns} values"));
                    }
                    values[k] = match tok.parse::<f64>() {
                        Ok(v) => v,
                        Err(_) if tok.eq_ignore_ascii_case("nan") => f64::NAN,
                        Err(_) => return err(format!("point {i}: {tok:?} is not a number")),
                    };
                    k += 1;
                }
                if k != columns {
                    return err(format!("point {i} has {k} values, the header says {columns}"));
                }
                push(&values, &mut cloud);
            }
        }
        "binary" => {
            let stride: usize = fields.iter().map(|f| f.size * f.count).sum();
            if n.saturating_mul(stride) > body.len() {
                return err(format!(
                    "the header announces {n} points of {stride} bytes but the body has {} bytes (truncated?)",
                    body.len()
                ));
            }
            for i in 0..n {
                let mut off = i * stride;
                let mut k = 0;
                for f in &fields {
                    for _ in 0..f.count {
                        values[k] = read_binary(&body[off..off + f.size], f.kind);
                        off += f.size;
                        k += 1;
                    }
                }
                push(&values, &mut cloud);
            }
        }
        "binary_compressed" => {
            return err(
                "DATA binary_compressed is not supported; re-save as binary (pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)",
            );
        }
        other => return err(format!("unknown DATA {other:?}")),
    }
    Ok(cloud)
}

fn read_binary(b: &[u8], kind: u8) -> f64 {
    let mut a = [0u8; 8];
    a[..b.len()].copy_from_slice(b);
    match (kind, b.len()) {
        (b'F', 4) => f64::from(f32::from_le_bytes([a[0], a[1], a[2], a[3]])),
        (b'F', _) => f64::from_le_bytes(a),
        (b'I', 1) => f64::from(a[0] as i8),
        (b'I', 2) => f64::from(i16::from_le_bytes([a[0], a[1]])),
        (b'I', 4) => f64::from(i32::from_le_bytes([a[0], a[1], a[2], a[3]])),
        (b'I', _) => i64::from_le_bytes(a) as f64,
        (_, 1) => f64::from(a[0]),
        (_, 2) => f64::from(u16::from_le_bytes([a[0], a[1]])),
        (_, 4) => f64::from(u32::from_le_bytes([a[0], a[1], a[2], a[3]])),
        _ => u64::from_le_bytes(a) as f64,
    }
}

/// Writes a PCD 0.7 file: fields `x y z` (and `normal_x normal_y normal_z`), `F 4`, unorganised
/// (HEIGHT 1). Same cloud, same bytes.
pub fn write_pcd<W: Write>(out: &mut W, cloud: &PointCloud, binary: bool) -> std::io::Result<()> {
    let normals = cloud.normals.as_deref().filter(|n| n.len() == cloud.points.len());
    let (fields, k) =
        if normals.is_some() { ("x y z normal_x normal_y normal_z", 6) } else { ("x y z", 3) };
    let n = cloud.points.len();
    let mut buf = format!(
        "# .PCD v0.7 - Point Cloud Data file format (written by transgrasp)\nVERSION 0.7\nFIELDS {fields}\n\
         SIZE{}\nTYPE{}\nCOUNT{}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {}\n",
        " 4".repeat(k),
        " F".repeat(k),
        " 1".repeat(k),
        if binary { "binary" } else { "ascii" }
    )
    .into_bytes();
    if binary {
        buf.reserve(n * k * 4);
        for (i, p) in cloud.points.iter().enumerate() {
            p.iter().for_each(|c| buf.extend_from_slice(&c.to_le_bytes()));
            if let Some(ns) = normals {
                ns[i].iter().for_each(|c| buf.extend_from_slice(&c.to_le_bytes()));
            }
        }
    } else {
        use std::fmt::Write as _;
        let mut s = String::with_capacity(n * k * 12);
        for (i, p) in cloud.points.iter().enumerate() {
            let _ = write!(s, "{} {} {}", p[0], p[1], p[2]);
            if let Some(ns) = normals {
                let _ = write!(s, " {} {} {}", ns[i][0], ns[i][1], ns[i][2]);
            }
            s.push('\n');
        }
        buf.extend_from_slice(s.as_bytes());
    }
    out.write_all(&buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_pcl_style_files_with_extra_fields() {
        let text = "# .PCD v.7\nVERSION .7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n\
            WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 4278190080\n0.5 0.25 -1 0\n";
        let c = parse_pcd(text.as_bytes()).unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [0.5, 0.25, -1.0]]);
        assert!(c.normals.is_none());
        // The same cloud in binary with a double x, an int16 field and a 2-count field.
        let mut b = b"VERSION 0.7\nFIELDS x y z tag pad\nSIZE 8 4 4 2 1\nTYPE F F F I U\nCOUNT 1 1 1 1 2\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n".to_vec();
        b.extend_from_slice(&1.5f64.to_le_bytes());
        b.extend_from_slice(&2.5f32.to_le_bytes());
        b.extend_from_slice(&(-3.0f32).to_le_bytes());
        b.extend_from_slice(&(-7i16).to_le_bytes());
        b.extend_from_slice(&[1, 2]);
        assert_eq!(parse_pcd(&b).unwrap().points, vec![[1.5, 2.5, -3.0]]);
    }

    #[test]
    fn malformed_pcd_is_an_error_naming_the_problem() {
        let cases: [(&[u8], &str); 6] = [
            (b"", "empty"),
            (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "no DATA"),
            (b"FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "x, y and z"),
            (
                b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n",
                "ends after 1",
            ),
            (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 9\nDATA binary\n\x00\x00", "truncated"),
            (
                b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n",
                "re-save as binary",
            ),
        ];
        for (bytes, needle) in cases {
            let e = parse_pcd(bytes).unwrap_err();
            assert!(e.0.contains(needle), "{:?} -> {e}", String::from_utf8_lossy(bytes));
        }
    }
}
