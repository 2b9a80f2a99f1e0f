//! Policy rollouts: one episode loop shared by every strategy. The idle detector runs
//! in every episode (its segments and flags are recorded); PIP acts on it, noise and
//! RND change how the policy's actions are chosen, pause-filtered is a policy and an
//! open-loop length.
//!
//! Per step `k`: observe; unless a perturbation is under way, query the policy when the
//! chunk executor asks (recording the action variance of the query) and take its action
//! for `k`; push the joints (or the predicted action, for the prediction measure) into
//! the detector; then the strategy decides what is executed.
//!
//! RND draws its K candidate chunks with [`Prediction::sample_coherent`] (one Laplace
//! draw per action coordinate shared by the chunk's actions): independent draws per
//! step are white noise on the joint targets, which alone takes the peg-slot BC policy
//! from 34% to 1% success (`--sample`), so a novelty search over them would measure the
//! noise, not the exploration.
//!
//! Seed streams, all derived from the episode seed: 0 the initial state (as for demos),
//! 3 Laplace samples, 4 noise, 5 the RND networks.

use flywheel_core::chunking::{ChunkExecutor, Execution};
use flywheel_core::episode::{EndReason, Episode};
use flywheel_core::idle::IdleError;
use flywheel_core::job::RolloutJob;
use flywheel_core::perturb::{Pip, Retreat, damped_least_squares};
use flywheel_core::rnd::{Rnd, argmax};
use flywheel_core::rng::{Rng, derive_seed};
use flywheel_core::spec::ExecutionSpec;
use flywheel_core::strategy::{IdleConfig, MeasureName, PerturbationKind, Strategy};
use serde::Serialize;

use crate::policy::{CameraImage, Policy, Prediction};
use crate::recorder::{Recorder, StepFlags};
use crate::render::{Camera, RenderConfig};
use crate::task::Task;
use crate::{Error, Result};

/// Damping of the retreat's least-squares inverse kinematics (metres per radian).
pub const RETREAT_DAMPING: f64 = 1e-3;

/// How a policy is executed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RolloutConfig {
    #[serde(skip)]
    pub execution: Execution,
    /// Sample actions from the Laplace head (seeded) instead of taking its location.
    pub sample: bool,
    /// Step budget; the task's default when `None`.
    pub max_steps: Option<usize>,
    pub idle: IdleConfig,
    pub strategy: Strategy,
}

impl RolloutConfig {
    /// The base strategy in the paper's PAC setting: chunks of the policy, 20 actions
    /// open loop, deterministic, the PAC idle detector.
    pub fn open_loop(open_loop: usize) -> RolloutConfig {
        RolloutConfig {
            execution: Execution::OpenLoop { open_loop },
            sample: false,
            max_steps: None,
            idle: IdleConfig::default(),
            strategy: Strategy::Base,
        }
    }

    /// The configuration of a coordinator's rollout job on a task whose default idle
    /// threshold is `task_epsilon` (used when the job names no detector).
    pub fn for_job(job: &RolloutJob, task_epsilon: f64) -> RolloutConfig {
        RolloutConfig {
            idle: job.idle.unwrap_or(IdleConfig { epsilon: task_epsilon, ..IdleConfig::default() }),
            strategy: job.strategy.clone(),
            ..RolloutConfig::base(&job.execution, job.max_steps, task_epsilon)
        }
    }

    /// The base strategy under an experiment's execution and step budget, with the
    /// task's idle threshold: how a training job rolls its checkpoints out.
    pub fn base(execution: &ExecutionSpec, max_steps: Option<u32>, task_epsilon: f64) -> RolloutConfig {
        RolloutConfig {
            execution: execution.execution(),
            sample: execution.sample,
            max_steps: max_steps.map(|m| m as usize),
            idle: IdleConfig { epsilon: task_epsilon, ..IdleConfig::default() },
            strategy: Strategy::Base,
        }
    }

    /// The execution actually used: pause-filtered sets its own open loop.
    pub fn effective_execution(&self) -> Execution {
        match self.strategy {
            Strategy::PauseFiltered { open_loop } => Execution::OpenLoop { open_loop: open_loop as usize },
            _ => self.execution,
        }
    }

    /// The parameters recorded with each episode, as JSON.
    pub fn params_json(&self, max_steps: usize) -> serde_json::Value {
        let execution = match self.effective_execution() {
            Execution::OpenLoop { open_loop } => serde_json::json!({ "open_loop": open_loop }),
            Execution::Ensemble { m } => serde_json::json!({ "ensemble": m }),
        };
        serde_json::json!({
            "strategy": self.strategy,
            "execution": execution,
            "sample": self.sample,
            "max_steps": max_steps,
            "idle": self.idle,
        })
    }
}

