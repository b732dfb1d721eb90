//! Exponential moving average (EMA) of a model's weights, as diffusion_policy's `EMAModel`
//! (`diffusion_policy/model/diffusion/ema_model.py`, after @crowsonkb's warmup rule).
//!
//! At the k-th call of [`Ema::update`] (k = 0, 1, …, the EMA's own optimisation-step counter):
//! - s = max(0, k − update_after_step − 1);
//! - decay_k = 0 if s ≤ 0, else clamp(1 − (1 + s/inv_gamma)^(−power), min_value, max_value);
//! - for each trainable variable: ema ← decay·ema + (1 − decay)·param (under `no_grad`);
//!   every non-trainable variable (buffers such as BatchNorm running statistics, frozen
//!   weights) is copied.
//!
//! With diffusion_policy's defaults (update_after_step 0, inv_gamma 1, power 0.75, min 0,
//! max 0.9999) the first two updates copy the weights (decay 0), the third uses 1 − 2^−0.75.
//!
//! Differences from `EMAModel`, both irrelevant for diffusion_policy's GroupNorm U-Nets: a
//! `VarStore` does not say which variables belong to a BatchNorm, so BatchNorm *weights* are
//! averaged here (DP copies them); and buffers are copied here (DP leaves the EMA model's
//! buffers at their initial values).
use std::collections::{BTreeMap, HashSet};

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::Tensor;

/// Errors from building, updating or restoring an EMA.
#[derive(Debug, thiserror::Error)]
pub enum EmaError {
    #[error("invalid EMA config `{field}`: {reason}")]
    InvalidConfig { field: &'static str, reason: String },
    #[error("EMA and var store disagree: {0}")]
    Mismatch(String),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// diffusion_policy's `EMAModel` hyper-parameters (its defaults).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EmaConfig {
    pub update_after_step: u64,
    pub inv_gamma: f64,
    pub power: f64,
    pub min_value: f64,
    pub max_value: f64,
}

impl Default for EmaConfig {
    fn default() -> Self {
        Self { update_after_step: 0, inv_gamma: 1.0, power: 0.75, min_value: 0.0, max_value: 0.9999 }
    }
}

impl EmaConfig {
    /// Checks the ranges: inv_gamma > 0, power > 0, 0 ≤ min_value ≤ max_value ≤ 1.
    pub fn validate(&self) -> Result<(), EmaError> {
        let bad = |field, reason: String| Err(EmaError::InvalidConfig { field, reason });
        if !(self.inv_gamma.is_finite() && self.inv_gamma > 0.0) {
            return bad("inv_gamma", format!("must be > 0, got {}", self.inv_gamma));
        }
        if !(self.power.is_finite() && self.power > 0.0) {
            return bad("power", format!("must be > 0, got {}", self.power));
        }
        if !(0.0..=1.0).contains(&self.max_value) {
            return bad("max_value", format!("must be in [0, 1], got {}", self.max_value));
        }
        if !(0.0..=self.max_value).contains(&self.min_value) {
            return bad("min_value", format!("must be in [0, max_value = {}], got {}", self.max_value, self.min_value));
        }
        Ok(())
    }

    /// The decay used at optimisation step k (`EMAModel.get_decay`).
    pub fn decay_at(&self, optimization_step: u64) -> f64 {
        let s = optimization_step.saturating_sub(self.update_after_step).saturating_sub(1);
        if s == 0 {
            return 0.0;
        }
        let value = 1.0 - (1.0 + s as f64 / self.inv_gamma).powf(-self.power);
        value.min(self.max_value).max(self.min_value)
    }
}

/// Shadow (EMA) copies of every variable of a `VarStore`, by name.
#[derive(Debug)]
pub struct Ema {
    cfg: EmaConfig,
    /// Sorted by name.
    names: Vec<String>,
    shadow: Vec<Tensor>,
    trainable: Vec<bool>,
    num_updates: u64,
    last_decay: f64,
}

impl Ema {
    /// Starts the average at a deep copy of `vs`'s current values. A variable is averaged when
    /// it is among `vs.trainable_variables()` at this point, and copied otherwise.
    pub fn new(vs: &VarStore, cfg: EmaConfig) -> Result<Self, EmaError> {
        cfg.validate()?;
        let trainable_ptrs: HashSet<usize> =
            vs.trainable_variables().iter().map(|t| t.data_ptr() as usize).filter(|p| *p != 0).collect();
        let vars = vs.variables();
        let mut names: Vec<String> = vars.keys().cloned().collect();
        names.sort();
        let mut shadow = Vec::with_capacity(names.len());
        let mut trainable = Vec::with_capacity(names.len());
        for name in &names {
            let v = &vars[name];
            trainable.push(v.requires_grad() || trainable_ptrs.contains(&(v.data_ptr() as usize)));
            shadow.push(tch::no_grad(|| v.f_detach_copy())?);
        }
        Ok(Self { cfg, names, shadow, trainable, num_updates: 0, last_decay: 0.0 })
    }

