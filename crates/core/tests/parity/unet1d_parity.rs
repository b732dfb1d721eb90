//! Parity of `ConditionalUnet1D` with `diffusion_policy`'s PyTorch module, on the golden fixture
//! `unet1d_small.{json,safetensors}` (config read from the JSON, weights under `model.`), plus
//! parameter counts for the Push-T low-dim network and input-validation errors.
use diffpolicy::fixtures::{check_close, fixture, tol};
use diffpolicy::nn::{count_parameters, load_into, read_safetensors, ConditionalUnet1D, ConditionalUnet1DConfig, NnError};
use std::collections::BTreeMap;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

type R<T> = Result<T, Box<dyn std::error::Error>>;

struct Fixture {
    cfg: ConditionalUnet1DConfig,
    params: i64,
    tensors: BTreeMap<String, Tensor>,
}

fn load_fixture(stem: &str) -> R<Fixture> {
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture(&format!("{stem}.json"))?)?)?;
    let cfg: ConditionalUnet1DConfig = serde_json::from_value(json["config"].clone())?;
    let params = json["params"].as_i64().ok_or("fixture JSON lacks an integer `params`")?;
    let tensors = read_safetensors(fixture(&format!("{stem}.safetensors"))?)?;
    Ok(Fixture { cfg, params, tensors })
}

fn get<'a>(f: &'a Fixture, k: &str) -> R<&'a Tensor> {
    f.tensors.get(k).ok_or_else(|| format!("fixture lacks `{k}`").into())
}

fn build(f: &Fixture) -> R<(VarStore, ConditionalUnet1D)> {
    let mut vs = VarStore::new(Device::Cpu);
    let net = ConditionalUnet1D::new(&vs.root(), &f.cfg)?;
    let report = load_into(&mut vs, &f.tensors, "model.")?;
    assert_eq!(report.loaded, vs.variables().len());
    assert!(report.ignored.iter().all(|k| k.starts_with("io.")), "ignored non-io keys: {:?}", report.ignored);
    Ok((vs, net))
}

#[test]
fn unet1d_small_matches_reference_output() -> R<()> {
    let f = load_fixture("unet1d_small")?;
    let (_vs, net) = build(&f)?;
    let (sample, ts, gc, want) = (get(&f, "io.sample")?, get(&f, "io.timestep")?, get(&f, "io.global_cond")?, get(&f, "io.output")?);
    assert_eq!(ts.kind(), Kind::Int64);
    let got = tch::no_grad(|| net.forward(sample, ts, Some(gc)))?;
    check_close("unet1d_small vs diffusion_policy", &got, want, tol::FORWARD)?;
    Ok(())
}

#[test]
fn unet1d_small_param_count_and_names() -> R<()> {
    let f = load_fixture("unet1d_small")?;
    let vs = VarStore::new(Device::Cpu);
    let _net = ConditionalUnet1D::new(&vs.root(), &f.cfg)?;
    assert_eq!(count_parameters(&vs), f.params, "parameter count differs from the fixture JSON's `params`");
    // Names: exactly the fixture's `model.*` keys, with identical shapes.
    let ours: BTreeMap<String, Vec<i64>> = vs.variables().into_iter().map(|(k, v)| (k, v.size())).collect();
    let theirs: BTreeMap<String, Vec<i64>> =
        f.tensors.iter().filter_map(|(k, v)| k.strip_prefix("model.").map(|k| (k.to_string(), v.size()))).collect();
    assert_eq!(ours, theirs);
    Ok(())
}

#[test]
fn timestep_broadcast_and_float_timesteps_agree() -> R<()> {
    let f = load_fixture("unet1d_small")?;
    let (_vs, net) = build(&f)?;
    let (sample, gc) = (get(&f, "io.sample")?, get(&f, "io.global_cond")?);
    let b = sample.size()[0];
    tch::no_grad(|| -> R<()> {
        let full = net.forward(sample, &Tensor::full([b], 7, (Kind::Int64, Device::Cpu)), Some(gc))?;
        let scalar = net.forward(sample, &Tensor::from(7i64), Some(gc))?;
        let one = net.forward(sample, &Tensor::from_slice(&[7i64]), Some(gc))?;
        let float = net.forward(sample, &Tensor::from_slice(&[7.0f32]), Some(gc))?;
        assert_eq!(full, scalar);
        assert_eq!(full, one);
        assert_eq!(full, float);
        // A different timestep must change the output (the step embedding is wired in).
        let other = net.forward(sample, &Tensor::from(70i64), Some(gc))?;
        assert!((&other - &full).abs().max().double_value(&[]) > 1e-4);
        Ok(())
    })
}

