//! `diffpolicy`: the command line. Thin: every command parses its arguments and calls the
//! library; errors are reported once, here.
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};

use diffpolicy::config::{RunConfig, TaskName};
use diffpolicy::atomic::write_json;
use diffpolicy::jobs::quickstart;
use diffpolicy::policy::Sampling;
use diffpolicy::progress::Progress;
use diffpolicy::policy::checkpoint::Checkpoint;
use diffpolicy::train::{saved, TrainOptions};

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
        /// Train on this dataset: a LeRobot v3.0 root (its low-dimensional features; no
        /// evaluation) or a zarr replay buffer (keypoint Push-T), detected from its layout.
        #[arg(long)]
        dataset: Option<PathBuf>,
    },
    /// The Push-T comparison table: train (or resume) and evaluate each preset with the same
    /// data and protocol; writes OUT/summary.{md,json}, OUT/scores.png and each run's curves.
    Compare {
        /// Comma-separated presets, one run each.
        #[arg(long, default_value = "pusht-dp-cpu,pusht-bc-cpu,pusht-lstm-gmm-cpu,pusht-ibc-cpu")]
        presets: String,
        /// Inference settings, each evaluated from the same checkpoint for the runs it applies to:
        /// ddpm-N, ddim-N (diffusion), cm-1, cm-3 (consistency), heun (edm).
        #[arg(long, default_value = "ddpm-100,ddim-16,ddim-8,cm-1,cm-3")]
        samplers: String,
        /// Overrides applied to every run (--set train.steps=2000), or to one preset
        /// (--set pusht-ibc-cpu:train.eval_every=0)
        #[arg(long = "set", value_name = "[PRESET:]KEY=VALUE")]
        overrides: Vec<String>,
        #[arg(long, default_value = "runs/pusht-compare")]
        out: PathBuf,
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
        #[arg(long, visible_alias = "steps")]
        inference_steps: Option<NonZeroUsize>,
        /// Sampler: ddpm or ddim (with the checkpoint's or --inference-steps' step count), or a
        /// named setting: ddpm-N, ddim-N, cm-1, cm-3, cms-1, cms-3 (the initial sample scaled to σ_max), heun (default: the checkpoint's).
        #[arg(long)]
        sampler: Option<String>,
        /// Use the raw weights even if the run kept EMA weights.
        #[arg(long)]
        no_ema: bool,
        /// Override evaluation settings of the checkpoint's config (`eval.*`), e.g. move the
        /// point-cloud camera: --set eval.camera.yaw_deg=30
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// CPU threads for the network (default: libtorch's, one per core).
        #[arg(long)]
        threads: Option<Threads>,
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
        #[arg(long, visible_alias = "output", default_value = "runs/demos")]
        out: PathBuf,
    },
    /// Print a resolved config (a preset, a file, and overrides) as TOML, or list the presets.
    Config {
        #[command(flatten)]
        config: ConfigArgs,
        /// List the built-in presets, one line each, instead.
        #[arg(long)]
        list: bool,
    },
    /// Benchmarks, side by side with PyTorch in the project's venv.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Write a checkpoint in another framework's format: `--format lerobot` writes a LeRobot
    /// diffusion `pretrained_model/` folder (config.json, model.safetensors, processors).
    Export {
        /// A diffpolicy checkpoint (.safetensors) of a U-Net diffusion policy.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output format.
        #[arg(long, value_enum, default_value_t = ExportFormat::Lerobot)]
        format: ExportFormat,
        /// The new folder to write (it must not exist).
        #[arg(long)]
        out: PathBuf,
        /// How many trailing observation features are the robot state (observation.state); the
        /// rest become observation.environment_state. Default: 2 for keypoint Push-T, all of them
        /// for an image policy (whose cameras become observation.image / observation.images.NAME).
        #[arg(long)]
        state_dims: Option<usize>,
        /// Export the raw weights even if the run kept EMA weights.
        #[arg(long)]
        no_ema: bool,
    },
    /// Run a policy offline on recorded observation windows: a LeRobot pretrained_model/ folder, a
    /// diffusion_policy .ckpt (low-dim or hybrid image) or one of ours; IN holds `observation.*` (LeRobot), `obs` (low-dim)
    /// or diffusion_policy's `shape_meta` keys (e.g. `image`, `agent_pos`) as windows, and an optional `noise`; OUT gets `actions`.
    Predict {
        /// A LeRobot `pretrained_model/` directory or a diffusion_policy `.ckpt`.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Input safetensors: (B, n_obs_steps, ...) windows named like the policy's features, plus optional `noise`.
        #[arg(long)]
        input: PathBuf,
        /// Output safetensors, holding `actions` (B, n_action_steps, action_dim), unnormalized.
        #[arg(long)]
        output: PathBuf,
        /// Seed for the noise that the input does not supply.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Denoising steps (default: the checkpoint's).
        #[arg(long, visible_alias = "steps")]
        inference_steps: Option<NonZeroUsize>,
    },
    /// Serve a policy over gRPC (proto/diffpolicy/v1/policy.proto): sessions with receding-horizon
    /// queues, batched network calls, optional temporal ensembling. Stops cleanly on SIGINT/SIGTERM.
    Serve(ServeArgs),
    /// LeRobot datasets (v3.0): print what one holds, write the windowed items LeRobotDataset returns, convert to and from zarr, time the loader.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// The Push-T environment: replay recorded actions, render episode videos, generate expert demos.
    Pusht {
        #[command(subcommand)]
        command: PushtCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Batch-1 latency of one policy call (one action chunk), for one or more checkpoints and
    /// inference settings side by side, with speed-ups against the first row.
    Policy {
        /// diffpolicy checkpoints (.safetensors); repeat the flag to time several side by side.
        #[arg(long, required = true)]
        checkpoint: Vec<PathBuf>,
        /// Inference settings, each timed for the checkpoints it applies to: ddpm-N, ddim-N
        /// (diffusion), cm-1, cm-3 (consistency), heun (edm); other kinds run their own.
        #[arg(long, default_value = "ddpm-100,ddim-16,ddim-8,cm-1,cm-3")]
        samplers: String,
        /// libtorch threads.
        #[arg(long, default_value = "2")]
        threads: Threads,
        /// Timed calls per setting and round (each round's median is kept).
        #[arg(long, default_value_t = 21)]
        reps: usize,
        /// Rounds over all settings, alternating (the report takes the median over rounds).
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// End-to-end control rate of a closed Push-T loop (batch 1) that asks for a chunk every T_e
    /// steps: mean, synchronous (1/p99 step) and pipelined (T_e/chunk) rates, per setting.
    Control {
        /// A diffpolicy checkpoint trained on keypoint Push-T.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Inference settings that apply to the checkpoint's kind (as for `bench policy`).
        #[arg(long, default_value = "ddpm-100,ddim-10,cm-1,cm-3")]
        samplers: String,
        /// libtorch threads.
        #[arg(long, default_value = "2")]
        threads: Threads,
        /// Episodes per setting (reset seeds from --seed).
        #[arg(long, default_value_t = 2)]
        episodes: usize,
        #[arg(long, default_value_t = 300)]
        max_steps: usize,
        #[arg(long, default_value_t = 100000)]
        seed: u64,
        /// Write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The policy server over loopback: round-trip overhead beyond the model's compute (p50/p99),
    /// then a load test of concurrent closed-loop clients (throughput, latency, batch sizes, memory).
    Serve {
        /// Any checkpoint `serve` reads (e.g. the two-camera one from python/make_two_camera_lerobot.py).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Named inference setting for diffpolicy checkpoints (ddim-10, cm-1, …).
        #[arg(long)]
        sampler: Option<String>,
        /// Denoising steps per chunk (default: the checkpoint's).
        #[arg(long = "inference-steps", visible_alias = "steps")]
        steps: Option<NonZeroUsize>,
        /// libtorch threads of the server's model thread.
        #[arg(long, default_value = "2")]
        threads: Threads,
        /// Sequential requests timed for the overhead (after 20 warm-up requests).
        #[arg(long, default_value_t = 300)]
        requests: usize,
        /// Concurrent clients of the load test (0: skip it).
        #[arg(long, default_value_t = 32)]
        clients: usize,
        /// Seconds the load test runs.
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        /// Longest batch wait of the server, in milliseconds.
        #[arg(long, default_value_t = 2.0)]
        batch_wait_ms: f64,
        /// Write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The Push-T lowdim ConditionalUnet1D (dims 256/512/1024): batch-1 forward, DDIM-10 chunk, b64 training step.
    Unet {
        /// libtorch threads.
        #[arg(long, default_value = "2")]
        threads: Threads,
        /// Alternating Rust / PyTorch rounds (the report takes medians).
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        #[arg(long, default_value_t = 15)]
        reps: usize,
        #[arg(long, default_value_t = 3)]
        train_reps: usize,
        /// Diffusion-step embedding width (128: DP's Push-T yaml; 256: the constructor default).
        #[arg(long, default_value_t = 128)]
        dsed: i64,
        #[arg(long)]
        skip_train: bool,
        /// Measure the calling thread's CPU time (use with --threads 1 on a busy machine).
        #[arg(long)]
        cpu_time: bool,
        /// Only time the Rust side.
        #[arg(long)]
        no_python: bool,
        /// Write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Episodes, frames, fps, features and stats of a LeRobot dataset.
    Info {
        /// The dataset root (the folder with meta/info.json), as --root or positionally.
        #[arg(value_name = "ROOT", required_unless_present = "root", conflicts_with = "root")]
        path: Option<PathBuf>,
        #[arg(long, hide = true)]
        root: Option<PathBuf>,
    },
    /// The items `LeRobotDataset(root, delta_timestamps)[i]` returns for the given frames, as
    /// safetensors: `{i}.{feature}` and `{i}.{feature}_is_pad` for every observation feature and the action.
    Items {
        #[arg(long)]
        root: PathBuf,
        /// Observation offsets, in frames (`-1,0`), ranges (`0..16`) or seconds (`-0.1s,0s`).
        #[arg(long, allow_hyphen_values = true)]
        obs_offsets: String,
        /// Action offsets, the same syntax.
        #[arg(long, allow_hyphen_values = true)]
        action_offsets: String,
        /// Global frame indices, comma-separated.
        #[arg(long)]
        indices: String,
        #[arg(long)]
        output: PathBuf,
        /// Leave out video features (faster when only state and action are wanted).
        #[arg(long)]
        skip_video: bool,
    },
    /// Converts a diffusion_policy zarr replay buffer to a LeRobot v3.0 dataset (AV1 video), or a
    /// LeRobot dataset back to a replay buffer; the direction follows the input. Keys map by rule
    /// (`img` ⇄ `observation.image`, `K` ⇄ `observation.K`, `action` ⇄ `action`).
    Convert {
        /// A replay buffer (`.zarr` folder) or a LeRobot dataset root.
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
        /// Frames per second of the LeRobot dataset (a replay buffer records none).
        #[arg(long, default_value_t = 10.0)]
        fps: f64,
        /// Task text of every episode.
        #[arg(long, default_value = "Push the T-shaped block onto the target.")]
        task: String,
        /// AV1 base quantizer, 0 (best) to 255.
        #[arg(long, default_value_t = 60)]
        quantizer: usize,
        /// rav1e speed preset, 0 (slowest) to 10.
        #[arg(long, default_value_t = 10)]
        speed: u8,
        /// AV1 encoder threads.
        #[arg(long, default_value = "2")]
        threads: Threads,
        /// Replace an existing output.
        #[arg(long)]
        overwrite: bool,
    },
    /// Loader throughput (samples/s): shuffled batches of windows (every observation feature
    /// and the action), built by worker threads with prefetch and a bounded frame cache.
    Bench {
        #[arg(long)]
        root: PathBuf,
        #[arg(long, allow_hyphen_values = true, default_value = "-1,0")]
        obs_offsets: String,
        #[arg(long, allow_hyphen_values = true, default_value = "0..16")]
        action_offsets: String,
        #[arg(long, default_value_t = 64)]
        batch_size: usize,
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// Batches timed (after one warm-up batch).
        #[arg(long, default_value_t = 50)]
        batches: usize,
        /// Decoded frames kept (0: decode every frame every time).
        #[arg(long, default_value_t = diffpolicy_lerobot_dataset::DEFAULT_FRAME_CACHE)]
        frame_cache: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write {samples_per_s, ...} here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum PushtCommand {
    /// Replay recorded actions from each episode's first state and write the resulting states and coverage.
    ///
    /// IN is a safetensors file with `E.states` (N+1, 5) and `E.actions` (N, 2) per episode prefix E,
    /// or a zarr replay buffer (then `--episode` picks one episode; default all).
    Replay {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
        #[arg(long)]
        episode: Option<usize>,
    },
    /// Render an episode of a zarr replay buffer as an animated GIF (goal, action target, coverage).
    Video {
        /// A zarr replay buffer, e.g. ../shared/data/pusht_expert_v0.zarr
        #[arg(long)]
        input: PathBuf,
        #[arg(long, default_value_t = 0)]
        episode: usize,
        #[arg(long)]
        output: PathBuf,
        /// Re-simulate the recorded actions in f64 from the first state instead of drawing the stored states.
        #[arg(long)]
        resimulate: bool,
        #[arg(long, default_value_t = 256)]
        size: usize,
    },
    /// Run the scripted expert over seeded episodes: success rate, mean max reward, eval.json and GIFs.
    Expert {
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        start_seed: u64,
        #[arg(long, default_value_t = 2024)]
        expert_seed: u64,
        #[arg(long, default_value_t = 300)]
        max_steps: usize,
        /// Write GIFs of the first K episodes.
        #[arg(long, default_value_t = 3)]
        videos: usize,
        #[arg(long, default_value = "runs/pusht-expert")]
        out: PathBuf,
    },
    /// Generate scripted-expert demonstrations into a zarr replay buffer (diffusion_policy's layout).
    Demos {
        #[arg(long, default_value_t = 200)]
        n: usize,
        /// The zarr replay buffer to write.
        #[arg(long, visible_alias = "out")]
        output: PathBuf,
        #[arg(long, default_value_t = 0)]
        start_seed: u64,
        #[arg(long, default_value_t = 2024)]
        expert_seed: u64,
        /// Skip the 96x96 frames.
        #[arg(long)]
        no_images: bool,
        /// Replace OUTPUT if it exists.
        #[arg(long)]
        overwrite: bool,
    },
    /// Copy a replay buffer, adding `data/point_cloud` (N, points, 3 or 6) rendered from its
    /// states by the virtual depth camera (DP3's dataset layout; `pusht_point_cloud` trains on it).
    AttachPointClouds {
        /// A zarr replay buffer with data/state, e.g. ../shared/data/pusht_expert_v0.zarr
        #[arg(long)]
        input: PathBuf,
        /// The new replay buffer (it must not exist).
        #[arg(long)]
        output: PathBuf,
        /// The point clouds as a run config's `task.point_cloud` (default: 512 xyz points, the
        /// default camera); e.g. --set num_points=1024 --set camera.yaw_deg=30 --set color=true
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// FPS seed of frame 0 (frame i uses SEED + i).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Draw one frame's point cloud (what DP3 sees) from the camera and from turned cameras,
    /// seen from above and coloured by height, into a PNG.
    PointCloud {
        /// A zarr replay buffer with data/state.
        #[arg(long)]
        input: PathBuf,
        /// The frame (a global step index).
        #[arg(long, default_value_t = 0)]
        frame: usize,
        /// Camera yaws to draw, in degrees, one panel each.
        #[arg(long, default_value = "0,30,90", value_delimiter = ',')]
        yaws: Vec<f64>,
        /// The point clouds as `task.point_cloud` (e.g. --set num_points=256)
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        #[arg(long)]
        output: PathBuf,
    },
}

/// What `export --format` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum ExportFormat {
    /// A LeRobot diffusion `pretrained_model/` folder.
    Lerobot,
}

/// A `--threads` count: at least 1 (clap refuses 0 and negative numbers, naming the flag).
type Threads = NonZeroUsize;

/// libtorch's thread count for `n`.
fn torch_threads(n: Threads) -> i32 {
    i32::try_from(n.get()).unwrap_or(i32::MAX)
}

/// Sets libtorch's intra-op threads.
fn set_threads(n: Threads) {
    tch::set_num_threads(torch_threads(n));
}

#[derive(Args)]
struct ConfigArgs {
    /// Built-in preset (`diffpolicy config --list` lists them).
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

/// `diffpolicy serve`'s flags (defaults: [`diffpolicy_serve::ServeConfig::default`]).
#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// A diffpolicy .safetensors checkpoint, a LeRobot `pretrained_model/` directory or a diffusion_policy `.ckpt`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on (port 0: any free port; the bound address is printed).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    /// Denoising steps per chunk (default: the checkpoint's).
    #[arg(long = "inference-steps", visible_alias = "steps")]
    steps: Option<NonZeroUsize>,
    /// Named inference setting for diffpolicy checkpoints: ddpm-N, ddim-N, cm-1, cm-3, heun.
    #[arg(long)]
    sampler: Option<String>,
    /// Most requests served by one network call.
    #[arg(long, default_value_t = 32)]
    max_batch: usize,
    /// Longest wait, in milliseconds, for requests already arriving before a partial batch runs.
    #[arg(long, default_value_t = 2.0)]
    batch_wait_ms: f64,
    /// Requests allowed to wait for the model; more get RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = 256)]
    max_queue: usize,
    /// Open sessions allowed (sessions idle for 10 minutes are evicted to make room).
    #[arg(long, default_value_t = 1024)]
    max_sessions: usize,
    /// Largest request decoded, in bytes.
    #[arg(long, default_value_t = 4 << 20)]
    max_message_bytes: usize,
    /// ACT-style temporal ensembling with this coefficient (ACT uses 0.01): predict at every step
    /// and average the overlapping chunks. Off by default.
    #[arg(long)]
    temporal_ensemble: Option<f64>,
    /// Seed of the noise for requests that bring none.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// libtorch threads for the network (default: libtorch's, one per core).
    #[arg(long)]
    threads: Option<Threads>,
}

fn serve(a: ServeArgs) -> anyhow::Result<()> {
    // Checked before Duration::from_secs_f64, which panics on a negative or NaN value; the rest
    // is checked by ServeConfig::validate.
    anyhow::ensure!(a.batch_wait_ms >= 0.0 && a.batch_wait_ms.is_finite(), "--batch-wait-ms {}: must be a non-negative number", a.batch_wait_ms);
    let cfg = diffpolicy_serve::ServeConfig {
        checkpoint: a.checkpoint,
        listen: a.listen,
        num_inference_steps: a.steps.map(NonZeroUsize::get),
        sampler: a.sampler,
        max_batch: a.max_batch,
        batch_wait: std::time::Duration::from_secs_f64(a.batch_wait_ms / 1000.0),
        max_queue: a.max_queue,
        max_sessions: a.max_sessions,
        max_message_bytes: a.max_message_bytes,
        temporal_ensemble: a.temporal_ensemble,
        seed: a.seed,
        threads: a.threads.map(|n| n.get()),
        ..Default::default()
    };
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(diffpolicy_serve::serve(
        cfg,
        |addr, info| {
            let feats: Vec<String> = info.features.iter().map(|f| format!("{} {:?} {}", f.key, f.shape, f.dtype)).collect();
            println!("serving {} ({}), {} steps per chunk; features: {}", info.policy, info.format, info.num_inference_steps, feats.join(", "));
            println!("listening on {addr}");
        },
        diffpolicy_serve::service::shutdown_signal(),
    ))?;
    println!("server stopped");
    Ok(())
}

/// Points `cfg` at the dataset at `path`, detecting its layout: a LeRobot root (meta/info.json)
/// becomes task `lerobot`, a zarr replay buffer (.zgroup) task `pusht_lowdim` (`pusht_image`
/// when the policy has `[policy.image]`).
fn use_dataset(cfg: &mut diffpolicy::config::RunConfig, path: &std::path::Path, eval: bool) -> anyhow::Result<()> {
    if path.join("meta").join("info.json").is_file() {
        anyhow::ensure!(!eval, "--eval: a LeRobot dataset comes with no simulator to evaluate in");
        cfg.task.name = TaskName::Lerobot;
        if cfg.train.eval_every > 0 {
            eprintln!("note: {} is a LeRobot dataset, which has no simulator: in-loop evaluation is off", path.display());
            cfg.train.eval_every = 0;
        }
    } else if path.join(".zgroup").is_file() {
        // Push-T from a replay buffer: keypoints, or the camera for a visuomotor preset.
        cfg.task.name = if cfg.policy.image.is_some() { TaskName::PushtImage } else { TaskName::PushtLowdim };
    } else {
        anyhow::bail!("--dataset {}: neither a LeRobot dataset (no meta/info.json) nor a zarr replay buffer (no .zgroup)", path.display());
    }
    cfg.task.dataset = path.display().to_string();
    cfg.validate()?;
    Ok(())
}

fn dataset(command: DatasetCommand) -> anyhow::Result<()> {
    use diffpolicy_lerobot_dataset as lr;
    match command {
        DatasetCommand::Info { path, root } => {
            let path = path.or(root).context("dataset info: give the dataset root")?;
            let ds = lr::LeRobotDataset::open(&path)?;
            let i = &ds.info;
            println!("{}: LeRobot {} dataset, {} episodes, {} frames at {} fps", path.display(), i.codebase_version, ds.episodes.len(), ds.len(), i.fps);
            let lengths: Vec<i64> = ds.episodes.iter().map(|e| e.length).collect();
            if let (Some(min), Some(max)) = (lengths.iter().min(), lengths.iter().max()) {
                println!("episode length: min {min}, max {max}, mean {:.1}", lengths.iter().sum::<i64>() as f64 / lengths.len() as f64);
            }
            println!("\n| feature | dtype | shape | min | max | mean | std |\n|---|---|---|---|---|---|---|");
            for (key, f) in i.features.iter() {
                let st = &ds.stats[key];
                let fmt = |name: &str| match &st[name] {
                    serde_json::Value::Array(a) if a.iter().all(serde_json::Value::is_number) => {
                        format!("[{}]", a.iter().map(|x| format!("{:.4}", x.as_f64().unwrap_or(f64::NAN))).collect::<Vec<_>>().join(", "))
                    }
                    serde_json::Value::Null => "-".into(),
                    _ => "(per channel)".into(),
                };
                println!("| {key} | {} | {:?} | {} | {} | {} | {} |", f.dtype, f.shape, fmt("min"), fmt("max"), fmt("mean"), fmt("std"));
            }
        }
        DatasetCommand::Items { root, obs_offsets, action_offsets, indices, output, skip_video } => {
            let ds = lr::LeRobotDataset::open(&root)?;
            let fps = ds.info.fps;
            let parse = |flag: &str, t: &str| lr::parse_offsets(t, fps, lr::DEFAULT_TOLERANCE_S).map_err(|e| anyhow::anyhow!("{flag}: {e}"));
            let indices = indices
                .split(',')
                .map(|x| x.trim().parse::<i64>().map_err(|_| anyhow::anyhow!("--indices: `{x}` is not an integer")))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let req = lr::ItemsRequest {
                obs: lr::Window::frames(parse("--obs-offsets", &obs_offsets)?),
                action: lr::Window::frames(parse("--action-offsets", &action_offsets)?),
                indices,
                skip_video,
            };
            let items = lr::items(&ds, &req)?;
            lr::write_items(&items, &output)?;
            println!("wrote {} windows of {} frames to {}", items.len(), req.indices.len(), output.display());
        }
        DatasetCommand::Convert { input, output, fps, task, quantizer, speed, threads, overwrite } => {
            let t0 = std::time::Instant::now();
            if input.join("meta").join("info.json").is_file() {
                let out = lr::convert::lerobot_to_zarr(&input, &output, overwrite)?;
                println!("wrote replay buffer {} in {:.1} s", out.display(), t0.elapsed().as_secs_f64());
            } else if input.join(".zgroup").is_file() {
                let video = lr::write::av1::Av1Options { quantizer, speed, threads: threads.get(), ..Default::default() };
                let opts = lr::convert::ZarrToLeRobot { fps, task, write: lr::WriteOptions { overwrite, video } };
                let pb = Progress::new(0, "convert", "episodes", false);
                let out = lr::convert::zarr_to_lerobot(&input, &output, &opts, &mut |done, total| {
                    pb.set_length(total as u64);
                    pb.set_position(done as u64);
                });
                pb.finish();
                let out = out?;
                let ds = lr::LeRobotDataset::open(&out)?;
                println!("wrote LeRobot v3.0 dataset {} ({} episodes, {} frames at {fps} fps) in {:.1} s", out.display(), ds.episodes.len(), ds.len(), t0.elapsed().as_secs_f64());
            } else {
                anyhow::bail!("{}: neither a LeRobot dataset (meta/info.json) nor a zarr replay buffer (.zgroup)", input.display());
            }
        }
        DatasetCommand::Bench { root, obs_offsets, action_offsets, batch_size, workers, batches, frame_cache, seed, json } => {
            let mut ds = lr::LeRobotDataset::open(&root)?;
            ds.set_frame_cache(frame_cache);
            let fps = ds.info.fps;
            let parse = |flag: &str, t: &str| lr::parse_offsets(t, fps, lr::DEFAULT_TOLERANCE_S).map_err(|e| anyhow::anyhow!("{flag}: {e}"));
            let (obs, act) = (lr::Window::frames(parse("--obs-offsets", &obs_offsets)?), lr::Window::frames(parse("--action-offsets", &action_offsets)?));
            anyhow::ensure!(batch_size > 0 && batches > 0, "--batch-size and --batches must be at least 1");
            anyhow::ensure!(!ds.is_empty(), "{}: the dataset has no frames", root.display());
            let windows = ds.feature_windows(&obs, &act, false);
            let ds = std::sync::Arc::new(ds);
            let cfg = lr::LoaderConfig { batch_size, workers, prefetch: 2 * workers.max(1), seed, windows };
            let (samples, secs) = lr::throughput(&ds, &cfg, batches)?;
            let rate = samples as f64 / secs;
            println!("{rate:.0} samples/s ({samples} samples in {secs:.2} s; batch {batch_size}, {workers} workers, frame cache {frame_cache})");
            if let Some(path) = json {
                write_json(&path, &serde_json::json!({"samples_per_s": rate, "samples": samples, "seconds": secs, "batch_size": batch_size, "workers": workers, "frame_cache": frame_cache}))?;
            }
        }
    }
    Ok(())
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
        Command::Train { config, out, resume, eval, dataset } => {
            let mut cfg = config.resolve()?;
            if let Some(path) = dataset {
                use_dataset(&mut cfg, &path, eval)?;
            }
            let opts = TrainOptions { resume, ..Default::default() };
            if eval {
                let (o, report) = diffpolicy::jobs::train_and_evaluate(&cfg, &out, &opts)?;
                println!("trained {} steps in {:.0} s (final loss {:.4})", o.step, o.wall_s, o.final_loss);
                println!("{}; wrote {}", report.summary(), out.join("eval").join("eval.json").display());
            } else {
                let o = diffpolicy::jobs::prepare_and_train(&cfg, &out, &opts)?;
                println!("trained {} steps in {:.0} s (final loss {:.4}); checkpoint {}", o.step, o.wall_s, o.final_loss, o.checkpoint.display());
            }
        }
        Command::Compare { presets, samplers, overrides, out } => {
            let names: Vec<&str> = presets.split(',').map(str::trim).filter(|n| !n.is_empty()).collect();
            for o in &overrides {
                if let Some((preset, _)) = o.split_once(':').filter(|(p, _)| !p.contains('=')) {
                    anyhow::ensure!(names.contains(&preset), "--set {o}: `{preset}` is not one of --presets {presets}");
                }
            }
            let mut runs = Vec::new();
            for &name in &names {
                let mine: Vec<String> = overrides
                    .iter()
                    .filter_map(|o| match o.split_once(':') {
                        Some((preset, kv)) if !preset.contains('=') => (preset == name).then(|| kv.to_string()),
                        _ => Some(o.clone()),
                    })
                    .collect();
                runs.push((name.to_string(), RunConfig::preset(name)?.with_overrides(&mine)?));
            }
            let opts = diffpolicy::jobs::comparison::ComparisonOptions { runs, samplers: Sampling::parse_list(&samplers)?, quiet: false };
            let rows = diffpolicy::jobs::comparison::run(&opts, &out)?;
            println!("\n{}", diffpolicy::jobs::comparison::table(&rows));
            println!("Wrote {0}/summary.md, {0}/summary.json and {0}/scores.png", out.display());
        }
        Command::Eval { checkpoint, out, episodes, seed, inference_steps, sampler, no_ema, overrides, threads } => {
            if let Some(n) = threads {
                set_threads(n);
            }
            let (policy, mut cfg) = load_for_eval(&checkpoint, !no_ema, sampler.as_deref())?;
            if let Some(bad) = overrides.iter().find(|o| !o.starts_with("eval.")) {
                anyhow::bail!("--set {bad}: eval only changes evaluation settings (eval.*)");
            }
            if overrides.iter().any(|o| o.starts_with("eval.camera.")) && cfg.eval.camera.is_none() {
                // Start the evaluation camera from the training camera, then move it.
                cfg.eval.camera = Some(cfg.task.point_cloud.clone().unwrap_or_default().camera);
            }
            cfg = cfg.with_overrides(&overrides)?;
            cfg.eval.episodes = episodes.unwrap_or(cfg.eval.episodes);
            cfg.eval.seed = seed.unwrap_or(cfg.eval.seed);
            cfg.eval.num_inference_steps = inference_steps.map_or(cfg.eval.num_inference_steps, NonZeroUsize::get);
            let out = out.unwrap_or_else(|| default_eval_dir(&checkpoint));
            let report = diffpolicy::jobs::evaluate_checkpoint(&policy, &checkpoint, &out, &cfg, false)?;
            println!("{}; wrote {}", report.summary(), out.join("eval.json").display());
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
        Command::Export { checkpoint, format: ExportFormat::Lerobot, out, state_dims, no_ema } => {
            let (policy, cfg, _) = saved::load_policy(&checkpoint, !no_ema)?;
            let opts = diffpolicy::interop::ExportOptions { state_dims };
            let s = diffpolicy::interop::export_lerobot(&policy, &cfg.lerobot_export_run(), &out, &opts)
                .with_context(|| format!("exporting {} as a LeRobot pretrained_model", checkpoint.display()))?;
            let env = if s.env_dims > 0 { format!(", observation.environment_state = the first {}", s.env_dims) } else { String::new() };
            let cams = if s.cameras.is_empty() { String::new() } else { format!(", cameras {}", s.cameras.join(", ")) };
            println!("wrote {} ({} tensors; observation.state = the last {} observation features{env}{cams})", s.dir.display(), s.tensors, s.state_dims);
        }
        Command::Serve(args) => serve(args)?,
        Command::Predict { checkpoint, input, output, seed, inference_steps } => {
            let opts = diffpolicy::interop::PredictOptions { seed, num_inference_steps: inference_steps.map(NonZeroUsize::get), ..Default::default() };
            let s = diffpolicy::interop::predict_file(&checkpoint, &input, &output, &opts)?;
            println!("{}: wrote actions {:?} to {}{}", s.format, s.actions_shape, output.display(), if s.noise_from_input { "" } else { " (noise drawn from the seed)" });
        }
        Command::Bench { command: BenchCommand::Policy { checkpoint, samplers, threads, reps, rounds, json } } => {
            set_threads(threads);
            let opts = diffpolicy::bench::policy::LatencyOptions { checkpoints: checkpoint, samplers: Sampling::parse_list(&samplers)?, rounds, reps };
            let rows = diffpolicy::bench::policy::run(&opts)?;
            println!("batch 1, {threads} threads, median over {rounds} rounds of the median of {reps} calls\n");
            print!("{}", diffpolicy::bench::policy::table(&rows));
            if let Some(path) = json {
                write_json(&path, &rows)?;
            }
        }
        Command::Bench { command: BenchCommand::Serve { checkpoint, sampler, steps, threads, requests, clients, duration, batch_wait_ms, json } } => {
            anyhow::ensure!(duration.is_finite() && duration > 0.0 && batch_wait_ms.is_finite() && batch_wait_ms >= 0.0, "--duration must be a positive number and --batch-wait-ms a non-negative one");
            let opts = diffpolicy_serve::bench::BenchOptions {
                server: diffpolicy_serve::ServeConfig {
                    checkpoint,
                    sampler,
                    num_inference_steps: steps.map(NonZeroUsize::get),
                    threads: Some(threads.get()),
                    batch_wait: std::time::Duration::from_secs_f64(batch_wait_ms / 1000.0),
                    ..Default::default()
                },
                requests,
                warmup: 20,
                clients,
                duration: std::time::Duration::from_secs_f64(duration),
            };
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
            let report = rt.block_on(diffpolicy_serve::bench::run(&opts))?;
            println!("loopback, server and clients in one process, {threads} libtorch threads\n");
            print!("{}", diffpolicy_serve::bench::table(&report));
            if let Some(path) = json {
                write_json(&path, &report)?;
            }
        }
        Command::Bench { command: BenchCommand::Control { checkpoint, samplers, threads, episodes, max_steps, seed, json } } => {
            set_threads(threads);
            let (mut policy, cfg, _) = saved::load_policy(&checkpoint, true)?;
            anyhow::ensure!(cfg.task.name == TaskName::PushtLowdim, "bench control runs keypoint Push-T; {} is a {} policy", checkpoint.display(), cfg.task.name);
            let mut rows = Vec::new();
            for s in Sampling::for_kind(&Sampling::parse_list(&samplers)?, cfg.policy.kind) {
                let r = diffpolicy::bench::control::run(&mut policy, &s, episodes, max_steps, seed)?;
                eprintln!("{}: {:.0} Hz mean, {:.0} Hz synchronous, chunk {:.2} ms", r.sampler, r.mean_hz, r.sync_hz, r.chunk_ms);
                rows.push(r);
            }
            println!("closed-loop keypoint Push-T, batch 1, {threads} threads, {episodes} episodes per setting\n");
            print!("{}", diffpolicy::bench::control::table(&rows));
            if let Some(path) = json {
                write_json(&path, &rows)?;
            }
        }
        Command::Bench { command: BenchCommand::Unet { threads, rounds, reps, train_reps, dsed, skip_train, cpu_time, no_python, json } } => {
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

fn pusht(command: PushtCommand) -> anyhow::Result<()> {
    use diffpolicy_pusht as pt;
    match command {
        PushtCommand::Replay { input, output, episode } => {
            let summary = if input.is_dir() {
                pt::replay_zarr(&input, episode, &output)?
            } else {
                anyhow::ensure!(episode.is_none(), "--episode applies to a zarr replay buffer; {} is a file", input.display());
                pt::replay_safetensors(&input, &output)?
            };
            let successes = summary.first_success.iter().filter(|s| s.is_some()).count();
            println!(
                "replayed {} episodes ({} steps); {} reach coverage > 0.95; wrote {}",
                summary.episodes.len(),
                summary.steps,
                successes,
                output.display()
            );
        }
        PushtCommand::AttachPointClouds { input, output, overrides, seed } => {
            let cfg = point_cloud_config(&overrides)?;
            let pb = Progress::new(0, "attach point clouds", "frames", false);
            let summary = pt::point_cloud::attach_point_clouds(&input, &output, &cfg, seed, |done, total| {
                pb.set_length(total as u64);
                pb.set_position(done as u64);
            })?;
            pb.finish();
            println!(
                "{} episodes, {} frames: data/point_cloud ({}, {}, {}) beside {}; {}–{} points survived the crop per frame (mean {:.0}); {:.1} s; wrote {}",
                summary.n_episodes,
                summary.n_steps,
                summary.n_steps,
                summary.num_points,
                summary.channels,
                summary.copied_keys.join(", "),
                summary.cropped_min,
                summary.cropped_max,
                summary.cropped_mean,
                summary.wall_s,
                output.display()
            );
        }
        PushtCommand::PointCloud { input, frame, yaws, overrides, output } => {
            let cfg = point_cloud_config(&overrides)?;
            let rb = diffpolicy_replay_buffer::ReplayBuffer::open(&input)?;
            anyhow::ensure!(frame < rb.n_steps(), "--frame {frame}: {} has {} frames", input.display(), rb.n_steps());
            let s: Vec<f32> = rb.read_rows("state", frame..frame + 1)?;
            anyhow::ensure!(s.len() == 5, "{}: data/state rows have {} values, expected 5", input.display(), s.len());
            let state: [f64; 5] = std::array::from_fn(|k| s[k] as f64);
            let views: Vec<(String, pt::point_cloud::PointCloudConfig)> = yaws
                .iter()
                .map(|&y| {
                    let mut c = cfg.clone();
                    c.camera.yaw_deg = y;
                    (format!("{} points, camera yaw {y}°, elevation {}°", c.num_points, c.camera.elevation_deg), c)
                })
                .collect();
            diffpolicy::eval::point_cloud_plot::point_cloud_views(&output, &state, &views, frame as u64)?;
            println!("wrote {} ({} views of frame {frame})", output.display(), views.len());
        }
        PushtCommand::Video { input, episode, output, resimulate, size } => {
            let (mut states, actions) = pt::demos::read_episode(&input, episode)?;
            if resimulate {
                let first = *states.first().context("empty episode")?;
                states = pt::replay_actions(first, &actions).0;
            }
            pt::video::write_episode_gif(&output, &states, &actions, 10.0, size)?;
            println!("wrote {} ({} frames)", output.display(), states.len());
        }
        PushtCommand::Expert { episodes, start_seed, expert_seed, max_steps, videos, out } => {
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let mut env = pt::PushTEnv::new(pt::EnvConfig { max_episode_steps: max_steps, ..Default::default() });
            let mut expert = pt::PushTExpert::new(expert_seed);
            let pb = Progress::new(episodes as u64, "expert", "episodes", false);
            let mut rows = Vec::with_capacity(episodes);
            for (k, seed) in (start_seed..start_seed + episodes as u64).enumerate() {
                let ep = pt::expert::record_episode(&mut env, &mut expert, seed, max_steps);
                if k < videos {
                    pt::video::write_episode_gif(&out.join(format!("episode_seed{seed}.gif")), &ep.states, &ep.actions, 10.0, 256)?;
                }
                rows.push(serde_json::json!({"seed": seed, "success": ep.success, "steps": ep.actions.len(), "max_reward": ep.max_reward()}));
                pb.inc(1);
            }
            pb.finish();
            let n_ok = rows.iter().filter(|r| r["success"] == true).count();
            let mean: f64 = rows.iter().filter_map(|r| r["max_reward"].as_f64()).sum::<f64>() / episodes.max(1) as f64;
            let report = serde_json::json!({"policy": "scripted expert", "expert_seed": expert_seed, "episodes": episodes,
                "success_rate": n_ok as f64 / episodes.max(1) as f64, "mean_max_reward": mean, "per_episode": rows});
            write_json(&out.join("eval.json"), &report)?;
            println!("expert: {n_ok}/{episodes} succeeded, mean max reward {mean:.3}; wrote {}/eval.json and {} GIFs", out.display(), videos.min(episodes));
        }
        PushtCommand::Demos { n, output, start_seed, expert_seed, no_images, overwrite } => {
            let opts = pt::DemoOptions { n_episodes: n, start_seed, expert_seed, with_images: !no_images, overwrite, ..Default::default() };
            let pb = Progress::new(n as u64, "demos", "episodes", false);
            let summary = pt::generate_demos(&output, &opts, |k| pb.set_position(k as u64))?;
            pb.finish();
            write_json(&output.join("generation.json"), &summary)?;
            println!(
                "{} episodes, {} steps ({} failed seeds skipped) in {:.1} s; wrote {}",
                summary.n_episodes,
                summary.n_steps,
                summary.failed_seeds.len(),
                summary.wall_s,
                output.display()
            );
        }
    }
    Ok(())
}

fn default_eval_dir(checkpoint: &Path) -> PathBuf {
    // run/checkpoints/latest.safetensors -> run/eval
    checkpoint.parent().and_then(Path::parent).map(|p| p.join("eval")).unwrap_or_else(|| PathBuf::from("eval"))
}

/// A `task.point_cloud` table from `key=value` overrides of its defaults.
fn point_cloud_config(overrides: &[String]) -> anyhow::Result<diffpolicy_pusht::point_cloud::PointCloudConfig> {
    let mut cfg = RunConfig::preset("pusht-dp3-cpu")?;
    cfg.task.point_cloud = Some(Default::default());
    let prefixed: Vec<String> = overrides.iter().map(|o| format!("task.point_cloud.{o}")).collect();
    Ok(cfg.with_overrides(&prefixed)?.task.point_cloud.unwrap_or_default())
}

fn load_for_eval(checkpoint: &Path, ema: bool, sampler: Option<&str>) -> anyhow::Result<(diffpolicy::policy::Policy, RunConfig)> {
    let (mut policy, mut cfg, _) = saved::load_policy(checkpoint, ema)?;
    if let Some(s) = sampler {
        cfg.apply_sampling(&mut policy, &Sampling::parse(s)?)?;
    }
    Ok((policy, cfg))
}

fn inspect(path: &Path, list: bool) -> anyhow::Result<()> {
    let ck = Checkpoint::load(path)?;
    let (cfg, state) = saved::read_header(&ck, path)?;
    let model: i64 = ck.tensors.iter().filter(|(k, _)| diffpolicy::policy::checkpoint::is_policy_weight(k)).map(|(_, t)| t.numel() as i64).sum();
    println!("checkpoint  {}", path.display());
    println!("policy      {}  (T={}, T_o={}, T_e={})", cfg.policy.kind.name(), cfg.policy.horizon, cfg.policy.n_obs_steps, cfg.policy.n_action_steps);
    println!("step        {} of {}", state.step, cfg.train.steps);
    println!("parameters  {model}");
    println!("data        {} ({} episodes; obs {} / action {})", state.data_origin, state.n_episodes, state.obs_dim, state.action_dim);
    println!("config hash {}", cfg.hash()?);
    if list {
        for (k, t) in &ck.tensors {
            println!("  {k:70} {:?} {:?}", t.size(), t.kind());
        }
    }
    println!("\n# resolved config\n{}", cfg.to_toml()?);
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
        let e = parse(&["export", "--checkpoint", "x", "--out", "o", "--format", "onnx"]).unwrap_err();
        assert!(e.contains("onnx") && e.contains("lerobot"), "an unknown format lists the known ones: {e}");
    }
}
