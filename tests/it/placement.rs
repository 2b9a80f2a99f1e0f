//! Placement end to end: a spec whose training must run on a GPU worker, a real
//! coordinator on 127.0.0.1:0 and real workers (MuJoCo, libtorch). While only a CPU
//! worker is registered the training waits, and status says so; a worker that declares
//! a GPU (the test-only `declared_gpus`, so no real GPU is needed) then takes it, and
//! only it.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use flywheel_core::pipeline::JobKind;
use proto::v1 as pb;

use crate::cluster::{WORKER, control, start, submit_spec, worker_config};

/// Demonstrations, one tiny BC training placed on a GPU worker, two trials.
const SPEC: &str = r#"
name = "placement-test"
task = "peg-slot"
seed = 5
trials = 2
batch = 2
max_steps = 60

[demos]
episodes = 4
batch = 4

[train.base]
epochs = 1
hidden = [16, 16]
select_trials = 0

[placement]
train = "gpu"

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }
"#;

async fn status(url: &str, id: &str) -> pb::StatusReply {
    let request = pb::StatusRequest { experiment_id: id.to_owned(), follow: false };
    let mut stream = control(url, WORKER).await.status(request).await.unwrap().into_inner();
    stream.message().await.unwrap().unwrap()
}

fn stage<'a>(status: &'a pb::StatusReply, kind: &str) -> &'a pb::StageProgress {
    status.stages.iter().find(|s| s.kind == kind).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trainings_wait_for_and_land_on_the_gpu_worker() {
    let dir = tempfile::tempdir().unwrap();
    let c = start(&dir.path().join("db/flywheel.db"), Duration::from_secs(10)).await;
    let url = c.url();
    let spec = flywheel_core::spec::parse("placement.toml", SPEC).unwrap();
    let id = submit_spec(&url, &spec).await.unwrap().experiment_id;

    let before = status(&url, &id).await;
    assert_eq!(stage(&before, "demos").waiting, "waiting for a worker", "{before:?}");

    let start_worker = |name: &str, gpus: Option<u32>| {
        let mut config = worker_config(&url, &dir.path().join(name), 1);
        config.name = name.to_owned();
        config.declared_gpus = gpus;
        let stop = Arc::new(AtomicBool::new(false));
        (Arc::clone(&stop), tokio::spawn(worker::remote::run(config, stop)))
    };
    let (stop_cpu, cpu) = start_worker("cpu", None);
    // The CPU worker records the demonstrations; the training then waits for a GPU
    // worker, and says so, for as long as none registers.
    let waiting = loop {
        let s = status(&url, &id).await;
        let train = stage(&s, "train");
        if train.state == "queued" && !train.waiting.is_empty() {
            break s;
        }
        assert_eq!(train.waiting, "", "{s:?}");
        assert!(!cpu.is_finished(), "the cpu worker exited: {s:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(stage(&waiting, "demos").state, "done");
    assert_eq!(stage(&waiting, "train").waiting, "waiting for a gpu worker");
    // It keeps waiting: the CPU worker, idle, is never given it.
    for _ in 0..10 {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let s = status(&url, &id).await;
        assert_eq!(stage(&s, "train").state, "queued", "{s:?}");
    }

    let (stop_gpu, gpu) = start_worker("gpu", Some(1));
    let state = crate::cluster::wait_done(&url, &id, &[&cpu, &gpu]).await;
    assert_eq!(state, "done");
    for stop in [stop_cpu, stop_gpu] {
        stop.store(true, Ordering::Relaxed);
    }
    let (cpu, gpu) = (cpu.await.unwrap().unwrap(), gpu.await.unwrap().unwrap());

    let jobs = c.coordinator.db().jobs(&id).await.unwrap();
    let on = |kind: JobKind| -> Vec<String> {
        jobs.iter().filter(|j| j.kind == kind.name()).map(|j| j.worker_id.clone().unwrap()).collect()
    };
    let trained = on(JobKind::Train);
    assert_eq!(trained.len(), 1);
    assert!(trained[0].starts_with("gpu-"), "the training ran on {}", trained[0]);
    assert!(on(JobKind::Demos).iter().all(|w| w.starts_with("cpu-")), "{jobs:?}");
    assert!(cpu.jobs >= 1 && gpu.jobs >= 1, "cpu {cpu:?}, gpu {gpu:?}");
    let events = c.coordinator.db().events().await.unwrap();
    assert!(
        events.iter().any(|e| e.kind == "worker" && e.detail.contains(", 1 CUDA devices, ")),
        "{events:?}"
    );
    c.shutdown().await;
}
