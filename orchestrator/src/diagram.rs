//! `testbed diagram`: side elevation and plan view of the rig, drawn from config.yaml, so the
//! picture cannot drift from what the software commands.

use std::path::Path;

use anyhow::{Context, Result};
use nalgebra::Vector3;
use plotters::prelude::*;

use testbed_config::Config;
use testbed_scene::rig::Rig;

const SIZE: (u32, u32) = (1400, 1700);
/// Chart margins and label areas (px), for the equal-aspect scale.
const MARGIN: f64 = 20.0;
const Y_LABELS: f64 = 50.0;
const X_LABELS: f64 = 30.0;

/// Drawing coordinates in mm: horizontal along the rail (body at 0, camera side positive),
/// vertical along up (elevation) or along the rail's left (plan).
pub fn write(config: &Config, out: &Path) -> Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    testbed_analysis::figures::font()?;
    let root = SVGBackend::new(out, (SIZE.0, SIZE.1)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (title, body) = root.split_vertically(50);
    title
        .titled(
            "Rig from config.yaml: side elevation (top) and plan view (bottom), mm",
            ("sans-serif", 24),
        )
        .map_err(err)?;
    let (side, plan) = body.split_vertically((SIZE.1 - 50) / 2);
    view(config, &side, View::Side)?;
    view(config, &plan, View::Plan)?;
    root.present().map_err(err)?;
    Ok(())
}

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the diagram: {e:?}")
}

#[derive(Clone, Copy, PartialEq)]
enum View {
    Side,
    Plan,
}

