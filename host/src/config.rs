//! The pipeline configuration: one TOML file for the parameters of the whole pipeline (the
//! gripper, the camera, how many grasps, refinement, the host link, the actuator bus, the
//! physics trial), read by `transgrasp demo --config F`.
//!
//! Every key has a default that works with the shipped assets, so an empty file (or no file) is a
//! valid configuration; `assets/config/default.toml` lists every key with its default and what it
//! means. A file is checked in two steps, and each error names the key and the fix:
//!
//! 1. the TOML must parse into the schema: an unknown key (a typo), a wrong type or an unknown
//!    choice is reported by `toml` with the line, the column and the key;
//! 2. the values must make sense together: [`PipelineConfig::validate`] checks ranges,
//!    required companions (a serial link needs `link.port`) and the gripper file.
//!
//! Relative paths are looked up from the current directory first and then from the project's
//! root (the folder holding `assets/`), so the defaults work from anywhere inside a clone.
//!
//! ```
//! let cfg = transgrasp::config::PipelineConfig::from_toml_str(
//!     "[grasps]\ncandidates = 50\n", "inline").unwrap();
//! assert_eq!(cfg.grasps.candidates, 50);
//! assert_eq!(cfg.refine.steps, 10);
//! let err = transgrasp::config::PipelineConfig::from_toml_str(
//!     "[grasps]\ncandidates = 0\n", "inline").unwrap_err();
//! assert!(err.to_string().contains("`grasps.candidates`"));
//! ```

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use transgrasp_onboard::refine::{
    CollisionReduction, LossWeights, MAX_GRASPS_PER_BATCH, NormalDerivative, RefineConfig, RegNorm,
};

use crate::gripper::{self, GripperSpec};
use crate::render::{Intrinsics, NoiseModel, RealSenseNoise, RenderOptions, ViewSampler};

/// The documented example configuration (every key at its default), embedded in the binary.
pub const DEFAULT_TOML: &str = include_str!("../../assets/config/default.toml");

/// Where the example file lives in the repository (named in error messages).
pub const EXAMPLE_PATH: &str = "assets/config/default.toml";

/// Most refinement steps accepted (the paper uses 10; more is a typo guard).
pub const MAX_REFINE_STEPS: u32 = 1000;

/// The onboard watchdog stops all motion after this many milliseconds without a heartbeat: the
/// host's heartbeat period must be shorter.
pub const WATCHDOG_MS: u64 = 250;

/// Largest image side accepted for custom intrinsics (pixels).
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// The whole pipeline's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Gripper: a preset name (`franka`, `jaco2-2f`) or the path of a gripper TOML file.
    pub gripper: String,
    /// Where the trained models, the source labels and the onboard models are.
    pub assets: AssetsConfig,
    /// The depth camera that sees the object.
    pub camera: CameraConfig,
    /// How many grasps are transferred, refined and kept.
    pub grasps: GraspsConfig,
    /// Refinement (the onboard core's Adam over `L_anti`, `L_touch`, `L_collision`, `L_reg`).
    pub refine: RefineSection,
    /// The host <-> onboard link.
    pub link: LinkConfig,
    /// The JACO actuator bus the onboard driver talks to.
    pub bus: BusConfig,
    /// The physics trial that judges the executed grasp.
    pub trial: TrialConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            gripper: "jaco2-2f".into(),
            assets: AssetsConfig::default(),
            camera: CameraConfig::default(),
            grasps: GraspsConfig::default(),
            refine: RefineSection::default(),
            link: LinkConfig::default(),
            bus: BusConfig::default(),
            trial: TrialConfig::default(),
        }
    }
}

/// Asset folders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AssetsConfig {
    /// Trained float models: `<models>/<category>.safetensors` + `.json`.
    pub models: PathBuf,
    /// Source-instance grasp labels: `<labels>/<gripper>/<category>.json` where that file
    /// exists, else `<labels>/<category>.json`.
    pub labels: PathBuf,
    /// Quantized onboard models: `<onboard>/<category>.tgq`.
    pub onboard: PathBuf,
}

impl Default for AssetsConfig {
    fn default() -> Self {
        AssetsConfig {
            models: "assets/models".into(),
            labels: "assets/labels".into(),
            onboard: "assets/onboard".into(),
        }
    }
}

