//! Five figures of a run, each as PNG and SVG (plotters): errors inside the filter's 3-sigma
//! envelope, steady-state error against stand-off, residuals and landmark counts, NEES / NIS
//! against their chi-square bounds, and NEES per station. The sixth, the characterization,
//! is `characterization.rs`'s.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use testbed_estimator::record::RunRow;

use crate::chi2;
use crate::errors::RowError;
use crate::summary::Summary;

/// Text needs a font for the PNGs (the SVGs name one); DejaVu Sans from Debian's
/// fonts-dejavu-core, which scripts/setup.sh installs.
const FONT_PATHS: [&str; 2] =
    ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/dejavu/DejaVuSans.ttf"];

#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    #[error("no font for the figures: install fonts-dejavu-core (looked for {})", FONT_PATHS.join(", "))]
    Font,
    #[error("{file}: {message}")]
    Draw { file: String, message: String },
}

/// Register the font once per process (every plotters drawing with text needs it).
pub fn font() -> Result<(), FigureError> {
    static ONCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *ONCE.get_or_init(|| {
        FONT_PATHS.iter().find_map(|p| std::fs::read(p).ok()).is_some_and(|bytes| {
            // plotters keeps fonts for the life of the process: leak the one copy on purpose.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
        })
    });
    ok.then_some(()).ok_or(FigureError::Font)
}

/// Draw `$body` with `$root` bound to a PNG and then an SVG drawing area of `$size`.
macro_rules! png_and_svg {
    ($out:expr, $name:expr, $size:expr, |$root:ident| $body:block) => {{
        let mut written = Vec::new();
        let png = $out.join(format!("{}.png", $name));
        let svg = $out.join(format!("{}.svg", $name));
        {
            let size: (u32, u32) = $size;
            let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
            {
                let $root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
                let r: Result<(), Box<dyn std::error::Error>> = (|| {
                    $body;
                    $root.present()?;
                    Ok(())
                })();
                r.map_err(|e| FigureError::Draw {
                    file: png.display().to_string(),
                    message: e.to_string(),
                })?;
            }
            $crate::figures::write_png(&png, &rgb, size)?;
        }
        {
            let $root = SVGBackend::new(&svg, $size).into_drawing_area();
            let r: Result<(), Box<dyn std::error::Error>> = (|| {
                $body;
                $root.present()?;
                Ok(())
            })();
            r.map_err(|e| FigureError::Draw {
                file: svg.display().to_string(),
                message: e.to_string(),
            })?;
        }
        written.push(png);
        written.push(svg);
        written
    }};
}
pub(crate) use png_and_svg;

/// Write an RGB8 image drawn by plotters as a PNG. The png crate directly: plotters' own
/// encoder pulls in the whole `image` crate (a minute of a clean build) for this one call, and
/// its adaptive filtering was a quarter of the supervisor's CPU in a short run (and its files
/// 4 to 8 times larger).
pub(crate) fn write_png(path: &Path, rgb: &[u8], (w, h): (u32, u32)) -> Result<(), FigureError> {
    let draw = |e: &dyn std::fmt::Display| FigureError::Draw {
        file: path.display().to_string(),
        message: e.to_string(),
    };
    let file = std::fs::File::create(path).map_err(|e| draw(&e))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Default);
    let mut writer = encoder.write_header().map_err(|e| draw(&e))?;
    writer.write_image_data(rgb).map_err(|e| draw(&e))?;
    writer.finish().map_err(|e| draw(&e))
}

/// Write every figure into `out`; returns the files written.
pub fn write_figures(
    rows: &[RunRow],
    summary: &Summary,
    sigma_pixel: f64,
    out: &Path,
) -> Result<Vec<PathBuf>, FigureError> {
    font()?;
    let errs: Vec<RowError> = rows.iter().map(|r| RowError::of(r, None)).collect();
    let t: Vec<f64> = rows.iter().map(|r| r.t_s).collect();
    let mut files = Vec::new();
    files.extend(png_and_svg!(out, "errors", (1500, 800), |root| {
        errors(&root, rows, &errs, &t)?
    }));
    files.extend(png_and_svg!(out, "standoff", (1300, 550), |root| { standoff(&root, summary)? }));
    files.extend(png_and_svg!(out, "residuals", (1300, 800), |root| {
        residuals(&root, rows, &t, sigma_pixel)?
    }));
    files.extend(png_and_svg!(out, "consistency", (1300, 800), |root| {
        consistency(&root, rows, &errs, &t)?
    }));
    files.extend(png_and_svg!(out, "consistency_station", (1000, 550), |root| {
        consistency_per_station(&root, summary)?
    }));
    Ok(files)
}

