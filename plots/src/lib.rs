//! Desk-side plots, drawn with `plotters`: each comes as a PNG (pixels from plotters' bitmap
//! backend, encoded by `png`) and an SVG (plotters' SVG backend) of the same figure.
//!
//! - [`plan_view`]: a flight seen from above (the map's boxes by kind, the goals, the track);
//!   north up, east right, equal aspect, metres; [`plan_view_tracks`] with a team's tracks.
//! - [`time_series`]: lines over time with labelled markers (the altitude evaluation).
//! - [`learning_curve`]: the trainer's CSV as two panels (return; rates and validation).
//!   Several runs' validations side by side are a [`time_series`].
//!
//! Text is laid out and rasterised with `ab_glyph` from a font compiled into the binary
//! (`epaint_default_fonts`' Ubuntu Light), so a PNG has its labels on a machine with no system
//! fonts. The onboard binary links none of this: `flight` records the track, the launcher
//! draws it.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use world::{BoxKind, World};

mod curve;
mod plan;
mod series;

pub use curve::learning_curve;
pub use plan::{plan_view, plan_view_tracks};
pub use series::{time_series, Series};

/// The font family every text is drawn in (registered with plotters on first use).
const FAMILY: &str = "sans-serif";
/// Title size, pixels.
const TITLE_PX: u32 = 22;
/// Axis-description and legend size, pixels.
const LABEL_PX: u32 = 15;
/// Tick-label size, pixels.
const TICK_PX: u32 = 13;

/// Why a plot could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The embedded font was refused by the text renderer.
    #[error("the embedded font could not be loaded")]
    Font,
    /// plotters failed while drawing.
    #[error("drawing the plot: {0}")]
    Draw(String),
    /// The PNG encoder failed.
    #[error("encoding the PNG: {0}")]
    Png(#[from] png::EncodingError),
    /// A file could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// One figure in both formats.
#[derive(Debug, Clone)]
pub struct Figure {
    /// PNG file contents.
    pub png: Vec<u8>,
    /// SVG document.
    pub svg: String,
    /// Width and height, pixels (of the PNG and of the SVG's canvas).
    pub size: (u32, u32),
}

impl Figure {
    /// Writes `BASE.png` and `BASE.svg` (the suffixes are appended, so `flight-1.altitude`
    /// gives `flight-1.altitude.png`); returns the two paths, PNG first.
    ///
    /// # Errors
    /// A file cannot be written.
    pub fn write(&self, base: &Path) -> Result<(PathBuf, PathBuf), PlotError> {
        let png = with_suffix(base, "png");
        let svg = with_suffix(base, "svg");
        std::fs::write(&png, &self.png).map_err(|source| PlotError::Write {
            path: png.clone(),
            source,
        })?;
        std::fs::write(&svg, &self.svg).map_err(|source| PlotError::Write {
            path: svg.clone(),
            source,
        })?;
        Ok((png, svg))
    }
}

/// `base` with `.ext` appended.
fn with_suffix(base: &Path, ext: &str) -> PathBuf {
    let mut s = base.as_os_str().to_owned();
    s.push(".");
    s.push(ext);
    PathBuf::from(s)
}

/// A figure that can draw itself on any plotters backend.
trait Draw {
    /// Draws on `root` (already white).
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>>;
}

/// Registers the embedded font once.
fn font() -> Result<(), PlotError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(
            FAMILY,
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        )
        .is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::Font)
    }
}

/// A plotters error (whose type depends on the backend) as ours.
fn drawing(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// Draws `plot` as PNG and SVG of `size` pixels.
fn render(plot: &impl Draw, size: (u32, u32)) -> Result<Figure, PlotError> {
    font()?;
    let (w, h) = size;
    let mut pixels = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        plot.draw(&root).map_err(drawing)?;
        root.present().map_err(drawing)?;
    }
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        plot.draw(&root).map_err(drawing)?;
        root.present().map_err(drawing)?;
    }
    let mut png_bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut png_bytes, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header()?;
    writer.write_image_data(&pixels)?;
    writer.finish()?;
    Ok(Figure {
        png: png_bytes,
        svg,
        size,
    })
}

