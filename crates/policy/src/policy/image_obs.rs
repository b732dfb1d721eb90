//! Image observations of the visuomotor diffusion policy (Chi et al., RSS 2023, §3.3): each
//! camera frame of each observation step goes through a ResNet-18 + SpatialSoftmax encoder
//! ([`RgbEncoder`], LeRobot's `DiffusionRgbEncoder`) once per policy call, never per denoising
//! step, and the features join the low-dimensional state in the U-Net's global condition.
//!
//! For images x ∈ [0, 1] of shape (B, T_o, N, C, H, W) (N cameras, in `cameras` order):
//! - training only: colour jitter ([`ColorJitter`]) when configured, one draw per camera and
//!   sample shared by its T_o frames (as LeRobot transforms an item's stacked frames);
//! - x ← 2x − 1 (diffusion_policy's image range normalizer; LeRobot's MEAN_STD with mean 0.5,
//!   std 0.5 is the same map);
//! - all B·T_o·N images go through the shared encoder in one call (or, with
//!   `separate_encoder_per_camera`, camera i's B·T_o images through encoder i), random crop in
//!   training and centre crop at evaluation → (B, T_o, N·2K);
//! - per step, the condition is `[state ‖ camera features]` (LeRobot's order, the default) or
//!   `[camera features ‖ state]` (`images_first`, diffusion_policy's hybrid order), flattened
//!   over the steps.
//!
//! Parameters live under `obs_encoder.rgb_encoder.*` (one shared encoder) or
//! `obs_encoder.rgb_encoder.{i}.*`, with LeRobot's names below that (`backbone.4.0.conv1.weight`,
//! `pool.nets.weight`, `out.weight`, …).
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use tch::nn::Path;
use tch::Tensor;

use crate::data::augment::ColorJitter;
use crate::nn::{read_safetensors, RgbEncoder, RgbEncoderConfig};

/// Which cameras a policy sees and how it encodes them (`[policy.image]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageObsConfig {
    /// Camera names, in the order their features enter the condition (default `["image"]`).
    pub cameras: Vec<String>,
    /// The encoder (crop 84 of 96, GroupNorm ResNet-18, 32 keypoints by default).
    pub encoder: RgbEncoderConfig,
    /// One encoder per camera instead of one shared encoder.
    pub separate_encoder_per_camera: bool,
    /// Put the camera features before the state in each step's condition, as diffusion_policy's
    /// hybrid image policy does (default: after, as LeRobot).
    pub images_first: bool,
    /// Colour jitter in training (off by default).
    pub color_jitter: Option<ColorJitter>,
    /// A torchvision-layout ResNet-18 safetensors file to start every encoder's backbone from
    /// (ImageNet weights need `encoder.norm = "batch_norm"`); empty: train from scratch.
    pub pretrained_backbone: String,
}

impl Default for ImageObsConfig {
    fn default() -> Self {
        Self {
            cameras: vec!["image".into()],
            encoder: RgbEncoderConfig::default(),
            separate_encoder_per_camera: false,
            images_first: false,
            color_jitter: None,
            pretrained_backbone: String::new(),
        }
    }
}

impl ImageObsConfig {
    /// Features per observation step, N·2K.
    pub fn feature_dim(&self) -> i64 {
        self.cameras.len() as i64 * self.encoder.feature_dim()
    }
}

