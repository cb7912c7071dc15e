//! The grasps JSON file: what `transgrasp label`, `trial` and `estimate` read and write.
//!
//! ```json
//! {
//!   "format": "transgrasp-grasps",
//!   "version": 1,
//!   "header": {
//!     "frame": "object",
//!     "units": "m",
//!     "gripper": "franka",
//!     "object": { "category": "mug", "name": "mug-source-0", "mesh": "assets/...obj",
//!                 "mesh_sha256": "..." },
//!     "source": "transgrasp label --seed 7",
//!     "seed": 7
//!   },
//!   "grasps": [
//!     { "rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation": [0,0,-0.1], "width": 0.05,
//!       "p1": [0,-0.025,0], "p2": [0,0.025,0], "depth": 0.1, "approach": [0,0,1],
//!       "loss": 0.3, "rank": 0, "score": 0.9 }
//!   ]
//! }
//! ```
//!
//! Each grasp carries both representations: the pose (`rotation` 3x3 row-major, whose columns
//! are the gripper's x, y (closing) and z (approach) axes; `translation`, the gripper origin;
//! `width`, the distance between the contacts) and the paper's points form `(p1, p2, depth,
//! approach)`. Reading checks the header (format, version, units `m`, frame `object` or
//! `camera`) and every grasp: finite numbers, a proper rotation, and both forms describing the
//! same gripper orientation and approach line (Algorithm 2 of the points gives the same `R`, and
//! the same `t` up to a shift along the closing axis, which Algorithm 1 does not fix). Errors
//! name the file, the grasp index and the fix.

use std::path::Path;

use serde::{Deserialize, Serialize};
use transgrasp_onboard::Vec3;
use transgrasp_onboard::grasp::{GraspError, GraspPoints, GraspPose, Mat3};

/// The `format` value of every grasps file.
pub const FORMAT: &str = "transgrasp-grasps";
/// The version this code writes and reads.
pub const VERSION: u32 = 1;
/// Largest deviation of `R^T R` from the identity (and of `det R` from 1) accepted.
pub const ROTATION_TOLERANCE: f64 = 1e-4;
/// Largest disagreement between the pose and Algorithm 2 of the points form: on the rotation's
/// entries, and on the translation off the closing axis (m).
pub const FORMS_TOLERANCE: f64 = 1e-3;

/// The frame the grasps are expressed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Frame {
    /// The object frame (z up, origin at the bounding box centre).
    Object,
    /// The camera frame (OpenCV: x right, y down, z forward).
    Camera,
}

/// Which object the grasps belong to. Every field is optional; write what is known.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectIdentity {
    /// Category (`mug`, `bottle`, `bowl`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub category: Option<String>,
    /// A name for the instance (generator name and seed, dataset id, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Path of the mesh, as given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh: Option<String>,
    /// SHA-256 of the mesh file, hex.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh_sha256: Option<String>,
    /// When `mesh` is a user's file moved into the category's canonical frame (`transgrasp
    /// label --source FILE`): that file and the motion from its coordinates to the grasps'.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placed_from: Option<SourcePlacement>,
}

/// A mesh file and the rigid motion `p_grasps = rotation p_file + translation` (metres) that
/// put it in the frame of a grasps file: what maps the labels back onto the user's own file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourcePlacement {
    /// Path of the file, as given.
    pub file: String,
    /// SHA-256 of the file, hex.
    pub file_sha256: String,
    /// Rotation, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Translation (m).
    pub translation: [f64; 3],
    /// How the motion was found.
    pub how: String,
}

/// The file header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspsHeader {
    /// Frame of every pose and point.
    pub frame: Frame,
    /// Always `"m"`.
    pub units: String,
    /// Gripper name (a preset such as `franka`, or the gripper file's `name`).
    pub gripper: String,
    /// The object.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<ObjectIdentity>,
    /// What produced the file (a command line, a tool name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// The seed of the run that produced it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

impl GraspsHeader {
    /// A header for `frame` and `gripper`, units metres, nothing else set.
    pub fn new(frame: Frame, gripper: &str) -> Self {
        GraspsHeader {
            frame,
            units: "m".to_string(),
            gripper: gripper.to_string(),
            object: None,
            source: None,
            seed: None,
        }
    }
}

