//! Colour jitter against torchvision: `tests/data/color_jitter.safetensors`, written by
//! `python/make_color_jitter_fixture.py` with torchvision's `adjust_brightness`,
//! `adjust_contrast`, `adjust_saturation` and `adjust_hue`, one factor per image (including the
//! edge factors 0 and ±0.5 and pure red, green, blue and gray pixels).
use diffpolicy::data::augment::{adjust_brightness, adjust_contrast, adjust_hue, adjust_saturation};
use diffpolicy::fixtures::{check_close, tol};
use diffpolicy::nn::read_safetensors;

#[test]
fn adjustments_match_torchvision() {
    let path = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("tests/data/color_jitter.safetensors");
    let t = read_safetensors(&path).expect("tests/data/color_jitter.safetensors");
    let (x, f, h) = (&t["x"], &t["factor"], &t["hue_delta"]);
    for (name, got) in [
        ("brightness", adjust_brightness(x, f).unwrap()),
        ("contrast", adjust_contrast(x, f).unwrap()),
        ("saturation", adjust_saturation(x, f).unwrap()),
        ("hue", adjust_hue(x, h).unwrap()),
    ] {
        check_close(&format!("colour jitter {name} vs torchvision"), &got, &t[name], tol::FORWARD).unwrap();
    }
}
