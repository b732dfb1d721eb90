//! The Consistency Policy student (Prasad et al., "Consistency Policy: Accelerated Visuomotor
//! Policies via Consistency Distillation", RSS 2024, `ctm_policy.py`): a CTM (Kim et al., ICLR
//! 2024) distilled from an [`EdmPolicy`] teacher, acting in 1–3 network evaluations
//! (docs/CONSISTENCY.md);
//! the maths is in [`crate::consistency`].
//!
//! - **Network**: the teacher's U-Net with `stop_time_cond`, cond = [emb(t) ‖ emb(s) ‖ global],
//!   global = flatten(normalize(obs[:, :T_o])) as the teacher's. The student's jump is
//!   G_θ(x, t, s) = (s/t)·x + (1 − s/t)·(c_skip(t)·x + c_out(t)·F_θ(c_in(t)·x, t, s, cond))
//!   ([`crate::consistency::ctm::jump`]).
//! - **Warm start**: every teacher tensor copied, the FiLM weights widened by zero stop-time
//!   columns ([`crate::consistency::warm_start`]), so at first the student's g is the teacher's D.
//! - **Training**: L = α·L_ctm + β·L_dsm on the normalized action chunk
//!   ([`crate::consistency::distill`]); the target network θ⁻ is a frozen copy of the student,
//!   refreshed by [`ConsistencyPolicy::after_step`] after every optimizer step (the reference's
//!   target EMA with decay 0). Teacher and target live in their own `VarStore`s: only the
//!   student's `model.*` is trained and saved.
//! - **Inference**: x ~ N(0, I), a = G(x, σ_max, σ_min), then for each σₖ of the chain
//!   a ← G(a + σₖ·ε, σₖ, σ_min), all clamped to [−1, 1]; unnormalized, the executable actions are
//!   `[T_o − 1, T_o − 1 + T_e)`. Every draw comes from the caller's [`NoiseSource`].
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device, Tensor};

use super::diffusion::{continuation_guide, ActionChunk, Continuation};
use super::edm::{ChunkWindows, EdmPolicy};
use crate::consistency::distill::distill_losses;
use crate::consistency::{
    ctm, student_state_from_teacher, DistillConfig, DistillLosses, DistillNets, Karras, KarrasConfig, StudentSamplingConfig,
};
use super::model::PolicyModel;
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;
use crate::nn::{load_into, ConditionalUnet1D, ConditionalUnet1DConfig};

/// The `[policy.consistency]` table. The windows and the U-Net are set from `[policy]` and
/// `[policy.unet]` (which must be the teacher's); `stop_time_cond` is switched on here.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ConsistencyConfig {
    /// T, T_o and T_e (T and T_o must be the teacher's).
    #[serde(skip)]
    pub windows: ChunkWindows,
    /// The network: the teacher's U-Net (`stop_time_cond` is set by the policy).
    #[serde(skip)]
    pub unet: ConditionalUnet1DConfig,
    /// The EDM teacher's checkpoint, for the trainer to load and attach
    /// ([`ConsistencyPolicy::set_teacher`]); not read by the policy itself. Default empty.
    pub teacher_checkpoint: String,
    /// Load the teacher's EMA weights where its run kept them (default true).
    pub teacher_ema: bool,
    /// The σ parameterization, which must equal the teacher's (the reference's by default).
    pub karras: KarrasConfig,
    /// The distillation losses (the reference's by default).
    pub distill: DistillConfig,
    /// Inference: 1 step (the default) or a chain.
    pub sampling: StudentSamplingConfig,
}

impl Default for ConsistencyConfig {
    fn default() -> Self {
        Self {
            windows: ChunkWindows::default(),
            unet: ConditionalUnet1DConfig::default(),
            teacher_checkpoint: String::new(),
            teacher_ema: true,
            karras: KarrasConfig::default(),
            distill: DistillConfig::default(),
            sampling: StudentSamplingConfig::default(),
        }
    }
}

impl ConsistencyConfig {
    /// Checks the windows, the σ parameterization, the distillation settings and the chain.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.windows.validate(&self.unet)?;
        self.distill.validate()?;
        self.sampling.sigmas(&Karras::new(&self.karras)?)?;
        Ok(())
    }
}

