//! Parity of `TransformerForDiffusion` with `diffusion_policy`'s PyTorch module, on the golden
//! fixture `transformer_small.{json,safetensors}` (config read from the JSON, weights and the
//! `mask`/`memory_mask` buffers under `model.`), plus its masks, optimizer groups, parameter
//! count, dropout modes, variants and input-validation errors. Every fixture-driven test follows
//! the variant the fixture's JSON describes (encoder-only, with or without observations, causal
//! or not, MLP or Transformer condition encoder), so the suite runs on other fixtures of the form.
use diffpolicy::fixtures::{check_close, fixture, tol};
use diffpolicy::nn::{
    causal_mask, load_into, memory_mask, read_safetensors, save_safetensors_atomic, NnError, StateDictError, TransformerForDiffusion,
    TransformerForDiffusionConfig,
};
use diffpolicy::nn::optim::{AdamW, AdamWConfig};
use std::collections::BTreeMap;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

type R<T> = Result<T, Box<dyn std::error::Error>>;

struct Fixture {
    cfg: TransformerForDiffusionConfig,
    tensors: BTreeMap<String, Tensor>,
}

fn load_fixture(stem: &str) -> R<Fixture> {
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture(&format!("{stem}.json"))?)?)?;
    let cfg: TransformerForDiffusionConfig = serde_json::from_value(json["config"].clone())?;
    let tensors = read_safetensors(fixture(&format!("{stem}.safetensors"))?)?;
    Ok(Fixture { cfg, tensors })
}

fn get<'a>(f: &'a Fixture, k: &str) -> R<&'a Tensor> {
    f.tensors.get(k).ok_or_else(|| format!("fixture lacks `{k}`").into())
}

fn build(f: &Fixture) -> R<(VarStore, TransformerForDiffusion)> {
    let mut vs = VarStore::new(Device::Cpu);
    let net = TransformerForDiffusion::new(&vs.root(), &f.cfg)?;
    let report = load_into(&mut vs, &f.tensors, "model.")?;
    assert_eq!(report.loaded, vs.variables().len());
    assert!(report.ignored.iter().all(|k| k.starts_with("io.")), "ignored non-io keys: {:?}", report.ignored);
    Ok((vs, net))
}

fn cond_of(f: &Fixture) -> R<Option<&Tensor>> {
    Ok(if f.cfg.cond_dim > 0 { Some(get(f, "io.cond")?) } else { None })
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn transformer_small_matches_reference_output() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let (_vs, net) = build(&f)?;
    let (sample, ts, want) = (get(&f, "io.sample")?, get(&f, "io.timestep")?, get(&f, "io.output")?);
    let cond = cond_of(&f)?;
    let got = tch::no_grad(|| net.forward(sample, ts, cond))?;
    check_close("transformer_small vs diffusion_policy", &got, want, tol::FORWARD)?;
    Ok(())
}

#[test]
fn names_and_shapes_equal_the_fixture() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let vs = VarStore::new(Device::Cpu);
    let _net = TransformerForDiffusion::new(&vs.root(), &f.cfg)?;
    let ours: BTreeMap<String, Vec<i64>> = vs.variables().into_iter().map(|(k, v)| (k, v.size())).collect();
    let theirs: BTreeMap<String, Vec<i64>> =
        f.tensors.iter().filter_map(|(k, v)| k.strip_prefix("model.").map(|k| (k.to_string(), v.size()))).collect();
    assert_eq!(ours, theirs);
    // The buffers are in the VarStore but not trainable; everything else is a parameter.
    for (k, v) in vs.variables() {
        assert_eq!(v.requires_grad(), k != "mask" && k != "memory_mask", "{k}");
    }
    Ok(())
}

