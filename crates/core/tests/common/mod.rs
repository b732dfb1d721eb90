//! Helpers shared by the integration tests.
use diffpolicy::config::RunConfig;
use diffpolicy::data::EpisodeData;
use diffpolicy::train::checkpoint::Checkpoint;
use diffpolicy::train::{train, TrainOptions, TrainOutcome};

/// Trains `cfg` straight through in `dir/straight`, and in `dir/resumed` stopped after
/// `stop_after` steps then resumed; asserts that both end at `cfg.train.steps` with a finite loss
/// and bit-identical checkpoints (same tensors, same values). Returns the straight run.
pub fn train_and_check_exact_resume(cfg: &RunConfig, data: &EpisodeData, dir: &std::path::Path, stop_after: usize) -> TrainOutcome {
    let quiet = |resume, stop_after| TrainOptions { resume, quiet: true, stop_after };
    let full = train(cfg, data, &dir.join("straight"), &quiet(false, None)).unwrap();
    assert_eq!(full.step, cfg.train.steps);
    assert!(full.final_loss.is_finite());
    train(cfg, data, &dir.join("resumed"), &quiet(false, Some(stop_after))).unwrap();
    let rest = train(cfg, data, &dir.join("resumed"), &quiet(true, None)).unwrap();
    let (ca, cb) = (Checkpoint::load(&full.checkpoint).unwrap(), Checkpoint::load(&rest.checkpoint).unwrap());
    assert_eq!(ca.tensors.keys().collect::<Vec<_>>(), cb.tensors.keys().collect::<Vec<_>>());
    for (k, t) in &ca.tensors {
        assert!(t.equal(&cb.tensors[k]), "{k} differs after resume (every random draw must replay exactly)");
    }
    full
}
