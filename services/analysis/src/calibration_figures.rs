//! The rig calibration's figure (`calibrate rig`): what the truth inherits from the geometry
//! at each of the run's stations. The fitted geometry's 1-sigma always; on the simulated rig
//! also the truth's real error against the as-built rig, with the believed geometry and with
//! the fitted one. Log scale: the calibration turns millimetres into tens of micrometres.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::figures::{font, png_and_svg, FigureError};

/// One run station (stand-off m). Errors: (position m, attitude deg), simulated rig only.
pub struct StationTruth {
    pub standoff_m: f64,
    pub position_sigma_m: f64,
    pub attitude_sigma_deg: f64,
    pub before: Option<(f64, f64)>,
    pub after: Option<(f64, f64)>,
}

type Res = Result<(), Box<dyn std::error::Error>>;

pub fn calibration(stations: &[StationTruth], out: &Path) -> Result<Vec<PathBuf>, FigureError> {
    font()?;
    Ok(png_and_svg!(out, "calibration", (1300, 550), |root| { chart(&root, stations)? }))
}

fn chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    stations: &[StationTruth],
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "The truth's geometry error at the run's stations, before and after calibrate rig",
        ("sans-serif", 22),
    )?;
    let (left, right) = body.split_horizontally(650);
    let x = stations.iter().map(|s| s.standoff_m);
    let (x0, x1) = (x.clone().fold(f64::INFINITY, f64::min), x.fold(0.0, f64::max));
    let pad = ((x1 - x0) * 0.08).max(0.01);
    for (panel, attitude) in [(left, false), (right, true)] {
        // (1-sigma, before, after) in the panel's unit: um or deg.
        let pick = |s: &StationTruth| {
            let k = if attitude { 1.0 } else { 1e6 };
            let sigma = if attitude { s.attitude_sigma_deg } else { s.position_sigma_m * k };
            let get = |e: Option<(f64, f64)>| e.map(|(p, a)| if attitude { a } else { p * k });
            (sigma, get(s.before), get(s.after))
        };
        let values = stations.iter().flat_map(|s| {
            let (a, b, c) = pick(s);
            [Some(a), b, c, Some(3.0 * a)].into_iter().flatten()
        });
        let lo = values.clone().filter(|v| *v > 0.0).fold(f64::INFINITY, f64::min);
        let hi = values.fold(0.0, f64::max);
        let (lo, hi) = if lo.is_finite() && hi > 0.0 { (lo / 2.0, hi * 2.0) } else { (1e-3, 1.0) };
        let mut chart = ChartBuilder::on(&panel)
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d((x0 - pad)..(x1 + pad), (lo..hi).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("stand-off (m)")
            .y_desc(if attitude { "camera attitude (deg)" } else { "camera position (um)" })
            .label_style(("sans-serif", 14))
            .draw()?;
        let picked: Vec<_> = stations.iter().map(|s| (s.standoff_m, pick(s))).collect();
        let curves = [
            ("error, believed geometry", RED, picked.iter().map(|(x, p)| (*x, p.1)).collect()),
            ("error, fitted geometry", BLUE, picked.iter().map(|(x, p)| (*x, p.2)).collect()),
            (
                "fitted geometry's 1-sigma",
                BLACK,
                picked.iter().map(|(x, p)| (*x, Some(p.0))).collect(),
            ),
            (
                "3-sigma",
                RGBColor(150, 150, 150),
                picked.iter().map(|(x, p)| (*x, Some(3.0 * p.0))).collect::<Vec<_>>(),
            ),
        ];
        for (name, color, values) in curves {
            let pts: Vec<(f64, f64)> =
                values.into_iter().filter_map(|(x, v)| v.map(|v| (x, v))).collect();
            if pts.is_empty() {
                continue;
            }
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                .label(name)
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
    }
    Ok(())
}
