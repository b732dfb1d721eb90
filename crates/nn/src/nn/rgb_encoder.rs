//! The image encoder of visuomotor Diffusion Policy (Chi et al., RSS 2023), as LeRobot's
//! `DiffusionRgbEncoder` (lerobot's `modeling_diffusion.py`): crop → ResNet-18 → SpatialSoftmax → Linear → ReLU.
//!
//! For an image batch x (N, C, H, W), with K keypoints:
//! - crop to (h, w) = `crop_shape`: in training a random crop when `crop_is_random` (one corner
//!   for the whole batch, i ~ U{0, …, H − h}, j ~ U{0, …, W − w} from libtorch's generator, as
//!   torchvision's `RandomCrop` on a batched tensor), otherwise, and always at evaluation, the
//!   centre crop (torchvision's `CenterCrop`: top = round((H − h)/2), left = round((W − w)/2),
//!   Python's round-half-to-even);
//! - `backbone`: [`ResNet18`] → (N, 512, ⌈h/32⌉, ⌈w/32⌉);
//! - `pool`: [`SpatialSoftmax`] with K keypoints → (N, K, 2), flattened to (N, 2K);
//! - `out`: Linear(2K, 2K), then ReLU → features (N, 2K) (64 for K = 32).
//!
//! Key names are LeRobot's under the encoder's path: `backbone.0.weight`, `backbone.4.0.bn1.*`,
//! `pool.nets.{weight,bias}`, `pool.pos_grid`, `out.{weight,bias}`.
use super::layers::Linear;
use super::resnet::{ResNet18, ResNetNorm};
use super::spatial_softmax::SpatialSoftmax;
use super::{check_rank, NnError};
use serde::{Deserialize, Serialize};
use tch::nn::Path;
use tch::{Device, Kind, Tensor};

/// The encoder's configuration, with LeRobot's `DiffusionConfig` defaults (Push-T images).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RgbEncoderConfig {
    /// (C, H, W) of the images before cropping (default [3, 96, 96]).
    pub image_shape: [i64; 3],
    /// (h, w) of the crop, or none (default [84, 84]).
    pub crop_shape: Option<[i64; 2]>,
    /// Random crop in training (default true); the centre crop is used at evaluation regardless.
    pub crop_is_random: bool,
    /// GroupNorm(C/16, C) (default, LeRobot's `use_group_norm`) or eval-mode BatchNorm.
    pub norm: ResNetNorm,
    /// SpatialSoftmax keypoints K (default 32); the feature width is 2K.
    pub spatial_softmax_num_keypoints: i64,
}

impl Default for RgbEncoderConfig {
    fn default() -> Self {
        Self {
            image_shape: [3, 96, 96],
            crop_shape: Some([84, 84]),
            crop_is_random: true,
            norm: ResNetNorm::GroupNorm,
            spatial_softmax_num_keypoints: 32,
        }
    }
}

impl RgbEncoderConfig {
    /// The same encoder with "no crop" stated as a crop to the whole image: TOML has no null, so
    /// a `crop_shape` of None would be left out of a written config and read back as the default
    /// 84×84. Used wherever a config built in memory (a reference checkpoint's) is written out.
    pub fn with_explicit_crop(&self) -> Self {
        let [_, h, w] = self.image_shape;
        Self { crop_shape: Some(self.crop_shape.unwrap_or([h, w])), ..self.clone() }
    }

    /// The output feature width 2K.
    pub fn feature_dim(&self) -> i64 {
        2 * self.spatial_softmax_num_keypoints
    }

