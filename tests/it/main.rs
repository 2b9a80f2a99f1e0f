//! flywheel's integration tests: one binary, real MuJoCo, real libtorch, and the real
//! `flywheel` executable.

mod architecture;
mod cli;
mod cluster;
mod confirm;
mod dashboard;
mod demos;
mod deploy;
mod export;
mod faults;
mod libtorch;
mod metrics;
mod mujoco;
mod mutations;
mod pipeline;
mod placement;
mod policy;
mod served;
mod specs;
mod stopping;
mod strategies;
mod support;
mod sweeps;
mod tasks;