type Res = Result<(), Box<dyn std::error::Error>>;

/// An axis around the finite values of `xs`, 5% wider on each side; a single value (one
/// stand-off, one angle) still gets an axis around it.
pub(crate) fn range(xs: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let lo = xs.clone().filter(|x| x.is_finite()).fold(f64::INFINITY, f64::min);
    let hi = xs.filter(|x| x.is_finite()).fold(f64::NEG_INFINITY, f64::max);
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi - lo > 1e-12 { (hi - lo) * 0.05 } else { (hi.abs() * 0.05).max(1e-2) };
    (lo - pad, hi + pad)
}

/// Figure 1: each error-state component against time inside +/- 3 sigma.
fn errors<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    rows: &[RunRow],
    errs: &[RowError],
    t: &[f64],
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "Estimate error inside the filter's 3-sigma envelope (after the first update)",
        ("sans-serif", 22),
    )?;
    let panels = body.split_evenly((2, 3));
    let names = ["x", "y", "z"];
    // Skip the first update in the scale: the 100 mm prior would flatten everything else.
    let skip = 1.min(rows.len().saturating_sub(1));
    for (k, panel) in panels.iter().enumerate() {
        let (axis, is_att) = (k % 3, k >= 3);
        let scale = if is_att { 180.0 / std::f64::consts::PI } else { 1e3 };
        let e: Vec<f64> = errs
            .iter()
            .map(|e| if is_att { e.attitude[axis] } else { e.position[axis] } * scale)
            .collect();
        let s: Vec<f64> = rows
            .iter()
            .map(|r| {
                3.0 * scale
                    * if is_att {
                        [r.sig_thx, r.sig_thy, r.sig_thz][axis]
                    } else {
                        [r.sig_px, r.sig_py, r.sig_pz][axis]
                    }
            })
            .collect();
        let (lo, hi) = range(
            e[skip..]
                .iter()
                .copied()
                .chain(s[skip..].iter().copied())
                .chain(s[skip..].iter().map(|v| -v)),
        );
        let unit = if is_att { "deg" } else { "mm" };
        let label = format!(
            "{} {} error ({unit})",
            if is_att { "attitude" } else { "position" },
            names[axis]
        );
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(t[0]..t[t.len() - 1].max(t[0] + 1e-6), lo..hi)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(label)
            .label_style(("sans-serif", 14))
            .draw()?;
        chart.draw_series(AreaSeries::new(
            t.iter().zip(&s).map(|(a, b)| (*a, *b)),
            0.0,
            BLUE.mix(0.12),
        ))?;
        chart
            .draw_series(AreaSeries::new(
                t.iter().zip(&s).map(|(a, b)| (*a, -*b)),
                0.0,
                BLUE.mix(0.12),
            ))?
            .label("+/- 3 sigma")
            .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], BLUE.mix(0.3).filled()));
        chart
            .draw_series(LineSeries::new(
                t.iter().zip(&e).map(|(a, b)| (*a, *b)),
                RED.stroke_width(1),
            ))?
            .label("error")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
        if k == 0 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 13))
                .draw()?;
        }
    }
    Ok(())
}

