//! diffpolicy-fuzz: every reader of files a user may get from a stranger, fed mutated real
//! inputs, on the stable toolchain (no nightly, so no libFuzzer/cargo-fuzz coverage feedback).
//!
//! Each target ([`targets`]) starts from real seeds (the shared fixtures, our own checkpoints,
//! configs and stores) and runs its reader on mutations of them ([`Mutator`]: bit flips,
//! interesting bytes and integers at random places, deleted, duplicated and random spans,
//! truncation; for text formats also token replacement with boundary values and line edits).
//! Every case must pass the same checks ([`fuzz`]):
//! - no panic (each case runs under `catch_unwind`, the panic's message is kept);
//! - no abort and no allocation driven by an unchecked length: the `diffpolicy-fuzz` binary's
//!   global allocator refuses any single allocation over [`ALLOCATION_CAP`] by aborting with a
//!   message, and the current input is on disk (`current`) for the parent to find;
//! - nothing past a time bound ([`FuzzOptions::slow_ms`] per case);
//! - a refused input gets an error that names the file (the target's label) or the field (a
//!   `backticked` name or a field path).
//!
//! `diffpolicy-fuzz TARGET --cases N --seconds S` runs one target; the test suite runs each for a
//! few seconds (`tests/short.rs`); docs/RELIABILITY.md has the long runs.
pub mod targets;

use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The largest single allocation the harness binary allows (bytes).
pub const ALLOCATION_CAP: usize = 1 << 30;

/// A reader under test.
pub trait Target {
    fn name(&self) -> &'static str;
    /// Whether the inputs are text (JSON, TOML), for the text mutations.
    fn text(&self) -> bool {
        false
    }
    /// The seeds the mutations start from.
    fn seeds(&self) -> &[Vec<u8>];
    /// Runs the reader on one input: Ok when it accepted it, Err(message) when it refused it.
    fn run(&mut self, input: &[u8], seed_index: usize) -> Result<(), String>;
    /// What a refusal's message must name: the file's name.
    fn label(&self) -> &str;
}

/// Structure-blind mutations of byte strings, seeded.
pub struct Mutator {
    rng: ChaCha8Rng,
}

