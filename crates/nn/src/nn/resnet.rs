//! ResNet-18 (He et al., "Deep Residual Learning for Image Recognition", CVPR 2016) as the
//! image backbone of visuomotor Diffusion Policy (Chi et al., RSS 2023): torchvision's
//! `resnet18` without its `avgpool` and `fc`, i.e. `nn.Sequential(*list(resnet.children())[:-2])`,
//! the layout both LeRobot's `DiffusionRgbEncoder` and robomimic's `ResNet18Conv` use.
//!
//! With BasicBlock(x) = ReLU(N₂(Conv₃ₓ₃(ReLU(N₁(Conv₃ₓ₃,ₛ(x))))) + D(x)), where D is the identity
//! or, when the stride s ≠ 1 or the width changes, N(Conv₁ₓ₁,ₛ(x)) (`downsample.{0,1}`):
//! - `0`: Conv 7×7, stride 2, padding 3, 3 → 64, no bias;  `1`: norm;  `2`: ReLU;
//! - `3`: MaxPool 3×3, stride 2, padding 1;
//! - `4`…`7` (layer1…layer4): two BasicBlocks each, widths 64, 128, 256, 512, the first block of
//!   layers 2–4 with stride 2. Block keys `N.b.{conv1,bn1,conv2,bn2}.*`, `N.b.downsample.{0,1}.*`.
//!
//! Every stride-2 stage maps a side h to ⌊(h − 1)/2⌋ + 1, five times, so the (B, 512, h', w')
//! output has h' = ⌈h/32⌉ (84 → 3).
//!
//! The norm N is a config choice ([`ResNetNorm`]):
//! - GroupNorm(C/16, C) (Wu & He 2018), as LeRobot's `use_group_norm` and diffusion_policy's
//!   `obs_encoder_group_norm` substitute for BatchNorm when training from scratch; key names stay
//!   `bn1.weight`, `downsample.1.bias`, … (torchvision's names, as the reference checkpoints hold them);
//! - BatchNorm2d in eval mode (frozen `running_mean`/`running_var`, ε = 1e-5), for ImageNet-style
//!   weights; also keyed `num_batches_tracked`, as in torchvision.
//!
//! Initialisation is torchvision's: conv weights ~ N(0, 2/fan_out) (kaiming normal, fan-out,
//! ReLU gain), norm γ = 1, β = 0.
use super::layers::{Conv2d, GroupNorm};
use super::state_dict::StateDictError;
use super::{check_rank, NnError};
use std::collections::BTreeMap;
use tch::nn::{Init, Path};
use tch::{Kind, Tensor};

/// Which normalization layer the backbone uses: one definition, shared with the native runtime.
pub use diffpolicy_runtime::resnet::ResNetNorm;

/// `torch.nn.BatchNorm2d` in eval mode: y = γ·(x − μ_running)/√(σ²_running + ε) + β, ε = 1e-5.
#[derive(Debug)]
pub struct BatchNorm2d {
    /// γ, (C,).
    pub weight: Tensor,
    /// β, (C,).
    pub bias: Tensor,
    /// μ_running, (C,), a buffer.
    pub running_mean: Tensor,
    /// σ²_running, (C,), a buffer.
    pub running_var: Tensor,
    /// A 0-d int64 buffer, kept only so that torchvision state dicts load and save by name.
    pub num_batches_tracked: Tensor,
}

impl BatchNorm2d {
    /// Creates the layer under `p` (γ = 1, β = 0, μ = 0, σ² = 1).
    pub fn new(p: &Path, channels: i64) -> Result<Self, NnError> {
        if channels <= 0 {
            return Err(NnError::Config(format!("BatchNorm2d num_features must be positive, got {channels}")));
        }
        let nbt = Tensor::f_zeros([], (Kind::Int64, p.device()))?;
        Ok(Self {
            weight: p.f_ones("weight", &[channels])?,
            bias: p.f_zeros("bias", &[channels])?,
            running_mean: p.f_zeros_no_train("running_mean", &[channels])?,
            running_var: p.f_ones_no_train("running_var", &[channels])?,
            num_batches_tracked: p.add("num_batches_tracked", nbt, false),
        })
    }

    /// # Shapes
    /// (B, C, H, W) → (B, C, H, W).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(xs.f_batch_norm(Some(&self.weight), Some(&self.bias), Some(&self.running_mean), Some(&self.running_var), false, 0.1, 1e-5, true)?)
    }
}

/// The norm layer after each convolution: GroupNorm(C/16, C) or eval-mode BatchNorm2d.
#[derive(Debug)]
pub enum Norm2d {
    /// GroupNorm(C/16, C).
    Group(GroupNorm),
    /// BatchNorm2d with frozen statistics.
    Batch(BatchNorm2d),
}

impl Norm2d {
    /// Creates the norm for `channels` channels under `p`.
    pub fn new(p: &Path, kind: ResNetNorm, channels: i64) -> Result<Self, NnError> {
        Ok(match kind {
            ResNetNorm::GroupNorm => Self::Group(GroupNorm::new(p, (channels / 16).max(1), channels)?),
            ResNetNorm::BatchNorm => Self::Batch(BatchNorm2d::new(p, channels)?),
        })
    }

