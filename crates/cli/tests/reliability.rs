//! Training that survives being killed, a full disk, a read-only folder and a second trainer,
//! end to end through the CLI (issue #27, section 3; docs/RELIABILITY.md):
//! - SIGKILL at random moments (seeded; a checkpoint is written every step, so kills land in
//!   writes too), `--resume` each time: the final checkpoint (weights, EMA, optimizer moments,
//!   loop state) equals an uninterrupted run's bit for bit. `DIFFPOLICY_KILLS` sets how many
//!   kills (3 here; `scripts/kill-resume.sh` runs 20);
//! - a tmpfs too small for the next checkpoint: the run stops with an error naming the file and
//!   the cause, the previous checkpoint still loads and no temporary file is left; the same for
//!   a folder remounted read-only;
//! - a second trainer on the same `--out` is refused, naming the folder.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use diffpolicy::policy::checkpoint::Checkpoint;

fn diffpolicy() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_diffpolicy"));
    c.env_remove("WORLD_SIZE").env_remove("RANK");
    c
}

fn sets(steps: usize) -> Vec<String> {
    [
        format!("train.steps={steps}"),
        "train.checkpoint_every=1".into(),
        "train.log_every=5".into(),
        "train.threads=1".into(),
        "train.eval_every=0".into(),
        "train.batch_size=8".into(),
        "task.n_demos=12".into(),
        "policy.unet.down_dims=[16, 32]".into(),
        "policy.unet.diffusion_step_embed_dim=16".into(),
    ]
    .to_vec()
}

fn train(out: &Path, sets: &[String], resume: bool) -> Command {
    let mut c = diffpolicy();
    c.args(["train", "--preset", "obstacle-tiny", "--out"]).arg(out);
    for s in sets {
        c.arg("--set").arg(s);
    }
    if resume {
        c.arg("--resume");
    }
    c
}

fn log(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn latest(run: &Path) -> PathBuf {
    run.join("checkpoints").join("latest.safetensors")
}

/// Every tensor of two checkpoints equal, bit for bit, and the same keys.
fn assert_identical(a: &Path, b: &Path) {
    let (a, b) = (Checkpoint::load(a).unwrap(), Checkpoint::load(b).unwrap());
    assert_eq!(a.tensors.keys().collect::<Vec<_>>(), b.tensors.keys().collect::<Vec<_>>());
    for (k, t) in &a.tensors {
        assert!(t.equal(&b.tensors[k]), "tensor {k} differs after the kills");
    }
}

/// The temporaries of interrupted writes left in a run's folders.
fn temporaries(run: &Path) -> Vec<String> {
    [run.to_path_buf(), run.join("checkpoints")]
        .iter()
        .flat_map(|d| std::fs::read_dir(d).into_iter().flatten().flatten())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp."))
        .collect()
}

/// SplitMix64, for the kill times.
fn next(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[test]
fn killed_anywhere_then_resumed_equals_the_uninterrupted_run() {
    let kills: usize = std::env::var("DIFFPOLICY_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    let steps = 100 * (kills + 1);
    let dir = tempfile::tempdir().unwrap();
    // The start-up time (a 2-step run) and the time per step (the uninterrupted run), so that
    // the kills land anywhere from the start to the end of what is left of the run.
    let t0 = Instant::now();
    let out = train(&dir.path().join("startup"), &sets(2), false).output().unwrap();
    assert!(out.status.success(), "{}", log(&out));
    let startup = t0.elapsed();
    let straight = dir.path().join("straight");
    let t0 = Instant::now();
    let out = train(&straight, &sets(steps), false).output().unwrap();
    assert!(out.status.success(), "{}", log(&out));
    let per_step = t0.elapsed().saturating_sub(startup) / steps as u32;
    let step_of = |run: &Path| -> usize {
        Checkpoint::load(&latest(run)).ok().and_then(|ck| diffpolicy::train::saved::read_header(&ck, &latest(run)).ok()).map_or(0, |(_, s)| s.step)
    };

    let killed = dir.path().join("killed");
    let mut rng = 27u64;
    let mut landed = 0;
    for k in 0..kills {
        let mut child = train(&killed, &sets(steps), true).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        // Somewhere in the run: every fourth kill in start-up (libtorch loading, the lock, the
        // config write), the others once the run's own checkpoints reach a random step of what
        // is left, plus a random fraction of a step (checkpoints are written every step, so
        // these land inside writes too). Progress is watched rather than predicted from a
        // timing, which a loaded machine makes wrong.
        let at = if next(&mut rng) % 4 == 0 {
            let at = Duration::from_millis(100 + next(&mut rng) % 500);
            std::thread::sleep(at);
            format!("{at:?} after the start")
        } else {
            let from = step_of(&killed);
            let target = from + 1 + (next(&mut rng) as usize) % ((steps - from) * 9 / 10).max(1);
            while step_of(&killed) < target && child.try_wait().unwrap().is_none() {
                std::thread::sleep(Duration::from_millis(5));
            }
            let extra = Duration::from_micros(next(&mut rng) % (per_step.as_micros() as u64).max(1));
            std::thread::sleep(extra);
            format!("step {target} + {extra:?}")
        };
        let finished = child.try_wait().unwrap().is_some();
        let _ = child.kill();
        let _ = child.wait();
        if !finished {
            landed += 1;
        }
        println!("kill {k} at {at}: checkpoint at step {} of {steps}{}", step_of(&killed), if finished { " (the run had ended)" } else { "" });
    }
    let out = train(&killed, &sets(steps), true).output().unwrap();
    assert!(out.status.success(), "the final resume: {}", log(&out));
    println!("{landed} of {kills} kills landed mid-run");
    assert!(landed > 0, "no kill landed before the run ended");
    assert_identical(&latest(&straight), &latest(&killed));
    assert!(temporaries(&killed).is_empty(), "left behind: {:?}", temporaries(&killed));
}

#[test]
fn a_second_trainer_on_the_same_out_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut first = train(&run, &sets(100_000), false).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    // Wait for the first to hold its lock (its first checkpoint shows it is training).
    let t0 = Instant::now();
    while !latest(&run).exists() && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(latest(&run).exists(), "the first trainer did not start");
    let config_before = std::fs::read(run.join("config.toml")).unwrap();
    let mut other = sets(10);
    other.push("train.lr=0.5".into());
    let out = train(&run, &other, false).output().unwrap();
    let _ = first.kill();
    let _ = first.wait();
    assert!(!out.status.success(), "the second trainer ran");
    assert!(log(&out).contains("in use by another training run") && log(&out).contains(&run.display().to_string()), "{}", log(&out));
    assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), config_before, "the refused trainer rewrote config.toml");
    // Once the first is gone (killed), the folder is free again: --resume goes on.
    let out = train(&run, &sets(3), true).output().unwrap();
    assert!(!log(&out).contains("in use"), "{}", log(&out));
}

