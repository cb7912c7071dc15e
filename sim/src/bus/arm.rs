//! The simulated actuators of a JACO2 arm: six joints and two or three fingers answering the
//! actuator messages of PROTOCOLS.md, with a finite speed, joint limits (KINOVA.md), a motor
//! current that rises when a finger is blocked, latched error codes and fault clearing.
//!
//! Behaviour (ours, where Kinova publishes nothing):
//!
//! | request | answer |
//! | --- | --- |
//! | set address `a` to the actuator at `a` | ACK; any other address: NACK |
//! | anything before the address is set | NACK |
//! | start / stop servo | ACK; stopping holds the actuator where it is, unpowered |
//! | get actual position | current, position, speed, torque (also while faulted) |
//! | position command | target taken (fingers clamped to 0..6800), reply with the state; servo off: NACK; a joint target outside its limits latches error 4 (position limit) |
//! | position command asking for all values | as a position command, answered by 0x0015-0x0017 |
//! | clear fault (code or 0) | ACK; a persistent injected error latches again at the next command |
//! | any other command to a faulted actuator | error report with the latched code |
//! | unknown commands | NACK |
//!
//! Injected errors are also reported unsolicited at once (on CAN: the error channel).

use std::collections::BTreeMap;

use transgrasp_protocol::jaco::{
    ActuatorRepr, ActuatorState, Address, Command, ErrorCode, Payload,
};

use super::contact::{FINGER_CLOSED_UNITS, FingerContact};

/// Parameters of the simulated arm. Finger speed and currents are not published by Kinova:
/// [`ArmConfig::KG2`] documents the values chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmConfig {
    /// Fingers (2 for KG-2, 3 for KG-3).
    pub fingers: u8,
    /// `true` to put the six joints on the bus.
    pub joints: bool,
    /// Finger speed (units/s): 5,000 closes fully in 1.36 s.
    pub finger_speed: f32,
    /// Current at rest with servo on (A).
    pub idle_current: f32,
    /// Current while moving freely (A).
    pub moving_current: f32,
    /// The motor's saturation current (A).
    pub max_current: f32,
    /// Current per unit of target beyond a blocked finger's position (A/unit).
    pub current_per_unit: f32,
    /// How fast the current follows its set point (A/s): the position loop's integrator.
    pub current_slew: f32,
    /// Torque per ampere reported in the torque word (N m / A).
    pub torque_per_amp: f32,
    /// Physics step (µs).
    pub step_us: u64,
}

impl ArmConfig {
    /// Two fingers and the six joints.
    pub const KG2: ArmConfig = ArmConfig {
        fingers: 2,
        joints: true,
        finger_speed: 5_000.0,
        idle_current: 0.05,
        moving_current: 0.2,
        max_current: 1.5,
        current_per_unit: 0.002,
        current_slew: 10.0,
        torque_per_amp: 0.5,
        step_us: 1_000,
    };
}

impl Default for ArmConfig {
    fn default() -> Self {
        ArmConfig::KG2
    }
}

/// Joint limits and speeds of KINOVA.md: (min deg, max deg) or `None` for continuous, max speed
/// in deg/s.
pub const JOINT_LIMITS: [(Option<(f32, f32)>, f32); 6] = [
    (None, 35.98),
    (Some((47.0, 313.0)), 35.98),
    (Some((19.0, 341.0)), 35.98),
    (None, 48.01),
    (None, 48.01),
    (None, 48.01),
];

/// Where the joints start (deg): inside every range.
pub const JOINT_START_DEG: f32 = 180.0;

/// An injected actuator error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InjectedError {
    /// The code reported.
    pub code: ErrorCode,
    /// `true`: it latches again after every clear (a broken sensor); `false`: one clear fixes it.
    pub persistent: bool,
}

/// What kind of actuator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ActuatorKind {
    /// Joint `index` (0 base .. 5 wrist); degrees.
    Joint {
        /// The index.
        index: u8,
    },
    /// Finger `index`; bus units.
    Finger {
        /// The index.
        index: u8,
    },
}

/// One simulated actuator's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Actuator {
    /// Its address.
    pub address: Address,
    /// What it is.
    pub kind: ActuatorKind,
    /// Set address received.
    pub addressed: bool,
    /// Servo loop running.
    pub servo: bool,
    /// Position target.
    pub target: f32,
    /// Position.
    pub position: f32,
    /// Speed (units or deg per second).
    pub speed: f32,
    /// Motor current (A).
    pub current: f32,
    /// The latched error.
    pub fault: Option<ErrorCode>,
    /// The injected error, if any.
    pub injected: Option<InjectedError>,
    /// A stuck finger: its position freezes and its motor draws no load current.
    pub stuck: bool,
    /// `true` while something stops it short of where its motor drives.
    pub blocked: bool,
    /// Commands received.
    pub commands: u64,
}