/// The Consistency Policy student, its frozen target copy and (for training) its frozen teacher.
pub struct ConsistencyPolicy {
    /// The resolved config (data widths filled in, `unet.stop_time_cond` set).
    pub cfg: ConsistencyConfig,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// The student's parameters, under `model.`: what the optimizer trains and checkpoints save.
    pub vs: VarStore,
    net: ConditionalUnet1D,
    target_vs: VarStore,
    target: ConditionalUnet1D,
    teacher: Option<EdmPolicy>,
    karras: Karras,
    /// The validated chain σ's of `cfg.sampling`.
    chain: Vec<f64>,
    pub normalizer: LinearNormalizer,
}

impl ConsistencyPolicy {
    /// Builds the student (fresh weights), its target copy, and no teacher: enough for inference
    /// from a checkpoint; training needs [`set_teacher`](Self::set_teacher) (and, for a new run,
    /// [`warm_start`](Self::warm_start)) or [`from_teacher`](Self::from_teacher).
    ///
    /// # Errors
    /// An invalid config, a normalizer without `obs`/`action` fields of these widths, or a U-Net
    /// that cannot be built.
    pub fn new(
        cfg: &ConsistencyConfig,
        obs_dim: usize,
        action_dim: usize,
        normalizer: LinearNormalizer,
        device: Device,
    ) -> anyhow::Result<Self> {
        cfg.validate()?;
        super::model::check_data_dims(obs_dim, action_dim, &normalizer)?;
        let unet = ConditionalUnet1DConfig { stop_time_cond: true, ..cfg.windows.unet_with_dims(&cfg.unet, obs_dim, action_dim) };
        let cfg = ConsistencyConfig { unet, ..cfg.clone() };
        let karras = Karras::new(&cfg.karras)?;
        let chain = cfg.sampling.sigmas(&karras)?;
        let vs = VarStore::new(device);
        let net = ConditionalUnet1D::new(&(vs.root() / "model"), &cfg.unet)?;
        let mut target_vs = VarStore::new(device);
        let target = ConditionalUnet1D::new(&(target_vs.root() / "model"), &cfg.unet)?;
        target_vs.freeze();
        let mut p = Self { cfg, obs_dim, action_dim, vs, net, target_vs, target, teacher: None, karras, chain, normalizer };
        p.after_step()?;
        Ok(p)
    }

    /// A student warm-started from `teacher` (its normalizer, dimensions and device), with the
    /// teacher attached: ready to distil.
    ///
    /// # Errors
    /// As [`new`](Self::new) and [`set_teacher`](Self::set_teacher).
    pub fn from_teacher(cfg: &ConsistencyConfig, teacher: EdmPolicy) -> anyhow::Result<Self> {
        let mut p = Self::new(cfg, teacher.obs_dim, teacher.action_dim, teacher.normalizer.clone(), teacher.device())?;
        p.set_teacher(teacher)?;
        p.warm_start()?;
        Ok(p)
    }

    /// Attaches the teacher (frozen from now on), after checking that it matches the student:
    /// data widths, horizon and T_o, U-Net (but for the stop time), σ parameterization and
    /// normalizer. The student's weights are not touched (see [`warm_start`](Self::warm_start)).
    pub fn set_teacher(&mut self, mut teacher: EdmPolicy) -> anyhow::Result<()> {
        let t = &teacher.cfg;
        anyhow::ensure!(
            (teacher.obs_dim, teacher.action_dim) == (self.obs_dim, self.action_dim),
            "the teacher is for obs/action widths ({}, {}), the student for ({}, {})",
            teacher.obs_dim,
            teacher.action_dim,
            self.obs_dim,
            self.action_dim
        );
        let (tw, sw) = (t.windows, self.cfg.windows);
        anyhow::ensure!(
            (tw.horizon, tw.n_obs_steps) == (sw.horizon, sw.n_obs_steps),
            "the teacher's horizon and n_obs_steps ({}, {}) differ from the student's ({}, {})",
            tw.horizon,
            tw.n_obs_steps,
            sw.horizon,
            sw.n_obs_steps
        );
        // Dropout has no parameters: a student may use it where its teacher did not.
        let student_unet = ConditionalUnet1DConfig { stop_time_cond: false, dropout: t.unet.dropout, ..self.cfg.unet.clone() };
        anyhow::ensure!(t.unet == student_unet, "the teacher's U-Net {:?} differs from the student's {:?}", t.unet, student_unet);
        anyhow::ensure!(
            t.karras == self.cfg.karras,
            "the teacher's karras config {:?} differs from the student's {:?}",
            t.karras,
            self.cfg.karras
        );
        anyhow::ensure!(teacher.normalizer == self.normalizer, "the teacher was trained with another normalizer (other data?)");
        anyhow::ensure!(teacher.device() == self.device(), "the teacher is on {:?}, the student on {:?}", teacher.device(), self.device());
        teacher.vs.freeze();
        self.teacher = Some(teacher);
        Ok(())
    }

