//! The EDM policy: Consistency Policy's teacher (Prasad et al., RSS 2024, `edm_policy.py`), a
//! diffusion policy over action chunks (Chi et al., RSS 2023) with Karras et al.'s EDM
//! parameterization (NeurIPS 2022) instead of DDPM's (docs/CONSISTENCY.md); the maths is in
//! [`crate::consistency::edm`].
//!
//! Observations condition the U-Net globally, as the DDPM policy's:
//! `cond = flatten(normalize(obs[:, :T_o]))`. With a₀ the normalized action chunk (B, T, Da):
//!
//! - **Training**: ln σ ~ N(P_mean, P_std²), ε ~ N(0, I), and
//!   L = mean λ(σ)·ℓ(D_θ(a₀ + σε, σ, cond), a₀), with D_θ = c_skip·x + c_out·F_θ(c_in·x, 250·ln σ,
//!   cond), Karras weights λ and the pseudo-Huber ℓ ([`Karras::training_loss`]).
//! - **Inference**: x ~ N(0, I) (the reference does not scale by σ_max), the Heun ODE sampler over
//!   the σ grid from σ_max to σ_min with every D and the result clamped to [−1, 1]
//!   ([`Karras::sample`]), unnormalized; the executable actions are `[T_o − 1, T_o − 1 + T_e)`.
//!
//! Parameter paths are the DDPM policy's: `model.*` for the U-Net (diffusion_policy's key names)
//! and the normalizer's `normalizer.params_dict.{obs,action}.*` (saved by the caller).
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device, Kind, Tensor};

use super::diffusion::ActionChunk;
use crate::consistency::{Karras, KarrasConfig};
use super::model::PolicyModel;
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;
use crate::nn::{ConditionalUnet1D, ConditionalUnet1DConfig};

/// The windows of an action-chunk policy (set from `[policy]`), and how raw batches are read
/// and chunks returned through them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkWindows {
    /// Prediction horizon T (default 16).
    pub horizon: usize,
    /// Observation history T_o (default 2).
    pub n_obs_steps: usize,
    /// Actions executed per chunk T_e (default 8).
    pub n_action_steps: usize,
}

impl Default for ChunkWindows {
    fn default() -> Self {
        Self { horizon: 16, n_obs_steps: 2, n_action_steps: 8 }
    }
}

impl ChunkWindows {
    /// Checks T_o ≥ 1, T_e ≥ 1, T ≥ T_o − 1 + T_e and T divisible by the U-Net's downsampling.
    pub fn validate(&self, unet: &ConditionalUnet1DConfig) -> anyhow::Result<()> {
        let (t, to, te) = (self.horizon, self.n_obs_steps, self.n_action_steps);
        anyhow::ensure!(to >= 1 && te >= 1, "n_obs_steps and n_action_steps must be >= 1");
        anyhow::ensure!(t >= to - 1 + te, "horizon {t} must be >= n_obs_steps - 1 + n_action_steps = {}", to - 1 + te);
        // More levels than the U-Net supports: its constructor says so.
        if (1..=30).contains(&unet.down_dims.len()) {
            let factor = unet.horizon_factor() as usize;
            anyhow::ensure!(t % factor == 0, "horizon {t} must be divisible by the U-Net's downsampling factor {factor}");
        }
        Ok(())
    }

    /// The U-Net config with its data widths: `input_dim` = Da, `global_cond_dim` = T_o·Do.
    pub fn unet_with_dims(&self, unet: &ConditionalUnet1DConfig, obs_dim: usize, action_dim: usize) -> ConditionalUnet1DConfig {
        let global = (obs_dim * self.n_obs_steps) as i64;
        ConditionalUnet1DConfig { input_dim: action_dim as i64, global_cond_dim: Some(global), ..unet.clone() }
    }

