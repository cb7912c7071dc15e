//! The rapier scene of one trial: the free object, a kinematic palm and two fingers on
//! prismatic joints driven by position motors limited to the gripper's force.
//!
//! Bodies: the object is dynamic, at the identity pose (the world frame is the object frame),
//! with the mass properties the protocol gives it and the shape the object collides through
//! (its convex decomposition, or its simplified mesh: `ObjectCollider`) as its collider. The palm is kinematic (position based): the trial moves it by setting its next
//! pose, which is how an arm holds it. Each finger is a dynamic body (the gripper's finger
//! mass, no gravity: the arm carries it) on a prismatic joint to the palm along `+-y` whose
//! coordinate is half the opening between the inner faces, limited to `[0, stroke / 2]`.
//!
//! The fingers act as one mirrored mechanism, as in a real parallel gripper (one motor, a rack
//! or linkage moving both): both joints have force-based position motors with one common
//! target coordinate, which closes at [`PhysicsSettings::close_speed_mps`] but never runs more
//! than [`GRIP_LEAD`] ahead of the fingers' mean coordinate. The motor spring's stiffness is
//! `max_force / GRIP_LEAD`, so once the fingers are blocked each squeezes with `max_force`, and
//! an object off the middle by `e` is pushed back by `2 max_force e / GRIP_LEAD` (the coupling
//! of the mirrored fingers). Measured before this design: a driver velocity motor with a
//! position-tracking follower oscillated (the follower lags the driver by a step) and shook the
//! object out of the hand; two independent force-limited motors let the held object drift
//! along `y`, both saturated.
//! Gripper colliders collide only with the object.
//! Friction: the fingers' and palm's coefficient is the gripper's, combined with the object's
//! by `Min`, so the object's coefficient (1.0 here) never raises it.

use rapier3d::prelude::*;

use transgrasp_protocol::gripper::GripperGeometry;

use super::PhysicsSettings;

const GRIPPER_GROUP: Group = Group::GROUP_1;
const OBJECT_GROUP: Group = Group::GROUP_2;
/// Friction coefficient of the object's surface (the finger's, lower, one applies).
const OBJECT_FRICTION: f32 = 1.0;
/// How far (m) the finger motors' common target runs ahead of the fingers once they are
/// blocked: the motor spring's stiffness is `max_force / GRIP_LEAD`, so a blocked finger
/// squeezes with `max_force`, and an object off-centre by `e` feels `2 max_force e / GRIP_LEAD`
/// back towards the middle (the two fingers act as one mirrored mechanism).
const GRIP_LEAD: f32 = 0.002;
/// The motors' force limit as a multiple of `max_force` (transients only: at rest each finger
/// squeezes with exactly `max_force`, below the limit, so the centring spring stays active).
pub(crate) const MOTOR_FORCE_FACTOR: f32 = 1.5;

pub(crate) struct Scene {
    pub world: PhysicsWorld,
    pub object: RigidBodyHandle,
    pub object_collider: ColliderHandle,
    pub palm: RigidBodyHandle,
    pub fingers: [RigidBodyHandle; 2],
    pub finger_colliders: [ColliderHandle; 2],
    pub half_thickness: f32,
    joints: [ImpulseJointHandle; 2],
    /// The motors' common target coordinate (half opening, m).
    target: f32,
    stiffness: f32,
    damping: f32,
    lead: f32,
    close_speed: f32,
    dt: f32,
}

pub(crate) fn side_sign(side: usize) -> f32 {
    if side == 0 { -1.0 } else { 1.0 }
}

impl Scene {
    pub fn new(
        object_shape: SharedShape,
        object_mass: MassProperties,
        gripper: &GripperGeometry,
        palm_pose: Pose,
        opening: f32,
        physics: &PhysicsSettings,
    ) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        let params = &mut world.integration_parameters;
        params.dt = physics.dt;
        params.length_unit = physics.length_unit;
        params.num_solver_iterations = physics.solver_iterations;
        params.contact_softness.natural_frequency = physics.contact_natural_frequency_hz;
        params.max_ccd_substeps = physics.ccd_substeps;
        params.num_internal_stabilization_iterations = physics.stabilization_iterations;

