//! `flywheel serve-policy`: serves one policy over the policy service
//! (`proto/policy.proto`), for workers on other machines (`--policy http://HOST:PORT`)
//! and as the reference that servers in other languages are checked against.

use std::path::{Path, PathBuf};

use anyhow::Context;
use worker::policy::{Policy, artifact_dir};
use worker::remote::policy_server::PolicyServer;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The policy: an artifact directory (from `flywheel train`) or a policy bundle as
    /// a run stores it (`DATA_DIR/artifacts/HASH`).
    #[arg(long)]
    policy: PathBuf,
    /// Address to listen on (port 0: any free port; the line printed says which).
    #[arg(long, default_value = "127.0.0.1:50061")]
    listen: String,
    /// Refuse calls without `authorization: Bearer TOKEN` (repeatable).
    #[arg(long = "token", env = "FLYWHEEL_POLICY_TOKEN", value_delimiter = ',')]
    tokens: Vec<String>,
    /// libtorch threads per forward pass. 1, the default, is what workers use in
    /// process, so the actions are theirs bit for bit.
    #[arg(long, default_value_t = 1)]
    torch_threads: usize,
}

pub fn run(args: &Args, data_dir: &Path) -> anyhow::Result<()> {
    let dir = artifact_dir(&args.policy, &data_dir.join("worker-cache"))?;
    worker::kernels::set_torch_threads(args.torch_threads.max(1));
    let policy = Policy::load(&dir).with_context(|| format!("--policy {}", args.policy.display()))?;
    if args.tokens.iter().any(|t| t.trim().is_empty()) {
        anyhow::bail!("--token: an empty token (an unset variable, or a stray comma?)");
    }
    let server = PolicyServer::new(policy, args.tokens.clone());
    crate::cluster::runtime()?.block_on(async {
        let (listener, addr) = coordinator::server::bind(&args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let d = server.description();
        eprintln!(
            "serve-policy: listening on {addr}, policy {} ({}: state {} -> chunk {} x action {}){}",
            d.id,
            d.task,
            d.state_dim,
            d.chunk,
            d.action_dim,
            if args.tokens.is_empty() { ", no token" } else { ", bearer token required" }
        );
        let mut interrupts = crate::cluster::Interrupts::new();
        server.serve(listener, async move { interrupts.next().await }).await?;
        eprintln!("serve-policy: stopped");
        anyhow::Ok(())
    })
}
