//! The slot threads of a worker: each runs the jobs sent to it (rollouts, demos,
//! trainings, fine-tunes) on its own `Task` and policies, and sends back an event per
//! episode or output and one when a job ends. A panic in a job fails that job only.

use super::*;

/// A job on a slot thread.
pub(super) struct SlotJob {
    pub(super) job: pb::Job,
    pub(super) work: Prepared,
    pub(super) revoked: Arc<AtomicBool>,
}

impl SlotJob {
    /// Whether this job should stop now: revoked by the coordinator, or the worker is
    /// stopping.
    fn stopped(&self, stop: &AtomicBool) -> bool {
        self.revoked.load(Ordering::Relaxed) || stop.load(Ordering::Relaxed)
    }
}

pub(super) enum Prepared {
    Rollout {
        rollout: RolloutJob,
        policy: Handle,
    },
    /// The parent policy's directory and the episodes (artifact hash, MCAP bytes).
    FineTune {
        job: Box<FineTuneJob>,
        parent_dir: PathBuf,
        episodes: Vec<(String, Vec<u8>)>,
        /// The demo bundles, fetched (empty unless the round replays them).
        demos: Vec<Vec<u8>>,
        out: PathBuf,
    },
    Demos(DemosJob),
    /// The demo bundles, fetched.
    Train {
        job: TrainJob,
        demos: Vec<Vec<u8>>,
        out: PathBuf,
    },
}

/// A finished trial, to report.
pub(super) struct EpisodeDone {
    pub(super) job: u64,
    pub(super) attempt: u32,
    pub(super) trial: u32,
    pub(super) metrics: EpisodeMetrics,
    /// The MCAP episode, when the job keeps it.
    pub(super) episode: Option<Vec<u8>>,
    pub(super) wall_ms: u64,
}

/// What slot threads send back.
pub(super) enum Event {
    Episode(EpisodeDone),
    /// A job's output artifact (a demo bundle, a new policy's bundle) and report.
    Output {
        job: u64,
        attempt: u32,
        bundle: Vec<u8>,
        report_json: String,
        wall_ms: u64,
    },
    Finished {
        job: u64,
        attempt: u32,
        error: Option<String>,
        completed: bool,
    },
}

/// Runs one slot: jobs in, events out, one task instance per task name.
pub(super) fn slot_thread(
    jobs: &std::sync::mpsc::Receiver<SlotJob>,
    events: &mpsc::UnboundedSender<Event>,
    assets: Option<&AssetsDir>,
    stop: &AtomicBool,
) {
    let mut tasks: HashMap<String, Box<dyn Task>> = HashMap::new();
    // By policy id (an artifact's hash, a served policy's id).
    let mut policies: HashMap<String, Policy> = HashMap::new();
    while let Ok(slot) = jobs.recv() {
        let (id, attempt) = (slot.job.job_id, slot.job.attempt);
        // Trainings look between epochs: a draining worker gives the job back at once
        // (it is queued again as it was; nothing of it is checkpointed).
        let go_on = || {
            if slot.stopped(stop) { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
        };
        // A panic (libtorch refusing an allocation, a bug) fails this job with its
        // message; the slot, the worker and its other jobs go on.
        let run = || match &slot.work {
            Prepared::Rollout { rollout, policy } => {
                run_job(&slot, rollout, policy, &mut tasks, &mut policies, assets, stop, events)
            }
            Prepared::FineTune { job, parent_dir, episodes, demos, out } => {
                output(&slot, stop, events, || {
                    run_finetune(job, parent_dir, episodes, demos, out, assets, &go_on)
                })
            }
            Prepared::Demos(job) => output(&slot, stop, events, || run_demos(job, assets)),
            Prepared::Train { job, demos, out } => {
                output(&slot, stop, events, || run_train(id, job, demos, out, assets, &go_on))
            }
        };
        let result = caught(id, run);
        if result.as_ref().is_err_and(|e| e.contains(PANICKED)) {
            // What the panic left half-built is not reused.
            tasks.clear();
            policies.clear();
        }
        let (error, completed) = match result {
            Ok(completed) => (None, completed),
            Err(e) => (Some(e), false),
        };
        if events.send(Event::Finished { job: id, attempt, error, completed }).is_err() {
            break;
        }
    }
}

const PANICKED: &str = "panicked: ";

/// Runs job `id`'s work; a panic in it becomes the job's error, with its message.
fn caught(id: u64, run: impl FnOnce() -> Result<bool, String>) -> Result<bool, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)).unwrap_or_else(|panic| {
        let message = match (panic.downcast_ref::<&str>(), panic.downcast_ref::<String>()) {
            (Some(s), _) => s,
            (_, Some(s)) => s.as_str(),
            _ => "(no message)",
        };
        Err(format!("job {id} {PANICKED}{message}"))
    })
}

