//! Point clouds: positions with optional normals, read and written as PLY (ascii, binary
//! little-endian) and PCD (ascii, binary), chosen by file extension.
//!
//! The PLY side shares the reader of [`crate::mesh::ply`] (faces, if any, are ignored); PCD is in
//! [`pcd`]. A cloud read from a file is checked: points finite, normals (when present) one per
//! point.

pub mod pcd;
pub mod smooth;
pub mod stray;

use std::path::{Path, PathBuf};

use crate::mesh::ply::{PlyFormat, parse_ply, write_ply};

/// A point cloud (metres, in whatever frame its producer states).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Positions.
    pub points: Vec<[f32; 3]>,
    /// Unit normals, one per point, when known.
    pub normals: Option<Vec<[f32; 3]>>,
}

/// The point-cloud file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudFormat {
    /// PLY, text.
    PlyAscii,
    /// PLY, binary little-endian.
    PlyBinary,
    /// PCD, `DATA ascii`.
    PcdAscii,
    /// PCD, `DATA binary`.
    PcdBinary,
}

/// Why a point cloud could not be read or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CloudError {
    /// The file could not be read.
    #[error("cannot read point cloud {path}: {source}; check that the path exists and is readable")]
    Read {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// The file could not be written.
    #[error(
        "cannot write point cloud {path}: {source}; check that the folder exists and is writable"
    )]
    Write {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// The extension names no point-cloud format.
    #[error("{path}: unsupported point-cloud extension {extension:?}; use .ply or .pcd")]
    UnsupportedExtension {
        /// The file.
        path: PathBuf,
        /// The extension found.
        extension: String,
    },
    /// The file is malformed.
    #[error(
        "{path} is not a valid {format} point cloud: {detail}; re-save it (e.g. with pcl or open3d) or check the file"
    )]
    Parse {
        /// The file.
        path: PathBuf,
        /// "PLY" or "PCD".
        format: &'static str,
        /// What was wrong.
        detail: String,
    },
    /// A point is infinite, or NaN in some coordinates but not all (a point that is NaN in
    /// all three is a camera's missing return, dropped on loading as PCL's organised clouds
    /// mean it).
    #[error(
        "{path}: point {index} is not finite ({value:?}); only a point that is NaN in all three coordinates (a camera's missing depth) is dropped on loading: fix or drop this one before saving"
    )]
    NonFinitePoint {
        /// The file.
        path: PathBuf,
        /// Index of the point.
        index: usize,
        /// Its coordinates.
        value: [f32; 3],
    },
    /// The cloud has no points.
    #[error("{path} holds no points; the view saw nothing, or the file is empty")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// Every point is a missing return (NaN in all three coordinates).
    #[error(
        "{path}: all {count} points are missing returns (NaN); the camera saw nothing of the object: check the segmentation mask and the depth range"
    )]
    AllMissing {
        /// The file.
        path: PathBuf,
        /// Points in the file.
        count: usize,
    },
}

