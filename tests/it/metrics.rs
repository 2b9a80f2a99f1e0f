//! The coordinator's `/metrics` during and after a real run (a coordinator on
//! 127.0.0.1:0, a real worker with MuJoCo and libtorch): the counters agree with the
//! database, and `promtool check metrics` (Debian's prometheus package) accepts the
//! exposition where it is installed.

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::time::Duration;

use coordinator::server::{Config, bind};
use tokio::sync::oneshot;

use crate::cluster::{Running, check_complete, spawn_worker, start_config, submit, test_tokens, wait_done};

/// `GET /metrics` over plain HTTP/1.0 (the body, once the server closes), asking for
/// OpenMetrics as Prometheus does.
fn scrape(addr: SocketAddr) -> String {
    get(addr, "application/openmetrics-text", "content-type: application/openmetrics-text")
}

/// The classic text format, as `promtool` and older scrapers read it.
fn scrape_classic(addr: SocketAddr) -> String {
    get(addr, "text/plain", "content-type: text/plain; version=0.0.4")
}

fn get(addr: SocketAddr, accept: &str, content_type: &str) -> String {
    let (head, body) = http_get(addr, "/metrics", &format!("Accept: {accept}\r\n"));
    assert!(head.starts_with("HTTP/1.0 200") || head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(head.to_ascii_lowercase().contains(content_type), "{head}");
    body
}

/// `GET path` over plain HTTP/1.0 with `headers` (each ending in CRLF): the head and
/// the body, once the server closes.
pub(crate) fn http_get(addr: SocketAddr, path: &str, headers: &str) -> (String, String) {
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream.write_all(format!("GET {path} HTTP/1.0\r\nHost: localhost\r\n{headers}\r\n").as_bytes()).unwrap();
    let mut reply = String::new();
    stream.read_to_string(&mut reply).unwrap();
    let (head, body) = reply.split_once("\r\n\r\n").unwrap();
    (head.to_owned(), body.to_owned())
}

/// A coordinator counting metrics on 127.0.0.1:0 (10 s leases) with its `--http`
/// server (metrics and dashboard) on another port.
pub(crate) struct Served {
    pub(crate) c: Running,
    pub(crate) http: SocketAddr,
    stop: oneshot::Sender<()>,
    server: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl Served {
    pub(crate) async fn start(dir: &std::path::Path) -> Served {
        let mut config = Config::new(&dir.join("db/flywheel.db"), test_tokens());
        config.lease_ttl = Duration::from_secs(10);
        config.heartbeat = Duration::from_secs(2);
        config.metrics = true;
        let c = start_config(config).await;
        let (listener, http) = bind("127.0.0.1:0").await.unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let server = tokio::spawn(c.coordinator.clone().serve_http(listener, async {
            let _ = stopped.await;
        }));
        Served { c, http, stop, server }
    }

    pub(crate) async fn shutdown(self) {
        let _ = self.stop.send(());
        self.server.await.unwrap().unwrap();
        self.c.shutdown().await;
    }
}

/// The value of the sample `name` (with its labels, as written) in `text`, if any.
fn find(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' ')))
        .map(|v| v.parse().unwrap())
}

#[track_caller]
fn sample(text: &str, name: &str) -> f64 {
    find(text, name).unwrap_or_else(|| panic!("no {name} in:\n{text}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_what_the_database_holds() {
    let dir = tempfile::tempdir().unwrap();
    let served = Served::start(dir.path()).await;
    let (c, addr) = (&served.c, served.http);
    let (id, spec) = submit(&c.url(), 8, 2).await;
    let before = tokio::task::spawn_blocking(move || scrape(addr)).await.unwrap();
    assert_eq!(
        sample(&before, &format!("flywheel_queued_jobs{{experiment=\"{}\",kind=\"eval\"}}", &id[..12])),
        8.0
    );
    assert!(
        before.lines().any(|l| l.starts_with("flywheel_artifact_bytes_total{direction=\"in\"} ")),
        "{before}"
    );

    let (stop, worker) = spawn_worker(&c.url(), &dir.path().join("cache"), 2);
    assert_eq!(wait_done(&c.url(), &id, &[&worker]).await, "done");
    let during = tokio::task::spawn_blocking(move || scrape(addr)).await.unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    worker.await.unwrap().unwrap();
    check_complete(&c.coordinator, &id, &spec).await;

    let episodes = c.coordinator.db().episodes(&id).await.unwrap();
    let successes = episodes.iter().filter(|e| e.metrics.success).count() as f64;
    let text = tokio::task::spawn_blocking(move || scrape(addr)).await.unwrap();
    let recorded: f64 = text
        .lines()
        .filter(|l| l.starts_with("flywheel_episodes_total{"))
        .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap())
        .sum();
    assert_eq!(recorded, episodes.len() as f64, "{text}");
    assert_eq!(sample(&text, "flywheel_reports_total{outcome=\"recorded\"}"), episodes.len() as f64);
    assert_eq!(sample(&text, "flywheel_report_commit_seconds_count"), episodes.len() as f64);
    // A label set appears once it is counted: none for no successes.
    assert_eq!(
        find(&text, "flywheel_episodes_total{success=\"true\",end=\"success\"}").unwrap_or(0.0),
        successes
    );
    let jobs = c.coordinator.db().jobs(&id).await.unwrap();
    assert!(sample(&text, "flywheel_leases_total") >= jobs.len() as f64, "{text}");
    assert!(
        sample(&text, "flywheel_artifact_bytes_total{direction=\"out\"}") > 0.0,
        "the worker fetched the policy"
    );
    assert!(!text.contains("flywheel_queued_jobs{"), "nothing is queued after the end:\n{text}");
    assert!(sample(&during, "flywheel_workers") >= 1.0, "{during}");
    assert!(sample(&during, "flywheel_worker_slots") >= 2.0, "{during}");

    // Prometheus's own parser and lint, where Debian's prometheus package is installed
    // (CI installs it), on the classic format (promtool reads no OpenMetrics).
    let classic = tokio::task::spawn_blocking(move || scrape_classic(addr)).await.unwrap();
    assert!(classic.contains("flywheel_leases_total ") && !classic.contains("# EOF"), "{classic}");
    match std::process::Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
    {
        Ok(mut promtool) => {
            promtool.stdin.take().unwrap().write_all(classic.as_bytes()).unwrap();
            let out = promtool.wait_with_output().unwrap();
            assert!(
                out.status.success(),
                "promtool check metrics:\n{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Err(e) => {
            eprintln!("promtool not run ({e}): install Debian's prometheus package to check the exposition")
        }
    }
    served.shutdown().await;
}
