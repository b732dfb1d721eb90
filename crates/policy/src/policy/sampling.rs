//! Inference settings by name, for the commands that evaluate or time one checkpoint several
//! ways (`compare`, `bench policy`, `bench control`):
//!
//! | name | applies to | network evaluations per chunk |
//! |---|---|---|
//! | `ddpm-N` | `diffusion` | N (DDPM over N of the training steps) |
//! | `ddim-N` | `diffusion` | N (DDIM, η = 0) |
//! | `ddpm`, `ddim` | `diffusion` | the checkpoint's step count, with this sampler |
//! | `cm-1` | `consistency` | 1 (σ_max → σ_min) |
//! | `cm-3` | `consistency` | 3 (the reference's chain, grid bins 27 and 54) |
//! | `cms-1`, `cms-3` | `consistency` | 1, 3: the same, from N(0, σ_max²·I) instead of the reference's N(0, I) |
//! | `heun` | `edm` | 2·bins − 2 (Heun over the whole σ grid) |
//!
//! Each policy kind takes the settings that apply to it; a kind with none of them listed runs
//! its own configured inference (`default`).
use anyhow::Context;

use super::consistency::ConsistencyPolicy;
use super::dispatch::Policy;
use crate::policy::config::PolicyKind;
use crate::consistency::StudentSamplingConfig;
use crate::diffusion::SamplerKind;

/// One named inference setting.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sampling {
    /// DDPM or DDIM with this many steps, or the configured count where `None` (diffusion
    /// policies).
    Diffusion(SamplerKind, Option<usize>),
    /// Consistency Policy with 1 or 3 student evaluations (`cm-N`, or `cms-N` with
    /// `scaled_initial_noise`: the initial sample scaled to σ_max, N(0, σ_max²·I), as consistency
    /// models sample, instead of the reference's N(0, I)).
    Consistency { steps: usize, scaled_initial_noise: bool },
    /// The EDM teacher's Heun sampler over its σ grid.
    Heun,
    /// Whatever the checkpoint's config says.
    Default,
}

impl Sampling {
    /// Parses one name of the [module table](self), or `default`.
    pub fn parse(item: &str) -> anyhow::Result<Self> {
        let item = item.trim();
        match item {
            "heun" => return Ok(Self::Heun),
            "default" | "-" => return Ok(Self::Default),
            "ddpm" => return Ok(Self::Diffusion(SamplerKind::Ddpm, None)),
            "ddim" => return Ok(Self::Diffusion(SamplerKind::Ddim, None)),
            _ => {}
        }
        let (kind, steps) = item
            .split_once('-')
            .with_context(|| format!("sampler `{item}`: expected ddpm[-N], ddim[-N], cm-1, cm-3, cms-1, cms-3, heun or default"))?;
        let steps: usize = steps.parse().with_context(|| format!("sampler `{item}`: `{steps}` is not a step count"))?;
        anyhow::ensure!(steps >= 1, "sampler `{item}`: needs at least one step");
        Ok(match kind {
            "ddpm" => Self::Diffusion(SamplerKind::Ddpm, Some(steps)),
            "ddim" => Self::Diffusion(SamplerKind::Ddim, Some(steps)),
            "cm" | "cms" => {
                anyhow::ensure!(steps == 1 || steps == 3, "sampler `{item}`: the consistency policy samples in 1 or 3 steps");
                Self::Consistency { steps, scaled_initial_noise: kind == "cms" }
            }
            other => anyhow::bail!("sampler `{item}`: `{other}` is not ddpm, ddim, cm or cms"),
        })
    }

    /// Parses a comma-separated list, e.g. `ddpm-100,ddim-16,cm-1`.
    pub fn parse_list(list: &str) -> anyhow::Result<Vec<Self>> {
        list.split(',').filter(|s| !s.trim().is_empty()).map(Self::parse).collect()
    }

    /// The name [`parse`](Self::parse) reads back.
    pub fn name(&self) -> String {
        match self {
            Self::Diffusion(SamplerKind::Ddpm, Some(n)) => format!("ddpm-{n}"),
            Self::Diffusion(SamplerKind::Ddim, Some(n)) => format!("ddim-{n}"),
            Self::Diffusion(SamplerKind::Ddpm, None) => "ddpm".into(),
            Self::Diffusion(SamplerKind::Ddim, None) => "ddim".into(),
            Self::Consistency { steps: n, scaled_initial_noise: false } => format!("cm-{n}"),
            Self::Consistency { steps: n, scaled_initial_noise: true } => format!("cms-{n}"),
            Self::Heun => "heun".into(),
            Self::Default => "default".into(),
        }
    }

