//! `TransformerForDiffusion`: Diffusion Policy's transformer noise-prediction network (Chi et al.,
//! "Diffusion Policy: Visuomotor Policy Learning via Action Diffusion", RSS 2023: its "time-series
//! diffusion transformer"), after minGPT and the Transformer of Vaswani et al. (2017).
//!
//! With d = n_emb, T = horizon and T_o = n_obs_steps, in the default encoder–decoder form
//! (`time_as_cond`):
//! - condition tokens c = [SinEmb_d(k) ‖ cond_obs_emb(obs₁ … obs_{T_o})] + cond_pos_emb, T_c = 1 + T_o
//!   tokens (the time token first; only the time token when there is no observation condition),
//!   the sinusoidal step embedding used directly, **without** an MLP;
//! - memory = encoder(drop(c)), the encoder an MLP Linear(d, 4d) → Mish → Linear(4d, d)
//!   (`encoder.0`, `encoder.2`) when n_cond_layers = 0, otherwise a pre-norm TransformerEncoder
//!   of n_cond_layers layers (`encoder.layers.l`);
//! - x = drop(input_emb(sample) + pos_emb), then n_layer pre-norm TransformerDecoder layers
//!   (`decoder.layers.l`, GELU, feed-forward 4d) with the causal self-attention `mask`
//!   (token t sees t' ≤ t) and the cross-attention `memory_mask` (action token t sees condition
//!   token s iff t ≥ s − 1, i.e. the time token and the observations up to step t + 1);
//! - output = head(ln_f(x)), (B, T, output_dim).
//!
//! Without `time_as_cond` the network is an encoder-only (BERT-style) model: the time token is
//! prepended to the T action tokens, T + 1 tokens go through n_layer pre-norm TransformerEncoder
//! layers (`encoder.layers.l`, causal `mask` of size T + 1 when `causal_attn`), and the time token's
//! output is dropped.
//!
//! The masks are additive (0 or −∞) and are non-trainable variables (`mask`, `memory_mask`), so
//! they appear in and load from the state dict like the reference's buffers. Dropout (p_drop_emb on
//! the embeddings, p_drop_attn inside the layers) is active only in [`forward_t`] with `train`.
//! Parameter names equal `diffusion_policy`'s `state_dict()` keys, including `_dummy_variable`.
//!
//! [`forward_t`]: TransformerForDiffusion::forward_t
//!
//! ```
//! use diffpolicy_nn::nn::{TransformerForDiffusion, TransformerForDiffusionConfig};
//! use tch::{nn::VarStore, Device, Kind, Tensor};
//!
//! let mut cfg = TransformerForDiffusionConfig::new(2, 2, 8);
//! (cfg.n_obs_steps, cfg.cond_dim, cfg.n_layer, cfg.n_emb) = (Some(2), 5, 2, 32);
//! let vs = VarStore::new(Device::Cpu);
//! let net = TransformerForDiffusion::new(&vs.root(), &cfg)?;
//! let sample = Tensor::randn([4, 8, 2], (Kind::Float, Device::Cpu)); // (B, T, Da)
//! let t = Tensor::from_slice(&[0i64, 5, 50, 99]);                      // (B,)
//! let obs = Tensor::randn([4, 2, 5], (Kind::Float, Device::Cpu));     // (B, To, Dc)
//! let eps = net.forward(&sample, &t, Some(&obs))?;
//! assert_eq!(eps.size(), vec![4, 8, 2]);
//! assert!(vs.variables().contains_key("decoder.layers.1.multihead_attn.in_proj_weight"));
//! assert_eq!(vs.variables()["memory_mask"].size(), vec![8, 3]);
//! // More observation steps than n_obs_steps: a clear error, not a libtorch crash.
//! assert!(net.forward(&sample, &t, Some(&Tensor::zeros([4, 3, 5], (Kind::Float, Device::Cpu)))).is_err());
//! # Ok::<(), diffpolicy_nn::nn::NnError>(())
//! ```
use super::attention::{dropout, gpt_linear, TransformerDecoderLayer, TransformerEncoderLayer, GPT_INIT};
use super::embedding::{broadcast_timestep, SinusoidalPosEmb};
use super::layers::{LayerNorm, Linear};
use super::{check_rank, NnError};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use tch::nn::{Path, VarStore};
use tch::{Device, Kind, Tensor};

