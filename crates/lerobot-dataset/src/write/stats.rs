//! The statistics LeRobot keeps per feature (`meta/stats.json`, and per episode in
//! `meta/episodes`): per dimension (per channel for cameras) `min`, `max`, `mean`, `std`
//! (population, numpy's default), `count`, and the quantiles `q01`, `q10`, `q50`, `q90`, `q99`.
//!
//! Departures from lerobot 0.4.4, which estimates quantiles from running histograms and image
//! statistics from a sample of downscaled frames: here quantiles are exact (numpy's `linear`
//! method on the sorted values) and camera statistics use every pixel of every frame, in
//! [0, 1]. Camera statistics have shape (3, 1, 1), as LeRobot writes them.
use serde_json::{json, Value};

/// The quantiles LeRobot reports, with their stats-file names.
pub const QUANTILES: [(&str, f64); 5] = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];

/// One feature's statistics, per dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    /// Camera statistics nest each channel's value as `[[v]]` (shape (3, 1, 1)).
    pub per_channel_image: bool,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: i64,
    /// In [`QUANTILES`] order.
    pub quantiles: Vec<Vec<f64>>,
}

impl FeatureStats {
    /// Statistics of `rows` rows of `width` values each (row-major), per column.
    pub fn of_rows(values: &[f64], width: usize) -> Self {
        let rows = values.len().checked_div(width).unwrap_or(0);
        let mut s = Self::empty(false, rows as i64);
        for d in 0..width {
            let mut col: Vec<f64> = (0..rows).map(|r| values[r * width + d]).collect();
            col.sort_by(f64::total_cmp);
            let n = col.len().max(1) as f64;
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
            s.min.push(col.first().copied().unwrap_or(0.0));
            s.max.push(col.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (q, (_, p)) in s.quantiles.iter_mut().zip(QUANTILES) {
                q.push(quantile_sorted(&col, p));
            }
        }
        s
    }

    /// Statistics of a camera from its per-channel histograms of intensity levels (0–255),
    /// over `frames` frames, in [0, 1].
    pub fn of_image_histogram(hist: &ImageHistogram, frames: i64) -> Self {
        let mut s = Self::empty(true, frames);
        for h in &hist.0 {
            let n = h.iter().sum::<u64>().max(1) as f64;
            let level = |i: usize| i as f64 / 255.0;
            let mean = h.iter().enumerate().map(|(i, &c)| c as f64 * level(i)).sum::<f64>() / n;
            let var = h.iter().enumerate().map(|(i, &c)| c as f64 * (level(i) - mean).powi(2)).sum::<f64>() / n;
            s.min.push(h.iter().position(|&c| c > 0).map_or(0.0, level));
            s.max.push(h.iter().rposition(|&c| c > 0).map_or(0.0, level));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (q, (_, p)) in s.quantiles.iter_mut().zip(QUANTILES) {
                q.push(quantile_histogram(h, p) / 255.0);
            }
        }
        s
    }

    fn empty(per_channel_image: bool, count: i64) -> Self {
        Self { per_channel_image, min: vec![], max: vec![], mean: vec![], std: vec![], count, quantiles: vec![vec![]; QUANTILES.len()] }
    }

    /// The named statistics, in LeRobot's order: `min`, `max`, `mean`, `std`, `count`, then the
    /// quantiles. `count` is `[n]`; the others are per dimension, or `[[[v]], [[v]], [[v]]]`
    /// for a camera.
    pub fn named(&self) -> Vec<(&'static str, StatValue)> {
        let v = |x: &Vec<f64>| if self.per_channel_image { StatValue::PerChannel(x.clone()) } else { StatValue::Floats(x.clone()) };
        let mut out = vec![("min", v(&self.min)), ("max", v(&self.max)), ("mean", v(&self.mean)), ("std", v(&self.std)), ("count", StatValue::Count(self.count))];
        out.extend(QUANTILES.iter().zip(&self.quantiles).map(|((name, _), q)| (*name, v(q))));
        out
    }

    /// As `meta/stats.json` holds one feature.
    pub fn to_json(&self) -> Value {
        let mut m = serde_json::Map::new();
        for (name, v) in self.named() {
            m.insert(name.to_string(), v.to_json());
        }
        Value::Object(m)
    }
}

/// One named statistic's value.
#[derive(Debug, Clone, PartialEq)]
pub enum StatValue {
    /// Per dimension.
    Floats(Vec<f64>),
    /// Per camera channel, each nested as `[[v]]`.
    PerChannel(Vec<f64>),
    /// The number of frames.
    Count(i64),
}

impl StatValue {
    fn to_json(&self) -> Value {
        match self {
            Self::Floats(v) => json!(v),
            Self::PerChannel(v) => Value::Array(v.iter().map(|x| json!([[x]])).collect()),
            Self::Count(n) => json!([n]),
        }
    }
}

/// Per-channel counts of each intensity level of RGB frames.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageHistogram(pub [[u64; 256]; 3]);

impl Default for ImageHistogram {
    fn default() -> Self {
        Self([[0; 256]; 3])
    }
}

impl ImageHistogram {
    /// Adds HWC RGB pixels.
    pub fn add(&mut self, rgb: &[u8]) {
        for px in rgb.chunks_exact(3) {
            for (c, &v) in px.iter().enumerate() {
                self.0[c][usize::from(v)] += 1;
            }
        }
    }

