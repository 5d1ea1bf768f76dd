//! Fleet telemetry against a real Mosquitto (Debian's `mosquitto`, started here on a free loopback port and
//! stopped by pid): `compassd run` on the simulator publishes its retained status and its health under
//! `compassd/<serial>/`, and when the process dies the broker publishes its last will, "offline".

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};

use crate::common::{connect, start_sim};
use crate::process::{compassd_bin, signal, wait_exit, write_config};

/// Debian's package puts it in /usr/sbin (`.ci/run` installs it when missing).
fn mosquitto_binary() -> PathBuf {
    ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
        .expect("mosquitto is not installed: apt-get install mosquitto (.ci/run does)")
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The next PUBLISH on `topic`, as (payload, retained).
async fn next_on(events: &mut rumqttc::EventLoop, topic: &str) -> (String, bool) {
    loop {
        let Ok(ev) = tokio::time::timeout(Duration::from_secs(30), events.poll()).await else {
            panic!("nothing on {topic} within 30 s");
        };
        let ev = ev.unwrap();
        if let Event::Incoming(Packet::Publish(p)) = ev {
            if p.topic == topic {
                return (String::from_utf8(p.payload.to_vec()).unwrap(), p.retain);
            }
        }
    }
}

async fn subscriber(port: u16, id: &str) -> (AsyncClient, rumqttc::EventLoop) {
    let (client, events) = AsyncClient::new(MqttOptions::new(id, "127.0.0.1", port), 64);
    client
        .subscribe("compassd/#", QoS::AtLeastOnce)
        .await
        .unwrap();
    (client, events)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_and_health_reach_mosquitto_and_the_last_will_says_offline() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let conf = dir.path().join("mosquitto.conf");
    std::fs::write(
        &conf,
        format!("listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"),
    )
    .unwrap();
    let mut broker = Command::new(mosquitto_binary())
        .arg("-c")
        .arg(&conf)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            std::time::Instant::now() < deadline,
            "mosquitto never listened"
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    let sim = start_sim(dir.path(), 11, 10.0).await;
    let serial = {
        let (mut link, _events) = connect(&sim);
        let info = link.device_info().await.unwrap();
        link.close().await;
        info.serial.to_string()
    };
    let (_sub, mut events) = subscriber(port, "dashboard").await;
    let config = write_config(
        dir.path(),
        &format!("[telemetry]\nmqtt = \"mqtt://127.0.0.1:{port}\"\ninterval_s = 1\n"),
    );
    let mut child = Command::new(compassd_bin())
        .arg("run")
        .arg("--config")
        .arg(&config)
        .arg("--port")
        .arg(sim.handle.device_path())
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let status_topic = format!("compassd/{serial}/status");
    let (status, _) = next_on(&mut events, &status_topic).await;
    let v: serde_json::Value = serde_json::from_str(&status).unwrap();
    assert_eq!(v["state"], "online", "{status}");
    assert_eq!(v["module"]["serial"], serial, "{status}");
    let (health, retained) = next_on(&mut events, &format!("compassd/{serial}/health")).await;
    let h: serde_json::Value = serde_json::from_str(&health).unwrap();
    assert_eq!(h["link"], "connected", "{health}");
    assert!(!retained);

    // The process dies without a word: the broker publishes the last will.
    child.kill().unwrap();
    let _ = child.wait();
    loop {
        let (m, _) = next_on(&mut events, &status_topic).await;
        if m == r#"{"state":"offline"}"# {
            break;
        }
    }
    // A dashboard that connects later gets the retained status: offline.
    let (_late, mut late_events) = subscriber(port, "late-dashboard").await;
    let (m, retained) = next_on(&mut late_events, &status_topic).await;
    assert_eq!(m, r#"{"state":"offline"}"#);
    assert!(retained);

    // A clean stop says offline too (without the last will).
    let mut child = Command::new(compassd_bin())
        .arg("run")
        .arg("--config")
        .arg(&config)
        .arg("--port")
        .arg(sim.handle.device_path())
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    loop {
        let (m, _) = next_on(&mut events, &status_topic).await;
        if m.contains("\"online\"") {
            break;
        }
    }
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    loop {
        let (m, _) = next_on(&mut events, &status_topic).await;
        if m == r#"{"state":"offline"}"# {
            break;
        }
    }

    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    signal(&broker, "TERM");
    let _ = wait_exit(&mut broker, Duration::from_secs(10), "mosquitto");
}