fn default_n_layer() -> i64 {
    8
}
fn default_n_head() -> i64 {
    4
}
fn default_n_emb() -> i64 {
    256
}
fn default_p_drop_attn() -> f64 {
    0.3
}
fn default_true() -> bool {
    true
}

/// The constructor arguments of `diffusion_policy`'s `TransformerForDiffusion`. Field names are the
/// reference's keyword names (and the fixtures' JSON keys).
///
/// The defaults are those of diffusion_policy's Push-T transformer workspaces (n_layer 8, n_head 4,
/// n_emb 256, p_drop_emb 0, p_drop_attn 0.3 as in the hybrid-image yaml — the low-dim yaml uses
/// 0.01 —, causal, time and observations as conditions, an MLP condition encoder), not the Python
/// constructor's (12, 12, 768, 0.1, 0.1, non-causal, no obs cond).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerForDiffusionConfig {
    /// Width of each action token of the noisy sample (a policy fills it in from the data, as
    /// `output_dim` and `horizon`).
    #[serde(default)]
    pub input_dim: i64,
    /// Width of each output token (the predicted noise or sample).
    #[serde(default)]
    pub output_dim: i64,
    /// T, the number of action tokens.
    #[serde(default)]
    pub horizon: i64,
    /// T_o, the number of observation tokens (`None`: the horizon, as in the reference).
    #[serde(default)]
    pub n_obs_steps: Option<i64>,
    /// Width of each observation token; 0 (the default) for no observation condition.
    #[serde(default)]
    pub cond_dim: i64,
    /// Decoder (or, encoder-only, encoder) layers (default 8).
    #[serde(default = "default_n_layer")]
    pub n_layer: i64,
    /// Attention heads (default 4); must divide n_emb.
    #[serde(default = "default_n_head")]
    pub n_head: i64,
    /// Token width d (default 256).
    #[serde(default = "default_n_emb")]
    pub n_emb: i64,
    /// Dropout on the token embeddings (default 0).
    #[serde(default)]
    pub p_drop_emb: f64,
    /// Dropout inside the Transformer layers: attention weights, residual branches and the
    /// feed-forward hidden layer (default 0.3).
    #[serde(default = "default_p_drop_attn")]
    pub p_drop_attn: f64,
    /// Causal self-attention and the memory mask (default true).
    #[serde(default = "default_true")]
    pub causal_attn: bool,
    /// The time step as a condition token of an encoder–decoder (true, the default) or as the first
    /// token of an encoder-only model (false).
    #[serde(default = "default_true")]
    pub time_as_cond: bool,
    /// Observation tokens as conditions (default true). As in the reference, observation
    /// conditioning is on exactly when `cond_dim > 0`; `false` with `cond_dim > 0` is rejected
    /// rather than silently ignored.
    #[serde(default = "default_true")]
    pub obs_as_cond: bool,
    /// Layers of the condition encoder; 0 (the default) for the MLP.
    #[serde(default)]
    pub n_cond_layers: i64,
}

impl TransformerForDiffusionConfig {
    /// The defaults for the given token widths and horizon, without an observation condition.
    pub fn new(input_dim: i64, output_dim: i64, horizon: i64) -> Self {
        Self {
            input_dim,
            output_dim,
            horizon,
            n_obs_steps: None,
            cond_dim: 0,
            n_layer: default_n_layer(),
            n_head: default_n_head(),
            n_emb: default_n_emb(),
            p_drop_emb: 0.0,
            p_drop_attn: default_p_drop_attn(),
            causal_attn: true,
            time_as_cond: true,
            obs_as_cond: true,
            n_cond_layers: 0,
        }
    }

    /// diffusion_policy's Push-T low-dim transformer (`train_diffusion_transformer_lowdim_pusht_workspace.yaml`):
    /// action 2, horizon 16, 2 observation steps of 20 features as condition tokens, p_drop_attn 0.01;
    /// 8,965,122 parameters.
    pub fn pusht_lowdim() -> Self {
        Self { n_obs_steps: Some(2), cond_dim: 20, p_drop_attn: 0.01, ..Self::new(2, 2, 16) }
    }

    /// T_o: `n_obs_steps`, or the horizon when unset.
    pub fn obs_steps(&self) -> i64 {
        self.n_obs_steps.unwrap_or(self.horizon)
    }

