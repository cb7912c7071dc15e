//! The host's end of the host link: talks to the onboard runner (`transgrasp-onboard`) over a
//! serial port or a pseudo-terminal, or over any byte stream (an in-process pair in tests).
//!
//! [`LinkClient`] owns two threads: a reader that decodes frames (`LinkDecoder`) into a
//! channel, and a heartbeat sender (every [`HEARTBEAT_PERIOD`]; the onboard core stops all
//! motion after 250 ms without one; [`LinkClient::set_heartbeat`] silences it, for tests of that
//! watchdog). Requests are synchronous: each call sends its frames and waits, with a time-out,
//! for the onboard core's `Ack` (or `Error`, returned as [`LinkError::Refused`]); status
//! messages that arrive meanwhile are kept ([`LinkClient::last_status`]).
//!
//! ```no_run
//! # fn demo(object: transgrasp_protocol::link::SetObject,
//! #         grasps: &[transgrasp_protocol::types::GraspPoints]) -> Result<(), transgrasp::link::LinkError> {
//! use std::time::Duration;
//! use transgrasp::link::LinkClient;
//! let mut link = LinkClient::open_serial("/dev/pts/3", 921_600)?;
//! link.hello(Duration::from_secs(2))?;
//! link.set_object(&object, Duration::from_secs(1))?;
//! let ranked = link.refine(1, object.object_id, grasps, Duration::from_secs(30))?;
//! link.execute(1, 0, Duration::from_secs(1))?;
//! let held = link.wait_status(|s| s.object_detected, Duration::from_secs(3))?;
//! # Ok(()) }
//! ```

pub mod child;
#[cfg(test)]
mod tests;

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use transgrasp_protocol::link::{
    DecodeError, ErrorReport, ExecuteGrasp, GraspBatch, Heartbeat, Hello, Limits, LinkDecoder,
    MAX_FRAME_LEN, Message, PROTOCOL_VERSION, RefinedGrasp, Role, SetObject, Status, encode_frame,
    tag,
};
use transgrasp_protocol::types::{GRASPS_PER_FRAME, GraspPoints, MAX_GRASPS_PER_BATCH};

/// Period of the host's heartbeat (the protocol asks for at most 100 ms; the onboard watchdog
/// trips at 250 ms).
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(50);

/// Why a link request failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The port could not be opened or written.
    #[error("host link: {0}")]
    Io(#[from] io::Error),
    /// The serial port could not be opened.
    #[error(
        "cannot open the host-link port {path}: {source} (is the onboard runner's port path right?)"
    )]
    Open {
        /// The port.
        path: String,
        /// Why.
        source: serialport::Error,
    },
    /// No answer in time.
    #[error(
        "no {waiting_for} from the onboard core within {timeout:?} (is `transgrasp-onboard` running on the other end?)"
    )]
    Timeout {
        /// What was awaited.
        waiting_for: &'static str,
        /// How long.
        timeout: Duration,
    },
    /// The onboard core refused the request.
    #[error("the onboard core refused the request: {code:?} (detail {detail})", code = .0.code, detail = .0.detail)]
    Refused(ErrorReport),
    /// The peer speaks another protocol version.
    #[error(
        "the onboard core speaks protocol version {theirs}, this host {PROTOCOL_VERSION}: update one of them"
    )]
    Version {
        /// Its version.
        theirs: u16,
    },
    /// The request does not fit the protocol's limits.
    #[error("{0}")]
    Invalid(String),
    /// The port closed.
    #[error("the host link closed")]
    Closed,
}

/// What the reader thread passes on.
#[derive(Debug)]
enum Event {
    Message(Box<Message>),
    BadFrame(DecodeError),
    Closed,
}

/// The host's client of the link. See the [module docs](self).
pub struct LinkClient {
    writer: Arc<Mutex<Box<dyn Write + Send>>>,
    events: Receiver<Event>,
    stop: Arc<AtomicBool>,
    heartbeat_on: Arc<AtomicBool>,
    heartbeat_us: Arc<AtomicU64>,
    threads: Vec<JoinHandle<()>>,
    last_status: Option<Status>,
    bad_frames: u32,
    peer: Option<Hello>,
}

