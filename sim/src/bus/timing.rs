//! Bus timing over a pseudo-terminal: the simulated arm served in real time on a pty (a
//! [`Server`] on its own thread), a client on the pty's other side speaking the actuator
//! protocol's serial framing.
//!
//! - **Round trip**: a finger position command (0x0010) and its reply (0x0011), one at a time;
//!   wall time from writing the request to decoding the reply.
//! - **Sustained status rate**: position read-back requests (0x0001) kept in flight, one per
//!   finger (as the driver polls), for a given time; status replies decoded per second.
//!
//! A pty has no bit rate: these numbers measure the kernel's tty path and the simulator's
//! serving loop (a 1 kHz physics step, woken by input), not a wire. On an RS-485 line at
//! 1 Mbit/s each 24-byte frame adds 240 µs per direction.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use embedded_io::{Read, Write};
use transgrasp_protocol::jaco::serial::{SerialDecoder, encode_serial};
use transgrasp_protocol::jaco::{ActuatorRepr, Address, Payload};

use super::contact::FreeFingers;
use super::pty::{PtyPort, WaitInput};
use super::server::{Endpoint, FaultPlan, ServeError, Server};
use super::{ArmConfig, SimStats};

/// How long a request may wait for its reply before it counts as lost.
pub const REPLY_TIMEOUT: Duration = Duration::from_millis(50);

/// What [`measure`] found.
#[derive(Debug, Clone)]
pub struct TimingReport {
    /// Round trips measured.
    pub round_trips: usize,
    /// Requests without a reply within [`REPLY_TIMEOUT`].
    pub lost: usize,
    /// Round-trip times (µs), sorted.
    pub round_trip_us: Vec<f64>,
    /// How long the status stream ran (s).
    pub status_seconds: f64,
    /// Status replies decoded in that time.
    pub status_replies: u64,
    /// Status requests sent.
    pub status_requests: u64,
    /// The simulator's counters at the end.
    pub sim: SimStats,
}

impl TimingReport {
    /// The `q` quantile of the round trips (µs; nearest rank).
    pub fn quantile_us(&self, q: f64) -> f64 {
        let n = self.round_trip_us.len();
        if n == 0 {
            return f64::NAN;
        }
        let rank = ((q * n as f64).ceil() as usize).clamp(1, n);
        self.round_trip_us.get(rank - 1).copied().unwrap_or(f64::NAN)
    }

    /// Status replies per second.
    pub fn status_rate_hz(&self) -> f64 {
        self.status_replies as f64 / self.status_seconds.max(1e-9)
    }
}

/// The client side: a pty and the serial decoder.
struct Client {
    port: PtyPort,
    decoder: SerialDecoder,
}

impl Client {
    fn send(&mut self, to: Address, payload: Payload) -> std::io::Result<()> {
        let m = ActuatorRepr { source: Address::CONTROLLER, destination: to, payload };
        self.port
            .write_all(&encode_serial(&m.to_bytes()))
            .map_err(|e| std::io::Error::other(format!("writing to the pty: {e:?}")))
    }

