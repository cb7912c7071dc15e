//! SocketCAN for the simulated arm (and for a driver on a Linux host): a `socketcan` 4 socket
//! behind the same `embedded-can` 0.4 trait, carrying the protocol's [`CanFrame`]s.
//!
//! `socketcan::CanSocket` implements `embedded_can::nb::Can` with its own frame type;
//! [`SocketCanPort`] converts to and from the protocol's frames, so the arm's [`super::CanArmPort`]
//! and the driver's `CanBus` run on it unchanged. It needs a CAN interface (`can0` on a USB-CAN
//! adapter, or the kernel's virtual `vcan0`: `ip link add dev vcan0 type vcan && ip link set
//! up vcan0`). On a kernel without CAN support, opening fails with "No such device" (or
//! "Address family not supported"): [`SocketCanPort::open`] says so in its error.

use embedded_can::Frame;
use socketcan::Socket;
use transgrasp_protocol::can::CanFrame;

use super::can::SimCanError;

/// Why a CAN interface did not open.
#[derive(Debug, thiserror::Error)]
#[error("cannot open CAN interface `{interface}`: {source}{hint}")]
pub struct SocketCanOpenError {
    /// The interface asked for.
    pub interface: String,
    /// The system's error.
    #[source]
    pub source: std::io::Error,
    hint: &'static str,
}

/// A SocketCAN socket carrying the protocol's frames, non-blocking.
#[derive(Debug)]
pub struct SocketCanPort {
    socket: socketcan::CanSocket,
}

impl SocketCanPort {
    /// Opens `interface` (`can0`, `vcan0`), non-blocking.
    pub fn open(interface: &str) -> Result<Self, SocketCanOpenError> {
        let fail = |source: std::io::Error| {
            let hint = match source.raw_os_error() {
                // ENODEV, EAFNOSUPPORT
                Some(19) | Some(97) => {
                    " (this kernel has no such CAN interface or no CAN support at all: use a \
                     machine with SocketCAN, e.g. `modprobe vcan && ip link add dev vcan0 type \
                     vcan && ip link set up vcan0`, or serve on a pty instead)"
                }
                _ => "",
            };
            SocketCanOpenError { interface: interface.to_string(), source, hint }
        };
        let socket = socketcan::CanSocket::open(interface).map_err(fail)?;
        socket.set_nonblocking(true).map_err(fail)?;
        Ok(SocketCanPort { socket })
    }
}

fn kind_of<E: embedded_can::Error>(e: &E) -> SimCanError {
    SimCanError(e.kind())
}

impl embedded_can::nb::Can for SocketCanPort {
    type Frame = CanFrame;
    type Error = SimCanError;

    fn transmit(&mut self, frame: &CanFrame) -> nb::Result<Option<CanFrame>, SimCanError> {
        let Some(out) = socketcan::CanFrame::new(frame.id(), frame.data()) else {
            return Err(nb::Error::Other(SimCanError(embedded_can::ErrorKind::Other)));
        };
        match embedded_can::nb::Can::transmit(&mut self.socket, &out) {
            Ok(_) => Ok(None),
            Err(nb::Error::WouldBlock) => Err(nb::Error::WouldBlock),
            Err(nb::Error::Other(e)) => Err(nb::Error::Other(kind_of(&e))),
        }
    }

    fn receive(&mut self) -> nb::Result<CanFrame, SimCanError> {
        match embedded_can::nb::Can::receive(&mut self.socket) {
            Ok(frame) if frame.is_data_frame() => CanFrame::new(frame.id(), frame.data())
                .ok_or(nb::Error::Other(SimCanError(embedded_can::ErrorKind::Other))),
            Ok(_) => Err(nb::Error::Other(SimCanError(embedded_can::ErrorKind::Other))),
            Err(nb::Error::WouldBlock) => Err(nb::Error::WouldBlock),
            Err(nb::Error::Other(e)) => Err(nb::Error::Other(kind_of(&e))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A missing interface (this machine's kernel has no CAN at all) is an error that names
    /// the interface and, for "no such device", says what is missing and what to do.
    #[test]
    fn missing_interface_is_reported_clearly() {
        let e = SocketCanPort::open("no-such-can9").unwrap_err();
        let text = e.to_string();
        assert!(text.contains("no-such-can9"), "{text}");
        if matches!(e.source.raw_os_error(), Some(19) | Some(97)) {
            assert!(text.contains("no CAN support"), "{text}");
        }
    }
}