/// One grasp in both representations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspRecord {
    /// Rotation, row-major; its columns are the gripper's x, y (closing), z (approach) axes.
    pub rotation: [[f64; 3]; 3],
    /// Gripper origin (m).
    pub translation: [f64; 3],
    /// Distance between the contact points (m).
    pub width: f64,
    /// Contact of the `-y` finger (m).
    pub p1: [f64; 3],
    /// Contact of the `+y` finger (m).
    pub p2: [f64; 3],
    /// Approach depth: gripper origin to the contact line along the approach (m).
    pub depth: f64,
    /// Approach vector.
    pub approach: [f64; 3],
    /// Refinement loss, if refined.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// Rank after selection (0 = chosen).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rank: Option<u32>,
    /// A quality score in [0, 1]. `transgrasp label` writes each label's robustness: the
    /// fraction of its jittered lift-and-shake trials on the source that held; the selection
    /// prefers transferred grasps of the best-scored labels (a label without one counts 1.0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
}

fn v3(v: &Vec3) -> [f64; 3] {
    [f64::from(v.x), f64::from(v.y), f64::from(v.z)]
}

fn to_vec3(a: &[f64; 3]) -> Vec3 {
    Vec3::new(a[0] as f32, a[1] as f32, a[2] as f32)
}

impl GraspRecord {
    /// A record from the points form, its pose computed by Algorithm 2.
    pub fn from_points(g: &GraspPoints) -> Result<Self, GraspError> {
        let pose = g.to_pose()?;
        Ok(Self::from_pose_and_points(&pose, g))
    }

    /// A record from both forms as given (e.g. a sampled pose and its Algorithm 1 points).
    pub fn from_pose_and_points(pose: &GraspPose, g: &GraspPoints) -> Self {
        let r = &pose.rotation;
        let row = |i: usize| [f64::from(r[(i, 0)]), f64::from(r[(i, 1)]), f64::from(r[(i, 2)])];
        GraspRecord {
            rotation: [row(0), row(1), row(2)],
            translation: v3(&pose.translation),
            width: f64::from(pose.width),
            p1: v3(&g.p1),
            p2: v3(&g.p2),
            depth: f64::from(g.depth),
            approach: v3(&g.approach),
            loss: None,
            rank: None,
            score: None,
        }
    }

    /// The points form.
    pub fn to_points(&self) -> GraspPoints {
        GraspPoints {
            p1: to_vec3(&self.p1),
            p2: to_vec3(&self.p2),
            depth: self.depth as f32,
            approach: to_vec3(&self.approach),
        }
    }

    /// The pose.
    pub fn to_pose(&self) -> GraspPose {
        let r = &self.rotation;
        GraspPose {
            rotation: Mat3::new(
                r[0][0] as f32,
                r[0][1] as f32,
                r[0][2] as f32,
                r[1][0] as f32,
                r[1][1] as f32,
                r[1][2] as f32,
                r[2][0] as f32,
                r[2][1] as f32,
                r[2][2] as f32,
            ),
            translation: to_vec3(&self.translation),
            width: self.width as f32,
        }
    }

    /// Checks this grasp; the message says what is wrong.
    pub fn check(&self) -> Result<(), String> {
        let numbers = self
            .rotation
            .iter()
            .flatten()
            .chain(&self.translation)
            .chain(&self.p1)
            .chain(&self.p2)
            .chain(&self.approach)
            .chain([&self.width, &self.depth]);
        if numbers.into_iter().any(|x| !x.is_finite()) {
            return Err("a number is not finite".to_string());
        }
        if self.width < 0.0 {
            return Err(format!("`width` is negative ({})", self.width));
        }
        let r = nalgebra::Matrix3::from_fn(|i, j| self.rotation[i][j]);
        let orth = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
        let det = r.determinant();
        if orth > ROTATION_TOLERANCE || (det - 1.0).abs() > ROTATION_TOLERANCE {
            return Err(format!(
                "`rotation` is not a rotation (|R^T R - I| = {orth:.2e}, det = {det:.6}); \
                 write it row-major with the gripper axes as columns"
            ));
        }
        let points = self.to_points();
        let from_points = points
            .to_pose()
            .map_err(|e| format!("the points form (p1, p2, depth, approach) is unusable: {e}"))?;
        let pose = self.to_pose();
        let rot_err = (from_points.rotation - pose.rotation).abs().max();
        let dt = from_points.translation - pose.translation;
        let y = pose.closing_axis();
        let off_axis = (dt - y * dt.dot(&y)).norm();
        if f64::from(rot_err) > FORMS_TOLERANCE || f64::from(off_axis) > FORMS_TOLERANCE {
            return Err(format!(
                "the pose and the points form disagree (rotation by {rot_err:.2e}, translation \
                 off the closing axis by {off_axis:.2e} m): regenerate one from the other with \
                 Algorithm 2 (GraspRecord::from_points)"
            ));
        }
        Ok(())
    }
}

