//! [`Policy`]: one type over the six policy kinds (the four of the Push-T comparison, Chi et al.,
//! RSS 2023, Table 1, and the Consistency Policy's teacher and student), so that training,
//! checkpoints and evaluation are written once.
//!
//! | kind | network | action per call |
//! |---|---|---|
//! | `diffusion` | ConditionalUnet1D, DDPM/DDIM over the chunk | T_e of a T-long chunk |
//! | `bc_mse` | the same U-Net, regressing the chunk | T_e of a T-long chunk |
//! | `lstm_gmm` | robomimic BC-RNN with a GMM head | 1, LSTM state carried across steps |
//! | `ibc` | energy MLP + derivative-free optimisation | T_a (1) |
//! | `edm` | ConditionalUnet1D, EDM (Karras) Heun sampler | T_e of a T-long chunk |
//! | `consistency` | the U-Net with stop-time input, 1–3 jumps | T_e of a T-long chunk |
//!
//! Every kind reads raw (unnormalized) windows and owns its [`LinearNormalizer`] with fields
//! `obs` and `action`; parameter names are the reference's state-dict names of each kind.
use tch::nn::VarStore;
use tch::{Device, Tensor};

use super::consistency::ConsistencyPolicy;
use super::diffusion::{ActionChunk, DiffusionPolicy};
use super::edm::EdmPolicy;
use super::ibc::IbcPolicy;
use super::lstm_gmm::{LstmGmmPolicy, RnnState};
use crate::policy::config::{PolicyConfig, PolicyKind};
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;

/// The network of one policy kind.
pub enum PolicyModel {
    /// `diffusion` and `bc_mse`.
    Unet(DiffusionPolicy),
    LstmGmm(LstmGmmPolicy),
    Ibc(IbcPolicy),
    Edm(EdmPolicy),
    Consistency(ConsistencyPolicy),
}

