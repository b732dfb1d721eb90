//! State-dict reading, name-checked loading and atomic saving, including every error path.
use diffpolicy::fixtures::fixture;
use diffpolicy::nn::{load_into, read_safetensors, save_safetensors_atomic, ConditionalUnet1D, ConditionalUnet1DConfig, StateDictError};
use std::collections::BTreeMap;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

type R<T> = Result<T, Box<dyn std::error::Error>>;

fn tiny_cfg() -> ConditionalUnet1DConfig {
    let mut cfg = ConditionalUnet1DConfig::new(2, Some(4));
    cfg.diffusion_step_embed_dim = 8;
    cfg.down_dims = vec![8, 16];
    cfg.kernel_size = 3;
    cfg.cond_predict_scale = true;
    cfg
}

/// A model's own variables as a prefixed state dict.
fn state_of(vs: &VarStore, prefix: &str) -> BTreeMap<String, Tensor> {
    vs.variables().into_iter().map(|(k, v)| (format!("{prefix}{k}"), v.detach().copy())).collect()
}

#[test]
fn roundtrip_save_read_load() -> R<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("model.safetensors");
    let src_vs = VarStore::new(Device::Cpu);
    let _src = ConditionalUnet1D::new(&src_vs.root(), &tiny_cfg())?;
    let mut named: Vec<(String, Tensor)> = state_of(&src_vs, "model.").into_iter().collect();
    named.push(("io.step".into(), Tensor::from_slice(&[3i64, 4])));
    // A non-contiguous tensor is written contiguously.
    named.push(("io.t".into(), Tensor::arange(6, (Kind::Float, Device::Cpu)).reshape([2, 3]).tr()));
    save_safetensors_atomic(&path, &named)?;
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())?.filter_map(|e| e.ok()).map(|e| e.file_name()).collect();
    assert_eq!(leftovers.len(), 1, "temporary file left behind: {leftovers:?}");

    let read = read_safetensors(&path)?;
    assert_eq!(read.len(), named.len());
    assert_eq!(read["io.t"], Tensor::from_slice(&[0f32, 3., 1., 4., 2., 5.]).reshape([3, 2]));
    assert_eq!(read["io.step"].kind(), Kind::Int64);

    let mut dst_vs = VarStore::new(Device::Cpu);
    let _dst = ConditionalUnet1D::new(&dst_vs.root(), &tiny_cfg())?;
    let report = load_into(&mut dst_vs, &read, "model.")?;
    assert_eq!(report.loaded, src_vs.variables().len());
    assert_eq!(report.ignored, vec!["io.step".to_string(), "io.t".to_string()]);
    let (a, b) = (src_vs.variables(), dst_vs.variables());
    for (k, v) in &a {
        assert_eq!(v, &b[k], "{k} differs after load");
    }
    // Overwriting an existing file works (rename over it).
    save_safetensors_atomic(&path, &named[..1])?;
    assert_eq!(read_safetensors(&path)?.len(), 1);
    Ok(())
}

#[test]
fn fixture_loads_by_name() -> R<()> {
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("unet1d_small.json")?)?)?;
    let cfg: ConditionalUnet1DConfig = serde_json::from_value(json["config"].clone())?;
    let tensors = read_safetensors(fixture("unet1d_small.safetensors")?)?;
    let mut vs = VarStore::new(Device::Cpu);
    let _net = ConditionalUnet1D::new(&vs.root(), &cfg)?;
    let report = load_into(&mut vs, &tensors, "model.")?;
    assert_eq!(report.loaded, tensors.keys().filter(|k| k.starts_with("model.")).count());
    let w = &vs.variables()["down_modules.0.0.blocks.0.block.0.weight"];
    assert_eq!(w, &tensors["model.down_modules.0.0.blocks.0.block.0.weight"]);
    Ok(())
}

