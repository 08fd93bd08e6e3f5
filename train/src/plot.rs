//! Learning-curve plots: a PNG (raster drawn here, encoded by the `png` crate) and an SVG with
//! labels (through `flight::plot`). Both from the CSV text the trainer writes.
//!
//! PNG layout: top panel the mean episode return (last 50 episodes, blue); bottom panel, on
//! 0..1, the success rate (last 50 episodes, green), the collision rate (red) and each
//! validation's fraction of goals reached (black squares). x is states; tick labels are
//! drawn with a small built-in digit font.

use flight::plot::{time_series_svg, Series};

/// Parses a CSV's numeric columns (header skipped).
fn columns(csv: &str) -> Vec<Vec<f64>> {
    csv.lines()
        .skip(1)
        .filter_map(|l| {
            let v: Vec<f64> = l
                .split(',')
                .map(|x| x.trim().parse().unwrap_or(f64::NAN))
                .collect();
            (!v.is_empty()).then_some(v)
        })
        .collect()
}

fn col(rows: &[Vec<f64>], x: usize, y: usize) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| Some((*r.get(x)?, *r.get(y)?)))
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect()
}

/// PNG bytes and SVG text of the learning curve.
pub fn learning_curve(curve_csv: &str, validation_csv: &str) -> (Vec<u8>, String) {
    let rows = columns(curve_csv);
    let vals = columns(validation_csv);
    let ret = col(&rows, 0, 3);
    let success = col(&rows, 0, 4);
    let coll = col(&rows, 0, 5);
    let val: Vec<(f64, f64)> = vals
        .iter()
        .filter_map(|r| Some((*r.first()?, r.get(1)? / r.get(2)?.max(1.0))))
        .collect();
    let svg = time_series_svg(
        "TD3 learning curve (rates over the last 50 episodes; validation = goals reached / attempts)",
        "states",
        "rate",
        &[
            Series {
                name: "success rate",
                color: "#27ae60",
                points: &success,
            },
            Series {
                name: "collision rate",
                color: "#c0392b",
                points: &coll,
            },
            Series {
                name: "validation goals",
                color: "#000000",
                points: &val,
            },
        ],
        &[],
    );
    let mut c = Canvas::new(900, 560);
    let x_max = ret.iter().map(|p| p.0).fold(1.0f64, f64::max);
    let (r0, r1) = ret
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let (r0, r1) = if r0 < r1 { (r0, r1) } else { (0.0, 1.0) };
    let top = Panel {
        x0: 70,
        y0: 20,
        w: 810,
        h: 240,
        xmax: x_max,
        ymin: r0,
        ymax: r1,
    };
    let bottom = Panel {
        x0: 70,
        y0: 300,
        w: 810,
        h: 220,
        xmax: x_max,
        ymin: 0.0,
        ymax: 1.0,
    };
    for p in [&top, &bottom] {
        c.frame(p);
    }
    c.polyline(&top, &ret, [41, 128, 185]);
    c.polyline(&bottom, &success, [39, 174, 96]);
    c.polyline(&bottom, &coll, [192, 57, 43]);
    for &(x, y) in &val {
        let (px, py) = bottom.map(x, y);
        c.square(px, py, 3, [0, 0, 0]);
    }
    (c.png(), svg)
}

struct Panel {
    x0: i32,
    y0: i32,
    w: i32,
    h: i32,
    xmax: f64,
    ymin: f64,
    ymax: f64,
}

impl Panel {
    fn map(&self, x: f64, y: f64) -> (i32, i32) {
        let fx = (x / self.xmax).clamp(0.0, 1.0);
        let fy = ((y - self.ymin) / (self.ymax - self.ymin)).clamp(0.0, 1.0);
        (
            self.x0 + (fx * f64::from(self.w)) as i32,
            self.y0 + self.h - (fy * f64::from(self.h)) as i32,
        )
    }
}

