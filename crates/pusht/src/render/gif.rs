//! Rollout videos as animated GIFs: the 512-px reference view per frame, plus the action target
//! (red cross, as gym-pusht's `render_action`) and the coverage caption.
//!
//! Every pixel of a frame comes from a small fixed set of colours (the scene has no
//! anti-aliasing), so frames are encoded with one exact global palette through the `gif` crate
//! (the encoder behind `image`'s GIF support) instead of per-frame NeuQuant quantization: exact
//! colours, a few milliseconds per frame, and small LZW-friendly files. Optional integer
//! downscaling (nearest pixel) keeps the palette; overlays are drawn after downscaling so the
//! caption stays sharp.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use super::error::RenderError;
use super::overlay::{draw_action_cross, draw_caption, BAR_GREEN, BLACK, RED};
use super::raster::{Canvas, Rgb};
use super::scene::{
    draw_scene, DrawOrder, AGENT_LIGHT, BLOCK_LIGHT, LIGHT_GRAY, LIGHT_GREEN, LIGHT_SLATE_GRAY,
    RENDER_SIZE, ROYAL_BLUE, WHITE,
};

/// One video frame: the state to draw and optional overlays.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameInfo {
    /// `[agent_x, agent_y, block_x, block_y, block_angle]`.
    pub state: [f64; 5],
    /// The action target (PD set-point) in pixels, drawn as a red cross.
    pub action: Option<[f64; 2]>,
    /// Coverage in [0, 1], drawn as "cov 0.87" and a bar.
    pub coverage: Option<f64>,
    /// An extra caption line (e.g. "t 42"); the font has digits, a few lowercase letters and
    /// `.:-/%`.
    pub label: Option<String>,
}

/// Options of [`write_rollout_gif_opts`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GifOptions {
    /// Frames per second (the env's `render_fps` is 10).
    pub fps: f64,
    /// Output side in pixels; must divide 512 (512, 256, 128, …).
    pub size: usize,
    /// Loop forever.
    pub repeat: bool,
}

impl Default for GifOptions {
    fn default() -> Self {
        GifOptions {
            fps: 10.0,
            size: 256,
            repeat: true,
        }
    }
}

const PALETTE: [Rgb; 12] = [
    WHITE,
    LIGHT_GREEN,
    LIGHT_GRAY,
    ROYAL_BLUE,
    AGENT_LIGHT,
    LIGHT_SLATE_GRAY,
    BLOCK_LIGHT,
    RED,
    BLACK,
    BAR_GREEN,
    [230, 230, 230],
    [128, 128, 128],
];

fn palette_index(c: [u8; 3], last: &mut u8) -> u8 {
    if PALETTE[*last as usize] == c {
        return *last;
    }
    let mut best = 0usize;
    let mut best_d = u32::MAX;
    for (i, p) in PALETTE.iter().enumerate() {
        let d: u32 = (0..3)
            .map(|k| (p[k] as i32 - c[k] as i32).unsigned_abs().pow(2))
            .sum();
        if d < best_d {
            best_d = d;
            best = i;
        }
    }
    *last = best as u8;
    best as u8
}

/// Writes an animated GIF of `frames` at `fps` frames/s, 256 px, looping. See
/// [`write_rollout_gif_opts`].
pub fn write_rollout_gif(
    path: impl AsRef<Path>,
    frames: &[FrameInfo],
    fps: f64,
) -> Result<(), RenderError> {
    write_rollout_gif_opts(
        path,
        frames,
        GifOptions {
            fps,
            ..GifOptions::default()
        },
    )
}

/// Writes an animated GIF of `frames`: each frame is the 512-px reference view of its state
/// (downscaled to `opts.size` by nearest pixel), with the action cross and coverage caption.
pub fn write_rollout_gif_opts(
    path: impl AsRef<Path>,
    frames: &[FrameInfo],
    opts: GifOptions,
) -> Result<(), RenderError> {
    let path = path.as_ref();
    if frames.is_empty() {
        return Err(RenderError::NoFrames(path.to_path_buf()));
    }
    if !(opts.fps.is_finite() && opts.fps > 0.0) {
        return Err(RenderError::InvalidFps(opts.fps));
    }
    #[allow(clippy::manual_is_multiple_of)] // keeps the workspace's declared rust-version
    let divides = opts.size != 0 && RENDER_SIZE % opts.size == 0;
    if !divides {
        return Err(RenderError::InvalidSize(opts.size));
    }
    let io_err = |source| RenderError::Io {
        path: path.to_path_buf(),
        source,
    };
    let gif_err = |e: ::gif::EncodingError| RenderError::Gif {
        path: path.to_path_buf(),
        message: e.to_string(),
    };

    let file = File::create(path).map_err(io_err)?;
    let size = opts.size as u16;
    let mut flat_palette = Vec::with_capacity(PALETTE.len() * 3 + 12);
    for c in PALETTE {
        flat_palette.extend_from_slice(&c);
    }
    // Pad to 16 entries (a power of two, as GIF palettes are).
    while flat_palette.len() < 16 * 3 {
        flat_palette.extend_from_slice(&[0, 0, 0]);
    }
    let mut enc =
        ::gif::Encoder::new(BufWriter::new(file), size, size, &flat_palette).map_err(gif_err)?;
    if opts.repeat {
        enc.set_repeat(::gif::Repeat::Infinite).map_err(gif_err)?;
    }
    let delay = (100.0 / opts.fps).round().clamp(1.0, u16::MAX as f64) as u16;
    let factor = RENDER_SIZE / opts.size;
    let mut big = Canvas::new(RENDER_SIZE, RENDER_SIZE);
    let mut small = Canvas::new(opts.size, opts.size);
    let mut indices = vec![0u8; opts.size * opts.size];
    for f in frames {
        draw_scene(&mut big, &f.state, DrawOrder::default());
        let view: &mut Canvas = if factor == 1 {
            &mut big
        } else {
            let src = big.data();
            let dst = small.data_mut();
            for y in 0..opts.size {
                for x in 0..opts.size {
                    let s = ((y * factor) * RENDER_SIZE + x * factor) * 3;
                    let d = (y * opts.size + x) * 3;
                    dst[d..d + 3].copy_from_slice(&src[s..s + 3]);
                }
            }
            &mut small
        };
        if let Some(a) = f.action {
            let k = 1.0 / factor as f64;
            draw_action_cross(view, [a[0] * k, a[1] * k]);
        }
        if f.coverage.is_some() || f.label.is_some() {
            draw_caption(view, f.coverage, f.label.as_deref());
        }
        let mut last = 0u8;
        for (i, px) in view.data().chunks_exact(3).enumerate() {
            indices[i] = palette_index([px[0], px[1], px[2]], &mut last);
        }
        let mut frame = ::gif::Frame::from_indexed_pixels(size, size, indices.as_slice(), None);
        frame.delay = delay;
        enc.write_frame(&frame).map_err(gif_err)?;
    }
    enc.into_inner().map_err(gif_err)?;
    Ok(())
}