    /// Whether observation tokens condition the network (the reference's `cond_dim > 0`).
    pub fn has_obs_cond(&self) -> bool {
        self.cond_dim > 0
    }

    /// The number of tokens of the main trunk: T, or T + 1 for the encoder-only model.
    pub fn trunk_tokens(&self) -> i64 {
        self.horizon + i64::from(!self.time_as_cond)
    }

    /// T_c, the number of condition tokens: 1 + T_o with observations, 1 without, 0 encoder-only.
    pub fn cond_tokens(&self) -> i64 {
        i64::from(self.time_as_cond) + if self.has_obs_cond() { self.obs_steps() } else { 0 }
    }

    /// Checks the configuration's ranges and the combinations the reference asserts.
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: String| Err(NnError::Config(m));
        for (name, v) in [
            ("input_dim", self.input_dim),
            ("output_dim", self.output_dim),
            ("horizon", self.horizon),
            ("n_layer", self.n_layer),
            ("n_head", self.n_head),
        ] {
            if v <= 0 {
                return bad(format!("{name} must be positive, got {v}"));
            }
        }
        if self.obs_steps() <= 0 {
            return bad(format!("n_obs_steps must be positive, got {}", self.obs_steps()));
        }
        if self.cond_dim < 0 || self.n_cond_layers < 0 {
            return bad(format!("cond_dim and n_cond_layers must be >= 0, got {} and {}", self.cond_dim, self.n_cond_layers));
        }
        if self.n_emb < 4 || self.n_emb % 2 != 0 || self.n_emb % self.n_head != 0 {
            return bad(format!("n_emb must be even, >= 4 and divisible by n_head = {}, got {}", self.n_head, self.n_emb));
        }
        for (name, p) in [("p_drop_emb", self.p_drop_emb), ("p_drop_attn", self.p_drop_attn)] {
            if !(0.0..1.0).contains(&p) {
                return bad(format!("{name} must be in [0, 1), got {p}"));
            }
        }
        if self.has_obs_cond() && !self.obs_as_cond {
            return bad(format!("obs_as_cond is false but cond_dim is {}: the reference turns observation conditioning on whenever cond_dim > 0; set cond_dim 0", self.cond_dim));
        }
        if self.has_obs_cond() && !self.time_as_cond {
            return bad(
                "observation conditioning (cond_dim > 0) needs time_as_cond (the encoder-only model has no condition tokens)".into()
            );
        }
        if !self.time_as_cond && self.n_cond_layers > 0 {
            return bad("n_cond_layers > 0 needs time_as_cond (the encoder-only model has no condition encoder)".into());
        }
        Ok(())
    }
}

/// The additive mask (T, S) with 0 where query token t may attend to key token s, i.e. where
/// t ≥ s − offset, and −∞ elsewhere.
fn additive_mask(t: i64, s: i64, offset: i64, device: Device) -> Result<Tensor, NnError> {
    let rows = Tensor::f_arange(t, (Kind::Int64, device))?.f_unsqueeze(1)?;
    let cols = Tensor::f_arange(s, (Kind::Int64, device))?.f_unsqueeze(0)?.f_sub_scalar(offset)?;
    let masked = rows.f_lt_tensor(&cols)?;
    Ok(Tensor::f_zeros([t, s], (Kind::Float, device))?.f_masked_fill(&masked, f64::NEG_INFINITY)?)
}

/// The causal self-attention mask (T, T) of the reference: 0 on and below the diagonal, −∞ above.
pub fn causal_mask(t: i64, device: Device) -> Result<Tensor, NnError> {
    additive_mask(t, t, 0, device)
}

/// The reference's `memory_mask` (T, S): action token t sees condition token s iff t ≥ s − 1
/// (the condition tokens are shifted by one because the time token comes first).
pub fn memory_mask(t: i64, s: i64, device: Device) -> Result<Tensor, NnError> {
    additive_mask(t, s, 1, device)
}

