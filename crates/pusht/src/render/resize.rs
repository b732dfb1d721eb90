//! OpenCV's `cv2.resize(img, (w, h))` with the default `INTER_LINEAR` on `uint8` images, bit-exact.
//!
//! Reference: OpenCV 4.x `modules/imgproc/src/resize.cpp` (`resize` → `resizeGeneric_` with
//! `HResizeLinear<uchar,int,short,INTER_RESIZE_COEF_SCALE>` and `VResizeLinear<uchar,int,short,
//! FixedPtCast<int,uchar,INTER_RESIZE_COEF_BITS*2>, VResizeLinearVec_32s8u>`), as used by the
//! reference observation (docs/PUSHT.md §4 "Rendering"):
//!
//! - source coordinate of destination pixel `d`: `f = (float)((d + 0.5)·scale − 0.5)` with
//!   `scale = 1/(dsize/ssize)` in double, `s = floor(f)`, `f −= s`; clamped at the borders
//!   (`s < 0 → s = 0, f = 0`; `s ≥ ssize−1 → s = ssize−1, f = 0`);
//! - weights `w0 = cvRound((1 − f)·2048)`, `w1 = cvRound(f·2048)` (11-bit fixed point, each rounded
//!   half-to-even independently, as `saturate_cast<short>(float)`);
//! - horizontal pass in `i32`: `h = S[s]·w0 + S[s+1]·w1` (one tap `S[s]·2048` past the right edge);
//! - vertical pass: OpenCV's SIMD kernel `VResizeLinearVec_32s8u`, which every pixel of a
//!   96-px-wide RGB row goes through (288 bytes is a multiple of the 16- and 32-byte vector
//!   widths): `((h0 >> 4)·b0 >> 16) + ((h1 >> 4)·b1 >> 16)`, then `(v + 2) >> 2` saturated to `u8`.
//!   The scalar fallback `(h0·b0 + h1·b1 + 2²¹) >> 22` differs by one level on some pixels; it is
//!   available as [`VerticalRounding::Scalar`] for comparison.

/// Which vertical rounding to reproduce (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum VerticalRounding {
    /// OpenCV's SIMD path (x86 SSE2/AVX2 and NEON builds), used for all pixels of a 96×3 row.
    #[default]
    Simd,
    /// OpenCV's scalar `FixedPtCast` path.
    Scalar,
}

const COEF_BITS: i32 = 11;
const COEF_SCALE: f32 = (1 << COEF_BITS) as f32;

/// Precomputed tap positions and weights for one axis.
#[derive(Clone, Debug)]
struct Taps {
    ofs: Vec<usize>,
    w: Vec<[i32; 2]>,
}

impl Taps {
    fn new(src: usize, dst: usize) -> Self {
        let inv_scale = dst as f64 / src as f64;
        let scale = 1.0 / inv_scale;
        let mut ofs = Vec::with_capacity(dst);
        let mut w = Vec::with_capacity(dst);
        for d in 0..dst {
            let mut f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as i64;
            f -= s as f32;
            if s < 0 {
                s = 0;
                f = 0.0;
            }
            if s >= src as i64 - 1 {
                s = src as i64 - 1;
                f = 0.0;
            }
            let w0 = ((1.0 - f) * COEF_SCALE).round_ties_even() as i32;
            let w1 = (f * COEF_SCALE).round_ties_even() as i32;
            ofs.push(s as usize);
            w.push([w0, w1]);
        }
        Taps { ofs, w }
    }
}

/// A reusable `uint8` 3-channel bilinear resizer from `src_w×src_h` to `dst_w×dst_h`.
#[derive(Clone, Debug)]
pub struct Resizer {
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    xt: Taps,
    yt: Taps,
    rounding: VerticalRounding,
    row0: Vec<i32>,
    row1: Vec<i32>,
}

impl Resizer {
    /// A resizer for HWC RGB images, with OpenCV's SIMD vertical rounding.
    pub fn new(src_w: usize, src_h: usize, dst_w: usize, dst_h: usize) -> Self {
        Self::with_rounding(src_w, src_h, dst_w, dst_h, VerticalRounding::Simd)
    }

    /// As [`Resizer::new`] with an explicit vertical rounding.
    pub fn with_rounding(
        src_w: usize,
        src_h: usize,
        dst_w: usize,
        dst_h: usize,
        rounding: VerticalRounding,
    ) -> Self {
        Resizer {
            src_w,
            src_h,
            dst_w,
            dst_h,
            xt: Taps::new(src_w, dst_w),
            yt: Taps::new(src_h, dst_h),
            rounding,
            row0: vec![0; dst_w * 3],
            row1: vec![0; dst_w * 3],
        }
    }

