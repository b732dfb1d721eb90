//! CPU benchmark of the Push-T low-dim `ConditionalUnet1D` (Chi et al. 2023) against PyTorch eager.
//!
//! For input 2, global cond 40, dims 256/512/1024, kernel 5, FiLM scale, horizon 16 (step-embedding
//! width `dsed`, 128 by default as in `diffusion_policy`'s Push-T yaml), it times, with
//! `tch::set_num_threads(threads)`, the median over `reps` runs after `warmup` untimed ones of:
//! - `forward_b1`: one no-grad forward at batch 1;
//! - `ddim10_b1`: a DDIM-10 action-chunk prediction at batch 1: x_T ~ N(0, I), then 10 × (forward +
//!   [`crate::diffusion::Scheduler`] DDIM step; epsilon prediction, clip_sample, set_alpha_to_one,
//!   η = 0, squaredcos_cap_v2, 100 training steps);
//! - `train_b64`: a training step at batch `train_batch`: add_noise, forward, MSE loss, backward,
//!   AdamW step (lr 1e-4, betas (0.95, 0.999), wd 1e-6; our [`crate::nn::optim::AdamW`], the
//!   one training uses), zero_grad.
//!
//! `python/bench_unet.py` does the same in plain PyTorch (the same architecture written out in
//! the script); [`run_unet_bench`] can run it with the given interpreter, alternating Rust and
//! Python rounds so that a change of machine load hits both, and reports the ratios Rust / Python
//! (below 1 means Rust is faster).
use crate::diffusion::{SamplerKind, Scheduler, SchedulerConfig, TorchNoise};
use crate::nn::{count_parameters, ConditionalUnet1D, ConditionalUnet1DConfig};
use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Instant;
use tch::nn::VarStore;
use tch::{Device, Kind, Reduction, Tensor};

/// What to time and how.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BenchOptions {
    /// libtorch intra-op threads (both sides).
    pub threads: i32,
    /// Untimed runs before the batch-1 measurements.
    pub warmup: usize,
    /// Timed runs for the batch-1 measurements.
    pub reps: usize,
    /// Untimed training steps.
    pub train_warmup: usize,
    /// Timed training steps.
    pub train_reps: usize,
    /// Diffusion-step embedding width (128: DP's Push-T yaml; 256: the constructor default).
    pub dsed: i64,
    /// Action horizon T.
    pub horizon: i64,
    /// Batch size of the training step.
    pub train_batch: i64,
    /// Skip the training-step measurement.
    pub skip_train: bool,
    /// Python interpreter with torch; `None` skips the PyTorch side.
    pub python: Option<PathBuf>,
    /// The PyTorch benchmark script.
    pub script: PathBuf,
    /// Alternating Rust / Python rounds; the report takes the median over rounds of each
    /// round's median.
    pub rounds: usize,
    /// Measure the calling thread's CPU time (Linux `/proc/thread-self/schedstat`; Python
    /// `time.thread_time_ns`) instead of wall-clock time. Meaningful with `threads = 1`, where
    /// libtorch runs every kernel (and CPU autograd) on the calling thread: it then ignores time
    /// spent preempted, which makes the comparison robust on a loaded machine.
    pub cpu_time: bool,
}

impl Default for BenchOptions {
    fn default() -> Self {
        let python = std::env::var_os("HOME")
            .map(|h| PathBuf::from(h).join(".cache/diffpolicy/venv-torch-2.15.0/bin/python"));
        Self {
            threads: 2,
            warmup: 3,
            reps: 20,
            train_warmup: 2,
            train_reps: 5,
            dsed: 128,
            horizon: 16,
            train_batch: 64,
            skip_train: false,
            python,
            script: crate::fixtures::workspace_root().join("python").join("bench_unet.py"),
            rounds: 1,
            cpu_time: false,
        }
    }
}

/// One implementation's timings (milliseconds; `*_ms` medians, `*_min_ms` minima). In a
/// combined summary, `*_ms` is the median of the round medians, `*_min_ms` the minimum over all
/// runs, and the samples are all rounds' runs concatenated.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Timings {
    /// "tch" or "pytorch-eager".
    #[serde(rename = "impl")]
    pub implementation: String,
    /// Parameter count of the timed network.
    pub params: i64,
    /// Threads actually in use.
    pub threads: i64,
    /// Batch-1 forward, median.
    pub forward_b1_ms: f64,
    /// Batch-1 forward, minimum.
    pub forward_b1_min_ms: f64,
    /// DDIM-10 chunk prediction at batch 1, median.
    pub ddim10_b1_ms: f64,
    /// DDIM-10 chunk prediction at batch 1, minimum.
    pub ddim10_b1_min_ms: f64,
    /// Training step, median (absent when skipped).
    pub train_b64_ms: Option<f64>,
    /// Training step, minimum.
    pub train_b64_min_ms: Option<f64>,
    /// Every timed run of the batch-1 forward.
    pub forward_b1_samples_ms: Vec<f64>,
    /// Every timed DDIM-10 run.
    pub ddim10_b1_samples_ms: Vec<f64>,
    /// Every timed training step.
    pub train_b64_samples_ms: Vec<f64>,
}