impl std::fmt::Debug for LinkClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinkClient")
            .field("peer", &self.peer)
            .field("bad_frames", &self.bad_frames)
            .finish_non_exhaustive()
    }
}

/// Writes one framed message.
fn write_message(writer: &Mutex<Box<dyn Write + Send>>, m: &Message) -> io::Result<()> {
    let mut frame = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(m, &mut frame)
        .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
    let mut w = writer.lock().map_err(|_| io::Error::other("link writer poisoned"))?;
    w.write_all(&frame[..n])?;
    w.flush()
}

fn reader_loop(mut reader: Box<dyn Read + Send>, events: Sender<Event>, stop: Arc<AtomicBool>) {
    let mut decoder = LinkDecoder::new();
    let mut buf = [0u8; 512];
    while !stop.load(Ordering::SeqCst) {
        match reader.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                for r in decoder.feed(&buf[..n]) {
                    let event = match r {
                        Ok(m) => Event::Message(Box::new(m)),
                        Err(e) => Event::BadFrame(e),
                    };
                    if events.send(event).is_err() {
                        return;
                    }
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) => {}
            Err(_) => break,
        }
    }
    let _ = events.send(Event::Closed);
}

impl LinkClient {
    /// Opens a serial port or pty slave (8N1, no flow control) at `baud`.
    pub fn open_serial(path: &str, baud: u32) -> Result<Self, LinkError> {
        let port = serialport::new(path, baud)
            .timeout(Duration::from_millis(20))
            .open_native()
            .map_err(|source| LinkError::Open { path: path.to_string(), source })?;
        let reader = port
            .try_clone_native()
            .map_err(|source| LinkError::Open { path: path.to_string(), source })?;
        Ok(Self::from_stream(reader, port))
    }

    /// A client over any byte stream: `reader` and `writer` are the two directions (e.g. the
    /// two clones of a `UnixStream`). The reader should return periodically (a read time-out)
    /// or at end of stream, so that dropping the client ends its thread.
    pub fn from_stream<R, W>(reader: R, writer: W) -> Self
    where
        R: Read + Send + 'static,
        W: Write + Send + 'static,
    {
        let writer: Arc<Mutex<Box<dyn Write + Send>>> = Arc::new(Mutex::new(Box::new(writer)));
        let stop = Arc::new(AtomicBool::new(false));
        let heartbeat_on = Arc::new(AtomicBool::new(true));
        let heartbeat_us = Arc::new(AtomicU64::new(HEARTBEAT_PERIOD.as_micros() as u64));
        let (tx, events) = mpsc::channel();
        let mut threads = Vec::new();
        {
            let stop = Arc::clone(&stop);
            let reader: Box<dyn Read + Send> = Box::new(reader);
            threads.push(std::thread::spawn(move || reader_loop(reader, tx, stop)));
        }
        {
            let stop = Arc::clone(&stop);
            let on = Arc::clone(&heartbeat_on);
            let period_us = Arc::clone(&heartbeat_us);
            let writer = Arc::clone(&writer);
            threads.push(std::thread::spawn(move || {
                let mut seq = 0u32;
                while !stop.load(Ordering::SeqCst) {
                    if on.load(Ordering::SeqCst) {
                        seq = seq.wrapping_add(1);
                        if write_message(&writer, &Message::Heartbeat(Heartbeat { seq })).is_err() {
                            break;
                        }
                    }
                    std::thread::sleep(Duration::from_micros(period_us.load(Ordering::SeqCst)));
                }
            }));
        }
        LinkClient {
            writer,
            events,
            stop,
            heartbeat_on,
            heartbeat_us,
            threads,
            last_status: None,
            bad_frames: 0,
            peer: None,
        }
    }

    /// Sets the heartbeat period (default [`HEARTBEAT_PERIOD`]); it takes effect after the
    /// current wait. The onboard watchdog trips after 250 ms of silence, so keep it well below
    /// (the configuration's `link.heartbeat_ms` is checked to be under 250).
    pub fn set_heartbeat_period(&self, period: Duration) {
        let us = period.as_micros().clamp(1_000, 1_000_000) as u64;
        self.heartbeat_us.store(us, Ordering::SeqCst);
    }

