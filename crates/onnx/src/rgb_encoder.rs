//! The image encoder of a visuomotor policy as ONNX nodes, so that the exported graph takes the
//! cameras' frames and the state and builds the U-Net's global condition itself, as the policy
//! does once per chunk (the runtime's `rgb_encoder` has the maths):
//!
//! images (B, T_o, N, C, H, W) in [0, 1] → 2x − 1 → centre crop (Slice) → per frame
//! ResNet-18 (Conv, GroupNorm or BatchNormalization, Relu, MaxPool) → SpatialSoftmax (1×1 Conv,
//! Softmax over the H'·W' positions, MatMul with the stored `pos_grid`) → Gemm → Relu →
//! (B, T_o, N·2K); cond = flatten over steps of [state ‖ features] (or features first).
//!
//! Initializers keep the checkpoint's names under `obs_encoder.` (`obs_encoder.rgb_encoder.backbone.0.weight`, …).
use diffpolicy_runtime::resnet::{ResNet18, ResNetNorm};
use diffpolicy_runtime::rgb_encoder::ImageConfig;
use diffpolicy_runtime::weights::Weights;

use crate::graph::{Attr, Dim, Graph};
use crate::Result;

struct Enc<'a> {
    g: &'a mut Graph,
    ws: &'a mut Weights,
    norm: ResNetNorm,
}