/// Whether `TransformerForDiffusion.get_optim_groups` puts a parameter in the weight-decayed group,
/// for a name relative to the network's root: Linear and attention (`in_proj_weight`) weights are
/// decayed; biases (`*bias`), LayerNorm weights (`norm1/2/3`, `ln_f`), `pos_emb`, `cond_pos_emb`
/// and `_dummy_variable` are not. `None` for a name this network does not create.
pub fn transformer_param_decays(name: &str) -> Option<bool> {
    let mut parts = name.rsplit('.');
    let leaf = parts.next()?;
    let module = parts.next().unwrap_or("");
    match leaf {
        l if l.ends_with("bias") => Some(false),
        "pos_emb" | "cond_pos_emb" | "_dummy_variable" if module.is_empty() => Some(false),
        "weight" if matches!(module, "norm1" | "norm2" | "norm3" | "ln_f") => Some(false),
        "weight" | "in_proj_weight" if !module.is_empty() => Some(true),
        _ => None,
    }
}

/// The condition encoder applied to the condition tokens.
#[derive(Debug)]
enum CondEncoder {
    /// `encoder.0` → Mish → `encoder.2`.
    Mlp(Linear, Linear),
    /// `encoder.layers.l`, pre-norm, no mask.
    Transformer(Vec<TransformerEncoderLayer>),
}

/// The main trunk: the encoder–decoder (time as condition) or the encoder-only model.
#[derive(Debug)]
enum Trunk {
    EncoderDecoder {
        cond_obs_emb: Option<Linear>,
        /// (1, T_c, d).
        cond_pos_emb: Tensor,
        encoder: CondEncoder,
        decoder: Vec<TransformerDecoderLayer>,
        /// (T, T_c), with `causal_attn` and observation conditioning.
        memory_mask: Option<Tensor>,
    },
    EncoderOnly {
        encoder: Vec<TransformerEncoderLayer>,
    },
}

/// Diffusion Policy's transformer noise predictor. See the [module docs](self) for the maths.
#[derive(Debug)]
pub struct TransformerForDiffusion {
    cfg: TransformerForDiffusionConfig,
    /// The VarStore path the network was built under, with a trailing `.` (empty at the root).
    prefix: String,
    input_emb: Linear,
    /// (1, trunk tokens, d).
    pos_emb: Tensor,
    time_emb: SinusoidalPosEmb,
    trunk: Trunk,
    /// (trunk tokens, trunk tokens), with `causal_attn`.
    mask: Option<Tensor>,
    ln_f: LayerNorm,
    head: Linear,
}

/// `n` pre-norm encoder layers under `p/layers/l`.
fn encoder_layers(p: &Path, n: i64, cfg: &TransformerForDiffusionConfig) -> Result<Vec<TransformerEncoderLayer>, NnError> {
    let lp = p / "layers";
    (0..n).map(|l| TransformerEncoderLayer::new(&(&lp / l), cfg.n_emb, cfg.n_head, cfg.p_drop_attn)).collect()
}

/// Registers `t` as a non-trainable variable (a PyTorch buffer) named `name` under `p`.
fn buffer(p: &Path, name: &str, t: Tensor) -> Result<Tensor, NnError> {
    Ok(p.add(name, t.f_to_kind(p.kind())?, false))
}

/// `x[:, :n]` of a (1, N, d) positional embedding, checked.
fn first_tokens(pos: &Tensor, n: i64) -> Result<Tensor, NnError> {
    Ok(pos.f_narrow(1, 0, n)?)
}

/// A (R, C) mask cut to its first `r` rows and `c` columns (shorter sequences than built for).
fn cut(mask: &Option<Tensor>, r: i64, c: i64) -> Result<Option<Tensor>, NnError> {
    mask.as_ref().map(|m| Ok(m.f_narrow(0, 0, r)?.f_narrow(1, 0, c)?)).transpose()
}

