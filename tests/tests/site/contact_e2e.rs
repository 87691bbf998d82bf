//! Contact end to end: a real site on the embedded simulator with a table 10 mm below the tool,
//! pressed on by an independent operator (tests/interop/contact_operator.py, Python
//! eclipse-zenoh) that ramps its target 30 mm straight down. In stiffness mode the published
//! wrench settles at the configured stiffness times the 20 mm the target lies beyond the table
//! and the site stays engaged with the arm resting on the table; with `mode = "off"` the arm
//! stops at the table too, and the site ends in a force hold or a collision fault.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;

use teleop_protocol::messages::SiteStatus;
use teleop_robot_site::kinematics::Chain;
use teleop_robot_site::melfa::sim::SimConfig;
use teleop_robot_site::pipeline::ContactMode;
use teleop_tests::free_port;

/// The table top: 10 mm below the tool at the simulator's home pose.
fn table_z_m() -> f64 {
    let home = SimConfig::default().initial_q_rad;
    Chain::rv5as().unwrap().fk_tool(&home).translation.vector.z - 0.010
}

async fn press(mode: ContactMode) -> serde_json::Value {
    let port = free_port();
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    cfg.contact.mode = mode;
    cfg.contact.stiffness_n_m = [1000.0; 3];
    cfg.sim.world.table_z_m = Some(table_z_m());
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .expect("site starts");
    let ep = format!("tcp/127.0.0.1:{port}");
    let r = tokio::task::spawn_blocking(move || {
        teleop_tests::run_python("contact_operator.py", &[&ep])
    })
    .await
    .unwrap()
    .unwrap_or_else(|e| panic!("contact_operator.py: {e}"));
    site.shutdown().await.unwrap();
    r
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn z(v: &serde_json::Value) -> f64 {
    f(&v[2])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn stiffness_mode_rests_on_the_table_at_the_configured_stiffness() {
    let r = press(ContactMode::Stiffness).await;
    let table = table_z_m();
    eprintln!(
        "stiffness: settled {} N over {} samples, peak {} N, lowest {:.4} m (table {table:.4}), \
         states while pressing {}",
        r["settled_force_n"],
        r["settled_samples"],
        r["peak_force_n"],
        f(&r["lowest_z"]),
        r["states_while_pressing"]
    );
    assert_eq!(r["lease"]["granted"], true, "{r}");
    let st: SiteStatus = serde_json::from_value(r["status_pressing"].clone()).unwrap();
    assert_eq!(st.contact.as_deref(), Some("stiffness"), "{st:?}");
    assert!(st.force_monitoring, "{st:?}");
    assert_eq!(r["frames"], serde_json::json!(["tool"]), "{r}");
    // 1000 N/m × 20 mm = 20 N ± 30 %.
    let settled = f(&r["settled_force_n"]);
    assert!(
        (14.0..=26.0).contains(&settled),
        "settled at {settled} N: {r}"
    );
    assert!(f(&r["settled_samples"]) > 20.0, "{r}");
    // Engaged the whole time it pressed.
    assert_eq!(
        r["states_while_pressing"],
        serde_json::json!(["engaged"]),
        "{r}"
    );
    assert_eq!(st.counters.watchdog_holds, 0, "{st:?}");
    // Resting on the table: never more than F / k_env (0.4 mm at 20 N) into it, and not above it.
    assert!(f(&r["lowest_z"]) > table - 0.002, "{r}");
    let end = z(&r["end_pressing"]);
    assert!(
        (table - 0.002..=table + 0.001).contains(&end),
        "end z {end}: {r}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mode_off_stops_at_the_table_and_holds_or_faults() {
    let r = press(ContactMode::Off).await;
    let table = table_z_m();
    eprintln!(
        "off: peak {} N, lowest {:.4} m (table {table:.4}), states {}, events {}",
        r["peak_force_n"],
        f(&r["lowest_z"]),
        r["states"],
        r["event_codes"]
    );
    assert_eq!(r["lease"]["granted"], true, "{r}");
    let st: SiteStatus = serde_json::from_value(r["status_pressing"].clone()).unwrap();
    assert_eq!(st.contact.as_deref(), Some("off"), "{st:?}");
    // It does not pass through the table: the position-controlled arm stops at it.
    assert!(f(&r["lowest_z"]) > table - 0.005, "{r}");
    // Never still engaged and pushing: a force hold or a collision fault.
    assert_ne!(st.state.as_str(), "engaged", "{r}");
    let codes: Vec<&str> = r["event_codes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|c| c.as_str())
        .collect();
    assert!(
        codes.contains(&"force_limit") || codes.contains(&"controller_alarm"),
        "neither a force hold nor a collision fault: {codes:?}"
    );
    assert!(f(&r["peak_force_n"]) > 60.0, "{r}");
}