/// A camera preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraPreset {
    /// Intel RealSense D435 at 640x480 ([`Intrinsics::d435`]).
    D435,
    /// The paper's 192x192 camera at 20 degrees ([`Intrinsics::paper`]).
    Paper,
}

/// Depth noise choice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseChoice {
    /// Exact depth.
    None,
    /// RealSense-like axial noise and edge dropout ([`RealSenseNoise::default`]).
    Realsense,
}

/// Custom pinhole intrinsics (pixels); all six keys are required when the table is given.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsConfig {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Focal length along x.
    pub fx: f32,
    /// Focal length along y.
    pub fy: f32,
    /// Principal point x.
    pub cx: f32,
    /// Principal point y.
    pub cy: f32,
}

/// The camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// The preset, used when `camera.intrinsics` is absent.
    pub preset: CameraPreset,
    /// Custom intrinsics (override the preset).
    pub intrinsics: Option<IntrinsicsConfig>,
    /// Depth noise.
    pub noise: NoiseChoice,
    /// With `noise = "realsense"`: the probability that a pixel on a depth edge takes a
    /// mixed depth between the two surfaces ([`RealSenseNoise::flying_pixels`]).
    pub flying_pixels: f32,
    /// Render a table under the object (segmented out of the cloud).
    pub table: bool,
    /// Camera distance range from the object centre (m), drawn uniformly.
    pub distance: [f32; 2],
    /// Camera elevation range above the table (degrees).
    pub elevation_deg: [f32; 2],
}

impl Default for CameraConfig {
    fn default() -> Self {
        let views = ViewSampler::default();
        CameraConfig {
            preset: CameraPreset::D435,
            intrinsics: None,
            noise: NoiseChoice::Realsense,
            flying_pixels: 0.0,
            table: true,
            distance: views.distance,
            elevation_deg: views.elevation_deg,
        }
    }
}

/// Grasp counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GraspsConfig {
    /// Transferred grasps sent to refinement (the paper: 100).
    pub candidates: usize,
    /// Grasps kept after selection (drawn, written, ranked).
    pub top: usize,
    /// Density (kg/m^3) the selection assumes of the object when it weighs the reconstruction
    /// (default 2400, glazed ceramic, as the physics trials assume; water 1000).
    pub density_kg_m3: f32,
    /// The clear grasps whose gravity moment about their closing line is within this (N m)
    /// rank first (default 0.3, measured with the KG-2; `inf`: the order without it).
    pub max_moment_nm: f32,
}

impl Default for GraspsConfig {
    fn default() -> Self {
        use crate::transfer::pipeline::{ASSUMED_DENSITY_KG_M3, MAX_MOMENT_NM};
        GraspsConfig {
            candidates: 100,
            top: 5,
            density_kg_m3: ASSUMED_DENSITY_KG_M3,
            max_moment_nm: MAX_MOMENT_NM,
        }
    }
}

/// Loss weights (the paper's 100 / 10 / 20 / 200).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WeightsConfig {
    /// Weight of `L_anti`.
    pub anti: f32,
    /// Weight of `L_touch`.
    pub touch: f32,
    /// Weight of `L_collision`.
    pub collision: f32,
    /// Weight of `L_reg`.
    pub reg: f32,
}

impl Default for WeightsConfig {
    fn default() -> Self {
        let w = LossWeights::PAPER;
        WeightsConfig { anti: w.anti, touch: w.touch, collision: w.collision, reg: w.reg }
    }
}

/// How the normal's derivative in `L_anti` is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NormalDerivativeChoice {
    /// Exact chain rule with a finite-difference Hessian (central differences).
    Hessian,
    /// The same with forward differences from the contact's gradient (half the probes).
    HessianForward,
    /// Normals held constant.
    Constant,
}

/// Norm of the offsets in `L_reg`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RegNormChoice {
    /// Euclidean norms (the paper).
    Euclidean,
    /// Squared norms.
    Squared,
}

/// Aggregation of `L_collision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CollisionChoice {
    /// Mean over gripper points (the paper).
    Mean,
    /// Sum over gripper points (the reference code).
    Sum,
}

/// Refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineSection {
    /// Adam steps (the paper: 10; 0 evaluates without moving).
    pub steps: u32,
    /// Adam learning rate (the paper: 1e-3).
    pub learning_rate: f32,
    /// Loss weights.
    pub weights: WeightsConfig,
    /// Normal derivative of `L_anti`.
    pub normal_derivative: NormalDerivativeChoice,
    /// Norm of `L_reg`.
    pub reg_norm: RegNormChoice,
    /// Aggregation of `L_collision`.
    pub collision: CollisionChoice,
    /// Finger opening of the collision points beyond the grasp width (m).
    pub opening_margin: f32,
    /// Clearance the collision loss asks of the gripper points (m; 0, the paper's, by default).
    pub collision_margin: f32,
    /// After the last step, back the gripper off when its palm is nearer the object than
    /// `palm_trigger`, until the palm clears it by this much (m; 0 turns it off, the paper's
    /// refinement has no such step).
    pub palm_clearance: f32,
    /// How near the object the palm may come before that back-off moves it (m; default 0.005,
    /// the clearance; 0 moves only palms inside; one larger than `palm_clearance` acts as it).
    pub palm_trigger: f32,
}

impl Default for RefineSection {
    fn default() -> Self {
        let r = RefineConfig::default();
        RefineSection {
            steps: r.steps,
            learning_rate: r.learning_rate,
            weights: WeightsConfig::default(),
            normal_derivative: NormalDerivativeChoice::HessianForward,
            reg_norm: RegNormChoice::Euclidean,
            collision: CollisionChoice::Mean,
            opening_margin: r.opening_margin,
            collision_margin: r.collision_margin,
            palm_clearance: r.palm_clearance,
            palm_trigger: r.palm_trigger,
        }
    }
}

/// Where refinement runs and how the host reaches it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinkMode {
    /// The `transgrasp-onboard` runner as a child process over a pseudo-terminal.
    Pty,
    /// A serial port to an arm computer running the onboard runner (`link.port`).
    Serial,
    /// The onboard core called in this process (no link).
    InProcess,
}

/// The host link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkConfig {
    /// How the host reaches the onboard core.
    pub mode: LinkMode,
    /// Serial device of the arm computer (`mode = "serial"` only), e.g. `/dev/ttyUSB0`.
    pub port: Option<String>,
    /// Baud rate of a serial link.
    pub baud: u32,
    /// How long to wait for any answer from the onboard side (ms).
    pub timeout_ms: u64,
    /// Heartbeat period (ms); must be below the onboard watchdog's 250 ms.
    pub heartbeat_ms: u64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            mode: LinkMode::Pty,
            port: None,
            baud: 115_200,
            timeout_ms: 5_000,
            heartbeat_ms: 50,
        }
    }
}

/// How the JACO actuators are reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BusTransport {
    /// The simulated arm (`jaco-sim`) on a pseudo-terminal serial port.
    Pty,
    /// A real serial port to the arm (`bus.device`).
    Serial,
    /// A SocketCAN interface (`bus.device`, e.g. `can0`).
    Can,
    /// The simulated arm in this process (no port).
    InProcess,
}

/// The actuator bus.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BusConfig {
    /// Transport.
    pub transport: BusTransport,
    /// Serial device or CAN interface (`serial` and `can` only).
    pub device: Option<String>,
    /// Baud rate of a serial bus.
    pub baud: u32,
    /// Time-out of one actuator request (ms).
    pub request_timeout_ms: u64,
}

impl Default for BusConfig {
    fn default() -> Self {
        BusConfig {
            transport: BusTransport::Pty,
            device: None,
            baud: 1_000_000,
            request_timeout_ms: 20,
        }
    }
}

/// The physics protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrialProtocol {
    /// The paper's: 0.98 N along -z for 15 s; held if it moved less than 0.1 m.
    Reference,
    /// Gravity on a realistic mass, lift 0.2 m and shake.
    LiftShake,
}

impl TrialProtocol {
    /// The CLI name (`reference`, `lift-shake`).
    pub fn name(&self) -> &'static str {
        match self {
            TrialProtocol::Reference => "reference",
            TrialProtocol::LiftShake => "lift-shake",
        }
    }
}

/// The physics trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrialConfig {
    /// Protocol.
    pub protocol: TrialProtocol,
}

impl Default for TrialConfig {
    fn default() -> Self {
        TrialConfig { protocol: TrialProtocol::LiftShake }
    }
}