impl TransformerForDiffusion {
    /// Creates the network's parameters and buffers under `p` with `diffusion_policy`'s names and
    /// initialisation (Linear and in_proj weights, `pos_emb` ~ N(0, 0.02), biases 0, LayerNorm 1/0;
    /// `cond_pos_emb` ~ N(0, 0.02) with observation conditioning, else zeros, as in the reference).
    pub fn new(p: &Path, cfg: &TransformerForDiffusionConfig) -> Result<Self, NnError> {
        cfg.validate()?;
        let d = cfg.n_emb;
        let (t, tc) = (cfg.trunk_tokens(), cfg.cond_tokens());
        let prefix: String = p.components().map(|c| format!("{c}.")).collect();

        // ModuleAttrMixin's empty parameter, kept so that state dicts match key for key.
        let _dummy = p.f_zeros("_dummy_variable", &[0])?;
        let input_emb = gpt_linear(&(p / "input_emb"), cfg.input_dim, d)?;
        let pos_emb = p.f_var("pos_emb", &[1, t, d], GPT_INIT)?;
        let time_emb = SinusoidalPosEmb::new(d, p.device())?;

        let trunk = if cfg.time_as_cond {
            let cond_obs_emb = if cfg.has_obs_cond() { Some(gpt_linear(&(p / "cond_obs_emb"), cfg.cond_dim, d)?) } else { None };
            // The reference initialises cond_pos_emb only when there is a cond_obs_emb.
            let cond_init = if cond_obs_emb.is_some() { GPT_INIT } else { tch::nn::Init::Const(0.0) };
            let cond_pos_emb = p.f_var("cond_pos_emb", &[1, tc, d], cond_init)?;
            let ep = p / "encoder";
            let encoder = if cfg.n_cond_layers > 0 {
                CondEncoder::Transformer(encoder_layers(&ep, cfg.n_cond_layers, cfg)?)
            } else {
                CondEncoder::Mlp(gpt_linear(&(&ep / "0"), d, 4 * d)?, gpt_linear(&(&ep / "2"), 4 * d, d)?)
            };
            let dp = p / "decoder" / "layers";
            let decoder = (0..cfg.n_layer)
                .map(|l| TransformerDecoderLayer::new(&(&dp / l), d, cfg.n_head, cfg.p_drop_attn))
                .collect::<Result<_, _>>()?;
            let memory_mask =
                if cfg.causal_attn && cfg.has_obs_cond() { Some(buffer(p, "memory_mask", memory_mask(t, tc, p.device())?)?) } else { None };
            Trunk::EncoderDecoder { cond_obs_emb, cond_pos_emb, encoder, decoder, memory_mask }
        } else {
            Trunk::EncoderOnly { encoder: encoder_layers(&(p / "encoder"), cfg.n_layer, cfg)? }
        };
        let mask = if cfg.causal_attn { Some(buffer(p, "mask", causal_mask(t, p.device())?)?) } else { None };
        let ln_f = LayerNorm::new(&(p / "ln_f"), d)?;
        let head = gpt_linear(&(p / "head"), d, cfg.output_dim)?;
        Ok(Self { cfg: cfg.clone(), prefix, input_emb, pos_emb, time_emb, trunk, mask, ln_f, head })
    }

    /// The configuration the network was built from.
    pub fn config(&self) -> &TransformerForDiffusionConfig {
        &self.cfg
    }

    /// The reference's optimizer groups (`get_optim_groups`): for every trainable variable of `vs`
    /// under this network's path, its full name and whether it gets weight decay (see
    /// [`transformer_param_decays`]). Buffers (`mask`, `memory_mask`) are not trainable and not
    /// listed. Fails on a trainable name the rule does not know, as the reference asserts that
    /// every parameter is in exactly one group (so a network built at the root of `vs` must be
    /// its only trainable content; build it under `model` beside other modules).
    pub fn optim_groups(&self, vs: &VarStore) -> Result<BTreeMap<String, bool>, NnError> {
        let mut out = BTreeMap::new();
        for (name, t) in vs.variables() {
            let Some(rel) = name.strip_prefix(&self.prefix) else { continue };
            if !t.requires_grad() {
                continue;
            }
            let decays = transformer_param_decays(rel)
                .ok_or_else(|| NnError::Config(format!("parameter `{name}` is in neither optimizer group")))?;
            out.insert(name, decays);
        }
        Ok(out)
    }

    /// Predicts the noise (or the clean sample) for a noisy action sequence, in evaluation mode
    /// (no dropout): [`forward_t`](Self::forward_t) with `train = false`.
    ///
    /// # Shapes
    /// - `sample`: (B, T, input_dim), floating, 1 ≤ T ≤ horizon;
    /// - `timestep`: (B,), (1,) or 0-d, integer or floating (broadcast to B);
    /// - `cond`: (B, T_o, cond_dim) with 1 ≤ T_o ≤ n_obs_steps, required iff `cond_dim > 0`;
    /// - returns (B, T, output_dim).
    pub fn forward(&self, sample: &Tensor, timestep: &Tensor, cond: Option<&Tensor>) -> Result<Tensor, NnError> {
        self.forward_t(sample, timestep, cond, false)
    }

