use std::path::Path;
use testbed_core::geometry::angle_between;
use testbed_sim::direct_run::*;
fn main() {
    let config = testbed_core::Config::load(Path::new("config.yaml")).unwrap();
    let run = run_direct(&config, &DirectRunOptions { seed: 1, initial: InitialGuess::Config }, |_| {}).unwrap();
    for r in run.rows.iter().step_by(5).chain(run.rows.iter().take(3)) {
        let (e, t) = (r.estimate(), r.truth());
        println!("{:3} st{} perr {:8.4} mm att {:7.4} deg sig {:.4} mm nis {:.1}/{} acc {} gated {} rms {:.3} it {} starv {}",
          r.frame_seq, r.station, (e.p - t.p).norm()*1e3, angle_between(&e.q, &t.q).to_degrees(), r.sig_pz*1e3, r.nis, r.nis_dof, r.n_accepted, r.n_gated, r.residual_rms_px, r.iterations, r.starvation);
    }
}
