//! `harl serve` and `harl watch` as a client and a user would meet them: the real binary
//! on loopback, raw HTTP/1.1 over TCP, fixture logs.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::util::*;

/// A running `harl serve` on a free port; killed when dropped.
struct Server {
    child: Child,
    port: u16,
}

impl Server {
    fn start(extra: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_harl"))
            .args(["serve", "--listen", "127.0.0.1:0"])
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start harl serve");
        let mut err = BufReader::new(child.stderr.take().expect("stderr"));
        let mut line = String::new();
        err.read_line(&mut line).expect("first line");
        let port = line
            .split("http://127.0.0.1:")
            .nth(1)
            .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
            .and_then(|p| p.parse().ok())
            .unwrap_or_else(|| panic!("no port in {line:?}"));
        // Keep draining stderr so the server never blocks on it.
        std::thread::Builder::new()
            .name("serve-stderr".into())
            .spawn(move || {
                let mut sink = String::new();
                let _ = err.read_to_string(&mut sink);
            })
            .expect("stderr thread");
        Self { child, port }
    }

    fn connect(&self) -> TcpStream {
        let s = TcpStream::connect(("127.0.0.1", self.port)).expect("connect");
        s.set_read_timeout(Some(Duration::from_secs(120)))
            .expect("timeout");
        s
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Reads one HTTP/1.1 response: status, headers (lower-case names), body (chunked
/// decoded), and whether the body ended properly (a chunked body's last chunk).
fn response(stream: &mut TcpStream) -> (u16, Vec<(String, String)>, Vec<u8>, bool) {
    let mut r = BufReader::new(stream);
    let mut line = String::new();
    r.read_line(&mut line).expect("status line");
    let status: u16 = line
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let mut headers = Vec::new();
    loop {
        line.clear();
        r.read_line(&mut line).expect("header");
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
        }
    }
    let get = |name: &str| headers.iter().find(|h| h.0 == name).map(|h| h.1.clone());
    let mut body = Vec::new();
    let mut complete = true;
    if let Some(n) = get("content-length").and_then(|v| v.parse::<usize>().ok()) {
        body.resize(n, 0);
        complete = r.read_exact(&mut body).is_ok();
    } else if get("transfer-encoding").is_some_and(|v| v.contains("chunked")) {
        complete = false;
        loop {
            line.clear();
            if r.read_line(&mut line).unwrap_or(0) == 0 {
                break;
            }
            let Ok(n) = usize::from_str_radix(line.trim(), 16) else {
                break;
            };
            if n == 0 {
                complete = true;
                break;
            }
            let mut piece = vec![0; n + 2];
            if r.read_exact(&mut piece).is_err() {
                break;
            }
            body.extend_from_slice(&piece[..n]);
        }
    }
    (status, headers, body, complete)
}

fn request_head(path: &str) -> String {
    format!(
        "POST {path} HTTP/1.1\r\nHost: localhost\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
    )
}

fn chunk(stream: &mut TcpStream, data: &[u8]) {
    write!(stream, "{:x}\r\n", data.len()).expect("chunk size");
    stream.write_all(data).expect("chunk");
    stream.write_all(b"\r\n").expect("chunk end");
}

fn end(stream: &mut TcpStream) {
    stream.write_all(b"0\r\n\r\n").expect("last chunk");
}

/// POSTs `body` in one go; the response.
fn post(server: &Server, path: &str, body: &[u8]) -> (u16, Vec<(String, String)>, Vec<u8>, bool) {
    let mut s = server.connect();
    s.write_all(request_head(path).as_bytes()).expect("head");
    for piece in body.chunks(64 << 10) {
        chunk(&mut s, piece);
    }
    end(&mut s);
    response(&mut s)
}

/// Starts a POST and sends the first half of `log`: the request holds a slot, its
/// upload unfinished.
fn half_sent(server: &Server, log: &[u8]) -> TcpStream {
    let mut s = server.connect();
    s.write_all(request_head("/v1/label").as_bytes()).unwrap();
    chunk(&mut s, &log[..log.len() / 2]);
    std::thread::sleep(Duration::from_millis(300));
    s
}

/// Sends the rest of a [`half_sent`] upload; the response.
fn finish(mut s: TcpStream, log: &[u8]) -> (u16, Vec<(String, String)>, Vec<u8>, bool) {
    chunk(&mut s, &log[log.len() / 2..]);
    end(&mut s);
    response(&mut s)
}

fn get(server: &Server, path: &str) -> (u16, String) {
    let mut s = server.connect();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )
    .expect("get");
    let (status, _, body, _) = response(&mut s);
    (status, String::from_utf8_lossy(&body).into_owned())
}

fn label_messages(bytes: &[u8]) -> Vec<(u64, Vec<u8>)> {
    let mut v: Vec<(u64, Vec<u8>)> = mcap::MessageStream::new(bytes)
        .expect("mcap")
        .map(|m| m.expect("message"))
        .filter(|m| m.channel.topic == "/harl/reward")
        .map(|m| (m.log_time, m.data.into_owned()))
        .collect();
    v.sort();
    v
}

fn labelled_on_disk(input: &Path, dir: &Path) -> Vec<(u64, Vec<u8>)> {
    let out = dir.join("disk.mcap");
    label_ok(input.to_str().unwrap(), out.to_str().unwrap(), &["--quiet"]);
    label_messages(&std::fs::read(out).unwrap())
}

#[test]
fn a_log_comes_back_labelled_as_harl_label_labels_it() {
    let dir = scratch("serve-label");
    let server = Server::start(&[]);
    let input = fixture("crossing.mcap");
    let (status, headers, body, complete) =
        post(&server, "/v1/label", &std::fs::read(&input).unwrap());
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    assert!(complete);
    assert!(
        headers
            .iter()
            .any(|h| h.0 == "content-type" && h.1 == "application/x-mcap")
    );
    let served = label_messages(&body);
    assert_eq!(served.len(), 80);
    assert_eq!(served, labelled_on_disk(&input, &dir));
    // Sidecar with overlays: only harl's channels, a message of each per frame.
    let (status, _, side, _) = post(
        &server,
        "/v1/label?sidecar=true&annotate=true",
        &std::fs::read(&input).unwrap(),
    );
    assert_eq!(status, 200);
    let mut topics: std::collections::BTreeMap<String, usize> = Default::default();
    for m in mcap::MessageStream::new(&side).unwrap() {
        *topics.entry(m.unwrap().channel.topic.clone()).or_default() += 1;
    }
    assert_eq!(
        topics.into_iter().collect::<Vec<_>>(),
        vec![
            ("/harl/annotations".to_string(), 80),
            ("/harl/reward".to_string(), 80)
        ]
    );

    let (s, text) = get(&server, "/metrics");
    assert_eq!(s, 200);
    assert!(text.contains("harl_frames_labelled_total 160"), "{text}");
    assert!(
        text.contains("harl_requests_total{status=\"200\"} 2"),
        "{text}"
    );
    assert!(
        text.contains("harl_request_duration_seconds_count 2"),
        "{text}"
    );
    assert_eq!(get(&server, "/healthz").0, 200);
    let (s, ready) = get(&server, "/readyz");
    assert_eq!((s, ready.trim()), (200, "ready: ground-truth maps"));
    let (s, config) = get(&server, "/v1/config");
    assert_eq!(s, 200);
    assert!(config.contains("copy_chunks = true"), "{config}");
}

#[test]
fn a_bad_log_gets_422_with_the_reason_in_one_line() {
    let server = Server::start(&[]);
    let (status, _, body, _) = post(
        &server,
        "/v1/label?name=junk.mcap",
        b"this is not an MCAP log at all",
    );
    let text = String::from_utf8_lossy(&body);
    assert_eq!(status, 422, "{text}");
    assert_eq!(text.trim_end().lines().count(), 1, "{text}");
    assert!(
        text.contains("junk.mcap") && text.contains("not an MCAP log"),
        "{text}"
    );
    // A log without the speed channel: found at the end, still before the answer.
    let input = fixture("bad/no_speed.mcap");
    if input.exists() {
        let (status, _, body, _) = post(&server, "/v1/label", &std::fs::read(&input).unwrap());
        assert_eq!(status, 422, "{}", String::from_utf8_lossy(&body));
        assert!(String::from_utf8_lossy(&body).contains("missing channel"));
    }
    let (_, metrics) = get(&server, "/metrics");
    assert!(
        metrics.contains("harl_errors_total{kind=\"bad_input\"}"),
        "{metrics}"
    );
}

#[test]
fn past_the_limit_and_the_queue_requests_get_503_at_once() {
    let server = Server::start(&["--max-concurrent", "1", "--queue", "1"]);
    let log = std::fs::read(fixture("crossing.mcap")).unwrap();
    // The first request holds the only slot: its upload is left unfinished.
    let first = half_sent(&server, &log);
    // The second waits for the slot (the queue holds one)...
    let port = server.port;
    let second_log = log.clone();
    let second = std::thread::Builder::new()
        .name("second".into())
        .spawn(move || {
            let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
            s.write_all(request_head("/v1/label").as_bytes()).unwrap();
            for piece in second_log.chunks(64 << 10) {
                chunk(&mut s, piece);
            }
            end(&mut s);
            response(&mut s)
        })
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    // ...and the third finds both taken: 503 at once, not after a wait.
    let started = Instant::now();
    let (status, headers, body, _) = post(&server, "/v1/label", &log);
    assert_eq!(status, 503, "{}", String::from_utf8_lossy(&body));
    assert!(started.elapsed() < Duration::from_secs(5), "503 at once");
    assert!(headers.iter().any(|h| h.0 == "retry-after"), "{headers:?}");
    let (status, _, body, _) = finish(first, &log);
    assert_eq!(status, 200);
    assert_eq!(label_messages(&body).len(), 80);
    let (status, _, body, _) = second.join().unwrap();
    assert_eq!(status, 200, "the queued request ran once the slot was free");
    assert_eq!(label_messages(&body).len(), 80);
    let (_, metrics) = get(&server, "/metrics");
    assert!(
        metrics.contains("harl_requests_total{status=\"503\"} 1"),
        "{metrics}"
    );
    assert!(
        metrics.contains("harl_requests_total{status=\"200\"} 2"),
        "{metrics}"
    );
}

#[test]
fn the_answer_begins_before_the_upload_ends() {
    let dir = scratch("serve-stream");
    let input = dir.join("long.mcap");
    run_ok(&["synth", "-o", input.to_str().unwrap(), "--frames", "3000"]);
    let log = std::fs::read(&input).unwrap();
    let server = Server::start(&[]);
    let mut s = server.connect();
    s.write_all(request_head("/v1/label").as_bytes()).unwrap();
    let cut = log.len() * 9 / 10;
    chunk(&mut s, &log[..cut]);
    // The last tenth is held back until the answer has begun.
    let mut reader = s.try_clone().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let reading = std::thread::Builder::new()
        .name("answer".into())
        .spawn(move || {
            let mut first = [0u8; 1];
            let mut head = Vec::new();
            while !head.ends_with(b"\r\n\r\n") {
                reader.read_exact(&mut first).expect("answer");
                head.push(first[0]);
            }
            tx.send(String::from_utf8_lossy(&head).into_owned())
                .unwrap();
            let mut rest = Vec::new();
            let _ = reader.read_to_end(&mut rest);
            rest
        })
        .expect("reader thread");
    let head = rx
        .recv_timeout(Duration::from_secs(120))
        .expect("the answer began before the upload ended");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(
        head.to_ascii_lowercase()
            .contains("transfer-encoding: chunked"),
        "{head}"
    );
    chunk(&mut s, &log[cut..]);
    end(&mut s);
    let rest = reading.join().unwrap();
    // De-chunk the rest and compare the labels with harl label's.
    let mut body = Vec::new();
    let mut r = &rest[..];
    loop {
        let nl = r
            .windows(2)
            .position(|w| w == b"\r\n")
            .expect("chunk size line");
        let n = usize::from_str_radix(std::str::from_utf8(&r[..nl]).unwrap().trim(), 16).unwrap();
        r = &r[nl + 2..];
        if n == 0 {
            break;
        }
        body.extend_from_slice(&r[..n]);
        r = &r[n + 2..];
    }
    assert_eq!(label_messages(&body), labelled_on_disk(&input, &dir));
}

#[test]
fn sigterm_lets_in_flight_requests_finish() {
    let server = Server::start(&["--drain-timeout-s", "60"]);
    let log = std::fs::read(fixture("crossing.mcap")).unwrap();
    let s = half_sent(&server, &log);
    let pid = server.child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        TcpStream::connect(("127.0.0.1", server.port)).is_err(),
        "no new connections while draining"
    );
    let (status, _, body, complete) = finish(s, &log);
    assert_eq!(status, 200);
    assert!(complete);
    assert_eq!(label_messages(&body).len(), 80);
    let mut server = server;
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(code) = server.child.try_wait().unwrap() {
            assert!(code.success(), "exit {code:?}");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the server did not exit after draining"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn the_watcher_labels_each_recording_once_across_restarts() {
    let dir = scratch("watch");
    let (src, dst) = (dir.join("in"), dir.join("out"));
    std::fs::create_dir_all(src.join("day1")).unwrap();
    std::fs::copy(fixture("crossing.mcap"), src.join("day1/a.mcap")).unwrap();
    std::fs::copy(fixture("sim_low_full.mcap"), src.join("b.mcap")).unwrap();
    std::fs::write(src.join("notes.txt"), "not a log").unwrap();
    let watch = |extra: &[&str]| {
        let mut args = vec![
            "watch",
            src.to_str().unwrap(),
            dst.to_str().unwrap(),
            "--once",
            "--interval",
            "0.2",
        ];
        args.extend_from_slice(extra);
        let out = run_ok(&args);
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("JSON line"))
            .collect::<Vec<_>>()
    };
    let first = watch(&[]);
    assert_eq!(first.len(), 2, "{first:?}");
    assert!(first.iter().all(|v| v["status"] == "labelled"), "{first:?}");
    let a_out = dst.join("day1/a.labelled.mcap");
    assert!(a_out.exists() && dst.join("b.labelled.mcap").exists());
    assert_eq!(
        label_messages(&std::fs::read(&a_out).unwrap()),
        labelled_on_disk(&fixture("crossing.mcap"), &dir)
    );
    let before = std::fs::metadata(&a_out).unwrap().modified().unwrap();
    // A restarted watcher finds the work done.
    let second = watch(&[]);
    assert_eq!(second.len(), 2, "{second:?}");
    assert!(
        second.iter().all(|v| v["status"] == "skipped"),
        "{second:?}"
    );
    assert_eq!(
        std::fs::metadata(&a_out).unwrap().modified().unwrap(),
        before
    );
    // Another configuration is other work.
    let config = dir.join("c.toml");
    std::fs::write(&config, "[reward]\nzeta = 2.0\n").unwrap();
    let third = watch(&["--config", config.to_str().unwrap()]);
    assert!(third.iter().all(|v| v["status"] == "labelled"), "{third:?}");
}

