//! Video frames at timestamps, as LeRobot's `decode_video_frames` returns them.
//!
//! LeRobot stores each camera as AV1 in MP4 (libsvtav1, yuv420p) with episodes concatenated,
//! and decodes the frames nearest to the query timestamps, failing when one is further than
//! `tolerance_s`. Here the MP4 is demuxed with `re_mp4`, the AV1 samples are decoded with
//! dav1d (Debian's libdav1d), starting at the last keyframe at or before each wanted frame.
//! H.264 (`avc1`, which older LeRobot datasets and many users' own recordings use) is decoded
//! with OpenH264 (the `openh264` crate, built from its bundled source): a wanted frame's whole
//! group of pictures, keyframe to keyframe, since B-frames put decode order and presentation
//! order apart; the decoder returns pictures in presentation order, matched to the group's
//! samples sorted by presentation time. Either way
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

/// One sample (an AV1 temporal unit) of the video track.
#[derive(Debug, Clone)]
struct SampleInfo {
    pts_s: f64,
    is_sync: bool,
    range: std::ops::Range<usize>,
}

/// The video track's codec, with what its decoder needs from the sample entry.
#[derive(Debug, Clone)]
enum Codec {
    Av1,
    /// H.264: the sequence and picture parameter sets as Annex B, and the NAL length size.
    H264 { parameter_sets: Vec<u8>, nal_length_size: usize },
}

/// An MP4 file, demuxed once: its bytes and the video track's sample table.
#[derive(Debug)]
pub struct VideoFile {
    pub path: std::path::PathBuf,
    bytes: Vec<u8>,
    samples: Vec<SampleInfo>,
    codec: Codec,
}

impl VideoFile {
    /// Reads and demuxes the AV1 video at `path`.
    ///
    /// # Errors
    /// An unreadable or non-AV1 file.
    pub fn open(path: &Path) -> Result<Self> {
        let fmt = |msg: String| DatasetError::Format { path: path.to_path_buf(), msg };
        let bytes = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
        check_boxes(&bytes, 0, bytes.len(), 0).map_err(|e| fmt(format!("not a well-formed MP4 file: {e}")))?;
        // re_mp4 panics on some malformed files (an overflowing subtraction, found by the
        // fuzzer): a panic on user data becomes this file's error.
        let parsed = std::panic::catch_unwind(|| re_mp4::Mp4::read_bytes(&bytes)).map_err(|_| fmt("not a readable MP4 file: the demuxer failed on it".into()))?;
        let mp4 = parsed.map_err(|e| fmt(format!("not a readable MP4 file: {e}")))?;
        let track = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
            .ok_or_else(|| fmt("no video track".into()))?;
        let codec_name = track.codec_string(&mp4).unwrap_or_default();
        let codec = match &track.trak(&mp4).mdia.minf.stbl.stsd.contents {
            _ if codec_name.starts_with("av01") => Codec::Av1,
            re_mp4::StsdBoxContent::Avc1(avc1) => {
                let c = &avc1.avcc.contents;
                let mut parameter_sets = Vec::new();
                for nal in c.sequence_parameter_sets.iter().chain(&c.picture_parameter_sets) {
                    parameter_sets.extend_from_slice(&[0, 0, 0, 1]);
                    parameter_sets.extend_from_slice(&nal.bytes);
                }
                Codec::H264 { parameter_sets, nal_length_size: usize::from(c.length_size_minus_one & 3) + 1 }
            }
            _ => return Err(DatasetError::Unsupported { path: path.to_path_buf(), what: format!("video codec `{codec_name}` (this reader decodes AV1 and H.264)") }),
        };
        let samples: Vec<SampleInfo> = track
            .samples
            .iter()
            .map(|s| SampleInfo { pts_s: s.composition_timestamp as f64 / s.timescale as f64, is_sync: s.is_sync, range: s.byte_range() })
            .collect();
        if let Some((i, _)) = samples.iter().enumerate().find(|(_, s)| s.range.end > bytes.len()) {
            return Err(fmt(format!("sample {i} lies beyond the end of the file (truncated?)")));
        }
        if samples.is_empty() {
            return Err(fmt("the video track has no frames".into()));
        }
        Ok(Self { path: path.to_path_buf(), bytes, samples, codec })
    }

    /// The sample nearest to `q` seconds, within `tolerance_s` (LeRobot's check).
    ///
    /// # Errors
    /// No frame within the tolerance.
    pub fn nearest(&self, q: f64, tolerance_s: f64) -> Result<usize> {
        let d = |i: usize| (self.samples[i].pts_s - q).abs();
        let i = (0..self.samples.len()).min_by(|&a, &b| d(a).total_cmp(&d(b))).unwrap_or(0);
        if d(i) <= tolerance_s {
            Ok(i)
        } else {
            Err(DatasetError::Format {
                path: self.path.clone(),
                msg: format!(
                    "query timestamp {q:.6} s has no frame within tolerance_s = {tolerance_s} s (nearest: {:.6} s); \
                     the video and the data's timestamps disagree",
                    self.samples[i].pts_s
                ),
            })
        }
    }