    /// # Shapes
    /// (B, C, H, W) → (B, C, H, W).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        match self {
            Self::Group(g) => g.forward(xs),
            Self::Batch(b) => b.forward(xs),
        }
    }
}

/// torchvision's kaiming-normal fan-out init for a k×k conv with `out` output channels.
fn kaiming_fan_out(out: i64, k: i64) -> Init {
    Init::Randn { mean: 0.0, stdev: (2.0 / (out * k * k) as f64).sqrt() }
}

fn conv(p: &Path, i: i64, o: i64, k: i64, s: i64, pad: i64) -> Result<Conv2d, NnError> {
    Conv2d::with_init(p, i, o, k, s, pad, false, kaiming_fan_out(o, k))
}

/// torchvision's `BasicBlock` (expansion 1).
#[derive(Debug)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: Norm2d,
    conv2: Conv2d,
    bn2: Norm2d,
    downsample: Option<(Conv2d, Norm2d)>,
}

impl BasicBlock {
    fn new(p: &Path, norm: ResNetNorm, in_ch: i64, out_ch: i64, stride: i64) -> Result<Self, NnError> {
        let downsample = if stride != 1 || in_ch != out_ch {
            let d = p / "downsample";
            Some((conv(&(&d / "0"), in_ch, out_ch, 1, stride, 0)?, Norm2d::new(&(&d / "1"), norm, out_ch)?))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(&(p / "conv1"), in_ch, out_ch, 3, stride, 1)?,
            bn1: Norm2d::new(&(p / "bn1"), norm, out_ch)?,
            conv2: conv(&(p / "conv2"), out_ch, out_ch, 3, 1, 1)?,
            bn2: Norm2d::new(&(p / "bn2"), norm, out_ch)?,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor, NnError> {
        let h = self.bn1.forward(&self.conv1.forward(x)?)?.f_relu()?;
        let h = self.bn2.forward(&self.conv2.forward(&h)?)?;
        let identity = match &self.downsample {
            Some((c, n)) => n.forward(&c.forward(x)?)?,
            None => x.shallow_clone(),
        };
        Ok(h.f_add(&identity)?.f_relu()?)
    }
}

/// ResNet-18 without avgpool and fc, with torchvision's `children()` indices as key names.
#[derive(Debug)]
pub struct ResNet18 {
    conv1: Conv2d,
    bn1: Norm2d,
    layers: Vec<[BasicBlock; 2]>,
    norm: ResNetNorm,
}

/// The widths of layer1…layer4.
const WIDTHS: [i64; 4] = [64, 128, 256, 512];

impl ResNet18 {
    /// Channels of the output feature map.
    pub const OUT_CHANNELS: i64 = 512;

    /// Creates the backbone under `p` (keys `0.weight`, `1.*`, `4.0.conv1.weight`, …) for images
    /// with `in_channels` channels.
    pub fn new(p: &Path, in_channels: i64, norm: ResNetNorm) -> Result<Self, NnError> {
        let conv1 = conv(&(p / "0"), in_channels, 64, 7, 2, 3)?;
        let bn1 = Norm2d::new(&(p / "1"), norm, 64)?;
        let mut layers = Vec::with_capacity(4);
        let mut in_ch = 64;
        for (i, &w) in WIDTHS.iter().enumerate() {
            let lp = p / (4 + i);
            let stride = if i == 0 { 1 } else { 2 };
            layers.push([BasicBlock::new(&(&lp / "0"), norm, in_ch, w, stride)?, BasicBlock::new(&(&lp / "1"), norm, w, w, 1)?]);
            in_ch = w;
        }
        Ok(Self { conv1, bn1, layers, norm })
    }

    /// The norm the backbone was built with.
    pub fn norm(&self) -> ResNetNorm {
        self.norm
    }

    /// The spatial size of the output feature map for an h×w input: each of the five stride-2
    /// stages (conv1, maxpool, layer2–4) maps a side n to ⌊(n − 1)/2⌋ + 1.
    pub fn output_hw(h: i64, w: i64) -> (i64, i64) {
        let f = |mut n: i64| {
            for _ in 0..5 {
                n = (n - 1).div_euclid(2) + 1;
            }
            n
        };
        (f(h), f(w))
    }

    /// # Shapes
    /// (B, C, H, W) floating → (B, 512, ⌈H/32⌉, ⌈W/32⌉).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, NnError> {
        check_rank(x, "image", 4, "(B, C, H, W)")?;
        let mut h = self.bn1.forward(&self.conv1.forward(x)?)?.f_relu()?;
        h = h.f_max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false)?;
        for layer in &self.layers {
            for block in layer {
                h = block.forward(&h)?;
            }
        }
        Ok(h)
    }

