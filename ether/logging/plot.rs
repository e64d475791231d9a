//! Line charts (learning curves, `ether report`'s figure) drawn with
//! `plotters`, as SVG and PNG from one description ([`Chart`]): series with
//! a marker at every point (always for a one-point series), an optional band
//! (e.g. min–max over seeds), dashed horizontal reference lines, and the
//! legend in its own column right of the plot, as wide as its longest label.
//!
//! Text in the PNG is rasterised by `ab_glyph` from DejaVu Sans embedded in
//! the binary (`fonts/`, licence beside it), so no system font is read; the
//! SVG names the family `sans-serif` and leaves the font to the viewer.
//! To add an element (say error bars), add a field to [`Chart`] or
//! [`Series`] and draw it in `draw`.

use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// One named series of (x, y) points, with an optional band
/// `(x, low, high)` drawn translucent behind it.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: &'a [(f64, f64)],
    pub band: Option<&'a [(f64, f64, f64)]>,
    /// Index into the palette (series `i` uses `i` when `None`).
    pub colour: Option<usize>,
    /// A dot at every point (needed to see a one-point series).
    pub markers: bool,
}

impl<'a> Series<'a> {
    /// A plain series without band, coloured by position.
    pub fn new(name: &'a str, points: &'a [(f64, f64)]) -> Self {
        Series {
            name,
            points,
            band: None,
            colour: None,
            markers: true,
        }
    }
}

/// A dashed horizontal line at `y` across the plot.
pub struct RefLine {
    pub name: String,
    pub y: f64,
    /// Palette index; `None` = grey.
    pub colour: Option<usize>,
}

/// What to draw.
pub struct Chart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: &'a [Series<'a>],
    pub refs: &'a [RefLine],
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0xe3, 0x77, 0xc2),
    RGBColor(0x17, 0xbe, 0xcf),
];
const GREY: RGBColor = RGBColor(0x70, 0x70, 0x70);
const FONT: &str = "sans-serif";
/// Plot area size; the legend column is added to the width.
const PLOT_W: u32 = 640;
const H: u32 = 420;

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(
            FONT,
            FontStyle::Normal,
            include_bytes!("fonts/DejaVuSans.ttf"),
        )
        .map_err(|_| ())
        .expect("the embedded DejaVu Sans parses");
    });
}

fn colour(c: Option<usize>, i: usize) -> RGBColor {
    PALETTE[c.unwrap_or(i) % PALETTE.len()]
}

/// Total canvas size: the plot plus a legend column sized to the labels
/// (at most 7 px a character at 12 px DejaVu Sans, plus the swatch).
fn canvas(chart: &Chart) -> (u32, u32) {
    let longest = chart
        .series
        .iter()
        .map(|s| s.name.chars().count())
        .chain(chart.refs.iter().map(|r| r.name.chars().count()))
        .max()
        .unwrap_or(0) as u32;
    (PLOT_W + 50 + 7 * longest, H)
}

fn finite(p: &(f64, f64)) -> bool {
    p.0.is_finite() && p.1.is_finite()
}

/// Axis ranges covering every point, band and reference line; y from 0.
fn ranges(chart: &Chart) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, 0.0f64, f64::MIN);
    for s in chart.series {
        for &(x, y) in s.points.iter().filter(|p| finite(p)) {
            (x0, x1, y1) = (x0.min(x), x1.max(x), y1.max(y));
            y0 = y0.min(y);
        }
        for &(x, _, hi) in s.band.unwrap_or(&[]).iter().filter(|b| b.0.is_finite()) {
            (x0, x1) = (x0.min(x), x1.max(x));
            if hi.is_finite() {
                y1 = y1.max(hi);
            }
        }
    }
    for r in chart.refs.iter().filter(|r| r.y.is_finite()) {
        y1 = y1.max(r.y);
    }
    if x0 > x1 {
        (x0, x1) = (0.0, 1.0);
    }
    // Observations and epochs start at 0.
    x0 = x0.min(0.0);
    if x1 <= x0 {
        // One x value: centre it.
        let pad = x0.abs().max(1.0) * 0.5;
        (x0, x1) = (x0 - pad, x1 + pad);
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    // A little room right and above, so edge dots are not cut in half.
    ((x0, x1 + 0.02 * (x1 - x0)), (y0, y1 + 0.05 * (y1 - y0)))
}

