//! Plots of a flight (SVG): the plan view (the map's boxes, the goals and the estimated track),
//! and time series (the altitude evaluation).
//!
//! Hand-written SVG keeps the dependency list short; any browser or Foxglove-free viewer
//! shows it.

use std::fmt::Write;
use world::{BoxKind, World};

/// Pixels per metre.
const SCALE: f64 = 60.0;
/// Margin, pixels.
const MARGIN: f64 = 20.0;

/// Renders the plan view: north up, east to the right.
pub fn plan_view_svg(world: &World, track_ned_m: &[[f32; 3]], title: &str) -> String {
    let (mut n0, mut n1, mut e0, mut e1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let mut grow = |n: f64, e: f64| {
        n0 = n0.min(n);
        n1 = n1.max(n);
        e0 = e0.min(e);
        e1 = e1.max(e);
    };
    for b in &world.boxes {
        grow(b.min_m[0], b.min_m[1]);
        grow(b.max_m[0], b.max_m[1]);
    }
    for p in track_ned_m {
        grow(f64::from(p[0]), f64::from(p[1]));
    }
    for g in &world.goals {
        grow(g.pos_ned_m.x, g.pos_ned_m.y);
    }
    if n0 > n1 {
        (n0, n1, e0, e1) = (0.0, 1.0, 0.0, 1.0);
    }
    let w = (e1 - e0) * SCALE + 2.0 * MARGIN;
    let h = (n1 - n0) * SCALE + 2.0 * MARGIN + 24.0;
    // North up: y grows downwards in SVG.
    let x = |e: f64| MARGIN + (e - e0) * SCALE;
    let y = |n: f64| 24.0 + MARGIN + (n1 - n) * SCALE;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}">"#
    );
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##);
    let _ = writeln!(
        s,
        r#"<text x="{MARGIN}" y="16" font-family="sans-serif" font-size="13">{title}</text>"#
    );
    for b in &world.boxes {
        let fill = match b.kind {
            BoxKind::Wall => "#8a8f99",
            BoxKind::Obstacle => "#e07b39",
            BoxKind::Platform => "#9cc3e6",
        };
        let _ = writeln!(
            s,
            r#"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{fill}"><title>{}</title></rect>"#,
            x(b.min_m[1]),
            y(b.max_m[0]),
            (b.max_m[1] - b.min_m[1]) * SCALE,
            (b.max_m[0] - b.min_m[0]) * SCALE,
            b.name
        );
    }
    if !track_ned_m.is_empty() {
        let pts: Vec<String> = track_ned_m
            .iter()
            .map(|p| format!("{:.1},{:.1}", x(f64::from(p[1])), y(f64::from(p[0]))))
            .collect();
        let _ = writeln!(
            s,
            r##"<polyline points="{}" fill="none" stroke="#c0392b" stroke-width="2"/>"##,
            pts.join(" ")
        );
    }
    for g in &world.goals {
        let _ = writeln!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="5" fill="#27ae60"/><text x="{:.1}" y="{:.1}" font-family="sans-serif" font-size="11">{}</text>"##,
            x(g.pos_ned_m.y),
            y(g.pos_ned_m.x),
            x(g.pos_ned_m.y) + 7.0,
            y(g.pos_ned_m.x) - 7.0,
            g.name
        );
    }
    s.push_str("</svg>\n");
    s
}

/// One line of a time-series plot.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    /// Legend name.
    pub name: &'a str,
    /// SVG colour.
    pub color: &'a str,
    /// (seconds, value) points.
    pub points: &'a [(f64, f64)],
}

