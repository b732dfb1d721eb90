//! `diffpolicy bench`: the benchmarks (U-Net against PyTorch, chunk latency, closed-loop control
//! rate, the server under load), each printing a table and optionally writing JSON.
use super::*;

pub(crate) fn bench(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Policy { checkpoint, samplers, runtimes, precisions, threads, reps, rounds, json } => {
            set_threads(threads);
            let opts = diffpolicy::bench::policy::LatencyOptions {
                checkpoints: checkpoint,
                samplers: samplers.0,
                rounds,
                reps,
                runtimes: runtimes.0,
                precisions: precisions.0,
                threads: threads.get(),
            };
            let rows = diffpolicy::bench::policy::run(&opts)?;
            println!("batch 1, {threads} threads, median over {rounds} rounds of the median of {reps} calls");
            println!("CPU: {}\n", diffpolicy::runtime::cpu::CpuFeatures::detect().describe());
            print!("{}", diffpolicy::bench::policy::table(&rows));
            if let Some(path) = json {
                write_json(&path, &rows)?;
            }
        }
        BenchCommand::Serve { checkpoint, sampler, steps, threads, requests, clients, duration, batch_wait_ms, bad_fraction, abusers, runtime, json } => {
            anyhow::ensure!(duration.is_finite() && duration > 0.0 && batch_wait_ms.is_finite() && batch_wait_ms >= 0.0, "--duration must be a positive number and --batch-wait-ms a non-negative one");
            anyhow::ensure!((0.0..=1.0).contains(&bad_fraction), "--bad-fraction {bad_fraction}: must be in [0, 1]");
            let opts = diffpolicy_serve::bench::BenchOptions {
                server: diffpolicy_serve::ServeConfig {
                    checkpoint,
                    sampler,
                    num_inference_steps: steps.map(NonZeroUsize::get),
                    threads: Some(threads.get()),
                    batch_wait: std::time::Duration::from_secs_f64(batch_wait_ms / 1000.0),
                    runtime: runtime.selection(threads.get()),
                    ..Default::default()
                },
                requests,
                warmup: 20,
                clients,
                duration: std::time::Duration::from_secs_f64(duration),
                bad_fraction,
                abusers,
            };
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
            let report = rt.block_on(diffpolicy_serve::bench::run(&opts))?;
            println!("loopback, server and clients in one process, {threads} libtorch threads\n");
            print!("{}", diffpolicy_serve::bench::table(&report));
            if let Some(path) = json {
                write_json(&path, &report)?;
            }
        }
        BenchCommand::Control { checkpoint, samplers, threads, episodes, max_steps, seed, json, execution } => {
            set_threads(threads);
            let (mut policy, cfg, _) = saved::load_policy(&checkpoint, true)?;
            anyhow::ensure!(cfg.task.name == TaskName::PushtLowdim, "bench control runs keypoint Push-T; {} is a {} policy", checkpoint.display(), cfg.task.name);
            let execution = cfg.clone().with_overrides(&execution.overrides())?.eval.execution()?;
            let mut rows = Vec::new();
            for s in Sampling::for_kind(&samplers.0, cfg.policy.kind) {
                let r = diffpolicy::bench::control::run(&mut policy, &s, episodes, max_steps, seed, execution)?;
                eprintln!("{}: {:.0} Hz mean, {:.0} Hz synchronous, chunk {:.2} ms", r.sampler, r.mean_hz, r.sync_hz, r.chunk_ms);
                rows.push(r);
            }
            println!("closed-loop keypoint Push-T, batch 1, {threads} threads, {episodes} episodes per setting\n");
            print!("{}", diffpolicy::bench::control::table(&rows));
            if let Some(path) = json {
                write_json(&path, &rows)?;
            }
        }
        BenchCommand::Execution { checkpoint, samplers, delays, strategies, episodes, threads, out } => {
            set_threads(threads);
            let strategies = strategies.iter().map(|s| Strategy::parse(s)).collect::<anyhow::Result<Vec<_>>>()?;
            let opts = diffpolicy::jobs::execution_grid::ExecutionGridOptions { checkpoints: checkpoint, samplers: samplers.0, delays, strategies, episodes, threads: threads.get(), quiet: false };
            let cells = diffpolicy::jobs::execution_grid::run(&opts, &out)?;
            print!("{}", diffpolicy::jobs::execution_grid::write_summary(&cells, &opts, &out)?);
            println!("Wrote {0}/summary.md, {0}/summary.json and {0}/execution.png", out.display());
        }
        BenchCommand::Boundaries { checkpoint, sampler, delay_steps, strategies, seed, steps, threads, out } => {
            set_threads(threads);
            let (mut policy, cfg, _) = saved::load_policy(&checkpoint, true)?;
            anyhow::ensure!(cfg.task.name == TaskName::PushtLowdim, "bench boundaries runs keypoint Push-T; {} is a {} policy", checkpoint.display(), cfg.task.name);
            let strategies = strategies.iter().map(|s| Strategy::parse(s)).collect::<anyhow::Result<Vec<_>>>()?;
            let s = Sampling::parse(&sampler)?;
            let traces = diffpolicy::bench::boundaries::run(&mut policy, &s, &strategies, delay_steps, seed, steps)?;
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            }
            let title = format!("{} with {}, Push-T seed {seed}, delay {delay_steps} steps", cfg.policy.method_name(), s.name());
            diffpolicy::bench::boundaries::plot(&traces, &out, &title)?;
            write_json(&out.with_extension("json"), &traces)?;
            for t in &traces {
                println!("{:<12} boundary jump {:>8.2} px²  jerk {:>8.2} px²  waited {:>3} steps  score {:.3}", t.execution, t.smoothness.boundary_jump, t.smoothness.jerk, t.wait_steps, t.score);
            }
            println!("Wrote {} and {}", out.display(), out.with_extension("json").display());
        }
        BenchCommand::Unet { threads, rounds, reps, train_reps, dsed, skip_train, cpu_time, no_python, json } => {
            let mut o = diffpolicy::bench::BenchOptions { threads: torch_threads(threads), rounds, reps, train_reps, dsed, skip_train, cpu_time, ..Default::default() };
            if no_python {
                o.python = None;
            }
            let report = diffpolicy::bench::run_unet_bench(&o)?;
            print!("{}", report.table());
            if let Some(p) = json {
                write_json(&p, &report)?;
                println!("wrote {}", p.display());
            }
        }
    }
    Ok(())
}