impl Actuator {
    fn new(address: Address, kind: ActuatorKind) -> Self {
        let position = match kind {
            ActuatorKind::Joint { .. } => JOINT_START_DEG,
            ActuatorKind::Finger { .. } => 0.0,
        };
        Actuator {
            address,
            kind,
            addressed: false,
            servo: false,
            target: position,
            position,
            speed: 0.0,
            current: 0.0,
            fault: None,
            injected: None,
            stuck: false,
            blocked: false,
            commands: 0,
        }
    }

    fn state(&self, config: &ArmConfig) -> ActuatorState {
        ActuatorState {
            current: self.current,
            position: self.position,
            speed: self.speed,
            torque: self.current * config.torque_per_amp,
        }
    }
}

/// The simulated arm: its actuators, the contact model of its fingers, and simulated time.
pub struct SimArm {
    config: ArmConfig,
    actuators: BTreeMap<u8, Actuator>,
    contact: Box<dyn FingerContact>,
    time_us: u64,
    unsolicited: Vec<ActuatorRepr>,
}

impl std::fmt::Debug for SimArm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimArm")
            .field("config", &self.config)
            .field("actuators", &self.actuators)
            .field("contact", &self.contact.name())
            .field("time_us", &self.time_us)
            .finish()
    }
}

fn reply(from: Address, payload: Payload) -> ActuatorRepr {
    ActuatorRepr { source: from, destination: Address::CONTROLLER, payload }
}

impl SimArm {
    /// An arm with `config`'s actuators, powered up at time 0 (not addressed, servos off).
    pub fn new(config: ArmConfig, contact: Box<dyn FingerContact>) -> Self {
        let mut actuators = BTreeMap::new();
        if config.joints {
            for index in 0..Address::JOINTS {
                if let Some(a) = Address::joint(index) {
                    actuators.insert(a.raw(), Actuator::new(a, ActuatorKind::Joint { index }));
                }
            }
        }
        for index in 0..config.fingers.min(Address::FINGERS) {
            if let Some(a) = Address::finger(index) {
                actuators.insert(a.raw(), Actuator::new(a, ActuatorKind::Finger { index }));
            }
        }
        SimArm { config, actuators, contact, time_us: 0, unsolicited: Vec::new() }
    }

    /// The configuration.
    pub fn config(&self) -> &ArmConfig {
        &self.config
    }

    /// Simulated time (µs).
    pub fn time_us(&self) -> u64 {
        self.time_us
    }

    /// The actuator at `address`.
    pub fn actuator(&self, address: Address) -> Option<&Actuator> {
        self.actuators.get(&address.raw())
    }

    /// Every actuator, in address order.
    pub fn actuators(&self) -> impl Iterator<Item = &Actuator> {
        self.actuators.values()
    }

    /// Replaces the fingers' contact model.
    pub fn set_contact(&mut self, contact: Box<dyn FingerContact>) {
        self.contact = contact;
    }

    /// Latches `error` on the actuator at `address` and reports it at once; `false` when there
    /// is no actuator there.
    pub fn inject_error(&mut self, address: Address, error: InjectedError) -> bool {
        let Some(a) = self.actuators.get_mut(&address.raw()) else { return false };
        a.injected = Some(error);
        a.fault = Some(error.code);
        a.target = a.position;
        self.unsolicited.push(reply(address, Payload::ReportError { code: error.code }));
        true
    }

    /// Sticks (or frees) the finger at `address`; `false` when there is no actuator there.
    pub fn set_stuck(&mut self, address: Address, stuck: bool) -> bool {
        let Some(a) = self.actuators.get_mut(&address.raw()) else { return false };
        a.stuck = stuck;
        true
    }

    /// Messages the arm sends on its own (error reports); drains them.
    pub fn take_unsolicited(&mut self) -> Vec<ActuatorRepr> {
        std::mem::take(&mut self.unsolicited)
    }

