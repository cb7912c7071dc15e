//! The arm's side of a transport: receives actuator messages and sends replies.

use std::collections::HashMap;
use std::time::Duration;

use embedded_can::nb::Can;
use embedded_can::{Frame, Id};
use embedded_io::{Read, ReadReady, Write};
use transgrasp_protocol::can::{
    ActuatorReceiver, CanEvent, CanFrame, Channel, DEFAULT_REASSEMBLY_TIMEOUT_US, encode_actuator,
};
use transgrasp_protocol::jaco::ActuatorRepr;
use transgrasp_protocol::jaco::serial::{SerialDecoder, encode_serial};

use super::pty::WaitInput;

/// Most items (frames or reads) an arm port takes per call.
const MAX_ITEMS_PER_RECEIVE: usize = 4096;

/// What the simulated arm needs from its transport.
pub trait ArmPort: Send {
    /// Every complete message that has arrived by `now_us`, in order; `Err(())` for each
    /// frame that was not a valid message (counted by the caller).
    fn receive(&mut self, now_us: u64, out: &mut Vec<Result<ActuatorRepr, ()>>);

    /// Sends one reply; `false` when the transport refused it.
    fn send(&mut self, message: &ActuatorRepr) -> bool;

    /// Waits until input may be there or `timeout` passed (a serving loop's idle wait; the
    /// default sleeps).
    fn wait_input(&mut self, timeout: Duration) {
        std::thread::sleep(timeout);
    }
}

/// The arm on a CAN bus. Like the driver's `CanBus`, it drops a frame that repeats the previous
/// frame of its identifier (a CAN duplicate) before reassembly.
#[derive(Debug)]
pub struct CanArmPort<C> {
    can: C,
    rx: ActuatorReceiver<9>,
    last: HashMap<Id, CanFrame>,
}

impl<C: Can<Frame = CanFrame>> CanArmPort<C> {
    /// Wraps the arm's CAN endpoint.
    pub fn new(can: C) -> Self {
        CanArmPort {
            can,
            rx: ActuatorReceiver::new(DEFAULT_REASSEMBLY_TIMEOUT_US),
            last: HashMap::new(),
        }
    }
}

impl<C: Can<Frame = CanFrame> + Send> ArmPort for CanArmPort<C> {
    fn receive(&mut self, now_us: u64, out: &mut Vec<Result<ActuatorRepr, ()>>) {
        self.rx.poll(now_us);
        for _ in 0..MAX_ITEMS_PER_RECEIVE {
            let frame = match self.can.receive() {
                Ok(frame) => frame,
                Err(nb::Error::WouldBlock) => return,
                Err(nb::Error::Other(_)) => {
                    out.push(Err(()));
                    continue;
                }
            };
            if self.last.insert(frame.id(), frame) == Some(frame) {
                continue;
            }
            match self.rx.push(&frame, now_us) {
                Ok(Some(CanEvent::Message {
                    channel: channel @ Channel::Request { .. },
                    bytes,
                })) => {
                    out.push(
                        ActuatorRepr::parse_bytes(&bytes)
                            .ok()
                            .filter(|r| channel.carries(r))
                            .ok_or(()),
                    );
                }
                Ok(_) => {}
                Err(_) => out.push(Err(())),
            }
        }
    }

    fn send(&mut self, message: &ActuatorRepr) -> bool {
        let Ok(frames) = encode_actuator::<CanFrame>(message) else { return false };
        frames.iter().all(|f| self.can.transmit(f).is_ok())
    }
}

/// The arm on a serial line.
#[derive(Debug)]
pub struct SerialArmPort<T> {
    port: T,
    decoder: SerialDecoder,
}

impl<T: Read + Write + ReadReady> SerialArmPort<T> {
    /// Wraps the arm's serial port.
    pub fn new(port: T) -> Self {
        SerialArmPort { port, decoder: SerialDecoder::new() }
    }

    /// The port.
    pub fn port_mut(&mut self) -> &mut T {
        &mut self.port
    }
}

impl<T: Read + Write + ReadReady + WaitInput + Send> ArmPort for SerialArmPort<T> {
    fn wait_input(&mut self, timeout: Duration) {
        self.port.wait_input(timeout);
    }

    fn receive(&mut self, _now_us: u64, out: &mut Vec<Result<ActuatorRepr, ()>>) {
        let mut buf = [0u8; 256];
        for _ in 0..MAX_ITEMS_PER_RECEIVE {
            if !matches!(self.port.read_ready(), Ok(true)) {
                return;
            }
            let n = match self.port.read(&mut buf) {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            for &b in buf.iter().take(n) {
                if let Some(done) = self.decoder.push(b) {
                    out.push(
                        done.ok()
                            .and_then(|bytes| ActuatorRepr::parse_bytes(&bytes).ok())
                            .ok_or(()),
                    );
                }
            }
        }
    }

    fn send(&mut self, message: &ActuatorRepr) -> bool {
        self.port.write_all(&encode_serial(&message.to_bytes())).is_ok()
    }
}
