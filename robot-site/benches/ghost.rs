//! The predictive ghost's accuracy through the eval's WAN profile: for each task, the
//! RMS error of the predicted pose at operator time t against the measured pose at t + L, and
//! of the plain delayed measured pose (the baseline, same run); the ratio is the figure of merit
//! (target ≤ 0.4). Deterministic per seed: not a timing benchmark, so no repetitions.
//!
//! `cargo bench --profile dev -p teleop-robot-site --bench ghost [-- TASK…]`

use teleop_operator::predict::PredictorSettings;
use teleop_operator::tasks::TaskName;
use teleop_protocol::messages::FilterKind;
use teleop_robot_site::eval::ghost::score_ghost;
use teleop_robot_site::eval::link::Profile;
use teleop_robot_site::eval::{RunSpec, Variant};
use teleop_robot_site::pipeline::ContactConfig;

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let tasks: Vec<TaskName> = if args.is_empty() {
        TaskName::ALL.to_vec()
    } else {
        args.iter().filter_map(|a| a.parse().ok()).collect()
    };
    let mut settings = PredictorSettings::default();
    // `GHOST_FIT=filter_tau_s,servo_tau_s,v_max_m_s` overrides the model (for fitting).
    if let Ok(fit) = std::env::var("GHOST_FIT") {
        let v: Vec<f64> = fit
            .split(',')
            .filter_map(|x| x.trim().parse().ok())
            .collect();
        if let [f, s, v] = v[..] {
            settings.filter_tau_s = f;
            settings.servo_tau_s = s;
            settings.v_max_m_s = v;
        }
    }
    println!("predictive ghost, WAN profile, smooth filter, seed 0; {settings:?}");
    println!(
        "{:<26} {:>7} {:>14} {:>14} {:>7}",
        "task", "samples", "predicted mm", "delayed mm", "ratio"
    );
    let (mut se_p, mut se_d, mut n) = (0.0, 0.0, 0usize);
    for task in tasks {
        let spec = RunSpec {
            task,
            seed: 0,
            variant: Variant::new(FilterKind::Smooth, true),
            max_s: None,
            latency_ns: 0,
            contact: ContactConfig::default(),
            fixtures: false,
        };
        match score_ghost(&spec, Profile::Wan, settings) {
            Ok(s) => {
                println!(
                    "{:<26} {:>7} {:>14.2} {:>14.2} {:>7.3}",
                    task.as_str(),
                    s.samples,
                    s.rms_predicted_mm,
                    s.rms_delayed_mm,
                    s.ratio()
                );
                se_p += s.rms_predicted_mm.powi(2) * s.samples as f64;
                se_d += s.rms_delayed_mm.powi(2) * s.samples as f64;
                n += s.samples;
            }
            Err(e) => println!("{:<26} error: {e}", task.as_str()),
        }
    }
    let rp = (se_p / n.max(1) as f64).sqrt();
    let rd = (se_d / n.max(1) as f64).sqrt();
    println!(
        "{:<26} {:>7} {:>14.2} {:>14.2} {:>7.3}",
        "all",
        n,
        rp,
        rd,
        rp / rd.max(1e-12)
    );
}
