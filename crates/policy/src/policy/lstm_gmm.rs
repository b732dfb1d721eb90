//! LSTM-GMM: robomimic's BC-RNN with a Gaussian-mixture action head (Mandlekar et al., CoRL
//! 2021, "What Matters in Learning from Offline Human Demonstrations for Robot Manipulation"),
//! as diffusion_policy wraps it for its Push-T comparison (Chi et al., RSS 2023, §5: the
//! "LSTM-GMM" baseline, `policy/robomimic_lowdim_policy.py`).
//!
//! # Model
//! A stacked LSTM reads the normalized observation sequence `o_1..o_T` (no MLP in between:
//! robomimic's paper config sets `actor_layer_dims = ()`); at every step three linear heads map
//! the hidden state `h_t` to the parameters of a K-mode mixture of diagonal Gaussians over the
//! normalized action:
//!
//! - means `μ_k = tanh(W_μ h_t)` (tanh keeps them in [−1, 1], robomimic's `use_tanh = False` path),
//! - std `σ_k = softplus(W_σ h_t) + min_std` (or `exp(·) + min_std`),
//! - mixture logits `ℓ = W_ℓ h_t`, weights `π = softmax(ℓ)`.
//!
//! `log p(a | o_≤t) = logsumexp_k [ log π_k + Σ_d log N(a_d; μ_kd, σ_kd) ]` with
//! `log N(x; μ, σ) = −½((x − μ)/σ)² − log σ − ½ log 2π` ([`gmm_log_prob`]).
//!
//! # Training
//! Negative log-likelihood of the normalized demonstration actions, averaged over batch and
//! time, for sequences of length `horizon` (10) unrolled from a zero hidden state
//! (robomimic `BC_RNN_GMM._compute_losses`: `−dists.log_prob(actions).mean()`).
//!
//! # Inference
//! `low_noise_eval` (the default) replaces every σ by 1e-4 at evaluation, so a sample is
//! (almost exactly) the mean of one mode drawn from π. In closed loop the LSTM state is carried
//! across environment steps and re-zeroed every `rollout_reset_every` (= rnn horizon, 10) steps,
//! as robomimic's `BC_RNN.get_action` does ([`LstmGmmPolicy::act_step`], [`LstmGmmPolicy::step`]).
//! [`LstmGmmPolicy::predict_action`] is the stateless chunk interface for the receding-horizon
//! runner: it unrolls the LSTM over the given observation window from a zero state and returns
//! the action of the last step (`T_e = 1`).
//!
//! Diffusion Policy's Push-T run (`config/train_robomimic_lowdim_workspace.yaml`) uses
//! `horizon 10, n_obs_steps 1, n_action_steps 1`; robomimic v0.2.0 `generate_paper_configs.py`
//! `modify_bc_rnn_config_for_dataset` sets `seq_length = rnn.horizon = 10`, `hidden_dim 400`,
//! GMM enabled; `bc_config.py` gives `num_layers 2`, LSTM, `num_modes 5`, `min_std 1e-4`,
//! softplus, `low_noise_eval True`.
//!
//! Parameter paths follow diffusion_policy's state dict of `RobomimicLowdimPolicy`
//! (`nets.policy.nets.{rnn.nets, decoder.nets.{mean,scale,logits}}.*`), and the normalizer is
//! the shared [`LinearNormalizer`] with fields `obs` and `action`.
use serde::{Deserialize, Serialize};
use tch::nn::{Init, Path, VarStore};
use tch::{Device, Kind, Tensor};

use super::diffusion::ActionChunk;
use super::model::PolicyModel;
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;
use crate::nn::Linear;

/// The activation turning the raw std output into a positive std.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum StdActivation {
    /// `softplus(x) + min_std` (robomimic's default).
    #[default]
    Softplus,
    /// `exp(x) + min_std` (the output is a log-std).
    Exp,
}

