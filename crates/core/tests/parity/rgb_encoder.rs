//! The image encoder's pieces: ResNet-18 shapes and torchvision-layout loading, the
//! SpatialSoftmax grid against LeRobot's buffer, and the crops.
use std::collections::BTreeMap;

use diffpolicy::fixtures::fixture;
use diffpolicy::nn::resnet::{sequential_to_torchvision_key, torchvision_to_sequential_key};
use diffpolicy::nn::{read_safetensors, ResNet18, ResNetNorm, RgbEncoder, RgbEncoderConfig, SpatialSoftmax};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

#[test]
fn resnet_output_size_is_ceil_of_one_32nd() {
    for (side, out) in [(84, 3), (76, 3), (96, 3), (224, 7), (32, 1), (33, 2)] {
        assert_eq!(ResNet18::output_hw(side, side), (out, out), "side {side}");
    }
    let vs = VarStore::new(Device::Cpu);
    let net = ResNet18::new(&vs.root(), 3, ResNetNorm::GroupNorm).unwrap();
    let y = net.forward(&Tensor::randn([2, 3, 84, 76], (Kind::Float, Device::Cpu))).unwrap();
    assert_eq!(y.size(), vec![2, 512, 3, 3]);
    // torchvision resnet18 without fc: 11,689,512 − 513,000 parameters.
    assert_eq!(diffpolicy::nn::count_parameters(&vs), 11_176_512);
}

#[test]
fn torchvision_keys_map_both_ways() {
    for (tv, seq) in [
        ("conv1.weight", "0.weight"),
        ("bn1.running_var", "1.running_var"),
        ("layer1.0.conv1.weight", "4.0.conv1.weight"),
        ("layer4.1.downsample.1.bias", "7.1.downsample.1.bias"),
    ] {
        assert_eq!(torchvision_to_sequential_key(tv).as_deref(), Some(seq));
        assert_eq!(sequential_to_torchvision_key(seq), tv);
    }
    assert_eq!(torchvision_to_sequential_key("fc.weight"), None);
}

/// A BatchNorm backbone's weights, saved under torchvision's names, load into another one and
/// give the same features; a GroupNorm backbone refuses them (their running statistics).
#[test]
fn loads_torchvision_layout_weights() {
    let (vs_a, vs_b) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
    let a = ResNet18::new(&vs_a.root(), 3, ResNetNorm::BatchNorm).unwrap();
    let b = ResNet18::new(&vs_b.root(), 3, ResNetNorm::BatchNorm).unwrap();
    let mut tv: BTreeMap<String, Tensor> = BTreeMap::new();
    for (k, t) in a.named_tensors() {
        // Non-trivial statistics, so that eval-mode BatchNorm is exercised.
        let v = if k.ends_with("running_var") { t.rand_like() + 0.5 } else { t.copy() };
        tv.insert(sequential_to_torchvision_key(&k), v);
    }
    tv.insert("fc.weight".into(), Tensor::zeros([1000, 512], (Kind::Float, Device::Cpu)));
    assert_eq!(a.load_torchvision(&tv).unwrap(), b.load_torchvision(&tv).unwrap());
    let x = Tensor::randn([1, 3, 64, 64], (Kind::Float, Device::Cpu));
    let diff = (a.forward(&x).unwrap() - b.forward(&x).unwrap()).abs().max().double_value(&[]);
    assert_eq!(diff, 0.0);

    let vs_g = VarStore::new(Device::Cpu);
    let g = ResNet18::new(&vs_g.root(), 3, ResNetNorm::GroupNorm).unwrap();
    let err = g.load_torchvision(&tv).unwrap_err().to_string();
    assert!(err.contains("unexpected key: bn1.running_mean"), "{err}");
}

#[test]
fn spatial_softmax_grid_matches_lerobot_buffer() {
    let weights = read_safetensors(fixture("lerobot_diffusion_small/pretrained_model/model.safetensors").unwrap()).unwrap();
    let vs = VarStore::new(Device::Cpu);
    let ss = SpatialSoftmax::new(&vs.root(), (512, 3, 3), Some(32)).unwrap();
    assert_eq!((&ss.pos_grid - &weights["diffusion.rgb_encoder.pool.pos_grid"]).abs().max().double_value(&[]), 0.0);
    // A one-hot attention picks a grid point: (x, y) of row i = 0, column j = 2 is (1, −1).
    let vs = VarStore::new(Device::Cpu);
    let ss = SpatialSoftmax::new(&vs.root(), (1, 3, 3), None).unwrap();
    let f = Tensor::zeros([1, 1, 3, 3], (Kind::Float, Device::Cpu)) - 1e4;
    let _ = f.get(0).get(0).get(0).get(2).fill_(1e4);
    let kp = ss.forward(&f).unwrap();
    assert_eq!(Vec::<f32>::try_from(kp.flatten(0, -1)).unwrap(), vec![1.0, -1.0]);
}

#[test]
fn crops_centre_at_eval_and_randomly_in_training() {
    let vs = VarStore::new(Device::Cpu);
    let enc = RgbEncoder::new(&vs.root(), &RgbEncoderConfig::default()).unwrap();
    // Pixel value = row·100 + column, so the crop's corner shows its offset.
    let rows = Tensor::arange(96, (Kind::Float, Device::Cpu)).view([96, 1]) * 100.0;
    let img = (rows + Tensor::arange(96, (Kind::Float, Device::Cpu)).view([1, 96])).expand([2, 3, 96, 96], false);
    let c = enc.crop(&img, false).unwrap();
    assert_eq!(c.size(), vec![2, 3, 84, 84]);
    assert_eq!(c.double_value(&[0, 0, 0, 0]), 606.0, "centre crop of 84 from 96 starts at (6, 6)");
    tch::manual_seed(1);
    let corners: Vec<f64> = (0..20).map(|_| enc.crop(&img, true).unwrap().double_value(&[1, 2, 0, 0])).collect();
    assert!(corners.iter().all(|&v| (v / 100.0).floor() <= 12.0 && v % 100.0 <= 12.0));
    assert!(corners.iter().any(|&v| v != 606.0), "training crops move");
    assert_eq!(enc.forward(&img, false).unwrap().size(), vec![2, 64]);
}
