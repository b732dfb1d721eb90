//! H.264 video: `tests/data/h264/episode_000000.mp4` is episode 0 of the v2.1 test dataset
//! re-encoded by ffmpeg's libx264 (High profile, 3 B-frames, a keyframe every 10 frames, crf 18):
//! decode order and presentation order differ. Every frame must decode, in presentation order,
//! to within the re-encoding's loss of the AV1 original, and a dataset whose episode video is
//! H.264 reads like the original.
use std::path::{Path, PathBuf};

use diffpolicy_lerobot_dataset::video::frames_at;
use diffpolicy_lerobot_dataset::{LeRobotDataset, Values, Window, DEFAULT_TOLERANCE_S};

fn data() -> PathBuf {
    PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("tests/data")
}

fn mad(a: &[u8], b: &[u8]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs()).sum::<f64>() / a.len() as f64
}

#[test]
fn h264_with_b_frames_decodes_every_frame_in_presentation_order() {
    let ts: Vec<f64> = (0..65).map(|i| f64::from(i) / 10.0).collect();
    let h264 = frames_at(&data().join("h264/episode_000000.mp4"), &ts, DEFAULT_TOLERANCE_S).unwrap();
    let av1 = frames_at(&data().join("lerobot_v21/videos/chunk-000/observation.image/episode_000000.mp4"), &ts, DEFAULT_TOLERANCE_S).unwrap();
    assert_eq!(h264.len(), 65);
    let mut worst: f64 = 0.0;
    for (i, (a, b)) in h264.iter().zip(&av1).enumerate() {
        assert_eq!((a.width, a.height), (96, 96));
        assert!((a.pts_s - ts[i]).abs() < 1e-6, "frame {i} at {} s", a.pts_s);
        let m = mad(&a.rgb, &b.rgb);
        // The neighbouring frames differ far more: a frame out of order would show.
        worst = worst.max(m);
    }
    let apart = mad(&av1[20].rgb, &av1[30].rgb);
    eprintln!("H.264 vs AV1 source: worst frame {worst:.3} levels (frames 20 and 30 of the source differ by {apart:.3})");
    assert!(worst < 1.5 && apart > 4.0 * worst, "worst {worst}, apart {apart}");
    // Random access: a frame in the middle of a group alone.
    let one = frames_at(&data().join("h264/episode_000000.mp4"), &[3.7], DEFAULT_TOLERANCE_S).unwrap();
    assert_eq!(one[0].rgb, h264[37].rgb);
}

#[test]
fn a_dataset_with_h264_video_reads_like_the_original() {
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("ds");
    copy_dir(&data().join("lerobot_v21"), &copy);
    std::fs::copy(data().join("h264/episode_000000.mp4"), copy.join("videos/chunk-000/observation.image/episode_000000.mp4")).unwrap();
    let (a, b) = (LeRobotDataset::open(&copy).unwrap(), LeRobotDataset::open(&data().join("lerobot_v21")).unwrap());
    let w = Window::frames(vec![-1, 0]);
    for i in [0i64, 9, 10, 33, 64] {
        let (x, y) = (a.window(i, "observation.image", &w).unwrap(), b.window(i, "observation.image", &w).unwrap());
        assert_eq!((&x.shape, &x.is_pad), (&y.shape, &y.is_pad));
        let (Values::F32(x), Values::F32(y)) = (x.values, y.values) else { panic!("float frames") };
        let m = x.iter().zip(&y).map(|(p, q)| f64::from((p - q).abs()) * 255.0).sum::<f64>() / x.len() as f64;
        assert!(m < 1.5, "index {i}: {m} levels");
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}