    /// Answers one message; appends the replies to `out` (none when no actuator is at the
    /// destination, or the message is not from the controller).
    pub fn handle(&mut self, message: &ActuatorRepr, out: &mut Vec<ActuatorRepr>) {
        if !message.source.is_controller() {
            return;
        }
        let config = self.config;
        let to = message.destination;
        let Some(a) = self.actuators.get_mut(&to.raw()) else { return };
        a.commands += 1;
        let command = message.command();
        let nack = reply(to, Payload::Nack { command });
        let ack = reply(to, Payload::Ack { command });
        if let Payload::SetAddress { address } = message.payload {
            a.addressed = address == to;
            out.push(if a.addressed { ack } else { nack });
            return;
        }
        if !a.addressed {
            out.push(nack);
            return;
        }
        // A persistent injected error comes back at the next command after a clear.
        let moving = matches!(
            message.payload,
            Payload::PositionCommand { .. }
                | Payload::PositionCommandAll { .. }
                | Payload::StartServo
        );
        if moving
            && a.fault.is_none()
            && let Some(e) = a.injected.filter(|e| e.persistent)
        {
            a.fault = Some(e.code);
        }
        match message.payload {
            Payload::GetActualPosition => {
                out.push(reply(to, Payload::ActualPosition(a.state(&config))));
            }
            Payload::ClearFault { code } => {
                if code == ErrorCode::None || Some(code) == a.fault {
                    a.fault = None;
                    if a.injected.is_some_and(|e| !e.persistent) {
                        a.injected = None;
                    }
                }
                out.push(ack);
            }
            Payload::StopServo => {
                a.servo = false;
                a.target = a.position;
                out.push(ack);
            }
            _ if a.fault.is_some() => {
                let code = a.fault.unwrap_or(ErrorCode::None);
                out.push(reply(to, Payload::ReportError { code }));
            }
            Payload::StartServo => {
                a.servo = true;
                a.target = a.position;
                out.push(ack);
            }
            Payload::PositionCommand { target } | Payload::PositionCommandAll { target } => {
                if !a.servo {
                    out.push(nack);
                    return;
                }
                let accepted = match a.kind {
                    ActuatorKind::Finger { .. } => Some(target.clamp(0.0, FINGER_CLOSED_UNITS)),
                    ActuatorKind::Joint { index } => {
                        match JOINT_LIMITS.get(usize::from(index)).and_then(|l| l.0) {
                            Some((lo, hi)) if !(lo..=hi).contains(&target) => None,
                            _ => Some(target),
                        }
                    }
                };
                let Some(target) = accepted else {
                    a.fault = Some(ErrorCode::PositionLimit);
                    out.push(reply(to, Payload::ReportError { code: ErrorCode::PositionLimit }));
                    return;
                };
                a.target = target;
                let s = a.state(&config);
                if command == Command::PositionCommandAll {
                    let words = [s.current, s.position, s.speed, s.torque];
                    for (i, c) in [Command::AllValues1, Command::AllValues2, Command::AllValues3]
                        .into_iter()
                        .enumerate()
                    {
                        let mut data = [0u8; 16];
                        data[..4].copy_from_slice(&words[i].to_le_bytes());
                        data[4..8].copy_from_slice(&a.target.to_le_bytes());
                        out.push(reply(to, Payload::Other { command: c, data }));
                    }
                } else {
                    out.push(reply(to, Payload::PositionReply(s)));
                }
            }
            _ => out.push(nack),
        }
    }

    /// Advances the physics to `now_us` in fixed steps.
    pub fn step_to(&mut self, now_us: u64) {
        let step = self.config.step_us.max(1);
        while self.time_us + step <= now_us {
            self.step(step);
            self.time_us += step;
        }
    }

    fn step(&mut self, step_us: u64) {
        let config = self.config;
        let dt = step_us as f32 * 1e-6;
        let mut from = Vec::with_capacity(3);
        let mut drive = Vec::with_capacity(3);
        let mut effort = Vec::with_capacity(3);
        for a in self.actuators.values_mut() {
            let powered = a.servo && a.fault.is_none();
            if !powered {
                a.target = a.position;
            }
            match a.kind {
                ActuatorKind::Joint { index } => {
                    let max_speed = JOINT_LIMITS.get(usize::from(index)).map_or(0.0, |l| l.1);
                    let next = approach(a.position, a.target, max_speed * dt);
                    a.speed = (next - a.position) / dt;
                    a.position = next;
                    let set = if !powered {
                        0.0
                    } else if a.speed != 0.0 {
                        1.0
                    } else {
                        0.3
                    };
                    a.current = approach(a.current, set, config.current_slew * dt);
                }
                ActuatorKind::Finger { .. } => {
                    from.push(a.position);
                    let d = if a.stuck {
                        a.position
                    } else {
                        approach(a.position, a.target, config.finger_speed * dt)
                    };
                    drive.push(d);
                    effort.push(a.current);
                }
            }
        }
        let mut reached = drive.clone();
        self.contact.step(f64::from(dt), &from, &drive, &effort, &mut reached);
        let fingers =
            self.actuators.values_mut().filter(|a| matches!(a.kind, ActuatorKind::Finger { .. }));
        for (((a, &f), &d), &r) in fingers.zip(&from).zip(&drive).zip(&reached) {
            let powered = a.servo && a.fault.is_none();
            let r = if a.stuck || !r.is_finite() { f } else { r.clamp(0.0, FINGER_CLOSED_UNITS) };
            a.blocked = powered && !a.stuck && (d - r).abs() > 1e-3;
            a.speed = (r - f) / dt;
            a.position = r;
            let set = if !powered {
                0.0
            } else if a.blocked {
                (config.moving_current + config.current_per_unit * (a.target - a.position).abs())
                    .min(config.max_current)
            } else if a.speed != 0.0 {
                config.moving_current
            } else {
                config.idle_current
            };
            // Loads build up at the slew rate; they drop five times faster.
            let slew =
                if set > a.current { config.current_slew } else { 5.0 * config.current_slew };
            a.current = approach(a.current, set, slew * dt);
        }
    }
}