/// LSTM-GMM hyper-parameters, the `[policy.lstm_gmm]` table (the windows are set from `[policy]`; defaults: robomimic v0.2.0 BC-RNN-GMM low-dim paper config, and
/// diffusion_policy's Push-T windows).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LstmGmmConfig {
    /// Training sequence length T (robomimic `train.seq_length` = `algo.rnn.horizon`): 10.
    #[serde(skip)]
    pub horizon: usize,
    /// Observation frames the runner hands to [`LstmGmmPolicy::predict_action`]: 1 in DP's
    /// yaml (robomimic carries the rest in the LSTM state; raise it for a stateless runner).
    #[serde(skip)]
    pub n_obs_steps: usize,
    /// Actions executed per call: must be 1.
    #[serde(skip)]
    pub n_action_steps: usize,
    /// LSTM hidden size: 400.
    pub rnn_hidden_dim: usize,
    /// Stacked LSTM layers: 2.
    pub rnn_num_layers: usize,
    /// GMM modes K: 5.
    pub num_modes: usize,
    /// Floor added to every std: 1e-4.
    pub min_std: f64,
    /// Std activation: softplus.
    pub std_activation: StdActivation,
    /// At evaluation every std is 1e-4 (sample ≈ mean of a sampled mode): true.
    pub low_noise_eval: bool,
    /// tanh on the mode means (robomimic does it whenever the tanh-wrapped GMM is off): true.
    pub tanh_means: bool,
    /// Closed loop: the LSTM state is zeroed every this many steps (robomimic resets every
    /// `rnn.horizon` steps); 0 never resets.
    pub rollout_reset_every: usize,
}

impl Default for LstmGmmConfig {
    fn default() -> Self {
        Self {
            horizon: 10,
            n_obs_steps: 1,
            n_action_steps: 1,
            rnn_hidden_dim: 400,
            rnn_num_layers: 2,
            num_modes: 5,
            min_std: 1e-4,
            std_activation: StdActivation::Softplus,
            low_noise_eval: true,
            tanh_means: true,
            rollout_reset_every: 10,
        }
    }
}

impl LstmGmmConfig {
    /// Checks the values that would otherwise fail deep inside libtorch.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.horizon >= 1, "lstm_gmm.horizon must be ≥ 1");
        anyhow::ensure!(self.n_obs_steps >= 1, "lstm_gmm.n_obs_steps must be ≥ 1");
        anyhow::ensure!(
            self.n_action_steps == 1,
            "lstm_gmm.n_action_steps must be 1 (the RNN predicts one action per observation), got {}",
            self.n_action_steps
        );
        anyhow::ensure!(self.rnn_hidden_dim >= 1, "lstm_gmm.rnn_hidden_dim must be ≥ 1");
        anyhow::ensure!(self.rnn_num_layers >= 1, "lstm_gmm.rnn_num_layers must be ≥ 1");
        anyhow::ensure!(self.num_modes >= 1, "lstm_gmm.num_modes must be ≥ 1");
        anyhow::ensure!(
            self.min_std.is_finite() && self.min_std >= 0.0,
            "lstm_gmm.min_std must be finite and ≥ 0, got {}",
            self.min_std
        );
        Ok(())
    }
}

/// The std used for every mode under `low_noise_eval` (robomimic's constant).
pub const LOW_NOISE_STD: f64 = 1e-4;

/// Parameters of a mixture of K diagonal Gaussians over D dimensions.
///
/// # Shapes
/// - `means`, `stds`: (..., K, D)
/// - `logits`: (..., K), unnormalized mixture logits
pub struct GmmParams {
    pub means: Tensor,
    pub stds: Tensor,
    pub logits: Tensor,
}