    /// Adds another histogram's counts.
    pub fn merge(&mut self, other: &Self) {
        for (a, b) in self.0.iter_mut().zip(&other.0) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }
}

/// numpy's `quantile(x, p)` (linear interpolation) of sorted values.
fn quantile_sorted(sorted: &[f64], p: f64) -> f64 {
    let Some(last) = sorted.len().checked_sub(1) else { return 0.0 };
    let pos = p * last as f64;
    let (lo, frac) = (pos.floor() as usize, pos - pos.floor());
    let hi = (lo + 1).min(last);
    sorted[lo] + frac * (sorted[hi] - sorted[lo])
}

/// The same quantile of the values a histogram of integer levels counts.
fn quantile_histogram(hist: &[u64; 256], p: f64) -> f64 {
    let n: u64 = hist.iter().sum();
    if n == 0 {
        return 0.0;
    }
    let pos = p * (n - 1) as f64;
    let (lo, frac) = (pos.floor() as u64, pos - pos.floor());
    let at = |k: u64| -> f64 {
        let mut seen = 0;
        for (level, &c) in hist.iter().enumerate() {
            seen += c;
            if k < seen {
                return level as f64;
            }
        }
        255.0
    };
    let a = at(lo);
    a + frac * (at((lo + 1).min(n - 1)) - a)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_stats_match_numpy() {
        // np.quantile([1, 2, 3, 4, 10], [.01, .1, .5, .9, .99]) = [1.04, 1.4, 3, 7.6, 9.76]; std = 3.1623 (ddof 0).
        let s = FeatureStats::of_rows(&[1.0, 0.0, 2.0, 0.0, 3.0, 0.0, 4.0, 0.0, 10.0, 0.0], 2);
        assert_eq!((s.min[0], s.max[0], s.mean[0], s.count), (1.0, 10.0, 4.0, 5));
        assert!((s.std[0] - 10f64.sqrt()).abs() < 1e-12);
        let q: Vec<f64> = s.quantiles.iter().map(|q| q[0]).collect();
        for (a, b) in q.iter().zip([1.04, 1.4, 3.0, 7.6, 9.76]) {
            assert!((a - b).abs() < 1e-12, "{q:?}");
        }
        assert_eq!(s.std[1], 0.0);
    }

    #[test]
    fn histogram_quantiles_equal_sorted_quantiles() {
        let px: Vec<u8> = (0..300u32).flat_map(|i| [(i * 7 % 256) as u8, (i % 3) as u8, 200]).collect();
        let mut h = ImageHistogram::default();
        h.add(&px);
        let s = FeatureStats::of_image_histogram(&h, 1);
        for c in 0..3 {
            let vals: Vec<f64> = px.iter().skip(c).step_by(3).map(|&v| f64::from(v) / 255.0).collect();
            let r = FeatureStats::of_rows(&vals, 1);
            assert!((s.mean[c] - r.mean[0]).abs() < 1e-12 && (s.std[c] - r.std[0]).abs() < 1e-12);
            for (a, b) in s.quantiles.iter().zip(&r.quantiles) {
                assert!((a[c] - b[0]).abs() < 1e-12);
            }
        }
        assert_eq!(s.to_json()["mean"].as_array().map(Vec::len), Some(3));
        assert!(s.to_json()["mean"][0][0][0].is_number());
    }
}
