//! `diffpolicy-deploy`: the small binary that runs a trained policy without libtorch
//! (diffpolicy-runtime only). Commands:
//!
//! - `predict`: action chunks for the observation windows of a safetensors file, as the main
//!   CLI's `predict` (input `obs` (B, T_o, D_o) raw, for a visuomotor policy `images`
//!   (B, T_o, N, C, H, W) in [0, 1], optional `noise` x_T (B, T, D_a); output
//!   `actions` (B, T_e, D_a) and `action_pred` (B, T, D_a), raw);
//! - `info`: what the checkpoint is, whether the runtime runs it, the CPU and kernel path;
//! - `bench`: batch-1 chunk latency, and the time from process start to the first action.
//!
//! Noise that the input does not give comes from the runtime's own seeded generator, not
//! libtorch's: the same seed gives other draws than `diffpolicy predict`.
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};
use diffpolicy_runtime::cpu::CpuFeatures;
use diffpolicy_runtime::policy::{GaussianNoise, LoadOptions, NativePolicy};
use diffpolicy_runtime::weights::Weights;
use diffpolicy_runtime::{Backend, Precision};
use safetensors::tensor::{Dtype, TensorView};

#[derive(Parser)]
#[command(name = "diffpolicy-deploy", version, about = "Run a diffpolicy checkpoint without libtorch")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct Load {
    /// A diffpolicy training checkpoint (.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Weights: f32, bf16 or int8.
    #[arg(long, default_value = "f32", value_parser = precision)]
    precision: Precision,
    /// Threads (0: every core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Run the live weights instead of the EMA ones.
    #[arg(long)]
    no_ema: bool,
}