/// Runs a job whose result is one artifact and sends it back; `Ok(false)` when it
/// stopped early (revoked, or the worker is stopping).
fn output(
    slot: &SlotJob,
    stop: &AtomicBool,
    events: &mpsc::UnboundedSender<Event>,
    run: impl FnOnce() -> Result<(Vec<u8>, String), String>,
) -> Result<bool, String> {
    let job = &slot.job;
    let started = Instant::now();
    let (bundle, report_json) = match run() {
        Ok(done) => done,
        Err(_) if slot.stopped(stop) => return Ok(false),
        Err(e) => return Err(e),
    };
    let event = Event::Output {
        job: job.job_id,
        attempt: job.attempt,
        bundle,
        report_json,
        wall_ms: started.elapsed().as_millis() as u64,
    };
    Ok(events.send(event).is_ok())
}

/// Fine-tunes; returns the new policy's bundle and the report.
fn run_finetune(
    job: &FineTuneJob,
    parent: &Path,
    episodes: &[(String, Vec<u8>)],
    demos: &[Vec<u8>],
    out: &Path,
    assets: Option<&AssetsDir>,
    go_on: &dyn Fn() -> ControlFlow<()>,
) -> Result<(Vec<u8>, String), String> {
    let config = &job.config;
    // The selection rollouts run the arm's evaluation, on a task of their own.
    let mut selection = match (&job.select, config.select_trials) {
        (Some(rollout), 1..) => {
            let task = make_task(&rollout.task, assets).map_err(|e| e.to_string())?;
            let config = RolloutConfig::for_job(rollout, task.spec().idle_epsilon);
            Some((task, config))
        }
        (None, 1..) => {
            return Err(format!("select_trials = {}: the job names no rollout", config.select_trials));
        }
        _ => None,
    };
    let select = selection.as_mut().map(|(task, config)| (task.as_mut() as &mut dyn Task, &*config));
    let episodes: Vec<(String, Episode)> = episodes
        .iter()
        .map(|(hash, bytes)| {
            Ok((hash.clone(), read_from(bytes, Path::new(hash)).map_err(|e| e.to_string())?))
        })
        .collect::<Result<_, String>>()?;
    let demos = successful_demos(demos)?;
    let _ = std::fs::remove_dir_all(out);
    let report = match fine_tune(parent, &episodes, &demos, config, select, out, &mut |_, _| go_on()) {
        Ok(report) => report,
        // A round whose rollouts teach the recipe nothing leaves the policy as it was.
        Err(crate::Error::NothingToLearn(reason)) => {
            let bundle = crate::policy::bundle(parent).map_err(|e| e.to_string())?;
            let report = serde_json::json!({ "unchanged": reason, "episodes": episodes.len() });
            return Ok((bundle, report.to_string()));
        }
        Err(e) => return Err(e.to_string()),
    };
    let bundle = crate::policy::bundle(out).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(out);
    Ok((bundle, serde_json::to_string(&report).expect("reports serialise")))
}

/// Records demonstrations; returns the bundle of the successful ones' MCAP files.
fn run_demos(job: &DemosJob, assets: Option<&AssetsDir>) -> Result<(Vec<u8>, String), String> {
    let demos = crate::demos::record_job(job, assets).map_err(|e| e.to_string())?;
    let report = serde_json::json!({ "kept": demos.files.len(), "discarded": demos.discarded });
    let bundle = flywheel_core::bundle::pack(&demos.files).map_err(|e| e.to_string())?;
    Ok((bundle, report.to_string()))
}

/// The successful demonstrations in demo bundles, named by their file in the bundle.
fn successful_demos(bundles: &[Vec<u8>]) -> Result<Vec<(String, Episode)>, String> {
    let mut episodes = Vec::new();
    for bundle in bundles {
        for (name, bytes) in flywheel_core::bundle::unpack(bundle).map_err(|e| e.to_string())? {
            let episode = read_from(&bytes, Path::new(&name)).map_err(|e| e.to_string())?;
            if episode.meta.success {
                episodes.push((name, episode));
            }
        }
    }
    Ok(episodes)
}

