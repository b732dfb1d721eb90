//! Batch-1 latency of one policy call (one action chunk), for several checkpoints and inference
//! settings measured side by side in one run, as a robot's control loop sees it.
//!
//! Each (checkpoint, setting) pair is timed in `rounds` alternating rounds of `reps` calls after
//! one warm-up call, on a fixed all-zero observation window, with libtorch's generator seeded;
//! the reported figure is the median over rounds of each round's median, so a change of machine
//! load hits every row alike. The first row is the baseline: every row carries
//! `baseline_ms / ms` (above 1 means faster than the baseline).
//!
//! Each checkpoint runs on every runtime asked for: `tch` (libtorch), `native` (the libtorch-free
//! runtime's own kernels, in each asked precision) and `native-gemm` (the runtime's layers on the
//! `gemm` crate's f32 products) and `tract` (the exported ONNX graph on tract, inside the
//! runtime's sampling loop), so the engines are compared side by side in one run. The native
//! runtime runs what it supports (see `diffpolicy_runtime::policy`); other checkpoints and
//! settings get tch rows only.
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::diffusion::TorchNoise;
use crate::policy::{Policy, Sampling};
use crate::runtime::policy::{GaussianNoise, LoadOptions, NativePolicy};
use crate::onnx::tract::TractUnet;
use crate::runtime::checkpoint::Checkpoint;
use crate::runtime::{Backend, Precision};
use crate::train::saved;

/// An inference engine to time.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Runtime {
    /// libtorch through tch (f32).
    Tch,
    /// The libtorch-free runtime on its own kernels.
    Native,
    /// The libtorch-free runtime's layers on the `gemm` crate (f32 only).
    NativeGemm,
    /// The exported ONNX graph on tract (f32), inside the runtime's sampling loop.
    Tract,
}

impl Runtime {
    /// The name used on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Runtime::Tch => "tch",
            Runtime::Native => "native",
            Runtime::NativeGemm => "native-gemm",
            Runtime::Tract => "tract",
        }
    }

    /// Parses `tch`, `native`, `native-gemm` or `tract`.
    pub fn parse(s: &str) -> Option<Self> {
        [Runtime::Tch, Runtime::Native, Runtime::NativeGemm, Runtime::Tract].into_iter().find(|r| r.name() == s)
    }
}

/// A loaded policy on one engine.
enum Engine {
    Tch(Box<Policy>),
    Native(Box<NativePolicy>),
    /// The runtime's sampling loop around tract's plan of the exported graph.
    Tract(Box<NativePolicy>, Box<TractUnet>),
}

impl Engine {
    fn times_ms(&self, steps: usize, reps: usize) -> anyhow::Result<Vec<f64>> {
        match self {
            Engine::Tch(p) => chunk_times_ms(p, steps, reps),
            Engine::Native(p) => native_chunk_times_ms(p, steps, reps, None),
            Engine::Tract(p, net) => native_chunk_times_ms(p, steps, reps, Some(net)),
        }
    }
}

/// As [`chunk_times_ms`] for the native runtime (its own network, or tract's): zero
/// observations, seeded noise.
fn native_chunk_times_ms(policy: &NativePolicy, steps: usize, reps: usize, tract: Option<&TractUnet>) -> anyhow::Result<Vec<f64>> {
    let obs = vec![0.0f32; policy.n_obs_steps * policy.obs_dim];
    let images = policy.gray_frames();
    let mut noise = GaussianNoise::new(0);
    after_warm_up(reps, || {
        let t0 = Instant::now();
        let mut fill = |z: &mut [f32]| noise.fill(z);
        let chunk = match tract {
            None => policy.predict_action_images(&obs, images.as_deref(), 1, steps, &mut fill)?,
            Some(net) => policy.predict_action_with(&obs, None, 1, steps, &mut fill, &mut |x, t, s, cond| {
                net.forward(x, &[t], s.as_ref().map(std::slice::from_ref), cond)
                    .map_err(|e| crate::runtime::RuntimeError::Unsupported(e.to_string()))
            })?,
        };
        std::hint::black_box(&chunk);
        Ok(t0.elapsed().as_secs_f64() * 1e3)
    })
}

