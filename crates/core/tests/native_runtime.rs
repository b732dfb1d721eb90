//! The libtorch-free runtime (`diffpolicy::runtime`) against the tch policies on the same
//! checkpoints and the same noise: whole action chunks to the sampler tolerance in f32, within
//! stated bounds in bf16 and int8; the kinds and networks it does not run are refused by name.
use std::path::PathBuf;

use diffpolicy::diffusion::ReplayNoise;
use diffpolicy::fixtures::{check_close_f32, tol};
use diffpolicy::runtime::policy::{GaussianNoise, LoadOptions, NativePolicy};
use diffpolicy::runtime::{Backend, Precision};
use diffpolicy::train::saved;
use tch::Tensor;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/checkpoints_v1").join(name)
}

/// `count` draws of `len` standard-normal values.
fn draws(count: usize, len: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut g = GaussianNoise::new(seed);
    (0..count)
        .map(|_| {
            let mut v = vec![0.0f32; len];
            g.fill(&mut v);
            v
        })
        .collect()
}

#[test]
fn native_chunks_match_tch_on_the_same_noise() {
    for (name, steps) in [("diffusion", 0), ("diffusion", 7), ("diffusion_ddim", 0), ("bc_mse", 0)] {
        let ckpt = data(&format!("{name}.safetensors"));
        let (policy, cfg, _) = saved::load_policy(&ckpt, true).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        let native = NativePolicy::load(&ckpt, &LoadOptions::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(native.ema, cfg.train.use_ema, "{name}: the EMA weights are the ones run");
        let (b, h, to) = (3usize, native.horizon, native.n_obs_steps);
        let (d, da) = (native.obs_dim, native.action_dim);
        let obs: Vec<f32> = (0..b * to * d).map(|i| ((i * 37 % 11) as f32 / 5.0 - 1.0) * 0.7).collect();
        // x_T and at most one z per training timestep.
        let noise = draws(native.scheduler().config().num_train_timesteps + 1, b * h * da, 11);
        let steps_used = if steps == 0 { cfg.eval.num_inference_steps } else { steps };

        let mut replay = ReplayNoise::new(noise.iter().map(|v| Tensor::from_slice(v).reshape([b as i64, h as i64, da as i64])).collect());
        let obs_t = Tensor::from_slice(&obs).reshape([b as i64, to as i64, d as i64]);
        let want = policy.predict_action(&obs_t, None, steps_used, &mut replay).expect("tch chunk");
        let want_pred = Vec::<f32>::try_from(&want.action_pred.flatten(0, -1).contiguous()).unwrap_or_else(|e| panic!("{name}: {e}"));

        for precision in [Precision::F32, Precision::Bf16, Precision::Int8] {
            for backend in [Backend::Native, Backend::GemmCrate] {
                if backend == Backend::GemmCrate && precision != Precision::F32 {
                    continue;
                }
                let native = NativePolicy::load(&ckpt, &LoadOptions { precision, backend, threads: 2, prefer_ema: true }).unwrap();
                let mut it = noise.iter();
                let got = native
                    .predict_action(&obs, b, steps_used, &mut |z: &mut [f32]| z.copy_from_slice(it.next().expect("enough draws")))
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
                // The same draws were consumed: x_T, then one z per stochastic step.
                assert_eq!(it.len(), replay.remaining(), "{name}: native and tch drew the same number of times");
                let bound = match precision {
                    Precision::F32 => tol::SAMPLER,
                    // Reported, with what they do to closed-loop scores, in docs/PERFORMANCE.md.
                    Precision::Bf16 => 5e-2,
                    Precision::Int8 => 1e-1,
                };
                let dev = check_close_f32(&format!("{name} steps {steps} {precision:?} {backend:?}"), &got.action_pred, &want_pred, bound)
                    .unwrap_or_else(|e| panic!("{e}"));
                println!("{name} steps {steps_used} {precision:?} {backend:?}: {dev}");
                assert_eq!(got.action.len(), b * native.n_action_steps * da);
            }
        }
    }
}

#[test]
fn what_the_runtime_does_not_run_is_refused_by_name() {
    for (name, what) in [("transformer", "policy.network"), ("edm", "policy.kind"), ("ibc", "policy.kind"), ("lstm_gmm", "policy.kind")] {
        let err = NativePolicy::load(&data(&format!("{name}.safetensors")), &LoadOptions::default()).unwrap_err().to_string();
        assert!(err.contains(what) && err.contains("--runtime tch"), "{name}: {err}");
    }
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("x.safetensors");
    std::fs::write(&bad, b"not a checkpoint").unwrap();
    let err = NativePolicy::load(&bad, &LoadOptions::default()).unwrap_err().to_string();
    assert!(err.contains("x.safetensors"), "{err}");
    let err = NativePolicy::load(&dir.path().join("missing.safetensors"), &LoadOptions::default()).unwrap_err().to_string();
    assert!(err.contains("missing.safetensors"), "{err}");
}