/// Rust / Python for each measurement (median of round medians; below 1: Rust faster).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Ratios {
    /// Batch-1 forward.
    pub forward_b1: f64,
    /// DDIM-10 chunk prediction.
    pub ddim10_b1: f64,
    /// Training step.
    pub train_b64: Option<f64>,
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BenchReport {
    /// The options used.
    pub options: BenchOptions,
    /// The network timed.
    pub config: ConditionalUnet1DConfig,
    /// Rust (tch) timings, per round.
    pub rust_rounds: Vec<Timings>,
    /// PyTorch timings, per round (empty when skipped).
    pub python_rounds: Vec<Timings>,
    /// Median over rounds of the Rust round medians.
    pub rust: Timings,
    /// Median over rounds of the Python round medians.
    pub python: Option<Timings>,
    /// Rust / Python.
    pub ratios: Option<Ratios>,
    /// The Python side's torch version.
    pub python_torch: Option<String>,
}

impl BenchReport {
    /// A human-readable side-by-side table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "ConditionalUnet1D Push-T lowdim (dsed {}, dims {:?}, k {}, T {}), {} threads, {} round(s), {} in ms\n",
            self.config.diffusion_step_embed_dim,
            self.config.down_dims,
            self.config.kernel_size,
            self.options.horizon,
            self.options.threads,
            self.rust_rounds.len(),
            if self.options.cpu_time { "calling-thread CPU time" } else { "wall-clock time" }
        );
        s.push_str(&format!("{:<28}{:>12}{:>12}{:>10}\n", "measurement", "tch", "pytorch", "ratio"));
        let py = self.python.as_ref();
        let row = |name: &str, r: Option<f64>, p: Option<f64>| {
            let f = |v: Option<f64>| v.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into());
            let ratio = match (r, p) {
                (Some(r), Some(p)) if p > 0.0 => format!("{:.3}", r / p),
                _ => "-".into(),
            };
            format!("{name:<28}{:>12}{:>12}{ratio:>10}\n", f(r), f(p))
        };
        s.push_str(&row("forward b1", Some(self.rust.forward_b1_ms), py.map(|p| p.forward_b1_ms)));
        s.push_str(&row("forward b1 (min)", Some(self.rust.forward_b1_min_ms), py.map(|p| p.forward_b1_min_ms)));
        s.push_str(&row("DDIM-10 chunk b1", Some(self.rust.ddim10_b1_ms), py.map(|p| p.ddim10_b1_ms)));
        s.push_str(&row("DDIM-10 chunk b1 (min)", Some(self.rust.ddim10_b1_min_ms), py.map(|p| p.ddim10_b1_min_ms)));
        let tb = self.options.train_batch;
        s.push_str(&row(&format!("train step b{tb}"), self.rust.train_b64_ms, py.and_then(|p| p.train_b64_ms)));
        s.push_str(&row(&format!("train step b{tb} (min)"), self.rust.train_b64_min_ms, py.and_then(|p| p.train_b64_min_ms)));
        s
    }
}

fn median(v: &[f64]) -> f64 {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

/// The calling thread's CPU time in ms (Linux: `sum_exec_runtime` from `/proc/thread-self/schedstat`).
fn thread_cpu_ms() -> anyhow::Result<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").context("reading /proc/thread-self/schedstat (needed for cpu_time)")?;
    let ns: u64 = s.split_whitespace().next().context("empty schedstat")?.parse().context("parsing schedstat")?;
    Ok(ns as f64 * 1e-6)
}

