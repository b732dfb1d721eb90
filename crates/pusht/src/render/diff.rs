//! How far two RGB frames are apart, the measure of the rendering-fidelity checks
//! (docs/PUSHT.md): mean absolute difference per channel value, the largest difference, and the
//! number of pixels that differ at all.

/// The difference of two frames of the same size (RGB, 8 bits per channel).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelDiff {
    /// Mean |a − b| over every channel value.
    pub mad: f64,
    /// Largest |a − b| of any channel value.
    pub max: u8,
    /// Pixels with any channel differing.
    pub pixels: usize,
}

/// [`PixelDiff`] of `a` and `b` (RGB bytes, the same length; a longer one is cut to the shorter).
pub fn pixel_diff(a: &[u8], b: &[u8]) -> PixelDiff {
    let (mut sum, mut max, mut pixels) = (0u64, 0u8, 0usize);
    for (pa, pb) in a.chunks_exact(3).zip(b.chunks_exact(3)) {
        let mut any = false;
        for k in 0..3 {
            let d = pa[k].abs_diff(pb[k]);
            sum += d as u64;
            max = max.max(d);
            any |= d != 0;
        }
        pixels += any as usize;
    }
    PixelDiff { mad: sum as f64 / a.len().min(b.len()).max(1) as f64, max, pixels }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_channels_and_pixels() {
        let d = pixel_diff(&[0, 0, 0, 10, 10, 10], &[0, 0, 3, 10, 10, 10]);
        assert_eq!((d.max, d.pixels), (3, 1));
        assert!((d.mad - 0.5).abs() < 1e-12);
    }
}
