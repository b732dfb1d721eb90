//! diffusion_policy's `LinearNormalizer` (`diffusion_policy/model/common/normalizer.py`), mode
//! `limits`, output range [−1, 1], per named field ("obs", "action", …) over the last dimension.
//!
//! Fitting on data X of shape (N, D) (`_fit(mode='limits', output_min=-1, output_max=1,
//! range_eps=1e-4, fit_offset=True)`), per dimension d:
//! - r_d = max_d − min_d;
//! - usual dims: scale_d = 2 / r_d, offset_d = −1 − scale_d·min_d (so [min, max] ↦ [−1, 1]);
//! - degenerate dims (r_d < 1e-4): r_d is replaced by output_max − output_min = 2, so
//!   scale_d = 1, and offset_d = (output_max + output_min)/2 − min_d = −min_d (the constant
//!   value maps to 0).
//!
//! normalize(x) = x·scale + offset, unnormalize(y) = (y − offset) / scale, broadcast over the
//! last dimension. The statistics min, max, mean and std (unbiased, as `torch.std`) are kept as
//! `input_stats`. They are computed with libtorch on a float32 tensor, as diffusion_policy does;
//! the scale and offset follow in float32. One deviation: with a single sample (N = 1) the
//! std is stored as 0 where torch gives NaN, so that the stats stay serializable.
//!
//! In a checkpoint the values live under diffusion_policy's state-dict keys
//! `normalizer.params_dict.<field>.{scale, offset, input_stats.{min, max, mean, std}}` (1-D
//! float32 of length D), see [`LinearNormalizer::to_named_tensors`].
use std::borrow::Borrow;
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// The state-dict prefix of the normalizer's parameters.
pub const PREFIX: &str = "normalizer.params_dict.";

/// Errors from fitting, applying or loading a normalizer.
#[derive(Debug, thiserror::Error)]
pub enum NormalizerError {
    #[error("cannot fit normalizer field `{field}`: {reason}")]
    Fit { field: String, reason: String },
    #[error("normalizer has no field `{field}` (fields: {known})")]
    UnknownField { field: String, known: String },
    #[error("normalizer field `{field}` has dimension {dim}, but the tensor has shape {shape:?}")]
    Shape { field: String, dim: usize, shape: Vec<i64> },
    #[error("normalizer state: {0}")]
    State(String),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// Per-dimension statistics of the fitted data.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InputStats {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// The affine map of one field: y = x·scale + offset.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FieldNormalizer {
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
    pub input_stats: InputStats,
}

/// Names of the tensors of one field, in `to_named_tensors` order.
const KEYS: [&str; 6] = ["scale", "offset", "input_stats.min", "input_stats.max", "input_stats.mean", "input_stats.std"];

impl FieldNormalizer {
    /// Fits `limits` mode to [−1, 1] with range_eps 1e-4 (diffusion_policy's defaults).
    ///
    /// `data` is row-major (N, D) with D = `dim`.
    pub fn fit_limits(field: &str, data: &[f32], dim: usize) -> Result<Self, NormalizerError> {
        Self::fit_limits_with(field, data, dim, -1.0, 1.0, 1e-4)
    }

    /// Fits `limits` mode to [output_min, output_max]; dims whose range is below `range_eps`
    /// get scale (output_max − output_min)/(output_max − output_min) = 1 and map their value
    /// to the middle of the output range.
    pub fn fit_limits_with(
        field: &str,
        data: &[f32],
        dim: usize,
        output_min: f32,
        output_max: f32,
        range_eps: f32,
    ) -> Result<Self, NormalizerError> {
        let fail = |reason: String| NormalizerError::Fit { field: field.to_string(), reason };
        if dim == 0 {
            return Err(fail("dimension is 0".into()));
        }
        if data.is_empty() {
            return Err(fail("no data".into()));
        }
        if data.len() % dim != 0 {
            return Err(fail(format!("{} values are not a whole number of rows of {dim}", data.len())));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(fail(format!("value #{i} is {}", data[i])));
        }
        if !(output_max > output_min) {
            return Err(fail(format!("output range [{output_min}, {output_max}] is empty")));
        }
        let n = data.len() / dim;
        let x = Tensor::f_from_slice(data)?.f_reshape([n as i64, dim as i64])?;
        let to_vec = |t: Tensor| -> Result<Vec<f32>, NormalizerError> { Ok(Vec::<f32>::try_from(&t)?) };
        let min = to_vec(x.f_amin([0i64].as_slice(), false)?)?;
        let max = to_vec(x.f_amax([0i64].as_slice(), false)?)?;
        let mean = to_vec(x.f_mean_dim([0i64].as_slice(), false, Kind::Float)?)?;
        let std = if n > 1 { to_vec(x.f_std_correction([0i64].as_slice(), 1, false)?)? } else { vec![0.0; dim] };
        let out_range = output_max - output_min;
        let mut scale = Vec::with_capacity(dim);
        let mut offset = Vec::with_capacity(dim);
        for d in 0..dim {
            let range = max[d] - min[d];
            if range < range_eps {
                scale.push(out_range / out_range);
                offset.push((output_max + output_min) / 2.0 - min[d]);
            } else {
                let s = out_range / range;
                scale.push(s);
                offset.push(output_min - s * min[d]);
            }
        }
        Ok(Self { scale, offset, input_stats: InputStats { min, max, mean, std } })
    }