/// The native policy of a checkpoint for a setting, or why there is none.
fn native_policy(path: &Path, runtime: Runtime, precision: Precision, s: &Sampling, threads: usize) -> anyhow::Result<(NativePolicy, usize)> {
    let backend = if runtime == Runtime::NativeGemm { Backend::GemmCrate } else { Backend::Native };
    let mut p = NativePolicy::load(path, &LoadOptions { precision, backend, threads, prefer_ema: true })?;
    let steps = match s {
        Sampling::Diffusion(kind, steps) => {
            p.set_sampler(*kind)?;
            steps.unwrap_or(p.num_inference_steps)
        }
        Sampling::Default => p.num_inference_steps,
        Sampling::Consistency { steps, scaled_initial_noise } => {
            // The chain `Policy::apply_sampling` sets.
            crate::policy::sampling::set_native_student_sampling(&mut p, &crate::policy::sampling::student_sampling(*steps), *scaled_initial_noise)?;
            *steps
        }
        other => anyhow::bail!("the native runtime has no `{}` sampler", other.name()),
    };
    Ok((p, steps))
}

/// Median wall time (ms) of one batch-1 policy call on a fixed observation window, after one
/// warm-up call.
pub fn chunk_latency_ms(policy: &Policy, num_inference_steps: usize, reps: usize) -> anyhow::Result<f64> {
    Ok(median(&chunk_times_ms(policy, num_inference_steps, reps)?))
}

/// The wall times (ms) of `reps` batch-1 calls after one warm-up call, in call order.
fn chunk_times_ms(policy: &Policy, num_inference_steps: usize, reps: usize) -> anyhow::Result<Vec<f64>> {
    let (obs, images) = bench_inputs(policy)?;
    after_warm_up(reps, || {
        let t0 = Instant::now();
        let chunk = policy.predict_action(&obs, images.as_ref(), num_inference_steps, &mut TorchNoise)?;
        let _ = chunk.action.f_sum(tch::Kind::Float)?.double_value(&[]);
        Ok(t0.elapsed().as_secs_f64() * 1e3)
    })
}

/// A fixed batch-1 input: zero observations and, for a visuomotor policy, gray frames
/// (1, T_o, N, C, H, W).
fn bench_inputs(policy: &Policy) -> anyhow::Result<(tch::Tensor, Option<tch::Tensor>)> {
    let opts = (tch::Kind::Float, policy.device());
    let to = policy.cfg.n_obs_steps as i64;
    let obs = tch::Tensor::f_zeros([1, to, policy.obs_dim as i64], opts)?;
    let images = match policy.image_config() {
        Some(img) => {
            let [c, h, w] = img.encoder.image_shape;
            Some(tch::Tensor::f_full([1, to, img.cameras.len() as i64, c, h, w], 0.5, opts)?)
        }
        None => None,
    };
    Ok((obs, images))
}

/// `reps` results of `f` after one warm-up call, with libtorch's generator seeded to 0 (and
/// held) so every setting draws the same noise.
fn after_warm_up<T>(reps: usize, mut f: impl FnMut() -> anyhow::Result<T>) -> anyhow::Result<Vec<T>> {
    let _rng = crate::torch_rng_lock();
    tch::manual_seed(0);
    f()?;
    (0..reps.max(1)).map(|_| f()).collect()
}

/// The median of a non-empty list (the upper one of an even count), NaN when empty.
pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// One timed (checkpoint, inference setting) pair.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct LatencyRow {
    pub checkpoint: PathBuf,
    /// `tch`, `native` or `native-gemm`.
    #[serde(default = "tch_name")]
    pub runtime: String,
    /// The weights' precision (`f32`, `bf16`, `int8`).
    #[serde(default = "f32_name")]
    pub precision: String,
    /// The policy kind (`diffusion`, `consistency`, …).
    pub kind: String,
    /// The inference setting (`ddim-10`, `cm-1`, …; `default` for a kind's configured one).
    pub sampler: String,
    pub params: i64,
    /// Median over rounds of each round's median, milliseconds per call.
    pub ms: f64,
    /// The fastest call seen, milliseconds.
    pub ms_min: f64,
    /// Actions one call yields (T_e for chunked policies, 1 for the recurrent one).
    pub actions_per_call: usize,
    /// The first row's `ms` divided by this row's.
    pub speedup_vs_first: f64,
    /// Image and point-cloud policies: median milliseconds of a call spent encoding the camera
    /// frames or point clouds (once per call) and in the denoising loop after it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder_ms: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub denoise_ms: Option<f64>,
}

