//! Sinusoidal diffusion-step embedding (Vaswani et al. 2017; Ho et al. 2020), as in Diffusion
//! Policy (Chi et al. 2023), `SinusoidalPosEmb`.
//!
//! For an embedding of width d (even), with h = d/2:
//!   fᵢ = exp(−i · ln(10000) / (h − 1)),  i = 0 … h−1,
//!   emb(t) = [sin(t·f₀), …, sin(t·f_{h−1}), cos(t·f₀), …, cos(t·f_{h−1})]   (**sin first**).
//! Computed in float32 like PyTorch's default dtype: the timestep is cast to float32 first.
use super::NnError;
use tch::{Device, Kind, Tensor};

/// Broadcasts a diffusion timestep to the batch, as the reference networks' `forward` does: a 0-d
/// or (1,) tensor is expanded to (B,); a (B,) tensor is kept. The result is on `device`.
pub(crate) fn broadcast_timestep(timestep: &Tensor, b: i64, device: Device) -> Result<Tensor, NnError> {
    let bad = || NnError::Shape { name: "timestep", expected: format!("(B,) = ({b},), (1,) or 0-d"), got: timestep.size() };
    let ts = match timestep.dim() {
        0 => timestep.f_reshape([1])?,
        1 => timestep.shallow_clone(),
        _ => return Err(bad()),
    };
    let n = ts.size()[0];
    if n != b && n != 1 {
        return Err(bad());
    }
    Ok(ts.f_to_device(device)?.f_expand([b], false)?)
}

/// The parameter-free sinusoidal embedding of a (B,) timestep vector.
#[derive(Debug)]
pub struct SinusoidalPosEmb {
    dim: i64,
    /// (h,) frequencies on the module's device.
    freqs: Tensor,
}

impl SinusoidalPosEmb {
    /// An embedding of width `dim` (even and ≥ 4, so that h − 1 > 0) with frequencies on `device`.
    pub fn new(dim: i64, device: Device) -> Result<Self, NnError> {
        if dim < 4 || dim % 2 != 0 {
            return Err(NnError::Config(format!("sinusoidal embedding dim must be even and >= 4, got {dim}")));
        }
        let half = dim / 2;
        let scale = (10000f64).ln() / (half - 1) as f64;
        // PyTorch: exp(arange(h) * -scale) in float32.
        let freqs = Tensor::f_arange(half, (Kind::Float, device))?.f_mul_scalar(-scale)?.f_exp()?;
        Ok(Self { dim, freqs })
    }

    /// The embedding width d.
    pub fn dim(&self) -> i64 {
        self.dim
    }

    /// # Shapes
    /// timesteps (B,) of any real or integer dtype → (B, d) float32, `[sin | cos]`.
    pub fn forward(&self, timesteps: &Tensor) -> Result<Tensor, NnError> {
        super::check_rank(timesteps, "timestep", 1, "(B,)")?;
        let t = timesteps.f_to_kind(Kind::Float)?.f_unsqueeze(1)?;
        let freqs = if self.freqs.device() == t.device() { self.freqs.shallow_clone() } else { self.freqs.f_to_device(t.device())? };
        let arg = t.f_mul(&freqs.f_unsqueeze(0)?)?;
        Ok(Tensor::f_cat(&[arg.f_sin()?, arg.f_cos()?], -1)?)
    }
}
