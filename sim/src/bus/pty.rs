//! Real serial ports for the simulated arm and its clients: a pseudo-terminal pair, or any tty
//! device, as a non-blocking `embedded-io` port.
//!
//! [`PtyPort::pair`] opens a pty (serialport's `TTYPort::pair`, raw mode): the arm keeps the
//! master side, and the path of the slave side (`/dev/pts/N`) is what a driver opens, with real
//! serial-port semantics (termios, a kernel buffer, `read`/`write` system calls). The pair also
//! keeps a handle on the slave open, so the master never reads end-of-file while no client has
//! the port open. [`PtyPort::open`] opens a device by path (the client side of a pty, a USB
//! serial adapter).
//!
//! Both sides are non-blocking (`O_NONBLOCK`): `read` returns 0 when nothing is waiting (check
//! [`embedded_io::ReadReady`] first), `write` takes what the kernel buffer accepts (a client
//! that stopped reading makes the arm's replies fail, never hang it). [`WaitInput::wait_input`]
//! sleeps until bytes arrive or a time-out passes (`poll(2)` through the port's read time-out),
//! so a serving loop answers at once without spinning.

use std::io::{self, Read as _, Write as _};
use std::os::fd::AsRawFd;
use std::time::Duration;

use nix::fcntl::{FcntlArg, OFlag, fcntl};
use serialport::{SerialPort, TTYPort};

/// Something a serving loop can wait on for input.
pub trait WaitInput {
    /// Returns when input is ready or `timeout` passed (at once when input is already there).
    fn wait_input(&mut self, timeout: Duration);
}

/// A port's error: the kind of the system call's error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortError(pub io::ErrorKind);

impl embedded_io::Error for PortError {
    fn kind(&self) -> embedded_io::ErrorKind {
        match self.0 {
            io::ErrorKind::NotFound => embedded_io::ErrorKind::NotFound,
            io::ErrorKind::PermissionDenied => embedded_io::ErrorKind::PermissionDenied,
            io::ErrorKind::BrokenPipe => embedded_io::ErrorKind::BrokenPipe,
            io::ErrorKind::TimedOut => embedded_io::ErrorKind::TimedOut,
            io::ErrorKind::Interrupted => embedded_io::ErrorKind::Interrupted,
            io::ErrorKind::InvalidInput => embedded_io::ErrorKind::InvalidInput,
            _ => embedded_io::ErrorKind::Other,
        }
    }
}

impl std::fmt::Display for PortError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "serial port: {}", self.0)
    }
}

impl std::error::Error for PortError {}

/// Bytes read ahead by [`WaitInput::wait_input`].
const LOOKAHEAD: usize = 512;

/// A non-blocking serial port on a tty (a pty side or a device).
pub struct PtyPort {
    port: TTYPort,
    /// Kept open so the master side of a pair never sees end-of-file.
    _slave: Option<TTYPort>,
    path: Option<String>,
    ahead: Box<[u8; LOOKAHEAD]>,
    ahead_start: usize,
    ahead_end: usize,
}

impl std::fmt::Debug for PtyPort {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PtyPort").field("path", &self.path).finish()
    }
}

fn set_nonblocking(port: &TTYPort) -> io::Result<()> {
    let fd = port.as_raw_fd();
    let flags = fcntl(fd, FcntlArg::F_GETFL).map_err(io::Error::from)?;
    let flags = OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK;
    fcntl(fd, FcntlArg::F_SETFL(flags)).map_err(io::Error::from)?;
    Ok(())
}

fn to_io(e: serialport::Error) -> io::Error {
    io::Error::other(e.to_string())
}

impl PtyPort {
    fn wrap(port: TTYPort, slave: Option<TTYPort>, path: Option<String>) -> io::Result<Self> {
        set_nonblocking(&port)?;
        Ok(PtyPort {
            port,
            _slave: slave,
            path,
            ahead: Box::new([0; LOOKAHEAD]),
            ahead_start: 0,
            ahead_end: 0,
        })
    }

    /// A new pseudo-terminal: the master side, for the arm; [`PtyPort::path`] names the slave
    /// side for the client.
    pub fn pair() -> io::Result<PtyPort> {
        let (master, slave) = TTYPort::pair().map_err(|e| {
            io::Error::other(format!(
                "cannot create a pseudo-terminal pair: {e} (is /dev/ptmx there?)"
            ))
        })?;
        let path = slave.name().ok_or_else(|| io::Error::other("the pty's slave has no name"))?;
        PtyPort::wrap(master, Some(slave), Some(path))
    }