    /// diffusion_policy's `get_image_range_normalizer`: [0, 1] ↦ [−1, 1] (scale 2, offset −1,
    /// D = 1 so it applies to every element).
    pub fn image_range() -> Self {
        Self {
            scale: vec![2.0],
            offset: vec![-1.0],
            input_stats: InputStats { min: vec![0.0], max: vec![1.0], mean: vec![0.5], std: vec![(1.0f64 / 12.0).sqrt() as f32] },
        }
    }

    /// D, the length of the last dimension this field applies to (1 applies to every element).
    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    fn check(&self, field: &str, x: &Tensor) -> Result<(), NormalizerError> {
        let d = self.dim();
        let last = x.size().last().copied();
        if d != 1 && last != Some(d as i64) {
            return Err(NormalizerError::Shape { field: field.to_string(), dim: d, shape: x.size() });
        }
        Ok(())
    }

    fn params(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor), NormalizerError> {
        let x = if x.is_floating_point() { x.shallow_clone() } else { x.f_to_kind(Kind::Float)? };
        let opts = |v: &[f32]| -> Result<Tensor, NormalizerError> {
            Ok(Tensor::f_from_slice(v)?.f_to_kind(x.kind())?.f_to_device(x.device())?)
        };
        Ok((opts(&self.scale)?, opts(&self.offset)?, x))
    }

    /// y = x·scale + offset.
    ///
    /// # Shapes
    /// - `x`: (..., D); returns (..., D).
    pub fn normalize(&self, field: &str, x: &Tensor) -> Result<Tensor, NormalizerError> {
        self.check(field, x)?;
        let (scale, offset, x) = self.params(x)?;
        Ok(x.f_mul(&scale)?.f_add(&offset)?)
    }

    /// x = (y − offset) / scale.
    ///
    /// # Shapes
    /// - `y`: (..., D); returns (..., D).
    pub fn unnormalize(&self, field: &str, y: &Tensor) -> Result<Tensor, NormalizerError> {
        self.check(field, y)?;
        let (scale, offset, y) = self.params(y)?;
        Ok(y.f_sub(&offset)?.f_div(&scale)?)
    }

    fn vectors(&self) -> [&Vec<f32>; 6] {
        let s = &self.input_stats;
        [&self.scale, &self.offset, &s.min, &s.max, &s.mean, &s.std]
    }
}

/// Named affine normalizers, one per field (diffusion_policy's `LinearNormalizer`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct LinearNormalizer {
    pub fields: BTreeMap<String, FieldNormalizer>,
}

impl LinearNormalizer {
    /// An empty normalizer.
    pub fn new() -> Self {
        Self::default()
    }

    /// Fits every `(name, data (N, D) row-major, D)` in `limits` mode.
    ///
    /// ```
    /// use diffpolicy_policy::data::normalizer::LinearNormalizer;
    /// let obs = vec![0.0f32, 5.0, 2.0, 5.0]; // (N=2, D=2); dim 1 is constant
    /// let n = LinearNormalizer::fit_fields(&[("obs", &obs, 2)]).unwrap();
    /// let x = tch::Tensor::from_slice(&obs).reshape([1, 2, 2]);
    /// let y = n.normalize("obs", &x).unwrap();
    /// assert_eq!(y.size(), vec![1, 2, 2]);
    /// assert_eq!(Vec::<f32>::try_from(&y.flatten(0, -1)).unwrap(), vec![-1.0, 0.0, 1.0, 0.0]);
    /// ```
    pub fn fit_fields<D: AsRef<[f32]>>(fields: &[(&str, D, usize)]) -> Result<Self, NormalizerError> {
        let mut out = Self::new();
        for (name, data, dim) in fields {
            out.fit_field(name, data.as_ref(), *dim)?;
        }
        Ok(out)
    }