/// A grasps file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspsFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`VERSION`].
    pub version: u32,
    /// Frame, units, gripper, object.
    pub header: GraspsHeader,
    /// The grasps.
    pub grasps: Vec<GraspRecord>,
}

/// Why a grasps file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum GraspsFileError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The IO error.
        source: std::io::Error,
    },
    /// Not JSON, or JSON of the wrong shape (a missing or unknown key, a wrong type).
    #[error(
        "{origin}: not a grasps file: {source} (expected {{\"format\": \"{FORMAT}\", \
         \"version\": {VERSION}, \"header\": {{...}}, \"grasps\": [...]}})"
    )]
    Json {
        /// File or string.
        origin: String,
        /// The JSON error, with line and column.
        source: serde_json::Error,
    },
    /// The header is unusable.
    #[error("{origin}: {message}")]
    Header {
        /// File or string.
        origin: String,
        /// What is wrong and the fix.
        message: String,
    },
    /// A grasp is unusable.
    #[error("{origin}: grasp {index}: {message}")]
    Grasp {
        /// File or string.
        origin: String,
        /// Index in `grasps`.
        index: usize,
        /// What is wrong and the fix.
        message: String,
    },
}

impl GraspsFile {
    /// A file of `grasps` under `header`.
    pub fn new(header: GraspsHeader, grasps: Vec<GraspRecord>) -> Self {
        GraspsFile { format: FORMAT.to_string(), version: VERSION, header, grasps }
    }

    /// Checks the header and every grasp; `origin` names the file in errors.
    pub fn validate(&self, origin: &str) -> Result<(), GraspsFileError> {
        let header =
            |message: String| GraspsFileError::Header { origin: origin.to_string(), message };
        if self.format != FORMAT {
            return Err(header(format!("`format` is \"{}\", expected \"{FORMAT}\"", self.format)));
        }
        if self.version != VERSION {
            return Err(header(format!(
                "`version` {} is not supported (this build reads version {VERSION})",
                self.version
            )));
        }
        if self.header.units != "m" {
            return Err(header(format!(
                "`header.units` is \"{}\": grasps files are in metres, write \"m\" and convert",
                self.header.units
            )));
        }
        if self.header.gripper.trim().is_empty() {
            return Err(header(
                "`header.gripper` is empty: name the gripper (e.g. \"franka\")".into(),
            ));
        }
        for (index, g) in self.grasps.iter().enumerate() {
            g.check().map_err(|message| GraspsFileError::Grasp {
                origin: origin.to_string(),
                index,
                message,
            })?;
        }
        Ok(())
    }

    /// Parses and validates JSON text; `origin` names it in errors.
    pub fn from_json_str(text: &str, origin: &str) -> Result<Self, GraspsFileError> {
        let file: GraspsFile = serde_json::from_str(text)
            .map_err(|source| GraspsFileError::Json { origin: origin.to_string(), source })?;
        file.validate(origin)?;
        Ok(file)
    }

    /// Validates and serialises to pretty JSON.
    pub fn to_json_string(&self) -> Result<String, GraspsFileError> {
        self.validate("grasps to write")?;
        serde_json::to_string_pretty(self)
            .map_err(|source| GraspsFileError::Json { origin: "grasps to write".into(), source })
    }

