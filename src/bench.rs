//! `flywheel bench`: speed measured against a baseline taken in the same run.

use std::path::Path;
use std::time::Instant;

use flywheel_core::job::Model;
use worker::policy::Policy;
use worker::policy::train::{BcLearner, TrainConfig};
use worker::rollout::{RolloutConfig, rollout};
use worker::task::{Task, TaskSpec};
use worker::tasks::{TASK_NAMES, make_task};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    what: What,
}

#[derive(Debug, clap::Subcommand)]
enum What {
    /// Leases/s, reports/s and report latency of one coordinator on loopback under many
    /// simulated workers, against the database alone in the same run.
    Coordinator(crate::bench_coordinator::Args),
    /// Episodes/s of an evaluation through `flywheel run` (coordinator, gRPC, SQLite,
    /// local workers) against `flywheel rollout`'s in-process pool: the ratio is what
    /// the orchestration leaves of the simulation speed.
    Run(crate::bench_run::Args),
    /// Episodes/s of rollouts on a policy behind the policy service (one shared,
    /// batching connection; a connection per thread, one query a call) against the
    /// same rollouts in process, in the same run.
    Served(crate::bench_served::Args),
    /// Episodes the anytime-valid stopping rule saves against a fixed number of trials
    /// per arm, and how often it reaches the fixed design's conclusion, on evaluations
    /// simulated from given rates or resampled from a finished experiment.
    Stopping(crate::bench_stopping::Args),
    /// The exact fixed-n coverage of the paired difference intervals (Newcombe's and
    /// Wald's) over trials, rates and correlation, with few and with no discordant pairs.
    Coverage(crate::bench_coverage::Args),
    /// Microseconds per policy query at batch 1, and the share of a rollout's time that
    /// the queries take (open loop 20, one thread).
    Policy {
        #[arg(long, default_value = "peg-slot")]
        task: String,
        #[arg(long)]
        policy: std::path::PathBuf,
        #[arg(long, default_value_t = 2000)]
        queries: usize,
        #[arg(long, default_value_t = 20)]
        episodes: usize,
    },
    /// Microseconds to render a camera for a seeing policy's query (offscreen, raw
    /// RGB) against a control step of the same task in the same run.
    Render {
        #[arg(long, default_value = "peg-slot")]
        task: String,
        /// The camera; default: the task's.
        #[arg(long)]
        camera: Option<String>,
        #[arg(long, default_value_t = 64)]
        width: u32,
        #[arg(long, default_value_t = 48)]
        height: u32,
        #[arg(long, default_value_t = 300)]
        frames: usize,
    },
    /// Samples/s of flywheel's BC step (`BcLearner`: forward, the objective, backward,
    /// AdamW, EMA) against the same network, batch and optimiser in PyTorch in the same
    /// run, one thread each, best of `--repeats` interleaved measurements. The MLP's
    /// peer is a PyTorch loop (scripts/bench_train.py, with the setup's venv); ACT's is
    /// LeRobot's own `ACTPolicy` of the same sizes (scripts/bench_train_act.py, with
    /// `--python` of a venv that has lerobot).
    Train {
        /// The task whose observation and action dimensions the network has.
        #[arg(long, default_value = "peg-slot")]
        task: String,
        /// The network, with its recipe's defaults.
        #[arg(long, value_enum, default_value_t = crate::train::ModelArg::Mlp)]
        model: crate::train::ModelArg,
        /// Default: the network's.
        #[arg(long)]
        batch: Option<u32>,
        /// Timed steps per measurement (after `--warmup` untimed ones).
        #[arg(long, default_value_t = 300)]
        steps: usize,
        #[arg(long, default_value_t = 30)]
        warmup: usize,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Python with torch; default: the venv scripts/setup.sh made for this build.
        #[arg(long)]
        python: Option<std::path::PathBuf>,
    },
    /// Control steps/s of each task's episode loop (observe, act, step, reward)
    /// against raw mj_step on the same model and state.
    Sim {
        /// Tasks to measure; default: all.
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Control steps per measurement.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// Paired measurements (bare, then the loop): the rates are the fastest, the
        /// ratio the median of the pairs'.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
}

pub fn run(args: &Args, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<()> {
    match &args.what {
        What::Coordinator(args) => crate::bench_coordinator::run(args),
        What::Run(args) => crate::bench_run::run(args, assets),
        What::Stopping(args) => crate::bench_stopping::run(args, data_dir),
        What::Coverage(args) => crate::bench_coverage::run(args),
        What::Served(args) => crate::bench_served::run(args),
        What::Policy { task, policy, queries, episodes } => {
            let assets = crate::explicit_assets(assets)?;
            let mut task = make_task(task, assets.as_ref())?;
            let policy = Policy::load(policy)?;
            policy.check_task(task.spec())?;
            worker::kernels::set_torch_threads(1);
            task.reset(0);
            let mut obs = vec![0.0; task.spec().obs_dim];
            task.observe(&mut obs);
            for _ in 0..50 {
                policy.predict(&obs)?; // warm up
            }
            let started = Instant::now();
            for _ in 0..*queries {
                std::hint::black_box(policy.predict(&obs)?);
            }
            let per_query = started.elapsed().as_secs_f64() / *queries as f64;
            let config = RolloutConfig::open_loop(20);
            let started = Instant::now();
            let mut steps = 0u64;
            for i in 0..*episodes {
                steps += u64::from(rollout(task.as_mut(), &policy, 7_000 + i as u64, &config)?.meta.steps);
            }
            let total = started.elapsed().as_secs_f64();
            let query_time = (steps as f64 / 20.0).ceil() * per_query;
            println!(
                "{}: {:.1} us per query at batch 1 (chunk {}, {} threads); rollouts {:.0} steps/s, queries {:.1}% of rollout time",
                task.spec().name,
                per_query * 1e6,
                policy.meta.chunk,
                worker::kernels::torch_threads(),
                steps as f64 / total,
                100.0 * query_time / total
            );
            Ok(())
        }
        What::Render { task, camera, width, height, frames } => {
            let assets = crate::explicit_assets(assets)?;
            let mut task = make_task(task, assets.as_ref())?;
            let config = worker::render::RenderConfig {
                camera: camera.clone(),
                width: *width,
                height: *height,
                every: 1,
            };
            let mut cam = worker::render::Camera::new(task.scene(), task.spec().camera, &config)?;
            task.reset(0);
            let mut hold = vec![0.0; task.spec().act_dim];
            task.joint_positions(&mut hold);
            let frames = (*frames).max(1);
            for _ in 0..10 {
                cam.rgb(task.scene_mut())?; // warm up
            }
            let started = Instant::now();
            for _ in 0..frames {
                std::hint::black_box(cam.rgb(task.scene_mut())?);
            }
            let per_frame = started.elapsed().as_secs_f64() / frames as f64;
            let started = Instant::now();
            for _ in 0..frames {
                let _ = task.step(&hold);
            }
            let per_step = started.elapsed().as_secs_f64() / frames as f64;
            let (name, w, h) = cam.describe();
            println!(
                "{}: camera {name} at {w} x {h}: {:.0} us a frame, {:.1} us a control step: a frame costs {:.1} control steps \
                 (at open loop 20, rendering at each query adds {:.0}% to the physics)",
                task.spec().name,
                per_frame * 1e6,
                per_step * 1e6,
                per_frame / per_step,
                100.0 * per_frame / (20.0 * per_step)
            );
            Ok(())
        }
        What::Train { task, model, batch, steps, warmup, repeats, python } => {
            let assets = crate::explicit_assets(assets)?;
            let spec = make_task(task, assets.as_ref())?.spec().clone();
            let defaults = TrainConfig::of(Model::from(*model));
            let config = TrainConfig { batch: batch.unwrap_or(defaults.batch), ..defaults };
            let python = match python {
                Some(p) => p.clone(),
                None => worker::native::BUILT_IN_ASSETS
                    .map(|a| Path::new(a).with_file_name("venv").join("bin/python3"))
                    .filter(|p| p.is_file())
                    .ok_or_else(|| {
                        anyhow::anyhow!("no venv of scripts/setup.sh for this build: give --python")
                    })?,
            };
            worker::kernels::set_torch_threads(1);
            let network = match &config.act {
                None => format!("mlp hidden {:?}", config.hidden),
                Some(a) => format!(
                    "act d {} heads {} ff {} layers {}+{}+{} latent {}",
                    a.d_model, a.heads, a.ff, a.vae_layers, a.enc_layers, a.dec_layers, a.latent
                ),
            };
            let shapes = format!(
                "{}: obs {} act {} chunk {} {network} batch {}, one thread each",
                spec.name, spec.obs_dim, spec.act_dim, config.chunk, config.batch
            );
            let (mut ours, mut theirs, mut version) = (0.0f64, 0.0f64, String::new());
            for _ in 0..(*repeats).max(1) {
                ours =
                    ours.max(BcLearner::samples_per_second(&spec, &config, TRAIN_SAMPLES, *steps, *warmup)?);
                match torch_rate(&python, &spec, &config, *steps, *warmup) {
                    Ok((rate, v)) => {
                        theirs = theirs.max(rate);
                        version = v;
                    }
                    // flywheel's own rate is still measured and said.
                    Err(e) => {
                        println!("{shapes}: flywheel {ours:.0} samples/s; PyTorch peer not run");
                        return Err(e);
                    }
                }
            }
            println!(
                "{shapes}: flywheel {ours:.0} samples/s, PyTorch {version} {theirs:.0} samples/s; ratio {:.3}",
                ours / theirs
            );
            Ok(())
        }
        What::Sim { tasks, steps, repeats } => {
            let assets = crate::explicit_assets(assets)?;
            let names: Vec<&str> = if tasks.is_empty() {
                TASK_NAMES.to_vec()
            } else {
                tasks.iter().map(String::as_str).collect()
            };
            println!("{:<22} {:>16} {:>16} {:>7}", "task", "raw mj_step/s", "loop steps/s", "ratio");
            for name in names {
                let mut task = make_task(name, assets.as_ref())?;
                let (raw, looped, ratio) = sim(task.as_mut(), *steps, (*repeats).max(1))?;
                let substeps = task.spec().substeps as f64;
                println!(
                    "{name:<22} {raw:>16.0} {looped:>16.0} {ratio:>7.3}   (control steps/s: raw {:.0}, loop {looped:.0}; ratio: median of {} paired runs)",
                    raw / substeps,
                    (*repeats).max(1)
                );
            }
            Ok(())
        }
    }
}

/// The random samples both sides draw their batches from.
const TRAIN_SAMPLES: usize = 8192;

/// Samples/s of the same steps in PyTorch (scripts/bench_train.py), and its version.
fn torch_rate(
    python: &Path,
    spec: &TaskSpec,
    config: &TrainConfig,
    steps: usize,
    warmup: usize,
) -> anyhow::Result<(f64, String)> {
    let mut command = std::process::Command::new(python);
    match &config.act {
        None => {
            let hidden: Vec<String> = config.hidden.iter().map(u32::to_string).collect();
            command.args(["-c", include_str!("../scripts/bench_train.py")]);
            command.args(["--hidden", &hidden.join(","), "--min-scale", &config.min_scale.to_string()]);
        }
        Some(act) => {
            // LeRobot's state-only ACT needs an environment state beside the robot's: the
            // joints' positions and velocities are the state, the rest (object poses) the
            // environment, as the LeRobot peer of the ACT measurements split them.
            let state_dim = (2 * spec.act_dim).min(spec.obs_dim.saturating_sub(1)).max(1);
            command.args(["-c", include_str!("../scripts/bench_train_act.py")]);
            for (key, value) in [
                ("--state-dim", state_dim.to_string()),
                ("--d-model", act.d_model.to_string()),
                ("--heads", act.heads.to_string()),
                ("--ff", act.ff.to_string()),
                ("--vae-layers", act.vae_layers.to_string()),
                ("--enc-layers", act.enc_layers.to_string()),
                ("--dec-layers", act.dec_layers.to_string()),
                ("--latent", act.latent.to_string()),
                ("--kl-weight", act.kl_weight.to_string()),
                ("--dropout", act.dropout.to_string()),
            ] {
                command.args([key, &value]);
            }
        }
    }
    let out = command
        .arg("--obs-dim")
        .arg(spec.obs_dim.to_string())
        .arg("--act-dim")
        .arg(spec.act_dim.to_string())
        .arg("--chunk")
        .arg(config.chunk.to_string())
        .arg("--batch")
        .arg(config.batch.to_string())
        .arg("--samples")
        .arg(TRAIN_SAMPLES.to_string())
        .arg("--steps")
        .arg(steps.to_string())
        .arg("--warmup")
        .arg(warmup.to_string())
        .arg("--lr")
        .arg(config.lr.to_string())
        .arg("--weight-decay")
        .arg(config.weight_decay.to_string())
        .env("OMP_NUM_THREADS", "1")
        .output()
        .map_err(|e| anyhow::anyhow!("{}: cannot run: {e}", python.display()))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        // The setup's torch is the CPU-use wheel without its CUDA stack: libtorch loads
        // (what flywheel needs), `import torch` does not.
        if let Some(missing) = stderr.lines().find(|l| l.contains("ImportError")) {
            anyhow::bail!(
                "{}: cannot import torch ({}): scripts/setup.sh installs the torch wheel without its CUDA \
                 libraries, which `import torch` needs; give --python with a complete torch {} \
                 (`pip install torch=={}` in a venv of its own, 2.7 GB more)",
                python.display(),
                missing.trim(),
                flywheel_core::versions::LIBTORCH,
                flywheel_core::versions::LIBTORCH
            );
        }
        let script = if config.act.is_some() { "bench_train_act.py" } else { "bench_train.py" };
        anyhow::bail!("{} scripts/{script} failed ({}): {stderr}", python.display(), out.status);
    }
    let line: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let rate =
        line["samples_per_s"].as_f64().ok_or_else(|| anyhow::anyhow!("bench_train.py: no rate in {line}"))?;
    let torch = line["torch"].as_str().unwrap_or("?");
    let version = match line["lerobot"].as_str() {
        Some(lerobot) => format!("{torch} (lerobot {lerobot} ACTPolicy, {} parameters)", line["parameters"]),
        None => torch.to_owned(),
    };
    Ok((rate, version))
}

/// Physics steps/s of bare stepping and control steps/s of the full episode loop,
/// both from the state after `reset(0)` with the start pose held, measured `repeats`
/// times as adjacent pairs (bare, then loop), so that a busy machine slows both sides
/// of a pair alike: the best rate of each, and the median of the pairs' ratios
/// (loop physics steps per second over bare), which is what the table reports.
fn sim(task: &mut dyn Task, steps: usize, repeats: usize) -> anyhow::Result<(f64, f64, f64)> {
    let spec = task.spec().clone();
    let mut hold = vec![0.0; spec.act_dim];
    let mut obs = vec![0.0; spec.obs_dim];
    let mut joints = vec![0.0; spec.act_dim];
    let (mut raw, mut looped, mut ratios) = (0.0f64, 0.0f64, Vec::with_capacity(repeats));
    for _ in 0..repeats {
        task.reset(0);
        task.joint_positions(&mut hold);
        task.set_action(&hold);
        let started = Instant::now();
        task.scene_mut().step(steps * spec.substeps);
        let bare = (steps * spec.substeps) as f64 / started.elapsed().as_secs_f64();

        task.reset(0);
        let started = Instant::now();
        for _ in 0..steps {
            task.observe(&mut obs);
            task.joint_positions(&mut joints);
            task.step(&hold)?;
        }
        let control = steps as f64 / started.elapsed().as_secs_f64();
        std::hint::black_box((&obs, &joints));
        raw = raw.max(bare);
        looped = looped.max(control);
        ratios.push(control * spec.substeps as f64 / bare);
    }
    ratios.sort_by(f64::total_cmp);
    Ok((raw, looped, ratios[ratios.len() / 2]))
}
