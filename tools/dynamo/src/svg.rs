//! Minimal SVG line charts for `dynamo report`.
//!
//! Written by hand rather than with plotters: the two charts the report needs are a few
//! polylines with axes, and plotters' text rendering pulls in a font stack (font-kit or
//! ab_glyph plus system fonts) that the robot's compute box and CI images do not need. SVG
//! text is left to the viewer, so no font is needed here.

use std::fmt::Write;

/// One line of a chart.
pub struct Series {
    /// Legend label.
    pub label: String,
    /// (x, y) points in data units.
    pub points: Vec<(f64, f64)>,
    /// Dashed (budgets, references).
    pub dashed: bool,
}

/// A chart.
pub struct Chart {
    /// Title.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Log10 scale on y.
    pub y_log: bool,
    /// X tick positions (data units) with labels.
    pub x_ticks: Vec<(f64, String)>,
    /// Lines.
    pub series: Vec<Series>,
}

const COLORS: [&str; 8] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#111111",
];

impl Chart {
    /// Render to an SVG document (800x480).
    pub fn render(&self) -> String {
        let (w, h) = (800.0, 480.0);
        let (ml, mr, mt, mb) = (80.0, 180.0, 40.0, 60.0);
        let pts = self.series.iter().flat_map(|s| s.points.iter());
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for &(x, y) in pts {
            if !(x.is_finite() && y.is_finite()) || (self.y_log && y <= 0.0) {
                continue;
            }
            x0 = x0.min(x);
            x1 = x1.max(x);
            let yy = if self.y_log { y.log10() } else { y };
            y0 = y0.min(yy);
            y1 = y1.max(yy);
        }
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if self.y_log {
            y0 = y0.floor();
            y1 = y1.ceil().max(y0 + 1.0);
        } else {
            y0 = y0.min(0.0);
            y1 = if y1 > y0 { y1 * 1.05 } else { y0 + 1.0 };
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let px = |x: f64| ml + (x - x0) / (x1 - x0) * (w - ml - mr);
        let py = |y: f64| {
            let v = if self.y_log { y.max(1e-12).log10() } else { y };
            h - mb - (v - y0) / (y1 - y0) * (h - mt - mb)
        };
        let mut s = String::new();
        let _ = write!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
        );
        let _ = write!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
        let _ = write!(
            s,
            r#"<text x="{}" y="24" font-size="16" text-anchor="middle">{}</text>"#,
            (w - mr + ml) / 2.0,
            esc(&self.title)
        );
        // Axes and grid.
        let _ = write!(
            s,
            r##"<rect x="{ml}" y="{mt}" width="{}" height="{}" fill="none" stroke="#444"/>"##,
            w - ml - mr,
            h - mt - mb
        );
        let y_ticks: Vec<f64> = if self.y_log {
            (y0 as i32..=y1 as i32).map(|e| 10f64.powi(e)).collect()
        } else {
            (0..=5).map(|k| y0 + (y1 - y0) * k as f64 / 5.0).collect()
        };
        for t in y_ticks {
            let y = py(t);
            let _ = write!(
                s,
                r##"<line x1="{ml}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#ddd"/>"##,
                w - mr
            );
            let _ = write!(
                s,
                r#"<text x="{}" y="{:.1}" text-anchor="end">{}</text>"#,
                ml - 6.0,
                y + 4.0,
                fmt_num(t)
            );
        }
        for (t, label) in self
            .x_ticks
            .iter()
            .filter(|(t, _)| *t >= x0 - 1e-9 && *t <= x1 + 1e-9)
        {
            let x = px(*t);
            let _ = write!(
                s,
                r##"<line x1="{x:.1}" y1="{mt}" x2="{x:.1}" y2="{}" stroke="#ddd"/>"##,
                h - mb
            );
            let _ = write!(
                s,
                r#"<text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"#,
                h - mb + 18.0,
                esc(label)
            );
        }
        let _ = write!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
            (w - mr + ml) / 2.0,
            h - 14.0,
            esc(&self.x_label)
        );
        let _ = write!(
            s,
            r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">{}</text>"#,
            (h - mb + mt) / 2.0,
            (h - mb + mt) / 2.0,
            esc(&self.y_label)
        );
        for (i, ser) in self.series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let mut d = String::new();
            for &(x, y) in &ser.points {
                if x.is_finite() && y.is_finite() && !(self.y_log && y <= 0.0) {
                    let _ = write!(d, "{:.1},{:.1} ", px(x), py(y));
                }
            }
            let dash = if ser.dashed {
                r#" stroke-dasharray="6 4""#
            } else {
                ""
            };
            let _ = write!(
                s,
                r#"<polyline fill="none" stroke="{color}" stroke-width="1.8"{dash} points="{d}"/>"#
            );
            let ly = mt + 16.0 + i as f64 * 18.0;
            let lx = w - mr + 12.0;
            let _ = write!(
                s,
                r#"<line x1="{lx}" y1="{ly}" x2="{}" y2="{ly}" stroke="{color}" stroke-width="2"{dash}/>"#,
                lx + 24.0
            );
            let _ = write!(
                s,
                r#"<text x="{}" y="{}">{}</text>"#,
                lx + 30.0,
                ly + 4.0,
                esc(&ser.label)
            );
        }
        s.push_str("</svg>\n");
        s
    }
}

fn esc(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn fmt_num(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v >= 1000.0 {
        format!("{:.0}", v)
    } else if v >= 1.0 {
        format!("{:.1}", v)
    } else {
        format!("{:.3}", v)
    }
}