    /// Decodes the samples `targets`, each from the last keyframe at or before it (a decoder is
    /// reused across targets that follow each other).
    ///
    /// # Errors
    /// A decoding failure.
    pub fn decode(&self, targets: &[usize]) -> Result<std::collections::BTreeMap<usize, RgbFrame>> {
        if let Codec::H264 { parameter_sets, nal_length_size } = &self.codec {
            return self.decode_h264(targets, parameter_sets, *nal_length_size);
        }
        let fmt = |msg: String| DatasetError::Format { path: self.path.clone(), msg };
        let mut order: Vec<usize> = targets.to_vec();
        order.sort_unstable();
        order.dedup();
        let mut decoded = std::collections::BTreeMap::new();
        let mut dec: Option<(dav1d::Decoder, usize)> = None; // decoder and the next sample it expects
        for &target in &order {
            let key = (0..=target).rev().find(|&i| self.samples[i].is_sync).unwrap_or(0);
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
                let data = self.bytes[self.samples[i].range.clone()].to_vec();
                for p in send(d, data, i as i64).map_err(|e| fmt(format!("dav1d, sample {i}: {e}")))? {
                    if p.timestamp() == Some(target as i64) {
                        decoded.insert(target, to_rgb(&p, self.samples[target].pts_s).map_err(fmt)?);
                    }
                }
                *next = i + 1;
            }
            if !decoded.contains_key(&target) {
                return Err(fmt(format!("dav1d returned no picture for sample {target}")));
            }
        }
        Ok(decoded)
    }
}

impl VideoFile {
    /// H.264: decodes the group of pictures (keyframe to the next keyframe) of each target and
    /// keeps the targets' pictures.
    fn decode_h264(&self, targets: &[usize], parameter_sets: &[u8], nal_length_size: usize) -> Result<std::collections::BTreeMap<usize, RgbFrame>> {
        let fmt = |msg: String| DatasetError::Format { path: self.path.clone(), msg };
        let mut groups: Vec<(usize, usize)> = Vec::new();
        for &t in targets {
            let start = (0..=t.min(self.samples.len() - 1)).rev().find(|&i| self.samples[i].is_sync).unwrap_or(0);
            let end = (t + 1..self.samples.len()).find(|&i| self.samples[i].is_sync).unwrap_or(self.samples.len());
            if !groups.contains(&(start, end)) {
                groups.push((start, end));
            }
        }
        // No flush after each sample: that would hand out pictures before later B-frames are in.
        let opts = openh264::decoder::DecodeOptions::new().flush_after_decode(openh264::decoder::Flush::NoFlush);
        let mut decoded = std::collections::BTreeMap::new();
        for (start, end) in groups {
            let mut dec = openh264::decoder::Decoder::new().map_err(|e| fmt(format!("openh264: {e}")))?;
            let mut pictures: Vec<RgbFrame> = Vec::new();
            let mut stream = parameter_sets.to_vec();
            for i in start..end {
                stream.extend(avcc_to_annex_b(&self.bytes[self.samples[i].range.clone()], nal_length_size).map_err(|m| fmt(format!("sample {i}: {m}")))?);
                if let Some(yuv) = dec.decode_with_options(&stream, opts.clone()).map_err(|e| fmt(format!("openh264, sample {i}: {e}")))? {
                    pictures.push(yuv_to_rgb(&yuv));
                }
                stream.clear();
            }
            for yuv in dec.flush_remaining().map_err(|e| fmt(format!("openh264, flushing: {e}")))? {
                pictures.push(yuv_to_rgb(&yuv));
            }
            // Pictures come out in presentation order.
            let mut by_pts: Vec<usize> = (start..end).collect();
            by_pts.sort_by(|&a, &b| self.samples[a].pts_s.total_cmp(&self.samples[b].pts_s));
            if pictures.len() != by_pts.len() {
                return Err(fmt(format!("openh264 returned {} pictures for the {} samples {start}..{end}", pictures.len(), by_pts.len())));
            }
            for (sample, mut pic) in by_pts.into_iter().zip(pictures) {
                if targets.contains(&sample) {
                    pic.pts_s = self.samples[sample].pts_s;
                    decoded.insert(sample, pic);
                }
            }
        }
        Ok(decoded)
    }
}