#[derive(Subcommand)]
enum Command {
    /// Predict action chunks for the windows of an input safetensors file.
    Predict {
        #[command(flatten)]
        load: Load,
        /// Input safetensors: `obs` (B, T_o, D_o), raw; `images` (B, T_o, N, C, H, W) in [0, 1]
        /// for a policy with cameras; optional `noise` (B, T, D_a).
        #[arg(long)]
        input: PathBuf,
        /// Output safetensors: `actions` (B, T_e, D_a) and `action_pred` (B, T, D_a).
        #[arg(long)]
        output: PathBuf,
        /// Denoising steps (default: the checkpoint's).
        #[arg(long, default_value_t = 0)]
        steps: usize,
        /// Seed of the noise the input does not give.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// What the checkpoint is and how it runs here.
    Info {
        #[command(flatten)]
        load: Load,
    },
    /// Batch-1 chunk latency, and the time from process start to the first action.
    Bench {
        #[command(flatten)]
        load: Load,
        /// Denoising steps (default: the checkpoint's).
        #[arg(long, default_value_t = 0)]
        steps: usize,
        /// Timed chunks.
        #[arg(long, default_value_t = 50)]
        reps: usize,
    },
}

fn precision(s: &str) -> Result<Precision, String> {
    Precision::parse(s).ok_or_else(|| format!("unknown precision `{s}` (expected f32, bf16 or int8)"))
}

fn load(l: &Load) -> anyhow::Result<NativePolicy> {
    let opts = LoadOptions { precision: l.precision, backend: Backend::Native, threads: l.threads, prefer_ema: !l.no_ema };
    Ok(NativePolicy::load(&l.checkpoint, &opts)?)
}

/// Tensor `name` of an input file as f32, with its shape.
fn input_tensor(ws: &Weights, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
    Some((ws.shape(name)?.to_vec(), ws.values(name)?))
}

fn write_outputs(path: &Path, tensors: &[(&str, Vec<usize>, &[f32])]) -> anyhow::Result<()> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
        tensors.iter().map(|(n, s, v)| (n.to_string(), s.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect())).collect();
    let views = bytes
        .iter()
        .map(|(n, s, b)| Ok((n.clone(), TensorView::new(Dtype::F32, s.clone(), b)?)))
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    let data = safetensors::serialize(views, &None::<HashMap<String, String>>)?;
    // Whole or not at all: a temporary file beside the target, then a rename.
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, data).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let t_start = Instant::now();
    match Cli::parse().command {
        Command::Predict { load: l, input, output, steps, seed } => {
            let policy = load(&l)?;
            let bytes = std::fs::read(&input).with_context(|| format!("cannot read {}", input.display()))?;
            let (ws, _) = Weights::from_safetensors(&bytes, &input)?;
            let (shape, obs) = input_tensor(&ws, "obs").with_context(|| format!("{}: no tensor `obs` (B, T_o, D_o)", input.display()))?;
            anyhow::ensure!(
                shape.len() == 3 && shape[1] >= policy.n_obs_steps && shape[2] == policy.obs_dim,
                "{}: `obs` has shape {shape:?}, expected (B, {}, {})",
                input.display(),
                policy.n_obs_steps,
                policy.obs_dim
            );
            let b = shape[0];
            let first = match input_tensor(&ws, "noise") {
                Some((s, v)) => {
                    anyhow::ensure!(s == [b, policy.horizon, policy.action_dim], "{}: `noise` has shape {s:?}, expected ({b}, {}, {})", input.display(), policy.horizon, policy.action_dim);
                    Some(v)
                }
                None => None,
            };
            let images = match (input_tensor(&ws, "images"), policy.image_config()) {
                (Some((s, v)), Some(img)) => {
                    let [c, h, w] = img.encoder.image_shape;
                    let want = [b, shape[1], img.cameras.len(), c, h, w];
                    anyhow::ensure!(s == want, "{}: `images` has shape {s:?}, expected {want:?} (cameras {:?}, values in [0, 1])", input.display(), img.cameras);
                    Some(v)
                }
                (None, Some(img)) => anyhow::bail!("{}: this policy has cameras {:?}: give `images` (B, T_o, N, C, H, W) in [0, 1]", input.display(), img.cameras),
                (Some(_), None) => anyhow::bail!("{}: `images` given, but this policy has no cameras", input.display()),
                (None, None) => None,
            };
            let mut first = first.into_iter();
            let mut g = GaussianNoise::new(seed);
            let chunk = policy.predict_action_images(&obs, images.as_deref(), b, steps, &mut |z: &mut [f32]| match first.next() {
                Some(v) => z.copy_from_slice(&v),
                None => g.fill(z),
            })?;
            write_outputs(
                &output,
                &[
                    ("actions", vec![b, policy.n_action_steps, policy.action_dim], &chunk.action),
                    ("action_pred", vec![b, policy.horizon, policy.action_dim], &chunk.action_pred),
                ],
            )?;
            println!("wrote actions ({b}, {}, {}) to {} ({} weights)", policy.n_action_steps, policy.action_dim, output.display(), policy.precision.name());
        }
        Command::Info { load: l } => {
            let p = load(&l)?;
            println!("checkpoint  {}", l.checkpoint.display());
            println!("policy      {:?} on the U-Net (T={}, T_o={}, T_e={}), obs {} -> action {}", p.kind, p.horizon, p.n_obs_steps, p.n_action_steps, p.obs_dim, p.action_dim);
            if let Some(img) = p.image_config() {
                println!("cameras     {:?}, {:?} frames (C, H, W), ResNet-18 {:?}", img.cameras, img.encoder.image_shape, img.encoder.norm);
            }
            println!("weights     {} ({}), {} steps by default", if p.ema { "EMA" } else { "live" }, p.precision.name(), p.num_inference_steps);
            println!("cpu         {}", CpuFeatures::detect().describe());
        }
        Command::Bench { load: l, steps, reps } => {
            let policy = load(&l)?;
            let obs = vec![0.0f32; policy.n_obs_steps * policy.obs_dim];
            let images = policy.gray_frames();
            let mut g = GaussianNoise::new(0);
            let mut call = || policy.predict_action_images(&obs, images.as_deref(), 1, steps, &mut |z: &mut [f32]| g.fill(z));
            call()?;
            let first_action_ms = t_start.elapsed().as_secs_f64() * 1e3;
            let mut ms = Vec::with_capacity(reps);
            for _ in 0..reps.max(1) {
                let t0 = Instant::now();
                std::hint::black_box(call()?);
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            ms.sort_by(f64::total_cmp);
            println!("cpu: {}", CpuFeatures::detect().describe());
            println!(
                "{}: {} weights, {} threads: start to first action {first_action_ms:.1} ms (load + first chunk); chunk median {:.2} ms, min {:.2} ms over {} calls",
                l.checkpoint.display(),
                l.precision.name(),
                policy.exec().threads(),
                ms[ms.len() / 2],
                ms[0],
                ms.len()
            );
        }
    }
    Ok(())
}