/// The title text style.
fn title_style() -> TextStyle<'static> {
    (FAMILY, TITLE_PX).into_font().color(&BLACK)
}

/// The axis-description and legend text style.
fn label_style() -> TextStyle<'static> {
    (FAMILY, LABEL_PX).into_font().color(&BLACK)
}

/// The tick-label text style.
fn tick_style() -> TextStyle<'static> {
    (FAMILY, TICK_PX).into_font().color(&BLACK)
}

/// A chart's grid and axes in the house style, with their descriptions (units in them).
fn mesh<'a, 'b, X, Y, DB>(
    chart: &'b mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    x_desc: &str,
    y_desc: &str,
) -> plotters::chart::MeshStyle<'a, 'b, X, Y, DB>
where
    DB: DrawingBackend,
    X: Ranged + plotters::coord::ranged1d::ValueFormatter<X::ValueType>,
    Y: Ranged + plotters::coord::ranged1d::ValueFormatter<Y::ValueType>,
{
    let mut m = chart.configure_mesh();
    m.x_desc(x_desc)
        .y_desc(y_desc)
        .axis_desc_style(label_style())
        .label_style(tick_style())
        .bold_line_style(RGBColor(225, 225, 225))
        .light_line_style(WHITE);
    m
}

/// Pixels right of the plotting area kept for the legend.
const LEGEND_W: u32 = 290;

/// How a legend entry is marked.
#[derive(Debug, Clone, Copy)]
enum Mark {
    /// A line (a series).
    Line(RGBColor),
    /// A filled square (boxes of a kind, points).
    Square(RGBColor),
    /// A filled dot.
    Dot(RGBColor),
    /// A ring.
    Ring(RGBColor),
}

/// Splits a panel into the chart's part and the legend's strip on its right.
fn with_legend_strip<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
) -> (DrawingArea<DB, Shift>, DrawingArea<DB, Shift>) {
    let (w, _) = area.dim_in_pixel();
    area.split_horizontally(w.saturating_sub(LEGEND_W))
}

/// Draws a framed legend at the top of `strip` (beside a chart, so that it covers no data),
/// `top` pixels down: one row per entry, its mark and its name.
fn legend<DB: DrawingBackend>(
    strip: &DrawingArea<DB, Shift>,
    top: i32,
    entries: &[(&str, Mark)],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    if entries.is_empty() {
        return Ok(());
    }
    let style = label_style().pos(Pos::new(HPos::Left, VPos::Center));
    let mut text_w = 0;
    for (name, _) in entries {
        text_w = text_w.max(strip.estimate_text_size(name, &style)?.0);
    }
    let row = LABEL_PX as i32 + 9;
    let (x0, x1) = (6, 6 + 48 + text_w as i32);
    let y1 = top + 8 + row * entries.len() as i32;
    strip.draw(&Rectangle::new([(x0, top), (x1, y1)], WHITE.filled()))?;
    strip.draw(&Rectangle::new(
        [(x0, top), (x1, y1)],
        BLACK.stroke_width(1),
    ))?;
    for (i, (name, mark)) in entries.iter().enumerate() {
        let y = top + 4 + row * i as i32 + row / 2;
        let (a, b) = (x0 + 8, x0 + 32);
        let c = (a + b) / 2;
        match *mark {
            Mark::Line(col) => {
                strip.draw(&PathElement::new(vec![(a, y), (b, y)], col.stroke_width(3)))?
            }
            Mark::Square(col) => strip.draw(&Rectangle::new(
                [(c - 6, y - 6), (c + 6, y + 6)],
                col.filled(),
            ))?,
            Mark::Dot(col) => strip.draw(&Circle::new((c, y), 5, col.filled()))?,
            Mark::Ring(col) => strip.draw(&Circle::new((c, y), 5, col.stroke_width(2)))?,
        }
        strip.draw(&Text::new(name.to_string(), (b + 10, y), style.clone()))?;
    }
    Ok(())
}

