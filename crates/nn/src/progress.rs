//! Progress of long work (training steps, evaluation steps, frames, episodes), for a person at a
//! terminal and for a log file alike.
//!
//! On a terminal this is an [`indicatif`] bar on stderr. Without one (CI, `nohup`, `> log`)
//! indicatif draws nothing at all, so a long command would stay silent until it ends; there the
//! same calls print a plain line to stderr instead: at the start, then at most every
//! [`plain_interval`] (30 s by default, `DIFFPOLICY_PROGRESS_SECS` to change it; 0 prints every
//! update), and at the end. Lines given to [`Progress::println`] are printed in both modes
//! (indicatif drops them when it is hidden).
use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// How often the plain (no terminal) mode prints a line: `DIFFPOLICY_PROGRESS_SECS` seconds, or
/// 30 s when unset or unreadable.
pub fn plain_interval() -> Duration {
    std::env::var("DIFFPOLICY_PROGRESS_SECS")
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map(Duration::from_secs_f64)
        .unwrap_or(Duration::from_secs(30))
}

/// Whether progress is drawn as a bar (stderr is a terminal) or printed as plain lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Nothing is shown (the caller asked for quiet).
    Hidden,
    /// An indicatif bar on the terminal.
    Bar,
    /// Plain lines on stderr, every `interval`.
    Plain { interval: Duration },
}

impl Mode {
    /// `Hidden` when `quiet`, else `Bar` on a terminal and `Plain` without one.
    pub fn detect(quiet: bool) -> Self {
        if quiet {
            Mode::Hidden
        } else if std::io::stderr().is_terminal() {
            Mode::Bar
        } else {
            Mode::Plain { interval: plain_interval() }
        }
    }
}

struct Plain {
    interval: Duration,
    start: Instant,
    last: Option<Instant>,
    pos: u64,
    len: u64,
    msg: String,
}

/// A progress display of `pos` out of `len` `unit`s under a `prefix` (see the module docs).
pub struct Progress {
    bar: ProgressBar,
    prefix: String,
    unit: &'static str,
    plain: Option<Mutex<Plain>>,
}

impl Progress {
    /// A display for `len` `unit`s (for example "steps", "env steps", "frames"), shown as
    /// [`Mode::detect`] says.
    pub fn new(len: u64, prefix: impl Into<String>, unit: &'static str, quiet: bool) -> Self {
        Self::with_mode(len, prefix, unit, Mode::detect(quiet))
    }

    /// As [`Progress::new`], in the given mode.
    pub fn with_mode(len: u64, prefix: impl Into<String>, unit: &'static str, mode: Mode) -> Self {
        let prefix = prefix.into();
        let (bar, plain) = match mode {
            Mode::Hidden => (ProgressBar::hidden(), None),
            Mode::Plain { interval } => (
                ProgressBar::hidden(),
                Some(Mutex::new(Plain { interval, start: Instant::now(), last: None, pos: 0, len, msg: String::new() })),
            ),
            Mode::Bar => {
                let bar = ProgressBar::new(len);
                let template = format!("{{prefix}} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} {unit} (eta {{eta}})  {{msg}}");
                bar.set_style(ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar()));
                bar.set_prefix(prefix.clone());
                (bar, None)
            }
        };
        Self { bar, prefix, unit, plain }
    }

    /// Moves to `pos`.
    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        self.update(|p| p.pos = pos, false);
    }

    /// Moves on by `n`.
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.update(|p| p.pos += n, false);
    }

    /// Sets the total.
    pub fn set_length(&self, len: u64) {
        self.bar.set_length(len);
        self.update(|p| p.len = len, false);
    }

    /// The message shown after the counts (the latest loss, say).
    pub fn set_message(&self, msg: impl Into<String>) {
        let msg = msg.into();
        self.update(|p| p.msg.clone_from(&msg), false);
        self.bar.set_message(msg);
    }

    /// Prints `line` above the bar, or as a line of its own without a terminal.
    pub fn println(&self, line: impl AsRef<str>) {
        if self.plain.is_some() {
            eprintln!("{}", line.as_ref());
        } else {
            self.bar.println(line.as_ref());
        }
    }

    /// Clears the bar, or prints the closing plain line.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
        self.update(|_| {}, true);
    }

    fn update(&self, f: impl FnOnce(&mut Plain), force: bool) {
        let Some(plain) = &self.plain else { return };
        let mut p = plain.lock().unwrap_or_else(|e| e.into_inner());
        f(&mut p);
        let now = Instant::now();
        if force || p.last.is_none_or(|t| now.duration_since(t) >= p.interval) {
            p.last = Some(now);
            let line = plain_line(&self.prefix, self.unit, p.pos, p.len, now.duration_since(p.start), &p.msg);
            let _ = writeln!(std::io::stderr().lock(), "{line}");
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// One plain progress line: `train Diffusion: 1200/2500 steps (48%), 00:02:10 elapsed, eta 00:02:20  loss 0.0412`.
pub fn plain_line(prefix: &str, unit: &str, pos: u64, len: u64, elapsed: Duration, msg: &str) -> String {
    let mut s = format!("{prefix}: {pos}/{len} {unit}");
    if len > 0 {
        s += &format!(" ({:.0}%)", 100.0 * pos.min(len) as f64 / len as f64);
    }
    s += &format!(", {} elapsed", hms(elapsed));
    if pos > 0 && len > pos {
        let eta = elapsed.mul_f64((len - pos) as f64 / pos as f64);
        s += &format!(", eta {}", hms(eta));
    }
    if !msg.is_empty() {
        s += "  ";
        s += msg;
    }
    s
}

fn hms(d: Duration) -> String {
    let s = d.as_secs();
    format!("{:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_line_reads_as_a_log_line() {
        let l = plain_line("train Diffusion", "steps", 1200, 2500, Duration::from_secs(130), "loss 0.0412");
        assert_eq!(l, "train Diffusion: 1200/2500 steps (48%), 00:02:10 elapsed, eta 00:02:20  loss 0.0412");
        assert_eq!(plain_line("eval", "env steps", 0, 300, Duration::ZERO, ""), "eval: 0/300 env steps (0%), 00:00:00 elapsed");
        assert_eq!(plain_line("demos", "episodes", 5, 5, Duration::from_secs(3661), ""), "demos: 5/5 episodes (100%), 01:01:01 elapsed");
    }

    #[test]
    fn plain_mode_rate_limits_and_always_closes() {
        let p = Progress::with_mode(100, "t", "steps", Mode::Plain { interval: Duration::from_secs(3600) });
        for _ in 0..100 {
            p.inc(1);
        }
        let plain = p.plain.as_ref().unwrap().lock().unwrap();
        assert_eq!(plain.pos, 100);
        let first = plain.last.unwrap();
        drop(plain);
        p.finish();
        assert!(p.plain.as_ref().unwrap().lock().unwrap().last.unwrap() > first, "finish prints a closing line");
    }

    #[test]
    fn quiet_is_hidden() {
        assert_eq!(Mode::detect(true), Mode::Hidden);
        assert!(Progress::new(3, "x", "steps", true).plain.is_none());
    }
}
