//! The command line's flags, defined once (clap derive), and the argument groups they share.
use super::*;

#[derive(Parser)]
#[command(name = "diffpolicy", version, about = "Diffusion Policy for robot learning, in Rust")]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Subcommand)]
pub(crate) enum Command {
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
        /// Data-parallel training in N local processes (c10d, Gloo on CPU): each trains on
        /// train.batch_size windows of a global batch of N × train.batch_size and takes
        /// cores / N threads. Under torchrun or srun, leave it out: the ranks come from
        /// RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT (docs/DISTRIBUTED.md).
        #[arg(long, value_name = "N")]
        nproc_per_node: Option<NonZeroUsize>,
    },
    /// The comparison tables. With --plan (the paper's protocol): train every row and seed of a
    /// plan in segments, evaluate at evenly spaced points, and report max / mean of the last
    /// evaluations (docs/RESULTS.md); resumable, a finished evaluation is never redone. Without
    /// it: train (or resume) each preset and evaluate its last checkpoint. Writes
    /// OUT/summary.{md,json} and plots.
    #[command(group(clap::ArgGroup::new("protocol").args(["plan", "task"])))]
    Compare {
        /// A comparison plan: a file (configs/compare/*.toml: rows of preset, overrides and
        /// seeds) or a shipped plan's name (pusht-paper, robomimic-can-mh, …).
        #[arg(long, conflicts_with_all = ["presets", "samplers"])]
        plan: Option<PathBuf>,
        /// Every shipped plan of a task, one after another: robomimic-can (its image, mh and ph
        /// tables), robomimic-square, robomimic-transport, robomimic (all seven), pusht-paper.
        #[arg(long, conflicts_with_all = ["presets", "samplers"])]
        task: Option<String>,
        /// With --plan or --task: only these rows (comma-separated names).
        #[arg(long, value_delimiter = ',', requires = "protocol")]
        only: Vec<String>,
        /// With --plan or --task: write the summary from the finished evaluations; train nothing.
        #[arg(long, requires = "protocol")]
        summary_only: bool,
        /// With --plan or --task: measure each row's cost instead (N training steps and one
        /// evaluation), and write OUT/estimate.md with the hours the whole plan takes.
        #[arg(long, value_name = "N", requires = "protocol")]
        estimate: Option<NonZeroUsize>,
        /// With --plan or --task: re-time each finished row's final checkpoint (batch-1 chunk
        /// latency) on the machine as it is now, then rewrite the summary; train nothing. Run it
        /// when nothing else runs: the latencies timed at the end of training shared the cores.
        #[arg(long, requires = "protocol", conflicts_with_all = ["estimate", "summary_only"])]
        latency: bool,
        /// Comma-separated presets, one run each.
        #[arg(long, default_value = "pusht-dp-cpu,pusht-bc-cpu,pusht-lstm-gmm-cpu,pusht-ibc-cpu")]
        presets: String,
        /// Inference settings, each evaluated from the same checkpoint for the runs it applies to:
        /// ddpm-N, ddim-N (diffusion), cm-1, cm-3 (consistency), heun (edm).
        #[arg(long, default_value = "ddpm-100,ddim-16,ddim-8,cm-1,cm-3", value_parser = sampler_list)]
        samplers: SamplerList,
        /// Overrides applied to every run (--set train.steps=2000), or to one preset
        /// (--set pusht-ibc-cpu:train.eval_every=0)
        #[arg(long = "set", value_name = "[PRESET:]KEY=VALUE")]
        overrides: Vec<String>,
        /// Output folder (default: runs/pusht-compare, or runs/compare/<plan name> with --plan;
        /// with --task, the folder that holds a subfolder per plan, default runs/compare).
        #[arg(long)]
        out: Option<PathBuf>,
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
        #[arg(long, value_parser = sampling)]
        sampler: Option<Sampling>,
        /// Use the raw weights even if the run kept EMA weights.
        #[arg(long)]
        no_ema: bool,
        #[command(flatten)]
        execution: ExecutionArgs,
        /// Override evaluation settings of the checkpoint's config (`eval.*`), e.g. move the
        /// point-cloud camera: --set eval.camera.yaw_deg=30
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// CPU threads for the network (default: libtorch's, one per core).
        #[arg(long)]
        threads: Option<Threads>,
        #[command(flatten)]
        runtime: RuntimeArgs,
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
    /// diffusion `pretrained_model/` folder (config.json, model.safetensors, processors);
    /// `--format onnx` writes the noise-prediction U-Net as `model.onnx` (opset 17) with
    /// `policy.json` (windows, normalizer, scheduler) for onnxruntime, TensorRT or tract.
    Export {
        /// A diffpolicy checkpoint (.safetensors) of a U-Net diffusion policy (onnx: also BC-MSE
        /// and the consistency student).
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
        /// LeRobot only.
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
        #[command(flatten)]
        runtime: RuntimeArgs,
    },
    /// Serve a policy over gRPC (proto/diffpolicy/v1/policy.proto): sessions with receding-horizon
    /// queues, batched network calls, optional temporal ensembling. Stops cleanly on SIGINT/SIGTERM.
    Serve(ServeArgs),
    /// Datasets: LeRobot (v3.0, v2.1) and robomimic hdf5: print what one holds, write the windowed items LeRobotDataset returns, convert to and from zarr, time the loader.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// The robomimic tasks (Lift, Can, Square, Transport) in robosuite: scripted experts, demonstration
    /// files in robomimic's hdf5 layout, replay checks (Python, in the venv of scripts/setup-robomimic.sh).
    Robomimic {
        #[command(subcommand)]
        command: RobomimicCommand,
    },
    /// The Push-T environment: replay recorded actions, render episode videos, generate expert demos.
    Pusht {
        #[command(subcommand)]
        command: PushtCommand,
    },
}