/// Calls `$body` with `$p` bound to the inner policy, whatever its kind.
macro_rules! each {
    ($model:expr, $p:ident => $body:expr) => {
        match $model {
            PolicyModel::Unet($p) => $body,
            PolicyModel::LstmGmm($p) => $body,
            PolicyModel::Ibc($p) => $body,
            PolicyModel::Edm($p) => $body,
            PolicyModel::Consistency($p) => $body,
        }
    };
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
            PolicyKind::Edm => {
                let p = EdmPolicy::new(&cfg.edm_config(), obs_dim, action_dim, normalizer, device)?;
                (PolicyModel::Edm(p), cfg.clone())
            }
            // The teacher is attached by the trainer ([`Self::attach_teacher`]); inference needs none.
            PolicyKind::Consistency => {
                let p = ConsistencyPolicy::new(&cfg.consistency_config(), obs_dim, action_dim, normalizer, device)?;
                (PolicyModel::Consistency(p), cfg.clone())
            }
        };
        Ok(Self { cfg, obs_dim, action_dim, model })
    }

    pub fn kind(&self) -> PolicyKind {
        self.cfg.kind
    }

    pub fn vs(&self) -> &VarStore {
        each!(&self.model, p => &p.vs)
    }

    pub fn vs_mut(&mut self) -> &mut VarStore {
        each!(&mut self.model, p => &mut p.vs)
    }

    pub fn normalizer(&self) -> &LinearNormalizer {
        each!(&self.model, p => &p.normalizer)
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
            PolicyModel::LstmGmm(_) | PolicyModel::Ibc(_) | PolicyModel::Edm(_) | PolicyModel::Consistency(_) => None,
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
            PolicyModel::Unet(_) | PolicyModel::LstmGmm(_) | PolicyModel::Ibc(_) | PolicyModel::Edm(_) | PolicyModel::Consistency(_) => anyhow::bail!("a {} policy has no noise scheduler to change", self.cfg.kind.name()),
        }
    }

    /// Training mode switches dropout on (IBC's energy MLP, the diffusion transformer, a U-Net
    /// with `unet.dropout`).
    pub fn set_training(&mut self, on: bool) {
        match &mut self.model {
            PolicyModel::Unet(p) => p.set_training(on),
            PolicyModel::Ibc(p) => p.set_training(on),
            PolicyModel::Edm(p) => p.set_training(on),
            PolicyModel::Consistency(p) => p.set_training(on),
            PolicyModel::LstmGmm(_) => {}
        }
    }

    /// Which parameters get weight decay, by variable name, when the network has optimizer
    /// groups (the transformer's); `None`: every parameter.
    pub fn weight_decay_groups(&self) -> anyhow::Result<Option<std::collections::BTreeMap<String, bool>>> {
        match &self.model {
            PolicyModel::Unet(p) => p.weight_decay_groups(),
            PolicyModel::LstmGmm(_) | PolicyModel::Ibc(_) | PolicyModel::Edm(_) | PolicyModel::Consistency(_) => Ok(None),
        }
    }

    /// Training loss for a batch of raw windows.
    ///
    /// # Shapes
    /// - `obs`: (B, T, Do), raw; `action`: (B, T, Da), raw (T = `horizon`)
    /// - `images`: (B, T, N, C, H, W) in [0, 1], for a visuomotor policy (`None` otherwise)
    /// - returns a scalar
    pub fn compute_loss(&self, obs: &Tensor, images: Option<&Tensor>, action: &Tensor) -> anyhow::Result<Tensor> {
        match &self.model {
            PolicyModel::Unet(p) => p.compute_loss(obs, images, action),
            _ if images.is_some() => anyhow::bail!("a {} policy takes no images", self.cfg.kind.name()),
            PolicyModel::LstmGmm(p) => p.compute_loss(obs, action),
            PolicyModel::Ibc(p) => p.compute_loss(obs, action),
            PolicyModel::Edm(p) => p.compute_loss(obs, action),
            PolicyModel::Consistency(p) => p.compute_loss(obs, action),
        }
    }

    /// Whether the policy reads camera images (`policy.image`).
    pub fn is_visuomotor(&self) -> bool {
        self.image_config().is_some()
    }

    /// Starts a fresh run's pretrained parts: a visuomotor policy's image backbone
    /// (`policy.image.pretrained_backbone`); nothing for the other kinds.
    pub fn load_pretrained(&self) -> anyhow::Result<()> {
        match &self.model {
            PolicyModel::Unet(p) => p.load_pretrained_backbone(),
            PolicyModel::LstmGmm(_) | PolicyModel::Ibc(_) | PolicyModel::Edm(_) | PolicyModel::Consistency(_) => Ok(()),
        }
    }

    /// The cameras and encoder of a visuomotor policy (`None` for one without images).
    pub fn image_config(&self) -> Option<&super::image_obs::ImageObsConfig> {
        match &self.model {
            PolicyModel::Unet(p) => p.image_config(),
            PolicyModel::LstmGmm(_) | PolicyModel::Ibc(_) | PolicyModel::Edm(_) | PolicyModel::Consistency(_) => None,
        }
    }

    /// What the trainer does after every optimizer step: the consistency student refreshes its
    /// target network (the reference's target EMA decay is 0); the other kinds do nothing.
    pub fn after_step(&mut self) -> anyhow::Result<()> {
        match &mut self.model {
            PolicyModel::Consistency(p) => p.after_step(),
            PolicyModel::Unet(_) | PolicyModel::LstmGmm(_) | PolicyModel::Ibc(_) | PolicyModel::Edm(_) => Ok(()),
        }
    }

    /// The consistency student's EDM teacher: loads `policy.consistency.teacher_checkpoint`
    /// (EMA weights when `teacher_ema`) and attaches it; `warm_start` also copies its weights
    /// into the student (a fresh run, not a resume). Other kinds need no teacher. The caller holds
    /// [`crate::torch_rng_lock`] (the trainer does).
    pub fn attach_teacher(&mut self, warm_start: bool) -> anyhow::Result<()> {
        let PolicyModel::Consistency(student) = &mut self.model else { return Ok(()) };
        let c = self.cfg.consistency_config();
        let path = std::path::Path::new(&c.teacher_checkpoint);
        let (teacher, _) = super::checkpoint::load_policy_holding_rng_lock(path, c.teacher_ema)
            .map_err(|e| anyhow::anyhow!("policy.consistency.teacher_checkpoint: {e:#}"))?;
        let PolicyModel::Edm(teacher) = teacher.model else {
            anyhow::bail!("policy.consistency.teacher_checkpoint {}: a {} policy, not an EDM teacher", path.display(), teacher.cfg.kind.name());
        };
        student.set_teacher(teacher)?;
        if warm_start {
            student.warm_start()?;
        }
        student.after_step()
    }

    /// Whether the policy carries a recurrent state across environment steps
    /// ([`Self::step_recurrent`] instead of [`Self::predict_action`] in closed loop).
    pub fn is_recurrent(&self) -> bool {
        matches!(self.model, PolicyModel::LstmGmm(_))
    }

    /// A stateless prediction from a raw observation window.
    ///
    /// # Shapes
    /// - `obs`: (B, T_o, Do), raw; `images`: (B, T_o, N, C, H, W) in [0, 1] for a visuomotor policy
    /// - returns the executable actions (B, T_e, Da) and the whole prediction, raw
    pub fn predict_action(
        &self,
        obs: &Tensor,
        images: Option<&Tensor>,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<ActionChunk> {
        match &self.model {
            PolicyModel::Unet(p) => p.predict_action(obs, images, num_inference_steps, noise),
            _ if images.is_some() => anyhow::bail!("a {} policy takes no images", self.cfg.kind.name()),
            PolicyModel::LstmGmm(p) => p.predict_action(obs, num_inference_steps, noise),
            PolicyModel::Ibc(p) => p.predict_action(obs, num_inference_steps, noise),
            PolicyModel::Edm(p) => p.predict_action(obs, num_inference_steps, noise),
            PolicyModel::Consistency(p) => p.predict_action(obs, num_inference_steps, noise),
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
            PolicyModel::Unet(_) | PolicyModel::Ibc(_) | PolicyModel::Edm(_) | PolicyModel::Consistency(_) => anyhow::bail!("a {} policy is not recurrent", self.cfg.kind.name()),
        }
    }
}
