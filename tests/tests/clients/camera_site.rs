//! The whole camera path with real parts: a real site on the embedded simulator streams its
//! default `sim` camera, a real operator agent forwards it to its page, and real headless
//! Chromium (web/test/camera.mjs) decodes it with WebCodecs and draws it. The capture-time code
//! read from the drawn canvas's pixels against the draw time is the glass-to-glass delay; a
//! 50 mm move commanded by a scripted operator changes the picture where the tool is; the page's
//! draw reports reach the site, which accounts the delay in `SiteStatus.camera_ms`; and when the
//! site goes away the page says "video stale".

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;
use teleop_camera::scene::{CameraPose, Intrinsics};
use teleop_operator::config::{Config, RawConfig};
use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::Delta;
use teleop_robot_site::camera::CameraConfig;
use teleop_tests::{ScriptedOperator, free_port, measured_position, session_to};

/// The grid cell of the picture where `p_base_m` is drawn.
fn cell_of(
    spec: &teleop_robot_site::camera::CameraSpec,
    grid: &Value,
    p_base_m: [f64; 3],
) -> (f64, f64) {
    let t = &spec.table;
    let k = Intrinsics::from_fov(t.width, t.height, t.fov_deg).unwrap();
    let pose = CameraPose::from_xyz_rpy(spec.pose_m, spec.rpy_rad).unwrap();
    let (u, v, _) = pose.project(&k, p_base_m).expect("the tool is in view");
    let gw = grid["w"].as_f64().unwrap() / f64::from(t.width);
    let gh = grid["h"].as_f64().unwrap() / f64::from(t.height);
    (u * gw, v * gh)
}

