//! Gripper description files: one TOML file per gripper, parsed and validated into the plain
//! [`GripperGeometry`] that the onboard core, the simulator and the driver share.
//!
//! Two presets ship with the project and are embedded in the binary, so `--gripper franka`
//! works without a path: `franka` (`assets/grippers/franka.toml`, the paper's hand) and
//! `jaco2-2f` (`assets/grippers/jaco2-2f.toml`, the Kinova KG-2 as a parallel jaw). Any other
//! value is read as a path. The files document every key and cite their sources; a bad file
//! gives an error naming the key and the fix.
//!
//! ```
//! let spec = transgrasp::gripper::load("franka").unwrap();
//! assert_eq!(spec.name, "franka");
//! assert!((spec.geometry.stroke - 0.08).abs() < 1e-6);
//! ```

use std::path::Path;

use serde::Deserialize;
use transgrasp_protocol::gripper::{BoxShape, GripperError, GripperGeometry};

/// The presets embedded in the binary: (name, TOML text).
pub const PRESETS: &[(&str, &str)] = &[
    ("franka", include_str!("../../assets/grippers/franka.toml")),
    ("jaco2-2f", include_str!("../../assets/grippers/jaco2-2f.toml")),
];

/// A complete example to point users at.
const EXAMPLE: &str = "assets/grippers/franka.toml";

/// A parsed, validated gripper.
#[derive(Debug, Clone, PartialEq)]
pub struct GripperSpec {
    /// The gripper's `name` key (e.g. `franka`).
    pub name: String,
    /// The optional `description` key.
    pub description: Option<String>,
    /// The validated geometry.
    pub geometry: GripperGeometry,
    /// Where it came from: `preset franka` or the file path.
    pub origin: String,
}

