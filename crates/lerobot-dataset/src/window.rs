//! `delta_timestamps` windows, as LeRobot computes them.
//!
//! A window is a list of frame offsets relative to the queried frame. LeRobot takes them in
//! seconds (`delta_timestamps`), checks that each is a whole number of frames within
//! `tolerance_s` (`check_delta_timestamps`), and rounds: `delta_indices = round(dt · fps)`.
//! For frame `i` of an episode `[from, to)`, the window reads frame
//! `clamp(i + d, from, to − 1)` for each offset d, and `{key}_is_pad` is true where
//! `i + d` falls outside the episode (`_get_query_indices`).
use crate::error::{DatasetError, Result};

/// LeRobot's default `tolerance_s`.
pub const DEFAULT_TOLERANCE_S: f64 = 1e-4;

/// Frame offsets of one feature's window.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Window {
    pub offsets: Vec<i64>,
}

impl Window {
    /// A window of frame offsets.
    pub fn frames(offsets: Vec<i64>) -> Self {
        Self { offsets }
    }

    /// A window from `delta_timestamps` in seconds, checked as LeRobot's
    /// `check_delta_timestamps` and rounded as `get_delta_indices`.
    ///
    /// # Errors
    /// An offset that is not within `tolerance_s` of a multiple of 1/fps.
    pub fn seconds(key: &str, seconds: &[f64], fps: f64, tolerance_s: f64) -> Result<Self> {
        let mut offsets = Vec::with_capacity(seconds.len());
        for &s in seconds {
            let frames = (s * fps).round();
            if (s - frames / fps).abs() > tolerance_s || !s.is_finite() {
                return Err(DatasetError::Tolerance { key: key.into(), seconds: s, period: 1.0 / fps, tolerance_s });
            }
            offsets.push(frames as i64);
        }
        Ok(Self { offsets })
    }

    /// The frames to read for frame `index` of the episode `[from, to)`, and the pad flags.
    pub fn query(&self, index: i64, from: i64, to: i64) -> (Vec<i64>, Vec<bool>) {
        self.offsets.iter().map(|&d| ((index + d).clamp(from, to - 1), index + d < from || index + d >= to)).unzip()
    }
}

/// Parses `-1,0` (frames), `0..16` (frames 0 to 15), or seconds with an `s` suffix (`-0.1s,0s`);
/// items may be mixed with commas (`-2,0..3`).
///
/// # Errors
/// An item that is neither an integer, a range `a..b` with a < b, nor a number followed by `s`.
pub fn parse_offsets(text: &str, fps: f64, tolerance_s: f64) -> std::result::Result<Vec<i64>, String> {
    let mut out = Vec::new();
    for item in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if let Some((a, b)) = item.split_once("..") {
            let (a, b) = (a.trim().parse::<i64>(), b.trim().parse::<i64>());
            match (a, b) {
                (Ok(a), Ok(b)) if a < b => {
                    if (b as i128 - a as i128) + out.len() as i128 > MAX_OFFSETS as i128 {
                        return Err(format!("`{item}`: more than {MAX_OFFSETS} offsets in one window"));
                    }
                    out.extend(a..b)
                }
                _ => return Err(format!("`{item}`: expected a range of frames a..b with a < b")),
            }
        } else if let Some(sec) = item.strip_suffix('s') {
            let s: f64 = sec.trim().parse().map_err(|_| format!("`{item}`: expected seconds like -0.1s"))?;
            let w = Window::seconds("offsets", &[s], fps, tolerance_s).map_err(|e| e.to_string())?;
            out.extend(w.offsets);
        } else {
            out.push(item.parse::<i64>().map_err(|_| format!("`{item}`: expected a frame offset (integer), a range a..b or seconds (0.1s)"))?);
        }
    }
    if out.is_empty() {
        return Err("no offsets given".into());
    }
    if out.len() > MAX_OFFSETS {
        return Err(format!("{} offsets: at most {MAX_OFFSETS} in one window", out.len()));
    }
    Ok(out)
}

/// The most offsets one window may hold: far beyond any policy's window (16–32 frames), and a
/// bound on what one item costs to load (`0..99999999` would ask for 10⁸ frames per item).
pub const MAX_OFFSETS: usize = 4096;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_clamp_and_pad_at_episode_edges() {
        let w = Window::frames(vec![-1, 0, 1, 2]);
        // Episode [10, 13): frame 10's -1 is padded with frame 10; frame 12's +1, +2 with 12.
        assert_eq!(w.query(10, 10, 13), (vec![10, 10, 11, 12], vec![true, false, false, false]));
        assert_eq!(w.query(12, 10, 13), (vec![11, 12, 12, 12], vec![false, false, true, true]));
    }

    #[test]
    fn seconds_round_to_frames_within_tolerance() {
        assert_eq!(Window::seconds("a", &[-0.1, 0.0, 1.5], 10.0, 1e-4).unwrap().offsets, [-1, 0, 15]);
        assert!(matches!(Window::seconds("a", &[0.05], 10.0, 1e-4), Err(DatasetError::Tolerance { .. })));
    }

    #[test]
    fn offsets_parse_frames_ranges_and_seconds() {
        assert_eq!(parse_offsets("-1,0", 10.0, 1e-4).unwrap(), [-1, 0]);
        assert_eq!(parse_offsets("0..4", 10.0, 1e-4).unwrap(), [0, 1, 2, 3]);
        assert_eq!(parse_offsets("-0.1s,0s", 10.0, 1e-4).unwrap(), [-1, 0]);
        assert!(parse_offsets("4..1", 10.0, 1e-4).is_err());
        let e = parse_offsets("0..99999999", 10.0, 1e-4).unwrap_err();
        assert!(e.contains("more than 4096"), "{e}");
        assert_eq!(parse_offsets("0..4096", 10.0, 1e-4).unwrap().len(), 4096);
        assert!(parse_offsets("x", 10.0, 1e-4).is_err());
        assert!(parse_offsets("0.05s", 10.0, 1e-4).is_err());
    }
}
