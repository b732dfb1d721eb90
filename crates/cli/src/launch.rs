//! `diffpolicy train --nproc-per-node N`: starts N ranks of this same command on this machine,
//! as `torchrun --standalone --nproc-per-node N` would: each child gets RANK, WORLD_SIZE,
//! LOCAL_RANK, LOCAL_WORLD_SIZE, MASTER_ADDR=127.0.0.1 and a free MASTER_PORT, and the command
//! line without the flag. When a rank fails, the others are stopped (they also fail on their
//! own within the c10d timeout, as their peer's connection closes), and the launch reports which
//! rank failed first and how.
use std::ffi::OsString;
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

use anyhow::Context;
use diffpolicy::distributed::{free_loopback_port, LaunchEnv};

/// How long the surviving ranks get to exit by themselves after one failed.
const GRACE: Duration = Duration::from_secs(20);

/// This process's arguments without `--nproc-per-node N` / `--nproc-per-node=N`.
fn child_args() -> Vec<OsString> {
    let mut out = Vec::new();
    let mut args = std::env::args_os().skip(1);
    while let Some(a) = args.next() {
        let s = a.to_string_lossy();
        if s == "--nproc-per-node" {
            args.next();
        } else if !s.starts_with("--nproc-per-node=") {
            out.push(a);
        }
    }
    out
}

pub(crate) fn local_ranks(n: usize) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("cannot find this executable to start the ranks")?;
    let port = free_loopback_port().context("cannot find a free loopback port for the rendezvous")?;
    let args = child_args();
    eprintln!("launching {n} ranks on 127.0.0.1:{port} (rank 0 reports)");
    let mut children: Vec<Child> = Vec::with_capacity(n);
    for rank in 0..n {
        let env = LaunchEnv { rank, world_size: n, local_rank: rank, local_world_size: n, master_addr: "127.0.0.1".into(), master_port: port };
        let child = Command::new(&exe).args(&args).envs(env.to_vars()).spawn();
        match child {
            Ok(c) => children.push(c),
            Err(e) => {
                stop(&mut children);
                return Err(e).with_context(|| format!("cannot start rank {rank} ({})", exe.display()));
            }
        }
    }
    let mut status: Vec<Option<ExitStatus>> = vec![None; n];
    let mut failed: Option<(usize, ExitStatus, Instant)> = None;
    loop {
        for (rank, c) in children.iter_mut().enumerate() {
            if status[rank].is_none() {
                if let Some(s) = c.try_wait().with_context(|| format!("waiting for rank {rank}"))? {
                    status[rank] = Some(s);
                    if !s.success() && failed.is_none() {
                        failed = Some((rank, s, Instant::now()));
                    }
                }
            }
        }
        if status.iter().all(Option::is_some) {
            break;
        }
        if let Some((_, _, at)) = failed {
            if at.elapsed() > GRACE {
                stop(&mut children);
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    match failed {
        Some((rank, s, _)) => anyhow::bail!("rank {rank} of {n} failed ({s}); the other ranks were stopped"),
        None => Ok(()),
    }
}

fn stop(children: &mut [Child]) {
    for c in children.iter_mut() {
        let _ = c.kill();
        let _ = c.wait();
    }
}