/// Why a gripper description could not be used.
#[derive(Debug, thiserror::Error)]
pub enum GripperFileError {
    /// Not a preset name and not a readable file.
    #[error(
        "gripper `{spec}` is neither a preset ({presets}) nor a readable file: {source}; \
         pass a preset name or the path of a gripper TOML file (see {EXAMPLE})"
    )]
    NotFound {
        /// What was asked for.
        spec: String,
        /// The preset names.
        presets: String,
        /// The IO error of opening it as a file.
        source: std::io::Error,
    },
    /// The TOML is malformed, a key is missing or unknown, or a value has the wrong type.
    #[error("{origin}: {message}\n(every key is described in {EXAMPLE})")]
    Parse {
        /// File or preset.
        origin: String,
        /// The TOML error, with line, column and key.
        message: String,
    },
    /// The closing axis is not `y`.
    #[error(
        "{origin}: `closing_axis` is \"{found}\" but the gripper frame closes along y by \
         convention: set `closing_axis = \"y\"` and express the boxes in that frame"
    )]
    ClosingAxis {
        /// File or preset.
        origin: String,
        /// The value found.
        found: String,
    },
    /// The `name` key is empty.
    #[error("{origin}: `name` must not be empty")]
    EmptyName {
        /// File or preset.
        origin: String,
    },
    /// The values parse but are inconsistent (negative sizes, overlapping boxes, ...).
    #[error("{origin}: {source}")]
    Invalid {
        /// File or preset.
        origin: String,
        /// What is wrong, naming the key.
        source: GripperError,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GripperFile {
    name: String,
    #[serde(default)]
    description: Option<String>,
    closing_axis: String,
    palm: PalmSection,
    finger: FingerSection,
    motion: MotionSection,
    contact: ContactSection,
    mass: MassSection,
    mount: MountSection,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PalmSection {
    center: [f64; 3],
    size: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FingerSection {
    size: [f64; 3],
    base_z: f64,
    tip_z: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MotionSection {
    stroke: f64,
    #[serde(default)]
    approach_clearance: f64,
    tcp_z: f64,
    max_force: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ContactSection {
    friction: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MassSection {
    palm: f64,
    finger: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MountSection {
    tool_frame_z: f64,
    tool_frame_yaw: f64,
}

fn f32s(v: [f64; 3]) -> [f32; 3] {
    v.map(|c| c as f32)
}

fn halves(v: [f64; 3]) -> [f32; 3] {
    v.map(|c| (0.5 * c) as f32)
}

/// Parses and validates the TOML `text`; `origin` names it in errors.
pub fn parse(text: &str, origin: &str) -> Result<GripperSpec, GripperFileError> {
    let file: GripperFile = toml::from_str(text).map_err(|e| GripperFileError::Parse {
        origin: origin.to_string(),
        message: e.to_string().trim_end().to_string(),
    })?;
    if file.closing_axis.trim() != "y" {
        return Err(GripperFileError::ClosingAxis {
            origin: origin.to_string(),
            found: file.closing_axis,
        });
    }
    if file.name.trim().is_empty() {
        return Err(GripperFileError::EmptyName { origin: origin.to_string() });
    }
    let geometry = GripperGeometry {
        palm: BoxShape { center: f32s(file.palm.center), half_extents: halves(file.palm.size) },
        finger_half_extents: halves(file.finger.size),
        finger_base_z: file.finger.base_z as f32,
        finger_tip_z: file.finger.tip_z as f32,
        stroke: file.motion.stroke as f32,
        approach_clearance: file.motion.approach_clearance as f32,
        tcp_z: file.motion.tcp_z as f32,
        tool_frame_z: file.mount.tool_frame_z as f32,
        tool_frame_yaw: file.mount.tool_frame_yaw as f32,
        max_force: file.motion.max_force as f32,
        friction: file.contact.friction as f32,
        finger_mass: file.mass.finger as f32,
        palm_mass: file.mass.palm as f32,
    };
    geometry
        .validate()
        .map_err(|source| GripperFileError::Invalid { origin: origin.to_string(), source })?;
    Ok(GripperSpec {
        name: file.name,
        description: file.description,
        geometry,
        origin: origin.to_string(),
    })
}

/// The embedded TOML of preset `name`, if it is one.
pub fn preset_text(name: &str) -> Option<&'static str> {
    PRESETS.iter().find(|(n, _)| *n == name).map(|(_, text)| *text)
}

/// Reads and validates the gripper file at `path`.
pub fn load_file(path: &Path) -> Result<GripperSpec, GripperFileError> {
    let origin = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| GripperFileError::NotFound {
        spec: origin.clone(),
        presets: preset_names(),
        source,
    })?;
    parse(&text, &origin)
}

/// A preset by name (`franka`, `jaco2-2f`), else the file at that path.
pub fn load(spec: &str) -> Result<GripperSpec, GripperFileError> {
    match preset_text(spec) {
        Some(text) => parse(text, &format!("preset {spec}")),
        None => load_file(Path::new(spec)),
    }
}

fn preset_names() -> String {
    PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f64 -> f32 rounding slack between the TOML presets and the protocol constants.
    const PRESET_TOLERANCE: f32 = 1e-7;

    fn close(a: &GripperGeometry, b: &GripperGeometry) -> bool {
        let fields = |g: &GripperGeometry| {
            let mut v = Vec::new();
            v.extend(g.palm.center);
            v.extend(g.palm.half_extents);
            v.extend(g.finger_half_extents);
            v.extend([
                g.finger_base_z,
                g.finger_tip_z,
                g.stroke,
                g.tcp_z,
                g.tool_frame_z,
                g.tool_frame_yaw,
                g.max_force,
                g.friction,
                g.finger_mass,
                g.palm_mass,
            ]);
            v
        };
        fields(a).iter().zip(fields(b)).all(|(x, y)| (x - y).abs() <= PRESET_TOLERANCE)
    }

    #[test]
    fn presets_parse_and_match_the_protocol_constants() {
        let franka = load("franka").unwrap();
        assert_eq!(franka.name, "franka");
        assert!(close(&franka.geometry, &GripperGeometry::FRANKA), "{:?}", franka.geometry);
        let jaco = load("jaco2-2f").unwrap();
        assert_eq!(jaco.name, "jaco2-2f");
        assert!(close(&jaco.geometry, &GripperGeometry::JACO2_2F), "{:?}", jaco.geometry);
        // The paper's Franka finger band and opening.
        assert!((franka.geometry.finger_base_z - 0.066).abs() < PRESET_TOLERANCE);
        assert!((franka.geometry.finger_tip_z - 0.112).abs() < PRESET_TOLERANCE);
    }

    #[test]
    fn a_path_works_too() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/grippers/jaco2-2f.toml");
        let spec = load(path.to_str().unwrap()).unwrap();
        assert_eq!(spec.name, "jaco2-2f");
        assert!(spec.origin.ends_with("jaco2-2f.toml"));
    }

    fn franka_with(from: &str, to: &str) -> String {
        let text = preset_text("franka").unwrap();
        assert!(text.contains(from), "fixture: {from}");
        text.replacen(from, to, 1)
    }

    fn error_of(text: &str) -> String {
        parse(text, "test.toml").unwrap_err().to_string()
    }

    #[test]
    fn each_class_of_bad_file_gives_its_error() {
        // Missing key.
        let e = error_of(&franka_with("stroke = 0.08\n", ""));
        assert!(e.contains("missing field `stroke`") && e.contains("test.toml"), "{e}");
        // Wrong type.
        let e = error_of(&franka_with("max_force = 70.0", "max_force = \"strong\""));
        assert!(e.contains("max_force") || e.contains("invalid type"), "{e}");
        assert!(e.contains("invalid type"), "{e}");
        // Wrong array length.
        let e = error_of(&franka_with("size = [0.022, 0.02, 0.046]", "size = [0.022, 0.02]"));
        assert!(e.contains("invalid length"), "{e}");
        // Unknown key (a typo).
        let e = error_of(&franka_with("stroke = 0.08", "stroke = 0.08\nstrok = 0.08"));
        assert!(e.contains("unknown field `strok`"), "{e}");
        // Negative size.
        let e =
            error_of(&franka_with("size = [0.022, 0.02, 0.046]", "size = [0.022, -0.02, 0.046]"));
        assert!(e.contains("`finger.size[1]` must be greater than zero"), "{e}");
        // Fingers overlapping the palm.
        let e = error_of(&franka_with("center = [0.0, 0.0, 0.033]", "center = [0.0, 0.0, 0.05]"));
        assert!(e.contains("the fingers overlap the palm"), "{e}");
        // Stroke larger than the palm.
        let e = error_of(&franka_with("stroke = 0.08", "stroke = 0.3"));
        assert!(e.contains("`motion.stroke` is too large for the palm"), "{e}");
        // Zero force.
        let e = error_of(&franka_with("max_force = 70.0", "max_force = 0.0"));
        assert!(e.contains("`motion.max_force` must be greater than zero"), "{e}");
        // Finger length inconsistent with base and tip.
        let e = error_of(&franka_with("tip_z = 0.112", "tip_z = 0.15"));
        assert!(e.contains("must equal `finger.tip_z - finger.base_z`"), "{e}");
        // Closing axis other than y.
        let e = error_of(&franka_with("closing_axis = \"y\"", "closing_axis = \"x\""));
        assert!(e.contains("closing_axis"), "{e}");
        // Not TOML at all.
        let e = error_of("name = ");
        assert!(e.contains("test.toml"), "{e}");
        // Neither a preset nor a file.
        let e = load("no-such-gripper").unwrap_err().to_string();
        assert!(e.contains("franka, jaco2-2f") && e.contains("no-such-gripper"), "{e}");
    }
}
