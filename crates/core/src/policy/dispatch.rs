//! [`Policy`]: one type over the four policy kinds of the Push-T comparison (Chi et al., RSS
//! 2023, Table 1), so that training, checkpoints and evaluation are written once.
//!
//! | kind | network | action per call |
//! |---|---|---|
//! | `diffusion` | ConditionalUnet1D, DDPM/DDIM over the chunk | T_e of a T-long chunk |
//! | `bc_mse` | the same U-Net, regressing the chunk | T_e of a T-long chunk |
//! | `lstm_gmm` | robomimic BC-RNN with a GMM head | 1, LSTM state carried across steps |
//! | `ibc` | energy MLP + derivative-free optimisation | T_a (1) |
//!
//! Every kind reads raw (unnormalized) windows and owns its [`LinearNormalizer`] with fields
//! `obs` and `action`; parameter names are the reference's state-dict names of each kind.
use tch::nn::VarStore;
use tch::{Device, Tensor};

use super::diffusion::{ActionChunk, DiffusionPolicy};
use super::ibc::IbcPolicy;
use super::lstm_gmm::{LstmGmmPolicy, RnnState};
use crate::config::{PolicyConfig, PolicyKind};
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;

/// The network of one policy kind.
pub enum PolicyModel {
    /// `diffusion` and `bc_mse`.
    Unet(DiffusionPolicy),
    LstmGmm(LstmGmmPolicy),
    Ibc(IbcPolicy),
}

/// A policy of any kind, with its windows and data dimensions.
pub struct Policy {
    /// The resolved policy config (data-dependent U-Net widths filled in).
    pub cfg: PolicyConfig,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub model: PolicyModel,
}

impl Policy {
    /// Builds `cfg.kind`'s network for `obs_dim`/`action_dim` data with fresh weights.
    pub fn new(
        cfg: &PolicyConfig,
        obs_dim: usize,
        action_dim: usize,
        normalizer: LinearNormalizer,
        device: Device,
    ) -> anyhow::Result<Self> {
        let (model, cfg) = match cfg.kind {
            PolicyKind::Diffusion | PolicyKind::BcMse => {
                let p = DiffusionPolicy::new(cfg, obs_dim, action_dim, normalizer, device)?;
                let cfg = p.cfg.clone();
                (PolicyModel::Unet(p), cfg)
            }
            PolicyKind::LstmGmm => {
                let p = LstmGmmPolicy::new(&cfg.lstm_gmm_config(), obs_dim, action_dim, normalizer, device)?;
                (PolicyModel::LstmGmm(p), cfg.clone())
            }
            PolicyKind::Ibc => {
                let p = IbcPolicy::new(&cfg.ibc_config(), obs_dim, action_dim, normalizer, device)?;
                (PolicyModel::Ibc(p), cfg.clone())
            }
        };
        Ok(Self { cfg, obs_dim, action_dim, model })
    }

    pub fn kind(&self) -> PolicyKind {
        self.cfg.kind
    }

    pub fn vs(&self) -> &VarStore {
        match &self.model {
            PolicyModel::Unet(p) => &p.vs,
            PolicyModel::LstmGmm(p) => &p.vs,
            PolicyModel::Ibc(p) => &p.vs,
        }
    }

    pub fn vs_mut(&mut self) -> &mut VarStore {
        match &mut self.model {
            PolicyModel::Unet(p) => &mut p.vs,
            PolicyModel::LstmGmm(p) => &mut p.vs,
            PolicyModel::Ibc(p) => &mut p.vs,
        }
    }

    pub fn normalizer(&self) -> &LinearNormalizer {
        match &self.model {
            PolicyModel::Unet(p) => &p.normalizer,
            PolicyModel::LstmGmm(p) => &p.normalizer,
            PolicyModel::Ibc(p) => &p.normalizer,
        }
    }

    pub fn device(&self) -> Device {
        self.vs().device()
    }

    /// Number of trainable parameters.
    pub fn num_params(&self) -> i64 {
        self.vs().trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// The U-Net policy, for what only it has (the scheduler).
    pub fn unet(&self) -> Option<&DiffusionPolicy> {
        match &self.model {
            PolicyModel::Unet(p) => Some(p),
            _ => None,
        }
    }

    /// Replaces the noise scheduler of a diffusion policy (e.g. DDIM instead of DDPM).
    pub fn set_scheduler(&mut self, cfg: &crate::diffusion::SchedulerConfig) -> anyhow::Result<()> {
        match &mut self.model {
            PolicyModel::Unet(p) if p.cfg.kind == PolicyKind::Diffusion => {
                p.set_scheduler(cfg)?;
                self.cfg.scheduler = cfg.clone();
                Ok(())
            }
            _ => anyhow::bail!("a {} policy has no noise scheduler to change", self.cfg.kind.name()),
        }
    }

    /// Training mode switches dropout on (IBC's energy MLP, the diffusion transformer).
    pub fn set_training(&mut self, on: bool) {
        match &mut self.model {
            PolicyModel::Unet(p) => p.set_training(on),
            PolicyModel::Ibc(p) => p.set_training(on),
            PolicyModel::LstmGmm(_) => {}
        }
    }

    /// Which parameters get weight decay, by variable name, when the network has optimizer
    /// groups (the transformer's); `None`: every parameter.
    pub fn weight_decay_groups(&self) -> anyhow::Result<Option<std::collections::BTreeMap<String, bool>>> {
        match &self.model {
            PolicyModel::Unet(p) => p.weight_decay_groups(),
            _ => Ok(None),
        }
    }

    /// Training loss for a batch of raw windows.
    ///
    /// # Shapes
    /// - `obs`: (B, T, Do), raw; `action`: (B, T, Da), raw (T = `horizon`)
    /// - returns a scalar
    pub fn compute_loss(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        match &self.model {
            PolicyModel::Unet(p) => p.compute_loss(obs, action),
            PolicyModel::LstmGmm(p) => p.compute_loss(obs, action),
            PolicyModel::Ibc(p) => p.compute_loss(obs, action),
        }
    }

    /// Whether the policy carries a recurrent state across environment steps
    /// ([`Self::step_recurrent`] instead of [`Self::predict_action`] in closed loop).
    pub fn is_recurrent(&self) -> bool {
        matches!(self.model, PolicyModel::LstmGmm(_))
    }

    /// A stateless prediction from a raw observation window.
    ///
    /// # Shapes
    /// - `obs`: (B, T_o, Do), raw
    /// - returns the executable actions (B, T_e, Da) and the whole prediction, raw
    pub fn predict_action(
        &self,
        obs: &Tensor,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<ActionChunk> {
        match &self.model {
            PolicyModel::Unet(p) => p.predict_action(obs, num_inference_steps, noise),
            PolicyModel::LstmGmm(p) => p.predict_action(obs, num_inference_steps, noise),
            PolicyModel::Ibc(p) => p.predict_action(obs, num_inference_steps, noise),
        }
    }

    /// One closed-loop step of a recurrent policy; `state` starts as `None` and is created (and
    /// periodically re-zeroed, as robomimic does) by the policy.
    ///
    /// # Shapes
    /// - `obs_t`: (B, Do), raw; returns (B, Da), raw
    pub fn step_recurrent(
        &self,
        obs_t: &Tensor,
        state: &mut Option<RnnState>,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<Tensor> {
        match &self.model {
            PolicyModel::LstmGmm(p) => p.step_lazy(obs_t, state, noise),
            _ => anyhow::bail!("a {} policy is not recurrent", self.cfg.kind.name()),
        }
    }
}
