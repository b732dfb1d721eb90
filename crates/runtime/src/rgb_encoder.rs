//! The image encoder of visuomotor Diffusion Policy (Chi et al., RSS 2023) at inference, as
//! LeRobot's `DiffusionRgbEncoder`: centre crop → ResNet-18 ([`crate::resnet`]) →
//! SpatialSoftmax → Linear → ReLU; and the cameras' part of the policy's condition.
//!
//! - Crop: torchvision's `CenterCrop` to (h, w): top = round((H − h)/2), left = round((W − w)/2),
//!   ties to even (Python's `round`); evaluation never crops at random.
//! - SpatialSoftmax (Levine et al., JMLR 2016) with K keypoints: a 1×1 conv (`pool.nets`) to K
//!   channels, a softmax over the H'·W' positions of each, and the expected position under it,
//!   Σ_p a_k[p]·pos_grid[p] with the stored `pool.pos_grid` (H'·W', 2) → [x₀, y₀, x₁, y₁, …];
//! - `out`: Linear(2K, 2K), then ReLU.
//!
//! For images x ∈ [0, 1] of shape (B, T_o, N, C, H, W), the encoder sees 2x − 1 (our policies'
//! fixed image range normalizer), or x·scale_c + offset_c per channel c where the checkpoint
//! holds a camera field `normalizer.params_dict.<camera>.{scale, offset}` of shape (C,) (LeRobot's
//! MEAN_STD (x − mean)/(std + eps) and MIN_MAX image modes are both of that form), all B·T_o·N
//! frames in one call (or camera i's frames through encoder i with
//! `separate_encoder_per_camera`), and each step's condition is `[state ‖ features]`, or
//! `[features ‖ state]` with `images_first`, flattened over the steps.
use serde::Deserialize;

use crate::conv2d::{Conv2d, Maps};
use crate::error::{Result, RuntimeError};
use crate::kernels::gemm::Exec;
use crate::layers::{Linear, PackOptions};
use crate::normalizer::FieldNormalizer;
use crate::resnet::{ResNet18, ResNetNorm};
use crate::weights::Weights;

fn default_image_shape() -> [usize; 3] {
    [3, 96, 96]
}
fn default_crop() -> Option<[usize; 2]> {
    Some([84, 84])
}
fn default_true() -> bool {
    true
}
fn default_keypoints() -> usize {
    32
}
fn default_cameras() -> Vec<String> {
    vec!["image".into()]
}

/// `[policy.image.encoder]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RgbEncoderConfig {
    #[serde(default = "default_image_shape")]
    pub image_shape: [usize; 3],
    #[serde(default = "default_crop")]
    pub crop_shape: Option<[usize; 2]>,
    /// Training only: evaluation crops the centre.
    #[serde(default = "default_true")]
    pub crop_is_random: bool,
    #[serde(default)]
    pub norm: ResNetNorm,
    #[serde(default = "default_keypoints")]
    pub spatial_softmax_num_keypoints: usize,
}

impl Default for RgbEncoderConfig {
    fn default() -> Self {
        Self { image_shape: default_image_shape(), crop_shape: default_crop(), crop_is_random: true, norm: ResNetNorm::default(), spatial_softmax_num_keypoints: 32 }
    }
}

/// `[policy.image]`: the fields inference reads; the training-only ones are accepted and unused.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageConfig {
    #[serde(default = "default_cameras")]
    pub cameras: Vec<String>,
    #[serde(default)]
    pub encoder: RgbEncoderConfig,
    #[serde(default)]
    pub separate_encoder_per_camera: bool,
    #[serde(default)]
    pub images_first: bool,
    /// Training's colour jitter: not applied at inference.
    #[serde(default)]
    pub color_jitter: Option<toml::Value>,
    /// Training's starting backbone: the checkpoint holds the trained one.
    #[serde(default)]
    pub pretrained_backbone: String,
}

impl ImageConfig {
    /// Features per observation step, N·2K.
    pub fn feature_dim(&self) -> usize {
        self.cameras.len() * 2 * self.encoder.spatial_softmax_num_keypoints
    }