/// `200k` style ticks above 10 000.
pub fn fmt_tick(t: f64) -> String {
    if t.abs() >= 10_000.0 {
        format!("{:.0}k", t / 1000.0)
    } else if (t - t.round()).abs() < 1e-9 {
        format!("{t:.0}")
    } else {
        format!("{t:.2}")
    }
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    chart: &Chart,
) -> std::result::Result<(), String> {
    let e = |e: plotters::drawing::DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let (plot, legend) = root.split_horizontally(PLOT_W);
    let ((x0, x1), (y0, y1)) = ranges(chart);
    let mut c = ChartBuilder::on(&plot)
        .caption(chart.title, (FONT, 17))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(e)?;
    c.configure_mesh()
        .x_desc(chart.x_label)
        .y_desc(chart.y_label)
        .x_labels(7)
        .y_labels(6)
        .x_label_formatter(&|x| fmt_tick(*x))
        .label_style((FONT, 12))
        .light_line_style(RGBColor(0xee, 0xee, 0xee))
        .draw()
        .map_err(e)?;
    for (i, s) in chart.series.iter().enumerate() {
        let col = colour(s.colour, i);
        if let Some(b) = s.band {
            let b: Vec<_> = b
                .iter()
                .filter(|p| p.0.is_finite() && p.1.is_finite() && p.2.is_finite())
                .collect();
            if b.len() > 1 {
                let poly: Vec<(f64, f64)> = b
                    .iter()
                    .map(|p| (p.0, p.2))
                    .chain(b.iter().rev().map(|p| (p.0, p.1)))
                    .collect();
                c.draw_series(std::iter::once(Polygon::new(poly, col.mix(0.18).filled())))
                    .map_err(e)?;
            }
        }
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(finite).collect();
        c.draw_series(LineSeries::new(pts.iter().copied(), col.stroke_width(2)))
            .map_err(e)?;
        // A lone point always gets its dot, or it would not show.
        if s.markers || pts.len() == 1 {
            c.draw_series(pts.iter().map(|&p| Circle::new(p, 3, col.filled())))
                .map_err(e)?;
        }
    }
    for r in chart.refs.iter().filter(|r| r.y.is_finite()) {
        let col = r.colour.map_or(GREY, |k| colour(Some(k), 0));
        c.draw_series(DashedLineSeries::new(
            [(x0, r.y), (x1, r.y)],
            8,
            5,
            col.stroke_width(1),
        ))
        .map_err(e)?;
    }
    // The legend column: a swatch and the label per entry, top-aligned with the plot.
    let entry = |k: usize| 48 + 20 * k as i32;
    for (k, s) in chart.series.iter().enumerate() {
        let col = colour(s.colour, k);
        let y = entry(k);
        legend
            .draw(&PathElement::new(
                vec![(4, y), (28, y)],
                col.stroke_width(2),
            ))
            .map_err(e)?;
        legend
            .draw(&Circle::new((16, y), 3, col.filled()))
            .map_err(e)?;
        legend
            .draw(&Text::new(s.name, (34, y - 7), (FONT, 12)))
            .map_err(e)?;
    }
    for (k, r) in chart.refs.iter().enumerate() {
        let col = r.colour.map_or(GREY, |j| colour(Some(j), 0));
        let y = entry(chart.series.len() + k);
        legend
            .draw(&PathElement::new(
                vec![(4, y), (12, y)],
                col.stroke_width(1),
            ))
            .map_err(e)?;
        legend
            .draw(&PathElement::new(
                vec![(18, y), (28, y)],
                col.stroke_width(1),
            ))
            .map_err(e)?;
        legend
            .draw(&Text::new(r.name.as_str(), (34, y - 7), (FONT, 12)))
            .map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

/// The chart as an SVG document.
pub fn chart_svg(chart: &Chart) -> String {
    register_font();
    let mut s = String::new();
    let size = canvas(chart);
    draw(
        SVGBackend::with_string(&mut s, size).into_drawing_area(),
        chart,
    )
    .expect("drawing into a string cannot fail");
    s
}

/// The chart as PNG bytes.
pub fn chart_png(chart: &Chart) -> Vec<u8> {
    register_font();
    let (w, h) = canvas(chart);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    draw(
        BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area(),
        chart,
    )
    .expect("drawing into a buffer cannot fail");
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &buf,
        w,
        h,
        image::ExtendedColorType::Rgb8,
    )
    .expect("encoding a PNG into memory cannot fail");
    png
}

/// Write `stem.svg` and `stem.png` (each through a temporary file and a
/// rename, so a viewer never reads half a picture).
///
/// # Errors
/// A file cannot be written (the message names it).
pub fn write_chart(stem: &Path, chart: &Chart) -> Result<()> {
    let svg = stem.with_extension("svg");
    let png = stem.with_extension("png");
    crate::run_folder::write_atomic(&svg, chart_svg(chart).as_bytes())?;
    crate::run_folder::write_atomic(&png, &chart_png(chart))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn svg_has_every_series_a_marker_per_point_and_an_unclipped_legend() {
        let a = [(0.0, 0.1), (100_000.0, 0.2), (200_000.0, 0.15)];
        let b = [(240.0, 0.3)]; // one point: must still be drawn
        let refs = [RefLine {
            name: "random policy 14.2 %".into(),
            y: 0.142,
            colour: None,
        }];
        let series = [
            Series::new("train (ε-greedy, blocks of 256 episodes)", &a),
            Series::new("greedy eval", &b),
        ];
        let chart = Chart {
            title: "success <ratio>",
            x_label: "observations",
            y_label: "success ratio",
            series: &series,
            refs: &refs,
        };
        let svg = chart_svg(&chart);
        assert!(svg.contains("success &lt;ratio&gt;"), "title escaped");
        assert!(svg.contains("200k"));
        // 4 markers in the plot + 2 legend swatches
        assert_eq!(svg.matches("<circle").count(), 3 + 1 + 2, "{svg}");
        // Every label starts left of the edge with room for its text at
        // 7 px a character (DejaVu Sans 12 px averages about 6.5).
        let (w, _) = canvas(&chart);
        for t in svg.split("<text").skip(1) {
            let x: f64 = t
                .split("x=\"")
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap()
                .parse()
                .unwrap();
            let body = t.split('>').nth(1).unwrap().split('<').next().unwrap();
            assert!(
                x + 6.5 * body.chars().count() as f64 <= w as f64,
                "{body:?} at {x} in {w}"
            );
        }
        for label in ["greedy eval", "random policy 14.2 %"] {
            assert!(svg.contains(label), "{label}");
        }
        let png = chart_png(&chart);
        let img = image::load_from_memory(&png)
            .expect("PNG decodes")
            .to_rgb8();
        assert_eq!(img.dimensions(), canvas(&chart));
        // the one-point series' colour appears in the plot area
        let red = PALETTE[1];
        assert!(img.pixels().any(|p| p.0 == [red.0, red.1, red.2]));
    }
}
