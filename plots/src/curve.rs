//! The learning curve, from the CSV files the trainer writes (`learning_curve.csv`:
//! states, episodes, wall_s, mean_return_50, success_50, collisions_50, ...;
//! `validation.csv`: states, goals, attempts, ...).

use crate::{
    finite, label_style, legend, mesh, render, span, title_style, with_legend_strip, Draw, Figure,
    Mark, PlotError,
};
use plotters::coord::Shift;
use plotters::prelude::*;

/// x of both panels.
const X_DESC: &str = "training states (simulator steps)";

/// The numeric columns of a CSV's rows (header skipped; a cell that is not a number is NaN).
fn rows(csv: &str) -> Vec<Vec<f64>> {
    csv.lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|x| x.trim().parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

/// (column x, column y) of the rows that have both.
fn pairs(rows: &[Vec<f64>], x: usize, y: usize) -> Vec<(f64, f64)> {
    let points: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| Some((*r.get(x)?, *r.get(y)?)))
        .collect();
    finite(&points).collect()
}

/// Draws the learning curve from the trainer's `learning_curve.csv` and `validation.csv`
/// text: top panel the mean episode return over the last 50 episodes; bottom panel, on 0..1,
/// the success and collision rates over the last 50 episodes and each validation's fraction
/// of goals reached. Rows that do not parse are skipped. `title` names the learner (e.g. "TD3
/// learning curve").
///
/// # Errors
/// The font cannot be loaded, or drawing or encoding fails.
pub fn learning_curve(
    title: &str,
    curve_csv: &str,
    validation_csv: &str,
) -> Result<Figure, PlotError> {
    let curve = rows(curve_csv);
    let val = rows(validation_csv);
    let validation: Vec<(f64, f64)> = val
        .iter()
        .filter_map(|r| Some((*r.first()?, r.get(1)? / r.get(2)?.max(1.0))))
        .collect();
    let plot = Curve {
        title,
        ret: pairs(&curve, 0, 3),
        success: pairs(&curve, 0, 4),
        collision: pairs(&curve, 0, 5),
        validation: finite(&validation).collect(),
    };
    render(&plot, (1100, 760))
}

struct Curve<'a> {
    title: &'a str,
    ret: Vec<(f64, f64)>,
    success: Vec<(f64, f64)>,
    collision: Vec<(f64, f64)>,
    validation: Vec<(f64, f64)>,
}

/// Blue of the return line.
const RETURN: RGBColor = RGBColor(41, 128, 185);
/// Green of the success rate.
const SUCCESS: RGBColor = RGBColor(39, 174, 96);
/// Red of the collision rate.
const COLLISION: RGBColor = RGBColor(192, 57, 43);

impl Draw for Curve<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        let area = root.titled(self.title, title_style())?;
        let panels = area.split_evenly((2, 1));
        let (x0, x1) = span(
            [&self.ret, &self.success, &self.collision, &self.validation]
                .into_iter()
                .flat_map(|s| s.iter().map(|p| p.0))
                .chain([0.0]),
            0.0,
            (0.0, 1.0),
        );
        let states = |v: &f64| format!("{v:.0}");
        if let Some(top) = panels.first() {
            let (top, strip) = with_legend_strip(top);
            let (y0, y1) = span(self.ret.iter().map(|p| p.1), 0.08, (0.0, 1.0));
            let mut chart = ChartBuilder::on(&top)
                .caption("return (mean over the last 50 episodes)", label_style())
                .margin(12)
                .x_label_area_size(45)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, y0..y1)?;
            mesh(&mut chart, X_DESC, "return (sum of rewards)")
                .x_label_formatter(&states)
                .draw()?;
            chart.draw_series(LineSeries::new(
                self.ret.iter().copied(),
                RETURN.stroke_width(2),
            ))?;
            legend(
                &strip,
                40,
                &[("mean return, last 50 episodes", Mark::Line(RETURN))],
            )?;
        }
        if let Some(bottom) = panels.get(1) {
            let (bottom, strip) = with_legend_strip(bottom);
            let mut chart = ChartBuilder::on(&bottom)
                .caption("rates (last 50 episodes) and validation", label_style())
                .margin(12)
                .x_label_area_size(45)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, -0.02..1.05)?;
            mesh(&mut chart, X_DESC, "fraction (0 to 1)")
                .x_label_formatter(&states)
                .draw()?;
            chart.draw_series(LineSeries::new(
                self.success.iter().copied(),
                SUCCESS.stroke_width(2),
            ))?;
            chart.draw_series(LineSeries::new(
                self.collision.iter().copied(),
                COLLISION.stroke_width(2),
            ))?;
            chart.draw_series(self.validation.iter().map(|&p| {
                EmptyElement::at(p) + Rectangle::new([(-4, -4), (4, 4)], BLACK.filled())
            }))?;
            legend(
                &strip,
                40,
                &[
                    ("success rate", Mark::Line(SUCCESS)),
                    ("collision rate", Mark::Line(COLLISION)),
                    ("validation: goals reached / attempts", Mark::Square(BLACK)),
                ],
            )?;
        }
        Ok(())
    }
}