    /// The global condition of a raw observation window: the first T_o frames, normalized and
    /// flattened.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw, B ≥ 1; returns (B, T_o·Do).
    pub fn condition(&self, normalizer: &LinearNormalizer, obs: &Tensor, obs_dim: usize) -> anyhow::Result<Tensor> {
        let (so, to) = (obs.size(), self.n_obs_steps as i64);
        anyhow::ensure!(
            so.len() == 3 && so[0] >= 1 && so[1] >= to && so[2] == obs_dim as i64,
            "obs must be (B, >={to}, {obs_dim}), got {so:?}"
        );
        let nobs = normalizer.normalize("obs", &obs.f_narrow(1, 0, to)?.f_to_kind(Kind::Float)?)?;
        Ok(nobs.f_reshape([so[0], to * obs_dim as i64])?)
    }

    /// A raw action chunk, checked against the batch and the horizon, normalized.
    ///
    /// # Shapes
    /// - `action`: (B, T, Da), raw; returns (B, T, Da).
    pub fn normalized_chunk(
        &self,
        normalizer: &LinearNormalizer,
        action: &Tensor,
        batch: i64,
        action_dim: usize,
    ) -> anyhow::Result<Tensor> {
        let (sa, t) = (action.size(), self.horizon as i64);
        anyhow::ensure!(
            sa.len() == 3 && sa[0] == batch && sa[1] == t && sa[2] == action_dim as i64,
            "action must be (B = {batch}, T = {t}, {action_dim}), got {sa:?}"
        );
        Ok(normalizer.normalize("action", &action.f_to_kind(Kind::Float)?)?)
    }

    /// A sampled normalized chunk, unnormalized, with its executable part
    /// `[T_o − 1, T_o − 1 + T_e)`.
    ///
    /// # Shapes
    /// - `naction`: (B, T, Da); returns (B, T_e, Da) and (B, T, Da).
    pub fn action_chunk(&self, normalizer: &LinearNormalizer, naction: &Tensor) -> anyhow::Result<ActionChunk> {
        let action_pred = normalizer.unnormalize("action", naction)?;
        let action = action_pred.f_narrow(1, self.n_obs_steps as i64 - 1, self.n_action_steps as i64)?;
        Ok(ActionChunk { action, action_pred })
    }
}

/// The `[policy.edm]` table. The windows and the U-Net are set from `[policy]` and
/// `[policy.unet]` (the U-Net's `input_dim` and `global_cond_dim` from the data).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct EdmConfig {
    /// T, T_o and T_e.
    #[serde(skip)]
    pub windows: ChunkWindows,
    /// The network; `stop_time_cond` must be false.
    #[serde(skip)]
    pub unet: ConditionalUnet1DConfig,
    /// The EDM parameterization (`[policy.edm.karras]`; the reference's by default).
    pub karras: KarrasConfig,
}

impl EdmConfig {
    /// Checks the windows, the σ parameterization, and that the U-Net is a teacher's (no
    /// stop-time conditioning) whose downsampling divides the horizon.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.windows.validate(&self.unet)?;
        anyhow::ensure!(!self.unet.stop_time_cond, "the EDM teacher's U-Net has no stop-time conditioning: unset unet.stop_time_cond");
        self.karras.validate()
    }
}

/// The EDM teacher: U-Net, σ parameterization and normalizer.
pub struct EdmPolicy {
    /// The resolved config (the U-Net's data widths filled in).
    pub cfg: EdmConfig,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// The U-Net's parameters, under `model.`.
    pub vs: VarStore,
    net: ConditionalUnet1D,
    karras: Karras,
    pub normalizer: LinearNormalizer,
}

impl EdmPolicy {
    /// Builds the U-Net for `obs_dim`/`action_dim` data with fresh weights.
    ///
    /// # Errors
    /// An invalid config (see [`EdmConfig::validate`]), a normalizer without `obs`/`action` fields of
    /// these widths, or a U-Net that cannot be built.
    pub fn new(cfg: &EdmConfig, obs_dim: usize, action_dim: usize, normalizer: LinearNormalizer, device: Device) -> anyhow::Result<Self> {
        cfg.validate()?;
        super::model::check_data_dims(obs_dim, action_dim, &normalizer)?;
        let cfg = EdmConfig { unet: cfg.windows.unet_with_dims(&cfg.unet, obs_dim, action_dim), ..cfg.clone() };
        let vs = VarStore::new(device);
        let net = ConditionalUnet1D::new(&(vs.root() / "model"), &cfg.unet)?;
        let karras = Karras::new(&cfg.karras)?;
        Ok(Self { cfg, obs_dim, action_dim, vs, net, karras, normalizer })
    }

