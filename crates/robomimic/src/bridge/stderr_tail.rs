//! The last bytes a worker wrote to its stderr, kept by a thread in a bounded ring buffer so that
//! errors can quote them.

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Bytes of stderr kept per worker.
pub const STDERR_RING_BYTES: usize = 64 * 1024;

/// Lines of stderr quoted in an error.
pub const STDERR_TAIL_LINES: usize = 30;

/// A shared, bounded copy of a stream's last bytes.
#[derive(Clone, Default)]
pub struct StderrTail {
    ring: Arc<Mutex<VecDeque<u8>>>,
}

impl StderrTail {
    fn lock(&self) -> MutexGuard<'_, VecDeque<u8>> {
        // A panic elsewhere while holding the lock leaves bytes that are still fine to show.
        self.ring
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn push(&self, bytes: &[u8]) {
        let mut ring = self.lock();
        ring.extend(bytes);
        let excess = ring.len().saturating_sub(STDERR_RING_BYTES);
        ring.drain(..excess);
    }

    /// The last `lines` lines (lossy UTF-8).
    pub fn tail(&self, lines: usize) -> String {
        let bytes: Vec<u8> = self.lock().iter().copied().collect();
        let text = String::from_utf8_lossy(&bytes);
        let all: Vec<&str> = text.lines().collect();
        all[all.len().saturating_sub(lines)..].join("\n")
    }

    /// Starts the thread that copies `stream` into the ring (and to our stderr when `echo`),
    /// until the stream ends.
    pub fn spawn_reader(
        &self,
        mut stream: impl Read + Send + 'static,
        echo: bool,
        name: String,
    ) -> std::io::Result<JoinHandle<()>> {
        let tail = self.clone();
        std::thread::Builder::new().name(name).spawn(move || {
            let mut buf = [0u8; 4096];
            loop {
                match stream.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => {
                        let chunk = buf.get(..n).unwrap_or(&[]);
                        tail.push(chunk);
                        if echo {
                            // Echoing is best effort: our own stderr failing is no reason to stop.
                            let _ = std::io::stderr().write_all(chunk);
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(_) => break,
                }
            }
        })
    }
}

/// Waits up to `timeout` for `handle`'s thread to end (it ends when the child closes stderr).
pub fn wait_finished(handle: &JoinHandle<()>, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while !handle.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_last_bytes_and_lines() {
        let tail = StderrTail::default();
        for i in 0..20_000 {
            tail.push(format!("line {i}\n").as_bytes());
        }
        assert!(tail.lock().len() <= STDERR_RING_BYTES);
        assert_eq!(tail.tail(2), "line 19998\nline 19999");
    }

    #[test]
    fn reader_thread_copies_a_stream() {
        let tail = StderrTail::default();
        let handle = tail
            .spawn_reader(&b"a\nb\nc\n"[..], false, "test".into())
            .unwrap();
        handle.join().unwrap();
        assert_eq!(tail.tail(2), "b\nc");
    }
}