impl PointCloud {
    /// A cloud without normals.
    pub fn from_points(points: Vec<[f32; 3]>) -> Self {
        PointCloud { points, normals: None }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Drops the missing returns (points NaN in all three coordinates, as an organised cloud
    /// of a depth camera marks the pixels without depth; their normals with them) and refuses
    /// any other non-finite point.
    fn check(mut self, path: &Path) -> Result<Self, CloudError> {
        if self.points.is_empty() {
            return Err(CloudError::Empty { path: path.into() });
        }
        let missing = |p: &[f32; 3]| p.iter().all(|c| c.is_nan());
        if let Some((index, p)) = self
            .points
            .iter()
            .enumerate()
            .find(|(_, p)| !missing(p) && p.iter().any(|c| !c.is_finite()))
        {
            return Err(CloudError::NonFinitePoint { path: path.into(), index, value: *p });
        }
        let count = self.points.len();
        let dropped = self.points.iter().filter(|p| missing(p)).count();
        if dropped == count {
            return Err(CloudError::AllMissing { path: path.into(), count });
        }
        if dropped > 0 {
            let keep: Vec<bool> = self.points.iter().map(|p| !missing(p)).collect();
            let mut kept = keep.iter();
            self.points.retain(|_| kept.next().copied().unwrap_or(false));
            if let Some(normals) = &mut self.normals {
                let mut kept = keep.iter();
                normals.retain(|_| kept.next().copied().unwrap_or(false));
            }
            tracing::warn!(
                "{}: dropped {dropped} of {count} points that are missing returns (NaN)",
                path.display()
            );
        }
        Ok(self)
    }
}

impl CloudFormat {
    /// The format for `path` (`.ply` or `.pcd`), binary or ascii.
    pub fn from_path(path: &Path, binary: bool) -> Result<Self, CloudError> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match (ext.as_str(), binary) {
            ("ply", true) => Ok(CloudFormat::PlyBinary),
            ("ply", false) => Ok(CloudFormat::PlyAscii),
            ("pcd", true) => Ok(CloudFormat::PcdBinary),
            ("pcd", false) => Ok(CloudFormat::PcdAscii),
            _ => Err(CloudError::UnsupportedExtension { path: path.into(), extension: ext }),
        }
    }
}

/// Parses cloud bytes; `path` gives the format (by extension) and names the file in errors.
pub fn parse_cloud(bytes: &[u8], path: &Path) -> Result<PointCloud, CloudError> {
    let cloud = match CloudFormat::from_path(path, true)? {
        CloudFormat::PlyAscii | CloudFormat::PlyBinary => {
            let d = parse_ply(bytes).map_err(|e| CloudError::Parse {
                path: path.into(),
                format: "PLY",
                detail: e.0,
            })?;
            PointCloud { points: d.positions, normals: d.normals }
        }
        CloudFormat::PcdAscii | CloudFormat::PcdBinary => pcd::parse_pcd(bytes)
            .map_err(|e| CloudError::Parse { path: path.into(), format: "PCD", detail: e.0 })?,
    };
    cloud.check(path)
}

/// Loads a point cloud from a `.ply` or `.pcd` file (any encoding).
pub fn load_cloud(path: impl AsRef<Path>) -> Result<PointCloud, CloudError> {
    let path = path.as_ref();
    CloudFormat::from_path(path, true)?;
    let bytes =
        std::fs::read(path).map_err(|source| CloudError::Read { path: path.into(), source })?;
    parse_cloud(&bytes, path)
}

/// Encodes a cloud in memory.
pub fn encode_cloud(cloud: &PointCloud, format: CloudFormat) -> Vec<u8> {
    let mut out = Vec::new();
    let normals = cloud.normals.as_deref();
    // Writing into a Vec cannot fail.
    let _ = match format {
        CloudFormat::PlyAscii => write_ply(&mut out, PlyFormat::Ascii, &cloud.points, normals, &[]),
        CloudFormat::PlyBinary => {
            write_ply(&mut out, PlyFormat::BinaryLittleEndian, &cloud.points, normals, &[])
        }
        CloudFormat::PcdAscii => pcd::write_pcd(&mut out, cloud, false),
        CloudFormat::PcdBinary => pcd::write_pcd(&mut out, cloud, true),
    };
    out
}

/// Saves a cloud to `path` (`.ply` or `.pcd`), binary or ascii.
pub fn save_cloud(
    cloud: &PointCloud,
    path: impl AsRef<Path>,
    binary: bool,
) -> Result<(), CloudError> {
    let path = path.as_ref();
    let format = CloudFormat::from_path(path, binary)?;
    std::fs::write(path, encode_cloud(cloud, format))
        .map_err(|source| CloudError::Write { path: path.into(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(normals: bool) -> PointCloud {
        let points: Vec<[f32; 3]> = (0..50)
            .map(|i| {
                let t = i as f32 * 0.37;
                [t.sin() * 0.1, t.cos() * 0.05, 0.6 + t * 1e-3]
            })
            .collect();
        let normals = normals.then(|| points.iter().map(|p| crate::mesh::normalize(*p)).collect());
        PointCloud { points, normals }
    }

    #[test]
    fn every_format_round_trips_with_and_without_normals() {
        let dir = std::env::temp_dir().join(format!("transgrasp-cloud-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for with_normals in [false, true] {
            let c = cloud(with_normals);
            for (name, binary) in
                [("a.ply", false), ("b.ply", true), ("c.pcd", false), ("d.pcd", true)]
            {
                let p = dir.join(name);
                save_cloud(&c, &p, binary).unwrap();
                assert_eq!(load_cloud(&p).unwrap(), c, "{name} normals={with_normals}");
            }
        }
    }

    #[test]
    fn missing_returns_are_dropped_with_their_normals() {
        let nan = [f32::NAN; 3];
        let cloud = PointCloud {
            points: vec![[0.0, 0.0, 1.0], nan, [0.1, 0.0, 1.0], nan],
            normals: Some(vec![
                [0.0, 0.0, -1.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [1.0, 0.0, 0.0],
            ]),
        };
        for format in [CloudFormat::PcdAscii, CloudFormat::PcdBinary, CloudFormat::PlyBinary] {
            let name = if matches!(format, CloudFormat::PlyBinary) { "c.ply" } else { "c.pcd" };
            let back = parse_cloud(&encode_cloud(&cloud, format), Path::new(name)).unwrap();
            assert_eq!(back.points, vec![[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]], "{name}");
            assert_eq!(back.normals, Some(vec![[0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]), "{name}");
        }
    }

    #[test]
    fn bad_clouds_are_errors_naming_the_problem() {
        let dir = std::env::temp_dir().join(format!("transgrasp-cloud-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(matches!(load_cloud(dir.join("missing.ply")), Err(CloudError::Read { .. })));
        assert!(matches!(
            load_cloud(dir.join("x.xyz")),
            Err(CloudError::UnsupportedExtension { .. })
        ));
        for name in ["e.ply", "e.pcd"] {
            std::fs::write(dir.join(name), b"").unwrap();
            assert!(matches!(load_cloud(dir.join(name)), Err(CloudError::Parse { .. })), "{name}");
            std::fs::write(dir.join(name), b"\x00\x01garbage\xff").unwrap();
            assert!(matches!(load_cloud(dir.join(name)), Err(CloudError::Parse { .. })), "{name}");
        }
        let nan = PointCloud::from_points(vec![[0.0, f32::NAN, 1.0]]);
        let bytes = encode_cloud(&nan, CloudFormat::PcdAscii);
        assert!(matches!(
            parse_cloud(&bytes, Path::new("n.pcd")),
            Err(CloudError::NonFinitePoint { index: 0, .. })
        ));
        let inf = PointCloud::from_points(vec![[0.0, 0.0, 1.0], [f32::INFINITY, 0.0, 1.0]]);
        let bytes = encode_cloud(&inf, CloudFormat::PlyAscii);
        assert!(matches!(
            parse_cloud(&bytes, Path::new("i.ply")),
            Err(CloudError::NonFinitePoint { index: 1, .. })
        ));
        let none = PointCloud::from_points(vec![[f32::NAN; 3]; 4]);
        let bytes = encode_cloud(&none, CloudFormat::PcdBinary);
        assert!(matches!(
            parse_cloud(&bytes, Path::new("m.pcd")),
            Err(CloudError::AllMissing { count: 4, .. })
        ));
        let empty = encode_cloud(&PointCloud::default(), CloudFormat::PlyBinary);
        assert!(matches!(parse_cloud(&empty, Path::new("z.ply")), Err(CloudError::Empty { .. })));
    }
}
