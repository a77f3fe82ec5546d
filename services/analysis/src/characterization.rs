//! The characterization a sweep exists for: steady-state error against range, illumination
//! geometry, phase and incidence, landmarks in view and turntable angle, with the filter's own
//! 3-sigma beside it; for natural runs the association's failures against illumination too.
//! characterization.md tells it as a lab report; characterization.png / .svg draw it. All
//! from run.csv, like every other part of the report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use testbed_estimator::record::RunRow;

use crate::figures::{font, png_and_svg, range, FigureError};
use crate::summary::{StationSummary, Summary};

/// The fiducial path's accuracy target at every station, for light elevations from
/// `TARGET_ELEVATION_DEG` up.
pub const TARGET_MM: f64 = 1.0;
pub const TARGET_ELEVATION_DEG: f64 = 20.0;

/// An illumination geometry: where the arm stood and the LED's level, keyed as
/// `StationSummary::setting`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Geometry {
    arm: i64,
    elevation: i64,
    level: i64,
}

impl Geometry {
    fn of(s: &StationSummary) -> Self {
        let [_, _, arm, elevation, level] = s.setting();
        Geometry { arm, elevation, level }
    }

    pub fn arm_deg(&self) -> f64 {
        unkey(self.arm)
    }

    pub fn elevation_deg(&self) -> f64 {
        unkey(self.elevation)
    }

    pub fn level(&self) -> f64 {
        unkey(self.level)
    }

    pub fn label(&self) -> String {
        format!(
            "arm {:.0} deg, elevation {:.0} deg, level {:.2}",
            self.arm_deg(),
            self.elevation_deg(),
            self.level()
        )
    }
}

/// NaN for a setting the run did not record (a run.csv from before it did).
fn unkey(k: i64) -> f64 {
    if k == i64::MIN {
        f64::NAN
    } else {
        k as f64 / 1000.0
    }
}

/// One geometry at one stand-off, over every turntable angle visited there.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub geometry: Geometry,
    pub range_m: f64,
    pub stations: usize,
    pub updates: usize,
    /// Steady-state |position error|, mean over the updates, and the worst station's mean.
    pub error_mm: f64,
    pub worst_station_mm: f64,
    /// 3 sqrt(tr P): three times the RMS position error the filter claims.
    pub three_sigma_mm: f64,
    pub nees_position: f64,
    pub accepted: f64,
    pub lit: f64,
    pub shadowed: f64,
    pub phase_deg: f64,
    pub incidence_deg: f64,
}

/// The natural front end's failures under one geometry (every frame, not only the steady
/// state: a lost track in the transient is lost too).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Association {
    pub frames: u32,
    pub associations: u32,
    pub wrong: u32,
    pub tracks_lost: u32,
    pub coasted: u32,
    pub starved: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Characterization {
    /// By geometry, then stand-off (far to near, as swept).
    pub cells: Vec<Cell>,
    /// Natural runs only.
    pub association: Option<BTreeMap<Geometry, Association>>,
}

impl Characterization {
    pub fn of(rows: &[RunRow], summary: &Summary) -> Self {
        let mut groups: BTreeMap<(Geometry, i64), Vec<&StationSummary>> = BTreeMap::new();
        for s in summary.stations.iter().filter(|s| s.updates > 0) {
            groups.entry((Geometry::of(s), -s.setting()[0])).or_default().push(s);
        }
        let cells = groups
            .into_iter()
            .map(|((geometry, _), sts)| {
                let updates: usize = sts.iter().map(|s| s.updates).sum();
                let by_updates = |f: &dyn Fn(&StationSummary) -> f64| {
                    sts.iter().map(|s| f(s) * s.updates as f64).sum::<f64>() / updates as f64
                };
                let by_station = |f: &dyn Fn(&StationSummary) -> f64| {
                    sts.iter().map(|s| f(s)).sum::<f64>() / sts.len() as f64
                };
                Cell {
                    geometry,
                    range_m: sts[0].range_m,
                    stations: sts.len(),
                    updates,
                    error_mm: by_updates(&|s| s.position_error_mm.mean),
                    worst_station_mm: sts
                        .iter()
                        .map(|s| s.position_error_mm.mean)
                        .fold(0.0, f64::max),
                    three_sigma_mm: by_updates(&|s| 3.0 * 3f64.sqrt() * s.position_sigma_mm),
                    nees_position: by_updates(&|s| s.nees_position.mean),
                    accepted: by_updates(&|s| s.accepted_mean),
                    lit: by_station(&|s| s.lit_in_view),
                    shadowed: by_station(&|s| s.shadowed_in_view),
                    phase_deg: by_station(&|s| s.phase_deg),
                    incidence_deg: by_station(&|s| s.incidence_deg),
                }
            })
            .collect();
        let natural = rows.iter().any(|r| r.predicted > 0 || r.global_association > 0);
        let association = natural.then(|| {
            let geometry_of: BTreeMap<u32, Geometry> =
                summary.stations.iter().map(|s| (s.station, Geometry::of(s))).collect();
            let mut out: BTreeMap<Geometry, Association> = BTreeMap::new();
            for r in rows {
                let Some(g) = geometry_of.get(&r.station) else { continue };
                let a = out.entry(*g).or_default();
                a.frames += 1;
                a.associations += r.n_obs;
                a.wrong += r.truth_mismatches;
                a.tracks_lost += r.tracks_lost;
                a.coasted += r.coasted;
                a.starved += (r.starvation > 0) as u32;
            }
            out
        });
        Characterization { cells, association }
    }

