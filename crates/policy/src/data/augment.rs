//! Colour jitter for image observations, as torchvision's `ColorJitter` (the augmentation LeRobot
//! offers through `image_transforms`), on float images in [0, 1].
//!
//! With gray(x) = 0.2989·R + 0.587·G + 0.114·B and blend(x, y, f) = clamp(f·x + (1 − f)·y, 0, 1):
//! - brightness f: blend(x, 0, f);
//! - contrast f: blend(x, mean(gray(x)), f), the mean over the whole image;
//! - saturation f: blend(x, gray(x), f);
//! - hue δ: x → HSV, h ← (h + δ) mod 1, → RGB (torchvision's `_rgb2hsv`/`_hsv2rgb`).
//!
//! [`ColorJitter::apply`] draws per image f ~ U[max(0, 1 − a), 1 + a] for brightness, contrast
//! and saturation (a the configured strength) and δ ~ U[−a, a] for hue, from libtorch's generator
//! (the trainer re-seeds it every step, so a resumed run jitters identically), and applies the
//! four in one random order per call, as `ColorJitter.forward` draws `fn_idx = randperm(4)`.
//! torchvision draws one set of factors per call; here each image of the batch gets its own, as
//! LeRobot's per-item transforms do, or each group of frames ([`ColorJitter::apply_grouped`]:
//! an item's T_o stacked frames share theirs, as in LeRobot).
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};
use crate::nn::batch_shard;

/// Jitter strengths; 0 switches a component off.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ColorJitter {
    /// Brightness factor in [max(0, 1 − b), 1 + b] (LeRobot's default range (0.8, 1.2): 0.2).
    pub brightness: f64,
    /// Contrast factor in [max(0, 1 − c), 1 + c] (default 0.2).
    pub contrast: f64,
    /// Saturation factor in [max(0, 1 − s), 1 + s] (LeRobot's (0.5, 1.5): 0.5).
    pub saturation: f64,
    /// Hue shift in [−h, h], at most 0.5 (LeRobot's (−0.05, 0.05): 0.05).
    pub hue: f64,
}

impl Default for ColorJitter {
    fn default() -> Self {
        Self { brightness: 0.2, contrast: 0.2, saturation: 0.5, hue: 0.05 }
    }
}

/// Errors of a jitter config or input.
#[derive(Debug, thiserror::Error)]
pub enum AugmentError {
    #[error("color_jitter.{field} = {value}: {why}")]
    Config { field: &'static str, value: f64, why: &'static str },
    #[error("color jitter needs (N, 3, H, W) RGB images, got {0:?}")]
    Shape(Vec<i64>),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

impl ColorJitter {
    /// Checks the strengths: finite, non-negative, hue ≤ 0.5.
    pub fn validate(&self) -> Result<(), AugmentError> {
        for (field, value) in [("brightness", self.brightness), ("contrast", self.contrast), ("saturation", self.saturation), ("hue", self.hue)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(AugmentError::Config { field, value, why: "must be a finite number ≥ 0" });
            }
        }
        if self.hue > 0.5 {
            return Err(AugmentError::Config { field: "hue", value: self.hue, why: "must be at most 0.5" });
        }
        Ok(())
    }

    /// Jitters each image with its own random factors, the four adjustments in one random order.
    ///
    /// # Shapes
    /// (N, 3, H, W) in [0, 1] → (N, 3, H, W) in [0, 1].
    pub fn apply(&self, x: &Tensor) -> Result<Tensor, AugmentError> {
        self.apply_grouped(x, 1)
    }