impl Enc<'_> {
    fn take(&mut self, name: &str, shape: &[usize], stored: &[usize]) -> Result<String> {
        let v = self.ws.take(name, shape)?;
        Ok(self.g.weight(&format!("obs_encoder.{name}"), stored, &v))
    }

    #[allow(clippy::too_many_arguments)]
    fn conv(&mut self, x: &str, name: &str, cin: usize, cout: usize, k: usize, s: usize, p: usize, bias: bool) -> Result<String> {
        let w = self.take(&format!("{name}.weight"), &[cout, cin, k, k], &[cout, cin, k, k])?;
        let mut inputs = vec![x.to_string(), w];
        if bias {
            inputs.push(self.take(&format!("{name}.bias"), &[cout], &[cout])?);
        }
        let refs: Vec<&str> = inputs.iter().map(|s| s.as_str()).collect();
        let (k, s, p) = (k as i64, s as i64, p as i64);
        Ok(self.g.op("Conv", &refs, vec![Attr::Ints("kernel_shape", vec![k, k]), Attr::Ints("strides", vec![s, s]), Attr::Ints("pads", vec![p, p, p, p])], name))
    }

    fn norm(&mut self, x: &str, name: &str, c: usize, relu: bool) -> Result<String> {
        let y = match self.norm {
            ResNetNorm::GroupNorm => {
                let gamma = self.take(&format!("{name}.weight"), &[c], &[c, 1, 1])?;
                let beta = self.take(&format!("{name}.bias"), &[c], &[c, 1, 1])?;
                self.g.group_norm(x, (c / 16).max(1), &gamma, &beta, name)
            }
            ResNetNorm::BatchNorm => {
                let names = ["weight", "bias", "running_mean", "running_var"].map(|k| self.take(&format!("{name}.{k}"), &[c], &[c]));
                let [scale, bias, mean, var] = names;
                let (scale, bias, mean, var) = (scale?, bias?, mean?, var?);
                let nbt = format!("{name}.num_batches_tracked");
                if self.ws.contains(&nbt) {
                    self.ws.take(&nbt, &[])?;
                }
                self.g.op("BatchNormalization", &[x, &scale, &bias, &mean, &var], vec![Attr::Float("epsilon", 1e-5)], name)
            }
        };
        Ok(if relu { self.g.op("Relu", &[&y], vec![], &format!("{name}.relu")) } else { y })
    }

    fn basic_block(&mut self, x: &str, p: &str, cin: usize, cout: usize, stride: usize) -> Result<String> {
        let h = self.conv(x, &format!("{p}.conv1"), cin, cout, 3, stride, 1, false)?;
        let h = self.norm(&h, &format!("{p}.bn1"), cout, true)?;
        let h = self.conv(&h, &format!("{p}.conv2"), cout, cout, 3, 1, 1, false)?;
        let h = self.norm(&h, &format!("{p}.bn2"), cout, false)?;
        let id = if stride != 1 || cin != cout {
            let d = self.conv(x, &format!("{p}.downsample.0"), cin, cout, 1, stride, 0, false)?;
            self.norm(&d, &format!("{p}.downsample.1"), cout, false)?
        } else {
            x.to_string()
        };
        let sum = self.g.op("Add", &[&h, &id], vec![], &format!("{p}.add"));
        Ok(self.g.op("Relu", &[&sum], vec![], &format!("{p}.relu")))
    }

    /// One `DiffusionRgbEncoder` on cropped, normalized frames (M, C, h, w) → (M, 2K).
    fn encoder(&mut self, x: &str, p: &str, cfg: &ImageConfig) -> Result<String> {
        let [c, h, w] = cfg.encoder.image_shape;
        let (ch, cw) = cfg.encoder.crop_shape.map_or((h, w), |[a, b]| (a, b));
        let bb = format!("{p}.backbone");
        let y = self.conv(x, &format!("{bb}.0"), c, 64, 7, 2, 3, false)?;
        let y = self.norm(&y, &format!("{bb}.1"), 64, true)?;
        let mut y = self.g.op("MaxPool", &[&y], vec![Attr::Ints("kernel_shape", vec![3, 3]), Attr::Ints("strides", vec![2, 2]), Attr::Ints("pads", vec![1, 1, 1, 1])], &format!("{bb}.3"));
        let mut cin = 64;
        for (i, width) in [64, 128, 256, 512].into_iter().enumerate() {
            let stride = if i == 0 { 1 } else { 2 };
            y = self.basic_block(&y, &format!("{bb}.{}.0", 4 + i), cin, width, stride)?;
            y = self.basic_block(&y, &format!("{bb}.{}.1", 4 + i), width, width, 1)?;
            cin = width;
        }
        let k = cfg.encoder.spatial_softmax_num_keypoints;
        let hw = ResNet18::output_side(ch) * ResNet18::output_side(cw);
        let f = self.conv(&y, &format!("{p}.pool.nets"), ResNet18::OUT_CHANNELS, k, 1, 1, 0, true)?;
        let flat_shape = self.g.ints(&format!("{p}.pool.flat"), &[-1, hw as i64]);
        let flat = self.g.op("Reshape", &[&f, &flat_shape], vec![], &format!("{p}.pool.positions"));
        let attention = self.g.op("Softmax", &[&flat], vec![Attr::Int("axis", -1)], &format!("{p}.pool.softmax"));
        let grid = self.take(&format!("{p}.pool.pos_grid"), &[hw, 2], &[hw, 2])?;
        let xy = self.g.op("MatMul", &[&attention, &grid], vec![], &format!("{p}.pool.expected_xy"));
        let kp_shape = self.g.ints(&format!("{p}.pool.keypoints"), &[-1, 2 * k as i64]);
        let kp = self.g.op("Reshape", &[&xy, &kp_shape], vec![], &format!("{p}.pool.flatten"));
        let ow = self.take(&format!("{p}.out.weight"), &[2 * k, 2 * k], &[2 * k, 2 * k])?;
        let ob = self.take(&format!("{p}.out.bias"), &[2 * k], &[2 * k])?;
        let out = self.g.linear(&kp, &ow, &ob, &format!("{p}.out"));
        Ok(self.g.op("Relu", &[&out], vec![], &format!("{p}.relu")))
    }
}

