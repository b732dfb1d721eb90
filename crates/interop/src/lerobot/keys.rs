//! Weight names: LeRobot's U-Net keys against diffusion_policy's (ours).

/// LeRobot U-Net key (after `diffusion.unet.`) → ours: `conv1`/`conv2` → `blocks.0`/`blocks.1`,
/// `{down,up}_modules.i.2.{weight,bias}` → `….2.conv.{weight,bias}`.
pub fn unet_key_from_lerobot(key: &str) -> String {
    let segs: Vec<&str> = key.split('.').collect();
    match segs.as_slice() {
        [m @ ("down_modules" | "up_modules"), i, "2", wb @ ("weight" | "bias")] => format!("{m}.{i}.2.conv.{wb}"),
        _ => segs
            .iter()
            .map(|s| match *s {
                "conv1" => "blocks.0",
                "conv2" => "blocks.1",
                s => s,
            })
            .collect::<Vec<_>>()
            .join("."),
    }
}

/// The inverse of [`unet_key_from_lerobot`].
pub fn unet_key_to_lerobot(key: &str) -> String {
    let segs: Vec<&str> = key.split('.').collect();
    if let [m @ ("down_modules" | "up_modules"), i, "2", "conv", wb] = segs.as_slice() {
        return format!("{m}.{i}.2.{wb}");
    }
    let mut out = Vec::with_capacity(segs.len());
    let mut i = 0;
    while i < segs.len() {
        match (segs[i], segs.get(i + 1)) {
            ("blocks", Some(&"0")) => out.push("conv1"),
            ("blocks", Some(&"1")) => out.push("conv2"),
            (s, _) => {
                out.push(s);
                i += 1;
                continue;
            }
        }
        i += 2;
    }
    out.join(".")
}

pub(super) const UNET_PREFIX: &str = "diffusion.unet.";

pub(super) fn key_from_lerobot(key: &str) -> String {
    match key.strip_prefix(UNET_PREFIX) {
        Some(rest) => format!("{UNET_PREFIX}{}", unet_key_from_lerobot(rest)),
        None => key.to_string(),
    }
}

pub(super) fn key_to_lerobot(key: &str) -> String {
    match key.strip_prefix(UNET_PREFIX) {
        Some(rest) => format!("{UNET_PREFIX}{}", unet_key_to_lerobot(rest)),
        None => key.to_string(),
    }
}