/// 3 x 5 glyphs for tick labels: digits, '.', '-', 'k'.
fn glyph(ch: char) -> [u8; 5] {
    match ch {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'k' => [4, 5, 6, 5, 5],
        _ => [0; 5],
    }
}

struct Canvas {
    w: i32,
    h: i32,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: i32, h: i32) -> Self {
        Self {
            w,
            h,
            px: vec![255; (w * h * 3) as usize],
        }
    }

    fn set(&mut self, x: i32, y: i32, c: [u8; 3]) {
        if x >= 0 && y >= 0 && x < self.w && y < self.h {
            let i = ((y * self.w + x) * 3) as usize;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, (x0, y0): (i32, i32), (x1, y1): (i32, i32), c: [u8; 3]) {
        let n = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
        for k in 0..=n {
            let x = x0 + (x1 - x0) * k / n;
            let y = y0 + (y1 - y0) * k / n;
            self.set(x, y, c);
            self.set(x, y + 1, c);
        }
    }

    fn square(&mut self, x: i32, y: i32, r: i32, c: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                self.set(x + dx, y + dy, c);
            }
        }
    }

    fn text(&mut self, x: i32, y: i32, s: &str, c: [u8; 3]) {
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        let (px, py) = (x + i as i32 * 8 + col * 2, y + row as i32 * 2);
                        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            self.set(px + dx, py + dy, c);
                        }
                    }
                }
            }
        }
    }

    fn frame(&mut self, p: &Panel) {
        let grey = [200, 200, 200];
        let dark = [80, 80, 80];
        for k in 0..=5 {
            let gx = p.x0 + p.w * k / 5;
            let gy = p.y0 + p.h * k / 5;
            self.line((gx, p.y0), (gx, p.y0 + p.h), grey);
            self.line((p.x0, gy), (p.x0 + p.w, gy), grey);
            let xv = p.xmax * f64::from(k) / 5.0 / 1000.0;
            let label = format!("{xv:.0}k");
            self.text(gx - 8, p.y0 + p.h + 6, &label, dark);
            let yv = p.ymax - (p.ymax - p.ymin) * f64::from(k) / 5.0;
            self.text(p.x0 - 60, gy - 5, &format!("{yv:.2}"), dark);
        }
        let (x1, y1) = (p.x0 + p.w, p.y0 + p.h);
        self.line((p.x0, p.y0), (x1, p.y0), dark);
        self.line((p.x0, y1), (x1, y1), dark);
        self.line((p.x0, p.y0), (p.x0, y1), dark);
        self.line((x1, p.y0), (x1, y1), dark);
    }

    fn polyline(&mut self, p: &Panel, pts: &[(f64, f64)], c: [u8; 3]) {
        for w in pts.windows(2) {
            self.line(p.map(w[0].0, w[0].1), p.map(w[1].0, w[1].1), c);
        }
    }

    fn png(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // Encoding into memory fails only on inconsistent sizes, which these are not.
        if let Ok(mut w) = enc.write_header() {
            let _ = w.write_image_data(&self.px);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_decode_and_show_the_curves() {
        let curve = "states,episodes,wall_s,r,s,c,cl,al\n0,0,0,-1,0,0.5,1,1\n500,5,1,2,0.5,0.1,1,1\n1000,9,2,5,1,0,1,1\n";
        let val = "states,goals,attempts,c,t,m\n1000,300,320,1,19,8\n";
        let (png_bytes, svg) = learning_curve(curve, val);
        let dec = png::Decoder::new(std::io::Cursor::new(png_bytes));
        let mut r = dec.read_info().expect("png header");
        let mut buf = vec![0; r.output_buffer_size()];
        let info = r.next_frame(&mut buf).expect("png frame");
        assert_eq!((info.width, info.height), (900, 560));
        // Some pixels of the return curve's blue.
        let blue = buf.chunks_exact(3).filter(|p| p == &[41, 128, 185]).count();
        assert!(blue > 100, "{blue}");
        assert!(svg.contains("validation goals") && svg.contains("states"));
    }
}
