//! Which engine runs a policy's inference: libtorch (tch, every kind) or the libtorch-free
//! runtime (`diffpolicy_runtime`: diffusion, BC-MSE and the consistency student on the U-Net,
//! with low-dimensional observations or cameras, f32 / bf16 / int8 weights).
//!
//! [`Policy::select_runtime`] attaches the native engine to a loaded policy; from then on
//! [`Policy::predict_action`] runs on it, with the noise still drawn from the caller's
//! [`NoiseSource`] (x_T first, then each step's z, in the tensor policy's shapes), so the two
//! engines sample from the same draws and a seeded evaluation compares them on equal terms.
//!
//! `auto` (the default of `predict`, `eval`, `serve`) takes the native engine in f32 when it runs
//! the checkpoint and its chunk on a probe window matches tch's to [`AUTO_PARITY`]; otherwise tch,
//! saying why. bf16 and int8 are never chosen automatically: they change the numbers (see
//! docs/PERFORMANCE.md for by how much).
use std::path::Path;

use tch::{Device, Kind, Tensor};

use super::diffusion::ActionChunk;
use super::dispatch::Policy;
use crate::diffusion::{NoiseSource, ReplayNoise};
use diffpolicy_runtime::policy::{GaussianNoise, LoadOptions, NativePolicy};
use diffpolicy_runtime::{Backend, Precision};

/// The largest relative difference (max |native − tch| / max |tch|) of the probe chunk for which
/// `auto` runs the native engine: 10× the sampler loops' parity tolerance.
pub const AUTO_PARITY: f64 = 1e-4;

/// The engine asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Runtime {
    /// libtorch through tch.
    Tch,
    /// The libtorch-free runtime (an error where it cannot run the checkpoint).
    Native,
    /// Native in f32 where it runs the checkpoint and passes the probe, else tch.
    Auto,
}

impl Runtime {
    /// Parses `tch`, `native` or `auto`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "tch" => Some(Runtime::Tch),
            "native" => Some(Runtime::Native),
            "auto" => Some(Runtime::Auto),
            _ => None,
        }
    }

    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Runtime::Tch => "tch",
            Runtime::Native => "native",
            Runtime::Auto => "auto",
        }
    }
}

/// What to run inference on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RuntimeSelection {
    pub runtime: Runtime,
    /// The native engine's weights (tch runs f32; a non-f32 precision needs `native`).
    pub precision: Precision,
    /// The native engine's threads (0: the available cores).
    pub threads: usize,
    /// Whether the tensor policy holds the checkpoint's EMA weights (where it has them), so that
    /// the native engine loads the same ones.
    pub ema: bool,
}

impl Default for RuntimeSelection {
    fn default() -> Self {
        Self { runtime: Runtime::Auto, precision: Precision::F32, threads: 0, ema: true }
    }
}

/// The engine a policy runs on, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineInfo {
    /// `tch` or `native`.
    pub runtime: &'static str,
    pub precision: Precision,
    /// Why (for `auto`), or what was asked.
    pub reason: String,
}

impl std::fmt::Display for EngineInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} runtime, {} weights ({})", self.runtime, self.precision.name(), self.reason)
    }
}

impl Policy {
    /// Attaches the engine `sel` asks for to this policy, loaded from `path`.
    ///
    /// # Errors
    /// `native` on a checkpoint the runtime cannot run (naming what it lacks), or a non-f32
    /// precision with `tch` or `auto`.
    pub fn select_runtime(&mut self, path: &Path, sel: &RuntimeSelection) -> anyhow::Result<EngineInfo> {
        self.native = None;
        let (native, info) = choose_engine(sel, || self.load_native(path, sel), |n| self.probe(n))?;
        self.native = native.map(Box::new);
        Ok(info)
    }

    /// The engine [`Self::predict_action`] runs on.
    pub fn engine(&self) -> (&'static str, Precision) {
        match &self.native {
            Some(n) => ("native", n.precision),
            None => ("tch", Precision::F32),
        }
    }