    /// Checks the ranges: positive shapes, a crop no larger than the image, K > 0.
    pub fn validate(&self) -> Result<(), NnError> {
        let [c, h, w] = self.image_shape;
        if c <= 0 || h <= 0 || w <= 0 {
            return Err(NnError::Config(format!("image_shape must be positive (C, H, W), got {:?}", self.image_shape)));
        }
        if let Some([ch, cw]) = self.crop_shape {
            if ch <= 0 || cw <= 0 || ch > h || cw > w {
                return Err(NnError::Config(format!("crop_shape {:?} must be positive and fit in the {h}x{w} image", [ch, cw])));
            }
        }
        if self.spatial_softmax_num_keypoints <= 0 {
            return Err(NnError::Config(format!("spatial_softmax_num_keypoints must be positive, got {}", self.spatial_softmax_num_keypoints)));
        }
        Ok(())
    }
}

/// LeRobot's `DiffusionRgbEncoder`. See the [module docs](self).
#[derive(Debug)]
pub struct RgbEncoder {
    cfg: RgbEncoderConfig,
    /// `backbone`.
    pub backbone: ResNet18,
    /// `pool`.
    pub pool: SpatialSoftmax,
    /// `out`.
    pub out: Linear,
}

/// torchvision's centre-crop offset: round((size − crop)/2), ties to even as Python's `round`.
fn centre_offset(size: i64, crop: i64) -> i64 {
    ((size - crop) as f64 / 2.0).round_ties_even() as i64
}

impl RgbEncoder {
    /// Creates the encoder under `p`.
    pub fn new(p: &Path, cfg: &RgbEncoderConfig) -> Result<Self, NnError> {
        cfg.validate()?;
        let [c, h, w] = cfg.image_shape;
        let (ch, cw) = cfg.crop_shape.map_or((h, w), |[a, b]| (a, b));
        let backbone = ResNet18::new(&(p / "backbone"), c, cfg.norm)?;
        let (fh, fw) = ResNet18::output_hw(ch, cw);
        let k = cfg.spatial_softmax_num_keypoints;
        let pool = SpatialSoftmax::new(&(p / "pool"), (ResNet18::OUT_CHANNELS, fh, fw), Some(k))?;
        let out = Linear::new(&(p / "out"), 2 * k, cfg.feature_dim())?;
        Ok(Self { cfg: cfg.clone(), backbone, pool, out })
    }

    /// The configuration the encoder was built from.
    pub fn config(&self) -> &RgbEncoderConfig {
        &self.cfg
    }

    /// Crops a batch as the encoder does: randomly (one corner per call) when `train` and
    /// `crop_is_random`, else centred. Without a crop shape, returns the batch unchanged.
    ///
    /// # Shapes
    /// (N, C, H, W) with the configured (C, H, W) → (N, C, h, w).
    pub fn crop(&self, x: &Tensor, train: bool) -> Result<Tensor, NnError> {
        let size = check_rank(x, "image", 4, "(N, C, H, W)")?;
        let [c, h, w] = self.cfg.image_shape;
        if size[1..] != [c, h, w] {
            return Err(NnError::Shape { name: "image", expected: format!("(N, {c}, {h}, {w})"), got: size });
        }
        let Some([ch, cw]) = self.cfg.crop_shape else { return Ok(x.shallow_clone()) };
        let (top, left) = if train && self.cfg.crop_is_random {
            if (h, w) == (ch, cw) {
                (0, 0)
            } else {
                let draw = |hi: i64| -> Result<i64, NnError> { Ok(Tensor::f_randint(hi, [1], (Kind::Int64, Device::Cpu))?.f_int64_value(&[0])?) };
                (draw(h - ch + 1)?, draw(w - cw + 1)?)
            }
        } else {
            (centre_offset(h, ch), centre_offset(w, cw))
        };
        Ok(x.f_narrow(2, top, ch)?.f_narrow(3, left, cw)?)
    }

    /// Encodes a batch of images (float, as normalized by the policy).
    ///
    /// # Shapes
    /// (N, C, H, W) → (N, 2K).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor, NnError> {
        let x = self.crop(x, train)?;
        let kp = self.pool.forward(&self.backbone.forward(&x)?)?.f_flatten(1, -1)?;
        Ok(self.out.forward(&kp)?.f_relu()?)
    }
}