/// The masks built from the config equal the reference's buffers exactly (0 and −∞), for
/// whichever of `mask` and `memory_mask` the fixture's variant has.
#[test]
fn masks_equal_the_fixture_buffers() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let (t, tc) = (f.cfg.trunk_tokens(), f.cfg.cond_tokens());
    let vs = VarStore::new(Device::Cpu);
    let _net = TransformerForDiffusion::new(&vs.root(), &f.cfg)?;
    let vars = vs.variables();
    let mut checked = 0;
    for (name, built) in [("mask", causal_mask(t, Device::Cpu)?), ("memory_mask", memory_mask(t, tc, Device::Cpu)?)] {
        let Some(want) = f.tensors.get(&format!("model.{name}")) else { continue };
        assert_eq!(&built, want, "{name} differs from the fixture");
        assert_eq!(&vars[name], want, "the network's {name} differs from the fixture");
        checked += 1;
    }
    let expected = usize::from(f.cfg.causal_attn) + usize::from(f.cfg.causal_attn && f.cfg.has_obs_cond());
    assert_eq!(checked, expected, "the fixture's buffers do not match its config");
    // Row 0 of the memory mask sees the time token and the first observation only.
    let m = memory_mask(4, 3, Device::Cpu)?;
    let row0: Vec<f32> = Vec::try_from(&m.get(0))?;
    assert_eq!(row0, vec![0.0, 0.0, f32::NEG_INFINITY]);
    Ok(())
}

#[test]
fn wrong_shaped_weight_is_a_clear_error() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let mut tensors: BTreeMap<String, Tensor> = f.tensors.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect();
    // The first layer's packed self-attention projection (decoder, or encoder-only's encoder).
    let layers = if f.cfg.time_as_cond { "decoder" } else { "encoder" };
    let name = format!("{layers}.layers.0.self_attn.in_proj_weight");
    let d = f.cfg.n_emb;
    tensors.insert(format!("model.{name}"), Tensor::zeros([3 * d, d + 1], (Kind::Float, Device::Cpu)));
    tensors.remove("model.ln_f.bias");
    let mut vs = VarStore::new(Device::Cpu);
    let _net = TransformerForDiffusion::new(&vs.root(), &f.cfg)?;
    let before = vs.variables()[&name].copy();
    match load_into(&mut vs, &tensors, "model.") {
        Err(e @ StateDictError::Mismatch { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains(&format!("shape mismatch for {name}")), "{msg}");
            assert!(msg.contains(&format!("model has [{}, {d}], source has [{}, {}]", 3 * d, 3 * d, d + 1)), "{msg}");
            assert!(msg.contains("missing key: ln_f.bias"), "{msg}");
        }
        other => panic!("expected a mismatch error, got {other:?}"),
    }
    // Nothing was written.
    assert_eq!(vs.variables()[&name], before);
    Ok(())
}

/// The reference's `get_optim_groups`: Linear and attention weights decayed; biases, LayerNorm
/// weights, positional embeddings and `_dummy_variable` not; buffers in neither.
#[test]
fn optim_groups_match_the_reference() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let vs = VarStore::new(Device::Cpu);
    let net = TransformerForDiffusion::new(&(vs.root() / "model"), &f.cfg)?;
    let groups = net.optim_groups(&vs)?;
    let trainable = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).count();
    assert_eq!(groups.len(), trainable, "every parameter is in exactly one group");
    let decayed: Vec<&str> = groups.iter().filter(|(_, d)| **d).map(|(k, _)| k.as_str()).collect();
    // The decayed group, enumerated from the module tree the config describes: every Linear
    // weight and every attention in_proj / out_proj weight.
    let cfg = &f.cfg;
    let mut want: Vec<String> = vec!["model.input_emb.weight".into(), "model.head.weight".into()];
    if cfg.has_obs_cond() {
        want.push("model.cond_obs_emb.weight".into());
    }
    if cfg.time_as_cond && cfg.n_cond_layers == 0 {
        want.extend(["model.encoder.0.weight".into(), "model.encoder.2.weight".into()]);
    }
    let encoder_layer = ["linear1.weight", "linear2.weight", "self_attn.in_proj_weight", "self_attn.out_proj.weight"];
    let decoder_layer = [&encoder_layer[..], &["multihead_attn.in_proj_weight", "multihead_attn.out_proj.weight"]].concat();
    let (encoder_layers, decoder_layers) = if cfg.time_as_cond { (cfg.n_cond_layers, cfg.n_layer) } else { (cfg.n_layer, 0) };
    for (stack, n, names) in [("encoder", encoder_layers, &encoder_layer[..]), ("decoder", decoder_layers, &decoder_layer[..])] {
        want.extend((0..n).flat_map(|l| names.iter().map(move |k| format!("model.{stack}.layers.{l}.{k}"))));
    }
    want.sort();
    assert_eq!(decayed, want);
    let first = if cfg.time_as_cond { "model.decoder.layers.0" } else { "model.encoder.layers.0" };
    let mut no_decay =
        vec!["model.pos_emb".to_string(), "model._dummy_variable".into(), "model.ln_f.weight".into(), "model.head.bias".into()];
    no_decay.extend([format!("{first}.norm1.weight"), format!("{first}.self_attn.in_proj_bias")]);
    if cfg.time_as_cond {
        no_decay.push("model.cond_pos_emb".into());
    }
    for k in &no_decay {
        assert_eq!(groups.get(k), Some(&false), "{k}");
    }
    assert!(!groups.contains_key("model.mask") && !groups.contains_key("model.memory_mask"));
    // Wired into AdamW: a no-decay parameter is untouched by a zero-gradient step, a decayed
    // one shrinks by (1 − lr·λ).
    let vars = vs.variables();
    let (pos, w) = (vars["model.pos_emb"].copy(), vars["model.head.weight"].copy());
    let mut opt = AdamW::for_var_store_with(AdamWConfig { weight_decay: 0.1, ..AdamWConfig::transformer() }, &vs, |n| {
        groups.get(n).copied().unwrap_or(true)
    });
    let zero =
        vs.trainable_variables().iter().map(|t| t.sum(Kind::Float) * 0.0).fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |a, b| a + b);
    zero.backward();
    opt.step(0.5);
    assert_eq!(vars["model.pos_emb"], pos);
    assert!(max_diff(&vars["model.head.weight"], &(w * 0.95)) < 1e-7);
    Ok(())
}

