//! diffusion_policy's chunk-shape rule, `common/replay_buffer.py::get_optimal_chunks`.
//!
//! Walk the dimensions from the last one, multiplying item sizes; the split dimension is the
//! one at which the running chunk size would cross `target_chunk_bytes` (2 MB by default). All
//! dimensions after it are kept whole, the split dimension gets `ceil(target / bytes_so_far)`
//! (at most its length), earlier dimensions get 1. Examples: `(17913, 96, 96, 3)` u8 → `(73, 96,
//! 96, 3)`; `(17913, 5)` f32 → `(17913, 5)` (everything fits).

/// DP's default target chunk size in bytes.
pub const TARGET_CHUNK_BYTES: f64 = 2e6;

/// `get_optimal_chunks(shape, dtype, target_chunk_bytes)`, for an element size in bytes.
pub fn get_optimal_chunks(shape: &[u64], itemsize: usize, target_chunk_bytes: f64) -> Vec<u64> {
    if shape.is_empty() {
        return vec![];
    }
    let n = shape.len();
    let rshape: Vec<u64> = shape.iter().rev().copied().collect();
    let prod = |k: usize| -> f64 { rshape[..k].iter().map(|&v| v as f64).product::<f64>() };
    let item = itemsize as f64;
    let mut split_idx = n - 1;
    for i in 0..n - 1 {
        let this = item * prod(i);
        let next = item * prod(i + 1);
        if this <= target_chunk_bytes && target_chunk_bytes < next {
            split_idx = i;
        }
    }
    let mut rchunks: Vec<u64> = rshape[..split_idx].to_vec();
    let item_bytes = item * prod(split_idx);
    let this_chunk = (target_chunk_bytes / item_bytes).ceil() as u64;
    rchunks.push(rshape[split_idx].min(this_chunk.max(1)));
    while rchunks.len() < n {
        rchunks.push(1);
    }
    rchunks.reverse();
    rchunks
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_shared_dataset() {
        assert_eq!(
            get_optimal_chunks(&[17913, 96, 96, 3], 1, TARGET_CHUNK_BYTES),
            vec![73, 96, 96, 3]
        );
        assert_eq!(
            get_optimal_chunks(&[17913, 5], 4, TARGET_CHUNK_BYTES),
            vec![17913, 5]
        );
        assert_eq!(
            get_optimal_chunks(&[17913, 9, 2], 4, TARGET_CHUNK_BYTES),
            vec![17913, 9, 2]
        );
        assert_eq!(
            get_optimal_chunks(&[17913, 1], 4, TARGET_CHUNK_BYTES),
            vec![17913, 1]
        );
        // Large low-dim arrays get split along the first axis.
        assert_eq!(
            get_optimal_chunks(&[1_000_000, 2], 4, TARGET_CHUNK_BYTES),
            vec![250_000, 2]
        );
        assert_eq!(get_optimal_chunks(&[200], 8, TARGET_CHUNK_BYTES), vec![200]);
    }
}