/// Figure 2: steady-state error against stand-off, mean and +/- 1 std per station, one
/// series per (light level, turntable angle).
fn standoff<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, summary: &Summary) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "Steady-state error against stand-off (mean and +/- 1 std per station)",
        ("sans-serif", 22),
    )?;
    let (left, right) = body.split_horizontally(650);
    // One curve per light setting and turntable angle.
    let mut series: BTreeMap<[i64; 4], Vec<&crate::summary::StationSummary>> = BTreeMap::new();
    for st in summary.stations.iter().filter(|s| s.updates > 0) {
        let [_, tt, arm, elevation, level] = st.setting();
        series.entry([arm, elevation, level, tt]).or_default().push(st);
    }
    let ranges = range(summary.stations.iter().map(|s| s.range_m));
    for (panel, is_att) in [(left, false), (right, true)] {
        let get = |s: &crate::summary::StationSummary| {
            if is_att {
                s.attitude_error_deg
            } else {
                s.position_error_mm
            }
        };
        let (_, hi) = range(
            summary
                .stations
                .iter()
                .filter(|s| s.updates > 0)
                .map(|s| get(s).mean + get(s).std.max(0.0)),
        );
        let mut chart = ChartBuilder::on(&panel)
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(65)
            .build_cartesian_2d(ranges.0..ranges.1, 0.0..hi.max(1e-9))?;
        chart
            .configure_mesh()
            .x_desc("stand-off (m)")
            .y_desc(if is_att { "attitude error (deg)" } else { "position error (mm)" })
            .label_style(("sans-serif", 14))
            .draw()?;
        for (i, (_, sts)) in series.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let pts: Vec<(f64, f64)> = sts.iter().map(|s| (s.range_m, get(s).mean)).collect();
            let s0 = sts[0];
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                .label(format!(
                    "light {:.2} at {:.0} / {:.0} deg, turntable {:.1} deg",
                    s0.light_level, s0.light_arm_deg, s0.light_elevation_deg, s0.turntable_deg
                ))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 15, y)], color.stroke_width(2))
                });
            chart.draw_series(pts.iter().map(|p| Circle::new(*p, 4, color.filled())))?;
            chart.draw_series(sts.iter().map(|s| {
                let m = get(s);
                let sd = if m.std.is_finite() { m.std } else { 0.0 };
                PathElement::new(
                    vec![(s.range_m, (m.mean - sd).max(0.0)), (s.range_m, m.mean + sd)],
                    color.stroke_width(2),
                )
            }))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()?;
    }
    Ok(())
}

/// The NEES per station against stand-off (log scale), with each station's band: where a
/// run's mean NEES hides a far end too pessimistic and a near end too optimistic.
fn consistency_per_station<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    summary: &Summary,
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "NEES per station against its 95% band (indicative for one run; log scale)",
        ("sans-serif", 20),
    )?;
    let sts: Vec<&crate::summary::StationSummary> =
        summary.stations.iter().filter(|s| s.updates > 0).collect();
    let values = sts.iter().flat_map(|s| {
        [s.nees_position.mean, s.nees_attitude.mean, s.nees_position.lower, s.nees_position.upper]
    });
    let values: Vec<f64> = values.filter(|v| *v > 0.0 && v.is_finite()).collect();
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min).min(1.0);
    let hi = values.iter().copied().fold(0.0, f64::max).max(10.0);
    let (x0, x1) = range(sts.iter().map(|s| s.range_m));
    let pad = ((x1 - x0) * 0.08).max(0.01);
    let mut chart = ChartBuilder::on(&body)
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0 - pad..x1 + pad, (lo.max(1e-3) * 0.7..hi * 1.4).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("stand-off (m)")
        .y_desc("mean NEES (3 dof)")
        .label_style(("sans-serif", 14))
        .draw()?;
    let w = pad * 0.4;
    chart.draw_series(sts.iter().flat_map(|s| {
        let b = &s.nees_position;
        [b.lower, b.upper].map(|y| {
            PathElement::new(vec![(s.range_m - w, y), (s.range_m + w, y)], BLACK.stroke_width(2))
        })
    }))?;
    for (name, color, att) in [("position", BLUE, false), ("attitude", MAGENTA, true)] {
        let pts: Vec<(f64, f64)> = sts
            .iter()
            .map(|s| (s.range_m, if att { s.nees_attitude.mean } else { s.nees_position.mean }))
            .collect();
        chart.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?.label(name).legend(
            move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], color.stroke_width(2)),
        );
        chart.draw_series(pts.iter().map(|p| Circle::new(*p, 4, color.filled())))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;
    Ok(())
}