/// Why a configuration is unusable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error(
        "cannot read configuration {path}: {source}; check the path given to --config (an \
         example with every key is {EXAMPLE_PATH})"
    )]
    Read {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// Not TOML, or TOML that does not fit the schema (unknown key, wrong type, unknown choice).
    #[error("{origin}: {message}\n(every key and its allowed values are listed in {EXAMPLE_PATH})")]
    Parse {
        /// File or string.
        origin: String,
        /// The TOML error with line, column and key.
        message: String,
    },
    /// A value is out of range or inconsistent with another.
    #[error("{origin}: `{key}` {problem}; {fix}")]
    Invalid {
        /// File or string.
        origin: String,
        /// The key path (`grasps.candidates`).
        key: String,
        /// What is wrong with its value.
        problem: String,
        /// How to fix it.
        fix: String,
    },
}

impl ConfigError {
    /// The key path of an [`ConfigError::Invalid`] error.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// Collects the first problem found.
struct Checker<'a> {
    origin: &'a str,
}

impl Checker<'_> {
    fn fail(&self, key: &str, problem: impl fmt::Display, fix: impl fmt::Display) -> ConfigError {
        ConfigError::Invalid {
            origin: self.origin.to_string(),
            key: key.to_string(),
            problem: problem.to_string(),
            fix: fix.to_string(),
        }
    }

    fn finite_positive(&self, key: &str, v: f32, fix: &str) -> Result<(), ConfigError> {
        if !v.is_finite() || v <= 0.0 {
            return Err(self.fail(key, format!("is {v} but must be a positive number"), fix));
        }
        Ok(())
    }

    fn finite_non_negative(&self, key: &str, v: f32, fix: &str) -> Result<(), ConfigError> {
        if !v.is_finite() || v < 0.0 {
            return Err(self.fail(key, format!("is {v} but must be zero or positive"), fix));
        }
        Ok(())
    }

    fn range(
        &self,
        key: &str,
        r: [f32; 2],
        lo: f32,
        hi: f32,
        unit: &str,
    ) -> Result<(), ConfigError> {
        let ok = r.iter().all(|x| x.is_finite() && (lo..=hi).contains(x)) && r[0] <= r[1];
        if !ok {
            return Err(self.fail(
                key,
                format!("is [{}, {}]", r[0], r[1]),
                format!(
                    "give [low, high] with {lo} <= low <= high <= {hi} {unit} (equal values fix it)"
                ),
            ));
        }
        Ok(())
    }
}

