//! The rapier scene of one trial: the free object, a kinematic palm and two fingers on
//! prismatic joints driven by velocity motors limited to the gripper's force.
//!
//! Bodies: the object is dynamic, at the identity pose (the world frame is the object frame),
//! with the mass properties the protocol gives it and the convex decomposition as its
//! collider. The palm is kinematic (position based): the trial moves it by setting its next
//! pose, which is how an arm holds it. Each finger is a dynamic body (the gripper's finger
//! mass, no gravity: the arm carries it) on a prismatic joint to the palm along `+-y` whose
//! coordinate is half the opening between the inner faces, limited to `[0, stroke / 2]`.
//!
//! The fingers are mirrored, as in a real parallel gripper (one motor, a rack or linkage
//! moving both): the `+y` finger is the driver, its velocity motor closes it at a constant
//! speed with at most `max_force`, so once blocked by the object it squeezes with exactly
//! `max_force`; the `-y` finger follows it, a stiff position motor (updated before every step
//! with the driver's coordinate and speed) holding it at the mirror position with up to
//! [`FOLLOWER_FORCE_FACTOR`] x `max_force`. (Two independent force-limited motors leave the
//! held object free to drift along `y`, both motors saturated: measured 4.4 mm/s.) A finger
//! that touches first therefore pushes the object towards the centre, as a real one does.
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
/// Velocity-motor gain (1/s, acceleration based: the motor's force is
/// `finger mass x gain x speed error`, clamped to `max_force`). Large, so that a stalled finger
/// (speed error = the closing speed) always saturates at `max_force`: with 15 g fingers closing
/// at 0.25 m/s, 1e6 asks 3750 N. (At 1e4 the same finger squeezed with only 37.5 N of 70.)
const MOTOR_DAMPING: f32 = 1.0e6;
/// The follower's position gain (1/s^2) and damping (1/s): nearly a hard constraint at 240 Hz
/// (it corrects ~95% of its error per step), critically damped.
const FOLLOWER_STIFFNESS: f32 = 1.0e8;
const FOLLOWER_DAMPING: f32 = 2.0e4;
/// The follower's force limit as a multiple of `max_force`: above 1, so that holding the
/// object it stays unsaturated and pins the mirror position.
pub(crate) const FOLLOWER_FORCE_FACTOR: f32 = 2.0;

pub(crate) struct Scene {
    pub world: PhysicsWorld,
    pub object: RigidBodyHandle,
    pub object_collider: ColliderHandle,
    pub palm: RigidBodyHandle,
    pub fingers: [RigidBodyHandle; 2],
    pub finger_colliders: [ColliderHandle; 2],
    pub half_thickness: f32,
    follower: ImpulseJointHandle,
    driver_previous: f32,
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
                    .mass(gripper.finger_mass)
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
            let joint = if side == 1 {
                joint
                    .motor_velocity(-physics.close_speed_mps, MOTOR_DAMPING)
                    .motor_max_force(gripper.max_force)
            } else {
                joint
                    .set_motor(0.5 * opening, 0.0, FOLLOWER_STIFFNESS, FOLLOWER_DAMPING)
                    .motor_max_force(FOLLOWER_FORCE_FACTOR * gripper.max_force)
            };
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
            follower: joints[0],
            driver_previous: 0.5 * opening,
            dt: physics.dt,
        }
    }

    /// The joint coordinate of finger `side`: half the opening if the fingers are mirrored.
    pub fn finger_coordinate(&self, side: usize) -> f32 {
        let palm = self.palm_pose();
        self.world
            .bodies
            .get(self.fingers[side])
            .map(|b| side_sign(side) * palm.inverse_transform_point(b.translation()).y - self.half_thickness)
            .unwrap_or(0.0)
    }

    pub fn step(&mut self) {
        let driver = self.finger_coordinate(1);
        let speed = (driver - self.driver_previous) / self.dt;
        self.driver_previous = driver;
        if let Some(joint) = self.world.impulse_joints.get_mut(self.follower, true) {
            joint.data.set_motor(JointAxis::LinX, driver, speed, FOLLOWER_STIFFNESS, FOLLOWER_DAMPING);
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

    pub fn object_speed(&self) -> f32 {
        self.world.bodies.get(self.object).map(|b| b.linvel().length()).unwrap_or(0.0)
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
            {
                if let Some((_, contact)) = pair.find_deepest_contact() {
                    deepest = deepest.max(-contact.dist);
                }
            }
        }
        deepest
    }
}
