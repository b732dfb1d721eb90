//! AdamW (Loshchilov & Hutter, 2019), written on tensors so its state can be checkpointed.
//!
//! Matches `torch.optim.AdamW` (non-fused, `amsgrad=False`, `maximize=False`) step for step:
//!
//! ```text
//! θ ← θ·(1 − lr·λ)                      decoupled weight decay (only where enabled)
//! m ← β₁·m + (1 − β₁)·g                 (torch: m.lerp_(g, 1 − β₁))
//! v ← β₂·v + (1 − β₂)·g²
//! θ ← θ − lr/(1 − β₁ᵗ) · m / (√v/√(1 − β₂ᵗ) + ε)
//! ```
//!
//! tch's own optimizers keep their moments inside libtorch where they cannot be saved, so a
//! resumed run would restart its moments from zero. Owning the state makes resume exact.
use tch::{Kind, Tensor};

/// AdamW hyper-parameters (defaults: diffusion_policy's Push-T settings).
#[derive(serde::Serialize, serde::Deserialize, Clone, Debug, PartialEq)]
pub struct AdamWConfig {
    pub lr: f64,
    pub betas: [f64; 2],
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { lr: 1e-4, betas: [0.95, 0.999], eps: 1e-8, weight_decay: 1e-6 }
    }
}

/// Linear LR warm-up steps of diffusion_policy's transformer workspaces (the U-Net's use 500).
pub const TRANSFORMER_LR_WARMUP_STEPS: usize = 1000;

impl AdamWConfig {
    /// `TransformerForDiffusion.configure_optimizers`' defaults: lr 1e-4, betas (0.9, 0.95),
    /// eps 1e-8 (torch's) and weight decay 1e-3 for the decayed group (the Push-T low-dim yaml
    /// raises it to 1e-1). Pair it with `AdamW::for_var_store_with` and the network's
    /// `optim_groups`, so biases, LayerNorm weights and positional embeddings are not decayed,
    /// and with [`TRANSFORMER_LR_WARMUP_STEPS`].
    pub fn transformer() -> Self {
        Self { lr: 1e-4, betas: [0.9, 0.95], eps: 1e-8, weight_decay: 1e-3 }
    }
}

struct Slot {
    name: String,
    param: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    decay: bool,
}

/// AdamW over a fixed, named set of parameters (sorted by name).
pub struct AdamW {
    cfg: AdamWConfig,
    slots: Vec<Slot>,
    step: i64,
}

impl AdamW {
    /// `params`: (name, tensor, apply weight decay?). Tensors are shallow clones of the model's
    /// variables, so updates land in the model.
    pub fn new(cfg: AdamWConfig, mut params: Vec<(String, Tensor, bool)>) -> Self {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = params
            .into_iter()
            .map(|(name, param, decay)| {
                let exp_avg = param.zeros_like().detach();
                let exp_avg_sq = param.zeros_like().detach();
                Slot { name, param, exp_avg, exp_avg_sq, decay }
            })
            .collect();
        Self { cfg, slots, step: 0 }
    }

    /// All trainable variables of a VarStore, with weight decay on all of them (as
    /// diffusion_policy's U-Net workspaces configure it).
    pub fn for_var_store(cfg: AdamWConfig, vs: &tch::nn::VarStore) -> Self {
        Self::for_var_store_with(cfg, vs, |_| true)
    }

    /// All trainable variables of a VarStore, with weight decay on those whose name `decays`
    /// accepts (two parameter groups, decayed at `cfg.weight_decay` and not at all, as
    /// `TransformerForDiffusion.get_optim_groups` builds them).
    pub fn for_var_store_with(cfg: AdamWConfig, vs: &tch::nn::VarStore, decays: impl Fn(&str) -> bool) -> Self {
        let params = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .map(|(n, t)| {
                let d = decays(&n);
                (n, t, d)
            })
            .collect();
        Self::new(cfg, params)
    }

