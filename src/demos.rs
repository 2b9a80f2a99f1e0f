//! `flywheel demos`: scripted, paused demonstrations recorded as MCAP.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use flywheel_core::script::PauseConfig;
use worker::demos::{DemoRun, generate};
use worker::render::RenderConfig;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task: peg-slot (built in), aloha-insertion or aloha-transfer-cube.
    #[arg(long, default_value = "peg-slot")]
    task: String,
    /// Demonstrations to attempt; only successful ones are kept.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Base seed: episode i uses a seed derived from (seed, i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Directory for the MCAP files (one per kept episode).
    #[arg(long, default_value = "demos")]
    out: PathBuf,
    /// Simulation threads; default: one per CPU thread.
    #[arg(long)]
    threads: Option<usize>,
    /// Record no pauses at all.
    #[arg(long)]
    no_pauses: bool,
    /// Chance of pausing at each pause site.
    #[arg(long, default_value_t = PauseConfig::teleop().probability)]
    pause_probability: f64,
    /// Shortest pause, in control steps.
    #[arg(long, default_value_t = PauseConfig::teleop().min_steps)]
    pause_min_steps: u32,
    /// Longest pause, in control steps.
    #[arg(long, default_value_t = PauseConfig::teleop().max_steps)]
    pause_max_steps: u32,
    /// Standard deviation of the tremor while paused (metres of end-effector or hand position).
    #[arg(long, default_value_t = PauseConfig::teleop().jitter)]
    pause_jitter: f64,
    /// Pause only at these sites (comma separated, e.g. grasp,insertion,random); default: all.
    #[arg(long, value_delimiter = ',')]
    pause_at: Vec<String>,
    /// Operator noise: standard deviation of the noise on the position targets at every
    /// step (metres of end-effector or hand position); 0 is none.
    #[arg(long, default_value_t = 0.0)]
    operator_noise: f64,
    /// Pause sites at random script times per demonstration, besides the task's named
    /// ones (site `random`).
    #[arg(long, default_value_t = 0)]
    random_pause_sites: u32,
    /// Also record camera frames (PNG, foxglove.CompressedImage on /camera); needs EGL.
    #[arg(long)]
    render: bool,
    /// Scene camera to render; default: the task's overview camera.
    #[arg(long, requires = "render")]
    camera: Option<String>,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "320x240", value_parser = parse_size, requires = "render")]
    render_size: (u32, u32),
    /// Render with every N-th control step's observation (1 for a LeRobot export's
    /// image feature, which needs one at every frame).
    #[arg(long, default_value_t = 5, requires = "render")]
    render_every: u32,
}

fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let parse = |s: &str| s.parse::<u32>().ok().filter(|&n| n > 0);
    match text.split_once('x') {
        Some((w, h)) => {
            parse(w).zip(parse(h)).ok_or_else(|| format!("{text:?}: expected WIDTHxHEIGHT, e.g. 320x240"))
        }
        None => Err(format!("{text:?}: expected WIDTHxHEIGHT, e.g. 320x240")),
    }
}

pub fn run(args: &Args, assets: Option<&Path>) -> anyhow::Result<()> {
    let pauses = PauseConfig {
        enabled: !args.no_pauses,
        probability: args.pause_probability,
        min_steps: args.pause_min_steps,
        max_steps: args.pause_max_steps,
        jitter: args.pause_jitter,
        sites: args.pause_at.clone(),
        noise: args.operator_noise,
        random_sites: args.random_pause_sites,
    };
    pauses.validate().map_err(|e| anyhow::anyhow!("pauses: {e}"))?;
    let assets = crate::explicit_assets(assets)?;
    let render = args.render.then(|| RenderConfig {
        camera: args.camera.clone(),
        width: args.render_size.0,
        height: args.render_size.1,
        every: args.render_every,
    });
    let threads = args.threads.unwrap_or_else(crate::default_threads);
    let job = DemoRun {
        task: &args.task,
        episodes: args.episodes,
        seed: args.seed,
        pauses: &pauses,
        out: &args.out,
        threads,
        assets: assets.as_ref(),
        render: render.as_ref(),
    };
    let started = Instant::now();
    let total = args.episodes;
    let tty = std::io::stderr().is_terminal();
    let summary = generate(&job, &|done| {
        if tty && (done == total || done % 10 == 0) {
            eprint!("\rdemos: {done}/{total} episodes");
        }
    })
    .with_context(|| format!("demos for {}", args.task))?;
    if tty {
        eprintln!();
    }
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "{}: kept {} of {} ({} discarded), mean length {:.1} steps, {:.1}% of steps paused, {:.1} s on {threads} threads",
        args.task,
        summary.kept,
        args.episodes,
        summary.discarded,
        summary.mean_steps,
        100.0 * summary.paused_share,
        seconds
    );
    for failure in summary.failures.iter().take(10) {
        let twin =
            failure.twin_max_reward.map(|r| format!(", on the expert's twin scene {r}")).unwrap_or_default();
        println!(
            "  discarded episode {}: {:?}, max reward {}{twin}",
            failure.episode, failure.end, failure.max_reward
        );
    }
    println!("wrote {} files to {}", summary.files.len(), args.out.display());
    Ok(())
}