    /// [`Self::apply`] with one set of factors per run of `group` consecutive images (the T_o
    /// frames of one camera in one sample, as LeRobot jitters an item's stacked frames alike).
    ///
    /// # Shapes
    /// (N, 3, H, W) in [0, 1], N a multiple of `group` → (N, 3, H, W) in [0, 1].
    pub fn apply_grouped(&self, x: &Tensor, group: i64) -> Result<Tensor, AugmentError> {
        let size = x.size();
        if size.len() != 4 || size[1] != 3 || group < 1 || size[0] % group != 0 {
            return Err(AugmentError::Shape(size));
        }
        let n = size[0] / group;
        let spread = |f: Tensor| -> Result<Tensor, AugmentError> { Ok(if group == 1 { f } else { f.f_repeat_interleave_self_int(group, 0, None)? }) };
        let factor = |a: f64| -> Result<Tensor, AugmentError> {
            let lo = (1.0 - a).max(0.0);
            spread(batch_shard::rows(n, |g| Tensor::f_rand([g], (Kind::Float, x.device())))?.f_mul_scalar(1.0 + a - lo)?.f_add_scalar(lo)?)
        };
        let order = Tensor::f_randperm(4, (Kind::Int64, Device::Cpu))?;
        let mut y = x.shallow_clone();
        for k in 0..4 {
            y = match order.f_int64_value(&[k])? {
                0 if self.brightness > 0.0 => adjust_brightness(&y, &factor(self.brightness)?)?,
                1 if self.contrast > 0.0 => adjust_contrast(&y, &factor(self.contrast)?)?,
                2 if self.saturation > 0.0 => adjust_saturation(&y, &factor(self.saturation)?)?,
                3 if self.hue > 0.0 => {
                    let d = spread(batch_shard::rows(n, |g| Tensor::f_rand([g], (Kind::Float, x.device())))?.f_mul_scalar(2.0 * self.hue)?.f_sub_scalar(self.hue)?)?;
                    adjust_hue(&y, &d)?
                }
                _ => y,
            };
        }
        Ok(y)
    }
}

/// (N,) → (N, 1, 1, 1), to scale each image.
fn per_image(f: &Tensor) -> Result<Tensor, tch::TchError> {
    f.f_view([-1, 1, 1, 1])
}

/// clamp(f·x + (1 − f)·y, 0, 1), torchvision's `_blend`.
fn blend(x: &Tensor, y: &Tensor, f: &Tensor) -> Result<Tensor, tch::TchError> {
    let f = per_image(f)?;
    let one_minus = f.f_neg()?.f_add_scalar(1.0)?;
    x.f_mul(&f)?.f_add(&y.f_mul(&one_minus)?)?.f_clamp(0.0, 1.0)
}

/// torchvision's `rgb_to_grayscale` (one channel).
///
/// # Shapes
/// (N, 3, H, W) → (N, 1, H, W).
pub fn grayscale(x: &Tensor) -> Result<Tensor, tch::TchError> {
    let c = x.f_unbind(1)?;
    c[0].f_mul_scalar(0.2989)?.f_add(&c[1].f_mul_scalar(0.587)?)?.f_add(&c[2].f_mul_scalar(0.114)?)?.f_unsqueeze(1)
}

/// torchvision's `adjust_brightness`, one factor per image.
///
/// # Shapes
/// x (N, 3, H, W), f (N,) → (N, 3, H, W).
pub fn adjust_brightness(x: &Tensor, f: &Tensor) -> Result<Tensor, tch::TchError> {
    blend(x, &x.f_zeros_like()?, f)
}

/// torchvision's `adjust_contrast`: towards the image's mean gray level.
///
/// # Shapes
/// x (N, 3, H, W), f (N,) → (N, 3, H, W).
pub fn adjust_contrast(x: &Tensor, f: &Tensor) -> Result<Tensor, tch::TchError> {
    let mean = grayscale(x)?.f_mean_dim(&[-3i64, -2, -1][..], true, Kind::Float)?;
    blend(x, &mean, f)
}

/// torchvision's `adjust_saturation`: towards the gray image.
///
/// # Shapes
/// x (N, 3, H, W), f (N,) → (N, 3, H, W).
pub fn adjust_saturation(x: &Tensor, f: &Tensor) -> Result<Tensor, tch::TchError> {
    blend(x, &grayscale(x)?, f)
}