/// Log-density of `x` under a mixture of diagonal Gaussians.
///
/// `log p(x) = logsumexp_k [ log_softmax(ℓ)_k + Σ_d (−½((x_d − μ_kd)/σ_kd)² − log σ_kd − ½ log 2π) ]`.
///
/// # Shapes
/// - `means`, `stds`: (..., K, D); `logits`: (..., K); `x`: (..., D)
/// - returns (...)
pub fn gmm_log_prob(means: &Tensor, stds: &Tensor, logits: &Tensor, x: &Tensor) -> anyhow::Result<Tensor> {
    let ms = means.size();
    anyhow::ensure!(ms.len() >= 2, "GMM means must be (..., K, D), got {ms:?}");
    anyhow::ensure!(stds.size() == ms, "GMM stds {:?} must match means {ms:?}", stds.size());
    let lead = &ms[..ms.len() - 1];
    anyhow::ensure!(logits.size() == lead, "GMM logits {:?} must be {lead:?}", logits.size());
    let xs = x.size();
    anyhow::ensure!(
        xs.len() == ms.len() - 1 && xs[..xs.len() - 1] == ms[..ms.len() - 2] && xs.last() == ms.last(),
        "x {xs:?} must be (..., D) for means {ms:?}"
    );
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let z = x.f_unsqueeze(-2)?.f_sub(means)?.f_div(stds)?;
    let comp = z
        .f_square()?
        .f_mul_scalar(-0.5)?
        .f_sub(&stds.f_log()?)?
        .f_sub_scalar(half_log_2pi)?
        .f_sum_dim_intlist(-1, false, Kind::Float)?;
    let log_w = logits.f_log_softmax(-1, Kind::Float)?;
    Ok(comp.f_add(&log_w)?.f_logsumexp([-1], false)?)
}

/// Draws `n` category indices per row of `probs` by inverse-CDF sampling, with the uniforms
/// taken as `Φ(z)` of standard-normal draws from `noise` (so a [`NoiseSource`] fixes every
/// random choice).
///
/// # Shapes
/// - `probs`: (B, K), non-negative rows (need not sum to 1)
/// - returns (B, n), Int64 in [0, K)
pub fn sample_categorical(probs: &Tensor, n: i64, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
    let s = probs.size();
    anyhow::ensure!(s.len() == 2 && s[1] >= 1, "probs must be (B, K) with K ≥ 1, got {s:?}");
    let cdf = probs.f_to_kind(Kind::Float)?.f_cumsum(-1, Kind::Float)?;
    let total = cdf.f_narrow(1, s[1] - 1, 1)?;
    let cdf = cdf.f_div(&total)?.f_contiguous()?;
    let z = noise.randn(&[s[0], n], Kind::Float, probs.device())?;
    let u = std_normal_cdf(&z)?;
    let idx = u.f_searchsorted(&cdf, false, true, "right", None::<Tensor>)?;
    Ok(idx.f_clamp_max(s[1] - 1)?)
}

/// Φ(z) = ½(1 + erf(z/√2)).
pub(crate) fn std_normal_cdf(z: &Tensor) -> anyhow::Result<Tensor> {
    Ok(z.f_div_scalar(std::f64::consts::SQRT_2)?.f_erf()?.f_add_scalar(1.0)?.f_mul_scalar(0.5)?)
}

/// Samples one point from each mixture: a mode `k ~ π`, then `μ_k + σ_k ⊙ ε`.
///
/// # Shapes
/// - `means`, `stds`: (N, K, D); `logits`: (N, K)
/// - returns (N, D)
pub fn gmm_sample(p: &GmmParams, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
    let s = p.means.size();
    anyhow::ensure!(s.len() == 3, "gmm_sample wants (N, K, D) means, got {s:?}");
    let (n, d) = (s[0], s[2]);
    let probs = p.logits.f_softmax(-1, Kind::Float)?;
    let k = sample_categorical(&probs, 1, noise)?; // (N, 1)
    let idx = k.f_unsqueeze(-1)?.f_expand([n, 1, d], false)?;
    let mu = p.means.f_gather(1, &idx, false)?.f_squeeze_dim(1)?;
    let sd = p.stds.f_gather(1, &idx, false)?.f_squeeze_dim(1)?;
    let eps = noise.randn(&[n, d], Kind::Float, p.means.device())?;
    Ok(mu.f_add(&sd.f_mul(&eps)?)?)
}

