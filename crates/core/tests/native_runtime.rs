//! The libtorch-free runtime (`diffpolicy::runtime`) against the tch policies on the same
//! checkpoints and the same noise: whole action chunks to the sampler tolerance in f32, within
//! stated bounds in bf16 and int8; the kinds and networks it does not run are refused by name.
use std::path::PathBuf;

use diffpolicy::fixtures::{check_close_f32, tol};
use diffpolicy::runtime::policy::{LoadOptions, NativePolicy};
use diffpolicy::runtime::{Backend, Precision};
use diffpolicy::train::saved;

mod common;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/checkpoints_v1").join(name)
}

#[test]
fn native_chunks_match_tch_on_the_same_noise() {
    for (name, steps) in [("diffusion", 0), ("diffusion", 7), ("diffusion_ddim", 0), ("bc_mse", 0), ("consistency", 0), ("consistency", 1), ("transformer", 0), ("transformer", 5)] {
        let ckpt = data(&format!("{name}.safetensors"));
        let (policy, cfg, _) = saved::load_policy(&ckpt, true).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        let native = NativePolicy::load(&ckpt, &LoadOptions::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(native.ema, cfg.train.use_ema, "{name}: the EMA weights are the ones run");
        let (b, h, to) = (3usize, native.horizon, native.n_obs_steps);
        let (d, da) = (native.obs_dim, native.action_dim);
        let obs: Vec<f32> = (0..b * to * d).map(|i| ((i * 37 % 11) as f32 / 5.0 - 1.0) * 0.7).collect();
        // x_T and at most one z per training timestep.
        let noise = common::chunk_draws(native.scheduler().config().num_train_timesteps + 1, b * h * da, 11);
        let steps_used = if steps == 0 { cfg.eval.num_inference_steps } else { steps };
        let (want_pred, tch_left) = common::policy_chunk(&policy, &obs, b, steps_used, &noise);

        for precision in [Precision::F32, Precision::Bf16, Precision::Int8] {
            for backend in [Backend::Native, Backend::GemmCrate] {
                if backend == Backend::GemmCrate && precision != Precision::F32 {
                    continue;
                }
                let native = NativePolicy::load(&ckpt, &LoadOptions { precision, backend, threads: 2, prefer_ema: true }).unwrap();
                let (got, native_left) = common::native_chunk(&native, &obs, b, steps_used, &noise);
                // The same draws were consumed: x_T, then one z per stochastic step.
                assert_eq!(native_left, tch_left, "{name}: native and tch drew the same number of times");
                let bound = match precision {
                    Precision::F32 => tol::SAMPLER,
                    // Reported, with what they do to closed-loop scores, in docs/PERFORMANCE.md.
                    Precision::Bf16 => 5e-2,
                    Precision::Int8 => 1e-1,
                };
                let dev = check_close_f32(&format!("{name} steps {steps} {precision:?} {backend:?}"), &got, &want_pred, bound)
                    .unwrap_or_else(|e| panic!("{e}"));
                println!("{name} steps {steps_used} {precision:?} {backend:?}: {dev}");
            }
        }
    }
}

#[test]
fn what_the_runtime_does_not_run_is_refused_by_name() {
    for (name, what) in [("edm", "policy.kind"), ("ibc", "policy.kind"), ("lstm_gmm", "policy.kind")] {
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

#[test]
fn a_policy_runs_on_the_engine_selected_and_evaluates_the_same_on_both() {
    use diffpolicy::policy::{Runtime, RuntimeSelection};
    let ckpt = data("diffusion.safetensors");
    let (mut policy, mut cfg, _) = saved::load_policy(&ckpt, true).unwrap();
    // auto: native, after matching tch on its probe chunk.
    let info = policy.select_runtime(&ckpt, &RuntimeSelection::default()).unwrap();
    assert_eq!((info.runtime, policy.engine().0), ("native", "native"), "{info}");
    // bf16 needs an explicit --runtime native; tch runs f32 only.
    for runtime in [Runtime::Auto, Runtime::Tch] {
        let sel = RuntimeSelection { runtime, precision: Precision::Bf16, ..Default::default() };
        assert!(policy.select_runtime(&ckpt, &sel).unwrap_err().to_string().contains("--runtime native"));
    }
    // auto falls back to tch, saying why; native is refused, naming what is missing.
    let eckpt = data("edm.safetensors");
    let (mut edm, _, _) = saved::load_policy(&eckpt, true).unwrap();
    let info = edm.select_runtime(&eckpt, &RuntimeSelection::default()).unwrap();
    assert_eq!(info.runtime, "tch");
    assert!(info.reason.contains("policy.kind"), "{info}");
    let native_only = RuntimeSelection { runtime: Runtime::Native, ..Default::default() };
    assert!(format!("{:#}", edm.select_runtime(&eckpt, &native_only).unwrap_err()).contains("policy.kind"));
    // The transformer runs natively too (auto, after its probe).
    let tckpt = data("transformer.safetensors");
    let (mut transformer, _, _) = saved::load_policy(&tckpt, true).unwrap();
    assert_eq!(transformer.select_runtime(&tckpt, &RuntimeSelection::default()).unwrap().runtime, "native");

    // The same seeded closed-loop evaluation on both engines: the same noise, the same episodes.
    cfg.eval.episodes = 6;
    cfg.eval.num_inference_steps = 8;
    let dir = tempfile::tempdir().unwrap();
    let mut reports = Vec::new();
    for runtime in [Runtime::Tch, Runtime::Native] {
        policy.select_runtime(&ckpt, &RuntimeSelection { runtime, ..Default::default() }).unwrap();
        let r = diffpolicy::jobs::evaluate_checkpoint(&policy, &ckpt, &dir.path().join(runtime.name()), &cfg, true).unwrap();
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join(runtime.name()).join("eval.json")).unwrap()).unwrap();
        assert_eq!(json["runtime"], runtime.name(), "eval.json says which engine ran");
        assert!(json["cpu"].as_str().is_some_and(|c| c.contains("kernel path")), "and on which CPU: {}", json["cpu"]);
        reports.push((r.summary(), json));
    }
    println!("tch: {}\nnative: {}", reports[0].0, reports[1].0);
    let strip = |v: &serde_json::Value| {
        let mut v = v.clone();
        for k in ["wall_s", "policy_s", "runtime", "cpu"] {
            v[k] = serde_json::Value::Null;
        }
        v["plots"] = serde_json::Value::Null;
        v
    };
    let (a, b) = (strip(&reports[0].1), strip(&reports[1].1));
    assert_eq!(a["episodes"], b["episodes"], "the same outcomes, episode by episode");
}

#[test]
fn the_consistency_student_samples_the_same_on_both_engines_in_every_setting() {
    use diffpolicy::policy::{Runtime, RuntimeSelection, Sampling};
    let ckpt = data("consistency.safetensors");
    let (b, to) = (2usize, 2usize);
    for name in ["cm-1", "cm-3", "cms-1", "cms-3"] {
        let s = Sampling::parse(name).unwrap();
        let mut chunks = Vec::new();
        for runtime in [Runtime::Tch, Runtime::Native] {
            let (mut policy, _, _) = saved::load_policy(&ckpt, true).unwrap();
            policy.select_runtime(&ckpt, &RuntimeSelection { runtime, ..Default::default() }).unwrap();
            let steps = policy.apply_sampling(&s, 0).unwrap();
            let (h, da, d) = (policy.cfg.horizon, policy.action_dim, policy.obs_dim);
            let obs: Vec<f32> = (0..b * to * d).map(|i| (i as f32 * 0.37).sin()).collect();
            chunks.push(common::policy_chunk(&policy, &obs, b, steps, &common::chunk_draws(4, b * h * da, 5)));
            assert_eq!(policy.engine().0, runtime.name());
        }
        assert_eq!(chunks[0].1, chunks[1].1, "{name}: the same number of draws");
        let dev = check_close_f32(name, &chunks[1].0, &chunks[0].0, tol::SAMPLER).unwrap_or_else(|e| panic!("{e}"));
        println!("{name}: {dev}");
    }
}