/// torchvision's `adjust_hue`: the hue rotated by δ (a fraction of the colour circle).
///
/// # Shapes
/// x (N, 3, H, W), delta (N,) → (N, 3, H, W).
pub fn adjust_hue(x: &Tensor, delta: &Tensor) -> Result<Tensor, tch::TchError> {
    let hsv = rgb_to_hsv(x)?.f_unbind(1)?;
    let h = hsv[0].f_add(&delta.f_view([-1, 1, 1])?)?.f_remainder(1.0)?;
    hsv_to_rgb(&h, &hsv[1], &hsv[2])
}

/// torchvision's `_rgb2hsv`.
///
/// # Shapes
/// (N, 3, H, W) → (N, 3, H, W) holding (h, s, v), each in [0, 1].
fn rgb_to_hsv(x: &Tensor) -> Result<Tensor, tch::TchError> {
    let c = x.f_unbind(1)?;
    let (r, g, b) = (&c[0], &c[1], &c[2]);
    let maxc = x.f_amax(&[1i64][..], false)?;
    let minc = x.f_amin(&[1i64][..], false)?;
    let eqc = maxc.f_eq_tensor(&minc)?;
    let cr = maxc.f_sub(&minc)?;
    let ones = maxc.f_ones_like()?;
    let s = cr.f_div(&ones.f_where_self(&eqc, &maxc)?)?;
    let crd = ones.f_where_self(&eqc, &cr)?;
    let rc = maxc.f_sub(r)?.f_div(&crd)?;
    let gc = maxc.f_sub(g)?.f_div(&crd)?;
    let bc = maxc.f_sub(b)?.f_div(&crd)?;
    let is_r = maxc.f_eq_tensor(r)?;
    let is_g = maxc.f_eq_tensor(g)?;
    let not_r = is_r.f_logical_not()?;
    let hr = bc.f_sub(&gc)?.f_mul(&is_r.f_to_kind(Kind::Float)?)?;
    let hg = rc.f_sub(&bc)?.f_add_scalar(2.0)?.f_mul(&is_g.f_logical_and(&not_r)?.f_to_kind(Kind::Float)?)?;
    let hb = gc.f_sub(&rc)?.f_add_scalar(4.0)?.f_mul(&is_g.f_logical_not()?.f_logical_and(&not_r)?.f_to_kind(Kind::Float)?)?;
    let h = hr.f_add(&hg)?.f_add(&hb)?.f_div_scalar(6.0)?.f_add_scalar(1.0)?.f_fmod(1.0)?;
    Tensor::f_stack(&[h, s, maxc], 1)
}