/// `from` moved towards `to` by at most `step`.
fn approach(from: f32, to: f32, step: f32) -> f32 {
    if (to - from).abs() <= step { to } else { from + step.copysign(to - from) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::contact::{FreeFingers, ObjectBetweenFingers};

    const FINGER: Address = match Address::finger(0) {
        Some(a) => a,
        None => Address::CONTROLLER,
    };

    fn send(arm: &mut SimArm, to: Address, payload: Payload) -> Vec<ActuatorRepr> {
        let mut out = Vec::new();
        arm.handle(
            &ActuatorRepr { source: Address::CONTROLLER, destination: to, payload },
            &mut out,
        );
        out
    }

    fn bring_up(arm: &mut SimArm, to: Address) {
        assert_eq!(
            send(arm, to, Payload::SetAddress { address: to })[0].payload,
            Payload::Ack { command: Command::SetAddress }
        );
        assert_eq!(
            send(arm, to, Payload::StartServo)[0].payload,
            Payload::Ack { command: Command::StartServo }
        );
    }

    #[test]
    fn finger_moves_at_finite_speed_and_stalls_on_object() {
        let mut arm = SimArm::new(ArmConfig::KG2, Box::new(ObjectBetweenFingers::new(0.06)));
        let contact = ObjectBetweenFingers::new(0.06).contact_units;
        assert_eq!(
            send(&mut arm, FINGER, Payload::GetActualPosition)[0].payload,
            Payload::Nack { command: Command::GetActualPosition }
        );
        bring_up(&mut arm, FINGER);
        send(&mut arm, FINGER, Payload::PositionCommand { target: 6800.0 });
        arm.step_to(100_000);
        let a = arm.actuator(FINGER).unwrap();
        assert!((a.position - 500.0).abs() < 1.0, "5000 units/s for 0.1 s: {}", a.position);
        arm.step_to(2_000_000);
        let a = arm.actuator(FINGER).unwrap();
        assert_eq!(a.position, contact);
        assert!(a.blocked);
        assert_eq!(a.current, ArmConfig::KG2.max_current);
    }

    #[test]
    fn faults_latch_and_clear() {
        let mut arm = SimArm::new(ArmConfig::KG2, Box::new(FreeFingers));
        bring_up(&mut arm, FINGER);
        arm.inject_error(FINGER, InjectedError { code: ErrorCode::Current, persistent: true });
        assert_eq!(arm.take_unsolicited().len(), 1);
        let r = send(&mut arm, FINGER, Payload::PositionCommand { target: 100.0 });
        assert_eq!(r[0].payload, Payload::ReportError { code: ErrorCode::Current });
        send(&mut arm, FINGER, Payload::ClearFault { code: ErrorCode::None });
        // Persistent: back at the next command.
        let r = send(&mut arm, FINGER, Payload::PositionCommand { target: 100.0 });
        assert_eq!(r[0].payload, Payload::ReportError { code: ErrorCode::Current });
        arm.inject_error(FINGER, InjectedError { code: ErrorCode::Torque, persistent: false });
        send(&mut arm, FINGER, Payload::ClearFault { code: ErrorCode::Torque });
        let r = send(&mut arm, FINGER, Payload::PositionCommand { target: 100.0 });
        assert!(matches!(r[0].payload, Payload::PositionReply(_)));
    }

    #[test]
    fn joints_respect_limits_and_speed() {
        let mut arm = SimArm::new(ArmConfig::KG2, Box::new(FreeFingers));
        let j2 = Address::joint(1).unwrap();
        bring_up(&mut arm, j2);
        let r = send(&mut arm, j2, Payload::PositionCommand { target: 20.0 });
        assert_eq!(r[0].payload, Payload::ReportError { code: ErrorCode::PositionLimit });
        send(&mut arm, j2, Payload::ClearFault { code: ErrorCode::PositionLimit });
        send(&mut arm, j2, Payload::PositionCommand { target: 190.0 });
        arm.step_to(100_000);
        let a = arm.actuator(j2).unwrap();
        assert!((a.position - (180.0 + 3.598)).abs() < 0.01, "{}", a.position);
        let r =
            send(&mut arm, j2, Payload::Other { command: Command::Unknown(0x99), data: [0; 16] });
        assert_eq!(r[0].payload, Payload::Nack { command: Command::Unknown(0x99) });
    }
}
