//! One camera's frames as AV1 in MP4, the way LeRobot stores video features: yuv420p, a
//! keyframe every `keyframe_interval` frames (LeRobot's encoder uses `g=2`), episodes
//! concatenated in one file with presentation times `frame / fps`.
//!
//! Encoding is rav1e's (pure Rust; LeRobot uses libsvtav1 through ffmpeg) and muxing muxide's.
//! RGB is converted with the BT.601 limited-range matrix, the inverse of what
//! [`crate::video`] (and ffmpeg's `rgb24` output) applies when decoding, each chroma sample the
//! mean of its 2×2 block:
//!
//! ```text
//! Y = 16  + ( 65.481·R + 128.553·G +  24.966·B) / 255
//! U = 128 + (−37.797·R −  74.203·G + 112.000·B) / 255
//! V = 128 + (112.000·R −  93.786·G −  18.214·B) / 255
//! ```
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use rav1e::prelude::{ChromaSampling, Config, Context, EncoderConfig, EncoderStatus, FrameType, Packet, PixelRange, Rational, SpeedSettings};
use serde::{Deserialize, Serialize};

use crate::error::{DatasetError, Result};

/// Encoder settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Av1Options {
    /// rav1e's base quantizer, 0 (best) to 255 (default 60: about half an intensity level of
    /// mean error on Push-T frames).
    pub quantizer: usize,
    /// rav1e's speed preset, 0 (slowest) to 10 (default 10).
    pub speed: u8,
    /// Frames between keyframes (default 2, as LeRobot's `g=2`: any frame decodes from at most
    /// one frame before it).
    pub keyframe_interval: u64,
    /// Encoder threads (default 1).
    pub threads: usize,
}

impl Default for Av1Options {
    fn default() -> Self {
        Self { quantizer: 60, speed: 10, keyframe_interval: 2, threads: 1 }
    }
}

/// An AV1 MP4 being written, frame by frame.
pub struct Av1Writer {
    path: PathBuf,
    width: usize,
    height: usize,
    fps: f64,
    ctx: Context<u8>,
    mux: muxide::api::Muxer<BufWriter<File>>,
    frames_in: u64,
}

impl std::fmt::Debug for Av1Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Av1Writer").field("path", &self.path).field("frames_in", &self.frames_in).finish_non_exhaustive()
    }
}

impl Av1Writer {
    /// Creates `path` for `width`×`height` frames at `fps` (both sides even, as yuv420p needs).
    ///
    /// # Errors
    /// Odd or zero sizes, a non-integral fps, settings rav1e refuses, or an uncreatable file.
    pub fn create(path: &Path, width: usize, height: usize, fps: f64, opts: &Av1Options) -> Result<Self> {
        let bad = |msg: String| DatasetError::Format { path: path.to_path_buf(), msg };
        if width == 0 || height == 0 || !width.is_multiple_of(2) || !height.is_multiple_of(2) {
            return Err(bad(format!("frames must have even, non-zero sides for yuv420p; got {width}x{height}")));
        }
        if !(fps > 0.0 && fps.fract() == 0.0) {
            return Err(bad(format!("fps must be a positive whole number; got {fps}")));
        }
        let enc = EncoderConfig {
            width,
            height,
            bit_depth: 8,
            chroma_sampling: ChromaSampling::Cs420,
            pixel_range: PixelRange::Limited,
            time_base: Rational::new(1, fps as u64),
            min_key_frame_interval: 0,
            max_key_frame_interval: opts.keyframe_interval.max(1),
            // No frame reordering: decode order is presentation order, one sample per frame.
            low_latency: true,
            quantizer: opts.quantizer.min(255),
            speed_settings: SpeedSettings::from_preset(opts.speed.min(10)),
            ..EncoderConfig::default()
        };
        let ctx = Config::new()
            .with_encoder_config(enc)
            .with_threads(opts.threads.max(1))
            .new_context()
            .map_err(|e| bad(format!("AV1 encoder settings refused: {e}")))?;
        let file = File::create(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
        let mux = muxide::api::MuxerBuilder::new(BufWriter::new(file))
            .video(muxide::api::VideoCodec::Av1, width as u32, height as u32, fps)
            .build()
            .map_err(|e| bad(format!("MP4 muxer: {e}")))?;
        Ok(Self { path: path.to_path_buf(), width, height, fps, ctx, mux, frames_in: 0 })
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames_in
    }

    /// Appends RGB frames, HWC uint8, `width·height·3` bytes each.
    ///
    /// # Errors
    /// A length that is not a whole number of frames; an encoder or write failure.
    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        let (w, h) = (self.width, self.height);
        let size = w * h * 3;
        if !rgb.len().is_multiple_of(size) {
            return Err(self.err(format!("{} bytes is not a whole number of {w}x{h} RGB frames", rgb.len())));
        }
        for frame in rgb.chunks_exact(size) {
            let (y, u, v) = rgb_to_yuv420(frame, w, h);
            let mut f = self.ctx.new_frame();
            f.planes[0].copy_from_raw_u8(&y, w, 1);
            f.planes[1].copy_from_raw_u8(&u, w / 2, 1);
            f.planes[2].copy_from_raw_u8(&v, w / 2, 1);
            self.ctx.send_frame(f).map_err(|e| self.err(format!("AV1 encoder: {e:?}")))?;
            self.frames_in += 1;
            self.drain(false)?;
        }
        Ok(())
    }

