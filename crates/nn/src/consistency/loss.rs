//! The pseudo-Huber loss of the Consistency Policy reference (`diffusion.py::Huber_Loss`), with
//! the δ rule of improved consistency training (iCT; Song & Dhariwal, ICLR 2024).
//!
//! With the element-wise squared error e² = (pred − target)² and per-sample weights w_b,
//!   L = mean_{b,i} w_b · (√((e²)² + δ²) − δ).
//! δ = 0 gives the weighted MSE; for e² ≫ δ the loss is ≈ e² − δ, for e² ≪ δ it is ≈ e⁴/(2δ).
//!
//! **Departure from iCT, as the reference:** iCT's pseudo-Huber is √(‖x − y‖² + c²) − c on the
//! whole sample's *norm*, with c = 0.00054·√d. The reference applies the formula to each
//! element's squared error instead (its `mse ** 2` is (e²)²), and keeps iCT's c = 0.00054·√d,
//! d = T·D, as δ. This port follows the reference, since the teacher and student results are
//! quoted from it.
use tch::{Kind, Tensor};

use super::per_sample;

/// iCT's constant: c = 0.00054·√d.
pub const ICT_DELTA_PER_SQRT_DIM: f64 = 0.00054;

/// iCT's δ = 0.00054·√d for samples shaped like `x`, d = the product of all but the first
/// dimension (T·D for an action chunk).
///
/// # Shapes
/// - `x`: (B, …).
pub fn ict_delta(x: &Tensor) -> f64 {
    let d: i64 = x.size().iter().skip(1).product();
    ICT_DELTA_PER_SQRT_DIM * (d as f64).sqrt()
}

/// The reference's pseudo-Huber loss, mean-reduced (see the [module docs](self)).
///
/// `delta` must be ≥ 0 (resolve the reference's "−1 = iCT" sentinel with [`ict_delta`] first);
/// δ = 0 is computed as the plain squared error, whose gradient at e = 0 is 0 rather than the NaN
/// of √(e⁴) there.
///
/// # Shapes
/// - `pred`, `target`: (B, …), the same shape;
/// - `weights`: (B,), optional;
/// - returns a 0-d float tensor.
///
/// # Errors
/// Different shapes, a negative or non-finite δ, weights of the wrong size, or a libtorch error.
pub fn pseudo_huber(pred: &Tensor, target: &Tensor, delta: f64, weights: Option<&Tensor>) -> anyhow::Result<Tensor> {
    if pred.size() != target.size() {
        anyhow::bail!("pseudo-Huber: pred {:?} and target {:?} differ in shape", pred.size(), target.size());
    }
    if !(delta.is_finite() && delta >= 0.0) {
        anyhow::bail!("pseudo-Huber: δ must be finite and >= 0, got {delta}");
    }
    let e2 = pred.f_sub(target)?.f_square()?;
    let mut loss = if delta == 0.0 { e2 } else { e2.f_square()?.f_add_scalar(delta * delta)?.f_sqrt()?.f_sub_scalar(delta)? };
    if let Some(w) = weights {
        if w.size() != [pred.size()[0]] {
            anyhow::bail!("pseudo-Huber: weights must be (B,) = ({},), got {:?}", pred.size()[0], w.size());
        }
        loss = loss.f_mul(&per_sample(w, &loss)?)?;
    }
    Ok(loss.f_mean(Kind::Float)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn scalar(t: &Tensor) -> f64 {
        t.double_value(&[])
    }

    #[test]
    fn delta_zero_is_the_mse() {
        let p = Tensor::from_slice(&[0.0f32, 1.0, -2.0, 0.5]).reshape([2, 2, 1]);
        let t = Tensor::from_slice(&[0.5f32, 1.0, 1.0, 0.0]).reshape([2, 2, 1]);
        let mse = p.mse_loss(&t, tch::Reduction::Mean);
        assert!((scalar(&pseudo_huber(&p, &t, 0.0, None).unwrap()) - scalar(&mse)).abs() < 1e-7);
    }

    #[test]
    fn limits_for_large_and_small_errors() {
        let delta = 1e-3;
        let zero = Tensor::zeros([1, 1], (Kind::Double, Device::Cpu));
        // e² = 4 ≫ δ: L ≈ e² − δ.
        let big = Tensor::full([1, 1], 2.0, (Kind::Double, Device::Cpu));
        let l = scalar(&pseudo_huber(&big, &zero, delta, None).unwrap());
        assert!((l - (4.0 - delta)).abs() < 1e-6, "{l}");
        // e² = 1e-5 ≪ δ: L ≈ e⁴/(2δ) = 5e-8.
        let small = Tensor::full([1, 1], 1e-5f64.sqrt(), (Kind::Double, Device::Cpu));
        let l = scalar(&pseudo_huber(&small, &zero, delta, None).unwrap());
        assert!((l / 5e-8 - 1.0).abs() < 1e-3, "{l}");
        // Zero error: zero loss.
        assert_eq!(scalar(&pseudo_huber(&zero, &zero, delta, None).unwrap()), 0.0);
    }

    #[test]
    fn weights_scale_each_sample_and_ict_delta_uses_t_times_d() {
        let p = Tensor::ones([2, 16, 2], (Kind::Float, Device::Cpu));
        let t = Tensor::zeros([2, 16, 2], (Kind::Float, Device::Cpu));
        let w = Tensor::from_slice(&[1.0f32, 3.0]);
        let l = scalar(&pseudo_huber(&p, &t, 0.0, Some(&w)).unwrap());
        assert!((l - 2.0).abs() < 1e-6, "mean of 1 and 3, got {l}");
        assert!((ict_delta(&p) - 0.00054 * 32f64.sqrt()).abs() < 1e-12);
        assert!(pseudo_huber(&p, &t, -1.0, None).is_err(), "the −1 sentinel must be resolved first");
        assert!(pseudo_huber(&p, &t.narrow(1, 0, 8), 0.0, None).is_err());
        assert!(pseudo_huber(&p, &t, 0.0, Some(&Tensor::ones([3], (Kind::Float, Device::Cpu)))).is_err());
    }

    #[test]
    fn delta_zero_has_a_finite_gradient_at_zero_error() {
        let p = Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let t = Tensor::zeros([1, 2], (Kind::Float, Device::Cpu));
        pseudo_huber(&p, &t, 0.0, None).unwrap().backward();
        assert_eq!(p.grad().abs().sum(Kind::Float).double_value(&[]), 0.0);
    }
}
