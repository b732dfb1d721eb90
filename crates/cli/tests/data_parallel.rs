//! Data-parallel training on c10d (Gloo over loopback), end to end through the CLI:
//! - `train --nproc-per-node 2` with batch B gives the weights, EMA and optimizer state of one
//!   process with batch 2B, to float round-off, for the U-Net diffusion policy and for the image
//!   policy (random crop, colour jitter), and differs clearly from one process with batch B;
//! - a rank killed (SIGKILL) or stopped (SIGSTOP) mid-run makes the other exit with an error
//!   naming c10d within the timeout, and `--resume` continues exactly, bit for bit, as the
//!   uninterrupted 2-rank run.
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use diffpolicy::policy::checkpoint::Checkpoint;

/// A scratch folder for one test, removed when the test ends (pass or fail): the runs in it
/// weigh ~0.5 GB.
fn scratch(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("diffpolicy-dp-{name}-")).tempdir().unwrap()
}

fn diffpolicy() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_diffpolicy"));
    c.env_remove("WORLD_SIZE").env_remove("RANK").env_remove("MASTER_PORT").env("DIFFPOLICY_DIST_TIMEOUT_S", "60");
    c
}

fn train_args(preset: &str, sets: &[String], out: &Path) -> Vec<String> {
    let mut a = vec!["train".to_string(), "--preset".into(), preset.into(), "--out".into(), out.display().to_string()];
    for s in sets {
        a.push("--set".into());
        a.push(s.clone());
    }
    a
}

