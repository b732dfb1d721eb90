//! diffusion_policy's `LinearNormalizer` at inference: per field and dimension d,
//! normalize(x) = x·scale_d + offset_d and unnormalize(y) = (y − offset_d) / scale_d, read from a
//! checkpoint's `normalizer.params_dict.<field>.{scale, offset}` (1-D f32 of the field's width;
//! the fitted statistics beside them are not needed to run). A camera's field, when present, is
//! per channel ((C,), [`FieldNormalizer::load_channels`]).
use crate::error::{Result, RuntimeError};
use crate::weights::Weights;

/// The affine map of one field.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldNormalizer {
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

impl FieldNormalizer {
    /// Reads field `name` of width `dim` from the checkpoint's tensors.
    pub fn load(ws: &Weights, name: &str, dim: usize) -> Result<Self> {
        let get = |key: &str| -> Result<Vec<f32>> {
            let full = format!("normalizer.params_dict.{name}.{key}");
            let shape = ws.shape(&full).ok_or_else(|| RuntimeError::MissingTensor(full.clone()))?;
            if shape != [dim] {
                return Err(RuntimeError::Shape { name: full, expected: vec![dim], got: shape.to_vec() });
            }
            Ok(ws.values(&full).unwrap_or_default())
        };
        let (scale, offset) = (get("scale")?, get("offset")?);
        if let Some(d) = scale.iter().position(|s| !s.is_finite() || *s == 0.0) {
            return Err(RuntimeError::Config { key: format!("normalizer.params_dict.{name}.scale"), message: format!("dimension {d} has scale {}", scale[d]) });
        }
        Ok(Self { scale, offset })
    }

    /// A camera's per-channel map `normalizer.params_dict.<camera>.{scale, offset}`, each (C,),
    /// or None when the checkpoint has neither (the policy's fixed image range, 2x − 1).
    ///
    /// # Errors
    /// Only one of the two, another shape, or a zero or non-finite scale.
    pub fn load_channels(ws: &Weights, camera: &str, channels: usize) -> Result<Option<Self>> {
        let key = |k: &str| format!("normalizer.params_dict.{camera}.{k}");
        match (ws.contains(&key("scale")), ws.contains(&key("offset"))) {
            (false, false) => Ok(None),
            (true, true) => Self::load(ws, camera, channels).map(Some),
            (has_scale, _) => Err(RuntimeError::MissingTensor(key(if has_scale { "offset" } else { "scale" }))),
        }
    }

    /// x·scale + offset over the last dimension, in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.scale.len();
        for (i, v) in x.iter_mut().enumerate() {
            *v = *v * self.scale[i % d] + self.offset[i % d];
        }
    }

    /// (y − offset) / scale over the last dimension, in place.
    pub fn unnormalize(&self, y: &mut [f32]) {
        let d = self.scale.len();
        for (i, v) in y.iter_mut().enumerate() {
            *v = (*v - self.offset[i % d]) / self.scale[i % d];
        }
    }
}
