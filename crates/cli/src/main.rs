//! `diffpolicy`: the command line. Thin: every command parses its arguments and calls the
//! library; errors are reported once, here.
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};

use diffpolicy::config::{RunConfig, TaskName};
use diffpolicy::atomic::write_json;
use diffpolicy::jobs::quickstart;
use diffpolicy::policy::{Sampling, Strategy};
use diffpolicy::progress::Progress;
use diffpolicy::policy::checkpoint::Checkpoint;
use diffpolicy::train::{saved, TrainOptions};

mod args;
mod bench;
mod runs;
mod dataset;
mod launch;
mod pusht;
mod serve;

use args::*;
use bench::bench;
use runs::*;
use dataset::dataset;
use pusht::*;
use serve::serve;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Quickstart { config, out } => {
            let cfg = config.resolve()?;
            let rows = quickstart::run(&cfg, &out, &TrainOptions::default())?;
            println!("\n{}", quickstart::table(&rows));
            println!("Wrote {}/summary.md; rollout plots in {}/*/eval/rollouts.png", out.display(), out.display());
        }
        Command::Train { config, out, resume, eval, dataset, nproc_per_node } => {
            let distributed = diffpolicy::distributed::LaunchEnv::from_env()?;
            if let Some(n) = nproc_per_node {
                anyhow::ensure!(distributed.is_none(), "--nproc-per-node: WORLD_SIZE is set, so this process is already a rank of a launch (torchrun, srun); leave the flag out");
                return launch::local_ranks(n.get());
            }
            let mut cfg = config.resolve()?;
            if let Some(path) = dataset {
                use_dataset(&mut cfg, &path, eval)?;
            }
            let main_rank = distributed.as_ref().is_none_or(|e| e.rank == 0);
            if resume && main_rank && !saved::latest_path(&out).exists() {
                eprintln!("note: --resume: {} holds no checkpoint yet, so this starts a new run", out.display());
            }
            let opts = TrainOptions { resume, distributed, ..Default::default() };
            if !main_rank {
                diffpolicy::jobs::prepare_and_train(&cfg, &out, &opts)?;
            } else if eval {
                let (o, report) = diffpolicy::jobs::train_and_evaluate(&cfg, &out, &opts)?;
                println!("trained {} steps in {:.0} s (final loss {:.4})", o.step, o.wall_s, o.final_loss);
                println!("{}; wrote {}", report.summary(), out.join("eval").join("eval.json").display());
            } else {
                let o = diffpolicy::jobs::prepare_and_train(&cfg, &out, &opts)?;
                println!("trained {} steps in {:.0} s (final loss {:.4}); checkpoint {}", o.step, o.wall_s, o.final_loss, o.checkpoint.display());
                if o.world_size > 1 {
                    println!("{} ranks; rank 0 spent {:.2} s of {:.1} s averaging gradients (waiting for the other ranks included)", o.world_size, o.comm_s, o.wall_s);
                }
            }
        }
        Command::Compare { plan: Some(plan), only, summary_only, estimate, latency, overrides, out, .. } => compare_plan(&plan, &only, PlanMode::new(summary_only, estimate, latency), &overrides, out)?,
        Command::Compare { task: Some(task), only, summary_only, estimate, latency, overrides, out, .. } => {
            let out = out.unwrap_or_else(|| "runs/compare".into());
            for name in diffpolicy::jobs::paper_protocol::task_plans(&task)? {
                println!("== plan {name}");
                compare_plan(Path::new(name), &only, PlanMode::new(summary_only, estimate, latency), &overrides, Some(out.join(name)))?;
            }
        }
        Command::Compare { presets, samplers, overrides, out, .. } => compare(&presets, &samplers.0, &overrides, &out.unwrap_or_else(|| "runs/pusht-compare".into()))?,
        Command::Eval { checkpoint, out, episodes, seed, inference_steps, sampler, no_ema, execution, mut overrides, threads, mut runtime } => {
            overrides.extend(execution.overrides());
            execution.settle_runtime(&mut runtime);
            eval(&checkpoint, out, EvalFlags { episodes, seed, inference_steps, sampler, no_ema, overrides, threads, runtime })?
        }
        Command::Inspect { checkpoint, tensors } => inspect(&checkpoint, tensors)?,
        Command::Demos { n, seed, out } => {
            let cfg = diffpolicy_obstacle::ObstacleConfig::default();
            let demos = diffpolicy_obstacle::generate_demos(&cfg, n, seed);
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            diffpolicy_obstacle::plot_demos(&out.join("demos.png"), &cfg, &demos, "obstacle demos")?;
            write_json(&out.join("demos.json"), &demos)?;
            let left = demos.iter().filter(|d| d.side == diffpolicy_obstacle::Side::Left).count();
            println!("{n} demos ({left} left, {} right); wrote {}/demos.{{png,json}}", n - left, out.display());
        }
        Command::Config { list: true, .. } => {
            for (name, summary) in diffpolicy::config::preset_summaries() {
                println!("{name:22} {summary}");
            }
        }
        Command::Config { config, list: false } => print!("{}", config.resolve()?.to_toml()?),
        Command::Pusht { command } => pusht(command)?,
        Command::Dataset { command } => dataset(command)?,
        Command::Robomimic { command } => dataset::robomimic(command)?,
        Command::Export { checkpoint, format: ExportFormat::Lerobot, out, state_dims, no_ema } => {
            let (policy, cfg, _) = saved::load_policy(&checkpoint, !no_ema)?;
            let opts = diffpolicy::interop::ExportOptions { state_dims };
            let s = diffpolicy::interop::export_lerobot(&policy, &cfg.lerobot_export_run(), &out, &opts)
                .with_context(|| format!("exporting {} as a LeRobot pretrained_model", checkpoint.display()))?;
            let env = if s.env_dims > 0 { format!(", observation.environment_state = the first {}", s.env_dims) } else { String::new() };
            let cams = if s.cameras.is_empty() { String::new() } else { format!(", cameras {}", s.cameras.join(", ")) };
            println!("wrote {} ({} tensors; observation.state = the last {} observation features{env}{cams})", s.dir.display(), s.tensors, s.state_dims);
        }
        Command::Export { checkpoint, format: ExportFormat::Onnx, out, state_dims, no_ema } => {
            anyhow::ensure!(state_dims.is_none(), "--state-dims is for --format lerobot; the ONNX graph takes the whole observation window");
            let e = diffpolicy::onnx::export(&checkpoint, &out, !no_ema).with_context(|| format!("exporting {} as ONNX", checkpoint.display()))?;
            let weights = if e.ema { "EMA weights" } else { "weights" };
            println!(
                "wrote {} ({} nodes, {} parameters, {weights}, opset {}) and {}",
                e.model.display(),
                e.nodes,
                e.parameters,
                diffpolicy::onnx::OPSET,
                e.sidecar.display()
            );
        }
        Command::Serve(args) => serve(args)?,
        Command::Predict { checkpoint, input, output, seed, inference_steps, runtime } => {
            let opts = diffpolicy::interop::PredictOptions {
                seed,
                num_inference_steps: inference_steps.map(NonZeroUsize::get),
                runtime: runtime.selection(0),
                ..Default::default()
            };
            let s = diffpolicy::interop::predict_file(&checkpoint, &input, &output, &opts)?;
            println!("{}: wrote actions {:?} to {}{}", s.format, s.actions_shape, output.display(), if s.noise_from_input { "" } else { " (noise drawn from the seed)" });
        }
        Command::Bench { command } => bench(command)?,
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_well_formed() {
        Cli::command().debug_assert();
    }

    #[test]
    fn counts_are_validated_when_parsed() {
        let parse = |args: &[&str]| Cli::try_parse_from(std::iter::once("diffpolicy").chain(args.iter().copied())).map(|_| ()).map_err(|e| e.to_string());
        let e = parse(&["bench", "policy", "--checkpoint", "x", "--threads", "0"]).unwrap_err();
        assert!(e.contains("--threads"), "{e}");
        assert!(parse(&["eval", "--checkpoint", "x", "--threads", "-2"]).is_err());
        assert!(parse(&["eval", "--checkpoint", "x", "--inference-steps", "0"]).is_err());
        // The old spellings still parse.
        parse(&["serve", "--checkpoint", "x", "--steps", "10"]).unwrap();
        parse(&["eval", "--checkpoint", "x", "--steps", "10", "--threads", "1"]).unwrap();
        parse(&["demos", "--output", "d"]).unwrap();
        parse(&["pusht", "demos", "--out", "d.zarr"]).unwrap();
        parse(&["dataset", "info", "root"]).unwrap();
        parse(&["dataset", "info", "--root", "root"]).unwrap();
        assert!(parse(&["dataset", "info"]).is_err());
        parse(&["config", "--list"]).unwrap();
        parse(&["export", "--checkpoint", "x", "--out", "o", "--format", "onnx"]).unwrap();
        let e = parse(&["export", "--checkpoint", "x", "--out", "o", "--format", "tflite"]).unwrap_err();
        assert!(e.contains("onnx") && e.contains("lerobot"), "an unknown format lists the known ones: {e}");
        // Inference settings are checked when parsed, naming the flag, before any checkpoint loads.
        for bad in [&["eval", "--checkpoint", "x", "--sampler", "ddim-0"][..], &["serve", "--checkpoint", "x", "--sampler", "euler"], &["bench", "policy", "--checkpoint", "x", "--samplers", "ddpm-100,cm-2"], &["compare", "--samplers", "heun,nope"]] {
            let e = parse(bad).unwrap_err();
            assert!(e.contains("--sampler"), "{bad:?}: {e}");
        }
        parse(&["eval", "--checkpoint", "x", "--sampler", "cms-3"]).unwrap();
        parse(&["bench", "control", "--checkpoint", "x", "--samplers", "ddim-10,cm-1"]).unwrap();
    }
}
