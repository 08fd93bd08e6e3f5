//! A plan-view plot of a flight (SVG): the map's boxes, the goals and the estimated track.
//!
//! Hand-written SVG keeps the dependency list short; any browser or Foxglove-free viewer
//! shows it.

use sitl::world::{BoxKind, World};
use std::fmt::Write;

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
}