    /// Refuses what cannot be built, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, message: String| Err(RuntimeError::Config { key: format!("policy.image.{key}"), message });
        if self.cameras.is_empty() {
            return bad("cameras", "must name at least one camera".into());
        }
        let [c, h, w] = self.encoder.image_shape;
        if c == 0 || h == 0 || w == 0 {
            return bad("encoder.image_shape", format!("must be positive, got {:?}", self.encoder.image_shape));
        }
        if let Some([ch, cw]) = self.encoder.crop_shape {
            if ch == 0 || cw == 0 || ch > h || cw > w {
                return bad("encoder.crop_shape", format!("{:?} must be positive and fit in the {h}x{w} image", [ch, cw]));
            }
        }
        if self.encoder.spatial_softmax_num_keypoints == 0 {
            return bad("encoder.spatial_softmax_num_keypoints", "must be positive".into());
        }
        Ok(())
    }
}

/// One `DiffusionRgbEncoder`.
#[derive(Debug)]
struct RgbEncoder {
    backbone: ResNet18,
    nets: Conv2d,
    /// (H'·W', 2).
    pos_grid: Vec<f32>,
    out: Linear,
    k: usize,
}

impl RgbEncoder {
    fn load(ws: &mut Weights, p: &str, cfg: &RgbEncoderConfig, opt: PackOptions) -> Result<Self> {
        let [c, h, w] = cfg.image_shape;
        let (ch, cw) = cfg.crop_shape.map_or((h, w), |[a, b]| (a, b));
        let (fh, fw) = (ResNet18::output_side(ch), ResNet18::output_side(cw));
        let k = cfg.spatial_softmax_num_keypoints;
        Ok(Self {
            backbone: ResNet18::load(ws, &format!("{p}.backbone"), c, cfg.norm, opt)?,
            nets: Conv2d::load(ws, &format!("{p}.pool.nets"), ResNet18::OUT_CHANNELS, k, 1, 1, 0, true, opt)?,
            pos_grid: ws.take(&format!("{p}.pool.pos_grid"), &[fh * fw, 2])?,
            out: Linear::load(ws, &format!("{p}.out"), 2 * k, 2 * k, opt)?,
            k,
        })
    }

    /// # Shapes
    /// cropped, normalized images (C, N, h, w) → features (N, 2K) row-major.
    fn forward(&self, x: &Maps, exec: &Exec) -> Vec<f32> {
        let f = self.nets.forward(&self.backbone.forward(x, exec), exec);
        let n = f.seq.b;
        let mut kp = vec![0.0f32; n * 2 * self.k];
        for ki in 0..self.k {
            for ni in 0..n {
                let logits = f.plane(ki, ni);
                let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let (mut z, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
                for (l, g) in logits.iter().zip(self.pos_grid.chunks_exact(2)) {
                    let e = (l - m).exp();
                    z += e;
                    sx += e * g[0];
                    sy += e * g[1];
                }
                kp[ni * 2 * self.k + 2 * ki] = sx / z;
                kp[ni * 2 * self.k + 2 * ki + 1] = sy / z;
            }
        }
        let mut y = self.out.forward(&kp, n, exec);
        y.iter_mut().for_each(|v| *v = v.max(0.0));
        y
    }
}

/// torchvision's centre-crop offset: round((size − crop)/2), ties to even.
fn centre_offset(size: usize, crop: usize) -> usize {
    ((size - crop) as f64 / 2.0).round_ties_even() as usize
}

/// The cameras' encoders of a visuomotor policy.
#[derive(Debug)]
pub struct ImageEncoder {
    cfg: ImageConfig,
    encoders: Vec<RgbEncoder>,
    /// Each camera's per-channel normalizer, or None for 2x − 1.
    norms: Vec<Option<FieldNormalizer>>,
}

impl ImageEncoder {
    /// Loads the encoders under `rgb_encoder` (or `rgb_encoder.{i}` per camera) of the policy's
    /// `obs_encoder.*` weights.
    pub fn load(ws: &mut Weights, cfg: &ImageConfig, opt: PackOptions) -> Result<Self> {
        cfg.validate()?;
        let root = "rgb_encoder";
        let encoders = if cfg.separate_encoder_per_camera {
            (0..cfg.cameras.len()).map(|i| RgbEncoder::load(ws, &format!("{root}.{i}"), &cfg.encoder, opt)).collect::<Result<Vec<_>>>()?
        } else {
            vec![RgbEncoder::load(ws, root, &cfg.encoder, opt)?]
        };
        Ok(Self { cfg: cfg.clone(), encoders, norms: vec![None; cfg.cameras.len()] })
    }

    /// Reads the cameras' per-channel normalizers where the checkpoint's `tensors` hold them
    /// ([`FieldNormalizer::load_channels`]); the others keep 2x − 1.
    pub fn load_normalizers(&mut self, tensors: &Weights) -> Result<()> {
        let c = self.cfg.encoder.image_shape[0];
        self.norms = self.cfg.cameras.iter().map(|cam| FieldNormalizer::load_channels(tensors, cam, c)).collect::<Result<_>>()?;
        Ok(())
    }