    fn geometries(&self) -> Vec<Geometry> {
        let mut g: Vec<Geometry> = self.cells.iter().map(|c| c.geometry).collect();
        g.dedup();
        g
    }

    /// The accuracy target: every station below `TARGET_MM` for every geometry lit from
    /// `TARGET_ELEVATION_DEG` up. None when no geometry qualifies.
    pub fn meets_target(&self) -> Option<bool> {
        let held: Vec<&Cell> = self
            .cells
            .iter()
            .filter(|c| c.geometry.elevation_deg() >= TARGET_ELEVATION_DEG)
            .collect();
        (!held.is_empty()).then(|| held.iter().all(|c| c.worst_station_mm < TARGET_MM))
    }

    pub fn to_markdown(&self, title: &str) -> String {
        let mut s = format!(
            "# Characterization: {title}\n\n\
             Steady-state position error per illumination geometry and stand-off, over the \
             turntable angles visited there; beside it the filter's claim, 3 sqrt(tr P) (three \
             times the RMS error it reports), and the landmarks the truth puts in view, lit and \
             in shadow. Phase: light - body centre - camera; incidence: the light's at the \
             sub-camera point. Figures: characterization.png / .svg.\n\n"
        );
        s += "| arm (deg) | elevation (deg) | level | stand-off (m) | stations | phase (deg) | incidence (deg) | in view: lit, shadowed | accepted | error (mm) | worst station (mm) | 3 sqrt(tr P) (mm) | NEES position |\n";
        s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
        for c in &self.cells {
            let g = c.geometry;
            s += &format!(
                "| {:.0} | {:.0} | {:.2} | {:.3} | {} | {:.1} | {:.1} | {:.0}, {:.0} | {:.1} | {:.3} | {:.3} | {:.3} | {:.2} |\n",
                g.arm_deg(), g.elevation_deg(), g.level(), c.range_m, c.stations, c.phase_deg,
                c.incidence_deg, c.lit, c.shadowed, c.accepted, c.error_mm, c.worst_station_mm,
                c.three_sigma_mm, c.nees_position
            );
        }
        s += "\n## Per geometry\n\n| geometry | worst station (mm) | mean error (mm) | error / 3 sqrt(tr P), worst |\n|---|---|---|---|\n";
        for g in self.geometries() {
            let cs: Vec<&Cell> = self.cells.iter().filter(|c| c.geometry == g).collect();
            let updates: usize = cs.iter().map(|c| c.updates).sum();
            let mean =
                cs.iter().map(|c| c.error_mm * c.updates as f64).sum::<f64>() / updates as f64;
            let worst = cs.iter().map(|c| c.worst_station_mm).fold(0.0, f64::max);
            let ratio = cs.iter().map(|c| c.error_mm / c.three_sigma_mm).fold(0.0, f64::max);
            s += &format!("| {} | {worst:.3} | {mean:.3} | {ratio:.2} |\n", g.label());
        }
        if let Some(a) = &self.association {
            s += "\n## Natural features: the association against illumination\n\n\
                  | geometry | frames | associations | wrong (truth) | wrong (%) | tracks lost | coasted | starved |\n\
                  |---|---|---|---|---|---|---|---|\n";
            for (g, a) in a {
                s += &format!(
                    "| {} | {} | {} | {} | {:.2} | {} | {} | {} |\n",
                    g.label(),
                    a.frames,
                    a.associations,
                    a.wrong,
                    100.0 * a.wrong as f64 / a.associations.max(1) as f64,
                    a.tracks_lost,
                    a.coasted,
                    a.starved
                );
            }
        }
        s += &match self.meets_target() {
            Some(ok) => format!(
                "\nBelow {TARGET_MM} mm at every station for every light from {TARGET_ELEVATION_DEG:.0} deg \
                 elevation up: {}.\n",
                if ok { "yes" } else { "no" }
            ),
            None => format!("\nNo light from {TARGET_ELEVATION_DEG:.0} deg elevation up was swept.\n"),
        };
        s
    }
}

