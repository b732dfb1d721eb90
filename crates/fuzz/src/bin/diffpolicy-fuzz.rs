//! `diffpolicy-fuzz TARGET [--cases N] [--seconds S] [--seed K] [--slow-ms MS] [--crash-dir DIR]`:
//! fuzzes one reader (`diffpolicy-fuzz list` names them) and prints one line of figures; exits 1
//! when a case failed. `diffpolicy-fuzz TARGET --replay FILE CASE` runs one saved input (a
//! crash-dir file named KIND-CASE) as that case of the run did. The global allocator here aborts, naming the size, on any single
//! allocation over `ALLOCATION_CAP` (an allocation sized by a length read from the file and
//! never checked); `--crash-dir` then holds the input as `current`.
use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::time::Duration;

use diffpolicy_fuzz::{fuzz, targets, FuzzOptions, ALLOCATION_CAP};

struct Capped;

unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > ALLOCATION_CAP {
            // No allocation here: write the message with a stack buffer and abort.
            let mut buf = [0u8; 128];
            let mut w = std::io::Cursor::new(&mut buf[..]);
            let _ = write!(w, "diffpolicy-fuzz: memory cap: an allocation of {} bytes\n", layout.size());
            let n = w.position() as usize;
            let _ = std::io::stderr().write_all(&buf[..n]);
            std::process::abort();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > ALLOCATION_CAP {
            let _ = std::io::stderr().write_all(b"diffpolicy-fuzz: memory cap: a reallocation over the cap\n");
            std::process::abort();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Capped = Capped;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(name) = args.first() else {
        anyhow::bail!("usage: diffpolicy-fuzz TARGET [--cases N] [--seconds S] [--seed K] [--slow-ms MS] [--crash-dir DIR]; targets: {}", targets::NAMES.join(", "));
    };
    if name == "list" {
        println!("{}", targets::NAMES.join("\n"));
        return Ok(());
    }
    if args.get(1).map(String::as_str) == Some("--replay") {
        // diffpolicy-fuzz TARGET --replay FILE CASE: one saved input, as case CASE of a run.
        let (Some(file), Some(case)) = (args.get(2), args.get(3)) else { anyhow::bail!("usage: diffpolicy-fuzz TARGET --replay FILE CASE") };
        let input = std::fs::read(file).map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
        let case: u64 = case.parse().map_err(|_| anyhow::anyhow!("CASE {case}: not a whole number"))?;
        let mut target = targets::make(name)?;
        let (what, ms) = diffpolicy_fuzz::replay(target.as_mut(), &input, case);
        println!("{what} ({ms} ms)");
        return Ok(());
    }
    let mut opts = FuzzOptions { cases: 100_000, duration: Duration::from_secs(1800), seed: 0, slow_ms: 2000, crash_dir: None };
    let mut it = args[1..].iter();
    while let Some(flag) = it.next() {
        let value = it.next().ok_or_else(|| anyhow::anyhow!("{flag} needs a value"))?;
        let num = |v: &str| v.parse::<u64>().map_err(|_| anyhow::anyhow!("{flag} {v}: not a whole number"));
        match flag.as_str() {
            "--cases" => opts.cases = num(value)?,
            "--seconds" => opts.duration = Duration::from_secs(num(value)?),
            "--seed" => opts.seed = num(value)?,
            "--slow-ms" => opts.slow_ms = num(value)?,
            "--crash-dir" => opts.crash_dir = Some(value.into()),
            other => anyhow::bail!("unknown flag {other}"),
        }
    }
    let mut target = targets::make(name)?;
    let report = fuzz(target.as_mut(), &opts);
    println!("{}", report.summary());
    println!("example refusal: {}", report.example_error);
    for (case, msg) in report.panics.iter().take(5) {
        println!("PANIC case {case}: {msg}");
    }
    for (case, ms) in report.slow.iter().take(5) {
        println!("SLOW case {case}: {ms} ms");
    }
    for (case, msg) in report.unnamed.iter().take(5) {
        println!("UNNAMED case {case}: {msg}");
    }
    std::process::exit(if report.ok() { 0 } else { 1 });
}