    /// Whether some camera has its own normalizer (not 2x − 1).
    pub fn has_camera_normalizers(&self) -> bool {
        self.norms.iter().any(Option::is_some)
    }

    pub fn config(&self) -> &ImageConfig {
        &self.cfg
    }

    /// The values of one call's images: B·T·N·C·H·W.
    pub fn image_len(&self, b: usize, t: usize) -> usize {
        let [c, h, w] = self.cfg.encoder.image_shape;
        b * t * self.cfg.cameras.len() * c * h * w
    }

    /// Crops the centre, normalizes (2x − 1, or the camera's per-channel map) and lays out frames
    /// `frames` (indices into the (B·T·N) frames) as (C, n, h, w).
    fn prepare(&self, images: &[f32], frames: &[usize]) -> Maps {
        let [c, h, w] = self.cfg.encoder.image_shape;
        let (ch, cw) = self.cfg.encoder.crop_shape.map_or((h, w), |[a, b]| (a, b));
        let (top, left) = (centre_offset(h, ch), centre_offset(w, cw));
        let n = self.cfg.cameras.len();
        let mut m = Maps { h: ch, w: cw, seq: crate::tensor::Seq::zeros(c, frames.len(), ch * cw) };
        for (ni, &f) in frames.iter().enumerate() {
            let norm = self.norms.get(f % n).and_then(Option::as_ref);
            for ci in 0..c {
                let (scale, offset) = norm.map_or((2.0, -1.0), |nm| (nm.scale[ci], nm.offset[ci]));
                let src = &images[(f * c + ci) * h * w..][..h * w];
                let dst = &mut m.seq.data[(ci * frames.len() + ni) * ch * cw..][..ch * cw];
                for i in 0..ch {
                    let row = &src[(top + i) * w + left..][..cw];
                    dst[i * cw..(i + 1) * cw].iter_mut().zip(row).for_each(|(d, s)| *d = s * scale + offset);
                }
            }
        }
        m
    }

    /// The global condition of one call.
    ///
    /// # Shapes
    /// state (B, T, D_s) normalized, row-major; images (B, T, N, C, H, W) in [0, 1] →
    /// (B, T·(D_s + N·2K)) row-major.
    pub fn condition(&self, state: &[f32], images: &[f32], b: usize, t: usize, exec: &Exec) -> Result<Vec<f32>> {
        let n = self.cfg.cameras.len();
        if images.len() != self.image_len(b, t) {
            let [c, h, w] = self.cfg.encoder.image_shape;
            return Err(RuntimeError::Input(format!("images: {} values, expected (B={b}, T_o={t}, N={n}, C={c}, H={h}, W={w})", images.len())));
        }
        if let Some(i) = images.iter().position(|v| !v.is_finite()) {
            return Err(RuntimeError::Input(format!("image value {i} is {}", images[i])));
        }
        let ds = state.len() / (b * t).max(1);
        let k2 = 2 * self.cfg.encoder.spatial_softmax_num_keypoints;
        // feats[(frame), 2K] for frame = (b·T + t)·N + camera.
        let mut feats = vec![0.0f32; b * t * n * k2];
        if self.encoders.len() == 1 {
            let all: Vec<usize> = (0..b * t * n).collect();
            feats = self.encoders[0].forward(&self.prepare(images, &all), exec);
        } else {
            for (cam, enc) in self.encoders.iter().enumerate() {
                let frames: Vec<usize> = (0..b * t).map(|bt| bt * n + cam).collect();
                let f = enc.forward(&self.prepare(images, &frames), exec);
                for (i, &fr) in frames.iter().enumerate() {
                    feats[fr * k2..(fr + 1) * k2].copy_from_slice(&f[i * k2..(i + 1) * k2]);
                }
            }
        }
        let step = ds + n * k2;
        let mut cond = Vec::with_capacity(b * t * step);
        for bt in 0..b * t {
            let s = &state[bt * ds..(bt + 1) * ds];
            let f = &feats[bt * n * k2..(bt + 1) * n * k2];
            if self.cfg.images_first {
                cond.extend_from_slice(f);
                cond.extend_from_slice(s);
            } else {
                cond.extend_from_slice(s);
                cond.extend_from_slice(f);
            }
        }
        Ok(cond)
    }
}