    /// Number of steps taken.
    pub fn step_count(&self) -> i64 {
        self.step
    }

    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Clears the gradients of all parameters.
    pub fn zero_grad(&mut self) {
        for s in &mut self.slots {
            let mut g = s.param.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// The defined gradients, in parameter order (handles sharing the gradients' storage, so
    /// an in-place change, such as data-parallel averaging, is the optimizer's).
    pub fn gradients(&self) -> Vec<Tensor> {
        self.slots.iter().map(|s| s.param.grad()).filter(|g| g.defined()).collect()
    }

    /// Global L2 norm of the gradients (0 when none are defined).
    pub fn grad_norm(&self) -> f64 {
        let _guard = tch::no_grad_guard();
        let mut total = 0.0f64;
        for s in &self.slots {
            let g = s.param.grad();
            if g.defined() {
                total += g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]);
            }
        }
        total.sqrt()
    }

    /// Scales gradients so their global norm is at most `max_norm` (torch's clip_grad_norm_,
    /// with its 1e-6 guard). Returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let norm = self.grad_norm();
        let coef = max_norm / (norm + 1e-6);
        if coef < 1.0 {
            let _guard = tch::no_grad_guard();
            for s in &mut self.slots {
                let mut g = s.param.grad();
                if g.defined() {
                    let _ = g.g_mul_scalar_(coef);
                }
            }
        }
        norm
    }

    /// One AdamW update at learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        let _guard = tch::no_grad_guard();
        self.step += 1;
        let [b1, b2] = self.cfg.betas;
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        let step_size = lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        for s in &mut self.slots {
            let g = s.param.grad();
            if !g.defined() {
                continue;
            }
            if s.decay && self.cfg.weight_decay != 0.0 {
                let _ = s.param.g_mul_scalar_(1.0 - lr * self.cfg.weight_decay);
            }
            // In place, as torch's single-tensor AdamW, with one temporary (the denominator):
            // v ← (1−β₂)·(v·β₂/(1−β₂) + g²) avoids a scaled copy of g.
            let _ = s.exp_avg.lerp_(&g, 1.0 - b1);
            let _ = s.exp_avg_sq.g_mul_scalar_(b2 / (1.0 - b2));
            let _ = s.exp_avg_sq.addcmul_(&g, &g);
            let _ = s.exp_avg_sq.g_mul_scalar_(1.0 - b2);
            if step_size == 0.0 {
                continue; // lr 0 (the first warm-up step): moments move, weights do not.
            }
            // denom = (√v/√(1−β₂ᵗ) + ε)·(−1/step_size), in two passes, so that θ += m/denom
            // is θ −= step_size·m/(√v/√(1−β₂ᵗ) + ε).
            let mut denom = s.exp_avg_sq.sqrt();
            let _ = denom.g_mul_scalar_(-1.0 / (step_size * bc2_sqrt));
            let _ = denom.g_add_scalar_(-self.cfg.eps / step_size);
            let _ = s.param.addcdiv_(&s.exp_avg, &denom);
        }
    }

    /// The optimizer state as named tensors (`<param>.exp_avg`, `<param>.exp_avg_sq`) plus `step`.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.slots.len() + 1);
        for s in &self.slots {
            out.push((format!("{}.exp_avg", s.name), s.exp_avg.shallow_clone()));
            out.push((format!("{}.exp_avg_sq", s.name), s.exp_avg_sq.shallow_clone()));
        }
        out.push(("step".to_string(), Tensor::from_slice(&[self.step])));
        out
    }

    /// Restores the state written by [`AdamW::state_tensors`]; names must match exactly.
    pub fn load_state(&mut self, get: &dyn Fn(&str) -> Option<Tensor>) -> Result<(), String> {
        let _guard = tch::no_grad_guard();
        let mut missing = Vec::new();
        for s in &mut self.slots {
            for (suffix, dst) in [("exp_avg", &mut s.exp_avg), ("exp_avg_sq", &mut s.exp_avg_sq)] {
                let key = format!("{}.{suffix}", s.name);
                match get(&key) {
                    Some(t) if t.size() == dst.size() => dst.copy_(&t),
                    Some(t) => return Err(format!("`{key}` has shape {:?}, expected {:?}", t.size(), dst.size())),
                    None => missing.push(key),
                }
            }
        }
        if !missing.is_empty() {
            return Err(format!("missing optimizer state: {}", missing.join(", ")));
        }
        self.step = get("step").map(|t| t.int64_value(&[0])).ok_or("missing optimizer state: step")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three steps on a 3-vector against the formula evaluated in f64 (torch.optim.AdamW's
    /// update, decoupled weight decay first), including an lr-0 warm-up step.
    #[test]
    fn matches_the_adamw_formula() {
        let cfg = AdamWConfig { lr: 0.0, betas: [0.9, 0.99], eps: 1e-8, weight_decay: 0.1 };
        let p = Tensor::from_slice(&[1.0f64, -2.0, 0.5]).set_requires_grad(true);
        let mut opt = AdamW::new(cfg.clone(), vec![("w".into(), p.shallow_clone(), true)]);
        let (mut theta, mut m, mut v) = ([1.0f64, -2.0, 0.5], [0.0f64; 3], [0.0f64; 3]);
        for (t, lr) in [0.0, 0.01, 0.02].into_iter().enumerate() {
            opt.zero_grad();
            let loss = (&p * &p * Tensor::from_slice(&[1.0f64, 2.0, 3.0])).sum(Kind::Double);
            loss.backward();
            opt.step(lr);
            let (b1, b2) = (cfg.betas[0], cfg.betas[1]);
            let n = (t + 1) as i32;
            for i in 0..3 {
                let g = 2.0 * theta[i] * [1.0, 2.0, 3.0][i];
                theta[i] *= 1.0 - lr * cfg.weight_decay;
                m[i] = b1 * m[i] + (1.0 - b1) * g;
                v[i] = b2 * v[i] + (1.0 - b2) * g * g;
                let denom = v[i].sqrt() / (1.0 - b2.powi(n)).sqrt() + cfg.eps;
                theta[i] -= lr / (1.0 - b1.powi(n)) * m[i] / denom;
            }
            let got: Vec<f64> = Vec::<f64>::try_from(&p.detach()).unwrap();
            for i in 0..3 {
                assert!((got[i] - theta[i]).abs() < 1e-12, "step {t}, element {i}: {} vs {}", got[i], theta[i]);
            }
        }
        assert_eq!(opt.step_count(), 3);
    }

    /// `for_var_store_with` decays only the accepted names: with zero gradients, Adam's step is
    /// zero, so a decayed parameter shrinks by exactly (1 − lr·λ) and the other stays put.
    #[test]
    fn per_parameter_weight_decay() {
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let w = vs.root().ones("w", &[3]);
        let b = vs.root().ones("b", &[3]);
        let cfg = AdamWConfig { weight_decay: 0.1, ..AdamWConfig::default() };
        let mut opt = AdamW::for_var_store_with(cfg, &vs, |n| n == "w");
        (&w * 0.0 + &b * 0.0).sum(Kind::Float).backward();
        opt.step(0.5);
        assert_eq!(Vec::<f32>::try_from(&w.detach()).unwrap(), vec![0.95f32; 3]);
        assert_eq!(Vec::<f32>::try_from(&b.detach()).unwrap(), vec![1.0f32; 3]);
        // The default constructor decays every parameter.
        let mut all = AdamW::for_var_store(AdamWConfig { weight_decay: 0.1, ..AdamWConfig::default() }, &vs);
        all.step(0.5);
        assert_eq!(Vec::<f32>::try_from(&b.detach()).unwrap(), vec![0.95f32; 3]);
        assert_eq!(AdamWConfig::transformer().betas, [0.9, 0.95]);
    }
}