#[derive(Subcommand)]
pub(crate) enum BenchCommand {
    /// Batch-1 latency of one policy call (one action chunk), for one or more checkpoints and
    /// inference settings side by side, with speed-ups against the first row.
    Policy {
        /// diffpolicy checkpoints (.safetensors); repeat the flag to time several side by side.
        #[arg(long, required = true)]
        checkpoint: Vec<PathBuf>,
        /// Inference settings, each timed for the checkpoints it applies to: ddpm-N, ddim-N
        /// (diffusion), cm-1, cm-3 (consistency), heun (edm); other kinds run their own.
        #[arg(long, default_value = "ddpm-100,ddim-16,ddim-8,cm-1,cm-3", value_parser = sampler_list)]
        samplers: SamplerList,
        /// Engines timed side by side: tch (libtorch), native (the libtorch-free runtime),
        /// native-gemm (its layers on the `gemm` crate, f32), tract (the exported ONNX graph on
        /// tract, f32); each where it runs the checkpoint.
        #[arg(long, default_value = "tch", value_parser = runtime_list)]
        runtimes: RuntimeList,
        /// Weight precisions of the native runtime: f32, bf16, int8.
        #[arg(long, default_value = "f32", value_parser = precision_list)]
        precisions: PrecisionList,
        /// libtorch threads (and the native runtime's).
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
        #[arg(long, default_value = "ddpm-100,ddim-10,cm-1,cm-3", value_parser = sampler_list)]
        samplers: SamplerList,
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
        #[command(flatten)]
        execution: ExecutionArgs,
    },
    /// The execution strategies under inference delay, closed-loop on keypoint Push-T: one
    /// evaluation per sampler, delay and strategy (d = 0 once, as sync), with score, success,
    /// boundary jump, jerk and waiting, the ratios real-time chunking is judged by, and a plot.
    /// Resumable: a cell whose OUT/<sampler>/<strategy>-d<d>/eval.json exists is not rerun.
    Execution {
        /// diffpolicy checkpoints trained on keypoint Push-T (repeat the flag: a diffusion policy
        /// for ddpm-N/ddim-N, a consistency student for cm-1/cm-3).
        #[arg(long, required = true)]
        checkpoint: Vec<PathBuf>,
        /// Inference settings, each run on the checkpoints it applies to.
        #[arg(long, default_value = "ddpm-100,ddim-10", value_parser = sampler_list)]
        samplers: SamplerList,
        /// Simulated inference delays in control steps.
        #[arg(long, value_delimiter = ',', default_value = "0,1,2,3,4")]
        delays: Vec<usize>,
        /// The strategies compared at each delay above 0.
        #[arg(long, value_delimiter = ',', default_value = "sync,async,rtc,rtc-step,rtc-inpaint",
              value_parser = clap::builder::PossibleValuesParser::new(diffpolicy::policy::Strategy::NAMES))]
        strategies: Vec<String>,
        /// Episodes per cell (reset seeds from the checkpoint's eval.seed, 100000 for Push-T).
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// libtorch threads.
        #[arg(long, default_value = "2")]
        threads: Threads,
        /// Output folder: one eval.json per cell, summary.md, summary.json and execution.png.
        #[arg(long)]
        out: PathBuf,
    },
    /// One keypoint Push-T episode per execution strategy under one inference delay: the
    /// executed actions over time with the chunk boundaries marked (a PNG and its JSON).
    Boundaries {
        /// A diffpolicy checkpoint trained on keypoint Push-T (diffusion or consistency).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Inference setting (ddpm-N, ddim-N, cm-1, cm-3).
        #[arg(long, default_value = "ddim-10", value_parser = sampler_name)]
        sampler: String,
        /// Simulated inference delay in control steps.
        #[arg(long, default_value_t = 3)]
        delay_steps: usize,
        /// The strategies, one panel each.
        #[arg(long, value_delimiter = ',', default_value = "sync,async,rtc,rtc-step,rtc-inpaint",
              value_parser = clap::builder::PossibleValuesParser::new(diffpolicy::policy::Strategy::NAMES))]
        strategies: Vec<String>,
        /// Reset seed of the episode.
        #[arg(long, default_value_t = 100000)]
        seed: u64,
        /// Control steps shown (the episode may end earlier).
        #[arg(long, default_value_t = 80)]
        steps: usize,
        /// libtorch threads.
        #[arg(long, default_value = "2")]
        threads: Threads,
        /// The PNG; its traces go beside it as .json.
        #[arg(long)]
        out: PathBuf,
    },
    /// The policy server over loopback: round-trip overhead beyond the model's compute (p50/p99),
    /// then a load test of concurrent closed-loop clients (throughput, latency, batch sizes, memory).
    Serve {
        /// Any checkpoint `serve` reads (e.g. the two-camera one from python/make_two_camera_lerobot.py).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Named inference setting for diffpolicy checkpoints (ddim-10, cm-1, …).
        #[arg(long, value_parser = sampler_name)]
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
        /// Soak: this fraction of the load's requests is bad on purpose (NaN, wrong shape, missing
        /// feature, unknown session), counted by status apart from the good ones (0.01 for 1 %).
        #[arg(long, default_value_t = 0.0)]
        bad_fraction: f64,
        /// Soak: tasks opening connections that vanish mid-call and half-open TCP connections.
        #[arg(long, default_value_t = 0)]
        abusers: usize,
        #[command(flatten)]
        runtime: RuntimeArgs,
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
pub(crate) enum DatasetCommand {
    /// Episodes, frames, fps, features and stats of a LeRobot dataset, or the demos, keys, shapes
    /// and masks of a robomimic `.hdf5` file.
    Info {
        /// The dataset root (the folder with meta/info.json) or a robomimic .hdf5 file, as --root or positionally.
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
    /// Converts a diffusion_policy zarr replay buffer to a LeRobot v3.0 dataset (AV1 video), a
    /// LeRobot dataset back to a replay buffer, or a robomimic `.hdf5` file to a replay buffer; the
    /// direction follows the input. Keys map by rule (`img` ⇄ `observation.image`, `K` ⇄
    /// `observation.K`, `action` ⇄ `action`; robomimic: `obs/K` → `data/K`, `actions` →
    /// `data/action`, `actions_abs` → `data/action_abs`, `states` → `data/states`).
    Convert {
        /// A replay buffer (`.zarr` folder), a LeRobot dataset root or a robomimic `.hdf5` file.
        #[arg(long)]
        input: PathBuf,
        /// robomimic: convert only the demos of `mask/<FILTER>` (e.g. `train`).
        #[arg(long)]
        filter: Option<String>,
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
pub(crate) enum PushtCommand {
    /// Differential test against gym-pusht: replay episodes recorded in the reference
    /// (python/pusht_diff_record.py, scripts/pusht-diff.sh) substep by substep from the same reset
    /// seed; report where each first deviates, the jump and both simulators' contacts there.
    Diff {
        /// Recordings: safetensors files, or folders of them.
        #[arg(long, required = true, num_args = 1..)]
        recordings: Vec<PathBuf>,
        /// Deviation (px) beyond which a substep counts as diverged.
        #[arg(long, default_value_t = 1e-9)]
        tolerance: f64,
        /// Where the JSON report goes.
        #[arg(long)]
        out: PathBuf,
    },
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
pub(crate) enum ExportFormat {
    /// A LeRobot diffusion `pretrained_model/` folder.
    Lerobot,
    /// The U-Net as ONNX (opset 17) and a JSON sidecar.
    Onnx,
}

/// A comma-separated list of inference settings (`--samplers ddpm-100,ddim-16,cm-1`), parsed
/// with the command line.
#[derive(Clone, Debug)]
pub(crate) struct SamplerList(pub(crate) Vec<Sampling>);

/// `--samplers`: every name must parse ([`Sampling::parse_list`]).
fn sampler_list(s: &str) -> Result<SamplerList, String> {
    Sampling::parse_list(s).map(SamplerList).map_err(|e| format!("{e:#}"))
}

/// `--execution` and `--delay-steps`: how chunks follow each other when inference takes time.
#[derive(clap::Args, Clone, Debug, Default)]
pub(crate) struct ExecutionArgs {
    /// How chunks follow each other under --delay-steps: sync (the robot waits), async (the next
    /// chunk requested early), rtc (real-time chunking), rtc-step (its guidance clipped per step), rtc-inpaint (its inpainting-only variant),
    /// rtc-trained (a policy trained with policy.prefix_conditioning continues the prefix unguided)
    /// (default: the config's eval.execution, sync; with serve, that of sessions whose Reset
    /// names none).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(diffpolicy::policy::Strategy::NAMES))]
    pub(crate) execution: Option<String>,
    /// Inference delay in control steps: simulated by eval and bench control (default: the
    /// config's eval.delay_steps, 0); with serve, that of sessions whose Reset gives none.
    #[arg(long)]
    pub(crate) delay_steps: Option<usize>,
}

impl ExecutionArgs {
    /// As `eval.*` overrides.
    pub(crate) fn overrides(&self) -> Vec<String> {
        let mut o: Vec<String> = self.execution.iter().map(|e| format!("eval.execution=\"{e}\"")).collect();
        o.extend(self.delay_steps.map(|d| format!("eval.delay_steps={d}")));
        o
    }

    /// Real-time chunking differentiates through the network: with it, `--runtime auto` is tch.
    pub(crate) fn settle_runtime(&self, runtime: &mut RuntimeArgs) {
        if self.execution.as_deref().is_some_and(|e| e.starts_with("rtc")) && runtime.runtime == diffpolicy::policy::Runtime::Auto {
            runtime.runtime = diffpolicy::policy::Runtime::Tch;
        }
    }
}

/// `--runtime` and `--precision`: the engine that runs a diffpolicy checkpoint's inference.
#[derive(clap::Args, Clone, Debug)]
pub(crate) struct RuntimeArgs {
    /// tch (libtorch), native (the libtorch-free runtime: diffusion and BC-MSE on the U-Net or
    /// the transformer, the consistency student; state, cameras or point clouds; our checkpoints
    /// and diffusion_policy's) or auto (native where it runs the checkpoint and matches tch on a
    /// probe chunk, else tch).
    #[arg(long, default_value = "auto", value_parser = runtime_kind)]
    pub(crate) runtime: diffpolicy::policy::Runtime,
    /// The native runtime's weights: f32, bf16 or int8 (bf16 and int8 need --runtime native).
    #[arg(long, default_value = "f32", value_parser = precision)]
    pub(crate) precision: diffpolicy::runtime::Precision,
}

impl RuntimeArgs {
    /// The selection, with the native engine on `threads` threads (0: every core).
    pub(crate) fn selection(&self, threads: usize) -> diffpolicy::policy::RuntimeSelection {
        diffpolicy::policy::RuntimeSelection { runtime: self.runtime, precision: self.precision, threads, ema: true }
    }
}

fn runtime_kind(s: &str) -> Result<diffpolicy::policy::Runtime, String> {
    diffpolicy::policy::Runtime::parse(s).ok_or_else(|| format!("unknown runtime `{s}` (expected tch, native or auto)"))
}

fn precision(s: &str) -> Result<diffpolicy::runtime::Precision, String> {
    diffpolicy::runtime::Precision::parse(s).ok_or_else(|| format!("unknown precision `{s}` (expected f32, bf16 or int8)"))
}

/// `--runtimes`: engines to compare (`tch,native,native-gemm,tract`).
#[derive(Clone, Debug)]
pub(crate) struct RuntimeList(pub(crate) Vec<diffpolicy::bench::policy::Runtime>);

fn runtime_list(s: &str) -> Result<RuntimeList, String> {
    comma_list(s, diffpolicy::bench::policy::Runtime::parse, "runtime", "tch, native, native-gemm or tract").map(RuntimeList)
}

/// A comma-separated list, each name parsed by `parse` (an unknown one is named, with what is expected).
fn comma_list<T>(s: &str, parse: fn(&str) -> Option<T>, what: &str, expected: &str) -> Result<Vec<T>, String> {
    s.split(',').map(|n| parse(n.trim()).ok_or_else(|| format!("unknown {what} `{n}` (expected {expected})"))).collect()
}

/// `--precisions`: weight precisions of the native runtime (`f32,bf16,int8`).
#[derive(Clone, Debug)]
pub(crate) struct PrecisionList(pub(crate) Vec<diffpolicy::runtime::Precision>);

fn precision_list(s: &str) -> Result<PrecisionList, String> {
    comma_list(s, diffpolicy::runtime::Precision::parse, "precision", "f32, bf16 or int8").map(PrecisionList)
}

/// `--sampler` of `eval`: one inference setting ([`Sampling::parse`]).
fn sampling(s: &str) -> Result<Sampling, String> {
    Sampling::parse(s).map_err(|e| format!("{e:#}"))
}

/// `--sampler` of the server: a name that parses, passed on as the server's config spells it.
fn sampler_name(s: &str) -> Result<String, String> {
    Sampling::parse(s).map(|x| x.name()).map_err(|e| format!("{e:#}"))
}

/// A `--threads` count: at least 1 (clap refuses 0 and negative numbers, naming the flag).
pub(crate) type Threads = NonZeroUsize;

/// libtorch's thread count for `n`.
pub(crate) fn torch_threads(n: Threads) -> i32 {
    i32::try_from(n.get()).unwrap_or(i32::MAX)
}

/// Sets libtorch's intra-op threads.
pub(crate) fn set_threads(n: Threads) {
    tch::set_num_threads(torch_threads(n));
}

#[derive(Args)]
pub(crate) struct ConfigArgs {
    /// Built-in preset (`diffpolicy config --list` lists them).
    #[arg(long, default_value = "obstacle")]
    pub(crate) preset: String,
    /// A TOML config file (replaces the preset).
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Override a key, e.g. --set train.steps=500 --set policy.kind=bc_mse
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub(crate) overrides: Vec<String>,
}

impl ConfigArgs {
    pub(crate) fn resolve(&self) -> anyhow::Result<RunConfig> {
        let base = match &self.config {
            Some(path) => RunConfig::from_file(path)?,
            None => RunConfig::preset(&self.preset)?,
        };
        Ok(base.with_overrides(&self.overrides)?)
    }
}

/// `diffpolicy robomimic`: the Python side of the robomimic tasks, run in the robosuite venv.
#[derive(Subcommand, Debug)]
pub(crate) enum RobomimicCommand {
    /// Run a scripted expert on seeds `--seed …` and print its success rate and episode lengths.
    Expert {
        #[arg(long)]
        task: diffpolicy_robomimic::Task,
        /// `ph` (proficient: one strategy) or `mh` (mixed strategies, speeds and corrections).
        #[arg(long, default_value = "ph")]
        style: String,
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Record the expert's demonstrations (successful ones) in robomimic's hdf5 layout.
    Demos {
        #[arg(long)]
        task: diffpolicy_robomimic::Task,
        #[arg(long, default_value = "ph")]
        style: String,
        /// Seeds tried (`--seed`, `--seed + 1`, …); only successes are written.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Also record the task's cameras at 84×84.
        #[arg(long)]
        images: bool,
    },
    /// The bridge's throughput: env steps/s over `--episodes` episodes of small random delta
    /// actions with each worker count in `--workers`, side by side.
    Bench {
        #[arg(long, default_value = "can")]
        task: diffpolicy_robomimic::Task,
        /// Worker counts to compare, e.g. `1,2`.
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        workers: Vec<usize>,
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        /// Control steps per episode (after a 10-step warm-up).
        #[arg(long, default_value_t = 100)]
        steps: usize,
    },
    /// Draw end-effector paths: a demonstration file's under each evaluation's rollouts (the
    /// `eef_paths.json` a robomimic evaluation writes beside its eval.json), a top and a side
    /// view per evaluation: where a regression policy averages multimodal demonstrations.
    Paths {
        /// The robomimic hdf5 file the policies were trained on.
        #[arg(long)]
        demos: PathBuf,
        /// `LABEL=DIR`: an evaluation folder (or its eef_paths.json) and its row's label; repeat
        /// the flag for several methods.
        #[arg(long = "run", required = true)]
        runs: Vec<String>,
        /// Rollouts drawn per evaluation (its first episodes, the same seeds for every method).
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Demonstrations drawn (the file's first).
        #[arg(long, default_value_t = 100)]
        max_demos: usize,
        #[arg(long)]
        title: Option<String>,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// Replay a demo's stored actions from its stored first state and report the deviation.
    Replay {
        file: PathBuf,
        #[arg(long, default_value = "demo_0")]
        demo: String,
    },
}

/// `diffpolicy serve`'s flags (defaults: [`diffpolicy_serve::ServeConfig::default`]).
#[derive(clap::Args, Debug)]
pub(crate) struct ServeArgs {
    /// A diffpolicy .safetensors checkpoint, a LeRobot `pretrained_model/` directory or a diffusion_policy `.ckpt`.
    #[arg(long)]
    pub(crate) checkpoint: PathBuf,
    /// Address to listen on (port 0: any free port; the bound address is printed).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub(crate) listen: std::net::SocketAddr,
    /// Denoising steps per chunk (default: the checkpoint's).
    #[arg(long = "inference-steps", visible_alias = "steps")]
    pub(crate) steps: Option<NonZeroUsize>,
    /// Named inference setting for diffpolicy checkpoints: ddpm-N, ddim-N, cm-1, cm-3, heun.
    #[arg(long, value_parser = sampler_name)]
    pub(crate) sampler: Option<String>,
    /// Most requests served by one network call.
    #[arg(long, default_value_t = 32)]
    pub(crate) max_batch: usize,
    /// Longest wait, in milliseconds, for requests already arriving before a partial batch runs.
    #[arg(long, default_value_t = 2.0)]
    pub(crate) batch_wait_ms: f64,
    /// Requests allowed to wait for the model; more get RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = 256)]
    pub(crate) max_queue: usize,
    /// Open sessions allowed (sessions idle for 10 minutes are evicted to make room).
    #[arg(long, default_value_t = 1024)]
    pub(crate) max_sessions: usize,
    /// Largest request decoded, in bytes.
    #[arg(long, default_value_t = 4 << 20)]
    pub(crate) max_message_bytes: usize,
    /// ACT-style temporal ensembling with this coefficient (ACT uses 0.01): predict at every step
    /// and average the overlapping chunks. Off by default.
    #[arg(long, conflicts_with = "execution")]
    pub(crate) temporal_ensemble: Option<f64>,
    #[command(flatten)]
    pub(crate) execution: ExecutionArgs,
    /// Seed of the noise for requests that bring none.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// libtorch threads for the network (default: libtorch's, one per core).
    #[arg(long)]
    pub(crate) threads: Option<Threads>,
    #[command(flatten)]
    pub(crate) runtime: RuntimeArgs,
    /// Clients and their bearer tokens, one `NAME TOKEN` per line: every call must then send
    /// `authorization: Bearer TOKEN`, and each client gets its own share of --max-sessions.
    #[arg(long)]
    pub(crate) auth_token_file: Option<PathBuf>,
    /// TLS certificate chain (PEM); with --tls-key.
    #[arg(long, requires = "tls_key")]
    pub(crate) tls_cert: Option<PathBuf>,
    /// TLS private key (PEM); with --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub(crate) tls_key: Option<PathBuf>,
}