    /// The attached teacher.
    pub fn teacher(&self) -> Option<&EdmPolicy> {
        self.teacher.as_ref()
    }

    /// Sets the student (and its target) to the attached teacher's weights, with zero stop-time
    /// columns in every FiLM weight (see the [module docs](self)). For a new run only: a resumed
    /// one loads the student from its checkpoint instead.
    pub fn warm_start(&mut self) -> anyhow::Result<()> {
        let teacher = self.teacher.as_ref().ok_or_else(|| anyhow::anyhow!("warm start: no teacher attached (set_teacher)"))?;
        let weights: BTreeMap<String, Tensor> = teacher.vs.variables().into_iter().collect();
        let state = student_state_from_teacher(&weights, self.cfg.unet.diffusion_step_embed_dim)?;
        load_into(&mut self.vs, &state, "")?;
        self.after_step()
    }

    /// Copies the student's weights into the target network θ⁻ (the reference's target EMA
    /// with decay 0). The trainer calls it after every optimizer step, and after loading the
    /// student's weights from a checkpoint.
    pub fn after_step(&mut self) -> anyhow::Result<()> {
        let weights: BTreeMap<String, Tensor> = self.vs.variables().into_iter().collect();
        load_into(&mut self.target_vs, &weights, "")?;
        Ok(())
    }

    /// Replaces the inference chain (e.g. the 3-step one of [`StudentSamplingConfig::three_step`]).
    pub fn set_sampling(&mut self, sampling: &StudentSamplingConfig) -> anyhow::Result<()> {
        self.chain = sampling.sigmas(&self.karras)?;
        self.cfg.sampling = sampling.clone();
        Ok(())
    }

    /// Whether sampling starts from N(0, σ_max²·I) (`true`, as consistency models sample) or from
    /// the reference's N(0, I) (`false`, the default; see [`KarrasConfig::scale_initial_noise`]).
    /// Inference only: training never draws an initial sample.
    pub fn set_initial_noise_scaling(&mut self, scaled: bool) -> anyhow::Result<()> {
        self.cfg.karras.scale_initial_noise = scaled;
        self.karras = Karras::new(&self.cfg.karras)?;
        Ok(())
    }

    /// Training mode switches the student's dropout on (where `unet.dropout` > 0); the target
    /// network and the teacher always run in evaluation mode, so the distillation targets are
    /// deterministic given the noise.
    pub fn set_training(&mut self, on: bool) {
        self.net.set_training(on);
    }