    /// The σ parameterization.
    pub fn karras(&self) -> &Karras {
        &self.karras
    }

    /// Training mode switches the U-Net's dropout on (where `unet.dropout` > 0).
    pub fn set_training(&mut self, on: bool) {
        self.net.set_training(on);
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Number of trainable parameters.
    pub fn num_params(&self) -> i64 {
        self.vs.trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// The global condition of a raw observation window (see the [module docs](self)).
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw; returns (B, T_o·Do).
    pub fn condition(&self, obs: &Tensor) -> anyhow::Result<Tensor> {
        self.cfg.windows.condition(&self.normalizer, obs, self.obs_dim)
    }

    /// The raw network F_θ(c_in·x, time input, cond) (a [`crate::consistency::Network`] once
    /// `cond` is bound).
    ///
    /// # Shapes
    /// - `x`: (B, T, Da); `time_input`: (B,); `cond`: (B, T_o·Do); returns (B, T, Da).
    pub fn network(&self, x: &Tensor, time_input: &Tensor, cond: &Tensor) -> anyhow::Result<Tensor> {
        Ok(self.net.forward(x, time_input, Some(cond))?)
    }

    /// The EDM training loss for a batch of raw windows (see the [module docs](self)); σ and ε
    /// come from libtorch's global generator.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw; `action`: (B, T, Da), raw; returns a 0-d tensor.
    pub fn compute_loss(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        let cond = self.condition(obs)?;
        let nact = self.cfg.windows.normalized_chunk(&self.normalizer, action, cond.size()[0], self.action_dim)?;
        let mut net = |x: &Tensor, t: &Tensor| self.network(x, t, &cond);
        self.karras.training_loss(&mut net, &nact)
    }

    /// Samples an action chunk with the Heun sampler for a batch of raw observation windows. The
    /// initial x ~ N(0, I) is drawn from `noise` (the only draw). `num_inference_steps` = 0 runs
    /// the configured grid (bins − 1 Heun steps, 2 network calls each: 158 with the reference's 80
    /// bins); n > 0 runs n Heun steps on a grid of n + 1 σ's with the same σ_min, σ_max and ρ.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw; returns actions (B, T_e, Da) and the whole horizon (B, T, Da), raw.
    pub fn predict_action(&self, obs: &Tensor, num_inference_steps: usize, noise: &mut dyn NoiseSource) -> anyhow::Result<ActionChunk> {
        let _guard = tch::no_grad_guard();
        let cond = self.condition(obs)?;
        let shape = [cond.size()[0], self.cfg.windows.horizon as i64, self.action_dim as i64];
        let resized;
        let karras = if num_inference_steps == 0 {
            &self.karras
        } else {
            resized = Karras::new(&KarrasConfig { bins: num_inference_steps as i64 + 1, ..self.cfg.karras.clone() })?;
            &resized
        };
        let x_init = karras.initial_sample(&shape, cond.device(), noise)?;
        let mut net = |x: &Tensor, t: &Tensor| self.network(x, t, &cond);
        let naction = karras.sample(&mut net, &x_init)?;
        self.cfg.windows.action_chunk(&self.normalizer, &naction)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::consistency::testing::tiny_unet;
    use crate::diffusion::{ReplayNoise, TorchNoise};
    use crate::nn::optim::{AdamW, AdamWConfig};

    /// A tiny task: 48 windows of 2 observation frames (Do = 3) whose 8-step action chunk
    /// (Da = 2) is a smooth function of the first frame, and its fitted normalizer.
    pub(crate) fn tiny_task() -> (Tensor, Tensor, LinearNormalizer) {
        let n = 48;
        let obs = Tensor::linspace(-1.0, 1.0, n * 2 * 3, (Kind::Float, Device::Cpu)).reshape([n, 2, 3]).sin() * 2.0 + 0.5;
        let time = Tensor::linspace(0.0, 1.0, 8, (Kind::Float, Device::Cpu)).reshape([1, 8]);
        let o = obs.select(1, 0);
        let a0 = (o.narrow(1, 0, 1) + &time).tanh();
        let a1 = o.narrow(1, 1, 1) * (&time - 0.5) + o.narrow(1, 2, 1);
        let action = Tensor::stack(&[a0, a1], -1);
        let flat = |t: &Tensor| Vec::<f32>::try_from(&t.reshape([-1])).unwrap();
        let normalizer = LinearNormalizer::fit_fields(&[("obs", flat(&obs), 3), ("action", flat(&action), 2)]).unwrap();
        (obs, action, normalizer)
    }

    /// An EDM config for [`tiny_task`]: T = 8, T_o = 2, T_e = 4, the tiny U-Net.
    pub(crate) fn tiny_cfg() -> EdmConfig {
        let windows = ChunkWindows { horizon: 8, n_obs_steps: 2, n_action_steps: 4 };
        EdmConfig { windows, unet: tiny_unet(0), karras: KarrasConfig::default() }
    }

    pub(crate) fn tiny_teacher() -> EdmPolicy {
        let (_, _, normalizer) = tiny_task();
        EdmPolicy::new(&tiny_cfg(), 3, 2, normalizer, Device::Cpu).unwrap()
    }

    /// The mean of `reps` losses at fixed seeds (the same σ and ε draws for every call).
    pub(crate) fn fixed_draw_loss(loss: &dyn Fn() -> anyhow::Result<Tensor>, reps: i64) -> f64 {
        (0..reps)
            .map(|i| {
                tch::manual_seed(1000 + i);
                tch::no_grad(|| loss().unwrap().double_value(&[]))
            })
            .sum::<f64>()
            / reps as f64
    }

    /// `steps` AdamW steps at lr 3e-3 (the optimizer's own lr is not used) on `loss`, seeded
    /// with the step index; every loss must be finite.
    pub(crate) fn adamw_steps(opt: &mut AdamW, steps: i64, loss: &mut dyn FnMut() -> anyhow::Result<Tensor>) {
        for step in 0..steps {
            tch::manual_seed(step);
            let l = loss().unwrap();
            assert!(l.double_value(&[]).is_finite(), "step {step}");
            opt.zero_grad();
            l.backward();
            opt.step(3e-3);
        }
    }

    #[test]
    fn config_parses_with_defaults_and_checks_its_ranges() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let c: EdmConfig = toml::from_str("[karras]\nbins = 40").unwrap();
        assert_eq!((c.karras.bins, c.karras.sigma_max, c.windows.horizon), (40, 80.0, 16));
        assert!(toml::from_str::<EdmConfig>("horizon = 8").is_err(), "windows come from [policy]");
        assert!(toml::from_str::<EdmConfig>("[karras]\nbinz = 4").is_err());
        let ok = tiny_cfg();
        ok.validate().unwrap();
        for bad in [
            EdmConfig { windows: ChunkWindows { horizon: 7, ..ok.windows }, ..ok.clone() },
            EdmConfig { windows: ChunkWindows { horizon: 4, ..ok.windows }, ..ok.clone() },
            EdmConfig { windows: ChunkWindows { n_obs_steps: 0, ..ok.windows }, ..ok.clone() },
            EdmConfig { unet: ConditionalUnet1DConfig { stop_time_cond: true, ..ok.unet.clone() }, ..ok.clone() },
            EdmConfig { karras: KarrasConfig { bins: 1, ..KarrasConfig::default() }, ..ok.clone() },
        ] {
            assert!(EdmPolicy::new(&bad, 3, 2, tiny_task().2, Device::Cpu).is_err(), "{bad:?}");
        }
        assert!(EdmPolicy::new(&ok, 4, 2, tiny_task().2, Device::Cpu).is_err(), "normalizer of another width");
    }

    #[test]
    fn loss_is_finite_and_falls_over_100_adamw_steps() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let p = tiny_teacher();
        assert_eq!(p.cfg.unet.global_cond_dim, Some(6));
        assert!(p.vs.variables().keys().all(|k| k.starts_with("model.")));
        let (obs, action, _) = tiny_task();
        let eval = || fixed_draw_loss(&|| p.compute_loss(&obs, &action), 8);
        let before = eval();
        let mut opt = AdamW::for_var_store(AdamWConfig::default(), &p.vs);
        adamw_steps(&mut opt, 100, &mut || p.compute_loss(&obs, &action));
        let after = eval();
        assert!(before.is_finite() && after < 0.7 * before, "loss {before} -> {after}");
    }

    #[test]
    fn predict_action_shapes_and_determinism() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(1);
        let p = tiny_teacher();
        let (obs, _, _) = tiny_task();
        let obs = obs.narrow(0, 0, 3);
        let x = Tensor::randn([3, 8, 2], (Kind::Float, Device::Cpu));
        let run = |steps| p.predict_action(&obs, steps, &mut ReplayNoise::new(vec![x.copy()])).unwrap();
        let a = run(0);
        assert_eq!((a.action.size(), a.action_pred.size()), (vec![3, 4, 2], vec![3, 8, 2]));
        assert!(a.action.equal(&a.action_pred.narrow(1, 1, 4)), "actions [T_o − 1, T_o − 1 + T_e)");
        let (lo, hi) = p.normalizer.field("action").map(|f| (f.input_stats.min.clone(), f.input_stats.max.clone())).unwrap();
        for d in 0..2 {
            let col = a.action_pred.select(2, d as i64);
            let (mn, mx) = (col.min().double_value(&[]), col.max().double_value(&[]));
            assert!(mn >= lo[d] as f64 - 1e-4 && mx <= hi[d] as f64 + 1e-4, "clamped to the data range");
        }
        let few = run(3);
        assert_eq!(few.action_pred.size(), vec![3, 8, 2]);
        assert!(few.action_pred.equal(&run(3).action_pred), "the same initial noise gives the same chunk");
        assert!(!few.action_pred.equal(&a.action_pred), "3 Heun steps differ from the 79-step grid");
        tch::manual_seed(5);
        let c = p.predict_action(&obs, 2, &mut TorchNoise).unwrap();
        tch::manual_seed(5);
        assert!(c.action_pred.equal(&p.predict_action(&obs, 2, &mut TorchNoise).unwrap().action_pred));
    }