        let gripper_groups =
            InteractionGroups::new(GRIPPER_GROUP, OBJECT_GROUP, InteractionTestMode::And);
        let object_groups =
            InteractionGroups::new(OBJECT_GROUP, GRIPPER_GROUP, InteractionTestMode::And);

        let object = world.insert_body(
            RigidBodyBuilder::dynamic().additional_mass_properties(object_mass).can_sleep(false),
        );
        let object_collider = world.insert_collider(
            ColliderBuilder::new(object_shape)
                .density(0.0)
                .friction(OBJECT_FRICTION)
                .collision_groups(object_groups),
            Some(object),
        );

        let palm = world.insert_body(RigidBodyBuilder::kinematic_position_based().pose(palm_pose));
        let [pcx, pcy, pcz] = gripper.palm.center;
        let [phx, phy, phz] = gripper.palm.half_extents;
        world.insert_collider(
            ColliderBuilder::cuboid(phx, phy, phz)
                .translation(Vector::new(pcx, pcy, pcz))
                .friction(gripper.friction)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .collision_groups(gripper_groups),
            Some(palm),
        );

        let [fhx, fhy, fhz] = gripper.finger_half_extents;
        let stiffness = gripper.max_force / GRIP_LEAD;
        // The moving mass of a finger: its own and its drive's reflected inertia.
        let finger_mass = gripper.finger_mass + physics.drive_mass_kg;
        // Critically damped for that mass.
        let damping = 2.0 * (stiffness * finger_mass).sqrt();
        let finger_z = 0.5 * (gripper.finger_base_z + gripper.finger_tip_z);
        let mut fingers = [palm; 2];
        let mut joints = Vec::with_capacity(2);
        let mut finger_colliders = [object_collider; 2];
        for side in 0..2 {
            let sign = side_sign(side);
            let [cx, cy, cz] = gripper.finger_center(side, opening);
            let pose = palm_pose * Pose::from_translation(Vector::new(cx, cy, cz));
            let finger = world.insert_body(
                RigidBodyBuilder::dynamic().pose(pose).gravity_scale(0.0).can_sleep(false),
            );
            finger_colliders[side] = world.insert_collider(
                ColliderBuilder::cuboid(fhx, fhy, fhz)
                    .mass(finger_mass)
                    .friction(gripper.friction)
                    .friction_combine_rule(CoefficientCombineRule::Min)
                    .collision_groups(gripper_groups),
                Some(finger),
            );
            let joint = PrismaticJointBuilder::new(Vector::new(0.0, sign, 0.0))
                .local_anchor1(Vector::new(0.0, sign * fhy, finger_z))
                .local_anchor2(Vector::ZERO)
                .limits([0.0, 0.5 * gripper.stroke])
                .contacts_enabled(false);
            let joint = joint
                .motor_model(MotorModel::ForceBased)
                .set_motor(0.5 * opening, -physics.close_speed_mps, stiffness, damping)
                .motor_max_force(MOTOR_FORCE_FACTOR * gripper.max_force);
            joints.push(world.impulse_joints.insert(palm, finger, joint, true));
            fingers[side] = finger;
        }
        Self {
            world,
            object,
            object_collider,
            palm,
            fingers,
            finger_colliders,
            half_thickness: fhy,
            joints: [joints[0], joints[1]],
            target: 0.5 * opening,
            stiffness,
            damping,
            lead: GRIP_LEAD,
            close_speed: physics.close_speed_mps,
            dt: physics.dt,
        }
    }

    /// The joint coordinate of finger `side`: half the opening if the fingers are mirrored.
    pub fn finger_coordinate(&self, side: usize) -> f32 {
        let palm = self.palm_pose();
        self.world
            .bodies
            .get(self.fingers[side])
            .map(|b| {
                side_sign(side) * palm.inverse_transform_point(b.translation()).y
                    - self.half_thickness
            })
            .unwrap_or(0.0)
    }

    /// One step: the common target closes at the closing speed but never runs more than the
    /// grip lead ahead of the fingers' mean coordinate.
    pub fn step(&mut self) {
        let mean = 0.5 * (self.finger_coordinate(0) + self.finger_coordinate(1));
        let free = self.target - self.close_speed * self.dt;
        let floor = mean - self.lead;
        let (target, velocity) =
            if free >= floor { (free, -self.close_speed) } else { (floor, 0.0) };
        self.target = target;
        for handle in self.joints {
            if let Some(joint) = self.world.impulse_joints.get_mut(handle, true) {
                joint.data.set_motor(
                    JointAxis::LinX,
                    target,
                    velocity,
                    self.stiffness,
                    self.damping,
                );
            }
        }
        self.world.step();
    }

    pub fn set_palm_pose(&mut self, pose: Pose) {
        if let Some(palm) = self.world.bodies.get_mut(self.palm) {
            palm.set_next_kinematic_position(pose);
        }
    }

    pub fn palm_pose(&self) -> Pose {
        self.world.bodies.get(self.palm).map(|b| *b.position()).unwrap_or(Pose::IDENTITY)
    }

    /// Opening between the fingers' inner faces, measured in the palm frame.
    pub fn opening(&self) -> f32 {
        let palm = self.palm_pose();
        let y = |side: usize| {
            self.world
                .bodies
                .get(self.fingers[side])
                .map(|b| palm.inverse_transform_point(b.translation()).y)
                .unwrap_or(0.0)
        };
        y(1) - y(0) - 2.0 * self.half_thickness
    }

    pub fn object_com(&self) -> Vector {
        self.world.bodies.get(self.object).map(|b| b.center_of_mass()).unwrap_or(Vector::ZERO)
    }

    pub fn object_is_finite(&self) -> bool {
        self.world.bodies.get(self.object).is_some_and(|b| {
            b.center_of_mass().is_finite() && b.linvel().is_finite() && b.angvel().is_finite()
        })
    }

    pub fn object_velocity(&self) -> Vector {
        self.world.bodies.get(self.object).map(|b| b.linvel()).unwrap_or(Vector::ZERO)
    }

    pub fn set_object_gravity_scale(&mut self, scale: f32) {
        if let Some(object) = self.world.bodies.get_mut(self.object) {
            object.set_gravity_scale(scale, true);
        }
    }

    pub fn add_object_force(&mut self, force: Vector) {
        if let Some(object) = self.world.bodies.get_mut(self.object) {
            object.add_force(force, true);
        }
    }

    /// Whether each finger touches the object, and the normal force it exerts (N).
    pub fn finger_contacts(&self) -> ([bool; 2], [f32; 2]) {
        let mut touching = [false; 2];
        let mut force = [0.0; 2];
        for side in 0..2 {
            if let Some(pair) = self
                .world
                .narrow_phase
                .contact_pair(self.finger_colliders[side], self.object_collider)
            {
                touching[side] = pair.has_any_active_contact();
                force[side] = pair.total_impulse_magnitude() / self.dt;
            }
        }
        (touching, force)
    }

    /// Deepest current finger-object penetration (m, >= 0).
    pub fn max_penetration(&self) -> f32 {
        let mut deepest = 0.0f32;
        for side in 0..2 {
            if let Some(pair) = self
                .world
                .narrow_phase
                .contact_pair(self.finger_colliders[side], self.object_collider)
                && let Some((_, contact)) = pair.find_deepest_contact()
            {
                deepest = deepest.max(-contact.dist);
            }
        }
        deepest
    }
}