#[test]
fn the_watcher_waits_for_a_recording_to_stop_growing() {
    let dir = scratch("watch-growing");
    let (src, dst) = (dir.join("in"), dir.join("out"));
    std::fs::create_dir_all(&src).unwrap();
    let full = std::fs::read(fixture("crossing.mcap")).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_harl"))
        .args([
            "watch",
            src.to_str().unwrap(),
            dst.to_str().unwrap(),
            "--interval",
            "0.5",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start harl watch");
    // The recording arrives in pieces, far faster than the watcher lists: it must not
    // be taken (half a log would fail or give fewer labels) until the last piece.
    let path = src.join("growing.mcap");
    let mut f = std::fs::File::create(&path).unwrap();
    for piece in full.chunks(full.len() / 20 + 1) {
        f.write_all(piece).unwrap();
        f.flush().unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(f);
    let out = dst.join("growing.labelled.mcap");
    let deadline = Instant::now() + Duration::from_secs(60);
    while !out.exists() {
        assert!(
            Instant::now() < deadline,
            "the watcher never labelled the recording"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(1500));
    let _ = child.kill();
    let mut stdout = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    let _ = child.wait();
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect();
    assert_eq!(lines.len(), 1, "{stdout}");
    assert_eq!(lines[0]["status"], "labelled", "{stdout}");
    assert_eq!(lines[0]["labelled"], 80, "{stdout}");
    assert_eq!(
        label_messages(&std::fs::read(&out).unwrap()),
        labelled_on_disk(&fixture("crossing.mcap"), &dir)
    );
}

#[test]
fn a_failure_after_the_answer_began_cuts_it_before_the_footer() {
    let dir = scratch("serve-cut");
    let input = dir.join("long.mcap");
    run_ok(&["synth", "-o", input.to_str().unwrap(), "--frames", "3000"]);
    let log = std::fs::read(&input).unwrap();
    let server = Server::start(&[]);
    // The upload ends in the middle of a record: a truncated log, found out only once
    // the first megabyte of the answer has gone.
    let (status, _, body, complete) = post(&server, "/v1/label", &log[..log.len() * 7 / 10]);
    assert_eq!(status, 200);
    assert!(body.len() > 1 << 20, "{} bytes", body.len());
    assert!(!complete, "the chunked answer must not end normally");
    assert!(!body.ends_with(b"\x89MCAP0\r\n"), "no MCAP footer");
    assert!(mcap::Summary::read(&body).map_or(true, |s| s.is_none()));
    let (_, metrics) = get(&server, "/metrics");
    assert!(
        metrics.contains("harl_errors_total{kind=\"bad_input\"} 1"),
        "{metrics}"
    );
    // `harl label - -o -` leaves the same: no footer on stdout after a failure.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_harl"))
        .args(["label", "-", "-o", "-"])
        .stdin(
            std::fs::File::open(&input)
                .map(|_| {
                    let cut = dir.join("cut.mcap");
                    std::fs::write(&cut, &log[..log.len() * 7 / 10]).unwrap();
                    std::fs::File::open(cut).unwrap()
                })
                .unwrap(),
        )
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3));
    assert!(!out.stdout.ends_with(b"\x89MCAP0\r\n"));
}

#[test]
fn by_default_nothing_waits_past_the_limit() {
    let server = Server::start(&["--max-concurrent", "1"]);
    let log = std::fs::read(fixture("crossing.mcap")).unwrap();
    let first = half_sent(&server, &log);
    let started = Instant::now();
    let (status, headers, _, _) = post(&server, "/v1/label", &log);
    assert_eq!(status, 503);
    assert!(started.elapsed() < Duration::from_secs(5));
    assert!(
        headers.iter().any(|h| h.0 == "retry-after" && h.1 == "1"),
        "{headers:?}"
    );
    assert_eq!(finish(first, &log).0, 200);
}