    fn load_native(&self, path: &Path, sel: &RuntimeSelection) -> anyhow::Result<NativePolicy> {
        anyhow::ensure!(self.device() == Device::Cpu, "the native runtime runs on the CPU; this policy is on {:?}", self.device());
        let mut n = NativePolicy::load(path, &LoadOptions { precision: sel.precision, backend: Backend::Native, threads: sel.threads, prefer_ema: sel.ema })?;
        // The tensor policy's settings rule: its scheduler (a sampler switched by `--sampler`)
        // and its meaning of 0 steps (the scheduler's default).
        n.set_scheduler_config(&self.cfg.scheduler)?;
        n.num_inference_steps = 0;
        anyhow::ensure!(
            (n.obs_dim, n.action_dim, n.horizon) == (self.obs_dim, self.action_dim, self.cfg.horizon),
            "internal: the native policy's dimensions differ from the tensor policy's"
        );
        Ok(n)
    }

    /// max |native − tch| / max |tch| of one chunk ([`PROBE_STEPS`] denoising steps) on a probe
    /// window.
    fn probe(&self, native: &NativePolicy) -> anyhow::Result<f64> {
        let (to, d, h, da) = (self.cfg.n_obs_steps, self.obs_dim, self.cfg.horizon, self.action_dim);
        let obs = probe_values(to * d);
        let steps = PROBE_STEPS.min(self.cfg.scheduler.num_train_timesteps);
        let draws = probe_draws(steps, h * da);
        let mut replay = ReplayNoise::new(draws.iter().map(|v| Tensor::from_slice(v).reshape([1, h as i64, da as i64])).collect());
        let obs_t = Tensor::from_slice(&obs).reshape([1, to as i64, d as i64]);
        let images = native.image_config().map(|img| {
            let [c, hh, ww] = img.encoder.image_shape;
            let v = probe_frames(img.cameras.len() * c * hh * ww * to);
            (v, [1, to as i64, img.cameras.len() as i64, c as i64, hh as i64, ww as i64])
        });
        let images_t = images.as_ref().map(|(v, shape)| Tensor::from_slice(v).reshape(shape));
        let want = self.model.predict_action(&obs_t, images_t.as_ref(), steps, &mut replay)?;
        let want = Vec::<f32>::try_from(&want.action_pred.f_flatten(0, -1)?.f_contiguous()?)?;
        let mut it = draws.iter();
        let got = native.predict_action_images(&obs, images.as_ref().map(|(v, _)| v.as_slice()), 1, steps, &mut |z: &mut [f32]| match it.next() {
            Some(v) => z.copy_from_slice(v),
            None => z.fill(0.0),
        })?;
        Ok(relative_deviation(&got.action_pred, &want))
    }
}

/// The engine `sel` asks for, given how to load the native one and how to measure its probe
/// chunk against tch's (max |native − tch| / max |tch|): the native policy to run (None: tch),
/// and why. Every policy type that can run natively selects its engine through this one rule.
///
/// # Errors
/// `native` where `load` fails (naming what the runtime lacks), or a non-f32 precision with
/// `tch` or `auto`.
pub fn choose_engine(
    sel: &RuntimeSelection,
    load: impl FnOnce() -> anyhow::Result<NativePolicy>,
    probe: impl FnOnce(&NativePolicy) -> anyhow::Result<f64>,
) -> anyhow::Result<(Option<NativePolicy>, EngineInfo)> {
    let tch = |reason: String| EngineInfo { runtime: "tch", precision: Precision::F32, reason };
    match sel.runtime {
        Runtime::Tch => {
            anyhow::ensure!(sel.precision == Precision::F32, "--precision {} needs --runtime native (tch runs f32 weights)", sel.precision.name());
            Ok((None, tch("asked for".into())))
        }
        Runtime::Native => Ok((Some(load()?), EngineInfo { runtime: "native", precision: sel.precision, reason: "asked for".into() })),
        Runtime::Auto => {
            anyhow::ensure!(sel.precision == Precision::F32, "--precision {} needs --runtime native (auto picks f32 only)", sel.precision.name());
            let native = match load() {
                Ok(n) => n,
                Err(e) => return Ok((None, tch(format!("{e:#}")))),
            };
            let dev = probe(&native)?;
            if dev <= AUTO_PARITY {
                Ok((Some(native), EngineInfo { runtime: "native", precision: Precision::F32, reason: format!("auto: matches tch to {dev:.1e} on a probe chunk") }))
            } else {
                Ok((None, tch(format!("auto: the native chunk differs from tch's by {dev:.1e} relative (> {AUTO_PARITY:.0e})"))))
            }
        }
    }
}

