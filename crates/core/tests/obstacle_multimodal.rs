//! The reduced main job: a tiny diffusion policy and BC-MSE trained on the same obstacle
//! demonstrations. The diffusion policy must succeed clearly more often and use both sides.
use diffpolicy::config::RunConfig;
use diffpolicy::jobs::quickstart;
use diffpolicy::train::TrainOptions;

#[test]
fn diffusion_beats_bc_mse_and_keeps_both_modes() {
    let cfg = RunConfig::preset("obstacle-tiny").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let rows = quickstart::run(&cfg, dir.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    let (dp, bc) = (&rows[0].eval, &rows[1].eval);
    eprintln!("{}", quickstart::table(&rows));
    assert!(dp.success_rate >= bc.success_rate + 0.3, "diffusion {:.2} vs BC-MSE {:.2}", dp.success_rate, bc.success_rate);
    assert!(dp.left_share >= 0.15 && dp.right_share >= 0.15, "modes: left {:.2} right {:.2}", dp.left_share, dp.right_share);
    for sub in ["diffusion/eval/eval.json", "diffusion/eval/rollouts.png", "bc_mse/loss.png", "summary.md"] {
        assert!(dir.path().join(sub).exists(), "{sub} missing");
    }
}