    /// Fits (or refits) one field in `limits` mode.
    pub fn fit_field(&mut self, name: &str, data: &[f32], dim: usize) -> Result<&FieldNormalizer, NormalizerError> {
        let f = FieldNormalizer::fit_limits(name, data, dim)?;
        self.fields.insert(name.to_string(), f);
        Ok(&self.fields[name])
    }

    /// Adds or replaces a field.
    pub fn insert(&mut self, name: &str, field: FieldNormalizer) {
        self.fields.insert(name.to_string(), field);
    }

    /// A field by name, or an error listing the known ones.
    /// Checks that each `(field, dim)` is present with that dimension (e.g. a checkpoint's
    /// normalizer against the data a policy is built for).
    pub fn check_dims(&self, fields: &[(&str, usize)]) -> Result<(), NormalizerError> {
        for &(name, dim) in fields {
            let f = self.field(name)?;
            if f.dim() != dim {
                return Err(NormalizerError::Shape { field: name.to_string(), dim: f.dim(), shape: vec![dim as i64] });
            }
        }
        Ok(())
    }

    pub fn field(&self, name: &str) -> Result<&FieldNormalizer, NormalizerError> {
        self.fields.get(name).ok_or_else(|| NormalizerError::UnknownField {
            field: name.to_string(),
            known: self.fields.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }

    /// Normalizes `x` with field `name` (see [`FieldNormalizer::normalize`]).
    ///
    /// # Shapes
    /// - `x`: (..., D); returns (..., D).
    pub fn normalize(&self, name: &str, x: &Tensor) -> Result<Tensor, NormalizerError> {
        self.field(name)?.normalize(name, x)
    }

    /// Inverts [`LinearNormalizer::normalize`].
    ///
    /// # Shapes
    /// - `y`: (..., D); returns (..., D).
    pub fn unnormalize(&self, name: &str, y: &Tensor) -> Result<Tensor, NormalizerError> {
        self.field(name)?.unnormalize(name, y)
    }

    /// The parameters under diffusion_policy's state-dict keys
    /// `normalizer.params_dict.<field>.{scale, offset, input_stats.{min,max,mean,std}}`,
    /// 1-D float32 CPU tensors.
    pub fn to_named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(self.fields.len() * KEYS.len());
        for (name, f) in &self.fields {
            for (key, v) in KEYS.iter().zip(f.vectors()) {
                out.push((format!("{PREFIX}{name}.{key}"), Tensor::from_slice(v)));
            }
        }
        out
    }

    /// Reads the fields back from named tensors (a whole state dict may be passed: keys not
    /// starting with `normalizer.params_dict.` are ignored). Every field needs all six tensors,
    /// each 1-D of the same length.
    pub fn from_named_tensors<K, T, I>(named: I) -> Result<Self, NormalizerError>
    where
        K: AsRef<str>,
        T: Borrow<Tensor>,
        I: IntoIterator<Item = (K, T)>,
    {
        let mut parts: BTreeMap<String, BTreeMap<&'static str, Vec<f32>>> = BTreeMap::new();
        for (k, t) in named {
            let Some(rest) = k.as_ref().strip_prefix(PREFIX) else { continue };
            let Some((field, key)) = KEYS.iter().find_map(|key| {
                rest.strip_suffix(key).and_then(|f| f.strip_suffix('.')).filter(|f| !f.is_empty()).map(|f| (f, *key))
            }) else {
                return Err(NormalizerError::State(format!("unexpected key `{}`", k.as_ref())));
            };
            let t: &Tensor = t.borrow();
            if t.dim() != 1 {
                return Err(NormalizerError::State(format!("`{}` has shape {:?}, expected 1-D", k.as_ref(), t.size())));
            }
            let v = Vec::<f32>::try_from(&t.f_to_kind(Kind::Float)?)?;
            parts.entry(field.to_string()).or_default().insert(key, v);
        }
        let mut out = Self::new();
        for (field, mut p) in parts {
            let mut take = |key: &str| {
                p.remove(key).ok_or_else(|| NormalizerError::State(format!("missing `{PREFIX}{field}.{key}`")))
            };
            let f = FieldNormalizer {
                scale: take("scale")?,
                offset: take("offset")?,
                input_stats: InputStats {
                    min: take("input_stats.min")?,
                    max: take("input_stats.max")?,
                    mean: take("input_stats.mean")?,
                    std: take("input_stats.std")?,
                },
            };
            let d = f.dim();
            if d == 0 || f.vectors().iter().any(|v| v.len() != d) {
                return Err(NormalizerError::State(format!(
                    "field `{field}`: tensors have lengths {:?}, expected all equal and > 0",
                    f.vectors().iter().map(|v| v.len()).collect::<Vec<_>>()
                )));
            }
            out.fields.insert(field, f);
        }
        Ok(out)
    }
}