/// Renders lines over time (or any x: `x_label` names it), with labelled vertical markers
/// (e.g. detected events).
pub fn time_series_svg(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series<'_>],
    markers: &[(f64, String)],
) -> String {
    let (w, h) = (900.0, 420.0);
    let (left, right, top, bottom) = (60.0, 20.0, 40.0, 40.0);
    let (mut t0, mut t1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in series.iter().flat_map(|s| s.points.iter()) {
        if p.0.is_finite() && p.1.is_finite() {
            t0 = t0.min(p.0);
            t1 = t1.max(p.0);
            v0 = v0.min(p.1);
            v1 = v1.max(p.1);
        }
    }
    if t0 >= t1 {
        (t0, t1) = (0.0, 1.0);
    }
    if v0 >= v1 {
        (v0, v1) = (v0.min(0.0), v0.max(0.0) + 1.0);
    }
    let pad = 0.05 * (v1 - v0);
    let (v0, v1) = (v0 - pad, v1 + pad);
    let x = |t: f64| left + (t - t0) / (t1 - t0) * (w - left - right);
    let y = |v: f64| top + (v1 - v) / (v1 - v0) * (h - top - bottom);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"#
    );
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##);
    let _ = writeln!(
        s,
        r#"<text x="{left}" y="18" font-family="sans-serif" font-size="13">{title}</text>"#
    );
    // Axes with a few ticks.
    let _ = writeln!(
        s,
        r##"<rect x="{left}" y="{top}" width="{}" height="{}" fill="none" stroke="#555"/>"##,
        w - left - right,
        h - top - bottom
    );
    for k in 0..=5 {
        let v = v0 + (v1 - v0) * f64::from(k) / 5.0;
        let t = t0 + (t1 - t0) * f64::from(k) / 5.0;
        let _ = writeln!(
            s,
            r##"<text x="{:.1}" y="{:.1}" font-family="sans-serif" font-size="10" text-anchor="end">{v:.2}</text><text x="{:.1}" y="{:.1}" font-family="sans-serif" font-size="10" text-anchor="middle">{t:.0}</text>"##,
            left - 4.0,
            y(v) + 3.0,
            x(t),
            h - bottom + 14.0
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" font-family="sans-serif" font-size="11" text-anchor="middle">{x_label}</text><text x="14" y="{:.1}" font-family="sans-serif" font-size="11" transform="rotate(-90 14 {:.1})" text-anchor="middle">{y_label}</text>"#,
        left + (w - left - right) / 2.0,
        h - 6.0,
        top + (h - top - bottom) / 2.0,
        top + (h - top - bottom) / 2.0
    );
    for (t, label) in markers {
        let _ = writeln!(
            s,
            r##"<line x1="{0:.1}" y1="{top}" x2="{0:.1}" y2="{1:.1}" stroke="#8e44ad" stroke-dasharray="4 3"/><text x="{2:.1}" y="{3:.1}" font-family="sans-serif" font-size="10" fill="#8e44ad">{label}</text>"##,
            x(*t),
            h - bottom,
            x(*t) + 3.0,
            top + 12.0
        );
    }
    for (i, ser) in series.iter().enumerate() {
        let pts: Vec<String> = ser
            .points
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(|p| format!("{:.1},{:.1}", x(p.0), y(p.1)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="1.5"><title>{}</title></polyline>"#,
            pts.join(" "),
            ser.color,
            ser.name
        );
        let ly = top + 14.0 + 14.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{0:.1}" y1="{ly:.1}" x2="{1:.1}" y2="{ly:.1}" stroke="{2}" stroke-width="2"/><text x="{3:.1}" y="{4:.1}" font-family="sans-serif" font-size="11">{5}</text>"#,
            w - right - 170.0,
            w - right - 150.0,
            ser.color,
            w - right - 145.0,
            ly + 4.0,
            ser.name
        );
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn svg_has_every_box_goal_and_the_track() {
        let w = World::default_arena();
        let svg = plan_view_svg(&w, &[[1.0, 1.0, -1.5], [5.0, 1.0, -1.5]], "t");
        assert_eq!(svg.matches("<rect x=").count(), w.boxes.len());
        assert_eq!(svg.matches("<circle").count(), w.goals.len());
        assert!(svg.contains("<polyline"));
    }

    #[test]
    fn time_series_has_each_line_and_marker() {
        let a = [(0.0, 1.0), (1.0, 2.0)];
        let b = [(0.0, 0.5), (2.0, 0.5)];
        let svg = time_series_svg(
            "t",
            "time, s",
            "m",
            &[
                Series {
                    name: "a",
                    color: "#000",
                    points: &a,
                },
                Series {
                    name: "b",
                    color: "#f00",
                    points: &b,
                },
            ],
            &[(1.5, "step".into())],
        );
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains(">step</text>"));
    }
}
