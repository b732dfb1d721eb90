//! [`Policy`]: one type over the six policy kinds (the four of the Push-T comparison, Chi et al.,
//! RSS 2023, Table 1, and the Consistency Policy's teacher and student), so that training,
//! checkpoints and evaluation are written once.
//!
//! | kind | network | action per call |
//! |---|---|---|
//! | `diffusion` | ConditionalUnet1D or transformer, DDPM/DDIM over the chunk | T_e of a T-long chunk |
//! | `bc_mse` | the same networks, regressing the chunk | T_e of a T-long chunk |
//! | `lstm_gmm` | robomimic BC-RNN with a GMM head | 1, LSTM state carried across steps |
//! | `ibc` | energy MLP + derivative-free optimisation | T_a (1) |
//! | `edm` | ConditionalUnet1D, EDM (Karras) Heun sampler | T_e of a T-long chunk |
//! | `consistency` | the U-Net with stop-time input, 1–3 jumps | T_e of a T-long chunk |
//!
//! Every kind implements [`PolicyModel`] in its own file and is built by [`super::registry`].
//! Every kind reads raw (unnormalized) windows and owns its [`LinearNormalizer`] with fields
//! `obs` and `action`; parameter names are the reference's state-dict names of each kind.
use std::any::Any;
use std::collections::BTreeMap;

use tch::nn::VarStore;
use tch::{Device, Tensor};

use super::config::{PolicyConfig, PolicyKind};
use super::consistency::ConsistencyPolicy;
use super::diffusion::{ActionChunk, DiffusionPolicy};
use super::edm::EdmPolicy;
use super::image_obs::ImageObsConfig;
use super::lstm_gmm::RnnState;
use super::model::PolicyModel;
use super::registry;
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;

