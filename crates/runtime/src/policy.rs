//! A training checkpoint loaded for inference without libtorch: raw observation windows in, an
//! action chunk out, as `diffpolicy-policy`'s `DiffusionPolicy::predict_action` computes it.
//!
//! The checkpoint is the one safetensors file training writes: the weights (`model.*`, and
//! `ema.model.*` when the run kept an EMA, which is then the one run), the normalizer
//! (`normalizer.params_dict.{obs,action}.*`), and in its metadata `format`
//! (`diffpolicy-checkpoint-v1`), the run `config` (TOML) and the loop `state` (JSON: `obs_dim`,
//! `action_dim`). From the config the runtime reads `[policy]` (kind, windows, `[policy.unet]`,
//! `[policy.scheduler]`), `train.use_ema` and `eval.num_inference_steps`.
//!
//! One chunk: nobs = normalize(obs[:, :T_o]); cond = flatten(nobs) (B, T_o·D_o); x_T ~ N(0, I)
//! (B, T, D_a); for each timestep, x ← step(U-Net(x, t, cond), t, x) (DDPM or DDIM); the chunk is
//! unnormalize(x)[:, T_o − 1 : T_o − 1 + T_e]. BC-MSE (`bc_mse`) is one network call on zeros at
//! t = 0. The noise comes from the caller, in the order the tensor policy draws it (x_T first,
//! then each step's z), so the two engines can be run on the same draws.
//!
//! Runs the `diffusion` and `bc_mse` kinds on the U-Net with low-dimensional observations; the
//! transformer network, cameras, point clouds, and the other kinds are refused by name.
use std::path::Path;

use serde::Deserialize;

use crate::consistency::{ConsistencyConfig, SamplingConfig, Student};
use crate::error::{Result, RuntimeError};
use crate::kernels::gemm::{Backend, Exec, Precision};
use crate::layers::PackOptions;
use crate::normalizer::FieldNormalizer;
use crate::scheduler::{SamplerKind, Scheduler, SchedulerConfig};
use crate::tensor::Seq;
use crate::unet1d::{ConditionalUnet1D, UnetConfig};
use crate::weights::Weights;

/// The `format` metadata value of the checkpoints the runtime reads.
pub const FORMAT: &str = "diffpolicy-checkpoint-v1";

/// How to load a policy.
#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    pub precision: Precision,
    pub backend: Backend,
    /// Worker threads (0: the available cores).
    pub threads: usize,
    /// Run the EMA weights when the checkpoint has them (the default, as evaluation does).
    pub prefer_ema: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { precision: Precision::F32, backend: Backend::Native, threads: 0, prefer_ema: true }
    }
}

/// The policy kinds the runtime runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Diffusion,
    BcMse,
    /// Consistency Policy's student ([`crate::consistency`]).
    Consistency,
}

/// The `[policy]` fields the runtime reads; the others must be absent (they would change what runs).
#[derive(Debug, Deserialize)]
struct PolicyTable {
    kind: String,
    horizon: usize,
    n_obs_steps: usize,
    n_action_steps: usize,
    #[serde(default)]
    network: Option<String>,
    unet: UnetConfig,
    #[serde(default)]
    scheduler: SchedulerConfig,
    #[serde(default)]
    consistency: Option<ConsistencyConfig>,
    #[serde(flatten)]
    rest: toml::Table,
}

#[derive(Debug, Deserialize)]
struct StateFields {
    obs_dim: usize,
    action_dim: usize,
}

/// A sampled chunk, unnormalized, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// (B, T_e, D_a): the actions to execute.
    pub action: Vec<f32>,
    /// (B, T, D_a): the whole predicted horizon.
    pub action_pred: Vec<f32>,
}

/// A diffusion (or BC-MSE) policy on the U-Net, ready to predict.
#[derive(Debug)]
pub struct NativePolicy {
    pub kind: Kind,
    pub horizon: usize,
    pub n_obs_steps: usize,
    pub n_action_steps: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// `eval.num_inference_steps` of the run (0: the scheduler's own default).
    pub num_inference_steps: usize,
    /// Whether the EMA weights were loaded.
    pub ema: bool,
    pub precision: Precision,
    unet: ConditionalUnet1D,
    scheduler: Scheduler,
    /// The consistency student's sampling (that kind only).
    student: Option<Student>,
    obs_norm: FieldNormalizer,
    action_norm: FieldNormalizer,
    exec: Exec,
}

