//! `diffpolicy`: the command line. Thin: every command parses its arguments and calls the
//! library; errors are reported once, here.
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};

use diffpolicy::config::RunConfig;
use diffpolicy::diffusion::TorchNoise;
use diffpolicy::eval::obstacle::{evaluate, write_json, EvalOptions};
use diffpolicy::jobs::quickstart;
use diffpolicy::train::{checkpoint::Checkpoint, saved, TrainOptions};

#[derive(Parser)]
#[command(name = "diffpolicy", version, about = "Diffusion Policy for robot learning, in Rust")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: train a diffusion policy and BC-MSE on the obstacle task, evaluate both, print a table.
    Quickstart {
        #[command(flatten)]
        config: ConfigArgs,
        /// Output folder.
        #[arg(long, default_value = "runs/quickstart")]
        out: PathBuf,
    },
    /// Train a policy (continue an interrupted run with --resume).
    Train {
        #[command(flatten)]
        config: ConfigArgs,
        /// Run folder (checkpoints/, metrics.jsonl, loss.png).
        #[arg(long)]
        out: PathBuf,
        /// Continue from OUT/checkpoints/latest.safetensors.
        #[arg(long)]
        resume: bool,
        /// Also evaluate the final checkpoint (into OUT/eval).
        #[arg(long)]
        eval: bool,
    },
    /// Evaluate a checkpoint in closed loop.
    Eval {
        /// A diffpolicy checkpoint (.safetensors).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output folder for eval.json and rollouts.png (default: beside the checkpoint's run).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        episodes: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Denoising steps (default: the scheduler's).
        #[arg(long)]
        inference_steps: Option<usize>,
        /// Sampler: ddpm or ddim (default: the checkpoint's).
        #[arg(long)]
        sampler: Option<String>,
        /// Use the raw weights even if the run kept EMA weights.
        #[arg(long)]
        no_ema: bool,
    },
    /// Print a checkpoint's config, step, parameter count and tensors.
    Inspect {
        #[arg(long)]
        checkpoint: PathBuf,
        /// List every tensor with its shape.
        #[arg(long)]
        tensors: bool,
    },
    /// Generate scripted demonstrations of the obstacle task and plot them.
    Demos {
        #[arg(long, default_value_t = 200)]
        n: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder (demos.png, demos.json).
        #[arg(long, default_value = "runs/demos")]
        out: PathBuf,
    },
    /// Print a resolved config (a preset, a file, and overrides) as TOML.
    Config {
        #[command(flatten)]
        config: ConfigArgs,
    },
}

#[derive(Args)]
struct ConfigArgs {
    /// Built-in preset (obstacle, obstacle-tiny).
    #[arg(long, default_value = "obstacle")]
    preset: String,
    /// A TOML config file (replaces the preset).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a key, e.g. --set train.steps=500 --set policy.kind=bc_mse
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

impl ConfigArgs {
    fn resolve(&self) -> anyhow::Result<RunConfig> {
        let base = match &self.config {
            Some(path) => RunConfig::from_file(path)?,
            None => RunConfig::preset(&self.preset)?,
        };
        Ok(base.with_overrides(&self.overrides)?)
    }
}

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
        Command::Train { config, out, resume, eval } => {
            let cfg = config.resolve()?;
            let opts = TrainOptions { resume, ..Default::default() };
            if eval {
                let row = quickstart::train_and_evaluate(&cfg, &out, &opts)?;
                println!("{}", quickstart::table(&[row]));
            } else {
                let data = diffpolicy::tasks::obstacle::demo_episodes(&cfg.task.obstacle, cfg.task.n_demos, cfg.task.demo_seed);
                std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
                std::fs::write(out.join("config.toml"), cfg.to_toml())?;
                let o = diffpolicy::train::train(&cfg, &data, &out, &opts)?;
                println!("trained {} steps in {:.0} s (final loss {:.4}); checkpoint {}", o.step, o.wall_s, o.final_loss, o.checkpoint.display());
            }
        }
        Command::Eval { checkpoint, out, episodes, seed, inference_steps, sampler, no_ema } => {
            let (policy, cfg) = load_for_eval(&checkpoint, !no_ema, sampler.as_deref())?;
            let e = &cfg.eval;
            let out = out.unwrap_or_else(|| default_eval_dir(&checkpoint));
            let seed = seed.unwrap_or(e.seed);
            tch::manual_seed(seed as i64);
            let opts = EvalOptions {
                episodes: episodes.unwrap_or(e.episodes),
                seed,
                max_steps: e.max_steps,
                num_inference_steps: inference_steps.unwrap_or(e.num_inference_steps),
                out_dir: Some(&out),
                quiet: false,
                title: format!("{:?}", cfg.policy.kind),
            };
            let mut report = evaluate(&policy, &cfg.task.obstacle, &opts, &mut TorchNoise)?;
            report.checkpoint = Some(checkpoint.display().to_string());
            report.config_hash = Some(cfg.hash());
            write_json(&out.join("eval.json"), &report)?;
            println!(
                "success {:.1}%  collided {:.1}%  left {:.1}%  right {:.1}%  ({} episodes, {:.1} s); wrote {}",
                100.0 * report.success_rate,
                100.0 * report.collision_rate,
                100.0 * report.left_share,
                100.0 * report.right_share,
                report.n_episodes,
                report.wall_s,
                out.join("eval.json").display()
            );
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
        Command::Config { config } => print!("{}", config.resolve()?.to_toml()),
    }
    Ok(())
}

fn default_eval_dir(checkpoint: &Path) -> PathBuf {
    // run/checkpoints/latest.safetensors -> run/eval
    checkpoint.parent().and_then(Path::parent).map(|p| p.join("eval")).unwrap_or_else(|| PathBuf::from("eval"))
}

fn load_for_eval(checkpoint: &Path, ema: bool, sampler: Option<&str>) -> anyhow::Result<(diffpolicy::policy::UnetPolicy, RunConfig)> {
    let (mut policy, mut cfg, _) = saved::load_policy(checkpoint, ema)?;
    if let Some(s) = sampler {
        cfg = cfg.with_overrides(&[format!("policy.scheduler.sampler=\"{s}\"")])?;
        policy.set_scheduler(&cfg.policy.scheduler)?;
    }
    Ok((policy, cfg))
}

fn inspect(path: &Path, list: bool) -> anyhow::Result<()> {
    let ck = Checkpoint::load(path)?;
    let (cfg, state) = saved::read_header(&ck, path)?;
    let model: i64 = ck.tensors.iter().filter(|(k, _)| k.starts_with("model.")).map(|(_, t)| t.numel() as i64).sum();
    println!("checkpoint  {}", path.display());
    println!("policy      {:?}  (T={}, T_o={}, T_e={})", cfg.policy.kind, cfg.policy.horizon, cfg.policy.n_obs_steps, cfg.policy.n_action_steps);
    println!("step        {} of {}", state.step, cfg.train.steps);
    println!("parameters  {model}");
    println!("data        {} ({} episodes; obs {} / action {})", state.data_origin, state.n_episodes, state.obs_dim, state.action_dim);
    println!("config hash {}", cfg.hash());
    if list {
        for (k, t) in &ck.tensors {
            println!("  {k:70} {:?} {:?}", t.size(), t.kind());
        }
    }
    println!("\n# resolved config\n{}", cfg.to_toml());
    Ok(())
}