/// Trains a policy by BC on the successful demonstrations of the bundles; returns its
/// bundle and the training report.
fn run_train(
    id: u64,
    job: &TrainJob,
    demos: &[Vec<u8>],
    out: &Path,
    assets: Option<&AssetsDir>,
    go_on: &dyn Fn() -> ControlFlow<()>,
) -> Result<(Vec<u8>, String), String> {
    let episodes = successful_demos(demos)?;
    let mut task = make_task(&job.task, assets).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(out);
    let select = RolloutConfig::base(&job.execution, job.max_steps, task.spec().idle_epsilon);
    // A line per checkpoint evaluation: a training takes minutes, and this is the
    // worker's (and `flywheel run`'s) only sign of it off a terminal. It says where the
    // time since the last line went, which is what sizing a training budget needs.
    let epochs = job.config.epochs;
    let mut spent = crate::policy::train::EpochSeconds::default();
    let mut progress = |log: &crate::policy::train::EpochLog| {
        spent.steps += log.seconds.steps;
        spent.validation += log.seconds.validation;
        spent.select += log.seconds.select;
        if let Some((successes, trials)) = log.select {
            eprintln!(
                "worker: training job {id}: epoch {}/{epochs}, loss {:.4}, {successes}/{trials} held-out starts \
                 succeeded ({:.0} s of steps, {:.1} s validation, {:.1} s held-out rollouts)",
                log.epoch, log.train_loss, spent.steps, spent.validation, spent.select
            );
            spent = Default::default();
        }
        go_on()
    };
    let report =
        crate::policy::train::train_bc(task.as_mut(), &episodes, &job.config, &select, out, &mut progress)
            .map_err(|e| e.to_string())?;
    let bundle = crate::policy::bundle(out).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(out);
    Ok((bundle, serde_json::to_string(&report).expect("reports serialise")))
}

/// Runs a job's pending trials; `Ok(false)` when it stopped early (revoked, stopping).
#[allow(clippy::too_many_arguments)]
fn run_job(
    slot: &SlotJob,
    r: &RolloutJob,
    handle: &Handle,
    tasks: &mut HashMap<String, Box<dyn Task>>,
    policies: &mut HashMap<String, Policy>,
    assets: Option<&AssetsDir>,
    stop: &AtomicBool,
    events: &mpsc::UnboundedSender<Event>,
) -> Result<bool, String> {
    if !tasks.contains_key(&r.task) {
        tasks.insert(r.task.clone(), make_task(&r.task, assets).map_err(|e| e.to_string())?);
    }
    let task = tasks.get_mut(&r.task).expect("inserted");
    if !policies.contains_key(&r.policy) {
        policies.insert(r.policy.clone(), handle.load().map_err(|e| e.to_string())?);
    }
    let policy = &policies[&r.policy];
    let config = RolloutConfig::for_job(r, task.spec().idle_epsilon);
    for &trial in &slot.job.pending_trials {
        if slot.stopped(stop) {
            return Ok(false);
        }
        let started = Instant::now();
        let episode =
            rollout(task.as_mut(), policy, trial_seed(r.seed, trial), &config).map_err(|e| e.to_string())?;
        let metrics = EpisodeMetrics::of(&episode);
        let bytes = if r.keep.keeps(episode.meta.success) {
            let mut buf = std::io::Cursor::new(Vec::new());
            crate::episode_file::write_to(&mut buf, Path::new("episode.mcap"), &episode)
                .map_err(|e| e.to_string())?;
            Some(buf.into_inner())
        } else {
            None
        };
        let event = Event::Episode(EpisodeDone {
            job: slot.job.job_id,
            attempt: slot.job.attempt,
            trial,
            metrics,
            episode: bytes,
            wall_ms: started.elapsed().as_millis() as u64,
        });
        if events.send(event).is_err() {
            return Ok(false);
        }
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A panic in a job's work (libtorch refusing an allocation, a bug) is that job's
    /// failure, with the panic's message; the slot thread goes on.
    #[test]
    fn a_panicking_job_fails_with_its_message() {
        assert_eq!(caught(7, || Ok(true)), Ok(true));
        assert_eq!(caught(7, || Err("no".into())), Err("no".into()));
        let got = caught(7, || panic!("cannot allocate {} bytes", 1u64 << 40));
        assert_eq!(got, Err("job 7 panicked: cannot allocate 1099511627776 bytes".into()));
        assert_eq!(caught(8, || std::panic::panic_any(3u8)), Err("job 8 panicked: (no message)".into()));
    }
}