    /// Reads and validates the file at `path`.
    pub fn read(path: &Path) -> Result<Self, GraspsFileError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|source| GraspsFileError::Io { path: origin.clone(), source })?;
        Self::from_json_str(&text, &origin)
    }

    /// Validates and writes the file at `path` (creating parent directories).
    pub fn write(&self, path: &Path) -> Result<(), GraspsFileError> {
        let origin = path.display().to_string();
        self.validate(&origin)?;
        let text = self.to_json_string()?;
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .map_err(|source| GraspsFileError::Io { path: origin.clone(), source })?;
        }
        std::fs::write(path, text + "\n")
            .map_err(|source| GraspsFileError::Io { path: origin, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f32 precision of coordinates round-tripped through f64 JSON (m).
    const COORD_TOLERANCE: f32 = 1e-6;

    fn sample_file() -> GraspsFile {
        let grasps = (0..3)
            .map(|i| {
                let a = 0.3 * i as f32;
                let y = Vec3::new(a.cos(), a.sin(), 0.0);
                let g = GraspPoints {
                    p1: -y * 0.03,
                    p2: y * 0.03,
                    depth: 0.1,
                    approach: Vec3::new(0.0, 0.0, -1.0),
                };
                let mut r = GraspRecord::from_points(&g).unwrap();
                r.rank = Some(i);
                r.loss = Some(0.5 * f64::from(i));
                r
            })
            .collect();
        let mut header = GraspsHeader::new(Frame::Object, "franka");
        header.object = Some(ObjectIdentity {
            category: Some("mug".into()),
            name: Some("test-mug".into()),
            ..Default::default()
        });
        header.seed = Some(7);
        GraspsFile::new(header, grasps)
    }

    #[test]
    fn write_read_round_trip() {
        let file = sample_file();
        let dir = std::env::temp_dir().join(format!("transgrasp-grasps-{}", std::process::id()));
        let path = dir.join("g.json");
        file.write(&path).unwrap();
        let back = GraspsFile::read(&path).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(back.header, file.header);
        assert_eq!(back.grasps.len(), 3);
        for (a, b) in back.grasps.iter().zip(&file.grasps) {
            let (pa, pb) = (a.to_points(), b.to_points());
            assert!((pa.p1 - pb.p1).norm() < COORD_TOLERANCE);
            assert!((a.to_pose().translation - b.to_pose().translation).norm() < COORD_TOLERANCE);
            assert_eq!(a.rank, b.rank);
        }
        // Optional fields are omitted when absent.
        let text = file.to_json_string().unwrap();
        assert!(!text.contains("\"score\""));
        assert!(text.contains("\"frame\": \"object\""));
    }

    fn error_of(edit: impl FnOnce(&mut serde_json::Value)) -> String {
        let mut v = serde_json::to_value(sample_file()).unwrap();
        edit(&mut v);
        GraspsFile::from_json_str(&v.to_string(), "g.json").unwrap_err().to_string()
    }

    #[test]
    fn bad_files_give_clear_errors() {
        let e = GraspsFile::from_json_str("{ nope", "g.json").unwrap_err().to_string();
        assert!(e.contains("g.json: not a grasps file"), "{e}");
        let e = error_of(|v| {
            v["grasps"][1].as_object_mut().unwrap().remove("width");
        });
        assert!(e.contains("missing field `width`"), "{e}");
        let e = error_of(|v| v["header"]["frame"] = "world".into());
        assert!(e.contains("unknown variant `world`"), "{e}");
        let e = error_of(|v| v["header"]["units"] = "mm".into());
        assert!(e.contains("`header.units` is \"mm\""), "{e}");
        let e = error_of(|v| v["version"] = 9.into());
        assert!(e.contains("`version` 9 is not supported"), "{e}");
        let e = error_of(|v| v["format"] = "other".into());
        assert!(e.contains("`format` is \"other\""), "{e}");
        let e = error_of(|v| v["grasps"][2]["rotation"][0][0] = 2.0.into());
        assert!(e.contains("grasp 2: `rotation` is not a rotation"), "{e}");
        let e = error_of(|v| v["grasps"][0]["translation"][2] = 0.5.into());
        assert!(e.contains("grasp 0: the pose and the points form disagree"), "{e}");
        let e = error_of(|v| v["grasps"][1]["p2"] = v["grasps"][1]["p1"].clone());
        assert!(e.contains("grasp 1: the points form"), "{e}");
        let e = error_of(|v| v["grasps"][0]["width"] = (-1.0).into());
        assert!(e.contains("`width` is negative"), "{e}");
        let e = error_of(|v| v["grasps"][0]["p1"] = serde_json::json!([0.0, 1.0]));
        assert!(e.contains("invalid length 2"), "{e}");
        let e = GraspsFile::read(Path::new("/nonexistent/g.json")).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/g.json"), "{e}");
    }

    #[test]
    fn a_shift_along_the_closing_axis_is_accepted() {
        // Algorithm 1 centres nothing along y: a pose whose origin is off the contacts' middle
        // along the closing axis is still consistent with its points.
        let mut file = sample_file();
        let g = &mut file.grasps[0];
        let y = g.to_pose().closing_axis();
        for (t, dy) in g.translation.iter_mut().zip(y.iter()) {
            *t += 0.004 * f64::from(*dy);
        }
        file.validate("g.json").unwrap();
    }
}