const INTERESTING_BYTES: &[u8] = &[0, 1, 0x7f, 0x80, 0xfe, 0xff, b'\n', b'"', b'{', b'['];
const INTERESTING_INTS: &[u64] = &[0, 1, 0x7f, 0x80, 0xff, 0x7fff_ffff, 0x8000_0000, 0xffff_ffff, 0x7fff_ffff_ffff_ffff, u64::MAX, 1 << 40];
const INTERESTING_TOKENS: &[&str] = &[
    "-1", "0", "1", "1e999", "-1e999", "NaN", "18446744073709551616", "9223372036854775807", "4294967296", "null", "\"\"", "[]", "{}", "true", "\"x\"",
    "[0, 0]", "1.5", "\"\\u0000\"", "[[[[[[[[", "1e-999",
];

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// 1 to 4 stacked mutations of `seed`.
    pub fn mutate(&mut self, seed: &[u8], text: bool) -> Vec<u8> {
        let mut v = seed.to_vec();
        for _ in 0..self.rng.gen_range(1..=4) {
            self.one(&mut v, text);
        }
        v
    }

    fn pos(&mut self, v: &[u8]) -> usize {
        if v.is_empty() {
            0
        } else {
            self.rng.gen_range(0..v.len())
        }
    }

    fn span(&mut self, v: &[u8]) -> std::ops::Range<usize> {
        let a = self.pos(v);
        let max = (v.len() - a.min(v.len())).clamp(1, 64.max(v.len() / 16));
        let n = self.rng.gen_range(1..=max);
        a..(a + n).min(v.len())
    }

    fn one(&mut self, v: &mut Vec<u8>, text: bool) {
        let ops = if text { 10 } else { 8 };
        match self.rng.gen_range(0..ops) {
            0 if !v.is_empty() => {
                let p = self.pos(v);
                v[p] ^= 1 << self.rng.gen_range(0..8);
            }
            1 if !v.is_empty() => {
                let p = self.pos(v);
                v[p] = INTERESTING_BYTES[self.rng.gen_range(0..INTERESTING_BYTES.len())];
            }
            2 if v.len() >= 8 => {
                let p = self.rng.gen_range(0..=v.len() - 8);
                let x = INTERESTING_INTS[self.rng.gen_range(0..INTERESTING_INTS.len())];
                let w = if self.rng.gen_bool(0.5) { 4 } else { 8 };
                v[p..p + w].copy_from_slice(&x.to_le_bytes()[..w]);
            }
            3 if !v.is_empty() => {
                let r = self.span(v);
                v.drain(r);
            }
            4 if !v.is_empty() => {
                let r = self.span(v);
                let chunk = v[r].to_vec();
                let p = self.pos(v);
                v.splice(p..p, chunk);
            }
            5 if !v.is_empty() => {
                let p = self.pos(v);
                v.truncate(p);
            }
            6 => {
                let p = self.pos(v);
                let n = self.rng.gen_range(1..=8);
                let bytes: Vec<u8> = (0..n).map(|_| self.rng.gen()).collect();
                v.splice(p..p, bytes);
            }
            7 if !v.is_empty() => {
                // A random byte anywhere, random value.
                let p = self.pos(v);
                v[p] = self.rng.gen();
            }
            8 => self.replace_token(v),
            9 => {
                // Delete or duplicate a line.
                let lines: Vec<usize> = std::iter::once(0).chain(v.iter().enumerate().filter(|(_, &c)| c == b'\n').map(|(i, _)| i + 1)).collect();
                let i = self.rng.gen_range(0..lines.len());
                let (a, b) = (lines[i], lines.get(i + 1).copied().unwrap_or(v.len()));
                if self.rng.gen_bool(0.5) {
                    v.drain(a..b);
                } else {
                    let line = v[a..b].to_vec();
                    v.splice(b..b, line);
                }
            }
            _ => {}
        }
    }

    /// Replaces a token (a run of `[A-Za-z0-9._+-]`, or a quoted string) with a boundary value.
    fn replace_token(&mut self, v: &mut Vec<u8>) {
        let word = |c: u8| c.is_ascii_alphanumeric() || b"._+-".contains(&c);
        let p = self.pos(v);
        let Some(start) = (p..v.len()).find(|&i| word(v[i]) || v[i] == b'"') else { return };
        let end = if v[start] == b'"' {
            (start + 1..v.len()).find(|&i| v[i] == b'"').map_or(v.len(), |i| i + 1)
        } else {
            (start..v.len()).find(|&i| !word(v[i])).unwrap_or(v.len())
        };
        let tok = INTERESTING_TOKENS[self.rng.gen_range(0..INTERESTING_TOKENS.len())];
        v.splice(start..end, tok.bytes());
    }
}

/// How long and how hard to fuzz.
#[derive(Debug, Clone)]
pub struct FuzzOptions {
    /// Stop after this many cases…
    pub cases: u64,
    /// …or after this long, whichever comes first.
    pub duration: Duration,
    pub seed: u64,
    /// A case slower than this is reported.
    pub slow_ms: u64,
    /// Where `current` (the input being run) and the failing inputs are written.
    pub crash_dir: Option<PathBuf>,
}

/// What a run found.
#[derive(Debug, Default)]
pub struct Report {
    pub target: String,
    pub cases: u64,
    pub accepted: u64,
    pub refused: u64,
    /// Panics: (case, message).
    pub panics: Vec<(u64, String)>,
    /// Slow cases: (case, ms).
    pub slow: Vec<(u64, u64)>,
    /// Refusals whose message names neither the file nor a field: (case, message).
    pub unnamed: Vec<(u64, String)>,
    pub max_case_ms: u64,
    pub seconds: f64,
    /// One refusal message, as an example.
    pub example_error: String,
}

impl Report {
    /// Whether every case passed.
    pub fn ok(&self) -> bool {
        self.panics.is_empty() && self.slow.is_empty() && self.unnamed.is_empty()
    }

    /// One line of figures.
    pub fn summary(&self) -> String {
        format!(
            "{}: {} cases in {:.0} s ({} accepted, {} refused); panics {}, slow {}, unnamed errors {}; slowest case {} ms",
            self.target,
            self.cases,
            self.seconds,
            self.accepted,
            self.refused,
            self.panics.len(),
            self.slow.len(),
            self.unnamed.len(),
            self.max_case_ms
        )
    }
}

