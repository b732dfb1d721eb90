//! The normalization statistics: the processor pipelines' safetensors (current layout) or the
//! buffers inside model.safetensors (before LeRobot PR #1452), with LeRobot's eps rules.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;
use tch::{Device, Kind, Tensor};

use crate::InteropError;

use super::*;

/// One feature's statistics and mode.
#[derive(Debug)]
pub(super) struct FeatureNorm {
    mode: NormMode,
    stats: BTreeMap<&'static str, Tensor>,
}

/// How eps enters the formulas.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EpsRule {
    /// lerobot ≥ 0.4 processors: MIN_MAX d = max − min, replaced by eps where it is 0 (both
    /// ways); MEAN_STD divides by std + eps.
    Processor(f64),
    /// The older `Normalize`/`Unnormalize` modules: + 1e-8 on both denominators when
    /// normalizing, no eps when unnormalizing.
    Legacy,
}

/// LeRobot's normalizer (or unnormalizer) for a set of features.
#[derive(Debug)]
pub struct LeRobotNormalizer {
    features: BTreeMap<String, FeatureNorm>,
    rule: EpsRule,
}

impl LeRobotNormalizer {
    /// A normalizer for `features` (key → mode) from flat `{key}.{stat}` tensors; each feature
    /// that is not IDENTITY needs its statistics (`mean`/`std` or `min`/`max`).
    pub fn new(features: &[(String, NormMode)], stats: &BTreeMap<String, Tensor>, rule: EpsRule, path: &Path) -> Result<Self, InteropError> {
        let mut out = BTreeMap::new();
        for (key, mode) in features {
            let names: &[&'static str] = match mode {
                NormMode::MeanStd => &["mean", "std"],
                NormMode::MinMax => &["min", "max"],
                NormMode::Identity => &[],
            };
            let mut s = BTreeMap::new();
            for &n in names {
                let full = format!("{key}.{n}");
                let t = stats
                    .get(&full)
                    .ok_or_else(|| InteropError::Format { path: path.to_path_buf(), msg: format!("missing normalization statistic `{full}`") })?;
                let t = t.f_to_kind(Kind::Float)?;
                if !bool::try_from(t.f_isfinite()?.f_all()?)? {
                    return Err(InteropError::Format {
                        path: path.to_path_buf(),
                        msg: format!("normalization statistic `{full}` is not finite (was the policy saved without dataset stats?)"),
                    });
                }
                s.insert(n, t);
            }
            out.insert(key.clone(), FeatureNorm { mode: *mode, stats: s });
        }
        Ok(Self { features: out, rule })
    }

