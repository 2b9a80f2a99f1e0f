//! Demonstrations: scripted experts executed on their tasks, recorded as MCAP, on
//! every core (one simulation per thread).

use std::path::{Path, PathBuf};

use flywheel_core::episode::{EndReason, Episode};
use flywheel_core::rng::derive_seed;
use flywheel_core::script::PauseConfig;

use crate::episode_file::{RecordError, write_episode};
use crate::expert::{Demo, Expert, expert_for};
use crate::native::AssetsDir;
use crate::pool::run_indexed;
use crate::recorder::{Recorder, StepFlags};
use crate::render::{Camera, RenderConfig};
use crate::task::Task;
use crate::tasks::make_task;
use crate::{Error, Result};

/// Name recorded as the policy of scripted episodes.
pub const SCRIPTED_POLICY: &str = "scripted-expert";

/// Executes an expert's demonstration for `seed` on `task` and records every step.
/// The episode succeeds if the reward reached the task's maximum at any step.
pub fn record_demo(
    task: &mut dyn Task,
    expert: &mut dyn Expert,
    seed: u64,
    pauses: &PauseConfig,
) -> Result<Episode> {
    let demo = expert.demo(task, seed, pauses)?;
    execute(task, seed, &demo, pauses, None)
}

fn execute(
    task: &mut dyn Task,
    seed: u64,
    demo: &Demo,
    pauses: &PauseConfig,
    mut camera: Option<&mut Camera>,
) -> Result<Episode> {
    let mut recorder = Recorder::start(task, seed);
    let mut end = EndReason::ScriptEnded;
    for (action, &paused) in demo.actions.iter().zip(&demo.paused) {
        recorder.observe(task);
        let k = recorder.next_step();
        // The camera sees what the observation does: the state the action is chosen in.
        if let Some(camera) = camera.as_deref_mut().filter(|c| c.due(k)) {
            recorder.push_frame(camera.capture(task.scene_mut(), k)?);
        }
        if let Err(reason) = recorder.step(task, action, None, StepFlags { paused, ..StepFlags::default() }) {
            end = reason;
            break;
        }
    }
    let params = serde_json::to_string(pauses).expect("pause configs serialise");
    Ok(recorder.finish(SCRIPTED_POLICY, "demo", params, end))
}

/// What `generate` did.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSummary {
    pub kept: usize,
    pub discarded: usize,
    /// Mean length in control steps of the kept episodes.
    pub mean_steps: f64,
    /// Share of the kept episodes' steps in which the expert paused.
    pub paused_share: f64,
    pub files: Vec<PathBuf>,
    /// Why each discarded episode failed.
    pub failures: Vec<DemoFailure>,
}

/// A discarded demonstration.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoFailure {
    pub episode: usize,
    pub end: EndReason,
    /// The highest reward stage the executed demonstration reached.
    pub max_reward: u8,
    /// The highest stage the expert reached on its twin scene (ALOHA), if it had one:
    /// a success there and a failure here means the replay lost it.
    pub twin_max_reward: Option<u8>,
}

/// What `generate` runs.
#[derive(Debug, Clone)]
pub struct DemoRun<'a> {
    pub task: &'a str,
    pub episodes: usize,
    pub seed: u64,
    pub pauses: &'a PauseConfig,
    pub out: &'a Path,
    pub threads: usize,
    pub assets: Option<&'a AssetsDir>,
    /// Record camera frames too.
    pub render: Option<&'a RenderConfig>,
}

