//! A tiny scanline rasterizer that reproduces pygame 2's `pygame.draw` pixels.
//!
//! Why not tiny-skia or another 2-D library: the Push-T observation is defined by *pygame's*
//! pixels (docs/PUSHT.md §1 "Rendering", §4 "Rendering"). Anti-aliased or differently-filled edges
//! shift the 96-px bilinear observation by a few intensity levels along every edge, which a
//! policy trained on reference data would see as a domain gap. So this file ports the handful of
//! integer algorithms of pygame's `src_c/draw.c` (pygame 2.x) that the Push-T scene uses, with the
//! same rounding and clipping:
//!
//! - `draw_fillpoly` ([`Canvas::fill_polygon`]): for every scanline `y` in `[miny, maxy]`,
//!   intersect each non-horizontal edge with half-open rule `y1 <= y < y2` (plus the bottom row),
//!   `x = floor((y - y1)·(x2 - x1)/(y2 - y1)) + x1`, sort and fill each pair *inclusively*; then
//!   draw interior horizontal edges. Boundary pixels are therefore part of the fill. (Older
//!   pygame sources truncate toward zero here; the reference frames, made with pygame 2.6.1, are
//!   matched bit-exactly only with the floor, e.g. `sample_frame_512.png`.)
//! - `draw_circle_filled` ([`Canvas::fill_circle`]): the midpoint circle with spans
//!   `[x0 - x, x0 + x - 1]`, so a radius-r disc covers `2r` columns centred between pixels.
//! - `draw_line_width` ([`Canvas::line_width`]): Bresenham, with a `width`-pixel span per step,
//!   horizontal (`[x-(w-1)/2, x+w/2]`) for steep lines, vertical otherwise, after pygame's
//!   `clip_line`.
//!
//! Pixels are stored row-major (y, x), RGB: exactly pygame's surface after the reference's
//! `transpose(1, 0, 2)`, i.e. an HWC image.

/// An RGB colour.
pub type Rgb = [u8; 3];

/// An HWC RGB `u8` pixel buffer with pygame's drawing primitives.
#[derive(Clone, Debug)]
pub struct Canvas {
    width: i32,
    height: i32,
    data: Vec<u8>,
    /// Scratch buffer for polygon intersections (no allocation per polygon).
    xs: Vec<i32>,
}

