//! Two or more runs of the same sweep side by side (fiducial against natural: what data
//! association costs): error per station on shared axes, the landmarks accepted, and on the
//! natural path the tracks lost and the associations the truth calls wrong.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use testbed_estimator::record::RunRow;

use crate::figures::{font, png_and_svg, FigureError};
use crate::summary::{StationSummary, Summary};

/// One run to compare.
pub struct Run<'a> {
    pub label: String,
    pub rows: &'a [RunRow],
    pub summary: &'a Summary,
}

/// Per-station counts from the rows (every frame, not only the steady state).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StationCounts {
    pub frames: u32,
    pub accepted_mean: f64,
    pub tracks_lost: u32,
    pub new_tracks: u32,
    pub truth_mismatches: u32,
    pub associations: u32,
    pub coasted: u32,
    pub predicted_mean: f64,
}

pub fn station_counts(rows: &[RunRow]) -> BTreeMap<u32, StationCounts> {
    let mut out: BTreeMap<u32, StationCounts> = BTreeMap::new();
    for r in rows {
        let c = out.entry(r.station).or_default();
        c.frames += 1;
        c.accepted_mean += r.n_accepted as f64;
        c.predicted_mean += r.predicted as f64;
        c.tracks_lost += r.tracks_lost;
        c.new_tracks += r.new_tracks;
        c.truth_mismatches += r.truth_mismatches;
        c.associations += r.n_obs;
        c.coasted += r.coasted;
    }
    for c in out.values_mut() {
        c.accepted_mean /= c.frames.max(1) as f64;
        c.predicted_mean /= c.frames.max(1) as f64;
    }
    out
}

/// Markdown: per station setting any run visited, each run's error and counts there (runs
/// that differ in any sweep axis share the stations they both visited).
pub fn to_markdown(runs: &[Run]) -> String {
    let mut s =
        String::from("| range (m) | turntable (deg) | light: arm / elevation (deg), level |");
    for r in runs {
        s += &format!(" {0}: position error (mm) | {0}: attitude (deg) | {0}: accepted | {0}: lost | {0}: wrong |", r.label);
    }
    s += "\n|---|---|---|";
    s += &"---|---|---|---|---|".repeat(runs.len());
    s += "\n";
    let mut settings: Vec<&StationSummary> = Vec::new();
    for st in runs.iter().flat_map(|r| r.summary.stations.iter()) {
        if !settings.iter().any(|x| x.setting() == st.setting()) {
            settings.push(st);
        }
    }
    let counts: Vec<_> = runs.iter().map(|r| station_counts(r.rows)).collect();
    for st in settings {
        s += &format!(
            "| {:.3} | {:.1} | {:.0} / {:.0}, {:.2} |",
            st.range_m, st.turntable_deg, st.light_arm_deg, st.light_elevation_deg, st.light_level
        );
        for (r, c) in runs.iter().zip(&counts) {
            let here = r.summary.stations.iter().find(|x| x.setting() == st.setting());
            match (here, here.and_then(|x| c.get(&x.station))) {
                (Some(x), Some(c)) => {
                    s += &format!(
                        " {:.3} | {:.4} | {:.1} | {} | {} |",
                        x.position_error_mm.mean,
                        x.attitude_error_deg.mean,
                        c.accepted_mean,
                        c.tracks_lost,
                        c.truth_mismatches
                    )
                }
                _ => s += " - | - | - | - | - |",
            }
        }
        s += "\n";
    }
    s
}

pub fn write_comparison(runs: &[Run], out: &Path) -> Result<Vec<PathBuf>, FigureError> {
    font()?;
    Ok(png_and_svg!(out, "compare", (1400, 900), |root| { draw(&root, runs)? }))
}

