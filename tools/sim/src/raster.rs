//! A tiny RGB canvas with rectangles, lines and a built-in 5x7 bitmap font, written as PNG.
//!
//! Why by hand: the charts here are a few bars, lines and labels. plotters' bitmap backend
//! needs a TrueType font from the system (font-kit) or an embedded font file for any text,
//! and robot compute boxes often have no fonts installed; a 5x7 bitmap font is ~60 lines and
//! renders the same everywhere, which also keeps the PNGs byte-for-byte reproducible.

use std::path::Path;

/// An RGB colour.
pub type Rgb = [u8; 3];

/// White.
pub const WHITE: Rgb = [255, 255, 255];
/// Black.
pub const BLACK: Rgb = [0, 0, 0];
/// Light grey (grid lines).
pub const GREY: Rgb = [210, 210, 210];
/// Series colours.
pub const PALETTE: [Rgb; 4] = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40]];

/// A canvas, row-major RGB.
pub struct Canvas {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Pixels.
    pub rgb: Vec<u8>,
    /// Drawing is limited to this rectangle (x0, y0, x1, y1 exclusive) when set.
    pub clip: Option<(i64, i64, i64, i64)>,
}

/// 5x7 glyphs: 7 rows, the low 5 bits of each (bit 4 = leftmost column).
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        'x' | '*' => [0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x00],
        _ => [0; 7],
    }
}

impl Canvas {
    /// A white canvas.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            rgb: vec![255; width * height * 3],
            clip: None,
        }
    }

    /// Set one pixel (clipped).
    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if let Some((x0, y0, x1, y1)) = self.clip {
            if x < x0 || y < y0 || x >= x1 || y >= y1 {
                return;
            }
        }
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Filled rectangle from (x0, y0) to (x1, y1) exclusive (any order).
    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.min(y1)..y0.max(y1) {
            for x in x0.min(x1)..x0.max(x1) {
                self.put(x, y, c);
            }
        }
    }

    /// A line (Bresenham), `thick` pixels wide.
    pub fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb, thick: i64) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            for ox in 0..thick {
                for oy in 0..thick {
                    self.put(x + ox - thick / 2, y + oy - thick / 2, c);
                }
            }
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text with its top-left at (x, y), each font pixel `scale` pixels.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb, scale: i64) {
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let gx = x + k as i64 * 6 * scale;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.rect(
                            gx + col * scale,
                            y + row as i64 * scale,
                            gx + (col + 1) * scale,
                            y + (row as i64 + 1) * scale,
                            c,
                        );
                    }
                }
            }
        }
    }

    /// Width of `s` in pixels at `scale`.
    pub fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 6 * scale
    }

    /// Write as an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> Result<(), String> {
        let f = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(f),
            self.width as u32,
            self.height as u32,
        );
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc
            .write_header()
            .map_err(|e| format!("{}: {e}", path.display()))?;
        w.write_image_data(&self.rgb)
            .map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// A bar chart with error bars: one bar per (label, value, error), values in [0, 1] shown as
/// percentages, `error` the half-width of the 95 % confidence interval of the mean. The chart
/// widens with the number of bars so labels never overlap.
pub fn bar_chart(title: &str, bars: &[(String, f64, f64)], path: &Path) -> Result<(), String> {
    let (left, right, top, bottom) = (70i64, 20i64, 50i64, 60i64);
    let longest = bars.iter().map(|b| b.0.chars().count()).max().unwrap_or(1) as i64;
    // Each bar's slot holds its label at scale 2 (12 px a character) with a margin.
    let slot = (longest * 12 + 16).max(110);
    let w = (left + right + slot * bars.len().max(1) as i64).max(640) as usize;
    let h = 420usize;
    let mut c = Canvas::new(w, h);
    let plot_h = h as i64 - top - bottom;
    let plot_w = w as i64 - left - right;
    c.text(left, 15, title, BLACK, 2);
    for k in 0..=10 {
        let y = top + plot_h - plot_h * k / 10;
        c.line(left, y, left + plot_w, y, GREY, 1);
        let label = format!("{}%", k * 10);
        c.text(
            left - 8 - Canvas::text_width(&label, 1),
            y - 3,
            &label,
            BLACK,
            1,
        );
    }
    c.line(left, top, left, top + plot_h, BLACK, 1);
    c.line(left, top + plot_h, left + plot_w, top + plot_h, BLACK, 1);
    let slot = plot_w / bars.len().max(1) as i64;
    for (i, (label, value, err)) in bars.iter().enumerate() {
        let x0 = left + slot * i as i64 + slot / 4;
        let x1 = x0 + slot / 2;
        let y = |v: f64| top + plot_h - (plot_h as f64 * v.clamp(0.0, 1.0)) as i64;
        c.rect(x0, y(*value), x1, top + plot_h, PALETTE[i % PALETTE.len()]);
        let xm = (x0 + x1) / 2;
        let (ylo, yhi) = (y(value - err), y(value + err));
        c.line(xm, ylo, xm, yhi, BLACK, 2);
        c.line(xm - 8, ylo, xm + 8, ylo, BLACK, 2);
        c.line(xm - 8, yhi, xm + 8, yhi, BLACK, 2);
        // The value centred above the whisker's top.
        let v = format!("{:.1}%", 100.0 * value);
        c.text(
            xm - Canvas::text_width(&v, 2) / 2,
            (yhi - 20).max(top - 16),
            &v,
            BLACK,
            2,
        );
        c.text(
            xm - Canvas::text_width(label, 2) / 2,
            top + plot_h + 12,
            label,
            BLACK,
            2,
        );
    }
    c.text(
        left,
        h as i64 - 22,
        "bars: mean scene success rate; whiskers: 95% confidence interval of the mean",
        BLACK,
        1,
    );
    c.write_png(path)
}
