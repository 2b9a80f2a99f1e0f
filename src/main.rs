//! The `flywheel` command line: parses arguments and calls into the library crates.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bench;
mod bench_coordinator;
mod bench_coverage;
mod bench_run;
mod bench_served;
mod bench_stopping;
mod cluster;
mod demos;
mod doctor;
mod export;
mod finetune;
mod import;
mod progress;
mod publish;
mod report;
mod rollout;
mod rpc;
mod serve_policy;
mod train;

/// This build: the package version and the commit it was built from (see
/// `worker/build.rs`), as `--version`, `doctor` and the workers' registrations say it.
pub const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (", env!("FLYWHEEL_COMMIT"), ")");

/// Runs robot-learning experiments at scale: rollouts, idle detection, PIP and
/// iterative self-improvement.
#[derive(Debug, Parser)]
#[command(name = "flywheel", version = VERSION, about)]
struct Cli {
    /// Directory holding the database and the artifacts.
    #[arg(long, global = true, env = "FLYWHEEL_DATA", default_value = coordinator::DEFAULT_DATA_DIR)]
    data_dir: PathBuf,
    /// Directory of the task assets (gym-aloha's scenes); default: FLYWHEEL_ASSETS,
    /// else the .deps/assets that scripts/setup.sh made when this binary was built.
    #[arg(long, global = true)]
    assets: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Checks the native libraries, the assets and the database path, and steps a real
    /// ALOHA scene; exits non-zero when something is missing or mismatched.
    Doctor(doctor::Args),
    /// Records scripted demonstrations, with human-like pauses, as MCAP files.
    Demos(demos::Args),
    /// Trains a policy by behaviour cloning on recorded episodes.
    Train(train::Args),
    /// Fine-tunes a policy on rollouts (BC on successes, or PMPO).
    Finetune(finetune::Args),
    /// Rolls a policy out on a task on all cores, without a coordinator.
    Rollout(rollout::Args),
    /// Serves a policy over the policy service, for workers on other machines.
    ServePolicy(serve_policy::Args),
    /// Measures speed against a baseline taken in the same run.
    Bench(bench::Args),
    /// Serves experiments to workers over gRPC, keeping everything in SQLite.
    Coordinator(cluster::CoordinatorArgs),
    /// Runs the trials a coordinator leases, on this machine's cores.
    Worker(cluster::WorkerArgs),
    /// Submits an experiment spec (TOML) to a coordinator, uploading its policies.
    Submit(cluster::SubmitArgs),
    /// Shows the experiments of a coordinator, or one's progress (--watch to follow).
    Status(cluster::StatusArgs),
    /// Prints an experiment's result table (table, csv or json).
    Results(cluster::ResultsArgs),
    /// Writes an experiment's figures (SVG and PNG) and a Markdown summary.
    Report(cluster::ReportArgs),
    /// Confirms an ended experiment's claims on fresh trials: its policies run again,
    /// each with its strategy, on start states no experiment used.
    Confirm(cluster::ConfirmArgs),
    /// Runs an experiment spec on this machine: an embedded coordinator on the data
    /// directory's database and a local worker pool, through the same code paths.
    Run(cluster::RunArgs),
    /// Publishes an experiment into a results directory (docs/results): its report,
    /// its record with provenance, and the pages of every task published there
    /// (README.md with the tables and figures, claims.md beside the paper's).
    Publish(publish::Args),
    /// Writes a results directory's pages again from its records alone (no database),
    /// recomputing paired intervals recorded as Wald's as Newcombe's.
    Pages(publish::PagesArgs),
    /// Writes episodes (demonstrations, kept rollouts) as a LeRobot v3.0 dataset.
    Export(export::Args),
    /// Reads a LeRobot v3.0 dataset as demonstrations (MCAP files) for a task.
    Import(import::Args),
}

/// The assets directory named on the command line, checked; `None` lets each task
/// resolve its own (FLYWHEEL_ASSETS, then the built-in one).
fn explicit_assets(path: Option<&std::path::Path>) -> anyhow::Result<Option<worker::native::AssetsDir>> {
    Ok(path.map(|p| worker::native::AssetsDir::resolve(Some(p))).transpose()?)
}

/// Simulation threads unless told otherwise: one per CPU thread.
fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn main() -> ExitCode {
    // SAFETY: first thing in `main`, before any other thread exists and before libtorch
    // runs: the kernels it picks, and so every trained policy's bits, depend on it.
    let kernels = match unsafe { worker::kernels::Kernels::configure() } {
        Ok(kernels) => kernels,
        Err(err) => {
            eprintln!("flywheel: error: {err}");
            return ExitCode::FAILURE;
        }
    };
    let cli = Cli::parse();
    let trains = matches!(
        cli.command,
        Command::Train(_) | Command::Finetune(_) | Command::Run(_) | Command::Worker(_)
    );
    if let Some(caveat) = kernels.caveat().filter(|_| trains) {
        eprintln!("flywheel: warning: {caveat}");
    }
    let result = match cli.command {
        Command::Doctor(args) => doctor::run(&args, &cli.data_dir, cli.assets.as_deref()),
        Command::Demos(args) => demos::run(&args, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS),
        Command::Train(args) => train::run(&args, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS),
        Command::Finetune(args) => {
            finetune::run(&args, &cli.data_dir, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS)
        }
        Command::Rollout(args) => {
            rollout::run(&args, &cli.data_dir, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS)
        }
        Command::ServePolicy(args) => serve_policy::run(&args, &cli.data_dir).map(|()| ExitCode::SUCCESS),
        Command::Bench(args) => {
            bench::run(&args, &cli.data_dir, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS)
        }
        Command::Coordinator(args) => cluster::coordinator(&args, &cli.data_dir).map(|()| ExitCode::SUCCESS),
        Command::Worker(args) => {
            cluster::worker(&args, &cli.data_dir, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS)
        }
        Command::Submit(args) => cluster::submit_cmd(&args).map(|()| ExitCode::SUCCESS),
        Command::Status(args) => cluster::status(&args, &cli.data_dir).map(|()| ExitCode::SUCCESS),
        Command::Results(args) => cluster::results_cmd(&args, &cli.data_dir).map(|()| ExitCode::SUCCESS),
        Command::Report(args) => cluster::report_cmd(&args, &cli.data_dir).map(|()| ExitCode::SUCCESS),
        Command::Run(args) => {
            cluster::run(&args, &cli.data_dir, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS)
        }
        Command::Confirm(args) => {
            cluster::confirm_cmd(&args, &cli.data_dir, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS)
        }
        Command::Publish(args) => publish::run(&args, &cli.data_dir).map(|()| ExitCode::SUCCESS),
        Command::Pages(args) => publish::rewrite(&args).map(|()| ExitCode::SUCCESS),
        Command::Export(args) => export::run(&args, &cli.data_dir).map(|()| ExitCode::SUCCESS),
        Command::Import(args) => import::run(&args, cli.assets.as_deref()).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("flywheel: error: {}", chain(&err));
            ExitCode::FAILURE
        }
    }
}

/// An error and its causes, `: `-separated, each cause said once: errors that name a
/// file print their IO source as part of their own message, and that source is also
/// the next cause in the chain.
fn chain(err: &anyhow::Error) -> String {
    let mut out = err.to_string();
    for cause in err.chain().skip(1) {
        let cause = cause.to_string();
        if !out.ends_with(&cause) {
            out = format!("{out}: {cause}");
        }
    }
    out
}
