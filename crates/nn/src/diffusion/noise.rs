//! Injectable sources of Gaussian noise z ~ N(0, I) for the stochastic sampler steps.
//!
//! diffusers draws the step noise with `randn_tensor(model_output.shape, generator=..., dtype=
//! model_output.dtype)`. Here the draw goes through a [`NoiseSource`] instead, so that:
//! - [`TorchNoise`] draws from libtorch's global generator (seed it with `tch::manual_seed`);
//! - [`ReplayNoise`] hands back pre-recorded tensors in order, which replays a reference run
//!   (the `NAME.noise` tensors of the scheduler fixtures) bit for bit.
use std::collections::VecDeque;

use tch::{Device, Kind, Tensor};

use super::DiffusionError;

/// Something that can produce standard-normal noise of a given shape.
pub trait NoiseSource {
    /// A tensor of i.i.d. N(0, 1) values.
    ///
    /// # Shapes
    /// - returns: `shape`, of `kind` on `device`.
    ///
    /// # Errors
    /// When the source cannot produce such a tensor (a replay that is exhausted or whose next
    /// recorded tensor has another shape, or a libtorch error).
    fn randn(&mut self, shape: &[i64], kind: Kind, device: Device) -> Result<Tensor, DiffusionError>;
}

/// Noise from libtorch's global generator (`torch.randn`). Seeding is the caller's business
/// (`tch::manual_seed`).
#[derive(Debug, Default, Clone, Copy)]
pub struct TorchNoise;

impl NoiseSource for TorchNoise {
    fn randn(&mut self, shape: &[i64], kind: Kind, device: Device) -> Result<Tensor, DiffusionError> {
        Ok(Tensor::f_randn(shape, (kind, device))?)
    }
}

/// Pre-recorded noise, returned in order. Each request must match the next tensor's shape; the
/// tensor is cast to the requested kind and moved to the requested device.
#[derive(Debug, Default)]
pub struct ReplayNoise {
    queue: VecDeque<Tensor>,
    consumed: usize,
}

impl ReplayNoise {
    /// Replays `tensors` in order.
    pub fn new(tensors: Vec<Tensor>) -> Self {
        Self { queue: tensors.into(), consumed: 0 }
    }

    /// Replays the slices of `stacked` along its first dimension: `stacked[0]`, `stacked[1]`, …
    ///
    /// # Shapes
    /// - `stacked`: (K, ...) gives K draws of shape (...).
    ///
    /// # Errors
    /// A 0-d tensor.
    pub fn from_stacked(stacked: &Tensor) -> Result<Self, DiffusionError> {
        if stacked.dim() == 0 {
            return Err(DiffusionError::Shape { what: "stacked replay noise", expected: "(K, ...)".into(), got: vec![] });
        }
        let k = stacked.size()[0];
        let tensors = (0..k).map(|i| stacked.f_get(i)).collect::<Result<Vec<_>, _>>()?;
        Ok(Self::new(tensors))
    }

    /// How many tensors have been handed out.
    pub fn consumed(&self) -> usize {
        self.consumed
    }

    /// How many recorded tensors are left.
    pub fn remaining(&self) -> usize {
        self.queue.len()
    }
}

impl NoiseSource for ReplayNoise {
    fn randn(&mut self, shape: &[i64], kind: Kind, device: Device) -> Result<Tensor, DiffusionError> {
        let Some(next) = self.queue.front() else {
            return Err(DiffusionError::NoiseExhausted { consumed: self.consumed, shape: shape.to_vec() });
        };
        if next.size() != shape {
            return Err(DiffusionError::NoiseShape { index: self.consumed, expected: shape.to_vec(), got: next.size() });
        }
        let t = next.f_to_device(device)?.f_to_kind(kind)?;
        self.queue.pop_front();
        self.consumed += 1;
        Ok(t)
    }
}