    /// The features this normalizer handles.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.features.keys().map(String::as_str)
    }

    fn get(&self, key: &str) -> Result<&FeatureNorm, InteropError> {
        self.features.get(key).ok_or_else(|| InteropError::Input { key: key.to_string(), msg: "no normalization statistics for this feature".into() })
    }

    fn stat(f: &FeatureNorm, name: &str, device: Device) -> Result<Tensor, InteropError> {
        let t = f.stats.get(name).ok_or_else(|| InteropError::Input { key: name.into(), msg: "missing statistic".into() })?;
        Ok(t.f_to_device(device)?)
    }

    fn min_max_denominator(&self, f: &FeatureNorm, device: Device, normalizing: bool) -> Result<(Tensor, Tensor), InteropError> {
        let (min, max) = (Self::stat(f, "min", device)?, Self::stat(f, "max", device)?);
        let range = max.f_sub(&min)?;
        let d = match self.rule {
            EpsRule::Processor(eps) => range.f_where_scalarother(&range.f_ne(0.0)?, eps)?,
            EpsRule::Legacy if normalizing => range.f_add_scalar(1e-8)?,
            EpsRule::Legacy => range,
        };
        Ok((min, d))
    }

    /// Normalizes feature `key`; the statistics broadcast over the leading axes.
    ///
    /// # Shapes
    /// (…, *feature shape) → the same.
    pub fn normalize(&self, key: &str, x: &Tensor) -> Result<Tensor, InteropError> {
        let f = self.get(key)?;
        let dev = x.device();
        Ok(match f.mode {
            NormMode::Identity => x.shallow_clone(),
            NormMode::MinMax => {
                let (min, d) = self.min_max_denominator(f, dev, true)?;
                match self.rule {
                    EpsRule::Processor(_) => x.f_sub(&min)?.f_mul_scalar(2.0)?.f_div(&d)?.f_sub_scalar(1.0)?,
                    EpsRule::Legacy => x.f_sub(&min)?.f_div(&d)?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?,
                }
            }
            NormMode::MeanStd => {
                let eps = match self.rule {
                    EpsRule::Processor(e) => e,
                    EpsRule::Legacy => 1e-8,
                };
                x.f_sub(&Self::stat(f, "mean", dev)?)?.f_div(&Self::stat(f, "std", dev)?.f_add_scalar(eps)?)?
            }
        })
    }

    /// The normalization of feature `key` as the per-element affine map x̂ = x·scale + offset it
    /// is, for engines that take that form (the native runtime); None for IDENTITY. MIN_MAX:
    /// scale = 2/d, offset = −min·scale − 1 (d as [`Self::normalize`] takes it); MEAN_STD:
    /// scale = 1/(std + eps), offset = −mean·scale. Computed in f64, returned as f32 with the
    /// statistics' shape. Its inverse differs from [`Self::unnormalize`] by the eps terms only
    /// (LeRobot unnormalizes without eps where d ≠ 0: a relative 1e-8 of the range).
    pub fn affine(&self, key: &str) -> Result<Option<(Tensor, Tensor)>, InteropError> {
        let f = self.get(key)?;
        let cpu = Device::Cpu;
        let f64_of = |t: Tensor| t.f_to_kind(Kind::Double);
        let (scale, offset) = match f.mode {
            NormMode::Identity => return Ok(None),
            NormMode::MinMax => {
                let (min, d) = self.min_max_denominator(f, cpu, true)?;
                let scale = f64_of(d)?.f_reciprocal()?.f_mul_scalar(2.0)?;
                let offset = f64_of(min)?.f_mul(&scale)?.f_neg()?.f_sub_scalar(1.0)?;
                (scale, offset)
            }
            NormMode::MeanStd => {
                let eps = match self.rule {
                    EpsRule::Processor(e) => e,
                    EpsRule::Legacy => 1e-8,
                };
                let scale = f64_of(Self::stat(f, "std", cpu)?)?.f_add_scalar(eps)?.f_reciprocal()?;
                let offset = f64_of(Self::stat(f, "mean", cpu)?)?.f_mul(&scale)?.f_neg()?;
                (scale, offset)
            }
        };
        Ok(Some((scale.f_to_kind(Kind::Float)?, offset.f_to_kind(Kind::Float)?)))
    }

    /// The inverse map, for the policy's outputs.
    ///
    /// # Shapes
    /// (…, *feature shape) → the same.
    pub fn unnormalize(&self, key: &str, x: &Tensor) -> Result<Tensor, InteropError> {
        let f = self.get(key)?;
        let dev = x.device();
        Ok(match f.mode {
            NormMode::Identity => x.shallow_clone(),
            NormMode::MinMax => {
                let (min, d) = self.min_max_denominator(f, dev, false)?;
                x.f_add_scalar(1.0)?.f_div_scalar(2.0)?.f_mul(&d)?.f_add(&min)?
            }
            NormMode::MeanStd => x.f_mul(&Self::stat(f, "std", dev)?)?.f_add(&Self::stat(f, "mean", dev)?)?,
        })
    }
}

/// A processor pipeline's step of the given registry name: its `config` and stats file.
pub(super) struct ProcessorStep {
    pub(super) eps: f64,
    pub(super) norm_map: Option<BTreeMap<FeatureType, NormMode>>,
    /// The feature keys the step handles (`config.features`); others pass through unchanged.
    pub(super) features: Option<Vec<String>>,
    pub(super) state_file: PathBuf,
    pub(super) rename_map: BTreeMap<String, String>,
}

