//! Public-API behaviour of the renderer: one-shot helpers agree with [`Renderer`], GIF writing
//! works and reports errors.
use diffpolicy_pusht::render::{
    render_512, render_obs_96, write_rollout_gif, write_rollout_gif_opts, FrameInfo, GifOptions,
    RenderError, Renderer, OBS_BYTES,
};

const STATE: [f64; 5] = [
    374.0,
    84.0,
    195.68481906422733,
    230.24802517734213,
    1.8929632932132208,
];

#[test]
fn one_shot_helpers_agree_with_renderer() {
    let mut r = Renderer::new();
    assert_eq!(render_512(&STATE), r.render_512(&STATE).data());
    let a = render_obs_96(&STATE);
    assert_eq!(a.len(), OBS_BYTES);
    assert_eq!(a, r.render_obs_96(&STATE));
    // Reusing the renderer on another state and back gives the same frame.
    let _ = r.render_obs_96(&[100.0, 100.0, 300.0, 300.0, 0.3]);
    assert_eq!(a, r.render_obs_96(&STATE));
}

#[test]
fn states_outside_the_window_do_not_panic() {
    let mut r = Renderer::new();
    for s in [
        [-50.0, -50.0, -200.0, 700.0, 1.0],
        [600.0, 10.0, 520.0, -30.0, -2.0],
        [0.0, 512.0, 256.0, 256.0, 1e6],
        [f64::NAN, 0.0, 0.0, f64::INFINITY, 0.0],
    ] {
        let o = r.render_obs_96(&s);
        assert_eq!(o.len(), OBS_BYTES);
    }
}

#[test]
fn writes_an_animated_gif() {
    let dir = tempfile::tempdir().unwrap();
    let frames: Vec<FrameInfo> = (0..5)
        .map(|t| FrameInfo {
            state: [100.0 + 10.0 * t as f64, 400.0, 256.0, 300.0, 0.1 * t as f64],
            action: Some([120.0 + 10.0 * t as f64, 380.0]),
            coverage: Some(0.2 * t as f64),
            label: Some(format!("t {t}")),
        })
        .collect();
    let p = dir.path().join("a.gif");
    write_rollout_gif(&p, &frames, 10.0).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (256, 256));
    let p512 = dir.path().join("b.gif");
    write_rollout_gif_opts(
        &p512,
        &frames,
        GifOptions {
            size: 512,
            ..GifOptions::default()
        },
    )
    .unwrap();
    assert_eq!(
        image::open(&p512).unwrap().to_rgb8().dimensions(),
        (512, 512)
    );
}

#[test]
fn gif_errors_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.gif");
    assert!(matches!(
        write_rollout_gif(&p, &[], 10.0),
        Err(RenderError::NoFrames(_))
    ));
    let f = [FrameInfo::default()];
    assert!(matches!(
        write_rollout_gif(&p, &f, 0.0),
        Err(RenderError::InvalidFps(_))
    ));
    assert!(matches!(
        write_rollout_gif_opts(
            &p,
            &f,
            GifOptions {
                size: 300,
                ..GifOptions::default()
            }
        ),
        Err(RenderError::InvalidSize(300))
    ));
    let bad = dir.path().join("no/such/dir/x.gif");
    assert!(matches!(
        write_rollout_gif(&bad, &f, 10.0),
        Err(RenderError::Io { .. })
    ));
}
