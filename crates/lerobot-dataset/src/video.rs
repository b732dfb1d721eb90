//! Video frames at timestamps, as LeRobot's `decode_video_frames` returns them.
//!
//! LeRobot stores each camera as AV1 in MP4 (libsvtav1, yuv420p) with episodes concatenated,
//! and decodes the frames nearest to the query timestamps, failing when one is further than
//! `tolerance_s`. Here the MP4 is demuxed with `re_mp4`, the AV1 samples are decoded with
//! dav1d (Debian's libdav1d), starting at the last keyframe at or before each wanted frame, and
//! the pictures are converted to RGB as ffmpeg's `rgb24` (what PyAV's `to_ndarray` gives):
//! BT.601 limited-range coefficients, each chroma sample used for its 2×2 luma block:
//!
//! ```text
//! R = 1.164·(Y − 16) + 1.596·(V − 128)
//! G = 1.164·(Y − 16) − 0.392·(U − 128) − 0.813·(V − 128)
//! B = 1.164·(Y − 16) + 2.017·(U − 128)
//! ```
use std::path::Path;

use crate::error::{DatasetError, Result};

/// One decoded RGB frame, HWC uint8.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbFrame {
    /// The frame's presentation time in the file, seconds.
    pub pts_s: f64,
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// The frames of the video at `path` nearest to each of `timestamps` (seconds in the file).
///
/// # Errors
/// An unreadable or non-AV1 file, a decoding failure, or a timestamp with no frame within
/// `tolerance_s` (LeRobot's check).
pub fn frames_at(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<Vec<RgbFrame>> {
    let fmt = |msg: String| DatasetError::Format { path: path.to_path_buf(), msg };
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
    let mp4 = re_mp4::Mp4::read_bytes(&bytes).map_err(|e| fmt(format!("not a readable MP4 file: {e}")))?;
    let track = mp4
        .tracks()
        .values()
        .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
        .ok_or_else(|| fmt("no video track".into()))?;
    let codec = track.codec_string(&mp4).unwrap_or_default();
    if !codec.starts_with("av01") {
        return Err(DatasetError::Unsupported { path: path.to_path_buf(), what: format!("video codec `{codec}` (this reader decodes AV1)") });
    }
    let samples = &track.samples;
    let pts = |i: usize| samples[i].composition_timestamp as f64 / samples[i].timescale as f64;
    // The nearest frame of each query, checked against the tolerance.
    let mut wanted = Vec::with_capacity(timestamps.len());
    for &q in timestamps {
        let best = (0..samples.len()).min_by(|&a, &b| (pts(a) - q).abs().total_cmp(&(pts(b) - q).abs()));
        match best {
            Some(i) if (pts(i) - q).abs() <= tolerance_s => wanted.push(i),
            Some(i) => {
                return Err(fmt(format!(
                    "query timestamp {q:.6} s has no frame within tolerance_s = {tolerance_s} s (nearest: {:.6} s); \
                     the video and the data's timestamps disagree",
                    pts(i)
                )))
            }
            None => return Err(fmt("the video track has no frames".into())),
        }
    }
    // Decode each wanted frame from the last keyframe at or before it (in decode order).
    let mut order: Vec<usize> = wanted.clone();
    order.sort_unstable();
    order.dedup();
    let mut decoded: std::collections::BTreeMap<usize, RgbFrame> = std::collections::BTreeMap::new();
    let mut dec: Option<(dav1d::Decoder, usize)> = None; // decoder and the next sample it expects
    for &target in &order {
        let key = (0..=target).rev().find(|&i| samples[i].is_sync).unwrap_or(0);
        let start = match &dec {
            Some((_, next)) if *next > key && *next <= target => *next,
            _ => {
                let mut s = dav1d::Settings::new();
                s.set_n_threads(1);
                s.set_max_frame_delay(1);
                dec = Some((dav1d::Decoder::with_settings(&s).map_err(|e| fmt(format!("dav1d: {e}")))?, key));
                key
            }
        };
        let Some((d, next)) = dec.as_mut() else { continue };
        for i in start..=target {
            let data = bytes.get(samples[i].byte_range()).ok_or_else(|| fmt(format!("sample {i} lies beyond the end of the file")))?.to_vec();
            let pictures = send(d, data, i as i64).map_err(|e| fmt(format!("dav1d, sample {i}: {e}")))?;
            for p in pictures {
                let idx = p.timestamp().unwrap_or(-1);
                if idx == target as i64 {
                    decoded.insert(target, to_rgb(&p, pts(target)).map_err(fmt)?);
                }
            }
            *next = i + 1;
        }
        if !decoded.contains_key(&target) {
            return Err(fmt(format!("dav1d returned no picture for sample {target}")));
        }
    }
    Ok(wanted.iter().map(|i| decoded[i].clone()).collect())
}

/// Sends one temporal unit and returns the pictures it completes.
fn send(d: &mut dav1d::Decoder, data: Vec<u8>, ts: i64) -> std::result::Result<Vec<dav1d::Picture>, dav1d::Error> {
    let mut out = Vec::new();
    let mut r = d.send_data(data, None, Some(ts), None);
    loop {
        match r {
            Ok(()) => break,
            Err(e) if e.is_again() => {
                match d.get_picture() {
                    Ok(p) => out.push(p),
                    Err(e) if e.is_again() => {}
                    Err(e) => return Err(e),
                }
                r = d.send_pending_data();
            }
            Err(e) => return Err(e),
        }
    }
    loop {
        match d.get_picture() {
            Ok(p) => out.push(p),
            Err(e) if e.is_again() => return Ok(out),
            Err(e) => return Err(e),
        }
    }
}

/// An 8-bit 4:2:0 picture as RGB (ffmpeg's rgb24 from yuv420p; see the module docs).
fn to_rgb(p: &dav1d::Picture, pts_s: f64) -> std::result::Result<RgbFrame, String> {
    use dav1d::PlanarImageComponent as C;
    if p.bit_depth() != 8 || p.pixel_layout() != dav1d::PixelLayout::I420 {
        return Err(format!("only 8-bit yuv420p video is read; this one is {}-bit {:?}", p.bit_depth(), p.pixel_layout()));
    }
    let (w, h) = (p.width() as usize, p.height() as usize);
    let (y, u, v) = (p.plane(C::Y), p.plane(C::U), p.plane(C::V));
    let (ys, cs) = (p.stride(C::Y) as usize, p.stride(C::U) as usize);
    let mut rgb = vec![0u8; w * h * 3];
    for row in 0..h {
        for col in 0..w {
            let yy = 1.164 * (f32::from(y[row * ys + col]) - 16.0);
            let uu = f32::from(u[(row / 2) * cs + col / 2]) - 128.0;
            let vv = f32::from(v[(row / 2) * cs + col / 2]) - 128.0;
            let px = &mut rgb[(row * w + col) * 3..(row * w + col) * 3 + 3];
            px[0] = (yy + 1.596 * vv).round().clamp(0.0, 255.0) as u8;
            px[1] = (yy - 0.392 * uu - 0.813 * vv).round().clamp(0.0, 255.0) as u8;
            px[2] = (yy + 2.017 * uu).round().clamp(0.0, 255.0) as u8;
        }
    }
    Ok(RgbFrame { pts_s, width: w, height: h, rgb })
}