    /// Turns the heartbeat on or off (off: the onboard watchdog stops motion after 250 ms).
    pub fn set_heartbeat(&self, on: bool) {
        self.heartbeat_on.store(on, Ordering::SeqCst);
    }

    /// The onboard core's `Hello`, once [`LinkClient::hello`] succeeded.
    pub fn peer(&self) -> Option<&Hello> {
        self.peer.as_ref()
    }

    /// The last status received.
    pub fn last_status(&self) -> Option<&Status> {
        self.last_status.as_ref()
    }

    /// Frames from the onboard core that failed to decode.
    pub fn bad_frames(&self) -> u32 {
        self.bad_frames
    }

    /// Sends one message.
    pub fn send(&self, m: &Message) -> Result<(), LinkError> {
        Ok(write_message(&self.writer, m)?)
    }

    /// Waits for the next message that `want` accepts (returns `Some`), keeping statuses and
    /// returning an `Error` from the peer as [`LinkError::Refused`] when `errors_fail`.
    fn wait_for<T>(
        &mut self,
        waiting_for: &'static str,
        timeout: Duration,
        errors_fail: bool,
        mut want: impl FnMut(&Message) -> Option<T>,
    ) -> Result<T, LinkError> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let event = match self.events.recv_timeout(left) {
                Ok(e) => e,
                Err(RecvTimeoutError::Timeout) => {
                    return Err(LinkError::Timeout { waiting_for, timeout });
                }
                Err(RecvTimeoutError::Disconnected) => return Err(LinkError::Closed),
            };
            let m = match event {
                Event::Message(m) => *m,
                Event::BadFrame(e) => {
                    tracing::debug!("dropped a bad frame on the host link: {e:?}");
                    self.bad_frames = self.bad_frames.wrapping_add(1);
                    continue;
                }
                Event::Closed => return Err(LinkError::Closed),
            };
            if let Message::Status(s) = &m {
                self.last_status = Some(s.clone());
            }
            if let Some(t) = want(&m) {
                return Ok(t);
            }
            if let Message::Error(e) = m
                && errors_fail
            {
                return Err(LinkError::Refused(e));
            }
        }
    }

    fn wait_ack(&mut self, tag: u8, id: u16, timeout: Duration) -> Result<(), LinkError> {
        self.wait_for("acknowledgement", timeout, true, |m| match m {
            Message::Ack(a) if a.tag == tag && a.id == id => Some(()),
            _ => None,
        })
    }

    /// Says hello (the onboard core then brings its actuator bus up) and returns its `Hello`.
    pub fn hello(&mut self, timeout: Duration) -> Result<Hello, LinkError> {
        let mut limits = Limits::BUILT;
        limits.fingers = 0;
        self.send(&Message::Hello(Hello {
            version: PROTOCOL_VERSION,
            role: Role::Host,
            limits,
            capabilities: 0,
        }))?;
        let result = self.wait_for("hello", timeout, true, |m| match m {
            Message::Hello(h) if h.role == Role::Onboard => Some(*h),
            _ => None,
        });
        let hello = match result {
            Err(LinkError::Refused(e))
                if e.code == transgrasp_protocol::link::ErrorCode::UnsupportedVersion =>
            {
                return Err(LinkError::Version {
                    theirs: u16::try_from(e.detail).unwrap_or(u16::MAX),
                });
            }
            other => other?,
        };
        if hello.version != PROTOCOL_VERSION {
            return Err(LinkError::Version { theirs: hello.version });
        }
        self.peer = Some(hello);
        Ok(hello)
    }

    /// Sets the object (latent code, scale, pose) and waits for its acknowledgement.
    pub fn set_object(&mut self, object: &SetObject, timeout: Duration) -> Result<(), LinkError> {
        let m = Message::SetObject(object.clone());
        m.validate().map_err(|e| LinkError::Invalid(format!("set object: {e}")))?;
        self.send(&m)?;
        self.wait_ack(tag::SET_OBJECT, object.object_id, timeout)
    }

    /// Sends a batch of grasps (object frame, metres) in frames of [`GRASPS_PER_FRAME`], and
    /// waits for every frame's acknowledgement and then for the ranked refined grasps (best
    /// first, robot base frame). `timeout` covers the whole exchange, refinement included.
    pub fn refine(
        &mut self,
        batch_id: u16,
        object_id: u16,
        grasps: &[GraspPoints],
        timeout: Duration,
    ) -> Result<Vec<RefinedGrasp>, LinkError> {
        if grasps.len() > MAX_GRASPS_PER_BATCH {
            return Err(LinkError::Invalid(format!(
                "{} grasps: a batch holds at most {MAX_GRASPS_PER_BATCH}; send the best first",
                grasps.len()
            )));
        }
        let deadline = Instant::now() + timeout;
        let total = grasps.len() as u16;
        let frames: Vec<&[GraspPoints]> =
            if grasps.is_empty() { vec![&[]] } else { grasps.chunks(GRASPS_PER_FRAME).collect() };
        let mut first = 0u16;
        for chunk in frames {
            let m = Message::GraspBatch(GraspBatch {
                batch_id,
                object_id,
                first,
                total,
                grasps: heapless::Vec::from_slice(chunk)
                    .map_err(|_| LinkError::Invalid("grasp frame over capacity".into()))?,
            });
            m.validate().map_err(|e| LinkError::Invalid(format!("grasp batch: {e}")))?;
            self.send(&m)?;
            let left = deadline.saturating_duration_since(Instant::now());
            self.wait_ack(tag::GRASP_BATCH, batch_id, left)?;
            first += chunk.len() as u16;
        }
        let mut ranked: Vec<Option<RefinedGrasp>> = Vec::new();
        let mut expected: Option<usize> = None;
        while expected.is_none_or(|n| ranked.iter().filter(|g| g.is_some()).count() < n) {
            let left = deadline.saturating_duration_since(Instant::now());
            let frame = self.wait_for("refined grasps", left, true, |m| match m {
                Message::RefinedGrasps(r) if r.batch_id == batch_id => Some(r.clone()),
                _ => None,
            })?;
            let n = usize::from(frame.total);
            expected = Some(n);
            ranked.resize(n, None);
            for (j, g) in frame.grasps.iter().enumerate() {
                if let Some(slot) = ranked.get_mut(usize::from(frame.first) + j) {
                    *slot = Some(*g);
                }
            }
        }
        Ok(ranked.into_iter().flatten().collect())
    }

    /// Executes the refined grasp of `rank` in batch `batch_id` (waits for the acknowledgement,
    /// not for the fingers: see [`LinkClient::wait_status`]).
    pub fn execute(
        &mut self,
        batch_id: u16,
        rank: u16,
        timeout: Duration,
    ) -> Result<(), LinkError> {
        self.send(&Message::ExecuteGrasp(ExecuteGrasp { batch_id, rank }))?;
        self.wait_ack(tag::EXECUTE_GRASP, batch_id, timeout)
    }

    /// Emergency stop.
    pub fn stop(&mut self, timeout: Duration) -> Result<(), LinkError> {
        self.send(&Message::Stop)?;
        self.wait_ack(tag::STOP, 0, timeout)
    }

    /// Opens the fingers.
    pub fn release(&mut self, timeout: Duration) -> Result<(), LinkError> {
        self.send(&Message::Release)?;
        self.wait_ack(tag::RELEASE, 0, timeout)
    }

    /// Clears a stop or a fault: the onboard core brings its bus up again.
    pub fn reset(&mut self, timeout: Duration) -> Result<(), LinkError> {
        self.send(&Message::Reset)?;
        self.wait_ack(tag::RESET, 0, timeout)
    }

    /// Waits for a status that satisfies `pred` (errors from the peer are skipped).
    pub fn wait_status(
        &mut self,
        mut pred: impl FnMut(&Status) -> bool,
        timeout: Duration,
    ) -> Result<Status, LinkError> {
        self.wait_for("matching status", timeout, false, |m| match m {
            Message::Status(s) if pred(s) => Some(s.clone()),
            _ => None,
        })
    }
}

impl Drop for LinkClient {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // The reader may sit in a blocking read: it ends with the stream (or its time-out).
        // The heartbeat thread ends within one period; neither is joined, so a drop never
        // waits on a peer.
        self.threads.clear();
    }
}
