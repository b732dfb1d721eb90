//! Learning-rate schedules, as diffusers' `get_scheduler(name, optimizer, num_warmup_steps,
//! num_training_steps)` (`diffusers/optimization.py`), which diffusion_policy steps once per
//! batch. Each is a `LambdaLR` factor f(k) multiplying the base LR at optimizer step k = 0, 1, …
//! (so the very first step of a warmup schedule runs at LR 0, as in diffusers):
//!
//! - `constant`: f(k) = 1;
//! - `constant_with_warmup`: f(k) = k / max(1, W) for k < W, else 1;
//! - `linear`: f(k) = k / max(1, W) for k < W, else max(0, (K − k) / max(1, K − W));
//! - `cosine` (num_cycles c = 0.5): f(k) = k / max(1, W) for k < W, else with
//!   p = (k − W) / max(1, K − W), f(k) = max(0, ½·(1 + cos(π·c·2·p))), which reaches 0 at k = K.
//!
//! Past K the cosine rises again, exactly as diffusers' formula does; training loops stop at K.
use serde::{Deserialize, Serialize};

/// Errors for unknown schedule names.
#[derive(Debug, thiserror::Error)]
pub enum LrScheduleError {
    #[error("unknown LR schedule `{0}` (available: cosine, constant, constant_with_warmup, linear)")]
    UnknownName(String),
    #[error("invalid LR schedule `{field}`: {reason}")]
    Invalid { field: &'static str, reason: String },
}

/// Which diffusers schedule.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LrScheduleKind {
    Constant,
    ConstantWithWarmup,
    Linear,
    Cosine,
}

/// A schedule with its warmup and total steps.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct LrSchedule {
    pub kind: LrScheduleKind,
    /// W: linear warmup from 0 over this many steps.
    pub warmup_steps: usize,
    /// K: total optimizer steps (the cosine and linear schedules reach 0 there).
    pub total_steps: usize,
    /// Cosine cycles (diffusers' `num_cycles`, 0.5 = one half-cosine down to 0).
    pub num_cycles: f64,
}

impl LrSchedule {
    /// A schedule of the given kind.
    pub fn new(kind: LrScheduleKind, warmup_steps: usize, total_steps: usize) -> Self {
        Self { kind, warmup_steps, total_steps, num_cycles: 0.5 }
    }

    /// From a diffusers schedule name: `cosine`, `constant`, `constant_with_warmup`, `linear`.
    pub fn from_name(name: &str, warmup_steps: usize, total_steps: usize) -> Result<Self, LrScheduleError> {
        let kind = match name {
            "cosine" => LrScheduleKind::Cosine,
            "constant" => LrScheduleKind::Constant,
            "constant_with_warmup" => LrScheduleKind::ConstantWithWarmup,
            "linear" => LrScheduleKind::Linear,
            other => return Err(LrScheduleError::UnknownName(other.to_string())),
        };
        Self::check(kind, warmup_steps)?;
        Ok(Self::new(kind, warmup_steps, total_steps))
    }

    /// The one rule between a schedule and its warm-up: `constant` has none (use
    /// `constant_with_warmup`). Config validation and [`Self::from_name`] both ask here.
    pub fn check(kind: LrScheduleKind, warmup_steps: usize) -> Result<(), LrScheduleError> {
        if kind == LrScheduleKind::Constant && warmup_steps > 0 {
            return Err(LrScheduleError::Invalid {
                field: "warmup_steps",
                reason: format!("`constant` has no warm-up (got {warmup_steps}); use `constant_with_warmup`"),
            });
        }
        Ok(())
    }

    /// The LR multiplier at optimizer step `step` (0-based).
    pub fn lr_factor(&self, step: usize) -> f64 {
        let (k, w, total) = (step as f64, self.warmup_steps as f64, self.total_steps as f64);
        if self.kind == LrScheduleKind::Constant {
            return 1.0;
        }
        if step < self.warmup_steps {
            return k / w.max(1.0);
        }
        match self.kind {
            LrScheduleKind::Constant | LrScheduleKind::ConstantWithWarmup => 1.0,
            LrScheduleKind::Linear => ((total - k) / (total - w).max(1.0)).max(0.0),
            LrScheduleKind::Cosine => {
                let progress = (k - w) / (total - w).max(1.0);
                (0.5 * (1.0 + (std::f64::consts::PI * self.num_cycles * 2.0 * progress).cos())).max(0.0)
            }
        }
    }
}