fn ok(out: Output, what: &str) -> Output {
    assert!(out.status.success(), "{what} failed: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

/// `preset` with `sets` and `train.batch_size=batch`, in one process (`nproc` = None) or in
/// `nproc` local ranks.
fn run(preset: &str, sets: &[String], batch: usize, nproc: Option<usize>, out: &Path) {
    let mut sets = sets.to_vec();
    sets.push(format!("train.batch_size={batch}"));
    let mut cmd = diffpolicy();
    cmd.args(train_args(preset, &sets, out));
    if let Some(n) = nproc {
        cmd.arg("--nproc-per-node").arg(n.to_string());
    }
    ok(cmd.output().unwrap(), &format!("{preset} batch {batch} nproc {nproc:?}"));
}

fn latest(run: &Path) -> PathBuf {
    run.join("checkpoints").join("latest.safetensors")
}

/// The largest |a − b| over every tensor of two checkpoints (which must hold the same keys).
fn max_diff(a: &Path, b: &Path) -> f64 {
    let (a, b) = (Checkpoint::load(a).unwrap(), Checkpoint::load(b).unwrap());
    assert_eq!(a.tensors.keys().collect::<Vec<_>>(), b.tensors.keys().collect::<Vec<_>>());
    a.tensors
        .iter()
        .map(|(k, t)| (t.to_kind(tch::Kind::Double) - b.tensors[k].to_kind(tch::Kind::Double)).abs().max().double_value(&[]))
        .fold(0.0, f64::max)
}

fn lowdim_sets(steps: usize) -> Vec<String> {
    [
        format!("train.steps={steps}"),
        "train.checkpoint_every=10".into(),
        "train.log_every=5".into(),
        "train.threads=1".into(),
        "train.eval_every=0".into(),
        "task.n_demos=12".into(),
        "policy.unet.down_dims=[16, 32]".into(),
        "policy.unet.diffusion_step_embed_dim=16".into(),
    ]
    .to_vec()
}

#[test]
fn two_ranks_step_as_one_process_with_twice_the_batch() {
    let scratch_dir = scratch("equal");
    let dir = scratch_dir.path();
    let sets = lowdim_sets(30);
    let (two, one_2b, one_b) = (dir.join("2x8"), dir.join("1x16"), dir.join("1x8"));
    run("obstacle-tiny", &sets, 8, Some(2), &two);
    run("obstacle-tiny", &sets, 16, None, &one_2b);
    run("obstacle-tiny", &sets, 8, None, &one_b);
    let same = max_diff(&latest(&two), &latest(&one_2b));
    let other = max_diff(&latest(&two), &latest(&one_b));
    println!("U-Net, 30 steps: |2 ranks × 8 − 1 × 16| = {same:.3e}; |2 ranks × 8 − 1 × 8| = {other:.3e}");
    assert!(same < 1e-4, "2 ranks × batch 8 differ from 1 process × batch 16 by {same}");
    assert!(other > 1e-3, "the comparison must be able to fail: 1 × 8 differs by only {other}");
    // Only rank 0 wrote the run's files: one metrics log, with the averaged loss.
    let log = |p: &Path| std::fs::read_to_string(p.join("metrics.jsonl")).unwrap().lines().count();
    assert_eq!(log(&two), log(&one_2b));
}

#[test]
fn an_image_policy_with_crop_and_colour_jitter_steps_as_one_process() {
    let zarr = diffpolicy::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    assert!(zarr.is_dir(), "{} is missing", zarr.display());
    let scratch_dir = scratch("image");
    let dir = scratch_dir.path();
    let sets: Vec<String> = [
        format!("task.dataset=\"{}\"", zarr.display()),
        "train.steps=3".into(),
        "train.checkpoint_every=3".into(),
        "train.log_every=1".into(),
        "train.threads=1".into(),
        "train.eval_every=0".into(),
        "train.lr_warmup_steps=1".into(),
        "train.max_train_episodes=3".into(),
        "policy.unet.down_dims=[16, 32]".into(),
        "policy.unet.diffusion_step_embed_dim=16".into(),
        "policy.image.color_jitter={brightness = 0.3, contrast = 0.3, saturation = 0.5, hue = 0.05}".into(),
        // Adam's first steps move each weight by about ±lr whatever its gradient's size, so a
        // gradient that cancels to nearly 0 over the batch turns the round-off of its sum (summed
        // in another order over two shards) into a step of up to lr: with eps = 1e-8, 0.15% of
        // the last ResNet stage's weights differ by up to 1.8e-4 after 3 steps (docs/DISTRIBUTED.md).
        // A larger eps keeps those updates proportional to the gradient, so round-off stays round-off.
        "train.eps=1e-3".into(),
    ]
    .to_vec();
    let (two, one_2b, one_b) = (dir.join("2x2"), dir.join("1x4"), dir.join("1x2"));
    run("pusht-image-cpu", &sets, 2, Some(2), &two);
    run("pusht-image-cpu", &sets, 4, None, &one_2b);
    run("pusht-image-cpu", &sets, 2, None, &one_b);
    let same = max_diff(&latest(&two), &latest(&one_2b));
    let other = max_diff(&latest(&two), &latest(&one_b));
    println!("image policy, 3 steps: |2 ranks × 2 − 1 × 4| = {same:.3e}; |2 ranks × 2 − 1 × 2| = {other:.3e}");
    assert!(same < 1e-4, "2 ranks × batch 2 differ from 1 process × batch 4 by {same}");
    assert!(other > 1e-3, "the comparison must be able to fail: 1 × 2 differs by only {other}");
}

/// Rank `rank` of 2 at `port`, started directly with torchrun's variables.
fn rank(args: &[String], rank: usize, port: u16, timeout_s: u64) -> Child {
    diffpolicy()
        .args(args)
        .env("WORLD_SIZE", "2")
        .env("RANK", rank.to_string())
        .env("MASTER_ADDR", "127.0.0.1")
        .env("MASTER_PORT", port.to_string())
        .env("DIFFPOLICY_DIST_TIMEOUT_S", timeout_s.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for `child` at most `limit`; returns its output and the time it took.
fn wait_at_most(mut child: Child, limit: Duration) -> (Output, Duration) {
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("the surviving rank did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    (child.wait_with_output().unwrap(), t0.elapsed())
}

/// Kills (or stops) rank 1 once the first checkpoint exists; checks that rank 0 fails with a
/// c10d error within `limit`.
fn interrupt(args: &[String], out: &Path, signal: &str, timeout_s: u64, limit: Duration) {
    let port = diffpolicy::distributed::free_loopback_port().unwrap();
    let r0 = rank(args, 0, port, timeout_s);
    let mut r1 = rank(args, 1, port, timeout_s);
    let t0 = Instant::now();
    while !latest(out).exists() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint appeared");
        std::thread::sleep(Duration::from_millis(5));
    }
    let status = Command::new("kill").arg(format!("-{signal}")).arg(r1.id().to_string()).status().unwrap();
    assert!(status.success());
    let (o0, took) = wait_at_most(r0, limit);
    let _ = r1.kill();
    let _ = r1.wait();
    let err = String::from_utf8_lossy(&o0.stderr);
    assert!(!o0.status.success(), "rank 0 went on after rank 1 got SIG{signal}");
    assert!(err.contains("c10d") && err.contains("rank 0 of 2"), "rank 0's error should name c10d and the rank: {err}");
    println!("SIG{signal} to rank 1: rank 0 stopped after {took:.1?} with: {}", err.trim().lines().last().unwrap_or(""));
}

#[test]
fn a_killed_or_stopped_rank_stops_the_other_and_resume_is_exact() {
    let scratch_dir = scratch("kill");
    let dir = scratch_dir.path();
    let mut sets = lowdim_sets(400);
    sets.push("train.checkpoint_every=40".into());
    sets.push("train.batch_size=8".into());
    let straight = dir.join("straight");
    let mut cmd = diffpolicy();
    ok(cmd.args(train_args("obstacle-tiny", &sets, &straight)).args(["--nproc-per-node", "2"]).output().unwrap(), "uninterrupted 2-rank run");

    // SIGKILL: the peer's connection closes, so rank 0 fails at its next collective.
    let killed = dir.join("killed");
    interrupt(&train_args("obstacle-tiny", &sets, &killed), &killed, "KILL", 60, Duration::from_secs(60));
    let (_, state) = diffpolicy::train::saved::read_header(&Checkpoint::load(&latest(&killed)).unwrap(), &latest(&killed)).unwrap();
    assert!(state.step > 0 && state.step < 400, "the kill came mid-run (checkpoint at step {})", state.step);
    let mut resume = train_args("obstacle-tiny", &sets, &killed);
    resume.push("--resume".into());
    ok(diffpolicy().args(&resume).args(["--nproc-per-node", "2"]).output().unwrap(), "resumed 2-rank run");
    assert_eq!(max_diff(&latest(&straight), &latest(&killed)), 0.0, "the resumed run must equal the uninterrupted one bit for bit");

    // SIGSTOP: the peer hangs with its connections open; the collective's timeout (3 s) ends it.
    let stopped = dir.join("stopped");
    interrupt(&train_args("obstacle-tiny", &sets, &stopped), &stopped, "STOP", 3, Duration::from_secs(45));
}
