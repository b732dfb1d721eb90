//! A training checkpoint loaded for inference without libtorch: raw observation windows in, an
//! action chunk out, as `diffpolicy-policy`'s `DiffusionPolicy::predict_action` computes it.
//!
//! The checkpoint is read and validated by [`crate::checkpoint`].
//!
//! One chunk: nobs = normalize(obs[:, :T_o]); cond = flatten(nobs) (B, T_o·D_o), or with cameras
//! the per-step [state ‖ image features] flattened; x_T ~ N(0, I)
//! (B, T, D_a); for each timestep, x ← step(U-Net(x, t, cond), t, x) (DDPM or DDIM); the chunk is
//! unnormalize(x)[:, T_o − 1 : T_o − 1 + T_e]. BC-MSE (`bc_mse`) is one network call on zeros at
//! t = 0. The noise comes from the caller, in the order the tensor policy draws it (x_T first,
//! then each step's z), so the two engines can be run on the same draws.
//!
//! Runs the `diffusion` and `bc_mse` kinds on the U-Net with low-dimensional observations,
//! cameras ([`crate::rgb_encoder`]: the features join the state in the condition, computed once
//! per chunk) or DP3's point clouds ([`crate::point_cloud`]: the per-step features are the
//! condition), or on the transformer ([`crate::transformer`]: the T_o normalized observations are
//! its condition tokens), and the consistency student on the U-Net; the other kinds (EDM, IBC,
//! LSTM-GMM) are refused by name.
use std::path::Path;

pub use crate::checkpoint::{Checkpoint, Kind, FORMAT};
use crate::consistency::{ConsistencyConfig, SamplingConfig, Student};
use crate::error::{Result, RuntimeError};
use crate::kernels::gemm::{Backend, Exec, Precision};
use crate::layers::PackOptions;
use crate::normalizer::FieldNormalizer;
use crate::point_cloud::PointCloudEncoder;
use crate::rgb_encoder::ImageEncoder;
use crate::scheduler::{SamplerKind, Scheduler, SchedulerConfig};
use crate::tensor::Seq;
use crate::transformer::TransformerForDiffusion;
use crate::unet1d::ConditionalUnet1D;

/// The noise-prediction network of a policy.
#[derive(Debug)]
pub enum NoiseNetwork {
    Unet(Box<ConditionalUnet1D>),
    Transformer(Box<TransformerForDiffusion>),
}

impl NoiseNetwork {
    /// One call.
    ///
    /// # Shapes
    /// - `sample`: (D_a, B, T); `timesteps`, `stop_times`: (B,);
    /// - `cond`: (B, G) row-major: the U-Net's global condition, or the transformer's T_o
    ///   observation tokens (B, T_o, D_o) flattened;
    /// - returns (D_a, B, T).
    pub fn forward(&self, sample: &Seq, timesteps: &[f32], stop_times: Option<&[f32]>, cond: &[f32], exec: &Exec) -> Result<Seq> {
        match self {
            Self::Unet(u) => u.forward(sample, timesteps, stop_times, cond, exec),
            Self::Transformer(t) if stop_times.is_none() => t.forward(sample, timesteps, cond, exec),
            Self::Transformer(_) => Err(RuntimeError::Input("the transformer has no stop-time conditioning".into())),
        }
    }

    /// The U-Net, if that is the network.
    pub fn unet(&self) -> Option<&ConditionalUnet1D> {
        match self {
            Self::Unet(u) => Some(u),
            Self::Transformer(_) => None,
        }
    }
}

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

/// A sampled chunk, unnormalized, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// (B, T_e, D_a): the actions to execute.
    pub action: Vec<f32>,
    /// (B, T, D_a): the whole predicted horizon.
    pub action_pred: Vec<f32>,
}

/// A diffusion, BC-MSE or consistency policy, ready to predict.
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
    net: NoiseNetwork,
    scheduler: Scheduler,
    /// The consistency student's sampling (that kind only).
    student: Option<Student>,
    /// The cameras' encoders of a visuomotor policy.
    image: Option<ImageEncoder>,
    /// DP3's encoder of a point-cloud policy.
    points: Option<PointCloudEncoder>,
    obs_norm: FieldNormalizer,
    action_norm: FieldNormalizer,
    exec: Exec,
}

