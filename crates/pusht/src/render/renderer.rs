//! The reusable Push-T renderer: 512-px pygame-faithful scene, then OpenCV-exact 96-px observation.
//!
//! Pipeline (docs/PUSHT.md §1 and §4 "Rendering"; gym-pusht `PushTEnv._draw` + `_get_img`):
//! `draw_scene` at 512×512 (pygame pixels, see [`super::scene`]) → the surface transposed to HWC
//! (our canvas is already stored that way) → `cv2.resize(img, (96, 96))` (INTER_LINEAR, see
//! [`super::resize`]). The `pixels` observation has no action marker.

use super::raster::Canvas;
use super::resize::{Resizer, VerticalRounding};
use super::scene::{draw_scene, DrawOrder, RENDER_SIZE};

/// Side of the pixel observation.
pub const OBS_SIZE: usize = 96;
/// Bytes of one 96×96 RGB observation.
pub const OBS_BYTES: usize = OBS_SIZE * OBS_SIZE * 3;

/// A renderer with preallocated 512-px canvas and resize buffers; reuse it across frames.
#[derive(Clone, Debug)]
pub struct Renderer {
    canvas: Canvas,
    resizer: Resizer,
    order: DrawOrder,
}

impl Default for Renderer {
    fn default() -> Self {
        Self::new()
    }
}

impl Renderer {
    /// A renderer with the reference's settings.
    pub fn new() -> Self {
        Renderer {
            canvas: Canvas::new(RENDER_SIZE, RENDER_SIZE),
            resizer: Resizer::new(RENDER_SIZE, RENDER_SIZE, OBS_SIZE, OBS_SIZE),
            order: DrawOrder::default(),
        }
    }

    /// A renderer with a non-default shape order and vertical rounding (for fidelity studies).
    pub fn with_options(order: DrawOrder, rounding: VerticalRounding) -> Self {
        Renderer {
            canvas: Canvas::new(RENDER_SIZE, RENDER_SIZE),
            resizer: Resizer::with_rounding(RENDER_SIZE, RENDER_SIZE, OBS_SIZE, OBS_SIZE, rounding),
            order,
        }
    }

    /// Draws the 512-px scene for `state = [agent_x, agent_y, block_x, block_y, block_angle]` and
    /// returns the canvas (HWC RGB, 512×512×3).
    pub fn render_512(&mut self, state: &[f64; 5]) -> &Canvas {
        draw_scene(&mut self.canvas, state, self.order);
        &self.canvas
    }

    /// The 96×96 HWC RGB observation for `state`, written into `out` (`OBS_BYTES` long).
    ///
    /// # Panics
    /// If `out.len() != OBS_BYTES`.
    pub fn render_obs_96_into(&mut self, state: &[f64; 5], out: &mut [u8]) {
        draw_scene(&mut self.canvas, state, self.order);
        self.resizer.resize(self.canvas.data(), out);
    }

    /// The 96×96 HWC RGB observation for `state`.
    pub fn render_obs_96(&mut self, state: &[f64; 5]) -> Vec<u8> {
        let mut out = vec![0u8; OBS_BYTES];
        self.render_obs_96_into(state, &mut out);
        out
    }

    /// Downsamples an arbitrary 512×512 HWC RGB image the way the reference does.
    ///
    /// # Panics
    /// If `img.len() != 512*512*3` or `out.len() != OBS_BYTES`.
    pub fn resize_512_to_96(&mut self, img: &[u8], out: &mut [u8]) {
        self.resizer.resize(img, out);
    }
}

/// One-shot 512-px render: HWC RGB, `512*512*3` bytes. Allocates; prefer [`Renderer`] in loops.
pub fn render_512(state: &[f64; 5]) -> Vec<u8> {
    let mut c = Canvas::new(RENDER_SIZE, RENDER_SIZE);
    draw_scene(&mut c, state, DrawOrder::default());
    c.into_data()
}

/// One-shot 96-px observation: HWC RGB, `96*96*3` bytes. Allocates; prefer [`Renderer`] in loops.
pub fn render_obs_96(state: &[f64; 5]) -> Vec<u8> {
    Renderer::new().render_obs_96(state)
}
