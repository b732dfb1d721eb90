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
//! Parameter paths equal diffusion_policy's policy state_dict: `model.*` for the network and
//! `normalizer.params_dict.{obs,action}.*` for the normalizer.
use tch::{nn::VarStore, Device, Kind, Tensor};

use std::collections::BTreeMap;

use crate::config::{NoiseNetKind, PolicyConfig, PolicyKind};
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::{NoiseSource, Scheduler};
use crate::nn::{ConditionalUnet1D, ConditionalUnet1DConfig, TransformerForDiffusion, TransformerForDiffusionConfig};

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
        anyhow::ensure!(cfg.kind.uses_unet(), "a {} policy does not run on the U-Net", cfg.kind.name());
        normalizer.check_dims(&[("obs", obs_dim), ("action", action_dim)])?;
        let mut cfg = cfg.clone();
        let vs = VarStore::new(device);
        let net = match cfg.network {
            NoiseNetKind::Unet => {
                cfg.unet = unet_config_for(&cfg, obs_dim, action_dim);
                NoiseNet::Unet(ConditionalUnet1D::new(&(vs.root() / "model"), &cfg.unet)?)
            }
            NoiseNetKind::Transformer => {
                let t = transformer_config_for(&cfg, obs_dim, action_dim);
                let net = TransformerForDiffusion::new(&(vs.root() / "model"), &t)?;
                cfg.transformer = Some(t);
                NoiseNet::Transformer(net)
            }
        };
        let scheduler = Scheduler::new(&cfg.scheduler)?;
        Ok(Self { cfg, obs_dim, action_dim, vs, net, scheduler, normalizer, training: false })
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

    /// The network on normalized inputs.
    ///
    /// # Shapes
    /// - `x`: (B, T, Da); `t`: (B,); `nobs`: (B, ≥T_o, Do) → (B, T, Da)
    fn predict(&self, x: &Tensor, t: &Tensor, nobs: &Tensor, train: bool) -> anyhow::Result<Tensor> {
        let b = nobs.size()[0];
        let to = self.cfg.n_obs_steps as i64;
        let window = nobs.f_narrow(1, 0, to)?;
        Ok(match &self.net {
            NoiseNet::Unet(u) => u.forward(x, t, Some(&window.f_reshape([b, -1])?))?,
            NoiseNet::Transformer(tr) => tr.forward_t(x, t, Some(&window), train)?,
        })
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
    /// - `action`: (B, T, Da), raw
    /// - returns a scalar
    pub fn compute_loss(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        let nobs = self.normalizer.normalize("obs", obs)?;
        let nact = self.normalizer.normalize("action", action)?;
        let b = nact.size()[0];
        match self.cfg.kind {
            PolicyKind::Diffusion => {
                let noise = nact.randn_like();
                let n = self.scheduler.config().num_train_timesteps as i64;
                let t = Tensor::randint(n, [b], (Kind::Int64, nact.device()));
                let noisy = self.scheduler.add_noise(&nact, &noise, &t);
                let pred = self.predict(&noisy, &t, &nobs, self.training)?;
                let target = self.scheduler.training_target(&nact, &noise);
                Ok(pred.f_mse_loss(target, tch::Reduction::Mean)?)
            }
            // BC-MSE (`new` admits no other kind).
            _ => {
                let pred = self.bc_forward(&nobs, b, nact.size()[1], self.training)?;
                Ok(pred.f_mse_loss(&nact, tch::Reduction::Mean)?)
            }
        }
    }

    fn bc_forward(&self, nobs: &Tensor, b: i64, horizon: i64, train: bool) -> anyhow::Result<Tensor> {
        let zeros = Tensor::f_zeros([b, horizon, self.action_dim as i64], (Kind::Float, nobs.device()))?;
        let t = Tensor::f_zeros([b], (Kind::Int64, nobs.device()))?;
        self.predict(&zeros, &t, nobs, train)
    }

    /// Samples an action chunk for a batch of raw observation windows.
    ///
    /// # Shapes
    /// - `obs`: (B, T_o, Do), raw
    /// - returns actions (B, T_e, Da) and the whole horizon (B, T, Da), raw
    pub fn predict_action(
        &self,
        obs: &Tensor,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<ActionChunk> {
        let _guard = tch::no_grad_guard();
        let nobs = self.normalizer.normalize("obs", obs)?;
        let b = nobs.size()[0];
        let shape = [b, self.cfg.horizon as i64, self.action_dim as i64];
        let naction = match self.cfg.kind {
            PolicyKind::Diffusion => {
                let x_t = noise.randn(&shape, Kind::Float, nobs.device())?;
                let steps = if num_inference_steps == 0 {
                    self.scheduler.config().default_inference_steps()
                } else {
                    num_inference_steps
                };
                let mut model = |x: &Tensor, t: i64| -> anyhow::Result<Tensor> {
                    let tt = Tensor::full([b], t, (Kind::Int64, x.device()));
                    self.predict(x, &tt, &nobs, false)
                };
                self.scheduler.sample(x_t, steps, &mut model, noise)?
            }
            _ => self.bc_forward(&nobs, b, shape[1], false)?,
        };
        let action_pred = self.normalizer.unnormalize("action", &naction)?;
        let start = self.cfg.n_obs_steps as i64 - 1;
        let action = action_pred.f_narrow(1, start, self.cfg.n_action_steps as i64)?;
        Ok(ActionChunk { action, action_pred })
    }
}

/// The U-Net config with its data-dependent dimensions filled in.
pub fn unet_config_for(cfg: &PolicyConfig, obs_dim: usize, action_dim: usize) -> ConditionalUnet1DConfig {
    let mut unet = cfg.unet.clone();
    unet.input_dim = action_dim as i64;
    unet.global_cond_dim = Some((obs_dim * cfg.n_obs_steps) as i64);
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