fn view<DB: DrawingBackend>(
    config: &Config,
    area: &DrawingArea<DB, plotters::coord::Shift>,
    v: View,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let g = &config.stage.geometry;
    let rig = Rig::from_config(g);
    let rail = Vector3::from(g.rail_axis);
    let up = Vector3::from(g.up_axis);
    let left = up.cross(&rail).normalize();
    let to2 = |x: &Vector3<f64>| {
        (x.dot(&rail) * 1e3, if v == View::Side { x.dot(&up) } else { x.dot(&left) } * 1e3)
    };
    let a = config.body.semi_axes_m;
    let travel = config.stage.rail.travel;
    let far = g.rail_zero_m * 1e3 + 60.0;
    let back = -(a[0] * 1e3 + 120.0);
    // Equal aspect: one mm is as long across as up.
    let (w, h) = area.dim_in_pixel();
    let (x0, x1) = (back - 40.0, far + 40.0);
    let half_h = (x1 - x0) * (h as f64 - 2.0 * MARGIN - X_LABELS)
        / (w as f64 - 2.0 * MARGIN - Y_LABELS)
        / 2.0;
    let mut chart = ChartBuilder::on(area)
        .margin(MARGIN as u32)
        .x_label_area_size(X_LABELS as u32)
        .y_label_area_size(Y_LABELS as u32)
        .build_cartesian_2d(x0..x1, -half_h..half_h)
        .map_err(err)?;
    chart.configure_mesh().disable_mesh().label_style(("sans-serif", 13)).draw().map_err(err)?;
    let text = |s: &str, p: (f64, f64)| Text::new(s.to_string(), p, ("sans-serif", 14).into_font());

    // Backdrop.
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(back - 15.0, -half_h + 10.0), (back, half_h - 10.0)],
            BLACK.filled(),
        )))
        .map_err(err)?;
    chart
        .draw_series(std::iter::once(text("backdrop", (back + 5.0, half_h - 25.0))))
        .map_err(err)?;
    // Body: the ellipse in this view's plane, at turntable 0; the turntable under it.
    let (ha, hb) = (a[0] * 1e3, if v == View::Side { a[2] } else { a[1] } * 1e3);
    chart
        .draw_series(std::iter::once(Polygon::new(
            (0..72)
                .map(|k| {
                    let t = k as f64 * std::f64::consts::TAU / 72.0;
                    (ha * t.cos(), hb * t.sin())
                })
                .collect::<Vec<_>>(),
            RGBColor(150, 150, 150).filled(),
        )))
        .map_err(err)?;
    if v == View::Side {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(-ha * 0.8, -hb - 12.0), (ha * 0.8, -hb - 4.0)],
                RGBColor(90, 60, 30).filled(),
            )))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(text("turntable", (ha * 0.85, -hb - 10.0))))
            .map_err(err)?;
    } else {
        chart
            .draw_series(std::iter::once(Circle::new((0.0, 0.0), 3, RGBColor(90, 60, 30).filled())))
            .map_err(err)?;
    }
    chart
        .draw_series(std::iter::once(text(
            &format!(
                "body {:.0} x {:.0} x {:.0}",
                2.0 * a[0] * 1e3,
                2.0 * a[1] * 1e3,
                2.0 * a[2] * 1e3
            ),
            (-ha, hb + 22.0),
        )))
        .map_err(err)?;

    // Rail: the optical centre's path over the travel, and the stations on it.
    let c0 = to2(&rig.camera_center_rig(0.0));
    let c1 = to2(&rig.camera_center_rig(travel));
    let rail_y = -half_h * 0.75;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(c1.0, rail_y), (c0.0, rail_y)],
            BLACK.stroke_width(4),
        )))
        .map_err(err)?;
    chart
        .draw_series(std::iter::once(text(
            &format!(
                "rail: {:.0} mm travel, home at {:.0} mm stand-off",
                travel * 1e3,
                g.rail_zero_m * 1e3
            ),
            (c1.0, rail_y - 12.0),
        )))
        .map_err(err)?;
    for (k, d) in config.run.stations_m.iter().enumerate() {
        let x = to2(&rig.camera_center_rig(rig.rail_for_standoff(*d)));
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x.0, rail_y - 6.0), (x.0, rail_y + 6.0)],
                BLUE.stroke_width(2),
            )))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(text(&format!("{k}"), (x.0 - 3.0, rail_y + 22.0))))
            .map_err(err)?;
    }
    // Camera at the first station, with its field of view out to the backdrop.
    let first = config.run.stations_m.first().copied().unwrap_or(g.rail_zero_m);
    let cam = to2(&rig.camera_center_rig(rig.rail_for_standoff(first)));
    let half_fov = if v == View::Side {
        (config.camera.height_px as f64 / 2.0 / config.camera.fy_px).atan()
    } else {
        (config.camera.width_px as f64 / 2.0 / config.camera.fx_px).atan()
    };
    let reach = cam.0 - back;
    chart
        .draw_series(std::iter::once(Polygon::new(
            vec![
                cam,
                (back, cam.1 + reach * half_fov.tan()),
                (back, cam.1 - reach * half_fov.tan()),
            ],
            BLUE.mix(0.08).filled(),
        )))
        .map_err(err)?;
    for s in [1.0, -1.0] {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![cam, (back, cam.1 + s * reach * half_fov.tan())],
                BLUE.mix(0.5),
            )))
            .map_err(err)?;
    }
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(cam.0, cam.1 - 12.0), (cam.0 + 30.0, cam.1 + 12.0)],
            BLUE.filled(),
        )))
        .map_err(err)?;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(cam.0 + 15.0, cam.1 - 12.0), (cam.0 + 15.0, rail_y)],
            BLACK.stroke_width(2),
        )))
        .map_err(err)?;
    chart
        .draw_series(std::iter::once(text(
            &format!(
                "camera on carriage, {:.0} deg {}",
                2.0 * half_fov.to_degrees(),
                if v == View::Side { "VFOV" } else { "HFOV" }
            ),
            (cam.0 - 60.0, cam.1 + 30.0),
        )))
        .map_err(err)?;

    // Light arm from the pivot to the LED panel.
    // The sweep's first arm setting (the figure draws one).
    let first = config.run.first_light();
    let light = to2(&rig.light_position_body(&first, config.light.distance_m, 0.0));
    let pivot = to2(&Vector3::from(g.turntable_pivot_m));
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![pivot, light],
            RGBColor(200, 120, 0).stroke_width(2),
        )))
        .map_err(err)?;
    chart
        .draw_series(std::iter::once(Circle::new(light, 8, RGBColor(255, 200, 0).filled())))
        .map_err(err)?;
    let what = if v == View::Side {
        format!("LED, {:.0} deg elevation", first.elevation_rad.to_degrees())
    } else {
        format!("LED, arm at {:.0} deg", first.arm_rad.to_degrees())
    };
    chart
        .draw_series(std::iter::once(text(
            &format!("{what}, {:.0} mm", config.light.distance_m * 1e3),
            (light.0 + 12.0, light.1),
        )))
        .map_err(err)?;
    chart
        .draw_series(std::iter::once(text(
            if v == View::Side { "SIDE ELEVATION" } else { "PLAN VIEW" },
            (far - 120.0, half_h - 25.0),
        )))
        .map_err(err)?;
    Ok(())
}
