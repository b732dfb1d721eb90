//! The low-dimensional diffusion policy: diffusion over action chunks (Chi et al., RSS 2023, §3),
//! or, with the same network, behaviour cloning by MSE regression.
//!
//! The noise network is the CNN `ConditionalUnet1D` ("DP-C", `policy.network = "unet"`), whose
//! observations condition it globally, `cond = flatten(normalize(obs[:, :T_o]))` through FiLM;
//! or the `TransformerForDiffusion` ("DP-T", `policy.network = "transformer"`), which reads
//! the T_o normalized observations as condition tokens, `cond = normalize(obs[:, :T_o])`.
//!
//! **Diffusion** training draws `t ~ U{0..N−1}` and `ε ~ N(0, I)` per sample and regresses
//! the network onto the scheduler's target (ε or x₀):
//! `L = ‖ε_θ(√ᾱ_t·a₀ + √(1−ᾱ_t)·ε, t, cond) − ε‖²`. Inference runs DDPM or DDIM from
//! `a_T ~ N(0, I)` and keeps the actions `[T_o − 1, T_o − 1 + T_e)`.
//!
//! **BC-MSE** feeds the network a zero chunk at `t = 0` and regresses `a₀` directly; averaging
//! the modes of a multimodal demonstration set is exactly what it does.
//!
//! With `policy.image` the policy is visuomotor ([`super::image_obs`]): each call encodes the
//! T_o camera frames once, and the U-Net's global condition is the normalized state joined with
//! the image features per step (U-Net only).
//!
//! With `policy.point_cloud` it is DP3 ([`super::point_cloud_obs`]): each call encodes the T_o
//! point clouds and states with DP3's PointNet encoder, and those features alone are the U-Net's
//! global condition (U-Net only).
//!
//! Parameter paths equal diffusion_policy's policy state_dict: `model.*` for the network and
//! `normalizer.params_dict.{obs,action}.*` for the normalizer; the image encoders are under
//! `obs_encoder.*`.
use tch::{nn::VarStore, Device, Kind, Tensor};

use std::collections::BTreeMap;

use crate::policy::config::{NoiseNetKind, PolicyConfig, PolicyKind};
use super::model::PolicyModel;
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::{rtc_weights, ChunkGuide, GuideMode, NoiseSource, Scheduler};
use crate::nn::{ConditionalUnet1D, ConditionalUnet1DConfig, TransformerForDiffusion, TransformerForDiffusionConfig};
use crate::nn::batch_shard;
use super::image_obs::ImageObsEncoder;
use super::point_cloud_obs::PointCloudObsEncoder;

/// The noise (or sample) prediction network.
enum NoiseNet {
    Unet(ConditionalUnet1D),
    Transformer(TransformerForDiffusion),
}

/// A policy's network, scheduler and normalizer.
pub struct DiffusionPolicy {
    pub cfg: PolicyConfig,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub vs: VarStore,
    net: NoiseNet,
    /// The cameras' encoders of a visuomotor policy.
    obs_encoder: Option<ImageObsEncoder>,
    /// DP3's point-cloud encoder of a point-cloud policy.
    point_encoder: Option<PointCloudObsEncoder>,
    scheduler: Scheduler,
    pub normalizer: LinearNormalizer,
    /// Dropout on (the transformer's); off at inference.
    training: bool,
}

/// A sampled chunk: the executable actions and the whole predicted horizon, unnormalized.
pub struct ActionChunk {
    /// (B, T_e, Da)
    pub action: Tensor,
    /// (B, T, Da)
    pub action_pred: Tensor,
}