    #[test]
    fn bad_shapes_are_errors() {
        let _rng = crate::torch_rng_lock();
        let p = tiny_teacher();
        let (obs, action, _) = tiny_task();
        let (obs, action) = (obs.narrow(0, 0, 4), action.narrow(0, 0, 4));
        assert!(p.compute_loss(&obs, &action).unwrap().double_value(&[]).is_finite());
        let z = |s: &[i64]| Tensor::zeros(s, (Kind::Float, Device::Cpu));
        for bad_obs in [z(&[4, 6]), z(&[4, 1, 3]), z(&[4, 2, 5]), z(&[]), z(&[0, 2, 3])] {
            assert!(p.compute_loss(&bad_obs, &action).is_err(), "{:?}", bad_obs.size());
            assert!(p.predict_action(&bad_obs, 1, &mut TorchNoise).is_err(), "{:?}", bad_obs.size());
        }
        for bad_action in [z(&[4, 7, 2]), z(&[3, 8, 2]), z(&[4, 8, 1]), z(&[4, 16])] {
            assert!(p.compute_loss(&obs, &bad_action).is_err(), "{:?}", bad_action.size());
        }
        let mut wrong = ReplayNoise::new(vec![z(&[4, 4, 2])]);
        assert!(p.predict_action(&obs, 1, &mut wrong).is_err(), "replayed noise of another shape");
    }
}

impl PolicyModel for EdmPolicy {
    super::model::weights_in_fields!();
    super::model::without_images!(EdmPolicy);
    fn set_training(&mut self, on: bool) {
        EdmPolicy::set_training(self, on)
    }
}
