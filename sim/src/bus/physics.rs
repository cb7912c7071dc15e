//! Finger contact backed by the physics trial of the gripper at its grasp pose.
//!
//! [`PhysicsContact`] runs [`crate::trial::run_trial`] once, when it is built: the rapier scene of
//! the gripper (the parallel-jaw approximation of the KG-2, `GripperGeometry::JACO2_2F`) at the
//! grasp pose on the object's convex decomposition, closing with the gripper's force limit until
//! the fingers stop, then the trial's protocol (the reference load test or lift-shake). The
//! opening at which the physics fingers stopped on the object
//! ([`crate::trial::ContactInfo::closed_opening_m`]) becomes, through the KG-2 opening table,
//! the finger position (bus units) at which the simulated actuators stop: every finger closing
//! past it stops there, and the actuator model turns the blocked drive into a rising current.
//! The trial's verdict (held, slipped, dropped) is kept for reports ([`PhysicsContact::outcome`]).
//!
//! Trials that close on nothing ([`TrialReason::NoContact`]) leave the fingers free; grasps the
//! trial refuses to simulate (the open gripper already overlaps the object, or the grasp is
//! wider than the stroke) are errors, since no finger motion would be physical.
//!
//! The coupling is one-way and precomputed: the bus simulation does not step rapier per
//! millisecond (the trial's scene is private to `crate::trial`, and one closing in rapier at
//! 240 Hz is what decides where the fingers stop). The trial's pad-to-pad opening is the
//! parallel-jaw approximation's; the rotating KG-2 fingers reach the same gap at the angle of
//! the opening table.

use transgrasp_protocol::gripper::GripperGeometry;

use super::contact::{FingerContact, width_to_finger_units};
use crate::SimError;
use crate::trial::{
    GraspPose, PreparedObject, Protocol, TrialOutcome, TrialReason, TrialSettings, run_trial,
};

/// How far below zero a closed opening may come out of the solver and still count as
/// closed (m).
const CLOSED_TOLERANCE_M: f32 = 1e-4;

/// Fingers that stop where the physics trial's fingers stopped on the object.
#[derive(Debug, Clone)]
pub struct PhysicsContact {
    outcome: TrialOutcome,
    contact_units: Option<f32>,
    name: String,
}

impl PhysicsContact {
    /// Runs the trial of `grasp` on `object` with `gripper` and builds the contact from it.
    pub fn from_trial(
        object: &PreparedObject,
        gripper: &GripperGeometry,
        grasp: &GraspPose,
        protocol: &Protocol,
        settings: &TrialSettings,
        seed: u64,
    ) -> Result<Self, SimError> {
        let outcome = run_trial(object, gripper, grasp, protocol, settings, seed)?;
        Self::from_outcome(outcome)
    }

    /// The contact of a trial already run.
    pub fn from_outcome(outcome: TrialOutcome) -> Result<Self, SimError> {
        let contact_units = match outcome.reason {
            TrialReason::NoContact => None,
            TrialReason::InitialCollision => {
                return Err(SimError::InvalidGrasp(
                    "the open gripper already overlaps the object at this grasp pose: move the \
                     grasp out of the object (or along its approach axis) before simulating it"
                        .to_string(),
                ));
            }
            TrialReason::TooWide => {
                return Err(SimError::InvalidGrasp(
                    "the grasp is wider than the gripper's stroke: pick a grasp of at most the \
                     stroke"
                        .to_string(),
                ));
            }
            TrialReason::Unstable => {
                return Err(SimError::InvalidSettings(
                    "the physics trial went unstable (non-finite state): lower the time step or \
                     check the object mesh"
                        .to_string(),
                ));
            }
            _ => {
                let gap = outcome.contact.closed_opening_m;
                // Fingers closed on each other stop at the joint limit, give or take the
                // solver's tolerance (measured: -1.2e-7 m): that is a closed gripper.
                if !gap.is_finite() || gap < -CLOSED_TOLERANCE_M {
                    return Err(SimError::InvalidSettings(format!(
                        "the physics trial reports a closed opening of {gap} m"
                    )));
                }
                let gap = gap.max(0.0);
                Some(width_to_finger_units(gap))
            }
        };
        let name = match contact_units {
            Some(u) => format!(
                "physics (stops at {:.1} mm = {u:.0} units; trial: {})",
                outcome.contact.closed_opening_m * 1e3,
                outcome.reason
            ),
            None => "physics (no contact: the fingers close on nothing)".to_string(),
        };
        Ok(Self { outcome, contact_units, name })
    }

    /// The trial behind it.
    pub fn outcome(&self) -> &TrialOutcome {
        &self.outcome
    }

    /// The finger position at contact (bus units), `None` when the fingers miss the object.
    pub fn contact_units(&self) -> Option<f32> {
        self.contact_units
    }

    /// `true` when the trial held the object through its protocol.
    pub fn held(&self) -> bool {
        self.outcome.success
    }
}

impl FingerContact for PhysicsContact {
    fn step(&mut self, _: f64, from: &[f32], drive: &[f32], _: &[f32], reached: &mut [f32]) {
        for ((r, &f), &d) in reached.iter_mut().zip(from).zip(drive) {
            *r = match self.contact_units {
                // As for a rigid object: a finger crossing the contact point stops on it.
                Some(c) if f <= c && d > c => c,
                _ => d,
            };
        }
    }

    fn name(&self) -> &str {
        &self.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DecompositionCache, ObjectMesh, VhacdSettings};

    /// A horizontal grasp on an object centred at the origin: approach along -x, closing
    /// along y, the object's centre `depth` metres from the gripper origin.
    fn side_grasp(width: f32, depth: f32) -> GraspPose {
        GraspPose::from_axes(
            [0.0, 0.0, 1.0],
            [0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0],
            [depth, 0.0, 0.0],
            width,
        )
    }

    #[test]
    fn fingers_stop_where_the_physics_fingers_stop() {
        let object = PreparedObject::new(
            ObjectMesh::cuboid([0.025, 0.025, 0.05]),
            &VhacdSettings::default(),
            &DecompositionCache::in_memory(),
        )
        .unwrap();
        let gripper = GripperGeometry::JACO2_2F;
        let depth = 0.5 * (gripper.finger_base_z + gripper.finger_tip_z);
        let contact = PhysicsContact::from_trial(
            &object,
            &gripper,
            &side_grasp(0.05, depth),
            &Protocol::reference(),
            &TrialSettings::exact(),
            3,
        )
        .unwrap();
        let gap = contact.outcome().contact.closed_opening_m;
        assert!((gap - 0.05).abs() < 3e-3, "{:?}", contact.outcome());
        let c = contact.contact_units().unwrap();
        assert!((c - width_to_finger_units(gap)).abs() < 1e-3);
        let mut contact = contact;
        let mut reached = [0.0; 2];
        contact.step(1e-3, &[c - 5.0, 0.0], &[c + 5.0, 100.0], &[0.0; 2], &mut reached);
        assert_eq!(reached, [c, 100.0]);
    }

    #[test]
    fn overlapping_grasps_are_refused() {
        let object = PreparedObject::new(
            ObjectMesh::cuboid([0.025, 0.025, 0.05]),
            &VhacdSettings::default(),
            &DecompositionCache::in_memory(),
        )
        .unwrap();
        // The palm inside the box.
        let err = PhysicsContact::from_trial(
            &object,
            &GripperGeometry::JACO2_2F,
            &side_grasp(0.05, 0.01),
            &Protocol::reference(),
            &TrialSettings::exact(),
            3,
        )
        .unwrap_err();
        assert!(err.to_string().contains("overlaps"), "{err}");
    }
}