impl DiffusionPolicy {
    /// Builds the network for `obs_dim`/`action_dim` data (the U-Net's `input_dim` and
    /// `global_cond_dim` are set from them) with fresh weights.
    pub fn new(
        cfg: &PolicyConfig,
        obs_dim: usize,
        action_dim: usize,
        normalizer: LinearNormalizer,
        device: Device,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(cfg.kind.is_noise_net_kind(), "a {} policy does not run on DiffusionPolicy's noise networks", cfg.kind.name());
        normalizer.check_dims(&[("obs", obs_dim), ("action", action_dim)])?;
        // The widths the data decides, filled in the one way the registry does ([`resolve_config`]).
        let cfg = resolve_config(cfg, obs_dim, action_dim);
        let vs = VarStore::new(device);
        let obs_encoder = match &cfg.image {
            Some(img) => {
                anyhow::ensure!(cfg.network == NoiseNetKind::Unet, "policy.image: image observations run on the U-Net only (policy.network = \"unet\")");
                Some(ImageObsEncoder::new(&(vs.root() / "obs_encoder"), img)?)
            }
            None => None,
        };
        let point_encoder = match &cfg.point_cloud {
            Some(pc) => {
                anyhow::ensure!(cfg.network == NoiseNetKind::Unet, "policy.point_cloud: point clouds run on the U-Net only (policy.network = \"unet\")");
                anyhow::ensure!(cfg.image.is_none(), "policy.point_cloud and policy.image cannot both be set");
                Some(PointCloudObsEncoder::new(&(vs.root() / "obs_encoder"), pc, obs_dim)?)
            }
            None => None,
        };
        let net = match cfg.network {
            NoiseNetKind::Unet => NoiseNet::Unet(ConditionalUnet1D::new(&(vs.root() / "model"), &cfg.unet)?),
            NoiseNetKind::Transformer => {
                let t = cfg.transformer.as_ref().ok_or_else(|| anyhow::anyhow!("internal: an unresolved transformer config"))?;
                NoiseNet::Transformer(TransformerForDiffusion::new(&(vs.root() / "model"), t)?)
            }
        };
        let scheduler = Scheduler::new(&cfg.scheduler)?;
        Ok(Self { cfg, obs_dim, action_dim, vs, net, obs_encoder, point_encoder, scheduler, normalizer, training: false })
    }

    /// Training mode switches dropout on (the transformer's; the U-Net's where `unet.dropout` > 0).
    pub fn set_training(&mut self, on: bool) {
        self.training = on;
        if let NoiseNet::Unet(u) = &mut self.net {
            u.set_training(on);
        }
    }

    /// Which parameters get weight decay, by variable name, where the network has optimizer
    /// groups (the transformer, as `TransformerForDiffusion.get_optim_groups`); `None` = all.
    pub fn weight_decay_groups(&self) -> anyhow::Result<Option<BTreeMap<String, bool>>> {
        match &self.net {
            NoiseNet::Unet(_) => Ok(None),
            NoiseNet::Transformer(t) => Ok(Some(t.optim_groups(&self.vs)?)),
        }
    }

    /// The network's condition for one call, computed once per call (the image encoder never
    /// runs per denoising step): the U-Net's flattened global condition, or the transformer's
    /// T_o observation tokens.
    ///
    /// # Shapes
    /// - `nobs`: (B, ≥T_o, Do) normalized; `images`: (B, ≥T_o, N, C, H, W) in [0, 1], for a
    ///   visuomotor policy only
    /// - returns (B, T_o·(Do + N·2K)) for the U-Net (B, T_o·F with DP3's point-cloud encoder),
    ///   (B, T_o, Do) for the transformer
    fn condition(&self, nobs: &Tensor, images: Option<&Tensor>, train: bool) -> anyhow::Result<Tensor> {
        let b = nobs.size()[0];
        let to = self.cfg.n_obs_steps as i64;
        let window = nobs.f_narrow(1, 0, to)?;
        if let Some(pc) = &self.point_encoder {
            anyhow::ensure!(images.is_none(), "a point-cloud policy (policy.point_cloud) takes no camera images");
            return Ok(pc.condition(&window)?);
        }
        Ok(match (&self.net, &self.obs_encoder, images) {
            (NoiseNet::Unet(_), Some(enc), Some(img)) => {
                anyhow::ensure!(img.dim() == 6 && img.size()[1] >= to, "images: expected (B, T_o = {to}, N, C, H, W), got {:?}", img.size());
                enc.condition(&window, &img.f_narrow(1, 0, to)?, train)?
            }
            (_, Some(_), None) => anyhow::bail!("this policy is visuomotor (policy.image): it needs camera images"),
            (_, None, Some(_)) => anyhow::bail!("this policy has no image encoder (policy.image is not set), but images were given"),
            (NoiseNet::Unet(_), _, _) => window.f_reshape([b, -1])?,
            (NoiseNet::Transformer(_), _, _) => window,
        })
    }

    /// The network on a noisy chunk, given [`Self::condition`]'s condition.
    ///
    /// # Shapes
    /// - `x`: (B, T, Da); `t`: (B,); `cond` as [`Self::condition`] → (B, T, Da)
    fn predict(&self, x: &Tensor, t: &Tensor, cond: &Tensor, train: bool) -> anyhow::Result<Tensor> {
        Ok(match &self.net {
            NoiseNet::Unet(u) => u.forward(x, t, Some(cond))?,
            NoiseNet::Transformer(tr) => tr.forward_t(x, t, Some(cond), train)?,
        })
    }

