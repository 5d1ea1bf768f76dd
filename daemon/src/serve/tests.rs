//! Tests of the servers over real loopback sockets. No fixed sleeps: every wait has a timeout.

use std::net::SocketAddr;
use std::os::unix::fs::{FileTypeExt as _, PermissionsExt as _};
use std::time::{Duration, SystemTime};

use compassd_config::OutputSettings;
use serde_json::Value;
use tokio::io::{AsyncBufReadExt as _, AsyncReadExt as _, AsyncWriteExt as _, BufReader};
use tokio::net::{TcpSocket, TcpStream, UdpSocket, UnixStream};
use tokio::time::timeout;
use tokio_util::sync::CancellationToken;

use super::server::LocalAddrs;
use super::*;
use compassd_core::output::nmea::testing::check_sentence;
use compassd_core::output::nmea::{format_hdg, format_hdt, format_nmea, Talker};

/// Upper bound for any single awaited event.
const T: Duration = Duration::from_secs(30);

fn loopback0() -> Option<SocketAddr> {
    Some(SocketAddr::from(([127, 0, 0, 1], 0)))
}

fn config() -> OutputSettings {
    OutputSettings {
        nmea_tcp: None,
        nmea_udp: None,
        json_tcp: None,
        json_unix: None,
        talker: "HC".to_owned(),
        max_clients: 16,
        client_buffer_bytes: 65_536,
        // Every report of these tests (100 Hz of device time) goes out; the rate has its own test.
        nmea_rate_hz: 1000.0,
        nmea_ptnthtm: false,
        attitude_estimator: true,
        json_rate_hz: None,
    }
}

fn report(i: u32, declination: Option<f64>) -> HeadingOutput {
    let mut r = HeadingOutput::new(f64::from(i) * 0.01, SystemTime::now(), HeadingSource::Host);
    r.heading_deg = Some(f64::from(i % 3600) / 10.0);
    r.declination_deg = declination;
    r
}