fn tch_name() -> String {
    "tch".into()
}

fn f32_name() -> String {
    "f32".into()
}

/// Median (encoder, denoising) milliseconds of an image or point-cloud policy's batch-1 call.
fn split_ms(policy: &Policy, num_inference_steps: usize, reps: usize) -> anyhow::Result<Option<(f64, f64)>> {
    let (obs, images) = bench_inputs(policy)?;
    let Some(p) = policy.unet() else { return Ok(None) };
    if images.is_none() && policy.cfg.point_cloud.is_none() {
        return Ok(None);
    }
    let splits = after_warm_up(reps, || p.time_split(&obs, images.as_ref(), num_inference_steps, &mut TorchNoise))?;
    let ms = |part: fn(&(f64, f64)) -> f64| median(&splits.iter().map(|s| part(s) * 1e3).collect::<Vec<_>>());
    Ok(Some((ms(|s| s.0), ms(|s| s.1))))
}

/// What to time.
pub struct LatencyOptions {
    pub checkpoints: Vec<PathBuf>,
    /// Settings per checkpoint, each used where it applies (see [`Sampling::for_kind`]).
    pub samplers: Vec<Sampling>,
    pub rounds: usize,
    pub reps: usize,
    /// Engines, each timed on every checkpoint and setting it runs.
    pub runtimes: Vec<Runtime>,
    /// Weight precisions of the native runtime (tch and native-gemm run f32).
    pub precisions: Vec<Precision>,
    /// The native runtime's threads (tch's are set globally).
    pub threads: usize,
}