/// Mounts a tmpfs of `bytes` at `at` (as root; else in a user namespace is not possible for the
/// child processes, so the test says it cannot run here). Returns false when mounting fails.
fn mount_tmpfs(at: &Path, bytes: u64) -> bool {
    std::fs::create_dir_all(at).unwrap();
    Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"]).arg(at).status().is_ok_and(|s| s.success())
}

struct Unmount(PathBuf);

impl Drop for Unmount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_or_a_read_only_folder_keeps_the_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    // The size of one checkpoint of this run.
    let probe = dir.path().join("probe");
    let out = train(&probe, &sets(2), false).output().unwrap();
    assert!(out.status.success(), "{}", log(&out));
    let ck_bytes = std::fs::metadata(latest(&probe)).unwrap().len();

    // Room for the run's small files and one checkpoint, not for the temporary of the next.
    let mnt = dir.path().join("small");
    if !mount_tmpfs(&mnt, ck_bytes + ck_bytes / 2) {
        eprintln!("SKIPPED: cannot mount a tmpfs here (needs root); docs/RELIABILITY.md has the figures");
        return;
    }
    let _guard = Unmount(mnt.clone());
    let run = mnt.join("run");
    let out = train(&run, &sets(20), false).output().unwrap();
    let msg = log(&out);
    assert!(!out.status.success(), "the run cannot fit: {msg}");
    assert!(msg.contains("No space left on device") && msg.contains(&run.display().to_string()), "{msg}");
    let ck = Checkpoint::load(&latest(&run)).expect("the previous checkpoint still loads");
    let (_, state) = diffpolicy::train::saved::read_header(&ck, &latest(&run)).unwrap();
    assert!(state.step >= 1, "a checkpoint was written before the disk filled");
    assert!(temporaries(&run).is_empty(), "left behind: {:?}", temporaries(&run));
    println!("disk full: stopped with the checkpoint of step {} kept:\n{msg}", state.step);

    // Read-only: the same folder remounted; a resume fails clearly and loses nothing.
    let before = std::fs::read(latest(&run)).unwrap();
    assert!(Command::new("mount").args(["-o", "remount,ro"]).arg(&mnt).status().unwrap().success());
    let out = train(&run, &sets(20), true).output().unwrap();
    let msg = log(&out);
    assert!(!out.status.success(), "{msg}");
    assert!(msg.contains("Read-only file system"), "{msg}");
    assert_eq!(std::fs::read(latest(&run)).unwrap(), before, "the checkpoint changed");
}