    /// The noise-prediction network alone at inference (no dropout, no gradients) on a
    /// normalized chunk: the function `export --format onnx` writes.
    ///
    /// # Shapes
    /// - `x`: (B, T, Da); `t`: (B,); `cond`: (B, T_o·Do) for the U-Net → (B, T, Da)
    pub fn network_forward(&self, x: &Tensor, t: &Tensor, cond: &Tensor) -> anyhow::Result<Tensor> {
        let _guard = tch::no_grad_guard();
        self.predict(x, t, cond, false)
    }

    /// The network's global condition at inference (no augmentation, no gradients): for a
    /// visuomotor policy the state and the cameras' features per step, flattened; what the
    /// exported ONNX graph of such a policy computes from its `state` and `images` inputs.
    ///
    /// # Shapes
    /// - `nobs`: (B, ≥T_o, Do), normalized; `images`: (B, ≥T_o, N, C, H, W) in [0, 1] → (B, G)
    pub fn global_condition(&self, nobs: &Tensor, images: Option<&Tensor>) -> anyhow::Result<Tensor> {
        let _guard = tch::no_grad_guard();
        self.condition(nobs, images, false)
    }

    /// Whether the policy reads camera images.
    pub fn is_visuomotor(&self) -> bool {
        self.obs_encoder.is_some()
    }

    /// Starts a visuomotor policy's encoders from `policy.image.pretrained_backbone`, when set
    /// (a fresh training run; a checkpoint holds the trained encoder).
    pub fn load_pretrained_backbone(&self) -> anyhow::Result<()> {
        if let Some(enc) = &self.obs_encoder {
            enc.load_pretrained_backbone()?;
        }
        Ok(())
    }

    /// The cameras and encoder of a visuomotor policy.
    pub fn image_config(&self) -> Option<&super::image_obs::ImageObsConfig> {
        self.obs_encoder.as_ref().map(ImageObsEncoder::config)
    }

    /// Seconds spent in the image encoder and in the denoising loop for one call, for the
    /// encoder/U-Net split of docs/PERFORMANCE.md.
    ///
    /// # Shapes
    /// as [`Self::predict_action`].
    pub fn time_split(&self, obs: &Tensor, images: Option<&Tensor>, num_inference_steps: usize, noise: &mut dyn NoiseSource) -> anyhow::Result<(f64, f64)> {
        let _guard = tch::no_grad_guard();
        let t0 = std::time::Instant::now();
        let nobs = self.normalizer.normalize("obs", obs)?;
        let cond = self.condition(&nobs, images, false)?;
        let encode_s = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let _ = self.sample_normalized(&cond, nobs.size()[0], num_inference_steps, noise)?;
        Ok((encode_s, t1.elapsed().as_secs_f64()))
    }

    /// Replaces the noise scheduler (e.g. DDIM instead of DDPM at inference).
    pub fn set_scheduler(&mut self, cfg: &crate::diffusion::SchedulerConfig) -> anyhow::Result<()> {
        self.scheduler = Scheduler::new(cfg)?;
        self.cfg.scheduler = cfg.clone();
        Ok(())
    }

