//! The exported U-Net on [tract](https://github.com/sonos/tract), a pure-Rust ONNX engine: the
//! third f32 engine of the benchmark (beside libtorch and the runtime's own kernels), run on the
//! very graph [`crate::model_proto`] writes, with the batch and horizon fixed so that tract can
//! optimize the plan for them.
use prost::Message;
use tract_onnx::prelude::*;

use diffpolicy_runtime::checkpoint::Checkpoint;

use crate::{ExportError, Result};

/// A runnable plan of the network for one (batch, horizon).
pub struct TractUnet {
    plan: std::sync::Arc<TypedRunnableModel>,
    b: usize,
    horizon: usize,
    action_dim: usize,
    cond_dim: usize,
    stop_time: bool,
}

fn tract_err(e: impl std::fmt::Display) -> ExportError {
    ExportError::Tract(e.to_string())
}

impl TractUnet {
    /// Exports the checkpoint's network in memory and plans it in tract for batch `b`.
    pub fn new(mut ck: Checkpoint, b: usize) -> Result<Self> {
        if ck.transformer.is_some() {
            return Err(ExportError::Tract("the benchmark plans the U-Net; the transformer's graph is tested in onnxruntime".into()));
        }
        if ck.image.is_some() {
            return Err(ExportError::Tract("the benchmark plans the U-Net with a `global_cond` input; a camera policy's graph takes frames".into()));
        }
        let (horizon, action_dim, cond_dim, stop_time) = (ck.horizon, ck.action_dim, ck.unet.global_cond_dim.unwrap_or(0), ck.unet.stop_time_cond);
        let bytes = crate::model_proto(&mut ck)?.encode_to_vec();
        let mut model = tract_onnx::onnx().model_for_read(&mut bytes.as_slice()).map_err(tract_err)?;
        model = model.with_input_fact(0, f32::fact([b, horizon, action_dim]).into()).map_err(tract_err)?;
        model = model.with_input_fact(1, f32::fact([b]).into()).map_err(tract_err)?;
        let mut next = 2;
        if cond_dim > 0 {
            model = model.with_input_fact(next, f32::fact([b, cond_dim]).into()).map_err(tract_err)?;
            next += 1;
        }
        if stop_time {
            model = model.with_input_fact(next, f32::fact([b]).into()).map_err(tract_err)?;
        }
        let plan = model.into_optimized().map_err(tract_err)?.into_runnable().map_err(tract_err)?;
        Ok(Self { plan, b, horizon, action_dim, cond_dim, stop_time })
    }

    /// One network call.
    ///
    /// # Shapes
    /// x (B, T, D_a) row-major, t (B,), s (B,) for the student, cond (B, T_o·D_o) → (B, T, D_a).
    pub fn forward(&self, x: &[f32], t: &[f32], s: Option<&[f32]>, cond: &[f32]) -> Result<Vec<f32>> {
        let b = self.b;
        let shaped = |v: &[f32], shape: &[usize]| Tensor::from_shape(shape, v).map_err(tract_err);
        let mut inputs: TVec<TValue> = tvec![shaped(x, &[b, self.horizon, self.action_dim])?.into(), shaped(t, &[b])?.into()];
        if self.cond_dim > 0 {
            inputs.push(shaped(cond, &[b, self.cond_dim])?.into());
        }
        match (self.stop_time, s) {
            (true, Some(s)) => inputs.push(shaped(s, &[b])?.into()),
            (false, None) => {}
            _ => return Err(ExportError::Tract("the stop time is given exactly for a stop-time network".into())),
        }
        let out = self.plan.run(inputs).map_err(tract_err)?;
        let y = out[0].to_plain_array_view::<f32>().map_err(tract_err)?;
        Ok(y.iter().copied().collect())
    }
}
