use std::path::Path;
use testbed_sim::direct_run::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mut config = testbed_core::Config::load(Path::new("config.yaml")).unwrap();
    config.estimator.process_noise.feed_forward_fraction = args[1].parse().unwrap();
    config.run.frames_per_station = args[2].parse().unwrap();
    let mut m = vec![];
    for seed in 1..=20 {
        let run = run_direct(&config, &DirectRunOptions { seed, initial: InitialGuess::Config }, |_| {}).unwrap();
        let s = testbed_analysis::summary::summarize(&run.rows, &testbed_analysis::summary::SummaryParams{steady_state_after:10, converged_position_m:0.005, sigma_pixel:0.7}).unwrap();
        m.push((s.position_error_mm.mean, s.attitude_error_deg.mean, s.nees_position.mean));
    }
    let n = m.len() as f64;
    println!("ff {} frames {}: pos {:.3} max {:.3} att {:.4} nees {:.2}", args[1], args[2], m.iter().map(|x| x.0).sum::<f64>()/n, m.iter().map(|x| x.0).fold(0.0, f64::max), m.iter().map(|x| x.1).sum::<f64>()/n, m.iter().map(|x| x.2).sum::<f64>()/n);
}
