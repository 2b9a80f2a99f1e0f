//! A MuJoCo model and its simulation state, stepped by whole control periods.

use std::path::Path;
use std::sync::Arc;

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtTrn;

use crate::{Error, Result};

/// One simulation: an immutable model shared by `Arc` and the data stepped on it.
///
/// `Scene` is `Send`, so each simulation slot can own one on its own thread.
#[derive(Debug)]
pub struct Scene {
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
}

impl Scene {
    /// Loads a model from MJCF text; `origin` names it in errors.
    pub fn from_xml_str(origin: &str, xml: &str) -> Result<Scene> {
        let model = MjModel::from_xml_string(xml)
            .map_err(|err| Error::ModelLoad { origin: origin.to_owned(), message: err.to_string() })?;
        Ok(Scene::new(model))
    }

    /// Loads a model from an MJCF file (relative includes and meshes resolve next to it).
    pub fn from_file(path: &Path) -> Result<Scene> {
        let model = MjModel::from_xml(path).map_err(|err| Error::ModelLoad {
            origin: path.display().to_string(),
            message: err.to_string(),
        })?;
        Ok(Scene::new(model))
    }

    fn new(model: MjModel) -> Scene {
        let model = Arc::new(model);
        Scene { data: MjData::new(Arc::clone(&model)), model }
    }

    pub fn model(&self) -> &MjModel {
        &self.model
    }

    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// Simulated seconds since the last reset.
    pub fn time(&self) -> f64 {
        self.data.time()
    }

    /// The physics timestep of the model in seconds.
    pub fn timestep(&self) -> f64 {
        self.model().opt().timestep
    }

    /// Resets to keyframe `key` and recomputes derived quantities (positions, contacts).
    pub fn reset_to_keyframe(&mut self, key: usize) -> Result<()> {
        self.data.reset_keyframe(key).map_err(|err| Error::ModelLoad {
            origin: format!("keyframe {key}"),
            message: err.to_string(),
        })?;
        self.data.forward();
        Ok(())
    }

    /// For each actuator, the `qpos` address of the joint it drives, or `None` when
    /// its transmission is not a joint (tendon, site, ...).
    pub fn actuator_joint_qpos(&self) -> Vec<Option<usize>> {
        let qposadr = self.model.jnt_qposadr();
        self.model
            .actuator_trntype()
            .iter()
            .zip(self.model.actuator_trnid())
            .map(|(trn, id)| match trn {
                MjtTrn::mjTRN_JOINT => Some(qposadr[id[0] as usize] as usize),
                _ => None,
            })
            .collect()
    }

    /// Sets each joint actuator's control to its joint's current position, so that
    /// position-controlled joints hold the present pose. Keyframes hold no ctrl.
    pub fn hold_pose(&mut self) {
        for (i, adr) in self.actuator_joint_qpos().into_iter().enumerate() {
            if let Some(adr) = adr {
                let target = self.data.qpos()[adr];
                self.data.ctrl_mut()[i] = target;
            }
        }
    }

    /// Advances the physics by `n` timesteps with the current controls.
    pub fn step(&mut self, n: usize) {
        for _ in 0..n {
            self.data.step();
        }
    }
}