impl PipelineConfig {
    /// Parses and validates TOML `text`; `origin` names it in errors. The gripper is checked too.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: PipelineConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    /// Reads and validates the file at `path`.
    pub fn load_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The file at `path`, or the defaults when `None`.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            Some(p) => Self::load_file(p),
            None => {
                let cfg = Self::default();
                cfg.validate("defaults")?;
                Ok(cfg)
            }
        }
    }

    /// Checks every value; the error names the key and the fix.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let c = Checker { origin };
        // Gripper.
        if self.gripper.trim().is_empty() {
            return Err(c.fail(
                "gripper",
                "is empty",
                "name a preset (franka, jaco2-2f) or the path of a gripper TOML file",
            ));
        }
        self.gripper_spec_checked(&c)?;
        // Camera.
        if let Some(k) = &self.camera.intrinsics {
            for (key, v) in
                [("camera.intrinsics.width", k.width), ("camera.intrinsics.height", k.height)]
            {
                if v == 0 || v > MAX_IMAGE_SIDE {
                    return Err(c.fail(
                        key,
                        format!("is {v} pixels"),
                        format!("give the image size of the depth stream, 1 to {MAX_IMAGE_SIDE}"),
                    ));
                }
            }
            let fix_f = "give the focal length in pixels from the camera's calibration";
            c.finite_positive("camera.intrinsics.fx", k.fx, fix_f)?;
            c.finite_positive("camera.intrinsics.fy", k.fy, fix_f)?;
            for (key, v, side) in
                [("camera.intrinsics.cx", k.cx, k.width), ("camera.intrinsics.cy", k.cy, k.height)]
            {
                if !v.is_finite() || v < 0.0 || v > side as f32 {
                    return Err(c.fail(
                        key,
                        format!("is {v}, outside the image (0 to {side})"),
                        "give the principal point in pixels (about half the image size)",
                    ));
                }
            }
        }
        let fp = self.camera.flying_pixels;
        if !(0.0..=1.0).contains(&fp) {
            return Err(c.fail(
                "camera.flying_pixels",
                format!("is {fp}"),
                "give a probability from 0 to 1, e.g. 0.3 (0: none)",
            ));
        }
        if fp > 0.0 && self.camera.noise != NoiseChoice::Realsense {
            return Err(c.fail(
                "camera.flying_pixels",
                format!("is {fp} with camera.noise = \"none\""),
                "set camera.noise = \"realsense\" (flying pixels are part of its model) or 0",
            ));
        }
        c.range("camera.distance", self.camera.distance, 0.1, 5.0, "m")?;
        c.range("camera.elevation_deg", self.camera.elevation_deg, -89.0, 89.0, "degrees")?;
        // Grasps.
        let g = &self.grasps;
        if g.candidates == 0 || g.candidates > MAX_GRASPS_PER_BATCH {
            return Err(c.fail(
                "grasps.candidates",
                format!("is {}", g.candidates),
                format!("use 1 to {MAX_GRASPS_PER_BATCH} (one onboard batch; the paper uses 100)"),
            ));
        }
        if g.top == 0 || g.top > g.candidates {
            return Err(c.fail(
                "grasps.top",
                format!("is {} with grasps.candidates = {}", g.top, g.candidates),
                "use 1 to grasps.candidates",
            ));
        }
        if !(g.density_kg_m3.is_finite() && (10.0..=25_000.0).contains(&g.density_kg_m3)) {
            return Err(c.fail(
                "grasps.density_kg_m3",
                format!("is {} kg/m^3", g.density_kg_m3),
                "give the object's density, 10 to 25000 kg/m^3 (ceramic 2400, water 1000)",
            ));
        }
        if g.max_moment_nm.is_nan() || g.max_moment_nm < 0.0 {
            return Err(c.fail(
                "grasps.max_moment_nm",
                format!("is {} N m", g.max_moment_nm),
                "give a moment of at least 0 N m (0.3 measured with the KG-2; inf turns it off)",
            ));
        }
        // Refinement.
        let r = &self.refine;
        if r.steps > MAX_REFINE_STEPS {
            return Err(c.fail(
                "refine.steps",
                format!("is {}", r.steps),
                format!("use 0 to {MAX_REFINE_STEPS} (the paper uses 10)"),
            ));
        }
        c.finite_positive("refine.learning_rate", r.learning_rate, "the paper uses 1e-3")?;
        if r.learning_rate > 1.0 {
            return Err(c.fail(
                "refine.learning_rate",
                format!("is {} (a step of metres per iteration)", r.learning_rate),
                "use at most 1; the paper uses 1e-3",
            ));
        }
        let w = &r.weights;
        let fix_w =
            "weights are zero or positive (the paper: anti 100, touch 20, collision 10, reg 200)";
        for (key, v) in [
            ("refine.weights.anti", w.anti),
            ("refine.weights.touch", w.touch),
            ("refine.weights.collision", w.collision),
            ("refine.weights.reg", w.reg),
        ] {
            c.finite_non_negative(key, v, fix_w)?;
        }
        if w.anti + w.touch + w.collision == 0.0 {
            return Err(c.fail(
                "refine.weights",
                "has anti, touch and collision all zero, so nothing would be optimised",
                "give at least one of them a positive weight",
            ));
        }
        c.finite_non_negative(
            "refine.opening_margin",
            r.opening_margin,
            "give the extra finger opening in metres (default 0.01)",
        )?;
        c.finite_non_negative(
            "refine.collision_margin",
            r.collision_margin,
            "give the gripper's clearance in metres (default 0, the paper's loss)",
        )?;
        if r.collision_margin > transgrasp_onboard::refine::MAX_COLLISION_MARGIN {
            return Err(c.fail(
                "refine.collision_margin",
                format!("is {} m", r.collision_margin),
                "give at most 0.05 m (a clearance of millimetres)",
            ));
        }
        c.finite_non_negative(
            "refine.palm_clearance",
            r.palm_clearance,
            "give the palm's clearance in metres (default 0.005; 0 turns the back-off off)",
        )?;
        c.finite_non_negative(
            "refine.palm_trigger",
            r.palm_trigger,
            "give the palm distance that triggers the back-off in metres (default 0.005; 0: inside only)",
        )?;
        self.refine_config(0).validate().map_err(|e| {
            c.fail("refine", format!("is rejected by the onboard core: {e}"), "see the keys above")
        })?;
        // Link.
        let l = &self.link;
        if l.mode == LinkMode::Serial && l.port.as_deref().is_none_or(|p| p.trim().is_empty()) {
            return Err(c.fail(
                "link.port",
                "is missing but link.mode is \"serial\"",
                "set link.port to the arm computer's serial device (e.g. \"/dev/ttyUSB0\"), or use \
                 link.mode = \"pty\" for the local runner",
            ));
        }
        if l.baud == 0 {
            return Err(c.fail(
                "link.baud",
                "is 0",
                "use the serial port's baud rate, e.g. 115200",
            ));
        }
        if l.timeout_ms == 0 || l.timeout_ms > 600_000 {
            return Err(c.fail(
                "link.timeout_ms",
                format!("is {}", l.timeout_ms),
                "use 1 to 600000 ms",
            ));
        }
        if l.heartbeat_ms == 0 || l.heartbeat_ms >= WATCHDOG_MS {
            return Err(c.fail(
                "link.heartbeat_ms",
                format!("is {}", l.heartbeat_ms),
                format!(
                    "use 1 to {} ms: the onboard watchdog stops the arm after {WATCHDOG_MS} ms \
                     without a heartbeat",
                    WATCHDOG_MS - 1
                ),
            ));
        }
        // Bus.
        let b = &self.bus;
        let needs_device = matches!(b.transport, BusTransport::Serial | BusTransport::Can);
        if needs_device && b.device.as_deref().is_none_or(|d| d.trim().is_empty()) {
            return Err(c.fail(
                "bus.device",
                format!("is missing but bus.transport is {:?}", transport_name(b.transport)),
                "set bus.device to the serial device (\"/dev/ttyUSB1\") or CAN interface (\"can0\"), \
                 or use bus.transport = \"pty\" for the simulated arm",
            ));
        }
        if b.baud == 0 {
            return Err(c.fail(
                "bus.baud",
                "is 0",
                "use the actuator bus's baud rate, e.g. 1000000",
            ));
        }
        if b.request_timeout_ms == 0 || b.request_timeout_ms >= WATCHDOG_MS {
            return Err(c.fail(
                "bus.request_timeout_ms",
                format!("is {}", b.request_timeout_ms),
                format!("use 1 to {} ms", WATCHDOG_MS - 1),
            ));
        }
        Ok(())
    }

    fn gripper_spec_checked(&self, c: &Checker<'_>) -> Result<GripperSpec, ConfigError> {
        let spec = resolve_gripper(&self.gripper);
        gripper::load(&spec).map_err(|e| {
            c.fail(
                "gripper",
                format!("= {:?} is unusable: {e}", self.gripper),
                "fix or replace that file",
            )
        })
    }

    /// The gripper, loaded (a preset, or the file resolved as described in the module docs).
    pub fn gripper_spec(&self) -> Result<GripperSpec, ConfigError> {
        self.gripper_spec_checked(&Checker { origin: "configuration" })
    }

    /// The camera intrinsics (custom, else the preset).
    pub fn intrinsics(&self) -> Intrinsics {
        match (&self.camera.intrinsics, self.camera.preset) {
            (Some(k), _) => Intrinsics {
                width: k.width,
                height: k.height,
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
            },
            (None, CameraPreset::D435) => Intrinsics::d435(),
            (None, CameraPreset::Paper) => Intrinsics::paper(),
        }
    }

    /// A name for the camera (`d435`, `paper`, `custom`).
    pub fn camera_name(&self) -> &'static str {
        match (&self.camera.intrinsics, self.camera.preset) {
            (Some(_), _) => "custom",
            (None, CameraPreset::D435) => "d435",
            (None, CameraPreset::Paper) => "paper",
        }
    }

    /// The renderer's options.
    pub fn render_options(&self) -> RenderOptions {
        RenderOptions {
            intrinsics: self.intrinsics(),
            camera_name: self.camera_name().into(),
            noise: match self.camera.noise {
                NoiseChoice::None => NoiseModel::None,
                NoiseChoice::Realsense => NoiseModel::RealSense(RealSenseNoise {
                    flying_pixels: self.camera.flying_pixels,
                    ..RealSenseNoise::default()
                }),
            },
            table: self.camera.table,
            keep_table: false,
            views: ViewSampler {
                distance: self.camera.distance,
                elevation_deg: self.camera.elevation_deg,
                ..ViewSampler::default()
            },
        }
    }

    /// The onboard refinement configuration, gripper points seeded with `seed`.
    pub fn refine_config(&self, seed: u64) -> RefineConfig {
        let r = &self.refine;
        RefineConfig {
            weights: LossWeights {
                anti: r.weights.anti,
                collision: r.weights.collision,
                touch: r.weights.touch,
                reg: r.weights.reg,
            },
            learning_rate: r.learning_rate,
            steps: r.steps,
            normal_derivative: match r.normal_derivative {
                NormalDerivativeChoice::Hessian => NormalDerivative::FiniteDifferenceHessian,
                NormalDerivativeChoice::HessianForward => {
                    NormalDerivative::ForwardDifferenceHessian
                }
                NormalDerivativeChoice::Constant => NormalDerivative::ConstantNormal,
            },
            reg_norm: match r.reg_norm {
                RegNormChoice::Euclidean => RegNorm::Euclidean,
                RegNormChoice::Squared => RegNorm::Squared,
            },
            collision_reduction: match r.collision {
                CollisionChoice::Mean => CollisionReduction::Mean,
                CollisionChoice::Sum => CollisionReduction::Sum,
            },
            opening_margin: r.opening_margin,
            collision_margin: r.collision_margin,
            palm_clearance: r.palm_clearance,
            palm_trigger: r.palm_trigger,
            seed,
            ..RefineConfig::default()
        }
    }

    /// The model folder, resolved.
    pub fn models_dir(&self) -> PathBuf {
        resolve_path(&self.assets.models)
    }

    /// The labels file of `category`, resolved.
    pub fn labels_file(&self, category: &str) -> PathBuf {
        resolve_path(&self.assets.labels.join(format!("{category}.json")))
    }

    /// The onboard model of `category`, resolved.
    pub fn onboard_model(&self, category: &str) -> PathBuf {
        resolve_path(&self.assets.onboard.join(format!("{category}.tgq")))
    }
}