#[test]
fn bad_inputs_are_clear_errors() -> R<()> {
    let f = load_fixture("unet1d_small")?;
    let (_vs, net) = build(&f)?;
    let (sample, ts, gc) = (get(&f, "io.sample")?, get(&f, "io.timestep")?, get(&f, "io.global_cond")?);
    let (b, da, g) = (sample.size()[0], f.cfg.input_dim, f.cfg.global_cond_dim.ok_or("fixture has no global cond")?);
    let factor = f.cfg.horizon_factor();
    let odd = Tensor::zeros([b, factor * 3 + 1, da], (Kind::Float, Device::Cpu));
    match net.forward(&odd, ts, Some(gc)) {
        Err(NnError::Horizon { horizon, factor: fct, .. }) => assert_eq!((horizon, fct), (factor * 3 + 1, factor)),
        other => panic!("expected a horizon error, got {other:?}"),
    }
    let e = net.forward(&odd, ts, Some(gc)).unwrap_err().to_string();
    assert!(e.contains("divisible"), "{e}");
    let wrong_c = Tensor::zeros([b, 16, da + 1], (Kind::Float, Device::Cpu));
    assert!(matches!(net.forward(&wrong_c, ts, Some(gc)), Err(NnError::Shape { name: "sample", .. })));
    assert!(matches!(net.forward(&sample.flatten(0, 1), ts, Some(gc)), Err(NnError::Shape { name: "sample", .. })));
    assert!(matches!(net.forward(sample, &Tensor::zeros([b + 1], (Kind::Int64, Device::Cpu)), Some(gc)), Err(NnError::Shape { name: "timestep", .. })));
    assert!(matches!(net.forward(sample, &Tensor::zeros([b, 1], (Kind::Int64, Device::Cpu)), Some(gc)), Err(NnError::Shape { name: "timestep", .. })));
    let bad_gc = Tensor::zeros([b, g + 1], (Kind::Float, Device::Cpu));
    assert!(matches!(net.forward(sample, ts, Some(&bad_gc)), Err(NnError::Shape { name: "global_cond", .. })));
    assert!(matches!(net.forward(sample, ts, None), Err(NnError::Config(_))));
    Ok(())
}

#[test]
fn config_json_defaults_and_unknown_fields() -> R<()> {
    let cfg: ConditionalUnet1DConfig = serde_json::from_str(r#"{"input_dim": 2, "global_cond_dim": 40}"#)?;
    assert_eq!(cfg, ConditionalUnet1DConfig::new(2, Some(40)));
    assert_eq!((cfg.diffusion_step_embed_dim, cfg.down_dims.clone(), cfg.kernel_size, cfg.n_groups, cfg.cond_predict_scale), (256, vec![256, 512, 1024], 3, 8, false));
    assert!(serde_json::from_str::<ConditionalUnet1DConfig>(r#"{"input_dim": 2, "kernel": 5}"#).is_err());
    // Invalid values are rejected at construction.
    let vs = VarStore::new(Device::Cpu);
    let mut bad = ConditionalUnet1DConfig::new(2, None);
    bad.kernel_size = 4;
    assert!(matches!(ConditionalUnet1D::new(&vs.root(), &bad), Err(NnError::Config(_))));
    let mut bad = ConditionalUnet1DConfig::new(2, None);
    bad.down_dims = vec![12, 24];
    assert!(matches!(ConditionalUnet1D::new(&vs.root(), &bad), Err(NnError::Config(_))), "12 channels / 8 groups must fail");
    Ok(())
}

/// The Push-T low-dim network (input 2, global cond 40, dims 256/512/1024, kernel 5, FiLM scale):
/// 63,554,434 parameters with a 128-wide step embedding (the yaml's) and 65,783,298 with 256
/// (verified by running the reference).
#[test]
fn pusht_lowdim_param_counts() -> R<()> {
    for (dsed, want) in [(128, 63_554_434i64), (256, 65_783_298)] {
        let vs = VarStore::new(Device::Cpu);
        let _net = ConditionalUnet1D::new(&vs.root(), &ConditionalUnet1DConfig::pusht_lowdim(dsed))?;
        assert_eq!(count_parameters(&vs), want, "dsed {dsed}");
        if dsed == 256 {
            let v = vs.variables();
            assert_eq!(v["mid_modules.0.cond_encoder.1.weight"].size(), vec![2048, 296]);
            assert_eq!(v["up_modules.0.0.blocks.0.block.0.weight"].size(), vec![512, 2048, 5]);
            assert_eq!(v["up_modules.1.2.conv.weight"].size(), vec![256, 256, 4]);
            assert!(!v.contains_key("down_modules.2.2.conv.weight"), "the last down level has no Downsample");
            assert!(!v.contains_key("down_modules.1.1.residual_conv.weight"));
        }
    }
    Ok(())
}

/// The module doc example, run here as well as a doctest.
#[test]
fn doc_example_shapes() -> R<()> {
    let mut cfg = ConditionalUnet1DConfig::new(2, Some(10));
    cfg.diffusion_step_embed_dim = 16;
    cfg.down_dims = vec![16, 32];
    cfg.kernel_size = 5;
    cfg.cond_predict_scale = true;
    let vs = VarStore::new(Device::Cpu);
    let net = ConditionalUnet1D::new(&vs.root(), &cfg)?;
    let sample = Tensor::randn([4, 8, 2], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[0i64, 5, 50, 99]);
    let obs = Tensor::randn([4, 10], (Kind::Float, Device::Cpu));
    assert_eq!(net.forward(&sample, &t, Some(&obs))?.size(), vec![4, 8, 2]);
    assert!(net.forward(&Tensor::zeros([4, 7, 2], (Kind::Float, Device::Cpu)), &t, Some(&obs)).is_err());
    // Gradients reach every parameter (no detached branch).
    let out = net.forward(&sample, &t, Some(&obs))?;
    out.square().mean(Kind::Float).backward();
    for (k, v) in vs.variables() {
        assert!(v.grad().defined(), "no gradient for {k}");
    }
    // Local conditioning (no reference fixture: shapes only).
    let mut lcfg = cfg.clone();
    lcfg.local_cond_dim = Some(3);
    let lvs = VarStore::new(Device::Cpu);
    let lnet = ConditionalUnet1D::new(&lvs.root(), &lcfg)?;
    let lc = Tensor::randn([4, 8, 3], (Kind::Float, Device::Cpu));
    assert_eq!(lnet.forward_with_local_cond(&sample, &t, Some(&lc), Some(&obs))?.size(), vec![4, 8, 2]);
    assert!(lvs.variables().contains_key("local_cond_encoder.1.cond_encoder.1.weight"));
    Ok(())
}