/// An MP4 H.264 sample (NAL units each behind a big-endian length) as an Annex B stream.
fn avcc_to_annex_b(data: &[u8], nal_length_size: usize) -> std::result::Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(data.len() + 16);
    let mut i = 0;
    while i < data.len() {
        let head = data.get(i..i + nal_length_size).ok_or("a NAL length runs past the sample")?;
        let n = head.iter().fold(0usize, |a, &b| (a << 8) | usize::from(b));
        let nal = data.get(i + nal_length_size..i + nal_length_size + n).ok_or("a NAL unit runs past the sample")?;
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(nal);
        i += nal_length_size + n;
    }
    Ok(out)
}

/// An OpenH264 picture (8-bit 4:2:0) as RGB, with the same conversion as AV1's.
fn yuv_to_rgb(p: &openh264::decoder::DecodedYUV<'_>) -> RgbFrame {
    use openh264::formats::YUVSource;
    let (w, h) = p.dimensions();
    let (ys, us, _) = p.strides();
    RgbFrame { pts_s: 0.0, width: w, height: h, rgb: planes_to_rgb(p.y(), p.u(), p.v(), ys, us, w, h) }
}

/// The frames of the video at `path` nearest to each of `timestamps` (seconds in the file).
///
/// # Errors
/// An unreadable or non-AV1 file, a decoding failure, or a timestamp with no frame within
/// `tolerance_s` (LeRobot's check).
pub fn frames_at(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<Vec<RgbFrame>> {
    let v = VideoFile::open(path)?;
    let wanted = timestamps.iter().map(|&q| v.nearest(q, tolerance_s)).collect::<Result<Vec<_>>>()?;
    let decoded = v.decode(&wanted)?;
    Ok(wanted.iter().map(|i| decoded[i].clone()).collect())
}

/// A bounded cache of decoded frames, shared by threads: least recently used out first.
#[derive(Debug)]
pub struct FrameCache {
    capacity: usize,
    inner: std::sync::Mutex<(std::collections::HashMap<(std::path::PathBuf, usize), (u64, std::sync::Arc<RgbFrame>)>, u64)>,
}

impl FrameCache {
    /// A cache of at most `capacity` frames (0: no caching).
    pub fn new(capacity: usize) -> Self {
        Self { capacity, inner: std::sync::Mutex::new((std::collections::HashMap::new(), 0)) }
    }

    /// Frames cached now.
    pub fn len(&self) -> usize {
        self.inner.lock().map_or(0, |g| g.0.len())
    }

    /// Whether no frame is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn get(&self, key: &(std::path::PathBuf, usize)) -> Option<std::sync::Arc<RgbFrame>> {
        let mut g = self.inner.lock().ok()?;
        g.1 += 1;
        let now = g.1;
        g.0.get_mut(key).map(|(t, f)| {
            *t = now;
            f.clone()
        })
    }

    fn put(&self, key: (std::path::PathBuf, usize), frame: std::sync::Arc<RgbFrame>) {
        if self.capacity == 0 {
            return;
        }
        let Ok(mut g) = self.inner.lock() else { return };
        g.1 += 1;
        let now = g.1;
        g.0.insert(key, (now, frame));
        while g.0.len() > self.capacity {
            // Evict the least recently used (a scan: the cache holds thousands at most).
            let oldest = g.0.iter().min_by_key(|(_, (t, _))| *t).map(|(k, _)| k.clone());
            match oldest {
                Some(k) => g.0.remove(&k),
                None => break,
            };
        }
    }

    /// The frames of `video` nearest to `timestamps`, decoding only those not cached.
    ///
    /// # Errors
    /// As [`frames_at`].
    pub fn frames(&self, video: &VideoFile, timestamps: &[f64], tolerance_s: f64) -> Result<Vec<std::sync::Arc<RgbFrame>>> {
        let wanted = timestamps.iter().map(|&q| video.nearest(q, tolerance_s)).collect::<Result<Vec<_>>>()?;
        let mut out: Vec<Option<std::sync::Arc<RgbFrame>>> = wanted.iter().map(|&i| self.get(&(video.path.clone(), i))).collect();
        let missing: Vec<usize> = wanted.iter().zip(&out).filter(|(_, f)| f.is_none()).map(|(&i, _)| i).collect();
        if !missing.is_empty() {
            let decoded = video.decode(&missing)?;
            for (slot, &i) in out.iter_mut().zip(&wanted) {
                if slot.is_none() {
                    let f = std::sync::Arc::new(decoded[&i].clone());
                    self.put((video.path.clone(), i), f.clone());
                    *slot = Some(f);
                }
            }
        }
        Ok(out.into_iter().flatten().collect())
    }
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
    let rgb = planes_to_rgb(&y, &u, &v, p.stride(C::Y) as usize, p.stride(C::U) as usize, w, h);
    Ok(RgbFrame { pts_s, width: w, height: h, rgb })
}

