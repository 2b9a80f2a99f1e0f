//! flywheel's pure core: plain functions over plain data.
//!
//! Nothing in this crate touches the filesystem, the network, a clock, MuJoCo or
//! libtorch. Idle detection, perturbations, statistics, scheduling decisions and spec
//! validation live here, so that each is unit-tested
//! against hand-computed cases without a runtime.

pub mod bundle;
pub mod chunking;
pub mod confirm;
pub mod coverage;
pub mod dataset;
pub mod episode;
pub mod idle;
pub mod job;
pub mod laplace;
pub mod lerobot;
pub mod limits;
pub mod metrics;
pub mod optim;
pub mod perturb;
pub mod pipeline;
pub mod published;
pub mod results;
pub mod rnd;
pub mod rng;
pub mod schedule;
pub mod script;
pub mod sequential;
pub mod spec;
pub mod stats;
pub mod strategy;
pub mod token;
pub mod versions;