/// Whether `policy` was trained with small actions filtered out (what the
/// pause-filtered strategy requires).
fn trained_filtered(policy: &Policy) -> bool {
    policy.meta.recipe.pointer("/bc/filter_small_actions").is_some_and(|v| v.is_number())
}

/// Checks a configuration against a policy and a task before any episode runs.
pub fn check(task: &dyn Task, policy: &Policy, config: &RolloutConfig) -> Result<()> {
    policy.check_task(task.spec())?;
    let invalid = |message: String| Error::Policy { path: policy.dir().to_path_buf(), message };
    // A strategy read from a spec, a job or the command line is checked already; one
    // built in code (tests, benchmarks) is checked here.
    config.strategy.validate().map_err(|e| invalid(e.to_string()))?;
    config.idle.validate().map_err(|e| invalid(e.to_string()))?;
    if !policy.has_distribution() && (config.sample || matches!(config.strategy, Strategy::Rnd { .. })) {
        return Err(invalid(format!(
            "{} needs a policy with a distribution (a Laplace scale per action); this one returns actions only",
            if config.sample { "sampling (--sample, execution.sample)" } else { "rnd" }
        )));
    }
    // Only a policy that sees costs the lookup (this check runs before every episode).
    let cameras = if policy.cameras().is_empty() { Vec::new() } else { task.scene().camera_names() };
    if let Some((name, _, _)) = policy.cameras().iter().find(|(name, _, _)| !cameras.contains(name)) {
        return Err(invalid(format!(
            "the policy asks for camera {name:?}; {}'s cameras are {}",
            task.spec().name,
            cameras.join(", ")
        )));
    }
    match &config.strategy {
        Strategy::PauseFiltered { .. } if !trained_filtered(policy) => Err(invalid(
            "pause-filtered runs a policy trained with `flywheel train --filter-small-actions`; this one was not \
             (use `base` with --open-loop to run it with a longer open loop)"
                .to_owned(),
        )),
        Strategy::PauseFiltered { .. } if matches!(config.execution, Execution::Ensemble { .. }) => {
            Err(invalid("pause-filtered sets its own open loop; it cannot run with --ensemble".to_owned()))
        }
        Strategy::Pip { perturbation: PerturbationKind::Retreat, sites, .. } => {
            for site in retreat_sites(task, sites) {
                task.site_jacobian(site)?;
            }
            Ok(())
        }
        _ => Ok(()),
    }?;
    ChunkExecutor::new(config.effective_execution(), policy.meta.chunk, task.spec().act_dim)
        .map_err(|e| invalid(e.to_string()))?;
    Ok(())
}

fn retreat_sites<'a>(task: &'a dyn Task, sites: &'a [String]) -> Vec<&'a str> {
    if sites.is_empty() {
        task.end_effector_sites().to_vec()
    } else {
        sites.iter().map(String::as_str).collect()
    }
}

/// A perturbation under way.
#[derive(Debug)]
enum Perturbation {
    Home { pip: Pip, done: u32 },
    Retreat { retreat: Retreat, done: u32 },
}

impl Perturbation {
    /// The perturbation a PIP `strategy` starts on detected idling: towards the initial
    /// joints, or the retreat of its sites by `offset` (site Jacobians, damped least
    /// squares) from `start`, the last executed action.
    fn start(task: &dyn Task, policy: &Policy, strategy: &Strategy, start: &[f64]) -> Result<Perturbation> {
        let Strategy::Pip { perturbation: kind, sigma, steps, sites, offset, .. } = strategy else {
            unreachable!("only PIP perturbs on idling")
        };
        Ok(match kind {
            PerturbationKind::Home => Perturbation::Home {
                pip: Pip::new(*sigma, *steps).map_err(|e| Error::Policy {
                    path: policy.dir().to_path_buf(),
                    message: e.to_string(),
                })?,
                done: 0,
            },
            PerturbationKind::Retreat => {
                let d = task.spec().act_dim;
                let sites = retreat_sites(task, sites);
                let mut jac = Vec::with_capacity(3 * sites.len() * d);
                let mut dx = Vec::with_capacity(3 * sites.len());
                for site in sites {
                    jac.extend(task.site_jacobian(site)?);
                    dx.extend(offset);
                }
                let dq = damped_least_squares(&jac, d, &dx, RETREAT_DAMPING).unwrap_or_else(|| vec![0.0; d]);
                Perturbation::Retreat { retreat: Retreat::new(start.to_vec(), dq, *steps), done: 0 }
            }
        })
    }

