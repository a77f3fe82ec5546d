//! The Foxglove view of a run, end to end: a real WebSocket client (tungstenite, speaking the
//! foxglove.sdk.v1 protocol, inline schemas) joins `testbed run --view` during a simulated sweep,
//! decodes what it is sent and finds run.csv's values in it; what it tries to send is
//! refused and the run is unaffected; the run's MCAP recording, and `export --mcap` of the
//! run, read back to the same values.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::{BTreeMap, HashMap};
use std::net::TcpStream;
use std::path::Path;
use std::time::{Duration, Instant};

use common::KillOnDrop;
use serde_json::{json, Value};
use testbed_view::foxglove::messages::{ImageAnnotations, PoseInFrame, RawImage};
use testbed_view::foxglove::Decode;
use tungstenite::{ClientRequestBuilder, Message};

fn rows(run: &Path) -> Vec<testbed_estimator::record::RunRow> {
    testbed_analysis::read::read_run_csv(&run.join("run.csv")).unwrap().rows
}

/// The port `testbed view` printed into the run's logs/view.log.
fn view_port(run: &Path) -> u16 {
    let start = Instant::now();
    loop {
        let log = std::fs::read_to_string(run.join("logs/view.log")).unwrap_or_default();
        if let Some(at) = log.find("on ws://") {
            let rest = &log[at + "on ws://".len()..];
            let addr = rest.split_whitespace().next().unwrap();
            return addr.rsplit_once(':').unwrap().1.parse().unwrap();
        }
        assert!(start.elapsed() < Duration::from_secs(60), "no view started: {log}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A row's estimate as the camera frame's pose in the body frame: (position, the inverse
/// of the body-to-camera quaternion as x, y, z, w).
fn expected_pose(r: &testbed_estimator::record::RunRow) -> ([f64; 3], [f64; 4]) {
    ([r.est_px, r.est_py, r.est_pz], [-r.est_qx, -r.est_qy, -r.est_qz, r.est_qw])
}

fn pose_of(p: &PoseInFrame) -> ([f64; 3], [f64; 4], u64) {
    let pose = p.pose.unwrap();
    let (x, q) = (pose.position.unwrap(), pose.orientation.unwrap());
    ([x.x, x.y, x.z], [q.x, q.y, q.z, q.w], p.timestamp.unwrap().total_nanos())
}

fn same(a: &[f64], b: &[f64]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-12 * (1.0 + y.abs()))
}

/// Every estimate pose in `poses` equals its row of run.csv (by capture stamp); returns how
/// many there were.
fn check_poses(poses: &[PoseInFrame], rows: &[testbed_estimator::record::RunRow]) -> usize {
    let by_t: HashMap<u64, _> = rows.iter().map(|r| (r.t_captured_ns, r)).collect();
    for p in poses {
        let (x, q, t) = pose_of(p);
        let r = by_t.get(&t).unwrap_or_else(|| panic!("no row captured at {t}"));
        let (ex, eq) = expected_pose(r);
        assert!(
            same(&x, &ex) && same(&q, &eq),
            "frame {}: {x:?} {q:?} against {ex:?} {eq:?}",
            r.frame_seq
        );
    }
    poses.len()
}

/// What a client received, by topic.
#[derive(Default)]
struct Received {
    by_topic: BTreeMap<String, Vec<Vec<u8>>>,
    statuses: Vec<Value>,
    capabilities: Vec<Value>,
}

fn read_mcap(path: &Path) -> BTreeMap<String, Vec<Vec<u8>>> {
    let bytes = std::fs::read(path).unwrap();
    let mut out: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        out.entry(m.channel.topic.clone()).or_default().push(m.data.to_vec());
    }
    out
}

/// `testbed run --simulate` into `run` with the view on a free loopback port, and `extra`.
fn viewed_run(config: &Path, run: &Path, domain: &str, extra: &[&str]) -> KillOnDrop {
    KillOnDrop(
        common::testbed()
            .args(["--config", config.to_str().unwrap(), "run", "--simulate"])
            .args(["--out", run.to_str().unwrap(), "--domain", domain])
            .args(["--time-scale", "0.1", "--view", "127.0.0.1:0"])
            .args(extra)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    )
}

fn decode_all<T: Decode>(msgs: &[Vec<u8>]) -> Vec<T> {
    msgs.iter().map(|m| T::decode(&m[..]).unwrap_or_else(|e| panic!("{e}"))).collect()
}

#[test]
fn a_foxglove_client_sees_the_run_live_cannot_touch_it_and_the_recording_holds_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let config = common::short_config(dir.path(), "[0.5, 0.3]", 8);
    let run = dir.path().join("run");
    let domain = format!("view-{}", std::process::id());
    let frames = dir.path().join("frames");
    let record = ["--record-mcap", "--record", frames.to_str().unwrap()];
    let mut child = viewed_run(&config, &run, &domain, &record);
    let port = view_port(&run);
    let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    let uri: tungstenite::http::Uri = format!("ws://127.0.0.1:{port}").parse().unwrap();
    let request = ClientRequestBuilder::new(uri).with_sub_protocol("foxglove.sdk.v1");
    let (mut ws, _) = tungstenite::client(request, stream).unwrap();

    let mut got = Received::default();
    let mut topics: HashMap<u64, String> = HashMap::new();
    let mut subscribed: HashMap<u32, String> = HashMap::new();
    let mut tried = false;
    let started = Instant::now();
    // Read until the server goes away at the run's end.
    loop {
        assert!(started.elapsed() < Duration::from_secs(240), "the run did not end");
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => {
                continue
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::TimedOut => continue,
            Err(_) => break,
        };
        match msg {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(&t).unwrap();
                match v["op"].as_str().unwrap_or("") {
                    "serverInfo" => {
                        got.capabilities = v["capabilities"].as_array().cloned().unwrap_or_default()
                    }
                    "advertise" => {
                        let mut subs = vec![];
                        for c in v["channels"].as_array().unwrap() {
                            let (id, topic) =
                                (c["id"].as_u64().unwrap(), c["topic"].as_str().unwrap());
                            topics.insert(id, topic.to_string());
                            let sub = subscribed.len() as u32 + 1;
                            subscribed.insert(sub, topic.to_string());
                            subs.push(json!({ "id": sub, "channelId": id }));
                        }
                        let s = json!({ "op": "subscribe", "subscriptions": subs });
                        ws.send(Message::text(s.to_string())).unwrap();
                        if !tried {
                            tried = true;
                            // What a client on the network might try: publish on a channel of
                            // its own, call a service, set a parameter. Each must be refused.
                            let adv = json!({ "op": "advertise", "channels": [
                                { "id": 7, "topic": "/stage/command", "encoding": "json", "schemaName": "cmd" }
                            ]});
                            ws.send(Message::text(adv.to_string())).unwrap();
                            let mut publish = vec![1u8];
                            publish.extend(7u32.to_le_bytes());
                            publish.extend(br#"{"kind":2,"rail_m":0.1}"#);
                            ws.send(Message::binary(publish)).unwrap();
                            let mut call = vec![2u8];
                            call.extend(1u32.to_le_bytes()); // service id
                            call.extend(9u32.to_le_bytes()); // call id
                            call.extend(4u32.to_le_bytes());
                            call.extend(b"json");
                            call.extend(b"{}");
                            ws.send(Message::binary(call)).unwrap();
                            let set = json!({ "op": "setParameters", "parameters": [
                                { "name": "light_level", "value": 0.0 }
                            ]});
                            ws.send(Message::text(set.to_string())).unwrap();
                        }
                    }
                    "status" | "serviceCallFailure" => got.statuses.push(v),
                    _ => {}
                }
            }
            Message::Binary(b) if b.first() == Some(&1) && b.len() >= 13 => {
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let topic = subscribed.get(&sub).cloned().unwrap_or_default();
                got.by_topic.entry(topic).or_default().push(b[13..].to_vec());
            }
            Message::Close(_) => break,
            _ => {}
        }
    }
    let (status, err) = child.finish();
    assert!(status.success(), "the run failed: {err}");

    let counts: Vec<_> = got.by_topic.iter().map(|(t, m)| (t.clone(), m.len())).collect();
    eprintln!("received {counts:?}\nstatuses {:?}", got.statuses);
    // Read-only: no capability advertised, and each attempt refused.
    assert!(got.capabilities.is_empty(), "capabilities: {:?}", got.capabilities);
    let said = |needle: &str| got.statuses.iter().any(|s| s.to_string().contains(needle));
    assert!(said("clientPublish"), "client advertise not refused: {:?}", got.statuses);
    assert!(said("Unknown channel ID: 7"), "client publish not refused: {:?}", got.statuses);
    assert!(said("does not support services"), "service call not refused: {:?}", got.statuses);
    assert!(said("parameters"), "setParameters not refused: {:?}", got.statuses);
    // The run went on as if nobody had connected: every frame estimated, every row logged.
    let rows = rows(&run);
    assert_eq!(rows.len(), 16);
    assert!(testbed_view::topics::topic::ALL.iter().all(|t| topics.values().any(|v| v == t)));

    // Live: the poses equal run.csv's, images decode at the downsampled size, the
    // annotations count each frame's accepted landmarks.
    let live = check_poses(&decode_all::<PoseInFrame>(&got.by_topic["/pose/estimate"]), &rows);
    assert!(live >= 4, "the client saw only {live} estimates");
    let images: Vec<RawImage> = decode_all(got.by_topic.get("/camera/image").unwrap());
    let c = testbed_config::Config::load(&config).unwrap();
    let img = &images[0];
    assert_eq!(
        (img.width, img.height, img.encoding.as_str()),
        (c.camera.width_px / 2, c.camera.height_px / 2, "mono8")
    );
    assert_eq!(img.data.len(), (img.width * img.height) as usize);
    assert!(img.data.iter().any(|&p| p > 50), "a black image");

    // The recording: every estimate, each equal to its row; the landmarks of each frame
    // drawn by what became of them, the accepted as many as the filter used.
    let rec = read_mcap(&run.join("run.mcap"));
    let recorded = check_poses(&decode_all::<PoseInFrame>(&rec["/pose/estimate"]), &rows);
    assert_eq!(recorded, rows.len(), "the recording lost estimates");
    let by_t: HashMap<u64, _> = rows.iter().map(|r| (r.t_captured_ns, r)).collect();
    let annotations: Vec<ImageAnnotations> = decode_all(&rec["/camera/landmarks"]);
    assert!(annotations.len() >= rows.len() / 2, "{} annotated frames", annotations.len());
    for a in &annotations {
        let r = by_t[&a.timestamp.unwrap().total_nanos()];
        assert_eq!(a.points[0].points.len(), r.n_accepted as usize, "frame {}", r.frame_seq);
        assert_eq!(a.points[1].points.len(), r.n_gated as usize, "frame {}", r.frame_seq);
    }
    assert!(!rec["/camera/image"].is_empty() && !rec["/scene/rig"].is_empty());
    let figures: Vec<Value> =
        rec["/testbed/frame"].iter().map(|m| serde_json::from_slice(m).unwrap()).collect();
    assert_eq!(figures.len(), rows.len());
    for f in &figures {
        let r = rows.iter().find(|r| r.frame_seq == f["frame_seq"].as_u64().unwrap()).unwrap();
        assert_eq!(f["n_accepted"].as_u64(), Some(r.n_accepted as u64));
    }

    // Exported from run.csv and the frames the run recorded (found from its command):
    // refused over the recording, then the same poses, an image for every frame.
    let export = |extra: &[&str]| {
        common::testbed().args(["export", "--mcap"]).args(extra).arg(&run).output().unwrap()
    };
    let refused = export(&[]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("already exists"));
    std::fs::rename(run.join("run.mcap"), run.join("recorded.mcap")).unwrap();
    let out = export(&[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let exported = read_mcap(&run.join("run.mcap"));
    let poses = check_poses(&decode_all::<PoseInFrame>(&exported["/pose/estimate"]), &rows);
    assert_eq!(poses, rows.len());
    assert_eq!(exported["/testbed/frame"].len(), rows.len());
    let images: Vec<RawImage> = decode_all(&exported["/camera/image"]);
    assert_eq!(images.len(), rows.len());
    assert!(
        images
            .iter()
            .all(|i| i.width == c.camera.width_px / 2
                && i.data.len() == (i.width * i.height) as usize)
    );
}

/// A live view is a watcher: when it dies the run says so and goes on without it (a recording
/// one would fail the run, as a frames recording does: a recording with a gap is none).
#[test]
fn a_live_view_that_dies_leaves_the_run_going() {
    let dir = tempfile::tempdir().unwrap();
    let config = common::short_config(dir.path(), "[0.5, 0.3]", 8);
    let run = dir.path().join("run");
    let domain = format!("view-dies-{}", std::process::id());
    let mut child = viewed_run(&config, &run, &domain, &[]);
    view_port(&run);
    let pid = *common::pids_of(&format!("view --domain {domain}")).first().expect("a view");
    common::signal(pid, libc::SIGKILL);
    let (status, err) = child.finish();
    assert!(status.success(), "the run failed: {err}");
    assert!(err.contains("the view died"), "{err}");
    assert_eq!(rows(&run).len(), 16);
}
