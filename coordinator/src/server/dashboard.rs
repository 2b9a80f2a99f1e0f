//! The dashboard: read-only HTML pages on the `--http` server, rendered on the server
//! (maud, which escapes every spliced value) with the report crate's SVG figures, and
//! no JavaScript. Pages refresh themselves every [`REFRESH_S`] seconds.
//!
//! - `/`: the experiments with their state and progress, the workers (slots,
//!   capabilities, current jobs, last heartbeat) and the event log;
//! - `/experiments/{id}`: one experiment's stages and arms with progress bars, what a
//!   queued stage waits for, the live result table (with the anytime rule's state),
//!   Figs. 3 and 5 and its events;
//! - `/experiments/{id}/fig3.svg` and `fig5.svg`: the figures.
//!
//! Access needs an admin or worker token: `Authorization: Bearer TOKEN`, or `?token=`
//! on any page, which opens a session (a random id in a cookie, never the token nor
//! anything derived from it, valid for [`SESSION_S`] and forgotten when the
//! coordinator restarts) and redirects to the page without the token. Without either
//! every page answers 401 and shows nothing. Every answer forbids scripts
//! (`Content-Security-Policy`), so an SVG opened on its own cannot run one either.

use flywheel_core::bundle::short;
use std::collections::HashMap;

use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};
use flywheel_core::published::utc;
use flywheel_core::results;
use maud::{DOCTYPE, Markup, html};
use proto::v1 as pb;

use super::Coordinator;

/// Seconds between a page's refreshes.
pub const REFRESH_S: u32 = 2;

/// The cookie that holds a session's id.
const COOKIE: &str = "flywheel_session";

/// How long a session lasts.
pub const SESSION_S: u64 = 12 * 3600;

/// Sessions open at once; signing in past it ends the oldest.
const MAX_SESSIONS: usize = 4096;

/// The dashboard's sessions: random ids and when each expires (lease-clock ms).
#[derive(Debug, Default)]
pub(super) struct Sessions(std::sync::Mutex<HashMap<String, u64>>);

impl Sessions {
    /// A new session from `now_ms`; its id.
    fn open(&self, now_ms: u64) -> std::io::Result<String> {
        let id = super::random_hex(32)?;
        let mut sessions = self.0.lock().expect("sessions lock");
        sessions.retain(|_, expires| *expires > now_ms);
        if sessions.len() >= MAX_SESSIONS
            && let Some(oldest) = sessions.iter().min_by_key(|(_, e)| **e).map(|(id, _)| id.clone())
        {
            sessions.remove(&oldest);
        }
        sessions.insert(id.clone(), now_ms + SESSION_S * 1000);
        Ok(id)
    }

    fn valid(&self, id: &str, now_ms: u64) -> bool {
        self.0.lock().expect("sessions lock").get(id).is_some_and(|expires| *expires > now_ms)
    }
}

/// Events shown on a page (the newest).
const EVENTS_SHOWN: usize = 50;

/// Silent workers stay listed (as silent) this long after they were last heard from.
const SILENT_SHOWN_MS: u64 = 10 * 60 * 1000;

/// The pages, each behind [`admit`].
pub(super) fn routes(coordinator: Coordinator) -> axum::Router<Coordinator> {
    axum::Router::new()
        .route("/", axum::routing::get(front))
        .route("/experiments/{id}", axum::routing::get(experiment))
        .route("/experiments/{id}/{figure}", axum::routing::get(figure))
        .route_layer(axum::middleware::from_fn_with_state(coordinator, admit))
}

/// Lets a request through to its page only with a token that may read.
async fn admit(
    State(c): State<Coordinator>,
    Query(params): Query<HashMap<String, String>>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    match admitted(&c, request.headers(), request.uri(), &params) {
        Ok(()) => next.run(request).await,
        Err(answer) => answer,
    }
}