/// Figure 3: post-fit residual RMS against the assumed sigma, and landmark counts.
fn residuals<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    rows: &[RunRow],
    t: &[f64],
    sigma: f64,
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "Residuals against the assumed pixel noise, and landmarks per frame",
        ("sans-serif", 22),
    )?;
    let (top, bottom) = body.split_vertically(380);
    let x = t[0]..t[t.len() - 1].max(t[0] + 1e-6);
    let updated: Vec<(f64, f64)> = rows
        .iter()
        .zip(t)
        .filter(|(r, _)| r.updated())
        .map(|(r, t)| (*t, r.residual_rms_px))
        .collect();
    let (_, hi) = range(updated.iter().map(|p| p.1).chain([sigma * 1.5]));
    let mut chart = ChartBuilder::on(&top)
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(x.clone(), 0.0..hi)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("residual RMS (px)")
        .label_style(("sans-serif", 14))
        .draw()?;
    chart
        .draw_series(LineSeries::new(updated.clone(), BLUE))?
        .label("post-fit residual RMS per axis")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
    chart
        .draw_series(LineSeries::new(
            vec![(x.start, sigma), (x.end, sigma)],
            BLACK.stroke_width(2),
        ))?
        .label(format!("assumed sigma_pixel = {sigma} px"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;

    let max_n = rows.iter().map(|r| r.n_obs).max().unwrap_or(1).max(1) as f64 * 1.1;
    let mut chart = ChartBuilder::on(&bottom)
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(x, 0.0..max_n)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("landmarks")
        .label_style(("sans-serif", 14))
        .draw()?;
    for (name, color, f) in [
        ("reported", BLACK, (|r: &RunRow| r.n_obs) as fn(&RunRow) -> u32),
        ("accepted", GREEN, |r: &RunRow| r.n_accepted),
        ("gated", RED, |r: &RunRow| r.n_gated),
    ] {
        chart
            .draw_series(LineSeries::new(
                rows.iter().zip(t).map(|(r, t)| (*t, f(r) as f64)),
                color.stroke_width(2),
            ))?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 15, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::MiddleRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;
    Ok(())
}

/// Figure 4: NEES (position, attitude; 3 dof) and NIS per dof against their per-sample 95%
/// chi-square bounds.
fn consistency<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    rows: &[RunRow],
    errs: &[RowError],
    t: &[f64],
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "Consistency: NEES and NIS against their 95% chi-square bounds (log scale)",
        ("sans-serif", 22),
    )?;
    let (top, bottom) = body.split_vertically(380);
    let x = t[0]..t[t.len() - 1].max(t[0] + 1e-6);
    let (lo3, hi3) = chi2::interval(3.0, 0.95, 1.0);
    let nees: Vec<f64> = errs
        .iter()
        .flat_map(|e| [e.nees_position, e.nees_attitude])
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    let (ymin, ymax) = (
        nees.iter().copied().fold(lo3, f64::min).max(1e-4),
        nees.iter().copied().fold(hi3, f64::max),
    );
    let mut chart = ChartBuilder::on(&top)
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(x.clone(), (ymin * 0.8..ymax * 1.2).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("NEES (3 dof)")
        .label_style(("sans-serif", 14))
        .draw()?;
    for (name, color, att) in [("position NEES", BLUE, false), ("attitude NEES", MAGENTA, true)] {
        chart
            .draw_series(LineSeries::new(
                t.iter().zip(errs).map(|(t, e)| {
                    (*t, if att { e.nees_attitude } else { e.nees_position }.max(ymin))
                }),
                color,
            ))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], color));
    }
    for b in [lo3, hi3] {
        chart
            .draw_series(LineSeries::new(vec![(x.start, b), (x.end, b)], BLACK.stroke_width(2)))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;

    let nis: Vec<(f64, f64, f64, f64)> = rows
        .iter()
        .zip(t)
        .filter(|(r, _)| r.updated() && r.nis_dof > 0)
        .map(|(r, t)| {
            let dof = r.nis_dof as f64;
            let (l, h) = chi2::interval(dof, 0.95, dof);
            (*t, r.nis / dof, l, h)
        })
        .collect();
    let (_, hi) = range(nis.iter().flat_map(|p| [p.1, p.3]));
    let mut chart = ChartBuilder::on(&bottom)
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(x, 0.0..hi.max(2.0))?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("NIS per dof")
        .label_style(("sans-serif", 14))
        .draw()?;
    chart
        .draw_series(LineSeries::new(nis.iter().map(|p| (p.0, p.1)), BLUE))?
        .label("NIS / dof")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
    chart
        .draw_series(LineSeries::new(nis.iter().map(|p| (p.0, p.2)), BLACK))?
        .label("95% bounds for that frame's dof")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
    chart.draw_series(LineSeries::new(nis.iter().map(|p| (p.0, p.3)), BLACK))?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;
    Ok(())
}