/// torchvision's `_hsv2rgb`.
///
/// # Shapes
/// h, s, v (N, H, W) → (N, 3, H, W).
fn hsv_to_rgb(h: &Tensor, s: &Tensor, v: &Tensor) -> Result<Tensor, tch::TchError> {
    let h6 = h.f_mul_scalar(6.0)?;
    let i = h6.f_floor()?;
    let f = h6.f_sub(&i)?;
    let i = i.f_to_kind(Kind::Int)?.f_remainder(6)?;
    let p = v.f_mul(&s.f_neg()?.f_add_scalar(1.0)?)?.f_clamp(0.0, 1.0)?;
    let q = v.f_mul(&s.f_mul(&f)?.f_neg()?.f_add_scalar(1.0)?)?.f_clamp(0.0, 1.0)?;
    let t = v.f_mul(&s.f_mul(&f.f_neg()?.f_add_scalar(1.0)?)?.f_neg()?.f_add_scalar(1.0)?)?.f_clamp(0.0, 1.0)?;
    // Sector k of six picks (r, g, b) from (v, q, p, t) as torchvision's a1/a2/a3 rows.
    let (r, g, b) = ([v, &q, &p, &p, &t, v], [&t, v, v, &q, &p, &p], [&p, &p, &t, v, v, &q]);
    let pick = |row: [&Tensor; 6]| -> Result<Tensor, tch::TchError> {
        let mut out = v.f_zeros_like()?;
        for (k, val) in row.iter().enumerate() {
            out = out.f_add(&val.f_mul(&i.f_eq(k as i64)?.f_to_kind(Kind::Float)?)?)?;
        }
        Ok(out)
    };
    Tensor::f_stack(&[pick(r)?, pick(g)?, pick(b)?], 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fixed images in [0, 1] (not from the shared generator, which other tests reseed).
    fn images() -> Tensor {
        Tensor::arange(360, (Kind::Float, Device::Cpu)).f_mul_scalar(0.37).unwrap().sin().abs().view([4, 3, 6, 5])
    }

    #[test]
    fn identity_factors_change_nothing() {
        let x = images();
        let ones = Tensor::ones([4], (Kind::Float, Device::Cpu));
        for y in [adjust_brightness(&x, &ones).unwrap(), adjust_contrast(&x, &ones).unwrap(), adjust_saturation(&x, &ones).unwrap()] {
            assert!(y.allclose(&x, 1e-6, 1e-6, false));
        }
        // Hue 0 goes through HSV and back.
        let y = adjust_hue(&x, &ones.zeros_like()).unwrap();
        assert!(f64::try_from((y - &x).abs().max()).unwrap() < 1e-5);
    }

    #[test]
    fn zero_saturation_is_gray_and_full_hue_turn_is_identity() {
        let x = images();
        let z = Tensor::zeros([4], (Kind::Float, Device::Cpu));
        let g = adjust_saturation(&x, &z).unwrap();
        let gray = grayscale(&x).unwrap().expand([4, 3, 6, 5], false);
        assert!(g.allclose(&gray, 1e-6, 1e-6, false));
        // A hue shift of 1/3 maps pure red to pure green.
        let red = Tensor::from_slice(&[1f32, 0.0, 0.0]).view([1, 3, 1, 1]);
        let third = Tensor::from_slice(&[1.0f32 / 3.0]);
        let green = adjust_hue(&red, &third).unwrap();
        assert!(green.allclose(&Tensor::from_slice(&[0f32, 1.0, 0.0]).view([1, 3, 1, 1]), 1e-5, 1e-5, false), "{green}");
    }

    #[test]
    fn apply_is_seeded_in_range_and_per_image() {
        let _rng = crate::torch_rng_lock();
        let x = images();
        let j = ColorJitter::default();
        tch::manual_seed(7);
        let a = j.apply(&x).unwrap();
        tch::manual_seed(7);
        let b = j.apply(&x).unwrap();
        assert!(a.equal(&b));
        assert!(f64::try_from(a.min()).unwrap() >= 0.0 && f64::try_from(a.max()).unwrap() <= 1.0);
        assert!(!a.allclose(&x, 1e-3, 1e-3, false));
        // The same image twice in a batch gets two different jitters.
        let twice = Tensor::cat(&[x.narrow(0, 0, 1), x.narrow(0, 0, 1)], 0);
        let t = j.apply(&twice).unwrap();
        assert!(!t.get(0).allclose(&t.get(1), 1e-4, 1e-4, false));
        assert!(ColorJitter { hue: 0.7, ..j }.validate().is_err());
        assert!(ColorJitter { brightness: -1.0, ..j }.validate().is_err());
        assert!(j.apply(&Tensor::zeros([2, 1, 4, 4], (Kind::Float, Device::Cpu))).is_err());
        // Grouped: the two frames of a group get the same jitter, the next group another.
        let four = Tensor::cat(&[x.narrow(0, 0, 1), x.narrow(0, 0, 1), x.narrow(0, 0, 1), x.narrow(0, 0, 1)], 0);
        let g = j.apply_grouped(&four, 2).unwrap();
        assert!(g.get(0).equal(&g.get(1)) && g.get(2).equal(&g.get(3)));
        assert!(!g.get(0).allclose(&g.get(2), 1e-4, 1e-4, false));
        assert!(j.apply_grouped(&four, 3).is_err());
    }
}