/// Finite points only.
fn finite(points: &[(f64, f64)]) -> impl Iterator<Item = (f64, f64)> + Clone + '_ {
    points
        .iter()
        .copied()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
}

/// The range of `values` with `pad` (a fraction) on each side; `fallback` when there is none.
fn span(values: impl Iterator<Item = f64>, pad: f64, fallback: (f64, f64)) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return fallback;
    }
    let (lo, hi) = if hi - lo < 1e-9 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    };
    let p = pad * (hi - lo);
    (lo - p, hi + p)
}

/// Colours of the map's box kinds, in the plan view and its legend.
fn box_colour(kind: BoxKind) -> RGBColor {
    match kind {
        BoxKind::Wall => RGBColor(0x8a, 0x8f, 0x99),
        BoxKind::Obstacle => RGBColor(0xe0, 0x7b, 0x39),
        BoxKind::Platform => RGBColor(0x9c, 0xc3, 0xe6),
    }
}

/// The extent of a world and a track, (north min, north max, east min, east max), metres.
fn extent(world: &World, track_ned_m: &[[f32; 3]]) -> (f64, f64, f64, f64) {
    let north = world
        .boxes
        .iter()
        .flat_map(|b| [b.min_m[0], b.max_m[0]])
        .chain(world.goals.iter().map(|g| g.pos_ned_m.x))
        .chain(track_ned_m.iter().map(|p| f64::from(p[0])));
    let east = world
        .boxes
        .iter()
        .flat_map(|b| [b.min_m[1], b.max_m[1]])
        .chain(world.goals.iter().map(|g| g.pos_ned_m.y))
        .chain(track_ned_m.iter().map(|p| f64::from(p[1])));
    let (n0, n1) = span(north, 0.0, (0.0, 1.0));
    let (e0, e1) = span(east, 0.0, (0.0, 1.0));
    (n0, n1, e0, e1)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decodes a PNG: (width, height, RGB or RGBA pixels, bytes per pixel).
    fn decode(bytes: &[u8]) -> (u32, u32, Vec<u8>, usize) {
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut r = dec.read_info().expect("png header");
        let mut buf = vec![0; r.output_buffer_size()];
        let info = r.next_frame(&mut buf).expect("png frame");
        buf.truncate(info.buffer_size());
        let bpp = info.color_type.samples();
        (info.width, info.height, buf, bpp)
    }

    /// Pixels in rows `y0..y1` that are dark (text, frames), of a decoded image.
    fn dark_pixels(img: &(u32, u32, Vec<u8>, usize), y0: u32, y1: u32) -> usize {
        let (w, _, px, bpp) = img;
        px.chunks_exact(*bpp)
            .enumerate()
            .filter(|(i, p)| {
                let y = (*i / *w as usize) as u32;
                (y0..y1).contains(&y) && p[..3].iter().all(|&c| c < 100)
            })
            .count()
    }

    /// Checks the common promises: a decodable PNG of the figure's size whose title row has
    /// ink (the font rendered), and an SVG with the title and the axis descriptions.
    fn check(fig: &Figure, title: &str, labels: &[&str]) {
        let img = decode(&fig.png);
        assert_eq!((img.0, img.1), fig.size);
        // The title is drawn in its first 40 rows: glyphs give dark pixels there.
        let ink = dark_pixels(&img, 0, 40);
        assert!(ink > 80, "title ink {ink}");
        assert!(
            fig.svg.starts_with("<svg"),
            "{}",
            &fig.svg[..60.min(fig.svg.len())]
        );
        assert!(fig.svg.contains(title), "title {title}");
        for l in labels {
            assert!(fig.svg.contains(l), "label {l}");
        }
    }

    #[test]
    fn plan_view_has_boxes_goals_track_and_legend() {
        let w = World::default_arena();
        let track = [[1.0, 1.0, -1.5], [5.0, 1.0, -1.5], [5.0, 3.0, -1.5]];
        let fig = plan_view(&w, &track, "arena flight, apf").expect("plot");
        let mut labels = vec!["east, m", "north, m", "walls", "track", "goals"];
        labels.extend(w.goals.iter().map(|g| g.name.as_str()));
        check(&fig, "arena flight, apf", &labels);
        assert!(fig.svg.contains("<polyline"), "the track is a line");
    }

    #[test]
    fn a_team_plan_view_has_a_line_per_vehicle() {
        let w = World::default_arena();
        let a = [[1.0, 1.0, -1.5], [5.0, 1.0, -1.5]];
        let b = [[1.0, 2.0, -1.5], [4.0, 3.0, -1.5]];
        let fig =
            plan_view_tracks(&w, &[("vehicle 0", &a), ("vehicle 1", &b)], "team").expect("plot");
        check(&fig, "team", &["vehicle 0", "vehicle 1", "start", "goals"]);
        // Grid and legend lines too: one track less, one line less (and one legend line).
        let one = plan_view_tracks(&w, &[("vehicle 0", &a)], "team").expect("plot");
        assert_eq!(
            fig.svg.matches("<polyline").count(),
            one.svg.matches("<polyline").count() + 2,
            "a line and a legend line per vehicle"
        );
    }

    #[test]
    fn plan_view_of_an_empty_world_still_draws() {
        let w = World::default_arena();
        let empty = World {
            boxes: Vec::new(),
            goals: Vec::new(),
            ..w
        };
        let fig = plan_view(&empty, &[], "nothing").expect("plot");
        check(&fig, "nothing", &["east, m", "north, m"]);
    }

    #[test]
    fn time_series_has_each_line_marker_and_label() {
        let a = [(0.0, 1.0), (1.0, 2.0), (2.0, f64::NAN)];
        let b = [(0.0, 0.5), (2.0, 0.5)];
        let fig = time_series(
            "altitude test",
            "time, s",
            "height, m",
            &[
                Series {
                    name: "line a",
                    colour: [0, 0, 0],
                    points: &a,
                },
                Series {
                    name: "line b",
                    colour: [200, 0, 0],
                    points: &b,
                },
            ],
            &[(1.5, "step".into())],
        )
        .expect("plot");
        check(
            &fig,
            "altitude test",
            &["time, s", "height, m", "line a", "line b", "step"],
        );
        let img = decode(&fig.png);
        let red = img
            .2
            .chunks_exact(img.3)
            .filter(|p| p[0] > 180 && p[1] < 40 && p[2] < 40)
            .count();
        assert!(red > 200, "line b drawn: {red} red pixels");
    }

    #[test]
    fn learning_curve_has_both_panels() {
        let curve = "states,episodes,wall_s,mean_return_50,success_50,collisions_50,critic_loss,actor_loss\n0,0,0,-1,0,0.5,1,1\n500,5,1,2,0.5,0.1,1,1\n1000,9,2,5,1,0,1,1\nnot,a,row\n";
        let val =
            "states,goals,attempts,collisions,timeouts,mean_goal_time_s\n1000,300,320,1,19,8\n";
        let fig = learning_curve("TD3 learning curve", curve, val).expect("plot");
        check(
            &fig,
            "TD3 learning curve",
            &[
                "mean return",
                "success rate",
                "collision rate",
                "validation",
                "training states",
                "fraction",
            ],
        );
        let img = decode(&fig.png);
        // The return curve's blue.
        let blue = img
            .2
            .chunks_exact(img.3)
            .filter(|p| p[..3] == [41, 128, 185])
            .count();
        assert!(blue > 100, "{blue}");
    }

    #[test]
    fn learning_curve_of_empty_files_still_draws() {
        let fig = learning_curve("SAC learning curve", "", "").expect("plot");
        check(&fig, "SAC learning curve", &["training states"]);
    }

    #[test]
    fn write_puts_both_files_beside_the_base() {
        let dir = std::env::temp_dir().join(format!("plots-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let fig = learning_curve("", "", "").expect("plot");
        let (p, s) = fig.write(&dir.join("flight-1.altitude")).expect("write");
        assert!(p.ends_with("flight-1.altitude.png") && s.ends_with("flight-1.altitude.svg"));
        assert_eq!(std::fs::read(&p).expect("png"), fig.png);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