    pub fn scheduler(&self) -> &Scheduler {
        &self.scheduler
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Number of trainable parameters.
    pub fn num_params(&self) -> i64 {
        self.vs.trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// Training loss for a batch of raw windows.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw (unnormalized)
    /// - `images`: (B, ≥T_o, N, C, H, W) in [0, 1], for a visuomotor policy
    /// - `action`: (B, T, Da), raw
    /// - returns a scalar
    pub fn compute_loss(&self, obs: &Tensor, images: Option<&Tensor>, action: &Tensor) -> anyhow::Result<Tensor> {
        let nobs = self.normalizer.normalize("obs", obs)?;
        let nact = self.normalizer.normalize("action", action)?;
        let b = nact.size()[0];
        let cond = self.condition(&nobs, images, self.training)?;
        match self.cfg.kind {
            PolicyKind::Diffusion => {
                // Per-row draws at the global batch size when this is a data-parallel shard.
                let shape = nact.size();
                let noise = batch_shard::rows(b, |g| Tensor::f_randn([&[g], &shape[1..]].concat().as_slice(), (nact.kind(), nact.device())))?;
                let n = self.scheduler.config().num_train_timesteps as i64;
                let t = batch_shard::rows(b, |g| Tensor::f_randint(n, [g], (Kind::Int64, nact.device())))?;
                let noisy = self.scheduler.f_add_noise(&nact, &noise, &t)?;
                let target = self.scheduler.training_target(&nact, &noise);
                let Some(pc) = &self.cfg.prefix_conditioning else {
                    let pred = self.predict(&noisy, &t, &cond, self.training)?;
                    return Ok(pred.f_mse_loss(target, tch::Reduction::Mean)?);
                };
                // Training-time prefix conditioning (PrefixConditioning): each window's committed
                // prefix enters clean and is left out of the loss.
                let clean = self.prefix_mask(pc, b, nact.device())?;
                let noisy = noisy.f_add(&clean.f_mul(&nact.f_sub(&noisy)?)?)?;
                let pred = self.predict(&noisy, &t, &cond, self.training)?;
                let keep = clean.f_neg()?.f_add_scalar(1.0)?;
                let sq = pred.f_sub(&target)?.f_square()?.f_mul(&keep)?;
                let n = keep.f_sum(Kind::Float)?.f_mul_scalar(nact.size()[2] as f64)?;
                Ok(sq.f_sum(Kind::Float)?.f_div(&n.f_clamp_min(1.0)?)?)
            }
            // BC-MSE (`new` admits no other kind).
            _ => {
                let pred = self.bc_forward(&cond, b, nact.size()[1], self.training)?;
                Ok(pred.f_mse_loss(&nact, tch::Reduction::Mean)?)
            }
        }
    }

    /// The clean positions of `b` training windows under prefix conditioning: per row, with
    /// probability `pc.probability`, a delay d uniform in 1..=`pc.max_delay` and ones at the
    /// indices T_o − 1 .. T_o − 1 + d (the positions [`continuation_guide`] freezes).
    ///
    /// # Shapes
    /// - returns (B, T, 1), 0 or 1
    pub fn prefix_mask(&self, pc: &super::config::PrefixConditioning, b: i64, dev: Device) -> anyhow::Result<Tensor> {
        let h = self.cfg.horizon as i64;
        let start = self.cfg.n_obs_steps as i64 - 1;
        let on = batch_shard::rows(b, |g| Tensor::f_rand([g], (Kind::Float, dev)))?.f_lt(pc.probability)?;
        let d = batch_shard::rows(b, |g| Tensor::f_randint_low(1, pc.max_delay as i64 + 1, [g], (Kind::Int64, dev)))?;
        let d = d.f_mul(&on.f_to_kind(Kind::Int64)?)?;
        let j = Tensor::f_arange(h, (Kind::Int64, dev))?.f_reshape([1, h])?;
        let after_start = j.f_ge(start)?;
        let before_end = j.f_lt_tensor(&d.f_reshape([b, 1])?.f_add_scalar(start)?)?;
        Ok(after_start.f_logical_and(&before_end)?.f_to_kind(Kind::Float)?.f_unsqueeze(-1)?)
    }

    fn bc_forward(&self, cond: &Tensor, b: i64, horizon: i64, train: bool) -> anyhow::Result<Tensor> {
        let zeros = Tensor::f_zeros([b, horizon, self.action_dim as i64], (Kind::Float, cond.device()))?;
        let t = Tensor::f_zeros([b], (Kind::Int64, cond.device()))?;
        self.predict(&zeros, &t, cond, train)
    }

    /// The normalized chunk (B, T, Da) for a condition: DDPM/DDIM from N(0, I), or BC's regression.
    fn sample_normalized(&self, cond: &Tensor, b: i64, num_inference_steps: usize, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        let shape = [b, self.cfg.horizon as i64, self.action_dim as i64];
        match self.cfg.kind {
            PolicyKind::Diffusion => {
                let x_t = noise.randn(&shape, Kind::Float, cond.device())?;
                let steps = if num_inference_steps == 0 { self.scheduler.config().default_inference_steps() } else { num_inference_steps };
                let mut model = |x: &Tensor, t: i64| -> anyhow::Result<Tensor> {
                    let tt = Tensor::full([b], t, (Kind::Int64, x.device()));
                    self.predict(x, &tt, cond, false)
                };
                self.scheduler.sample(x_t, steps, &mut model, noise)
            }
            _ => self.bc_forward(cond, b, shape[1], false),
        }
    }

    /// Samples an action chunk for a batch of raw observation windows.
    ///
    /// # Shapes
    /// - `obs`: (B, T_o, Do), raw; `images`: (B, T_o, N, C, H, W) in [0, 1], for a visuomotor policy
    /// - returns actions (B, T_e, Da) and the whole horizon (B, T, Da), raw
    pub fn predict_action(
        &self,
        obs: &Tensor,
        images: Option<&Tensor>,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<ActionChunk> {
        let _guard = tch::no_grad_guard();
        let nobs = self.normalizer.normalize("obs", obs)?;
        let cond = self.condition(&nobs, images, false)?;
        let naction = self.sample_normalized(&cond, nobs.size()[0], num_inference_steps, noise)?;
        let action_pred = self.normalizer.unnormalize("action", &naction)?;
        let start = self.cfg.n_obs_steps as i64 - 1;
        let action = action_pred.f_narrow(1, start, self.cfg.n_action_steps as i64)?;
        Ok(ActionChunk { action, action_pred })
    }
}

/// The chunk being executed when the next one is requested, for real-time chunking
/// ([`crate::diffusion::guidance`]).
pub struct Continuation<'a> {
    /// The previous chunks' whole horizons, raw: (B, T, Da).
    pub prev: &'a Tensor,
    /// Per row: whether it has a previous chunk (an episode's first chunk has none and is
    /// sampled freely).
    pub has_prev: &'a [bool],
    /// Control steps from the previous request to this one (the execution horizon s).
    pub shift: usize,
    /// Actions committed while this chunk is sampled (the delay d, ≥ 1).
    pub delay: usize,
    pub mode: GuideMode,
}

impl DiffusionPolicy {
    /// [`Self::predict_action`] for a chunk that continues `c.prev`: the previous chunk shifted
    /// by `c.shift` steps is the target, its `c.delay` actions from index T_o − 1 are frozen, and
    /// the rest of the overlap is guided (or inpainted) with the RTC weights. Diffusion
    /// policies only (DDPM or DDIM).
    ///
    /// # Shapes
    /// - `obs`, `images` as [`Self::predict_action`]; `c.prev`: (B, T, Da), raw
    pub fn predict_action_continuing(
        &self,
        obs: &Tensor,
        images: Option<&Tensor>,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
        c: &Continuation,
    ) -> anyhow::Result<ActionChunk> {
        anyhow::ensure!(self.cfg.kind == PolicyKind::Diffusion, "real-time chunking samples a diffusion policy's chunk; a {} policy has no sampler to guide", self.cfg.kind.name());
        let _guard = tch::no_grad_guard();
        let (h, start) = (self.cfg.horizon, self.cfg.n_obs_steps - 1);
        let nobs = self.normalizer.normalize("obs", obs)?;
        let b = nobs.size()[0];
        let cond = self.condition(&nobs, images, false)?;
        let dev = cond.device();
        let guide = continuation_guide(&self.normalizer, c, b, h, start, self.action_dim, dev)?;
        let x_t = noise.randn(&[b, h as i64, self.action_dim as i64], Kind::Float, dev)?;
        let steps = if num_inference_steps == 0 { self.scheduler.config().default_inference_steps() } else { num_inference_steps };
        let mut model = |x: &Tensor, t: i64| -> anyhow::Result<Tensor> {
            let tt = Tensor::full([b], t, (Kind::Int64, x.device()));
            self.predict(x, &tt, &cond, false)
        };
        let naction = self.scheduler.sample_guided(x_t, steps, &mut model, noise, &guide)?;
        let action_pred = self.normalizer.unnormalize("action", &naction)?;
        let action = action_pred.f_narrow(1, start as i64, self.cfg.n_action_steps as i64)?;
        Ok(ActionChunk { action, action_pred })
    }
}

/// The guide of a chunk that continues `c.prev` (real-time chunking), in normalized units: the
/// previous chunks shifted by `c.shift` as the target, the RTC soft weights over the overlap and
/// the `c.delay` frozen actions from index `start`, both zero on rows without a previous chunk.
///
/// # Shapes
/// - `c.prev`: (B, h, Da), raw; the guide's target (B, h, Da), weights and frozen (B, h, 1)
pub fn continuation_guide(normalizer: &LinearNormalizer, c: &Continuation, b: i64, h: usize, start: usize, da: usize, dev: Device) -> anyhow::Result<ChunkGuide> {
    anyhow::ensure!(c.delay >= 1 && start + c.delay + c.shift <= h, "rtc: a delay of {} steps with {} executed per chunk does not fit a horizon of {h} from index {start}", c.delay, c.shift);
    anyhow::ensure!(c.prev.size() == [b, h as i64, da as i64] && c.has_prev.len() == b as usize, "rtc: previous chunks {:?} for {b} rows of ({h}, {da})", c.prev.size());
    let nprev = normalizer.normalize("action", &c.prev.f_to_device(dev)?)?;
    let target = Tensor::f_cat(&[nprev.f_narrow(1, c.shift as i64, (h - c.shift) as i64)?, Tensor::f_zeros([b, c.shift as i64, da as i64], (Kind::Float, dev))?], 1)?;
    let rows = Tensor::from_slice(&c.has_prev.iter().map(|&p| f32::from(u8::from(p))).collect::<Vec<_>>()).f_reshape([b, 1, 1])?.f_to_device(dev)?;
    let w = Tensor::from_slice(&rtc_weights(h, start, c.delay, c.shift)).f_reshape([1, h as i64, 1])?.f_to_device(dev)?;
    let frozen: Vec<f32> = (0..h).map(|j| f32::from(u8::from(j >= start && j < start + c.delay))).collect();
    let frozen = Tensor::from_slice(&frozen).f_reshape([1, h as i64, 1])?.f_to_device(dev)?;
    Ok(ChunkGuide { target, weights: w.f_mul(&rows)?, frozen: frozen.f_mul(&rows)?, mode: c.mode })
}

/// `cfg` with the noise network's data-dependent widths filled in for `obs_dim`/`action_dim`
/// data (the U-Net's, or the transformer's); idempotent.
pub fn resolve_config(cfg: &PolicyConfig, obs_dim: usize, action_dim: usize) -> PolicyConfig {
    let mut out = cfg.clone();
    match cfg.network {
        NoiseNetKind::Unet => out.unet = unet_config_for(cfg, obs_dim, action_dim),
        NoiseNetKind::Transformer => out.transformer = Some(transformer_config_for(cfg, obs_dim, action_dim)),
    }
    out
}

/// The U-Net config with its data-dependent dimensions filled in.
pub fn unet_config_for(cfg: &PolicyConfig, obs_dim: usize, action_dim: usize) -> ConditionalUnet1DConfig {
    let mut unet = cfg.unet.clone();
    unet.input_dim = action_dim as i64;
    let image_dim = cfg.image.as_ref().map_or(0, super::image_obs::ImageObsConfig::feature_dim);
    let step_dim = match &cfg.point_cloud {
        Some(pc) => pc.encoder.feature_dim(),
        None => obs_dim as i64 + image_dim,
    };
    unet.global_cond_dim = Some(step_dim * cfg.n_obs_steps as i64);
    unet
}

/// The transformer config with its data-dependent dimensions filled in (tokens of width Da,
/// T_o observation tokens of width Do).
pub fn transformer_config_for(cfg: &PolicyConfig, obs_dim: usize, action_dim: usize) -> TransformerForDiffusionConfig {
    let mut t = cfg.transformer.clone().unwrap_or_else(|| TransformerForDiffusionConfig::new(0, 0, 0));
    t.input_dim = action_dim as i64;
    t.output_dim = action_dim as i64;
    t.horizon = cfg.horizon as i64;
    t.n_obs_steps = Some(cfg.n_obs_steps as i64);
    t.cond_dim = obs_dim as i64;
    t
}

impl PolicyModel for DiffusionPolicy {
    super::model::weights_in_fields!();
    fn compute_loss(&self, obs: &Tensor, images: Option<&Tensor>, action: &Tensor) -> anyhow::Result<Tensor> {
        DiffusionPolicy::compute_loss(self, obs, images, action)
    }
    fn predict_action(&self, obs: &Tensor, images: Option<&Tensor>, steps: usize, noise: &mut dyn NoiseSource) -> anyhow::Result<ActionChunk> {
        DiffusionPolicy::predict_action(self, obs, images, steps, noise)
    }
    fn reads_images(&self) -> bool {
        true
    }
    fn image_config(&self) -> Option<&super::image_obs::ImageObsConfig> {
        DiffusionPolicy::image_config(self)
    }
    fn set_training(&mut self, on: bool) {
        DiffusionPolicy::set_training(self, on)
    }
    fn weight_decay_groups(&self) -> anyhow::Result<Option<BTreeMap<String, bool>>> {
        DiffusionPolicy::weight_decay_groups(self)
    }
    fn load_pretrained(&self) -> anyhow::Result<()> {
        self.load_pretrained_backbone()
    }
}