    /// The configuration.
    pub fn config(&self) -> &EmaConfig {
        &self.cfg
    }

    /// How many updates have been applied (diffusion_policy's `optimization_step`).
    pub fn num_updates(&self) -> u64 {
        self.num_updates
    }

    /// The decay used by the last update (0 before any).
    pub fn last_decay(&self) -> f64 {
        self.last_decay
    }

    /// The decay the next update will use.
    pub fn next_decay(&self) -> f64 {
        self.cfg.decay_at(self.num_updates)
    }

    /// Whether `name` is averaged (true) or copied (false); `None` for an unknown name.
    pub fn is_averaged(&self, name: &str) -> Option<bool> {
        self.names.binary_search_by(|n| n.as_str().cmp(name)).ok().map(|i| self.trainable[i])
    }

    fn check_names(&self, vars: &std::collections::HashMap<String, Tensor>) -> Result<(), EmaError> {
        if vars.len() != self.names.len() || self.names.iter().any(|n| !vars.contains_key(n)) {
            let mut missing: Vec<&String> = self.names.iter().filter(|n| !vars.contains_key(*n)).collect();
            missing.truncate(5);
            let mut extra: Vec<&String> =
                vars.keys().filter(|k| self.names.binary_search(k).is_err()).collect();
            extra.sort();
            extra.truncate(5);
            return Err(EmaError::Mismatch(format!(
                "the EMA holds {} variables and the var store {}; missing from the var store: {missing:?}; not in the EMA: {extra:?}",
                self.names.len(),
                vars.len()
            )));
        }
        Ok(())
    }

    /// One EMA step from the current values of `vs` (call after each optimizer step).
    pub fn update(&mut self, vs: &VarStore) -> Result<(), EmaError> {
        let vars = vs.variables();
        self.check_names(&vars)?;
        let decay = self.cfg.decay_at(self.num_updates);
        tch::no_grad(|| -> Result<(), EmaError> {
            for ((name, ema), &avg) in self.names.iter().zip(self.shadow.iter_mut()).zip(&self.trainable) {
                let p = vars[name].f_to_device(ema.device())?.f_to_kind(ema.kind())?;
                if p.size() != ema.size() {
                    return Err(EmaError::Mismatch(format!("`{name}` has shape {:?}, the EMA {:?}", p.size(), ema.size())));
                }
                if avg {
                    let _ = ema.f_mul_scalar_(decay)?;
                    let _ = ema.f_add_(&p.f_mul_scalar(1.0 - decay)?)?;
                } else {
                    ema.f_copy_(&p)?;
                }
            }
            Ok(())
        })?;
        self.num_updates += 1;
        self.last_decay = decay;
        Ok(())
    }

    /// Writes the EMA values into `vs` (same names and shapes), e.g. for evaluation.
    pub fn copy_to(&self, vs: &mut VarStore) -> Result<(), EmaError> {
        let vars = vs.variables();
        self.check_names(&vars)?;
        tch::no_grad(|| -> Result<(), EmaError> {
            for (name, ema) in self.names.iter().zip(&self.shadow) {
                let mut v = vars[name].shallow_clone();
                if v.size() != ema.size() {
                    return Err(EmaError::Mismatch(format!("`{name}` has shape {:?}, the EMA {:?}", v.size(), ema.size())));
                }
                v.f_copy_(ema)?;
            }
            Ok(())
        })
    }

    /// The EMA tensors by variable name (sorted; shallow clones), for checkpoints.
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        self.names.iter().cloned().zip(self.shadow.iter().map(|t| t.shallow_clone())).collect()
    }

    /// Restores the EMA from `named` (exactly this EMA's names and shapes) and its update
    /// counter, e.g. when resuming training.
    pub fn load_named(&mut self, named: &BTreeMap<String, Tensor>, num_updates: u64) -> Result<(), EmaError> {
        let missing: Vec<&String> = self.names.iter().filter(|n| !named.contains_key(*n)).take(5).collect();
        let extra: Vec<&String> = named.keys().filter(|k| self.names.binary_search(k).is_err()).take(5).collect();
        if !missing.is_empty() || !extra.is_empty() {
            return Err(EmaError::Mismatch(format!("checkpoint EMA: missing {missing:?}, unexpected {extra:?}")));
        }
        tch::no_grad(|| -> Result<(), EmaError> {
            for (name, ema) in self.names.iter().zip(self.shadow.iter_mut()) {
                let src = &named[name];
                if src.size() != ema.size() {
                    return Err(EmaError::Mismatch(format!("`{name}` has shape {:?} in the checkpoint, the EMA {:?}", src.size(), ema.size())));
                }
                ema.f_copy_(src)?;
            }
            Ok(())
        })?;
        self.num_updates = num_updates;
        self.last_decay = if num_updates == 0 { 0.0 } else { self.cfg.decay_at(num_updates - 1) };
        Ok(())
    }
}