/// Luma change per grid cell between two grids.
fn diff(a: &Value, b: &Value) -> Vec<f64> {
    let cells = |g: &Value| -> Vec<f64> {
        g["cells"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_f64().unwrap())
            .collect()
    };
    cells(a)
        .iter()
        .zip(cells(b))
        .map(|(x, y)| (x - y).abs())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn chromium_shows_the_sites_camera_the_arm_moves_in_it_and_the_site_accounts_the_delay() {
    let web = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("web");
    assert!(
        web.join("node_modules/playwright-core").is_dir() && web.join("dist/app.js").is_file(),
        "web/ is not installed and built: run the tests with ./scripts/test"
    );
    assert!(
        Path::new("/usr/bin/chromium").is_file(),
        "Chromium is missing: `apt-get update && apt-get install -y chromium`"
    );
    let port = free_port();
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    cfg.cameras =
        teleop_robot_site::camera::config::check_all(&[CameraConfig::sim_default()]).unwrap();
    let spec = cfg.cameras[0].clone();
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");

    // The driver of the move: a scripted operator holding the lease, taken before the viewer's
    // agent comes up and asks for it too.
    let watcher = session_to(&ep).await.unwrap();
    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renewer = alice.spawn_renewer();

    // The viewer: a real operator agent with its page.
    let mut raw = RawConfig::default();
    raw.operator.cell = "cell1".into();
    raw.operator.id = "viewer".into();
    raw.rosbridge.bind = format!("127.0.0.1:{}", free_port());
    raw.web.bind = Some(SocketAddr::from(([127, 0, 0, 1], free_port())));
    let op = teleop_operator::run::start(
        session_to(&ep).await.unwrap(),
        &Config::from_raw(raw).unwrap(),
        None,
    )
    .await
    .unwrap();
    let url = format!("http://{}", op.web_addr().unwrap());
    let mut child = Command::new("node")
        .arg(web.join("test/camera.mjs"))
        .arg(&url)
        .args(["--samples", "40", "--arm-check"])
        .current_dir(&web)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("node is required (scripts/test checks for it)");
    let mut stdin = child.stdin.take().unwrap();
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<String>();
    let stdout = child.stdout.take().unwrap();
    std::thread::Builder::new()
        .name("camera-site-mjs".into())
        .spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    return;
                }
            }
        })
        .unwrap();
    let (mut grids, mut tool, mut steps) = (Vec::new(), Vec::new(), Vec::new());
    let mut status_with_draws = None;
    let mut site = Some(site);
    let mut result = None;
    while let Some(line) = tokio::time::timeout(Duration::from_secs(180), rx.recv())
        .await
        .expect("camera.mjs stopped talking for 180 s")
    {
        let v: Value = serde_json::from_str(&line).unwrap();
        if v.get("result").is_some() {
            result = Some(v);
            break;
        }
        let step = v["step"].as_str().unwrap().to_owned();
        match step.as_str() {
            "drawn" => {}
            "before_move" => {
                grids.push(v["grid"].clone());
                tool.push(measured_position(&watcher, "cell1").await.unwrap());
                // 50 mm in +y (across the picture) over 1.2 s, then still.
                for k in 0..=130 {
                    let s = (f64::from(k) / 110.0).min(1.0);
                    let d = Delta {
                        p: [0.0, 0.05 * s * s * (3.0 - 2.0 * s), 0.0],
                        r: [0.0; 3],
                    };
                    alice.send(1, true, d, None).await.unwrap();
                    tokio::time::sleep(Duration::from_millis(11)).await;
                }
                tokio::time::sleep(Duration::from_millis(400)).await;
                tool.push(measured_position(&watcher, "cell1").await.unwrap());
            }
            "after_move" => grids.push(v["grid"].clone()),
            "stop_camera" => {
                // The viewer's draw reports reached the site: its delay ledger has them.
                let s = site.as_ref().unwrap();
                status_with_draws = Some(s.status());
                renewer.abort();
                site.take().unwrap().shutdown().await.unwrap();
            }
            other => panic!("unknown step {other}"),
        }
        steps.push(step);
        stdin.write_all(b"ok\n").unwrap();
        stdin.flush().unwrap();
    }
    drop(stdin);
    let exit = child.wait().unwrap();
    op.shutdown().await.unwrap();
    let result = result.expect("camera.mjs ended without a result");
    let r = &result["result"];
    eprintln!("camera page checks against the site: {}", r["checks"]);
    assert!(r["ok"].as_bool().unwrap() && exit.success(), "{result}");
    assert_eq!(steps, ["drawn", "before_move", "after_move", "stop_camera"]);
    let g = &r["checks"]["glass_to_glass"];
    assert!(g["n"].as_u64().unwrap() >= 20, "{g}");
    assert_eq!(g["mismatched"], 0, "{g}");
    eprintln!(
        "glass to glass with the real site (canvas pixels vs draw time): p50 {} ms, p99 {} ms",
        g["p50_ms"], g["p99_ms"]
    );

    // The picture changed where the tool went, and not in the far corners.
    let (a, b) = (&grids[0], &grids[1]);
    let d = diff(a, b);
    let w = a["w"].as_u64().unwrap() as usize;
    let moved = ((tool[1][1] - tool[0][1]).abs(), tool[0], tool[1]);
    assert!((moved.0 - 0.05).abs() < 0.01, "the tool moved {moved:?}");
    let near: Vec<(f64, f64)> = tool.iter().map(|p| cell_of(&spec, a, *p)).collect();
    let dist = |i: usize| {
        let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
        near.iter()
            .map(|(u, v)| ((x - u).powi(2) + (y - v).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min)
    };
    let code_rows = 4 * w; // the capture-time code changes every frame
    let near_change = (code_rows..d.len())
        .filter(|i| dist(*i) <= 4.0)
        .map(|i| d[i])
        .fold(0.0, f64::max);
    let far: Vec<f64> = (code_rows..d.len())
        .filter(|i| dist(*i) > 24.0)
        .map(|i| d[i])
        .collect();
    let far_changed = far.iter().filter(|c| **c > 12.0).count();
    assert!(
        near_change >= 20.0,
        "no change near the tool ({near:?}): max {near_change}"
    );
    assert!(
        far_changed * 20 <= far.len(),
        "{far_changed} of {} far cells changed",
        far.len()
    );

    // The site judged the page's draw reports (the viewer does not hold the lease, so only the
    // one-clock stages are judged).
    let st = status_with_draws.unwrap();
    let m = st
        .camera_ms
        .as_ref()
        .and_then(|m| m.get("sim"))
        .expect("no camera_ms for sim");
    assert!(m.n >= 10, "{m:?}");
    let stages: Vec<&str> = m.stages.iter().map(|s| s.stage.as_str()).collect();
    for want in [
        "capture_to_encoded",
        "encoded_to_published",
        "operator_to_drawn",
    ] {
        assert!(stages.contains(&want), "{stages:?}");
    }
    eprintln!("site camera_ms: {m:?}");
}