#[test]
fn all_mismatches_reported_together_and_nothing_written() -> R<()> {
    let src_vs = VarStore::new(Device::Cpu);
    let _src = ConditionalUnet1D::new(&src_vs.root(), &tiny_cfg())?;
    let mut sd = state_of(&src_vs, "model.");
    // One missing key, one unexpected key, one shape mismatch (two, to check sorting).
    let _removed = sd.remove("model.final_conv.1.bias").ok_or("key absent")?;
    sd.insert("model.zz_extra.weight".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)));
    sd.insert("model.mid_modules.0.cond_encoder.1.weight".into(), Tensor::zeros([3, 3], (Kind::Float, Device::Cpu)));
    sd.insert("model.diffusion_step_encoder.1.bias".into(), Tensor::zeros([5], (Kind::Float, Device::Cpu)));

    let mut dst_vs = VarStore::new(Device::Cpu);
    let _dst = ConditionalUnet1D::new(&dst_vs.root(), &tiny_cfg())?;
    let before = state_of(&dst_vs, "");
    let err = load_into(&mut dst_vs, &sd, "model.").unwrap_err();
    match &err {
        StateDictError::Mismatch { missing, unexpected, shape_mismatches, .. } => {
            assert_eq!(missing, &vec!["final_conv.1.bias".to_string()]);
            assert_eq!(unexpected, &vec!["zz_extra.weight".to_string()]);
            let keys: Vec<&str> = shape_mismatches.iter().map(|(k, _, _)| k.as_str()).collect();
            assert_eq!(keys, vec!["diffusion_step_encoder.1.bias", "mid_modules.0.cond_encoder.1.weight"]);
            assert_eq!(shape_mismatches[1].1, vec![32, 12]);
            assert_eq!(shape_mismatches[1].2, vec![3, 3]);
        }
        other => panic!("expected Mismatch, got {other:?}"),
    }
    let msg = err.to_string();
    for needle in ["1 missing", "1 unexpected", "2 shape mismatches", "missing key: final_conv.1.bias", "unexpected key: model.zz_extra.weight", "[32, 12]"] {
        assert!(msg.contains(needle), "message lacks {needle:?}:\n{msg}");
    }
    // All-or-nothing: no variable changed.
    let after = state_of(&dst_vs, "");
    for (k, v) in &before {
        assert_eq!(v, &after[k], "{k} was written despite the error");
    }
    Ok(())
}

#[test]
fn wrong_prefix_reports_everything_missing() -> R<()> {
    let src_vs = VarStore::new(Device::Cpu);
    let _src = ConditionalUnet1D::new(&src_vs.root(), &tiny_cfg())?;
    let sd = state_of(&src_vs, "model.");
    let mut dst_vs = VarStore::new(Device::Cpu);
    let _dst = ConditionalUnet1D::new(&dst_vs.root(), &tiny_cfg())?;
    match load_into(&mut dst_vs, &sd, "ema_model.") {
        Err(StateDictError::Mismatch { missing, unexpected, .. }) => {
            assert_eq!(missing.len(), src_vs.variables().len());
            assert!(unexpected.is_empty());
        }
        other => panic!("expected Mismatch, got {other:?}"),
    }
    // Without stripping, every key is unexpected.
    match load_into(&mut dst_vs, &sd, "") {
        Err(StateDictError::Mismatch { unexpected, .. }) => assert_eq!(unexpected.len(), sd.len()),
        other => panic!("expected Mismatch, got {other:?}"),
    }
    Ok(())
}

#[test]
fn missing_and_corrupt_files_name_the_file() -> R<()> {
    let dir = tempfile::tempdir()?;
    let missing = dir.path().join("nope.safetensors");
    let err = read_safetensors(&missing).unwrap_err();
    assert!(matches!(err, StateDictError::Io(_)), "{err:?}");
    assert!(err.to_string().contains("nope.safetensors"), "{err}");

    let corrupt = dir.path().join("corrupt.safetensors");
    std::fs::write(&corrupt, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")?;
    let err = read_safetensors(&corrupt).unwrap_err();
    assert!(matches!(err, StateDictError::Format { .. }), "{err:?}");
    assert!(err.to_string().contains("corrupt.safetensors"), "{err}");

    // A valid file truncated mid-data.
    let good = dir.path().join("good.safetensors");
    save_safetensors_atomic(&good, &[("w", Tensor::ones([64, 64], (Kind::Float, Device::Cpu)))])?;
    let bytes = std::fs::read(&good)?;
    let trunc = dir.path().join("trunc.safetensors");
    std::fs::write(&trunc, &bytes[..bytes.len() - 100])?;
    let err = read_safetensors(&trunc).unwrap_err();
    assert!(matches!(err, StateDictError::Format { .. }) && err.to_string().contains("trunc.safetensors"), "{err}");

    // Saving into a folder that does not exist fails with the path, and leaves nothing.
    let err = save_safetensors_atomic(dir.path().join("no_dir").join("x.safetensors"), &[("w", Tensor::ones([1], (Kind::Float, Device::Cpu)))]).unwrap_err();
    assert!(matches!(err, StateDictError::Io(_)) && err.to_string().contains("no_dir"), "{err}");
    Ok(())
}