/// The LSTM's (h, c) and the number of steps taken since it was last zeroed.
///
/// # Shapes
/// - `h`, `c`: (num_layers, B, hidden)
pub struct RnnState {
    pub h: Tensor,
    pub c: Tensor,
    pub steps: usize,
}

impl RnnState {
    /// Batch size the state was made for.
    pub fn batch(&self) -> i64 {
        self.h.size().get(1).copied().unwrap_or(0)
    }
}

/// `torch.nn.LSTM(batch_first=True)` with PyTorch's names (`weight_ih_l{k}`, `weight_hh_l{k}`,
/// `bias_ih_l{k}`, `bias_hh_l{k}`) and init U(−1/√H, 1/√H).
struct Lstm {
    flat: Vec<Tensor>,
    hidden: i64,
    layers: i64,
}

impl Lstm {
    fn new(p: &Path, input: i64, hidden: i64, layers: i64) -> anyhow::Result<Self> {
        let b = 1.0 / (hidden as f64).sqrt();
        let init = Init::Uniform { lo: -b, up: b };
        let mut flat = Vec::with_capacity(4 * layers as usize);
        for l in 0..layers {
            let inp = if l == 0 { input } else { hidden };
            flat.push(p.f_var(&format!("weight_ih_l{l}"), &[4 * hidden, inp], init)?);
            flat.push(p.f_var(&format!("weight_hh_l{l}"), &[4 * hidden, hidden], init)?);
            flat.push(p.f_var(&format!("bias_ih_l{l}"), &[4 * hidden], init)?);
            flat.push(p.f_var(&format!("bias_hh_l{l}"), &[4 * hidden], init)?);
        }
        Ok(Self { flat, hidden, layers })
    }

    /// # Shapes
    /// - `x`: (B, T, In); `h`, `c`: (L, B, H)
    /// - returns the outputs (B, T, H) and the new (h, c)
    fn forward(&self, x: &Tensor, h: &Tensor, c: &Tensor) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
        let params: Vec<&Tensor> = self.flat.iter().collect();
        Ok(x.f_lstm(&[h, c], &params, true, self.layers, 0.0, false, false, true)?)
    }
}

/// The LSTM-GMM policy: network, normalizer and (for [`Self::act_step`]) a rollout state.
pub struct LstmGmmPolicy {
    pub cfg: LstmGmmConfig,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub vs: VarStore,
    rnn: Lstm,
    mean: Linear,
    scale: Linear,
    logits: Linear,
    pub normalizer: LinearNormalizer,
    rollout: Option<RnnState>,
}

