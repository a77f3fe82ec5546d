//! Latency figures: the transport benchmark (latency against frame size, both transports) and
//! the per-stage latency distributions of `testbed profile` (as complementary CDFs: the tail
//! is what a pipeline designer needs to see).

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::figures::{font, png_and_svg, FigureError};

/// One transport: (frame size in bytes, p50 us, p99 us) per size.
pub struct TransportSeries {
    pub name: String,
    pub points: Vec<(f64, f64, f64)>,
}

type Res = Result<(), Box<dyn std::error::Error>>;

const COLORS: [RGBColor; 8] = [
    BLUE,
    RED,
    RGBColor(0, 140, 0),
    MAGENTA,
    RGBColor(230, 140, 0),
    CYAN,
    BLACK,
    RGBColor(140, 90, 40),
];

pub fn transport(
    series: &[TransportSeries],
    title: &str,
    out: &Path,
) -> Result<Vec<PathBuf>, FigureError> {
    font()?;
    Ok(png_and_svg!(out, "transport", (1100, 650), |root| {
        transport_chart(&root, series, title)?
    }))
}

fn bounds(values: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let lo = values.clone().filter(|v| *v > 0.0).fold(f64::INFINITY, f64::min);
    let hi = values.filter(|v| *v > 0.0).fold(0.0, f64::max);
    if !lo.is_finite() || hi <= 0.0 {
        (1.0, 10.0)
    } else {
        (lo / 2.0, hi * 2.0)
    }
}

fn transport_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    series: &[TransportSeries],
    title: &str,
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let kib = |b: f64| b / 1024.0;
    let (xlo, xhi) = bounds(series.iter().flat_map(|s| s.points.iter().map(|p| kib(p.0))));
    let (ylo, yhi) = bounds(series.iter().flat_map(|s| s.points.iter().flat_map(|p| [p.1, p.2])));
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((xlo..xhi).log_scale(), (ylo..yhi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("frame size (KiB)")
        .y_desc("latency (us)")
        .label_style(("sans-serif", 15))
        .draw()?;
    for (k, s) in series.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        chart
            .draw_series(LineSeries::new(
                s.points.iter().map(|p| (kib(p.0), p.1)),
                c.stroke_width(2),
            ))?
            .label(format!("{} p50", s.name))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        chart.draw_series(PointSeries::of_element(
            s.points.iter().map(|p| (kib(p.0), p.1)),
            4,
            c.filled(),
            &|p, sz, st| Circle::new(p, sz, st),
        ))?;
        chart
            .draw_series(LineSeries::new(
                s.points.iter().map(|p| (kib(p.0), p.2)),
                c.mix(0.5).stroke_width(1),
            ))?
            .label(format!("{} p99", s.name))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.mix(0.5)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()?;
    Ok(())
}

/// One stage's latency distribution: (latency us, fraction of frames at or below it).
pub struct StageDistribution {
    pub name: String,
    pub cdf: Vec<(f64, f64)>,
}

pub fn distributions(
    stages: &[StageDistribution],
    title: &str,
    out: &Path,
) -> Result<Vec<PathBuf>, FigureError> {
    font()?;
    Ok(png_and_svg!(out, "latency", (1100, 650), |root| {
        distribution_chart(&root, stages, title)?
    }))
}

fn distribution_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    stages: &[StageDistribution],
    title: &str,
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (xlo, xhi) = bounds(stages.iter().flat_map(|s| s.cdf.iter().map(|p| p.0)));
    // Exceedance 1 - F on a log axis down to 1e-4: the tail is visible.
    let floor = 1e-4;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((xlo..xhi).log_scale(), (floor..1.0).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("latency (us)")
        .y_desc("fraction of frames slower")
        .label_style(("sans-serif", 15))
        .draw()?;
    for (k, s) in stages.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        let pts: Vec<(f64, f64)> =
            s.cdf.iter().filter(|p| p.0 > 0.0).map(|p| (p.0, (1.0 - p.1).max(floor))).collect();
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
            .label(s.name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    }
    // Between the sub-microsecond capture stamp and the transports, where no curve runs.
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::Coordinate(240, 300))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()?;
    Ok(())
}