/// diffusion_policy's Push-T low-dim transformer has 8,965,122 parameters (buffers excluded).
#[test]
fn pusht_lowdim_param_count() -> R<()> {
    let vs = VarStore::new(Device::Cpu);
    let _net = TransformerForDiffusion::new(&vs.root(), &TransformerForDiffusionConfig::pusht_lowdim())?;
    let n: i64 = vs.trainable_variables().iter().map(|t| t.numel() as i64).sum();
    assert_eq!(n, 8_965_122);
    assert_eq!(vs.variables()["memory_mask"].size(), vec![16, 3]);
    Ok(())
}

/// Eval mode is deterministic; train mode with dropout changes the output from call to call.
#[test]
fn dropout_only_in_train_mode() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let mut cfg = f.cfg.clone();
    (cfg.p_drop_emb, cfg.p_drop_attn) = (0.1, 0.3);
    let mut vs = VarStore::new(Device::Cpu);
    let net = TransformerForDiffusion::new(&vs.root(), &cfg)?;
    load_into(&mut vs, &f.tensors, "model.")?;
    let (sample, ts, cond) = (get(&f, "io.sample")?, get(&f, "io.timestep")?, cond_of(&f)?);
    tch::no_grad(|| -> R<()> {
        let e1 = net.forward(sample, ts, cond)?;
        let e2 = net.forward_t(sample, ts, cond, false)?;
        assert_eq!(e1, e2);
        // With the fixture's weights, eval mode still matches the reference: dropout rates do not
        // change the eval-mode function.
        check_close("transformer_small, dropout rates set, eval mode", &e1, get(&f, "io.output")?, tol::FORWARD)?;
        let t1 = net.forward_t(sample, ts, cond, true)?;
        let t2 = net.forward_t(sample, ts, cond, true)?;
        assert!(max_diff(&t1, &t2) > 1e-4, "train-mode dropout must make two calls differ");
        assert!(max_diff(&t1, &e1) > 1e-4);
        Ok(())
    })
}