/// Poll `cond` on the stats until it holds (bounded by [`T`]).
async fn wait_stats(outputs: &Outputs, what: &str, cond: impl Fn(&OutputStats) -> bool) {
    let ok = timeout(T, async {
        while !cond(&outputs.stats()) {
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    })
    .await;
    assert!(
        ok.is_ok(),
        "timed out waiting for {what}: {:?}",
        outputs.stats()
    );
}

async fn read_line<R: tokio::io::AsyncBufRead + Unpin + ?Sized>(reader: &mut R) -> String {
    let mut line = String::new();
    let n = timeout(T, reader.read_line(&mut line))
        .await
        .expect("line in time")
        .expect("read");
    assert!(n > 0, "unexpected EOF");
    line
}

/// Read until EOF or a reset; returns the bytes read.
async fn read_to_close<R: tokio::io::AsyncRead + Unpin + ?Sized>(reader: &mut R) -> usize {
    let mut buf = vec![0u8; 64 * 1024];
    let mut total = 0;
    loop {
        match timeout(T, reader.read(&mut buf))
            .await
            .expect("close in time")
        {
            Ok(0) | Err(_) => return total,
            Ok(n) => total += n,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_nmea_tcp_three_clients_get_the_same_lines() {
    let mut cfg = config();
    cfg.nmea_tcp = loopback0();
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    let addr = outputs.local_addrs().nmea_tcp.expect("nmea addr");
    assert!(addr.ip().is_loopback() && addr.port() != 0);

    let mut clients = Vec::new();
    for _ in 0..3 {
        clients.push(TcpStream::connect(addr).await.expect("connect"));
    }
    // One client chatters (like a gpsd-style "?WATCH" or an echoing plotter): it is ignored.
    // The writer task's handle is kept: the write half it returns lives until the end, so the chatter never
    // closes its sending side (which the server takes as the client gone).
    let (chatter, chatter_writer) = {
        let (r, mut w) = clients.remove(0).into_split();
        let writer = tokio::spawn(async move {
            let junk = b"?WATCH={\"enable\":true};$GPRMC,garbage*00\r\n".repeat(2000);
            for _ in 0..20 {
                if w.write_all(&junk).await.is_err() {
                    break;
                }
            }
            w
        });
        (r, writer)
    };
    wait_stats(&outputs, "3 clients", |s| s.clients == 3).await;

    let mut expected = String::new();
    for i in 0..10 {
        let r = report(i * 37, if i % 2 == 0 { Some(-3.5) } else { None });
        expected.push_str(&format_nmea(Talker::default(), &r));
        outputs.publish(&r);
    }
    let expected: Vec<&str> = expected.split_inclusive("\r\n").collect();
    assert_eq!(
        expected.len(),
        15,
        "HDG for all, HDT for the 5 with declination"
    );

    let mut readers: Vec<Box<dyn tokio::io::AsyncBufRead + Unpin + Send>> =
        vec![Box::new(BufReader::new(chatter))];
    for c in clients {
        readers.push(Box::new(BufReader::new(c)));
    }
    for reader in &mut readers {
        for want in &expected {
            let got = read_line(reader).await;
            assert_eq!(&got, want);
            check_sentence(&got);
        }
    }
    outputs.shutdown().await;
    for reader in &mut readers {
        read_to_close(reader).await;
    }
    drop(chatter_writer.await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_max_clients_is_enforced() {
    let mut cfg = config();
    cfg.nmea_tcp = loopback0();
    cfg.max_clients = 2;
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    let addr = outputs.local_addrs().nmea_tcp.expect("addr");

    let a = TcpStream::connect(addr).await.expect("a");
    let mut b = BufReader::new(TcpStream::connect(addr).await.expect("b"));
    wait_stats(&outputs, "2 clients", |s| s.clients == 2).await;

    let mut c = TcpStream::connect(addr)
        .await
        .expect("c connects, then is closed");
    assert_eq!(
        read_to_close(&mut c).await,
        0,
        "refused client gets nothing"
    );
    wait_stats(&outputs, "refusal", |s| s.refused == 1).await;
    assert_eq!(outputs.stats().clients, 2);

    let mut a = BufReader::new(a);
    let r = report(100, None);
    outputs.publish(&r);
    let want = format_nmea(Talker::default(), &r);
    assert_eq!(read_line(&mut a).await, want);
    assert_eq!(read_line(&mut b).await, want);

    // A slot frees when a client leaves.
    drop(a);
    wait_stats(&outputs, "1 client", |s| s.clients == 1).await;
    let mut d = BufReader::new(TcpStream::connect(addr).await.expect("d"));
    wait_stats(&outputs, "2 clients again", |s| {
        s.clients == 2 && s.accepted == 3
    })
    .await;
    let r = report(200, None);
    outputs.publish(&r);
    let want = format_nmea(Talker::default(), &r);
    assert_eq!(read_line(&mut d).await, want);
    assert_eq!(read_line(&mut b).await, want);
    assert_eq!(outputs.stats().refused, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_slow_client_is_disconnected_and_does_not_stall_others() {
    const LINES: u32 = 100_000;
    const WINDOW: u64 = 100;
    const BUFFER: usize = 4096;
    let mut cfg = config();
    cfg.nmea_tcp = loopback0();
    cfg.client_buffer_bytes = BUFFER;
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    let addr = outputs.local_addrs().nmea_tcp.expect("addr");

    // The slow client never reads, with a small receive window.
    let socket = TcpSocket::new_v4().expect("socket");
    socket.set_recv_buffer_size(4096).expect("rcvbuf");
    let mut slow = socket.connect(addr).await.expect("slow");

    // The fast client reads everything and reports how many lines it has.
    let fast = TcpStream::connect(addr).await.expect("fast");
    let (seen_tx, mut seen_rx) = tokio::sync::watch::channel(0u64);
    let reader = tokio::spawn(async move {
        let mut lines = BufReader::new(fast).lines();
        let mut count = 0u64;
        let mut last = String::new();
        while let Ok(Ok(Some(line))) = timeout(T, lines.next_line()).await {
            count += 1;
            last = line;
            seen_tx.send_replace(count);
            if count == u64::from(LINES) {
                break;
            }
        }
        // Stay connected: the stream is returned to the test.
        (count, last, lines.into_inner())
    });
    wait_stats(&outputs, "2 clients", |s| s.clients == 2).await;

    for i in 0..LINES {
        // Pace the publisher by the fast reader only (a heading loop runs at a fixed rate).
        while u64::from(i) >= *seen_rx.borrow() + WINDOW {
            timeout(T, seen_rx.changed())
                .await
                .expect("fast client keeps up")
                .expect("reader alive");
        }
        outputs.publish(&report(i, None));
    }
    let (count, last, _fast) = timeout(T, reader)
        .await
        .expect("reader done")
        .expect("join");
    assert_eq!(count, u64::from(LINES), "the fast client got every line");
    let want = format_nmea(Talker::default(), &report(LINES - 1, None));
    assert_eq!(format!("{last}\r\n"), want, "and the most recent one");

    wait_stats(&outputs, "slow disconnect", |s| s.slow_disconnects == 1).await;
    let stats = outputs.stats();
    assert_eq!(stats.clients, 1, "{stats:?}");
    assert!(stats.max_buffered_bytes <= BUFFER, "{stats:?}");
    assert_eq!(stats.lagged_messages, 0, "{stats:?}");
    // The slow client gets what the kernel had buffered, then the connection is closed.
    let got = read_to_close(&mut slow).await;
    assert!(
        got < want.len() * LINES as usize / 2,
        "slow client got {got} bytes"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_nmea_udp_datagrams() {
    let receiver = UdpSocket::bind("127.0.0.1:0").await.expect("bind");
    let mut cfg = config();
    cfg.nmea_udp = Some(receiver.local_addr().expect("addr"));
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    let local = outputs.local_addrs().nmea_udp_local.expect("udp local");
    assert!(local.ip().is_loopback());

    let r = report(1234, Some(4.25));
    outputs.publish(&r);
    let mut buf = [0u8; 1500];
    let mut got = Vec::new();
    for _ in 0..2 {
        let (n, from) = timeout(T, receiver.recv_from(&mut buf))
            .await
            .expect("datagram in time")
            .expect("recv");
        assert_eq!(from, local);
        got.push(String::from_utf8(buf[..n].to_vec()).expect("utf-8"));
    }
    assert_eq!(got[0], format_hdg(Talker::default(), &r).expect("hdg"));
    assert_eq!(got[1], format_hdt(Talker::default(), &r).expect("hdt"));
    assert_eq!(got[0], "$HCHDG,123.4,,,4.3,E*2A\r\n");
    for s in &got {
        check_sentence(s);
    }
    // Unknown heading: nothing at all.
    let mut unknown = report(0, Some(1.0));
    unknown.heading_deg = None;
    outputs.publish(&unknown);
    let next = report(10, None);
    outputs.publish(&next);
    let (n, _) = timeout(T, receiver.recv_from(&mut buf))
        .await
        .expect("datagram")
        .expect("recv");
    assert_eq!(&buf[..n], format_nmea(Talker::default(), &next).as_bytes());
    wait_stats(&outputs, "3 datagrams", |s| s.udp_datagrams == 3).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_json_lines_over_tcp_and_unix_socket() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("compassd.sock");
    let mut cfg = config();
    cfg.json_tcp = loopback0();
    cfg.json_unix = Some(path.clone());
    let shutdown = CancellationToken::new();
    let outputs = Outputs::start(&cfg, shutdown.clone()).await.expect("start");
    assert_eq!(
        outputs.local_addrs().json_unix.as_deref(),
        Some(path.as_path())
    );

    let meta = std::fs::symlink_metadata(&path).expect("socket file");
    assert!(meta.file_type().is_socket());
    assert_eq!(meta.permissions().mode() & 0o7777, 0o660);
    // No temporary file is left beside it.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("compassd.sock")]);

    let addr = outputs.local_addrs().json_tcp.expect("json tcp");
    let mut tcp = BufReader::new(TcpStream::connect(addr).await.expect("tcp"));
    let mut unix = BufReader::new(UnixStream::connect(&path).await.expect("unix"));
    wait_stats(&outputs, "2 clients", |s| s.clients == 2).await;

    let mut full = report(900, Some(-1.5));
    full.roll_deg = Some(2.0);
    full.calibration_id = Some("cal-1".to_owned());
    full.health = CalibrationHealth::Ok;
    let mut sparse = HeadingOutput::new(3.5, SystemTime::now(), HeadingSource::Module);
    sparse.device_status = "saturated".to_owned();
    outputs.publish(&full);
    outputs.publish(&sparse);

    for reader in [
        &mut tcp as &mut (dyn tokio::io::AsyncBufRead + Unpin + Send),
        &mut unix,
    ] {
        let v: Value = serde_json::from_str(&read_line(reader).await).expect("json");
        assert_eq!(v["heading_deg"], 90.0);
        assert_eq!(v["true_heading_deg"], 88.5);
        assert_eq!(v["declination_deg"], -1.5);
        assert_eq!(v["roll_deg"], 2.0);
        assert!(v["pitch_deg"].is_null());
        assert_eq!(v["calibration_id"], "cal-1");
        assert_eq!(v["health"], "ok");
        assert_eq!(v["source"], "host");
        assert!(v["time"].as_str().is_some_and(|t| t.ends_with('Z')));

        let v: Value = serde_json::from_str(&read_line(reader).await).expect("json");
        for key in [
            "heading_deg",
            "true_heading_deg",
            "declination_deg",
            "field_ut",
            "calibration_id",
        ] {
            assert!(v[key].is_null(), "{key}: {v}");
        }
        assert_eq!(v["t"], 3.5);
        assert_eq!(v["source"], "module");
        assert_eq!(v["health"], "unknown");
        assert_eq!(v["device_status"], "saturated");
    }

    // Cancelling the token stops everything; shutdown() waits for it.
    shutdown.cancel();
    timeout(T, outputs.shutdown())
        .await
        .expect("shutdown in time");
    assert!(!path.exists(), "socket removed on shutdown");
    assert_eq!(read_to_close(&mut tcp).await, 0);
    assert_eq!(read_to_close(&mut unix).await, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_unix_socket_stale_live_and_foreign_files() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("json.sock");
    let mut cfg = config();
    cfg.json_unix = Some(path.clone());

    // A stale socket (its server is gone) is replaced.
    drop(std::os::unix::net::UnixListener::bind(&path).expect("stale"));
    assert!(path.exists());
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("replaces stale");
    assert_eq!(
        std::fs::metadata(&path).expect("meta").permissions().mode() & 0o777,
        0o660
    );

    // A live one is not touched.
    match Outputs::start(&cfg, CancellationToken::new()).await {
        Err(ServeError::UnixInUse { .. }) => {}
        other => panic!("expected UnixInUse, got {other:?}"),
    }
    let _client = UnixStream::connect(&path)
        .await
        .expect("first server still serves");
    timeout(T, outputs.shutdown()).await.expect("shutdown");
    assert!(!path.exists());

    // Nor is a file that is not a socket.
    std::fs::write(&path, b"precious").expect("write");
    match Outputs::start(&cfg, CancellationToken::new()).await {
        Err(ServeError::NotASocket { .. }) => {}
        other => panic!("expected NotASocket, got {other:?}"),
    }
    assert_eq!(std::fs::read(&path).expect("still there"), b"precious");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_start_errors() {
    let mut cfg = config();
    cfg.talker = "hc".to_owned();
    assert!(matches!(
        Outputs::start(&cfg, CancellationToken::new()).await,
        Err(ServeError::Talker(_))
    ));

    let taken = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let mut cfg = config();
    cfg.nmea_tcp = Some(taken.local_addr().expect("addr"));
    match Outputs::start(&cfg, CancellationToken::new()).await {
        Err(ServeError::Bind { output, .. }) => assert_eq!(output, "output.nmea_tcp"),
        other => panic!("expected Bind, got {other:?}"),
    }

    // Nothing configured: publishing is a no-op.
    let outputs = Outputs::start(&config(), CancellationToken::new())
        .await
        .expect("start");
    outputs.publish(&report(1, Some(1.0)));
    assert_eq!(outputs.local_addrs(), LocalAddrs::default());
    timeout(T, outputs.shutdown()).await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_dropping_outputs_stops_listeners() {
    let mut cfg = config();
    cfg.nmea_tcp = loopback0();
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    let addr = outputs.local_addrs().nmea_tcp.expect("addr");
    let mut client = TcpStream::connect(addr).await.expect("connect");
    wait_stats(&outputs, "client", |s| s.clients == 1).await;
    drop(outputs);
    assert_eq!(
        read_to_close(&mut client).await,
        0,
        "client closed when outputs dropped"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nmea_is_sent_at_nmea_rate_hz_and_json_at_the_full_rate() {
    let mut cfg = config();
    cfg.nmea_tcp = loopback0();
    cfg.json_tcp = loopback0();
    cfg.nmea_rate_hz = 10.0;
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    let addrs = outputs.local_addrs().clone();
    let nmea = TcpStream::connect(addrs.nmea_tcp.expect("nmea"))
        .await
        .expect("connect");
    let json = TcpStream::connect(addrs.json_tcp.expect("json"))
        .await
        .expect("connect");
    wait_stats(&outputs, "two clients", |s| s.clients == 2).await;
    // 2 s of headings at 100 Hz of device time, then one marker line far later.
    for i in 0..200 {
        outputs.publish(&report(i, None));
    }
    outputs.publish(&report(100_000, None));
    let mut nmea = BufReader::new(nmea);
    let first = read_line(&mut nmea).await;
    assert!(
        first.starts_with("$HCHDG,0.0,"),
        "the first heading goes out at once: {first}"
    );
    // Then i = 10, 20, ... 190 (headings 1.0° ... 19.0°), then the marker (280.0°).
    let mut rest = 0;
    while !read_line(&mut nmea).await.starts_with("$HCHDG,280.0,") {
        rest += 1;
    }
    assert_eq!(
        rest, 19,
        "10 Hz of 100 Hz: 20 sentences in 2 s, then the marker"
    );
    let mut json = BufReader::new(json);
    for i in 0..201 {
        let line = read_line(&mut json).await;
        let v: serde_json::Value = serde_json::from_str(&line).expect("json");
        let want = if i < 200 { f64::from(i) * 0.01 } else { 1000.0 };
        assert_eq!(v["t"].as_f64(), Some((want * 1e6).round() / 1e6), "{line}");
    }
}

/// Log lines written while a test runs on this thread (a current-thread runtime keeps its tasks here).
#[derive(Clone, Default)]
struct Captured(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().expect("log buffer").extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[tokio::test(flavor = "current_thread")]
async fn a_udp_destination_nobody_listens_on_is_logged_once_not_per_datagram() {
    let log = Captured::default();
    let writer = log.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .finish();
    let _guard = tracing::subscriber::set_default(subscriber);
    // A port that was bound a moment ago and is closed now: every other send is refused (ICMP).
    let closed = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    let dest = closed.local_addr().expect("addr");
    drop(closed);
    let mut cfg = config();
    cfg.nmea_udp = Some(dest);
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    // 8 s of sentences at 100 Hz: what logged 800 lines before.
    for i in 0..800 {
        outputs.publish(&report(i, None));
        if i % 50 == 0 {
            tokio::task::yield_now().await;
        }
    }
    wait_stats(&outputs, "100 refused sends", |s| s.udp_errors >= 100).await;
    let text = String::from_utf8(log.0.lock().expect("log").clone()).expect("utf-8");
    let failures = text.lines().filter(|l| l.contains("send failed")).count();
    let summaries = text.lines().filter(|l| l.contains("still failing")).count();
    assert_eq!(
        (failures, summaries),
        (1, 0),
        "{} send errors: logged once, summarised after service.log_repeat_s:\n{text}",
        outputs.stats().udp_errors
    );
}

/// A reload changes the talker, the sentence set, the rate and the limits in place: the client connected
/// before it reads on, the next lines in the new form; a listener that moves is bound anew, its old address
/// closes with its clients; an address that cannot be bound changes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconfigure_keeps_a_listener_whose_address_did_not_change() {
    let mut cfg = config();
    cfg.nmea_tcp = loopback0();
    cfg.json_tcp = loopback0();
    let outputs = Outputs::start(&cfg, CancellationToken::new())
        .await
        .expect("start");
    let nmea = outputs.local_addrs().nmea_tcp.expect("nmea");
    let json = outputs.local_addrs().json_tcp.expect("json");
    let mut client = BufReader::new(TcpStream::connect(nmea).await.expect("connect"));
    let mut json_client = BufReader::new(TcpStream::connect(json).await.expect("connect"));
    wait_stats(&outputs, "2 clients", |s| s.clients == 2).await;
    outputs.publish(&report(1, Some(2.0)));
    assert!(read_line(&mut client).await.starts_with("$HCHDG,"));
    assert!(read_line(&mut client).await.starts_with("$HCHDT,"));
    read_line(&mut json_client).await;

    // Another talker, PTNTHTM on, 10 Hz, fewer clients: nothing restarted.
    let mut next = cfg.clone();
    next.talker = "II".into();
    next.nmea_ptnthtm = true;
    next.nmea_rate_hz = 10.0;
    next.max_clients = 4;
    let restarted = outputs.reconfigure(&next).await.expect("reconfigure");
    assert!(restarted.is_empty(), "{restarted:?}");
    assert_eq!(outputs.local_addrs().nmea_tcp, Some(nmea));
    // 100 reports 0.01 s apart at 10 Hz: 10 go out, in the new talker's sentences with PTNTHTM.
    for i in 100..200 {
        let mut r = report(i, Some(2.0));
        r.pitch_deg = Some(1.0);
        r.roll_deg = Some(-2.0);
        outputs.publish(&r);
    }
    let mut lines = Vec::new();
    for _ in 0..30 {
        lines.push(read_line(&mut client).await);
    }
    assert!(lines[0].starts_with("$IIHDG,"), "{lines:?}");
    assert!(lines[1].starts_with("$IIHDT,"), "{lines:?}");
    assert!(lines[2].starts_with("$PTNTHTM,"), "{lines:?}");
    assert_eq!(lines.iter().filter(|l| l.contains("HDG,")).count(), 10);
    assert_eq!(outputs.stats().clients, 2, "both clients kept");
    assert_eq!(outputs.stats().accepted, 2, "no reconnection");

    // The JSON listener moves: the NMEA client stays, the JSON client is closed, the new address serves.
    let mut moved = next.clone();
    moved.json_tcp = Some(SocketAddr::from(([127, 0, 0, 2], 0)));
    let restarted = outputs.reconfigure(&moved).await.expect("reconfigure");
    assert_eq!(restarted, vec!["output.json_tcp"]);
    read_to_close(&mut json_client).await;
    let json2 = outputs.local_addrs().json_tcp.expect("json moved");
    assert_ne!(json2, json);
    assert_eq!(outputs.local_addrs().nmea_tcp, Some(nmea));

    // An address in use: an error, and everything as it was.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let mut bad = moved.clone();
    bad.nmea_tcp = Some(taken.local_addr().expect("addr"));
    bad.talker = "GP".into();
    assert!(matches!(
        outputs.reconfigure(&bad).await,
        Err(ServeError::Bind {
            output: "output.nmea_tcp",
            ..
        })
    ));
    assert_eq!(outputs.local_addrs().nmea_tcp, Some(nmea));
    outputs.publish(&report(1000, Some(2.0)));
    assert!(
        read_line(&mut client).await.starts_with("$IIHDG,"),
        "the old talker"
    );
    assert_eq!(outputs.stats().accepted, 2);
    outputs.shutdown().await;
}