    /// Flushes the encoder and writes the MP4's index; returns the number of frames.
    ///
    /// # Errors
    /// An encoder or write failure.
    pub fn finish(mut self) -> Result<u64> {
        self.ctx.flush();
        self.drain(true)?;
        let frames = self.frames_in;
        let path = self.path.clone();
        self.mux.finish().map_err(|e| DatasetError::Format { path, msg: format!("MP4 muxer: {e}") })?;
        Ok(frames)
    }

    fn err(&self, msg: String) -> DatasetError {
        DatasetError::Format { path: self.path.clone(), msg }
    }

    /// Moves every packet the encoder has ready into the file (all of them when `flushing`).
    fn drain(&mut self, flushing: bool) -> Result<()> {
        loop {
            match self.ctx.receive_packet() {
                Ok(p) => self.write_packet(&p)?,
                Err(EncoderStatus::Encoded) => {}
                Err(EncoderStatus::NeedMoreData) if !flushing => return Ok(()),
                Err(EncoderStatus::LimitReached) if flushing => return Ok(()),
                Err(e) => return Err(self.err(format!("AV1 encoder: {e:?}"))),
            }
        }
    }

    fn write_packet(&mut self, p: &Packet<u8>) -> Result<()> {
        let pts = p.input_frameno as f64 / self.fps;
        let data = strip_temporal_delimiters(&p.data);
        self.mux.write_video(pts, &data, p.frame_type == FrameType::KEY).map_err(|e| self.err(format!("MP4 muxer, frame {}: {e}", p.input_frameno)))
    }
}

/// The packet without its temporal-delimiter OBUs, which MP4 samples should not carry (AV1 in
/// ISOBMFF §2.4). rav1e writes OBUs with size fields, so each is header + leb128 size + payload.
fn strip_temporal_delimiters(data: &[u8]) -> Vec<u8> {
    const OBU_TEMPORAL_DELIMITER: u8 = 2;
    let mut out = Vec::with_capacity(data.len());
    let mut i = 0;
    while i < data.len() {
        let header = data[i];
        let obu_type = (header >> 3) & 0xf;
        let has_ext = header & 0b100 != 0;
        let has_size = header & 0b10 != 0;
        let mut j = i + 1 + usize::from(has_ext);
        if !has_size {
            // Without a size field the OBU runs to the end: keep the rest as it is.
            out.extend_from_slice(&data[i..]);
            break;
        }
        let (mut size, mut shift) = (0usize, 0);
        while j < data.len() {
            let b = data[j];
            size |= usize::from(b & 0x7f) << shift;
            j += 1;
            shift += 7;
            if b & 0x80 == 0 || shift >= 56 {
                break;
            }
        }
        let end = (j + size).min(data.len());
        if obu_type != OBU_TEMPORAL_DELIMITER {
            out.extend_from_slice(&data[i..end]);
        }
        i = end;
    }
    out
}

/// RGB (HWC uint8) → Y (h·w), U and V ((h/2)·(w/2)), BT.601 limited range (see the module docs).
fn rgb_to_yuv420(rgb: &[u8], w: usize, h: usize) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let px = |i: usize| (f32::from(rgb[i]), f32::from(rgb[i + 1]), f32::from(rgb[i + 2]));
    let to_u8 = |x: f32| x.round().clamp(0.0, 255.0) as u8;
    let y: Vec<u8> = (0..w * h)
        .map(|p| {
            let (r, g, b) = px(p * 3);
            to_u8(16.0 + (65.481 * r + 128.553 * g + 24.966 * b) / 255.0)
        })
        .collect();
    let (cw, ch) = (w / 2, h / 2);
    let mut u = Vec::with_capacity(cw * ch);
    let mut v = Vec::with_capacity(cw * ch);
    for cy in 0..ch {
        for cx in 0..cw {
            let (mut r, mut g, mut b) = (0.0, 0.0, 0.0);
            for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let (pr, pg, pb) = px(((2 * cy + dy) * w + 2 * cx + dx) * 3);
                r += pr / 4.0;
                g += pg / 4.0;
                b += pb / 4.0;
            }
            u.push(to_u8(128.0 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255.0));
            v.push(to_u8(128.0 + (112.0 * r - 93.786 * g - 18.214 * b) / 255.0));
        }
    }
    (y, u, v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_and_primaries_convert_as_bt601_limited() {
        let (y, u, v) = rgb_to_yuv420(&[255u8; 12], 2, 2);
        assert_eq!((y, u, v), (vec![235; 4], vec![128], vec![128]));
        let (y, u, v) = rgb_to_yuv420(&[0u8; 12], 2, 2);
        assert_eq!((y, u, v), (vec![16; 4], vec![128], vec![128]));
        let red: Vec<u8> = [255u8, 0, 0].repeat(4);
        let (y, u, v) = rgb_to_yuv420(&red, 2, 2);
        assert_eq!((y[0], u[0], v[0]), (81, 90, 240));
    }

    #[test]
    fn temporal_delimiters_are_dropped_and_other_obus_kept() {
        // TD (type 2, size 0), then a sequence header (type 1) of 2 payload bytes, then a frame OBU (type 6) of 1.
        let data = [0x12, 0x00, 0x0a, 0x02, 0xaa, 0xbb, 0x32, 0x01, 0xcc];
        assert_eq!(strip_temporal_delimiters(&data), vec![0x0a, 0x02, 0xaa, 0xbb, 0x32, 0x01, 0xcc]);
    }
}