    /// Destination size `(w, h)`.
    pub fn dst_size(&self) -> (usize, usize) {
        (self.dst_w, self.dst_h)
    }

    fn hpass(xt: &Taps, src_w: usize, row: &[u8], out: &mut [i32]) {
        for ((o, &s), w) in out.chunks_exact_mut(3).zip(&xt.ofs).zip(&xt.w) {
            let i = s * 3;
            if s + 1 < src_w {
                let p = &row[i..i + 6];
                o[0] = p[0] as i32 * w[0] + p[3] as i32 * w[1];
                o[1] = p[1] as i32 * w[0] + p[4] as i32 * w[1];
                o[2] = p[2] as i32 * w[0] + p[5] as i32 * w[1];
            } else {
                let p = &row[i..i + 3];
                for k in 0..3 {
                    o[k] = p[k] as i32 * (1 << COEF_BITS);
                }
            }
        }
    }

    /// Resizes `src` (HWC RGB, `src_w×src_h×3` bytes) into `dst` (`dst_w×dst_h×3` bytes).
    ///
    /// # Panics
    /// If a buffer has the wrong length (a programming error, not data dependent).
    pub fn resize(&mut self, src: &[u8], dst: &mut [u8]) {
        assert_eq!(
            src.len(),
            self.src_w * self.src_h * 3,
            "resize: source length"
        );
        assert_eq!(
            dst.len(),
            self.dst_w * self.dst_h * 3,
            "resize: destination length"
        );
        let stride = self.src_w * 3;
        let mut cached: [Option<usize>; 2] = [None, None];
        for dy in 0..self.dst_h {
            let sy = self.yt.ofs[dy];
            let [b0, b1] = self.yt.w[dy];
            let sy1 = (sy + 1).min(self.src_h - 1);
            // Reuse horizontally-resized rows where consecutive output rows share them.
            if cached[0] != Some(sy) {
                if cached[1] == Some(sy) {
                    std::mem::swap(&mut self.row0, &mut self.row1);
                    cached[0] = Some(sy);
                    cached[1] = None;
                } else {
                    Self::hpass(
                        &self.xt,
                        self.src_w,
                        &src[sy * stride..(sy + 1) * stride],
                        &mut self.row0,
                    );
                    cached[0] = Some(sy);
                }
            }
            if cached[1] != Some(sy1) {
                Self::hpass(
                    &self.xt,
                    self.src_w,
                    &src[sy1 * stride..(sy1 + 1) * stride],
                    &mut self.row1,
                );
                cached[1] = Some(sy1);
            }
            let out = &mut dst[dy * self.dst_w * 3..(dy + 1) * self.dst_w * 3];
            match self.rounding {
                VerticalRounding::Simd => {
                    for ((o, &h0), &h1) in out.iter_mut().zip(&self.row0).zip(&self.row1) {
                        // v_pack(h >> 4) saturates to i16; h >> 4 <= 255·2048/16 fits anyway.
                        let t0 = ((h0 >> 4) as i16 as i32 * b0) >> 16;
                        let t1 = ((h1 >> 4) as i16 as i32 * b1) >> 16;
                        let v = (t0 + t1 + 2) >> 2;
                        *o = v.clamp(0, 255) as u8;
                    }
                }
                VerticalRounding::Scalar => {
                    for ((o, &h0), &h1) in out.iter_mut().zip(&self.row0).zip(&self.row1) {
                        let v = (h0 * b0 + h1 * b1 + (1 << 21)) >> 22;
                        *o = v.clamp(0, 255) as u8;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![200u8; 512 * 512 * 3];
        let mut dst = vec![0u8; 96 * 96 * 3];
        Resizer::new(512, 512, 96, 96).resize(&src, &mut dst);
        // SIMD rounding loses a little: 200 -> 200 still (weights sum to 2048).
        assert!(dst.iter().all(|&v| v == 200), "{:?}", &dst[..6]);
    }

    #[test]
    fn taps_for_512_to_96() {
        let t = Taps::new(512, 96);
        // d = 0: f = 0.5·16/3 − 0.5 = 2.1666…, s = 2, w1 = round(0.1666·2048) = 341.
        assert_eq!(t.ofs[0], 2);
        assert_eq!(t.w[0], [1707, 341]);
        assert_eq!(t.ofs[95], 508);
    }
}
