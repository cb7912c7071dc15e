//! The two trial protocols and their parameters.
//!
//! * [`ReferenceProtocol`]: the paper's IsaacGym test (REFERENCE.md, "Evaluation protocol").
//!   No gravity; the fingers close on the free object; then a constant load of 0.98 N along
//!   `-z` acts on the object for 15 s; success = the object's centre of mass moved less than
//!   0.1 m during the load.
//! * [`LiftShakeProtocol`]: what a real arm sees. The object has its real mass (density x the
//!   mesh's volume; ceramic by default) and gravity acts on it once the fingers have closed
//!   (while they close it is supported, as by the table it stands on); the palm then lifts it
//!   0.2 m (minimum-jerk profile, peak 1.15 m/s^2) and shakes it: three translations along the
//!   world x, y and z axes (amplitude 0.03 m, 2 Hz, two cycles each: peak 2.4 m/s^2) and two
//!   rotations about the world x and y axes through the palm origin (amplitude 0.3 rad, 1 Hz,
//!   two cycles each: peak 5.9 rad/s^2, 0.94 rad/s); then it holds still for 0.5 s. Success =
//!   at the end a finger still touches the object and the object's centre of mass, seen from
//!   the palm, moved less than 0.05 m since the fingers closed.
//!
//! Every shake motion follows `s(t) = A (1 - cos(2 pi f t)) / 2` over whole cycles, so the
//! palm's position and velocity are continuous; the trial's seed picks each motion's sign.

use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::object::CERAMIC_DENSITY;

/// The paper's IsaacGym protocol.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReferenceProtocol {
    /// The load on the object along `-z` (N). Default 0.98 (the weight of 100 g).
    pub load_n: f32,
    /// The object's mass (kg); its inertia is the mesh's, scaled. Default 0.1, the mass whose
    /// weight the load stands for.
    pub object_mass_kg: f32,
    /// How long the load acts (s). Default 15.
    pub load_duration_s: f32,
    /// The displacement at which the grasp fails (m). Default 0.1.
    pub max_displacement_m: f32,
}

impl Default for ReferenceProtocol {
    fn default() -> Self {
        Self { load_n: 0.98, object_mass_kg: 0.1, load_duration_s: 15.0, max_displacement_m: 0.1 }
    }
}

/// How a shake motion moves the palm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ShakeKind {
    /// Translation along a world axis (amplitude in m).
    Translate,
    /// Rotation about a world axis through the palm origin (amplitude in rad).
    Rotate,
}

/// One shake motion: `s(t) = sign * amplitude * (1 - cos(2 pi f t)) / 2` for `cycles` cycles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ShakeMotion {
    /// Translation or rotation.
    pub kind: ShakeKind,
    /// World axis (need not be unit; normalised).
    pub axis: [f32; 3],
    /// Peak displacement (m or rad).
    pub amplitude: f32,
    /// Frequency (Hz).
    pub frequency_hz: f32,
    /// Whole cycles.
    pub cycles: u32,
}

impl ShakeMotion {
    /// Duration of the motion (s).
    pub fn duration_s(&self) -> f32 {
        self.cycles as f32 / self.frequency_hz
    }

    /// Peak acceleration of the motion (m/s^2 or rad/s^2): `A (2 pi f)^2 / 2`.
    pub fn peak_acceleration(&self) -> f32 {
        let w = std::f32::consts::TAU * self.frequency_hz;
        self.amplitude * w * w * 0.5
    }
}

/// Lift and shake with gravity on the real mass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LiftShakeProtocol {
    /// Density of the object's material (kg/m^3). Default 2400 (ceramic).
    pub density_kg_m3: f32,
    /// Gravity along `-z` (m/s^2). Default 9.81.
    pub gravity_mps2: f32,
    /// Time with gravity on before the lift, palm still (s). Default 0.3.
    pub settle_s: f32,
    /// Lift height along world `+z` (m). Default 0.2.
    pub lift_height_m: f32,
    /// Lift duration, minimum-jerk profile (s). Default 1.0.
    pub lift_duration_s: f32,
    /// The shake motions, run one after the other.
    pub shake: Vec<ShakeMotion>,
    /// Time still after the shake (s). Default 0.5.
    pub hold_s: f32,
    /// Largest drift of the object's centre of mass in the palm frame that still counts as
    /// held (m). Default 0.05.
    pub max_drift_m: f32,
}

