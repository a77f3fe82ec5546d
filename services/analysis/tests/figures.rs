//! Figures are written at their size, and are not blank.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_analysis::figures::write_figures;
use testbed_analysis::summary::{summarize, SummaryParams};
use testbed_config::Config;
use testbed_sim::direct_run::{run_direct, DirectRunOptions, InitialGuess};

#[test]
fn every_figure_is_written_at_its_size_and_has_content() {
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    let rows =
        run_direct(&config, &DirectRunOptions { seed: 1, initial: InitialGuess::Config }, |_| {})
            .unwrap()
            .rows;
    let summary = summarize(
        &rows,
        &SummaryParams {
            steady_state_after: 10,
            converged_position_m: 0.005,
            sigma_pixel: 0.7,
            truth: None,
        },
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let files = write_figures(&rows, &summary, 0.7, dir.path()).unwrap();
    assert_eq!(files.len(), 10);
    for f in files.iter().filter(|f| f.extension().is_some_and(|e| e == "png")) {
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(f).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert!(
            info.width >= 1000 && info.height >= 500,
            "{}: {}x{}",
            f.display(),
            info.width,
            info.height
        );
        // Not blank: a white page has one value; a figure has lines, text and fills.
        let px = &buf[..info.buffer_size()];
        let non_white = px.chunks(3).filter(|p| p.iter().any(|&c| c < 200)).count();
        let colored = px.chunks(3).filter(|p| p[0].abs_diff(p[2]) > 60).count();
        assert!(non_white > 20_000, "{}: only {non_white} non-white pixels", f.display());
        assert!(
            colored > 1_000,
            "{}: no data series drawn ({colored} colored pixels)",
            f.display()
        );
    }
    for f in files.iter().filter(|f| f.extension().is_some_and(|e| e == "svg")) {
        let text = std::fs::read_to_string(f).unwrap();
        assert!(
            text.starts_with("<svg")
                && text.matches("<polyline").count() + text.matches("<path").count() >= 4,
            "{}",
            f.display()
        );
        assert!(text.contains("<text"), "{}: no labels", f.display());
    }
}
