//! The plan view of a flight: the map from above with the estimated track.

use crate::{
    box_colour, extent, legend, mesh, render, tick_style, title_style, with_legend_strip, Draw,
    Figure, Mark, PlotError, LEGEND_W,
};
use plotters::coord::Shift;
use plotters::prelude::*;
use world::{BoxKind, World};

/// Margin around the map, metres.
const PAD_M: f64 = 0.3;

/// Draws the plan view of `world` with the estimated track (NED metres): north up, east
/// right, the same scale on both axes; boxes coloured by kind (walls, obstacles, platforms),
/// goals with their names, the track and its start, a legend.
///
/// # Errors
/// The font cannot be loaded, or drawing or encoding fails.
pub fn plan_view(
    world: &World,
    track_ned_m: &[[f32; 3]],
    title: &str,
) -> Result<Figure, PlotError> {
    plan_view_tracks(world, &[("track (estimated)", track_ned_m)], title)
}

/// The plan view with several named tracks (a team's vehicles), each in its own colour with
/// its start ringed.
///
/// # Errors
/// The font cannot be loaded, or drawing or encoding fails.
pub fn plan_view_tracks(
    world: &World,
    tracks_ned_m: &[(&str, &[[f32; 3]])],
    title: &str,
) -> Result<Figure, PlotError> {
    let all: Vec<[f32; 3]> = tracks_ned_m
        .iter()
        .flat_map(|(_, t)| t.iter().copied())
        .collect();
    let (n0, n1, e0, e1) = extent(world, &all);
    let (n0, n1, e0, e1) = (n0 - PAD_M, n1 + PAD_M, e0 - PAD_M, e1 + PAD_M);
    // About 800 pixels along the longer side of the map.
    let scale = (800.0 / (n1 - n0).max(e1 - e0)).clamp(8.0, 160.0);
    let w = ((e1 - e0) * scale + f64::from(LEGEND_W) + 90.0).max(640.0);
    let h = ((n1 - n0) * scale + 130.0).max(360.0);
    let plan = Plan {
        world,
        tracks: tracks_ned_m
            .iter()
            .map(|(name, t)| {
                (
                    *name,
                    t.iter()
                        .map(|p| (f64::from(p[1]), f64::from(p[0])))
                        .filter(|p| p.0.is_finite() && p.1.is_finite())
                        .collect(),
                )
            })
            .collect(),
        title,
        north: (n0, n1),
        east: (e0, e1),
    };
    render(&plan, (w.round() as u32, h.round() as u32))
}

/// Track colours, in order (the first is the single-flight plan view's).
const TRACK_COLOURS: [RGBColor; 4] = [
    RGBColor(0xc0, 0x39, 0x2b),
    RGBColor(0x29, 0x80, 0xb9),
    RGBColor(0x8e, 0x44, 0xad),
    RGBColor(0xd3, 0x54, 0x00),
];

struct Plan<'a> {
    world: &'a World,
    /// Named tracks of (east, north) points.
    tracks: Vec<(&'a str, Vec<(f64, f64)>)>,
    title: &'a str,
    north: (f64, f64),
    east: (f64, f64),
}

impl Plan<'_> {
    /// Axis ranges (east, north) that fill a plotting area of `px` pixels at one scale, the
    /// map centred in it.
    fn ranges(&self, (pw, ph): (u32, u32)) -> ((f64, f64), (f64, f64)) {
        let (pw, ph) = (f64::from(pw.max(1)), f64::from(ph.max(1)));
        let (de, dn) = (self.east.1 - self.east.0, self.north.1 - self.north.0);
        let scale = (pw / de).min(ph / dn);
        let ec = (self.east.0 + self.east.1) / 2.0;
        let half_e = pw / scale / 2.0;
        let nc = (self.north.0 + self.north.1) / 2.0;
        let half = ph / scale / 2.0;
        ((ec - half_e, ec + half_e), (nc - half, nc + half))
    }
}

impl Draw for Plan<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        let (area, strip) = with_legend_strip(&root.titled(self.title, title_style())?);
        let builder = || {
            let mut b = ChartBuilder::on(&area);
            b.margin(12).x_label_area_size(45).y_label_area_size(60);
            b
        };
        let probe = builder().build_cartesian_2d(0.0..1.0, 0.0..1.0)?;
        let (east, north) = self.ranges(probe.plotting_area().dim_in_pixel());
        drop(probe);
        let mut chart = builder().build_cartesian_2d(east.0..east.1, north.0..north.1)?;
        mesh(&mut chart, "east, m", "north, m").draw()?;
        let mut entries = Vec::new();
        // Platforms first: walls and obstacles standing on them stay visible.
        for (kind, name) in [
            (BoxKind::Platform, "platforms"),
            (BoxKind::Wall, "walls"),
            (BoxKind::Obstacle, "obstacles"),
        ] {
            let colour = box_colour(kind);
            let boxes: Vec<_> = self
                .world
                .boxes
                .iter()
                .filter(|b| b.kind == kind)
                .map(|b| {
                    Rectangle::new(
                        [(b.min_m[1], b.min_m[0]), (b.max_m[1], b.max_m[0])],
                        colour.filled(),
                    )
                })
                .collect();
            if !boxes.is_empty() {
                chart.draw_series(boxes)?;
                entries.push((name, Mark::Square(colour)));
            }
        }
        let mut started = false;
        for (k, (name, track)) in self.tracks.iter().enumerate() {
            if track.is_empty() {
                continue;
            }
            let colour = TRACK_COLOURS[k % TRACK_COLOURS.len()];
            chart.draw_series(LineSeries::new(
                track.iter().copied(),
                colour.stroke_width(2),
            ))?;
            entries.push((*name, Mark::Line(colour)));
            chart.draw_series(
                track
                    .first()
                    .map(|&p| Circle::new(p, 6, colour.stroke_width(2))),
            )?;
            if !started {
                started = true;
                entries.push(("start", Mark::Ring(colour)));
            }
        }
        let goal = RGBColor(0x27, 0xae, 0x60);
        if !self.world.goals.is_empty() {
            chart.draw_series(self.world.goals.iter().map(|g| {
                EmptyElement::at((g.pos_ned_m.y, g.pos_ned_m.x))
                    + Circle::new((0, 0), 6, goal.filled())
                    + Text::new(g.name.clone(), (8, -18), tick_style())
            }))?;
            entries.push(("goals", Mark::Dot(goal)));
        }
        legend(&strip, 12, &entries)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_keep_one_scale_and_the_whole_map() {
        let w = World::default_arena();
        let plan = Plan {
            world: &w,
            tracks: Vec::new(),
            title: "t",
            north: (0.0, 10.0),
            east: (-1.0, 3.0),
        };
        for px in [(600, 300), (300, 600), (500, 500)] {
            let ((e0, e1), (n0, n1)) = plan.ranges(px);
            let east_m_per_px = (e1 - e0) / f64::from(px.0);
            let north_m_per_px = (n1 - n0) / f64::from(px.1);
            assert!(
                (east_m_per_px - north_m_per_px).abs() < 1e-9,
                "{px:?}: {east_m_per_px} vs {north_m_per_px}"
            );
            assert!(e0 <= -1.0 && e1 >= 3.0 && n0 <= 0.0 && n1 >= 10.0, "{px:?}");
        }
    }
}
