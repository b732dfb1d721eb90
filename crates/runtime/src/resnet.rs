//! ResNet-18 (He et al., CVPR 2016) without `avgpool` and `fc`, the image backbone of
//! visuomotor Diffusion Policy (Chi et al., RSS 2023), for inference on the runtime's kernels.
//! The layout and key names are torchvision's `children()[:-2]`, as LeRobot's
//! `DiffusionRgbEncoder` holds them (and `diffpolicy-nn`'s training network, which the parity
//! tests compare this with):
//!
//! - `0`: Conv 7×7, stride 2, padding 3, no bias; `1`: norm; ReLU; MaxPool 3×3, stride 2, padding 1;
//! - `4`…`7`: two BasicBlocks each, widths 64, 128, 256, 512, the first block of `5`–`7` with
//!   stride 2; BasicBlock(x) = ReLU(N₂(Conv₃ₓ₃(ReLU(N₁(Conv₃ₓ₃,ₛ(x))))) + D(x)), D the identity or
//!   N(Conv₁ₓ₁,ₛ(x)) (`downsample.{0,1}`);
//! - the norm N is GroupNorm(C/16, C) (training from scratch, the reference default) or eval-mode
//!   BatchNorm2d (ImageNet-style weights), under torchvision's names `bn1`, `bn2`, `downsample.1`.
use serde::{Deserialize, Serialize};

use crate::conv2d::{max_pool_3x3_s2, BatchNorm2d, Conv2d, Maps};
use crate::error::Result;
use crate::kernels::gemm::Exec;
use crate::layers::{Activation, GroupNorm, PackOptions};
use crate::weights::Weights;

/// Which normalization layer the backbone uses in place of torchvision's BatchNorm2d
/// (`policy.image.encoder.norm`; `diffpolicy-nn` re-exports it for training).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ResNetNorm {
    /// GroupNorm(C/16, C): the reference default when training from scratch.
    #[default]
    #[serde(rename = "group_norm")]
    GroupNorm,
    /// BatchNorm2d with frozen running statistics (eval mode), for pretrained ImageNet weights.
    #[serde(rename = "batch_norm")]
    BatchNorm,
}

#[derive(Debug)]
enum Norm {
    Group(GroupNorm),
    Batch(BatchNorm2d),
}

impl Norm {
    fn load(ws: &mut Weights, name: &str, kind: ResNetNorm, c: usize) -> Result<Self> {
        Ok(match kind {
            ResNetNorm::GroupNorm => Norm::Group(GroupNorm::load(ws, name, (c / 16).max(1), c)?),
            ResNetNorm::BatchNorm => Norm::Batch(BatchNorm2d::load(ws, name, c)?),
        })
    }

    fn forward_inplace(&self, x: &mut Maps, relu: bool) {
        match self {
            Norm::Group(g) => g.forward_inplace(&mut x.seq, if relu { Activation::Relu } else { Activation::None }),
            Norm::Batch(b) => b.forward_inplace(x, relu),
        }
    }
}

#[derive(Debug)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: Norm,
    conv2: Conv2d,
    bn2: Norm,
    downsample: Option<(Conv2d, Norm)>,
}

impl BasicBlock {
    fn load(ws: &mut Weights, p: &str, norm: ResNetNorm, cin: usize, cout: usize, stride: usize, opt: PackOptions) -> Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            Some((Conv2d::load(ws, &format!("{p}.downsample.0"), cin, cout, 1, stride, 0, false, opt)?, Norm::load(ws, &format!("{p}.downsample.1"), norm, cout)?))
        } else {
            None
        };
        Ok(Self {
            conv1: Conv2d::load(ws, &format!("{p}.conv1"), cin, cout, 3, stride, 1, false, opt)?,
            bn1: Norm::load(ws, &format!("{p}.bn1"), norm, cout)?,
            conv2: Conv2d::load(ws, &format!("{p}.conv2"), cout, cout, 3, 1, 1, false, opt)?,
            bn2: Norm::load(ws, &format!("{p}.bn2"), norm, cout)?,
            downsample,
        })
    }

    fn forward(&self, x: &Maps, exec: &Exec) -> Maps {
        let mut h = self.conv1.forward(x, exec);
        self.bn1.forward_inplace(&mut h, true);
        let mut h = self.conv2.forward(&h, exec);
        self.bn2.forward_inplace(&mut h, false);
        match &self.downsample {
            Some((c, n)) => {
                let mut d = c.forward(x, exec);
                n.forward_inplace(&mut d, false);
                h.seq.add_assign(&d.seq);
            }
            None => h.seq.add_assign(&x.seq),
        }
        h.seq.data.iter_mut().for_each(|v| *v = v.max(0.0));
        h
    }
}

/// ResNet-18 without avgpool and fc.
#[derive(Debug)]
pub struct ResNet18 {
    conv1: Conv2d,
    bn1: Norm,
    layers: Vec<[BasicBlock; 2]>,
}

impl ResNet18 {
    /// Channels of the output feature map.
    pub const OUT_CHANNELS: usize = 512;

    /// Loads the backbone under `p` (`{p}.0.weight`, `{p}.4.0.conv1.weight`, …).
    pub fn load(ws: &mut Weights, p: &str, in_channels: usize, norm: ResNetNorm, opt: PackOptions) -> Result<Self> {
        let conv1 = Conv2d::load(ws, &format!("{p}.0"), in_channels, 64, 7, 2, 3, false, opt)?;
        let bn1 = Norm::load(ws, &format!("{p}.1"), norm, 64)?;
        let mut layers = Vec::with_capacity(4);
        let mut cin = 64;
        for (i, w) in [64, 128, 256, 512].into_iter().enumerate() {
            let stride = if i == 0 { 1 } else { 2 };
            let lp = format!("{p}.{}", 4 + i);
            layers.push([BasicBlock::load(ws, &format!("{lp}.0"), norm, cin, w, stride, opt)?, BasicBlock::load(ws, &format!("{lp}.1"), norm, w, w, 1, opt)?]);
            cin = w;
        }
        Ok(Self { conv1, bn1, layers })
    }

    /// The output side for an input side: five stride-2 stages of ⌊(n − 1)/2⌋ + 1.
    pub fn output_side(mut n: usize) -> usize {
        for _ in 0..5 {
            n = n.saturating_sub(1) / 2 + 1;
        }
        n
    }

    /// # Shapes
    /// (C, N, H, W) → (512, N, ⌈H/32⌉, ⌈W/32⌉).
    pub fn forward(&self, x: &Maps, exec: &Exec) -> Maps {
        let mut h = self.conv1.forward(x, exec);
        self.bn1.forward_inplace(&mut h, true);
        let mut h = max_pool_3x3_s2(&h);
        for layer in &self.layers {
            for block in layer {
                h = block.forward(&h, exec);
            }
        }
        h
    }
}