/// The denoising steps of `auto`'s probe chunk.
pub const PROBE_STEPS: usize = 4;

/// The probe's observation values: a fixed pattern in [−0.5, 0.5].
pub fn probe_values(n: usize) -> Vec<f32> {
    (0..n).map(|i| ((i * 7 % 13) as f32 / 6.0 - 1.0) * 0.5).collect()
}

/// The probe's camera frames: a smooth pattern in [0.1, 0.9].
pub fn probe_frames(n: usize) -> Vec<f32> {
    (0..n).map(|i| 0.5 + 0.4 * ((i % 97) as f32 / 97.0 * std::f32::consts::TAU).sin()).collect()
}

/// The probe's noise: x_T and each step's z, `len` values each, from a fixed seed.
pub fn probe_draws(steps: usize, len: usize) -> Vec<Vec<f32>> {
    let mut g = GaussianNoise::new(0);
    (0..=steps)
        .map(|_| {
            let mut v = vec![0.0f32; len];
            g.fill(&mut v);
            v
        })
        .collect()
}

/// max |got − want| / max |want|.
pub fn relative_deviation(got: &[f32], want: &[f32]) -> f64 {
    let scale = want.iter().fold(0.0f64, |a, v| a.max(v.abs() as f64)).max(1e-12);
    got.iter().zip(want).fold(0.0f64, |a, (g, w)| a.max((g - w).abs() as f64)) / scale
}

/// A chunk on the native engine, with the noise drawn from `noise` in the tensor policy's shapes.
///
/// # Shapes
/// - `obs`: (B, ≥T_o, Do), raw; returns (B, T_e, Da) and (B, T, Da), raw, on the CPU
pub fn predict_native(native: &NativePolicy, obs: &Tensor, images: Option<&Tensor>, steps: usize, noise: &mut dyn NoiseSource) -> anyhow::Result<ActionChunk> {
    let size = obs.size();
    anyhow::ensure!(size.len() == 3, "obs must be (B, T_o, Do), got {size:?}");
    let b = size[0] as usize;
    let to_vec = |t: &Tensor| -> anyhow::Result<Vec<f32>> { Ok(Vec::<f32>::try_from(&t.f_to_device(Device::Cpu)?.f_to_kind(Kind::Float)?.f_flatten(0, -1)?.f_contiguous()?)?) };
    let flat = to_vec(obs)?;
    // The images' steps must be the observations' (the runtime takes the first T_o of both).
    let images = match images {
        Some(img) => {
            anyhow::ensure!(img.dim() == 6 && img.size()[..2] == size[..2], "images: expected (B, T, N, C, H, W) with obs's (B, T) = {:?}, got {:?}", &size[..2], img.size());
            Some(to_vec(img)?)
        }
        None => None,
    };
    let shape = [b as i64, native.horizon as i64, native.action_dim as i64];
    let mut failure = None;
    let chunk = native.predict_action_images(&flat, images.as_deref(), b, steps, &mut |z: &mut [f32]| {
        let drawn = noise.randn(&shape, Kind::Float, Device::Cpu).map_err(anyhow::Error::from).and_then(|t| {
            let v = Vec::<f32>::try_from(&t.f_flatten(0, -1)?.f_contiguous()?)?;
            anyhow::ensure!(v.len() == z.len(), "a noise draw of {} values, expected {}", v.len(), z.len());
            Ok(v)
        });
        match drawn {
            Ok(v) => z.copy_from_slice(&v),
            Err(e) => {
                z.fill(0.0);
                failure.get_or_insert(e);
            }
        }
    })?;
    if let Some(e) = failure {
        return Err(e.context("drawing the native runtime's noise"));
    }
    let te = native.n_action_steps as i64;
    Ok(ActionChunk {
        action: Tensor::f_from_slice(&chunk.action)?.f_reshape([b as i64, te, native.action_dim as i64])?,
        action_pred: Tensor::f_from_slice(&chunk.action_pred)?.f_reshape(shape)?,
    })
}