/// Write characterization.md and the figure into `dir`; returns the files written.
pub fn write(
    dir: &Path,
    title: &str,
    rows: &[RunRow],
    summary: &Summary,
) -> Result<Vec<PathBuf>, FigureError> {
    let c = Characterization::of(rows, summary);
    let md = dir.join("characterization.md");
    std::fs::write(&md, c.to_markdown(title)).map_err(|e| FigureError::Draw {
        file: md.display().to_string(),
        message: e.to_string(),
    })?;
    font()?;
    let steady: Vec<&RunRow> = rows
        .iter()
        .enumerate()
        .filter(|(i, r)| *i >= summary.steady_state_after as usize && r.updated())
        .map(|(_, r)| r)
        .collect();
    let mut files = png_and_svg!(dir, "characterization", (1800, 1050), |root| {
        draw(&root, &c, summary, &steady)?
    });
    files.insert(0, md);
    Ok(files)
}

type Res = Result<(), Box<dyn std::error::Error>>;
type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn error_mm(r: &RunRow) -> f64 {
    (r.estimate().p - r.truth().p).norm() * 1e3
}

/// A scatter panel: `points` (x, y mm, colour) under a title.
fn scatter<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    caption: &str,
    x_desc: &str,
    points: &[(f64, f64, RGBAColor)],
    extra: &dyn Fn(&mut Chart<'_, DB>) -> Res,
) -> Res
where
    DB::ErrorType: 'static,
{
    let (x0, x1) = range(points.iter().map(|p| p.0));
    let hi = points.iter().map(|p| p.1).filter(|y| y.is_finite()).fold(0.0, f64::max);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 17))
        .margin(12)
        .x_label_area_size(38)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, 0.0..(hi * 1.1).max(1e-3))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("position error (mm)")
        .label_style(("sans-serif", 13))
        .draw()?;
    chart.draw_series(points.iter().map(|p| Circle::new((p.0, p.1), 4, p.2.mix(0.8).filled())))?;
    extra(&mut chart)?;
    Ok(())
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    c: &Characterization,
    summary: &Summary,
    steady: &[&RunRow],
) -> Res
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        "Characterization: steady-state position error against range, illumination, features in view and turntable angle",
        ("sans-serif", 21),
    )?;
    let panels = body.split_evenly((2, 3));
    let geometries = c.geometries();
    let colour = |g: &Geometry| geometries.iter().position(|x| x == g).unwrap_or(0);

    // (a) Against stand-off: one curve per geometry, its claimed 3 sqrt(tr P) dashed.
    let (x0, x1) = range(c.cells.iter().map(|c| c.range_m));
    let hi = c.cells.iter().map(|c| c.error_mm.max(c.three_sigma_mm)).fold(0.0, f64::max);
    let mut chart = ChartBuilder::on(&panels[0])
        .caption("error (solid) and 3 sqrt(tr P) (dashed) against stand-off", ("sans-serif", 17))
        .margin(12)
        .x_label_area_size(38)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, 0.0..(hi * 1.1).max(1e-3))?;
    chart
        .configure_mesh()
        .x_desc("stand-off (m)")
        .y_desc("position error (mm)")
        .label_style(("sans-serif", 13))
        .draw()?;
    for g in &geometries {
        let color = Palette99::pick(colour(g)).to_rgba();
        let cs: Vec<&Cell> = c.cells.iter().filter(|x| x.geometry == *g).collect();
        let err: Vec<(f64, f64)> = cs.iter().map(|x| (x.range_m, x.error_mm)).collect();
        chart
            .draw_series(LineSeries::new(err.clone(), color.stroke_width(2)))?
            .label(format!("{:.0} / {:.0} deg, {:.2}", g.arm_deg(), g.elevation_deg(), g.level()))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 15, y)], color.stroke_width(2))
            });
        chart.draw_series(err.iter().map(|p| Circle::new(*p, 4, color.filled())))?;
        let claim: Vec<(f64, f64)> = cs.iter().map(|x| (x.range_m, x.three_sigma_mm)).collect();
        chart.draw_series(DashedLineSeries::new(claim, 6, 4, color.stroke_width(1)))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()?;

    // Station scatter points, coloured by geometry.
    let stations: Vec<&StationSummary> =
        summary.stations.iter().filter(|s| s.updates > 0).collect();
    let by = |f: &dyn Fn(&StationSummary) -> f64| -> Vec<(f64, f64, RGBAColor)> {
        let c = |s: &StationSummary| Palette99::pick(colour(&Geometry::of(s))).to_rgba();
        stations.iter().map(|s| (f(s), s.position_error_mm.mean, c(s))).collect()
    };
    // (b), (c), (e): one point per station against phase, incidence and turntable angle.
    type Of = fn(&StationSummary) -> f64;
    let per_station: [(usize, &str, &str, Of); 3] = [
        (1, "station error against phase angle", "phase angle (deg)", |s| s.phase_deg),
        (
            2,
            "station error against the light's incidence at the sub-camera point",
            "incidence (deg)",
            |s| s.incidence_deg,
        ),
        (4, "station error against turntable angle", "turntable (deg)", |s| s.turntable_deg),
    ];
    for (panel, caption, x_desc, of) in per_station {
        scatter(&panels[panel], caption, x_desc, &by(&of), &|_| Ok(()))?;
    }

    // (d) Against the landmarks in view and lit: every steady-state frame coloured by its
    // stand-off (range sets both the error and how much is in view), the mean per bin.
    let (r0, r1) = range(steady.iter().map(|r| r.range_m));
    let by_range = |r: &RunRow| {
        // Dark blue near, orange far.
        let f = ((r.range_m - r0) / (r1 - r0)).clamp(0.0, 1.0);
        let mix = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
        RGBColor(mix(20.0, 240.0), mix(40.0, 150.0), mix(120.0, 30.0)).to_rgba()
    };
    let frames: Vec<(f64, f64, RGBAColor)> =
        steady.iter().map(|r| (r.lit_in_view as f64, error_mm(r), by_range(r))).collect();
    let (l0, l1) = range(frames.iter().map(|p| p.0));
    let bins = 8;
    let width = ((l1 - l0) / bins as f64).max(1.0);
    let mut binned: BTreeMap<i64, (f64, usize)> = BTreeMap::new();
    for p in &frames {
        let b = binned.entry(((p.0 - l0) / width).floor() as i64).or_default();
        b.0 += p.1;
        b.1 += 1;
    }
    let means: Vec<(f64, f64)> =
        binned.iter().map(|(k, (s, n))| (l0 + (*k as f64 + 0.5) * width, s / *n as f64)).collect();
    scatter(
        &panels[3],
        "frame error against landmarks lit in view (blue near to orange far; black: mean)",
        "landmarks in view and lit (truth)",
        &frames,
        &|chart| {
            chart.draw_series(LineSeries::new(means.clone(), BLACK.stroke_width(3)))?;
            chart.draw_series(means.iter().map(|p| Circle::new(*p, 5, BLACK.filled())))?;
            Ok(())
        },
    )?;

    // (f) What the light leaves in view: lit and shadowed landmarks per geometry.
    let per: Vec<(Geometry, f64, f64)> = geometries
        .iter()
        .map(|g| {
            let cs: Vec<&Cell> = c.cells.iter().filter(|x| x.geometry == *g).collect();
            let n = cs.len() as f64;
            (
                *g,
                cs.iter().map(|x| x.lit).sum::<f64>() / n,
                cs.iter().map(|x| x.shadowed).sum::<f64>() / n,
            )
        })
        .collect();
    let top = per.iter().map(|p| p.1 + p.2).fold(0.0, f64::max);
    let mut chart = ChartBuilder::on(&panels[5])
        .caption(
            "landmarks in view per geometry: lit (colour), shadowed (grey)",
            ("sans-serif", 17),
        )
        .margin(12)
        .x_label_area_size(38)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5..(per.len() as f64 - 0.5), 0.0..(top * 1.1).max(1.0))?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(per.len().max(1))
        .x_label_formatter(&|x| {
            per.get(x.round().max(0.0) as usize)
                .map(|p| format!("{:.0}/{:.0}", p.0.arm_deg(), p.0.elevation_deg()))
                .unwrap_or_default()
        })
        .x_desc("arm / elevation (deg)")
        .y_desc("landmarks, mean per station")
        .label_style(("sans-serif", 13))
        .draw()?;
    for (i, (g, lit, shadowed)) in per.iter().enumerate() {
        let x = i as f64;
        let color = Palette99::pick(colour(g)).to_rgba();
        chart.draw_series(std::iter::once(Rectangle::new(
            [(x - 0.3, 0.0), (x + 0.3, *lit)],
            color.filled(),
        )))?;
        chart.draw_series(std::iter::once(Rectangle::new(
            [(x - 0.3, *lit), (x + 0.3, lit + shadowed)],
            RGBColor(170, 170, 170).filled(),
        )))?;
    }
    Ok(())
}
