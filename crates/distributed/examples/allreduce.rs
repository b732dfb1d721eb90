//! The cost of averaging a gradient across 2 ranks with Gloo over loopback: two ranks in two
//! threads of this process (one libtorch thread each), `all_reduce_mean` of one f32 gradient of
//! each size given (in parameters), median of 20 after 3 warm-ups.
//!
//! `cargo run --release -p diffpolicy-distributed --example allreduce -- 4560000 63500000`
use std::time::{Duration, Instant};

use diffpolicy_distributed::{free_loopback_port, Backend, LaunchEnv, ProcessGroup};
use tch::{Device, Kind, Tensor};

fn main() {
    let sizes: Vec<i64> = std::env::args().skip(1).map(|a| a.parse().expect("a parameter count")).collect();
    let sizes = if sizes.is_empty() { vec![4_560_000] } else { sizes };
    tch::set_num_threads(1);
    let port = free_loopback_port().expect("a free port");
    let run = move |rank: usize, sizes: Vec<i64>| -> Vec<(i64, f64)> {
        let env = LaunchEnv { rank, world_size: 2, local_rank: rank, local_world_size: 2, master_addr: "127.0.0.1".into(), master_port: port };
        let pg = ProcessGroup::new(&env, Backend::Gloo, Duration::from_secs(60)).expect("rendezvous");
        sizes
            .iter()
            .map(|&n| {
                let g = Tensor::ones([n], (Kind::Float, Device::Cpu));
                let mut ms = Vec::new();
                for i in 0..23 {
                    pg.barrier().expect("barrier");
                    let t0 = Instant::now();
                    pg.all_reduce_mean(&[g.shallow_clone()]).expect("all-reduce");
                    if i >= 3 {
                        ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    }
                }
                ms.sort_by(f64::total_cmp);
                (n, ms[ms.len() / 2])
            })
            .collect()
    };
    let s1 = sizes.clone();
    let peer = std::thread::spawn(move || run(1, s1));
    let mine = run(0, sizes);
    peer.join().expect("rank 1");
    println!("| parameters | f32 MB | all_reduce_mean, 2 ranks (ms, median of 20) |");
    println!("|---:|---:|---:|");
    for (n, ms) in mine {
        println!("| {n} | {:.1} | {ms:.2} |", n as f64 * 4.0 / 1e6);
    }
}