    /// As [`forward`](Self::forward); with `train`, dropout is active (PyTorch's training mode).
    ///
    /// Fewer action tokens than the horizon (or observation tokens than n_obs_steps) use the first
    /// positional embeddings, as the reference does, and the top-left block of each mask (where
    /// the reference, with its fixed-size masks, fails).
    ///
    /// # Shapes
    /// As `forward`.
    pub fn forward_t(&self, sample: &Tensor, timestep: &Tensor, cond: Option<&Tensor>, train: bool) -> Result<Tensor, NnError> {
        let size = check_rank(sample, "sample", 3, "(B, T, input_dim)")?;
        let (b, t, c) = (size[0], size[1], size[2]);
        let (horizon, p_emb) = (self.cfg.horizon, self.cfg.p_drop_emb);
        if c != self.cfg.input_dim || t < 1 || t > horizon {
            return Err(NnError::Shape {
                name: "sample",
                expected: format!("(B, T, {}) with 1 <= T <= horizon = {horizon}", self.cfg.input_dim),
                got: size,
            });
        }
        let ts = broadcast_timestep(timestep, b, sample.device())?;
        // (B, 1, d): the time token.
        let time_emb = self.time_emb.forward(&ts)?.f_to_kind(self.input_emb.weight.kind())?.f_unsqueeze(1)?;
        let input_emb = self.input_emb.forward(sample)?;

        let x = match &self.trunk {
            Trunk::EncoderOnly { encoder } => {
                if let Some(cd) = cond {
                    return Err(NnError::Shape {
                        name: "cond",
                        expected: "nothing (the encoder-only network has no condition tokens)".into(),
                        got: cd.size(),
                    });
                }
                let n = t + 1;
                let mut x = dropout(Tensor::f_cat(&[&time_emb, &input_emb], 1)?.f_add(&first_tokens(&self.pos_emb, n)?)?, p_emb, train)?;
                let mask = cut(&self.mask, n, n)?;
                for layer in encoder {
                    x = layer.forward_t(&x, mask.as_ref(), train)?;
                }
                x.f_narrow(1, 1, t)?
            }
            Trunk::EncoderDecoder { cond_obs_emb, cond_pos_emb, encoder, decoder, memory_mask } => {
                let cond_emb = match (cond_obs_emb, cond) {
                    (Some(emb), Some(cd)) => {
                        let cs = cd.size();
                        let (to, dc) = (self.cfg.obs_steps(), self.cfg.cond_dim);
                        if cs.len() != 3 || cs[0] != b || cs[1] < 1 || cs[1] > to || cs[2] != dc {
                            return Err(NnError::Shape {
                                name: "cond",
                                expected: format!("(B, T_o, cond_dim) = ({b}, 1..={to}, {dc})"),
                                got: cs,
                            });
                        }
                        Tensor::f_cat(&[&time_emb, &emb.forward(cd)?], 1)?
                    }
                    (None, None) => time_emb,
                    (Some(_), None) => {
                        return Err(NnError::Config(format!(
                            "this network was built with cond_dim {}: pass cond (B, T_o, {})",
                            self.cfg.cond_dim, self.cfg.cond_dim
                        )))
                    }
                    (None, Some(cd)) => {
                        return Err(NnError::Shape {
                            name: "cond",
                            expected: "nothing (the network has no cond_dim)".into(),
                            got: cd.size(),
                        })
                    }
                };
                let tc = cond_emb.size()[1];
                let mut memory = dropout(cond_emb.f_add(&first_tokens(cond_pos_emb, tc)?)?, p_emb, train)?;
                memory = match encoder {
                    CondEncoder::Mlp(fc1, fc2) => fc2.forward(&fc1.forward(&memory)?.f_mish()?)?,
                    CondEncoder::Transformer(layers) => {
                        for layer in layers {
                            memory = layer.forward_t(&memory, None, train)?;
                        }
                        memory
                    }
                };
                let mut x = dropout(input_emb.f_add(&first_tokens(&self.pos_emb, t)?)?, p_emb, train)?;
                let (tgt_mask, mem_mask) = (cut(&self.mask, t, t)?, cut(memory_mask, t, tc)?);
                for layer in decoder {
                    x = layer.forward_t(&x, &memory, tgt_mask.as_ref(), mem_mask.as_ref(), train)?;
                }
                x
            }
        };
        self.head.forward(&self.ln_f.forward(&x)?)
    }
}