/// yuv420p planes (strides `ys` for Y, `cs` for U and V) as RGB, ffmpeg's rgb24 (module docs).
fn planes_to_rgb(y: &[u8], u: &[u8], v: &[u8], ys: usize, cs: usize, w: usize, h: usize) -> Vec<u8> {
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
    rgb
}

/// The ISO-BMFF box tree's sizes, checked before the demuxer sees the file: every box at least
/// its header, every child inside its parent (container boxes walked down to `stbl`). `re_mp4`
/// loops forever on some files that break this (found by `diffpolicy-fuzz lerobot-dataset`:
/// `crates/fuzz/findings/re_mp4-hang.mp4`, a `moov` child reaching 170 MB past its parent).
/// The video sample entries whose child boxes the demuxer reads.
const SAMPLE_ENTRIES: &[&[u8; 4]] = &[b"av01", b"avc1", b"avc3", b"hvc1", b"hev1", b"vp09"];
/// The bytes of a VisualSampleEntry before its child boxes (ISO 14496-12 §12.1.3).
const VISUAL_SAMPLE_ENTRY: usize = 78;

fn check_boxes(b: &[u8], start: usize, end: usize, depth: usize) -> std::result::Result<(), String> {
    const CONTAINERS: &[&[u8; 4]] = &[b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"dinf", b"mvex", b"moof", b"traf"];
    if depth > 16 {
        return Err("boxes nested deeper than 16".into());
    }
    let mut off = start;
    while off < end {
        if end - off < 8 {
            return Err(format!("{} stray bytes at offset {off}", end - off));
        }
        let size32 = u32::from_be_bytes([b[off], b[off + 1], b[off + 2], b[off + 3]]) as u64;
        let kind: [u8; 4] = [b[off + 4], b[off + 5], b[off + 6], b[off + 7]];
        let (size, header) = match size32 {
            // "To the end of the file" is for the last top-level box only: re_mp4 skips a nested
            // size-0 box by seeking back to its own header and loops forever (found by the fuzzer).
            0 if depth > 0 => return Err(format!("box {:?} at offset {off} has size 0 (to the end of the file) inside another box", String::from_utf8_lossy(&kind))),
            0 => ((end - off) as u64, 8u64),
            1 if end - off >= 16 => (u64::from_be_bytes(b[off + 8..off + 16].try_into().unwrap_or([0; 8])), 16),
            1 => return Err(format!("a truncated 64-bit box size at offset {off}")),
            n => (n, 8),
        };
        if size < header || size > (end - off) as u64 {
            return Err(format!("box {:?} at offset {off} claims {size} bytes, {} are left in its parent", String::from_utf8_lossy(&kind), end - off));
        }
        let size = size as usize;
        let body = off + header as usize;
        if CONTAINERS.contains(&&kind) {
            check_boxes(b, body, off + size, depth + 1)?;
        } else if &kind == b"stsd" && off + size >= body + 8 {
            // A full box (version, flags) and an entry count, then the sample entries.
            check_boxes(b, body + 8, off + size, depth + 1)?;
        } else if SAMPLE_ENTRIES.contains(&&kind) && off + size >= body + VISUAL_SAMPLE_ENTRY {
            // A visual sample entry's fixed fields, then its boxes (av1C, avcC, btrt, colr, …).
            check_boxes(b, body + VISUAL_SAMPLE_ENTRY, off + size, depth + 1)?;
        }
        off += size;
    }
    Ok(())
}

#[cfg(test)]
mod box_tests {
    use super::*;

    /// The file on which `re_mp4` looped forever (found by the fuzzer) is refused at once.
    #[test]
    fn the_fuzzer_found_hang_is_refused() {
        let p = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("../fuzz/findings/re_mp4-hang.mp4");
        let t0 = std::time::Instant::now();
        let e = VideoFile::open(&p).err().expect("refused");
        assert!(e.to_string().contains("not a well-formed MP4") && e.to_string().contains("re_mp4-hang.mp4"), "{e}");
        assert!(t0.elapsed() < std::time::Duration::from_secs(5));
    }

    #[test]
    fn box_sizes_are_checked() {
        let mut ok = Vec::new();
        ok.extend_from_slice(&16u32.to_be_bytes());
        ok.extend_from_slice(b"moov");
        ok.extend_from_slice(&8u32.to_be_bytes());
        ok.extend_from_slice(b"mvhd");
        assert!(check_boxes(&ok, 0, ok.len(), 0).is_ok());
        let mut bad = ok.clone();
        bad[8..12].copy_from_slice(&9u32.to_be_bytes()); // a child past its parent
        assert!(check_boxes(&bad, 0, bad.len(), 0).unwrap_err().contains("claims 9 bytes"));
        bad[8..12].copy_from_slice(&4u32.to_be_bytes()); // smaller than its header
        assert!(check_boxes(&bad, 0, bad.len(), 0).is_err());
    }
}
