//! Farthest-point sampling (DP3's down-sampling of the cropped cloud).
//!
//! Given points `p_0 … p_{n−1}` (the first three channels are xyz), the first pick `s_0` is
//! drawn uniformly from `0..n` with `ChaCha8Rng::seed_from_u64(seed)`; then greedily
//! `s_k = argmax_i min_{l<k} ‖p_i − p_{s_l}‖²` (squared Euclidean distance on xyz, ties to the
//! lowest index, already chosen points excluded). The output lists the chosen points, all their
//! channels, in pick order. With fewer than `num_points` points, all `n` are picked in FPS
//! order and the list is repeated cyclically (`out[k] = out[k mod n]`) to `num_points` rows.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::PushTError;

const LANES: usize = 8;

/// Farthest-point sampling of `points` (flat, `channels` values per point, xyz first) to
/// `num_points` rows, starting from a point drawn with `seed`. See the module docs.
///
/// ```
/// use diffpolicy_pusht::point_cloud::farthest_point_sample;
/// let pts = [0.0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 10.0, 0.0, 0.0];
/// let out = farthest_point_sample(&pts, 3, 5, 7).unwrap();
/// assert_eq!(out.len(), 5 * 3);
/// ```
pub fn farthest_point_sample(
    points: &[f32],
    channels: usize,
    num_points: usize,
    seed: u64,
) -> Result<Vec<f32>, PushTError> {
    if channels < 3 || !points.len().is_multiple_of(channels) {
        return Err(PushTError::InvalidPointCloudConfig {
            message: format!(
                "{} values are not whole points of {channels} channels (at least xyz)",
                points.len()
            ),
        });
    }
    let n = points.len() / channels;
    if n == 0 {
        return Err(PushTError::EmptyPointCloud);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cur = rng.gen_range(0..n);
    let picks = num_points.min(n);
    // Structure of arrays, so that the distance update vectorises.
    let xs: Vec<f32> = points.chunks_exact(channels).map(|p| p[0]).collect();
    let ys: Vec<f32> = points.chunks_exact(channels).map(|p| p[1]).collect();
    let zs: Vec<f32> = points.chunks_exact(channels).map(|p| p[2]).collect();
    // Squared distance to the chosen set; −1 marks chosen points (never the maximum again).
    let mut min_d = vec![f32::INFINITY; n];
    let mut order = Vec::with_capacity(picks);
    for _ in 0..picks {
        order.push(cur);
        min_d[cur] = -1.0;
        let (cx, cy, cz) = (xs[cur], ys[cur], zs[cur]);
        let update = |m: &mut f32, x: f32, y: f32, z: f32| {
            let (dx, dy, dz) = (x - cx, y - cy, z - cz);
            let d = dx * dx + dy * dy + dz * dz;
            *m = if d < *m { d } else { *m };
            *m
        };
        // Update and track the largest value in 8 lanes (vectorises), then find its first index.
        let mut lanes = [-1.0f32; LANES];
        let split = n - n % LANES;
        for (((m, x), y), z) in min_d[..split]
            .chunks_exact_mut(LANES)
            .zip(xs.chunks_exact(LANES))
            .zip(ys.chunks_exact(LANES))
            .zip(zs.chunks_exact(LANES))
        {
            for k in 0..LANES {
                let v = update(&mut m[k], x[k], y[k], z[k]);
                lanes[k] = if v > lanes[k] { v } else { lanes[k] };
            }
        }
        let mut max = lanes.iter().copied().fold(-1.0f32, |a, b| if b > a { b } else { a });
        for i in split..n {
            let v = update(&mut min_d[i], xs[i], ys[i], zs[i]);
            max = if v > max { v } else { max };
        }
        // Ties go to the lowest index; with every point chosen the maximum is −1 (unused).
        let best = min_d.iter().position(|&m| m == max).unwrap_or(cur);
        cur = best;
    }
    let mut out = Vec::with_capacity(num_points * channels);
    for k in 0..num_points {
        let i = order[k % picks];
        out.extend_from_slice(&points[i * channels..(i + 1) * channels]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn picks_the_extremes_first() {
        // A line of points 0..=10; starting anywhere, the second pick is an end.
        let pts: Vec<f32> = (0..=10).flat_map(|i| [i as f32, 0.0, 0.0]).collect();
        let out = farthest_point_sample(&pts, 3, 3, 1).unwrap_or_default();
        let xs: Vec<f32> = out.chunks_exact(3).map(|p| p[0]).collect();
        assert!(xs[1] == 0.0 || xs[1] == 10.0, "{xs:?}");
        assert!(xs.contains(&0.0) && xs.contains(&10.0), "{xs:?}");
    }

    #[test]
    fn repeats_cyclically_and_handles_duplicates() {
        let pts = [1.0f32, 2.0, 3.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let out = farthest_point_sample(&pts, 3, 7, 0).unwrap_or_default();
        assert_eq!(out.len(), 21);
        // Every input point appears, then the order repeats.
        let rows: Vec<&[f32]> = out.chunks_exact(3).collect();
        assert_eq!(rows[0], rows[3]);
        assert_eq!(rows[1], rows[4]);
        assert!(rows[..3].contains(&&[4.0f32, 5.0, 6.0][..]));
        assert!(matches!(farthest_point_sample(&[], 3, 4, 0), Err(PushTError::EmptyPointCloud)));
        assert!(farthest_point_sample(&[0.0; 4], 3, 4, 0).is_err());
    }
}