impl Default for LiftShakeProtocol {
    fn default() -> Self {
        let translate = |axis| ShakeMotion {
            kind: ShakeKind::Translate,
            axis,
            amplitude: 0.03,
            frequency_hz: 2.0,
            cycles: 2,
        };
        let rotate = |axis| ShakeMotion {
            kind: ShakeKind::Rotate,
            axis,
            amplitude: 0.3,
            frequency_hz: 1.0,
            cycles: 2,
        };
        Self {
            density_kg_m3: CERAMIC_DENSITY,
            gravity_mps2: 9.81,
            settle_s: 0.3,
            lift_height_m: 0.2,
            lift_duration_s: 1.0,
            shake: vec![
                translate([1.0, 0.0, 0.0]),
                translate([0.0, 1.0, 0.0]),
                translate([0.0, 0.0, 1.0]),
                rotate([1.0, 0.0, 0.0]),
                rotate([0.0, 1.0, 0.0]),
            ],
            hold_s: 0.5,
            max_drift_m: 0.05,
        }
    }
}

/// A trial protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "protocol", rename_all = "kebab-case")]
pub enum Protocol {
    /// The paper's IsaacGym protocol.
    Reference(ReferenceProtocol),
    /// Lift and shake under gravity.
    LiftShake(LiftShakeProtocol),
}

impl Protocol {
    /// The reference protocol with its default parameters.
    pub fn reference() -> Self {
        Self::Reference(ReferenceProtocol::default())
    }

    /// The lift-shake protocol with its default parameters.
    pub fn lift_shake() -> Self {
        Self::LiftShake(LiftShakeProtocol::default())
    }

    /// The protocol's name on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Reference(_) => "reference",
            Self::LiftShake(_) => "lift-shake",
        }
    }

    /// The protocol named `name` (`reference` or `lift-shake`) with default parameters.
    pub fn from_name(name: &str) -> Result<Self, SimError> {
        match name {
            "reference" => Ok(Self::reference()),
            "lift-shake" => Ok(Self::lift_shake()),
            other => Err(SimError::InvalidSettings(format!(
                "unknown protocol `{other}`: expected `reference` or `lift-shake`"
            ))),
        }
    }

    pub(crate) fn validate(&self) -> Result<(), SimError> {
        let positive = |name: &str, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SimError::InvalidSettings(format!("{name} must be positive, got {v}")))
            }
        };
        let non_negative = |name: &str, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(SimError::InvalidSettings(format!("{name} must be >= 0, got {v}")))
            }
        };
        match self {
            Self::Reference(p) => {
                non_negative("load_n", p.load_n)?;
                positive("object_mass_kg", p.object_mass_kg)?;
                positive("load_duration_s", p.load_duration_s)?;
                positive("max_displacement_m", p.max_displacement_m)
            }
            Self::LiftShake(p) => {
                positive("density_kg_m3", p.density_kg_m3)?;
                non_negative("gravity_mps2", p.gravity_mps2)?;
                non_negative("settle_s", p.settle_s)?;
                non_negative("lift_height_m", p.lift_height_m)?;
                positive("lift_duration_s", p.lift_duration_s)?;
                non_negative("hold_s", p.hold_s)?;
                positive("max_drift_m", p.max_drift_m)?;
                for m in &p.shake {
                    non_negative("shake amplitude", m.amplitude)?;
                    positive("shake frequency_hz", m.frequency_hz)?;
                    let n = m.axis.iter().map(|a| a * a).sum::<f32>();
                    positive("shake axis length", n)?;
                }
                Ok(())
            }
        }
    }
}

impl std::str::FromStr for Protocol {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::from_name(s)
    }
}