fn transport_name(t: BusTransport) -> &'static str {
    match t {
        BusTransport::Pty => "pty",
        BusTransport::Serial => "serial",
        BusTransport::Can => "can",
        BusTransport::InProcess => "in-process",
    }
}

/// The project's root: the folder holding `assets/` (the workspace root at build time).
pub fn project_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `path` as given if absolute or present from the current directory, else from the project's
/// root if present there, else as given (so that errors show what the user wrote).
pub fn resolve_path(path: &Path) -> PathBuf {
    if path.is_absolute() || path.exists() {
        return path.to_path_buf();
    }
    let rooted = project_root().join(path);
    if rooted.exists() { rooted } else { path.to_path_buf() }
}

/// A gripper spec: preset names stay, paths are resolved like [`resolve_path`].
fn resolve_gripper(spec: &str) -> String {
    if gripper::preset_text(spec).is_some() {
        spec.to_string()
    } else {
        resolve_path(Path::new(spec)).display().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_example_file_is_the_defaults() {
        let cfg = PipelineConfig::from_toml_str(DEFAULT_TOML, EXAMPLE_PATH).unwrap();
        assert_eq!(cfg, PipelineConfig::default());
        assert_eq!(PipelineConfig::from_toml_str("", "empty").unwrap(), cfg);
    }

    #[test]
    fn conversions_follow_the_keys() {
        let cfg = PipelineConfig::from_toml_str(
            "[camera]\npreset = \"paper\"\nnoise = \"none\"\n[refine]\nsteps = 3\n\
             normal_derivative = \"constant\"\n[refine.weights]\nanti = 5.0\n",
            "t",
        )
        .unwrap();
        assert_eq!(cfg.intrinsics(), Intrinsics::paper());
        assert_eq!(cfg.render_options().noise, NoiseModel::None);
        let r = cfg.refine_config(9);
        assert_eq!((r.steps, r.seed, r.weights.anti, r.weights.reg), (3, 9, 5.0, 200.0));
        assert_eq!(r.normal_derivative, NormalDerivative::ConstantNormal);
    }
}