impl LstmGmmPolicy {
    /// Builds the network for `obs_dim`/`action_dim` data with fresh weights.
    pub fn new(
        cfg: &LstmGmmConfig,
        obs_dim: usize,
        action_dim: usize,
        normalizer: LinearNormalizer,
        device: Device,
    ) -> anyhow::Result<Self> {
        cfg.validate()?;
        super::model::check_data_dims(obs_dim, action_dim, &normalizer)?;
        let vs = VarStore::new(device);
        let root = vs.root() / "nets" / "policy" / "nets";
        let (h, k, da) = (cfg.rnn_hidden_dim as i64, cfg.num_modes as i64, action_dim as i64);
        let rnn = Lstm::new(&(&root / "rnn" / "nets"), obs_dim as i64, h, cfg.rnn_num_layers as i64)?;
        let dec = &root / "decoder" / "nets";
        let mean = Linear::new(&(&dec / "mean"), h, k * da)?;
        let scale = Linear::new(&(&dec / "scale"), h, k * da)?;
        let logits = Linear::new(&(&dec / "logits"), h, k)?;
        Ok(Self { cfg: cfg.clone(), obs_dim, action_dim, vs, rnn, mean, scale, logits, normalizer, rollout: None })
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Number of trainable parameters.
    pub fn num_params(&self) -> i64 {
        self.vs.trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// A zero LSTM state for `batch` environments.
    pub fn zero_state(&self, batch: i64) -> anyhow::Result<RnnState> {
        let shape = [self.rnn.layers, batch, self.rnn.hidden];
        let z = Tensor::f_zeros(shape, (Kind::Float, self.device()))?;
        Ok(RnnState { h: z.shallow_clone(), c: z, steps: 0 })
    }

    fn check_obs(&self, obs: &Tensor, rank: usize, what: &str) -> anyhow::Result<Vec<i64>> {
        let s = obs.size();
        anyhow::ensure!(
            s.len() == rank && s[rank - 1] == self.obs_dim as i64 && s[0] >= 1,
            "{what} must be {} with Do = {}, got {s:?}",
            if rank == 3 { "(B, T, Do)" } else { "(B, Do)" },
            self.obs_dim
        );
        Ok(s)
    }

    /// The GMM parameters at every step of a normalized observation sequence, starting from
    /// the LSTM state (h, c). `eval` selects evaluation-mode stds (all 1e-4 under
    /// `low_noise_eval`); training uses `activation(raw) + min_std`.
    ///
    /// # Shapes
    /// - `nobs`: (B, T, Do), normalized; `h`, `c`: (L, B, H)
    /// - returns means/stds (B, T, K, Da), logits (B, T, K), and the final (h, c)
    pub fn gmm_params(
        &self,
        nobs: &Tensor,
        h: &Tensor,
        c: &Tensor,
        eval: bool,
    ) -> anyhow::Result<(GmmParams, Tensor, Tensor)> {
        let s = self.check_obs(nobs, 3, "obs")?;
        let (b, t) = (s[0], s[1]);
        let (k, da) = (self.cfg.num_modes as i64, self.action_dim as i64);
        let (out, h, c) = self.rnn.forward(&nobs.f_to_kind(Kind::Float)?, h, c)?;
        let mut means = self.mean.forward(&out)?.f_reshape([b, t, k, da])?;
        if self.cfg.tanh_means {
            means = means.f_tanh()?;
        }
        let stds = if eval && self.cfg.low_noise_eval {
            Tensor::f_full_like(&means, LOW_NOISE_STD)?
        } else {
            let raw = self.scale.forward(&out)?.f_reshape([b, t, k, da])?;
            let act = match self.cfg.std_activation {
                StdActivation::Softplus => raw.f_softplus()?,
                StdActivation::Exp => raw.f_exp()?,
            };
            act.f_add_scalar(self.cfg.min_std)?
        };
        let logits = self.logits.forward(&out)?;
        Ok((GmmParams { means, stds, logits }, h, c))
    }

    /// Training loss: −mean over (B, T) of log p(a_t | o_≤t), unrolled from a zero state.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T, Do), raw; only the first T frames are read
    /// - `action`: (B, T, Da), raw; T is the sequence length (`horizon`)
    /// - returns a scalar
    pub fn compute_loss(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        let so = self.check_obs(obs, 3, "obs")?;
        let sa = action.size();
        anyhow::ensure!(
            sa.len() == 3 && sa[0] == so[0] && sa[2] == self.action_dim as i64 && sa[1] >= 1 && so[1] >= sa[1],
            "action must be (B, T, Da) with B = {}, Da = {}, T ≤ obs T = {}, got {sa:?}",
            so[0],
            self.action_dim,
            so[1]
        );
        let nobs = self.normalizer.normalize("obs", &obs.f_narrow(1, 0, sa[1])?)?;
        let nact = self.normalizer.normalize("action", action)?;
        let st = self.zero_state(so[0])?;
        let (p, _, _) = self.gmm_params(&nobs, &st.h, &st.c, false)?;
        let lp = gmm_log_prob(&p.means, &p.stds, &p.logits, &nact)?;
        Ok(lp.f_mean(Kind::Float)?.f_neg()?)
    }

    fn sample_steps(&self, p: &GmmParams, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        let s = p.means.size(); // (B, T, K, Da)
        let (b, t, k, da) = (s[0], s[1], s[2], s[3]);
        let flat = GmmParams {
            means: p.means.f_reshape([b * t, k, da])?,
            stds: p.stds.f_reshape([b * t, k, da])?,
            logits: p.logits.f_reshape([b * t, k])?,
        };
        Ok(gmm_sample(&flat, noise)?.f_reshape([b, t, da])?)
    }

    /// Stateless chunk interface: unrolls the LSTM over the whole given window from a zero
    /// state and samples an action at every step (evaluation mode).
    ///
    /// # Shapes
    /// - `obs`: (B, T_o, Do), raw
    /// - returns `action` (B, 1, Da): the last step's action; `action_pred` (B, T_o, Da): the
    ///   action sampled at every step of the window; both raw
    pub fn predict_action(
        &self,
        obs: &Tensor,
        _num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<ActionChunk> {
        let _guard = tch::no_grad_guard();
        let s = self.check_obs(obs, 3, "obs")?;
        anyhow::ensure!(s[1] >= 1, "obs window must have T_o ≥ 1, got {s:?}");
        let nobs = self.normalizer.normalize("obs", obs)?;
        let st = self.zero_state(s[0])?;
        let (p, _, _) = self.gmm_params(&nobs, &st.h, &st.c, true)?;
        let naction = self.sample_steps(&p, noise)?;
        let action_pred = self.normalizer.unnormalize("action", &naction)?;
        let action = action_pred.f_narrow(1, s[1] - 1, 1)?;
        Ok(ActionChunk { action, action_pred })
    }

    /// One closed-loop step with an explicit state (robomimic `BC_RNN.get_action`): the state
    /// is zeroed first when `state.steps` is a multiple of `rollout_reset_every` (or when its
    /// batch size differs), then advanced by one observation.
    ///
    /// # Shapes
    /// - `obs_t`: (B, Do), raw; `state`: (L, B, H) tensors
    /// - returns the action (B, Da), raw
    pub fn step(&self, obs_t: &Tensor, state: &mut RnnState, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        let _guard = tch::no_grad_guard();
        let s = self.check_obs(obs_t, 2, "obs_t")?;
        let every = self.cfg.rollout_reset_every;
        if state.batch() != s[0] || (every > 0 && state.steps % every == 0) {
            let steps = state.steps;
            *state = self.zero_state(s[0])?;
            state.steps = steps;
        }
        let nobs = self.normalizer.normalize("obs", &obs_t.f_unsqueeze(1)?)?;
        let (p, h, c) = self.gmm_params(&nobs, &state.h, &state.c, true)?;
        let naction = self.sample_steps(&p, noise)?.f_squeeze_dim(1)?;
        state.h = h;
        state.c = c;
        state.steps += 1;
        Ok(self.normalizer.unnormalize("action", &naction)?)
    }

    /// [`Self::step`] on an optional state, created on first use.
    ///
    /// # Shapes
    /// - `obs_t`: (B, Do), raw; returns (B, Da), raw
    pub fn step_lazy(&self, obs_t: &Tensor, state: &mut Option<RnnState>, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        let mut st = match state.take() {
            Some(s) => s,
            None => self.zero_state(obs_t.size().first().copied().unwrap_or(1).max(1))?,
        };
        let out = self.step(obs_t, &mut st, noise);
        *state = Some(st);
        out
    }

    /// [`Self::step`] on the policy's own rollout state (created on first use; [`Self::reset`]
    /// clears it).
    ///
    /// # Shapes
    /// - `obs_t`: (B, Do), raw; returns (B, Da), raw
    pub fn act_step(&mut self, obs_t: &Tensor, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        let mut state = self.rollout.take();
        let out = self.step_lazy(obs_t, &mut state, noise);
        self.rollout = state;
        out
    }

    /// Forgets the rollout state (call at every episode start).
    pub fn reset(&mut self) {
        self.rollout = None;
    }
}

impl PolicyModel for LstmGmmPolicy {
    super::model::weights_in_fields!();
    super::model::without_images!(LstmGmmPolicy);
    fn is_recurrent(&self) -> bool {
        true
    }
    fn step_recurrent(&self, obs_t: &Tensor, state: &mut Option<RnnState>, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        self.step_lazy(obs_t, state, noise)
    }
}