/// Reads `dir/{pipeline}.json` and its step `registry` (`normalizer_processor` or
/// `unnormalizer_processor`). Without the JSON, looks for `{pipeline}_step_*_{registry}.safetensors`.
pub(super) fn read_processor(dir: &Path, pipeline: &str, registry: &str) -> Result<Option<ProcessorStep>, InteropError> {
    let json_path = dir.join(format!("{pipeline}.json"));
    let format = |msg: String| InteropError::Format { path: json_path.clone(), msg };
    if !json_path.exists() {
        let suffix = format!("_{registry}.safetensors");
        let prefix = format!("{pipeline}_step_");
        let found = std::fs::read_dir(dir)
            .map_err(|source| InteropError::Io(crate::atomic::FileError { op: "list", path: dir.to_path_buf(), source }))?
            .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
            .find(|n| n.starts_with(&prefix) && n.ends_with(&suffix));
        return Ok(found.map(|n| ProcessorStep { eps: 1e-8, norm_map: None, features: None, state_file: dir.join(n), rename_map: BTreeMap::new() }));
    }
    let text = crate::atomic::read_to_string(&json_path)?;
    let v: Value = serde_json::from_str(&text).map_err(|e| format(format!("not valid JSON: {e}")))?;
    let steps = v.get("steps").and_then(Value::as_array).ok_or_else(|| format("no `steps` list".into()))?;
    let mut rename_map = BTreeMap::new();
    let mut found = None;
    for (i, step) in steps.iter().enumerate() {
        let name = step.get("registry_name").and_then(Value::as_str).unwrap_or("");
        let cfg = step.get("config").cloned().unwrap_or(Value::Null);
        match name {
            "to_batch_processor" | "device_processor" => {}
            "rename_observations_processor" => {
                rename_map = serde_json::from_value(cfg.get("rename_map").cloned().unwrap_or(Value::Null)).unwrap_or_default();
            }
            n if n == registry => {
                let unsupported = |field: &str, reason: String| InteropError::Unsupported {
                    path: json_path.clone(),
                    field: format!("steps[{i}].config.{field}"),
                    reason,
                };
                if let Some(k) = cfg
                    .as_object()
                    .into_iter()
                    .flatten()
                    .map(|(k, _)| k)
                    .find(|k| !["eps", "features", "norm_map", "normalize_observation_keys"].contains(&k.as_str()))
                {
                    return Err(unsupported(k, "unknown normalizer setting".into()));
                }
                if cfg.get("normalize_observation_keys").is_some_and(|v| !v.is_null()) {
                    return Err(unsupported("normalize_observation_keys", "only null (normalize every observation feature) is supported".into()));
                }
                let eps = cfg.get("eps").and_then(Value::as_f64).unwrap_or(1e-8);
                let features = cfg.get("features").and_then(Value::as_object).map(|m| m.keys().cloned().collect());
                let norm_map = match cfg.get("norm_map").and_then(Value::as_object) {
                    None => None,
                    Some(m) => Some(
                        m.iter()
                            .map(|(k, v)| match (FeatureType::parse(k), v.as_str().and_then(NormMode::parse)) {
                                (Some(t), Some(m)) => Ok((t, m)),
                                _ => Err(unsupported(&format!("norm_map.{k}"), format!("{v} is not supported"))),
                            })
                            .collect::<Result<BTreeMap<_, _>, _>>()?,
                    ),
                };
                let file =
                    step.get("state_file").and_then(Value::as_str).ok_or_else(|| format(format!("step {i} ({registry}) has no state_file")))?;
                found = Some(ProcessorStep { eps, norm_map, features, state_file: dir.join(file), rename_map: BTreeMap::new() });
            }
            other => {
                return Err(InteropError::Unsupported {
                    path: json_path.clone(),
                    field: format!("steps[{i}].registry_name"),
                    reason: format!("processor step {other:?} is not supported"),
                })
            }
        }
    }
    if let Some(s) = found.as_mut() {
        s.rename_map = rename_map;
    }
    Ok(found)
}