/// Whether the request may see the dashboard; `Err` is the answer instead (401, or
/// the redirect of a `?token=` login).
fn admitted(
    c: &Coordinator,
    headers: &HeaderMap,
    uri: &Uri,
    params: &HashMap<String, String>,
) -> Result<(), Response> {
    let now = super::now_ms(&c.inner);
    if let Some(token) = params.get("token") {
        if !c.may_read(token) {
            return Err(refused("unknown token"));
        }
        let session = c.inner.sessions.open(now).map_err(|e| failure(super::internal(e)))?;
        let cookie = format!("{COOKIE}={session}; HttpOnly; SameSite=Lax; Path=/; Max-Age={SESSION_S}");
        let mut answer = secured(StatusCode::SEE_OTHER, "text/plain; charset=utf-8", "signed in".into());
        let headers = answer.headers_mut();
        headers.insert(header::LOCATION, back_to(uri));
        headers.insert(header::SET_COOKIE, HeaderValue::from_str(&cookie).expect("hex is a header value"));
        return Err(answer);
    }
    if let Some(token) = bearer(headers) {
        return if c.may_read(token) { Ok(()) } else { Err(refused("unknown token")) };
    }
    let cookie = headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|kv| kv.trim().strip_prefix(COOKIE)?.strip_prefix('='));
    match cookie {
        Some(session) if c.inner.sessions.valid(session, now) => Ok(()),
        Some(_) => Err(refused("the session has expired (or the coordinator restarted)")),
        None => Err(refused("a token is needed")),
    }
}

/// Where a `?token=` sign-in sends the browser: the same page without the token, as a
/// path on this server (a path the header cannot carry, or one a browser would read
/// as another host's, `//host`, goes to `/`).
fn back_to(uri: &Uri) -> HeaderValue {
    let path = uri.path();
    let local = path.starts_with('/') && !path.starts_with("//") && !path.starts_with("/\\");
    local.then(|| HeaderValue::from_str(path).ok()).flatten().unwrap_or(HeaderValue::from_static("/"))
}

/// The token of an `Authorization: Bearer TOKEN` header.
fn bearer(headers: &HeaderMap) -> Option<&str> {
    headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(super::auth::bearer)
}

/// 401, saying how to sign in and nothing else.
fn refused(why: &str) -> Response {
    let body = format!(
        "401 unauthorized: {why}: open this page with ?token=TOKEN (an admin or worker token) once, \
         or send Authorization: Bearer TOKEN\n"
    );
    secured(StatusCode::UNAUTHORIZED, "text/plain; charset=utf-8", body)
}

/// An answer with the headers every dashboard answer carries: no scripts, no frames,
/// no guessing of types, not cached.
fn secured(status: StatusCode, kind: &'static str, body: String) -> Response {
    let mut answer = (status, body).into_response();
    let headers = answer.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(kind));
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'none'; img-src 'self'; style-src 'unsafe-inline'; frame-ancestors 'none'",
        ),
    );
    headers.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    answer
}

fn page(title: &str, body: &Markup) -> Response {
    let markup = html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                meta http-equiv="refresh" content=(REFRESH_S);
                title { (title) " - flywheel" }
                style { (STYLE) }
            }
            body {
                nav { a href="/" { "flywheel" } " " span.muted { "refreshes every " (REFRESH_S) " s" } }
                (body)
            }
        }
    };
    secured(StatusCode::OK, "text/html; charset=utf-8", markup.into_string())
}

/// The error page of a failed call.
fn failure(status: impl Into<tonic::Status>) -> Response {
    let status: tonic::Status = status.into();
    let code = match status.code() {
        tonic::Code::NotFound => StatusCode::NOT_FOUND,
        tonic::Code::InvalidArgument => StatusCode::BAD_REQUEST,
        _ => StatusCode::INTERNAL_SERVER_ERROR,
    };
    let markup = html! { (DOCTYPE) html { body { p { (status.message()) } } } };
    secured(code, "text/html; charset=utf-8", markup.into_string())
}

const STYLE: &str = "body{font-family:sans-serif;margin:1.5em;color:#222}\
    table{border-collapse:collapse;margin:.5em 0 1.5em}\
    td,th{border-bottom:1px solid #ddd;padding:.2em .6em;text-align:left;font-size:.9em}\
    th{background:#f4f4f4}.muted{color:#888}.bad{color:#b00}.wait{color:#a60}\
    progress{width:10em}img{max-width:48em;display:block;margin:.5em 0}";

/// A handler's answer: its page, or the error page (`failure`) in its place.
type Answer = Result<Response, Response>;