type Res = Result<(), Box<dyn std::error::Error>>;

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, runs: &[Run]) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "What data association costs: the same sweep, fiducial against natural features",
        ("sans-serif", 22),
    )?;
    let (top, bottom) = body.split_vertically(480);
    let (bl, br) = bottom.split_horizontally(700);
    // A range sweep is plotted against stand-off, a turntable sweep against the angle.
    let stations: Vec<_> = runs.iter().flat_map(|r| r.summary.stations.iter()).collect();
    let spread = |f: &dyn Fn(&crate::summary::StationSummary) -> f64| {
        let v: Vec<f64> = stations.iter().map(|s| f(s)).collect();
        v.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - v.iter().cloned().fold(f64::INFINITY, f64::min)
    };
    let by_angle = spread(&|s| s.turntable_deg) > 0.0 && spread(&|s| s.range_m) == 0.0;
    let x_of =
        |s: &crate::summary::StationSummary| if by_angle { s.turntable_deg } else { s.range_m };
    let x_desc = if by_angle { "turntable (deg)" } else { "stand-off (m)" };
    let xs: Vec<f64> = stations.iter().map(|s| x_of(s)).collect();
    let (x0, x1) = (
        xs.iter().cloned().fold(f64::INFINITY, f64::min),
        xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    );
    let pad = ((x1 - x0) * 0.05).max(1e-3);
    let xr = (x0 - pad)..(x1 + pad);

    let hi = stations
        .iter()
        .filter(|s| s.updates > 0)
        .map(|s| s.position_error_mm.mean + s.position_error_mm.std.max(0.0))
        .fold(0.0, f64::max)
        .max(1e-6)
        * 1.15;
    let mut chart = ChartBuilder::on(&top)
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(65)
        .build_cartesian_2d(xr.clone(), 0.0..hi)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("steady-state position error (mm)")
        .label_style(("sans-serif", 14))
        .draw()?;
    for (i, r) in runs.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let pts: Vec<(f64, f64)> = r
            .summary
            .stations
            .iter()
            .filter(|s| s.updates > 0)
            .map(|s| (x_of(s), s.position_error_mm.mean))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
            .label(r.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 15, y)], color.stroke_width(2))
            });
        chart.draw_series(pts.iter().map(|p| Circle::new(*p, 4, color.filled())))?;
        chart.draw_series(r.summary.stations.iter().filter(|s| s.updates > 0).map(|s| {
            let m = s.position_error_mm;
            PathElement::new(
                vec![
                    (x_of(s), (m.mean - m.std.max(0.0)).max(0.0)),
                    (x_of(s), m.mean + m.std.max(0.0)),
                ],
                color.stroke_width(2),
            )
        }))?;
        // The filter's own 1-sigma, dashed-looking thin line: what it claims to know.
        let sig: Vec<(f64, f64)> = r
            .summary
            .stations
            .iter()
            .filter(|s| s.updates > 0)
            .map(|s| (x_of(s), s.position_sigma_mm))
            .collect();
        chart
            .draw_series(LineSeries::new(sig, color.mix(0.5).stroke_width(1)))?
            .label(format!("{}: filter 1-sigma", r.label))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 15, y)], color.mix(0.5).stroke_width(1))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;

    let counts: Vec<_> = runs.iter().map(|r| station_counts(r.rows)).collect();
    let x_at = |r: &Run, st: u32| r.summary.stations.iter().find(|s| s.station == st).map(x_of);
    let max_acc =
        counts.iter().flat_map(|c| c.values().map(|v| v.accepted_mean)).fold(1.0, f64::max) * 1.15;
    let mut chart = ChartBuilder::on(&bl)
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(xr.clone(), 0.0..max_acc)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("landmarks accepted per frame")
        .label_style(("sans-serif", 14))
        .draw()?;
    for (i, (r, c)) in runs.iter().zip(&counts).enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let pts: Vec<(f64, f64)> =
            c.iter().filter_map(|(st, v)| x_at(r, *st).map(|x| (x, v.accepted_mean))).collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
            .label(r.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 15, y)], color.stroke_width(2))
            });
        chart.draw_series(pts.iter().map(|p| Circle::new(*p, 4, color.filled())))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;

    let max_n = counts
        .iter()
        .flat_map(|c| c.values().map(|v| v.tracks_lost.max(v.truth_mismatches) as f64))
        .fold(1.0, f64::max)
        * 1.15;
    let mut chart = ChartBuilder::on(&br)
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(xr, 0.0..max_n)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("summed over the station's frames")
        .label_style(("sans-serif", 14))
        .draw()?;
    for (i, (r, c)) in runs.iter().zip(&counts).enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let lost: Vec<(f64, f64)> = c
            .iter()
            .filter_map(|(st, v)| x_at(r, *st).map(|x| (x, v.tracks_lost as f64)))
            .collect();
        let wrong: Vec<(f64, f64)> = c
            .iter()
            .filter_map(|(st, v)| x_at(r, *st).map(|x| (x, v.truth_mismatches as f64)))
            .collect();
        chart
            .draw_series(LineSeries::new(lost, color.stroke_width(2)))?
            .label(format!("{}: tracks lost", r.label))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 15, y)], color.stroke_width(2))
            });
        chart
            .draw_series(wrong.iter().map(|p| Cross::new(*p, 5, color.stroke_width(2))))?
            .label(format!("{}: wrong associations (truth)", r.label))
            .legend(move |(x, y)| Cross::new((x + 7, y), 5, color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;
    Ok(())
}
