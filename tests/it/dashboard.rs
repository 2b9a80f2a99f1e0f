//! The dashboard in a real browser: a coordinator on 127.0.0.1:0 with a finished
//! experiment (a real worker, MuJoCo and libtorch) whose second arm is named like a
//! script, loaded in headless Chromium (Debian's `chromium`, which scripts/test.sh
//! installs) through the `?token=` login; and refused without a token. Without
//! chromium the browser part is skipped, and says so, unless
//! `FLYWHEEL_REQUIRE_BROWSER` is set (CI sets it).

use std::path::Path;
use std::process::Command;

use crate::cluster::{ADMIN, WORKER, check_complete, spawn_worker, submit_spec, wait_done};
use crate::metrics::{Served, http_get};

const ARM: &str = "<script>alert(1)</script>pip";

/// Headless Chromium with the flags this machine's closed network needs and a fresh
/// profile; `None` where it is not installed. A browser that hangs is killed after
/// [`BROWSER_LIMIT`] (a bound on a hang, not a performance budget: a page load takes
/// about a second here).
fn chromium(profile: &Path, args: &[&str]) -> Option<std::process::Output> {
    let bin = ["chromium", "chromium-browser"]
        .into_iter()
        .find(|b| Command::new(b).arg("--version").output().is_ok())?;
    let mut child = Command::new(bin)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=1280,1800",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Read both pipes while waiting: a DOM larger than a pipe's buffer would otherwise
    // block the browser until it is killed.
    let drain = |pipe: Option<Box<dyn std::io::Read + Send>>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            if let Some(mut pipe) = pipe {
                std::io::Read::read_to_end(&mut pipe, &mut bytes).unwrap();
            }
            bytes
        })
    };
    let stdout = drain(child.stdout.take().map(|p| Box::new(p) as Box<dyn std::io::Read + Send>));
    let stderr = drain(child.stderr.take().map(|p| Box::new(p) as Box<dyn std::io::Read + Send>));
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > BROWSER_LIMIT {
            let _ = child.kill();
            panic!("chromium {args:?} still running after {BROWSER_LIMIT:?}");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let out = std::process::Output { status, stdout: stdout.join().unwrap(), stderr: stderr.join().unwrap() };
    assert!(out.status.success(), "chromium {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    Some(out)
}

const BROWSER_LIMIT: std::time::Duration = std::time::Duration::from_secs(300);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_shows_an_experiment_to_token_holders_only() {
    let dir = tempfile::tempdir().unwrap();
    let served = Served::start(dir.path()).await;
    let (c, addr) = (&served.c, served.http);
    let url = c.url();
    let mut w = crate::cluster::workers_client(&url, ADMIN).await;
    let hash =
        client::upload(&mut w, worker::policy::bundle(&crate::cluster::fixture()).unwrap()).await.unwrap();
    let mut spec =
        flywheel_core::spec::parse("dash.toml", &crate::cluster::spec_text(6, 3, "unused")).unwrap();
    spec.policies.insert("base".into(), flywheel_core::spec::PolicyRef::Artifact(hash));
    spec.arms[1].name = ARM.into();
    let id = submit_spec(&url, &spec).await.unwrap().experiment_id;

    // No token, a wrong one, a wrong login: 401 and nothing of the experiment.
    let page = format!("/experiments/{id}");
    let wrong = "Authorization: Bearer not-a-token-0123456789\r\n";
    for (path, headers) in [
        ("/", ""),
        (page.as_str(), ""),
        (page.as_str(), wrong),
        (&format!("{page}/fig3.svg"), ""),
        (&format!("{page}?token=not-a-token-0123456789"), ""),
        (page.as_str(), "Cookie: flywheel_session=00\r\n"),
    ] {
        let (head, body) = tokio::task::spawn_blocking({
            let (path, headers) = (path.to_owned(), headers.to_owned());
            move || http_get(addr, &path, &headers)
        })
        .await
        .unwrap();
        assert!(head.starts_with("HTTP/1.0 401") || head.starts_with("HTTP/1.1 401"), "{path}: {head}");
        assert!(!body.contains("cluster-test") && !body.contains(&id[..12]), "{path}: {body}");
    }

    let (stop, worker) = spawn_worker(&url, &dir.path().join("cache"), 2);
    assert_eq!(wait_done(&url, &id, &[&worker]).await, "done");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    worker.await.unwrap().unwrap();
    check_complete(&c.coordinator, &id, &spec).await;

    // The bearer header works too, and every answer forbids scripts.
    let bearer = format!("Authorization: Bearer {WORKER}\r\n");
    let (head, html) = tokio::task::spawn_blocking({
        let (p, b) = (page.clone(), bearer.clone());
        move || http_get(addr, &p, &b)
    })
    .await
    .unwrap();
    assert!(head.contains(" 200 "), "{head}");
    assert!(head.to_ascii_lowercase().contains("content-security-policy: default-src 'none'"), "{head}");
    assert!(
        html.contains("&lt;script&gt;alert(1)&lt;/script&gt;pip") && !html.contains("<script>"),
        "{html}"
    );
    let (head, svg) = tokio::task::spawn_blocking({
        let (p, b) = (format!("{page}/fig3.svg"), bearer.clone());
        move || http_get(addr, &p, &b)
    })
    .await
    .unwrap();
    assert!(head.to_ascii_lowercase().contains("content-type: image/svg+xml"), "{head}");
    assert!(svg.contains("<svg") && !svg.contains("<script>"), "{svg}");

    // The browser: log in with ?token=, which sets the cookie and redirects to the page.
    let login = format!("http://{addr}{page}?token={WORKER}");
    let profile = dir.path().join("chromium");
    let shot = dir.path().join("dashboard.png");
    let results = c.coordinator.results(&id).await.unwrap();
    let dom = tokio::task::spawn_blocking({
        let (login, profile, shot) = (login.clone(), profile.clone(), shot.clone());
        move || {
            let dom = chromium(&profile, &["--dump-dom", &login])?;
            chromium(&profile, &[&format!("--screenshot={}", shot.display()), &login])?;
            Some(String::from_utf8(dom.stdout).unwrap())
        }
    })
    .await
    .unwrap();
    let Some(dom) = dom else {
        assert!(
            std::env::var_os("FLYWHEEL_REQUIRE_BROWSER").is_none(),
            "FLYWHEEL_REQUIRE_BROWSER is set and chromium is not installed (Debian's chromium)"
        );
        eprintln!(
            "chromium not installed: the dashboard's browser check is skipped (scripts/test.sh installs it)"
        );
        return;
    };
    assert!(dom.contains("<h1>cluster-test"), "the page after the login redirect:\n{dom}");
    assert!(dom.contains("&lt;script&gt;alert(1)&lt;/script&gt;pip"), "the arm's name as text:\n{dom}");
    assert!(!dom.contains("<script"), "no script element:\n{dom}");
    // Each arm's progress, full.
    assert_eq!(dom.matches(r#"<progress value="6" max="6">"#).count(), 2 + 2, "arms and stages:\n{dom}");
    // The result table: its header and each arm's success cell, as the text table has them.
    let cells = flywheel_core::results::table(&results);
    for header in &cells[0] {
        assert!(dom.contains(&format!("<th>{header}</th>")), "{header:?} in:\n{dom}");
    }
    for row in &cells[1..] {
        assert!(dom.contains(&format!("<td>{}</td>", row[3])), "{:?} in:\n{dom}", row[3]);
    }
    assert!(dom.contains(&format!(r#"<img src="/experiments/{id}/fig3.svg""#)), "{dom}");
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000, "a screenshot of {} bytes", png.len());

    // The front page (a new browser process: the session cookie is gone, so it signs
    // in again): the experiment, its state, the worker, the events.
    let front = tokio::task::spawn_blocking(move || {
        chromium(&profile, &["--dump-dom", &format!("http://{addr}/?token={WORKER}")])
            .map(|o| String::from_utf8(o.stdout).unwrap())
    })
    .await
    .unwrap()
    .unwrap();
    assert!(front.contains(&format!(r#"<a href="/experiments/{id}">cluster-test</a>"#)), "{front}");
    assert!(front.contains("<td>done"), "{front}");
    assert!(front.contains("<td>test-"), "the worker:\n{front}");
    assert!(front.contains("submitted"), "the event log:\n{front}");
    served.shutdown().await;
}