#[test]
fn bad_inputs_are_clear_errors() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let (_vs, net) = build(&f)?;
    let (sample, ts, cond) = (get(&f, "io.sample")?, get(&f, "io.timestep")?, cond_of(&f)?);
    let (b, h, da, to, dc) = (sample.size()[0], f.cfg.horizon, f.cfg.input_dim, f.cfg.obs_steps(), f.cfg.cond_dim);
    let z = |s: &[i64]| Tensor::zeros(s, (Kind::Float, Device::Cpu));
    let shape_err = |r: Result<Tensor, NnError>| match r {
        Err(NnError::Shape { name, .. }) => name,
        other => panic!("expected a shape error, got {other:?}"),
    };
    assert_eq!(shape_err(net.forward(&z(&[b, h + 1, da]), ts, cond)), "sample");
    assert_eq!(shape_err(net.forward(&z(&[b, h, da + 1]), ts, cond)), "sample");
    assert_eq!(shape_err(net.forward(&z(&[b * h, da]), ts, cond)), "sample");
    assert_eq!(shape_err(net.forward(sample, &Tensor::zeros([b + 1], (Kind::Int64, Device::Cpu)), cond)), "timestep");
    if cond.is_some() {
        assert_eq!(shape_err(net.forward(sample, ts, Some(&z(&[b, to + 1, dc])))), "cond");
        assert_eq!(shape_err(net.forward(sample, ts, Some(&z(&[b, to, dc + 1])))), "cond");
        assert_eq!(shape_err(net.forward(sample, ts, Some(&z(&[b + 1, to, dc])))), "cond");
        assert!(matches!(net.forward(sample, ts, None), Err(NnError::Config(_))));
    } else {
        assert_eq!(shape_err(net.forward(sample, ts, Some(&z(&[b, to, 3])))), "cond");
    }
    tch::no_grad(|| -> R<()> {
        // Shorter sequences use the first positions and the top-left mask block; with causal
        // attention the first outputs then equal those of the full sequence.
        let full = net.forward(sample, ts, cond)?;
        let short_sample = sample.narrow(1, 0, h - 2);
        let short = net.forward(&short_sample, ts, cond)?;
        assert_eq!(short.size(), vec![b, h - 2, f.cfg.output_dim]);
        if f.cfg.causal_attn {
            // Causal: later actions do not affect earlier outputs (other sequence lengths, other
            // kernels: equal to float32 rounding).
            check_close("causal prefix", &short, &full.narrow(1, 0, h - 2), tol::SAME_MATH)?;
        }
        if let Some(c) = cond {
            assert_eq!(net.forward(&short_sample, ts, Some(&c.narrow(1, 0, 1)))?.size(), short.size());
        }
        // Timestep broadcast: 0-d, (1,) and (B,) agree.
        let t7 = net.forward(sample, &Tensor::from(7i64), cond)?;
        assert_eq!(t7, net.forward(sample, &Tensor::full([b], 7, (Kind::Int64, Device::Cpu)), cond)?);
        assert_eq!(t7, net.forward(sample, &Tensor::from_slice(&[7i64]), cond)?);
        Ok(())
    })
}