    /// Opens the tty at `path` (raw, 8N1, `baud` where the device has a bit rate).
    pub fn open(path: &str, baud: u32) -> io::Result<PtyPort> {
        let port = serialport::new(path, baud)
            .timeout(Duration::ZERO)
            .open_native()
            .map_err(|e| io::Error::other(format!("cannot open serial port {path}: {e}")))?;
        PtyPort::wrap(port, None, Some(path.to_string()))
    }

    /// The path a client opens: the pty's slave side, or the device opened.
    pub fn path(&self) -> Option<&str> {
        self.path.as_deref()
    }

    fn fill(&mut self, timeout: Duration) -> io::Result<usize> {
        if self.ahead_start < self.ahead_end {
            return Ok(self.ahead_end - self.ahead_start);
        }
        self.port.set_timeout(timeout).map_err(to_io)?;
        let buf = &mut self.ahead[..];
        match self.port.read(buf) {
            Ok(n) => {
                self.ahead_start = 0;
                self.ahead_end = n;
                Ok(n)
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) =>
            {
                Ok(0)
            }
            Err(e) => Err(e),
        }
    }
}

impl WaitInput for PtyPort {
    fn wait_input(&mut self, timeout: Duration) {
        if self.fill(timeout).is_err() {
            // A failing port (no client on a device that hung up): do not spin.
            std::thread::sleep(timeout);
        }
    }
}

impl embedded_io::ErrorType for PtyPort {
    type Error = PortError;
}

impl embedded_io::Read for PtyPort {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, PortError> {
        if self.ahead_start == self.ahead_end {
            self.fill(Duration::ZERO).map_err(|e| PortError(e.kind()))?;
        }
        let waiting = self.ahead.get(self.ahead_start..self.ahead_end).unwrap_or(&[]);
        let n = waiting.len().min(buf.len());
        if let (Some(dst), Some(src)) = (buf.get_mut(..n), waiting.get(..n)) {
            dst.copy_from_slice(src);
        }
        self.ahead_start += n;
        Ok(n)
    }
}

impl embedded_io::ReadReady for PtyPort {
    fn read_ready(&mut self) -> Result<bool, PortError> {
        if self.ahead_start < self.ahead_end {
            return Ok(true);
        }
        self.fill(Duration::ZERO).map(|n| n > 0).map_err(|e| PortError(e.kind()))
    }
}

impl embedded_io::Write for PtyPort {
    fn write(&mut self, buf: &[u8]) -> Result<usize, PortError> {
        match self.port.write(buf) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(0),
            Err(e) => Err(PortError(e.kind())),
        }
    }

    fn flush(&mut self) -> Result<(), PortError> {
        Ok(())
    }
}

impl embedded_io::WriteReady for PtyPort {
    fn write_ready(&mut self) -> Result<bool, PortError> {
        Ok(true)
    }
}

impl WaitInput for super::serial::SerialEndpoint {
    fn wait_input(&mut self, _: Duration) {}
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_io::{Read, ReadReady, Write};

    #[test]
    fn pty_pair_carries_bytes_both_ways() {
        let mut arm = PtyPort::pair().unwrap();
        let path = arm.path().unwrap().to_string();
        let mut client = PtyPort::open(&path, 1_000_000).unwrap();
        assert!(!arm.read_ready().unwrap());
        client.write_all(&[1, 2, 3, 0]).unwrap();
        arm.wait_input(Duration::from_millis(500));
        let mut buf = [0u8; 8];
        assert_eq!(arm.read(&mut buf).unwrap(), 4);
        assert_eq!(&buf[..4], &[1, 2, 3, 0]);
        arm.write_all(&[9, 0]).unwrap();
        client.wait_input(Duration::from_millis(500));
        assert_eq!(client.read(&mut buf).unwrap(), 2);
        assert_eq!(&buf[..2], &[9, 0]);
        // Nothing waiting: 0, no block.
        assert_eq!(client.read(&mut buf).unwrap(), 0);
    }

    #[test]
    fn opening_a_missing_port_names_it() {
        let err = PtyPort::open("/dev/definitely-not-a-port", 115_200).unwrap_err();
        assert!(err.to_string().contains("/dev/definitely-not-a-port"), "{err}");
    }
}