    /// Whether a policy of `kind` can run this setting.
    pub fn applies_to(&self, kind: PolicyKind) -> bool {
        match self {
            Self::Diffusion(..) => kind == PolicyKind::Diffusion,
            Self::Consistency { .. } => kind == PolicyKind::Consistency,
            Self::Heun => kind == PolicyKind::Edm,
            Self::Default => true,
        }
    }

    /// The settings of `list` that apply to `kind`, or `[Default]` where none does.
    pub fn for_kind(list: &[Self], kind: PolicyKind) -> Vec<Self> {
        let mine: Vec<Self> = list.iter().copied().filter(|s| s.applies_to(kind)).collect();
        if mine.is_empty() {
            vec![Self::Default]
        } else {
            mine
        }
    }
}

impl Policy {
    /// Switches the policy to `s` (its scheduler or its consistency chain; the policy's config
    /// follows) and returns the `num_inference_steps` to pass to
    /// [`predict_action`](Policy::predict_action) (0: the configured count).
    ///
    /// # Errors
    /// A setting that does not apply to this policy's kind.
    pub fn apply_sampling(&mut self, s: &Sampling, configured_steps: usize) -> anyhow::Result<usize> {
        anyhow::ensure!(s.applies_to(self.kind()), "sampler `{}` does not apply to a {} policy", s.name(), self.kind().name());
        match s {
            Sampling::Diffusion(kind, steps) => {
                let mut sc = self.cfg.scheduler.clone();
                sc.sampler = *kind;
                self.set_scheduler(&sc)?;
                Ok(steps.unwrap_or(configured_steps))
            }
            Sampling::Consistency { steps, scaled_initial_noise: scaled } => {
                let sampling = student_sampling(*steps);
                let kind = self.kind();
                let p = self
                    .downcast_mut::<ConsistencyPolicy>()
                    .ok_or_else(|| anyhow::anyhow!("internal: a consistency setting on a {} policy", kind.name()))?;
                p.set_sampling(&sampling)?;
                p.set_initial_noise_scaling(*scaled)?;
                let mut c = self.cfg.consistency.clone().unwrap_or_default();
                if let Some(n) = &mut self.native {
                    set_native_student_sampling(n, &sampling, *scaled)?;
                }
                c.sampling = sampling;
                c.karras.scale_initial_noise = *scaled;
                self.cfg.consistency = Some(c);
                Ok(*steps)
            }
            Sampling::Heun => Ok(0),
            Sampling::Default => Ok(configured_steps),
        }
    }
}

/// The consistency student's sampling for a `cm-N` setting: 1 step, or the reference's 3-step chain.
pub fn student_sampling(steps: usize) -> StudentSamplingConfig {
    if steps == 1 {
        StudentSamplingConfig::default()
    } else {
        StudentSamplingConfig::three_step()
    }
}

/// Gives a native student the tensor policy's sampling table, through its TOML form (the runtime
/// has its own copy of the type, having no dependency on this crate).
pub fn set_native_student_sampling(native: &mut diffpolicy_runtime::NativePolicy, sampling: &StudentSamplingConfig, scaled_initial_noise: bool) -> anyhow::Result<()> {
    let table: diffpolicy_runtime::consistency::SamplingConfig = toml::Value::try_from(sampling)?.try_into()?;
    native.set_student_sampling(&table, scaled_initial_noise)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_are_refused() {
        for name in ["ddpm-100", "ddim-16", "ddpm", "ddim", "cm-1", "cm-3", "cms-1", "cms-3", "heun", "default"] {
            assert_eq!(Sampling::parse(name).unwrap().name(), name);
        }
        for bad in ["ddpm-", "ddim-0", "ddim-x", "cm-2", "euler-5", ""] {
            assert!(Sampling::parse(bad).is_err(), "{bad}");
        }
        let list = Sampling::parse_list("ddpm-100, ddim-8,cm-1,heun").unwrap();
        assert_eq!(list.len(), 4);
        assert_eq!(Sampling::for_kind(&list, PolicyKind::Diffusion).len(), 2);
        assert_eq!(Sampling::for_kind(&list, PolicyKind::Consistency), vec![Sampling::Consistency { steps: 1, scaled_initial_noise: false }]);
        assert_eq!(Sampling::for_kind(&list, PolicyKind::Edm), vec![Sampling::Heun]);
        assert_eq!(Sampling::for_kind(&list, PolicyKind::BcMse), vec![Sampling::Default]);
    }
}
