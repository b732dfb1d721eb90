//! Warm start of the Consistency Policy student from its EDM teacher (Prasad et al., RSS 2024;
//! the reference's `base_workspace.load_payload(update_dict_dim=dsed)`).
//!
//! The student's U-Net conditions every residual block on cond = [emb(t) ‖ emb(s) ‖ global]
//! instead of the teacher's [emb(t) ‖ global], so each FiLM `cond_encoder.1.weight`
//! (out·(1 + scale), dsed + G) becomes (out·(1 + scale), 2·dsed + G). The reference inserts
//! **zero columns** for emb(s) between the emb(t) and the global columns:
//!   W_student = [W[:, :dsed] ‖ 0 ‖ W[:, dsed:]],
//! and copies every other tensor (the shared step encoder, convolutions, biases) unchanged. The
//! warm-started student then computes g(x, t, s) = D_teacher(x, t) for every s.
use std::collections::BTreeMap;

use tch::Tensor;

/// The suffix of the FiLM conditioning weights that take the stop-time columns.
pub const COND_WEIGHT_SUFFIX: &str = "cond_encoder.1.weight";

/// Inserts `dsed` zero columns after the first `dsed` (the emb(t) block) of a FiLM weight.
///
/// # Shapes
/// - `weight`: (O, dsed + G); returns (O, 2·dsed + G), same kind and device.
///
/// # Errors
/// A weight that is not 2-D or has fewer than `dsed` columns, or a non-positive `dsed`.
pub fn widen_cond_weight(weight: &Tensor, dsed: i64) -> anyhow::Result<Tensor> {
    let size = weight.size();
    if dsed <= 0 || size.len() != 2 || size[1] < dsed {
        anyhow::bail!("a FiLM cond weight (O, dsed + G) with dsed = {dsed} was expected, got shape {size:?}");
    }
    let zeros = Tensor::f_zeros([size[0], dsed], (weight.kind(), weight.device()))?;
    let (emb_t, rest) = (weight.f_narrow(1, 0, dsed)?, weight.f_narrow(1, dsed, size[1] - dsed)?);
    Ok(Tensor::f_cat(&[emb_t, zeros, rest], 1)?)
}

/// The student's initial state dict from the teacher's: every `…cond_encoder.1.weight` widened
/// by [`widen_cond_weight`], every other tensor copied. Load it into the student's `VarStore`
/// with [`crate::nn::load_into`].
///
/// # Errors
/// No `cond_encoder.1.weight` at all (not a U-Net state dict), or one that cannot be widened.
pub fn student_state_from_teacher(teacher: &BTreeMap<String, Tensor>, dsed: i64) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let mut widened = 0usize;
    let mut out = BTreeMap::new();
    for (name, t) in teacher {
        let v = if name.ends_with(COND_WEIGHT_SUFFIX) {
            widened += 1;
            widen_cond_weight(t, dsed).map_err(|e| e.context(format!("widening {name}")))?
        } else {
            t.f_detach_copy()?
        };
        out.insert(name.clone(), v);
    }
    if widened == 0 {
        anyhow::bail!("the teacher state dict has no `{COND_WEIGHT_SUFFIX}` tensor: not a ConditionalUnet1D");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn widened_weight_ignores_the_stop_time_and_keeps_the_rest() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let w = Tensor::arange(2 * 5, (Kind::Float, Device::Cpu)).reshape([2, 5]); // dsed 3, G 2
        let ww = widen_cond_weight(&w, 3).unwrap();
        assert_eq!(ww.size(), vec![2, 8]);
        assert!(ww.narrow(1, 0, 3).equal(&w.narrow(1, 0, 3)) && ww.narrow(1, 6, 2).equal(&w.narrow(1, 3, 2)));
        assert_eq!(ww.narrow(1, 3, 3).abs().sum(Kind::Float).double_value(&[]), 0.0);
        // [emb_t ‖ emb_s ‖ g]·Wᵀ = [emb_t ‖ g]·Wᵀ for any emb_s.
        let (et, es, g) = (
            Tensor::randn([1, 3], (Kind::Float, Device::Cpu)),
            Tensor::randn([1, 3], (Kind::Float, Device::Cpu)),
            Tensor::randn([1, 2], (Kind::Float, Device::Cpu)),
        );
        let student = Tensor::cat(&[&et, &es, &g], 1).matmul(&ww.tr());
        let teacher = Tensor::cat(&[&et, &g], 1).matmul(&w.tr());
        assert!(student.allclose(&teacher, 1e-6, 1e-6, false));
        assert!(widen_cond_weight(&w, 6).is_err() && widen_cond_weight(&w.reshape([10]), 3).is_err());
    }

    #[test]
    fn state_dict_widens_only_the_film_weights() {
        let mut teacher = BTreeMap::new();
        teacher.insert("mid_modules.0.cond_encoder.1.weight".to_string(), Tensor::ones([4, 6], (Kind::Float, Device::Cpu)));
        teacher.insert("mid_modules.0.cond_encoder.1.bias".to_string(), Tensor::ones([4], (Kind::Float, Device::Cpu)));
        teacher.insert("diffusion_step_encoder.1.weight".to_string(), Tensor::ones([16, 4], (Kind::Float, Device::Cpu)));
        let s = student_state_from_teacher(&teacher, 4).unwrap();
        assert_eq!(s["mid_modules.0.cond_encoder.1.weight"].size(), vec![4, 10]);
        assert_eq!(s["mid_modules.0.cond_encoder.1.bias"].size(), vec![4]);
        assert_eq!(s["diffusion_step_encoder.1.weight"].size(), vec![16, 4], "the shared step encoder is unchanged");
        teacher.remove("mid_modules.0.cond_encoder.1.weight");
        assert!(student_state_from_teacher(&teacher, 4).is_err());
    }

    #[test]
    fn a_warm_started_student_unet_equals_the_teacher_for_any_stop_time() {
        use crate::nn::{load_into, ConditionalUnet1D, ConditionalUnet1DConfig};
        use tch::nn::VarStore;
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(17);
        let cfg = crate::consistency::testing::tiny_unet(6);
        let tvs = VarStore::new(Device::Cpu);
        let teacher = ConditionalUnet1D::new(&tvs.root(), &cfg).unwrap();
        let mut svs = VarStore::new(Device::Cpu);
        let student = ConditionalUnet1D::new(&svs.root(), &ConditionalUnet1DConfig { stop_time_cond: true, ..cfg.clone() }).unwrap();
        let state = student_state_from_teacher(&tvs.variables().into_iter().collect(), 8).unwrap();
        load_into(&mut svs, &state, "").unwrap();
        let x = Tensor::randn([3, 4, 2], (Kind::Float, Device::Cpu));
        let g = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
        let t = Tensor::from_slice(&[250.0f32 * 80f32.ln(), 0.0, -500.0]);
        let want = teacher.forward(&x, &t, Some(&g)).unwrap();
        for s in [250.0f32 * 0.02f32.ln(), -3.0, 0.0, 700.0] {
            let got = student.forward_with_stop_time(&x, &t, &Tensor::from(s), Some(&g)).unwrap();
            assert!(got.allclose(&want, 1e-5, 1e-6, false), "s = {s}: {}", (&got - &want).abs().max().double_value(&[]));
        }
        let per_sample = Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
        assert!(student.forward_with_stop_time(&x, &t, &per_sample, Some(&g)).unwrap().allclose(&want, 1e-5, 1e-6, false));
    }
}
