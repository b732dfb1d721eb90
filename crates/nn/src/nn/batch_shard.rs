//! Random draws of a data-parallel batch shard, so that W ranks with batch B draw exactly what
//! one process with batch W·B draws for the same rows.
//!
//! In data-parallel training every rank holds rows `[r·B, (r+1)·B)` of the step's global batch,
//! and every rank seeds libtorch's generator identically for the step. A per-row draw (diffusion
//! noise, timesteps, colour-jitter factors) is made at the global size, W·B rows, on every rank,
//! and each rank keeps its own rows:
//!
//! ```text
//! x_r = draw(W·B)[r·B .. (r+1)·B]
//! ```
//!
//! so every generator advances as the single process's does, and the union of the shards' draws
//! is the single process's draw. A draw made once per batch (the random-crop corner) is the same
//! on every rank without this. Outside [`enter`], [`rows`] is the plain draw.
use std::cell::Cell;

use tch::Tensor;

thread_local! {
    static SHARD: Cell<Option<(i64, i64)>> = const { Cell::new(None) };
}

/// Restores the previous shard when dropped.
pub struct ShardGuard {
    previous: Option<(i64, i64)>,
}

impl Drop for ShardGuard {
    fn drop(&mut self) {
        SHARD.with(|s| s.set(self.previous));
    }
}

/// Makes this thread's batches shard `rank` of `world` equal shards until the guard drops.
pub fn enter(rank: usize, world: usize) -> ShardGuard {
    let previous = SHARD.with(|s| s.replace(Some((rank as i64, world.max(1) as i64))));
    ShardGuard { previous }
}

/// This thread's shard (rank, world), if any.
pub fn current() -> Option<(usize, usize)> {
    SHARD.with(|s| s.get()).map(|(r, w)| (r as usize, w as usize))
}

/// A per-row random draw of `local_rows` rows: `draw(n)` must return a tensor whose first
/// dimension has `n` rows; inside a shard it is called with the global row count and this
/// rank's rows are kept.
///
/// # Shapes
/// `draw(n)`: (n, …) → (local_rows, …).
pub fn rows<E: From<tch::TchError>>(local_rows: i64, draw: impl FnOnce(i64) -> Result<Tensor, E>) -> Result<Tensor, E> {
    match SHARD.with(|s| s.get()) {
        None | Some((_, 1)) => draw(local_rows),
        Some((rank, world)) => Ok(draw(local_rows * world)?.f_narrow(0, rank * local_rows, local_rows)?),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn the_shards_draws_are_the_single_processes_rows() {
        let _rng = crate::torch_rng_lock();
        let draw = |n: i64| Tensor::f_randn([n, 3], (Kind::Float, Device::Cpu));
        tch::manual_seed(7);
        let whole = rows(6, draw).unwrap();
        let parts: Vec<Tensor> = (0..3)
            .map(|r| {
                let _g = enter(r, 3);
                assert_eq!(current(), Some((r, 3)));
                tch::manual_seed(7);
                rows(2, draw).unwrap()
            })
            .collect();
        assert_eq!(current(), None, "the guard restores the unsharded state");
        assert!(Tensor::cat(&parts, 0).equal(&whole));
        // A world of one is the plain draw.
        let _g = enter(0, 1);
        tch::manual_seed(7);
        assert!(rows(6, draw).unwrap().equal(&whole));
    }
}