/// Loads every checkpoint (EMA weights where kept) and times each applicable setting.
///
/// # Errors
/// A checkpoint that does not load, or a policy call that fails.
pub fn run(opts: &LatencyOptions) -> anyhow::Result<Vec<LatencyRow>> {
    anyhow::ensure!(!opts.checkpoints.is_empty(), "bench policy: give at least one --checkpoint");
    anyhow::ensure!(!opts.runtimes.is_empty(), "bench policy: give at least one runtime");
    struct Case {
        path: PathBuf,
        runtime: Runtime,
        precision: Precision,
        engine: Engine,
        sampling: Sampling,
        steps: usize,
        kind: String,
        params: i64,
        actions_per_call: usize,
    }
    let mut cases: Vec<Case> = Vec::new();
    for path in &opts.checkpoints {
        let (_, cfg, _) = saved::load_policy(path, true)?;
        for s in Sampling::for_kind(&opts.samplers, cfg.policy.kind) {
            // One policy per setting, so that switching settings between rounds costs nothing.
            let (mut policy, _, _) = saved::load_policy(path, true)?;
            let steps = policy.apply_sampling(&s, cfg.eval.num_inference_steps)?;
            let (kind, params) = (policy.kind().name().to_string(), policy.num_params());
            let actions_per_call = if policy.is_recurrent() { 1 } else { policy.cfg.n_action_steps };
            let mut policy = Some(policy);
            for &runtime in &opts.runtimes {
                let precisions = if runtime == Runtime::Native { opts.precisions.clone() } else { vec![Precision::F32] };
                for precision in precisions {
                    let (engine, steps) = match runtime {
                        Runtime::Tch => match policy.take() {
                            Some(p) => (Engine::Tch(Box::new(p)), steps),
                            None => continue,
                        },
                        _ => match native_policy(path, runtime, precision, &s, opts.threads) {
                            Ok((p, native_steps)) => {
                                let engine = match runtime {
                                    Runtime::Tract => match Checkpoint::read(path, true).map_err(anyhow::Error::from).and_then(|ck| Ok(TractUnet::new(ck, 1)?)) {
                                        Ok(net) => Engine::Tract(Box::new(p), Box::new(net)),
                                        Err(e) => {
                                            eprintln!("{} {}: no tract row: {e:#}", short(path), s.name());
                                            continue;
                                        }
                                    },
                                    _ => Engine::Native(Box::new(p)),
                                };
                                (engine, if native_steps == 0 { steps } else { native_steps })
                            }
                            Err(e) => {
                                eprintln!("{} {}: no {} row: {e:#}", short(path), s.name(), runtime.name());
                                continue;
                            }
                        },
                    };
                    cases.push(Case { path: path.clone(), runtime, precision, engine, sampling: s.clone(), steps, kind: kind.clone(), params, actions_per_call });
                }
            }
        }
    }
    anyhow::ensure!(!cases.is_empty(), "bench policy: no runtime runs these checkpoints");
    let mut round_medians = vec![Vec::new(); cases.len()];
    let mut mins = vec![f64::INFINITY; cases.len()];
    for _ in 0..opts.rounds.max(1) {
        for (k, c) in cases.iter().enumerate() {
            // A pause between rows: libtorch's OpenMP workers spin for a while after their last
            // parallel region, and would take the core of the next row (a native one runs 2× slower
            // right after tch rows without it). Sleeping workers cost nothing.
            std::thread::sleep(std::time::Duration::from_millis(300));
            let times = c.engine.times_ms(c.steps, opts.reps)?;
            mins[k] = times.iter().copied().fold(mins[k], f64::min);
            round_medians[k].push(median(&times));
        }
    }
    let ms: Vec<f64> = round_medians.iter().map(|m| median(m)).collect();
    let splits = cases
        .iter()
        .map(|c| match &c.engine {
            Engine::Tch(p) => split_ms(p, c.steps, opts.reps),
            Engine::Native(_) | Engine::Tract(..) => Ok(None),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(cases
        .iter()
        .enumerate()
        .map(|(k, c)| LatencyRow {
            encoder_ms: splits[k].map(|(e, _)| e),
            denoise_ms: splits[k].map(|(_, d)| d),
            checkpoint: c.path.clone(),
            runtime: c.runtime.name().to_string(),
            precision: c.precision.name().to_string(),
            kind: c.kind.clone(),
            sampler: c.sampling.name(),
            params: c.params,
            ms: ms[k],
            ms_min: mins[k],
            actions_per_call: c.actions_per_call,
            speedup_vs_first: ms[0] / ms[k],
        })
        .collect())
}

/// The rows as a Markdown table.
pub fn table(rows: &[LatencyRow]) -> String {
    let mut s = String::from(
        "| checkpoint | kind | sampler | runtime | weights | params | ms per call (median) | min | actions per call | speed-up vs first row | obs encoder / denoising ms |\n|---|---|---|---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let split = match (r.encoder_ms, r.denoise_ms) {
            (Some(e), Some(d)) => format!("{e:.2} / {d:.2}"),
            _ => "—".into(),
        };
        s += &format!(
            "| {} | {} | {} | {} | {} | {:.2}M | {:.2} | {:.2} | {} | {:.2}× | {split} |\n",
            short(&r.checkpoint),
            r.kind,
            r.sampler,
            r.runtime,
            r.precision,
            r.params as f64 / 1e6,
            r.ms,
            r.ms_min,
            r.actions_per_call,
            r.speedup_vs_first
        );
    }
    s
}

/// `runs/NAME/checkpoints/latest.safetensors` → `runs/NAME`; other paths as they are.
pub(crate) fn short(p: &Path) -> String {
    match (p.file_name().and_then(|f| f.to_str()), p.parent()) {
        (Some(_), Some(dir)) if dir.ends_with("checkpoints") => dir.parent().unwrap_or(dir).display().to_string(),
        _ => p.display().to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_short_names() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 3.0);
        assert!(median(&[]).is_nan());
        assert_eq!(short(Path::new("runs/a/checkpoints/latest.safetensors")), "runs/a");
        assert_eq!(short(Path::new("x/model.safetensors")), "x/model.safetensors");
    }
}
