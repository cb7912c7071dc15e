//! A child process that serves on a pseudo-terminal: started, waited for until it prints the
//! stdout line that names its pty (the onboard runner's `link: <pty>`, the simulated arm's
//! `serving on <pty>`), its stdout and stderr collected line by line, killed when dropped. The
//! demo starts the runner with it; the hardware-in-the-loop tests start the runner and the arm.

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Lines a process wrote, shared between the thread that collects them and readers (the
/// demo's simulated arm keeps its log in one too).
#[derive(Debug, Clone, Default)]
pub(crate) struct Lines(Arc<Mutex<Vec<String>>>);

impl Lines {
    /// Appends `line`.
    pub(crate) fn push(&self, line: String) {
        if let Ok(mut l) = self.0.lock() {
            l.push(line);
        }
    }

    /// Collects the lines of `stream` on a thread of their own.
    fn collect(&self, stream: impl Read + Send + 'static) {
        let sink = self.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines().map_while(Result::ok) {
                sink.push(line);
            }
        });
    }

    fn all(&self) -> Vec<String> {
        self.0.lock().map(|l| l.clone()).unwrap_or_default()
    }

    /// The last `n` lines, joined by ` | `.
    pub(crate) fn tail(&self, n: usize) -> String {
        let l = self.all();
        l[l.len().saturating_sub(n)..].join(" | ")
    }
}

/// A child serving on a pty (see the module). Killed, by its own handle, when dropped.
#[derive(Debug)]
pub struct PtyChild {
    child: Child,
    /// The pty it serves on: what followed the ready prefix.
    pub path: String,
    out: Lines,
    err: Lines,
}

impl PtyChild {
    /// Starts `command` (stdin closed, stdout and stderr piped) and waits up to `timeout` for a
    /// stdout line starting with `ready`; what follows it is [`PtyChild::path`]. An error names
    /// the program and carries its last stderr lines when it exits or stays silent.
    pub fn start(
        command: &mut Command,
        ready: &str,
        timeout: Duration,
    ) -> Result<PtyChild, String> {
        let program = command.get_program().to_string_lossy().into_owned();
        let mut child = command
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot start {program}: {e}"))?;
        let (out, err) = (Lines::default(), Lines::default());
        if let Some(s) = child.stdout.take() {
            out.collect(s);
        }
        if let Some(s) = child.stderr.take() {
            err.collect(s);
        }
        let mut me = PtyChild { child, path: String::new(), out, err };
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Some(path) = me.lines().iter().find_map(|l| l.strip_prefix(ready)) {
                me.path = path.trim().to_string();
                return Ok(me);
            }
            if let Ok(Some(status)) = me.child.try_wait() {
                // Let the reader threads take the last lines.
                std::thread::sleep(Duration::from_millis(50));
                return Err(format!("{program} exited ({status}): {}", me.stderr_tail(5)));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Err(format!("{program} did not print `{ready}<path>`: {}", me.stderr_tail(5)))
    }

    /// Its stdout lines so far.
    pub fn lines(&self) -> Vec<String> {
        self.out.all()
    }

    /// Its last `n` stderr lines, joined by ` | `.
    pub fn stderr_tail(&self, n: usize) -> String {
        self.err.tail(n)
    }

    /// Waits up to `timeout` for a stdout line containing `needle`.
    pub fn wait_for_line(&self, needle: &str, timeout: Duration) -> Option<String> {
        let start = Instant::now();
        loop {
            if let Some(l) = self.lines().into_iter().find(|l| l.contains(needle)) {
                return Some(l);
            }
            if start.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for PtyChild {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