    /// Writes this step's action; returns whether the perturbation is over after it.
    fn action(&mut self, joints: &[f64], initial: &[f64], out: &mut [f64]) -> bool {
        match self {
            Perturbation::Home { pip, done } => {
                pip.action(joints, initial, out);
                *done += 1;
                *done >= pip.steps()
            }
            Perturbation::Retreat { retreat, done } => {
                retreat.action(*done, out);
                *done += 1;
                *done >= retreat.steps()
            }
        }
    }
}

/// RND state of one episode: the networks and the normalisation of its inputs.
struct Novelty {
    rnd: Rnd,
    samples: u32,
    /// The policy's action normaliser (joints are in action coordinates too).
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl Novelty {
    fn input(&self, state: &[f64], action: &[f64]) -> Vec<f64> {
        let norm = |x: &[f64]| {
            x.iter().zip(&self.mean).zip(&self.std).map(|((x, m), s)| (x - m) / s).collect::<Vec<f64>>()
        };
        let mut input = norm(state);
        input.extend(norm(action));
        input
    }

    /// The most novel of `samples` chunks drawn from `prediction` (its location when no
    /// score is a number).
    fn choose(
        &mut self,
        prediction: Prediction,
        joints: &[f64],
        act_dim: usize,
        horizon: usize,
        sampler: &mut Rng,
    ) -> Vec<f64> {
        let candidates: Vec<Vec<f64>> =
            (0..self.samples).map(|_| prediction.sample_coherent(act_dim, sampler)).collect();
        let scores: Vec<f64> = candidates.iter().map(|c| self.score(joints, c, act_dim, horizon)).collect();
        match argmax(&scores) {
            Some(best) => candidates.into_iter().nth(best).expect("argmax is in range"),
            None => prediction.loc,
        }
    }

    /// The mean novelty of the planned (state, action) pairs of a chunk's first
    /// `horizon` actions; the state before action i is the target of action i - 1
    /// (position control), the first is the current joints.
    fn score(&mut self, joints: &[f64], chunk: &[f64], act_dim: usize, horizon: usize) -> f64 {
        let mut state = joints.to_vec();
        let mut total = 0.0;
        let rows: Vec<&[f64]> = chunk.chunks(act_dim).take(horizon.max(1)).collect();
        for action in &rows {
            let x = self.input(&state, action);
            total += self.rnd.novelty(&x);
            state = action.to_vec();
        }
        total / rows.len() as f64
    }
}

/// The Laplace variance 2 b^2 of each coordinate of the first action of a predicted
/// chunk.
fn coordinate_variance(prediction: &Prediction, act_dim: usize) -> Vec<f64> {
    prediction.scale[..act_dim].iter().map(|b| 2.0 * b * b).collect()
}

/// Runs `policy` on `task` with `config.strategy` from the initial state of episode
/// seed `seed` until success or the step budget. Non-finite actions and unstable
/// simulations end the episode as a failure with a reason.
pub fn rollout(task: &mut dyn Task, policy: &Policy, seed: u64, config: &RolloutConfig) -> Result<Episode> {
    check(task, policy, config)?;
    let spec = task.spec().clone();
    let d = spec.act_dim;
    let max_steps = config.max_steps.unwrap_or(spec.max_steps);
    let execution = config.effective_execution();
    let mut executor = ChunkExecutor::new(execution, policy.meta.chunk, d)
        .map_err(|e| Error::Policy { path: policy.dir().to_path_buf(), message: e.to_string() })?;
    let horizon = match execution {
        Execution::OpenLoop { open_loop } => open_loop,
        Execution::Ensemble { .. } => 1,
    };
    let mut sampler = Rng::new(derive_seed(seed, 3));
    let mut noise_rng = Rng::new(derive_seed(seed, 4));
    let mut novelty = match config.strategy {
        Strategy::Rnd { samples, hidden, features, lr } => Some(Novelty {
            rnd: Rnd::new(2 * d, hidden as usize, features as usize, lr, derive_seed(seed, 5)),
            samples,
            mean: policy.meta.act_norm.mean.clone(),
            std: policy.meta.act_norm.std.clone(),
        }),
        _ => None,
    };
    let mut detector = config.idle.detector();
    // The cameras a seeing policy asks for, rendered at each query (none otherwise).
    let mut cameras = policy
        .cameras()
        .iter()
        .map(|(name, width, height)| {
            let render =
                RenderConfig { camera: Some(name.clone()), width: *width, height: *height, every: 1 };
            Camera::new(task.scene(), name, &render)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut recorder = Recorder::start(task, seed);
    let mut observation = vec![0.0; spec.obs_dim];
    let mut joints = vec![0.0; d];
    let mut policy_action = vec![0.0; d];
    let mut action = vec![0.0; d];
    let mut last_action: Option<Vec<f64>> = None;
    let mut perturbation: Option<Perturbation> = None;
    let mut end = EndReason::MaxSteps;
    for k in 0..max_steps as u32 {
        observation.copy_from_slice(recorder.observe(task));
        joints.copy_from_slice(recorder.joints());
        let mut flags = StepFlags::default();
        let policy_ran = perturbation.is_none();
        if policy_ran {
            if executor.needs_query(k) {
                let prediction = match cameras.as_mut_slice() {
                    [] => policy.predict(&observation)?,
                    cameras => {
                        let mut images = Vec::with_capacity(cameras.len());
                        for camera in cameras.iter_mut() {
                            let rgb = camera.rgb(task.scene_mut())?.to_vec();
                            let (name, width, height) = camera.describe();
                            images.push(CameraImage { camera: name.to_owned(), width, height, rgb });
                        }
                        policy.predict_seeing(&observation, images)?
                    }
                };
                // A non-finite prediction ends the episode as a failure with the reason:
                // its variance would be no number, and its action would blow up the sim.
                if !prediction.loc.iter().chain(&prediction.scale).all(|x| x.is_finite()) {
                    end =
                        EndReason::BadAction(format!("the policy predicted a non-finite chunk at step {k}"));
                    break;
                }
                // A policy without a distribution has no variance to record (the
                // results read "-", not 0).
                if policy.has_distribution() {
                    flags.coordinate_variance = coordinate_variance(&prediction, d);
                    flags.action_variance = Some(flags.coordinate_variance.iter().sum::<f64>() / d as f64);
                }
                let chunk = match &mut novelty {
                    Some(n) => n.choose(prediction, &joints, d, horizon, &mut sampler),
                    None if config.sample => prediction.sample(&mut sampler),
                    None => prediction.loc,
                };
                executor.push(k, chunk);
            }
            executor.action(k, &mut policy_action);
        }
        let input = match config.idle.measure {
            MeasureName::Prediction if policy_ran => &policy_action,
            MeasureName::Prediction => last_action.as_ref().unwrap_or(&joints),
            MeasureName::Step | MeasureName::Chunk => &joints,
        };
        flags.idle = match detector.push(input) {
            Ok(idle) => idle,
            Err(IdleError::NotFinite { step }) => {
                end = EndReason::BadAction(format!("idle detector input not finite at step {step}"));
                break;
            }
            Err(e) => return Err(Error::Policy { path: policy.dir().to_path_buf(), message: e.to_string() }),
        };
        if perturbation.is_none()
            && flags.idle
            && let Strategy::Pip { steps, cooldown, .. } = &config.strategy
        {
            let start = last_action.as_ref().unwrap_or(&joints);
            perturbation = Some(Perturbation::start(task, policy, &config.strategy, start)?);
            detector.rearm(steps + cooldown);
        }
        if let Some(p) = &mut perturbation {
            flags.perturbed = true;
            if p.action(&joints, recorder.initial_joints(), &mut action) {
                perturbation = None;
                executor.reset();
            }
        } else {
            action.copy_from_slice(&policy_action);
            if let Strategy::Noise { probability, std } = config.strategy
                && noise_rng.chance(probability)
            {
                flags.perturbed = true;
                for (a, s) in action.iter_mut().zip(&policy.meta.act_norm.std) {
                    *a += std * s * noise_rng.normal();
                }
            }
        }
        let predicted = policy_ran.then_some(policy_action.as_slice());
        if let Err(reason) = recorder.step(task, &action, predicted, flags) {
            end = reason;
            break;
        }
        if let Some(n) = &mut novelty {
            let x = n.input(&joints, &action);
            n.rnd.train(&[x]);
        }
        last_action = Some(action.clone());
        if recorder.succeeded() {
            break;
        }
    }
    let params = config.params_json(max_steps);
    Ok(recorder.finish_with_idle(
        policy.id(),
        config.strategy.name(),
        params.to_string(),
        end,
        detector.finish(),
    ))
}