impl NativePolicy {
    /// Loads a checkpoint written by training.
    pub fn load(path: &Path, opts: &LoadOptions) -> Result<Self> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| RuntimeError::Io { path: p.clone(), source })?;
        let (ws, meta) = Weights::from_safetensors_where(&bytes, path, |name| !name.starts_with("optim."))?;
        let fmt = |message: String| RuntimeError::Format { path: p.clone(), message };
        let get = |key: &str| meta.get(key).ok_or_else(|| fmt(format!("missing metadata key `{key}`")));
        if get("format")? != FORMAT {
            return Err(fmt(format!("metadata `format` is `{}`, not `{FORMAT}`", get("format")?)));
        }
        let config: toml::Table = toml::from_str(get("config")?).map_err(|e| fmt(format!("metadata `config` is not TOML: {e}")))?;
        let state: StateFields = serde_json::from_str(get("state")?).map_err(|e| fmt(format!("metadata `state`: {e}")))?;
        let policy: PolicyTable = config
            .get("policy")
            .cloned()
            .ok_or_else(|| fmt("the stored config has no [policy] table".into()))?
            .try_into()
            .map_err(|e: toml::de::Error| fmt(format!("the stored [policy] table: {e}")))?;
        let flag = |table: &str, key: &str| config.get(table).and_then(|t| t.get(key)).cloned();
        let use_ema = flag("train", "use_ema").and_then(|v| v.as_bool()).unwrap_or(false);
        let steps = flag("eval", "num_inference_steps").and_then(|v| v.as_integer()).unwrap_or(0).max(0) as usize;
        let ema = opts.prefer_ema && use_ema;
        // The network's weights: `ema.model.*` (the EMA copy) or the live `model.*`.
        let model = ws.subset(if ema { "ema.model" } else { "model" });
        let mut s = Self::from_parts(policy, state, model, &ws, opts)?;
        s.num_inference_steps = steps;
        s.ema = ema;
        Ok(s)
    }

    fn from_parts(policy: PolicyTable, state: StateFields, mut model: Weights, all: &Weights, opts: &LoadOptions) -> Result<Self> {
        let unsupported = |what: String| Err(RuntimeError::Unsupported(what));
        let kind = match policy.kind.as_str() {
            "diffusion" => Kind::Diffusion,
            "bc_mse" => Kind::BcMse,
            "consistency" => Kind::Consistency,
            other => return unsupported(format!("policy.kind = \"{other}\" (it runs `diffusion`, `bc_mse` and `consistency`; use --runtime tch)")),
        };
        let student = match (kind, &policy.consistency) {
            (Kind::Consistency, Some(c)) => Some(Student::new(c)?),
            (Kind::Consistency, None) => return Err(RuntimeError::Config { key: "policy.consistency".into(), message: "a consistency checkpoint without its table".into() }),
            (_, Some(_)) => return unsupported("a [policy.consistency] table on another kind".into()),
            (_, None) => None,
        };
        if let Some(n) = policy.network.as_deref().filter(|n| *n != "unet") {
            return unsupported(format!("policy.network = \"{n}\" (it runs the U-Net only; use --runtime tch)"));
        }
        if let Some(key) = policy.rest.keys().next() {
            return unsupported(format!("policy.{key} (cameras, point clouds and other kinds' tables are not implemented; use --runtime tch)"));
        }
        let (h, to, te) = (policy.horizon, policy.n_obs_steps, policy.n_action_steps);
        if to == 0 || te == 0 || to - 1 + te > h {
            return Err(RuntimeError::Config { key: "policy.n_action_steps".into(), message: format!("windows T={h}, T_o={to}, T_e={te} do not fit") });
        }
        let mut unet_cfg = policy.unet.clone();
        // The data-dependent widths, as the tensor policy fills them in for low-dim observations.
        unet_cfg.input_dim = state.action_dim;
        unet_cfg.global_cond_dim = Some(state.obs_dim * to);
        // The student's U-Net conditions on the stop time too (set by the policy, not stored).
        unet_cfg.stop_time_cond |= kind == Kind::Consistency;
        if h % unet_cfg.horizon_factor() != 0 {
            return Err(RuntimeError::Config { key: "policy.horizon".into(), message: format!("must be divisible by {}", unet_cfg.horizon_factor()) });
        }
        let pack = PackOptions { precision: opts.precision, keep_plain: opts.backend == Backend::GemmCrate };
        let unet = ConditionalUnet1D::load(&mut model, &unet_cfg, pack)?;
        model.finish()?;
        Ok(Self {
            kind,
            horizon: h,
            n_obs_steps: to,
            n_action_steps: te,
            obs_dim: state.obs_dim,
            action_dim: state.action_dim,
            num_inference_steps: 0,
            ema: false,
            precision: opts.precision,
            unet,
            scheduler: Scheduler::new(&policy.scheduler)?,
            student,
            obs_norm: FieldNormalizer::load(all, "obs", state.obs_dim)?,
            action_norm: FieldNormalizer::load(all, "action", state.action_dim)?,
            exec: Exec::new(opts.threads, opts.backend),
        })
    }

    /// Switches the reverse process (DDPM or DDIM) on the same schedule, as `ddpm-N` / `ddim-N`
    /// settings do.
    pub fn set_sampler(&mut self, kind: SamplerKind) -> Result<()> {
        let mut cfg = self.scheduler.config().clone();
        cfg.sampler = kind;
        self.set_scheduler_config(&cfg)
    }

    /// Replaces the scheduler (validated as at load).
    pub fn set_scheduler_config(&mut self, cfg: &SchedulerConfig) -> Result<()> {
        self.scheduler = Scheduler::new(cfg)?;
        Ok(())
    }

    /// Sets the consistency student's sampling (`cm-1`, `cm-3`, the initial-noise scaling).
    ///
    /// # Errors
    /// Another kind, or a chain outside the grid.
    pub fn set_student_sampling(&mut self, sampling: &SamplingConfig, scale_initial_noise: bool) -> Result<()> {
        let s = self.student.as_ref().ok_or_else(|| RuntimeError::Unsupported("only the consistency student has student sampling".into()))?;
        let mut karras = s.karras.clone();
        karras.scale_initial_noise = scale_initial_noise;
        let cfg = ConsistencyConfig { karras, sampling: sampling.clone(), teacher_checkpoint: None, teacher_ema: None, distill: None };
        self.student = Some(Student::new(&cfg)?);
        Ok(())
    }

    /// The scheduler.
    pub fn scheduler(&self) -> &Scheduler {
        &self.scheduler
    }

    /// The network.
    pub fn unet(&self) -> &ConditionalUnet1D {
        &self.unet
    }

    /// The executor (kernel path, threads).
    pub fn exec(&self) -> &Exec {
        &self.exec
    }

    /// One network call on normalized inputs.
    ///
    /// # Shapes
    /// x (B, T, D_a) row-major, cond (B, T_o·D_o) → (B, T, D_a).
    pub fn predict_noise(&self, x: &[f32], b: usize, t: f32, cond: &[f32]) -> Result<Vec<f32>> {
        let seq = Seq::from_btc(x, b, self.horizon, self.action_dim);
        let out = self.unet.forward(&seq, &vec![t; b], None, cond, &self.exec)?;
        Ok(out.to_btc())
    }

    /// The student's 1 + len(chain) jumps into `x` ((B, T, D_a) row-major).
    fn sample_student(&self, x: &mut [f32], b: usize, steps: usize, cond: &[f32], noise: &mut dyn FnMut(&mut [f32])) -> Result<()> {
        let s = self.student.as_ref().ok_or_else(|| RuntimeError::Unsupported("internal: a consistency kind without its student".into()))?;
        let chain = s.chain_for(steps)?;
        let k = &s.karras;
        noise(x);
        if k.scale_initial_noise {
            let m = k.sigma_max as f32;
            x.iter_mut().for_each(|v| *v *= m);
        }
        let (h, da) = (self.horizon, self.action_dim);
        let mut net = |xin: &[f32], t: f32, st: f32| -> Result<Vec<f32>> {
            let seq = Seq::from_btc(xin, b, h, da);
            Ok(self.unet.forward(&seq, &vec![t; b], Some(&vec![st; b]), cond, &self.exec)?.to_btc())
        };
        let s_min = k.sigma_min as f32;
        s.jump(x, k.sigma_max as f32, s_min, &mut net)?;
        for &sigma in chain {
            let mut eps = vec![0.0f32; x.len()];
            noise(&mut eps);
            let sg = sigma as f32;
            x.iter_mut().zip(&eps).for_each(|(v, e)| *v += e * sg);
            s.jump(x, sg, s_min, &mut net)?;
        }
        Ok(())
    }

    /// Samples an action chunk for B raw observation windows.
    ///
    /// `steps` = 0 takes the run's `eval.num_inference_steps`, else the scheduler's default.
    /// `noise` fills a slice with N(0, 1) draws: x_T (B·T·D_a values) first, then each step's z.
    ///
    /// # Shapes
    /// obs (B, ≥T_o, D_o) row-major, raw → [`Chunk`].
    pub fn predict_action(&self, obs: &[f32], b: usize, steps: usize, noise: &mut dyn FnMut(&mut [f32])) -> Result<Chunk> {
        let (to, d) = (self.n_obs_steps, self.obs_dim);
        if b == 0 || !obs.len().is_multiple_of(b * d) || obs.len() / (b * d) < to {
            return Err(RuntimeError::Input(format!("observations of {} values are not (B={b}, >= T_o={to}, D_o={d})", obs.len())));
        }
        if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
            return Err(RuntimeError::Input(format!("observation value {i} is {}", obs[i])));
        }
        let t_in = obs.len() / (b * d);
        let mut cond = Vec::with_capacity(b * to * d);
        for bi in 0..b {
            cond.extend_from_slice(&obs[bi * t_in * d..(bi * t_in + to) * d]);
        }
        self.obs_norm.normalize(&mut cond);
        let (h, da) = (self.horizon, self.action_dim);
        let mut x = vec![0.0f32; b * h * da];
        match self.kind {
            Kind::Diffusion => {
                let steps = match (steps, self.num_inference_steps) {
                    (0, 0) => self.scheduler.config().default_inference_steps(),
                    (0, n) => n,
                    (n, _) => n,
                };
                noise(&mut x);
                for t in self.scheduler.timesteps(steps)? {
                    let out = self.predict_noise(&x, b, t as f32, &cond)?;
                    self.scheduler.step(&out, t, steps, &mut x, noise);
                }
            }
            Kind::BcMse => x = self.predict_noise(&x, b, 0.0, &cond)?,
            Kind::Consistency => self.sample_student(&mut x, b, steps, &cond, noise)?,
        }
        self.action_norm.unnormalize(&mut x);
        let start = to - 1;
        let mut action = Vec::with_capacity(b * self.n_action_steps * da);
        for bi in 0..b {
            action.extend_from_slice(&x[(bi * h + start) * da..(bi * h + start + self.n_action_steps) * da]);
        }
        Ok(Chunk { action, action_pred: x })
    }
}

/// Seeded standard-normal draws (Box–Muller on a SplitMix64 stream): the runtime's own noise,
/// where no caller supplies it. Not libtorch's generator: the same seed gives other draws than tch.
#[derive(Debug, Clone)]
pub struct GaussianNoise {
    state: u64,
    spare: Option<f32>,
}

impl GaussianNoise {
    /// A stream from `seed`.
    pub fn new(seed: u64) -> Self {
        Self { state: seed ^ 0x9e37_79b9_7f4a_7c15, spare: None }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Fills `out` with N(0, 1) draws.
    pub fn fill(&mut self, out: &mut [f32]) {
        for v in out.iter_mut() {
            if let Some(s) = self.spare.take() {
                *v = s;
                continue;
            }
            // u1 in (0, 1], u2 in [0, 1).
            let u1 = ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
            let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
            let r = (-2.0 * u1.ln()).sqrt();
            let (s, c) = (2.0 * std::f64::consts::PI * u2).sin_cos();
            *v = (r * c) as f32;
            self.spare = Some((r * s) as f32);
        }
    }
}