/// A policy of any kind, with its windows and data dimensions.
pub struct Policy {
    /// The resolved policy config (data-dependent network widths filled in,
    /// [`registry::resolve`]).
    pub cfg: PolicyConfig,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub(super) model: Box<dyn PolicyModel>,
    /// The libtorch-free engine, when [`Policy::select_runtime`] attached it: then
    /// [`Policy::predict_action`] runs there (see [`super::engine`]).
    pub(super) native: Option<Box<diffpolicy_runtime::NativePolicy>>,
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
        let cfg = registry::resolve(cfg, obs_dim, action_dim);
        let model = registry::build(&cfg, obs_dim, action_dim, normalizer, device)?;
        Ok(Self { cfg, obs_dim, action_dim, model, native: None })
    }

    pub fn kind(&self) -> PolicyKind {
        self.cfg.kind
    }

    /// The kind's network, when it is a `T` (for what only that kind has).
    pub fn downcast_ref<T: PolicyModel>(&self) -> Option<&T> {
        (self.model.as_ref() as &dyn Any).downcast_ref()
    }

    /// [`downcast_ref`](Self::downcast_ref), mutably.
    pub fn downcast_mut<T: PolicyModel>(&mut self) -> Option<&mut T> {
        (self.model.as_mut() as &mut dyn Any).downcast_mut()
    }

    pub fn vs(&self) -> &VarStore {
        self.model.vs()
    }

    pub fn vs_mut(&mut self) -> &mut VarStore {
        self.model.vs_mut()
    }

    pub fn normalizer(&self) -> &LinearNormalizer {
        self.model.normalizer()
    }

    pub fn device(&self) -> Device {
        self.vs().device()
    }

    /// Number of trainable parameters.
    pub fn num_params(&self) -> i64 {
        self.vs().trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// The diffusion (or BC-MSE) policy, for what only it has (the scheduler).
    pub fn unet(&self) -> Option<&DiffusionPolicy> {
        self.downcast_ref()
    }

    /// Replaces the noise scheduler of a diffusion policy (e.g. DDIM instead of DDPM).
    pub fn set_scheduler(&mut self, cfg: &crate::diffusion::SchedulerConfig) -> anyhow::Result<()> {
        let kind = self.kind();
        match self.downcast_mut::<DiffusionPolicy>() {
            Some(p) if kind == PolicyKind::Diffusion => p.set_scheduler(cfg)?,
            _ => anyhow::bail!("a {} policy has no noise scheduler to change", kind.name()),
        }
        if let Some(n) = &mut self.native {
            n.set_scheduler_config(cfg)?;
        }
        self.cfg.scheduler = cfg.clone();
        Ok(())
    }

    /// Executes `n` actions per chunk instead of the trained `n_action_steps` (a diffusion policy
    /// on the tch engine; the chunk must still hold them from index T_o − 1).
    ///
    /// # Errors
    /// Another kind, the native engine attached, or `n` outside 1..=horizon − (T_o − 1).
    pub fn set_action_steps(&mut self, n: usize) -> anyhow::Result<()> {
        let (kind, start, horizon) = (self.kind(), self.cfg.n_obs_steps - 1, self.cfg.horizon);
        anyhow::ensure!(n >= 1 && start + n <= horizon, "n_action_steps {n}: a chunk of {horizon} steps holds 1 to {} actions from index {start}", horizon - start);
        anyhow::ensure!(self.native.is_none(), "n_action_steps: the native runtime keeps the trained {}; evaluate with --runtime tch", self.cfg.n_action_steps);
        match self.downcast_mut::<DiffusionPolicy>() {
            Some(p) if kind == PolicyKind::Diffusion => p.cfg.n_action_steps = n,
            _ => anyhow::bail!("n_action_steps: a {} policy executes its trained number of actions", kind.name()),
        }
        self.cfg.n_action_steps = n;
        Ok(())
    }

    /// Training mode switches dropout on (IBC's energy MLP, the diffusion transformer, a U-Net
    /// with `unet.dropout`).
    pub fn set_training(&mut self, on: bool) {
        self.model.set_training(on)
    }

    /// Which parameters get weight decay, by variable name, when the network has optimizer
    /// groups (the transformer's); `None`: every parameter.
    pub fn weight_decay_groups(&self) -> anyhow::Result<Option<BTreeMap<String, bool>>> {
        self.model.weight_decay_groups()
    }

    /// Refuses images for a kind that reads none.
    fn check_images(&self, images: Option<&Tensor>) -> anyhow::Result<()> {
        anyhow::ensure!(images.is_none() || self.model.reads_images(), "a {} policy takes no images", self.cfg.kind.name());
        Ok(())
    }

    /// Training loss for a batch of raw windows ([`PolicyModel::compute_loss`]).
    ///
    /// # Shapes
    /// - `obs`: (B, T, Do), raw; `action`: (B, T, Da), raw (T = `horizon`)
    /// - `images`: (B, T, N, C, H, W) in [0, 1], for a visuomotor policy (`None` otherwise)
    /// - returns a scalar
    pub fn compute_loss(&self, obs: &Tensor, images: Option<&Tensor>, action: &Tensor) -> anyhow::Result<Tensor> {
        self.check_images(images)?;
        self.model.compute_loss(obs, images, action)
    }

    /// Whether the policy reads camera images (`policy.image`).
    pub fn is_visuomotor(&self) -> bool {
        self.image_config().is_some()
    }

    /// Starts a fresh run's pretrained parts: a visuomotor policy's image backbone
    /// (`policy.image.pretrained_backbone`); nothing for the other kinds.
    pub fn load_pretrained(&self) -> anyhow::Result<()> {
        self.model.load_pretrained()
    }

    /// The cameras and encoder of a visuomotor policy (`None` for one without images).
    pub fn image_config(&self) -> Option<&ImageObsConfig> {
        self.model.image_config()
    }

    /// What the trainer does after every optimizer step: the consistency student refreshes its
    /// target network (the reference's target EMA decay is 0); the other kinds do nothing.
    pub fn after_step(&mut self) -> anyhow::Result<()> {
        self.model.after_step()
    }

    /// The consistency student's EDM teacher: loads `policy.consistency.teacher_checkpoint`
    /// (EMA weights when `teacher_ema`) and attaches it; `warm_start` also copies its weights
    /// into the student (a fresh run, not a resume). Other kinds need no teacher. The caller holds
    /// [`crate::torch_rng_lock`] (the trainer does).
    pub fn attach_teacher(&mut self, warm_start: bool) -> anyhow::Result<()> {
        if self.kind() != PolicyKind::Consistency {
            return Ok(());
        }
        let c = self.cfg.consistency_config();
        let path = std::path::Path::new(&c.teacher_checkpoint);
        let (teacher, _) = super::checkpoint::load_policy_holding_rng_lock(path, c.teacher_ema)
            .map_err(|e| anyhow::anyhow!("policy.consistency.teacher_checkpoint: {e:#}"))?;
        let teacher_kind = teacher.kind();
        let Ok(teacher) = (teacher.model as Box<dyn Any>).downcast::<EdmPolicy>() else {
            anyhow::bail!("policy.consistency.teacher_checkpoint {}: a {} policy, not an EDM teacher", path.display(), teacher_kind.name());
        };
        let Some(student) = self.downcast_mut::<ConsistencyPolicy>() else {
            anyhow::bail!("internal: a consistency policy whose network is not the student");
        };
        student.set_teacher(*teacher)?;
        if warm_start {
            student.warm_start()?;
        }
        student.after_step()
    }

    /// Whether the policy carries a recurrent state across environment steps
    /// ([`Self::step_recurrent`] instead of [`Self::predict_action`] in closed loop).
    pub fn is_recurrent(&self) -> bool {
        self.model.is_recurrent()
    }

    /// A stateless prediction from a raw observation window ([`PolicyModel::predict_action`]).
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
        self.check_images(images)?;
        match &self.native {
            Some(n) => super::engine::predict_native(n, obs, images, num_inference_steps, noise),
            None => self.model.predict_action(obs, images, num_inference_steps, noise),
        }
    }

    /// [`DiffusionPolicy::predict_action_continuing`] (or the consistency student's): a chunk
    /// sampled to continue the chunks in `c` (real-time chunking); the tch engine only (the
    /// guidance differentiates through the network).
    pub fn predict_action_continuing(
        &self,
        obs: &Tensor,
        images: Option<&Tensor>,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
        c: &super::diffusion::Continuation,
    ) -> anyhow::Result<ActionChunk> {
        self.check_images(images)?;
        anyhow::ensure!(self.native.is_none(), "real-time chunking differentiates through the network: use the tch runtime (--runtime tch)");
        if let Some(p) = self.downcast_ref::<super::diffusion::DiffusionPolicy>() {
            return p.predict_action_continuing(obs, images, num_inference_steps, noise, c);
        }
        let p = self.downcast_ref::<super::consistency::ConsistencyPolicy>().ok_or_else(|| {
            anyhow::anyhow!("real-time chunking guides a diffusion or consistency policy's sampler; this is a {} policy", self.kind().name())
        })?;
        p.predict_action_continuing(obs, num_inference_steps, noise, c)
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
        anyhow::ensure!(self.is_recurrent(), "a {} policy is not recurrent", self.cfg.kind.name());
        self.model.step_recurrent(obs_t, state, noise)
    }
}