async fn front(State(c): State<Coordinator>) -> Answer {
    let mut experiments = c.statuses().await.map_err(failure)?;
    experiments.reverse();
    let workers = c.worker_views().await.map_err(failure)?;
    let events = c.inner.db.events_matching("", EVENTS_SHOWN).await.map_err(failure)?;
    Ok(page(
        "experiments",
        &html! {
            h1 { "Experiments" }
            @if experiments.is_empty() { p.muted { "none submitted yet" } }
            @else {
                table {
                    tr { th { "name" } th { "id" } th { "state" } th { "episodes" } th {} th { "episodes/s" } }
                    @for s in &experiments {
                        @let e = s.experiment.clone().unwrap_or_default();
                        tr {
                            td { a href={ "/experiments/" (e.experiment_id) } { (e.name) } }
                            td.muted { (short(&e.experiment_id)) }
                            td { (e.state) @if !e.error.is_empty() { " " span.bad { (e.error) } } }
                            (progress_cells(e.trials_done, e.trials_total))
                            td { (format!("{:.1}", s.episodes_per_second)) }
                        }
                    }
                }
            }
            h2 { "Workers" }
            (workers_table(&workers))
            h2 { "Events" }
            (events_table(&events))
        },
    ))
}

async fn experiment(State(c): State<Coordinator>, Path(id): Path<String>) -> Answer {
    let status = c.status_of(&id).await.map_err(failure)?;
    let e = status.experiment.clone().unwrap_or_default();
    // A running experiment's results can still be refused (nothing recorded yet);
    // the page then says why instead of a table.
    let results = c.results(&e.experiment_id).await;
    let events = c.inner.db.events_matching(&e.experiment_id, EVENTS_SHOWN).await.map_err(failure)?;
    let rounds = results.as_ref().is_ok_and(|r| flywheel_report::ExperimentFigures::of(r).has_rounds());
    Ok(page(
        &e.name,
        &html! {
            h1 { (e.name) " " span.muted { (short(&e.experiment_id)) } }
            p {
                (e.state) ": " (e.trials_done) "/" (e.trials_total) " episodes " (bar(e.trials_done, e.trials_total))
                " " (format!("{:.1}", status.episodes_per_second)) " episodes/s, "
                (status.workers) " workers leasing"
            }
            @if !e.error.is_empty() { p.bad { (e.error) } }
            h2 { "Arms" }
            (arms_table(&status.arms))
            h2 { "Stages" }
            (stages_table(&status.stages))
            h2 { "Results" }
            @match &results {
                Ok(r) => {
                    p { (results::intervals_text(r)) }
                    (cells_table(&results::table(r)))
                    @if let Some(line) = results::saving_line(r) { p { (line) } }
                    @if r.rows.iter().any(|row| row.summary.episodes > 0) {
                        img src={ "/experiments/" (e.experiment_id) "/fig3.svg" } alt="Fig. 3: success per arm";
                        @if rounds {
                            img src={ "/experiments/" (e.experiment_id) "/fig5.svg" }
                                alt="Fig. 5: success across improvement rounds";
                        }
                    }
                }
                Err(why) => p.muted { (why.message()) }
            }
            h2 { "Events" }
            (events_table(&events))
        },
    ))
}

async fn figure(State(c): State<Coordinator>, Path((id, figure)): Path<(String, String)>) -> Answer {
    let results = c.results(&id).await.map_err(failure)?;
    let figures = flywheel_report::ExperimentFigures::of(&results);
    let svg = match figure.as_str() {
        "fig3.svg" => figures.success_svg(),
        "fig5.svg" => figures.rounds_svg(),
        other => {
            return Err(failure(tonic::Status::not_found(format!(
                "no figure {other:?}: fig3.svg or fig5.svg"
            ))));
        }
    };
    let svg = svg.map_err(|e| failure(tonic::Status::not_found(e.to_string())))?;
    Ok(secured(StatusCode::OK, "image/svg+xml", svg))
}

/// A progress bar and its percentage.
fn bar(done: u64, total: u64) -> Markup {
    html! {
        progress value=(done) max=(total.max(1)) {}
        " " span.muted { (format!("{:.0}%", 100.0 * done as f64 / total.max(1) as f64)) }
    }
}

/// Two cells: `done/total`, and its bar.
fn progress_cells(done: u64, total: u64) -> Markup {
    html! { td { (done) "/" (total) } td { (bar(done, total)) } }
}

fn arms_table(arms: &[pb::ArmProgress]) -> Markup {
    html! {
        table {
            tr { th { "arm" } th { "round" } th { "trials" } th {} th { "success" } th { "stopped" } }
            @for a in arms {
                tr {
                    td { (a.name) }
                    td { (a.round) }
                    (progress_cells(a.done, a.total))
                    td {
                        @if a.done > 0 { (format!("{:.1}%", 100.0 * a.successes as f64 / a.done as f64)) }
                        " (" (a.successes) ")"
                    }
                    td { (a.stopped) }
                }
            }
        }
    }
}