    /// Every parameter and buffer with its key relative to the backbone (`0.weight`,
    /// `4.0.bn1.running_mean`, …), as the Sequential's `state_dict()` names them.
    pub fn named_tensors(&self) -> Vec<(String, &Tensor)> {
        fn norm<'a>(out: &mut Vec<(String, &'a Tensor)>, key: &str, n: &'a Norm2d) {
            match n {
                Norm2d::Group(g) => out.extend([(format!("{key}.weight"), &g.weight), (format!("{key}.bias"), &g.bias)]),
                Norm2d::Batch(b) => out.extend([
                    (format!("{key}.weight"), &b.weight),
                    (format!("{key}.bias"), &b.bias),
                    (format!("{key}.running_mean"), &b.running_mean),
                    (format!("{key}.running_var"), &b.running_var),
                    (format!("{key}.num_batches_tracked"), &b.num_batches_tracked),
                ]),
            }
        }
        let mut out = vec![("0.weight".to_string(), &self.conv1.weight)];
        norm(&mut out, "1", &self.bn1);
        for (i, layer) in self.layers.iter().enumerate() {
            for (j, b) in layer.iter().enumerate() {
                let k = format!("{}.{j}", 4 + i);
                out.push((format!("{k}.conv1.weight"), &b.conv1.weight));
                norm(&mut out, &format!("{k}.bn1"), &b.bn1);
                out.push((format!("{k}.conv2.weight"), &b.conv2.weight));
                norm(&mut out, &format!("{k}.bn2"), &b.bn2);
                if let Some((c, n)) = &b.downsample {
                    out.push((format!("{k}.downsample.0.weight"), &c.weight));
                    norm(&mut out, &format!("{k}.downsample.1"), n);
                }
            }
        }
        out
    }

    /// Loads a torchvision-layout ResNet-18 state dict (`conv1.weight`, `bn1.*`,
    /// `layer1.0.conv1.weight`, …, as `torchvision.models.resnet18().state_dict()` or a
    /// safetensors file of it), dropping `fc.*`. All-or-nothing: every backbone tensor must be
    /// present with its shape, and any other key (BatchNorm statistics into a GroupNorm backbone,
    /// say) is an error, so that weights are never silently half-loaded. Returns the number of
    /// tensors written.
    pub fn load_torchvision(&self, tensors: &BTreeMap<String, Tensor>) -> Result<usize, StateDictError> {
        let mut src: BTreeMap<String, &Tensor> = BTreeMap::new();
        let mut unexpected = Vec::new();
        for (k, t) in tensors {
            match torchvision_to_sequential_key(k) {
                Some(s) => {
                    src.insert(s, t);
                }
                None if k.starts_with("fc.") => {}
                None => unexpected.push(k.clone()),
            }
        }
        let named = self.named_tensors();
        let known: std::collections::BTreeSet<&str> = named.iter().map(|(k, _)| k.as_str()).collect();
        unexpected.extend(src.keys().filter(|k| !known.contains(k.as_str())).map(|k| sequential_to_torchvision_key(k)));
        let missing: Vec<String> = named.iter().filter(|(k, _)| !src.contains_key(k)).map(|(k, _)| sequential_to_torchvision_key(k)).collect();
        let shape_mismatches: Vec<_> = named
            .iter()
            .filter_map(|(k, v)| src.get(k).filter(|s| s.size() != v.size()).map(|s| (sequential_to_torchvision_key(k), v.size(), s.size())))
            .collect();
        if !missing.is_empty() || !unexpected.is_empty() || !shape_mismatches.is_empty() {
            unexpected.sort();
            return Err(StateDictError::Mismatch { prefix: String::new(), missing, unexpected, shape_mismatches });
        }
        tch::no_grad(|| -> Result<(), StateDictError> {
            for (k, v) in &named {
                if let Some(s) = src.get(k) {
                    v.shallow_clone().f_copy_(s)?;
                }
            }
            Ok(())
        })?;
        Ok(named.len())
    }
}

/// Maps a torchvision ResNet key to the Sequential's: `conv1` → `0`, `bn1` → `1`, `layerN` →
/// `N+3`; `None` for keys outside the backbone (`fc.*`) or not of that form.
pub fn torchvision_to_sequential_key(key: &str) -> Option<String> {
    let (head, rest) = key.split_once('.')?;
    let idx = match head {
        "conv1" => 0,
        "bn1" => 1,
        h => match h.strip_prefix("layer")?.parse::<usize>().ok()? {
            n @ 1..=4 => n + 3,
            _ => return None,
        },
    };
    Some(format!("{idx}.{rest}"))
}

/// The inverse of [`torchvision_to_sequential_key`] (keys it does not know are returned as is).
pub fn sequential_to_torchvision_key(key: &str) -> String {
    let Some((head, rest)) = key.split_once('.') else { return key.to_string() };
    match head.parse::<usize>() {
        Ok(0) => format!("conv1.{rest}"),
        Ok(1) => format!("bn1.{rest}"),
        Ok(n @ 4..=7) => format!("layer{}.{rest}", n - 3),
        _ => key.to_string(),
    }
}