/// Errors of the image observation encoder.
#[derive(Debug, thiserror::Error)]
pub enum ImageObsError {
    #[error("policy.image: {0}")]
    Config(String),
    #[error("images: expected (B, T_o, {n}, {c}, {h}, {w}) float in [0, 1], got {got:?}")]
    Shape { n: i64, c: i64, h: i64, w: i64, got: Vec<i64> },
    #[error("policy.image.pretrained_backbone {path}")]
    Backbone {
        path: PathBuf,
        #[source]
        source: crate::nn::StateDictError,
    },
    #[error(transparent)]
    Nn(#[from] crate::nn::NnError),
    #[error(transparent)]
    Augment(#[from] crate::data::augment::AugmentError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// The cameras' encoders. See the [module docs](self).
#[derive(Debug)]
pub struct ImageObsEncoder {
    cfg: ImageObsConfig,
    encoders: Vec<RgbEncoder>,
}

impl ImageObsEncoder {
    /// Creates the encoders under `p` (the policy's `obs_encoder`) with fresh weights; a fresh
    /// training run then starts them from the pretrained backbone
    /// ([`Self::load_pretrained_backbone`]).
    pub fn new(p: &Path, cfg: &ImageObsConfig) -> Result<Self, ImageObsError> {
        if cfg.cameras.is_empty() {
            return Err(ImageObsError::Config("cameras must name at least one camera".into()));
        }
        if let Some(j) = &cfg.color_jitter {
            j.validate()?;
        }
        let root = p / "rgb_encoder";
        let encoders = if cfg.separate_encoder_per_camera {
            (0..cfg.cameras.len()).map(|i| RgbEncoder::new(&(&root / i), &cfg.encoder)).collect::<Result<Vec<_>, _>>()?
        } else {
            vec![RgbEncoder::new(&root, &cfg.encoder)?]
        };
        Ok(Self { cfg: cfg.clone(), encoders })
    }

    /// Copies `pretrained_backbone` (a torchvision-layout ResNet-18) into every encoder's
    /// backbone; nothing when none is configured. Only a fresh run needs it: a checkpoint holds
    /// the trained encoder.
    pub fn load_pretrained_backbone(&self) -> Result<(), ImageObsError> {
        if self.cfg.pretrained_backbone.is_empty() {
            return Ok(());
        }
        let path = PathBuf::from(&self.cfg.pretrained_backbone);
        let weights = read_safetensors(&path).map_err(|source| ImageObsError::Backbone { path: path.clone(), source })?;
        for e in &self.encoders {
            e.backbone.load_torchvision(&weights).map_err(|source| ImageObsError::Backbone { path: path.clone(), source })?;
        }
        Ok(())
    }

    pub fn config(&self) -> &ImageObsConfig {
        &self.cfg
    }

    /// Number of cameras N.
    pub fn n_cameras(&self) -> usize {
        self.cfg.cameras.len()
    }

    /// Features per observation step, N·2K.
    pub fn feature_dim(&self) -> i64 {
        self.cfg.feature_dim()
    }

    /// Encodes every camera frame of every step (jittered and randomly cropped when `train`).
    ///
    /// # Shapes
    /// (B, T, N, C, H, W) in [0, 1] → (B, T, N·2K).
    pub fn forward(&self, images: &Tensor, train: bool) -> Result<Tensor, ImageObsError> {
        let size = images.size();
        let [c, h, w] = self.cfg.encoder.image_shape;
        let n = self.n_cameras() as i64;
        if size.len() != 6 || size[2..] != [n, c, h, w] {
            return Err(ImageObsError::Shape { n, c, h, w, got: size });
        }
        let (b, t) = (size[0], size[1]);
        let x = if train { self.jitter(images)? } else { images.shallow_clone() };
        let x = x.f_reshape([b * t * n, c, h, w])?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?;
        let f = if self.encoders.len() == 1 {
            self.encoders[0].forward(&x, train)?
        } else {
            // (B·T, N, C, H, W): camera i's frames through encoder i, then back to (B·T·N, 2K).
            let per_cam = x.f_reshape([b * t, n, c, h, w])?;
            let feats = (0..n)
                .map(|i| Ok(self.encoders[i as usize].forward(&per_cam.f_select(1, i)?, train)?))
                .collect::<Result<Vec<_>, ImageObsError>>()?;
            Tensor::f_stack(&feats, 1)?
        };
        Ok(f.f_reshape([b, t, -1])?)
    }

    /// Training's colour jitter (the images unchanged without one): one draw per camera and
    /// sample, shared by its T frames.
    ///
    /// # Shapes
    /// (B, T, N, C, H, W) in [0, 1] → the same.
    pub fn jitter(&self, images: &Tensor) -> Result<Tensor, ImageObsError> {
        let Some(j) = &self.cfg.color_jitter else { return Ok(images.shallow_clone()) };
        let s = images.size();
        let (b, t, n) = (s[0], s[1], s[2]);
        // (B, N, T) order puts a camera's frames of one sample next to each other; then back.
        let grouped = images.f_permute([0, 2, 1, 3, 4, 5])?.f_reshape([b * n * t, s[3], s[4], s[5]])?;
        Ok(j.apply_grouped(&grouped, t)?.f_reshape([b, n, t, s[3], s[4], s[5]])?.f_permute([0, 2, 1, 3, 4, 5])?)
    }

    /// The global condition of one call: per step `[state ‖ features]` (or features first),
    /// flattened over steps.
    ///
    /// # Shapes
    /// state (B, T, Ds) normalized, images (B, T, N, C, H, W) → (B, T·(Ds + N·2K)).
    pub fn condition(&self, state: &Tensor, images: &Tensor, train: bool) -> Result<Tensor, ImageObsError> {
        let f = self.forward(images, train)?;
        let parts = if self.cfg.images_first { [f, state.shallow_clone()] } else { [state.shallow_clone(), f] };
        Ok(Tensor::f_cat(&parts, -1)?.f_flatten(1, -1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    fn small() -> ImageObsConfig {
        let mut cfg = ImageObsConfig { cameras: vec!["top".into(), "wrist".into()], ..Default::default() };
        cfg.encoder.image_shape = [3, 32, 32];
        cfg.encoder.crop_shape = Some([28, 28]);
        cfg.encoder.spatial_softmax_num_keypoints = 4;
        cfg
    }

    #[test]
    fn condition_orders_state_and_cameras_per_step() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let cfg = small();
        let vs = VarStore::new(Device::Cpu);
        let enc = ImageObsEncoder::new(&(vs.root() / "obs_encoder"), &cfg).unwrap();
        assert_eq!(enc.feature_dim(), 16);
        let images = Tensor::linspace(0.0, 1.0, 2 * 2 * 2 * 3 * 32 * 32, (Kind::Float, Device::Cpu)).view([2, 2, 2, 3, 32, 32]);
        let state = Tensor::from_slice(&[10f32, 11., 20., 21., 30., 31., 40., 41.]).view([2, 2, 2]);
        let c = enc.condition(&state, &images, false).unwrap();
        assert_eq!(c.size(), [2, 2 * (2 + 16)]);
        // Step 0 of sample 0 starts with its state; step 1 starts 18 values later.
        assert_eq!(c.double_value(&[0, 0]), 10.0);
        assert_eq!(c.double_value(&[0, 18]), 20.0);
        let f = enc.forward(&images, false).unwrap();
        // Then come that step's 16 camera features, as the encoder computes them.
        assert!(c.get(0).narrow(0, 2, 16).allclose(&f.get(0).get(0), 1e-6, 1e-6, false));
        assert!(c.get(1).narrow(0, 20, 16).allclose(&f.get(1).get(1), 1e-6, 1e-6, false));
        let first = ImageObsEncoder::new(&(vs.root() / "other"), &ImageObsConfig { images_first: true, ..cfg.clone() }).unwrap();
        let c2 = first.condition(&state, &images, false).unwrap();
        assert_eq!(c2.double_value(&[0, 16]), 10.0);
        // Wrong camera count is named.
        let e = enc.forward(&images.narrow(2, 0, 1), false).unwrap_err().to_string();
        assert!(e.contains("(B, T_o, 2, 3, 32, 32)"), "{e}");
    }

    #[test]
    fn jitter_is_shared_by_a_cameras_frames_within_a_sample() {
        let _rng = crate::torch_rng_lock();
        let mut cfg = small();
        cfg.encoder.crop_is_random = false;
        cfg.color_jitter = Some(ColorJitter::default());
        let vs = VarStore::new(Device::Cpu);
        let enc = ImageObsEncoder::new(&(vs.root() / "obs_encoder"), &cfg).unwrap();
        // One frame everywhere: (B 2, T 2, N 2) copies of it.
        let frame = Tensor::linspace(0.0, 1.0, 3 * 32 * 32, (Kind::Float, Device::Cpu)).view([1, 1, 1, 3, 32, 32]);
        let images = frame.expand([2, 2, 2, 3, 32, 32], false).contiguous();
        tch::manual_seed(1);
        let j = enc.jitter(&images).unwrap();
        assert_eq!(j.size(), images.size());
        // Steps 0 and 1 of a (sample, camera) agree; the cameras and samples differ.
        assert!(j.select(1, 0).equal(&j.select(1, 1)));
        assert!(!j.get(0).get(0).get(0).allclose(&j.get(0).get(0).get(1), 1e-4, 1e-4, false));
        assert!(!j.get(0).get(0).get(0).allclose(&j.get(1).get(0).get(0), 1e-4, 1e-4, false));
        assert!(!j.allclose(&images, 1e-4, 1e-4, false));
        // Without a jitter config the frames pass unchanged.
        let plain = ImageObsEncoder::new(&(vs.root() / "plain"), &small()).unwrap();
        assert!(plain.jitter(&images).unwrap().equal(&images));
    }

    #[test]
    fn shared_and_separate_encoders_have_the_reference_names() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let vs = VarStore::new(Device::Cpu);
        let _shared = ImageObsEncoder::new(&(vs.root() / "obs_encoder"), &small()).unwrap();
        let vs2 = VarStore::new(Device::Cpu);
        let _sep = ImageObsEncoder::new(&(vs2.root() / "obs_encoder"), &ImageObsConfig { separate_encoder_per_camera: true, ..small() }).unwrap();
        let names = |vs: &VarStore| vs.variables().into_keys().collect::<std::collections::BTreeSet<_>>();
        assert!(names(&vs).contains("obs_encoder.rgb_encoder.backbone.0.weight"));
        assert!(names(&vs).contains("obs_encoder.rgb_encoder.out.weight"));
        assert!(names(&vs2).contains("obs_encoder.rgb_encoder.1.pool.nets.weight"));
        let e = ImageObsEncoder::new(&(vs.root() / "x"), &ImageObsConfig { cameras: vec![], ..small() }).unwrap_err().to_string();
        assert!(e.contains("cameras"), "{e}");
    }
}
