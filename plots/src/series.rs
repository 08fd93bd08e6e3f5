//! Lines over time (or any x) with labelled vertical markers.

use crate::{
    finite, legend, mesh, render, span, tick_style, title_style, with_legend_strip, Draw, Figure,
    Mark, PlotError,
};
use plotters::coord::Shift;
use plotters::prelude::*;

/// One line of a time-series plot.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    /// Legend name.
    pub name: &'a str,
    /// Colour, RGB.
    pub colour: [u8; 3],
    /// (x, value) points; non-finite ones are skipped.
    pub points: &'a [(f64, f64)],
}

/// Draws `series` over x (`x_label` names it, with its unit; so does `y_label` for the
/// values), with dashed vertical markers labelled at the top (e.g. detected events), a
/// legend of the series, and `title`.
///
/// # Errors
/// The font cannot be loaded, or drawing or encoding fails.
pub fn time_series(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series<'_>],
    markers: &[(f64, String)],
) -> Result<Figure, PlotError> {
    let plot = TimeSeries {
        title,
        x_label,
        y_label,
        series,
        markers,
    };
    render(&plot, (1100, 480))
}

struct TimeSeries<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    series: &'a [Series<'a>],
    markers: &'a [(f64, String)],
}

impl Draw for TimeSeries<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        let (area, strip) = with_legend_strip(&root.titled(self.title, title_style())?);
        let points = || self.series.iter().flat_map(|s| finite(s.points));
        let (x0, x1) = span(
            points()
                .map(|p| p.0)
                .chain(self.markers.iter().map(|m| m.0)),
            0.0,
            (0.0, 1.0),
        );
        let (y0, y1) = span(points().map(|p| p.1), 0.08, (0.0, 1.0));
        let mut chart = ChartBuilder::on(&area)
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        mesh(&mut chart, self.x_label, self.y_label).draw()?;
        let marker = RGBColor(0x8e, 0x44, 0xad);
        for (t, label) in self.markers.iter().filter(|m| m.0.is_finite()) {
            chart.draw_series(DashedLineSeries::new(
                [(*t, y0), (*t, y1)],
                6,
                4,
                marker.stroke_width(1),
            ))?;
            chart.draw_series(std::iter::once(
                EmptyElement::at((*t, y1))
                    + Text::new(label.clone(), (4, 4), tick_style().color(&marker)),
            ))?;
        }
        let mut entries = Vec::new();
        for s in self.series {
            let [r, g, b] = s.colour;
            let colour = RGBColor(r, g, b);
            chart.draw_series(LineSeries::new(finite(s.points), colour.stroke_width(2)))?;
            entries.push((s.name, Mark::Line(colour)));
        }
        legend(&strip, 12, &entries)?;
        Ok(())
    }
}