impl NativePolicy {
    /// Loads a checkpoint written by training.
    pub fn load(path: &Path, opts: &LoadOptions) -> Result<Self> {
        Self::from_checkpoint(Checkpoint::read(path, opts.prefer_ema)?, opts)
    }

    /// Packs a read checkpoint's network for the kernels.
    pub fn from_checkpoint(ck: Checkpoint, opts: &LoadOptions) -> Result<Self> {
        let Checkpoint {
            kind, horizon, n_obs_steps, n_action_steps, obs_dim, action_dim, unet, transformer, scheduler, consistency, image, point_cloud, num_inference_steps, ema, mut model, mut obs_encoder, tensors, ..
        } = ck;
        let student = match &consistency {
            Some(c) => Some(Student::new(c)?),
            None => None,
        };
        let pack = PackOptions { precision: opts.precision, keep_plain: opts.backend == Backend::GemmCrate };
        let image = match &image {
            Some(cfg) => {
                let mut enc = ImageEncoder::load(&mut obs_encoder, cfg, pack)?;
                enc.load_normalizers(&tensors)?;
                Some(enc)
            }
            None => None,
        };
        let points = match &point_cloud {
            Some(cfg) => Some(PointCloudEncoder::load(&mut obs_encoder, cfg, obs_dim, pack)?),
            None => None,
        };
        // Weights under obs_encoder.* that no encoder took (or any, without one) are refused.
        obs_encoder.finish()?;
        let net = match &transformer {
            Some(cfg) => NoiseNetwork::Transformer(Box::new(TransformerForDiffusion::load(&mut model, cfg, pack)?)),
            None => NoiseNetwork::Unet(Box::new(ConditionalUnet1D::load(&mut model, &unet, pack)?)),
        };
        model.finish()?;
        Ok(Self {
            kind,
            horizon,
            n_obs_steps,
            n_action_steps,
            obs_dim,
            action_dim,
            num_inference_steps,
            ema,
            precision: opts.precision,
            net,
            scheduler: Scheduler::new(&scheduler)?,
            student,
            image,
            points,
            obs_norm: FieldNormalizer::load(&tensors, "obs", obs_dim)?,
            action_norm: FieldNormalizer::load(&tensors, "action", action_dim)?,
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

    /// The noise-prediction network.
    pub fn network(&self) -> &NoiseNetwork {
        &self.net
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
        let out = self.net.forward(&seq, &vec![t; b], None, cond, &self.exec)?;
        Ok(out.to_btc())
    }

    /// The student's 1 + len(chain) jumps into `x` ((B, T, D_a) row-major).
    fn sample_student(&self, x: &mut [f32], steps: usize, net: &mut Network<'_>, noise: &mut dyn FnMut(&mut [f32])) -> Result<()> {
        let s = self.student.as_ref().ok_or_else(|| RuntimeError::Unsupported("internal: a consistency kind without its student".into()))?;
        let chain = s.chain_for(steps)?;
        let k = &s.karras;
        noise(x);
        if k.scale_initial_noise {
            let m = k.sigma_max as f32;
            x.iter_mut().for_each(|v| *v *= m);
        }
        let mut jump_net = |xin: &[f32], t: f32, st: f32| net(xin, t, Some(st));
        let s_min = k.sigma_min as f32;
        s.jump(x, k.sigma_max as f32, s_min, &mut jump_net)?;
        for &sigma in chain {
            let mut eps = vec![0.0f32; x.len()];
            noise(&mut eps);
            let sg = sigma as f32;
            x.iter_mut().zip(&eps).for_each(|(v, e)| *v += e * sg);
            s.jump(x, sg, s_min, &mut jump_net)?;
        }
        Ok(())
    }

    /// Samples an action chunk for B raw observation windows (of a policy without cameras).
    ///
    /// `steps` = 0 takes the run's `eval.num_inference_steps`, else the scheduler's default.
    /// `noise` fills a slice with N(0, 1) draws: x_T (B·T·D_a values) first, then each step's z.
    ///
    /// # Shapes
    /// obs (B, ≥T_o, D_o) row-major, raw → [`Chunk`].
    pub fn predict_action(&self, obs: &[f32], b: usize, steps: usize, noise: &mut dyn FnMut(&mut [f32])) -> Result<Chunk> {
        self.predict_action_images(obs, None, b, steps, noise)
    }

    /// Whether the policy reads camera images.
    pub fn is_visuomotor(&self) -> bool {
        self.image.is_some()
    }

    /// One batch-1 window of uniform gray frames (0.5) for a visuomotor policy, None without
    /// cameras: the fixed input of the benchmarks.
    pub fn gray_frames(&self) -> Option<Vec<f32>> {
        self.image.as_ref().map(|i| vec![0.5f32; i.image_len(1, self.n_obs_steps)])
    }

    /// The cameras' configuration of a visuomotor policy.
    pub fn image_config(&self) -> Option<&crate::rgb_encoder::ImageConfig> {
        self.image.as_ref().map(|i| i.config())
    }

    /// [`Self::predict_action`] with camera images, for a visuomotor policy.
    ///
    /// # Shapes
    /// obs (B, ≥T_o, D_s) row-major, raw; images (B, T, N, C, H, W) in [0, 1] with T ≥ T_o, the
    /// same T as obs → [`Chunk`].
    pub fn predict_action_images(&self, obs: &[f32], images: Option<&[f32]>, b: usize, steps: usize, noise: &mut dyn FnMut(&mut [f32])) -> Result<Chunk> {
        let (h, da) = (self.horizon, self.action_dim);
        let mut net = |x: &[f32], t: f32, s: Option<f32>, cond: &[f32]| -> Result<Vec<f32>> {
            let seq = Seq::from_btc(x, b, h, da);
            let stop = s.map(|s| vec![s; b]);
            Ok(self.net.forward(&seq, &vec![t; b], stop.as_deref(), cond, &self.exec)?.to_btc())
        };
        self.predict_action_with(obs, images, b, steps, noise, &mut net)
    }

    /// [`Self::predict_action`] with another engine's network (the benchmark's tract row):
    /// `net(x, t, stop_time, cond)` on normalized (B, T, D_a) chunks, the same t (and stop time)
    /// for the whole batch.
    pub fn predict_action_with(
        &self,
        obs: &[f32],
        images: Option<&[f32]>,
        b: usize,
        steps: usize,
        noise: &mut dyn FnMut(&mut [f32]),
        net: &mut ExternalNetwork<'_>,
    ) -> Result<Chunk> {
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
        match (&self.image, images) {
            (Some(enc), Some(img)) => {
                // The first T_o of the window's T_in frames.
                let per_step = enc.image_len(1, 1);
                if img.len() != b * t_in * per_step {
                    return Err(RuntimeError::Input(format!("images: {} values, expected B={b} x T={t_in} steps x {per_step}", img.len())));
                }
                let mut window = Vec::with_capacity(b * to * per_step);
                for bi in 0..b {
                    window.extend_from_slice(&img[bi * t_in * per_step..(bi * t_in + to) * per_step]);
                }
                cond = enc.condition(&cond, &window, b, to, &self.exec)?;
            }
            (Some(_), None) => return Err(RuntimeError::Input("this policy is visuomotor (policy.image): it needs camera images".into())),
            (None, Some(_)) => return Err(RuntimeError::Input("this policy has no cameras, but images were given".into())),
            (None, None) => {}
        }
        if let Some(pc) = &self.points {
            cond = pc.condition(&cond, b, to, &self.exec)?;
        }
        let mut net = |x: &[f32], t: f32, s: Option<f32>| net(x, t, s, &cond);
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
                    let out = net(&x, t as f32, None)?;
                    self.scheduler.step(&out, t, steps, &mut x, noise);
                }
            }
            Kind::BcMse => x = net(&x, 0.0, None)?,
            Kind::Consistency => self.sample_student(&mut x, steps, &mut net, noise)?,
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

/// Another engine's network for [`NativePolicy::predict_action_with`]: `net(x, t, stop_time, cond)`.
pub type ExternalNetwork<'a> = dyn FnMut(&[f32], f32, Option<f32>, &[f32]) -> Result<Vec<f32>> + 'a;

/// A network call on a normalized chunk, the condition bound: `net(x, t, stop_time)`.
type Network<'a> = dyn FnMut(&[f32], f32, Option<f32>) -> Result<Vec<f32>> + 'a;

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