    /// The σ parameterization.
    pub fn karras(&self) -> &Karras {
        &self.karras
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Number of trainable parameters (the student's).
    pub fn num_params(&self) -> i64 {
        self.vs.trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// The distillation losses L_ctm, L_dsm and their weighted total for a batch of raw windows;
    /// every draw comes from libtorch's global generator.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw; `action`: (B, T, Da), raw; each loss is 0-d.
    ///
    /// # Errors
    /// No teacher attached, bad shapes, or a libtorch error.
    pub fn compute_losses(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<DistillLosses> {
        let teacher =
            self.teacher.as_ref().ok_or_else(|| anyhow::anyhow!("consistency distillation needs its EDM teacher: set_teacher first"))?;
        let cond = self.cfg.windows.condition(&self.normalizer, obs, self.obs_dim)?;
        let nact = self.cfg.windows.normalized_chunk(&self.normalizer, action, cond.size()[0], self.action_dim)?;
        let mut student =
            |x: &Tensor, t: &Tensor, s: &Tensor| -> anyhow::Result<Tensor> { Ok(self.net.forward_with_stop_time(x, t, s, Some(&cond))?) };
        let mut target = |x: &Tensor, t: &Tensor, s: &Tensor| -> anyhow::Result<Tensor> {
            Ok(self.target.forward_with_stop_time(x, t, s, Some(&cond))?)
        };
        let mut teacher_net = |x: &Tensor, t: &Tensor| teacher.network(x, t, &cond);
        let mut nets = DistillNets { student: &mut student, target: &mut target, teacher: &mut teacher_net };
        distill_losses(&self.karras, &self.cfg.distill, &mut nets, &nact)
    }

    /// The training loss α·L_ctm + β·L_dsm (see [`compute_losses`](Self::compute_losses)).
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw; `action`: (B, T, Da), raw; returns a 0-d tensor.
    pub fn compute_loss(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        Ok(self.compute_losses(obs, action)?.total)
    }

    /// The student's U-Net alone (no gradients), without the EDM preconditioning: the function
    /// `export --format onnx` writes.
    ///
    /// # Shapes
    /// - `x`: (B, T, Da); `t`, `s`: (B,); `cond`: (B, T_o·Do) → (B, T, Da)
    pub fn network_forward(&self, x: &Tensor, t: &Tensor, s: &Tensor, cond: &Tensor) -> anyhow::Result<Tensor> {
        let _guard = tch::no_grad_guard();
        Ok(self.net.forward_with_stop_time(x, t, s, Some(cond))?)
    }

    /// Samples an action chunk in 1 + len(chain) student evaluations. `num_inference_steps` = 0
    /// uses the configured sampling, 1 forces 1-step inference, and any other value must equal
    /// the configured chain's step count.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw; returns actions (B, T_e, Da) and the whole horizon (B, T, Da), raw.
    pub fn predict_action(&self, obs: &Tensor, num_inference_steps: usize, noise: &mut dyn NoiseSource) -> anyhow::Result<ActionChunk> {
        let _guard = tch::no_grad_guard();
        let chain = self.chain_for(num_inference_steps)?;
        let cond = self.cfg.windows.condition(&self.normalizer, obs, self.obs_dim)?;
        let shape = [cond.size()[0], self.cfg.windows.horizon as i64, self.action_dim as i64];
        let x_init = self.karras.initial_sample(&shape, cond.device(), noise)?;
        let mut student =
            |x: &Tensor, t: &Tensor, s: &Tensor| -> anyhow::Result<Tensor> { Ok(self.net.forward_with_stop_time(x, t, s, Some(&cond))?) };
        let naction = ctm::sample(&self.karras, &mut student, &x_init, chain, noise)?;
        self.cfg.windows.action_chunk(&self.normalizer, &naction)
    }

    /// [`Self::predict_action`] for a chunk that continues `c.prev` (real-time chunking,
    /// [`ctm::sample_guided`]): the previous chunk shifted by `c.shift` steps is the target, its
    /// `c.delay` actions from index T_o − 1 are frozen, the rest of the overlap guided (or
    /// inpainted), in the same 1 or chained steps.
    ///
    /// # Shapes
    /// - `obs` as [`Self::predict_action`]; `c.prev`: (B, T, Da), raw
    pub fn predict_action_continuing(&self, obs: &Tensor, num_inference_steps: usize, noise: &mut dyn NoiseSource, c: &Continuation) -> anyhow::Result<ActionChunk> {
        let _guard = tch::no_grad_guard();
        let chain = self.chain_for(num_inference_steps)?;
        let w = &self.cfg.windows;
        let cond = w.condition(&self.normalizer, obs, self.obs_dim)?;
        let b = cond.size()[0];
        let guide = continuation_guide(&self.normalizer, c, b, w.horizon, w.n_obs_steps - 1, self.action_dim, cond.device())?;
        let x_init = self.karras.initial_sample(&[b, w.horizon as i64, self.action_dim as i64], cond.device(), noise)?;
        let mut student =
            |x: &Tensor, t: &Tensor, s: &Tensor| -> anyhow::Result<Tensor> { Ok(self.net.forward_with_stop_time(x, t, s, Some(&cond))?) };
        let naction = ctm::sample_guided(&self.karras, &mut student, &x_init, chain, noise, &guide)?;
        w.action_chunk(&self.normalizer, &naction)
    }

    /// The chain σ's of an `n`-step sample (0: the configured one).
    fn chain_for(&self, n: usize) -> anyhow::Result<&[f64]> {
        Ok(match n {
            0 => &self.chain,
            1 => &[],
            n if n == 1 + self.chain.len() => &self.chain,
            n => anyhow::bail!("the consistency policy samples in 1 or {} steps, not {n}: set [policy.consistency.sampling] chain", 1 + self.chain.len()),
        })
    }
}

impl PolicyModel for ConsistencyPolicy {
    super::model::weights_in_fields!();
    super::model::without_images!(ConsistencyPolicy);
    fn set_training(&mut self, on: bool) {
        ConsistencyPolicy::set_training(self, on)
    }
    fn after_step(&mut self) -> anyhow::Result<()> {
        ConsistencyPolicy::after_step(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::{ReplayNoise, TorchNoise};
    use crate::policy::edm::tests::{adamw_steps, fixed_draw_loss, tiny_cfg, tiny_task, tiny_teacher};
    use crate::nn::optim::{AdamW, AdamWConfig};
    use tch::Kind;

    /// The student config matching [`tiny_cfg`]'s teacher.
    fn student_cfg() -> ConsistencyConfig {
        let t = tiny_cfg();
        ConsistencyConfig { windows: t.windows, unet: t.unet, ..Default::default() }
    }

    fn student() -> ConsistencyPolicy {
        ConsistencyPolicy::from_teacher(&student_cfg(), tiny_teacher()).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn config_parses_with_defaults_and_checks_its_ranges() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let text = "teacher_checkpoint = \"runs/edm/checkpoints/latest.safetensors\"\n[distill]\nctm_weight = 0.5\n[sampling]\nchain = { bins = [27, 54] }";
        let c: ConsistencyConfig = toml::from_str(text).unwrap();
        assert_eq!((c.distill.ctm_weight, c.distill.dsm_weight, c.teacher_ema), (0.5, 1.0, true));
        assert_eq!(c.sampling, StudentSamplingConfig::three_step());
        assert!(toml::from_str::<ConsistencyConfig>("teacher = \"x\"").is_err());
        assert!(toml::from_str::<ConsistencyConfig>("horizon = 8").is_err(), "windows come from [policy]");
        let bad_chain: ConsistencyConfig = toml::from_str("[sampling]\nchain = { bins = [80] }").unwrap();
        assert!(ConsistencyConfig { unet: tiny_cfg().unet, windows: tiny_cfg().windows, ..bad_chain }.validate().is_err());
        let bad_distill = ConsistencyConfig { distill: DistillConfig { ode_steps_max: 0, ..DistillConfig::default() }, ..student_cfg() };
        assert!(ConsistencyPolicy::new(&bad_distill, 3, 2, tiny_task().2, Device::Cpu).is_err());
    }

    #[test]
    fn from_teacher_the_loss_is_finite_and_trains_only_the_student() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(2);
        let mut p = student();
        assert!(p.cfg.unet.stop_time_cond && p.cfg.unet.global_cond_dim == Some(6));
        assert!(p.vs.variables().keys().all(|k| k.starts_with("model.")), "the student is saved as model.*");
        let (obs, action, _) = tiny_task();
        let (obs, action) = (obs.narrow(0, 0, 16), action.narrow(0, 0, 16));
        tch::manual_seed(3);
        let l = p.compute_losses(&obs, &action).unwrap();
        let (c, d, t) = (l.ctm.double_value(&[]), l.dsm.double_value(&[]), l.total.double_value(&[]));
        assert!(c.is_finite() && d.is_finite() && d > 0.0 && (t - (c + d)).abs() < 1e-5 * t.max(1.0), "{c} {d} {t}");
        let mut opt = AdamW::for_var_store(AdamWConfig { lr: 1e-2, ..AdamWConfig::default() }, &p.vs);
        opt.zero_grad();
        l.total.backward();
        let g: f64 = p.vs.trainable_variables().iter().map(|v| v.grad().abs().sum(Kind::Double).double_value(&[])).sum();
        assert!(g.is_finite() && g > 0.0, "student gradient {g}");
        let teacher = p.teacher().unwrap();
        assert!(teacher.vs.variables().values().chain(p.target_vs.variables().values()).all(|v| !v.requires_grad() && !v.grad().defined()));
        // An optimizer step moves the student away from its target; after_step copies it back.
        opt.step(1e-2);
        let key = "model.mid_modules.0.cond_encoder.1.weight";
        let (sv, tv) = (p.vs.variables(), p.target_vs.variables());
        assert!(max_diff(&sv[key], &tv[key]) > 0.0);
        p.after_step().unwrap();
        assert!(p.vs.variables().iter().all(|(k, v)| v.equal(&p.target_vs.variables()[k])));
    }

    #[test]
    fn distillation_lowers_the_loss_with_the_target_refreshed_every_step() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(9);
        let mut p = student();
        let (obs, action, _) = tiny_task();
        let (obs, action) = (obs.narrow(0, 0, 24), action.narrow(0, 0, 24));
        let eval = |p: &ConsistencyPolicy| fixed_draw_loss(&|| p.compute_loss(&obs, &action), 4);
        let before = eval(&p);
        let mut opt = AdamW::for_var_store(AdamWConfig::default(), &p.vs);
        // after_step refreshes the target with the previous step's update, as the trainer does.
        adamw_steps(&mut opt, 40, &mut || {
            p.after_step()?;
            p.compute_loss(&obs, &action)
        });
        p.after_step().unwrap();
        let after = eval(&p);
        assert!(before.is_finite() && after < 0.7 * before, "loss {before} -> {after}");
    }

    #[test]
    fn a_warm_started_student_jumps_with_the_teachers_denoiser() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(4);
        let p = student();
        let teacher = p.teacher().unwrap();
        let (obs, _, _) = tiny_task();
        let cond = teacher.condition(&obs.narrow(0, 0, 2)).unwrap();
        let k = p.karras();
        let x = Tensor::randn([2, 8, 2], (Kind::Float, Device::Cpu));
        let (t, s) = (Tensor::from_slice(&[3.0f32, 0.4]), Tensor::from_slice(&[0.02f32, 0.1]));
        let mut tnet = |x: &Tensor, tin: &Tensor| teacher.network(x, tin, &cond);
        let d = k.denoise(&mut tnet, &x, &t, false).unwrap();
        let mut snet = |x: &Tensor, tin: &Tensor, sin: &Tensor| -> anyhow::Result<Tensor> {
            Ok(p.net.forward_with_stop_time(x, tin, sin, Some(&cond))?)
        };
        let g = ctm::jump(k, &mut snet, &x, &t, &s, false).unwrap();
        let r = (&s / &t).reshape([2, 1, 1]);
        let want = &r * &x + (1.0 - &r) * &d;
        assert!(max_diff(&g, &want) < 1e-5, "G = (s/t)·x + (1 − s/t)·D_teacher, off by {}", max_diff(&g, &want));
    }

    #[test]
    fn one_step_and_chained_inference() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(6);
        let mut p = student();
        let (obs, _, _) = tiny_task();
        let obs = obs.narrow(0, 0, 3);
        let draws: Vec<Tensor> = (0..3).map(|_| Tensor::randn([3, 8, 2], (Kind::Float, Device::Cpu))).collect();
        let replay = |n: usize| ReplayNoise::new(draws[..n].iter().map(|t| t.copy()).collect());
        let mut r = replay(1);
        let one = p.predict_action(&obs, 0, &mut r).unwrap();
        assert_eq!((one.action.size(), one.action_pred.size(), r.consumed()), (vec![3, 4, 2], vec![3, 8, 2], 1));
        assert!(one.action.equal(&one.action_pred.narrow(1, 1, 4)));
        assert!(one.action_pred.equal(&p.predict_action(&obs, 1, &mut replay(1)).unwrap().action_pred), "deterministic");
        assert!(p.predict_action(&obs, 3, &mut replay(3)).is_err(), "a 1-step config has no 3-step chain");

        p.set_sampling(&StudentSamplingConfig::three_step()).unwrap();
        let mut r = replay(3);
        let three = p.predict_action(&obs, 0, &mut r).unwrap();
        assert_eq!((three.action_pred.size(), r.consumed()), (vec![3, 8, 2], 3), "x_init and one ε per re-noising");
        assert!(three.action_pred.equal(&p.predict_action(&obs, 3, &mut replay(3)).unwrap().action_pred));
        assert!(!three.action_pred.equal(&one.action_pred));
        assert!(one.action_pred.equal(&p.predict_action(&obs, 1, &mut replay(1)).unwrap().action_pred), "1 forces one step");
        assert!(p.predict_action(&obs, 2, &mut replay(3)).is_err());
        let f = p.normalizer.field("action").unwrap();
        for d in 0..2 {
            let col = three.action_pred.select(2, d as i64);
            assert!(col.min().double_value(&[]) >= f.input_stats.min[d] as f64 - 1e-4);
            assert!(col.max().double_value(&[]) <= f.input_stats.max[d] as f64 + 1e-4, "clamped to the data range");
        }
        assert!(p.set_sampling(&StudentSamplingConfig { chain: ctm::ChainTimes::Sigmas(vec![100.0]) }).is_err());
    }

    #[test]
    fn missing_or_mismatched_teachers_and_bad_shapes_are_errors() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(8);
        let (obs, action, normalizer) = tiny_task();
        let (obs, action) = (obs.narrow(0, 0, 4), action.narrow(0, 0, 4));
        let mut alone = ConsistencyPolicy::new(&student_cfg(), 3, 2, normalizer.clone(), Device::Cpu).unwrap();
        assert!(alone.compute_loss(&obs, &action).is_err() && alone.warm_start().is_err(), "no teacher");
        assert_eq!(alone.predict_action(&obs, 0, &mut TorchNoise).unwrap().action.size(), vec![4, 4, 2], "inference needs none");
        let other_karras = ConsistencyConfig { karras: KarrasConfig { bins: 40, ..KarrasConfig::default() }, ..student_cfg() };
        assert!(ConsistencyPolicy::from_teacher(&other_karras, tiny_teacher()).is_err());
        let mut refit = normalizer.clone();
        refit.fit_field("action", &[0.0, 0.0, 1.0, 1.0], 2).unwrap();
        assert!(ConsistencyPolicy::new(&student_cfg(), 3, 2, refit, Device::Cpu).unwrap().set_teacher(tiny_teacher()).is_err());
        let wider = ConsistencyConfig { unet: ConditionalUnet1DConfig { down_dims: vec![8, 16, 16], ..tiny_cfg().unet }, ..student_cfg() };
        assert!(ConsistencyPolicy::from_teacher(&wider, tiny_teacher()).is_err(), "another U-Net");
        alone.set_teacher(tiny_teacher()).unwrap();
        assert!(alone.compute_loss(&obs, &action).unwrap().double_value(&[]).is_finite());
        let z = |s: &[i64]| Tensor::zeros(s, (Kind::Float, Device::Cpu));
        for bad_obs in [z(&[4, 6]), z(&[4, 1, 3]), z(&[4, 2, 5]), z(&[])] {
            assert!(alone.compute_loss(&bad_obs, &action).is_err(), "{:?}", bad_obs.size());
            assert!(alone.predict_action(&bad_obs, 0, &mut TorchNoise).is_err(), "{:?}", bad_obs.size());
        }
        for bad_action in [z(&[4, 7, 2]), z(&[3, 8, 2]), z(&[4, 8, 3])] {
            assert!(alone.compute_loss(&obs, &bad_action).is_err(), "{:?}", bad_action.size());
        }
    }
}