/// The stages as the page lists them: the demonstrations' parts (40 in the
/// quickstart) as one row, the others as they are.
fn listed(stages: &[pb::StageProgress]) -> Vec<pb::StageProgress> {
    let demos: Vec<&pb::StageProgress> = stages.iter().filter(|s| s.kind == "demos").collect();
    let mut rows = Vec::new();
    if demos.len() > 1 {
        let all = |state: &str| demos.iter().all(|s| s.state == state);
        let any = |state: &str| demos.iter().any(|s| s.state == state);
        let state = if any("failed") {
            "failed"
        } else if all("done") {
            "done"
        } else if any("running") || any("done") {
            "running"
        } else {
            demos[0].state.as_str()
        };
        let first = |f: fn(&pb::StageProgress) -> &String| {
            demos.iter().map(|s| f(s)).find(|t| !t.is_empty()).cloned().unwrap_or_default()
        };
        rows.push(pb::StageProgress {
            name: format!("demos ({} parts)", demos.len()),
            state: state.to_owned(),
            done: demos.iter().map(|s| s.done).sum(),
            total: demos.iter().map(|s| s.total).sum(),
            successes: demos.iter().map(|s| s.successes).sum(),
            error: first(|s| &s.error),
            kind: "demos".to_owned(),
            round: 0,
            waiting: first(|s| &s.waiting),
        });
    }
    rows.extend(stages.iter().filter(|s| demos.len() <= 1 || s.kind != "demos").cloned());
    rows
}

fn stages_table(stages: &[pb::StageProgress]) -> Markup {
    html! {
        table {
            tr { th { "stage" } th { "state" } th { "done" } th {} th {} }
            @for s in &listed(stages) {
                tr {
                    td { (s.name) }
                    td { (s.state) }
                    (progress_cells(s.done, s.total))
                    td {
                        @if !s.waiting.is_empty() { span.wait { (s.waiting) } }
                        @if !s.error.is_empty() { span.bad { (s.error) } }
                    }
                }
            }
        }
    }
}

/// A table of text cells, the first row as the header.
fn cells_table(cells: &[Vec<String>]) -> Markup {
    html! {
        table {
            @if let Some(header) = cells.first() { tr { @for h in header { th { (h) } } } }
            @for row in cells.iter().skip(1) { tr { @for cell in row { td { (cell) } } } }
        }
    }
}

fn events_table(events: &[crate::db::Event]) -> Markup {
    html! {
        @if events.is_empty() { p.muted { "no events" } }
        @else {
            table {
                tr { th { "at (UTC)" } th { "kind" } th { "what" } }
                @for e in events { tr { td.muted { (utc(e.at_unix_ms)) } td { (e.kind) } td { (e.detail) } } }
            }
        }
    }
}

/// A worker as the front page shows it.
#[derive(Debug, Clone)]
pub(super) struct WorkerView {
    pub row: crate::db::WorkerRow,
    /// Milliseconds since it was last heard from (a lease, a heartbeat).
    pub silent_ms: u64,
    pub live: bool,
    /// Its leased jobs, as `eval pip r0 trials 20..40`.
    pub jobs: Vec<String>,
}

fn workers_table(workers: &[WorkerView]) -> Markup {
    html! {
        @if workers.is_empty() { p.muted { "no worker heard from in the last 10 minutes" } }
        @else {
            table {
                tr {
                    th { "worker" } th { "slots" } th { "cores" } th { "CUDA devices" } th { "memory at registration" }
                    th { "trains" } th { "versions" } th { "last heard" } th { "jobs" }
                }
                @for w in workers {
                    @let caps = &w.row.capabilities;
                    tr {
                        td { (w.row.id) }
                        td { (caps.slots) }
                        td { (caps.cores) }
                        td { (caps.cuda_devices) }
                        td { (format!("{:.1} GiB", caps.memory_gib())) }
                        td { @if caps.can_train { "yes" } @else { "no" } }
                        td.muted { (w.row.versions) }
                        td {
                            (format!("{:.1} s ago", w.silent_ms as f64 / 1e3))
                            @if !w.live { " " span.bad { "(silent: its leases expire)" } }
                        }
                        td { @for (i, job) in w.jobs.iter().enumerate() { @if i > 0 { br; } (job) } }
                    }
                }
            }
        }
    }
}