fn time_ms(cpu_time: bool, warmup: usize, reps: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<Vec<f64>> {
    for _ in 0..warmup {
        f()?;
    }
    let mut out = Vec::with_capacity(reps);
    for _ in 0..reps {
        if cpu_time {
            let c0 = thread_cpu_ms()?;
            f()?;
            out.push(thread_cpu_ms()? - c0);
        } else {
            let t0 = Instant::now();
            f()?;
            out.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(out)
}

/// The Push-T low-dim network timed by the benchmark.
pub fn bench_config(opts: &BenchOptions) -> ConditionalUnet1DConfig {
    ConditionalUnet1DConfig::pusht_lowdim(opts.dsed)
}

/// One round of the Rust timings.
pub fn run_rust_round(opts: &BenchOptions) -> anyhow::Result<Timings> {
    tch::set_num_threads(opts.threads);
    tch::manual_seed(0);
    let cfg = bench_config(opts);
    let dev = Device::Cpu;
    let vs = VarStore::new(dev);
    let net = ConditionalUnet1D::new(&vs.root(), &cfg)?;
    let sched = Scheduler::new(&SchedulerConfig { sampler: SamplerKind::Ddim, num_inference_steps: Some(10), ..SchedulerConfig::default() })?;
    let (t, g) = (opts.horizon, cfg.global_cond_dim.unwrap_or(0));
    let da = cfg.input_dim;

    let x1 = Tensor::f_randn([1, t, da], (Kind::Float, dev))?;
    let g1 = Tensor::f_randn([1, g], (Kind::Float, dev))?;
    let fwd = tch::no_grad(|| {
        time_ms(opts.cpu_time, opts.warmup, opts.reps, || {
            let _y = net.forward(&x1, &Tensor::from_slice(&[50i64]), Some(&g1))?;
            Ok(())
        })
    })?;
    let timesteps = sched.f_timesteps(10)?;
    let ddim = tch::no_grad(|| {
        time_ms(opts.cpu_time, opts.warmup, opts.reps, || {
            let mut x = Tensor::f_randn([1, t, da], (Kind::Float, dev))?;
            for &ts in &timesteps {
                let eps = net.forward(&x, &Tensor::from_slice(&[ts]), Some(&g1))?;
                x = sched.f_step(&eps, ts, &x, 10, &mut TorchNoise)?;
            }
            Ok(())
        })
    })?;

    let train = if opts.skip_train {
        Vec::new()
    } else {
        let b = opts.train_batch;
        let mut opt = crate::nn::optim::AdamW::for_var_store(crate::nn::optim::AdamWConfig::default(), &vs);
        let x0 = Tensor::f_randn([b, t, da], (Kind::Float, dev))?.f_clamp(-1.0, 1.0)?;
        let noise = Tensor::f_randn([b, t, da], (Kind::Float, dev))?;
        let ts = Tensor::f_randint(100, [b], (Kind::Int64, dev))?;
        let gc = Tensor::f_randn([b, g], (Kind::Float, dev))?;
        time_ms(opts.cpu_time, opts.train_warmup, opts.train_reps, || {
            let noisy = sched.f_add_noise(&x0, &noise, &ts)?;
            let loss = net.forward(&noisy, &ts, Some(&gc))?.f_mse_loss(&noise, Reduction::Mean)?;
            opt.zero_grad();
            loss.f_backward()?;
            opt.step(1e-4);
            Ok(())
        })?
    };
    let train_med = (!train.is_empty()).then(|| median(&train));
    let train_min = (!train.is_empty()).then(|| min(&train));
    Ok(Timings {
        implementation: "tch".into(),
        params: count_parameters(&vs),
        threads: tch::get_num_threads() as i64,
        forward_b1_ms: median(&fwd),
        forward_b1_min_ms: min(&fwd),
        ddim10_b1_ms: median(&ddim),
        ddim10_b1_min_ms: min(&ddim),
        train_b64_ms: train_med,
        train_b64_min_ms: train_min,
        forward_b1_samples_ms: fwd,
        ddim10_b1_samples_ms: ddim,
        train_b64_samples_ms: train,
    })
}

/// One round of the PyTorch timings: runs `opts.script` with `opts.python`, returning its JSON
/// and the torch version it reports.
pub fn run_python_round(opts: &BenchOptions) -> anyhow::Result<(Timings, Option<String>)> {
    let python = opts.python.as_ref().context("no Python interpreter configured")?;
    let mut cmd = std::process::Command::new(python);
    cmd.arg(&opts.script)
        .args(["--threads", &opts.threads.to_string()])
        .args(["--warmup", &opts.warmup.to_string(), "--reps", &opts.reps.to_string()])
        .args(["--train-warmup", &opts.train_warmup.to_string(), "--train-reps", &opts.train_reps.to_string()])
        .args(["--dsed", &opts.dsed.to_string(), "--horizon", &opts.horizon.to_string()])
        .args(["--train-batch", &opts.train_batch.to_string()]);
    if opts.skip_train {
        cmd.arg("--skip-train");
    }
    if opts.cpu_time {
        cmd.arg("--cpu-time");
    }
    let out = cmd.output().with_context(|| format!("running {} {}", python.display(), opts.script.display()))?;
    if !out.status.success() {
        bail!("{} {} failed ({}): {}", python.display(), opts.script.display(), out.status, String::from_utf8_lossy(&out.stderr));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().rev().find(|l| l.trim_start().starts_with('{')).context("the Python benchmark printed no JSON")?;
    let v: serde_json::Value = serde_json::from_str(line).context("parsing the Python benchmark's JSON")?;
    let torch = v.get("torch").and_then(|t| t.as_str()).map(str::to_string);
    let t: Timings = serde_json::from_value(v).context("reading the Python benchmark's timings")?;
    Ok((t, torch))
}

fn combine(rounds: &[Timings]) -> Timings {
    let m = |f: &dyn Fn(&Timings) -> f64| median(&rounds.iter().map(f).collect::<Vec<_>>());
    let mo = |f: &dyn Fn(&Timings) -> Option<f64>| {
        let v: Vec<f64> = rounds.iter().filter_map(f).collect();
        (!v.is_empty()).then(|| median(&v))
    };
    let cat = |f: &dyn Fn(&Timings) -> &Vec<f64>| rounds.iter().flat_map(|r| f(r).iter().copied()).collect::<Vec<_>>();
    let first = rounds.first().cloned().unwrap_or_default();
    Timings {
        implementation: first.implementation,
        params: first.params,
        threads: first.threads,
        forward_b1_ms: m(&|r| r.forward_b1_ms),
        forward_b1_min_ms: min(&cat(&|r| &r.forward_b1_samples_ms)),
        ddim10_b1_ms: m(&|r| r.ddim10_b1_ms),
        ddim10_b1_min_ms: min(&cat(&|r| &r.ddim10_b1_samples_ms)),
        train_b64_ms: mo(&|r| r.train_b64_ms),
        train_b64_min_ms: mo(&|r| r.train_b64_min_ms).map(|_| min(&cat(&|r| &r.train_b64_samples_ms))),
        forward_b1_samples_ms: cat(&|r| &r.forward_b1_samples_ms),
        ddim10_b1_samples_ms: cat(&|r| &r.ddim10_b1_samples_ms),
        train_b64_samples_ms: cat(&|r| &r.train_b64_samples_ms),
    }
}

/// Runs `opts.rounds` alternating rounds (Rust, then Python when `opts.python` is set) and
/// summarizes them.
pub fn run_unet_bench(opts: &BenchOptions) -> anyhow::Result<BenchReport> {
    if opts.rounds == 0 || opts.reps == 0 || (!opts.skip_train && opts.train_reps == 0) {
        bail!("rounds, reps and train_reps must be at least 1");
    }
    let mut rust_rounds = Vec::new();
    let mut python_rounds = Vec::new();
    let mut python_torch = None;
    for round in 0..opts.rounds {
        rust_rounds.push(run_rust_round(opts)?);
        let r = &rust_rounds[round];
        eprintln!("round {}/{}: tch forward {:.2} ms, ddim10 {:.2} ms, train {:?} ms", round + 1, opts.rounds, r.forward_b1_ms, r.ddim10_b1_ms, r.train_b64_ms);
        if opts.python.is_some() {
            let (t, v) = run_python_round(opts)?;
            if t.params != rust_rounds[0].params {
                bail!("the Python network has {} parameters, the Rust one {}", t.params, rust_rounds[0].params);
            }
            eprintln!("round {}/{}: pytorch forward {:.2} ms, ddim10 {:.2} ms, train {:?} ms", round + 1, opts.rounds, t.forward_b1_ms, t.ddim10_b1_ms, t.train_b64_ms);
            python_rounds.push(t);
            python_torch = v;
        }
    }
    let rust = combine(&rust_rounds);
    let python = (!python_rounds.is_empty()).then(|| combine(&python_rounds));
    let ratios = python.as_ref().map(|p| Ratios {
        forward_b1: rust.forward_b1_ms / p.forward_b1_ms,
        ddim10_b1: rust.ddim10_b1_ms / p.ddim10_b1_ms,
        train_b64: match (rust.train_b64_ms, p.train_b64_ms) {
            (Some(r), Some(p)) => Some(r / p),
            _ => None,
        },
    });
    Ok(BenchReport { options: opts.clone(), config: bench_config(opts), rust_rounds, python_rounds, rust, python, ratios, python_torch })
}
