//! Video overlays on the 512-px view: the action target and the coverage caption.
//!
//! The action target follows gym-pusht's `_get_img(render_action=True)`: a red `cv2.MARKER_CROSS`
//! at the target, `markerSize = int(8/96·size)`, `thickness = int(1/96·size)` (42 and 5 px at
//! 512), drawn here as two axis-aligned bars (cv2 draws thick lines with round caps; the
//! difference is cosmetic). The coverage is a caption "cov 0.87" plus a bar (green when the
//! success threshold 0.95 is exceeded).

use super::font::{draw_text, text_width};
use super::raster::{Canvas, Rgb};

/// Marker red, as the reference's `color=(255, 0, 0)`.
pub const RED: Rgb = [255, 0, 0];
/// Caption colour.
pub const BLACK: Rgb = [0, 0, 0];
/// Coverage bar colour below the success threshold.
pub const BAR_GRAY: Rgb = [119, 136, 153];
/// Coverage bar colour above the success threshold.
pub const BAR_GREEN: Rgb = [34, 139, 34];
/// Success threshold of the Push-T task (coverage > 0.95).
pub const SUCCESS_COVERAGE: f64 = 0.95;

/// Draws the red cross marker for an action target `(x, y)` in pixels.
pub fn draw_action_cross(canvas: &mut Canvas, target: [f64; 2]) {
    if !(target[0].is_finite() && target[1].is_finite()) {
        return;
    }
    let size = canvas.width().min(canvas.height()) as f64;
    let marker = (8.0 / 96.0 * size) as i32;
    let thick = ((1.0 / 96.0 * size) as i32).max(1);
    let x = target[0] as i32;
    let y = target[1] as i32;
    let h = marker / 2;
    let t0 = (thick - 1) / 2;
    let t1 = thick / 2;
    canvas.fill_rect(x - h, y - t0, x + h, y + t1, RED);
    canvas.fill_rect(x - t0, y - h, x + t1, y + h, RED);
}

/// Draws the caption `text` and, if `coverage` is given, a coverage bar, in the top-left corner.
pub fn draw_caption(canvas: &mut Canvas, coverage: Option<f64>, extra: Option<&str>) {
    let w = canvas.width() as i32;
    let scale = ((w as f64 / 170.0).round() as i32).max(1);
    let margin = (14 * w / 512).max(2);
    let mut y = margin;
    if let Some(cov) = coverage {
        let cov = if cov.is_finite() {
            cov.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let text = format!("cov {cov:.2}");
        draw_text(canvas, margin, y, &text, scale, BLACK);
        let bx = margin + text_width(&text, scale) + 4 * scale;
        let bw = (120 * w / 512).max(20);
        let bh = 7 * scale;
        canvas.fill_rect(bx, y, bx + bw, y + bh - 1, [230, 230, 230]);
        let fill = (cov * bw as f64).round() as i32;
        let col = if cov > SUCCESS_COVERAGE {
            BAR_GREEN
        } else {
            BAR_GRAY
        };
        if fill > 0 {
            canvas.fill_rect(bx, y, bx + fill - 1, y + bh - 1, col);
        }
        // Threshold tick.
        let tx = bx + (SUCCESS_COVERAGE * bw as f64).round() as i32;
        canvas.fill_rect(tx, y - 2, tx, y + bh + 1, BLACK);
        y += bh + 2 * scale;
    }
    if let Some(t) = extra {
        draw_text(canvas, margin, y, t, scale, BLACK);
    }
}