/// Runs `episodes` demonstrations (episode `i` has seed `derive_seed(seed, i)`) on
/// `threads` threads and writes each successful one to `out/<task>-<i>.mcap`.
/// Files depend only on the seeds, not on the thread count or scheduling.
pub fn generate(job: &DemoRun<'_>, progress: &(dyn Fn(usize) + Sync)) -> Result<DemoSummary> {
    std::fs::create_dir_all(job.out).map_err(|source| Error::Io { path: job.out.to_path_buf(), source })?;
    let init = || -> Result<Worker> {
        let task = make_task(job.task, job.assets)?;
        let camera = match job.render {
            Some(config) => Some(Camera::new(task.scene(), task.spec().camera, config)?),
            None => None,
        };
        Ok(Worker { expert: expert_for(task.as_ref(), job.assets)?, task, camera })
    };
    let outcomes =
        run_indexed(job.episodes, job.threads, &init, &|worker, i| run_one(job, i, worker), progress)?;
    let mut summary = DemoSummary {
        kept: 0,
        discarded: 0,
        mean_steps: 0.0,
        paused_share: 0.0,
        files: Vec::new(),
        failures: Vec::new(),
    };
    let (mut total_steps, mut paused_steps) = (0usize, 0usize);
    for (i, outcome) in outcomes.into_iter().enumerate() {
        match outcome {
            EpisodeOutcome::Kept { path, steps, paused } => {
                summary.kept += 1;
                summary.files.push(path);
                total_steps += steps;
                paused_steps += paused;
            }
            EpisodeOutcome::Discarded { end, max_reward, twin_max_reward } => {
                summary.discarded += 1;
                summary.failures.push(DemoFailure { episode: i, end, max_reward, twin_max_reward });
            }
        }
    }
    if summary.kept > 0 {
        summary.mean_steps = total_steps as f64 / summary.kept as f64;
        summary.paused_share = paused_steps as f64 / total_steps.max(1) as f64;
    }
    Ok(summary)
}

enum EpisodeOutcome {
    Kept { path: PathBuf, steps: usize, paused: usize },
    Discarded { end: EndReason, max_reward: u8, twin_max_reward: Option<u8> },
}

/// What one demo thread owns.
struct Worker {
    expert: Box<dyn Expert>,
    task: Box<dyn Task>,
    camera: Option<Camera>,
}

fn run_one(job: &DemoRun<'_>, i: usize, worker: &mut Worker) -> Result<EpisodeOutcome> {
    let episode = match attempt(worker, derive_seed(job.seed, i as u64), job.pauses)? {
        Ok(episode) => episode,
        Err(discarded) => return Ok(discarded),
    };
    let path = job.out.join(demo_file_name(job.task, i));
    write_episode(&path, &episode).map_err(Error::Record)?;
    let paused = episode.steps.iter().filter(|s| s.paused).count();
    Ok(EpisodeOutcome::Kept { path, steps: episode.steps.len(), paused })
}

/// The file name of demonstration `i`.
fn demo_file_name(task: &str, i: usize) -> String {
    format!("{task}-{i:05}.mcap")
}

/// Executes one demonstration: the episode if it succeeded, else why not.
fn attempt(
    worker: &mut Worker,
    seed: u64,
    pauses: &PauseConfig,
) -> Result<std::result::Result<Episode, EpisodeOutcome>> {
    let demo = worker.expert.demo(worker.task.as_mut(), seed, pauses)?;
    let episode = execute(worker.task.as_mut(), seed, &demo, pauses, worker.camera.as_mut())?;
    if !episode.meta.success {
        let (end, max_reward) = (episode.meta.end, episode.meta.max_reward);
        return Ok(Err(EpisodeOutcome::Discarded { end, max_reward, twin_max_reward: demo.twin_max_reward }));
    }
    Ok(Ok(episode))
}

/// Demonstrations recorded in memory: (file name, MCAP bytes) of the successful ones.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DemoFiles {
    pub files: Vec<(String, Vec<u8>)>,
    pub discarded: usize,
}

/// Records the demonstrations of a pipeline job on this thread, named and seeded as
/// [`generate`] does.
pub fn record_job(job: &flywheel_core::job::DemosJob, assets: Option<&AssetsDir>) -> Result<DemoFiles> {
    let task = make_task(&job.task, assets)?;
    let mut worker = Worker { expert: expert_for(task.as_ref(), assets)?, task, camera: None };
    let mut out = DemoFiles::default();
    for i in job.first..job.end {
        match attempt(&mut worker, derive_seed(job.seed, u64::from(i)), &job.pauses)? {
            Ok(episode) => {
                let name = demo_file_name(&job.task, i as usize);
                let mut buf = std::io::Cursor::new(Vec::new());
                crate::episode_file::write_to(&mut buf, Path::new(&name), &episode).map_err(Error::Record)?;
                out.files.push((name, buf.into_inner()));
            }
            Err(_) => out.discarded += 1,
        }
    }
    Ok(out)
}

impl From<RecordError> for Error {
    fn from(err: RecordError) -> Error {
        Error::Record(err)
    }
}