    /// The next decoded message, waiting at most until `deadline`.
    fn next(&mut self, deadline: Instant) -> Option<ActuatorRepr> {
        let mut byte = [0u8; 1];
        loop {
            if let Ok(1) = self.port.read(&mut byte) {
                if let Some(Ok(bytes)) = self.decoder.push(byte[0])
                    && let Ok(m) = ActuatorRepr::parse_bytes(&bytes)
                {
                    return Some(m);
                }
                continue;
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            self.port.wait_input((deadline - now).min(Duration::from_millis(5)));
        }
    }

    /// Sends and waits for the reply from `to` (any payload); `None` on a time-out.
    fn request(&mut self, to: Address, payload: Payload) -> std::io::Result<Option<ActuatorRepr>> {
        self.send(to, payload)?;
        let deadline = Instant::now() + REPLY_TIMEOUT;
        while let Some(m) = self.next(deadline) {
            if m.source == to {
                return Ok(Some(m));
            }
        }
        Ok(None)
    }
}

/// Serves a clean simulated arm on a new pty and measures `round_trips` finger command round
/// trips and `status_for` of sustained status read-back.
pub fn measure(round_trips: usize, status_for: Duration) -> Result<TimingReport, ServeError> {
    let mut server = Server::new(
        Endpoint::Pty,
        ArmConfig::KG2,
        Box::new(FreeFingers),
        FaultPlan::default(),
        0,
        Box::new(std::io::sink()),
    )?;
    let path = server.path().to_string();
    let stop = Arc::new(AtomicBool::new(false));
    let stop_server = stop.clone();
    let thread = std::thread::spawn(move || server.run(&stop_server, None));
    let result = run_client(&path, round_trips, status_for);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let summary = thread
        .join()
        .map_err(|_| ServeError::Port(std::io::Error::other("the simulator thread panicked")))?;
    let mut report = result?;
    report.sim = summary.stats;
    Ok(report)
}

fn run_client(
    path: &str,
    round_trips: usize,
    status_for: Duration,
) -> Result<TimingReport, ServeError> {
    let mut c = Client { port: PtyPort::open(path, 1_000_000)?, decoder: SerialDecoder::new() };
    let fingers: Vec<Address> = (0..2).filter_map(Address::finger).collect();
    for &f in &fingers {
        for payload in [Payload::SetAddress { address: f }, Payload::StartServo] {
            if c.request(f, payload)?.is_none() {
                return Err(ServeError::Port(std::io::Error::other(format!(
                    "finger {f} did not answer bring-up over {path}"
                ))));
            }
        }
    }
    let finger = fingers.first().copied().unwrap_or(Address::CONTROLLER);
    let mut rtt = Vec::with_capacity(round_trips);
    let mut lost = 0;
    for i in 0..round_trips {
        let target = if i % 2 == 0 { 1_000.0 } else { 1_100.0 };
        let t0 = Instant::now();
        match c.request(finger, Payload::PositionCommand { target })? {
            Some(m) if matches!(m.payload, Payload::PositionReply(_)) => {
                rtt.push(t0.elapsed().as_secs_f64() * 1e6);
            }
            _ => lost += 1,
        }
    }
    rtt.sort_by(f64::total_cmp);

    // Status: one read-back request in flight per finger.
    let start = Instant::now();
    let (mut requests, mut replies) = (0u64, 0u64);
    let mut outstanding: Vec<Option<Instant>> = vec![None; fingers.len()];
    while start.elapsed() < status_for {
        for (slot, &f) in outstanding.iter_mut().zip(&fingers) {
            let expired = slot.is_some_and(|t| t.elapsed() > REPLY_TIMEOUT);
            if slot.is_none() || expired {
                c.send(f, Payload::GetActualPosition)?;
                *slot = Some(Instant::now());
                requests += 1;
            }
        }
        if let Some(m) = c.next(Instant::now() + Duration::from_millis(5))
            && let (Payload::ActualPosition(_), Some(i)) =
                (m.payload, fingers.iter().position(|&f| f == m.source))
            && let Some(slot) = outstanding.get_mut(i)
        {
            *slot = None;
            replies += 1;
        }
    }
    Ok(TimingReport {
        round_trips,
        lost,
        round_trip_us: rtt,
        status_seconds: start.elapsed().as_secs_f64(),
        status_replies: replies,
        status_requests: requests,
        sim: SimStats::default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A short measurement over a real pty: every request answered, a plausible rate.
    #[test]
    fn short_measurement_over_a_pty() {
        let r = measure(50, Duration::from_millis(200)).unwrap();
        assert_eq!(r.lost, 0, "{r:?}");
        assert_eq!(r.round_trip_us.len(), 50);
        assert!(r.quantile_us(0.5) > 0.0 && r.quantile_us(0.5) < REPLY_TIMEOUT.as_micros() as f64);
        assert!(r.status_replies > 10, "{r:?}");
        assert!(r.sim.received >= 54, "{r:?}");
    }
}
