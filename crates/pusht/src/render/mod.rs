//! Push-T rendering, pixel-faithful to gym-pusht 0.1.8 (pygame 2 + `cv2.resize`), docs/PUSHT.md §1/§4.
//!
//! - [`raster`]: a small scanline rasterizer porting pygame's `draw.c` fill rules;
//! - [`scene`]: the scene (goal, walls, agent, block) as gym-pusht's `DrawOptions` draws it;
//! - [`resize`]: OpenCV's bit-exact `uint8` INTER_LINEAR resize (512 → 96);
//! - [`renderer`]: [`Renderer`] (reusable buffers), [`render_512`], [`render_obs_96`];
//! - [`overlay`], [`font`], [`gif`]: rollout videos with the action target and coverage.
//!
//! The renderer takes a plain state `[agent_x, agent_y, block_x, block_y, block_angle]` (pixels,
//! y down, radians), so it does not depend on the physics.
//!
//! Fidelity (`tests/render_fidelity.rs`): `sample_frame_512.png` and `sample_frame_96.png` are
//! reproduced bit-exactly; on the random-walk fixture (float64 states) and the expert dataset
//! (float32 states) the mean absolute difference is about 0.0007 levels, 69/80 and 14583/17913
//! frames bit-exact; the rest differ by single pixels where the reference draws Chipmunk's
//! collision points.
pub mod diff;
pub mod error;
pub mod font;
pub mod gif;
pub mod overlay;
pub mod raster;
pub mod renderer;
pub mod resize;
pub mod scene;

pub use error::RenderError;
pub use diff::{pixel_diff, PixelDiff};
pub use gif::{write_rollout_gif, write_rollout_gif_opts, FrameInfo, GifOptions};
pub use raster::{Canvas, Rgb};
pub use renderer::{render_512, render_obs_96, Renderer, OBS_BYTES, OBS_SIZE};
pub use resize::{Resizer, VerticalRounding};
pub use scene::{DrawOrder, RENDER_SIZE};
