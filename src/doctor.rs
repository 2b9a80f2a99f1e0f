//! `flywheel doctor`: what this process loaded, where it looks for things, and a
//! real scene stepped to prove the physics runs.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use flywheel_core::versions;
use worker::native::{self, AssetsDir};
use worker::sim::Scene;

/// The scene stepped by the smoke check: the heaviest built-in-asset scene.
const SMOKE_SCENE: &str = "bimanual_viperx_insertion.xml";
/// Physics steps per 50 Hz control step in the ALOHA scenes (timestep 0.002 s).
const SUBSTEPS: usize = 10;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Control steps (of 10 physics steps each) for the scene smoke check; 0 skips it.
    #[arg(long, default_value_t = 500)]
    smoke_steps: usize,
}

pub fn run(args: &Args, data_dir: &Path, assets: Option<&Path>) -> anyhow::Result<ExitCode> {
    let mut problems: Vec<String> = Vec::new();
    println!("flywheel {}", crate::VERSION);

    let mujoco = native::mujoco_version();
    let verdict = versions::check("MuJoCo", versions::MUJOCO, mujoco).map_err(|e| e.to_string());
    println!("mujoco    {mujoco} (pinned {}){}", versions::MUJOCO, mark(&verdict));
    problems.extend(verdict.err());

    match native::libtorch_version() {
        Ok(found) => {
            let verdict = versions::check("libtorch", versions::LIBTORCH, &found).map_err(|e| e.to_string());
            let at = native::libtorch_path().map(|p| p.display().to_string()).unwrap_or_default();
            println!("libtorch  {found} (pinned {}) at {at}{}", versions::LIBTORCH, mark(&verdict));
            problems.extend(verdict.err());
        }
        Err(err) => {
            println!("libtorch  unknown: {err}");
            problems.push(err.to_string());
        }
    }

    let assets = match AssetsDir::resolve(assets) {
        Ok(dir) => {
            println!("assets    {} ({})", dir.path.display(), dir.source);
            Some(dir)
        }
        Err(err) => {
            println!("assets    missing");
            problems.push(err.to_string());
            None
        }
    };

    let db = data_dir.join(coordinator::DB_FILE_NAME);
    let state = if db.is_file() { "exists" } else { "would be created" };
    println!("database  {} ({state})", db.display());

    match flywheel_report::font::ensure() {
        Ok(font) => println!("font      {} (for the PNG figures)", font.display()),
        // Not fatal: reports still write every figure as SVG.
        Err(err) => println!("font      missing: {err}; reports will write SVG figures only"),
    }

    let cores = crate::default_threads();
    println!("threads   {cores} CPU threads available, libtorch uses {}", native::libtorch_threads());
    let kernels = worker::kernels::Kernels::record();
    let settings: Vec<String> = kernels["settings"]
        .as_object()
        .map(|m| m.iter().map(|(k, v)| format!("{k}={}", v.as_str().unwrap_or("?"))).collect())
        .unwrap_or_default();
    println!("kernels   {} ({})", kernels["mode"].as_str().unwrap_or("?"), settings.join(" "));
    if let Some(caveat) = worker::kernels::Kernels::from_env().ok().and_then(|k| k.caveat()) {
        println!("          warning: {caveat}");
    }

    if let Some(assets) = assets.filter(|_| args.smoke_steps > 0) {
        match smoke(&assets, args.smoke_steps) {
            Ok(line) => println!("scene     {line}"),
            Err(err) => {
                println!("scene     failed");
                problems.push(err.to_string());
            }
        }
    }

    if problems.is_empty() {
        println!("all checks passed");
        Ok(ExitCode::SUCCESS)
    } else {
        for problem in &problems {
            eprintln!("flywheel doctor: {problem}");
        }
        Ok(ExitCode::FAILURE)
    }
}

fn mark(verdict: &Result<(), String>) -> &'static str {
    if verdict.is_ok() { "" } else { "  MISMATCH" }
}

/// Loads the insertion scene, holds its keyframe pose for `control_steps`, and
/// reports physics speed and how far the held joints drifted.
fn smoke(assets: &AssetsDir, control_steps: usize) -> worker::Result<String> {
    let mut scene = Scene::from_file(&assets.scene(SMOKE_SCENE)?)?;
    if scene.model().ffi().nkey > 0 {
        scene.reset_to_keyframe(0)?;
    }
    scene.hold_pose();
    let start_qpos = scene.data().qpos().to_vec();
    let started = Instant::now();
    for _ in 0..control_steps {
        scene.step(SUBSTEPS);
    }
    let seconds = started.elapsed().as_secs_f64();
    let drift = scene
        .actuator_joint_qpos()
        .into_iter()
        .flatten()
        .map(|adr| (scene.data().qpos()[adr] - start_qpos[adr]).abs())
        .fold(0.0, f64::max);
    let steps = (control_steps * SUBSTEPS) as f64;
    Ok(format!(
        "{SMOKE_SCENE}: held its pose for {control_steps} control steps ({:.1} s simulated), max joint drift {drift:.4}, {:.0} physics steps/s",
        scene.time(),
        steps / seconds
    ))
}