impl Canvas {
    /// A `width`×`height` canvas filled with black.
    pub fn new(width: usize, height: usize) -> Self {
        Canvas {
            width: width as i32,
            height: height as i32,
            data: vec![0; width * height * 3],
            xs: Vec::with_capacity(16),
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width as usize
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height as usize
    }

    /// The pixels, HWC RGB.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Mutable access to the pixels, HWC RGB.
    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    /// Consumes the canvas and returns its pixels.
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// Fills the whole canvas with one colour (`Surface.fill`).
    pub fn fill(&mut self, c: Rgb) {
        if c[0] == c[1] && c[1] == c[2] {
            self.data.fill(c[0]);
        } else {
            for px in self.data.chunks_exact_mut(3) {
                px.copy_from_slice(&c);
            }
        }
    }

    /// The pixel at (x, y), or `None` outside.
    pub fn get(&self, x: i32, y: i32) -> Option<Rgb> {
        if x < 0 || y < 0 || x >= self.width || y >= self.height {
            return None;
        }
        let i = ((y * self.width + x) * 3) as usize;
        Some([self.data[i], self.data[i + 1], self.data[i + 2]])
    }

    /// `set_at`: one pixel, ignored outside the canvas.
    #[inline]
    pub fn set(&mut self, x: i32, y: i32, c: Rgb) {
        if x < 0 || y < 0 || x >= self.width || y >= self.height {
            return;
        }
        let i = ((y * self.width + x) * 3) as usize;
        self.data[i..i + 3].copy_from_slice(&c);
    }

    /// `drawhorzlineclip`: the inclusive span `[x1, x2]` (either order) of row `y`, clipped.
    #[inline]
    pub fn hline(&mut self, mut x1: i32, y: i32, mut x2: i32, c: Rgb) {
        if y < 0 || y >= self.height {
            return;
        }
        if x2 < x1 {
            std::mem::swap(&mut x1, &mut x2);
        }
        x1 = x1.max(0);
        x2 = x2.min(self.width - 1);
        if x2 < 0 || x1 >= self.width || x1 > x2 {
            return;
        }
        let row = (y * self.width) as usize * 3;
        let span = &mut self.data[row + x1 as usize * 3..row + (x2 as usize + 1) * 3];
        for px in span.chunks_exact_mut(3) {
            px.copy_from_slice(&c);
        }
    }

    /// Fills the inclusive rectangle `[x1, x2] × [y1, y2]`, clipped (not a pygame primitive; used
    /// for overlays).
    pub fn fill_rect(&mut self, x1: i32, y1: i32, x2: i32, y2: i32, c: Rgb) {
        for y in y1.min(y2)..=y1.max(y2) {
            self.hline(x1, y, x2, c);
        }
    }

    /// pygame's `draw_fillpoly`. `pts` are the integer vertices in drawing order (the reference
    /// passes the first vertex again at the end; that is harmless and kept by the caller).
    pub fn fill_polygon(&mut self, pts: &[[i32; 2]], c: Rgb) {
        let n = pts.len();
        if n == 0 {
            return;
        }
        let mut miny = pts[0][1];
        let mut maxy = pts[0][1];
        for p in &pts[1..] {
            miny = miny.min(p[1]);
            maxy = maxy.max(p[1]);
        }
        if miny == maxy {
            // Special case: polygon only one pixel high.
            let minx = pts.iter().map(|p| p[0]).min().unwrap_or(0);
            let maxx = pts.iter().map(|p| p[0]).max().unwrap_or(0);
            self.hline(minx, miny, maxx, c);
            return;
        }
        let mut xs = std::mem::take(&mut self.xs);
        // Rows outside the canvas would be clipped anyway; skipping them keeps far-off polygons
        // cheap without changing any pixel (the `maxy` rule below still uses the true maxy).
        for y in miny.max(0)..=maxy.min(self.height - 1) {
            xs.clear();
            for i in 0..n {
                let ip = if i == 0 { n - 1 } else { i - 1 };
                let (x1, y1, x2, y2);
                if pts[ip][1] < pts[i][1] {
                    (x1, y1, x2, y2) = (pts[ip][0], pts[ip][1], pts[i][0], pts[i][1]);
                } else if pts[ip][1] > pts[i][1] {
                    (x1, y1, x2, y2) = (pts[i][0], pts[i][1], pts[ip][0], pts[ip][1]);
                } else {
                    continue; // horizontal edge: handled below
                }
                if (y >= y1 && y < y2) || (y == maxy && y2 == maxy) {
                    // Floor division (y2 > y1): what pygame 2.6.1's pixels show.
                    let dx = ((y - y1) as i64 * (x2 - x1) as i64).div_euclid((y2 - y1) as i64);
                    xs.push((dx + x1 as i64).clamp(i32::MIN as i64, i32::MAX as i64) as i32);
                }
            }
            xs.sort_unstable();
            for pair in xs.chunks_exact(2) {
                self.hline(pair[0], y, pair[1], c);
            }
        }
        // Horizontal edges strictly between miny and maxy.
        for i in 0..n {
            let ip = if i == 0 { n - 1 } else { i - 1 };
            let y = pts[i][1];
            if miny < y && pts[ip][1] == y && y < maxy {
                self.hline(pts[i][0], y, pts[ip][0], c);
            }
        }
        self.xs = xs;
    }

    /// pygame's `draw_circle_filled` (used by `pygame.draw.circle(..., width=0)`), centre
    /// `(x0, y0)`, integer radius. Does nothing for `radius < 1`, as pygame.
    pub fn fill_circle(&mut self, x0: i32, y0: i32, radius: i32, c: Rgb) {
        if radius < 1 {
            return;
        }
        let mut f = 1 - radius;
        let mut ddf_x = 0;
        let mut ddf_y = -2 * radius;
        let mut x = 0;
        let mut y = radius;
        while x < y {
            if f >= 0 {
                y -= 1;
                ddf_y += 2;
                f += ddf_y;
            }
            x += 1;
            ddf_x += 2;
            f += ddf_x + 1;
            // pygame only draws these rows when the y-step is about to decrease.
            if f >= 0 {
                self.hline(x0 - x, y0 + y - 1, x0 + x - 1, c);
                self.hline(x0 - x, y0 - y, x0 + x - 1, c);
            }
            self.hline(x0 - y, y0 + x - 1, x0 + y - 1, c);
            self.hline(x0 - y, y0 - x, x0 + y - 1, c);
        }
    }

    /// pygame's `clip_line` (Liang–Barsky on the surface's clip rectangle, with pygame's
    /// half-pixel rounding). Returns `None` when the segment misses the canvas.
    fn clip_line(&self, x1: i32, y1: i32, x2: i32, y2: i32) -> Option<(i32, i32, i32, i32)> {
        let p1 = x1 - x2;
        let p2 = -p1;
        let p3 = y1 - y2;
        let p4 = -p3;
        let q1 = x1;
        let q2 = self.width - x1;
        let q3 = y1;
        let q4 = self.height - y1;
        if (p1 == 0 && q1 < 0) || (p2 == 0 && q2 < 0) || (p3 == 0 && q3 < 0) || (p4 == 0 && q4 < 0)
        {
            return None;
        }
        let mut nmax = 0.0f64;
        let mut pmin = 1.0f64;
        for (p, pn, qa, qb) in [(p1, p2, q1, q2), (p3, p4, q3, q4)] {
            if p != 0 {
                let r1 = qa as f64 / p as f64;
                let r2 = qb as f64 / pn as f64;
                if p < 0 {
                    nmax = nmax.max(r1);
                    pmin = pmin.min(r2);
                } else {
                    nmax = nmax.max(r2);
                    pmin = pmin.min(r1);
                }
            }
        }
        if nmax > pmin {
            return None;
        }
        // C: (int)(v < 0 ? v - 0.5 : v + 0.5), i.e. round half away from zero.
        let r = |v: f64| -> i32 { (if v < 0.0 { v - 0.5 } else { v + 0.5 }) as i32 };
        Some((
            x1 + r(p2 as f64 * nmax),
            y1 + r(p4 as f64 * nmax),
            x1 + r(p2 as f64 * pmin),
            y1 + r(p4 as f64 * pmin),
        ))
    }

    /// pygame's 1-px Bresenham `draw_line`, end points included.
    pub fn line(&mut self, mut x1: i32, mut y1: i32, x2: i32, y2: i32, c: Rgb) {
        if x1 == x2 && y1 == y2 {
            self.set(x1, y1, c);
            return;
        }
        if y1 == y2 {
            self.hline(x1, y1, x2, c);
            return;
        }
        if x1 == x2 {
            for y in y1.min(y2)..=y1.max(y2) {
                self.set(x1, y, c);
            }
            return;
        }
        let dx = (x2 - x1).abs();
        let sx = if x1 < x2 { 1 } else { -1 };
        let dy = (y2 - y1).abs();
        let sy = if y1 < y2 { 1 } else { -1 };
        let mut err = (if dx > dy { dx } else { -dy }) / 2;
        while x1 != x2 || y1 != y2 {
            self.set(x1, y1, c);
            let e2 = err;
            if e2 > -dx {
                err -= dy;
                x1 += sx;
            }
            if e2 < dy {
                err += dx;
                y1 += sy;
            }
        }
        self.set(x2, y2, c);
    }

    /// pygame's `draw_line_width` (what `pygame.draw.line`/`lines` with `width > 1` call).
    pub fn line_width(&mut self, x1: i32, y1: i32, x2: i32, y2: i32, width: i32, c: Rgb) {
        if width < 1 {
            return;
        }
        let (end_x, end_y) = (x2, y2);
        let xinc = (x1 - x2).abs() <= (y1 - y2).abs();
        let dx = (x2 - x1).abs();
        let sx = if x1 < x2 { 1 } else { -1 };
        let dy = (y2 - y1).abs();
        let sy = if y1 < y2 { 1 } else { -1 };
        let mut err = (if dx > dy { dx } else { -dy }) / 2;
        let Some((mut x1, mut y1, x2, y2)) = self.clip_line(x1, y1, x2, y2) else {
            return;
        };
        if width == 1 {
            self.line(x1, y1, x2, y2, c);
            return;
        }
        let sign = |v: i32, d: i32| -> i32 {
            if v > 0 {
                1
            } else if v < 0 {
                -1
            } else {
                d
            }
        };
        let (mut lt, mut rb) = if xinc {
            (x1 - (width - 1) / 2, x1 + width / 2)
        } else {
            (y1 - (width - 1) / 2, y1 + width / 2)
        };
        while sign(x1 - x2, sx) != sx || sign(y1 - y2, sy) != sy {
            if xinc {
                self.hline(lt, y1, rb, c);
            } else {
                for y in lt..=rb {
                    self.set(x1, y, c);
                }
            }
            let e2 = err;
            if e2 > -dx {
                err -= dy;
                x1 += sx;
                if xinc {
                    lt += sx;
                    rb += sx;
                }
            }
            if e2 < dy {
                err += dx;
                y1 += sy;
                if !xinc {
                    lt += sy;
                    rb += sy;
                }
            }
        }
        let (w, h) = (self.width, self.height);
        let inside = move |x: i32, y: i32| x >= 0 && y >= 0 && x < w && y < h;
        if xinc {
            while y1 != end_y && (inside(lt, y1) || inside(rb, y1)) {
                self.hline(lt, y1, rb, c);
                let e2 = err;
                if e2 > -dx {
                    err -= dy;
                    lt += sx;
                    rb += sx;
                }
                if e2 < dy {
                    err += dx;
                    y1 += sy;
                }
            }
            self.hline(lt, y1, rb, c);
        } else {
            while x1 != end_x && (inside(x1, lt) || inside(x1, rb)) {
                for y in lt..=rb {
                    self.set(x1, y, c);
                }
                let e2 = err;
                if e2 > -dx {
                    err -= dy;
                    x1 += sx;
                }
                if e2 < dy {
                    err += dx;
                    lt += sy;
                    rb += sy;
                }
            }
            for y in lt..=rb {
                self.set(x1, y, c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(c: &Canvas, col: Rgb) -> usize {
        c.data().chunks_exact(3).filter(|p| *p == col).count()
    }

    #[test]
    fn circle_radius_2_is_pygames_4x4_disc() {
        // pygame.draw.circle(s, c, (5,5), 2) covers a 4x4 block minus nothing: rows 3..=6.
        let mut c = Canvas::new(12, 12);
        c.fill_circle(5, 5, 2, [255, 0, 0]);
        let mut rows = vec![];
        for y in 0..12 {
            let xs: Vec<i32> = (0..12)
                .filter(|&x| c.get(x, y) == Some([255, 0, 0]))
                .collect();
            if !xs.is_empty() {
                rows.push((y, xs[0], *xs.last().unwrap()));
            }
        }
        assert_eq!(rows, vec![(3, 4, 5), (4, 3, 6), (5, 3, 6), (6, 4, 5)]);
    }

    #[test]
    fn polygon_fill_includes_boundary() {
        let mut c = Canvas::new(10, 10);
        c.fill_polygon(&[[1, 1], [5, 1], [5, 4], [1, 4], [1, 1]], [9, 9, 9]);
        assert_eq!(count(&c, [9, 9, 9]), 5 * 4);
    }
}
