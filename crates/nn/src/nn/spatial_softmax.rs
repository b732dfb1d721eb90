//! Spatial soft-argmax keypoints (Levine et al., "End-to-End Training of Deep Visuomotor
//! Policies", JMLR 2016; Finn et al., "Deep Spatial Autoencoders", ICRA 2016), as LeRobot's
//! `SpatialSoftmax` (a port of robomimic's), the pooling head of Diffusion Policy's image encoder
//! (Chi et al., RSS 2023).
//!
//! For a feature map F (B, C, H, W):
//! - optionally project to K keypoint channels with a 1×1 conv (`nets.{weight,bias}`; without
//!   `num_kp`, K = C and there is no conv);
//! - per keypoint k, a softmax over the H·W positions: a_k = softmax(F_k.flatten()) (temperature 1);
//! - the expected position: (x_k, y_k) = Σ_p a_k[p]·pos_grid[p], where pos_grid (H·W, 2) holds
//!   numpy's `meshgrid(linspace(−1, 1, W), linspace(−1, 1, H))` flattened row-major, x first:
//!   pos_grid[i·W + j] = (−1 + 2j/(W−1), −1 + 2i/(H−1)). It is a buffer (`pos_grid`) in the
//!   state dict, computed in float64 and stored as float32, exactly as LeRobot does.
//! - output (B, K, 2), i.e. [x₀, y₀, x₁, y₁, …] once flattened.
use super::layers::Conv2d;
use super::{check_rank, NnError};
use tch::nn::Path;
use tch::{Kind, Tensor};

/// LeRobot's `SpatialSoftmax`.
#[derive(Debug)]
pub struct SpatialSoftmax {
    /// `nets`: Conv2d(C, K, 1), when keypoints are requested.
    pub nets: Option<Conv2d>,
    /// `pos_grid`: (H·W, 2) float32 buffer.
    pub pos_grid: Tensor,
    in_shape: (i64, i64, i64),
    out_c: i64,
}

/// numpy's `linspace(-1, 1, n)` in float64: start + i·step, the last value set to the stop.
fn linspace_pm1(n: i64) -> Vec<f64> {
    let step = if n > 1 { 2.0 / (n - 1) as f64 } else { 0.0 };
    let mut v: Vec<f64> = (0..n).map(|i| -1.0 + i as f64 * step).collect();
    if n > 1 {
        v[(n - 1) as usize] = 1.0;
    }
    v
}

impl SpatialSoftmax {
    /// Creates the head under `p` for (C, H, W) feature maps, with `num_kp` keypoints (a 1×1 conv)
    /// or none (K = C, no parameters but the grid).
    pub fn new(p: &Path, input_shape: (i64, i64, i64), num_kp: Option<i64>) -> Result<Self, NnError> {
        let (c, h, w) = input_shape;
        if c <= 0 || h <= 0 || w <= 0 {
            return Err(NnError::Config(format!("SpatialSoftmax input shape must be positive, got (C, H, W) = {input_shape:?}")));
        }
        let nets = match num_kp {
            Some(k) => Some(Conv2d::new(&(p / "nets"), c, k, 1, 1, 0, true)?),
            None => None,
        };
        let (xs, ys) = (linspace_pm1(w), linspace_pm1(h));
        let mut grid = Vec::with_capacity(2 * (h * w) as usize);
        for &y in &ys {
            for &x in &xs {
                grid.extend([x as f32, y as f32]);
            }
        }
        let value = Tensor::f_from_slice(&grid)?.f_reshape([h * w, 2])?.f_to_device(p.device())?;
        let pos_grid = p.add("pos_grid", value, false);
        Ok(Self { nets, pos_grid, in_shape: input_shape, out_c: num_kp.unwrap_or(c) })
    }

    /// The number of keypoints K (the output is (B, K, 2)).
    pub fn num_keypoints(&self) -> i64 {
        self.out_c
    }

    /// # Shapes
    /// features (B, C, H, W), with the (C, H, W) the head was built for → keypoints (B, K, 2).
    pub fn forward(&self, features: &Tensor) -> Result<Tensor, NnError> {
        let size = check_rank(features, "features", 4, "(B, C, H, W)")?;
        let (c, h, w) = self.in_shape;
        if size[1..] != [c, h, w] {
            return Err(NnError::Shape { name: "features", expected: format!("(B, {c}, {h}, {w})"), got: size });
        }
        let f = match &self.nets {
            Some(n) => n.forward(features)?,
            None => features.shallow_clone(),
        };
        // (B, K, H, W) → (B·K, H·W) → softmax → (B·K, 2) → (B, K, 2).
        let attention = f.f_reshape([-1, h * w])?.f_softmax(-1, None::<Kind>)?;
        let xy = attention.f_matmul(&self.pos_grid)?;
        Ok(xy.f_reshape([-1, self.out_c, 2])?)
    }
}