thread_local! {
    static PANIC_MESSAGE: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// Whether a refusal names the file (`label`) or a field (a `backticked` name, a dotted or
/// indexed path, or a quoted key).
pub fn names_something(msg: &str, label: &str) -> bool {
    (!label.is_empty() && msg.contains(label)) || msg.contains('`') || msg.contains("features[") || msg.contains('"')
}

/// Runs `f` with panic messages (and where they were raised) kept for [`run_case`] instead of
/// printed, then puts the previous panic hook back.
fn capturing_panics<T>(f: impl FnOnce() -> T) -> T {
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        let msg = info.payload().downcast_ref::<String>().cloned().or_else(|| info.payload().downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
        let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        PANIC_MESSAGE.with(|m| *m.borrow_mut() = Some(format!("{msg}{at}")));
    }));
    let out = f();
    std::panic::set_hook(previous);
    out
}

/// One case on seed `si`: the reader's verdict, or `Err(panic message)`, and its time in ms.
fn run_case(target: &mut dyn Target, input: &[u8], si: usize) -> (Result<Result<(), String>, String>, u64) {
    let c0 = Instant::now();
    let out = std::panic::catch_unwind(AssertUnwindSafe(|| target.run(input, si)));
    let ms = c0.elapsed().as_millis() as u64;
    (out.map_err(|_| PANIC_MESSAGE.with(|m| m.borrow_mut().take()).unwrap_or_default()), ms)
}

/// Runs one saved input (a `--crash-dir` file) as case `case` of a run would: on the seed
/// `case % seeds` (for a folder target, the file it replaces). Returns what happened, in words,
/// and the case's time in ms.
pub fn replay(target: &mut dyn Target, input: &[u8], case: u64) -> (String, u64) {
    let si = (case as usize) % target.seeds().len().max(1);
    let (out, ms) = capturing_panics(|| run_case(target, input, si));
    let what = match out {
        Ok(Ok(())) => format!("accepted (seed {si})"),
        Ok(Err(msg)) => format!("refused (seed {si}): {msg}"),
        Err(panic) => format!("PANIC (seed {si}): {panic}"),
    };
    (what, ms)
}

/// Runs `target` on mutations of its seeds.
pub fn fuzz(target: &mut dyn Target, opts: &FuzzOptions) -> Report {
    // Panic messages go to the report, not the terminal.
    capturing_panics(|| fuzz_cases(target, opts))
}

fn fuzz_cases(target: &mut dyn Target, opts: &FuzzOptions) -> Report {
    let mut m = Mutator::new(opts.seed);
    let mut r = Report { target: target.name().to_string(), ..Default::default() };
    let t0 = Instant::now();
    let n_seeds = target.seeds().len().max(1);
    let text = target.text();
    let label = target.label().to_string();
    if let Some(d) = &opts.crash_dir {
        let _ = std::fs::create_dir_all(d);
    }
    while r.cases < opts.cases && t0.elapsed() < opts.duration {
        let si = (r.cases as usize) % n_seeds;
        let input = match target.seeds().get(si) {
            Some(seed) => m.mutate(seed, text),
            None => Vec::new(),
        };
        if let Some(d) = &opts.crash_dir {
            let _ = std::fs::write(d.join("current"), &input);
        }
        let (out, ms) = run_case(target, &input, si);
        r.max_case_ms = r.max_case_ms.max(ms);
        let case = r.cases;
        r.cases += 1;
        let save = |what: &str| {
            if let Some(d) = &opts.crash_dir {
                let _ = std::fs::write(d.join(format!("{what}-{case}")), &input);
            }
        };
        if ms > opts.slow_ms {
            r.slow.push((case, ms));
            save("slow");
        }
        match out {
            Ok(Ok(())) => r.accepted += 1,
            Ok(Err(msg)) => {
                r.refused += 1;
                if r.example_error.is_empty() {
                    r.example_error = msg.chars().take(300).collect();
                }
                if !names_something(&msg, &label) {
                    r.unnamed.push((case, msg.chars().take(300).collect()));
                    save("unnamed");
                }
            }
            Err(msg) => {
                r.panics.push((case, msg));
                save("panic");
            }
        }
    }
    r.seconds = t0.elapsed().as_secs_f64();
    r
}