impl Coordinator {
    /// The workers heard from within [`SILENT_SHOWN_MS`], with what each runs now.
    pub(super) async fn worker_views(&self) -> Result<Vec<WorkerView>, tonic::Status> {
        let rows = self.inner.db.workers().await?;
        let now = super::now_ms(&self.inner);
        let scheduler = self.inner.scheduler.lock().expect("scheduler lock");
        let experiments = self.inner.experiments.lock().expect("experiments lock");
        // Workers restored at start-up and not heard from since are not shown: nothing
        // says they still run.
        let heard: HashMap<&str, u64> =
            scheduler.workers().filter(|(_, w)| w.heard).map(|(id, w)| (id, w.heard_ms)).collect();
        Ok(rows
            .into_iter()
            .filter_map(|row| {
                let heard_ms = *heard.get(row.id.as_str())?;
                let silent_ms = now.saturating_sub(heard_ms);
                let live = scheduler.is_live(heard_ms, now);
                let jobs = scheduler
                    .leased_to(&row.id)
                    .into_iter()
                    .filter_map(|id| {
                        let job = scheduler.job(id)?;
                        let running = experiments.get(&job.experiment)?;
                        let stage = &running.jobs.get(&id)?.stage;
                        let trials = job.trials();
                        Some(match stage.kind() {
                            flywheel_core::pipeline::JobKind::Rollout => {
                                format!(
                                    "{} trials {}..{}",
                                    stage.label(&running.spec),
                                    trials.start,
                                    trials.end
                                )
                            }
                            _ => stage.label(&running.spec),
                        })
                    })
                    .collect();
                (silent_ms <= SILENT_SHOWN_MS).then_some(WorkerView { row, silent_ms, live, jobs })
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sign_ins_go_back_to_a_local_path() {
        let back = |path: &str| back_to(&Uri::try_from(path).unwrap()).to_str().unwrap().to_owned();
        assert_eq!(back("/experiments/ab12?token=x"), "/experiments/ab12");
        assert_eq!(back("//evil.example/x"), "/");
        assert_eq!(back("/\\evil.example/x"), "/");
        // A path a header cannot carry (raw UTF-8, which the HTTP parser lets through).
        if let Ok(uri) = Uri::try_from("/experiments/\u{e9}".as_bytes()) {
            assert_eq!(back_to(&uri), "/");
        }
    }

    #[test]
    fn sessions_expire_and_the_oldest_goes_first() {
        let sessions = Sessions::default();
        let first = sessions.open(0).unwrap();
        assert_eq!(first.len(), 64);
        assert!(sessions.valid(&first, SESSION_S * 1000 - 1));
        assert!(!sessions.valid(&first, SESSION_S * 1000));
        assert!(!sessions.valid("00", 0));
        for at in 1..MAX_SESSIONS as u64 {
            sessions.open(at).unwrap();
        }
        assert!(sessions.valid(&first, 5));
        let last = sessions.open(MAX_SESSIONS as u64).unwrap();
        assert!(!sessions.valid(&first, 5), "full: the oldest session ended");
        assert!(sessions.valid(&last, 5));
    }

    #[test]
    fn demonstration_parts_show_as_one_row() {
        let stage = |name: &str, kind: &str, state: &str, done: u64| pb::StageProgress {
            name: name.into(),
            kind: kind.into(),
            state: state.into(),
            done,
            total: 25,
            ..Default::default()
        };
        let stages = [
            stage("demos 0", "demos", "done", 25),
            stage("demos 1", "demos", "queued", 0),
            stage("train base", "train", "waiting", 0),
        ];
        let rows = listed(&stages);
        let names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, ["demos (2 parts)", "train base"]);
        assert_eq!((rows[0].state.as_str(), rows[0].done, rows[0].total), ("running", 25, 50));
        assert_eq!(listed(&stages[1..]), stages[1..], "one part stays as it is");
        let failed = [stage("demos 0", "demos", "done", 25), stage("demos 1", "demos", "failed", 3)];
        assert_eq!(listed(&failed)[0].state, "failed");
    }

    #[test]
    fn spliced_text_is_escaped() {
        let cells = vec![vec!["arm".to_owned()], vec!["<script>alert(1)</script>".to_owned()]];
        let html = cells_table(&cells).into_string();
        assert!(html.contains("&lt;script&gt;alert(1)&lt;/script&gt;"), "{html}");
        assert!(!html.contains("<script>"), "{html}");
    }
}