/// Declares the `state` (B, T_o, D_s), normalized, and `images` (B, T_o, N, C, H, W) inputs and
/// writes the global condition (B, T_o·(D_s + N·2K)) they make; returns its value name.
pub fn condition(g: &mut Graph, ws: &mut Weights, cfg: &ImageConfig, state_dim: usize, to: usize) -> Result<String> {
    cfg.validate()?;
    let n = cfg.cameras.len();
    let [c, h, w] = cfg.encoder.image_shape;
    let (ch, cw) = cfg.encoder.crop_shape.map_or((h, w), |[a, b]| (a, b));
    let k2 = 2 * cfg.encoder.spatial_softmax_num_keypoints;
    let state = g.input("state", &[Dim::Named("batch"), Dim::Fixed(to), Dim::Fixed(state_dim)]);
    let images = g.input("images", &[Dim::Named("batch"), Dim::Fixed(to), Dim::Fixed(n), Dim::Fixed(c), Dim::Fixed(h), Dim::Fixed(w)]);
    let two = g.weight("obs_encoder.image_scale", &[], &[2.0]);
    let one = g.weight("obs_encoder.image_shift", &[], &[1.0]);
    let x = g.op("Mul", &[&images, &two], vec![], "obs_encoder.scale");
    let x = g.op("Sub", &[&x, &one], vec![], "obs_encoder.shift");
    // torchvision's CenterCrop offsets: round((size − crop)/2), ties to even.
    let off = |size: usize, crop: usize| ((size - crop) as f64 / 2.0).round_ties_even() as i64;
    let (top, left) = (off(h, ch), off(w, cw));
    let starts = g.ints("crop_starts", &[top, left]);
    let ends = g.ints("crop_ends", &[top + ch as i64, left + cw as i64]);
    let axes = g.ints("crop_axes", &[4, 5]);
    let x = g.op("Slice", &[&x, &starts, &ends, &axes], vec![], "obs_encoder.crop");
    let frames_shape = g.ints("frames_shape", &[-1, c as i64, ch as i64, cw as i64]);
    let mut e = Enc { g, ws, norm: cfg.encoder.norm };
    let feats = if cfg.separate_encoder_per_camera {
        let mut per_cam = Vec::with_capacity(n);
        for i in 0..n {
            let idx = e.g.ints(&format!("camera_{i}"), &[i as i64]);
            let xi = e.g.op("Gather", &[&x, &idx], vec![Attr::Int("axis", 2)], &format!("obs_encoder.camera_{i}"));
            let flat = e.g.op("Reshape", &[&xi, &frames_shape], vec![], &format!("obs_encoder.camera_{i}_frames"));
            let f = e.encoder(&flat, &format!("rgb_encoder.{i}"), cfg)?;
            let shape = e.g.ints("per_camera_shape", &[-1, to as i64, 1, k2 as i64]);
            per_cam.push(e.g.op("Reshape", &[&f, &shape], vec![], &format!("obs_encoder.camera_{i}_features")));
        }
        let refs: Vec<&str> = per_cam.iter().map(|s| s.as_str()).collect();
        let all = if n == 1 { refs[0].to_string() } else { e.g.op("Concat", &refs, vec![Attr::Int("axis", 2)], "obs_encoder.cameras") };
        let shape = e.g.ints("features_shape", &[-1, to as i64, (n * k2) as i64]);
        e.g.op("Reshape", &[&all, &shape], vec![], "obs_encoder.features")
    } else {
        let flat = e.g.op("Reshape", &[&x, &frames_shape], vec![], "obs_encoder.frames");
        let f = e.encoder(&flat, "rgb_encoder", cfg)?;
        let shape = e.g.ints("features_shape", &[-1, to as i64, (n * k2) as i64]);
        e.g.op("Reshape", &[&f, &shape], vec![], "obs_encoder.features")
    };
    let parts = if cfg.images_first { [feats.as_str(), state.as_str()] } else { [state.as_str(), feats.as_str()] };
    let per_step = g.op("Concat", &parts, vec![Attr::Int("axis", 2)], "obs_encoder.per_step");
    let cond_shape = g.ints("cond_shape", &[-1, (to * (state_dim + n * k2)) as i64]);
    Ok(g.op("Reshape", &[&per_step, &cond_shape], vec![], "global_cond"))
}