#[test]
fn config_json_defaults_and_unknown_fields() -> R<()> {
    let cfg: TransformerForDiffusionConfig = serde_json::from_str(r#"{"input_dim": 2, "output_dim": 2, "horizon": 16}"#)?;
    assert_eq!(cfg, TransformerForDiffusionConfig::new(2, 2, 16));
    assert_eq!(
        (
            cfg.n_layer,
            cfg.n_head,
            cfg.n_emb,
            cfg.p_drop_emb,
            cfg.p_drop_attn,
            cfg.causal_attn,
            cfg.time_as_cond,
            cfg.obs_as_cond,
            cfg.n_cond_layers
        ),
        (8, 4, 256, 0.0, 0.3, true, true, true, 0)
    );
    assert_eq!((cfg.obs_steps(), cfg.trunk_tokens(), cfg.cond_tokens()), (16, 16, 1));
    assert!(serde_json::from_str::<TransformerForDiffusionConfig>(r#"{"input_dim": 2, "output_dim": 2, "horizon": 16, "n_layers": 4}"#)
        .is_err());
    let vs = VarStore::new(Device::Cpu);
    let bad = |edit: &dyn Fn(&mut TransformerForDiffusionConfig)| {
        let mut c = TransformerForDiffusionConfig::pusht_lowdim();
        edit(&mut c);
        matches!(TransformerForDiffusion::new(&vs.root(), &c), Err(NnError::Config(_)))
    };
    assert!(bad(&|c| c.n_head = 3), "256 is not divisible by 3 heads");
    assert!(bad(&|c| c.p_drop_attn = 1.0));
    assert!(bad(&|c| c.obs_as_cond = false), "cond_dim > 0 with obs_as_cond false");
    assert!(bad(&|c| c.time_as_cond = false), "the encoder-only model takes no cond");
    assert!(bad(&|c| c.horizon = 0));
    Ok(())
}

/// The other variants build with the reference's names and run: the encoder-only BERT model
/// (time_as_cond false), no observation condition, a Transformer condition encoder, non-causal.
#[test]
fn variants_build_and_run() -> R<()> {
    let base = {
        let mut c = TransformerForDiffusionConfig::new(3, 4, 6);
        (c.n_layer, c.n_emb, c.p_drop_attn) = (2, 16, 0.1);
        c
    };
    let sample = Tensor::randn([2, 6, 3], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[3i64, 40]);
    let run = |cfg: &TransformerForDiffusionConfig, cond: Option<&Tensor>| -> R<(VarStore, Tensor)> {
        let vs = VarStore::new(Device::Cpu);
        let net = TransformerForDiffusion::new(&vs.root(), cfg)?;
        let out = net.forward(&sample, &t, cond)?;
        assert_eq!(out.size(), vec![2, 6, 4]);
        // Gradients reach every trainable parameter but the unused `_dummy_variable`.
        net.forward_t(&sample, &t, cond, true)?.square().mean(Kind::Float).backward();
        for (k, v) in vs.variables() {
            if v.requires_grad() && k != "_dummy_variable" {
                assert!(v.grad().defined(), "no gradient for {k}");
            }
        }
        assert_eq!(net.optim_groups(&vs)?.len(), vs.trainable_variables().len());
        Ok((vs, out))
    };

    // Encoder-only BERT: T + 1 tokens, encoder.layers.*, a (T+1, T+1) causal mask, no cond tokens.
    let bert = TransformerForDiffusionConfig { time_as_cond: false, ..base.clone() };
    let (vs, _) = run(&bert, None)?;
    let v = vs.variables();
    assert_eq!(v["pos_emb"].size(), vec![1, 7, 16]);
    assert_eq!(v["mask"], causal_mask(7, Device::Cpu)?);
    assert!(v.contains_key("encoder.layers.1.norm2.weight") && v.contains_key("encoder.layers.0.self_attn.in_proj_weight"));
    assert!(!v.contains_key("cond_pos_emb") && !v.contains_key("memory_mask") && !v.contains_key("decoder.layers.0.norm3.weight"));

    // Time as the only condition token: cond_pos_emb (1, 1, d) zero-initialised, no memory mask.
    let (vs, _) = run(&base, None)?;
    let v = vs.variables();
    assert_eq!(v["cond_pos_emb"], Tensor::zeros([1, 1, 16], (Kind::Float, Device::Cpu)));
    assert!(v.contains_key("mask") && !v.contains_key("memory_mask") && !v.contains_key("cond_obs_emb.weight"));

    // Observations with a 2-layer Transformer condition encoder, non-causal: no masks at all.
    let enc = TransformerForDiffusionConfig { n_obs_steps: Some(3), cond_dim: 5, n_cond_layers: 2, causal_attn: false, ..base.clone() };
    let cond = Tensor::randn([2, 3, 5], (Kind::Float, Device::Cpu));
    let (vs, _) = run(&enc, Some(&cond))?;
    let v = vs.variables();
    assert!(v.contains_key("encoder.layers.1.linear2.bias") && !v.contains_key("encoder.0.weight"));
    assert!(!v.contains_key("mask") && !v.contains_key("memory_mask"));
    assert_eq!(v["cond_pos_emb"].size(), vec![1, 4, 16]);
    Ok(())
}

/// A checkpoint round trip: every variable (the empty `_dummy_variable` and the −∞ masks
/// included) is written with `save_safetensors_atomic`, read back and loaded by name into a
/// fresh network, which then gives the same output.
#[test]
fn state_dict_round_trip() -> R<()> {
    let f = load_fixture("transformer_small")?;
    let (vs, net) = build(&f)?;
    let path = std::env::temp_dir().join(format!("transformer_round_trip_{}.safetensors", std::process::id()));
    let named: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(k, v)| (format!("model.{k}"), v)).collect();
    save_safetensors_atomic(&path, &named)?;
    let back = read_safetensors(&path);
    std::fs::remove_file(&path)?;
    let mut vs2 = VarStore::new(Device::Cpu);
    let net2 = TransformerForDiffusion::new(&vs2.root(), &f.cfg)?;
    let report = load_into(&mut vs2, &back?, "model.")?;
    assert_eq!(report.loaded, vs.variables().len());
    let (sample, ts, cond) = (get(&f, "io.sample")?, get(&f, "io.timestep")?, cond_of(&f)?);
    tch::no_grad(|| -> R<()> {
        assert_eq!(net2.forward(sample, ts, cond)?, net.forward(sample, ts, cond)?);
        Ok(())
    })
}
